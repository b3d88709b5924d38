"""UWB ranging on the ROS side: TOPICS.toml tags and [[range]] topics, sensor_msgs/Range decoded
against rosbags, ranges read from bags (skipped messages counted, unknown types ignored), and the
real TIERS bag through examples/tiers-shortbag/TOPICS.toml."""

from __future__ import annotations

import math
import time
from pathlib import Path

import numpy as np
import pytest

from conftest import SHARED

from swarmcal.ros.topics import RangeTopic, Tag, TopicsError, format_topics, parse_topics, read_topics

ROOT = Path(__file__).resolve().parents[1]

UWB = """dimension = 2
step = 0.5
[[landmark]]
id = "LC0"
position = [1.0, 2.0]
std = 0.5
[[landmark]]
id = "LC1"
position = [4.0, 2.0]
[[robot]]
id = "A"
odometry = "/A/odom"
groundtruth = "/A/mocap"
start = "groundtruth"
[[robot.tag]]
id = "A_uwb"
position = [0.0, 0.0]
std = 0.1
offset_std = 0.2
[[robot]]
id = "B"
odometry = "/B/odom"
detections = "/B/tags"
start = [1.0, 0.0, 0.0]
[[robot.tag]]
id = "B_uwb"
position = [0.1, -0.05]
std = 0.05
[[range]]
topic = "/uwb/A_uwb/B_uwb"
from = "A_uwb"
to = "B_uwb"
[[range]]
topic = "/uwb/A_uwb/LC0"
from = "A_uwb"
to = "LC0"
sigma = 0.1
"""


# --------------------------------------------------------------------------- TOPICS.toml


def test_tags_and_ranges_parse_and_round_trip():
    t = parse_topics(UWB)
    assert [(g.robot, g.id, g.std, g.offset_std) for g in t.tags] == [("A", "A_uwb", 0.1, 0.2),
                                                                      ("B", "B_uwb", 0.05, None)]
    np.testing.assert_array_equal(t.tags[1].position, [0.1, -0.05])
    assert t.ranges == [RangeTopic("/uwb/A_uwb/B_uwb", "A_uwb", "B_uwb", None),
                        RangeTopic("/uwb/A_uwb/LC0", "A_uwb", "LC0", 0.1)]
    assert t.robots[0].detections is None and t.robots[1].detections == "/B/tags"
    np.testing.assert_array_equal(t.landmarks[0].std, [0.5, 0.5])     # a scalar std: every axis
    np.testing.assert_array_equal(t.landmarks[1].std, [0.01, 0.01])   # the survey default
    assert t.topics()["/uwb/A_uwb/LC0"] == ("range[1].topic", "range")
    assert t.topics()["/A/odom"] == ("robot[0].odometry", "odometry")
    again = parse_topics(format_topics(t))
    assert again.ranges == t.ranges and again.topics() == t.topics()
    for a, b in zip(again.tags, t.tags):
        assert (a.robot, a.id, a.std, a.offset_std) == (b.robot, b.id, b.std, b.offset_std)
        np.testing.assert_array_equal(a.position, b.position)
    for a, b in zip(again.landmarks, t.landmarks):
        np.testing.assert_array_equal(a.std, b.std)
    assert isinstance(t.tags[0], Tag)


def test_a_3d_tag_has_three_coordinates():
    text = UWB.replace("dimension = 2", "dimension = 3").replace("[1.0, 2.0]", "[1.0, 2.0, 0.5]").replace(
        "[4.0, 2.0]", "[4.0, 2.0, 0.5]").replace("[1.0, 0.0, 0.0]", "[1.0, 0.0, 0.0, 0.0, 0.0, 0.0, 1.0]")
    with pytest.raises(TopicsError, match=r"robot\[0\]\.tag\[0\]\.position.*3 numbers"):
        parse_topics(text)
    t = parse_topics(text.replace("[0.0, 0.0]", "[0.0, 0.0, 0.2]").replace("[0.1, -0.05]", "[0.1, -0.05, 0.2]"))
    assert t.tags[0].position.shape == (3,)


