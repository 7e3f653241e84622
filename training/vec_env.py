"""Many bi-rotor worlds stepped by one call, in one process (stable-baselines3 ``VecEnv``).

:class:`BirotorVecEnv` holds ``n`` :class:`sim_node.world.World` instances and steps
them in a loop (the physics is pymunk's C code; everything around it, action scaling,
observation, reward 4.21/4.22 and termination 4.20, is vectorized numpy over the
``n`` worlds). It is step-for-step identical to ``n`` copies of
:func:`training.env.make_env` reset with seeds ``seed + i`` (tested): same initial-state
sampling (gymnasium's seeded ``np_random`` per world), same auto-reset semantics as
SB3's ``DummyVecEnv`` (``terminal_observation`` and ``TimeLimit.truncated`` in the
info of a finished episode, whose returned observation is the next episode's first), and the
same reset options: ``set_options({"state": x})`` (or one dict per world) before ``reset()`` starts
those worlds from ``x`` as ``make_env().reset(options={"state": x})`` does; like ``DummyVecEnv``,
the options apply to that one ``reset()``, not to the automatic resets of finished episodes.

Bad input is refused before any world moves (the env stays consistent): an action not of shape
``(num_envs, act_dim)`` or with a NaN in any world raises :class:`sim_node.world.CommandError`; a reset
start that is not a finite state inside the box around the goal, and ``max_episode_steps < 1``, a ValueError.

Every step's info carries ``state`` (a copy of the world's state), as :class:`training.env.BirotorEnv`'s
does. All worlds share one configuration (initial-state distribution, observation, reward scale):
``env_method`` and ``set_attr`` apply to all of them, and a subset of ``indices`` is refused (a
``DummyVecEnv`` of :func:`training.env.make_env` configures its envs apart); the batch's own methods
(``reset``, ``step``, ...) are not ``env_method`` targets. After :meth:`close`, ``reset`` and ``step``
raise ``RuntimeError``.

Each finished episode's info also carries ``episode = {"r": return, "l": length,
"t": wall seconds}`` (what SB3's ``Monitor`` adds), with the *unscaled* thesis return,
so that SB3's ``ep_info_buffer`` and the best-model selection see the thesis's numbers.
``reward_scale`` multiplies only the rewards handed to the learner (a positive
constant does not change the optimal policy; it keeps the value targets O(10) so the
value loss does not dominate PPO's global gradient-norm clip).
"""

from __future__ import annotations

import time
from collections.abc import Sequence
from typing import Any

import gymnasium as gym
import numpy as np
from gymnasium.utils import seeding
from stable_baselines3.common.vec_env import VecEnv

from sim_node.params import SimConfig, VehicleParams
from sim_node.task import EPISODE_STEPS, InitialStateDistribution, RewardWeights, hover_action, out_of_box, reward
from sim_node.world import CommandError, World
from training.env import (
    InitialStates,
    action_space,
    check_max_episode_steps,
    given_start,
    observation_space,
)
from training.observation import action_to_command, build_observation, check_action, check_obs_mode


