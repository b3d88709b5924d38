"""Crash-safe robot state: a node's whole graph and tables in one versioned, checksummed file.

What is saved is generic: every array of the node's :class:`~swarmcal.gbp.FactorGraph`
(each store's values, beliefs, priors, owners, flags; each batch's measurements, noise,
regulariser state and every edge's messages and linearisation points; the graph's
random state and counters) plus the arrays, scalars and JSON tables the node names
(:meth:`RobotNode.state`). A windowed graph's marginal factors are one more batch and
its conditionals more named arrays: nothing here knows which factors a node has.

File layout (little-endian)::

    8s   magic b"SWCLSTAT"
    u2   format version (= 1)
    u2   reserved (0)
    u4   H, header length
    u8   B, body length
    H    header: UTF-8 JSON {"meta": {...}, "arrays": [{"name", "dtype", "shape", "offset"}]}
    B    body: the arrays' bytes (C order), at their offsets
    32s  SHA-256 of everything before it

:func:`write_state` writes a temporary file in the same folder, fsyncs it, renames it
over the old state and fsyncs the folder, so a crash at any point leaves either the
old or the new file, whole. :func:`read_state` refuses (:class:`StateError`, the only
exception it raises) a file that is short, has another magic or version, a bad checksum,
a header that is not the schema above, a dtype outside a small whitelist, or arrays
outside the body; :func:`load_graph` refuses one that does not fit the graph.
"""

from __future__ import annotations

import hashlib
import io
import json
import os
import struct
from collections.abc import Mapping
from pathlib import Path
from typing import Any, BinaryIO

import numpy as np

from swarmcal.gbp import FactorGraph

MAGIC = b"SWCLSTAT"
FORMAT_VERSION = 1
STATE_FILE = "state.swst"
_HEAD = struct.Struct("<8sHHIQ")
_DIGEST = 32
#: dtypes a state file may hold (no objects, no pickles)
DTYPES = frozenset({"<f8", "<i8", "<u8", "|b1"})
MAX_HEADER_BYTES = 1 << 24


class StateError(ValueError):
    """A state file that cannot be used; ``str()`` names the file and says why."""


# -- the file ------------------------------------------------------------------------------
def _stream(out: BinaryIO, arrays: Mapping[str, np.ndarray], meta: Mapping[str, Any]) -> None:
    """Write a state file holding ``arrays`` (name -> array) and ``meta`` (JSON-able) to ``out``.

    The arrays' bytes go to ``out`` straight from the arrays (views; a strided view in pieces of at
    most :data:`PIECE_BYTES`) and the checksum is taken as they pass, so a save allocates no
    temporary of the state's size: a robot saving a few-MiB state every K steps keeps a flat
    resident set (large freed temporaries raise glibc's mmap threshold and stay in the heap).
    """
    entries, offset = [], 0
    for name, a in arrays.items():
        a = np.asarray(a)
        dt = a.dtype.newbyteorder("<") if a.dtype.byteorder == ">" else a.dtype
        if dt.str not in DTYPES:
            raise ValueError(f"state array {name!r} has dtype {dt.str}, not one of {sorted(DTYPES)}")
        entries.append({"name": name, "dtype": dt.str, "shape": list(a.shape), "offset": offset})
        offset += a.nbytes
    header = json.dumps({"meta": dict(meta), "arrays": entries}, separators=(",", ":")).encode()
    digest = hashlib.sha256()

    def put(chunk) -> None:
        digest.update(chunk)
        out.write(chunk)

    put(_HEAD.pack(MAGIC, FORMAT_VERSION, 0, len(header), offset))
    put(header)
    for e, a in zip(entries, arrays.values()):
        for piece in _pieces(np.asarray(a).astype(e["dtype"], copy=False)):
            put(memoryview(piece.reshape(-1).view(np.uint8)))
    out.write(digest.digest())


