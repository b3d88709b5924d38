"""What a MR.CLAM run writes: TUM trajectories, calibration, metrics and a plot."""

from __future__ import annotations

import json
import os
from dataclasses import asdict
from pathlib import Path

import numpy as np

from swarmcal.io import json_safe, versioned
from swarmcal.lie import SE3
from swarmcal.mrclam.solve import PlanarResult
from swarmcal.team import OUTPUTS

def se3_of_xytheta(poses: np.ndarray) -> np.ndarray:
    """(x, y, theta) ``(..., 3)`` -> SE(3) ``(..., 4, 4)`` with z = 0."""
    out = np.broadcast_to(np.eye(4), poses.shape[:-1] + (4, 4)).copy()
    out[..., :3, :3] = SE3.rotation(SE3.exp(np.concatenate([np.zeros(poses.shape[:-1] + (5,)),
                                                            poses[..., 2:]], axis=-1)))
    out[..., 0, 3], out[..., 1, 3] = poses[..., 0], poses[..., 1]
    return out




def robot_ids(result: PlanarResult) -> list[str]:
    """The robots' ids in the files: a bag's (``stats["robot_ids"]``), else MR.CLAM's ``Robot<k>``."""
    return result.stats.get("robot_ids") or [f"Robot{k}" for k in result.robots]


def write_mrclam_estimate(result: PlanarResult, out_dir: str | os.PathLike, plot: bool = True,
                          trajectory: str | None = None) -> list[Path]:
    """Write ``result`` into the estimate folder ``out_dir`` (created).

    ``<id>.tum`` (:func:`robot_ids`; TUM lines ``timestamp tx ty tz qx qy qz qw``, dataset time in s, z = 0, one
    line per step) of ``trajectory`` (default: the configured output): "filter" (``poses``), "lagged" (``poses_lagged``) or
    "smoothed" (``poses_smoothed``); ``calibration.csv`` (``robot,bs_x,bs_y,bs_theta,bm_x,bm_y``, by id),
    ``metrics.json`` (metrics or ``"unscored"``, settings, noise, stats without per-step arrays
    plus per-step time / RSS summaries) and ``trajectories.png`` (with ``plot``). Returns the paths.
    """
    from swarmcal.io import write_tum

    trajectory = trajectory or result.config.output
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    paths = []
    poses = {"filter": result.poses, "lagged": result.poses_lagged, "smoothed": result.poses_smoothed}.get(trajectory)
    if poses is None:
        raise ValueError(f"no {trajectory!r} trajectory in this result; expected one of "
                         f"{', '.join(t for t in OUTPUTS if t != 'smoothed' or result.poses_smoothed is not None)}")
    names = robot_ids(result)
    stamps = result.team_times()
    for i, name in enumerate(names):
        ok = np.isfinite(poses[i]).all(-1)
        path = out / f"{name}.tum"
        write_tum(path, stamps[i, ok], se3_of_xytheta(poses[i][ok]))
        paths.append(path)
    path = out / "calibration.csv"
    lines = ["robot,bs_x,bs_y,bs_theta,bm_x,bm_y,clock_offset_s,clock_offset_sigma_s"]
    zeros = np.zeros(len(names))
    offset = zeros if result.clock_offset is None else result.clock_offset
    sigma = zeros if result.clock_offset_sigma is None else result.clock_offset_sigma
    for i, name in enumerate(names):
        lines.append(",".join([name] + [repr(float(v)) for v in (*result.T_BS[i], *result.t_BM[i], offset[i], sigma[i])]))
    path.write_text("\n".join(lines) + "\n")
    paths.append(path)
    if result.tags is not None:   # the format's tags.csv in 2D: the lever arm (x, y) and the range offset
        path = out / "tags.csv"
        rows = [f"{names[r]},{tag}," + ",".join(repr(float(v)) for v in value)
                for r, tag, value in zip(result.tag_list.robot, result.tag_list.ids, result.tags)]
        path.write_text("\n".join(["robot,tag,x,y,offset"] + rows) + "\n")
        paths.append(path)
    stats = {k: v for k, v in result.stats.items() if k not in ("step_time_s", "rss_mib", "iterations_per_step")}
    if "rss_mib" in result.stats:
        rss = np.asarray(result.stats["rss_mib"])
        stats["rss_mib_first_last"] = [float(rss[0]), float(rss[-1])] if len(rss) else []
    doc = {"dataset": result.name, "robots": result.robots, "trajectory": trajectory,
           "odometry_delay_s_turn_scale": result.odometry_calibration,
           "metrics": result.metrics if result.metrics is not None else "unscored",
           "settings": asdict(result.config), "range_bearing_sigma": result.noise.range_bearing,
           "odometry_sigma": result.noise.odometry, "noise_correlation_time": result.noise.tau,
           "clock_offsets": clock_report(result), "stats": stats}
    path = out / "metrics.json"
    path.write_text(json.dumps(json_safe(versioned(doc)), indent=1) + "\n")
    paths.append(path)
    if plot:
        paths.append(plot_trajectories(result, out / "trajectories.png", trajectory))
    from swarmcal.ros.commands import planar_ros_outputs  # <id>.tum and, with rosbags, estimate.mcap

    paths += [p for p in planar_ros_outputs(result, out, trajectory) if p not in paths]
    return paths


