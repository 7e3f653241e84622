"""Where ``rollout``, ``fly``, ``cases`` and ``recover`` write, and what they never touch: a recovery
into the name its ``.part`` source came from, a ``RUN.mcap.part`` a cut-short flight left, an
``--out`` naming an input, an output that cannot be written (refused before any work, naming it),
the file name in the ``rosbag2`` record, recover's wording for odd outputs and inputs, and two
figures rollout prints. Every run is short and in process, but for one ROS graph of ``cases --via fly``."""

from __future__ import annotations

import hashlib
import importlib.util
import os
import shutil
from pathlib import Path

import pytest
import yaml
from graph_helpers import fly_args
from mcap.reader import make_reader

from birotor import cases
from birotor.cli import main
from birotor.commands import fly as fly_cmd
from controller_nodes.pd import PDGains
from controller_nodes.policy import POLICY_DIR
from runlog.metrics import evaluate
from runlog.reader import read_run
from runlog.recover import recover
from runlog.writer import ROSBAG2_RECORD, StagedFile

SHIPPED = POLICY_DIR / "p2p_no_tail"


def _sha(path: Path) -> str:
    return hashlib.sha256(path.read_bytes()).hexdigest()


def _rollout(out: Path, *extra: str) -> int:
    return main(["rollout", "--controller", "pd", "--duration", "1", "--out", str(out), *extra])


def _rosbag2_files(path: Path) -> list[str]:
    """The file names the ``rosbag2`` record lists (``relative_file_paths`` and ``files``)."""
    with open(path, "rb") as f:
        records = [m for m in make_reader(f).iter_metadata() if m.name == ROSBAG2_RECORD]
    assert len(records) == 1
    meta = yaml.safe_load(records[0].metadata["serialized_metadata"])
    assert meta["relative_file_paths"] == [entry["path"] for entry in meta["files"]]
    return meta["relative_file_paths"]


def _leftovers(directory: Path, *keep: str) -> list[str]:
    """Names in ``directory`` besides ``keep``: a temporary file or directory left behind shows up here."""
    return sorted(p.name for p in directory.iterdir() if p.name not in keep)


