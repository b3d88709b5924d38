"""The swarmcal dataset / estimate format (``docs/format.md``, versions 1 and 2, 3D and 2D).

Robot ``i`` is ``robots[i]``; poses are ``(..., 4, 4)`` homogeneous matrices in 3D and ``(..., 3, 3)``
SE(2) matrices in 2D (``dim: 2``, version 2), ``T_AB`` being the pose of frame B in frame A; points
are ``(..., dim)``. A 2D file is the 3D one with the columns the plane lacks absent or zero and the
heading ``theta`` for the quaternion (:func:`planar`). Readers accept ``name.csv`` or ``name.csv.gz``,
find columns by header name, ignore extra columns, unknown meta keys and unknown
files, and raise :class:`DatasetError` on every case of the spec's Validity section.
Error messages name the file, the *line* of the file (the header is line 1, the
first data row line 2) and what was expected. Blank lines are skipped.

Writers use the spec's column order, normalise quaternions (``w >= 0``) and write
floats with ``repr`` precision, so every number in a file round-trips exactly
(rotation matrices are rebuilt from the stored quaternion, i.e. to ~1 ulp).
"""

from __future__ import annotations

import csv
import gzip
import io as _io
import json
import math
import re
from collections.abc import Iterable, Sequence
from dataclasses import dataclass, field, replace
from pathlib import Path

import numpy as np

from swarmcal.lie import SE2, SE3, SO3, wrap_angle

FORMAT = "swarmcal-dataset"
VERSION = 1
#: version 2 adds the optional files of more sensors (landmarks, tags and the catalogue's sensors)
VERSIONS = (1, 2)
QUATERNION_TOLERANCE = 1e-3
ROBOT_ID = re.compile(r"[A-Za-z0-9_.-]+")
#: The pose group of each ``dim`` (meta.json); version 1 is 3D only.
POSE_GROUPS = {2: SE2, 3: SE3}


class DatasetError(ValueError):
    """A dataset or estimate that violates the format; the message names file and line."""


# --------------------------------------------------------------------------- data


@dataclass
class GroundTruth:
    """Ground truth of a dataset with N robots and T steps.

    poses: (N, T+1, 4, 4) T_WB at t = 0..T; T_BS: (N, 4, 4); t_BM: (N, 3) (2D: SE(2) poses, points
    (N, 2)); outliers: (K, 3) int rows [t, observer, target] of the measurements replaced by
    outliers, or None when groundtruth/outliers.csv is absent.
    """

    poses: np.ndarray
    T_BS: np.ndarray
    t_BM: np.ndarray
    outliers: np.ndarray | None = None
    #: version 2: the tags' calibration ``(A, dim + 1)`` [t_BA (dim,), range offset (m)] in the order of
    #: :attr:`Dataset.tags` (``groundtruth/tags.csv``), None when absent
    tags: np.ndarray | None = None


@dataclass
class Estimate:
    """A solver's estimate: poses (N, T+1, 4, 4) T_WB, T_BS (N, 4, 4), t_BM (N, 3) (2D: SE(2), (N, 2)).

    Optional marginal standard deviations: pose_sigma (N, T+1, 6)
    [sigma_x, sigma_y, sigma_z (world, m), sigma_rx, sigma_ry, sigma_rz (body, rad)],
    bs_sigma (N, 6) [translation (m), rotation tangent (rad)], bm_sigma (N, 3) (m); in 2D
    (N, T+1, 3) [sigma_x, sigma_y, sigma_rz], (N, 3), (N, 2).
    Optional full covariances (``covariance.csv``, spec version 1.1), in the same frames:
    pose_cov (N, T+1, 6, 6), bs_cov (N, 6, 6), bm_cov (N, 3, 3); the sigmas are the square
    roots of their diagonals.
    """

    robots: list[str]
    poses: np.ndarray
    T_BS: np.ndarray
    t_BM: np.ndarray
    pose_sigma: np.ndarray | None = None
    bs_sigma: np.ndarray | None = None
    bm_sigma: np.ndarray | None = None
    pose_cov: np.ndarray | None = None
    bs_cov: np.ndarray | None = None
    bm_cov: np.ndarray | None = None
    #: version 2: the tags' calibration ``(A, dim + 1)`` [t_BA, range offset (m)] (``tags.csv``) and its
    #: marginal sigmas ``(A, dim + 1)``, in the order of :attr:`Dataset.tags`
    tags: np.ndarray | None = None
    tag_sigma: np.ndarray | None = None


@dataclass
class Landmarks:
    """Surveyed or guessed points of the world (``landmarks.csv``): ``ids`` (L,), ``position (L, dim)``
    m, ``sigma (L,)`` m per axis (the prior's)."""

    ids: list[str]
    position: np.ndarray
    sigma: np.ndarray


@dataclass
class Tags:
    """Point sensors on the robots (``tags.csv``, UWB antennas): ``robot (A,)`` robot index, ``ids``
    (A,), the prior of their lever arm ``position (A, dim)`` (t_BA, m) with ``sigma (A,)`` per axis, and
    of their constant range offset (antenna delay), mean 0 with ``offset_sigma (A,)`` (the optional
    column ``sigma_offset``; 0: not estimated)."""

    robot: np.ndarray
    ids: list[str]
    position: np.ndarray
    sigma: np.ndarray
    offset_sigma: np.ndarray

    def slots(self, robots: int) -> np.ndarray:
        """``(A,)`` each tag's index among its robot's tags (the order of the file)."""
        slot = np.zeros(len(self.ids), dtype=np.int64)
        for i in range(robots):
            mine = np.flatnonzero(self.robot == i)
            slot[mine] = np.arange(len(mine))
        return slot


@dataclass
class Dataset:
    """What a team of N robots recorded over T steps (robot i is robots[i]).

    prior: (N, 4, 4) T_WB(0) mean; prior_sigma: (N, 2) [sigma_t (W, m), sigma_r (rad)].
    T_BS: (N, 4, 4) factory sensor calibration; bs_sigma: (N, 2) [sigma_t, sigma_r].
    t_BM: (N, 3) factory marker position in B; bm_sigma: (N,) (m).
    odometry: (N, T, 4, 4) with odometry[i, t-1] = T_{B(t-1) B(t)}; odometry_sigma: (N, T, 2).
    meas_t, meas_observer, meas_target: (M,) int, sorted by (t, observer, target);
    meas_z: (M, 3) [range (m), azimuth, elevation (rad)] of the target's marker in the
    observer's sensor frame S; meas_sigma: (M, 3).
    2D (``dim`` 2): SE(2) poses (..., 3, 3), points (N, 2), meas_z and meas_sigma (M, 2) [range, azimuth].
    """

    robots: list[str]
    steps: int
    description: str
    prior: np.ndarray
    prior_sigma: np.ndarray
    T_BS: np.ndarray
    bs_sigma: np.ndarray
    t_BM: np.ndarray
    bm_sigma: np.ndarray
    odometry: np.ndarray
    odometry_sigma: np.ndarray
    meas_t: np.ndarray
    meas_observer: np.ndarray
    meas_target: np.ndarray
    meas_z: np.ndarray
    meas_sigma: np.ndarray
    groundtruth: GroundTruth | None = None
    landmarks: Landmarks | None = None
    tags: Tags | None = None
    #: version 2: the observations of the catalogue's other sensors, by sensor name
    #: (:class:`swarmcal.sensors.Observations`)
    observations: dict = field(default_factory=dict)

    @property
    def dim(self) -> int:
        """2 (SE(2) poses) or 3 (SE(3))."""
        return self.prior.shape[-1] - 1

    @property
    def group(self):
        """The pose group, SE(2) or SE(3)."""
        return POSE_GROUPS[self.dim]

    @property
    def version(self) -> int:
        """The format version the dataset needs: 2 when it is 2D or has any file of version 2."""
        v2 = self.dim == 2 or self.landmarks is not None or self.tags is not None or self.observations
        return 2 if v2 else 1

    def initial_guess(self) -> Estimate:
        """The spec's initial guess: T_WB(0) = prior, T_WB(t) = T_WB(t-1) odometry(t), factory calibration."""
        poses = np.empty((len(self.robots), self.steps + 1) + self.prior.shape[1:])
        poses[:, 0] = self.prior
        for t in range(1, self.steps + 1):
            poses[:, t] = self.group.compose(poses[:, t - 1], self.odometry[:, t - 1])
        tags = None if self.tags is None else np.column_stack([self.tags.position, np.zeros(len(self.tags.ids))])
        return Estimate(list(self.robots), poses, self.T_BS.copy(), self.t_BM.copy(), tags=tags)


