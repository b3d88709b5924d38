"""Read a ROS 2 bag (rosbag2 directory, sqlite3 or MCAP storage, or a single ``.mcap``) through a
:class:`~swarmcal.ros.topics.TopicMap` into the models' inputs.

* 2D (``dimension = 2``): a :class:`~swarmcal.mrclam.reader.MrclamLog`, so that
  :func:`~swarmcal.mrclam.solve_mrclam` runs the MR.CLAM model on it unchanged. Velocity
  commands (TwistStamped: ``linear.x`` forward, ``angular.z`` yaw rate) are used as they are;
  nav_msgs/Odometry is turned into the piecewise-constant unicycle commands that move exactly
  between consecutive reported poses (a lateral slip inside one report interval is lost).
  Detections are the marker points in the sensor frame (x forward, y left, REP 103), projected
  on the sensor's xy-plane: ``range = |(x, y)|``, ``bearing = atan2(y, x)``.
* 3D (``dimension = 3``): a :class:`~swarmcal.io.Dataset` on the step grid, for
  :func:`~swarmcal.team.solve`: ``T_{B(t-1) B(t)}`` from the odometry poses at the step times
  (Odometry: constant body twist between reports; TwistStamped: the twists integrated),
  detections attached to the step at or before them (the first of each (step, observer, target)
  kept), range / azimuth / elevation of the marker point; the factory calibration ``T_BS`` /
  ``t_BM`` from ``/tf_static`` (``<id>/base_link`` to the detections' sensor frame (none: ``<id>/sensor``) and
  to ``<id>/marker``) where the bag has it, else identity / zero. Landmark detections are skipped
  and counted (the 3D model has robots only). A catalogue sensor's per-robot topic
  (:attr:`swarmcal.sensors.Sensor.topic`) is read by the sensor itself
  (:meth:`~swarmcal.sensors.Sensor.from_messages`) into the dataset's observations.

Ranges (``[[range]]`` topics, sensor_msgs/Range) are read, in both dimensions, into one table
:class:`RangeData` sorted by stamp, for the range sensor's factors; a message that does not decode,
is not finite or lies outside [min_range, max_range] (where min_range < max_range: many drivers
leave both 0) is skipped and counted by reason. 2D attaches every range at its own time (the MR.CLAM
model). 3D (:func:`ranges_3d`) keeps, of each pair of ends, the range nearest each step time, taken at
the step (a dataset's ``ranges.csv`` holds one range per step and pair, at the step); the others are
counted as thinned, and the time error is reported.

Times are the messages' ``header.stamp`` (s); the bag's record times are not used. The step
grid runs every ``step`` s from the latest first odometry stamp over the robots to the earliest
last one, as :func:`~swarmcal.mrclam.subsample_times` does.
"""

from __future__ import annotations

import math
import os
import re
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from swarmcal.factors import range_bearing
from swarmcal.io import Dataset, GroundTruth, Landmarks as WorldLandmarks, Tags
from swarmcal.lie import SE3, SO3, wrap_angle
from swarmcal.mrclam.reader import (GroundTruth as PlanarGroundTruth, Landmarks, Measurements, MrclamLog, Odometry,
                                    RobotLog)
from swarmcal.ros.cdr import decode, decode_many, decode_ranges
from swarmcal.ros.topics import (ODOMETRY, ROBOT_ROLES, TF, TWIST, RangeTopic, Robot, TopicMap, TopicsError,
                                 role_types)

#: Sigmas used in 3D where ``[noise]`` and the bag give none (the simulator's defaults).
DEFAULT_3D = {"range": 0.05, "bearing": math.radians(5.0), "odometry": (0.01, math.radians(1.0)),
              "prior": (0.01, math.radians(1.0)), "sensor": (0.05, math.radians(5.0)), "marker": 0.05}


