"""What the recorder does with each message it receives, without ROS: the log time each gets, the
marks of sim time jumping back, the channels and the counts.

:class:`runlog.recorder_node.RecorderNode` subscribes to the run's topics (``raw=True``) and hands
every message's CDR bytes to one of :class:`RecordingCore`'s handlers; this class decides when it is
logged and writes it with :class:`runlog.writer.RunWriter`. The rules (log and publish time = sim
time, ns; the same as ``birotor rollout``'s files, :mod:`runlog.rollout`):

* ``/clock``, ``state``, ``odom``: their own stamp (the first field of the CDR bytes);
* ``/diagnostics``: its own stamp, unless that is more than ``JUMP_SLACK_NS`` behind the latest
  step: then the latest step's time (the mux stamps its reports with the newest answer's tag, 0
  while its sources send untagged answers, :mod:`controller_nodes.mux`; a restarted simulator's
  first report may come before its first state). The bytes, header stamp included, are kept as
  they came. A report never marks a jump of sim time: it is not the simulator's clock;
* ``rotor_thrust``: the step it carries in its layout label (the simulator tags it like a lockstep
  command, :func:`sim_node.ros_messages.rotor_thrust_msg`); an untagged one: the latest state or
  ``/clock`` time;
* ``cmd/thrust``: the stamp of the state it answers (its lockstep tag, :mod:`sim_node.node`; an
  untagged command: the latest state's stamp);
* ``cmd/tail_torque``: held in a FIFO until a thrust comes and logged with that thrust's time
  (:class:`sim_node.protocol.TailPairing`); never dated by the latest state.

A state byte-identical to the previous one is state 0 re-published while the simulator awaits its
answer (:mod:`sim_node.node`) and is not written again.

Sim time jumping back (the simulator restarted, or its ``reset`` service was called): a ``/clock``,
``state`` or ``odom`` stamped earlier than the previous one of the same topic (one writer each, in
order; each topic is compared with itself, since ``/clock`` may arrive a step behind the state)
closes the current chunk, so that the writer's chunk timing starts again from the new time, and
writes a metadata record ``time_jump`` (the n-th after the first: ``time_jump.<n>``) with
``from_ns``, ``to_ns``, ``jump`` (n) and ``message_index`` (messages written before it).

Channels: each is written with its topic's first message, with the QoS profiles ``offered`` gives
for it (the node asks the graph, as rosbag2 records them; none: the graph's writer profile);
:meth:`RecordingCore.finish` lists the topics that never had a message.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

from runlog.writer import GRAPH_WRITER_QOS, RunWriter
from sim_node import cdr
from sim_node.protocol import TailPairing, thrust_tag_raw

JUMP_SLACK_NS = 500_000_000  # a /diagnostics stamp this far behind the latest step is not its time
PROGRESS_EVERY = 10  # states written between two recorder/progress reports (the sim's RecorderPacer)


class RecordingCore:
    """The recorder's handlers. ``offered(topic)`` -> the QoS profiles (runlog.writer's format) its
    publishers offer, [] when unknown; ``warn(text)`` reports a jump of sim time."""

    def __init__(self, writer: RunWriter, offered: Callable[[str], list[Any]], warn: Callable[[str], None]) -> None:
        self.writer = writer
        self._offered = offered
        self._warn = warn
        self.last_state_ns = 0
        self.last_step_ns = 0  # the latest state or /clock stamp
        self.tails = TailPairing()
        self._last_state: bytes | None = None
        self.jumps = 0
        self._last_by_topic: dict[str, int] = {}
        self._tail_topic = ""
        self.counts: dict[str, int] = {}
        self._unregistered: dict[str, str] = {}  # topic -> type of a channel not written yet
        self.states = 0

    def add_topic(self, topic: str, type_name: str) -> None:
        """A topic to record; its channel is written with its first message (or by :meth:`finish`)."""
        self._unregistered[topic] = type_name
        self.counts[topic] = 0

    def _register(self, topic: str) -> None:
        type_name = self._unregistered.pop(topic)
        self.writer.add_channel(topic, type_name, self._offered(topic) or [GRAPH_WRITER_QOS])

    def _write(self, topic: str, data: bytes, t_ns: int) -> None:
        if topic in self._unregistered:
            self._register(topic)
        self.writer.write(topic, data, t_ns)
        self.counts[topic] += 1

    # --- handlers (raw CDR bytes) ---------------------------------------------------------
    def stamped(self, topic: str, data: bytes) -> None:
        """``odom``: its own stamp."""
        t = cdr.stamp_ns(data)
        self._watch_time(topic, t)
        self._write(topic, data, t)

    def diagnostics(self, topic: str, data: bytes) -> None:
        t = cdr.stamp_ns(data)
        self._write(topic, data, t if t >= self.last_step_ns - JUMP_SLACK_NS else self.last_step_ns)

    def clock(self, topic: str, data: bytes) -> None:
        t = cdr.stamp_ns(data)
        self._watch_time(topic, t)
        self.last_step_ns = t
        self._write(topic, data, t)

    def state(self, topic: str, data: bytes) -> bool:
        """Write a state; True when a ``recorder/progress`` report (of :attr:`last_state_ns`) is due."""
        if data == self._last_state:  # state 0 re-published while the sim awaits its answer
            return False
        self._last_state = bytes(data)
        t = cdr.stamp_ns(data)
        self._watch_time(topic, t)
        self.last_state_ns = self.last_step_ns = t
        self._write(topic, data, t)
        self.states += 1
        return self.states % PROGRESS_EVERY == 0

    def rotor_thrust(self, topic: str, data: bytes) -> None:
        # Tagged rotor thrust carries its step; an untagged one (another simulator) is dated
        # by the latest state or /clock.
        tag = thrust_tag_raw(data)
        self._write(topic, data, self.last_step_ns if tag is None else tag)

    def tail(self, topic: str, data: bytes) -> None:
        self._tail_topic = topic
        for payload, t in self.tails.on_tail(data, self.last_state_ns):
            self._write(topic, payload, t)

    def command(self, topic: str, data: bytes) -> None:
        tag = thrust_tag_raw(data)
        t = self.last_state_ns if tag is None else tag
        for payload, t_tail in self.tails.on_thrust(t):
            self._write(self._tail_topic, payload, t_tail)
        self._write(topic, data, t)

    def finish(self) -> None:
        """Before the writer closes: the torques whose thrust never came, the channels of silent topics."""
        for payload, t in self.tails.flush(self.last_state_ns):
            self._write(self._tail_topic, payload, t)
        for topic in list(self._unregistered):  # topics without a message: listed all the same
            self._register(topic)

    # --- sim time -------------------------------------------------------------------------
    def _watch_time(self, topic: str, t: int) -> None:
        """Mark a jump back of sim time: a stamp earlier than the previous one of the same topic."""
        last = self._last_by_topic.get(topic)
        if last is not None and t < last:
            self._time_jump(max(self.last_step_ns, last), t)
            for name in self._last_by_topic:  # a new epoch: the other topics' first stamps are no jump
                self._last_by_topic[name] = t
            self.last_state_ns = self.last_step_ns = t
        self._last_by_topic[topic] = t

    def _time_jump(self, from_ns: int, to_ns: int) -> None:
        """Close the chunk (the writer's chunk timing restarts) and mark the jump (module doc)."""
        self.jumps += 1
        self.writer.flush()
        name = "time_jump" if self.jumps == 1 else f"time_jump.{self.jumps}"
        self.writer.add_metadata_record(name, {
            "from_ns": str(from_ns), "to_ns": str(to_ns), "jump": str(self.jumps),
            "message_index": str(self.writer.messages_written)})
        self._warn(f"sim time jumped back from {from_ns / 1e9:.3f} s to {to_ns / 1e9:.3f} s "
                   f"(simulator restarted): marked in the run file as {name}")
