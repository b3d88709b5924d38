"""The versioned compact binary schema of the GBP boundary messages robots exchange.

A robot sends, per GBP iteration and per neighbour, at most one *batch* per direction: the
messages of the inter-robot edges between the two, all of one direction (factor-to-variable for
factors the sender owns, or variable-to-factor for variables the sender owns). Every record is a
Gaussian ``(eta, Lambda)`` in the tangent space at a linearisation point that travels with it
(the variable's point for f2v, the point the v2f message was computed at).

Layout, little-endian, no padding::

    header (30 + len(sender) + len(receiver) bytes)
      4s   magic b"SWCL"
      u1   schema version (= 4; 3 had no R^4 and range-bearing's edge ids only, 2 float64 records only and
           an f8x3 position, 1 no SE(2) / R^2)
      u1   kind: 1 = factor-to-variable batch, 2 = variable-to-factor batch, 3 = pace (the replay's
           progress), 16-18 the covariance phase's
      u1   n, then n bytes: sender robot id (UTF-8, [A-Za-z0-9_.-]+, 1 <= n <= 64)
      u1   m, then m bytes: receiver robot id (same rules)
      u8   iteration stamp (monotonic per sender)
      f4x3 sender position in the world frame (for the receiver's communication radius)
      u1   encoding: bits 0-3 the record encoding (0 = F8, 1 = F4 below), bit 7 set: the body
           is one zlib stream (at most MAX_BODY_BYTES once inflated); other bits 0
    body
      u1   S, the number of sections (0..5)
      S sections (5 bytes + records), variable kinds strictly increasing
        u1   variable kind: 1 = SE(3) pose (tangent d = 6), 2 = R^3 point (d = 3),
                           3 = SE(2) pose (d = 3), 4 = R^2 point (d = 2), 5 = R^4 point (d = 4:
                           a 3D tag's world point and range offset)
        u4   K, then K fixed-size records:
               u8              edge id (chosen by the graph builder: :func:`swarmcal.team.edge_id`, its
                               crossing (channel), step, robots and tags)
               p floats        linearisation point: top 3x4 [R | t] of T row-major (p = 12) | the
                               point (3) | top 2x3 [R | t] of the SE(2) T row-major (6) | the point (2 | 4)
               d floats        eta
               d(d+1)/2 floats F8: upper triangle of Lambda, row-major (np.triu_indices(d));
                               F4: lower triangle of a Cholesky factor C of Lambda = C C^T,
                               row-major (np.tril_indices(d))
             floats are f8 in F8 and f4 in F4
    nothing after the last section

    pace body (kind 3; encoding F8, no zlib): u4 the steps the sender has finished iterating (its
      replay's progress, :class:`PaceBatch`; robots close a step together, ``docs/deployment.md``)

    covariance-phase bodies (kinds 16 setup, 17 values, 18 sums; encoding F8, values F8 or F4; zlib allowed)
      u4   session (the phase's seed and settings), u2 K lanes (1..1024), u4 round (CG iteration),
      u1   which sum (kind 18: 0 = r^T z, 1 = p^T H p, 2 = abort, 3 = the cold start's r^T z; else 0), u1 pose dim ds, u1 point dim dt
           ((6, 3) in 3D, (3, 2) in 2D), u2 B, then B bytes: the phase's members, a bitmask of roster
           indices (bit i % 8 of byte i // 8)
      setup:  u4 count, records: u8 edge id, f8 x dt(dt+1)/2 the target's diagonal block (upper triangle),
              f8 x dt*ds its coupling to the observer's pose, f8 x dt*K the right-hand sides (row-major)
      values: u1 side (0: the observer's pose values, ds x K; 1: the target's point values, dt x K;
              2: with window lanes, the lanes of the observer factor's message to the point, dt x K;
              3, 4: with window lanes, the CG's start on the pose, ds x K, and on the point, dt x K),
              u4 count, records: u8 edge id, d*K floats (f8 in F8, f4 in F4)
      sums:   f8 x K (nothing for an abort)

An F8 record is 8 + 96 + 48 + 168 = 320 bytes for SE(3), 104 for R^3, 128 for SE(2), 64 for R^2
and 152 for R^4; an F4 record 164, 56, 68, 36 and 80. Sections let one batch carry pose and point edges together,
while every record in a section has the same size.

Why this format: fixed-size records decode as one ``np.frombuffer`` with a structured dtype (no
per-record Python code, no copy before the vectorised checks); it needs no schema compiler or
generated code on the robots; the version byte lets a later schema change anything after it, and
a decoder rejects versions it does not know. F4 halves the records: float32 keeps ~7 significant
digits of the point (3 um at 50 m) and of eta, and a Cholesky factor keeps Lambda positive
semi-definite through the rounding (the boundary messages' eigenvalues span 0.2 .. 3.1e3, with
condition numbers up to 1.3e3, on the simulator's 16-robot graph: far inside float32's range, but
a singular Lambda's entries rounded on their own can come out indefinite).

Validation (:func:`decode_batch`): a malformed header or framing (magic, version, kind,
ids, receiver / sender mismatch, non-finite position, encoding, a body that does not inflate,
lengths, duplicate edge ids) rejects the whole batch with :class:`InvalidMessage`; a record
that is unknown (``known_edges``), non-finite, whose pose point is not a rigid transform, or
whose Lambda is not symmetric positive semi-definite (F8) is dropped and counted, so one bad
record does not discard the good ones. Zero information (Lambda = 0) is legal.
"""

