"""Vectorised Gaussian Belief Propagation on Lie groups.

Storage is by type. A :class:`VariableStore` holds every variable of one manifold
(values, beliefs, optional unary priors) in capacity-doubled arrays; a
:class:`FactorBatch` holds every factor of one factor type with its per-edge
messages. An iteration is one batched call per factor batch and one per store:
no Python loop over factors, variables or edges.

Messages are canonical Gaussians ``(eta, Lambda)`` over a tangent-space step:

* factor-to-variable messages (``f2v``) are kept at the *variable's* current
  linearisation point and re-expressed to first order (``eta <- eta - Lambda d``)
  whenever that point moves;
* variable-to-factor messages (``v2f``) travel with the linearisation point they
  were computed at; a factor linearises at the points it received, so a stale
  message (dropout, communication failure) stays consistent with its own point.

A factor's message to slot ``i`` is the Schur complement onto slot ``i`` of the joint of
the factor and its incoming messages from the other slots (plus the regulariser's
prior ``lambda I`` on slot ``i``), computed with small inverses only, never the joint's.
With ``J_k``, ``r`` whitened and scaled by the square root of the robust weight:

* one other slot ``j``: in information form, with ``A = J_j^T J_j + Lambda_j + lambda I``
  (``Lambda_j`` the incoming message), ``Lambda_i = J_i^T J_i - J_i^T J_j A^-1 J_j^T J_i``;
* more: in the residual space (matrix inversion lemma), with the incoming covariances
  ``C_k = (Lambda_k + lambda I)^-1`` and ``S_i = I + sum_{k != i} J_k C_k J_k^T``,
  ``Lambda_i = J_i^T S_i^-1 J_i`` and ``eta_i = -J_i^T S_i^-1 (r + sum_{k != i} J_k C_k eta_k)``.

Each inverted block gets the relative jitter of :func:`spd_inverse` (``GBPConfig.jitter``
times its diagonal as a block of the joint), which keeps blocks without information
(a new variable with the regulariser off) invertible.
"""

from __future__ import annotations

import math
import functools
import itertools
import os
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass, field
from types import SimpleNamespace
from typing import Callable, Literal

import numpy as np
import scipy.sparse as sp

from swarmcal import kernels
from swarmcal.lie import Group

RobustKernel = Literal["none", "dcs", "huber"]
Backend = Literal["auto", "numba", "numpy"]

#: Information given to the messages of a variable held fixed (``fixed=True``).
FIXED_INFORMATION = 1e8

#: Rows of a factor batch processed together: the intermediates of a chunk stay in cache.
CHUNK = 4096

#: Factor rows from which the compiled iteration runs its passes on threads (``GBPConfig.threads``):
#: below, waking the threads costs more than they save (a robot's own sub-graph, MR.CLAM's window).
PARALLEL_ROWS = 4000

#: Rows of a chunk when the passes run on threads: smaller chunks share the work out evenly.
PARALLEL_CHUNK = 1024


@dataclass
class Regulariser:
    """The paper's adaptive regulariser: a zero-mean prior ``N^-1(0, lambda I)`` on each factor's step.

    ``lambda`` starts at ``initial``; it is multiplied by ``up`` when the factor's energy
    rose by more than ``threshold`` since the previous iteration and divided by ``down``
    otherwise, then clipped to ``[minimum, maximum]``. ``maximum = inf, minimum = 0`` is
    the paper's literal schedule (:meth:`paper`). The default cap keeps the step control
    without letting factors whose energy must rise on the way to the optimum freeze their
    variables; the floor keeps it able to react within a few rises after a long descent
    (from ``10 / 9^k`` it would need ``k`` rises). Neither changes the fixed point's mean.
    """

    initial: float = 10.0
    up: float = 11.0
    down: float = 9.0
    threshold: float = 1e-4
    maximum: float = 10.0
    minimum: float = 1e-3
    enabled: bool = True

    @classmethod
    def paper(cls) -> "Regulariser":
        """The literal schedule of the paper (unbounded lambda)."""
        return cls(maximum=np.inf, minimum=0.0)

    @classmethod
    def off(cls) -> "Regulariser":
        return cls(enabled=False)

    def update(self, lam: np.ndarray, energy: np.ndarray, previous: np.ndarray) -> np.ndarray:
        """New lambda ``(n,)`` from the current and previous energies; NaN previous = no update."""
        rose = energy - previous > self.threshold
        new = np.where(rose, lam * self.up, lam / self.down)
        new = np.clip(new, self.minimum, self.maximum)
        return np.where(np.isnan(previous), lam, new)


