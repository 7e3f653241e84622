"""What a user of the command line meets: one-line errors for unreasonable options, run names that
stay apart in ``birotor eval``, which controller flew, typed ``fly --json`` figures, a quiet exit
when the reader of our output goes away, and nothing written by a refused ``train --resume``.
No ROS graph is started here."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from birotor import cli
from birotor.commands.evaluate import distinct_names, table
from birotor.commands.fly import FlyResult, graph_summary
from controller_nodes.pd import PDController, PDGains
from controller_nodes.runner import PROGRESS_EVERY, run
from runlog.metrics import controller_label, evaluate
from runlog.reader import read_run
from sim_node.params import VehicleParams


def _rollout(tmp_path: Path, *extra: str, name: str = "r.mcap") -> Path:
    out = tmp_path / name
    assert cli.main(["rollout", "--controller", "pd", "--duration", "1", "--out", str(out), *extra]) == 0
    return out


@pytest.mark.parametrize(("argv", "message"), [
    (["--duration", "1e9"], "is more than a rollout holds"),
    (["--duration", "0.001"], "shorter than one step"),
    (["--duration", "1e308"], "is more than a rollout holds"),
    (["--seed", "-5"], "--seed must be a non-negative integer, got -5"),
    (["--start", "4.99", "5.01"], "outside the box of +-5 m in x and in y around the goal"),
    (["--start", "0", "0", "--goal", "nan", "0"], "--goal must be finite"),
])
def test_unreasonable_rollout_options_are_one_line_errors(
    tmp_path: Path, capsys: pytest.CaptureFixture[str], argv: list[str], message: str
) -> None:
    out = tmp_path / "x.mcap"
    assert cli.main(["rollout", "--controller", "pd", "--out", str(out), *argv]) == 1
    err = capsys.readouterr().err.strip()
    assert message in err and "\n" not in err and err.startswith("birotor rollout: error:")
    assert not out.exists()


def test_progress_is_reported_while_a_long_rollout_runs() -> None:
    calls: list[int] = []
    vehicle = VehicleParams.no_tail()
    traj = run(PDController(vehicle, PDGains.default(False)), np.array([1.0, 0, 0, 0, 0, 0]), duration=25.0,
               progress=calls.append)
    assert calls == list(range(PROGRESS_EVERY, len(traj.times), PROGRESS_EVERY))


def test_runs_with_the_same_file_name_keep_apart(tmp_path: Path) -> None:
    a = _rollout(tmp_path / "exp1", name="pd.mcap")
    b = _rollout(tmp_path / "exp2", name="pd.mcap")
    assert distinct_names([a, b, a]) == ["exp1/pd.mcap", "exp2/pd.mcap", "exp1/pd.mcap#2"]
    assert distinct_names([a, tmp_path / "other.mcap"]) == ["pd.mcap", "other.mcap"]
    plots = tmp_path / "plots"
    assert cli.main(["eval", str(a), str(b), "--plots", str(plots)]) == 0
    assert {p.name for p in plots.glob("*_states.png")} == {"exp1_pd_states.png", "exp2_pd_states.png"}
    header = table([evaluate(read_run(a)), evaluate(read_run(b))]).splitlines()[0]
    assert "exp1/pd.mcap" in header and "exp2/pd.mcap" in header


def test_the_controller_that_flew_is_named() -> None:
    pd = {"type": "pd", "gains": {}}
    policy = {"type": "policy", "file": "p2p_no_tail.npz", "sha256": "0" * 64}
    assert controller_label({"controller": pd}) == "pd"
    assert controller_label({"controller": policy}) == "policy p2p_no_tail"
    assert controller_label({"controller": pd, "swap": {"at": 1.5, "to": "policy", "controller": policy}}) == \
        "pd, then policy p2p_no_tail from 1.5 s"
    assert controller_label({}) == "unknown"
    other = {"type": "pd", "gains": {"k_px": 1.5}}
    assert controller_label({"controller": pd, "swap": {"at": 2.0, "to": "pd_2", "controller": other}}) == \
        "pd, then pd with other gains from 2 s"
    assert controller_label({"controller": pd, "swap": {"at": 2.0, "to": "pd_2", "controller": pd}}) == \
        "pd, then pd from 2 s"
    # what birotor train writes is policy.npz: named by its run folder, so that two trainings differ
    trained = {"type": "policy", "file": "policy.npz", "path": "/r/runs/train/vanilla_notail_state_s1/policy.npz"}
    assert controller_label({"controller": trained}) == "policy vanilla_notail_state_s1/policy"


def test_eval_json_says_which_weights_flew(tmp_path: Path) -> None:
    result = evaluate(read_run(_rollout(tmp_path, "--controller", "policy", "--policy", "p2p_no_tail")))
    assert result["policy"]["file"] == "p2p_no_tail.npz" and len(result["policy"]["sha256"]) == 64
    assert evaluate(read_run(_rollout(tmp_path / "pd")))["policy"] is None


def test_a_start_at_the_goal_says_why_there_is_no_settling_time(tmp_path: Path) -> None:
    result = evaluate(read_run(_rollout(tmp_path, "--start", "0", "0")))
    assert result["settling_time_x"] is None and result["settling_time"] is None
    assert any("p_x starts at the goal" in p for p in result["problems"])
    assert any("the start is the goal" in p for p in result["problems"])
    moved = evaluate(read_run(_rollout(tmp_path, "--start", "0", "1", name="y.mcap")))
    assert [p for p in moved["problems"] if "undefined" in p] == ["p_x starts at the goal: settling_time_x is "
                                                                   "undefined (a band of 2 % of 0 m)"]


def test_fly_json_graph_figures_are_numbers(tmp_path: Path) -> None:
    final = {"steps": "400", "late_steps": "0", "stale_replies": "1", "rejected_commands": "2",
             "clamped_commands": "0", "motor_cut_steps": "3", "missed_steps": "0", "steps_per_second": "1234.5",
             "latency_p99_ms": "1.2500", "jitter_p99_ms": "nan"}
    result = FlyResult(out=tmp_path / "x.mcap", domain_id=7, wall_time=1.23456, exit_codes={}, rss_mb={}, pids={})
    g = graph_summary(final, "realtime", result)
    assert g["steps"] == 400 and g["motor_cut_steps"] == 3 and g["rejected_commands"] == 2
    assert g["steps_per_second"] == 1234.5 and g["latency_p99_ms"] == 1.25 and g["wall_time"] == 1.235
    assert g["latency_p50_ms"] is None and g["jitter_p99_ms"] != g["jitter_p99_ms"]  # missing -> None; nan stays nan
    assert graph_summary({}, "lockstep", result)["steps"] is None


@pytest.mark.parametrize("unbuffered", ["", "1"])
def test_a_closed_pipe_ends_eval_quietly(tmp_path: Path, unbuffered: str) -> None:
    runs = [str(_rollout(tmp_path, name=f"r{i}.mcap")) for i in range(3)]
    env = {k: v for k, v in os.environ.items() if k != "PYTHONUNBUFFERED"}
    if unbuffered:
        env["PYTHONUNBUFFERED"] = unbuffered
    proc = subprocess.Popen([sys.executable, "-m", "birotor.cli", "eval", *runs], stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE, env=env)
    assert proc.stdout is not None and proc.stderr is not None
    proc.stdout.close()  # as `| head -0` does
    err = proc.stderr.read().decode()
    assert proc.wait(timeout=60) == 141  # as a process ended by SIGPIPE
    assert err == ""


def test_a_broken_pipe_elsewhere_is_still_an_error(monkeypatch: pytest.MonkeyPatch,
                                                   capsys: pytest.CaptureFixture[str]) -> None:
    from birotor.commands import evaluate as evaluate_cmd

    def broken(_args: object) -> int:
        raise BrokenPipeError(32, "Broken pipe (a socket of the command's own)")

    monkeypatch.setattr(evaluate_cmd, "run", broken)
    assert cli.main(["eval", "x.mcap"]) == 1
    assert "birotor eval: error:" in capsys.readouterr().err


def test_train_resume_from_a_non_checkpoint_writes_nothing(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    not_zip = _rollout(tmp_path)
    out = tmp_path / "train"
    assert cli.main(["train", "--strategy", "vanilla", "--timesteps", "1000", "--resume", str(not_zip),
                     "--out", str(out), "--no-progress"]) == 1
    err = capsys.readouterr().err
    assert "is not a stable-baselines3 checkpoint" in err and "\n" not in err.strip()
    assert not out.exists()


def test_bench_without_a_name_asks_for_one(capsys) -> None:
    """argparse called the benchmark's options required too (helper review 2026-12-22)."""
    from birotor.cli import main

    assert main(["bench"]) == 2
    err = capsys.readouterr().err
    assert err.endswith("birotor bench: error: name a benchmark: sim, converge, loop, train, soak\n"), err
    assert "options" not in err


