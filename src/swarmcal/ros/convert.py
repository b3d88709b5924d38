"""Write a MR.CLAM log or a swarmcal dataset as a ROS 2 bag (MCAP storage) plus its TOPICS.toml.

MR.CLAM (``mrclam_to_bag``), per robot ``RobotK``: ``/RobotK/cmd_vel`` TwistStamped (the
velocity commands: ``linear.x`` forward, ``angular.z`` yaw rate), ``/RobotK/detections``
TFMessage (one message per camera frame; a transform per detection from ``RobotK/sensor`` to
the subject seen, ``RobotK`` or ``landmarkK``; the translation is the point at (range, bearing) in the sensor's xy-plane),
``/RobotK/groundtruth`` PoseStamped in ``map``. TOPICS.toml lists the landmarks with their
surveyed position and std and starts each robot at its ground truth where it has one. The
detections of barcodes absent from ``Barcodes.dat`` are not in the log (the reader drops and
counts them), so they are not in the bag either. ``clock_offsets`` / ``clock_drift_ppm`` put a robot's
recordings on its own clock (issue 28, docs/time.md): its odometry and detections (header.stamp and
record time) at ``t + S + ppm 1e-6 (t - t_0)`` (``t_0`` the log's first odometry time); ground truth stays
in the team's (the log's) time.

MR.CLAM as range-only (``sensors="range"``): the detections' ranges alone, each a
``sensor_msgs/Range`` (``header.stamp`` the detection time, frame ``RobotK/sensor``) between two tags:
the observer's camera centre ``RobotK_cam`` and the target's marker ``RobotJ_marker`` (both at
``[0, 0]`` in the base frame, since MR.CLAM's ``T_BS = I`` and ``t_BM = 0``; prior std
``tag_std``, no offset: a camera range has no antenna delay), or the camera and a surveyed landmark;
one topic ``/RobotK/range/<target>`` per (camera, target) pair, as TOPICS.toml's ``[[range]]`` asks.
No detections topics, so a robot without ground truth starts at the pose fitted to its first
landmark detections (:func:`~swarmcal.mrclam.problem.landmark_start`, written as an explicit
``start`` with the prior std a range-bearing run gives that fit, ``START_SIGMA_LANDMARKS``: the
bearings' only use). ``range_sigma`` is written as every ``[[range]]``'s sigma (None:
fitted from the data, which misses the camera's frame-to-frame correlated errors; docs/sensors.md).

A 3D dataset (``dataset_to_bag``; steps ``step`` s apart from ``t0``): ``/<id>/odom``
nav_msgs/Odometry (the odometry composed from the identity, frame ``<id>/odom``),
``/<id>/detections`` (from ``<id>/sensor`` to the target's id: the marker point of the range,
azimuth and elevation), ``/<id>/groundtruth`` when the dataset has it, and ``/tf_static`` with the
factory calibration; the dataset's tags and landmarks in TOPICS.toml and its UWB ranges
(``ranges.csv``) as sensor_msgs/Range at their step times, one ``/uwb/<from>/<to>`` topic per pair of
ends (its ``[[range]] sigma`` the pair's first); the observations of each catalogue sensor with a per-robot topic
(:attr:`swarmcal.sensors.Sensor.topic`) on ``/<id>/<key>``, written by the sensor
(:meth:`~swarmcal.sensors.Sensor.to_messages`). TOPICS.toml starts every robot at its prior mean and gives ``[noise]`` from
the dataset's first sigmas (the format of TOPICS.toml has one sigma per kind, so a dataset whose
sigmas vary is written with the first ones).
"""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np

from swarmcal import sensors
from swarmcal.io import Dataset
from swarmcal.lie import SE3, SO3
from swarmcal.mrclam.config import START_SIGMA_LANDMARKS
from swarmcal.mrclam.reader import MrclamLog, subsample_times
from swarmcal.ros.cdr import encode_odometry, encode_pose_stamped, encode_range, encode_tf, encode_twist_stamped
from swarmcal.ros.topics import (ODOMETRY, POSE, RANGE, TF, TWIST, Landmark, Noise, RangeTopic, Robot, Tag, TopicMap,
                                 format_topics)
from swarmcal.ros.write import BagWriter, planar_se3

TOPICS_FILE = "TOPICS.toml"
#: What ``mrclam_to_bag`` writes of each detection: range and bearing (TFMessage points), or the range alone.
SENSORS = ("range_bearing", "range")
#: Prior std (m) of the camera and marker tags of a range-only MR.CLAM bag, about their [0, 0].
CAMERA_TAG_STD = 0.05


