"""GTSAM's incremental fixed-lag smoother on the MR.CLAM problem that ``swarmcal mrclam`` (or ``swarmcal solve
BAG --topics`` of a 2D bag) solves.

    python benchmarks/gtsam_fixed_lag.py /work/shared/data/mrclam/MRCLAM_Dataset6
    python benchmarks/gtsam_fixed_lag.py DIR --lag 30 --relinearize-threshold 0.1 --relinearize-skip 10

The baseline a GTSAM user would write: ``gtsam.IncrementalFixedLagSmoother`` (iSAM2 inside, a lag
of ``--lag`` seconds), one ``update`` per step, the range-bearing factors as Python
``gtsam.CustomFactor``s with analytic Jacobians. It solves the same measurements as
``swarmcal mrclam`` with its defaults: the log prepared by :func:`swarmcal.mrclam.prepare` (step
grid, odometry, detections moved to the step times and merged), the noise model of
:func:`swarmcal.mrclam.noise_model` (fitted by swarmcal's pilot, not timed here), and the same
model in the four-variable form that swarmcal's batch reference solves (no ``T_WS`` / ``t_WM`` and
no soft calibration constraints):

* per robot ``i`` and step ``k`` a ``Pose2`` ``X(i, k)`` = ``T_WB``; per robot ``S(i)`` = ``T_BS``
  (``Pose2``) and ``M(i)`` = ``t_BM`` (``Point2``) with priors at the calibration guess
  (0.05 m / 10 deg), kept in the window for good (their timestamps move with every step);
* per robot its own copy ``L(i, j)`` of each surveyed landmark with a prior at the surveyed
  position (swarmcal's ``landmarks="anchors"``), also kept;
* ``PriorFactorPose2`` on ``X(i, 0)`` (swarmcal's start prior), ``BetweenFactorPose2`` odometry;
* landmark detections on ``(X(o, k), S(o), L(o, j))``, robot detections on ``(X(o, k), S(o),
  X(t, k), M(t))``, residual ``(range - z_r, wrap(bearing - z_b))``, Huber (k = 1.345) on the
  Mahalanobis distance, as swarmcal's.

UWB / camera ranges (``problem.ranges``: a 2D bag's ``[[range]]`` topics, ``--topics``, or a log with
``tags`` and ``ranges``), as swarmcal's ``Range`` / ``LandmarkRange``: per tag ``A(a)`` = ``t_BA``
(``Point2``) and, where it estimates one, ``Bo(a)`` = its range offset (a 1-vector), with the tag's
priors, kept in the window; each range on ``(X(o, k), A(ao), X(g, k), A(ag)[, Bo(ao)][, Bo(ag)])`` or
``(X(o, k), A(ao), L(o, j)[, Bo(ao)])`` with each antenna moved exactly from the step time to the
range's by its base's ``range_motion``, Huber as above, its sigma the problem's (given or fitted).

    python benchmarks/gtsam_fixed_lag.py BAG --topics BAG/TOPICS.toml --steps 301 --noise-from EST/metrics.json

New poses start at the previous step's estimate composed with the odometry (swarmcal's initial
values). Outputs, scored by :func:`swarmcal.evaluation.planar_errors` against the ground truth:
``filter`` (each step's pose right after its update) and ``lagged`` (its estimate at the last
update before it left the window). Prints one JSON line: the smoother's wall and CPU time
(``process_time``; reading, preparation and the noise fit are timed apart, ``prepare_cpu_s``,
``fit_cpu_s``; ``--noise-from`` takes the sigmas a ``swarmcal mrclam`` run fitted instead), the
steps, factors, and both ATEs. With a lag of 30 s and 1 s steps the window holds 31 steps (keys
older than ``t - lag`` leave), swarmcal's ``--window 30`` holds 30.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import time
from pathlib import Path

import gtsam
import numpy as np

from swarmcal.evaluation import planar_errors
from swarmcal.mrclam import PlanarConfig, PlanarProblem, noise_model, prepare, read_mrclam
from swarmcal.mrclam.config import CALIBRATION_NOISE
from swarmcal.mrclam.noise import NoiseModel

DATA = Path("/work/shared/data/mrclam/MRCLAM_Dataset6")
HUBER_K = PlanarConfig().huber_k


def X(i: int, k: int) -> int:
    """Key of robot ``i``'s ``T_WB`` at step ``k``."""
    return gtsam.symbol("x", i * 1_000_000 + k)


