"""Range between two antennas (UWB two-way ranging), or between an antenna and a landmark.

Each antenna is a *tag* A of its robot with the calibration ``a_B = (t_BA, b)``: its lever arm in
the base frame and a constant range offset (antenna delay, m), estimated online with a prior
(:class:`~swarmcal.factors.TagCalibration` ties them to the tag's world point ``a_W(k)`` of each
step). The factors, on the tags' world points:

* :class:`Range` ``(a_W observer, a_W target)``: ``h = |t_WA_o - t_WA_g| + b_o + b_g``;
* :class:`LandmarkRange` ``(a_W observer, landmark)``: ``h = |t_WA_o - t_WL| + b_o``.

Only the target's ``a_W(k)`` crosses robot boundaries. Non-line-of-sight ranges are the outliers:
the factors take the solver's robust kernel. A lever arm is observable only through the robot's
rotation (a robot that never turns leaves it to its prior).
"""

from __future__ import annotations

import dataclasses

import numpy as np

from swarmcal import io
from swarmcal.factors import SINGULAR, Factor, _pose_group
from swarmcal.lie import Group, Rn
from swarmcal.sensors.base import Observations, Sensor, register


def fitted_sigma(t: np.ndarray, r: np.ndarray, pair: np.ndarray) -> np.ndarray:
    """The noise of each pair's ranges ``(P,)`` from the data alone: each range against the line through
    its two neighbours in time, ``e_i = r_i - (b r_(i-1) + a r_(i+1))`` with the interpolation weights
    ``a + b = 1`` (unbiased where the motion is smooth over three ranges), ``Var e_i = sigma^2 (1 + a^2 +
    b^2)``, and its robust spread (1.4826 MAD) over the pair; ``pair (M,)`` each range's pair index (NaN
    for a pair of fewer than 5 ranges)."""
    out = np.full(int(pair.max(initial=-1)) + 1, np.nan)
    for p in range(len(out)):
        rows = np.flatnonzero(pair == p)
        rows = rows[np.argsort(t[rows], kind="stable")]
        tt, rr = t[rows], r[rows]
        span = tt[2:] - tt[:-2]
        ok = span > 0
        if ok.sum() < 3:
            continue
        a = (tt[1:-1] - tt[:-2])[ok] / span[ok]
        e = (rr[1:-1][ok] - ((1 - a) * rr[:-2][ok] + a * rr[2:][ok])) / np.sqrt(1 + a * a + (1 - a) ** 2)
        out[p] = 1.4826 * np.median(np.abs(e - np.median(e)))
    return out


def _distance(a: np.ndarray, b: np.ndarray, jacobians: bool) -> tuple[np.ndarray, np.ndarray | None]:
    """``|a - b| (B,)`` and its derivative ``(B, n)`` w.r.t. ``a`` (that w.r.t. ``b`` is its negative); at
    ``a = b``, where none exists, the derivative is 0."""
    delta = a - b
    rho = np.linalg.norm(delta, axis=-1)
    return rho, (delta / np.maximum(rho, SINGULAR)[..., None] if jacobians else None)


@dataclasses.dataclass(frozen=True)
class Range(Factor):
    """UWB range between two tags: slots ``(a_W, a_W)`` in R^(dim+1) (world point, offset); measurement
    ``(B, 1 + dim)``: the range ``z`` (m) and ``w (dim,)``, the motion of ``t_o - t_g`` from the step
    time to the measurement's (0 at the step time); ``r = |t_o - t_g + w| + b_o + b_g - z``."""

    dim: int

    def __post_init__(self) -> None:
        _pose_group(self.dim)

    @property
    def variable_groups(self) -> tuple[Group, ...]:
        return (Rn(self.dim + 1), Rn(self.dim + 1))

    @property
    def residual_dim(self) -> int:
        return 1

    @property
    def measurement_shape(self) -> tuple[int, ...]:
        return (1 + self.dim,)

    def _evaluate(self, values, measurement, jacobians):
        a, b = values
        d = self.dim
        rho, u = _distance(a[..., :d] + measurement[..., 1:], b[..., :d], jacobians)
        r = (rho + a[..., d] + np.sum(b[..., d:], axis=-1))[..., None] - measurement[..., :1]
        if not jacobians:
            return r, None
        one = np.ones(rho.shape + (1,))
        J_b = np.concatenate([-u, one], -1) if b.shape[-1] > d else -u
        return r, [np.concatenate([u, one], -1)[..., None, :], J_b[..., None, :]]


@dataclasses.dataclass(frozen=True)
class LandmarkRange(Range):
    """UWB range from a tag to a landmark (an anchor): slots ``(a_W: R^(dim+1), t_WL: R^dim)``;
    measurement as :class:`Range`'s; ``r = |t_o - t_WL + w| + b_o - z``."""

    @property
    def variable_groups(self) -> tuple[Group, ...]:
        return (Rn(self.dim + 1), Rn(self.dim))


