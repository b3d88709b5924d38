"""Consistency of the written covariances: GBP beliefs, exact local marginals, Perturb-and-MAP and the
centralised LM's exact marginals, with the paper's protocol, seed by seed (one JSON line each).

    .venv/bin/python benchmarks/consistency.py --robots 16 --seeds 100-109 --lm \
        --out docs/results/consistency/table_n16.jsonl
    .venv/bin/python benchmarks/consistency.py --summary docs/results/consistency/n16*.jsonl
    .venv/bin/python benchmarks/consistency.py --robots 16 --seeds 0 --plot docs/results/consistency/zscores_n16.png
    .venv/bin/python benchmarks/consistency.py --mrclam /work/shared/data/mrclam/MRCLAM_Dataset6 --exact \
        --out docs/results/consistency/mrclam6.json
    .venv/bin/python benchmarks/consistency.py --mrclam-table docs/results/consistency/mrclam6.json
    .venv/bin/python benchmarks/consistency.py --nodes --robots 16 --seeds 0-2 --out docs/results/consistency/nodes_n16.jsonl
    .venv/bin/python benchmarks/consistency.py --nodes-table docs/results/consistency/nodes_n16.jsonl
    .venv/bin/python benchmarks/consistency.py --robots 16 --seeds 0-9 --window 10 --methods pam,beliefs \
        --out docs/results/consistency/window10_n16.jsonl
    .venv/bin/python benchmarks/consistency.py --window-table docs/results/consistency/window10_n16.jsonl
    .venv/bin/python benchmarks/consistency.py --nodes --window 10 --robots 16 --seeds 0-4 \
        --out docs/results/consistency/nodes_window10_n16.jsonl   (then --window-table of it)

``--summary``: a later row of the same (N, seed) replaces an earlier one; seeds 0-99 and seeds from 100
on (held out: never used while the methods were developed) are summarised apart.

``--variants``: the diagnosis of the beliefs' overconfidence on one seed (``--robots``, first of
``--seeds``): the beliefs' mean z^2 and the ratio of their translation sigma to the exact marginals
of the same union graph at the same point (one owner's exact local solve), by quarter of the
trajectory, for settings that remove one candidate cause each.

``--mrclam DIR``: ``swarmcal mrclam``'s defaults (fitted noise, window 30, the smoothed output kept), one
solve per covariance method (``--methods``; the same trajectories), each recording the method's
covariance of every step (:class:`swarmcal.team.Recorder`: the filter's after its iterations, the
lagged one's when it leaves the window; the smoothed one's carried back through the conditionals), against the
Vicon ground truth; ``--exact`` adds the union graph's exact marginals at the same points
(``local_marginals(..., merged=True)`` on every step, a reference no robot can compute alone).
Every ``--mrclam`` run also reports the odometry's actual per-step error against Vicon (a diagnosis of
the model, no solver reads it): std and lag-1 correlation of (x, y, theta); ``--mrclam-odometry-sigma
X,Y,DEG`` replaces the model's odometry sigmas (the fit's, or the paper's 0.05 m, 0.01 m, 5 deg per step) by
these. ``--mrclam DIR --mrclam-swarm OUT``: the same statistics of what the robot processes of ``swarmcal swarm
DIR --out OUT`` wrote (:func:`mrclam_swarm`).

``--window W``: per seed and method (``--methods``), one windowed solve (``SolverConfig(seed=s, window=W,
covariance=method)``, joint marginalisation, the smoothed output kept) and each of its three outputs with
the covariances the solve recorded for it: "pam" is the window lanes' (:class:`swarmcal.marginals.WindowLanes`).
With ``--nodes`` the same row ("pam") from the robot nodes over the in-process byte network, their lanes
solved over the links (:func:`node_window_seed`).

Per seed: ``swarmcal.team.solve(simulate(SimConfig(robots=N, steps=50, seed=s)), SolverConfig(seed=s,
covariance="beliefs"))``, then every method on the same converged graph; ``--lm`` adds
``baselines.solve_with(ds, "lm", sigmas=True)`` (exact marginals of ``J^T J``; up to 8000 columns).
Times per robot: the protocol's wall time divided by N, each method's per-owner time.
"""

from __future__ import annotations

import argparse
import copy
import json
import sys
import time

import numpy as np

from swarmcal.consistency import QUANTITIES, evaluate_consistency, summarise
from swarmcal.evaluation import evaluate
from swarmcal.marginals import team_covariance
from swarmcal.sim import SimConfig, simulate
from swarmcal.team import OUTPUTS, SolverConfig, Team, run, solve


