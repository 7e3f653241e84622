"""The controller node's per-state work, without rclpy: a serialized state in, the serialized
command that answers it out (tail torque first, then the tagged thrust; the lockstep protocol
of :mod:`sim_node.lockstep`).

Serialized in and out (:mod:`sim_node.cdr`): decoding a JointState into a Python message and
building two command messages costs more than the PD law itself.
"""

from __future__ import annotations

import math
from types import SimpleNamespace

import numpy as np

from controller_nodes.base import Controller, error_state
from sim_node import cdr
from sim_node import ros_messages as rm
from sim_node.params import VehicleParams
from sim_node.protocol import ANSWER_KEY

# wall s after which a re-published state 0 is answered again (Answerer.repeat). An answer written
# before the writer has matched a reader is lost (discovery completes on each side at its own
# moment): on a loaded host the one answer to state 0 could miss the mux, or the mux's forward the
# sim, and the sim then waited START_WAIT_S (10 s) and flew its first steps with the motors cut.
# Far above the first answer's usual round trip (~1-10 ms), so a retry is a duplicate only when
# that answer was delayed this long and not lost.
START_RETRY_S = 1.0


def _stamped_zero(data: bytes) -> bool:
    """A serialized state's header stamp is 0 (False for one too short to hold a stamp)."""
    try:
        return cdr.stamp_ns(data) == 0
    except ValueError:
        return False


class BadState(ValueError):
    """A state message the controller cannot use (its stamp, when known, in ``t_ns``)."""

    def __init__(self, text: str, t_ns: int | None) -> None:
        super().__init__(text)
        self.t_ns = t_ns


class UnusableCommand(BadState):
    """The controller's output is not ``command_dim`` finite numbers."""


class Answerer:
    """``answer(serialized JointState) -> (t_ns, tail torque bytes or None, thrust bytes)``.

    A state stamped 0 starts a run: the controller is ``reset()`` first. A state that lacks a
    coordinate or holds a non-finite value raises :class:`BadState`; so does a controller
    output that is not ``command_dim`` finite numbers (nothing is sent then).
    """

    def __init__(self, vehicle: VehicleParams, controller: Controller, goal: tuple[float, float]) -> None:
        self.vehicle = vehicle
        self.controller = controller
        self.goal = goal
        self._names = list(vehicle.coordinate_names)
        self._n = len(self._names)
        self._dim = vehicle.command_dim
        self._last: bytes | None = None
        self._last_at = 0.0  # when _last was answered (the caller's clock, s)
        self._decoder = cdr.JointStateDecoder()  # the sim's fixed layout, read without a full parse

    def repeat(self, data: bytes, now: float | None = None) -> bool:
        """True if ``data`` is the very state message answered last (the sim re-publishes an
        unanswered state 0 at start-up, :mod:`sim_node.node`): it is answered once only, except
        that state 0 still re-published :data:`START_RETRY_S` or more after its answer (``now``,
        monotonic s; None: never) is answered again: that answer has not reached the sim. The
        mux forwards such a retry (:class:`controller_nodes.mux_core.MuxCore`)."""
        if data == self._last:
            if now is None or now - self._last_at < START_RETRY_S or not _stamped_zero(data):
                return True
        self._last = bytes(data)
        self._last_at = now if now is not None else 0.0
        return False

    def state(self, data: bytes) -> tuple[int, np.ndarray]:
        """The stamp (ns) and the SPEC state vector of a serialized JointState."""
        t, x = self._values(data)
        return t, np.array(x)

    def _values(self, data: bytes) -> tuple[int, list[float]]:
        """The stamp (ns) and the SPEC state as a list: the hot path builds no array until the
        controller's input (one message a step on the lockstep loop's critical path)."""
        try:
            t, names, position, velocity = self._decoder.decode(data)
        except ValueError as exc:
            raise BadState(str(exc), None) from exc
        if names == self._names and len(position) == self._n and len(velocity) == self._n:
            if self.vehicle.tail:  # SPEC order [p_x, p_y, theta, v_x, v_y, omega, phi, phi_dot]
                x = [*position[:3], *velocity[:3], position[3], velocity[3]]
            else:
                x = [*position, *velocity]
            if not math.isfinite(sum(x)):
                raise BadState(f"JointState has a non-finite value: {x}", t)
            return t, x
        # anything else (other order, extra joints, a missing one): the general parser and its messages
        try:
            return t, rm.state_from_msg(self.vehicle, SimpleNamespace(name=names, position=position,
                                                                      velocity=velocity)).tolist()
        except ValueError as exc:
            raise BadState(str(exc), t) from exc

    def answer(self, data: bytes) -> tuple[int, bytes | None, bytes]:
        t, x = self._values(data)
        if t == 0:
            self.controller.reset()
        cmd = np.asarray(self.controller.compute(error_state(np.array(x), self.goal)), dtype=float)
        c = cmd.tolist()
        if cmd.shape != (self._dim,) or not all(map(math.isfinite, c)):
            raise UnusableCommand(f"controller gave an unusable command {c}: not sent", t)
        tail = cdr.float64(c[2]) if self.vehicle.tail else None
        return t, tail, cdr.float64_array2(c[0], c[1], t, ANSWER_KEY)
