"""Where sliding-window GBP loses against a centralised batch LM on a MR.CLAM log.

    python benchmarks/mrclam_gap.py --seed 0 --no-calib
    python benchmarks/mrclam_gap.py --seed 0 --calib-noise

One noise model (``PlanarConfig.noise``, fitted once), then four solves of the same factors,
each scored by its fixed-lag RMSE ATE (a step's estimate when it leaves the window):

* ``gbp-fixed``: sliding-window GBP, ``iters_per_step`` iterations a step (no convergence test);
* ``gbp``: sliding-window GBP as configured (the default iterates each step until converged);
* ``exact-fixed-lag``: the same window solved to convergence by centralised LM after every step,
  and the leaving step marginalised exactly (Schur complement of the factors touching it onto
  their other variables, linearised there, kept as one dense Gaussian), the way GTSAM's batch
  fixed-lag smoother does it (a reference, not a bound: under calibration noise per-step LM can
  settle in a worse minimum than GBP, ``docs/results.md``);
* ``batch``: :func:`swarmcal.mrclam.batch_reference` (LM on the whole graph, from ``gbp``);

and ``gbp-smoothed``: ``gbp``'s whole log smoothed at the end by back-substituting the window's
conditionals (joint marginalisation only; scored as a whole trajectory, not fixed-lag).

Prints one JSON line per solve and their ratios to ``batch``, then ``gbp``'s and ``batch``'s
ATE over each third of the log and their final sensor-calibration rotation errors.
"""

from __future__ import annotations

import argparse
import json
import time
from dataclasses import replace
from pathlib import Path

import numpy as np
import scipy.sparse as sp

from swarmcal import baselines
from swarmcal.gbp import FactorGraph
from swarmcal.lie import wrap_angle
from swarmcal.mrclam.reader import read_mrclam
from swarmcal.mrclam.noise import NoiseModel
from swarmcal.mrclam.config import PlanarConfig
from swarmcal.mrclam.problem import PlanarProblem, prepare
from swarmcal.mrclam.team import PlanarTeam
from swarmcal.evaluation import planar_errors
from swarmcal.mrclam.solve import batch_reference, noise_model, solve_problem

DATA = next((p for p in (Path(__file__).resolve().parents[2] / "shared", Path("/work/shared")) if p.is_dir()),
            Path("shared")) / "data" / "mrclam" / "MRCLAM_Dataset6"

Variable = tuple[str, int]   # (store name, index)


class LinearPrior:
    """``-2 log p = |R d + c|^2`` over the steps ``d = x (-) x0`` of ``variables`` from their values ``x0``."""

    def __init__(self, graph: FactorGraph, variables: list[Variable], H: np.ndarray, g: np.ndarray) -> None:
        """``H (D, D)``, ``g (D,)``: the quadratic ``d^T H d + 2 g^T d`` at the current values."""
        self.variables = variables
        self.x0 = [graph.stores[n].values[i].copy() for n, i in variables]
        w, V = np.linalg.eigh(0.5 * (H + H.T))
        w = np.maximum(w, 1e-12 * max(float(w.max()), 1e-300))
        self.R = (V * np.sqrt(w)).T
        self.c = (V / np.sqrt(w)).T @ g

    def rows(self, graph: FactorGraph, layout: baselines.Layout) -> tuple[np.ndarray, sp.csr_matrix]:
        """Residual ``(D,)`` and its Jacobian ``(D, layout.size)`` (``R``; first order in ``d``)."""
        d = [graph.stores[n].group.minus(graph.stores[n].values[i], x0) for (n, i), x0 in zip(self.variables, self.x0)]
        cols = np.concatenate([layout.start[n][i] + np.arange(graph.stores[n].dim) for n, i in self.variables])
        D = len(cols)
        J = sp.csr_matrix((self.R.ravel(), (np.repeat(np.arange(D), D), np.tile(cols, D))), shape=(D, layout.size))
        return self.R @ np.concatenate(d) + self.c, J

    def remap(self, remaps: dict[str, np.ndarray]) -> None:
        self.variables = [(n, int(remaps[n][i])) for n, i in self.variables]