def odometry_sigmas(text: str) -> list[float]:
    """``X,Y,DEG`` -> three positive floats (argparse type)."""
    try:
        v = [float(x) for x in text.split(",")]
    except ValueError:
        v = []
    if len(v) != 3 or not all(x > 0 for x in v):
        raise argparse.ArgumentTypeError(f"want three positive numbers X,Y,DEG, got {text!r}")
    return v


def seeds(text: str) -> list[int]:
    out: list[int] = []
    for part in text.split(","):
        lo, _, hi = part.partition("-")
        out += list(range(int(lo), int(hi or lo) + 1))
    return out


def run_seed(robots: int, steps: int, seed: int, methods: list[str], lm: bool, keep: dict | None = None,
             comm_range: float = float("inf")) -> dict:
    """One seed's row; ``keep`` (optional) receives each method's :class:`Consistency` statistics;
    ``comm_range``: the robots' communication radius (m)."""
    ds = simulate(SimConfig(robots=robots, steps=steps, seed=seed))
    box = {}
    res = solve(ds, SolverConfig(seed=seed, covariance="beliefs", comm_range=comm_range),
                on_iteration=lambda team, k: box.setdefault("team", team))
    team = box["team"]
    m = team.mine
    beliefs = team.graph.stores["T_WB"].covariance()[team.wb[m, : steps + 1]]
    row = {"robots": robots, "steps": steps, "seed": seed, "comm_range": comm_range if np.isfinite(comm_range) else None,
           "protocol_s_per_robot": res.stats["wall_time_s"] / robots, "protocol_wall_s": res.stats["wall_time_s"]}
    for method in methods:
        est = copy.deepcopy(res.estimate)
        t0 = time.perf_counter()
        cost = team_covariance(est, team, beliefs, method, seed)
        cost["wall_s"] = time.perf_counter() - t0
        stats = evaluate_consistency(est, ds.groundtruth)
        row[method] = {"consistency": summarise(stats), "cost": cost}
        if keep is not None:
            keep[method] = stats
    if lm:
        from swarmcal import baselines
        t0 = time.perf_counter()
        est = baselines.solve_with(ds, "lm", SolverConfig(seed=seed), sigmas=True).estimate
        stats = evaluate_consistency(est, ds.groundtruth)
        row["lm"] = {"consistency": summarise(stats), "cost": {"wall_s": time.perf_counter() - t0}}
        if keep is not None:
            keep["lm"] = stats
    return row


def window_seed(robots: int, steps: int, seed: int, window: int, methods: list[str]) -> dict:
    """One seed's row of ``--window`` (see the module docstring)."""
    ds = simulate(SimConfig(robots=robots, steps=steps, seed=seed))
    row = {"robots": robots, "steps": steps, "seed": seed, "window": window}
    for method in methods:
        cfg = SolverConfig(seed=seed, window=window, covariance=method)
        team = Team(ds, cfg)
        t0 = time.perf_counter()
        res = run(team, ds.steps + 1, cfg)
        row[method] = {"wall_s": time.perf_counter() - t0, "covariance_cpu_s": res.covariance_s,
                       "covariance_bytes_per_robot": res.covariance_bytes}
        for output in OUTPUTS:
            est = team.estimate_of(res, output)
            row[method][output] = {"consistency": summarise(evaluate_consistency(est, ds.groundtruth)),
                                   "ate_m": evaluate(est, ds.groundtruth)["T_WB_ate_m"]}
    return row


