"""In-process closed loop: a :class:`World` and a :class:`Controller`, no ROS graph.

``run`` returns a :class:`Trajectory` holding every step's state, command, actual rotor
thrust and generalized forces: the same quantities the ROS graph publishes and a run
file records.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

from controller_nodes.base import Controller, error_state
from sim_node.params import SimConfig, VehicleParams, control_steps
from sim_node.task import normalized_action, out_of_box, reward
from sim_node.world import World

PROGRESS_EVERY = 1000  # steps between progress calls


@dataclass
class Trajectory:
    """One run. Row k of ``states`` is the state at ``times[k]``; rows of the per-step
    arrays (commands, thrust, forces, rewards) belong to the step from k-1 to k
    (row 0: the initial state, zero command)."""

    vehicle: VehicleParams
    times: np.ndarray  # (N+1,) s
    states: np.ndarray  # (N+1, state_dim)
    commands: np.ndarray  # (N+1, command_dim) N / N m, as applied (after clipping)
    rotor_thrust: np.ndarray  # (N+1, 2) N, after the motor lag
    forces: np.ndarray  # (N+1, n_q) generalized forces (4.12)
    rewards: np.ndarray  # (N,) per step (4.21/4.22)
    goal: tuple[float, float]
    terminated: bool

    @property
    def errors(self) -> np.ndarray:
        out = self.states.copy()
        out[:, 0] -= self.goal[0]
        out[:, 1] -= self.goal[1]
        return out


def run(
    controller: Controller,
    start: np.ndarray,
    duration: float = 4.0,
    goal: tuple[float, float] = (0.0, 0.0),
    config: SimConfig | None = None,
    world: World | None = None,
    stop_on_exit: bool = True,
    progress: Callable[[int], None] | None = None,
) -> Trajectory:
    """Fly ``controller`` from ``start`` for ``duration`` seconds (or until it leaves the box).

    ``progress(k)``, if given, is called every ``PROGRESS_EVERY`` steps (a progress bar).
    """
    vehicle = controller.vehicle
    world = world or World(vehicle, config)
    n = control_steps(duration, world.config.dt)
    states = np.zeros((n + 1, vehicle.state_dim))
    commands = np.zeros((n + 1, vehicle.command_dim))
    thrust = np.zeros((n + 1, 2))
    forces = np.zeros((n + 1, len(vehicle.coordinate_names)))
    state = world.reset(start)
    controller.reset()
    states[0] = state
    thrust[0] = world.rotor_thrust
    terminated = False
    k = 0
    for k in range(1, n + 1):
        state = world.step(controller.compute(error_state(state, goal)))
        states[k] = state
        commands[k] = world.last_command
        thrust[k] = world.rotor_thrust
        forces[k] = world.last_forces
        if progress is not None and k % PROGRESS_EVERY == 0:
            progress(k)
        if stop_on_exit and out_of_box(error_state(state, goal)):
            terminated = True
            break
    else:
        k = n
    states, commands, thrust, forces = states[: k + 1], commands[: k + 1], thrust[: k + 1], forces[: k + 1]
    traj = Trajectory(
        vehicle=vehicle,
        times=np.arange(k + 1) * world.config.dt,
        states=states,
        commands=commands,
        rotor_thrust=thrust,
        forces=forces,
        rewards=np.zeros(0),
        goal=goal,
        terminated=terminated,
    )
    traj.rewards = reward(traj.errors[1:], normalized_action(commands[1:], vehicle), vehicle)
    return traj
