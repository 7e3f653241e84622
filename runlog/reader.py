"""Read a run file back into numpy arrays, with no ROS installation (``mcap`` + ``mcap_ros2``).

:func:`read_run` reads the file front to back with mcap's non-seeking record reader, so an
intact file and a truncated one (a recorder killed mid-run: no summary, no footer, maybe half
a chunk at the end) go through the same code: every record before the damage is used, the
damage ends the read, and the :class:`Run` says ``partial=True`` with a message. Other
defects (a missing topic, a missing ``birotor_run`` record, messages that do not decode or
fail validation) are listed in ``Run.problems`` and evaluation goes on with what there is.

A file that is not MCAP at all raises ``ValueError``; a missing file raises ``OSError``.

Conventions (see :mod:`runlog.rollout`): the state's time is its ``header.stamp``; every
other series uses the message's log time (sim time). A command logged at ``t`` acts on the
simulator step that ends at the first state time after ``t``.
"""

from __future__ import annotations

from collections.abc import Callable, Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import IO, Any

import numpy as np
from mcap.records import Channel, Chunk, Footer, Header, McapRecord, Message, Metadata, Schema
from mcap.stream_reader import StreamReader, breakup_chunk
from mcap.writer import MCAP0_MAGIC
from mcap_ros2.decoder import DecoderFactory

from runlog.metadata import vehicle_from_metadata
from runlog.writer import ROSBAG2_RECORD, RUN_RECORD, decode_metadata
from sim_node import ros_messages as rm
from sim_node.params import VehicleParams

NS_PER_S = 1_000_000_000


@dataclass
class Series:
    """One topic's samples: integer sim-time nanoseconds and the decoded values (row per sample)."""

    t_ns: np.ndarray
    values: np.ndarray

    @property
    def t(self) -> np.ndarray:
        """Times in seconds."""
        return self.t_ns / NS_PER_S

    def __len__(self) -> int:
        return len(self.t_ns)

    @classmethod
    def empty(cls, width: int | None) -> Series:
        shape = (0,) if width is None else (0, width)
        return cls(np.zeros(0, dtype=np.int64), np.zeros(shape))


@dataclass
class Run:
    """A run file's content. ``state.values`` rows are SPEC state vectors (vehicle.state_names)."""

    path: Path
    profile: str = ""
    library: str = ""
    metadata: dict[str, Any] = field(default_factory=dict)
    rosbag2: dict[str, Any] | None = None
    other_metadata: dict[str, dict[str, str]] = field(default_factory=dict)
    channels: dict[str, str] = field(default_factory=dict)  # topic -> type
    message_counts: dict[str, int] = field(default_factory=dict)
    vehicle: VehicleParams | None = None
    state: Series = field(default_factory=lambda: Series.empty(6))
    effort: Series = field(default_factory=lambda: Series.empty(3))
    rotor_thrust: Series = field(default_factory=lambda: Series.empty(2))
    cmd_thrust: Series = field(default_factory=lambda: Series.empty(2))
    cmd_tail: Series = field(default_factory=lambda: Series.empty(None))
    clock: Series = field(default_factory=lambda: Series.empty(None))
    odom_count: int = 0
    messages_read: int = 0
    problems: list[str] = field(default_factory=list)
    partial: bool = False

    # --- conveniences -----------------------------------------------------------------
    @property
    def times(self) -> np.ndarray:
        """State times, s."""
        return self.state.t

    @property
    def state_names(self) -> tuple[str, ...]:
        return self.vehicle.state_names if self.vehicle is not None else ()

    @property
    def position(self) -> np.ndarray:
        """q = [p_x, p_y, theta(, phi)] per state sample."""
        idx = [0, 1, 2, 6] if self.vehicle is not None and self.vehicle.tail else [0, 1, 2]
        return self.state.values[:, idx]

    @property
    def velocity(self) -> np.ndarray:
        """q_dot = [v_x, v_y, omega(, phi_dot)] per state sample."""
        idx = [3, 4, 5, 7] if self.vehicle is not None and self.vehicle.tail else [3, 4, 5]
        return self.state.values[:, idx]

    @property
    def goal(self) -> tuple[float, float]:
        g = self.metadata.get("goal")
        if isinstance(g, list) and len(g) == 2:
            return float(g[0]), float(g[1])
        return (0.0, 0.0)

    @property
    def controller(self) -> str:
        c = self.metadata.get("controller")
        if isinstance(c, dict) and "type" in c:
            return str(c["type"])
        return "unknown"


