"""``birotor recover`` and the reader on damaged files: output names, the ``birotor_recovery``
record, runs shorter than they were meant to be, resynchronising after a damaged chunk, damaged
length fields and index records (and what a skip lost), and reading the source once."""

from __future__ import annotations

import json
import random
import re
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest
from mcap.opcode import Opcode
from mcap.reader import make_reader
from mcap_helpers import cli_pd_rollout, top_level_records
from mcap_ros2.decoder import DecoderFactory

from birotor.cli import main
from birotor.commands.recover import default_output
from controller_nodes.pd import PDController, PDGains
from controller_nodes.runner import run as run_loop
from runlog import reader as reader_mod
from runlog import rollout as rollout_mod
from runlog.metadata import run_metadata
from runlog.metrics import evaluate
from runlog.reader import RECOVERY_RECORD, RecordScanner, read_run
from runlog.recover import recover
from runlog.rollout import write_trajectory
from runlog.writer import RunWriter
from sim_node.params import VehicleParams

NO_TAIL = VehicleParams.no_tail()
START = (1.5, -0.5)
STEP_NS = 10_000_000
STOPPED = " (stopped early; the file is complete)"  # an intact file that ends early (reader module doc)


@pytest.fixture(scope="module")
def run4(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """A complete 4 s PD rollout written by the CLI: 401 states, chunks of 1 s (the last holds t = 4 s only)."""
    return cli_pd_rollout(tmp_path_factory.mktemp("run4") / "run4.mcap", 4.0, START)


def _chunks(path: Path) -> list:
    with open(path, "rb") as f:
        return list(make_reader(f).get_summary().chunk_indexes)


def _damaged(src: Path, dst: Path, offset: int, patch: bytes = b"\xde\xad\xbe\xef" * 2, cut: int | None = None) -> Path:
    data = bytearray(src.read_bytes())
    data[offset:offset + len(patch)] = patch
    dst.write_bytes(bytes(data[:cut] if cut is not None else data))
    return dst


def _states_by_time(path: Path) -> dict[int, tuple[float, ...]]:
    run = read_run(path)
    return {int(t): tuple(v) for t, v in zip(run.state.t_ns, run.state.values, strict=True)}


def _write(path: Path, traj, duration, **metadata_changes) -> Path:
    md = run_metadata(traj.vehicle, {"type": "pd"}, traj.states[0], duration=duration)
    md.update(metadata_changes)
    write_trajectory(path, traj, md, dt=0.01)
    return path


# --- 1. the default output name ---------------------------------------------------------------
@pytest.mark.parametrize(("name", "expected"), [
    ("run1.mcap.part", "run1.recovered.mcap"),   # what a killed `birotor fly` leaves
    ("run1.part", "run1.recovered.mcap"),
    ("RUN1.MCAP.PART", "RUN1.recovered.mcap"),
    ("run1.mcap", "run1.recovered.mcap"),        # unchanged cases
    ("run1", "run1.recovered.mcap"),
    ("run1.bag", "run1.recovered.bag"),
    ("a.b.mcap", "a.b.recovered.mcap"),
])
def test_default_output_name(name: str, expected: str) -> None:
    assert default_output(Path("/some/dir") / name) == Path("/some/dir") / expected


def test_recover_cli_turns_run_mcap_part_into_run_recovered_mcap(run4: Path, tmp_path: Path, capsys) -> None:
    data = run4.read_bytes()
    part = tmp_path / "run1.mcap.part"
    part.write_bytes(data[: len(data) // 2])
    assert main(["recover", str(part)]) == 0
    out = capsys.readouterr().out
    fixed = tmp_path / "run1.recovered.mcap"
    assert out.rstrip().endswith(f"-> {fixed}") and fixed.exists()
    assert sorted(p.name for p in tmp_path.iterdir()) == ["run1.mcap.part", "run1.recovered.mcap"]  # no .part left
    assert main(["recover", str(part)]) == 1 and "exists" in capsys.readouterr().err


# --- 2. the recovery record; runs shorter than meant ------------------------------------------
def test_a_recovered_half_run_says_it_was_recovered_and_is_short(run4: Path, tmp_path: Path) -> None:
    data = run4.read_bytes()
    half = tmp_path / "half.mcap"
    half.write_bytes(data[: len(data) // 2])
    chunks = _chunks(run4)
    cut_chunk = next(c for c in chunks if c.chunk_start_offset + c.chunk_length > len(data) // 2)
    fixed = tmp_path / "fixed.mcap"
    report = recover(half, fixed)

    run = read_run(fixed)
    damage = f"the file ends inside a record at byte {cut_chunk.chunk_start_offset} of {len(data) // 2}"
    assert report.damage == damage and not report.complete_source and report.skipped == ()
    assert run.problems == [f"recovered from a damaged file ({damage})",
                            "recorded 1.99 s of the 4 s the run was meant to last"]
    assert run.partial  # data is missing: half of what the run was meant to be
    assert run.recoveries == [{
        "source": "half.mcap", "complete_source": False, "damage": damage, "messages": report.messages,
        "chunks": 2, "last_log_time_ns": 199 * STEP_NS, "skipped": [],
    }]
    assert RECOVERY_RECORD not in run.other_metadata
    result = evaluate(run)
    assert result["partial"] is True and result["duration"] == pytest.approx(1.99)
    assert result["problems"][:2] == run.problems
    # the truncated source itself: partial as before, and short too
    source = read_run(half)
    assert source.problems[0].startswith(f"partial file: {damage}; read {report.messages} messages in 2 intact")
    assert source.problems[1] == "recorded 1.99 s of the 4 s the run was meant to last"


def test_the_recovered_file_is_still_rosbag2_compatible(run4: Path, tmp_path: Path) -> None:
    from rosbags.highlevel import AnyReader

    offset = _chunks(run4)[2].chunk_start_offset + 3000
    broken = _damaged(run4, tmp_path / "broken.mcap", offset)
    fixed = tmp_path / "fixed.mcap"
    report = recover(broken, fixed)
    with open(fixed, "rb") as f:
        reader = make_reader(f, decoder_factories=[DecoderFactory()])
        assert reader.get_header().profile == "ros2"
        summary = reader.get_summary()
        names = [m.name for m in reader.iter_metadata()]
        assert names == ["birotor_run", RECOVERY_RECORD, "rosbag2"]
        assert summary.statistics.message_count == report.messages
        assert all(s.encoding == "ros2msg" for s in summary.schemas.values())
        assert all(c.message_encoding == "cdr" and "offered_qos_profiles" in c.metadata
                   for c in summary.channels.values())
        decoded = sum(1 for _ in reader.iter_decoded_messages())
    assert decoded == report.messages
    with AnyReader([fixed]) as bag:  # rosbags: reads the rosbag2 record, ignores the other two
        assert bag.message_count == report.messages
        state = next(c for c in bag.connections if c.topic == "/birotor/state")
        stamps = [t for _, t, _ in bag.messages(connections=[state])]
    assert stamps == sorted(_states_by_time(fixed))
    rosbag2 = read_run(fixed).rosbag2
    assert rosbag2 is not None and rosbag2["message_count"] == report.messages
    assert rosbag2["relative_file_paths"] == ["fixed.mcap"]


def test_complete_runs_have_no_problems_nor_does_a_recovered_intact_copy(run4: Path, tmp_path: Path) -> None:
    run = read_run(run4)
    assert run.problems == [] and not run.partial and run.recoveries == []
    copy = tmp_path / "copy.mcap"
    report = recover(run4, copy)
    again = read_run(copy)
    assert report.complete_source and report.damage is None
    assert again.problems == [] and not again.partial
    assert again.recoveries[0]["complete_source"] is True and again.recoveries[0]["damage"] is None
    np.testing.assert_array_equal(again.state.values, run.state.values)


def test_unknown_metadata_records_are_kept_aside_and_ignored(tmp_path: Path, monkeypatch) -> None:
    class WriterWithAnotherRecord(RunWriter):
        def __init__(self, *args, **kwargs) -> None:
            super().__init__(*args, **kwargs)
            self.add_metadata_record("other_tool", {"note": "not ours", "n": "3"})

    monkeypatch.setattr(rollout_mod, "RunWriter", WriterWithAnotherRecord)
    traj = run_loop(PDController(NO_TAIL), np.array([*START, 0, 0, 0, 0]), duration=1.0)
    path = _write(tmp_path / "other.mcap", traj, 1.0)
    run = read_run(path)
    assert run.problems == [] and not run.partial
    assert run.other_metadata == {"other_tool": {"note": "not ours", "n": "3"}}
    fixed = tmp_path / "fixed.mcap"
    recover(path, fixed)
    again = read_run(fixed)
    assert again.problems == [] and again.other_metadata == run.other_metadata


def test_shortfall_is_flagged_beyond_one_and_a_half_steps_only(tmp_path: Path) -> None:
    traj = run_loop(PDController(NO_TAIL), np.array([*START, 0, 0, 0, 0]), duration=4.0)
    assert len(traj.states) == 401

    def short(k: int):  # the first k states, as if the recording had stopped there
        return replace(traj, times=traj.times[:k], states=traj.states[:k], commands=traj.commands[:k],
                       rotor_thrust=traj.rotor_thrust[:k], forces=traj.forces[:k])

    def problems(k: int, duration, **md) -> tuple[list[str], bool]:
        run = read_run(_write(tmp_path / f"r{k}_{duration}.mcap", short(k), duration, **md))
        return run.problems, run.partial

    assert problems(401, 4.0) == ([], False)
    assert problems(400, 4.0) == ([], False)  # one step short: tolerated
    assert problems(399, 4.0) == (["recorded 3.98 s of the 4 s the run was meant to last" + STOPPED], False)
    assert problems(200, 4.0) == (["recorded 1.99 s of the 4 s the run was meant to last" + STOPPED], False)
    assert problems(200, 2.5) == (["recorded 1.99 s of the 2.5 s the run was meant to last" + STOPPED], False)
    assert problems(200, None) == ([], False)  # flown until stopped: no end to fall short of
    assert problems(200, "forever") == ([], False)
    # dt from the metadata: with 0.2 s steps, 0.21 s short is about one step
    assert problems(380, 4.0, sim_config={"dt": 0.2}) == ([], False)
    assert problems(380, 4.0, sim_config={"dt": "bad"}) == (  # not a step: the states' median step, said so
        ["recorded 3.79 s of the 4 s the run was meant to last" + STOPPED,
         'run metadata: sim_config.dt is "bad", not a positive number of seconds: the control step is taken as the '
         "median step of the state stamps, 0.01 s"], False)


def test_a_run_that_left_the_box_is_not_short(tmp_path: Path) -> None:
    gains = replace(PDGains.default(False), printed_eq_3_18=True)  # SPEC erratum 3.18: diverges
    start = np.array([*START, 0, 0, 0, 0])
    left = run_loop(PDController(NO_TAIL, gains), start, duration=3.0)
    assert left.terminated and len(left.states) < 301
    run = read_run(_write(tmp_path / "left.mcap", left, 3.0))
    assert run.problems == [] and not run.partial and evaluate(run)["terminated"] is True

    # Flown with the box check off and then cut: states outside the box before the last one.
    on = run_loop(PDController(NO_TAIL, gains), start, duration=3.0, stop_on_exit=False)
    k = len(left.states) + 20
    cut = replace(on, times=on.times[:k], states=on.states[:k], commands=on.commands[:k],
                  rotor_thrust=on.rotor_thrust[:k], forces=on.forces[:k])
    run = read_run(_write(tmp_path / "cut.mcap", cut, 3.0))
    assert run.problems == [f"recorded {(k - 1) * 0.01:.2f} s of the 3 s the run was meant to last" + STOPPED]
    assert not run.partial  # an intact file that ends early: a stopped run, complete

    # And a terminated run cut before it left: its last state is inside, so it is short.
    data = (tmp_path / "left.mcap").read_bytes()
    (tmp_path / "left_cut.mcap").write_bytes(data[: _chunks(tmp_path / "left.mcap")[1].chunk_start_offset + 10])
    recover(tmp_path / "left_cut.mcap", tmp_path / "left_fixed.mcap")
    fixed = read_run(tmp_path / "left_fixed.mcap")
    assert fixed.partial and fixed.problems[1] == "recorded 0.99 s of the 3 s the run was meant to last"


def test_recovering_a_recovered_copy_keeps_the_first_damage(run4: Path, tmp_path: Path) -> None:
    data = run4.read_bytes()
    half = tmp_path / "half.mcap"
    half.write_bytes(data[: len(data) // 2])
    recover(half, tmp_path / "once.mcap")
    recover(tmp_path / "once.mcap", tmp_path / "twice.mcap")
    run = read_run(tmp_path / "twice.mcap")
    assert [r["source"] for r in run.recoveries] == ["half.mcap", "once.mcap"]
    assert [p for p in run.problems if p.startswith("recovered")] == [
        f"recovered from a damaged file ({run.recoveries[0]['damage']})"]
    assert run.partial


# --- 3. resynchronising after a damaged chunk -------------------------------------------------
def test_a_damaged_chunk_is_skipped_and_the_chunks_after_it_kept(run4: Path, tmp_path: Path) -> None:
    chunks = _chunks(run4)
    bad = chunks[2]  # messages 2.00-2.99 s
    offset = bad.chunk_start_offset + bad.chunk_length // 2
    broken = _damaged(run4, tmp_path / "broken.mcap", offset)
    original = _states_by_time(run4)

    # eval still stops at the first damage: partial, states up to 1.99 s, and points to recover
    source = read_run(broken)
    assert source.partial and len(source.state) == 200
    assert source.problems[0].startswith(f"partial file: damaged record at byte {bad.chunk_start_offset}: "
                                         "CRCValidationError")
    assert "`birotor recover` copies every intact chunk, also those after the damage" in source.problems[0]
    assert evaluate(source)["duration"] == pytest.approx(1.99)

    fixed = tmp_path / "fixed.mcap"
    report = recover(broken, fixed)
    damage = f"chunk at byte {bad.chunk_start_offset} failed its CRC: skipped (messages 2.00-2.99 s lost)"
    assert report.damage == damage and report.chunks == len(chunks) - 1
    assert [(s.start, s.end) for s in report.skipped] == [
        (bad.chunk_start_offset, bad.chunk_start_offset + bad.chunk_length)]
    assert report.messages == 2004 - 500 and report.last_log_time_ns == 400 * STEP_NS
    run = read_run(fixed)
    assert run.partial  # a hole in the middle
    assert run.problems == [f"recovered from a damaged file ({damage})"]  # 4 s recorded: not short
    kept = _states_by_time(fixed)
    assert sorted(kept) == [k * STEP_NS for k in (*range(200), *range(300, 401))]
    assert all(kept[t] == original[t] for t in kept)
    result = evaluate(run)
    assert result["partial"] is True and result["duration"] == pytest.approx(4.0) and result["steps"] == 300
    assert run.recoveries[0]["skipped"] == [{
        "start_byte": bad.chunk_start_offset, "end_byte": bad.chunk_start_offset + bad.chunk_length,
        "reason": "failed its CRC", "lost": True, "lost_from_ns": 200 * STEP_NS, "lost_to_ns": 299 * STEP_NS}]
    end = bad.chunk_start_offset + bad.chunk_length
    print(f"FIGURES resync: 8 bytes at {offset} in the chunk at {bad.chunk_start_offset}..{end} of "
          f"{run4.stat().st_size}: recovered {report.messages}/2004 messages, {len(kept)}/401 states "
          f"(before: 1000 messages, 200 states)")


def test_a_damaged_length_field_resynchronises_at_the_next_intact_chunk(run4: Path, tmp_path: Path) -> None:
    """A chunk whose length and content are both damaged is lost; the scan resynchronises at the next
    intact chunk found from just after the damaged record's start, not from the claimed end (inside that
    next chunk: it would be lost too)."""
    chunks = _chunks(run4)
    bad, following = chunks[2], chunks[3]
    length = bad.chunk_length - 9
    wrong = (length + 15000).to_bytes(8, "little")
    broken = _damaged(run4, tmp_path / "broken.mcap", bad.chunk_start_offset + 1, wrong)
    broken = _damaged(broken, broken, bad.chunk_start_offset + bad.chunk_length // 2)
    report = recover(broken, tmp_path / "fixed.mcap")
    assert re.fullmatch(
        rf"damaged chunk at byte {bad.chunk_start_offset} \(.*\): skipped "
        rf"{following.chunk_start_offset - bad.chunk_start_offset} bytes to the intact chunk at byte "
        rf"{following.chunk_start_offset} \(messages logged between 1\.99 s and 3\.00 s lost\)", report.damage or "")
    run = read_run(tmp_path / "fixed.mcap")
    assert len(run.state) == 301 and run.partial and report.skipped[0].to_dict()["lost"] is True



def test_a_damaged_first_chunk_loses_only_its_own_second(run4: Path, tmp_path: Path) -> None:
    """The channel records live in the first chunk (and in the summary): recover takes them from the
    summary, so the later chunks' messages still have their channels."""
    first = _chunks(run4)[0]
    broken = _damaged(run4, tmp_path / "broken.mcap", first.chunk_start_offset + first.chunk_length // 2)
    assert read_run(broken).messages_read == 0  # eval stops at once
    report = recover(broken, tmp_path / "fixed.mcap")
    run = read_run(tmp_path / "fixed.mcap")
    assert report.messages == 1504 and len(run.state) == 301 and run.state.t_ns[0] == 100 * STEP_NS
    assert run.problems == [
        f"recovered from a damaged file (chunk at byte {first.chunk_start_offset} failed its CRC: skipped "
        "(messages 0.00-0.99 s lost))",
        "recorded 3.00 s of the 4 s the run was meant to last",
    ]


def test_a_damaged_chunk_then_a_truncated_end(run4: Path, tmp_path: Path) -> None:
    chunks = _chunks(run4)
    bad, last = chunks[1], chunks[3]
    broken = _damaged(run4, tmp_path / "broken.mcap", bad.chunk_start_offset + 500,
                      cut=last.chunk_start_offset + 100)
    report = recover(broken, tmp_path / "fixed.mcap")
    assert report.damage == (
        f"chunk at byte {bad.chunk_start_offset} failed its CRC: skipped (messages 1.00-1.99 s lost); "
        f"the file ends inside a record at byte {last.chunk_start_offset} of {last.chunk_start_offset + 100}")
    run = read_run(tmp_path / "fixed.mcap")
    assert sorted(_states_by_time(tmp_path / "fixed.mcap")) == [k * STEP_NS for k in (*range(100), *range(200, 300))]
    assert run.problems == [f"recovered from a damaged file ({report.damage})",
                            "recorded 2.99 s of the 4 s the run was meant to last"]


def test_the_plain_scanner_stops_and_the_resync_one_goes_on(run4: Path, tmp_path: Path) -> None:
    bad = _chunks(run4)[2]
    broken = _damaged(run4, tmp_path / "broken.mcap", bad.chunk_start_offset + 2000)
    plain, resync = RecordScanner(broken), RecordScanner(broken, resync=True)
    n_plain, n_resync = sum(1 for _ in plain), sum(1 for _ in resync)
    assert n_plain < n_resync
    assert not plain.complete and plain.skipped == [] and plain.damage_offset == bad.chunk_start_offset
    assert not resync.complete and len(resync.skipped) == 1 and resync.end_damage is None  # the footer was reached
    intact = RecordScanner(run4, resync=True)
    assert sum(1 for _ in intact) > n_resync and intact.complete and intact.damage is None


def test_random_damage_never_yields_garbage(run4: Path, tmp_path: Path) -> None:
    """Bytes overwritten anywhere, or a record's length field changed: recover never fails, every
    state it keeps is the original one; random bytes lose at most the chunks they are in, and a wrong
    length field loses no state at all (between the first chunk and the summary not even the claim:
    the copy is not partial).

    Reproducible: the cases are drawn relative to the file's records (which record, where in it), not
    as byte offsets. The fixture is written afresh every session and its bytes move between sessions
    (the run record's ``created_utc``, and rclpy's CDR leaves the alignment padding of odom messages
    uninitialised, so compressed chunks differ by a few bytes): a fixed offset landed in different
    records from one session to the next. Draws use ``rng.random()`` only, one number per draw
    whatever the bound, so the sequence does not depend on the record lengths either. Every session
    then damages the same records at the same places with the same outcome (what is skipped, what is
    lost); only the error text of a patch inside compressed data may differ (a CRC mismatch in one
    session, a zstd error in the next), the compressed bytes under it being different.
    """
    original = _states_by_time(run4)
    size = run4.stat().st_size
    chunks = _chunks(run4)
    records = top_level_records(run4)
    rng = random.Random(20240611)

    def draw(n: int) -> int:
        return int(rng.random() * n)

    def record() -> tuple[int, int, int]:
        return records[draw(len(records))]

    def next_chunk(offset: int):
        return next((c for c in chunks if c.chunk_start_offset > offset), None)

    cases: list[tuple[str, int, bytes, int]] = []  # kind, offset, patch, offset of the record hit
    in_chunks = [r for r in records if r[1] == Opcode.CHUNK]
    for i in range(16):  # 8 random bytes somewhere in a random record; every other one a chunk (most bytes are)
        start, _opcode, length = in_chunks[draw(len(in_chunks))] if i % 2 == 0 else record()
        offset = min(start + draw(9 + length), size - 8)
        cases.append(("bytes", offset, bytes(draw(256) for _ in range(8)), start))
    for c in chunks[:2]:  # the headers of chunks
        for d in (0, 9, 30):
            cases.append(("bytes", c.chunk_start_offset + d, bytes(draw(256) for _ in range(8)), c.chunk_start_offset))
    length_targets = [record() for _ in range(16)]
    length_targets += in_chunks  # every chunk, and the index after it
    length_targets += [_index_after(run4, c) for c in chunks[:-1]]
    for start, _opcode, length in length_targets:  # a length field changed
        nxt = next_chunk(start)
        mode = draw(3)
        if mode == 0:
            wrong = length + draw(64) - 32  # a little
        elif mode == 1 or nxt is None:
            wrong = length + draw(60000) - 30000  # by up to a few chunks' length
        else:
            wrong = nxt.chunk_start_offset + draw(nxt.chunk_length) - (start + 9)  # to end inside the next chunk
        wrong = max(wrong, 0)
        wrong = wrong + 1 if wrong == length else wrong
        cases.append(("length", start + 1, wrong.to_bytes(8, "little"), start))

    first_chunk, summary = chunks[0].chunk_start_offset, next(r[0] for r in records if r[1] == Opcode.DATA_END)
    for i, (kind, offset, patch, start) in enumerate(cases):
        broken = _damaged(run4, tmp_path / f"b{i}.mcap", offset, patch)
        fixed = tmp_path / f"f{i}.mcap"
        report = recover(broken, fixed)
        kept = _states_by_time(fixed)
        where = (kind, offset, start, report.damage)
        assert all(kept[t] == original[t] for t in kept), where
        run = read_run(fixed)
        json.dumps(run.problems)  # readable, reportable
        if kind == "length":
            assert len(kept) == 401, where
            if first_chunk <= start < summary:
                assert not run.partial, where
        else:
            hit = [c for c in chunks
                   if c.chunk_start_offset < offset + len(patch) and offset < c.chunk_start_offset + c.chunk_length]
            lost = sum((c.message_end_time - c.message_start_time) // STEP_NS + 1 for c in hit)
            assert len(kept) >= 401 - lost, where


# --- 4. length fields, index records, and what a skip lost --------------------------------------
def _with_length(src: Path, dst: Path, offset: int, length: int) -> Path:
    """``src`` with the length field of the record at ``offset`` set to ``length``."""
    return _damaged(src, dst, offset + 1, length.to_bytes(8, "little"))


def _index_after(path: Path, chunk) -> tuple[int, int, int]:
    """The first message index record after ``chunk``."""
    return next(r for r in top_level_records(path) if r[0] >= chunk.chunk_start_offset + chunk.chunk_length
                and r[1] == Opcode.MESSAGE_INDEX)


@pytest.mark.parametrize(("change", "plain_reason"), [
    (15000, None),  # ends inside the next chunk
    (-16000, "EOFError"),  # fields run past the claimed end
    (2**64 - 1, "its length (18446744073709551615 bytes) runs past the end of the file"),
])
def test_a_chunk_whose_length_field_is_wrong_is_read_by_its_own_fields(run4: Path, tmp_path: Path, change: int,
                                                                        plain_reason: str | None) -> None:
    """Its CRC covers the data its own fields delimit: a chunk that verifies by them loses nothing,
    and the scan goes on where they end (was: it went on at the claimed end, inside the next chunk,
    losing that one)."""
    chunks = _chunks(run4)
    bad = chunks[1]
    length = bad.chunk_length - 9
    wrong = change if change > length else length + change
    broken = _with_length(run4, tmp_path / "broken.mcap", bad.chunk_start_offset, wrong)
    report = recover(broken, tmp_path / "fixed.mcap")
    damage = (f"chunk at byte {bad.chunk_start_offset}: its record length ({wrong} bytes) disagrees with its "
              f"fields ({length} bytes); read by its fields, whose CRC verifies (nothing lost)")
    assert report.damage == damage and report.skipped == () and not report.complete_source
    assert report.messages == 2004 and report.chunks == len(chunks)
    assert _states_by_time(tmp_path / "fixed.mcap") == _states_by_time(run4)
    run = read_run(tmp_path / "fixed.mcap")
    assert not run.partial and run.problems == [f"recovered from a damaged file ({damage})"]
    if plain_reason is not None:  # eval still stops there
        source = read_run(broken)
        assert source.partial and source.problems[0].startswith(
            f"partial file: damaged record at byte {bad.chunk_start_offset}: {plain_reason}")


def test_a_message_index_whose_length_runs_into_the_next_chunk_loses_nothing(run4: Path, tmp_path: Path) -> None:
    """Was: its extra bytes were stepped over, the scan landed inside the next chunk and lost it."""
    chunks = _chunks(run4)
    offset, _opcode, length = _index_after(run4, chunks[1])
    nxt = chunks[2]
    wrong = nxt.chunk_start_offset + 100 - (offset + 9)
    report = recover(_with_length(run4, tmp_path / "broken.mcap", offset, wrong), tmp_path / "fixed.mcap")
    assert report.damage == (
        f"damaged message index record at byte {offset} (its fields take {length} of the {wrong} bytes its length "
        f"gives): skipped {nxt.chunk_start_offset - offset} bytes to the intact chunk at byte {nxt.chunk_start_offset} "
        "(no messages lost: those either side are 0.01 s apart)")
    assert report.messages == 2004 and _states_by_time(tmp_path / "fixed.mcap") == _states_by_time(run4)
    run = read_run(tmp_path / "fixed.mcap")
    assert not run.partial and run.recoveries[0]["skipped"] == [{
        "start_byte": offset, "end_byte": nxt.chunk_start_offset, "reason": report.skipped[0].reason,
        "lost": False, "lost_from_ns": None, "lost_to_ns": None}]


def test_damage_inside_a_message_index_loses_nothing_and_is_not_partial(run4: Path, tmp_path: Path, capsys) -> None:
    """Damage confined to an index record (bytes between chunks) loses no message: the copy is not
    partial and does not say messages were lost (was: "(partial)", "messages logged between 0.99 s
    and 1.00 s lost")."""
    offset, _opcode, length = _index_after(run4, _chunks(run4)[0])
    broken = _damaged(run4, tmp_path / "broken.mcap", offset + 11, b"\xde\xad\xbe\xef\x01")  # its entries' byte count
    fixed = tmp_path / "fixed.mcap"
    report = recover(broken, fixed)
    assert re.fullmatch(rf"damaged message index record at byte {offset} \(EOFError: .*\): skipped \(no messages "
                        r"lost\)", report.damage or "")
    assert [(s.start, s.end, s.lost) for s in report.skipped] == [(offset, offset + 9 + length, False)]
    run = read_run(fixed)
    assert not run.partial and not evaluate(run)["partial"] and len(run.state) == 401
    assert main(["eval", str(fixed)]) == 0
    out = capsys.readouterr().out
    assert "(partial)" not in out and "lost)" not in out.replace("no messages lost)", "")


def test_a_chunk_whose_opcode_byte_is_damaged_is_reported_lost(run4: Path, tmp_path: Path) -> None:
    """Was: an unknown opcode was stepped over by its length, and the chunk silently vanished (the
    copy said its source was complete)."""
    bad = _chunks(run4)[2]
    broken = _damaged(run4, tmp_path / "broken.mcap", bad.chunk_start_offset, b"\x80")
    report = recover(broken, tmp_path / "fixed.mcap")
    assert not report.complete_source and report.damage is not None
    assert report.damage.startswith(f"damaged record at byte {bad.chunk_start_offset} (unknown opcode 0x80)")
    assert report.damage.endswith("(messages logged between 1.99 s and 3.00 s lost)")
    run = read_run(tmp_path / "fixed.mcap")
    assert run.partial and len(run.state) == 301


def test_an_index_record_turned_message_is_not_copied(run4: Path, tmp_path: Path) -> None:
    """A message index whose opcode byte becomes a message's parses as one (its channel id is a real
    one): was copied as a garbage /clock message. Outside a chunk in a chunked file it is damage."""
    offset, _opcode, _length = _index_after(run4, _chunks(run4)[1])
    report = recover(_damaged(run4, tmp_path / "broken.mcap", offset, bytes([Opcode.MESSAGE])), tmp_path / "fixed.mcap")
    assert report.messages == 2004 and report.damage == (
        f"damaged message record at byte {offset} (a message outside any chunk in a chunked file): skipped "
        "(no messages lost)")
    assert read_run(tmp_path / "fixed.mcap").message_counts == read_run(run4).message_counts


# --- 5. one pass: schemas and channels from the summary ----------------------------------------
def test_recover_opens_each_chunk_once(run4: Path, tmp_path: Path, monkeypatch) -> None:
    """With an intact summary its schemas and channels are used and the chunks are opened once (was:
    twice, a first pass collecting them); without one (a killed recorder's file) one pass too."""
    opened: list[int] = []
    real = reader_mod._open_chunk
    monkeypatch.setattr(reader_mod, "_open_chunk", lambda chunk: opened.append(0) or real(chunk))
    report = recover(run4, tmp_path / "copy.mcap")
    assert len(opened) == report.chunks == len(_chunks(run4)) and report.passes == 1
    data = run4.read_bytes()
    half = tmp_path / "half.mcap"
    half.write_bytes(data[: len(data) // 2])
    opened.clear()
    report = recover(half, tmp_path / "half_fixed.mcap")
    assert len(opened) == report.chunks == 2 and report.passes == 1


def test_channels_met_only_after_their_messages_get_a_second_pass(run4: Path, tmp_path: Path) -> None:
    """First chunk (with the channel records) damaged and the summary's CRC failing: the one pass
    meets the channels only in the summary, after the messages; the copy is made again with them."""
    first = _chunks(run4)[0]
    statistics = next(r for r in top_level_records(run4) if r[1] == Opcode.STATISTICS)
    broken = _damaged(run4, tmp_path / "broken.mcap", first.chunk_start_offset + first.chunk_length // 2)
    broken = _damaged(broken, broken, statistics[0] + 9, (123).to_bytes(8, "little"))  # its message count
    assert reader_mod.summary_records(broken) is None and reader_mod.summary_records(run4) is not None
    report = recover(broken, tmp_path / "fixed.mcap")
    assert report.passes == 2 and report.messages == 1504
    assert len(read_run(tmp_path / "fixed.mcap").state) == 301
