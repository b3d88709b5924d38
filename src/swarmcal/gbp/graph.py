"""The iteration: :class:`FactorGraph` (stores by manifold, batches by factor type, solved by GBP), its
settings (:class:`GBPConfig`), its numpy passes and its marginalisation of a sliding window.

An iteration is: every factor batch (linearise at the received points, robust weight and regulariser,
new factor-to-variable messages) -> every store (beliefs, a Newton step to their mean, relinearise,
messages re-expressed) -> every variable-to-factor message. A delivery mask per edge restricts it to
a subset of edges; undelivered edges keep their last message. The compiled backend runs the same
passes in the kernels of :mod:`swarmcal.gbp.compiled` on the arguments of a :class:`~swarmcal.gbp.plan._Plan`.

A factor's message to slot ``i`` is the Schur complement onto slot ``i`` of the joint of
the factor and its incoming messages from the other slots (plus the regulariser's
prior ``lambda I`` on slot ``i``), computed with small inverses only, never the joint's.
With ``J_k``, ``r`` whitened and scaled by the square root of the robust weight:

* one other slot ``j``: in information form, with ``A = J_j^T J_j + Lambda_j + lambda I``
  (``Lambda_j`` the incoming message), ``Lambda_i = J_i^T J_i - J_i^T J_j A^-1 J_j^T J_i``;
* more: in the residual space (matrix inversion lemma), with the incoming covariances
  ``C_k = (Lambda_k + lambda I)^-1`` and ``S_i = I + sum_{k != i} J_k C_k J_k^T``,
  ``Lambda_i = J_i^T S_i^-1 J_i`` and ``eta_i = -J_i^T S_i^-1 (r + sum_{k != i} J_k C_k eta_k)``.

Each inverted block gets the relative jitter of :func:`~swarmcal.gbp.linalg.spd_inverse` (``GBPConfig.jitter``
times its diagonal as a block of the joint), which keeps blocks without information
(a new variable with the regulariser off) invertible.
"""

from __future__ import annotations

import functools
import os
from dataclasses import dataclass, field
from types import SimpleNamespace
from typing import Literal

import numpy as np
import scipy.sparse as sp

from swarmcal.gbp import compiled as kernels
from swarmcal.gbp.elimination import JointMarginal, _Elimination
from swarmcal.gbp.linalg import _add_jitter, _cholesky_inverse, _gather, _quad, _Scratch
from swarmcal.gbp.plan import CHUNK, EdgeMask, _Plan, _run_serial
from swarmcal.gbp.robust import Regulariser, RobustKernel, dcs_threshold, robust_weight
from swarmcal.gbp.storage import _CHANGES, Edge, FactorBatch, VariableStore, _outgoing
from swarmcal.lie import Group

Backend = Literal["auto", "numba", "numpy"]


@dataclass
class GBPConfig:
    """Settings of the message-passing schedule.

    ``dropout_internal`` / ``dropout_external``: fraction of messages on edges inside one
    robot / between robots that are not updated in an iteration (the stale message
    stands). ``damping``: ``new <- (1 - damping) new + damping old`` for factor messages.
    ``backend``: ``"numba"`` runs the hot path in the compiled kernels of
    :mod:`swarmcal.gbp.compiled` (the ``fast`` extra), ``"numpy"`` in batched numpy; ``"auto"``
    takes numba when it is installed. Both give the same results to rounding. ``threads``: how many
    threads the compiled iteration uses on graphs of at least :data:`PARALLEL_ROWS` factor rows (the
    same results: the calls of a pass write disjoint rows); 0 takes ``$SWARMCAL_THREADS``, else one
    per core this process may use.
    """

    regulariser: Regulariser = field(default_factory=Regulariser)
    dropout_internal: float = 0.0
    dropout_external: float = 0.0
    damping: float = 0.0
    dcs_phi: float = 10.0
    huber_k: float = 1.345
    jitter: float = 1e-9
    seed: int = 0
    backend: Backend = "auto"
    threads: int = 0


