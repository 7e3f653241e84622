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


TARGET_KL_OFF = "off"


def _target_kl(text: str) -> float | str:
    if text.strip().lower() == TARGET_KL_OFF:
        return TARGET_KL_OFF
    try:
        return float(text)
    except ValueError as exc:
        raise argparse.ArgumentTypeError(f"not a number or 'off': {text!r}") from exc


def configure(parser: argparse.ArgumentParser) -> None:
    parser.set_defaults(_parser=parser)  # (run: argparse's own error for a missing --strategy)
    parser.add_argument("--strategy", choices=["vanilla", "curriculum", "p2p"], default=None,
                        help="initial-state distribution: vanilla (p_max 3), curriculum (Table 6.4), p2p (+-2, 0); "
                             "required, except with --resume (the checkpoint run's)")
    parser.add_argument("--tail", action="store_true", default=None, help="the tailed vehicle")
    parser.add_argument("--timesteps", type=_positive_int, default=None,
                        help="env steps (default: thesis budget times --budget: 1e7, curriculum 1.075e8); rounded "
                             "up to whole rollouts (--n-envs x 256 steps), and config.json records the count trained")
    parser.add_argument("--budget", type=_fraction, default=None,
                        help="fraction of the thesis budget (scales the curriculum schedule); default 1; not with "
                             "--timesteps")
    parser.add_argument("--seed", type=_seed, default=None, help="seed of PPO and of the initial states (default 0)")
    parser.add_argument("--obs", choices=list(OBS_MODES), default=None,
                        help="observation: the error state (thesis), + rotor speeds, or + previous action")
    parser.add_argument("--n-envs", type=_positive_int, default=None, help="worlds stepped per call (default 32)")
    parser.add_argument("--gamma", type=float, default=None,
                        help="discount factor (default 0.99, stable-baselines3's; 0.995 looks 2 s ahead)")
    parser.add_argument("--init", choices=["none", "pd"], default="none",
                        help="pd: clone the tuned PD (behaviour cloning) before PPO (training.warmstart); "
                             "not with --resume")
    parser.add_argument("--log-std-init", type=float, default=None,
                        help="initial log std of the Gaussian policy, normalized units (default -0.5); with "
                             "--resume it must be the checkpoint run's")
    parser.add_argument("--sde", action="store_true", default=None,
                        help="generalized state-dependent exploration (stable-baselines3's use_sde): noise that is "
                             "a function of the state, redrawn every --sde-sample-freq steps; use with "
                             "--log-std-init -2")
    parser.add_argument("--sde-sample-freq", type=int, default=None,
                        help="with --sde only: steps between new noise weights, -1 once per rollout (default 4)")
    parser.add_argument("--stage-std", choices=("every", "first", "none"), default=None,
                        help="curriculum only: the stage boundaries at which the exploration std is set back to "
                             "--log-std-init: every one (default), only the first (leaving p_max 0, where hovering "
                             "shrinks it to ~0.01), or none")
    parser.add_argument("--final-std", type=float, default=None, metavar="STD",
                        help="cap the exploration std over the last stage (the curriculum's p_max 3; vanilla and "
                             "p2p: the whole run) by a ceiling falling geometrically from e^--log-std-init to STD "
                             "at the end (default: no cap, PPO alone sets it)")
    parser.add_argument("--learning-rate", type=float, default=None, help="Adam step size (default 3e-4)")
    parser.add_argument("--lr-schedule", choices=["constant", "linear"], default=None,
                        help="linear: anneal the step size to 0 over the run (the curriculum: over each stage); "
                             "default constant")
    parser.add_argument("--select", choices=["return20", "eval", "settling"], default=None,
                        help="best parameters by the last 20 training episodes' mean return (thesis 5.2.2, default), "
                             "or by deterministic episodes from 50 fixed validation starts every 250k steps (the "
                             "rollout ends that far apart, the untrained first one not scored; the end of training "
                             "only in a run too short for any): their mean return (eval) or mean 2 %% settling "
                             "time of |p|/|p0| (settling, Case 2's figure)")
    parser.add_argument("--target-kl", type=_target_kl, default=None,
                        help="stop an update's epochs once the approximate KL exceeds 1.5x this; 'off' (the default) "
                             "never")
    parser.add_argument("--checkpoint-every", type=_positive_int, default=None, metavar="STEPS",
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
                             "folder OUT: its checkpoint with the most steps) to --timesteps. Every option not given "
                             "is the checkpoint run's (its record: in the checkpoint, or config.json beside it), as "
                             "PPO.load keeps a model's settings; of those given, --strategy, --tail, --obs, --sde and "
                             "--log-std-init must be the run's, the others apply from the first update on. Without "
                             "--out (or with --out the run's own folder) the run goes on in place, in the "
                             "checkpoint run's folder")
    parser.add_argument("--no-progress", action="store_true",
                        help="no progress bar (the [train] log lines every 200k steps stay)")