def S(i: int) -> int:
    """Key of robot ``i``'s ``T_BS``."""
    return gtsam.symbol("s", i)


def M(i: int) -> int:
    """Key of robot ``i``'s ``t_BM``."""
    return gtsam.symbol("m", i)


def L(i: int, j: int) -> int:
    """Key of robot ``i``'s copy of landmark ``j``."""
    return gtsam.symbol("l", i * 1000 + j)


def A(a: int) -> int:
    """Key of tag ``a``'s lever arm ``t_BA`` (Point2)."""
    return gtsam.symbol("a", a)


def Bo(a: int) -> int:
    """Key of tag ``a``'s range offset (a 1-vector), for the tags that estimate one."""
    return gtsam.symbol("b", a)


def observe(T_WB: gtsam.Pose2, T_BS: gtsam.Pose2, p_W: np.ndarray, z: np.ndarray, jacobians: bool):
    """Range-bearing residual ``(2,)`` of the world point ``p_W (2,)`` seen from the sensor
    ``T_WB T_BS``, against ``z = (range, bearing)``, and (with ``jacobians``) its derivatives
    ``(2, 3)``, ``(2, 3)``, ``(2, 2)`` w.r.t. the right perturbations of ``T_WB``, ``T_BS`` and
    ``p_W`` (GTSAM's ``Pose2`` retraction agrees with them to first order)."""
    co, so = math.cos(T_WB.theta()), math.sin(T_WB.theta())
    cs, ss = math.cos(T_BS.theta()), math.sin(T_BS.theta())
    dx, dy = p_W[0] - T_WB.x(), p_W[1] - T_WB.y()
    a0, a1 = co * dx + so * dy, -so * dx + co * dy             # in B
    b0, b1 = a0 - T_BS.x(), a1 - T_BS.y()
    q0, q1 = cs * b0 + ss * b1, -ss * b0 + cs * b1             # in S
    r2 = q0 * q0 + q1 * q1
    r = math.sqrt(r2)
    err = np.array([r - z[0], math.remainder(math.atan2(q1, q0) - z[1], 2.0 * math.pi)])
    if not jacobians:
        return err, None
    dh_dq = np.array([[q0 / r, q1 / r], [-q1 / r2, q0 / r2]])
    dh_db = dh_dq @ np.array([[cs, ss], [-ss, cs]])
    J_WB = dh_db @ np.array([[-1.0, 0.0, a1], [0.0, -1.0, -a0]])
    J_BS = dh_dq @ np.array([[-1.0, 0.0, q1], [0.0, -1.0, -q0]])
    J_p = dh_db @ np.array([[co, so], [-so, co]])
    return err, (J_WB, J_BS, J_p)


def landmark_factor(keys: list[int], z: np.ndarray, noise) -> gtsam.CustomFactor:
    """Range-bearing on ``(T_WB observer, T_BS observer, landmark)``."""
    def error(this: gtsam.CustomFactor, v: gtsam.Values, H) -> np.ndarray:
        k = this.keys()
        err, J = observe(v.atPose2(k[0]), v.atPose2(k[1]), v.atPoint2(k[2]), z, H is not None)
        if H is not None:
            H[0], H[1], H[2] = J
        return err

    return gtsam.CustomFactor(noise, keys, error)


