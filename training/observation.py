"""Observation layouts shared by the gym env and the numpy policy controller (numpy only).

The thesis's policy sees the error state (3.5 / 4.1). The motor lag (4.27) makes the
rotor speeds hidden state: the same error state with different rotor speeds needs a
different command, which is one explanation for the thesis's steady-state errors
(Table 6.2). Two extensions make that hidden state visible (SPEC section 2):

``state``
    the error state, SPEC order: p_x, p_y [m], theta [rad], v_x, v_y [m/s], omega [rad/s]
    (+ phi [rad], phi_dot [rad/s] with tail).
``state+rotor``
    the error state plus the two normalized rotor speeds ``w_l, w_r`` in [0, 1]
    (thrust = f_max w^2, 4.23/4.24; hover w = sqrt(1/1.5) = 0.816).
``state+prev_action``
    the error state plus the previous normalized action ``a_l, a_r`` (+ ``a_tail``) in
    [-1, 1], as applied (after clipping). At the start of an episode it is the hover
    action (the rotors start at hover speed, ``World.reset``'s default).

This module must stay free of torch, stable-baselines3 and gymnasium: the controller
node imports it.
"""

from __future__ import annotations

from typing import Any

import numpy as np

from sim_node.params import VehicleParams

OBS_MODES: tuple[str, ...] = ("state", "state+rotor", "state+prev_action")

_STATE_UNITS = {
    "p_x": "m",
    "p_y": "m",
    "theta": "rad",
    "v_x": "m/s",
    "v_y": "m/s",
    "omega": "rad/s",
    "phi": "rad",
    "phi_dot": "rad/s",
}


def check_obs_mode(obs: str) -> str:
    if obs not in OBS_MODES:
        raise ValueError(f"unknown observation mode {obs!r}; choose one of {list(OBS_MODES)}")
    return obs


def action_names(vehicle: VehicleParams) -> tuple[str, ...]:
    return ("a_l", "a_r", "a_tail") if vehicle.tail else ("a_l", "a_r")


def observation_layout(vehicle: VehicleParams, obs: str) -> list[dict[str, str]]:
    """Name and unit of each observation entry, in order (written into policy files)."""
    check_obs_mode(obs)
    layout = [{"name": n, "unit": _STATE_UNITS[n], "meaning": f"error state {n}"} for n in vehicle.state_names]
    if obs == "state+rotor":
        for side in ("l", "r"):
            layout.append(
                {"name": f"w_{side}", "unit": "1", "meaning": "normalized rotor speed in [0, 1], thrust = f_max w^2"}
            )
    elif obs == "state+prev_action":
        for name in action_names(vehicle):
            layout.append({"name": f"{name}_prev", "unit": "1", "meaning": "previous normalized action in [-1, 1]"})
    return layout


def observation_dim(vehicle: VehicleParams, obs: str) -> int:
    return len(observation_layout(vehicle, obs))


def build_observation(
    error: np.ndarray, rotor_speed: np.ndarray, prev_action: np.ndarray, obs: str
) -> np.ndarray:
    """Observation(s) from the error state(s), rotor speeds (..., 2) and previous action(s) (..., act_dim)."""
    if obs == "state":
        return np.asarray(error, dtype=float)
    if obs == "state+rotor":
        return np.concatenate([error, rotor_speed], axis=-1)
    if obs == "state+prev_action":
        return np.concatenate([error, prev_action], axis=-1)
    raise ValueError(f"unknown observation mode {obs!r}; choose one of {list(OBS_MODES)}")


def _action_shape_error(vehicle: VehicleParams, expected: str, got: str) -> ValueError:
    # sim_node.world's CommandError (a ValueError), imported on the error path only: this module stays numpy-only
    # at import time (the controller node imports it).
    from sim_node.world import CommandError

    return CommandError(f"action must have shape {expected} = [{', '.join(action_names(vehicle))}], got {got}")


def check_action(action: Any, vehicle: VehicleParams, batch: int | None = None) -> np.ndarray:
    """``action`` as a float array of shape ``(act_dim,)`` (``batch=None``) or ``(batch, act_dim)``, or a
    :class:`sim_node.world.CommandError` naming the expected shape (nothing has been stepped)."""
    n = vehicle.command_dim
    expected = (n,) if batch is None else (batch, n)
    try:
        a = np.asarray(action, dtype=float)
    except (TypeError, ValueError):
        raise _action_shape_error(vehicle, str(expected), f"a non-numeric action {action!r}") from None
    if a.shape != expected:
        raise _action_shape_error(vehicle, str(expected), f"shape {a.shape}")
    return a


def action_to_command(action: np.ndarray, vehicle: VehicleParams) -> tuple[np.ndarray, np.ndarray]:
    """Normalized action(s) (..., act_dim) -> (clipped action, SI command [f_l, f_r] N (+ tau_tail N m)).

    Rotors: f = f_max (a + 1) / 2 (``sim_node.motor.action_to_thrust``); tail: tau = a tau_max.
    Actions are clipped to [-1, 1] first (a Gaussian policy samples outside it). A last axis other than
    act_dim (or a scalar) raises :class:`sim_node.world.CommandError`.
    """
    from sim_node.motor import action_to_thrust

    a = np.asarray(action, dtype=float)
    if a.ndim == 0 or a.shape[-1] != vehicle.command_dim:  # before the tail index below fails obscurely
        raise _action_shape_error(vehicle, f"(..., {vehicle.command_dim})", f"shape {a.shape}")
    a = np.clip(a, -1.0, 1.0)
    cmd = np.array(a, copy=True)
    cmd[..., :2] = action_to_thrust(a[..., :2], vehicle.f_max)
    if vehicle.tail:
        cmd[..., 2] = a[..., 2] * vehicle.tail_torque_max
    return a, cmd