# ------------------------------------------------------------------------ schemas
# A schema maps column name -> kind, in the spec's column order.

ROBOT, STEP, NUMBER, SIGMA, TEXT = "robot", "step", "number", "sigma", "text"


def _pose_columns(prefix: str = "") -> dict[str, str]:
    return {prefix + c: NUMBER for c in ("x", "y", "z", "qx", "qy", "qz", "qw")}


def _sigma_columns(names: Iterable[str]) -> dict[str, str]:
    return {n: SIGMA for n in names}


_MARKER = {c: NUMBER for c in ("bm_x", "bm_y", "bm_z")}
PRIOR = {"robot": ROBOT, **_pose_columns(), **_sigma_columns(("sigma_t", "sigma_r"))}
CALIBRATION = {"robot": ROBOT, **_pose_columns("bs_"), **_MARKER}
CALIBRATION_PRIOR = {
    "robot": ROBOT,
    **_pose_columns("bs_"),
    **_sigma_columns(("bs_sigma_t", "bs_sigma_r")),
    **_MARKER,
    "bm_sigma_t": SIGMA,
}
POSES = {"robot": ROBOT, "t": STEP, **_pose_columns()}
ODOMETRY = {**POSES, **_sigma_columns(("sigma_t", "sigma_r"))}
MEASUREMENTS = {
    "t": STEP,
    "observer": ROBOT,
    "target": ROBOT,
    "range": NUMBER,
    "azimuth": NUMBER,
    "elevation": NUMBER,
    **_sigma_columns(("sigma_range", "sigma_azimuth", "sigma_elevation")),
}
OUTLIERS = {"t": STEP, "observer": ROBOT, "target": ROBOT}
POSE_SIGMA = _sigma_columns(f"sigma_{a}" for a in ("x", "y", "z", "rx", "ry", "rz"))
BS_SIGMA = _sigma_columns(f"bs_sigma_{a}" for a in ("x", "y", "z", "rx", "ry", "rz"))
BM_SIGMA = _sigma_columns(f"bm_sigma_{a}" for a in ("x", "y", "z"))

#: 2D (``dim: 2``): the last parts of the 3D column names the plane lacks (absent, or present and zero within
#: :data:`PLANAR_TOLERANCE`): heights, elevations, the quaternion's tilt and the rotation tangents about x, y
PLANAR_ABSENT = frozenset({"z", "elevation", "qx", "qy", "rx", "ry"})
PLANAR_TOLERANCE = 1e-9
#: 2D: names a reader also accepts for a column (the spec's "range-bearing ``range,bearing``")
PLANAR_ALIASES = {"bearing": "azimuth", "sigma_bearing": "sigma_azimuth"}
#: 2D: largest disagreement (rad) between a ``theta`` column and a quaternion given beside it
HEADING_TOLERANCE = 1e-6


def planar(name: str) -> str | None:
    """The 2D column of the 3D column ``name``: None where the plane has none (:data:`PLANAR_ABSENT`, and
    the quaternion's ``qw``), the heading ``theta`` for its ``qz`` (``bs_qz`` -> ``bs_theta``), else ``name``."""
    last = name.rpartition("_")[2]
    if last in PLANAR_ABSENT or last == "qw":
        return None
    return name[: len(name) - 2] + "theta" if last == "qz" else name


def schema_for(schema: dict[str, str], dim: int) -> dict[str, str]:
    """A 3D schema's columns in a ``dim``-dimensional file (:func:`planar` in 2D), in its order."""
    return dict(schema) if dim == 3 else {planar(c): k for c, k in schema.items() if planar(c)}


_EXPECTED = {
    ROBOT: "a robot id listed in meta.json",
    NUMBER: "a finite number",
    SIGMA: "a finite number > 0 (a standard deviation)",
}


# ------------------------------------------------------------------ table reading


class _Table:
    """A parsed CSV table: typed columns, the file line of each row, and its key ranges."""

    def __init__(self, file: Path, robots: Sequence[str], steps: tuple[int, int], dim: int = 3):
        self.file, self.robots, self.steps, self.dim = file, robots, steps, dim
        self.lines = np.zeros(0, dtype=int)
        self.columns: dict[str, np.ndarray] = {}
        self.kinds: dict[str, str] = {}

    def __contains__(self, name: str) -> bool:
        return name in self.columns

    def __getitem__(self, name: str) -> np.ndarray:
        return self.columns[name]

    def error(self, row: int | None, message: str) -> DatasetError:
        where = f"{self.file}, line {self.lines[row]}" if row is not None else str(self.file)
        return DatasetError(f"{where}: {message}")

    def stack(self, names: Iterable[str]) -> np.ndarray:
        """(K, n) float array of the named columns (3D names: in 2D those the plane has, :func:`planar`)."""
        names = [n for n in names if self.dim == 3 or planar(n)]
        return np.stack([self.columns[n] for n in names], axis=-1).astype(float)

    def key_size(self, name: str) -> int:
        return len(self.robots) if self.kinds[name] == ROBOT else self.steps[1] - self.steps[0] + 1

    def key_offset(self, name: str) -> int:
        return 0 if self.kinds[name] == ROBOT else self.steps[0]

    def describe(self, name: str, value: int) -> str:
        if self.kinds[name] == ROBOT:
            return f"{name} '{self.robots[value]}'"
        return f"{name} = {value}"


def _locate(root: Path, name: str) -> Path | None:
    """``root/name`` or ``root/name.gz``, whichever exists (None if neither, error if both)."""
    plain, packed = root / name, root / (name + ".gz")
    if plain.exists() and packed.exists():
        raise DatasetError(f"{plain}: both {name} and {name}.gz present, expected only one of the two")
    return plain if plain.exists() else packed if packed.exists() else None


def _open_text(path: Path):
    if path.suffix == ".gz":
        return _io.TextIOWrapper(gzip.open(path, "rb"), encoding="utf-8-sig", newline="")
    return open(path, encoding="utf-8-sig", newline="")


def _read_rows(path: Path) -> tuple[list[str], list[list[str]], list[int]]:
    """Header, data rows (fields stripped) and their line numbers; blank lines skipped."""
    try:
        with _open_text(path) as f:
            reader = csv.reader(f)
            header = next(reader, None)
            rows, lines = [], []
            for row in reader:
                if row and any(field.strip() for field in row):
                    rows.append([field.strip() for field in row])
                    lines.append(reader.line_num)
    except (OSError, UnicodeDecodeError, csv.Error, EOFError) as err:
        raise DatasetError(f"{path}: cannot be read as UTF-8 CSV ({err})") from err
    if header is None:
        raise DatasetError(f"{path}, line 1: empty file, expected a header row")
    return [h.strip() for h in header], rows, lines


