"""Read a run file back into numpy arrays, with no ROS installation (``mcap`` + ``mcap_ros2``).

:func:`read_run` reads the file front to back with :class:`RecordScanner` (no index: a killed
recorder leaves none), so an intact file and a truncated one (no summary, no footer, maybe half
a chunk at the end) go through the same code: every record before the damage is used, the
first damage ends the read (``birotor recover`` is the tool that reads past it), and the
:class:`Run` says ``partial=True`` with a message. Other defects (a missing topic, a missing
``birotor_run`` record, messages that do not decode or fail validation) are listed in
``Run.problems`` and evaluation goes on with what there is. Metadata records of other names
are kept in ``Run.other_metadata`` and otherwise ignored.

Complete (:attr:`RecordScanner.complete`) means what an MCAP reader needs, which reads a file
from its end: the footer, right before the closing magic, pointing at a summary that parses
and whose CRC matches (when one is written). A file damaged only there (cut inside its closing
magic, a damaged footer or summary: :attr:`RecordScanner.data_intact`) had every message read:
it is not partial, and the first problem says ``damaged file end: ...`` and points to
``birotor recover``.

``partial`` means: data of the run is known to be missing from what was read, so figures such
as a settling time of ``None`` ("never settled") or the total reward may be artefacts of the
loss. It is set when

* the file is damaged (the read stopped before the end of its data section);
* the file is a ``birotor recover`` copy (``birotor_recovery`` record) from which messages in
  the middle were cut out: the states have a hole. That is decided per skipped span, from what
  it lost (:attr:`SkippedSpan.lost`, the ``lost`` key of its entry): a damaged chunk loses its
  messages, a damaged message index or metadata record between chunks loses none (a copy
  recovered before spans had a ``lost`` key: any skipped span);
* a recovered copy of a damaged source holds no state at all (what ``birotor recover`` wrote,
  before it refused such a source, for a file cut inside its first chunk): whatever the run was
  meant to last, it was lost;
* a recovered copy's states span less than the run was meant to last (``duration`` of the run
  record, known and finite) by more than 1.5 control steps (``sim_config.dt``), unless the run
  ended by leaving the 10 m box (:func:`sim_node.task.out_of_box`): then its last state, and
  only its last, is outside the box, which is how the simulator ends such a run early. An
  intact file that falls short the same way is a run that was stopped (Ctrl-C on ``birotor
  fly``, whose recorder then closes the file cleanly): not partial, but ``problems`` says
  ``recorded X s of the Y s the run was meant to last (stopped early; the file is complete)``;
  the same with state messages skipped (they may be the missing end) is partial;
* the state stamps have a hole: neighbours more than 1.5 control steps apart (``sim_config.dt``,
  else the median step of the stamps), within one run of the simulator, that no recovery's
  skipped span accounts for (``states missing: ...``, with counts and times).

The state series is also checked for stamps recorded twice and for stamps earlier than the one
before them in the file; both are reported (not partial). A stamp going back is a restarted
simulator when the recorder marked it (``time_jump``, ``time_jump.<n>`` records with
``from_ns`` and ``to_ns``, :mod:`runlog.recorder_node`): the states then split into one segment
per run of the simulator, checked each on its own, and nothing is reported of them; the
:class:`Run` then holds the last run only (every series from its last marked jump back on),
and a problem line says how many runs the file held. The series are sorted by stamp.

A recovered copy always says so in ``problems`` (``recovered from a damaged file (...)``). One
whose source was only cut at its end is partial through the duration check when the intended
duration is known; a run of open duration or without a run record has no end it could fall
short of, so losing its last second leaves it a complete, shorter run, and only the problem
line tells.

The run record's fields are checked where they are read (``Run.goal``, ``Run.controller``, the
vehicle, ``duration``, ``sim_config.dt``, ``start``, ``swap``, ``namespace``): a value that is not
one gives a problem line naming the field and the value and what is used instead (the goal
(0, 0), controller ``unknown``, the vehicle inferred from the state's joint names with default
parameters, or a missing vehicle parameter's default, an unknown duration, the median state
step). An open duration (flown until stopped) is ``null`` (what ``birotor fly`` and the launch
graph write), ``"forever"``, ``Infinity`` or more than a run's sim time can count
(:data:`MAX_DURATION_S`): no problem, and no duration is printed for it.

A file that is not MCAP at all, a directory, or no regular file (a pipe: the file is mapped and
read by seeking) raises ``ValueError``; a missing file raises ``OSError``.

Conventions (see :mod:`runlog.rollout`): the state's time is its ``header.stamp``; every
other series uses the message's log time (sim time). A command logged at ``t`` acts on the
simulator step that ends at the first state time after ``t``.
"""

from __future__ import annotations

import json
import mmap
import stat
import struct
import zlib
from collections.abc import Callable, Iterator
from dataclasses import dataclass, field
from itertools import pairwise
from pathlib import Path
from typing import Any, Literal

import numpy as np
from mcap.data_stream import ReadDataStream
from mcap.opcode import Opcode
from mcap.records import (
    Attachment,
    AttachmentIndex,
    Channel,
    Chunk,
    ChunkIndex,
    DataEnd,
    Footer,
    Header,
    McapRecord,
    Message,
    MessageIndex,
    Metadata,
    MetadataIndex,
    Schema,
    Statistics,
    SummaryOffset,
)
from mcap.stream_reader import CRCValidationError, breakup_chunk
from mcap.writer import MCAP0_MAGIC
from mcap_ros2.decoder import DecoderFactory

from runlog.metadata import controller_type, start_state_of, vehicle_from_metadata
from runlog.metrics import GAP_STEPS, median_step  # (GAP_STEPS: the steps a skipped span's neighbours may be apart)
from runlog.writer import ROSBAG2_RECORD, RUN_RECORD, decode_metadata
from sim_node import ros_messages as rm
from sim_node.params import MAX_DURATION_S, SimConfig, VehicleParams, is_number
from sim_node.task import out_of_box

NS_PER_S = 1_000_000_000
SHORTFALL_STEPS = 1.5  # control steps a run's states may fall short of its duration unflagged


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
    metadata_not_json: set[str] = field(default_factory=set)  # keys of the run record whose value is not JSON
    rosbag2: dict[str, Any] | None = None
    other_metadata: dict[str, dict[str, str]] = field(default_factory=dict)
    recoveries: list[dict[str, Any]] = field(default_factory=list)  # birotor_recovery records, decoded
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
    dt: float | None = None  # the control step (s): the run record's sim_config.dt, else the states' median step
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
        """The run record's goal; (0, 0) without a usable one (``problems`` says which)."""
        goal = _goal_of(self.metadata)
        return goal if goal is not None else (0.0, 0.0)

    @property
    def controller(self) -> str:
        """The type of the run record's controller; ``unknown`` without a usable one."""
        return _controller_of(self.metadata) or "unknown"


# --- record scanning ------------------------------------------------------------------------
RECOVERY_RECORD = "birotor_recovery"

_CHUNK_FIXED = 40  # bytes of a chunk record's fields besides the compression name and the data
_FOOTER_LENGTH = 20  # a footer's fields: summary start, summary offset start (u64 each), summary CRC (u32)
_DATA_END_LENGTH = 4  # a data end record's one field: the data section CRC (u32)
_RECORD_READERS: dict[int, Callable[[ReadDataStream], McapRecord]] = {
    Opcode.HEADER: Header.read,
    Opcode.FOOTER: Footer.read,
    Opcode.SCHEMA: Schema.read,
    Opcode.CHANNEL: Channel.read,
    Opcode.CHUNK: Chunk.read,
    Opcode.MESSAGE_INDEX: MessageIndex.read,
    Opcode.CHUNK_INDEX: ChunkIndex.read,
    Opcode.ATTACHMENT: Attachment.read,
    Opcode.ATTACHMENT_INDEX: AttachmentIndex.read,
    Opcode.STATISTICS: Statistics.read,
    Opcode.METADATA: Metadata.read,
    Opcode.METADATA_INDEX: MetadataIndex.read,
    Opcode.SUMMARY_OFFSET: SummaryOffset.read,
    Opcode.DATA_END: DataEnd.read,
}
# What may stand between two chunks, or after the last one, in a chunked file (see _chains_to).
_BETWEEN_CHUNKS = frozenset(_RECORD_READERS) - {Opcode.HEADER, Opcode.FOOTER, Opcode.CHUNK}


