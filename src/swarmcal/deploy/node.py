"""One robot's GBP node, talking to its peers only through a transport.

A :class:`RobotNode` holds one robot's sub-graph of the team (a :class:`~swarmcal.team.TeamGraph`
with only that robot local, in SE(3) for a swarmcal dataset, in SE(2) for MR.CLAM, with the same
sliding window, joint marginal and outputs as in-process). The only inter-robot edges are the team's
*crossings* (:attr:`~swarmcal.team.TeamGraph.crossings`: a factor slot whose variable is another
robot's, e.g. range-bearing's on a target's ``t_WM(t)``, range's on its tag's ``t_WA(t)``, relative
pose's on its ``T_WB(t)``), every one handled the same way (:class:`Boundary`):

* the observer mirrors the target's variable as a *remote* variable; it sends the
  factor-to-variable message of its factor and receives the target's
  variable-to-factor message (with the linearisation point, which it adopts);
* the target holds the observer's factor as a *remote* factor on its variable (the crossing's
  ``remote`` batch); it receives the factor-to-variable message (re-expressed at its own
  linearisation point) and sends back its variable-to-factor message.

Edges are named by :func:`~swarmcal.team.edge_id` ``(crossing, step, observer, target, tags)``, kept
with each factor as its tag, so a window's compaction never confuses them. A message for a step that has
left the window is dropped and counted (``late_records``), one for a step not reached yet too
(``early_records``).

The GBP code is the same whatever carries the bytes (:mod:`swarmcal.deploy.transport`): an
in-process network in :class:`InProcessTeam`, Zenoh in :mod:`swarmcal.deploy.process`. Every
received batch is validated (:mod:`swarmcal.deploy.messages`); a bad one is dropped and
counted and never touches the estimate. Stamps are per sender and monotonic (wall
clock nanoseconds, so a restarted robot's stamps keep increasing): an older or
replayed batch is dropped, and so is one outside the clock skew window. A sender
that is not on the team's roster is ignored; a batch whose sender id is not the one
in the key it arrived on is a forgery (:mod:`swarmcal.deploy.security` for the links).
"""

from __future__ import annotations

import time
from collections.abc import Collection
from dataclasses import dataclass, field, replace

import numpy as np

from swarmcal.deploy import state as state_file
from swarmcal.deploy.pam import DEFAULT_TIMEOUT_S, PamPhase, PhaseLanes
from swarmcal.deploy.messages import (EdgeRecords, Encoding, InvalidMessage, MessageKind, PaceBatch, PamBatch, RawBatch,
                                      VarKind, batch_body, cholesky, cholesky_solve, encode_batch, encode_pace,
                                      header_prefix, header_rest, pack_records, parse_batch, unpack_records, var_kind)
from swarmcal.deploy.transport import InProcessNetwork, Transport
from swarmcal.io import Dataset, Estimate
from swarmcal.lie import SE3
from swarmcal.team import CommunicationModel, Recorder, Run, SolverConfig, Team, TeamGraph, edge_fields, split_edge_id
from swarmcal.team.graph import EDGE_LIMITS
from swarmcal.team.solve import FINAL_BLOCK, BlockTest
from swarmcal.marginals import team_covariance


#: A stamp (wall clock, ns) further ahead of ours than this is refused: a peer cannot
#: lock out the real sender's later messages with a stamp from the far future; one
#: further behind is stale (a replay to a robot that restarted since, for instance).
MAX_CLOCK_SKEW_NS = 60 * 10**9
#: Covariance-phase batches a node keeps for its phase before it takes them (more are dropped).
MAX_PAM_WAITING = 1 << 16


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
    comm_failures: int = 0
    injected_drops: int = 0
    early_records: int = 0
    late_records: int = 0
    pam_batches: int = 0
    reasons: dict = field(default_factory=dict)

    def count(self, reason: str) -> None:
        self.reasons[reason] = self.reasons.get(reason, 0) + 1


@dataclass(frozen=True)
class WireConfig:
    """How a node sends its boundary messages (docs/deployment.md, "Bytes on the air").

    ``encoding``: how records hold their numbers (:class:`~swarmcal.deploy.messages.Encoding`);
    ``compressed``: zlib the batches' bodies; ``threshold``: a record goes out only when its message
    moved by more than this since it was last sent, in its own information metric
    (:meth:`Sent.select`; 0: every record every iteration); ``refresh``: and at least every
    ``refresh`` iterations (so a lost or superseded batch heals).
    """

    encoding: Encoding = Encoding.F4
    compressed: bool = False
    threshold: float = 0.03
    refresh: int = 30

    def __post_init__(self) -> None:
        Encoding(self.encoding)
        if not self.threshold >= 0 or type(self.refresh) is not int or self.refresh < 1:
            raise ValueError(f"wire threshold must be >= 0 and refresh a whole number >= 1, got "
                             f"{self.threshold!r}, {self.refresh!r}")


@dataclass(frozen=True)
class Boundary:
    """One direction of the messages on one kind of boundary edge: ``kind`` F2V, the factor messages of the
    observer's crossing slot ``slot`` of ``batch`` to the targets' variables, or V2F, the variable messages
    of the target's remote batch ``batch`` (slot 0) to the observers' factors; ``store`` their variables'
    store, ``vk`` its kind on the wire, ``peer`` the edge id field naming the robot at the other end."""

    kind: MessageKind
    batch: str
    slot: int
    store: str
    vk: VarKind

    @property
    def peer(self) -> str:
        return "target" if self.kind == MessageKind.F2V else "observer"

    @staticmethod
    def of(team: TeamGraph) -> list["Boundary"]:
        """A team's boundaries: F2V per crossing (in channel order), then V2F per remote batch."""
        kinds = {c.store: var_kind(team.graph.stores[c.store].group) for c in team.crossings}
        out = [Boundary(MessageKind.F2V, c.batch, c.slot, c.store, kinds[c.store]) for c in team.crossings]
        remotes = dict.fromkeys((c.remote, c.store) for c in team.crossings)
        return out + [Boundary(MessageKind.V2F, remote, 0, store, kinds[store]) for remote, store in remotes]