from __future__ import annotations

import functools
import math
import re
import struct
import zlib
from collections.abc import Collection, Iterable
from dataclasses import dataclass, field
from enum import IntEnum

import numpy as np

MAGIC = b"SWCL"
SCHEMA_VERSION = 4
MAX_ID_BYTES = 64
#: Largest inflated body of a compressed batch (a bigger one is refused, not inflated).
MAX_BODY_BYTES = 1 << 24
_ID_RE = re.compile(r"[A-Za-z0-9_.-]+")

#: Tolerance on ``|R^T R - I|`` and ``|det R - 1|`` of a received SE(3) linearisation point.
ROTATION_TOL = 1e-6
#: Smallest eigenvalue of a received Lambda, relative to its largest entry, still taken as PSD.
PSD_TOL = 1e-9
#: Jitter, relative to the largest diagonal entry, added to Lambda before its Cholesky factor is
#: taken for F4 (a PSD Lambda may be singular); far below float32's resolution.
CHOLESKY_JITTER = 1e-10
#: Bit of the encoding byte: the body is zlib-compressed.
COMPRESSED = 0x80


class MessageKind(IntEnum):
    """Direction of the messages of a batch (1, 2), a pace batch (3, :class:`PaceBatch`), or a batch of
    the covariance phase (16-18, see :class:`PamBatch`)."""

    F2V = 1
    V2F = 2
    PACE = 3
    PAM_SETUP = 16
    PAM_VALUES = 17
    PAM_SUMS = 18


#: The covariance phase's batch kinds (Perturb-and-MAP over the links, :mod:`swarmcal.deploy.pam`).
PAM_KINDS = frozenset({MessageKind.PAM_SETUP, MessageKind.PAM_VALUES, MessageKind.PAM_SUMS})


class PamSum(IntEnum):
    """Which reduction a :data:`MessageKind.PAM_SUMS` batch is part of (or that its sender gave up)."""

    RZ = 0
    PHP = 1
    ABORT = 2
    REF = 3   # a warm-started phase's cold-start r^T z, what its tolerance is relative to


class VarKind(IntEnum):
    """Manifold of the variables of a section."""

    SE3 = 1
    R3 = 2
    SE2 = 3
    R2 = 4
    R4 = 5


class Encoding(IntEnum):
    """How a batch's records hold their numbers: F8 float64 with Lambda's upper triangle, F4 float32
    with the lower triangle of a Cholesky factor of Lambda."""

    F8 = 0
    F4 = 1


TANGENT_DIM = {VarKind.SE3: 6, VarKind.R3: 3, VarKind.SE2: 3, VarKind.R2: 2, VarKind.R4: 4}
_POINT_SHAPE = {VarKind.SE3: (4, 4), VarKind.R3: (3,), VarKind.SE2: (3, 3), VarKind.R2: (2,), VarKind.R4: (4,)}
_POINT_WIRE = {VarKind.SE3: 12, VarKind.R3: 3, VarKind.SE2: 6, VarKind.R2: 2, VarKind.R4: 4}
#: The poses' matrix size (the wire carries their top rows; the last is 0 ... 0 1).
_POSE_SIZE = {VarKind.SE3: 4, VarKind.SE2: 3}
_TRIU = {k: np.triu_indices(d) for k, d in TANGENT_DIM.items()}
_TRIL = {k: np.tril_indices(d) for k, d in TANGENT_DIM.items()}
_FLOAT = {Encoding.F8: "<f8", Encoding.F4: "<f4"}
_ENCODINGS = {int(e): e for e in Encoding}

