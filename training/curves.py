"""Training reward curves: the episode log ``birotor train`` writes, and the thesis's figure of it.

The thesis shows each training run as the mean total reward of the last 200 episodes against the
time-step, with its standard deviation as a band (Figs. 6.8, 6.12 and 6.19), the step of the
selected policy as a dot (6.19), and for the curriculum each stage in its own colour with the
step whose parameters were carried to the next stage as a black dot (6.21). ``birotor train``
records every finished training episode in ``episodes.csv`` in its run folder
(:class:`EpisodeWriter`, one line per episode, written at each rollout's end, so a killed run loses
at most one rollout's lines) and draws ``reward_curve.png`` from it at the end;
``birotor curves RUN...`` draws it again from the folder alone (another ``--window``, or a run
that was stopped).

Columns of ``episodes.csv``: ``timesteps`` (the run's env steps when the episode ended, all
worlds together, as stable-baselines3 counts them), ``return`` (the episode's total reward, 4.21/4.22,
unscaled: what Monitor reports), ``length`` (its steps), ``stage`` (the curriculum stage, 0 for the
other strategies), ``left_box`` (1 when it ended by leaving the box, 4.20; 0 when truncated at 400 steps).

The window restarts at each curriculum stage: the stages draw their starts from different
distributions, so their returns are not comparable (the thesis's 10,000 at stage 1 is a vehicle
held at the goal), as the selection's window restarts (:class:`training.ppo.BestModelCallback`).
Plain numpy; matplotlib is imported only to draw.
"""

from __future__ import annotations

import json
import math
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any, TextIO

import numpy as np

EPISODES_CSV = "episodes.csv"
CURVE_PNG = "reward_curve.png"
COLUMNS = ("timesteps", "return", "length", "stage", "left_box")
HEADER = ",".join(COLUMNS)
WINDOW = 200  # episodes: the thesis's figures average the last 200 (6.8, 6.19)


class EpisodeWriter:
    """Appends episode lines to ``episodes.csv``; :meth:`flush` writes what was added since the last one.

    ``keep_until``: a run resumed in its own folder continues the file, first dropping the lines after
    its checkpoint's step (the interrupted run went on past it: those episodes are flown again)."""

    def __init__(self, path: Path, keep_until: int | None = None) -> None:
        self.path = Path(path)
        self._rows: list[str] = []
        kept: list[str] = []
        if keep_until is not None and self.path.is_file():
            try:
                episodes = read_episodes(self.path)
            except ValueError:
                episodes = None  # unreadable: started afresh (the curve then begins at the resume step)
            if episodes is not None:
                kept = [_line(*row) for row in zip(*(getattr(episodes, c) for c in _FIELDS), strict=True)
                        if row[0] <= keep_until]
        self.path.parent.mkdir(parents=True, exist_ok=True)
        with open(self.path, "w", encoding="ascii") as f:  # (the dropped lines go now, not at the first flush)
            f.write(HEADER + "\n" + "".join(kept))
        self.episodes = len(kept)

    def add(self, timesteps: int, ret: float, length: int, stage: int, left_box: bool) -> None:
        self._rows.append(_line(timesteps, ret, length, stage, int(left_box)))
        self.episodes += 1

    def flush(self) -> None:
        if not self._rows:
            return
        with open(self.path, "a", encoding="ascii") as f:
            f.write("".join(self._rows))
        self._rows.clear()


_FIELDS = ("timesteps", "returns", "lengths", "stages", "left_box")


def _line(timesteps: int, ret: float, length: int, stage: int, left_box: int) -> str:
    return f"{int(timesteps)},{float(ret):.6g},{int(length)},{int(stage)},{int(left_box)}\n"


@dataclass(frozen=True)
class Episodes:
    """The episodes of a run, in the order they ended (arrays of one length)."""

    timesteps: np.ndarray  # int64, env steps of the run at the episode's end
    returns: np.ndarray  # float64, total reward (unscaled)
    lengths: np.ndarray  # int64, steps
    stages: np.ndarray  # int64, curriculum stage (0 otherwise)
    left_box: np.ndarray  # bool
    cut_short: bool = False  # the file's last line was incomplete (a killed run) and is left out

    def __len__(self) -> int:
        return int(self.timesteps.size)