class Sent:
    """The last message sent on each edge of one :class:`Boundary`, by edge id: ``ids (k,)`` sorted, the
    message's mean ``mean (k, *shape)`` (its point moved by ``Lambda^-1 eta``: an element of the variable's
    group ``group``), its information ``lam (k, d, d)``, the iteration ``at (k,)``."""

    _ARRAYS = (("ids", np.uint64), ("mean", np.float64), ("lam", np.float64), ("at", np.int64))

    def __init__(self, group) -> None:
        self.group, self.d = group, group.tangent_dim
        self.shape = tuple(group.param_shape)
        self.ids, self.at = np.empty(0, np.uint64), np.empty(0, np.int64)
        self.mean, self.lam = np.empty((0, *self.shape)), np.empty((0, self.d, self.d))

    def select(self, ids: np.ndarray, x: np.ndarray, eta: np.ndarray, lam: np.ndarray, iteration: int,
               wire: WireConfig) -> tuple[np.ndarray, np.ndarray | None]:
        """Which of the messages ``(eta (k, d), lam (k, d, d))`` at points ``x (k, *shape)`` on edges ``ids (k,)``
        go out now, and remember them as sent. A message goes
        if it was never sent, was sent ``wire.refresh`` iterations ago or more, or moved by more than
        ``wire.threshold``: its mean by that many of its own standard deviations
        (``sqrt(dm^T Lambda dm)``) or its information by that fraction (Frobenius norms). Returns that
        mask ``(k,)`` and the :func:`~swarmcal.deploy.messages.cholesky` factors of ``lam`` (None if not
        computed)."""
        if wire.threshold <= 0:
            return np.ones(len(ids), dtype=bool), None
        c = cholesky(lam)
        mean = self.group.plus(x, cholesky_solve(c, eta))
        if len(self.ids):
            at = np.minimum(np.searchsorted(self.ids, ids), len(self.ids) - 1)
            found = self.ids[at] == ids
            old_mean, old_lam, old_at = self.mean[at], self.lam[at], self.at[at]
        else:
            found = np.zeros(len(ids), dtype=bool)
            old_mean, old_lam, old_at = mean, lam, np.zeros(len(ids), np.int64)
        dm = self.group.minus(mean, old_mean)
        moved = np.sqrt(np.square(np.einsum("kji,kj->ki", c, dm)).sum(axis=1))   # |C^T dm|, C C^T ~ Lambda
        flat = (len(ids), self.d * self.d)
        informed = np.linalg.norm((lam - old_lam).reshape(flat), axis=1) / (
            np.linalg.norm(lam.reshape(flat), axis=1) + np.linalg.norm(old_lam.reshape(flat), axis=1) + 1e-300)
        go = ~found | (iteration - old_at >= wire.refresh) | (moved > wire.threshold) | (informed > wire.threshold)
        kept = go | found
        order = np.argsort(ids[kept])
        self.ids = ids[kept][order]
        self.mean = np.where(go.reshape((-1,) + (1,) * len(self.shape)), mean, old_mean)[kept][order]
        self.lam = np.where(go[:, None, None], lam, old_lam)[kept][order]
        self.at = np.where(go, iteration, old_at)[kept][order]
        return go, c

    def state(self, prefix: str) -> dict[str, np.ndarray]:
        """The table as named arrays (for the crash-safe state)."""
        return {f"{prefix}/{name}": getattr(self, name) for name, _ in self._ARRAYS}

    def load_state(self, arrays: dict[str, np.ndarray], prefix: str, bad) -> list:
        """Check :meth:`state`'s output (``bad(why)`` makes the error to raise); the assignments to make."""
        got = {name: arrays.get(f"{prefix}/{name}") for name, _ in self._ARRAYS}
        k = len(got["ids"]) if got["ids"] is not None else -1
        shapes = {"ids": (k,), "mean": (k, *self.shape), "lam": (k, self.d, self.d), "at": (k,)}
        for name, dtype in self._ARRAYS:
            a = got[name]
            if a is None or a.dtype != dtype or a.shape != shapes[name] or \
                    (a.dtype.kind == "f" and not np.isfinite(a).all()):
                raise bad(f"sent-message table {prefix}/{name} is missing, misshapen or not finite")
        if not (got["ids"][1:] > got["ids"][:-1]).all():
            raise bad(f"sent-message table {prefix}/ids is not sorted")
        return [(self, name, got[name].copy()) for name, _ in self._ARRAYS]


def _count(mask: np.ndarray) -> int:
    """The number of True entries of ``mask`` (a Python int, as the counters are)."""
    return int(np.count_nonzero(mask))


def _last_of_each(ids: np.ndarray) -> np.ndarray:
    """Positions ``(u,)``, increasing, of the last occurrence of each value of ``ids (k,)``."""
    if len(ids) < 2:
        return np.arange(len(ids))
    _, first = np.unique(ids[::-1], return_index=True)
    return np.sort(len(ids) - 1 - first)


