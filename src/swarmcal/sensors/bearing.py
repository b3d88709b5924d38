"""Bearing only: the direction from a robot's sensor S to another robot's marker M (a monocular camera).

:class:`Bearing` on ``(T_WS, t_WM)``, as range-bearing without the range: with ``p = T_WS^-1 * t_WM``
the azimuth ``atan2(p_y, p_x)`` in 2D, and the azimuth and elevation ``atan2(p_z, |p_xy|)`` in 3D,
residuals wrapped to (-pi, pi]. It calibrates ``T_BS`` and ``t_BM`` through the team graph's sensor
and marker calibration factors; only ``t_WM(k)`` crosses robot boundaries.
"""

from __future__ import annotations

import dataclasses

import numpy as np

from swarmcal import io
from swarmcal.factors import RangeBearing, _pose_group, _range_bearing, _to_local
from swarmcal.lie import wrap_angle
from swarmcal.sensors.base import Observations, Sensor, register


@dataclasses.dataclass(frozen=True)
class Bearing(RangeBearing):
    """Bearing from a sensor to a marker, ``dim`` in {2, 3}: :class:`~swarmcal.factors.RangeBearing`'s
    slots ``(T_WS: SE(dim), t_WM: R^dim)`` and model without the range row; measurement ``(B, dim - 1)``:
    azimuth (and elevation) in rad."""

    @property
    def residual_dim(self) -> int:
        return self.dim - 1

    @property
    def measurement_shape(self) -> tuple[int, ...]:
        return (self.dim - 1,)

    def compiled_linearisation(self) -> None:
        return None   # range-bearing's kernels have the range row

    def _evaluate(self, values, measurement, jacobians):
        T_WS, t_WM = values
        p, dp_dT, dp_dt = _to_local(_pose_group(self.dim), T_WS, t_WM, jacobians)
        h, dh_dp = _range_bearing(p, jacobians)
        r = wrap_angle(h[..., 1:] - measurement)
        if not jacobians:
            return r, None
        dh_dp = dh_dp[..., 1:, :]
        return r, [dh_dp @ dp_dT, dh_dp @ dp_dt]


def bearing(p: np.ndarray) -> np.ndarray:
    """The bearing ``(..., dim - 1)`` of points ``p (..., dim)`` in the sensor frame."""
    return _range_bearing(np.asarray(p, dtype=float), False)[0][..., 1:]


@register
class BearingSensor(Sensor):
    """Bearings from a robot's sensor to other robots' markers (``bearings.csv``)."""

    name = "bearing"
    file = "bearings.csv"
    columns = {"t": io.STEP, "observer": io.ROBOT, "target": io.ROBOT, "azimuth": io.NUMBER, "elevation": io.NUMBER,
               "sigma_azimuth": io.SIGMA, "sigma_elevation": io.SIGMA}

    def parse(self, table, ctx: io.Context) -> Observations:
        io._distinct(table)
        io.unique_rows(table, [table["t"], table["observer"], table["target"]], "this (t, observer, target)")
        return Observations(table["t"], table["observer"], table["target"], table.stack(("azimuth", "elevation")),
                            table.stack(("sigma_azimuth", "sigma_elevation")))

    def simulate(self, c, ds: io.Dataset, rng: np.random.Generator) -> None:
        """Bearings of the range-bearing sensor's selection (:func:`swarmcal.sim.observed`), with its noise."""
        from swarmcal.sim import observed

        gt, G = ds.groundtruth, ds.group
        t, o, g, z = observed(c, G.compose(gt.poses, gt.T_BS[:, None]), G.act(gt.poses, gt.t_BM[:, None]))
        sigma = np.full((len(t), ds.dim - 1), c.bearing_sigma)
        ds.observations[self.name] = Observations(t, o, g, wrap_angle(z[:, 1:] + rng.standard_normal(sigma.shape) * sigma),
                                                  sigma)

    def values(self, obs: Observations, ctx: io.Context) -> dict:
        return {"t": obs.t, "observer": obs.observer, "target": obs.target,
                **io._columns(("azimuth", "elevation"), obs.z), **io._columns(("sigma_azimuth", "sigma_elevation"), obs.sigma)}

    def declare(self, team) -> None:
        team.graph.add_batch("bearing", Bearing(team.d), ["T_WS", "t_WM"], robust=team.config.robust)
        team.add_crossing("bearing", 1)

    def add(self, team, k: int, obs: Observations) -> None:
        obs = obs.at(team.local[obs.observer])
        if len(obs):
            team.graph.add_factors("bearing", [team.ws[obs.observer, k], team.markers(k, obs.observer, obs.target)],
                                   obs.z, obs.sigma, team.robot[obs.observer],
                                   team.edge_ids("bearing", k, obs.observer, obs.target))
