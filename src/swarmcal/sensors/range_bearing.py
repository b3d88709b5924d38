"""Range-bearing from a robot's sensor S to another robot's marker M: the paper's sensor.

Its factor is :class:`~swarmcal.factors.RangeBearing` on ``(T_WS, t_WM)`` (the restructured graph of
the paper's Fig. 4, right) or :class:`~swarmcal.factors.RangeBearingFourVariable` for the centralised
baselines; the team graph attaches it (:meth:`~swarmcal.team.graph.TeamGraph.add_range_bearing`,
which also places a mirrored marker where the measurement puts it). Its rows are ``measurements.csv``
(version 1 of the dataset format).
"""

from __future__ import annotations

from swarmcal.sensors.base import Observations, Sensor, register
from swarmcal.team.graph import edge_id


@register
class RangeBearingSensor(Sensor):
    """The paper's camera and marker (``measurements.csv``)."""

    name = "range_bearing"
    file = "measurements.csv"

    def declare(self, team) -> None:
        """Its batches are the team graph's own (the engine's shape was built around it)."""

    def add(self, team, k: int, obs: Observations) -> None:
        team.add_range_bearing(k, obs.observer, obs.target, obs.z, obs.sigma, edge_id(k, obs.observer, obs.target))
