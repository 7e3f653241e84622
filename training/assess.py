"""Quick assessment of a controller against the targets of SPEC section 5 (used while training).

* Case 1: from (2, 0) for 4 s: 2 % settling time of p_x (band 0.02 * 2 m), steady-state
  error = mean of each state over the last 0.5 s.
* Case 2: ``n`` seeded random starts from the vanilla distribution (p_max 3), 4 s each:
  2 % settling time of the normalized position error |p(t)| / |p(0)|.

The settling times and the steady state are the offline evaluator's (:mod:`runlog.metrics`:
``settling_time_x``, ``settling_time_normalized``, ``steady_state_error``): the first time after
which the signal stays inside the band (None if it is outside at the end, or if the run starts at
the goal). This module works on in-process trajectories, without writing run files. Its Case 2
starts come from ``seed`` (default 0: the policies README's validation starts), not from the
report's test seed (``birotor.cases.CASE2_SEED``), so that choosing among trained policies never
looks at the test starts.
"""

from __future__ import annotations

import argparse
from typing import Any

import numpy as np

from controller_nodes.base import Controller
from controller_nodes.runner import run
from runlog.metrics import settling_time_normalized, settling_time_x, steady_state_error
from sim_node.task import InitialStateDistribution


def case1(controller: Controller, duration: float = 4.0) -> dict[str, Any]:
    v = controller.vehicle
    start = np.zeros(v.state_dim)
    start[0] = 2.0
    traj = run(controller, start, duration)
    e = traj.errors
    return {
        "settling_time_x": settling_time_x(traj.times, e[:, 0]),
        # runlog.metrics' window (the last 0.5 s, both ends in: 51 samples), as `birotor eval` and the cases
        "steady_state_error": steady_state_error(traj.times, e, v.state_names),
        "total_reward": float(np.sum(traj.rewards)),
        "terminated": traj.terminated,
    }


def case2(controller: Controller, n: int = 100, seed: int = 0, p_max: float = 3.0) -> dict[str, Any]:
    v = controller.vehicle
    rng = np.random.default_rng(seed)
    dist = InitialStateDistribution.vanilla(p_max)
    times, unsettled, terminated = [], 0, 0
    for _ in range(n):
        start = dist.sample(rng, v)
        traj = run(controller, start, 4.0)
        ts = settling_time_normalized(traj.times, traj.errors[:, :2])  # the errors: positions around the goal
        terminated += int(traj.terminated)
        if ts is None:
            unsettled += 1
        else:
            times.append(ts)
    return {
        "n": n,
        "settled": n - unsettled,
        "terminated": terminated,
        "mean_settling_time": float(np.mean(times)) if times else None,
        "std_settling_time": float(np.std(times)) if times else None,
    }


def main(argv: list[str] | None = None) -> None:
    import json

    from controller_nodes.pd import PDController, PDGains
    from controller_nodes.policy import load_policy_controller
    from sim_node.params import VehicleParams

    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("controller", help="'pd', 'pd-thesis' or a policy file")
    parser.add_argument("--tail", action="store_true")
    parser.add_argument("--case2", type=int, default=0, help="number of Case 2 starts (0: skip)")
    args = parser.parse_args(argv)
    vehicle = VehicleParams.for_tail(args.tail)
    if args.controller == "pd":
        ctrl: Controller = PDController(vehicle, PDGains.default(args.tail))
    elif args.controller == "pd-thesis":
        ctrl = PDController(vehicle, PDGains.thesis(args.tail))
    else:
        ctrl = load_policy_controller(args.controller, vehicle)
    out: dict[str, Any] = {"case1": case1(ctrl)}
    if args.case2:
        out["case2"] = case2(ctrl, args.case2)
    print(json.dumps(out, indent=1))


if __name__ == "__main__":
    main()
