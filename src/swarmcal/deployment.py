"""Deployment: every robot its own GBP node, talking to its peers only through a transport.

A :class:`RobotNode` owns one robot's sub-graph of the paper's restructured graph: its
``T_WB(t)``, ``T_WS(t)``, ``t_WM(t)``, ``T_BS``, ``t_BM`` and the factors of its own
measurements. The only inter-robot edges are range-bearing factors from an observer's
``T_WS(t)`` to a target's ``t_WM(t)``:

* the observer mirrors the target's ``t_WM(t)`` as a *remote* variable; it sends the
  factor-to-variable message of its factor and receives the target's
  variable-to-factor message (with the linearisation point, which it adopts);
* the target holds the observer's factor as a *remote* factor on its ``t_WM(t)``; it
  receives the factor-to-variable message (re-expressed at its own linearisation
  point) and sends back its variable-to-factor message.

The GBP code is the same whatever carries the bytes (:mod:`swarmcal.transport`): an
in-process network in :class:`InProcessTeam`, Zenoh in :func:`run_robot`. Every
received batch is validated (:mod:`swarmcal.messages`); a bad one is dropped and
counted and never touches the estimate. Stamps are per sender and monotonic (wall
clock nanoseconds, so a restarted robot's stamps keep increasing): an older or
replayed batch is dropped, and so is one outside the clock skew window. A sender
that is not on the team's roster is ignored; a batch whose sender id is not the one
in the key it arrived on is a forgery (:mod:`swarmcal.security` for the links).
"""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from collections.abc import Collection
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from swarmcal import factors
from swarmcal.gbp import FactorGraph
from swarmcal.io import Dataset, Estimate, read_dataset, write_estimate
from swarmcal.lie import SE3, Rn
from swarmcal.messages import EdgeRecords, InvalidMessage, MessageKind, VarKind, decode_batch, encode_batch
from swarmcal.robots import SolverConfig, _pose_sigma, _se3_sigma
from swarmcal.transport import InProcessNetwork, Transport


#: A stamp (wall clock, ns) further ahead of ours than this is refused: a peer cannot
#: lock out the real sender's later messages with a stamp from the far future; one
#: further behind is stale (a replay to a robot that restarted since, for instance).
MAX_CLOCK_SKEW_NS = 60 * 10**9


def edge_id(t: np.ndarray, observer: np.ndarray, target: np.ndarray) -> np.ndarray:
    """Stable id ``(k,) uint64`` of the range-bearing edge ``(t, observer, target)`` (roster indices)."""
    return (np.asarray(t, np.uint64) << np.uint64(32)) | (np.asarray(observer, np.uint64) << np.uint64(16)) \
        | np.asarray(target, np.uint64)


