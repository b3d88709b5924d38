"""The robots' covariance phase: Perturb-and-MAP over the links (docs/deployment.md, "Covariances over the links").

After its final phase a robot linearises its own factors at the converged point, with its own
perturbation draws (:class:`~swarmcal.marginals.OwnerDraws`: seeded by the team's seed and its roster
index, so they are the ones :func:`~swarmcal.marginals.perturb_and_map` draws for it in-process with
``draws="owner"``), and the robots of the phase run the preconditioned conjugate gradients of
:func:`~swarmcal.marginals.perturb_and_map` together, each on its own rows (a
:class:`~swarmcal.marginals.PamOwner`, the same object the in-process loop drives):

* **setup** (round 0): an observer sends each target, for every range-bearing edge ``(t, observer,
  target)`` between them, what its factor adds to the target's rows of ``H``: the diagonal block on the
  target's ``t_WM(t)``, the coupling to its own ``T_WS(t)`` and the right-hand sides. Every member sends
  every other one a setup batch (empty where they share no edge), so each knows its neighbours.
* **every CG iteration** ``k = 1, 2, ...``, two rounds: every member publishes its partial ``p^T H p``
  per lane to every other member and sums all of them, in roster order (so every robot has the same bits
  and takes the same decisions), and steps; then it publishes its partial new ``r^T z`` the same way,
  and sends its neighbours the new preconditioned residual ``z`` on their shared edges (an observer its
  ``T_WS(t)``, a target its ``t_WM(t)``). With the sum each robot forms its neighbours' next search
  direction ``p = z + beta p`` on those edges itself, bit for bit as they do, so the directions need no
  round of their own. The values go in the node's wire floats (float32 by default: each robot holds
  the ``z`` it shares at that precision itself); setups and sums are float64. It stops when every lane
  has converged or after ``iterations``.

Synchronous rounds with a timeout: a robot that waits ``timeout`` s for a member's batch (a crash, a
partition), sees a member's liveliness token go, gets a batch that does not fit (another phase, other
members, unknown edges) or is told by a member that it gave up, gives up itself: it tells the members
(an abort), and its estimate keeps the "local" covariances, with the reason in ``stats.json``. Nothing
of a phase touches the graph: a phase that gives up leaves the robot as it was. When it gave up because
a member left, the robot runs the phase again (:meth:`PamPhase.regroup`, a new session) with the robots
still alive, the departed one summarised by its last messages, as a robot gone before the phase is.
"""

from __future__ import annotations

import time
import zlib
from collections.abc import Collection

import numpy as np
import scipy.sparse as sp

from swarmcal.deploy.messages import Encoding, MessageKind, PamBatch, PamSum, encode_pam, pam_dtype
from swarmcal.gbp import message_lanes
from swarmcal.marginals import (Marginals, OwnerDraws, PamOwner, WindowLanes, _add_priors, _Blocks, _diagonal_columns,
                                _jittered, _total, lane_covariance, local_marginals, local_system)
from swarmcal.team import split_edge_id

_KIND_NAME = {MessageKind.PAM_SETUP: "setup", MessageKind.PAM_VALUES: "values", MessageKind.PAM_SUMS: "sums"}

#: Seconds a robot waits for a member's batch before it gives the phase up.
DEFAULT_TIMEOUT_S = 30.0
#: Steps either side of its own in which a step's lane phase recognises a member's phase (:meth:`PamPhase._out_of_step`).
STEP_SEARCH = 64
#: Seconds a step's lane phase waits for a member to begin it before it runs again without that member.
LANE_JOIN_S = 5.0


class PamAborted(Exception):
    """The phase cannot go on; ``str()`` says why."""


class PhaseLanes(WindowLanes):
    """A robot node's window lanes (:class:`~swarmcal.marginals.WindowLanes`, its own factors' lanes drawn
    from its own stream), solved with the team by a :class:`PamPhase` with lanes, not in-process: the
    node's :class:`~swarmcal.team.solve.Recorder` takes the last phase's :attr:`result` (its covariances
    and lane steps, with the lanes of the messages its observers' factors send its markers). Without a
    result (the phase gave up, a marginalisation has moved the variables since, or the robot was just
    restored) it records the ``local`` covariances; the lane steps stay as they are: none after a phase
    that gave up (that marginalisation carries no lanes, and the next phase draws fresh ones for what has
    none), a restored robot's from its state."""

    def __init__(self, samples: int = 32, seed: int = 0) -> None:
        super().__init__(samples, seed)
        self.result: Marginals | None = None

    def solve(self, graph, stores: list[str] | None = None, iterations: int = 100, tol: float = 1e-4,
              links=None) -> Marginals:
        if self.result is None:   # (the lane steps stay: a restored robot's, or none after a phase gave up)
            return local_marginals(graph, stores, links=links)
        self.steps = self.result.steps
        return self.result

    def remap(self, remaps: dict[str, np.ndarray]) -> None:
        super().remap(remaps)
        self.result = None   # its covariances are of the variables before the marginalisation