def _convert(table: _Table, name: str, kind: str, values: list[str]) -> np.ndarray:
    """Parse one column's strings per its kind; the first bad value raises."""
    lo, hi = table.steps
    if kind == ROBOT:
        ids = {r: i for i, r in enumerate(table.robots)}
        out = np.array([ids.get(v, -1) for v in values], dtype=int)
        bad = np.flatnonzero(out < 0)
        expected = _EXPECTED[ROBOT]
    elif kind == STEP:
        out = np.array([min(max(_parse(int, v, lo - 1), lo - 1), hi + 1) for v in values], dtype=np.int64)
        bad = np.flatnonzero((out < lo) | (out > hi))
        expected = f"an integer step in {lo}..{hi}"
    elif kind == TEXT:
        return np.array(values, dtype=object)
    else:
        out = np.array([_parse(float, v, math.nan) for v in values], dtype=float)
        ok = np.isfinite(out) & ((out > 0) if kind == SIGMA else True)
        bad = np.flatnonzero(~ok)
        expected = _EXPECTED[kind]
    if bad.size:
        raise table.error(bad[0], f"column '{name}' is '{values[bad[0]]}', expected {expected}")
    return out


def _parse(cast, text: str, default):
    try:
        return cast(text)
    except ValueError:
        return default


def _read_table(
    root: Path,
    name: str,
    schema: dict[str, str],
    robots: Sequence[str],
    steps: tuple[int, int] = (0, 0),
    optional: Sequence[dict[str, str]] = (),
    required: bool = True,
    dim: int = 3,
) -> _Table | None:
    """Read ``root/name[.gz]`` with the columns of ``schema`` (plus each ``optional`` group
    that has any column in the header, then all of them), validating every value.

    ``steps = (lo, hi)`` is the valid range of STEP columns. Returns None for an absent
    file when not ``required``. ``dim`` 2: the schema's 2D columns (:func:`planar`, 3D names in
    ``schema``), read by :func:`_read_planar`.
    """
    path = _locate(root, name)
    if path is None:
        if required:
            raise DatasetError(f"{root / name}: missing file (expected {name} or {name}.gz)")
        return None
    header, rows, lines = _read_rows(path)
    table = _Table(path, robots, steps, dim)
    table.lines = np.array(lines, dtype=int)
    if dim == 2:
        header = [PLANAR_ALIASES[h] if PLANAR_ALIASES.get(h, h) not in header else h for h in header]
    full = dict(schema)
    for group in optional:
        if any(c in header for c in group):
            full.update(group)
    wanted = schema_for(full, dim)
    for column in wanted:
        if column not in header and not _yaw_quaternion(column, header):
            also = f" (or a quaternion {column[:-5]}qz, {column[:-5]}qw)" if column.endswith("theta") else ""
            raise DatasetError(f"{path}, line 1: missing column '{column}'{also} in the header")
        if header.count(column) > 1:
            raise DatasetError(f"{path}, line 1: column '{column}' appears more than once in the header")
    for k, row in enumerate(rows):
        if len(row) < len(header):
            raise table.error(k, f"short row with {len(row)} fields, expected {len(header)} (one per header column)")
    for column, kind in wanted.items():
        if column in header:
            j = header.index(column)
            table.columns[column] = _convert(table, column, kind, [row[j] for row in rows])
            table.kinds[column] = kind
    if dim == 2:
        _read_planar(table, header, rows, full)
    return table


def _yaw_quaternion(theta: str, header: list[str]) -> bool:
    """Whether ``header`` gives the 2D heading ``{p}theta`` as a quaternion (``{p}qz`` and ``{p}qw``)."""
    prefix = theta[:-5]
    return theta.endswith("theta") and {prefix + "qz", prefix + "qw"} <= set(header)


def _read_planar(table: _Table, header: list[str], rows: list[list[str]], schema: dict[str, str]) -> None:
    """The 2D rules of a table read with the 3D ``schema``: a column the plane lacks (:data:`PLANAR_ABSENT`) is
    zero where present; a quaternion ``{p}qx..qw`` (``qx``, ``qy`` absent or zero) is a unit yaw rotation
    whose heading fills an absent ``{p}theta`` and agrees with a present one."""

    def numbers(name: str) -> np.ndarray:
        return _convert(table, name, NUMBER, [row[header.index(name)] for row in rows])

    for name in schema:
        if name in header and planar(name) is None and not name.endswith("qw"):
            bad = np.flatnonzero(np.abs(numbers(name)) > PLANAR_TOLERANCE)
            if bad.size:
                raise table.error(bad[0], f"column '{name}' is '{rows[bad[0]][header.index(name)]}', expected 0 "
                                          f"(or the column absent) in a 2D dataset (dim 2)")
    for name in schema:
        prefix, theta = name[:-2], name[:-2] + "theta"
        if not name.endswith("qz") or not _yaw_quaternion(theta, header):
            continue
        qz, qw = numbers(prefix + "qz"), numbers(prefix + "qw")
        norm = np.hypot(qz, qw)
        bad = np.flatnonzero(np.abs(norm - 1.0) > QUATERNION_TOLERANCE)
        if bad.size:
            raise table.error(bad[0], f"quaternion ({prefix}qz,{prefix}qw) has norm {float(norm[bad[0]])!r}, "
                                      f"expected 1 within {QUATERNION_TOLERANCE}")
        heading = 2.0 * np.arctan2(qz, qw)
        if theta not in table:
            table.columns[theta], table.kinds[theta] = wrap_angle(heading), NUMBER
            continue
        off = np.abs(wrap_angle(table[theta] - heading))
        bad = np.flatnonzero(off > HEADING_TOLERANCE)
        if bad.size:
            raise table.error(bad[0], f"column '{theta}' is {float(table[theta][bad[0]])!r}, the quaternion "
                                      f"({prefix}qz,{prefix}qw) gives {float(wrap_angle(heading[bad[0]]))!r}, "
                                      f"expected the same heading within {HEADING_TOLERANCE} rad")


# --------------------------------------------------------------- row-level checks


def _rotations(table: _Table, prefix: str = "") -> np.ndarray:
    """(K, 3, 3) rotations of the ``{prefix}qx..qw`` columns; rejects non-unit quaternions."""
    names = [prefix + c for c in ("qx", "qy", "qz", "qw")]
    q = table.stack(names)
    norm = np.linalg.norm(q, axis=-1)
    bad = np.flatnonzero(np.abs(norm - 1.0) > QUATERNION_TOLERANCE)
    if bad.size:
        raise table.error(
            bad[0],
            f"quaternion ({','.join(names)}) has norm {float(norm[bad[0]])!r}, "
            f"expected 1 within {QUATERNION_TOLERANCE}",
        )
    return SO3.from_quaternion(q)


def _poses(table: _Table, prefix: str = "") -> np.ndarray:
    """(K, 4, 4) poses of the ``{prefix}x..qw`` columns; in 2D (K, 3, 3) of ``{prefix}x,y,theta``."""
    if table.dim == 2:
        return SE2.from_xytheta(table.stack(prefix + c for c in ("x", "y", "theta")))
    t = table.stack(prefix + c for c in ("x", "y", "z"))
    return SE3.from_rotation_translation(_rotations(table, prefix), t)


def _distinct(table: _Table) -> None:
    """Rejects a row whose observer is its target."""
    bad = np.flatnonzero(table["observer"] == table["target"])
    if bad.size:
        robot = table.robots[table["observer"][bad[0]]]
        raise table.error(bad[0], f"observer equals target ('{robot}'), expected two different robots")


