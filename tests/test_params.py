"""Vehicle and simulation parameters: SPEC section 1's table, validation with clear messages."""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest

from sim_node.params import SimConfig, VehicleParams


@pytest.mark.parametrize("tail", [False, True])
def test_defaults_equal_spec_table(tail: bool) -> None:
    v = VehicleParams.for_tail(tail)
    assert v.tail is tail
    assert v.g == 9.81
    assert v.body_mass == (0.4 if tail else 0.8)
    assert v.tail_mass == (0.4 if tail else 0.0)
    assert v.total_mass == pytest.approx(0.8)
    assert v.half_span == 0.5
    assert v.tail_com == 0.25
    assert v.thrust_to_weight == 1.5
    assert v.motor_settling_time == 0.15
    assert v.tail_torque_max == 2.0
    # 2 f_max / (total mass g) = 1.5 with the *total* mass: 5.886 N for both vehicles.
    assert v.f_max == pytest.approx(5.886, abs=1e-12)
    assert v.hover_thrust == pytest.approx(0.8 * 9.81 / 2)
    assert v.body_inertia == pytest.approx(v.body_mass * (2 * 0.5) ** 2 / 12)
    assert v.tail_inertia == pytest.approx(0.4 * (2 * 0.25) ** 2 / 12 if tail else 0.0)
    assert v.state_dim == (8 if tail else 6)
    assert v.command_dim == (3 if tail else 2)
    assert v.state_names[:6] == ("p_x", "p_y", "theta", "v_x", "v_y", "omega")
    if tail:
        assert v.state_names[6:] == ("phi", "phi_dot")
        assert v.coordinate_names == ("p_x", "p_y", "theta", "phi")
    assert VehicleParams.no_tail() == VehicleParams()
    assert VehicleParams.with_tail() == VehicleParams.for_tail(True)


def test_sim_config_defaults() -> None:
    c = SimConfig()
    assert c.dt == 0.01  # thesis: one 0.01 s step per control step
    assert c.substeps == 10  # chosen from the convergence study (tests/test_reference.py)
    assert c.physics_dt == pytest.approx(0.001)
    assert c.to_dict() == {"dt": 0.01, "substeps": 10, "iterations": 10}


@pytest.mark.parametrize(
    ("change", "words"),
    [
        ({"body_mass": -0.8}, ["body_mass", "-0.8"]),
        ({"body_mass": 0.0}, ["body_mass", "0.0"]),
        ({"body_mass": math.nan}, ["body_mass", "nan"]),
        ({"body_mass": "0.8"}, ["body_mass", "'0.8'"]),
        ({"g": -9.81}, ["g", "-9.81"]),
        ({"half_span": 0}, ["half_span", "0"]),
        ({"motor_settling_time": -0.15}, ["motor_settling_time", "-0.15"]),
        ({"thrust_to_weight": 1.0}, ["thrust_to_weight", "hover", "1.0"]),
        ({"thrust_to_weight": 0.9}, ["thrust_to_weight", "hover", "0.9"]),
        ({"tail_mass": 0.1}, ["without tail", "tail_mass", "0.1"]),
        ({"tail_mass": -0.1}, ["tail_mass", "-0.1"]),
        ({"tail": "yes"}, ["tail", "'yes'"]),
    ],
)
def test_bad_vehicle_parameters_name_the_value(change: dict, words: list[str]) -> None:
    with pytest.raises(ValueError) as info:
        dataclasses.replace(VehicleParams.no_tail(), **change)
    for word in words:
        assert word in str(info.value)


@pytest.mark.parametrize(
    ("change", "words"),
    [
        ({"tail_mass": 0.0}, ["tailed vehicle", "tail_mass", "0.0"]),
        ({"tail_com": 0.0}, ["tail_com", "0.0"]),
        ({"tail_com": -0.25}, ["tail_com", "-0.25"]),
        ({"tail_torque_max": 0.0}, ["tail_torque_max", "0.0"]),
        ({"tail_torque_max": math.inf}, ["tail_torque_max", "inf"]),
    ],
)
def test_bad_tail_parameters_name_the_value(change: dict, words: list[str]) -> None:
    with pytest.raises(ValueError) as info:
        dataclasses.replace(VehicleParams.with_tail(), **change)
    for word in words:
        assert word in str(info.value)


@pytest.mark.parametrize(
    ("change", "words"),
    [
        ({"dt": 0.0}, ["dt", "0.0"]),
        ({"dt": -0.01}, ["dt", "-0.01"]),
        ({"dt": math.inf}, ["dt", "inf"]),
        ({"substeps": 0}, ["substeps", "0"]),
        ({"substeps": 2.5}, ["substeps", "2.5"]),
        ({"substeps": True}, ["substeps", "True"]),
        ({"iterations": 0}, ["iterations", "0"]),
    ],
)
def test_bad_sim_config_names_the_value(change: dict, words: list[str]) -> None:
    with pytest.raises(ValueError) as info:
        SimConfig(**change)
    for word in words:
        assert word in str(info.value)


def test_numpy_scalars_are_accepted() -> None:
    c = SimConfig(dt=np.float64(0.005), substeps=np.int64(4))
    assert c.physics_dt == pytest.approx(0.00125)
    assert type(c.substeps) is int and type(c.to_dict()["dt"]) is float
    assert VehicleParams(body_mass=np.float64(1.0)).f_max == pytest.approx(1.5 * 9.81 / 2)


def test_frozen_and_replace_revalidates() -> None:
    v = VehicleParams.no_tail()
    with pytest.raises(dataclasses.FrozenInstanceError):
        v.body_mass = 1.0  # type: ignore[misc]
    heavier = dataclasses.replace(v, body_mass=1.0)
    assert heavier.f_max == pytest.approx(1.5 * 1.0 * 9.81 / 2)
    assert v.body_mass == 0.8
    with pytest.raises(ValueError, match="substeps"):
        dataclasses.replace(SimConfig(), substeps=-1)


@pytest.mark.parametrize("tail", [False, True])
def test_dict_round_trip(tail: bool) -> None:
    v = VehicleParams.for_tail(tail)
    assert VehicleParams.from_dict(v.to_dict()) == v
    # A partial mapping starts from the matching Table 4.2 column.
    assert VehicleParams.from_dict({"tail": True}) == VehicleParams.with_tail()
    assert VehicleParams.from_dict({"body_mass": 1.0}).body_mass == 1.0


def test_from_dict_rejects_unknown_keys_and_bad_tail_flag() -> None:
    with pytest.raises(ValueError, match=r"unknown vehicle parameter\(s\): \['mass'\]"):
        VehicleParams.from_dict({"mass": 1.0})
    with pytest.raises(ValueError, match="tail must be true or false, got 'false'"):
        VehicleParams.from_dict({"tail": "false"})
