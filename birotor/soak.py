"""``birotor bench soak``: the ROS 2 graph in realtime for a long time, under load.

One ``birotor fly`` graph (sim, PD controller, mux, recorder: each its own process) flies in
``realtime`` mode (a wall-clock loop at 1/dt, SCHED_FIFO when permitted) for ``--duration``
seconds of sim time (default 600 s = 10 minutes) while ``--hogs`` busy-loop processes (default
1: "a CPU hog on the other core" of a 2-core machine) compete for the CPUs. The goal is the
hover point the vehicle starts at (a long hover: the controller's work is the same every step).

It reports, from the recorded run's final ``/diagnostics`` status (:mod:`sim_node.node`):
steps, *missed steps* (a tick more than one period late), late steps, motor-cut steps,
period jitter and command latency percentiles; and per node the resident memory (VmRSS from
/proc, every ``--sample-period`` wall seconds from the sim's first step): its value after the
warm-up (the median of the second 10 % of the samples; the first 10 % are the warm-up) and
its growth over the rest (last-window median minus that, MB).

Bounds (exit code 1 when exceeded, so a CI job can run a short version): missed steps at
most ``--max-missed`` (fraction of steps, default 0.01: one tick in a hundred may be more than
one period late on a shared machine; the vehicle flies through it on the zero-order hold)
and RSS growth at most ``--max-rss-growth`` MB per node (default 5 MB: the recorder closes an
MCAP chunk every second of sim time, the sim keeps bounded deques of 100 000 samples).
No rclpy import here: the nodes are processes (:mod:`birotor.graph`).
"""

from __future__ import annotations

import argparse
import json
import math
import subprocess
import sys
import tempfile
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

HOG = "while True:\n    pass\n"


@dataclass(frozen=True)
class SoakConfig:
    """What one soak does (validated; see the module doc)."""

    duration: float = 600.0  # s of sim time
    hogs: int = 1
    tail: bool = False
    sample_period: float = 1.0  # wall s between RSS samples
    max_missed: float = 0.01  # fraction of steps
    max_rss_growth: float = 5.0  # MB per node

    def __post_init__(self) -> None:
        if not (math.isfinite(self.duration) and self.duration > 0):
            raise ValueError(f"--duration must be a positive number of seconds, got {self.duration}")
        if not 0 <= self.hogs <= 8:
            raise ValueError(f"--hogs must be in 0..8, got {self.hogs}")
        if not (math.isfinite(self.sample_period) and self.sample_period > 0):
            raise ValueError(f"--sample-period must be > 0 s, got {self.sample_period}")
        if not (math.isfinite(self.max_missed) and 0 <= self.max_missed <= 1):
            raise ValueError(f"--max-missed must be a fraction in [0, 1], got {self.max_missed}")
        if not (math.isfinite(self.max_rss_growth) and self.max_rss_growth >= 0):
            raise ValueError(f"--max-rss-growth must be >= 0 MB, got {self.max_rss_growth}")


