"""Solve a bag: 2D by the MR.CLAM model (:func:`~swarmcal.mrclam.solve_mrclam`), 3D by
:func:`~swarmcal.team.solve`.

2D: ``step`` is the model's ``subsample``; ``[noise]`` replaces the fitted noise by the given
sigmas (unset ones: the paper's); ``start`` per robot: "groundtruth" (the first step's ground
truth, sigma 0.01 m / 1 deg), "landmarks" (fitted to the first landmark detections, as
``swarmcal mrclam --start-prior landmarks``) or an explicit pose (sigma ``start_std``, default 0.01 m / 1 deg).
"""

from __future__ import annotations

import math
from dataclasses import replace
from typing import Callable

import numpy as np

from swarmcal.mrclam.config import (CLOCK_OFFSET_STD, START_SIGMA_GROUNDTRUTH, START_SIGMA_LANDMARKS, START_SIGMA_LANDMARKS_UNKNOWN,
                                    PlanarConfig)
from swarmcal.mrclam.problem import PlanarProblem, landmark_start, prepare
from swarmcal.mrclam.reader import MrclamError, MrclamLog
from swarmcal.mrclam.solve import PlanarResult, fit_and_solve, solve_mrclam
from swarmcal.ros.topics import TopicMap, TopicsError


def planar_config(topics: TopicMap, base: PlanarConfig | None = None) -> PlanarConfig:
    """``base`` (default: the MR.CLAM defaults) with the bag's step, noise, start mode and clock offsets'
    prior stds (``[[robot]] clock_offset_std``, :data:`~swarmcal.mrclam.config.CLOCK_OFFSET_STD` where absent)."""
    from swarmcal.ros.bag import subject_numbers

    subjects = subject_numbers(topics)[0]     # the problem's robots are these, sorted
    std = [CLOCK_OFFSET_STD if r.clock_offset_std is None else r.clock_offset_std
           for _, r in sorted(zip(subjects, topics.robots), key=lambda x: x[0])]
    cfg = replace(base or PlanarConfig(), subsample=topics.step, clock_offset_std=std)
    n = topics.noise
    if n.given:
        cfg = replace(cfg, noise="paper", range_sigma=n.range,
                      bearing_sigma_deg=None if n.bearing is None else math.degrees(n.bearing))
    starts = {r.start if isinstance(r.start, str) else "pose" for r in topics.robots}
    return replace(cfg, start=starts.pop() if len(starts) == 1 and starts <= {"groundtruth", "landmarks"} else "auto")


def solve_planar(log: MrclamLog, topics: TopicMap, config: PlanarConfig,
                 progress: Callable | None = None, steps: int | None = None) -> PlanarResult:
    """Solve the log of a 2D bag (:func:`~swarmcal.ros.bag.planar_log`) with ``config`` from
    :func:`planar_config`. When every robot starts the same way and ``[noise]`` gives no odometry
    sigma this is :func:`~swarmcal.mrclam.solve_mrclam` itself; otherwise the same steps with the
    start poses and odometry sigma of the topic map. ``stats["robot_ids"]`` holds the ids."""
    n = topics.noise
    try:
        if config.start != "auto" and n.odometry is None:
            result = solve_mrclam(log, config, progress=progress, steps=steps)
        else:
            result = _solve_custom(log, topics, config, progress, steps)
    except MrclamError as exc:   # e.g. start = "groundtruth" without it
        raise TopicsError(str(exc)) from None
    result.stats["robot_ids"] = [r.id for r in topics.robots]
    return result


def _solve_custom(log: MrclamLog, topics: TopicMap, config: PlanarConfig, progress, steps) -> PlanarResult:
    # [noise] given: the paper's with its sigmas
    return fit_and_solve(prepare_planar(log, topics, config), config, progress, steps, log.warnings,
                         topics.noise.odometry)


def prepare_planar(log: MrclamLog, topics: TopicMap, config: PlanarConfig) -> PlanarProblem:
    """:func:`~swarmcal.mrclam.prepare` of a 2D bag's log with each robot's ``start`` of the topic map
    (what :func:`solve_planar` solves; for other solvers on the same data)."""
    problem = prepare(log, config)
    fit = None
    for i, r in enumerate(topics.robots):
        if isinstance(r.start, str) and r.start == "groundtruth":
            if not np.isfinite(problem.groundtruth[i, 0]).all():
                raise TopicsError(f"{log.name}: robot {r.id} has no ground truth at the first step "
                                  f"({problem.times[0]!r} s) for start = 'groundtruth'")
            problem.start[i], problem.start_sigma[i] = problem.groundtruth[i, 0], START_SIGMA_GROUNDTRUTH
            problem.start_source[i] = "groundtruth"
        elif isinstance(r.start, str):
            if problem.start_source[i] == "groundtruth":
                fit = fit or landmark_start(log, problem.times, problem.T_BS0)
                problem.start[i], problem.start_source[i] = fit[0][i], fit[1][i]
                problem.start_sigma[i] = (START_SIGMA_LANDMARKS if config.landmarks == "anchors"
                                          else START_SIGMA_LANDMARKS_UNKNOWN)
        else:
            problem.start[i], problem.start_sigma[i] = r.start, r.start_std or START_SIGMA_GROUNDTRUTH
            problem.start_source[i] = "topics"
    return problem
