"""Only the team talks to the team: keys, mutual TLS, access control, forged senders, replays, the roster.

Refusals on the wire use real Zenoh sessions on loopback (the message never arrives);
"changes nothing, bit for bit" drives RobotNode objects deterministically in-process.
"""

from __future__ import annotations

import json
import socket
import stat
import time
from pathlib import Path

import numpy as np
import pytest

from swarmcal.cli import main
from swarmcal.deploy.node import InProcessTeam, MAX_CLOCK_SKEW_NS
from swarmcal.deploy.swarm import launch_swarm
from swarmcal.io import write_dataset
from swarmcal.deploy.messages import EdgeRecords, VarKind, decode_batch, encode_batch
from swarmcal.team import SolverConfig
from swarmcal.deploy.security import Roster, access_control, fingerprint, init_ca, issue_robot, make_roster, read_roster, robot_tls, write_roster
from swarmcal.sim import SimConfig, simulate
from swarmcal.deploy.transport import TLSConfig, ZenohTransport, zenoh_config

zenoh = pytest.importorskip("zenoh")
x509 = pytest.importorskip("cryptography.x509")

pytestmark = pytest.mark.timeout(60)
CFG = SolverConfig(iters_per_step=10)
TEAM = "blue"
VICTIM, PEER, MEMBER, OUTSIDER = "r000", "r001", "r002", "r003"  # OUTSIDER: team CA, not on the roster


@pytest.fixture(scope="module")
def ds():
    return simulate(SimConfig(robots=3, steps=5, seed=1))


@pytest.fixture(scope="module")
def keys(tmp_path_factory) -> Path:
    d = tmp_path_factory.mktemp("keys") / "team"
    init_ca(d, TEAM)
    for r in (VICTIM, PEER, MEMBER, OUTSIDER):
        issue_robot(d, r)
    return d


@pytest.fixture(scope="module")
def stranger(tmp_path_factory) -> TLSConfig:
    """Another CA's certificate that claims to be PEER."""
    d = tmp_path_factory.mktemp("keys") / "stranger"
    init_ca(d, TEAM)
    issue_robot(d, PEER)
    return robot_tls(d, PEER)


def free_endpoint(scheme: str) -> str:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return f"{scheme}/127.0.0.1:{s.getsockname()[1]}"


def drain(t: ZenohTransport, seconds: float) -> list[tuple[str, bytes]]:
    got: list[tuple[str, bytes]] = []
    deadline = time.monotonic() + seconds
    while time.monotonic() < deadline:
        got += t.receive()
        time.sleep(0.005)
    return got + t.receive()


def stores(node) -> dict[str, np.ndarray]:
    return {n: s.values[: s.n].copy() for n, s in node.graph.stores.items()}


def assert_same(a: dict[str, np.ndarray], b: dict[str, np.ndarray]) -> None:
    assert a.keys() == b.keys()
    for n in a:
        np.testing.assert_array_equal(a[n], b[n])


def warm_team(ds, k: int = 5) -> InProcessTeam:
    team = InProcessTeam(ds, CFG)
    for t in range(ds.steps + 1):
        for node in team.nodes:
            node.add_step(t)
    team.iterate(k)
    return team


def poison(team: InProcessTeam, sender: str, receiver: str) -> bytes:
    """A well-formed batch ``sender`` -> ``receiver`` whose values are far off (fresh stamp)."""
    payload = next(p for r, p in team.nodes[team.ds.robots.index(sender)].outgoing(time.time_ns()) if r == receiver)
    b = decode_batch(payload)
    rec = b.records[VarKind.R3]
    bad = EdgeRecords(VarKind.R3, rec.edge_id, rec.point + 5.0, rec.eta * 50.0 + 1.0, rec.lam * 50.0)
    return encode_batch(b.kind, sender, receiver, time.time_ns(), b.position, [bad])


# --- keys and roster ----------------------------------------------------------------------------

