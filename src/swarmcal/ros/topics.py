"""TOPICS.toml: which topics of a ROS 2 bag hold each robot's odometry, detections and ground truth.

The schema (``docs/ros2.md`` documents it for users and other tools)::

    dimension = 2            # 2: SE(2) poses, planar range-bearing; 3: SE(3)
    step = 1.0               # s between graph steps
    [noise]                  # optional; without it the noise is fitted (2D) / the simulator's (3D)
    range = 0.15             # m
    bearing_deg = 1.0
    odometry = [0.05, 0.01, 5.0]   # 2D: per step forward m, lateral m, heading deg; 3D: [m, deg]
    [[landmark]]             # optional markers, surveyed or guessed
    id = "landmark6"
    position = [1.2, -0.5]   # [x, y] in 2D, [x, y, z] in 3D, world frame
    std = [0.001, 0.001]     # optional: std per axis (or one for all axes), m; default 0.01
    [[robot]]
    id = "Robot1"
    odometry = "/Robot1/cmd_vel"         # TwistStamped or nav_msgs/Odometry
    detections = "/Robot1/detections"    # optional tf2_msgs/TFMessage
    groundtruth = "/Robot1/groundtruth"  # optional geometry_msgs/PoseStamped
    start = "groundtruth"                # | "landmarks" | [x, y, theta] | [x, y, z, qx, qy, qz, qw]
    start_std = [1.0, 90.0]              # optional, 2D with a pose start: its prior std [m, deg]; default 0.01 m, 1 deg
    clock_offset_std = 1.0               # optional (2D): prior std of this robot's clock offset, s (default 1;
                                         # the first robot's clock is the team's, its offset 0)
    [[robot.tag]]            # optional point sensors on the robot (a UWB antenna)
    id = "Robot1_uwb"        # unique among tags, landmarks and robots
    position = [0.0, 0.0]    # prior t_BA in the base frame, m
    std = 0.1                # prior std per axis, m
    offset_std = 0.2         # optional: estimate a constant range offset, prior std m
    [[range]]                # one table per sensor_msgs/Range topic
    topic = "/uwb/Robot1_uwb/Robot2_uwb"
    from = "Robot1_uwb"      # a tag or landmark id
    to = "Robot2_uwb"        # another one (not both landmarks)
    sigma = 0.1              # optional, m; absent: fitted

A sensor of the catalogue with a per-robot topic (:attr:`swarmcal.sensors.Sensor.topic`, 3D bags)
adds its key to ``[[robot]]``: ``<key> = "/Robot1/<topic>"`` (a plugin's too, once it is loaded).

Parsed with :mod:`tomllib`; every problem raises :class:`TopicsError` naming the file and the
key (``robot[2].start``) or, for TOML syntax, the line.
"""

from __future__ import annotations

import math
import os
import re
import tomllib
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from swarmcal.io import ROBOT_ID, DatasetError

#: Message types accepted per role (ROS 2 names as ``rosbags`` spells them).
TWIST = "geometry_msgs/msg/TwistStamped"
ODOMETRY = "nav_msgs/msg/Odometry"
TF = "tf2_msgs/msg/TFMessage"
POSE = "geometry_msgs/msg/PoseStamped"
RANGE = "sensor_msgs/msg/Range"
ROLE_TYPES: dict[str, tuple[str, ...]] = {"odometry": (TWIST, ODOMETRY), "detections": (TF,), "groundtruth": (POSE,),
                                          "range": (RANGE,)}


def role_types(role: str) -> tuple[str, ...]:
    """The message types accepted for ``role``: one of :data:`ROLE_TYPES` or a catalogue sensor's topic key."""
    from swarmcal import sensors

    return ROLE_TYPES[role] if role in ROLE_TYPES else sensors.with_topic()[role].topic.types


def _sensor_keys() -> set[str]:
    from swarmcal import sensors

    return set(sensors.with_topic()) - set(ROBOT_ROLES)

#: Default landmark survey std (m) when ``std`` is absent.
DEFAULT_LANDMARK_STD = 0.01

_TOPIC = re.compile(r"/?[A-Za-z_~{][A-Za-z0-9_/{}~]*")


class TopicsError(DatasetError):
    """A TOPICS.toml, bag or topic that cannot be used; the message names the file, key or topic."""


