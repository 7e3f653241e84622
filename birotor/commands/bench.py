"""``birotor bench sim|converge|loop|train ...``: the benchmarks, one module each.

Each benchmark lives in its own module exposing ``configure(parser)`` and ``run(args)``
(``converge`` shares :mod:`birotor.bench_sim`). Modules are imported only when their
benchmark runs, so a missing one (not written yet) costs nothing until asked for, and
then it is a one-line message, not a traceback.
"""

from __future__ import annotations

import argparse
import importlib
import sys

# name -> (module, configure function, run function, one-line help)
BENCHMARKS: dict[str, tuple[str, str, str, str]] = {
    "sim": ("birotor.bench_sim", "configure", "run", "World.step and PD rollout speed beside bare pymunk"),
    "converge": (
        "birotor.bench_sim",
        "configure_converge",
        "run_converge",
        "pymunk world vs the analytic model against physics sub-steps",
    ),
    "loop": ("birotor.bench_loop", "configure", "run", "closed-loop speed through the ROS 2 graph"),
    "train": ("birotor.bench_train", "configure", "run", "PPO training throughput"),
    "soak": ("birotor.soak", "configure", "run", "realtime soak under CPU load: missed steps, resident memory"),
}


def configure(parser: argparse.ArgumentParser) -> None:
    lines = "\n".join(f"  {name:<9} {spec[3]}" for name, spec in BENCHMARKS.items())
    parser.description = f"Benchmarks. `birotor bench NAME --help` for a benchmark's options.\n\n{lines}"
    parser.formatter_class = argparse.RawDescriptionHelpFormatter
    parser.usage = "%(prog)s [-h] NAME ..."
    # (optional to argparse only so that its error for a missing NAME does not call the options required too)
    parser.add_argument("benchmark", nargs="?", choices=list(BENCHMARKS), metavar="NAME",
                        help="one of: " + ", ".join(BENCHMARKS))
    parser.add_argument("options", nargs=argparse.REMAINDER, help="the benchmark's own options")


def run(args: argparse.Namespace) -> int:
    if args.benchmark is None:
        print(f"usage: birotor bench [-h] NAME ...\nbirotor bench: error: name a benchmark: {', '.join(BENCHMARKS)}",
              file=sys.stderr)
        return 2
    module_name, configure_name, run_name, help_text = BENCHMARKS[args.benchmark]
    try:
        module = importlib.import_module(module_name)
    except ModuleNotFoundError as exc:
        if exc.name != module_name:
            raise  # the module exists but one of its own imports is missing: show that
        print(f"birotor bench {args.benchmark}: not available in this installation (no module {module_name})",
              file=sys.stderr)
        return 1
    parser = argparse.ArgumentParser(prog=f"birotor bench {args.benchmark}", description=help_text)
    getattr(module, configure_name)(parser)
    return int(getattr(module, run_name)(parser.parse_args(args.options)) or 0)
