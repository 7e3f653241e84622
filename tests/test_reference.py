"""The pymunk world against the analytic model (3.8-3.10; 4.13/4.14 with SPEC's erratum).

One step with one sub-step reproduces the model's accelerations exactly (no tail);
over 1 s of random inputs the world converges to a tight ODE solution at order 1 as
the sub-step shrinks, and the default sub-step count stays below a stated error bound.
"""

from __future__ import annotations

import itertools

import numpy as np
import pytest

from birotor.bench_sim import (
    CONVERGENCE_SUBSTEPS,
    DEFAULT_ERROR_BOUND,
    convergence_study,
    random_commands,
    solver_study,
)
from sim_node import reference
from sim_node.params import SimConfig, VehicleParams
from sim_node.world import World


def test_one_step_accelerations_equal_the_model_no_tail() -> None:
    v = VehicleParams.no_tail()
    w = World(v, SimConfig(substeps=1))
    rng = np.random.default_rng(0)
    for _ in range(20):
        x0 = w.reset(rng.uniform([-3, -3, -1.5, -2, -2, -3], [3, 3, 1.5, 2, 2, 3]), rotor_speeds=rng.uniform(0, 1, 2))
        x1 = w.step(rng.uniform(0, v.f_max, size=2))
        measured = (x1[3:6] - x0[3:6]) / w.config.dt
        expected = reference.accelerations(x0, w.rotor_thrust, 0.0, v)
        np.testing.assert_allclose(measured, expected, rtol=1e-9, atol=1e-9 * np.max(np.abs(expected)))


@pytest.mark.parametrize("tail", [False, True])
def test_model_equilibria_and_free_fall(tail: bool) -> None:
    v = VehicleParams.for_tail(tail)
    rest = np.zeros(v.state_dim)
    hover = np.full(2, v.hover_thrust)
    np.testing.assert_allclose(reference.accelerations(rest, hover, 0.0, v), 0.0, atol=1e-12)
    # Erratum 4.13: with the gravity term in row 2, zero thrust falls at g.
    fall = reference.accelerations(rest, np.zeros(2), 0.0, v)
    np.testing.assert_allclose(fall, [0.0, -v.g] + [0.0] * (len(fall) - 2), atol=1e-12)


def test_tail_model_consistency() -> None:
    """4.15 is row 3 minus row 4 of 4.13; the mass matrix is symmetric positive definite."""
    v = VehicleParams.with_tail()
    rng = np.random.default_rng(2)
    for _ in range(10):
        x = rng.uniform(-2, 2, size=8)
        f = rng.uniform(0, v.f_max, size=2)
        tau = float(rng.uniform(-2, 2))
        qdd = reference.accelerations(x, f, tau, v)
        assert qdd[2] == pytest.approx(reference.body_angular_acceleration(f, tau, v), rel=1e-12, abs=1e-12)
        m = reference.mass_matrix(x, v)
        np.testing.assert_array_equal(m, m.T)
        assert np.all(np.linalg.eigvalsh(m) > 0)
        # Linear momentum: the total force on the system is the thrust plus gravity.
        dp = reference.state_derivative(x, f, tau, v)
        com_acc = (v.body_mass * qdd[:2] + v.tail_mass * _tail_com_acceleration(x, qdd, v)) / v.total_mass
        fx, fy = reference.generalized_forces(x, f, tau, v)[:2]
        np.testing.assert_allclose(com_acc, [fx / v.total_mass, fy / v.total_mass - v.g], atol=1e-12)
        np.testing.assert_array_equal(dp[:3], x[3:6])


def _tail_com_acceleration(x: np.ndarray, qdd: np.ndarray, v: VehicleParams) -> np.ndarray:
    # Second derivative of 4.4/4.5: p_tail = p + d' (sin psi, -cos psi), psi = theta + phi.
    psi, psi_dot, psi_ddot = x[2] + x[6], x[5] + x[7], qdd[2] + qdd[3]
    dp = v.tail_com
    return qdd[:2] + dp * np.array(
        [psi_ddot * np.cos(psi) - psi_dot**2 * np.sin(psi), psi_ddot * np.sin(psi) + psi_dot**2 * np.cos(psi)]
    )


@pytest.mark.parametrize("tail", [False, True], ids=["no_tail", "tail"])
def test_world_converges_to_the_ode_at_order_one(tail: bool) -> None:
    v = VehicleParams.for_tail(tail)
    study = convergence_study(v, CONVERGENCE_SUBSTEPS, seconds=1.0, seed=0)
    errors = [r.position_error for r in study.rows]
    table = ", ".join(f"{r.substeps}: {r.position_error:.3e} m" for r in study.rows)
    print(f"\n{'tail' if tail else 'no tail'}: {table}; order {study.order:.3f}")
    assert all(b < a for a, b in itertools.pairwise(errors)), errors
    # Explicit Euler (Chipmunk): the error halves when the sub-steps double.
    assert 0.9 < study.order < 1.1
    # The default's error after 1 s of aggressive inputs: below 1 cm (a quarter of the 2 % band of a 2 m step).
    assert study.error_at(SimConfig().substeps) < DEFAULT_ERROR_BOUND
    # The scale the outside check saw (~9 cm at one sub-step with tail): centimetres, not metres.
    assert errors[0] < 0.1
    # The reference solution moved well away from the start: this is not a trivial agreement.
    assert np.hypot(*study.reference_final[:2]) > 0.05