@dataclass
class TopicData:
    """One topic's messages as arrays, sorted by stamp: ``t (n,)`` s; for TwistStamped
    ``linear``/``angular (n, 3)``; for Odometry and PoseStamped ``position (n, 3)``, ``quaternion
    (n, 4)`` (x, y, z, w), for Odometry also its twist ``linear``/``angular (n, 3)`` (in the child
    frame; not used by the models, which take the poses); for TFMessage one row per transform: ``frame``/``child`` (n,) str,
    ``position (n, 3)`` (the child in the frame)."""

    msgtype: str
    t: np.ndarray
    linear: np.ndarray | None = None
    angular: np.ndarray | None = None
    position: np.ndarray | None = None
    quaternion: np.ndarray | None = None
    frame: np.ndarray | None = None
    child: np.ndarray | None = None


#: Why a range message is skipped (the keys of :attr:`RangeData.skipped`).
SKIP_REASONS = ("undecodable", "non-finite", "out of bounds")


def _empty(dtype=float) -> np.ndarray:
    return np.zeros(0, dtype=dtype)


@dataclass
class RangeData:
    """The ranges of every ``[[range]]`` topic as one table sorted by stamp (M rows): ``t`` s (the
    header stamp), ``source``/``target`` tag or landmark ids (object), ``range`` m, ``sigma`` m (NaN:
    not given); ``skipped``: messages left out, by reason (:data:`SKIP_REASONS`)."""

    t: np.ndarray = field(default_factory=_empty)
    source: np.ndarray = field(default_factory=lambda: _empty(object))
    target: np.ndarray = field(default_factory=lambda: _empty(object))
    range: np.ndarray = field(default_factory=_empty)
    sigma: np.ndarray = field(default_factory=_empty)
    skipped: dict[str, int] = field(default_factory=lambda: dict.fromkeys(SKIP_REASONS, 0))


@dataclass
class BagData:
    """The topics a TopicMap names (topic -> data; range topics are in ``ranges``, the catalogue
    sensors' topics in ``raw``: topic -> (msgtype, CDR payloads)) and ``/tf_static`` transforms
    (``(parent, child) -> (4, 4)``)."""

    path: Path
    topics: dict[str, TopicData]
    static: dict[tuple[str, str], np.ndarray] = field(default_factory=dict)
    ranges: RangeData = field(default_factory=RangeData)
    raw: dict[str, tuple[str, list]] = field(default_factory=dict)

    def detections(self, robot: Robot) -> TopicData:
        """The detections of ``robot`` (none when it has no detections topic)."""
        if robot.detections is None:
            return TopicData(TF, _empty(), frame=_empty(object), child=_empty(object), position=np.zeros((0, 3)),
                             quaternion=np.zeros((0, 4)))
        return self.topics[robot.detections]


def _collect(msgtype: str, msgs: list) -> TopicData:
    """Arrays of one topic's raw messages (:mod:`swarmcal.ros.cdr`), sorted by stamp (stable)."""
    if msgtype == TF:
        rows = [tf for m in msgs for tf in decode(TF, m)]
        t = np.array([r[0] for r in rows], dtype=float)
        order = np.argsort(t, kind="stable")
        return TopicData(msgtype, t[order], frame=np.array([r[1] for r in rows], dtype=object)[order],
                         child=np.array([r[2] for r in rows], dtype=object)[order],
                         position=np.array([r[3][:3] for r in rows], dtype=float).reshape(-1, 3)[order],
                         quaternion=np.array([r[3][3:] for r in rows], dtype=float).reshape(-1, 4)[order])
    t, v = decode_many(msgtype, msgs)
    order = np.argsort(t, kind="stable")
    v = v[order]
    if msgtype == TWIST:
        return TopicData(msgtype, t[order], linear=v[:, :3], angular=v[:, 3:6])
    twist = {"linear": v[:, 43:46], "angular": v[:, 46:49]} if msgtype == ODOMETRY else {}
    return TopicData(msgtype, t[order], position=v[:, :3], quaternion=v[:, 3:7], **twist)