def split_edge_id(eid: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    eid = np.asarray(eid, np.uint64)
    return ((eid >> np.uint64(32)).astype(np.int64), ((eid >> np.uint64(16)) & np.uint64(0xFFFF)).astype(np.int64),
            (eid & np.uint64(0xFFFF)).astype(np.int64))


@dataclass
class NodeStats:
    """Per-robot counters (messages are batches: one per neighbour, direction and iteration)."""

    iterations: int = 0
    batches_sent: int = 0
    bytes_sent: int = 0
    batches_received: int = 0
    bytes_received: int = 0
    records_applied: int = 0
    invalid_batches: int = 0
    invalid_records: int = 0
    stale_batches: int = 0
    forged_senders: int = 0
    unknown_senders: int = 0
    out_of_range_batches: int = 0
    injected_drops: int = 0
    early_records: int = 0
    reasons: dict = field(default_factory=dict)

    def count(self, reason: str) -> None:
        self.reasons[reason] = self.reasons.get(reason, 0) + 1


class RobotNode:
    """One robot's GBP node built from its own share of a dataset (robot ``robot_id``).

    ``roster``: the robot ids it accepts batches from (default, and at most: the dataset's robots).
    """

    def __init__(self, dataset: Dataset, robot_id: str, config: SolverConfig | None = None,
                 drop_probability: float = 0.0, roster: Collection[str] | None = None) -> None:
        self.ds, self.config = dataset, config or SolverConfig()
        self.id = robot_id
        self.roster = frozenset(dataset.robots).intersection(dataset.robots if roster is None else roster)
        self.i = dataset.robots.index(robot_id)
        self.stats = NodeStats()
        seed = self.config.seed * 1000 + self.i
        self.rng = np.random.default_rng(seed + 7)
        self.drop_probability = drop_probability
        gcfg = self.config.gbp_config()
        gcfg.seed = seed
        g = self.graph = FactorGraph(gcfg)
        for name, group in (("T_WB", SE3), ("T_WS", SE3), ("T_BS", SE3), ("t_WM", Rn(3)), ("t_BM", Rn(3))):
            g.add_store(name, group)
        g.add_batch("prior", factors.Prior(SE3), ["T_WB"])
        g.add_batch("odometry", factors.Between(SE3), ["T_WB", "T_WB"])
        g.add_batch("range_bearing", factors.RangeBearing(3), ["T_WS", "t_WM"], robust=self.config.robust)
        g.add_batch("observed_by", factors.Remote(Rn(3)), ["t_WM"])
        g.add_batch("sensor_calibration", factors.SensorCalibration(SE3), ["T_WS", "T_WB", "T_BS"])
        g.add_batch("marker_calibration", factors.MarkerCalibration(3), ["t_WM", "T_WB", "t_BM"])
        g.add_batch("sensor_prior", factors.Prior(SE3), ["T_BS"])
        g.add_batch("marker_prior", factors.Prior(Rn(3)), ["t_BM"])
        i, s, fixed = self.i, g.stores, not self.config.calibrate
        self.bs = s["T_BS"].add(dataset.T_BS[i], owner=i, fixed=fixed)
        self.bm = s["t_BM"].add(dataset.t_BM[i], owner=i, fixed=fixed)
        if self.config.calibrate:
            g.add_factors("sensor_prior", [self.bs], dataset.T_BS[i:i + 1], _pose_sigma(dataset.bs_sigma[i:i + 1]), i)
            g.add_factors("marker_prior", [self.bm], dataset.t_BM[i:i + 1], dataset.bm_sigma[i:i + 1, None], i)
        T = dataset.steps
        self.wb = np.full(T + 1, -1)
        self.ws = np.full(T + 1, -1)
        self.wm = np.full(T + 1, -1)
        self.steps_added = 0
        # inter-robot edges: sorted ids -> local factor index, per role
        self.observing_ids = np.empty(0, np.uint64)   # my range-bearing factors
        self.observing_idx = np.empty(0, np.int64)
        self.observed_ids = np.empty(0, np.uint64)    # remote factors on my t_WM
        self.observed_idx = np.empty(0, np.int64)
        self.last_stamp: dict[tuple[str, int], int] = {}
        self.blocked: set[str] = set()

    # -- building ------------------------------------------------------------------------
    def add_step(self, t: int) -> None:
        """Add step ``t`` of this robot's log: poses by dead reckoning, its own measurements."""
        ds, g, s, i = self.ds, self.graph, self.graph.stores, self.i
        T_WB = ds.prior[i] if t == 0 else SE3.compose(s["T_WB"].values[self.wb[t - 1]], ds.odometry[i, t - 1])
        self.wb[t] = s["T_WB"].add(T_WB[None], owner=i)[0]
        T_WS = SE3.compose(T_WB, s["T_BS"].values[self.bs[0]])
        self.ws[t] = s["T_WS"].add(T_WS[None], owner=i)[0]
        self.wm[t] = s["t_WM"].add(SE3.act(T_WB, s["t_BM"].values[self.bm[0]])[None], owner=i)[0]
        if t == 0:
            g.add_factors("prior", [self.wb[:1]], ds.prior[i:i + 1], _pose_sigma(ds.prior_sigma[i:i + 1]), i)
        else:
            g.add_factors("odometry", [self.wb[t - 1:t], self.wb[t:t + 1]], ds.odometry[i, t - 1][None],
                          _pose_sigma(ds.odometry_sigma[i, t - 1][None]), i)
        c = self.config.calib_sigma
        g.add_factors("sensor_calibration", [self.ws[t:t + 1], self.wb[t:t + 1], self.bs], None, c, i)
        g.add_factors("marker_calibration", [self.wm[t:t + 1], self.wb[t:t + 1], self.bm], None, c, i)
        m = (ds.meas_t == t) & (ds.meas_observer == i)
        if m.any():
            z, tgt = ds.meas_z[m], ds.meas_target[m]
            # mirror each target's marker, first placed where the measurement puts it
            p_S = z[:, :1] * np.stack([np.cos(z[:, 2]) * np.cos(z[:, 1]), np.cos(z[:, 2]) * np.sin(z[:, 1]),
                                       np.sin(z[:, 2])], axis=-1)
            ghosts = s["t_WM"].add(SE3.act(T_WS[None], p_S), owner=tgt, remote=True)
            idx = g.add_factors("range_bearing", [np.full(len(tgt), self.ws[t]), ghosts], z, ds.meas_sigma[m], i)
            self._register("observing", edge_id(np.full(len(tgt), t), np.full(len(tgt), i), tgt), idx)
        self.steps_added = t + 1

    def _register(self, role: str, ids: np.ndarray, idx: np.ndarray) -> None:
        all_ids = np.concatenate([getattr(self, f"{role}_ids"), ids])
        all_idx = np.concatenate([getattr(self, f"{role}_idx"), idx])
        order = np.argsort(all_ids, kind="stable")
        setattr(self, f"{role}_ids", all_ids[order])
        setattr(self, f"{role}_idx", all_idx[order])

    def _lookup(self, role: str, ids: np.ndarray) -> np.ndarray:
        """Local factor index per id ``(k,)``, ``-1`` where unknown."""
        known, idx = getattr(self, f"{role}_ids"), getattr(self, f"{role}_idx")
        pos = np.searchsorted(known, ids)
        pos = np.minimum(pos, max(len(known) - 1, 0))
        hit = (len(known) > 0) & (known[pos] == ids) if len(known) else np.zeros(len(ids), bool)
        return np.where(hit, idx[pos] if len(known) else -1, -1)

    # -- one iteration ---------------------------------------------------------------------
    def iterate(self) -> None:
        """One local GBP iteration; mirrored markers' v2f messages only come from the network."""
        self.graph.iterate(self._mask)
        self.stats.iterations += 1

    @staticmethod
    def _mask(batch, slot: int, direction: str):
        if batch.name == "range_bearing" and slot == 1 and direction == "v2f":
            return np.zeros(batch.n, dtype=bool)
        return None

    def position(self) -> np.ndarray:
        """Current estimate of the robot's position ``(3,)``."""
        t = max(self.steps_added - 1, 0)
        return SE3.translation(self.graph.stores["T_WB"].values[self.wb[t]]).copy()

    def outgoing(self, stamp: int) -> list[tuple[str, bytes]]:
        """The boundary messages of this iteration: ``(receiver, payload)`` per neighbour and kind."""
        out = []
        pos = self.position()
        rb, ob = self.graph.batches["range_bearing"], self.graph.batches["observed_by"]
        for kind, ids, idx, batch, slot, x_arr in (
            (MessageKind.F2V, self.observing_ids, self.observing_idx, rb, 1, "v2f_x"),
            (MessageKind.V2F, self.observed_ids, self.observed_idx, ob, 0, "v2f_x"),
        ):
            if not len(ids):
                continue
            e = batch.edges[slot]
            _, obs, tgt = split_edge_id(ids)
            peer = tgt if kind == MessageKind.F2V else obs
            if kind == MessageKind.F2V:
                eta, lam = e.f2v_eta[idx], e.f2v_lam[idx]
            else:
                eta, lam = e.v2f_eta[idx], e.v2f_lam[idx]
            x = getattr(e, x_arr)[idx]
            for p in np.unique(peer):
                sel = peer == p
                rec = EdgeRecords(VarKind.R3, ids[sel], x[sel], eta[sel], lam[sel])
                out.append((self.ds.robots[p], encode_batch(kind, self.id, self.ds.robots[p], stamp, pos, [rec])))
        return out

    def receive(self, sender: str, payload: bytes) -> None:
        """Validate and apply one batch; anything wrong is dropped and counted, never raised."""
        st = self.stats
        st.batches_received += 1
        st.bytes_received += len(payload)
        if sender in self.blocked:
            st.injected_drops += 1
            return
        if self.drop_probability > 0 and self.rng.random() < self.drop_probability:
            st.injected_drops += 1
            return
        if sender not in self.roster:
            st.unknown_senders += 1
            return
        try:
            batch = decode_batch(payload, expected_receiver=self.id)
        except InvalidMessage as exc:
            st.invalid_batches += 1
            st.count(str(exc).split(":")[0][:60])
            return
        if batch.sender != sender:
            st.forged_senders += 1
            return
        j = self.ds.robots.index(sender)
        key = (batch.sender, int(batch.kind))
        now = time.time_ns()
        if batch.iteration <= self.last_stamp.get(key, -1) or abs(batch.iteration - now) > MAX_CLOCK_SKEW_NS:
            st.stale_batches += 1
            return
        if np.isfinite(self.config.comm_range) and \
                np.linalg.norm(batch.position - self.position()) > self.config.comm_range:
            st.out_of_range_batches += 1
            return
        st.invalid_records += batch.dropped
        rec = batch.records[VarKind.R3]
        if len(rec) == 0:
            return
        self.last_stamp[key] = batch.iteration
        t, obs, tgt = split_edge_id(rec.edge_id)
        if batch.kind == MessageKind.F2V:
            ok = (tgt == self.i) & (obs == j)
            self._apply_f2v(rec, t, obs, ok)
        else:
            ok = (obs == self.i) & (tgt == j)
            self._apply_v2f(rec, ok)

    def _apply_f2v(self, rec: EdgeRecords, t: np.ndarray, obs: np.ndarray, ok: np.ndarray) -> None:
        """A peer's factor message to my ``t_WM(t)``: create the remote factor on first sight."""
        early = ok & (t >= self.steps_added)
        self.stats.early_records += int(early.sum())
        ok &= ~early
        self.stats.invalid_records += int((~ok & ~early).sum())
        idx = self._lookup("observed", rec.edge_id)
        new = ok & (idx < 0)
        if new.any():
            made = self.graph.add_factors("observed_by", [self.wm[t[new]]], None, np.zeros((int(new.sum()), 0)),
                                          obs[new])
            self._register("observed", rec.edge_id[new], made)
            idx[new] = made
        sel = ok
        e = self.graph.batches["observed_by"].edges[0]
        k = idx[sel]
        x_v = e.store.values[e.var[k]]
        d = x_v - rec.point[sel]  # R^3: re-express at my current point
        e.f2v_eta[k] = rec.eta[sel] - (rec.lam[sel] @ d[..., None])[..., 0]
        e.f2v_lam[k] = rec.lam[sel]
        self.stats.records_applied += int(sel.sum())

    def _apply_v2f(self, rec: EdgeRecords, ok: np.ndarray) -> None:
        """A target's variable message to my range-bearing factor: adopt its point."""
        idx = self._lookup("observing", rec.edge_id)
        self.stats.invalid_records += int((ok & (idx < 0)).sum() + (~ok).sum())
        sel = ok & (idx >= 0)
        k = idx[sel]
        e = self.graph.batches["range_bearing"].edges[1]
        e.v2f_x[k] = rec.point[sel]
        e.v2f_eta[k] = rec.eta[sel]
        e.v2f_lam[k] = rec.lam[sel]
        e.store.values[e.var[k]] = rec.point[sel]
        self.stats.records_applied += int(sel.sum())

    # -- results ---------------------------------------------------------------------------
    def estimate(self) -> Estimate:
        """This robot's rows of an estimate (steps not reached yet by dead reckoning)."""
        s, T, i = self.graph.stores, self.ds.steps, self.i
        done = self.steps_added
        poses = np.empty((1, T + 1, 4, 4))
        if done:
            poses[0, :done] = s["T_WB"].values[self.wb[:done]]
        else:
            poses[0, 0] = self.ds.prior[i]
            done = 1
        for t in range(done, T + 1):
            poses[0, t] = SE3.compose(poses[0, t - 1], self.ds.odometry[i, t - 1])
        est = Estimate(robots=[self.id], poses=poses, T_BS=s["T_BS"].values[self.bs].copy(),
                       t_BM=s["t_BM"].values[self.bm].copy())
        if self.steps_added == T + 1:
            est.pose_sigma = _se3_sigma(poses[0], s["T_WB"].covariance()[self.wb])[None]
        return est


def four_variable_bytes(node: RobotNode, stamp: int = 0) -> int:
    """Bytes per iteration this node would send with the four-variable factor (Fig. 4 left).

    There an inter-robot factor needs the target's ``T_WB(t)`` (SE(3)) and ``t_BM`` (R^3)
    messages instead of one ``t_WM(t)`` message: encoded with the same schema, same edges.
    """
    total = 0
    pos = node.position()
    for ids in (node.observing_ids, node.observed_ids):
        _, obs, tgt = split_edge_id(ids)
        for p in np.unique(np.concatenate([obs, tgt])):
            k = int(((obs == p) | (tgt == p)).sum()) if p != node.i else 0
            if not k:
                continue
            se3 = EdgeRecords(VarKind.SE3, np.arange(k, dtype=np.uint64), np.broadcast_to(np.eye(4), (k, 4, 4)),
                              np.zeros((k, 6)), np.zeros((k, 6, 6)))
            r3 = EdgeRecords(VarKind.R3, np.arange(k, dtype=np.uint64), np.zeros((k, 3)), np.zeros((k, 3)),
                             np.zeros((k, 3, 3)))
            total += len(encode_batch(MessageKind.F2V, node.id, node.ds.robots[p], stamp, pos,
                                      [se3, r3]))
    return total


class InProcessTeam:
    """All robots of a dataset as :class:`RobotNode` s exchanging bytes over an in-process network.

    Lock-step: after each step every node iterates, then every node's outgoing batches
    are delivered before the next iteration.
    """

    def __init__(self, dataset: Dataset, config: SolverConfig | None = None, drop_probability: float = 0.0) -> None:
        self.network = InProcessNetwork(drop_probability=drop_probability, seed=(config or SolverConfig()).seed)
        self.nodes = [RobotNode(dataset, r, config) for r in dataset.robots]
        self.links: list[Transport] = [self.network.endpoint(r) for r in dataset.robots]
        self.ds = dataset

    def iterate(self, k: int = 1) -> None:
        for _ in range(k):
            for node, link in zip(self.nodes, self.links):
                for sender, payload in link.receive():
                    node.receive(sender, payload)
                node.iterate()
            stamp = time.time_ns()
            for node, link in zip(self.nodes, self.links):
                for receiver, payload in node.outgoing(stamp):
                    link.send(receiver, payload)

    def run(self, settle: int = 0) -> Estimate:
        """Incremental solve of the whole log, then ``settle`` more iterations; the team's estimate."""
        for t in range(self.ds.steps + 1):
            for node in self.nodes:
                node.add_step(t)
            self.iterate(self.nodes[0].config.iters_per_step)
        self.iterate(settle)
        return gather([n.estimate() for n in self.nodes], self.ds)


def gather(parts: list[Estimate], dataset: Dataset) -> Estimate:
    """One estimate of the whole team from per-robot estimates (in the dataset's robot order)."""
    by_id = {p.robots[0]: p for p in parts}
    missing = [r for r in dataset.robots if r not in by_id]
    if missing:
        raise ValueError(f"no estimate from robot(s) {', '.join(missing)}")
    ps = [by_id[r] for r in dataset.robots]

    def cat(name):
        vals = [getattr(p, name) for p in ps]
        return None if any(v is None for v in vals) else np.concatenate(vals)

    return Estimate(robots=list(dataset.robots), poses=cat("poses"), T_BS=cat("T_BS"), t_BM=cat("t_BM"),
                    pose_sigma=cat("pose_sigma"), bs_sigma=cat("bs_sigma"), bm_sigma=cat("bm_sigma"))


# -- processes ---------------------------------------------------------------------------------
@dataclass
class RobotProcessConfig:
    """How one robot process runs: replay rate, how long to settle, where to write.

    ``tls_dir``: key folder (:mod:`swarmcal.security`): mutual TLS on ``tls/`` endpoints and
    Zenoh access control from the roster; ``roster``: roster file (default: the dataset's robots).
    """

    dataset: Path
    robot_id: str
    out: Path
    connect: list[str] = field(default_factory=list)
    listen: list[str] = field(default_factory=list)
    team: str = "default"
    steps_per_second: float = 5.0
    settle_seconds: float = 3.0
    iteration_period: float = 0.002
    drop_probability: float = 0.0
    start_delay: float = 0.0
    partition: list[str] = field(default_factory=list)
    partition_seconds: float = 0.0
    tls_dir: Path | None = None
    roster: Path | None = None


def run_robot(cfg: RobotProcessConfig, solver: SolverConfig) -> dict:
    """One robot's process: replay its log as if live, iterate continuously, exchange messages over Zenoh.

    Never waits for a peer. Writes its estimate (spec format, its own rows) and ``stats.json``
    into ``cfg.out`` when the replay and settling end, on SIGINT/SIGTERM, and answers the
    Zenoh query ``swarmcal/<team>/<id>/estimate`` with its current estimate (JSON).
    """
    from swarmcal import security
    from swarmcal.transport import ZenohTransport

    ds = read_dataset(cfg.dataset)
    if cfg.robot_id not in ds.robots:
        raise ValueError(f"robot {cfg.robot_id!r} is not in {cfg.dataset}/meta.json (robots: {', '.join(ds.robots)})")
    roster = security.read_roster(cfg.roster) if cfg.roster else security.make_roster(cfg.team, ds.robots)
    if roster.team != cfg.team or cfg.robot_id not in roster.robots:
        raise ValueError(f"robot {cfg.robot_id!r} of team {cfg.team!r} is not on the roster {cfg.roster} "
                         f"(team {roster.team!r})")
    tls, acl = None, None
    if cfg.tls_dir is not None:
        plain = [ep for ep in cfg.connect + cfg.listen if not ep.startswith("tls/")]
        if plain:
            raise ValueError(f"with TLS every endpoint must be tls/...: {', '.join(plain)}")
        tls = security.robot_tls(cfg.tls_dir, cfg.robot_id)
        roster.check_certificate(cfg.robot_id, Path(tls.certificate))
        acl = {"access_control": security.access_control(cfg.team, cfg.robot_id, roster.robots)}
    node = RobotNode(ds, cfg.robot_id, solver, cfg.drop_probability, roster=roster.robots)
    stop = {"now": False}

    def on_signal(signum, frame):
        stop["now"] = True

    signal.signal(signal.SIGINT, on_signal)
    signal.signal(signal.SIGTERM, on_signal)
    link = ZenohTransport(cfg.robot_id, team=cfg.team, connect=cfg.connect, listen=cfg.listen, tls=tls,
                          extra_config=acl)
    link.serve("estimate", lambda _: json.dumps(_estimate_json(node.estimate())).encode())
    time.sleep(cfg.start_delay)
    start = time.monotonic()
    node.blocked = set(cfg.partition)
    cut_at = None  # the partition lasts partition_seconds from the first message it drops
    replay_end = start + (ds.steps + 1) / cfg.steps_per_second
    t_next = 0
    round_times = []
    try:
        while not stop["now"]:
            now = time.monotonic()
            while t_next <= ds.steps and now >= start + t_next / cfg.steps_per_second:
                node.add_step(t_next)
                t_next += 1
            if t_next > ds.steps and now >= replay_end + cfg.settle_seconds:
                break
            if node.blocked and cut_at is not None and now >= cut_at + cfg.partition_seconds:
                node.blocked = set()  # the partition heals
            r0 = time.perf_counter()
            for sender, payload in link.receive():
                if cut_at is None and sender in node.blocked:
                    cut_at = time.monotonic()
                node.receive(sender, payload)
            if node.steps_added:
                node.iterate()
                for receiver, payload in node.outgoing(time.time_ns()):
                    link.send(receiver, payload)
                    node.stats.batches_sent += 1
                    node.stats.bytes_sent += len(payload)
            round_times.append(time.perf_counter() - r0)
            time.sleep(cfg.iteration_period)
    finally:
        cfg.out.mkdir(parents=True, exist_ok=True)
        write_estimate(node.estimate(), cfg.out)
        stats = {
            "robot": cfg.robot_id, **node.stats.__dict__,
            "wall_s": time.monotonic() - start, "steps_added": node.steps_added,
            "round_ms_median": 1e3 * float(np.median(round_times)) if round_times else None,
            "bytes_per_iteration_restructured": node.stats.bytes_sent / max(node.stats.iterations, 1),
            "bytes_per_iteration_four_variable": four_variable_bytes(node),
            "transport": link.stats.__dict__,
        }
        (cfg.out / "stats.json").write_text(json.dumps(stats, indent=2, default=str) + "\n")
        link.close()
    return stats


def _estimate_json(est: Estimate) -> dict:
    return {"robot": est.robots[0], "poses": est.poses[0].tolist(), "T_BS": est.T_BS[0].tolist(),
            "t_BM": est.t_BM[0].tolist()}


def free_tcp_ports(n: int) -> list[int]:
    """``n`` free TCP ports on 127.0.0.1."""
    import socket

    socks, ports = [], []
    for _ in range(n):
        s = socket.socket()
        s.bind(("127.0.0.1", 0))
        socks.append(s)
        ports.append(s.getsockname()[1])
    for s in socks:
        s.close()
    return ports


def robot_command(dataset: Path, robot: str, out: Path, port: int, peers: list[int], extra: list[str],
                  tls_dir: Path | None = None, roster: Path | None = None) -> list[str]:
    """The ``swarmcal robot`` command line of one robot on loopback (``tls/`` endpoints with ``tls_dir``)."""
    scheme = "tls" if tls_dir is not None else "tcp"
    cmd = [sys.executable, "-m", "swarmcal.cli", "robot", "--id", robot, "--dataset", str(dataset), "--out", str(out),
           "--listen", f"{scheme}/127.0.0.1:{port}"]
    for p in peers:
        cmd += ["--connect", f"{scheme}/127.0.0.1:{p}"]
    if tls_dir is not None:
        cmd += ["--tls", str(tls_dir)]
    if roster is not None:
        cmd += ["--roster", str(roster)]
    return cmd + extra


def launch_swarm(dataset: Path, out: Path, extra: list[str] | None = None, timeout: float = 600.0,
                 per_robot: dict[str, list[str]] | None = None, tls_dir: Path | None = None,
                 roster: Path | None = None, team: str = "default") -> tuple[Estimate, list[dict]]:
    """Start one ``swarmcal robot`` process per robot on loopback, wait, gather their estimates.

    ``extra``: arguments for every robot; ``per_robot``: more arguments for some robots;
    ``tls_dir``: mutual TLS with the keys there. Every robot reads ``roster``, by default
    ``out/roster.json`` written here (team ``team``, the dataset's robots, their
    certificates' fingerprints with ``tls_dir``).
    """
    from swarmcal import security

    ds = read_dataset(dataset)
    robots = ds.robots
    out.mkdir(parents=True, exist_ok=True)
    if roster is None:
        roster = out / "roster.json"
        security.write_roster(security.make_roster(team, robots, tls_dir), roster)
    ports = free_tcp_ports(len(robots))
    procs = []
    env = dict(os.environ, PYTHONUNBUFFERED="1")
    for k, r in enumerate(robots):
        peers = ports[:k]  # connect to every earlier robot: a full mesh on loopback
        args = (extra or []) + (per_robot or {}).get(r, [])
        procs.append(subprocess.Popen(robot_command(dataset, r, out / "robots" / r, ports[k], peers, args, tls_dir,
                                                    roster),
                                      stdout=subprocess.PIPE, stderr=subprocess.STDOUT, env=env))
    deadline = time.monotonic() + timeout
    failures = []
    for r, p in zip(robots, procs):
        try:
            output, _ = p.communicate(timeout=max(deadline - time.monotonic(), 1.0))
        except subprocess.TimeoutExpired:
            p.kill()
            output, _ = p.communicate()
        if p.returncode != 0:
            failures.append(f"robot {r} exited with {p.returncode}: {output.decode(errors='replace')[-500:]}")
    if failures:
        raise RuntimeError("; ".join(failures))
    parts, stats = [], []
    for r in robots:
        parts.append(_read_robot_estimate(out / "robots" / r, ds, r))
        stats.append(json.loads((out / "robots" / r / "stats.json").read_text()))
    return gather(parts, ds), stats


def _read_robot_estimate(path: Path, ds: Dataset, robot: str) -> Estimate:
    """Read a one-robot estimate written by :func:`run_robot`."""
    import dataclasses

    from swarmcal.io import read_estimate

    i = ds.robots.index(robot)
    one = dataclasses.replace(ds, robots=[robot], prior=ds.prior[i:i + 1], prior_sigma=ds.prior_sigma[i:i + 1],
                              T_BS=ds.T_BS[i:i + 1], bs_sigma=ds.bs_sigma[i:i + 1], t_BM=ds.t_BM[i:i + 1],
                              bm_sigma=ds.bm_sigma[i:i + 1], odometry=ds.odometry[i:i + 1],
                              odometry_sigma=ds.odometry_sigma[i:i + 1], meas_t=ds.meas_t[:0],
                              meas_observer=ds.meas_observer[:0], meas_target=ds.meas_target[:0],
                              meas_z=ds.meas_z[:0], meas_sigma=ds.meas_sigma[:0], groundtruth=None)
    return read_estimate(path, one)
