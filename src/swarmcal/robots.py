"""Robots, their sub-graphs, the communication model and the incremental solve.

Every robot ``i`` owns its variables ``T_WB(t)``, ``T_WS(t)``, ``t_WM(t)`` (every step),
``T_BS`` and ``t_BM``, and the factors of its own measurements, in the paper's
restructured graph (Fig. 4 right): sensor and marker calibration factors tie
``T_WS(t) = T_WB(t) T_BS`` and ``t_WM(t) = T_WB(t) t_BM`` inside the robot, so only
``T_WS`` / ``t_WM`` messages of range-bearing factors cross robot boundaries.

The whole team is simulated in one vectorised :class:`~swarmcal.gbp.FactorGraph`
whose variables and factors carry their owner; an edge between a factor and a
variable of different owners is an inter-robot link, and the
:class:`CommunicationModel` decides per iteration which of their messages arrive
(the last received message stands otherwise). With perfect communication this
is, by construction, centralised GBP on the union graph.
"""

from __future__ import annotations

import time
from dataclasses import asdict, dataclass, field, replace
from typing import Callable, Literal

import numpy as np

from swarmcal import factors
from swarmcal.evaluation import evaluate
from swarmcal.gbp import Backend, FactorBatch, FactorGraph, GBPConfig, Regulariser, RobustKernel
from swarmcal.io import Dataset, Estimate
from swarmcal.lie import SE3, Rn

RegulariserSchedule = Literal["bounded", "paper", "off"]
Formulation = Literal["restructured", "four_variable"]


@dataclass
class SolverConfig:
    """Settings of the distributed solve; defaults are the paper's (DCS, 30% dropout, 30 iterations)."""

    iters_per_step: int = 30
    calibrate: bool = True
    robust: RobustKernel = "dcs"
    dcs_phi: float = 10.0
    huber_k: float = 1.345
    dropout_internal: float = 0.3
    dropout_external: float = 0.3
    damping: float = 0.0
    regulariser: RegulariserSchedule = "bounded"
    comm_failure: float = 0.0
    comm_range: float = float("inf")
    calib_sigma: float = 1e-3
    batch: bool = False
    batch_iterations: int = 300
    seed: int = 0
    backend: Backend = "auto"

    def gbp_config(self) -> GBPConfig:
        reg = {"bounded": Regulariser(), "paper": Regulariser.paper(), "off": Regulariser.off()}[self.regulariser]
        return GBPConfig(regulariser=reg, dropout_internal=self.dropout_internal,
                         dropout_external=self.dropout_external, damping=self.damping,
                         dcs_phi=self.dcs_phi, huber_k=self.huber_k, seed=self.seed, backend=self.backend)


@dataclass
class CommunicationModel:
    """Which inter-robot messages arrive: each is lost with probability ``failure``, and none
    travels between robots further apart than ``radius`` metres (``positions (N, 3)``)."""

    failure: float = 0.0
    radius: float = float("inf")
    rng: np.random.Generator = field(default_factory=lambda: np.random.default_rng(0))
    positions: np.ndarray | None = None
    delivered: int = 0
    sent: int = 0

    def in_range(self, a: np.ndarray, b: np.ndarray) -> np.ndarray:
        """Whether robots ``a (k,)`` and ``b (k,)`` can talk now."""
        if not np.isfinite(self.radius) or self.positions is None:
            return np.ones(len(a), dtype=bool)
        return np.linalg.norm(self.positions[a] - self.positions[b], axis=-1) <= self.radius

    def __call__(self, batch: FactorBatch, slot: int, direction: str) -> np.ndarray | None:
        edge = batch.edges[slot]
        n = batch.n
        external = edge.external[:n]
        if not external.any():
            return None
        ok = self.in_range(batch.owner[:n], edge.store.owner[edge.var[:n]])
        if self.failure > 0.0:
            ok &= self.rng.random(n) >= self.failure
        self.sent += int(external.sum())
        self.delivered += int((ok & external).sum())
        return ok

    def pairs_in_range(self) -> float:
        """Fraction of robot pairs within ``radius`` at the current positions."""
        if self.positions is None or not np.isfinite(self.radius):
            return 1.0
        n = len(self.positions)
        i, j = np.triu_indices(n, 1)
        return float(self.in_range(i, j).mean()) if len(i) else 1.0


