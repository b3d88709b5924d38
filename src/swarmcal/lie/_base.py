"""Abstract Lie group interface and the numerical helpers shared by the groups.

All methods act on float64 numpy arrays with any number of leading batch axes
and broadcast over them. Tangent vectors have shape ``(..., tangent_dim)``.
Perturbations are on the right: ``plus(X, tau) = X Exp(tau)`` and
``minus(Y, X) = Log(X^-1 Y)``.
"""

from __future__ import annotations

import abc
from collections.abc import Callable, Sequence
from typing import Any

import numpy as np

Array = np.ndarray
BatchShape = int | Sequence[int]


def as_batch_shape(batch_shape: BatchShape) -> tuple[int, ...]:
    """Normalise an ``int`` or sequence to a shape tuple."""
    if isinstance(batch_shape, (int, np.integer)):
        return (int(batch_shape),)
    return tuple(int(s) for s in batch_shape)


def as_array(x: Any) -> Array:
    """View ``x`` as a float64 array (no copy when it already is one)."""
    return np.asarray(x, dtype=np.float64)


def eye_batch(n: int, batch_shape: tuple[int, ...]) -> Array:
    """Writable identity matrices of shape ``batch_shape + (n, n)``."""
    out = np.zeros(batch_shape + (n, n))
    idx = np.arange(n)
    out[..., idx, idx] = 1.0
    return out


def block_upper(A: Array, B: Array, C: Array) -> Array:
    """Block matrix ``[[A, B], [0, C]]`` with ``A (..., n, n)``, ``B (..., n, m)``, ``C (..., m, m)``."""
    n = A.shape[-1]
    m = C.shape[-1]
    batch = np.broadcast_shapes(A.shape[:-2], B.shape[:-2], C.shape[:-2])
    out = np.empty(batch + (n + m, n + m))
    out[..., :n, :n] = A
    out[..., :n, n:] = B
    out[..., n:, :n] = 0.0
    out[..., n:, n:] = C
    return out


def wrap_angle(a: Any) -> Array:
    """Wrap angles (any shape) to the interval (-pi, pi]."""
    a = as_array(a)
    r = np.pi - np.mod(np.pi - a, 2.0 * np.pi)
    return np.where(r <= -np.pi, r + 2.0 * np.pi, r)


# --------------------------------------------------------------------------
# Scalar coefficient functions of an angle theta (any shape), accurate to
# ~1e-14 (relative) everywhere and free of NaN / warnings at theta = 0. Below
# a threshold a Taylor series in theta^2 is used; the closed form is evaluated
# on a value substituted away from zero so neither np.where branch misbehaves.
# --------------------------------------------------------------------------


def series_or_closed(
    theta: Array,
    threshold: float,
    coeffs: tuple[float, ...],
    closed: Callable[[Array], Array],
) -> Array:
    """Taylor series ``sum_k coeffs[k] theta^(2k)`` where ``|theta| < threshold``, else ``closed(theta)``."""
    small = np.abs(theta) < threshold
    if not small.any():  # one branch only when the batch allows (same values)
        return closed(theta)
    t2 = theta * theta
    series = np.full_like(t2, coeffs[-1])
    for c in coeffs[-2::-1]:
        series = series * t2 + c
    if small.all():
        return series
    safe = np.where(small, threshold, theta)
    return np.where(small, series, closed(safe))


#: ``(threshold, coefficients)`` of the Taylor branch of each coefficient function below (shared
#: with the compiled Lie maths of :mod:`swarmcal.lie.compiled`, which must branch the same way)
SINC_SERIES = (1e-4, (1.0, -1.0 / 6.0, 1.0 / 120.0))
SINC_C_SERIES = (
    0.5,
    (
        1.0 / 6.0,
        -1.0 / 120.0,
        1.0 / 5040.0,
        -1.0 / 362880.0,
        1.0 / 39916800.0,
        -1.0 / 6227020800.0,
        1.0 / 1307674368000.0,
    ),
)
COT_C_SERIES = (
    0.5,
    (
        1.0 / 12.0,
        1.0 / 720.0,
        1.0 / 30240.0,
        1.0 / 1209600.0,
        1.0 / 47900160.0,
        691.0 / 1307674368000.0,
        1.0 / 74724249600.0,
        3617.0 / 10670622842880000.0,
    ),
)


