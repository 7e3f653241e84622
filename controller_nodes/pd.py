"""Cascaded PD controller (thesis 3.13-3.20, SPEC section 3) and its tail extension (5.4-5.6).

Outer loop: horizontal and vertical PD give the desired force (3.15/3.16, with the
vehicle's *total* mass in the feed-forward); the total thrust keeps its vertical
projection (3.17); the desired body angle is the direction of the desired force,
clipped (3.18/3.19). Inner loop: an angular PD gives the torque (3.20); the mixer
(3.14) turns thrust and torque into rotor thrusts, keeping the torque when a rotor
saturates (attitude priority, :meth:`PDController.mix`).

**Erratum 3.18.** The thesis prints ``theta_des = atan2(f_x,des, f_y,des)``. Since
``f_x = -f sin(theta)`` (3.6), that tilts the wrong way (from (2, 0) the vehicle flies
off). The consistent law is ``theta_des = atan2(-f_x,des, f_y,des)``; the printed one
is kept behind ``PDGains.printed_eq_3_18`` so a test can show it diverging.

**Downward desired force.** More than about 1 m above the goal, ``f_y,des`` (3.16) is
negative: the desired force points down, which rotors that push along the body axis
cannot make (3.17 gives f <= 0, and the rotors cut). Its angle is then beyond +-90 deg,
clipped to +-theta_max with the sign of a near-zero ``f_x,des``: the desired tilt
flipped between the two limits step by step, and a pure vertical step from (0, 3) tilted
0.59 rad and drifted sideways. The angle is taken of the desired force with its vertical
part at least ``FY_ANGLE_FLOOR`` of the weight: under a downward demand the tilt follows the
horizontal demand alone, smoothly (a level body for a pure vertical step; the full tilt once
|f_x,des| > 0.066 of the weight, about 0.13 m aside at rest); above the floor 3.18 is unchanged.
Angles are wrapped to (-pi, pi] (the simulator's are not: a vehicle that turned once has
theta = 2 pi).
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import asdict, dataclass, fields, replace
from pathlib import Path
from typing import Any

import numpy as np
import yaml

from controller_nodes.base import wrapped_angle
from sim_node.params import VehicleParams

CONFIG_DIR = Path(__file__).resolve().parent / "config"
BODY_GAINS = ("k_px", "k_dx", "k_py", "k_dy", "k_ptheta", "k_dtheta")
FY_ANGLE_FLOOR = 0.1  # of the weight M g: the least vertical force the desired angle is taken of (module doc)
TAIL_GAINS = ("k_ptheta_tail", "k_dtheta_tail", "k_pphi", "k_dphi")


def _gains_mapping(path: Path) -> dict[Any, Any]:
    """The mapping of a gains file: ``<node>: {ros__parameters: {...}}`` or flat (:meth:`PDGains.from_yaml`)."""
    try:
        data = yaml.load(path.read_text(), Loader=_UniqueKeyLoader)  # a SafeLoader subclass: no arbitrary objects
    except yaml.YAMLError as exc:
        raise ValueError(f"{path}: not valid YAML: {yaml_error_line(exc)}") from exc
    except (OSError, UnicodeDecodeError) as exc:
        raise ValueError(f"{path}: cannot read gains file: {exc}") from exc
    except RecursionError as exc:  # PyYAML's composer recurses per nesting level
        raise ValueError(f"{path}: nested too deeply to be a gains file") from exc
    if not isinstance(data, dict):
        raise ValueError(f"{path}: expected a mapping of gains, got {type(data).__name__}")
    if len(data) == 1:
        (node, inner) = next(iter(data.items()))
        if isinstance(inner, dict) and "ros__parameters" in inner:
            data = inner["ros__parameters"]
            if not isinstance(data, dict):
                raise ValueError(f"{path}: {node}.ros__parameters must be a mapping, got {type(data).__name__}")
    return data


def filled_gains_note(path: str | Path, tail: bool) -> str | None:
    """What a partial gains file took from the vehicle's shipped gains (:meth:`PDGains.from_yaml`), in
    words for the command line; None for a file that gives them all (a student's Table 6.1 file without
    ``theta_max`` flew the shipped 0.5844 rad, not the 0.6 of :meth:`PDGains.thesis`, unsaid)."""
    given = set(_gains_mapping(Path(path)))
    names = BODY_GAINS + (TAIL_GAINS if tail else ()) + ("theta_max",)
    missing = [n for n in names if n not in given]
    if not missing:
        return None
    return f"{path} does not give {', '.join(missing)}: taken from the shipped {default_gains_path(tail).name}"


class _UniqueKeyLoader(yaml.SafeLoader):
    """PyYAML's safe loader, refusing a key given twice in one mapping (PyYAML keeps the last silently:
    a gains file with ``k_px`` twice would fly a value the reader of the file may not have meant)."""

    def construct_mapping(self, node: yaml.MappingNode, deep: bool = False) -> dict[Any, Any]:
        seen: set[Any] = set()
        for key_node, _ in node.value:
            key = self.construct_object(key_node, deep=deep)  # type: ignore[no-untyped-call]
            if key in seen:
                raise yaml.constructor.ConstructorError(
                    None, None, f"key {key!r} given twice", key_node.start_mark)
            seen.add(key)
        return super().construct_mapping(node, deep=deep)


def yaml_error_line(exc: yaml.YAMLError) -> str:
    """PyYAML's multi-line report as one line: ``line L, column C: problem`` (1-based, as editors count)."""
    mark = getattr(exc, "problem_mark", None)
    problem = getattr(exc, "problem", None) or str(exc).splitlines()[0]
    context = getattr(exc, "context", None)
    where = f"line {mark.line + 1}, column {mark.column + 1}: " if mark is not None else ""
    return f"{where}{problem}" + (f" ({context})" if context else "")


