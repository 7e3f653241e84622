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

import numpy as np

from sim_node.params import VehicleParams


def thrust_to_action(thrust: np.ndarray | float, f_max: float) -> np.ndarray:
    """Thrust in N -> normalized rotor command a in [-1, 1] (inverse of 4.23 + 4.25)."""
    return 2.0 * np.asarray(thrust, dtype=float) / f_max - 1.0


def action_to_thrust(action: np.ndarray | float, f_max: float) -> np.ndarray:
    """Normalized rotor command a -> the steady thrust it asks for, N."""
    return f_max * (np.asarray(action, dtype=float) + 1.0) / 2.0


class MotorModel:
    """Two rotor motors with the thesis's low-pass speed dynamics."""

    def __init__(self, vehicle: VehicleParams, dt: float) -> None:
        self.f_max = vehicle.f_max
        self.gain = 4.0 * dt / vehicle.motor_settling_time  # 4.27
        if not 0.0 < self.gain <= 1.0:
            raise ValueError(
                f"motor filter gain 4 dt / t_s = {self.gain:.3f} must be in (0, 1]: "
                f"dt={dt} is too large for t_s={vehicle.motor_settling_time}"
            )
        self.hover_speed = float(np.sqrt(vehicle.hover_thrust / self.f_max))
        self.speed = np.full(2, self.hover_speed)

    def reset(self, speed: np.ndarray | None = None) -> None:
        """Set normalized rotor speeds; default: the hover speed (the vehicle starts hovering)."""
        if speed is None:
            self.speed[:] = self.hover_speed
        else:
            s = np.asarray(speed, dtype=float)
            if s.shape != (2,) or not np.all(np.isfinite(s)) or np.any(s < 0) or np.any(s > 1):
                raise ValueError(f"rotor speeds must be two finite values in [0, 1], got {speed!r}")
            self.speed[:] = s

    def step(self, thrust_cmd: np.ndarray) -> np.ndarray:
        """Advance one control step with thrust commands in [0, f_max] N; return actual thrusts, N."""
        speed_cmd = np.sqrt(thrust_cmd / self.f_max)  # 4.25/4.26 with a = 2F/f_max - 1
        self.speed += self.gain * (speed_cmd - self.speed)  # 4.27
        return self.thrust

    @property
    def thrust(self) -> np.ndarray:
        return self.f_max * self.speed**2  # 4.23/4.24
