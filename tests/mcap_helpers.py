"""Byte-level helpers for tests that damage run files on purpose (tests/test_recover_more.py,
tests/test_eval_bad_runs.py)."""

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
