"""``birotor tune-pd``: PSO then Nelder-Mead tuning of the PD gains (thesis ch. 6.1).

Writes a gains YAML in the ros__parameters layout (:meth:`PDGains.to_yaml`) whose header
records the exact command that reproduces it, the seed, the reward and the date. The
output is checked before the (long) search starts and written atomically, so a bad path
costs nothing and an interrupted run leaves no half-written file.

``--out`` must be a new file or an existing regular file (which it replaces, as regenerating
the shipped gains does); anything else there (a device such as /dev/null, a FIFO, a socket, a
dangling symbolic link) is refused, and so is the ``--start`` file. Missing folders of ``--out``
are made, as ``birotor rollout`` and ``birotor fly`` make theirs (and removed again, if still
empty, when no gains are written). A symbolic link to a
regular file is written through: its target gets the gains, the link stays. The file is
staged under a name of its own beside the target (:class:`runlog.writer.StagedFile`, made
before the search: that is the check that it can be written) and renamed onto it. The tuned
gains are printed before the file is written, and an interrupted search prints the best
gains found so far, so neither a failed write nor Ctrl-C loses them.
"""

from __future__ import annotations

import argparse
import datetime
import math
import os
import re
import shlex
import stat
from dataclasses import asdict
from pathlib import Path

from controller_nodes.pd import PDGains
from runlog.writer import StagedFile, same_file
from sim_node.params import SimConfig
from training.pd_tuner import TunerConfig, TuneResult, tune

from .checks import check_duration


def configure(parser: argparse.ArgumentParser) -> None:
    d = TunerConfig()
    parser.add_argument("--tail", action="store_true", help="tune the tailed vehicle")
    parser.add_argument("--seed", type=int, default=d.seed, help="seeds the random starts and the swarm (%(default)s)")
    parser.add_argument("--particles", type=int, default=d.particles, help="PSO swarm size (%(default)s)")
    parser.add_argument("--iterations", type=int, default=d.iterations, help="PSO iterations (%(default)s)")
    parser.add_argument("--nm-evals", type=int, default=d.nm_evals, help="Nelder-Mead evaluation budget (%(default)s)")
    parser.add_argument("--starts", type=int, default=d.starts, help="random starts per evaluation (%(default)s)")
    parser.add_argument("--duration", type=float, default=d.duration, help="episode length, s (%(default)s)")
    parser.add_argument("--workers", type=int, default=d.workers, choices=(1, 2), help="processes (%(default)s)")
    parser.add_argument(
        "--no-theta-max", dest="tune_theta_max", action="store_false", help="keep theta_max fixed (default: tuned)"
    )
    parser.add_argument(
        "--no-corners", dest="corner_check", action="store_false",
        help="drop the guard that every candidate must fly home from the 4 corners of the start box",
    )
    parser.add_argument(
        "--settling-target", type=float, default=d.settling_target, metavar="S",
        help="Case-1 p_x settling-time target, s: with --settling-penalty, every second of settling beyond it is "
             "penalized (default 0: the whole settling time)",
    )
    parser.add_argument(
        "--settling-penalty", type=float, default=d.settling_penalty, metavar="R",
        help="reward subtracted per second of Case-1 settling beyond the target (default 0: pure reward)",
    )
    parser.add_argument("--start", type=Path, metavar="YAML", help="starting gains (default: thesis Table 6.1)")
    parser.add_argument(
        "--out", type=Path, metavar="YAML", help="output gains file (default: ./pd_gains_tuned_<vehicle>.yaml)"
    )


def _command_line(args: argparse.Namespace, out: Path) -> str:
    """The full command that reproduces this run, every option explicit."""
    words = ["birotor", "tune-pd"] + (["--tail"] if args.tail else [])
    words += ["--seed", str(args.seed), "--particles", str(args.particles), "--iterations", str(args.iterations)]
    words += ["--nm-evals", str(args.nm_evals), "--starts", str(args.starts), "--duration", f"{args.duration:g}"]
    words += ["--workers", str(args.workers)]  # does not change the result (deterministic rollouts)
    words += [] if args.tune_theta_max else ["--no-theta-max"]
    words += [] if args.corner_check else ["--no-corners"]
    if args.settling_penalty > 0:
        words += ["--settling-target", f"{args.settling_target:g}", "--settling-penalty", f"{args.settling_penalty:g}"]
    if args.start is not None:
        words += ["--start", str(args.start)]
    return shlex.join([*words, "--out", str(out)])


# TunerConfig fields set by an option of the same name (its messages name the field).
_OPTION_FIELDS = ("seed", "particles", "iterations", "nm_evals", "starts", "duration", "workers",
                  "settling_target", "settling_penalty")


def _config(args: argparse.Namespace) -> TunerConfig:
    """The validated TunerConfig; its ValueError reworded to name the options (``--nm-evals``)."""
    # --duration as `birotor rollout` and `birotor fly` check it (same messages); the tuner's own upper
    # bound (an episode is held in memory) is TunerConfig's.
    dt = SimConfig().dt
    check_duration(args.duration, dt, math.inf)
    try:
        return TunerConfig(
            tail=args.tail, seed=args.seed, particles=args.particles, iterations=args.iterations,
            nm_evals=args.nm_evals, starts=args.starts, duration=args.duration, workers=args.workers,
            tune_theta_max=args.tune_theta_max, corner_check=args.corner_check,
            settling_target=args.settling_target, settling_penalty=args.settling_penalty,
        )
    except ValueError as exc:
        pattern = r"^(" + "|".join(_OPTION_FIELDS) + r")\b|\b(nm_evals|settling_target|settling_penalty)\b"
        raise ValueError(re.sub(pattern, lambda m: "--" + m.group(0).replace("_", "-"), str(exc))) from None


