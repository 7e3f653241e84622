"""Training reward curves (training/curves.py, birotor curves): the episode log, its window, the figure."""

from __future__ import annotations

import json
from dataclasses import replace

import numpy as np
import pytest

from birotor import cli
from training.curves import (
    CURVE_PNG,
    EPISODES_CSV,
    HEADER,
    EpisodeWriter,
    plot_curve,
    read_episodes,
    rolling,
    selected_policies,
)

PNG_MAGIC = b"\x89PNG\r\n\x1a\n"


def _log(path, rows):
    w = EpisodeWriter(path)
    for row in rows:
        w.add(*row)
    w.flush()
    return path


def _rows(n=50, stages=(0,), seed=0):
    rng = np.random.default_rng(seed)
    rows, t = [], 0
    for stage in stages:
        for _ in range(n):
            t += int(rng.integers(10, 400))
            rows.append((t, float(rng.normal(-5000 + 1000 * stage, 500)), int(rng.integers(1, 401)), stage,
                         bool(rng.integers(0, 2))))
    return rows


def test_the_log_reads_back_what_was_written(tmp_path):
    rows = _rows(30, stages=(0, 1, 2))
    path = _log(tmp_path / EPISODES_CSV, rows)
    assert path.read_text().splitlines()[0] == HEADER
    ep = read_episodes(tmp_path)  # a run folder stands for its episodes.csv
    assert len(ep) == 90 and not ep.cut_short
    np.testing.assert_array_equal(ep.timesteps, [r[0] for r in rows])
    np.testing.assert_allclose(ep.returns, [r[1] for r in rows], rtol=1e-5)
    np.testing.assert_array_equal(ep.stages, [r[3] for r in rows])
    np.testing.assert_array_equal(ep.left_box, [r[4] for r in rows])


def test_rolling_window_restarts_at_each_stage():
    rng = np.random.default_rng(1)
    returns = rng.normal(0, 100, 700)
    stages = np.repeat([0, 1, 2], [300, 250, 150])
    mean, std = rolling(returns, stages, window=200)
    for i in (0, 1, 199, 200, 299, 300, 301, 549, 550, 699):
        start = {0: 0, 1: 300, 2: 550}[int(stages[i])]
        r = returns[max(start, i - 199): i + 1]
        assert mean[i] == pytest.approx(r.mean(), abs=1e-9) and std[i] == pytest.approx(r.std(), abs=1e-6)
    with pytest.raises(ValueError, match="at least 1"):
        rolling(returns, stages, window=0)


def test_a_cut_last_line_is_left_out_and_bad_files_are_named(tmp_path):
    path = _log(tmp_path / EPISODES_CSV, _rows(5))
    text = path.read_text()
    path.write_text(text + "12345,-70")  # a kill mid-write
    ep = read_episodes(path)
    assert len(ep) == 5 and ep.cut_short
    path.write_text(text.replace(text.splitlines()[3], "1,2,3"))
    with pytest.raises(ValueError, match="line 4: '1,2,3' is not an episode line"):
        read_episodes(path)
    path.write_text(text.replace(text.splitlines()[2], "9999999,-1,5,0,0"))
    with pytest.raises(ValueError, match=r"line 4: timesteps .* is before"):
        read_episodes(path)
    path.write_text("a,b\n1,2\n")
    with pytest.raises(ValueError, match=r"not an episodes\.csv of birotor train"):
        read_episodes(path)
    path.write_bytes(b"\xff\xfe\x00garbage")
    with pytest.raises(ValueError, match="not a text file"):
        read_episodes(path)
    with pytest.raises(ValueError, match="no such file"):
        read_episodes(tmp_path / "elsewhere")
    path.write_text(text.replace(text.splitlines()[1], "10,nan,5,0,0"))
    with pytest.raises(ValueError, match="line 2"):
        read_episodes(path)