@pytest.mark.parametrize("edit, words", [
    (('to = "LC0"', 'to = "nobody"'), ["range[1].to", "'nobody' is neither a tag nor a landmark"]),
    (('to = "LC0"', 'to = "B"'), ["range[1].to", "a robot", "[[robot.tag]]"]),
    (('id = "B_uwb"', 'id = "A_uwb"'), ["robot[1].tag[0].id", "'A_uwb' is used twice"]),
    (('id = "B_uwb"', 'id = "LC1"'), ["robot[1].tag[0].id", "'LC1' is used twice"]),
    (('id = "B_uwb"', 'id = "A"'), ["robot[1].tag[0].id", "'A' is used twice"]),
    (('sigma = 0.1', 'sigma = 0.0'), ["range[1].sigma", "> 0"]),
    (('sigma = 0.1', 'sigma = -0.1'), ["range[1].sigma", "> 0"]),
    (('std = 0.05', 'std = 0'), ["robot[1].tag[0].std", "> 0"]),
    (('offset_std = 0.2', 'offset_std = -0.2'), ["robot[0].tag[0].offset_std", "> 0"]),
    (('std = 0.5', 'std = -0.5'), ["landmark[0].std", "> 0"]),
    (('std = 0.5', 'std = [0.5, 0.0]'), ["landmark[0].std[1]", "> 0"]),
    (('from = "A_uwb"\nto = "B_uwb"', 'from = "B_uwb"\nto = "B_uwb"'), ["range[0].to", "also from"]),
    (('from = "A_uwb"\nto = "LC0"', 'from = "LC1"\nto = "LC0"'), ["range[1]:", "between two landmarks"]),
    (('topic = "/uwb/A_uwb/LC0"', 'topic = "/A/odom"'), ["range[1].topic", "already robot[0].odometry"]),
    (('topic = "/uwb/A_uwb/LC0"', 'topic = "/uwb/A_uwb/B_uwb"'), ["range[1].topic", "already range[0].topic"]),
    (('topic = "/uwb/A_uwb/LC0"', 'topic = "uwb range"'), ["range[1].topic", "not a ROS topic name"]),
    (('to = "LC0"\n', ''), ["range[1].to", "missing key"]),
    (('offset_std = 0.2', 'offset_std = 0.2\ncolour = "red"'), ["robot[0].tag[0].colour", "unknown key"]),
    (('sigma = 0.1', 'sigma = 0.1\nvariance = 0.01'), ["range[1].variance", "unknown key"]),
    (('std = 0.1\n', ''), ["robot[0].tag[0].std", "missing key"]),
])
def test_tag_and_range_errors_name_the_key(edit, words):
    assert edit[0] in UWB
    with pytest.raises(TopicsError) as err:
        parse_topics(UWB.replace(*edit, 1), "U.toml")
    msg = str(err.value)
    assert msg.startswith("U.toml: ") and "\n" not in msg
    for w in words:
        assert w in msg, msg


# --------------------------------------------------------------------------- CDR

rosbags = pytest.importorskip("rosbags", reason="needs the ros extra (rosbags)")

from rosbags.typesys import Stores, get_typestore  # noqa: E402

from swarmcal.ros import cdr  # noqa: E402
from swarmcal.ros.write import BagWriter, Messages  # noqa: E402

STORE = get_typestore(Stores.ROS2_HUMBLE)
MSG = Messages()


def _range(t: float, r: float, lo: float = 0.0, hi: float = 0.0, frame: str = "") -> object:
    return STORE.types[cdr.RANGE](header=MSG.header(t, frame), radiation_type=0, field_of_view=0.0, min_range=lo,
                                  max_range=hi, range=r)


def _raw(msg, little: bool = True) -> bytes:
    return bytes(STORE.serialize_cdr(msg, cdr.RANGE, little_endian=little))


