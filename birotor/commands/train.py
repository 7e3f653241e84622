"""``birotor train``: PPO training of a bi-rotor policy (thesis ch. 5.2; SPEC section 4).

Writes into ``--out``: ``policy.npz`` + ``policy.json`` (best parameters by the mean
return of the last 20 episodes, loadable by ``controller_nodes.policy``),
``best_model.zip`` and ``final_model.zip`` (stable-baselines3), ``checkpoints/``
(for ``--resume``), ``tb/`` (TensorBoard) and ``config.json``.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from training.observation import OBS_MODES

HELP = "PPO training (vanilla, curriculum, point-to-point)"


def _positive_int(text: str) -> int:
    try:
        value = int(float(text))  # accept 1e7
    except ValueError as exc:
        raise argparse.ArgumentTypeError(f"not an integer: {text!r}") from exc
    if value < 1 or value != float(text):
        raise argparse.ArgumentTypeError(f"must be a positive integer, got {text!r}")
    return value


def _fraction(text: str) -> float:
    try:
        value = float(text)
    except ValueError as exc:
        raise argparse.ArgumentTypeError(f"not a number: {text!r}") from exc
    if not value > 0 or value != value or value == float("inf"):
        raise argparse.ArgumentTypeError(f"must be a positive fraction, got {text!r}")
    return value


def configure(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--strategy", choices=["vanilla", "curriculum", "p2p"], required=True,
                        help="initial-state distribution: vanilla (p_max 3), curriculum (Table 6.4), p2p (+-2, 0)")
    parser.add_argument("--tail", action="store_true", help="the tailed vehicle")
    parser.add_argument("--timesteps", type=_positive_int, default=None,
                        help="env steps (default: thesis budget times --budget: 1e7, curriculum 1.075e8)")
    parser.add_argument("--budget", type=_fraction, default=1.0,
                        help="fraction of the thesis budget (scales the curriculum schedule); default 1")
    parser.add_argument("--seed", type=int, default=0, help="seed of PPO and of the initial states (default 0)")
    parser.add_argument("--obs", choices=list(OBS_MODES), default="state",
                        help="observation: the error state (thesis), + rotor speeds, or + previous action")
    parser.add_argument("--n-envs", type=_positive_int, default=32, help="worlds stepped per call (default 32)")
    parser.add_argument("--gamma", type=float, default=0.99,
                        help="discount factor (default 0.99, stable-baselines3's; 0.995 looks 2 s ahead)")
    parser.add_argument("--init", choices=["none", "pd"], default="none",
                        help="pd: clone the tuned PD (behaviour cloning) before PPO (training.warmstart)")
    parser.add_argument("--log-std-init", type=float, default=-0.5,
                        help="initial log std of the Gaussian policy, normalized units (default -0.5)")
    parser.add_argument("--sde", action="store_true",
                        help="generalized state-dependent exploration (stable-baselines3's use_sde): noise that is "
                             "a function of the state, redrawn every --sde-sample-freq steps; use with "
                             "--log-std-init -2")
    parser.add_argument("--sde-sample-freq", type=int, default=4,
                        help="with --sde: steps between new noise weights, -1 once per rollout (default 4)")
    parser.add_argument("--learning-rate", type=float, default=3e-4, help="Adam step size (default 3e-4)")
    parser.add_argument("--lr-schedule", choices=["constant", "linear"], default="constant",
                        help="linear: anneal the step size to 0 over the run (the curriculum: over each stage); "
                             "default constant")
    parser.add_argument("--select", choices=["return20", "eval", "settling"], default="return20",
                        help="best parameters by the last 20 training episodes' mean return (thesis 5.2.2, default), "
                             "or by deterministic episodes from 50 fixed validation starts every 250k steps: their "
                             "mean return (eval) or mean 2 %% settling time of |p|/|p0| (settling, Case 2's figure)")
    parser.add_argument("--target-kl", type=float, default=None,
                        help="stop an update's epochs once the approximate KL exceeds 1.5x this (default: off)")
    parser.add_argument("--out", type=Path, default=None, help="output directory (default runs/train/<name>)")
    parser.add_argument("--resume", type=Path, default=None, help="continue from a checkpoint .zip")
    parser.add_argument("--no-progress", action="store_true", help="no progress bar")


def run(args: argparse.Namespace) -> int:
    from training.ppo import SELECTION_KEY, TrainConfig, train

    config = TrainConfig(
        strategy=args.strategy,
        tail=args.tail,
        obs=args.obs,
        seed=args.seed,
        timesteps=args.timesteps,
        budget=args.budget,
        n_envs=args.n_envs,
        gamma=args.gamma,
        init=args.init,
        log_std_init=args.log_std_init,
        use_sde=args.sde,
        sde_sample_freq=args.sde_sample_freq,
        learning_rate=args.learning_rate,
        lr_schedule=args.lr_schedule,
        target_kl=args.target_kl,
        select=args.select,
        batch_size=min(2048, args.n_envs * 256),
        command=["birotor", "train", *sys.argv[2:]] if sys.argv[1:2] == ["train"] else ["birotor", "train"],
    )
    out = args.out or Path("runs/train") / (
        f"{args.strategy}_{'tail' if args.tail else 'notail'}_{args.obs.replace('+', '_')}"
        f"{'_pdinit' if args.init == 'pd' else ''}{'_sde' if args.sde else ''}_s{args.seed}"
    )
    print(f"training {config.strategy} {'with' if config.tail else 'without'} tail, obs={config.obs}, "
          f"{config.total_timesteps} steps, seed {config.seed} -> {out}", flush=True)
    result = train(config, out, resume=args.resume, progress=not args.no_progress)
    # The score --select ranked by, under the name the policy file records it (training.ppo.SELECTION_KEY).
    print(f"done: {result.timesteps} steps; {SELECTION_KEY[config.select]} {result.best_mean_return:.3f}; "
          f"policy {result.policy_path}")
    return 0
