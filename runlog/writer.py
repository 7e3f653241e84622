"""Write a run file: an MCAP file a rosbag2 reader, ``mcap_ros2`` and ``rosbags`` all accept.

Layout (INTERFACES.md "Run files"), as rosbag2's MCAP storage plugin (Jazzy) writes it:

* header profile ``ros2``; library ``birotor <version>; mcap <version>``;
* one schema per message type, encoding ``ros2msg``, holding the full concatenated
  definition (:mod:`runlog.schemas`);
* one channel per topic, message encoding ``cdr``, channel metadata ``offered_qos_profiles``
  (the YAML list rosbag2 writes, version-9 spelling) and ``topic_type_hash``;
* a metadata record ``birotor_run`` with our run description (every value JSON-encoded),
  written **first**, right after the header, so that a truncated file still has it;
* a metadata record ``rosbag2`` (key ``serialized_metadata``: the YAML of rosbag2's
  ``BagMetadata``, version 9), written on close like rosbag2 does, with the final counts.

Messages are CDR bytes already serialized; ``log_time`` and ``publish_time`` are sim time in
integer nanoseconds.

Writing in place of a file (:class:`StagedFile`): ``birotor rollout``, ``birotor cases`` (in process;
``--via fly`` records as ``birotor fly`` does) and ``birotor recover`` write into a directory of
their own made beside the destination and rename
the finished file onto it, so that a failure never leaves half a file or eats an old one, and the
temporary name can be no other file (a ``RUN.mcap.part`` that ``birotor recover`` is reading, or
one a killed ``birotor fly`` left). :func:`prepare_output` and :func:`refuse_inputs` are the checks
those commands and ``birotor fly`` make before any work. A file written where it is named, not
renamed onto it (the recorder's, ``birotor fly``'s ``RUN.mcap.part``), is created exclusively
(:func:`create_exclusive`), and one that already holds a run is never replaced (:func:`existing_run`).

Crash safety: the Python mcap writer keeps the open chunk in memory until it reaches its
size (1 MiB by default: many seconds of a run). We close the current chunk and flush the file
before a message that would make the chunk span ``flush_interval_ns`` of log time or more, so
a SIGKILL loses at most that much sim time (plus the message being written). The writer's
memory stays flat: a chunk is at most one interval of messages; per closed chunk only its
index entry (about 0.6 kB, i.e. ~2 MB per hour of sim time) is kept for the summary.
"""

from __future__ import annotations

import json
import os
import tempfile
from collections.abc import Iterable, Mapping
from importlib.metadata import PackageNotFoundError, version
from pathlib import Path
from typing import Any

import numpy as np
import yaml
from mcap.writer import CompressionType, Writer

from runlog.schemas import message_definition, type_hash

PROFILE = "ros2"
RUN_RECORD = "birotor_run"
ROSBAG2_RECORD = "rosbag2"
ROSBAG2_VERSION = 9
ROS_DISTRO = "jazzy"

# rmw's RMW_DURATION_INFINITE as rosbag2 writes it.
_INFINITE = {"sec": 9223372036, "nsec": 854775807}


def qos_profile(
    depth: int = 10, reliability: str = "reliable", durability: str = "volatile", history: str = "keep_last"
) -> dict[str, Any]:
    """One offered QoS profile in rosbag2's version-9 YAML spelling."""
    return {
        "history": history,
        "depth": int(depth),
        "reliability": reliability,
        "durability": durability,
        "deadline": dict(_INFINITE),
        "lifespan": dict(_INFINITE),
        "liveliness": "automatic",
        "liveliness_lease_duration": dict(_INFINITE),
        "avoid_ros_namespace_conventions": False,
    }


