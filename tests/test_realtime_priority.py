"""Real-time scheduling of the loop's nodes (``realtime_priority``, birotor.ros_util.realtime_scheduling).

In a realtime flight every thread of the sim, the controller and the mux runs SCHED_FIFO 10 (the
DDS receive threads included: a command waits in one before the node sees it); the recorder and
every node of a lockstep flight keep normal scheduling. Checked on the real processes, thread by
thread, from /proc while they fly.
"""

from __future__ import annotations

import os
import resource
from pathlib import Path
from typing import Any

import pytest
from graph_helpers import fly_args

from birotor.commands import fly as fly_cmd
from controller_nodes.mux_core import MuxConfig, MuxSource
from controller_nodes.node import ControllerNodeConfig

LOOP = {"sim", "pd", "mux"}


def test_realtime_priority_is_0_to_99_on_every_node() -> None:
    for bad in (-1, 100):
        with pytest.raises(ValueError, match=f"realtime_priority must be in 0..99, got {bad}"):
            ControllerNodeConfig(realtime_priority=bad)
        with pytest.raises(ValueError, match=f"realtime_priority must be in 0..99, got {bad}"):
            MuxConfig(sources=(MuxSource("pd", "controllers/pd/cmd", 1, 0.5),), realtime_priority=bad)
    assert ControllerNodeConfig(realtime_priority=99).realtime_priority == 99


@pytest.mark.parametrize("mode", ["lockstep", "realtime"])
def test_fly_gives_the_loop_real_time_priority_in_realtime_only(mode: str, tmp_path: Path) -> None:
    plan = fly_cmd.plan_from_args(fly_args(mode=mode, out=tmp_path / "run.mcap"))
    want = 10 if mode == "realtime" else 0
    assert plan.sim_params()["realtime_priority"] == want
    assert plan.mux_params()["realtime_priority"] == want
    assert all(plan.controller_params(c)["realtime_priority"] == want for c in plan.controllers)


def _fifo_permitted() -> bool:
    return os.geteuid() == 0 or resource.getrlimit(resource.RLIMIT_RTPRIO)[0] >= 10


class _Scheduling:
    """``monitor`` of :func:`fly`: each node's threads as (policy, priority), sampled once the sim
    is stepping (its log says so); of the samples, the one with the most threads (a process
    shutting down has fewer)."""

    def __init__(self) -> None:
        self.threads: dict[str, list[tuple[int, int]]] = {}

    def __call__(self, graph: Any) -> None:
        if "running" not in graph.log("sim"):
            return
        for name, proc in graph.procs.items():
            sample = []
            try:
                for tid in os.listdir(f"/proc/{proc.pid}/task"):
                    sample.append((os.sched_getscheduler(int(tid)), os.sched_getparam(int(tid)).sched_priority))
            except OSError:  # the process or a thread ended meanwhile
                continue
            if len(sample) >= len(self.threads.get(name, [])):
                self.threads[name] = sample


@pytest.mark.ros
@pytest.mark.timeout(150)
@pytest.mark.parametrize("mode", ["lockstep", "realtime"])
def test_every_thread_of_the_loop_is_scheduled_as_the_mode_says(mode: str, tmp_path: Path) -> None:
    if mode == "realtime" and not _fifo_permitted():
        pytest.skip("SCHED_FIFO is not permitted here (the nodes warn and keep normal scheduling)")
    plan = fly_cmd.plan_from_args(fly_args(mode=mode, duration=1.5, out=tmp_path / "run.mcap"))
    seen = _Scheduling()
    fly_cmd.fly(plan, tmp_path / "work", monitor=seen)
    assert set(seen.threads) == LOOP | {"recorder"}
    for name, threads in seen.threads.items():
        assert len(threads) >= 3, (name, threads)  # the node's own thread and the DDS threads
        if mode == "realtime" and name in LOOP:
            assert set(threads) == {(os.SCHED_FIFO, 10)}, (name, threads)
        else:
            assert {policy for policy, _ in threads} == {os.SCHED_OTHER}, (name, threads)
