"""Helpers for tests that damage run files on purpose (tests/test_recover_more.py,
tests/test_recover_cli.py, tests/test_eval_bad_runs.py): the run files, and their records."""

from __future__ import annotations

import struct
from pathlib import Path


def top_level_records(path: Path) -> list[tuple[int, int, int]]:
    """(offset, opcode, length field) of every top-level record of an intact MCAP file, in order
    (between the 8-byte magic at each end; a record is opcode u8, length u64, then its fields)."""
    data = path.read_bytes()
    out, pos = [], 8
    while pos + 9 <= len(data) - 8:
        opcode, length = struct.unpack_from("<BQ", data, pos)
        out.append((pos, opcode, length))
        pos += 9 + length
    return out


def cli_pd_rollout(out: Path, duration: float, start: tuple[float, float] = (1.5, -0.5)) -> Path:
    """``out``: a complete PD rollout of ``duration`` s from ``start``, written by ``birotor rollout``
    (chunks of 1 s of sim time)."""
    from birotor.cli import main

    argv = ["rollout", "--controller", "pd", "--duration", f"{duration:g}", "--start", *map(str, start),
            "--out", str(out)]
    assert main(argv) == 0
    return out
