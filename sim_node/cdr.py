"""Hand-rolled CDR (XCDR1, little-endian) for the few message types on the lockstep loop's
critical path: the sim's outputs, the controller's commands and their parsing, without rclpy.

Building a ROS message in Python and converting it to C costs ~100 us per message here; a
``struct`` pack of the same bytes costs a few. Layouts are fixed per vehicle (names, frame
ids), so each encoder precomputes a ``struct.Struct`` and packs only the numbers.
``tests/test_sim_core.py`` checks every encoder byte for byte against rclpy's serializer and
every decoder against messages rclpy serialized. Alignment is relative to the end of the
4-byte encapsulation header (CDR: primitives aligned to their size, strings as uint32
length incl. NUL + bytes + NUL, sequences as uint32 count + elements).
"""

from __future__ import annotations

import struct
from collections.abc import Sequence

HEADER_LE = b"\x00\x01\x00\x00"


class _Layout:
    """Builds a struct format for a message whose strings and sequence lengths are fixed."""

    def __init__(self) -> None:
        self.fmt = ["<"]
        self.pos = 0  # offset after the encapsulation header
        self.consts: list[tuple[int, bytes]] = []  # (argument index, bytes)
        self.nargs = 0

    def _align(self, n: int) -> None:
        pad = -self.pos % n
        if pad:
            self.fmt.append(f"{pad}x")
            self.pos += pad

    def prim(self, code: str, count: int = 1) -> None:
        size = struct.calcsize("<" + code)
        self._align(size)
        self.fmt.append(f"{count}{code}")
        self.pos += size * count
        self.nargs += count

    def const_u32(self, value: int) -> None:
        self._align(4)
        self.const(struct.pack("<I", value))

    def const(self, data: bytes) -> None:
        self.fmt.append(f"{len(data)}s")
        self.consts.append((self.nargs, data))
        self.pos += len(data)
        self.nargs += 1

    def string(self, text: str) -> None:
        raw = text.encode() + b"\0"
        self.const_u32(len(raw))
        self.const(raw)

    def doubles(self, count: int) -> None:
        self.const_u32(count)
        if count:
            self.prim("d", count)

    def build(self) -> tuple[struct.Struct, list[tuple[int, bytes]]]:
        return struct.Struct("".join(self.fmt)), self.consts


class _Encoder:
    """``encode(*numbers)`` -> serialized message (header included)."""

    def __init__(self, layout: _Layout) -> None:
        self._struct, consts = layout.build()
        self._slots = [i for i, _ in consts]
        self._consts = [c for _, c in consts]
        self._n = layout.nargs

    def encode(self, *numbers: float) -> bytes:
        args: list[object] = list(numbers)
        for i, c in zip(self._slots, self._consts, strict=True):
            args.insert(i, c)
        return HEADER_LE + self._struct.pack(*args)


def _stamped_header(lay: _Layout, frame_id: str) -> None:
    lay.prim("i")  # stamp.sec
    lay.prim("I")  # stamp.nanosec
    lay.string(frame_id)


class JointStateEncoder:
    """sensor_msgs/JointState with fixed names and ``len(names)`` positions, velocities, efforts."""

    def __init__(self, names: Sequence[str], frame_id: str) -> None:
        lay = _Layout()
        _stamped_header(lay, frame_id)
        lay.const_u32(len(names))
        for n in names:
            lay.string(n)
        for _ in range(3):
            lay.doubles(len(names))
        self._enc = _Encoder(lay)
        self._n = len(names)

    def encode(self, t_ns: int, position: Sequence[float], velocity: Sequence[float],
               effort: Sequence[float]) -> bytes:
        sec, nsec = divmod(int(t_ns), 1_000_000_000)
        return self._enc.encode(sec, nsec, *position, *velocity, *effort)