def _system(graph: FactorGraph, layout: baselines.Layout, prior: LinearPrior | None):
    """The factors' linear system and the stacked ``(r, J)`` with the prior's rows."""
    s = baselines.linearise(graph, layout)
    if prior is None:
        return s, s.r, s.J
    r, J = prior.rows(graph, layout)
    return s, np.concatenate([s.r, r]), sp.vstack([s.J, J]).tocsr()


def _lm(graph: FactorGraph, prior: LinearPrior | None, max_iterations: int = 50, tol: float = 1e-9) -> None:
    """LM (IRLS weights held within an iteration, as :func:`baselines.levenberg_marquardt`) with ``prior``."""
    layout = baselines.Layout.of(graph)
    s, r, J = _system(graph, layout, prior)

    def cost(trial, rr, weight):
        return float(np.dot(weight, trial.energy) + np.sum(rr[len(trial.r):] ** 2))

    c, mu = cost(s, r, s.weight), 1e-5
    for _ in range(max_iterations):
        H, g = (J.T @ J).tocsc(), J.T @ r
        diag = np.maximum(H.diagonal(), 1e-12)
        saved = baselines._snapshot(graph)
        while True:
            delta = baselines.factorize(H + sp.diags(mu * diag)).solve(-g)
            baselines.retract(graph, layout, delta)
            s2, r2, J2 = _system(graph, layout, prior)
            c2 = cost(s2, r2, s.weight)
            if c2 < c:
                break
            baselines._restore(graph, saved)
            mu *= 10.0
            if mu > 1e10:
                return
        mu = max(mu / 10.0, 1e-12)
        done = c - c2 <= tol * c or np.linalg.norm(delta) <= tol
        s, r, J = s2, r2, J2
        c = cost(s, r, s.weight)
        if done:
            return


def _marginal(graph: FactorGraph, removed: dict[str, np.ndarray], prior: LinearPrior | None) -> LinearPrior:
    """Schur complement onto their other free variables of the factors touching ``removed`` and ``prior``."""
    layout = baselines.Layout.of(graph)
    gone = {n: np.isin(np.arange(s.n), removed.get(n, [])) for n, s in graph.stores.items()}
    s = baselines.linearise(graph, layout)
    touch = []
    for b in graph.batches.values():
        if b.n:
            hit = np.zeros(b.n, dtype=bool)
            for e in b.edges:
                hit |= gone[e.store.name][e.var[: b.n]]
            touch.append(np.repeat(hit, b.factor.residual_dim))
    J, r = s.J[np.concatenate(touch)], s.r[np.concatenate(touch)]
    if prior is not None:
        rp, Jp = prior.rows(graph, layout)
        J, r = sp.vstack([J, Jp]).tocsr(), np.concatenate([r, rp])
    used = set(np.unique(J.indices).tolist())
    variables = [(n, int(i)) for n, start in layout.start.items() for i in np.flatnonzero(start >= 0)
                 if int(start[i]) in used]
    cols = {v: layout.start[v[0]][v[1]] + np.arange(graph.stores[v[0]].dim) for v in variables}
    a = np.concatenate([cols[v] for v in variables if gone[v[0]][v[1]]])
    keep = [v for v in variables if not gone[v[0]][v[1]]]
    b = np.concatenate([cols[v] for v in keep])
    Jd = J.toarray()
    Ja, Jb = Jd[:, a], Jd[:, b]
    Haa = Ja.T @ Ja
    X = np.linalg.solve(Haa + 1e-9 * np.mean(np.diag(Haa)) * np.eye(len(a)), np.column_stack([Ja.T @ Jb, Ja.T @ r]))
    Hab = Ja.T @ Jb
    return LinearPrior(graph, keep, Jb.T @ Jb - Hab.T @ X[:, :-1], Jb.T @ r - Hab.T @ X[:, -1])


