"""Tests of swarmcal.sim: noise statistics, sensing model, outliers, determinism, I/O."""

from __future__ import annotations

from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest

from swarmcal.io import read_dataset, write_dataset
from swarmcal.lie import SE3, SO3, wrap_angle
from swarmcal.factors import range_bearing as spherical
from swarmcal.sim import SimConfig, simulate


@pytest.fixture(scope="module")
def ds():
    return simulate(SimConfig(robots=32, steps=50, seed=1))


@pytest.fixture(scope="module")
def wide():
    """Many robots, no motion: enough priors for calibration / prior statistics."""
    return simulate(SimConfig(robots=1000, steps=0, observations_per_step=0, seed=2))


def assert_standard_normal(x: np.ndarray, tol: float = 0.05) -> None:
    """Whitened residuals (K, d): zero mean, unit std, pooled and per column."""
    x = x.reshape(-1, x.shape[-1])
    assert abs(x.std() - 1.0) < tol and abs(x.mean()) < tol, (x.mean(), x.std())
    np.testing.assert_allclose(x.std(axis=0), 1.0, atol=2 * tol)


def true_measurements(ds) -> np.ndarray:
    """Noiseless (M, 3) range-bearing of every measurement from ground truth."""
    gt, t, o, g = ds.groundtruth, ds.meas_t, ds.meas_observer, ds.meas_target
    T_WS = SE3.compose(gt.poses[o, t], gt.T_BS[o])
    t_WM = SE3.act(gt.poses[g, t], gt.t_BM[g])
    return spherical(SE3.act(SE3.inverse(T_WS), t_WM))


def test_paper_defaults() -> None:
    c = SimConfig()
    assert (c.robots, c.steps, c.world_size, c.observations_per_step) == (64, 50, 20.0, 3)
    assert (c.motion_translation, c.motion_rotation) == (1.0, np.pi)
    np.testing.assert_allclose(
        np.rad2deg([c.odom_sigma_r_per_90deg, c.bearing_sigma, c.fov_azimuth, c.fov_elevation,
                    c.prior_sigma_r, c.calib_sensor_sigma_r]), [1, 5, 60, 60, 1, 5])
    assert (c.odom_sigma_t_per_m, c.range_sigma, c.prior_sigma_t) == (0.01, 0.05, 0.01)
    assert (c.calib_sensor_sigma_t, c.calib_marker_sigma_t, c.outlier_fraction) == (0.05, 0.05, 0.0)


def test_odometry_noise_matches_its_sigma(ds) -> None:
    poses = ds.groundtruth.poses
    motion = SE3.compose(SE3.inverse(poses[:, :-1]), poses[:, 1:])
    sigma_t, sigma_r = ds.odometry_sigma[..., 0], ds.odometry_sigma[..., 1]
    np.testing.assert_allclose(sigma_t, 0.01 * np.linalg.norm(SE3.translation(motion), axis=-1), rtol=1e-9)
    angle = np.linalg.norm(SO3.log(SE3.rotation(motion)), axis=-1)
    np.testing.assert_allclose(sigma_r, np.deg2rad(1) * angle / (np.pi / 2) / np.sqrt(3), rtol=1e-9)
    residual = SE3.minus(motion, ds.odometry)  # Log(z^-1 T_gt)
    assert_standard_normal(residual[..., :3] / sigma_t[..., None])
    assert_standard_normal(residual[..., 3:] / sigma_r[..., None])


def test_motion_is_the_papers(ds) -> None:
    poses = ds.groundtruth.poses
    motion = SE3.compose(SE3.inverse(poses[:, :-1]), poses[:, 1:])
    t = SE3.translation(motion)
    assert t.min() >= 0 and t.max() <= 1 and abs(t.mean() - 0.5) < 0.02
    start = SE3.translation(poses[:, 0])
    assert np.abs(start).max() <= 10.0
    # Rotation vectors U(-pi, pi)^3 give angles |Log R| spread over (0, pi], mean well above pi/2.
    angle = np.linalg.norm(SO3.log(SE3.rotation(motion)), axis=-1)
    assert angle.max() > 3.0 and 1.8 < angle.mean() < 2.6