class _StrictBytes:
    """One record's bytes read like a file, whose short reads raise: a field that claims more
    bytes than its record holds is damage (mcap's own stream silently returns less)."""

    def __init__(self, data: bytes) -> None:
        self._data = data
        self.position = 0

    def read(self, n: int = -1) -> bytes:
        end = len(self._data) if n < 0 else self.position + n
        if end > len(self._data):
            raise EOFError(f"a field runs past the end of its record ({n} bytes wanted at {self.position} "
                           f"of {len(self._data)})")
        out = self._data[self.position:end]
        self.position = end
        return out


def _parse_record(opcode: int, body: bytes) -> tuple[McapRecord | None, int]:
    """The record in ``body`` (``None`` for an opcode MCAP readers skip) and how many of its bytes
    its fields take: ``len(body)`` when they fill it exactly (for a chunk: its own lengths agree
    with the record length). Raises when a field runs past the end of the record."""
    stream = ReadDataStream(_StrictBytes(body))  # type: ignore[arg-type]
    if opcode == Opcode.MESSAGE:
        record: McapRecord = Message.read(stream, len(body))
    elif opcode in _RECORD_READERS:
        record = _RECORD_READERS[opcode](stream)
    else:
        return None, len(body)
    return record, stream.count


class _Damage(Exception):
    """The record at some offset cannot be used. ``chunk``: a chunk whose framing is consistent
    (only its content is bad), so reading can go on right after it, at ``end``."""

    def __init__(self, reason: str, truncated: bool = False, chunk: Chunk | None = None, end: int = 0,
                 crc: bool = False) -> None:
        super().__init__(reason)
        self.reason = reason
        self.truncated = truncated
        self.chunk = chunk
        self.end = end
        self.crc = crc  # the chunk decompressed but its CRC does not match


@dataclass
class SkippedSpan:
    """Bytes ``[start, end)`` of a file that a resynchronising scan skipped, and what was lost.

    ``kind``:

    * ``"chunk"``: one chunk whose framing was consistent but whose content failed. Its messages
      are lost; ``chunk_times`` is their time range (from its header).
    * ``"record"``: one record that is not a chunk (a message index, a metadata record) whose
      length field proved right (the records after it follow on, record by record, up to the
      next intact chunk), only its content damaged. No message is lost: a message index only
      points into the chunk before it, which was read (or skipped on its own account).
    * ``"span"``: the damaged record's length cannot be trusted, so the scan went on at the next
      intact chunk (``end``). Whether messages went with the skipped bytes is judged, in this
      order: bytes that hold what looks like a chunk (``holds_chunk``: the damaged record's own
      opcode or lengths, or a chunk header further on) lost its messages; else the message times
      either side tell: ``before_ns`` (the latest log time before the span) and ``after_ns`` (the
      earliest in the first chunk after it) more than 1.5 steps apart, ``step_ns`` being the
      smallest spacing of distinct log times in the chunks either side (the control step in a
      run file, where every topic is logged every step), means at least one step is missing.
      Without both times (and a step) the loss is assumed.

    ``lost`` is the verdict; :func:`read_run` marks a recovered copy partial only for spans that lost
    messages (the ``lost`` key of :meth:`to_dict`).
    """

    start: int
    end: int
    reason: str
    kind: Literal["chunk", "record", "span"] = "span"  # see above
    what: str = "record"  # the damaged record's type as its opcode byte says (it may be damaged too)
    chunk_times: tuple[int, int] | None = None
    holds_chunk: bool = False
    before_ns: int | None = None
    after_ns: int | None = None
    step_ns: int | None = None

    @property
    def lost(self) -> bool:
        """Whether messages were lost with the skipped bytes (see the class docstring)."""
        if self.kind == "chunk" or self.holds_chunk:
            return True
        if self.kind == "record":
            return False
        if self.before_ns is None or self.after_ns is None or self.step_ns is None:
            return True  # nothing to tell by: assume the worst
        return self.after_ns - self.before_ns > GAP_STEPS * self.step_ns

    def note_after(self, records: list[McapRecord]) -> None:
        """Take ``after_ns`` and the step after the span from the first chunk read after it (one
        holding messages: until then ``after_ns`` stays ``None``)."""
        times = _log_times(records)
        if times:
            self.after_ns = times[0]
            steps = [s for s in (self.step_ns, _smallest_step(times)) if s is not None]
            self.step_ns = min(steps) if steps else None

    def describe(self) -> str:
        def s(ns: int) -> str:
            return f"{ns / NS_PER_S:.2f}"

        if self.kind == "chunk" and self.chunk_times is not None:
            lo, hi = self.chunk_times
            return f"chunk at byte {self.start} {self.reason}: skipped (messages {s(lo)}-{s(hi)} s lost)"
        if self.kind == "record":
            return f"damaged {self.what} at byte {self.start} ({self.reason}): skipped (no messages lost)"
        head = (f"damaged {self.what} at byte {self.start} ({self.reason}): skipped {self.end - self.start} bytes "
                f"to the intact chunk at byte {self.end}")
        if not self.lost and self.before_ns is not None and self.after_ns is not None:
            return f"{head} (no messages lost: those either side are {s(self.after_ns - self.before_ns)} s apart)"
        if self.before_ns is not None and self.after_ns is not None:
            lost = f"messages logged between {s(self.before_ns)} s and {s(self.after_ns)} s lost"
        elif self.before_ns is not None:
            lost = f"messages logged after {s(self.before_ns)} s lost"
        elif self.after_ns is not None:
            lost = f"messages logged before {s(self.after_ns)} s lost"
        else:
            lost = "no message read on either side"
        return f"{head} ({lost})"

    def to_dict(self) -> dict[str, Any]:
        lost = self.lost
        lo, hi = self.chunk_times if self.chunk_times is not None else (self.before_ns, self.after_ns)
        return {"start_byte": self.start, "end_byte": self.end, "reason": self.reason, "lost": lost,
                "lost_from_ns": lo if lost else None, "lost_to_ns": hi if lost else None}