class PamPhase:
    """One robot's share of the team's Perturb-and-MAP (see the module docstring): ``node`` a
    :class:`~swarmcal.deploy.node.RobotNode` after its final phase, ``members`` the robot ids in the
    phase (itself included; every member must name the same ones), ``samples`` lanes, at most
    ``iterations`` CG iterations to ``tol`` (as :func:`~swarmcal.marginals.perturb_and_map`); ``encoding``:
    the floats of the values it sends (default the node's wire encoding; F4 halves the phase's bytes, and
    the robot keeps its own shared values at that precision, so that its neighbours hold its bits).

    Drive it with :meth:`poll` (what to send now) while the node routes the covariance-phase batches it
    receives to it; :attr:`finished` once it has its covariances (:attr:`marginals`) or gave up
    (:attr:`fallback`, the reason)."""

    def __init__(self, node, members: Collection[str], samples: int = 32, iterations: int = 100, tol: float = 1e-4,
                 timeout: float = DEFAULT_TIMEOUT_S, encoding: Encoding | None = None, attempt: int = 0,
                 lanes: PhaseLanes | None = None, label: str = "final") -> None:
        self.lanes, self.label = lanes, label
        samples = samples if lanes is None else lanes.samples
        self.node, self.K, self.iterations, self.tol, self.timeout = node, samples, iterations, tol, timeout
        self.attempt = attempt
        self.encoding = Encoding(node.wire.encoding if encoding is None else encoding)
        unknown = sorted(set(members) - set(node.robots))
        if unknown or node.id not in members:
            raise ValueError(f"covariance phase members {sorted(members)} must include {node.id!r} and be on the "
                             f"team (unknown: {unknown})")
        self.members = tuple(sorted(node.robots.index(r) for r in set(members)))
        self.others = [m for m in self.members if m != node.i]
        def session(a: int, step: int = node.steps_added) -> int:
            kind = "" if lanes is None else f":lanes:{label}:{step}"
            return zlib.crc32(f"pam:{node.config.seed}:{samples}:{iterations}:{tol!r}:{a}{kind}".encode())

        self.session, self._next_session = session(attempt), session(attempt + 1)
        #: a step's lane phase: the sessions of the other steps' phases near it (their step), to tell a member
        #: that is in another step's phase (one restarted from an older state, say) from a late one
        self._step_of = {} if lanes is None or label != "step" else {
            session(a, t): t for t in range(max(0, node.steps_added - STEP_SEARCH), node.steps_added + STEP_SEARCH)
            for a in range(attempt + 4) if t != node.steps_added}
        #: members in another step's phase (a later one, or two or more back), from whom nothing of this one
        #: came (their step)
        self.out_of_step: dict[str, int] = {}
        self._heard: set[int] = set()
        self.early: list[PamBatch] = []   # batches of the next attempt (members that regrouped first)
        self.dims = (node.team.group.tangent_dim, node.team.d)
        self.marginals: Marginals | None = None
        self.summarised: dict | None = None   # the robots outside the phase and how many priors they gave
        self.fallback: str | None = None
        self.finished = False
        self.round, self.state = 0, "setup"
        self.inbox: dict[tuple[int, int, int, int], PamBatch] = {}
        self.outbox: list[tuple[str, bytes]] = []
        self.bytes_sent = self.batches_sent = self.refused = 0
        self.bytes_by_kind = {"setup": 0, "values": 0, "sums": 0}
        self.cpu_s, self.wall_s, self._t0 = 0.0, 0.0, time.perf_counter()
        self._stamp = 0
        self._position = node.position()
        self._news = True   # something came (or the phase began) since it last could not advance
        self._since: float | None = None
        self._begun: float | None = None   # when it was first polled
        self._joined: float | None = None   # when every member's setup was there
        self._missing: tuple[MessageKind, list[int]] = (MessageKind.PAM_SETUP, list(self.others))
        c0 = time.process_time()
        try:
            self._build()
            deferred = node.take_deferred() if self.lanes is not None else []   # a member's batches of this
            # phase that came during its last
            for batch in deferred:
                if batch.session == self.session:
                    self.take(batch)
                elif self._step_of.get(batch.session, -1) > node.steps_added:
                    node.defer_pam([batch])   # (of a later step's phase: kept for it)
                else:
                    self.refused += 1
            self._out_of_step([b for b in deferred if b.session != self.session])
        except PamAborted as exc:
            self._give_up(str(exc))
        except (ValueError, RuntimeError, np.linalg.LinAlgError) as exc:
            self._give_up(f"cannot build its system ({exc})")
        self.cpu_s += time.process_time() - c0

    # -- the robot's own share ----------------------------------------------------------------
    def _build(self) -> None:
        """Linearise its own factors at the current point with its own draws; the edges it observes; what
        the robots outside the phase said last, as priors (:meth:`_summaries`)."""
        node, K = self.node, self.K
        g = node.graph
        others = [c.batch for c in node.team.crossings if c.batch != "range_bearing" and g.batches[c.batch].n]
        if others:
            raise PamAborted(f"the phase couples range-bearing crossings only, not {', '.join(others)}")
        self.draws = OwnerDraws(node.config.seed) if self.lanes is None else self.lanes
        cols, M, G = local_system(g, True, (self.draws, K), messages=False)
        rb = g.batches["range_bearing"]
        n = rb.n
        ids = rb.tag[:n].astype(np.uint64)
        _, _, target = split_edge_id(ids)
        absent = np.setdiff1d(np.arange(len(node.robots)), self.members)
        me = np.full(n, node.i)
        ws, wm = cols.names.index(rb.edges[0].store.name), cols.names.index(rb.edges[1].store.name)
        c0, c1 = cols.col(me, ws, rb.edges[0].var[:n]), cols.col(me, wm, rb.edges[1].var[:n])
        self.cols, self.M, self.G = cols, M.tocsr(), G
        mirrors, priors = self._summaries(c1, np.isin(target, absent), absent, wm)
        remote = np.zeros(len(cols.code), dtype=bool)
        for w, name in enumerate(cols.names):
            sel = cols.which_of == w
            remote[sel] = g.stores[name].remote[cols.var_of[sel]]
        remote[np.searchsorted(cols.start[:-1], mirrors)] = False   # their mirrors are this robot's now
        self.own_cols = np.flatnonzero(np.repeat(~remote, np.diff(cols.start)))   # each key's columns in a row
        self.local = np.full(cols.total, -1)
        self.local[self.own_cols] = np.arange(len(self.own_cols))
        shared = np.flatnonzero(~np.isin(target, absent))
        order = shared[np.argsort(ids[shared])]
        self.obs_ids, self.obs_target, self.c0, self.c1 = ids[order], target[order], c0[order], c1[order]
        self.obs_rows = order
        if (self.c0 < 0).any() or (self.c1 < 0).any() or (self.local[self.c0] < 0).any():
            raise ValueError("an observed edge's pose or marker has no column")
        if len(np.unique(self.c1)) != len(order) or (self.local[self.c1] >= 0).any():
            raise ValueError("a mirrored marker is not one edge's")
        self.summarised = {"robots": [node.robots[m] for m in absent], "priors": priors}
        self.wm_name = rb.edges[1].store.name

    def _summaries(self, c1: np.ndarray, gone: np.ndarray, absent: np.ndarray, wm: int) -> tuple[np.ndarray, int]:
        """The robots outside the phase (they left for good) summarised by their last GBP messages, as priors
        ``Lambda`` with their perturbations ``L z`` (``Lambda = L L^T``, this robot's own draws): on the mirror
        of each marker of theirs it observes (``gone (n,)`` of its range-bearing edges, first columns ``c1``),
        that marker's message to its factor (the owner's belief without it); on each of its markers they
        observe, their factor's message. Adds them to ``M`` and ``G``; the mirrors' first columns, and how
        many priors."""
        g, node = self.node.graph, self.node
        rb = g.batches["range_bearing"]
        firsts = [c1[gone]]
        lams = [rb.edges[1].v2f_lam[:rb.n][gone]]
        ob = g.batches.get("observed_by")
        if ob is not None and ob.n:
            theirs = np.isin(ob.owner[:ob.n], absent)
            firsts.append(self.cols.col(np.full(int(theirs.sum()), node.i), wm, ob.edges[0].var[:ob.n][theirs]))
            lams.append(ob.edges[0].f2v_lam[:ob.n][theirs])
        c, lam = np.concatenate(firsts), np.concatenate(lams)
        keep = (c >= 0) & lam.any(axis=(1, 2))
        c, lam = c[keep], lam[keep]
        if len(c):
            priors = _Blocks(self.cols.total)
            _add_priors(priors, self.G, c, lam, self.draws, "summary", np.full(len(c), node.i))
            self.M = self.M + priors.matrix()
        mirrors = c1[gone]
        return mirrors[mirrors >= 0], len(c)

    def _blocks(self, rows: np.ndarray, cols_: np.ndarray, a: int, b: int) -> np.ndarray:
        """Blocks ``(k, a, b)`` of the robot's own share ``M`` at first rows ``rows (k,)``, first columns ``cols_ (k,)``."""
        if not len(rows):   # (scipy gives a scalar for an empty selection)
            return np.zeros((0, a, b))
        r = (rows[:, None, None] + np.arange(a)[:, None]) + np.zeros(b, dtype=np.int64)
        c = (cols_[:, None, None] + np.arange(b)) + np.zeros((a, 1), dtype=np.int64)
        return np.asarray(self.M[r.ravel(), c.ravel()]).reshape(len(rows), a, b)

    def _setups(self) -> None:
        """Round 0: every other member its setup batch (the edges it observes of that member)."""
        ds, dt = self.dims
        diag = self._blocks(self.c1, self.c1, dt, dt)
        coupling = self._blocks(self.c1, self.c0, dt, ds)
        g = self.G[self.c1[:, None] + np.arange(dt)]   # (k, dt, K)
        iu = np.triu_indices(dt)
        for m in self.others:
            sel = np.flatnonzero(self.obs_target == m)
            rec = np.empty(len(sel), pam_dtype(MessageKind.PAM_SETUP, self.dims, self.K))
            rec["edge"], rec["diag"] = self.obs_ids[sel], diag[sel][:, iu[0], iu[1]]
            rec["coupling"], rec["g"] = coupling[sel].reshape(len(sel), dt * ds), g[sel].reshape(len(sel), dt * self.K)
            self._send(MessageKind.PAM_SETUP, m, records=rec)

    def _own_rows(self, setups: dict[int, PamBatch]) -> None:
        """Its rows of ``H`` from its share and the observers' setups: columns its own, then the targets'
        markers of the edges it observes, then the observers' poses of the edges it is the target of."""
        node, ds, dt = self.node, *self.dims
        n_own = len(self.own_cols)
        recs = [(m, setups[m].records) for m in self.others if len(setups[m].records)]
        ids = np.concatenate([r["edge"] for _, r in recs]).astype(np.uint64) if recs else np.empty(0, np.uint64)
        t, obs, tgt = split_edge_id(ids)
        sender = np.concatenate([np.full(len(r), m) for m, r in recs]) if recs else np.empty(0, np.int64)
        team = node.team
        ok = (obs == sender) & (tgt == node.i) & (t >= team.oldest) & (t < team.steps_added)
        if not ok.all():
            raise PamAborted(f"a setup from {node.robots[int(sender[~ok][0])]} names edges that are not its "
                             f"observations of {node.id} in the window")
        var = team.wm[node.i, t]
        first = self.cols.col(np.full(len(t), node.i), self.cols.names.index(self.wm_name), var)
        if (first < 0).any() or (self.local[np.maximum(first, 0)] < 0).any():
            raise PamAborted("a setup names a marker this robot does not own")
        order = np.argsort(ids)
        self.tgt_ids, self.tgt_obs, self.tgt_first = ids[order], obs[order], self.local[first[order]]
        rec = np.concatenate([r for _, r in recs])[order] if recs else None
        n_a, n_b = dt * len(self.obs_ids), ds * len(self.tgt_ids)
        rows = _Blocks(n_own, n_own + n_a + n_b)
        mine = self.M[self.own_cols]
        rows.add_coo(mine[:, self.own_cols].tocoo())
        rows.add_coo(mine[:, (self.c1[:, None] + np.arange(dt)).ravel()].tocoo(), n_own)   # the targets' markers
        g = self.G[self.own_cols].copy()
        if rec is not None:
            k = len(rec)
            iu = np.triu_indices(dt)
            D = np.zeros((k, dt, dt))
            D[:, iu[0], iu[1]] = rec["diag"]
            D[:, iu[1], iu[0]] = rec["diag"]
            rows.add(self.tgt_first, self.tgt_first, D)                               # on my markers
            rows.add(self.tgt_first, n_own + n_a + ds * np.arange(k), rec["coupling"].reshape(k, dt, ds))
            np.add.at(g, self.tgt_first[:, None] + np.arange(dt), rec["g"].reshape(k, dt, self.K))
        H = rows.matrix()
        H = sp.hstack([_jittered(H[:, :n_own]), H[:, n_own:]]).tocsr()
        shared = np.concatenate([(self.local[self.c0][:, None] + np.arange(ds)).ravel(),
                                 (self.tgt_first[:, None] + np.arange(dt)).ravel()])
        self.owner = PamOwner(H, np.arange(n_own), g, self.tol, shared,
                              np.float32 if self.encoding == Encoding.F4 else np.float64)
        self._x0 = np.zeros_like(g)   # with lanes: the last phase's lane steps, the CG's start
        if self.lanes is not None:
            self._x0 = self.lanes.start(self.node.graph, self.cols)[self.own_cols]
            self._x0[shared] = self._x0[shared].astype(self.owner.shared_dtype)   # (its neighbours' bits)
        self.targets, self.observers = sorted(set(self.obs_target.tolist())), sorted(set(self.tgt_obs.tolist()))
        self.neighbours = sorted(set(self.targets) | set(self.observers))
        self.sum_order = list(self.members)

    # -- the protocol ---------------------------------------------------------------------------
    def _send(self, kind: MessageKind, m: int, which: PamSum = PamSum.RZ, side: int = 0, records=None,
              sums=None) -> None:
        self._stamp = max(time.time_ns(), self._stamp + 1)
        node = self.node
        payload = encode_pam(kind, node.id, node.robots[m], self._stamp, self._position, self.session, self.K,
                             self.round, self.members, self.dims, which, side, records, sums,
                             encoding=self.encoding)
        self.outbox.append((node.robots[m], payload))
        self.bytes_sent += len(payload)
        self.bytes_by_kind[_KIND_NAME[kind]] += len(payload)
        self.batches_sent += 1

    def _publish(self, which: PamSum, part: np.ndarray) -> None:
        self._part = part
        for m in self.others:
            self._send(MessageKind.PAM_SUMS, m, which, sums=part)

    def _values(self, p: np.ndarray | None = None, sides: tuple[int, int] = (0, 1)) -> None:
        """This round's preconditioned residual ``z`` on the shared edges, to each neighbour (with the round's
        ``r^T z`` it makes the next search direction ``p = z + beta p`` there, without a round of its own);
        or ``p`` with ``sides`` (3, 4): the CG's start."""
        ds, dt = self.dims
        p = self.owner.z if p is None else p
        pose = p[self.local[self.c0][:, None] + np.arange(ds)]        # (k, ds, K) my T_WS(t) per observed edge
        point = p[self.tgt_first[:, None] + np.arange(dt)]           # (k, dt, K) my t_WM(t) per edge observing me
        for m in self.neighbours:
            for side, ids, peer, vals in ((sides[0], self.obs_ids, self.obs_target, pose),
                                          (sides[1], self.tgt_ids, self.tgt_obs, point)):
                sel = np.flatnonzero(peer == m)
                if len(sel):
                    rec = np.empty(len(sel), pam_dtype(MessageKind.PAM_VALUES, self.dims, self.K, side, self.encoding))
                    rec["edge"], rec["values"] = ids[sel], vals[sel].reshape(len(sel), -1)
                    self._send(MessageKind.PAM_VALUES, m, side=side, records=rec)

    def take(self, batch: PamBatch) -> None:
        """A covariance-phase batch from a peer (already checked by :func:`~swarmcal.deploy.messages.parse_batch`
        and the node: roster, sender, stamp)."""
        sender = self.node.robots.index(batch.sender)
        if batch.session != self.session or batch.lanes != self.K or batch.dims != self.dims \
                or sender not in self.members:
            self.refused += 1   # another phase's, or a robot not in this one
            return
        if batch.members != self.members:
            raise PamAborted(f"{batch.sender} runs the phase with other members "
                             f"({', '.join(self.node.robots[m] for m in batch.members)})")
        if batch.kind == MessageKind.PAM_SUMS and batch.which == PamSum.ABORT:
            raise PamAborted(f"{batch.sender} gave the phase up")
        key = (int(batch.kind), batch.round, int(batch.which) * 2 + batch.side, sender)
        if key in self.inbox or batch.round < self.round:
            self.refused += 1
            return
        self.inbox[key] = batch
        self._heard.add(sender)

    def _out_of_step(self, batches: list[PamBatch]) -> None:
        """A step's lane phase: a member that begins another step's phase (its setup) and has sent nothing of
        this one is out of step: a later step's ran this step without this robot (it had not seen it yet,
        say), and one two or more steps back (restarted from an older state) would hold the team up. Give
        the phase up, naming them in :attr:`out_of_step`, so that the robots regroup without them at once.
        A member one step behind is waited for: it is ending that step and comes to this one next."""
        robots, mine = self.node.robots, self.node.steps_added
        for b in batches:
            step = self._step_of.get(b.session)
            m = robots.index(b.sender)
            if step is not None and (step > mine or step < mine - 1) and b.kind == MessageKind.PAM_SETUP \
                    and m in self.others and m not in self._heard:
                self.out_of_step[b.sender] = step
        if self.out_of_step and not self.finished:
            raise PamAborted(", ".join(f"{r} is in the lane phase of step {t - 1}" for r, t in sorted(self.out_of_step.items()))
                             + f", not {mine - 1}")

    def _have(self, kind: MessageKind, *wants: tuple[int, list[int]]) -> list[dict[int, PamBatch]] | None:
        """For each ``(which, senders)`` of ``wants`` (``which``: sum * 2 + side) the batches of this round
        of ``kind`` from every one of ``senders`` (taken out of the inbox), or None while one is missing."""
        keys = [[(int(kind), self.round, which, m) for m in senders] for which, senders in wants]
        missing = sorted({k[3] for ks in keys for k in ks if k not in self.inbox})
        if missing:
            self._missing = (kind, missing)
            return None
        return [{k[3]: self.inbox.pop(k) for k in ks} for ks in keys]

    def _sum(self, which: PamSum) -> np.ndarray | None:
        have = self._have(MessageKind.PAM_SUMS, (int(which) * 2, self.others))
        if have is None:
            return None
        got = have[0]
        total = _total([self._part if m == self.node.i else got[m].records for m in self.sum_order])
        if not np.isfinite(total).all() or (which == PamSum.RZ and (total < 0).any()):
            raise PamAborted(f"the round {self.round} sums of {which.name} are not finite (or r^T z < 0)")
        return total

    def _advance(self) -> bool:
        """One step of the protocol if what it waits for is there; whether it moved."""
        o = getattr(self, "owner", None)
        if self.state == "setup":
            self._setups()
            self.state = "setups"
        elif self.state == "setups":
            got = self._have(MessageKind.PAM_SETUP, (0, self.others))
            if got is None:
                return False
            self._own_rows(got[0])
            self._joined = time.perf_counter()
            if self.lanes is None:
                self._publish(PamSum.RZ, self.owner.partial_rz())
                self._values()
                self.state = "rz"
            else:   # warm-started: the start's boundary values, and the cold start's r^T z (the tolerance's)
                self._publish(PamSum.REF, self.owner.partial_rz())
                self._values(self._x0, (3, 4))
                self.state = "start"
        elif self.state == "start":   # the neighbours' start values (sides 4 and 3, as 1 and 0), the reference
            got = self._have(MessageKind.PAM_VALUES, (4, self.targets), (3, self.observers))
            ref = None if got is None else self._sum(PamSum.REF)
            if ref is None:
                if got is not None:
                    for side, batches in zip((4, 3), got):
                        self.inbox.update({(int(MessageKind.PAM_VALUES), self.round, side, m): b for m, b in batches.items()})
                return False
            self._reference, self._xb0 = ref, np.concatenate([self._boundary(got[0], 4, self.obs_ids, self.obs_target),
                                                              self._boundary(got[1], 3, self.tgt_ids, self.tgt_obs)])
            o.warm(np.concatenate([self._x0, self._xb0]))
            self._publish(PamSum.RZ, o.partial_rz())
            self._values()
            self.state = "rz"
        elif self.state == "rz":   # r^T z of this round from all, z's boundary values from the neighbours
            # (the targets' markers, side 1, of the edges it observes; the observers' poses, side 0, of the others)
            got = self._have(MessageKind.PAM_VALUES, (1, self.targets), (0, self.observers))
            rz = None if got is None else self._sum(PamSum.RZ)
            if rz is None:
                if got is not None:   # the values stay for the next poll
                    for side, batches in zip((1, 0), got):
                        self.inbox.update({(int(MessageKind.PAM_VALUES), self.round, side, m): b for m, b in batches.items()})
                return False
            z = np.concatenate([self._boundary(got[0], 1, self.obs_ids, self.obs_target),
                                self._boundary(got[1], 0, self.tgt_ids, self.tgt_obs)])
            if self.round == 0:
                o.begin(rz, getattr(self, "_reference", None))
                self._p = z                      # the first direction is z
            elif o.next(rz) or self.round >= self.iterations:
                if self.lanes is None:
                    self._finish()
                    return False
                self._send_lanes()
                self.state = "lanes"
                return True
            else:
                self._p = z + o.beta * self._p   # the neighbours' p, formed as they form it (the same bits)
            self.round += 1
            self._publish(PamSum.PHP, o.apply(self._p))
            self.state = "php"
        elif self.state == "php":
            pHp = self._sum(PamSum.PHP)
            if pHp is None:
                return False
            self._publish(PamSum.RZ, o.step(pHp))
            self._values()
            self.state = "rz"
        elif self.state == "lanes":   # the lanes of the observers' messages to my markers of the oldest step
            got = self._have(MessageKind.PAM_VALUES, (2, self.lane_observers))
            if got is None:
                return False
            ids = self.tgt_ids[self.tgt_leaving]
            into = self._boundary(got[0], 2, ids, self.tgt_obs[self.tgt_leaving]).reshape(len(ids), self.dims[1], self.K)
            ob = self.node.graph.batches["observed_by"]
            rows = self.node._rows("observed_by", ids)   # (-1: its first message has not come yet, so the
            has = rows >= 0                               # marginalisation takes nothing of that factor)
            self.steps["observed_by"] = np.zeros((ob.n,) + into.shape[1:])
            self.steps["observed_by"][rows[has]] = into[has]
            self._finish()
            return False
        self._since = None
        return True

    def _boundary(self, got: dict[int, PamBatch], side: int, ids: np.ndarray, peer: np.ndarray) -> np.ndarray:
        """The neighbours' values ``(k * d, K)`` for edges ``ids (k,)`` (sorted), each from the robot ``peer``."""
        d = self.dims[0] if side in (0, 3) else self.dims[1]   # (3, 4: the start's; 2: a message's lanes to a point)
        out = np.empty((len(ids), d, self.K))
        for m, b in got.items():
            sel = np.flatnonzero(peer == m)
            rec = b.records
            if len(rec) != len(sel) or not np.array_equal(np.sort(rec["edge"]), ids[sel]):
                raise PamAborted(f"{b.sender}'s values of round {self.round} are not those of our shared edges")
            out[sel] = rec["values"][np.argsort(rec["edge"])].reshape(len(sel), d, self.K)
        return out.reshape(-1, self.K)

    def _send_lanes(self) -> None:
        """With lanes, once the CG has converged: every variable's lane steps (:attr:`steps`: its own, and the
        targets' markers it mirrors from the boundary), and to each target the lanes of its factors'
        messages to the target's markers of the oldest step (the next to leave the window)."""
        g, cols, node, K = self.node.graph, self.cols, self.node, self.K
        x, xb = self._x0 + self.owner.x, self._xb0 + self.owner.xb
        self.steps = {}
        for w, name in enumerate(cols.names):
            st = g.stores[name]
            keys = np.flatnonzero((cols.which_of == w) & (self.local[cols.start[:-1]] >= 0))
            self.steps[name] = np.zeros((st.n, st.dim, K))
            self.steps[name][cols.var_of[keys]] = x[_diagonal_columns(self.local[cols.start[keys]], st.dim)]
        dt = self.dims[1]
        mirrors = cols.var_of[np.searchsorted(cols.start[:-1], self.c1)]
        self.steps[self.wm_name][mirrors] = xb[: dt * len(self.c1)].reshape(len(self.c1), dt, K)
        t, _, _ = split_edge_id(self.obs_ids)
        leaving = np.flatnonzero(t == node.team.oldest)
        msg = message_lanes(g, "range_bearing", self.obs_rows[leaving], self.steps)
        for m in sorted(set(self.obs_target[leaving].tolist())):
            sel = np.flatnonzero(self.obs_target[leaving] == m)
            rec = np.empty(len(sel), pam_dtype(MessageKind.PAM_VALUES, self.dims, K, 2, self.encoding))
            rec["edge"], rec["values"] = self.obs_ids[leaving[sel]], msg[sel].reshape(len(sel), -1)
            self._send(MessageKind.PAM_VALUES, m, side=2, records=rec)
        t, _, _ = split_edge_id(self.tgt_ids)
        self.tgt_leaving = np.flatnonzero(t == node.team.oldest)
        self.lane_observers = sorted(set(self.tgt_obs[self.tgt_leaving].tolist()))

    def _finish(self) -> None:
        """Its own variables' covariances from the solved lanes: Rao-Blackwellised (:meth:`PamOwner.finish`),
        or with lanes their plain sample covariances (:class:`~swarmcal.marginals.WindowLanes`)."""
        g, cols, node = self.node.graph, self.cols, self.node
        cov = {}
        for w, name in enumerate(cols.names):
            st = g.stores[name]
            keys = np.flatnonzero((cols.which_of == w) & (self.local[cols.start[:-1]] >= 0))
            c = np.zeros((st.n, st.dim, st.dim))
            if len(keys) and self.lanes is not None:
                c[cols.var_of[keys]] = lane_covariance(self.steps[name][cols.var_of[keys]])
            elif len(keys):
                c[cols.var_of[keys]] = self.owner.finish(self.local[cols.start[keys]], st.dim)
            if not np.isfinite(c).all() or (np.diagonal(c[cols.var_of[keys]], axis1=1, axis2=2) <= 0).any():
                raise PamAborted(f"its {name} covariances are not finite and positive")
            cov[name] = c
        self.finished = True
        self.wall_s = time.perf_counter() - self._t0
        self.marginals = Marginals(cov, np.array([node.i]), np.array([self.cpu_s]), np.array([len(self.own_cols)]),
                                   np.array([self.bytes_sent], dtype=np.int64), self.report(),
                                   None if self.lanes is None else self.steps)
        if self.lanes is not None:
            self.lanes.result = self.marginals

    def _give_up(self, why: str, tell: bool = True) -> None:
        if tell:
            for m in self.others:
                self._send(MessageKind.PAM_SUMS, m, PamSum.ABORT)
        self.fallback, self.finished = why, True
        self.wall_s = time.perf_counter() - self._t0
        if self.lanes is not None:
            self.lanes.result = self.lanes.steps = None

    def abort(self, why: str) -> None:
        """Give the phase up now (the robot is told to stop, say), telling the members."""
        if not self.finished:
            self._give_up(why)

    def regroup(self, members: Collection[str]) -> "PamPhase":
        """The next attempt after this one gave up because a member left: a phase of ``members`` (the robots
        alive now; the departed ones are summarised by their last messages, :meth:`_summaries`), with the
        batches of it that came early, from members that regrouped first."""
        nxt = PamPhase(self.node, members, self.K, self.iterations, self.tol, self.timeout, self.encoding,
                       self.attempt + 1, self.lanes, self.label)
        try:
            for batch in self.early:
                nxt.take(batch)
        except PamAborted as exc:
            nxt._give_up(str(exc))
        return nxt

    def gone(self, robots: Collection[str]) -> None:
        """Members that left (their liveliness token went): the phase cannot finish."""
        left = sorted(set(robots) & {self.node.robots[m] for m in self.others})
        if left and not self.finished:
            self._give_up(f"{', '.join(left)} left during the covariance phase")

    def poll(self, now: float | None = None) -> list[tuple[str, bytes]]:
        """Take the batches the node received, advance as far as they allow; the batches to send
        ``(receiver, payload)``. Gives up after ``timeout`` s without what it waits for."""
        now = time.monotonic() if now is None else now
        if not self.finished:
            c0 = time.process_time()
            try:
                batches = self.node.take_pam()   # those of the next attempt first: an abort ends this one
                self.early += [b for b in batches if b.session == self._next_session]
                other = [b for b in batches if b.session not in (self.session, self._next_session)]
                if self.lanes is not None:   # (a step's lane phase may begin while a member ends its last)
                    self.node.defer_pam(other)
                else:
                    self.refused += len(other)
                for batch in batches:
                    if batch.session == self.session:
                        self.take(batch)
                    self._news = True
                self._out_of_step(other)
                with np.errstate(over="ignore", invalid="ignore"):   # a sum or a covariance that is not
                    while self._news and not self.finished and self._advance():   # finite ends the phase
                        pass
                self._news = False
                if not self.finished:
                    self._since = now if self._since is None else self._since
                    self._begun = now if self._begun is None else self._begun
                    if self._step_of and self.state == "setups" and now - self._begun > LANE_JOIN_S:
                        missing = [self.node.robots[m] for m in self._missing[1]]   # not in this step: they
                        self.out_of_step.update(dict.fromkeys(missing, -1))          # may be far behind
                        raise PamAborted(f"{', '.join(missing)} did not begin this step's lane phase within "
                                         f"{LANE_JOIN_S:g} s")
                    if now - self._since > self.timeout:
                        kind, missing = self._missing
                        raise PamAborted(f"no {kind.name} batch of round {self.round} from "
                                         f"{', '.join(self.node.robots[m] for m in missing)} within {self.timeout:g} s")
            except PamAborted as exc:
                self._give_up(str(exc))
            except Exception as exc:   # noqa: BLE001 - whatever a peer sent, the robot goes on with "local"
                self._give_up(f"failed ({exc.__class__.__name__}: {exc})")
            self.cpu_s += time.process_time() - c0
        out, self.outbox = self.outbox, []
        return out

    def report(self) -> dict:
        """For ``stats.json``: how it went, its CPU and wall time (``setup_wait_s`` of it until every member's
        setup was there: the members start the phase as they finish), what it sent."""
        o = getattr(self, "owner", None)
        return {"method": "pam" if self.fallback is None and self.finished else "local",
                "lanes": None if self.lanes is None else "window", "fallback": self.fallback, "members": len(self.members), "attempt": self.attempt,
                "summarised": self.summarised, "samples": self.K,
                "iterations": self.round, "residual": None if o is None else o.residual,
                "cpu_s": round(self.cpu_s, 4), "wall_s": round(self.wall_s, 3),
                "setup_wait_s": None if self._joined is None else round(self._joined - self._t0, 3),
                "bytes_sent": self.bytes_sent, "bytes_by_kind": dict(self.bytes_by_kind),
                "batches_sent": self.batches_sent, "refused_batches": self.refused}
