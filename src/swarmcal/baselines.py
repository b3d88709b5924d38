"""Baseline solvers on the same factors and linearisations as GBP.

* :func:`levenberg_marquardt`: centralised sparse Levenberg-Marquardt over every free
  variable of a :class:`~swarmcal.gbp.FactorGraph` (the paper's "global NLLS LM").
* :func:`gauss_seidel`: block Gauss-Seidel with one block per robot; with a relaxation
  factor ``omega != 1`` it is block successive over-relaxation (SOR), the paper's
  distributed baselines (Sec. "Comparison with Distributed Factor-Graph Solvers").
* :func:`solve_with`: either of them on the whole graph of a dataset, returning a
  :class:`~swarmcal.team.SolveResult` like :func:`swarmcal.team.solve`.

Both solvers stack every factor batch's whitened residuals and Jacobians
(``FactorBatch.linearise`` at the variables' current values) into one sparse
system ``J delta ~= -r`` whose columns are the tangent steps of the free variables,
ordered robot by robot (``store.owner``); fixed variables are constants. Robust
kernels are iteratively reweighted least squares: a factor's rows are scaled by
``sqrt(robust_weight(energy))`` at the current linearisation point.
"""

from __future__ import annotations

import time
from dataclasses import asdict, dataclass
from typing import Callable, Literal

import numpy as np
import scipy.sparse as sp
import scipy.sparse.linalg as spla

from swarmcal.gbp.graph import FactorGraph
from swarmcal.gbp.robust import robust_weight
from swarmcal.io import Dataset
from swarmcal.team import Formulation, SolveResult, SolverConfig, Team, se3_sigma

Solver = Literal["lm", "gs", "sor"]
LinearSolver = Literal["auto", "direct", "pcg"]

#: Largest number of columns that "auto" solves (and LM marginals use) with a direct sparse LU.
DIRECT_LIMIT = 8000

#: Relaxation factor of block SOR. Murai et al. use "the relaxation parameter reported in
#: Choudhary et al., IJRR 2017"; that value could not be checked here (the authors'
#: distributed-mapper code defaults to gamma = 1, i.e. Gauss-Seidel), so this is the
#: value this project's lead gave for it.
SOR_RELAXATION = 1.9


@dataclass
class Layout:
    """Columns of the free variables: ``start[store] (n,)`` first column, -1 when fixed.

    Columns are ordered by owner, then store, then index, so robot ``k`` owns the
    contiguous columns ``bounds[k]:bounds[k + 1]``; ``size`` is the number of columns.
    """

    start: dict[str, np.ndarray]
    bounds: np.ndarray
    size: int

    @classmethod
    def of(cls, graph: FactorGraph) -> "Layout":
        stores = [s for s in graph.stores.values() if s.n]
        for s in stores:
            if s.prior_lam[: s.n].any():
                raise NotImplementedError(f"store {s.name} has unary priors (marginalised history)")
        free = [np.flatnonzero(~s.fixed[: s.n]) for s in stores]
        owner = np.concatenate([s.owner[i] for s, i in zip(stores, free)])
        which = np.concatenate([np.full(len(i), k) for k, i in enumerate(free)])
        var = np.concatenate(free)
        order = np.lexsort((var, which, owner))
        owner, which, var = owner[order], which[order], var[order]
        first = np.concatenate([[0], np.cumsum(np.array([s.dim for s in stores])[which])])
        start = {s.name: np.full(s.n, -1) for s in stores}
        for k, s in enumerate(stores):
            start[s.name][var[which == k]] = first[:-1][which == k]
        robots = int(owner.max()) + 1 if len(owner) else 0
        bounds = first[np.searchsorted(owner, np.arange(robots + 1))]
        return cls(start, bounds, int(first[-1]))


@dataclass
class LinearSystem:
    """``J (rows, cols)`` sparse whitened, reweighted Jacobian and ``r (rows,)`` residual;
    ``energy``, ``weight`` ``(factors,)`` of every factor, batches concatenated."""

    J: sp.csr_matrix
    r: np.ndarray
    energy: np.ndarray
    weight: np.ndarray

    def cost(self, weight: np.ndarray | None = None) -> float:
        """Weighted energy ``sum_f w_f E_f`` (the weights of this system unless given)."""
        return float(np.dot(self.weight if weight is None else weight, self.energy))