def _keys(table: _Table, keys: Sequence[str]) -> tuple[np.ndarray, tuple[int, ...]]:
    """Flat grid index of each row's key and the grid shape; rejects repeated keys."""
    shape = tuple(table.key_size(k) for k in keys)
    flat = np.ravel_multi_index(tuple(table[k] - table.key_offset(k) for k in keys), shape)
    order = np.argsort(flat, kind="stable")
    repeated = np.flatnonzero(flat[order][1:] == flat[order][:-1])
    if repeated.size:
        row = order[repeated + 1].min()
        first = order[np.searchsorted(flat[order], flat[row])]
        key = ", ".join(table.describe(k, table[k][row]) for k in keys)
        raise table.error(row, f"duplicate row for {key} (first on line {table.lines[first]}), expected at most one")
    return flat, shape


def _grid(table: _Table, keys: Sequence[str]) -> np.ndarray:
    """Row of every grid cell (C-order over the keys); each cell must have exactly one row."""
    flat, shape = _keys(table, keys)
    rows = np.full(int(np.prod(shape)), -1)
    rows[flat] = np.arange(len(flat))
    missing = np.flatnonzero(rows < 0)
    if missing.size:
        cell = np.unravel_index(missing[0], shape)
        key = ", ".join(table.describe(k, int(c) + table.key_offset(k)) for k, c in zip(keys, cell))
        per = " and ".join(
            "robot" if table.kinds[k] == ROBOT else f"{k} = {table.steps[0]}..{table.steps[1]}" for k in keys
        )
        raise table.error(None, f"missing row for {key}, expected exactly one row per {per}")
    return rows


def _shaped(rows: np.ndarray, array: np.ndarray, n: int) -> np.ndarray:
    """``array[rows]`` reshaped to (n, -1, ...) (robot-major grid)."""
    out = array[rows]
    return out.reshape(n, -1, *out.shape[1:])


# ------------------------------------------------------------------------ readers


def _read_meta(root: Path) -> dict:
    path = root / "meta.json"
    try:
        meta = json.loads(path.read_text(encoding="utf-8-sig"))
    except FileNotFoundError as err:
        raise DatasetError(f"{path}: missing file") from err
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as err:
        raise DatasetError(f"{path}: not valid JSON ({err})") from err

    def fail(message: str) -> DatasetError:
        return DatasetError(f"{path}: {message}")

    if not isinstance(meta, dict):
        raise fail("expected a JSON object")
    for key in ("format", "version", "robots", "steps"):
        if key not in meta:
            raise fail(f"missing key '{key}'")
    if meta["format"] != FORMAT:
        raise fail(f"unknown format {meta['format']!r}, expected '{FORMAT}'")
    if type(meta["version"]) is not int or meta["version"] not in VERSIONS:
        raise fail(f"unsupported version {meta['version']!r}, expected one of {', '.join(map(str, VERSIONS))}")
    dim = meta.get("dim", 3)
    if type(dim) is not int or dim not in POSE_GROUPS:
        raise fail(f"unsupported dim {dim!r}, expected 2 or 3")
    if dim == 2 and meta["version"] == 1:
        raise fail("unsupported dim 2 in version 1 (version 1 is 3D only), expected version 2 for a 2D dataset")
    robots = meta["robots"]
    if not isinstance(robots, list) or not robots:
        raise fail("key 'robots' must be a non-empty list of robot ids")
    for r in robots:
        if not isinstance(r, str) or not ROBOT_ID.fullmatch(r):
            raise fail(f"robot id {r!r} does not match [A-Za-z0-9_.-]+")
    if len(set(robots)) != len(robots):
        raise fail("key 'robots' lists a robot id twice, expected distinct ids")
    if type(meta["steps"]) is not int or meta["steps"] < 0:
        raise fail(f"key 'steps' is {meta['steps']!r}, expected an integer >= 0")
    if not isinstance(meta.get("description", ""), str):
        raise fail("key 'description' must be a string")
    return meta


def _by_robot(table: _Table) -> np.ndarray:
    """Row of each robot (one row per robot), then of each (robot, t) if the table has steps."""
    return _grid(table, ["robot", "t"] if "t" in table else ["robot"])


def _by_event(table: _Table) -> np.ndarray:
    """Rows of an event table (t, observer, target), validated and sorted by that key."""
    _distinct(table)
    return np.argsort(_keys(table, ["t", "observer", "target"])[0], kind="stable")


LANDMARKS = {"id": TEXT, "x": NUMBER, "y": NUMBER, "z": NUMBER, "sigma_t": SIGMA}
TAGS = {"robot": ROBOT, "tag": TEXT, "x": NUMBER, "y": NUMBER, "z": NUMBER, "sigma_t": SIGMA}
#: beyond the spec's tags.csv: the prior std of the tag's range offset (absent or 0: not estimated)
TAG_OFFSET = {"sigma_offset": NUMBER}
GROUNDTRUTH_TAGS = {"robot": ROBOT, "tag": TEXT, "x": NUMBER, "y": NUMBER, "z": NUMBER}
#: beyond the spec's groundtruth/tags.csv and an estimate's tags.csv: the range offset (m), its sigma
TAG_OFFSET_VALUE = {"offset": NUMBER}
TAG_SIGMA = _sigma_columns(("sigma_x", "sigma_y", "sigma_z"))
TAG_OFFSET_SIGMA = {"sigma_offset": SIGMA}


@dataclass
class Context:
    """What a sensor's rows refer to (:meth:`swarmcal.sensors.Sensor.parse`): the dataset's robots,
    tags and landmarks, and its ``dim`` (2 or 3)."""

    robots: list[str]
    tags: Tags | None
    landmarks: Landmarks | None
    dim: int = 3

    def tag_slots(self, table: "_Table", robot: np.ndarray, column: str, empty: np.ndarray | None = None) -> np.ndarray:
        """``(M,)`` the slot of tag ``table[column]`` among robot ``robot (M,)``'s tags; -1 where ``empty``
        (rows whose tag must be empty, e.g. to a landmark)."""
        slots = self.tags.slots(len(self.robots)) if self.tags is not None else np.zeros(0, dtype=np.int64)
        known = {} if self.tags is None else {(int(r), t): int(k) for r, t, k in zip(self.tags.robot, self.tags.ids, slots)}
        out = np.full(len(robot), -1, dtype=np.int64)
        for row, (r, tag) in enumerate(zip(robot, table[column])):
            if empty is not None and empty[row]:
                if tag != "":
                    raise table.error(row, f"column '{column}' is '{tag}', expected empty (the target is a landmark)")
            elif (int(r), tag) in known:
                out[row] = known[(int(r), tag)]
            else:
                raise table.error(row, f"column '{column}' is '{tag}', expected a tag of robot "
                                       f"'{self.robots[r]}' listed in tags.csv")
        return out

    def targets(self, table: "_Table", column: str = "target") -> tuple[np.ndarray, np.ndarray]:
        """``(robot (M,), landmark (M,))`` indices of ``table[column]``, a robot or a landmark id (-1 the other)."""
        robots = {r: i for i, r in enumerate(self.robots)}
        landmarks = {} if self.landmarks is None else {l: i for i, l in enumerate(self.landmarks.ids)}
        values = table[column]
        robot = np.array([robots.get(v, -1) for v in values], dtype=np.int64)
        landmark = np.array([landmarks.get(v, -1) for v in values], dtype=np.int64)
        bad = np.flatnonzero((robot < 0) & (landmark < 0))
        if bad.size:
            raise table.error(bad[0], f"column '{column}' is '{values[bad[0]]}', expected a robot id listed in "
                                      f"meta.json or a landmark id listed in landmarks.csv")
        return robot, landmark


