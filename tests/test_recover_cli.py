"""``birotor recover`` of a file with nothing to recover, ``partial`` of a recovered copy without
any state, and ``birotor eval``'s wording for a run file that is not there."""

from __future__ import annotations

import json
from pathlib import Path

import pytest
from mcap.opcode import Opcode
from mcap_helpers import cli_pd_rollout, top_level_records

from birotor.cli import main
from runlog.metrics import evaluate
from runlog.reader import RECOVERY_RECORD, read_run
from runlog.recover import recover
from runlog.writer import RunWriter, encode_metadata

START = (1.5, -0.5)


@pytest.fixture(scope="module")
def run2(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """A complete 2 s PD rollout written by the CLI (chunks of 1 s)."""
    return cli_pd_rollout(tmp_path_factory.mktemp("run2") / "run2.mcap", 2.0, START)


def _chunk_records(path: Path) -> list[tuple[int, int, int]]:
    return [r for r in top_level_records(path) if r[1] == Opcode.CHUNK]


def _cut(src: Path, dst: Path, size: int) -> Path:
    dst.write_bytes(src.read_bytes()[:size])
    return dst


def _one_error_line(capsys: pytest.CaptureFixture[str]) -> str:
    captured = capsys.readouterr()
    lines = captured.err.splitlines()
    assert len(lines) == 1 and "Traceback" not in captured.err, captured.err
    return lines[0]


# --- 1. nothing to recover --------------------------------------------------------------------
def test_recover_refuses_a_file_cut_inside_its_first_chunk_and_writes_nothing(
        run2: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    """Was: ``recovered 0 messages from 0 intact chunk(s), up to t = -``, exit 0, and an empty
    ``.recovered.mcap`` (what ``head -c 20000 RUN.mcap`` gave: the header and the run record only)."""
    first = _chunk_records(run2)[0]
    cut = _cut(run2, tmp_path / "cut.mcap.part", first[0] + 100)
    assert main(["recover", str(cut)]) == 1
    damage = f"the file ends inside a record at byte {first[0]} of {first[0] + 100}"
    assert _one_error_line(capsys) == (f"birotor recover: error: {cut}: nothing to recover: no intact chunk and "
                                       f"no message ({damage}); nothing written")
    assert capsys.readouterr().out == ""
    assert [p.name for p in tmp_path.iterdir()] == ["cut.mcap.part"]  # no output, no staging directory
    # the function too, into an output named explicitly; an existing file there is left alone
    out = tmp_path / "out.mcap"
    with pytest.raises(ValueError, match=r"cut\.mcap\.part: nothing to recover: no intact chunk and no message"):
        recover(cut, out)
    out.write_bytes(b"an older recovery")
    assert main(["recover", str(cut), "-o", str(out), "--force"]) == 1
    assert "nothing to recover" in _one_error_line(capsys)
    assert out.read_bytes() == b"an older recovery"
    assert sorted(p.name for p in tmp_path.iterdir()) == ["cut.mcap.part", "out.mcap"]


def test_recover_refuses_a_file_whose_only_chunk_is_damaged(run2: Path, tmp_path: Path,
                                                             capsys: pytest.CaptureFixture[str]) -> None:
    first = _chunk_records(run2)[0]
    data = bytearray(run2.read_bytes()[:first[0] + 9 + first[2]])  # up to the end of the first chunk
    middle = first[0] + 9 + first[2] // 2
    data[middle:middle + 8] = b"\xde\xad\xbe\xef" * 2
    broken = tmp_path / "broken.mcap"
    broken.write_bytes(bytes(data))
    assert main(["recover", str(broken)]) == 1
    line = _one_error_line(capsys)
    assert line.startswith(f"birotor recover: error: {broken}: nothing to recover: no intact chunk and no message (")
    assert line.endswith("; nothing written")
    assert [p.name for p in tmp_path.iterdir()] == ["broken.mcap"]


def test_one_intact_chunk_is_still_recovered(run2: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    first = _chunk_records(run2)[0]
    cut = _cut(run2, tmp_path / "cut.mcap.part", first[0] + 9 + first[2] + 50)  # inside the index after it
    assert main(["recover", str(cut)]) == 0
    fixed = tmp_path / "cut.recovered.mcap"
    out = capsys.readouterr().out
    assert out.startswith("recovered ") and "from 1 intact chunk(s), up to t = 0.99 s" in out and fixed.exists()
    assert len(read_run(fixed).state) == 100


# --- 2. a recovered copy with no state is partial ---------------------------------------------
def _stateless_copy(run2: Path, path: Path, damage: str | None) -> Path:
    """What recover wrote, before it refused such a source, for a file cut inside its first chunk: the
    run record and the recovery record, no channel, no message."""
    writer = RunWriter(path, read_run(run2).metadata, file_name=path.name)
    writer.add_metadata_record(RECOVERY_RECORD, encode_metadata({
        "source": "cut.mcap", "complete_source": damage is None, "damage": damage, "messages": 0, "chunks": 0,
        "last_log_time_ns": None, "skipped": [],
    }))
    writer.close()
    return path


def test_a_recovered_copy_without_any_state_is_partial(run2: Path, tmp_path: Path,
                                                       capsys: pytest.CaptureFixture[str]) -> None:
    """Was: ``"partial": false`` although its problems say it was recovered from a damaged file: the
    source (read directly: partial) lost every state, and the duration check needs at least one."""
    damage = "the file ends inside a record at byte 919 of 20000"
    copy = _stateless_copy(run2, tmp_path / "copy.mcap", damage)
    run = read_run(copy)
    assert run.partial and run.problems[0] == f"recovered from a damaged file ({damage})"
    assert evaluate(run)["partial"] is True
    assert main(["eval", "--json", str(copy)]) == 1  # nothing to evaluate, as before
    (result,) = [json.loads(line) for line in capsys.readouterr().out.splitlines()]
    assert result["partial"] is True and result["problems"][0] == f"recovered from a damaged file ({damage})"
    assert main(["eval", str(copy)]) == 1
    assert "copy.mcap (partial)" in capsys.readouterr().out


def test_recovered_copies_that_lost_nothing_stay_not_partial(run2: Path, tmp_path: Path) -> None:
    """A copy of an intact source (no damage) is not partial, with or without states (README: a
    copy is marked partial only where messages were lost)."""
    assert not read_run(_stateless_copy(run2, tmp_path / "empty.mcap", None)).partial
    copy = tmp_path / "copy.mcap"
    recover(run2, copy)
    run = read_run(copy)
    assert not run.partial and run.problems == []


# --- 3. eval of a run file that is not there ----------------------------------------------------
def test_eval_of_a_missing_file_says_no_such_file_as_recover_does(
        run2: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    """Was: ``[Errno 2] No such file or directory: '...'``."""
    missing = tmp_path / "nonexistent.mcap"
    under_a_file = run2 / "x.mcap"  # NotADirectoryError
    assert main(["eval", str(missing), str(tmp_path), str(under_a_file), str(run2)]) == 1
    captured = capsys.readouterr()
    assert captured.err.splitlines() == [
        f"birotor eval: error: {missing}: no such file",
        f"birotor eval: error: {tmp_path}: a folder with no .mcap file in it",
        f"birotor eval: error: {under_a_file}: no such file",
    ]
    assert run2.name in captured.out and "settling_time_x" in captured.out  # the good run is still evaluated
    assert main(["eval", "--json", str(missing)]) == 1
    captured = capsys.readouterr()
    assert captured.err == f"birotor eval: error: {missing}: no such file\n"
    import json

    (obj,) = [json.loads(line) for line in captured.out.splitlines()]  # one object per input, the keys null
    assert obj["file"] == str(missing) and obj["error"] == "no such file" and obj["settling_time_x"] is None \
        and obj["total_reward"] is None and "duration" in obj
    assert main(["recover", str(missing)]) == 1  # the same words
    assert _one_error_line(capsys) == f"birotor recover: error: {missing}: no such file"