class RecordScanner:
    """Iterates over the intact records of an MCAP file, front to back, chunks opened.

    No index is used (a killed recorder leaves none): records are framed by their own length
    fields, and a chunk is used only once it decompresses and its CRC verifies, so a damaged
    chunk contributes nothing rather than garbage.

    At the first damage (a record that does not parse, a chunk that fails, the file ending
    inside a record) the plain scanner stops: what ``birotor eval`` reads. It accepts records
    with bytes to spare after their fields, and skips records of unknown opcodes, as the MCAP
    specification asks of readers (later versions may add fields and records).

    With ``resync=True`` (``birotor recover``) it skips the damage and goes on. There a length
    field is what the whole scan hangs on, so it is checked: a record whose fields do not fill it
    exactly, an unknown opcode, or a message outside any chunk of a chunked file (what a message
    index turns into when its opcode byte is hit) is damage, not data to step over by its
    length (a wrong length would land inside a later chunk and lose it). The run files recover
    reads are written by the mcap library, which writes records exactly. Then:

    * a chunk whose record length disagrees with its own fields (compression name and data
      lengths) but which verifies by those fields (decompresses, CRC matches) is used, and the
      scan goes on where its fields end (noted in ``repaired``, nothing lost): the CRC covers
      the data those fields delimit, so it is the record length that is damaged;
    * a chunk whose framing is consistent (its compression-name and data lengths add up to its
      record length: random damage hardly keeps two independent lengths in agreement) but whose
      content fails (CRC, decompression, records) is skipped exactly, and reading goes on right
      after it;
    * any other damage: reading goes on at the next offset after the damaged record's start
      that holds a chunk record with consistent lengths that decompresses and whose CRC verifies
      (a false match would need a CRC-32 collision on top of the length checks); never at the
      damaged record's claimed end, unless the records from there on are intact and lead
      exactly to that chunk (then only the damaged record is skipped). Non-chunk records in the
      skipped bytes are lost (between chunks there are only message indexes and metadata
      records such as ``time_jump``), and so is anything after the last intact chunk if the
      summary is damaged. :class:`SkippedSpan` tells whether messages were lost. A file written
      without chunk CRCs cannot be resynchronised: the scan then stops.

    After iteration: ``complete`` (the footer was reached, nothing was damaged, and the file ends as
    an MCAP reader needs: see :func:`_end_damage`), ``data_intact`` (every record up to the end of
    the data section was read: at most what follows it, the summary, the footer or the closing
    magic, is damaged; then no message is missing), ``damage``
    (every skipped span, repaired chunk and the damage that ended the read, as one message;
    ``None`` if none), ``skipped`` (:class:`SkippedSpan` list), ``repaired`` (offset and
    message per chunk read by its own fields), ``damage_offset`` (where reading ended),
    ``chunks`` (intact chunks read).
    """

    def __init__(self, path: str | Path, resync: bool = False) -> None:
        self.path = Path(path)
        self.resync = resync
        self.complete = False
        self.end_damage: str | None = None
        self.skipped: list[SkippedSpan] = []
        self.repaired: list[tuple[int, str]] = []
        self.damage_offset = 0
        self.chunks = 0
        self.data_intact = False
        self._data_end: int | None = None  # offset after the DataEnd record read, while no chunk followed it
        info = self.path.stat()
        # Checked before opening: opening a FIFO would block until a writer comes, and the scan maps
        # the file (mmap), which a pipe or a character device cannot be.
        if stat.S_ISDIR(info.st_mode):
            raise ValueError(f"{self.path}: is a directory, not a run file")
        if not stat.S_ISREG(info.st_mode):
            raise ValueError(f"{self.path}: not a regular file (a pipe or a device?): a run file is read by seeking "
                             "in it; save it to a file first (`cat > run.mcap`)")
        self.size = info.st_size
        with open(self.path, "rb") as f:
            magic = f.read(len(MCAP0_MAGIC))
        if magic != MCAP0_MAGIC:
            if not magic:
                raise ValueError(f"{self.path}: an empty file (0 bytes), not a run")
            if MCAP0_MAGIC.startswith(magic):
                raise ValueError(f"{self.path}: an MCAP file cut short inside its opening magic bytes ({len(magic)} "
                                 "bytes): nothing of the run is in it")
            raise ValueError(f"{self.path}: not an MCAP file (it does not start with the MCAP magic bytes)")

    @property
    def damage(self) -> str | None:
        notes = sorted([(s.start, s.describe()) for s in self.skipped] + self.repaired)
        parts = [text for _, text in notes] + ([self.end_damage] if self.end_damage else [])
        return "; ".join(parts) or None

    def __iter__(self) -> Iterator[McapRecord]:
        with open(self.path, "rb") as f, mmap.mmap(f.fileno(), 0, access=mmap.ACCESS_READ) as data:
            self.size = len(data)  # a file still being written may have grown since __init__
            pos = len(MCAP0_MAGIC)
            last_ns: int | None = None  # latest message log time read, to bound what a skip lost
            last_chunk: list[McapRecord] = []  # the latest intact chunk's records: the message step before a skip
            while True:
                try:
                    record, end, records = self._read_at(data, pos)
                except _Damage as damage:
                    resume = self._skip(data, pos, damage, last_ns, last_chunk)
                    if resume is None:
                        self.damage_offset = pos
                        # Damage after the data section (in the summary: indexes and statistics, no
                        # message) loses nothing of the run, provided no chunk lies beyond it.
                        self.data_intact = (self._data_end is not None and not self.skipped and not self.repaired
                                            and not _frames_a_chunk(data, pos))
                        return
                    pos = resume
                    continue
                if isinstance(record, Chunk):
                    self.chunks += 1
                    self._data_end = None  # a chunk after a DataEnd: that one was no end of the data
                    last_chunk = records
                    if self.skipped and self.skipped[-1].after_ns is None:
                        self.skipped[-1].note_after(records)
                elif isinstance(record, DataEnd) and end - pos == 9 + _DATA_END_LENGTH:
                    self._data_end = end
                for inner in records:
                    if isinstance(inner, Message):
                        last_ns = inner.log_time if last_ns is None else max(last_ns, inner.log_time)
                    yield inner
                if isinstance(record, Footer):
                    # What an MCAP reader needs besides the records before it (it reads the file from its
                    # end): the footer right before the closing magic, pointing at an intact summary.
                    self.end_damage, at_end = _end_damage(data, pos, record, end - pos - 9)
                    self.complete = not self.skipped and not self.repaired and self.end_damage is None
                    self.data_intact = at_end and not self.skipped and not self.repaired
                    self.damage_offset = end
                    return
                pos = end

    def _read_at(self, data: mmap.mmap, pos: int) -> tuple[McapRecord | None, int, list[McapRecord]]:
        """The record at ``pos``, the offset after it and the records it yields (a chunk's, opened)."""
        size = len(data)
        if pos + 9 > size:
            raise _Damage("the file ends", truncated=True)
        opcode, length = struct.unpack_from("<BQ", data, pos)
        if self.resync and opcode == Opcode.CHUNK:
            inner = _chunk_length_by_fields(data, pos)
            if inner is not None and inner != length:
                repaired = self._chunk_by_its_fields(data, pos, length, inner)
                if repaired is not None:
                    return repaired
        end = pos + 9 + length
        if end > size:
            raise _Damage(f"its length ({length} bytes) runs past the end of the file", truncated=True)
        try:
            record, used = _parse_record(opcode, data[pos + 9:end])
        except Exception as exc:  # any field of a damaged record may be anything
            raise _Damage(f"{type(exc).__name__}: {exc}") from exc
        exact = used == length
        if isinstance(record, DataEnd) and record.data_section_crc != 0:
            # Written by writers with data CRCs on (not ours): catches damage outside the chunks.
            actual = zlib.crc32(data[:pos])
            if actual != record.data_section_crc:
                raise _Damage(f"CRCValidationError: crc validation failed in DataEnd, expected: "
                              f"{record.data_section_crc}, calculated: {actual}")
        if isinstance(record, Chunk):
            try:
                return record, end, _open_chunk(record)
            except Exception as exc:  # CRC, decompression, or the records inside do not parse
                raise _Damage(f"{type(exc).__name__}: {exc}", chunk=record if exact else None, end=end,
                              crc=isinstance(exc, CRCValidationError)) from exc
        if self.resync:  # see the class docstring: in a resynchronising scan these are damage
            if not exact:
                raise _Damage(f"its fields take {used} of the {length} bytes its length gives")
            if record is None:
                raise _Damage(f"unknown opcode 0x{opcode:02x}")
            if isinstance(record, Message) and (self.chunks or self.skipped):
                raise _Damage("a message outside any chunk in a chunked file")
        return record, end, [] if record is None else [record]

    def _chunk_by_its_fields(self, data: mmap.mmap, pos: int, length: int,
                             inner: int) -> tuple[Chunk, int, list[McapRecord]] | None:
        """The chunk at ``pos`` read by its own fields (``inner`` bytes) instead of its record length
        (``length``), if it verifies that way (CRC written and matching); else ``None``."""
        end = pos + 9 + inner
        if end > len(data):
            return None
        try:
            record, used = _parse_record(Opcode.CHUNK, data[pos + 9:end])
            if not isinstance(record, Chunk) or used != inner or record.uncompressed_crc == 0:
                return None
            records = _open_chunk(record)
        except Exception:  # it does not verify: damaged beyond its record length
            return None
        self.repaired.append((pos, f"chunk at byte {pos}: its record length ({length} bytes) disagrees with its "
                                   f"fields ({inner} bytes); read by its fields, whose CRC verifies (nothing lost)"))
        return record, end, records

    def _skip(self, data: mmap.mmap, pos: int, damage: _Damage, last_ns: int | None,
              last_chunk: list[McapRecord]) -> int | None:
        """Where reading goes on after the damage at ``pos`` (``None``: it ends, ``end_damage`` says why)."""
        # Where intact records go on: right after a chunk whose framing is consistent, else at the
        # next intact chunk. Looked for also without resync when a record runs past the end of the
        # file: that is the file ending, unless an intact chunk follows (then a length is damaged).
        resume: int | None = None
        if self.resync or damage.truncated:
            resume = damage.end if damage.chunk is not None else _find_chunk(data, pos + 1)
        if damage.truncated and resume is None:
            if pos + 9 <= len(data) and _ends_in_a_footer(data, pos):
                # The length field runs past the end, yet the file goes on to a footer and the closing
                # magic: not cut short, the length (or the opcode before it) is damaged.
                self.end_damage = (f"damaged record at byte {pos}: {damage.reason}, yet the file goes on to its "
                                   f"footer (it is not cut short)")
                return None
            where = "inside a record" if pos < len(data) else "before its footer"
            self.end_damage = f"the file ends {where} at byte {pos} of {len(data)}"
            return None
        if resume is None or not self.resync:
            self.end_damage = f"damaged record at byte {pos}: {damage.reason}"
            if self.resync:
                self.end_damage += " (no intact chunk after it)"
            return None
        if damage.chunk is not None:
            reason = "failed its CRC" if damage.crc else f"does not open ({damage.reason})"
            times = (damage.chunk.message_start_time, damage.chunk.message_end_time)
            self.skipped.append(SkippedSpan(pos, resume, reason, kind="chunk", what="chunk", chunk_times=times,
                                            before_ns=last_ns))
            return resume
        span = SkippedSpan(pos, resume, damage.reason, what=_record_name(data[pos]), before_ns=last_ns,
                           step_ns=_smallest_step(_log_times(last_chunk)))
        span.holds_chunk = _holds_chunk(data, pos, resume)
        if not span.holds_chunk and pos + 9 <= resume:
            (length,) = struct.unpack_from("<Q", data, pos + 1)
            if _chains_to(data, pos + 9 + length, resume):  # the length was right: skip this record only
                span.kind, span.end = "record", pos + 9 + length
        self.skipped.append(span)
        return span.end


