"""``birotor curves``: the training reward curves of ``birotor train`` runs, from their folders alone.

Each RUN is a ``birotor train`` output folder (or its ``episodes.csv``). For each: one line of
figures (episodes, steps, the mean and standard deviation of the last ``--window`` episodes'
returns, the best such mean, episodes that left the box) and the thesis's figure
(:mod:`training.curves`: Figs. 6.8, 6.12, 6.19, 6.21), written as ``reward_curve.png`` in the run
folder, or with ``--plots DIR`` as ``DIR/<run name>_reward_curve.png``. ``birotor train`` draws the
same figure at the end of a run. A run that cannot be read is one line on stderr and the others are
still drawn; the exit status is then 1. Imports neither torch nor stable-baselines3.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from birotor.commands.checks import positive_int


def configure(parser: argparse.ArgumentParser) -> None:
    from training.curves import WINDOW

    parser.add_argument("runs", nargs="+", type=Path, metavar="RUN",
                        help="birotor train output folders (or their episodes.csv)")
    parser.add_argument("--window", type=positive_int, default=WINDOW, metavar="N",
                        help=f"episodes averaged at each point (default {WINDOW}, the thesis's)")
    parser.add_argument("--plots", type=Path, metavar="DIR",
                        help="write the figures into DIR (default: reward_curve.png in each run folder)")


def run(args: argparse.Namespace) -> int:
    from birotor.commands.evaluate import plot_stems
    from training.curves import CURVE_PNG, EPISODES_CSV, plot_run, read_episodes, summary

    folders = [p.parent if p.name == EPISODES_CSV and p.is_file() else p for p in args.runs]
    if args.plots is not None:
        try:
            args.plots.mkdir(parents=True, exist_ok=True)
        except OSError as exc:
            raise ValueError(f"--plots {args.plots}: cannot be made ({exc.strerror or exc})") from None
        if not args.plots.is_dir():
            raise ValueError(f"--plots {args.plots}: not a directory")
    stems = plot_stems(folders)
    failed = 0
    for folder, stem in zip(folders, stems, strict=True):
        try:
            episodes = read_episodes(folder)
            figures = summary(episodes, args.window)
            out = folder / CURVE_PNG if args.plots is None else args.plots / f"{stem}_reward_curve.png"
            if not figures["episodes"]:
                raise ValueError(f"{folder / EPISODES_CSV}: no episode finished yet")
            path = plot_run(folder, out, args.window, log=sys.stderr, episodes=episodes)
        except (ValueError, OSError) as exc:
            failed += 1
            print(f"birotor curves: {exc}", file=sys.stderr)
            continue
        several = figures["stages"] > 1
        stages = f", {figures['stages']} stages" if several else ""
        best = f"best mean of stage {figures['last_stage']}" if several else "best mean"
        print(f"{folder}: {figures['episodes']} episodes, {figures['timesteps']} steps{stages}; "
              f"last {args.window}: mean {figures['last_mean']:.0f} +- {figures['last_std']:.0f}, "
              f"{best} {figures['best_mean']:.0f}; "
              f"{figures['left_box']} left the box -> {path}")
    return 1 if failed else 0
