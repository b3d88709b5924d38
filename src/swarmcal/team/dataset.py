"""The team of a swarmcal dataset (``docs/format.md``, the paper's simulator), over SE(3) or, for a
2D dataset, SE(2), and its distributed solve.

Step ``t`` adds every local robot's ``T_WB(t)`` by dead reckoning from its previous estimate and
the current calibration, the start prior (``t = 0``) or the odometry factor, and the
range-bearing factors of the measurements of step ``t`` that local robots made.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass, replace
from typing import Callable

import numpy as np

from swarmcal.evaluation import evaluate
from swarmcal.io import Dataset, Estimate
from swarmcal.marginals import team_covariance
from swarmcal.team.config import Formulation, SolverConfig
from swarmcal import sensors
from swarmcal.sensors import Observations
from swarmcal.team.graph import TeamGraph, pose_sigma, tag_priors
from swarmcal.team.solve import Run, run


class Team(TeamGraph):
    """The team's graph, built step by step from a :class:`~swarmcal.io.Dataset`."""

    def __init__(self, dataset: Dataset, config: SolverConfig, owners: np.ndarray | None = None,
                 formulation: Formulation = "restructured", local: np.ndarray | None = None) -> None:
        """``owners``, ``local``, ``formulation``: as in :class:`~swarmcal.team.graph.TeamGraph`."""
        ds = self.ds = dataset
        N, G = len(ds.robots), dataset.group
        prior = (ds.T_BS, pose_sigma(G, ds.bs_sigma), ds.t_BM, np.repeat(ds.bm_sigma[:, None], ds.dim, axis=1))
        self.observations = dict(ds.observations)
        if len(ds.meas_t) or not self.observations:
            self.observations["range_bearing"] = Observations(ds.meas_t, ds.meas_observer, ds.meas_target, ds.meas_z,
                                                              ds.meas_sigma)
        if self.observations.keys() - {"range_bearing"} and formulation != "restructured":
            raise ValueError(f"the sensors {', '.join(sorted(self.observations))} are solved in the restructured "
                             f"formulation only")
        catalogue = [sensors.get(name) for name in self.observations]
        L = 0 if ds.landmarks is None else len(ds.landmarks.ids)
        super().__init__(G, N, config, ds.T_BS, ds.t_BM, prior, owners=owners, local=local,
                         formulation=formulation, landmarks=L, tags=tag_priors(ds.tags, N, ds.dim),
                         sensors=[s for s in catalogue if s.name != "range_bearing"])
        self._catalogue = catalogue
        self._bounds = {name: obs.step_bounds(ds.steps + 1) for name, obs in self.observations.items()}
        if L:   # each robot holds its own copy of every landmark (an anchor), with the landmark's prior
            lm = ds.landmarks
            m = self.mine
            self.lm = np.full((N, L), -1)
            self.lm[m] = self.add_landmarks(np.tile(lm.position, (len(m), 1)), np.repeat(m, L),
                                            np.repeat(np.tile(lm.sigma, len(m))[:, None], ds.dim, axis=1)).reshape(-1, L)

    def add_step(self, t: int) -> None:
        """Add step ``t``: new variables by dead reckoning and the current calibration, then factors."""
        ds, m, G = self.ds, self.mine, self.group
        if t == 0:
            self.add_poses(0, ds.prior[m])
            self.add_prior(0, ds.prior[m], pose_sigma(G, ds.prior_sigma[m]))
        else:
            self.add_poses(t, G.compose(self.T_WB(t - 1), ds.odometry[m, t - 1]))
            self.add_odometry(t, ds.odometry[m, t - 1], pose_sigma(G, ds.odometry_sigma[m, t - 1]))
        self.comm.positions = self._positions(t)
        for sensor in self._catalogue:
            bounds = self._bounds[sensor.name]
            sensor.add(self, t, self.observations[sensor.name].at(slice(bounds[t], bounds[t + 1])))

    def _tags(self) -> np.ndarray | None:
        return None if self.ds.tags is None or not self.local.all() else self.tag_values(self.ds.tags)

    def _positions(self, t: int) -> np.ndarray:
        """Robot positions ``(N, d)`` for the radio range: the truth where known, else the estimate."""
        if self.ds.groundtruth is not None:
            return self.group.translation(self.ds.groundtruth.poses[:, t])
        return self.positions(t)

    def estimate(self, with_sigma: bool = True) -> Estimate:
        """The current values of the steps in the graph (later steps by dead reckoning; no window)."""
        ds, m = self.ds, self.mine
        poses = np.empty((len(m), ds.steps + 1) + self.group.param_shape)
        done = self.steps_added
        poses[:, :done] = self.graph.stores["T_WB"].values[self.wb[m, :done]]
        for t in range(done, ds.steps + 1):
            poses[:, t] = self.group.compose(poses[:, t - 1], ds.odometry[m, t - 1])
        T_BS, t_BM = self.calibration()
        est = Estimate(robots=[ds.robots[i] for i in m], poses=poses, T_BS=T_BS, t_BM=t_BM, tags=self._tags())
        if with_sigma and done == ds.steps + 1:
            cov = self.graph.stores["T_WB"].covariance()[self.wb[m, :done]]
            add_sigmas(est, cov, self, self.config.calibrate)
        return est

    def estimate_of(self, result: Run, output: str) -> Estimate:
        """The estimate of a solve ``result`` (:func:`~swarmcal.team.solve.run`) for ``output``."""
        T_BS, t_BM = self.calibration()
        est = Estimate(robots=[self.ds.robots[i] for i in self.mine], poses=result.poses(output).copy(),
                       T_BS=T_BS, t_BM=t_BM, tags=self._tags())
        self.covariance_cost = team_covariance(est, self, result.covariance(output), self.config.covariance,
                                               self.config.seed, output, result.marginals)
        return est


