"""Marginal covariances of a converged GBP graph, computed by each owner (robot) for its own variables.

GBP's means are exact at a fixed point, its beliefs' covariances are not: every robot's own
sub-graph is loopy (``T_WB(t) - T_WS(t) - T_BS - T_WS(t+1) - T_WB(t+1)`` through the static
calibration, and the same through ``t_BM``), and loopy Gaussian BP counts the information
around a loop more than once (Weiss & Freeman, Neural Computation 13(10), 2001: exact means,
overconfident variances). ``docs/results.md`` (section "Consistency of the marginal
covariances") has the measurements.

* :func:`local_marginals` ("local"; what a robot process computes): each owner solves its own
  sub-graph exactly, linearised at the current (converged) values, with the rest of the graph summarised by the
  GBP messages it already holds: the factor-to-variable messages of other owners' factors
  into its variables, and for its factors' variables owned by others (or mirrored remote
  ones) the messages those variables sent (their belief less this owner's factors, what GBP
  calls the cavity). The loops inside a robot are solved exactly; only the loops through
  other robots are left to BP. This is a region-based approximation with one region per
  robot (Yedidia, Freeman & Weiss, IEEE Trans. Inf. Theory 51(7), 2005) evaluated once at the
  fixed point; it needs no message beyond those GBP already exchanged. Cost per robot: one
  sparse LU of its own information matrix and a solve for its own variables' columns.
* :func:`perturb_and_map` ("pam", the default): Perturb-and-MAP (Papandreou & Yuille, ICCV 2011):
  ``K`` perturbed copies of the problem linearised at the converged point, each factor's
  whitened residual offset by a standard normal draw, solved side by side by the robots
  (conjugate gradients preconditioned by each robot's own exact block solve, exchanging only
  boundary values); the spread of the ``K`` solutions estimates the exact marginal covariance,
  loops through other robots included, and is Rao-Blackwellised per robot (exact within the
  robot, sampled only for what the others add).
* ``"beliefs"``: the plain GBP beliefs (:meth:`swarmcal.gbp.VariableStore.covariance`).

A windowed solve records the method's covariance of every step before it leaves the graph
(:class:`swarmcal.team.solve.Recorder`); :func:`team_covariance` fills an estimate at the end. In a
window "pam" is :class:`WindowLanes`: lanes that live as long as their factors and are carried past the
window by its marginalisation, so that their spread is the windowed estimator's own error covariance
(the window's marginal factors double count what the other robots' messages brought in; Perturb-and-MAP
of the window's graph alone would take them at their word).
"""

from __future__ import annotations

import time
import zlib
from dataclasses import dataclass, field
from typing import Literal

import numpy as np
import scipy.sparse as sp
import scipy.sparse.linalg as spla

from swarmcal.gbp.elimination import Links, links_down
from swarmcal.gbp.graph import FactorGraph
from swarmcal.gbp.robust import robust_weight
from swarmcal.gbp.storage import FactorBatch

CovarianceMethod = Literal["local", "beliefs", "pam"]

#: Relative jitter on the diagonal of each local information matrix (directions without
#: information, such as a variable no factor has reached, stay invertible).
JITTER = 1e-9

#: Right-hand sides solved together in :func:`local_marginals` (bounds the dense work array).
CHUNK = 2048


@dataclass
class Marginals:
    """Covariances ``cov[store] (n, d, d)`` of the tangent steps at the current values, for every
    variable its owner computed (others, fixed and remote ones: zero), with the cost per owner:
    ``owners (R,)`` the owner ids, ``seconds (R,)`` wall time of each owner's own work (its share
    of the vectorised assembly included), ``dims (R,)`` the size of each owner's system,
    ``extra_bytes (R,)`` what each sent beyond GBP's own messages."""

    cov: dict[str, np.ndarray]
    owners: np.ndarray
    seconds: np.ndarray
    dims: np.ndarray
    extra_bytes: np.ndarray
    info: dict = field(default_factory=dict)
    #: Perturb-and-MAP's lane steps ``steps[store] (n, d, K)`` of every variable (:class:`WindowLanes`), else None
    steps: dict[str, np.ndarray] | None = None


class _Columns:
    """Columns of the owners' local systems, stacked block-diagonally: owner ``o`` has the
    contiguous columns ``bounds[k]:bounds[k + 1]`` (``owners[k] = o``); a key is (owner, store,
    variable)."""

    def __init__(self, graph: FactorGraph, keys: list[tuple[np.ndarray, int, np.ndarray]]) -> None:
        names = list(graph.stores)
        self.names, self.dims = names, np.array([graph.stores[n].dim for n in names])
        size = max([graph.stores[n].n for n in names] + [1])
        own = np.concatenate([k[0] for k in keys])
        which = np.concatenate([np.full(len(k[2]), k[1]) for k in keys])
        var = np.concatenate([k[2] for k in keys])
        code = np.unique((own * len(names) + which) * size + var)
        self.size, self.code = size, code
        var_u, rest = code % size, code // size
        which_u, own_u = rest % len(names), rest // len(names)
        d = self.dims[which_u]
        self.start = np.concatenate([[0], np.cumsum(d)])
        self.owners = np.unique(own_u)
        self.bounds = self.start[np.searchsorted(own_u, np.concatenate([self.owners, [np.iinfo(np.int64).max]]))]
        self.owner_of, self.which_of, self.var_of = own_u, which_u, var_u
        self.total = int(self.start[-1])

    def col(self, owner: np.ndarray, which: int, var: np.ndarray) -> np.ndarray:
        """First column ``(k,)`` of each key (-1 when it has none)."""
        code = (np.asarray(owner) * len(self.names) + which) * self.size + np.asarray(var)
        pos = np.searchsorted(self.code, code)
        pos = np.minimum(pos, len(self.code) - 1)
        return np.where(self.code[pos] == code, self.start[pos], -1)


def _free(store, var: np.ndarray) -> np.ndarray:
    return ~store.fixed[var]


def _owned(store, var: np.ndarray) -> np.ndarray:
    return ~store.fixed[var] & ~store.remote[var]


def _owner(a: np.ndarray, merged: bool) -> np.ndarray:
    """Owner ids ``a``, or all zeros for the union graph as one owner (``merged``)."""
    return np.zeros_like(a) if merged else a