def unique_rows(table: "_Table", keys: Sequence[np.ndarray], what: str) -> None:
    """Rejects two rows with the same ``keys`` (arrays ``(M,)`` each), naming both lines."""
    seen: dict[tuple, int] = {}
    for row, key in enumerate(zip(*keys)):
        if key in seen:
            raise table.error(row, f"duplicate row for {what} (first on line {table.lines[seen[key]]}), "
                                   f"expected at most one")
        seen[key] = row


def _read_landmarks(root: Path, robots: list[str], dim: int) -> Landmarks | None:
    table = _read_table(root, "landmarks.csv", LANDMARKS, robots, required=False, dim=dim)
    if table is None:
        return None
    ids = list(table["id"])
    for row, lid in enumerate(ids):
        if not ROBOT_ID.fullmatch(lid):
            raise table.error(row, f"column 'id' is '{lid}', expected an id matching [A-Za-z0-9_.-]+")
        if lid in robots:
            raise table.error(row, f"column 'id' is '{lid}', a robot id; expected an id distinct from the robots'")
    unique_rows(table, [table["id"]], "this landmark id")
    return Landmarks(ids, table.stack(("x", "y", "z")), table["sigma_t"])


def _read_tags(root: Path, name: str, robots: list[str], schema: dict, optional: Sequence[dict],
               dim: int) -> _Table | None:
    table = _read_table(root, name, schema, robots, optional=optional, required=False, dim=dim)
    if table is not None:
        for row, tag in enumerate(table["tag"]):
            if not ROBOT_ID.fullmatch(tag):
                raise table.error(row, f"column 'tag' is '{tag}', expected an id matching [A-Za-z0-9_.-]+")
        unique_rows(table, [table["robot"], table["tag"]], "this robot and tag")
    return table


def _tags(table: _Table | None) -> Tags | None:
    if table is None:
        return None
    offset = table["sigma_offset"] if "sigma_offset" in table else np.zeros(len(table.lines))
    bad = np.flatnonzero(offset < 0)
    if bad.size:
        raise table.error(bad[0], f"column 'sigma_offset' is '{offset[bad[0]]}', expected a number >= 0 "
                                  f"(0: the offset is not estimated)")
    return Tags(table["robot"], list(table["tag"]), table.stack(("x", "y", "z")), table["sigma_t"], offset)


def _tag_values(table: _Table, tags: Tags | None, robots: list[str], prefix: str = "") -> np.ndarray:
    """``(A, dim + 1)`` [x, y(, z), offset] of ``table``'s rows (ground truth or estimate) in ``tags``' order
    (``prefix`` "sigma_": their sigmas); an absent offset column is 0."""
    where = {} if tags is None else {(int(r), t): k for k, (r, t) in enumerate(zip(tags.robot, tags.ids))}
    position = table.stack(prefix + c for c in ("x", "y", "z"))
    d = position.shape[1]
    out = np.full((len(where), d + 1), np.nan)
    out[:, d] = 0.0
    for row, key in enumerate(zip(table["robot"], table["tag"])):
        if (int(key[0]), key[1]) not in where:
            raise table.error(row, f"tag '{key[1]}' of robot '{robots[key[0]]}' is not in the dataset's tags.csv")
        k = where[(int(key[0]), key[1])]
        out[k, :d] = position[row]
        if prefix + "offset" in table:
            out[k, d] = table[prefix + "offset"][row]
    if np.isnan(out).any():
        missing = int(np.flatnonzero(np.isnan(out).any(1))[0])
        raise table.error(None, f"missing row for tag '{tags.ids[missing]}' of robot '{robots[tags.robot[missing]]}'")
    return out


def _read_observations(root: Path, ctx: Context, steps: int) -> dict:
    """Every catalogue sensor's file present in ``root`` (range-bearing's measurements.csv aside)."""
    from swarmcal import sensors   # the catalogue builds on this module

    out = {}
    for name in sensors.names():
        sensor = sensors.get(name)
        if name == "range_bearing" or not hasattr(sensor, "columns"):
            continue
        table = _read_table(root, sensor.file, sensor.columns, ctx.robots, steps=(0, steps), required=False,
                            dim=ctx.dim)
        if table is not None:
            out[name] = sensor.parse(table, ctx)
    return out


def read_dataset(path: str | Path) -> Dataset:
    """Read and validate a dataset directory (``groundtruth/`` optional)."""
    root = Path(path)
    meta = _read_meta(root)
    robots, T, dim = list(meta["robots"]), meta["steps"], meta.get("dim", 3)
    N = len(robots)

    prior = _read_table(root, "prior.csv", PRIOR, robots, dim=dim)
    calib = _read_table(root, "calibration_prior.csv", CALIBRATION_PRIOR, robots, dim=dim)
    odom = _read_table(root, "odometry.csv", ODOMETRY, robots, steps=(1, T), dim=dim)
    version = meta["version"]
    meas = _read_table(root, "measurements.csv", MEASUREMENTS, robots, steps=(0, T), required=version == 1, dim=dim)
    if meas is None:   # version 2 without range-bearing
        meas = _Table(root / "measurements.csv", robots, (0, T), dim)
        meas.columns = {c: np.zeros(0, dtype=int if k in (ROBOT, STEP) else float) for c, k in MEASUREMENTS.items()}
        meas.kinds = dict(MEASUREMENTS)
    landmarks, tags = (_read_landmarks(root, robots, dim),
                       _tags(_read_tags(root, "tags.csv", robots, TAGS, [TAG_OFFSET], dim))) \
        if version == 2 else (None, None)
    observations = _read_observations(root, Context(robots, tags, landmarks, dim), T) if version == 2 else {}
    p_rows, c_rows, o_rows, m_rows = _by_robot(prior), _by_robot(calib), _by_robot(odom), _by_event(meas)
    return Dataset(
        robots=robots,
        steps=T,
        description=meta.get("description", ""),
        prior=_poses(prior)[p_rows],
        prior_sigma=prior.stack(("sigma_t", "sigma_r"))[p_rows],
        T_BS=_poses(calib, "bs_")[c_rows],
        bs_sigma=calib.stack(("bs_sigma_t", "bs_sigma_r"))[c_rows],
        t_BM=calib.stack(_MARKER)[c_rows],
        bm_sigma=calib["bm_sigma_t"][c_rows],
        odometry=_shaped(o_rows, _poses(odom), N),
        odometry_sigma=_shaped(o_rows, odom.stack(("sigma_t", "sigma_r")), N),
        meas_t=meas["t"][m_rows],
        meas_observer=meas["observer"][m_rows],
        meas_target=meas["target"][m_rows],
        meas_z=meas.stack(("range", "azimuth", "elevation"))[m_rows],
        meas_sigma=meas.stack(("sigma_range", "sigma_azimuth", "sigma_elevation"))[m_rows],
        groundtruth=_read_groundtruth(root / "groundtruth", robots, T, tags, dim),
        landmarks=landmarks,
        tags=tags,
        observations=observations,
    )


def _read_groundtruth(root: Path, robots: list[str], T: int, tags: Tags | None = None,
                      dim: int = 3) -> GroundTruth | None:
    if not root.is_dir():
        return None
    poses = _read_table(root, "poses.csv", POSES, robots, steps=(0, T), dim=dim)
    calib = _read_table(root, "calibration.csv", CALIBRATION, robots, dim=dim)
    out = _read_table(root, "outliers.csv", OUTLIERS, robots, steps=(0, T), required=False)
    p_rows, c_rows = _by_robot(poses), _by_robot(calib)
    return GroundTruth(
        poses=_shaped(p_rows, _poses(poses), len(robots)),
        T_BS=_poses(calib, "bs_")[c_rows],
        t_BM=calib.stack(_MARKER)[c_rows],
        outliers=None if out is None else np.stack([out["t"], out["observer"], out["target"]], -1)[_by_event(out)],
        tags=_ground_truth_tags(root, robots, tags, dim),
    )