def _name_options(message: str, names: dict[str, str]) -> str:
    """``message`` (TrainConfig's, naming its fields) naming the command-line options instead: "gamma must
    be ..." -> "--gamma must be ...", "learning_rate (--learning-rate) must ..." -> "--learning-rate must
    ...". Whole identifiers only, not inside an option, a path or a formula (``e^log_std_init``)."""
    fields = "|".join(sorted(map(re.escape, names), key=len, reverse=True))
    message = re.sub(rf"(?<![\w^/.-])({fields}) \((--[\w-]+)\)", lambda m: m.group(2), message)
    return re.sub(rf"(?<![\w^/.-])({fields})(?![\w-])", lambda m: names[m.group(1)], message)


def _given_settings(args: argparse.Namespace, names: dict[str, str]) -> dict[str, Any]:
    """The TrainConfig fields the command line gives (``names``: field -> option, training.ppo.OPTION_NAMES),
    by field; an option not given is None in ``args`` (its default is TrainConfig's, or the resumed run's)."""
    given = {}
    for field_name, option in names.items():
        value = getattr(args, option[2:].replace("-", "_"))
        if value is not None:
            given[field_name] = None if value == TARGET_KL_OFF else value
    return given


def _with_checkpoint_settings(given: dict[str, Any], resume: Path, ppo: Any) -> tuple[dict[str, Any], Path | None]:
    """``given`` completed with the settings of the run that wrote the ``--resume`` checkpoint, as
    ``PPO.load`` keeps a model's: every option not given is that run's (its record, stored in the
    checkpoint or ``config.json`` beside it), except ``--init`` (a resume continues a policy, it clones
    none). ``--timesteps`` and ``--budget`` go together: giving either replaces both. Says what it took.
    Also the checkpoint run's folder (None for a checkpoint with no record of its run): a resume without
    ``--out`` goes on there, in place, whatever folder the run was given."""
    checkpoint = ppo.resume_from_folder(resume) if Path(resume).is_dir() else Path(resume)
    data, prior, source = ppo.read_checkpoint(checkpoint)
    run_dir = ppo.checkpoint_run_dir(checkpoint) if prior is not None else None
    if prior is None:  # (an older checkpoint, or one trained elsewhere): only what SB3's own data says
        kwargs = data.get("policy_kwargs")
        prior = {"use_sde": bool(data.get("use_sde", False))}
        if isinstance(kwargs, dict) and isinstance(kwargs.get("log_std_init"), int | float):
            prior["log_std_init"] = float(kwargs["log_std_init"])
        source = f"{checkpoint}'s stable-baselines3 data (no run record in it or beside it)"
        if "strategy" not in given:
            raise ValueError(f"--resume {resume}: the checkpoint carries no record of its run (not in it, no "
                             "config.json beside it), so give --strategy (and the run's other options)")
    skip = {"init"} | ({"timesteps", "budget"} if {"timesteps", "budget"} & given.keys() else set())
    taken = {k: prior[k] for k in ppo.OPTION_NAMES if k in prior and k not in given and k not in skip}
    defaults = ppo.TrainConfig()
    shown = [ppo.OPTION_NAMES[k] if v is True else f"{ppo.OPTION_NAMES[k]} {v}"
             for k, v in taken.items() if v != getattr(defaults, k)]
    if taken:
        print(f"[train] --resume: the options not given are the checkpoint run's ({source}): "
              + (f"{', '.join(shown)}, the others at their defaults" if shown else "all at their defaults"), flush=True)
    return {**given, **taken}, run_dir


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
    SELECTION_KEY, TrainConfig, train = ppo.SELECTION_KEY, ppo.TrainConfig, ppo.train

    given = _given_settings(args, ppo.OPTION_NAMES)
    settings = dict(given)
    run_dir: Path | None = None  # with --resume and no --out: the checkpoint run's own folder (in place)
    if args.resume is not None and given.get("init") != "pd":  # (--init pd with --resume: train's error)
        settings, run_dir = _with_checkpoint_settings(given, args.resume, ppo)
    elif args.resume is None and "strategy" not in given:
        args._parser.error("the following arguments are required: --strategy (except with --resume)")
    # Contradictory options (--budget with --timesteps, --sde-sample-freq without --sde, --init pd with
    # --resume) are refused by TrainConfig and train, before anything is written: one-line errors, TrainConfig's
    # reworded to name the options (its messages name its fields). What no option sets is TrainConfig's default.
    n_envs = settings.get("n_envs", TrainConfig.n_envs)
    try:
        config = TrainConfig(
            **settings,
            batch_size=min(2048, n_envs * 256),
            command=["birotor", "train", *sys.argv[2:]] if sys.argv[1:2] == ["train"] else ["birotor", "train"],
        )
    except ValueError as exc:
        raise ValueError(_name_options(str(exc), ppo.OPTION_NAMES)) from None
    out = args.out or run_dir or Path("runs/train") / (
        f"{config.strategy}_{'tail' if config.tail else 'notail'}_{config.obs.replace('+', '_')}"
        f"{'_pdinit' if config.init == 'pd' else ''}{'_sde' if config.use_sde else ''}_s{config.seed}"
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
