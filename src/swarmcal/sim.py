"""The paper's simulator (Murai et al., RA-L 2024, Sec. EVALUATION).

N robots start uniformly in a cube with uniform random orientations and make T
random motions; each has odometry, a range-bearing sensor S observing the other
robots' markers M, a noisy prior on its first pose and a noisy factory calibration.
Noise follows the dataset spec: a pose T̄ with (sigma_t, sigma_r) means
R = R̄ Exp(n_r), t = t̄ + n_t, n ~ N(0, sigma² I₃). ``SimConfig.dim = 2`` is the same
team in the plane: SE(2) poses, a square, headings, yaws and azimuths (``docs/format.md``'s
2D datasets).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from swarmcal import sensors
from swarmcal.factors import range_bearing
from swarmcal.io import POSE_GROUPS, Dataset, GroundTruth
from swarmcal.lie import wrap_angle


@dataclass(frozen=True)
class SimConfig:
    """Every number of the simulated setup; defaults are the paper's.

    Start poses: translation uniform in the cube [-world_size/2, world_size/2]^3 (m),
    orientation uniform on SO(3).

    Motion per step, in the body frame: translation U(0, motion_translation) m per
    axis, rotation vector U(-motion_rotation, motion_rotation) rad per axis (the paper
    writes 'deg', but only radians reproduce its Table I).
    Odometry noise: per-axis sigma_t = odom_sigma_t_per_m * |t̄| and per-axis
    sigma_r = odom_sigma_r_per_90deg * (angle / 90 deg) / sqrt(3) with angle = |Log R̄|
    of the true step rotation (so the total angle error has std per 90 deg);
    both floored at odom_sigma_floor (the spec requires sigma > 0).
    True extrinsics: T_BS has translation N(0, true_sensor_sigma_t) per axis and a
    rotation about a uniform random axis by an angle U(0, true_sensor_max_angle);
    t_BM is N(0, true_marker_sigma_t) per axis.
    Outliers: round(outlier_fraction * M) measurements, chosen at random, are replaced
    by range U(outlier_range), azimuth U(-pi, pi), elevation U(-pi/2, pi/2).

    ``sensors``: the catalogue's sensors simulated (:mod:`swarmcal.sensors`); each draws from its
    own random stream after the paper's, so the range-bearing data of a seed never changes.
    UWB (``range``): one tag per robot, lever arm t_BA ~ N(0, true_tag_sigma_t) per axis, range
    offset ~ N(0, true_tag_offset_sigma), factory guess t_BA + N(0, calib_tag_sigma_t); each robot
    ranges to its ``observations_per_step`` nearest robots within ``uwb_max_range``, with noise
    ``uwb_sigma``; a fraction ``nlos_fraction`` is non-line-of-sight: longer by U(nlos_excess) m.
    Bearing: the range-bearing sensor's selection, without the range. Relative pose: the same
    selection, ``T_{B_o B_g}`` through the factory ``T_BS`` with noise (relative_sigma_t, _r).

    ``dim = 2``: the plane. Start poses uniform in the square [-world_size/2, world_size/2]^2 with
    a uniform heading; motions a forward and a lateral translation U(0, motion_translation) and a
    yaw U(-motion_rotation, motion_rotation); odometry's sigma_r = odom_sigma_r_per_90deg * (|yaw| /
    90 deg); T_BS rotated by +-U(0, true_sensor_max_angle); the FOV in azimuth only
    (``fov_elevation`` unused); range-bearing (range, azimuth), bearings azimuth only, relative poses
    in SE(2), outliers with a uniform azimuth.
    """

    robots: int = 64
    steps: int = 50
    world_size: float = 20.0
    motion_translation: float = 1.0
    motion_rotation: float = np.pi
    odom_sigma_t_per_m: float = 0.01
    odom_sigma_r_per_90deg: float = float(np.deg2rad(1.0))
    odom_sigma_floor: float = 1e-6
    range_sigma: float = 0.05
    bearing_sigma: float = float(np.deg2rad(5.0))
    observations_per_step: int = 3
    fov_azimuth: float = float(np.deg2rad(60.0))
    fov_elevation: float = float(np.deg2rad(60.0))
    prior_sigma_t: float = 0.01
    prior_sigma_r: float = float(np.deg2rad(1.0))
    calib_sensor_sigma_t: float = 0.05
    calib_sensor_sigma_r: float = float(np.deg2rad(5.0))
    calib_marker_sigma_t: float = 0.05
    true_sensor_sigma_t: float = 0.2
    true_sensor_max_angle: float = float(np.deg2rad(30.0))
    true_marker_sigma_t: float = 0.2
    outlier_fraction: float = 0.0
    outlier_range: tuple[float, float] = (0.1, 30.0)
    seed: int = 0
    sensors: tuple[str, ...] = ("range_bearing",)
    uwb_sigma: float = 0.1
    uwb_max_range: float = 30.0
    nlos_fraction: float = 0.05
    nlos_excess: tuple[float, float] = (0.3, 3.0)
    true_tag_sigma_t: float = 0.2
    true_tag_offset_sigma: float = 0.1
    calib_tag_sigma_t: float = 0.05
    calib_tag_offset_sigma: float = 0.2
    relative_sigma_t: float = 0.05
    relative_sigma_r: float = float(np.deg2rad(2.0))
    dim: int = 3

    def __post_init__(self) -> None:
        if self.dim not in POSE_GROUPS:
            raise ValueError(f"dim must be 2 or 3, got {self.dim!r}")
        if self.robots < 1 or self.steps < 0:
            raise ValueError(f"a simulation needs at least 1 robot and 0 steps, got robots={self.robots}, "
                             f"steps={self.steps}")
        if self.observations_per_step < 0:   # at most robots - 1 are observed
            raise ValueError(f"observations (per step) must be at least 0, got {self.observations_per_step}")
        if not 0.0 <= self.outlier_fraction <= 1.0:
            raise ValueError(f"outliers must be a fraction in [0, 1], got {self.outlier_fraction}")
        for name in self.sensors:
            sensors.get(name)
        if not self.sensors:
            raise ValueError("a simulation needs at least one sensor")
        for name, value in vars(self).items():
            if isinstance(value, float) and not value >= 0:
                raise ValueError(f"{name} must be at least 0, got {value}")


def _corrupt(rng: np.random.Generator, T: np.ndarray, sigma_t, sigma_r) -> np.ndarray:
    """Poses (..., 4, 4) or SE(2) (..., 3, 3) with R Exp(n_r), t + n_t; sigma_t, sigma_r broadcast to T's
    batch shape."""
    G = POSE_GROUPS[T.shape[-1] - 1]
    R = G.rotation_group
    batch = T.shape[:-2]
    n_t = rng.standard_normal(batch + (T.shape[-1] - 1,)) * np.asarray(sigma_t)[..., None]
    n_r = rng.standard_normal(batch + (R.tangent_dim,)) * np.asarray(sigma_r)[..., None]
    return G.from_rotation_translation(R.compose(G.rotation(T), R.exp(n_r)), G.translation(T) + n_t)


def _observe(c: SimConfig, T_WS: np.ndarray, t_WM: np.ndarray):
    """One step's measurements: for each observer the (up to) k closest other markers in the FOV.

    T_WS: (N, 4, 4) true sensor poses; t_WM: (N, 3) true marker positions (2D: (N, 3, 3), (N, 2)).
    Returns (observer, target) index arrays (M,) sorted by (observer, target) and z (M, dim) noiseless.
    """
    N = len(T_WS)
    G = POSE_GROUPS[t_WM.shape[-1]]
    z = range_bearing(G.act(G.inverse(T_WS)[:, None], t_WM[None, :]))  # (N obs, N tgt, dim)
    visible = (np.abs(z[..., 1]) < c.fov_azimuth) & (np.abs(z[..., 2:]) < c.fov_elevation).all(-1) \
        & ~np.eye(N, dtype=bool)
    dist = np.where(visible, z[..., 0], np.inf)
    k = min(c.observations_per_step, N - 1)
    nearest = np.argsort(dist, axis=1, kind="stable")[:, :k]
    chosen = np.zeros((N, N), dtype=bool)
    rows = np.arange(N)[:, None]
    chosen[rows, nearest] = np.isfinite(dist[rows, nearest])
    observer, target = np.nonzero(chosen)
    return observer, target, z[observer, target]


def simulate(config: SimConfig = SimConfig()) -> Dataset:
    """Simulate a dataset with ground truth, deterministic for ``config.seed``.

    Measurements are taken at every step t = 0..T (including the start), from each
    robot's true sensor pose T_WB(t) T_BS to the other robots' true markers
    T_WB(t) t_BM. Robot ids are r000, r001, ...
    """
    c, rng = config, np.random.default_rng(config.seed)
    N, T, d = c.robots, c.steps, c.dim
    G = POSE_GROUPS[d]
    SO, r = G.rotation_group, G.rotation_group.tangent_dim

    # Ground truth: start poses, body-frame motions, extrinsics.
    half = c.world_size / 2.0
    poses = np.empty((N, T + 1) + G.param_shape)
    poses[:, 0] = G.from_rotation_translation(SO.random(rng, N), rng.uniform(-half, half, (N, d)))
    motion_t = rng.uniform(0.0, c.motion_translation, (N, T, d))
    motion_R = SO.exp(rng.uniform(-c.motion_rotation, c.motion_rotation, (N, T, r)))
    motion = G.from_rotation_translation(motion_R, motion_t)
    for t in range(1, T + 1):
        poses[:, t] = G.compose(poses[:, t - 1], motion[:, t - 1])
    axis = rng.standard_normal((N, r))   # in 2D the sign of the angle
    axis /= np.linalg.norm(axis, axis=-1, keepdims=True)
    angle = rng.uniform(0.0, c.true_sensor_max_angle, (N, 1))
    T_BS = G.from_rotation_translation(SO.exp(axis * angle), rng.normal(0.0, c.true_sensor_sigma_t, (N, d)))
    t_BM = rng.normal(0.0, c.true_marker_sigma_t, (N, d))

    # Odometry.
    step_angle = np.linalg.norm(SO.log(motion_R), axis=-1)
    odometry_sigma = np.maximum(
        np.stack([
            c.odom_sigma_t_per_m * np.linalg.norm(motion_t, axis=-1),
            c.odom_sigma_r_per_90deg * step_angle / (np.pi / 2.0) / np.sqrt(float(r)),
        ], axis=-1),
        c.odom_sigma_floor,
    )
    odometry = _corrupt(rng, motion, odometry_sigma[..., 0], odometry_sigma[..., 1])

    # Range-bearing measurements at every step.
    meas_t, meas_observer, meas_target, meas_z = [], [], [], []
    for t in range(T + 1):
        observer, target, z = _observe(c, G.compose(poses[:, t], T_BS), G.act(poses[:, t], t_BM))
        meas_t.append(np.full(len(observer), t))
        meas_observer.append(observer)
        meas_target.append(target)
        meas_z.append(z)
    meas_t, meas_observer, meas_target = (np.concatenate(a).astype(int) for a in (meas_t, meas_observer, meas_target))
    M = len(meas_t)
    meas_sigma = np.broadcast_to([c.range_sigma, c.bearing_sigma, c.bearing_sigma][:d], (M, d)).copy()
    meas_z = np.concatenate(meas_z).reshape(M, d) + rng.standard_normal((M, d)) * meas_sigma
    meas_z[:, 1:] = wrap_angle(meas_z[:, 1:])
    replaced = np.sort(rng.choice(M, size=int(round(c.outlier_fraction * M)), replace=False))
    meas_z[replaced] = np.column_stack([
        rng.uniform(*c.outlier_range, len(replaced)),
        rng.uniform(-np.pi, np.pi, len(replaced)),
        *([rng.uniform(-np.pi / 2.0, np.pi / 2.0, len(replaced))] if d == 3 else []),
    ])

    # Priors: first pose and factory calibration.
    prior_sigma = np.tile([c.prior_sigma_t, c.prior_sigma_r], (N, 1))
    bs_sigma = np.tile([c.calib_sensor_sigma_t, c.calib_sensor_sigma_r], (N, 1))
    ds = Dataset(
        robots=[f"r{i:0{max(3, len(str(N - 1)))}d}" for i in range(N)],
        steps=T,
        description=f"swarmcal.sim.simulate({c!r})",
        prior=_corrupt(rng, poses[:, 0], prior_sigma[:, 0], prior_sigma[:, 1]),
        prior_sigma=prior_sigma,
        T_BS=_corrupt(rng, T_BS, bs_sigma[:, 0], bs_sigma[:, 1]),
        bs_sigma=bs_sigma,
        t_BM=t_BM + rng.normal(0.0, c.calib_marker_sigma_t, (N, d)),
        bm_sigma=np.full(N, c.calib_marker_sigma_t),
        odometry=odometry,
        odometry_sigma=odometry_sigma,
        meas_t=meas_t,
        meas_observer=meas_observer,
        meas_target=meas_target,
        meas_z=meas_z,
        meas_sigma=meas_sigma,
        groundtruth=GroundTruth(
            poses=poses,
            T_BS=T_BS,
            t_BM=t_BM,
            outliers=np.column_stack([meas_t, meas_observer, meas_target])[replaced],
        ),
    )
    if "range_bearing" not in c.sensors:
        keep = np.zeros(M, dtype=bool)
        ds.meas_t, ds.meas_observer, ds.meas_target = meas_t[keep], meas_observer[keep], meas_target[keep]
        ds.meas_z, ds.meas_sigma, ds.groundtruth.outliers = meas_z[keep], meas_sigma[keep], np.zeros((0, 3), int)
    for k, name in enumerate(c.sensors):
        if name != "range_bearing":
            sensors.get(name).simulate(c, ds, np.random.default_rng([c.seed, k + 1]))
    return ds


def observed(c: SimConfig, T_WS: np.ndarray, t_WM: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Every step's (observer, target) pairs of the range-bearing sensor's selection and their noiseless
    range-bearing ``(M, dim)``: ``T_WS (N, T+1, 4, 4)``, ``t_WM (N, T+1, 3)`` (2D: SE(2), points (.., 2));
    returns ``t``, ``observer``, ``target`` (M,) and ``z``."""
    rows = [_observe(c, T_WS[:, t], t_WM[:, t]) for t in range(T_WS.shape[1])]
    t = np.concatenate([np.full(len(o), k) for k, (o, _, _) in enumerate(rows)]).astype(int)
    return t, np.concatenate([o for o, _, _ in rows]).astype(int), np.concatenate([g for _, g, _ in rows]).astype(int), \
        np.concatenate([z for _, _, z in rows]).reshape(-1, t_WM.shape[-1])
