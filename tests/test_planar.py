"""Tests for swarmcal.mrclam: the 2D MR.CLAM team model and its sliding-window GBP solve.

Most tests use a small synthetic log with exact measurements (so any error is the solver's
or the model's); the last ones run a slice of the real dataset 6 and are skipped without it.
"""

from __future__ import annotations

import json
import importlib.metadata
import importlib.util
import math
from dataclasses import replace
from types import SimpleNamespace

import numpy as np
import pytest

from swarmcal.lie import SE2, SE3, wrap_angle
from swarmcal.mrclam.reader import GroundTruth, Landmarks, Measurements, MrclamLog, Odometry, RobotLog, read_mrclam
from swarmcal.mrclam.config import CALIBRATION_NOISE, FITTED_SIGMA_CEILING, PAPER_RANGE_BEARING_SIGMA, PlanarConfig
from swarmcal.mrclam.problem import Detections, PlanarProblem, calibration_guess, fit_pose_2d, landmark_start, motion_between, odometry_at, prepare, shift_to_step
from swarmcal.mrclam.noise import NoiseModel, correlation_time, fit_noise, odometry_heading_sigma
from swarmcal.mrclam.team import PlanarTeam
from swarmcal.mrclam.solve import batch_reference, solve_mrclam
from swarmcal.mrclam.table2 import table2_summary
from swarmcal.mrclam.output import write_mrclam_estimate
from swarmcal.team.graph import TeamGraph

from conftest import MRCLAM as DATA  # noqa: E402
DATASET6 = DATA / "MRCLAM_Dataset6"
DATASET3 = DATA / "MRCLAM_Dataset3"
T0 = 1248444187.0


# ----------------------------------------------------------------------------- synthetic log
def _pose_at(odom: Odometry, start: np.ndarray, times: np.ndarray) -> np.ndarray:
    """Exact unicycle poses (x, y, theta) at ``times`` from ``start`` at ``odom.t[0]``."""
    rel = motion_between(odom, np.full(len(times), odom.t[0]), times)
    c, s = math.cos(start[2]), math.sin(start[2])
    return np.stack([start[0] + c * rel[:, 0] - s * rel[:, 1], start[1] + s * rel[:, 0] + c * rel[:, 1],
                     wrap_angle(start[2] + rel[:, 2])], axis=-1)


def _observe(pose: np.ndarray, points: np.ndarray) -> np.ndarray:
    """(range, bearing) of ``points (n, 2)`` from ``pose (3,)`` (sensor = base)."""
    d = points - pose[:2]
    return np.stack([np.linalg.norm(d, axis=-1), wrap_angle(np.arctan2(d[:, 1], d[:, 0]) - pose[2])], axis=-1)


