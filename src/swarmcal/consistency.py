"""Consistency of an estimate's marginal covariances against ground truth.

For every estimated quantity the error ``e`` is taken in the frames of the spec's
``covariance.csv`` (``docs/format.md``, version 1.1): ``T_WB`` translation
``t_gt - t_est`` in the world frame, ``T_WB`` rotation ``Log(R_est^T R_gt)`` in the body
frame (so that ``R_gt = R_est Exp(e)``), ``T_BS`` the same in frames B / S, ``t_BM`` in B.
With ``C`` the estimate's covariance of that block (full where the estimate has one,
otherwise the diagonal of its sigma columns):

* ``z_k^2 = e_k^2 / C_kk`` per component (mean 1 when the sigmas are right);
* ``NEES = e^T C^-1 e`` per sample (``chi^2`` with ``d`` degrees of freedom when consistent)
  and ``ANEES`` its mean over the ``S`` samples, whose two-sided 95% bounds are
  ``chi2.ppf({0.025, 0.975}, S d) / S``; the mean ``z^2`` has the same bounds divided by ``d``.
  The bounds assume independent samples; the errors along one trajectory are correlated,
  so a consistent estimator leaves them more often than 5% of the time;
* the fraction of components with ``|z| > 3`` (0.27% when Gaussian and consistent).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.stats import chi2

from swarmcal.io import POSE_GROUPS, Estimate, GroundTruth

#: The blocks evaluated, in report order, with their dimensions.
QUANTITIES = {"T_WB translation": 3, "T_WB rotation": 3, "T_BS": 6, "t_BM": 3}


def spec_covariance(X: np.ndarray, cov: np.ndarray) -> np.ndarray:
    """Covariance ``(..., 6, 6)`` in the spec's frames from the tangent covariance ``cov (..., 6, 6)``
    of the right perturbation ``X Exp(tau)`` of poses ``X (..., 4, 4)`` (SE(2): ``(..., 3, 3)`` each).

    To first order ``t = t_bar + R rho`` and ``R = R_bar Exp(phi)``, so the spec's block is
    ``A cov A^T`` with ``A = diag(R_bar, I)``: translation in the parent frame, rotation tangent
    in the child frame.
    """
    d = np.shape(X)[-1] - 1
    A = np.zeros(np.shape(cov))
    A[..., :d, :d] = X[..., :d, :d]
    A[..., d:, d:] = np.eye(np.shape(cov)[-1] - d)
    C = A @ cov @ np.swapaxes(A, -1, -2)
    return 0.5 * (C + np.swapaxes(C, -1, -2))


def se3_error(est: np.ndarray, gt: np.ndarray) -> np.ndarray:
    """Errors ``(..., 6)`` ``[t_gt - t_est, Log(R_est^T R_gt)]`` of poses ``(..., 4, 4)`` (spec frames); of
    SE(2) poses ``(..., 3)``."""
    G = POSE_GROUPS[np.shape(est)[-1] - 1]
    R = G.rotation_group
    dt = G.translation(gt) - G.translation(est)
    dr = R.log(R.compose(R.inverse(G.rotation(est)), G.rotation(gt)))
    return np.concatenate([dt, dr], axis=-1)


@dataclass
class Consistency:
    """Statistics of ``S`` samples of one ``d``-dimensional block.

    ``nees (S,)`` per sample (for ``T_WB`` the samples are robot-major ``(N, T+1)`` flattened);
    ``mean_z2`` over all ``S d`` components, ``z2_per_component (d,)``; ``anees`` with its 95%
    bounds ``anees_bounds``; ``mean_z2_bounds`` the same for the mean ``z^2``; ``beyond_3sigma``
    the fraction of components with ``|z| > 3``; ``nees_outside`` the fraction of samples whose
    NEES leaves the per-sample 95% interval of ``chi^2(d)``; ``full``: whether full covariances
    were used (otherwise the diagonal).
    """

    dim: int
    samples: int
    mean_z2: float
    z2_per_component: np.ndarray
    mean_z2_bounds: tuple[float, float]
    nees: np.ndarray
    anees: float
    anees_bounds: tuple[float, float]
    beyond_3sigma: float
    nees_outside: float
    full: bool
    z: np.ndarray

    def summary(self) -> dict:
        """The scalar statistics as plain floats (for JSON and tables)."""
        return {"dim": self.dim, "samples": self.samples, "mean_z2": self.mean_z2,
                "z2_per_component": [float(v) for v in self.z2_per_component],
                "mean_z2_bounds": list(self.mean_z2_bounds), "anees": self.anees,
                "anees_bounds": list(self.anees_bounds), "beyond_3sigma": self.beyond_3sigma,
                "nees_outside": self.nees_outside, "full_covariance": self.full}


def consistency(error: np.ndarray, cov: np.ndarray | None = None, sigma: np.ndarray | None = None
                ) -> Consistency:
    """Statistics of errors ``(S, d)`` against covariances ``cov (S, d, d)`` or sigmas ``(S, d)``."""
    e = np.asarray(error, dtype=float)
    S, d = e.shape
    if cov is None:
        if sigma is None:
            raise ValueError("consistency needs covariances or sigmas")
        var = np.square(np.asarray(sigma, dtype=float))
        nees = np.sum(e * e / var, axis=-1)
    else:
        cov = np.asarray(cov, dtype=float)
        var = np.diagonal(cov, axis1=-2, axis2=-1)
        nees = np.einsum("si,si->s", e, np.linalg.solve(cov, e[..., None])[..., 0])
    z = e / np.sqrt(var)
    lo, hi = chi2.ppf([0.025, 0.975], S * d)
    one_lo, one_hi = chi2.ppf([0.025, 0.975], d)
    return Consistency(
        dim=d, samples=S, mean_z2=float(np.mean(z * z)), z2_per_component=np.mean(z * z, axis=0),
        mean_z2_bounds=(float(lo / (S * d)), float(hi / (S * d))), nees=nees, anees=float(nees.mean()),
        anees_bounds=(float(lo / S), float(hi / S)), beyond_3sigma=float(np.mean(np.abs(z) > 3.0)),
        nees_outside=float(np.mean((nees < one_lo) | (nees > one_hi))), full=cov is not None, z=z)


def _diagonal_blocks(cov: np.ndarray | None, sl: slice) -> np.ndarray | None:
    return None if cov is None else cov[..., sl, sl]


def evaluate_consistency(estimate: Estimate, groundtruth: GroundTruth) -> dict[str, Consistency]:
    """Consistency of ``T_WB`` translation / rotation, ``T_BS`` and ``t_BM`` (see the module docstring).

    Uses ``estimate.pose_cov`` / ``bs_cov`` / ``bm_cov`` where present, otherwise the sigma
    columns; a quantity with neither is left out. ``T_WB`` samples: all robots and steps.
    """
    out: dict[str, Consistency] = {}
    N, T1 = estimate.poses.shape[:2]
    e = se3_error(estimate.poses, groundtruth.poses).reshape(N * T1, -1)
    D, d = e.shape[1], estimate.poses.shape[-1] - 1
    pose_cov = None if estimate.pose_cov is None else estimate.pose_cov.reshape(N * T1, D, D)
    pose_sigma = None if estimate.pose_sigma is None else estimate.pose_sigma.reshape(N * T1, D)
    if pose_cov is not None or pose_sigma is not None:
        for name, sl in (("T_WB translation", slice(0, d)), ("T_WB rotation", slice(d, D))):
            out[name] = consistency(e[:, sl], _diagonal_blocks(pose_cov, sl),
                                    None if pose_sigma is None else pose_sigma[:, sl])
    if estimate.bs_cov is not None or estimate.bs_sigma is not None:
        out["T_BS"] = consistency(se3_error(estimate.T_BS, groundtruth.T_BS), estimate.bs_cov, estimate.bs_sigma)
    if estimate.bm_cov is not None or estimate.bm_sigma is not None:
        out["t_BM"] = consistency(groundtruth.t_BM - estimate.t_BM, estimate.bm_cov, estimate.bm_sigma)
    return out


def summarise(stats: dict[str, Consistency]) -> dict[str, dict]:
    """``{quantity: Consistency.summary()}``."""
    return {name: c.summary() for name, c in stats.items()}


#: Short column names of the mean ``z^2`` per quantity (experiment tables).
Z2_COLUMNS = {"T_WB translation": "z2_T_WB_t", "T_WB rotation": "z2_T_WB_r", "T_BS": "z2_T_BS", "t_BM": "z2_t_BM"}


def z2_columns(estimate: Estimate, groundtruth: GroundTruth) -> dict[str, float]:
    """``{Z2_COLUMNS[q]: mean z^2}`` of the quantities the estimate has covariances or sigmas for."""
    return {Z2_COLUMNS[q]: c.mean_z2 for q, c in evaluate_consistency(estimate, groundtruth).items()}


def format_table(columns: dict[str, dict[str, dict]]) -> str:
    """A text table: one row per quantity; for each column (an estimate's name, ``columns[name]`` as
    :func:`summarise` gives) the mean ``z^2``, the ANEES with its 95% bounds and the fraction of
    components beyond 3 sigma."""
    width = 37
    lines = [f"{'consistency':<18}" + "".join(f"{name[:width - 2]:>{width}}" for name in columns),
             f"{'':<18}" + f"{'mean z2':>9}{'ANEES [95% bounds]':>20}{'>3sig':>8}" * len(columns)]
    for q in QUANTITIES:
        row = f"{q:<18}"
        for stats in columns.values():
            s = stats.get(q)
            if s is None:
                row += f"{'-':>{width}}"
                continue
            lo, hi = s["anees_bounds"]
            row += f"{s['mean_z2']:>9.2f}{s['anees']:>7.2f} [{lo:5.2f},{hi:5.2f}]{100 * s['beyond_3sigma']:>7.1f}%"
        lines.append(row)
    return "\n".join(lines)
