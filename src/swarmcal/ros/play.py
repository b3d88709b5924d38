"""``swarmcal play BAG``: a bag's topics published live on the rmw_zenoh wire, with the bag's
timing, as ``ros2 bag play`` does: one publisher (and its liveliness token) per topic, all
announced before the first message, then the messages in record-time order, the record-time gaps
divided by ``--rate``, stopping after ``--duration`` seconds of bag time. ``--topics TOPICS.toml`` plays the topics it names (and ``/tf_static``);
without it, every topic (e.g. an ``EST/estimate.mcap``). The source time of each message is the
wall time it is sent, as rmw_zenoh stamps it; the CDR bytes are the bag's, unchanged.
"""

from __future__ import annotations

import argparse
import os
import sys
import time
from collections.abc import Callable, Collection
from pathlib import Path

from swarmcal.ros.live import DEFAULT_ROUTER, Node, Publisher, open_session, wait_connected
from swarmcal.ros.rmw import BEST_EFFORT, DEFAULT_DISTRO, DISTROS, TRANSIENT_LOCAL, QoS, type_store
from swarmcal.ros.topics import TopicsError, read_topics


def _qos(conn) -> QoS:
    """The QoS a bag offered for a connection (rosbags' ``offered_qos_profiles``): durability,
    reliability and, for a transient-local topic, its depth; ``/tf_static`` is transient-local."""
    profiles = list(getattr(getattr(conn, "ext", None), "offered_qos_profiles", None) or [])
    names = {getattr(getattr(p, attr, None), "name", None) for p in profiles for attr in ("durability", "reliability")}
    latched = "TRANSIENT_LOCAL" in names or conn.topic == "/tf_static"
    depth = max([int(getattr(p, "depth", 1) or 1) for p in profiles] or [1])
    d = QoS()
    return QoS(reliability=BEST_EFFORT if "BEST_EFFORT" in names else d.reliability,
               durability=TRANSIENT_LOCAL if latched else d.durability, depth=depth if latched else d.depth)


def check_pace(rate: float, duration: float | None) -> None:
    """TopicsError unless ``rate`` > 0 and ``duration`` is None or > 0."""
    if not rate > 0:
        raise TopicsError(f"--rate must be positive, got {rate}")
    if duration is not None and not duration > 0:
        raise TopicsError(f"--duration must be positive, got {duration}")


def play(bag: str | os.PathLike, node: Node, topics: Collection[str] | None = None, rate: float = 1.0,
         duration: float | None = None, also: Collection[str] = ("/tf_static",),
         sleep: Callable[[float], None] = time.sleep) -> int:
    """Publish the messages of ``bag`` on ``topics`` (None: all) and on those of ``also`` that the
    bag has, through ``node``, paced by their record times divided by ``rate``, until ``duration``
    s of bag time; the number published.

    Raises TopicsError for a missing bag, a topic of ``topics`` that is not in it, or a bad pace.
    """
    from rosbags.highlevel import AnyReader

    check_pace(rate, duration)
    path = Path(bag)
    if not path.exists():
        raise TopicsError(f"{path}: no such bag (expected a rosbag2 directory or a .mcap file)")
    count, t_first, wall = 0, None, 0.0
    with AnyReader([path], default_typestore=type_store(node.distro)) as reader:
        present = {c.topic for c in reader.connections}
        missing = sorted(set(topics or ()) - present)
        if missing:
            raise TopicsError(f"{path}: topic {missing[0]} is not in the bag; it has {', '.join(sorted(present))}")
        conns = [c for c in reader.connections if topics is None or c.topic in topics or c.topic in also]
        publishers: dict[str, Publisher] = {}
        for c in conns:   # all announced before the first message, as ros2 bag play does
            if c.topic not in publishers:
                publishers[c.topic] = node.publisher(c.topic, c.msgtype, _qos(c))
        for conn, stamp, raw in reader.messages(connections=conns):
            if t_first is None:
                t_first, wall = stamp, time.monotonic()
            if duration is not None and stamp - t_first > duration * 1e9:
                break
            delay = (stamp - t_first) * 1e-9 / rate - (time.monotonic() - wall)
            if delay > 0:
                sleep(delay)
            publishers[conn.topic].publish(raw)
            count += 1
    return count