def _record_name(opcode: int) -> str:
    """``"message index record"`` and the like, to name a damaged record; ``"record"`` for an unknown opcode."""
    try:
        name = Opcode(opcode).name.lower().replace("_", " ")
    except ValueError:
        return "record"
    return name if opcode == Opcode.CHUNK else f"{name} record"


def _chunk_opcodes(data: mmap.mmap, start: int, stop: int | None = None) -> Iterator[int]:
    """Offsets in ``[start, stop)`` of the chunk opcode byte: where a chunk record might begin."""
    opcode = bytes([Opcode.CHUNK])
    stop = len(data) if stop is None else stop
    pos = data.find(opcode, start, stop)
    while pos != -1:
        yield pos
        pos = data.find(opcode, pos + 1, stop)


def _find_chunk(data: mmap.mmap, start: int) -> int | None:
    """Offset of the first chunk record at or after ``start`` that proves intact (see RecordScanner)."""
    return next((pos for pos in _chunk_opcodes(data, start) if _chunk_verifies(data, pos)), None)


def _chunk_length_by_fields(data: mmap.mmap, pos: int) -> int | None:
    """The record length of the chunk at ``pos`` as its own fields give it (fixed fields, compression
    name, data), or ``None`` if those fields are not in the file or the name is longer than any
    compression's."""
    size = len(data)
    if pos + 9 + _CHUNK_FIXED > size:
        return None
    (name_len,) = struct.unpack_from("<I", data, pos + 9 + 28)
    if name_len > 8 or pos + 9 + _CHUNK_FIXED + name_len > size:
        return None
    (data_len,) = struct.unpack_from("<Q", data, pos + 9 + 32 + name_len)
    return _CHUNK_FIXED + name_len + data_len


def _chunk_framing_consistent(data: mmap.mmap, pos: int) -> bool:
    """The bytes at ``pos`` (opcode byte aside) frame a chunk: its record length agrees with its own
    fields and it ends inside the file. Cheap, on the mapped bytes: random bytes almost never pass."""
    if pos + 9 > len(data):
        return False
    (length,) = struct.unpack_from("<Q", data, pos + 1)
    return _chunk_length_by_fields(data, pos) == length and pos + 9 + length <= len(data)


def _chunk_verifies(data: mmap.mmap, pos: int) -> bool:
    # Cheap length checks first: almost every candidate fails them.
    if not _chunk_framing_consistent(data, pos):
        return False
    (length,) = struct.unpack_from("<Q", data, pos + 1)
    start_ns, end_ns, _usize, crc = struct.unpack_from("<QQQI", data, pos + 9)
    if crc == 0 or start_ns > end_ns:
        return False
    try:
        record, used = _parse_record(Opcode.CHUNK, data[pos + 9:pos + 9 + length])
        if not isinstance(record, Chunk) or used != length:
            return False
        _open_chunk(record)
    except Exception:  # decompression or CRC failed: not an intact chunk
        return False
    return True


def _holds_chunk(data: mmap.mmap, start: int, stop: int) -> bool:
    """Whether bytes ``[start, stop)``, skipped from a damaged record at ``start``, look like they
    held a chunk: the damaged record's opcode byte says chunk or its framing is a chunk's (an opcode
    byte hit by the damage), or a chunk opcode further on frames a chunk (a damaged one: the scan
    found no intact chunk before ``stop``)."""
    if data[start] == Opcode.CHUNK or _chunk_framing_consistent(data, start):
        return True
    return any(_chunk_framing_consistent(data, pos) for pos in _chunk_opcodes(data, start + 1, stop))


def _exact_records(data: mmap.mmap, pos: int, stop: int,
                   allowed: frozenset[int] | set[int] | None = None) -> list[McapRecord | None] | None:
    """The records from ``pos`` to exactly ``stop``, each filling its length exactly (``None`` for an
    opcode MCAP readers skip), or ``None`` if any is damaged, overruns ``stop`` or (with ``allowed``)
    has another opcode."""
    records: list[McapRecord | None] = []
    while pos < stop:
        if pos + 9 > stop:
            return None
        opcode, length = struct.unpack_from("<BQ", data, pos)
        end = pos + 9 + length
        if (allowed is not None and opcode not in allowed) or end > stop:
            return None
        try:
            record, used = _parse_record(opcode, data[pos + 9:end])
        except Exception:
            return None
        if used != length:
            return None
        records.append(record)
        pos = end
    return records if pos == stop else None  # a start past ``stop`` leads nowhere


def _frames_a_chunk(data: mmap.mmap, start: int) -> bool:
    """Whether some chunk opcode at or after ``start`` frames a chunk (intact or not): data may lie there."""
    return any(_chunk_framing_consistent(data, pos) for pos in _chunk_opcodes(data, start))


def _ends_in_a_footer(data: mmap.mmap, after: int) -> bool:
    """Whether the file ends in a footer record (after byte ``after``) and the closing magic."""
    footer = len(data) - len(MCAP0_MAGIC) - 9 - _FOOTER_LENGTH
    if footer <= after or data[len(data) - len(MCAP0_MAGIC):] != MCAP0_MAGIC:
        return False
    opcode, length = struct.unpack_from("<BQ", data, footer)
    return opcode == Opcode.FOOTER and length == _FOOTER_LENGTH


