"""Live ROS 2 topics over a Zenoh session, as rmw_zenoh carries them (the format:
:mod:`swarmcal.ros.rmw`), with no ROS installation: the ``ros`` and ``zenoh`` extras.

* :class:`Node`: a ROS 2 node's liveliness token and its :class:`Publisher` s (a token, a GID,
  sequence numbers from 1 and the attachment on every ``put``);
* :class:`Subscriber`: a topic's messages, decoded (rosbags' ``deserialize_cdr`` by default) and
  handed to a callback as :class:`Received`, from Humble and Jazzy publishers alike (the type
  hash chunk is a wildcard). A sample that does not decode, or whose attachment is not
  rmw_zenoh's, is counted and skipped; nothing raises into Zenoh's thread;
* :class:`Graph`: the nodes and endpoints of a domain from their liveliness tokens, those alive
  when it starts (a liveliness ``get``) and those that come and go after (a liveliness subscriber).

The caller owns the session (:func:`open_session`, or one of its own) and closes it after the
objects declared on it.
"""

from __future__ import annotations

import threading
import time
from collections.abc import Callable, Sequence
from typing import Any, NamedTuple

from swarmcal.ros.rmw import (ADMIN_SPACE, DEFAULT_DISTRO, QoS, Entity, attachment, check_distro, parse_attachment,
                              topic_keyexpr, topic_pattern, type_store)

#: rmw_zenoh's default: a Zenoh router on this host (``ros2 run rmw_zenoh_cpp rmw_zenohd``).
DEFAULT_ROUTER = "tcp/localhost:7447"


def open_session(connect: Sequence[str] | None = None, listen: Sequence[str] | None = None):
    """A Zenoh session configured like swarmcal's robots (:func:`~swarmcal.deploy.transport.zenoh_config`),
    connecting to ``connect`` and listening on ``listen``; neither given: the local rmw_zenoh router."""
    import zenoh

    from swarmcal.deploy.transport import zenoh_config

    if not connect and not listen:
        connect = [DEFAULT_ROUTER]
    return zenoh.open(zenoh_config(list(connect or []), list(listen or [])))


def wait_connected(session, timeout: float) -> bool:
    """Wait up to ``timeout`` s for the session to reach a router or a peer; whether it did."""
    deadline = time.monotonic() + timeout
    while True:
        if list(session.info.routers_zid()) or list(session.info.peers_zid()):
            return True
        if time.monotonic() >= deadline:
            return False
        time.sleep(0.02)


class Node:
    """A ROS 2 node on ``session``: its token (``NN``) now, a publisher's with each :meth:`publisher`."""

    def __init__(self, session, name: str = "swarmcal", namespace: str = "/", domain: int = 0,
                 distro: str = DEFAULT_DISTRO, enclave: str = "/"):
        self.session, self.distro = session, check_distro(distro)
        self.entity = Entity(zid=str(session.zid()), node_id=0, entity_id=0, kind="NN", node=name,
                             namespace=namespace, enclave=enclave, domain=domain)
        self._tokens = [session.liveliness().declare_token(self.entity.token())]
        self._next_id = 10
        self.publishers: list[Publisher] = []

    def declare(self, kind: str, topic: str, msgtype: str, qos: QoS) -> Entity:
        """Announce an endpoint (``kind`` MP or MS) of this node; its entity."""
        e = Entity.endpoint(self.entity, self._next_id, kind, topic, msgtype, self.distro, qos)
        self._next_id += 1
        self._tokens.append(self.session.liveliness().declare_token(e.token()))
        return e

    def publisher(self, topic: str, msgtype: str, qos: QoS = QoS()) -> "Publisher":
        pub = Publisher(self, topic, msgtype, qos)
        self.publishers.append(pub)
        return pub

    def close(self) -> None:
        for p in self.publishers:
            p.close()
        for t in self._tokens:
            t.undeclare()
        self._tokens = []


class Publisher:
    """A topic's publisher: ``publish(cdr)`` puts the CDR bytes with the next sequence number, the
    source time (now, or ``source_time_ns``) and the GID. Made by :meth:`Node.publisher`."""

    def __init__(self, node: Node, topic: str, msgtype: str, qos: QoS = QoS()):
        self.topic, self.msgtype = topic, msgtype
        self.entity = node.declare("MP", topic, msgtype, qos)
        self.gid = self.entity.gid
        self.keyexpr = topic_keyexpr(topic, msgtype, self.entity.type_hash, self.entity.domain)
        self._pub = node.session.declare_publisher(self.keyexpr)
        self.sequence = 0

    def publish(self, data: bytes, source_time_ns: int | None = None) -> int:
        """Put ``data`` (CDR with its encapsulation header); the message's sequence number."""
        self.sequence += 1
        stamp = time.time_ns() if source_time_ns is None else source_time_ns
        self._pub.put(bytes(data), attachment=attachment(self.sequence, stamp, self.gid))
        return self.sequence

    def close(self) -> None:
        if self._pub is not None:
            self._pub.undeclare()
            self._pub = None


class Received(NamedTuple):
    """One message a :class:`Subscriber` received: the decoded message, when it arrived (ns since
    the epoch, rmw's ``received_timestamp``), and the publisher's source time (ns), sequence
    number and GID from the attachment."""

    msg: Any
    received_ns: int
    source_time_ns: int
    seq: int
    gid: bytes