class OdometryEncoder:
    """nav_msgs/Odometry: header, child frame, pose (position, orientation), twist; zero covariances."""

    def __init__(self, frame_id: str, child_frame_id: str) -> None:
        lay = _Layout()
        _stamped_header(lay, frame_id)
        lay.string(child_frame_id)
        lay.prim("d", 7)  # position xyz, orientation xyzw
        lay._align(8)
        lay.const(bytes(36 * 8))  # pose covariance
        lay.prim("d", 6)  # linear, angular
        lay.const(bytes(36 * 8))  # twist covariance
        self._enc = _Encoder(lay)

    def encode(self, t_ns: int, pose: Sequence[float], twist: Sequence[float]) -> bytes:
        sec, nsec = divmod(int(t_ns), 1_000_000_000)
        return self._enc.encode(sec, nsec, *pose, *twist)


_CLOCK = struct.Struct("<iI")


def clock(t_ns: int) -> bytes:
    """rosgraph_msgs/Clock."""
    sec, nsec = divmod(int(t_ns), 1_000_000_000)
    return HEADER_LE + _CLOCK.pack(sec, nsec)


def float64(value: float) -> bytes:
    """std_msgs/Float64."""
    return HEADER_LE + struct.pack("<d", value)


def float64_array2(a: float, b: float, tag_ns: int | None = None, key: str = "answers_ns=") -> bytes:
    """std_msgs/Float64MultiArray of two values; with ``tag_ns`` its one dimension carries the
    lockstep tag label (``<key><tag_ns>``, size 2, stride 2; :mod:`sim_node.lockstep`)."""
    if tag_ns is None:
        return HEADER_LE + struct.pack("<IIIxxxxdd", 0, 0, 2, a, b)
    label = f"{key}{int(tag_ns)}".encode() + b"\0"
    n = len(label)
    pad = -(8 + n) % 4
    head = struct.pack("<II", 1, n) + label + bytes(pad) + struct.pack("<IIII", 2, 2, 0, 2)
    pad8 = -len(head) % 8
    return HEADER_LE + head + bytes(pad8) + struct.pack("<dd", a, b)


# --- decoding --------------------------------------------------------------------------------
class _Reader:
    def __init__(self, data: bytes) -> None:
        if len(data) < 4:
            raise ValueError(f"a serialized message of {len(data)} bytes is too short")
        self.data = memoryview(data)[4:]
        self.o = "<" if data[1] & 1 else ">"
        self.pos = 0

    def _align(self, n: int) -> None:
        self.pos += -self.pos % n

    def u32(self) -> int:
        self._align(4)
        (v,) = struct.unpack_from(self.o + "I", self.data, self.pos)
        self.pos += 4
        return v

    def i32(self) -> int:
        self._align(4)
        (v,) = struct.unpack_from(self.o + "i", self.data, self.pos)
        self.pos += 4
        return v

    def string(self) -> str:
        n = self.u32()
        if n > len(self.data) - self.pos:
            raise ValueError("string runs past the end of the message")
        s = bytes(self.data[self.pos:self.pos + max(n - 1, 0)]).decode()
        self.pos += n
        return s

    def doubles(self) -> tuple[float, ...]:
        n = self.u32()
        if n == 0:
            return ()
        self._align(8)
        if 8 * n > len(self.data) - self.pos:
            raise ValueError("sequence runs past the end of the message")
        v = struct.unpack_from(f"{self.o}{n}d", self.data, self.pos)
        self.pos += 8 * n
        return v


def stamp_ns(data: bytes) -> int:
    """The leading builtin_interfaces/Time of a CDR message (rosgraph_msgs/Clock, or a header), ns."""
    if len(data) < 12:
        raise ValueError(f"message of {len(data)} bytes is too short to hold a stamp")
    r = _Reader(data)
    sec = r.i32()
    return sec * 1_000_000_000 + r.u32()


def joint_state(data: bytes) -> tuple[int, list[str], tuple[float, ...], tuple[float, ...]]:
    """A serialized sensor_msgs/JointState -> (stamp ns, names, positions, velocities); a
    truncated or garbled message is a ValueError."""
    t, names, position, velocity, _ends = _joint_state(data)
    return t, names, position, velocity