@dataclass
class RssSampler:
    """The graph's nodes' VmRSS every ``period`` wall seconds (``monitor`` of :func:`fly`)."""

    period: float
    samples: dict[str, list[tuple[float, float]]] = field(default_factory=dict)
    _next: float = 0.0
    _running: bool = False

    def __call__(self, graph: Any) -> None:
        from birotor.graph import rss_mb

        now = time.monotonic()
        if now < self._next:
            return
        if not self._running:
            # Start-up (imports, DDS discovery) is not the steady state: sample from the first step.
            self._running = "running realtime" in graph.log("sim", last=100_000)
            if not self._running:
                return
        self._next = now + self.period
        for name, proc in graph.procs.items():
            value = rss_mb(proc.pid)
            if value == value:  # not NaN: the process is still there
                self.samples.setdefault(name, []).append((now, value))

    def summary(self) -> dict[str, dict[str, float]]:
        """Per node: RSS after the warm-up, at the end, the growth between (medians of 10 % windows), peak."""
        out = {}
        for name, series in self.samples.items():
            values = np.array([v for _, v in series])
            n = len(values)
            w = max(1, n // 10)
            first = float(np.median(values[w:2 * w])) if n >= 3 * w else float(values[0])
            last = float(np.median(values[-w:]))
            out[name] = {"samples": n, "after_warmup_mb": round(first, 2), "end_mb": round(last, 2),
                         "growth_mb": round(last - first, 2), "peak_mb": round(float(values.max()), 2)}
        return out


def soak(cfg: SoakConfig, out: Path, workdir: Path) -> dict[str, Any]:
    """Run one soak; returns the figures (see the module doc) and whether the bounds held."""
    from birotor.commands import fly as fly_cmd
    from birotor.graph import sim_diagnostics
    from sim_node.params import VehicleParams

    vehicle = VehicleParams.for_tail(cfg.tail)
    plan = fly_cmd.FlyPlan(
        vehicle=vehicle, start=tuple(0.0 for _ in range(vehicle.state_dim)),
        controllers=(fly_cmd.ControllerSpec("pd", "pd"),), out=out, duration=cfg.duration, mode="realtime",
    )
    sampler = RssSampler(cfg.sample_period)
    hogs = [subprocess.Popen([sys.executable, "-c", HOG], stdin=subprocess.DEVNULL) for _ in range(cfg.hogs)]
    try:
        result = fly_cmd.fly(plan, workdir, monitor=sampler)
    finally:
        for hog in hogs:  # only the processes started here, by their handles
            hog.kill()
            hog.wait(timeout=5)
    diags = sim_diagnostics(result.out)
    final = diags[-1] if diags else {}
    steps = int(final.get("steps", 0))
    missed = int(final.get("missed_steps", 0))
    memory = sampler.summary()
    missed_fraction = missed / steps if steps else float("nan")
    # Motor cuts of the first second are the start-up (the sim may start before its command
    # publisher has discovered it); those after it are commands older than the command timeout.
    at_1s = [int(d["motor_cut_steps"]) for d in diags if int(d["steps"]) <= 100]
    cuts_after_start = int(final.get("motor_cut_steps", 0)) - (at_1s[-1] if at_1s else 0)
    growth = max((m["growth_mb"] for m in memory.values()), default=0.0)
    return {
        "duration": cfg.duration, "hogs": cfg.hogs, "tail": cfg.tail, "out": str(result.out),
        "wall_time": round(result.wall_time, 1), "steps": steps, "missed_steps": missed,
        "missed_fraction": round(missed_fraction, 6), "late_steps": int(final.get("late_steps", 0)),
        "motor_cut_steps": int(final.get("motor_cut_steps", 0)), "motor_cut_steps_after_1s": cuts_after_start,
        "jitter_p50_ms": float(final.get("jitter_p50_ms", "nan")),
        "jitter_p99_ms": float(final.get("jitter_p99_ms", "nan")),
        "latency_p50_ms": float(final.get("latency_p50_ms", "nan")),
        "latency_p99_ms": float(final.get("latency_p99_ms", "nan")),
        "terminated": final.get("terminated") == "true",
        "rss": memory, "max_rss_growth_mb": growth,
        "bounds": {"max_missed": cfg.max_missed, "max_rss_growth_mb": cfg.max_rss_growth},
        "ok": bool(steps > 0 and missed_fraction <= cfg.max_missed and growth <= cfg.max_rss_growth
                   and final.get("terminated") != "true"),
    }


def configure(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--duration", type=float, default=600.0, help="s of sim time (default %(default)s)")
    parser.add_argument("--hogs", type=int, default=1, help="busy-loop processes beside the graph (default 1)")
    parser.add_argument("--tail", action="store_true", help="the vehicle with the torque-actuated tail")
    parser.add_argument("--sample-period", type=float, default=1.0, help="wall s between RSS samples")
    parser.add_argument("--max-missed", type=float, default=0.01, help="bound on missed steps, fraction of steps")
    parser.add_argument("--max-rss-growth", type=float, default=5.0, help="bound on RSS growth per node, MB")
    parser.add_argument("--out", type=Path, metavar="RUN.mcap", help="keep the run file (default: a temporary one)")
    parser.add_argument("--json", action="store_true", help="print the figures as one JSON object")


def run(args: argparse.Namespace) -> int:
    cfg = SoakConfig(duration=args.duration, hogs=args.hogs, tail=args.tail, sample_period=args.sample_period,
                     max_missed=args.max_missed, max_rss_growth=args.max_rss_growth)
    if args.out is not None and args.out.is_dir():
        raise ValueError(f"--out {args.out} is a directory")
    with tempfile.TemporaryDirectory(prefix="birotor-soak-") as tmp:
        out = args.out if args.out is not None else Path(tmp) / "soak.mcap"
        print(f"soak: {cfg.duration:g} s realtime with {cfg.hogs} CPU hog(s)...", file=sys.stderr, flush=True)
        figures = soak(cfg, out, Path(tmp) / "logs")
    if args.json:
        print(json.dumps(figures))
    else:
        f = figures
        print(f"soak {f['duration']:g} s realtime, {f['hogs']} hog(s): {f['steps']} steps in {f['wall_time']} s wall, "
              f"{f['missed_steps']} missed ({100 * f['missed_fraction']:.3f} %, bound {100 * cfg.max_missed:g} %), "
              f"{f['late_steps']} late, {f['motor_cut_steps']} motor-cut "
              f"({f['motor_cut_steps_after_1s']} after the first second); jitter p50/p99 "
              f"{f['jitter_p50_ms']:.3f}/{f['jitter_p99_ms']:.3f} ms, latency p50/p99 "
              f"{f['latency_p50_ms']:.3f}/{f['latency_p99_ms']:.3f} ms")
        for name, m in f["rss"].items():
            print(f"  {name:<9} RSS {m['after_warmup_mb']:.1f} MB after warm-up, {m['end_mb']:.1f} MB at the end "
                  f"(growth {m['growth_mb']:+.2f} MB, bound {cfg.max_rss_growth:g}), peak {m['peak_mb']:.1f} MB")
        print("within bounds" if f["ok"] else "BOUNDS EXCEEDED")
    return 0 if figures["ok"] else 1
