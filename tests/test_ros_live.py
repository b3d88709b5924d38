"""Live ROS 2 topics on loopback Zenoh (swarmcal.ros.live, swarmcal.ros.play): ``swarmcal play`` of a
small bag received by a Subscriber in the same test (every message, its payload, sequence numbers,
source times, pace and GID; the publishers found in the Graph), for Jazzy and Humble; undecodable
payloads and foreign attachments counted, not raised; an estimate.mcap played whole."""

from __future__ import annotations

import socket
import threading
import time

import numpy as np
import pytest

pytest.importorskip("rosbags", reason="needs the ros extra (rosbags)")
pytest.importorskip("xxhash", reason="needs the ros extra (xxhash)")
pytest.importorskip("zenoh", reason="needs the zenoh extra")

from swarmcal.cli import main  # noqa: E402
from swarmcal.ros import cdr, rmw  # noqa: E402
from swarmcal.ros.live import Graph, Node, Subscriber, open_session  # noqa: E402

pytestmark = pytest.mark.timeout(60)

T0 = 1_700_000_000.0
ODOM_T = T0 + 0.1 * np.arange(21)            # 2 s of odometry at 10 Hz
TOPICS = """dimension = 2
step = 1.0
[[robot]]
id = "alpha"
odometry = "/alpha/odom"
detections = "/alpha/tags"
start = [0.0, 0.0, 0.0]
"""


def _port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


@pytest.fixture(scope="module")
def bag(tmp_path_factory):
    """A bag with /alpha/odom (21 Odometry), /alpha/tags (2 TFMessage), /tf_static (latched) and
    /other (not in TOPICS.toml); its TOPICS.toml beside it."""
    from swarmcal.ros.write import BagWriter

    path = tmp_path_factory.mktemp("live") / "bag"
    with BagWriter(path) as w:
        for t in ODOM_T:
            w.write_raw("/alpha/odom", cdr.ODOMETRY, t,
                        cdr.encode_odometry(t, "odom", "alpha/base", (t - T0, 0.5, 0, 0, 0, 0, 1)))
            w.write_raw("/other", cdr.ODOMETRY, t, cdr.encode_odometry(t, "odom", "x", (0, 0, 0, 0, 0, 0, 1)))
        for t in (T0 + 0.5, T0 + 1.5):
            w.write_raw("/alpha/tags", cdr.TF, t, cdr.encode_tf([(t, "alpha/cam", "L1", (1, 2, 0, 0, 0, 0, 1))]))
        w.write_raw("/tf_static", cdr.TF, T0, cdr.encode_tf([(T0, "alpha/base", "alpha/cam", (0, 0, 0, 0, 0, 0, 1))]),
                    latched=True)
    (path.parent / "TOPICS.toml").write_text(TOPICS)
    return path


def _wait(predicate, timeout: float = 10.0) -> bool:
    deadline = time.monotonic() + timeout
    while not predicate() and time.monotonic() < deadline:
        time.sleep(0.02)
    return predicate()