class RobotNode:
    """One robot's GBP node on its own share of the team: robot ``robot_id`` of ``source``, a
    swarmcal :class:`~swarmcal.io.Dataset` (SE(3)) or a :class:`~swarmcal.mrclam.node.MrclamSource`
    (SE(2)); it reads only its own rows. ``roster``: the robot ids it accepts batches from
    (default, and at most: the source's robots); ``wire``: how it sends (:class:`WireConfig`).
    """

    def __init__(self, source, robot_id: str, config: SolverConfig | None = None,
                 drop_probability: float = 0.0, roster: Collection[str] | None = None,
                 wire: WireConfig | None = None) -> None:
        self.robots, self.id = list(source.robots), robot_id
        if robot_id not in self.robots:
            raise ValueError(f"robot {robot_id!r} is not one of the team's robots ({', '.join(self.robots)})")
        self.i = self.robots.index(robot_id)
        config = self.config = config or SolverConfig()
        local = np.arange(len(self.robots)) == self.i
        own = replace(config, seed=config.seed * 1000 + self.i)   # each robot its own dropout draws
        if isinstance(source, Dataset):
            self.ds: Dataset | None = source
            self.team: TeamGraph = Team(source, own, local=local)
            self.steps = source.steps + 1
        else:
            self.ds = None
            self.team = source.team(own, local)
            self.steps = source.steps
        self.graph = self.team.graph
        self.roster = frozenset(self.robots).intersection(self.robots if roster is None else roster)
        if self.team.A > EDGE_LIMITS["target_tag"]:
            raise ValueError(f"a robot has {self.team.A} tags; edge ids name at most {EDGE_LIMITS['target_tag']}")
        #: what crosses the network (:class:`Boundary`), each with its :class:`Sent` table
        self.boundary = Boundary.of(self.team)
        self._crossed = {(c.batch, c.slot) for c in self.team.crossings}
        #: per channel of an edge id, the variable kind of its crossing (0: no crossing of this team)
        self._channel_kind = np.zeros(EDGE_LIMITS["channel"], dtype=np.int64)
        self._channel_kind[: len(self.team.crossings)] = [
            var_kind(self.graph.stores[c.store].group) for c in self.team.crossings]
        self._pending: list[RawBatch] = []
        self.stats = NodeStats()
        seed = config.seed * 1000 + self.i
        self.rng = np.random.default_rng(seed + 7)
        self.drop_probability = drop_probability
        #: which inter-robot messages arrive (as in-process: each record is lost with
        #: ``comm_failure``; none from a sender further than ``comm_range`` by the positions)
        self.comm = CommunicationModel(config.comm_failure, config.comm_range, np.random.default_rng(seed + 11))
        #: the covariances it records per step without lanes, and where a phase gave up: "local" for "pam"
        #: (Perturb-and-MAP needs the team's CG rounds over the links: the covariance phase after the final
        #: one, :attr:`pam`, gives the estimate's)
        self.covariance = "local" if config.covariance == "pam" else config.covariance
        #: "pam" in a window that carries lanes: the window lanes, solved with the team by a phase at every
        #: step (:meth:`lane_phase`) and by the covariance phase at the end
        self.lanes = (PhaseLanes(seed=seed) if config.covariance == "pam" and config.window is not None
                      and self.team.carries_lanes else None)
        self.recorder = Recorder(self.team, self.steps, config, "pam" if self.lanes else self.covariance,
                                 lanes=self.lanes)
        self.last_stamp: dict[tuple[str, int], int] = {}
        self.blocked: set[str] = set()
        self.last_move = float("inf")
        self.wire = wire or WireConfig()
        #: the last message sent per edge, per :attr:`boundary`
        self.sent = [Sent(self.graph.stores[b.store].group) for b in self.boundary]
        self._out: tuple[int, list] | None = None   # this iteration's chosen records (iteration, bodies)
        self._tag_index: dict[str, tuple] = {}
        self._fingerprint: str | None = None
        self._prefix: dict[tuple, bytes] = {}   # the header's first bytes per (kind, receiver)
        self._pam_early: list[PamBatch] = []    # covariance-phase batches not taken yet
        self._pam_later: list[PamBatch] = []    # those a phase took that are another phase's
        self.lane_fallbacks: list[dict] = []    # the lane phases given up: step and reason
        #: per roster robot, the newest step of an edge in the messages it sent (-1: none yet): it has reached
        #: that step at least (a robot sends messages of an edge once it has the step)
        self.peer_step = np.full(len(self.robots), -1, dtype=np.int64)
        #: per roster robot, the steps it said it has finished iterating (its pace batches, 0: none yet)
        self.peer_pace = np.zeros(len(self.robots), dtype=np.int64)
        #: the covariance phase (:class:`~swarmcal.deploy.pam.PamPhase`) once it has begun; its covariances,
        #: if it finished, are the estimate's
        self.pam = None

    @property
    def steps_added(self) -> int:
        return self.team.steps_added

    # -- building ------------------------------------------------------------------------
    def add_step(self, t: int) -> None:
        """Add step ``t`` of this robot's log (the oldest step leaves the window first)."""
        self.recorder.enter(t)

    def step_done(self, t: int, iterations: int) -> None:
        """Step ``t`` has had its ``iterations``: record its filter estimate."""
        self.recorder.done(t, iterations)

    def _rows(self, batch: str, ids: np.ndarray) -> np.ndarray:
        """Factor rows of ``batch`` tagged with edge ids ``ids (k,)``, ``-1`` where unknown (the sorted
        tags are kept until the batch's rows change)."""
        b = self.graph.batches[batch]
        tags = b.tag[: b.n]
        cached = self._tag_index.get(batch)
        if cached is None or len(cached[0]) != b.n or not np.array_equal(cached[0], tags):
            order = np.argsort(tags, kind="stable")
            cached = self._tag_index[batch] = (tags.copy(), order, tags[order])
        _, order, ordered = cached
        if not b.n:
            return np.full(len(ids), -1)
        pos = np.minimum(np.searchsorted(ordered, ids), b.n - 1)
        return np.where(ordered[pos] == ids, order[pos], -1)
    # -- one iteration ---------------------------------------------------------------------
    def iterate(self) -> None:
        """One local GBP iteration; mirrored markers' v2f messages only come from the network.
        ``last_move``: the largest step of a pose in it, in its belief's standard deviations."""
        self._flush()
        st = self.graph.stores["T_WB"]
        before = st.values[: st.n].copy() if self.config.converge_tol > 0 else None
        self.team.iterate(1, mask=self._mask)
        self._stats.iterations += 1
        if before is not None and len(before) == st.n:
            self.last_move = float(np.sqrt(self.team.largest_move(before)))

    def step_finished(self, iterations: int) -> bool:
        """Whether the current step has had its ``iterations``: at least ``iters_per_step``, then until
        an iteration moves no pose by ``converge_tol`` of its standard deviation, at most
        ``max_iters_per_step`` in all (as :meth:`~swarmcal.team.TeamGraph.iterate` in-process)."""
        c = self.config
        if iterations < c.iters_per_step:
            return False
        return iterations >= max(c.max_iters_per_step, c.iters_per_step) or self.last_move < c.converge_tol

    def _mask(self, batch, slot: int, direction: str):
        """The engine's delivery mask: no variable-to-factor message from a mirror to a crossing's factor
        (it comes from the network, :meth:`_apply_v2f`)."""
        if direction == "v2f" and (batch.name, slot) in self._crossed:
            e = batch.edges[slot]
            return ~e.store.remote[e.var[: batch.n]]
        return None

    def position(self) -> np.ndarray:
        """Current estimate of the robot's position ``(3,)`` (z = 0 in 2D)."""
        out = np.zeros(3)
        if self.steps_added:
            out[: self.team.d] = self.team.group.translation(self.team.T_WB(self.steps_added - 1)[0])
        return out

    def _messages(self, b: Boundary):
        """The messages of boundary ``b`` now: ``(edge ids (k,), peer (k,), point (k, *shape), eta (k, d),
        lam (k, d, d))`` (views of the graph's arrays where every row crosses)."""
        bt = self.graph.batches[b.batch]
        e, ids = bt.edges[b.slot], bt.tag[: bt.n]
        x = e.v2f_x[: bt.n]
        eta, lam = (e.f2v_eta[: bt.n], e.f2v_lam[: bt.n]) if b.kind == MessageKind.F2V else \
            (e.v2f_eta[: bt.n], e.v2f_lam[: bt.n])
        if b.kind == MessageKind.F2V:   # the rows on mirrors (a range between two tags of mine does not cross)
            rows = e.store.remote[e.var[: bt.n]]
            if not rows.all():
                ids, x, eta, lam = ids[rows], x[rows], eta[rows], lam[rows]
        return ids, edge_fields(ids)[b.peer], x, eta, lam

    def outgoing(self, stamp: int) -> list[tuple[str, bytes]]:
        """The boundary messages of this iteration: ``(receiver, payload)`` per neighbour and kind, one
        section per variable kind (the records of every :class:`Boundary` of that kind and direction).

        With ``wire.threshold > 0`` a record goes out only if its message changed by more than the
        threshold since it was last sent (:class:`Sent`), or was last sent ``wire.refresh``
        iterations ago; a neighbour with nothing to send gets no batch. Blocked peers are the
        caller's to skip (what they missed goes out again within ``wire.refresh`` iterations, or at
        once after :meth:`resend`).
        The choice is made once per iteration: calling again before the next :meth:`iterate` gives
        the same records (with the new ``stamp``)."""
        self._flush()
        wire = self.wire
        if self._out is None or self._out[0] != self._stats.iterations:
            sections: dict[tuple[MessageKind, int], dict[VarKind, list[np.ndarray]]] = {}
            for b, sent in zip(self.boundary, self.sent):
                ids, peer, x, eta, lam = self._messages(b)
                go, chol = sent.select(ids, x, eta, lam, self._stats.iterations, wire)
                order = np.argsort(peer[go], kind="stable")
                idx = np.flatnonzero(go)[order]
                if not len(idx):
                    continue
                rec = pack_records(b.vk, ids[idx], x[idx], eta[idx], lam[idx], wire.encoding,
                                   None if chol is None else chol[idx])
                p = peer[idx]
                cuts = np.flatnonzero(p[1:] != p[:-1]) + 1
                for lo, hi in zip(np.r_[0, cuts], np.r_[cuts, len(p)]):
                    sections.setdefault((b.kind, int(p[lo])), {}).setdefault(b.vk, []).append(rec[lo:hi])
            chosen = [(kind, self.robots[p], batch_body([(vk, recs[0] if len(recs) == 1 else np.concatenate(recs))
                                                         for vk, recs in sorted(by_kind.items())], wire.compressed))
                      for (kind, p), by_kind in sorted(sections.items())]
            self._out = (self._stats.iterations, chosen)
        rest = header_rest(stamp, self.position(), wire.encoding, wire.compressed)
        prefix = self._prefix
        for kind, peer, _ in self._out[1]:
            if (kind, peer) not in prefix:
                prefix[(kind, peer)] = header_prefix(kind, self.id, peer)
        return [(peer, prefix[(kind, peer)] + rest + body) for kind, peer, body in self._out[1]]

    #: received batches waiting to be applied at most (more are applied at once)
    MAX_PENDING = 256

    @property
    def stats(self) -> NodeStats:
        """The node's counters (batches received and not applied yet are applied first)."""
        if self._pending:
            self._flush()
        return self._stats

    @stats.setter
    def stats(self, value: NodeStats) -> None:
        self._stats = value

    def receive(self, sender: str, payload: bytes) -> None:
        """Take one batch: its header is validated now (anything wrong is dropped and counted, never
        raised), its records are checked and applied with the other batches received before the next
        :meth:`iterate` or :meth:`outgoing`, all at once (:meth:`receive_many`), or when :attr:`stats`
        is read."""
        st = self._stats
        st.batches_received += 1
        st.bytes_received += len(payload)
        if sender in self.blocked or (self.drop_probability > 0 and self.rng.random() < self.drop_probability):
            st.injected_drops += 1
            return
        if sender not in self.roster:
            st.unknown_senders += 1
            return
        try:
            batch = parse_batch(payload, expected_receiver=self.id)
        except InvalidMessage as exc:
            st.invalid_batches += 1
            st.count(str(exc).split(":")[0][:60])
            return
        if batch.sender != sender:
            st.forged_senders += 1
            return
        key = (sender, int(batch.kind))
        if batch.iteration <= self.last_stamp.get(key, -1) or \
                abs(batch.iteration - time.time_ns()) > MAX_CLOCK_SKEW_NS:
            st.stale_batches += 1
            return
        self.last_stamp[key] = batch.iteration
        if isinstance(batch, PaceBatch):
            i = self.robots.index(sender)
            self.peer_pace[i] = max(self.peer_pace[i], batch.steps)
            return
        if isinstance(batch, PamBatch):   # the covariance phase's, kept for it (:meth:`take_pam`)
            if self.config.covariance == "pam" and len(self._pam_early) < MAX_PAM_WAITING:
                st.pam_batches += 1
                self._pam_early.append(batch)
            else:
                st.count("covariance-phase batch not wanted")
            return
        self._pending.append(batch)
        if len(self._pending) >= self.MAX_PENDING:
            self._flush()

    def pace(self, steps: int, peers: Collection[str], stamp: int) -> list[tuple[str, bytes]]:
        """Pace batches to ``peers``: this robot has finished iterating ``steps`` steps."""
        return [(p, encode_pace(self.id, p, stamp, self.position(), steps)) for p in sorted(peers)]

    def behind(self, steps: int, peers: Collection[str]) -> set[str]:
        """The ``peers`` that have not said they finished iterating ``steps`` steps."""
        return {p for p in peers if self.peer_pace[self.robots.index(p)] < steps}

    def take_pam(self) -> list[PamBatch]:
        """The covariance-phase batches received since the last call, in arrival order."""
        out, self._pam_early = self._pam_early, []
        return out

    def defer_pam(self, batches: list[PamBatch]) -> None:
        """Batches a phase took that are of another (a member's next step's phase that began first): the
        next phase takes them (:meth:`take_deferred`); the newest :data:`MAX_PAM_WAITING` are kept."""
        self._pam_later = (self._pam_later + batches)[-MAX_PAM_WAITING:]

    def take_deferred(self) -> list[PamBatch]:
        out, self._pam_later = self._pam_later, []
        return out

    def ahead(self) -> set[str]:
        """The peers whose messages show a step after the one this robot ends now: they are past its lane
        phase (it ran without this robot, or they are done), so they are not waited for there. (That a peer
        is behind its messages cannot show: a robot that sees no other sends none.)"""
        return {self.robots[m] for m in np.flatnonzero(self.peer_step >= self.steps_added)}

    def lane_phase(self, members: Collection[str], timeout: float | None = None) -> PamPhase:
        """The window lanes' phase of this step (:class:`~swarmcal.deploy.pam.PamPhase` with :attr:`lanes`),
        its members this robot and ``members``: run it (poll it with the node's batches) before the step is
        done (:meth:`step_done`), which records its covariances and whose next marginalisation carries its
        lanes."""
        if self.lanes is None:
            raise ValueError("no window lanes: they run with covariance 'pam' in a window that carries them")
        return PamPhase(self, members, timeout=DEFAULT_TIMEOUT_S if timeout is None else timeout, lanes=self.lanes,
                        label="step")

    def receive_many(self, batches: list[tuple[str, bytes]]) -> None:
        """:meth:`receive` each ``(sender, payload)``, in order, and apply them."""
        for sender, payload in batches:
            self.receive(sender, payload)
        self._flush()

    def _flush(self) -> None:
        """Check the records of the batches taken since the last flush and apply them, vectorised over all
        of them (the communication model as in-process: a batch from out of range is dropped, each record
        lost with ``comm_failure``), each to its crossing (the edge id's channel)."""
        accepted, self._pending = self._pending, []
        if not accepted:
            return
        st = self._stats
        kinds = sorted({b.vk for b in self.boundary})
        # records of a variable kind this team has no edges of (an SE(3) team sent R^2 points, say)
        st.invalid_records += sum(len(a) for b in accepted for k, a in b.raw.items() if k not in kinds)
        groups, reasons = [], {}   # per variable kind: (kind, of, edge, point, eta, lam)
        for vk in kinds:
            parts = []
            for enc in {b.encoding for b in accepted}:
                which = [i for i, b in enumerate(accepted) if b.encoding == enc and len(b.raw.get(vk, ()))]
                if not which:
                    continue
                raw = accepted[which[0]].raw[vk] if len(which) == 1 else np.frombuffer(
                    b"".join([accepted[i].raw[vk].tobytes() for i in which]), dtype=accepted[which[0]].raw[vk].dtype)
                ok, point, eta, lam = unpack_records(vk, enc, raw, None, reasons)
                of = np.repeat(which, [len(accepted[i].raw[vk]) for i in which])
                parts.append((of, raw["edge"], point, eta, lam) if ok.all() else
                             (of[ok], raw["edge"][ok], point[ok], eta[ok], lam[ok]))
            if parts:
                arrays = parts[0] if len(parts) == 1 else tuple(np.concatenate(a) for a in zip(*parts))
                if len(parts) > 1:
                    order = np.argsort(arrays[0], kind="stable")   # arrival order
                    arrays = tuple(a[order] for a in arrays)
                groups.append((vk, *arrays))
        st.invalid_records += sum(reasons.values())
        if not groups:
            return
        B, comm = len(accepted), self.comm
        if np.isfinite(comm.radius) or comm.failure > 0:
            comm.positions = np.vstack([np.array([b.position for b in accepted]), self.position()])
            near = comm.in_range(np.arange(B), np.full(B, B))
            st.out_of_range_batches += _count(~near)
            of = np.concatenate([g[1] for g in groups])
            keep = near[of]
            arrived = comm.arrives(of[keep], np.full(_count(keep), B))
            st.comm_failures += _count(~arrived)
            keep[keep] = arrived
            cuts = np.cumsum([len(g[1]) for g in groups])[:-1]
            groups = [(g[0], *(a[k] for a in g[1:])) for g, k in zip(groups, np.split(keep, cuts))]
        senders = np.array([self.robots.index(b.sender) for b in accepted])
        kinds_of = np.array([int(b.kind) for b in accepted])
        repeated = len({(b.sender, b.kind) for b in accepted}) < B
        crossings = self.team.crossings
        for vk, of, edge, point, eta, lam in groups:
            sender, kind, f = senders[of], kinds_of[of], edge_fields(edge)
            np.maximum.at(self.peer_step, sender, f["t"])
            for k, mine, theirs in ((MessageKind.F2V, "target", "observer"), (MessageKind.V2F, "observer", "target")):
                sel = np.flatnonzero(kind == k)
                if not len(sel):
                    continue
                if repeated:   # a sender's two batches of one kind: the later message of an edge stands
                    sel = sel[_last_of_each(edge[sel])]
                ok = (f[mine][sel] == self.i) & (f[theirs][sel] == sender[sel])
                channel = f["channel"][sel]
                fits = self._channel_kind[channel] == int(vk)
                st.invalid_records += _count(~fits)   # no crossing of this team, or not of its variables
                for c in np.unique(channel[fits]):
                    on = sel[channel == c]
                    apply = self._apply_f2v if k == MessageKind.F2V else self._apply_v2f
                    apply(crossings[c], edge[on], {n: a[on] for n, a in f.items()}, point[on], eta[on], lam[on],
                          ok[channel == c])

    def _apply_f2v(self, crossing, edge: np.ndarray, f: dict[str, np.ndarray], point: np.ndarray, eta: np.ndarray,
                   lam: np.ndarray, ok: np.ndarray) -> None:
        """Peers' factor messages to my variables of ``crossing``: create the remote factor on first sight."""
        t = f["t"]
        early = ok & (t >= self.steps_added)
        late = ok & (t < self.team.oldest)
        self._stats.early_records += _count(early)
        self._stats.late_records += _count(late)
        bad = ~ok
        ok &= ~early & ~late
        var = self.team.variables_of(crossing.store, self.i, t, f["target_tag"])
        bad |= ok & (var < 0)   # (a tag I do not have)
        ok &= ~bad
        self._stats.invalid_records += _count(bad)
        idx = self._rows(crossing.remote, edge)
        new = ok & (idx < 0)
        if new.any():
            idx[new] = self.graph.add_factors(crossing.remote, [var[new]], None, np.zeros((_count(new), 0)),
                                              f["observer"][new], edge[new])
        e = self.graph.batches[crossing.remote].edges[0]
        k = idx[ok]
        d = e.store.group.minus(e.store.values[e.var[k]], point[ok])   # re-express at my current point
        e.f2v_eta[k] = eta[ok] - np.einsum("kij,kj->ki", lam[ok], d)
        e.f2v_lam[k] = lam[ok]
        self._stats.records_applied += _count(ok)

    def _apply_v2f(self, crossing, edge: np.ndarray, f: dict[str, np.ndarray], point: np.ndarray, eta: np.ndarray,
                   lam: np.ndarray, ok: np.ndarray) -> None:
        """Targets' variable messages to my factors of ``crossing``: adopt their points in my mirrors."""
        idx = self._rows(crossing.batch, edge)
        e = self.graph.batches[crossing.batch].edges[crossing.slot]
        self._stats.late_records += _count(ok & (idx < 0))   # a step that left my window
        mirror = ok & (idx >= 0)
        mirror[mirror] = e.store.remote[e.var[idx[mirror]]]
        self._stats.invalid_records += _count(~ok | (ok & (idx >= 0) & ~mirror))
        k = idx[mirror]
        e.v2f_x[k] = point[mirror]
        e.v2f_eta[k] = eta[mirror]
        e.v2f_lam[k] = lam[mirror]
        e.store.values[e.var[k]] = point[mirror]
        self._stats.records_applied += _count(mirror)
    # -- results ---------------------------------------------------------------------------
    def result(self) -> Run:
        """The outputs so far (:class:`~swarmcal.team.Run`)."""
        return self.recorder.result()

    def estimate(self, output: str | None = None) -> Estimate:
        """This robot's rows of an estimate of a dataset's team (``output``: default the configured
        one); steps not reached yet by dead reckoning."""
        ds, i = self.ds, self.i
        run = self.recorder.result()
        poses, cov = run.poses(output or self.config.output)[0], run.covariance(output or self.config.output)[0]
        done = self.steps_added
        if not done:
            poses[0] = ds.prior[i]
            done = 1
        for t in range(done, ds.steps + 1):
            poses[t] = SE3.compose(poses[t - 1], ds.odometry[i, t - 1])
        T_BS, t_BM = self.team.calibration()
        est = Estimate(robots=[self.id], poses=poses[None], T_BS=T_BS, t_BM=t_BM, tags=self.team.local_tags())
        if self.steps_added == ds.steps + 1:
            pam = None if self.pam is None else self.pam.marginals
            self.covariance_cost = team_covariance(est, self.team, cov[None], self.covariance if pam is None else "pam",
                                                   self.config.seed, output or self.config.output, pam)
            if self.pam is not None:
                self.covariance_cost["phase"] = self.pam.report()
        return est

    def resend(self, peers: Collection[str]) -> None:
        """Forget what was sent to ``peers`` (robots that left and came back, maybe restarted from an
        older state): the next :meth:`outgoing` sends them every record, not only the changed ones."""
        gone = [self.robots.index(p) for p in peers if p in self.robots]
        for b, sent in zip(self.boundary, self.sent):
            keep = ~np.isin(edge_fields(sent.ids)[b.peer], gone)
            sent.ids, sent.mean, sent.lam, sent.at = sent.ids[keep], sent.mean[keep], sent.lam[keep], sent.at[keep]
        self._out = None

    # -- crash-safe state (:mod:`swarmcal.deploy.state`) -------------------------------------
    def state(self) -> tuple[dict[str, np.ndarray], dict]:
        """``(arrays, meta)``: everything needed to resume this node (:func:`state_file.write_state`):
        its graph, its team's tables, window and conditionals, its recorded outputs."""
        arrays, graph_meta = state_file.graph_arrays(self.graph)
        team_arrays, team_meta = self.team.state()
        arrays |= {f"team/{k}": v for k, v in team_arrays.items()}
        arrays |= {f"recorder/{k}": v for k, v in self.recorder.state().items()}
        for i, sent in enumerate(self.sent):
            arrays |= sent.state(f"send/{i}")
        meta = {"robot": self.id, "source": self.fingerprint(), "graph": graph_meta, "team": team_meta,
                "stats": self.stats.__dict__, "last_stamp": [[s, k, v] for (s, k), v in self.last_stamp.items()],
                "rng": self.rng.bit_generator.state, "comm_rng": self.comm.rng.bit_generator.state}
        if self.lanes is not None:   # the window lanes: their draws' stream, the last phase's lane steps
            meta["lanes"] = {"rng": self.lanes.rng.bit_generator.state, "steps": sorted(self.lanes.steps or {})}
            arrays |= {f"lanes/{name}": a for name, a in (self.lanes.steps or {}).items()}
        return arrays, meta

    def fingerprint(self) -> str:
        """SHA-256 of what this robot reads (its log and the team), so a state is never resumed on another;
        taken once (every state save names it)."""
        if self._fingerprint is None:
            self._fingerprint = (state_file.dataset_fingerprint(self.ds, self.i) if self.ds is not None
                                 else self.team.fingerprint())
        return self._fingerprint

    def restore(self, arrays: dict[str, np.ndarray], meta: dict, source: str = "state") -> None:
        """Resume from :meth:`state`'s output, all or nothing: :class:`state_file.StateError` if it
        does not fit this node (another robot or log, inconsistent tables), and then nothing changed."""
        def bad(why: str) -> state_file.StateError:
            return state_file.StateError(f"{source}: {why}; the state is refused")

        if meta.get("robot") != self.id or meta.get("source") != self.fingerprint():
            raise bad(f"written by robot {str(meta.get('robot'))[:40]!r} for another dataset or robot, "
                      f"not {self.id!r} on this one")
        plan = state_file.load_graph(self.graph, arrays, meta.get("graph", {}), source)
        sizes = {**meta["graph"]["stores"], **meta["graph"]["batches"]}
        plan += self.team.load_state({k[5:]: v for k, v in arrays.items() if k.startswith("team/")},
                                     meta.get("team"), sizes, self.steps, bad)
        plan += self.recorder.load_state({k[9:]: v for k, v in arrays.items() if k.startswith("recorder/")}, bad)
        for i, sent in enumerate(self.sent):
            plan += sent.load_state(arrays, f"send/{i}", bad)
        plan += [(self, "_out", None), (self, "_pending", []), (self, "_pam_early", []), (self, "_pam_later", []),
                 (self, "pam", None)]
        try:
            stats = NodeStats(**meta["stats"])
            if not all(type(v) is int for k, v in stats.__dict__.items() if k != "reasons") or \
                    not all(isinstance(k, str) and type(v) is int for k, v in stats.reasons.items()):
                raise TypeError("counters")
            stamps = {(str(s), int(k)): int(v) for s, k, v in meta["last_stamp"]}
            rngs = [np.random.Generator(type(g.bit_generator)()) for g in (self.rng, self.comm.rng)]
            for g, key in zip(rngs, ("rng", "comm_rng")):
                g.bit_generator.state = meta[key]
        except (KeyError, TypeError, ValueError, OverflowError, AttributeError) as exc:
            raise bad(f"counters, stamps or random state unreadable ({exc.__class__.__name__})") from None
        plan += [(self, "stats", stats), (self, "last_stamp", stamps), (self, "rng", rngs[0]),
                 (self.comm, "rng", rngs[1])]
        if self.lanes is not None:
            plan += self._load_lanes(arrays, meta.get("lanes"), sizes, bad)
        state_file.apply(plan)

    def _load_lanes(self, arrays: dict[str, np.ndarray], meta, sizes: dict[str, int], bad) -> list:
        """The window lanes' part of :meth:`restore` (a state without it: fresh lanes, none carried)."""
        lanes = self.lanes
        if meta is None:
            return [(lanes, "steps", None), (lanes, "result", None)]
        try:
            rng = np.random.Generator(type(lanes.rng.bit_generator)())
            rng.bit_generator.state = meta["rng"]
            names = [str(n) for n in meta["steps"]]
        except (KeyError, TypeError, ValueError, OverflowError, AttributeError):
            raise bad("the window lanes' random state is unreadable") from None
        steps = {}
        for name in names:   # (a store's variables, or a remote batch's messages: observed_by)
            a, g = arrays.get(f"lanes/{name}"), self.graph
            dim = g.stores[name].dim if name in g.stores else (
                g.batches[name].edges[0].store.dim if name in g.batches and g.batches[name].remote else None)
            if dim is None or a is None or a.ndim != 3 or not a.shape[0] <= sizes[name] \
                    or a.shape[1:] != (dim, lanes.samples) or not np.isfinite(a).all():
                raise bad(f"the window lanes' steps of {name[:40]!r} are missing, misshapen or not finite")
            steps[name] = a.copy()
        return [(lanes, "rng", rng), (lanes, "steps", steps if names else None), (lanes, "result", None)]


