"""The recorder node: the run's topics, as serialized messages, into a run file.

Subscribes (``raw=True``: the CDR bytes are written as they came, nothing is decoded but a
stamp) to ``/clock``, ``state``, ``rotor_thrust``, ``odom``, ``cmd/thrust``, ``cmd/tail_torque``
(tail) and ``/diagnostics``, and hands each message to :class:`runlog.recording.RecordingCore`
(rclpy-free), which dates it, marks sim time jumping back and writes it with
:class:`runlog.writer.RunWriter`: the same format as ``birotor rollout`` (log and publish time =
sim time, ns; the rules per topic, the ``time_jump`` marks and when channels are written are in
:mod:`runlog.recording`).

Memory stays flat: the writer closes a chunk every second of sim time, nothing else is kept.
A file left by a killed recorder (``RUN.mcap.part``) has no channel for a topic that was still
silent (channels are written with their first message), and neither has its recovered copy
(``birotor recover``).

Progress: every ``PROGRESS_EVERY`` states written (:mod:`runlog.recording`), the recorder publishes
the latest one's stamp on ``recorder/progress`` (rosgraph_msgs/Clock, not recorded). In lockstep
the simulator does not run more than ``recorder_max_lag`` of sim time ahead of it
(:class:`sim_node.lockstep.RecorderPacer`): on a loaded machine the loop waits for the recorder
instead of overflowing the DDS queues.

Sim time jumping back (the simulator restarted, or its ``reset`` service was called): the run goes
on in the same file, marked (``time_jump`` records, :mod:`runlog.recording`). One file per run of
the simulator would be the alternative; one file keeps ``birotor fly --out RUN.mcap`` the one file
it names, and a reader that wants the segments splits at the marks (states are written in arrival
order, ``log_time_order=False``).

Every parameter is checked before the file is created: a refused start (a bad value, a misspelled
parameter name) touches nothing.
SIGINT or SIGTERM: serve what is already queued (until the graph has been quiet for 0.5 s,
at most 2 s), then close the file properly. Parameters (:func:`config_from_parameters`):
``out`` (the run file, required; as ``ros2 bag record`` refuses an existing output, a file there
with anything in it is refused: ``birotor fly`` hands the recorder the empty ``RUN.mcap.part`` it
created for it, :func:`birotor.commands.fly.claim_recording`, the launch files a name that is
checked before any node starts; a name that does not exist is created exclusively),
``metadata_file`` (a JSON file holding the run description, :func:`runlog.metadata.run_metadata`)
or ``metadata_json`` (the same as a string), ``tail``,
``wait_for_publishers`` (subscribe ``state`` only once every other topic has a publisher, so
that the simulator, which waits for its state subscribers, starts when the recorder hears
the whole graph), ``nice`` (below).

Priority: the recorder is the one node off the loop's critical path (sim -> controller -> mux
-> sim), yet every step wakes it about twice as the sim's messages arrive, on a machine with
two cores and four busy processes. With ``nice`` > 0 it lowers its own scheduling priority
to that niceness, for every thread of the process, the DDS middleware's receive threads
included (Linux applies niceness per thread, :func:`lower_priority`). It then runs in the
loop's idle moments and lags a few steps instead of taking a core from the node the loop
waits for. ``birotor fly`` sets 10 in lockstep. Measured (30 s lockstep flights, 3 each,
interleaved, on the 2-core machine): nice 0 1,009-1,232 steps/s, 5 1,189-1,254, 10
1,291-1,404, 19 1,162-1,423; beside two busy loops at normal priority, one flight each:
nice 0 478, 5 739, 10 567, 19 126 steps/s (at 19 the recorder gets too little CPU and the
simulator waits for it). In lockstep nothing can be lost by the lag: the recorder's
subscriptions hold 2000 messages per topic (``RECORDING``), the simulator waits whenever the
recorder is more than ``recorder_max_lag`` behind (above), and at the end of the run until
it has caught up. In realtime it leaves the default, 0 (unchanged): there the loop has time
to spare, and a recorder behind any background load at normal priority would fall behind
wall-clock time with nothing to pace it.
"""

from __future__ import annotations

import json
import os
import sys
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from rclpy.node import Node
from std_msgs.msg import Float64MultiArray

from birotor.ros_util import (
    DEFAULT_NAMESPACE,
    DIAGNOSTICS_TOPIC,
    RECORDING,
    RELIABLE,
    LeanExecutor,
    SimClock,
    Stop,
    as_bool,
    as_int,
    as_str,
    check_parameters,
    node_main,
    param,
    process_threads,
)
from runlog.recording import RecordingCore
from runlog.writer import RunWriter, create_exclusive, existing_run, offered_qos
from sim_node import cdr
from sim_node import ros_messages as rm
from sim_node.params import VehicleParams

DIAGNOSTICS_TYPE = "diagnostic_msgs/msg/DiagnosticArray"
DEFAULT_NICE = 0  # the recorder's scheduling niceness: unchanged (module doc, "Priority")
DRAIN_QUIET_S = 0.5  # at SIGINT/SIGTERM: serve until nothing arrived for this long (at most 2 s)


