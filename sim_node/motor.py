"""Rotor motor model (thesis 4.23-4.27).

A normalized rotor command ``a`` in [-1, 1] becomes a speed command
``w' = sqrt((a + 1) / 2)`` (4.25/4.26); the normalized speed follows a first-order
discrete low pass ``w_t = (4 dt / t_s)(w'_t - w_{t-1}) + w_{t-1}`` (4.27), and the
thrust is ``f = f_max w^2`` (4.23/4.24). A steady thrust command of F newtons is
therefore ``a = 2 F / f_max - 1`` and ``w' = sqrt(F / f_max)``.

The filter runs once per control step ``dt`` (as in the thesis); the thrust it gives
is held over the physics sub-steps of that control step.
"""

from __future__ import annotations

import math

import numpy as np

from sim_node.params import VehicleParams


def thrust_to_action(thrust: np.ndarray | float, f_max: float) -> np.ndarray:
    """Thrust in N -> normalized rotor command a in [-1, 1] (inverse of 4.23 + 4.25)."""
    return 2.0 * np.asarray(thrust, dtype=float) / f_max - 1.0


def action_to_thrust(action: np.ndarray | float, f_max: float) -> np.ndarray:
    """Normalized rotor command a -> the steady thrust it asks for, N."""
    return f_max * (np.asarray(action, dtype=float) + 1.0) / 2.0


class MotorModel:
    """Two rotor motors with the thesis's low-pass speed dynamics.

    The speeds are kept as two Python floats: with two rotors, numpy's per-call overhead
    would be most of the cost of a control step. ``speed`` and ``thrust`` return arrays.
    """

    def __init__(self, vehicle: VehicleParams, dt: float) -> None:
        self.f_max = vehicle.f_max
        self.gain = 4.0 * dt / vehicle.motor_settling_time  # 4.27
        if not 0.0 < self.gain <= 1.0:
            raise ValueError(
                f"motor filter gain 4 dt / t_s = {self.gain:.3f} must be in (0, 1]: "
                f"dt={dt} is too large for t_s={vehicle.motor_settling_time}"
            )
        self._inv_f_max = 1.0 / self.f_max
        self.hover_speed = math.sqrt(vehicle.hover_thrust / self.f_max)
        self._w_l = self._w_r = self.hover_speed

    def reset(self, speed: np.ndarray | None = None) -> None:
        """Set normalized rotor speeds; default: the hover speed (the vehicle starts hovering)."""
        if speed is None:
            self._w_l = self._w_r = self.hover_speed
            return
        s = check_speeds(speed)
        self._w_l, self._w_r = float(s[0]), float(s[1])

    def step(self, thrust_cmd: np.ndarray) -> np.ndarray:
        """Advance one control step with thrust commands in [0, f_max] N; return actual thrusts, N."""
        try:
            cmd = np.asarray(thrust_cmd, dtype=float)
        except (TypeError, ValueError):
            cmd = np.zeros(0)  # reported below
        if cmd.shape != (2,) or not np.all(np.isfinite(cmd)) or np.any(cmd < 0) or np.any(cmd > self.f_max):
            raise ValueError(
                f"thrust commands must be two finite values in [0, {self.f_max:.4g}] N, got {thrust_cmd!r}"
            )
        return np.array(self.step_pair(float(cmd[0]), float(cmd[1])))

    def step_pair(self, f_l: float, f_r: float) -> tuple[float, float]:
        """:meth:`step` for two floats already known to be in [0, f_max]: the world's fast path."""
        k, inv = self.gain, self._inv_f_max
        # 4.25/4.26 (a = 2F/f_max - 1 gives w' = sqrt(F / f_max)), then the low pass 4.27.
        self._w_l += k * (math.sqrt(f_l * inv) - self._w_l)
        self._w_r += k * (math.sqrt(f_r * inv) - self._w_r)
        return self.f_max * self._w_l * self._w_l, self.f_max * self._w_r * self._w_r  # 4.23/4.24

    @property
    def speed(self) -> np.ndarray:
        """Normalized rotor speeds [w_l, w_r] in [0, 1] (a copy)."""
        return np.array([self._w_l, self._w_r])

    @property
    def thrust(self) -> np.ndarray:
        """Actual rotor thrusts [f_l, f_r], N (4.23/4.24)."""
        return np.array([self.f_max * self._w_l * self._w_l, self.f_max * self._w_r * self._w_r])


def check_speeds(speed: object) -> np.ndarray:
    """Validate normalized rotor speeds (two finite values in [0, 1]); return them as an array."""
    try:
        s = np.asarray(speed, dtype=float)
    except (TypeError, ValueError):
        raise ValueError(f"rotor speeds must be two numbers in [0, 1], got {speed!r}") from None
    if s.shape != (2,) or not np.all(np.isfinite(s)) or np.any(s < 0) or np.any(s > 1):
        raise ValueError(f"rotor speeds must be two finite values in [0, 1], got {speed!r}")
    return s
