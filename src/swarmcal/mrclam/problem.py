"""Preparation of a MR.CLAM log: step grid, odometry, ground truth, calibration guess, start poses
and detections attached to steps (the package docstring gives the model)."""

from __future__ import annotations

import math
from dataclasses import dataclass, fields

import numpy as np

from swarmcal.factors import range_bearing, range_bearing_point
from swarmcal.lie import SE2, wrap_angle
from swarmcal.mrclam.config import (CALIBRATION_NOISE, ODOMETRY_GRADIENT_STEP, START_SIGMA_GROUNDTRUTH,
                                    START_SIGMA_LANDMARKS, START_SIGMA_LANDMARKS_UNKNOWN, PlanarConfig)
from swarmcal.mrclam.reader import ROBOTS, MrclamError, MrclamLog, groundtruth_at, integrate_odometry, subsample_times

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
    #: UWB: the tags (:class:`swarmcal.io.Tags`, robot indices, positions (A, 2)) and the ranges attached to
    #: steps (:class:`swarmcal.sensors.Observations`, ``t`` the step) with ``range_motion (M, 2, 3)``, the
    #: observer's and the target's base motion from the step time to the range's (dx, dy, dtheta)
    tags: object = None
    ranges: object = None
    range_motion: np.ndarray | None = None
    #: the robots' ground-truth logs (:class:`~swarmcal.mrclam.reader.GroundTruth`, team time; None where
    #: none), from which :func:`swarmcal.mrclam.clock.at_offsets` samples ``groundtruth`` at a robot's clock
    truth: list | None = None
    #: each robot's clock offset (s) that ``groundtruth`` and ``start`` were sampled at, and the initial
    #: value of its estimate (:mod:`swarmcal.mrclam.clock`)
    clock_offset: np.ndarray | None = None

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
    p_B = _act(T_BS0, range_bearing_point(z))                 # in B(t_m)
    return range_bearing(_act_inverse(T_BS0, _act(delta, p_B)))


def prepare(log: MrclamLog, config: PlanarConfig) -> PlanarProblem:
    """Step grid, odometry, ground truth, calibration guess, start poses and detections of ``log``.

    The team is ``log.team``; of a robot whose files were not read (another robot's process) only
    its index is known: zero odometry, no ground truth, no detections, and its motion within a
    step is not removed from detections of it (``shift_target``; exact when ``t_BM0 = 0``)."""
    robots = sorted(log.team)
    index = {s: i for i, s in enumerate(robots)}
    N = len(robots)
    times = subsample_times(log, config.subsample)
    K = len(times)
    odo = np.zeros((N, K - 1, 3))
    gt = np.full((N, K, 3), np.nan)
    for i, s in enumerate(robots):
        r = log.robots.get(s)
        if r is not None:
            odo[i] = integrate_odometry(r.odometry.t, r.odometry.v, r.odometry.w, times)
        if r is not None and r.groundtruth is not None:
            gt[i] = groundtruth_at(r.groundtruth, times)
    T_BS0, t_BM0 = calibration_guess(N, config.calib_noise, config.seed)
    lm = log.landmarks
    lm_index = {int(s): j for j, s in enumerate(lm.subject)}

    skipped = {"unknown_barcode": int(sum(log.skipped_barcodes.values())), "absent_robot": 0,
               "outside_steps": 0, "unknown_subject": 0, "self": 0}
    parts = []
    for i, s in enumerate(robots):
        if s not in log.robots:
            continue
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
            if robots[j] not in log.robots:
                continue
            sel = det.is_robot & (det.target == j)
            det.delta_target[sel] = motion_between(log.robots[robots[j]].odometry, times[det.step[sel]],
                                                   det.time[sel])

    start, start_sigma, source = np.zeros((N, 3)), np.zeros((N, 2)), []
    fit = None
    for i in range(N):
        if robots[i] not in log.robots:
            source.append("not read")
            continue
        use_gt = config.start in ("auto", "groundtruth") and np.isfinite(gt[i, 0]).all()
        if config.start == "groundtruth" and not use_gt:
            raise MrclamError(f"{log.name}: Robot{robots[i]} has no ground truth at the first step")
        if use_gt:
            start[i], start_sigma[i] = gt[i, 0], START_SIGMA_GROUNDTRUTH
            source.append("groundtruth")
        else:
            if fit is None:
                fit = landmark_start(log, times, T_BS0)
            start[i] = fit[0][i]
            start_sigma[i] = START_SIGMA_LANDMARKS if config.landmarks == "anchors" else START_SIGMA_LANDMARKS_UNKNOWN
            source.append(fit[1][i])
    tags, ranges, range_motion = attach_ranges(log, robots, times, lm_index, config, skipped)
    return PlanarProblem(name=log.name, robots=robots, times=times, odometry=odo,
                         commands=[log.robots[s].odometry if s in log.robots else None for s in robots],
                         groundtruth=gt,
                         landmark_subjects=lm.subject.copy(), landmark_positions=lm.position.copy(),
                         landmark_std=lm.std.copy(), T_BS0=T_BS0, t_BM0=t_BM0, start=start,
                         start_sigma=start_sigma, start_source=source, detections=det, skipped=skipped,
                         tags=tags, ranges=ranges, range_motion=range_motion,
                         truth=[log.robots[s].groundtruth if s in log.robots else None for s in robots],
                         clock_offset=np.zeros(N))


#: Range noise (m) where neither the input nor the data's own fit gives one (a pair of too few ranges).
DEFAULT_RANGE_SIGMA = 0.1


