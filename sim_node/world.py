"""The pymunk world: one bi-rotor, with or without tail.

Model (SPEC section 1):

* the body is a rigid stick of mass M and inertia I = M (2d)^2 / 12; each rotor's
  thrust acts at its rotor point (+-d along the body) perpendicular to the body. The
  two rotor forces are applied as their resultant (f_l + f_r along the body normal,
  through the centre) plus the couple (f_r - f_l) d: for a rigid body this is the
  same wrench, and it costs one call into Chipmunk instead of two;
* the tail is a second body (mass m, inertia m (2d')^2 / 12 about its centre, which
  lies d' from the joint) on a ``PivotJoint`` at the body's centre; the joint torque
  tau_tail acts on the tail and its reaction -tau_tail on the body (4.15);
* gravity is the space's gravity; no damping, no collision shapes (nothing to hit).

Chipmunk integrates positions with the velocity at the start of a step and then
velocities with the forces (the explicit scheme of thesis 4.16/4.17); the joint is
solved at velocity level with position-error feedback. ``SimConfig.substeps`` splits
each control step into that many physics steps; the motor model (4.27) runs once per
control step and its thrust is held over the sub-steps. The world converges to the
analytic model (:mod:`sim_node.reference`) at order 1 in the sub-step; see
:class:`~sim_node.params.SimConfig` for the measured errors and the default.

``reset`` leaves no history behind (the joint's warm-start impulse included): a reset
world flies bit for bit like a fresh one.

Speed: the per-step bookkeeping (checks, clip, motor filter) is done on Python floats,
not 2-element numpy arrays, whose per-call overhead would be most of a step's cost.

Every command is checked before it reaches pymunk (pymunk propagates NaN silently):
a wrong shape or a non-finite value raises :class:`CommandError` and leaves the world
untouched; a finite value outside its range is clipped and counted.
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np
import pymunk

# Chipmunk's C functions through pymunk's cffi binding: the public wrappers cost
# about 1 us per attribute access, which at 10 sub-steps per control step would be
# most of the step's time. Only plain getters/setters and cpSpaceStep are used.
from pymunk._chipmunk_cffi import ffi as _ffi
from pymunk._chipmunk_cffi import lib as _cp

from sim_node.motor import MotorModel, check_speeds
from sim_node.params import SimConfig, VehicleParams


class CommandError(ValueError):
    """A command that cannot be applied (wrong shape or non-finite); nothing was stepped."""


def validate_command(command: object, vehicle: VehicleParams) -> np.ndarray:
    """Return the command as a float array, or raise :class:`CommandError` saying what is wrong."""
    try:
        cmd = np.asarray(command, dtype=float)
    except (TypeError, ValueError) as exc:
        raise CommandError(f"command is not numeric: {command!r}") from exc
    expected = vehicle.command_dim
    if cmd.shape != (expected,):
        layout = "[f_l, f_r, tau_tail]" if vehicle.tail else "[f_l, f_r]"
        raise CommandError(f"command must have shape ({expected},) = {layout}, got shape {cmd.shape}")
    # math.isfinite on a 2- or 3-element list is ~10x cheaper than np.all(np.isfinite(...)).
    if not all(map(math.isfinite, cmd.tolist())):
        raise CommandError(f"command has a non-finite value: {cmd.tolist()}")
    return cmd


def command_bounds(vehicle: VehicleParams) -> tuple[tuple[float, ...], tuple[float, ...]]:
    """Valid command range: ([0, 0 (, -tau_max)], [f_max, f_max (, tau_max)])."""
    if vehicle.tail:
        return (0.0, 0.0, -vehicle.tail_torque_max), (vehicle.f_max, vehicle.f_max, vehicle.tail_torque_max)
    return (0.0, 0.0), (vehicle.f_max, vehicle.f_max)


def clip_command(cmd: np.ndarray, vehicle: VehicleParams) -> tuple[np.ndarray, bool]:
    """Clip a finite command to [0, f_max] per rotor and [-tau_max, tau_max]; say whether it changed."""
    values = np.asarray(cmd, dtype=float).tolist()
    clipped = _clip(values, *command_bounds(vehicle))
    return np.array(clipped), clipped != values


def _clip(values: list[float], lo: tuple[float, ...], hi: tuple[float, ...]) -> list[float]:
    # Plain floats: np.clip costs ~9 us per call on three elements.
    return [min(max(v, a), b) for v, a, b in zip(values, lo, hi, strict=True)]


def check_state(vehicle: VehicleParams, state: Any) -> np.ndarray:
    """``state`` as the vehicle's state vector (SPEC order), or a ValueError saying what it must be."""
    try:
        x = np.asarray(state, dtype=float)
    except (TypeError, ValueError):
        x = np.zeros(0)
    if x.shape != (vehicle.state_dim,) or not np.all(np.isfinite(x)):
        raise ValueError(f"state must be {vehicle.state_dim} finite values {vehicle.state_names}, got {state!r}")
    return x


