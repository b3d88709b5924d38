"""rmw_zenoh's wire format, both ways, for ROS 2 Humble and Jazzy: the key expression of a topic's
data, the attachment of each message, the liveliness tokens of nodes and endpoints, their compact
QoS and the GID. Pure functions and values; :mod:`swarmcal.ros.live` puts them on a Zenoh session.

Taken from rmw_zenoh's own sources as released: Humble ``rmw_zenoh_cpp`` 0.1.9 and Jazzy 0.2.10
(the ``upstream/0.1.9`` and ``upstream/0.2.10`` tags of ``ros2-gbp/rmw_zenoh-release``, the
imports of ros2/rmw_zenoh's ``humble`` and ``jazzy`` branches): ``docs/design.md``,
``src/detail/liveliness_utils.cpp``, ``attachment_helpers.cpp``, ``rmw_publisher_data.cpp``,
``qos.cpp``. The two releases write the same format but for the type hash:

* Data: a Zenoh ``put`` on ``<domain>/<topic without its leading />/<dds type>/<type hash>``, e.g.
  ``0/chatter/std_msgs::msg::dds_::String_/RIHS01_df66...``. Jazzy's type hash is REP-2016's
  ``RIHS01_<sha256>`` (rosbags' type store computes it); Humble has none and writes the constant
  ``TypeHashNotSupported`` in its place (0.1.9 ``rmw_publisher_data.cpp``: "Humble doesn't
  support type hash, but we leave it in place as a constant").
* The payload: the CDR message with its 4-byte encapsulation header.
* The attachment, 33 bytes (zenoh-ext serialisation of ``AttachmentData``): the sequence number
  (int64 little-endian, from 1 per publisher), the source time (int64 ns since the epoch,
  little-endian), the GID length (1 byte, 16) and the 16-byte GID.
* Discovery: a liveliness token per entity, ``@ros2_lv/<domain>/<zid>/<node id>/<entity id>/
  <kind>/<enclave>/<namespace>/<node>`` and for an endpoint ``/<topic>/<dds type>/<type hash>/
  <qos>`` after it, names mangled (``/`` -> ``%``), ``kind`` NN (node, entity id = node id), MP
  (publisher), MS (subscription), SS, SC (services); the QoS in rmw_zenoh's compact form.
* The GID of an entity: XXH3-128 of its liveliness key expression, the low 64 bits then the high
  64 bits, each little-endian (``Entity::Entity``: ``memcpy`` of ``low64`` then ``high64``).
"""

from __future__ import annotations

import re
import struct
from dataclasses import dataclass, field, replace
from functools import lru_cache

DISTROS = ("humble", "jazzy")
DEFAULT_DISTRO = "jazzy"
#: What Humble's rmw_zenoh writes where Jazzy writes the type hash.
TYPE_HASH_NOT_SUPPORTED = "TypeHashNotSupported"
ADMIN_SPACE = "@ros2_lv"
ENTITY_KINDS = ("NN", "MP", "MS", "SS", "SC")
GID_SIZE = 16
ATTACHMENT_SIZE = 8 + 8 + 1 + GID_SIZE

# rmw's enum values (rmw/types.h), as the compact QoS form writes them.
RELIABLE, BEST_EFFORT = 1, 2
TRANSIENT_LOCAL, VOLATILE = 1, 2
KEEP_LAST, KEEP_ALL = 1, 2
AUTOMATIC = 1
#: RMW_DURATION_INFINITE as (sec, nsec).
INFINITE = (9223372036, 854775807)


def check_distro(distro: str) -> str:
    if distro not in DISTROS:
        raise ValueError(f"ROS 2 distribution {distro!r}: expected one of {', '.join(DISTROS)}")
    return distro


@lru_cache(maxsize=None)
def type_store(distro: str = DEFAULT_DISTRO):
    """rosbags' type store of ``distro`` (its message definitions and, for Jazzy, the type hashes)."""
    from rosbags.typesys import Stores, get_typestore

    return get_typestore({"humble": Stores.ROS2_HUMBLE, "jazzy": Stores.ROS2_JAZZY}[check_distro(distro)])


