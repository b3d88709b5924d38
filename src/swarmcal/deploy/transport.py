"""How robots exchange message batches: a minimal transport interface, two implementations.

:class:`Transport` moves opaque payloads (the bytes of :mod:`swarmcal.deploy.messages`) between
robot ids. :class:`InProcessNetwork` hands out endpoints sharing in-memory queues (one
process, optional seeded random loss; tests and simulated deployments).
:class:`ZenohTransport` is one robot process on a Zenoh peer-to-peer network: peer mode,
multicast scouting off, explicit TCP (or TLS) endpoints; a batch for ``receiver`` is
published on ``swarmcal/<team>/<receiver>/from/<sender>`` and every robot subscribes to
``swarmcal/<team>/<robot_id>/from/*``. Delivery is best effort: GBP tolerates lost and
stale messages, so ``send`` never blocks long and never raises because a peer is gone.

Presence travels as Zenoh liveliness tokens: :meth:`ZenohTransport.announce` declares
``swarmcal/<team>/<what>/<robot_id>`` (``alive`` while the robot runs, ``done`` once its
replay has ended); Zenoh drops a token when its session closes or its peer disconnects
(a killed process's links close at once), and :meth:`ZenohTransport.watch` reports the
tokens of others appearing and vanishing as :class:`Presence` events.
"""

from __future__ import annotations

import collections
import json
import re
import threading
import time
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass
from typing import Any, Protocol, runtime_checkable

import numpy as np

from swarmcal.deploy.messages import check_robot_id

ZENOH_MISSING = "the Zenoh transport needs the 'zenoh' extra: pip install 'swarmcal[zenoh]'"
KEY_PREFIX = "swarmcal"
_SUFFIX_RE = re.compile(r"[A-Za-z0-9_.-]+(/[A-Za-z0-9_.-]+)*")


@runtime_checkable
class Transport(Protocol):
    """Best-effort, per-pair order-preserving delivery of payloads between robots."""

    robot_id: str

    def send(self, receiver: str, payload: bytes) -> None:
        """Queue ``payload`` for ``receiver``; never blocks long, never raises on a lost peer."""

    def receive(self) -> list[tuple[str, bytes]]:
        """``(sender, payload)`` of everything that arrived since the last call, oldest first."""

    def close(self) -> None:
        """Leave the network; idempotent."""


@dataclass
class TransportStats:
    """Counters of one endpoint; ``send_errors`` are sends the transport refused (Zenoh errors),
    ``receive_overflows`` payloads discarded, oldest first, because ``receive`` was not called."""

    messages_sent: int = 0
    bytes_sent: int = 0
    messages_received: int = 0
    bytes_received: int = 0
    send_errors: int = 0
    receive_overflows: int = 0


class InProcessNetwork:
    """In-memory network of the robots of one process; each message is lost with ``drop_probability``.

    Thread-safe. ``dropped`` counts random losses, ``undeliverable`` messages to robots
    without an open endpoint.
    """

    def __init__(self, drop_probability: float = 0.0, seed: int | None = None) -> None:
        if not 0.0 <= drop_probability <= 1.0:
            raise ValueError(f"drop_probability {drop_probability} is not in [0, 1]")
        self.drop_probability = drop_probability
        self.dropped = 0
        self.undeliverable = 0
        self._rng = np.random.default_rng(seed)
        self._lock = threading.Lock()
        self._endpoints: dict[str, InProcessTransport] = {}

    def endpoint(self, robot_id: str) -> InProcessTransport:
        """A new endpoint for ``robot_id`` (ValueError if one is already open)."""
        check_robot_id(robot_id)
        with self._lock:
            if robot_id in self._endpoints:
                raise ValueError(f"robot {robot_id!r} already has an endpoint")
            ep = self._endpoints[robot_id] = InProcessTransport(self, robot_id)
        return ep

    @property
    def robots(self) -> list[str]:
        """Ids of the open endpoints."""
        with self._lock:
            return sorted(self._endpoints)

    def _deliver(self, sender: str, receiver: str, payload: bytes) -> None:
        with self._lock:
            target = self._endpoints.get(receiver)
            if target is None:
                self.undeliverable += 1
            elif self.drop_probability and self._rng.random() < self.drop_probability:
                self.dropped += 1
            else:
                target._inbox.append((sender, payload))
                target.stats.messages_received += 1
                target.stats.bytes_received += len(payload)

    def _remove(self, robot_id: str) -> None:
        with self._lock:
            self._endpoints.pop(robot_id, None)


