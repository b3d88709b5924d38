"""Reader for the UTIAS MR.CLAM datasets in their original directory layout.

A dataset directory (``MRCLAM_DatasetN``) holds ``Barcodes.dat``,
``Landmark_Groundtruth.dat`` and, per robot k = 1..5, ``RobotK_Odometry.dat``,
``RobotK_Measurement.dat`` and ``RobotK_Groundtruth.dat``; each file may be
plain (``X.dat``) or gzip-compressed (``X.dat.gz``), but not both. Times are
Unix epoch seconds shared by all robots; poses are in the Vicon world frame;
odometry is (forward velocity [m/s], angular velocity [rad/s]) commands.
"""

from __future__ import annotations

import gzip
import io
import itertools
import math
import os
import warnings
import zlib
from collections.abc import Collection
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
from numpy.typing import ArrayLike

ROBOTS: tuple[int, ...] = (1, 2, 3, 4, 5)
"""Subject numbers of the robots (subjects 6-20 are the landmarks)."""

_BARCODE_COLUMNS = ("Subject #", "Barcode #")
_LANDMARK_COLUMNS = ("Subject #", "x [m]", "y [m]", "x std-dev [m]", "y std-dev [m]")
_GROUNDTRUTH_COLUMNS = ("Time [s]", "x [m]", "y [m]", "orientation [rad]")
_ODOMETRY_COLUMNS = ("Time [s]", "forward velocity [m/s]", "angular velocity [rad/s]")
_MEASUREMENT_COLUMNS = ("Time [s]", "Subject # (barcode)", "range [m]", "bearing [rad]")


class MrclamError(ValueError):
    """A dataset directory, file or line that cannot be read."""


@dataclass(frozen=True)
class Landmarks:
    """Landmark ground truth: ``subject`` (L,) int, ``position`` (L, 2) world x, y [m],
    ``std`` (L, 2) their standard deviations [m]."""

    subject: np.ndarray
    position: np.ndarray
    std: np.ndarray


@dataclass(frozen=True)
class Odometry:
    """Velocity commands: ``t`` (n,) [s], ``v`` (n,) forward [m/s], ``w`` (n,) yaw rate [rad/s]."""

    t: np.ndarray
    v: np.ndarray
    w: np.ndarray


@dataclass(frozen=True)
class Measurements:
    """Detections: ``t`` (m,) [s], ``subject`` (m,) int (mapped from the barcode),
    ``range`` (m,) [m], ``bearing`` (m,) [rad] in the robot frame (x forward, CCW)."""

    t: np.ndarray
    subject: np.ndarray
    range: np.ndarray
    bearing: np.ndarray


@dataclass(frozen=True)
class GroundTruth:
    """Vicon poses: ``t``, ``x``, ``y`` [m], ``theta`` [rad] in [-pi, pi], each (n,)."""

    t: np.ndarray
    x: np.ndarray
    y: np.ndarray
    theta: np.ndarray


@dataclass(frozen=True)
class RobotLog:
    """One robot's files; ``groundtruth`` is None when ``RobotK_Groundtruth.dat`` is absent."""

    odometry: Odometry
    measurements: Measurements
    groundtruth: GroundTruth | None


