"""Membership from Zenoh liveliness tokens: a peer that leaves has its edges cut, one that returns has them back."""

from __future__ import annotations

import socket
import time

import numpy as np
import pytest

from swarmcal.deploy.node import InProcessTeam, RobotNode
from swarmcal.deploy.process import Membership
from swarmcal.deploy.transport import Presence
from swarmcal.sim import SimConfig, simulate
from swarmcal.team import SolverConfig

CFG = SolverConfig(iters_per_step=5)


def free_endpoint() -> str:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return f"tcp/127.0.0.1:{s.getsockname()[1]}"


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


def test_leave_and_return_cut_and_restore_edges(ds):
    """Over real Zenoh sessions: b's token goes with its session, a cuts b's edges; b returns, they are back."""
    pytest.importorskip("zenoh")
    from swarmcal.deploy.transport import ZenohTransport

    team = _stepped_team(ds)
    a_node, b_node = team.nodes[0], team.nodes[1]
    assert _batches_from(b_node, a_node), "the fixture must have edges between a and b"
    ea = free_endpoint()
    members = Membership(time.time())

    def settle(want, timeout=5.0):
        return watch_until(members, a, want, timeout)

    with ZenohTransport(a_node.id, listen=[ea]) as a:
        a.watch("alive")
        a.announce("alive")
        b = ZenohTransport(b_node.id, connect=[ea])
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
        with ZenohTransport(b_node.id, connect=[ea]) as b_again:  # b comes back
            b_again.announce("alive")
            assert settle(lambda: b_node.id in members.alive and not members.left)
            a_node.blocked = members.left
            for p in _batches_from(b_node, a_node):
                a_node.receive(b_node.id, p)
            assert a_node.stats.records_applied > applied      # restored
    assert [e["event"] for e in members.events if e["robot"] == b_node.id] == ["join", "leave", "join"]