def test_measurement_noise_matches_its_sigma(ds) -> None:
    assert len(ds.meas_t) > 3000
    residual = ds.meas_z - true_measurements(ds)
    residual[:, 1:] = wrap_angle(residual[:, 1:])
    np.testing.assert_array_equal(ds.meas_sigma, np.broadcast_to([0.05, np.deg2rad(5), np.deg2rad(5)], ds.meas_sigma.shape))
    assert_standard_normal(residual / ds.meas_sigma)
    assert np.all(np.abs(ds.meas_z[:, 1:]) <= np.pi)


def test_prior_and_calibration_noise_match_their_sigma(wide) -> None:
    gt, c = wide.groundtruth, SimConfig()
    np.testing.assert_array_equal(wide.prior_sigma, np.tile([c.prior_sigma_t, c.prior_sigma_r], (1000, 1)))
    np.testing.assert_array_equal(wide.bs_sigma, np.tile([c.calib_sensor_sigma_t, c.calib_sensor_sigma_r], (1000, 1)))
    np.testing.assert_array_equal(wide.bm_sigma, np.full(1000, c.calib_marker_sigma_t))
    for est, true, sigma in ((wide.prior, gt.poses[:, 0], wide.prior_sigma), (wide.T_BS, gt.T_BS, wide.bs_sigma)):
        rotation = SO3.log(SO3.compose(SO3.inverse(SE3.rotation(est)), SE3.rotation(true)))
        assert_standard_normal((SE3.translation(true) - SE3.translation(est)) / sigma[:, :1])
        assert_standard_normal(rotation / sigma[:, 1:])
    assert_standard_normal((gt.t_BM - wide.t_BM) / wide.bm_sigma[:, None])


def test_true_extrinsics(wide) -> None:
    gt = wide.groundtruth
    assert_standard_normal(SE3.translation(gt.T_BS) / 0.2)
    assert_standard_normal(gt.t_BM / 0.2)
    angle = np.linalg.norm(SO3.log(SE3.rotation(gt.T_BS)), axis=-1)
    assert angle.max() <= np.deg2rad(30) and angle.max() > np.deg2rad(29)


@pytest.mark.parametrize("config", [
    SimConfig(robots=12, steps=6, seed=3),
    SimConfig(robots=12, steps=6, seed=4, observations_per_step=5, fov_azimuth=1.2, fov_elevation=0.4),
])
def test_each_observer_sees_the_closest_robots_in_its_field_of_view(config: SimConfig) -> None:
    ds = simulate(config)
    gt = ds.groundtruth
    chosen = set(zip(ds.meas_t.tolist(), ds.meas_observer.tolist(), ds.meas_target.tolist()))
    assert len(chosen) == len(ds.meas_t)
    expected = set()
    for t in range(config.steps + 1):
        for i in range(config.robots):
            T_SW = np.linalg.inv(gt.poses[i, t] @ gt.T_BS[i])
            candidates = []
            for j in range(config.robots):
                p = (T_SW @ gt.poses[j, t] @ np.append(gt.t_BM[j], 1.0))[:3]
                az, el = np.arctan2(p[1], p[0]), np.arctan2(p[2], np.hypot(p[0], p[1]))
                if j != i and abs(az) < config.fov_azimuth and abs(el) < config.fov_elevation:
                    candidates.append((np.linalg.norm(p), j))
            expected |= {(t, i, j) for _, j in sorted(candidates)[: config.observations_per_step]}
    assert chosen == expected
    z = true_measurements(ds)
    assert np.all(np.abs(z[:, 1]) < config.fov_azimuth) and np.all(np.abs(z[:, 2]) < config.fov_elevation)


def test_measurements_are_sorted_and_capped(ds) -> None:
    keys = np.column_stack([ds.meas_t, ds.meas_observer, ds.meas_target])
    assert np.all(np.diff(np.ravel_multi_index(keys.T, (51, 32, 32))) > 0)
    _, per_observer = np.unique(keys[:, :2], axis=0, return_counts=True)
    assert per_observer.max() == 3
    assert np.all(ds.meas_observer != ds.meas_target)


