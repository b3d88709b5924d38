"""SE(3): rigid motions as ``(..., 4, 4)`` homogeneous matrices, tangent ``(rho (3), phi (3))``."""

from __future__ import annotations

from typing import Any

import numpy as np

from ._base import Array, RigidGroup, as_array, block_upper, cosc, cot_c, series_or_closed, sinc, sinc_c
from ._so3 import SO3, cross, diag_skew_sym, dot, norm, quadratic, scaled


def _q_c2(theta: Array) -> Array:
    """``(theta^2 + 2 cos(theta) - 2) / (2 theta^4)``, rewritten without cancellation."""
    h = 0.5 * theta
    return sinc_c(h) * (1.0 + sinc(h)) / 8.0


#: ``(threshold, coefficients)`` of the Taylor branch of :func:`_q_c3` (see ``_base.SINC_SERIES``)
Q_C3_SERIES = (
    0.5,
    (
        1.0 / 120.0,
        -1.0 / 2520.0,
        1.0 / 120960.0,
        -1.0 / 9979200.0,
        1.0 / 1245404160.0,
        -1.0 / 217945728000.0,
        1.0 / 50812489728000.0,
    ),
)


def _q_c3(theta: Array) -> Array:
    """``(2 theta - 3 sin(theta) + theta cos(theta)) / (2 theta^5) = (3 c1 - cosc) / (2 theta^2)``."""
    return series_or_closed(theta, *Q_C3_SERIES, lambda t: (3.0 * sinc_c(t) - cosc(t)) / (2.0 * t * t))


def _q_matrix(rho: Array, phi: Array, theta: Array) -> Array:
    """Barfoot's ``Q(rho, phi)``, the off-diagonal block of the SE(3) left Jacobian, ``(..., 3, 3)``.

    With ``P = hat(phi)``, ``R = hat(rho)``, ``c1 = (t - sin t)/t^3``, ``c2, c3`` as above:
    ``Q = R/2 + c1 (PR + RP + PRP) + c2 (PPR + RPP - 3 PRP) + c3 (PRPP + PPRP)``.
    Using ``PRP = -s P`` (``s = phi . rho``) and ``a^ b^ = b a^T - (a . b) I`` this reduces to
    ``delta I + hat((1/2 - c2 t^2) rho + (2 c2 - c1) s phi) + m phi^T + phi m^T`` with
    ``m = c1 rho - c3 s phi`` and ``delta = 2 s (c3 t^2 - c1)``.
    """
    c1 = sinc_c(theta)
    c2 = _q_c2(theta)
    c3 = _q_c3(theta)
    s = dot(phi, rho)
    v = scaled(0.5 - c2 * theta * theta, rho) + scaled((2.0 * c2 - c1) * s, phi)
    m = scaled(c1, rho) - scaled(c3 * s, phi)
    return diag_skew_sym(2.0 * s * (c3 * theta * theta - c1), v, m, phi)


class SE3Group(RigidGroup):
    """SE(3); ``T_AB`` is the pose of frame B in frame A. Tangent: translation first."""

    tangent_dim = 6
    param_shape = (4, 4)
    rotation_group = SO3
    dim = 3

    def hat(self, tau: Any) -> Array:
        tau = as_array(tau)
        out = np.zeros(tau.shape[:-1] + (4, 4))
        out[..., :3, :3] = SO3.hat(tau[..., 3:])
        out[..., :3, 3] = tau[..., :3]
        return out

    def vee(self, M: Any) -> Array:
        M = as_array(M)
        return np.concatenate([M[..., :3, 3], SO3.vee(M[..., :3, :3])], axis=-1)

    def exp(self, tau: Any) -> Array:
        """``[[Exp(phi), Jl(phi) rho], [0, 1]]``."""
        tau = as_array(tau)
        rho, phi = tau[..., :3], tau[..., 3:]
        t = norm(phi)
        R = quadratic(phi, t, sinc(t), cosc(t))
        # Jl(phi) rho = rho + cosc phi x rho + c1 phi x (phi x rho)
        w = cross(phi, rho)
        trans = rho + scaled(cosc(t), w) + scaled(sinc_c(t), cross(phi, w))
        return self.from_rotation_translation(R, trans)

    def log(self, X: Any) -> Array:
        """``(Jl(phi)^-1 t, phi)`` with ``phi = Log(R)``, rotation angle in [0, pi]."""
        X = as_array(X)
        phi = SO3.log(self.rotation(X))
        trans = self.translation(X)
        # Jl(phi)^-1 t = t - phi x t / 2 + D phi x (phi x t)
        w = cross(phi, trans)
        rho = trans - 0.5 * w + scaled(cot_c(norm(phi)), cross(phi, w))
        return np.concatenate([rho, phi], axis=-1)

    def adjoint(self, X: Any) -> Array:
        """``[[R, [t]_x R], [0, R]]``."""
        R = self.rotation(X)
        return block_upper(R, SO3.hat(self.translation(X)) @ R, R)

    def jl(self, tau: Any) -> Array:
        """``[[Jl(phi), Q(rho, phi)], [0, Jl(phi)]]``."""
        tau = as_array(tau)
        rho, phi = tau[..., :3], tau[..., 3:]
        t = norm(phi)
        J = quadratic(phi, t, cosc(t), sinc_c(t))
        return block_upper(J, _q_matrix(rho, phi, t), J)

    def jr(self, tau: Any) -> Array:
        """``jl(-tau) = [[Jr(phi), Q(-rho, -phi)], [0, Jr(phi)]]``."""
        return self.jl(-as_array(tau))

    def jl_inv(self, tau: Any) -> Array:
        """``[[Jl^-1, -Jl^-1 Q Jl^-1], [0, Jl^-1]]``; singular at rotation angle ``2 pi``."""
        tau = as_array(tau)
        rho, phi = tau[..., :3], tau[..., 3:]
        t = norm(phi)
        Ji = quadratic(phi, t, -0.5, cot_c(t))
        return block_upper(Ji, -(Ji @ _q_matrix(rho, phi, t) @ Ji), Ji)

    def jr_inv(self, tau: Any) -> Array:
        """``jl_inv(-tau)``."""
        return self.jl_inv(-as_array(tau))

    def inverse_jacobians(self, tau: Any) -> tuple[Array, Array]:
        """``(jr_inv(tau), jl_inv(tau))`` from one evaluation: ``Q(-rho, -phi) = Q(rho, phi)^T``, so
        ``jr_inv(tau)`` is ``jl_inv(tau)`` with each 3x3 block transposed."""
        Jl = self.jl_inv(tau)
        blocks = Jl.reshape(Jl.shape[:-2] + (2, 3, 2, 3))
        return np.ascontiguousarray(np.swapaxes(blocks, -1, -3)).reshape(Jl.shape), Jl


SE3 = SE3Group()