class FinalPhase:
    """A node's final iterations after its replay, the distributed ``SolverConfig.final_iters``: its
    own iterations in blocks of :data:`~swarmcal.team.solve.FINAL_BLOCK`, :class:`~swarmcal.team.solve.BlockTest`
    on its own poses with ``config.final_tol``, at most ``config.final_iters`` iterations. In-process the
    test runs once the whole team's graph is there; a node's graph still grows after its replay while a
    peer replays (a robot restarted late, say): the remote factors on its markers and the first messages
    from its targets. Such news at a block's end starts the test again from there (``restarts``).
    The node keeps iterating after the phase (its peers may still be converging); :meth:`finished` only
    says when it is done. ``stopped``: why ("converged", "still", "final_iters"), None while it goes on."""

    def __init__(self, node: RobotNode) -> None:
        self.node, self.most = node, node.config.final_iters
        self.start = node.stats.iterations
        self.test = BlockTest(node.team, node.config.final_tol)
        self.heard, self.restarts = self._heard(), 0
        self.stopped: str | None = None if self.most else "final_iters"
        self._ran, self._next = 0, FINAL_BLOCK

    def _heard(self) -> tuple[int, int]:
        """``(remote factors on my variables, my crossing factors that have had their target's message)``:
        both only grow, while a peer adds the steps we share."""
        g, heard = self.node.graph, [0, 0]
        for b in self.node.boundary:
            bt = g.batches[b.batch]
            if b.kind == MessageKind.V2F:
                heard[0] += bt.n
            else:
                heard[1] += int(np.count_nonzero(bt.edges[b.slot].v2f_lam[: bt.n].any(axis=(1, 2))))
        return heard[0], heard[1]

    @property
    def iterations(self) -> int:
        """The node's iterations in the phase (since it began, until it stopped)."""
        return self._ran if self.stopped is not None else self.node.stats.iterations - self.start

    def finished(self) -> bool:
        """Whether the phase is over (tests the block that has just ended, if one has)."""
        if self.stopped is None:
            n = self.iterations
            if n >= min(self.most, self._next):
                self._next = n + FINAL_BLOCK
                heard = self._heard()
                if heard != self.heard:   # the graph grew: test it from here
                    self.heard, self.restarts = heard, self.restarts + 1
                    self.test = BlockTest(self.node.team, self.node.config.final_tol)
                else:
                    self.stopped = self.test.block_done()
            if self.stopped is None and n >= self.most:
                self.stopped = "final_iters"
            self._ran = n
        return self.stopped is not None

    def report(self) -> dict:
        """For ``stats.json``: the phase's iterations, why it stopped, the restarts of its test and the
        moves (standard deviations) of the blocks since the last one."""
        return {"iterations": self.iterations, "stopped": self.stopped, "most": self.most,
                "tol": self.node.config.final_tol, "restarts": self.restarts,
                "block_moves": [float(f"{m:.4g}") for m in self.test.moves]}