def add_play_parser(sub) -> None:
    """``swarmcal play BAG [--topics TOML] [--rate R] [--duration S] [--ros-distro D]``."""
    s = sub.add_parser(
        "play", help="publish a bag's topics live to ROS 2 over Zenoh (rmw_zenoh's wire format)",
        description="Publishes the messages of BAG (a rosbag2 directory or a .mcap file) as ROS 2 topics the way "
                    "rmw_zenoh_cpp carries them, so that ROS 2 nodes running RMW_IMPLEMENTATION=rmw_zenoh_cpp "
                    "receive them: in record-time order, paced by the record times, each topic with its "
                    "publisher's liveliness token. By default it connects to the Zenoh router on this host "
                    "(ros2 run rmw_zenoh_cpp rmw_zenohd). docs/ros2.md describes the format.")
    s.add_argument("bag", help="the bag to play")
    s.add_argument("--topics", metavar="TOML", help="play only the topics this topic map names, and /tf_static "
                                                     "(default: every topic of the bag)")
    from swarmcal.cli import nonnegative_float, nonnegative_int, positive_float

    s.add_argument("--rate", type=positive_float, default=1.0, metavar="R",
                   help="playback speed: record-time gaps are divided by R (default %(default)s)")
    s.add_argument("--duration", type=positive_float, metavar="S", help="stop after S seconds of bag time (default: all)")
    env = os.environ.get("ROS_DISTRO")
    s.add_argument("--ros-distro", choices=DISTROS, default=env if env in DISTROS else DEFAULT_DISTRO,
                   help="the ROS 2 side's distribution: jazzy writes RIHS01 type hashes, humble "
                        "'TypeHashNotSupported' (default: $ROS_DISTRO when it is one of these, else jazzy)")
    s.add_argument("--domain", type=nonnegative_int, help="ROS domain id (default: $ROS_DOMAIN_ID, else 0)")
    s.add_argument("--node", default="swarmcal_player", help="the ROS 2 node name (default %(default)s)")
    s.add_argument("--connect", action="append", metavar="ENDPOINT",
                   help="Zenoh endpoint to connect to (repeatable; default tcp/localhost:7447 unless --listen)")
    s.add_argument("--listen", action="append", metavar="ENDPOINT", help="own Zenoh endpoint, e.g. tcp/0.0.0.0:7447")
    s.add_argument("--delay", type=nonnegative_float, default=0.5, metavar="S",
                   help="seconds to wait once connected, for the subscribers to be discovered (default %(default)s)")
    s.set_defaults(func=cmd_play)


def cmd_play(a: argparse.Namespace) -> int:
    from swarmcal.ros.commands import need_rosbags

    need_rosbags()
    check_pace(a.rate, a.duration)
    wanted = set(read_topics(a.topics).topics()) if a.topics else None
    domain = a.domain if a.domain is not None else os.environ.get("ROS_DOMAIN_ID", "0")
    if not str(domain).isdigit():
        raise TopicsError(f"ROS domain id {domain!r} (--domain or $ROS_DOMAIN_ID): expected a number >= 0")
    connect = a.connect or ([] if a.listen else [DEFAULT_ROUTER])
    session = open_session(connect, a.listen)
    try:
        node = Node(session, a.node, domain=int(domain), distro=a.ros_distro)
        try:
            if connect and not wait_connected(session, 10.0):
                print(f"swarmcal: warning: no Zenoh router or peer reached at {', '.join(connect)} in 10 s; "
                      "publishing anyway", file=sys.stderr)
            time.sleep(max(a.delay, 0.0))
            n = play(a.bag, node, wanted, a.rate, a.duration)
        finally:
            node.close()
    finally:
        session.close()
    print(f"published {n} messages from {a.bag}")
    return 0

