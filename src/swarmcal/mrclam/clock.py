"""Clock offsets of a planar team (issue 28, docs/time.md): the coarse search that starts them, the
targets' motion through them, and the ground truth at a robot's own clock.

Robot ``i``'s clock reads team time ``+ d_i`` (``d_0 = 0``: the first robot's clock is the team's); its
step-k pose sits at its clock time ``t_k``, team time ``t_k - d_i``. The factor is
:class:`~swarmcal.sensors.clock.ClockRangeBearing`; GBP refines the offsets from where
:func:`search_offsets` puts them, beyond the reach of its gradient (a second or more: the residual of a
detection is periodic-ish in the offset along a robot's path, and flat where the target stands still).
"""

from __future__ import annotations

import math
from dataclasses import replace

import numpy as np

from swarmcal.factors import range_bearing_point
from swarmcal.mrclam.config import CLOCK_SEARCH_CAP, CLOCK_SEARCH_SIGMA, CLOCK_SEARCH_STEP
from swarmcal.mrclam.problem import PlanarProblem, _act, motion_between
from swarmcal.mrclam.reader import groundtruth_at


def at_offsets(problem: PlanarProblem, offsets: np.ndarray) -> PlanarProblem:
    """``problem`` with its ground truth and ground-truth start poses sampled at each robot's clock:
    robot ``i``'s step ``k`` at team time ``t_k - offsets[i]`` (``offsets (N,)`` s)."""
    offsets = np.asarray(offsets, dtype=float)
    gt = problem.groundtruth.copy()
    start = problem.start.copy()
    for i, truth in enumerate(problem.truth or []):
        if truth is not None:
            gt[i] = groundtruth_at(truth, problem.times - offsets[i])
            if problem.start_source[i] == "groundtruth" and np.isfinite(gt[i, 0]).all():
                start[i] = gt[i, 0]
    return replace(problem, groundtruth=gt, start=start, clock_offset=offsets.copy())