class InProcessTransport:
    """One robot's endpoint of an :class:`InProcessNetwork` (get it from ``network.endpoint``)."""

    def __init__(self, network: InProcessNetwork, robot_id: str) -> None:
        self.robot_id = robot_id
        self.stats = TransportStats()
        self._network = network
        self._inbox: collections.deque[tuple[str, bytes]] = collections.deque()
        self._closed = False

    def send(self, receiver: str, payload: bytes) -> None:
        """Deliver ``payload`` to ``receiver``'s inbox unless the network drops it."""
        if self._closed:
            raise RuntimeError(f"transport of {self.robot_id!r} is closed")
        check_robot_id(receiver)
        payload = bytes(payload)
        self.stats.messages_sent += 1
        self.stats.bytes_sent += len(payload)
        self._network._deliver(self.robot_id, receiver, payload)

    def receive(self) -> list[tuple[str, bytes]]:
        """Drain the inbox: ``(sender, payload)`` in arrival order."""
        with self._network._lock:
            out = list(self._inbox)
            self._inbox.clear()
        return out

    def wait_for_peer(self, receiver: str, timeout: float = 0.0) -> bool:
        """Whether ``receiver`` has an open endpoint (waiting up to ``timeout`` s)."""
        deadline = time.monotonic() + timeout
        while receiver not in self._network.robots:
            if time.monotonic() >= deadline:
                return False
            time.sleep(0.01)
        return True

    def close(self) -> None:
        """Leave the network; later messages to this robot are undeliverable."""
        self._closed = True
        self._network._remove(self.robot_id)

    def __enter__(self) -> InProcessTransport:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


@dataclass(frozen=True)
class TLSConfig:
    """PEM file paths for ``tls/host:port`` endpoints.

    ``root_ca_certificate`` verifies the peers we connect to; ``certificate`` /
    ``private_key`` are this robot's, presented on its listeners and, with ``mutual``
    (mTLS: listeners also verify connecting peers against the CA), on its connections.
    """

    root_ca_certificate: str
    certificate: str | None = None
    private_key: str | None = None
    mutual: bool = False


def _zenoh():
    try:
        import zenoh
    except ImportError as e:
        raise ImportError(ZENOH_MISSING) from e
    return zenoh


def zenoh_config(connect: Sequence[str] = (), listen: Sequence[str] = (), tls: TLSConfig | None = None,
                 extra: Mapping[str, Any] | None = None):
    """The ``zenoh.Config`` of a robot: peer mode, no multicast scouting, explicit endpoints.

    Endpoints are locators such as ``tcp/127.0.0.1:7447`` (``tls/...`` with ``tls``).
    Peers that are not up yet are retried in the background (0.25 s doubling to 2 s).
    ``extra`` maps further config paths (``"transport/unicast/max_links"``) to JSON values.
    """
    zenoh = _zenoh()
    entries: dict[str, Any] = {
        "mode": "peer",
        "scouting/multicast/enabled": False,
        "connect/endpoints": list(connect),
        "listen/endpoints": list(listen),
        "connect/retry": {"period_init_ms": 250, "period_max_ms": 2000, "period_increase_factor": 2},
    }
    if tls is not None:
        link = {"root_ca_certificate": tls.root_ca_certificate, "enable_mtls": tls.mutual}
        if tls.certificate is not None:
            link |= {"listen_certificate": tls.certificate, "listen_private_key": tls.private_key}
            if tls.mutual:
                link |= {"connect_certificate": tls.certificate, "connect_private_key": tls.private_key}
        entries["transport/link/tls"] = link
    entries |= dict(extra or {})
    config = zenoh.Config()
    for key, value in entries.items():
        config.insert_json5(key, json.dumps(value))
    return config