def offered_qos(profile: Any) -> dict[str, Any]:
    """An rclpy ``QoSProfile`` (a publisher's, from ``get_publishers_info_by_topic``) in rosbag2's
    spelling. Duck-typed, so this module needs no rclpy: enums by their lower-case names
    (``RELIABLE`` -> ``reliable``), durations as {sec, nsec}; a profile's unset values (duration
    0, liveliness ``SYSTEM_DEFAULT``) as the middleware resolves them: infinite, ``automatic``."""

    def duration(d: Any) -> dict[str, int]:
        ns = int(d.nanoseconds)
        if ns == 0:
            return dict(_INFINITE)
        sec, nsec = divmod(ns, 1_000_000_000)
        return {"sec": sec, "nsec": nsec}

    liveliness = profile.liveliness.name.lower()

    out = qos_profile(depth=profile.depth, reliability=profile.reliability.name.lower(),
                      durability=profile.durability.name.lower(), history=profile.history.name.lower())
    out.update(deadline=duration(profile.deadline), lifespan=duration(profile.lifespan),
               liveliness="automatic" if liveliness == "system_default" else liveliness,
               liveliness_lease_duration=duration(profile.liveliness_lease_duration))
    return out


# What the graph's writers of recorded topics offer (birotor.ros_util.RECORDED: reliable, volatile,
# keep-last 1000) as discovery reports it to a recorder, and so as rosbag2 records it: history and
# depth are not part of a writer's discovery data ("unknown", 0). An in-process rollout records its
# topics with it too, so that its file says what a flight's says.
GRAPH_WRITER_QOS = qos_profile(depth=0, history="unknown")


def software_version() -> str:
    try:
        return version("birotor")
    except PackageNotFoundError:  # a source tree without installation
        return "0.1.0+src"


def library_string() -> str:
    try:
        mcap_version = version("mcap")
    except PackageNotFoundError:
        mcap_version = "?"
    return f"birotor {software_version()}; mcap {mcap_version}"


def encode_metadata(metadata: Mapping[str, Any]) -> dict[str, str]:
    """Run description -> MCAP metadata map: every value JSON-encoded (keys must be strings)."""
    out: dict[str, str] = {}
    for key, value in metadata.items():
        if not isinstance(key, str):
            raise ValueError(f"run metadata keys must be strings, got {key!r}")
        try:
            out[key] = json.dumps(value, sort_keys=True, allow_nan=False)
        except (TypeError, ValueError) as exc:
            raise ValueError(f"run metadata {key!r} is not JSON-serializable: {exc}") from exc
    return out


def decode_metadata(record: Mapping[str, str]) -> dict[str, Any]:
    """Inverse of :func:`encode_metadata`; a value that is not JSON is kept as its string."""
    out: dict[str, Any] = {}
    for key, value in record.items():
        try:
            out[key] = json.loads(value)
        except ValueError:
            out[key] = value
    return out


_COMPRESSION = {"zstd": CompressionType.ZSTD, "lz4": CompressionType.LZ4, "none": CompressionType.NONE}