def linearise(graph: FactorGraph, layout: Layout, robust: bool = True) -> LinearSystem:
    """Linearise every factor at the current values into one sparse system (see module)."""
    cfg = graph.config
    rows, cols, vals, res, energies, weights = [], [], [], [], [], []
    row0 = 0
    for batch in graph.batches.values():
        n, m = batch.n, batch.factor.residual_dim
        if not n:
            continue
        r, J, energy = batch.linearise([e.store.values[e.var[:n]] for e in batch.edges])
        weight = robust_weight(energy, batch.robust, cfg.dcs_phi, cfg.huber_k, m) if robust else np.ones(n)
        s = np.sqrt(weight)
        r, J = r * s[:, None], J * s[:, None, None]
        row = row0 + np.arange(n * m).reshape(n, m)
        for i, e in enumerate(batch.edges):
            c = layout.start[e.store.name][e.var[:n]]
            keep = c >= 0
            lo, hi = batch.offsets[i], batch.offsets[i + 1]
            shape = (int(keep.sum()), m, hi - lo)
            rows.append(np.broadcast_to(row[keep][:, :, None], shape).ravel())
            cols.append(np.broadcast_to(c[keep][:, None, None] + np.arange(hi - lo), shape).ravel())
            vals.append(J[keep, :, lo:hi].ravel())
        res.append(r.ravel())
        energies.append(energy)
        weights.append(weight)
        row0 += n * m
    J = sp.csr_matrix((np.concatenate(vals), (np.concatenate(rows), np.concatenate(cols))),
                      shape=(row0, layout.size))
    return LinearSystem(J, np.concatenate(res), np.concatenate(energies), np.concatenate(weights))


def factorize(A: sp.spmatrix) -> spla.SuperLU:
    """Sparse LU of a symmetric positive definite ``A`` in SuperLU's symmetric mode
    (minimum degree on ``A^T + A``, diagonal pivots), ~2x faster than the default."""
    return spla.splu(A.tocsc(), permc_spec="MMD_AT_PLUS_A", diag_pivot_thresh=0.0,
                     options={"SymmetricMode": True})


def solve_spd(A: sp.spmatrix, b: np.ndarray, bounds: np.ndarray, method: LinearSolver = "auto",
              rtol: float = 1e-10) -> np.ndarray:
    """Solve ``A x = b`` for a sparse symmetric positive definite ``A (n, n)``.

    ``"direct"``: sparse LU. ``"pcg"``: conjugate gradients to relative residual ``rtol``,
    preconditioned by the LU of each robot's diagonal block ``bounds[k]:bounds[k + 1]``
    (block Jacobi; the tight calibration relations are inside a robot). ``"auto"``: direct
    up to :data:`DIRECT_LIMIT` columns (SuperLU's fill-in makes it minutes at 64 x 50).
    """
    if method == "direct" or (method == "auto" and A.shape[0] <= DIRECT_LIMIT):
        return factorize(A).solve(b)
    A = A.tocsc()
    blocks = [(lo, hi, factorize(A[lo:hi, lo:hi])) for lo, hi in zip(bounds[:-1], bounds[1:]) if hi > lo]

    def precondition(x: np.ndarray) -> np.ndarray:
        out = np.empty_like(x)
        for lo, hi, lu in blocks:
            out[lo:hi] = lu.solve(x[lo:hi])
        return out

    M = spla.LinearOperator(A.shape, precondition)
    return spla.cg(A, b, rtol=rtol, atol=0.0, M=M, maxiter=10 * A.shape[0])[0]


def _snapshot(graph: FactorGraph) -> dict[str, np.ndarray]:
    return {name: s.values[: s.n].copy() for name, s in graph.stores.items()}


def _restore(graph: FactorGraph, values: dict[str, np.ndarray]) -> None:
    for name, v in values.items():
        graph.stores[name].values[: len(v)] = v


def retract(graph: FactorGraph, layout: Layout, delta: np.ndarray, cols: slice = slice(None)) -> None:
    """``X <- X (+) delta`` for the free variables whose columns lie in ``cols``.

    ``delta`` holds the steps of columns ``cols`` of ``layout`` (all columns by default).
    Only values move: GBP beliefs and messages are left as they are.
    """
    lo, hi, _ = cols.indices(layout.size)
    for name, start in layout.start.items():
        idx = np.flatnonzero((start >= lo) & (start < hi))
        if len(idx):
            s = graph.stores[name]
            step = delta[start[idx, None] - lo + np.arange(s.dim)]
            s.values[idx] = s.group.plus(s.values[idx], step)