def _end_damage(data: mmap.mmap, pos: int, footer: Footer, length: int) -> tuple[str | None, bool]:
    """What is wrong with the end of a file whose front-to-back scan reached a footer at ``pos``
    (``length``: its record length), for an MCAP reader, which reads the footer from the end of
    the file and the summary it points at: ``None`` if nothing. And whether that footer is the
    file's last record (only the closing magic, whole or cut, after it): else it may be a damaged
    record in the middle that only parses as a footer, and data may follow."""
    size = len(data)
    if length != _FOOTER_LENGTH:
        # Its fields are read by their fixed size: where they end tells whether it is the last record.
        last = pos + 9 + _FOOTER_LENGTH + len(MCAP0_MAGIC) == size
        return (f"damaged footer at byte {pos}: its length is {length} bytes, not {_FOOTER_LENGTH}" if last else
                f"damaged record at byte {pos}: a footer of length {length}, yet not at the end of the file"), last
    end = pos + 9 + length
    tail = bytes(data[end:])
    if not (MCAP0_MAGIC.startswith(tail) or tail.startswith(MCAP0_MAGIC)):
        return f"damaged record at byte {pos}: a footer, yet {len(tail)} bytes follow it, not the closing magic", False
    if len(tail) < len(MCAP0_MAGIC):
        return (f"the file ends inside its closing magic bytes at byte {size} ({len(tail)} of {len(MCAP0_MAGIC)} "
                "bytes there): cut short after its footer"), True
    if len(tail) > len(MCAP0_MAGIC):
        return f"{len(tail) - len(MCAP0_MAGIC)} bytes follow the closing magic at byte {end}", True
    start, offsets, crc = footer.summary_start, footer.summary_offset_start, footer.summary_crc
    if start == 0:  # no summary section: a valid file, readers then scan it from the front
        if offsets != 0:
            return f"damaged footer at byte {pos}: a summary offset section ({offsets}) without a summary", True
        return None, True
    if not len(MCAP0_MAGIC) < start <= pos or not (offsets == 0 or start <= offsets <= pos):
        return (f"damaged footer at byte {pos}: its summary offsets (summary at byte {start}, summary offsets at "
                f"byte {offsets}) lie outside the file before it"), True
    if crc != 0 and zlib.crc32(data[start:pos + 9 + 16]) != crc:  # the summary and the footer up to its CRC
        return f"damaged summary section (bytes {start}-{pos}) or footer: the summary CRC does not match", True
    if _exact_records(data, start, pos) is None:
        return f"damaged summary section (bytes {start}-{pos}): its records do not parse", True
    return None, True


def _chains_to(data: mmap.mmap, pos: int, stop: int) -> bool:
    """Whether intact records that may stand between chunks lead from ``pos`` exactly to ``stop``,
    each filling its length exactly: then a damaged record ending at ``pos`` had its length right."""
    return _exact_records(data, pos, stop, _BETWEEN_CHUNKS) is not None


def _log_times(records: list[McapRecord]) -> list[int]:
    """The distinct log times of the messages among ``records``, in order."""
    return sorted({r.log_time for r in records if isinstance(r, Message)})


def _smallest_step(times: list[int]) -> int | None:
    """The smallest spacing of the sorted distinct ``times`` (``None`` for fewer than two)."""
    return min((b - a for a, b in pairwise(times)), default=None)


def _open_chunk(chunk: Chunk) -> list[McapRecord]:
    # Decompress and CRC-check the whole chunk before yielding any of it: a damaged chunk
    # contributes nothing rather than garbage.
    return breakup_chunk(chunk, validate_crc=True)


def summary_records(path: str | Path) -> list[McapRecord] | None:
    """The records of the summary section of the MCAP file ``path`` if it is intact, else ``None``.

    Intact: the file ends in a footer and the magic, the footer points at a summary whose CRC
    (written by the mcap library with CRCs on, as ours are) matches, and the summary's records fill
    it exactly. A killed recorder's file has no summary; a file without a summary CRC gets ``None``
    too (nothing tells its summary is intact). Reads only the end of the file: no chunk is opened.
    """
    with open(path, "rb") as f, mmap.mmap(f.fileno(), 0, access=mmap.ACCESS_READ) as data:
        pos = len(data) - len(MCAP0_MAGIC) - 9 - _FOOTER_LENGTH
        if pos < len(MCAP0_MAGIC) or not _ends_in_a_footer(data, pos - 1):
            return None
        footer = Footer(*struct.unpack_from("<QQI", data, pos + 9))
        damage, _ = _end_damage(data, pos, footer, _FOOTER_LENGTH)
        if damage is not None or footer.summary_crc == 0 or footer.summary_start == 0:
            return None
        found = _exact_records(data, footer.summary_start, pos)
        return None if found is None else [r for r in found if r is not None]


