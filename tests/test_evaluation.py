"""Tests of swarmcal.evaluation against hand-computed RMSE ATE / ARE."""

from __future__ import annotations

import numpy as np
import pytest

from swarmcal.evaluation import evaluate, rotation_rmse_deg, translation_rmse
from swarmcal.io import Estimate, GroundTruth
from swarmcal.lie import SE3, SO3
from swarmcal.sim import SimConfig, simulate


def rot(axis: int, deg: float) -> np.ndarray:
    phi = np.zeros(3)
    phi[axis] = np.deg2rad(deg)
    return SO3.exp(phi)


def pose(R: np.ndarray, t) -> np.ndarray:
    return SE3.from_rotation_translation(R, np.asarray(t, dtype=float))


@pytest.fixture
def truth() -> GroundTruth:
    rng = np.random.default_rng(0)
    return GroundTruth(poses=SE3.random(rng, (2, 2)), T_BS=SE3.random(rng, 2), t_BM=rng.standard_normal((2, 3)))


def estimate_of(gt: GroundTruth) -> Estimate:
    return Estimate(["a", "b"], gt.poses.copy(), gt.T_BS.copy(), gt.t_BM.copy())


def test_perfect_estimate_has_zero_error(truth) -> None:
    errors = evaluate(estimate_of(truth), truth)
    assert set(errors) == {"T_WB_ate_m", "T_WB_are_deg", "T_BS_ate_m", "T_BS_are_deg", "t_BM_ate_m"}
    np.testing.assert_allclose(list(errors.values()), 0.0, atol=1e-6)


def test_hand_computed_errors(truth) -> None:
    est = estimate_of(truth)
    # T_WB, 2 robots x 2 steps: one translation error of (3, 4, 0) -> RMSE sqrt(25 / 4) = 2.5 m;
    # rotation errors 90 deg (right), 90 deg (left, same angle), 180 deg, 0 -> sqrt((90² + 90² + 180²) / 4).
    est.poses[0, 0] = pose(SE3.rotation(truth.poses[0, 0]) @ rot(2, 90), SE3.translation(truth.poses[0, 0]) + [3, 4, 0])
    est.poses[0, 1] = pose(rot(1, 90) @ SE3.rotation(truth.poses[0, 1]), SE3.translation(truth.poses[0, 1]))
    est.poses[1, 0] = pose(SE3.rotation(truth.poses[1, 0]) @ rot(0, 180), SE3.translation(truth.poses[1, 0]))
    # T_BS: (0, 0, 2) m and 30 deg on robot 0 -> sqrt(4 / 2) m, sqrt(30² / 2) deg;
    # robot 1 rotated by 270 deg about x, i.e. 90 deg the other way.
    est.T_BS[0] = pose(SE3.rotation(truth.T_BS[0]) @ rot(2, 30), SE3.translation(truth.T_BS[0]) + [0, 0, 2])
    est.T_BS[1] = pose(SE3.rotation(truth.T_BS[1]) @ rot(0, 270), SE3.translation(truth.T_BS[1]))
    # t_BM: errors of norm 1 and sqrt(8) -> sqrt(9 / 2) m.
    est.t_BM += [[1, 0, 0], [0, 2, -2]]
    errors = evaluate(est, truth)
    np.testing.assert_allclose(errors["T_WB_ate_m"], 2.5, rtol=1e-12)
    np.testing.assert_allclose(errors["T_WB_are_deg"], np.sqrt((90**2 + 90**2 + 180**2) / 4), rtol=1e-9)
    np.testing.assert_allclose(errors["T_BS_ate_m"], np.sqrt(2), rtol=1e-12)
    np.testing.assert_allclose(errors["T_BS_are_deg"], np.sqrt((30**2 + 90**2) / 2), rtol=1e-9)
    np.testing.assert_allclose(errors["t_BM_ate_m"], np.sqrt(4.5), rtol=1e-12)


def test_rotation_error_is_the_angle_in_0_180() -> None:
    R_gt = SO3.exp(np.array([[0.3, -0.2, 0.1]] * 5))
    degs = np.array([1e-6, 10.0, 179.9, 180.0, 190.0])
    R_est = R_gt @ SO3.exp(np.array([0.0, 0.6, 0.8]) * np.deg2rad(degs)[:, None])
    for k, expected in enumerate([1e-6, 10.0, 179.9, 180.0, 170.0]):
        np.testing.assert_allclose(rotation_rmse_deg(R_est[k], R_gt[k]), expected, rtol=1e-7)


def test_translation_rmse_over_all_leading_axes() -> None:
    err = np.zeros((2, 3, 3))
    err[1, 2] = [0, 0, 6]
    assert translation_rmse(err, np.zeros_like(err)) == pytest.approx(np.sqrt(36 / 6))


def test_shape_mismatch_is_rejected(truth) -> None:
    est = estimate_of(truth)
    est.poses = est.poses[:, :1]
    with pytest.raises(ValueError, match="poses"):
        evaluate(est, truth)


def test_initial_guess_errors_match_the_prior_sigmas() -> None:
    """With no motion, the initial errors are the prior / calibration noise: RMSE = sqrt(3) sigma."""
    c = SimConfig(robots=1000, steps=0, observations_per_step=0)
    ds = simulate(c)
    errors = evaluate(ds.initial_guess(), ds.groundtruth)
    expected = np.sqrt(3) * np.array([c.prior_sigma_t, np.rad2deg(c.prior_sigma_r), c.calib_sensor_sigma_t,
                                      np.rad2deg(c.calib_sensor_sigma_r), c.calib_marker_sigma_t])
    np.testing.assert_allclose([errors[k] for k in ("T_WB_ate_m", "T_WB_are_deg", "T_BS_ate_m", "T_BS_are_deg",
                                                   "t_BM_ate_m")], expected, rtol=0.04)


def test_planar_errors_are_the_headings() -> None:
    """2D: translation errors in the plane, rotation errors the heading differences (wrapped)."""
    from swarmcal.lie import SE2

    gt = GroundTruth(poses=SE2.from_xytheta([[[0, 0, 3.0], [1, 1, 0.0]]]), T_BS=SE2.from_xytheta([[0, 0, 0.5]]),
                     t_BM=np.zeros((1, 2)))
    est = Estimate(["a"], SE2.from_xytheta([[[3, 4, -3.0], [1, 1, 0.0]]]), SE2.from_xytheta([[0, 2, 0.2]]),
                   np.array([[1.0, 0.0]]))
    errors = evaluate(est, gt)
    np.testing.assert_allclose(errors["T_WB_ate_m"], np.sqrt(25 / 2), rtol=1e-12)
    np.testing.assert_allclose(errors["T_WB_are_deg"], np.rad2deg(2 * np.pi - 6.0) / np.sqrt(2), rtol=1e-9)
    np.testing.assert_allclose([errors["T_BS_ate_m"], errors["T_BS_are_deg"], errors["t_BM_ate_m"]],
                               [2.0, np.rad2deg(0.3), 1.0], rtol=1e-9)
