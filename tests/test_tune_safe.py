"""``birotor tune-pd``: bad --out / options / --start are refused before any tuning and lose
nothing; the result survives a failed write and an interrupted search is not lost silently.

Fast: the search is replaced by a stub where only the command's handling is under test, and
the real tuner runs on a tiny budget otherwise.
"""

from __future__ import annotations

import errno
import io
import os
import stat
from dataclasses import replace
from pathlib import Path

import pytest

import birotor.commands.tune_pd as tune_pd
import training.pd_tuner as pd_tuner
from birotor.cli import main
from controller_nodes.pd import PDGains
from training.pd_tuner import TunerConfig, TuneResult, tune

TINY = ["--particles", "2", "--iterations", "1", "--starts", "1", "--duration", "0.2", "--nm-evals", "0"]
TUNED = replace(PDGains.thesis(False), k_px=4.5)


def _result(config: TunerConfig, start: PDGains) -> TuneResult:
    return TuneResult(gains=TUNED, reward=10.0, objective=10.0, settling=1.5, start_gains=start,
                      start_reward=5.0, start_settling=None)


@pytest.fixture
def stub(monkeypatch: pytest.MonkeyPatch) -> list[TunerConfig]:
    """Replace the search with an instant one; the configs it was called with."""
    calls: list[TunerConfig] = []

    def fake(config: TunerConfig, start: PDGains) -> TuneResult:
        calls.append(config)
        return _result(config, start)

    monkeypatch.setattr(tune_pd, "tune", fake)
    return calls


@pytest.fixture
def no_search(monkeypatch: pytest.MonkeyPatch) -> None:
    def fail(*_: object) -> None:
        raise AssertionError("the search must not start")

    monkeypatch.setattr(tune_pd, "tune", fail)


def _listing(path: Path) -> dict[str, str]:
    """Names and contents (or link targets / kinds) of what is in ``path``."""
    out = {}
    for p in sorted(path.iterdir()):
        if p.is_symlink():
            out[p.name] = "-> " + os.readlink(p)
        elif p.is_file():
            out[p.name] = p.read_text()
        else:
            out[p.name] = oct(p.lstat().st_mode)
    return out


# --- item 1: what --out may be ----------------------------------------------------------------
def test_dev_null_is_refused_and_stays_a_device(no_search: None, capsys: pytest.CaptureFixture[str]) -> None:
    assert stat.S_ISCHR(os.stat("/dev/null").st_mode)
    assert main(["tune-pd", *TINY, "--out", "/dev/null"]) == 1
    err = capsys.readouterr().err
    assert "--out /dev/null exists and is a character device, not a regular file" in err
    assert err.count("\n") == 1 and "Traceback" not in err
    assert stat.S_ISCHR(os.stat("/dev/null").st_mode)


@pytest.mark.parametrize("kind", ["fifo", "dangling_link", "link_to_fifo", "directory", "link_to_directory"])
def test_special_outputs_are_refused(kind: str, tmp_path: Path, no_search: None,
                                     capsys: pytest.CaptureFixture[str]) -> None:
    out = tmp_path / "g.yaml"
    if kind in ("fifo", "link_to_fifo"):
        os.mkfifo(tmp_path / "fifo")
    if kind in ("directory", "link_to_directory"):
        (tmp_path / "dir").mkdir()
    if kind == "fifo":
        out = tmp_path / "fifo"
    elif kind == "directory":
        out = tmp_path / "dir"
    else:
        out.symlink_to({"dangling_link": "nowhere", "link_to_fifo": "fifo", "link_to_directory": "dir"}[kind])
    before = _listing(tmp_path)
    assert main(["tune-pd", *TINY, "--out", str(out)]) == 1
    err = capsys.readouterr().err
    assert f"--out {out}" in err and err.count("\n") == 1
    assert _listing(tmp_path) == before


def test_a_link_to_a_regular_file_is_written_through(tmp_path: Path, stub: list[TunerConfig],
                                                     capsys: pytest.CaptureFixture[str]) -> None:
    (tmp_path / "real.yaml").write_text("k_px: 3\n")
    link = tmp_path / "link.yaml"
    link.symlink_to("real.yaml")
    assert main(["tune-pd", *TINY, "--out", str(link)]) == 0
    assert link.is_symlink() and os.readlink(link) == "real.yaml"
    assert PDGains.from_yaml(tmp_path / "real.yaml", tail=False) == TUNED
    assert f"--out {link}" in (tmp_path / "real.yaml").read_text()  # the command as given
    assert sorted(p.name for p in tmp_path.iterdir()) == ["link.yaml", "real.yaml"]
    assert f"wrote {link} (-> {tmp_path / 'real.yaml'})" in capsys.readouterr().out