def test_keys_cli(tmp_path, capsys):
    d = tmp_path / "k"
    assert main(["keys", "init", "--team", TEAM, "--dir", str(d)]) == 0
    assert main(["keys", "issue", "r007", "--dir", str(d), "--host", "10.1.2.3", "--host", "robot7.lan"]) == 0
    assert "sha256" in capsys.readouterr().out
    for name in ("ca.key", "r007.key"):
        assert stat.S_IMODE((d / name).stat().st_mode) == 0o600
    ca = x509.load_pem_x509_certificate((d / "ca.pem").read_bytes())
    cert = x509.load_pem_x509_certificate((d / "r007.pem").read_bytes())
    cert.verify_directly_issued_by(ca)
    assert cert.subject.get_attributes_for_oid(x509.NameOID.COMMON_NAME)[0].value == "r007"
    san = cert.extensions.get_extension_for_class(x509.SubjectAlternativeName).value
    assert {str(v) for v in san.get_values_for_type(x509.IPAddress)} == {"127.0.0.1", "10.1.2.3"}
    assert set(san.get_values_for_type(x509.DNSName)) == {"localhost", "robot7.lan"}
    assert main(["keys", "init", "--team", TEAM, "--dir", str(d)]) == 2  # never overwrites the CA
    assert main(["keys", "issue", "bad/id", "--dir", str(d)]) == 2


def test_roster_round_trip_and_pins(keys, tmp_path):
    roster = make_roster(TEAM, [VICTIM, PEER], keys)
    write_roster(roster, tmp_path / "roster.json")
    back = read_roster(tmp_path / "roster.json")
    assert back == roster and back.robots[PEER] == fingerprint(keys / f"{PEER}.pem")
    back.check_certificate(PEER, keys / f"{PEER}.pem")
    with pytest.raises(ValueError, match="pinned"):
        back.check_certificate(PEER, keys / f"{MEMBER}.pem")
    with pytest.raises(ValueError, match="not on the roster"):
        back.check_certificate(MEMBER, keys / f"{MEMBER}.pem")
    Roster(TEAM, {PEER: None}).check_certificate(PEER, keys / f"{MEMBER}.pem")  # not pinned: CA only
    (tmp_path / "bad.json").write_text(json.dumps({"team": TEAM, "robots": [{"id": "a/b"}]}))
    with pytest.raises(ValueError):
        read_roster(tmp_path / "bad.json")


# --- processes: mutual TLS converges as plain TCP ----------------------------------------------

@pytest.mark.timeout(180)   # two 3-process swarms; over a minute on a loaded machine
def test_three_robots_over_mutual_tls_match_plain_tcp(ds, keys, tmp_path):
    write_dataset(ds, tmp_path / "ds")
    args = ["--team", TEAM, "--rate", "10", "--settle", "4", "--iters-per-step", "10", "--final-iters", "0"]
    plain, _ = launch_swarm(tmp_path / "ds", tmp_path / "tcp", args, timeout=60, team=TEAM)
    tls, stats = launch_swarm(tmp_path / "ds", tmp_path / "tls", args, timeout=60, tls_dir=keys, team=TEAM)
    roster = read_roster(tmp_path / "tls" / "roster.json")
    assert roster.robots == {r: fingerprint(keys / f"{r}.pem") for r in ds.robots}
    assert all(s["records_applied"] > 0 for s in stats)
    assert all(s["invalid_batches"] == s["forged_senders"] == s["unknown_senders"] == 0 for s in stats)
    np.testing.assert_allclose(tls.poses[..., :3, 3], plain.poses[..., :3, 3], atol=2e-3)
    np.testing.assert_allclose(tls.t_BM, plain.t_BM, atol=2e-3)


