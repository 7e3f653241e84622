"""The pymunk world: command checking, equilibrium, free fall, signs (SPEC 1 and 6), the tail's reaction, reset."""

from __future__ import annotations

import math

import numpy as np
import pytest

from sim_node import reference
from sim_node.params import SimConfig, VehicleParams
from sim_node.world import CommandError, World, clip_command, validate_command

VEHICLES = [VehicleParams.no_tail(), VehicleParams.with_tail()]
IDS = ["no_tail", "tail"]


def _hover(v: VehicleParams, tau: float = 0.0) -> list[float]:
    return [v.hover_thrust, v.hover_thrust] + ([tau] if v.tail else [])


def _snapshot(w: World) -> tuple:
    """Everything a step could change, including pymunk's own body state."""
    bodies = [w.body] + ([w.tail_body] if w.tail_body is not None else [])
    raw = [(*b.position, b.angle, *b.velocity, b.angular_velocity, *b.force, b.torque) for b in bodies]
    return (
        w.state.tolist(),
        w.motors.speed.tolist(),
        w.time,
        w.steps,
        w.clipped_commands,
        w.last_command.tolist(),
        w.last_forces.tolist(),
        raw,
    )


def _moving_state(v: VehicleParams) -> np.ndarray:
    x = np.array([0.3, -0.2, 0.4, 0.5, -0.7, 1.1] + ([-0.6, 0.9] if v.tail else []))
    return x


@pytest.mark.parametrize("v", VEHICLES, ids=IDS)
@pytest.mark.parametrize(
    "bad",
    [
        "nan",
        "inf",
        "-inf",
        "short",
        "long",
        "matrix",
        "text",
        "none",
        "mixed",
    ],
)
def test_bad_command_raises_and_leaves_world_untouched(v: VehicleParams, bad: str) -> None:
    n = v.command_dim
    command = {
        "nan": [1.0] * (n - 1) + [math.nan],
        "inf": [math.inf] + [1.0] * (n - 1),
        "-inf": [1.0, -math.inf] + [0.0] * (n - 2),
        "short": [1.0] * (n - 1),
        "long": [1.0] * (n + 1),
        "matrix": [[1.0] * n],
        "text": "hover",
        "none": None,
        "mixed": [1.0, "x"] + [0.0] * (n - 2),
    }[bad]
    w = World(v)
    w.reset(_moving_state(v), rotor_speeds=np.array([0.4, 0.7]))
    for _ in range(3):
        w.step(_hover(v, 0.3))
    w.step([-1.0, 100.0] + ([0.0] if v.tail else []))  # one clipped command, so the counter is non-zero
    before = _snapshot(w)
    with pytest.raises(CommandError) as info:
        w.step(command)  # type: ignore[arg-type]
    assert isinstance(info.value, ValueError)  # the CLI's one-line error path
    message = str(info.value)
    assert ("non-finite" in message) or ("shape" in message) or ("not numeric" in message)
    assert _snapshot(w) == before
    assert all(math.isfinite(x) for x in w.body.position) and math.isfinite(w.body.angle)
    # The world still works after the bad command.
    assert np.all(np.isfinite(w.step(_hover(v))))


def test_error_message_names_the_layout() -> None:
    v = VehicleParams.with_tail()
    with pytest.raises(CommandError, match=r"shape \(3,\) = \[f_l, f_r, tau_tail\], got shape \(2,\)"):
        validate_command([1.0, 2.0], v)
    with pytest.raises(CommandError, match=r"non-finite value: \[1\.0, nan, 0\.0\]"):
        validate_command([1.0, math.nan, 0.0], v)


@pytest.mark.parametrize("v", VEHICLES, ids=IDS)
def test_out_of_range_command_is_clipped_and_counted(v: VehicleParams) -> None:
    w = World(v)
    w.step(_hover(v))
    assert w.clipped_commands == 0
    high = [-1.0, 10.0] + ([5.0] if v.tail else [])
    w.step(high)
    assert w.clipped_commands == 1
    np.testing.assert_array_equal(w.last_command, [0.0, v.f_max] + ([v.tail_torque_max] if v.tail else []))
    w.step([v.f_max, 0.0] + ([-v.tail_torque_max] if v.tail else []))  # on the bounds: not clipped
    assert w.clipped_commands == 1
    if v.tail:
        w.step([1.0, 1.0, -2.5])
        assert w.clipped_commands == 2
        assert w.last_command[2] == -v.tail_torque_max
    clipped, changed = clip_command(np.array(high), v)
    assert changed
    np.testing.assert_array_equal(clipped, [0.0, v.f_max] + ([v.tail_torque_max] if v.tail else []))
    assert clip_command(np.array(_hover(v)), v)[1] is False