def _check_suffix(key_suffix: str) -> None:
    if not _SUFFIX_RE.fullmatch(key_suffix) or key_suffix.split("/")[0] == "from":
        raise ValueError(f"invalid key suffix {key_suffix!r}: want chunks of [A-Za-z0-9_.-], not from/...")


@dataclass(frozen=True)
class Presence:
    """A liveliness token of robot ``robot`` under ``swarmcal/<team>/<what>/`` appeared
    (``present``) or vanished, seen at ``time`` (Unix seconds)."""

    what: str
    robot: str
    present: bool
    time: float


class QueryFailed(RuntimeError):
    """The remote handler of a :meth:`ZenohTransport.query` raised; the message is its error."""


class ZenohTransport:
    """One robot on a Zenoh peer network (``connect`` / ``listen``: endpoint locators).

    Received batches are queued by the subscriber callback (a Zenoh thread) and drained
    by :meth:`receive`; at most ``max_pending`` are kept, the oldest discarded first.
    """

    def __init__(self, robot_id: str, team: str = "default", connect: Sequence[str] = (),
                 listen: Sequence[str] = (), tls: TLSConfig | None = None,
                 extra_config: Mapping[str, Any] | None = None, max_pending: int = 100_000) -> None:
        zenoh = _zenoh()
        self.robot_id = check_robot_id(robot_id)
        self.team = check_robot_id(team)
        self.stats = TransportStats()
        self._zerror = zenoh.ZError
        self._congestion = zenoh.CongestionControl.DROP
        self._lock = threading.Lock()
        self._inbox: collections.deque[tuple[str, bytes]] = collections.deque(maxlen=max_pending)
        self._publishers: dict[str, Any] = {}
        self._handlers: dict[str, Callable[[bytes], bytes]] = {}
        self._queryables: list[Any] = []
        self._tokens: dict[str, Any] = {}
        self._watchers: list[Any] = []
        self._presence: list[Presence] = []
        self._put_kind = zenoh.SampleKind.PUT
        #: payloads waiting when :meth:`receive` was last called (the receive-queue length)
        self.backlog = 0
        self._closed = False
        self._session = zenoh.open(zenoh_config(connect, listen, tls, extra_config))
        self._subscriber = self._session.declare_subscriber(
            self.key(self.robot_id, "from/*"), self._on_sample)

    def key(self, robot_id: str, suffix: str) -> str:
        """``swarmcal/<team>/<robot_id>/<suffix>``."""
        return f"{KEY_PREFIX}/{self.team}/{robot_id}/{suffix}"

    def _on_sample(self, sample) -> None:
        payload = sample.payload.to_bytes()
        sender = str(sample.key_expr).rsplit("/", 1)[-1]
        with self._lock:
            if len(self._inbox) == self._inbox.maxlen:
                self.stats.receive_overflows += 1
            self._inbox.append((sender, payload))
            self.stats.messages_received += 1
            self.stats.bytes_received += len(payload)

    def _publisher(self, receiver: str):
        pub = self._publishers.get(receiver)
        if pub is None:
            check_robot_id(receiver)
            pub = self._publishers[receiver] = self._session.declare_publisher(
                self.key(receiver, f"from/{self.robot_id}"), congestion_control=self._congestion)
        return pub

    def send(self, receiver: str, payload: bytes) -> None:
        """Publish ``payload`` to ``receiver``; dropped (not blocked on) if the link is congested."""
        if self._closed:
            raise RuntimeError(f"transport of {self.robot_id!r} is closed")
        try:
            self._publisher(receiver).put(payload)
        except self._zerror:
            with self._lock:
                self.stats.send_errors += 1
            return
        with self._lock:
            self.stats.messages_sent += 1
            self.stats.bytes_sent += len(payload)

    def receive(self) -> list[tuple[str, bytes]]:
        """Drain what arrived: ``(sender, payload)``, per sender in publication order.

        Poll with a short sleep, not a busy loop: the subscriber callback needs the GIL,
        and a spinning caller delays each delivery by the interpreter's switch interval (5 ms).
        """
        with self._lock:
            out = list(self._inbox)
            self._inbox.clear()
        self.backlog = len(out)
        return out

    def announce(self, what: str) -> None:
        """Declare the liveliness token ``swarmcal/<team>/<what>/<robot_id>``; held until :meth:`close`."""
        check_robot_id(what)
        if what not in self._tokens:
            self._tokens[what] = self._session.liveliness().declare_token(f"{KEY_PREFIX}/{self.team}/{what}/"
                                                                          f"{self.robot_id}")

    def watch(self, what: str) -> None:
        """Report other robots' ``swarmcal/<team>/<what>/*`` tokens (those already there too) to :meth:`presence`."""
        check_robot_id(what)

        def on_token(sample) -> None:
            robot = str(sample.key_expr).rsplit("/", 1)[-1]
            if robot != self.robot_id:
                with self._lock:
                    self._presence.append(Presence(what, robot, sample.kind == self._put_kind, time.time()))

        self._watchers.append(self._session.liveliness().declare_subscriber(
            f"{KEY_PREFIX}/{self.team}/{what}/*", on_token, history=True))

    def presence(self) -> list[Presence]:
        """The token events seen since the last call, oldest first."""
        with self._lock:
            out, self._presence = self._presence, []
        return out

    def wait_for_peer(self, receiver: str, timeout: float = 5.0) -> bool:
        """Whether ``receiver``'s subscriber is known here (waiting up to ``timeout`` s), so that
        :meth:`send` reaches it; use it at start-up, messages sent before are lost."""
        pub = self._publisher(receiver)
        deadline = time.monotonic() + timeout
        while not pub.matching_status.matching:
            if time.monotonic() >= deadline:
                return False
            time.sleep(0.005)
        return True

    def serve(self, key_suffix: str, handler: Callable[[bytes], bytes]) -> None:
        """Answer queries on ``swarmcal/<team>/<robot_id>/<key_suffix>`` with ``handler(query payload)``.

        ``handler`` runs on a Zenoh thread (make it thread-safe); an exception it raises
        is sent back as an error reply. Serving a suffix again replaces its handler.
        """
        _check_suffix(key_suffix)

        def on_query(query) -> None:
            with query:
                try:
                    request = query.payload.to_bytes() if query.payload is not None else b""
                    query.reply(query.key_expr, self._handlers[key_suffix](request))
                except Exception as e:  # noqa: BLE001 -- the querier gets the error, not a Zenoh thread
                    query.reply_err(f"{type(e).__name__}: {e}")

        replacing = key_suffix in self._handlers
        self._handlers[key_suffix] = handler
        if not replacing:
            self._queryables.append(
                self._session.declare_queryable(self.key(self.robot_id, key_suffix), on_query))

    def query(self, robot_id: str, key_suffix: str, timeout: float = 1.0,
              payload: bytes | None = None) -> bytes | None:
        """``robot_id``'s answer on ``key_suffix`` (see :meth:`serve`); None if none within ``timeout`` s.

        Raises :class:`QueryFailed` if the remote handler raised.
        """
        check_robot_id(robot_id)
        _check_suffix(key_suffix)
        for reply in self._session.get(self.key(robot_id, key_suffix), timeout=timeout, payload=payload):
            if reply.ok is not None:
                return reply.ok.payload.to_bytes()
            raise QueryFailed(reply.err.payload.to_bytes().decode(errors="replace"))
        return None

    def close(self) -> None:
        """Undeclare everything and close the session; idempotent."""
        if self._closed:
            return
        self._closed = True
        self._session.close()

    def __enter__(self) -> ZenohTransport:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()
