"""The range-bearing noise model of MR.CLAM: the paper's, or fitted from held-out landmark residuals."""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import TYPE_CHECKING

import numpy as np

from swarmcal.factors import range_bearing
from swarmcal.lie import wrap_angle
from swarmcal.mrclam.config import FITTED_SIGMA_CEILING, FITTED_SIGMA_FLOOR, PAPER_ODOMETRY_SIGMA, PAPER_RANGE_BEARING_SIGMA
from swarmcal.mrclam.problem import PlanarProblem, _act_inverse, _compose

if TYPE_CHECKING:
    from swarmcal.mrclam.solve import PlanarResult

@dataclass
class NoiseModel:
    """Sigmas: ``odometry (3,)`` per step (x, y, theta), ``range_bearing (N, 2)`` per observer."""

    odometry: np.ndarray
    range_bearing: np.ndarray
    source: str = "paper"
    tau: list | None = None

    @classmethod
    def paper(cls, n_robots: int, subsample: float = 1.0) -> "NoiseModel":
        return cls(PAPER_ODOMETRY_SIGMA * math.sqrt(subsample), np.tile(PAPER_RANGE_BEARING_SIGMA, (n_robots, 1)))


def _robust_scale(x: np.ndarray) -> float:
    x = x[np.isfinite(x)]
    return float(1.4826 * np.median(np.abs(x - np.median(x)))) if len(x) else float("nan")


def landmark_rows(problem: PlanarProblem, steps: np.ndarray | None = None) -> np.ndarray:
    """Mask ``(M_all,)`` of ``problem``'s landmark detections (of the ``steps`` when given)."""
    d = problem.detections
    return ~d.is_robot if steps is None else ~d.is_robot & np.isin(d.step, steps)


def landmark_residuals(problem: PlanarProblem, poses: np.ndarray, T_BS: np.ndarray,
                       steps: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray]:
    """(range, bearing) residuals ``(M, 2)`` of the landmark detections at ``poses (N, K, 3)`` and
    ``T_BS (N, 3)``, against the surveyed landmarks, and their observers ``(M,)``.

    ``steps``: restrict to detections of these steps (:func:`landmark_rows`). Rows with non-finite poses are NaN.
    """
    d = problem.detections
    sel = landmark_rows(problem, steps)
    obs, st = d.observer[sel], d.step[sel]
    T_WS = _compose(poses[obs, st], T_BS[obs])
    h = range_bearing(_act_inverse(T_WS, problem.landmark_positions[d.target[sel]]))
    r = h - d.z[sel]
    r[:, 1] = wrap_angle(r[:, 1])
    return r, obs


def _step_sums(values: np.ndarray, obs: np.ndarray, step: np.ndarray, shape: tuple[int, int]
               ) -> tuple[np.ndarray, np.ndarray]:
    """Per (observer, step) ``shape``: the count and the sum of the finite ``values (M,)``."""
    ok = np.isfinite(values)
    count, total = np.zeros(shape), np.zeros(shape)
    np.add.at(count, (obs[ok], step[ok]), 1.0)
    np.add.at(total, (obs[ok], step[ok]), values[ok])
    return count, total


def _less_step_mean(r: np.ndarray, obs: np.ndarray, step: np.ndarray) -> np.ndarray:
    """Residuals ``r (M, 2)`` with each (observer, step)'s mean bearing removed, the ``m >= 2`` that remain
    scaled by ``sqrt(m / (m - 1))`` (NaN where ``m = 1``); see :func:`sensor_residuals`."""
    count, total = _step_sums(r[:, 1], obs, step, (int(obs.max(initial=0)) + 1, int(step.max(initial=0)) + 1))
    m, mean = count[obs, step], total[obs, step] / np.maximum(count[obs, step], 1.0)
    out = r.copy()
    out[:, 1] = np.where(np.isfinite(r[:, 1]) & (m >= 2), (r[:, 1] - mean) * np.sqrt(m / np.maximum(m - 1, 1)),
                         np.nan)
    return out


