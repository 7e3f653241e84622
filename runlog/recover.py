"""Rewrite a truncated run file as a complete, indexed one.

A recorder killed mid-run leaves a file with no summary and no footer, perhaps ending in
half a chunk. :func:`recover` reads every intact record (all complete chunks; see
:class:`runlog.reader.RecordScanner`) and writes them to a new file with the same header
profile and library, the same schemas (name, encoding, text) and channels (topic, encoding,
metadata), the same metadata records, and every message with its original log time,
publish time and payload. The ``rosbag2`` record is written afresh with the recovered counts
(rosbag2 writes it on close, so a killed recorder never wrote one). The source is never
modified.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

from mcap.records import Channel, Header, Message, Metadata, Schema

from runlog.reader import RecordScanner
from runlog.writer import ROSBAG2_RECORD, RUN_RECORD, RunWriter, decode_metadata


@dataclass(frozen=True)
class RecoveryReport:
    source: Path
    destination: Path
    messages: int
    chunks: int
    complete_source: bool
    damage: str | None
    last_log_time_ns: int | None


def recover(src: str | Path, dst: str | Path, overwrite: bool = False) -> RecoveryReport:
    """Copy every intact message of ``src`` into a complete MCAP file ``dst``."""
    src, dst = Path(src), Path(dst)
    if src.resolve() == dst.resolve():
        raise ValueError(f"refusing to write the recovered file over its source {src}")
    if dst.exists() and not overwrite:
        raise ValueError(f"{dst} exists; choose another output or allow overwriting")
    scanner = RecordScanner(src)  # raises ValueError if src is not MCAP
    schemas: dict[int, Schema] = {}
    topics: dict[int, str] = {}
    writer: RunWriter | None = None
    header: Header | None = None
    messages = 0
    last: int | None = None
    tmp = dst.with_name(dst.name + ".part")
    try:
        for record in scanner:
            if isinstance(record, Header):
                header = record
                continue
            if isinstance(record, Metadata) and record.name == ROSBAG2_RECORD:
                continue  # rewritten with the recovered counts on close
            if writer is None:
                # The run record comes right after the header; open the output at the first
                # record after it, with the source's own library string.
                run_record = record.metadata if isinstance(record, Metadata) and record.name == RUN_RECORD else None
                writer = RunWriter(
                    tmp,
                    decode_metadata(run_record) if run_record is not None else None,
                    library=header.library if header is not None else None,
                    file_name=dst.name,
                )
                if run_record is not None:
                    continue
            if isinstance(record, Metadata):
                writer.add_metadata_record(record.name, record.metadata)
            elif isinstance(record, Schema):
                schemas[record.id] = record
            elif isinstance(record, Channel):
                schema = schemas.get(record.schema_id)
                if schema is None:
                    continue  # a channel without schema cannot be decoded by anyone; mcap readers reject it
                writer.add_channel(
                    record.topic,
                    schema.name,
                    definition=(schema.encoding, schema.data.decode()),
                    channel_metadata=record.metadata,
                )
                topics[record.id] = record.topic
            elif isinstance(record, Message):
                topic = topics.get(record.channel_id)
                if topic is None:
                    continue
                writer.write(topic, record.data, record.log_time, record.publish_time)
                messages += 1
                last = record.log_time if last is None else max(last, record.log_time)
        if writer is None:
            writer = RunWriter(tmp, None, library=header.library if header is not None else None, file_name=dst.name)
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
    )
