"""Relative motion: odometry (:class:`Between`) and odometry that depends on calibration parameters
(:class:`CalibratedBetween`), with their compiled linearisations (``Between`` on SE(3) and SE(2),
``CalibratedBetween`` on SE(2))."""

from __future__ import annotations

import dataclasses
from collections.abc import Callable

import numpy as np

from swarmcal.factors.base import Array, Factor, _MeasuredOnGroup, _put, _put_residual
from swarmcal.lie import SE2, Group, Rn
from swarmcal.lie.compiled import (GROUP_SE2, GROUP_SE3, group_kind, jit_exact, jit_inline, matmul, pose_inverse,
    se2_exp, se2_inverse_adjoint, se2_jr, se2_jr_inv, se2_minus, se3_inverse_adjoint, se3_inverse_jacobians, se3_minus)


@dataclasses.dataclass(frozen=True)
class Between(_MeasuredOnGroup):
    """Relative motion (the paper's odometry factor l_o).

    Slots ``(T_WB(t-1), T_WB(t))``; measurement ``z = T_{B(t-1) B(t)}``
    ``(B, *group.param_shape)``; ``r = Log(z^-1 T_WB(t-1)^-1 T_WB(t))``.
    """

    @property
    def variable_groups(self) -> tuple[Group, ...]:
        return (self.group, self.group)

    def compiled_linearisation(self) -> Callable | None:
        return {GROUP_SE3: linearise_between_se3, GROUP_SE2: linearise_between_se2}.get(group_kind(self.group))

    def _evaluate(self, values, measurement, jacobians):
        G = self.group
        Xa, Xb = values
        D = G.compose(G.inverse(Xa), Xb)
        r = G.minus(D, measurement)
        if not jacobians:
            return r, None
        Jr_inv = G.jr_inv(r)
        return r, [-Jr_inv @ G.adjoint(G.inverse(D)), Jr_inv]


@dataclasses.dataclass(frozen=True)
class CalibratedBetween(Factor):
    """Relative motion whose measurement depends on ``params`` calibration parameters to first order.

    Slots ``(T_WB(t-1), T_WB(t), c)`` with ``c`` in R^p; measurement ``(B, q + d p)``: the motion
    ``z0`` at ``c = 0`` (``group.param_shape`` flattened, ``q`` values), then ``G (d, p)`` row-major
    (``d`` the tangent dimension); ``z(c) = z0 Exp(G c)`` and ``r = Log(z(c)^-1 T_WB(t-1)^-1 T_WB(t))``.
    For odometry integrated from velocity commands, ``c`` holds the commands' delay and the log of
    their turn-rate scale and ``G`` the derivative of the integrated motion
    (:func:`swarmcal.mrclam.problem.odometry_at`).
    """

    group: Group
    params: int

    @property
    def variable_groups(self) -> tuple[Group, ...]:
        return (self.group, self.group, Rn(self.params))

    @property
    def residual_dim(self) -> int:
        return self.group.tangent_dim

    @property
    def measurement_shape(self) -> tuple[int, ...]:
        return (int(np.prod(self.group.param_shape)) + self.group.tangent_dim * self.params,)

    def pack(self, z0: Array, G: Array) -> Array:
        """Measurements ``(B, q + d p)`` from motions ``z0 (B, *param_shape)`` and ``G (B, d, p)``."""
        B = len(z0)
        return np.concatenate([np.reshape(z0, (B, -1)), np.reshape(G, (B, -1))], axis=1)

    def compiled_linearisation(self) -> Callable | None:
        return linearise_calibrated_between_se2 if self.group is SE2 else None

    def _evaluate(self, values, measurement, jacobians):
        grp, (Xa, Xb, c) = self.group, values
        q = int(np.prod(grp.param_shape))
        z0 = measurement[..., :q].reshape(measurement.shape[:-1] + tuple(grp.param_shape))
        G = measurement[..., q:].reshape(measurement.shape[:-1] + (grp.tangent_dim, self.params))
        tau = (G @ c[..., None])[..., 0]
        r, J = Between(grp)._evaluate((Xa, Xb), grp.compose(z0, grp.exp(tau)), jacobians)
        if not jacobians:
            return r, None
        # z(c + e) = z(c) Exp(Jr(G c) G e) and Log(Exp(-u) Exp(r)) = r - Jl^-1(r) u to first order
        return r, J + [-grp.jl_inv(r) @ grp.jr(tau) @ G]


# -- compiled linearisation ---------------------------------------------------------------------