def default_threads() -> int:
    """``$SWARMCAL_THREADS`` if set (a positive integer), else the number of cores this process may use."""
    value = os.environ.get("SWARMCAL_THREADS", "").strip()
    if value:
        if not value.isdigit() or int(value) < 1:
            raise ValueError(f"SWARMCAL_THREADS must be a positive integer, not {value!r}")
        return int(value)
    return len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else os.cpu_count() or 1


class FactorGraph:
    """A factor graph with stores by manifold and batches by factor type, solved by GBP."""

    def __init__(self, config: GBPConfig | None = None) -> None:
        self.config = config or GBPConfig()
        self.stores: dict[str, VariableStore] = {}
        self.batches: dict[str, FactorBatch] = {}
        self.rng = np.random.default_rng(self.config.seed)
        self.iterations = 0
        #: messages and steps discarded because they were not finite (a numerical failure)
        self.nonfinite = 0
        self._scatter: dict[tuple[str, str, int], tuple[int, int, sp.csr_matrix]] = {}
        self._ws = _Scratch()
        self._compiled_plan: _Plan | None = None
        backend = self.config.backend
        if backend not in ("auto", "numba", "numpy"):
            raise ValueError(f"unknown backend {backend!r}; expected 'auto', 'numba' or 'numpy'")
        if backend == "numba" and not kernels.AVAILABLE:
            raise ImportError("the numba backend needs numba: pip install 'swarmcal[fast]' "
                              "(or use backend='numpy')")
        #: the hot path runs in the compiled kernels
        self.compiled = backend == "numba" or (backend == "auto" and kernels.AVAILABLE)
        if self.config.threads < 0:
            raise ValueError(f"threads must be at least 0 (0: one per core), not {self.config.threads}")
        #: threads of the compiled iteration on large graphs
        self.threads = self.config.threads or default_threads()

    # -- building --------------------------------------------------------------------
    def add_store(self, name: str, group: Group) -> VariableStore:
        self.stores[name] = VariableStore(name, group)
        return self.stores[name]

    def add_batch(self, name: str, factor, stores: list[str], robust: RobustKernel = "none") -> FactorBatch:
        """Declare a factor batch of type ``factor`` whose slots live in the named stores."""
        self.batches[name] = FactorBatch(name, factor, [self.stores[s] for s in stores], robust)
        return self.batches[name]

    def add_factors(self, batch: str, variables: list[np.ndarray], measurement: np.ndarray | None,
                    sigma: np.ndarray, owner: np.ndarray | int = 0, tag: np.ndarray | int = 0) -> np.ndarray:
        reg = self.config.regulariser
        return self.batches[batch].add(variables, measurement, sigma, owner,
                                       reg.initial if reg.enabled else 0.0, tag)

    # -- one iteration ---------------------------------------------------------------
    def iterate(self, mask: EdgeMask | None = None) -> None:
        """One synchronous iteration: every factor, then every variable."""
        if self.compiled:
            self._compiled_iterate(mask)
            return
        for batch in self.batches.values():
            if batch.n and not batch.remote:
                self._factor_update(batch, mask)
        for store in self.stores.values():
            if store.n:
                self._variable_update(store)
        for batch in self.batches.values():
            if batch.n:
                self._send_v2f(batch, mask)
        self.iterations += 1

    def _plan(self) -> _Plan:
        """The compiled iteration's :class:`_Plan`, rebuilt after any change of structure (:class:`_Tracked`)."""
        cfg = self.config
        key = (_CHANGES[0], len(self.batches), len(self.stores), cfg.dropout_internal, cfg.dropout_external)
        if self._compiled_plan is None or self._compiled_plan.key != key:
            self._compiled_plan = _Plan(self, key)
        return self._compiled_plan

    def _compiled_iterate(self, mask: EdgeMask | None) -> None:
        """:meth:`iterate` by the compiled kernels, on the arguments of the graph's :class:`_Plan` (the
        same messages and the same random stream as the three passes one batch at a time); on the plan's
        threads where it has them (:class:`_Workers`; the generic updates of batches and stores without
        compiled kernels, which share scratch arrays, stay on this thread)."""
        plan = self._plan()
        keep = plan.draw(self.rng)
        if mask is not None:   # the network's deliveries (on slots between robots), into keep, in order
            for f in plan.factors.values():
                if f.external:
                    plan.delivered(keep, f, f.batch, "f2v", mask)
            for name, v in plan.v2f.items():
                if v.external:
                    plan.delivered(keep, v, self.batches[name], "v2f", mask)
        factors, serial, stores, serial_stores, outgoing = plan.calls(self)
        run = plan.workers.run if plan.workers is not None else _run_serial
        self.nonfinite += _run_serial(serial) + run(factors)
        for store in serial_stores:
            self._variable_update(store)
        self.nonfinite += run(stores)
        run(outgoing)
        self.iterations += 1

    def _updated(self, batch: FactorBatch, slot: int, direction: str, mask: EdgeMask | None) -> np.ndarray:
        """Edges ``(n,)`` whose message of ``direction`` is replaced this iteration."""
        n, cfg = batch.n, self.config
        external = batch.edges[slot].external[:n]
        internal, outside = cfg.dropout_internal, cfg.dropout_external
        if internal == outside:  # no per-edge rate: draw only if there is dropout
            keep = self.rng.random(n) >= internal if internal > 0 else np.ones(n, dtype=bool)
        else:
            drop = np.where(external, outside, internal)
            keep = self.rng.random(n) >= drop if (drop > 0).any() else np.ones(n, dtype=bool)
        if mask is not None and external.any():
            delivered = mask(batch, slot, direction)
            if delivered is not None:
                keep &= delivered | ~external
        return keep

    def _factor_update(self, batch: FactorBatch, mask: EdgeMask | None) -> None:
        """Linearise every factor of ``batch`` and replace its delivered factor-to-variable messages,
        in chunks of rows small enough for the intermediates to stay in cache."""
        cfg, ws = self.config, self._ws
        if self.compiled:
            self._compiled_factors(self._plan(), batch.name,
                                   np.array([self._updated(batch, i, "f2v", mask) for i in range(len(batch.edges))]))
            return
        upd = [self._updated(batch, i, "f2v", mask) for i in range(len(batch.edges))]
        for lo in range(0, batch.n, CHUNK):
            rows = slice(lo, min(lo + CHUNK, batch.n))
            JR = batch._linearise_into(ws, rows)
            r = JR[..., batch.offsets[-1]]
            energy = np.sum(np.square(r, out=ws("r2", r.shape)), axis=-1)
            weight = robust_weight(energy, batch.robust, cfg.dcs_phi, cfg.huber_k, batch.factor.residual_dim)
            if cfg.regulariser.enabled:
                batch.lam[rows] = cfg.regulariser.update(batch.lam[rows], energy, batch.energy[rows])
            batch.energy[rows] = energy
            batch.weight[rows] = weight
            if not any(u[rows].any() for u in upd):
                continue
            if batch.robust != "none":  # sqrt(w) [J | r]: the robust weight is folded into the whitening
                JR *= np.sqrt(weight)[:, None, None]
            colsq, floor = self._joint_diagonal(batch, JR, rows)
            if len(batch.edges) > 2:
                GY = self._edge_terms(batch, JR, rows, colsq, floor)
            for i, e in enumerate(batch.edges):
                u = upd[i][rows]
                if not u.any():
                    continue
                at = rows if u.all() else lo + np.flatnonzero(u)  # the delivered rows
                if len(batch.edges) <= 2:  # computed for those only
                    JRa = JR if u.all() else _gather(JR, at - lo, ws("JR_at", (len(at),) + JR.shape[1:]))
                    msg = self._pairwise(batch, i, JRa, at, floor if u.all() else floor[at - lo])
                else:  # cheaper for all rows than gathering the edge terms
                    msg = self._residual_space(batch, i, JR, GY)
                    if not u.all():
                        msg = _gather(msg, at - lo, ws("msg_at", (len(at),) + msg.shape[1:]))
                self._store_f2v(e, at, *self._message(batch.lam[at], msg))

    def _compiled_factors(self, plan: _Plan, name: str, delivered: np.ndarray) -> None:
        """:meth:`_factor_update` of batch ``name`` by the compiled kernels of ``plan`` (``delivered (S, n)``:
        the edges whose message is replaced)."""
        f = plan.factors[name]
        self.nonfinite += _run_serial([functools.partial(self._compiled_chunk, f, c, delivered) for c in f.chunks])

    def _compiled_chunk(self, f: SimpleNamespace, c: SimpleNamespace, delivered: np.ndarray) -> int:
        """The compiled factor update of one chunk ``c`` of the plan's batch entry ``f``; returns the number of
        non-finite messages discarded."""
        cfg, reg, b = self.config, self.config.regulariser, f.batch
        JR = c.JR
        if b.compiled_linearisation is not None:
            b.compiled_linearisation(c.points, c.meas, c.sigma, JR)
        else:
            JR = b._linearise_into(self._ws, c.rows)
        weights = (JR, c.lo, f.robust, dcs_threshold(cfg.dcs_phi, b.factor.residual_dim), cfg.huber_k, reg.enabled, reg.up, reg.down, reg.threshold,
                   reg.minimum, reg.maximum, b.lam, b.energy, b.weight, c.scale)
        if b.kinds is not None:  # one call: weights, moves, messages
            return kernels.factor_update(*weights, b.kinds, f.values, f.var, f.v2f_x, delivered, b.offsets,
                                         f.v2f_eta, f.v2f_lam, c.steps, f.f2v_eta, f.f2v_lam, cfg.jitter,
                                         cfg.damping)
        kernels.factor_weights(*weights)
        if not delivered[:, c.rows].any():
            return 0
        for i, e in enumerate(b.edges):
            c.steps[i][...] = 0.0
            at = c.lo + np.flatnonzero(delivered[i, c.rows])
            if len(at):
                stale, d = self._moves(e, at)
                c.steps[i][at[stale] - c.lo] = d
        return kernels.factor_messages(JR, c.lo, b.offsets, c.scale, b.lam, delivered, f.v2f_eta, f.v2f_lam,
                                       c.steps, f.f2v_eta, f.f2v_lam, cfg.jitter, cfg.damping)

    def _take(self, a: np.ndarray, at, name: str) -> np.ndarray:
        """``a[at]`` for a slice (a view) or indices (into scratch ``name``)."""
        return a[at] if isinstance(at, slice) else _gather(a, at, self._ws(name, (len(at),) + a.shape[1:]))

    def _joint_diagonal(self, batch: FactorBatch, JR: np.ndarray, rows: slice):
        """``diag(J^T J) (n, D)`` and the mean diagonal ``(n,)`` of the joints of factors ``rows``
        (factor, regulariser and incoming messages), the floor of their jitter."""
        ws, n, D = self._ws, len(JR), batch.offsets[-1]
        sq = np.square(JR[..., :D], out=ws("sq", (n, JR.shape[1], D)))
        colsq = np.matmul(np.ones(JR.shape[1]), sq, out=ws("colsq", (n, D)))
        floor = np.sum(colsq, axis=-1)
        for e in batch.edges:
            floor += np.trace(e.v2f_lam[rows], axis1=1, axis2=2)
        floor /= D
        floor += batch.lam[rows]
        return colsq, floor

    def _jittered(self, a: np.ndarray, diag: np.ndarray, mean_diag: np.ndarray) -> np.ndarray:
        """``a (n, d, d)`` plus the relative jitter of a joint block with diagonal ``diag (n, d)`` of a
        joint with mean diagonal ``mean_diag (n,)`` (see :func:`~swarmcal.gbp.linalg.spd_inverse`)."""
        _add_jitter(a, diag, mean_diag, self.config.jitter)
        return a

    def _pairwise(self, batch: FactorBatch, i: int, JR: np.ndarray, at, floor: np.ndarray) -> np.ndarray:
        """``[Lambda_i | -eta_i] (n, d_i, d_i + 1)`` of factors ``at`` with at most two slots, without
        the regulariser, in information form: ``J_i^T [J_i | r] - J_i^T J_j A^-1 [J_j^T J_i | J_j^T r - eta_j]``
        with ``A = J_j^T J_j + Lambda_j + lambda I`` the other slot's joint block (``floor``: the joints'
        mean diagonals)."""
        ws, o, n = self._ws, batch.offsets, len(JR)
        D, m = o[-1], JR.shape[1]
        di = o[i + 1] - o[i]
        Jt = ws("pair_Jt", (n, di, m))
        np.copyto(Jt, JR[..., o[i]:o[i + 1]].transpose(0, 2, 1))
        Jr = ws("pair_Jr", (n, m, di + 1))  # [J_i | r]
        np.copyto(Jr[..., :di], JR[..., o[i]:o[i + 1]])
        np.copyto(Jr[..., di], JR[..., D])
        msg = np.matmul(Jt, Jr, out=ws("pair_msg", (n, di, di + 1)))
        if len(batch.edges) == 2:
            j, e = 1 - i, batch.edges[1 - i]
            dj = o[j + 1] - o[j]
            Jtj = ws("pair_Jtj", (n, dj, m))
            np.copyto(Jtj, JR[..., o[j]:o[j + 1]].transpose(0, 2, 1))
            A = np.matmul(Jtj, JR[..., o[j]:o[j + 1]], out=ws("pair_A", (n, dj, dj)))
            A += self._take(e.v2f_lam, at, "pair_v2f_lam")
            A.reshape(n, -1)[:, :: dj + 1] += batch.lam[at, None]
            self._jittered(A, np.diagonal(A, axis1=1, axis2=2).copy(), floor)
            B = np.matmul(Jtj, Jr, out=ws("pair_B", (n, dj, di + 1)))
            B[..., di] -= self._take(e.v2f_eta, at, "pair_v2f_eta")
            msg -= _quad(A, B, di, ws("pair_Q", (n, di, di + 1)), ws)
        return msg

    def _message(self, lam: np.ndarray, msg: np.ndarray):
        """``(eta, Lambda)`` from ``[Lambda | -eta] (n, d, d + 1)``, adding the regulariser's ``lam (n,)``."""
        n, d = len(msg), msg.shape[1]
        msg.reshape(n, -1)[:, :: d + 2] += lam[:, None]  # the diagonal of msg[..., :d]
        return np.negative(msg[..., d], out=self._ws("msg_eta", (n, d))), msg[..., :d]

    def _edge_terms(self, batch: FactorBatch, JR: np.ndarray, rows: slice, colsq: np.ndarray,
                    floor: np.ndarray) -> list[np.ndarray]:
        """``[G_k | y_k] = J_k C_k [J_k^T | eta_k] (n, m, m + 1)`` of every slot ``k`` of factors ``rows``
        (``colsq``, ``floor``: from :meth:`_joint_diagonal`)."""
        ws, o, n = self._ws, batch.offsets, len(JR)
        m = JR.shape[1]
        GY = []
        for k, e in enumerate(batch.edges):
            dk = o[k + 1] - o[k]
            JtE = ws("rs_JtE", (n, dk, m + 1))
            np.copyto(JtE[..., :m], JR[..., o[k]:o[k + 1]].transpose(0, 2, 1))
            np.copyto(JtE[..., m], e.v2f_eta[rows])
            P = ws("rs_P", (n, dk, dk))
            np.copyto(P, e.v2f_lam[rows])
            P.reshape(n, -1)[:, :: dk + 1] += batch.lam[rows, None]
            self._jittered(P, colsq[:, o[k]:o[k + 1]] + np.diagonal(P, axis1=1, axis2=2), floor)
            GY.append(_quad(P, JtE, m, ws(f"rs_GY{k}", (n, m, m + 1)), ws))
        return GY

    def _residual_space(self, batch: FactorBatch, i: int, JR: np.ndarray, GY: list[np.ndarray]) -> np.ndarray:
        """``[Lambda_i | -eta_i] (n, d_i, d_i + 1)`` of the factors of ``JR`` with three or more slots, without
        the regulariser, by the matrix inversion lemma in the residual space (see the module docstring)
        from the edge terms ``GY`` of :meth:`_edge_terms`."""
        ws, o, n = self._ws, batch.offsets, len(JR)
        D, m = o[-1], JR.shape[1]
        others = [k for k in range(len(batch.edges)) if k != i]
        SY = ws("rs_SY", (n, m, m + 1))  # [sum G_k | sum y_k] over the other slots
        np.copyto(SY, GY[others[0]])
        for k in others[1:]:
            SY += GY[k]
        S = ws("rs_S", (n, m, m))
        np.copyto(S, SY[..., :m])
        S.reshape(n, -1)[:, :: m + 1] += 1.0
        di = o[i + 1] - o[i]
        JZ = ws("rs_JZ", (n, m, di + 1))  # [J_i | r + sum y_k]
        np.copyto(JZ[..., :di], JR[..., o[i]:o[i + 1]])
        np.add(JR[..., D], SY[..., m], out=JZ[..., di])
        return _quad(S, JZ, di, ws("rs_Q", (n, di, di + 1)), ws)

    def _moves(self, e: Edge, at) -> tuple[np.ndarray, np.ndarray]:
        """Positions ``(k,)`` in edges ``at`` whose variable moved since it sent its point, and the
        moves ``d (k, dim)`` with ``x_v = x_f (+) d``."""
        x_f = self._take(e.v2f_x, at, "x_f")
        x_v = _gather(e.store.values, e.var[at], self._ws("x_v", x_f.shape))
        stale = np.flatnonzero(np.any(np.not_equal(x_v, x_f).reshape(len(x_f), -1), axis=1))
        return stale, e.store.group.minus(x_v[stale], x_f[stale])

    def _store_f2v(self, e: Edge, at, msg_eta: np.ndarray, msg_lam: np.ndarray) -> None:
        """Re-express the new messages to edges ``at`` at the variables' current points and store them."""
        cfg = self.config
        stale, d = self._moves(e, at)
        if len(stale):
            msg_eta[stale] -= (msg_lam[stale] @ d[..., None])[..., 0]
        if cfg.damping > 0.0:
            msg_eta *= 1 - cfg.damping
            msg_eta += cfg.damping * e.f2v_eta[at]
            msg_lam *= 1 - cfg.damping
            msg_lam += cfg.damping * e.f2v_lam[at]
        finite = np.isfinite(msg_eta).all(axis=1) & np.isfinite(msg_lam).all(axis=(1, 2))
        if not finite.all():  # a numerical failure never replaces a good message
            self.nonfinite += int((~finite).sum())
            at = np.arange(e.var.shape[0])[at][finite]
            msg_eta, msg_lam = msg_eta[finite], msg_lam[finite]
        e.f2v_eta[at] = msg_eta
        e.f2v_lam[at] = msg_lam

    def _scatter_matrix(self, batch: FactorBatch, slot: int) -> sp.csr_matrix:
        """Sparse ``(store.n, batch.n)`` incidence matrix summing edge messages into variables."""
        e = batch.edges[slot]
        key = (batch.name, e.store.name, slot)
        cached = self._scatter.get(key)
        if cached is None or cached[0] != batch.n or cached[1] != e.store.n:
            n = batch.n
            m = sp.csr_matrix((np.ones(n), (e.var[:n], np.arange(n))), shape=(e.store.n, n))
            cached = (batch.n, e.store.n, m)
            self._scatter[key] = cached
        return cached[2]

    def _variable_update(self, store: VariableStore) -> None:
        """Beliefs from the factor messages, a Newton step to their mean, messages follow."""
        n, d, ws = store.n, store.dim, self._ws
        if self.compiled:
            args = self._plan().stores[store.name]
            if args is not None:  # one pass: beliefs, steps, shifts, re-expression
                self.nonfinite += kernels.store_update(*args[0], self.config.jitter, *args[1])
                return
        edges = [(batch, slot, e) for batch in self.batches.values() for slot, e in enumerate(batch.edges)
                 if e.store is store and batch.n]
        eta, lam = store.belief_eta[:n], store.belief_lam[:n]
        np.copyto(eta, store.prior_eta[:n])
        np.copyto(lam, store.prior_lam[:n])
        if self.compiled:
            for batch, _, e in edges:
                kernels.accumulate(eta, lam, e.var, e.f2v_eta, e.f2v_lam, batch.n)
            step, informed = ws("var_delta", (n, d)), np.empty(n, dtype=bool)
            self.nonfinite += kernels.newton_steps(eta, lam, store.fixed, store.remote, self.config.jitter,
                                                   step, informed)
            idx = np.flatnonzero(informed)
            if len(idx):
                store.shift(idx, step[idx], compiled=True)
                for batch, _, e in edges:
                    kernels.reexpress(e.var, e.f2v_eta, e.f2v_lam, step, batch.n)
            return
        for batch, slot, e in edges:
            A = self._scatter_matrix(batch, slot)
            eta += A @ e.f2v_eta[: batch.n]
            lam.reshape(n, d * d)[...] += A @ e.f2v_lam[: batch.n].reshape(batch.n, d * d)
        sym = np.add(lam, lam.transpose(0, 2, 1), out=ws("var_sym", (n, d, d)))
        np.multiply(sym, 0.5, out=lam)
        informed = ~store.fixed[:n] & ~store.remote[:n] & (np.trace(lam, axis1=1, axis2=2) > 0)
        idx = np.flatnonzero(informed)
        if not len(idx):
            return
        k = len(idx)
        A = ws("var_A", (k, d, d))
        if k == n:
            idx = slice(0, n)
            np.copyto(A, lam)
        else:
            _gather(lam, idx, A)
        diag = np.diagonal(A, axis1=1, axis2=2).copy()
        _add_jitter(A, diag, np.mean(diag, axis=-1), self.config.jitter)
        M = _cholesky_inverse(A, ws)
        u = np.matmul(M, eta[idx, :, None], out=ws("var_u", (k, d, 1)))
        Mt = ws("var_Mt", (k, d, d))
        np.copyto(Mt, M.transpose(0, 2, 1))
        step = np.matmul(Mt, u, out=ws("var_step", (k, d, 1)))[..., 0]
        bad = ~np.isfinite(step).all(axis=1)
        if bad.any():  # never move a variable to a non-finite value
            self.nonfinite += int(bad.sum())
            step[bad] = 0.0
        store.shift(idx, step)
        delta = ws("var_delta", (n, d))
        delta[...] = 0.0
        delta[idx] = step
        for batch, _, e in edges:
            bn = batch.n
            de = _gather(delta, e.var[:bn], ws("var_de", (bn, d)))
            t = np.matmul(e.f2v_lam[:bn], de[..., None], out=ws("var_t", (bn, d, 1)))
            e.f2v_eta[:bn] -= t[..., 0]

    def _send_v2f(self, batch: FactorBatch, mask: EdgeMask | None) -> None:
        """Replace the delivered variable-to-factor messages, with the variables' current points."""
        n, ws = batch.n, self._ws
        if self.compiled:
            v = self._plan().v2f[batch.name]
            upd = np.array([self._updated(batch, i, "v2f", mask) for i in range(len(batch.edges))])
            kernels.outgoing_all(v.var, upd, *v.rest)
            return
        for i, e in enumerate(batch.edges):
            upd = self._updated(batch, i, "v2f", mask)
            st, var = e.store, e.var[:n]
            _outgoing(st, var, e.f2v_eta[:n], e.f2v_lam[:n], e.v2f_eta[:n], e.v2f_lam[:n], upd, ws)
            x = _gather(st.values, var, ws("v2f_x", e.v2f_x[:n].shape))
            np.copyto(e.v2f_x[:n], x, where=upd.reshape((n,) + (1,) * (x.ndim - 1)))

    # -- marginalisation (sliding windows) -------------------------------------------
    def marginalise(self, variables: dict[str, np.ndarray], joint: JointMarginal | None = None
                    ) -> dict[str, np.ndarray]:
        """Remove ``variables`` (store name -> indices) and every factor touching them.

        Without ``joint``, the current factor-to-variable message of each removed factor to each
        *kept* neighbour is folded into that neighbour's unary prior, so the kept states carry
        what the removed part knew (exact on trees at convergence: those messages are the
        removed subtree's marginals), but not the correlations between them. With ``joint``,
        each of its groups eliminates its removed variables exactly (a Schur complement of the
        removed factors, linearised at the current values) into one dense
        :class:`~swarmcal.factors.Marginal` factor on its kept variables, and ``joint.conditional``
        is set; messages still fold into kept variables outside the groups. Storage is
        compacted, so memory stays bounded in a sliding window. Returns per store
        ``remap (old n,)``: new index, ``-1`` if removed.
        """
        removed = {name: np.zeros(st.n, dtype=bool) for name, st in self.stores.items()}
        for name, idx in variables.items():
            removed[name][np.asarray(idx, dtype=np.int64)] = True
        elim = None if joint is None else _Elimination(self, joint)
        for batch in self.batches.values():
            n = batch.n
            gone = np.zeros(n, dtype=bool)
            for e in batch.edges:
                gone |= removed[e.store.name][e.var[:n]]
            if not gone.any():
                continue
            if elim is not None:
                elim.add_factors(batch, np.flatnonzero(gone))
            for e in batch.edges:
                fold = gone & ~removed[e.store.name][e.var[:n]]
                if not fold.any():
                    continue
                if elim is not None:
                    fold &= ~elim.carry(e, fold)
                var = e.var[:n][fold]
                np.add.at(e.store.prior_eta, var, e.f2v_eta[:n][fold])
                np.add.at(e.store.prior_lam, var, e.f2v_lam[:n][fold])
            batch.compact(~gone)
        if elim is not None:
            joint.conditional = elim.eliminate()
        remaps = {}
        for name, st in self.stores.items():
            keep = ~removed[name]
            remap = np.full(st.n, -1, dtype=np.int64)
            remap[keep] = np.arange(int(keep.sum()))
            if not keep.all():   # (a store that keeps everything keeps its indices)
                st.compact(keep)
            remaps[name] = remap
        for batch in self.batches.values():
            for e in batch.edges:
                if removed[e.store.name].any():
                    e.var[: batch.n] = remaps[e.store.name][e.var[: batch.n]]
        self._scatter.clear()
        if elim is not None:
            elim.add_marginals(remaps)
        return remaps

    # -- queries ---------------------------------------------------------------------
    def energy(self) -> float:
        """Total (unweighted, whitened) energy of all factors at the variables' current values."""
        total = 0.0
        for batch in self.batches.values():
            if batch.n and not batch.remote:
                points = [e.store.values[e.var[: batch.n]] for e in batch.edges]
                total += float(batch.linearise(points)[2].sum())
        return total
