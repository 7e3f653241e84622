"""The graph's message protocol, without the physics (the mux, the controllers and the recorder
import it, and so does :mod:`sim_node.lockstep`): the lockstep tag an answer carries, the checks
of the parameters the sim, the controller and the mux share, and the recorder's pairing of tail
torques with their thrusts.

The tag: Float64MultiArray has no header, so a thrust command carries the stamp of the state it
answers in its layout: ``layout.dim[0]`` is the array's one dimension (size 2, stride 2) and its
``label`` reads ``answers_ns=<state header.stamp in ns>`` (:func:`tag_thrust`, :func:`thrust_tag`,
:func:`thrust_tag_raw` for the serialized message). What the simulator does with it:
:mod:`sim_node.lockstep`.
"""

from __future__ import annotations

import struct
from collections import deque
from typing import Any

# --- the lockstep tag -----------------------------------------------------------------------
ANSWER_KEY = "answers_ns="
_ANSWER_KEY_B = ANSWER_KEY.encode()
_U32 = {"<": struct.Struct("<I"), ">": struct.Struct(">I")}


def tag_thrust(msg: Any, stamp_ns: int) -> Any:
    """Mark a Float64MultiArray thrust command as the answer to the state stamped ``stamp_ns``."""
    from std_msgs.msg import MultiArrayDimension

    msg.layout.dim = [MultiArrayDimension(label=f"{ANSWER_KEY}{int(stamp_ns)}", size=2, stride=2)]
    return msg


def thrust_tag(msg: Any) -> int | None:
    """The state stamp (ns) a thrust command answers, or ``None`` for an untagged command."""
    dims = msg.layout.dim
    return tag_from_label(dims[0].label) if dims else None


def thrust_tag_raw(data: bytes) -> int | None:
    """:func:`thrust_tag` of a *serialized* Float64MultiArray (CDR: encapsulation, then
    ``layout.dim``'s count and its first ``label`` as length + characters + NUL)."""
    if len(data) < 12:
        return None
    u32 = _U32["<" if data[1] & 1 else ">"]
    (count,) = u32.unpack_from(data, 4)
    if count == 0:
        return None
    (length,) = u32.unpack_from(data, 8)
    label = data[12:12 + max(length - 1, 0)]
    if not label.startswith(_ANSWER_KEY_B):
        return None
    try:
        return int(label[len(_ANSWER_KEY_B):])
    except ValueError:
        return None


def tag_from_label(label: str | None) -> int | None:
    """The tag of a thrust's first dimension label (:func:`thrust_tag`), None if it carries none."""
    if label is None or not label.startswith(ANSWER_KEY):
        return None
    try:
        return int(label[len(ANSWER_KEY):])
    except ValueError:
        return None


def check_realtime_priority(priority: int) -> None:
    """``realtime_priority``, a parameter of the sim, the controller and the mux: 0 (normal
    scheduling) or a SCHED_FIFO priority 1..99 (birotor.ros_util.realtime_scheduling)."""
    if not 0 <= priority <= 99:
        raise ValueError(f"realtime_priority must be in 0..99, got {priority}")


def check_subscriber_count(count: int) -> None:
    """``wait_for_subscribers`` of the mux and of the controller: an integer >= 0 (readers each of
    their command outputs must have matched)."""
    if isinstance(count, bool) or not isinstance(count, int) or count < 0:
        raise ValueError(f"wait_for_subscribers must be an integer >= 0, got {count!r}")


def check_output_prefix(output: str) -> None:
    """``output`` of the mux and of the controller: a relative topic prefix (``cmd``), so that the vehicle's
    command topics follow the node's namespace (``-r __ns:=/other``). An empty one would give the absolute
    ``/thrust``, a trailing ``/`` an empty name token. (rclpy's own name rules: ``ros_util.check_topic``.)"""
    if not output or output.startswith("/") or output.endswith("/"):
        raise ValueError(f"output must be a relative topic prefix such as 'cmd', got {output!r}")


class TailPairing:
    """Which log time a held tail torque gets in a recorded run (:mod:`runlog.recorder_node`).

    The tail torque (std_msgs/Float64) has no room for a tag; a controller publishes it just
    before its tagged thrust (module doc). The two arrive on different topics, so a thrust can
    arrive after the *next* tail torque: ``tail_k, tail_k+1, thrust_k``. The torques therefore
    wait in a FIFO and each thrust releases the oldest one with the thrust's own time (its tag,
    or for an untagged thrust the time the caller gives it). A torque is never dated by the
    latest state (that is one step early when the thrust comes late). Torques whose thrust
    never comes are released by :meth:`flush` (at the end of the run) or, past ``limit``
    pending ones (a publisher of torques without thrusts), the oldest with the time given.

    :meth:`on_tail` and :meth:`on_thrust` return the ``(payload, log_time_ns)`` pairs to write.
    """

    def __init__(self, limit: int = 256) -> None:
        if limit < 1:
            raise ValueError(f"limit must be >= 1, got {limit}")
        self.limit = limit
        self.pending: deque[Any] = deque()

    def on_tail(self, data: Any, overflow_ns: int) -> list[tuple[Any, int]]:
        """Hold a tail torque; returns the oldest one (at ``overflow_ns``) if over the limit."""
        self.pending.append(data)
        if len(self.pending) > self.limit:
            return [(self.pending.popleft(), overflow_ns)]
        return []

    def on_thrust(self, t_ns: int) -> list[tuple[Any, int]]:
        """A thrust logged at ``t_ns``: the oldest held torque goes with it."""
        return [(self.pending.popleft(), t_ns)] if self.pending else []

    def flush(self, t_ns: int) -> list[tuple[Any, int]]:
        out = [(d, t_ns) for d in self.pending]
        self.pending.clear()
        return out
