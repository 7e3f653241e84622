"""``birotor train``: PPO training of a bi-rotor policy (thesis ch. 5.2; SPEC section 4).

Writes into ``--out``: ``policy.npz`` + ``policy.json`` (the best parameters by ``--select``:
the mean return of the last 20 training episodes, the default, or deterministic episodes from
validation starts; a run too short to score any exports its final parameters, the score null),
loadable by ``controller_nodes.policy``; ``best_model.zip`` (those parameters) and
``final_model.zip`` (stable-baselines3), ``checkpoints/`` (for ``--resume``; also written at
Ctrl-C), ``tb/`` (TensorBoard) and ``config.json`` (the configuration used, the steps trained).

A folder holding another run's outputs is refused, as ``ros2 bag record -o`` refuses an
existing folder, unless ``--resume`` continues a checkpoint inside it or ``--overwrite`` is given
(which deletes only the outputs of a folder recognisably a training run's).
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
    except (ValueError, OverflowError) as exc:
        raise argparse.ArgumentTypeError(f"not an integer: {text!r}") from exc
    if value < 1 or value != float(text):
        raise argparse.ArgumentTypeError(f"must be a positive integer, got {text!r}")
    return value


def _seed(text: str) -> int:
    from training.ppo import SEED_MAX  # here, not at the top: torch loads only for a command that trains

    try:
        value = int(text)
    except ValueError as exc:
        raise argparse.ArgumentTypeError(f"not an integer: {text!r}") from exc
    if not 0 <= value <= SEED_MAX:
        raise argparse.ArgumentTypeError(f"must be an integer from 0 to {SEED_MAX}, got {text!r}")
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
                        help="env steps (default: thesis budget times --budget: 1e7, curriculum 1.075e8); rounded "
                             "up to whole rollouts (--n-envs x 256 steps), and config.json records the count trained")
    parser.add_argument("--budget", type=_fraction, default=None,
                        help="fraction of the thesis budget (scales the curriculum schedule); default 1; not with "
                             "--timesteps")
    parser.add_argument("--seed", type=_seed, default=0, help="seed of PPO and of the initial states (default 0)")
    parser.add_argument("--obs", choices=list(OBS_MODES), default="state",
                        help="observation: the error state (thesis), + rotor speeds, or + previous action")
    parser.add_argument("--n-envs", type=_positive_int, default=32, help="worlds stepped per call (default 32)")
    parser.add_argument("--gamma", type=float, default=0.99,
                        help="discount factor (default 0.99, stable-baselines3's; 0.995 looks 2 s ahead)")
    parser.add_argument("--init", choices=["none", "pd"], default="none",
                        help="pd: clone the tuned PD (behaviour cloning) before PPO (training.warmstart); "
                             "not with --resume")
    parser.add_argument("--log-std-init", type=float, default=-0.5,
                        help="initial log std of the Gaussian policy, normalized units (default -0.5); with "
                             "--resume it must be the checkpoint run's")
    parser.add_argument("--sde", action="store_true",
                        help="generalized state-dependent exploration (stable-baselines3's use_sde): noise that is "
                             "a function of the state, redrawn every --sde-sample-freq steps; use with "
                             "--log-std-init -2")
    parser.add_argument("--sde-sample-freq", type=int, default=None,
                        help="with --sde only: steps between new noise weights, -1 once per rollout (default 4)")
    parser.add_argument("--stage-std", choices=("every", "first", "none"), default="every",
                        help="curriculum only: the stage boundaries at which the exploration std is set back to "
                             "--log-std-init: every one (default), only the first (leaving p_max 0, where hovering "
                             "shrinks it to ~0.01), or none")
    parser.add_argument("--learning-rate", type=float, default=3e-4, help="Adam step size (default 3e-4)")
    parser.add_argument("--lr-schedule", choices=["constant", "linear"], default="constant",
                        help="linear: anneal the step size to 0 over the run (the curriculum: over each stage); "
                             "default constant")
    parser.add_argument("--select", choices=["return20", "eval", "settling"], default="return20",
                        help="best parameters by the last 20 training episodes' mean return (thesis 5.2.2, default), "
                             "or by deterministic episodes from 50 fixed validation starts every 250k steps (the "
                             "rollout ends that far apart, the untrained first one not scored; the end of training "
                             "only in a run too short for any): their mean return (eval) or mean 2 %% settling "
                             "time of |p|/|p0| (settling, Case 2's figure)")
    parser.add_argument("--target-kl", type=float, default=None,
                        help="stop an update's epochs once the approximate KL exceeds 1.5x this (default: off)")
    parser.add_argument("--checkpoint-every", type=_positive_int, default=1_000_000, metavar="STEPS",
                        help="env steps between checkpoints in OUT/checkpoints (default 1e6; Ctrl-C also saves one)")
    parser.add_argument("--out", type=Path, default=None,
                        help="output directory (default runs/train/<strategy>_<tail|notail>_<obs>[_pdinit][_sde]"
                             "_s<seed>); one holding another run's outputs is refused (as `ros2 bag record -o` "
                             "refuses an existing folder): see --resume and --overwrite")
    parser.add_argument("--overwrite", action="store_true",
                        help="replace the outputs of an earlier run in --out (they are deleted first); a folder "
                             "that is not recognisably a training run's (config.json of `birotor train`, or a "
                             "policy.json) is refused, nothing deleted")
    parser.add_argument("--resume", type=Path, default=None,
                        help="continue a stable-baselines3 checkpoint (OUT/final_model.zip, OUT/best_model.zip or "
                             "OUT/checkpoints/ppo_<steps>_steps.zip, which Ctrl-C also writes) to --timesteps; "
                             "--strategy, --tail, --obs, --sde and --log-std-init must be the checkpoint run's, the "
                             "other options apply from the first update on; with --out its own run folder the run "
                             "goes on in place")
    parser.add_argument("--no-progress", action="store_true",
                        help="no progress bar (the [train] log lines every 200k steps stay)")


def run(args: argparse.Namespace) -> int:
    import math

    from training.ppo import DEFAULT_SDE_SAMPLE_FREQ, SELECTION_KEY, TrainConfig, train

    # Contradictory options (--budget with --timesteps, --sde-sample-freq without --sde, --init pd with
    # --resume) are refused by TrainConfig and train, before anything is written: one-line errors.
    config = TrainConfig(
        strategy=args.strategy,
        tail=args.tail,
        obs=args.obs,
        seed=args.seed,
        timesteps=args.timesteps,
        budget=args.budget if args.budget is not None else 1.0,
        n_envs=args.n_envs,
        gamma=args.gamma,
        init=args.init,
        log_std_init=args.log_std_init,
        use_sde=args.sde,
        sde_sample_freq=args.sde_sample_freq if args.sde_sample_freq is not None else DEFAULT_SDE_SAMPLE_FREQ,
        learning_rate=args.learning_rate,
        lr_schedule=args.lr_schedule,
        stage_reset_std=args.stage_std,
        target_kl=args.target_kl,
        select=args.select,
        checkpoint_every=args.checkpoint_every,
        batch_size=min(2048, args.n_envs * 256),
        command=["birotor", "train", *sys.argv[2:]] if sys.argv[1:2] == ["train"] else ["birotor", "train"],
    )
    out = args.out or Path("runs/train") / (
        f"{args.strategy}_{'tail' if args.tail else 'notail'}_{args.obs.replace('+', '_')}"
        f"{'_pdinit' if args.init == 'pd' else ''}{'_sde' if args.sde else ''}_s{args.seed}"
    )
    result = train(config, out, resume=args.resume, progress=not args.no_progress, overwrite=args.overwrite)
    # The score --select ranked by, under the name the policy file records it (training.ppo.SELECTION_KEY).
    score = f"{result.best_mean_return:.3f}" if math.isfinite(result.best_mean_return) else \
        "none (nothing scored: the final parameters were exported)"
    print(f"done: {result.timesteps} steps; {SELECTION_KEY[config.select]} {score}; policy {result.policy_path}")
    return 0
