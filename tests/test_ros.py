"""ROS 2 in and out: the CDR codec against rosbags, TOPICS.toml, 2D and 3D bags through the models,
estimate.mcap read back with rosbags' AnyReader, bad input, the Rerun recording."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest

from swarmcal.ros.topics import TopicsError, format_topics, parse_topics

rosbags = pytest.importorskip("rosbags", reason="needs the ros extra (rosbags)")

from rosbags.highlevel import AnyReader  # noqa: E402
from rosbags.typesys import Stores, get_typestore  # noqa: E402

from swarmcal.cli import main  # noqa: E402
from swarmcal.lie import SE3, SO3  # noqa: E402
from swarmcal.ros import cdr  # noqa: E402
from swarmcal.ros.write import Messages  # noqa: E402

STORE = get_typestore(Stores.ROS2_HUMBLE)
RNG = np.random.default_rng(7)


def _pose():
    q = RNG.normal(size=4)
    return tuple(RNG.normal(size=3)) + tuple(q / np.linalg.norm(q))


# --------------------------------------------------------------------------- CDR codec


@pytest.mark.parametrize("frame", ["", "a", "Robot1/base_link", "r000/odom_"])
def test_cdr_encoders_match_rosbags_byte_for_byte(frame):
    m = Messages()
    t = 1248272272.841 + RNG.random()
    twist = tuple(RNG.normal(size=6))
    ref = m.types["geometry_msgs/msg/TwistStamped"](
        header=m.header(t, frame), twist=m.types["geometry_msgs/msg/Twist"](linear=m.vector3(twist[:3]),
                                                                            angular=m.vector3(twist[3:])))
    assert cdr.encode_twist_stamped(t, frame, twist) == bytes(STORE.serialize_cdr(ref, cdr.TWIST,
                                                                                   little_endian=True))
    pose = _pose()
    T = SE3.from_rotation_translation(SO3.from_quaternion(np.array(pose[3:])), np.array(pose[:3]))
    ref = m.pose_stamped(t, frame, T)
    mine = cdr.encode_pose_stamped(t, frame, tuple(SE3.translation(T)) + tuple(SO3.as_quaternion(SE3.rotation(T))))
    assert mine == bytes(STORE.serialize_cdr(ref, cdr.POSE, little_endian=True))
    odom = STORE.types["nav_msgs/msg/Odometry"](
        header=m.header(t, frame), child_frame_id=frame + "x",
        pose=STORE.types["geometry_msgs/msg/PoseWithCovariance"](pose=m.pose(T), covariance=np.zeros(36)),
        twist=STORE.types["geometry_msgs/msg/TwistWithCovariance"](
            twist=STORE.types["geometry_msgs/msg/Twist"](linear=m.vector3([0, 0, 0]), angular=m.vector3([0, 0, 0])),
            covariance=np.zeros(36)))
    mine = cdr.encode_odometry(t, frame, frame + "x", tuple(SE3.translation(T)) + tuple(SO3.as_quaternion(SE3.rotation(T))))
    assert mine == bytes(STORE.serialize_cdr(odom, cdr.ODOMETRY, little_endian=True))
    tfs = [(t + j, frame, f"child{j}" * j, _pose()) for j in range(3)]
    ref = m.tf([m.transform(s, f, c, SE3.from_rotation_translation(SO3.from_quaternion(np.array(p[3:])),
                                                                   np.array(p[:3]))) for s, f, c, p in tfs])
    ours = cdr.decode(cdr.TF, cdr.encode_tf(tfs))
    theirs = cdr.decode(cdr.TF, STORE.serialize_cdr(ref, cdr.TF, little_endian=True))
    for a, b in zip(ours, theirs):
        assert a[1:3] == b[1:3] and abs(a[0] - b[0]) < 1e-9
        np.testing.assert_allclose(a[3][:3], b[3][:3], atol=1e-12)


@pytest.mark.parametrize("little", [True, False])
def test_cdr_decoders_read_rosbags_messages(little):
    m = Messages()
    t = 1700000000.25
    msgs = [m.pose_stamped(t + j, "map", SE3.exp(RNG.normal(size=6))) for j in range(5)]
    raws = [STORE.serialize_cdr(x, cdr.POSE, little_endian=little) for x in msgs]
    stamps, values = cdr.decode_many(cdr.POSE, raws)
    np.testing.assert_allclose(stamps, t + np.arange(5), rtol=0, atol=1e-9)
    for x, v in zip(msgs, values):
        p, q = x.pose.position, x.pose.orientation
        np.testing.assert_array_equal(v, [p.x, p.y, p.z, q.x, q.y, q.z, q.w])
    # messages of different layouts take the one-by-one path, with the same result
    mixed = raws + [STORE.serialize_cdr(m.pose_stamped(t, "a_longer_frame", SE3.exp(np.ones(6))), cdr.POSE,
                                        little_endian=little)]
    s2, v2 = cdr.decode_many(cdr.POSE, mixed)
    np.testing.assert_array_equal(v2[:5], values)
    assert s2[5] == t
    with pytest.raises(cdr.CdrError):
        cdr.decode(cdr.POSE, bytes(raws[0])[:20])


# --------------------------------------------------------------------------- TOPICS.toml

GOOD = """dimension = 2
step = 0.5
[noise]
range = 0.1
bearing_deg = 2.0
odometry = [0.05, 0.01, 5.0]
[[landmark]]
id = "L1"
position = [1.0, 2.0]
[[robot]]
id = "alpha"
odometry = "/alpha/odom"
detections = "/alpha/tags"
groundtruth = "/alpha/gt"
start = "groundtruth"
[[robot]]
id = "beta"
odometry = "/beta/cmd_vel"
detections = "/beta/tags"
start = [0.5, -1.0, 0.25]
"""


def test_topics_parse_and_format_round_trip():
    t = parse_topics(GOOD)
    assert (t.dimension, t.step) == (2, 0.5)
    assert t.noise.range == 0.1 and math.isclose(t.noise.bearing, math.radians(2.0))
    np.testing.assert_allclose(t.noise.odometry, [0.05, 0.01, math.radians(5.0)])
    assert [r.id for r in t.robots] == ["alpha", "beta"] and t.robots[1].groundtruth is None
    np.testing.assert_array_equal(t.robots[1].start, [0.5, -1.0, 0.25])
    np.testing.assert_array_equal(t.landmarks[0].std, [0.01, 0.01])
    again = parse_topics(format_topics(t))
    assert [(r.id, r.odometry, r.detections, r.groundtruth) for r in again.robots] == [
        (r.id, r.odometry, r.detections, r.groundtruth) for r in t.robots]
    assert again.noise == t.noise and again.step == t.step
    np.testing.assert_array_equal(again.robots[1].start, t.robots[1].start)
    assert again.topics() == t.topics()


@pytest.mark.parametrize("edit, words", [
    (("step = 0.5", "step = = 0.5"), ["malformed TOML", "line 2"]),
    (("dimension = 2", "dimension = 4"), ["dimension", "expected 2 or 3"]),
    (("step = 0.5", "step = -1"), ["step", "> 0"]),
    (('start = [0.5, -1.0, 0.25]', 'start = [0.5, -1.0]'), ["robot[1].start", "3 numbers"]),
    (('start = "groundtruth"', 'start = "wherever"'), ["robot[0].start"]),
    (('detections = "/beta/tags"', 'detections = "/alpha/tags"'), ["robot[1].detections", "already"]),
    (('id = "beta"', 'id = "L1"'), ["'L1' is used twice"]),
    (('range = 0.1', 'range = 0.1\nspeed = 3'), ["noise.speed", "unknown key"]),
    (('odometry = "/beta/cmd_vel"\n', ''), ["robot[1].odometry", "missing key"]),
])
def test_topics_errors_name_the_key_or_line(edit, words):
    with pytest.raises(TopicsError) as err:
        parse_topics(GOOD.replace(*edit), "T.toml")
    for w in words:
        assert w in str(err.value), str(err.value)
    assert str(err.value).startswith("T.toml")


# --------------------------------------------------------------------------- 2D: MR.CLAM through a bag

from conftest import MRCLAM  # noqa: E402

DATASET6 = MRCLAM / "MRCLAM_Dataset6"
needs_mrclam = pytest.mark.skipif(not DATASET6.is_dir(), reason=f"MR.CLAM data not found at {MRCLAM}")
SLICE_S = 25.0
NOISE = "\n[noise]\nrange = 0.15\nbearing_deg = 2.0\n"


def _slice_mrclam(src: Path, dst: Path, seconds: float) -> None:
    """Copy a MR.CLAM folder keeping the lines up to ``seconds`` after the latest odometry start."""
    import gzip

    dst.mkdir()
    texts = {f.name.removesuffix(".gz"): (gzip.open(f, "rt") if f.suffix == ".gz" else open(f)).read()
             for f in sorted(src.glob("*.dat*"))}

    def rows(text):
        return [ln for ln in text.splitlines() if ln.strip() and not ln.startswith("#")]

    cut = max(float(rows(t)[0].split()[0]) for n, t in texts.items() if "Odometry" in n) + seconds
    for name, text in texts.items():
        timed = any(k in name for k in ("Odometry", "Measurement", "Groundtruth"))
        keep = [ln for ln in text.splitlines()
                if not timed or ln.startswith("#") or not ln.strip() or float(ln.split()[0]) <= cut]
        (dst / name).write_text("\n".join(keep) + "\n")


@pytest.fixture(scope="module")
def mrclam_bag(tmp_path_factory):
    """A 25 s slice of dataset 6 as .dat files, as a bag, and both solved with the same noise."""
    if not DATASET6.is_dir():
        pytest.skip(f"MR.CLAM data not found at {MRCLAM}")
    root = tmp_path_factory.mktemp("mrclam_bag")
    _slice_mrclam(DATASET6, root / "dat", SLICE_S)
    assert main(["convert", "mrclam", str(root / "dat"), "--out", str(root / "bag")]) == 0
    text = (root / "bag" / "TOPICS.toml").read_text()
    head, rest = text.split("\n", 2)[:2], text.split("\n", 2)[2]
    (root / "topics.toml").write_text("\n".join(head) + NOISE + rest)
    # the .dat files share one clock (swarmcal mrclam's default); a bag's offsets are estimated by default
    assert main(["solve", str(root / "bag"), "--topics", str(root / "topics.toml"), "--out", str(root / "est_bag"),
                 "--quiet", "--rerun", str(root / "run.rrd"), "--clock-offsets", "off"]) == 0
    assert main(["mrclam", str(root / "dat"), "--out", str(root / "est_dat"), "--noise", "paper", "--range-sigma",
                 "0.15", "--bearing-sigma-deg", "2", "--quiet", "--no-plot"]) == 0
    return root


@needs_mrclam
def test_bag_and_mrclam_files_give_the_same_result(mrclam_bag):
    import json

    bag, dat = (json.loads((mrclam_bag / d / "metrics.json").read_text()) for d in ("est_bag", "est_dat"))
    assert bag["metrics"]["T_WB_ate_m"] > 0 and bag["stats"]["steps"] == dat["stats"]["steps"] >= int(SLICE_S) - 1
    for key in ("T_WB_ate_m", "lagged_T_WB_ate_m", "T_WB_are_deg"):
        assert bag["metrics"][key] == pytest.approx(dat["metrics"][key], rel=1e-6), key
    np.testing.assert_allclose(bag["range_bearing_sigma"], dat["range_bearing_sigma"])
    for k in range(1, 6):
        a, b = (np.loadtxt(mrclam_bag / d / f"Robot{k}.tum") for d in ("est_bag", "est_dat"))
        np.testing.assert_allclose(a, b, rtol=0, atol=1e-8)


@needs_mrclam
def test_estimate_mcap_reads_back_with_anyreader(mrclam_bag):
    est = mrclam_bag / "est_bag"
    tum = {k: np.loadtxt(est / f"Robot{k}.tum") for k in range(1, 6)}
    rows = [line.split(",") for line in (est / "calibration.csv").read_text().splitlines()[1:]]
    calib = {rid: np.array(values, dtype=float) for rid, *values in rows}   # by robot id
    counts, tf_per_step, covs, paths, static = {}, [], [], {}, []
    with AnyReader([est / "estimate.mcap"]) as reader:
        for conn, stamp, raw in reader.messages():
            msg = reader.deserialize(raw, conn.msgtype)   # every message decodes
            counts[conn.topic] = counts.get(conn.topic, 0) + 1
            if conn.topic == "/tf":
                tf_per_step.append(sorted(t.child_frame_id for t in msg.transforms))
                for t in msg.transforms:
                    k = int(t.child_frame_id[5])
                    s = t.header.stamp.sec + t.header.stamp.nanosec * 1e-9
                    row = tum[k][np.argmin(np.abs(tum[k][:, 0] - s))]
                    assert abs(row[0] - s) < 1e-6 and t.header.frame_id == "map"
                    np.testing.assert_allclose([t.transform.translation.x, t.transform.translation.y], row[1:3],
                                               atol=1e-9)
            elif conn.topic == "/tf_static":
                static += msg.transforms
            elif conn.topic.endswith("/pose"):
                assert conn.msgtype == "geometry_msgs/msg/PoseWithCovarianceStamped"
                covs.append(msg.pose.covariance.reshape(6, 6))
            elif conn.topic.endswith("/path"):
                paths[conn.topic] = msg
    K = len(tum[1])
    assert len(tf_per_step) == K and all(s == [f"Robot{k}/base_link" for k in range(1, 6)] for s in tf_per_step)
    assert all(counts[f"/Robot{k}/pose"] == K for k in range(1, 6)) and len(covs) == 5 * K
    C = np.array(covs)
    np.testing.assert_allclose(C, np.swapaxes(C, 1, 2), atol=1e-15)
    assert np.linalg.eigvalsh(C).min() >= -1e-12
    assert np.all(C[:, 2, :] == 0) and np.all(C[:, 3:5, :] == 0)        # 2D: no z, roll, pitch
    assert (np.diagonal(C, axis1=1, axis2=2)[:, [0, 1, 5]] > 0).all()
    for k in range(1, 6):
        p = paths[f"/Robot{k}/path"]
        np.testing.assert_allclose([[q.pose.position.x, q.pose.position.y] for q in p.poses], tum[k][:, 1:3],
                                   atol=1e-9)
    sensors = {t.child_frame_id: t for t in static}
    assert len(static) == 10
    assert sorted(calib) == [f"Robot{k}" for k in range(1, 6)]
    for rid, row in calib.items():
        s, mk = sensors[f"{rid}/sensor"], sensors[f"{rid}/marker"]
        assert s.header.frame_id == f"{rid}/base_link"
        np.testing.assert_allclose([s.transform.translation.x, s.transform.translation.y,
                                    2 * math.atan2(s.transform.rotation.z, s.transform.rotation.w)], row[0:3],
                                   atol=1e-9)
        np.testing.assert_allclose([mk.transform.translation.x, mk.transform.translation.y], row[3:5], atol=1e-12)


@needs_mrclam
def test_rerun_recording_reads_back(mrclam_bag):
    pytest.importorskip("rerun", reason="needs the viz extra (rerun-sdk)")
    from rerun.chunk import RrdReader

    store = RrdReader(mrclam_bag / "run.rrd").stream().collect()
    tables = {}
    for chunk in store.stream():
        batch = chunk.to_record_batch()
        tables.setdefault(chunk.entity_path, []).append(batch)
    tum = np.loadtxt(mrclam_bag / "est_bag" / "Robot3.tum")
    final = tables["/world/Robot3/final"][0]
    strip = np.array(final.column("LineStrips3D:strips")[0].as_py()[0])
    np.testing.assert_allclose(strip[:, :2], tum[:, 1:3], atol=1e-5)    # float32 in the recording
    steps = sum(b.num_rows for b in tables["/world/Robot3/base_link"] if "step" in b.schema.names)
    assert steps == len(tum)
    ell = [b for b in tables["/world/Robot3/covariance"]]
    half = np.concatenate([np.array(b.column("Ellipsoids3D:half_sizes").to_pylist(), dtype=float).reshape(-1, 3)
                           for b in ell])
    half = np.sort(half, axis=1)                         # 2D: flat ellipsoids, one zero axis (z)
    assert len(half) == len(tum) and (half[:, 1:] > 0).all() and np.allclose(half[:, 0], 0, atol=1e-6)
    assert "/world/landmarks" in tables and "/world/Robot3/groundtruth" in tables
    assert "/world/Robot3/online" in tables and "/world/Robot3/base_link/sensor" in tables


@needs_mrclam
def test_rerun_opens_the_estimate_mcap(mrclam_bag):
    """``rerun EST/estimate.mcap``: Rerun's MCAP loader turns /tf into one transform per robot and step."""
    pytest.importorskip("rerun", reason="needs the viz extra (rerun-sdk)")
    from rerun.chunk import McapReader

    rows = {}
    for chunk in McapReader(mrclam_bag / "est_bag" / "estimate.mcap").stream().collect().stream():
        if not chunk.is_static:
            rows[chunk.entity_path] = rows.get(chunk.entity_path, 0) + chunk.num_rows
    K = len(np.loadtxt(mrclam_bag / "est_bag" / "Robot1.tum"))
    assert rows["/tf"] == 5 * K and rows["/tf_static"] == 10 and rows["/Robot1/pose"] == K


