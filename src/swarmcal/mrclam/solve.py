"""Sliding-window GBP solve of a MR.CLAM log, its batch-LM reference, results and metrics."""

from __future__ import annotations

import math
import resource
import time
from dataclasses import dataclass, replace
from typing import Callable

import numpy as np

from swarmcal.evaluation import planar_errors
from swarmcal.lie import SE2, wrap_angle
from swarmcal.mrclam.config import CLOCK_SEARCH_STD, DEG, FITTED_ODOMETRY_HEADING_FLOOR, ODOMETRY_RECENTRE_SOLVES, PlanarConfig
from swarmcal.mrclam.clock import at_offsets, command_at, search_offsets
from swarmcal.mrclam.noise import (NoiseModel, _robust_scale, correlation_time, fit_noise, landmark_residuals,
                                  odometry_heading_sigma)
from swarmcal.mrclam.problem import PlanarProblem, _compose, prepare
from swarmcal.mrclam.reader import MrclamLog
from swarmcal.mrclam.team import PlanarTeam
from swarmcal.team import OUTPUTS
from swarmcal.team import run as run_team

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
    whole log smoothed at the end by back-substitution (:meth:`~swarmcal.team.TeamGraph.smoothed`;
    None when the window kept no conditionals). ``pose_covariance``: per output ("filter",
    "lagged", "smoothed" where it was smoothed) the recorded covariances ``(N, K, 3, 3)`` of
    ``T_WB`` in its right tangent (x, y, theta) (:class:`~swarmcal.team.Run`): the configured method's
    for the outputs of :func:`covariance_outputs`, the beliefs' for the others.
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
    pose_covariance: dict[str, np.ndarray] | None = None
    #: UWB: the tags' calibration ``(A, 3)`` [t_BA x, y, range offset] of ``tag_list`` (the problem's
    #: :class:`~swarmcal.io.Tags`, robot indices)
    tags: np.ndarray | None = None
    tag_list: object = None
    #: clock offsets (s, robot index order; the first robot's 0, docs/time.md): the final estimate ``(N,)``,
    #: its beliefs' std ``(N,)`` and the estimate after each step ``(K, N)``; zeros and None when not estimated
    clock_offset: np.ndarray | None = None
    clock_offset_sigma: np.ndarray | None = None
    clock_offset_history: np.ndarray | None = None

    def team_times(self) -> np.ndarray:
        """``(N, K)``: the team time (s) of each robot's step poses, ``times - clock_offset[i]``."""
        d = np.zeros(len(self.robots)) if self.clock_offset is None else np.nan_to_num(self.clock_offset)
        return self.times[None, :] - d[:, None]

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


def mrclam_metrics(problem: PlanarProblem, poses: np.ndarray, lagged: np.ndarray, T_BS, t_BM, dr,
             smoothed: np.ndarray | None = None) -> dict | None:
    if not problem.has_groundtruth:
        return None
    gt = problem.groundtruth
    out = planar_errors(poses, gt)
    lag = planar_errors(lagged, gt)
    out["lagged_T_WB_ate_m"], out["lagged_T_WB_are_deg"] = lag["T_WB_ate_m"], lag["T_WB_are_deg"]
    if smoothed is not None:
        smooth = planar_errors(smoothed, gt)
        out["smoothed_T_WB_ate_m"], out["smoothed_T_WB_are_deg"] = smooth["T_WB_ate_m"], smooth["T_WB_are_deg"]
    out["dead_reckoning_T_WB_ate_m"] = planar_errors(dr, gt)["T_WB_ate_m"]
    out["T_BS_ate_m"] = float(np.sqrt(np.mean(np.sum(T_BS[:, :2] ** 2, -1))))
    out["T_BS_are_deg"] = float(np.rad2deg(np.sqrt(np.mean(wrap_angle(T_BS[:, 2]) ** 2))))
    out["t_BM_ate_m"] = float(np.sqrt(np.mean(np.sum(t_BM ** 2, -1))))
    return out