def type_hash(msgtype: str, distro: str = DEFAULT_DISTRO) -> str:
    """What rmw_zenoh of ``distro`` writes as the type hash of ``msgtype`` (e.g. ``std_msgs/msg/String``)."""
    if check_distro(distro) == "humble":
        return TYPE_HASH_NOT_SUPPORTED
    return type_store(distro).hash_rihs01(msgtype)


def dds_type(msgtype: str) -> str:
    """The DDS name of a ROS 2 type: ``tf2_msgs/msg/TFMessage`` -> ``tf2_msgs::msg::dds_::TFMessage_``."""
    package, kind, name = msgtype.split("/")
    return f"{package}::{kind}::dds_::{name}_"


def ros_type(dds: str) -> str:
    """The inverse of :func:`dds_type`."""
    m = re.fullmatch(r"([^:]+)::([^:]+)::dds_::(.+)_", dds)
    if m is None:
        raise ValueError(f"not a DDS type name: {dds!r}")
    return "/".join(m.groups())


def mangle(name: str) -> str:
    """``/`` -> ``%`` (rmw_zenoh's ``mangle_name``); an empty name is ``%``."""
    return name.replace("/", "%") or "%"


def demangle(name: str) -> str:
    return name.replace("%", "/")


def topic_keyexpr(topic: str, msgtype: str, hash_: str, domain: int = 0) -> str:
    """The key expression of a topic's data (``topic`` fully qualified, e.g. ``/robot1/chatter``)."""
    return f"{domain}/{topic.strip('/')}/{dds_type(msgtype)}/{hash_}"


def topic_pattern(topic: str, msgtype: str, domain: int = 0) -> str:
    """The topic's key expression with ``*`` for the type hash: matches Humble's and Jazzy's."""
    return topic_keyexpr(topic, msgtype, "*", domain)


@dataclass(frozen=True)
class QoS:
    """An endpoint's QoS as rmw_zenoh's liveliness tokens carry it (``qos_to_keyexpr``):
    ``reliability:durability:history,depth:deadline s,ns:lifespan s,ns:liveliness,lease s,ns``,
    a field equal to rmw_zenoh's default (these defaults, ``qos.cpp``) left empty."""

    reliability: int = RELIABLE
    durability: int = VOLATILE
    history: int = KEEP_LAST
    depth: int = 42
    deadline: tuple[int, int] = INFINITE
    lifespan: tuple[int, int] = INFINITE
    liveliness: int = AUTOMATIC
    lease: tuple[int, int] = INFINITE

    @property
    def transient_local(self) -> bool:
        return self.durability == TRANSIENT_LOCAL

    def keyexpr(self) -> str:
        d = QoS()

        def f(name: str) -> str:
            v = getattr(self, name)
            return "" if v == getattr(d, name) else str(v)

        def pair(name: str) -> str:
            v, dv = getattr(self, name), getattr(d, name)
            return ",".join("" if a == b else str(a) for a, b in zip(v, dv))

        return (f"{f('reliability')}:{f('durability')}:{f('history')},{f('depth')}:{pair('deadline')}:"
                f"{pair('lifespan')}:{f('liveliness')},{pair('lease')}")

    @classmethod
    def parse(cls, text: str) -> "QoS":
        """The QoS of a compact form (``keyexpr_to_qos``); ValueError when it is not one."""
        parts = text.split(":")
        groups = [p.split(",") for p in parts]
        if len(parts) != 6 or [len(g) for g in groups] != [1, 1, 2, 2, 2, 3]:
            raise ValueError(f"not an rmw_zenoh QoS: {text!r}")
        d = cls()

        def num(s: str, default: int) -> int:
            if s == "":
                return default
            if not s.isdigit():
                raise ValueError(f"not an rmw_zenoh QoS: {text!r}")
            return int(s)

        (rel,), (dur,), (hist, depth), deadline, lifespan, (live, *lease) = groups
        return cls(reliability=num(rel, d.reliability), durability=num(dur, d.durability),
                   history=num(hist, d.history), depth=num(depth, d.depth),
                   deadline=tuple(num(s, x) for s, x in zip(deadline, d.deadline)),
                   lifespan=tuple(num(s, x) for s, x in zip(lifespan, d.lifespan)),
                   liveliness=num(live, d.liveliness), lease=tuple(num(s, x) for s, x in zip(lease, d.lease)))


