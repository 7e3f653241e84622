"""The ``birotor`` command line and shared helpers."""

import faulthandler
import signal
import sys
from importlib.metadata import PackageNotFoundError, version

try:
    __version__ = version("birotor")
except PackageNotFoundError:  # running from a source tree without installation
    __version__ = "0.1.0+src"


def stacks_on_sigusr1() -> None:
    """`kill -USR1 <pid>` prints every thread's Python stack to fd 2 (a node's stderr is its log):
    what a hung command or node is doing, without a debugger. For every ``birotor`` command
    (:mod:`birotor.cli`) and every node (:func:`birotor.ros_util.node_main`, also the installed
    executables of ros_pkgs, which start there without the command line)."""
    if sys.__stderr__ is not None:  # fd 2 itself: sys.stderr may be a capture without a file descriptor
        faulthandler.register(signal.SIGUSR1, all_threads=True, file=sys.__stderr__)