@dataclass
class MrclamLog:
    """One MR.CLAM dataset.

    ``barcodes`` maps barcode -> subject; ``robots`` is keyed by robot subject
    number (1..5, minus robots omitted with ``allow_missing_robots``);
    ``skipped_barcodes`` counts the detections of barcodes absent from
    ``Barcodes.dat`` (barcode -> count, over all robots). ``unread``: the usable robots whose
    files were not read (``read_mrclam(..., only=)``), with their first and last odometry times (s).
    """

    name: str
    barcodes: dict[int, int]
    landmarks: Landmarks
    robots: dict[int, RobotLog]
    skipped_barcodes: dict[int, int] = field(default_factory=dict)
    warnings: list[str] = field(default_factory=list)
    unread: dict[int, tuple[float, float]] = field(default_factory=dict)
    #: point sensors on the robots (UWB antennas; :class:`swarmcal.io.Tags` with ``robot`` the
    #: robots' subject numbers, positions (A, 2)), None without
    tags: object = None
    #: ranges at their own times (``t``, ``source``, ``target`` ids of tags or landmarks, ``range``,
    #: ``sigma`` (NaN: fitted), as :class:`swarmcal.ros.bag.RangeData`), None without
    ranges: object = None
    #: the landmarks' ids as ranges name them -> their subject numbers
    landmark_names: dict[str, int] = field(default_factory=dict)

    @property
    def team(self) -> list[int]:
        """Every usable robot of the dataset (subject numbers), read or not."""
        return sorted(set(self.robots) | set(self.unread))

    def odometry_spans(self) -> dict[int, tuple[float, float]]:
        """The first and last odometry time (s) of every team robot."""
        read = {k: (float(r.odometry.t[0]), float(r.odometry.t[-1])) for k, r in self.robots.items()}
        return read | self.unread


# --------------------------------------------------------------------------- files


def _locate(directory: Path, name: str) -> Path | None:
    """The path of ``name`` or ``name.gz`` in ``directory``; None if neither exists."""
    plain, packed = directory / name, directory / (name + ".gz")
    if plain.exists() and packed.exists():
        raise MrclamError(f"{directory}: both {name} and {name}.gz exist; keep only one")
    if plain.exists():
        return plain
    return packed if packed.exists() else None


def _require(directory: Path, name: str) -> Path:
    path = _locate(directory, name)
    if path is None:
        raise MrclamError(f"{directory}: missing file {name} (or {name}.gz)")
    return path


def _read_text(path: Path) -> str:
    opener = gzip.open if path.suffix == ".gz" else open
    try:
        with opener(path, "rt", encoding="utf-8") as f:
            return f.read()
    except (OSError, EOFError, zlib.error, UnicodeDecodeError) as exc:
        raise MrclamError(f"{path}: cannot read: {exc}") from exc


def _data_lines(text: str):
    """Yield (1-based line number, whitespace-split fields) of the non-comment, non-blank lines."""
    for lineno, line in enumerate(text.split("\n"), start=1):
        fields = line.split("#", 1)[0].split()
        if fields:
            yield lineno, fields


def _bad_line(path: Path, text: str, columns: tuple[str, ...], int_columns: tuple[int, ...]) -> str | None:
    """Describe the first line that does not hold ``len(columns)`` finite numbers; None if all do."""
    expected = f"{len(columns)} values ({', '.join(columns)})"
    for lineno, fields in _data_lines(text):
        where = f"{path}: line {lineno}"
        if len(fields) != len(columns):
            return f"{where}: expected {expected}, got {len(fields)} values: {' '.join(fields)!r}"
        for column, token in zip(columns, fields):
            try:  # float() also takes "1_0" and non-ASCII digits, which np.loadtxt rejects
                if not token.isascii() or "_" in token:
                    raise ValueError(token)
                value = float(token)
            except ValueError:
                return f"{where}: {column}: expected a number, got {token!r}"
            if not math.isfinite(value):
                return f"{where}: {column}: expected a finite number, got {token!r}"
        for j in int_columns:
            if not float(fields[j]).is_integer():
                return f"{where}: {columns[j]}: expected an integer, got {fields[j]!r}"
    return None


def _line_number(text: str, row: int) -> int:
    """1-based file line number of data row ``row`` (0-based)."""
    return next(itertools.islice(_data_lines(text), row, None))[0]


