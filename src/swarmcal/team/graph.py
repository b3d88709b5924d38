"""The team graph over a pose group ``G`` in {SE(2), SE(3)}: who owns what, the steps, the window.

Every robot ``i`` owns ``T_WB(k)``, ``T_WS(k)`` (in ``G``) and ``t_WM(k)`` (in R^d, ``d`` = 2 or
3) of every step ``k``, its calibration ``T_BS`` (``G``) and ``t_BM`` (R^d), optionally its
odometry calibration (R^2) and landmark variables (R^d), and the factors of its own
measurements, in the paper's restructured graph (Fig. 4 right): sensor and marker calibration
factors tie ``T_WS(k) = T_WB(k) T_BS`` and ``t_WM(k) = T_WB(k) t_BM`` inside the robot, so only
the ``t_WM`` messages of range-bearing factors cross robot boundaries.

The graph holds the sub-graphs of the robots in ``local``: all of them for the in-process team
(one vectorised :class:`~swarmcal.gbp.FactorGraph` whose edges carry their owners; a
:class:`~swarmcal.team.comm.CommunicationModel` masks the inter-robot deliveries), or one in a
robot's own process (:mod:`swarmcal.deploy.node`), where another robot's ``t_WM(k)`` that a
local robot observes is a *mirror* (a remote variable whose messages arrive over the network)
and another robot's factor on a local ``t_WM(k)`` is a :class:`~swarmcal.factors.Remote` factor.

Sliding window: :meth:`TeamGraph.marginalise_step` removes the variables of one step. With
``marginalisation="joint"`` each robot eliminates its own leaving variables exactly into one
dense :class:`~swarmcal.factors.Marginal` factor on its oldest kept pose and its static
variables (which replaces the previous one), the other robots' variables in the leaving factors
summarised by their messages, and keeps the conditional of the eliminated pose for
:meth:`TeamGraph.smoothed`. With ``"messages"`` the leaving factors' messages fold into the kept
neighbours' priors. Index tables follow the store compaction.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from typing import TYPE_CHECKING

import numpy as np

from swarmcal import factors
from swarmcal.gbp import FactorGraph, JointMarginal
from swarmcal.lie import SE2, SE3, Group, Rn
from swarmcal.team.comm import CommunicationModel
from swarmcal.team.config import Formulation, SolverConfig

if TYPE_CHECKING:
    from swarmcal.sensors import Sensor

#: The point dimension of each pose group.
POINT_DIM = {SE2: 2, SE3: 3}


def pose_sigma(group: Group, sig: np.ndarray) -> np.ndarray:
    """``(..., 2) [sigma_t, sigma_r]`` -> residual sigmas ``(..., tangent_dim)`` of ``group``."""
    d = POINT_DIM[group]
    return np.repeat(np.asarray(sig, dtype=float), [d, group.tangent_dim - d], axis=-1)


#: Prior std (m) of a tag's range offset that is not estimated: it stays at 0.
OFFSET_HELD = 1e-4
#: Prior std (m) of the lever arms of padding tags (a robot with fewer tags than another).
PADDING_STD = 1.0


def tag_priors(tags, robots: int, d: int) -> tuple[np.ndarray, np.ndarray] | None:
    """The team graph's ``tags`` argument from :class:`~swarmcal.io.Tags` (None: no tags): the prior
    mean ``(N, A, d+1)`` [t_BA, offset 0] and sigma of ``A`` tag slots per robot, ``A`` the most tags
    a robot has; the slots of robots with fewer are padding that no factor measures."""
    if tags is None:
        return None
    slot = tags.slots(robots)
    A = int(slot.max(initial=-1)) + 1
    mean, sigma = np.zeros((robots, A, d + 1)), np.full((robots, A, d + 1), PADDING_STD)
    mean[tags.robot, slot, :d] = tags.position[:, :d]
    sigma[tags.robot, slot, :d] = tags.sigma[:, None]
    sigma[tags.robot, slot, d] = np.where(tags.offset_sigma > 0, tags.offset_sigma, OFFSET_HELD)
    return mean, sigma


#: Bits of an edge id (:func:`edge_id`), low to high: target robot, observer robot, step, target tag, observer
#: tag, crossing (its channel). Range-bearing's ids (channel 0, no tags) are those of wire schema 3.
_EDGE_BITS = (("target", 16), ("observer", 16), ("t", 24), ("target_tag", 2), ("observer_tag", 2), ("channel", 4))
_EDGE_SHIFT = dict(zip((n for n, _ in _EDGE_BITS), np.cumsum([0] + [b for _, b in _EDGE_BITS[:-1]]).tolist()))
#: The largest value of each field of an edge id, plus one.
EDGE_LIMITS = {name: 1 << bits for name, bits in _EDGE_BITS}


def edge_id(t: np.ndarray | int, observer: np.ndarray, target: np.ndarray, channel: np.ndarray | int = 0,
            observer_tag: np.ndarray | int = 0, target_tag: np.ndarray | int = 0) -> np.ndarray:
    """Stable id ``(k,) uint64`` of the inter-robot edge of crossing ``channel`` (:attr:`TeamGraph.crossings`)
    at step ``t`` from ``observer`` to ``target`` (robot indices), between their tags ``observer_tag`` and
    ``target_tag`` (0 where the sensor has none)."""
    fields = {"t": t, "observer": observer, "target": target, "channel": channel, "observer_tag": observer_tag,
              "target_tag": target_tag}
    out = np.zeros(np.shape(observer), np.uint64)
    for name, value in fields.items():
        out |= np.broadcast_to(np.asarray(value, np.uint64), out.shape) << np.uint64(_EDGE_SHIFT[name])
    return out


def edge_fields(eid: np.ndarray) -> dict[str, np.ndarray]:
    """The fields ``(k,) int64`` each of edge ids ``eid (k,)`` (:func:`edge_id`'s arguments by name)."""
    eid = np.asarray(eid, np.uint64)
    return {name: ((eid >> np.uint64(_EDGE_SHIFT[name])) & np.uint64((1 << bits) - 1)).astype(np.int64)
            for name, bits in _EDGE_BITS}


def split_edge_id(eid: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """``(t, observer, target)`` ``(k,)`` each of edge ids ``(k,)``."""
    f = edge_fields(eid)
    return f["t"], f["observer"], f["target"]


@dataclass(frozen=True)
class Crossing:
    """A factor slot whose variable may be another robot's: slot ``slot`` of batch ``batch``, on store
    ``store``. The observer mirrors the target's variable there; the target holds the observers' factors
    as the :class:`~swarmcal.factors.Remote` batch ``remote`` on ``store`` (one per store, shared by the
    crossings on it). Its index in :attr:`TeamGraph.crossings` is its channel in the edge ids."""

    batch: str
    slot: int
    store: str
    remote: str


def remote_batch(store: str) -> str:
    """The name of the batch of other robots' factors on ``store`` (``observed_by`` on the markers)."""
    return "observed_by" if store == "t_WM" else f"observed_by_{store}"


class TeamGraph:
    """The union graph of the ``local`` robots' sub-graphs, step by step over a sliding window.

    Index tables ``wb``, ``ws``, ``wm`` ``(N, K)`` (``K`` grows with the steps) map steps to store
    indices (-1: not added, marginalised, or not held here; ``wm`` of a non-local robot holds its
    mirrored markers); ``bs``, ``bm``, ``oc`` ``(N,)`` (-1 where not local); ``lm`` the landmarks:
    ``(N, L)`` per-robot anchors or ``(L,)`` shared, -1 not created.
    """

    def __init__(self, group: Group, robots: int, config: SolverConfig, T_BS0: np.ndarray, t_BM0: np.ndarray,
                 calibration_prior: tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray] | None = None,
                 owners: np.ndarray | None = None, local: np.ndarray | None = None,
                 odometry_calibration: tuple[np.ndarray, np.ndarray] | None = None,
                 landmarks: int = 0, formulation: Formulation = "restructured",
                 tags: tuple[np.ndarray, np.ndarray] | None = None, sensors: Sequence[Sensor] = (),
                 clock_offsets: tuple[np.ndarray, np.ndarray] | None = None) -> None:
        """``T_BS0 (N, *G)``, ``t_BM0 (N, d)``: initial calibration; ``calibration_prior``: ``(T_BS mean,
        sigma (N, dof), t_BM mean, sigma (N, d))`` (priors only with ``config.calibrate``);
        ``owners (N,)``: the process owning robot ``i``'s sub-graph (default: itself; zeros: one
        central solver); ``local (N,) bool``: the robots held here (default all);
        ``odometry_calibration``: ``(initial (N, 2), prior sigma (2,))`` to estimate each robot's
        odometry calibration with :class:`~swarmcal.factors.CalibratedBetween` odometry;
        ``landmarks``: number of landmark variables there may be; ``formulation``: "restructured" or
        "four_variable" (Fig. 4 left, range-bearing on ``T_WB``, ``T_BS``, ``T_WB``, ``t_BM``, no
        ``T_WS`` / ``t_WM``: what the centralised baselines solve; no window); ``tags``: ``(a_B prior
        mean (N, A, d+1), sigma (N, A, d+1))`` of ``A`` tags per robot (lever arm and range offset,
        :class:`~swarmcal.factors.TagCalibration`); ``sensors``: the catalogue's sensors whose factor
        batches the graph holds (:mod:`swarmcal.sensors`) beside range-bearing's own; ``clock_offsets``:
        ``(initial (N,), prior sigma (N,))`` s to estimate each robot's clock offset ``d_i`` (a static R^1
        variable ``clock_offset``, :mod:`swarmcal.sensors.clock`) with a prior at 0; a sigma of 0 holds
        that robot's at its initial value (the team clock's robot)."""
        if group not in POINT_DIM:
            raise ValueError(f"the team's pose group must be SE2 or SE3, not {group!r}")
        self.group, self.config, self.formulation = group, config, formulation
        #: the factor slots that cross robot boundaries, in channel order (:meth:`add_crossing`)
        self.crossings: list[Crossing] = []
        self.T_BS0 = np.asarray(T_BS0)
        d = self.d = POINT_DIM[group]
        N = self.N = robots
        self.robot = np.arange(N) if owners is None else np.asarray(owners, dtype=np.int64)
        self.local = np.ones(N, dtype=bool) if local is None else np.asarray(local, dtype=bool)
        self.mine = np.flatnonzero(self.local)
        P = Rn(d)
        g = self.graph = FactorGraph(config.gbp_config())
        stores = [("T_WB", group), ("T_WS", group), ("T_BS", group), ("t_WM", P), ("t_BM", P), ("landmark", P)]
        for name, grp in stores:
            g.add_store(name, grp)
        g.add_batch("prior", factors.Prior(group), ["T_WB"])
        self.calibrated_odometry = odometry_calibration is not None
        if self.calibrated_odometry:
            g.add_store("odometry_calibration", Rn(2))
            g.add_batch("odometry", factors.CalibratedBetween(group, 2), ["T_WB", "T_WB", "odometry_calibration"])
            g.add_batch("odometry_calibration_prior", factors.Prior(Rn(2)), ["odometry_calibration"])
        else:
            g.add_batch("odometry", factors.Between(group), ["T_WB", "T_WB"])
        if formulation == "restructured":
            g.add_batch("range_bearing", factors.RangeBearing(d), ["T_WS", "t_WM"], robust=config.robust)
            self.add_crossing("range_bearing", 1)
            g.add_batch("sensor_calibration", factors.SensorCalibration(group), ["T_WS", "T_WB", "T_BS"])
            g.add_batch("marker_calibration", factors.MarkerCalibration(d), ["t_WM", "T_WB", "t_BM"])
        elif formulation == "four_variable":
            g.add_batch("range_bearing", factors.RangeBearingFourVariable(d), ["T_WB", "T_BS", "T_WB", "t_BM"],
                        robust=config.robust)
        else:
            raise ValueError(f"unknown formulation {formulation!r}; expected 'restructured' or 'four_variable'")
        g.add_batch("landmark_range_bearing", factors.RangeBearing(d), ["T_WS", "landmark"], robust=config.robust)
        g.add_batch("sensor_prior", factors.Prior(group), ["T_BS"])
        g.add_batch("marker_prior", factors.Prior(P), ["t_BM"])
        g.add_batch("landmark_prior", factors.Prior(P), ["landmark"])
        self.A = 0 if tags is None else np.shape(tags[0])[1]
        if self.A:
            g.add_store("t_BA", Rn(d + 1))
            g.add_store("t_WA", Rn(d + 1))
            g.add_batch("tag_calibration", factors.TagCalibration(d), ["t_WA", "T_WB", "t_BA"])
            g.add_batch("tag_prior", factors.Prior(Rn(d + 1)), ["t_BA"])
        self.clocked = clock_offsets is not None
        if self.clocked:
            g.add_store("clock_offset", Rn(1))
            g.add_batch("clock_offset_prior", factors.Prior(Rn(1)), ["clock_offset"])
        self.sensors = tuple(sensors)
        for sensor in self.sensors:
            sensor.declare(self)
        kept = ["T_WB", "T_BS", "t_BM"] + (["odometry_calibration"] if self.calibrated_odometry else [])
        kept += ["t_BA"] * self.A + (["clock_offset"] if self.clocked else [])
        g.add_batch("marginal", factors.Marginal(tuple(g.stores[k].group for k in kept)), kept)
        s, m, r = g.stores, self.mine, self.robot[self.mine]
        fixed = not config.calibrate
        self.bs, self.bm, self.oc = (np.full(N, -1) for _ in range(3))
        self.bs[m] = s["T_BS"].add(np.asarray(T_BS0)[m], owner=r, fixed=fixed)
        self.bm[m] = s["t_BM"].add(np.asarray(t_BM0)[m], owner=r, fixed=fixed)
        if config.calibrate and calibration_prior is not None:
            bs_mean, bs_sigma, bm_mean, bm_sigma = (np.asarray(a) for a in calibration_prior)
            g.add_factors("sensor_prior", [self.bs[m]], bs_mean[m], np.broadcast_to(bs_sigma, (N, group.tangent_dim))[m], r)
            g.add_factors("marker_prior", [self.bm[m]], bm_mean[m], np.broadcast_to(bm_sigma, (N, d))[m], r)
        if self.calibrated_odometry:
            c0, c_sigma = odometry_calibration
            self.oc[m] = s["odometry_calibration"].add(np.asarray(c0)[m], owner=r)
            g.add_factors("odometry_calibration_prior", [self.oc[m]], np.zeros((len(m), 2)), c_sigma, r)
        self.ba = np.full((N, self.A), -1)
        if self.A:
            a0, a_sigma = (np.asarray(a, dtype=float)[m] for a in tags)
            self.ba[m] = s["t_BA"].add(a0.reshape(-1, d + 1), owner=np.repeat(r, self.A)).reshape(-1, self.A)
            g.add_factors("tag_prior", [self.ba[m].ravel()], a0.reshape(-1, d + 1), a_sigma.reshape(-1, d + 1),
                          np.repeat(r, self.A))
        self.co = np.full(N, -1)
        if self.clocked:
            d0, d_sigma = (np.asarray(a, dtype=float).reshape(N)[m] for a in clock_offsets)
            held = ~(d_sigma > 0)
            self.co[m] = s["clock_offset"].add(d0[:, None], owner=r, fixed=held)
            if (~held).any():
                g.add_factors("clock_offset_prior", [self.co[m][~held]], np.zeros((int((~held).sum()), 1)),
                              d_sigma[~held, None], r[~held])
        self.lm = np.full(landmarks, -1)
        self._tables = np.full((3 + self.A, N, 16), -1)   # wb, ws, wm, wa per tag with room to grow
        self.comm = CommunicationModel(config.comm_failure, config.comm_range, np.random.default_rng(config.seed + 1))
        self.steps_added = 0
        self.oldest = 0
        #: per eliminated step (joint marginalisation, ``config.keeps_conditionals``): ``(k, T_WB(k)
        #: linearisation point (n, *G), kept points, gain (n, dof, D_K), offset (n, dof), covariance
        #: (n, dof, dof))`` of the local robots, the conditional of ``T_WB(k)`` for :meth:`smoothed` and
        #: :meth:`smoothed_covariance`
        self.conditionals: list[tuple] = []
        #: per eliminated step with lanes (:class:`~swarmcal.marginals.WindowLanes`): its conditional's
        #: offset lanes ``(n, dof, K)``, for :meth:`smoothed_lanes`
        self.conditional_lanes: dict[int, np.ndarray] = {}

    # -- building -------------------------------------------------------------------------
    @property
    def wb(self) -> np.ndarray:
        """``(N, steps_added)`` store indices of ``T_WB(k)`` (a view: writes go to the table)."""
        return self._tables[0, :, : self.steps_added]

    @property
    def ws(self) -> np.ndarray:
        return self._tables[1, :, : self.steps_added]

    @property
    def wm(self) -> np.ndarray:
        return self._tables[2, :, : self.steps_added]

    @property
    def wa(self) -> np.ndarray:
        """``(N, A, steps_added)`` store indices of the tags' world points ``a_W(k)`` (a view)."""
        return self._tables[3:, :, : self.steps_added].transpose(1, 0, 2)

    def static(self) -> list[tuple[str, np.ndarray]]:
        """The local robots' static variables, per slot of the window's marginal factor after the pose:
        ``(store name, indices (n_local,))``."""
        m = self.mine
        slots = [("T_BS", self.bs[m]), ("t_BM", self.bm[m])]
        slots += [("odometry_calibration", self.oc[m])] if self.calibrated_odometry else []
        return (slots + [("t_BA", self.ba[m, j]) for j in range(self.A)]
                + ([("clock_offset", self.co[m])] if self.clocked else []))

    def add_poses(self, k: int, T_WB: np.ndarray) -> None:
        """New variables of step ``k`` for the local robots at ``T_WB (n_local, *G)``, with their
        calibration factors (restructured formulation)."""
        if k >= self._tables.shape[2]:
            grow = np.full((len(self._tables), self.N, max(k + 1, 2 * self._tables.shape[2]) - self._tables.shape[2]), -1)
            self._tables = np.concatenate([self._tables, grow], axis=2)
        self.steps_added = max(self.steps_added, k + 1)
        g, s, m = self.graph, self.graph.stores, self.mine
        r = self.robot[m]
        self.wb[m, k] = s["T_WB"].add(T_WB, owner=r)
        if self.formulation == "restructured":
            self.ws[m, k] = s["T_WS"].add(self.group.compose(T_WB, s["T_BS"].values[self.bs[m]]), owner=r)
            self.wm[m, k] = s["t_WM"].add(self.group.act(T_WB, s["t_BM"].values[self.bm[m]]), owner=r)
            c = self.config.calib_sigma
            g.add_factors("sensor_calibration", [self.ws[m, k], self.wb[m, k], self.bs[m]], None, c, r)
            g.add_factors("marker_calibration", [self.wm[m, k], self.wb[m, k], self.bm[m]], None, c, r)
        for j in range(self.A):
            a_B = s["t_BA"].values[self.ba[m, j]]
            a_W = np.concatenate([self.group.act(T_WB, a_B[:, :self.d]), a_B[:, self.d:]], axis=1)
            self._tables[3 + j, m, k] = s["t_WA"].add(a_W, owner=r)
            g.add_factors("tag_calibration", [self._tables[3 + j, m, k], self.wb[m, k], self.ba[m, j]], None, c, r)

    def add_prior(self, k: int, mean: np.ndarray, sigma: np.ndarray) -> None:
        """A pose prior on the local robots' ``T_WB(k)``: ``mean (n_local, *G)``, ``sigma (n_local, dof)``."""
        self.graph.add_factors("prior", [self.wb[self.mine, k]], mean, sigma, self.robot[self.mine])

    def add_odometry(self, k: int, z: np.ndarray, sigma: np.ndarray) -> None:
        """Odometry factors from ``T_WB(k - 1)`` to ``T_WB(k)`` of the local robots: ``z (n_local, ...)``
        (a :class:`~swarmcal.factors.CalibratedBetween` measurement with odometry calibration)."""
        m = self.mine
        slots = [self.wb[m, k - 1], self.wb[m, k]] + ([self.oc[m]] if self.calibrated_odometry else [])
        self.graph.add_factors("odometry", slots, z, sigma, self.robot[m])

    def add_range_bearing(self, k: int, observer: np.ndarray, target: np.ndarray, z: np.ndarray,
                          sigma: np.ndarray, tag: np.ndarray | int = 0) -> np.ndarray:
        """Robot-to-robot range-bearing factors of step ``k`` observed by local robots (others' rows
        are skipped): ``observer``, ``target (M,)``, ``z (M, m)``, ``sigma (M, m)``. A non-local
        target's ``t_WM(k)`` is mirrored, first placed where the measurement puts it. Returns the
        factor indices of the rows added."""
        mine = self.local[observer]
        o, t, z, sigma = observer[mine], target[mine], z[mine], np.broadcast_to(sigma, z.shape)[mine]
        tag = np.broadcast_to(np.asarray(tag, dtype=np.uint64), mine.shape)[mine]
        if not len(o):
            return np.zeros(0, dtype=np.int64)
        g, s = self.graph, self.graph.stores
        if self.formulation == "four_variable":
            return g.add_factors("range_bearing", [self.wb[o, k], self.bs[o], self.wb[t, k], self.bm[t]], z, sigma,
                                 self.robot[o], tag)
        ghost = ~self.local[t] & (self.wm[t, k] < 0)
        if ghost.any():
            T_WS = s["T_WS"].values[self.ws[o[ghost], k]]
            self.wm[t[ghost], k] = s["t_WM"].add(self.group.act(T_WS, factors.range_bearing_point(z[ghost])),
                                                 owner=self.robot[t[ghost]], remote=True)
        rows = g.add_factors("range_bearing", [self.ws[o, k], self.wm[t, k]], z, sigma, self.robot[o], tag)
        down = (self.robot[o] != self.robot[t]) & ~self.comm.in_range(o, t)
        if down.any():   # nothing has crossed: the factor starts where its measurement puts the target, as a mirror
            T_WS = s["T_WS"].values[self.ws[o[down], k]]
            g.batches["range_bearing"].edges[1].v2f_x[rows[down]] = self.group.act(
                T_WS, factors.range_bearing_point(z[down]))
        return rows

    def add_landmarks(self, positions: np.ndarray, owner: np.ndarray, prior_sigma: np.ndarray | None) -> np.ndarray:
        """New landmark variables at ``positions (M, d)`` owned by robots ``owner (M,)``, with a prior
        at that position when ``prior_sigma (M, d)`` is given. Returns their store indices."""
        idx = self.graph.stores["landmark"].add(positions, owner=self.robot[owner])
        if prior_sigma is not None:
            self.graph.add_factors("landmark_prior", [idx], positions, prior_sigma, self.robot[owner])
        return idx

    def add_landmark_range_bearing(self, k: int, observer: np.ndarray, landmark: np.ndarray, z: np.ndarray,
                                   sigma: np.ndarray) -> None:
        """Range-bearing factors of step ``k`` from local observers to landmark variables ``landmark (M,)``."""
        mine = self.local[observer]
        if mine.any():
            o = observer[mine]
            self.graph.add_factors("landmark_range_bearing", [self.ws[o, k], landmark[mine]], z[mine],
                                   np.broadcast_to(sigma, z.shape)[mine], self.robot[o])

    def tag_points(self, k: int, robot: np.ndarray, tag: np.ndarray, guess: np.ndarray | None = None) -> np.ndarray:
        """Store indices ``(M,)`` of the world points ``a_W(k)`` of tags ``tag (M,)`` of robots ``robot (M,)``;
        another robot's is mirrored, first placed at ``guess (M, d+1)`` (as :meth:`add_range_bearing`
        mirrors markers)."""
        row = 3 + np.asarray(tag)

        def put(rows: np.ndarray, idx: np.ndarray) -> None:
            self._tables[row[rows], robot[rows], k] = idx

        return self._crossing(self._tables[row, robot, k], row * self.N + robot, "t_WA", robot, guess, put)

    def markers(self, k: int, observer: np.ndarray, target: np.ndarray) -> np.ndarray:
        """Store indices ``(M,)`` of the targets' ``t_WM(k)``; another robot's is mirrored, first placed at
        the observer's sensor."""

        def put(rows: np.ndarray, idx: np.ndarray) -> None:
            self._tables[2, target[rows], k] = idx

        guess = self.group.translation(self.graph.stores["T_WS"].values[self.ws[observer, k]])
        return self._crossing(self.wm[target, k], target, "t_WM", target, guess, put)

    def _crossing(self, idx: np.ndarray, key: np.ndarray, store: str, robot: np.ndarray, guess: np.ndarray | None,
                  put) -> np.ndarray:
        """``idx (M,)`` with its missing entries (-1: another robot's variable not seen yet) created as
        mirrors in ``store`` owned by ``robot (M,)`` at ``guess (M, ...)``, one per distinct ``key (M,)``,
        and recorded by ``put(rows, indices)``."""
        idx = np.array(idx)
        new = np.flatnonzero(idx < 0)
        if new.size:
            if self.local[robot[new]].any():
                raise ValueError(f"a local robot's {store} of this step is missing")
            _, first, inverse = np.unique(key[new], return_index=True, return_inverse=True)
            rows = new[first]
            created = self.graph.stores[store].add(np.asarray(guess)[rows], owner=self.robot[robot[rows]], remote=True)
            put(rows, created)
            idx[new] = created[inverse]
        return idx

    def poses(self, k: int, observer: np.ndarray, target: np.ndarray, guess: np.ndarray) -> np.ndarray:
        """Store indices ``(M,)`` of the targets' ``T_WB(k)``; another robot's is mirrored, first placed at
        ``guess (M, *G)``."""

        def put(rows: np.ndarray, idx: np.ndarray) -> None:
            self._tables[0, target[rows], k] = idx

        return self._crossing(self.wb[target, k], target, "T_WB", target, guess, put)

    def add_crossing(self, batch: str, slot: int) -> int:
        """Declare slot ``slot`` of ``batch`` a :class:`Crossing` (its variable may be another robot's), with
        the :class:`~swarmcal.factors.Remote` batch on its store; returns its channel."""
        if len(self.crossings) >= EDGE_LIMITS["channel"]:
            raise ValueError(f"edge ids name at most {EDGE_LIMITS['channel']} crossings")
        store = self.graph.batches[batch].edges[slot].store
        remote = remote_batch(store.name)
        if remote not in self.graph.batches:
            self.graph.add_batch(remote, factors.Remote(store.group), [store.name])
        self.crossings.append(Crossing(batch, slot, store.name, remote))
        return len(self.crossings) - 1

    def edge_ids(self, batch: str, k: int, observer: np.ndarray, target: np.ndarray, observer_tag: np.ndarray | int = 0,
                 target_tag: np.ndarray | int = 0) -> np.ndarray:
        """:func:`edge_id` s ``(M,)`` of step ``k``'s factors of ``batch`` (the crossing it is declared as)."""
        channel = [c.batch for c in self.crossings].index(batch)
        return edge_id(k, observer, target, channel, observer_tag, target_tag)

    def variables_of(self, store: str, robot: np.ndarray, k: np.ndarray, tag: np.ndarray | int = 0) -> np.ndarray:
        """Store indices ``(M,)`` of ``store``'s per-step variables of ``robot (M,)`` at steps ``k (M,)`` (a
        crossing's target: ``T_WB``, ``t_WM``, or the world point of tag ``tag (M,)``, ``t_WA``); -1 where
        there is none (a tag the robot does not have, a step not in its tables)."""
        rows = np.flatnonzero(np.array(self._table_stores()) == store)
        robot, k, tag = np.broadcast_arrays(np.asarray(robot), np.asarray(k), np.asarray(tag))
        ok = (tag >= 0) & (tag < len(rows)) & (k >= 0) & (k < self.steps_added)
        out = np.full(robot.shape, -1, dtype=np.int64)
        out[ok] = self._tables[rows[tag[ok]], robot[ok], k[ok]]
        return out

    def landmark_of(self, observer: np.ndarray, landmark: np.ndarray) -> np.ndarray:
        """Store indices ``(M,)`` of landmarks ``landmark (M,)`` as observer ``observer (M,)`` holds them
        (per-robot anchors ``lm (N, L)``, or shared ``lm (L,)``)."""
        return self.lm[observer, landmark] if self.lm.ndim == 2 else self.lm[landmark]

    # -- the window -----------------------------------------------------------------------
    def marginalise_step(self, k: int, lanes: dict[str, np.ndarray] | None = None) -> dict[str, np.ndarray]:
        """Eliminate the variables of step ``k`` (every robot's, mirrors included) and remap the index
        tables; returns :meth:`FactorGraph.marginalise`'s remaps (per store, old index -> new, -1).
        ``lanes``: Perturb-and-MAP's lane steps to carry (:class:`~swarmcal.gbp.JointMarginal`; joint
        marginalisation only)."""
        m = self.mine
        removed = [("T_WB", self.wb[m, k]), ("T_WS", self.ws[m, k]), ("t_WM", self.wm[m, k])]
        removed += [("t_WA", self.wa[m, j, k]) for j in range(self.A)]
        joint = None
        if self.config.marginalisation == "joint":
            kept = [self.wb[m, k + 1]] + [idx for _, idx in self.static()]
            joint = JointMarginal("marginal", removed, kept, self.robot[m], lanes=lanes, links=self.comm.links)
        elif lanes is not None:
            raise ValueError("lanes are carried by joint marginalisation only")
        variables: dict[str, list[np.ndarray]] = {}
        mirrors = [(name, self._tables[i, ~self.local, k]) for i, name in enumerate(self._table_stores())]
        for name, idx in removed + mirrors:
            variables.setdefault(name, []).append(idx[idx >= 0])
        remap = self.graph.marginalise({name: np.concatenate(idx) for name, idx in variables.items()}, joint)
        if joint is not None and self.config.keeps_conditionals:
            c = joint.conditional
            D = self.group.tangent_dim
            self.conditionals.append((k, c.x_removed[0], c.x_kept, c.gain[:, :D], c.offset[:, :D],
                                      c.covariance[:, :D, :D]))
            if c.offset_lanes is not None:
                self.conditional_lanes[k] = c.offset_lanes[:, :D].copy()   # (not a view that keeps all of them)
        self._tables[:, :, k] = -1
        for i, name in enumerate(self._table_stores()):
            table = self._tables[i]
            table[...] = np.where(table >= 0, remap[name][np.maximum(table, 0)], -1)
        for name, attr in self._STATIC_TABLES:
            table = getattr(self, attr)
            if name in remap:
                setattr(self, attr, np.where(table >= 0, remap[name][np.maximum(table, 0)], -1))
        self.oldest = k + 1
        return remap

    #: the static index tables and their stores
    _STATIC_TABLES = (("T_BS", "bs"), ("t_BM", "bm"), ("landmark", "lm"), ("odometry_calibration", "oc"), ("t_BA", "ba"),
                      ("clock_offset", "co"))

    def _table_stores(self) -> list[str]:
        """The store of each row of the per-step tables: ``T_WB``, ``T_WS``, ``t_WM``, then ``t_WA`` per tag."""
        return ["T_WB", "T_WS", "t_WM"] + ["t_WA"] * self.A

    def smoothed(self) -> np.ndarray:
        """``T_WB`` of every step added ``(n_local, K, *G)``: the window's current values and, before
        it, each eliminated step back-substituted from its conditional given the (smoothed) next pose
        and the current static variables, newest first: the whole log's smoothing solution to first
        order (exact on linear-Gaussian problems) without the old steps' factors. NaN for steps
        eliminated without a conditional."""
        s, m = self.graph.stores, self.mine
        out = np.full((len(m), self.steps_added) + tuple(self.group.param_shape), np.nan)
        for k in range(self.oldest, self.steps_added):
            out[:, k] = s["T_WB"].values[self.wb[m, k]]
        groups = self.graph.batches["marginal"].factor.groups
        static = [s[name].values[idx] for name, idx in self.static()]
        for k, x, kept, gain, offset, _ in reversed(self.conditionals):
            d = np.concatenate([g.minus(v, x0) for g, v, x0 in zip(groups, [out[:, k + 1]] + static, kept)], axis=1)
            out[:, k] = self.group.plus(x, offset + (gain @ d[..., None])[..., 0])
        return out

    def smoothed_covariance(self, joint: np.ndarray, window: np.ndarray) -> np.ndarray:
        """Covariances ``(n_local, K, dof, dof)`` of :meth:`smoothed`'s poses: ``window (n_local, K_w, dof,
        dof)`` for the steps in the window, and before it, newest first, the Rauch-Tung-Striebel
        recursion through the conditionals ``d_k = offset + G d_K`` (``d_K``: the next pose and the static
        variables, the slots of the marginal factor): ``Sigma_k = P_k + G J G^T`` with ``P_k`` the
        conditional's covariance and ``J`` the joint covariance of ``d_K``, which moves one step back as
        ``[[Sigma_k, G J_Ks], [., J_ss]]``. ``joint (n_local, D_K, D_K)``: that joint for the window's
        oldest step at the end (e.g. :func:`~swarmcal.marginals.local_joint`). NaN for steps eliminated
        without a conditional; exact on linear-Gaussian problems (right tangents at the linearisation
        points)."""
        D = self.group.tangent_dim
        out = np.full((len(self.mine), self.steps_added, D, D), np.nan)
        out[:, self.oldest:self.steps_added] = window
        J = np.array(joint, dtype=float)
        for k, _, _, gain, _, P in reversed(self.conditionals):
            cross = gain @ J                                           # (n, dof, D_K): Cov(d_k, d_K)
            out[:, k] = P + cross @ np.swapaxes(gain, 1, 2)
            J = J.copy()
            J[:, :D, :D] = out[:, k]
            J[:, :D, D:] = cross[:, :, D:]
            J[:, D:, :D] = np.swapaxes(cross[:, :, D:], 1, 2)
        return out

    @property
    def carries_lanes(self) -> bool:
        """Whether its window can carry Perturb-and-MAP's lanes (:class:`~swarmcal.marginals.WindowLanes`):
        joint marginalisation and no landmarks (a leaving step's landmark factors fold their messages into
        the landmarks' unary priors, which have no lanes)."""
        return self.config.marginalisation == "joint" and self.lm.size == 0

    def smoothed_lanes(self, last: np.ndarray) -> np.ndarray:
        """Lane steps ``(n_local, K_before, dof, L)`` of the steps before the window, back-substituted
        newest first through the conditionals as :meth:`smoothed` does, ``d_k = offset_k + G d_K``, from
        ``last (n_local, D_K, L)``: the lanes of the window's oldest step and the static variables (the
        :meth:`separator`). NaN for steps without lanes and before them."""
        D = self.group.tangent_dim
        out = np.full((len(self.mine), self.oldest, D, last.shape[-1]), np.nan)
        d = np.array(last, dtype=float)
        for k, _, _, gain, _, _ in reversed(self.conditionals):
            if k not in self.conditional_lanes:
                break
            out[:, k] = self.conditional_lanes[k] + gain @ d
            d = np.concatenate([out[:, k], d[:, D:]], axis=1)
        return out

    def separator(self) -> list[tuple[str, np.ndarray]]:
        """The variables of the window's oldest step that the conditionals condition on, per slot of the
        marginal factor ``(store name, indices (n_local,))``: its ``T_WB`` and the static variables."""
        return [("T_WB", self.wb[self.mine, self.oldest])] + self.static()

    # -- solving --------------------------------------------------------------------------
    def iterate(self, n: int, most: int = 0, tol: float = 0.0, mask=None) -> int:
        """``n`` GBP iterations, then more, up to ``most`` in all, until an iteration moves no
        ``T_WB`` by ``tol`` or more of its belief's standard deviations (``sqrt(d^T Lambda d)``).
        ``mask`` (default: the communication model) restricts deliveries. Returns the iterations run."""
        mask = self.comm if mask is None else mask
        for _ in range(n):
            self.graph.iterate(mask)
        st = self.graph.stores["T_WB"]
        done = n
        while done < most:
            before = st.values[: st.n].copy()
            self.graph.iterate(mask)
            done += 1
            if self.largest_move(before) < tol * tol:
                break
        return done

    def largest_move(self, before: np.ndarray) -> float:
        """``max d^T Lambda d`` of :meth:`moves` (the squared move in standard deviations of
        :meth:`iterate`'s convergence test)."""
        return float(TeamGraph.moves(self, before).max(initial=0.0))

    def moves(self, before: np.ndarray) -> np.ndarray:
        """``d^T Lambda d`` ``(n_own,)`` over the ``T_WB`` beliefs held here (not the mirrors of other robots'
        poses), ``d`` each pose's move from ``before (n, *G)``:
        the rotation's log and the translation ``R_0^T (t_1 - t_0)``, :meth:`Group.minus` to first order
        (its error is second order in ``d``, negligible against a tolerance on ``d``)."""
        st, k = self.graph.stores["T_WB"], self.d
        n = st.n
        if not n:
            return np.zeros(0)
        X = st.values[:n]
        d = np.empty((n, self.group.tangent_dim))
        np.matmul((X[:, :k, k] - before[:, :k, k])[:, None, :], before[:, :k, :k], out=d[:, None, :k])
        d[:, k:] = self.group.rotation_group.minus(X[:, :k, :k], before[:, :k, :k]).reshape(n, -1)
        out = np.einsum("ni,ni->n", d, np.matmul(st.belief_lam[:n], d[..., None])[..., 0])
        mirrors = st.remote[:n]
        return out[~mirrors] if mirrors.any() else out

    # -- queries --------------------------------------------------------------------------
    def T_WB(self, k: int) -> np.ndarray:
        """Current ``T_WB(k)`` of the local robots ``(n_local, *G)``."""
        return self.graph.stores["T_WB"].values[self.wb[self.mine, k]]

    def T_WB_covariance(self, k: int) -> np.ndarray:
        """Belief covariance of the local robots' ``T_WB(k)`` ``(n_local, dof, dof)`` (right tangent)."""
        st = self.graph.stores["T_WB"]
        return st.covariance()[self.wb[self.mine, k]]

    def positions(self, k: int) -> np.ndarray:
        """Estimated positions ``(N, d)`` at step ``k`` (NaN where not held)."""
        out = np.full((self.N, self.d), np.nan)
        idx = self.wb[:, k]
        ok = idx >= 0
        out[ok] = self.group.translation(self.graph.stores["T_WB"].values[idx[ok]])
        return out

    def calibration(self) -> tuple[np.ndarray, np.ndarray]:
        """``T_BS (n_local, *G)``, ``t_BM (n_local, d)`` of the local robots."""
        s, m = self.graph.stores, self.mine
        return s["T_BS"].values[self.bs[m]].copy(), s["t_BM"].values[self.bm[m]].copy()

    def clock_offsets(self) -> tuple[np.ndarray, np.ndarray]:
        """The local robots' clock offsets ``(n_local,)`` s and their beliefs' standard deviations ``(n_local,)``
        s (0 for one held fixed); zeros without clock offsets."""
        if not self.clocked:
            return np.zeros(len(self.mine)), np.zeros(len(self.mine))
        st, idx = self.graph.stores["clock_offset"], self.co[self.mine]
        lam = st.belief_lam[idx][:, 0, 0]
        sigma = np.where(st.fixed[idx] | ~(lam > 0), 0.0, 1.0 / np.sqrt(np.maximum(lam, 1e-300)))
        return st.values[idx][:, 0].copy(), sigma

    def tag_values(self, tags) -> np.ndarray:
        """``(A, d+1)`` the current calibration [t_BA, range offset] of the tags of
        :class:`~swarmcal.io.Tags` ``tags`` (NaN for tags of robots not held here)."""
        idx = self.ba[tags.robot, tags.slots(self.N)]
        out = np.full((len(idx), self.d + 1), np.nan)
        out[idx >= 0] = self.graph.stores["t_BA"].values[idx[idx >= 0]]
        return out

    def calibration_covariance(self) -> tuple[np.ndarray, np.ndarray]:
        """Belief covariances of ``T_BS`` ``(n_local, dof, dof)`` and ``t_BM`` ``(n_local, d, d)``."""
        s, m = self.graph.stores, self.mine
        return s["T_BS"].covariance()[self.bs[m]], s["t_BM"].covariance()[self.bm[m]]

    def inter_robot_edges(self) -> int:
        """Number of edges whose two ends belong to different robots (boundary links)."""
        return int(sum(e.external[: b.n].sum() for b in self.graph.batches.values() for e in b.edges))

    def size(self) -> tuple[int, int]:
        """``(variables, factors)`` in the graph now."""
        return (int(sum(s.n for s in self.graph.stores.values())),
                int(sum(b.n for b in self.graph.batches.values())))

    # -- state (a robot's crash-safe state, :mod:`swarmcal.deploy.state`) -----------------
    def state(self) -> tuple[dict[str, np.ndarray], dict]:
        """``(arrays, meta)`` of the team's tables, window and conditionals (the graph's own arrays
        are saved separately)."""
        arrays = {"tables": self._tables[:, :, : self.steps_added]}
        arrays |= {attr: getattr(self, attr) for _, attr in self._STATIC_TABLES}
        if self.conditionals:
            k, x, kept, gain, offset, cov = zip(*self.conditionals)
            arrays |= {"cond_k": np.array(k, dtype=np.int64), "cond_x": np.stack(x), "cond_gain": np.stack(gain),
                       "cond_offset": np.stack(offset), "cond_cov": np.stack(cov)}
            arrays |= {f"cond_kept{j}": np.stack([c[j] for c in kept]) for j in range(len(kept[0]))}
        if self.conditional_lanes:
            ks = sorted(self.conditional_lanes)
            arrays |= {"cond_lanes_k": np.array(ks, dtype=np.int64),
                       "cond_lanes": np.stack([self.conditional_lanes[k] for k in ks])}
        return arrays, {"steps_added": self.steps_added, "oldest": self.oldest, "conditionals": len(self.conditionals),
                        "conditional_lanes": len(self.conditional_lanes)}

    def load_state(self, arrays: dict[str, np.ndarray], meta: dict | None, sizes: dict[str, int], steps: int,
                   bad) -> list:
        """Check :meth:`state`'s output against this team (``sizes``: the saved graph's store sizes,
        ``steps``: the log's length); the assignments to make (nothing is changed here). ``bad(why)``
        makes the exception to raise."""
        try:
            added, oldest, count = (int(meta[k]) for k in ("steps_added", "oldest", "conditionals"))
        except (KeyError, TypeError, ValueError):
            raise bad("the team's counters are unreadable") from None
        if not 0 <= oldest <= added <= steps or count < 0:
            raise bad(f"steps {oldest}..{added} are not steps of this log")

        def get(name: str, shape: tuple, dtype) -> np.ndarray:
            a = arrays.get(name)
            if a is None or a.shape != shape or a.dtype != dtype:
                raise bad(f"team table {name} is missing or misshapen")
            return a

        tables = get("tables", (len(self._tables), self.N, added), self._tables.dtype)
        for j, store in enumerate(self._table_stores()):
            if len(tables[j]) and (tables[j].min(initial=-1) < -1 or tables[j].max(initial=-1) >= sizes.get(store, 0)):
                raise bad(f"team table of {store} refers to rows outside it")
        if (tables[0][self.mine, oldest:added] < 0).any():
            raise bad("a step in the window has no pose")
        plan = [(self, "_tables", np.concatenate([tables, np.full((len(self._tables), self.N, 16), -1)], axis=2)),
                (self, "steps_added", added), (self, "oldest", oldest)]
        for store, name in self._STATIC_TABLES:
            a = get(name, getattr(self, name).shape, getattr(self, name).dtype)
            if len(a) and (a.min(initial=-1) < -1 or a.max(initial=-1) >= sizes.get(store, 0)):
                raise bad(f"team table {name} refers to rows outside {store}")
            plan.append((self, name, a.copy()))
        conditionals = []
        if count:
            n, D = len(self.mine), self.group.tangent_dim
            groups = self.graph.batches["marginal"].factor.groups
            k = get("cond_k", (count,), np.dtype(np.int64))
            x = get("cond_x", (count, n) + tuple(self.group.param_shape), np.dtype(float))
            kept = [get(f"cond_kept{j}", (count, n) + tuple(g.param_shape), np.dtype(float))
                    for j, g in enumerate(groups)]
            DK = sum(g.tangent_dim for g in groups)
            gain = get("cond_gain", (count, n, D, DK), np.dtype(float))
            offset = get("cond_offset", (count, n, D), np.dtype(float))
            cov = get("cond_cov", (count, n, D, D), np.dtype(float))
            if not all(np.isfinite(a).all() for a in (x, gain, offset, cov, *kept)) or (np.diff(k) != 1).any() \
                    or k[-1] != oldest - 1:
                raise bad("the conditionals are not finite or not the steps before the window")
            conditionals = [(int(k[c]), x[c], [a[c] for a in kept], gain[c], offset[c], cov[c]) for c in range(count)]
        plan.append((self, "conditionals", conditionals))
        lanes = {}
        n_lanes = meta.get("conditional_lanes", 0)
        if n_lanes:
            ks, L = arrays.get("cond_lanes_k"), arrays.get("cond_lanes")
            known = {c[0] for c in conditionals}
            if type(n_lanes) is not int or ks is None or L is None or ks.shape != (n_lanes,) or L.ndim != 4 \
                    or L.shape[:3] != (n_lanes, len(self.mine), self.group.tangent_dim) or not np.isfinite(L).all() \
                    or not set(ks.tolist()) <= known:
                raise bad("the conditionals' lanes are missing, misshapen or not of its conditionals")
            lanes = {int(k): L[c].copy() for c, k in enumerate(ks)}
        plan.append((self, "conditional_lanes", lanes))
        return plan
