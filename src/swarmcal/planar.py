"""The planar (SE(2)) team model on UTIAS MR.CLAM and its sliding-window GBP solve.

This is the paper's real-world experiment (Murai et al., RA-L 2024, "Real-world
Experiments", Table II): ground robots with SE(2) poses and 2D range-bearing
detections, subsampled every ``subsample`` seconds, solved by sliding-window GBP.

Model (mirrors :mod:`swarmcal.robots`, in 2D)
---------------------------------------------
Steps ``t_k`` every ``subsample`` s on the common grid (:func:`~swarmcal.mrclam.subsample_times`).
Per robot ``i`` and step ``k``: ``T_WB(k)``, ``T_WS(k)`` in SE(2) and ``t_WM(k)`` in R^2;
per robot: ``T_BS`` (SE(2)) and ``t_BM`` (R^2). The restructured graph of the paper:
``SensorCalibration(SE2)`` on ``(T_WS(k), T_WB(k), T_BS)`` and ``MarkerCalibration(2)`` on
``(t_WM(k), T_WB(k), t_BM)`` with sigma ``calib_sigma`` (1e-3); ``Prior`` on ``T_BS`` / ``t_BM``
at the calibration guess with the calibration noise std (:data:`CALIBRATION_NOISE`,
0.05 m / 10 deg) *whether or not noise was injected*: the solver's belief in a factory
calibration must not depend on a hidden fact, so Table II's rows differ only in the guess.

* Odometry: ``Between(SE2)`` between consecutive steps, the motion integrated from the velocity
  commands (:func:`~swarmcal.mrclam.integrate_odometry`), sigma (0.05 m, 0.01 m, 5 deg) per
  1 s step (the paper); for ``subsample != 1`` the sigmas scale with ``sqrt(subsample)``
  (a random walk: variance proportional to the interval).
* Gauge / first pose (``start``): a ``Prior(SE2)`` on ``T_WB(0)`` at the ground truth at the
  first step with sigma (0.01 m, 1 deg) where ground truth exists (the paper's gauge); else at a
  pose fitted to the first landmark detections (:func:`landmark_start`: dead-reckoned to the
  first step, two-point RANSAC + least squares against the surveyed map) with a loose sigma
  (1 m, 90 deg): the landmark anchors then fix the world frame, also for datasets 1-4 (with
  ``landmarks="unknown"`` the fit, which uses the surveyed map, is the only use of it, and its
  prior is tighter, :data:`START_SIGMA_LANDMARKS_UNKNOWN`, as it is then the gauge).
* Detections: a detection at ``t_m`` is attached to the step ``k`` at or before it
  (``t_k <= t_m < t_k + subsample``) and *moved to the step time*: the measured point
  ``p_m`` in ``S(t_m)`` becomes ``p = Delta_S p_m`` in ``S(t_k)`` with
  ``Delta_S = T_BS0^-1 Delta T_BS0``, ``Delta`` the dead-reckoned motion from ``t_k`` to
  ``t_m`` and ``T_BS0`` the calibration guess (an approximation: the exact shift uses the
  unknown true ``T_BS``; planar rotations commute, so only the point moves, by
  ``R0^T (R_Delta - I) dt + (R0^T - I) t_Delta``, first order in both the calibration error
  ``(dt, R0)`` and ``Delta``: at most ~5 cm for a 10 deg / 7 cm guess error and the largest
  1-s motion, 0.086 m / 0.57 rad; typically 1-2 cm). For robot targets the marker's own
  motion is removed too (``shift_target``): ``p -= R(theta_WB_tgt - theta_WS_obs)
  (Delta_tgt t_BM0 - t_BM0)`` with the headings of the current estimate when the detection is
  added. Then ``(range, bearing)`` of ``p``. A step is solved once its interval
  ``[t_k, t_k + subsample)`` has passed (one period of latency).
* Landmarks (subjects 6-20): ``landmarks="anchors"`` (default): an R^2 variable per landmark
  *per robot* (each robot knows the surveyed map) with a ``Prior(Rn(2))`` at the surveyed
  position with the stated std; ``"unknown"``: one shared variable per landmark, without a
  prior, created at its first detection (initialised from it) and owned by that first
  observer (other robots' detections of it are inter-robot edges).
* Robot-robot detections: ``RangeBearing(2)`` from the observer's ``T_WS(k)`` to the target's
  ``t_WM(k)``, owned by the observer (an inter-robot edge), through a
  :class:`~swarmcal.robots.CommunicationModel`. Detections of a robot absent from the log
  (dataset 3's Robot4) are skipped and counted.
* Range-bearing factors carry a robust kernel (default Huber).

Noise (``noise``)
-----------------
``"paper"``: odometry as above, range-bearing (0.08 m, 2 deg) (``range_sigma`` /
``bearing_sigma_deg`` override the latter). ``"fitted"`` (default): a pilot solve of the first
``fit_seconds`` (240 s) with the paper's values, with a random ``fit_holdout`` (25%) of the
landmark detections left out; each robot's range and bearing sigmas are the robust scales
(1.4826 MAD) of the held-out detections' residuals at the pilot's fixed-lag estimates and
calibration (held out, so the fit cannot absorb them), times ``sqrt(tau)``, ``tau`` the
integrated autocorrelation time of the residual series of each (robot, landmark) pair over
the steps (:func:`correlation_time`, ``fit_correlation``): MR.CLAM's range-bearing errors are
far from white (lag-1 correlation ~0.95 in range, ~0.5 in bearing; the range error depends on
the bearing, +0.25 m at the image edges), so a factor per step carries ~1/tau of the
information a white-noise sigma claims. Odometry keeps the paper's sigmas (which are 2-5x the
odometry's actual error on dataset 6: they absorb its correlated errors the same way).
Repeated detections of one subject within a step (the camera's ~4 frames a second) are merged
into their median first (``merge_detections``, :func:`merge_detections`).

Uncalibrated mode (``calib_noise``)
-----------------------------------
MR.CLAM's camera is at the robot centre and the barcode on top, so the true calibration is
``T_BS = I``, ``t_BM = 0``. With ``calib_noise`` the solver is given it perturbed by
N(0, 0.05 m) per translation axis and N(0, 10 deg) in rotation (``t_BM``: N(0, 0.05 m) per
axis), drawn from the seed (:func:`calibration_guess`); ``calibrate=False`` holds it fixed.

Odometry calibration (``odometry_calibration``, beyond the paper)
-----------------------------------------------------------------
MR.CLAM's velocity commands lead the robots' motion by 0.2-0.3 s and command more turning
than the robots execute. With ``odometry_calibration`` each robot gets a variable
``c = (delay s, log turn-rate scale)`` in R^2 (a ``Prior`` at 0 with sigma
:data:`ODOMETRY_CALIBRATION_SIGMA`), its odometry factors become
:class:`~swarmcal.factors.CalibratedBetween` on ``(T_WB(k), T_WB(k+1), c)`` with the
measurement ``z(c) = z0 Exp(G c)`` to first order, re-linearised at the current estimate of
``c`` for the whole window at every step (:meth:`PlanarTeam.recentre_odometry`;
:func:`odometry_at`: ``G`` by central differences of the integrated commands; the commands
change stepwise, so a model linearised once at ``c = 0`` captured only ~40% of the correction
at the delays of dataset 6), and the detections are moved to the step time by the
commands at the current estimate of ``c`` when they are added (exact integration, not first
order). ``c`` is kept by the sliding window like ``T_BS``.

Sliding window
--------------
With ``window = W`` the graph holds the last ``W`` steps: before step ``k`` is added, the
variables of step ``k - W`` (``T_WB``, ``T_WS``, ``t_WM`` of every robot) are marginalised by
:meth:`~swarmcal.gbp.FactorGraph.marginalise`. By default (``marginalisation="joint"``) each
robot eliminates its own leaving variables exactly into one dense
:class:`~swarmcal.factors.Marginal` factor on its oldest kept pose, ``T_BS`` and ``t_BM`` (and
the odometry calibration), which replaces the previous one; the other robots' variables in the
leaving factors are summarised by their messages, so no robot needs another's sub-graph. With
``"messages"`` the removed factors' messages fold into the kept neighbours' unary priors, which
loses the correlation between pose and calibration and freezes what each leaving step said
about the calibration where it was then: under calibration noise on dataset 6 (seed 0) that
held the calibration near its early value (5.2 deg RMS rotation error at the end against 1.0
jointly; fixed-lag ATE 0.155 against 0.125 m, ``docs/results.md``). Each robot also keeps the
conditional of its eliminated pose on the kept variables with ``smooth`` (448 bytes of arrays a
robot and step, ~4 KB a step for five robots with Python's overhead), and
:meth:`PlanarTeam.smoothed` back-substitutes them at the end. ``window=None`` keeps the whole
graph. Outputs: ``poses``, the estimate of each step right after its own iterations (the filter
output), ``poses_lagged``, its estimate when it leaves the window (fixed-lag smoother, lag
``W``), and ``poses_smoothed``, the whole log smoothed at the end.

Each step gets ``iters_per_step`` iterations, then more until converged: until an iteration
moves no pose ``T_WB`` by ``converge_tol`` (0.03) of its standard deviation or more, at most
``max_iters_per_step`` in all. A fixed count leaves the window short of its fixed point
where it matters most: when a robot that has seen few landmarks for a while sees them
again, the whole window must move by tens of cm, which takes many iterations, and its
oldest steps leave the window (their messages folded into the priors) before they get
there. On dataset 6 (seed 0) 10 iterations a step left the oldest pose 1.3 cm (median),
up to 30 cm, from the fixed point of its window, and the fixed-lag ATE 3% above iterating
to convergence; the convergence test takes 30 iterations a step on average there
(median 26, 1% of the steps at the cap of 100).
"""

from __future__ import annotations

import json
import math
import os
import resource
import time
from concurrent.futures import ProcessPoolExecutor
from dataclasses import asdict, dataclass, fields, replace
from pathlib import Path
from typing import Callable, Literal

import numpy as np

from swarmcal import factors
from swarmcal.gbp import FactorGraph, JointMarginal, RobustKernel
from swarmcal.lie import SE2, SE3, Rn, wrap_angle
from swarmcal.mrclam import ROBOTS, MrclamLog, groundtruth_at, integrate_odometry, read_mrclam, subsample_times
from swarmcal.robots import CommunicationModel, RegulariserSchedule, SolverConfig

NoiseMode = Literal["paper", "fitted"]
MarginalMode = Literal["joint", "messages"]
LandmarkMode = Literal["anchors", "unknown"]
StartMode = Literal["auto", "groundtruth", "landmarks"]