@pytest.mark.parametrize("little", [True, False])
def test_decode_ranges_reads_rosbags_messages(little):
    msgs = [_range(1700000000.25 + j, 0.5 * j, 0.1, 9.5, frame) for j, frame in
            enumerate(["", "uwb", "", "n_1/antenna", "uwb"])]
    raws = [_raw(m, little) for m in msgs]
    jazzy = get_typestore(Stores.ROS2_JAZZY)                                # Range has a trailing variance
    raws.append(bytes(jazzy.serialize_cdr(jazzy.types[cdr.RANGE](
        header=msgs[1].header, radiation_type=0, field_of_view=0.0, min_range=0.1, max_range=9.5, range=0.5,
        variance=0.01), cdr.RANGE, little_endian=little)))
    raws += [b"\x00\x01\x00\x00\x01", b"junk", raws[0][:18]]               # short and not CDR
    t, (lo, hi, r), ok = cdr.decode_ranges(raws)
    assert ok.tolist() == [True] * 6 + [False] * 3
    np.testing.assert_allclose(t[:5], 1700000000.25 + np.arange(5), rtol=0, atol=1e-6)
    np.testing.assert_array_equal(r[:5], np.float32(0.5 * np.arange(5)))
    assert (r[5], t[5]) == (r[1], t[1])
    np.testing.assert_array_equal(lo[:6], np.float32(0.1))
    np.testing.assert_array_equal(hi[:6], np.float32(9.5))
    assert np.isnan(r[6:]).all() and np.isnan(t[6:]).all()


@pytest.mark.parametrize("frame", ["", "uwb", "Robot1/sensor"])
def test_encode_range_matches_rosbags_byte_for_byte(frame):
    t, r = 1248272272.841, 3.25
    assert cdr.encode_range(t, frame, r) == _raw(_range(t, r, frame=frame))
    _, (lo, hi, back), ok = cdr.decode_ranges([cdr.encode_range(t, frame, r, min_range=0.1, max_range=9.5)])
    assert ok.all() and (lo[0], hi[0], back[0]) == (np.float32(0.1), np.float32(9.5), r)


def test_decode_ranges_is_vectorised():
    raws = [_raw(_range(1e9 + 0.01 * j, 1.0 + j % 7, frame="uwb")) for j in range(20_000)]
    start = time.perf_counter()
    t, (_, _, r), ok = cdr.decode_ranges(raws)
    assert time.perf_counter() - start < 2.0      # ~0.05 s; one by one it takes ~1 s
    assert ok.all() and r[:7].tolist() == [1, 2, 3, 4, 5, 6, 7]
    np.testing.assert_allclose(np.diff(t), 0.01, atol=1e-6)


# --------------------------------------------------------------------------- bags


def _odometry(bag: BagWriter, topic: str, t: np.ndarray) -> None:
    for s in t:
        pose = (0.1 * (s - 100), 0, 0, 0, 0, 0, 1)
        bag.write_raw(topic, cdr.ODOMETRY, s, cdr.encode_odometry(s, "odom", "base", pose))


def _uwb_bag(path: Path, storage: str = "mcap") -> None:
    """Robots A and B with odometry (B with detections), A's ground truth, the two range topics of
    UWB (written out of stamp order, with one NaN, one inf, one out of [min, max], one undecodable
    payload) and a topic of a type no type store knows, whose definition rosbags cannot parse."""
    t = 100.0 + np.arange(12) * 0.5
    with BagWriter(path, storage=storage) as bag:
        _odometry(bag, "/A/odom", t)
        _odometry(bag, "/B/odom", t)
        bag.write_raw("/B/tags", cdr.TF, 101.0, cdr.encode_tf([(101.0, "B/cam", "A", (1.0, 0.0, 0.0, 0, 0, 0, 1))]))
        for s in t:
            bag.write_raw("/A/mocap", cdr.POSE, s, cdr.encode_pose_stamped(s, "world", (0.1 * (s - 100), 0, 0, 0, 0,
                                                                                       0, 1)))
        ab = [(101.0, 3.0), (100.5, 2.9), (102.0, math.nan), (103.0, math.inf), (104.0, 3.2)]
        for s, r in ab:                                   # min = max = 0: no bounds given
            bag.write_raw("/uwb/A_uwb/B_uwb", cdr.RANGE, 110.0, _raw(_range(s, r, frame="uwb")))
        bag.write_raw("/uwb/A_uwb/B_uwb", cdr.RANGE, 110.0, b"\x00\x01\x00\x00not a range")
        for s, r in [(100.75, 1.5), (101.25, 12.0), (101.5, 0.05), (101.75, 1.4)]:
            bag.write_raw("/uwb/A_uwb/LC0", cdr.RANGE, 110.0, _raw(_range(s, r, 0.1, 10.0, "uwb"), little=False))
        conn = bag.writer.add_connection("/A/color/yolov4_Spatial_detections",
                                         "depthai_ros_msgs/msg/SpatialDetectionArray",
                                         msgdef="this is ~ not a message definition", rihs01="RIHS01_0")
        bag.connections["/A/color/yolov4_Spatial_detections"] = conn
        bag.write_raw("/A/color/yolov4_Spatial_detections", "depthai_ros_msgs/msg/SpatialDetectionArray", 101.0,
                      b"\x00\x01\x00\x00\x07")