def _ground_truth_tags(root: Path, robots: list[str], tags: Tags | None, dim: int) -> np.ndarray | None:
    table = _read_tags(root, "tags.csv", robots, GROUNDTRUTH_TAGS, [TAG_OFFSET_VALUE], dim)
    return None if table is None else _tag_values(table, tags, robots)


def read_estimate(path: str | Path, dataset: Dataset) -> Estimate:
    """Read an estimate directory (poses.csv, calibration.csv, optional covariance.csv) for ``dataset``'s
    robots and steps."""
    root = Path(path)
    robots, N, dim = list(dataset.robots), len(dataset.robots), dataset.dim
    poses = _read_table(root, "poses.csv", POSES, robots, steps=(0, dataset.steps), optional=[POSE_SIGMA], dim=dim)
    calib = _read_table(root, "calibration.csv", CALIBRATION, robots, optional=[BS_SIGMA, BM_SIGMA], dim=dim)
    p_rows, c_rows = _by_robot(poses), _by_robot(calib)
    tags = _read_tags(root, "tags.csv", robots, {**GROUNDTRUTH_TAGS, **TAG_OFFSET_VALUE}, [TAG_SIGMA, TAG_OFFSET_SIGMA],
                      dim)
    est = Estimate(
        robots=robots,
        poses=_shaped(p_rows, _poses(poses), N),
        T_BS=_poses(calib, "bs_")[c_rows],
        t_BM=calib.stack(_MARKER)[c_rows],
        pose_sigma=_shaped(p_rows, poses.stack(POSE_SIGMA), N) if "sigma_x" in poses else None,
        bs_sigma=calib.stack(BS_SIGMA)[c_rows] if "bs_sigma_x" in calib else None,
        bm_sigma=calib.stack(BM_SIGMA)[c_rows] if "bm_sigma_x" in calib else None,
        tags=None if tags is None else _tag_values(tags, dataset.tags, robots),
        tag_sigma=None if tags is None or "sigma_x" not in tags else _tag_values(tags, dataset.tags, robots, "sigma_"),
    )
    _read_covariance(root, est, dataset.steps, dim)
    return est


#: covariance.csv (spec version 1.1): one row per block, the upper triangle row by row in v0..v20.
COVARIANCE_COLUMNS = ["robot", "t", "block"] + [f"v{k}" for k in range(21)]
#: each block's estimate attributes and its size in 3D and in 2D (a pose's tangent, a point)
COVARIANCE_BLOCKS = {"T_WB": ("pose_cov", "pose_sigma", {3: 6, 2: 3}), "T_BS": ("bs_cov", "bs_sigma", {3: 6, 2: 3}),
                     "t_BM": ("bm_cov", "bm_sigma", {3: 3, 2: 2})}
#: Largest relative disagreement between a block's diagonal and the square of its sigma column.
COVARIANCE_TOLERANCE = 1e-6


def _upper(d: int) -> tuple[np.ndarray, np.ndarray]:
    return np.triu_indices(d)


def _read_covariance(root: Path, est: Estimate, steps: int, dim: int = 3) -> None:
    """Fill ``est.pose_cov`` / ``bs_cov`` / ``bm_cov`` from ``covariance.csv[.gz]`` when present, validated
    against the spec: known robot and block, ``t`` in 0..T for T_WB and empty otherwise, one row per
    block (every robot and step of a block kind that appears), finite numbers in ``v0..v(n-1)`` and
    empty cells after, positive semi-definite, diagonal equal to the sigma columns squared (when
    present) within :data:`COVARIANCE_TOLERANCE` relative."""
    path = _locate(root, "covariance.csv")
    if path is None:
        return
    header, rows, lines = _read_rows(path)
    for column in COVARIANCE_COLUMNS:
        if column not in header:
            raise DatasetError(f"{path}, line 1: missing column '{column}' in the header")
    at = {c: header.index(c) for c in COVARIANCE_COLUMNS}
    robots = {r: i for i, r in enumerate(est.robots)}
    N = len(est.robots)
    found: dict[str, dict[tuple[int, int], tuple[int, np.ndarray]]] = {b: {} for b in COVARIANCE_BLOCKS}
    for row, line in zip(rows, lines):
        where = f"{path}, line {line}"
        if len(row) < len(header):
            raise DatasetError(f"{where}: short row with {len(row)} fields, expected {len(header)}")
        block, robot, t = row[at["block"]], row[at["robot"]], row[at["t"]]
        if block not in COVARIANCE_BLOCKS:
            raise DatasetError(f"{where}: column 'block' is '{block}', expected one of T_WB, T_BS, t_BM")
        if robot not in robots:
            raise DatasetError(f"{where}: column 'robot' is '{robot}', expected a robot id of the estimate")
        if block == "T_WB":
            step = _parse(int, t, -1)
            if not 0 <= step <= steps:
                raise DatasetError(f"{where}: column 't' is '{t}', expected an integer step in 0..{steps}")
        elif t != "":
            raise DatasetError(f"{where}: column 't' is '{t}', expected empty for block {block}")
        else:
            step = 0
        d = COVARIANCE_BLOCKS[block][2][dim]
        n = d * (d + 1) // 2
        cells = [row[at[f"v{k}"]] for k in range(21)]
        values = np.array([_parse(float, c, math.nan) for c in cells[:n]])
        bad = np.flatnonzero(~np.isfinite(values))
        if bad.size:
            raise DatasetError(f"{where}: column 'v{bad[0]}' is '{cells[bad[0]]}', expected a finite number")
        extra = [k for k in range(n, 21) if cells[k] != ""]
        if extra:
            raise DatasetError(f"{where}: column 'v{extra[0]}' is '{cells[extra[0]]}', expected empty for a "
                               f"{d}x{d} block")
        key = (robots[robot], step)
        if key in found[block]:
            raise DatasetError(f"{where}: duplicate {block} block for robot '{robot}'"
                               + (f", t = {step}" if block == "T_WB" else "")
                               + f" (first on line {found[block][key][0]}), expected one")
        C = np.zeros((d, d))
        C[_upper(d)] = values
        C = C + np.triu(C, 1).T
        found[block][key] = (line, C)
    for block, (attr, sigma_attr, size) in COVARIANCE_BLOCKS.items():
        blocks, d = found[block], size[dim]
        if not blocks:
            continue
        keys = [(i, t) for i in range(N) for t in (range(steps + 1) if block == "T_WB" else [0])]
        missing = [k for k in keys if k not in blocks]
        if missing:
            i, t = missing[0]
            raise DatasetError(f"{path}: missing {block} block for robot '{est.robots[i]}'"
                               + (f", t = {t}" if block == "T_WB" else "") + ", expected one per "
                               + ("robot and t = 0..T" if block == "T_WB" else "robot"))
        C = np.stack([blocks[k][1] for k in keys])
        line = np.array([blocks[k][0] for k in keys])
        w = np.linalg.eigvalsh(C)
        scale = np.maximum(np.abs(w).max(axis=-1), 1e-300)
        bad = np.flatnonzero(w.min(axis=-1) < -1e-9 * scale)
        if bad.size:
            raise DatasetError(f"{path}, line {line[bad[0]]}: {block} block is not positive semi-definite "
                               f"(eigenvalue {float(w[bad[0]].min())!r})")
        sigma = getattr(est, sigma_attr)
        var = np.diagonal(C, axis1=-2, axis2=-1)
        if sigma is not None:
            s2 = np.square(np.asarray(sigma).reshape(len(keys), d))
            off = np.abs(var - s2) > COVARIANCE_TOLERANCE * np.maximum(np.abs(s2), 1e-300)
            bad = np.flatnonzero(off.any(axis=-1))
            if bad.size:
                k = int(np.flatnonzero(off[bad[0]])[0])
                raise DatasetError(f"{path}, line {line[bad[0]]}: {block} diagonal element {k} is "
                                   f"{float(var[bad[0], k])!r}, expected the sigma column squared "
                                   f"{float(s2[bad[0], k])!r} within {COVARIANCE_TOLERANCE} relative")
        setattr(est, attr, C.reshape((N, steps + 1, d, d) if block == "T_WB" else (N, d, d)))