def read_bag(path: str | os.PathLike, topics: TopicMap) -> BagData:
    """Read the topics of ``topics`` (and ``/tf_static``) from the bag at ``path`` (rosbags reads the
    storage, :mod:`swarmcal.ros.cdr` decodes the messages). Only these connections are read, and no
    message definition in the bag is parsed: topics of other types, known or not, are ignored.

    Raises TopicsError for a missing bag or topic, a topic of another message type, and a bag
    that cannot be read to its end (truncated or corrupt), naming the bag, the key and the topic.
    """
    from rosbags.rosbag2 import Reader

    path = Path(path)
    if not path.exists():
        raise TopicsError(f"{path}: no such bag (expected a rosbag2 directory or a .mcap file)")
    wanted = topics.topics()
    msgs: dict[str, list] = {t: [] for t in wanted}
    static: list = []
    try:
        with Reader(path) as reader:
            present = {c.topic: c.msgtype for c in reader.connections}
            for topic, (key, role) in wanted.items():
                if topic not in present:
                    raise TopicsError(f"{path}: topic {topic} ({topics.source}: {key}) is not in the bag; "
                                      f"it has {', '.join(sorted(present)) or 'no topics'}")
                if present[topic] not in role_types(role):
                    raise TopicsError(f"{path}: topic {topic} ({topics.source}: {key}) has type {present[topic]}, "
                                      f"expected {' or '.join(role_types(role))}")
            conns = [c for c in reader.connections if c.topic in wanted or (c.topic == "/tf_static"
                                                                            and c.msgtype == TF)]
            for conn, _, raw in reader.messages(connections=conns):
                (static if conn.topic == "/tf_static" else msgs[conn.topic]).append(raw)
            data = {t: _collect(present[t], m) for t, m in msgs.items() if wanted[t][1] in ROBOT_ROLES}
            raw = {t: (present[t], m) for t, m in msgs.items() if wanted[t][1] not in ROBOT_ROLES + ("range",)}
            static = [decode(TF, raw) for raw in static]
    except TopicsError:
        raise
    except Exception as exc:  # noqa: BLE001 - rosbags, sqlite, mcap and decompressors raise many kinds
        raise TopicsError(f"{path}: cannot read the bag (truncated or corrupt?): "
                          f"{type(exc).__name__}: {exc}") from None
    for topic, d in data.items():
        key, role = wanted[topic]
        stamps = len(np.unique(d.t))
        if role == "odometry" and stamps < 2:
            raise TopicsError(f"{path}: topic {topic} ({key}) has {len(d.t)} messages with {stamps} distinct "
                              "header.stamp, expected at least 2")
    transforms = {(frame, child): _poses(np.array(p[:3]), np.array(p[3:])) for m in static
                  for _, frame, child, p in m}
    return BagData(path=path, topics=data, static=transforms,
                   ranges=range_data([(rt, msgs[rt.topic]) for rt in topics.ranges]), raw=raw)


def range_data(topics: list[tuple[RangeTopic, list]]) -> RangeData:
    """The ranges of raw sensor_msgs/Range messages, one list per topic, as one table sorted by
    stamp; undecodable, non-finite and out-of-bounds messages skipped and counted."""
    skipped = dict.fromkeys(SKIP_REASONS, 0)
    parts = []
    for rt, raws in topics:
        t, (lo, hi, r), ok = decode_ranges(raws)
        finite = ok & np.isfinite(r) & np.isfinite(t)
        bounded = finite & (lo < hi)           # min_range >= max_range (both 0, say): no bounds given
        inside = ~bounded | ((r >= lo) & (r <= hi))
        keep = finite & inside
        skipped["undecodable"] += int((~ok).sum())
        skipped["non-finite"] += int((ok & ~finite).sum())
        skipped["out of bounds"] += int((finite & ~inside).sum())
        n = int(keep.sum())
        parts.append((t[keep], np.full(n, rt.source, dtype=object), np.full(n, rt.target, dtype=object), r[keep],
                      np.full(n, np.nan if rt.sigma is None else rt.sigma)))
    if not parts:
        return RangeData(skipped=skipped)
    t, source, target, r, sigma = (np.concatenate([q[j] for q in parts]) for j in range(5))
    order = np.argsort(t, kind="stable")
    return RangeData(t=t[order], source=source[order], target=target[order], range=r[order], sigma=sigma[order],
                     skipped=skipped)