def _read_table(
    path: Path, columns: tuple[str, ...], int_columns: tuple[int, ...] = (), timed: bool = True
) -> np.ndarray:
    """Parse a MR.CLAM table into an (n, len(columns)) float array.

    Fast path: np.loadtxt; on any failure a line-by-line scan names the bad line.
    With ``timed`` the first column must be non-decreasing.
    """
    text = _read_text(path)
    failure: ValueError | None = None
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", UserWarning)  # "input contained no data"
        try:
            data = np.loadtxt(io.StringIO(text), comments="#", ndmin=2, dtype=np.float64)
        except ValueError as exc:
            data, failure = None, exc
    if data is not None and data.size == 0:
        raise MrclamError(f"{path}: empty file: expected lines of {len(columns)} values ({', '.join(columns)})")
    if (
        data is None
        or data.shape[1] != len(columns)
        or not np.isfinite(data).all()
        or any((data[:, j] != np.round(data[:, j])).any() for j in int_columns)
    ):
        message = _bad_line(path, text, columns, int_columns)
        if message is None:  # loadtxt rejected something float() accepts
            message = f"{path}: cannot parse: {failure}"
        raise MrclamError(message)
    if timed:
        back = np.flatnonzero(np.diff(data[:, 0]) < 0)
        if back.size:
            row = int(back[0]) + 1
            raise MrclamError(
                f"{path}: line {_line_number(text, row)}: time goes backwards "
                f"({float(data[row, 0])!r} after {float(data[row - 1, 0])!r}); expected non-decreasing times"
            )
    return data


def _unique_ids(path: Path, ids: np.ndarray, what: str) -> None:
    values, first, counts = np.unique(ids, return_index=True, return_counts=True)
    if (counts > 1).any():
        dup = values[counts > 1][0]
        rows = np.flatnonzero(ids == dup)
        text = _read_text(path)
        raise MrclamError(
            f"{path}: line {_line_number(text, int(rows[1]))}: duplicate {what} {int(dup)} "
            f"(also on line {_line_number(text, int(rows[0]))}); expected each {what} once"
        )


# --------------------------------------------------------------------------- reader


def _span(path: Path) -> tuple[float, float]:
    """The first and last times (s) of a timed MR.CLAM file, from its first and last data lines."""
    lines = list(_data_lines(_read_text(path)))
    try:
        return float(lines[0][1][0]), float(lines[-1][1][0])
    except (IndexError, ValueError):
        raise MrclamError(f"{path}: no timed data line") from None


