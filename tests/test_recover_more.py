"""``birotor recover`` and the reader on damaged files: output names, the ``birotor_recovery``
record, runs shorter than they were meant to be, and resynchronising after a damaged chunk."""

from __future__ import annotations

import json
import random
import re
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest
from mcap.reader import make_reader
from mcap_ros2.decoder import DecoderFactory

from birotor.cli import main
from birotor.commands.recover import default_output
from controller_nodes.pd import PDController, PDGains
from controller_nodes.runner import run as run_loop
from runlog import rollout as rollout_mod
from runlog.metadata import run_metadata
from runlog.metrics import evaluate
from runlog.reader import RECOVERY_RECORD, RecordScanner, read_run
from runlog.recover import recover
from runlog.rollout import write_trajectory
from runlog.writer import RunWriter
from sim_node.params import VehicleParams

NO_TAIL = VehicleParams.no_tail()
START = (1.5, -0.5)
STEP_NS = 10_000_000


@pytest.fixture(scope="module")
def run4(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """A complete 4 s PD rollout written by the CLI: 401 states, chunks of 1 s (the last holds t = 4 s only)."""
    out = tmp_path_factory.mktemp("run4") / "run4.mcap"
    argv = ["rollout", "--controller", "pd", "--duration", "4", "--start", *map(str, START), "--out", str(out)]
    assert main(argv) == 0
    return out


def _chunks(path: Path) -> list:
    with open(path, "rb") as f:
        return list(make_reader(f).get_summary().chunk_indexes)


def _damaged(src: Path, dst: Path, offset: int, patch: bytes = b"\xde\xad\xbe\xef" * 2, cut: int | None = None) -> Path:
    data = bytearray(src.read_bytes())
    data[offset:offset + len(patch)] = patch
    dst.write_bytes(bytes(data[:cut] if cut is not None else data))
    return dst


def _states_by_time(path: Path) -> dict[int, tuple[float, ...]]:
    run = read_run(path)
    return {int(t): tuple(v) for t, v in zip(run.state.t_ns, run.state.values, strict=True)}


def _write(path: Path, traj, duration, **metadata_changes) -> Path:
    md = run_metadata(traj.vehicle, {"type": "pd"}, traj.states[0], duration=duration)
    md.update(metadata_changes)
    write_trajectory(path, traj, md, dt=0.01)
    return path


# --- 1. the default output name ---------------------------------------------------------------
@pytest.mark.parametrize(("name", "expected"), [
    ("run1.mcap.part", "run1.recovered.mcap"),   # what a killed `birotor fly` leaves
    ("run1.part", "run1.recovered.mcap"),
    ("RUN1.MCAP.PART", "RUN1.recovered.mcap"),
    ("run1.mcap", "run1.recovered.mcap"),        # unchanged cases
    ("run1", "run1.recovered.mcap"),
    ("run1.bag", "run1.recovered.bag"),
    ("a.b.mcap", "a.b.recovered.mcap"),
])
def test_default_output_name(name: str, expected: str) -> None:
    assert default_output(Path("/some/dir") / name) == Path("/some/dir") / expected


def test_recover_cli_turns_run_mcap_part_into_run_recovered_mcap(run4: Path, tmp_path: Path, capsys) -> None:
    data = run4.read_bytes()
    part = tmp_path / "run1.mcap.part"
    part.write_bytes(data[: len(data) // 2])
    assert main(["recover", str(part)]) == 0
    out = capsys.readouterr().out
    fixed = tmp_path / "run1.recovered.mcap"
    assert out.rstrip().endswith(f"-> {fixed}") and fixed.exists()
    assert sorted(p.name for p in tmp_path.iterdir()) == ["run1.mcap.part", "run1.recovered.mcap"]  # no .part left
    assert main(["recover", str(part)]) == 1 and "exists" in capsys.readouterr().err


# --- 2. the recovery record; runs shorter than meant ------------------------------------------
def test_a_recovered_half_run_says_it_was_recovered_and_is_short(run4: Path, tmp_path: Path) -> None:
    data = run4.read_bytes()
    half = tmp_path / "half.mcap"
    half.write_bytes(data[: len(data) // 2])
    chunks = _chunks(run4)
    cut_chunk = next(c for c in chunks if c.chunk_start_offset + c.chunk_length > len(data) // 2)
    fixed = tmp_path / "fixed.mcap"
    report = recover(half, fixed)

    run = read_run(fixed)
    damage = f"the file ends inside a record at byte {cut_chunk.chunk_start_offset} of {len(data) // 2}"
    assert report.damage == damage and not report.complete_source and report.skipped == ()
    assert run.problems == [f"recovered from a damaged file ({damage})",
                            "recorded 1.99 s of the 4 s the run was meant to last"]
    assert run.partial  # data is missing: half of what the run was meant to be
    assert run.recoveries == [{
        "source": "half.mcap", "complete_source": False, "damage": damage, "messages": report.messages,
        "chunks": 2, "last_log_time_ns": 199 * STEP_NS, "skipped": [],
    }]
    assert RECOVERY_RECORD not in run.other_metadata
    result = evaluate(run)
    assert result["partial"] is True and result["duration"] == pytest.approx(1.99)
    assert result["problems"][:2] == run.problems
    # the truncated source itself: partial as before, and short too
    source = read_run(half)
    assert source.problems[0].startswith(f"partial file: {damage}; read {report.messages} messages in 2 intact")
    assert source.problems[1] == "recorded 1.99 s of the 4 s the run was meant to last"


def test_the_recovered_file_is_still_rosbag2_compatible(run4: Path, tmp_path: Path) -> None:
    from rosbags.highlevel import AnyReader

    offset = _chunks(run4)[2].chunk_start_offset + 3000
    broken = _damaged(run4, tmp_path / "broken.mcap", offset)
    fixed = tmp_path / "fixed.mcap"
    report = recover(broken, fixed)
    with open(fixed, "rb") as f:
        reader = make_reader(f, decoder_factories=[DecoderFactory()])
        assert reader.get_header().profile == "ros2"
        summary = reader.get_summary()
        names = [m.name for m in reader.iter_metadata()]
        assert names == ["birotor_run", RECOVERY_RECORD, "rosbag2"]
        assert summary.statistics.message_count == report.messages
        assert all(s.encoding == "ros2msg" for s in summary.schemas.values())
        assert all(c.message_encoding == "cdr" and "offered_qos_profiles" in c.metadata
                   for c in summary.channels.values())
        decoded = sum(1 for _ in reader.iter_decoded_messages())
    assert decoded == report.messages
    with AnyReader([fixed]) as bag:  # rosbags: reads the rosbag2 record, ignores the other two
        assert bag.message_count == report.messages
        state = next(c for c in bag.connections if c.topic == "/birotor/state")
        stamps = [t for _, t, _ in bag.messages(connections=[state])]
    assert stamps == sorted(_states_by_time(fixed))
    rosbag2 = read_run(fixed).rosbag2
    assert rosbag2 is not None and rosbag2["message_count"] == report.messages
    assert rosbag2["relative_file_paths"] == ["fixed.mcap"]


def test_complete_runs_have_no_problems_nor_does_a_recovered_intact_copy(run4: Path, tmp_path: Path) -> None:
    run = read_run(run4)
    assert run.problems == [] and not run.partial and run.recoveries == []
    copy = tmp_path / "copy.mcap"
    report = recover(run4, copy)
    again = read_run(copy)
    assert report.complete_source and report.damage is None
    assert again.problems == [] and not again.partial
    assert again.recoveries[0]["complete_source"] is True and again.recoveries[0]["damage"] is None
    np.testing.assert_array_equal(again.state.values, run.state.values)


def test_unknown_metadata_records_are_kept_aside_and_ignored(tmp_path: Path, monkeypatch) -> None:
    class WriterWithAnotherRecord(RunWriter):
        def __init__(self, *args, **kwargs) -> None:
            super().__init__(*args, **kwargs)
            self.add_metadata_record("other_tool", {"note": "not ours", "n": "3"})

    monkeypatch.setattr(rollout_mod, "RunWriter", WriterWithAnotherRecord)
    traj = run_loop(PDController(NO_TAIL), np.array([*START, 0, 0, 0, 0]), duration=1.0)
    path = _write(tmp_path / "other.mcap", traj, 1.0)
    run = read_run(path)
    assert run.problems == [] and not run.partial
    assert run.other_metadata == {"other_tool": {"note": "not ours", "n": "3"}}
    fixed = tmp_path / "fixed.mcap"
    recover(path, fixed)
    again = read_run(fixed)
    assert again.problems == [] and again.other_metadata == run.other_metadata


def test_shortfall_is_flagged_beyond_one_and_a_half_steps_only(tmp_path: Path) -> None:
    traj = run_loop(PDController(NO_TAIL), np.array([*START, 0, 0, 0, 0]), duration=4.0)
    assert len(traj.states) == 401

    def short(k: int):  # the first k states, as if the recording had stopped there
        return replace(traj, times=traj.times[:k], states=traj.states[:k], commands=traj.commands[:k],
                       rotor_thrust=traj.rotor_thrust[:k], forces=traj.forces[:k])

    def problems(k: int, duration, **md) -> tuple[list[str], bool]:
        run = read_run(_write(tmp_path / f"r{k}_{duration}.mcap", short(k), duration, **md))
        return run.problems, run.partial

    assert problems(401, 4.0) == ([], False)
    assert problems(400, 4.0) == ([], False)  # one step short: tolerated
    assert problems(399, 4.0) == (["recorded 3.98 s of the 4 s the run was meant to last"], True)
    assert problems(200, 4.0) == (["recorded 1.99 s of the 4 s the run was meant to last"], True)
    assert problems(200, 2.5) == (["recorded 1.99 s of the 2.5 s the run was meant to last"], True)
    assert problems(200, None) == ([], False)  # flown until stopped: no end to fall short of
    assert problems(200, "forever") == ([], False)
    # dt from the metadata: with 0.2 s steps, 0.21 s short is about one step
    assert problems(380, 4.0, sim_config={"dt": 0.2}) == ([], False)
    assert problems(380, 4.0, sim_config={"dt": "bad"}) == (  # not a step: the default 0.01 s
        ["recorded 3.79 s of the 4 s the run was meant to last"], True)


def test_a_run_that_left_the_box_is_not_short(tmp_path: Path) -> None:
    gains = replace(PDGains.default(False), printed_eq_3_18=True)  # SPEC erratum 3.18: diverges
    start = np.array([*START, 0, 0, 0, 0])
    left = run_loop(PDController(NO_TAIL, gains), start, duration=3.0)
    assert left.terminated and len(left.states) < 301
    run = read_run(_write(tmp_path / "left.mcap", left, 3.0))
    assert run.problems == [] and not run.partial and evaluate(run)["terminated"] is True

    # Flown with the box check off and then cut: states outside the box before the last one.
    on = run_loop(PDController(NO_TAIL, gains), start, duration=3.0, stop_on_exit=False)
    k = len(left.states) + 20
    cut = replace(on, times=on.times[:k], states=on.states[:k], commands=on.commands[:k],
                  rotor_thrust=on.rotor_thrust[:k], forces=on.forces[:k])
    run = read_run(_write(tmp_path / "cut.mcap", cut, 3.0))
    assert run.problems == [f"recorded {(k - 1) * 0.01:.2f} s of the 3 s the run was meant to last"] and run.partial

    # And a terminated run cut before it left: its last state is inside, so it is short.
    data = (tmp_path / "left.mcap").read_bytes()
    (tmp_path / "left_cut.mcap").write_bytes(data[: _chunks(tmp_path / "left.mcap")[1].chunk_start_offset + 10])
    recover(tmp_path / "left_cut.mcap", tmp_path / "left_fixed.mcap")
    fixed = read_run(tmp_path / "left_fixed.mcap")
    assert fixed.partial and fixed.problems[1] == "recorded 0.99 s of the 3 s the run was meant to last"


def test_recovering_a_recovered_copy_keeps_the_first_damage(run4: Path, tmp_path: Path) -> None:
    data = run4.read_bytes()
    half = tmp_path / "half.mcap"
    half.write_bytes(data[: len(data) // 2])
    recover(half, tmp_path / "once.mcap")
    recover(tmp_path / "once.mcap", tmp_path / "twice.mcap")
    run = read_run(tmp_path / "twice.mcap")
    assert [r["source"] for r in run.recoveries] == ["half.mcap", "once.mcap"]
    assert [p for p in run.problems if p.startswith("recovered")] == [
        f"recovered from a damaged file ({run.recoveries[0]['damage']})"]
    assert run.partial


# --- 3. resynchronising after a damaged chunk -------------------------------------------------
def test_a_damaged_chunk_is_skipped_and_the_chunks_after_it_kept(run4: Path, tmp_path: Path) -> None:
    chunks = _chunks(run4)
    bad = chunks[2]  # messages 2.00-2.99 s
    offset = bad.chunk_start_offset + bad.chunk_length // 2
    broken = _damaged(run4, tmp_path / "broken.mcap", offset)
    original = _states_by_time(run4)

    # eval still stops at the first damage: partial, states up to 1.99 s, and points to recover
    source = read_run(broken)
    assert source.partial and len(source.state) == 200
    assert source.problems[0].startswith(f"partial file: damaged record at byte {bad.chunk_start_offset}: "
                                         "CRCValidationError")
    assert "`birotor recover` copies every intact chunk, also those after the damage" in source.problems[0]
    assert evaluate(source)["duration"] == pytest.approx(1.99)

    fixed = tmp_path / "fixed.mcap"
    report = recover(broken, fixed)
    damage = f"chunk at byte {bad.chunk_start_offset} failed its CRC: skipped (messages 2.00-2.99 s lost)"
    assert report.damage == damage and report.chunks == len(chunks) - 1
    assert [(s.start, s.end) for s in report.skipped] == [
        (bad.chunk_start_offset, bad.chunk_start_offset + bad.chunk_length)]
    assert report.messages == 2004 - 500 and report.last_log_time_ns == 400 * STEP_NS
    run = read_run(fixed)
    assert run.partial  # a hole in the middle
    assert run.problems == [f"recovered from a damaged file ({damage})"]  # 4 s recorded: not short
    kept = _states_by_time(fixed)
    assert sorted(kept) == [k * STEP_NS for k in (*range(200), *range(300, 401))]
    assert all(kept[t] == original[t] for t in kept)
    result = evaluate(run)
    assert result["partial"] is True and result["duration"] == pytest.approx(4.0) and result["steps"] == 300
    assert run.recoveries[0]["skipped"] == [{
        "start_byte": bad.chunk_start_offset, "end_byte": bad.chunk_start_offset + bad.chunk_length,
        "reason": "failed its CRC", "lost_from_ns": 200 * STEP_NS, "lost_to_ns": 299 * STEP_NS}]
    end = bad.chunk_start_offset + bad.chunk_length
    print(f"FIGURES resync: 8 bytes at {offset} in the chunk at {bad.chunk_start_offset}..{end} of "
          f"{run4.stat().st_size}: recovered {report.messages}/2004 messages, {len(kept)}/401 states "
          f"(before: 1000 messages, 200 states)")


def test_a_damaged_length_field_resynchronises_at_the_next_intact_chunk(run4: Path, tmp_path: Path) -> None:
    chunks = _chunks(run4)
    bad = chunks[2]
    broken = _damaged(run4, tmp_path / "broken.mcap", bad.chunk_start_offset + 1, b"\xff" * 8)  # its record length
    source = read_run(broken)
    # not "the file ends inside a record": an intact chunk follows, so the length is what is damaged
    assert source.problems[0].startswith(
        f"partial file: damaged record at byte {bad.chunk_start_offset}: its length (18446744073709551615 bytes) "
        "runs past the end of the file")
    report = recover(broken, tmp_path / "fixed.mcap")
    assert report.damage == (
        f"damaged record at byte {bad.chunk_start_offset} (its length (18446744073709551615 bytes) runs past the end "
        f"of the file): skipped {chunks[3].chunk_start_offset - bad.chunk_start_offset} bytes to the intact chunk "
        f"at byte {chunks[3].chunk_start_offset} (messages logged between 1.99 s and 3.00 s lost)")
    assert len(read_run(tmp_path / "fixed.mcap").state) == 301

    # a length that still fits in the file: the chunk's own lengths no longer agree with it
    broken = _damaged(run4, tmp_path / "broken2.mcap", bad.chunk_start_offset + 1, (1000).to_bytes(8, "little"))
    report = recover(broken, tmp_path / "fixed2.mcap")
    assert re.fullmatch(rf"damaged record at byte {bad.chunk_start_offset} \(EOFError: .*\): skipped \d+ bytes to the "
                        rf"intact chunk at byte {chunks[3].chunk_start_offset} \(messages logged between 1\.99 s and "
                        r"3\.00 s lost\)", report.damage or "")
    assert len(read_run(tmp_path / "fixed2.mcap").state) == 301


def test_a_damaged_first_chunk_loses_only_its_own_second(run4: Path, tmp_path: Path) -> None:
    """The channel records live in the first chunk (and in the summary): recover takes them from the
    summary, so the later chunks' messages still have their channels."""
    first = _chunks(run4)[0]
    broken = _damaged(run4, tmp_path / "broken.mcap", first.chunk_start_offset + first.chunk_length // 2)
    assert read_run(broken).messages_read == 0  # eval stops at once
    report = recover(broken, tmp_path / "fixed.mcap")
    run = read_run(tmp_path / "fixed.mcap")
    assert report.messages == 1504 and len(run.state) == 301 and run.state.t_ns[0] == 100 * STEP_NS
    assert run.problems == [
        f"recovered from a damaged file (chunk at byte {first.chunk_start_offset} failed its CRC: skipped "
        "(messages 0.00-0.99 s lost))",
        "recorded 3.00 s of the 4 s the run was meant to last",
    ]


def test_a_damaged_chunk_then_a_truncated_end(run4: Path, tmp_path: Path) -> None:
    chunks = _chunks(run4)
    bad, last = chunks[1], chunks[3]
    broken = _damaged(run4, tmp_path / "broken.mcap", bad.chunk_start_offset + 500,
                      cut=last.chunk_start_offset + 100)
    report = recover(broken, tmp_path / "fixed.mcap")
    assert report.damage == (
        f"chunk at byte {bad.chunk_start_offset} failed its CRC: skipped (messages 1.00-1.99 s lost); "
        f"the file ends inside a record at byte {last.chunk_start_offset} of {last.chunk_start_offset + 100}")
    run = read_run(tmp_path / "fixed.mcap")
    assert sorted(_states_by_time(tmp_path / "fixed.mcap")) == [k * STEP_NS for k in (*range(100), *range(200, 300))]
    assert run.problems == [f"recovered from a damaged file ({report.damage})",
                            "recorded 2.99 s of the 4 s the run was meant to last"]


def test_the_plain_scanner_stops_and_the_resync_one_goes_on(run4: Path, tmp_path: Path) -> None:
    bad = _chunks(run4)[2]
    broken = _damaged(run4, tmp_path / "broken.mcap", bad.chunk_start_offset + 2000)
    plain, resync = RecordScanner(broken), RecordScanner(broken, resync=True)
    n_plain, n_resync = sum(1 for _ in plain), sum(1 for _ in resync)
    assert n_plain < n_resync
    assert not plain.complete and plain.skipped == [] and plain.damage_offset == bad.chunk_start_offset
    assert not resync.complete and len(resync.skipped) == 1 and resync.end_damage is None  # the footer was reached
    intact = RecordScanner(run4, resync=True)
    assert sum(1 for _ in intact) > n_resync and intact.complete and intact.damage is None


def test_random_damage_never_yields_garbage(run4: Path, tmp_path: Path) -> None:
    """8 bytes overwritten anywhere (past the magic): recover never fails, every state it keeps is
    the original one, and it loses at most the one chunk the damage is in."""
    original = _states_by_time(run4)
    size = run4.stat().st_size
    chunks = _chunks(run4)
    rng = random.Random(20240611)
    offsets = sorted(rng.randrange(8, size - 8) for _ in range(16))
    offsets += [c.chunk_start_offset + d for c in chunks[:2] for d in (0, 9, 30)]  # headers of chunks
    for i, offset in enumerate(offsets):
        patch = bytes(rng.randrange(256) for _ in range(8))
        broken = _damaged(run4, tmp_path / f"b{i}.mcap", offset, patch)
        fixed = tmp_path / f"f{i}.mcap"
        report = recover(broken, fixed)
        kept = _states_by_time(fixed)
        assert all(kept[t] == original[t] for t in kept), offset
        hit = [c for c in chunks
               if c.chunk_start_offset < offset + 8 and offset < c.chunk_start_offset + c.chunk_length]
        lost = sum((c.message_end_time - c.message_start_time) // STEP_NS + 1 for c in hit)
        assert len(kept) >= 401 - lost, (offset, report.damage)
        json.dumps(read_run(fixed).problems)  # readable, reportable
