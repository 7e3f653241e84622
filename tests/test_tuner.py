"""The PSO + Nelder-Mead tuner, ``birotor tune-pd``, and the shipped gains' Case-1 targets."""

from __future__ import annotations

import itertools
import math
from dataclasses import replace

import numpy as np
import pytest

from birotor.cli import main
from controller_nodes.pd import PDController, PDGains
from controller_nodes.runner import run
from sim_node.params import VehicleParams
from training.pd_tuner import BOUNDS, Objective, TunerConfig, case1_settling_time, pso, settling_time

# Case 1 targets (SPEC section 5 / task): thesis 1.427 s and 1.545 s, plus a little for our model.
SETTLING_TARGET = {False: 1.45, True: 1.55}


def test_settling_time_definition() -> None:
    t = np.arange(6) * 0.1
    assert settling_time(t, np.array([2.0, 1.0, 0.05, 0.03, -0.01, 0.0]), 2.0) == pytest.approx(0.3)
    assert settling_time(t, np.array([2.0, 0.0, 0.0, 0.1, 0.0, 0.0]), 2.0) == pytest.approx(0.4)
    assert settling_time(t, np.zeros(6), 2.0) == 0.0
    assert settling_time(t, np.array([2.0, 1.0, 0.0, 0.0, 0.0, 0.5]), 2.0) is None


def test_pso_finds_the_peak_of_a_known_function() -> None:
    peak = np.array([0.2, 0.7, 0.9])

    def score(x: np.ndarray) -> np.ndarray:
        return -np.sum((x - peak) ** 2, axis=1)

    best, value, history = pso(score, 3, 16, 60, np.random.default_rng(0))
    np.testing.assert_allclose(best, peak, atol=1e-3)
    assert value == pytest.approx(0.0, abs=1e-6)
    assert all(b >= a for a, b in itertools.pairwise(history)), "the global best never gets worse"
    again = pso(score, 3, 16, 60, np.random.default_rng(0))
    assert np.array_equal(again[0], best), "seeded: the same seed gives the same result"


def test_pso_keeps_a_seeded_particle_and_stays_in_bounds() -> None:
    seen: list[np.ndarray] = []

    def score(x: np.ndarray) -> np.ndarray:
        seen.append(x.copy())
        return -np.abs(x[:, 0] - 0.5)

    best, value, _ = pso(score, 2, 4, 3, np.random.default_rng(1), seeds=np.array([[0.5, 0.5]]))
    assert value == 0.0 and best[0] == 0.5
    assert all(((x >= 0) & (x <= 1)).all() for x in seen)


@pytest.mark.parametrize(
    ("values", "message"),
    [
        ({"particles": 1}, "particles must be >= 2"),
        ({"iterations": 0}, "iterations must be an integer >= 1"),
        ({"workers": 3}, "workers must be 1 or 2"),
        ({"nm_evals": -1}, "nm_evals must be an integer >= 0"),
        ({"duration": 0.0}, "duration must be > 0"),
        ({"settling_penalty": math.nan}, "settling_penalty must be a finite number"),
        ({"p_max": 6.0}, "initial-state bounds"),
    ],
)
def test_tuner_config_is_validated(values: dict, message: str) -> None:
    with pytest.raises(ValueError, match=message):
        TunerConfig(**values)


def test_objective_starts_are_fixed_and_seeded() -> None:
    a = Objective(TunerConfig(seed=3, starts=5), PDGains.thesis(False))
    b = Objective(TunerConfig(seed=3, starts=5), PDGains.thesis(False))
    c = Objective(TunerConfig(seed=4, starts=5), PDGains.thesis(False))
    assert all(np.array_equal(x, y) for x, y in zip(a.starts, b.starts, strict=True))
    assert not np.array_equal(a.starts[0], c.starts[0])
    assert all(np.abs(s[:2]).max() <= 3.0 and not s[2:].any() for s in a.starts)
    assert set(TunerConfig(tail=True).names) <= set(BOUNDS)
    g = PDGains.thesis(False)
    assert a.to_gains(a.to_unit(g)).k_px == pytest.approx(g.k_px)


@pytest.mark.parametrize("tail", [False, True], ids=["no_tail", "tail"])
def test_tune_pd_smoke(tail: bool, tmp_path, capsys) -> None:
    """Tiny budget: the YAML loads back, records its provenance, and is no worse than the start."""
    out = tmp_path / "gains.yaml"
    argv = ["tune-pd", "--particles", "4", "--iterations", "2", "--starts", "2", "--duration", "1",
            "--nm-evals", "10", "--seed", "5", "--out", str(out)] + (["--tail"] if tail else [])
    assert main(argv) == 0
    printed = capsys.readouterr().out
    assert "PSO   2/2: best objective" in printed
    header = out.read_text()
    assert "# command: birotor tune-pd" in header and "--seed 5" in header and "UTC" in header
    assert "# seed: 5" in header and "total reward over 2 starts x 1 s:" in header
    tuned = PDGains.from_yaml(out)
    obj = Objective(TunerConfig(tail=tail, seed=5, starts=2, duration=1.0), PDGains.thesis(tail))
    tuned_score, start_score = obj.evaluate([tuned, PDGains.thesis(tail)])
    assert tuned_score.objective >= start_score.objective
    assert tuned_score.corners_failed == 0
    assert f"{tuned_score.reward:.2f}" in header


def test_corner_guard_rejects_gains_that_do_not_come_home() -> None:
    """Gains with a far too weak attitude loop cannot fly home from the corners: heavily penalized."""
    config = TunerConfig(starts=1, duration=0.5)
    obj = Objective(config, PDGains.thesis(False))
    weak = PDGains(k_ptheta=0.5, k_dtheta=0.05)
    good, bad = obj.evaluate([PDGains.thesis(False), weak])
    assert good.corners_failed == 0 and good.objective == good.reward
    assert bad.corners_failed > 0 and bad.objective < bad.reward - 1e5
    unguarded = Objective(replace(config, corner_check=False), PDGains.thesis(False))
    assert unguarded.corners == [] and unguarded.evaluate([weak])[0].corners_failed == 0


def test_tune_pd_bad_output_path_fails_before_tuning(tmp_path, capsys) -> None:
    (tmp_path / "afile").write_text("mine")  # (a missing folder is made, as rollout's and fly's; a file is no folder)
    assert main(["tune-pd", "--out", str(tmp_path / "afile" / "sub" / "g.yaml")]) == 1
    err = capsys.readouterr().err
    assert "cannot write --out" in err and "Traceback" not in err
    assert main(["tune-pd", "--particles", "1", "--out", str(tmp_path / "g.yaml")]) == 1
    assert "particles must be >= 2" in capsys.readouterr().err
    assert not (tmp_path / "g.yaml").exists()


@pytest.mark.parametrize("tail", [False, True], ids=["no_tail", "tail"])
def test_shipped_gains_meet_the_case1_settling_targets(tail: bool) -> None:
    """Deterministic physics: PD from (2, 0), 4 s; p_x 2 % settling and final position."""
    vehicle = VehicleParams.for_tail(tail)
    gains = PDGains.default(tail)
    start = np.zeros(vehicle.state_dim)
    start[0] = 2.0
    traj = run(PDController(vehicle, gains), start, 4.0)
    assert not traj.terminated
    ts = case1_settling_time(gains, tail)
    assert ts is not None and ts <= SETTLING_TARGET[tail]
    assert np.hypot(*traj.states[-1, :2]) < 0.01
