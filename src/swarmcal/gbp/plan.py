"""The compiled iteration's plan and threads.

A :class:`_Plan` holds the arguments of an iteration's kernel calls (:mod:`swarmcal.gbp.compiled`), built
once per graph structure, and draws every dropout decision of an iteration at once, in the order of
the numpy passes' draws (the same random stream); :class:`_Workers` runs a pass's independent calls
(chunks of rows, stores, batches) on threads on graphs of at least :data:`PARALLEL_ROWS` factor rows.
The calls of a pass write disjoint rows, so the threaded results are the serial ones bit for bit.
"""

from __future__ import annotations

import functools
import itertools
from collections.abc import Callable
from concurrent.futures import ThreadPoolExecutor
from types import SimpleNamespace
from typing import TYPE_CHECKING

import numpy as np

from swarmcal.gbp import compiled as kernels
from swarmcal.gbp.storage import FIXED_INFORMATION, FactorBatch, VariableStore
from swarmcal.lie.compiled import group_kind

if TYPE_CHECKING:
    from swarmcal.gbp.graph import FactorGraph

#: Rows of a factor batch processed together: the intermediates of a chunk stay in cache.
CHUNK = 4096

#: Factor rows from which the compiled iteration runs its passes on threads (``GBPConfig.threads``):
#: below, waking the threads costs more than they save (a robot's own sub-graph, MR.CLAM's window).
PARALLEL_ROWS = 4000

#: Rows of a chunk when the passes run on threads: smaller chunks share the work out evenly.
PARALLEL_CHUNK = 1024

EdgeMask = Callable[[FactorBatch, int, str], "np.ndarray | None"]
"""``mask(batch, slot, direction) -> (n,) bool`` of edges whose message is delivered this
iteration (``direction`` is ``"f2v"`` or ``"v2f"``); ``None`` delivers all. Only edges between
robots (``external``) obey it, and it is called only for slots that have some."""


def _run_serial(calls: list[Callable[[], int | None]]) -> int:
    """Run every call in turn; the sum of the counts they return (None: 0). The serial :meth:`_Workers.run`."""
    return sum(call() or 0 for call in calls)


class _Workers:
    """Runs the independent kernel calls of one pass on the calling thread and ``threads - 1`` others.

    Each thread takes the next call from a shared counter, so the caller does the whole pass itself
    when the others are not scheduled (a busy core delays nothing). The kernels release the GIL."""

    def __init__(self, threads: int) -> None:
        self.threads = threads
        self.pool = ThreadPoolExecutor(threads - 1, thread_name_prefix="swarmcal-gbp")

    def run(self, calls: list[Callable[[], int | None]]) -> int:
        """Run every call once; the sum of the counts they return (None: 0)."""
        counter = itertools.count()

        def work() -> int:
            total = 0
            while (i := next(counter)) < len(calls):
                total += calls[i]() or 0
            return total

        others = [self.pool.submit(work) for _ in range(self.threads - 1)]
        total = work()
        return total + sum(f.result() for f in others)


@functools.cache
def _workers(threads: int) -> _Workers | None:
    """The process's shared :class:`_Workers` of ``threads`` threads (None for one)."""
    return _Workers(threads) if threads > 1 else None


