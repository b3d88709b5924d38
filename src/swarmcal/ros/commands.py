"""The ROS parts of the ``swarmcal`` command: ``convert``, ``solve BAG --topics``, ``swarm BAG
--topics`` and ``--rerun``; :mod:`swarmcal.cli` calls these."""

from __future__ import annotations

import argparse
import importlib.util
import sys
from pathlib import Path

import numpy as np

from swarmcal.ros.topics import TopicsError, read_topics
from swarmcal.ros.write import (Trajectories, estimate_trajectories, planar_trajectories, rosbags_available,
                                write_ros_estimate)


def need_rosbags() -> None:
    """Raise TopicsError when the ``ros`` extra is missing."""
    if not rosbags_available():
        raise TopicsError("reading and writing ROS 2 bags needs rosbags: pip install 'swarmcal[ros]'")


def add_convert_parser(sub) -> None:
    """``swarmcal convert {mrclam,dataset} SRC --out BAG``."""
    from swarmcal.cli import positive_float

    s = sub.add_parser("convert", help="write a MR.CLAM log or a swarmcal dataset as a ROS 2 bag plus TOPICS.toml",
                       description="writes BAG (a rosbag2 directory, MCAP storage) and BAG/TOPICS.toml, the topic "
                                   "map that 'swarmcal solve BAG --topics BAG/TOPICS.toml' reads")
    s.add_argument("kind", choices=["mrclam", "dataset"], help="mrclam: a MRCLAM_DatasetN folder; dataset: a "
                                                              "swarmcal (3D) dataset folder")
    s.add_argument("source", help="the folder to convert")
    s.add_argument("--out", required=True, help="bag directory to create (must not exist)")
    s.add_argument("--step", type=positive_float, default=1.0, help="graph step written into TOPICS.toml, s (default "
                                                          "%(default)s; dataset: also the seconds between its steps)")
    s.add_argument("--storage", choices=["mcap", "sqlite3"], default="mcap", help="rosbag2 storage (default %(default)s)")
    s.add_argument("--sensors", choices=["range_bearing", "range"], default="range_bearing",
                   help="mrclam: each detection as a range-bearing point (TFMessage; default) or its range alone "
                        "(sensor_msgs/Range between the camera's and the target's tags, docs/sensors.md)")
    s.add_argument("--range-sigma", type=positive_float, metavar="M",
                   help="--sensors range: the sigma written for every range topic, m (default: none, fitted from "
                        "the ranges' second differences, which misses the camera's correlated errors: docs/sensors.md)")
    s.add_argument("--clock-offset", action="append", type=robot_value, default=[], metavar="ROBOT=S",
                   help="mrclam: record everything ROBOT records (odometry, detections) on a clock S s ahead of the "
                        "team's (ground truth stays in team time); repeatable (docs/time.md)")
    s.add_argument("--clock-drift", action="append", type=robot_value, default=[], metavar="ROBOT=PPM",
                   help="mrclam: ROBOT's clock also runs PPM parts per million fast from the log's start; repeatable")
    s.set_defaults(func=cmd_convert)


def robot_value(text: str) -> tuple[str, float]:
    """``ROBOT=NUMBER`` -> (robot id, float), for argparse (a bad one exits 2 naming it)."""
    rid, sep, value = text.partition("=")
    try:
        number = float(value)
    except ValueError:
        number = float("nan")
    if not sep or not rid or not np.isfinite(number):
        raise argparse.ArgumentTypeError(f"expected ROBOT=NUMBER (e.g. Robot2=0.4), got {text!r}")
    return rid, number


