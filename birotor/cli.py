"""``birotor``: one entry point, one module per subcommand under :mod:`birotor.commands`.

Each command module defines ``configure(parser)`` and ``run(args) -> int``; its one-line help is
its entry in :data:`COMMANDS`, the only copy (``birotor --help`` lists it without importing the
module). Modules are imported only when their subcommand runs, so that ``birotor eval`` does not
pay for torch and ``birotor --help`` stays instant.
"""

from __future__ import annotations

import argparse
import importlib
import importlib.util
import os
import select
import signal
import sys
import threading
from typing import Any

from birotor import __version__, stacks_on_sigusr1

# name -> (module, one-line help). Order is the order of ``birotor --help``.
COMMANDS: dict[str, tuple[str, str]] = {
    "rollout": ("birotor.commands.rollout", "a run in one process, no ROS graph; writes a run file"),
    "fly": ("birotor.commands.fly", "the ROS 2 graph: sim, controller(s), mux and recorder, each its own process"),
    "eval": ("birotor.commands.evaluate", "metrics, tables and plots from run files alone"),
    "recover": ("birotor.commands.recover", "recover a run file whose recorder was killed"),
    "cases": ("birotor.commands.cases", "the thesis's experiments side by side with its numbers"),
    "tune-pd": ("birotor.commands.tune_pd", "PSO then Nelder-Mead tuning of the PD gains"),
    "train": ("birotor.commands.train", "PPO training (vanilla, curriculum, point-to-point)"),
    "curves": ("birotor.commands.curves", "training reward curves of birotor train runs (Figs. 6.8, 6.12, 6.19, 6.21)"),
    "bench": ("birotor.commands.bench", "the benchmarks"),
    "node": ("birotor.commands.node", "run one ROS node (sim, controller, mux, recorder; ping, pong) in this process"),
}


def _available() -> dict[str, tuple[str, str]]:
    return {n: c for n, c in COMMANDS.items() if importlib.util.find_spec(c[0]) is not None}


def _stdout_closed() -> bool:
    """Whether stdout is a pipe whose reader has gone (poll reports POLLERR on its write end)."""
    try:
        poller = select.poll()
        poller.register(sys.stdout.fileno(), select.POLLOUT)
        return any(ev & select.POLLERR for _, ev in poller.poll(0))
    except (OSError, ValueError, AttributeError):
        return False


class Terminated(KeyboardInterrupt):
    """SIGTERM, raised where the command stands (as SIGINT raises KeyboardInterrupt): every cleanup
    that runs on Ctrl-C runs on it too."""


def _terminated(_signum: int, _frame: object) -> None:
    raise Terminated


def main(argv: list[str] | None = None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    stacks_on_sigusr1()
    # SIGINT stops every command (KeyboardInterrupt: fly stops its graph, train saves a checkpoint),
    # also when it was started with SIGINT ignored, as a script's background job (`cmd &`) is: Python
    # then leaves SIGINT ignored, and `kill -INT` did nothing (rclpy's tools override it too).
    # SIGTERM (`kill`, `timeout`, a job scheduler) stops a command as SIGINT does, so that it cleans up
    # the same way (a rollout's or a case's staging folder, tune-pd's best-so-far gains) and exits 143;
    # before, SIGTERM killed the interpreter where it stood and left hidden .tmp folders. Commands with
    # their own handling (train, fly, node) install it over this one.
    previous: dict[int, Any] = {}
    if threading.current_thread() is threading.main_thread():  # (signal.signal works there only)
        previous = {s: signal.getsignal(s) for s in (signal.SIGINT, signal.SIGTERM)}
        signal.signal(signal.SIGINT, signal.default_int_handler)
        signal.signal(signal.SIGTERM, _terminated)
    try:
        return _main(argv)
    finally:  # (an in-process caller, e.g. a test, gets its handlers back)
        for s, old in previous.items():
            signal.signal(s, old if old is not None else signal.SIG_DFL)


def _main(argv: list[str]) -> int:
    commands = _available()
    top = argparse.ArgumentParser(
        prog="birotor",
        description="Planar bi-rotor (optionally tailed): simulation, control, ROS 2 graph, evaluation.",
    )
    top.add_argument("--version", action="version", version=f"birotor {__version__}")
    sub = top.add_subparsers(dest="command", metavar="COMMAND")
    for name, (_, help_text) in commands.items():
        sub.add_parser(name, help=help_text, add_help=False)
    if not argv or argv[0] not in commands:
        top.parse_args(argv)  # prints help / version / an error naming the valid commands
        top.print_help()
        return 2
    name = argv[0]
    module = importlib.import_module(commands[name][0])
    parser = argparse.ArgumentParser(prog=f"birotor {name}", description=commands[name][1])
    module.configure(parser)
    args = parser.parse_args(argv[1:])
    try:
        rc = int(module.run(args) or 0)
        sys.stdout.flush()  # here, not at interpreter exit: a closed pipe must end up below
        return rc
    except Terminated:
        print("terminated", file=sys.stderr)
        return 143
    except KeyboardInterrupt:
        print("interrupted", file=sys.stderr)
        return 130
    except BrokenPipeError as exc:
        if not _stdout_closed():
            print(f"birotor {name}: error: {exc}", file=sys.stderr)
            return 1
        # The reader of our output went away (`birotor eval ... | head`): stop without a message,
        # as Unix tools do, with the exit status of a process ended by SIGPIPE (128 + 13); stdout
        # goes to /dev/null so that the interpreter's final flush cannot fail again.
        os.dup2(os.open(os.devnull, os.O_WRONLY), sys.stdout.fileno())
        return 141
    except (ValueError, OSError) as exc:
        # User-facing errors (bad file, bad parameter) end with a message, not a traceback.
        print(f"birotor {name}: error: {exc}", file=sys.stderr)
        return 1


if __name__ == "__main__":
    sys.exit(main())