# --- record scanning ------------------------------------------------------------------------
class _StrictStream:
    """A read-only stream whose short reads raise: a truncated record is damage, not data."""

    def __init__(self, raw: IO[bytes]) -> None:
        self._raw = raw
        self.position = 0

    def read(self, n: int = -1) -> bytes:
        data = self._raw.read(n)
        if n is not None and n >= 0 and len(data) != n:
            raise EOFError(f"file ends inside a record (wanted {n} bytes at offset {self.position}, got {len(data)})")
        self.position += len(data)
        return data


class RecordScanner:
    """Iterates over the intact records of an MCAP file, chunks opened, stopping at damage.

    After iteration: ``complete`` (footer reached), ``damage`` (a message if not),
    ``damage_offset`` (bytes of the file that were usable), ``chunks`` (intact chunks read).
    """

    def __init__(self, path: str | Path) -> None:
        self.path = Path(path)
        self.complete = False
        self.damage: str | None = None
        self.damage_offset = 0
        self.chunks = 0
        self.size = self.path.stat().st_size
        with open(self.path, "rb") as f:
            magic = f.read(len(MCAP0_MAGIC))
        if magic != MCAP0_MAGIC:
            raise ValueError(f"{self.path}: not an MCAP file (it does not start with the MCAP magic bytes)")

    def __iter__(self) -> Iterator[McapRecord]:
        with open(self.path, "rb", buffering=1 << 16) as raw:
            stream = _StrictStream(raw)
            reader = StreamReader(stream, emit_chunks=True, validate_crcs=True)  # type: ignore[arg-type]
            records = reader.records
            while True:
                start = stream.position
                try:
                    record = next(records)
                    inner = _open_chunk(record) if isinstance(record, Chunk) else [record]
                except StopIteration:
                    self.complete = True
                    self.damage_offset = stream.position
                    return
                except Exception as exc:  # any defect of a damaged file ends the read here
                    self.damage_offset = start
                    if isinstance(exc, EOFError):
                        self.damage = f"the file ends inside a record at byte {start} of {self.size}"
                    else:
                        self.damage = f"damaged record at byte {start}: {type(exc).__name__}: {exc}"
                    return
                if isinstance(record, Chunk):
                    self.chunks += 1
                yield from inner
                if isinstance(record, Footer):
                    self.complete = True
                    self.damage_offset = stream.position
                    return


def _open_chunk(chunk: Chunk) -> list[McapRecord]:
    # Decompress and CRC-check the whole chunk before yielding any of it: a damaged chunk
    # contributes nothing rather than garbage.
    return breakup_chunk(chunk, validate_crc=True)


# --- decoding -------------------------------------------------------------------------------
class _Collector:
    """Per-topic decoding into lists; failures are counted with the first error kept."""

    def __init__(self) -> None:
        self.t: list[int] = []
        self.rows: list[Any] = []
        self.failures = 0
        self.first_error = ""

    def series(self, width: int | None) -> Series:
        if not self.t:
            return Series.empty(width)
        t = np.asarray(self.t, dtype=np.int64)
        values = np.asarray(self.rows, dtype=float)
        order = np.argsort(t, kind="stable")  # a recorder may log slightly out of order
        return Series(t[order], values[order])