#: The residual dimension at which DCS's ``Phi`` is given (the paper's 3-dof range-bearing).
DCS_REFERENCE_DIM = 3


@functools.cache
def dcs_threshold(phi: float, dim: int) -> float:
    """DCS's ``Phi`` for a ``dim``-dof residual: the energy at the same chi-square quantile as ``phi`` at
    :data:`DCS_REFERENCE_DIM` dof (10 at 3 dof: 5.54 at 1, 7.97 at 2, 15.2 at 6), so that every factor
    type down-weights the same share of its inliers (1.9 % at the paper's 10)."""
    from scipy.stats import chi2

    return float(chi2.ppf(chi2.cdf(phi, DCS_REFERENCE_DIM), dim)) if dim != DCS_REFERENCE_DIM else float(phi)


def robust_weight(energy: np.ndarray, kernel: RobustKernel, dcs_phi: float = 10.0,
                  huber_k: float = 1.345, dim: int = DCS_REFERENCE_DIM) -> np.ndarray:
    """Information scale ``(n,)`` of a robust kernel for whitened energies ``E = r^T Lambda r`` of
    ``dim``-dof residuals.

    DCS (paper): ``s = min(1, 2 Phi / (Phi + E))``, information scaled by ``s^2``, ``Phi`` =
    :func:`dcs_threshold` ``(dcs_phi, dim)``.
    Huber on the Mahalanobis distance ``|r| = sqrt(E)``: weight ``min(1, k / |r|)``.
    """
    if kernel == "none":
        return np.ones_like(energy)
    if kernel == "dcs":
        phi = dcs_threshold(dcs_phi, dim)
        s = np.minimum(1.0, 2.0 * phi / (phi + energy))
        return s * s
    if kernel == "huber":
        norm = np.sqrt(energy)
        return np.where(norm <= huber_k, 1.0, huber_k / np.maximum(norm, huber_k))
    raise ValueError(f"unknown robust kernel {kernel!r}; expected 'none', 'dcs' or 'huber'")


def _grow(a: np.ndarray, capacity: int) -> np.ndarray:
    out = np.zeros((capacity,) + a.shape[1:], dtype=a.dtype)
    out[: len(a)] = a
    return out


def _symmetrise(a: np.ndarray) -> np.ndarray:
    return 0.5 * (a + np.swapaxes(a, -1, -2))


class _Scratch:
    """Work arrays reused across iterations, by name (views of flat buffers that only grow).

    A fresh temporary of 0.1-4 MB is mapped anew by the allocator on every call and costs
    one page fault per 4 KiB page, more than the arithmetic on it; the engine keeps its
    per-batch intermediates here instead. A view is valid until its name is asked for again.
    """

    def __init__(self) -> None:
        self._buffers: dict[str, np.ndarray] = {}

    def __call__(self, name: str, shape: tuple[int, ...]) -> np.ndarray:
        size = math.prod(shape)
        buf = self._buffers.get(name)
        if buf is None or buf.size < size:
            buf = self._buffers[name] = np.empty(size if buf is None else max(size, 2 * buf.size))
        return buf[:size].reshape(shape)


