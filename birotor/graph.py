"""Process supervision for the ROS 2 graph (``birotor fly``, ``birotor bench loop``, the tests).

No ``rclpy`` here: nodes run in their own processes (``python -m birotor.cli node KIND``) with
their parameters in a ``ros__parameters`` YAML file each, on an isolated DDS domain:
:func:`graph_env` sets ``ROS_DOMAIN_ID`` and limits discovery to this host unless asked
otherwise (``ROS_AUTOMATIC_DISCOVERY_RANGE`` = ``LOCALHOST`` / ``SUBNET``), and points Fast DDS
at ``config/fastdds_profile.xml`` (reliable writers' NACK suppression and heartbeat: its comment
says why) unless the environment names a profiles file of its own.

:class:`Graph` never leaves a process behind: stopping is SIGINT, then SIGTERM, then SIGKILL
after timeouts; it is a context manager (an exception or Ctrl-C in the caller stops every
node); and every child gets ``PR_SET_PDEATHSIG`` = SIGTERM, so even a SIGKILLed supervisor
takes its nodes with it.

A node that is killed (SIGKILL, a crash) cannot remove its Fast DDS shared-memory segment
(``/dev/shm/fastrtps_<16 characters>``, about 0.5 MB, with its ``_el`` lock file). Nothing
else removes it either, so on a machine that runs the fault tests again and again RAM fills
with them (54 such segments, 30 MB, after a day of development here). :meth:`Graph.close`
therefore removes *zombie* segments: those whose lock file nobody holds any more
(:func:`clean_zombie_shm`, the criterion of Fast DDS's own ``fastdds shm clean``).
"""

from __future__ import annotations

import ctypes
import fcntl
import os
import random
import re
import signal
import socket
import subprocess
import sys
import time
from collections.abc import Collection, Mapping, Sequence
from pathlib import Path
from typing import Any

import yaml

from sim_node.lockstep import rss_mb as rss_mb  # re-exported: the supervisor samples its nodes with it

# Fast DDS / RTPS well-known ports (PB 7400, DG 250, PG 2, d1 10, d3 11): participant p of
# domain d listens for discovery unicast on 7410 + 250 d + 2 p and user traffic on 7411 + ...
_PB, _DG, _PG = 7400, 250, 2
MAX_DOMAIN_ID = 101  # the range ROS 2 recommends on Linux (ephemeral ports above)

SHM_DIR = Path("/dev/shm")
DDS_PROFILE = Path(__file__).with_name("config") / "fastdds_profile.xml"  # graph_env: Fast DDS writer timings
_SEGMENT_LOCK = re.compile(r"^fastrtps_[0-9a-z]{16}_el$")
# Domains chosen by free_domain_id in the last DOMAIN_CLAIM_S seconds, one file each (claim_domain).
DOMAIN_CLAIMS = Path(os.environ.get("TMPDIR", "/tmp")) / "birotor-domain-claims"
DOMAIN_CLAIM_S = 15.0
ZOMBIE_MIN_AGE_S = 5.0  # a lock file younger than this may belong to a participant still starting up


def clean_zombie_shm(directory: Path = SHM_DIR, min_age_s: float = ZOMBIE_MIN_AGE_S,
                     only: Collection[str] | None = None) -> int:
    """Remove the Fast DDS shared-memory segments of dead processes; returns how many.

    A live participant holds a lock (``flock``) on its segment's ``_el`` file as long as it
    runs; the kernel drops the lock when the process dies, however it dies. A segment whose
    lock file can be locked here, and is older than ``min_age_s`` (Fast DDS creates the file
    and then locks it), is a zombie: the segment and its lock file are removed while the
    lock is held. Port files (``fastrtps_port<N>``, one set per domain and participant index,
    reused by the next graph on that domain) are left to Fast DDS. Never raises: a file that
    vanishes or cannot be opened is skipped. ``only``: look at these lock files' names alone.
    """
    try:
        names = os.listdir(directory)
    except OSError:
        return 0
    now = time.time()
    removed = 0
    for name in names:
        if not _SEGMENT_LOCK.match(name) or (only is not None and name not in only):
            continue
        lock_path = Path(directory) / name
        try:
            with open(lock_path, "rb") as lock:
                if now - os.fstat(lock.fileno()).st_mtime < min_age_s:
                    continue
                try:
                    fcntl.flock(lock, fcntl.LOCK_EX | fcntl.LOCK_NB)
                except OSError:  # held: its participant is alive
                    continue
                (Path(directory) / name[: -len("_el")]).unlink(missing_ok=True)
                lock_path.unlink(missing_ok=True)
                removed += 1
        except OSError:
            continue
    return removed


