"""Rewrite a damaged run file (a killed recorder's, or one with damaged chunks) as a complete, indexed one.

A recorder killed mid-run leaves a file with no summary and no footer, perhaps ending in
half a chunk; a disk or a copy may damage bytes anywhere. :func:`recover` reads every intact
record, also those after damage (:class:`runlog.reader.RecordScanner` with ``resync=True``:
a damaged chunk is skipped and reading goes on at the next intact one), and writes them to a
new file with the same header profile and library, the same schemas (name, encoding, text)
and channels (topic, encoding, metadata), the same metadata records, and every message with
its original log time, publish time and payload. The source is never modified: the output is
written under a temporary name that can be no existing file (:class:`runlog.writer.StagedFile`)
and renamed onto the output once complete.

Schemas and channels: the writer puts a channel's record in the chunk open when it was
registered (and in the summary), so with that chunk damaged the later messages of the channel
would have no channel to go to unless the summary's copy is known before them. So when the
source's summary is intact (:func:`runlog.reader.summary_records`: footer, summary CRC; only
the end of the file is read) its schemas and channels are registered before any message, and
the source is read once. Otherwise (a killed recorder's file has no summary) they are
registered as the one pass meets them. The mcap writer puts a channel's record before its
messages, so the pass meets one after them only when the chunk holding it is damaged and a
summary that fails its CRC still holds it: then (messages were left out for want of a channel
that turned up later) the copy is made once more with every channel known from the start.
Memory stays bounded either way: messages are written as they are read, never held.

Written afresh:

* the ``rosbag2`` record, with the recovered counts (rosbag2 writes it on close, so a killed
  recorder never wrote one);
* a ``birotor_recovery`` record (:data:`runlog.reader.RECOVERY_RECORD`; values JSON-encoded like
  ``birotor_run``'s): ``source`` (file name), ``complete_source``, ``damage`` (the scanner's
  message: every skipped span and what ended the read; null for an intact source),
  ``messages`` and ``chunks`` kept, ``last_log_time_ns``, ``skipped`` (byte spans cut out, with
  whether messages were lost and the bounds of their times). :func:`runlog.reader.read_run`
  reports it. MCAP allows metadata records of any name; rosbag2 and ``rosbags`` read only the
  ``rosbag2`` one.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

from mcap.records import Channel, Header, Message, Metadata, Schema

from runlog.reader import RECOVERY_RECORD, RecordScanner, SkippedSpan, summary_records
from runlog.writer import (
    ROSBAG2_RECORD,
    RUN_RECORD,
    RunWriter,
    StagedFile,
    decode_metadata,
    encode_metadata,
    same_file,
)


@dataclass(frozen=True)
class RecoveryReport:
    source: Path
    destination: Path
    messages: int
    chunks: int
    complete_source: bool
    damage: str | None
    last_log_time_ns: int | None
    skipped: tuple[SkippedSpan, ...] = ()  # damaged spans cut out of the middle of the source
    passes: int = 1  # 2: the copy was made again with channels met only after their messages


def recover(src: str | Path, dst: str | Path, overwrite: bool = False,
            exists_hint: str = "choose another output or allow overwriting") -> RecoveryReport:
    """Copy every intact message of ``src`` into a complete MCAP file ``dst``.

    ``dst`` is written under a temporary name (:class:`runlog.writer.StagedFile`: a fresh
    directory beside it) and renamed onto it once complete, so the source (often a cut-short
    ``RUN.mcap.part``, whose ``RUN.mcap`` is the natural output) is never opened for writing or
    replaced, whatever the two are called. ValueError (nothing written) when ``src`` is missing,
    not a regular file or not MCAP (the reader's checks and words, :class:`RecordScanner`, as in
    ``birotor eval``), when ``dst`` is ``src`` or a directory (:func:`check_paths`), or exists
    without ``overwrite`` (``"{dst} exists; {exists_hint}"``: ``birotor recover`` names its ``--force``),
    and, after the scan, when ``src`` holds no intact chunk and no message (``"{src}: nothing to
    recover: ..."``, with the damage): a file with one intact chunk or more is always copied.
    """
    src, dst = Path(src), Path(dst)
    try:
        # The source's checks (a regular file, MCAP), before anything is written.
        first = RecordScanner(src, resync=True)
    except (FileNotFoundError, NotADirectoryError):  # (ValueError, as every refusal of recover's)
        raise ValueError(f"{src}: no such file") from None
    check_paths(src, dst)  # before "exists", which must not invite overwriting the source
    if dst.exists() and not overwrite:
        raise ValueError(f"{dst} exists; {exists_hint}")
    summary = summary_records(src) or []
    schemas = {r.id: r for r in summary if isinstance(r, Schema)}
    channels = {r.id: r for r in summary if isinstance(r, Channel)}
    with StagedFile(dst, what="output", make_parents=False) as staged:
        copy = _copy(first, staged.path, dst.name, schemas, channels)
        passes = 1
        if copy.late_channels:
            copy = _copy(RecordScanner(src, resync=True), staged.path, dst.name, copy.schemas, copy.channels)
            passes = 2
        if copy.messages == 0 and copy.scanner.chunks == 0:
            # Nothing of the run survived (a file cut inside its first chunk: only the header and the run
            # record): an empty copy would only look like a recovery. Leaving the block removes the staged file.
            damage = f" ({copy.scanner.damage})" if copy.scanner.damage else ""
            raise ValueError(f"{src}: nothing to recover: no intact chunk and no message{damage}; nothing written")
        staged.commit()
    scanner = copy.scanner
    return RecoveryReport(
        source=src, destination=dst, messages=copy.messages, chunks=scanner.chunks,
        complete_source=scanner.complete, damage=scanner.damage, last_log_time_ns=copy.last,
        skipped=tuple(scanner.skipped), passes=passes,
    )


def check_paths(src: Path, dst: Path) -> None:
    """ValueError if ``dst`` is ``src`` (hard links and symlinks too) or a directory. (The source's
    own checks are the reader's, :class:`runlog.reader.RecordScanner`; whether ``dst`` exists is
    :func:`recover`'s question, asked after this one.)"""
    if same_file(src, dst):
        raise ValueError(f"{dst} is the source file: refusing to write the recovered file over its source; "
                         "choose another output")
    if dst.is_dir():
        raise ValueError(f"{dst} is a directory: choose an output file")


@dataclass
class _Copy:
    """One pass of :func:`_copy`: what it wrote, and every schema and channel it met (by id)."""

    scanner: RecordScanner
    schemas: dict[int, Schema]
    channels: dict[int, Channel]
    messages: int = 0
    last: int | None = None
    unrouted: set[int] = field(default_factory=set)  # channel ids of messages met before their channel

    @property
    def late_channels(self) -> bool:
        """Messages were left out for a channel (with its schema) that the pass met only after them."""
        return any(c in self.channels and self.channels[c].schema_id in self.schemas for c in self.unrouted)


def _copy(scanner: RecordScanner, tmp: Path, name: str, schemas: dict[int, Schema],
          channels: dict[int, Channel]) -> _Copy:
    """Write every intact record ``scanner`` reads (a resynchronising one, not yet read) to ``tmp``
    (rosbag2 record listing ``name``), with ``schemas`` and ``channels`` registered before any
    message and the others as they come."""
    copy = _Copy(scanner, dict(schemas), dict(channels))
    topics: dict[int, str] = {}  # source channel id -> topic registered in the output
    writer: RunWriter | None = None
    header: Header | None = None

    def register(channel: Channel) -> None:
        schema = copy.schemas.get(channel.schema_id)
        if schema is None or writer is None:
            return  # a channel without schema cannot be decoded by anyone; mcap readers reject it
        writer.add_channel(channel.topic, schema.name, definition=(schema.encoding, schema.data.decode()),
                           channel_metadata=channel.metadata)
        topics[channel.id] = channel.topic

    try:
        for record in copy.scanner:
            if isinstance(record, Header):
                header = record
                continue
            if isinstance(record, Metadata) and record.name == ROSBAG2_RECORD:
                continue  # rewritten with the recovered counts on close
            if writer is None:
                # The run record comes right after the header; open the output at the first record
                # after it, with the source's own library string, and register the known channels.
                run_record = record.metadata if isinstance(record, Metadata) and record.name == RUN_RECORD else None
                writer = RunWriter(
                    tmp,
                    decode_metadata(run_record) if run_record is not None else None,
                    library=header.library if header is not None else None,
                    file_name=name,
                )
                for channel in channels.values():
                    register(channel)
                if run_record is not None:
                    continue
            if isinstance(record, Metadata):
                writer.add_metadata_record(record.name, record.metadata)
            elif isinstance(record, Schema):
                copy.schemas.setdefault(record.id, record)
            elif isinstance(record, Channel):
                copy.channels.setdefault(record.id, record)
                if record.id not in topics:
                    register(record)
            elif isinstance(record, Message):
                topic = topics.get(record.channel_id)
                if topic is None:
                    copy.unrouted.add(record.channel_id)
                    continue
                writer.write(topic, record.data, record.log_time, record.publish_time)
                copy.messages += 1
                copy.last = record.log_time if copy.last is None else max(copy.last, record.log_time)
        if writer is None:
            writer = RunWriter(tmp, None, library=header.library if header is not None else None, file_name=name)
        scanner = copy.scanner
        writer.add_metadata_record(RECOVERY_RECORD, encode_metadata({
            "source": scanner.path.name,
            "complete_source": scanner.complete,
            "damage": scanner.damage,
            "messages": copy.messages,
            "chunks": scanner.chunks,
            "last_log_time_ns": copy.last,
            "skipped": [span.to_dict() for span in scanner.skipped],
        }))
    finally:
        if writer is not None:
            writer.close()
    return copy