@dataclass(frozen=True)
class PDGains:
    """Gains of the cascaded PD (Table 6.1 names). Tail gains are used only with tail.

    ``theta_max`` (rad) is the clip of 3.18/3.19, symmetric. The thesis does not give
    it; our default keeps the total thrust needed to hold altitude, M g / cos(theta),
    within the 1.5 thrust-to-weight ratio with a margin (acos(1/1.5) = 0.84 rad). The
    shipped gain files carry a tuned value (``training.pd_tuner`` searches [0.2, 0.75]).
    The field defaults are Table 6.1's no-tail column; ``default(tail)`` reads the shipped
    files (found by ``birotor tune-pd``; their header says how).
    """

    k_px: float = 3.23
    k_dx: float = 2.57
    k_py: float = 4.45
    k_dy: float = 2.89
    k_ptheta: float = 11.79
    k_dtheta: float = 2.40
    k_ptheta_tail: float = 0.0
    k_dtheta_tail: float = 0.0
    k_pphi: float = 0.0
    k_dphi: float = 0.0
    theta_max: float = 0.6
    printed_eq_3_18: bool = False

    def __post_init__(self) -> None:
        for f in fields(self):
            value = getattr(self, f.name)
            if f.name == "printed_eq_3_18":
                if not isinstance(value, bool):
                    raise ValueError(f"printed_eq_3_18 must be a bool, got {value!r}")
                continue
            if isinstance(value, bool) or not isinstance(value, (int, float)) or not math.isfinite(value):
                raise ValueError(f"gain {f.name} must be a finite number, got {value!r}")
            if f.name in BODY_GAINS and value < 0:
                # The law's signs are built in (SPEC section 3): a negative body gain pushes away from the goal. The
                # tail gains have no fixed sign (Table 6.1's k_pphi is negative; the tuner searches both).
                raise ValueError(f"gain {f.name} must be >= 0 (the signs are in the law), got {value!r}")
        if not 0.0 < self.theta_max < math.pi / 2:
            raise ValueError(f"theta_max must be in (0, pi/2) rad, got {self.theta_max!r}")

    # --- Table 6.1 --------------------------------------------------------------------
    @classmethod
    def thesis(cls, tail: bool) -> PDGains:
        """The thesis's Table 6.1 gains (tuned on its Box2D model)."""
        if not tail:
            return cls()
        return cls(
            k_px=3.42, k_dx=2.78, k_py=5.18, k_dy=3.18, k_ptheta=4.40, k_dtheta=1.11,
            k_ptheta_tail=3.43, k_dtheta_tail=0.93, k_pphi=-0.80, k_dphi=1.00,
        )

    @classmethod
    def default(cls, tail: bool) -> PDGains:
        """The gains shipped with this project (found by ``birotor tune-pd``)."""
        return cls.from_yaml(default_gains_path(tail), tail=tail, base=cls())  # (a complete file: the base is unused)

    # --- YAML (ros__parameters layout) ------------------------------------------------
    @classmethod
    def from_dict(cls, values: dict[str, Any]) -> PDGains:
        known = {f.name for f in fields(cls)}
        unknown = set(values) - known
        if unknown:
            raise ValueError(f"unknown PD gain(s): {sorted(unknown)}; known: {sorted(known)}")
        return replace(cls(), **values)

    @classmethod
    def from_yaml(cls, path: str | Path, tail: bool | None = None, base: PDGains | None = None) -> PDGains:
        """Read gains from ``<node>: {ros__parameters: {gains...}}`` or a flat mapping.

        Every problem (unreadable file, malformed YAML, a key given twice, unknown key,
        non-finite or non-numeric value, a negative body gain) is a ``ValueError`` naming
        the file and what is wrong. ``tail``: the vehicle the gains are for; a file whose own
        ``tail`` key (written by :meth:`to_yaml`, e.g. by ``birotor tune-pd``) names the
        other vehicle is refused: gains tuned for one vehicle fly the other badly or not at
        all (no-tail gains leave the tail passive); so are non-zero tail gains for the
        vehicle without tail (it has no tail to move).

        A file may give some gains only, as a ROS parameter file overrides a node's
        defaults: the others come from ``base``, by default the shipped gains of the
        vehicle when it is known (``tail``, or the file's ``tail`` key), else Table 6.1's
        no-tail column (:class:`PDGains`' field defaults).
        """
        path = Path(path)
        data = _gains_mapping(path)
        file_tail = data.get("tail")
        if file_tail is not None and not isinstance(file_tail, bool):
            raise ValueError(f"{path}: tail must be true or false, got {file_tail!r}")
        if tail is not None and file_tail is not None and file_tail != tail:
            def which(t: bool) -> str:
                return "with" if t else "without"

            tune = "birotor tune-pd" + (" --tail" if tail else "")
            raise ValueError(f"{path}: gains for the vehicle {which(file_tail)} tail (tail: {str(file_tail).lower()}), "
                             f"but the vehicle flies {which(tail)} tail; use gains tuned for it "
                             f"(the shipped {default_gains_path(tail).name}, or {tune})")
        known = {f.name for f in fields(cls)}
        params = {k: v for k, v in data.items() if k in known}
        # Keys a ROS parameter file for the controller node may carry besides the gains.
        extra = set(data) - set(params) - {"use_sim_time", "controller", "tail", "provenance"}
        if extra:
            raise ValueError(f"{path}: unknown PD gain(s) {sorted(map(str, extra))}; known: {sorted(known)}")
        vehicle_tail = tail if tail is not None else file_tail
        if vehicle_tail is False:
            moved = [k for k in TAIL_GAINS if params.get(k, 0.0) != 0.0]
            if moved:
                raise ValueError(f"{path}: tail gain(s) {moved} set, but the vehicle flies without tail")
        if base is None:  # (the shipped file is read only for a file that lacks some gain)
            complete = {f.name for f in fields(cls)} <= set(params)
            base = cls.default(vehicle_tail) if vehicle_tail is not None and not complete else cls()
        try:
            return replace(base, **params)  # (replace validates, as construction does)
        except (TypeError, ValueError) as exc:
            raise ValueError(f"{path}: {exc}") from exc

    @classmethod
    def load(cls, path: str | Path | None, tail: bool) -> PDGains:
        """The gains of ``path`` for the vehicle (``tail``), or the shipped ones if ``path`` is None/empty."""
        return cls.from_yaml(path, tail=tail) if path else cls.default(tail)

    def to_yaml(self, path: str | Path, node_name: str = "pd_controller", provenance: str = "",
                tail: bool | None = None) -> None:
        """Write the gains in the ``ros__parameters`` layout; ``tail``: the vehicle they are for,
        written as the ``tail`` key (the controller node's parameter of that name)."""
        params: dict[str, Any] = {} if tail is None else {"tail": tail}
        body: dict[str, Any] = {"ros__parameters": {**params, **asdict(self)}}
        text = yaml.safe_dump({node_name: body}, sort_keys=False)
        header = "".join(f"# {line}\n" for line in provenance.splitlines())
        Path(path).write_text(header + text)

    def as_vector(self, tail: bool) -> np.ndarray:
        return np.array([getattr(self, n) for n in tunable_names(tail)])

    @classmethod
    def from_vector(cls, vector: np.ndarray, tail: bool, base: PDGains | None = None) -> PDGains:
        values = {n: float(v) for n, v in zip(tunable_names(tail), vector, strict=True)}
        return replace(base or cls(), **values)  # type: ignore[arg-type]  # float fields by name


