"""``birotor eval``: metrics (and plots) of run files, from the files alone.

Without ``--json``: one table, one column per run. With ``--json``: one JSON object per input
per line, in order (INTERFACES.md keys plus ``file``, ``controller``, ``vehicle``, ``partial``,
``problems``, ...; for an input that cannot be read ``{"file": ..., "error": ...}``). A folder
stands for the ``.mcap`` files in it (:func:`expand_folders`). A partial (truncated) run is
evaluated as far as it goes and marked. A
file that cannot be read at all (one line: ``RUN: no such file``, as ``birotor recover`` says,
``RUN: is a directory, not a run file``, ``RUN: not an MCAP file ...``), a run with nothing to
evaluate (no usable state: a header-only or foreign file, one cut before its first chunk), and a
run whose figures could not be written are reported on stderr and the others are still
evaluated; the exit status is then 1. A run with nothing to evaluate is still listed (its
problems say why).

``--plots DIR`` is checked (created if need be, and written to) once, before any run is read:
a bad one is one error naming ``--plots``. Figures are named after the run
(:func:`plot_stems`), never two runs' alike.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import sys
import tempfile
import traceback
from pathlib import Path
from typing import Any

LARGE_RUN_BYTES = 20_000_000  # a run file this large is announced on stderr before it is read (~1,000 s of flight)


def configure(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("runs", nargs="+", type=Path, metavar="RUN.mcap",
                        help="run files; a folder stands for the .mcap files in it (a rosbag2 bag folder, a "
                             "`birotor cases` runs/ folder), in name order")
    parser.add_argument("--json", action="store_true", help="one JSON object per run per line")
    parser.add_argument("--plots", type=Path, metavar="DIR", help="also write PNG figures per run into DIR")


def _fmt(value: Any, unit: str = "") -> str:
    if value is None:
        return "-"
    if isinstance(value, bool):
        return "yes" if value else "no"
    if isinstance(value, float):
        if not math.isfinite(value):
            return str(value)
        # 4 significant digits, without an exponent for large values (a reward of 71450, not 7.145e+04)
        return f"{value:.0f}{unit}" if 1e4 <= abs(value) < 1e15 else f"{value:.4g}{unit}"
    return f"{value}{unit}"


def distinct_names(paths: list[Path]) -> list[str]:
    """Short names that tell the runs apart: the file name, or where two runs share it, as many
    trailing path parts as it takes (``exp1/pd.mcap``, ``exp2/pd.mcap``); the same file given
    twice gets ``#2``."""
    parts = [Path(p).resolve().parts for p in paths]
    depth = [1] * len(paths)
    while True:
        names = ["/".join(pp[-d:]) for pp, d in zip(parts, depth, strict=True)]
        clash = [i for i, n in enumerate(names) if depth[i] < len(parts[i])
                 and any(m == n and parts[j] != parts[i] for j, m in enumerate(names))]
        if not clash:
            break
        for i in clash:
            depth[i] += 1
    seen: dict[str, int] = {}
    out = []
    for n in names:
        seen[n] = seen.get(n, 0) + 1
        out.append(n if seen[n] == 1 else f"{n}#{seen[n]}")
    return out


def plot_stems(paths: list[Path]) -> list[str]:
    """The figure-name stem of each run: its :func:`distinct_names` name without the extension, ``/`` as
    ``_``. Names that still come out alike (``d1/a/run.mcap`` beside ``d2/run.mcap`` and ``d3/a_run.mcap``
    give ``a_run`` twice; the same file given twice) get ``_2``, ``_3``, ... after the first, one that
    no other run has as its own: no run's figures overwrite another's."""
    base = [name.rsplit(".", 1)[0].replace("/", "_") for name in distinct_names(paths)]
    out: list[str] = []
    for stem in base:
        name, n = stem, 1
        while name in out or (n > 1 and name in base):
            n += 1
            name = f"{stem}_{n}"
        out.append(name)
    return out


def check_plots_dir(path: Path) -> None:
    """Create ``--plots DIR`` if need be and check that a file can be written there: ``ValueError``
    naming the option, before any run is read (not once per run, blamed on the run)."""
    if path.exists() and not path.is_dir():
        raise ValueError(f"--plots {path}: exists and is not a directory")
    try:
        path.mkdir(parents=True, exist_ok=True)
        with tempfile.TemporaryFile(dir=path):  # what the figures need; root passes any permission test
            pass
    except OSError as exc:
        raise ValueError(f"--plots {path}: figures cannot be written there ({exc.strerror or exc})") from exc


