"""Relative pose: the full pose of another robot's base in the observer's base (a fiducial detector such
as AprilTag, or an inter-robot scan match), ``z = T_{B_o(k) B_g(k)}``.

The detector measures the target in its own frame S and its extrinsics were applied with the factory
calibration ``T_BS0`` (the dataset's calibration prior): ``z = T_BS0 T_{S B_g}``. So the factor is a
:class:`~swarmcal.factors.Between` on ``(T_WS observer, T_WB target)`` with measurement ``T_BS0^-1 z``,
which calibrates the observer's ``T_BS`` through the sensor calibration factor; the target's
``T_WB(k)`` crosses robot boundaries.
"""

from __future__ import annotations

import numpy as np

from swarmcal import io
from swarmcal.factors import Between
from swarmcal.sensors.base import Observations, Sensor, register
from swarmcal.team.graph import pose_sigma


@register
class RelativePoseSensor(Sensor):
    """Relative poses of other robots (``relative_poses.csv``)."""

    name = "relative_pose"
    file = "relative_poses.csv"
    columns = {"t": io.STEP, "observer": io.ROBOT, "target": io.ROBOT, **io._pose_columns(),
               **io._sigma_columns(("sigma_t", "sigma_r"))}

    def parse(self, table, ctx: io.Context) -> Observations:
        io._distinct(table)
        io.unique_rows(table, [table["t"], table["observer"], table["target"]], "this (t, observer, target)")
        sigma = pose_sigma(io.POSE_GROUPS[ctx.dim], table.stack(("sigma_t", "sigma_r")))
        return Observations(table["t"], table["observer"], table["target"], io._poses(table), sigma)

    def simulate(self, c, ds: io.Dataset, rng: np.random.Generator) -> None:
        """Relative poses of the range-bearing sensor's selection (:func:`swarmcal.sim.observed`), measured in S
        with noise ``(relative_sigma_t, relative_sigma_r)`` and moved to B with the factory ``ds.T_BS``."""
        from swarmcal.sim import _corrupt, observed

        gt, G = ds.groundtruth, ds.group
        T_WS = G.compose(gt.poses, gt.T_BS[:, None])
        t, o, g, _ = observed(c, T_WS, G.act(gt.poses, gt.t_BM[:, None]))
        T_SG = _corrupt(rng, G.compose(G.inverse(T_WS[o, t]), gt.poses[g, t]), c.relative_sigma_t, c.relative_sigma_r)
        sigma = pose_sigma(G, np.repeat([[c.relative_sigma_t, c.relative_sigma_r]], len(t), axis=0))
        ds.observations[self.name] = Observations(t, o, g, G.compose(ds.T_BS[o], T_SG), sigma)

    def values(self, obs: Observations, ctx: io.Context) -> dict:
        return {"t": obs.t, "observer": obs.observer, "target": obs.target, **io._pose_values(obs.z),
                "sigma_t": obs.sigma[:, 0], "sigma_r": obs.sigma[:, -1]}

    def declare(self, team) -> None:
        team.graph.add_batch("relative_pose", Between(team.group), ["T_WS", "T_WB"], robust=team.config.robust)

    def add(self, team, k: int, obs: Observations) -> None:
        obs = obs.at(team.local[obs.observer])
        if len(obs):
            G = team.group
            z = G.compose(G.inverse(team.T_BS0[obs.observer]), obs.z)
            team.graph.add_factors("relative_pose", [team.ws[obs.observer, k], team.wb[obs.target, k]], z, obs.sigma,
                                   team.robot[obs.observer])