def exact_fixed_lag(problem: PlanarProblem, config: PlanarConfig, noise: NoiseModel) -> np.ndarray:
    """Fixed-lag poses ``(N, K, 3)`` of the exact fixed-lag LM smoother (module docstring)."""
    team = PlanarTeam(problem, replace(config, marginalisation="messages"), noise)   # no GBP messages: folds nothing
    g, W, K = team.graph, config.window, len(problem.times)
    lagged = np.full((len(problem.robots), K, 3), np.nan)
    prior = None
    for k in range(K):
        if k - W >= 0:
            lagged[:, k - W] = team.pose(k - W)
            prior = _marginal(g, {"T_WB": team.wb[:, k - W], "T_WS": team.ws[:, k - W], "t_WM": team.wm[:, k - W]},
                              prior)
            prior.remap(team.marginalise_step(k - W))
        team.add_step(k)
        _lm(g, prior)
    for k in range(team.oldest, K):
        lagged[:, k] = team.pose(k)
    return lagged


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("dataset", nargs="?", default=str(DATA), help="an MRCLAM_DatasetN folder (default: dataset 6)")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--no-calib", action="store_true", help="hold the calibration fixed")
    p.add_argument("--calib-noise", action="store_true", help="perturb the calibration guess (the uncalibrated mode)")
    p.add_argument("--odometry-calib", action="store_true", help="estimate the command delay and turn-rate scale")
    p.add_argument("--noise", choices=["fitted", "paper"], default="fitted")
    p.add_argument("--window", type=int, default=30)
    p.add_argument("--marginalisation", choices=["joint", "messages"], default="joint",
                   help="how GBP's window marginalises the steps that leave it (PlanarConfig.marginalisation)")
    p.add_argument("--no-exact", action="store_true", help="skip the exact fixed-lag smoother (the slowest solve)")
    a = p.parse_args()
    log = read_mrclam(a.dataset, allow_missing_robots=True)
    cfg = PlanarConfig(calibrate=not a.no_calib, calib_noise=a.calib_noise, seed=a.seed, noise=a.noise,
                       window=a.window, odometry_calibration=a.odometry_calib, marginalisation=a.marginalisation)
    problem = prepare(log, cfg)
    noise = noise_model(problem, cfg)
    ate = {}

    def report(name: str, lagged: float, start: float, **extra) -> None:
        ate[name] = lagged
        print(json.dumps({"solve": name, "lagged_T_WB_ate_m": round(lagged, 4),
                          "wall_s": round(time.perf_counter() - start, 1), **extra}), flush=True)

    for name, c in (("gbp-fixed", replace(cfg, max_iters_per_step=0)), ("gbp", cfg)):
        t = time.perf_counter()
        gbp = solve_problem(problem, c, noise)
        report(name, gbp.metrics["lagged_T_WB_ate_m"], t,
               iterations_per_step=round(gbp.stats["iterations_per_step_mean"], 1))
    if "smoothed_T_WB_ate_m" in gbp.metrics:
        ate["gbp-smoothed"] = gbp.metrics["smoothed_T_WB_ate_m"]
        print(json.dumps({"solve": "gbp-smoothed", "T_WB_ate_m": round(ate["gbp-smoothed"], 4)}))
    if not a.no_exact:
        t = time.perf_counter()
        report("exact-fixed-lag", planar_errors(exact_fixed_lag(problem, cfg, noise), problem.groundtruth)["T_WB_ate_m"],
               t)
    lm = batch_reference(log, cfg, initial=gbp, noise=noise, max_iterations=300)
    ate["batch"] = lm.metrics["T_WB_ate_m"]
    print(json.dumps({"solve": "batch", "T_WB_ate_m": round(ate["batch"], 4), "wall_s": round(lm.stats["wall_time_s"], 1),
                      "converged": lm.stats["lm"][0]["converged"]}))
    print(json.dumps({"ratio_to_batch": {k: round(v / ate["batch"], 4) for k, v in ate.items()}}))
    gt, K = problem.groundtruth, len(problem.times)
    thirds = {}
    for lo, hi in ((0, K // 3), (K // 3, 2 * K // 3), (2 * K // 3, K)):
        a, b = (planar_errors(x[:, lo:hi], gt[:, lo:hi])["T_WB_ate_m"] for x in (gbp.poses_lagged, lm.poses))
        thirds[f"steps {lo}-{hi - 1}"] = {"gbp": round(a, 4), "batch": round(b, 4), "ratio": round(a / b, 3)}
    print(json.dumps({"by_third": thirds}))
    print(json.dumps({"T_BS_rotation_error_deg": {
        name: {"rms": round(r.metrics["T_BS_are_deg"], 2),
               "per_robot": np.round(np.rad2deg(np.abs(wrap_angle(r.T_BS[:, 2]))), 1).tolist()}
        for name, r in (("gbp", gbp), ("batch", lm))}}))


if __name__ == "__main__":
    main()