def solve_problem(problem: PlanarProblem, config: PlanarConfig, noise: NoiseModel,
                  progress: Callable | None = None, steps: int | None = None,
                  local: np.ndarray | None = None) -> PlanarResult:
    """Sliding-window GBP over the first ``steps`` steps (all by default) of a prepared problem;
    ``local (N,) bool``: solve only these robots' sub-graphs (the others' rows are NaN)."""
    K = len(problem.times) if steps is None else min(steps, len(problem.times))
    N = len(problem.robots)
    team = PlanarTeam(problem, config, noise, local=local)
    W = config.window
    run = run_team(team, K, config, progress, problem.name, outputs=covariance_outputs(config),
                   on_step=(lambda t, k: t.record_clock()) if team.clocked else None)

    def xytheta(poses: np.ndarray | None) -> np.ndarray | None:   # (n_local, K, 3, 3) -> (N, K, 3)
        if poses is None:
            return None
        out = np.full((N, K, 3), np.nan)
        out[team.mine] = SE2.as_xytheta(poses.reshape(-1, 3, 3)).reshape(len(team.mine), K, 3)
        return out

    poses, lagged, smoothed = xytheta(run.filter), xytheta(run.lagged), xytheta(run.smoothed)
    step_time, rss, iters, wall = run.step_time_s, run.rss_mib, run.iterations, run.wall_time_s
    T_BS, t_BM = (_scatter(a, team.mine, N) for a in team.calibration_xytheta())
    offset, offset_sigma = (_scatter(a, team.mine, N) for a in team.clock_offsets())
    p = at_offsets(problem, offset) if team.clocked else problem   # the truth at each robot's clock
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
        "ranges": None if p.ranges is None else {"used": team.used.get("range", 0), "sigma_m_median":
                                                 float(np.median(p.ranges.sigma)) if len(p.ranges) else None},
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
                        metrics=mrclam_metrics(sub, poses, lagged, T_BS, t_BM, dr, smoothed),
                        odometry_calibration=_scatter(team.odometry_calibration(), team.mine, N),
                        pose_covariance={"filter": run.filter_cov, "lagged": run.lagged_cov}
                        | ({} if run.smoothed_cov is None else {"smoothed": run.smoothed_cov}),
                        tags=None if p.tags is None else team.tag_values(p.tags), tag_list=p.tags,
                        clock_offset=offset, clock_offset_sigma=offset_sigma,
                        clock_offset_history=np.array(team.clock_history) if team.clocked else None)


def clock_start(problem: PlanarProblem, config: PlanarConfig, steps: int | None = None) -> tuple[PlanarProblem, dict]:
    """The problem at the coarse clock offsets of :func:`~swarmcal.mrclam.clock.search_offsets` (its ground
    truth and start at each robot's clock, the offsets' initial values) and the search's report: a pilot
    solve of the first ``config.clock_search_seconds`` with the landmark detections only (the paper's
    noise, smoothed), whose trajectories no clock offset shapes, then the
    search over ``[-clock_search, clock_search]`` s. ``clock_search = 0``: no search, the offsets start at 0."""
    std = np.broadcast_to(np.asarray(config.clock_offset_std, dtype=float), (len(problem.robots),))
    if config.clock_search == 0:
        return start_spread(at_offsets(problem, np.zeros(len(problem.robots))), std), {"reach_s": 0.0}
    t0 = time.perf_counter()
    K = len(problem.times) if steps is None else min(steps, len(problem.times))
    pilot_steps = max(2, min(K, int(round(config.clock_search_seconds / config.subsample)) + 1))
    det = problem.detections
    schedule = replace(config, covariance="beliefs", final_iters=0, clock_offsets="off")
    pilot = solve_problem(replace(problem, detections=det.select(~det.is_robot)), schedule,
                          NoiseModel.paper(len(problem.robots), config.subsample), steps=pilot_steps)
    poses = pilot.poses_lagged if pilot.poses_smoothed is None else pilot.poses_smoothed
    d, report = search_offsets(problem, poses, pilot_steps, config.clock_search, std)
    report["time_s"] = time.perf_counter() - t0
    report["offsets_s"] = d.tolist()
    return start_spread(at_offsets(problem, d), np.minimum(std, CLOCK_SEARCH_STD)), report


