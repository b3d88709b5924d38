"""Tests of swarmcal.deploy.transport: the in-process network and Zenoh on loopback (in-process and
across processes), queryables, vanished peers, TLS. Every wait has a deadline."""

from __future__ import annotations

import importlib.util
import os
import shutil
import socket
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from swarmcal.deploy.messages import EdgeRecords, MessageKind, VarKind, decode_batch, encode_batch
from swarmcal.deploy.transport import InProcessNetwork, QueryFailed, TLSConfig, Transport, ZENOH_MISSING, ZenohTransport, zenoh_config

pytestmark = pytest.mark.timeout(60)
needs_zenoh = pytest.mark.skipif(importlib.util.find_spec("zenoh") is None, reason="zenoh not installed")
SRC = str(Path(__file__).resolve().parents[1] / "src")


def free_endpoint(scheme: str = "tcp") -> str:
    """A loopback locator on a port the OS just handed out."""
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return f"{scheme}/127.0.0.1:{s.getsockname()[1]}"


def wait_receive(t: Transport, n: int, timeout: float = 5.0) -> list[tuple[str, bytes]]:
    """Poll ``t.receive()`` until ``n`` messages arrived or ``timeout`` s passed."""
    got: list[tuple[str, bytes]] = []
    deadline = time.monotonic() + timeout
    while len(got) < n and time.monotonic() < deadline:
        got += t.receive()
        time.sleep(0.002)
    return got


def batch(sender: str, receiver: str, iteration: int) -> bytes:
    """A small real batch: 3 R^3 records."""
    rng = np.random.default_rng(iteration)
    rec = EdgeRecords(VarKind.R3, np.arange(3) + 10 * iteration, rng.normal(size=(3, 3)),
                      rng.normal(size=(3, 3)), np.broadcast_to(np.eye(3), (3, 3, 3)))
    return encode_batch(MessageKind.F2V, sender, receiver, iteration, np.zeros(3), [rec])


# --- in-process network -------------------------------------------------------------------------

def test_in_process_delivery_order_and_counters():
    net = InProcessNetwork()
    a, b, c = (net.endpoint(r) for r in ("a", "b", "c"))
    assert isinstance(a, Transport) and net.robots == ["a", "b", "c"]
    for i in range(5):
        a.send("b", bytes([i]))
        c.send("b", bytes([100 + i]))
    got = b.receive()
    assert got == [(s, bytes([i + (100 if s == "c" else 0)])) for i in range(5) for s in ("a", "c")]
    assert b.receive() == []
    assert (a.stats.messages_sent, a.stats.bytes_sent) == (5, 5)
    assert (b.stats.messages_received, b.stats.bytes_received) == (10, 10)
    with pytest.raises(ValueError, match="already has an endpoint"):
        net.endpoint("a")
    with pytest.raises(ValueError, match="robot id"):
        a.send("b/from/x", b"")


def test_in_process_lost_peers_never_raise():
    net = InProcessNetwork()
    a, b = net.endpoint("a"), net.endpoint("b")
    assert a.wait_for_peer("b") and not a.wait_for_peer("nobody", timeout=0.05)
    b.close()
    a.send("b", b"x")
    a.send("nobody", b"x")
    assert net.undeliverable == 2 and net.robots == ["a"]
    with pytest.raises(RuntimeError, match="closed"):
        b.send("a", b"x")
    assert net.endpoint("b").receive() == []  # a robot can rejoin under its id


def test_in_process_drop_probability_statistics():
    p, n = 0.3, 20_000

    def run(seed: int) -> list[int]:
        net = InProcessNetwork(drop_probability=p, seed=seed)
        a, b = net.endpoint("a"), net.endpoint("b")
        for i in range(n):
            a.send("b", i.to_bytes(4, "little"))
        assert net.dropped + b.stats.messages_received == n
        return [int.from_bytes(m, "little") for _, m in b.receive()]

    got = run(seed=1)
    sigma = np.sqrt(p * (1 - p) / n)
    assert abs(len(got) / n - (1 - p)) < 4 * sigma
    assert got == sorted(got)  # order preserved among the survivors
    assert run(seed=1) == got and run(seed=2) != got  # seeded
    net = InProcessNetwork(drop_probability=1.0)
    a, b = net.endpoint("a"), net.endpoint("b")
    a.send("b", b"x")
    assert b.receive() == [] and net.dropped == 1
    with pytest.raises(ValueError):
        InProcessNetwork(drop_probability=1.5)


