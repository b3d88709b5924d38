"""Write estimates for ROS 2 viewers: ``EST/estimate.mcap`` (a ROS 2 bag in MCAP storage) and
``EST/<id>.tum``.

``estimate.mcap`` holds

* ``/tf`` (tf2_msgs/msg/TFMessage): ``map`` to ``<id>/base_link`` for every robot at every step,
  one message per step stamped with the step's time;
* ``/tf_static`` (offered transient-local, as ``robot_state_publisher`` does):
  ``<id>/base_link`` to ``<id>/sensor`` (``T_BS``) and to ``<id>/marker`` (``t_BM``, identity
  rotation), the final calibration;
* ``/<id>/pose`` (geometry_msgs/msg/PoseWithCovarianceStamped): each step's pose in ``map`` with
  its marginal covariance in ROS order (x, y, z, rotation about x, y, z; translation and rotation
  both about the ``map`` axes), zeros where the solver gave none;
* ``/<id>/path`` (nav_msgs/msg/Path): the final trajectory, one message at the last step.

In 2D z, roll and pitch are zero, and so are their covariance rows and columns.
"""

from __future__ import annotations

import importlib.util
import os
import shutil
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from swarmcal.io import write_tum
from swarmcal.lie import SE3, SO3
from swarmcal.ros.cdr import split_stamp

TF_TOPIC, TF_STATIC_TOPIC = "/tf", "/tf_static"
MAP_FRAME = "map"


def rosbags_available() -> bool:
    """Whether the ``ros`` extra (rosbags) is installed."""
    return importlib.util.find_spec("rosbags") is not None


@dataclass
class Trajectories:
    """An estimate on a time grid, in the shapes the writers need.

    ``names`` (N,) robot ids; ``times (K,)`` s; ``T_WB (N, K, 4, 4)`` the written (final)
    trajectory, NaN where a step has none; ``covariance (N, K, 6, 6)`` in ROS order about the world
    axes, or None; ``T_BS (N, 4, 4)``, ``t_BM (N, 3)``; ``online (N, K, 4, 4)``: each step's pose
    as the robots knew it at that step (None: unknown); ``groundtruth (N, K, 4, 4)`` NaN where
    unknown, or None; ``landmarks (L, 3)`` surveyed markers or None; ``dimension`` 2 or 3;
    ``tags``: each antenna's ``(robot index, tag id, t_BA (3,))``, or None; ``clock_offset (N,)`` s: robot
    ``i``'s step ``k`` is at team time ``times[k] - clock_offset[i]`` (its clock ran ahead; None: all 0),
    the stamp its poses are written with.
    """

    names: list[str]
    times: np.ndarray
    T_WB: np.ndarray
    T_BS: np.ndarray
    t_BM: np.ndarray
    covariance: np.ndarray | None = None
    online: np.ndarray | None = None
    groundtruth: np.ndarray | None = None
    landmarks: np.ndarray | None = None
    dimension: int = 3
    tags: list[tuple[int, str, np.ndarray]] | None = None
    clock_offset: np.ndarray | None = None

    def robot_times(self) -> np.ndarray:
        """``(N, K)``: the team time (s) of each robot's poses."""
        d = np.zeros(len(self.names)) if self.clock_offset is None else np.asarray(self.clock_offset, dtype=float)
        return np.asarray(self.times, dtype=float)[None, :] - d[:, None]


def tag_frames(tags, values: np.ndarray | None) -> list[tuple[int, str, np.ndarray]] | None:
    """:attr:`Trajectories.tags` from :class:`~swarmcal.io.Tags` and their estimated calibration ``values
    (A, d+1)`` [t_BA, offset] (None: the priors' positions); None without tags."""
    if tags is None:
        return None
    lever = np.asarray(tags.position if values is None else np.asarray(values)[:, :-1], dtype=float)
    lever = np.concatenate([lever, np.zeros((len(lever), 3 - lever.shape[1]))], axis=1)
    return [(int(r), tid, p) for r, tid, p in zip(tags.robot, tags.ids, lever)]