def window_table(path: str) -> str:
    """A markdown table of ``--window`` rows: per method and output, the mean (min-max over seeds) of each
    quantity's mean z^2 and the ATE; then the seeds whose "pam" mean z^2 leaves :data:`TARGET`."""
    rows = [json.loads(line) for line in open(path)]
    methods = [m for m in ("pam", "local", "beliefs") if m in rows[0]]
    out = [f"N = {rows[0]['robots']}, window {rows[0]['window']}, seeds {', '.join(str(r['seed']) for r in rows)}\n",
           "| method | output | " + " | ".join(QUANTITIES) + " | ATE [m] | covariance CPU s per robot | solve wall s "
           "per robot | covariance MB sent per robot |", "|---" * (len(QUANTITIES) + 6) + "|"]
    for m in methods:
        for o in OUTPUTS:
            cells = []
            for q in QUANTITIES:
                v = np.array([r[m][o]["consistency"][q]["mean_z2"] for r in rows])
                cells.append(f"{v.mean():.2f} ({v.min():.2f}-{v.max():.2f})")
            ate = np.mean([r[m][o]["ate_m"] for r in rows])
            cpu = np.mean([r[m]["covariance_cpu_s"] / r["robots"] for r in rows])
            wall = np.mean([r[m]["wall_s"] / r["robots"] for r in rows])
            mb = np.mean([r[m].get("covariance_bytes_per_robot", np.nan) / 1e6 for r in rows])
            out.append(f"| {m} | {o} | " + " | ".join(cells) + f" | {ate:.4f} | {cpu:.3f} | {wall:.3f} | {mb:.1f} |")
    outside = [f"seed {r['seed']} {o} {q} {r['pam'][o]['consistency'][q]['mean_z2']:.2f}"
               for r in rows if "pam" in r for o in OUTPUTS for q in QUANTITIES
               if not TARGET[0] <= r["pam"][o]["consistency"][q]["mean_z2"] <= TARGET[1]]
    out.append(f"\npam outside [{TARGET[0]}, {TARGET[1]}]: {'; '.join(outside) or 'none'}")
    return "\n".join(out)


def planar_consistency(poses: np.ndarray, cov: np.ndarray, gt: np.ndarray) -> dict:
    """``{"translation", "rotation"}`` statistics of SE(2) ``poses (n, K, 3, 3)`` with right-tangent
    covariances ``cov (n, K, 3, 3)`` against ground truth ``gt (n, K, 3)`` (x, y, theta; NaN unknown):
    translation ``t_gt - t_est`` in the world frame, rotation ``wrap(theta_gt - theta_est)``."""
    from swarmcal.consistency import consistency
    from swarmcal.lie import SE2, wrap_angle

    est = SE2.as_xytheta(poses.reshape(-1, 3, 3))
    C = np.asarray(cov, dtype=float).reshape(-1, 3, 3)
    g = np.asarray(gt, dtype=float).reshape(-1, 3)
    ok = np.isfinite(g).all(axis=1) & np.isfinite(est).all(axis=1) & np.isfinite(C).all(axis=(1, 2))
    c, s_ = np.cos(est[ok, 2]), np.sin(est[ok, 2])
    A = np.zeros((int(ok.sum()), 3, 3))
    A[:, 0, 0], A[:, 0, 1], A[:, 1, 0], A[:, 1, 1], A[:, 2, 2] = c, -s_, s_, c, 1.0
    W = A @ C[ok] @ np.swapaxes(A, 1, 2)
    e = np.column_stack([g[ok, :2] - est[ok, :2], wrap_angle(g[ok, 2] - est[ok, 2])])
    return {"translation": consistency(e[:, :2], W[:, :2, :2]).summary(),
            "rotation": consistency(e[:, 2:], W[:, 2:, 2:]).summary(),
            "ate_m": float(np.sqrt(np.mean(np.sum(e[:, :2] ** 2, axis=1))))}


def odometry_error(problem) -> dict:
    """The odometry's per-step error against the ground truth: std and lag-1 correlation of (x, y, theta)."""
    from swarmcal.lie import wrap_angle

    gt = problem.groundtruth
    d = gt[:, 1:, :2] - gt[:, :-1, :2]
    c, s = np.cos(gt[:, :-1, 2]), np.sin(gt[:, :-1, 2])
    inc = np.stack([c * d[..., 0] + s * d[..., 1], -s * d[..., 0] + c * d[..., 1],
                    wrap_angle(gt[:, 1:, 2] - gt[:, :-1, 2])], axis=-1)
    err = inc - problem.odometry
    err[..., 2] = wrap_angle(err[..., 2])
    ok = np.isfinite(err).all(axis=-1)
    pair = ok[:, 1:] & ok[:, :-1]
    lag1 = [float(np.corrcoef(err[:, :-1, c][pair], err[:, 1:, c][pair])[0, 1]) for c in range(3)]
    std = err[ok].std(axis=0)
    return {"std_x_y_m_theta_deg": [float(std[0]), float(std[1]), float(np.degrees(std[2]))], "lag1_correlation": lag1}


