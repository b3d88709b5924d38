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

A 3D dataset (``dataset_to_bag``; steps ``step`` s apart from ``t0``): ``/<id>/odom``
nav_msgs/Odometry (the odometry composed from the identity, frame ``<id>/odom``),
``/<id>/detections`` (from ``<id>/sensor`` to the target's id: the marker point of the range,
azimuth and elevation), ``/<id>/groundtruth`` when the dataset has it, and ``/tf_static`` with the
factory calibration. TOPICS.toml starts every robot at its prior mean and gives ``[noise]`` from
the dataset's first sigmas (the format of TOPICS.toml has one sigma per kind, so a dataset whose
sigmas vary is written with the first ones).
"""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np

from swarmcal.io import Dataset
from swarmcal.lie import SE3, SO3
from swarmcal.mrclam.reader import MrclamLog
from swarmcal.ros.cdr import encode_odometry, encode_pose_stamped, encode_tf, encode_twist_stamped
from swarmcal.ros.topics import ODOMETRY, POSE, TF, TWIST, Landmark, Noise, Robot, TopicMap, format_topics
from swarmcal.ros.write import BagWriter, planar_se3

TOPICS_FILE = "TOPICS.toml"


def _frames(t: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Start index and stop index of every run of equal times in sorted ``t``."""
    first = np.flatnonzero(np.r_[True, t[1:] != t[:-1]])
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
                  clock_offsets: dict[str, float] | None = None,
                  clock_drift_ppm: dict[str, float] | None = None) -> TopicMap:
    """Write ``log`` as the rosbag2 directory ``out`` (must not exist; ``storage`` "mcap" or "sqlite3")
    with ``out/TOPICS.toml``; ``clock_offsets`` (robot id -> s) and ``clock_drift_ppm`` (robot id -> ppm)
    put those robots' odometry and detections on their own clocks (module docstring)."""
    offsets, drift = dict(clock_offsets or {}), dict(clock_drift_ppm or {})
    problem = clock_error(log, offsets, drift)
    if problem:
        raise ValueError(problem)
    t_first = min(r.odometry.t[0] for r in log.robots.values())
    out = Path(out)
    subject_name = {s: f"Robot{s}" for s in log.robots}
    subject_name.update({int(s): f"landmark{int(s)}" for s in log.landmarks.subject})
    robots = []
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
            pts = np.stack([ms.range * np.cos(ms.bearing), ms.range * np.sin(ms.bearing), np.zeros(len(ms.t))], -1)
            _write_detections(bag, f"/{rid}/detections", f"{rid}/sensor", clock(ms.t), child, pts)
            gt_topic = None
            if r.groundtruth is not None:
                gt_topic = f"/{rid}/groundtruth"
                g = r.groundtruth
                poses = _pose7(planar_se3(np.stack([g.x, g.y, g.theta], axis=-1))).tolist()
                for t, p in zip(g.t.tolist(), poses):
                    bag.write_raw(gt_topic, POSE, t, encode_pose_stamped(t, "map", p))
            robots.append(Robot(id=rid, odometry=f"/{rid}/cmd_vel", detections=f"/{rid}/detections",
                                groundtruth=gt_topic, start="groundtruth" if gt_topic else "landmarks"))
    lm = log.landmarks
    topics = TopicMap(source=str(out / TOPICS_FILE), dimension=2, step=float(step), noise=Noise(),
                      landmarks=[Landmark(id=f"landmark{int(s)}", position=p, std=sd)
                                 for s, p, sd in zip(lm.subject, lm.position, lm.std)], robots=robots)
    (out / TOPICS_FILE).write_text(format_topics(topics), encoding="utf-8")
    return topics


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
            robots.append(Robot(id=rid, odometry=f"/{rid}/odom", detections=f"/{rid}/detections",
                                groundtruth=gt_topic, start=start))
    noise = Noise(range=float(ds.meas_sigma[0, 0]) if len(ds.meas_sigma) else None,
                  bearing=float(ds.meas_sigma[0, 1]) if len(ds.meas_sigma) else None,
                  odometry=(float(ds.odometry_sigma[0, 0, 0]), float(ds.odometry_sigma[0, 0, 1]))
                  if ds.steps else None)
    topics = TopicMap(source=str(out / TOPICS_FILE), dimension=3, step=float(step), noise=noise, landmarks=[],
                      robots=robots)
    (out / TOPICS_FILE).write_text(format_topics(topics), encoding="utf-8")
    return topics