def test_joint_solver_settings_do_not_matter() -> None:
    """A single pivot is solved exactly in one iteration; the bias only trims a sub-millimetre joint drift."""
    rows = solver_study(substeps=1, iterations=(1, 10))
    base = rows[0].position_error
    for r in rows:
        assert r.position_error == pytest.approx(base, rel=0.01), r
        assert r.joint_gap < 0.005
    by = {(r.iterations, r.error_bias, r.max_bias): r for r in rows}
    assert by[(1, None, None)].position_error == pytest.approx(by[(10, None, None)].position_error, rel=1e-9)


def test_random_commands_stay_in_range() -> None:
    v = VehicleParams.with_tail()
    c = random_commands(v, 200, seed=5)
    assert c.shape == (200, 3)
    assert np.all((c[:, :2] >= 0.5 * v.hover_thrust) & (c[:, :2] <= v.f_max))
    assert np.all(np.abs(c[:, 2]) <= 1.0)
    np.testing.assert_array_equal(c, random_commands(v, 200, seed=5))
    with pytest.raises(ValueError, match="thrust_band"):
        random_commands(v, 10, seed=0, thrust_band=1.5)


def test_integrate_rejects_bad_input() -> None:
    v = VehicleParams.no_tail()
    with pytest.raises(ValueError, match="start must be 6 finite values"):
        reference.integrate(np.zeros(5), np.ones((3, 2)), None, 0.01, v)
    with pytest.raises(ValueError, match=r"thrusts must be a finite \(N, 2\) array"):
        reference.integrate(np.zeros(6), np.ones((3, 3)), None, 0.01, v)
    with pytest.raises(ValueError, match="tail_torques must be 3 finite values"):
        reference.integrate(np.zeros(6), np.ones((3, 2)), np.zeros(2), 0.01, v)
    with pytest.raises(ValueError, match="dt must be"):
        reference.integrate(np.zeros(6), np.ones((3, 2)), None, 0.0, v)


# --- the bench commands ----------------------------------------------------------------
def test_bench_converge_prints_the_table(capsys: pytest.CaptureFixture[str]) -> None:
    from birotor.cli import main

    assert main(["bench", "converge", "--substeps", "1", "2", "--timing", "0", "--no-solver"]) == 0
    out = capsys.readouterr().out
    assert "no tail" in out and "with tail" in out
    assert out.count("order (log-log slope)") == 2
    assert "2.451e-02" in out  # seed 0, no tail, one sub-step (the table above)


def test_bench_sim_prints_figures_and_ratio(capsys: pytest.CaptureFixture[str]) -> None:
    import json

    from birotor.cli import main

    args = ["bench", "sim", "--seconds", "0.02", "--repeats", "1", "--substeps", "2"]
    assert main(args) == 0
    out = capsys.readouterr().out
    assert "bare/ours" in out and out.count("World.step") == 2 and out.count("PD rollout") == 2
    assert main([*args, "--json"]) == 0
    rows = json.loads(capsys.readouterr().out)
    assert [(r["what"], r["tail"]) for r in rows] == [
        ("World.step", False), ("PD rollout", False), ("World.step", True), ("PD rollout", True)
    ]
    for r in rows:
        assert r["best"] >= r["median"] > 0 and r["bare_best"] > 0
        assert r["ratio"] == pytest.approx(r["bare_best"] / r["best"])


def test_bench_reports_bad_options_and_missing_benchmarks(capsys: pytest.CaptureFixture[str]) -> None:
    from birotor.cli import main

    with pytest.raises(SystemExit):
        main(["bench", "sim", "--seconds", "-1"])
    assert "--seconds: must be a positive number, got '-1'" in capsys.readouterr().err
    with pytest.raises(SystemExit):
        main(["bench", "nonsense"])
    assert "invalid choice: 'nonsense'" in capsys.readouterr().err
    assert main(["bench", "converge", "--timing", "-2"]) == 1
    assert "--timing must be >= 0 seconds, got -2.0" in capsys.readouterr().err


def test_bench_names_a_missing_benchmark_module(
    capsys: pytest.CaptureFixture[str], monkeypatch: pytest.MonkeyPatch
) -> None:
    from birotor.cli import main
    from birotor.commands import bench

    monkeypatch.setitem(bench.BENCHMARKS, "loop", ("birotor.no_such_bench", "configure", "run", "missing"))
    assert main(["bench", "loop"]) == 1
    assert "not available in this installation (no module birotor.no_such_bench)" in capsys.readouterr().err
