"""Storage by type: the variable stores, the factor batches and the messages on their edges.

A :class:`VariableStore` holds every variable of one manifold (values, beliefs, optional unary priors)
in capacity-doubled arrays; a :class:`FactorBatch` holds every factor of one factor type with its
noise, robust kernel, regulariser state and one :class:`Edge` per slot, the per-edge messages. Indices
are rows of these arrays; a compaction (a sliding window's) keeps rows in order and the engine remaps
the indices.

Messages are canonical Gaussians ``(eta, Lambda)`` over a tangent-space step:

* factor-to-variable messages (``f2v``) are kept at the *variable's* current linearisation point and
  re-expressed to first order (``eta <- eta - Lambda d``) whenever that point moves;
* variable-to-factor messages (``v2f``) travel with the linearisation point they were computed at
  (``v2f_x``); a factor linearises at the points it received, so a stale message (dropout,
  communication failure) stays consistent with its own point.

A fixed variable sends a delta (:data:`FIXED_INFORMATION`), a remote one (another robot's mirror)
nothing: its messages arrive from the network. Assigning an attribute of a store, batch or edge (a
size, a replaced array) counts as a change of structure (:class:`_Tracked`), which rebuilds the
compiled iteration's plan; writing into their arrays does not.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from swarmcal.gbp import compiled as kernels
from swarmcal.gbp.linalg import _gather, _Scratch, spd_inverse
from swarmcal.gbp.robust import RobustKernel
from swarmcal.lie import Group
from swarmcal.lie.compiled import group_kind

#: Information given to the messages of a variable held fixed (``fixed=True``).
FIXED_INFORMATION = 1e8


#: assignments to the attributes of the engine's containers so far (:class:`_Tracked`)
_CHANGES = [0]


class _Tracked:
    """Base of the engine's containers (stores, batches, edges): assigning any attribute (a size, a
    replaced array) counts as a change of structure, which rebuilds the compiled iteration's
    :class:`~swarmcal.gbp.plan._Plan`; writing into their arrays does not."""

    def __setattr__(self, name: str, value) -> None:
        super().__setattr__(name, value)
        _CHANGES[0] += 1


def _grow(a: np.ndarray, capacity: int) -> np.ndarray:
    out = np.zeros((capacity,) + a.shape[1:], dtype=a.dtype)
    out[: len(a)] = a
    return out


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
        ``compiled``: by :func:`swarmcal.gbp.compiled.shift` where the group has a compiled ``plus``."""
        kind = group_kind(self.group) if compiled else None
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
        #: the factor type's compiled linearisation (:func:`swarmcal.gbp.compiled.linearisation`), if it has one
        self.compiled_linearisation = kernels.linearisation(factor)
        kinds = [group_kind(st.group) for st in stores]
        #: the slots' groups for the compiled moves (:func:`swarmcal.lie.compiled.group_kind`), None if one has none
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