@needs_mrclam
@pytest.mark.parametrize("case", ["missing topic", "wrong type", "malformed", "truncated"])
def test_bad_bag_input_exits_2_with_a_message(mrclam_bag, tmp_path, capsys, case):
    topics = (mrclam_bag / "topics.toml").read_text()
    bag = mrclam_bag / "bag"
    if case == "missing topic":
        topics = topics.replace('"/Robot2/detections"', '"/Robot2/tags"')
        words = ["/Robot2/tags", "not in the bag"]
    elif case == "wrong type":
        topics = topics.replace('odometry = "/Robot3/cmd_vel"', 'odometry = "/Robot3/groundtruth"', 1)
        topics = topics.replace('groundtruth = "/Robot3/groundtruth"', 'groundtruth = "/Robot3/cmd_vel"', 1)
        words = ["/Robot3/groundtruth", "geometry_msgs/msg/PoseStamped", "expected"]
    elif case == "malformed":
        topics = topics.replace("step = 1.0", "step = = 1.0")
        words = ["malformed TOML", "line 2"]
    else:
        (mcap,) = bag.glob("*.mcap")
        data = mcap.read_bytes()
        bag = tmp_path / "cut.mcap"
        bag.write_bytes(data[: len(data) // 2])
        words = ["cut.mcap", "cannot read the bag"]
    (tmp_path / "t.toml").write_text(topics)
    code = main(["solve", str(bag), "--topics", str(tmp_path / "t.toml"), "--out", str(tmp_path / "est"), "--quiet"])
    err = capsys.readouterr().err
    assert code == 2, err
    assert "Traceback" not in err and err.startswith("swarmcal: error:")
    for w in words:
        assert w in err, err


# --------------------------------------------------------------------------- 2D: synthetic bag


def test_unicycle_commands_reproduce_odometry_poses():
    from swarmcal.mrclam.reader import integrate_odometry
    from swarmcal.ros.bag import unicycle_commands

    t = np.cumsum(RNG.uniform(0.05, 0.2, 40))
    v, w = RNG.uniform(0, 0.3, 40), RNG.uniform(-1, 1, 40)
    rel = integrate_odometry(t, v, w, t)                  # an exact unicycle's reported poses
    pose = np.zeros((40, 3))
    for k in range(1, 40):
        c, s = math.cos(pose[k - 1, 2]), math.sin(pose[k - 1, 2])
        pose[k] = pose[k - 1] + [c * rel[k - 1, 0] - s * rel[k - 1, 1], s * rel[k - 1, 0] + c * rel[k - 1, 1],
                                 rel[k - 1, 2]]
    cmd = unicycle_commands(t, pose[:, :2], pose[:, 2])
    np.testing.assert_allclose(cmd.v[:-1], v[:-1], atol=1e-12)
    np.testing.assert_allclose(cmd.w[:-1], w[:-1], atol=1e-12)
    edges = np.linspace(t[0], t[-1], 7)
    np.testing.assert_allclose(integrate_odometry(cmd.t, cmd.v, cmd.w, edges), integrate_odometry(t, v, w, edges),
                               atol=1e-12)


def _synthetic_2d_bag(path: Path) -> None:
    """Two robots driving along x at 0.1 m/s for 5.5 s (nav_msgs/Odometry every 0.5 s), each seeing
    landmark L1, an unknown frame and the other robot at t = 101 s."""
    from swarmcal.ros.write import BagWriter

    t = 100.0 + np.arange(12) * 0.5
    with BagWriter(path) as bag:
        for rid in ("alpha", "beta"):
            for s in t:
                bag.write_raw(f"/{rid}/odom", cdr.ODOMETRY, s,
                              cdr.encode_odometry(s, "odom", "base", (0.1 * (s - 100), 0, 0, 0, 0, 0, 1)))
            bag.write_raw(f"/{rid}/tags", cdr.TF, 101.0, cdr.encode_tf(
                [(101.0, f"{rid}/cam", "L1", (2.0, 1.0, 0.3, 0, 0, 0, 1)),
                 (101.0, f"{rid}/cam", "somebody", (1.0, 0.0, 0.0, 0, 0, 0, 1)),
                 (101.0, f"{rid}/cam", "beta" if rid == "alpha" else "alpha", (1.0, 1.0, 0.0, 0, 0, 0, 1))]))


SYNTHETIC = GOOD.replace('groundtruth = "/alpha/gt"\nstart = "groundtruth"', 'start = [0.0, 0.0, 0.0]').replace(
    '"/beta/cmd_vel"', '"/beta/odom"')


def test_unknown_detection_frames_are_skipped_and_counted(tmp_path):
    from swarmcal.ros.bag import planar_log, read_bag

    _synthetic_2d_bag(tmp_path / "bag")
    topics = parse_topics(SYNTHETIC)
    log = planar_log(read_bag(tmp_path / "bag", topics), topics)
    assert sorted(log.robots) == [1, 2] and log.landmarks.subject.tolist() == [6]
    assert sum(log.skipped_barcodes.values()) == 2 and "somebody" in log.warnings[0]
    m = log.robots[1].measurements
    assert m.subject.tolist() == [6, 2]
    np.testing.assert_allclose(m.range, [math.hypot(2, 1), math.sqrt(2)])       # the xy-plane
    np.testing.assert_allclose(m.bearing, [math.atan2(1, 2), math.pi / 4])
    np.testing.assert_allclose(log.robots[1].odometry.v[:-1], 0.1, atol=1e-12)  # x = 0.1 m/s * t


def test_explicit_starts_and_odometry_sigma_reach_the_planar_solve(tmp_path):
    from swarmcal.ros.bag import planar_log, read_bag
    from swarmcal.ros.solve import planar_config, solve_planar

    _synthetic_2d_bag(tmp_path / "bag")
    topics = parse_topics(SYNTHETIC)
    config = planar_config(topics)
    assert (config.subsample, config.noise, config.range_sigma, config.start) == (0.5, "paper", 0.1, "auto")
    result = solve_planar(planar_log(read_bag(tmp_path / "bag", topics), topics), topics, config)
    assert result.stats["start_source"] == ["topics", "topics"] and result.stats["robot_ids"] == ["alpha", "beta"]
    np.testing.assert_allclose(result.noise.odometry, [0.05, 0.01, math.radians(5.0)])
    np.testing.assert_allclose(result.poses[:, 0], [[0, 0, 0], [0.5, -1.0, 0.25]], atol=0.05)
    assert len(result.times) == 12 and np.isfinite(result.poses).all()


def test_2d_bag_solve_takes_the_solver_options(tmp_path, capsys):
    import json

    _synthetic_2d_bag(tmp_path / "bag")
    (tmp_path / "TOPICS.toml").write_text(SYNTHETIC)
    out = tmp_path / "est"
    argv = ["solve", str(tmp_path / "bag"), "--topics", str(tmp_path / "TOPICS.toml"), "--out", str(out), "--quiet"]
    assert main(argv + ["--iters-per-step", "4", "--max-iters-per-step", "0", "--robust", "huber", "--window", "4",
                        "--output", "lagged", "--final-iters", "0", "--seed", "3"]) == 0
    doc = json.loads((out / "metrics.json").read_text())
    s = doc["settings"]
    assert (s["iters_per_step"], s["robust"], s["window"], s["output"], s["final_iters"], s["seed"]) == (
        4, "huber", 4, "lagged", 0, 3)
    assert (s["subsample"], s["noise"]) == (0.5, "paper")   # the bag's own settings stay
    assert doc["trajectory"] == "lagged" and doc["stats"]["iterations"] == 4 * 12
    calibration = (out / "calibration.csv").read_text().splitlines()
    assert [row.split(",")[0] for row in calibration[1:]] == ["alpha", "beta"]   # the ids, as the TUM files
    assert (out / "alpha.tum").exists() and not (out / "Robot1.tum").exists()
    capsys.readouterr()
    assert main(argv + ["--solver", "lm"]) == 2 and "--solver lm" in capsys.readouterr().err


# --------------------------------------------------------------------------- 3D


@pytest.fixture(scope="module")
def sim_bag(tmp_path_factory):
    from swarmcal.sim import SimConfig, simulate
    from swarmcal.ros.convert import dataset_to_bag

    ds = simulate(SimConfig(robots=4, steps=5, seed=3))
    ds.odometry_sigma[:] = [0.02, math.radians(1.5)]       # one sigma per kind, as TOPICS.toml holds
    ds.prior_sigma[:] = [0.01, math.radians(1.0)]
    ds.bs_sigma[:] = [0.05, math.radians(5.0)]
    ds.bm_sigma[:] = 0.05
    root = tmp_path_factory.mktemp("sim_bag")
    dataset_to_bag(ds, root / "bag", step=0.5, t0=1000.0)
    return ds, root


@pytest.mark.parametrize("storage", ["mcap", "sqlite3", "single .mcap file"])
def test_3d_bag_reads_back_as_the_dataset(sim_bag, tmp_path, storage):
    from swarmcal.ros.bag import dataset_3d, read_bag
    from swarmcal.ros.convert import dataset_to_bag
    from swarmcal.ros.topics import read_topics

    ds, root = sim_bag
    bag = root / "bag"
    if storage == "sqlite3":
        bag = tmp_path / "bag"
        dataset_to_bag(ds, bag, step=0.5, t0=1000.0, storage="sqlite3")
        assert list(bag.glob("*.db3")) and not list(bag.glob("*.mcap"))
    topics = read_topics(bag / "TOPICS.toml")
    if storage == "single .mcap file":
        (bag,) = bag.glob("*.mcap")
    back, times, skipped, _ = dataset_3d(read_bag(bag, topics), topics)
    np.testing.assert_allclose(times, 1000.0 + 0.5 * np.arange(ds.steps + 1))
    assert back.robots == ds.robots and back.steps == ds.steps and not any(skipped.values())
    for name in ("prior", "T_BS", "t_BM", "odometry", "odometry_sigma", "meas_z", "meas_sigma", "prior_sigma",
                 "bs_sigma", "bm_sigma"):
        np.testing.assert_allclose(getattr(back, name), getattr(ds, name), atol=1e-9, err_msg=name)
    for name in ("meas_t", "meas_observer", "meas_target"):
        np.testing.assert_array_equal(getattr(back, name), getattr(ds, name))
    np.testing.assert_allclose(back.groundtruth.poses, ds.groundtruth.poses, atol=1e-9)


def test_duration_cuts_a_3d_bag(sim_bag, tmp_path):
    """``--duration S`` on a 3D bag: the steps of its first S seconds (2 s at 0.5 s: steps 0-4)."""
    from swarmcal.ros.bag import dataset_3d, read_bag
    from swarmcal.ros.topics import read_topics

    ds, root = sim_bag
    topics = read_topics(root / "bag" / "TOPICS.toml")
    cut, times, _, _ = dataset_3d(read_bag(root / "bag", topics), topics, duration=2.0)
    assert cut.steps == 4 and len(times) == 5 and cut.odometry.shape[1] == 4
    assert cut.meas_t.max(initial=0) <= 4
    np.testing.assert_allclose(cut.odometry, ds.odometry[:, :4], atol=1e-9)
    assert main(["solve", str(root / "bag"), "--topics", str(root / "bag" / "TOPICS.toml"), "--out",
                 str(tmp_path / "est"), "--quiet", "--duration", "2"]) == 0
    assert len(np.loadtxt(tmp_path / "est" / f"{ds.robots[0]}.tum")) == 5


def test_3d_bag_solves_like_the_dataset(sim_bag, tmp_path):
    from swarmcal.io import read_estimate, write_dataset

    ds, root = sim_bag
    write_dataset(ds, tmp_path / "ds")
    assert main(["solve", str(tmp_path / "ds"), "--out", str(tmp_path / "est_ds"), "--quiet",
                 "--iters-per-step", "5"]) == 0
    assert main(["solve", str(root / "bag"), "--topics", str(root / "bag" / "TOPICS.toml"), "--out",
                 str(tmp_path / "est_bag"), "--quiet", "--iters-per-step", "5"]) == 0
    a, b = (read_estimate(tmp_path / d, ds) for d in ("est_ds", "est_bag"))
    np.testing.assert_allclose(b.poses, a.poses, atol=1e-6)
    np.testing.assert_allclose(b.T_BS, a.T_BS, atol=1e-6)
    assert np.abs(a.poses - ds.initial_guess().poses).max() > 1e-3          # the solve moved the poses
    tum = np.loadtxt(tmp_path / "est_bag" / f"{ds.robots[2]}.tum")
    np.testing.assert_allclose(tum[:, 0], 1000.0 + 0.5 * np.arange(ds.steps + 1))
    np.testing.assert_allclose(tum[:, 1:4], SE3.translation(b.poses[2]), atol=1e-12)
    with AnyReader([tmp_path / "est_bag" / "estimate.mcap"]) as reader:
        tf = [reader.deserialize(r, c.msgtype) for c, _, r in reader.messages() if c.topic == "/tf"]
        cov = np.array([reader.deserialize(r, c.msgtype).pose.covariance.reshape(6, 6)
                        for c, _, r in reader.messages() if c.topic.endswith("/pose")])
    assert len(tf) == ds.steps + 1 and all(len(m.transforms) == len(ds.robots) for m in tf)
    np.testing.assert_allclose(cov, np.swapaxes(cov, 1, 2), atol=1e-15)
    assert np.linalg.eigvalsh(cov).min() > 0
    # the dataset's estimate has it too, stamped with the step index
    assert (tmp_path / "est_ds" / "estimate.mcap").is_file()


def test_3d_start_landmarks_is_refused(sim_bag, tmp_path, capsys):
    ds, root = sim_bag
    text = (root / "bag" / "TOPICS.toml").read_text()
    start = text.index("start = [")
    text = text[:start] + 'start = "landmarks"' + text[text.index("\n", start):]
    text = text.replace("step = 0.5", 'step = 0.5\n[[landmark]]\nid = "L"\nposition = [0.0, 0.0, 0.0]', 1)
    (tmp_path / "t.toml").write_text(text)
    code = main(["solve", str(root / "bag"), "--topics", str(tmp_path / "t.toml"), "--out", str(tmp_path / "e"),
                 "--quiet"])
    err = capsys.readouterr().err
    assert code == 2 and "2D only" in err, err


def test_convert_refuses_an_existing_output(tmp_path, capsys):
    (tmp_path / "bag").mkdir()
    assert main(["convert", "dataset", str(tmp_path), "--out", str(tmp_path / "bag")]) == 2
    assert "exists" in capsys.readouterr().err


def test_se3_covariance_in_ros_order():
    from swarmcal.ros.write import se3_covariance_ros

    rng = np.random.default_rng(4)
    A = rng.normal(size=(6, 6))
    cov = A @ A.T
    T = SE3.exp(rng.normal(size=6))
    C = se3_covariance_ros(T, cov)
    R = SE3.rotation(T)
    np.testing.assert_allclose(C[:3, :3], cov[:3, :3])                 # translation already in the world frame
    np.testing.assert_allclose(C[3:, 3:], R @ cov[3:, 3:] @ R.T)       # body rotation tangent -> world axes
    np.testing.assert_allclose(C[:3, 3:], cov[:3, 3:] @ R.T)
    np.testing.assert_allclose(np.linalg.eigvalsh(C), np.linalg.eigvalsh(cov))


def test_planar_covariance_in_ros_order():
    from swarmcal.ros.write import planar_covariance_ros

    cov = np.array([[0.04, 0.01, 0.002], [0.01, 0.09, 0.003], [0.002, 0.003, 0.01]])
    pose = np.array([1.0, 2.0, math.pi / 2])
    C = planar_covariance_ros(pose, cov)
    # body x is world y at a heading of 90 deg: the body-x variance lands on world y
    assert C[1, 1] == pytest.approx(0.04) and C[0, 0] == pytest.approx(0.09)
    assert C[5, 5] == pytest.approx(0.01) and C[0, 1] == pytest.approx(-0.01)
    assert not C[2].any() and not C[3].any() and not C[4].any()