def _cholesky_inverse(a: np.ndarray, ws: _Scratch) -> np.ndarray:
    """Lower-triangular ``M (B, n, n)`` with ``a^-1 = M^T M`` for SPD ``a (B, n, n)`` (lower triangle read).

    Cholesky ``a = L L^T`` and ``M = L^-1`` by loops over the small dimension on a batch-last
    copy, each step one vectorised operation over the batch (numpy's batched LAPACK calls
    cost several times as much per small matrix). Returns a scratch array.
    """
    B, n = a.shape[0], a.shape[-1]
    L = ws("chol_L", (n, n, B))
    np.copyto(L, a.transpose(1, 2, 0))
    t = ws("chol_t", (n, n, B))
    s = ws("chol_s", (n, B))
    for j in range(n):
        col = L[j:, j]
        if j:
            np.multiply(L[j:, :j], L[j, :j], out=t[: n - j, :j])
            np.subtract(col, np.sum(t[: n - j, :j], axis=1, out=s[: n - j]), out=col)
        np.sqrt(L[j, j], out=L[j, j])
        np.divide(1.0, L[j, j], out=L[j, j])  # the diagonal holds 1 / L_jj, the diagonal of M
        np.multiply(L[j + 1:, j], L[j, j], out=L[j + 1:, j])
    for i in range(1, n):  # row i of M from the rows above it: M_i: = -M_ii sum_k L_ik M_k:
        np.multiply(L[:i, :i], L[i, :i, None], out=t[:i, :i])
        np.sum(t[:i, :i], axis=0, out=s[:i])
        np.multiply(s[:i], L[i, i], out=s[:i])
        np.negative(s[:i], out=L[i, :i])
        L[i - 1, i:] = 0.0
    M = ws("chol_M", (B, n, n))
    np.copyto(M, L.transpose(2, 0, 1))
    return M


def _quad(P: np.ndarray, A: np.ndarray, p: int, out: np.ndarray, ws: _Scratch) -> np.ndarray:
    """``A[..., :p]^T P^-1 A`` into ``out (B, p, q)`` for SPD ``P (B, n, n)`` and ``A (B, n, q)``."""
    M = _cholesky_inverse(P, ws)
    X = np.matmul(M, A, out=ws("quad_X", A.shape))
    Xt = ws("quad_Xt", (len(A), p, A.shape[1]))
    np.copyto(Xt, X[..., :p].transpose(0, 2, 1))
    return np.matmul(Xt, X, out=out)


def _gather(a: np.ndarray, idx: np.ndarray, out: np.ndarray) -> np.ndarray:
    """``a[idx]`` into ``out`` (``np.take`` buffers ``out`` unless ``mode`` is given; indices are valid)."""
    return np.take(a, idx, axis=0, out=out, mode="clip")


def _add_jitter(a: np.ndarray, diag: np.ndarray, mean_diag: np.ndarray, jitter: float) -> None:
    """``a (B, n, n) += jitter diag + (jitter^2 mean_diag + 1e-300) I`` on the diagonal, in place."""
    dv = a.reshape(len(a), -1)[:, :: a.shape[-1] + 1]
    dv += jitter * diag + (jitter * jitter * mean_diag + 1e-300)[:, None]


def spd_inverse(a: np.ndarray, jitter: float = 0.0) -> np.ndarray:
    """Inverse ``(..., n, n)`` of a batch of symmetric positive semi-definite matrices.

    ``jitter`` adds ``jitter`` times each diagonal element (plus ``jitter**2`` times the mean
    diagonal, for blocks with no information at all, such as a new variable) to the
    diagonal: a relative Levenberg-style nudge that keeps rank-deficient joints invertible
    without changing results to any precision that matters.
    """
    shape = np.shape(a)
    a = np.array(a, dtype=float).reshape((-1,) + shape[-2:])
    if jitter > 0.0:
        diag = np.diagonal(a, axis1=-2, axis2=-1).copy()
        _add_jitter(a, diag, np.mean(diag, axis=-1), jitter)
    M = _cholesky_inverse(a, _Scratch())
    return _symmetrise(np.swapaxes(M, -1, -2) @ M).reshape(shape)


#: assignments to the attributes of the engine's containers so far (:class:`_Tracked`)
_CHANGES = [0]


class _Tracked:
    """Base of the engine's containers (stores, batches, edges): assigning any attribute (a size, a
    replaced array) counts as a change of structure, which rebuilds the compiled iteration's
    :class:`_Plan`; writing into their arrays does not."""

    def __setattr__(self, name: str, value) -> None:
        super().__setattr__(name, value)
        _CHANGES[0] += 1


