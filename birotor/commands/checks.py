"""Command-line checks shared by ``birotor rollout`` and ``birotor fly`` (and ``birotor tune-pd``).

Each raises ``ValueError`` with a message naming the option, which ``birotor`` prints as one
line (``birotor <cmd>: error: ...``): a bad value is refused before any work or process starts.
:func:`positive_int` is an argparse ``type`` (``bench sim``'s counts, ``curves``' window): argparse
names the option in its usage error.
"""

from __future__ import annotations

import argparse
import math
import sys
from collections.abc import Sequence
from pathlib import Path

from sim_node.params import makes_no_step

# An in-process rollout holds its whole trajectory in memory (about 120 bytes a step) and writes
# it at the end; an hour of sim time is 360,000 steps, some 45 MB, and a few minutes of CPU.
# Longer runs are `birotor fly`'s job: its recorder streams to the file.
MAX_ROLLOUT_S = 3600.0


def positive_int(text: str) -> int:
    """An argparse ``type``: a whole number >= 1 (``1e3`` is not one here, as it is for ``train``'s step counts)."""
    try:
        value = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"not an integer: {text!r}") from None
    if value < 1:
        raise argparse.ArgumentTypeError(f"must be an integer >= 1, got {text!r}")
    return value


def check_duration(duration: float, dt: float, maximum: float, streams: bool = False) -> None:
    """``streams``: the run goes to its file as it flies (``fly``), so only sim time bounds it; else
    (``rollout``) the whole trajectory is held in memory."""
    if not (math.isfinite(duration) and duration > 0):
        raise ValueError(f"--duration must be a positive number of seconds, got {duration}")
    if duration > maximum:  # named with 15 digits: 3600.001 is not "3600 s, more than 3600 s" (as :g printed it)
        if streams:
            raise ValueError(f"--duration {duration:.15g} s is more than a run's sim time can count ({maximum:g} s)")
        raise ValueError(f"--duration {duration:.15g} s is more than a rollout holds ({maximum:g} s, kept in memory); "
                         "fly longer runs with `birotor fly`, whose recorder streams to the file")
    if makes_no_step(duration, dt):
        raise ValueError(f"--duration {duration} s is shorter than one step ({dt} s)")


def check_positions(start: Sequence[float] | None, goal: Sequence[float]) -> None:
    """Finite ``--start`` (if given) and ``--goal``; where the start lies is
    :func:`sim_node.lockstep.check_start_in_box`'s (the sim node's own check and message)."""
    for name, pair in (("--start", start), ("--goal", goal)):
        if pair is not None and not all(math.isfinite(v) for v in pair):
            raise ValueError(f"{name} must be finite numbers, got {list(pair)}")


def check_seed(seed: int | None) -> None:
    if seed is not None and seed < 0:
        raise ValueError(f"--seed must be a non-negative integer, got {seed}")


def say_filled_gains(command: str, gains: str | Path | None, tail: bool) -> None:
    """On stderr, what a partial ``--gains`` file took from the shipped gains (``birotor rollout`` and
    ``birotor fly``; :func:`controller_nodes.pd.filled_gains_note`); nothing for none or a full file."""
    if not gains:
        return
    from controller_nodes.pd import filled_gains_note

    note = filled_gains_note(gains, tail)
    if note:
        print(f"birotor {command}: {note}", file=sys.stderr)
