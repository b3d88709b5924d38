"""SO(3): 3D rotations as ``(..., 3, 3)`` matrices, tangent ``phi (3,)`` (rotation vector)."""

from __future__ import annotations

from typing import Any

import numpy as np

from ._base import (
    Array,
    BatchShape,
    RotationGroup,
    as_array,
    as_batch_shape,
    cosc,
    cot_c,
    sinc,
    sinc_c,
)


def cross(a: Array, b: Array) -> Array:
    """Cross product of ``(..., 3)`` vectors (faster than ``np.cross`` on small inner axes)."""
    a0, a1, a2 = a[..., 0], a[..., 1], a[..., 2]
    b0, b1, b2 = b[..., 0], b[..., 1], b[..., 2]
    return np.stack([a1 * b2 - a2 * b1, a2 * b0 - a0 * b2, a0 * b1 - a1 * b0], axis=-1)


def dot(a: Array, b: Array) -> Array:
    """Inner product of ``(..., 3)`` vectors, shape ``(...)``."""
    return a[..., 0] * b[..., 0] + a[..., 1] * b[..., 1] + a[..., 2] * b[..., 2]


def scaled(a: Any, x: Array) -> Array:
    """``a[..., None] * x`` for coefficients ``a (...)`` and vectors ``x (..., 3)``, componentwise
    (the broadcast would run numpy's inner loop over 3 elements at a time)."""
    return np.stack([a * x[..., 0], a * x[..., 1], a * x[..., 2]], axis=-1)


def diag_skew_sym(diag: Array, v: Array, m: Array, u: Array) -> Array:
    """``diag I + hat(v) + m u^T + u m^T`` of shape ``(..., 3, 3)``, built entrywise.

    ``diag`` has shape ``(...)``; ``v, m, u`` have shape ``(..., 3)``.
    """
    batch = np.broadcast_shapes(np.shape(diag), v.shape[:-1], m.shape[:-1], u.shape[:-1])
    out = np.empty(batch + (3, 3))
    for i in range(3):
        out[..., i, i] = diag + 2.0 * (m[..., i] * u[..., i])
    for i, j, k in ((0, 1, 2), (1, 2, 0), (2, 0, 1)):
        sym = m[..., i] * u[..., j] + u[..., i] * m[..., j]
        out[..., i, j] = sym - v[..., k]
        out[..., j, i] = sym + v[..., k]
    return out


def quadratic(phi: Array, theta: Array, a: Any, b: Array) -> Array:
    """``I + a K + b K^2`` for ``K = hat(phi)``, ``theta = |phi|``, coefficients of shape ``(...)``.

    Uses ``K^2 = phi phi^T - theta^2 I``.
    """
    b = np.asarray(b)
    return diag_skew_sym(1.0 - b * theta * theta, scaled(a, phi), scaled(0.5 * b, phi), phi)


#: ``sin(theta)`` (and quaternion vector norm) below which :meth:`SO3Group.log` uses its series
LOG_SERIES_BELOW = 1e-7
#: ``cos(theta)`` below which (angles above 2 pi / 3) :meth:`SO3Group.log` goes via the quaternion
LOG_QUATERNION_BELOW = -0.5


def norm(phi: Array) -> Array:
    """Euclidean norm over the last axis."""
    return np.sqrt(dot(phi, phi))