def _frames(t: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Start index and stop index of every run of equal times in sorted ``t``."""
    first = np.flatnonzero(np.r_[True, t[1:] != t[:-1]]) if len(t) else np.zeros(0, dtype=np.int64)
    return first, np.r_[first[1:], len(t)]


def _write_detections(bag: BagWriter, topic: str, sensor: str, t: np.ndarray, child: list[str],
                      points: np.ndarray) -> None:
    """One TFMessage per distinct stamp, a transform per detection (``points (m, 3)`` in ``sensor``)."""
    rows = [(float(x), sensor, c, (*p, 0.0, 0.0, 0.0, 1.0)) for x, c, p in zip(t, child, points.tolist())]
    for a, b in zip(*_frames(t)):
        bag.write_raw(topic, TF, rows[a][0], encode_tf(rows[a:b]))


def _pose7(T: np.ndarray) -> np.ndarray:
    """(x, y, z, qx, qy, qz, qw) rows ``(n, 7)`` of poses ``(n, 4, 4)``."""
    return np.concatenate([SE3.translation(T), SO3.as_quaternion(SE3.rotation(T))], axis=-1)


def clock_error(log: MrclamLog, offsets: dict[str, float], drift_ppm: dict[str, float]) -> str | None:
    """Why ``offsets`` / ``drift_ppm`` (robot id -> s, ppm) cannot apply to ``log`` (a robot it lacks, a
    non-finite value), or None."""
    ids = [f"Robot{k}" for k in sorted(log.robots)]
    for what, values in (("clock offset", offsets), ("clock drift", drift_ppm)):
        for rid, v in values.items():
            if rid not in ids:
                return f"{what} of {rid}: no such robot in {log.name}; it has {', '.join(ids)}"
            if not np.isfinite(v):
                return f"{what} of {rid}: {v!r} is not a finite number"
    return None


def mrclam_to_bag(log: MrclamLog, out: str | os.PathLike, step: float = 1.0, storage: str = "mcap",
                  sensors: str = "range_bearing", tag_std: float = CAMERA_TAG_STD,
                  range_sigma: float | None = None, clock_offsets: dict[str, float] | None = None,
                  clock_drift_ppm: dict[str, float] | None = None) -> TopicMap:
    """Write ``log`` as the rosbag2 directory ``out`` (must not exist; ``storage`` "mcap" or "sqlite3")
    with ``out/TOPICS.toml``; ``sensors`` one of :data:`SENSORS` (the module docstring); ``range_sigma``
    (m) each ``[[range]]``'s sigma (None: none, fitted from the data); ``clock_offsets`` (robot id -> s)
    and ``clock_drift_ppm`` (robot id -> ppm) put those robots' odometry and detections on their own
    clocks (module docstring)."""
    if sensors not in SENSORS:
        raise ValueError(f"sensors = {sensors!r}, expected one of {', '.join(SENSORS)}")
    offsets, drift = dict(clock_offsets or {}), dict(clock_drift_ppm or {})
    problem = clock_error(log, offsets, drift)
    if problem:
        raise ValueError(problem)
    t_first = min(r.odometry.t[0] for r in log.robots.values())
    out = Path(out)
    subject_name = {s: f"Robot{s}" for s in log.robots}
    subject_name.update({int(s): f"landmark{int(s)}" for s in log.landmarks.subject})
    robots, ranges = [], []
    fitted = None
    if sensors == "range" and any(r.groundtruth is None for r in log.robots.values()):
        from swarmcal.mrclam.problem import landmark_start

        fitted = dict(zip(sorted(log.team), landmark_start(log, subsample_times(log, step),
                                                           np.zeros((len(log.team), 3)))[0]))
    with BagWriter(out, storage=storage) as bag:
        for k, r in sorted(log.robots.items()):
            rid = f"Robot{k}"
            od = r.odometry

            def clock(t: np.ndarray, rid: str = rid) -> np.ndarray:   # team time -> this robot's clock
                return t + offsets.get(rid, 0.0) + 1e-6 * drift.get(rid, 0.0) * (t - t_first)

            for t, v, w in zip(clock(od.t).tolist(), od.v.tolist(), od.w.tolist()):
                bag.write_raw(f"/{rid}/cmd_vel", TWIST, t,
                              encode_twist_stamped(t, f"{rid}/base_link", (v, 0.0, 0.0, 0.0, 0.0, w)))
            ms = r.measurements
            child = [subject_name.get(int(s), f"subject{int(s)}") for s in ms.subject]
            if sensors == "range_bearing":
                pts = np.stack([ms.range * np.cos(ms.bearing), ms.range * np.sin(ms.bearing), np.zeros(len(ms.t))], -1)
                _write_detections(bag, f"/{rid}/detections", f"{rid}/sensor", clock(ms.t), child, pts)
            else:
                ranges += _write_ranges(bag, rid, clock(ms.t), child, ms.range, range_sigma)
            gt_topic = None
            if r.groundtruth is not None:
                gt_topic = f"/{rid}/groundtruth"
                g = r.groundtruth
                poses = _pose7(planar_se3(np.stack([g.x, g.y, g.theta], axis=-1))).tolist()
                for t, p in zip(g.t.tolist(), poses):
                    bag.write_raw(gt_topic, POSE, t, encode_pose_stamped(t, "map", p))
            start = "groundtruth" if gt_topic else "landmarks" if sensors == "range_bearing" else fitted[k]
            robots.append(Robot(id=rid, odometry=f"/{rid}/cmd_vel",
                                detections=f"/{rid}/detections" if sensors == "range_bearing" else None,
                                groundtruth=gt_topic, start=start,
                                start_std=None if isinstance(start, str) else START_SIGMA_LANDMARKS))
    ends = {e for rt in ranges for e in (rt.source, rt.target)}
    tags = [Tag(robot=rid, id=f"{rid}_{part}", position=np.zeros(2), std=tag_std)
            for rid in (r.id for r in robots) for part in ("cam", "marker") if f"{rid}_{part}" in ends]
    lm = log.landmarks
    topics = TopicMap(source=str(out / TOPICS_FILE), dimension=2, step=float(step), noise=Noise(),
                      landmarks=[Landmark(id=f"landmark{int(s)}", position=p, std=sd)
                                 for s, p, sd in zip(lm.subject, lm.position, lm.std)], robots=robots,
                      tags=tags, ranges=ranges)
    (out / TOPICS_FILE).write_text(format_topics(topics), encoding="utf-8")
    return topics


def _write_ranges(bag: BagWriter, rid: str, t: np.ndarray, child: list[str], r: np.ndarray,
                  sigma: float | None) -> list[RangeTopic]:
    """Robot ``rid``'s detections ``(t, child, r) (m,)`` as sensor_msgs/Range from its camera tag to the
    child's marker tag (a landmark: the landmark), one topic per child (not of a robot absent from the
    log, ``subjectK``); their ``[[range]]`` entries."""
    child = np.asarray(child, dtype=object)
    out = []
    for c in sorted(set(child.tolist())):
        if c.startswith("subject"):
            continue
        topic, sel = f"/{rid}/range/{c}", child == c
        for s, z in zip(t[sel].tolist(), r[sel].tolist()):
            bag.write_raw(topic, RANGE, s, encode_range(s, f"{rid}/sensor", z))
        out.append(RangeTopic(topic=topic, source=f"{rid}_cam", target=c if c.startswith("landmark") else f"{c}_marker",
                              sigma=sigma))
    return out


def _write_uwb(bag: BagWriter, ds: Dataset, times: np.ndarray) -> tuple[list[Tag], list[Landmark], list[RangeTopic]]:
    """The dataset's tags, landmarks and ranges (``ds.observations["range"]``) for TOPICS.toml, the
    ranges written as sensor_msgs/Range topics."""
    tags = [] if ds.tags is None else [
        Tag(robot=ds.robots[r], id=tid, position=p, std=float(sd), offset_std=float(off) if off > 0 else None)
        for r, tid, p, sd, off in zip(ds.tags.robot, ds.tags.ids, ds.tags.position, ds.tags.sigma, ds.tags.offset_sigma)]
    landmarks = [] if ds.landmarks is None else [
        Landmark(id=lid, position=p, std=np.full(len(p), float(sd)))
        for lid, p, sd in zip(ds.landmarks.ids, ds.landmarks.position, ds.landmarks.sigma)]
    obs = ds.observations.get("range")
    if obs is None or not len(obs):
        return tags, landmarks, []
    name = {(int(r), int(k)): tid for r, k, tid in zip(ds.tags.robot, ds.tags.slots(len(ds.robots)), ds.tags.ids)}
    ends = [(name[(int(o), int(ot))], name[(int(g), int(gt))] if g >= 0 else ds.landmarks.ids[lm])
            for o, ot, g, gt, lm in zip(obs.observer, obs.observer_tag, obs.target, obs.target_tag, obs.landmark)]
    ranges = []
    for pair in dict.fromkeys(ends):
        rows = [j for j, e in enumerate(ends) if e == pair]
        topic = f"/uwb/{pair[0]}/{pair[1]}"
        for j in rows:
            stamp = float(times[obs.t[j]])
            bag.write_raw(topic, RANGE, stamp, encode_range(stamp, pair[0], float(obs.z[j, 0])))
        ranges.append(RangeTopic(topic=topic, source=pair[0], target=pair[1], sigma=float(obs.sigma[rows[0], 0])))
    return tags, landmarks, ranges


def _write_sensors(bag: BagWriter, ds: Dataset, i: int, times: np.ndarray) -> dict[str, str]:
    """Robot ``i``'s observations of every catalogue sensor with a topic, on ``/<id>/<key>``; key -> topic."""
    rid, out = ds.robots[i], {}
    for name, obs in ds.observations.items():
        sensor = sensors.get(name)
        mine = obs.at(obs.observer == i)
        if sensor.topic is None or not len(mine):
            continue
        out[sensor.topic.key] = topic = f"/{rid}/{sensor.topic.key}"
        for stamp, msgtype, raw in sensor.to_messages(mine, rid, times):
            bag.write_raw(topic, msgtype, stamp, raw)
    return out