def read_episodes(path: str | Path) -> Episodes:
    """``episodes.csv`` (a file, or a run folder holding one); ValueError says what is wrong with it."""
    path = Path(path)
    if path.is_dir():
        path = path / EPISODES_CSV
    try:
        text = path.read_bytes().decode("ascii")
    except FileNotFoundError:
        raise ValueError(f"{path}: no such file (birotor train writes {EPISODES_CSV} in its run folder since "
                         "2026-12-22; an older run has none)") from None
    except UnicodeDecodeError:
        raise ValueError(f"{path}: not a text file, not an {EPISODES_CSV} of birotor train") from None
    except OSError as exc:
        raise ValueError(f"{path}: cannot be read ({exc.strerror or exc})") from None
    lines = text.split("\n")
    if not lines or lines[0].strip() != HEADER:
        raise ValueError(f"{path}: its first line is not {HEADER!r}: not an {EPISODES_CSV} of birotor train")
    cut_short = lines[-1] != ""  # a complete file ends with a newline
    body = lines[1:-1]
    rows: list[tuple[int, float, int, int, int]] = []
    for number, line in enumerate(body, start=2):
        fields = line.split(",")
        try:
            if len(fields) != len(COLUMNS):
                raise ValueError(f"{len(fields)} fields")
            t, r, n, s, b = int(fields[0]), float(fields[1]), int(fields[2]), int(fields[3]), int(fields[4])
            if t < 0 or n < 1 or s < 0 or b not in (0, 1) or not math.isfinite(r):
                raise ValueError("a value out of range")
        except ValueError as exc:
            raise ValueError(f"{path}, line {number}: {line!r} is not an episode line ({HEADER}): {exc}") from None
        if rows and t < rows[-1][0]:
            raise ValueError(f"{path}, line {number}: timesteps {t} is before the line above's {rows[-1][0]}")
        rows.append((t, r, n, s, b))
    a = np.array(rows, dtype=float).reshape(-1, len(COLUMNS))
    return Episodes(a[:, 0].astype(np.int64), a[:, 1], a[:, 2].astype(np.int64), a[:, 3].astype(np.int64),
                    a[:, 4].astype(bool), cut_short)


def rolling(returns: np.ndarray, stages: np.ndarray, window: int = WINDOW) -> tuple[np.ndarray, np.ndarray]:
    """Mean and standard deviation of the last ``window`` returns at each episode (fewer at the start of
    the run or of a stage: the window restarts at each curriculum stage, module doc)."""
    if window < 1:
        raise ValueError(f"window must be at least 1 episode, got {window}")
    n = returns.size
    mean, std = np.empty(n), np.empty(n)
    starts = np.flatnonzero(np.r_[True, stages[1:] != stages[:-1]]) if n else np.array([], dtype=int)
    for a, b in zip(starts, [*starts[1:], n], strict=True):
        r = returns[a:b]
        c1 = np.r_[0.0, np.cumsum(r)]
        c2 = np.r_[0.0, np.cumsum(r * r)]
        hi = np.arange(1, r.size + 1)
        lo = np.maximum(0, hi - window)
        count = hi - lo
        m = (c1[hi] - c1[lo]) / count
        var = np.maximum((c2[hi] - c2[lo]) / count - m * m, 0.0)
        mean[a:b], std[a:b] = m, np.sqrt(var)
    return mean, std


@dataclass(frozen=True)
class Selected:
    """A policy the run kept: the step of its parameters and what it was (from its ``.json``)."""

    timesteps: int
    label: str
    stage: int | None


def selected_policies(run_dir: Path) -> list[Selected]:
    """The steps at which the run's kept parameters were selected: ``policy.json``'s and, in a curriculum,
    each ``stage<k>_policy.json``'s (the parameters carried to the next stage); those unreadable are
    left out."""
    found = []
    for path in [*sorted(run_dir.glob("stage*_policy.json")), run_dir / "policy.json"]:
        try:
            training = json.loads(path.read_text())["training"]
            steps = int(training["selected_at_timesteps"])
        except (OSError, ValueError, KeyError, TypeError):
            continue
        stage = training.get("curriculum_stage")
        label = "policy.json" if path.name == "policy.json" else f"stage {stage}"
        found.append(Selected(steps, label, stage if isinstance(stage, int) else None))
    return found


