"""``birotor eval``: metrics (and plots) of run files, from the files alone.

Without ``--json``: one table, one column per run. With ``--json``: one JSON object per run
per line (INTERFACES.md keys plus ``file``, ``controller``, ``vehicle``, ``partial``,
``problems``, ...). A partial (truncated) run is evaluated as far as it goes and marked. A
file that cannot be read at all is reported on stderr and the others are still evaluated;
the exit status is then 1.
"""

from __future__ import annotations

import argparse
import json
import math
import sys
from pathlib import Path
from typing import Any

HELP = "metrics, tables and plots from run files alone"


def configure(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("runs", nargs="+", type=Path, metavar="RUN.mcap", help="run files")
    parser.add_argument("--json", action="store_true", help="one JSON object per run per line")
    parser.add_argument("--plots", type=Path, metavar="DIR", help="also write PNG figures per run into DIR")


def _fmt(value: Any, unit: str = "") -> str:
    if value is None:
        return "-"
    if isinstance(value, bool):
        return "yes" if value else "no"
    if isinstance(value, float):
        return f"{value:.4g}{unit}" if math.isfinite(value) else str(value)
    return f"{value}{unit}"


def table(results: list[dict[str, Any]]) -> str:
    """A readable table: one row per metric, one column per run."""
    names: list[str] = []
    for r in results:
        for n in (r.get("steady_state_error") or {}):
            if n not in names:
                names.append(n)
    rows: list[tuple[str, list[str]]] = [
        ("run", [Path(r["file"]).name + (" (partial)" if r["partial"] else "") for r in results]),
        ("controller", [_fmt(r["controller"]) for r in results]),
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
    for r in results:
        for p in r["problems"]:
            lines.append(f"! {Path(r['file']).name}: {p}")
    return "\n".join(lines)


def _json_safe(value: Any) -> Any:
    """NaN / inf are not JSON: they become null."""
    if isinstance(value, float) and not math.isfinite(value):
        return None
    if isinstance(value, dict):
        return {k: _json_safe(v) for k, v in value.items()}
    if isinstance(value, list):
        return [_json_safe(v) for v in value]
    return value


def run(args: argparse.Namespace) -> int:
    from runlog.metrics import evaluate
    from runlog.reader import read_run

    results: list[dict[str, Any]] = []
    failed = 0
    for path in args.runs:
        try:
            run_data = read_run(path)
            result = evaluate(run_data)
            if args.plots is not None:
                from runlog.plots import plot_run

                result["plots"] = [str(p) for p in plot_run(run_data, args.plots)]
        except (ValueError, OSError) as exc:
            print(f"birotor eval: error: {path}: {exc}" if str(path) not in str(exc) else f"birotor eval: error: {exc}",
                  file=sys.stderr)
            failed += 1
            continue
        results.append(result)
        if args.json:
            print(json.dumps(_json_safe(result)), flush=True)
    if results and not args.json:
        print(table(results))
    return 1 if failed else 0
