"""Membership from Zenoh liveliness tokens: a peer that leaves has its edges cut, one that returns has them back.

The tests over real Zenoh sessions run on plain TCP and on mutual TLS with the access control on
(certificates of a team CA made here, :mod:`swarmcal.deploy.security`), as ``swarmcal robot --tls`` runs.
"""

from __future__ import annotations

import select
import signal
import socket
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from swarmcal.deploy.node import InProcessTeam, RobotNode
from swarmcal.deploy.process import Membership
from swarmcal.deploy.transport import Presence
from swarmcal.sim import SimConfig, simulate
from swarmcal.team import SolverConfig

CFG = SolverConfig(iters_per_step=5)
pytestmark = pytest.mark.timeout(90)
ROSTER = ("r000", "r001", "r002")


def free_endpoint(scheme: str = "tcp") -> str:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return f"{scheme}/127.0.0.1:{s.getsockname()[1]}"


@pytest.fixture(scope="module")
def keys(tmp_path_factory) -> Path:
    """A team CA and certificates for the robots these tests use (``swarmcal keys init`` / ``issue``)."""
    pytest.importorskip("cryptography")
    from swarmcal.deploy.security import init_ca, issue_robot

    d = tmp_path_factory.mktemp("keys") / "team"
    init_ca(d, "default")
    for r in ROSTER:
        issue_robot(d, r)
    return d


@pytest.fixture(params=["tcp", "tls"])
def scheme(request) -> str:
    pytest.importorskip("zenoh")
    return request.param


def link(robot: str, scheme: str, keys: Path, **endpoints):
    """A robot's ZenohTransport as ``swarmcal robot`` opens it: over ``tls`` with its certificate and
    the access control of the team r000-r002 (:func:`~swarmcal.deploy.security.secure_link`)."""
    from swarmcal.deploy.security import secure_link
    from swarmcal.deploy.transport import ZenohTransport

    tls, acl = secure_link(keys, "default", robot, ROSTER) if scheme == "tls" else (None, None)
    return ZenohTransport(robot, connect=endpoints.get("connect", []), listen=endpoints.get("listen", []),
                          tls=tls, extra_config=acl)


@pytest.fixture(scope="module")
def ds():
    return simulate(SimConfig(robots=3, steps=4, seed=2))


def _stepped_team(ds) -> InProcessTeam:
    team = InProcessTeam(ds, CFG)
    for t in range(ds.steps + 1):
        for node in team.nodes:
            node.add_step(t)
    team.iterate(3)
    return team


def watch_until(members: Membership, link, want, timeout: float = 5.0) -> bool:
    """Apply ``link``'s presence events to ``members`` until ``want()`` holds (True) or ``timeout`` s pass."""
    deadline = time.monotonic() + timeout
    while True:
        members.update(link.presence())
        if want():
            return True
        if time.monotonic() >= deadline:
            return False
        time.sleep(0.02)


def _batches_from(sender: RobotNode, receiver: RobotNode) -> list[bytes]:
    return [p for r, p in sender.outgoing(time.time_ns()) if r == receiver.id]


def test_membership_events_without_a_fixed_team():
    m = Membership(start=100.0)
    assert m.peers_finished() and m.settled(3.0, now=103.0)   # nobody seen: nobody waited for
    m.update([Presence("alive", "b", False, 100.5)])           # never seen: not a leave
    assert m.left == set() and m.events == []
    m.update([Presence("alive", "b", True, 101.0), Presence("alive", "c", True, 101.5)])
    assert m.alive == {"b", "c"} and not m.peers_finished() and not m.settled(0.0)
    assert m.replaying("b") and not m.replaying("d")
    m.update([Presence("done", "b", True, 102.0), Presence("alive", "c", False, 103.0)])
    assert m.left == {"c"} and m.peers_finished() and not m.replaying("b")
    assert not m.settled(3.0, now=105.9) and m.settled(3.0, now=106.0)   # settled since the last event
    m.update([Presence("alive", "c", True, 104.0)])
    assert m.left == set() and not m.peers_finished() and not m.settled(0.0)
    assert [(e["robot"], e["event"], e["t_s"]) for e in m.events] == [
        ("b", "join", 1.0), ("c", "join", 1.5), ("c", "leave", 3.0), ("c", "join", 4.0)]


def _records_to(sender: RobotNode, receiver: RobotNode) -> int:
    from swarmcal.deploy.messages import decode_batch

    return sum(len(decode_batch(p)) for p in _batches_from(sender, receiver))


def test_a_returning_peer_is_sent_every_record_again(ds):
    """A node sends only changed records; for a peer that came back (maybe restarted from an older
    state, having lost what it got since) ``resend`` makes the next iteration send it all of them."""
    from swarmcal.team import split_edge_id

    team = _stepped_team(ds)
    a, b, c = team.nodes

    def edges(peer: RobotNode) -> int:   # a's boundary edges with peer, both directions
        rb, ob = a.graph.batches["range_bearing"], a.graph.batches["observed_by"]
        return int((split_edge_id(rb.tag[: rb.n])[2] == peer.i).sum() + (split_edge_id(ob.tag[: ob.n])[1] == peer.i).sum())

    every_b, every_c = edges(b), edges(c)
    team.iterate(40)                                               # converged: little changes
    a.iterate()
    assert _records_to(a, b) < every_b and _records_to(a, c) < every_c
    a.resend({b.id})
    a.iterate()
    assert _records_to(a, b) == every_b and _records_to(a, c) < every_c