def _kept_rows(keep: np.ndarray) -> tuple[int, np.ndarray | slice]:
    """``(k, rows)`` of a compaction that keeps ``keep (n,) bool``: a slice where the rows removed are the
    first ones (a window's oldest), which copies faster than the mask."""
    k = int(keep.sum())
    return k, slice(len(keep) - k, None) if keep[len(keep) - k:].all() else keep


class VariableStore(_Tracked):
    """All variables of one manifold: values ``(n, *param_shape)``, beliefs over tangent steps.

    ``prior_eta (n, d)``, ``prior_lam (n, d, d)``: a unary Gaussian on each variable's step,
    expressed at its current value (used for marginalised history); zero by default.
    """

    def __init__(self, name: str, group: Group, capacity: int = 16) -> None:
        self.name = name
        self.group = group
        self.dim = group.tangent_dim
        self.n = 0
        d = self.dim
        self.values = np.zeros((capacity,) + tuple(group.param_shape))
        self.belief_eta = np.zeros((capacity, d))
        self.belief_lam = np.zeros((capacity, d, d))
        self.prior_eta = np.zeros((capacity, d))
        self.prior_lam = np.zeros((capacity, d, d))
        self.owner = np.zeros(capacity, dtype=np.int64)
        self.fixed = np.zeros(capacity, dtype=bool)
        self.remote = np.zeros(capacity, dtype=bool)

    _arrays = ("values", "belief_eta", "belief_lam", "prior_eta", "prior_lam", "owner", "fixed", "remote")

    def add(self, values: np.ndarray, owner: np.ndarray | int = 0, fixed: bool | np.ndarray = False,
            remote: bool | np.ndarray = False) -> np.ndarray:
        """Append ``k`` variables with initial ``values (k, *param_shape)``; returns their indices ``(k,)``.

        ``fixed``: held constant (sends a delta). ``remote``: another robot's variable mirrored
        here; it is never updated locally and its variable-to-factor messages (and value)
        are written by whoever receives them from the network.
        """
        values = np.asarray(values, dtype=float).reshape((-1,) + tuple(self.group.param_shape))
        k = len(values)
        if self.n + k > len(self.values):
            capacity = max(2 * len(self.values), self.n + k)
            for name in self._arrays:
                setattr(self, name, _grow(getattr(self, name), capacity))
        idx = np.arange(self.n, self.n + k)
        self.values[idx] = values
        for name in ("belief_eta", "belief_lam", "prior_eta", "prior_lam"):   # (a compaction leaves old rows)
            getattr(self, name)[idx] = 0.0
        self.owner[idx] = owner
        self.fixed[idx] = fixed
        self.remote[idx] = remote
        self.n += k
        return idx

    def compact(self, keep: np.ndarray) -> None:
        """Keep only variables ``keep (n,) bool``, in order (indices change: see ``marginalise``)."""
        k, rows = _kept_rows(keep)
        for name in self._arrays:
            a = getattr(self, name)
            a[:k] = a[: self.n][rows]
        self.n = k

    def shift(self, idx: np.ndarray, delta: np.ndarray, compiled: bool = False) -> None:
        """Move variables ``idx`` by ``delta (k, d)``: values ``X <- X (+) delta``; priors and beliefs follow.
        ``compiled``: by :func:`kernels.shift` where the group has a compiled ``plus``."""
        kind = kernels.group_kind(self.group) if compiled else None
        if kind is not None:
            kernels.shift(kind, self.values.reshape(len(self.values), -1), idx, delta, self.prior_eta,
                          self.prior_lam, self.belief_eta, self.belief_lam)
            return
        self.values[idx] = self.group.plus(self.values[idx], delta)
        for eta, lam in ((self.prior_eta, self.prior_lam), (self.belief_eta, self.belief_lam)):
            lam_idx = lam[idx]
            if lam is self.belief_lam or lam_idx.any():  # most stores have no prior
                eta[idx] -= np.matmul(lam_idx, delta[..., None])[..., 0]

    def covariance(self) -> np.ndarray:
        """Marginal covariances ``(n, d, d)`` of the tangent step at the current values."""
        return spd_inverse(self.belief_lam[: self.n], jitter=1e-12)