def dataset_to_bag(ds: Dataset, out: str | os.PathLike, step: float = 1.0, t0: float = 0.0,
                   storage: str = "mcap") -> TopicMap:
    """Write a 3D dataset as the rosbag2 directory ``out`` (must not exist; ``storage`` "mcap" or
    "sqlite3") with ``out/TOPICS.toml``."""
    out = Path(out)
    times = t0 + step * np.arange(ds.steps + 1)
    N = len(ds.robots)
    odom = np.empty((N, ds.steps + 1, 4, 4))
    odom[:, 0] = np.eye(4)
    for t in range(1, ds.steps + 1):
        odom[:, t] = SE3.compose(odom[:, t - 1], ds.odometry[:, t - 1])
    z = ds.meas_z
    pts = z[:, :1] * np.stack([np.cos(z[:, 2]) * np.cos(z[:, 1]), np.cos(z[:, 2]) * np.sin(z[:, 1]),
                               np.sin(z[:, 2])], axis=-1)
    robots = []
    with BagWriter(out, storage=storage) as bag:
        bag.write_calibration(float(times[0]), ds.robots, ds.T_BS, ds.t_BM)
        for i, rid in enumerate(ds.robots):
            for t, p in zip(times.tolist(), _pose7(odom[i]).tolist()):
                bag.write_raw(f"/{rid}/odom", ODOMETRY, t, encode_odometry(t, f"{rid}/odom", f"{rid}/base_link", p))
            sel = ds.meas_observer == i
            _write_detections(bag, f"/{rid}/detections", f"{rid}/sensor", times[ds.meas_t[sel]],
                              [ds.robots[j] for j in ds.meas_target[sel]], pts[sel])
            gt_topic = None
            if ds.groundtruth is not None:
                gt_topic = f"/{rid}/groundtruth"
                for t, p in zip(times.tolist(), _pose7(ds.groundtruth.poses[i]).tolist()):
                    bag.write_raw(gt_topic, POSE, t, encode_pose_stamped(t, "map", p))
            start = _pose7(ds.prior[i][None])[0]
            robots.append(Robot(id=rid, odometry=f"/{rid}/odom", detections=f"/{rid}/detections" if sel.any() else None,
                                groundtruth=gt_topic, start=start, sensors=_write_sensors(bag, ds, i, times)))
        tags, landmarks, ranges = _write_uwb(bag, ds, times)
    noise = Noise(range=float(ds.meas_sigma[0, 0]) if len(ds.meas_sigma) else None,
                  bearing=float(ds.meas_sigma[0, 1]) if len(ds.meas_sigma) else None,
                  odometry=(float(ds.odometry_sigma[0, 0, 0]), float(ds.odometry_sigma[0, 0, 1]))
                  if ds.steps else None)
    topics = TopicMap(source=str(out / TOPICS_FILE), dimension=3, step=float(step), noise=noise, landmarks=landmarks,
                      robots=robots, tags=tags, ranges=ranges)
    (out / TOPICS_FILE).write_text(format_topics(topics), encoding="utf-8")
    return topics
