"""``birotor train``: PPO training of a bi-rotor policy (thesis ch. 5.2; SPEC section 4).

Writes into ``--out``: ``policy.npz`` + ``policy.json`` (the best parameters by ``--select``:
the mean return of the last 20 training episodes, the default, or deterministic episodes from
validation starts; a run too short to score any exports its final parameters, the score null),
loadable by ``controller_nodes.policy``; ``best_model.zip`` (those parameters) and
``final_model.zip`` (stable-baselines3), ``checkpoints/`` (for ``--resume``; also written at
Ctrl-C), ``tb/`` (TensorBoard) and ``config.json`` (the configuration used, the steps trained).

A folder holding another run's outputs is refused, as ``ros2 bag record -o`` refuses an
existing folder, unless ``--resume`` continues a checkpoint of that very run (``--out`` its run
folder) or ``--overwrite`` is given (which deletes only the outputs of a folder recognisably a
training run's, and of ``checkpoints/`` and ``tb/`` only what a run writes there).

SIGINT (Ctrl-C) and SIGTERM stop a run after the current step with a checkpoint (exit 130 and 143);
before training starts (while the model is built or warm-started) they stop it at once, nothing written.
"""

from __future__ import annotations

import argparse
import re
import signal
import sys
import threading
from pathlib import Path
from typing import Any

from training import SEED_MAX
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
                        help="replace the outputs of an earlier run in --out, deleted once the new model is built: "
                             "config.json, policy.npz, policy.json, stage<k>_policy.*, best_model.zip, "
                             "final_model.zip, warm_start.json, the checkpoints/ppo_<steps>_steps.zip and the "
                             "TensorBoard run folders tb/<strategy>_<tail|notail>_<N>/ (their event files); other "
                             "files in checkpoints/ and tb/ are kept, a symbolic link is removed as a link (one "
                             "as checkpoints/ or tb/ is kept). A folder that is not recognisably a training run's "
                             "(config.json of `birotor train`, or a policy.json) is refused, nothing deleted")
    parser.add_argument("--resume", type=Path, default=None,
                        help="continue a stable-baselines3 checkpoint (OUT/final_model.zip, OUT/best_model.zip or "
                             "OUT/checkpoints/ppo_<steps>_steps.zip, which Ctrl-C and SIGTERM also write; or a run "
                             "folder OUT: its checkpoint with the most steps) to --timesteps; "
                             "--strategy, --tail, --obs, --sde and --log-std-init must be the checkpoint run's, the "
                             "other options apply from the first update on; with --out its own run folder the run "
                             "goes on in place")
    parser.add_argument("--no-progress", action="store_true",
                        help="no progress bar (the [train] log lines every 200k steps stay)")


def _name_options(message: str, names: dict[str, str]) -> str:
    """``message`` (TrainConfig's, naming its fields) naming the command-line options instead: "gamma must
    be ..." -> "--gamma must be ...", "learning_rate (--learning-rate) must ..." -> "--learning-rate must
    ...". Whole identifiers only, not inside an option, a path or a formula (``e^log_std_init``)."""
    fields = "|".join(sorted(map(re.escape, names), key=len, reverse=True))
    message = re.sub(rf"(?<![\w^/.-])({fields}) \((--[\w-]+)\)", lambda m: m.group(2), message)
    return re.sub(rf"(?<![\w^/.-])({fields})(?![\w-])", lambda m: names[m.group(1)], message)


class _StoppedBeforeStart(Exception):
    def __init__(self, signum: int) -> None:
        super().__init__(signum)
        self.signum = signum


def _import_training() -> Any:
    """``training.ppo``, whose import (torch, stable-baselines3) takes seconds: SIGINT or SIGTERM then
    stops the command with a one-line message (torch can turn a KeyboardInterrupt amid its imports into
    another exception, a traceback)."""
    import importlib

    arrived: list[int] = []

    def stop(signum: int, _frame: Any) -> None:
        arrived.append(signum)
        raise KeyboardInterrupt

    main = threading.current_thread() is threading.main_thread()
    previous = {s: signal.signal(s, stop) for s in (signal.SIGINT, signal.SIGTERM)} if main else {}
    try:
        return importlib.import_module("training.ppo")
    except BaseException:
        if not arrived:
            raise
        print(f"[train] {'SIGTERM' if arrived[0] == signal.SIGTERM else 'interrupt'} before training started: "
              "nothing was written", file=sys.stderr, flush=True)
        raise _StoppedBeforeStart(arrived[0]) from None
    finally:
        for s, old in previous.items():
            signal.signal(s, old if old is not None else signal.SIG_DFL)


def run(args: argparse.Namespace) -> int:
    import math

    try:
        ppo = _import_training()
    except _StoppedBeforeStart as exc:
        return 143 if exc.signum == signal.SIGTERM else 130
    DEFAULT_SDE_SAMPLE_FREQ, SELECTION_KEY, TrainConfig, train = (  # names of training.ppo
        ppo.DEFAULT_SDE_SAMPLE_FREQ, ppo.SELECTION_KEY, ppo.TrainConfig, ppo.train)

    # Contradictory options (--budget with --timesteps, --sde-sample-freq without --sde, --init pd with
    # --resume) are refused by TrainConfig and train, before anything is written: one-line errors, TrainConfig's
    # reworded to name the options (its messages name its fields).
    try:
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
    except ValueError as exc:
        raise ValueError(_name_options(str(exc), ppo.OPTION_NAMES)) from None
    out = args.out or Path("runs/train") / (
        f"{args.strategy}_{'tail' if args.tail else 'notail'}_{args.obs.replace('+', '_')}"
        f"{'_pdinit' if args.init == 'pd' else ''}{'_sde' if args.sde else ''}_s{args.seed}"
    )
    try:
        result = train(config, out, resume=args.resume, progress=not args.no_progress, overwrite=args.overwrite)
    except ppo.TrainInterrupted as exc:  # what was kept is said already
        if exc.signum == signal.SIGTERM:
            print("terminated", file=sys.stderr)
            return 143
        raise
    # The score --select ranked by, under the name the policy file records it (training.ppo.SELECTION_KEY).
    score = f"{result.best_mean_return:.3f}" if math.isfinite(result.best_mean_return) else \
        "none (nothing scored: the final parameters were exported)"
    print(f"done: {result.timesteps} steps; {SELECTION_KEY[config.select]} {score}; policy {result.policy_path}")
    return 0
