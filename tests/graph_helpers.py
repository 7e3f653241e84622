"""Helpers shared by the tests that fly real graphs (imported by the test modules, not a test)."""

from __future__ import annotations

import argparse
from pathlib import Path

from birotor.commands import fly as fly_cmd


def fly_args(**overrides: object) -> argparse.Namespace:
    """``birotor fly``'s parsed defaults with ``overrides`` set."""
    parser = argparse.ArgumentParser()
    fly_cmd.configure(parser)
    args = parser.parse_args([])
    for key, value in overrides.items():
        setattr(args, key, value)
    return args


def processes_mentioning(path: Path) -> list[int]:
    """PIDs whose command line names ``path`` (a graph's log folder: its nodes' parameter files live there)."""
    found = []
    for entry in Path("/proc").iterdir():
        if entry.name.isdigit():
            try:
                if str(path).encode() in (entry / "cmdline").read_bytes():
                    found.append(int(entry.name))
            except OSError:
                pass
    return found