def _write_covariance(root: Path, est: Estimate) -> None:
    """Write ``covariance.csv`` from ``est``'s full covariances (none: the file is removed)."""
    lines = []
    N = len(est.robots)
    for block, (attr, _, _) in COVARIANCE_BLOCKS.items():
        C = getattr(est, attr)
        if C is None:
            continue
        d = np.shape(C)[-1]
        C = np.asarray(C, dtype=float).reshape(-1, d, d)
        upper = C[:, _upper(d)[0], _upper(d)[1]]
        steps = C.shape[0] // N
        for k, values in enumerate(upper):
            i, t = divmod(k, steps)
            cells = [repr(float(v)) for v in values] + [""] * (21 - len(values))
            lines.append(",".join([est.robots[i], str(t) if block == "T_WB" else "", block] + cells))
    for stale in (root / "covariance.csv", root / "covariance.csv.gz"):
        stale.unlink(missing_ok=True)
    if lines:
        (root / "covariance.csv").write_text(",".join(COVARIANCE_COLUMNS) + "\n" + "".join(l + "\n" for l in lines),
                                             encoding="utf-8")


# ------------------------------------------------------------------------ writers


def _format(kind: str, values: np.ndarray, robots: Sequence[str]) -> list[str]:
    if kind == ROBOT:
        return [robots[i] for i in values]
    if kind == STEP:
        return [str(int(v)) for v in values]
    if kind == TEXT:
        return [str(v) for v in values]
    return [repr(float(v)) for v in values]


def _write_table(
    root: Path, name: str, schema: dict[str, str], values: dict[str, np.ndarray] | None,
    robots: Sequence[str], compress: bool = False, dim: int = 3,
) -> None:
    """Write ``root/name`` (``.gz`` if compress) with ``schema``'s columns from ``values``
    (in 2D its planar columns, :func:`schema_for`).

    The other form of the file is removed, so the folder holds exactly one; with
    ``values`` None both forms are removed (the file is absent).
    """
    plain, packed = root / name, root / (name + ".gz")
    for stale in (plain, packed):
        stale.unlink(missing_ok=True)
    if values is None:
        return
    schema = schema_for(schema, dim)
    cells = [_format(kind, np.asarray(values[column]).ravel(), robots) for column, kind in schema.items()]
    text = ",".join(schema) + "\n" + "".join(",".join(row) + "\n" for row in zip(*cells))
    if compress:
        with gzip.GzipFile(packed, "wb", mtime=0) as f:  # mtime=0: byte-reproducible
            f.write(text.encode("utf-8"))
    else:
        plain.write_text(text, encoding="utf-8")


def _pose_values(T: np.ndarray, prefix: str = "") -> dict[str, np.ndarray]:
    """Column values ``{prefix}x..qw`` of poses (..., 4, 4), ``{prefix}x,y,theta`` of SE(2) poses (..., 3, 3),
    flattened."""
    if np.shape(T)[-1] == 3:
        return {prefix + c: v for c, v in zip(("x", "y", "theta"), SE2.as_xytheta(T).reshape(-1, 3).T)}
    t = SE3.translation(T).reshape(-1, 3)
    q = SO3.as_quaternion(SE3.rotation(T)).reshape(-1, 4)
    return {prefix + c: v for c, v in zip(("x", "y", "z", "qx", "qy", "qz", "qw"), [*t.T, *q.T])}


def _columns(names: Iterable[str], array: np.ndarray) -> dict[str, np.ndarray]:
    """Columns ``names`` from the last axis of ``array``, flattened over the others; an array with fewer
    values than 3D ``names`` is 2D and fills their planar columns (:func:`planar`)."""
    names = list(names)
    if np.shape(array)[-1] != len(names):
        names = [planar(n) for n in names if planar(n)]
    flat = np.asarray(array).reshape(-1, len(names))
    return dict(zip(names, flat.T))


def _robot_step(N: int, steps: range) -> dict[str, np.ndarray]:
    robot, t = np.meshgrid(np.arange(N), np.array(steps, dtype=int), indexing="ij")
    return {"robot": robot.ravel(), "t": t.ravel()}


def _calibration_values(T_BS: np.ndarray, t_BM: np.ndarray) -> dict[str, np.ndarray]:
    return {"robot": np.arange(len(T_BS)), **_pose_values(T_BS, "bs_"), **_columns(_MARKER, t_BM)}


def write_dataset(ds: Dataset, path: str | Path, compress: bool = False) -> None:
    """Write ``ds`` as a dataset directory (CSV files gzip-compressed if ``compress``)."""
    root = Path(path)
    root.mkdir(parents=True, exist_ok=True)
    N, T, robots, dim = len(ds.robots), ds.steps, ds.robots, ds.dim
    meta = {"format": FORMAT, "version": ds.version, "dim": dim, "robots": list(robots), "steps": T,
            "description": ds.description}
    (root / "meta.json").write_text(json.dumps(meta, indent=1) + "\n", encoding="utf-8")

    tables = {
        "prior.csv": (PRIOR, {"robot": np.arange(N), **_pose_values(ds.prior),
                              **_columns(("sigma_t", "sigma_r"), ds.prior_sigma)}),
        "calibration_prior.csv": (CALIBRATION_PRIOR, {
            **_calibration_values(ds.T_BS, ds.t_BM),
            **_columns(("bs_sigma_t", "bs_sigma_r"), ds.bs_sigma), "bm_sigma_t": ds.bm_sigma}),
        "odometry.csv": (ODOMETRY, {**_robot_step(N, range(1, T + 1)), **_pose_values(ds.odometry),
                                    **_columns(("sigma_t", "sigma_r"), ds.odometry_sigma)}),
        "measurements.csv": (MEASUREMENTS, {
            "t": ds.meas_t, "observer": ds.meas_observer, "target": ds.meas_target,
            **_columns(("range", "azimuth", "elevation"), ds.meas_z),
            **_columns(("sigma_range", "sigma_azimuth", "sigma_elevation"), ds.meas_sigma)}),
    }
    if ds.version == 2 and not len(ds.meas_t):
        tables["measurements.csv"] = (MEASUREMENTS, None)   # optional in version 2
    lm, tags = ds.landmarks, ds.tags
    tables["landmarks.csv"] = (LANDMARKS, None if lm is None else {
        "id": lm.ids, **_columns(("x", "y", "z"), lm.position), "sigma_t": lm.sigma})
    tables["tags.csv"] = ({**TAGS, **TAG_OFFSET}, None if tags is None else {
        "robot": tags.robot, "tag": tags.ids, **_columns(("x", "y", "z"), tags.position), "sigma_t": tags.sigma,
        "sigma_offset": tags.offset_sigma})
    from swarmcal import sensors   # the catalogue builds on this module

    ctx = Context(list(robots), tags, lm, dim)
    for name in sensors.names():
        sensor = sensors.get(name)
        if name != "range_bearing" and hasattr(sensor, "columns"):
            obs = ds.observations.get(name)
            tables[sensor.file] = (sensor.columns, None if obs is None else sensor.values(obs, ctx))
    for name, (schema, values) in tables.items():
        _write_table(root, name, schema, values, robots, compress, dim)

    gt, gt_root = ds.groundtruth, root / "groundtruth"
    if gt is None and not gt_root.is_dir():
        return
    gt_root.mkdir(exist_ok=True)
    gt_tables = {
        "poses.csv": (POSES, None if gt is None else {**_robot_step(N, range(T + 1)), **_pose_values(gt.poses)}),
        "calibration.csv": (CALIBRATION, None if gt is None else _calibration_values(gt.T_BS, gt.t_BM)),
        "outliers.csv": (OUTLIERS, None if gt is None or gt.outliers is None
                         else _columns(("t", "observer", "target"), np.asarray(gt.outliers, dtype=int))),
        "tags.csv": ({**GROUNDTRUTH_TAGS, **TAG_OFFSET_VALUE}, None if gt is None or gt.tags is None else
                     {"robot": tags.robot, "tag": tags.ids, **_columns(("x", "y", "z", "offset"), gt.tags)}),
    }
    for name, (schema, values) in gt_tables.items():
        _write_table(gt_root, name, schema, values, robots, compress, dim)
    if gt is None and not any(gt_root.iterdir()):
        gt_root.rmdir()  # a stale, now empty groundtruth/ would read as an incomplete one


