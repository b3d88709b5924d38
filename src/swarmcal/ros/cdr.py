"""A fast CDR codec for the input message types (TwistStamped, PoseStamped, nav_msgs/Odometry,
TFMessage, sensor_msgs/Range), the fields swarmcal uses.

rosbags' generic (de)serialiser builds one Python object per nested message (~50 us to read a
TwistStamped, ~250 us to build and write one); MR.CLAM dataset 6 has 600,000 messages. These
functions read and write the same bytes with :mod:`struct` (~2 us). Layout (the ROS 2 wire
format, XCDR1): a 4-byte encapsulation header (``00 01 00 00`` little-endian, ``00 00 00 00``
big-endian), then the fields in order, each aligned to its size relative to the end of that
header; strings are a uint32 length (with the NUL), the bytes and a NUL. ``tests/test_ros.py``
checks every function against rosbags' serialiser byte for byte.
"""

from __future__ import annotations

import math
import struct

import numpy as np

TWIST = "geometry_msgs/msg/TwistStamped"
POSE = "geometry_msgs/msg/PoseStamped"
ODOMETRY = "nav_msgs/msg/Odometry"
TF = "tf2_msgs/msg/TFMessage"
RANGE = "sensor_msgs/msg/Range"


class CdrError(ValueError):
    """A message whose bytes do not hold the expected type."""


def split_stamp(t: float) -> tuple[int, int]:
    """``t`` (s) as builtin_interfaces/Time (sec, nanosec), rounded to the nearest ns; exact for
    epoch times of float64 (``sec + nanosec * 1e-9`` gives ``t`` back)."""
    sec = math.floor(t)
    ns = int(round((t - sec) * 1e9))
    if ns >= 1_000_000_000:
        sec, ns = sec + 1, ns - 1_000_000_000
    return int(sec), ns


class _In:
    def __init__(self, raw: bytes | memoryview):
        self.b = memoryview(raw)
        if len(self.b) < 4 or self.b[0] != 0 or self.b[1] not in (0, 1):
            raise CdrError("not a CDR message (bad encapsulation header)")
        self.e = "<" if self.b[1] == 1 else ">"
        self.o = 0
        self.lengths: list[int] = []   # byte offsets of the string length fields read

    def _take(self, fmt: str, size: int, align: int):
        self.o += (-self.o) % align
        try:
            v = struct.unpack_from(self.e + fmt, self.b, 4 + self.o)
        except struct.error as exc:
            raise CdrError(f"message too short: {exc}") from None
        self.o += size
        return v

    def u32(self) -> int:
        return self._take("I", 4, 4)[0]

    def string(self) -> str:
        self.o += (-self.o) % 4
        self.lengths.append(4 + self.o)
        n = self.u32()
        start = 4 + self.o
        if n < 1 or start + n > len(self.b):
            raise CdrError("bad string length")
        self.o += n
        return bytes(self.b[start:start + n - 1]).decode("utf-8", "replace")

    def f64(self, k: int) -> tuple[float, ...]:
        return self._take(f"{k}d", 8 * k, 8)

    def header(self) -> tuple[float, str]:
        sec, nsec = self._take("iI", 8, 4)
        return sec + nsec * 1e-9, self.string()


def decode(msgtype: str, raw: bytes | memoryview):
    """The used fields of one message.

    TwistStamped: ``(t, frame, (vx, vy, vz, wx, wy, wz))``; PoseStamped:
    ``(t, frame, (x, y, z, qx, qy, qz, qw))``; Odometry: ``(t, frame, values)`` with the 49 values
    pose (7, as PoseStamped), its covariance (36), twist (vx, vy, vz, wx, wy, wz; in the child
    frame); TFMessage: a list of
    ``(t, frame, child, (x, y, z, qx, qy, qz, qw))``, one per transform. ``t`` in s.
    """
    return _decode(_In(raw), msgtype)


def _decode(m: _In, msgtype: str):
    if msgtype == TF:
        out = []
        for _ in range(m.u32()):
            t, frame = m.header()
            child = m.string()
            out.append((t, frame, child, m.f64(7)))
        return out
    t, frame = m.header()
    if msgtype == TWIST:
        return t, frame, m.f64(6)
    if msgtype == ODOMETRY:
        m.string()   # child_frame_id
        return t, frame, m.f64(7 + 36 + 6)
    if msgtype != POSE:
        raise CdrError(f"no decoder for {msgtype}")
    return t, frame, m.f64(7)