class _Plan:
    """The arguments of the compiled iteration's kernel calls, built once per graph structure.

    Views and tuples of the batches' and stores' arrays, the chunks' own work arrays and the
    dropout draws' layout, so that an iteration is a short loop of kernel calls: per factor batch
    and chunk the linearisation and :func:`~swarmcal.gbp.compiled.factor_update` (weights,
    regulariser, moves, messages); per store :func:`~swarmcal.gbp.compiled.store_update`; per batch
    :func:`~swarmcal.gbp.compiled.outgoing_all`; and one draw of every dropout decision. It stays
    valid until an attribute of a store, batch or edge is assigned (a factor or variable added or
    removed, an array replaced: :class:`~swarmcal.gbp.storage._Tracked`), or a batch, a store or the
    dropout rates change.
    """

    def __init__(self, graph: "FactorGraph", key: tuple) -> None:
        cfg = graph.config
        self.key = key
        rows = sum(b.n for b in graph.batches.values() if not b.remote)
        #: the workers of the passes (None: serial), and the rows of a chunk
        self.workers = _workers(graph.threads) if rows >= PARALLEL_ROWS else None
        self.chunk = CHUNK if self.workers is None else PARALLEL_CHUNK
        self.factors: dict[str, SimpleNamespace] = {}
        self.stores: dict[str, tuple | None] = {}
        self.v2f: dict[str, SimpleNamespace] = {}
        segments = []  # (batch, slot, start) of the delivery decisions, in the order they are drawn
        total = 0
        for name, b in graph.batches.items():
            if b.n and not b.remote:
                self.factors[name] = self._factor(b, total)
                segments += [(b, i, total + i * b.n) for i in range(len(b.edges))]
                total += len(b.edges) * b.n
        for name, st in graph.stores.items():
            if st.n:
                self.stores[name] = self._store(graph, st)
        for name, b in graph.batches.items():
            if b.n:
                self.v2f[name] = self._outgoing(b, total)
                segments += [(b, i, total + i * b.n) for i in range(len(b.edges))]
                total += len(b.edges) * b.n
        self.total, self.segments = total, segments
        drawn, rates = np.zeros(total, dtype=bool), []
        for b, i, start in segments if cfg.dropout_external > 0 or cfg.dropout_internal > 0 else ():
            drop = np.where(b.edges[i].external[: b.n], cfg.dropout_external, cfg.dropout_internal)
            if (drop > 0).any():  # the draws of FactorGraph._updated, in its order
                drawn[start:start + b.n] = True
                rates.append(drop)
        self.drawn = drawn if drawn.any() else None
        self.rates = np.concatenate(rates) if rates else None
        #: the delivery decisions of an iteration, refilled by :meth:`draw` (the calls of :meth:`calls` read it)
        self.keep = np.ones(total, dtype=bool)
        self._calls: tuple | None = None
        self._calls_jitter: float | None = None

    @staticmethod
    def _flat(a: np.ndarray) -> np.ndarray:
        return a.reshape(len(a), -1)

    @staticmethod
    def _external(b: FactorBatch) -> list[int]:
        """The slots of ``b`` with an edge between robots (the only ones a network mask can change)."""
        return [i for i, e in enumerate(b.edges) if e.external[: b.n].any()]

    def _factor(self, b: FactorBatch, start: int) -> SimpleNamespace:
        E, n = b.edges, b.n
        chunks = []
        for lo in range(0, n, self.chunk):
            rows = slice(lo, min(lo + self.chunk, n))
            k = rows.stop - lo
            chunks.append(SimpleNamespace(
                rows=rows, lo=lo, points=tuple(e.v2f_x[rows] for e in E),
                meas=None if b.meas is None else b.meas[rows], sigma=b.sigma[rows],
                JR=np.empty((k, b.factor.residual_dim, b.offsets[-1] + 1)), scale=np.empty(k),
                steps=tuple(np.empty((k, e.store.dim)) for e in E)))
        return SimpleNamespace(
            batch=b, start=start, stop=start + len(E) * n, chunks=chunks, external=self._external(b),
            robust=kernels.ROBUST_CODES[b.robust],
            values=tuple(self._flat(e.store.values) for e in E), var=tuple(e.var for e in E),
            v2f_x=tuple(self._flat(e.v2f_x) for e in E), v2f_eta=tuple(e.v2f_eta for e in E),
            v2f_lam=tuple(e.v2f_lam for e in E), f2v_eta=tuple(e.f2v_eta for e in E),
            f2v_lam=tuple(e.f2v_lam for e in E))

    def _store(self, graph: "FactorGraph", st: VariableStore) -> tuple | None:
        """The arguments of :func:`~swarmcal.gbp.compiled.store_update` but the jitter (None: the generic update)."""
        edges = [(b, e) for b in graph.batches.values() for e in b.edges if e.store is st and b.n]
        kind = group_kind(st.group)
        if kind is None or not edges:
            return None
        return (kind, st.n, st.prior_eta, st.prior_lam, st.belief_eta, st.belief_lam, self._flat(st.values),
                st.fixed, st.remote), (
                np.empty((st.n, st.dim)), np.empty(st.n, dtype=bool), tuple(e.var for _, e in edges),
                tuple(e.f2v_eta for _, e in edges), tuple(e.f2v_lam for _, e in edges),
                np.array([b.n for b, _ in edges], dtype=np.int64))

    def _outgoing(self, b: FactorBatch, start: int) -> SimpleNamespace:
        E = b.edges
        return SimpleNamespace(start=start, stop=start + len(E) * b.n, external=self._external(b),
                               var=tuple(e.var for e in E), rest=(
            tuple(e.store.belief_eta for e in E), tuple(e.store.belief_lam for e in E),
            tuple(self._flat(e.store.values) for e in E), tuple(e.store.fixed for e in E),
            tuple(e.store.remote for e in E), tuple(e.f2v_eta for e in E), tuple(e.f2v_lam for e in E),
            tuple(e.v2f_eta for e in E), tuple(e.v2f_lam for e in E), tuple(self._flat(e.v2f_x) for e in E),
            FIXED_INFORMATION, b.n))

    def draw(self, rng: np.random.Generator) -> np.ndarray:
        """Which messages ``(total,)`` are delivered this iteration if the network delivers them all:
        the dropout decisions of every segment, drawn at once (the stream of ``_updated``'s draws)."""
        keep = self.keep
        keep.fill(True)
        if self.drawn is not None:
            keep[self.drawn] = rng.random(len(self.rates)) >= self.rates
        return keep

    def calls(self, graph: "FactorGraph") -> tuple:
        """The kernel calls of an iteration on :attr:`keep`, built once per plan (and jitter):
        ``(factors, serial, stores, serial_stores, outgoing)``, as :meth:`FactorGraph._compiled_iterate`
        runs them (the factor chunks with compiled kernels, those without, the compiled store updates, the
        stores without, the variable-to-factor messages)."""
        jitter = graph.config.jitter
        if self._calls is None or self._calls_jitter != jitter:
            keep = self.keep
            factors, serial = [], []
            for f in self.factors.values():
                b = f.batch
                upd = keep[f.start:f.stop].reshape(len(b.edges), b.n)
                calls = [functools.partial(graph._compiled_chunk, f, c, upd) for c in f.chunks]
                (factors if b.kinds is not None and b.compiled_linearisation is not None else serial).extend(calls)
            stores = [functools.partial(kernels.store_update, *args[0], jitter, *args[1])
                      for args in self.stores.values() if args is not None]
            serial_stores = [graph.stores[name] for name, args in self.stores.items() if args is None]
            outgoing = [functools.partial(kernels.outgoing_all, v.var,
                                          keep[v.start:v.stop].reshape(len(graph.batches[name].edges),
                                                                       graph.batches[name].n), *v.rest)
                        for name, v in self.v2f.items()]
            self._calls, self._calls_jitter = (factors, serial, stores, serial_stores, outgoing), jitter
        return self._calls

    def delivered(self, keep: np.ndarray, entry: SimpleNamespace, b: FactorBatch, direction: str,
                  mask: EdgeMask | None) -> np.ndarray:
        """``(S, n)`` view of ``keep`` for one batch's edges, with the network's deliveries ``mask``."""
        upd = keep[entry.start:entry.stop].reshape(len(b.edges), b.n)
        if mask is not None:
            for i in entry.external:
                arrived = mask(b, i, direction)
                if arrived is not None:
                    upd[i] &= arrived | ~b.edges[i].external[: b.n]
        return upd