def tunable_names(tail: bool) -> tuple[str, ...]:
    names = ("k_px", "k_dx", "k_py", "k_dy", "k_ptheta", "k_dtheta")
    return (*names, "k_ptheta_tail", "k_dtheta_tail", "k_pphi", "k_dphi") if tail else names


def default_gains_path(tail: bool) -> Path:
    return CONFIG_DIR / ("pd_gains_tail.yaml" if tail else "pd_gains_no_tail.yaml")


class PDController:
    """The cascaded PD of SPEC section 3 as a :class:`~controller_nodes.base.Controller`."""

    def __init__(self, vehicle: VehicleParams, gains: PDGains | None = None) -> None:
        self.vehicle = vehicle
        self.gains = gains if gains is not None else PDGains.default(vehicle.tail)

    def reset(self) -> None:
        """The PD is memoryless."""

    def outer_loop(self, error: np.ndarray | Sequence[float]) -> tuple[float, float]:
        """Total thrust f (3.17) and desired body angle theta_des (3.18/3.19, erratum) for ``error``."""
        k = self.gains
        v = self.vehicle
        px, py, theta, vx, vy = error[:5]
        fx_des = -(k.k_px * px + k.k_dx * vx)  # 3.15
        weight = v.total_mass * v.g
        fy_des = weight - (k.k_py * py + k.k_dy * vy)  # 3.16, total mass
        # 3.17; beyond ~84 deg the projection is meaningless: hold the divisor at 0.1.
        f = fy_des / max(math.cos(theta), 0.1)
        # Erratum 3.18: f_x = -f sin(theta) (3.6), so a force toward -x needs theta > 0. Under a downward
        # demand the angle is of a small upward one (module doc: it flipped between the limits).
        sign = 1.0 if k.printed_eq_3_18 else -1.0
        fy_angle = max(fy_des, FY_ANGLE_FLOOR * weight)
        theta_des = min(max(math.atan2(sign * fx_des, fy_angle), -k.theta_max), k.theta_max)  # 3.19
        return f, theta_des

    def compute(self, error: np.ndarray) -> np.ndarray:
        # On Python floats, one array at the end: the law is a few dozen flops, and numpy's
        # per-call overhead on 6-element arrays cost more than all of them (the graph's
        # controller node runs this once a step on the lockstep loop's critical path).
        e = error.tolist() if isinstance(error, np.ndarray) else [float(x) for x in error]
        k = self.gains
        v = self.vehicle
        e[2] = theta = wrapped_angle(e[2])
        omega = e[5]
        f, theta_des = self.outer_loop(e)
        tau = k.k_ptheta * (theta_des - theta) - k.k_dtheta * omega  # 3.20
        f_l, f_r = self.mix(f, tau)
        f_max = v.f_max
        # Actuator limits are known to the controller: saturate rather than ask the
        # simulator for the impossible (which it would clip and count).
        out = [min(max(f_l, 0.0), f_max), min(max(f_r, 0.0), f_max)]
        if v.tail:
            phi, phi_dot = wrapped_angle(e[6]), e[7]
            # 5.4: the joint torque reacts on the body with the opposite sign (4.15), so the
            # tail helps the body's attitude loop with -(PD on theta).
            tau_tail1 = -(k.k_ptheta_tail * (theta_des - theta) - k.k_dtheta_tail * omega)
            # 5.5: the tail's own PD, toward phi = -theta_des (hanging plumb at the desired tilt).
            tau_tail2 = k.k_pphi * (-theta_des - phi) - k.k_dphi * phi_dot
            t_max = v.tail_torque_max
            out.append(min(max(tau_tail1 + tau_tail2, -t_max), t_max))  # 5.6
        return np.array(out)

    def mix(self, f: float, tau: float) -> tuple[float, float]:
        """Mixer 3.14, ``[f_l, f_r] = f/2 -+ tau/(2d)``, with attitude priority at saturation.

        Clipping each rotor to [0, f_max] on its own (3.14 then clip) loses the torque
        exactly when it is needed most: high above the goal the outer loop asks for
        f <= 0, both rotors clip to 0 and the attitude is uncontrolled (from (3, 3) the
        vehicle flipped and left the box). So the torque is kept and the collective
        gives way: |tau| is limited to the f_max d one rotor can make, then f to
        [|tau|/d, 2 f_max - |tau|/d], the range in which both rotors stay within
        [0, f_max]. Inside that range this is 3.14 unchanged.
        """
        d = self.vehicle.half_span
        f_max = self.vehicle.f_max
        tau = min(max(tau, -f_max * d), f_max * d)
        margin = abs(tau) / d
        f = min(max(f, margin), 2.0 * f_max - margin)
        return f / 2 - tau / (2 * d), f / 2 + tau / (2 * d)

    def describe(self) -> dict[str, Any]:
        return {"type": "pd", "gains": asdict(self.gains)}
