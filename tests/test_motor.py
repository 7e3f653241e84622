"""Motor model (thesis 4.23-4.27): settling time, hover action, thrust <-> action."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from sim_node.motor import MotorModel, action_to_thrust, thrust_to_action
from sim_node.params import SimConfig, VehicleParams
from sim_node.task import hover_action

DT = SimConfig().dt


def _settling_time(motor: MotorModel, target_thrust: float, start_speed: float) -> float:
    """First time the speed is within 2 % of the commanded speed step (and stays there)."""
    motor.reset(np.array([start_speed, start_speed]))
    target = np.sqrt(target_thrust / motor.f_max)
    band = 0.02 * abs(target - start_speed)
    inside = []
    for _ in range(100):
        motor.step(np.array([target_thrust, target_thrust]))
        inside.append(bool(np.all(np.abs(motor.speed - target) <= band)))
    first = inside.index(True)
    assert all(inside[first:]), "a first-order filter does not leave the band once inside"
    return (first + 1) * DT


@pytest.mark.parametrize("tail", [False, True])
def test_step_response_settles_within_t_s(tail: bool) -> None:
    v = VehicleParams.for_tail(tail)
    motor = MotorModel(v, DT)
    # 0 -> full speed, and hover -> full, and full -> hover: all the same first-order response.
    for target, start in ((v.f_max, 0.0), (v.f_max, motor.hover_speed), (v.hover_thrust, 1.0)):
        t = _settling_time(motor, target, start)
        # gain 4 dt / t_s = 0.267: (1 - 0.267)^k <= 0.02 first at k = 13, i.e. 0.13 s: within
        # t_s = 0.15 s, and not much earlier (at 0.12 s it is still at 97.6 %).
        assert 0.12 < t <= v.motor_settling_time
        assert t == pytest.approx(0.13)


def test_filter_is_first_order_with_gain_4dt_over_ts() -> None:
    v = VehicleParams.no_tail()
    motor = MotorModel(v, DT)
    gain = 4 * DT / v.motor_settling_time
    assert motor.gain == pytest.approx(gain)
    motor.reset(np.zeros(2))
    speeds = []
    for _ in range(30):
        motor.step(np.array([v.f_max, v.f_max]))
        speeds.append(motor.speed[0])
    k = np.arange(1, 31)
    np.testing.assert_allclose(speeds, 1 - (1 - gain) ** k, rtol=1e-12)
    # Thrust is f_max w^2 (4.23/4.24) of the filtered speed.
    np.testing.assert_allclose(motor.thrust, v.f_max * motor.speed**2, rtol=1e-15)


@pytest.mark.parametrize("tail", [False, True])
def test_hover_action_is_one_third(tail: bool) -> None:
    v = VehicleParams.for_tail(tail)
    assert float(thrust_to_action(v.hover_thrust, v.f_max)) == pytest.approx(1 / 3, abs=1e-12)
    np.testing.assert_allclose(hover_action(v)[:2], [1 / 3, 1 / 3], atol=1e-12)
    motor = MotorModel(v, DT)  # starts at hover speed: the vehicle starts hovering
    np.testing.assert_allclose(motor.thrust, v.hover_thrust, rtol=1e-14)


def test_thrust_action_round_trip() -> None:
    v = VehicleParams.no_tail()
    thrust = np.random.default_rng(0).uniform(0, v.f_max, size=(50, 2))
    np.testing.assert_allclose(action_to_thrust(thrust_to_action(thrust, v.f_max), v.f_max), thrust, rtol=1e-14)
    np.testing.assert_allclose(thrust_to_action([0.0, v.f_max], v.f_max), [-1.0, 1.0])
    actions = np.linspace(-1, 1, 11)
    np.testing.assert_allclose(thrust_to_action(action_to_thrust(actions, v.f_max), v.f_max), actions, atol=1e-14)


def test_steady_command_gives_commanded_thrust() -> None:
    v = VehicleParams.no_tail()
    motor = MotorModel(v, DT)
    cmd = np.array([1.0, 5.0])
    for _ in range(200):
        motor.step(cmd)
    np.testing.assert_allclose(motor.thrust, cmd, rtol=1e-12)


@pytest.mark.parametrize("bad", [[np.nan, 1.0], [-0.1, 1.0], [1.0, 6.0], [1.0, 2.0, 3.0], "fast"])
def test_bad_thrust_command_raises_and_keeps_speeds(bad: object) -> None:
    v = VehicleParams.no_tail()
    motor = MotorModel(v, DT)
    motor.reset(np.array([0.3, 0.6]))
    with pytest.raises(ValueError, match="thrust commands must be two finite values"):
        motor.step(bad)  # type: ignore[arg-type]
    np.testing.assert_array_equal(motor.speed, [0.3, 0.6])


@pytest.mark.parametrize("bad", [[0.5], [0.5, 1.5], [-0.1, 0.5], [np.inf, 0.5], "x"])
def test_bad_rotor_speeds_raise_and_keep_speeds(bad: object) -> None:
    motor = MotorModel(VehicleParams.no_tail(), DT)
    before = motor.speed
    with pytest.raises(ValueError, match="rotor speeds must be two"):
        motor.reset(bad)  # type: ignore[arg-type]
    np.testing.assert_array_equal(motor.speed, before)


def test_too_large_dt_is_rejected() -> None:
    v = VehicleParams.no_tail()
    with pytest.raises(ValueError, match=r"4 dt / t_s = 2\.667"):
        MotorModel(v, 0.1)
    slow = dataclasses.replace(v, motor_settling_time=0.02)
    with pytest.raises(ValueError, match=r"t_s=0\.02"):
        MotorModel(slow, DT)