@jit_exact
def linearise_between_se3(points, meas, sigma, JR):
    """``Between(SE3)`` at ``points = (T_WB(t-1), T_WB(t))`` ``(n, 4, 4)`` each, ``meas = z (n, 4, 4)``:
    ``r = Log(z^-1 D)`` with ``D = T_WB(t-1)^-1 T_WB(t)``, ``J = [-Jr^-1(r) Ad(D^-1), Jr^-1(r)]``."""
    Xa, Xb = points
    poses, blocks, J = np.empty((3, 4, 4)), np.empty((3, 3, 3)), np.empty((4, 6, 6))
    Jr, Jl, Ad, JAd = J[0], J[1], J[2], J[3]
    D = poses[2]
    for f in range(len(Xa)):
        pose_inverse(Xa[f], poses[0])
        matmul(poses[0], Xb[f], D)
        rho, phi = se3_minus(D, meas[f], poses)
        se3_inverse_jacobians(rho, phi, Jr, Jl, blocks)
        se3_inverse_adjoint(D, poses[0], Ad)
        matmul(Jr, Ad, JAd)
        _put(JR, f, sigma, 0, JAd, -1.0)
        _put(JR, f, sigma, 6, Jr, 1.0)
        _put_residual(JR, f, sigma, rho + phi)


@jit_inline
def _between_se2(Xa, Xb, z, poses, Jr, Ad, JAd):
    """``r = Log(z^-1 D)``, ``D = Xa^-1 Xb`` (returned), ``Jr = Jr^-1(r)`` and ``JAd = Jr^-1(r) Ad(D^-1)``:
    the residual and Jacobians ``[-JAd, Jr]`` of ``Between(SE2)`` (``poses (3, 3, 3)``, ``Ad``: work)."""
    D = poses[2]
    pose_inverse(Xa, poses[0])
    matmul(poses[0], Xb, D)
    tau = se2_minus(D, z, poses)
    se2_jr_inv(tau, Jr)
    se2_inverse_adjoint(D, poses[0], Ad)
    matmul(Jr, Ad, JAd)
    return tau


@jit_exact
def linearise_between_se2(points, meas, sigma, JR):
    """``Between(SE2)`` at ``points = (T_WB(t-1), T_WB(t))`` ``(n, 3, 3)`` each, ``meas = z (n, 3, 3)``:
    ``r = Log(z^-1 D)`` with ``D = T_WB(t-1)^-1 T_WB(t)``, ``J = [-Jr^-1(r) Ad(D^-1), Jr^-1(r)]``."""
    Xa, Xb = points
    poses, J = np.empty((3, 3, 3)), np.empty((3, 3, 3))
    for f in range(len(Xa)):
        tau = _between_se2(Xa[f], Xb[f], meas[f], poses, J[0], J[1], J[2])
        _put(JR, f, sigma, 0, J[2], -1.0)
        _put(JR, f, sigma, 3, J[0], 1.0)
        _put_residual(JR, f, sigma, tau)


@jit_exact
def linearise_calibrated_between_se2(points, meas, sigma, JR):
    """``CalibratedBetween(SE2, p)`` at ``points = (T_WB(t-1), T_WB(t)`` ``(n, 3, 3)``, ``c (n, p))``,
    ``meas = (z0, G) (n, 9 + 3 p)``: ``Between(SE2)`` with ``z = z0 Exp(G c)`` and, for ``c``,
    ``J = -Jl^-1(r) Jr(G c) G``."""
    Xa, Xb, c = points
    p = c.shape[1]
    poses, J = np.empty((5, 3, 3)), np.empty((5, 3, 3))
    G, JG, tc = np.empty((3, p)), np.empty((3, p)), np.empty(3)
    Z0, E, Z = poses[3], poses[4], np.empty((3, 3))
    for f in range(len(Xa)):
        for a in range(3):
            for b in range(3):
                Z0[a, b] = meas[f, 3 * a + b]
            for k in range(p):
                G[a, k] = meas[f, 9 + a * p + k]
        for a in range(3):
            s = 0.0
            for k in range(p):
                s += G[a, k] * c[f, k]
            tc[a] = s
        tau_c = (tc[0], tc[1], tc[2])
        se2_exp(tau_c, E)
        matmul(Z0, E, Z)
        r = _between_se2(Xa[f], Xb[f], Z, poses, J[0], J[1], J[2])
        se2_jr_inv((-r[0], -r[1], -r[2]), J[1])
        se2_jr(tau_c, J[3])
        matmul(J[1], J[3], J[4])
        matmul(J[4], G, JG)
        _put(JR, f, sigma, 0, J[2], -1.0)
        _put(JR, f, sigma, 3, J[0], 1.0)
        _put(JR, f, sigma, 6, JG, -1.0)
        _put_residual(JR, f, sigma, r)
