"""``swarmcal convert mrclam --sensors range``: MR.CLAM's detections as sensor_msgs/Range between the
camera's and the target's tags, read back and solved; on a synthetic MR.CLAM folder with its truth."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from test_mrclam_reader import _row, _write

from swarmcal.cli import main
from swarmcal.mrclam.config import START_SIGMA_LANDMARKS
from swarmcal.sim import planar_uwb_log

rosbags = pytest.importorskip("rosbags", reason="needs the ros extra (rosbags)")

LANDMARKS = np.array([[6.0, 0.0], [-4.0, 5.0], [0.0, -6.0], [4.0, 5.0], [-5.0, -3.0], [7.0, -5.0]])
T0 = 1248444187.0


def _mrclam_folder(path: Path, seed: int = 0) -> int:
    """A MR.CLAM folder of three robots driving arcs (:func:`~swarmcal.sim.planar_uwb_log`'s, from T0),
    each camera (at the base, T_BS = I) detecting every robot and landmark within 8 m every 0.25 s
    (range noise 0.05 m, bearing 0.02 rad; barcode = subject + 100); returns the detections written."""
    log = planar_uwb_log(3, 60.0, 1.0, seed=seed, anchors=LANDMARKS)[0]
    rng = np.random.default_rng(seed)
    path.mkdir()
    subjects = list(log.robots) + list(log.landmarks.subject)
    _write(path, "Barcodes.dat", [_row(f"{s:3d}", f"{s + 100:3d}") for s in subjects])
    _write(path, "Landmark_Groundtruth.dat", [_row(f"{s:3d}", f"{x:.8f}", f"{y:.8f}", "0.001", "0.001")
                                              for s, (x, y) in zip(log.landmarks.subject, log.landmarks.position)])
    frames = np.arange(0.3, 59.5, 0.25)
    where = {k: np.stack([np.interp(frames, r.groundtruth.t, c) for c in (r.groundtruth.x, r.groundtruth.y)], -1)
             for k, r in log.robots.items()}
    points = {**where, **{int(s): np.broadcast_to(p, (len(frames), 2)) for s, p in zip(log.landmarks.subject,
                                                                                     log.landmarks.position)}}
    count = 0
    for k, r in log.robots.items():
        g, od = r.groundtruth, r.odometry
        theta = np.interp(frames, g.t, np.unwrap(g.theta))
        rows = []
        for f, t in enumerate(frames):
            for s in subjects:
                d = points[s][f] - where[k][f]
                if s == k or np.hypot(*d) > 8.0:
                    continue
                bearing = np.angle(np.exp(1j * (np.arctan2(d[1], d[0]) - theta[f])))
                rows.append(_row(f"{T0 + t:.3f}", f"{s + 100:3d}", f"{np.hypot(*d) + rng.normal(0, 0.05):.4f}",
                                 f"{bearing + rng.normal(0, 0.02):.4f}"))
        count += len(rows)
        _write(path, f"Robot{k}_Measurement.dat", rows)
        _write(path, f"Robot{k}_Odometry.dat", [_row(f"{T0 + t:.3f}", f"{v:.5f}", f"{w:.5f}")
                                                for t, v, w in zip(od.t, od.v, od.w)])
        _write(path, f"Robot{k}_Groundtruth.dat", [_row(f"{T0 + t:.3f}", f"{x:.5f}", f"{y:.5f}",
                                                        f"{np.angle(np.exp(1j * a)):.5f}")
                                                   for t, x, y, a in zip(g.t, g.x, g.y, g.theta)])
    return count


def test_range_only_bag_round_trips_into_a_solve_with_ranges(tmp_path):
    from swarmcal.ros.bag import read_bag
    from swarmcal.ros.topics import read_topics

    detections = _mrclam_folder(tmp_path / "dat")
    bag = tmp_path / "bag"
    assert main(["convert", "mrclam", str(tmp_path / "dat"), "--out", str(bag), "--sensors", "range"]) == 0
    topics = read_topics(bag / "TOPICS.toml")
    assert all(r.detections is None and r.start == "groundtruth" for r in topics.robots)
    assert {t.id for t in topics.tags} == {f"Robot{k}_{p}" for k in (1, 2, 3) for p in ("cam", "marker")}
    assert all(t.offset_std is None and not t.position.any() for t in topics.tags)
    assert all(rt.source.endswith("_cam") for rt in topics.ranges)
    assert len({(rt.source, rt.target) for rt in topics.ranges}) == len(topics.ranges)
    data = read_bag(bag, topics)
    assert len(data.ranges.t) == detections and not any(data.ranges.skipped.values())

    est = tmp_path / "est"
    assert main(["solve", str(bag), "--topics", str(bag / "TOPICS.toml"), "--out", str(est), "--quiet"]) == 0
    m = json.loads((est / "metrics.json").read_text())
    assert m["stats"]["ranges"]["used"] == detections
    assert 0.03 < m["stats"]["ranges"]["sigma_m_median"] < 0.08        # the 0.05 m noise, fitted
    assert m["metrics"]["smoothed_T_WB_ate_m"] < 0.3 * m["metrics"]["dead_reckoning_T_WB_ate_m"]
    assert m["metrics"]["smoothed_T_WB_ate_m"] < 0.1

    short = tmp_path / "est30"
    assert main(["solve", str(bag), "--topics", str(bag / "TOPICS.toml"), "--out", str(short), "--quiet",
                 "--duration", "30"]) == 0
    assert json.loads((short / "metrics.json").read_text())["stats"]["steps"] == 31


def test_range_bearing_stays_the_default_and_range_only_starts_without_ground_truth(tmp_path):
    from swarmcal.ros.topics import read_topics

    _mrclam_folder(tmp_path / "dat")
    for f in (tmp_path / "dat").glob("Robot*_Groundtruth.dat"):
        f.unlink()
    assert main(["convert", "mrclam", str(tmp_path / "dat"), "--out", str(tmp_path / "rb")]) == 0
    rb = read_topics(tmp_path / "rb" / "TOPICS.toml")
    assert not rb.tags and not rb.ranges
    assert all(r.detections == f"/{r.id}/detections" and r.start == "landmarks" for r in rb.robots)
    assert main(["convert", "mrclam", str(tmp_path / "dat"), "--out", str(tmp_path / "r"), "--sensors", "range"]) == 0
    robots = read_topics(tmp_path / "r" / "TOPICS.toml").robots
    assert all(r.start_std == pytest.approx(START_SIGMA_LANDMARKS) for r in robots)   # a fit's, not a survey's
    starts = np.array([r.start for r in robots])
    truth = np.array([[k - 1.0, 0.0, 2.0 * k] for k in range(3)])          # planar_uwb_log's first poses
    assert np.abs(starts[:, :2] - truth[:, :2]).max() < 0.2                   # fitted to the landmarks
    assert np.abs(np.angle(np.exp(1j * (starts[:, 2] - truth[:, 2])))).max() < 0.1


def test_start_std_is_only_for_a_pose_start_in_2d():
    from swarmcal.ros.topics import TopicsError, format_topics, parse_topics

    text = 'dimension = 2\nstep = 1.0\n[[robot]]\nid = "R"\nodometry = "/R/odom"\nstart = [0.0, 1.0, 0.5]\n'
    topics = parse_topics(text + "start_std = [0.5, 30.0]\n")
    assert topics.robots[0].start_std == pytest.approx((0.5, np.radians(30.0)))
    assert parse_topics(format_topics(topics)).robots[0].start_std == pytest.approx(topics.robots[0].start_std)
    assert parse_topics(text).robots[0].start_std is None
    with pytest.raises(TopicsError, match=r"robot\[0\]\.start_std"):
        parse_topics(text.replace("[0.0, 1.0, 0.5]", '"landmarks"') + "start_std = [0.5, 30.0]\n[[landmark]]\n"
                     'id = "L"\nposition = [1.0, 2.0]\n')


def test_convert_dataset_refuses_range_only(tmp_path, capsys):
    assert main(["convert", "dataset", str(tmp_path), "--out", str(tmp_path / "bag"), "--sensors", "range"]) == 2
    assert "--sensors range" in capsys.readouterr().err