class RunWriter:
    """Writes one run file. Use as a context manager, or call :meth:`close`.

    ``metadata`` is the run description (:func:`runlog.metadata.run_metadata` builds the
    standard one); ``None`` writes no ``birotor_run`` record (used by :func:`runlog.recover.recover`
    when the source had none). Leaving the ``with`` block on an exception still closes the
    file properly: what was written stays readable.
    """

    def __init__(
        self,
        path: str | Path,
        metadata: Mapping[str, Any] | None,
        flush_interval_ns: int = 1_000_000_000,
        compression: str = "zstd",
        chunk_size: int = 1024 * 1024,
        library: str | None = None,
        file_name: str | None = None,
    ) -> None:
        if not isinstance(flush_interval_ns, int) or flush_interval_ns <= 0:
            raise ValueError(f"flush_interval_ns must be a positive integer, got {flush_interval_ns!r}")
        if compression not in _COMPRESSION:
            raise ValueError(f"compression must be one of {sorted(_COMPRESSION)}, got {compression!r}")
        encoded = encode_metadata(metadata) if metadata is not None else None  # fail before creating the file
        self.path = Path(path)
        # The name the rosbag2 record lists (recover writes to a temporary name first).
        self.file_name = file_name or self.path.name
        self.flush_interval_ns = flush_interval_ns
        self._file = open(self.path, "wb")
        self._writer = Writer(self._file, chunk_size=chunk_size, compression=_COMPRESSION[compression])
        self._writer.start(profile=PROFILE, library=library or library_string())
        if encoded is not None:
            self._writer.add_metadata(RUN_RECORD, encoded)
        self._file.flush()
        self._schemas: dict[str, int] = {}
        self._channels: dict[str, int] = {}
        self._topic_info: dict[str, dict[str, Any]] = {}
        self._sequence: dict[int, int] = {}
        self._counts: dict[str, int] = {}
        self._chunk_span: tuple[int | None, int | None] = (None, None)  # log times in the open chunk
        self._first_ns: int | None = None
        self._last_ns: int | None = None
        self._closed = False
        self.messages_written = 0

    # --- set-up ---------------------------------------------------------------------------
    def add_channel(
        self,
        topic: str,
        msgtype: str,
        qos_profiles: list[dict[str, Any]] | None = None,
        *,
        definition: tuple[str, str] | None = None,
        channel_metadata: Mapping[str, str] | None = None,
    ) -> int:
        """Register ``topic`` of type ``msgtype`` (``pkg/msg/Type``); returns the channel id.

        ``definition`` = (encoding, text) overrides the installed ``.msg`` definition and
        ``channel_metadata`` the generated channel metadata (both used by ``recover`` to copy a
        file's own). Registering the same topic twice with the same type returns the same id.
        """
        self._check_open()
        if not topic.startswith("/"):
            raise ValueError(f"topic must be an absolute name, got {topic!r}")
        if topic in self._channels:
            if self._topic_info[topic]["type"] != msgtype:
                raise ValueError(f"topic {topic} already registered with type {self._topic_info[topic]['type']}")
            return self._channels[topic]
        if msgtype not in self._schemas:
            encoding, text = definition if definition is not None else ("ros2msg", message_definition(msgtype))
            self._schemas[msgtype] = self._writer.register_schema(msgtype, encoding, text.encode())
        profiles = qos_profiles if qos_profiles is not None else [qos_profile()]
        if channel_metadata is None:
            channel_metadata = {
                "offered_qos_profiles": yaml.safe_dump(profiles, sort_keys=False) if profiles else "",
                "topic_type_hash": type_hash(msgtype),
            }
        channel_id = self._writer.register_channel(topic, "cdr", self._schemas[msgtype], dict(channel_metadata))
        self._channels[topic] = channel_id
        self._sequence[channel_id] = 0
        self._counts[topic] = 0
        qos_text = channel_metadata.get("offered_qos_profiles", "")
        self._topic_info[topic] = {
            "type": msgtype,
            "qos": (yaml.safe_load(qos_text) or []) if qos_text else [],
            "hash": channel_metadata.get("topic_type_hash", ""),
        }
        return channel_id

    def add_metadata_record(self, name: str, data: Mapping[str, str]) -> None:
        """Write a further metadata record (string map) now."""
        self._check_open()
        self._writer.add_metadata(name, dict(data))

    # --- messages -------------------------------------------------------------------------
    def write(self, topic: str, data: bytes, log_time_ns: int, publish_time_ns: int | None = None) -> None:
        """Append one CDR-serialized message of ``topic`` at sim time ``log_time_ns``."""
        self._check_open()
        channel_id = self._channels.get(topic)
        if channel_id is None:
            known = sorted(self._channels)
            raise ValueError(f"topic {topic!r} has no channel; add_channel() it first (known: {known})")
        log_time_ns = _time_ns(log_time_ns, "log_time_ns")
        publish_time_ns = log_time_ns if publish_time_ns is None else _time_ns(publish_time_ns, "publish_time_ns")
        lo, hi = self._chunk_span
        if lo is None or hi is None:
            self._chunk_span = (log_time_ns, log_time_ns)
        elif max(hi, log_time_ns) - min(lo, log_time_ns) >= self.flush_interval_ns:
            # Close the chunk holding the last interval before starting the next one. Its span, not
            # its first message, decides: a late message stamped before the chunk's start (e.g. a
            # /diagnostics report from before a restart of sim time) would otherwise stretch it.
            self._writer.flush()
            self._chunk_span = (log_time_ns, log_time_ns)
        else:
            self._chunk_span = (min(lo, log_time_ns), max(hi, log_time_ns))
        self._writer.add_message(
            channel_id, log_time=log_time_ns, data=bytes(data), publish_time=publish_time_ns,
            sequence=self._sequence[channel_id],
        )
        self._sequence[channel_id] += 1
        self._counts[topic] += 1
        self.messages_written += 1
        self._first_ns = log_time_ns if self._first_ns is None else min(self._first_ns, log_time_ns)
        self._last_ns = log_time_ns if self._last_ns is None else max(self._last_ns, log_time_ns)

    def flush(self) -> None:
        """Close the current chunk and flush the file (what is written survives a crash)."""
        self._check_open()
        self._writer.flush()
        self._chunk_span = (None, None)

    # --- closing --------------------------------------------------------------------------
    def rosbag2_metadata(self) -> dict[str, Any]:
        """rosbag2's ``BagMetadata`` (version 9) for what has been written so far."""
        start = self._first_ns or 0
        duration = (self._last_ns - self._first_ns) if self._first_ns is not None and self._last_ns is not None else 0
        return {
            "version": ROSBAG2_VERSION,
            "storage_identifier": "mcap",
            "duration": {"nanoseconds": duration},
            "starting_time": {"nanoseconds_since_epoch": start},
            "message_count": self.messages_written,
            "topics_with_message_count": [
                {
                    "topic_metadata": {
                        "name": topic,
                        "type": info["type"],
                        "serialization_format": "cdr",
                        "offered_qos_profiles": info["qos"],
                        "type_description_hash": info["hash"],
                    },
                    "message_count": self._counts[topic],
                }
                for topic, info in self._topic_info.items()
            ],
            "compression_format": "",
            "compression_mode": "",
            "relative_file_paths": [self.file_name],
            "files": [
                {
                    "path": self.file_name,
                    "starting_time": {"nanoseconds_since_epoch": start},
                    "duration": {"nanoseconds": duration},
                    "message_count": self.messages_written,
                }
            ],
            "custom_data": {},
            "ros_distro": ROS_DISTRO,
        }

    def close(self) -> None:
        """Write the ``rosbag2`` record and the summary, and close the file. Idempotent."""
        if self._closed:
            return
        self._closed = True
        try:
            serialized = yaml.safe_dump(self.rosbag2_metadata(), sort_keys=False)
            self._writer.add_metadata(ROSBAG2_RECORD, {"serialized_metadata": serialized})
            self._writer.finish()
        finally:
            self._file.close()

    @property
    def closed(self) -> bool:
        return self._closed

    @property
    def topics(self) -> dict[str, str]:
        return {t: info["type"] for t, info in self._topic_info.items()}

    def __enter__(self) -> RunWriter:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def _check_open(self) -> None:
        if self._closed:
            raise ValueError(f"run file {self.path} is already closed")


