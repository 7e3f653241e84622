"""The one interface every control law implements (state in, command out).

A :class:`Controller` sees the *error* state (thesis ch. 3.1: "the state fed to the
controller is itself the error"), in SPEC section 1 order, and returns the command in
SI units: rotor thrusts ``[f_l, f_r]`` in N, plus the tail joint torque in N m for the
tailed vehicle. The controller node, the in-process runner and ``birotor cases`` (which
flies and evaluates every controller) depend only on this protocol (cf. stable-baselines3's
``PolicyPredictor``); the simulator node never sees a controller, only its commands.

A goal point other than the origin is a shift of coordinates: :func:`error_state`.
"""

from __future__ import annotations

import math
from pathlib import Path
from typing import Any, Protocol, runtime_checkable

import numpy as np

from sim_node.params import SimConfig, VehicleParams


@runtime_checkable
class Controller(Protocol):
    """State in, command out."""

    vehicle: VehicleParams

    def reset(self) -> None:
        """Forget any internal state (start of a run)."""

    def compute(self, error: np.ndarray) -> np.ndarray:
        """Command for the error state ``error``: [f_l, f_r] N (+ tau_tail N m)."""
        ...

    def describe(self) -> dict[str, Any]:
        """What the run file's metadata records about this controller (type, gains or policy hash)."""
        ...


def error_state(state: np.ndarray, goal: tuple[float, float] | np.ndarray = (0.0, 0.0)) -> np.ndarray:
    """The error state for a goal position (p_x, p_y): the goal is level and at rest."""
    err = np.array(state, dtype=float, copy=True)
    err[0] -= goal[0]
    err[1] -= goal[1]
    return err


def wrapped_angle(angle: float) -> float:
    """``angle`` in (-pi, pi], the same attitude (the simulator's angles are not wrapped: a vehicle that
    turned once has theta = 2 pi; the control laws take the attitude, not the turns)."""
    if -math.pi < angle <= math.pi:  # (nearly always: as it is, exactly)
        return angle
    w = math.remainder(angle, math.tau)
    return math.pi if w == -math.pi else w


CONTROLLER_KINDS = ("pd", "policy")


def build_controller(kind: str, vehicle: VehicleParams, config: SimConfig | None = None,
                     gains_file: str | Path | None = None, policy_file: str | Path | None = None) -> Controller:
    """The one construction of a control law, for the controller node, ``birotor rollout``, ``fly`` and
    ``cases``: ``pd`` with ``gains_file`` (None / "" = the vehicle's shipped gains; a file may give some
    gains only), ``policy`` with ``policy_file`` (a file, a ``birotor train`` folder or a shipped
    policy's name; ``config``: the sim's SimConfig, for the rotor-speed estimate). Which options go
    with which kind is each caller's check (their messages name their own options); a bad file is a
    ValueError naming it."""
    if kind == "pd":
        from controller_nodes.pd import PDController, PDGains

        return PDController(vehicle, PDGains.load(gains_file or None, vehicle.tail))
    if kind != "policy":
        raise ValueError(f"controller must be one of {CONTROLLER_KINDS}, got {kind!r}")
    if not policy_file:
        raise ValueError("a policy controller needs a policy file")
    try:
        from controller_nodes import policy
    except ImportError as exc:
        raise ValueError(f"the policy controller is not available: {exc}") from exc
    return policy.load_policy_controller(policy.resolve_policy(str(policy_file)), vehicle, config or SimConfig())
