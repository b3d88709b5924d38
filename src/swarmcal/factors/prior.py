"""The prior on one variable (:class:`Prior`), with its compiled linearisation on SE(3), SE(2) and R^n."""

from __future__ import annotations

import dataclasses
from collections.abc import Callable

import numpy as np

from swarmcal.factors.base import _MeasuredOnGroup, _put, _put_residual
from swarmcal.lie import Group
from swarmcal.lie.compiled import (GROUP_RN, GROUP_SE2, GROUP_SE3, group_kind, jit_exact, se2_jr_inv, se2_minus,
    se3_inverse_jacobians, se3_minus)


@dataclasses.dataclass(frozen=True)
class Prior(_MeasuredOnGroup):
    """Prior on one variable: ``r = X (-) z = Log(z^-1 X)`` (``x - z`` on R^n).

    Slots ``(group,)``; measurement ``z (B, *group.param_shape)``. Used for the
    T_WB(0) priors, the T_BS and t_BM calibration priors and anchors.
    """

    @property
    def variable_groups(self) -> tuple[Group, ...]:
        return (self.group,)

    def compiled_linearisation(self) -> Callable | None:
        return {GROUP_SE3: linearise_prior_se3, GROUP_SE2: linearise_prior_se2,
                GROUP_RN: linearise_prior_rn}.get(group_kind(self.group))

    def _evaluate(self, values, measurement, jacobians):
        (X,) = values
        r = self.group.minus(X, measurement)
        return r, [self.group.jr_inv(r)] if jacobians else None


# -- compiled linearisation ---------------------------------------------------------------------


@jit_exact
def linearise_prior_se3(points, meas, sigma, JR):
    """``Prior(SE3)`` at ``points = (X (n, 4, 4),)``, ``meas = z (n, 4, 4)``: ``r = Log(z^-1 X)``, ``J = Jr^-1(r)``."""
    (X,) = points
    poses, blocks, J = np.empty((2, 4, 4)), np.empty((3, 3, 3)), np.empty((2, 6, 6))
    for f in range(len(X)):
        rho, phi = se3_minus(X[f], meas[f], poses)
        se3_inverse_jacobians(rho, phi, J[0], J[1], blocks)
        _put(JR, f, sigma, 0, J[0], 1.0)
        _put_residual(JR, f, sigma, rho + phi)


@jit_exact
def linearise_prior_rn(points, meas, sigma, JR):
    """``Prior(Rn(d))`` at ``points = (x (n, d),)``, ``meas = z (n, d)``: ``r = x - z``, ``J = I``."""
    (x,) = points
    n, d = x.shape
    for f in range(n):
        for a in range(d):
            inv = 1.0 / sigma[f, a]
            for c in range(d):
                JR[f, a, c] = inv if a == c else 0.0
            JR[f, a, d] = (x[f, a] - meas[f, a]) * inv


@jit_exact
def linearise_prior_se2(points, meas, sigma, JR):
    """``Prior(SE2)`` at ``points = (X (n, 3, 3),)``, ``meas = z (n, 3, 3)``: ``r = Log(z^-1 X)``, ``J = Jr^-1(r)``."""
    (X,) = points
    poses, J = np.empty((2, 3, 3)), np.empty((3, 3))
    for f in range(len(X)):
        tau = se2_minus(X[f], meas[f], poses)
        se2_jr_inv(tau, J)
        _put(JR, f, sigma, 0, J, 1.0)
        _put_residual(JR, f, sigma, tau)