@pytest.mark.timeout(240)
def test_robot_processes_over_mutual_tls_see_a_late_joiner_and_a_killed_robot(keys, tmp_path):
    """``swarm --tls``: PEER starts late (``--start-delay``), MEMBER is killed (SIGKILL) and restarted
    from its state; under the access control each robot sees the others join, the killed one leave
    and come back, as over plain TCP (``test_faults``), and the team ends with every step."""
    from swarmcal.deploy.swarm import parse_fault, run_swarm

    # 40 s of replay at a leisurely pace (20 iterations a second): the killed robot must be back before its
    # peers end, and a restart takes seconds (40 with the load average at 30 on 2 cores)
    ds = simulate(SimConfig(robots=3, steps=40, seed=3))
    write_dataset(ds, tmp_path / "ds")
    run = run_swarm(tmp_path / "ds", tmp_path / "out", SolverConfig(iters_per_step=10, final_iters=100),
                    ["--team", TEAM, "--rate", "1", "--period", "0.05", "--settle", "3"],
                    [parse_fault(f"kill:{MEMBER}@1+1")],
                    timeout=200, per_robot={PEER: ["--start-delay", "2"]}, tls_dir=keys, team=TEAM)
    assert [d["fault"] for d in run.down[MEMBER]] == ["kill"] and run.down[MEMBER][0]["to_s"] is not None
    stats = {s["robot"]: s for s in run.robots}
    events = {r: [(e["robot"], e["event"]) for e in s["membership"]] for r, s in stats.items()}
    for r in (VICTIM, PEER):
        assert [e for e in events[r] if e[0] == MEMBER] == [(MEMBER, "join"), (MEMBER, "leave"), (MEMBER, "join")], events
    assert (PEER, "join") in events[VICTIM] and (VICTIM, "join") in events[PEER]
    assert {VICTIM, PEER} <= {robot for robot, _ in events[MEMBER]}   # the restarted robot sees the team
    assert all(s["steps_added"] == ds.steps + 1 and s["records_applied"] > 0 for s in run.robots)
    assert all(s["invalid_batches"] == s["forged_senders"] == s["unknown_senders"] == 0 for s in run.robots)


def test_robot_refuses_unpinned_certificate_and_plain_endpoints(ds, keys, tmp_path, capsys):
    write_dataset(ds, tmp_path / "ds")
    write_roster(Roster(TEAM, {VICTIM: fingerprint(keys / f"{PEER}.pem")}), tmp_path / "roster.json")
    base = ["robot", str(tmp_path / "ds"), "--id", VICTIM, "--out", str(tmp_path / "out"),
            "--team", TEAM, "--tls", str(keys)]
    assert main([*base, "--roster", str(tmp_path / "roster.json"), "--listen", free_endpoint("tls")]) == 2
    assert "pinned" in capsys.readouterr().err
    assert main([*base, "--listen", free_endpoint("tcp")]) == 2
    assert "tls/" in capsys.readouterr().err


# --- the wire: Zenoh refuses strangers and forged prefixes -------------------------------------

def team_transport(keys: Path, robot: str, roster: list[str], **kw) -> ZenohTransport:
    return ZenohTransport(robot, team=TEAM, tls=robot_tls(keys, robot),
                          extra_config={"access_control": access_control(TEAM, robot, roster)}, **kw)


def key(receiver: str, sender: str) -> str:
    return f"swarmcal/{TEAM}/{receiver}/from/{sender}"


def test_no_certificate_or_other_ca_cannot_connect(ds, keys, stranger):
    """A plain TCP peer, a TLS peer without a certificate and one with another CA's certificate
    (claiming to be PEER) reach nothing; PEER itself, on the same listener, gets through."""
    roster = list(ds.robots)
    ev = free_endpoint("tls")
    no_cert = TLSConfig(str(keys / "ca.pem"))
    with team_transport(keys, VICTIM, roster, listen=[ev]) as victim, \
            team_transport(keys, PEER, roster, connect=[ev]) as peer:
        assert peer.wait_for_peer(VICTIM)
        attackers = [zenoh.open(zenoh_config(connect=[ev.replace("tls/", "tcp/")])),
                     zenoh.open(zenoh_config(connect=[ev], tls=no_cert)),
                     zenoh.open(zenoh_config(connect=[ev], tls=stranger))]
        try:
            pubs = [s.declare_publisher(key(VICTIM, PEER)) for s in attackers]
            for i in range(50):
                for p in pubs:
                    p.put(b"attack")
                peer.send(VICTIM, b"hello %d" % i)
                time.sleep(0.02)
            assert not any(p.matching_status.matching for p in pubs)  # never saw the victim's subscriber
        finally:
            for s in attackers:
                s.close()
        got = drain(victim, 0.3)
    assert got == [(PEER, b"hello %d" % i) for i in range(50)]