def _kind(mode: int) -> str:
    for test, name in ((stat.S_ISCHR, "a character device"), (stat.S_ISBLK, "a block device"),
                       (stat.S_ISFIFO, "a FIFO"), (stat.S_ISSOCK, "a socket"), (stat.S_ISDIR, "a directory")):
        if test(mode):
            return name
    return "not a regular file"


def _destination(out: Path, start: Path | None) -> Path:
    """The file the gains go to: ``out``, or the regular file a symbolic link ``out`` points to
    (written through, the link kept). ValueError naming --out for anything that is not a new or
    regular file, and for the --start file."""
    if out.is_dir():
        raise ValueError(f"--out {out} is a directory; give a file name")
    target = out
    if os.path.lexists(out):
        if out.is_symlink():
            if not out.exists():
                raise ValueError(f"--out {out} is a symbolic link to nothing ({os.readlink(out)}); "
                                 "give a file name, or a link to a regular file")
            target = out.resolve()
        mode = out.stat().st_mode
        if not stat.S_ISREG(mode):
            via = f" (a link to {target})" if target != out else ""
            raise ValueError(f"--out {out}{via} exists and is {_kind(mode)}, not a regular file: the gains would "
                             "replace it; give a file name")
    if start is not None and same_file(out, start):
        raise ValueError(f"--out {out} is the --start file {start}: the tuned gains would replace the starting "
                         "gains; choose another --out")
    return target


def _missing_folders(path: Path) -> list[Path]:
    """The folders above ``path`` that do not exist yet, deepest first."""
    missing = []
    folder = path.parent
    while not os.path.lexists(folder) and folder != folder.parent:
        missing.append(folder)
        folder = folder.parent
    return missing


def run(args: argparse.Namespace) -> int:
    config = _config(args)
    start = PDGains.from_yaml(args.start, tail=args.tail) if args.start is not None else PDGains.thesis(args.tail)
    if start.printed_eq_3_18:
        raise ValueError(f"--start {args.start}: printed_eq_3_18: true (the thesis's misprinted Eq. 3.18); the "
                         "tuner tunes the corrected law: set it false or leave it out")
    out = args.out or Path(f"pd_gains_tuned_{'tail' if args.tail else 'no_tail'}.yaml")
    target = _destination(out, args.start)
    # The staging directory is made now, beside the target (and the target's missing folders, as
    # runlog.writer.prepare_output makes them for rollout and fly): an --out that cannot be written is
    # refused here, before the search, not after it. Folders made for gains that are not written (the
    # search failed or was interrupted, the write failed) are removed again if empty.
    what = "--out" if target == out else f"--out {out} ->"
    made = _missing_folders(target)
    try:
        with StagedFile(target, what=what) as staged:
            result = tune(config, start)
            _write(args, config, result, out, staged)
    except BaseException:
        for folder in made:  # deepest first
            try:
                folder.rmdir()
            except FileNotFoundError:  # never made (the failure came first): its parents may have been
                continue
            except OSError:  # not empty (someone else's files now), or not ours to remove: the rest stays too
                break
        raise
    print(f"wrote {out}" + (f" (-> {target})" if target != out else ""))
    return 0


def _write(args: argparse.Namespace, config: TunerConfig, result: TuneResult, out: Path, staged: StagedFile) -> None:
    """Print the tuned gains, then write them to ``staged`` and commit it (a failed write still
    leaves them on the screen)."""
    print(f"tuned gains ({'with' if args.tail else 'no'} tail):")
    for name, value in asdict(result.gains).items():
        print(f"  {name}: {value}")

    def fmt(value: float | None) -> str:
        return "never" if value is None else f"{value:.3f} s"

    provenance = "\n".join([
        f"PD gains for the bi-rotor {'with' if args.tail else 'without'} tail, found by birotor tune-pd",
        f"(PSO + Nelder-Mead, thesis ch. 6.1) on {datetime.datetime.now(datetime.UTC):%Y-%m-%d %H:%M} UTC.",
        f"command: {_command_line(args, out)}",
        f"seed: {args.seed}",
        f"total reward over {config.starts} starts x {config.duration:g} s: {result.reward:.2f}"
        f" (starting gains {result.start_reward:.2f})",
        f"Case-1 p_x 2 % settling from (2, 0): {fmt(result.settling)} (starting gains {fmt(result.start_settling)})",
        f"evaluations: {result.evaluations}; starting gains: {args.start or 'thesis Table 6.1'}",
        *(
            [f"corners (+-{config.p_max:g}, +-{config.p_max:g}) not returned from: {result.corners_failed}/4"
             f" (starting gains {result.start_corners_failed}/4)"]
            if config.corner_check else []
        ),
    ])
    try:
        result.gains.to_yaml(staged.path, provenance=provenance, tail=args.tail)
        PDGains.from_yaml(staged.path, tail=args.tail)  # what we ship must load back
        staged.commit()
    except (OSError, ValueError) as exc:
        reason = exc.strerror if isinstance(exc, OSError) and exc.strerror else str(exc)
        raise ValueError(f"cannot write --out {out}: {reason}; the tuned gains are printed above") from None