def levenberg_marquardt(graph: FactorGraph, max_iterations: int = 100, tol: float = 1e-10,
                        robust: bool = True, callback: Callable[[int], None] | None = None,
                        initial_damping: float = 1e-5, linear_solver: LinearSolver = "auto") -> dict:
    """Centralised sparse LM on every free variable of ``graph``, in place on the stores' values.

    Solves ``(H + mu diag(H)) delta = -J^T r`` with ``H = J^T J`` (:func:`solve_spd`); a step is
    accepted when the weighted cost falls (weights held at the current point, IRLS), and
    then ``mu /= 10``, otherwise the values are restored and ``mu *= 10``. Stops when the
    relative cost decrease is below ``tol``, the step is below ``tol`` (relative to the
    state's scale, ~1), or ``mu`` exceeds ``1e10``. ``callback(k)`` runs after iteration ``k``
    (1-based). Returns ``iterations``, ``cost`` (final weighted energy ``sum w E``, twice
    GTSAM's error), ``cost_per_iteration`` (initial first), ``converged``.
    """
    layout = Layout.of(graph)
    system = linearise(graph, layout, robust)
    costs = [system.cost()]
    mu, converged, k = initial_damping, False, 0
    while k < max_iterations and not converged:
        H = (system.J.T @ system.J).tocsc()
        g = system.J.T @ system.r
        diag = np.maximum(H.diagonal(), 1e-12)
        saved = _snapshot(graph)
        while True:
            delta = solve_spd(H + sp.diags(mu * diag), -g, layout.bounds, linear_solver)
            retract(graph, layout, delta)
            trial = linearise(graph, layout, robust)
            new_cost = trial.cost(system.weight)
            if new_cost < costs[-1]:
                break
            _restore(graph, saved)
            mu *= 10.0
            if mu > 1e10:
                return _lm_stats(k, costs, True)
        k += 1
        converged = bool(costs[-1] - new_cost <= tol * costs[-1] or np.linalg.norm(delta) <= tol)
        mu = max(mu / 10.0, 1e-12)
        system = trial
        costs.append(system.cost())
        if callback is not None:
            callback(k)
    return _lm_stats(k, costs, converged)


def _lm_stats(iterations: int, costs: list[float], converged: bool) -> dict:
    return {"iterations": iterations, "cost": costs[-1], "cost_per_iteration": costs, "converged": converged}


def gauss_seidel(graph: FactorGraph, sweeps: int, relaxation: float = 1.0, robust: bool = True,
                 callback: Callable[[int], None] | None = None) -> dict:
    """Block Gauss-Seidel (``relaxation = 1``) or block SOR over robots, in place on the values.

    A sweep updates robots ``0..N-1`` in order: robot ``k`` relinearises every factor at the
    current values (its neighbours' latest), solves the Gauss-Newton normal equations
    ``J_k^T J_k delta_k = -J_k^T r`` of its own column block ``J_k`` and moves its variables
    by ``relaxation * delta_k``. ``callback(s)`` runs after sweep ``s`` (1-based). Returns
    ``iterations`` (sweeps) and ``cost_per_iteration`` (the weighted energy, initial first).
    """
    layout = Layout.of(graph)
    costs = [linearise(graph, layout, robust).cost()]
    for sweep in range(1, sweeps + 1):
        for lo, hi in zip(layout.bounds[:-1], layout.bounds[1:]):
            if hi == lo:
                continue
            system = linearise(graph, layout, robust)
            Jk = system.J[:, lo:hi]
            delta = factorize(Jk.T @ Jk).solve(-(Jk.T @ system.r))
            retract(graph, layout, relaxation * delta, slice(lo, hi))
        costs.append(linearise(graph, layout, robust).cost())
        if callback is not None:
            callback(sweep)
    return {"iterations": sweeps, "cost": costs[-1], "cost_per_iteration": costs}