@dataclass(frozen=True)
class Noise:
    """Sigmas given in ``[noise]`` (None: not given). ``odometry``: 2D (forward m, lateral m,
    heading rad) per step, 3D (translation m, rotation rad) per step."""

    range: float | None = None
    bearing: float | None = None
    odometry: tuple[float, ...] | None = None

    @property
    def given(self) -> bool:
        return any(v is not None for v in (self.range, self.bearing, self.odometry))


@dataclass(frozen=True)
class Landmark:
    """A marker, surveyed or guessed: ``position`` (2,) or (3,) in the world frame, ``std`` (same
    shape) m."""

    id: str
    position: np.ndarray
    std: np.ndarray


@dataclass(frozen=True)
class Robot:
    """One robot's topics; ``start`` is "groundtruth", "landmarks" or a pose vector (3,) / (7,);
    ``start_std`` (m, rad) the prior std of a 2D pose start (None: the default, 0.01 m and 1 deg).
    ``clock_offset_std``: the prior std (s) of its clock offset (None: the default, docs/time.md).
    ``sensors``: the topics of the catalogue's sensors it carries, by their TOPICS.toml key."""

    id: str
    odometry: str
    detections: str | None
    groundtruth: str | None
    start: str | np.ndarray
    start_std: tuple[float, float] | None = None
    clock_offset_std: float | None = None
    sensors: dict[str, str] = field(default_factory=dict)

    def roles(self) -> dict[str, str]:
        """role or sensor key -> topic of every topic of this robot, in TOML order."""
        out = {role: getattr(self, role) for role in ROBOT_ROLES if getattr(self, role) is not None}
        return out | self.sensors


@dataclass(frozen=True)
class Tag:
    """A point sensor (a UWB antenna) on ``robot``: prior ``position`` t_BA (2,) or (3,) in the base
    frame, m, with ``std`` m per axis; ``offset_std`` (m): estimate a constant range offset of it
    with this prior std, None: no offset."""

    robot: str
    id: str
    position: np.ndarray
    std: float
    offset_std: float | None = None


@dataclass(frozen=True)
class RangeTopic:
    """A sensor_msgs/Range ``topic`` of ranges from ``source`` to ``target`` (tag or landmark ids);
    ``sigma`` m, None: fitted."""

    topic: str
    source: str
    target: str
    sigma: float | None = None


#: The roles of a robot's topics, in TOML order.
ROBOT_ROLES = ("odometry", "detections", "groundtruth")


@dataclass(frozen=True)
class TopicMap:
    """A parsed TOPICS.toml (``source``: its path, for messages)."""

    source: str
    dimension: int
    step: float
    noise: Noise
    landmarks: list[Landmark]
    robots: list[Robot]
    tags: list[Tag] = field(default_factory=list)
    ranges: list[RangeTopic] = field(default_factory=list)

    def topics(self) -> dict[str, tuple[str, str]]:
        """topic -> (TOML key, role) of every topic the map names, e.g. ``("robot[0].odometry",
        "odometry")`` or ``("range[2].topic", "range")``; later duplicates are not listed."""
        out: dict[str, tuple[str, str]] = {}
        for j, r in enumerate(self.robots):
            for role, topic in r.roles().items():
                out.setdefault(topic, (f"robot[{j}].{role}", role))
        for j, rt in enumerate(self.ranges):
            out.setdefault(rt.topic, (f"range[{j}].topic", "range"))
        return out


def _fail(source: str, key: str, message: str) -> TopicsError:
    return TopicsError(f"{source}: {key}: {message}")


def _number(source: str, key: str, value, positive: bool = False) -> float:
    if isinstance(value, bool) or not isinstance(value, (int, float)) or not math.isfinite(value):
        raise _fail(source, key, f"expected a finite number, got {value!r}")
    if positive and not value > 0:
        raise _fail(source, key, f"expected a number > 0, got {value!r}")
    return float(value)


def _vector(source: str, key: str, value, sizes: tuple[int, ...], positive: bool = False) -> np.ndarray:
    if not isinstance(value, list) or len(value) not in sizes:
        want = " or ".join(str(s) for s in sizes)
        raise _fail(source, key, f"expected a list of {want} numbers, got {value!r}")
    return np.array([_number(source, f"{key}[{j}]", v, positive) for j, v in enumerate(value)])