def decode_many(msgtype: str, raws: list) -> tuple[np.ndarray, np.ndarray]:
    """Stamps ``(n,)`` s and float fields ``(n, k)`` (as :func:`decode`) of many messages of one
    non-TF type. Messages of one length whose strings have the same lengths share one layout and
    are read as one array; others one by one."""
    if not raws:
        return np.zeros(0), np.zeros((0, {TWIST: 6, ODOMETRY: 49}.get(msgtype, 7)))
    first = _In(raws[0])
    decoded = _decode(first, msgtype)
    k = len(decoded[2])
    start = 4 + first.o - 8 * k
    size = len(raws[0])
    rows = None
    if all(len(r) == size for r in raws):
        rows = np.frombuffer(b"".join(bytes(r) for r in raws), dtype=np.uint8).reshape(len(raws), size)
        fixed = [0, 1] + [p + j for p in first.lengths for j in range(4)]
        if not (rows[:, fixed] == rows[0, fixed]).all():
            rows = None
    if rows is None:
        out = [decode(msgtype, r) for r in raws]
        return np.array([m[0] for m in out]), np.array([m[2] for m in out], dtype=float).reshape(len(out), k)
    e = first.e
    sec = np.ascontiguousarray(rows[:, 4:8]).view(e + "i4")[:, 0].astype(np.float64)
    nsec = np.ascontiguousarray(rows[:, 8:12]).view(e + "u4")[:, 0].astype(np.float64)
    values = np.ascontiguousarray(rows[:, start:start + 8 * k]).view(e + "f8").astype(np.float64)
    return sec + nsec * 1e-9, values


def _range(m: _In) -> tuple[float, tuple[float, ...]]:
    """Stamp and (field_of_view, min_range, max_range, range) of a sensor_msgs/Range; a trailing
    field (``variance``, ROS 2 Jazzy on) is not read."""
    t, _ = m.header()
    m._take("B", 1, 1)   # radiation_type
    return t, m._take("4f", 16, 4)


def decode_ranges(raws: list) -> tuple[np.ndarray, tuple[np.ndarray, np.ndarray, np.ndarray], np.ndarray]:
    """Stamps ``(n,)`` s, ``(min_range, max_range, range)`` each ``(n,)`` m, and ``ok (n,)`` (False:
    the bytes are not a Range; its values are NaN) of sensor_msgs/Range messages.

    Messages of one length, byte order and frame_id length share one layout: the first of each
    such group is parsed and the whole group read as one array.
    """
    n = len(raws)
    t, v, ok = np.full(n, np.nan), np.full((n, 3), np.nan), np.zeros(n, dtype=bool)
    groups: dict[tuple, list[int]] = {}
    for i, raw in enumerate(raws):
        groups.setdefault((len(raw), bytes(raw[:2]), bytes(raw[12:16])), []).append(i)
    for idx in groups.values():
        try:
            m = _In(raws[idx[0]])
            _range(m)
        except CdrError:
            continue
        rows = np.frombuffer(b"".join(bytes(raws[i]) for i in idx), dtype=np.uint8).reshape(len(idx), -1)
        start = 4 + m.o - 12   # min_range, max_range, range: the last three float32
        sec = np.ascontiguousarray(rows[:, 4:8]).view(m.e + "i4")[:, 0]
        nsec = np.ascontiguousarray(rows[:, 8:12]).view(m.e + "u4")[:, 0]
        t[idx] = sec + nsec * 1e-9
        v[idx] = np.ascontiguousarray(rows[:, start:start + 12]).view(m.e + "f4")
        ok[idx] = True
    return t, (v[:, 0], v[:, 1], v[:, 2]), ok


class _Out:
    def __init__(self):
        self.parts = [b"\x00\x01\x00\x00"]
        self.o = 0

    def _put(self, fmt: str, size: int, align: int, *values) -> None:
        pad = (-self.o) % align
        if pad:
            self.parts.append(b"\x00" * pad)
        self.parts.append(struct.pack("<" + fmt, *values))
        self.o += pad + size

    def string(self, s: str) -> None:
        data = s.encode("utf-8") + b"\x00"
        self._put("I", 4, 4, len(data))
        self.parts.append(data)
        self.o += len(data)

    def header(self, t: float, frame: str) -> None:
        self._put("iI", 8, 4, *split_stamp(t))
        self.string(frame)

    def f64(self, values) -> None:
        self._put(f"{len(values)}d", 8 * len(values), 8, *values)

    def bytes(self) -> bytes:
        return b"".join(self.parts)


def encode_twist_stamped(t: float, frame: str, twist) -> bytes:
    """TwistStamped at ``t`` (s) in ``frame``; ``twist`` (vx, vy, vz, wx, wy, wz)."""
    m = _Out()
    m.header(t, frame)
    m.f64(twist)
    return m.bytes()


def encode_pose_stamped(t: float, frame: str, pose) -> bytes:
    """PoseStamped; ``pose`` (x, y, z, qx, qy, qz, qw)."""
    m = _Out()
    m.header(t, frame)
    m.f64(pose)
    return m.bytes()


def encode_odometry(t: float, frame: str, child: str, pose) -> bytes:
    """nav_msgs/Odometry with ``pose`` (x, y, z, qx, qy, qz, qw), zero covariances and twist."""
    m = _Out()
    m.header(t, frame)
    m.string(child)
    m.f64(tuple(pose) + (0.0,) * (36 + 6 + 36))
    return m.bytes()


def encode_tf(transforms) -> bytes:
    """TFMessage of ``(t, frame, child, (x, y, z, qx, qy, qz, qw))`` transforms."""
    m = _Out()
    m._put("I", 4, 4, len(transforms))
    for t, frame, child, pose in transforms:
        m.header(t, frame)
        m.string(child)
        m.f64(pose)
    return m.bytes()