@dataclass
class Edge(_Tracked):
    """Messages on the edges of one factor slot; arrays have the batch's capacity as first axis."""

    store: VariableStore
    var: np.ndarray          # (cap,) variable index in ``store``
    external: np.ndarray     # (cap,) bool: the factor's owner differs from the variable's
    v2f_x: np.ndarray        # (cap, *param_shape) linearisation point received by the factor
    v2f_eta: np.ndarray      # (cap, d) at v2f_x
    v2f_lam: np.ndarray      # (cap, d, d)
    f2v_eta: np.ndarray      # (cap, d) at the variable's current value
    f2v_lam: np.ndarray      # (cap, d, d)

    _arrays = ("var", "external", "v2f_x", "v2f_eta", "v2f_lam", "f2v_eta", "f2v_lam")

    def grow(self, capacity: int) -> None:
        for name in self._arrays:
            setattr(self, name, _grow(getattr(self, name), capacity))


class FactorBatch(_Tracked):
    """All factors of one factor type, with their noise, robust kernel, regulariser state and edges."""

    def __init__(self, name: str, factor, stores: list[VariableStore], robust: RobustKernel = "none",
                 capacity: int = 16) -> None:
        self.name = name
        self.factor = factor
        #: a batch of other robots' factors: their messages arrive over the network
        self.remote = bool(getattr(factor, "remote", False))
        self.robust: RobustKernel = robust
        self.n = 0
        self.meas: np.ndarray | None = None
        self.sigma = np.zeros((capacity, factor.residual_dim))
        self.owner = np.zeros(capacity, dtype=np.int64)
        self.lam = np.zeros(capacity)
        self.energy = np.full(capacity, np.nan)
        self.weight = np.ones(capacity)
        #: an opaque id per factor for its builder (a robot node's inter-robot edge id), kept by compaction
        self.tag = np.zeros(capacity, dtype=np.uint64)
        #: Perturb-and-MAP lanes through a window (:class:`swarmcal.marginals.WindowLanes`): each factor's
        #: perturbations ``(cap, m, K)`` of its whitened residual, NaN until drawn; None when not tracked
        self.lanes: np.ndarray | None = None
        self.edges = []
        for store in stores:
            if store.group is not None and store.group.tangent_dim != store.dim:
                raise ValueError(f"store {store.name} has an inconsistent dimension")
            d = store.dim
            self.edges.append(Edge(
                store=store, var=np.zeros(capacity, dtype=np.int64), external=np.zeros(capacity, dtype=bool),
                v2f_x=np.zeros((capacity,) + tuple(store.group.param_shape)),
                v2f_eta=np.zeros((capacity, d)), v2f_lam=np.zeros((capacity, d, d)),
                f2v_eta=np.zeros((capacity, d)), f2v_lam=np.zeros((capacity, d, d))))
        self.offsets = np.cumsum([0] + [s.dim for s in stores])
        #: the factor type's compiled linearisation (:func:`kernels.linearisation`), if it has one
        self.compiled_linearisation = kernels.linearisation(factor)
        kinds = [kernels.group_kind(st.group) for st in stores]
        #: the slots' groups for the compiled moves (:func:`kernels.group_kind`), None if one has none
        self.kinds = None if None in kinds else np.array(kinds, dtype=np.int64)

    def add(self, variables: list[np.ndarray], measurement: np.ndarray | None, sigma: np.ndarray,
            owner: np.ndarray | int, initial_lambda: float, tag: np.ndarray | int = 0) -> np.ndarray:
        """Append ``k`` factors; ``variables[i] (k,)`` are slot-i indices. Returns factor indices ``(k,)``."""
        k = len(np.atleast_1d(variables[0]))
        if self.n + k > len(self.sigma):
            capacity = max(2 * len(self.sigma), self.n + k)
            for name in ("sigma", "owner", "lam", "weight", "tag"):
                setattr(self, name, _grow(getattr(self, name), capacity))
            self.energy = np.concatenate([self.energy, np.full(capacity - len(self.energy), np.nan)])
            for name in ("meas", "lanes"):
                if getattr(self, name) is not None:
                    setattr(self, name, _grow(getattr(self, name), capacity))
            for edge in self.edges:
                edge.grow(capacity)
        idx = np.arange(self.n, self.n + k)
        if measurement is not None:
            measurement = np.asarray(measurement, dtype=float)
            if self.meas is None:
                self.meas = np.zeros((len(self.sigma),) + measurement.shape[1:])
            self.meas[idx] = measurement
        self.sigma[idx] = np.broadcast_to(sigma, (k, self.factor.residual_dim))
        self.owner[idx] = owner
        self.lam[idx] = initial_lambda
        self.energy[idx] = np.nan
        self.weight[idx] = 1.0
        self.tag[idx] = tag
        if self.lanes is not None:
            self.lanes[idx] = np.nan
        rows = slice(self.n, self.n + k)
        for edge, var in zip(self.edges, variables):
            var = np.asarray(var, dtype=np.int64)
            st = edge.store
            edge.var[rows] = var
            edge.external[rows] = st.owner[var] != self.owner[rows]
            edge.v2f_x[rows] = st.values[var]
            # the first variable-to-factor messages: the beliefs (no factor-to-variable message yet), as _outgoing
            eta, lam = edge.v2f_eta[rows], edge.v2f_lam[rows]
            _gather(st.belief_eta, var, eta)
            _gather(st.belief_lam, var, lam)
            _silence(st, var, eta, lam)
            edge.f2v_eta[rows] = 0.0
            edge.f2v_lam[rows] = 0.0
        self.n += k
        return idx

    _arrays = ("sigma", "owner", "lam", "energy", "weight", "meas", "tag", "lanes")

    def compact(self, keep: np.ndarray) -> None:
        """Keep only factors ``keep (n,) bool``, in order, with their messages."""
        k, rows = _kept_rows(keep)
        for obj, names in [(self, self._arrays)] + [(e, e._arrays) for e in self.edges]:
            for name in names:
                a = getattr(obj, name)
                if a is not None:
                    a[:k] = a[: self.n][rows]
        self.n = k

    def linearise(self, points: list[np.ndarray] | None = None, rows: np.ndarray | slice | None = None,
                  compiled: bool = False):
        """Whitened residuals ``(k, m)``, stacked Jacobians ``(k, m, D)`` and energies ``(k,)`` of the
        factors ``rows`` (default: all ``n``).

        ``points`` (one per slot, for those rows) default to the linearisation points the factors
        received (``v2f_x``). ``compiled``: by the type's compiled linearisation, if it has one.
        """
        rows = slice(0, self.n) if rows is None else rows
        if points is None:
            points = [e.v2f_x[rows] for e in self.edges]
        meas = None if self.meas is None else self.meas[rows]
        if compiled and self.compiled_linearisation is not None:
            sigma = self.sigma[rows]
            JR = np.empty(sigma.shape + (self.offsets[-1] + 1,))
            self.compiled_linearisation(tuple(np.ascontiguousarray(x) for x in points), meas, sigma, JR)
            r = JR[..., -1]
            return r, JR[..., :-1], np.sum(r * r, axis=-1)
        r, jac = self.factor.linearize(tuple(points), meas)
        inv_sigma = 1.0 / self.sigma[rows]
        r = r * inv_sigma
        J = np.concatenate(jac, axis=-1) * inv_sigma[..., None]
        return r, J, np.sum(r * r, axis=-1)

    def _linearise_into(self, ws: _Scratch, rows: slice, compiled: bool = False) -> np.ndarray:
        """``[J_0 | J_1 | ... | r] (k, m, D + 1)`` of factors ``rows``, whitened, at the received points
        (scratch ``"JR"``); by the compiled linearisation when ``compiled`` and the type has one."""
        m, o = self.factor.residual_dim, self.offsets
        meas = None if self.meas is None else self.meas[rows]
        points = tuple(e.v2f_x[rows] for e in self.edges)
        n = len(points[0])
        JR = ws("JR", (n, m, o[-1] + 1))
        if compiled and self.compiled_linearisation is not None:
            self.compiled_linearisation(points, meas, self.sigma[rows], JR)
            return JR
        r, jac = self.factor.linearize(points, meas)
        inv_sigma = np.divide(1.0, self.sigma[rows], out=ws("inv_sigma", (n, m)))
        for k, jk in enumerate(jac):
            np.multiply(jk, inv_sigma[..., None], out=JR[..., o[k]:o[k + 1]])
        np.multiply(r, inv_sigma, out=JR[..., o[-1]])
        return JR