def cmd_convert(a: argparse.Namespace) -> int:
    need_rosbags()
    out = Path(a.out)
    if out.exists():
        raise TopicsError(f"{out}: exists; the bag writer creates a new directory")
    if a.kind == "mrclam":
        from swarmcal.mrclam.reader import read_mrclam
        from swarmcal.ros.convert import mrclam_to_bag

        from swarmcal.ros.convert import clock_error

        log = read_mrclam(Path(a.source), allow_missing_robots=True)
        for w in log.warnings:
            print(f"swarmcal: note: {w}", file=sys.stderr)
        offsets, drift = dict(a.clock_offset), dict(a.clock_drift)
        problem = clock_error(log, offsets, drift)
        if problem:
            raise TopicsError(f"--clock-offset / --clock-drift: {problem}")
        if a.range_sigma is not None and a.sensors != "range":
            raise TopicsError("--range-sigma: only with --sensors range")
        topics = mrclam_to_bag(log, out, step=a.step, storage=a.storage, sensors=a.sensors, range_sigma=a.range_sigma,
                               clock_offsets=offsets, clock_drift_ppm=drift)
    else:
        if a.sensors != "range_bearing" or a.range_sigma is not None:
            raise TopicsError("--sensors range, --range-sigma: only for 'convert mrclam'; a dataset is written as "
                              "it is")
        if a.clock_offset or a.clock_drift:
            raise TopicsError("--clock-offset / --clock-drift apply to 'convert mrclam'")
        from swarmcal.io import read_dataset
        from swarmcal.ros.convert import dataset_to_bag

        from swarmcal import sensors

        ds = read_dataset(Path(a.source))
        unwritten = [n for n in ds.observations if n != "range" and sensors.get(n).topic is None]
        if unwritten:
            raise TopicsError(f"{a.source}: its {', '.join(unwritten)} observations have no ROS topic in TOPICS.toml; "
                              "a bag can carry range-bearing detections, ranges and the sensors with a topic key "
                              "(docs/sensors.md)")
        topics = dataset_to_bag(ds, out, step=a.step, storage=a.storage)
    print(f"wrote {out} ({len(topics.robots)} robots) and {topics.source}")
    return 0


def add_ros_args(p: argparse.ArgumentParser, topics: bool = True) -> None:
    """``--topics`` (with it, the positional input is a bag) and ``--rerun``."""
    if topics:
        p.add_argument("--topics", metavar="TOML", help="the input is a ROS 2 bag (rosbag2 directory or .mcap) and "
                                                         "this its topic map (docs/ros2.md)")
    p.add_argument("--rerun", metavar="FILE.rrd", help="also write a Rerun recording (needs swarmcal[viz])")


def write_rerun_if_asked(a: argparse.Namespace, traj: Trajectories) -> None:
    """Write ``--rerun FILE`` when given."""
    if getattr(a, "rerun", None):
        if importlib.util.find_spec("rerun") is None:
            raise TopicsError("--rerun needs rerun-sdk: pip install 'swarmcal[viz]'")
        from swarmcal.ros.rerun import write_rerun

        print(f"wrote {write_rerun(a.rerun, traj)}")


def ros_outputs(a: argparse.Namespace, out: Path, est, times: np.ndarray | None = None, groundtruth=None,
                tags=None) -> None:
    """``EST/<id>.tum``, ``EST/estimate.mcap`` (with rosbags) and ``--rerun`` of a 3D estimate (``tags``: the
    dataset's :class:`~swarmcal.io.Tags`, whose antennas become frames)."""
    traj = estimate_trajectories(est, times, groundtruth, tags)
    write_ros_estimate(out, traj)
    write_rerun_if_asked(a, traj)


def load_bag(bag: str, topics_path: str):
    """(TopicMap, BagData) of ``bag`` with the topic map ``topics_path``."""
    need_rosbags()
    from swarmcal.ros.bag import read_bag

    topics = read_topics(topics_path)
    data = read_bag(bag, topics)
    skipped = {reason: n for reason, n in data.ranges.skipped.items() if n}
    if skipped:
        print(f"swarmcal: note: range messages skipped: {skipped}", file=sys.stderr)
    return topics, data