@register
class RangeSensor(Sensor):
    """UWB ranges between tags (``ranges.csv``)."""

    name = "range"
    file = "ranges.csv"
    uses_tags = True
    columns = {"t": io.STEP, "observer": io.ROBOT, "observer_tag": io.TEXT, "target": io.TEXT, "target_tag": io.TEXT,
               "range": io.NUMBER, "sigma_range": io.SIGMA}

    def parse(self, table, ctx: io.Context) -> Observations:
        target, landmark = ctx.targets(table)
        obs_tag = ctx.tag_slots(table, table["observer"], "observer_tag")
        tgt_tag = ctx.tag_slots(table, np.maximum(target, 0), "target_tag", empty=target < 0)
        bad = np.flatnonzero((target == table["observer"]) & (tgt_tag == obs_tag))
        if bad.size:
            raise table.error(bad[0], "observer and target are the same tag, expected two different points")
        io.unique_rows(table, [table["t"], table["observer"], obs_tag, target, landmark, tgt_tag],
                       "this (t, observer, observer_tag, target, target_tag)")
        return Observations(table["t"], table["observer"], target, table["range"][:, None],
                            table["sigma_range"][:, None], landmark, obs_tag, tgt_tag)

    def simulate(self, c, ds: io.Dataset, rng: np.random.Generator) -> None:
        """Add one tag per robot (``ds.tags``, its truth) and the UWB ranges of :class:`~swarmcal.sim.SimConfig`."""
        gt, N, d = ds.groundtruth, len(ds.robots), ds.dim
        lever = rng.normal(0.0, c.true_tag_sigma_t, (N, d))
        offset = rng.normal(0.0, c.true_tag_offset_sigma, N)
        gt.tags = np.column_stack([lever, offset])
        ds.tags = io.Tags(np.arange(N), [f"{r}_uwb" for r in ds.robots], lever + rng.normal(0.0, c.calib_tag_sigma_t, (N, d)),
                          np.full(N, c.calib_tag_sigma_t), np.full(N, c.calib_tag_offset_sigma))
        p = ds.group.act(gt.poses, lever[:, None])                  # (N, T+1, d) the antennas in W
        dist = np.linalg.norm(p[:, None] - p[None], axis=-1)          # (N, N, T+1)
        dist[np.arange(N), np.arange(N)] = np.inf
        dist[dist > c.uwb_max_range] = np.inf
        k = min(c.observations_per_step, N - 1)
        nearest = np.argsort(dist, axis=1, kind="stable")[:, :k]      # (N, k, T+1)
        o, j, t = np.meshgrid(np.arange(N), np.arange(k), np.arange(ds.steps + 1), indexing="ij")
        g = nearest[o, j, t]
        ok = np.isfinite(dist[o, g, t])
        o, g, t = o[ok], g[ok], t[ok]
        z = dist[o, g, t] + offset[o] + offset[g] + rng.normal(0.0, c.uwb_sigma, len(t))
        nlos = rng.random(len(t)) < c.nlos_fraction
        z[nlos] += rng.uniform(*c.nlos_excess, int(nlos.sum()))
        zero = np.zeros(len(t), dtype=np.int64)
        ds.observations[self.name] = Observations(t, o, g, z[:, None], np.full((len(t), 1), c.uwb_sigma),
                                                  np.full(len(t), -1), zero, zero)

    def values(self, obs: Observations, ctx: io.Context) -> dict:
        slots = ctx.tags.slots(len(ctx.robots))
        name = {(int(r), int(k)): t for r, k, t in zip(ctx.tags.robot, slots, ctx.tags.ids)}
        target = [ctx.robots[g] if g >= 0 else ctx.landmarks.ids[l] for g, l in zip(obs.target, obs.landmark)]
        return {"t": obs.t, "observer": obs.observer,
                "observer_tag": [name[(int(r), int(k))] for r, k in zip(obs.observer, obs.observer_tag)],
                "target": target, "target_tag": [name[(int(g), int(k))] if g >= 0 else ""
                                                 for g, k in zip(obs.target, obs.target_tag)],
                "range": obs.z[:, 0], "sigma_range": obs.sigma[:, 0]}

    def declare(self, team) -> None:
        team.graph.add_batch("range", Range(team.d), ["t_WA", "t_WA"], robust=team.config.robust)
        team.graph.add_batch("landmark_range", LandmarkRange(team.d), ["t_WA", "landmark"], robust=team.config.robust)

    def add(self, team, k: int, obs: Observations) -> None:
        obs = obs.at(team.local[obs.observer])
        if not len(obs):
            return
        mine = team.tag_points(k, obs.observer, obs.observer_tag)
        shift = np.zeros((len(obs), team.d)) if obs.shift is None else obs.shift
        z = np.concatenate([obs.z[:, :1], shift], axis=1)
        to_robot = obs.target >= 0
        if to_robot.any():
            r = obs.at(to_robot)
            guess = team.graph.stores["t_WA"].values[mine[to_robot]]
            team.graph.add_factors("range", [mine[to_robot], team.tag_points(k, r.target, r.target_tag, guess)],
                                   z[to_robot], r.sigma, team.robot[r.observer])
        if (~to_robot).any():
            r = obs.at(~to_robot)
            team.graph.add_factors("landmark_range", [mine[~to_robot], team.landmark_of(r.observer, r.landmark)],
                                   z[~to_robot], r.sigma, team.robot[r.observer])