def mrclam(directory: str, steps: int | None = None, methods: tuple[str, ...] = ("beliefs", "local", "pam"),
           exact: bool = False, settings: dict | None = None, odometry_sigma: list[float] | None = None) -> dict:
    """The MR.CLAM run of ``--mrclam`` (see the module docstring), on the first ``steps`` steps (all),
    with ``settings`` (:class:`~swarmcal.mrclam.config.PlanarConfig` fields) changed from the defaults and
    the odometry sigmas ``odometry_sigma`` (x m, y m, theta deg) when given."""
    from dataclasses import replace

    from swarmcal.marginals import local_marginals
    from swarmcal.mrclam.config import PlanarConfig
    from swarmcal.mrclam.problem import prepare
    from swarmcal.mrclam.reader import read_mrclam
    from swarmcal.mrclam.solve import noise_model
    from swarmcal.mrclam.team import PlanarTeam
    from swarmcal.team import run as run_team

    config = replace(PlanarConfig(), **(settings or {}))
    problem = prepare(read_mrclam(directory, allow_missing_robots=True), config)
    t0 = time.process_time()
    noise = noise_model(problem, config)
    if odometry_sigma is not None:
        noise.odometry = np.array([odometry_sigma[0], odometry_sigma[1], np.radians(odometry_sigma[2])])
    K = len(problem.times) if steps is None else min(steps, len(problem.times))
    out = {"dataset": directory, "steps": K, "window": config.window, "noise": noise.source, "settings": settings or {},
           "odometry_sigma_x_y_m_theta_deg": [float(noise.odometry[0]), float(noise.odometry[1]),
                                              float(np.degrees(noise.odometry[2]))],
           "odometry_error_vs_truth": odometry_error(problem), "noise_fit_cpu_s": time.process_time() - t0}
    gt = problem.groundtruth[:, :K]
    for method in methods + (("exact",) if exact else ()):
        cfg = replace(config, covariance="beliefs" if method == "exact" else method)
        team = PlanarTeam(problem, cfg, noise)
        W, m = cfg.window, team.mine
        cov = {"filter": np.full((len(m), K, 3, 3), np.nan), "lagged": np.full((len(m), K, 3, 3), np.nan)}
        spent = [0.0]

        def union(team: PlanarTeam, k: int | None) -> None:   # "exact": the union graph's exact marginals
            c0 = time.process_time()
            c = local_marginals(team.graph, ["T_WB"], merged=True).cov["T_WB"]
            spent[0] += time.process_time() - c0
            leaving = [k + 1 - W] if k is not None and k + 1 >= W else list(range(team.oldest, K)) if k is None else []
            if k is not None:
                cov["filter"][:, k] = c[team.wb[m, k]]
            for j in leaving:
                cov["lagged"][:, j] = c[team.wb[m, j]]

        c0 = time.process_time()
        run = run_team(team, K, cfg, on_step=union if method == "exact" else None)
        if method == "exact":
            union(team, None)
        else:
            cov = {name: run.covariance(name) for name in ("filter", "lagged", "smoothed")}
            spent[0] = run.covariance_s
        row = {name: planar_consistency(poses, cov.get(name, cov["lagged"]), gt[m])
               for name, poses in (("filter", run.filter), ("lagged", run.lagged), ("smoothed", run.smoothed))}
        row["cost"] = {"robots": len(m), "solve_cpu_s": time.process_time() - c0 - spent[0],
                       "covariance_cpu_s": spent[0], "covariance_cpu_s_per_robot_step": spent[0] / (len(m) * K)}
        out[method] = row
        print(method, {k: (round(v["translation"]["mean_z2"], 2), round(v["rotation"]["mean_z2"], 2))
                       for k, v in row.items() if k != "cost"}, row["cost"], file=sys.stderr, flush=True)
    return out


def mrclam_swarm(directory: str, swarm_out: str) -> dict:
    """``--mrclam-swarm``: the consistency of what the robot processes of ``swarmcal swarm DIR --out
    OUT`` wrote (each robot's ``robots/<id>/robot.npz``: its three outputs and their covariances), in
    ``--mrclam``'s JSON shape under the method "swarm" (their covariance method is the config's, MR.CLAM's
    ``local``; no CPU time is recorded per covariance)."""
    from pathlib import Path

    from swarmcal.deploy.source import ROBOT_FILE
    from swarmcal.lie import SE2
    from swarmcal.mrclam.config import PlanarConfig
    from swarmcal.mrclam.problem import prepare
    from swarmcal.mrclam.reader import read_mrclam

    problem = prepare(read_mrclam(directory, allow_missing_robots=True), PlanarConfig())
    parts = [dict(np.load(Path(swarm_out) / "robots" / f"Robot{k}" / ROBOT_FILE)) for k in problem.robots]
    K = len(parts[0]["times"])
    row: dict = {"cost": {"robots": len(parts), "covariance_cpu_s_per_robot_step": float("nan")}}
    for name in ("filter", "lagged", "smoothed"):
        xyt = np.stack([q[f"poses_{name}"] for q in parts])
        poses = SE2.from_xytheta(xyt.reshape(-1, 3)).reshape(xyt.shape[:2] + (3, 3))
        cov = np.stack([q[f"{name}_cov" if f"{name}_cov" in q else "lagged_cov"] for q in parts])
        row[name] = planar_consistency(poses, cov, problem.groundtruth[:, :K])
    return {"dataset": directory, "swarm": swarm_out, "steps": K, "swarm_robots": row}