class Subscriber:
    """``callback(Received)`` for every message on ``topic`` (type ``msgtype``, e.g.
    ``tf2_msgs/msg/TFMessage``) in ``domain``, decoded with ``decode(cdr_bytes)`` (default: the
    type store of ``distro``). ``node``: also announce the subscription (an ``MS`` token) there.

    Counters (read at any time): ``received`` delivered, ``undecodable`` payloads that did not
    decode, ``bad_attachments`` samples without an rmw_zenoh attachment, ``lost`` messages missing
    from a publisher's sequence numbers (rmw_zenoh's MESSAGE_LOST count), ``callback_errors``
    exceptions raised by ``callback`` (``last_error`` keeps the latest). None raises out of Zenoh's
    callback."""

    def __init__(self, session, topic: str, msgtype: str, callback: Callable[[Received], None],
                 distro: str = DEFAULT_DISTRO, domain: int = 0, decode: Callable[[bytes], Any] | None = None,
                 node: Node | None = None, qos: QoS = QoS()):
        store = type_store(distro)
        self.topic, self.msgtype, self.callback = topic, msgtype, callback
        self.decode = decode or (lambda raw: store.deserialize_cdr(raw, msgtype))
        self.received = self.undecodable = self.bad_attachments = self.lost = self.callback_errors = 0
        self.last_error: BaseException | None = None
        self._last_seq: dict[bytes, int] = {}
        self._lock = threading.Lock()
        self.entity = node.declare("MS", topic, msgtype, qos) if node is not None else None
        self._sub = session.declare_subscriber(topic_pattern(topic, msgtype, domain), self._on_sample)

    def _on_sample(self, sample) -> None:
        now = time.time_ns()
        try:
            seq, source, gid = parse_attachment(sample.attachment.to_bytes() if sample.attachment else b"")
        except ValueError:
            with self._lock:
                self.bad_attachments += 1
            return
        with self._lock:   # it arrived, decodable or not: rmw_zenoh counts the gaps before decoding
            last = self._last_seq.get(gid)
            if last is not None and abs(seq - last) > 1:
                self.lost += abs(seq - last) - 1
            self._last_seq[gid] = seq
        try:
            msg = self.decode(sample.payload.to_bytes())
        except Exception:  # noqa: BLE001 - any decoder error means the same: not this type's CDR
            with self._lock:
                self.undecodable += 1
            return
        with self._lock:
            self.received += 1
        try:
            self.callback(Received(msg, now, source, seq, gid))
        except Exception as exc:  # noqa: BLE001 - the caller's error, kept for it, not Zenoh's
            with self._lock:
                self.callback_errors += 1
                self.last_error = exc

    def stats(self) -> dict[str, int]:
        with self._lock:
            return {"received": self.received, "undecodable": self.undecodable,
                    "bad_attachments": self.bad_attachments, "lost": self.lost,
                    "callback_errors": self.callback_errors}

    def close(self) -> None:
        if self._sub is not None:
            self._sub.undeclare()
            self._sub = None


class Graph:
    """The ROS 2 graph of ``domain`` as rmw_zenoh's graph cache sees it: ``entities`` maps each
    live liveliness token to its :class:`~swarmcal.ros.rmw.Entity`; ``malformed`` counts tokens
    under ``@ros2_lv/<domain>`` that are not rmw_zenoh's. ``on_change(entity, alive)``: called on
    every token that appears or goes. Those alive at the start arrive within ``timeout`` s."""

    def __init__(self, session, domain: int = 0, timeout: float = 2.0,
                 on_change: Callable[[Entity, bool], None] | None = None):
        import zenoh

        self.entities: dict[str, Entity] = {}
        self.malformed = 0
        self._on_change, self._lock = on_change, threading.Lock()
        key = f"{ADMIN_SPACE}/{domain}/**"
        self._sub = session.liveliness().declare_subscriber(
            key, lambda s: self._update(str(s.key_expr), s.kind != zenoh.SampleKind.DELETE))
        for reply in session.liveliness().get(key, timeout=timeout):
            if reply.ok is not None:
                self._update(str(reply.ok.key_expr), True)

    def _update(self, token: str, alive: bool) -> None:
        try:
            entity = Entity.parse(token)
        except ValueError:
            with self._lock:
                self.malformed += 1
            return
        with self._lock:
            if alive:
                self.entities[token] = entity
            else:
                self.entities.pop(token, None)
        if self._on_change is not None:
            try:
                self._on_change(entity, alive)
            except Exception:  # noqa: BLE001 - never into Zenoh's thread
                pass

    def endpoints(self, kind: str, topic: str | None = None) -> list[Entity]:
        with self._lock:
            return [e for e in self.entities.values() if e.kind == kind and topic in (None, e.topic)]

    def publishers(self, topic: str | None = None) -> list[Entity]:
        """The publishers (of ``topic``) alive now."""
        return self.endpoints("MP", topic)

    def subscriptions(self, topic: str | None = None) -> list[Entity]:
        return self.endpoints("MS", topic)

    def nodes(self) -> list[Entity]:
        return self.endpoints("NN")

    def wait_for(self, predicate: Callable[["Graph"], bool], timeout: float) -> bool:
        """Poll ``predicate(self)`` until it holds or ``timeout`` s pass; whether it held."""
        deadline = time.monotonic() + timeout
        while not predicate(self):
            if time.monotonic() >= deadline:
                return False
            time.sleep(0.02)
        return True

    def close(self) -> None:
        if self._sub is not None:
            self._sub.undeclare()
            self._sub = None