def _foreign(batch: FactorBatch, slot: int, merged: bool) -> tuple[np.ndarray, np.ndarray]:
    """Factors ``(k,)`` of ``batch`` whose slot-``slot`` variable is not their owner's own, and those variables."""
    n, e = batch.n, batch.edges[slot]
    var = e.var[:n]
    st = e.store
    cross = st.remote[var] if merged else (st.owner[var] != batch.owner[:n]) | st.remote[var]
    f = np.flatnonzero(cross & _free(st, var))
    return f, var[f]


class _Blocks:
    """COO triplets of an ``(n, columns)`` matrix (default square: the stacked local systems), built block by
    block (positions as flat ``row * columns + col``)."""

    def __init__(self, n: int, columns: int | None = None) -> None:
        self.n, self.m = n, n if columns is None else columns
        self.flat: list[np.ndarray] = []
        self.vals: list[np.ndarray] = []

    def add(self, ca: np.ndarray, cb: np.ndarray, blocks: np.ndarray) -> None:
        """Add ``blocks (k, da, db)`` at rows ``ca (k,) + arange(da)`` and columns ``cb + arange(db)``."""
        keep = (ca >= 0) & (cb >= 0)
        if not keep.all():
            ca, cb, blocks = ca[keep], cb[keep], blocks[keep]
        if not len(ca):
            return
        da, db = blocks.shape[1], blocks.shape[2]
        self.flat.append(((ca * self.m + cb)[:, None, None] + (np.arange(da) * self.m)[:, None]
                          + np.arange(db)).ravel())
        self.vals.append(blocks.ravel())

    def add_coo(self, M: sp.coo_matrix, column: int = 0) -> None:
        """Add the entries of ``M``, its columns from ``column`` on."""
        self.flat.append(M.row.astype(np.int64) * self.m + M.col + column)
        self.vals.append(M.data)

    def add_joint(self, c: np.ndarray, blocks: np.ndarray) -> None:
        """Add ``blocks (k, D, D)`` at rows and columns ``c (k, D)`` (``-1``: a row and column left out)."""
        flat = c[:, :, None] * self.m + c[:, None, :]
        ok = c >= 0
        if ok.all():
            self.flat.append(flat.ravel())
            self.vals.append(blocks.ravel())
        else:
            both = ok[:, :, None] & ok[:, None, :]
            self.flat.append(flat[both])
            self.vals.append(blocks[both])

    def matrix(self) -> sp.csr_matrix:
        n, m = self.n, self.m
        if not self.flat:
            return sp.csr_matrix((n, m))
        flat = np.concatenate(self.flat)
        return sp.csr_matrix((np.concatenate(self.vals), (flat // m, flat % m)), shape=(n, m))

    def jittered(self) -> sp.csc_matrix:
        """The matrix of :func:`_jittered` (``H + JITTER |diag(H)| + tiny I``), as CSC without explicit zeros,
        in one pass: the diagonal is summed from the triplets and added as more of them (square only)."""
        n = self.n
        assert self.m == n, "a jittered matrix is square"
        flat = np.concatenate(self.flat) if self.flat else np.zeros(0, dtype=np.int64)
        vals = np.concatenate(self.vals) if self.vals else np.zeros(0)
        on = flat % (n + 1) == 0   # row == column
        flat, vals = (np.concatenate([flat, np.arange(n) * (n + 1)]),
                      np.concatenate([vals, _jitter(np.bincount(flat[on] // (n + 1), vals[on], minlength=n))]))
        # the CSR of H^T (columns as rows) is the CSC of H
        t = sp.csr_matrix((vals, (flat % n, flat // n)), shape=(n, n))
        t.eliminate_zeros()
        return sp.csc_matrix((t.data, t.indices, t.indptr), shape=(n, n))


def _block(H: sp.csc_matrix, lo: int, hi: int) -> sp.csc_matrix:
    """The diagonal block ``H[lo:hi, lo:hi]`` of a block-diagonal CSC ``H`` whose columns ``lo:hi`` have
    entries in rows ``lo:hi`` only (one owner's system in the stack), without indexing."""
    a, b = H.indptr[lo], H.indptr[hi]
    return sp.csc_matrix((H.data[a:b], H.indices[a:b] - lo, H.indptr[lo:hi + 1] - a), shape=(hi - lo, hi - lo))


def _keys(graph: FactorGraph, merged: bool) -> list[tuple[np.ndarray, int, np.ndarray]]:
    """(owner, store, variable) of every owned variable and of every other owner's variable one of an
    owner's factors touches."""
    names = list(graph.stores)
    keys = []
    for w, name in enumerate(names):
        st = graph.stores[name]
        var = np.flatnonzero(_owned(st, np.arange(st.n)))
        keys.append((_owner(st.owner[var], merged), w, var))
    for batch in graph.batches.values():
        if batch.remote or not batch.n:
            continue
        for slot, e in enumerate(batch.edges):
            f, var = _foreign(batch, slot, merged)
            keys.append((_owner(batch.owner[f], merged), names.index(e.store.name), var))
    return keys


def local_system(graph: FactorGraph, robust: bool = True, noise: tuple | None = None, merged: bool = False,
                 messages: bool = True, jitter: bool = False, links: Links | None = None
                 ) -> tuple[_Columns, sp.csr_matrix | sp.csc_matrix, np.ndarray | None]:
    """The owners' local information matrices, stacked block-diagonally (see :func:`local_marginals`).

    Each owner's block: its factors' ``w J^T J`` at the current values (``w`` the robust weight
    there), the unary priors of its variables, the factor-to-variable messages of other owners'
    (and remote) factors into its variables (less the factor's regulariser ``lambda I`` where the
    factor is in this graph), and for each other owner's variable its factors touch, that
    variable's message to one of them plus that factor's message back, less all of this owner's
    factors' messages to it (the variable's belief without this owner's factors).

    With ``noise = (rng, K)`` it also returns the right-hand sides ``(columns, K)``
    ``-sum_f J_f^T n_f`` with ``n_f`` standard normal per factor and lane (and ``L z`` for each unary
    prior ``L L^T``): the perturbations of Perturb-and-MAP. ``merged``: the whole graph as one
    owner's, i.e. the union graph's information matrix. ``rng`` may be an :class:`OwnerDraws` (each
    owner's draws its own, reproducible by that owner alone). ``messages=False``: no GBP message terms,
    only each owner's own factors and priors (on its own and the foreign columns they touch): the owners'
    shares, which sum to the union graph's information (what :class:`PamOwner` splits over the links).
    ``jitter``: the matrix :func:`_jittered` makes of it instead (CSC). ``links``: which inter-robot edges
    can carry messages now; a factor across a link that is down is taken as each side holds it
    (:func:`_add_cut`: the last messages that crossed stand), not as one factor of the union graph, and
    its owner's copy of the other robot's variable is not summarised through it (the variable's message
    it holds is stale, so the cavity of the fresh ones would not be its belief less this factor).
    """
    cols = _Columns(graph, _keys(graph, merged))
    rng, K = noise if noise is not None else (None, 0)
    G = np.zeros((cols.total, K)) if noise is not None else None
    names = cols.names
    blocks = _Blocks(cols.total)
    cfg = graph.config
    for w, name in enumerate(names):   # unary priors (marginalised history)
        st = graph.stores[name]
        var = np.flatnonzero(_owned(st, np.arange(st.n)))
        if len(var) and st.prior_lam[var].any():
            _add_priors(blocks, G, cols.col(_owner(st.owner[var], merged), w, var), st.prior_lam[var], rng,
                        f"prior/{name}", st.owner[var])
    for batch in graph.batches.values():
        n = batch.n
        if not n:
            continue
        owner = _owner(batch.owner[:n], merged)
        if not batch.remote:   # this owner's factors, exactly
            r, J, energy = batch.linearise([e.store.values[e.var[:n]] for e in batch.edges], compiled=graph.compiled)
            if robust and batch.robust != "none":
                J = J * np.sqrt(robust_weight(energy, batch.robust, cfg.dcs_phi, cfg.huber_k,
                                                   batch.factor.residual_dim))[:, None, None]
            o = batch.offsets
            c = [cols.col(owner, names.index(e.store.name), e.var[:n]) for e in batch.edges]
            rows = np.concatenate([np.where(ca[:, None] >= 0, ca[:, None] + np.arange(o[a + 1] - o[a]), -1)
                                   for a, ca in enumerate(c)], axis=1)   # (n, D): each row's column
            down = list(links_down(batch, links).values())   # rows with a link to another robot down
            cut = np.logical_or.reduce(down) if down else None
            live = slice(None) if cut is None else ~cut
            blocks.add_joint(rows[live], (np.swapaxes(J, 1, 2) @ J)[live])
            draws = None
            if G is not None:
                draws = (rng.factor_lanes(batch) if isinstance(rng, WindowLanes) else
                         _normal(rng, f"factor/{batch.name}", batch.owner[:n], (J.shape[1], K)))
                g = -np.swapaxes(J, 1, 2) @ draws
                if cut is not None:
                    g[cut] = 0.0
                for a in range(len(batch.edges)):
                    _scatter(G, c[a], g[:, o[a]:o[a + 1]])
            if cut is not None:
                _add_cut(blocks, G, batch, np.flatnonzero(cut), J, rows, c, draws, rng, arrived=merged)
        if not messages:
            continue
        for slot, e in enumerate(batch.edges):
            st, var = e.store, e.var[:n]
            vown = _owner(st.owner[var], merged)
            other = vown != owner
            if not batch.remote and not (other.any() or st.remote[var].any()):
                continue   # only the owner's own variables: no message terms
            w = names.index(st.name)
            mine = _owned(st, var)
            into = np.flatnonzero(mine & (other | batch.remote))  # others' messages to mine
            if len(into):
                lam = e.f2v_lam[into]
                if not batch.remote:   # (a message that never arrived, zero, less lambda: nothing, not less)
                    lam = _psd(lam - batch.lam[into, None, None] * np.eye(st.dim))
                c = cols.col(vown[into], w, var[into])
                blocks.add(c, c, lam)
            if batch.remote:
                continue
            f, fv = _foreign(batch, slot, merged)   # my factors' messages to others' variables, taken back
            if cut is not None:
                fv, f = fv[~cut[f]], f[~cut[f]]
            if len(f):
                c = cols.col(owner[f], w, fv)
                blocks.add(c, c, -e.f2v_lam[f])
                first = np.unique(c, return_index=True)[1]
                blocks.add(c[first], c[first], e.v2f_lam[f[first]] + e.f2v_lam[f[first]])
    return cols, blocks.jittered() if jitter else blocks.matrix(), G


def _psd(a: np.ndarray) -> np.ndarray:
    """Symmetric ``a (k, d, d)`` with its negative eigenvalues set to zero."""
    w, V = np.linalg.eigh(0.5 * (a + np.swapaxes(a, 1, 2)))
    return (V * np.maximum(w, 0.0)[:, None, :]) @ np.swapaxes(V, 1, 2)


def _add_cut(blocks: _Blocks, G: np.ndarray | None, batch: FactorBatch, f: np.ndarray, J: np.ndarray,
             rows: np.ndarray, c: list[np.ndarray], draws: np.ndarray | None, rng, arrived: bool = True) -> None:
    """The factors ``f (k,)`` of ``batch`` whose link to another robot is down, as each side holds them (the
    last message that crossed stands): on the owner's side the factor with the other robots' variables
    summarised by the messages it last received from them (a Schur complement onto its own slots; ``J
    (n, m, D)`` its whitened Jacobians, ``rows (n, D)`` and ``c`` its columns), and on the other side the
    factor's last message that arrived there (a unary prior; ``arrived=False``: left to the caller, whose
    other owners add the messages of others' factors anyway). With ``G``, the perturbations: the factor's
    ``draws (n, m, K)`` through the same Schur complement, and a draw from each summarising message's and
    each arrived message's information (neither has lanes of its own)."""
    n, o, S = batch.n, batch.offsets, len(batch.edges)
    external = np.array([e.external[:n][f] for e in batch.edges])   # (S, k)
    codes = (1 << np.arange(S)) @ external
    for code in np.unique(codes):
        sel = f[codes == code]
        outs = [a for a in range(S) if code >> a & 1]
        ins = [a for a in range(S) if not code >> a & 1]
        ci = np.concatenate([np.arange(o[a], o[a + 1]) for a in ins])
        co = np.concatenate([np.arange(o[a], o[a + 1]) for a in outs])
        Js = J[sel]
        H = np.swapaxes(Js, 1, 2) @ Js
        held = np.zeros((len(sel), len(co), len(co)))   # the messages the factor last received
        at = 0
        for a in outs:
            d = o[a + 1] - o[a]
            held[:, at:at + d, at:at + d] = _psd(batch.edges[a].v2f_lam[sel])
            at += d
        A = H[:, ci[:, None], co] @ np.linalg.pinv(H[:, co[:, None], co] + held, hermitian=True)
        blocks.add_joint(rows[sel][:, ci], H[:, ci[:, None], ci] - A @ H[:, co[:, None], ci])
        if G is not None:
            g = -np.swapaxes(Js, 1, 2) @ draws[sel]
            L = np.linalg.cholesky(held + 1e-12 * np.eye(len(co)))
            u = L @ _normal(rng, f"held/{batch.name}", batch.owner[sel], (len(co), G.shape[1]))
            gi = g[:, ci] - A @ (g[:, co] + u)
            at = 0
            for a in ins:
                d = o[a + 1] - o[a]
                _scatter(G, c[a][sel], gi[:, at:at + d])
                at += d
        for a in outs if arrived else []:   # the other side: what arrived there from the factor, less its regulariser
            e = batch.edges[a]
            message = _psd(e.f2v_lam[sel] - batch.lam[sel, None, None] * np.eye(e.store.dim))
            _add_priors(blocks, G, c[a][sel], message, rng, f"arrived/{batch.name}", e.store.owner[e.var[sel]])


def _add_priors(blocks: _Blocks, G: np.ndarray | None, c: np.ndarray, lam: np.ndarray, rng, what: str,
                owners: np.ndarray) -> None:
    """Unary priors ``lam (k, d, d)`` at first columns ``c (k,)`` into ``blocks`` and, with ``G``, their
    Perturb-and-MAP perturbations ``L z`` (``lam = L L^T``; ``z`` the draws ``what`` of ``owners (k,)``)."""
    blocks.add(c, c, lam)
    if G is not None:
        L = np.linalg.cholesky(lam + 1e-12 * np.eye(lam.shape[1]))
        _scatter(G, c, L @ _normal(rng, what, owners, (lam.shape[1], G.shape[1])))


def _scatter(G: np.ndarray, c: np.ndarray, g: np.ndarray) -> None:
    """``G[c + arange(d)] += g (k, d, K)`` where ``c >= 0``."""
    keep = c >= 0
    np.add.at(G, c[keep, None] + np.arange(g.shape[1]), g[keep])


def _jitter(diagonal: np.ndarray) -> np.ndarray:
    """What :func:`_jittered` adds to a matrix of diagonal ``diagonal (n,)``: ``JITTER |d| + tiny``."""
    d = np.abs(diagonal)
    floor = JITTER * max(float(np.mean(d)) if len(d) else 0.0, 1e-300) * JITTER
    return JITTER * d + floor


def _jittered(H: sp.csr_matrix) -> sp.csc_matrix:
    """``H + JITTER diag(H) + tiny I`` (see :data:`JITTER`)."""
    return (H + sp.diags(_jitter(H.diagonal()))).tocsc()


def local_marginals(graph: FactorGraph, stores: list[str] | None = None, robust: bool = True,
                    merged: bool = False, rows: dict[str, np.ndarray] | None = None,
                    links: Links | None = None) -> Marginals:
    """Exact local marginals (see the module docstring) of the variables of ``stores`` (default: all),
    each owner solving its own system of :func:`local_system` (``merged``: the whole graph as one
    owner's, i.e. the exact marginals of the union graph at the current values, a reference).
    ``rows``: only these variables ``(k,)`` of the stores it names (the others' blocks stay zero;
    the solves cost in proportion to the columns asked for). ``links``: :func:`local_system`'s.

    Returns covariances of the tangent steps at the current values: exact for a single owner's graph
    (linear-Gaussian factors); with several owners, the loops through other owners and the
    boundary messages (computed by loopy BP) are approximations.
    """
    start = time.perf_counter()
    cols, H, _ = local_system(graph, robust, merged=merged, jitter=True, links=links)
    names = stores if stores is not None else list(graph.stores)
    cov = {name: np.zeros((graph.stores[name].n, graph.stores[name].dim, graph.stores[name].dim)) for name in names}
    wanted = []   # per store: the keys whose covariance is asked for (owned by the key's owner) and their owners
    for name in names:
        st = graph.stores[name]
        sel = np.flatnonzero(cols.which_of == cols.names.index(name))
        var = cols.var_of[sel]
        ok = _owned(st, var) & (_owner(st.owner[var], merged) == cols.owner_of[sel])
        if rows is not None and name in rows:
            ok &= np.isin(var, rows[name])
        sel = sel[ok]
        wanted.append((name, sel, np.searchsorted(cols.owners, cols.owner_of[sel])))
    assembly = time.perf_counter() - start
    seconds = np.zeros(len(cols.owners))
    for k in range(len(cols.owners)):
        t0 = time.perf_counter()
        lo, hi = cols.bounds[k], cols.bounds[k + 1]
        mine = [(name, sel[at == k]) for name, sel, at in wanted if (at == k).any()]
        if mine:
            lu = _factorise(_block(H, lo, hi))
            for name, sel in mine:
                cov[name][cols.var_of[sel]] = _inverse_blocks(lu, _diagonal_columns(cols.start[sel] - lo,
                                                                                       graph.stores[name].dim))
        seconds[k] = time.perf_counter() - t0
    seconds += assembly / max(len(cols.owners), 1)
    return Marginals(cov, cols.owners, seconds, np.diff(cols.bounds), np.zeros(len(cols.owners), dtype=np.int64),
                     {"assembly_s": assembly})


def local_joint(graph: FactorGraph, variables: list[tuple[str, np.ndarray]], robust: bool = True,
                links: Links | None = None) -> np.ndarray:
    """Joint covariances ``(G, D, D)`` of groups of variables, each group one owner's, by the exact local
    solve of :func:`local_marginals`: ``variables`` per slot ``(store name, indices (G,))``, group ``g``
    the slots' ``g``-th variables (``D`` the sum of their dimensions, in slot order). What a windowed
    smoother needs of the window's oldest step and the static variables to carry the covariances back
    through the conditionals (:meth:`~swarmcal.team.graph.TeamGraph.smoothed_covariance`). ``links``:
    :func:`local_system`'s."""
    cols, H, _ = local_system(graph, robust, jitter=True, links=links)
    dims = [graph.stores[name].dim for name, _ in variables]
    G, D = len(variables[0][1]), int(sum(dims))
    out = np.zeros((G, D, D))
    first_store, first_var = variables[0]
    owners = graph.stores[first_store].owner[first_var]
    starts = np.stack([cols.col(owners, cols.names.index(name), var) for name, var in variables], axis=1)  # (G, S)
    if (starts < 0).any():
        raise ValueError("a variable of a group is not its owner's own")
    for k, owner in enumerate(cols.owners):
        lo, hi = cols.bounds[k], cols.bounds[k + 1]
        groups = np.flatnonzero(owners == owner)
        if not len(groups):
            continue
        lu = _factorise(_block(H, lo, hi))
        out[groups] = _inverse_blocks(lu, np.concatenate([_diagonal_columns(starts[groups, j] - lo, d)
                                                          for j, d in enumerate(dims)], axis=1))
    return out


def _factorise(H: sp.csc_matrix) -> spla.SuperLU:
    """Sparse ``L D L^T`` of a symmetric positive definite ``H`` as SuperLU's symmetric-mode LU (minimum
    degree on ``H^T + H``, diagonal pivots: the same permutation on both sides, ``U = D L^T``)."""
    return spla.splu(H, permc_spec="MMD_AT_PLUS_A", diag_pivot_thresh=0.0, options={"SymmetricMode": True})


def _inverse_blocks(lu: spla.SuperLU, columns: np.ndarray) -> np.ndarray:
    """Blocks ``(k, D, D)`` of ``H^-1`` on the columns ``columns (k, D)`` (row ``i``: block ``i``'s
    columns) from the factorisation ``lu`` of :func:`_factorise`: the solves ``H X = E`` for those
    columns of the identity, :data:`CHUNK` columns at a time."""
    n, (k, D) = lu.shape[0], columns.shape
    out = np.empty((k, D, D))
    step = max(1, CHUNK // D)
    for a in range(0, k, step):
        c = columns[a:a + step]
        E = np.zeros((n, c.size))
        E[c.ravel(), np.arange(c.size)] = 1.0
        X = lu.solve(E).reshape(n, len(c), D)
        block = X[c, np.arange(len(c))[:, None]]        # (g, D rows, D cols)
        out[a:a + step] = 0.5 * (block + np.swapaxes(block, 1, 2))
    return out


def _diagonal_columns(first: np.ndarray, dim: int) -> np.ndarray:
    """The columns ``(k, dim)`` of variables whose first columns are ``first (k,)``."""
    return first[:, None] + np.arange(dim)


class OwnerDraws:
    """Perturb-and-MAP's standard normal draws per owner: owner ``o``'s draws for its factors (or priors)
    of one kind ``what`` come from their own stream, seeded by ``(seed, o, what)``, in the order of its
    rows there. A robot so reproduces its own draws from its own sub-graph, whoever else is in the graph
    (:func:`perturb_and_map` with ``draws="owner"``, the robot nodes' covariance phase)."""

    def __init__(self, seed: int) -> None:
        self.seed = int(seed)

    def normal(self, what: str, owners: np.ndarray, shape: tuple[int, ...]) -> np.ndarray:
        """Draws ``(len(owners), *shape)`` for rows owned by ``owners (n,)``."""
        out = np.empty((len(owners), *shape))
        for o in np.unique(owners):
            rows = np.flatnonzero(owners == o)
            rng = np.random.default_rng([self.seed, int(o), zlib.crc32(what.encode())])
            out[rows] = rng.standard_normal((len(rows), *shape))
        return out


class WindowLanes:
    """Perturb-and-MAP through a sliding window: the lanes of the windowed estimator itself.

    A window's marginal factors summarise the steps that left it with the other robots' variables
    entering as their loopy GBP messages (:class:`~swarmcal.gbp.JointMarginal`), so they double count,
    and Perturb-and-MAP on the window's graph, which takes them for measurements, inherits that
    (``docs/results.md``, "With a sliding window"). Here a factor keeps its lane perturbations for as
    long as it lives (``FactorBatch.lanes``, drawn when it first meets a lane solve), and a marginal
    factor's are not drawn but carried: the Schur complement of the removed factors' perturbations and
    of their summarising messages, each moved by its variable's lane step (the elimination's
    ``lanes``). A lane is then the linear response of the windowed estimator, as it is, to one draw of
    all the noise it has seen, and the lanes' spread is that estimator's error covariance, double
    counting and all: the linearised estimator's ``Cov(L e) = L Sigma L^T`` sampled by ``L e_k``.
    The plain sample covariance of the ``samples`` lanes (their right-hand sides are no draws from
    ``N(0, H)``, so the Rao-Blackwellisation of :func:`perturb_and_map` does not apply). ``steps``: the
    lane steps of every variable from the last :meth:`solve`, what the next marginalisation carries.
    What has no lanes of its own (a unary store prior, the messages a link that is down left standing,
    :func:`_add_cut`) is perturbed by fresh draws at each solve."""

    def __init__(self, samples: int = 32, seed: int = 0) -> None:
        self.samples = samples
        self.rng = np.random.default_rng([int(seed), zlib.crc32(b"window lanes")])
        self.steps: dict[str, np.ndarray] | None = None

    def factor_lanes(self, batch: FactorBatch) -> np.ndarray:
        """The lanes ``(n, m, K)`` of ``batch``'s factors, drawing standard normals for those without."""
        n, K = batch.n, self.samples
        if batch.lanes is None or batch.lanes.shape[2] != K:
            batch.lanes = np.full((len(batch.sigma), batch.factor.residual_dim, K), np.nan)
        new = np.flatnonzero(np.isnan(batch.lanes[:n, 0, 0]))
        if len(new):
            batch.lanes[new] = self.rng.standard_normal((len(new), batch.factor.residual_dim, K))
        return batch.lanes[:n]

    def normal(self, what: str, owners: np.ndarray, shape: tuple[int, ...]) -> np.ndarray:
        """Fresh standard normal draws ``(len(owners), *shape)`` for what has no lanes."""
        return self.rng.standard_normal((len(owners), *shape))

    def start(self, graph: FactorGraph, cols: "_Columns") -> np.ndarray:
        """The CG's first guess ``(columns, K)``: the last solve's :attr:`steps` (:meth:`remap`-ped), zero
        for variables added since."""
        X0 = np.zeros((cols.total, self.samples))
        for w, name in enumerate(cols.names):
            old = (self.steps or {}).get(name)
            if old is None:
                continue
            sel = np.flatnonzero(cols.which_of == w)
            sel = sel[cols.var_of[sel] < len(old)]
            X0[_diagonal_columns(cols.start[sel], graph.stores[name].dim)] = old[cols.var_of[sel]]
        return X0

    def remap(self, remaps: dict[str, np.ndarray]) -> None:
        """Move :attr:`steps` to the indices after a marginalisation (``remaps``: per store, old -> new, -1;
        what is not a store's, a remote factor's message lanes, was for this marginalisation only)."""
        if self.steps is None:
            return
        steps, self.steps = self.steps, {}
        for name, remap in remaps.items():
            old = steps.get(name)
            if old is not None:   # (rows past the solve's, added since, have no lanes yet)
                to = remap[: len(old)]
                new = np.zeros((int((remap >= 0).sum()),) + old.shape[1:])
                new[to[to >= 0]] = old[to >= 0]
                self.steps[name] = new

    def solve(self, graph: FactorGraph, stores: list[str] | None = None, iterations: int = 100,
              tol: float = 1e-4, links: Links | None = None) -> Marginals:
        """The lanes' covariances of ``stores`` at the graph's current point (:func:`perturb_and_map`)
        and their :attr:`steps`."""
        res = perturb_and_map(graph, self.samples, iterations, tol, stores=stores, draws=self, links=links)
        self.steps = res.steps
        return res


def lane_covariance(lanes: np.ndarray) -> np.ndarray:
    """The plain sample covariance ``(..., d, d)`` of lane steps ``(..., d, K)`` (zero-mean lanes)."""
    return lanes @ np.swapaxes(lanes, -1, -2) / lanes.shape[-1]


def _normal(rng: np.random.Generator | OwnerDraws | WindowLanes, what: str, owners: np.ndarray,
            shape: tuple[int, ...]) -> np.ndarray:
    """Standard normal draws ``(len(owners), *shape)``: from one generator in the graph's order, or per owner."""
    if isinstance(rng, (OwnerDraws, WindowLanes)):
        return rng.normal(what, np.asarray(owners), shape)
    return rng.standard_normal((len(owners), *shape))


class PamOwner:
    """One owner's share of Perturb-and-MAP's preconditioned conjugate gradients, the same math whoever
    drives it: :func:`perturb_and_map` in-process, a robot node over its links
    (:class:`swarmcal.deploy.pam.PamPhase`).

    ``rows (n, m)``: the owner's ``n`` rows of the union graph's information matrix ``H`` on the ``m``
    columns they touch; ``own (n,)``: where its own columns are among those (the others, in order, are
    its neighbours' boundary values); ``g (n, K)``: its rows of the ``K`` perturbed right-hand sides.
    Its own diagonal block ``H_oo`` is factorised once (the preconditioner). Per CG iteration the driver
    gives it the boundary values of ``p`` (:meth:`apply`) and the global sums of the partial dot
    products it returns (:meth:`step`, :meth:`next`); every owner takes the same decisions from the same
    sums. :meth:`finish` gives its covariances, Rao-Blackwellised. ``shared``: its rows whose ``z`` the
    neighbours are sent, kept at the precision ``shared_dtype`` they are sent in (a wire of float32), so
    that the neighbours' copies are its own bits."""

    def __init__(self, rows: sp.csr_matrix, own: np.ndarray, g: np.ndarray, tol: float = 1e-4,
                 shared: np.ndarray | None = None, shared_dtype: np.dtype = np.float64) -> None:
        self.rows, self.own, self.tol = rows.tocsr(), np.asarray(own), tol
        self.shared, self.shared_dtype = shared, np.dtype(shared_dtype)
        self.foreign = np.setdiff1d(np.arange(rows.shape[1]), self.own)
        self.lu = _factorise(self.rows[:, self.own].tocsc())
        self.g, self.x = g, np.zeros_like(g)
        self.r = g.copy()
        self.z = self.z0 = self.precondition(self.r)
        self.p = self.z.copy()
        self.Hp = np.zeros_like(g)
        #: the neighbours' part of the solution ``(m - n, K)``: the boundary values of ``p`` summed with this
        #: owner's own step lengths (the same bits as their own ``x`` there)
        self.xb = np.zeros((rows.shape[1] - len(self.own), g.shape[1]))
        self._pb = self.xb
        self.rz = self.rz0 = self.beta = np.ones(g.shape[1])
        self.residual = 1.0

    def warm(self, start: np.ndarray) -> None:
        """Start from ``start (m, K)`` (its own columns, then the neighbours' boundary, as :meth:`apply`):
        the residual ``g - H start`` on its rows; :attr:`x` and :attr:`xb` are the steps from there."""
        self.r = self.g - self.rows @ start
        self.z = self.z0 = self.precondition(self.r)
        self.p = self.z.copy()

    def precondition(self, r: np.ndarray) -> np.ndarray:
        """``H_oo^-1 r`` for ``r (n, K)``, its ``shared`` rows at ``shared_dtype``."""
        z = self.lu.solve(np.asfortranarray(r))
        if self.shared is not None and self.shared_dtype != z.dtype:
            z[self.shared] = z[self.shared].astype(self.shared_dtype)
        return z

    def partial_rz(self) -> np.ndarray:
        """This owner's part ``(K,)`` of ``r^T z`` per lane."""
        return np.sum(self.r * self.z, axis=0)

    def begin(self, rz: np.ndarray, reference: np.ndarray | None = None) -> None:
        """The global ``r^T z (K,)`` of the start; ``reference``: the one ``tol`` is relative to (default it)."""
        self.rz, self.rz0 = rz, np.maximum(rz if reference is None else reference, 1e-300)

    def apply(self, boundary: np.ndarray) -> np.ndarray:
        """``H p`` on its rows from its ``p`` and the neighbours' ``boundary (m - n, K)``; its part ``(K,)`` of ``p^T H p``."""
        v = np.empty((self.rows.shape[1], self.p.shape[1]))
        v[self.own], v[self.foreign] = self.p, boundary
        self._pb = boundary
        self.Hp = self.rows @ v
        return np.sum(self.p * self.Hp, axis=0)

    def step(self, pHp: np.ndarray) -> np.ndarray:
        """The CG step with the global ``p^T H p (K,)``; its part ``(K,)`` of the new ``r^T z``."""
        a = self.rz / np.maximum(pHp, 1e-300)
        self.x += a * self.p
        self.xb = self.xb + a * self._pb
        self.r -= a * self.Hp
        self.z = self.precondition(self.r)
        return self.partial_rz()

    def next(self, rz: np.ndarray) -> bool:
        """With the global new ``r^T z (K,)``: True if every lane has converged (``tol`` of its start),
        else the next search direction (False)."""
        self.residual = float(np.max(np.sqrt(np.maximum(rz, 0.0) / self.rz0)))
        if self.residual < self.tol:
            return True
        self.beta = rz / np.maximum(self.rz, 1e-300)   # a neighbour forms our boundary of p with it the same way
        self.p = self.z + self.beta * self.p
        self.rz = rz
        return False

    def finish(self, first: np.ndarray, dim: int) -> np.ndarray:
        """Covariances ``(k, dim, dim)`` of its variables whose first own columns are ``first (k,)``:
        ``(H_oo^-1)_blocks + mean_k m_k m_k^T`` with ``m_k = d_o,k - H_oo^-1 g_o,k = E[d_o | the rest]``
        (the law of total covariance: exact within the owner, sampled only for what the others add)."""
        d = (self.x - self.z0)[_diagonal_columns(first, dim)]   # (k, dim, K)
        return d @ np.swapaxes(d, 1, 2) / self.x.shape[1] + _inverse_blocks(self.lu, _diagonal_columns(first, dim))


def _owner_shares(graph: FactorGraph, robust: bool, seed: int, samples: int
                  ) -> tuple[_Columns, sp.csr_matrix, np.ndarray]:
    """The union graph's columns, information matrix and right-hand sides ``(columns, samples)`` assembled
    from every owner's own share (:func:`local_system` with ``messages=False``) with :class:`OwnerDraws`:
    the draws each robot node makes for itself."""
    own, M, Gs = local_system(graph, robust, (OwnerDraws(seed), samples), messages=False)
    cols = _Columns(graph, _keys(graph, merged=True))
    to = cols.col(np.zeros(len(own.code), dtype=np.int64), own.which_of, own.var_of)
    if (to < 0).any():
        raise ValueError("per-owner draws need the union graph (a factor touches a remote or fixed variable)")
    d = np.diff(own.start)
    src = np.arange(own.total)
    P = sp.csr_matrix((np.ones(own.total), (src, np.repeat(to - own.start[:-1], d) + src)),
                      shape=(own.total, cols.total))
    return cols, (P.T @ M @ P).tocsr(), P.T @ Gs


def _total(parts: list[np.ndarray]) -> np.ndarray:
    """The global sum ``(K,)`` of the owners' partial sums, in owner order (every owner gets the same bits)."""
    return np.sum(np.stack(parts), axis=0)


def perturb_and_map(graph: FactorGraph, samples: int = 32, iterations: int = 100, tol: float = 1e-4,
                    seed: int = 0, stores: list[str] | None = None, robust: bool = True,
                    draws: Literal["team", "owner"] | WindowLanes = "team", links: Links | None = None) -> Marginals:
    """Perturb-and-MAP covariances (see the module docstring) of ``stores`` (default: all).

    ``samples`` perturbed problems linearised at the current values: each factor's whitened residual
    offset by a standard normal draw (a unary prior's information vector by a draw from its
    information), so that a lane's MAP step ``d_k = H^-1 g_k`` is a draw from ``N(0, H^-1)``
    (``H`` the union graph's information matrix). They are solved side by side by conjugate
    gradients preconditioned by each owner's exact solve of its own diagonal block ``H_oo``
    (one sparse factorisation), until every lane's preconditioned residual falls below ``tol`` of
    its start, at most ``iterations`` iterations: per iteration each owner solves its block for the
    ``K`` lanes, sends its boundary values to the owners it shares factors with, and joins two sums
    per lane over the team (each owner's part is a :class:`PamOwner`, which the robot nodes drive over
    their links). The estimate is Rao-Blackwellised by owner (the law of total covariance; Siden,
    Lindgren, Bolin & Villani, J. Comput. Graph. Stat. 27(4), 2018, for single variables):
    ``Cov(d_o) = (H_oo^-1)_blocks + mean_k m_k m_k^T`` with ``m_k = E[d_o | the rest] = d_o,k - H_oo^-1
    g_o,k``, exact within the owner and sampled only for what the other owners add. ``draws``: "team",
    one generator over the whole graph; "owner", each owner's own (:class:`OwnerDraws`), what the robot
    nodes draw; a :class:`WindowLanes`, the factors' own lanes (plain sample covariances, and every
    variable's lane steps in ``steps``). ``links``: the inter-robot links up now (:func:`local_system`; with
    "team" and lanes; the robots' own phase runs over the links that are up). Returns per owner its share of the wall time (block work timed per owner, the rest
    divided evenly) and the bytes it sent (``extra_bytes``: boundary values at :data:`PAM_VALUE_BYTES` and
    sums at 8 bytes a number).
    """
    start = time.perf_counter()
    lanes = isinstance(draws, WindowLanes)
    if lanes:
        cols, H, G = local_system(graph, robust, (draws, draws.samples), merged=True, links=links)
    elif draws == "team":
        cols, H, G = local_system(graph, robust, (np.random.default_rng(seed), samples), merged=True, links=links)
    elif draws == "owner":
        cols, H, G = _owner_shares(graph, robust, seed, samples)
    else:
        raise ValueError(f"unknown draws {draws!r}; expected 'team' or 'owner'")
    H = _jittered(H).tocsr()
    if lanes:   # from the last solve's lane steps, where its variables are still there
        X0, G0 = draws.start(graph, cols), G
        G = G - H @ X0
    keys = np.arange(len(cols.code))
    key_owner = np.empty(len(keys), dtype=np.int64)
    for w, name in enumerate(cols.names):
        sel = keys[cols.which_of == w]
        key_owner[sel] = graph.stores[name].owner[cols.var_of[sel]]
    col_owner = np.repeat(key_owner, np.diff(cols.start))
    owners = np.unique(col_owner)
    seconds = np.zeros(len(owners))

    def timed(k: int, f, *args):
        t0 = time.perf_counter()
        out = f(*args)
        seconds[k] += time.perf_counter() - t0
        return out

    idx, need, team = [], [], []   # per owner: its columns, its neighbours' columns it reads, its CG share
    for k, o in enumerate(owners):
        t0 = time.perf_counter()
        i = np.flatnonzero(col_owner == o)
        rows = H[i]
        m = np.unique(rows.indices)
        idx.append(i)
        team.append(PamOwner(rows[:, m], np.searchsorted(m, i), G[i], tol))
        need.append(m[team[-1].foreign])
        seconds[k] += time.perf_counter() - t0
    rz = _total([timed(k, w.partial_rz) for k, w in enumerate(team)])
    reference = None
    if lanes:   # warm-started: converged to tol of the cold start's residual
        reference = _total([np.sum(G0[i] * w.lu.solve(np.asfortranarray(G0[i])), axis=0) for w, i in zip(team, idx)])
    for w in team:
        w.begin(rz, reference)
    p = np.empty_like(G)
    done = 0
    for done in range(1, iterations + 1):
        for w, i in zip(team, idx):
            p[i] = w.p
        pHp = _total([timed(k, w.apply, p[f]) for k, (w, f) in enumerate(zip(team, need))])
        rz = _total([timed(k, w.step, pHp) for k, w in enumerate(team)])
        converged = [w.next(rz) for w in team]   # every owner steps; from the same sums, the same decision
        if converged[0]:
            break
    names = stores if stores is not None else cols.names
    cov, steps = {}, None
    if lanes:   # the lanes' plain spread, and every variable's lane steps
        X = X0.copy()
        for worker, i in zip(team, idx):
            X[i] += worker.x
        steps = {}
        for w, name in enumerate(cols.names):
            st = graph.stores[name]
            sel = keys[cols.which_of == w]
            steps[name] = np.zeros((st.n, st.dim, G.shape[1]))
            steps[name][cols.var_of[sel]] = X[_diagonal_columns(cols.start[sel], st.dim)]
        cov = {name: lane_covariance(steps[name]) for name in names}
    for name in [] if lanes else names:   # Rao-Blackwellised by owner
        st = graph.stores[name]
        w = cols.names.index(name)
        sel = keys[cols.which_of == w]
        c = np.zeros((st.n, st.dim, st.dim))
        first = cols.start[sel]
        for k, (worker, i) in enumerate(zip(team, idx)):
            mine = np.flatnonzero(col_owner[first] == owners[k])
            if len(mine):
                c[cols.var_of[sel[mine]]] = timed(k, worker.finish, np.searchsorted(i, first[mine]), st.dim)
        cov[name] = c
    wall = time.perf_counter() - start
    seconds += (wall - seconds.sum()) / len(owners)
    coo = H.tocoo()
    cross = col_owner[coo.row] != col_owner[coo.col]
    pairs = np.unique(np.stack([coo.col[cross], col_owner[coo.row[cross]]]), axis=1)   # (column, receiver)
    boundary = np.bincount(np.searchsorted(owners, col_owner[pairs[0]]), minlength=len(owners))
    sent = done * samples * (PAM_VALUE_BYTES * boundary + 8 * 2)
    return Marginals(cov, owners, seconds, np.array([len(i) for i in idx]), sent.astype(np.int64),
                     {"iterations": done, "samples": G.shape[1], "wall_s": wall, "residual": team[0].residual}
                     | ({"lanes": "window"} if lanes else {}), steps)


METHODS = ("pam", "local", "beliefs")
#: Bytes of a boundary value of Perturb-and-MAP on the wire: float32, as the robot nodes send them by default
#: (:class:`swarmcal.deploy.node.WireConfig`; their sums are float64).
PAM_VALUE_BYTES = 4


def method_marginals(graph: FactorGraph, method: CovarianceMethod, stores: list[str], seed: int = 0,
                     rows: dict[str, np.ndarray] | None = None, links: Links | None = None
                     ) -> tuple[Marginals | None, str | None]:
    """``(marginals, None)`` of ``stores`` by ``method`` ("local" or "pam"), ``(None, None)`` for
    "beliefs", ``(None, why)`` where the method's system is singular (a forged but well-formed state,
    say: the caller keeps the beliefs). ``rows``: the variables needed, per store (at least these
    are computed; "local" computes only these). ``links``: :func:`perturb_and_map`'s."""
    if method not in METHODS:
        raise ValueError(f"unknown covariance method {method!r}; expected 'pam', 'local' or 'beliefs'")
    if method == "beliefs":
        return None, None
    try:
        return (local_marginals(graph, stores, rows=rows, links=links) if method == "local" else
                perturb_and_map(graph, stores=stores, seed=seed, links=links)), None
    except (np.linalg.LinAlgError, RuntimeError) as exc:
        return None, f"{method} failed ({exc}); the beliefs' covariances are written"


def team_covariance(est, team, pose_cov: np.ndarray, method: CovarianceMethod = "pam", seed: int = 0,
                    output: str = "smoothed", marginals: Marginals | None = None) -> dict:
    """Fill ``est``'s full covariances (``pose_cov``, ``bs_cov``, ``bm_cov``, spec frames) and sigmas for a
    :class:`~swarmcal.team.graph.TeamGraph` ``team`` by ``method``.

    ``pose_cov (n_local, K, d, d)``: the right-tangent covariances the solve recorded
    (:class:`~swarmcal.team.solve.Recorder`: the method's own for every step when steps leave a window
    or the filter output is written, else the beliefs); with "local" or "pam" those of the steps
    still in the graph (for the ``"filter"`` output only the newest step, the only one whose filter
    value is the graph's), and the calibration's, are replaced by the method's at the final point.
    Returns the method's cost per owner (``seconds``, ``extra_bytes`` means and maxima) and its ``info``.
    ``marginals``: the method's result computed elsewhere (a robot node's Perturb-and-MAP over its links).
    """
    from swarmcal.consistency import spec_covariance

    g, m = team.graph, team.mine
    pose_cov = np.array(pose_cov, dtype=float)
    calibrated = team.config.calibrate
    s = g.stores
    res, fallback = (marginals, None) if marginals is not None else method_marginals(
        g, method, ["T_WB", "T_BS", "t_BM"], seed, links=team.comm.links)
    if res is None:
        bs, bm = (s["T_BS"].covariance()[team.bs[m]], s["t_BM"].covariance()[team.bm[m]])
        cost = {"method": "beliefs"} | ({"fallback": fallback} if fallback else {})
    else:
        steps = np.arange(team.steps_added - 1 if output == "filter" else team.oldest, team.steps_added)
        pose_cov[:, steps] = res.cov["T_WB"][team.wb[m][:, steps]]
        bs, bm = res.cov["T_BS"][team.bs[m]], res.cov["t_BM"][team.bm[m]]
        cost = {"method": method, "seconds_per_robot_mean": float(res.seconds.mean()),
                "seconds_per_robot_max": float(res.seconds.max()),
                "extra_bytes_per_robot_mean": float(res.extra_bytes.mean()),
                "extra_bytes_per_robot_max": int(res.extra_bytes.max()), **res.info}
    est.pose_cov = spec_covariance(est.poses, pose_cov)
    est.pose_sigma = _sigma(est.pose_cov)
    if calibrated:
        est.bs_cov, est.bm_cov = spec_covariance(est.T_BS, bs), 0.5 * (bm + np.swapaxes(bm, 1, 2))
        est.bs_sigma, est.bm_sigma = _sigma(est.bs_cov), _sigma(est.bm_cov)
    return cost


def _sigma(cov: np.ndarray) -> np.ndarray:
    """Square roots ``(..., d)`` of the diagonals of ``cov (..., d, d)`` (negative rounding clipped)."""
    return np.sqrt(np.maximum(np.diagonal(cov, axis1=-2, axis2=-1), 0.0))