def mrclam_table(path: str) -> str:
    """The markdown table of a ``--mrclam`` JSON: per output and method, mean z^2 (ANEES [95% bounds],
    beyond 3 sigma) of translation and rotation, and the method's CPU time per robot and step."""
    doc = json.load(open(path))
    lines = ["| output | covariance | samples | translation (x, y, world) | rotation (theta) "
             "| CPU s per robot-step |", "|---|---|---|---|---|---|"]
    for output in ("filter", "lagged", "smoothed"):
        for method in ("beliefs", "local", "pam", "exact", "swarm_robots"):
            if method not in doc:
                continue
            r = doc[method]
            cells = []
            for q in ("translation", "rotation"):
                s = r[output][q]
                lo, hi = s["anees_bounds"]
                cells.append(f"{s['mean_z2']:.2f} ({s['anees']:.2f} [{lo:.2f}, {hi:.2f}], "
                             f"{100 * s['beyond_3sigma']:.1f}%)")
            cost = r["cost"]["covariance_cpu_s_per_robot_step"]
            cost = "-" if cost != cost else f"{cost:.4f}"   # NaN: not recorded (the robot processes)
            lines.append(f"| {output} | {method} | {r[output]['translation']['samples']} | " + " | ".join(cells) +
                         f" | {cost} |")
    return "\n".join(lines)


def nodes(robots: int, steps: int, seed: int) -> dict:
    """``--nodes``: the robot node's covariances on one seed. The team of
    :class:`swarmcal.deploy.node.RobotNode` s over the in-process byte network (the code of ``swarmcal
    robot`` / ``swarm``, lock-step) runs the paper's protocol, then each node computes "beliefs" and
    "local" (its default: Perturb-and-MAP would need CG rounds over the links) on its own graph. Per
    robot: CPU time, and the GBP bytes it received (in-process: what its peers sent it)."""
    from swarmcal.deploy.node import InProcessTeam
    from swarmcal.io import Estimate

    ds = simulate(SimConfig(robots=robots, steps=steps, seed=seed))
    team = InProcessTeam(ds, SolverConfig(seed=seed))
    c0, t0 = time.process_time(), time.perf_counter()
    team.run()
    row = {"robots": robots, "steps": steps, "seed": seed,
           "protocol_cpu_s_per_robot": (time.process_time() - c0) / robots, "protocol_wall_s": time.perf_counter() - t0,
           "protocol_bytes_per_robot": float(np.mean([n.stats.bytes_received for n in team.nodes]))}
    for method in ("beliefs", "local"):
        parts, cost = [], []
        for node in team.nodes:
            run = node.result()
            T_BS, t_BM = node.team.calibration()
            est = Estimate(robots=[node.id], poses=run.smoothed[:1].copy(), T_BS=T_BS, t_BM=t_BM)
            cost.append(team_covariance(est, node.team, run.lagged_cov, method, seed))
            parts.append(est)
        est = Estimate(robots=list(ds.robots), **{k: np.concatenate([getattr(p, k) for p in parts])
                                                   for k in ("poses", "T_BS", "t_BM", "pose_cov", "bs_cov", "bm_cov")})
        row[method] = {"consistency": summarise(evaluate_consistency(est, ds.groundtruth)),
                       "cost": {"seconds_per_robot_mean": float(np.mean([c.get("seconds_per_robot_mean", 0.0)
                                                                         for c in cost])),
                                "extra_bytes_per_robot_mean": 0.0}}
    return row