def _string(source: str, key: str, value) -> str:
    if not isinstance(value, str) or not value:
        raise _fail(source, key, f"expected a non-empty string, got {value!r}")
    return value


def _unknown(source: str, where: str, table: dict, known: set[str]) -> None:
    extra = sorted(set(table) - known)
    if extra:
        raise _fail(source, f"{where}{extra[0]}", f"unknown key; expected one of {', '.join(sorted(known))}")


def parse_topics(text: str, source: str = "TOPICS.toml") -> TopicMap:
    """Parse and validate the text of a TOPICS.toml (``source`` names it in errors)."""
    try:
        doc = tomllib.loads(text)
    except tomllib.TOMLDecodeError as exc:  # its message ends "(at line L, column C)"
        raise TopicsError(f"{source}: malformed TOML: {exc}") from None
    _unknown(source, "", doc, {"dimension", "step", "noise", "landmark", "robot", "range"})
    if "dimension" not in doc:
        raise _fail(source, "dimension", "missing key; expected 2 or 3")
    dim = doc["dimension"]
    if isinstance(dim, bool) or dim not in (2, 3):
        raise _fail(source, "dimension", f"expected 2 or 3, got {dim!r}")
    if "step" not in doc:
        raise _fail(source, "step", "missing key; expected the seconds between graph steps")
    step = _number(source, "step", doc["step"], positive=True)

    noise_doc = doc.get("noise", {})
    if not isinstance(noise_doc, dict):
        raise _fail(source, "noise", "expected a table [noise]")
    _unknown(source, "noise.", noise_doc, {"range", "bearing_deg", "odometry"})
    odo = None
    if "odometry" in noise_doc:
        sizes = (3,) if dim == 2 else (2,)
        v = _vector(source, "noise.odometry", noise_doc["odometry"], sizes, positive=True)
        odo = tuple(float(x) for x in (v[:-1].tolist() + [math.radians(v[-1])]))
    noise = Noise(
        range=_number(source, "noise.range", noise_doc["range"], True) if "range" in noise_doc else None,
        bearing=math.radians(_number(source, "noise.bearing_deg", noise_doc["bearing_deg"], True))
        if "bearing_deg" in noise_doc else None,
        odometry=odo)

    landmarks = []
    for j, lm in enumerate(_tables(source, doc, "landmark")):
        where = f"landmark[{j}]"
        _unknown(source, f"{where}.", lm, {"id", "position", "std"})
        _required(source, where, lm, ("id", "position"))
        pos = _vector(source, f"{where}.position", lm["position"], (dim,))
        std = lm.get("std", DEFAULT_LANDMARK_STD)
        std = (np.full(dim, _number(source, f"{where}.std", std, positive=True)) if not isinstance(std, list)
               else _vector(source, f"{where}.std", std, (dim,), positive=True))
        landmarks.append(Landmark(id=_string(source, f"{where}.id", lm["id"]), position=pos, std=std))

    robots, tags, tag_keys = [], [], []
    for j, r in enumerate(_tables(source, doc, "robot")):
        where = f"robot[{j}]"
        sensor_keys = _sensor_keys()
        _unknown(source, f"{where}.", r, {"id", *ROBOT_ROLES, "start", "start_std", "tag", "clock_offset_std",
                                          *sensor_keys})
        _required(source, where, r, ("id", "odometry"))
        rid = _string(source, f"{where}.id", r["id"])
        if not ROBOT_ID.fullmatch(rid):
            raise _fail(source, f"{where}.id", f"robot id {rid!r} does not match [A-Za-z0-9_.-]+")
        topics = {key: _topic(source, f"{where}.{key}", r[key]) for key in ROBOT_ROLES if key in r}
        sensor_topics = {key: _topic(source, f"{where}.{key}", r[key]) for key in r if key in sensor_keys}
        if sensor_topics and dim != 3:
            raise _fail(source, f"{where}.{next(iter(sensor_topics))}", "a catalogue sensor's topic is read in 3D "
                        "bags (dimension = 3)")
        start = r.get("start", "groundtruth" if "groundtruth" in r else "landmarks")
        if isinstance(start, str):
            if start not in ("groundtruth", "landmarks"):
                raise _fail(source, f"{where}.start", f"expected 'groundtruth', 'landmarks' or a pose, got {start!r}")
            if start == "groundtruth" and "groundtruth" not in r:
                raise _fail(source, f"{where}.start", "'groundtruth' needs a groundtruth topic")
            if start == "landmarks" and not landmarks:
                raise _fail(source, f"{where}.start", "'landmarks' needs [[landmark]] entries")
        else:
            start = _vector(source, f"{where}.start", start, (3,) if dim == 2 else (7,))
            if dim == 3:
                q = start[3:]
                if abs(np.linalg.norm(q) - 1.0) > 1e-3:
                    raise _fail(source, f"{where}.start", f"quaternion has norm {np.linalg.norm(q)!r}, expected 1")
        start_std = None
        if "start_std" in r:
            if dim != 2 or isinstance(start, str):
                raise _fail(source, f"{where}.start_std", "only for a pose start in 2D")
            m, deg = _vector(source, f"{where}.start_std", r["start_std"], (2,), positive=True)
            start_std = (float(m), math.radians(deg))
        robots.append(Robot(id=rid, odometry=topics["odometry"], detections=topics.get("detections"),
                            groundtruth=topics.get("groundtruth"), start=start, start_std=start_std,
                            clock_offset_std=_number(source, f"{where}.clock_offset_std", r["clock_offset_std"],
                                                     positive=True) if "clock_offset_std" in r else None,
                            sensors=sensor_topics))
        for k, tg in enumerate(_tables(source, r, "tag", f"{where}.tag")):
            at = f"{where}.tag[{k}]"
            _unknown(source, f"{at}.", tg, {"id", "position", "std", "offset_std"})
            _required(source, at, tg, ("id", "position", "std"))
            tag = Tag(robot=rid, id=_string(source, f"{at}.id", tg["id"]),
                      position=_vector(source, f"{at}.position", tg["position"], (dim,)),
                      std=_number(source, f"{at}.std", tg["std"], positive=True),
                      offset_std=_number(source, f"{at}.offset_std", tg["offset_std"], positive=True)
                      if "offset_std" in tg else None)
            tags.append(tag)
            tag_keys.append(f"{at}.id")
    if not robots:
        raise _fail(source, "robot", "no [[robot]] entries; expected at least one")
    ids = [r.id for r in robots] + [lm.id for lm in landmarks]
    dup = next((i for i in ids if ids.count(i) > 1), None)
    if dup is not None:
        raise _fail(source, "id", f"{dup!r} is used twice; robot and landmark ids must be distinct")
    taken = set(ids)
    for key, tag in zip(tag_keys, tags):
        if tag.id in taken:
            raise _fail(source, key, f"{tag.id!r} is used twice; a tag id must differ from the other tags' and the "
                        "robots' and landmarks' ids")
        taken.add(tag.id)

    ranges = []
    points = {t.id for t in tags} | {lm.id for lm in landmarks}
    lm_ids, robot_ids = {lm.id for lm in landmarks}, {r.id for r in robots}
    for j, rt in enumerate(_tables(source, doc, "range")):
        where = f"range[{j}]"
        _unknown(source, f"{where}.", rt, {"topic", "from", "to", "sigma"})
        _required(source, where, rt, ("topic", "from", "to"))
        ends = {}
        for key in ("from", "to"):
            ends[key] = _string(source, f"{where}.{key}", rt[key])
            if ends[key] not in points:
                raise _fail(source, f"{where}.{key}", f"{ends[key]!r} is neither a tag nor a landmark"
                            + (" (a robot: name one of its [[robot.tag]] ids)" if ends[key] in robot_ids else ""))
        if ends["from"] == ends["to"]:
            raise _fail(source, f"{where}.to", f"{ends['to']!r} is also from; a range needs two ends")
        if ends["from"] in lm_ids and ends["to"] in lm_ids:
            raise _fail(source, where, f"a range between two landmarks ({ends['from']}, {ends['to']}) "
                        "constrains no robot")
        ranges.append(RangeTopic(topic=_topic(source, f"{where}.topic", rt["topic"]), source=ends["from"],
                                 target=ends["to"],
                                 sigma=_number(source, f"{where}.sigma", rt["sigma"], positive=True)
                                 if "sigma" in rt else None))

    out = TopicMap(source=source, dimension=int(dim), step=step, noise=noise, landmarks=landmarks, robots=robots,
                   tags=tags, ranges=ranges)
    seen: dict[str, str] = {}
    for j, r in enumerate(robots):
        for key, topic in r.roles().items():
            _once(source, seen, topic, f"robot[{j}].{key}")
    for j, rt in enumerate(ranges):
        _once(source, seen, rt.topic, f"range[{j}].topic")
    return out


