"""Gymnasium environment over the project's pymunk world (SPEC section 2, thesis 3.2-3.4, 4.2).

:class:`BirotorEnv` wraps :class:`sim_node.world.World` (the one physics implementation)
and the task definitions of :mod:`sim_node.task`:

* **action** ``Box(-1, 1, (2,))``: normalized rotor commands ``[a_l, a_r]`` (3.26), plus
  ``a_tail`` with tail (tail torque = ``a_tail * tau_max``, tau_max = 2 N m). Values
  outside [-1, 1] are clipped; the clipped action is what the reward's
  ``|a - a_h|_1`` sees. Rotor actions become SI thrust via
  :func:`sim_node.motor.action_to_thrust`, then ``World.step`` (motor lag 4.27 inside).
* **observation** ``Box(-inf, inf)`` float32, layout by ``obs`` (see
  :mod:`training.observation`): the error state in SPEC order (m, rad, m/s, rad/s),
  optionally plus the normalized rotor speeds or the previous action. The goal is the
  origin, so the state is the error.
* **reward** :func:`sim_node.task.reward` (4.21/4.22), **termination**
  :func:`sim_node.task.out_of_box` (4.20), **truncation** after
  ``EPISODE_STEPS = 400`` steps by gymnasium's ``TimeLimit`` (:func:`make_env`, or
  ``gymnasium.make("Birotor-v0")``).
* **initial state** drawn from an :class:`sim_node.task.InitialStateDistribution`
  (vanilla p_max, a curriculum stage via :meth:`BirotorEnv.set_p_max`, point-to-point)
  with ``self.np_random`` seeded by ``reset(seed=)``; ``reset(options={"state": x})``
  starts from a given state instead (refused, env unchanged, unless it is a finite state inside the
  box around the goal: :func:`check_reset_state`).
"""

from __future__ import annotations

from typing import Any

import gymnasium as gym
import numpy as np
from gymnasium import spaces

from sim_node.params import SimConfig, VehicleParams
from sim_node.task import EPISODE_STEPS, InitialStateDistribution, RewardWeights, hover_action, out_of_box, reward
from sim_node.world import World, check_state
from training.observation import action_to_command, build_observation, check_action, check_obs_mode, observation_dim

ENV_ID = "Birotor-v0"


def observation_space(vehicle: VehicleParams, obs: str) -> spaces.Box:
    n = observation_dim(vehicle, obs)
    return spaces.Box(-np.inf, np.inf, shape=(n,), dtype=np.float32)


def action_space(vehicle: VehicleParams) -> spaces.Box:
    return spaces.Box(-1.0, 1.0, shape=(vehicle.command_dim,), dtype=np.float32)


def distribution_for(strategy: str, p_max: float = 3.0, p2p_distance: float = 2.0) -> InitialStateDistribution:
    """The initial-state distribution a training strategy starts with (curriculum: stage 0, p_max 0)."""
    if strategy == "vanilla":
        return InitialStateDistribution.vanilla(p_max)
    if strategy == "p2p":
        return InitialStateDistribution.point_to_point(p2p_distance)
    if strategy == "curriculum":
        return InitialStateDistribution.vanilla(0.0)
    raise ValueError(f"unknown strategy {strategy!r}; choose vanilla, curriculum or p2p")


GOAL = (0.0, 0.0)  # the env's goal: the state is the error, so the origin


RESET_OPTIONS = ("state",)  # what reset(options=...) takes


def check_reset_options(options: Any) -> None:
    """``reset(options=...)`` is None or a dict of :data:`RESET_OPTIONS` keys: another key (``{"stat": x}``)
    would otherwise start a random episode without a word."""
    if options is None:
        return
    if not isinstance(options, dict):
        raise ValueError(f"reset options must be a dict, got {type(options).__name__}")
    unknown = sorted(str(k) for k in options if k not in RESET_OPTIONS)
    if unknown:
        raise ValueError(f"unknown reset option(s) {', '.join(unknown)}: this env takes {', '.join(RESET_OPTIONS)}")


def given_start(vehicle: VehicleParams, options: Any) -> np.ndarray | None:
    """The start ``reset(options=...)`` gives (checked: :func:`check_reset_options`, :func:`check_reset_state`),
    or None to draw one from the initial-state distribution; a ValueError before anything moves."""
    check_reset_options(options)
    return check_reset_state(vehicle, options["state"]) if options and "state" in options else None


def check_reset_state(vehicle: VehicleParams, state: Any) -> np.ndarray:
    """A ``reset(options={"state": x})`` start as the vehicle's state vector, or a ValueError: ``x`` must be
    ``state_dim`` finite values (:func:`sim_node.world.check_state`, what ``World.reset`` checks) inside the
    box around the goal (:func:`sim_node.lockstep.check_start_in_box`, thesis Eq. 4.20: outside it an episode
    would end at its first step)."""
    x = check_state(vehicle, state)
    if out_of_box(x):  # the box test itself; the sim node's message (lockstep is imported on this path only)
        from sim_node.lockstep import check_start_in_box

        check_start_in_box(x, GOAL)
    return x


