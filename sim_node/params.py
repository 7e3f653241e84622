"""Vehicle and simulation parameters (SPEC.md section 1, thesis Table 4.2).

Everything is a frozen dataclass: values are validated on construction, derived
quantities are properties, and variants are built with :func:`dataclasses.replace`
(which re-runs the validation).
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass, replace
from typing import Any

# Names of the state vector's entries, in SPEC section 1 order (thesis 3.5 / 4.1).
STATE_NAMES_NO_TAIL: tuple[str, ...] = ("p_x", "p_y", "theta", "v_x", "v_y", "omega")
STATE_NAMES_TAIL: tuple[str, ...] = STATE_NAMES_NO_TAIL + ("phi", "phi_dot")


def _require(condition: bool, message: str) -> None:
    if not condition:
        raise ValueError(message)


@dataclass(frozen=True)
class VehicleParams:
    """Physical parameters of the bi-rotor, with or without tail.

    Units: SI. ``thrust_to_weight`` is ``2 f_max / (total mass * g)``: SPEC uses the
    *total* mass so that the tailed vehicle (body 0.4 kg + tail 0.4 kg) can hover.
    """

    tail: bool = False
    g: float = 9.81
    body_mass: float = 0.8  # M, kg
    tail_mass: float = 0.0  # m, kg
    half_span: float = 0.5  # d, m: body centre to each rotor
    tail_com: float = 0.25  # d', m: joint to tail centre of mass
    thrust_to_weight: float = 1.5
    motor_settling_time: float = 0.15  # t_s, s (2 % settling of the motor low-pass)
    tail_torque_max: float = 2.0  # N m; SPEC's choice (tail gravity torque peaks at m g d' = 0.98)

    def __post_init__(self) -> None:
        for name in ("g", "body_mass", "half_span", "thrust_to_weight", "motor_settling_time"):
            value = getattr(self, name)
            _require(math.isfinite(value) and value > 0, f"{name} must be a positive finite number, got {value!r}")
        _require(
            math.isfinite(self.tail_mass) and self.tail_mass >= 0,
            f"tail_mass must be >= 0, got {self.tail_mass!r}",
        )
        if self.tail:
            _require(self.tail_mass > 0, f"a tailed vehicle needs tail_mass > 0, got {self.tail_mass!r}")
            _require(
                math.isfinite(self.tail_com) and self.tail_com > 0,
                f"tail_com must be a positive finite number, got {self.tail_com!r}",
            )
            _require(
                math.isfinite(self.tail_torque_max) and self.tail_torque_max > 0,
                f"tail_torque_max must be a positive finite number, got {self.tail_torque_max!r}",
            )
        else:
            _require(self.tail_mass == 0, f"a vehicle without tail must have tail_mass 0, got {self.tail_mass!r}")
        _require(
            self.thrust_to_weight > 1.0,
            f"thrust_to_weight must exceed 1 for the vehicle to hover, got {self.thrust_to_weight!r}",
        )

    # --- constructors -------------------------------------------------------------------
    @classmethod
    def no_tail(cls) -> VehicleParams:
        """Thesis Table 4.2, column 'Bi-rotor'."""
        return cls()

    @classmethod
    def with_tail(cls) -> VehicleParams:
        """Thesis Table 4.2, column 'Bi-rotor with tail'."""
        return cls(tail=True, body_mass=0.4, tail_mass=0.4)

    @classmethod
    def for_tail(cls, tail: bool) -> VehicleParams:
        return cls.with_tail() if tail else cls.no_tail()

    @classmethod
    def from_dict(cls, values: dict[str, Any]) -> VehicleParams:
        """Build from a mapping (YAML, ROS parameters, run metadata); unknown keys are an error."""
        known = set(cls.__dataclass_fields__)
        unknown = set(values) - known
        if unknown:
            raise ValueError(f"unknown vehicle parameter(s): {sorted(unknown)}; known: {sorted(known)}")
        base = cls.for_tail(bool(values.get("tail", False)))
        return replace(base, **values)

    def to_dict(self) -> dict[str, Any]:
        return asdict(self)

    # --- derived values -----------------------------------------------------------------
    @property
    def total_mass(self) -> float:
        return self.body_mass + self.tail_mass

    @property
    def f_max(self) -> float:
        """Maximum thrust of one rotor, N (5.886 N for both of SPEC's vehicles)."""
        return self.thrust_to_weight * self.total_mass * self.g / 2.0

    @property
    def hover_thrust(self) -> float:
        """Per-rotor thrust that balances gravity, N."""
        return self.total_mass * self.g / 2.0

    @property
    def body_inertia(self) -> float:
        """I = M (2d)^2 / 12: a uniform rod (not given in the thesis)."""
        return self.body_mass * (2.0 * self.half_span) ** 2 / 12.0

    @property
    def tail_inertia(self) -> float:
        """I_tail = m (2d')^2 / 12 about the tail's own centre: a uniform rod of length 2d'."""
        return self.tail_mass * (2.0 * self.tail_com) ** 2 / 12.0 if self.tail else 0.0

    @property
    def state_names(self) -> tuple[str, ...]:
        return STATE_NAMES_TAIL if self.tail else STATE_NAMES_NO_TAIL

    @property
    def state_dim(self) -> int:
        return len(self.state_names)

    @property
    def command_dim(self) -> int:
        """[f_l, f_r] in N, plus tau_tail in N m with tail."""
        return 3 if self.tail else 2

    @property
    def coordinate_names(self) -> tuple[str, ...]:
        """Generalized coordinates q (thesis 4.3): p_x, p_y, theta [, phi]."""
        return ("p_x", "p_y", "theta", "phi") if self.tail else ("p_x", "p_y", "theta")


@dataclass(frozen=True)
class SimConfig:
    """Integration settings of the pymunk world.

    ``dt`` is the control step (thesis: 0.01 s). Each control step is split into
    ``substeps`` pymunk steps; the default comes from the convergence study in
    ``tests/test_reference.py`` and ``birotor bench converge`` (see README).
    ``iterations`` is pymunk's constraint-solver iteration count (matters only for the
    tail's pivot joint).
    """

    dt: float = 0.01
    substeps: int = 10
    iterations: int = 10

    def __post_init__(self) -> None:
        _require(math.isfinite(self.dt) and self.dt > 0, f"dt must be a positive finite number, got {self.dt!r}")
        _require(
            isinstance(self.substeps, int) and self.substeps >= 1,
            f"substeps must be an integer >= 1, got {self.substeps!r}",
        )
        _require(
            isinstance(self.iterations, int) and self.iterations >= 1,
            f"iterations must be an integer >= 1, got {self.iterations!r}",
        )

    @property
    def physics_dt(self) -> float:
        return self.dt / self.substeps

    def to_dict(self) -> dict[str, Any]:
        return asdict(self)
