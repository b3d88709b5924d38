"""PNG plots of a solve (needs the ``plot`` extra: matplotlib)."""

from __future__ import annotations

from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402

from swarmcal.evaluation import rotation_angle  # noqa: E402
from swarmcal.io import Dataset, Estimate  # noqa: E402


def trajectories(ds: Dataset, est: Estimate, path: Path, max_robots: int = 16) -> Path:
    """3D (or, of a 2D dataset, planar) trajectories ``T_WB``: estimate (solid) against truth (dashed) and
    dead reckoning (dotted)."""
    fig = plt.figure(figsize=(8, 7))
    ax = fig.add_subplot(projection="3d" if ds.dim == 3 else None)
    init = ds.initial_guess()
    G = ds.group
    colours = plt.cm.tab20(np.linspace(0, 1, max_robots))
    for i in range(min(len(ds.robots), max_robots)):
        c = colours[i]
        p = G.translation(est.poses[i])
        ax.plot(*p.T, color=c, lw=1.5, label="estimate" if i == 0 else None)
        if ds.groundtruth is not None:
            ax.plot(*G.translation(ds.groundtruth.poses[i]).T, "--", color=c, lw=1,
                    label="ground truth" if i == 0 else None)
        ax.plot(*G.translation(init.poses[i]).T, ":", color=c, lw=0.8, alpha=0.6,
                label="dead reckoning" if i == 0 else None)
    ax.set_xlabel("x [m]")
    ax.set_ylabel("y [m]")
    if ds.dim == 3:
        ax.set_zlabel("z [m]")
    ax.set_title(f"T_WB trajectories (first {min(len(ds.robots), max_robots)} of {len(ds.robots)} robots)")
    ax.legend(loc="upper left")
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)
    return path


def _calibration_errors(est: Estimate, gt) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    d = est.t_BM.shape[-1]
    bs_t = np.linalg.norm(est.T_BS[..., :d, d] - gt.T_BS[..., :d, d], axis=-1)
    bs_r = np.rad2deg(rotation_angle(est.T_BS[..., :d, :d], gt.T_BS[..., :d, :d]))
    bm = np.linalg.norm(est.t_BM - gt.t_BM, axis=-1)
    return bs_t, bs_r, bm


def calibration(ds: Dataset, est: Estimate, path: Path) -> Path:
    """Per-robot calibration error, factory guess against estimate."""
    gt = ds.groundtruth
    before = _calibration_errors(ds.initial_guess(), gt)
    after = _calibration_errors(est, gt)
    titles = ["T_BS translation [m]", "T_BS rotation [deg]", "t_BM [m]"]
    fig, axes = plt.subplots(3, 1, figsize=(max(6, 0.18 * len(ds.robots) + 2), 8), sharex=True)
    x = np.arange(len(ds.robots))
    for ax, b, a, title in zip(axes, before, after, titles):
        ax.bar(x - 0.2, b, 0.4, label="factory guess", color="tab:gray")
        ax.bar(x + 0.2, a, 0.4, label="estimate", color="tab:blue")
        ax.set_ylabel(title)
    axes[0].legend()
    axes[-1].set_xlabel("robot")
    fig.suptitle("calibration error per robot")
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)
    return path


def error_curves(curves: dict[str, list[dict]], x_key: str, path: Path, title: str,
                 reference: dict[str, float] | None = None) -> Path:
    """RMSE ATE of T_WB, T_BS and t_BM against ``x_key`` for several labelled runs."""
    keys = [("T_WB_ate_m", "T_WB ATE [m]"), ("T_BS_ate_m", "T_BS ATE [m]"), ("t_BM_ate_m", "t_BM ATE [m]")]
    fig, axes = plt.subplots(3, 1, figsize=(7, 8), sharex=True)
    for label, rows in curves.items():
        xs = [r[x_key] for r in rows]
        for ax, (k, _) in zip(axes, keys):
            ax.plot(xs, [r[k] for r in rows], label=label)
    for ax, (k, name) in zip(axes, keys):
        if reference is not None and k in reference:
            ax.axhline(reference[k], color="k", ls="--", lw=1, label="LM (final)")
        ax.set_ylabel(name)
        ax.set_yscale("log")
        ax.grid(True, which="both", alpha=0.3)
    axes[0].legend(fontsize=8)
    axes[-1].set_xlabel(x_key)
    fig.suptitle(title)
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)
    return path


def report(ds: Dataset, est: Estimate, stats: dict, out: Path) -> list[Path]:
    """All plots of one solve into ``out``; returns their paths."""
    out = Path(out)
    paths = [trajectories(ds, est, out / "trajectories.png")]
    if ds.groundtruth is not None:
        paths.append(calibration(ds, est, out / "calibration.png"))
        if stats.get("error_per_step"):
            paths.append(error_curves({"GBP": stats["error_per_step"]}, "step", out / "error_vs_step.png",
                                      "error of the estimate so far, after each step"))
    return paths