def read_run(path: str | Path) -> Run:
    """Read a run file (see the module docstring)."""
    scanner = RecordScanner(path)
    run = Run(path=Path(path))
    schemas: dict[int, Schema] = {}
    channels: dict[int, Channel] = {}
    factory = DecoderFactory()
    decoders: dict[int, Callable[[bytes], Any] | None] = {}
    roles: dict[int, str] = {}
    collectors = {k: _Collector() for k in ("state", "rotor_thrust", "cmd/thrust", "cmd/tail_torque", "clock")}
    efforts: list[np.ndarray] = []
    counts: dict[int, int] = {}
    inferred_vehicle = False

    for record in scanner:
        if isinstance(record, Header):
            run.profile, run.library = record.profile, record.library
        elif isinstance(record, Metadata):
            if record.name == RUN_RECORD:
                run.metadata = decode_metadata(record.metadata)
                try:
                    run.vehicle = vehicle_from_metadata(run.metadata)
                except ValueError as exc:
                    run.problems.append(f"run metadata: {exc}")
            elif record.name == ROSBAG2_RECORD:
                run.rosbag2 = _parse_rosbag2(record.metadata, run.problems)
            else:
                run.other_metadata[record.name] = dict(record.metadata)
        elif isinstance(record, Schema):
            schemas[record.id] = record
        elif isinstance(record, Channel):
            channels[record.id] = record
            run.channels[record.topic] = schemas[record.schema_id].name if record.schema_id in schemas else "?"
        elif isinstance(record, Message):
            run.messages_read += 1
            cid = record.channel_id
            counts[cid] = counts.get(cid, 0) + 1
            if cid not in roles:
                roles[cid] = _role(channels.get(cid), schemas, run.metadata)
            role = roles[cid]
            if role in ("", "odom"):
                continue
            if cid not in decoders:
                decoders[cid] = _decoder(factory, channels[cid], schemas)
            decoder = decoders[cid]
            coll = collectors[role]
            if decoder is None:
                coll.failures += 1
                coll.first_error = coll.first_error or "no usable ros2msg schema for the channel"
                continue
            try:
                msg = decoder(record.data)
                if role == "state":
                    if run.vehicle is None:
                        run.vehicle = VehicleParams.for_tail("phi" in list(msg.name))
                        inferred_vehicle = True
                    state = rm.state_from_msg(run.vehicle, msg)
                    effort = rm.effort_from_msg(run.vehicle, msg)
                    coll.t.append(rm.time_to_ns(msg.header.stamp))
                    coll.rows.append(state)
                    efforts.append(effort)
                elif role == "clock":
                    coll.t.append(record.log_time)
                    coll.rows.append(rm.time_to_ns(msg.clock))
                elif role == "cmd/tail_torque":
                    coll.t.append(record.log_time)
                    coll.rows.append(rm.tail_from_msg(msg))
                else:
                    coll.t.append(record.log_time)
                    coll.rows.append(rm.thrust_from_msg(msg))
            except Exception as exc:  # a message that does not decode or validate is skipped and counted
                coll.failures += 1
                coll.first_error = coll.first_error or f"{type(exc).__name__}: {exc}"

    # --- assemble ---------------------------------------------------------------------------
    run.message_counts = {channels[c].topic: n for c, n in counts.items() if c in channels}
    for topic in run.channels:
        run.message_counts.setdefault(topic, 0)
    vehicle = run.vehicle
    state_coll = collectors["state"]
    if vehicle is not None:
        run.state = state_coll.series(vehicle.state_dim)
        n_q = len(vehicle.coordinate_names)
        if efforts:
            t = np.asarray(state_coll.t, dtype=np.int64)
            order = np.argsort(t, kind="stable")
            run.effort = Series(t[order], np.asarray(efforts, dtype=float)[order])
        else:
            run.effort = Series.empty(n_q)
    run.rotor_thrust = collectors["rotor_thrust"].series(2)
    run.cmd_thrust = collectors["cmd/thrust"].series(2)
    run.cmd_tail = collectors["cmd/tail_torque"].series(None)
    clock = collectors["clock"]
    run.clock = Series(np.asarray(clock.t, dtype=np.int64), np.asarray(clock.rows, dtype=np.int64))
    run.odom_count = sum(n for c, n in counts.items() if roles.get(c) == "odom")

    # --- problems ---------------------------------------------------------------------------
    if not scanner.complete:
        run.partial = True
        last = f"{run.state.t[-1]:.2f} s" if len(run.state) else "no state"
        run.problems.insert(
            0,
            f"partial file: {scanner.damage}; read {run.messages_read} messages in {scanner.chunks} intact "
            f"chunk(s), states up to {last}. `birotor recover` writes a complete copy.",
        )
    if run.profile != "ros2":
        run.problems.append(f"header profile is {run.profile!r}, expected 'ros2'")
    if not run.metadata:
        run.problems.append(
            f"no '{RUN_RECORD}' metadata record: controller unknown, goal assumed (0, 0)"
            + (", vehicle inferred from the joint names with default parameters" if inferred_vehicle else "")
        )
    if run.rosbag2 is None and not run.partial:
        run.problems.append(f"no '{ROSBAG2_RECORD}' metadata record")
    expected = ["state", "rotor_thrust", "odom", "cmd/thrust", "clock"]
    if vehicle is not None and vehicle.tail:
        expected.append("cmd/tail_torque")
    present = set(roles.values()) | {_role(ch, schemas, run.metadata) for ch in channels.values()}
    for rel in expected:
        if rel not in present:
            name = rm.CLOCK_TOPIC if rel == "clock" else f"{_namespace(run.metadata)}/{rel}"
            run.problems.append(f"missing topic {name}")
    for role, coll in collectors.items():
        if coll.failures:
            run.problems.append(f"{coll.failures} message(s) of '{role}' skipped: {coll.first_error}")
    if vehicle is None and state_coll.t == [] and "state" in present:
        run.problems.append("no decodable state message")
    return run