# --- Zenoh --------------------------------------------------------------------------------------

def test_missing_zenoh_gives_a_clear_error(monkeypatch):
    monkeypatch.setitem(sys.modules, "zenoh", None)
    with pytest.raises(ImportError, match=r"pip install 'swarmcal\[zenoh\]'") as e:
        ZenohTransport("a")
    assert str(e.value) == ZENOH_MISSING


@needs_zenoh
def test_zenoh_config():
    tls = TLSConfig("/ca.pem", "/node.pem", "/node.key", mutual=True)
    cfg = zenoh_config(["tcp/127.0.0.1:1"], ["tcp/127.0.0.1:2"], tls, {"transport/unicast/max_links": 2})
    assert cfg.get_json("mode") == '"peer"'
    assert cfg.get_json("scouting/multicast/enabled") == "false"
    assert cfg.get_json("connect/endpoints") == '["tcp/127.0.0.1:1"]'
    assert cfg.get_json("listen/endpoints") == '["tcp/127.0.0.1:2"]'
    assert cfg.get_json("transport/unicast/max_links") == "2"
    assert '"connect_private_key":"/node.key"' in cfg.get_json("transport/link/tls")


@needs_zenoh
def test_zenoh_two_sessions_in_one_process():
    ea, eb = free_endpoint(), free_endpoint()
    with ZenohTransport("a", team="t1", listen=[ea], connect=[eb]) as a, \
            ZenohTransport("b", team="t1", listen=[eb], connect=[ea]) as b:
        assert isinstance(a, Transport)
        assert a.wait_for_peer("b") and b.wait_for_peer("a")
        payloads = [batch("a", "b", i) for i in range(3)] + [b"\x00" * 200_000]  # large: fragmented
        for p in payloads:
            a.send("b", p)
        got = wait_receive(b, len(payloads))
        assert got == [("a", p) for p in payloads]
        msg = decode_batch(got[0][1], expected_receiver="b", expected_sender=got[0][0])
        assert msg.iteration == 0 and len(msg) == 3
        assert a.receive() == []
        assert (a.stats.messages_sent, a.stats.bytes_sent) == (4, sum(map(len, payloads)))
        assert (b.stats.messages_received, b.stats.bytes_received) == (4, sum(map(len, payloads)))
        with ZenohTransport("a", team="t2", connect=[ea]) as other_team:  # same id, other team: isolated
            assert not other_team.wait_for_peer("b", timeout=0.3)


