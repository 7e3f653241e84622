"""``birotor bench train``: env steps per second of our training pipeline beside SB3's defaults.

Both sides learn on the same environment (the same ``World``, reward and termination)
for about ``--steps`` env steps, in this process, one torch thread:

* **ours**: :class:`training.vec_env.BirotorVecEnv` (``--n-envs`` worlds per call, numpy
  vectorized observation/reward) with the PPO settings of ``birotor train``
  (:class:`training.ppo.TrainConfig`: 32 x 256 steps per rollout, batch 2048, 10 epochs);
* **SB3 default**: ``PPO("MlpPolicy", make_vec_env(...))`` with everything at its default
  (one env in a ``DummyVecEnv`` with ``Monitor``; n_steps 2048, batch 64, 10 epochs).

It also reports raw env throughput (random actions, no learning): one gymnasium env,
SB3's ``DummyVecEnv`` of that env, and ours. Wall-clock figures depend on the load of
the machine; run both sides in the same invocation to compare them.
"""

from __future__ import annotations

import argparse
import json
import time

import numpy as np

HELP = "env steps/s of our PPO pipeline vs stable-baselines3's default DummyVecEnv"


def configure(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--steps", type=int, default=20_000, help="env steps per training measurement (default 20000)")
    parser.add_argument("--tail", action="store_true", help="the tailed vehicle")
    parser.add_argument("--n-envs", type=int, default=32, help="worlds in our VecEnv (default 32)")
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
    import torch
    from stable_baselines3 import PPO
    from stable_baselines3.common.env_util import make_vec_env

    from training.env import distribution_for, make_env
    from training.ppo import TrainConfig, make_model
    from training.ppo import make_vec_env as make_our_vec_env

    torch.set_num_threads(1)
    vehicle_tail = bool(args.tail)
    config = TrainConfig(strategy="vanilla", tail=vehicle_tail, n_envs=args.n_envs,
                         batch_size=min(2048, args.n_envs * 256), timesteps=args.steps)

    def sb3_env():
        return make_env(config.vehicle, distribution_for("vanilla"))

    rng = np.random.default_rng(0)
    # --- raw env throughput ---------------------------------------------------------------
    single = sb3_env()
    single.reset(seed=0)
    act = rng.uniform(-1, 1, (config.vehicle.command_dim,)).astype(np.float32)

    def single_step():
        _, _, term, trunc, _ = single.step(act)
        if term or trunc:
            single.reset()

    dummy = make_vec_env(sb3_env, n_envs=1, seed=0)
    dummy.reset()
    dact = act[None, :]
    ours = make_our_vec_env(config)
    ours.reset()
    oact = np.tile(act, (args.n_envs, 1))
    raw = {
        "gym_env": _env_rate(single_step, 4000, 1),
        "sb3_dummy_vec_env": _env_rate(lambda: dummy.step(dact), 4000, 1),
        "ours_vec_env": _env_rate(lambda: ours.step(oact), max(1, 4000 // args.n_envs), args.n_envs),
    }

    # --- PPO training throughput ----------------------------------------------------------
    model = make_model(config, ours, tensorboard_log=None)
    t = time.perf_counter()
    model.learn(total_timesteps=args.steps)
    ours_rate = model.num_timesteps / (time.perf_counter() - t)
    ours_steps = model.num_timesteps

    sb3 = PPO("MlpPolicy", make_vec_env(sb3_env, n_envs=1, seed=0), seed=0, device="cpu", verbose=0)
    t = time.perf_counter()
    sb3.learn(total_timesteps=args.steps)
    sb3_rate = sb3.num_timesteps / (time.perf_counter() - t)

    result = {
        "tail": vehicle_tail,
        "train_steps_per_s": {"ours": ours_rate, "sb3_default": sb3_rate},
        "train_steps": {"ours": ours_steps, "sb3_default": sb3.num_timesteps},
        "speedup": ours_rate / sb3_rate,
        "env_steps_per_s": raw,
        "targets": {"ours_at_least_5000": ours_rate >= 5000, "speedup_at_least_2": ours_rate >= 2 * sb3_rate},
    }
    if args.json:
        print(json.dumps(result))
        return 0
    print(f"PPO training, {'with' if vehicle_tail else 'without'} tail (env steps per second, learning included):")
    print(f"  ours ({args.n_envs} worlds/VecEnv, batch {config.batch_size}) {ours_rate:10.0f}  ({ours_steps} steps)")
    print(f"  SB3 default (DummyVecEnv, 1 env)  {sb3_rate:10.0f}  ({sb3.num_timesteps} steps)")
    print(f"  speedup                            {ours_rate / sb3_rate:10.1f}x   (targets: >= 5000/s, >= 2x)")
    print("env only (random actions, no learning):")
    for name, rate in raw.items():
        print(f"  {name:32s} {rate:10.0f}")
    return 0