def _outgoing(store: VariableStore, var: np.ndarray, f2v_eta: np.ndarray, f2v_lam: np.ndarray,
              eta: np.ndarray, lam: np.ndarray, where: np.ndarray, ws: _Scratch) -> None:
    """Variable-to-factor messages (belief divided by the factor's message) into ``eta (k, d)``,
    ``lam (k, d, d)`` on rows ``where (k,)``; fixed variables send a delta, remote ones (whose
    messages arrive from the network) nothing."""
    np.subtract(_gather(store.belief_eta, var, ws("out_eta", eta.shape)), f2v_eta, out=eta,
                where=where[:, None])
    np.subtract(_gather(store.belief_lam, var, ws("out_lam", lam.shape)), f2v_lam, out=lam,
                where=where[:, None, None])
    _silence(store, var, eta, lam, where)


def _silence(store: VariableStore, var: np.ndarray, eta: np.ndarray, lam: np.ndarray,
             where: np.ndarray | None = None) -> None:
    """On the rows ``where (k,)`` (default all) of the messages ``eta (k, d)``, ``lam (k, d, d)`` from the
    variables ``var (k,)``: a fixed variable's is a delta, a remote one's (it arrives from the network) none."""
    remote, fixed = store.remote[var], store.fixed[var]
    if where is not None:
        remote, fixed = remote & where, fixed & where
    if remote.any():
        eta[remote] = 0.0
        lam[remote] = 0.0
    if fixed.any():
        eta[fixed] = 0.0
        lam[fixed] = FIXED_INFORMATION * np.eye(store.dim)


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


