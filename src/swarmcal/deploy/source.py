"""What a robot process reads and writes: a swarmcal dataset (SE(3)) or a MR.CLAM folder (SE(2)).

:func:`detect_format` tells them apart (``meta.json`` against ``Barcodes.dat``); :func:`load`
gives one robot's source for :class:`~swarmcal.deploy.node.RobotNode` and the solver settings of
that format; :func:`write_robot` writes what the robot estimated, and :func:`gather_mrclam` turns
the robots' outputs into what ``swarmcal mrclam`` writes, scored against the ground truth.
"""

from __future__ import annotations

import dataclasses
import json
from pathlib import Path
from typing import Literal

import numpy as np

from swarmcal.io import read_dataset, write_estimate, write_tum
from swarmcal.lie import SE2
from swarmcal.team import SolverConfig

Format = Literal["dataset", "mrclam"]
ROBOT_FILE = "robot.npz"


def detect_format(path: str | Path) -> Format:
    """``"dataset"`` for a swarmcal dataset folder, ``"mrclam"`` for a MR.CLAM one (ValueError otherwise)."""
    path = Path(path)
    if (path / "meta.json").is_file():
        return "dataset"
    if (path / "Barcodes.dat").is_file() or (path / "Barcodes.dat.gz").is_file():
        return "mrclam"
    raise ValueError(f"{path}: neither a swarmcal dataset (meta.json) nor a MR.CLAM folder (Barcodes.dat)")


def config_class(fmt: Format) -> type[SolverConfig]:
    """The solver settings of a format: :class:`SolverConfig`, or MR.CLAM's subclass of it."""
    if fmt == "mrclam":
        from swarmcal.mrclam.config import PlanarConfig

        return PlanarConfig
    return SolverConfig


def robot_ids(path: str | Path, fmt: Format) -> list[str]:
    """The team's robot ids."""
    if fmt == "dataset":
        return list(read_dataset(path).robots)
    from swarmcal.mrclam.node import robot_name
    from swarmcal.mrclam.reader import read_mrclam

    return [robot_name(k) for k in read_mrclam(path, allow_missing_robots=True, only=()).team]


def load(path: str | Path, robot_id: str, config: SolverConfig, fmt: Format, steps: int | None = None):
    """Robot ``robot_id``'s source: the :class:`~swarmcal.io.Dataset` or its
    :class:`~swarmcal.mrclam.node.MrclamSource` (its own files only; ``steps`` limits the log)."""
    if fmt == "dataset":
        ds = read_dataset(path)
        if robot_id not in ds.robots:
            raise ValueError(f"robot {robot_id!r} is not in {path}/meta.json (robots: {', '.join(ds.robots)})")
        return ds
    from swarmcal.mrclam.node import robot_source

    return robot_source(path, robot_id, config, steps)


def write_robot(node, out: Path) -> None:
    """A robot's own estimate in ``out``: the spec's estimate files (a dataset) or, for MR.CLAM, its
    TUM trajectory of the configured output and :data:`ROBOT_FILE` with every output for the gatherer."""
    out.mkdir(parents=True, exist_ok=True)
    if node.ds is not None:
        tags = node.ds.tags
        write_estimate(node.estimate(), out, tags=None if tags is None else tags.only(node.i))
        return
    run = node.result()
    xyt = {name: SE2.as_xytheta(getattr(run, name)[0]) if getattr(run, name) is not None else None
           for name in ("filter", "lagged", "smoothed")}
    T_BS, t_BM = node.team.calibration_xytheta()
    times = node.team.p.times[: node.steps]
    arrays = {f"poses_{k}": v for k, v in xyt.items() if v is not None}
    arrays |= {"times": times, "T_BS": T_BS[0], "t_BM": t_BM[0], "filter_cov": run.filter_cov[0],
               "lagged_cov": run.lagged_cov[0], "range_bearing_sigma": node.team.noise.range_bearing[node.i],
               "iterations": run.iterations}
    if run.smoothed_cov is not None:   # carried back through the window's conditionals, as in-process
        arrays["smoothed_cov"] = run.smoothed_cov[0]
    np.savez(out / ROBOT_FILE, **arrays)
    poses = xyt[node.config.output]
    ok = np.isfinite(poses).all(axis=-1)
    from swarmcal.mrclam.output import se3_of_xytheta

    write_tum(out / f"{node.id}.tum", times[ok], se3_of_xytheta(poses[ok]))