def read_mrclam(directory: str | os.PathLike[str], allow_missing_robots: bool = False,
                only: Collection[int] | None = None) -> MrclamLog:
    """Read one MR.CLAM dataset directory (plain ``.dat`` or ``.dat.gz`` files).

    ``only``: read only these robots' files (a robot's own process); of the others only the
    first and last odometry times are taken, for the team's common step grid.

    A robot whose odometry or measurement file is missing is unusable: it raises
    MrclamError, or with ``allow_missing_robots`` the robot is omitted with a
    warning. A missing ground-truth file is a warning (the robot runs unscored).
    Detections of barcodes absent from ``Barcodes.dat`` are skipped and counted.
    """
    directory = Path(directory)
    if not directory.is_dir():
        raise MrclamError(f"{directory}: no such dataset directory")
    log_warnings: list[str] = []

    path = _require(directory, "Barcodes.dat")
    table = _read_table(path, _BARCODE_COLUMNS, int_columns=(0, 1), timed=False).astype(np.int64)
    _unique_ids(path, table[:, 1], "barcode")
    _unique_ids(path, table[:, 0], "subject")
    barcodes = {int(b): int(s) for s, b in table}
    known = np.array(sorted(barcodes), dtype=np.int64)
    subject_of = np.array([barcodes[b] for b in known], dtype=np.int64)

    path = _require(directory, "Landmark_Groundtruth.dat")
    table = _read_table(path, _LANDMARK_COLUMNS, int_columns=(0,), timed=False)
    _unique_ids(path, table[:, 0], "subject")
    landmarks = Landmarks(subject=table[:, 0].astype(np.int64), position=table[:, 1:3], std=table[:, 3:5])

    robots: dict[int, RobotLog] = {}
    skipped: dict[int, int] = {}
    team, spans = [], {}
    for k in ROBOTS:
        odometry_name, measurement_name = f"Robot{k}_Odometry.dat", f"Robot{k}_Measurement.dat"
        odometry_path = _locate(directory, odometry_name)
        measurement_path = _locate(directory, measurement_name)
        absent = [n for n, p in ((odometry_name, odometry_path), (measurement_name, measurement_path)) if p is None]
        if absent:
            if not allow_missing_robots:
                raise MrclamError(
                    f"{directory}: missing file {absent[0]} (or {absent[0]}.gz): Robot{k} is unusable; "
                    "pass allow_missing_robots=True to omit it"
                )
            log_warnings.append(f"Robot{k} omitted ({', '.join(absent)} missing)")
            continue
        team.append(k)
        if only is not None and k not in only:
            spans[k] = _span(odometry_path)
            continue

        table = _read_table(odometry_path, _ODOMETRY_COLUMNS)
        odometry = Odometry(t=table[:, 0], v=table[:, 1], w=table[:, 2])

        table = _read_table(measurement_path, _MEASUREMENT_COLUMNS, int_columns=(1,))
        barcode = table[:, 1].astype(np.int64)
        slot = np.clip(np.searchsorted(known, barcode), 0, known.size - 1)
        keep = known[slot] == barcode
        for b, n in zip(*np.unique(barcode[~keep], return_counts=True)):
            skipped[int(b)] = skipped.get(int(b), 0) + int(n)
        measurements = Measurements(
            t=table[keep, 0], subject=subject_of[slot[keep]], range=table[keep, 2], bearing=table[keep, 3]
        )

        groundtruth_name = f"Robot{k}_Groundtruth.dat"
        groundtruth_path = _locate(directory, groundtruth_name)
        if groundtruth_path is None:
            groundtruth = None
            log_warnings.append(f"no ground truth for Robot{k} ({groundtruth_name} missing): running unscored")
        else:
            table = _read_table(groundtruth_path, _GROUNDTRUTH_COLUMNS)
            groundtruth = GroundTruth(t=table[:, 0], x=table[:, 1], y=table[:, 2], theta=table[:, 3])
        robots[k] = RobotLog(odometry=odometry, measurements=measurements, groundtruth=groundtruth)

    if not team:
        raise MrclamError(f"{directory}: no usable robot (every robot lacks odometry or measurements)")
    if skipped:
        skipped = dict(sorted(skipped.items()))
        log_warnings.append(
            f"skipped {sum(skipped.values())} detections of barcodes not in Barcodes.dat: {skipped}"
        )
    return MrclamLog(
        name=directory.name,
        barcodes=barcodes,
        landmarks=landmarks,
        robots=robots,
        skipped_barcodes=skipped,
        warnings=log_warnings,
        unread=spans,
    )


# --------------------------------------------------------------------------- odometry and ground truth