EdgeMask = Callable[[FactorBatch, int, str], "np.ndarray | None"]
"""``mask(batch, slot, direction) -> (n,) bool`` of edges whose message is delivered this
iteration (``direction`` is ``"f2v"`` or ``"v2f"``); ``None`` delivers all. Only edges between
robots (``external``) obey it, and it is called only for slots that have some."""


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
    and chunk the linearisation and :func:`kernels.factor_update` (weights, regulariser, moves,
    messages); per store :func:`kernels.store_update`; per batch :func:`kernels.outgoing_all`; and
    one draw of every dropout decision. It stays valid until an
    attribute of a store, batch or edge is assigned (a factor or variable added or removed, an
    array replaced: :class:`_Tracked`), or a batch, a store or the dropout rates change.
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
        """The arguments of :func:`kernels.store_update` but the jitter (None: the generic update)."""
        edges = [(b, e) for b in graph.batches.values() for e in b.edges if e.store is st and b.n]
        kind = kernels.group_kind(st.group)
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


@dataclass
class GBPConfig:
    """Settings of the message-passing schedule.

    ``dropout_internal`` / ``dropout_external``: fraction of messages on edges inside one
    robot / between robots that are not updated in an iteration (the stale message
    stands). ``damping``: ``new <- (1 - damping) new + damping old`` for factor messages.
    ``backend``: ``"numba"`` runs the hot path in the compiled kernels of
    :mod:`swarmcal.kernels` (the ``fast`` extra), ``"numpy"`` in batched numpy; ``"auto"``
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
        joint with mean diagonal ``mean_diag (n,)`` (see :func:`spd_inverse`)."""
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