def bag_dataset(topics, data, duration: float | None = None):
    """A read 3D bag (its first ``duration`` s) as (Dataset, step times); 2D raises TopicsError."""
    from swarmcal.ros.bag import dataset_3d

    if topics.dimension != 3:
        raise TopicsError(f"{topics.source}: dimension = 2: run 2D bags with 'swarmcal solve BAG --topics' "
                          "(the MR.CLAM model); 'swarmcal swarm' runs the 3D model")
    ds, times, skipped, notes = dataset_3d(data, topics, duration)
    if any(skipped.values()):
        print(f"swarmcal: note: input left out: { {k: n for k, n in skipped.items() if n} }", file=sys.stderr)
    for note in notes:
        print(f"swarmcal: note: {note}", file=sys.stderr)
    return ds, times


def swarm_input(bag: str, topics_path: str, path: Path, duration: float | None = None):
    """(Dataset, step times, ``path``) of a 3D bag (its first ``duration`` s) for ``swarmcal swarm``: the dataset is written to
    ``path`` for the robot processes without its ground truth (a bag has no true calibration; the
    returned dataset keeps the ground-truth poses for the report)."""
    from dataclasses import replace

    from swarmcal.io import write_dataset

    ds, times = bag_dataset(*load_bag(bag, topics_path), duration)
    write_dataset(replace(ds, groundtruth=None), path)
    return ds, times, path


def solve_bag(a: argparse.Namespace, solve_3d, solver_2d) -> int:
    """``swarmcal solve BAG --topics TOML --out EST``: 2D by the MR.CLAM model with the settings of
    ``solver_2d()`` (the solver options given, as ``swarmcal mrclam``'s; the bag's step, noise and
    start replace theirs; ``--duration S``: the steps of its first S seconds), 3D by
    ``solve_3d(dataset, times, out)`` (the CLI's solve of a dataset)."""
    from swarmcal.cli import _duration_steps
    from swarmcal.progress import progress

    topics, data = load_bag(a.dataset, a.topics)
    out = Path(a.out)
    if topics.dimension == 3:
        return solve_3d(*bag_dataset(topics, data, getattr(a, "duration", None)), out)
    from swarmcal.mrclam.output import write_mrclam_estimate, summary
    from swarmcal.ros.bag import planar_log
    from swarmcal.ros.solve import planar_config, solve_planar

    log = planar_log(data, topics)
    for w in log.warnings:
        print(f"swarmcal: note: {w}", file=sys.stderr)
    if getattr(a, "solver", "gbp") != "gbp":
        raise TopicsError(f"--solver {a.solver}: a 2D bag is solved by GBP (the MR.CLAM model); the "
                          "centralised solvers take 3D bags and datasets")
    config = planar_config(topics, solver_2d())
    result = solve_planar(log, topics, config, progress=lambda it, total, desc: progress(it, total, desc, not a.quiet),
                          steps=_duration_steps(getattr(a, "duration", None), config.subsample))
    paths = write_mrclam_estimate(result, out, plot=importlib.util.find_spec("matplotlib") is not None)
    print(f"{log.name}: {result.stats['steps']} steps in {result.stats['wall_time_s']:.1f} s -> {out}")
    print(summary(result.metrics, result.config.output, [r.id for r in topics.robots]))
    write_rerun_if_asked(a, planar_trajectories(result, names=[r.id for r in topics.robots]))
    for p in paths:
        print(f"wrote {p}")
    return 0


def planar_ros_outputs(result, out: Path, trajectory: str) -> list[Path]:
    """``<id>.tum`` and ``estimate.mcap`` of a planar result (:func:`~swarmcal.mrclam.output.robot_ids`);
    the hook of :func:`~swarmcal.mrclam.write_mrclam_estimate`."""
    from swarmcal.mrclam.output import robot_ids

    return write_ros_estimate(out, planar_trajectories(result, trajectory, robot_ids(result)))