def test_outliers_are_recorded_and_replace_the_fraction_asked() -> None:
    config = SimConfig(robots=24, steps=20, seed=5, outlier_fraction=0.25)
    ds = simulate(config)
    M, outliers = len(ds.meas_t), ds.groundtruth.outliers
    assert outliers.shape == (round(0.25 * M), 3) and outliers.dtype.kind == "i"
    keys = np.column_stack([ds.meas_t, ds.meas_observer, ds.meas_target])
    is_outlier = (keys[:, None, :] == outliers[None, :, :]).all(-1).any(1)
    assert is_outlier.sum() == len(outliers)
    residual = ds.meas_z - true_measurements(ds)
    residual[:, 1:] = wrap_angle(residual[:, 1:])
    whitened = np.abs(residual / ds.meas_sigma).max(axis=1)
    assert whitened[~is_outlier].max() < 6
    assert np.mean(whitened[is_outlier] > 6) > 0.9
    z = ds.meas_z[is_outlier]
    assert z[:, 0].min() >= 0.1 and z[:, 0].max() <= 30 and np.abs(z[:, 2]).max() <= np.pi / 2
    assert simulate(replace(config, outlier_fraction=0.0)).groundtruth.outliers.shape == (0, 3)


def test_deterministic_per_seed() -> None:
    config = SimConfig(robots=8, steps=5, outlier_fraction=0.1, seed=7)
    a, b, c = simulate(config), simulate(config), simulate(replace(config, seed=8))
    for name in ("prior", "T_BS", "t_BM", "odometry", "odometry_sigma", "meas_t", "meas_observer", "meas_z"):
        np.testing.assert_array_equal(getattr(a, name), getattr(b, name))
    np.testing.assert_array_equal(a.groundtruth.poses, b.groundtruth.poses)
    np.testing.assert_array_equal(a.groundtruth.outliers, b.groundtruth.outliers)
    assert not np.array_equal(a.prior, c.prior)


def test_simulated_dataset_round_trips(tmp_path: Path) -> None:
    ds = simulate(SimConfig(robots=10, steps=8, outlier_fraction=0.1, seed=9))
    write_dataset(ds, tmp_path, compress=True)
    got = read_dataset(tmp_path)
    assert (got.robots, got.steps, got.description) == (ds.robots, ds.steps, ds.description)
    assert got.robots[:2] == ["r000", "r001"]
    for name in ("prior_sigma", "bs_sigma", "t_BM", "bm_sigma", "odometry_sigma",
                 "meas_t", "meas_observer", "meas_target", "meas_z", "meas_sigma"):
        np.testing.assert_array_equal(getattr(got, name), getattr(ds, name), err_msg=name)
    for a, b in ((got.prior, ds.prior), (got.T_BS, ds.T_BS), (got.odometry, ds.odometry),
                 (got.groundtruth.poses, ds.groundtruth.poses), (got.groundtruth.T_BS, ds.groundtruth.T_BS)):
        np.testing.assert_allclose(a, b, rtol=0, atol=1e-14)
    np.testing.assert_array_equal(got.groundtruth.t_BM, ds.groundtruth.t_BM)
    np.testing.assert_array_equal(got.groundtruth.outliers, ds.groundtruth.outliers)


def test_3d_output_of_a_seed_is_unchanged() -> None:
    """The 3D simulator's arrays for a seed, every sensor (the digest of main before 2D was added)."""
    import hashlib

    ds = simulate(SimConfig(robots=4, steps=3, seed=0, sensors=("range_bearing", "range", "bearing", "relative_pose")))
    arrays = [ds.prior, ds.T_BS, ds.t_BM, ds.odometry, ds.odometry_sigma, ds.meas_z, ds.groundtruth.poses,
              ds.groundtruth.tags, ds.tags.position] + [o.z for o in ds.observations.values()]
    assert hashlib.sha256(b"".join(np.round(a, 10).tobytes() for a in arrays)).hexdigest()[:16] == "af4ebd6986f9bfae"