def node_window_seed(robots: int, steps: int, seed: int, window: int) -> dict:
    """``--nodes --window W``: one seed's row of ``--window`` (method "pam") from the robot nodes over the
    in-process byte network (lock-step): the window lanes solved by the team's phase at every step
    (:meth:`swarmcal.deploy.node.RobotNode.lane_phase`) and by the covariance phase at the end; the cost
    is every phase's CPU time and bytes, per robot."""
    from swarmcal.deploy.node import InProcessTeam, gather

    ds = simulate(SimConfig(robots=robots, steps=steps, seed=seed))
    team = InProcessTeam(ds, SolverConfig(seed=seed, window=window))
    t0 = time.perf_counter()
    team.run()
    team.covariance_phase()
    wall = time.perf_counter() - t0
    reports = [p.report() for step in team.lane_phases for p in step] + [n.pam.report() for n in team.nodes]
    row = {"robots": robots, "steps": steps, "seed": seed, "window": window, "nodes": True,
           "pam": {"wall_s": wall, "covariance_cpu_s": sum(r["cpu_s"] for r in reports),
                   "covariance_bytes_per_robot": sum(r["bytes_sent"] for r in reports) / robots,
                   "phases_given_up": sum(r["fallback"] is not None for r in reports),
                   "cg_iterations": [min(r["iterations"] for r in reports), max(r["iterations"] for r in reports)]}}
    for output in OUTPUTS:
        est = gather([n.estimate(output) for n in team.nodes], ds)
        row["pam"][output] = {"consistency": summarise(evaluate_consistency(est, ds.groundtruth)),
                              "ate_m": evaluate(est, ds.groundtruth)["T_WB_ate_m"]}
    return row


VARIANTS = {
    "default": {},
    "calibration held fixed (no loops through T_BS, t_BM)": {"calibrate": False},
    "calib_sigma 1e-2": {"calib_sigma": 1e-2},
    "robust kernel off": {"robust": "none"},
    "no dropout": {"dropout_internal": 0.0, "dropout_external": 0.0},
    "regulariser off": {"regulariser": "off"},
}


def variants(robots: int, steps: int, seed: int, extra: int = 300) -> list[dict]:
    """The rows of ``--variants``; the last one is the default run followed by ``extra`` more
    iterations without dropout (converged beliefs)."""
    from dataclasses import replace

    ds = simulate(SimConfig(robots=robots, steps=steps, seed=seed))
    rows = []
    for name, change in list(VARIANTS.items()) + [(f"default + {extra} iterations, no dropout", None)]:
        config = replace(SolverConfig(seed=seed, covariance="beliefs"), **(change or {}))
        box = {}
        solve(ds, config, on_iteration=lambda team, k: box.setdefault("team", team))
        team = box["team"]
        if change is None:
            team.graph.config.dropout_internal = team.graph.config.dropout_external = 0.0
            team.iterate(extra)
        wb = team.wb[team.mine, : steps + 1]
        row, ests = {"variant": name}, {}
        for label, method in (("beliefs", "beliefs"), ("exact", "local")):
            if method == "local":   # one owner: its exact local solve is the union graph's exact marginals
                for part in list(team.graph.stores.values()) + list(team.graph.batches.values()):
                    part.owner[: part.n] = 0
            est = ests[label] = team.estimate(with_sigma=False)
            team_covariance(est, team, team.graph.stores["T_WB"].covariance()[wb], method, seed)
            row[label] = {q: v.mean_z2 for q, v in evaluate_consistency(est, ds.groundtruth).items()}
        ratio = np.sqrt(ests["beliefs"].pose_cov[..., 0, 0] / ests["exact"].pose_cov[..., 0, 0])
        row["sigma_ratio_by_quarter"] = [float(np.median(ratio[:, a:b])) for a, b in
                                         ((1, 10), (10, 25), (25, 40), (40, steps + 1))]
        rows.append(row)
        print(json.dumps(row), flush=True)
    return rows


#: The must-show interval of each quantity's mean z^2 (issue 16).
TARGET = (0.7, 1.5)