# --- decoding -------------------------------------------------------------------------------
class _Collector:
    """Per-topic decoding into arrays; failures are counted with the first error kept.

    ``t`` and ``rows`` stay in step: a message is added (:meth:`add`) only once all of it decoded
    and validated, never its time first (a skipped message then left a time without a row). Rows
    are packed into numpy blocks of ``BLOCK`` as they come (a long run's Python lists of small
    arrays took ~1.4 kB a step: 1.5 GB for a 3-hour flight), so memory is about 8 bytes a value."""

    BLOCK = 4096

    def __init__(self, dtype: Any = float) -> None:
        self._dtype = dtype
        self._t: list[int] = []
        self._rows: list[Any] = []
        self._t_blocks: list[np.ndarray] = []
        self._row_blocks: list[np.ndarray] = []
        self.failures = 0
        self.first_error = ""

    def add(self, t: int, row: Any) -> None:
        self._t.append(t)
        self._rows.append(row)
        if len(self._t) >= self.BLOCK:
            self._pack()

    def _pack(self) -> None:
        if self._t:
            rows = np.asarray(self._rows, dtype=self._dtype)  # first: what could fail leaves both as they were
            self._t_blocks.append(np.asarray(self._t, dtype=np.int64))
            self._row_blocks.append(rows)
            self._t, self._rows = [], []

    def __len__(self) -> int:
        return sum(len(b) for b in self._t_blocks) + len(self._t)

    def _joined(self) -> None:
        # Every block in one (joined once: the reading is over when the arrays are asked for, several times).
        self._pack()
        if len(self._t_blocks) > 1:
            self._t_blocks, self._row_blocks = [np.concatenate(self._t_blocks)], [np.concatenate(self._row_blocks)]

    @property
    def t(self) -> np.ndarray:
        """The stamps in file order (int64 ns)."""
        self._joined()
        return self._t_blocks[0] if self._t_blocks else np.zeros(0, dtype=np.int64)

    def values(self, width: int | None) -> np.ndarray:
        """The rows in file order (``width`` columns, or one value a row for None)."""
        self._joined()
        if self._row_blocks:
            return self._row_blocks[0]
        return np.zeros((0,) if width is None else (0, width), dtype=self._dtype)

    def fail(self, error: str) -> None:
        self.failures += 1
        self.first_error = self.first_error or error

    def series(self, width: int | None, start: int = 0) -> Series:
        """The rows from the ``start``-th in file order on (the last run's, :func:`_run_starts`), sorted by time."""
        if len(self) <= start:
            return Series.empty(width)
        t, values = self.t[start:], self.values(width)[start:]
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
    collectors = {k: _Collector() for k in ("state", "rotor_thrust", "cmd/thrust", "cmd/tail_torque")}
    collectors["clock"] = _Collector(np.int64)
    efforts = _Collector()  # beside the states, one row each (their stamps: the states')
    off_clock, off_clock_max = 0, 0  # state messages whose log_time is not their header stamp, and the largest gap
    counts: dict[int, int] = {}
    inferred_vehicle = False
    header_read = False
    metadata_problems: list[str] = []

    for record in scanner:
        if isinstance(record, Header):
            header_read = True
            run.profile, run.library = record.profile, record.library
        elif isinstance(record, Metadata):
            if record.name == RUN_RECORD:
                run.metadata = decode_metadata(record.metadata)
                run.metadata_not_json = _not_json(record.metadata)
                run.vehicle, metadata_problems = _vehicle_of(run.metadata, run.metadata_not_json)
            elif record.name == ROSBAG2_RECORD:
                run.rosbag2 = _parse_rosbag2(record.metadata, run.problems)
            elif record.name == RECOVERY_RECORD:  # a copy of a recovered copy has one per recovery
                run.recoveries.append(decode_metadata(record.metadata))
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
                coll.fail("no usable ros2msg schema for the channel")
                continue
            # Everything of a message is decoded and validated before any of it is kept (_Collector).
            try:
                msg = decoder(record.data)
                if role == "state":
                    used = run.vehicle or VehicleParams.for_tail("phi" in list(msg.name))
                    state = rm.state_from_msg(used, msg)
                    effort = rm.effort_from_msg(used, msg)
                    stamp = rm.time_to_ns(msg.header.stamp)
                    if run.vehicle is None:
                        run.vehicle, inferred_vehicle = used, True
                    coll.add(stamp, state)
                    efforts.add(stamp, effort)
                    if record.log_time != stamp:  # (INTERFACES.md: log_time is sim time, the stamp's)
                        off_clock += 1
                        off_clock_max = max(off_clock_max, abs(record.log_time - stamp))
                elif role == "clock":
                    coll.add(record.log_time, rm.time_to_ns(msg.clock))
                elif role == "cmd/tail_torque":
                    coll.add(record.log_time, rm.tail_from_msg(msg))
                else:
                    coll.add(record.log_time, rm.thrust_from_msg(msg))
            except Exception as exc:  # a message that does not decode or validate is skipped and counted
                coll.fail(f"{type(exc).__name__}: {exc}")

    # --- assemble ---------------------------------------------------------------------------
    if off_clock:
        run.problems.append(
            f"{off_clock} state message(s) logged at another time than their header stamp (by up to "
            f"{off_clock_max / NS_PER_S:.3g} s; log_time should be sim time, as the stamps are): the commands are "
            "paired with the states by log_time, so total_reward may not be the run's")
    run.message_counts = {channels[c].topic: n for c, n in counts.items() if c in channels}
    for topic in run.channels:
        run.message_counts.setdefault(topic, 0)
    vehicle = run.vehicle
    state_coll = collectors["state"]
    # A file that holds several runs of the simulator (a reset, a restarted sim: the recorder marks each
    # jump back of sim time) is evaluated on its last run only: before, the runs' states and commands
    # were merged by stamp, and the figures (steps, total_reward) were of neither run.
    marks = _time_jumps(run.other_metadata)
    dt, dt_problem = _control_step(run, np.sort(state_coll.t))
    run.dt = dt
    run_starts = {role: _run_starts(coll.t, marks, dt) for role, coll in collectors.items()}
    starts = {role: found[-1] if found else 0 for role, found in run_starts.items()}
    if starts["state"]:
        run.problems.append(
            f"the file holds {len(run_starts['state']) + 1} runs of the simulator (the recorder marked the "
            "jumps back of sim time: a reset or a restarted simulator); only the last is evaluated, "
            f"{len(state_coll) - starts['state']} of the file's {len(state_coll)} states")
    if vehicle is not None:
        run.state = state_coll.series(vehicle.state_dim, starts["state"])
        n_q = len(vehicle.coordinate_names)
        run.effort = efforts.series(n_q, starts["state"]) if len(efforts) else Series.empty(n_q)
    run.rotor_thrust = collectors["rotor_thrust"].series(2, starts["rotor_thrust"])
    run.cmd_thrust = collectors["cmd/thrust"].series(2, starts["cmd/thrust"])
    run.cmd_tail = collectors["cmd/tail_torque"].series(None, starts["cmd/tail_torque"])
    clock = collectors["clock"]
    run.clock = Series(clock.t[starts["clock"]:], clock.values(None)[starts["clock"]:])
    run.odom_count = sum(n for c, n in counts.items() if roles.get(c) == "odom")

    # --- problems ---------------------------------------------------------------------------
    # What makes the run partial comes first, in this order: the file's damage, its recovery, a
    # shortfall against the intended duration, holes in the states.
    first: list[str] = []
    if not scanner.complete and scanner.data_intact:
        # Only what follows the data section is damaged: the summary (indexes, statistics), the footer
        # or the closing magic. Every message was read, so nothing is partial; but readers that start
        # from the end of the file (the mcap library, rosbag2) reject it.
        first.append(
            f"damaged file end: {scanner.damage}; every message was read (the data section is intact), but "
            f"MCAP readers that start from the file's end (the mcap library, rosbag2) may reject it. "
            f"`birotor recover` writes a complete copy."
        )
    elif not scanner.complete:
        run.partial = True
        last = f"{run.state.t[-1]:.2f} s" if len(run.state) else "no state"
        first.append(
            f"partial file: {scanner.damage}; read {run.messages_read} messages in {scanner.chunks} intact "
            f"chunk(s), states up to {last}. `birotor recover` copies every intact chunk, also those after "
            f"the damage, into a complete file."
        )
    for recovery in run.recoveries:
        if recovery.get("damage"):
            first.append(f"recovered from a damaged file ({recovery['damage']})")
        if _lost_messages(recovery):
            run.partial = True  # messages cut out of the middle: a hole in the states
        if recovery.get("damage") and len(run.state) == 0:
            run.partial = True  # from a damaged source, and no state kept: the run was lost with the damage
    shortfall = _shortfall(run, dt)
    if shortfall is not None:
        # Lost to damage (a recovered copy) is partial; an intact file that ends early is a run
        # that was stopped (Ctrl-C on `birotor fly`: the recorder closes the file cleanly), a
        # shorter but complete run, and only the problem line says so. States that were in the file
        # but could not be used are missing too: not a stopped run.
        intact = scanner.complete and not run.recoveries and not state_coll.failures
        if not intact:
            run.partial = True
        if intact:
            shortfall += " (stopped early; the file is complete)"
        elif state_coll.failures:
            shortfall += f" ({state_coll.failures} state message(s) skipped, see below)"
        first.append(shortfall)
    checks = _check_states(run, state_coll.t, dt)
    if checks.missing:
        run.partial = True
        first.append(checks.missing)
    run.problems[0:0] = first
    if not header_read:
        run.problems.append("the header record is damaged or missing: the file's profile is unknown")
    elif run.profile != "ros2":
        run.problems.append(f"header profile is {run.profile!r}, expected 'ros2'")
    if not run.metadata:
        run.problems.append(
            f"no '{RUN_RECORD}' metadata record: controller unknown, goal assumed (0, 0)"
            + (", vehicle inferred from the joint names with default parameters" if inferred_vehicle else "")
        )
    run.problems += metadata_problems + _metadata_problems(run, run.metadata_not_json)
    if dt_problem:
        run.problems.append(dt_problem)
    if run.rosbag2 is None and (scanner.complete or scanner.data_intact):  # rosbag2 writes it on close
        run.problems.append(f"no '{ROSBAG2_RECORD}' metadata record")
    expected = ["state", "rotor_thrust", "odom", "cmd/thrust", "clock"]
    if vehicle is not None and vehicle.tail:
        expected.append("cmd/tail_torque")
    present = set(roles.values()) | {_role(ch, schemas, run.metadata) for ch in channels.values()}
    absent = [rm.CLOCK_TOPIC if rel == "clock" else f"{_namespace(run.metadata)}/{rel}"
              for rel in expected if rel not in present]
    if absent and not (scanner.complete and not run.recoveries):
        # A damaged or cut file: its channels may have been recorded in what was lost.
        run.problems.append(f"no message of {', '.join(absent)} in what was read (the file is damaged or cut short: "
                            "they may have been in the part lost)")
    else:
        run.problems += [f"missing topic {name}" for name in absent]
    for role, coll in collectors.items():
        if coll.failures:
            run.problems.append(f"{coll.failures} message(s) of '{role}' skipped: {coll.first_error}")
    run.problems += checks.others
    if vehicle is None and not len(state_coll) and "state" in present:
        run.problems.append("no decodable state message")
    return run


