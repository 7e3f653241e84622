"""``birotor bench train``: env steps per second of our training pipeline beside stable-baselines3's.

All sides learn on the same environment (the same ``World``, reward and termination)
for about ``--steps`` env steps, in this process, one torch thread:

* **ours**: :class:`training.vec_env.BirotorVecEnv` (``--n-envs`` worlds per call, numpy
  vectorized observation/reward) with the PPO settings of ``birotor train``
  (:func:`training.ppo.make_model`: the tanh-mean 64-64 policy, 32 x 256 steps per rollout,
  batch 2048, 10 epochs, reward scale 0.01);
* **SB3, same settings** (the ratio that compares the pipelines): SB3's own env pipeline,
  ``make_vec_env`` (a ``DummyVecEnv`` of ``--n-envs`` gymnasium envs, each in ``Monitor``, the
  learner's reward scaled by gymnasium's ``TransformReward``), under the very same PPO model;
* **SB3 default**, for reference: ``PPO("MlpPolicy", make_vec_env(...))`` with everything at
  its default (one env; n_steps 2048, batch 64, 10 epochs: about 8x more gradient steps per
  sample, so its ratio also measures the batch size).

It also reports raw env throughput (random actions, no learning): one gymnasium env,
SB3's ``DummyVecEnv`` of ``--n-envs`` such envs, and ours. Wall-clock figures depend on the
load of the machine; run all sides in the same invocation to compare them.
"""

from __future__ import annotations

import argparse
import json
import time
from typing import SupportsFloat

import numpy as np


