"""The factor contract: batched residuals with analytic Jacobians, and a compiled linearisation.

A factor *type* is one small frozen dataclass (``Prior(SE3)``, ``Between(SE2)``,
``RangeBearing(3)``, ...). It declares

* ``name``: a readable identifier, e.g. ``"Between(SE3)"``;
* ``variable_groups``: the manifold of each slot;
* ``residual_dim``: ``m``;
* ``measurement_shape``: the shape of one measurement, or ``None`` when the
  factor has none (the calibration factors),

and evaluates a whole batch of ``B`` factors of that type in one call:

* ``residual(values, measurement) -> r``  with ``r: (B, m)``;
* ``linearize(values, measurement) -> (r, [J_0, J_1, ...])`` with
  ``J_i: (B, m, d_i) = dr / d delta_i`` for the right perturbation
  ``X_i (+) delta_i = X_i Exp(delta_i)`` of slot ``i``.

``values[i]`` is the batch of slot-``i`` elements, e.g. ``(B, 4, 4)`` for SE(3)
or ``(B, 3)`` for R^3, and ``measurement`` is ``(B, *measurement_shape)``.

Residual convention: ``r = h(X) (-) z``, the prediction minus the measurement
on the measurement manifold (``Log(z^-1 h)`` on a group, ``h - z`` on R^n,
the angle difference wrapped to (-pi, pi] on SO(2)). Factors without a
measurement return a relation that vanishes when it holds. The residual is
**unwhitened**: noise (sigmas), robust kernels and the regulariser belong to
the GBP engine, not to the factor.

Frames: ``T_AB`` is the pose of frame B in frame A (``p_A = T_AB * p_B``);
W world, B robot base, S sensor, M marker. Tangents are translation first.

Each factor type carries its own compiled linearisation (:meth:`Factor.compiled_linearisation`), in
the module of the factor, beside its numpy residual, as jaxls costs carry their residual: the engine
(:mod:`swarmcal.gbp`) reads it from the factor and never imports this catalogue. The kernels are
written with the scalar Lie maths of :mod:`swarmcal.lie.compiled`, with the formulas, branches and
order of operations of the numpy code, so that they agree with ``linearize`` to rounding.

This module owns the contract (:class:`Factor`), the shared geometry of points in pose frames
(:func:`_to_world`, :func:`_to_local`), :class:`Remote` (another robot's factor, never linearised
here) and the two writers of a compiled linearisation's output (:func:`_put`, :func:`_put_residual`).
"""

from __future__ import annotations

import abc
import dataclasses
import functools
from collections.abc import Callable

import numpy as np

from swarmcal.lie import SE2, SE3, Group
from swarmcal.lie.compiled import jit_inline

Array = np.ndarray
Jacobians = list[Array]

_POSE_GROUPS = {2: SE2, 3: SE3}

#: Distance (m) below which a range or the horizontal part of a bearing counts as zero in Jacobians.
SINGULAR = 1e-12


def _pose_group(dim: int) -> Group:
    """SE(dim) for ``dim`` in {2, 3}."""
    try:
        return _POSE_GROUPS[dim]
    except KeyError:
        raise ValueError(f"dim must be 2 or 3, got {dim!r}") from None


def _eye(n: int, batch_shape: tuple[int, ...]) -> Array:
    """Writable identity matrices ``batch_shape + (n, n)``."""
    return np.broadcast_to(np.eye(n), batch_shape + (n, n)).copy()


# --------------------------------------------------------------------------
# Shared geometry: points in pose frames
# --------------------------------------------------------------------------


@functools.cache
def _action_generators(group: Group) -> Array:
    """Generators of SE(n) acting on points, flattened for one matmul.

    Returns ``W: (n+1, n*d)`` with ``W[j, i*d + k] = hat(e_k)[i, j]``, so that
    ``[p, 1] @ W`` reshaped to ``(n, d)`` is ``d(Exp(delta) p) / d delta`` at 0.
    """
    d = group.tangent_dim
    gens = group.hat(np.eye(d))  # (d, n+1, n+1)
    n = gens.shape[-1] - 1
    W = gens[:, :n, :].transpose(2, 1, 0).reshape(n + 1, n * d)
    W.setflags(write=False)
    return W


def _point_jacobian(group: Group, p: Array) -> Array:
    """``d(Exp(delta) * p) / d delta`` at ``delta = 0``: ``(..., n) -> (..., n, d)``.

    For SE(3) this is ``[I, -hat(p)]``, for SE(2) ``[I, (-p_y, p_x)^T]``.
    """
    W = _action_generators(group)
    n = p.shape[-1]
    return (p @ W[:n] + W[n]).reshape(p.shape[:-1] + (n, group.tangent_dim))


def _to_world(
    group: Group, T_AB: Array, p_B: Array, jacobians: bool
) -> tuple[Array, Array | None, Array | None]:
    """``p_A = T_AB * p_B`` and its derivatives w.r.t. ``T_AB`` (right) and ``p_B``.

    Shapes: ``T_AB (B, n+1, n+1)``, ``p_B (B, n)`` -> ``p_A (B, n)``,
    ``dp_A/dT_AB (B, n, d)``, ``dp_A/dp_B = R_AB (B, n, n)``.
    """
    R = group.rotation(T_AB)
    p_A = (R @ p_B[..., None])[..., 0] + group.translation(T_AB)
    if not jacobians:
        return p_A, None, None
    return p_A, R @ _point_jacobian(group, p_B), R