def four_variable_bytes(node: RobotNode, stamp: int = 0) -> int:
    """Bytes per iteration this node would send with the four-variable factor (Fig. 4 left).

    There an inter-robot factor needs the target's ``T_WB(t)`` (SE(3)) and ``t_BM`` (R^3)
    messages instead of one ``t_WM(t)`` message: encoded with the same schema, same edges.
    """
    total = 0
    pos = node.position()
    for batch in ("range_bearing", "observed_by"):
        b = node.graph.batches[batch]
        _, obs, tgt = split_edge_id(b.tag[: b.n])
        for p in np.unique(np.concatenate([obs, tgt])):
            k = int(((obs == p) | (tgt == p)).sum()) if p != node.i else 0
            if not k:
                continue
            se3 = EdgeRecords(VarKind.SE3, np.arange(k, dtype=np.uint64), np.broadcast_to(np.eye(4), (k, 4, 4)),
                              np.zeros((k, 6)), np.zeros((k, 6, 6)))
            r3 = EdgeRecords(VarKind.R3, np.arange(k, dtype=np.uint64), np.zeros((k, 3)), np.zeros((k, 3)),
                             np.zeros((k, 3, 3)))
            total += len(encode_batch(MessageKind.F2V, node.id, node.robots[p], stamp, pos,
                                      [se3, r3]))
    return total


