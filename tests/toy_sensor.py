"""A toy sensor defined only here, to show that a new sensor needs no change outside its own module:
an altimeter that measures the height of the robot's base in the world, ``z = t_WB.z``, published in a
bag as ``sensor_msgs/Range`` on each robot's TOPICS.toml key ``altitude``. Robot processes load it as a
plugin: ``SWARMCAL_SENSORS=toy_sensor`` with this folder on ``PYTHONPATH``."""

from __future__ import annotations

import dataclasses

import numpy as np

from swarmcal import io
from swarmcal.factors import Factor
from swarmcal.lie import SE3, Group
from swarmcal.ros.cdr import decode_ranges, encode_range
from swarmcal.sensors import Observations, Sensor, StepGrid, Topic, register

#: the altimeter's noise, m (a bag's Range message carries none)
SIGMA = 0.01


@dataclasses.dataclass(frozen=True)
class Altitude(Factor):
    """Slot ``(T_WB: SE(3),)``; measurement ``(B, 1)`` m; ``r = t_WB.z - z``."""

    @property
    def variable_groups(self) -> tuple[Group, ...]:
        return (SE3,)

    @property
    def residual_dim(self) -> int:
        return 1

    @property
    def measurement_shape(self) -> tuple[int, ...]:
        return (1,)

    def _evaluate(self, values, measurement, jacobians):
        (T,) = values
        r = T[:, 2:3, 3] - measurement
        if not jacobians:
            return r, None
        J = np.zeros((len(T), 1, 6))
        J[:, 0, :3] = T[:, 2, :3]          # d t / d rho = R
        return r, [J]


@register
class Altimeter(Sensor):
    name = "altimeter"
    file = "altitudes.csv"
    columns = {"t": io.STEP, "observer": io.ROBOT, "altitude": io.NUMBER, "sigma_altitude": io.SIGMA}
    topic = Topic("altitude", ("sensor_msgs/msg/Range",))

    def declare(self, team) -> None:
        team.graph.add_batch("altitude", Altitude(), ["T_WB"], robust=team.config.robust)

    def add(self, team, k: int, obs: Observations) -> None:
        obs = obs.at(team.local[obs.observer])
        if len(obs):
            team.graph.add_factors("altitude", [team.wb[obs.observer, k]], obs.z, obs.sigma, team.robot[obs.observer])

    def parse(self, table, ctx) -> Observations:
        io.unique_rows(table, [table["t"], table["observer"]], "this (t, observer)")
        return Observations(table["t"], table["observer"], np.full(len(table["t"]), -1), table["altitude"][:, None],
                            table["sigma_altitude"][:, None])

    def values(self, obs: Observations, ctx) -> dict:
        return {"t": obs.t, "observer": obs.observer, "altitude": obs.z[:, 0], "sigma_altitude": obs.sigma[:, 0]}

    def simulate(self, c, ds, rng) -> None:
        gt = ds.groundtruth
        o, t = (a.ravel() for a in np.meshgrid(np.arange(len(ds.robots)), np.arange(ds.steps + 1), indexing="ij"))
        z = gt.poses[o, t, 2, 3] + rng.normal(0.0, SIGMA, len(t))
        ds.observations[self.name] = Observations(t, o, np.full(len(t), -1), z[:, None], np.full((len(t), 1), SIGMA))

    def to_messages(self, obs: Observations, robot: str, times: np.ndarray) -> list[tuple[float, str, bytes]]:
        return [(float(times[k]), self.topic.types[0], encode_range(float(times[k]), f"{robot}/altimeter", float(z)))
                for k, z in zip(obs.t, obs.z[:, 0])]

    def from_messages(self, robot: int, msgtype: str, raws: list, grid: StepGrid):
        t, (_, _, z), ok = decode_ranges(raws)
        k = grid.step_at(t)
        keep = ok & np.isfinite(z) & (k >= 0)
        _, first = np.unique(k[keep], return_index=True)      # the first of each step
        k, z = k[keep][first], z[keep][first].astype(float)
        skipped = {"undecodable": int((~ok).sum()), "outside": int((ok & ~keep).sum()),
                   "repeated": int(keep.sum() - len(first))}
        return Observations(k, np.full(len(k), robot), np.full(len(k), -1), z[:, None], np.full((len(k), 1), SIGMA)), skipped