def domain_ports_free(domain_id: int, participants: int = 6) -> bool:
    """True if nobody on this host uses the first ``participants`` participant ports of the domain."""
    for p in range(participants):
        for offset in (10, 11):
            port = _PB + _DG * domain_id + _PG * p + offset
            with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
                try:
                    s.bind(("0.0.0.0", port))
                except OSError:
                    return False
    return True


def claim_domain(domain_id: int, claims: Path | None = None, hold_s: float | None = None) -> bool:
    """Claim ``domain_id`` for ``hold_s`` seconds (default ``DOMAIN_CLAIM_S``; files in ``claims``, default
    ``DOMAIN_CLAIMS``) among the processes of this host that choose domains with :func:`free_domain_id`:
    False if another one claimed it less than ``hold_s`` ago. Between the port check and its nodes
    binding their ports (a second or more), a graph's domain looks free to everyone; the claim covers
    that window (a file created exclusively; an expired one is taken over). Where the claims folder
    cannot be written, every claim succeeds (ports alone)."""
    claims = DOMAIN_CLAIMS if claims is None else claims
    hold_s = DOMAIN_CLAIM_S if hold_s is None else hold_s
    path = claims / str(domain_id)
    try:
        claims.mkdir(mode=0o1777, parents=True, exist_ok=True)
        try:
            fd = os.open(path, os.O_CREAT | os.O_EXCL | os.O_WRONLY, 0o666)
        except FileExistsError:
            if time.time() - path.stat().st_mtime < hold_s:
                return False
            os.utime(path)  # expired: taken over (its owner's nodes hold their ports by now)
            return True
        os.close(fd)
    except OSError:
        return True
    return True


def free_domain_id(rng: random.Random | None = None, avoid: Sequence[int] = ()) -> int:
    """A random ROS_DOMAIN_ID in 1..101 that no DDS participant on this host is using, and that no
    other process on it chose in the last ``DOMAIN_CLAIM_S`` (:func:`claim_domain`)."""
    rng = rng or random.Random()
    candidates = [d for d in range(1, MAX_DOMAIN_ID + 1) if d not in avoid]
    rng.shuffle(candidates)
    fallback = None
    for d in candidates:
        if domain_ports_free(d):
            if claim_domain(d):
                return d
            fallback = d if fallback is None else fallback
    if fallback is not None:  # every free one claimed in the last seconds (a burst of graphs): ports alone
        return fallback
    raise OSError("no free ROS_DOMAIN_ID in 1..101 on this host")


def dds_env(env: Mapping[str, str]) -> dict[str, str]:
    """The Fast DDS settings of the graph's processes that ``env`` does not already choose (also
    the launch files', ``birotor_bringup.graph``): synchronous publication and the writer profile."""
    out: dict[str, str] = {}
    # Fast DDS's asynchronous publication (rmw_fastrtps's default here) hands every sample to a
    # background thread: one more thread wake per hop. Synchronous writes in the caller's thread
    # measured ~1.4x the lockstep rate: `birotor fly --duration 10` (sim + PD + mux + recorder, no
    # tail; 2026-12-12, this 2-core machine at load ~1-2): 869 / 904 / 904 against 608 / 611 / 679 steps/s.
    if "RMW_FASTRTPS_PUBLICATION_MODE" not in env:
        out["RMW_FASTRTPS_PUBLICATION_MODE"] = "SYNCHRONOUS"
    # Writer timings (the profile's comment says which and why); a profiles file the user names,
    # under either of Fast DDS's variable names, is theirs to keep.
    if not (env.get("FASTRTPS_DEFAULT_PROFILES_FILE") or env.get("FASTDDS_DEFAULT_PROFILES_FILE")):
        out["FASTRTPS_DEFAULT_PROFILES_FILE"] = str(DDS_PROFILE)
    return out