@pytest.mark.parametrize("how", ["same_path", "symlink", "hard_link", "relative"])
def test_out_naming_the_start_file_is_refused(how: str, tmp_path: Path, no_search: None,
                                              monkeypatch: pytest.MonkeyPatch,
                                              capsys: pytest.CaptureFixture[str]) -> None:
    start = tmp_path / "start.yaml"
    PDGains.thesis(False).to_yaml(start, tail=False)
    text = start.read_text()
    out = start
    if how == "symlink":
        out = tmp_path / "link.yaml"
        out.symlink_to(start)
    elif how == "hard_link":
        out = tmp_path / "hard.yaml"
        os.link(start, out)
    elif how == "relative":
        monkeypatch.chdir(tmp_path)
        out = Path("./start.yaml")
    assert main(["tune-pd", *TINY, "--start", str(start), "--out", str(out)]) == 1
    err = capsys.readouterr().err
    assert f"--out {out} is the --start file {start}" in err and err.count("\n") == 1
    assert start.read_text() == text


def test_an_existing_regular_out_is_replaced(tmp_path: Path, stub: list[TunerConfig]) -> None:
    """As regenerating the shipped gains does (README)."""
    out = tmp_path / "pd_gains_no_tail.yaml"
    PDGains.thesis(False).to_yaml(out, tail=False)
    assert main(["tune-pd", "--seed", "0", *TINY, "--out", str(out)]) == 0
    assert PDGains.from_yaml(out, tail=False) == TUNED
    assert "# command: birotor tune-pd --seed 0 " in out.read_text()
    assert [p.name for p in tmp_path.iterdir()] == [out.name]


# --- item 2: the temporary name ---------------------------------------------------------------
def test_a_file_named_like_the_old_temporary_is_untouched(tmp_path: Path, stub: list[TunerConfig]) -> None:
    out = tmp_path / "g.yaml"
    (tmp_path / "g.yaml.tmp").write_text("mine\n")
    assert main(["tune-pd", *TINY, "--out", str(out)]) == 0
    assert (tmp_path / "g.yaml.tmp").read_text() == "mine\n"
    assert sorted(p.name for p in tmp_path.iterdir()) == ["g.yaml", "g.yaml.tmp"]