def _to_local(
    group: Group, T_AB: Array, p_A: Array, jacobians: bool
) -> tuple[Array, Array | None, Array | None]:
    """``p_B = T_AB^-1 * p_A`` and its derivatives w.r.t. ``T_AB`` (right) and ``p_A``.

    Shapes: ``T_AB (B, n+1, n+1)``, ``p_A (B, n)`` -> ``p_B (B, n)``,
    ``dp_B/dT_AB = -d(Exp(delta) p_B)/d delta (B, n, d)``, ``dp_B/dp_A = R_AB^T (B, n, n)``.
    """
    R = group.rotation(T_AB)
    p_B = ((p_A - group.translation(T_AB))[..., None, :] @ R)[..., 0, :]
    if not jacobians:
        return p_B, None, None
    return p_B, -_point_jacobian(group, p_B), np.swapaxes(R, -1, -2)


# --------------------------------------------------------------------------
# The contract
# --------------------------------------------------------------------------


class Factor(abc.ABC):
    """Base class of factor types (see the module docstring for the contract)."""

    @property
    def name(self) -> str:
        fields = ", ".join(repr(getattr(self, f.name)) for f in dataclasses.fields(self))
        return f"{type(self).__name__}({fields})"

    @property
    @abc.abstractmethod
    def variable_groups(self) -> tuple[Group, ...]:
        """The manifold of each slot."""

    @property
    @abc.abstractmethod
    def residual_dim(self) -> int:
        """Dimension ``m`` of the residual."""

    @property
    @abc.abstractmethod
    def measurement_shape(self) -> tuple[int, ...] | None:
        """Shape of one measurement, ``None`` for factors without one."""

    @abc.abstractmethod
    def _evaluate(
        self, values: tuple[Array, ...], measurement: Array | None, jacobians: bool
    ) -> tuple[Array, Jacobians | None]:
        """Residual ``(B, m)`` and, when ``jacobians``, ``[J_i (B, m, d_i)]``."""

    def residual(self, values: tuple[Array, ...], measurement: Array | None = None) -> Array:
        """Unwhitened residual ``h(X) (-) z`` of shape ``(B, m)``."""
        return self._evaluate(values, measurement, jacobians=False)[0]

    def linearize(
        self, values: tuple[Array, ...], measurement: Array | None = None
    ) -> tuple[Array, Jacobians]:
        """Residual ``r (B, m)`` and Jacobians ``J_i (B, m, d_i)`` w.r.t. right perturbations."""
        r, J = self._evaluate(values, measurement, jacobians=True)
        assert J is not None
        return r, J

    def compiled_linearisation(self) -> Callable | None:
        """This type's compiled, whitened linearisation, ``None`` when it has none (the engine then uses
        :meth:`linearize`).

        It is called as ``kernel(points, meas, sigma, JR)`` on ``n`` factor rows, with ``points`` the
        slots' linearisation points (a tuple of ``(n, *param_shape)`` arrays), ``meas (n, *measurement_shape)``
        (``None`` for factors without one) and ``sigma (n, m)``, and writes ``JR (n, m, D + 1)``:
        ``[J_0 | ... | r]`` with each residual row divided by its sigma, as the engine whitens
        ``linearize(points, meas)`` (:func:`_put`, :func:`_put_residual`). The engine reads it through
        :func:`swarmcal.gbp.compiled.linearisation`."""
        return None


@dataclasses.dataclass(frozen=True)
class _MeasuredOnGroup(Factor):
    """A factor whose measurement is an element of ``group`` and whose residual is in its tangent."""

    group: Group

    @property
    def residual_dim(self) -> int:
        return self.group.tangent_dim

    @property
    def measurement_shape(self) -> tuple[int, ...]:
        return tuple(self.group.param_shape)


@dataclasses.dataclass(frozen=True)
class Remote:
    """A factor owned by another robot, seen from a variable this robot owns.

    It is never linearised here: its factor-to-variable messages arrive over the
    network (``remote = True`` tells the GBP engine to skip it). Slot ``(group,)``.
    """

    group: Group
    remote = True
    residual_dim = 0

    @property
    def name(self) -> str:
        return f"Remote({self.group.name if hasattr(self.group, 'name') else self.group})"

    @property
    def variable_groups(self) -> tuple[Group, ...]:
        return (self.group,)


# --------------------------------------------------------------------------
# The writers of a compiled linearisation's output ``JR (n, m, D + 1)``
# --------------------------------------------------------------------------


@jit_inline
def _put(JR, f, sigma, col, M, sign):
    """``JR[f, :, col:col + d] = sign M / sigma[f, :, None]``: a whitened Jacobian block ``M (m, d)``."""
    for a in range(M.shape[0]):
        inv = 1.0 / sigma[f, a]
        for c in range(M.shape[1]):
            JR[f, a, col + c] = sign * M[a, c] * inv


@jit_inline
def _put_residual(JR, f, sigma, r):
    """``JR[f, :, -1] = r / sigma[f]``: the whitened residual ``r`` (an m-tuple)."""
    D = JR.shape[2] - 1
    for a in range(len(r)):
        JR[f, a, D] = r[a] * (1.0 / sigma[f, a])