class SO3Group(RotationGroup):
    """SO(3); ``R_AB`` rotates B-frame vectors into frame A."""

    tangent_dim = 3
    param_shape = (3, 3)

    def hat(self, tau: Any) -> Array:
        """Skew-symmetric matrix ``[phi]_x`` with ``[phi]_x v = phi x v``."""
        phi = as_array(tau)
        x, y, z = phi[..., 0], phi[..., 1], phi[..., 2]
        out = np.zeros(phi.shape[:-1] + (3, 3))
        out[..., 0, 1] = -z
        out[..., 0, 2] = y
        out[..., 1, 0] = z
        out[..., 1, 2] = -x
        out[..., 2, 0] = -y
        out[..., 2, 1] = x
        return out

    def vee(self, M: Any) -> Array:
        M = as_array(M)
        return np.stack([M[..., 2, 1], M[..., 0, 2], M[..., 1, 0]], axis=-1)

    def exp(self, tau: Any) -> Array:
        """Rodrigues' formula ``I + sin(t)/t K + (1-cos(t))/t^2 K^2``."""
        phi = as_array(tau)
        t = norm(phi)
        return quadratic(phi, t, sinc(t), cosc(t))

    def log(self, X: Any) -> Array:
        """Rotation vector with angle in [0, pi].

        ``theta / sin(theta) * vee(R - R^T) / 2`` with ``theta = atan2(sin, cos)`` from the skew
        part and the trace; via the quaternion (robust near pi) for angles above 2 pi / 3.
        """
        R = as_array(X)
        w = 0.5 * np.stack([R[..., 2, 1] - R[..., 1, 2], R[..., 0, 2] - R[..., 2, 0],
                            R[..., 1, 0] - R[..., 0, 1]], axis=-1)
        s = norm(w)
        c = 0.5 * (R[..., 0, 0] + R[..., 1, 1] + R[..., 2, 2] - 1.0)
        small = s < LOG_SERIES_BELOW  # theta / sin(theta) = 1 + theta^2 / 6 + O(theta^4)
        if small.any():
            scale = np.where(small, 1.0 + s * s / 6.0, np.arctan2(s, c) / np.where(small, 1.0, s))
        else:
            scale = np.arctan2(s, c) / s
        phi = scaled(scale, w)
        far = c < LOG_QUATERNION_BELOW
        if far.any():
            phi = np.where(far[..., None], self._log_quaternion(R), phi)
        return phi

    def _log_quaternion(self, X: Any) -> Array:
        """Rotation vector via the quaternion, robust near 0 and pi."""
        q = self.as_quaternion(X)
        v = q[..., :3]
        w = q[..., 3]
        n = norm(v)
        # theta / n with theta = 2 atan2(n, w); the series is exact to O(n^4) as n -> 0.
        small = n < LOG_SERIES_BELOW  # then w ~ 1
        safe_n = np.where(small, 1.0, n)
        safe_w = np.where(small, w, 1.0)
        series = 2.0 / safe_w - (2.0 / 3.0) * n * n / (safe_w * safe_w * safe_w)
        scale = np.where(small, series, 2.0 * np.arctan2(n, w) / safe_n)
        return scaled(scale, v)

    def adjoint(self, X: Any) -> Array:
        return np.array(X, dtype=np.float64, copy=True)

    def jr(self, tau: Any) -> Array:
        """``I - (1-cos t)/t^2 K + (t - sin t)/t^3 K^2``."""
        phi = as_array(tau)
        t = norm(phi)
        return quadratic(phi, t, -cosc(t), sinc_c(t))

    def jl(self, tau: Any) -> Array:
        """``I + (1-cos t)/t^2 K + (t - sin t)/t^3 K^2``."""
        phi = as_array(tau)
        t = norm(phi)
        return quadratic(phi, t, cosc(t), sinc_c(t))

    def jr_inv(self, tau: Any) -> Array:
        """``I + K/2 + (1 - (t/2) cot(t/2))/t^2 K^2``; singular at ``t = 2 pi``."""
        phi = as_array(tau)
        t = norm(phi)
        return quadratic(phi, t, 0.5, cot_c(t))

    def jl_inv(self, tau: Any) -> Array:
        """``I - K/2 + (1 - (t/2) cot(t/2))/t^2 K^2``; singular at ``t = 2 pi``."""
        phi = as_array(tau)
        t = norm(phi)
        return quadratic(phi, t, -0.5, cot_c(t))

    def from_quaternion(self, q: Any) -> Array:
        """Rotation matrices ``(..., 3, 3)`` from Hamilton quaternions ``(..., 4)``.

        Order x, y, z, w (TUM / ROS / scipy); ``q`` need not be normalised, ``q`` and ``-q`` agree.
        """
        q = as_array(q)
        x, y, z, w = q[..., 0], q[..., 1], q[..., 2], q[..., 3]
        s = 2.0 / (x * x + y * y + z * z + w * w)  # the factor 2 of the formula and 1 / |q|^2
        sx, sy, sz = s * x, s * y, s * z
        xx, yy, zz = sx * x, sy * y, sz * z
        xy, xz, yz = sx * y, sx * z, sy * z
        wx, wy, wz = sx * w, sy * w, sz * w
        out = np.empty(q.shape[:-1] + (3, 3))
        out[..., 0, 0] = 1.0 - (yy + zz)
        out[..., 0, 1] = xy - wz
        out[..., 0, 2] = xz + wy
        out[..., 1, 0] = xy + wz
        out[..., 1, 1] = 1.0 - (xx + zz)
        out[..., 1, 2] = yz - wx
        out[..., 2, 0] = xz - wy
        out[..., 2, 1] = yz + wx
        out[..., 2, 2] = 1.0 - (xx + yy)
        return out

    def as_quaternion(self, R: Any) -> Array:
        """Unit quaternions ``(..., 4)`` (x, y, z, w; w >= 0) of rotations ``(..., 3, 3)``, by Shepperd's method."""
        R = as_array(R)
        r00, r11, r22 = R[..., 0, 0], R[..., 1, 1], R[..., 2, 2]
        sxy = R[..., 0, 1] + R[..., 1, 0]
        sxz = R[..., 0, 2] + R[..., 2, 0]
        syz = R[..., 1, 2] + R[..., 2, 1]
        wx = R[..., 2, 1] - R[..., 1, 2]
        wy = R[..., 0, 2] - R[..., 2, 0]
        wz = R[..., 1, 0] - R[..., 0, 1]
        # Rows of 4 q q^T in (x, y, z, w) order; the diagonal entries are 4 q_i^2.
        rows = (
            (1.0 + r00 - r11 - r22, sxy, sxz, wx),
            (sxy, 1.0 - r00 + r11 - r22, syz, wy),
            (sxz, syz, 1.0 - r00 - r11 + r22, wz),
            (wx, wy, wz, 1.0 + r00 + r11 + r22),
        )
        # Row k is 4 q_k q; take the k with the largest |q_k| (>= 1/2), then normalise.
        k = np.argmax(np.stack([rows[i][i] for i in range(4)], axis=-1), axis=-1)
        q = np.stack([np.choose(k, [row[j] for row in rows]) for j in range(4)], axis=-1)
        scale = np.where(q[..., 3] < 0.0, -1.0, 1.0) / np.sqrt(np.sum(q * q, axis=-1))
        return q * scale[..., None]

    def random(self, rng: np.random.Generator, batch_shape: BatchShape = ()) -> Array:
        """Uniformly distributed rotations (normalised Gaussian quaternions)."""
        return self.from_quaternion(rng.standard_normal(as_batch_shape(batch_shape) + (4,)))


SO3 = SO3Group()