@dataclass(frozen=True)
class Entity:
    """A node (``kind`` NN) or an endpoint of one (MP, MS, SS, SC) as its liveliness token names
    it: :meth:`token` writes the token, :meth:`parse` reads one. Names unmangled (``namespace``
    "/", ``topic`` "/chatter"); ``dds_type`` as on the wire, ``msgtype`` its ROS 2 name."""

    zid: str
    node_id: int
    entity_id: int
    kind: str
    node: str
    namespace: str = "/"
    enclave: str = "/"
    domain: int = 0
    topic: str | None = None
    dds_type: str | None = None
    type_hash: str | None = None
    qos: QoS = field(default_factory=QoS)

    @classmethod
    def endpoint(cls, node: "Entity", entity_id: int, kind: str, topic: str, msgtype: str,
                 distro: str = DEFAULT_DISTRO, qos: QoS = QoS()) -> "Entity":
        """An endpoint of ``node`` on ``topic`` as rmw_zenoh of ``distro`` announces it."""
        return replace(node, entity_id=entity_id, kind=kind, topic=topic, dds_type=dds_type(msgtype),
                       type_hash=type_hash(msgtype, distro), qos=qos)

    @property
    def msgtype(self) -> str | None:
        return None if self.dds_type is None else ros_type(self.dds_type)

    def token(self) -> str:
        """The liveliness key expression."""
        parts = [ADMIN_SPACE, str(self.domain), self.zid, str(self.node_id), str(self.entity_id), self.kind,
                 mangle(self.enclave), mangle(self.namespace), mangle(self.node)]
        if self.kind != "NN":
            parts += [mangle(self.topic), mangle(self.dds_type), mangle(self.type_hash), self.qos.keyexpr()]
        return "/".join(parts)

    @property
    def gid(self) -> bytes:
        return gid(self.token())

    @classmethod
    def parse(cls, token: str) -> "Entity":
        """The entity of a liveliness token (``Entity::make``); ValueError when it is not one."""
        p = token.split("/")
        if len(p) < 9 or p[0] != ADMIN_SPACE or "" in p or p[5] not in ENTITY_KINDS:
            raise ValueError(f"not an rmw_zenoh liveliness token: {token!r}")
        if not (p[1].isdigit() and p[3].isdigit() and p[4].isdigit()):
            raise ValueError(f"not an rmw_zenoh liveliness token (ids): {token!r}")
        kind = p[5]
        if len(p) != (9 if kind == "NN" else 13):
            raise ValueError(f"not an rmw_zenoh liveliness token ({len(p)} chunks for {kind}): {token!r}")
        e = cls(zid=p[2], node_id=int(p[3]), entity_id=int(p[4]), kind=kind, node=demangle(p[8]),
                namespace=demangle(p[7]), enclave=demangle(p[6]), domain=int(p[1]))
        if kind == "NN":
            return e
        return replace(e, topic=demangle(p[9]), dds_type=demangle(p[10]), type_hash=demangle(p[11]),
                       qos=QoS.parse(p[12]))


def gid(token: str) -> bytes:
    """rmw_zenoh's GID of the entity with the liveliness key expression ``token``: XXH3-128 of
    the string, ``low64`` then ``high64``, each little-endian (x86 and ARM hosts)."""
    import xxhash

    return xxhash.xxh3_128_intdigest(token.encode()).to_bytes(GID_SIZE, "little")


def attachment(sequence: int, source_time_ns: int, gid_: bytes) -> bytes:
    """The 33-byte attachment of a message: sequence number, source time (ns), GID length, GID."""
    if len(gid_) != GID_SIZE:
        raise ValueError(f"a GID has {GID_SIZE} bytes, got {len(gid_)}")
    return struct.pack("<qqB", sequence, source_time_ns, GID_SIZE) + bytes(gid_)


def parse_attachment(data: bytes) -> tuple[int, int, bytes]:
    """(sequence, source_time_ns, gid) of an attachment; ValueError when it is not one."""
    if len(data) != ATTACHMENT_SIZE or data[16] != GID_SIZE:
        raise ValueError(f"not an rmw_zenoh attachment ({len(data)} bytes)")
    sequence, stamp = struct.unpack_from("<qq", data)
    return sequence, stamp, bytes(data[17:])