def graph_env(domain_id: int, network: bool = False, base: Mapping[str, str] | None = None) -> dict[str, str]:
    """Environment for the graph's processes: the domain, discovery range, ament prefix."""
    if not 0 <= domain_id <= 232:
        raise ValueError(f"ROS_DOMAIN_ID must be in 0..232, got {domain_id}")
    env = dict(os.environ if base is None else base)
    env["ROS_DOMAIN_ID"] = str(domain_id)
    env["ROS_AUTOMATIC_DISCOVERY_RANGE"] = "SUBNET" if network else "LOCALHOST"
    prefix = sys.prefix
    parts = [p for p in env.get("AMENT_PREFIX_PATH", "").split(os.pathsep) if p]
    if prefix not in parts:
        env["AMENT_PREFIX_PATH"] = os.pathsep.join([prefix, *parts])
    env.update(dds_env(env))
    env.setdefault("OMP_NUM_THREADS", "1")
    env["PYTHONUNBUFFERED"] = "1"
    return env


def ros_params_yaml(params: Mapping[str, Any]) -> str:
    """A parameters file (``ros__parameters`` layout) for whatever node loads it."""
    return yaml.safe_dump({"/**": {"ros__parameters": dict(params)}}, sort_keys=False)


def node_command(kind: str, name: str, params_file: Path, namespace: str | None = None) -> list[str]:
    """argv that runs node ``kind`` named ``name`` with its parameters file."""
    argv = [sys.executable, "-m", "birotor.cli", "node", kind, "--ros-args", "-r", f"__node:={name}"]
    if namespace is not None:
        argv += ["-r", f"__ns:={namespace}"]
    return [*argv, "--params-file", str(params_file)]


def _die_with_parent() -> None:
    try:
        libc = ctypes.CDLL("libc.so.6", use_errno=True)
        libc.prctl(1, signal.SIGTERM)  # PR_SET_PDEATHSIG
    except OSError:
        pass


class NodeFailed(RuntimeError):
    """A node of the graph exited when it should not have."""


def exit_description(code: int) -> str:
    """How a process ended, in words: "exited with code 1", "was killed by SIGKILL"."""
    if code < 0:
        try:
            name = signal.Signals(-code).name
        except ValueError:
            name = f"signal {-code}"
        return f"was killed by {name}"
    return f"exited with code {code}"