# --- writing in place of a file ---------------------------------------------------------------
def same_file(a: str | Path, b: str | Path) -> bool:
    """Whether ``a`` and ``b`` name one file: the same inode when both exist (hard links and
    symlinks too), else the same resolved path."""
    a, b = Path(a), Path(b)
    try:
        return os.path.samefile(a, b)
    except OSError:  # one of them does not exist (or cannot be looked at)
        return a.resolve() == b.resolve()


def refuse_inputs(out: str | Path, inputs: Iterable[tuple[str, str | Path]], what: str = "--out") -> None:
    """ValueError if ``out`` is one of ``inputs`` (pairs of a description and a path, e.g.
    ``("--gains", path)``): writing the run would replace a file the run was made from."""
    for name, path in inputs:
        if same_file(out, path):
            raise ValueError(f"{what} {out} is the {name} file {path}: writing the run there would "
                             f"replace it; choose another {what}")


def cannot_write(out: str | Path, exc: OSError | None = None, what: str = "--out") -> str:
    """The one-line reason ``out`` cannot be written (``exc`` from creating something beside it;
    None: its directory is missing or no directory), naming ``out`` itself rather than whatever
    temporary name was tried."""
    parent = Path(out).parent
    # Asked of the directory, not read off the error: mkdtemp in /proc fails with ENOENT too.
    if not os.path.lexists(parent):
        return f"cannot write {what} {out}: its directory {parent} does not exist"
    if not parent.is_dir():
        return f"cannot write {what} {out}: its directory {parent} is not a directory"
    reason = f" ({exc.strerror or exc})" if exc is not None else ""
    return f"cannot write {what} {out}: cannot create a file in {parent}{reason}"


