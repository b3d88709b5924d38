"""Clock offsets (issue 28): the factor's Jacobians, a synthetic team whose clocks disagree (recovered
by GBP from 0, and by the coarse search beyond its reach), the converter's shifted clocks, TOPICS.toml."""

from __future__ import annotations

import numpy as np
import pytest

from test_factors import numerical_jacobians

from swarmcal.lie import SE2, SE3
from swarmcal.mrclam.config import PlanarConfig
from swarmcal.mrclam.reader import GroundTruth, Landmarks, Measurements, MrclamLog, Odometry, RobotLog
from swarmcal.mrclam.solve import solve_mrclam
from swarmcal.sensors.clock import ClockRangeBearing

B = 6


@pytest.mark.parametrize("dim", [2, 3])
def test_clock_range_bearing_jacobians_match_finite_differences(dim: int) -> None:
    rng = np.random.default_rng(dim)
    group = SE2 if dim == 2 else SE3
    factor = ClockRangeBearing(dim)
    T_WS = group.random(rng, (B,))
    t_WM = group.translation(T_WS) + rng.normal(size=(B, dim)) * 2 + 1.0
    d_o, d_g = rng.normal(size=(B, 1)), rng.normal(size=(B, 1))
    z = rng.normal(size=(B, dim)) * 0.1 + np.array([2.0] + [0.1] * (dim - 1))
    meas = ClockRangeBearing.pack(z, rng.normal(size=(B, dim)) * 0.5, rng.normal(size=B))
    values = (T_WS, t_WM, d_o, d_g)
    r, J = factor.linearize(values, meas)
    for Ji, Jn in zip(J, numerical_jacobians(factor, values, meas)):
        np.testing.assert_allclose(Ji, Jn, rtol=1e-5, atol=1e-6)
    # the offsets move the target's marker along v_W: d_g + e is t_WM + v_W e
    e = 0.3
    moved = factor.residual((T_WS, t_WM + meas[:, dim:2 * dim] * e, d_o, d_g), meas)
    np.testing.assert_allclose(factor.residual((T_WS, t_WM, d_o, d_g + e), meas), moved, atol=1e-12)


TRUE_OFFSET = {1: 0.0, 2: 0.4, 3: -0.6}
T0 = 100.0   # the log's start (s; a bag holds no negative times)
LANDMARKS = np.array([[5.0, 0.0], [-4.0, 4.0], [0.0, -5.0], [3.0, 4.0]])


def _team_log(offset: dict[int, float], seed: int = 0, duration: float = 70.0, rate: float = 4.0) -> MrclamLog:
    """Three robots driving arcs at 0.5 m/s about one point, seeing each other and four landmarks by
    range-bearing (0.03 m, 1 deg) at ``rate`` Hz off the steps; robot ``k`` records on its own clock,
    ``offset[k]`` s ahead of the team's (ground truth in team time)."""
    rng = np.random.default_rng(seed)
    dt = 0.02
    t = np.arange(0.0, duration, dt)
    truth = []
    robots = {}
    for k in (1, 2, 3):
        v, w = 0.5, 0.35 * np.sin(0.15 * t + 2 * k)
        theta = 2.1 * k + np.concatenate([[0.0], np.cumsum(w[:-1] * dt)])
        x = np.concatenate([[k - 2.0], (k - 2.0) + np.cumsum(v * np.cos(theta[:-1]) * dt)])
        y = np.concatenate([[0.0], np.cumsum(v * np.sin(theta[:-1]) * dt)])
        truth.append((x, y, np.unwrap(theta)))
        robots[k] = (Odometry(t=T0 + t + offset[k], v=np.full(len(t), v), w=w),
                     GroundTruth(T0 + t, x, y, np.angle(np.exp(1j * theta))))

    def pose(k: int, when: float) -> np.ndarray:
        return np.array([np.interp(when, t, a) for a in truth[k - 1]])

    logs = {}
    for k in (1, 2, 3):
        rows = []
        for when in np.sort(rng.uniform(1.0, duration - 2.0, int(duration * rate))):   # team time
            o = pose(k, when)
            for subject in [j for j in (1, 2, 3) if j != k] + [6 + rng.integers(len(LANDMARKS))]:
                target = pose(subject, when)[:2] if subject <= 3 else LANDMARKS[subject - 6]
                c, s = np.cos(o[2]), np.sin(o[2])
                d = target - o[:2]
                p = np.array([c * d[0] + s * d[1], -s * d[0] + c * d[1]])
                rows.append((T0 + when + offset[k], subject, np.linalg.norm(p) + rng.normal(0, 0.03),
                             np.arctan2(p[1], p[0]) + rng.normal(0, np.deg2rad(1.0))))
        tm, subj, rng_, brg = (np.array(c) for c in zip(*rows))
        odom, gt = robots[k]
        logs[k] = RobotLog(odom, Measurements(t=tm, subject=subj.astype(np.int64), range=rng_, bearing=brg), gt)
    landmarks = Landmarks(np.arange(6, 6 + len(LANDMARKS)), LANDMARKS.copy(), np.full((len(LANDMARKS), 2), 0.01))
    return MrclamLog(name="clocks", barcodes={}, landmarks=landmarks, robots=logs)