def test_a_resume_in_place_keeps_the_lines_up_to_its_checkpoint(tmp_path):
    rows = _rows(20)
    path = _log(tmp_path / EPISODES_CSV, rows)
    cut = rows[9][0]
    w = EpisodeWriter(path, keep_until=cut)
    assert w.episodes == 10
    assert len(read_episodes(path)) == 10  # the lines past the checkpoint go at once
    w.add(cut + 5, -1.0, 3, 0, True)
    w.flush()
    ep = read_episodes(path)
    np.testing.assert_array_equal(ep.timesteps, [r[0] for r in rows[:10]] + [cut + 5])
    path.write_text("garbage\n")  # an unreadable log is started afresh, not a failed resume
    assert EpisodeWriter(path, keep_until=cut).episodes == 0 and read_episodes(path).timesteps.size == 0


def _run_folder(tmp_path, name, stages=(0,), selected=()):
    run = tmp_path / name
    run.mkdir()
    _log(run / EPISODES_CSV, _rows(120, stages))
    (run / "config.json").write_text(json.dumps({"strategy": "curriculum" if len(stages) > 1 else "vanilla",
                                                 "tail": False}))
    for stage, steps in selected:
        policy = {"training": {"selected_at_timesteps": steps, "curriculum_stage": stage}}
        (run / ("policy.json" if stage is None else f"stage{stage}_policy.json")).write_text(json.dumps(policy))
    return run


def test_the_figure_is_drawn_with_the_selected_steps(tmp_path):
    run = _run_folder(tmp_path, "cur", stages=(0, 1, 2), selected=[(0, 5000), (1, 30000), (2, 60000), (2, 60000)])
    found = selected_policies(run)
    assert [s.label for s in found] == ["stage 0", "stage 1", "stage 2"] and found[1].timesteps == 30000
    ep = read_episodes(run)
    out = plot_curve(ep, tmp_path / "x.png", "t", selected=found)
    assert out.read_bytes()[:8] == PNG_MAGIC
    with pytest.raises(ValueError, match="no finished episode"):
        plot_curve(replace(ep, timesteps=ep.timesteps[:0], returns=ep.returns[:0], lengths=ep.lengths[:0],
                           stages=ep.stages[:0], left_box=ep.left_box[:0]), tmp_path / "y.png", "t")


def test_birotor_curves_draws_each_run_and_names_the_bad_ones(tmp_path, capsys):
    a = _run_folder(tmp_path, "a", selected=[(None, 9000)])
    b = _run_folder(tmp_path, "b", stages=(0, 1))
    assert cli.main(["curves", str(a), str(b / EPISODES_CSV)]) == 0
    out = capsys.readouterr().out
    assert "a: 120 episodes" in out and "b: 240 episodes" in out and "2 stages" in out
    assert (a / CURVE_PNG).read_bytes()[:8] == PNG_MAGIC and (b / CURVE_PNG).is_file()
    plots = tmp_path / "plots"
    assert cli.main(["curves", str(a), str(tmp_path / "missing"), str(b), "--plots", str(plots),
                     "--window", "20"]) == 1
    captured = capsys.readouterr()
    assert "missing" in captured.err and "no such file" in captured.err
    assert sorted(p.name for p in plots.iterdir()) == ["a_reward_curve.png", "b_reward_curve.png"]
    with pytest.raises(SystemExit) as exc:
        cli.main(["curves", str(a), "--window", "0"])
    assert exc.value.code == 2
    empty = tmp_path / "empty"
    empty.mkdir()
    EpisodeWriter(empty / EPISODES_CSV)
    assert cli.main(["curves", str(empty)]) == 1
    assert "no episode finished yet" in capsys.readouterr().err


def test_birotor_curves_imports_neither_torch_nor_sb3(tmp_path):
    import subprocess
    import sys

    run = _run_folder(tmp_path, "a")
    code = ("import sys; from birotor import cli; rc = cli.main(['curves', sys.argv[1]]);"
            "bad = [m for m in ('torch', 'stable_baselines3') if m in sys.modules]; print(bad); "
            "sys.exit(rc or (1 if bad else 0))")
    done = subprocess.run([sys.executable, "-c", code, str(run)], capture_output=True, text=True, check=False)
    assert done.returncode == 0, done.stdout + done.stderr