@pytest.mark.parametrize("distro", ["jazzy", "humble"])
def test_play_reaches_a_subscriber_with_payload_seq_and_source_times(bag, distro, capsys):
    port = _port()
    session = open_session(listen=[f"tcp/127.0.0.1:{port}"])
    odom, tags, static, other, keys = [], [], [], [], []
    try:
        subs = [Subscriber(session, "/alpha/odom", cdr.ODOMETRY, odom.append, distro=distro),
                Subscriber(session, "/alpha/tags", cdr.TF, tags.append, distro=distro),
                Subscriber(session, "/tf_static", cdr.TF, static.append, distro=distro),
                Subscriber(session, "/other", cdr.ODOMETRY, other.append, distro=distro)]
        raw = session.declare_subscriber("0/**", lambda s: keys.append(str(s.key_expr)))
        seen = []
        graph = Graph(session, timeout=0.2, on_change=lambda e, alive: seen.append((e, alive)))
        rate = 4.0
        before = time.time_ns()
        assert main(["play", str(bag), "--topics", str(bag.parent / "TOPICS.toml"), "--rate", str(rate),
                     "--ros-distro", distro, "--connect", f"tcp/127.0.0.1:{port}", "--delay", "0.3"]) == 0
        after = time.time_ns()
        assert _wait(lambda: len(odom) == len(ODOM_T) and len(tags) == 2 and len(static) == 1)
        assert "published 24 messages" in capsys.readouterr().out
        # every /alpha/odom message, in order, with the bag's payload and sequence numbers from 1
        assert [m.seq for m in odom] == list(range(1, len(ODOM_T) + 1))
        np.testing.assert_allclose([m.msg.pose.pose.position.x for m in odom], ODOM_T - T0, atol=1e-12)
        assert [m.msg.header.stamp.sec + m.msg.header.stamp.nanosec * 1e-9 for m in odom] == pytest.approx(ODOM_T)
        assert tags[1].msg.transforms[0].child_frame_id == "L1" and static[0].msg.transforms[0].header.frame_id == \
            "alpha/base"
        assert other == [] and not any("/other/" in k for k in keys)       # not in TOPICS.toml
        # source times: wall time at sending, paced by the record times divided by the rate
        src = np.array([m.source_time_ns for m in odom])
        assert before <= src[0] and src[-1] <= after and (np.diff(src) > 0).all()
        span = (ODOM_T[-1] - ODOM_T[0]) / rate          # 0.5 s: never early, late by scheduling only
        assert span - 0.01 <= (src[-1] - src[0]) * 1e-9 <= span + 0.5
        gaps = np.diff(src) * 1e-9
        # paced message by message, not in one burst (a loaded machine may delay one and catch up after)
        assert np.median(gaps) > 0.1 / rate / 2
        assert all(m.received_ns >= m.source_time_ns for m in odom)
        # the key carries the distro's type hash; the publisher's token and GID are rmw_zenoh's
        hash_ = rmw.type_hash(cdr.ODOMETRY, distro)
        assert rmw.topic_keyexpr("/alpha/odom", cdr.ODOMETRY, hash_) in keys
        # the player's node and publishers came and went; their GID is the one in the attachments
        pubs = [e for e, alive in seen if alive and e.kind == "MP"]
        assert {e.topic for e in pubs} == {"/alpha/odom", "/alpha/tags", "/tf_static"}
        e = next(e for e in pubs if e.topic == "/alpha/odom")
        assert (e.node, e.type_hash, e.msgtype) == ("swarmcal_player", hash_, cdr.ODOMETRY)
        assert e.qos == rmw.QoS()                        # the bag offered it volatile
        assert {m.gid for m in odom} == {e.gid}
        assert next(e for e in pubs if e.topic == "/tf_static").qos.transient_local
        assert _wait(lambda: not graph.entities)
        assert all(s.stats()["undecodable"] == 0 and s.stats()["lost"] == 0 for s in subs)
    finally:
        session.close()


def test_graph_discovers_publishers_and_the_gid_matches_their_tokens():
    port = _port()
    a = open_session(listen=[f"tcp/127.0.0.1:{port}"])
    b = open_session(connect=[f"tcp/127.0.0.1:{port}"])
    try:
        node = Node(b, "talker", namespace="/robot1", distro="humble")
        pub = node.publisher("/robot1/chatter", "std_msgs/msg/String", rmw.QoS(depth=7))
        assert _wait(lambda: list(a.info.peers_zid()))
        graph = Graph(a, timeout=1.0)                           # existing tokens: by a liveliness get
        assert _wait(lambda: len(graph.publishers("/robot1/chatter")) == 1)
        e = graph.publishers("/robot1/chatter")[0]
        assert (e.node, e.namespace, e.msgtype, e.type_hash, e.qos.depth) == (
            "talker", "/robot1", "std_msgs/msg/String", "TypeHashNotSupported", 7)
        assert e.zid == str(b.zid()) and e.gid == pub.gid
        assert [n.node for n in graph.nodes()] == ["talker"]
        got = []
        sub = Subscriber(a, "/robot1/chatter", "std_msgs/msg/String", got.append, distro="jazzy")   # any hash
        time.sleep(0.3)
        store = rmw.type_store("humble")
        pub.publish(store.serialize_cdr(store.types["std_msgs/msg/String"](data="hi"), "std_msgs/msg/String"))
        assert _wait(lambda: got) and got[0].msg.data == "hi" and got[0].gid == e.gid and got[0].seq == 1
        sub.close()
        late = node.publisher("/robot1/odom", cdr.ODOMETRY)     # new tokens: by the liveliness subscriber
        assert _wait(lambda: graph.publishers("/robot1/odom"))
        late.close()
        node.close()                                            # tokens undeclared: gone from the graph
        assert _wait(lambda: not graph.entities)
        assert graph.malformed == 0
        junk = b.liveliness().declare_token("@ros2_lv/0/zid/0/0/XX/%/%/junk")
        assert _wait(lambda: graph.malformed == 1)
        junk.undeclare()
    finally:
        b.close()
        a.close()