def summary(paths: list[str]) -> str:
    """A markdown table over the rows of ``paths`` (a later row of the same size and seed replaces an
    earlier one): per size, seed group (0-99, held out from 100) and method, the mean (min-max over
    seeds) of each quantity's mean z^2, then the cost per robot; and the seeds whose mean z^2 leaves
    :data:`TARGET`, with LM's there."""
    rows = {}
    for p in paths:
        for line in open(p):
            r = json.loads(line)
            rows[(r["robots"], r["seed"])] = r
    out = []
    for n in sorted({k[0] for k in rows}):
        for label, held in (("seeds used while developing the methods (0-9)", False), ("held-out seeds", True)):
            rs = [rows[k] for k in sorted(rows) if k[0] == n and (k[1] >= 100) == held]
            if not rs:
                continue
            out.append(f"N = {n}, {label}: {', '.join(str(r['seed']) for r in rs)}\n")
            out.append("| method | seeds | " + " | ".join(QUANTITIES) + " | s per robot | MB sent per robot |")
            out.append("|---" * (len(QUANTITIES) + 4) + "|")
            for m in ("beliefs", "local", "pam", "lm"):
                have = [r for r in rs if m in r]
                if not have:
                    continue
                cells = []
                for q in QUANTITIES:
                    v = np.array([r[m]["consistency"][q]["mean_z2"] for r in have])
                    cells.append(f"{v.mean():.2f} ({v.min():.2f}-{v.max():.2f})")
                sec = [r[m]["cost"]["seconds_per_robot_mean"] for r in have if "seconds_per_robot_mean" in r[m]["cost"]]
                mb = [r[m]["cost"]["extra_bytes_per_robot_mean"] / 1e6 for r in have
                      if "extra_bytes_per_robot_mean" in r[m]["cost"]]
                cost = f" | {np.mean(sec):.3f} | {np.mean(mb):.1f} |" if sec else " | - | - |"
                out.append(f"| {m} | {len(have)} | " + " | ".join(cells) + cost)
            proto = np.array([r["protocol_s_per_robot"] for r in rs])
            out.append(f"| protocol (GBP solve, wall / N) | {len(rs)} | | | | | {proto.mean():.3f} | |\n")
            outside = [f"seed {r['seed']} {q} {r['pam']['consistency'][q]['mean_z2']:.2f}"
                       + (f" (LM {r['lm']['consistency'][q]['mean_z2']:.2f})" if "lm" in r else "")
                       for r in rs for q in QUANTITIES
                       if not TARGET[0] <= r["pam"]["consistency"][q]["mean_z2"] <= TARGET[1]]
            out.append(f"pam seeds outside [{TARGET[0]}, {TARGET[1]}]: {'; '.join(outside) or 'none'}\n")
    return "\n".join(out)


def nodes_table(path: str) -> str:
    """The markdown table of ``--nodes`` rows: per seed and method each quantity's mean z^2, the method's
    and the protocol's CPU seconds per robot, and the protocol's MB received per robot."""
    lines = ["| seed | covariance | " + " | ".join(QUANTITIES) + " | s per robot | protocol s per robot "
             "| protocol MB per robot |", "|---" * (len(QUANTITIES) + 5) + "|"]
    for line in open(path):
        r = json.loads(line)
        for m in ("beliefs", "local"):
            z = " | ".join(f"{r[m]['consistency'][q]['mean_z2']:.2f}" for q in QUANTITIES)
            sec = f"{r[m]['cost']['seconds_per_robot_mean']:.3f}" if m == "local" else "-"
            lines.append(f"| {r['seed']} | {m} | {z} | {sec} | {r['protocol_cpu_s_per_robot']:.2f} "
                         f"| {r['protocol_bytes_per_robot'] / 1e6:.1f} |")
    return "\n".join(lines)