def attach_ranges(log: MrclamLog, robots: list[int], times: np.ndarray, lm_index: dict[int, int],
                  config: PlanarConfig, skipped: dict[str, int]):
    """``(tags, ranges, range_motion)`` of :class:`PlanarProblem` from the log's UWB tags and timed ranges
    (None each without): each range attached to the step at or before it (as detections are), its ends
    resolved to (robot index, tag slot) or a landmark, its sigma given or fitted per pair from the data
    (:func:`~swarmcal.sensors.range.fitted_sigma`); ranges outside the steps are counted in ``skipped``."""
    from swarmcal.io import Tags
    from swarmcal.sensors import Observations
    from swarmcal.sensors.range import fitted_sigma

    if log.tags is None or log.ranges is None:
        return None, None, None
    index = {s: i for i, s in enumerate(robots)}
    t = log.tags
    tags = Tags(np.array([index[int(s)] for s in t.robot], dtype=np.int64), list(t.ids), np.asarray(t.position)[:, :2],
                np.asarray(t.sigma, float), np.asarray(t.offset_sigma, float))
    slots = tags.slots(len(robots))
    tag_of = {tid: (int(r), int(k)) for tid, r, k in zip(tags.ids, tags.robot, slots)}
    r = log.ranges
    step = np.searchsorted(times, r.t, side="right") - 1
    inside = (step >= 0) & (r.t <= times[-1] + config.subsample)
    skipped["range_outside_steps"] = int((~inside).sum())
    step, rt = step[inside], r.t[inside]
    source, target = r.source[inside].copy(), r.target[inside].copy()
    flip = np.array([a not in tag_of for a in source], dtype=bool)   # from a landmark to a tag: the tag observes
    source[flip], target[flip] = target[flip], r.source[inside][flip]
    observer, observer_tag = (np.array([tag_of[s][j] for s in source], dtype=np.int64) for j in (0, 1))
    is_tag = np.array([g in tag_of for g in target], dtype=bool)
    tgt = np.array([tag_of[g][0] if ok else -1 for g, ok in zip(target, is_tag)], dtype=np.int64)
    tgt_tag = np.array([tag_of[g][1] if ok else -1 for g, ok in zip(target, is_tag)], dtype=np.int64)
    landmark = np.array([-1 if ok else lm_index[int(log.landmark_names[g])] for g, ok in zip(target, is_tag)],
                        dtype=np.int64)
    z, sigma = r.range[inside], r.sigma[inside].copy()
    pairs, pair = np.unique(np.stack([source, target]).astype(str), axis=1, return_inverse=True)
    fit = fitted_sigma(rt, z, pair.ravel())
    sigma = np.where(np.isfinite(sigma), sigma, fit[pair.ravel()])
    sigma = np.where(np.isfinite(sigma) & (sigma > 0), sigma, DEFAULT_RANGE_SIGMA)
    motion = np.zeros((len(z), 2, 3))
    for end, who in ((0, observer), (1, tgt)):
        for i in np.unique(who[who >= 0]):
            sel = who == i
            if robots[i] in log.robots:
                motion[sel, end] = motion_between(log.robots[robots[i]].odometry, times[step[sel]], rt[sel])
    ranges = Observations(step, observer, tgt, z[:, None], sigma[:, None], landmark, observer_tag, tgt_tag)
    order = np.argsort(step, kind="stable")   # Observations sorts by step the same way
    return tags, ranges, motion[order]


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
    out = det.select(first)
    out.time = group_median(det.time, first)
    out.z, out.z_raw = (np.column_stack([group_median(v[:, c], first) for c in range(v.shape[1])])
                        for v in (det.z, det.z_raw))
    out.delta_target = np.zeros((len(first), 3))
    resort = np.lexsort((out.time, out.observer, out.step))
    return out.select(resort)


def group_median(v: np.ndarray, first: np.ndarray) -> np.ndarray:
    """Medians ``(G,)`` of the runs of ``v (M,)`` that start at ``first (G,)`` (ascending, ``first[0] = 0``),
    as ``np.median`` of each run (the mean of the two middle values of an even run)."""
    n = np.diff(np.r_[first, len(v)])
    run = np.repeat(np.arange(len(first)), n)
    s = v[np.lexsort((v, run))]                      # sorted within each run
    lo, hi = first + (n - 1) // 2, first + n // 2
    return (s[lo] + s[hi]) / 2.0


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
    rounds; the pairs drawn, where there are more, from a generator of the robot's own, so that a robot
    fits its start in its own process as the whole team's solve does). A fit needs three inliers
    spanning ``min_separation``. The horizon doubles, up
    to ``max_horizon``, until one is found (short horizons keep the dead-reckoning drift
    small); a robot without one starts at the landmarks' centroid facing +x (``"origin"``).
    """
    robots = sorted(log.team)
    lm = log.landmarks
    lm_index = {int(s): j for j, s in enumerate(lm.subject)}
    out, sources = np.zeros((len(robots), 3)), []
    for i, s in enumerate(robots):
        rng = np.random.default_rng((0, int(s)))   # each robot its own draws: its fit is the same in its process
        if s not in log.robots:
            sources.append("not read")
            continue
        r = log.robots[s]
        m = r.measurements
        best, h = None, horizon
        while best is None and h <= max_horizon:
            sel = (m.t >= times[0]) & (m.t <= times[0] + h) & np.isin(m.subject, list(lm_index))
            h *= 2.0
            if sel.sum() < 3:
                continue
            delta = motion_between(r.odometry, np.full(sel.sum(), times[0]), m.t[sel])
            p_S = range_bearing_point(np.stack([m.range[sel], m.bearing[sel]], axis=-1))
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