def prepare_output(out: str | Path, what: str = "--out", make_parents: bool = True) -> Path:
    """Check, before any work, that a run file can go to ``out``: not a directory, and its directory
    there (created with ``make_parents``, as ``birotor rollout`` and ``birotor fly`` always have);
    ValueError naming ``out`` otherwise. Returns ``out`` as a Path."""
    out = Path(out)
    if out.is_dir():
        raise ValueError(f"{what} {out} is a directory")
    if make_parents:
        try:
            out.parent.mkdir(parents=True, exist_ok=True)
        except OSError as exc:
            raise ValueError(cannot_write(out, exc, what)) from None
    elif not out.parent.is_dir():
        raise ValueError(cannot_write(out, what=what))  # (no such directory, or not one)
    # Whether the directory is writable is not asked (access() misjudges some file systems): the
    # caller creates its file there next, before any work (StagedFile, birotor fly's claim), and
    # that says so for certain, with cannot_write's message.
    return out


def existing_run(path: str | Path) -> bool:
    """Whether ``path`` holds a run that writing there would replace: a regular file with anything
    in it. (Not an empty file, such as the ``RUN.mcap.part`` ``birotor fly`` creates for its
    recorder, nor something that is no regular file, e.g. /dev/null.)"""
    path = Path(path)
    return path.is_file() and path.stat().st_size > 0


def create_exclusive(path: str | Path, mode: int = 0o666) -> bool:
    """Create ``path`` empty, exclusively (``O_CREAT | O_EXCL``; ``mode`` before the umask): True if
    this call created it, False if something was there already (nothing of it is touched); any
    other OSError (no such directory, no permission) is raised."""
    try:
        os.close(os.open(path, os.O_CREAT | os.O_EXCL | os.O_WRONLY, mode))
    except FileExistsError:
        return False
    return True


class StagedFile:
    """A file written under a temporary name and renamed onto ``destination`` once complete.

    The temporary name is ``destination``'s own name inside a fresh directory made beside it
    (``tempfile.mkdtemp``): it can be no existing file, so nothing that is there (an input, the
    ``RUN.mcap.part`` of a cut-short flight) is ever opened for writing or deleted, and a file
    written there keeps its name, which :class:`RunWriter` lists in the ``rosbag2`` record. The
    directory is on the destination's file system, so the rename is atomic; it is made when the
    object is (use it before the work, as the check that the output can be written), and is
    removed with whatever is left in it by :meth:`close` (or leaving the ``with`` block) unless
    :meth:`commit` moved the file onto ``destination``. The file gets the usual permissions
    (``umask``); the directory's are only its own.
    """

    def __init__(self, destination: str | Path, what: str = "--out", make_parents: bool = True) -> None:
        self.destination = prepare_output(destination, what, make_parents)
        try:
            # A short prefix of the name: a long one must not push the directory's name past NAME_MAX.
            self._dir = Path(tempfile.mkdtemp(prefix=f".{self.destination.name[:64]}.", suffix=".tmp",
                                              dir=self.destination.parent))
        except OSError as exc:
            raise ValueError(cannot_write(self.destination, exc, what)) from None
        self.path = self._dir / self.destination.name

    def commit(self) -> None:
        """Move the written file onto the destination (atomically replacing a file there)."""
        os.replace(self.path, self.destination)
        self.close()

    def close(self) -> None:
        """Remove the temporary directory and what is still in it (the file, unless committed)."""
        self.path.unlink(missing_ok=True)
        try:
            self._dir.rmdir()
        except FileNotFoundError:
            pass

    def __enter__(self) -> StagedFile:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


def _time_ns(value: object, what: str) -> int:
    # Integers only: sim time is k * dt_ns, never a float that could drift.
    if isinstance(value, (bool, np.bool_)) or not isinstance(value, (int, np.integer)):
        raise ValueError(f"{what} must be integer nanoseconds, got {value!r}")
    out = int(value)
    if out < 0:
        raise ValueError(f"{what} must be >= 0, got {out}")
    return out
