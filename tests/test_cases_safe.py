"""``birotor cases`` into an occupied ``--out``: a completed run leaves exactly its own outputs, an
interrupted or failed one leaves the folder as it was (birotor.cases.StagedOutput)."""

from __future__ import annotations

import importlib.util
import json
import os
import signal
from pathlib import Path

import pytest

from birotor import cases
from birotor.cli import main
from runlog.metrics import evaluate
from runlog.reader import read_run

FAST = ["--controllers", "pd", "--vehicles", "no_tail", "--duration", "0.5"]


def _snapshot(root: Path) -> dict[str, bytes | None]:
    """Every file (bytes) and directory (None) under ``root``, by relative path."""
    return {str(p.relative_to(root)): (p.read_bytes() if p.is_file() else None) for p in sorted(root.rglob("*"))}


def _leftovers(out: Path) -> list[str]:
    return sorted(p.name for p in out.iterdir() if p.name.startswith((cases.STAGING_PREFIX, cases.PREVIOUS_PREFIX)))


def _case2(out: Path, tmp_path: Path, *extra: str) -> list[str]:
    return ["cases", "2", "--out", str(out), "--policy-dir", str(tmp_path), *FAST, *extra]


def _user_folder(out: Path) -> None:
    """What the reviewer's user had in --out: a report, results and a run of their own, plus other
    outputs of an earlier case run and a note of their own."""
    (out / "runs").mkdir(parents=True)
    (out / "plots").mkdir()
    (out / "rollout_reference").mkdir()
    (out / "report.md").write_text("user's report")
    (out / "results.json").write_text('{"user": true}')
    (out / "runs" / "pd_no_tail.mcap").write_bytes(b"user's run")
    (out / "runs" / "pd_tail.mcap").write_bytes(b"stale run")
    (out / "plots" / "old.png").write_bytes(b"stale plot")
    (out / "rollout_reference" / "pd_no_tail.mcap").write_bytes(b"stale reference")
    (out / "notes.txt").write_text("my notes")


def test_rerun_leaves_exactly_its_outputs_and_keeps_other_files(tmp_path, capsys):
    out = tmp_path / "user"
    _user_folder(out)
    assert main(["cases", "1", "--out", str(out), "--policy-dir", str(tmp_path), *FAST, "--no-plots"]) == 0
    said = capsys.readouterr().out  # not silently: the previous outputs it replaced are named
    assert f"replaced the previous runs/, plots/, rollout_reference/, results.json, report.md in {out}" in said
    assert sorted(p.name for p in out.iterdir()) == ["notes.txt", "report.md", "results.json", "runs"]
    assert (out / "notes.txt").read_text() == "my notes"
    assert [p.name for p in (out / "runs").iterdir()] == ["pd_no_tail.mcap"]
    run = out / "runs" / "pd_no_tail.mcap"
    m = evaluate(read_run(run))
    data = json.loads((out / "results.json").read_text())
    assert data["runs"]["pd_no_tail"][0]["file"] == str(run)
    assert data["runs"]["pd_no_tail"][0]["total_reward"] == m["total_reward"]
    report = (out / "report.md").read_text()
    assert f"--out {out}" in report and "`runs/`" in report and "`pd_no_tail.mcap`" in report
    assert cases.STAGING_PREFIX not in report + (out / "results.json").read_text()


def test_report_links_name_the_final_places(tmp_path):
    out = tmp_path / "c1"
    options = cases.CaseOptions(case=1, out=out, controllers=("pd",), vehicles=("no_tail",), duration=0.5,
                                policy_dir=tmp_path, command=f"birotor cases 1 --out {out}")
    result = cases.run_case(options, log=lambda *a, **k: None)
    assert result.report == out / "report.md" and result.results_json == out / "results.json"
    assert result.runs == [out / "runs" / "pd_no_tail.mcap"] and result.runs[0].is_file()
    assert result.plots and all(p.parent == out / "plots" and p.is_file() for p in result.plots)
    report = result.report.read_text()
    links = [line[line.index("](") + 2:-1] for line in report.splitlines() if line.startswith("![")]
    assert sorted(links) == sorted(str(p.relative_to(out)) for p in result.plots)
    assert cases.STAGING_PREFIX not in report and not _leftovers(out)