def sensor_residuals(problem: PlanarProblem, poses: np.ndarray, T_BS: np.ndarray,
                     steps: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """:func:`landmark_residuals` less what an error of the pose's heading explains, with the
    observers and the steps ``(M,)`` of the rows.

    A heading error of the pose at which the residuals are taken turns every bearing its observer
    takes at that step by the same angle; that part is the estimate's error, not the sensor's, and
    its correlation in time is the estimate's smoothness. So each (observer, step)'s mean bearing
    residual is removed, and the ``m >= 2`` that remain are scaled by ``sqrt(m / (m - 1))`` to keep
    a white error's scale (NaN where ``m = 1``). The ranges are kept: a heading error leaves them.
    """
    r, obs = landmark_residuals(problem, poses, T_BS, steps)
    step = problem.detections.step[landmark_rows(problem, steps)]
    return _less_step_mean(r, obs, step), obs, step


def _step_period(problem: PlanarProblem) -> float:
    return problem.times[1] - problem.times[0] if len(problem.times) > 1 else 1.0


def correlation_time(problem: PlanarProblem, result: "PlanarResult", steps: np.ndarray | None = None,
                     max_lag: int = 30, min_pairs: int = 50) -> np.ndarray:
    """Integrated autocorrelation times ``(2,)`` (range, bearing), in steps, of the landmark residuals
    (:func:`sensor_residuals`).

    The residuals of one (observer, landmark) pair over the steps form a series; the lag-``l``
    correlation ``rho_l`` is the robust one of all pairs ``l`` steps apart (from the MAD scales
    of their sums and differences, ``(S+^2 - S-^2) / (S+^2 + S-^2)``), pooled over the team;
    ``tau = 1 + 2 sum rho_l`` over the lags before ``rho`` first drops below 0.05 (or too few
    pairs), at most ``max_lag``. ``tau = 1`` for white residuals.
    """
    r, obs, step = sensor_residuals(problem, result.poses_lagged, result.T_BS, steps)
    key = obs * 1000 + problem.detections.target[landmark_rows(problem, steps)]
    keys, row = np.unique(key, return_inverse=True)
    table = np.full((len(keys), int(step.max()) + 1 + max_lag, 2), np.nan) if len(step) else np.zeros((0, 1, 2))
    table[row, step] = r
    tau = np.ones(2)
    for c in range(2):
        for lag in range(1, max_lag + 1):
            x, y = table[:, :-lag, c].ravel(), table[:, lag:, c].ravel()
            ok = np.isfinite(x) & np.isfinite(y)
            if ok.sum() < min_pairs:
                break
            sp, sm = _robust_scale(x[ok] + y[ok]), _robust_scale(x[ok] - y[ok])
            rho = (sp * sp - sm * sm) / max(sp * sp + sm * sm, 1e-300)
            if rho < 0.05:
                break
            tau[c] += 2.0 * rho
    return tau


def odometry_heading_sigma(problem: PlanarProblem, result: "PlanarResult", steps: np.ndarray | None = None,
                           shifted: bool = True, min_pairs: int = 30, max_measured: float = 0.25) -> float:
    """The odometry's heading sigma per step (rad), measured against the landmarks' bearings.

    At a step ``k`` where an observer sees ``m`` landmarks, its heading at ``result``'s fixed-lag
    pose plus its mean bearing residual there is a heading measured by the bearings alone (to first
    order it does not depend on the pose's heading). The detections were moved to the step time
    with the odometry (``shifted``, ``shift_measurements``), so that heading carries the fraction
    ``f_k`` of the step's odometry error ``e_k`` accrued by the detections' mean time:
    ``-f_k e_k``. Its change over two consecutive such steps, less the odometry's heading
    increment, is ``-(1 - f_k) e_k - f_k+1 e_k+1`` plus the two measured headings' own errors, of
    variance ``s^2 (1/m_k + 1/m_k+1)`` (``s``: the observer's robust bearing scale of
    :func:`sensor_residuals`). So the odometry's variance is the mean square of those changes less
    the mean of these, over the mean of ``(1 - f_k)^2 + f_k+1^2`` (1 when not ``shifted``).
    NaN (not measured) with fewer than ``min_pairs`` pairs, or where the measured headings' part is
    over ``max_measured`` of the mean square (bearings too poor to tell, e.g. a pilot whose
    calibration has not converged).
    """
    r, obs = landmark_residuals(problem, result.poses_lagged, result.T_BS, steps)
    sel = landmark_rows(problem, steps)
    step = problem.detections.step[sel]
    spec = _less_step_mean(r, obs, step)
    N, K = result.poses_lagged.shape[:2]
    fraction = (np.clip((problem.detections.time[sel] - problem.times[step]) / _step_period(problem), 0.0, 1.0)
                if shifted else np.zeros(len(step)))
    count, total = _step_sums(r[:, 1], obs, step, (N, K))
    _, accrued = _step_sums(np.where(np.isfinite(r[:, 1]), fraction, np.nan), obs, step, (N, K))
    seen = count > 0
    heading = np.where(seen, result.poses_lagged[..., 2] + total / np.maximum(count, 1.0), np.nan)
    f = accrued / np.maximum(count, 1.0)
    error = wrap_angle(heading[:, 1:] - heading[:, :-1] - problem.odometry[:, :K - 1, 2])
    scale = np.array([_robust_scale(spec[obs == i, 1]) for i in range(N)])
    scale = np.where(np.isfinite(scale), scale, _robust_scale(spec[:, 1]))
    measured = scale[:, None] ** 2 * (1.0 / np.maximum(count[:, 1:], 1.0) + 1.0 / np.maximum(count[:, :-1], 1.0))
    pair = seen[:, 1:] & seen[:, :-1] & np.isfinite(error) & np.isfinite(measured)
    if pair.sum() < min_pairs:
        return float("nan")
    square, part = float(np.mean(error[pair] ** 2)), float(np.mean(measured[pair]))
    gain = float(np.mean(((1.0 - f[:, :-1]) ** 2 + f[:, 1:] ** 2)[pair]))
    return math.sqrt((square - part) / gain) if part <= max_measured * square else float("nan")


def fit_noise(problem: PlanarProblem, result: "PlanarResult", steps: np.ndarray | None = None,
              min_samples: int = 30, tau: np.ndarray | None = None) -> NoiseModel:
    """Per-robot range-bearing sigmas from the landmark detections of ``problem`` (the held-out
    ones, see :func:`noise_model`): the robust scales (1.4826 MAD) of their residuals
    (:func:`sensor_residuals`) at ``result``'s fixed-lag poses and final ``T_BS``, times
    ``sqrt(tau)`` (``tau (2,)``: the residuals' correlation times, :func:`correlation_time`; 1 when
    not given), clipped to [:data:`FITTED_SIGMA_FLOOR`, :data:`FITTED_SIGMA_CEILING`]. A robot with fewer than
    ``min_samples`` residuals of a channel gets the team's pooled scale of it (the paper's value
    if the team has fewer too). Odometry: the paper's."""
    r, obs, _ = sensor_residuals(problem, result.poses_lagged, result.T_BS, steps)
    N = len(problem.robots)
    sig = np.tile(PAPER_RANGE_BEARING_SIGMA, (N, 1))
    for c in range(2):
        ok = np.isfinite(r[:, c])
        x, o = r[ok, c], obs[ok]
        if len(x) >= min_samples:
            sig[:, c] = _robust_scale(x)
        for i in range(N):
            if (o == i).sum() >= min_samples:
                sig[i, c] = _robust_scale(x[o == i])
    if tau is not None:
        sig = sig * np.sqrt(tau)
    sig = np.clip(sig, FITTED_SIGMA_FLOOR, FITTED_SIGMA_CEILING)
    return NoiseModel(PAPER_ODOMETRY_SIGMA * math.sqrt(_step_period(problem)), sig, "fitted")