class World:
    """A pymunk space holding one vehicle; ``step`` advances one control step ``dt``."""

    def __init__(self, vehicle: VehicleParams, config: SimConfig | None = None) -> None:
        self.vehicle = vehicle
        self.config = config or SimConfig()
        self.motors = MotorModel(vehicle, self.config.dt)
        self.space = pymunk.Space()
        self.space.gravity = (0.0, -vehicle.g)
        self.space.iterations = self.config.iterations
        self.body = pymunk.Body(vehicle.body_mass, vehicle.body_inertia)
        self.space.add(self.body)
        self.tail_body: pymunk.Body | None = None
        if vehicle.tail:
            self.tail_body = pymunk.Body(vehicle.tail_mass, vehicle.tail_inertia)
            self.joint: pymunk.PivotJoint | None = self._new_joint()
            self.space.add(self.tail_body, self.joint)
        else:
            self.joint = None
        self._bind_raw()
        self._lo, self._hi = command_bounds(vehicle)
        self.time = 0.0
        self.steps = 0
        self.clipped_commands = 0
        self.last_command = np.zeros(vehicle.command_dim)
        self.last_forces = np.zeros(len(vehicle.coordinate_names))
        self.reset(np.zeros(vehicle.state_dim))

    # --- pickling (gymnasium's and SB3's copies of an env: deepcopy, SubprocVecEnv) --------------
    _RAW = ("_b", "_t", "_s", "_thrust_vec", "_centre")  # cffi pointers and structs: rebuilt, not pickled

    def __getstate__(self) -> dict[str, Any]:
        # pymunk pickles the space with its bodies and joint (one pickle keeps self.body and the space's
        # body the same object); the raw pointers into them are taken again in __setstate__. A copy goes on
        # exactly as the original without the tail; with it to ~1e-13 (pymunk does not pickle the joint's
        # warm-start impulse, which a reset clears), so a copy is no bit-for-bit twin of a tailed world.
        return {k: v for k, v in self.__dict__.items() if k not in self._RAW}

    def __setstate__(self, state: dict[str, Any]) -> None:
        self.__dict__.update(state)
        self._bind_raw()

    def _bind_raw(self) -> None:
        """The :data:`_RAW` attributes: chipmunk's pointers to the bodies and the space, for the step's
        direct calls, and reused cpVect structs (converting a Python tuple on every call costs twice the call)."""
        self._b = self.body._body
        self._t = self.tail_body._body if self.tail_body is not None else None
        self._s = self.space._space
        self._thrust_vec = _ffi.new("cpVect *")[0]
        self._centre = _ffi.new("cpVect *")[0]

    # --- state ------------------------------------------------------------------------
    def reset(self, state: np.ndarray | list[float], rotor_speeds: np.ndarray | None = None) -> np.ndarray:
        """Place the vehicle in ``state`` (SPEC order); rotors at ``rotor_speeds`` (default: hover)."""
        x = check_state(self.vehicle, state)
        if rotor_speeds is not None:
            check_speeds(rotor_speeds)  # before anything moves: a bad reset leaves the world as it was
        px, py, theta, vx, vy, omega = (float(v) for v in x[:6])
        self.body.position = (px, py)
        self.body.angle = theta
        self.body.velocity = (vx, vy)
        self.body.angular_velocity = omega
        if self.tail_body is not None:
            phi, phi_dot = float(x[6]), float(x[7])
            psi, psi_dot = theta + phi, omega + phi_dot
            dp = self.vehicle.tail_com
            self.tail_body.position = (px + dp * math.sin(psi), py - dp * math.cos(psi))  # 4.4/4.5
            self.tail_body.angle = psi
            self.tail_body.velocity = (vx + dp * psi_dot * math.cos(psi), vy + dp * psi_dot * math.sin(psi))  # 4.6/4.7
            self.tail_body.angular_velocity = psi_dot
            # Chipmunk warm-starts the joint with the impulse cached from the last step: a
            # fresh joint (same settings) makes a reset world bit-identical to a new one.
            old = self.joint
            assert old is not None
            self.joint = self._new_joint()
            self.joint.error_bias, self.joint.max_bias = old.error_bias, old.max_bias
            self.joint.max_force = old.max_force
            self.space.remove(old)
            self.space.add(self.joint)
        self.motors.reset(rotor_speeds)
        self.time = 0.0
        self.steps = 0
        self.last_command = np.zeros(self.vehicle.command_dim)
        self.last_forces = np.zeros(len(self.vehicle.coordinate_names))
        return self.state

    def _new_joint(self) -> pymunk.PivotJoint:
        # The joint sits at the body's centre and d' above the tail's centre in the
        # tail's frame: tail angle 0 = hanging straight down (4.4/4.5).
        assert self.tail_body is not None
        return pymunk.PivotJoint(self.body, self.tail_body, (0.0, 0.0), (0.0, self.vehicle.tail_com))

    @property
    def state(self) -> np.ndarray:
        b = self._b
        p = _cp.cpBodyGetPosition(b)
        v = _cp.cpBodyGetVelocity(b)
        theta = _cp.cpBodyGetAngle(b)
        omega = _cp.cpBodyGetAngularVelocity(b)
        if self._t is None:
            return np.array([p.x, p.y, theta, v.x, v.y, omega])
        t = self._t
        return np.array(
            [
                p.x,
                p.y,
                theta,
                v.x,
                v.y,
                omega,
                _cp.cpBodyGetAngle(t) - theta,
                _cp.cpBodyGetAngularVelocity(t) - omega,
            ]
        )

    @property
    def rotor_thrust(self) -> np.ndarray:
        """Actual rotor thrusts [f_l, f_r] after the motor lag, N."""
        return self.motors.thrust

    # --- stepping ---------------------------------------------------------------------
    def step(self, command: np.ndarray | list[float]) -> np.ndarray:
        """Apply ``command`` ([f_l, f_r] N, plus tau_tail N m with tail) for one control step.

        Returns the new state. Raises :class:`CommandError` (world untouched) for a
        wrong-shaped or non-finite command; clips and counts an out-of-range one.
        """
        values = validate_command(command, self.vehicle).tolist()
        clipped = _clip(values, self._lo, self._hi)
        if clipped != values:
            self.clipped_commands += 1
        self.last_command = np.array(clipped)
        f_l, f_r = self.motors.step_pair(clipped[0], clipped[1])
        total = f_l + f_r
        couple = (f_r - f_l) * self.vehicle.half_span  # 3.7
        theta0 = _cp.cpBodyGetAngle(self._b)
        if self._t is not None:
            tau_tail = clipped[2]
            self.last_forces = np.array([-total * math.sin(theta0), total * math.cos(theta0), couple, tau_tail])  # 4.12
        else:
            tau_tail = 0.0
            self.last_forces = np.array([-total * math.sin(theta0), total * math.cos(theta0), couple])  # 4.12

        b, t, s = self._b, self._t, self._s
        h = self.config.physics_dt
        local_thrust, centre = self._thrust_vec, self._centre
        local_thrust.y = total  # along the body's normal, in the body frame
        body_torque = couple - tau_tail  # the joint torque's reaction on the body (4.15)
        for _ in range(self.config.substeps):
            # Chipmunk clears forces after every step: apply them for each sub-step,
            # rotated by the body's current angle (thrust stays perpendicular to the body).
            _cp.cpBodyApplyForceAtLocalPoint(b, local_thrust, centre)
            _cp.cpBodySetTorque(b, body_torque)
            if t is not None:
                _cp.cpBodySetTorque(t, tau_tail)
            _cp.cpSpaceStep(s, h)
        self.time = (self.steps + 1) * self.config.dt
        self.steps += 1
        return self.state