class Team:
    """The team's union graph, built step by step from a :class:`~swarmcal.io.Dataset`."""

    def __init__(self, dataset: Dataset, config: SolverConfig, owners: np.ndarray | None = None,
                 formulation: Formulation = "restructured") -> None:
        """``owners (N,)``: the robot (process) owning robot ``i``'s sub-graph; every robot owns its
        own by default, ``np.zeros(N)`` is one central solver over the union graph.

        ``formulation``: ``"restructured"`` (the paper's Fig. 4 right, what GBP runs) or
        ``"four_variable"`` (Fig. 4 left: range-bearing factors on the observer's ``T_WB``,
        ``T_BS`` and the target's ``T_WB``, ``t_BM``; no ``T_WS`` / ``t_WM``, no soft
        calibration constraints: what the centralised baselines solve).
        """
        self.ds, self.config, self.formulation = dataset, config, formulation
        N, T = len(dataset.robots), dataset.steps
        g = self.graph = FactorGraph(config.gbp_config())
        for name, group in (("T_WB", SE3), ("T_WS", SE3), ("T_BS", SE3), ("t_WM", Rn(3)), ("t_BM", Rn(3))):
            g.add_store(name, group)
        g.add_batch("prior", factors.Prior(SE3), ["T_WB"])
        g.add_batch("odometry", factors.Between(SE3), ["T_WB", "T_WB"])
        if formulation == "restructured":
            g.add_batch("range_bearing", factors.RangeBearing(3), ["T_WS", "t_WM"], robust=config.robust)
            g.add_batch("sensor_calibration", factors.SensorCalibration(SE3), ["T_WS", "T_WB", "T_BS"])
            g.add_batch("marker_calibration", factors.MarkerCalibration(3), ["t_WM", "T_WB", "t_BM"])
        elif formulation == "four_variable":
            g.add_batch("range_bearing", factors.RangeBearingFourVariable(3), ["T_WB", "T_BS", "T_WB", "t_BM"],
                        robust=config.robust)
        else:
            raise ValueError(f"unknown formulation {formulation!r}")
        g.add_batch("sensor_prior", factors.Prior(SE3), ["T_BS"])
        g.add_batch("marker_prior", factors.Prior(Rn(3)), ["t_BM"])
        self.robot = np.arange(N) if owners is None else np.asarray(owners, dtype=np.int64)
        self.wb = np.full((N, T + 1), -1)
        self.ws = np.full((N, T + 1), -1)
        self.wm = np.full((N, T + 1), -1)
        s = g.stores
        fixed = not config.calibrate
        self.bs = s["T_BS"].add(dataset.T_BS, owner=self.robot, fixed=fixed)
        self.bm = s["t_BM"].add(dataset.t_BM, owner=self.robot, fixed=fixed)
        if config.calibrate:
            g.add_factors("sensor_prior", [self.bs], dataset.T_BS, _pose_sigma(dataset.bs_sigma), self.robot)
            g.add_factors("marker_prior", [self.bm], dataset.t_BM, dataset.bm_sigma[:, None], self.robot)
        self.steps_added = 0
        self.comm = CommunicationModel(config.comm_failure, config.comm_range,
                                       np.random.default_rng(config.seed + 1))

    def add_step(self, t: int) -> None:
        """Add step ``t``: new variables by dead reckoning and the current calibration, then factors."""
        ds, g, s, r = self.ds, self.graph, self.graph.stores, self.robot
        if t == 0:
            T_WB = ds.prior
        else:
            T_WB = SE3.compose(s["T_WB"].values[self.wb[:, t - 1]], ds.odometry[:, t - 1])
        self.wb[:, t] = s["T_WB"].add(T_WB, owner=r)
        if t == 0:
            g.add_factors("prior", [self.wb[:, 0]], ds.prior, _pose_sigma(ds.prior_sigma), r)
        else:
            g.add_factors("odometry", [self.wb[:, t - 1], self.wb[:, t]], ds.odometry[:, t - 1],
                          _pose_sigma(ds.odometry_sigma[:, t - 1]), r)
        m = ds.meas_t == t
        obs, tgt = ds.meas_observer[m], ds.meas_target[m]
        if self.formulation == "four_variable":
            if m.any():
                g.add_factors("range_bearing", [self.wb[obs, t], self.bs[obs], self.wb[tgt, t], self.bm[tgt]],
                              ds.meas_z[m], ds.meas_sigma[m], r[obs])
        else:
            self.ws[:, t] = s["T_WS"].add(SE3.compose(T_WB, s["T_BS"].values[self.bs]), owner=r)
            self.wm[:, t] = s["t_WM"].add(SE3.act(T_WB, s["t_BM"].values[self.bm]), owner=r)
            c = self.config.calib_sigma
            g.add_factors("sensor_calibration", [self.ws[:, t], self.wb[:, t], self.bs], None, c, r)
            g.add_factors("marker_calibration", [self.wm[:, t], self.wb[:, t], self.bm], None, c, r)
            if m.any():
                g.add_factors("range_bearing", [self.ws[obs, t], self.wm[tgt, t]], ds.meas_z[m],
                              ds.meas_sigma[m], r[obs])
        self.steps_added = t + 1
        self.comm.positions = self._positions(t)

    def _positions(self, t: int) -> np.ndarray:
        """Robot positions ``(N, 3)`` for the radio range: the truth where known, else the estimate."""
        if self.ds.groundtruth is not None:
            return SE3.translation(self.ds.groundtruth.poses[:, t])
        return SE3.translation(self.graph.stores["T_WB"].values[self.wb[:, t]])

    def iterate(self, k: int = 1) -> None:
        for _ in range(k):
            self.graph.iterate(self.comm)

    def estimate(self, with_sigma: bool = True) -> Estimate:
        """The current estimate of the steps added so far (later steps by dead reckoning)."""
        s, T = self.graph.stores, self.ds.steps
        done = self.steps_added
        poses = np.empty((len(self.robot), T + 1, 4, 4))
        poses[:, :done] = s["T_WB"].values[self.wb[:, :done]]
        for t in range(done, T + 1):
            poses[:, t] = SE3.compose(poses[:, t - 1], self.ds.odometry[:, t - 1])
        est = Estimate(robots=list(self.ds.robots), poses=poses, T_BS=s["T_BS"].values[self.bs].copy(),
                       t_BM=s["t_BM"].values[self.bm].copy(), pose_sigma=None, bs_sigma=None, bm_sigma=None)
        if with_sigma and done == T + 1:
            cov_wb = s["T_WB"].covariance()[self.wb]
            est.pose_sigma = _se3_sigma(poses, cov_wb)
            if self.config.calibrate:
                est.bs_sigma = _se3_sigma(est.T_BS, s["T_BS"].covariance()[self.bs])
                est.bm_sigma = np.sqrt(np.diagonal(s["t_BM"].covariance()[self.bm], axis1=-2, axis2=-1))
        return est

    def inter_robot_edges(self) -> int:
        """Number of edges whose two ends belong to different robots (boundary links)."""
        return int(sum(e.external[: b.n].sum() for b in self.graph.batches.values() for e in b.edges))