def planar_se3(xytheta: np.ndarray) -> np.ndarray:
    """(x, y, theta) ``(..., 3)`` -> SE(3) ``(..., 4, 4)`` with z = 0."""
    c, s = np.cos(xytheta[..., 2]), np.sin(xytheta[..., 2])
    out = np.zeros(xytheta.shape[:-1] + (4, 4))
    out[..., 0, 0], out[..., 0, 1], out[..., 1, 0], out[..., 1, 1] = c, -s, s, c
    out[..., 2, 2] = out[..., 3, 3] = 1.0
    out[..., 0, 3], out[..., 1, 3] = xytheta[..., 0], xytheta[..., 1]
    return out


def planar_covariance_ros(xytheta: np.ndarray, cov: np.ndarray) -> np.ndarray:
    """SE(2) tangent covariances ``(..., 3, 3)`` (right perturbation: translation in the body
    frame, then heading) at poses ``(..., 3)`` -> ROS 6x6 ``(..., 6, 6)`` (x, y, z, rx, ry, rz)
    about the world axes: the translation block rotated by the heading, z / roll / pitch zero."""
    c, s = np.cos(xytheta[..., 2]), np.sin(xytheta[..., 2])
    J = np.zeros(xytheta.shape[:-1] + (6, 3))
    J[..., 0, 0], J[..., 0, 1], J[..., 1, 0], J[..., 1, 1] = c, -s, s, c
    J[..., 5, 2] = 1.0
    return J @ cov @ np.swapaxes(J, -1, -2)


def se3_covariance_ros(T_WB: np.ndarray, cov: np.ndarray) -> np.ndarray:
    """Marginal covariances ``(..., 6, 6)`` in the estimate format's frames (translation in the world
    frame, rotation tangent in the body frame) -> ROS order about the world axes: the rotation rows
    and columns rotated by ``R_WB``."""
    J = np.zeros(cov.shape)
    J[..., :3, :3] = np.eye(3)
    J[..., 3:, 3:] = SE3.rotation(T_WB)
    return J @ cov @ np.swapaxes(J, -1, -2)


def planar_trajectories(result, trajectory: str | None = None, names: list[str] | None = None) -> Trajectories:
    """:class:`Trajectories` of a :class:`~swarmcal.mrclam.PlanarResult`: the written ``trajectory``
    ("filter", "lagged", "smoothed"; default: the result's configured output), the filter poses
    as ``online``, the covariances of ``pose_covariance`` (the smoothed output's where the result
    has them, else the lagged ones), ``names`` default ``Robot<k>``."""
    trajectory = trajectory or result.config.output
    poses = {"filter": result.poses, "lagged": result.poses_lagged, "smoothed": result.poses_smoothed}[trajectory]
    covs = result.pose_covariance or {}
    cov = covs.get(trajectory, covs.get("lagged"))
    gt = result.groundtruth
    lm = result.landmark_positions
    return Trajectories(
        names=names or [f"Robot{k}" for k in result.robots], times=np.asarray(result.times, dtype=float),
        T_WB=planar_se3(poses), T_BS=planar_se3(np.asarray(result.T_BS)),
        t_BM=np.concatenate([np.asarray(result.t_BM), np.zeros((len(result.robots), 1))], axis=1),
        covariance=None if cov is None else planar_covariance_ros(poses, cov),
        online=planar_se3(result.poses), groundtruth=planar_se3(gt) if np.isfinite(gt).any() else None,
        landmarks=np.concatenate([lm, np.zeros((len(lm), 1))], axis=1) if len(lm) else None, dimension=2,
        tags=tag_frames(getattr(result, "tag_list", None), getattr(result, "tags", None)),
        clock_offset=None if getattr(result, "clock_offset", None) is None else np.nan_to_num(result.clock_offset))


