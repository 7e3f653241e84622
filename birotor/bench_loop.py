"""``birotor bench loop``: the closed loop through the ROS 2 graph, beside its ceiling.

Three measurements in one run, each in separate processes on a fresh DDS domain (ping-pong and
lockstep ``--rounds`` times, interleaved, the best of each compared: on a shared machine a burst
of other load would otherwise decide the ratio):

1. **ping-pong**: the DDS round trip between two processes (``birotor node ping`` /
   ``pong``), served by the same :class:`birotor.ros_util.LeanExecutor` as the graph's nodes:
   the ceiling of any lockstep loop (one round trip per step at best);
2. **lockstep**: ``birotor fly`` (sim + PD + mux + recorder) for ``--lockstep-seconds`` of sim
   time: closed-loop steps/s as the sim measured them (first to last step), late steps, and
   the recorder's message counts against the sim's step count;
3. **realtime**: ``birotor fly --mode realtime`` for ``--seconds``: period jitter p50/p99
   (|period - dt|), missed steps, command latency p99 (state published -> answer received).

Resident memory (VmRSS, sampled every 0.1 s, peak) of every node in both flights. Targets:
lockstep >= 1000 steps/s and >= 40 % of the ping-pong rate; jitter p99 <= 2 ms, no missed
step; recorder counts = steps + 1; each node <= 150 MB.
"""

from __future__ import annotations

import argparse
import json
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

TARGET_STEPS_PER_S = 1000.0
TARGET_CEILING_FRACTION = 0.40
TARGET_JITTER_P99_MS = 2.0
TARGET_RSS_MB = 150.0