# --------------------------------------------------------------------------- ids


def _numbered(ids: list[str], prefix: str) -> list[int] | None:
    """The numbers of ``ids`` when every id is ``prefix<k>`` with distinct k, else None."""
    m = [re.fullmatch(re.escape(prefix) + r"([0-9]+)", i) for i in ids]
    if not all(m):
        return None
    nums = [int(x.group(1)) for x in m]
    return nums if len(set(nums)) == len(nums) else None


def subject_numbers(topics: TopicMap) -> tuple[list[int], list[int]]:
    """MR.CLAM subject numbers of the robots and the landmarks.

    ``RobotK`` ids keep K and ``landmarkK`` ids K (MR.CLAM's own numbering) when all follow the
    pattern and the numbers do not collide; otherwise robots are 1..N and landmarks follow
    from max(N, 5) + 1 (MR.CLAM reserves 1-5 for robots).
    """
    robots = _numbered([r.id for r in topics.robots], "Robot") or list(range(1, len(topics.robots) + 1))
    lms = _numbered([lm.id for lm in topics.landmarks], "landmark")
    if lms is None or min(lms, default=6) <= max(5, *robots) or set(lms) & set(robots):
        first = max(5, *robots) + 1
        lms = list(range(first, first + len(topics.landmarks)))
    return robots, lms


# --------------------------------------------------------------------------- 2D


def _yaw(q: np.ndarray) -> np.ndarray:
    """Yaw (rad) of quaternions ``(n, 4)`` (x, y, z, w), the z-axis heading."""
    x, y, z, w = q.T
    return np.arctan2(2.0 * (w * z + x * y), 1.0 - 2.0 * (y * y + z * z))


def unicycle_commands(t: np.ndarray, xy: np.ndarray, yaw: np.ndarray) -> Odometry:
    """Constant (v, w) commands ``(n,)`` that move a unicycle exactly from each reported pose to the
    next one along an arc (``t`` strictly increasing); the last command is zero."""
    dt = np.diff(t)
    c, s = np.cos(yaw[:-1]), np.sin(yaw[:-1])
    d = np.diff(xy, axis=0)
    dx, dy = c * d[:, 0] + s * d[:, 1], -s * d[:, 0] + c * d[:, 1]
    phi = wrap_angle(np.diff(yaw))
    chord = np.hypot(dx, dy) * np.where(dx < 0, -1.0, 1.0)
    v = chord / (dt * np.sinc(phi / (2.0 * np.pi)))   # chord = v dt sin(phi/2) / (phi/2)
    return Odometry(t=t, v=np.append(v, 0.0), w=np.append(phi / dt, 0.0))


def _strictly_increasing(t: np.ndarray) -> np.ndarray:
    """Mask keeping the first message of every stamp."""
    return np.r_[True, np.diff(t) > 0]