def start_spread(problem: PlanarProblem, std: np.ndarray) -> PlanarProblem:
    """``problem`` with the first-pose prior of each robot started at its ground truth widened by its motion
    over its clock offset's uncertainty ``std (N,)`` s: the truth is in team time, the pose at the robot's
    clock, so the prior's position sigma grows by ``|v| std`` and its heading sigma by ``|w| std`` (``v``,
    ``w`` its commands at the first step; the first robot's clock is the team's)."""
    sigma = problem.start_sigma.copy()
    for i in range(1, len(problem.robots)):
        if problem.start_source[i] == "groundtruth" and problem.commands[i] is not None:
            v, w = command_at(problem.commands[i], problem.times[:1])
            sigma[i] = np.hypot(sigma[i], [abs(v[0]) * std[i], abs(w[0]) * std[i]])
    return replace(problem, start_sigma=sigma)


def covariance_outputs(config: PlanarConfig) -> tuple[str, ...]:
    """The outputs whose covariances the solve computes by ``config.covariance`` (``config.step_covariances``):
    all three, or the written one (and the lagged ones that stand in for a smoothed output without
    conditionals, :meth:`~swarmcal.team.Run.covariance`)."""
    if config.step_covariances == "all":
        return OUTPUTS
    stand_in = config.output == "smoothed" and config.window is not None and not config.keeps_conditionals
    return (config.output,) + (("lagged",) if stand_in else ())


def _scatter(rows: np.ndarray, mine: np.ndarray, N: int) -> np.ndarray:
    """Rows ``(n_local, ...)`` of the robots ``mine`` into ``(N, ...)``, NaN elsewhere."""
    out = np.full((N,) + rows.shape[1:], np.nan)
    out[mine] = rows
    return out


#: ``max_iters_per_step`` of the noise fit's pilot solve (``0``: exactly ``iters_per_step`` a step, the
#: fixed schedule; ``None``: the config's own, iterating each step to convergence). The fit takes robust
#: scales of residuals, which do not need converged poses: on dataset 6 the fixed schedule fits sigmas
#: within 6% of the converged pilot's in a quarter of the time (docs/performance.md).
PILOT_MAX_ITERS_PER_STEP: int | None = 0
#: ``iters_per_step`` of the pilot solve (``None``: the config's)
PILOT_ITERS_PER_STEP: int | None = None


def noise_model(problem: PlanarProblem, config: PlanarConfig, steps: int | None = None,
                local: np.ndarray | None = None) -> NoiseModel:
    """The noise model of ``config.noise``: the paper's, or fitted on a pilot solve (:func:`fit_noise`)
    of the first ``config.fit_seconds`` (of the first ``steps`` steps when given) of the robots
    ``local`` (default all), on the schedule of :data:`PILOT_MAX_ITERS_PER_STEP` without final
    iterations, with the lagged output and the beliefs' covariances (the fit uses neither the
    smoothed poses nor covariances). With ``fit_odometry_heading`` the odometry's heading sigma is
    measured on the pilot too (:func:`odometry_heading_sigma`, on every landmark detection), at
    least :data:`FITTED_ODOMETRY_HEADING_FLOOR` and at most the paper's; the paper's where it
    cannot be measured. A log without landmark detections (UWB or range-only: nothing to fit on) gets
    the paper's without a pilot."""
    paper = NoiseModel.paper(len(problem.robots), config.subsample)
    if config.range_sigma is not None:
        paper.range_bearing[:, 0] = config.range_sigma
    if config.bearing_sigma_deg is not None:
        paper.range_bearing[:, 1] = config.bearing_sigma_deg * DEG
    if config.noise == "paper":
        return paper
    if config.noise == "given":
        sigma = np.asarray(config.range_bearing_sigma, dtype=float)
        if sigma.shape != paper.range_bearing.shape or not (sigma > 0).all():
            raise ValueError(f"range_bearing_sigma must be positive (range, bearing) pairs, one per robot "
                             f"({len(problem.robots)}), got shape {sigma.shape}")
        return NoiseModel(config.odometry_sigmas(), sigma, "given")
    if config.noise != "fitted":
        raise ValueError(f"unknown noise {config.noise!r}; expected 'paper' or 'fitted'")
    if problem.detections.is_robot.all():
        return paper
    K = len(problem.times) if steps is None else min(steps, len(problem.times))
    pilot_steps = max(2, min(K, int(round(config.fit_seconds / config.subsample)) + 1))
    det = problem.detections
    N = len(problem.robots)
    key = ((det.step * N + det.observer) * 2 + det.is_robot) * 1000 + det.target
    groups, member = np.unique(key, return_inverse=True)
    rng = np.random.default_rng((config.seed, 2))
    hold = (rng.random(len(groups)) < config.fit_holdout)[member] & ~det.is_robot
    used = replace(problem, detections=det.select(~hold))
    most, least = PILOT_MAX_ITERS_PER_STEP, PILOT_ITERS_PER_STEP
    # the fit reads the fixed-lag poses only: no conditionals, the beliefs' covariances, no final iterations
    schedule = replace(config, output="lagged", covariance="beliefs", final_iters=0,
                       iters_per_step=config.iters_per_step if least is None else least,
                       max_iters_per_step=config.max_iters_per_step if most is None else most)
    pilot = solve_problem(used, schedule, paper, steps=pilot_steps, local=local)
    steps_fit = np.arange(pilot_steps)
    tau = correlation_time(used, pilot, steps_fit) if config.fit_correlation else None
    model = fit_noise(replace(problem, detections=det.select(hold)), pilot, steps_fit, tau=tau)
    model.tau = None if tau is None else tau.tolist()
    heading = (odometry_heading_sigma(problem, pilot, steps_fit, config.shift_measurements)
               if config.fit_odometry_heading else math.nan)
    if math.isfinite(heading):   # the fit only narrows the paper's sigma
        model.odometry[2] = min(max(heading, FITTED_ODOMETRY_HEADING_FLOOR), paper.odometry[2])
    return model