def estimate_trajectories(est, times: np.ndarray | None = None, groundtruth=None, tags=None) -> Trajectories:
    """:class:`Trajectories` of a 3D :class:`~swarmcal.io.Estimate` (``times`` default: the step
    index in s), with its full pose covariances (``pose_cov``), else the diagonal ones of its
    ``pose_sigma``, the poses of a :class:`~swarmcal.io.GroundTruth`, and the frames of the antennas of
    :class:`~swarmcal.io.Tags` ``tags`` at ``est.tags``."""
    K = est.poses.shape[1]
    times = np.arange(K, dtype=float) if times is None else np.asarray(times, dtype=float)
    cov = getattr(est, "pose_cov", None)
    if cov is None and est.pose_sigma is not None:
        cov = np.eye(6) * est.pose_sigma[..., None, :] ** 2
    return Trajectories(names=list(est.robots), times=times, T_WB=est.poses, T_BS=est.T_BS, t_BM=est.t_BM,
                        covariance=None if cov is None else se3_covariance_ros(est.poses, cov),
                        groundtruth=None if groundtruth is None else groundtruth.poses, dimension=3,
                        tags=tag_frames(tags, est.tags))


# --------------------------------------------------------------------------- messages


class Messages:
    """Builds and serialises the standard ROS 2 messages (rosbags' Humble type store)."""

    def __init__(self):
        from rosbags.typesys import Stores, get_typestore

        self.store = get_typestore(Stores.ROS2_HUMBLE)
        self.types = self.store.types

    def _t(self, name: str):
        return self.types[name]

    def header(self, t: float, frame: str):
        sec, ns = split_stamp(t)
        Time = self._t("builtin_interfaces/msg/Time")
        return self._t("std_msgs/msg/Header")(stamp=Time(sec=sec, nanosec=ns), frame_id=frame)

    def vector3(self, v):
        return self._t("geometry_msgs/msg/Vector3")(x=float(v[0]), y=float(v[1]), z=float(v[2]))

    def quaternion(self, q):
        return self._t("geometry_msgs/msg/Quaternion")(x=float(q[0]), y=float(q[1]), z=float(q[2]), w=float(q[3]))

    def pose(self, T: np.ndarray, q: np.ndarray | None = None):
        """geometry_msgs/Pose of a (4, 4) pose (``q``: its quaternion x y z w, if already known)."""
        t = SE3.translation(T)
        q = SO3.as_quaternion(SE3.rotation(T)) if q is None else q
        point = self._t("geometry_msgs/msg/Point")(x=float(t[0]), y=float(t[1]), z=float(t[2]))
        return self._t("geometry_msgs/msg/Pose")(position=point, orientation=self.quaternion(q))

    def transform(self, t: float, parent: str, child: str, T: np.ndarray, q: np.ndarray | None = None):
        q = SO3.as_quaternion(SE3.rotation(T)) if q is None else q
        tr = self._t("geometry_msgs/msg/Transform")(translation=self.vector3(SE3.translation(T)),
                                                     rotation=self.quaternion(q))
        return self._t("geometry_msgs/msg/TransformStamped")(header=self.header(t, parent), child_frame_id=child,
                                                              transform=tr)

    def tf(self, transforms: list):
        return self._t("tf2_msgs/msg/TFMessage")(transforms=transforms)

    def pose_stamped(self, t: float, frame: str, T: np.ndarray, q: np.ndarray | None = None):
        return self._t("geometry_msgs/msg/PoseStamped")(header=self.header(t, frame), pose=self.pose(T, q))

    def pose_covariance(self, t: float, frame: str, T: np.ndarray, cov: np.ndarray, q: np.ndarray | None = None):
        pc = self._t("geometry_msgs/msg/PoseWithCovariance")(pose=self.pose(T, q),
                                                             covariance=np.asarray(cov, dtype=np.float64).ravel())
        return self._t("geometry_msgs/msg/PoseWithCovarianceStamped")(header=self.header(t, frame), pose=pc)

    def path(self, t: float, frame: str, stamps: np.ndarray, T: np.ndarray, Q: np.ndarray | None = None):
        """nav_msgs/Path of poses ``T (k, 4, 4)`` (``Q (k, 4)``: their quaternions, if already known)."""
        Q = SO3.as_quaternion(T[:, :3, :3]) if Q is None else Q
        poses = [self.pose_stamped(float(s), frame, X, q) for s, X, q in zip(stamps, T, Q)]
        return self._t("nav_msgs/msg/Path")(header=self.header(t, frame), poses=poses)



