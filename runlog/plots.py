"""PNG figures of one run, like the thesis's per-run plots (Figs. 6.2-6.4), from the run file alone.

Three figures per run: positions and velocities; body (and tail) angle and angular
velocity; rotor thrust commands (and the actual thrusts), their sum, the equivalent body
torque ``(f_r - f_l) d`` and the tail torque command. matplotlib's Agg backend: no display.
"""

from __future__ import annotations

from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

if TYPE_CHECKING:
    from runlog.reader import Run


def plot_run(run: Run, out_dir: str | Path, stem: str | None = None,
             metrics: dict[str, Any] | None = None) -> list[Path]:
    """Write ``<stem>_states.png``, ``<stem>_angles.png``, ``<stem>_commands.png``; return their paths.

    ``stem`` defaults to the run file's stem; ``birotor eval`` passes a longer one when two runs
    given together share a file name (``exp1/pd.mcap`` and ``exp2/pd.mcap``), and one with a numeric
    suffix when two would still write the same files (``birotor.commands.evaluate.plot_stems``).
    ``metrics``: the run's :func:`runlog.metrics.evaluate` result, if the caller has it."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    stem = stem or run.path.stem
    written: list[Path] = []
    vehicle = run.vehicle
    if vehicle is None or len(run.state) == 0:
        return written
    from runlog.metrics import GAP_STEPS, SETTLING_FRACTION, controller_name, evaluate, swap_time

    if metrics is None:  # the band and the settling instant as eval gives them (a lost start, holes)
        metrics = evaluate(run)
    t, x = _broken_at_holes(run.state.t, run.state.values, GAP_STEPS * (run.dt or 0.0))
    gx, gy = run.goal
    note = " (partial)" if run.partial else ""
    title = printable(stem)
    swap_at = swap_time(run.metadata)
    swap_to = controller_name(run.metadata["swap"].get("controller")) if swap_at is not None else ""

    def mark_swap(axes) -> None:
        for k, ax in enumerate(np.atleast_1d(axes)):
            if swap_at is not None:
                ax.axvline(swap_at, color="tab:purple", ls="--", lw=0.9,
                           label=f"swap to {swap_to} at {swap_at:g} s" if k == 0
                           else None)

    fig, (ax1, ax2) = plt.subplots(2, 1, sharex=True, figsize=(7, 5.5))
    ax1.plot(t, x[:, 0] - gx, label="$p_x - g_x$")
    ax1.plot(t, x[:, 1] - gy, label="$p_y - g_y$")
    # The 2 % band of the initial p_x offset and the settling instant (SPEC section 5).
    offset = float(metrics["start"][0] - gx)
    if offset != 0.0:
        band = SETTLING_FRACTION * abs(offset)
        ax1.axhspan(-band, band, color="tab:green", alpha=0.15, label=f"2 % band (±{band:.3g} m)")
        t_s = metrics["settling_time_x"]
        if t_s is not None:  # (from the run's start: the last state's time less the duration)
            at = t_s + float(run.state.t[-1]) - metrics["duration"]
            ax1.axvline(at, color="tab:green", ls=":", label=f"$p_x$ settled {t_s:.2f} s")
            ax2.axvline(at, color="tab:green", ls=":")
    mark_swap((ax1, ax2))
    ax1.set_ylabel("position error [m]")
    ax2.plot(t, x[:, 3], label="$v_x$")
    ax2.plot(t, x[:, 4], label="$v_y$")
    ax2.set_ylabel("velocity [m/s]")
    ax2.set_xlabel("time [s]")
    fig.suptitle(f"{title}: positions and velocities{note}")
    written.append(_save(fig, (ax1, ax2), out / f"{stem}_states.png"))

    fig, (ax1, ax2) = plt.subplots(2, 1, sharex=True, figsize=(7, 5.5))
    ax1.plot(t, x[:, 2], label=r"$\theta$")
    ax2.plot(t, x[:, 5], label=r"$\omega$")
    if vehicle.tail:
        ax1.plot(t, x[:, 6], label=r"$\phi$ (tail, relative)")
        ax2.plot(t, x[:, 7], label=r"$\dot\phi$")
    ax1.set_ylabel("angle [rad]")
    ax2.set_ylabel("angular velocity [rad/s]")
    ax2.set_xlabel("time [s]")
    mark_swap((ax1, ax2))
    fig.suptitle(f"{title}: body{' and tail' if vehicle.tail else ''} angles{note}")
    written.append(_save(fig, (ax1, ax2), out / f"{stem}_angles.png"))

    n_axes = 3 if vehicle.tail else 2
    fig, axes = plt.subplots(n_axes, 1, sharex=True, figsize=(7, 2.4 * n_axes + 0.8))
    c = run.cmd_thrust
    if len(c):
        axes[0].step(c.t, c.values[:, 0], where="post", label="$f_l$ command")
        axes[0].step(c.t, c.values[:, 1], where="post", label="$f_r$ command")
        axes[0].step(c.t, c.values.sum(axis=1), where="post", label="sum")
        axes[1].step(c.t, (c.values[:, 1] - c.values[:, 0]) * vehicle.half_span, where="post",
                     label="$(f_r - f_l) d$ command")
    a = run.rotor_thrust
    if len(a):
        axes[0].plot(a.t, a.values[:, 0], "--", lw=0.8, label="$f_l$ actual")
        axes[0].plot(a.t, a.values[:, 1], "--", lw=0.8, label="$f_r$ actual")
    axes[0].set_ylabel("thrust [N]")
    axes[1].set_ylabel("torque [N m]")
    if vehicle.tail:
        if len(run.cmd_tail):
            axes[2].step(run.cmd_tail.t, run.cmd_tail.values, where="post", label=r"$\tau_{tail}$ command")
        axes[2].set_ylabel("tail torque [N m]")
    axes[-1].set_xlabel("time [s]")
    mark_swap(axes)
    fig.suptitle(f"{title}: commands{note}")
    written.append(_save(fig, axes, out / f"{stem}_commands.png"))
    return written


def printable(name: str) -> str:
    """A file name for people (a title, a table, a message): one that is not UTF-8 (its bytes kept as
    surrogates, which a UTF-8 terminal or matplotlib cannot encode) with U+FFFD for them."""
    return name.encode("utf-8", "surrogateescape").decode("utf-8", "replace")


def _broken_at_holes(t: np.ndarray, x: np.ndarray, max_step: float) -> tuple[np.ndarray, np.ndarray]:
    """The states with a NaN row inside each hole (neighbours more than ``max_step`` apart), so that no
    line is drawn across states that were not recorded."""
    if max_step <= 0 or len(t) < 2:
        return t, x
    holes = np.flatnonzero(np.diff(t) > max_step) + 1
    if holes.size == 0:
        return t, x
    return np.insert(t, holes, np.nan), np.insert(x.astype(float), holes, np.nan, axis=0)


def _save(fig, axes, path: Path) -> Path:
    import matplotlib.pyplot as plt

    try:
        for ax in np.atleast_1d(axes):
            ax.grid(True, alpha=0.3)
            if ax.get_legend_handles_labels()[0]:
                ax.legend(loc="best", fontsize=8)
        fig.tight_layout()
        fig.savefig(path, dpi=110)
    finally:  # also when saving fails: pyplot keeps every open figure, and eval goes on with the next run
        plt.close(fig)
    return path