def synthetic_log(duration: float = 40.0, n_robots: int = 3, seed: int = 0, fov: float = 0.6,
                  max_range: float = 6.0) -> MrclamLog:
    """Robots driving unicycle arcs among 15 landmarks, with exact detections every 0.25 s."""
    rng = np.random.default_rng(seed)
    ang = np.linspace(0, 2 * np.pi, 15, endpoint=False)
    lm_pos = np.stack([5.0 * np.cos(ang), 3.0 * np.sin(ang)], axis=-1)
    landmarks = Landmarks(subject=np.arange(6, 21), position=lm_pos, std=np.full((15, 2), 1e-4))
    starts = np.array([[-1.0, -0.5, 0.3], [1.0, 0.5, 2.5], [0.0, 1.0, -1.5], [0.5, -1.0, 1.0], [-0.5, 0.0, 0.0]])
    odoms = {}
    for k in range(1, n_robots + 1):
        t = T0 + 0.3 * k + np.arange(0.0, duration + 2.0, 0.1)
        v = np.full(len(t), 0.07)
        w = np.repeat(rng.uniform(-0.5, 0.5, len(t) // 30 + 1), 30)[: len(t)]
        odoms[k] = Odometry(t=t, v=v, w=w)
    tm = T0 + 1.0 + np.arange(0.0, duration, 0.25)
    tg = T0 + np.arange(0.0, duration + 3.0, 0.02)
    robots = {}
    for k in range(1, n_robots + 1):
        odom = odoms[k]
        det_t, det_s, det_z = [], [], []
        pose_m = _pose_at(odom, starts[k - 1], tm)
        for j, tj in enumerate(tm):
            others = [o for o in range(1, n_robots + 1) if o != k]
            pts = np.concatenate([lm_pos] + [_pose_at(odoms[o], starts[o - 1], np.array([tj]))[:, :2] for o in others])
            subj = np.concatenate([landmarks.subject, others])
            z = _observe(pose_m[j], pts)
            vis = (np.abs(z[:, 1]) < fov) & (z[:, 0] < max_range) & (z[:, 0] > 0.3)
            det_t += [tj] * int(vis.sum())
            det_s += list(subj[vis])
            det_z += list(z[vis])
        det_z = np.array(det_z).reshape(-1, 2)
        gt = _pose_at(odom, starts[k - 1], np.clip(tg, odom.t[0], None))
        robots[k] = RobotLog(odometry=odom,
                             measurements=Measurements(t=np.array(det_t), subject=np.array(det_s, dtype=np.int64),
                                                       range=det_z[:, 0], bearing=det_z[:, 1]),
                             groundtruth=GroundTruth(t=tg, x=gt[:, 0], y=gt[:, 1], theta=gt[:, 2]))
    barcodes = {100 + s: s for s in range(1, 21)}
    return MrclamLog(name="synthetic", barcodes=barcodes, landmarks=landmarks, robots=robots)


def _fast(**kw) -> PlanarConfig:
    base = dict(noise="paper", window=10, iters_per_step=10, dropout_internal=0.0, dropout_external=0.0, final_iters=0)
    base.update(kw)
    return PlanarConfig(**base)


# ----------------------------------------------------------------------------- time shift
def test_shift_to_step_is_exact_for_known_motion():
    """A detection 0.9 s after the step, moved to the step time, equals the detection at the step
    time (exact arcs; the calibration used for the conjugation is the true one)."""
    odom = Odometry(t=T0 + np.arange(0.0, 3.0, 0.01), v=np.full(300, 0.08), w=np.full(300, 0.57))
    start = np.array([0.2, -0.3, 0.4])
    T_BS = np.array([0.05, -0.03, 0.15])
    landmark = np.array([[3.0, 1.0]])
    t_k, t_m = T0 + 0.5, T0 + 1.4

    def detect(t):
        pose = _pose_at(odom, start, np.array([t]))[0]
        c, s = math.cos(pose[2]), math.sin(pose[2])
        sensor = np.array([pose[0] + c * T_BS[0] - s * T_BS[1], pose[1] + s * T_BS[0] + c * T_BS[1],
                           pose[2] + T_BS[2]])
        return _observe(sensor, landmark)

    z_m, z_k = detect(t_m), detect(t_k)
    delta = motion_between(odom, np.array([t_k]), np.array([t_m]))
    np.testing.assert_allclose(delta[0, 2], 0.57 * 0.9, atol=1e-6)  # epoch-time rounding
    shifted = shift_to_step(z_m, delta, T_BS[None])
    np.testing.assert_allclose(shifted, z_k, atol=1e-6)
    assert abs(wrap_angle(z_m[0, 1] - z_k[0, 1])) > np.deg2rad(20)   # what the shift removes
    # with the identity as the calibration guess the error is first order in the calibration error
    approx = shift_to_step(z_m, delta, np.zeros((1, 3)))
    assert abs(approx[0, 0] - z_k[0, 0]) < 0.03 and abs(wrap_angle(approx[0, 1] - z_k[0, 1])) < np.deg2rad(1.0)


def test_prepared_detections_are_at_the_step_time():
    """Landmark detections are attached to the step at or before them and shifted there; robot
    detections are corrected for the target's motion when added to the graph."""
    log = synthetic_log(duration=12.0)
    cfg = _fast(window=None)
    p = prepare(log, cfg)
    d = p.detections
    assert ((d.time >= p.times[d.step]) & (d.time < p.times[d.step] + cfg.subsample)).all()
    lm = ~d.is_robot
    truth = p.groundtruth
    for j in np.flatnonzero(lm)[::7]:
        z = _observe(truth[d.observer[j], d.step[j]], p.landmark_positions[d.target[j]][None])[0]
        assert abs(d.z[j, 0] - z[0]) < 2e-3 and abs(wrap_angle(d.z[j, 1] - z[1])) < 2e-3
    team = PlanarTeam(p, cfg, NoiseModel.paper(len(p.robots)), initial=truth)
    for k in range(len(p.times) - 1):
        team.add_step(k)
    b = team.graph.batches["range_bearing"]
    obs_k = team.graph.stores["T_WS"].values[b.edges[0].var[: b.n]]
    tgt = team.graph.stores["t_WM"].values[b.edges[1].var[: b.n]]
    c, s = obs_k[:, 0, 0], obs_k[:, 1, 0]
    dxy = tgt - obs_k[:, :2, 2]
    exact = np.stack([np.hypot(*dxy.T), wrap_angle(np.arctan2(dxy[:, 1], dxy[:, 0]) - np.arctan2(s, c))], axis=-1)
    err = b.meas[: b.n] - exact
    assert b.n > 20
    assert np.abs(err[:, 0]).max() < 3e-3 and np.abs(wrap_angle(err[:, 1])).max() < 3e-3
    unshifted = prepare(log, replace(cfg, shift_target=False))
    assert unshifted.detections.z.shape == d.z.shape


# ----------------------------------------------------------------------------- fitted noise
def _residual_problem(errors: np.ndarray) -> tuple[PlanarProblem, object]:
    """One static robot at the origin seeing ``L`` landmarks 3 m away once per step, with
    (range, bearing) errors ``errors (K, L, 2)``; and a result-like object at the truth."""
    from types import SimpleNamespace

    K, L = errors.shape[:2]
    angle = np.arange(L) * 2.0 * math.pi / L
    z = np.stack([3.0 - errors[..., 0], angle - errors[..., 1]], axis=-1).reshape(K * L, 2)  # residual = errors
    det = Detections(step=np.repeat(np.arange(K), L), time=np.repeat(np.arange(K, dtype=float), L),
                     observer=np.zeros(K * L, dtype=np.int64), is_robot=np.zeros(K * L, dtype=bool),
                     target=np.tile(np.arange(L), K), z=z, z_raw=z, delta_target=np.zeros((K * L, 3)))
    problem = PlanarProblem(name="r", robots=[1], times=np.arange(K, dtype=float), odometry=np.zeros((1, K - 1, 3)),
                            commands=[], groundtruth=np.zeros((1, K, 3)), landmark_subjects=np.arange(6, 6 + L),
                            landmark_positions=3.0 * np.column_stack([np.cos(angle), np.sin(angle)]),
                            landmark_std=np.full((L, 2), 1e-4),
                            T_BS0=np.zeros((1, 3)), t_BM0=np.zeros((1, 2)), start=np.zeros((1, 3)),
                            start_sigma=np.ones((1, 2)), start_source=["groundtruth"], detections=det, skipped={})
    return problem, SimpleNamespace(poses_lagged=np.zeros((1, K, 3)), T_BS=np.zeros((1, 3)))


def _ar1(white: np.ndarray, rho: float) -> np.ndarray:
    """AR(1) series along axis 0 with ``white``'s innovations and stationary variance."""
    out = np.zeros_like(white)
    for k in range(1, len(white)):
        out[k] = rho * out[k - 1] + white[k] * math.sqrt(1 - rho * rho)
    return out


def test_correlation_time_and_fitted_sigma():
    rng = np.random.default_rng(0)
    K = 10000
    white = rng.normal(size=(K, 2, 2)) * [0.1, 0.01]
    p, res = _residual_problem(white)
    tau = correlation_time(p, res)
    assert np.all(np.abs(tau - 1.0) < 0.1)
    noise = fit_noise(p, res)
    np.testing.assert_allclose(noise.range_bearing[0], [0.1, 0.01], rtol=0.05)
    p, res = _residual_problem(_ar1(white, 0.8))     # AR(1): tau = (1 + rho) / (1 - rho) = 9
    tau = correlation_time(p, res)
    np.testing.assert_allclose(tau, 9.0, rtol=0.15)
    noise = fit_noise(p, res, tau=tau)
    np.testing.assert_allclose(noise.range_bearing[0], np.minimum([0.3, 0.03], FITTED_SIGMA_CEILING), rtol=0.1)


def test_the_fit_leaves_out_the_bearing_error_a_heading_error_explains():
    """A slowly varying heading error of the poses the residuals are taken at (an AR(1) of 3 deg,
    the same for every landmark of a step) is the estimate's, not the sensor's: the fitted bearing
    sigma and correlation time are the white sensor error's; the range is unaffected."""
    rng = np.random.default_rng(1)
    K = 10000
    white = rng.normal(size=(K, 3, 2)) * [0.1, 0.01]
    heading = _ar1(rng.normal(size=K) * math.radians(3.0), 0.9)
    p, res = _residual_problem(white + np.stack([np.zeros((K, 3)), np.repeat(heading[:, None], 3, 1)], axis=-1))
    tau = correlation_time(p, res)
    assert np.all(np.abs(tau - 1.0) < 0.1)
    np.testing.assert_allclose(fit_noise(p, res, tau=tau).range_bearing[0], [0.1, 0.01], rtol=0.05)
    one, res1 = _residual_problem(white[:, :1])      # one landmark a step: no bearing to fit, the paper's
    assert fit_noise(one, res1).range_bearing[0, 1] == PAPER_RANGE_BEARING_SIGMA[1]


def test_the_odometry_heading_sigma_is_measured_against_the_bearings():
    """Odometry heading errors of 2 deg a step, three landmarks a step with 0.5 deg bearing noise,
    taken at poses whose heading errs slowly by 3 deg: the odometry's sigma comes out within 5%,
    also when the detections were taken at 0.3-0.7 of the step and moved to the step time with the
    odometry (each then carries that fraction of the step's odometry error); with bearings too
    poor to tell (10 deg) it is not measured."""
    from dataclasses import replace

    rng = np.random.default_rng(2)
    K = 6000
    odometry_error = rng.normal(size=K) * math.radians(2.0)
    for bearing_deg, at, expected in ((0.5, None, 2.0), (0.5, (0.3, 0.7), 2.0), (10.0, None, None)):
        white = rng.normal(size=(K, 3, 2)) * [0.05, math.radians(bearing_deg)]
        fraction = np.zeros(K) if at is None else rng.uniform(*at, size=K)
        white[..., 1] -= (fraction * odometry_error)[:, None]     # h - z of a shifted detection
        p, res = _residual_problem(white)
        odometry = np.zeros((1, K - 1, 3))
        odometry[0, :, 2] = odometry_error[:-1]        # the robot stands still: the odometry's increment is its error
        det = replace(p.detections, time=p.detections.time + np.repeat(fraction, 3))
        p = replace(p, odometry=odometry, detections=det)
        res.poses_lagged[0, :, 2] = _ar1(rng.normal(size=K) * math.radians(3.0), 0.9)
        sigma = odometry_heading_sigma(p, res)
        if expected is None:
            assert math.isnan(sigma)
        else:
            np.testing.assert_allclose(math.degrees(sigma), expected, rtol=0.05)


# ----------------------------------------------------------------------------- calibration guess
def test_uncalibrated_mode_perturbation_statistics():
    bs, bm = calibration_guess(4000, True, seed=3)
    st, sr = CALIBRATION_NOISE
    np.testing.assert_allclose(bs.std(0), [st, st, sr], rtol=0.05)
    np.testing.assert_allclose(bm.std(0), [st, st], rtol=0.05)
    assert np.abs(bs.mean(0) / np.array([st, st, sr])).max() < 0.06
    a, b = calibration_guess(5, True, seed=3)
    np.testing.assert_array_equal(a, calibration_guess(5, True, seed=3)[0])
    assert not np.allclose(a, calibration_guess(5, True, seed=4)[0])
    zero_bs, zero_bm = calibration_guess(5, False, seed=3)
    assert not zero_bs.any() and not zero_bm.any()
    log = synthetic_log(duration=5.0)
    p = prepare(log, _fast(calib_noise=True, seed=7))
    np.testing.assert_array_equal(p.T_BS0, calibration_guess(3, True, 7)[0])
    team = PlanarTeam(p, _fast(calib_noise=True, calibrate=False, seed=7), NoiseModel.paper(3))
    assert team.graph.stores["T_BS"].fixed[:3].all() and team.graph.batches["sensor_prior"].n == 0


# ----------------------------------------------------------------------------- anchoring and starts
def test_landmark_start_recovers_the_first_poses():
    log = synthetic_log(duration=20.0)
    p = prepare(log, _fast())
    start, sources = landmark_start(log, p.times, np.zeros((3, 3)))
    assert sources == ["landmarks"] * 3
    np.testing.assert_allclose(start[:, :2], p.groundtruth[:, 0, :2], atol=0.01)
    assert np.abs(wrap_angle(start[:, 2] - p.groundtruth[:, 0, 2])).max() < np.deg2rad(0.5)
    pose = np.array([1.0, -2.0, 0.7])
    local = np.random.default_rng(0).normal(size=(5, 2))
    c, s = math.cos(0.7), math.sin(0.7)
    world = local @ np.array([[c, s], [-s, c]]) + pose[:2]
    np.testing.assert_allclose(fit_pose_2d(local, world), pose, atol=1e-12)


def test_landmark_anchors_give_the_world_frame_without_ground_truth():
    """Started from the landmark fit (loose prior), the anchored solve recovers the true poses
    of exact data; each robot's landmark copies stay at the surveyed map."""
    log = synthetic_log(duration=20.0)
    res = solve_mrclam(log, _fast(start="landmarks"))
    assert res.stats["start_source"] == ["landmarks"] * 3
    assert res.metrics["T_WB_ate_m"] < 0.02 and res.metrics["T_WB_are_deg"] < 0.5
    assert res.metrics["dead_reckoning_T_WB_ate_m"] < 0.05       # exact odometry: only the start fit errs
    np.testing.assert_allclose(res.landmark_estimates, log.landmarks.position, atol=1e-3)


def test_unknown_landmarks_are_estimated():
    log = synthetic_log(duration=20.0)
    res = solve_mrclam(log, _fast(landmarks="unknown", window=None))
    seen = np.isfinite(res.landmark_estimates).all(1)
    assert seen.sum() >= 10
    assert np.abs(res.landmark_estimates[seen] - log.landmarks.position[seen]).max() < 0.05
    assert res.metrics["T_WB_ate_m"] < 0.03


def test_absent_robot_detections_are_skipped_and_counted():
    log = synthetic_log(duration=10.0)
    full = prepare(log, _fast(merge_detections=False))     # skips count raw detections
    n3 = int((full.detections.is_robot & (full.detections.target == 2)).sum())
    del log.robots[3]
    p = prepare(log, _fast())
    assert p.robots == [1, 2] and n3 > 0
    assert p.skipped["absent_robot"] == n3
    assert not (p.detections.is_robot & (p.detections.target > 1)).any()


# ----------------------------------------------------------------------------- sliding window
def test_sliding_window_is_bounded_and_accurate():
    log = synthetic_log(duration=30.0)
    res = solve_mrclam(log, _fast(window=8))
    K = len(res.times)
    assert K >= 28
    # 8 steps x 3 robots x (T_WB, T_WS, t_WM) + 3 T_BS + 3 t_BM + 45 landmark copies
    assert res.stats["variables_final"] == 8 * 3 * 3 + 6 + 45
    assert res.metrics["T_WB_ate_m"] < 0.02 and res.metrics["lagged_T_WB_ate_m"] < 0.02
    assert np.isfinite(res.poses).all() and np.isfinite(res.poses_lagged).all()
    assert np.abs(res.T_BS).max() < 0.02 and np.abs(res.t_BM).max() < 0.02


def test_joint_marginal_follows_the_batch_calibration():
    """Under calibration noise with a short window, each robot's dense marginal over (oldest pose,
    calibration) ends with the calibration of the centralised batch solve, several times closer
    than folding the leaving steps' messages into unary priors, with a lower fixed-lag error; its
    conditionals smooth the whole log to within millimetres of the batch solve."""
    log = synthetic_log(duration=30.0)
    cfg = _fast(window=3, calib_noise=True, seed=1, output="smoothed")
    joint = solve_mrclam(log, cfg)
    folded = solve_mrclam(log, replace(cfg, marginalisation="messages"))
    lm = batch_reference(log, cfg, initial=joint, noise=joint.noise)
    gap = {name: max(np.abs(r.T_BS - lm.T_BS).max(), np.abs(r.t_BM - lm.t_BM).max())
           for name, r in (("joint", joint), ("folded", folded))}
    assert gap["joint"] < 0.003 and gap["joint"] < 0.5 * gap["folded"]
    assert joint.metrics["lagged_T_WB_ate_m"] < folded.metrics["lagged_T_WB_ate_m"]
    # back-substituting the stored conditionals smooths the whole log to about the batch solution
    assert np.abs(joint.poses_smoothed[..., :2] - lm.poses[..., :2]).max() < 0.005
    assert joint.metrics["smoothed_T_WB_ate_m"] < min(joint.metrics["lagged_T_WB_ate_m"], 1.1 * lm.metrics["T_WB_ate_m"])
    assert folded.poses_smoothed is None and "smoothed_T_WB_ate_m" not in folded.metrics
    unsmoothed = solve_mrclam(log, replace(cfg, output="lagged"))
    assert unsmoothed.poses_smoothed is None
    np.testing.assert_array_equal(unsmoothed.poses_lagged, joint.poses_lagged)
    with pytest.raises(ValueError, match="marginalisation"):
        solve_mrclam(log, replace(cfg, marginalisation="fold"), steps=5)


def _biased_commands(log: MrclamLog, delay: float, turn_scale: float) -> MrclamLog:
    """``log`` with commands stamped ``delay`` s early that command ``1 / turn_scale`` of the true turning."""
    robots = {k: replace(r, odometry=Odometry(t=r.odometry.t - delay, v=r.odometry.v, w=r.odometry.w / turn_scale))
              for k, r in log.robots.items()}
    return replace(log, robots=robots)


def test_odometry_at_a_calibration_and_its_gradient():
    """``odometry_at(c)`` integrates the delayed, scaled commands; ``z(c + e) ~= z(c) Exp(G e)``."""
    odom = synthetic_log(duration=12.0).robots[1].odometry
    times = odom.t[0] + 0.5 + np.arange(10.0)
    c = np.array([0.2, math.log(0.9)])
    z, G = odometry_at(odom, times, c)
    moved = Odometry(t=odom.t + c[0], v=odom.v, w=odom.w * 0.9)
    np.testing.assert_allclose(z, motion_between(moved, times[:-1], times[1:]), atol=1e-12)
    for e in ([0.01, 0.0], [0.0, 0.01]):
        ze = odometry_at(odom, times, c + e)[0]
        np.testing.assert_allclose(SE2.minus(SE2.from_xytheta(ze), SE2.from_xytheta(z)), G @ np.array(e), atol=2e-4)


def test_odometry_calibration_recovers_delay_and_turn_scale():
    """Commands 0.2 s early and 18% too much turning: the odometry calibration finds both and
    the trajectory error falls to that of exact commands."""
    log = synthetic_log(duration=40.0)
    biased = _biased_commands(log, 0.2, 0.85)
    cfg = _fast(window=None, calibrate=False)
    exact = solve_mrclam(log, cfg).metrics["T_WB_ate_m"]
    plain = solve_mrclam(biased, cfg).metrics["T_WB_ate_m"]
    res = solve_mrclam(biased, replace(cfg, odometry_calibration=True))
    est = res.odometry_calibration
    np.testing.assert_allclose(est[:, 0], 0.2, atol=0.05)
    np.testing.assert_allclose(est[:, 1], 0.85, atol=0.05)  # about 1 sigma of a 40-step estimate
    assert res.metrics["T_WB_ate_m"] < 0.5 * plain and res.metrics["T_WB_ate_m"] < 2 * exact + 0.005
    # the centralised batch solve of the same factors re-linearises the odometry and agrees
    lm = batch_reference(biased, replace(cfg, odometry_calibration=True), initial=res, noise=res.noise)
    np.testing.assert_allclose(lm.odometry_calibration, [[0.2, 0.85]] * 3, atol=0.05)
    assert lm.metrics["T_WB_ate_m"] < 0.5 * plain
    assert np.isnan(solve_mrclam(log, replace(cfg, window=5)).odometry_calibration).all()


def test_iterations_continue_until_converged():
    """``iterate(n, most, tol)``: ``n`` at least, ``most`` at most, stopping at the first iteration that moves
    no pose by ``tol`` standard deviations; the solve records the count of every step."""
    log = synthetic_log(duration=10.0)
    cfg = _fast(window=4, iters_per_step=2, max_iters_per_step=60, converge_tol=1e-3)
    team = PlanarTeam(prepare(log, cfg), cfg, NoiseModel.paper(3))
    for k in range(5):
        team.add_step(k)
    assert team.iterate(2) == 2
    assert team.iterate(2, 7, 0.0) == 7
    assert team.iterate(2, 60, 1e9) == 3
    res = solve_mrclam(log, cfg)
    n = res.stats["iterations_per_step"]
    assert n.sum() == res.stats["iterations"] and n.min() >= 2 and n.max() <= 60
    assert n.max() > 2 and n.min() < 60


@pytest.mark.parametrize("group", [SE2, SE3])
def test_convergence_check_measures_the_move_in_standard_deviations(group):
    """The convergence check's ``max d^T Lambda d`` (translation to first order) agrees with the exact
    ``Group.minus``'s to a relative error below the size of the move (0.01 and 0.1 rad / m)."""
    rng = np.random.default_rng(4)
    n, D = 40, group.tangent_dim
    A = rng.normal(size=(n, D, D))
    st = SimpleNamespace(n=n, belief_lam=A @ np.swapaxes(A, 1, 2) + np.eye(D), remote=np.zeros(n, dtype=bool))
    team = SimpleNamespace(d=group.dim, group=group, graph=SimpleNamespace(stores={"T_WB": st}))
    before = group.random(rng, (n,))
    for scale in (0.01, 0.1):
        st.values = group.plus(before, scale * rng.normal(size=(n, D)))
        d = group.minus(st.values, before)
        exact = np.einsum("ni,nij,nj->n", d, st.belief_lam, d).max()
        assert TeamGraph.largest_move(team, before) == pytest.approx(exact, rel=scale)
    st.n = 0
    assert TeamGraph.largest_move(team, before) == 0.0


def test_write_estimate(tmp_path):
    log = synthetic_log(duration=8.0)
    res = solve_mrclam(log, _fast(window=4, noise="fitted", fit_seconds=4.0))
    paths = write_mrclam_estimate(res, tmp_path / "EST")
    names = sorted(p.name for p in paths)
    ros = ["estimate.mcap"] if importlib.util.find_spec("rosbags") else []   # the ros extra's viewer output
    assert names == sorted(["Robot1.tum", "Robot2.tum", "Robot3.tum", "calibration.csv", "metrics.json",
                            "trajectories.png"] + ros)
    lines = (tmp_path / "EST" / "Robot2.tum").read_text().splitlines()
    assert len(lines) == len(res.times)
    row = [float(v) for v in lines[3].split()]
    assert row[0] == pytest.approx(res.times[3]) and row[3] == 0.0
    np.testing.assert_allclose(row[1:3], res.poses_smoothed[1, 3, :2])   # the default output
    np.testing.assert_allclose(2 * math.atan2(row[6], row[7]), res.poses_smoothed[1, 3, 2], atol=1e-9)
    csv = (tmp_path / "EST" / "calibration.csv").read_text().splitlines()
    assert csv[0] == "robot,bs_x,bs_y,bs_theta,bm_x,bm_y,clock_offset_s,clock_offset_sigma_s" and [r.split(",")[0] for r in csv[1:]] == [
        "Robot1", "Robot2", "Robot3"]
    assert [float(v) for v in csv[2].split(",")[1:6]] == [*res.T_BS[1], *res.t_BM[1]]
    doc = json.loads((tmp_path / "EST" / "metrics.json").read_text())
    assert doc["metrics"]["T_WB_ate_m"] == pytest.approx(res.metrics["T_WB_ate_m"])
    assert doc["stats"]["noise_source"] == "fitted"
    assert doc["swarmcal_version"] == importlib.metadata.version("swarmcal")


# ----------------------------------------------------------------------------- real data
needs_data = pytest.mark.skipif(not DATASET6.is_dir(), reason=f"MR.CLAM data not found at {DATA}")


@needs_data
def test_dataset6_slice_end_to_end():
    """The first 60 s of dataset 6 with the default (fitted) noise, pilot on the same 60 s.

    Measured (seeds 0-1, iterating each step to convergence, the odometry heading sigma fitted to
    2.0 deg): filter ATE 0.138 m, fixed-lag 0.079-0.081 m, ARE 5.6-5.7 deg, dead reckoning 0.342 m
    (with the paper's 5 deg odometry heading, ``fit_odometry_heading=False``: 0.117-0.118, 0.086-0.089
    m, 4.3-4.4 deg). The bounds leave a margin: filter below 0.45 x dead reckoning, fixed-lag below
    0.35 x dead reckoning and within 15% of LM.
    """
    log = read_mrclam(DATASET6)
    cfg = PlanarConfig(fit_seconds=60.0)
    res = solve_mrclam(log, cfg, steps=60)
    m = res.metrics
    assert res.stats["start_source"] == ["groundtruth"] * 5
    assert m["scored_steps"] == 5 * 60
    assert m["dead_reckoning_T_WB_ate_m"] == pytest.approx(0.342, abs=0.01)
    assert m["T_WB_ate_m"] < 0.45 * m["dead_reckoning_T_WB_ate_m"]
    assert m["lagged_T_WB_ate_m"] < 0.35 * m["dead_reckoning_T_WB_ate_m"]
    assert m["T_WB_are_deg"] < 6.0
    assert res.stats["detections_used"]["landmark"] > 300 and res.stats["detections_used"]["robot"] > 50
    assert (res.noise.range_bearing[:, 0] > 0.05).all() and (res.noise.range_bearing[:, 1] > np.deg2rad(0.3)).all()
    lm = batch_reference(log, cfg, steps=60, initial=res)
    assert lm.stats["lm"][0]["converged"]
    assert m["lagged_T_WB_ate_m"] < 1.15 * lm.metrics["T_WB_ate_m"]
    assert lm.metrics["T_WB_ate_m"] < 0.35 * m["dead_reckoning_T_WB_ate_m"]


@pytest.mark.skipif(not DATASET3.is_dir(), reason=f"MR.CLAM data not found at {DATA}")
def test_dataset3_without_robot4_and_ground_truth():
    log = read_mrclam(DATASET3, allow_missing_robots=True)
    p = prepare(log, PlanarConfig(noise="paper"))
    assert p.robots == [1, 2, 3, 5] and not p.has_groundtruth
    assert p.skipped["absent_robot"] > 1000            # other robots' detections of Robot4
    assert not (p.detections.is_robot & np.isin(p.detections.target, [4])).any()
    assert p.start_source == ["landmarks"] * 4
    lo, hi = log.landmarks.position.min(0) - 2.0, log.landmarks.position.max(0) + 2.0
    assert ((p.start[:, :2] > lo) & (p.start[:, :2] < hi)).all()
    res = solve_mrclam(log, PlanarConfig(noise="paper", window=5), steps=8)
    assert res.metrics is None and np.isfinite(res.poses).all()
    rows = table2_summary([{"dataset": "d3", "noise": False, "auto_calib": True, "seed": 0, "scored": False,
                            "wall_time_s": 1.0, "T_WB_ate_m": "unscored"}])
    assert rows[0]["T_WB_ate_m"] == "unscored"