def clock_report(result: PlanarResult) -> dict | None:
    """``metrics.json``'s ``clock_offsets`` (None when not estimated): per robot id the final offset and its
    std (s), and the offsets after each step ``(K, N)`` with the steps' times (s, the team clock's)."""
    if result.clock_offset_history is None:
        return None
    return {"robots": robot_ids(result), "offset_s": result.clock_offset, "sigma_s": result.clock_offset_sigma,
            "step_time_s": result.times[:len(result.clock_offset_history)], "per_step_s": result.clock_offset_history,
            "search": result.stats.get("clock_search")}


def plot_trajectories(result: PlanarResult, path: str | os.PathLike, trajectory: str = "filter") -> Path:
    """Estimated (solid; ``trajectory`` as in :func:`write_mrclam_estimate`) against true (dashed)
    trajectories, surveyed landmarks (black x)."""
    from matplotlib import colormaps
    from matplotlib.figure import Figure   # (not pyplot: its import costs half a second of CPU)

    poses = {"filter": result.poses, "lagged": result.poses_lagged, "smoothed": result.poses_smoothed}[trajectory]
    metric = {"filter": "T_WB_ate_m", "lagged": "lagged_T_WB_ate_m", "smoothed": "smoothed_T_WB_ate_m"}[trajectory]
    fig = Figure(figsize=(9, 6))
    ax = fig.subplots()
    colours = colormaps["tab10"](np.arange(len(result.robots)))
    for i, name in enumerate(robot_ids(result)):
        ax.plot(poses[i, :, 0], poses[i, :, 1], "-", color=colours[i], lw=1.2, label=name)
        if np.isfinite(result.groundtruth[i]).any():
            ax.plot(result.groundtruth[i, :, 0], result.groundtruth[i, :, 1], "--", color=colours[i], lw=0.8,
                    alpha=0.7)
    ax.plot(*result.landmark_positions.T, "kx", ms=7, label="landmarks (surveyed)")
    est = result.landmark_estimates
    if result.config.landmarks == "unknown" and np.isfinite(est).any():
        ax.plot(*est.T, "k+", ms=7, label="landmarks (estimated)")
    title = f"{result.name}: {trajectory} estimate (solid)"
    if result.metrics is not None:
        title += f" vs ground truth (dashed); RMSE ATE {result.metrics[metric]:.3f} m"
    else:
        title += " (unscored: no ground truth)"
    ax.set_title(title, fontsize=10)
    ax.set_xlabel("x [m]")
    ax.set_ylabel("y [m]")
    ax.set_aspect("equal", adjustable="datalim")
    ax.legend(fontsize=8, loc="best")
    ax.grid(True, alpha=0.3)
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    return Path(path)


def summary(metrics: dict | None, written: str, names: list[str] | None = None) -> str:
    """The RMSE ATE line of a run: filter, fixed-lag and smoothed, per robot (``names``)."""
    if not metrics:
        return "no ground truth: unscored"
    m = metrics
    names = names or [f"Robot{k + 1}" for k in range(len(m["T_WB_ate_m_per_robot"]))]
    per_robot = ", ".join(f"{n} {v:.3f}" for n, v in zip(names, m["T_WB_ate_m_per_robot"]))
    smoothed = f", smoothed {m['smoothed_T_WB_ate_m']:.4f} m" if "smoothed_T_WB_ate_m" in m else ""
    return (f"RMSE ATE: filter {m['T_WB_ate_m']:.4f} m (per robot: {per_robot}), fixed-lag "
            f"{m['lagged_T_WB_ate_m']:.4f} m{smoothed}; written: {written}")