def test_ctrl_c_during_a_rerun_keeps_the_previous_outputs(tmp_path, capsys, monkeypatch):
    out = tmp_path / "c2"
    assert main(_case2(out, tmp_path, "--episodes", "3", "--seed", "6316")) == 0
    before = _snapshot(out)
    original = cases.produce_in_process
    flown: list[int] = []

    def interrupted(episode):
        if len(flown) == 2:
            raise KeyboardInterrupt
        flown.append(episode.index)
        return original(episode)

    monkeypatch.setattr(cases, "produce_in_process", interrupted)
    assert main(_case2(out, tmp_path, "--episodes", "3", "--seed", "1")) == 130
    capsys.readouterr()
    assert flown == [0, 1]
    assert _snapshot(out) == before  # seed 6316's runs, report and results, byte for byte
    assert not _leftovers(out)


def test_a_failed_run_keeps_the_previous_outputs(tmp_path, capsys, monkeypatch):
    out = tmp_path / "c2"
    assert main(_case2(out, tmp_path, "--episodes", "2")) == 0
    before = _snapshot(out)

    def broken(*args, **kwargs):
        raise OSError(28, "No space left on device")

    monkeypatch.setattr(cases, "_report", broken)  # everything flown and plotted, then the report fails
    assert main(_case2(out, tmp_path, "--episodes", "3", "--no-plots")) == 1
    assert "No space left on device" in capsys.readouterr().err
    assert _snapshot(out) == before and not _leftovers(out)


def test_fewer_episodes_and_no_plots_leave_nothing_stale(tmp_path, capsys):
    out = tmp_path / "c2"
    assert main(_case2(out, tmp_path, "--episodes", "3")) == 0
    assert len(list((out / "runs").glob("*.mcap"))) == 3 and (out / "plots").is_dir()
    assert main(_case2(out, tmp_path, "--episodes", "2", "--seed", "5", "--no-plots")) == 0
    capsys.readouterr()
    assert sorted(p.name for p in (out / "runs").iterdir()) == ["pd_no_tail_ep000.mcap", "pd_no_tail_ep001.mcap"]
    assert not (out / "plots").exists()
    data = json.loads((out / "results.json").read_text())
    assert [r["file"] for r in data["runs"]["pd_no_tail"]] == [str(p) for p in sorted((out / "runs").iterdir())]
    assert "--episodes 2 --seed 5" in (out / "report.md").read_text()
    assert not _leftovers(out)


def test_a_failed_swap_puts_the_previous_outputs_back(tmp_path, monkeypatch):
    out = tmp_path / "out"
    _user_folder(out)
    before = _snapshot(out)
    staged = cases.StagedOutput(out)
    (staged.dir / "runs").mkdir()
    (staged.dir / "runs" / "pd_no_tail.mcap").write_bytes(b"new run")
    (staged.dir / "results.json").write_text("{}")
    (staged.dir / "report.md").write_text("new report")
    real = os.replace

    def failing(src, dst):
        if Path(dst) == out / "report.md" and Path(src).parent == staged.dir:
            raise OSError(5, "Input/output error")
        real(src, dst)

    monkeypatch.setattr(os, "replace", failing)
    with staged, pytest.raises(OSError, match="Input/output error"):
        staged.commit()
    monkeypatch.undo()
    assert _snapshot(out) == before and not _leftovers(out)


@pytest.mark.parametrize("sig", [signal.SIGINT, signal.SIGTERM])
def test_ctrl_c_while_swapping_is_held_until_the_swap_is_done(sig):
    done = []
    before = {s: signal.getsignal(s) for s in (signal.SIGINT, signal.SIGTERM)}
    with pytest.raises(KeyboardInterrupt):
        with cases._signals_deferred():
            os.kill(os.getpid(), sig)
            done.append(True)  # not cut short
    assert done == [True]
    assert {s: signal.getsignal(s) for s in (signal.SIGINT, signal.SIGTERM)} == before  # put back