@pytest.mark.parametrize("storage", ["mcap", "sqlite3"])
def test_read_bag_returns_the_ranges_and_counts_the_skipped(tmp_path, storage):
    from swarmcal.ros.bag import read_bag

    _uwb_bag(tmp_path / "bag", storage)
    data = read_bag(tmp_path / "bag", parse_topics(UWB))
    rd = data.ranges
    np.testing.assert_allclose(rd.t, [100.5, 100.75, 101.0, 101.75, 104.0])
    assert rd.source.tolist() == ["A_uwb"] * 5
    assert rd.target.tolist() == ["B_uwb", "LC0", "B_uwb", "LC0", "B_uwb"]
    np.testing.assert_allclose(rd.range, [2.9, 1.5, 3.0, 1.4, 3.2], rtol=1e-6)
    np.testing.assert_array_equal(np.isnan(rd.sigma), [True, False, True, False, True])
    assert rd.sigma[1] == 0.1
    assert rd.skipped == {"undecodable": 1, "non-finite": 2, "out of bounds": 2}
    assert set(data.topics) == {"/A/odom", "/B/odom", "/B/tags", "/A/mocap"}     # no range, no unknown type


def test_a_robot_without_detections_reads_into_the_planar_log(tmp_path):
    from swarmcal.ros.bag import planar_log, read_bag

    _uwb_bag(tmp_path / "bag")
    topics = parse_topics(UWB)
    log = planar_log(read_bag(tmp_path / "bag", topics), topics)
    assert len(log.robots[1].measurements.t) == 0 and log.robots[2].measurements.subject.tolist() == [1]
    np.testing.assert_allclose(log.robots[1].odometry.v[:-1], 0.1, atol=1e-12)


@pytest.mark.parametrize("case", ["missing", "wrong type"])
def test_a_bad_range_topic_exits_2_naming_key_and_topic(tmp_path, capsys, case):
    from swarmcal.cli import main

    _uwb_bag(tmp_path / "bag")
    if case == "missing":
        text, words = UWB.replace('"/uwb/A_uwb/LC0"', '"/uwb/A_uwb/LC9"'), ["/uwb/A_uwb/LC9", "range[1].topic",
                                                                           "not in the bag"]
    else:
        text = UWB.replace('groundtruth = "/A/mocap"\nstart = "groundtruth"', 'start = [0.0, 0.0, 0.0]').replace(
            '"/uwb/A_uwb/LC0"', '"/A/mocap"')
        words = ["/A/mocap", "range[1].topic", "geometry_msgs/msg/PoseStamped", "sensor_msgs/msg/Range"]
    (tmp_path / "t.toml").write_text(text)
    code = main(["solve", str(tmp_path / "bag"), "--topics", str(tmp_path / "t.toml"), "--out",
                 str(tmp_path / "est"), "--quiet"])
    err = capsys.readouterr().err
    assert code == 2, err
    assert "Traceback" not in err and err.startswith("swarmcal: error:")
    for w in words:
        assert w in err, err


# --------------------------------------------------------------------------- the TIERS bag

TIERS = SHARED / "data" / "uwb" / "tiers-shortbag"
EXAMPLE = ROOT / "examples" / "tiers-shortbag" / "TOPICS.toml"


def test_the_tiers_example_parses():
    t = read_topics(EXAMPLE)
    assert [(r.id, r.detections) for r in t.robots] == [("turtle01", None), ("turtle03", None)]
    assert [(g.robot, g.id) for g in t.tags] == [("turtle01", "n_7"), ("turtle03", "n_3")]
    assert len(t.ranges) == 13 and all({"n_3", "n_7"} & {r.source, r.target} for r in t.ranges)
    assert sorted(lm.id for lm in t.landmarks) == ["n_1", "n_2", "n_4", "n_5", "n_6", "n_8"]


