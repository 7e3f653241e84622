"""Vehicle and simulation parameters (SPEC.md section 1, thesis Table 4.2).

Everything is a frozen dataclass: values are validated on construction, derived
quantities are properties, and variants are built with :func:`dataclasses.replace`
(which re-runs the validation).
"""

from __future__ import annotations

import math
import numbers
from dataclasses import asdict, dataclass, replace
from typing import Any, TypeGuard

# Names of the state vector's entries, in SPEC section 1 order (thesis 3.5 / 4.1).
# The longest run, in s of sim time: its stamps in nanoseconds stay well inside int64 (9.2e9 s). The simulator
# refuses a longer duration (sim_node.lockstep.SimNodeConfig); a run file's reader takes a longer one as open.
MAX_DURATION_S = 1e9
STATE_NAMES_NO_TAIL: tuple[str, ...] = ("p_x", "p_y", "theta", "v_x", "v_y", "omega")
STATE_NAMES_TAIL: tuple[str, ...] = (*STATE_NAMES_NO_TAIL, "phi", "phi_dot")


def _require(condition: bool, message: str) -> None:
    if not condition:
        raise ValueError(message)


def control_steps(duration: float, dt: float) -> int:
    """The control steps a run of ``duration`` seconds makes at step ``dt``: ``round(duration / dt)``
    (half to even: exactly half a step makes none). Every run counts its steps so (the in-process
    runner, the sim node); the command-line checks refuse a duration that makes none."""
    return round(duration / dt)


def makes_no_step(duration: float, dt: float) -> bool:
    """Whether a run of ``duration`` s makes no control step as :func:`control_steps` counts them (exactly
    half a step makes none): the duration checks of the command line, the tuner and the cases. Divides
    only below ``dt``, so that a huge duration (1e308) cannot overflow ``round``."""
    return duration < dt and control_steps(duration, dt) < 1


def is_number(value: object) -> TypeGuard[float]:
    """A real, finite number (YAML and JSON may give ints); bools and strings are not numbers here."""
    return isinstance(value, numbers.Real) and not isinstance(value, bool) and math.isfinite(value)


def _is_count(value: object) -> bool:
    return isinstance(value, numbers.Integral) and not isinstance(value, bool) and int(value) >= 1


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
        _require(isinstance(self.tail, bool), f"tail must be true or false, got {self.tail!r}")
        for name in ("g", "body_mass", "half_span", "thrust_to_weight", "motor_settling_time"):
            value = getattr(self, name)
            _require(is_number(value) and value > 0, f"{name} must be a positive finite number, got {value!r}")
        _require(
            is_number(self.tail_mass) and self.tail_mass >= 0,
            f"tail_mass must be a finite number >= 0, got {self.tail_mass!r}",
        )
        for name in ("tail_com", "tail_torque_max"):
            value = getattr(self, name)
            # Checked even without tail: they are recorded in run metadata and reused by with-tail variants.
            _require(is_number(value) and value > 0, f"{name} must be a positive finite number, got {value!r}")
        if self.tail:
            _require(self.tail_mass > 0, f"a tailed vehicle needs tail_mass > 0, got {self.tail_mass!r}")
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
        tail = values.get("tail", False)
        if not isinstance(tail, bool):
            raise ValueError(f"tail must be true or false, got {tail!r}")
        base = cls.for_tail(tail)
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
    ``substeps`` pymunk steps. Chipmunk's step is explicit Euler, so the world converges
    to the analytic model at order 1 (``birotor bench converge``, asserted in
    ``tests/test_reference.py``): after 1 s of aggressive random inputs (thrust +-50 %
    around hover, tail torque +-1 N m) the final position error is 2.5 cm / 5.7 cm
    (no tail / tail) at 1 sub-step and 2.5 mm / 5.8 mm at the default 10. Ten is the
    smallest count that keeps both below 1 cm (a quarter of the 2 % settling band of
    the thesis's 2 m step; 5 sub-steps leave 1.2 cm with tail); it costs about twice
    the time of one sub-step per control step (``birotor bench sim``).

    ``iterations`` is pymunk's constraint-solver iteration count. It does not matter
    here: the only constraint, the tail's pivot, is one 2x2 block that Chipmunk solves
    exactly in one iteration (1 and 10 agree to 1e-14); 10 is pymunk's default and
    keeps the world right if more constraints are ever added.
    """

    dt: float = 0.01
    substeps: int = 10
    iterations: int = 10

    def __post_init__(self) -> None:
        _require(is_number(self.dt) and self.dt > 0, f"dt must be a positive finite number, got {self.dt!r}")
        _require(_is_count(self.substeps), f"substeps must be an integer >= 1, got {self.substeps!r}")
        _require(_is_count(self.iterations), f"iterations must be an integer >= 1, got {self.iterations!r}")
        # numpy integers are accepted but stored as int, so that to_dict() serializes anywhere.
        object.__setattr__(self, "substeps", int(self.substeps))
        object.__setattr__(self, "iterations", int(self.iterations))
        object.__setattr__(self, "dt", float(self.dt))

    @property
    def physics_dt(self) -> float:
        return self.dt / self.substeps

    def to_dict(self) -> dict[str, Any]:
        return asdict(self)