def test_unwritable_out_is_a_one_line_error_before_any_work(tmp_path, capsys, monkeypatch):
    def no_work(*args, **kwargs):
        raise AssertionError("flew although --out cannot be written")

    monkeypatch.setattr(cases, "produce", no_work)
    blocker = tmp_path / "afile"
    blocker.write_text("x")
    assert main(["cases", "1", "--out", str(blocker / "out"), "--policy-dir", str(tmp_path), *FAST]) == 1
    err = capsys.readouterr().err
    assert f"cannot write --out {blocker / 'out'}" in err and err.count("\n") == 1 and "Traceback" not in err

    def denied(*args, **kwargs):  # (the tests may run as root, for whom no mode bit denies anything)
        raise PermissionError(13, "Permission denied")

    monkeypatch.setattr(cases.tempfile, "mkdtemp", denied)
    out = tmp_path / "new" / "out"
    assert main(["cases", "1", "--out", str(out), "--policy-dir", str(tmp_path), *FAST]) == 1
    err = capsys.readouterr().err
    assert err == f"birotor cases: error: cannot write --out {out}: Permission denied\n"
    assert not (tmp_path / "new").exists()  # the directories it made for --out are removed again


def test_a_second_run_into_the_same_out_is_refused_while_the_first_holds_it(tmp_path, capsys, monkeypatch):
    def no_work(*args, **kwargs):
        raise AssertionError("flew although another run holds --out")

    out = tmp_path / "user"
    _user_folder(out)
    before = _snapshot(out)
    with cases.StagedOutput(out):  # the first run, still working
        monkeypatch.setattr(cases, "produce", no_work)
        assert main(_case2(out, tmp_path)) == 1
        err = capsys.readouterr().err
        assert err == (f"birotor cases: error: --out {out} is in use by another `birotor cases` run (it holds the "
                       "folder's lock until its outputs are in place): wait for it, or give another --out\n")
    assert _snapshot(out) == before and not _leftovers(out)
    monkeypatch.undo()
    assert main(_case2(out, tmp_path)) == 0  # the lock went with the first run
    assert not _leftovers(out)


def test_folders_a_killed_run_left_are_named_and_kept(tmp_path, capsys):
    out = tmp_path / "user"
    _user_folder(out)
    (out / (cases.PREVIOUS_PREFIX + "abc.tmp") / "runs").mkdir(parents=True)  # killed mid-swap: the old runs/
    (out / (cases.STAGING_PREFIX + "def.tmp") / "runs").mkdir(parents=True)
    (out / (cases.STAGING_PREFIX + "def.tmp") / "runs" / "pd_no_tail.mcap.part").write_bytes(b"partial")
    assert main(_case2(out, tmp_path)) == 0
    text = capsys.readouterr().out
    for name in (cases.PREVIOUS_PREFIX + "abc.tmp", cases.STAGING_PREFIX + "def.tmp"):
        assert f"note: {out / name} is left from a `birotor cases` run that was killed" in text, text
    assert _leftovers(out) == [cases.PREVIOUS_PREFIX + "abc.tmp", cases.STAGING_PREFIX + "def.tmp"]
    assert (out / (cases.STAGING_PREFIX + "def.tmp") / "runs" / "pd_no_tail.mcap.part").read_bytes() == b"partial"


@pytest.mark.skipif(importlib.util.find_spec("birotor.graph") is None,
                    reason="birotor/graph.py (the ROS graph of `birotor fly`) is not in this checkout yet")
def test_via_fly_into_an_occupied_out(tmp_path, capsys):
    out = tmp_path / "user"
    _user_folder(out)
    assert main(["cases", "1", "--via", "fly", "--out", str(out), "--policy-dir", str(tmp_path), *FAST,
                 "--no-plots"]) == 0
    capsys.readouterr()
    assert sorted(p.name for p in out.iterdir()) == ["notes.txt", "report.md", "results.json", "rollout_reference",
                                                     "runs"]
    assert [p.name for p in (out / "runs").iterdir()] == ["pd_no_tail.mcap"]  # no RUN.mcap.part left
    assert [p.name for p in (out / "rollout_reference").iterdir()] == ["pd_no_tail.mcap"]
    assert "EQUAL the in-process runs" in (out / "report.md").read_text()
    data = json.loads((out / "results.json").read_text())
    assert data["modes"] == ["ros_graph"]
    [row] = data["fly_vs_rollout"]
    assert (row["fly"], row["rollout"]) == (str(out / "runs" / "pd_no_tail.mcap"),
                                            str(out / "rollout_reference" / "pd_no_tail.mcap"))
    assert read_run(out / "runs" / "pd_no_tail.mcap").metadata["mode"] == "ros_graph"