def solve_mrclam(log: MrclamLog, config: PlanarConfig | None = None, progress: Callable | None = None,
                 steps: int | None = None) -> PlanarResult:
    """Sliding-window GBP localisation and auto-calibration of a MR.CLAM log.

    ``progress(iterable, total, desc)`` wraps the step loop; ``steps`` limits the solve to the
    first steps (a slice of the log). ``stats["fit_time_s"]`` is the pilot solve's time for
    ``noise="fitted"`` (included in ``wall_time_s``).
    """
    config = config or PlanarConfig()
    return fit_and_solve(prepare(log, config), config, progress, steps, log.warnings)


def fit_and_solve(problem: PlanarProblem, config: PlanarConfig, progress: Callable | None = None,
                  steps: int | None = None, warnings: list[str] = (),
                  odometry_sigma: np.ndarray | None = None) -> PlanarResult:
    """:func:`noise_model` (its odometry sigmas replaced by ``odometry_sigma (3,)`` when given), then
    :func:`solve_problem`; the fit's time is in ``stats["fit_time_s"]`` and in ``wall_time_s``."""
    t0 = time.perf_counter()
    search = None
    if config.clock_offsets == "estimate":
        problem, search = clock_start(problem, config, steps)
    noise = noise_model(problem, config, steps)
    if odometry_sigma is not None:
        noise.odometry = np.asarray(odometry_sigma, dtype=float)
    fit_time = time.perf_counter() - t0
    result = solve_problem(problem, config, noise, progress, steps)
    result.stats["fit_time_s"] = fit_time
    result.stats["wall_time_s"] += fit_time
    result.stats["reader_warnings"] = list(warnings)
    if search is not None:
        result.stats["clock_search"] = search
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
        calib = team.calibration_xytheta()
        odo = team.odometry_calibration() if config.odometry_calibration else None
    wall = time.perf_counter() - start
    T_BS, t_BM = team.calibration_xytheta()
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
                        poses_lagged=init, poses_smoothed=init, T_BS=T_BS, t_BM=t_BM, T_BS0=problem.T_BS0.copy(),
                        t_BM0=problem.t_BM0.copy(), groundtruth=problem.groundtruth[:, :K].copy(),
                        dead_reckoning=dr, landmark_positions=problem.landmark_positions.copy(),
                        landmark_estimates=team.landmark_estimates(), noise=noise, config=batch_config, stats=stats,
                        metrics=mrclam_metrics(sub, init, init, T_BS, t_BM, dr),
                        odometry_calibration=team.odometry_calibration())


def _pad(poses: np.ndarray, K: int) -> np.ndarray:
    """``(N, k, 3)`` -> ``(N, K, 3)`` padded with NaN (steps never added)."""
    out = np.full((poses.shape[0], K, 3), np.nan)
    out[:, : poses.shape[1]] = poses
    return out
