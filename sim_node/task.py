"""The control task as an MDP (SPEC section 2, thesis 4.18-4.22).

Reward, termination and the initial-state distribution, shared by the gym env, the
PD tuner, the in-process runner and the offline evaluator, so all four score a run
the same way.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from sim_node.motor import thrust_to_action
from sim_node.params import VehicleParams

BOX_HALF_WIDTH = 5.0  # m; 4.20: |p|_inf > 5 terminates
EPISODE_STEPS = 400  # 4 s at dt = 0.01
MAX_REWARD = 25.0


@dataclass(frozen=True)
class RewardWeights:
    """Table 4.1."""

    k_p: float
    k_v: float
    k_theta: float
    k_omega: float
    k_a: float
    k_phi: float = 0.0
    k_phidot: float = 0.0

    @classmethod
    def for_vehicle(cls, vehicle: VehicleParams) -> RewardWeights:
        if vehicle.tail:
            return cls(k_p=20, k_v=2, k_theta=4, k_omega=0, k_a=1, k_phi=2, k_phidot=0.2)
        return cls(k_p=20, k_v=2, k_theta=1, k_omega=0, k_a=1)


def normalized_action(command: np.ndarray, vehicle: VehicleParams) -> np.ndarray:
    """SI command -> normalized action (3.26): rotors a = 2F/f_max - 1, tail tau / tau_max."""
    cmd = np.asarray(command, dtype=float)
    a = thrust_to_action(cmd[..., :2], vehicle.f_max)
    if vehicle.tail:
        a = np.concatenate([a, cmd[..., 2:3] / vehicle.tail_torque_max], axis=-1)
    return a


def hover_action(vehicle: VehicleParams) -> np.ndarray:
    """a_h: the rotor command that balances gravity (1/3 at thrust-to-weight 1.5); 0 for the tail."""
    a_h = float(thrust_to_action(vehicle.hover_thrust, vehicle.f_max))
    return np.array([a_h, a_h] + ([0.0] if vehicle.tail else []))


def reward(
    error: np.ndarray, action: np.ndarray, vehicle: VehicleParams, weights: RewardWeights | None = None
) -> np.ndarray:
    """Eq. 4.21 / 4.22 with L1 norms; ``error`` (..., state_dim), ``action`` normalized (..., action_dim).

    Vectorized over leading axes. The tail's action enters ``|a - a_h|_1`` with a
    hover value of 0 (our reading: the thesis's a_t is the whole action vector).
    """
    w = weights or RewardWeights.for_vehicle(vehicle)
    e = np.asarray(error, dtype=float)
    a = np.asarray(action, dtype=float)
    cost = (
        w.k_p * (np.abs(e[..., 0]) + np.abs(e[..., 1]))
        + w.k_v * (np.abs(e[..., 3]) + np.abs(e[..., 4]))
        + w.k_theta * np.abs(e[..., 2])
        + w.k_omega * np.abs(e[..., 5])
        + w.k_a * np.sum(np.abs(a - hover_action(vehicle)), axis=-1)
    )
    if vehicle.tail:
        cost = cost + w.k_phi * np.abs(e[..., 6]) + w.k_phidot * np.abs(e[..., 7])
    return MAX_REWARD - cost


def out_of_box(error: np.ndarray) -> np.ndarray | bool:
    """4.20: the position error's infinity norm exceeds 5 m."""
    e = np.asarray(error)
    return np.maximum(np.abs(e[..., 0]), np.abs(e[..., 1])) > BOX_HALF_WIDTH


@dataclass(frozen=True)
class InitialStateDistribution:
    """4.18/4.19: |p_x| ~ U(px_low, px_high), |p_y| ~ U(py_low, py_high), random signs, rest zero.

    vanilla: ``vanilla(p_max)``; curriculum stage: the same with the stage's p_max;
    point-to-point: ``point_to_point(2.0)`` (p_y = 0, |p_x| = 2).
    """

    px_low: float = 0.0
    px_high: float = 3.0
    py_low: float = 0.0
    py_high: float = 3.0

    def __post_init__(self) -> None:
        for lo, hi in ((self.px_low, self.px_high), (self.py_low, self.py_high)):
            if not (0.0 <= lo <= hi < BOX_HALF_WIDTH):
                raise ValueError(f"initial-state bounds need 0 <= low <= high < {BOX_HALF_WIDTH}, got ({lo}, {hi})")

    @classmethod
    def vanilla(cls, p_max: float = 3.0) -> InitialStateDistribution:
        return cls(0.0, p_max, 0.0, p_max)

    @classmethod
    def point_to_point(cls, distance: float = 2.0) -> InitialStateDistribution:
        return cls(distance, distance, 0.0, 0.0)

    def sample(self, rng: np.random.Generator, vehicle: VehicleParams) -> np.ndarray:
        state = np.zeros(vehicle.state_dim)
        signs = rng.choice([-1.0, 1.0], size=2)
        state[0] = signs[0] * rng.uniform(self.px_low, self.px_high)
        state[1] = signs[1] * rng.uniform(self.py_low, self.py_high)
        return state