@pytest.mark.skipif(not TIERS.is_dir(), reason=f"the TIERS bag is not at {TIERS}")
def test_the_tiers_bag_reads_every_range_past_its_unknown_types():
    from swarmcal.ros.bag import read_bag

    topics = read_topics(EXAMPLE)
    data = read_bag(TIERS, topics)   # the bag also has depthai_ros_msgs/msg/SpatialDetectionArray topics
    rd = data.ranges
    assert len(rd.t) == 1887 and rd.skipped == {"undecodable": 0, "non-finite": 0, "out of bounds": 0}
    assert (np.diff(rd.t) >= 0).all() and np.isnan(rd.sigma).all()
    pair = (rd.source == "n_3") & (rd.target == "n_4")
    assert pair.sum() == 252 and 2.6 < rd.range[pair].min() < rd.range[pair].max() < 3.7
    od = data.topics["/cali/turtle01/odom"]
    assert len(od.t) == 338
    assert len(np.unique(od.quaternion, axis=0)) == 1          # its orientation never turns ...
    assert np.sum(od.angular[:-1, 2] * np.diff(od.t)) < -2.0   # ... while its twist turns by -140 deg


def test_a_3d_map_with_ranges_and_no_detections_reads_into_the_dataset(tmp_path):
    from swarmcal.ros.bag import dataset_3d, read_bag

    _uwb_bag(tmp_path / "bag")
    text = (UWB.replace("dimension = 2", "dimension = 3").replace("[1.0, 2.0]", "[1.0, 2.0, 0.5]")
            .replace("[4.0, 2.0]", "[4.0, 2.0, 0.5]").replace("[0.0, 0.0]", "[0.0, 0.0, 0.2]")
            .replace("[0.1, -0.05]", "[0.1, -0.05, 0.2]").replace('detections = "/B/tags"\n', "")
            .replace("[1.0, 0.0, 0.0]", "[1.0, 0.0, 0.0, 0.0, 0.0, 0.0, 1.0]"))
    topics = parse_topics(text)
    data = read_bag(tmp_path / "bag", topics)
    ds, times, skipped, notes = dataset_3d(data, topics)
    assert len(ds.meas_t) == 0 and sum(skipped.values()) == 0 and len(times) == 12
    assert len(data.ranges.t) == 5
    # the five ranges, each the nearest of its pair to a step (none thinned), at the step
    assert ds.tags.ids == ["A_uwb", "B_uwb"] and ds.landmarks.ids == ["LC0", "LC1"]
    np.testing.assert_allclose(ds.tags.offset_sigma, [0.2, 0.0])
    np.testing.assert_allclose(ds.landmarks.sigma, [0.5, 0.01])
    r = ds.observations["range"]
    assert r.t.tolist() == [1, 2, 2, 4, 8] and r.observer.tolist() == [0] * 5
    assert r.target.tolist() == [1, 1, -1, -1, 1] and r.landmark.tolist() == [-1, -1, 0, 0, -1]
    np.testing.assert_allclose(r.z[:, 0], [2.9, 3.0, 1.5, 1.4, 3.2], rtol=1e-6)
    np.testing.assert_allclose(r.sigma[:, 0], 0.1)        # given (LC0), default (A-B: too few to fit)
    assert notes == ["5 ranges kept, of each pair the nearest to each step, at the step: |dt| median 0.000 s, "
                     "max 0.250 s"]