def _write_tags(root: Path, est: Estimate, tags: Tags | None, dim: int) -> None:
    """``tags.csv`` of an estimate: each tag's lever arm, range offset and, when known, their sigmas."""
    schema, values = {**GROUNDTRUTH_TAGS, **TAG_OFFSET_VALUE}, None
    if est.tags is not None:
        if tags is None:
            raise ValueError("an estimate with tags needs the dataset's tags to name them")
        values = {"robot": tags.robot, "tag": tags.ids, **_columns(("x", "y", "z", "offset"), est.tags)}
        if est.tag_sigma is not None:
            schema |= {**TAG_SIGMA, **TAG_OFFSET_SIGMA}
            values |= _columns((*TAG_SIGMA, "sigma_offset"), np.maximum(est.tag_sigma, 1e-300))
    _write_table(root, "tags.csv", schema, values, est.robots, dim=dim)


def write_estimate(est: Estimate, path: str | Path, solver_stats: dict | None = None, tags: Tags | None = None) -> None:
    """Write ``est`` as an estimate directory; optional sigma columns when present, covariance.csv when it has
    full covariances (the sigma columns are then their diagonals' square roots), ``solver_stats`` -> solver.json;
    ``tags.csv`` when it has tags (``tags``: the dataset's, which name them)."""
    root = Path(path)
    root.mkdir(parents=True, exist_ok=True)
    N, steps = est.poses.shape[:2]
    dim = est.poses.shape[-1] - 1
    est = _sigmas_from_covariances(est)
    pose_schema, pose_values = dict(POSES), {**_robot_step(N, range(steps)), **_pose_values(est.poses)}
    if est.pose_sigma is not None:
        pose_schema.update(POSE_SIGMA)
        pose_values.update(_columns(POSE_SIGMA, est.pose_sigma))
    calib_schema, calib_values = dict(CALIBRATION), _calibration_values(est.T_BS, est.t_BM)
    for schema, sigma in ((BS_SIGMA, est.bs_sigma), (BM_SIGMA, est.bm_sigma)):
        if sigma is not None:
            calib_schema.update(schema)
            calib_values.update(_columns(schema, sigma))
    _write_table(root, "poses.csv", pose_schema, pose_values, est.robots, dim=dim)
    _write_table(root, "calibration.csv", calib_schema, calib_values, est.robots, dim=dim)
    _write_tags(root, est, tags, dim)
    _write_covariance(root, est)
    stats = root / "solver.json"
    if solver_stats is None:
        stats.unlink(missing_ok=True)
    else:
        stats.write_text(json.dumps(json_safe(versioned(solver_stats)), indent=1, default=str) + "\n", encoding="utf-8")


def _sigmas_from_covariances(est: Estimate) -> Estimate:
    """``est`` with each sigma array that has a full covariance replaced by its diagonal's square root."""
    changes = {}
    for attr, sigma_attr, _ in COVARIANCE_BLOCKS.values():
        C = getattr(est, attr)
        if C is not None:
            changes[sigma_attr] = np.sqrt(np.maximum(np.diagonal(C, axis1=-2, axis2=-1), 0.0))
    return replace(est, **changes) if changes else est


def versioned(doc: dict) -> dict:
    """``doc`` with the version of swarmcal that wrote it (``swarmcal_version``), for a run's JSON files."""
    from swarmcal import __version__

    return {"swarmcal_version": __version__, **doc}


def json_safe(obj):
    """``obj`` with numpy arrays and scalars as lists and numbers, non-finite floats as strings
    ("nan", "inf": strict JSON has no such numbers) and keys as strings, for ``json.dumps``."""
    if isinstance(obj, np.ndarray):
        return json_safe(obj.tolist())
    if isinstance(obj, np.generic):
        return json_safe(obj.item())
    if isinstance(obj, float) and not math.isfinite(obj):
        return str(obj)
    if isinstance(obj, dict):
        return {str(k): json_safe(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [json_safe(v) for v in obj]
    return obj


def lift(T: np.ndarray) -> np.ndarray:
    """SE(2) poses ``(..., 3, 3)`` as the SE(3) poses ``(..., 4, 4)`` they are (z = 0, rotations about z);
    SE(3) poses unchanged."""
    T = np.asarray(T)
    if T.shape[-1] == 4:
        return T
    out = np.broadcast_to(np.eye(4), T.shape[:-2] + (4, 4)).copy()
    out[..., :2, :2], out[..., :2, 3] = T[..., :2, :2], T[..., :2, 2]
    return out


def lifted(est: Estimate) -> Estimate:
    """A 2D estimate as the 3D one it equals (:func:`lift`; points with z = 0, the sigmas and covariances
    of z and of the rotations about x and y zero); a 3D estimate unchanged."""
    if est.poses.shape[-1] == 4:
        return est
    pose, point, tag = np.array([0, 1, 5]), np.array([0, 1]), np.array([0, 1, 3])

    def embed(a: np.ndarray | None, at: np.ndarray, n: int, square: bool = False) -> np.ndarray | None:
        if a is None:
            return None
        a = np.asarray(a)
        out = np.zeros(a.shape[: a.ndim - 1 - square] + (n,) * (1 + square))
        out[(..., *np.ix_(at, at)) if square else (..., at)] = a
        return out

    return replace(est, poses=lift(est.poses), T_BS=lift(est.T_BS), t_BM=embed(est.t_BM, point, 3),
                   pose_sigma=embed(est.pose_sigma, pose, 6), bs_sigma=embed(est.bs_sigma, pose, 6),
                   bm_sigma=embed(est.bm_sigma, point, 3), pose_cov=embed(est.pose_cov, pose, 6, True),
                   bs_cov=embed(est.bs_cov, pose, 6, True), bm_cov=embed(est.bm_cov, point, 3, True),
                   tags=embed(est.tags, tag, 4), tag_sigma=embed(est.tag_sigma, tag, 4))


def write_tum(path: str | Path, stamps: np.ndarray, T_WB: np.ndarray) -> None:
    """Write a TUM trajectory: one line ``timestamp tx ty tz qx qy qz qw`` per pose.

    stamps: (K,) timestamps; T_WB: (K, 4, 4) poses of B in W.
    """
    t = SE3.translation(T_WB).reshape(-1, 3)
    q = SO3.as_quaternion(SE3.rotation(T_WB)).reshape(-1, 4)
    values = np.column_stack([np.asarray(stamps, dtype=float).ravel(), t, q])
    Path(path).write_text("".join(" ".join(repr(float(v)) for v in row) + "\n" for row in values), encoding="utf-8")