def configure(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--steps", type=int, default=20_000, help="env steps per training measurement (default 20000)")
    parser.add_argument("--tail", action="store_true", help="the tailed vehicle")
    parser.add_argument("--n-envs", type=int, default=32,
                        help="worlds in our VecEnv, envs in SB3's DummyVecEnv (default 32)")
    parser.add_argument("--json", action="store_true", help="print one JSON object instead of a table")


def _env_rate(step, n_calls: int, per_call: int) -> float:
    t = time.perf_counter()
    for _ in range(n_calls):
        step()
    return n_calls * per_call / (time.perf_counter() - t)


def run(args: argparse.Namespace) -> int:
    if args.steps < 1000:
        raise ValueError(f"--steps must be at least 1000, got {args.steps}")
    if args.n_envs < 1:
        raise ValueError(f"--n-envs must be >= 1, got {args.n_envs}")
    import gymnasium as gym
    import torch
    from stable_baselines3 import PPO
    from stable_baselines3.common.env_util import make_vec_env
    from stable_baselines3.common.logger import Logger

    from training.env import distribution_for, make_env
    from training.ppo import TrainConfig, make_model
    from training.ppo import make_vec_env as make_our_vec_env

    torch.set_num_threads(1)
    vehicle_tail = bool(args.tail)
    config = TrainConfig(strategy="vanilla", tail=vehicle_tail, n_envs=args.n_envs,
                         batch_size=min(2048, args.n_envs * 256), timesteps=args.steps)

    def sb3_env():
        return make_env(config.vehicle, distribution_for("vanilla"))

    def scaled(reward: SupportsFloat) -> SupportsFloat:  # what our VecEnv hands the learner (reward_scale)
        return float(reward) * config.reward_scale

    rng = np.random.default_rng(0)
    # --- raw env throughput ---------------------------------------------------------------
    single = sb3_env()
    single.reset(seed=0)
    act = rng.uniform(-1, 1, (config.vehicle.command_dim,)).astype(np.float32)

    def single_step():
        _, _, term, trunc, _ = single.step(act)
        if term or trunc:
            single.reset()

    dummy = make_vec_env(sb3_env, n_envs=args.n_envs, seed=0)
    dummy.reset()
    ours = make_our_vec_env(config)
    ours.reset()
    oact = np.tile(act, (args.n_envs, 1))
    calls = max(1, 4000 // args.n_envs)
    raw = {
        "gym_env": _env_rate(single_step, 4000, 1),
        "sb3_dummy_vec_env": _env_rate(lambda: dummy.step(oact), calls, args.n_envs),
        "ours_vec_env": _env_rate(lambda: ours.step(oact), calls, args.n_envs),
    }

    # --- PPO training throughput ----------------------------------------------------------
    model = make_model(config, ours, tensorboard_log=None)
    t = time.perf_counter()
    model.learn(total_timesteps=args.steps)
    ours_rate = model.num_timesteps / (time.perf_counter() - t)
    ours_steps = model.num_timesteps

    def scale_reward(env: gym.Env) -> gym.Env:
        return gym.wrappers.TransformReward(env, scaled)

    same_env = make_vec_env(sb3_env, n_envs=args.n_envs, seed=config.seed, wrapper_class=scale_reward)
    same = make_model(config, same_env, tensorboard_log=None)  # type: ignore[arg-type]  # any VecEnv
    t = time.perf_counter()
    same.learn(total_timesteps=args.steps)
    same_rate = same.num_timesteps / (time.perf_counter() - t)

    sb3 = PPO("MlpPolicy", make_vec_env(sb3_env, n_envs=1, seed=0), seed=0, device="cpu", verbose=0)
    sb3.set_logger(Logger(None, []))  # SB3 would make an empty /tmp/SB3-<date> folder for its default logger
    t = time.perf_counter()
    sb3.learn(total_timesteps=args.steps)
    sb3_rate = sb3.num_timesteps / (time.perf_counter() - t)

    targets = {"ours_at_least_5000": ours_rate >= 5000, "at_least_2x_sb3_default": ours_rate >= 2 * sb3_rate,
               "at_least_2x_sb3_same_settings": ours_rate >= 2 * same_rate}
    result = {
        "tail": vehicle_tail,
        "train_steps_per_s": {"ours": ours_rate, "sb3_same_settings": same_rate, "sb3_default": sb3_rate},
        "train_steps": {"ours": ours_steps, "sb3_same_settings": same.num_timesteps, "sb3_default": sb3.num_timesteps},
        "settings": {name: {"n_envs": m.n_envs, "n_steps": m.n_steps, "batch_size": m.batch_size,
                            "n_epochs": m.n_epochs, "gamma": m.gamma, "policy": type(m.policy).__name__}
                     for name, m in (("ours", model), ("sb3_same_settings", same), ("sb3_default", sb3))},
        "speedup": ours_rate / same_rate,
        "speedup_vs_sb3_default": ours_rate / sb3_rate,
        "env_steps_per_s": raw,
        "env_speedup": raw["ours_vec_env"] / raw["sb3_dummy_vec_env"],
        # Issue 5's target: >= 2x "stable-baselines3's default pipeline" (PPO("MlpPolicy", env) on its default
        # DummyVecEnv); the same-settings ratio says how much of that is the pipeline rather than the batch size.
        "targets": targets,
    }
    if args.json:
        print(json.dumps(result))
        return 0
    batch = f"{args.n_envs} x {config.n_steps} steps per rollout, batch {config.batch_size}"
    print(f"PPO training, {'with' if vehicle_tail else 'without'} tail (env steps per second, learning included):")
    print(f"  {'ours (BirotorVecEnv, ' + batch + ')':74s} {ours_rate:8.0f}  ({ours_steps} steps)")
    print(f"  {'SB3 same settings (DummyVecEnv, ' + batch + ')':74s} {same_rate:8.0f}  ({same.num_timesteps} steps)")
    print(f"  {'speedup, same settings (the pipeline alone)':74s} {ours_rate / same_rate:8.2f}x")
    print(f"  {'SB3 default (DummyVecEnv, 1 env, n_steps 2048, batch 64)':74s} {sb3_rate:8.0f}  "
          f"({sb3.num_timesteps} steps)")
    print(f"  {'speedup over the default pipeline (batch sizes included)':74s} {ours_rate / sb3_rate:8.2f}x")
    print(f"env only (random actions, no learning; {args.n_envs} envs per vector env):")
    for name, rate in raw.items():
        print(f"  {name:74s} {rate:8.0f}")
    print(f"  {'speedup, ours_vec_env / sb3_dummy_vec_env':74s} {raw['ours_vec_env'] / raw['sb3_dummy_vec_env']:8.1f}x")
    for name, met in (("ours >= 5000 env steps/s", targets["ours_at_least_5000"]),
                      ("ours >= 2x SB3's default pipeline (issue 5)", targets["at_least_2x_sb3_default"])):
        print(f"  {'PASS' if met else 'FAIL'}  {name}")
    verdict = "at least" if targets["at_least_2x_sb3_same_settings"] else "below"
    print(f"  info  with the same PPO settings ours is {verdict} 2x SB3's ({ours_rate / same_rate:.2f}x; not a target)")
    return 0