def planar_log(data: BagData, topics: TopicMap) -> MrclamLog:
    """The bag as a MR.CLAM log (robots keyed by :func:`subject_numbers`); detections of frames
    that are neither a robot nor a landmark are skipped and counted (``skipped_barcodes`` keyed
    by their rank in sorted order, ``warnings`` names them)."""
    robot_subjects, lm_subjects = subject_numbers(topics)
    subject = {r.id: s for r, s in zip(topics.robots, robot_subjects)}
    subject.update({lm.id: s for lm, s in zip(topics.landmarks, lm_subjects)})
    landmarks = Landmarks(subject=np.array(lm_subjects, dtype=np.int64),
                          position=np.array([lm.position for lm in topics.landmarks]).reshape(-1, 2),
                          std=np.array([lm.std for lm in topics.landmarks]).reshape(-1, 2))
    robots, unknown = {}, {}
    for r, k in zip(topics.robots, robot_subjects):
        od = data.topics[r.odometry]
        if od.msgtype == TWIST or (od.linear is not None and (od.linear[:, 0].any() or od.angular[:, 2].any())):
            # the measured velocities where the message has them (an Odometry pose may be the driver's own
            # dead reckoning, or not turn at all), else the poses' differences
            keep = _strictly_increasing(od.t)
            odometry = Odometry(t=od.t[keep], v=od.linear[keep, 0].copy(), w=od.angular[keep, 2].copy())
        else:
            keep = _strictly_increasing(od.t)
            odometry = unicycle_commands(od.t[keep], od.position[keep, :2], _yaw(od.quaternion[keep]))
        det = data.detections(r)
        known = np.array([c in subject for c in det.child], dtype=bool)
        for c in det.child[~known]:
            unknown[c] = unknown.get(c, 0) + 1
        z = range_bearing(det.position[known][:, :2])
        measurements = Measurements(t=det.t[known], subject=np.array([subject[c] for c in det.child[known]],
                                                                      dtype=np.int64),
                                    range=z[:, 0], bearing=z[:, 1])
        groundtruth = None
        if r.groundtruth is not None:
            gt = data.topics[r.groundtruth]
            if len(gt.t):
                groundtruth = PlanarGroundTruth(t=gt.t, x=gt.position[:, 0], y=gt.position[:, 1],
                                                theta=_yaw(gt.quaternion))
        robots[k] = RobotLog(odometry=odometry, measurements=measurements, groundtruth=groundtruth)
    notes = []
    if unknown:
        unknown = dict(sorted(unknown.items()))
        notes.append(f"skipped {sum(unknown.values())} detections of frames that are neither a robot nor a "
                     f"landmark of {topics.source}: {unknown}")
    tags = None
    if topics.tags:
        tags = Tags(np.array([subject[t.robot] for t in topics.tags], dtype=np.int64), [t.id for t in topics.tags],
                    np.array([t.position[:2] for t in topics.tags], dtype=float), np.array([t.std for t in topics.tags]),
                    np.array([t.offset_std or 0.0 for t in topics.tags]))
    return MrclamLog(name=data.path.name, barcodes={s: s for s in subject.values()}, landmarks=landmarks,
                     robots=robots, skipped_barcodes={j: n for j, n in enumerate(unknown.values())},
                     warnings=notes, tags=tags, ranges=data.ranges if topics.ranges else None,
                     landmark_names={lm.id: s for lm, s in zip(topics.landmarks, lm_subjects)})


# --------------------------------------------------------------------------- 3D


def _poses(position: np.ndarray, quaternion: np.ndarray) -> np.ndarray:
    return SE3.from_rotation_translation(SO3.from_quaternion(quaternion), position)


def poses_at(t: np.ndarray, T: np.ndarray, xi: np.ndarray, query: np.ndarray) -> np.ndarray:
    """Poses ``(q, 4, 4)`` at ``query (q,)`` from poses ``T (n, 4, 4)`` at ``t (n,)`` moving with the
    constant body twist ``xi (n, 6)`` (per s) after each; clamped to [t[0], t[-1]]."""
    q = np.clip(query, t[0], t[-1])
    i = np.clip(np.searchsorted(t, q, side="right") - 1, 0, len(t) - 1)
    return SE3.compose(T[i], SE3.exp(xi[i] * (q - t[i])[:, None]))


def _trajectory(od: TopicData) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(t, T (n, 4, 4), xi (n, 6)) of an odometry topic in its own odometry frame."""
    if od.msgtype == TWIST:
        t = od.t
        xi = np.concatenate([od.linear, od.angular], axis=1)
        steps = SE3.exp(xi[:-1] * np.diff(t)[:, None])
        T = np.empty((len(t), 4, 4))
        T[0] = np.eye(4)
        for k in range(1, len(t)):   # a running product: inherently sequential
            T[k] = T[k - 1] @ steps[k - 1]
        return t, T, xi
    return _reported(od)


def _reported(d: TopicData) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(t, T, xi) of reported poses (the first of each stamp), moving by the constant body twist
    from each to the next (zero after the last)."""
    keep = _strictly_increasing(d.t)
    t, T = d.t[keep], _poses(d.position[keep], d.quaternion[keep])
    xi = SE3.log(SE3.compose(SE3.inverse(T[:-1]), T[1:])) / np.diff(t)[:, None]
    return t, T, np.concatenate([xi, np.zeros((1, 6))])