def _lost_messages(recovery: dict[str, Any]) -> bool:
    """Whether a recovery cut messages out of the middle of its source: a skipped span whose ``lost``
    is not false (no ``lost`` key: written before there was one, when every span counted)."""
    skipped = recovery.get("skipped")
    if not isinstance(skipped, list):
        return bool(skipped)
    return any(not isinstance(span, dict) or span.get("lost", True) is not False for span in skipped)


def _shortfall(run: Run, dt: float) -> str | None:
    """``recorded X s of the Y s the run was meant to last``, or ``None`` (see the module docstring).

    1.5 steps of tolerance: a run of duration D has round(D / dt) steps, up to half a step off D,
    and a run of whole seconds ends in a chunk of its own holding only its last step (the writer
    closes a chunk every second of sim time): one missing step changes no figure noticeably.
    Without any state there is nothing to fall short with ("no state samples" says it).
    """
    duration, _ = _duration_of(run.metadata)
    t = run.state.t
    if duration is None or len(t) == 0:
        return None  # not recorded, or open: flown until stopped
    span = float(t[-1] - t[0])
    if duration - span <= SHORTFALL_STEPS * dt or _ended_out_of_the_box(run):
        return None
    return f"recorded {span:.2f} s of the {duration:g} s the run was meant to last"


# --- the run record's fields ------------------------------------------------------------------
# Each field eval reads is checked where it is read: the accessor returns a usable value or None
# (the caller's default), and _metadata_problems says, per field, what was wrong and what is used.
_VEHICLE_INSTEAD = "the vehicle is inferred from the state's joint names, with default parameters"


def _json_text(value: Any) -> str:
    """A metadata value as JSON text, shortened for a problem line."""
    try:
        text = json.dumps(value, allow_nan=True)
    except (TypeError, ValueError):
        text = repr(value)
    return text if len(text) <= 60 else text[:57] + "..."


def _not_json(record: dict[str, str]) -> set[str]:
    """Keys of a metadata record whose value is not JSON (:func:`decode_metadata` keeps those as text)."""
    out = set()
    for key, value in record.items():
        try:
            json.loads(value)
        except ValueError:
            out.add(key)
    return out


def _shown(metadata: dict[str, Any], key: str, not_json: set[str]) -> str:
    text = _json_text(metadata[key])
    return f"{key} is not JSON ({text})" if key in not_json else f"{key} is {text}"


def _goal_of(metadata: dict[str, Any]) -> tuple[float, float] | None:
    g = metadata.get("goal")
    if isinstance(g, list) and len(g) == 2 and all(is_number(v) for v in g):
        return float(g[0]), float(g[1])
    return None


def _controller_of(metadata: dict[str, Any], key: str = "controller") -> str | None:
    return controller_type(metadata.get(key))


def _duration_of(metadata: dict[str, Any], not_json: set[str] | None = None) -> tuple[float | None, str | None]:
    """The duration the run was meant to last (s), ``None`` if it is open or not given; and a problem
    line if the value is not one.

    Open, flown until stopped: ``null`` (what ``birotor fly`` and the launch graph write for a
    run without end; :func:`runlog.writer.encode_metadata` cannot write a non-finite number),
    ``"forever"``, ``Infinity``, or more than a run's sim time can count
    (:data:`MAX_DURATION_S`): no run lasts that long, so it has no end it could fall short of.
    """
    if "duration" not in metadata:
        return None, None
    value = metadata["duration"]
    if value is None or value == "forever":
        return None, None
    if isinstance(value, (int, float)) and not isinstance(value, bool) and value > 0:  # (NaN is not > 0)
        return (float(value) if value <= MAX_DURATION_S else None), None
    return None, (f"run metadata: {_shown(metadata, 'duration', not_json or set())}, not a positive number of "
                  "seconds (nor null: flown until stopped): the intended duration is taken as unknown, and no "
                  "check that the run lasted it is made")


def _metadata_dt(metadata: dict[str, Any], not_json: set[str]) -> tuple[float | None, str | None]:
    """``sim_config.dt`` (s) if the run record gives a usable one, and a problem line if it gives a bad one."""
    if "sim_config" not in metadata:
        return None, None
    sim = metadata["sim_config"]
    if not isinstance(sim, dict):
        return None, f"run metadata: {_shown(metadata, 'sim_config', not_json)}, not an object of simulator settings"
    dt = sim.get("dt")
    if "dt" not in sim:
        return None, "run metadata: sim_config has no dt"
    if not (is_number(dt) and dt > 0):
        return None, f"run metadata: sim_config.dt is {_json_text(dt)}, not a positive number of seconds"
    return float(dt), None


def _control_step(run: Run, stamps: np.ndarray) -> tuple[float, str | None]:
    """The control step (s) the checks of the states use, and a problem line if the run record's is bad.

    ``sim_config.dt`` of the run record; without a usable one the median step of the state
    ``stamps`` (sorted; every state is one step), and without two states the simulator's default."""
    dt, problem = _metadata_dt(run.metadata, run.metadata_not_json)
    if dt is not None:
        return dt, None
    dt = median_step(stamps)
    if dt is not None:
        source = "the median step of the state stamps"
    else:
        dt, source = SimConfig().dt, "the simulator's default"
    return dt, None if problem is None else f"{problem}: the control step is taken as {source}, {dt:g} s"


def _vehicle_of(metadata: dict[str, Any], not_json: set[str]) -> tuple[VehicleParams | None, list[str]]:
    """The vehicle of the run record (``None``: inferred from the states, see read_run) and its problems."""
    if not metadata:
        return None, []  # an empty run record: read_run says there is none, once
    if "vehicle" not in metadata:
        return None, [f"run metadata has no vehicle: {_VEHICLE_INSTEAD}"]
    values = metadata["vehicle"]
    if not isinstance(values, dict):
        return None, [f"run metadata: {_shown(metadata, 'vehicle', not_json)}, not an object of vehicle parameters: "
                      f"{_VEHICLE_INSTEAD}"]
    try:
        vehicle = vehicle_from_metadata(metadata)
    except (ValueError, TypeError) as exc:
        return None, [f"run metadata: vehicle: {exc}: {_VEHICLE_INSTEAD}"]
    missing = [name for name in VehicleParams.__dataclass_fields__ if name not in values]
    if not missing:
        return vehicle, []
    used = ", ".join(f"{name} = {getattr(vehicle, name)!r}" for name in missing)
    kind = "tailed" if vehicle.tail else "no-tail"
    return vehicle, [f"run metadata: vehicle lacks {', '.join(missing)}: the {kind} vehicle's default is used "
                     f"({used})"]


def _metadata_problems(run: Run, not_json: set[str]) -> list[str]:
    """What is wrong with the run record's fields that eval reads, each with what is used instead
    (the vehicle's are :func:`_vehicle_of`'s, ``sim_config``'s :func:`_control_step`'s)."""
    md = run.metadata
    if not md:
        return []  # no run record at all: read_run says so once
    out: list[str] = []
    if "goal" not in md:
        out.append("run metadata has no goal: it is taken as (0, 0)")
    elif _goal_of(md) is None:
        out.append(f"run metadata: {_shown(md, 'goal', not_json)}, not [g_x, g_y] (two finite numbers): the goal is "
                   "taken as (0, 0)")
    if "start" in md:
        dim = run.vehicle.state_dim if run.vehicle is not None else None
        if start_state_of(md, dim) is None:
            want = f"{dim} finite numbers" if dim is not None else "finite numbers"
            out.append(f"run metadata: {_shown(md, 'start', not_json)}, not a state vector ({want}): not used, the "
                       "start shown is the first state's")
    if "controller" in md and _controller_of(md) is None:
        out.append(f"run metadata: {_shown(md, 'controller', not_json)}, not a controller description (an object "
                   "with a 'type' name): the controller is shown as unknown")
    swap = md.get("swap")
    if isinstance(swap, dict):
        at = swap.get("at")
        if not (is_number(at) and at >= 0):
            out.append(f"run metadata: swap.at is {_json_text(at)}, not a time in seconds: the swap time is not shown")
        if _controller_of(swap) is None:
            out.append(f"run metadata: swap.controller is {_json_text(swap.get('controller'))}, not a controller "
                       "description: the controller swapped to is shown as unknown")
    elif swap is not None:
        out.append(f"run metadata: {_shown(md, 'swap', not_json)}, not a controller swap (an object with 'at' and "
                   "'controller'): ignored")
    _, problem = _duration_of(md, not_json)
    if problem:
        out.append(problem)
    ns = md.get("namespace")
    if "namespace" in md and not isinstance(ns, str):
        out.append(f"run metadata: {_shown(md, 'namespace', not_json)}, not a ROS namespace: /birotor is used")
    return out