def test_undecodable_payloads_and_foreign_attachments_are_counted_not_raised():
    port = _port()
    a = open_session(listen=[f"tcp/127.0.0.1:{port}"])
    b = open_session(connect=[f"tcp/127.0.0.1:{port}"])
    try:
        got, boom = [], threading.Event()

        def callback(m):
            got.append(m)
            if m.msg.pose.pose.position.x == 3.0:
                boom.set()
                raise RuntimeError("the caller's bug")

        sub = Subscriber(a, "/r/odom", cdr.ODOMETRY, callback)
        pub = Node(b, "odd").publisher("/r/odom", cdr.ODOMETRY)
        assert _wait(lambda: list(a.info.peers_zid()))
        time.sleep(0.3)
        good = [cdr.encode_odometry(T0 + k, "odom", "base", (float(k), 0, 0, 0, 0, 0, 1)) for k in range(4)]
        pub.publish(good[0])
        pub.publish(b"\x00\x01\x00\x00\xff")                  # a CDR header and then garbage
        pub.publish(good[1][:-40])                            # truncated
        pub.publish(good[2])
        b.put(pub.keyexpr, good[1])                           # no attachment
        b.put(pub.keyexpr, good[1], attachment=b"\x01\x02")   # not rmw_zenoh's
        pub.sequence += 2                                     # two messages lost
        pub.publish(good[3])                                  # the callback raises on this one
        assert _wait(lambda: boom.is_set() and sub.stats()["received"] == 3)
        assert sub.stats() == {"received": 3, "undecodable": 2, "bad_attachments": 2, "lost": 2,
                               "callback_errors": 1}
        assert isinstance(sub.last_error, RuntimeError)
        assert [m.seq for m in got] == [1, 4, 7]
        assert [m.msg.pose.pose.position.x for m in got] == [0.0, 2.0, 3.0]
    finally:
        b.close()
        a.close()


def test_estimate_plays_whole_without_a_topic_map(tmp_path):
    from swarmcal.io import Estimate
    from swarmcal.lie import SE3
    from swarmcal.ros.play import play
    from swarmcal.ros.write import estimate_trajectories, write_estimate_mcap

    rng = np.random.default_rng(1)
    N, K = 2, 4
    est = Estimate(robots=["a", "b"], poses=SE3.exp(rng.normal(size=(N, K, 6))), T_BS=SE3.exp(rng.normal(size=(N, 6))),
                   t_BM=rng.normal(size=(N, 3)), pose_sigma=np.full((N, K, 6), 0.1))
    mcap = write_estimate_mcap(tmp_path / "estimate.mcap", estimate_trajectories(est, 100.0 + 0.01 * np.arange(K)))
    port = _port()
    a = open_session(listen=[f"tcp/127.0.0.1:{port}"])
    b = open_session(connect=[f"tcp/127.0.0.1:{port}"])
    try:
        tf = []
        sub = Subscriber(a, "/tf", cdr.TF, tf.append)
        graph = Graph(a, timeout=0.2)
        node = Node(b)
        assert _wait(lambda: graph.nodes())
        sent = play(mcap, node)
        assert sent == 1 + K + N * K + N
        assert _wait(lambda: len(tf) == K)
        np.testing.assert_allclose([m.msg.transforms[1].transform.translation.x for m in tf],
                                   SE3.translation(est.poses[1])[:, 0])
        static = graph.publishers("/tf_static")
        assert len(static) == 1 and static[0].qos.transient_local and static[0].qos.keyexpr() == ":1:,1:,:,:,,"
        topics = {"/tf", "/tf_static", "/a/pose", "/b/pose", "/a/path", "/b/path"}
        assert _wait(lambda: {e.topic for e in graph.publishers()} == topics)
        node.close()
        sub.close()
    finally:
        b.close()
        a.close()


def test_play_refuses_bad_input(bag, tmp_path, capsys):
    for argv, words in [(["--rate", "0"], "--rate"), (["--duration", "-1"], "--duration"),
                        (["--topics", str(tmp_path / "none.toml")], "none.toml")]:
        assert main(["play", str(bag), "--connect", "tcp/127.0.0.1:1", *argv]) == 2
        err = capsys.readouterr().err
        assert err.startswith("swarmcal: error:") and words in err and "Traceback" not in err


def test_duration_stops_after_that_much_bag_time(bag):
    from swarmcal.ros.play import play

    port = _port()
    a = open_session(listen=[f"tcp/127.0.0.1:{port}"])
    try:
        sleeps = []
        node = Node(a)
        # /alpha/odom at 0 .. 0.5 s (6 messages), /alpha/tags at 0.5 s, /tf_static at 0 s
        assert play(bag, node, {"/alpha/odom", "/alpha/tags"}, rate=1.0, duration=0.5, sleep=sleeps.append) == 8
        assert len(sleeps) > 0 and max(sleeps) <= 0.5
        node.close()
    finally:
        a.close()