def _once(source: str, seen: dict[str, str], topic: str | None, key: str) -> None:
    """Record that ``key`` names ``topic``; a topic named twice is an error."""
    if topic is None:
        return
    if topic in seen:
        raise _fail(source, key, f"topic {topic} is already {seen[topic]}")
    seen[topic] = key


def _required(source: str, where: str, table: dict, keys: tuple[str, ...]) -> None:
    for key in keys:
        if key not in table:
            raise _fail(source, f"{where}.{key}", "missing key")


def _topic(source: str, key: str, value) -> str:
    topic = _string(source, key, value)
    if not _TOPIC.fullmatch(topic):
        raise _fail(source, key, f"{topic!r} is not a ROS topic name")
    return topic


def _tables(source: str, doc: dict, key: str, where: str | None = None) -> list[dict]:
    value = doc.get(key, [])
    if not isinstance(value, list) or not all(isinstance(t, dict) for t in value):
        raise _fail(source, where or key, f"expected [[{where or key}]] tables")
    return value


def read_topics(path: str | os.PathLike) -> TopicMap:
    """Read and validate a TOPICS.toml file."""
    path = Path(path)
    try:
        text = path.read_text(encoding="utf-8")
    except (OSError, UnicodeDecodeError) as exc:
        raise TopicsError(f"{path}: cannot read: {exc}") from None
    return parse_topics(text, str(path))