@dataclass(frozen=True)
class RecorderConfig:
    out: Path
    metadata: dict[str, Any] = field(default_factory=dict)
    vehicle: VehicleParams = field(default_factory=VehicleParams.no_tail)
    wait_for_publishers: bool = True
    nice: int = DEFAULT_NICE

    def __post_init__(self) -> None:
        if not 0 <= self.nice <= 19:
            raise ValueError(f"parameter nice must be 0 (unchanged) to 19, got {self.nice}")
        if not str(self.out):
            raise ValueError("parameter out (the run file) is required")
        if self.out.is_dir():
            raise ValueError(f"out {self.out} is a directory")
        if not self.out.parent.is_dir():
            raise ValueError(f"out {self.out}: directory {self.out.parent} does not exist")
        if existing_run(self.out):
            raise ValueError(existing_out(self.out))


def existing_out(out: Path) -> str:
    return (f"out {out} exists ({out.stat().st_size} bytes): the recorder never replaces a file (as ros2 bag "
            "record refuses an existing output); remove it or choose another out")


def create_out(out: Path) -> bool:
    """Create ``out`` exclusively (False: it was there, empty: a file ``birotor fly`` created for
    the recorder, or not a regular file, e.g. /dev/null); one that has gained content since
    :class:`RecorderConfig` looked is refused all the same."""
    if create_exclusive(out):
        return True
    if existing_run(out):
        raise ValueError(existing_out(out))
    return False


def config_from_parameters(node: Node) -> RecorderConfig:
    """The one mapping of the recorder's ROS parameters onto :class:`RecorderConfig` (every
    parameter is declared before any is judged: :func:`birotor.ros_util.node_usage` lists them)."""
    out = param(node, "out", "", as_str,
                "the run file (MCAP, rosbag2-compatible); required; refused if it exists with content")
    meta_file = param(node, "metadata_file", "", as_str,
                      "JSON file of the run description (runlog.metadata.run_metadata)")
    meta_json = param(node, "metadata_json", "", as_str, "the run description as JSON text (instead of metadata_file)")
    tail = param(node, "tail", False, as_bool, "true: the vehicle with the tail (also records cmd/tail_torque)")
    wait_for_publishers = param(node, "wait_for_publishers", True, as_bool,
                                "wait for a publisher of every recorded topic before subscribing to the state")
    nice = param(node, "nice", DEFAULT_NICE, as_int,
                 "> 0: lower every thread of the recorder to this niceness (birotor fly: 10 in lockstep)")
    # Every parameter is declared: a misspelled one (output:=x for out) is named before what it leaves
    # missing, and before the file is created (a refused start must not touch out, module doc).
    check_parameters(node)
    if not out:  # (Path("") is ".": RecorderConfig could not tell it from the current directory)
        raise ValueError("parameter out (the run file) is required")
    if meta_file and meta_json:
        raise ValueError("give metadata_file or metadata_json, not both")
    metadata: dict[str, Any] = {}
    try:
        if meta_file:
            metadata = json.loads(Path(meta_file).read_text())
        elif meta_json:
            metadata = json.loads(meta_json)
    except OSError as exc:
        raise ValueError(f"metadata_file {meta_file}: {exc}") from exc
    except ValueError as exc:
        raise ValueError(f"run metadata is not valid JSON: {exc}") from exc
    if not isinstance(metadata, dict):
        raise ValueError("run metadata must be a JSON object")
    vehicle = VehicleParams.for_tail(tail)
    if isinstance(metadata.get("vehicle"), dict):
        vehicle = VehicleParams.from_dict(metadata["vehicle"])
        if vehicle.tail != tail:
            raise ValueError(f"parameter tail={tail} contradicts the run metadata's vehicle (tail={vehicle.tail})")
    return RecorderConfig(out=Path(out), metadata=metadata, vehicle=vehicle,
                          wait_for_publishers=wait_for_publishers, nice=nice)


def lower_priority(nice: int) -> int:
    """Raise the niceness of every thread of this process to at least ``nice``; returns how many
    threads were changed. (``os.nice`` and ``setpriority(PRIO_PROCESS, 0)`` change the calling
    thread only on Linux, and the DDS threads exist once the node does.)"""
    if nice <= 0:
        return 0
    changed = 0
    for tid in process_threads():
        try:
            if os.getpriority(os.PRIO_PROCESS, tid) < nice:
                os.setpriority(os.PRIO_PROCESS, tid, nice)
                changed += 1
        except OSError:  # a thread that has just ended
            pass
    return changed