DEG = math.pi / 180.0
#: Odometry sigma per 1 s step (x, y, theta) of the paper.
PAPER_ODOMETRY_SIGMA = np.array([0.05, 0.01, 5.0 * DEG])
#: Range-bearing sigma (range m, bearing rad) of the paper.
PAPER_RANGE_BEARING_SIGMA = np.array([0.08, 2.0 * DEG])
#: Calibration noise of the uncalibrated mode (translation per axis m, rotation rad) and the
#: sigma of the calibration priors.
CALIBRATION_NOISE = (0.05, 10.0 * DEG)
#: First-pose prior sigma (m, rad): at the ground truth / at a landmark fit.
START_SIGMA_GROUNDTRUTH = (0.01, 1.0 * DEG)
START_SIGMA_LANDMARKS = (1.0, 90.0 * DEG)
#: ... at a landmark fit with ``landmarks="unknown"`` (no anchors: the start is the gauge; about
#: the fit's accuracy on dataset 6, 0.6 m / 10 deg at worst).
START_SIGMA_LANDMARKS_UNKNOWN = (0.3, 10.0 * DEG)
#: Prior sigma of the odometry calibration (command delay s, log turn-rate scale) about (0, 0).
ODOMETRY_CALIBRATION_SIGMA = np.array([0.25, 0.2])
#: Central-difference steps of :func:`odometry_at` (delay s, log turn-rate scale).
ODOMETRY_GRADIENT_STEP = (0.02, 0.01)
#: Without a sliding window, the odometry factors of this many past steps are re-linearised in
#: the odometry calibration at every step (:meth:`PlanarTeam.recentre_odometry`).
ODOMETRY_RECENTRE_STEPS = 30
#: ... and :func:`batch_reference` re-linearises all of them and solves again this many times.
ODOMETRY_RECENTRE_SOLVES = 2
#: Floors and ceilings of fitted range-bearing sigmas (m, rad). The ceiling guards against a
#: pilot whose calibration has not converged: on dataset 1 (cameras apparently yawed by up to
#: ~10 deg) the uncapped fit gave 7.6-15.7 deg bearing sigmas, and the solve with them fitted
#: the landmarks worse (residual scale 2.6-4.5 deg) than with the paper's 2 deg (1.2-1.8 deg).
#: On dataset 6 the ATE is flat in the bearing sigma from 1 to 5 deg.
FITTED_SIGMA_FLOOR = np.array([0.02, 0.25 * DEG])
FITTED_SIGMA_CEILING = np.array([0.5, 5.0 * DEG])


@dataclass
class PlanarConfig:
    """Settings of the MR.CLAM solve (defaults: paper schedule, fitted noise, Huber, W = 30).

    * ``subsample`` (s) step period; ``window`` steps kept (None: the whole graph),
      ``marginalisation`` "joint" | "messages" of the steps that leave it (module docstring),
      ``smooth``: keep the joint marginal's conditionals for ``poses_smoothed`` (memory then grows
      by ~4 KB a step on MR.CLAM; off, the default, it stays flat however long the run);
      ``iters_per_step`` GBP iterations after each step at least, then more until converged
      (``converge_tol``), ``max_iters_per_step`` in all (module docstring, "Sliding window");
      ``max_iters_per_step <= iters_per_step`` is the fixed schedule;
    * ``noise`` "fitted" | "paper" (module docstring), ``range_sigma`` / ``bearing_sigma_deg``
      overriding the paper's range-bearing sigmas, ``fit_seconds`` / ``fit_holdout`` /
      ``fit_correlation`` the fit's pilot length, held-out fraction and correlation inflation;
    * ``robust`` "huber" | "dcs" | "none" on the range-bearing factors;
    * ``calibrate`` (estimate ``T_BS``, ``t_BM``) and ``calib_noise`` (perturbed guess);
      ``odometry_calibration``: estimate each robot's command delay and turn-rate scale too
      (module docstring, "Odometry calibration");
    * ``landmarks`` "anchors" | "unknown"; ``start`` "auto" | "groundtruth" | "landmarks";
    * ``shift_measurements`` / ``shift_target`` / ``merge_detections``: the detection
      preprocessing (module docstring);
    * GBP schedule fields (``dropout_*``, ``damping``, ``regulariser``, ``dcs_phi``, ``huber_k``,
      ``comm_failure``, ``comm_range``, ``calib_sigma``, ``seed``) mean what they mean in
      :class:`~swarmcal.robots.SolverConfig`; ``seed`` also draws the calibration noise and
      the fit's held-out detections.
    """

    subsample: float = 1.0
    window: int | None = 30
    marginalisation: MarginalMode = "joint"
    smooth: bool = False
    iters_per_step: int = 10
    max_iters_per_step: int = 100
    converge_tol: float = 0.03
    noise: NoiseMode = "fitted"
    robust: RobustKernel = "huber"
    calibrate: bool = True
    odometry_calibration: bool = False
    calib_noise: bool = False
    landmarks: LandmarkMode = "anchors"
    start: StartMode = "auto"
    shift_measurements: bool = True
    shift_target: bool = True
    merge_detections: bool = True
    range_sigma: float | None = None
    bearing_sigma_deg: float | None = None
    fit_seconds: float = 240.0
    fit_holdout: float = 0.25
    fit_correlation: bool = True
    dropout_internal: float = 0.3
    dropout_external: float = 0.3
    damping: float = 0.0
    regulariser: RegulariserSchedule = "bounded"
    dcs_phi: float = 10.0
    huber_k: float = 1.345
    comm_failure: float = 0.0
    comm_range: float = float("inf")
    calib_sigma: float = 1e-3
    seed: int = 0

    def solver_config(self) -> SolverConfig:
        """The GBP schedule as a :class:`~swarmcal.robots.SolverConfig` (shared settings)."""
        return SolverConfig(iters_per_step=self.iters_per_step, calibrate=self.calibrate, robust=self.robust,
                            dcs_phi=self.dcs_phi, huber_k=self.huber_k, dropout_internal=self.dropout_internal,
                            dropout_external=self.dropout_external, damping=self.damping,
                            regulariser=self.regulariser, comm_failure=self.comm_failure,
                            comm_range=self.comm_range, calib_sigma=self.calib_sigma, seed=self.seed)


# ============================================================================ preparation
@dataclass
class Detections:
    """Detections attached to steps, all ``(M,)`` / ``(M, k)`` arrays sorted by step.

    ``observer``/``target`` are robot indices (``target``: landmark index when not
    ``is_robot``); ``z`` is (range, bearing) moved to the step time for the observer's motion;
    ``delta_target (M, 3)`` the target robot's motion (dx, dy, dtheta) from the step time to
    the detection (zero for landmarks), used by ``shift_target`` at solve time.
    """

    step: np.ndarray
    time: np.ndarray
    observer: np.ndarray
    is_robot: np.ndarray
    target: np.ndarray
    z: np.ndarray
    z_raw: np.ndarray
    delta_target: np.ndarray

    def select(self, mask: np.ndarray) -> "Detections":
        return Detections(**{f.name: getattr(self, f.name)[mask] for f in fields(self)})


@dataclass
class PlanarProblem:
    """Everything the solvers need from one log, independent of the solver schedule."""

    name: str
    robots: list[int]                 # subject numbers, robot index order
    times: np.ndarray                 # (K,)
    odometry: np.ndarray              # (N, K-1, 3) dx dy dtheta between steps
    commands: list                    # (N,) the velocity commands (mrclam.Odometry) of each robot
    groundtruth: np.ndarray           # (N, K, 3), NaN where unknown
    landmark_subjects: np.ndarray     # (L,)
    landmark_positions: np.ndarray    # (L, 2)
    landmark_std: np.ndarray          # (L, 2)
    T_BS0: np.ndarray                 # (N, 3) calibration guess x y theta
    t_BM0: np.ndarray                 # (N, 2)
    start: np.ndarray                 # (N, 3) first-pose prior mean
    start_sigma: np.ndarray           # (N, 2) (m, rad)
    start_source: list[str]           # per robot: "groundtruth" or "landmarks" (or "origin")
    detections: Detections
    skipped: dict[str, int]

    @property
    def has_groundtruth(self) -> bool:
        return bool(np.isfinite(self.groundtruth).any())


def calibration_guess(n_robots: int, noisy: bool, seed: int) -> tuple[np.ndarray, np.ndarray]:
    """The calibration given to the solver: ``T_BS0 (N, 3)`` (x, y, theta), ``t_BM0 (N, 2)``.

    The truth is ``T_BS = I``, ``t_BM = 0``; with ``noisy`` each robot's is perturbed by
    N(0, 0.05 m) per translation axis and N(0, 10 deg) in rotation (``t_BM`` N(0, 0.05 m)
    per axis), from ``np.random.default_rng((seed, 1))`` (drawn ``T_BS`` then ``t_BM``).
    """
    bs, bm = np.zeros((n_robots, 3)), np.zeros((n_robots, 2))
    if noisy:
        rng = np.random.default_rng((seed, 1))
        st, sr = CALIBRATION_NOISE
        bs = rng.normal(size=(n_robots, 3)) * np.array([st, st, sr])
        bm = rng.normal(size=(n_robots, 2)) * st
    return bs, bm


def _points(z: np.ndarray) -> np.ndarray:
    """(range, bearing) ``(..., 2)`` -> Cartesian points ``(..., 2)``."""
    return z[..., :1] * np.stack([np.cos(z[..., 1]), np.sin(z[..., 1])], axis=-1)


def _polar(p: np.ndarray) -> np.ndarray:
    return np.stack([np.linalg.norm(p, axis=-1), np.arctan2(p[..., 1], p[..., 0])], axis=-1)


def _act(pose: np.ndarray, p: np.ndarray) -> np.ndarray:
    """``pose (..., 3)`` (x, y, theta) acting on points ``p (..., 2)``."""
    c, s = np.cos(pose[..., 2]), np.sin(pose[..., 2])
    return np.stack([c * p[..., 0] - s * p[..., 1] + pose[..., 0], s * p[..., 0] + c * p[..., 1] + pose[..., 1]],
                    axis=-1)


def _act_inverse(pose: np.ndarray, p: np.ndarray) -> np.ndarray:
    c, s = np.cos(pose[..., 2]), np.sin(pose[..., 2])
    d = p - pose[..., :2]
    return np.stack([c * d[..., 0] + s * d[..., 1], -s * d[..., 0] + c * d[..., 1]], axis=-1)