class InProcessTeam:
    """All robots of a dataset as :class:`RobotNode` s exchanging bytes over an in-process network.

    Lock-step: after each step every node iterates, then every node's outgoing batches
    are delivered before the next iteration. ``wire``: how every node sends (:class:`WireConfig`).
    """

    def __init__(self, dataset: Dataset, config: SolverConfig | None = None, drop_probability: float = 0.0,
                 wire: WireConfig | None = None) -> None:
        self.network = InProcessNetwork(drop_probability=drop_probability, seed=(config or SolverConfig()).seed)
        self.nodes = [RobotNode(dataset, r, config, wire=wire) for r in dataset.robots]
        self.links: list[Transport] = [self.network.endpoint(r) for r in dataset.robots]
        self.ds = dataset

    def iterate(self, k: int = 1) -> None:
        for _ in range(k):
            for node, link in zip(self.nodes, self.links):
                node.receive_many(link.receive())
                node.iterate()
            stamp = time.time_ns()
            for node, link in zip(self.nodes, self.links):
                for receiver, payload in node.outgoing(stamp):
                    link.send(receiver, payload)

    def run(self, settle: int = 0, final: bool = False) -> Estimate:
        """Incremental solve of the whole log, then with ``final`` every node's :class:`FinalPhase`
        (all iterate until the last is done: :attr:`finals`), then ``settle`` more iterations; the
        team's estimate."""
        k = self.nodes[0].config.iters_per_step
        self.lane_phases: list[list[PamPhase]] = []   # per step, with window lanes
        for t in range(self.ds.steps + 1):
            for node in self.nodes:
                node.add_step(t)
            self.iterate(k)
            if self.nodes[0].lanes is not None:
                ids = [n.id for n in self.nodes]
                self.lane_phases.append(self._drive([(n.lane_phase(ids), n, link)
                                                     for n, link in zip(self.nodes, self.links)]))
            for node in self.nodes:
                node.step_done(t, k)
        self.finals = [FinalPhase(node) for node in self.nodes] if final else []
        while not all([f.finished() for f in self.finals]):
            self.iterate()
        self.iterate(settle)
        return gather([n.estimate() for n in self.nodes], self.ds)

    def forget_phases(self) -> None:
        """Forget an earlier covariance phase: the batches still on the network, the nodes' phases."""
        for node, link in zip(self.nodes, self.links):
            link.receive()
            node.take_pam()
            node.take_deferred()
            node.pam = None

    def covariance_phase(self, timeout: float | None = None, silent: Collection[str] = (),
                         encoding: Encoding | None = None, absent: Collection[str] = ()) -> list:
        """Every node's covariance phase (:class:`~swarmcal.deploy.pam.PamPhase`, the robots not ``absent`` its
        members) over the in-process network, until each has its covariances or gave up; the robots in
        ``silent`` never take part (crashed peers: the others give up after ``timeout`` s), those ``absent``
        neither (gone for good: the members summarise them by their last messages); ``encoding``: of the
        values (default each node's wire encoding). Their estimates then carry them."""
        unknown = sorted(set(absent) - {n.id for n in self.nodes})
        if unknown:
            raise ValueError(f"absent robots {', '.join(unknown)} are not on the team")
        members = [n.id for n in self.nodes if n.id not in absent]
        active = [(n, link) for n, link in zip(self.nodes, self.links) if n.id not in silent and n.id not in absent]
        for node, _ in active:
            node.pam = PamPhase(node, members, timeout=DEFAULT_TIMEOUT_S if timeout is None else timeout,
                                encoding=encoding, lanes=node.lanes)
        return self._drive([(node.pam, node, link) for node, link in active])

    @staticmethod
    def _drive(phases: list[tuple[PamPhase, RobotNode, Transport]]) -> list[PamPhase]:
        """Poll the phases ``(phase, its node, its link)`` over the network until each has finished."""
        while True:
            for phase, node, link in phases:
                node.receive_many(link.receive())
                for receiver, payload in phase.poll():
                    link.send(receiver, payload)
            if all(phase.finished for phase, _, _ in phases):
                return [phase for phase, _, _ in phases]