def test_leave_and_return_cut_and_restore_edges(ds, scheme, keys):
    """Over real Zenoh sessions: b's token goes with its session, a cuts b's edges; b returns, they are back."""
    team = _stepped_team(ds)
    a_node, b_node = team.nodes[0], team.nodes[1]
    assert _batches_from(b_node, a_node), "the fixture must have edges between a and b"
    ea = free_endpoint(scheme)
    members = Membership(time.time())

    def settle(want, timeout=10.0):
        return watch_until(members, a, want, timeout)

    with link(a_node.id, scheme, keys, listen=[ea]) as a:
        a.watch("alive")
        a.announce("alive")
        b = link(b_node.id, scheme, keys, connect=[ea])
        b.announce("alive")
        assert settle(lambda: b_node.id in members.alive)
        b.close()                                              # b leaves (or dies): its token vanishes
        assert settle(lambda: b_node.id in members.left)
        a_node.blocked = members.left
        before = {n: st.values[: st.n].copy() for n, st in a_node.graph.stores.items()}
        drops = a_node.stats.injected_drops
        for p in _batches_from(b_node, a_node):
            a_node.receive(b_node.id, p)
        assert a_node.stats.injected_drops > drops            # cut: nothing of b's is applied
        for n, st in a_node.graph.stores.items():
            np.testing.assert_array_equal(st.values[: st.n], before[n])
        applied = a_node.stats.records_applied
        with link(b_node.id, scheme, keys, connect=[ea]) as b_again:  # b comes back
            b_again.announce("alive")
            assert settle(lambda: b_node.id in members.alive and not members.left)
            a_node.blocked = members.left
            for p in _batches_from(b_node, a_node):
                a_node.receive(b_node.id, p)
            assert a_node.stats.records_applied > applied      # restored
    assert [e["event"] for e in members.events if e["robot"] == b_node.id] == ["join", "leave", "join"]


#: a robot in its own process, its link opened as :func:`link` does: announces itself, watches the
#: others' tokens, prints who it sees alive (a line per change); killed, it never closes its session
_ROBOT = """
import sys, time
from swarmcal.deploy.security import secure_link
from swarmcal.deploy.transport import ZenohTransport
robot, scheme, keys, roster, *connect = sys.argv[1:]
tls, acl = secure_link(keys, "default", robot, roster.split(",")) if scheme == "tls" else (None, None)
with ZenohTransport(robot, connect=connect, tls=tls, extra_config=acl) as me:
    me.watch("alive")
    me.announce("alive")
    alive, seen = set(), None
    while True:
        for ev in me.presence():
            (alive.add if ev.present else alive.discard)(ev.robot)
        if alive != seen:
            seen = set(alive)
            print(" ".join(sorted(seen)), flush=True)
        time.sleep(0.02)
"""


def _sees(proc: subprocess.Popen, want: set[str], timeout: float = 45.0) -> bool:
    """Whether ``proc`` (running :data:`_ROBOT`) reports seeing exactly ``want`` alive within ``timeout`` s."""
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        ready, _, _ = select.select([proc.stdout], [], [], max(deadline - time.monotonic(), 0))
        if not ready:
            break
        line = proc.stdout.readline()
        if not line:
            return False   # it ended
        if set(line.split()) == want:
            return True
    return False


def test_a_late_joiner_is_seen_and_sees_the_team_and_a_killed_robot_leaves(scheme, keys):
    """r000 and r001 are up; r002 joins late in its own process, connecting to both (as ``swarm`` connects
    each robot to the earlier ones): both see it join and it sees both (the tokens already there).
    Killed (SIGKILL: no goodbye, its session never closed), it leaves: both see its token go, only its."""
    e0, e1 = free_endpoint(scheme), free_endpoint(scheme)
    members = {"r000": Membership(time.time()), "r001": Membership(time.time())}
    with link("r000", scheme, keys, listen=[e0]) as r0, link("r001", scheme, keys, listen=[e1], connect=[e0]) as r1:
        links = {"r000": r0, "r001": r1}
        for r in links.values():
            r.watch("alive")
            r.announce("alive")

        def everyone(want) -> bool:
            return all(watch_until(members[r], links[r], lambda r=r: want(members[r]), 10.0) for r in links)

        assert everyone(lambda m: len(m.alive) == 1)
        for life in range(2):   # joins late, is killed; restarted, joins again, is killed again
            late = subprocess.Popen([sys.executable, "-c", _ROBOT, "r002", scheme, str(keys), ",".join(ROSTER), e0, e1],
                                    stdout=subprocess.PIPE, text=True)
            try:
                assert _sees(late, {"r000", "r001"}), f"r002 sees the team (life {life})"
                assert everyone(lambda m: "r002" in m.alive), f"the team sees r002 (life {life})"
                late.send_signal(signal.SIGKILL)
                late.wait(10)
                assert everyone(lambda m: "r002" in m.left), f"the team sees r002 killed (life {life})"
            finally:
                late.kill()
                late.wait()
                late.stdout.close()
        for r, m in members.items():
            assert m.alive == {"r000", "r001"} - {r} and m.left == {"r002"}
            assert [e["event"] for e in m.events if e["robot"] == "r002"] == ["join", "leave"] * 2
