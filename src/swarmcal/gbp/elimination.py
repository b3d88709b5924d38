"""The exact joint marginalisation of a sliding window: variables eliminated group by group (a group:
one robot) into one dense :class:`~swarmcal.factors.Marginal` factor each, with the conditional for
back-substitution, and the Perturb-and-MAP lanes carried through it.

A :class:`JointMarginal` says what to eliminate and keep; :meth:`swarmcal.gbp.FactorGraph.marginalise`
drives an :class:`_Elimination` over the removed factors (their joints ``d^T A d + 2 b^T d`` per group,
removed positions first, then the kept slots), which returns the :class:`Conditional` and adds the new
factors. In a removed factor the variables outside the group are summarised by their messages to it
(across a link that is down, by the last one received: :data:`Links`, :func:`links_down`);
:func:`message_lanes` is what the owner of an inter-robot factor sends so that another robot's
elimination carries the factor's lanes. The Marginal factor type is only used through the batch named
by the JointMarginal (its ``pack``): this module does not import the factor catalogue.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from typing import TYPE_CHECKING

import numpy as np

from swarmcal.gbp.linalg import _Scratch, _symmetrise
from swarmcal.gbp.storage import Edge, FactorBatch, _outgoing

if TYPE_CHECKING:
    from swarmcal.gbp.graph import FactorGraph

Links = Callable[[FactorBatch, int], "np.ndarray | None"]
"""``links(batch, slot) -> (n,) bool``: whether each factor's robots can exchange messages over the slot's
edges now (``None``: all can); :meth:`swarmcal.team.comm.CommunicationModel.links`."""


def links_down(batch: FactorBatch, links: Links | None) -> dict[int, np.ndarray]:
    """Per slot, which of ``batch``'s factors ``(n,) bool`` reach another robot across a link that is down
    (slots without any left out)."""
    out: dict[int, np.ndarray] = {}
    if links is None:
        return out
    n = batch.n
    for slot, e in enumerate(batch.edges):
        external = e.external[:n]
        if external.any():
            up = links(batch, slot)
            if up is not None and (external & ~up).any():
                out[slot] = external & ~up
    return out


@dataclass
class Conditional:
    """``d_R = offset + gain d_K``: the eliminated variables' steps ``d_R (G, D_R)`` from their values
    ``x_removed`` (per position ``(G, *param_shape)``) given the kept ones' ``d_K (G, D_K)`` from
    ``x_kept`` (per slot), to first order, with covariance ``covariance (G, D_R, D_R)`` about that
    mean: what back-substitution (smoothing) and its covariances need."""

    x_removed: list[np.ndarray]
    x_kept: list[np.ndarray]
    gain: np.ndarray
    offset: np.ndarray
    covariance: np.ndarray
    #: the offset's Perturb-and-MAP lanes ``(G, D_R, K)`` (with :attr:`JointMarginal.lanes`), else None
    offset_lanes: np.ndarray | None = None


@dataclass
class JointMarginal:
    """Eliminate variables group by group (a group: one robot) into one dense Gaussian each.

    Group ``g`` eliminates ``removed[p][1][g]`` (per position ``p``: store name, indices ``(G,)``)
    and keeps ``kept[s][g]`` (indices ``(G,)`` in the store of slot ``s`` of ``batch``, a batch of
    :class:`~swarmcal.factors.Marginal` factors owned by ``owner (G,)``). In a removed factor, the
    variables outside the group (another robot's, or kept ones outside the slots) are summarised
    by their messages to it, as in a GBP message; within the group the elimination is exact.

    ``lanes``: the Perturb-and-MAP lanes' steps ``(n, d, K)`` per store at the current values (every
    variable's: :class:`swarmcal.marginals.WindowLanes`). With them the elimination carries ``K``
    more right-hand sides: the removed factors' lane perturbations (``batch.lanes``), and for each
    summarising message its mean moved by the lane's step of its variable; a remote factor's message
    has the lanes ``lanes[batch name] (n, d, K)`` where given (its owner's :func:`message_lanes`), else
    none. The new factors' lanes and the conditional's ``offset_lanes`` are their Schur complements: the windowed estimator's own
    linear response to its measurements' noise, carried past the window.
    """

    batch: str
    removed: list[tuple[str, np.ndarray]]
    kept: list[np.ndarray]
    owner: np.ndarray
    conditional: Conditional | None = None
    lanes: dict[str, np.ndarray] | None = None
    #: which inter-robot edges can carry messages now (``links(batch, slot) -> (n,) bool | None``,
    #: :meth:`swarmcal.team.comm.CommunicationModel.links`): across one that is down, a removed factor is
    #: linearised at the point it last received and its variable summarised by the message it last received
    links: Links | None = None


class _Elimination:
    """The groups' joint Gaussians ``d^T A d + 2 b^T d`` (``A (G, D, D)``; the removed positions first,
    then the kept slots) built from the removed factors, for :meth:`FactorGraph.marginalise`; ``b (G, D,
    C)`` holds ``b`` and, with lanes, its ``C - 1`` Perturb-and-MAP lanes (:class:`JointMarginal`)."""

    def __init__(self, graph: "FactorGraph", joint: JointMarginal) -> None:
        self.graph, self.joint = graph, joint
        batch = graph.batches[joint.batch]
        places = [(graph.stores[name], np.asarray(idx)) for name, idx in joint.removed]
        places += [(e.store, np.asarray(idx)) for e, idx in zip(batch.edges, joint.kept)]
        dims = [st.dim for st, _ in places]
        start = np.cumsum([0] + dims)
        self.removed_dim = int(start[len(joint.removed)])
        G, D = len(joint.owner), int(start[-1])
        self.lanes = joint.lanes
        C = 1 if joint.lanes is None else 1 + next(iter(joint.lanes.values())).shape[-1]
        self.group = {name: np.full(st.n, -1) for name, st in graph.stores.items()}
        self.offset = {name: np.full(st.n, -1) for name, st in graph.stores.items()}
        for (st, idx), o in zip(places, start):
            self.group[st.name][idx] = np.arange(G)
            self.offset[st.name][idx] = o
        self.A, self.b = np.zeros((G, D, D)), np.zeros((G, D, C))
        for (st, idx), o, d in zip(places[: len(joint.removed)], start, dims):  # their unary priors
            self.A[:, o:o + d, o:o + d] += st.prior_lam[idx]
            self.b[:, o:o + d, 0] -= st.prior_eta[idx]
        self.x_removed = [st.values[idx].copy() for st, idx in places[: len(joint.removed)]]
        self.x_kept = [st.values[idx].copy() for st, idx in places[len(joint.removed):]]
        self.carried = [(np.zeros((G, d)), np.zeros((G, d, d))) for d in dims[len(joint.removed):]]
        self.kept_places = places[len(joint.removed):]
        self.kept_start = start[len(joint.removed):-1]
        self._flat_A: list[np.ndarray] = []
        self._vals_A: list[np.ndarray] = []
        self._flat_b: list[np.ndarray] = []
        self._vals_b: list[np.ndarray] = []

    def add_factors(self, batch: FactorBatch, rows: np.ndarray) -> None:
        """Add the removed factors ``rows`` of ``batch`` to the joints of the groups they touch."""
        groups = np.array([self.group[e.store.name][e.var[rows]] for e in batch.edges])   # (S, k)
        if (groups < 0).all():
            return
        first_pos = [self.offset[e.store.name][e.var[rows]] for e in batch.edges]   # in each slot's group
        if batch.remote:   # another robot's factor: what it said is its message to our variable
            e, g = batch.edges[0], groups[0]
            mine = np.flatnonzero(g >= 0)
            eta = -e.f2v_eta[rows[mine]][..., None]
            given = None if self.lanes is None else self.lanes.get(batch.name)   # its message's lanes, if sent
            lanes = (np.zeros(eta.shape[:2] + (self.b.shape[2] - 1,)) if given is None
                     else _lane_rows(given, rows[mine]))
            self._add(g[mine], first_pos[0][mine, None] + np.arange(e.store.dim), e.f2v_lam[rows[mine]],
                      np.concatenate([eta, lanes], axis=-1))
            return
        o = batch.offsets
        stale = {slot: down[rows] for slot, down in links_down(batch, self.joint.links).items() if down[rows].any()}
        points = [e.store.values[e.var[rows]] for e in batch.edges]
        for slot, down in stale.items():   # what the factor last received across a link that is down
            points[slot] = np.where(down.reshape((-1,) + (1,) * (points[slot].ndim - 1)),
                                    batch.edges[slot].v2f_x[rows], points[slot])
        r, J, _ = batch.linearise(points, rows, self.graph.compiled)
        scale = np.sqrt(batch.weight[rows])[:, None]
        J, r = J * scale[..., None], r * scale
        Jt = np.swapaxes(J, 1, 2)
        H, h = Jt @ J, Jt @ r[..., None]   # h (k, D, C): the linear term, then its lanes J^T e
        if self.lanes is not None:
            if batch.lanes is None or np.isnan(batch.lanes[rows]).any():
                raise ValueError(f"factors of {batch.name} have no lanes drawn")
            h = np.concatenate([h, Jt @ batch.lanes[rows]], axis=-1)
        C = h.shape[-1]
        incoming: dict[int, tuple[np.ndarray, np.ndarray]] = {}
        S, bits = len(batch.edges), 1 << np.arange(len(batch.edges))
        for a in range(S):   # rows by the first slot of each group they touch, then by its slots there
            first = (groups[a] >= 0) & ~(groups[:a] == groups[a]).any(axis=0)
            if not first.any():
                continue
            code = bits @ (groups == groups[a])   # (k,): the slots in the same group, as bits
            codes = code[first]
            for pattern in codes[:1] if (codes == codes[0]).all() else np.unique(codes):
                sel = np.flatnonzero(first & (code == pattern))
                ins = [i for i in range(S) if pattern >> i & 1]
                outs = [i for i in range(S) if not pattern >> i & 1]
                Hs, hs = (H, h) if len(sel) == len(rows) else (H[sel], h[sel])
                if not outs:   # every slot in the group
                    Hii, hi = Hs, hs
                else:   # the slots outside the group, summarised by their messages to the factor
                    ci = np.concatenate([np.arange(o[i], o[i + 1]) for i in ins])
                    Hii, hi = Hs[:, ci[:, None], ci], hs[:, ci]
                    co = np.concatenate([np.arange(o[i], o[i + 1]) for i in outs])
                    Hoo, ho = Hs[:, co[:, None], co], hs[:, co]
                    at = 0
                    for i in outs:
                        d = o[i + 1] - o[i]
                        eta, lam = self._incoming(batch, i, rows, incoming, stale.get(i))
                        Hoo[:, at:at + d, at:at + d] += lam[sel]
                        ho[:, at:at + d, 0] -= eta[sel]
                        if self.lanes is not None:   # the message's mean moves with its variable's lane step
                            e = batch.edges[i]
                            ho[:, at:at + d, 1:] -= lam[sel] @ _lane_rows(self.lanes[e.store.name], e.var[rows[sel]])
                        at += d
                    Hio = Hs[:, ci[:, None], co]
                    X = self._pinv(Hoo) @ np.concatenate([np.swapaxes(Hio, 1, 2), ho], axis=-1)
                    Hii = Hii - Hio @ X[..., :-C]
                    hi = hi - Hio @ X[..., -C:]
                pos = np.concatenate([first_pos[i][sel, None] + np.arange(o[i + 1] - o[i]) for i in ins], axis=1)
                self._add(groups[a, sel], pos, Hii, hi)

    @staticmethod
    def _pinv(a: np.ndarray) -> np.ndarray:
        """``np.linalg.pinv(a, hermitian=True)`` of symmetric ``a (k, d, d)`` (eigenvalues below 1e-15 of the
        largest magnitude dropped), from one ``eigh`` without pinv's sorting of the eigenpairs."""
        w, V = np.linalg.eigh(a)
        large = np.abs(w) > 1e-15 * np.abs(w).max(axis=-1, keepdims=True)
        inv = np.divide(1.0, w, out=np.zeros_like(w), where=large)
        return (V * inv[..., None, :]) @ np.swapaxes(V, -1, -2)

    @staticmethod
    def _incoming(batch: FactorBatch, slot: int, rows: np.ndarray, cache: dict, stale: np.ndarray | None = None
                  ) -> tuple[np.ndarray, np.ndarray]:
        """The slot's variables' messages ``(eta (k, d), Lambda (k, d, d))`` to the factors ``rows``, at their
        current values (a mirrored variable's, or one across a link that is down, ``stale (k,)``: the one
        that arrived last), once per slot."""
        if slot not in cache:
            e = batch.edges[slot]
            k, d = len(rows), e.store.dim
            eta, lam = np.empty((k, d)), np.empty((k, d, d))
            _outgoing(e.store, e.var[rows], e.f2v_eta[rows], e.f2v_lam[rows], eta, lam, np.ones(k, dtype=bool),
                      _Scratch())
            mirrored = e.store.remote[e.var[rows]] if stale is None else e.store.remote[e.var[rows]] | stale
            eta[mirrored], lam[mirrored] = e.v2f_eta[rows][mirrored], e.v2f_lam[rows][mirrored]
            cache[slot] = eta, lam
        return cache[slot]

    def _add(self, g: np.ndarray, pos: np.ndarray, Hii: np.ndarray, hi: np.ndarray) -> None:
        """Queue ``Hii (k, p, p)``, ``hi (k, p, C)`` for groups ``g (k,)`` at positions ``pos (k, p)`` (summed
        into ``A``, ``b`` by :meth:`_sum`, one scatter for all)."""
        G, D, C = self.b.shape
        self._flat_A.append(((g[:, None, None] * D + pos[:, :, None]) * D + pos[:, None, :]).ravel())
        self._vals_A.append(Hii.ravel())
        self._flat_b.append(((g[:, None, None] * D + pos[:, :, None]) * C + np.arange(C)).ravel())
        self._vals_b.append(hi.ravel())

    def _sum(self) -> None:
        """Add the queued blocks of :meth:`_add` into ``A`` and ``b``."""
        if self._flat_A:
            G, D, C = self.b.shape
            self.A += np.bincount(np.concatenate(self._flat_A), np.concatenate(self._vals_A),
                                  minlength=G * D * D).reshape(G, D, D)
            self.b += np.bincount(np.concatenate(self._flat_b), np.concatenate(self._vals_b),
                                  minlength=G * D * C).reshape(G, D, C)
            self._flat_A, self._vals_A, self._flat_b, self._vals_b = [], [], [], []

    def carry(self, e: Edge, fold: np.ndarray) -> np.ndarray:
        """Which of the edges ``fold (n,)`` end at a kept slot variable; their messages are summed per
        group and slot as the new factor's first messages, not folded into priors."""
        n = len(fold)
        var = e.var[:n]
        offset = self.offset[e.store.name][var]
        grouped = fold & (offset >= self.removed_dim)
        for (st, _), start, (eta, lam) in zip(self.kept_places, self.kept_start, self.carried):
            if st is not e.store:
                continue
            mine = grouped & (offset == start)
            g = self.group[st.name][var[mine]]
            np.add.at(eta, g, e.f2v_eta[:n][mine])
            np.add.at(lam, g, e.f2v_lam[:n][mine])
        return grouped

    def eliminate(self) -> Conditional:
        """Schur-eliminate the removed positions of every group: the marginals ``(H_K, h_K)`` and the conditional."""
        self._sum()
        Dr, A, b = self.removed_dim, self.A, self.b
        C = b.shape[2]
        Ark = A[:, :Dr, Dr:]
        # pseudo-inverses: a direction without information is eliminated without a say in the rest
        inverse = self._pinv(A[:, :Dr, :Dr])
        X = inverse @ np.concatenate([Ark, b[:, :Dr]], axis=-1)
        self.H = _symmetrise(A[:, Dr:, Dr:] - np.swapaxes(Ark, 1, 2) @ X[..., :-C])
        self.h = b[:, Dr:] - np.swapaxes(Ark, 1, 2) @ X[..., -C:]   # (G, D_K, C)
        return Conditional(self.x_removed, self.x_kept, -X[..., :-C], -X[..., -C], _symmetrise(inverse),
                           -X[..., 1 - C:] if C > 1 else None)

    def add_marginals(self, remaps: dict[str, np.ndarray]) -> None:
        """Add the dense factors ``|R d + c|^2`` (``R^T R = H_K``, ``R^T c = h_K``) on the kept
        variables (new indices), their first messages the removed factors' last ones to them."""
        w, V = np.linalg.eigh(self.H)
        informed = w > 1e-12 * np.maximum(w.max(axis=-1, keepdims=True), 1e-300)   # drop null directions
        root = np.sqrt(np.where(informed, w, 1.0))
        R = np.swapaxes(V * np.where(informed, root, 0.0)[:, None, :], 1, 2)
        c = np.where(informed[..., None], (np.swapaxes(V, 1, 2) @ self.h) / root[..., None], 0.0)   # (G, D_K, C)
        graph, batch = self.graph, self.graph.batches[self.joint.batch]
        variables = [remaps[st.name][idx] for st, idx in self.kept_places]
        rows = graph.add_factors(self.joint.batch, variables, batch.factor.pack(self.x_kept, R, c[..., 0]),
                                 np.ones(batch.factor.residual_dim), self.joint.owner)
        if self.lanes is not None:   # the new factors' lanes: their residual's response c_k - c
            if batch.lanes is None:
                batch.lanes = np.full((len(batch.sigma),) + c[0, :, 1:].shape, np.nan)
            batch.lanes[rows] = c[..., 1:]
        ws = _Scratch()
        for e, var, (eta, lam) in zip(batch.edges, variables, self.carried):
            e.f2v_eta[rows], e.f2v_lam[rows] = eta, lam
            out_eta, out_lam = np.empty_like(eta), np.empty_like(lam)
            _outgoing(e.store, var, eta, lam, out_eta, out_lam, np.ones(len(var), dtype=bool), ws)
            e.v2f_eta[rows], e.v2f_lam[rows] = out_eta, out_lam


def _lane_rows(lanes: np.ndarray, idx: np.ndarray) -> np.ndarray:
    """``lanes[idx]``, zero where ``idx`` is past its end: a variable or remote factor added after the lanes
    were solved (a robot node's message that arrived since its lane phase) has none."""
    out = np.zeros((len(idx),) + lanes.shape[1:])
    ok = idx < len(lanes)
    out[ok] = lanes[idx[ok]]
    return out


def message_lanes(graph: "FactorGraph", batch_name: str, rows: np.ndarray, lanes: dict[str, np.ndarray]) -> np.ndarray:
    """The Perturb-and-MAP lanes ``(k, d_1, K)`` of the messages of the two-slot factors ``rows`` of
    ``batch_name`` to their slot-1 variables, as :class:`JointMarginal` carries them (right-hand sides
    ``b``): the factors' own lanes (``batch.lanes``), slot 0 summarised by its variable's message to
    them, moved by that variable's lane step (``lanes[store] (n, d_0, K)``). What the owner of an
    inter-robot factor sends the robot whose variable it observes, so that this robot's elimination of
    that variable carries the factor's lanes as the team's does (a robot node's window lanes)."""
    batch = graph.batches[batch_name]
    e0 = batch.edges[0]
    if not len(rows):
        return np.zeros((0, batch.edges[1].store.dim, next(iter(lanes.values())).shape[-1]))
    r, J, _ = batch.linearise([e.store.values[e.var[rows]] for e in batch.edges], rows, graph.compiled)
    J = J * np.sqrt(batch.weight[rows])[:, None, None]
    Jt = np.swapaxes(J, 1, 2)
    H, h = Jt @ J, Jt @ batch.lanes[rows]
    a, b = slice(batch.offsets[0], batch.offsets[1]), slice(batch.offsets[1], batch.offsets[2])
    _, lam = _Elimination._incoming(batch, 0, rows, {})
    ho = h[:, a] - lam @ lanes[e0.store.name][e0.var[rows]]
    return h[:, b] - H[:, b, a] @ (_Elimination._pinv(H[:, a, a] + lam) @ ho)