def _compose(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """``a b`` of (x, y, theta) poses, theta wrapped."""
    return np.concatenate([_act(a, b[..., :2]), wrap_angle(a[..., 2:] + b[..., 2:])], axis=-1)


def motion_between(odom, t0: np.ndarray, t1: np.ndarray) -> np.ndarray:
    """Dead-reckoned motion ``(M, 3)`` of one robot from ``t0 (M,)`` to ``t1 (M,)`` (in the frame at ``t0``)."""
    if len(t0) == 0:
        return np.zeros((0, 3))
    edges = np.stack([t0, t1], axis=1).ravel()
    return integrate_odometry(odom.t, odom.v, odom.w, edges)[::2]


def calibrated_commands(odom, c: np.ndarray, t0: float, t1: float):
    """The commands of ``odom`` around ``[t0, t1]`` as the robot executes them at the odometry
    calibration ``c`` = (delay s, log turn-rate scale): ``delay`` s late, turning ``exp(log scale)``
    times as fast as commanded (``mrclam.Odometry``)."""
    delay, log_scale = c
    lo = max(int(np.searchsorted(odom.t, t0 - delay)) - 1, 0)
    hi = int(np.searchsorted(odom.t, t1 - delay, side="right")) + 1
    return type(odom)(t=odom.t[lo:hi] + delay, v=odom.v[lo:hi], w=odom.w[lo:hi] * math.exp(log_scale))


def odometry_at(odom, times: np.ndarray, c: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The motion ``(K-1, 3)`` (dx, dy, dtheta) between consecutive ``times (K,)`` at the odometry
    calibration ``c (2,)`` (:func:`calibrated_commands`) and its derivative ``G (K-1, 3, 2)`` w.r.t.
    ``c`` in the tangent (``z(c + e) ~= z(c) Exp(G e)``), by central differences with the steps
    :data:`ODOMETRY_GRADIENT_STEP`."""
    c = np.asarray(c, dtype=float)

    def motion(cc):
        cmd = calibrated_commands(odom, cc, times[0], times[-1])
        return integrate_odometry(cmd.t, cmd.v, cmd.w, times)

    z = motion(c)
    cols = []
    for k, h in enumerate(ODOMETRY_GRADIENT_STEP):
        e = np.zeros(2)
        e[k] = h
        plus, minus = (SE2.minus(SE2.from_xytheta(motion(c + sign * e)), SE2.from_xytheta(z)) for sign in (1, -1))
        cols.append((plus - minus) / (2 * h))
    return z, np.stack(cols, axis=-1)


def shift_to_step(z: np.ndarray, delta: np.ndarray, T_BS0: np.ndarray) -> np.ndarray:
    """Move (range, bearing) ``z (M, 2)`` measured in ``S(t_m)`` to ``S(t_k)``.

    ``delta (M, 3)``: the base motion ``T_{B(t_k) B(t_m)}``; ``T_BS0 (M, 3)`` the calibration
    used for the conjugation ``Delta_S = T_BS0^-1 Delta T_BS0``.
    """
    p_B = _act(T_BS0, _points(z))                 # in B(t_m)
    return _polar(_act_inverse(T_BS0, _act(delta, p_B)))


def prepare(log: MrclamLog, config: PlanarConfig) -> PlanarProblem:
    """Step grid, odometry, ground truth, calibration guess, start poses and detections of ``log``."""
    robots = sorted(log.robots)
    index = {s: i for i, s in enumerate(robots)}
    N = len(robots)
    times = subsample_times(log, config.subsample)
    K = len(times)
    odo = np.stack([integrate_odometry(log.robots[s].odometry.t, log.robots[s].odometry.v,
                                       log.robots[s].odometry.w, times) for s in robots])
    gt = np.full((N, K, 3), np.nan)
    for i, s in enumerate(robots):
        if log.robots[s].groundtruth is not None:
            gt[i] = groundtruth_at(log.robots[s].groundtruth, times)
    T_BS0, t_BM0 = calibration_guess(N, config.calib_noise, config.seed)
    lm = log.landmarks
    lm_index = {int(s): j for j, s in enumerate(lm.subject)}

    skipped = {"unknown_barcode": int(sum(log.skipped_barcodes.values())), "absent_robot": 0,
               "outside_steps": 0, "unknown_subject": 0, "self": 0}
    parts = []
    for i, s in enumerate(robots):
        m = log.robots[s].measurements
        step = np.searchsorted(times, m.t, side="right") - 1
        inside = (step >= 0) & (m.t < times[step.clip(0)] + config.subsample) & (m.t <= times[-1] + config.subsample)
        skipped["outside_steps"] += int((~inside).sum())
        is_robot = np.isin(m.subject, list(index))
        is_landmark = np.isin(m.subject, list(lm_index))
        absent = np.isin(m.subject, ROBOTS) & ~is_robot
        skipped["absent_robot"] += int((inside & absent).sum())
        own = m.subject == s
        skipped["self"] += int((inside & own).sum())
        unknown = inside & ~is_robot & ~is_landmark & ~absent
        skipped["unknown_subject"] += int(unknown.sum())
        keep = inside & ((is_robot & ~own) | is_landmark)
        step = step[keep]
        t_m = m.t[keep]
        subj = m.subject[keep]
        z_raw = np.stack([m.range[keep], m.bearing[keep]], axis=-1)
        z = z_raw.copy()
        if config.shift_measurements:
            delta = motion_between(log.robots[s].odometry, times[step], t_m)
            z = shift_to_step(z_raw, delta, np.broadcast_to(T_BS0[i], delta.shape))
        rob = is_robot[keep]
        target = np.array([index[int(x)] if r else lm_index[int(x)] for x, r in zip(subj, rob)], dtype=np.int64)
        parts.append(dict(step=step, time=t_m, observer=np.full(len(step), i), is_robot=rob, target=target,
                          z=z, z_raw=z_raw, delta_target=np.zeros((len(step), 3))))
    det = Detections(**{k: np.concatenate([p[k] for p in parts]) for k in parts[0]})
    order = np.lexsort((det.time, det.observer, det.step))
    det = det.select(order)
    if config.merge_detections:
        det = merge_detections(det, N)
    if config.shift_target:
        for j in range(N):
            sel = det.is_robot & (det.target == j)
            det.delta_target[sel] = motion_between(log.robots[robots[j]].odometry, times[det.step[sel]],
                                                   det.time[sel])

    start, start_sigma, source = np.zeros((N, 3)), np.zeros((N, 2)), []
    fit = None
    for i in range(N):
        use_gt = config.start in ("auto", "groundtruth") and np.isfinite(gt[i, 0]).all()
        if config.start == "groundtruth" and not use_gt:
            raise ValueError(f"{log.name}: Robot{robots[i]} has no ground truth at the first step")
        if use_gt:
            start[i], start_sigma[i] = gt[i, 0], START_SIGMA_GROUNDTRUTH
            source.append("groundtruth")
        else:
            if fit is None:
                fit = landmark_start(log, times, T_BS0)
            start[i] = fit[0][i]
            start_sigma[i] = START_SIGMA_LANDMARKS if config.landmarks == "anchors" else START_SIGMA_LANDMARKS_UNKNOWN
            source.append(fit[1][i])
    return PlanarProblem(name=log.name, robots=robots, times=times, odometry=odo,
                         commands=[log.robots[s].odometry for s in robots], groundtruth=gt,
                         landmark_subjects=lm.subject.copy(), landmark_positions=lm.position.copy(),
                         landmark_std=lm.std.copy(), T_BS0=T_BS0, t_BM0=t_BM0, start=start,
                         start_sigma=start_sigma, start_source=source, detections=det, skipped=skipped)


def merge_detections(det: Detections, n_robots: int) -> Detections:
    """One detection per (step, observer, subject): the component-wise median of the (shifted)
    range and bearing of its repeated detections (about 4 camera frames a second), at their
    median time. Repeated detections of one subject within a step share geometry and bias, so
    they are not independent; the median also drops a minority of misidentified frames."""
    if len(det.step) == 0:
        return det
    key = ((det.step * n_robots + det.observer) * 2 + det.is_robot) * 1000 + det.target
    order = np.argsort(key, kind="stable")
    det = det.select(order)
    key = key[order]
    first = np.flatnonzero(np.r_[True, key[1:] != key[:-1]])
    bounds = np.r_[first, len(key)]
    out = det.select(first)
    out.time = np.array([np.median(det.time[a:b]) for a, b in zip(bounds[:-1], bounds[1:])])
    for name in ("z", "z_raw"):
        v = getattr(det, name)
        setattr(out, name, np.array([np.median(v[a:b], axis=0) for a, b in zip(bounds[:-1], bounds[1:])]))
    out.delta_target = np.zeros((len(first), 3))
    resort = np.lexsort((out.time, out.observer, out.step))
    return out.select(resort)


def fit_pose_2d(local: np.ndarray, world: np.ndarray) -> np.ndarray:
    """Least-squares rigid pose (x, y, theta) with ``world ~= pose * local`` (``(n, 2)`` each, n >= 2)."""
    cl, cw = local.mean(0), world.mean(0)
    a, b = local - cl, world - cw
    theta = math.atan2(float(np.sum(a[:, 0] * b[:, 1] - a[:, 1] * b[:, 0])), float(np.sum(a * b)))
    c, s = math.cos(theta), math.sin(theta)
    t = cw - np.array([c * cl[0] - s * cl[1], s * cl[0] + c * cl[1]])
    return np.array([t[0], t[1], theta])


def landmark_start(log: MrclamLog, times: np.ndarray, T_BS0: np.ndarray, horizon: float = 5.0,
                   inlier: float = 0.3, max_horizon: float = 160.0, min_separation: float = 1.0,
                   max_pairs: int = 2000) -> tuple[np.ndarray, list[str]]:
    """First poses ``(N, 3)`` fitted to each robot's first landmark detections, and their sources.

    The detections of ``[t_0, t_0 + horizon]`` are dead-reckoned to ``t_0`` (points in
    ``B(t_0)`` through the calibration guess ``T_BS0``) and matched to the surveyed positions.
    Hypotheses: the exact fit to every pair of detections of landmarks at least
    ``min_separation`` apart (the map has clusters of landmarks 0.1-0.3 m apart, useless for
    the heading; at most ``max_pairs``), scored by the truncated quadratic
    ``sum min(e^2, inlier^2)``; the best is refined by least squares on its inliers (three
    rounds). A fit needs three inliers spanning ``min_separation``. The horizon doubles, up
    to ``max_horizon``, until one is found (short horizons keep the dead-reckoning drift
    small); a robot without one starts at the landmarks' centroid facing +x (``"origin"``).
    """
    robots = sorted(log.robots)
    lm = log.landmarks
    lm_index = {int(s): j for j, s in enumerate(lm.subject)}
    out, sources = np.zeros((len(robots), 3)), []
    rng = np.random.default_rng(0)
    for i, s in enumerate(robots):
        r = log.robots[s]
        m = r.measurements
        best, h = None, horizon
        while best is None and h <= max_horizon:
            sel = (m.t >= times[0]) & (m.t <= times[0] + h) & np.isin(m.subject, list(lm_index))
            h *= 2.0
            if sel.sum() < 3:
                continue
            delta = motion_between(r.odometry, np.full(sel.sum(), times[0]), m.t[sel])
            p_S = _points(np.stack([m.range[sel], m.bearing[sel]], axis=-1))
            local = _act(delta, _act(np.broadcast_to(T_BS0[i], delta.shape), p_S))
            world = lm.position[[lm_index[int(x)] for x in m.subject[sel]]]
            a, b = np.triu_indices(len(local), 1)
            sep = np.linalg.norm(world[a] - world[b], axis=-1)
            pairs = np.flatnonzero((sep >= min_separation)
                                   & (np.abs(np.linalg.norm(local[a] - local[b], axis=-1) - sep) < 2 * inlier))
            if len(pairs) == 0:
                continue
            if len(pairs) > max_pairs:
                pairs = rng.choice(pairs, max_pairs, replace=False)
            scores = []
            for q in pairs:
                pose = fit_pose_2d(local[[a[q], b[q]]], world[[a[q], b[q]]])
                e2 = np.sum((_act(pose, local) - world) ** 2, axis=-1)
                scores.append((float(np.minimum(e2, inlier ** 2).sum()), q))
            pose = None
            q = min(scores)[1]
            pose = fit_pose_2d(local[[a[q], b[q]]], world[[a[q], b[q]]])
            for _ in range(3):
                ok = np.linalg.norm(_act(pose, local) - world, axis=-1) < inlier
                if ok.sum() < 3:
                    break
                pose = fit_pose_2d(local[ok], world[ok])
            ok = np.linalg.norm(_act(pose, local) - world, axis=-1) < inlier
            w = world[ok]
            if ok.sum() >= 3 and np.linalg.norm(w[:, None] - w[None], axis=-1).max() >= min_separation:
                best = pose
        if best is None:
            out[i] = [*lm.position.mean(0), 0.0]
            sources.append("origin")
        else:
            out[i] = best
            sources.append("landmarks")
    return out, sources


# ============================================================================ noise
@dataclass
class NoiseModel:
    """Sigmas: ``odometry (3,)`` per step (x, y, theta), ``range_bearing (N, 2)`` per observer."""

    odometry: np.ndarray
    range_bearing: np.ndarray
    source: str = "paper"
    tau: list | None = None

    @classmethod
    def paper(cls, n_robots: int, subsample: float = 1.0) -> "NoiseModel":
        return cls(PAPER_ODOMETRY_SIGMA * math.sqrt(subsample), np.tile(PAPER_RANGE_BEARING_SIGMA, (n_robots, 1)))


def _robust_scale(x: np.ndarray) -> float:
    x = x[np.isfinite(x)]
    return float(1.4826 * np.median(np.abs(x - np.median(x)))) if len(x) else float("nan")


def landmark_residuals(problem: PlanarProblem, poses: np.ndarray, T_BS: np.ndarray,
                       steps: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray]:
    """(range, bearing) residuals ``(M, 2)`` of the landmark detections at ``poses (N, K, 3)`` and
    ``T_BS (N, 3)``, against the surveyed landmarks, and their observers ``(M,)``.

    ``steps``: restrict to detections of these steps. Rows with non-finite poses are NaN.
    """
    d = problem.detections
    sel = ~d.is_robot
    if steps is not None:
        sel &= np.isin(d.step, steps)
    obs, st = d.observer[sel], d.step[sel]
    T_WS = _compose(poses[obs, st], T_BS[obs])
    h = _polar(_act_inverse(T_WS, problem.landmark_positions[d.target[sel]]))
    r = h - d.z[sel]
    r[:, 1] = wrap_angle(r[:, 1])
    return r, obs


def correlation_time(problem: PlanarProblem, result: "PlanarResult", steps: np.ndarray | None = None,
                     max_lag: int = 30, min_pairs: int = 50) -> np.ndarray:
    """Integrated autocorrelation times ``(2,)`` (range, bearing), in steps, of the landmark residuals.

    The residuals of one (observer, landmark) pair over the steps form a series; the lag-``l``
    correlation ``rho_l`` is the robust one of all pairs ``l`` steps apart (from the MAD scales
    of their sums and differences, ``(S+^2 - S-^2) / (S+^2 + S-^2)``), pooled over the team;
    ``tau = 1 + 2 sum rho_l`` over the lags before ``rho`` first drops below 0.05 (or too few
    pairs), at most ``max_lag``. ``tau = 1`` for white residuals.
    """
    d = problem.detections
    r, obs = landmark_residuals(problem, result.poses_lagged, result.T_BS, steps)
    sel = ~d.is_robot if steps is None else ~d.is_robot & np.isin(d.step, steps)
    step, key = d.step[sel], obs * 1000 + d.target[sel]
    keys, row = np.unique(key, return_inverse=True)
    table = np.full((len(keys), int(step.max()) + 1 + max_lag, 2), np.nan) if len(step) else np.zeros((0, 1, 2))
    table[row, step] = r
    tau = np.ones(2)
    for c in range(2):
        for lag in range(1, max_lag + 1):
            x, y = table[:, :-lag, c].ravel(), table[:, lag:, c].ravel()
            ok = np.isfinite(x) & np.isfinite(y)
            if ok.sum() < min_pairs:
                break
            sp, sm = _robust_scale(x[ok] + y[ok]), _robust_scale(x[ok] - y[ok])
            rho = (sp * sp - sm * sm) / max(sp * sp + sm * sm, 1e-300)
            if rho < 0.05:
                break
            tau[c] += 2.0 * rho
    return tau


def fit_noise(problem: PlanarProblem, result: "PlanarResult", steps: np.ndarray | None = None,
              min_samples: int = 30, tau: np.ndarray | None = None) -> NoiseModel:
    """Per-robot range-bearing sigmas from the landmark detections of ``problem`` (the held-out
    ones, see :func:`noise_model`): the robust scales (1.4826 MAD) of their residuals at
    ``result``'s fixed-lag poses and final ``T_BS``, times ``sqrt(tau)`` (``tau (2,)``: the
    residuals' correlation times, :func:`correlation_time`; 1 when not given), clipped to
    [:data:`FITTED_SIGMA_FLOOR`, :data:`FITTED_SIGMA_CEILING`]. A robot with fewer than
    ``min_samples`` residuals gets the team's pooled scale (the paper's values if the team has
    fewer too). Odometry: the paper's."""
    r, obs = landmark_residuals(problem, result.poses_lagged, result.T_BS, steps)
    ok = np.isfinite(r).all(axis=1)
    r, obs = r[ok], obs[ok]
    N = len(problem.robots)
    pooled = PAPER_RANGE_BEARING_SIGMA.copy()
    if len(r) >= min_samples:
        pooled = np.array([_robust_scale(r[:, 0]), _robust_scale(r[:, 1])])
    sig = np.tile(pooled, (N, 1))
    for i in range(N):
        mine = r[obs == i]
        if len(mine) >= min_samples:
            sig[i] = [_robust_scale(mine[:, 0]), _robust_scale(mine[:, 1])]
    if tau is not None:
        sig = sig * np.sqrt(tau)
    sig = np.clip(sig, FITTED_SIGMA_FLOOR, FITTED_SIGMA_CEILING)
    dt = problem.times[1] - problem.times[0] if len(problem.times) > 1 else 1.0
    return NoiseModel(PAPER_ODOMETRY_SIGMA * math.sqrt(dt), sig, "fitted")


# ============================================================================ the team graph
def _rss_mib() -> float:
    """Current resident set size (MiB)."""
    try:
        with open("/proc/self/statm") as f:
            return int(f.read().split()[1]) * os.sysconf("SC_PAGE_SIZE") / 2**20
    except OSError:
        return float("nan")


class PlanarTeam:
    """The team's union graph over a sliding window of steps (see the module docstring).

    Index tables ``wb``, ``ws``, ``wm`` ``(N, K)`` (-1: not yet added or marginalised),
    ``bs``, ``bm`` ``(N,)``, ``lm`` (``(N, L)`` anchors, ``(L,)`` unknown; -1 not created) map to
    store indices and follow the store compaction of :meth:`FactorGraph.marginalise`.
    """

    def __init__(self, problem: PlanarProblem, config: PlanarConfig, noise: NoiseModel,
                 initial: np.ndarray | None = None, calibration: tuple[np.ndarray, np.ndarray] | None = None,
                 odometry_calibration: np.ndarray | None = None) -> None:
        """``initial (N, K, 3)``: initial values of ``T_WB`` (default: dead reckoning from the
        previous step's estimate); ``calibration``: initial ``(T_BS (N, 3), t_BM (N, 2))``;
        ``odometry_calibration``: initial (delay s, turn-rate scale) ``(N, 2)`` (default: 0, 1)."""
        if config.marginalisation not in ("joint", "messages"):
            raise ValueError(f"unknown marginalisation {config.marginalisation!r}; expected 'joint' or 'messages'")
        self.p, self.config, self.noise = problem, config, noise
        self.initial = initial
        N, K, L = len(problem.robots), len(problem.times), len(problem.landmark_subjects)
        g = self.graph = FactorGraph(config.solver_config().gbp_config())
        for name, group in (("T_WB", SE2), ("T_WS", SE2), ("T_BS", SE2), ("t_WM", Rn(2)), ("t_BM", Rn(2)),
                            ("landmark", Rn(2))):
            g.add_store(name, group)
        g.add_batch("prior", factors.Prior(SE2), ["T_WB"])
        if config.odometry_calibration:
            g.add_store("odometry_calibration", Rn(2))
            g.add_batch("odometry", factors.CalibratedBetween(SE2, 2), ["T_WB", "T_WB", "odometry_calibration"])
            g.add_batch("odometry_calibration_prior", factors.Prior(Rn(2)), ["odometry_calibration"])
        else:
            g.add_batch("odometry", factors.Between(SE2), ["T_WB", "T_WB"])
        g.add_batch("range_bearing", factors.RangeBearing(2), ["T_WS", "t_WM"], robust=config.robust)
        g.add_batch("landmark_range_bearing", factors.RangeBearing(2), ["T_WS", "landmark"], robust=config.robust)
        g.add_batch("sensor_calibration", factors.SensorCalibration(SE2), ["T_WS", "T_WB", "T_BS"])
        g.add_batch("marker_calibration", factors.MarkerCalibration(2), ["t_WM", "T_WB", "t_BM"])
        g.add_batch("sensor_prior", factors.Prior(SE2), ["T_BS"])
        g.add_batch("marker_prior", factors.Prior(Rn(2)), ["t_BM"])
        g.add_batch("landmark_prior", factors.Prior(Rn(2)), ["landmark"])
        kept = ["T_WB", "T_BS", "t_BM"] + (["odometry_calibration"] if config.odometry_calibration else [])
        g.add_batch("marginal", factors.Marginal(tuple(s.group for s in map(g.stores.get, kept))), kept)
        self.robot = np.arange(N)
        self.wb, self.ws, self.wm = (np.full((N, K), -1) for _ in range(3))
        s = g.stores
        bs0, bm0 = (problem.T_BS0, problem.t_BM0) if calibration is None else calibration
        fixed = not config.calibrate
        self.bs = s["T_BS"].add(SE2.from_xytheta(bs0), owner=self.robot, fixed=fixed)
        self.bm = s["t_BM"].add(bm0, owner=self.robot, fixed=fixed)
        if config.calibrate:
            st, sr = CALIBRATION_NOISE
            g.add_factors("sensor_prior", [self.bs], SE2.from_xytheta(problem.T_BS0), np.array([st, st, sr]),
                          self.robot)
            g.add_factors("marker_prior", [self.bm], problem.t_BM0, st, self.robot)
        self.oc = np.zeros(0, dtype=np.int64)
        if config.odometry_calibration:
            c0 = np.zeros((N, 2)) if odometry_calibration is None else np.column_stack(
                [odometry_calibration[:, 0], np.log(odometry_calibration[:, 1])])
            self.oc = s["odometry_calibration"].add(c0, owner=self.robot)
            g.add_factors("odometry_calibration_prior", [self.oc], np.zeros((N, 2)), ODOMETRY_CALIBRATION_SIGMA,
                          self.robot)
        if config.landmarks == "anchors":
            pos = np.broadcast_to(problem.landmark_positions, (N, L, 2)).reshape(-1, 2)
            owner = np.repeat(self.robot, L)
            self.lm = s["landmark"].add(pos, owner=owner).reshape(N, L)
            g.add_factors("landmark_prior", [self.lm.ravel()], pos,
                          np.broadcast_to(problem.landmark_std, (N, L, 2)).reshape(-1, 2), owner)
        elif config.landmarks == "unknown":
            self.lm = np.full(L, -1)
        else:
            raise ValueError(f"unknown landmarks mode {config.landmarks!r}; expected 'anchors' or 'unknown'")
        self.comm = CommunicationModel(config.comm_failure, config.comm_range,
                                       np.random.default_rng(config.seed + 1))
        self.steps_added = 0
        self.oldest = 0
        #: per marginalised step (joint marginalisation): ``(k, T_WB(k) then (N, 3, 3), kept values,
        #: gain (N, 3, D_K), offset (N, 3))``, the conditional of ``T_WB(k)`` for :meth:`smoothed`
        self.conditionals: list[tuple] = []
        self.used = {"robot": 0, "landmark": 0}
        self._det_bounds = np.searchsorted(problem.detections.step, np.arange(K + 1))

    # -- building -------------------------------------------------------------------------
    def pose(self, k: int) -> np.ndarray:
        """Current ``T_WB(k)`` estimates ``(N, 3)``."""
        return SE2.as_xytheta(self.graph.stores["T_WB"].values[self.wb[:, k]])

    def add_step(self, k: int) -> None:
        """Add step ``k``: variables (initial values), odometry / prior, calibration and detections."""
        p, g, s, r, cfg = self.p, self.graph, self.graph.stores, self.robot, self.config
        if self.initial is not None:
            T_WB = SE2.from_xytheta(self.initial[:, k])
        elif k == 0:
            T_WB = SE2.from_xytheta(p.start)
        else:
            T_WB = SE2.compose(s["T_WB"].values[self.wb[:, k - 1]], self.motion(k - 1))
        self.wb[:, k] = s["T_WB"].add(T_WB, owner=r)
        self.ws[:, k] = s["T_WS"].add(SE2.compose(T_WB, s["T_BS"].values[self.bs]), owner=r)
        self.wm[:, k] = s["t_WM"].add(SE2.act(T_WB, s["t_BM"].values[self.bm]), owner=r)
        if k == 0:
            sig = np.repeat(p.start_sigma, [2, 1], axis=1)
            g.add_factors("prior", [self.wb[:, 0]], SE2.from_xytheta(p.start), sig, r)
        elif cfg.odometry_calibration:
            self.recentre_odometry(max(self.oldest, k - (cfg.window or ODOMETRY_RECENTRE_STEPS)))
            z = np.concatenate([self._odometry_measurement(i, k - 1, k) for i in r])
            g.add_factors("odometry", [self.wb[:, k - 1], self.wb[:, k], self.oc], z, self.noise.odometry, r)
        else:
            g.add_factors("odometry", [self.wb[:, k - 1], self.wb[:, k]], SE2.from_xytheta(p.odometry[:, k - 1]),
                          self.noise.odometry, r)
        c = cfg.calib_sigma
        g.add_factors("sensor_calibration", [self.ws[:, k], self.wb[:, k], self.bs], None, c, r)
        g.add_factors("marker_calibration", [self.wm[:, k], self.wb[:, k], self.bm], None, c, r)
        self._add_detections(k)
        self.steps_added = k + 1
        self.comm.positions = self._positions(k)

    def motion(self, k: int) -> np.ndarray:
        """The odometry from step ``k`` to ``k + 1`` ``(N, 3, 3)``, at the current odometry calibration."""
        if not self.config.odometry_calibration:
            return SE2.from_xytheta(self.p.odometry[:, k])
        t0, t1 = self.p.times[k], self.p.times[k + 1:k + 2]
        return SE2.from_xytheta(np.concatenate([self._calibrated_motion(i, t0, t1) for i in self.robot]))

    def _odometry_measurement(self, i: int, lo: int, hi: int) -> np.ndarray:
        """Packed :class:`~swarmcal.factors.CalibratedBetween` measurements ``(hi - lo, 15)`` of robot
        ``i``'s odometry factors from steps ``lo .. hi - 1``, linearised at the current calibration
        ``c``: ``z0 = z(c) Exp(-G c)``, so that ``z0 Exp(G c') ~= z(c')`` near ``c``."""
        c = self.graph.stores["odometry_calibration"].values[self.oc[i]]
        z, G = odometry_at(self.p.commands[i], self.p.times[lo:hi + 1], c)
        z0 = SE2.compose(SE2.from_xytheta(z), SE2.exp(-(G @ c)))
        return self.graph.batches["odometry"].factor.pack(z0, G)

    def recentre_odometry(self, first: int = 0) -> None:
        """Re-linearise the odometry factors that start at step ``first`` or later in the odometry
        calibration at its current estimate (the factor is first order in it)."""
        b = self.graph.batches["odometry"]
        n = b.n
        step_of = np.full(self.graph.stores["T_WB"].n, -1)
        valid = self.wb >= 0
        step_of[self.wb[valid]] = np.nonzero(valid)[1]
        step = step_of[b.edges[0].var[:n]]     # the step each factor starts at
        for i in self.robot:
            rows = np.flatnonzero((b.owner[:n] == i) & (step >= first))
            if len(rows):
                k = step[rows]
                b.meas[rows] = self._odometry_measurement(i, int(k.min()), int(k.max()) + 1)[k - k.min()]

    def odometry_calibration(self) -> np.ndarray:
        """``(N, 2)``: each robot's estimated command delay (s) and turn-rate scale (NaN without it)."""
        if not self.config.odometry_calibration:
            return np.full((len(self.robot), 2), np.nan)
        c = self.graph.stores["odometry_calibration"].values[self.oc]
        return np.column_stack([c[:, 0], np.exp(c[:, 1])])

    def _add_detections(self, k: int) -> None:
        d = self.p.detections
        lo, hi = self._det_bounds[k], self._det_bounds[k + 1]
        if hi == lo:
            return
        g, s = self.graph, self.graph.stores
        obs, tgt, rob = d.observer[lo:hi], d.target[lo:hi], d.is_robot[lo:hi]
        z = d.z[lo:hi].copy()
        delta_target = d.delta_target[lo:hi]
        if self.config.odometry_calibration:
            z, delta_target = self._shift_calibrated(k, lo, hi, z, delta_target)
        sigma = self.noise.range_bearing[obs]
        ws = self.ws[obs, k]
        if rob.any():
            o, t = obs[rob], tgt[rob]
            zr = z[rob]
            if self.config.shift_target:
                ws_pose = SE2.as_xytheta(s["T_WS"].values[self.ws[o, k]])
                wb_pose = SE2.as_xytheta(s["T_WB"].values[self.wb[t, k]])
                bm0 = self.p.t_BM0[t]
                move = _act(delta_target[rob], bm0) - bm0            # in B_tgt(k)
                phi = wb_pose[:, 2] - ws_pose[:, 2]
                zr = _polar(_points(zr) - _act(np.column_stack([np.zeros((len(o), 2)), phi]), move))
            g.add_factors("range_bearing", [ws[rob], self.wm[t, k]], zr, sigma[rob], o)
            self.used["robot"] += int(rob.sum())
        lmk = ~rob
        if lmk.any():
            o, t = obs[lmk], tgt[lmk]
            if self.config.landmarks == "anchors":
                var = self.lm[o, t]
            else:
                for j in np.flatnonzero(lmk):
                    if self.lm[tgt[j]] < 0:   # first detection: create, owned by its observer
                        T_WS = s["T_WS"].values[ws[j]][None]
                        self.lm[tgt[j]] = s["landmark"].add(SE2.act(T_WS, _points(z[j])[None]), owner=obs[j])[0]
                var = self.lm[t]
            g.add_factors("landmark_range_bearing", [ws[lmk], var], z[lmk], sigma[lmk], o)
            self.used["landmark"] += int(lmk.sum())

    def _calibrated_motion(self, i: int, t0: float, t1: np.ndarray) -> np.ndarray:
        """Robot ``i``'s motion ``(M, 3)`` from ``t0`` to each ``t1 (M,)`` by its commands at the current
        odometry calibration."""
        c = self.graph.stores["odometry_calibration"].values[self.oc[i]]
        return motion_between(calibrated_commands(self.p.commands[i], c, t0, t1.max()), np.full(len(t1), t0), t1)

    def _shift_calibrated(self, k: int, lo: int, hi: int, z: np.ndarray, delta_target: np.ndarray):
        """Detections ``lo:hi`` of step ``k`` moved to the step time (``z``) and their targets' motions
        (``delta_target``) by the commands at the current odometry calibration."""
        d, cfg, t0 = self.p.detections, self.config, self.p.times[k]
        t_m = d.time[lo:hi]
        delta_target = delta_target.copy()
        for i in range(len(self.robot)):
            mine = d.observer[lo:hi] == i
            if cfg.shift_measurements and mine.any():
                z[mine] = shift_to_step(d.z_raw[lo:hi][mine], self._calibrated_motion(i, t0, t_m[mine]),
                                        np.broadcast_to(self.p.T_BS0[i], (int(mine.sum()), 3)))
            seen = d.is_robot[lo:hi] & (d.target[lo:hi] == i)
            if cfg.shift_target and seen.any():
                delta_target[seen] = self._calibrated_motion(i, t0, t_m[seen])
        return z, delta_target

    def _positions(self, k: int) -> np.ndarray:
        """Robot positions ``(N, 2)`` for the radio range: the truth where known, else the estimate."""
        est = SE2.translation(self.graph.stores["T_WB"].values[self.wb[:, k]])
        gt = self.p.groundtruth[:, k, :2]
        return np.where(np.isfinite(gt), gt, est)

    def marginalise_step(self, k: int) -> dict[str, np.ndarray]:
        """Marginalise the variables of step ``k`` (every robot) and remap the index tables; returns
        :meth:`FactorGraph.marginalise`'s remaps (per store, old index -> new, -1 removed)."""
        removed = {"T_WB": self.wb[:, k].copy(), "T_WS": self.ws[:, k].copy(), "t_WM": self.wm[:, k].copy()}
        joint = None
        if self.config.marginalisation == "joint":
            kept = [self.wb[:, k + 1], self.bs, self.bm] + ([self.oc] if self.config.odometry_calibration else [])
            joint = JointMarginal("marginal", list(removed.items()), kept, self.robot)
        remap = self.graph.marginalise(removed, joint)
        if joint is not None and self.config.smooth:
            c = joint.conditional
            self.conditionals.append((k, c.x_removed[0], c.x_kept, c.gain[:, :3], c.offset[:, :3]))
        self.wb[:, k] = self.ws[:, k] = self.wm[:, k] = -1
        for name, attr in (("T_WB", "wb"), ("T_WS", "ws"), ("t_WM", "wm"), ("T_BS", "bs"), ("t_BM", "bm"),
                           ("landmark", "lm"), ("odometry_calibration", "oc")):
            m = remap.get(name)
            if m is None:
                continue
            table = getattr(self, attr)
            setattr(self, attr, np.where(table >= 0, m[np.maximum(table, 0)], -1))
        self.oldest = k + 1
        return remap

    def smoothed(self) -> np.ndarray:
        """``T_WB`` of every step added ``(N, K, 3)``: the window's current estimates and, before it, each
        marginalised step back-substituted from its stored conditional given the (smoothed) next pose
        and the current calibration, newest first: the whole log's smoothing solution to first order
        (exact on linear-Gaussian problems), without keeping the old steps' factors. NaN for steps
        marginalised by folding messages (no conditional)."""
        s, N = self.graph.stores, len(self.robot)
        out = np.full((N, self.steps_added, 3, 3), np.nan)
        for k in range(self.oldest, self.steps_added):
            out[:, k] = s["T_WB"].values[self.wb[:, k]]
        groups = self.graph.batches["marginal"].factor.groups
        static = [s["T_BS"].values[self.bs], s["t_BM"].values[self.bm]]
        if self.config.odometry_calibration:
            static.append(s["odometry_calibration"].values[self.oc])
        for k, x, kept, gain, offset in reversed(self.conditionals):
            d = np.concatenate([g.minus(v, x0) for g, v, x0 in zip(groups, [out[:, k + 1]] + static, kept)], axis=1)
            out[:, k] = SE2.plus(x, offset + (gain @ d[..., None])[..., 0])
        return SE2.as_xytheta(out.reshape(-1, 3, 3)).reshape(N, self.steps_added, 3)

    def iterate(self, n: int, most: int = 0, tol: float = 0.0) -> int:
        """``n`` GBP iterations, then more, up to ``most`` in all, until an iteration moves no
        ``T_WB`` by ``tol`` or more of its belief's standard deviations (``sqrt(d^T Lambda d)``,
        ``d (3,)`` the step in the tangent at the old value). Returns the iterations run."""
        for _ in range(n):
            self.graph.iterate(self.comm)
        st = self.graph.stores["T_WB"]
        done = n
        while done < most:
            before = st.values[: st.n].copy()
            self.graph.iterate(self.comm)
            done += 1
            d = SE2.minus(st.values[: st.n], before)
            if np.einsum("ni,nij,nj->n", d, st.belief_lam[: st.n], d).max(initial=0.0) < tol * tol:
                break
        return done

    def calibration(self) -> tuple[np.ndarray, np.ndarray]:
        s = self.graph.stores
        return SE2.as_xytheta(s["T_BS"].values[self.bs]), s["t_BM"].values[self.bm].copy()

    def landmark_estimates(self) -> np.ndarray:
        """Landmark positions ``(L, 2)``: robot 0's copy (anchors) or the shared variable (unknown; NaN: unseen)."""
        v = self.graph.stores["landmark"].values
        idx = self.lm[0] if self.lm.ndim == 2 else self.lm
        return np.where(idx[:, None] >= 0, v[np.maximum(idx, 0)], np.nan)

    def inter_robot_edges(self) -> int:
        return int(sum(e.external[: b.n].sum() for b in self.graph.batches.values() for e in b.edges))


# ============================================================================ results and metrics
@dataclass
class PlanarResult:
    """Output of :func:`solve_mrclam` / :func:`batch_reference`.

    ``poses (N, K, 3)``: per robot (``robots`` = subject numbers), (x, y, theta) at ``times (K,)``
    -- the estimate of each step right after it was solved (filter output; for the batch
    reference, the batch solution). ``poses_lagged``: each step's estimate when it left the
    window (equal to ``poses`` for the batch). ``T_BS (N, 3)``, ``t_BM (N, 2)``: the final
    calibration; ``T_BS0``/``t_BM0`` the guess. ``groundtruth (N, K, 3)`` NaN where unknown.
    ``metrics``: None without ground truth. ``odometry_calibration (N, 2)``: the estimated command
    delay (s) and turn-rate scale, NaN without ``odometry_calibration``. ``poses_smoothed``: the
    whole log smoothed at the end by back-substitution (:meth:`PlanarTeam.smoothed`; None without
    ``smooth`` or when the window folded messages).
    """

    name: str
    robots: list[int]
    times: np.ndarray
    poses: np.ndarray
    poses_lagged: np.ndarray
    T_BS: np.ndarray
    t_BM: np.ndarray
    T_BS0: np.ndarray
    t_BM0: np.ndarray
    groundtruth: np.ndarray
    dead_reckoning: np.ndarray
    landmark_positions: np.ndarray
    landmark_estimates: np.ndarray
    noise: NoiseModel
    config: PlanarConfig
    stats: dict
    metrics: dict | None = None
    odometry_calibration: np.ndarray | None = None
    poses_smoothed: np.ndarray | None = None

    def trajectory(self, robot: int) -> tuple[np.ndarray, np.ndarray]:
        """``(times (K,), x y theta (K, 3))`` of robot subject ``robot``."""
        return self.times, self.poses[self.robots.index(robot)]


def dead_reckoning(problem: PlanarProblem) -> np.ndarray:
    """Poses ``(N, K, 3)`` by composing the odometry from the start poses."""
    N, K = problem.odometry.shape[0], len(problem.times)
    out = np.empty((N, K, 3))
    out[:, 0] = problem.start
    for k in range(1, K):
        out[:, k] = _compose(out[:, k - 1], problem.odometry[:, k - 1])
    return out


def trajectory_errors(poses: np.ndarray, gt: np.ndarray) -> dict:
    """RMSE ATE (m) and ARE (deg), per robot and overall, over the steps with ground truth (no alignment)."""
    ok = np.isfinite(gt).all(-1) & np.isfinite(poses).all(-1)
    dt = np.where(ok, np.sum((poses[..., :2] - gt[..., :2]) ** 2, -1), 0.0)
    dr = np.where(ok, wrap_angle(poses[..., 2] - gt[..., 2]) ** 2, 0.0)
    n = ok.sum(1)
    with np.errstate(invalid="ignore", divide="ignore"):
        ate = np.sqrt(dt.sum(1) / n)
        are = np.rad2deg(np.sqrt(dr.sum(1) / n))
    total = max(int(n.sum()), 1)
    return {"ate_m": float(np.sqrt(dt.sum() / total)) if n.sum() else float("nan"),
            "are_deg": float(np.rad2deg(np.sqrt(dr.sum() / total))) if n.sum() else float("nan"),
            "ate_m_per_robot": [float(x) for x in ate], "are_deg_per_robot": [float(x) for x in are],
            "scored_steps": int(n.sum())}


def _metrics(problem: PlanarProblem, poses: np.ndarray, lagged: np.ndarray, T_BS, t_BM, dr,
             smoothed: np.ndarray | None = None) -> dict | None:
    if not problem.has_groundtruth:
        return None
    gt = problem.groundtruth
    out = trajectory_errors(poses, gt)
    lag = trajectory_errors(lagged, gt)
    out["lagged_ate_m"], out["lagged_are_deg"] = lag["ate_m"], lag["are_deg"]
    if smoothed is not None:
        smooth = trajectory_errors(smoothed, gt)
        out["smoothed_ate_m"], out["smoothed_are_deg"] = smooth["ate_m"], smooth["are_deg"]
    out["dead_reckoning_ate_m"] = trajectory_errors(dr, gt)["ate_m"]
    out["T_BS_ate_m"] = float(np.sqrt(np.mean(np.sum(T_BS[:, :2] ** 2, -1))))
    out["T_BS_are_deg"] = float(np.rad2deg(np.sqrt(np.mean(wrap_angle(T_BS[:, 2]) ** 2))))
    out["t_BM_ate_m"] = float(np.sqrt(np.mean(np.sum(t_BM ** 2, -1))))
    return out


# ============================================================================ solving
def solve_problem(problem: PlanarProblem, config: PlanarConfig, noise: NoiseModel,
                  progress: Callable | None = None, steps: int | None = None) -> PlanarResult:
    """Sliding-window GBP over the first ``steps`` steps (all by default) of a prepared problem."""
    K = len(problem.times) if steps is None else min(steps, len(problem.times))
    N = len(problem.robots)
    team = PlanarTeam(problem, config, noise)
    W = config.window
    if W is not None and not hasattr(team.graph, "marginalise"):
        raise NotImplementedError("FactorGraph.marginalise is not available: use window=None")
    wrap = progress or (lambda it, total, desc: it)
    poses = np.full((N, K, 3), np.nan)
    lagged = np.full((N, K, 3), np.nan)
    step_time, rss, iters = np.zeros(K), np.zeros(K), np.zeros(K, dtype=np.int64)
    start = time.perf_counter()
    for k in wrap(range(K), K, f"{problem.name}"):
        t0 = time.perf_counter()
        if W is not None and k - W >= 0:
            lagged[:, k - W] = team.pose(k - W)
            team.marginalise_step(k - W)
        team.add_step(k)
        iters[k] = team.iterate(config.iters_per_step, config.max_iters_per_step, config.converge_tol)
        poses[:, k] = team.pose(k)
        step_time[k] = time.perf_counter() - t0
        rss[k] = _rss_mib()
    for k in range(team.oldest, K):
        lagged[:, k] = team.pose(k)
    smoothed = team.smoothed() if W is None or (config.marginalisation == "joint" and config.smooth) else None
    wall = time.perf_counter() - start
    T_BS, t_BM = team.calibration()
    p = problem
    res, obs = landmark_residuals(p, _pad(lagged, len(p.times)), T_BS, np.arange(K))
    ok = np.isfinite(res).all(axis=1)
    residual_scale = [[_robust_scale(res[ok & (obs == i), 0]), math.degrees(_robust_scale(res[ok & (obs == i), 1]))]
                      for i in range(N)]
    dr = dead_reckoning(p)[:, :K]
    sub = replace(p, times=p.times[:K], groundtruth=p.groundtruth[:, :K])
    stats = {
        "solver": "gbp", "window": W, "steps": K, "iterations": int(team.graph.iterations),
        "wall_time_s": wall, "step_time_s_mean": float(step_time.mean()),
        "step_time_s_max": float(step_time.max()), "step_time_s": step_time, "rss_mib": rss,
        "iterations_per_step": iters, "iterations_per_step_mean": float(iters.mean()),
        "iterations_per_step_max": int(iters.max()),
        "peak_rss_mib": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0,
        "variables_final": int(sum(s.n for s in team.graph.stores.values())),
        "factors_final": int(sum(b.n for b in team.graph.batches.values())),
        "detections_used": dict(team.used), "detections_skipped": dict(p.skipped),
        "inter_robot_edges_final": team.inter_robot_edges(),
        "inter_robot_messages_sent": team.comm.sent, "inter_robot_messages_delivered": team.comm.delivered,
        "start_source": list(p.start_source),
        "range_bearing_sigma": noise.range_bearing.tolist(), "noise_source": noise.source,
        "noise_correlation_time": noise.tau, "landmark_residual_scale_m_deg": residual_scale,
    }
    return PlanarResult(name=p.name, robots=list(p.robots), times=p.times[:K].copy(), poses=poses,
                        poses_lagged=lagged, poses_smoothed=smoothed, T_BS=T_BS, t_BM=t_BM, T_BS0=p.T_BS0.copy(),
                        t_BM0=p.t_BM0.copy(), groundtruth=p.groundtruth[:, :K].copy(), dead_reckoning=dr,
                        landmark_positions=p.landmark_positions.copy(), landmark_estimates=team.landmark_estimates(),
                        noise=noise, config=config, stats=stats,
                        metrics=_metrics(sub, poses, lagged, T_BS, t_BM, dr, smoothed),
                        odometry_calibration=team.odometry_calibration())


def noise_model(problem: PlanarProblem, config: PlanarConfig, steps: int | None = None) -> NoiseModel:
    """The noise model of ``config.noise``: the paper's, or fitted on a pilot solve (:func:`fit_noise`)
    of the first ``config.fit_seconds`` (of the first ``steps`` steps when given)."""
    paper = NoiseModel.paper(len(problem.robots), config.subsample)
    if config.range_sigma is not None:
        paper.range_bearing[:, 0] = config.range_sigma
    if config.bearing_sigma_deg is not None:
        paper.range_bearing[:, 1] = config.bearing_sigma_deg * DEG
    if config.noise == "paper":
        return paper
    if config.noise != "fitted":
        raise ValueError(f"unknown noise {config.noise!r}; expected 'paper' or 'fitted'")
    K = len(problem.times) if steps is None else min(steps, len(problem.times))
    pilot_steps = max(2, min(K, int(round(config.fit_seconds / config.subsample)) + 1))
    det = problem.detections
    N = len(problem.robots)
    key = ((det.step * N + det.observer) * 2 + det.is_robot) * 1000 + det.target
    groups, member = np.unique(key, return_inverse=True)
    rng = np.random.default_rng((config.seed, 2))
    hold = (rng.random(len(groups)) < config.fit_holdout)[member] & ~det.is_robot
    used = replace(problem, detections=det.select(~hold))
    pilot = solve_problem(used, config, paper, steps=pilot_steps)
    steps_fit = np.arange(pilot_steps)
    tau = correlation_time(used, pilot, steps_fit) if config.fit_correlation else None
    model = fit_noise(replace(problem, detections=det.select(hold)), pilot, steps_fit, tau=tau)
    model.tau = None if tau is None else tau.tolist()
    return model


def solve_mrclam(log: MrclamLog, config: PlanarConfig | None = None, progress: Callable | None = None,
                 steps: int | None = None) -> PlanarResult:
    """Sliding-window GBP localisation and auto-calibration of a MR.CLAM log.

    ``progress(iterable, total, desc)`` wraps the step loop; ``steps`` limits the solve to the
    first steps (a slice of the log). ``stats["fit_time_s"]`` is the pilot solve's time for
    ``noise="fitted"`` (included in ``wall_time_s``).
    """
    config = config or PlanarConfig()
    problem = prepare(log, config)
    t0 = time.perf_counter()
    noise = noise_model(problem, config, steps)
    fit_time = time.perf_counter() - t0
    result = solve_problem(problem, config, noise, progress, steps)
    result.stats["fit_time_s"] = fit_time
    result.stats["wall_time_s"] += fit_time
    result.stats["reader_warnings"] = list(log.warnings)
    return result


def batch_reference(log: MrclamLog, config: PlanarConfig | None = None, steps: int | None = None,
                    initial: PlanarResult | None = None, max_iterations: int = 100,
                    noise: NoiseModel | None = None) -> PlanarResult:
    """The same factors on the full graph (first ``steps`` steps), solved by centralised LM.

    The noise model is ``noise``, else ``initial``'s, else :func:`noise_model` of ``config``.
    The robot-target shift needs the relative headings at the step times; they come from the
    initial values. Initial values: ``initial``'s fixed-lag poses and calibration when given
    (one LM solve); otherwise dead reckoning, solved once, then the factors rebuilt at that
    solution and solved again (two LM solves). With ``odometry_calibration`` each solve is followed
    by :data:`ODOMETRY_RECENTRE_SOLVES` more, each after re-linearising every odometry factor in the
    solved calibration. ``stats["lm"]`` holds LM's report(s).
    """
    from swarmcal.baselines import levenberg_marquardt

    config = config or PlanarConfig()
    problem = prepare(log, config)
    K = len(problem.times) if steps is None else min(steps, len(problem.times))
    if noise is None:
        noise = initial.noise if initial is not None else noise_model(problem, config, steps)
    batch_config = replace(config, window=None)
    start = time.perf_counter()
    runs = []
    init = None if initial is None else initial.poses_lagged[:, :K]
    calib = None if initial is None else (initial.T_BS, initial.t_BM)
    odo = None if initial is None or not config.odometry_calibration else initial.odometry_calibration
    for _ in range(1 if initial is not None else 2):
        if init is not None:   # steps the initial result lacks: dead reckoning
            init = _pad(np.where(np.isfinite(init), init, dead_reckoning(problem)[:, :K]), len(problem.times))
        team = PlanarTeam(problem, batch_config, noise, initial=init, calibration=calib, odometry_calibration=odo)
        for k in range(K):
            team.add_step(k)
        runs.append(levenberg_marquardt(team.graph, max_iterations))
        for _ in range(ODOMETRY_RECENTRE_SOLVES if config.odometry_calibration else 0):
            team.recentre_odometry()
            runs.append(levenberg_marquardt(team.graph, max_iterations))
        init = np.stack([team.pose(k) for k in range(K)], axis=1)
        calib = team.calibration()
        odo = team.odometry_calibration() if config.odometry_calibration else None
    wall = time.perf_counter() - start
    T_BS, t_BM = team.calibration()
    dr = dead_reckoning(problem)[:, :K]
    sub = replace(problem, times=problem.times[:K], groundtruth=problem.groundtruth[:, :K])
    stats = {"solver": "lm", "steps": K, "wall_time_s": wall, "lm": [{k: v for k, v in r.items()
                                                                      if k != "cost_per_iteration"} for r in runs],
             "iterations": int(sum(r["iterations"] for r in runs)),
             "peak_rss_mib": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0,
             "variables": int(sum(s.n for s in team.graph.stores.values())),
             "factors": int(sum(b.n for b in team.graph.batches.values())),
             "range_bearing_sigma": noise.range_bearing.tolist(), "noise_source": noise.source}
    return PlanarResult(name=problem.name, robots=list(problem.robots), times=problem.times[:K].copy(), poses=init,
                        poses_lagged=init, T_BS=T_BS, t_BM=t_BM, T_BS0=problem.T_BS0.copy(),
                        t_BM0=problem.t_BM0.copy(), groundtruth=problem.groundtruth[:, :K].copy(),
                        dead_reckoning=dr, landmark_positions=problem.landmark_positions.copy(),
                        landmark_estimates=team.landmark_estimates(), noise=noise, config=batch_config, stats=stats,
                        metrics=_metrics(sub, init, init, T_BS, t_BM, dr),
                        odometry_calibration=team.odometry_calibration())


def _pad(poses: np.ndarray, K: int) -> np.ndarray:
    """``(N, k, 3)`` -> ``(N, K, 3)`` padded with NaN (steps never added)."""
    out = np.full((poses.shape[0], K, 3), np.nan)
    out[:, : poses.shape[1]] = poses
    return out


# ============================================================================ output
def _json_safe(obj):
    if isinstance(obj, np.ndarray):
        return _json_safe(obj.tolist())
    if isinstance(obj, np.generic):
        return _json_safe(obj.item())
    if isinstance(obj, float) and not math.isfinite(obj):
        return str(obj)
    if isinstance(obj, dict):
        return {str(k): _json_safe(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [_json_safe(v) for v in obj]
    return obj


def _se3(poses: np.ndarray) -> np.ndarray:
    """(x, y, theta) ``(..., 3)`` -> SE(3) ``(..., 4, 4)`` with z = 0."""
    out = np.broadcast_to(np.eye(4), poses.shape[:-1] + (4, 4)).copy()
    out[..., :3, :3] = SE3.rotation(SE3.exp(np.concatenate([np.zeros(poses.shape[:-1] + (5,)),
                                                            poses[..., 2:]], axis=-1)))
    out[..., 0, 3], out[..., 1, 3] = poses[..., 0], poses[..., 1]
    return out


TRAJECTORIES = ("filter", "fixed-lag", "smoothed")


def write_mrclam_estimate(result: PlanarResult, out_dir: str | os.PathLike, plot: bool = True,
                          trajectory: str = "filter") -> list[Path]:
    """Write ``result`` into the estimate folder ``out_dir`` (created).

    ``RobotK.tum`` (TUM lines ``timestamp tx ty tz qx qy qz qw``, dataset time in s, z = 0, one
    line per step) of ``trajectory``: "filter" (``poses``), "fixed-lag" (``poses_lagged``) or
    "smoothed" (``poses_smoothed``); ``calibration.csv`` (``robot,bs_x,bs_y,bs_theta,bm_x,bm_y``),
    ``metrics.json`` (metrics or ``"unscored"``, settings, noise, stats without per-step arrays
    plus per-step time / RSS summaries) and ``trajectories.png`` (with ``plot``). Returns the paths.
    """
    from swarmcal.io import write_tum

    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    paths = []
    poses = {"filter": result.poses, "fixed-lag": result.poses_lagged, "smoothed": result.poses_smoothed}.get(trajectory)
    if poses is None:
        raise ValueError(f"no {trajectory!r} trajectory in this result; expected one of "
                         f"{', '.join(t for t in TRAJECTORIES if t != 'smoothed' or result.poses_smoothed is not None)}")
    for i, k in enumerate(result.robots):
        ok = np.isfinite(poses[i]).all(-1)
        path = out / f"Robot{k}.tum"
        write_tum(path, result.times[ok], _se3(poses[i][ok]))
        paths.append(path)
    path = out / "calibration.csv"
    lines = ["robot,bs_x,bs_y,bs_theta,bm_x,bm_y"]
    for i, k in enumerate(result.robots):
        lines.append(",".join([str(k)] + [repr(float(v)) for v in (*result.T_BS[i], *result.t_BM[i])]))
    path.write_text("\n".join(lines) + "\n")
    paths.append(path)
    stats = {k: v for k, v in result.stats.items() if k not in ("step_time_s", "rss_mib", "iterations_per_step")}
    if "rss_mib" in result.stats:
        rss = np.asarray(result.stats["rss_mib"])
        stats["rss_mib_first_last"] = [float(rss[0]), float(rss[-1])] if len(rss) else []
    doc = {"dataset": result.name, "robots": result.robots, "trajectory": trajectory,
           "odometry_delay_s_turn_scale": result.odometry_calibration,
           "metrics": result.metrics if result.metrics is not None else "unscored",
           "settings": asdict(result.config), "range_bearing_sigma": result.noise.range_bearing,
           "odometry_sigma": result.noise.odometry, "noise_correlation_time": result.noise.tau, "stats": stats}
    path = out / "metrics.json"
    path.write_text(json.dumps(_json_safe(doc), indent=1) + "\n")
    paths.append(path)
    if plot:
        paths.append(plot_trajectories(result, out / "trajectories.png", trajectory))
    return paths


def plot_trajectories(result: PlanarResult, path: str | os.PathLike, trajectory: str = "filter") -> Path:
    """Estimated (solid; ``trajectory`` as in :func:`write_mrclam_estimate`) against true (dashed)
    trajectories, surveyed landmarks (black x)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    poses = {"filter": result.poses, "fixed-lag": result.poses_lagged, "smoothed": result.poses_smoothed}[trajectory]
    metric = {"filter": "ate_m", "fixed-lag": "lagged_ate_m", "smoothed": "smoothed_ate_m"}[trajectory]
    fig, ax = plt.subplots(figsize=(9, 6))
    colours = plt.cm.tab10(np.arange(len(result.robots)))
    for i, k in enumerate(result.robots):
        ax.plot(poses[i, :, 0], poses[i, :, 1], "-", color=colours[i], lw=1.2, label=f"Robot{k}")
        if np.isfinite(result.groundtruth[i]).any():
            ax.plot(result.groundtruth[i, :, 0], result.groundtruth[i, :, 1], "--", color=colours[i], lw=0.8,
                    alpha=0.7)
    ax.plot(*result.landmark_positions.T, "kx", ms=7, label="landmarks (surveyed)")
    est = result.landmark_estimates
    if result.config.landmarks == "unknown" and np.isfinite(est).any():
        ax.plot(*est.T, "k+", ms=7, label="landmarks (estimated)")
    title = f"{result.name}: {trajectory} estimate (solid)"
    if result.metrics is not None:
        title += f" vs ground truth (dashed); RMSE ATE {result.metrics[metric]:.3f} m"
    else:
        title += " (unscored: no ground truth)"
    ax.set_title(title, fontsize=10)
    ax.set_xlabel("x [m]")
    ax.set_ylabel("y [m]")
    ax.set_aspect("equal", adjustable="datalim")
    ax.legend(fontsize=8, loc="best")
    ax.grid(True, alpha=0.3)
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)
    return Path(path)


# ============================================================================ Table II
def _table2_task(job: dict) -> dict:
    log = read_mrclam(job["dataset"], allow_missing_robots=True)
    cfg = PlanarConfig(**job["config"])
    res = solve_mrclam(log, cfg, steps=job.get("steps"))
    row = {"dataset": log.name, "noise": cfg.calib_noise, "auto_calib": cfg.calibrate, "seed": cfg.seed,
           "scored": res.metrics is not None, "wall_time_s": res.stats["wall_time_s"],
           "peak_rss_mib": res.stats["peak_rss_mib"]}
    if res.metrics is not None:
        m = res.metrics
        row.update(ate_m=m["ate_m"], are_deg=m["are_deg"], lagged_ate_m=m["lagged_ate_m"],
                   smoothed_ate_m=m.get("smoothed_ate_m", float("nan")),
                   T_BS_ate_m=m["T_BS_ate_m"], T_BS_are_deg=m["T_BS_are_deg"], t_BM_ate_m=m["t_BM_ate_m"])
        for k, a in zip(res.robots, m["ate_m_per_robot"]):
            row[f"ate_m_robot{k}"] = a
        if job.get("reference"):
            lm = batch_reference(log, cfg, steps=job.get("steps"), initial=res, max_iterations=300)
            row.update(batch_ate_m=lm.metrics["ate_m"], batch_wall_time_s=lm.stats["wall_time_s"],
                       lagged_over_batch=m["lagged_ate_m"] / lm.metrics["ate_m"],
                       smoothed_over_batch=row["smoothed_ate_m"] / lm.metrics["ate_m"])
    else:
        row["ate_m"] = "unscored"
    return row


def table2(dataset_dirs: list[str | os.PathLike], seeds: int = 10, config: PlanarConfig | None = None,
           jobs: int = 1, noise_off_seeds: int | None = None, steps: int | None = None,
           progress: Callable | None = None, reference: bool = False) -> list[dict]:
    """The paper's Table II protocol: (calibration noise off/on) x (auto-calibration off/on).

    Every combination runs on every dataset in ``dataset_dirs`` (read with
    ``allow_missing_robots=True``) for seeds ``0..seeds-1`` (the seed draws the calibration
    noise and the GBP dropout); rows with noise off use ``noise_off_seeds`` seeds (default
    ``seeds``). Datasets without ground truth run and report ``ate_m = "unscored"``.
    ``config`` is the base configuration (default :class:`PlanarConfig`; the paper's noise is
    ``noise="paper"``). Returns one row per run (see :func:`table2_summary` for the means);
    ``jobs`` > 1 runs them in processes. ``reference``: also solve each scored run's factors by
    centralised batch LM (:func:`batch_reference`, from the run's result) and report
    ``batch_ate_m`` and ``lagged_over_batch`` (fixed-lag ATE over the batch solve's).
    """
    base = config or PlanarConfig()
    work = []
    for d in dataset_dirs:
        for noisy in (False, True):
            n = seeds if noisy or noise_off_seeds is None else noise_off_seeds
            for calibrate in (False, True):
                for seed in range(n):
                    cfg = replace(base, calib_noise=noisy, calibrate=calibrate, seed=seed)
                    work.append({"dataset": str(d), "config": asdict(cfg), "steps": steps, "reference": reference})
    wrap = progress or (lambda it, total, desc: it)
    if jobs <= 1:
        return [_table2_task(j) for j in wrap(work, len(work), "table2")]
    with ProcessPoolExecutor(max_workers=jobs) as pool:
        return list(wrap(pool.map(_table2_task, work), len(work), "table2"))


def table2_summary(rows: list[dict]) -> list[dict]:
    """Mean (and std over seeds) of the scored metrics per (dataset, noise, auto_calib), plus the
    average over datasets (``dataset = "Avg."``) as in the paper's last column."""
    groups: dict[tuple, list[dict]] = {}
    for r in rows:
        groups.setdefault((r["dataset"], r["noise"], r["auto_calib"]), []).append(r)
    out = []
    for (d, noise, cal), rs in groups.items():
        row = {"dataset": d, "noise": noise, "auto_calib": cal, "seeds": len(rs)}
        scored = [r for r in rs if r.get("scored")]
        if scored:
            for m in ("ate_m", "are_deg", "lagged_ate_m", "smoothed_ate_m", "T_BS_ate_m", "T_BS_are_deg",
                      "t_BM_ate_m", "batch_ate_m", "lagged_over_batch", "smoothed_over_batch"):
                if m not in scored[0]:
                    continue
                v = np.array([r[m] for r in scored], dtype=float)
                row[m], row[m + "_std"] = float(v.mean()), float(v.std())
        else:
            row["ate_m"] = "unscored"
        row["wall_time_s"] = float(np.mean([r["wall_time_s"] for r in rs]))
        out.append(row)
    for noise in (False, True):
        for cal in (False, True):
            rs = [r for r in out if r["noise"] == noise and r["auto_calib"] == cal and isinstance(r["ate_m"], float)]
            if len(rs) > 1:
                out.append({"dataset": "Avg.", "noise": noise, "auto_calib": cal,
                            "ate_m": float(np.mean([r["ate_m"] for r in rs])), "datasets": len(rs)})
    return out