def marginal_covariances(graph: FactorGraph, names: list[str], robust: bool = True,
                         chunk: int = 1024) -> dict[str, np.ndarray]:
    """Marginal covariances ``(n, d, d)`` of the named stores from ``H = J^T J`` at the current values.

    Solves ``H X = E`` for the stores' columns in chunks (one LU of ``H``) and keeps the
    diagonal blocks; fixed variables get zero covariance.
    """
    layout = Layout.of(graph)
    system = linearise(graph, layout, robust)
    lu = factorize(system.J.T @ system.J)
    out = {}
    for name in names:
        s = graph.stores[name]
        start = layout.start[name]
        free = np.flatnonzero(start >= 0)
        cols = start[free, None] + np.arange(s.dim)              # (k, d)
        cov = np.zeros((s.n, s.dim, s.dim))
        step = max(1, chunk // s.dim)
        for a in range(0, len(free), step):
            c = cols[a:a + step]
            rhs = np.zeros((layout.size, c.size))
            rhs[c.ravel(), np.arange(c.size)] = 1.0
            x = lu.solve(rhs)[c.ravel()].reshape(len(c), s.dim, len(c), s.dim)
            cov[free[a:a + len(c)]] = x[np.arange(len(c)), :, np.arange(len(c)), :]
        out[name] = cov
    return out


def solve_with(dataset: Dataset, solver: Solver, config: SolverConfig | None = None, iterations: int = 100,
               callback: Callable[[Team, int], None] | None = None, sigmas: bool = False,
               formulation: Formulation = "four_variable", tol: float = 1e-10) -> SolveResult:
    """Solve the whole graph of ``dataset`` with ``"lm"``, ``"gs"`` or ``"sor"`` (:data:`SOR_RELAXATION`).

    ``iterations``: LM's maximum iterations, or the number of GS / SOR sweeps; robust kernels
    follow ``config.robust`` ("none" disables them). ``callback(team, k)`` runs after every
    iteration / sweep, like ``robots.solve``'s ``on_iteration``. With ``sigmas``, LM's estimate
    carries marginal sigmas from ``J^T J`` at the solution when the problem has at most
    :data:`DIRECT_LIMIT` columns (:func:`marginal_covariances`, seconds at 16 robots x 10 steps);
    otherwise, and for GS / SOR, none. ``formulation``: the graph solved (see
    :class:`~swarmcal.team.Team`); the four-variable one has no ``T_WS`` / ``t_WM``
    variables and no soft calibration constraints, so it is smaller and better conditioned.
    A dataset with the catalogue's other sensors (``dataset.observations``) is solved in the restructured
    formulation, on the same graph as GBP. ``tol``: LM's relative cost decrease at which it stops.
    """
    if solver not in ("lm", "gs", "sor"):
        raise ValueError(f"unknown solver {solver!r}; expected 'lm', 'gs' or 'sor'")
    config = config or SolverConfig()
    if dataset.observations:   # the catalogue's other sensors are factors of the restructured graph
        formulation = "restructured"
    team = Team(dataset, config, formulation=formulation)
    for t in range(dataset.steps + 1):
        team.add_step(t)
    g = team.graph
    hook = None if callback is None else (lambda k: callback(team, k))
    start = time.perf_counter()
    if solver == "lm":
        run = levenberg_marquardt(g, iterations, tol=tol, callback=hook)
    else:
        run = gauss_seidel(g, iterations, 1.0 if solver == "gs" else SOR_RELAXATION, callback=hook)
    wall = time.perf_counter() - start
    estimate = team.estimate(with_sigma=False)
    if solver == "lm" and sigmas and Layout.of(g).size <= DIRECT_LIMIT:
        names = ["T_WB", "T_BS", "t_BM"] if config.calibrate else ["T_WB"]
        cov = marginal_covariances(g, names)
        estimate.pose_sigma = se3_sigma(estimate.poses, cov["T_WB"][team.wb])
        if config.calibrate:
            estimate.bs_sigma = se3_sigma(estimate.T_BS, cov["T_BS"][team.bs])
            estimate.bm_sigma = np.sqrt(np.diagonal(cov["t_BM"][team.bm], axis1=-2, axis2=-1))
    stats = {
        "solver": solver,
        "settings": asdict(config),
        "relaxation": SOR_RELAXATION if solver == "sor" else None,
        "wall_time_s": wall,
        "variables": int(sum(s.n for s in g.stores.values())),
        "factors": int(sum(b.n for b in g.batches.values())),
        "inter_robot_edges": team.inter_robot_edges(),
        **run,
    }
    return SolveResult(estimate, stats)
