"""``birotor recover``: rewrite a run file whose recorder was killed as a complete, indexed one.

Every intact message is kept: all complete chunks, also those after a damaged one (a recorder
closes a chunk every second of sim time, so a killed recorder loses at most about the last
second, and a damaged chunk about one second). The source file is never modified; the output
defaults to ``<name>.recovered.mcap`` beside it (``RUN.mcap.part`` gives ``RUN.recovered.mcap``),
``-o DIR`` puts that name in ``DIR``, and an existing output is not overwritten without ``--force``.
Any output name is safe, ``RUN.mcap`` for ``RUN.mcap.part`` too: the file is written under a
temporary name that can be no existing file and renamed once complete (:func:`runlog.recover.recover`).
A file with no intact chunk and no message (cut inside its first chunk: only the header and the run
record) is refused with one line, exit 1, and nothing is written.
"""

from __future__ import annotations

import argparse
from pathlib import Path


def configure(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("broken", type=Path, metavar="BROKEN.mcap", help="the damaged run file")
    parser.add_argument("-o", "--output", type=Path, metavar="FIXED.mcap",
                        help="where to write: a file, or a directory for <name>.recovered.mcap in it "
                             "(default <name>.recovered.mcap beside the input)")
    parser.add_argument("--force", action="store_true", help="overwrite the output if it exists")


def default_output(path: Path) -> Path:
    """``<name>.recovered.mcap`` beside the input.

    ``RUN.mcap.part`` (what a killed ``birotor fly`` leaves) and ``RUN.part`` give
    ``RUN.recovered.mcap``: an output ending in ``.mcap`` is what ``*.mcap`` globs and Foxglove
    look for. Otherwise the input's own suffix is kept (``RUN.mcap``, a suffix-less ``RUN``: ``.mcap``).
    """
    name = path.name
    if name.lower().endswith(".part") and len(name) > len(".part"):
        stem = name[: -len(".part")]
        if stem.lower().endswith(".mcap") and len(stem) > len(".mcap"):
            stem = stem[: -len(".mcap")]
        return path.with_name(f"{stem}.recovered.mcap")
    return path.with_name(f"{path.stem}.recovered{path.suffix or '.mcap'}")


def output_for(broken: Path, output: Path | None) -> Path:
    """Where ``-o`` sends the recovered file: the default name beside the input, a file as given,
    or into a directory given (as ``cp`` and ``mv`` do) under the default name."""
    if output is None:
        return default_output(broken)
    if output.is_dir():
        return output / default_output(broken).name
    return output


def run(args: argparse.Namespace) -> int:
    from runlog.recover import recover

    out = output_for(args.broken, args.output)
    # recover() checks the input, then that out is not it, before "exists; pass --force" (which must not
    # invite overwriting the source): nothing is written unless all hold.
    report = recover(args.broken, out, overwrite=args.force,
                     exists_hint="pass --force to overwrite it, or -o another file")
    last = "-" if report.last_log_time_ns is None else f"{report.last_log_time_ns / 1e9:.2f} s"
    state = "the source was complete" if report.complete_source else f"the source is damaged: {report.damage}"
    print(f"recovered {report.messages} messages from {report.chunks} intact chunk(s), up to t = {last} "
          f"({state}) -> {out}")
    return 0