class Graph:
    """A set of node processes, their logs in ``workdir``; use as a context manager."""

    def __init__(self, env: Mapping[str, str], workdir: Path) -> None:
        self.env = dict(env)
        self.workdir = Path(workdir)
        self.workdir.mkdir(parents=True, exist_ok=True)
        self.procs: dict[str, subprocess.Popen[bytes]] = {}
        self._logs: dict[str, Any] = {}

    def params_file(self, name: str, params: Mapping[str, Any]) -> Path:
        path = self.workdir / f"{name}.yaml"
        path.write_text(ros_params_yaml(params))
        return path

    def start(self, name: str, argv: Sequence[str]) -> subprocess.Popen[bytes]:
        if name in self.procs:
            raise ValueError(f"a node named {name} is already running")
        log = open(self.workdir / f"{name}.log", "wb")
        self._logs[name] = log
        proc = subprocess.Popen(
            list(argv), env=self.env, stdin=subprocess.DEVNULL, stdout=log, stderr=subprocess.STDOUT,
            preexec_fn=_die_with_parent,
        )
        self.procs[name] = proc
        return proc

    def start_node(self, kind: str, name: str, params: Mapping[str, Any]) -> subprocess.Popen[bytes]:
        return self.start(name, node_command(kind, name, self.params_file(name, params)))

    def log(self, name: str, last: int = 2000) -> str:
        try:
            text = (self.workdir / f"{name}.log").read_text(errors="replace")
        except OSError:
            return ""
        return text[-last:]

    def exited(self) -> dict[str, int]:
        """Nodes that have exited, with their return codes."""
        return {n: p.returncode for n, p in self.procs.items() if p.poll() is not None}

    def wait(self, name: str, timeout: float, watch: Sequence[str] = ()) -> int | None:
        """Wait for ``name`` to exit (its code, or None on timeout); a node of ``watch`` exiting first
        raises :class:`NodeFailed` with its log."""
        deadline = time.monotonic() + timeout
        proc = self.procs[name]
        while time.monotonic() < deadline:
            rc = proc.poll()
            if rc is not None:
                return rc
            for other in watch:
                orc = self.procs[other].poll()
                if orc is not None:
                    log = self.log(other).rstrip()
                    raise NodeFailed(f"node {other} {exit_description(orc)}" + (
                        f"; the end of its log:\n{log}" if log else " (its log is empty)"))
            time.sleep(0.02)
        return None

    def stop(self, names: Sequence[str] | None = None, timeout: float = 5.0) -> dict[str, int]:
        """SIGINT, then SIGTERM, then SIGKILL: every process in ``names`` (default all) is gone after."""
        targets = [n for n in (names if names is not None else list(self.procs)) if n in self.procs]
        for sig, wait in ((signal.SIGINT, timeout), (signal.SIGTERM, 2.0), (signal.SIGKILL, 2.0)):
            alive = [n for n in targets if self.procs[n].poll() is None]
            if not alive:
                break
            for n in alive:
                try:
                    self.procs[n].send_signal(sig)
                except ProcessLookupError:
                    pass
            deadline = time.monotonic() + wait
            while time.monotonic() < deadline and any(self.procs[n].poll() is None for n in alive):
                time.sleep(0.02)
        codes = {}
        for n in targets:
            try:
                codes[n] = self.procs[n].wait(timeout=1.0)
            except subprocess.TimeoutExpired:
                codes[n] = -9
        return codes

    def close(self) -> None:
        self.stop()
        for log in self._logs.values():
            log.close()
        clean_zombie_shm()  # what killed nodes, this graph's or earlier ones, left in /dev/shm

    def __enter__(self) -> Graph:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


def recorded_statuses(path: str | Path, task: str = "sim", file_order: bool = False) -> list[dict[str, str]]:
    """Every status of one of the graph's nodes (``task``: ``sim`` or ``mux``; name
    ``<namespace>/<task>``, ``birotor/sim`` by default) recorded on /diagnostics in a run file,
    as key -> value maps; in log-time order, or in the file's order (``file_order``: after a
    sim restart log time goes backwards, and a log-time-ordered read interleaves the two runs)."""
    from mcap.reader import make_reader
    from mcap_ros2.decoder import DecoderFactory

    out: list[dict[str, str]] = []
    with open(path, "rb") as f:
        reader = make_reader(f, decoder_factories=[DecoderFactory()])
        for _schema, _channel, _message, msg in reader.iter_decoded_messages(
                topics=["/diagnostics"], log_time_order=not file_order):
            for status in msg.status:
                if status.name == task or status.name.endswith(f"/{task}"):
                    out.append({kv.key: kv.value for kv in status.values})
    return out


def sim_diagnostics(path: str | Path) -> list[dict[str, str]]:
    """Every sim status recorded on /diagnostics in a run file (:func:`recorded_statuses`)."""
    return recorded_statuses(path, "sim")