def se3_sigma(X: np.ndarray, cov: np.ndarray) -> np.ndarray:
    """Marginal std ``(..., 6)`` of poses ``X (..., 4, 4)`` (``(..., 3)`` of SE(2) poses ``(..., 3, 3)``):
    translation in the parent frame, rotation in the body frame.

    With the right perturbation ``t = t_bar + R rho``, the translation covariance is ``R C R^T``.
    """
    d = X.shape[-1] - 1
    R = X[..., :d, :d]
    ct = R @ cov[..., :d, :d] @ np.swapaxes(R, -1, -2)
    var = np.concatenate([np.diagonal(ct, axis1=-2, axis2=-1), np.diagonal(cov[..., d:, d:], axis1=-2, axis2=-1)],
                         axis=-1)
    return np.sqrt(np.maximum(var, 0.0))


def add_sigmas(est: Estimate, pose_cov: np.ndarray, team: TeamGraph, calibrated: bool) -> None:
    """Fill ``est``'s marginal standard deviations from ``pose_cov (n, K, dof, dof)`` and the team's
    calibration beliefs."""
    est.pose_sigma = se3_sigma(est.poses, pose_cov)
    if calibrated:
        bs_cov, bm_cov = team.calibration_covariance()
        est.bs_sigma = se3_sigma(est.T_BS, bs_cov)
        est.bm_sigma = np.sqrt(np.maximum(np.diagonal(bm_cov, axis1=-2, axis2=-1), 0.0))


@dataclass
class SolveResult:
    estimate: Estimate
    stats: dict


def solve(dataset: Dataset, config: SolverConfig | None = None,
          progress: Callable | None = None, on_iteration: Callable[[TeamGraph, int], None] | None = None,
          owners: np.ndarray | None = None) -> SolveResult:
    """The distributed GBP solve of ``dataset``: incremental (the paper), windowed (``config.window``)
    or on the whole graph (``config.batch``); the estimate is ``config.output``'s trajectory.

    ``progress(iterable, total, desc)`` wraps the step loop (a progress bar); ``on_iteration(team, k)``
    is called after every iteration (for error-vs-iteration curves); ``owners`` as in :class:`Team`.
    """
    config = config or SolverConfig()
    team = Team(dataset, config, owners)
    gt = dataset.groundtruth
    curve: list[dict] = []

    def on_step(team: Team, t: int) -> None:   # the error of the part of the trajectory solved so far
        if gt is not None and config.window is None:
            est = team.estimate(with_sigma=False)
            curve.append({"step": t, **evaluate(replace(est, poses=est.poses[:, : t + 1]),
                                                replace(gt, poses=gt.poses[:, : t + 1]))})

    result = run(team, dataset.steps + 1, config, progress, "solving", on_step, on_iteration)
    variables, factor_count = team.size()
    stats = {
        "solver": "gbp",
        "settings": asdict(config),
        "iterations": int(team.graph.iterations),
        "wall_time_s": result.wall_time_s,
        "variables": variables,
        "factors": factor_count,
        "inter_robot_edges": team.inter_robot_edges(),
        "inter_robot_messages_sent": team.comm.sent,
        "inter_robot_messages_delivered": team.comm.delivered,
        "pairs_in_range": team.comm.pairs_in_range(),
        "error_per_step": curve,
        "step_time_s": result.step_time_s,
        "rss_mib": result.rss_mib,
        "conditionals": len(team.conditionals),
    }
    estimate = team.estimate_of(result, config.output)
    stats["covariance"] = team.covariance_cost | {"recorded_cpu_s": result.covariance_s,
                                                  "recorded_bytes_per_robot": result.covariance_bytes}
    return SolveResult(estimate, stats)