#: Numpy dtype of one wire record per encoding and variable kind.
RECORD_DTYPE = {
    enc: {k: np.dtype([("edge", "<u8"), ("point", f, (_POINT_WIRE[k],)), ("eta", f, (d,)),
                       ("lam", f, (d * (d + 1) // 2,))]) for k, d in TANGENT_DIM.items()}
    for enc, f in _FLOAT.items()
}
#: Bytes per record: F8 320 for SE(3), 104 for R^3, 128 for SE(2), 64 for R^2, 152 for R^4; F4 164, 56, 68, 36, 80.
RECORD_SIZE = {enc: {k: dt.itemsize for k, dt in dts.items()} for enc, dts in RECORD_DTYPE.items()}

_FIXED = struct.Struct("<4sBB")  # magic, version, kind
_STAMP = struct.Struct("<Q3fB")  # iteration, position, encoding
_SECTION = struct.Struct("<BI")  # variable kind, K


def var_kind(group) -> VarKind:
    """The variable kind of a store's group (a pose group, or R^n with n in 2..4); ValueError otherwise."""
    shape = tuple(group.param_shape)
    for vk, point in _POINT_SHAPE.items():
        if point == shape:
            return vk
    raise ValueError(f"no wire variable kind for {group!r}")


class InvalidMessage(ValueError):
    """A received batch that cannot be used; ``str()`` says why."""


def check_robot_id(robot_id: str) -> str:
    """``robot_id`` if it is a valid robot id (``[A-Za-z0-9_.-]+``, <= 64 bytes), else ValueError."""
    if not isinstance(robot_id, str) or not _ID_RE.fullmatch(robot_id) or len(robot_id) > MAX_ID_BYTES:
        raise ValueError(f"invalid robot id {robot_id!r}: want [A-Za-z0-9_.-]+, at most {MAX_ID_BYTES} bytes")
    return robot_id


@dataclass(frozen=True, eq=False)
class EdgeRecords:
    """The K edge messages of one variable kind (d = 6 for SE(3), 3 for R^3 and SE(2), 2 for R^2).

    ``edge_id (K,) uint64``; ``point (K, 4, 4)`` SE(3) or ``(K, 3)`` R^3 linearisation
    points; ``eta (K, d)``; ``lam (K, d, d)`` (only its upper triangle is sent).
    """

    var_kind: VarKind
    edge_id: np.ndarray
    point: np.ndarray
    eta: np.ndarray
    lam: np.ndarray

    def __post_init__(self) -> None:
        kind = VarKind(self.var_kind)
        d = TANGENT_DIM[kind]
        edge_id = np.asarray(self.edge_id, dtype=np.uint64).reshape(-1)
        k = len(edge_id)
        arrays = {"point": (k, *_POINT_SHAPE[kind]), "eta": (k, d), "lam": (k, d, d)}
        object.__setattr__(self, "var_kind", kind)
        object.__setattr__(self, "edge_id", edge_id)
        for name, shape in arrays.items():
            a = np.asarray(getattr(self, name), dtype=np.float64)
            if a.shape != shape:
                raise ValueError(f"{kind.name} {name} has shape {a.shape}, want {shape}")
            object.__setattr__(self, name, a)

    def __len__(self) -> int:
        return len(self.edge_id)

    @classmethod
    def empty(cls, var_kind: VarKind) -> EdgeRecords:
        """No records of ``var_kind``."""
        d = TANGENT_DIM[var_kind]
        return cls(var_kind, np.empty(0, np.uint64), np.empty((0, *_POINT_SHAPE[var_kind])),
                   np.empty((0, d)), np.empty((0, d, d)))


@dataclass(frozen=True, eq=False)
class MessageBatch:
    """A decoded batch: header fields and one :class:`EdgeRecords` per :class:`VarKind`.

    ``records`` has an entry for every variable kind (empty when absent). ``dropped`` is
    the number of invalid records left out, ``drop_reasons`` the count per reason.
    """

    kind: MessageKind
    sender: str
    receiver: str
    iteration: int
    position: np.ndarray
    records: dict[VarKind, EdgeRecords]
    dropped: int = 0
    drop_reasons: dict[str, int] = field(default_factory=dict)
    encoding: Encoding = Encoding.F4

    def __len__(self) -> int:
        return sum(len(r) for r in self.records.values())


@dataclass(frozen=True, eq=False)
class RawBatch:
    """A batch whose header and framing passed (:func:`parse_batch`): its records still as the
    structured wire arrays ``raw[var kind] (K,)`` of :data:`RECORD_DTYPE` ``[encoding]``, unchecked."""

    kind: MessageKind
    sender: str
    receiver: str
    iteration: int
    position: tuple[float, float, float]
    encoding: Encoding
    raw: dict[VarKind, np.ndarray]


def pack_records(vk: VarKind, edge_id: np.ndarray, point: np.ndarray, eta: np.ndarray, lam: np.ndarray,
                 encoding: Encoding = Encoding.F4, chol: np.ndarray | None = None) -> np.ndarray:
    """The wire records ``(K,)`` (:data:`RECORD_DTYPE`) of K messages of kind ``vk``: ``edge_id (K,)``,
    ``point (K, *point shape)``, ``eta (K, d)``, ``lam (K, d, d)`` symmetric PSD (F4: or its
    :func:`cholesky` factors ``chol (K, d, d)`` if the caller has them)."""
    k = len(edge_id)
    rec = np.empty(k, dtype=RECORD_DTYPE[encoding][vk])
    rec["edge"] = edge_id
    n = _POSE_SIZE.get(vk)
    rec["point"] = point if n is None else point[:, :n - 1, :].reshape(k, _POINT_WIRE[vk])
    rec["eta"] = eta
    if encoding == Encoding.F8:
        rec["lam"] = lam[:, _TRIU[vk][0], _TRIU[vk][1]]
    else:
        rec["lam"] = (cholesky(lam) if chol is None else chol)[:, _TRIL[vk][0], _TRIL[vk][1]]
    return rec


def cholesky(lam: np.ndarray, jitter: float = CHOLESKY_JITTER) -> np.ndarray:
    """Lower factors ``C (K, d, d)``, ``C C^T = lam + jitter * (largest diagonal entry) I``, of PSD
    ``lam (K, d, d)`` (a pivot that round-off made negative is taken as 0; no information, ``C = 0``). Loops over ``d`` on a
    batch-last copy, each step one operation over the batch (numpy's batched LAPACK calls cost
    several times as much per small matrix)."""
    d = lam.shape[-1]
    a = lam.transpose(1, 2, 0).copy()
    diag = np.arange(d)
    a[diag, diag] += jitter * np.abs(a[diag, diag]).max(axis=0, initial=0.0)
    c = np.zeros_like(a)
    for j in range(d):
        pivot = np.sqrt(np.maximum(a[j, j] - np.square(c[j, :j]).sum(axis=0), 0.0))
        c[j, j] = pivot
        inv = np.divide(1.0, pivot, out=np.zeros_like(pivot), where=pivot > 0)
        for i in range(j + 1, d):
            c[i, j] = (a[i, j] - (c[i, :j] * c[j, :j]).sum(axis=0)) * inv
    return c.transpose(2, 0, 1)


def cholesky_solve(c: np.ndarray, b: np.ndarray) -> np.ndarray:
    """``x (K, d)`` with ``C C^T x = b (K, d)`` for lower ``c (K, d, d)`` of :func:`cholesky` (a zero
    pivot gives a zero component)."""
    d = c.shape[-1]
    ct, y, x = c.transpose(1, 2, 0), np.zeros((d, len(b))), np.zeros((d, len(b)))
    inv = np.divide(1.0, ct[np.arange(d), np.arange(d)], out=np.zeros((d, len(b))),
                    where=ct[np.arange(d), np.arange(d)] > 0)
    for i in range(d):
        y[i] = (b[:, i] - (ct[i, :i] * y[:i]).sum(axis=0)) * inv[i]
    for i in reversed(range(d)):
        x[i] = (y[i] - (ct[i + 1:, i] * x[i + 1:]).sum(axis=0)) * inv[i]
    return x.T


def _gram(tri: np.ndarray, vk: VarKind) -> np.ndarray:
    """``C C^T (K, d, d)`` of the lower triangles ``tri (K, d(d+1)/2)`` (np.tril_indices order)."""
    d = TANGENT_DIM[vk]
    c = np.zeros((d, d, len(tri)))
    c[_TRIL[vk]] = tri.T
    return np.einsum("imk,jmk->kij", c, c)


def header_prefix(kind: MessageKind, sender: str, receiver: str) -> bytes:
    """The first bytes of a batch's header (magic, version, kind, ids); ValueError on bad ids."""
    ids = [check_robot_id(r).encode() for r in (sender, receiver)]
    return b"".join([_FIXED.pack(MAGIC, SCHEMA_VERSION, MessageKind(kind)), bytes([len(ids[0])]), ids[0],
                     bytes([len(ids[1])]), ids[1]])


def header_rest(iteration: int, position: np.ndarray, encoding: Encoding = Encoding.F4,
                compressed: bool = False) -> bytes:
    """The rest of a batch's header after :func:`header_prefix`: stamp, position, encoding byte."""
    if not 0 <= int(iteration) < 2**64:
        raise ValueError(f"iteration {iteration} is outside uint64")
    x, y, z = np.asarray(position, dtype=np.float64).reshape(3)
    return _STAMP.pack(int(iteration), x, y, z, Encoding(encoding) | (COMPRESSED if compressed else 0))


def batch_header(kind: MessageKind, sender: str, receiver: str, iteration: int, position: np.ndarray,
                 encoding: Encoding = Encoding.F4, compressed: bool = False) -> bytes:
    """The header bytes of a batch (everything before the body); ValueError on bad ids or stamp."""
    return header_prefix(kind, sender, receiver) + header_rest(iteration, position, encoding, compressed)


def batch_body(sections: Iterable[tuple[VarKind, np.ndarray]], compressed: bool = False) -> bytes:
    """The body of a batch from ``(variable kind, packed records)`` in increasing kind order."""
    sections = [(vk, rec) for vk, rec in sections if len(rec)]
    parts = [bytes([len(sections)])]
    for vk, rec in sections:
        parts += [_SECTION.pack(vk, len(rec)), rec.tobytes()]
    body = b"".join(parts)
    return zlib.compress(body, 6) if compressed else body


def encode_batch(kind: MessageKind, sender: str, receiver: str, iteration: int,
                 position: np.ndarray, records: Iterable[EdgeRecords], encoding: Encoding = Encoding.F4,
                 compressed: bool = False) -> bytes:
    """The wire bytes of one batch; ``records`` holds at most one block per variable kind.

    ``position (3,)`` is the sender's world position. Raises ValueError on arguments that
    cannot be encoded (bad ids, iteration outside uint64, two blocks of one kind).
    """
    head = batch_header(kind, sender, receiver, iteration, position, encoding, compressed)
    blocks = sorted((r for r in records if len(r)), key=lambda r: r.var_kind)
    kinds = [b.var_kind for b in blocks]
    if len(set(kinds)) != len(kinds):
        raise ValueError("at most one EdgeRecords block per variable kind")
    return head + batch_body([(b.var_kind, pack_records(b.var_kind, b.edge_id, b.point, b.eta, b.lam, encoding))
                              for b in blocks], compressed)


_ID_CACHE: dict[bytes, str] = {}   # robot ids already checked (bounded: MAX_ID_CACHE)
MAX_ID_CACHE = 4096
_KINDS = {int(k): k for k in MessageKind}
_VAR_KINDS = {int(k): k for k in VarKind}


def _robot_id(buf: bytes, at: int, what: str) -> tuple[str, int]:
    """The robot id at ``buf[at]`` (length byte, then UTF-8) and the offset after it."""
    if at >= len(buf):
        raise InvalidMessage(f"truncated: {what} length needs 1 byte at offset {at}, 0 left")
    n = buf[at]
    raw = buf[at + 1:at + 1 + n]
    if len(raw) < n:
        raise InvalidMessage(f"truncated: {what} needs {n} bytes at offset {at + 1}, {len(raw)} left")
    rid = _ID_CACHE.get(raw)
    if rid is None:
        try:
            rid = check_robot_id(raw.decode("utf-8"))
        except (UnicodeDecodeError, ValueError):
            raise InvalidMessage(f"bad {what} id {raw[:MAX_ID_BYTES]!r}") from None
        if len(_ID_CACHE) < MAX_ID_CACHE:
            _ID_CACHE[raw] = rid
    return rid, at + 1 + n


def _inflate(data: bytes) -> bytes:
    """The zlib stream ``data`` inflated, at most :data:`MAX_BODY_BYTES`, nothing after it."""
    z = zlib.decompressobj()
    try:
        out = z.decompress(data, MAX_BODY_BYTES)
    except zlib.error as exc:
        raise InvalidMessage(f"body does not inflate: {exc}") from None
    if z.unconsumed_tail:
        raise InvalidMessage(f"body inflates beyond {MAX_BODY_BYTES} bytes")
    if not z.eof or z.unused_data:
        raise InvalidMessage("body is not one whole zlib stream")
    return out


def parse_batch(data: bytes | bytearray | memoryview, expected_receiver: str | None = None,
                expected_sender: str | None = None) -> RawBatch | PamBatch | PaceBatch:
    """The header and framing of one batch, checked; its records unchecked (:class:`RawBatch`), or a
    covariance-phase batch checked whole (:class:`PamBatch`). Raises :class:`InvalidMessage` only (the
    batch-level rejections of :func:`decode_batch`)."""
    buf = bytes(data)
    if len(buf) < _FIXED.size:
        raise InvalidMessage(f"truncated: header needs {_FIXED.size} bytes at offset 0, {len(buf)} left")
    magic, version, kind = _FIXED.unpack_from(buf)
    if magic != MAGIC:
        raise InvalidMessage(f"bad magic {magic!r}")
    if version != SCHEMA_VERSION:
        raise InvalidMessage(f"unsupported schema version {version} (this decoder reads {SCHEMA_VERSION})")
    if kind not in _KINDS:
        raise InvalidMessage(f"unknown batch kind {kind}")
    sender, at = _robot_id(buf, _FIXED.size, "sender")
    receiver, at = _robot_id(buf, at, "receiver")
    if expected_receiver is not None and receiver != expected_receiver:
        raise InvalidMessage(f"receiver mismatch: addressed to {receiver!r}, not {expected_receiver!r}")
    if expected_sender is not None and sender != expected_sender:
        raise InvalidMessage(f"sender mismatch: says {sender!r}, expected {expected_sender!r}")
    if len(buf) < at + _STAMP.size:
        raise InvalidMessage(f"truncated: header needs {_STAMP.size} bytes at offset {at}, {len(buf) - at} left")
    iteration, x, y, z, code = _STAMP.unpack_from(buf, at)
    at += _STAMP.size
    if not (math.isfinite(x) and math.isfinite(y) and math.isfinite(z)):
        raise InvalidMessage("non-finite sender position")
    encoding = code & ~COMPRESSED
    if encoding not in _ENCODINGS:
        raise InvalidMessage(f"unknown encoding {code}")
    if code & COMPRESSED:
        buf, at = _inflate(buf[at:]), 0
    if _KINDS[kind] in PAM_KINDS:
        return _parse_pam(_KINDS[kind], sender, receiver, iteration, (x, y, z), encoding, buf, at)
    if _KINDS[kind] == MessageKind.PACE:
        if len(buf) - at != _COUNT.size:
            raise InvalidMessage(f"wrong length: a pace body is {_COUNT.size} bytes, not {len(buf) - at}")
        return PaceBatch(sender, receiver, iteration, (x, y, z), _COUNT.unpack_from(buf, at)[0])
    if at >= len(buf):
        raise InvalidMessage(f"truncated: section count needs 1 byte at offset {at}, 0 left")
    n_sections, at = buf[at], at + 1
    raw: dict[VarKind, np.ndarray] = {}
    for _ in range(n_sections):
        if len(buf) < at + _SECTION.size:
            raise InvalidMessage(f"truncated: section header needs {_SECTION.size} bytes at offset {at}, "
                                 f"{len(buf) - at} left")
        vk, k = _SECTION.unpack_from(buf, at)
        at += _SECTION.size
        if vk not in _VAR_KINDS:
            raise InvalidMessage(f"unknown variable kind {vk}")
        vk = _VAR_KINDS[vk]
        if raw and vk <= max(raw):
            raise InvalidMessage("sections out of order or repeated")
        dt = RECORD_DTYPE[_ENCODINGS[encoding]][vk]
        if k > (len(buf) - at) // dt.itemsize:
            raise InvalidMessage(f"truncated: {k} {vk.name} records need {k * dt.itemsize} bytes, "
                                 f"{len(buf) - at} left")
        raw[vk] = np.frombuffer(buf, dtype=dt, count=k, offset=at)
        at += k * dt.itemsize
    if at != len(buf):
        raise InvalidMessage(f"wrong length: {len(buf) - at} trailing bytes")
    count = sum(len(a) for a in raw.values())
    if count > 1:
        ids = np.sort(np.concatenate([a["edge"] for a in raw.values()]) if len(raw) > 1 else raw[vk]["edge"])
        if (ids[1:] == ids[:-1]).any():
            raise InvalidMessage("duplicate edge id")
    return RawBatch(_KINDS[kind], sender, receiver, iteration, (x, y, z), _ENCODINGS[encoding], raw)


def decode_batch(data: bytes | bytearray | memoryview, expected_receiver: str | None = None,
                 known_edges: Collection[int] | np.ndarray | None = None,
                 expected_sender: str | None = None) -> MessageBatch | PamBatch | PaceBatch:
    """Parse and validate one batch (a covariance-phase batch comes back as its :class:`PamBatch`, a pace
    batch as its :class:`PaceBatch`);
    raises :class:`InvalidMessage` only.

    ``expected_receiver`` / ``expected_sender`` (e.g. the robot's own id and the sender
    named by the transport key) reject a batch addressed elsewhere or spoofed;
    ``known_edges`` (edge ids, a set or a uint64 array) drops records of other edges.
    """
    b = parse_batch(data, expected_receiver, expected_sender)
    if isinstance(b, (PamBatch, PaceBatch)):
        return b
    known = None if known_edges is None else _as_ids(known_edges)
    reasons: dict[str, int] = {}
    records = {}
    for vk in VarKind:
        a = b.raw.get(vk)
        if a is None:
            records[vk] = EdgeRecords.empty(vk)
            continue
        ok, point, eta, lam = unpack_records(vk, b.encoding, a, known, reasons)
        records[vk] = EdgeRecords(vk, np.array(a["edge"][ok]), point[ok], eta[ok], lam[ok])
    return MessageBatch(b.kind, b.sender, b.receiver, b.iteration, np.array(b.position), records,
                        sum(reasons.values()), reasons, b.encoding)


def _as_ids(ids: Collection[int] | np.ndarray) -> np.ndarray:
    if isinstance(ids, np.ndarray):
        return ids.astype(np.uint64, copy=False)
    return np.fromiter(ids, dtype=np.uint64, count=len(ids))


def unpack_records(vk: VarKind, encoding: Encoding, a: np.ndarray, known: np.ndarray | None,
                   reasons: dict[str, int]) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Records ``a (K,)`` of kind ``vk`` as float64 arrays, checked: ``(ok (K,) bool, point (K, *shape),
    eta (K, d), lam (K, d, d))``, ``ok`` False for a record that is dropped, counted in ``reasons``
    (unknown edge, non-finite, not a rigid transform, Lambda not PSD). Vectorised over K."""
    k, d = len(a), TANGENT_DIM[vk]
    with np.errstate(invalid="ignore"):   # a signalling NaN in float32 (dropped below as non-finite)
        tri, wire_point, eta = (a[name].astype(np.float64) for name in ("lam", "point", "eta"))
    if encoding == Encoding.F8:
        lam = np.zeros((k, d, d))
        iu, ju = _TRIU[vk]
        lam[:, iu, ju] = tri
        lam[:, ju, iu] = tri
    else:
        with np.errstate(all="ignore"):
            lam = _gram(tri, vk)   # C C^T: PSD by construction
    n = _POSE_SIZE.get(vk)
    if n is not None:
        point = np.zeros((k, n, n))
        point[:, :n - 1, :] = wire_point.reshape(k, n - 1, n)
        point[:, n - 1, n - 1] = 1.0
    else:
        point = wire_point
    ok = np.ones(k, dtype=bool)

    def drop(bad: np.ndarray, reason: str) -> None:
        bad = bad & ok
        if bad.any():
            reasons[reason] = reasons.get(reason, 0) + int(bad.sum())
            ok[bad] = False

    if known is not None:
        drop(~np.isin(a["edge"], known), "unknown edge")
    finite = np.isfinite(wire_point).all(axis=1) & np.isfinite(eta).all(axis=1) & np.isfinite(lam).all(axis=(1, 2))
    if not finite.all():
        drop(~finite, "non-finite")
    with np.errstate(all="ignore"):
        if n is not None:
            rot = point[:, :n - 1, :n - 1]
            gram = np.einsum("kji,kjl->kil", rot, rot) - np.eye(n - 1)
            det = np.linalg.det(rot) if k else np.zeros(0)
            drop((np.abs(gram).max(axis=(1, 2), initial=0.0) > ROTATION_TOL) | ~(np.abs(det - 1.0) <= ROTATION_TOL),
                 "not a rigid transform")
        if encoding == Encoding.F8:
            drop(~_psd(lam, ok), "Lambda not positive semi-definite")
    return ok, point, eta, lam


def _psd(lam: np.ndarray, ok: np.ndarray) -> np.ndarray:
    """Mask ``(K,)``: ``lam[i]`` (finite where ``ok``) has eigenvalues >= -PSD_TOL * max |entry|.

    Scaling each matrix to max |entry| = 1 makes the test scale-free and overflow-free.
    Fast path: one batched Cholesky of ``scaled + PSD_TOL I``; only if some matrix fails
    are the eigenvalues computed, to find which.
    """
    d = lam.shape[-1]
    scale = np.abs(lam[ok]).max(axis=(1, 2), initial=0.0)
    scaled = lam[ok] / np.where(scale > 0, scale, 1.0)[:, None, None]
    out = np.ones(len(lam), dtype=bool)
    try:
        np.linalg.cholesky(scaled + PSD_TOL * np.eye(d))
    except np.linalg.LinAlgError:
        try:
            out[ok] = np.linalg.eigvalsh(scaled)[:, 0] >= -PSD_TOL
        except np.linalg.LinAlgError:
            raise InvalidMessage("Lambda eigen-decomposition failed") from None
    return out


# -- the covariance phase (Perturb-and-MAP over the links, :mod:`swarmcal.deploy.pam`) ----------------

#: Most Perturb-and-MAP lanes a batch may carry.
MAX_PAM_LANES = 1024
#: Most bytes of a batch's member mask (8 robots a byte).
MAX_MASK_BYTES = 1024
#: (observer pose, target point) tangent dimensions of a team: SE(3) and R^3, SE(2) and R^2.
PAM_DIMS = frozenset({(6, 3), (3, 2)})
_PAM_HEAD = struct.Struct("<IHIBBBH")   # session, lanes, round, which, pose dim, point dim, mask bytes
_COUNT = struct.Struct("<I")


@dataclass(frozen=True)
class PaceBatch:
    """A robot's replay progress (kind 3): ``steps`` it has finished iterating (converged, or closed)."""

    sender: str
    receiver: str
    iteration: int
    position: tuple[float, float, float]
    steps: int
    kind: MessageKind = MessageKind.PACE


def encode_pace(sender: str, receiver: str, stamp: int, position: np.ndarray, steps: int) -> bytes:
    """The wire bytes of one pace batch (:class:`PaceBatch`)."""
    if not 0 <= int(steps) < 2**32:
        raise ValueError(f"steps {steps} is outside uint32")
    return batch_header(MessageKind.PACE, sender, receiver, stamp, position) + _COUNT.pack(int(steps))


@dataclass(frozen=True, eq=False)
class PamBatch:
    """A checked batch of the covariance phase (kinds 16-18, layout in the module docstring).

    ``session``: the phase's id (seed and settings); ``lanes``: K; ``round``: the CG iteration (0: the
    setup and the first sum); ``which``: a :class:`PamSum` (sums; 0 otherwise); ``dims``: (pose, point)
    tangent dimensions; ``members``: the roster indices in the phase, sorted; ``side``: for values, 0
    the observer's pose values, 1 the target's point values, 2 the lanes of the observer's factor's
    message to the target's point (a phase with window lanes); ``records``: the structured records of
    :func:`pam_dtype` (setup, values) or the sums ``(K,)`` (empty for an abort)."""

    kind: MessageKind
    sender: str
    receiver: str
    iteration: int
    position: tuple[float, float, float]
    session: int
    lanes: int
    round: int
    which: PamSum
    dims: tuple[int, int]
    members: tuple[int, ...]
    side: int
    records: np.ndarray


@functools.lru_cache(maxsize=64)
def pam_dtype(kind: MessageKind, dims: tuple[int, int], lanes: int, side: int = 0,
              encoding: Encoding = Encoding.F8) -> np.dtype:
    """The record of a setup batch (edge id; the observer factor's contributions to the target's rows:
    the diagonal block's upper triangle ``(dt, dt)``, the coupling ``(dt, ds)`` to the observer's pose,
    row-major, and the right-hand sides ``(dt, K)``), float64, or of a values batch (edge id; ``(d, K)``
    values of the observer's pose, ``side`` 0, or of the target's point, 1 and 2), in ``encoding``'s floats."""
    ds, dt = dims
    if kind == MessageKind.PAM_SETUP:
        return np.dtype([("edge", "<u8"), ("diag", "<f8", (dt * (dt + 1) // 2,)), ("coupling", "<f8", (dt * ds,)),
                         ("g", "<f8", (dt * lanes,))])
    return np.dtype([("edge", "<u8"), ("values", _FLOAT[encoding], ((ds if side in (0, 3) else dt) * lanes,))])


def encode_pam(kind: MessageKind, sender: str, receiver: str, stamp: int, position: np.ndarray, session: int,
               lanes: int, round_: int, members: Iterable[int], dims: tuple[int, int], which: PamSum = PamSum.RZ,
               side: int = 0, records: np.ndarray | None = None, sums: np.ndarray | None = None,
               compressed: bool = False, encoding: Encoding = Encoding.F8) -> bytes:
    """The wire bytes of one covariance-phase batch (see :class:`PamBatch`; ``records`` of
    :func:`pam_dtype` for setup and values, ``sums (K,)`` for sums, none for an abort). ``encoding``:
    the values' floats (F4 halves the phase's bytes); setups and sums are always F8."""
    if kind != MessageKind.PAM_VALUES:
        encoding = Encoding.F8
    mask = _member_mask(tuple(sorted(int(m) for m in members)))
    parts = [_PAM_HEAD.pack(session, lanes, round_, which, dims[0], dims[1], len(mask)), mask]
    if kind == MessageKind.PAM_SUMS:
        parts.append(b"" if which == PamSum.ABORT else np.asarray(sums, dtype="<f8").reshape(lanes).tobytes())
    else:
        if kind == MessageKind.PAM_VALUES:
            parts.append(bytes([side]))
        rec = np.ascontiguousarray(records, dtype=pam_dtype(kind, dims, lanes, side, encoding))
        parts += [_COUNT.pack(len(records)), rec.tobytes()]
    body = b"".join(parts)
    return batch_header(kind, sender, receiver, stamp, position, encoding, compressed) + (
        zlib.compress(body, 6) if compressed else body)


@functools.lru_cache(maxsize=64)
def _member_mask(members: tuple[int, ...]) -> bytes:
    """The bitmask bytes of roster indices ``members`` (bit ``i % 8`` of byte ``i // 8``)."""
    bits = np.zeros(8 * (members[-1] // 8 + 1) if members else 0, dtype=np.uint8)
    bits[list(members)] = 1
    return np.packbits(bits, bitorder="little").tobytes()


def _parse_pam(kind: MessageKind, sender: str, receiver: str, iteration: int, position: tuple, encoding: int,
               buf: bytes, at: int) -> PamBatch:
    """The body of a covariance-phase batch, checked whole (a phase needs every number it is sent:
    anything wrong rejects the batch)."""
    if encoding != Encoding.F8 and not (kind == MessageKind.PAM_VALUES and encoding == Encoding.F4):
        raise InvalidMessage(f"covariance-phase batch of kind {int(kind)} with encoding {encoding}: it must be F8 "
                             f"(values: F8 or F4)")
    if len(buf) < at + _PAM_HEAD.size:
        raise InvalidMessage(f"truncated: covariance-phase header needs {_PAM_HEAD.size} bytes at offset {at}, "
                             f"{len(buf) - at} left")
    session, lanes, round_, which, ds, dt, nmask = _PAM_HEAD.unpack_from(buf, at)
    at += _PAM_HEAD.size
    if not 1 <= lanes <= MAX_PAM_LANES:
        raise InvalidMessage(f"covariance phase: {lanes} lanes (1 to {MAX_PAM_LANES})")
    if which not in PamSum._value2member_map_ or (which != PamSum.RZ and kind != MessageKind.PAM_SUMS):
        raise InvalidMessage(f"covariance phase: unknown sum {which} for kind {int(kind)}")
    if (ds, dt) not in PAM_DIMS:
        raise InvalidMessage(f"covariance phase: dimensions ({ds}, {dt}) are not a team's")
    if nmask > MAX_MASK_BYTES or len(buf) < at + nmask:
        raise InvalidMessage(f"covariance phase: member mask of {nmask} bytes at offset {at}, {len(buf) - at} left")
    bits = np.unpackbits(np.frombuffer(buf, dtype=np.uint8, count=nmask, offset=at), bitorder="little")
    members = tuple(int(m) for m in np.flatnonzero(bits))
    at += nmask
    side, records = 0, np.empty(0)
    if kind == MessageKind.PAM_SUMS:
        want = 0 if which == PamSum.ABORT else 8 * lanes
        if len(buf) - at != want:
            raise InvalidMessage(f"wrong length: covariance-phase sums need {want} bytes, {len(buf) - at} left")
        records = np.frombuffer(buf, dtype="<f8", count=want // 8, offset=at).astype(np.float64)
        floats = records
    else:
        if kind == MessageKind.PAM_VALUES:
            if at >= len(buf) or buf[at] not in (0, 1, 2, 3, 4):
                raise InvalidMessage("covariance phase: values side must be 0 (pose), 1 (point), 2 (a message's "
                                     "lanes to a point), 3 or 4 (the start's pose, point)")
            side, at = buf[at], at + 1
        dt_ = pam_dtype(kind, (ds, dt), lanes, side, Encoding(encoding))
        if len(buf) < at + _COUNT.size:
            raise InvalidMessage(f"truncated: record count needs {_COUNT.size} bytes at offset {at}")
        (k,), at = _COUNT.unpack_from(buf, at), at + _COUNT.size
        if len(buf) - at != k * dt_.itemsize:
            raise InvalidMessage(f"wrong length: {k} covariance-phase records need {k * dt_.itemsize} bytes, "
                                 f"{len(buf) - at} left")
        records = np.frombuffer(buf, dtype=dt_, count=k, offset=at)
        ids = np.sort(records["edge"])
        if (ids[1:] == ids[:-1]).any():
            raise InvalidMessage("duplicate edge id")
        floats = np.concatenate([records[f].ravel() for f in dt_.names[1:]]) if k else np.empty(0)
    if not np.isfinite(floats).all():
        raise InvalidMessage("covariance phase: non-finite values")
    if kind == MessageKind.PAM_SETUP and len(records):
        iu, ju = np.triu_indices(dt)
        lam = np.zeros((len(records), dt, dt))
        lam[:, iu, ju] = records["diag"]
        lam[:, ju, iu] = records["diag"]
        if not _psd(lam, np.ones(len(lam), dtype=bool)).all():
            raise InvalidMessage("covariance phase: a diagonal block is not positive semi-definite")
    return PamBatch(kind, sender, receiver, iteration, position, session, lanes, round_, PamSum(which), (ds, dt),
                    members, side, records)