# --- the state series ---------------------------------------------------------------------------
@dataclass
class _StateChecks:
    """What :func:`_check_states` found: ``missing`` (states missing: the run is partial) and the rest."""

    missing: str | None = None
    others: list[str] = field(default_factory=list)


def _jumps_back(t: np.ndarray, marks: list[tuple[int, int]], dt: float) -> list[int]:
    """The indices (file order) of ``t`` where a series goes back in time as a ``time_jump`` mark says
    the simulator's sim time did: to about the mark's ``to_ns``, from about its ``from_ns`` (within a
    few steps: commands and the clock are logged near the states' stamps, not at them)."""
    if not marks or len(t) < 2:
        return []
    slack = 5 * max(1, round(dt * NS_PER_S))
    out = []
    for i in (np.flatnonzero(t[1:] < t[:-1]) + 1).tolist():
        if any(t[i] <= to_ns + slack and t[i - 1] + slack >= from_ns for from_ns, to_ns in marks):
            out.append(i)
    return out


LATE_ROWS = 10  # a jump back this few rows after another is a previous run's late message, not a new run


def _run_starts(t: np.ndarray, marks: list[tuple[int, int]], dt: float) -> list[int]:
    """Where (file order) each later run of the simulator begins in a series: its marked jumps back in
    time (:func:`_jumps_back`), those within ``LATE_ROWS`` of the one before dropped (a command of the
    previous run logged after the new run's first: ``[5.98, 5.99, 0, 6.00, 0.01]`` begins at the 0)."""
    starts: list[int] = []
    for i in _jumps_back(t, marks, dt):
        if not starts or i - starts[-1] > LATE_ROWS:
            starts.append(i)
    return starts



def _time_jumps(other: dict[str, dict[str, str]]) -> list[tuple[int, int]]:
    """``(from_ns, to_ns)`` of the recorder's ``time_jump`` / ``time_jump.<n>`` records (runlog.recorder_node)."""
    out = []
    for name, record in other.items():
        if name == "time_jump" or name.startswith("time_jump."):
            try:
                out.append((int(record["from_ns"]), int(record["to_ns"])))
            except (KeyError, TypeError, ValueError):
                continue  # a mark that does not say where: it explains nothing
    return out


def _times(values: list[int] | list[tuple[int, int]], limit: int = 3) -> str:
    """A few times (or pairs of times) in seconds for a problem line, ``...`` for the rest."""
    def one(v: int | tuple[int, int]) -> str:
        return f"{v[0] / NS_PER_S:.2f}-{v[1] / NS_PER_S:.2f} s" if isinstance(v, tuple) else f"{v / NS_PER_S:.2f} s"

    return ", ".join(one(v) for v in values[:limit]) + (", ..." if len(values) > limit else "")


def _explained_by_recovery(recoveries: list[dict[str, Any]], a: int, b: int) -> bool:
    """Whether a recovery's skipped span that lost messages covers the hole between states ``a`` and ``b``
    (ns): the copy already says so (``recovered from a damaged file``) and is partial."""
    for recovery in recoveries:
        skipped = recovery.get("skipped")
        if not isinstance(skipped, list):
            if skipped:
                return True  # an old record without spans: any hole may be its
            continue
        for span in skipped:
            if not isinstance(span, dict) or span.get("lost", True) is False:
                continue
            lo, hi = span.get("lost_from_ns"), span.get("lost_to_ns")
            if not (isinstance(lo, int) and isinstance(hi, int)) or (lo <= b and hi >= a):
                return True
    return False


def _check_states(run: Run, arrival: np.ndarray, dt: float) -> _StateChecks:
    """Duplicates, holes and backward stamps in the state series (``arrival``: stamps in file order).

    A stamp earlier than the one before it is a sim-time jump when the recorder marked it
    (``time_jump`` records, with ``from_ns`` and ``to_ns``): the states then form one segment per
    run of the simulator, and duplicates and holes are looked for within each. Any other backward
    stamp is reported. A hole is a step between neighbouring stamps of more than 1.5 control steps
    (``dt``), unless a recovery's skipped span accounts for it. The series itself is left as it
    is (sorted by stamp, see :class:`_Collector`): what is evaluated does not change.
    """
    out = _StateChecks()
    if len(arrival) < 2:
        return out
    t = np.asarray(arrival, dtype=np.int64)
    step = max(1, round(dt * NS_PER_S))
    marks = _time_jumps(run.other_metadata)
    cuts: list[int] = []
    backward: list[tuple[int, int]] = []
    for i in (np.flatnonzero(t[1:] < t[:-1]) + 1).tolist():
        # The recorder's mark goes from about the last stamp before the jump to about the first after it.
        match = next((k for k, (from_ns, to_ns) in enumerate(marks)
                      if to_ns <= t[i] + step and from_ns + step >= t[i - 1]), None)
        if match is None:
            backward.append((int(t[i - 1]), int(t[i])))
        else:
            marks.pop(match)
            cuts.append(i)
    duplicates: list[int] = []
    holes: list[tuple[int, int]] = []
    lost = 0
    for lo, hi in pairwise([0, *cuts, len(t)]):
        seg = np.sort(t[lo:hi])
        d = np.diff(seg)
        duplicates += seg[1:][d == 0].tolist()
        for k in np.flatnonzero(d > GAP_STEPS * step).tolist():
            a, b = int(seg[k]), int(seg[k + 1])
            if not _explained_by_recovery(run.recoveries, a, b):
                holes.append((a, b))
                lost += max(1, round((b - a) / step) - 1)
    if holes:
        out.missing = (f"states missing: {len(holes)} hole(s) of more than {GAP_STEPS:g} control steps ({dt:g} s) "
                       f"between state stamps, about {lost} state(s) missing: {_times(holes)}")
    if duplicates:
        out.others.append(f"{len(duplicates)} state stamp(s) recorded more than once: {_times(duplicates)}")
    if backward:
        pairs = ", ".join(f"{b / NS_PER_S:.2f} s after {a / NS_PER_S:.2f} s" for a, b in backward[:3])
        out.others.append(
            f"{len(backward)} state(s) stamped earlier than the state before them in the file, with no time_jump "
            f"record to explain it: {pairs}{', ...' if len(backward) > 3 else ''}; the states are evaluated in "
            "stamp order")
    return out


def _ended_out_of_the_box(run: Run) -> bool:
    """The run was ended by leaving the box: its last state, and no earlier one, is outside it.

    The simulator (and the in-process runner) stop at the first state outside the box; a run
    flown with that check off that was cut short has earlier states outside too.
    """
    if len(run.state) == 0:
        return False
    outside = np.asarray(out_of_box(run.state.values[:, :2] - np.asarray(run.goal)))
    return bool(outside[-1]) and not bool(np.any(outside[:-1]))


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


__all__ = ["RECOVERY_RECORD", "RecordScanner", "Run", "Series", "SkippedSpan", "read_run", "summary_records"]