# ------------------------------------------------------------------ 2D

@pytest.fixture(scope="module")
def planar():
    return simulate(SimConfig(robots=32, steps=50, seed=1, dim=2, outlier_fraction=0.05,
                              sensors=("range_bearing", "range", "bearing", "relative_pose")))


def test_planar_team_moves_in_the_plane(planar) -> None:
    from swarmcal.lie import SE2, SO2

    ds, gt = planar, planar.groundtruth
    assert ds.dim == 2 and gt.poses.shape == (32, 51, 3, 3) and ds.t_BM.shape == (32, 2)
    assert np.abs(SE2.translation(gt.poses[:, 0])).max() <= 10.0
    heading = SO2.angle(SE2.rotation(gt.poses[:, 0]))
    assert heading.min() < -2.5 and heading.max() > 2.5   # uniform in (-pi, pi]
    motion = SE2.compose(SE2.inverse(gt.poses[:, :-1]), gt.poses[:, 1:])
    t, yaw = SE2.translation(motion), SO2.angle(SE2.rotation(motion))
    assert t.min() >= 0 and t.max() <= 1 and abs(t.mean() - 0.5) < 0.02
    assert yaw.max() > 3.0 and abs(yaw.mean()) < 0.1
    sigma_t, sigma_r = ds.odometry_sigma[..., 0], ds.odometry_sigma[..., 1]
    np.testing.assert_allclose(sigma_t, 0.01 * np.linalg.norm(t, axis=-1), rtol=1e-9)
    np.testing.assert_allclose(sigma_r, np.deg2rad(1) * np.abs(yaw) / (np.pi / 2), rtol=1e-9)
    residual = SE2.minus(motion, ds.odometry)
    assert_standard_normal(residual[..., :2] / sigma_t[..., None])
    assert_standard_normal(residual[..., 2:] / sigma_r[..., None])
    assert np.abs(SO2.angle(SE2.rotation(gt.T_BS))).max() <= np.deg2rad(30)


def test_planar_sensors_see_the_truth_through_their_noise(planar) -> None:
    from swarmcal.lie import SE2

    ds, gt = planar, planar.groundtruth
    t, o, g = ds.meas_t, ds.meas_observer, ds.meas_target
    p = SE2.act(SE2.inverse(SE2.compose(gt.poses[o, t], gt.T_BS[o])), SE2.act(gt.poses[g, t], gt.t_BM[g]))
    z = spherical(p)
    assert ds.meas_z.shape == (len(t), 2) and np.all(np.abs(z[:, 1]) < SimConfig().fov_azimuth)
    residual = ds.meas_z - z
    residual[:, 1] = wrap_angle(residual[:, 1])
    inlier = ~(np.column_stack([t, o, g])[:, None] == gt.outliers[None]).all(-1).any(1)
    assert (~inlier).sum() == round(0.05 * len(t))
    assert_standard_normal(residual[inlier] / ds.meas_sigma[inlier])
    bearing = ds.observations["bearing"]
    assert bearing.z.shape == (len(bearing), 1) and bearing.sigma.shape == (len(bearing), 1)
    relative = ds.observations["relative_pose"]
    assert relative.z.shape == (len(relative), 3, 3) and relative.sigma.shape == (len(relative), 3)
    ranges = ds.observations["range"]
    antenna = SE2.act(gt.poses, gt.tags[:, None, :2])
    true = np.linalg.norm(antenna[ranges.observer, ranges.t] - antenna[ranges.target, ranges.t], axis=-1)
    excess = ranges.z[:, 0] - true - gt.tags[ranges.observer, 2] - gt.tags[ranges.target, 2]
    line_of_sight = excess < 0.3
    assert abs(np.mean(~line_of_sight) - 0.05) < 0.02
    assert_standard_normal(excess[line_of_sight, None] / 0.1, tol=0.1)


def test_planar_config_is_checked() -> None:
    with pytest.raises(ValueError, match="dim must be 2 or 3"):
        SimConfig(dim=1)