#: the largest copy :func:`_stream` makes of a strided array (it writes one in pieces)
PIECE_BYTES = 1 << 16


def _pieces(a: np.ndarray):
    """C-contiguous arrays whose bytes, one after the other, are ``a``'s in C order: ``a`` itself if it
    is contiguous, else its sub-arrays along the first axis (copied once they are small)."""
    if a.flags.c_contiguous:
        yield a
    elif a.nbytes <= PIECE_BYTES or a.ndim == 1:
        yield np.ascontiguousarray(a)
    else:
        for sub in a:
            yield from _pieces(sub)


def encode_state(arrays: Mapping[str, np.ndarray], meta: Mapping[str, Any]) -> bytes:
    """The bytes of a state file holding ``arrays`` (name -> array) and ``meta`` (JSON-able)."""
    buf = io.BytesIO()
    _stream(buf, arrays, meta)
    return buf.getvalue()


def decode_state(data: bytes, source: str = "state") -> tuple[dict[str, np.ndarray], dict[str, Any]]:
    """``(arrays, meta)`` of the bytes of a state file; :class:`StateError` (naming ``source``) if unusable."""
    def bad(why: str) -> StateError:
        return StateError(f"{source}: {why}; the state is refused")

    data = bytes(data)
    if len(data) < _HEAD.size + _DIGEST:
        raise bad(f"truncated ({len(data)} bytes)")
    magic, version, _, h, b = _HEAD.unpack_from(data)
    if magic != MAGIC:
        raise bad("not a swarmcal state file (bad magic)")
    if version != FORMAT_VERSION:
        raise bad(f"format version {version}, this swarmcal reads version {FORMAT_VERSION}")
    if len(data) != _HEAD.size + h + b + _DIGEST:
        raise bad(f"truncated or padded ({len(data)} bytes, the header says {_HEAD.size + h + b + _DIGEST})")
    if hashlib.sha256(memoryview(data)[:-_DIGEST]).digest() != data[-_DIGEST:]:
        raise bad("checksum mismatch (corrupt)")
    if h > MAX_HEADER_BYTES:
        raise bad(f"header of {h} bytes")
    try:
        header = json.loads(data[_HEAD.size:_HEAD.size + h].decode())
    except (UnicodeDecodeError, ValueError, RecursionError) as exc:
        raise bad(f"header is not JSON ({exc.__class__.__name__})") from None
    if not isinstance(header, dict) or not isinstance(header.get("meta"), dict) \
            or not isinstance(header.get("arrays"), list):
        raise bad("header lacks meta / arrays")
    body = memoryview(data)[_HEAD.size + h:_HEAD.size + h + b]
    arrays: dict[str, np.ndarray] = {}
    for e in header["arrays"]:
        if not isinstance(e, dict) or not isinstance(e.get("name"), str) or e.get("dtype") not in DTYPES \
                or not isinstance(e.get("shape"), list) or not isinstance(e.get("offset"), int) \
                or isinstance(e.get("offset"), bool) \
                or not all(isinstance(s, int) and not isinstance(s, bool) and 0 <= s < 2**40 for s in e["shape"]):
            raise bad(f"bad array entry {str(e)[:80]}")
        dt = np.dtype(e["dtype"])
        count = int(np.prod(e["shape"], dtype=object))
        lo, hi = e["offset"], e["offset"] + count * dt.itemsize
        if lo < 0 or hi > b or e["name"] in arrays:
            raise bad(f"array {e['name'][:40]!r} is outside the body or repeated")
        arrays[e["name"]] = np.frombuffer(body[lo:hi], dtype=dt).reshape(e["shape"]).copy()
    return arrays, header["meta"]