@pytest.fixture(scope="module")
def cut(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """A run file cut short in its second chunk: what a killed recorder leaves."""
    directory = tmp_path_factory.mktemp("cut")
    full = directory / "full.mcap"
    assert main(["rollout", "--controller", "pd", "--duration", "3", "--out", str(full)]) == 0
    data = full.read_bytes()
    cut = directory / "cut.mcap"
    cut.write_bytes(data[: len(data) // 2])
    return cut


# --- 1. recover never writes its source ---------------------------------------------------------
@pytest.mark.parametrize(("source", "output", "force"), [
    ("RUN.mcap.part", "RUN.mcap", False),  # the natural command after a killed `birotor fly`
    ("R2.part", "R2", True),
    ("R3.part", "R3", False),
])
def test_recovering_a_part_into_its_own_name_keeps_the_source(
    cut: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str], source: str, output: str, force: bool
) -> None:
    src = tmp_path / source
    shutil.copyfile(cut, src)
    before = _sha(src)
    if force:
        (tmp_path / output).write_bytes(b"an older recovery")
    assert main(["recover", str(src), "-o", str(tmp_path / output), *(["--force"] if force else [])]) == 0
    assert f"-> {tmp_path / output}" in capsys.readouterr().out
    assert _sha(src) == before  # not truncated, not replaced
    fixed = read_run(tmp_path / output)
    assert fixed.recoveries and fixed.recoveries[0]["source"] == source and len(fixed.state) > 0
    assert _rosbag2_files(tmp_path / output) == [output]
    assert _leftovers(tmp_path, source, output) == []  # no temporary file or directory left


def test_a_failed_recovery_leaves_the_source_and_no_output(cut: Path, tmp_path: Path,
                                                           monkeypatch: pytest.MonkeyPatch) -> None:
    from runlog import recover as recover_mod

    src = tmp_path / "RUN.mcap.part"
    shutil.copyfile(cut, src)
    before = _sha(src)

    def broken_copy(*_args: object, **_kwargs: object) -> None:
        raise OSError(28, "No space left on device")

    monkeypatch.setattr(recover_mod, "_copy", broken_copy)
    with pytest.raises(OSError, match="No space left"):
        recover(src, tmp_path / "RUN.mcap")
    assert _sha(src) == before and _leftovers(tmp_path, "RUN.mcap.part") == []


def test_recover_refuses_its_source_under_another_name(cut: Path, tmp_path: Path,
                                                       capsys: pytest.CaptureFixture[str]) -> None:
    src = tmp_path / "broken.mcap"
    shutil.copyfile(cut, src)
    before = _sha(src)
    os.link(src, tmp_path / "hard.mcap")
    (tmp_path / "link.mcap").symlink_to(src)
    for output, force in [(src, False), (src, True), (tmp_path / "hard.mcap", True), (tmp_path / "link.mcap", True)]:
        assert main(["recover", str(src), "-o", str(output), *(["--force"] if force else [])]) == 1
        err = capsys.readouterr().err.strip()
        # 6: it says the output is the source (not "exists; pass --force", which invites overwriting it)
        assert "is the source file" in err and "--force" not in err and "\n" not in err, err
    with pytest.raises(ValueError, match="is the source file"):
        recover(src, tmp_path / "hard.mcap", overwrite=True)
    assert _sha(src) == before and _sha(tmp_path / "hard.mcap") == before


def test_the_staging_name_is_no_existing_file(tmp_path: Path) -> None:
    out = tmp_path / "RUN.mcap"
    (tmp_path / "RUN.mcap.part").write_bytes(b"a cut-short recording")
    with StagedFile(out) as first, StagedFile(out) as second:
        assert first.path.name == second.path.name == "RUN.mcap"  # the final name: the rosbag2 record's
        assert first.path != second.path and not first.path.exists()
        assert first.path.parent.parent == second.path.parent.parent == tmp_path  # beside it: the rename is atomic
        first.path.write_bytes(b"done")
        first.commit()
    assert out.read_bytes() == b"done" and (tmp_path / "RUN.mcap.part").read_bytes() == b"a cut-short recording"
    assert _leftovers(tmp_path, "RUN.mcap", "RUN.mcap.part") == []
    with StagedFile(tmp_path / "other.mcap") as staged:
        staged.path.write_bytes(b"half")  # never committed: removed
    assert _leftovers(tmp_path, "RUN.mcap", "RUN.mcap.part") == []


# --- 2. rollout and cases never delete a file they did not create ------------------------------
def test_rollout_keeps_the_part_a_cut_short_flight_left(cut: Path, tmp_path: Path) -> None:
    part = tmp_path / "FLIGHT.mcap.part"
    shutil.copyfile(cut, part)
    before = _sha(part)
    assert _rollout(tmp_path / "FLIGHT.mcap") == 0
    assert part.is_file() and _sha(part) == before
    assert len(read_run(tmp_path / "FLIGHT.mcap").state) == 101
    assert _leftovers(tmp_path, "FLIGHT.mcap", "FLIGHT.mcap.part") == []


def test_rollout_says_it_replaced_an_earlier_run(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    """`birotor rollout --controller pd` writes runs/pd_no_tail.mcap, where `birotor fly` recorded the README's
    first flight: replaced silently before (helper review 2026-12-22)."""
    out = tmp_path / "FLIGHT.mcap"
    assert _rollout(out) == 0
    assert "replaced" not in capsys.readouterr().err
    assert _rollout(out) == 0
    assert capsys.readouterr().err == f"birotor rollout: replaced the previous {out}\n"


def test_cases_keep_the_part_beside_an_episode_and_name_the_file(cut: Path, tmp_path: Path) -> None:
    path = tmp_path / "runs" / "pd_no_tail.mcap"
    path.parent.mkdir()
    part = path.with_name(path.name + ".part")
    shutil.copyfile(cut, part)
    before = _sha(part)
    episode = cases.Episode(case=1, index=0, choice=cases.ControllerChoice("pd", False), start=(1.0, 0, 0, 0, 0, 0),
                            duration=0.5, path=path, seed=None)
    produced = cases.produce_in_process(episode)
    assert produced.path == path and produced.bytes == path.stat().st_size
    assert _sha(part) == before and _leftovers(path.parent, path.name, part.name) == []
    assert _rosbag2_files(path) == ["pd_no_tail.mcap"]  # 5


@pytest.mark.skipif(importlib.util.find_spec("birotor.graph") is None, reason="no ROS graph in this checkout")
def test_cases_via_fly_name_the_file_in_the_record(tmp_path: Path) -> None:
    """One ROS graph (some seconds): fly records into the episode's own RUN.mcap.part, whose record
    names RUN.mcap, with no second .part of cases' own around it."""
    path = tmp_path / "pd_no_tail.mcap"
    episode = cases.Episode(case=1, index=0, choice=cases.ControllerChoice("pd", False), start=(1.0, 0, 0, 0, 0, 0),
                            duration=0.3, path=path, seed=None)
    [produced] = cases.produce_via_fly([episode])
    assert produced.path == path and _rosbag2_files(path) == ["pd_no_tail.mcap"]
    assert _leftovers(tmp_path, path.name) == []


# --- 3. an --out naming an input is refused, the input kept --------------------------------------
@pytest.fixture
def inputs(tmp_path: Path) -> Path:
    for suffix in (".npz", ".json"):
        shutil.copyfile(SHIPPED.with_suffix(suffix), tmp_path / f"p2p_no_tail{suffix}")
    PDGains.default(False).to_yaml(tmp_path / "g.yaml")
    os.link(tmp_path / "g.yaml", tmp_path / "hard.yaml")
    return tmp_path


def _refused(argv: list[str], capsys: pytest.CaptureFixture[str], message: str) -> None:
    assert main(argv) == 1
    err = capsys.readouterr().err.strip()
    assert message in err and "\n" not in err, err


@pytest.mark.parametrize(("extra", "out", "what"), [
    (["--controller", "policy", "--policy", "{d}/p2p_no_tail.npz"], "p2p_no_tail.npz", "--policy file"),
    (["--controller", "policy", "--policy", "{d}/p2p_no_tail.npz"], "p2p_no_tail.json", "--policy description file"),
    (["--controller", "policy", "--policy", "{d}/p2p_no_tail.json"], "p2p_no_tail.npz", "--policy file"),
    (["--controller", "policy", "--policy", "{d}/p2p_no_tail"], "p2p_no_tail.json", "--policy description file"),
    (["--controller", "pd", "--gains", "{d}/g.yaml"], "g.yaml", "--gains file"),
    (["--controller", "pd", "--gains", "{d}/g.yaml"], "hard.yaml", "--gains file"),  # a hard link of it
])
def test_rollout_refuses_an_out_that_is_an_input(inputs: Path, capsys: pytest.CaptureFixture[str],
                                                 monkeypatch: pytest.MonkeyPatch, extra: list[str], out: str,
                                                 what: str) -> None:
    sums = {p.name: _sha(p) for p in inputs.iterdir()}
    _no_simulation(monkeypatch)
    argv = ["rollout", *[a.format(d=inputs) for a in extra], "--duration", "0.5", "--out", str(inputs / out)]
    _refused(argv, capsys, f"--out {inputs / out} is the {what}")
    assert {p.name: _sha(p) for p in inputs.iterdir()} == sums


def test_fly_refuses_an_out_that_is_an_input(inputs: Path) -> None:
    npz, desc, gains = inputs / "p2p_no_tail.npz", inputs / "p2p_no_tail.json", inputs / "g.yaml"
    sums = {p.name: _sha(p) for p in inputs.iterdir()}
    for overrides, what in [
        ({"gains": gains, "out": gains}, "--gains file"),
        ({"controller": "policy", "policy": str(npz), "out": desc}, "--policy description file"),
        ({"swap_at": 0.5, "swap_to": "pd", "swap_gains": gains, "out": inputs / "hard.yaml"}, "--swap-gains file"),
        ({"swap_at": 0.5, "swap_to": "policy", "swap_policy": str(desc), "out": npz}, "--swap-policy file"),
        ({"swap_at": 0.5, "swap_to": "policy", "swap_policy": str(npz), "out": desc}, "--swap-policy description"),
    ]:
        with pytest.raises(ValueError, match=f"is the {what}"):
            fly_cmd.plan_from_args(fly_args(**overrides))
    assert {p.name: _sha(p) for p in inputs.iterdir()} == sums
    # Another --out beside the inputs is a plan as before.
    assert fly_cmd.plan_from_args(fly_args(gains=gains, out=inputs / "run.mcap")).out == inputs / "run.mcap"


# --- 4. an --out that cannot be written is refused before the simulation, by its name ------------
def _no_simulation(monkeypatch: pytest.MonkeyPatch) -> None:
    import controller_nodes.runner

    def must_not_run(*_args: object, **_kwargs: object) -> None:
        raise AssertionError("simulated although the run could not be written")

    monkeypatch.setattr(controller_nodes.runner, "run", must_not_run)


@pytest.mark.parametrize(("out", "message"), [
    ("{d}/afile/x.mcap", "cannot write --out {d}/afile/x.mcap: its directory {d}/afile is not a directory"),
    ("/proc/x.mcap", "cannot write --out /proc/x.mcap: cannot create a file in /proc"),
])
def test_rollout_to_an_unwritable_out_fails_before_simulating(tmp_path: Path, capsys: pytest.CaptureFixture[str],
                                                              monkeypatch: pytest.MonkeyPatch, out: str,
                                                              message: str) -> None:
    (tmp_path / "afile").write_text("a file, not a directory")
    _no_simulation(monkeypatch)
    _refused(["rollout", "--controller", "pd", "--duration", "3600", "--out", out.format(d=tmp_path)], capsys,
             message.format(d=tmp_path))


def test_rollout_into_a_directory_it_may_not_write_names_the_out(tmp_path: Path, capsys: pytest.CaptureFixture[str],
                                                                 monkeypatch: pytest.MonkeyPatch) -> None:
    # (chmod does not stop root, who runs some test machines: the refusal is what mkdtemp raises)
    import tempfile

    def denied(*_args: object, **kwargs: object) -> str:
        raise PermissionError(13, "Permission denied", str(Path(str(kwargs["dir"])) / ".x.tmp"))

    monkeypatch.setattr(tempfile, "mkdtemp", denied)
    _no_simulation(monkeypatch)
    out = tmp_path / "x.mcap"
    _refused(["rollout", "--controller", "pd", "--out", str(out)], capsys,
             f"cannot write --out {out}: cannot create a file in {tmp_path} (Permission denied)")
    assert capsys.readouterr().err == "" and ".part" not in str(out) and _leftovers(tmp_path) == []


def test_fly_names_an_out_whose_directory_cannot_be_made(tmp_path: Path) -> None:
    (tmp_path / "afile").write_text("a file, not a directory")
    out = tmp_path / "afile" / "x.mcap"
    plan = fly_cmd.plan_from_args(fly_args(out=out))
    with pytest.raises(ValueError, match=f"cannot write --out {out}: its directory {out.parent} is not a directory"):
        fly_cmd.fly(plan, tmp_path / "work")  # before any process starts
    assert not (tmp_path / "work").exists()


# --- 5. the rosbag2 record names the final file -------------------------------------------------
def test_the_rosbag2_record_of_a_rollout_names_its_file(tmp_path: Path) -> None:
    out = tmp_path / "FLIGHT.mcap"
    assert _rollout(out) == 0
    assert _rosbag2_files(out) == ["FLIGHT.mcap"]


# --- 6. recover's wording -----------------------------------------------------------------------
def test_recover_into_a_directory_writes_the_default_name_there(cut: Path, tmp_path: Path,
                                                                capsys: pytest.CaptureFixture[str]) -> None:
    src = tmp_path / "RUN.mcap.part"
    shutil.copyfile(cut, src)
    outdir = tmp_path / "outdir"
    outdir.mkdir()
    assert main(["recover", str(src), "-o", str(outdir)]) == 0
    fixed = outdir / "RUN.recovered.mcap"
    assert f"-> {fixed}" in capsys.readouterr().out and _rosbag2_files(fixed) == ["RUN.recovered.mcap"]
    assert [p.name for p in outdir.iterdir()] == ["RUN.recovered.mcap"]
    _refused(["recover", str(src), "-o", str(outdir)], capsys, f"{fixed} exists; pass --force")
    assert main(["recover", str(src), "-o", str(outdir), "--force"]) == 0
    with pytest.raises(ValueError, match="is a directory: choose an output file"):
        recover(src, outdir, overwrite=True)  # the function itself writes files only


def test_recover_names_an_output_whose_directory_is_missing(cut: Path, tmp_path: Path,
                                                            capsys: pytest.CaptureFixture[str]) -> None:
    out = tmp_path / "nonexistent" / "dir" / "x.mcap"
    _refused(["recover", str(cut), "-o", str(out)], capsys,
             f"cannot write output {out}: its directory {out.parent} does not exist")
    assert not (tmp_path / "nonexistent").exists()


def test_recover_says_the_input_must_be_a_regular_file(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    fifo = tmp_path / "pipe"
    os.mkfifo(fifo)  # what `cat x | birotor recover /dev/stdin` reads
    _refused(["recover", str(fifo), "-o", str(tmp_path / "x.mcap")], capsys,
             f"{fifo}: not a regular file (a pipe or a device?): a run file is read by seeking")
    _refused(["recover", str(tmp_path)], capsys, f"{tmp_path}: is a directory, not a run file")  # as eval says
    _refused(["recover", str(tmp_path / "nope.mcap")], capsys, f"{tmp_path / 'nope.mcap'}: no such file")
    assert _leftovers(tmp_path, "pipe") == []


# --- 7. and 8. what rollout prints ---------------------------------------------------------------
def test_rollout_says_settling_time_x_is_undefined_where_eval_does(tmp_path: Path,
                                                                    capsys: pytest.CaptureFixture[str]) -> None:
    out = tmp_path / "x0.mcap"
    assert _rollout(out, "--start", "0", "1") == 0
    assert "settling_time_x undefined (p_x starts at the goal)" in capsys.readouterr().out
    assert any("settling_time_x is undefined" in p for p in evaluate(read_run(out))["problems"])
    assert _rollout(tmp_path / "g.mcap", "--start", "1", "1", "--goal", "1", "0") == 0  # at the goal's p_x
    assert "settling_time_x undefined" in capsys.readouterr().out
    assert _rollout(tmp_path / "x2.mcap", "--start", "2", "0") == 0
    assert "settling_time_x never ->" in capsys.readouterr().out  # 1 s is too short to settle from 2 m


@pytest.mark.parametrize(("value", "shown"), [("3600.001", "3600.001"), ("3600.0000001", "3600.0000001"),
                                              ("1e9", "1000000000")])
def test_a_too_long_duration_is_shown_as_given(tmp_path: Path, capsys: pytest.CaptureFixture[str],
                                               value: str, shown: str) -> None:
    _refused(["rollout", "--controller", "pd", "--duration", value, "--out", str(tmp_path / "x.mcap")], capsys,
             f"--duration {shown} s is more than a rollout holds (3600 s, kept in memory)")
    assert _leftovers(tmp_path) == []


def test_fly_shows_a_too_long_duration_as_given() -> None:
    with pytest.raises(ValueError, match=r"--duration 1000000000\.5 s is more than a run's sim time can count"):
        fly_cmd.plan_from_args(fly_args(duration=1e9 + 0.5))
