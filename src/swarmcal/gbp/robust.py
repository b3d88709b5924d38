"""The per-factor step control and robust weights: the paper's adaptive regulariser
(:class:`Regulariser`, a prior ``lambda I`` on each factor's step) and the robust kernels' information
scale (:func:`robust_weight`). The compiled passes do the same per row
(:func:`swarmcal.gbp.compiled.factor_weights`)."""

from __future__ import annotations

import functools
from dataclasses import dataclass
from typing import Literal

import numpy as np

RobustKernel = Literal["none", "dcs", "huber"]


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