def robot_factor(keys: list[int], z: np.ndarray, noise) -> gtsam.CustomFactor:
    """Range-bearing on ``(T_WB observer, T_BS observer, T_WB target, t_BM target)``."""
    def error(this: gtsam.CustomFactor, v: gtsam.Values, H) -> np.ndarray:
        k = this.keys()
        T_WBt, t_BM = v.atPose2(k[2]), v.atPoint2(k[3])
        ct, st = math.cos(T_WBt.theta()), math.sin(T_WBt.theta())
        R_t = np.array([[ct, -st], [st, ct]])
        p_W = R_t @ t_BM + np.array([T_WBt.x(), T_WBt.y()])
        err, J = observe(v.atPose2(k[0]), v.atPose2(k[1]), p_W, z, H is not None)
        if H is not None:
            J_pR = J[2] @ R_t
            H[0], H[1], H[3] = J[0], J[1], J_pR
            H[2] = np.column_stack([J_pR, J_pR @ np.array([-t_BM[1], t_BM[0]])])
        return err

    return gtsam.CustomFactor(noise, keys, error)


def antenna(T_WB: gtsam.Pose2, motion: np.ndarray, t_BA: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The antenna's world point ``(2,)`` at the range's time, ``T_WB (+) motion`` acting on ``t_BA (2,)``
    (``motion (3,)`` the base's (dx, dy, dtheta) from the step time, swarmcal's ``range_motion``), and its
    derivatives ``(2, 3)`` w.r.t. the right perturbation of ``T_WB`` and ``(2, 2)`` w.r.t. ``t_BA``."""
    c, s = math.cos(T_WB.theta()), math.sin(T_WB.theta())
    cm, sm = math.cos(motion[2]), math.sin(motion[2])
    R, R_m = np.array([[c, -s], [s, c]]), np.array([[cm, -sm], [sm, cm]])
    q = motion[:2] + R_m @ t_BA                                   # in B(step)
    return (np.array([T_WB.x(), T_WB.y()]) + R @ q, R @ np.array([[1.0, 0.0, -q[1]], [0.0, 1.0, q[0]]]), R @ R_m)


def range_factor(keys: list[int], z: float, motion: np.ndarray, noise) -> gtsam.CustomFactor:
    """UWB range on ``(T_WB observer, t_BA observer, T_WB target, t_BA target[, b observer][, b target])``
    (an offset key for each tag that estimates one): ``r = |a_o - a_g| + b_o + b_g - z`` with each
    antenna moved to the range's time by its base's ``motion (2, 3)`` (:func:`antenna`), the exact form
    of swarmcal's ``Range`` with its motion term."""
    def error(this: gtsam.CustomFactor, v: gtsam.Values, H) -> np.ndarray:
        k = this.keys()
        p_o, J_o, Ja_o = antenna(v.atPose2(k[0]), motion[0], v.atPoint2(k[1]))
        p_g, J_g, Ja_g = antenna(v.atPose2(k[2]), motion[1], v.atPoint2(k[3]))
        d = p_o - p_g
        rho = max(math.hypot(d[0], d[1]), 1e-9)
        b = [v.atVector(key)[0] for key in k[4:]]
        if H is not None:
            u = (d / rho)[None]
            H[0], H[1], H[2], H[3] = u @ J_o, u @ Ja_o, -u @ J_g, -u @ Ja_g
            for j in range(4, len(k)):
                H[j] = np.ones((1, 1))
        return np.array([rho + sum(b) - z])

    return gtsam.CustomFactor(noise, keys, error)


def landmark_range_factor(keys: list[int], z: float, motion: np.ndarray, noise) -> gtsam.CustomFactor:
    """UWB range on ``(T_WB observer, t_BA observer, landmark[, b observer])``: ``r = |a_o - l| + b_o - z``."""
    def error(this: gtsam.CustomFactor, v: gtsam.Values, H) -> np.ndarray:
        k = this.keys()
        p_o, J_o, Ja_o = antenna(v.atPose2(k[0]), motion, v.atPoint2(k[1]))
        d = p_o - v.atPoint2(k[2])
        rho = max(math.hypot(d[0], d[1]), 1e-9)
        if H is not None:
            u = (d / rho)[None]
            H[0], H[1], H[2] = u @ J_o, u @ Ja_o, -u
            if len(k) > 3:
                H[3] = np.ones((1, 1))
        return np.array([rho + (v.atVector(k[3])[0] if len(k) > 3 else 0.0) - z])

    return gtsam.CustomFactor(noise, keys, error)


def add_ranges(graph: gtsam.NonlinearFactorGraph, p: PlanarProblem, k: int, rows: range) -> None:
    """Step ``k``'s UWB ranges (``p.ranges`` rows ``rows``), Huber on the Mahalanobis distance as swarmcal's."""
    r, tags = p.ranges, p.tags
    index = {(int(i), int(j)): a for a, (i, j) in enumerate(zip(tags.robot, tags.slots(len(p.robots))))}
    for m in rows:
        o, g = int(r.observer[m]), int(r.target[m])
        ao = index[o, int(r.observer_tag[m])]
        noise = gtsam.noiseModel.Robust.Create(gtsam.noiseModel.mEstimator.Huber.Create(HUBER_K),
                                               gtsam.noiseModel.Isotropic.Sigma(1, float(r.sigma[m, 0])))
        z, motion = float(r.z[m, 0]), p.range_motion[m]
        if g >= 0:
            ag = index[g, int(r.target_tag[m])]
            keys = [X(o, k), A(ao), X(g, k), A(ag)] + [Bo(a) for a in (ao, ag) if tags.offset_sigma[a] > 0]
            graph.add(range_factor(keys, z, motion, noise))
        else:
            keys = [X(o, k), A(ao), L(o, int(r.landmark[m]))] + ([Bo(ao)] if tags.offset_sigma[ao] > 0 else [])
            graph.add(landmark_range_factor(keys, z, motion[0], noise))


def solve_fixed_lag(problem: PlanarProblem, noise: NoiseModel, lag: float, params: gtsam.ISAM2Params,
                    steps: int | None = None) -> dict:
    """Run the smoother over the first ``steps`` steps; returns ``filter`` and ``lagged`` poses
    ``(N, K, 3)`` (x, y, theta), the final calibration ``T_BS (N, 3)``, ``t_BM (N, 2)``, the time
    (``wall_s``, ``cpu_s``) and the number of factors."""
    p = problem
    if p.t_BM0.any():   # the target-marker shift of swarmcal's shift_target is then not zero
        raise ValueError("only the default, noise-free calibration guess (t_BM0 = 0) is modelled")
    N, K, Lm = len(p.robots), len(p.times) if steps is None else min(steps, len(p.times)), len(p.landmark_subjects)
    t = p.times - p.times[0]
    det = p.detections
    bounds = np.searchsorted(det.step, np.arange(K + 1))
    Dg = lambda s: gtsam.noiseModel.Diagonal.Sigmas(np.asarray(s, dtype=float))   # noqa: E731
    odo_noise = Dg(noise.odometry)
    rb_noise = [gtsam.noiseModel.Robust.Create(gtsam.noiseModel.mEstimator.Huber.Create(HUBER_K),
                                               Dg(noise.range_bearing[i])) for i in range(N)]
    st, sr = CALIBRATION_NOISE
    static = [S(i) for i in range(N)] + [M(i) for i in range(N)] + [L(i, j) for i in range(N) for j in range(Lm)]
    tags = p.tags if p.ranges is not None else None
    if tags is not None:
        static += [A(a) for a in range(len(tags.ids))] + [Bo(a) for a in np.flatnonzero(tags.offset_sigma > 0)]
        range_bounds = np.searchsorted(p.ranges.t, np.arange(K + 1))
    smoother = gtsam.IncrementalFixedLagSmoother(lag, params)
    filt, lagged = np.full((N, K, 3), np.nan), np.full((N, K, 3), np.nan)
    prev: list[gtsam.Pose2] = []
    left = 0        # steps before this one have left the window (their lagged pose recorded)
    factors = 0
    wall, cpu = time.perf_counter(), time.process_time()
    for k in range(K):
        graph, values = gtsam.NonlinearFactorGraph(), gtsam.Values()
        stamps = {key: t[k] for key in static}
        if k == 0:
            for i in range(N):
                values.insert(S(i), gtsam.Pose2(*p.T_BS0[i]))
                values.insert(M(i), p.t_BM0[i].copy())
                graph.add(gtsam.PriorFactorPose2(S(i), gtsam.Pose2(*p.T_BS0[i]), Dg([st, st, sr])))
                graph.add(gtsam.PriorFactorPoint2(M(i), p.t_BM0[i].copy(), Dg([st, st])))
                for j in range(Lm):
                    values.insert(L(i, j), p.landmark_positions[j].copy())
                    graph.add(gtsam.PriorFactorPoint2(L(i, j), p.landmark_positions[j].copy(), Dg(p.landmark_std[j])))
                x0 = gtsam.Pose2(*p.start[i])
                values.insert(X(i, 0), x0)
                graph.add(gtsam.PriorFactorPose2(X(i, 0), x0, Dg(np.repeat(p.start_sigma[i], [2, 1]))))
            for a in range(0 if tags is None else len(tags.ids)):   # the tags' priors (swarmcal's TagCalibration)
                values.insert(A(a), tags.position[a].copy())
                graph.add(gtsam.PriorFactorPoint2(A(a), tags.position[a].copy(), Dg([tags.sigma[a]] * 2)))
                if tags.offset_sigma[a] > 0:
                    values.insert(Bo(a), np.zeros(1))
                    graph.add(gtsam.PriorFactorVector(Bo(a), np.zeros(1), Dg([tags.offset_sigma[a]])))
        else:
            for i in range(N):
                z = gtsam.Pose2(*p.odometry[i, k - 1])
                values.insert(X(i, k), prev[i].compose(z))
                graph.add(gtsam.BetweenFactorPose2(X(i, k - 1), X(i, k), z, odo_noise))
        for i in range(N):
            stamps[X(i, k)] = t[k]
        for m in range(bounds[k], bounds[k + 1]):
            o, tg, z = int(det.observer[m]), int(det.target[m]), det.z[m].copy()
            if det.is_robot[m]:
                graph.add(robot_factor([X(o, k), S(o), X(tg, k), M(tg)], z, rb_noise[o]))
            else:
                graph.add(landmark_factor([X(o, k), S(o), L(o, tg)], z, rb_noise[o]))
        if tags is not None:
            add_ranges(graph, p, k, range(range_bounds[k], range_bounds[k + 1]))
        factors += graph.size()
        while left < k and t[left] < t[k] - lag:     # leaves in this update: its last estimate
            lagged[:, left] = [[q.x(), q.y(), q.theta()] for q in (smoother.calculateEstimatePose2(X(i, left))
                                                                 for i in range(N))]
            left += 1
        smoother.update(graph, values, stamps)
        prev = [smoother.calculateEstimatePose2(X(i, k)) for i in range(N)]
        filt[:, k] = [[q.x(), q.y(), q.theta()] for q in prev]
    for j in range(left, K):
        lagged[:, j] = [[q.x(), q.y(), q.theta()] for q in (smoother.calculateEstimatePose2(X(i, j)) for i in range(N))]
    T_BS = np.array([[q.x(), q.y(), q.theta()] for q in (smoother.calculateEstimatePose2(S(i)) for i in range(N))])
    t_BM = np.array([smoother.calculateEstimatePoint2(M(i)) for i in range(N)])
    est = smoother.calculateEstimate()
    tag = np.array([[*est.atPoint2(A(a)), est.atVector(Bo(a))[0] if tags.offset_sigma[a] > 0 else 0.0]
                    for a in range(len(tags.ids))]) if tags is not None else np.zeros((0, 3))
    return {"filter": filt, "lagged": lagged, "T_BS": T_BS, "t_BM": t_BM, "tags": tag, "factors": factors,
            "wall_s": time.perf_counter() - wall, "cpu_s": time.process_time() - cpu}


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("dataset", nargs="?", default=str(DATA), help="an MRCLAM_DatasetN folder (default: dataset 6), or "
                                                                 "with --topics a 2D bag")
    p.add_argument("--topics", type=Path, metavar="TOML", help="the input is a 2D ROS 2 bag with this topic map: its "
                                                               "problem as `swarmcal solve BAG --topics` prepares it")
    p.add_argument("--lag", type=float, default=30.0, help="smoother lag, s (default %(default)s)")
    p.add_argument("--relinearize-threshold", type=float, default=0.1, help="iSAM2's (default %(default)s)")
    p.add_argument("--relinearize-skip", type=int, default=10, help="iSAM2's (default %(default)s)")
    p.add_argument("--steps", type=int, help="only the first steps (default: the whole log)")
    p.add_argument("--seed", type=int, default=0, help="swarmcal's seed (the noise fit's held-out detections)")
    p.add_argument("--noise-from", type=Path, metavar="EST/metrics.json",
                   help="the noise model of a `swarmcal mrclam` run (default: fit it here, as swarmcal does)")
    a = p.parse_args()
    cpu = time.process_time()
    config = PlanarConfig(seed=a.seed)
    if a.topics:
        from swarmcal.ros.bag import planar_log, read_bag
        from swarmcal.ros.solve import planar_config, prepare_planar
        from swarmcal.ros.topics import read_topics

        topics = read_topics(a.topics)
        config = planar_config(topics, config)
        problem = prepare_planar(planar_log(read_bag(a.dataset, topics), topics), topics, config)
    else:
        problem = prepare(read_mrclam(a.dataset, allow_missing_robots=True), config)
    prepare_cpu = time.process_time() - cpu
    if a.noise_from:
        m = json.loads(a.noise_from.read_text())
        noise = NoiseModel(np.array(m["odometry_sigma"]), np.array(m["range_bearing_sigma"]), "given")
    else:
        noise = noise_model(problem, config, a.steps)
    fit_cpu = time.process_time() - cpu - prepare_cpu
    params = gtsam.ISAM2Params()
    params.setRelinearizeThreshold(a.relinearize_threshold)
    params.relinearizeSkip = a.relinearize_skip
    res = solve_fixed_lag(problem, noise, a.lag, params, a.steps)
    K = res["filter"].shape[1]
    gt = problem.groundtruth[:, :K]
    print(json.dumps({
        "solver": "gtsam.IncrementalFixedLagSmoother", "gtsam": getattr(gtsam, "__version__", "?"),
        "dataset": problem.name, "steps": K, "lag_s": a.lag, "relinearize_threshold": a.relinearize_threshold,
        "relinearize_skip": a.relinearize_skip, "factors": res["factors"],
        "wall_s": round(res["wall_s"], 2), "cpu_s": round(res["cpu_s"], 2),
        "prepare_cpu_s": round(prepare_cpu, 2), "fit_cpu_s": round(fit_cpu, 2),
        "T_WB_ate_m": round(planar_errors(res["filter"], gt)["T_WB_ate_m"], 5),
        "lagged_T_WB_ate_m": round(planar_errors(res["lagged"], gt)["T_WB_ate_m"], 5),
        "T_BS": np.round(res["T_BS"], 4).tolist(), "t_BM": np.round(res["t_BM"], 4).tolist(),
        "ranges": 0 if problem.ranges is None else int(np.sum(problem.ranges.t < K)),
        "tags": dict(zip(problem.tags.ids, np.round(res["tags"], 4).tolist())) if problem.tags is not None else {},
        "loadavg": [round(x, 2) for x in os.getloadavg()],
    }))


if __name__ == "__main__":
    main()