def summary(episodes: Episodes, window: int = WINDOW) -> dict[str, Any]:
    """Figures for the terminal: episodes, steps, the last window's mean and std, the best window mean of
    the last stage (of the run, but for a curriculum: the stages' returns are not comparable), episodes
    that left the box."""
    if not len(episodes):
        return {"episodes": 0}
    mean, std = rolling(episodes.returns, episodes.stages, window)
    last_stage = int(episodes.stages[-1])
    return {"episodes": len(episodes), "timesteps": int(episodes.timesteps[-1]),
            "stages": int(np.unique(episodes.stages).size), "last_stage": last_stage,
            "last_mean": float(mean[-1]), "last_std": float(std[-1]),
            "best_mean": float(mean[episodes.stages == last_stage].max()), "left_box": int(episodes.left_box.sum())}


def plot_curve(episodes: Episodes, out: Path, title: str, window: int = WINDOW,
               selected: Sequence[Selected] = ()) -> Path:
    """The thesis's training figure (module doc) as a PNG at ``out``."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    if not len(episodes):
        raise ValueError(f"no finished episode to plot for {title}")
    mean, std = rolling(episodes.returns, episodes.stages, window)
    t = episodes.timesteps
    fig, ax = plt.subplots(figsize=(9, 4.5))
    stages = np.unique(episodes.stages)
    curriculum = stages.size > 1 or stages[0] > 0
    colours = plt.rcParams["axes.prop_cycle"].by_key()["color"]
    for k, stage in enumerate(stages):
        on = episodes.stages == stage
        colour = colours[k % len(colours)]
        label = f"stage {stage}" if curriculum else f"mean of the last {window} episodes"
        ax.plot(t[on], mean[on], color=colour, lw=1.2, label=label)
        ax.fill_between(t[on], (mean - std)[on], (mean + std)[on], color=colour, alpha=0.25, lw=0)
    for sel in selected:
        if sel.label == "policy.json" and curriculum:
            continue  # the last stage's own dot is the same policy
        i = int(np.searchsorted(t, sel.timesteps, side="right")) - 1
        if sel.stage is not None:  # the curve of that stage, at or before the step
            same = np.flatnonzero((episodes.stages == sel.stage) & (t <= sel.timesteps))
            i = int(same[-1]) if same.size else -1
        if i < 0:
            continue  # selected before any episode of its stage ended (the run's first parameters)
        ax.plot([sel.timesteps], [mean[i]], "o", color="black" if curriculum else "tab:orange", ms=6,
                zorder=5, label=None)
    if selected:
        ax.plot([], [], "o", color="black" if curriculum else "tab:orange",
                label="carried to the next stage / kept" if curriculum else "selected policy")
    ax.set_xlabel("time-step (env steps, all worlds)")
    ax.set_ylabel("total reward of an episode")
    ax.set_title(title + (" (last line cut short: left out)" if episodes.cut_short else ""))
    ax.grid(True, alpha=0.3)
    ax.legend(loc="best", fontsize=8)
    fig.tight_layout()
    out = Path(out)
    out.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(out, dpi=110)
    plt.close(fig)
    return out


def run_title(run_dir: Path) -> str:
    """``<folder name>: <strategy>, tail or not`` from the run's config.json (the folder name alone without one)."""
    try:
        record = json.loads((run_dir / "config.json").read_text())
        what = f"{record['strategy']}, {'with' if record['tail'] else 'without'} tail"
    except (OSError, ValueError, KeyError, TypeError):
        return run_dir.name
    return f"{run_dir.name}: {what}"


def plot_run(run_dir: str | Path, out: Path | None = None, window: int = WINDOW, log: TextIO | None = None,
             episodes: Episodes | None = None) -> Path:
    """``reward_curve.png`` (or ``out``) of a run folder; ValueError if its episode log is missing or bad.
    ``episodes``: its log as the caller already read it (:func:`read_episodes`), not read again."""
    run_dir = Path(run_dir)
    if episodes is None:
        episodes = read_episodes(run_dir)
    path = plot_curve(episodes, out or run_dir / CURVE_PNG, run_title(run_dir), window, selected_policies(run_dir))
    if episodes.cut_short and log is not None:
        print(f"{run_dir / EPISODES_CSV}: its last line was cut short (a killed run) and is left out", file=log)
    return path