def test_access_control_refuses_a_member_publishing_under_another_prefix(ds, keys):
    """MEMBER (valid certificate) puts a potent batch on VICTIM's inbox under PEER's prefix: refused
    by the victim's access control, while MEMBER's puts under its own prefix arrive. MEMBER cannot
    subscribe to PEER's inbox either; OUTSIDER (team CA, not on the roster) gets nothing through."""
    roster = list(ds.robots)
    clean, dirty, poisoned = warm_team(ds), warm_team(ds), warm_team(ds)
    forged = poison(dirty, PEER, VICTIM)
    ev = free_endpoint("tls")
    with team_transport(keys, VICTIM, roster, listen=[ev]) as victim, \
            team_transport(keys, PEER, roster, connect=[ev]) as peer:
        member = zenoh.open(zenoh_config(connect=[ev], tls=robot_tls(keys, MEMBER)))
        outsider = zenoh.open(zenoh_config(connect=[ev], tls=robot_tls(keys, OUTSIDER)))
        try:
            sniffed = []
            member.declare_subscriber(key(PEER, "*"), lambda s: sniffed.append(s.payload.to_bytes()))
            as_peer = member.declare_publisher(key(VICTIM, PEER))
            as_member = member.declare_publisher(key(VICTIM, MEMBER))
            outsider_pub = outsider.declare_publisher(key(VICTIM, OUTSIDER))
            assert peer.wait_for_peer(VICTIM) and victim.wait_for_peer(PEER)
            deadline = time.monotonic() + 5
            while not as_peer.matching_status.matching and time.monotonic() < deadline:
                time.sleep(0.01)
            assert as_peer.matching_status.matching  # the victim's subscriber is known: routing is not the reason
            for _ in range(20):
                as_peer.put(forged)
                as_member.put(b"control")
                outsider_pub.put(b"outsider")
                victim.send(PEER, b"for peer only")
                time.sleep(0.02)
            got = drain(victim, 0.3)
            assert len(drain(peer, 0.1)) == 20 and sniffed == []
            victim.serve("estimate", lambda request: b"estimate")  # team members still query estimates
            answer, deadline = None, time.monotonic() + 5
            while answer is None and time.monotonic() < deadline:
                answer = peer.query(VICTIM, "estimate", timeout=0.5)
            assert answer == b"estimate"
        finally:
            member.close()
            outsider.close()
    assert got == [(MEMBER, b"control")] * 20
    victim_node = dirty.nodes[0]
    for sender, payload in got:
        victim_node.receive(sender, payload)
    assert victim_node.stats.invalid_batches == 20
    assert victim_node.stats.records_applied == clean.nodes[0].stats.records_applied
    clean.iterate(20)
    dirty.iterate(20)
    for a, b in zip(clean.nodes, dirty.nodes):
        assert_same(stores(a), stores(b))
    poisoned.nodes[0].receive(PEER, forged)  # had it arrived, it would have moved the victim
    poisoned.iterate(20)
    assert not np.array_equal(stores(poisoned.nodes[0])["t_WM"], stores(clean.nodes[0])["t_WM"])