def check_max_episode_steps(max_episode_steps: Any) -> int:
    """The time limit in steps: an integer >= 1 (0 or less would truncate before or at once)."""
    if isinstance(max_episode_steps, bool | np.bool_) or not isinstance(max_episode_steps, int | np.integer):
        raise ValueError(f"max_episode_steps must be an integer >= 1, got {max_episode_steps!r}")
    if max_episode_steps < 1:
        raise ValueError(f"max_episode_steps must be an integer >= 1, got {max_episode_steps!r}")
    return int(max_episode_steps)


class InitialStates:
    """The initial-state distribution of an env (single or vectorized): the curriculum's lever."""

    distribution: InitialStateDistribution

    def set_distribution(self, distribution: InitialStateDistribution) -> None:
        """Used from the next reset on."""
        if not isinstance(distribution, InitialStateDistribution):
            raise ValueError(f"expected an InitialStateDistribution, got {type(distribution).__name__}")
        self.distribution = distribution

    def set_p_max(self, p_max: float) -> None:
        """Vanilla distribution with this p_max (a curriculum stage, Table 6.4)."""
        self.set_distribution(InitialStateDistribution.vanilla(float(p_max)))


class BirotorEnv(InitialStates, gym.Env):
    """One bi-rotor in one pymunk world; see the module docstring for spaces and units."""

    # One frame per control step (dt = 0.01 s): a video at 100 fps plays in real time.
    metadata: dict[str, Any] = {"render_modes": ["rgb_array"], "render_fps": 100}  # noqa: RUF012 (gymnasium's)

    def __init__(
        self,
        vehicle: VehicleParams | None = None,
        distribution: InitialStateDistribution | None = None,
        obs: str = "state",
        config: SimConfig | None = None,
        weights: RewardWeights | None = None,
        render_mode: str | None = None,
    ) -> None:
        super().__init__()
        if render_mode not in (None, *self.metadata["render_modes"]):
            raise ValueError(f"render_mode {render_mode!r}: this env renders {self.metadata['render_modes']} "
                             "(or None)")
        self.render_mode = render_mode
        self.vehicle = vehicle or VehicleParams.no_tail()
        self.distribution = distribution or InitialStateDistribution.vanilla(3.0)
        self.obs_mode = check_obs_mode(obs)
        self.weights = weights or RewardWeights.for_vehicle(self.vehicle)
        self.world = World(self.vehicle, config)
        # one frame per control step: the video plays in real time whatever the sim's dt
        self.metadata = {**self.metadata, "render_fps": round(1.0 / self.world.config.dt)}
        self.observation_space = observation_space(self.vehicle, obs)
        self.action_space = action_space(self.vehicle)
        self._hover = hover_action(self.vehicle)
        self.prev_action = self._hover.copy()
        self._state = self.world.state

    # --- gymnasium API ------------------------------------------------------------------
    def _observation(self) -> np.ndarray:
        o = build_observation(self._state, self.world.motors.speed, self.prev_action, self.obs_mode)
        return o.astype(np.float32)

    def reset(self, *, seed: int | None = None, options: dict[str, Any] | None = None):
        given = given_start(self.vehicle, options)
        super().reset(seed=seed)  # after the check: a refused reset leaves the env (and its rng) as it was
        if given is not None:
            start = given
        else:
            start = self.distribution.sample(self.np_random, self.vehicle)
        self._state = self.world.reset(start)
        self.prev_action = self._hover.copy()
        return self._observation(), {"state": self._state.copy()}

    def step(self, action):
        # CommandError, world untouched: a wrong shape (check_action) or NaN (World.step)
        a, command = action_to_command(check_action(action, self.vehicle), self.vehicle)
        self._state = self.world.step(command)
        self.prev_action = a
        r = float(reward(self._state, a, self.vehicle, self.weights))
        terminated = bool(out_of_box(self._state))
        return self._observation(), r, terminated, False, {"state": self._state.copy()}

    def render(self) -> np.ndarray | None:
        """``render_mode="rgb_array"``: the current state as a ``(400, 400, 3)`` uint8 frame
        (:func:`training.render.render_frame`); without a render mode, None and gymnasium's warning."""
        if self.render_mode is None:
            gym.logger.warn("BirotorEnv.render() without a render_mode: make the env with render_mode='rgb_array'")
            return None
        from training.render import render_frame

        return render_frame(self.vehicle, self._state)


def make_env(
    vehicle: VehicleParams | None = None,
    distribution: InitialStateDistribution | None = None,
    obs: str = "state",
    config: SimConfig | None = None,
    max_episode_steps: int = EPISODE_STEPS,
    render_mode: str | None = None,
) -> gym.Env:
    """``gymnasium.make("Birotor-v0", ...)``: :class:`BirotorEnv` inside gymnasium's usual wrappers
    (the passive env checker, ``OrderEnforcing``: a ``step`` before ``reset`` is ``ResetNeeded``, and
    ``TimeLimit``, 4 s = 400 steps), with its ``spec`` (id and arguments) as gymnasium records it."""
    steps = check_max_episode_steps(max_episode_steps)
    return gym.make(ENV_ID, max_episode_steps=steps, vehicle=vehicle, distribution=distribution, obs=obs,
                    config=config, render_mode=render_mode)


if ENV_ID not in gym.registry:
    gym.register(id=ENV_ID, entry_point="training.env:BirotorEnv", max_episode_steps=EPISODE_STEPS)