def _toml_value(v) -> str:
    if isinstance(v, str):
        return '"' + v.replace("\\", "\\\\").replace('"', '\\"') + '"'
    if isinstance(v, (list, tuple, np.ndarray)):
        return "[" + ", ".join(_toml_value(x) for x in v) + "]"
    return repr(float(v))


def format_topics(topics: TopicMap) -> str:
    """TOML text of ``topics`` that :func:`parse_topics` reads back to the same map (floats by ``repr``)."""
    lines = [f"dimension = {topics.dimension}", f"step = {topics.step!r}"]
    n = topics.noise
    if n.given:
        lines += ["", "[noise]"]
        if n.range is not None:
            lines.append(f"range = {n.range!r}")
        if n.bearing is not None:
            lines.append(f"bearing_deg = {math.degrees(n.bearing)!r}")
        if n.odometry is not None:
            lines.append(f"odometry = {_toml_value(list(n.odometry[:-1]) + [math.degrees(n.odometry[-1])])}")
    for lm in topics.landmarks:
        lines += ["", "[[landmark]]", f"id = {_toml_value(lm.id)}", f"position = {_toml_value(lm.position)}",
                  f"std = {_toml_value(lm.std)}"]
    for r in topics.robots:
        lines += ["", "[[robot]]", f"id = {_toml_value(r.id)}"]
        lines += [f"{role} = {_toml_value(topic)}" for role, topic in r.roles().items()]
        lines.append(f"start = {_toml_value(r.start)}")
        if r.start_std is not None:
            lines.append(f"start_std = {_toml_value([r.start_std[0], math.degrees(r.start_std[1])])}")
        if r.clock_offset_std is not None:
            lines.append(f"clock_offset_std = {_toml_value(r.clock_offset_std)}")
        for tag in (t for t in topics.tags if t.robot == r.id):
            lines += ["", "[[robot.tag]]", f"id = {_toml_value(tag.id)}", f"position = {_toml_value(tag.position)}",
                      f"std = {_toml_value(tag.std)}"]
            if tag.offset_std is not None:
                lines.append(f"offset_std = {_toml_value(tag.offset_std)}")
    for rt in topics.ranges:
        lines += ["", "[[range]]", f"topic = {_toml_value(rt.topic)}", f"from = {_toml_value(rt.source)}",
                  f"to = {_toml_value(rt.target)}"]
        if rt.sigma is not None:
            lines.append(f"sigma = {_toml_value(rt.sigma)}")
    return "\n".join(lines) + "\n"