def test_membership_over_mutual_tls_leave_and_return(ds, keys):
    """Presence tokens pass the access control: VICTIM sees PEER join, leave (its session closes)
    and return, and MEMBER's own token; a token MEMBER declares for PEER while PEER is away is refused."""
    from swarmcal.deploy.process import Membership
    from test_membership import watch_until

    roster = list(ds.robots)
    ev = free_endpoint("tls")
    members = Membership(time.time())

    def settle(want, timeout=10.0) -> bool:
        return watch_until(members, victim, want, timeout)

    with team_transport(keys, VICTIM, roster, listen=[ev]) as victim:
        victim.watch("alive")
        victim.announce("alive")
        member = zenoh.open(zenoh_config(connect=[ev], tls=robot_tls(keys, MEMBER)))
        try:
            tokens = [member.liveliness().declare_token(f"swarmcal/{TEAM}/alive/{MEMBER}")]
            peer = team_transport(keys, PEER, roster, connect=[ev])
            peer.announce("alive")
            assert settle(lambda: members.alive == {PEER, MEMBER}), members.events
            peer.close()                                          # PEER leaves: its token goes with its session
            assert settle(lambda: PEER in members.left)
            tokens.append(member.liveliness().declare_token(f"swarmcal/{TEAM}/alive/{PEER}"))  # forged presence
            assert not settle(lambda: PEER in members.alive, timeout=1.0)
            with team_transport(keys, PEER, roster, connect=[ev]) as back:
                back.announce("alive")
                assert settle(lambda: PEER in members.alive and not members.left)
        finally:
            member.close()
        assert settle(lambda: MEMBER in members.left)
    assert [e["event"] for e in members.events if e["robot"] == PEER] == ["join", "leave", "join", "leave"]


# --- the node: forged ids, replays, the roster, bit for bit ------------------------------------

class Tap:
    """A transport that records what it sends."""

    def __init__(self, link) -> None:
        self.link, self.robot_id, self.sent = link, link.robot_id, []

    def send(self, receiver: str, payload: bytes) -> None:
        self.sent.append((receiver, payload))
        self.link.send(receiver, payload)

    def receive(self) -> list[tuple[str, bytes]]:
        return self.link.receive()

    def close(self) -> None:
        self.link.close()


def test_forged_sender_and_replay_are_dropped_bit_for_bit(ds):
    """MEMBER sends, on its own key, a batch that says it is from PEER; PEER's old batches are
    replayed, and one older than the skew window: all dropped and counted, nothing moves."""
    clean, dirty = warm_team(ds), warm_team(ds)
    taps = dirty.links = [Tap(link) for link in dirty.links]
    dirty.iterate(3)
    old = [p for r, p in taps[1].sent if r == VICTIM]
    assert len(old) == 3
    dirty.iterate(1)  # now all of them were delivered and applied
    clean.iterate(4)
    victim = dirty.nodes[0]
    b = decode_batch(old[0])
    ancient = encode_batch(b.kind, PEER, VICTIM, time.time_ns() - 2 * MAX_CLOCK_SKEW_NS, b.position,
                           [b.records[VarKind.R3]])
    before, stale = stores(victim), victim.stats.stale_batches
    victim.receive(MEMBER, poison(dirty, PEER, VICTIM))
    for payload in old:
        victim.receive(PEER, payload)
    victim.last_stamp.clear()  # as after a restart of the victim
    victim.receive(PEER, ancient)
    assert_same(stores(victim), before)
    assert victim.stats.forged_senders == 1 and victim.stats.stale_batches - stale == 4
    clean.iterate(20)
    dirty.iterate(20)
    for a, c in zip(clean.nodes, dirty.nodes):
        assert_same(stores(a), stores(c))


class Deaf(Tap):
    """A transport that loses everything from ``sender`` on arrival (counted in ``lost``)."""

    def __init__(self, link, sender: str) -> None:
        super().__init__(link)
        self.sender, self.lost = sender, 0

    def receive(self) -> list[tuple[str, bytes]]:
        got = self.link.receive()
        kept = [(s, p) for s, p in got if s != self.sender]
        self.lost += len(got) - len(kept)
        return kept


def test_robot_not_on_the_roster_is_ignored(ds):
    """A victim whose roster leaves MEMBER out ends bit for bit where one whose link loses
    everything MEMBER sends does (it still sends to MEMBER: the roster filters what it applies)."""
    lossy, rostered = InProcessTeam(ds, CFG), InProcessTeam(ds, CFG)
    lossy.links[0] = deaf = Deaf(lossy.links[0], MEMBER)
    rostered.nodes[0].roster = frozenset({VICTIM, PEER})
    lossy.run(settle=20)
    rostered.run(settle=20)
    assert rostered.nodes[0].stats.unknown_senders > 0
    assert rostered.nodes[0].stats.unknown_senders == deaf.lost
    for a, b in zip(lossy.nodes, rostered.nodes):
        assert_same(stores(a), stores(b))