def _pose_sigma(sig: np.ndarray) -> np.ndarray:
    """``(k, 2) [sigma_t, sigma_r]`` -> SE(3) residual sigmas ``(k, 6)``."""
    sig = np.asarray(sig, dtype=float)
    return np.repeat(sig, 3, axis=-1)


def _se3_sigma(X: np.ndarray, cov: np.ndarray) -> np.ndarray:
    """Marginal std ``(..., 6)``: translation in the parent frame, rotation in the body frame.

    With the right perturbation ``t = t_bar + R rho``, the translation covariance is ``R C R^T``.
    """
    R = SE3.rotation(X)
    ct = R @ cov[..., :3, :3] @ np.swapaxes(R, -1, -2)
    var = np.concatenate([np.diagonal(ct, axis1=-2, axis2=-1), np.diagonal(cov[..., 3:, 3:], axis1=-2, axis2=-1)],
                         axis=-1)
    return np.sqrt(np.maximum(var, 0.0))


def _error_so_far(team: Team, t: int) -> dict:
    """Errors of the estimate of steps ``0..t`` (the part of the trajectory solved so far)."""
    est = team.estimate(with_sigma=False)
    gt = team.ds.groundtruth
    return evaluate(replace(est, poses=est.poses[:, : t + 1]), replace(gt, poses=gt.poses[:, : t + 1]))


@dataclass
class SolveResult:
    estimate: Estimate
    stats: dict


def solve(dataset: Dataset, config: SolverConfig | None = None,
          progress: Callable | None = None, on_iteration: Callable[[Team, int], None] | None = None,
          owners: np.ndarray | None = None) -> SolveResult:
    """Run the distributed GBP solve, incrementally (the paper) or on the whole graph (``config.batch``).

    ``progress(iterable, total, desc)`` wraps the step loop (a progress bar); ``on_iteration(team, k)``
    is called after every iteration (for error-vs-iteration curves); ``owners`` as in :class:`Team`.
    """
    config = config or SolverConfig()
    team = Team(dataset, config, owners)
    T = dataset.steps
    wrap = progress or (lambda it, total, desc: it)
    curve: list[dict] = []
    start = time.perf_counter()
    k_total = 0

    def run(k: int) -> None:
        nonlocal k_total
        for _ in range(k):
            team.iterate(1)
            k_total += 1
            if on_iteration is not None:
                on_iteration(team, k_total)

    if config.batch:
        for t in range(T + 1):
            team.add_step(t)
        run(config.batch_iterations)
    else:
        for t in wrap(range(T + 1), T + 1, "solving"):
            team.add_step(t)
            run(config.iters_per_step)
            if dataset.groundtruth is not None:
                curve.append({"step": t, **_error_so_far(team, t)})
    wall = time.perf_counter() - start
    stats = {
        "solver": "gbp",
        "settings": asdict(config),
        "iterations": k_total,
        "wall_time_s": wall,
        "variables": int(sum(s.n for s in team.graph.stores.values())),
        "factors": int(sum(b.n for b in team.graph.batches.values())),
        "inter_robot_edges": team.inter_robot_edges(),
        "inter_robot_messages_sent": team.comm.sent,
        "inter_robot_messages_delivered": team.comm.delivered,
        "pairs_in_range": team.comm.pairs_in_range(),
        "error_per_step": curve,
    }
    return SolveResult(team.estimate(), stats)
