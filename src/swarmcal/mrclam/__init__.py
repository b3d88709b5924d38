"""UTIAS MR.CLAM: the log reader and the planar (SE(2)) model solved by sliding-window GBP.

This is the paper's real-world experiment (Murai et al., RA-L 2024, "Real-world
Experiments", Table II): ground robots with SE(2) poses and 2D range-bearing
detections, subsampled every ``subsample`` seconds, solved by sliding-window GBP.

Model (mirrors :mod:`swarmcal.team`, in 2D)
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
  :class:`~swarmcal.team.CommunicationModel`. Detections of a robot absent from the log
  (dataset 3's Robot4) are skipped and counted.
* Range-bearing factors carry a robust kernel (default Huber).

Noise (``noise``)
-----------------
``"paper"``: odometry as above, range-bearing (0.08 m, 2 deg) (``range_sigma`` /
``bearing_sigma_deg`` override the latter). ``"fitted"`` (default): a pilot solve of the first
``fit_seconds`` (240 s) with the paper's values, with a random ``fit_holdout`` (25%) of the
landmark detections left out; each robot's range and bearing sigmas are the robust scales
(1.4826 MAD) of the held-out detections' residuals at the pilot's fixed-lag estimates and
calibration (held out, so the fit cannot absorb them), the bearings less each (robot, step)'s
mean over its landmarks, which is the pilot's own heading error and not the camera's
(:func:`sensor_residuals`; a step with one landmark gives no bearing), times ``sqrt(tau)``, ``tau`` the
integrated autocorrelation time of the residual series of each (robot, landmark) pair over
the steps (:func:`correlation_time`, ``fit_correlation``): MR.CLAM's range-bearing errors are
far from white (lag-1 correlation ~0.95 in range, ~0.5 in bearing; the range error depends on
the bearing, +0.25 m at the image edges), so a factor per step carries ~1/tau of the
information a white-noise sigma claims. Odometry keeps the paper's x and y sigmas (3-5x the
odometry's actual error on dataset 6: they absorb its errors' correlation in time, lag-1 ~0.5, the
same way); its heading sigma, whose errors are not so correlated, is measured on the pilot against
the bearings (:func:`odometry_heading_sigma`, ``fit_odometry_heading``): at most the paper's 5 deg,
and the paper's where the bearings are too poor to tell.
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

Clock offsets (``clock_offsets``, issue 28, docs/time.md)
---------------------------------------------------------
Robot ``i``'s clock may read team time ``+ d_i`` (the team clock is the first robot's, ``d_0 = 0``); its
own data share its clock, so its step-k pose sits at its clock time ``t_k`` (team time ``t_k - d_i``).
With ``clock_offsets="estimate"`` each robot gets ``d_i`` in R^1 (a ``Prior`` at 0, std
``clock_offset_std``; the first robot's held at 0), its robot-to-robot detections become
:class:`~swarmcal.sensors.clock.ClockRangeBearing` on ``(T_WS(k), t_WM_g(k), d_o, d_g)``: the target's
marker moved by its commands to its clock time ``s + d_g - d_o`` at the estimates when the factor is
added, and to first order along its velocity beyond; ``d`` is kept by the window like ``T_BS``. Ground
truth stays in team time and is compared at ``t_k - d_i`` (:func:`~swarmcal.mrclam.clock.at_offsets`).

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
moves no pose ``T_WB`` by ``converge_tol`` (0.1) of its standard deviation or more, at most
``max_iters_per_step`` in all. A fixed count leaves the window short of its fixed point
where it matters most: when a robot that has seen few landmarks for a while sees them
again, the whole window must move by tens of cm, which takes many iterations, and its
oldest steps leave the window (their messages folded into the priors) before they get
there. On dataset 6 (seed 0) 10 iterations a step left the oldest pose 1.3 cm (median),
up to 30 cm, from the fixed point of its window, and the fixed-lag ATE 3% above iterating
to convergence. A new step's correction travels back along the window's odometry chain
by one step per iteration (the largest move of an iteration is at the newest step, then
at the next older one, and so on), so a correction reaches the oldest step after about
``window`` iterations. The tolerance was 0.03 (30 iterations a step on average on dataset 6);
0.1 halves them (14.7 a step) and moves the filter, fixed-lag and smoothed ATE by +0.9%,
+1.7% and +0.2% (``docs/performance.md``, "MR.CLAM against GTSAM fixed-lag").
"""

from swarmcal.mrclam.config import PlanarConfig
from swarmcal.mrclam.noise import NoiseModel
from swarmcal.mrclam.output import plot_trajectories, write_mrclam_estimate
from swarmcal.mrclam.problem import PlanarProblem, prepare
from swarmcal.mrclam.reader import (ROBOTS, MrclamError, MrclamLog, groundtruth_at, integrate_odometry, read_mrclam,
                                    subsample_times)
from swarmcal.mrclam.solve import PlanarResult, batch_reference, noise_model, solve_mrclam, solve_problem
from swarmcal.mrclam.table2 import table2, table2_summary
from swarmcal.mrclam.team import PlanarTeam

__all__ = ["ROBOTS", "MrclamError", "MrclamLog", "NoiseModel", "PlanarConfig", "PlanarProblem",
           "PlanarResult", "PlanarTeam", "batch_reference", "groundtruth_at", "integrate_odometry", "noise_model",
           "plot_trajectories", "prepare", "read_mrclam", "solve_mrclam", "solve_problem", "subsample_times",
           "table2", "table2_summary", "write_mrclam_estimate"]