def write_state(directory: Path, arrays: Mapping[str, np.ndarray], meta: Mapping[str, Any]) -> Path:
    """Write ``directory/state.swst`` atomically (temporary file, fsync, rename, fsync of the folder)."""
    directory = Path(directory)
    directory.mkdir(parents=True, exist_ok=True)
    path = directory / STATE_FILE
    tmp = directory / f".{STATE_FILE}.tmp-{os.getpid()}"
    with open(tmp, "wb") as f:
        _stream(f, arrays, meta)
        f.flush()
        os.fsync(f.fileno())
    os.replace(tmp, path)
    fd = os.open(directory, os.O_RDONLY)
    try:
        os.fsync(fd)
    finally:
        os.close(fd)
    return path


def read_state(directory: Path) -> tuple[dict[str, np.ndarray], dict[str, Any]] | None:
    """The state in ``directory`` (None if there is none); :class:`StateError` if it is unusable.

    Temporary files left by a write that was cut short are removed: the state they were
    to replace is still whole.
    """
    directory = Path(directory)
    for tmp in directory.glob(f".{STATE_FILE}.tmp-*"):
        tmp.unlink(missing_ok=True)
    path = directory / STATE_FILE
    if not path.exists():
        return None
    try:
        data = path.read_bytes()
    except OSError as exc:
        raise StateError(f"{path}: cannot be read ({exc}); the state is refused") from None
    return decode_state(data, str(path))


def set_aside(directory: Path) -> Path:
    """Move an unusable ``directory/state.swst`` out of the way (to ``state.swst.rejected-N``)."""
    path = Path(directory) / STATE_FILE
    k = 0
    while (dest := path.with_name(f"{STATE_FILE}.rejected-{k}")).exists():
        k += 1
    os.replace(path, dest)
    return dest


# -- a graph's arrays ----------------------------------------------------------------------
def graph_arrays(graph: FactorGraph, prefix: str = "graph") -> tuple[dict[str, np.ndarray], dict[str, Any]]:
    """Every used row of every array of ``graph`` (name -> array) and its counters and random state."""
    arrays: dict[str, np.ndarray] = {}
    for sname, st in graph.stores.items():
        for a in st._arrays:
            arrays[f"{prefix}/store/{sname}/{a}"] = getattr(st, a)[: st.n]
    for bname, batch in graph.batches.items():
        for a in batch._arrays:
            if getattr(batch, a) is not None:
                arrays[f"{prefix}/batch/{bname}/{a}"] = getattr(batch, a)[: batch.n]
        for k, e in enumerate(batch.edges):
            for a in e._arrays:
                arrays[f"{prefix}/batch/{bname}/edge{k}/{a}"] = getattr(e, a)[: batch.n]
    meta = {"stores": {s: st.n for s, st in graph.stores.items()},
            "batches": {b: bt.n for b, bt in graph.batches.items()},
            "iterations": graph.iterations, "nonfinite": graph.nonfinite,
            "rng": graph.rng.bit_generator.state}
    return arrays, meta


def _fit(a: np.ndarray, n: int, like: np.ndarray, what: str, bad) -> np.ndarray:
    """``a`` checked to be ``n`` rows shaped and typed like the rows of ``like``."""
    want = (n,) + like.shape[1:]
    if a.shape != want or a.dtype != like.dtype:
        raise bad(f"{what} is {a.dtype}{list(a.shape)}, the graph wants {like.dtype}{list(want)}")
    if a.dtype.kind == "f" and not np.isfinite(a).all() and not what.endswith("/energy"):
        raise bad(f"{what} is not finite")
    if a.dtype.kind == "b" and (a.view(np.uint8) > 1).any():
        raise bad(f"{what} holds bytes that are not booleans")
    return a