def step_times(data: BagData, topics: TopicMap, duration: float | None = None) -> np.ndarray:
    """The step grid ``(K,)`` s of a bag: :func:`~swarmcal.mrclam.subsample_times` over the odometry
    (``duration``: its first ``duration`` s only)."""
    start = max(data.topics[r.odometry].t[0] for r in topics.robots)
    end = min(data.topics[r.odometry].t[-1] for r in topics.robots)
    if end < start:
        raise TopicsError(f"{data.path}: the robots' odometry spans do not overlap")
    if duration is not None:
        end = min(end, start + duration)
    return start + topics.step * np.arange(int(math.floor((end - start) / topics.step + 1e-9)) + 1)


def sensor_observations(data: BagData, topics: TopicMap, times: np.ndarray) -> tuple[dict, dict[str, int]]:
    """The catalogue sensors' observations of a 3D bag (sensor name -> Observations, from the robots'
    sensor topics) and the messages they left out, by ``"<sensor>: <reason>"``."""
    from swarmcal import sensors

    grid = sensors.StepGrid(times, topics.step)
    parts: dict[str, list] = {}
    skipped: dict[str, int] = {}
    for key, sensor in sensors.with_topic().items():
        for i, r in enumerate(topics.robots):
            if key in r.sensors:
                obs, left = sensor.from_messages(i, *data.raw[r.sensors[key]], grid)
                parts.setdefault(sensor.name, []).append(obs)
                for reason, n in left.items():
                    skipped[f"{sensor.name}: {reason}"] = skipped.get(f"{sensor.name}: {reason}", 0) + n
    return {name: sensors.Observations.concat(p) for name, p in parts.items()}, skipped


#: Range sigma (m) where a pair's is neither given nor fitted (fewer than 5 ranges).
DEFAULT_RANGE_SIGMA = 0.1