def _joint_state(data: bytes) -> tuple[int, list[str], tuple[float, ...], tuple[float, ...], tuple[int, int]]:
    """:func:`joint_state`, and the offsets in ``data`` where the positions and the velocities end."""
    try:
        r = _Reader(data)
        sec, nsec = r.i32(), r.u32()
        r.string()  # frame_id
        count = r.u32()
        if count > len(data):
            raise ValueError(f"{count} names in a message of {len(data)} bytes")
        names = [r.string() for _ in range(count)]
        position = r.doubles()
        position_end = 4 + r.pos  # _Reader offsets start after the 4-byte encapsulation
        velocity = r.doubles()
        velocity_end = 4 + r.pos
    except (struct.error, UnicodeDecodeError) as exc:
        raise ValueError(f"malformed JointState: {exc}") from exc
    return sec * 1_000_000_000 + nsec, names, position, velocity, (position_end, velocity_end)


class JointStateDecoder:
    """:func:`joint_state` for a stream of JointStates of one layout (the simulator's: the same
    frame_id, names and array lengths every step), at a fraction of the cost.

    The first message (and any that differs) is parsed in full; its constant bytes (encoding,
    frame_id, names, the three array lengths) are remembered. A later message of the same size
    whose constant bytes match is then read with two precompiled unpacks: no string is decoded
    and no name list built (the names returned are the remembered list). A message that does
    not match takes the full parse again, so the result is always :func:`joint_state`'s.
    """

    def __init__(self) -> None:
        self._size = -1
        self._const: tuple[tuple[int, int, bytes], ...] = ()
        self._names: list[str] = []
        self._pos = self._vel = 0
        self._n = struct.Struct("<0d")  # the learnt layout's doubles (n of them) and stamp
        self._stamp = struct.Struct("<iI")

    def decode(self, data: bytes) -> tuple[int, list[str], tuple[float, ...], tuple[float, ...]]:
        if len(data) == self._size and all(data[a:b] == c for a, b, c in self._const):
            sec, nsec = self._stamp.unpack_from(data, 4)
            n = self._n
            position, velocity = n.unpack_from(data, self._pos), n.unpack_from(data, self._vel)
            return sec * 1_000_000_000 + nsec, self._names, position, velocity
        t, names, position, velocity, ends = _joint_state(data)
        self._learn(data, names, len(position), len(velocity), ends)
        return t, names, position, velocity

    def _learn(self, data: bytes, names: list[str], n_pos: int, n_vel: int, ends: tuple[int, int]) -> None:
        """Remember the layout of ``data`` (well-formed: :func:`_joint_state` parsed it, ``ends``
        are where its positions and velocities end); only one with as many velocities as
        positions is learnt."""
        self._size = -1
        if n_pos != n_vel or n_pos == 0:
            return
        position_end, velocity_end = ends
        pos, vel = position_end - 8 * n_pos, velocity_end - 8 * n_vel
        # constant: the encoding; frame_id, names and the position count; the velocity count
        # (and padding); the effort count
        self._const = ((0, 4, bytes(data[0:4])), (12, pos, bytes(data[12:pos])),
                       (position_end, vel, bytes(data[position_end:vel])),
                       (velocity_end, velocity_end + 4, bytes(data[velocity_end:velocity_end + 4])))
        self._names, self._pos, self._vel = names, pos, vel
        o = "<" if data[1] & 1 else ">"
        self._n = struct.Struct(f"{o}{n_pos}d")
        self._stamp = struct.Struct(f"{o}iI")
        self._size = len(data)


def float64_array(data: bytes) -> tuple[str | None, tuple[float, ...]]:
    """A serialized std_msgs/Float64MultiArray -> (first dimension's label or None, data)."""
    try:
        r = _Reader(data)
        dims = r.u32()
        if dims > len(data):
            raise ValueError(f"{dims} dimensions in a message of {len(data)} bytes")
        label = None
        for i in range(dims):
            text = r.string()
            r.u32()
            r.u32()
            if i == 0:
                label = text
        r.u32()  # data_offset
        return label, r.doubles()
    except (struct.error, UnicodeDecodeError) as exc:
        raise ValueError(f"malformed Float64MultiArray: {exc}") from exc


def float64_value(data: bytes) -> float:
    """A serialized std_msgs/Float64 -> its value."""
    if len(data) < 12:
        raise ValueError(f"a Float64 message of {len(data)} bytes is too short")
    (v,) = struct.unpack_from(("<" if data[1] & 1 else ">") + "d", data, 4)
    return v