def plot(stats: dict, path: str, title: str) -> None:
    """QQ plot and histogram of the T_WB translation z-scores of each method against N(0, 1)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from scipy.stats import norm

    fig, (qq, hist) = plt.subplots(1, 2, figsize=(11, 4.5))
    grid = np.linspace(-6, 6, 200)
    for name, s in stats.items():
        z = np.sort(s["T_WB translation"].z.ravel())
        q = norm.ppf((np.arange(len(z)) + 0.5) / len(z))
        qq.plot(q, z, ".", ms=2, label=f"{name} (mean z^2 {np.mean(z * z):.2f})")
        hist.hist(z, bins=np.linspace(-6, 6, 61), density=True, histtype="step", label=name)
    qq.plot(grid, grid, "k-", lw=0.8, label="N(0, 1)")
    qq.set(xlim=(-4.5, 4.5), ylim=(-8, 8), xlabel="standard normal quantile", ylabel="z-score quantile",
           title="QQ plot, T_WB translation (world x, y, z)")
    hist.plot(grid, norm.pdf(grid), "k-", lw=0.8, label="N(0, 1)")
    hist.set(xlabel="z = error / sigma", ylabel="density", title="histogram")
    qq.legend(fontsize=8)
    hist.legend(fontsize=8)
    fig.suptitle(title)
    fig.tight_layout()
    fig.savefig(path, dpi=110)


def main(argv: list[str] | None = None) -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--robots", type=int, default=16)
    p.add_argument("--steps", type=int, default=50)
    p.add_argument("--seeds", type=seeds, default=seeds("0-9"))
    p.add_argument("--methods", default="beliefs,local,pam")
    p.add_argument("--lm", action="store_true")
    p.add_argument("--out", default=None)
    p.add_argument("--summary", nargs="+", metavar="JSONL", help="print the markdown table of these runs")
    p.add_argument("--plot", metavar="PNG", help="z-score QQ plot and histogram of the first seed")
    p.add_argument("--variants", action="store_true", help="the diagnosis of the beliefs (see the docstring)")
    p.add_argument("--mrclam", metavar="DIR", help="a MR.CLAM log instead (see the docstring); --out: JSON")
    p.add_argument("--mrclam-steps", type=int, default=None, help="only the first steps of the log")
    p.add_argument("--nodes", action="store_true", help="the robot node's covariances (see nodes()); --out: JSONL")
    p.add_argument("--exact", action="store_true", help="--mrclam: also the union graph's exact marginals")
    p.add_argument("--mrclam-swarm", metavar="OUT", help="--mrclam: instead, what the robot processes of "
                   "`swarmcal swarm DIR --out OUT` wrote (see mrclam_swarm); --out: JSON")
    p.add_argument("--mrclam-settings", type=json.loads, default=None, metavar="JSON",
                   help='--mrclam: PlanarConfig fields changed from the defaults, e.g. \'{"fit_correlation": false}\'')
    p.add_argument("--mrclam-odometry-sigma", type=odometry_sigmas, default=None, metavar="X,Y,DEG",
                   help="--mrclam: the model's odometry sigmas per step (m, m, deg) instead of the paper's")
    p.add_argument("--nodes-table", metavar="JSONL", help="print the markdown table of --nodes rows")
    p.add_argument("--mrclam-table", metavar="JSON", help="print the markdown table of a --mrclam run")
    p.add_argument("--window", type=int, default=None, metavar="W", help="windowed solves (see the docstring)")
    p.add_argument("--comm-range", type=float, default=float("inf"), metavar="M",
                   help="the robots' communication radius (default unlimited; per-seed rows only)")
    p.add_argument("--window-table", metavar="JSONL", help="print the markdown table of --window rows")
    a = p.parse_args(argv)
    if a.variants:
        variants(a.robots, a.steps, a.seeds[0])
        return
    if a.nodes:
        out = open(a.out, "a") if a.out else sys.stdout
        for s in a.seeds:
            out.write(json.dumps(nodes(a.robots, a.steps, s) if a.window is None
                                 else node_window_seed(a.robots, a.steps, s, a.window)) + "\n")
            out.flush()
        return
    if a.window_table:
        print(window_table(a.window_table))
        return
    if a.window is not None:
        out = open(a.out, "a") if a.out else sys.stdout
        for s in a.seeds:
            row = window_seed(a.robots, a.steps, s, a.window, a.methods.split(","))
            out.write(json.dumps(row) + "\n")
            out.flush()
            print(f"N={a.robots} W={a.window} seed={s}", {m: {o: round(row[m][o]["consistency"]["T_WB translation"]
                                                                   ["mean_z2"], 2) for o in OUTPUTS}
                                                          for m in a.methods.split(",")}, file=sys.stderr, flush=True)
        return
    if a.nodes_table:
        print(nodes_table(a.nodes_table))
        return
    if a.mrclam_table:
        print(mrclam_table(a.mrclam_table))
        return
    if a.mrclam:
        text = json.dumps(mrclam_swarm(a.mrclam, a.mrclam_swarm) if a.mrclam_swarm else
                          mrclam(a.mrclam, a.mrclam_steps, tuple(a.methods.split(",")), a.exact,
                                 a.mrclam_settings, a.mrclam_odometry_sigma), indent=1)
        if a.out:
            open(a.out, "w").write(text + "\n")
        print(text)
        return
    if a.summary:
        print(summary(a.summary))
        return
    if a.plot:
        keep: dict = {}
        run_seed(a.robots, a.steps, a.seeds[0], a.methods.split(","), a.lm, keep)
        plot(keep, a.plot, f"{a.robots} robots, {a.steps} steps, seed {a.seeds[0]}: GBP beliefs, exact local "
                           "marginals, Perturb-and-MAP" + (", LM exact marginals" if a.lm else ""))
        return
    out = open(a.out, "a") if a.out else sys.stdout
    for s in a.seeds:
        row = run_seed(a.robots, a.steps, s, a.methods.split(","), a.lm, comm_range=a.comm_range)
        out.write(json.dumps(row) + "\n")
        out.flush()
        brief = {k: {q: round(v["mean_z2"], 2) for q, v in row[k]["consistency"].items()}
                 for k in row if isinstance(row[k], dict)}
        print(f"N={a.robots} seed={s}", brief, file=sys.stderr, flush=True)


if __name__ == "__main__":
    main()