def estimate_json(node) -> dict:
    """The robot's current estimate as JSON (the answer to the ``estimate`` query)."""
    T_BS, t_BM = node.team.calibration()
    run = node.result()
    return {"robot": node.id, "poses": run.poses(node.config.output)[0, : node.steps_added].tolist(),
            "T_BS": T_BS[0].tolist(), "t_BM": t_BM[0].tolist()}


def gather_mrclam(directory: Path, config, out: Path, robot_dirs: dict[str, Path], stats: list[dict],
                  plot: bool = True) -> dict | None:
    """Assemble the robots' outputs in ``robot_dirs`` into what ``swarmcal mrclam`` writes in ``out``
    (the gatherer reads every file of ``directory`` for the scoring); returns the metrics."""
    from swarmcal.mrclam.noise import NoiseModel
    from swarmcal.mrclam.output import write_mrclam_estimate
    from swarmcal.mrclam.problem import prepare
    from swarmcal.mrclam.reader import read_mrclam
    from swarmcal.mrclam.solve import PlanarResult, dead_reckoning, mrclam_metrics

    log = read_mrclam(directory, allow_missing_robots=True)
    problem = prepare(log, config)
    parts = [dict(np.load(robot_dirs[f"Robot{k}"] / ROBOT_FILE)) for k in problem.robots]
    K = len(parts[0]["times"])
    stack = {name: np.stack([p[name] for p in parts]) for name in parts[0] if name != "times"}
    smoothed = stack.get("poses_smoothed")
    dr = dead_reckoning(problem)[:, :K]
    sub = dataclasses.replace(problem, times=problem.times[:K], groundtruth=problem.groundtruth[:, :K])
    noise = NoiseModel(config.odometry_sigmas(), stack["range_bearing_sigma"], config.noise)
    result = PlanarResult(
        name=problem.name, robots=list(problem.robots), times=parts[0]["times"], poses=stack["poses_filter"],
        poses_lagged=stack["poses_lagged"], poses_smoothed=smoothed, T_BS=stack["T_BS"], t_BM=stack["t_BM"],
        T_BS0=problem.T_BS0.copy(), t_BM0=problem.t_BM0.copy(), groundtruth=sub.groundtruth.copy(),
        dead_reckoning=dr, landmark_positions=problem.landmark_positions.copy(),
        landmark_estimates=problem.landmark_positions.copy(), noise=noise, config=config,
        stats={"solver": "gbp (one process per robot)", "steps": K, "robots": stats,
               "wall_time_s": max((s.get("wall_s") or 0.0) for s in stats) if stats else 0.0,
               "iterations": int(stack["iterations"].sum())},
        metrics=mrclam_metrics(sub, stack["poses_filter"], stack["poses_lagged"], stack["T_BS"], stack["t_BM"], dr,
                               smoothed),
        pose_covariance={"filter": stack["filter_cov"], "lagged": stack["lagged_cov"]}
        | ({"smoothed": stack["smoothed_cov"]} if "smoothed_cov" in stack else {}))
    write_mrclam_estimate(result, out, plot=plot)
    (out / "robots.json").write_text(json.dumps(stats, indent=1, default=str) + "\n")
    return result.metrics


def team_noise_model(directory: str | Path, config, duration: float | None = None):
    """``config`` with the team's fitted noise model given (``noise="given"``): the pilot solve of
    ``swarmcal mrclam`` on the whole team's first ``fit_seconds``, run once by the launcher, so
    that every robot weighs its detections as the in-process team does (a robot alone can fit
    its sigmas only to its own landmark detections, which on dataset 6 gave 2-4x smaller ones); the
    odometry's sigmas are given with them (the fit measures the heading's)."""
    from swarmcal.mrclam.problem import prepare
    from swarmcal.mrclam.reader import read_mrclam
    from swarmcal.mrclam.solve import noise_model

    problem = prepare(read_mrclam(directory, allow_missing_robots=True), config)
    steps = None if duration is None else int(duration / config.subsample + 1e-9) + 1
    model = noise_model(problem, config, steps)
    return dataclasses.replace(config, noise="given", range_bearing_sigma=model.range_bearing.tolist(),
                               odometry_sigma=model.odometry.tolist())