def test_a_3d_range_bag_solves_like_its_dataset(tmp_path):
    """A simulated 3D UWB dataset written as a bag (tags, [[range]] topics at the step times) reads back
    to the same ranges and solves to the same estimate."""
    from swarmcal.cli import main
    from swarmcal.io import read_dataset, read_estimate, write_dataset
    from swarmcal.ros.bag import dataset_3d, read_bag

    ds_dir, bag = tmp_path / "ds", tmp_path / "bag"
    assert main(["simulate", "--out", str(ds_dir), "--robots", "4", "--steps", "6", "--sensors", "range",
                 "--quiet", "--seed", "2"]) == 0
    ds = read_dataset(ds_dir)
    ds.odometry_sigma[:] = ds.odometry_sigma[0, 0]      # one sigma per kind, as TOPICS.toml holds
    write_dataset(ds, ds_dir)
    assert main(["convert", "dataset", str(ds_dir), "--out", str(bag)]) == 0
    topics = read_topics(bag / "TOPICS.toml")
    back, _, skipped, _ = dataset_3d(read_bag(bag, topics), topics)
    want, got = ds.observations["range"], back.observations["range"]
    order = lambda o: np.lexsort((o.target, o.observer, o.t))   # noqa: E731
    for name in ("t", "observer", "target", "landmark", "observer_tag", "target_tag"):
        assert np.array_equal(getattr(got, name)[order(got)], getattr(want, name)[order(want)]), name
    np.testing.assert_allclose(got.z[order(got)], want.z[order(want)], rtol=1e-6)   # float32 ranges
    np.testing.assert_allclose(back.tags.position, ds.tags.position)
    assert not any(skipped.values())
    for d, extra in (("est_ds", []), ("est_bag", ["--topics", str(bag / "TOPICS.toml")])):
        assert main(["solve", str(ds_dir if d == "est_ds" else bag), "--out", str(tmp_path / d), "--quiet"] + extra) == 0
    a, b = (read_estimate(tmp_path / d, ds) for d in ("est_ds", "est_bag"))
    assert np.abs(a.poses[..., :3, 3] - b.poses[..., :3, 3]).max() < 1e-3
    np.testing.assert_allclose(a.T_BS, b.T_BS, atol=1e-9)     # the factory T_BS through /tf_static


def test_odometry_with_one_stamp_is_refused(tmp_path):
    """As /cali/turtle05/odom in the TIERS bag: every header.stamp 0."""
    from swarmcal.ros.bag import read_bag

    with BagWriter(tmp_path / "bag") as bag:
        for k in range(3):
            bag.write_raw("/A/odom", cdr.ODOMETRY, 100.0 + k, cdr.encode_odometry(0.0, "", "", (0, 0, 0, 0, 0, 0, 1)))
    text = 'dimension = 2\nstep = 0.5\n[[robot]]\nid = "A"\nodometry = "/A/odom"\nstart = [0.0, 0.0, 0.0]\n'
    with pytest.raises(TopicsError, match=r"/A/odom \(robot\[0\]\.odometry\) has 3 messages with 1 distinct"):
        read_bag(tmp_path / "bag", parse_topics(text))


def test_odometry_twist_is_read_beside_its_pose(tmp_path):
    from swarmcal.ros.bag import read_bag

    T = np.eye(4)
    Twist, Vector3 = STORE.types["geometry_msgs/msg/Twist"], STORE.types["geometry_msgs/msg/Vector3"]
    with BagWriter(tmp_path / "bag") as bag:
        for k in range(3):
            msg = STORE.types[cdr.ODOMETRY](
                header=MSG.header(100.0 + k, "odom"), child_frame_id="base_link",
                pose=STORE.types["geometry_msgs/msg/PoseWithCovariance"](pose=MSG.pose(T), covariance=np.arange(36.0)),
                twist=STORE.types["geometry_msgs/msg/TwistWithCovariance"](
                    twist=Twist(linear=Vector3(x=0.1 * k, y=0.0, z=0.0), angular=Vector3(x=0.0, y=0.0, z=-0.2)),
                    covariance=np.ones(36)))
            bag.write("/A/odom", cdr.ODOMETRY, 100.0 + k, msg)
    text = 'dimension = 2\nstep = 0.5\n[[robot]]\nid = "A"\nodometry = "/A/odom"\nstart = [0.0, 0.0, 0.0]\n'
    od = read_bag(tmp_path / "bag", parse_topics(text)).topics["/A/odom"]
    np.testing.assert_array_equal(od.linear[:, 0], [0.0, 0.1, 0.2])
    np.testing.assert_array_equal(od.angular[:, 2], -0.2)
    np.testing.assert_array_equal(od.quaternion, [[0, 0, 0, 1]] * 3)