class BirotorVecEnv(InitialStates, VecEnv):
    """``num_envs`` worlds, one process; see the module docstring."""

    def __init__(
        self,
        num_envs: int,
        vehicle: VehicleParams | None = None,
        distribution: InitialStateDistribution | None = None,
        obs: str = "state",
        config: SimConfig | None = None,
        weights: RewardWeights | None = None,
        reward_scale: float = 1.0,
        max_episode_steps: int = EPISODE_STEPS,
    ) -> None:
        # any integer, numpy's too, but not a bool
        if isinstance(num_envs, (bool, np.bool_)) or not isinstance(num_envs, (int, np.integer)) or num_envs < 1:
            raise ValueError(f"num_envs must be an integer >= 1, got {num_envs!r}")
        num_envs = int(num_envs)
        if not (np.isfinite(reward_scale) and reward_scale > 0):
            raise ValueError(f"reward_scale must be a positive finite number, got {reward_scale!r}")
        self.vehicle = vehicle or VehicleParams.no_tail()
        self.distribution = distribution or InitialStateDistribution.vanilla(3.0)
        self.obs_mode = check_obs_mode(obs)
        self.weights = weights or RewardWeights.for_vehicle(self.vehicle)
        self.reward_scale = float(reward_scale)
        self.max_episode_steps = check_max_episode_steps(max_episode_steps)
        self.render_mode = None
        self.worlds = [World(self.vehicle, config) for _ in range(num_envs)]
        self._hover = hover_action(self.vehicle)
        self._rngs: list[np.random.Generator | None] = [None] * num_envs
        self._states = np.zeros((num_envs, self.vehicle.state_dim))
        self._speeds = np.zeros((num_envs, 2))
        self._prev = np.tile(self._hover, (num_envs, 1))
        self._steps = np.zeros(num_envs, dtype=int)
        self._returns = np.zeros(num_envs)
        self._actions: np.ndarray | None = None
        self._t0 = time.time()
        super().__init__(num_envs, observation_space(self.vehicle, obs), action_space(self.vehicle))

    # --- helpers ------------------------------------------------------------------------
    def _reset_one(self, i: int, options: dict[str, Any] | None = None) -> None:
        rng = self._rngs[i]
        if rng is None:
            rng, _ = seeding.np_random(None)
            self._rngs[i] = rng
        start = given_start(self.vehicle, options)  # as BirotorEnv.reset: a given start, the rng untouched
        if start is None:
            start = self.distribution.sample(rng, self.vehicle)
        self._states[i] = self.worlds[i].reset(start)
        self._speeds[i] = self.worlds[i].motors.speed
        self._prev[i] = self._hover
        self._steps[i] = 0
        self._returns[i] = 0.0

    def _obs(self, rows: slice | np.ndarray = slice(None)) -> np.ndarray:
        o = build_observation(self._states[rows], self._speeds[rows], self._prev[rows], self.obs_mode)
        return o.astype(np.float32)

    # --- VecEnv API ---------------------------------------------------------------------
    def reset(self) -> np.ndarray:
        options = list(self._options)
        self._check_open()
        for i, opt in enumerate(options[: self.num_envs]):  # a bad start is refused before any world moves
            try:
                given_start(self.vehicle, opt or None)  # as BirotorEnv.reset: known options, a finite start in the box
            except ValueError as exc:
                raise ValueError(f"reset options of world {i}: {exc}") from None
        for i, seed in enumerate(self._seeds):
            if seed is not None:
                self._rngs[i], _ = seeding.np_random(seed)
            self._reset_one(i, options[i] if i < len(options) else None)
        self._reset_seeds()
        self._reset_options()
        self.reset_infos = [{"state": self._states[i].copy()} for i in range(self.num_envs)]  # BirotorEnv's info
        return self._obs()

    def step_async(self, actions: np.ndarray) -> None:
        self._check_open()
        self._actions = None  # a refused action leaves no earlier one behind
        self._actions = check_action(actions, self.vehicle, self.num_envs)  # CommandError: (num_envs, act_dim)

    def step_wait(self):
        if self._actions is None:
            raise RuntimeError("step_wait called without step_async")
        a, cmd = action_to_command(self._actions, self.vehicle)
        self._actions = None
        # World.step's own check (a non-finite command) for all worlds at once, before any world moves:
        # a refusal midway would leave the first worlds stepped and _steps/_returns/_prev behind them.
        if not np.isfinite(cmd).all():
            bad = np.flatnonzero(~np.isfinite(cmd).all(axis=1)).tolist()
            raise CommandError(f"action of world(s) {bad} has a non-finite value: {self._actions_repr(a, bad)}; "
                               "no world was stepped")
        for i, world in enumerate(self.worlds):
            self._states[i] = world.step(cmd[i])
            self._speeds[i] = world.motors.speed
        self._prev[:] = a
        self._steps += 1
        r = reward(self._states, a, self.vehicle, self.weights)
        self._returns += r
        terminated = np.asarray(out_of_box(self._states), dtype=bool)
        truncated = (self._steps >= self.max_episode_steps) & ~terminated
        done = terminated | truncated
        obs = self._obs()
        states = self._states.copy()  # BirotorEnv's step info, one row each (views of one copy)
        infos: list[dict[str, Any]] = [{"state": states[i]} for i in range(self.num_envs)]
        for j in np.flatnonzero(done):
            k = int(j)
            infos[k].update({
                "terminal_observation": obs[k].copy(),
                "TimeLimit.truncated": bool(truncated[k]),
                "episode": {"r": float(self._returns[k]), "l": int(self._steps[k]), "t": time.time() - self._t0},
            })
            self._reset_one(k)
            obs[k] = self._obs(np.array([k]))[0]
        return obs, (r * self.reward_scale).astype(np.float32), done, infos

    @staticmethod
    def _actions_repr(a: np.ndarray, rows: list[int]) -> str:
        return ", ".join(f"{i}: {a[i].tolist()}" for i in rows[:4]) + (" ..." if len(rows) > 4 else "")

    def close(self) -> None:
        self.worlds = []

    def _check_open(self) -> None:
        if not self.worlds:
            raise RuntimeError("BirotorVecEnv is closed: make a new one")

    def _indices(self, indices) -> Sequence[int]:
        if indices is None:
            return range(self.num_envs)
        if isinstance(indices, int):
            return [indices]
        return indices

    def _all_worlds(self, what: str, indices) -> Sequence[int]:
        """The indices, which for a change must be all the worlds: they share one configuration (one
        initial-state distribution, one observation), so a change to some of them only, as DummyVecEnv
        would make it, is refused rather than applied to all."""
        chosen = self._indices(indices)
        if sorted(int(i) for i in chosen) != list(range(self.num_envs)):
            raise ValueError(f"{what} with indices={list(chosen)}: BirotorVecEnv's {self.num_envs} worlds share one "
                             "configuration, so it applies to all of them (indices=None); use a DummyVecEnv of "
                             "training.env.make_env for worlds configured apart")
        return chosen

    # Attribute access goes to this object: all worlds share one configuration.
    def get_attr(self, attr_name: str, indices=None) -> list[Any]:
        return [getattr(self, attr_name) for _ in self._indices(indices)]

    def set_attr(self, attr_name: str, value: Any, indices=None) -> None:
        self._all_worlds(f"set_attr({attr_name!r})", indices)
        setattr(self, attr_name, value)

    # VecEnv methods of the whole batch: env_method("reset") on a DummyVecEnv resets each env and returns
    # its (obs, info); called here it would reset the whole batch once per world.
    _BATCH_METHODS = frozenset({"reset", "step", "step_async", "step_wait", "close", "seed", "render",
                                "env_method", "get_attr", "set_attr", "get_images"})

    def env_method(self, method_name: str, *method_args, indices=None, **method_kwargs) -> list[Any]:
        if method_name in self._BATCH_METHODS:
            raise ValueError(f"env_method({method_name!r}): BirotorVecEnv has no per-world {method_name}; call "
                             f"vec_env.{method_name}() on the batch itself")
        chosen = self._all_worlds(f"env_method({method_name!r})", indices)
        result = getattr(self, method_name)(*method_args, **method_kwargs)
        return [result for _ in chosen]

    def get_images(self) -> list[Any]:
        raise NotImplementedError(
            "BirotorVecEnv renders no frames (render_mode None); for videos use "
            "DummyVecEnv([lambda: make_env(render_mode='rgb_array')]) with VecVideoRecorder (training.env.make_env)")

    def env_is_wrapped(self, wrapper_class: type[gym.Wrapper], indices=None) -> list[bool]:
        """No wrappers, except that each world's episode ends carry ``episode`` infos as SB3's ``Monitor``
        adds them (the unscaled thesis return): True for ``Monitor``, so that SB3's ``evaluate_policy``
        takes those returns (instead of warning and summing the scaled rewards)."""
        from stable_baselines3.common.monitor import Monitor

        return [issubclass(Monitor, wrapper_class) for _ in self._indices(indices)]
