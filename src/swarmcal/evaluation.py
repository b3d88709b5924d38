"""Error metrics of the dataset spec's "Errors" section: RMSE ATE (m) and ARE (deg).

No alignment (the priors fix the gauge). T_WB errors are over all robots and all
steps t = 0..T in the world frame; T_BS and t_BM errors over robots, in frame B. The poses
are SE(3) or, of a 2D dataset, SE(2): the rotation error is then the heading's.
"""

from __future__ import annotations

from typing import TypedDict

import numpy as np

from swarmcal.io import POSE_GROUPS, Estimate, GroundTruth
from swarmcal.lie import SO2, SO3, wrap_angle


class ErrorMetrics(TypedDict, total=False):
    """RMSE translation errors (m) and rotation errors (deg); the tags' with tags (:func:`tag_errors`)."""

    T_WB_ate_m: float
    T_WB_are_deg: float
    T_BS_ate_m: float
    T_BS_are_deg: float
    t_BM_ate_m: float


def translation_rmse(t_est: np.ndarray, t_gt: np.ndarray) -> float:
    """sqrt(mean |t_est - t_gt|²) over all leading axes of (..., d) translations (m)."""
    return float(np.sqrt(np.mean(np.sum((np.asarray(t_est) - t_gt) ** 2, axis=-1))))


def rotation_angle(R_est: np.ndarray, R_gt: np.ndarray) -> np.ndarray:
    """The angle (rad) in [0, pi] of R_gtᵀ R_est ``(...)`` of rotations (..., 3, 3) (or (..., 2, 2): the
    heading difference)."""
    R = SO3 if np.shape(R_est)[-1] == 3 else SO2
    return np.linalg.norm(R.log(R.compose(R.inverse(R_gt), R_est)), axis=-1)


def rotation_rmse_deg(R_est: np.ndarray, R_gt: np.ndarray) -> float:
    """RMSE (deg) of :func:`rotation_angle` over all leading axes."""
    angle = rotation_angle(R_est, R_gt)
    return float(np.rad2deg(np.sqrt(np.mean(angle**2))))


def evaluate(estimate: Estimate, groundtruth: GroundTruth) -> ErrorMetrics:
    """RMSE ATE / ARE of T_WB (N, T+1), T_BS (N) and ATE of t_BM (N) against ground truth (SE(3) or SE(2))."""
    for name in ("poses", "T_BS", "t_BM"):
        est, gt = np.shape(getattr(estimate, name)), np.shape(getattr(groundtruth, name))
        if est != gt:
            raise ValueError(f"estimate.{name} has shape {est}, ground truth {gt}")
    G = POSE_GROUPS[np.shape(estimate.poses)[-1] - 1]
    return ErrorMetrics(
        T_WB_ate_m=translation_rmse(G.translation(estimate.poses), G.translation(groundtruth.poses)),
        T_WB_are_deg=rotation_rmse_deg(G.rotation(estimate.poses), G.rotation(groundtruth.poses)),
        T_BS_ate_m=translation_rmse(G.translation(estimate.T_BS), G.translation(groundtruth.T_BS)),
        T_BS_are_deg=rotation_rmse_deg(G.rotation(estimate.T_BS), G.rotation(groundtruth.T_BS)),
        t_BM_ate_m=translation_rmse(estimate.t_BM, groundtruth.t_BM),
        **tag_errors(estimate, groundtruth),
    )


def tag_errors(estimate: Estimate, groundtruth: GroundTruth) -> dict:
    """RMSE of the tags' lever arms ``t_BA`` (m, frame B) and range offsets (m), when both have tags
    (``(A, dim + 1)`` each)."""
    if groundtruth.tags is None or estimate.tags is None:
        return {}
    est, gt = np.asarray(estimate.tags), np.asarray(groundtruth.tags)
    if est.shape != gt.shape:
        raise ValueError(f"estimate.tags has shape {est.shape}, ground truth {gt.shape}")
    return {"t_BA_ate_m": translation_rmse(est[:, :-1], gt[:, :-1]),
            "tag_offset_rmse_m": float(np.sqrt(np.mean((est[:, -1] - gt[:, -1]) ** 2)))}


def planar_errors(poses: np.ndarray, gt: np.ndarray) -> dict:
    """RMSE ATE (m) and ARE (deg) of planar trajectories ``(N, K, 3)`` (x, y, theta) against ``gt``
    (NaN where unknown), per robot and overall, over the steps with ground truth (no alignment);
    the key names of :func:`evaluate`."""
    ok = np.isfinite(gt).all(-1) & np.isfinite(poses).all(-1)
    dt = np.where(ok, np.sum((poses[..., :2] - gt[..., :2]) ** 2, -1), 0.0)
    dr = np.where(ok, wrap_angle(poses[..., 2] - gt[..., 2]) ** 2, 0.0)
    n = ok.sum(1)
    with np.errstate(invalid="ignore", divide="ignore"):
        ate = np.sqrt(dt.sum(1) / n)
        are = np.rad2deg(np.sqrt(dr.sum(1) / n))
    total = max(int(n.sum()), 1)
    return {"T_WB_ate_m": float(np.sqrt(dt.sum() / total)) if n.sum() else float("nan"),
            "T_WB_are_deg": float(np.rad2deg(np.sqrt(dr.sum() / total))) if n.sum() else float("nan"),
            "T_WB_ate_m_per_robot": [float(x) for x in ate], "T_WB_are_deg_per_robot": [float(x) for x in are],
            "scored_steps": int(n.sum())}
