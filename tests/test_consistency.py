"""Consistency statistics (swarmcal.consistency), covariance.csv (spec 1.1) and the written covariances
of a small simulated team against their chi-square bounds."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
from scipy.stats import chi2

from swarmcal.consistency import QUANTITIES, consistency, evaluate_consistency, se3_error, spec_covariance
from swarmcal.io import DatasetError, read_estimate, write_dataset, write_estimate
from swarmcal.lie import SE3
from swarmcal.sim import SimConfig, simulate
from swarmcal.team import SolverConfig, solve


@pytest.fixture(scope="module")
def team_run():
    """A 6-robot, 12-step team solved with the defaults (Perturb-and-MAP covariances) and with the
    plain beliefs."""
    ds = simulate(SimConfig(robots=6, steps=12, seed=3))
    return ds, {m: solve(ds, SolverConfig(seed=3, covariance=m)) for m in ("pam", "beliefs")}


def test_statistics_of_gaussian_samples_match_their_covariance():
    """Errors drawn from the covariance: mean z^2 and ANEES within their 95% bounds, ~0.27% beyond 3 sigma;
    twice the error: far outside."""
    rng = np.random.default_rng(0)
    A = rng.normal(size=(4000, 3, 3))
    C = A @ np.swapaxes(A, 1, 2) + 0.1 * np.eye(3)
    e = (np.linalg.cholesky(C) @ rng.standard_normal((4000, 3, 1)))[..., 0]
    c = consistency(e, C)
    assert c.anees_bounds[0] < c.anees < c.anees_bounds[1]
    assert c.mean_z2_bounds[0] < c.mean_z2 < c.mean_z2_bounds[1]
    assert c.beyond_3sigma < 0.01 and c.full
    np.testing.assert_allclose(c.anees_bounds, chi2.ppf([0.025, 0.975], 4000 * 3) / 4000)
    assert consistency(2 * e, C).anees > 3.5
    diagonal = consistency(e, sigma=np.sqrt(np.diagonal(C, axis1=1, axis2=2)))
    assert diagonal.mean_z2 == pytest.approx(c.mean_z2) and not diagonal.full


def test_spec_covariance_maps_the_right_perturbation_to_world_translation():
    """A pose perturbed on the right by tau ~ N(0, P): t_gt - t_est has covariance R P_tt R^T (to first order)."""
    rng = np.random.default_rng(1)
    X = SE3.random(rng, ())
    P = np.diag([1e-6, 4e-6, 9e-6, 1e-6, 1e-6, 1e-6])
    tau = rng.standard_normal((20000, 6)) * np.sqrt(np.diag(P))
    e = se3_error(np.broadcast_to(X, (20000, 4, 4)), SE3.plus(np.broadcast_to(X, (20000, 4, 4)), tau))
    np.testing.assert_allclose(np.cov(e.T), spec_covariance(X, P), atol=3e-7)


def test_small_team_z2_within_chi_square_bounds(team_run):
    """The default covariances of a small team: every quantity's ANEES and mean z^2 within their two-sided
    95% chi-square bounds (the bounds are for independent samples; these seeds pass)."""
    ds, runs = team_run
    stats = evaluate_consistency(runs["pam"].estimate, ds.groundtruth)
    assert set(stats) == set(QUANTITIES)
    for name, c in stats.items():
        assert c.anees_bounds[0] <= c.anees <= c.anees_bounds[1], (name, c.anees, c.anees_bounds)
        assert c.mean_z2_bounds[0] <= c.mean_z2 <= c.mean_z2_bounds[1], (name, c.mean_z2)
        assert c.full
    assert runs["pam"].stats["covariance"]["method"] == "pam"


@pytest.mark.parametrize("output", ["smoothed", "lagged", "filter"])
def test_windowed_team_covariances_are_the_estimators_own(output):
    """With a window of 6 steps the default covariances are the window lanes' (:class:`~swarmcal.marginals.
    WindowLanes`), the windowed estimator's own error covariance: every quantity's mean z^2 within the
    must-show range [0.7, 1.5] (measured 0.73-1.29 over the three outputs; plain Perturb-and-MAP of the
    window's graph, whose marginal factors double count the other robots' messages, gave T_WB translation
    2.9-3.2 at N=16, ``docs/results.md``), the calibration's also within their 95% chi-square bounds."""
    ds = simulate(SimConfig(robots=6, steps=24, seed=3))
    run = solve(ds, SolverConfig(seed=3, window=6, output=output))
    assert run.stats["covariance"]["lanes"] == "window"
    for name, c in evaluate_consistency(run.estimate, ds.groundtruth).items():
        assert 0.7 <= c.mean_z2 <= 1.5, (name, c.mean_z2)
        if name in ("T_BS", "t_BM"):
            assert c.mean_z2_bounds[0] <= c.mean_z2 <= c.mean_z2_bounds[1], (name, c.mean_z2)


def test_a_limited_communication_range_keeps_the_covariances_honest():
    """Robots 3 m apart or more exchange nothing (the last message that crossed stands): Perturb-and-MAP
    takes the factors across links that are down as each side holds them, not as the union graph's, and
    the local marginals stay positive definite. Measured on this 6-robot team: T_WB translation mean z^2
    ``pam`` 1.76 and ``local`` 1.76, the beliefs 2.61 (with the in-process links that still leaked the
    other robot's value into a new factor: ``pam`` 4.71 when it took every factor as the union graph's)."""
    ds = simulate(SimConfig(robots=6, steps=30, seed=7))
    for method, most in (("pam", 2.0), ("local", 2.0)):
        est = solve(ds, SolverConfig(seed=7, comm_range=3.0, covariance=method)).estimate
        assert (np.linalg.eigvalsh(est.pose_cov) > 0).all(), method
        assert evaluate_consistency(est, ds.groundtruth)["T_WB translation"].mean_z2 < most, method


def test_covariance_csv_round_trip(team_run, tmp_path: Path):
    """covariance.csv holds the full blocks; sigma columns are their diagonals; reading gives them back
    to rounding."""
    ds, runs = team_run
    est = runs["pam"].estimate
    write_dataset(ds, tmp_path / "ds")
    write_estimate(est, tmp_path / "est")
    back = read_estimate(tmp_path / "est", ds)
    for attr in ("pose_cov", "bs_cov", "bm_cov"):
        np.testing.assert_allclose(getattr(back, attr), getattr(est, attr), rtol=1e-15, atol=0)
    np.testing.assert_allclose(back.pose_sigma, np.sqrt(np.diagonal(est.pose_cov, axis1=-2, axis2=-1)), rtol=1e-15)
    lines = (tmp_path / "est" / "covariance.csv").read_text().splitlines()
    assert lines[0] == "robot,t,block," + ",".join(f"v{k}" for k in range(21))
    N, T1 = est.poses.shape[:2]
    assert len(lines) == 1 + N * T1 + 2 * N
    bm = [line.split(",") for line in lines if ",t_BM," in line]
    assert all(row[1] == "" and all(v == "" for v in row[9:]) for row in bm)
    beliefs = runs["beliefs"].estimate
    write_estimate(beliefs, tmp_path / "est")
    assert (tmp_path / "est" / "covariance.csv").exists()


@pytest.mark.parametrize("change, message", [
    (lambda rows: rows[1].__setitem__(3, "-1.0"), "not positive semi-definite"),
    (lambda rows: rows[1].__setitem__(3, repr(float(rows[1][3]) * 1.001)), "expected the sigma column squared"),
    (lambda rows: rows[1].__setitem__(2, "T_XX"), "column 'block' is 'T_XX'"),
    (lambda rows: rows.pop(1), "missing T_WB block"),
    (lambda rows: rows.append(list(rows[1])), "duplicate T_WB block"),
    (lambda rows: rows[-1].__setitem__(23, "1.0"), "expected empty for a 3x3 block"),
])
def test_covariance_csv_is_validated(team_run, tmp_path: Path, change, message):
    """The spec's checks on covariance.csv, each with the file and line."""
    ds, runs = team_run
    write_estimate(runs["pam"].estimate, tmp_path / "est")
    path = tmp_path / "est" / "covariance.csv"
    rows = [line.split(",") for line in path.read_text().splitlines()]
    change(rows)
    path.write_text("".join(",".join(r) + "\n" for r in rows))
    with pytest.raises(DatasetError, match=message):
        read_estimate(tmp_path / "est", ds)


def _empirical(e: np.ndarray) -> np.ndarray:
    return e.T @ e / len(e)


def test_ros_pose_covariance_is_the_position_and_fixed_axis_rotation_covariance():
    """ROS's PoseWithCovariance order (x, y, z, rotation about the parent's X, Y, Z): poses drawn as
    ``X Exp(tau)``, ``tau ~ N(0, P)`` in the body tangent, far from the origin; the covariance of
    ``(t - t_bar, Log(R R_bar^T))`` (position error, rotation about the world axes) is
    ``se3_covariance_ros`` of the spec block, to the Monte-Carlo error (atol 2% of the largest
    variance, about 4 sampling sigmas at 1e5 draws). The SE(3) adjoint (the left tangent, whose
    translation is not the position error) is not: it is off by ``[t]x`` of the rotation."""
    from swarmcal.lie import SO3
    from swarmcal.ros.write import se3_covariance_ros

    rng = np.random.default_rng(7)
    X = SE3.exp(np.concatenate([[4.0, -3.0, 2.0], rng.normal(size=3)]))
    A = rng.normal(size=(6, 6))
    P = 1e-5 * (A @ A.T + 0.5 * np.eye(6))
    n = 100_000
    tau = (np.linalg.cholesky(P) @ rng.standard_normal((n, 6, 1)))[..., 0]
    T = SE3.plus(np.broadcast_to(X, (n, 4, 4)), tau)
    e = np.concatenate([SE3.translation(T) - SE3.translation(X),
                        SO3.log(SE3.rotation(T) @ SE3.rotation(X).T)], axis=1)
    C = se3_covariance_ros(X, spec_covariance(X, P))
    np.testing.assert_allclose(_empirical(e), C, atol=0.02 * np.abs(C).max())
    Ad = SE3.adjoint(X)
    assert np.abs(_empirical(e) - Ad @ P @ Ad.T).max() > 0.5 * np.abs(C).max()


def test_ros_planar_pose_covariance_by_monte_carlo():
    """The same for SE(2) right-tangent covariances (x, y in the body frame, heading): position and
    heading errors in the world frame on ROS's x, y and rotation-about-Z rows."""
    from swarmcal.lie import SE2, wrap_angle
    from swarmcal.ros.write import planar_covariance_ros

    rng = np.random.default_rng(8)
    pose = np.array([3.0, -2.0, 2.1])
    A = rng.normal(size=(3, 3))
    P = 1e-4 * (A @ A.T + 0.5 * np.eye(3))
    n = 100_000
    tau = (np.linalg.cholesky(P) @ rng.standard_normal((n, 3, 1)))[..., 0]
    xy = SE2.as_xytheta(SE2.plus(np.broadcast_to(SE2.from_xytheta(pose), (n, 3, 3)), tau))
    e = np.column_stack([xy[:, :2] - pose[:2], wrap_angle(xy[:, 2] - pose[2])])
    C = planar_covariance_ros(pose, P)
    rows = [0, 1, 5]
    np.testing.assert_allclose(_empirical(e), C[np.ix_(rows, rows)], atol=0.02 * np.abs(C).max())
    assert not C[[2, 3, 4]].any() and not C[:, [2, 3, 4]].any()


def test_ros_pose_messages_carry_the_full_covariance_csv_blocks(team_run, tmp_path: Path):
    """The written estimate's covariance.csv blocks, converted, are what estimate.mcap's
    PoseWithCovarianceStamped messages carry (full 6x6, correlations included)."""
    pytest.importorskip("rosbags")
    from rosbags.highlevel import AnyReader

    from swarmcal.ros.write import estimate_trajectories, se3_covariance_ros, write_ros_estimate

    ds, runs = team_run
    write_dataset(ds, tmp_path / "ds")
    write_estimate(runs["pam"].estimate, tmp_path / "est")
    est = read_estimate(tmp_path / "est", ds)             # the blocks as covariance.csv holds them
    write_ros_estimate(tmp_path / "est", estimate_trajectories(est))
    with AnyReader([tmp_path / "est" / "estimate.mcap"]) as reader:
        got = {}
        for c, _, raw in reader.messages():
            if c.topic.endswith("/pose"):
                got.setdefault(c.topic.split("/")[1], []).append(
                    reader.deserialize(raw, c.msgtype).pose.covariance.reshape(6, 6))
    for i, r in enumerate(est.robots):
        want = se3_covariance_ros(est.poses[i], est.pose_cov[i])
        np.testing.assert_allclose(np.array(got[r]), want, rtol=1e-12, atol=1e-18)
        assert np.abs(want[:, :3, 3:]).max() > 0   # translation-rotation correlations are kept


def test_gathered_robot_estimates_keep_their_covariance_blocks(team_run):
    """A swarm gathers its robots' estimates: the full blocks (what the ROS output converts) come along."""
    from dataclasses import replace

    from swarmcal.deploy.node import gather

    ds, runs = team_run
    est = runs["pam"].estimate
    parts = [replace(est, robots=[r], poses=est.poses[i:i + 1], T_BS=est.T_BS[i:i + 1], t_BM=est.t_BM[i:i + 1],
                     pose_sigma=est.pose_sigma[i:i + 1], bs_sigma=est.bs_sigma[i:i + 1], bm_sigma=est.bm_sigma[i:i + 1],
                     pose_cov=est.pose_cov[i:i + 1], bs_cov=est.bs_cov[i:i + 1], bm_cov=est.bm_cov[i:i + 1])
             for i, r in enumerate(est.robots)]
    back = gather(parts[::-1], ds)
    for attr in ("pose_cov", "bs_cov", "bm_cov"):
        np.testing.assert_array_equal(getattr(back, attr), getattr(est, attr))