@pytest.mark.parametrize("v", VEHICLES, ids=IDS)
def test_hover_equilibrium(v: VehicleParams) -> None:
    """At rest with hover thrust (rotors settled at hover speed) the vehicle stays put for 10 s."""
    w = World(v)
    w.reset(np.zeros(v.state_dim))
    drift = 0.0
    for _ in range(1000):
        x = w.step(_hover(v))
        drift = max(drift, float(np.max(np.abs(x[:2]))))
    assert drift < 1e-6
    assert w.time == pytest.approx(10.0)
    np.testing.assert_allclose(x[2:], 0.0, atol=1e-9)  # level, at rest; with tail: phi = 0, hanging down
    if v.tail:
        assert w.tail_body is not None
        # The tail's centre is d' straight below the joint.
        np.testing.assert_allclose(w.tail_body.position, (0.0, -v.tail_com), atol=1e-9)


@pytest.mark.parametrize("v", VEHICLES, ids=IDS)
def test_free_fall_accelerates_at_g(v: VehicleParams) -> None:
    w = World(v)
    w.reset(np.zeros(v.state_dim), rotor_speeds=np.zeros(2))
    zero = [0.0] * v.command_dim
    x = w.step(zero)
    assert x[4] / w.config.dt == pytest.approx(-v.g, rel=1e-12)
    for _ in range(99):
        x = w.step(zero)
    assert x[4] == pytest.approx(-v.g * 1.0, rel=1e-12)  # v_y after 1 s
    # Explicit Euler: p_y = -g t^2 / 2 + g h t / 2 with h the physics step.
    assert x[1] == pytest.approx(-v.g / 2 + v.g * w.config.physics_dt / 2, rel=1e-9)
    np.testing.assert_allclose(np.delete(x, [1, 4]), 0.0, atol=1e-12)


@pytest.mark.parametrize("v", VEHICLES, ids=IDS)
def test_thrust_difference_turns_counter_clockwise(v: VehicleParams) -> None:
    """SPEC 1/6: f_r > f_l gives a positive (counter-clockwise) omega."""
    w = World(v)
    x = w.step([v.hover_thrust - 0.5, v.hover_thrust + 0.5] + ([0.0] if v.tail else []))
    assert x[5] > 0
    for _ in range(10):
        x = w.step([v.hover_thrust - 0.5, v.hover_thrust + 0.5] + ([0.0] if v.tail else []))
    assert x[2] > 0 and x[5] > 0


@pytest.mark.parametrize("v", VEHICLES, ids=IDS)
def test_positive_tilt_accelerates_toward_negative_x(v: VehicleParams) -> None:
    """SPEC 1: f_x = -(f_l + f_r) sin(theta)."""
    w = World(v)
    w.reset(np.array([0.0, 0.0, 0.2] + [0.0] * (v.state_dim - 3)))
    x = w.step(_hover(v))
    assert x[3] < 0
    assert x[3] / w.config.dt == pytest.approx(-2 * v.hover_thrust * math.sin(0.2) / v.total_mass, rel=0.05)
    w.reset(np.array([0.0, 0.0, -0.2] + [0.0] * (v.state_dim - 3)))
    assert w.step(_hover(v))[3] > 0