class RecorderNode(Node):
    def __init__(self) -> None:
        super().__init__("recorder", namespace=DEFAULT_NAMESPACE)
        self.cfg = config_from_parameters(self)  # (every parameter judged there, a misspelled one too)
        lower_priority(self.cfg.nice)
        self.sim_clock = SimClock(self)  # use_sim_time: the clock follows the stamps recorded
        self.executor_ = LeanExecutor(self)
        self._types: dict[str, str] = {}  # topic -> message type, of every subscription
        v = self.cfg.vehicle
        C = RecordingCore
        self.other_subs = [
            self._subscribe(rm.CLOCK_TOPIC, rm.Clock, rm.CLOCK_TYPE, C.clock),
            self._subscribe("rotor_thrust", Float64MultiArray, rm.RELATIVE_TOPICS["rotor_thrust"], C.rotor_thrust),
            self._subscribe("odom", rm.Odometry, rm.RELATIVE_TOPICS["odom"], C.stamped),
            self._subscribe(DIAGNOSTICS_TOPIC, _diag_type(), DIAGNOSTICS_TYPE, C.diagnostics),
        ]
        if v.tail:
            self.other_subs.append(self._subscribe("cmd/tail_torque", rm.Float64, rm.RELATIVE_TOPICS["cmd/tail_torque"],
                                                   C.tail))
        self.other_subs.append(self._subscribe("cmd/thrust", Float64MultiArray, rm.RELATIVE_TOPICS["cmd/thrust"],
                                               C.command))
        self.state_sub: Any = None
        self.pub_progress = self.create_publisher(rm.Clock, "recorder/progress", RELIABLE)
        self.core = RecordingCore(self._open_writer(), self._offered, self.get_logger().warning)  # the file: last
        for topic, type_name in self._types.items():
            self.core.add_topic(topic, type_name)

    def _open_writer(self) -> RunWriter:
        """The run file, created exclusively (:func:`create_out`). A recording into RUN.mcap.part
        (``birotor fly`` renames it once complete) names RUN.mcap in its rosbag2 record: the name
        the finished file has."""
        out = Path(self.cfg.out)
        created = create_out(out)
        try:
            return RunWriter(out, self.cfg.metadata, file_name=out.name.removesuffix(".part") or None)
        except BaseException:
            if created:
                out.unlink(missing_ok=True)
            raise

    def _subscribe(self, name: str, msg_type: Any, type_name: str,
                   handler: Callable[[RecordingCore, str, bytes], Any]) -> Any:
        """A raw subscription whose messages go to ``handler(self.core, topic, data)`` (the core exists
        once ``__init__`` is done, before anything is served); its topic and type in ``_types``."""
        topic = ""

        def serve(data: Any) -> None:  # raw=True: the CDR bytes (rclpy's type says the message class)
            handler(self.core, topic, data)

        sub = self.create_subscription(msg_type, name, serve, RECORDING, raw=True)
        topic = sub.topic_name
        self._types[topic] = type_name
        return sub

    def _offered(self, topic: str) -> list[Any]:
        """The QoS its publishers offer (as rosbag2 records them; at the first message they are matched)."""
        try:
            return [offered_qos(info.qos_profile) for info in self.get_publishers_info_by_topic(topic)]
        except Exception:  # the context already shut down (close() after a signal): the file comes first
            return []

    def _on_state(self, topic: str, data: bytes) -> None:
        if self.core.state(topic, data):
            self.pub_progress.publish(cdr.clock(self.core.last_state_ns))

    # --- loop -----------------------------------------------------------------------------
    def run(self) -> int:
        spin = self.executor_.spin_once
        if self.cfg.wait_for_publishers:
            while not Stop.requested and not all(s.get_publisher_count() >= 1 for s in self.other_subs):
                spin(0.02)
        if not Stop.requested:
            self.state_sub = self._subscribe("state", rm.JointState, rm.RELATIVE_TOPICS["state"],
                                             lambda _core, topic, data: self._on_state(topic, data))
            self.core.add_topic(self.state_sub.topic_name, rm.RELATIVE_TOPICS["state"])
        while not Stop.requested:
            spin(0.1)
            self.sim_clock.set(self.core.last_step_ns)
        # Drain what is already on its way, then close the file. Quiet for DRAIN_QUIET_S: longer than
        # a repair takes (a sample lost to a full shared-memory port is resent after the writer's
        # next heartbeat, at most 100 ms, once its 50 ms NACK suppression is over:
        # birotor/config/fastdds_profile.xml).
        deadline = time.monotonic() + 2.0
        quiet_since = time.monotonic()
        while time.monotonic() < deadline and time.monotonic() - quiet_since < DRAIN_QUIET_S:
            if spin(0.05):
                quiet_since = time.monotonic()
        return 0

    def close(self) -> None:
        try:
            self.core.finish()
        finally:
            self.core.writer.close()  # whatever happened above, the file gets its summary
        summary = ", ".join(f"{t} {n}" for t, n in self.core.counts.items())
        print(f"recorder: wrote {self.cfg.out}: {summary}", file=sys.stderr, flush=True)


def _diag_type() -> Any:
    from diagnostic_msgs.msg import DiagnosticArray

    return DiagnosticArray


def main(args: list[str] | None = None) -> int:
    """Entry point of the recorder (``birotor node recorder``, ros_pkgs' executable)."""
    return node_main(RecorderNode, args, "recorder node")


if __name__ == "__main__":
    sys.exit(main())