def ranges_3d(ranges: RangeData, topics: TopicMap, times: np.ndarray) -> tuple[Tags | None, WorldLandmarks | None,
                                                                              "Observations | None", dict,
                                                                              str | None]:
    """The tags, landmarks and range observations of a 3D bag on the step grid ``times (T+1,)`` s, and
    what it did with the ranges: per pair of ends the range nearest each step time (within half a
    step), at the step; the rest counted (``range_outside_steps``, ``range_thinned``), and a note with
    the median and largest time from a kept range to its step (None without ranges). A pair's
    sigma is its ``[[range]] sigma`` or else fitted from all its ranges
    (:func:`~swarmcal.sensors.range.fitted_sigma`)."""
    from swarmcal.sensors import Observations
    from swarmcal.sensors.range import fitted_sigma

    index = {r.id: i for i, r in enumerate(topics.robots)}
    tags = Tags(np.array([index[t.robot] for t in topics.tags], dtype=np.int64), [t.id for t in topics.tags],
                np.array([t.position for t in topics.tags], dtype=float).reshape(-1, 3),
                np.array([t.std for t in topics.tags], dtype=float),
                np.array([t.offset_std or 0.0 for t in topics.tags], dtype=float)) if topics.tags else None
    landmarks = WorldLandmarks([lm.id for lm in topics.landmarks],
                               np.array([lm.position for lm in topics.landmarks], dtype=float).reshape(-1, 3),
                               np.array([lm.std.max() for lm in topics.landmarks], dtype=float)) \
        if topics.landmarks else None
    if not topics.ranges:
        return tags, landmarks, None, {}, None
    slot = tags.slots(len(topics.robots))
    tag_of = {tid: (int(r), int(k)) for tid, r, k in zip(tags.ids, tags.robot, slot)}
    lm_of = {lid: j for j, lid in enumerate(landmarks.ids)} if landmarks is not None else {}
    step = topics.step
    k = np.rint((ranges.t - times[0]) / step)
    inside = np.isfinite(k) & (k >= 0) & (k <= len(times) - 1)
    k = np.where(inside, k, 0).astype(np.int64)
    source, target = ranges.source.copy(), ranges.target.copy()
    flip = np.array([a not in tag_of for a in source], dtype=bool)      # from a landmark: the tag observes
    source[flip], target[flip] = ranges.target[flip], ranges.source[flip]
    pairs, pair = np.unique(np.stack([source, target]).astype(str), axis=1, return_inverse=True)
    pair = pair.ravel()
    fit = fitted_sigma(ranges.t, ranges.range, pair)
    sigma = np.where(np.isfinite(ranges.sigma), ranges.sigma, fit[pair])
    sigma = np.where(np.isfinite(sigma) & (sigma > 0), sigma, DEFAULT_RANGE_SIGMA)
    dt = np.abs(ranges.t - times[k])
    rows = np.flatnonzero(inside)
    rows = rows[np.lexsort((dt[rows], k[rows], pair[rows]))]
    key = pair[rows] * len(times) + k[rows]
    rows = rows[np.r_[True, key[1:] != key[:-1]]]                      # the nearest of each (pair, step)
    is_tag = np.array([g in tag_of for g in target[rows]], dtype=bool)
    obs = Observations(k[rows], np.array([tag_of[s][0] for s in source[rows]], dtype=np.int64),
                       np.array([tag_of[g][0] if ok else -1 for g, ok in zip(target[rows], is_tag)], dtype=np.int64),
                       ranges.range[rows][:, None], sigma[rows][:, None],
                       np.array([-1 if ok else lm_of[g] for g, ok in zip(target[rows], is_tag)], dtype=np.int64),
                       np.array([tag_of[s][1] for s in source[rows]], dtype=np.int64),
                       np.array([tag_of[g][1] if ok else -1 for g, ok in zip(target[rows], is_tag)], dtype=np.int64))
    counts = {"range_outside_steps": int((~inside).sum()), "range_thinned": int(inside.sum() - len(rows))}
    note = (f"{len(rows)} ranges kept, of each pair the nearest to each step, at the step: |dt| median "
            f"{np.median(dt[rows]) if len(rows) else 0.0:.3f} s, max {dt[rows].max(initial=0.0):.3f} s")
    return tags, landmarks, obs, counts, note