def configure(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--seconds", type=float, default=60.0, help="realtime flight, s (default %(default)s)")
    parser.add_argument("--lockstep-seconds", type=float, default=30.0,
                        help="sim seconds of the lockstep flight (default %(default)s)")
    parser.add_argument("--pings", type=int, default=5000, help="ping-pong round trips (default %(default)s)")
    parser.add_argument("--rounds", type=int, default=3,
                        help="ping-pong + lockstep pairs, interleaved; the best of each compared (default %(default)s)")
    parser.add_argument("--tail", action="store_true", help="the tailed vehicle")
    parser.add_argument("--skip-realtime", action="store_true", help="only ping-pong and lockstep")
    parser.add_argument("--json", action="store_true", help="print the results as one JSON object")


# --- ping-pong nodes -----------------------------------------------------------------------
WARMUP_ROUND_TRIPS = 200


def _pingpong_node(role: str) -> Any:
    """The ``ping`` or ``pong`` node, built after ``rclpy.init`` (:func:`birotor.ros_util.node_main`, which
    also makes a bad ``--ros-args`` or ``count`` a one-line error and exit 2)."""
    from rcl_interfaces.msg import ParameterDescriptor
    from rclpy.node import Node
    from std_msgs.msg import Float64MultiArray

    from birotor.ros_util import RELIABLE, LeanExecutor, Stop

    class PingPong(Node):
        def __init__(self) -> None:
            super().__init__(f"bench_{role}", namespace="/birotor", start_parameter_services=False)
            self.count = self.declare_parameter("count", 5000, ParameterDescriptor(
                description="ping: the round trips measured, after 200 of warm-up", read_only=True)).value
            if role == "ping" and not (isinstance(self.count, int) and self.count >= 1):
                raise ValueError(f"count must be an integer >= 1 (round trips measured), got {self.count!r}")
            self.ex = LeanExecutor(self)
            self.got = 0
            if role == "pong":
                self.pub = self.create_publisher(Float64MultiArray, "bench/pong", RELIABLE)
                self.create_subscription(Float64MultiArray, "bench/ping", self.pub.publish, RELIABLE)
            else:
                self.pub = self.create_publisher(Float64MultiArray, "bench/ping", RELIABLE)
                self.sub = self.create_subscription(Float64MultiArray, "bench/pong", self._on_pong, RELIABLE)

        def _on_pong(self, _msg: Float64MultiArray) -> None:
            self.got += 1

        def run(self) -> int:
            if role == "pong":
                while not Stop.requested:
                    self.ex.spin_once(0.1)
                return 0
            while not Stop.requested and (self.pub.get_subscription_count() < 1 or self.sub.get_publisher_count() < 1):
                self.ex.spin_once(0.02)
            time.sleep(0.5)
            msg = Float64MultiArray(data=[1.0, 2.0])
            rtts = []
            for i in range(WARMUP_ROUND_TRIPS + self.count):
                if Stop.requested:
                    return 1
                want = self.got + 1
                t0 = time.perf_counter()
                self.pub.publish(msg)
                deadline = t0 + 2.0
                while self.got < want and time.perf_counter() < deadline:
                    self.ex.spin_once(0.1)
                if self.got < want:
                    print(json.dumps({"error": f"pong {i} lost"}), flush=True)
                    return 1
                if i >= WARMUP_ROUND_TRIPS:
                    rtts.append(time.perf_counter() - t0)
            total = sum(rtts)
            rtts.sort()
            print(json.dumps({"round_trips": len(rtts), "per_second": len(rtts) / total,
                              "rtt_p50_us": rtts[len(rtts) // 2] * 1e6,
                              "rtt_p99_us": rtts[int(len(rtts) * 0.99)] * 1e6}), flush=True)
            return 0

        def close(self) -> None:
            pass

    return PingPong()


def ping_main(args: list[str] | None = None) -> int:
    from birotor.ros_util import node_main

    return node_main(lambda: _pingpong_node("ping"), args, "ping")


def pong_main(args: list[str] | None = None) -> int:
    from birotor.ros_util import node_main

    return node_main(lambda: _pingpong_node("pong"), args, "pong")


# --- the benchmark --------------------------------------------------------------------------
def _ping_pong(workdir: Path, count: int) -> dict[str, Any]:
    from birotor.graph import Graph, free_domain_id, graph_env

    with Graph(graph_env(free_domain_id()), workdir) as graph:
        graph.start_node("pong", "pong", {})
        graph.start_node("ping", "ping", {"count": count})
        rc = graph.wait("ping", 120.0 + count * 0.01, watch=["pong"])
        if rc != 0:
            raise ValueError(f"ping-pong failed (exit code {rc}):\n{graph.log('ping')}")
        graph.stop()
    lines = [ln for ln in graph.log("ping", 100000).splitlines() if ln.startswith("{")]
    return json.loads(lines[-1])


def _flight(workdir: Path, tail: bool, mode: str, seconds: float) -> dict[str, Any]:
    from birotor.commands import fly as fly_cmd
    from birotor.graph import sim_diagnostics
    from runlog.reader import read_run

    parser = argparse.ArgumentParser()
    fly_cmd.configure(parser)
    args = parser.parse_args(["--duration", str(seconds), "--mode", mode, "--out", str(workdir / f"{mode}.mcap"),
                              "--start", "0.5", "0.0", *(["--tail"] if tail else [])])
    plan = fly_cmd.plan_from_args(args)
    result = fly_cmd.fly(plan, workdir / mode)
    final = sim_diagnostics(result.out)[-1]
    run = read_run(result.out)
    steps = int(final["steps"])
    counts = {t: n for t, n in run.message_counts.items() if t != "/diagnostics"}
    short = {t: n for t, n in counts.items() if n < steps + 1}  # topics with fewer than steps + 1 messages
    return {
        "recorder_missing_s": _missing_steps(result.out, list(short), steps, plan.config.dt) if short else {},
        "steps": steps,
        "steps_per_second": float(final["steps_per_second"]),
        "late_steps": int(final["late_steps"]),
        "missed_steps": int(final["missed_steps"]),
        "motor_cut_steps": int(final["motor_cut_steps"]),
        "jitter_p50_ms": float(final["jitter_p50_ms"]),
        "jitter_p99_ms": float(final["jitter_p99_ms"]),
        "latency_p50_ms": float(final["latency_p50_ms"]),
        "latency_p99_ms": float(final["latency_p99_ms"]),
        "recorder_counts": counts,
        "recorder_short": short,
        "recorder_complete": not short,
        "rss_mb": {k: round(v, 1) for k, v in result.rss_mb.items()},
        "wall_time": result.wall_time,
    }


def _missing_steps(path: Path, topics: list[str], steps: int, dt: float) -> dict[str, list[float]]:
    """Sim times (s) of the steps each of ``topics`` lacks in a lockstep recording (the recorder logs
    a message at its stamp or answer tag: one per step), the first 10 per topic: where the loss was."""
    from mcap.reader import make_reader

    seen: dict[str, set[int]] = {t: set() for t in topics}
    with open(path, "rb") as f:
        for _, channel, message in make_reader(f).iter_messages(topics=topics):
            seen[channel.topic].add(round(message.log_time / (dt * 1e9)))
    return {t: [k * dt for k in sorted(set(range(steps + 1)) - ks)[:10]] for t, ks in seen.items()}


def run(args: argparse.Namespace) -> int:
    for name in ("seconds", "lockstep_seconds"):
        value = getattr(args, name)
        if not value > 0:
            raise ValueError(f"--{name.replace('_', '-')} must be > 0, got {value}")
    if args.rounds < 1:
        raise ValueError(f"--rounds must be >= 1, got {args.rounds}")
    if args.pings < 100:
        raise ValueError(f"--pings must be >= 100, got {args.pings}")
    results: dict[str, Any] = {}
    with tempfile.TemporaryDirectory(prefix="birotor-bench-loop-") as tmp:
        work = Path(tmp)
        pings, flights = [], []
        for r in range(args.rounds):  # interleaved: a burst of load on the shared machine hits both
            print(f"round {r + 1}/{args.rounds}: ping-pong, then a lockstep flight of {args.lockstep_seconds:g} s "
                  "of sim time ...", file=sys.stderr, flush=True)
            pings.append(_ping_pong(work / f"pingpong{r}", args.pings))
            flights.append(_flight(work / f"round{r}", args.tail, "lockstep", args.lockstep_seconds))
        # Best of each (as timeit reports the minimum): the capacity of the loop and of its ceiling,
        # with the noise of the other tenants' load taken out of both alike.
        results["ping_pong"] = max(pings, key=lambda p: p["per_second"])
        results["lockstep"] = max(flights, key=lambda f: f["steps_per_second"])
        results["rounds"] = [{"ping_pong_per_second": round(p["per_second"], 1),
                              "lockstep_steps_per_second": f["steps_per_second"],
                              "fraction": round(f["steps_per_second"] / p["per_second"], 3),
                              # every round's recording, not only the best's: a short one names its topics
                              "steps": f["steps"], "recorder_short": f["recorder_short"],
                              "recorder_missing_s": f["recorder_missing_s"]}
                             for p, f in zip(pings, flights, strict=True)]
        results["recorder_complete_all_rounds"] = all(f["recorder_complete"] for f in flights)
        if not args.skip_realtime:
            print(f"realtime flight, {args.seconds:g} s ...", file=sys.stderr, flush=True)
            results["realtime"] = _flight(work, args.tail, "realtime", args.seconds)
    ceiling = results["ping_pong"]["per_second"]
    lock = results["lockstep"]
    checks = {
        "lockstep >= 1000 steps/s": lock["steps_per_second"] >= TARGET_STEPS_PER_S,
        "lockstep >= 40 % of ping-pong": lock["steps_per_second"] >= TARGET_CEILING_FRACTION * ceiling,
        "lockstep recorder counts = steps + 1": results["recorder_complete_all_rounds"],
        "nodes <= 150 MB (lockstep)": max(lock["rss_mb"].values()) <= TARGET_RSS_MB,
    }
    if "realtime" in results:
        rt = results["realtime"]
        checks["realtime jitter p99 <= 2 ms"] = rt["jitter_p99_ms"] <= TARGET_JITTER_P99_MS
        checks["realtime no missed step"] = rt["missed_steps"] == 0
        checks["realtime recorder counts = steps + 1"] = rt["recorder_complete"]
        checks["nodes <= 150 MB (realtime)"] = max(rt["rss_mb"].values()) <= TARGET_RSS_MB
    results["targets"] = checks
    if args.json:
        print(json.dumps(results))
        return 0
    pp = results["ping_pong"]
    for i, r in enumerate(results["rounds"]):
        short = "; recorder short of steps + 1 = " + ", ".join(
            f"{t} {n}/{r['steps'] + 1} (missing at t = {', '.join(f'{x:g}' for x in r['recorder_missing_s'][t])} s)"
            for t, n in r["recorder_short"].items()) if r["recorder_short"] else ""
        print(f"round {i + 1}: ping-pong {r['ping_pong_per_second']:8.0f} round trips/s, lockstep "
              f"{r['lockstep_steps_per_second']:6.0f} steps/s ({r['fraction']:.0%}){short}")
    print(f"best of {len(results['rounds'])} rounds:")
    print(f"ping-pong      {pp['per_second']:8.0f} round trips/s  (rtt p50 {pp['rtt_p50_us']:.0f} us, "
          f"p99 {pp['rtt_p99_us']:.0f} us)")
    print(f"lockstep       {lock['steps_per_second']:8.0f} steps/s = {lock['steps_per_second'] / ceiling:.0%} of "
          f"ping-pong; {lock['steps']} steps, {lock['late_steps']} late; recorder "
          f"{min(lock['recorder_counts'].values())}..{max(lock['recorder_counts'].values())} messages per topic")
    if "realtime" in results:
        rt = results["realtime"]
        print(f"realtime       jitter p50 {rt['jitter_p50_ms']:.3f} ms, p99 {rt['jitter_p99_ms']:.3f} ms; "
              f"{rt['missed_steps']} missed of {rt['steps']}; command latency p50 {rt['latency_p50_ms']:.3f} ms, "
              f"p99 {rt['latency_p99_ms']:.3f} ms")
    for mode in ("lockstep", "realtime"):
        if mode in results:
            rss = ", ".join(f"{k} {v:.0f}" for k, v in results[mode]["rss_mb"].items())
            print(f"RSS MB ({mode}): {rss}")
    for name, ok in checks.items():
        print(f"  {'PASS' if ok else 'FAIL'}  {name}")
    return 0