def _namespace(metadata: dict[str, Any]) -> str:
    ns = metadata.get("namespace", "/birotor")
    ns = str(ns) if isinstance(ns, str) else "/birotor"
    return "/" + ns.strip("/") if ns.strip("/") else ""


def _role(channel: Channel | None, schemas: dict[int, Schema], metadata: dict[str, Any]) -> str:
    """Which table entry a channel is: by its full name in the run's namespace, else by suffix + type."""
    if channel is None:
        return ""
    schema = schemas.get(channel.schema_id)
    msgtype = schema.name if schema is not None else ""
    if channel.topic == rm.CLOCK_TOPIC:
        return "clock" if msgtype == rm.CLOCK_TYPE else ""
    ns = _namespace(metadata)
    for rel, typ in rm.RELATIVE_TOPICS.items():
        if channel.topic == f"{ns}/{rel}" and msgtype == typ:
            return rel
    for rel, typ in rm.RELATIVE_TOPICS.items():
        if channel.topic.endswith("/" + rel) and msgtype == typ:
            return rel
    return ""


def _decoder(factory: DecoderFactory, channel: Channel, schemas: dict[int, Schema]) -> Callable[[bytes], Any] | None:
    schema = schemas.get(channel.schema_id)
    try:
        return factory.decoder_for(channel.message_encoding, schema)
    except Exception:  # a schema text mcap_ros2 cannot parse: the channel's messages are skipped
        return None


def _parse_rosbag2(record: dict[str, str], problems: list[str]) -> dict[str, Any] | None:
    import yaml

    text = record.get("serialized_metadata")
    if text is None:
        problems.append("'rosbag2' metadata record has no 'serialized_metadata'")
        return {}
    try:
        data = yaml.safe_load(text)
    except yaml.YAMLError as exc:
        problems.append(f"'rosbag2' metadata is not YAML: {exc}")
        return {}
    return data if isinstance(data, dict) else {}


__all__ = ["RecordScanner", "Run", "Series", "read_run"]