def dataset_3d(data: BagData, topics: TopicMap,
               duration: float | None = None) -> tuple[Dataset, np.ndarray, dict[str, int], list[str]]:
    """The bag as a 3D dataset (``duration``: of its first ``duration`` s), its step times ``(T+1,)`` s,
    the counts of what was left out (detections by reason, ranges, the catalogue sensors' messages by
    ``"<sensor>: <reason>"``) and notes on what was done to the input."""
    times = step_times(data, topics, duration)
    N, T = len(topics.robots), len(times) - 1
    index = {r.id: i for i, r in enumerate(topics.robots)}
    noise = topics.noise
    odo_sigma = noise.odometry or DEFAULT_3D["odometry"]
    meas_sigma = [noise.range or DEFAULT_3D["range"], noise.bearing or DEFAULT_3D["bearing"],
                  noise.bearing or DEFAULT_3D["bearing"]]
    odometry = np.empty((N, T, 4, 4))
    prior = np.empty((N, 4, 4))
    gt = np.full((N, T + 1, 4, 4), np.nan)
    T_BS, t_BM = np.tile(np.eye(4), (N, 1, 1)), np.zeros((N, 3))
    parts, skipped = [], {"landmark": 0, "unknown_frame": 0, "self": 0, "outside_steps": 0}
    landmarks = {lm.id for lm in topics.landmarks}
    for i, r in enumerate(topics.robots):
        t, Tr, xi = _trajectory(data.topics[r.odometry])
        at = poses_at(t, Tr, xi, times)
        odometry[i] = SE3.compose(SE3.inverse(at[:-1]), at[1:])
        if r.groundtruth is not None and len(data.topics[r.groundtruth].t):
            gt_t, gT, gxi = _reported(data.topics[r.groundtruth])
            inside = (times >= gt_t[0] - 1e-9) & (times <= gt_t[-1] + 1e-9)
            gt[i, inside] = poses_at(gt_t, gT, gxi, times[inside])
        if isinstance(r.start, str):
            if r.start == "landmarks":
                raise TopicsError(f"{topics.source}: robot {r.id}: start = 'landmarks' is 2D only; give the "
                                  "start pose [x, y, z, qx, qy, qz, qw] or 'groundtruth'")
            if not np.isfinite(gt[i, 0]).all():
                raise TopicsError(f"{data.path}: robot {r.id}: no ground truth ({r.groundtruth}) at the first "
                                  f"step {times[0]!r} s for start = 'groundtruth'")
            prior[i] = gt[i, 0]
        else:
            prior[i] = _poses(r.start[:3], r.start[3:] / np.linalg.norm(r.start[3:]))
        det = data.detections(r)
        sensor = next(iter(det.frame), f"{r.id}/sensor")   # no detections: the frame swarmcal writes
        if (f"{r.id}/base_link", sensor) in data.static:
            T_BS[i] = data.static[(f"{r.id}/base_link", sensor)]
        if (f"{r.id}/base_link", f"{r.id}/marker") in data.static:
            t_BM[i] = SE3.translation(data.static[(f"{r.id}/base_link", f"{r.id}/marker")])
        step = np.floor((det.t - times[0]) / topics.step + 1e-9).astype(np.int64)
        inside = (step >= 0) & (step <= T)
        target = np.array([index.get(c, -1) for c in det.child], dtype=np.int64)
        lm = np.array([c in landmarks for c in det.child], dtype=bool)
        skipped["outside_steps"] += int((~inside).sum())
        skipped["landmark"] += int((inside & lm).sum())
        skipped["unknown_frame"] += int((inside & ~lm & (target < 0)).sum())
        skipped["self"] += int((inside & (target == i)).sum())
        keep = inside & (target >= 0) & (target != i)
        parts.append((step[keep], np.full(int(keep.sum()), i), target[keep], det.position[keep]))
    meas_t, obs, tgt, p = (np.concatenate([q[j] for q in parts]) for j in range(4))
    key = (meas_t * N + obs) * N + tgt
    _, first = np.unique(key, return_index=True)   # sorted by (t, observer, target); first detection kept
    p = p[first]
    z = range_bearing(p)
    M = len(first)
    ds = Dataset(
        robots=[r.id for r in topics.robots], steps=T, description=f"ROS 2 bag {data.path} ({topics.source})",
        prior=prior, prior_sigma=np.tile(DEFAULT_3D["prior"], (N, 1)), T_BS=T_BS,
        bs_sigma=np.tile(DEFAULT_3D["sensor"], (N, 1)), t_BM=t_BM, bm_sigma=np.full(N, DEFAULT_3D["marker"]),
        odometry=odometry, odometry_sigma=np.broadcast_to(odo_sigma, (N, T, 2)).copy(),
        meas_t=meas_t[first], meas_observer=obs[first], meas_target=tgt[first], meas_z=z,
        meas_sigma=np.broadcast_to(meas_sigma, (M, 3)).copy(),
        groundtruth=GroundTruth(poses=gt, T_BS=np.full((N, 4, 4), np.nan), t_BM=np.full((N, 3), np.nan))
        if np.isfinite(gt).all() else None)
    ds.observations, left = sensor_observations(data, topics, times)
    ds.tags, ds.landmarks, ranges, counts, note = ranges_3d(data.ranges, topics, times)
    if ranges is not None:
        ds.observations["range"] = ranges
    return ds, times, skipped | left | counts, [note] if note else []