def sinc(theta: Array) -> Array:
    """``sin(theta) / theta``."""
    return series_or_closed(theta, *SINC_SERIES, lambda t: np.sin(t) / t)


def cosc(theta: Array) -> Array:
    """``(1 - cos(theta)) / theta^2``, via ``0.5 sinc(theta/2)^2`` (no cancellation)."""
    s = sinc(0.5 * theta)
    return 0.5 * s * s


def sinc_c(theta: Array) -> Array:
    """``(theta - sin(theta)) / theta^3``."""
    return series_or_closed(theta, *SINC_C_SERIES, lambda t: (t - np.sin(t)) / (t * t * t))


def cot_c(theta: Array) -> Array:
    """``(1 - (theta/2) cot(theta/2)) / theta^2`` (the SO(3) inverse-Jacobian coefficient)."""

    def closed(t: Array) -> Array:
        h = 0.5 * t
        return (1.0 - h * np.cos(h) / np.sin(h)) / (t * t)

    return series_or_closed(theta, *COT_C_SERIES, closed)


# --------------------------------------------------------------------------
# Group interfaces
# --------------------------------------------------------------------------


class Group(abc.ABC):
    """A Lie group acting on batched numpy arrays.

    Attributes:
        tangent_dim: dimension ``d`` of the tangent space.
        param_shape: shape of one element (e.g. ``(4, 4)`` for SE(3)).
    """

    tangent_dim: int
    param_shape: tuple

    @abc.abstractmethod
    def identity(self, batch_shape: BatchShape = ()) -> Any:
        """Identity elements of shape ``batch_shape + param_shape``."""

    @abc.abstractmethod
    def exp(self, tau: Any) -> Any:
        """Exponential map ``(..., d) -> element``."""

    @abc.abstractmethod
    def log(self, X: Any) -> Array:
        """Logarithm map ``element -> (..., d)``."""

    @abc.abstractmethod
    def compose(self, X: Any, Y: Any) -> Any:
        """Group product ``X Y`` (e.g. ``T_AC = T_AB T_BC``)."""

    @abc.abstractmethod
    def inverse(self, X: Any) -> Any:
        """Group inverse (``T_BA`` from ``T_AB``)."""

    def act(self, X: Any, p: Any) -> Array:
        """Action on points: ``p_A = T_AB p_B``."""
        raise NotImplementedError(f"{self!r} has no action on points")

    @abc.abstractmethod
    def adjoint(self, X: Any) -> Array:
        """Adjoint ``(..., d, d)``: ``X Exp(tau) = Exp(Ad_X tau) X``."""

    @abc.abstractmethod
    def jr(self, tau: Any) -> Array:
        """Right Jacobian ``(..., d, d)``: ``Exp(tau + d) ~= Exp(tau) Exp(jr(tau) d)``."""

    @abc.abstractmethod
    def jr_inv(self, tau: Any) -> Array:
        """Inverse of the right Jacobian ``(..., d, d)``."""

    def jl(self, tau: Any) -> Array:
        """Left Jacobian ``(..., d, d)``: ``Exp(tau + d) ~= Exp(jl(tau) d) Exp(tau)``."""
        return self.jr(-as_array(tau))

    def jl_inv(self, tau: Any) -> Array:
        """Inverse of the left Jacobian ``(..., d, d)``."""
        return self.jr_inv(-as_array(tau))

    def inverse_jacobians(self, tau: Any) -> tuple[Array, Array]:
        """``(jr_inv(tau), jl_inv(tau))``; groups override it to share the work."""
        return self.jr_inv(tau), self.jl_inv(tau)

    def plus(self, X: Any, tau: Any) -> Any:
        """Right retraction ``X (+) tau = X Exp(tau)``."""
        return self.compose(X, self.exp(tau))

    def minus(self, Y: Any, X: Any) -> Array:
        """Right difference ``Y (-) X = Log(X^-1 Y)``, shape ``(..., d)``."""
        return self.log(self.compose(self.inverse(X), Y))

    @abc.abstractmethod
    def random(self, rng: np.random.Generator, batch_shape: BatchShape = ()) -> Any:
        """Random elements: uniform rotations, N(0, 1) translations."""

    def __repr__(self) -> str:
        return type(self).__name__.removesuffix("Group")

    def __reduce__(self) -> Any:
        # Singletons (SO2, SE3, ...) pickle / deepcopy as a reference to the module global.
        return repr(self)