def test_a_large_run_file_is_announced_before_it_is_read(tmp_path: Path, capsys, monkeypatch) -> None:
    """eval of a long flight's file takes a minute or two: it says so first (on stderr, stdout stays the table)."""
    from birotor.commands import evaluate as evaluate_cmd

    run = _rollout(tmp_path)
    capsys.readouterr()
    assert cli.main(["eval", str(run)]) == 0
    assert "reading" not in capsys.readouterr().err  # small: nothing said
    monkeypatch.setattr(evaluate_cmd, "LARGE_RUN_BYTES", 1)
    assert cli.main(["eval", str(run)]) == 0
    captured = capsys.readouterr()
    assert captured.err.startswith(f"birotor eval: reading {run} (") and "reading" not in captured.out


@pytest.mark.parametrize("argv", [
    ["rollout", "--controller", "pd", "--duration", "3000", "--out", "{out}/run.mcap"],
    ["tune-pd", "--particles", "4", "--iterations", "1000", "--nm-evals", "10", "--starts", "2", "--workers", "1",
     "--out", "{out}/gains.yaml"],
    ["cases", "2", "--controllers", "pd", "--vehicles", "no_tail", "--jobs", "2", "--no-plots", "--out", "{out}/c2"],
], ids=["rollout", "tune-pd", "cases"])
def test_sigterm_cleans_up_as_ctrl_c_does(tmp_path: Path, argv: list[str]) -> None:
    """A student's walkthrough (2026-12-22): `kill -TERM` (or `timeout`) left hidden staging folders
    (.run.mcap.XXXX.tmp, .gains.yaml.XXXX.tmp, .cases-staging.XXXX.tmp) and tune-pd printed no gains.
    Now SIGTERM stops a command as Ctrl-C does: cleaned up, `terminated`, exit 143."""
    import time

    proc = subprocess.Popen([sys.executable, "-m", "birotor.cli", *[a.format(out=tmp_path) for a in argv]],
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        deadline = time.monotonic() + 120
        while not list(tmp_path.rglob(".*.tmp")) and proc.poll() is None and time.monotonic() < deadline:
            time.sleep(0.05)
        assert list(tmp_path.rglob(".*.tmp")), f"never under way (exit {proc.poll()})"
        time.sleep(0.5)
        proc.send_signal(signal.SIGTERM)
        out, err = proc.communicate(timeout=120)
    finally:
        if proc.poll() is None:
            proc.kill()
    assert proc.returncode == 143 and "terminated" in err, (proc.returncode, err[-2000:])
    assert not list(tmp_path.rglob(".*.tmp")), list(tmp_path.rglob("*"))
    assert "Traceback" not in err, err[-2000:]
    if argv[0] == "tune-pd":
        assert "k_px" in out + err  # the best gains so far, as on Ctrl-C