@needs_zenoh
def test_zenoh_queryable():
    ea = free_endpoint()
    with ZenohTransport("a", listen=[ea]) as a, ZenohTransport("b", connect=[ea]) as b:
        assert b.wait_for_peer("a")
        b.serve("estimate", lambda request: b"estimate of b for " + request)
        b.serve("broken", lambda request: 1 // 0)
        deadline = time.monotonic() + 5
        answer = None
        while answer is None and time.monotonic() < deadline:  # the declaration travels first
            answer = a.query("b", "estimate", timeout=1.0, payload=b"a")
        assert answer == b"estimate of b for a"
        b.serve("estimate", lambda request: b"replaced")
        assert a.query("b", "estimate") == b"replaced"
        with pytest.raises(QueryFailed, match="ZeroDivisionError"):
            a.query("b", "broken")
        assert a.query("b", "absent", timeout=0.2) is None
        assert a.query("nobody", "estimate", timeout=0.2) is None
        with pytest.raises(ValueError, match="suffix"):
            b.serve("from/x", lambda request: b"")
        with pytest.raises(ValueError, match="suffix"):
            a.query("b", "*")


@needs_zenoh
def test_zenoh_vanished_peer_does_not_make_send_raise():
    ea, eb = free_endpoint(), free_endpoint()
    a = ZenohTransport("a", listen=[ea], connect=[eb])
    b = ZenohTransport("b", listen=[eb], connect=[ea])
    assert a.wait_for_peer("b")
    b.close()
    b.close()
    t0 = time.monotonic()
    for i in range(100):
        a.send("b", batch("a", "b", i))
        a.send("never-existed", b"x")
    assert time.monotonic() - t0 < 1.0
    assert a.stats.send_errors == 0
    with pytest.raises(RuntimeError, match="closed"):
        b.send("a", b"x")
    a.close()


CHILD = r"""
import sys, time
from swarmcal.deploy.transport import ZenohTransport
team, listen, connect = sys.argv[1:4]
with ZenohTransport("child", team=team, listen=[listen], connect=[connect]) as t:
    t.serve("estimate", lambda request: b"child estimate")
    deadline = time.monotonic() + 20
    done = False
    while not done and time.monotonic() < deadline:
        for sender, payload in t.receive():
            done = payload == b"bye"
            if not done:
                t.send(sender, payload[::-1])
        time.sleep(0.002)
sys.exit(0 if done else 1)
"""


@needs_zenoh
def test_zenoh_separate_processes():
    ep, ec = free_endpoint(), free_endpoint()
    env = dict(os.environ, PYTHONPATH=os.pathsep.join([SRC, os.environ.get("PYTHONPATH", "")]))
    child = subprocess.Popen([sys.executable, "-c", CHILD, "tp", ec, ep], env=env)
    try:
        with ZenohTransport("parent", team="tp", listen=[ep]) as parent:
            assert parent.wait_for_peer("child", timeout=20), "child never subscribed"
            payloads = [batch("parent", "child", i) for i in range(5)]
            for p in payloads:
                parent.send("child", p)
            assert wait_receive(parent, 5) == [("child", p[::-1]) for p in payloads]
            assert parent.query("child", "estimate", timeout=2.0) == b"child estimate"
            parent.send("child", b"bye")
            assert child.wait(timeout=10) == 0
            parent.send("child", b"after the child exited")  # the peer is gone: no exception
            assert parent.stats.send_errors == 0
    finally:
        if child.poll() is None:
            child.kill()
            child.wait(timeout=5)


def make_certificates(d: Path, name: str) -> TLSConfig:
    """A CA and a node certificate for 127.0.0.1 signed by it, under ``d/name*``."""
    def ssl(*args: str) -> None:
        subprocess.run(["openssl", *args], check=True, capture_output=True, timeout=30)

    ca, key, csr, cert, ext = (str(d / f"{name}{s}") for s in ("-ca.pem", ".key", ".csr", ".pem", ".cnf"))
    Path(ext).write_text("subjectAltName=IP:127.0.0.1\nbasicConstraints=CA:FALSE\n"
                         "extendedKeyUsage=serverAuth,clientAuth\n")
    ssl("req", "-x509", "-newkey", "rsa:2048", "-nodes", "-keyout", f"{ca}.key", "-out", ca, "-days", "2",
        "-subj", f"/CN={name}-ca", "-addext", "basicConstraints=critical,CA:TRUE",
        "-addext", "keyUsage=critical,keyCertSign")
    ssl("req", "-newkey", "rsa:2048", "-nodes", "-keyout", key, "-out", csr, "-subj", "/CN=127.0.0.1")
    ssl("x509", "-req", "-in", csr, "-CA", ca, "-CAkey", f"{ca}.key", "-CAcreateserial", "-out", cert,
        "-days", "2", "-extfile", ext)
    return TLSConfig(ca, cert, key, mutual=True)


@needs_zenoh
@pytest.mark.skipif(shutil.which("openssl") is None, reason="openssl not installed")
def test_zenoh_mutual_tls(tmp_path):
    team, stranger = make_certificates(tmp_path, "team"), make_certificates(tmp_path, "stranger")
    ea = free_endpoint("tls")
    with ZenohTransport("a", listen=[ea], tls=team) as a, ZenohTransport("b", connect=[ea], tls=team) as b:
        assert b.wait_for_peer("a")
        b.send("a", b"secret")
        assert wait_receive(a, 1) == [("b", b"secret")]
        with ZenohTransport("c", connect=[ea], tls=stranger) as c:  # certificate of another CA
            assert not c.wait_for_peer("a", timeout=1.0)
            assert not a.wait_for_peer("c", timeout=0.1)