def gather(parts: list[Estimate], dataset: Dataset) -> Estimate:
    """One estimate of the whole team from per-robot estimates (in the dataset's robot order), full
    covariances (covariance.csv) included where every robot has them."""
    by_id = {p.robots[0]: p for p in parts}
    missing = [r for r in dataset.robots if r not in by_id]
    if missing:
        raise ValueError(f"no estimate from robot(s) {', '.join(missing)}")
    ps = [by_id[r] for r in dataset.robots]

    def cat(name):
        vals = [getattr(p, name) for p in ps]
        return None if any(v is None for v in vals) else np.concatenate(vals)

    tags = None   # the robots' tags back in the dataset's order
    if dataset.tags is not None and all(p.tags is not None for p in ps):
        tags = np.empty((len(dataset.tags.ids), 4))
        for i, p in enumerate(ps):
            tags[dataset.tags.robot == i] = p.tags
    return Estimate(robots=list(dataset.robots), poses=cat("poses"), T_BS=cat("T_BS"), t_BM=cat("t_BM"), tags=tags,
                    pose_sigma=cat("pose_sigma"), bs_sigma=cat("bs_sigma"), bm_sigma=cat("bm_sigma"),
                    pose_cov=cat("pose_cov"), bs_cov=cat("bs_cov"), bm_cov=cat("bm_cov"))