def _config(**kw) -> PlanarConfig:
    return PlanarConfig(noise="paper", range_sigma=0.03, bearing_sigma_deg=1.0, **kw)


def test_gbp_recovers_clock_offsets_from_zero_and_the_truth_is_scored_at_them(tmp_path) -> None:
    import json

    from swarmcal.mrclam.output import write_mrclam_estimate

    log = _team_log(TRUE_OFFSET)
    est = solve_mrclam(log, _config(clock_offsets="estimate"))
    truth = np.array([TRUE_OFFSET[k] for k in est.robots])
    np.testing.assert_allclose(est.clock_offset, truth, atol=0.02)
    assert est.clock_offset[0] == 0 and est.clock_offset_sigma[0] == 0 and (est.clock_offset_sigma[1:] > 0).all()
    assert est.clock_offset_history.shape == (len(est.times), 3)
    np.testing.assert_allclose(est.team_times()[1], est.times - est.clock_offset[1])
    off = solve_mrclam(log, _config(clock_offsets="off"))
    same = solve_mrclam(_team_log({1: 0.0, 2: 0.0, 3: 0.0}), _config(clock_offsets="off"))
    ate = {name: r.metrics["smoothed_T_WB_ate_m"] for name, r in (("est", est), ("off", off), ("same", same))}
    assert ate["est"] < 1.2 * ate["same"] and ate["off"] > 2 * ate["est"], ate
    # written in team time: each robot's poses at t_k - d_k, the offsets in calibration.csv and metrics.json
    write_mrclam_estimate(est, tmp_path, plot=False)
    for i in range(3):
        tum = np.loadtxt(tmp_path / f"Robot{i + 1}.tum")
        np.testing.assert_allclose(tum[:, 0], est.times - est.clock_offset[i], atol=1e-9)
    rows = [line.split(",") for line in (tmp_path / "calibration.csv").read_text().split()]
    assert rows[0][-2:] == ["clock_offset_s", "clock_offset_sigma_s"]
    np.testing.assert_allclose([float(r[-2]) for r in rows[1:]], est.clock_offset)
    clock = json.loads((tmp_path / "metrics.json").read_text())["clock_offsets"]
    assert np.shape(clock["per_step_s"]) == (len(est.times), 3) and clock["robots"] == ["Robot1", "Robot2", "Robot3"]
    if (tmp_path / "estimate.mcap").exists():   # with rosbags: /tf stamped per robot in team time
        from rosbags.highlevel import AnyReader

        with AnyReader([tmp_path / "estimate.mcap"]) as reader:
            conns = [c for c in reader.connections if c.topic == "/Robot2/pose"]
            stamps = [reader.deserialize(raw, c.msgtype).header.stamp for c, _, raw in reader.messages(connections=conns)]
        np.testing.assert_allclose([s.sec + 1e-9 * s.nanosec for s in stamps], est.team_times()[1], atol=1e-6)