def _qos(durability: str):
    from rosbags.interfaces import Qos, QosDurability, QosHistory, QosLiveliness, QosReliability, QosTime

    zero = QosTime(sec=0, nsec=0)
    return [Qos(history=QosHistory.KEEP_LAST, depth=1 if durability == "transient_local" else 100,
                reliability=QosReliability.RELIABLE,
                durability=QosDurability.TRANSIENT_LOCAL if durability == "transient_local" else QosDurability.VOLATILE,
                deadline=zero, lifespan=zero, liveliness=QosLiveliness.AUTOMATIC, liveliness_lease_duration=zero,
                avoid_ros_namespace_conventions=False)]


class BagWriter:
    """A rosbag2 writer with the message builder: ``write(topic, msgtype, t, msg)`` where ``t`` (s)
    is the record time. ``storage``: "mcap" or "sqlite3"; ``single_file``: leave one ``.mcap`` file
    at ``path`` instead of a rosbag2 directory."""

    def __init__(self, path: str | os.PathLike, single_file: bool = False, storage: str = "mcap"):
        from rosbags.rosbag2 import StoragePlugin, Writer

        if storage not in ("mcap", "sqlite3") or (single_file and storage != "mcap"):
            raise ValueError(f"storage {storage!r}: expected 'mcap' or 'sqlite3' (a single file is MCAP)")
        self.path, self.single = Path(path), single_file
        self.target = self.path.with_name(self.path.name + ".tmp") if single_file else self.path
        if single_file:
            shutil.rmtree(self.target, ignore_errors=True)
        self.msgs = Messages()
        self.writer = Writer(self.target, version=9, storage_plugin=StoragePlugin[storage.upper()])
        self.connections: dict[str, object] = {}

    def __enter__(self) -> "BagWriter":
        self.writer.open()
        return self

    def write(self, topic: str, msgtype: str, t: float, msg, latched: bool = False) -> None:
        self.write_raw(topic, msgtype, t, self.msgs.store.serialize_cdr(msg, msgtype), latched)

    def write_raw(self, topic: str, msgtype: str, t: float, data: bytes, latched: bool = False) -> None:
        """Write serialised CDR ``data`` (e.g. from :mod:`swarmcal.ros.cdr`)."""
        conn = self.connections.get(topic)
        if conn is None:
            conn = self.writer.add_connection(topic, msgtype, typestore=self.msgs.store,
                                              offered_qos_profiles=_qos("transient_local" if latched else "volatile"))
            self.connections[topic] = conn
        self.writer.write(conn, int(round(t * 1e9)), data)

    def write_calibration(self, t: float, names: list[str], T_BS: np.ndarray, t_BM: np.ndarray,
                          tags: list[tuple[int, str, np.ndarray]] | None = None) -> None:
        """``/tf_static`` at ``t``: ``<id>/base_link`` to ``<id>/sensor`` (``T_BS (N, 4, 4)``), to
        ``<id>/marker`` (``t_BM (N, 3)``) of every robot, and to ``<id>/<tag>`` for each antenna of
        ``tags`` (:attr:`Trajectories.tags`)."""
        m, static = self.msgs, []

        def point(p: np.ndarray) -> np.ndarray:
            T = np.eye(4)
            T[:3, 3] = p
            return T

        for i, rid in enumerate(names):
            static += [m.transform(t, f"{rid}/base_link", f"{rid}/sensor", T_BS[i]),
                       m.transform(t, f"{rid}/base_link", f"{rid}/marker", point(t_BM[i]))]
        for i, tag, lever in tags or []:
            static.append(m.transform(t, f"{names[i]}/base_link", f"{names[i]}/{tag}", point(lever)))
        self.write(TF_STATIC_TOPIC, "tf2_msgs/msg/TFMessage", t, m.tf(static), latched=True)

    def __exit__(self, kind, value, tb) -> None:
        if kind is not None:
            self.writer.__exit__(kind, value, tb)
            shutil.rmtree(self.target, ignore_errors=True)
            return
        self.writer.close()
        if self.single:
            (mcap,) = self.target.glob("*.mcap")
            self.path.unlink(missing_ok=True)
            mcap.replace(self.path)
            shutil.rmtree(self.target)