def _arc(v: np.ndarray, w: np.ndarray, s: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Exact unicycle motion for duration ``s`` at constant (v, w), in the start frame (x forward).

    dx = v s sin(phi)/phi, dy = v s (1 - cos phi)/phi with phi = w s, written with
    np.sinc so that w -> 0 is exact (no cancellation, no branch).
    """
    phi = w * s
    half = 0.5 * phi
    sinc_half = np.sinc(half / np.pi)  # sin(phi/2) / (phi/2)
    dist = v * s
    dx = dist * np.sinc(phi / np.pi)
    dy = dist * np.sin(half) * sinc_half
    return dx, dy, phi


def integrate_odometry(odom_t: ArrayLike, v: ArrayLike, w: ArrayLike, edges: ArrayLike) -> np.ndarray:
    """Relative SE(2) motion over each interval [edges[i], edges[i+1]] of a unicycle.

    ``odom_t``, ``v``, ``w`` (n,): command times (non-decreasing) and velocities;
    each command holds from its timestamp until the next one, and nothing moves
    outside [odom_t[0], odom_t[-1]]. ``edges`` (K+1,): interval boundaries.
    Returns (K, 3) rows (dx, dy, dtheta): the pose at the interval end in the
    frame of the pose at its start (x forward, y left). Exact arc integration,
    vectorised with cumulative sums; for a single interval pass ``[t0, t1]``.
    """
    t = np.asarray(odom_t, dtype=np.float64)
    v = np.asarray(v, dtype=np.float64)
    w = np.asarray(w, dtype=np.float64)
    edges = np.asarray(edges, dtype=np.float64)
    if t.ndim != 1 or t.size == 0 or v.shape != t.shape or w.shape != t.shape:
        raise ValueError(f"odom_t, v, w must be equal non-empty 1-D arrays, got {t.shape}, {v.shape}, {w.shape}")
    if edges.ndim != 1 or edges.size < 1:
        raise ValueError(f"edges must be a non-empty 1-D array, got shape {edges.shape}")
    if (np.diff(t) < 0).any():
        raise ValueError("odom_t must be non-decreasing")

    # Poses at the command times in the frame of the first command: heading and position prefix sums.
    dx, dy, dth = _arc(v[:-1], w[:-1], np.diff(t))
    heading = np.concatenate(([0.0], np.cumsum(dth)))
    c, s = np.cos(heading[:-1]), np.sin(heading[:-1])
    px = np.concatenate(([0.0], np.cumsum(c * dx - s * dy)))
    py = np.concatenate(([0.0], np.cumsum(s * dx + c * dy)))

    # Poses at the edges: last command before each edge plus the partial arc since it.
    q = np.clip(edges, t[0], t[-1])
    i = np.searchsorted(t, q, side="right") - 1
    ex, ey, eth = _arc(v[i], w[i], q - t[i])
    c, s = np.cos(heading[i]), np.sin(heading[i])
    gx, gy, gth = px[i] + c * ex - s * ey, py[i] + s * ex + c * ey, heading[i] + eth

    # Relative motion between consecutive edges, in the frame at the interval start.
    ddx, ddy = np.diff(gx), np.diff(gy)
    c, s = np.cos(gth[:-1]), np.sin(gth[:-1])
    return np.stack([c * ddx + s * ddy, -s * ddx + c * ddy, np.diff(gth)], axis=1)


def subsample_times(log: MrclamLog, period: float = 1.0) -> np.ndarray:
    """Common solver step times (K,) [s]: every ``period`` seconds from the latest
    odometry start over the team's robots to the earliest odometry end (inclusive)."""
    if not period > 0:
        raise ValueError(f"period must be positive, got {period}")
    spans = log.odometry_spans().values()
    start, end = max(a for a, _ in spans), min(b for _, b in spans)
    if end < start:
        raise MrclamError(f"{log.name}: the robots' odometry spans do not overlap")
    count = int(math.floor((end - start) / period + 1e-9)) + 1
    return start + period * np.arange(count)


def groundtruth_at(gt: GroundTruth, times: ArrayLike) -> np.ndarray:
    """Ground-truth poses (K, 3) rows (x, y, theta) at ``times`` (K,), linearly
    interpolated (theta along the shorter arc, wrapped to [-pi, pi)); NaN rows
    outside [gt.t[0], gt.t[-1]]."""
    times = np.asarray(times, dtype=np.float64)
    theta = np.interp(times, gt.t, np.unwrap(gt.theta))
    out = np.stack(
        [np.interp(times, gt.t, gt.x), np.interp(times, gt.t, gt.y), (theta + np.pi) % (2 * np.pi) - np.pi],
        axis=-1,
    )
    out[(times < gt.t[0]) | (times > gt.t[-1])] = np.nan
    return out