def test_the_coarse_search_finds_offsets_beyond_the_gradients_reach() -> None:
    from swarmcal.mrclam.problem import prepare
    from swarmcal.mrclam.solve import clock_start

    offset = {1: 0.0, 2: 1.7, 3: -1.9}
    config = _config(clock_offsets="estimate", clock_search=2.5, clock_search_seconds=40.0)
    problem, report = clock_start(prepare(_team_log(offset), config), config)
    np.testing.assert_allclose(problem.clock_offset, [0.0, 1.7, -1.9], atol=0.1)
    est = solve_mrclam(_team_log(offset), config)
    np.testing.assert_allclose(est.clock_offset, [0.0, 1.7, -1.9], atol=0.03)


# --------------------------------------------------------------------------- the converter and TOPICS.toml

def test_topics_clock_offset_std_reads_writes_and_refuses_a_bad_one() -> None:
    pytest.importorskip("rosbags")
    from test_ros import GOOD
    from swarmcal.ros.topics import TopicsError, format_topics, parse_topics

    text = GOOD.replace('start = "groundtruth"', 'start = "groundtruth"\nclock_offset_std = 0.5', 1)
    t = parse_topics(text)
    assert [r.clock_offset_std for r in t.robots] == [0.5, None]
    assert [r.clock_offset_std for r in parse_topics(format_topics(t)).robots] == [0.5, None]
    with pytest.raises(TopicsError, match=r"robot\[0\]\.clock_offset_std"):
        parse_topics(text.replace("clock_offset_std = 0.5", "clock_offset_std = -1"), "T.toml")


def test_convert_puts_a_robots_recordings_on_its_clock(tmp_path, capsys) -> None:
    pytest.importorskip("rosbags")
    from test_ros import DATASET6, _slice_mrclam
    from swarmcal.cli import main
    from swarmcal.ros.bag import read_bag
    from swarmcal.ros.topics import read_topics

    if not DATASET6.is_dir():
        pytest.skip("MR.CLAM data not found")
    _slice_mrclam(DATASET6, tmp_path / "dat", 25.0)
    bags = {}
    for name, extra in (("plain", []), ("shifted", ["--clock-offset", "Robot2=0.4", "--clock-offset", "Robot3=-1.5",
                                                    "--clock-drift", "Robot3=100"])):
        assert main(["convert", "mrclam", str(tmp_path / "dat"), "--out", str(tmp_path / name)] + extra) == 0
        bags[name] = read_bag(tmp_path / name, read_topics(tmp_path / name / "TOPICS.toml"))
    a, b = bags["plain"].topics, bags["shifted"].topics
    t0 = min(a[f"/Robot{k}/cmd_vel"].t[0] for k in range(1, 6))
    for topic in ("cmd_vel", "detections"):
        np.testing.assert_allclose(b[f"/Robot2/{topic}"].t, a[f"/Robot2/{topic}"].t + 0.4, atol=1e-9)
        t = a[f"/Robot3/{topic}"].t
        np.testing.assert_allclose(b[f"/Robot3/{topic}"].t, t - 1.5 + 1e-4 * (t - t0), atol=1e-9)
        np.testing.assert_array_equal(b[f"/Robot1/{topic}"].t, a[f"/Robot1/{topic}"].t)
    for k in (2, 3):   # ground truth stays in team time
        np.testing.assert_array_equal(b[f"/Robot{k}/groundtruth"].t, a[f"/Robot{k}/groundtruth"].t)
    capsys.readouterr()
    for bad, words in (("Robot9=1", ["Robot9", "no such robot"]), ("Robot2=abc", ["--clock-offset", "ROBOT=NUMBER"]),
                       ("Robot2", ["ROBOT=NUMBER"]), ("Robot2=nan", ["ROBOT=NUMBER"])):
        assert main(["convert", "mrclam", str(tmp_path / "dat"), "--out", str(tmp_path / "bad"), "--clock-offset", bad]) == 2
        err = capsys.readouterr().err
        assert all(w in err for w in words), err
        assert not (tmp_path / "bad").exists()