def write_estimate_mcap(path: str | os.PathLike, traj: Trajectories) -> Path:
    """Write ``traj`` as the single-file ROS 2 bag ``path`` (module docstring); replaces it."""
    path = Path(path)
    ok = np.isfinite(traj.T_WB).all(axis=(-2, -1))          # (N, K)
    steps = np.flatnonzero(ok.any(axis=0))
    if not len(steps):
        raise ValueError(f"{path}: the estimate has no finite pose")
    Q = np.zeros(ok.shape + (4,))
    Q[ok] = SO3.as_quaternion(traj.T_WB[ok][:, :3, :3])     # all at once, not one per message
    stamp = traj.robot_times()                                # (N, K) each robot's poses in team time
    with BagWriter(path, single_file=True) as bag:
        m = bag.msgs
        t0 = float(stamp[:, steps[0]].min())
        bag.write_calibration(t0, traj.names, traj.T_BS, traj.t_BM, traj.tags)
        for k in steps:
            t = float(stamp[ok[:, k], k].min())
            bag.write(TF_TOPIC, "tf2_msgs/msg/TFMessage", t,
                      m.tf([m.transform(float(stamp[i, k]), MAP_FRAME, f"{rid}/base_link", traj.T_WB[i, k], Q[i, k])
                            for i, rid in enumerate(traj.names) if ok[i, k]]))
            for i, rid in enumerate(traj.names):
                if ok[i, k]:
                    cov = np.zeros((6, 6)) if traj.covariance is None else traj.covariance[i, k]
                    bag.write(f"/{rid}/pose", "geometry_msgs/msg/PoseWithCovarianceStamped", float(stamp[i, k]),
                              m.pose_covariance(float(stamp[i, k]), MAP_FRAME, traj.T_WB[i, k], cov, Q[i, k]))
        t_end = float(stamp[:, steps[-1]].max())
        for i, rid in enumerate(traj.names):
            bag.write(f"/{rid}/path", "nav_msgs/msg/Path", t_end,
                      m.path(t_end, MAP_FRAME, stamp[i, ok[i]], traj.T_WB[i, ok[i]], Q[i, ok[i]]))
    return path


def write_ros_estimate(out: str | os.PathLike, traj: Trajectories) -> list[Path]:
    """``out/<id>.tum`` for every robot and, with the ``ros`` extra, ``out/estimate.mcap``; the paths."""
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    paths = []
    stamp = traj.robot_times()
    for i, rid in enumerate(traj.names):
        ok = np.isfinite(traj.T_WB[i]).all(axis=(-2, -1))
        path = out / f"{rid}.tum"
        write_tum(path, stamp[i, ok], traj.T_WB[i, ok])
        paths.append(path)
    if rosbags_available():
        paths.append(write_estimate_mcap(out / "estimate.mcap", traj))
    return paths
