"""The dense Gaussian that eliminating variables leaves on others (:class:`Marginal`), with its compiled
linearisation over any of SE(3), SE(2) and R^n."""

from __future__ import annotations

import dataclasses
from collections.abc import Callable

import numpy as np

from swarmcal.factors.base import Array, Factor
from swarmcal.lie import Group
from swarmcal.lie.compiled import (GROUP_SE2, GROUP_SE3, group_kind, jit_exact, se2_jr_inv, se2_minus,
    se3_inverse_jacobians, se3_minus)


@dataclasses.dataclass(frozen=True)
class Marginal(Factor):
    """A linearised Gaussian over several variables: what eliminating others leaves on them.

    Slots ``groups``; measurement ``(B, sum q_i + m^2 + m)``: the linearisation points ``x0_i``
    (``group.param_shape`` flattened, ``q_i`` values each), then ``R (m, m)`` row-major and
    ``c (m,)``, ``m`` the sum of the tangent dimensions. ``r = R [x_0 (-) x0_0, x_1 (-) x0_1, ...] + c``,
    so ``|r|^2 = d^T R^T R d + 2 c^T R d + const`` in the steps ``d`` from ``x0``
    (:meth:`swarmcal.gbp.FactorGraph.marginalise` makes them; already whitened: sigma 1).
    """

    groups: tuple[Group, ...]

    @property
    def variable_groups(self) -> tuple[Group, ...]:
        return self.groups

    @property
    def residual_dim(self) -> int:
        return sum(g.tangent_dim for g in self.groups)

    @property
    def measurement_shape(self) -> tuple[int, ...]:
        m = self.residual_dim
        return (sum(int(np.prod(g.param_shape)) for g in self.groups) + m * m + m,)

    def pack(self, x0: list[Array], R: Array, c: Array) -> Array:
        """Measurements ``(B, ...)`` from the points ``x0[i] (B, *param_shape)``, ``R (B, m, m)``, ``c (B, m)``."""
        B = len(R)
        return np.concatenate([np.reshape(x, (B, -1)) for x in x0] + [np.reshape(R, (B, -1)), c], axis=1)

    def compiled_linearisation(self) -> Callable | None:
        return _kernel(self.groups)

    def _evaluate(self, values, measurement, jacobians):
        m, lead = self.residual_dim, measurement.shape[:-1]
        q = np.cumsum([0] + [int(np.prod(g.param_shape)) for g in self.groups])
        R = measurement[..., q[-1]:q[-1] + m * m].reshape(lead + (m, m))
        steps = [g.minus(x, measurement[..., q[i]:q[i + 1]].reshape(lead + tuple(g.param_shape)))
                 for i, (g, x) in enumerate(zip(self.groups, values))]
        r = (R @ np.concatenate(steps, axis=-1)[..., None])[..., 0] + measurement[..., q[-1] + m * m:]
        if not jacobians:
            return r, None
        cols = np.cumsum([0] + [g.tangent_dim for g in self.groups])
        return r, [R[..., cols[i]:cols[i + 1]] @ g.jr_inv(d) for i, (g, d) in enumerate(zip(self.groups, steps))]


# -- compiled linearisation ---------------------------------------------------------------------


@jit_exact
def _linearise_marginal(points, kinds, dims, meas, sigma, JR):
    """``Marginal(groups)`` at ``points`` (per slot ``(n, q_i)``, the values flattened), slot groups
    ``kinds (S,)`` (:func:`group_kind`) of tangent dimensions ``dims (S,)``, ``meas = (x0_0, ..., R, c)``:
    ``r = R [x_0 (-) x0_0, ...] + c``, ``J_i = R[:, cols_i] Jr^-1(x_i (-) x0_i)``."""
    S = len(points)
    n, m = JR.shape[0], JR.shape[1]
    q0 = 0
    for i in range(S):
        q0 += points[i].shape[1]
    step, Jinv = np.empty(m), np.zeros((S, 6, 6))
    X0, poses, blocks, J6 = np.empty((4, 4)), np.empty((2, 4, 4)), np.empty((3, 3, 3)), np.empty((2, 6, 6))
    X0_2, poses_2 = np.empty((3, 3)), np.empty((2, 3, 3))
    for f in range(n):
        q, col = 0, 0
        for i in range(S):
            x, d = points[i][f], dims[i]
            if kinds[i] == GROUP_SE3:
                for a in range(16):
                    X0[a // 4, a % 4] = meas[f, q + a]
                rho, phi = se3_minus(x.reshape(4, 4), X0, poses)
                se3_inverse_jacobians(rho, phi, J6[0], J6[1], blocks)
                for a in range(3):
                    step[col + a], step[col + 3 + a] = rho[a], phi[a]
                Jinv[i] = J6[0]
            elif kinds[i] == GROUP_SE2:
                for a in range(9):
                    X0_2[a // 3, a % 3] = meas[f, q + a]
                tau = se2_minus(x.reshape(3, 3), X0_2, poses_2)
                se2_jr_inv(tau, Jinv[i, :3, :3])
                for a in range(3):
                    step[col + a] = tau[a]
            else:
                for a in range(d):
                    step[col + a] = x[a] - meas[f, q + a]
                    for b in range(d):
                        Jinv[i, a, b] = 1.0 if a == b else 0.0
            q += points[i].shape[1]
            col += d
        for a in range(m):
            inv = 1.0 / sigma[f, a]
            s = 0.0
            for b in range(m):
                s += meas[f, q0 + a * m + b] * step[b]
            JR[f, a, m] = (s + meas[f, q0 + m * m + a]) * inv
            col = 0
            for i in range(S):
                for j in range(dims[i]):
                    s = 0.0
                    for k in range(dims[i]):
                        s += meas[f, q0 + a * m + col + k] * Jinv[i, k, j]
                    JR[f, a, col + j] = s * inv
                col += dims[i]


def _kernel(groups: tuple[Group, ...]) -> Callable | None:
    """``Marginal(groups)``'s kernel, when every group has a compiled ``minus`` (:func:`group_kind`)."""
    kinds = [group_kind(g) for g in groups]
    if None in kinds:
        return None
    kinds, dims = np.array(kinds, dtype=np.int64), np.array([g.tangent_dim for g in groups], dtype=np.int64)

    def kernel(points, meas, sigma, JR):
        flat = tuple(np.ascontiguousarray(x).reshape(len(x), -1) for x in points)
        _linearise_marginal(flat, kinds, dims, meas, sigma, JR)

    return kernel