class MatrixGroup(Group):
    """A group of square matrices under matrix multiplication."""

    def identity(self, batch_shape: BatchShape = ()) -> Array:
        return eye_batch(self.param_shape[-1], as_batch_shape(batch_shape))

    def compose(self, X: Any, Y: Any) -> Array:
        return as_array(X) @ as_array(Y)

    @abc.abstractmethod
    def hat(self, tau: Any) -> Array:
        """Lie algebra matrix ``(..., n, n)`` of a tangent vector ``(..., d)``."""

    @abc.abstractmethod
    def vee(self, M: Any) -> Array:
        """Tangent vector ``(..., d)`` of a Lie algebra matrix ``(..., n, n)``."""


class RotationGroup(MatrixGroup):
    """SO(n): orthonormal matrices ``R_AB`` (rotation of frame B in frame A)."""

    def inverse(self, X: Any) -> Array:
        """``R^T`` (a new contiguous array)."""
        return np.ascontiguousarray(np.swapaxes(as_array(X), -1, -2))

    def act(self, X: Any, p: Any) -> Array:
        """Rotate points: ``(..., n, n), (..., n) -> (..., n)``."""
        return (as_array(X) @ as_array(p)[..., None])[..., 0]


class RigidGroup(MatrixGroup):
    """SE(n) as homogeneous matrices ``T_AB = [[R_AB, t_AB], [0, 1]]``.

    Subclasses set ``rotation_group`` (SO(n)) and ``dim`` (n); tangents are
    ``(rho, rotation)`` with translation first.
    """

    rotation_group: RotationGroup
    dim: int

    def from_rotation_translation(self, R: Any, t: Any) -> Array:
        """Build ``T`` from ``R (..., n, n)`` and ``t (..., n)`` (broadcast)."""
        R = as_array(R)
        t = as_array(t)
        n = self.dim
        batch = np.broadcast_shapes(R.shape[:-2], t.shape[:-1])
        out = np.empty(batch + (n + 1, n + 1))
        out[..., :n, :n] = R
        out[..., :n, n] = t
        out[..., n, :n] = 0.0
        out[..., n, n] = 1.0
        return out

    def rotation(self, X: Any) -> Array:
        """Rotation block ``R_AB`` of shape ``(..., n, n)`` (a view)."""
        n = self.dim
        return as_array(X)[..., :n, :n]

    def translation(self, X: Any) -> Array:
        """Translation ``t_AB`` (origin of B in A) of shape ``(..., n)`` (a view)."""
        n = self.dim
        return as_array(X)[..., :n, n]

    def inverse(self, X: Any) -> Array:
        """``T_BA = [[R^T, -R^T t], [0, 1]]``."""
        Rt = np.swapaxes(self.rotation(X), -1, -2)
        return self.from_rotation_translation(Rt, -(Rt @ self.translation(X)[..., None])[..., 0])

    def act(self, X: Any, p: Any) -> Array:
        """Transform points ``p_A = R p_B + t``: ``(..., n+1, n+1), (..., n) -> (..., n)``."""
        return self.rotation_group.act(self.rotation(X), p) + self.translation(X)

    def random(self, rng: np.random.Generator, batch_shape: BatchShape = ()) -> Array:
        shape = as_batch_shape(batch_shape)
        R = self.rotation_group.random(rng, shape)
        return self.from_rotation_translation(R, rng.standard_normal(shape + (self.dim,)))