def load_graph(graph: FactorGraph, arrays: Mapping[str, np.ndarray], meta: Mapping[str, Any],
               source: str = "state", prefix: str = "graph") -> list:
    """Check that ``arrays``/``meta`` (from :func:`graph_arrays`) fit ``graph``; the assignments to do.

    Nothing is changed here: apply the returned list with :func:`apply` once every check
    of the caller has passed too, so a refused state is never half-loaded.
    """
    def bad(why: str) -> StateError:
        return StateError(f"{source}: {why}; the state is refused")

    try:
        sizes, bsizes = dict(meta["stores"]), dict(meta["batches"])
        counters = (int(meta["iterations"]), int(meta["nonfinite"]))
        rng = np.random.Generator(type(graph.rng.bit_generator)())
        rng.bit_generator.state = meta["rng"]
    except (KeyError, TypeError, ValueError, OverflowError) as exc:
        raise bad(f"graph counters or random state unreadable ({exc.__class__.__name__})") from None
    if set(sizes) != set(graph.stores) or set(bsizes) != set(graph.batches):
        raise bad(f"stores {sorted(sizes)} / batches {sorted(bsizes)} are not the graph's")
    if not all(isinstance(v, int) and 0 <= v < 2**31 for v in [*sizes.values(), *bsizes.values()]):
        raise bad("negative or huge store / batch sizes")
    plan: list = []
    used = set()

    def take(name: str, n: int, like: np.ndarray) -> np.ndarray:
        if name not in arrays:
            raise bad(f"array {name} is missing")
        used.add(name)
        return _fit(arrays[name], n, like, name, bad)

    for sname, st in graph.stores.items():
        n = sizes[sname]
        plan.append((st, "n", n))
        for a in st._arrays:
            plan.append((st, a, _grown(take(f"{prefix}/store/{sname}/{a}", n, getattr(st, a)))))
    for bname, batch in graph.batches.items():
        n = bsizes[bname]
        plan.append((batch, "n", n))
        for a in batch._arrays:
            like = getattr(batch, a)
            name = f"{prefix}/batch/{bname}/{a}"
            if like is None and name in arrays:   # measurements arrive with the first factor
                like = np.zeros((0,) + arrays[name].shape[1:])
            if like is not None:
                plan.append((batch, a, _grown(take(name, n, like))))
        for k, e in enumerate(batch.edges):
            for a in e._arrays:
                v = take(f"{prefix}/batch/{bname}/edge{k}/{a}", n, getattr(e, a))
                if a == "var" and len(v) and (v.min() < 0 or v.max() >= sizes[e.store.name]):
                    raise bad(f"{bname} slot {k} refers to variables outside store {e.store.name}")
                plan.append((e, a, _grown(v)))
    extra = {k for k in arrays if k.startswith(prefix + "/")} - used
    if extra:
        raise bad(f"arrays the graph does not have: {sorted(extra)[:3]}")
    plan += [(graph, "iterations", counters[0]), (graph, "nonfinite", counters[1]), (graph, "rng", rng)]
    plan.append((graph, "_scatter", {}))
    return plan


def _grown(a: np.ndarray) -> np.ndarray:
    """``a`` with room to grow (the stores' and batches' arrays are capacity-sized)."""
    cap = max(16, 2 * len(a))
    out = np.zeros((cap,) + a.shape[1:], dtype=a.dtype)
    out[: len(a)] = a
    return out


def apply(plan: list) -> None:
    """Do the assignments of :func:`load_graph` (and the caller's): ``(object, attribute, value)``."""
    for obj, attr, value in plan:
        setattr(obj, attr, value)


def dataset_fingerprint(dataset, robot: int) -> str:
    """SHA-256 (hex) of what robot ``robot`` of ``dataset`` reads: the team, its log and calibration."""
    h = hashlib.sha256(json.dumps([list(dataset.robots), int(dataset.steps)]).encode())
    mine = dataset.meas_observer == robot
    for a in (dataset.prior[robot], dataset.odometry[robot], dataset.T_BS[robot], dataset.t_BM[robot],
              dataset.meas_t[mine], dataset.meas_target[mine], dataset.meas_z[mine]):
        h.update(np.ascontiguousarray(a, dtype=np.float64))
    return h.hexdigest()