def command_at(odom, t: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The commands ``(v m/s, w rad/s)`` each ``(M,)`` in force at times ``t (M,)`` (each held until the
    next; nothing moves outside the log's span)."""
    i = np.searchsorted(odom.t, t, side="right") - 1
    inside = (i >= 0) & (t <= odom.t[-1])
    i = np.clip(i, 0, len(odom.t) - 1)
    return np.where(inside, odom.v[i], 0.0), np.where(inside, odom.w[i], 0.0)


def marker_motion(odom, t0: float | np.ndarray, t: np.ndarray, t_BM: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """A marker ``t_BM (M, 2)`` on a robot driven by ``odom``: its displacement ``(M, 2)`` from ``t0`` (scalar
    or ``(M,)``) to ``t (M,)`` and its velocity ``(M, 2)`` m/s at ``t``, both in the base frame at ``t0``."""
    delta = motion_between(odom, np.broadcast_to(np.asarray(t0, dtype=float), t.shape).copy(), t)
    v, w = command_at(odom, t)
    c, s = np.cos(delta[:, 2]), np.sin(delta[:, 2])
    vb = np.stack([v - w * t_BM[:, 1], w * t_BM[:, 0]], axis=-1)          # in B(t)
    return _act(delta, t_BM) - t_BM, np.stack([c * vb[:, 0] - s * vb[:, 1], s * vb[:, 0] + c * vb[:, 1]], -1)


def _track(problem: PlanarProblem, poses: np.ndarray, j: int, steps: int, h: float) -> tuple[np.ndarray, ...]:
    """Robot ``j``'s marker in the world on a dense grid ``h`` s apart over its first ``steps`` steps: each
    step's pose of ``poses (N, K, 3)`` moved by its odometry through the step. Returns (t, x, y)."""
    times, odom = problem.times[:steps], problem.commands[j]
    per = max(1, int(round((times[1] - times[0]) / h))) if steps > 1 else 1
    frac = np.arange(per) / per
    k = np.repeat(np.arange(steps - 1), per)
    t = times[k] + np.tile(frac, steps - 1) * (times[1] - times[0])
    move = motion_between(odom, times[k], t)
    pose = np.concatenate([_act(poses[j, k], move[:, :2]), (poses[j, k, 2] + move[:, 2])[:, None]], axis=1)
    m = _act(pose, np.broadcast_to(problem.t_BM0[j], (len(t), 2)))
    ok = np.isfinite(m).all(axis=1)
    return t[ok], m[ok, 0], m[ok, 1]


def pair_costs(problem: PlanarProblem, poses: np.ndarray, steps: int, grid: np.ndarray,
               cap: float = CLOCK_SEARCH_CAP) -> tuple[np.ndarray, np.ndarray]:
    """The robust cost of every ordered pair's detections against relative offsets: ``cost (N, N, G)``,
    for observer ``o`` and target ``g`` the sum over ``o``'s detections of ``g`` in the first ``steps``
    steps of ``min(e^2, cap^2)``, ``e`` (m) the distance between the detected point (through the pilot's
    ``poses (N, K, 3)`` and the calibration guess) and ``g``'s marker at ``g``'s clock ``s + delta`` for each
    ``delta`` of ``grid (G,)`` s (a time outside its track counts ``cap^2``); and their counts ``(N, N)``."""
    d, N = problem.detections, len(problem.robots)
    cost, count = np.zeros((N, N, len(grid))), np.zeros((N, N), dtype=np.int64)
    rows = np.flatnonzero(d.is_robot & (d.step < steps - 1))
    h = CLOCK_SEARCH_STEP / 2
    tracks = {j: _track(problem, poses, j, steps, h) for j in np.unique(d.target[rows])
              if problem.commands[j] is not None}
    for o in range(N):
        mine = rows[d.observer[rows] == o]
        if not len(mine):
            continue
        T_WS = np.concatenate([_act(poses[o, d.step[mine]], problem.T_BS0[o, :2][None]),
                               (poses[o, d.step[mine], 2] + problem.T_BS0[o, 2])[:, None]], axis=1)
        seen = _act(T_WS, range_bearing_point(d.z[mine]))                      # (M, 2) world
        for g in np.unique(d.target[mine]):
            if g not in tracks or not len(tracks[g][0]):
                continue
            sel = d.target[mine] == g
            tt, tx, ty = tracks[g]
            q = d.time[mine][sel][:, None] + grid[None]                        # (M, G) g's clock
            e2 = (np.interp(q, tt, tx) - seen[sel, :1]) ** 2 + (np.interp(q, tt, ty) - seen[sel, 1:]) ** 2
            e2[(q < tt[0]) | (q > tt[-1]) | ~np.isfinite(e2)] = cap ** 2
            cost[o, g] = np.minimum(e2, cap ** 2).sum(axis=0)
            count[o, g] = int(sel.sum())
    return cost, count


def search_offsets(problem: PlanarProblem, poses: np.ndarray, steps: int, reach: float,
                   prior_std: np.ndarray, sweeps: int = 4) -> tuple[np.ndarray, dict]:
    """Each robot's clock offset ``(N,)`` s (the first robot's 0) on a grid over ``[-reach, reach]``: the
    offsets that minimise the robust negative log-likelihood of every robot-to-robot detection of the first
    ``steps`` steps (:func:`pair_costs` over ``2 sigma^2``, sigma :data:`CLOCK_SEARCH_SIGMA`) against ``poses
    (N, K, 3)``, a pilot trajectory that no robot-to-robot detection shaped (so it is the same whatever the
    offsets), plus the offsets' priors N(0, ``prior_std (N,)``). Coordinate descent, one robot at a time on
    the grid with the others held, from all zeros, ``sweeps`` times (a robot whose detections do not tell
    stays near 0, by its prior). Returns the offsets and a report (the pair counts, each robot's cost
    reduction from 0)."""
    N = len(problem.robots)
    step = CLOCK_SEARCH_STEP
    n = int(math.ceil(reach / step))
    grid = step * np.arange(-2 * n, 2 * n + 1)                               # relative offsets d_g - d_o
    cost, count = pair_costs(problem, poses, steps, grid)
    cost /= 2 * CLOCK_SEARCH_SIGMA ** 2
    d = np.zeros(N)
    own = step * np.arange(-n, n + 1)
    prior_std = np.broadcast_to(np.asarray(prior_std, dtype=float), (N,))

    def robot_cost(i: int, di: np.ndarray) -> np.ndarray:   # (len(di),) with the others held at d
        c = 0.5 * (di / prior_std[i]) ** 2
        for j in range(N):
            if j != i:
                c += np.interp(d[j] - di, grid, cost[i, j]) + np.interp(di - d[j], grid, cost[j, i])
        return c

    for _ in range(sweeps):
        for i in range(1, N):
            c = robot_cost(i, own)
            if c.max() - c.min() > 0:
                best = int(np.argmin(c))
                d[i] = own[best]
                if 0 < best < len(own) - 1:     # a parabola through the grid minimum and its neighbours
                    a, b, e = c[best - 1], c[best], c[best + 1]
                    curve = a - 2 * b + e
                    if curve > 0:
                        d[i] += step * 0.5 * (a - e) / curve
    gain = [float(robot_cost(i, np.array([0.0]))[0] - robot_cost(i, d[i:i + 1])[0]) for i in range(N)]
    return d, {"pairs": count.tolist(), "nll_reduction": gain, "reach_s": reach, "grid_s": step,
               "steps": int(steps)}
