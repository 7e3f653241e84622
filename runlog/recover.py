"""Rewrite a damaged run file (a killed recorder's, or one with damaged chunks) as a complete, indexed one.

A recorder killed mid-run leaves a file with no summary and no footer, perhaps ending in
half a chunk; a disk or a copy may damage bytes anywhere. :func:`recover` reads every intact
record, also those after damage (:class:`runlog.reader.RecordScanner` with ``resync=True``:
a damaged chunk is skipped and reading goes on at the next intact one), and writes them to a
new file with the same header profile and library, the same schemas (name, encoding, text)
and channels (topic, encoding, metadata), the same metadata records, and every message with
its original log time, publish time and payload. The source is never modified.

Schemas and channels are collected in a first pass over the whole source and registered
before any message: the writer puts a channel's record in the chunk open when it was
registered (and in the summary), so with that chunk damaged the later messages of the
channel would otherwise have no channel to go to.

Written afresh:

* the ``rosbag2`` record, with the recovered counts (rosbag2 writes it on close, so a killed
  recorder never wrote one);
* a ``birotor_recovery`` record (:data:`runlog.reader.RECOVERY_RECORD`; values JSON-encoded like
  ``birotor_run``'s): ``source`` (file name), ``complete_source``, ``damage`` (the scanner's
  message: every skipped span and what ended the read; null for an intact source),
  ``messages`` and ``chunks`` kept, ``last_log_time_ns``, ``skipped`` (byte spans cut out, with
  the bounds of the message times lost). :func:`runlog.reader.read_run` reports it. MCAP allows
  metadata records of any name; rosbag2 and ``rosbags`` read only the ``rosbag2`` one.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

from mcap.records import Channel, Header, Message, Metadata, Schema

from runlog.reader import RECOVERY_RECORD, RecordScanner, SkippedSpan
from runlog.writer import ROSBAG2_RECORD, RUN_RECORD, RunWriter, decode_metadata, encode_metadata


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


def recover(src: str | Path, dst: str | Path, overwrite: bool = False) -> RecoveryReport:
    """Copy every intact message of ``src`` into a complete MCAP file ``dst``."""
    src, dst = Path(src), Path(dst)
    if src.resolve() == dst.resolve():
        raise ValueError(f"refusing to write the recovered file over its source {src}")
    if dst.exists() and not overwrite:
        raise ValueError(f"{dst} exists; choose another output or allow overwriting")
    schemas, source_channels = _schemas_and_channels(src)  # raises ValueError if src is not MCAP
    scanner = RecordScanner(src, resync=True)
    topics: dict[int, str] = {}  # source channel id -> topic registered in the output
    writer: RunWriter | None = None
    header: Header | None = None
    messages = 0
    last: int | None = None
    tmp = dst.with_name(dst.name + ".part")

    def register(channel: Channel) -> None:
        schema = schemas.get(channel.schema_id)
        if schema is None or writer is None:
            return  # a channel without schema cannot be decoded by anyone; mcap readers reject it
        writer.add_channel(channel.topic, schema.name, definition=(schema.encoding, schema.data.decode()),
                           channel_metadata=channel.metadata)
        topics[channel.id] = channel.topic

    try:
        for record in scanner:
            if isinstance(record, Header):
                header = record
                continue
            if isinstance(record, Metadata) and record.name == ROSBAG2_RECORD:
                continue  # rewritten with the recovered counts on close
            if writer is None:
                # The run record comes right after the header; open the output at the first record
                # after it, with the source's own library string, and register every channel.
                run_record = record.metadata if isinstance(record, Metadata) and record.name == RUN_RECORD else None
                writer = RunWriter(
                    tmp,
                    decode_metadata(run_record) if run_record is not None else None,
                    library=header.library if header is not None else None,
                    file_name=dst.name,
                )
                for channel in source_channels.values():
                    register(channel)
                if run_record is not None:
                    continue
            if isinstance(record, Metadata):
                writer.add_metadata_record(record.name, record.metadata)
            elif isinstance(record, Schema):
                schemas.setdefault(record.id, record)
            elif isinstance(record, Channel):
                if record.id not in topics:  # only if the first pass missed it (a file still growing)
                    register(record)
            elif isinstance(record, Message):
                topic = topics.get(record.channel_id)
                if topic is None:
                    continue
                writer.write(topic, record.data, record.log_time, record.publish_time)
                messages += 1
                last = record.log_time if last is None else max(last, record.log_time)
        if writer is None:
            writer = RunWriter(tmp, None, library=header.library if header is not None else None, file_name=dst.name)
        writer.add_metadata_record(RECOVERY_RECORD, encode_metadata({
            "source": src.name,
            "complete_source": scanner.complete,
            "damage": scanner.damage,
            "messages": messages,
            "chunks": scanner.chunks,
            "last_log_time_ns": last,
            "skipped": [span.to_dict() for span in scanner.skipped],
        }))
        writer.close()
        tmp.replace(dst)
    except BaseException:
        if writer is not None:
            writer.close()
        tmp.unlink(missing_ok=True)
        raise
    return RecoveryReport(
        source=src, destination=dst, messages=messages, chunks=scanner.chunks,
        complete_source=scanner.complete, damage=scanner.damage, last_log_time_ns=last,
        skipped=tuple(scanner.skipped),
    )


def _schemas_and_channels(src: Path) -> tuple[dict[int, Schema], dict[int, Channel]]:
    """Every schema and channel record readable anywhere in ``src`` (intact chunks and summary), by id."""
    schemas: dict[int, Schema] = {}
    channels: dict[int, Channel] = {}
    for record in RecordScanner(src, resync=True):
        if isinstance(record, Schema):
            schemas.setdefault(record.id, record)
        elif isinstance(record, Channel):
            channels.setdefault(record.id, record)
    return schemas, channels