@pytest.mark.parametrize("substeps", [1, SimConfig().substeps])
def test_tail_torque_reacts_on_body(substeps: int) -> None:
    """4.15: theta_ddot = (d (f_r - f_l) - tau_tail) / I, exactly (the pivot is at the body's centre)."""
    v = VehicleParams.with_tail()
    w = World(v, SimConfig(substeps=substeps))
    rng = np.random.default_rng(3)
    for trial in range(5):
        speeds = None if trial == 0 else rng.uniform(0.5, 0.9, size=2)  # trial 0: equal (hover) thrusts
        x0 = w.reset(rng.uniform(-1, 1, size=8), rotor_speeds=speeds)
        tau = 1.0 if trial == 0 else float(rng.uniform(-2, 2))
        f = [v.hover_thrust, v.hover_thrust] if trial == 0 else rng.uniform(2, 5, size=2).tolist()
        x1 = w.step([*f, tau])
        theta_ddot = (x1[5] - x0[5]) / w.config.dt
        expected = reference.body_angular_acceleration(w.rotor_thrust, tau, v)
        assert theta_ddot == pytest.approx(expected, rel=1e-9, abs=1e-9)
        if trial == 0:
            assert w.rotor_thrust[0] == pytest.approx(w.rotor_thrust[1])
            assert theta_ddot < 0  # positive tail torque pushes the body clockwise
            assert expected == pytest.approx(-tau / v.body_inertia, rel=1e-6)
            assert x1[7] > x0[7]  # ... and the tail counter-clockwise relative to it


@pytest.mark.parametrize("v", VEHICLES, ids=IDS)
def test_reset_reproduces_the_state(v: VehicleParams) -> None:
    w = World(v)
    rng = np.random.default_rng(1)
    for _ in range(20):
        w.step(_hover(v, 0.5))
        x = rng.uniform(-3, 3, size=v.state_dim)
        speeds = rng.uniform(0, 1, size=2)
        back = w.reset(x, rotor_speeds=speeds)
        np.testing.assert_array_equal(back[:6], x[:6])  # stored as given
        # phi, phi_dot are read back as (theta + phi) - theta: exact up to one rounding.
        np.testing.assert_allclose(back[6:], x[6:], rtol=0, atol=8 * np.finfo(float).eps)
        np.testing.assert_array_equal(w.state, back)
        np.testing.assert_array_equal(w.motors.speed, speeds)
        assert (w.time, w.steps) == (0.0, 0)
    w.reset(np.zeros(v.state_dim))
    np.testing.assert_allclose(w.rotor_thrust, v.hover_thrust, rtol=1e-14)  # default: hovering rotors


@pytest.mark.parametrize("v", VEHICLES, ids=IDS)
def test_bad_reset_raises_and_leaves_world_untouched(v: VehicleParams) -> None:
    w = World(v)
    w.reset(_moving_state(v))
    w.step(_hover(v))
    before = _snapshot(w)
    good = np.zeros(v.state_dim)
    for state, speeds, words in [
        (np.zeros(v.state_dim + 1), None, "state must be"),
        ([math.nan] * v.state_dim, None, "state must be"),
        ("level", None, "state must be"),
        (good, np.array([0.5, 1.5]), "rotor speeds"),
        (good, np.array([math.nan, 0.5]), "rotor speeds"),
    ]:
        with pytest.raises(ValueError, match=words):
            w.reset(state, rotor_speeds=speeds)  # type: ignore[arg-type]
        assert _snapshot(w) == before


@pytest.mark.parametrize("v", VEHICLES, ids=IDS)
def test_last_forces_and_counters(v: VehicleParams) -> None:
    w = World(v)
    x0 = w.reset(_moving_state(v))
    x1 = w.step([2.0, 3.0] + ([0.7] if v.tail else []))
    tau = 0.7 if v.tail else 0.0
    np.testing.assert_allclose(w.last_forces, reference.generalized_forces(x0, w.rotor_thrust, tau, v), rtol=1e-14)
    assert w.steps == 1 and w.time == pytest.approx(0.01)
    assert np.all(np.isfinite(x1))
    np.testing.assert_allclose(
        w.rotor_thrust, v.f_max * w.motors.speed**2, rtol=1e-15
    )  # motor output held over the sub-steps


@pytest.mark.parametrize("v", VEHICLES, ids=IDS)
def test_reset_world_flies_bit_identical_to_a_fresh_one(v: VehicleParams) -> None:
    """No history survives reset (Chipmunk's cached joint impulse included): runs are reproducible."""
    x0 = _moving_state(v)
    commands = np.random.default_rng(4).uniform([0, 0, -2], [5, 5, 2], size=(60, 3))[:, : v.command_dim]

    def fly(w: World) -> np.ndarray:
        w.reset(x0)
        return np.array([w.step(c) for c in commands])

    fresh = fly(World(v))
    used = World(v)
    for c in commands[::-1]:
        used.step(c)
    np.testing.assert_array_equal(fly(used), fresh)
    np.testing.assert_array_equal(fly(used), fresh)