def table(results: list[dict[str, Any]]) -> str:
    """A readable table: one row per metric, one column per run."""
    from runlog.plots import printable

    labels = [printable(n) for n in distinct_names([Path(r["file"]) for r in results])]
    names: list[str] = []
    for r in results:
        for n in (r.get("steady_state_error") or {}):
            if n not in names:
                names.append(n)
    rows: list[tuple[str, list[str]]] = [
        ("run", [name + (" (partial)" if r["partial"] else "") for name, r in zip(labels, results, strict=True)]),
        ("controller", [_fmt(r.get("controller_detail") or r["controller"]) for r in results]),
        ("vehicle", [_fmt(r["vehicle"]) for r in results]),
        ("start [p_x, p_y]", [_fmt(None if r["start"] is None else f"({r['start'][0]:.3g}, {r['start'][1]:.3g})")
                              for r in results]),
        ("goal [g_x, g_y]", [f"({r['goal'][0]:.3g}, {r['goal'][1]:.3g})" for r in results]),
        ("duration", [_fmt(r["duration"], " s") for r in results]),
        ("steps", [_fmt(r["steps"]) for r in results]),
        ("settling_time_x (2 %)", [_fmt(r["settling_time_x"], " s") for r in results]),
        ("settling_time (2 %, |p|/|p0|)", [_fmt(r["settling_time"], " s") for r in results]),
        ("total_reward", [_fmt(r["total_reward"]) for r in results]),
        ("terminated (left box)", [_fmt(r["terminated"]) for r in results]),
    ]
    for n in names:
        rows.append((f"steady-state {n} (last 0.5 s)", [_fmt((r.get("steady_state_error") or {}).get(n))
                                                         for r in results]))
    width = max(len(label) for label, _ in rows)
    cols = [max(len(row[1][i]) for row in rows) for i in range(len(results))]
    lines = []
    for label, cells in rows:
        lines.append("  ".join([label.ljust(width), *(c.rjust(w) for c, w in zip(cells, cols, strict=True))]))
        if label == "run":
            lines.append("-" * len(lines[0]))
    for name, r in zip(labels, results, strict=True):
        for p in r["problems"]:
            lines.append(f"! {name}: {p}")
    return "\n".join(lines)


def run(args: argparse.Namespace) -> int:
    from runlog.metrics import evaluate, evaluated, unreadable
    from runlog.reader import read_run
    from training.export import json_safe

    if args.plots is not None:
        check_plots_dir(args.plots)
    results: list[dict[str, Any]] = []
    failed = 0

    def fail(path: Path, error: object) -> None:
        """One line on stderr, and with --json an object for the run (one per input, in order)."""
        _error(path, error)
        if args.json:
            text = str(error)
            text = text[len(f"{path}: "):] if text.startswith(f"{path}: ") else text
            print(json.dumps(unreadable(str(path), text)), flush=True)

    runs = expand_folders(args.runs)
    for path, stem in zip(runs, plot_stems(runs), strict=True):
        if path.is_dir():  # (one with .mcap files in it was replaced by them)
            try:
                next(iter(path.iterdir()), None)
                fail(path, "a folder with no .mcap file in it")
            except OSError as exc:
                fail(path, f"a folder that cannot be read ({exc.strerror or exc})")
            failed += 1
            continue
        try:
            size = os.stat(path).st_size if os.path.isfile(path) else 0
            if size >= LARGE_RUN_BYTES:  # a long flight: a minute or two (about 0.6 s a MB here)
                print(f"birotor eval: reading {path} ({size / 1e6:,.0f} MB) ...", file=sys.stderr, flush=True)
            run_data = read_run(path)
            result = evaluate(run_data)
        except (FileNotFoundError, NotADirectoryError):  # in recover's words (a directory: the reader's)
            fail(path, "no such file")
            failed += 1
            continue
        except OSError as exc:  # unreadable (permissions, an I/O error): one line, not Python's repr
            fail(path, f"cannot be read ({exc.strerror or exc})")
            failed += 1
            continue
        except ValueError as exc:
            fail(path, exc)
            failed += 1
            continue
        except Exception as exc:  # a defect of eval itself: this run is reported, the others still evaluated
            traceback.print_exc(file=sys.stderr)  # the bug's whereabouts, for its report
            fail(path, f"could not be evaluated ({type(exc).__name__}: {exc}); this is a bug in birotor eval")
            failed += 1
            continue
        if not evaluated(result):
            _error(path, "nothing to evaluate (no usable state); its problems say why")
            failed += 1
        if args.plots is not None:
            from runlog.plots import plot_run

            try:
                result["plots"] = [str(p) for p in plot_run(run_data, args.plots, stem=stem, metrics=result)]
            except Exception as exc:  # matplotlib or the disk: the run's metrics stand, its figures failed
                if not isinstance(exc, OSError):  # not the disk: matplotlib's or our bug, whose traceback helps
                    traceback.print_exc(file=sys.stderr)
                result["plots"] = []
                _error(path, f"its figures could not be written to --plots {args.plots} ({type(exc).__name__}: "
                             f"{exc}); its metrics are still given")
                failed += 1
        results.append(result)
        if args.json:
            print(json.dumps(json_safe(result)), flush=True)
    if results and not args.json:
        print(table(results))
    return 1 if failed else 0


def expand_folders(paths: list[Path]) -> list[Path]:
    """Each folder among ``paths`` replaced by the ``.mcap`` files in it, in name order (a rosbag2 bag
    folder holds its MCAP file beside ``metadata.yaml``); a folder without any is kept (and reported)."""
    out: list[Path] = []
    for p in paths:
        try:
            found = sorted(c for c in p.iterdir() if c.suffix == ".mcap" and c.is_file()) if p.is_dir() else []
        except OSError:  # unreadable: kept, and reported as the folder it is
            found = []
        out += found or [p]
    return out


def _error(path: Path, error: object) -> None:
    from runlog.plots import printable

    text = str(error)
    line = f"birotor eval: error: {path}: {text}" if str(path) not in text else f"birotor eval: error: {text}"
    print(printable(line), file=sys.stderr)