def test_a_failing_search_leaves_nothing_behind(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    def boom(*_: object) -> None:
        raise ValueError("search failed")

    monkeypatch.setattr(tune_pd, "tune", boom)
    (tmp_path / "g.yaml").write_text("old\n")
    assert main(["tune-pd", *TINY, "--out", str(tmp_path / "g.yaml")]) == 1
    assert _listing(tmp_path) == {"g.yaml": "old\n"}


# --- item 3: writability up front, gains printed before writing -------------------------------
@pytest.mark.skipif(not os.path.isdir("/proc/self"), reason="needs Linux /proc")
def test_unwritable_directory_is_refused_before_the_search(no_search: None,
                                                           capsys: pytest.CaptureFixture[str]) -> None:
    assert main(["tune-pd", *TINY, "--out", "/proc/x.yaml"]) == 1
    err = capsys.readouterr().err
    assert "cannot write --out /proc/x.yaml" in err and ".tmp" not in err and err.count("\n") == 1


def test_missing_folders_are_made_as_rollout_and_fly_make_them(tmp_path: Path, stub: list[TunerConfig],
                                                              capsys: pytest.CaptureFixture[str]) -> None:
    out = tmp_path / "missing" / "deeper" / "g.yaml"
    assert main(["tune-pd", *TINY, "--out", str(out)]) == 0
    assert PDGains.from_yaml(out, tail=False) == TUNED
    assert [p.name for p in out.parent.iterdir()] == ["g.yaml"]
    assert f"wrote {out}" in capsys.readouterr().out


@pytest.mark.parametrize("how", ["error", "interrupt"])
def test_folders_made_for_gains_not_written_are_removed(how: str, tmp_path: Path,
                                                        monkeypatch: pytest.MonkeyPatch) -> None:
    def stop(*_: object) -> None:
        raise ValueError("search failed") if how == "error" else KeyboardInterrupt

    monkeypatch.setattr(tune_pd, "tune", stop)
    (tmp_path / "there").mkdir()
    assert main(["tune-pd", *TINY, "--out", str(tmp_path / "there" / "new" / "newer" / "g.yaml")]) == \
        (1 if how == "error" else 130)
    assert _listing(tmp_path) == {"there": oct((tmp_path / "there").lstat().st_mode)}
    assert list((tmp_path / "there").iterdir()) == []  # the folder that was there stays


def test_a_folder_that_cannot_be_made_is_refused_before_the_search(tmp_path: Path, no_search: None,
                                                                   capsys: pytest.CaptureFixture[str]) -> None:
    (tmp_path / "file").write_text("x\n")
    assert main(["tune-pd", *TINY, "--out", str(tmp_path / "file" / "sub" / "g.yaml")]) == 1
    err = capsys.readouterr().err
    assert f"cannot write --out {tmp_path / 'file' / 'sub' / 'g.yaml'}" in err and err.count("\n") == 1
    assert _listing(tmp_path) == {"file": "x\n"}


def test_a_failed_write_still_shows_the_gains(tmp_path: Path, stub: list[TunerConfig],
                                              monkeypatch: pytest.MonkeyPatch,
                                              capsys: pytest.CaptureFixture[str]) -> None:
    def full(*_: object, **__: object) -> None:
        raise OSError(errno.ENOSPC, "No space left on device")

    monkeypatch.setattr(PDGains, "to_yaml", full)
    out = tmp_path / "g.yaml"
    out.write_text("old\n")
    assert main(["tune-pd", *TINY, "--out", str(out)]) == 1
    captured = capsys.readouterr()
    assert "tuned gains (no tail):" in captured.out and "  k_px: 4.5" in captured.out
    assert f"cannot write --out {out}: No space left on device" in captured.err
    assert _listing(tmp_path) == {"g.yaml": "old\n"}


# --- item 4: Ctrl-C ---------------------------------------------------------------------------
def test_interrupt_prints_the_best_gains_so_far(tmp_path: Path, monkeypatch: pytest.MonkeyPatch,
                                                capsys: pytest.CaptureFixture[str]) -> None:
    """Interrupted in Nelder-Mead (after the swarm): exit 130, the swarm's best printed, marked."""
    def interrupt(*_: object, **__: object) -> None:
        raise KeyboardInterrupt

    monkeypatch.setattr(pd_tuner, "minimize", interrupt)
    out = tmp_path / "g.yaml"
    out.write_text("old\n")
    argv = ["tune-pd", "--particles", "3", "--iterations", "1", "--starts", "1", "--duration", "0.2",
            "--nm-evals", "5", "--no-corners", "--out", str(out)]
    assert main(argv) == 130
    captured = capsys.readouterr()
    assert "interrupted" in captured.err
    printed = captured.out
    line = next(s for s in printed.splitlines() if s.startswith("INTERRUPTED"))
    assert "nothing written; best gains so far (objective" in line
    pso_line = next(s for s in printed.splitlines() if s.startswith("PSO   1/1"))
    pso_best = pso_line.split("best objective ")[1].split()[0]
    assert f"objective {pso_best}," in line
    after = printed.split(line, 1)[1]
    assert "  k_px: " in after and "  theta_max: " in after
    assert _listing(tmp_path) == {"g.yaml": "old\n"}


def test_interrupt_before_any_candidate_shows_the_start(monkeypatch: pytest.MonkeyPatch) -> None:
    def interrupt(*_: object, **__: object) -> None:
        raise KeyboardInterrupt

    monkeypatch.setattr(pd_tuner, "pso", interrupt)
    buf = io.StringIO()
    with pytest.raises(KeyboardInterrupt):
        tune(TunerConfig(particles=2, iterations=1, starts=1, duration=0.2, corner_check=False), out=buf)
    text = buf.getvalue()
    assert "INTERRUPTED" in text and f"  k_px: {PDGains.thesis(False).k_px}" in text


# --- item 5: options and --start --------------------------------------------------------------
@pytest.mark.parametrize(
    ("argv", "message"),
    [
        (["--seed", "-1"], "--seed must be a non-negative integer, got -1"),
        # --duration: rollout's and fly's messages (birotor.commands.checks.check_duration)
        (["--duration", "0.001"], "--duration 0.001 s is shorter than one step (0.01 s)"),
        (["--duration", "0.004"], "--duration 0.004 s is shorter than one step (0.01 s)"),
        (["--duration", "0.005"], "--duration 0.005 s is shorter than one step (0.01 s)"),  # rounds to 0 steps
        (["--duration", "1e9"], "--duration must be at most 3600 s (an episode's trajectory is held in memory"),
        (["--duration", "1e308"], "--duration must be at most 3600 s"),
        (["--duration", "inf"], "--duration must be a positive number of seconds, got inf"),
        (["--duration", "nan"], "--duration must be a positive number of seconds, got nan"),
        (["--duration", "0"], "--duration must be a positive number of seconds, got 0.0"),
        (["--duration", "-1"], "--duration must be a positive number of seconds, got -1.0"),
        (["--particles", "1000000000"], "--particles must be at most 2000"),
        (["--particles", "1"], "--particles must be >= 2"),
        (["--starts", "1000000000"], "--starts must be at most 200"),
        (["--nm-evals", "-1"], "--nm-evals must be an integer >= 0"),
        (["--settling-target", "1"], "--settling-target 1 s has no effect without --settling-penalty > 0"),
        (["--settling-penalty", "nan"], "--settling-penalty must be a finite number"),
    ],
)
def test_bad_options_are_refused_naming_the_option(argv: list[str], message: str, tmp_path: Path,
                                                   no_search: None, capsys: pytest.CaptureFixture[str]) -> None:
    # (argparse keeps the last of a repeated option: argv overrides TINY)
    assert main(["tune-pd", *TINY, *argv, "--out", str(tmp_path / "g.yaml")]) == 1
    err = capsys.readouterr().err
    assert message in err and err.count("\n") == 1
    assert list(tmp_path.iterdir()) == []


def test_settling_target_with_penalty_is_accepted_and_recorded(tmp_path: Path, stub: list[TunerConfig]) -> None:
    out = tmp_path / "g.yaml"
    assert main(["tune-pd", *TINY, "--settling-target", "1.2", "--settling-penalty", "50", "--out", str(out)]) == 0
    assert stub[0].settling_target == 1.2 and stub[0].settling_penalty == 50
    assert "--settling-target 1.2 --settling-penalty 50" in out.read_text()


def test_seed_zero_and_one_step_duration_are_fine() -> None:
    TunerConfig(seed=0, duration=0.01, particles=2000, starts=200)
    TunerConfig(duration=0.0051)  # rounds to one step
    TunerConfig(duration=3600.0, settling_penalty=5.0)  # target 0: every second of settling counts


@pytest.mark.parametrize(
    ("values", "message"),
    [
        ({"seed": -1}, "seed must be a non-negative integer"),
        ({"seed": True}, "seed must be a non-negative integer"),
        ({"duration": 0.001}, "shorter than one control step"),
        ({"duration": 0.005}, "shorter than one control step"),  # round(0.5) steps: none
        ({"duration": 3600.5}, "duration must be at most 3600 s"),
        ({"particles": 2001}, "particles must be at most 2000"),
        ({"starts": 201}, "starts must be at most 200"),
        ({"settling_target": 1.0}, "has no effect without settling_penalty > 0"),
    ],
)
def test_tuner_config_bounds(values: dict, message: str) -> None:
    with pytest.raises(ValueError, match=message):
        TunerConfig(**values)


def test_printed_eq_3_18_start_is_refused(tmp_path: Path, no_search: None,
                                         capsys: pytest.CaptureFixture[str]) -> None:
    start = tmp_path / "start.yaml"
    start.write_text("printed_eq_3_18: true\n")
    assert main(["tune-pd", *TINY, "--start", str(start), "--out", str(tmp_path / "g.yaml")]) == 1
    err = capsys.readouterr().err
    assert f"--start {start}: printed_eq_3_18: true" in err and "corrected law" in err and err.count("\n") == 1
    assert sorted(p.name for p in tmp_path.iterdir()) == ["start.yaml"]
    with pytest.raises(ValueError, match="corrected law"):
        tune(TunerConfig(particles=2, iterations=1, starts=1, duration=0.2),
             replace(PDGains.thesis(False), printed_eq_3_18=True))
