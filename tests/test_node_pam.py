"""The robot nodes' covariance phase: Perturb-and-MAP over the links (``swarmcal.deploy.pam``)."""

import time

import numpy as np
import pytest

from swarmcal.deploy.messages import (Encoding, InvalidMessage, MessageKind, PamSum, decode_batch, encode_pam,
                                      pam_dtype)
from swarmcal.consistency import evaluate_consistency
from swarmcal.deploy.node import InProcessTeam, WireConfig, gather
from swarmcal.deploy.pam import PamPhase
from swarmcal.marginals import local_marginals, perturb_and_map
from swarmcal.sim import SimConfig, simulate
from swarmcal.team import SolverConfig
from swarmcal.team.dataset import Team
from swarmcal.team.solve import run as run_team

CFG = SolverConfig(iters_per_step=10)
STORES = ("T_WB", "T_BS", "t_BM")


@pytest.fixture(scope="module")
def ds():
    return simulate(SimConfig(robots=4, steps=5, seed=1))


@pytest.fixture(scope="module")
def team(ds):
    """The nodes over bytes, float64 every iteration: at the union graph's GBP solution to 1e-6."""
    t = InProcessTeam(ds, CFG, wire=WireConfig(encoding=Encoding.F8, threshold=0.0))
    t.run(settle=150)
    return t


@pytest.fixture(scope="module")
def union(ds):
    u = Team(ds, CFG)
    run_team(u, ds.steps + 1, CFG)
    u.iterate(200)
    return u




def blocks(node_or_team, cov: dict, i: int) -> dict:
    t = node_or_team
    return {"T_WB": cov["T_WB"][t.wb[i]], "T_BS": cov["T_BS"][t.bs[i]], "t_BM": cov["t_BM"][t.bm[i]]}


def test_the_nodes_pam_equals_perturb_and_map_on_the_union_graph(team, union):
    """With the same draws (each robot's own, seeded by the team's seed and its roster index), the nodes'
    Perturb-and-MAP over the in-process byte network gives the in-process ``perturb_and_map`` of the union
    graph, to 1e-8 relative (measured: 1.3e-11; the nodes' point is the union's to 1e-6), in as many CG
    iterations; the estimates carry those covariances and the phase's cost."""
    team.forget_phases()
    phases = team.covariance_phase()
    ref = perturb_and_map(union.graph, stores=list(STORES), seed=CFG.seed, draws="owner")
    assert all(p.fallback is None and p.marginals is not None for p in phases)
    assert {p.round for p in phases} == {ref.info["iterations"]}
    for node, p in zip(team.nodes, phases):
        got, want = blocks(node.team, p.marginals.cov, node.i), blocks(union, ref.cov, node.i)
        for name in STORES:
            assert np.abs(got[name] - want[name]).max() <= 1e-8 * np.abs(want[name]).max(), (node.id, name)
        est = node.estimate()
        assert node.covariance_cost["method"] == "pam" and node.covariance_cost["phase"]["bytes_sent"] > 0
        np.testing.assert_allclose(est.bm_cov[0], want["t_BM"], rtol=1e-6, atol=1e-12)
    # and it is not the "local" method's: the loops between robots are in it
    local = team.nodes[0]
    local.pam = None
    local.estimate()
    assert local.covariance_cost["method"] == "local"


def test_float32_values_keep_the_nodes_pam_at_the_cg_tolerance(team, union):
    """Values sent as float32 (the default wire): each robot keeps the ``z`` it shares at float32, so its
    neighbours still form its bits, and the covariances stay those of ``perturb_and_map`` to 1e-4
    relative, the CG's own tolerance (measured: 5.8e-11: the CG is exact to its tolerance whatever the
    search directions, as long as every robot uses the same bits of them), for fewer bytes."""
    team.forget_phases()
    f8 = team.covariance_phase()
    bytes_f8 = sum(p.bytes_sent for p in f8)
    team.forget_phases()
    phases = team.covariance_phase(encoding=Encoding.F4)
    ref = perturb_and_map(union.graph, stores=list(STORES), seed=CFG.seed, draws="owner")
    assert all(p.fallback is None for p in phases)
    worst = 0.0
    for node, p in zip(team.nodes, phases):
        got, want = blocks(node.team, p.marginals.cov, node.i), blocks(union, ref.cov, node.i)
        for name in STORES:
            worst = max(worst, np.abs(got[name] - want[name]).max() / np.abs(want[name]).max())
    print("float32 values: worst relative difference", worst, "bytes", sum(p.bytes_sent for p in phases), "of", bytes_f8)
    assert worst <= 1e-4
    assert sum(p.bytes_sent for p in phases) < 0.75 * bytes_f8


def test_a_silent_peer_makes_the_others_fall_back_to_local(team):
    """A member that never answers (crashed before the phase): the others give up after the timeout (the
    first names it and tells the rest) and write the "local" covariances, their estimates otherwise unchanged."""
    team.forget_phases()
    before = [n.estimate() for n in team.nodes]
    phases = team.covariance_phase(timeout=0.3, silent={"r002"})
    assert len(phases) == 3
    assert all(p.marginals is None and p.report()["method"] == "local" for p in phases)
    # the first to time out names the silent one and tells the others, who give up at once
    assert sum("r002 within 0.3 s" in p.fallback for p in phases) >= 1
    assert all("r002 within" in p.fallback or "gave the phase up" in p.fallback for p in phases)
    for node, old in zip([n for n in team.nodes if n.id != "r002"], [b for n, b in zip(team.nodes, before)
                                                                     if n.id != "r002"]):
        est = node.estimate()
        assert node.covariance_cost["method"] == "local" and node.covariance_cost["phase"]["fallback"]
        np.testing.assert_array_equal(est.poses, old.poses)
        np.testing.assert_array_equal(est.pose_cov, old.pose_cov)


def test_a_member_that_leaves_or_gives_up_ends_the_phase_for_all(team):
    """A member whose liveliness token goes gives the phase up at once and tells the others, who give it
    up too (no one waits for the timeout)."""
    team.forget_phases()
    phases = [PamPhase(n, [m.id for m in team.nodes], timeout=60.0) for n in team.nodes]
    for node, p in zip(team.nodes, phases):
        node.pam = p
    phases[0].gone({"r003"})
    for _ in range(3):
        for node, link, p in zip(team.nodes, team.links, phases):
            node.receive_many(link.receive())
            for receiver, payload in p.poll():
                link.send(receiver, payload)
    assert "r003 left" in phases[0].fallback
    assert all(p.finished and p.marginals is None and "r000 gave the phase up" in p.fallback for p in phases[1:])


def test_a_phase_given_up_because_a_member_left_is_run_again_without_it(team):
    """A member leaves in the middle of the CG: the first robot to see it go gives up, tells the others and
    regroups at once; its new phase's setups reach the others before they have seen the abort (they keep
    them for their own next attempt). Everyone regroups without it and writes ``pam``, the departed robot
    summarised by its last messages."""
    team.forget_phases()
    ids = [n.id for n in team.nodes]
    phases = {n.id: PamPhase(n, ids, timeout=60.0) for n in team.nodes}
    for n in team.nodes:
        n.pam = phases[n.id]

    def poll(nodes):
        for node in nodes:
            link = team.links[team.nodes.index(node)]
            node.receive_many(link.receive())
            for receiver, payload in node.pam.poll():
                link.send(receiver, payload)

    for _ in range(4):   # into the CG rounds
        poll(team.nodes)
    assert all(p.round >= 1 and not p.finished for p in phases.values())
    first, rest = team.nodes[0], team.nodes[1:3]   # r003 leaves
    first.pam.gone({"r003"})
    poll([first])
    assert "r003 left" in first.pam.fallback
    first.pam = first.pam.regroup(ids[:3])
    poll([first])                                   # its new setups go out before the others poll again
    for node in rest:
        poll([node])
        assert node.pam.finished and "r000 gave the phase up" in node.pam.fallback and node.pam.early
        node.pam = node.pam.regroup(ids[:3])
    for _ in range(200):
        poll(team.nodes[:3])
        if all(n.pam.finished for n in team.nodes[:3]):
            break
    for node in team.nodes[:3]:
        assert node.pam.fallback is None and node.pam.attempt == 1, node.pam.fallback
        assert node.pam.summarised["robots"] == ["r003"] and node.pam.marginals is not None
        assert node.pam.report()["attempt"] == 1


def test_robot_loops_over_zenoh_regroup_when_a_member_leaves_mid_phase(team):
    """The robot processes' covariance loop (``deploy.process.covariance_phase``), one thread per robot with
    its own Zenoh session and membership: r003 hangs in the CG's second round (sends nothing more), is
    stopped and closes its session (its liveliness token goes); the other three give the phase up, see it
    go, run it again without it and write ``pam`` (attempt 1, r003 summarised)."""
    pytest.importorskip("zenoh")
    import socket
    import threading
    from pathlib import Path

    from swarmcal.deploy.process import Membership, RobotProcessConfig, covariance_phase
    from swarmcal.deploy.transport import ZenohTransport

    team.forget_phases()
    eps = []
    for _ in team.nodes:
        with socket.socket() as sock:
            sock.bind(("127.0.0.1", 0))
            eps.append(f"tcp/127.0.0.1:{sock.getsockname()[1]}")
    team_name = f"regroup{time.time_ns() % 10**9}"
    links = [ZenohTransport(n.id, team=team_name, listen=[eps[k]], connect=eps[:k])   # a full mesh, as swarm
             for k, n in enumerate(team.nodes)]
    members = [Membership(time.time()) for _ in team.nodes]
    try:
        for link in links:
            link.watch("alive")
            link.announce("alive")
        deadline = time.monotonic() + 10
        while any(len(m.alive) < 3 for m in members) and time.monotonic() < deadline:
            for m, link in zip(members, links):
                m.update(link.presence())
            time.sleep(0.02)
        assert all(len(m.alive) == 3 for m in members), [m.alive for m in members]
        cfg = RobotProcessConfig(dataset=Path("."), robot_id="-", out=Path("."), pam_timeout=30.0)
        stops = [{"now": False} for _ in team.nodes]
        leaver, stalled = team.nodes[3], threading.Event()

        class Hangs:   # r003's link: from the CG's second round on, it sends nothing
            def __getattr__(self, name):
                return getattr(links[3], name)

            def send(self, receiver, payload):
                if leaver.pam is not None and leaver.pam.round >= 2:
                    stalled.set()
                    return
                links[3].send(receiver, payload)

        threads = [threading.Thread(target=covariance_phase, args=(n, link, m, cfg, st), daemon=True)
                   for n, link, m, st in zip(team.nodes, links[:3] + [Hangs()], members, stops)]
        for t in threads:
            t.start()
        assert stalled.wait(60) and not leaver.pam.finished
        stops[3]["now"] = True
        threads[3].join(30)
        links[3].close()
        for t in threads[:3]:
            t.join(90)
        assert not any(t.is_alive() for t in threads)
        for node in team.nodes[:3]:
            p = node.pam
            assert p.fallback is None and p.attempt == 1 and p.summarised["robots"] == ["r003"], p.report()
    finally:
        for link in links[:3]:
            link.close()


def test_a_robot_gone_before_the_phase_is_summarised_by_its_last_messages():
    """The members of a phase without a robot that left for good take its last GBP messages as priors (with
    their perturbations): every member writes ``pam``, those that shared edges with it too, and their
    ``T_WB`` covariances stay near the whole team's phase (mean |log det| difference 0.062 measured) where
    each robot's ``local`` ones are 0.379 away; ``t_BM`` 0.053 against 0.182."""
    ds6 = simulate(SimConfig(robots=6, steps=8, seed=1))
    team6 = InProcessTeam(ds6, CFG, wire=WireConfig(encoding=Encoding.F8, threshold=0.0))
    team6.run(settle=100)
    whole = {p.node.id: p for p in team6.covariance_phase()}
    team6.forget_phases()
    gone = "r001"
    phases = team6.covariance_phase(absent=[gone])
    assert all(p.fallback is None and p.summarised["robots"] == [gone] for p in phases)
    assert sum(p.summarised["priors"] for p in phases) > 0
    assert phases[0].report()["summarised"]["robots"] == [gone]

    def logdet(c):
        return np.linalg.slogdet(c)[1]

    for name, most in (("T_WB", 0.12), ("t_BM", 0.1)):
        summarised, local = [], []
        for p in phases:
            node = p.node
            st = node.graph.stores[name]
            own = np.flatnonzero(~st.remote[:st.n] & (st.owner[:st.n] == node.i))
            loc = local_marginals(node.graph, [name]).cov[name]
            ref = [logdet(whole[node.id].marginals.cov[name][k]) for k in own]
            summarised += [logdet(p.marginals.cov[name][k]) - r for k, r in zip(own, ref)]
            local += [logdet(loc[k]) - r for k, r in zip(own, ref)]
        assert np.mean(np.abs(summarised)) < most and np.mean(np.abs(summarised)) < 0.5 * np.mean(np.abs(local)), name


def pam_batch(kind=MessageKind.PAM_SUMS, which=PamSum.RZ, records=None, sums=None, lanes=4, members=(0, 1),
              dims=(6, 3), side=0, **kw):
    return encode_pam(kind, "r000", "r001", time.time_ns(), np.zeros(3), 7, lanes, 1, members, dims, which, side, records,
                      np.arange(float(lanes)) if sums is None and kind == MessageKind.PAM_SUMS else sums, **kw)


def setup_records(k=2, lanes=4, diag=None):
    rec = np.zeros(k, pam_dtype(MessageKind.PAM_SETUP, (6, 3), lanes))
    rec["edge"] = np.arange(k)
    rec["diag"] = [1, 0, 0, 1, 0, 1] if diag is None else diag
    return rec


@pytest.mark.parametrize("payload, reason", [
    (lambda: pam_batch(sums=np.array([1.0, np.nan, 0, 0])), "non-finite"),
    (lambda: pam_batch()[:-3], "wrong length"),
    (lambda: pam_batch() + b"\0", "wrong length"),
    (lambda: pam_batch(MessageKind.PAM_SETUP, records=setup_records(diag=[1, 5, 0, 1, 0, 1])), "not positive semi"),
    (lambda: pam_batch(MessageKind.PAM_SETUP, records=setup_records()[[0, 0]]), "duplicate edge"),
    (lambda: pam_batch(lanes=0, sums=np.zeros(0)), "lanes"),
    (lambda: pam_batch(MessageKind.PAM_VALUES, which=PamSum.PHP, records=np.zeros(0, pam_dtype(
        MessageKind.PAM_VALUES, (6, 3), 4))), "unknown sum"),
    (lambda: pam_batch(dims=(6, 2)), "dimensions"),
    (lambda: pam_batch(MessageKind.PAM_VALUES, side=5, records=np.zeros(0, pam_dtype(
        MessageKind.PAM_VALUES, (6, 3), 4, 1))), "side"),
], ids=["nan", "truncated", "trailing", "non-psd", "duplicate", "no-lanes", "which", "dims", "side"])
def test_bad_covariance_phase_batches_are_refused(payload, reason):
    with pytest.raises(InvalidMessage, match=reason):
        decode_batch(payload())


def test_f4_sums_are_refused_f4_values_and_good_batches_round_trip():
    good = pam_batch(MessageKind.PAM_SETUP, records=setup_records(), compressed=True)
    b = decode_batch(good)
    assert b.kind == MessageKind.PAM_SETUP and b.members == (0, 1) and list(b.records["edge"]) == [0, 1]
    assert decode_batch(pam_batch(members=(0, 9, 17))).members == (0, 9, 17)
    f4 = bytearray(pam_batch())
    f4[f4.index(b"r001") + 4 + 20] = int(Encoding.F4)   # the encoding byte after the stamp and position
    with pytest.raises(InvalidMessage, match="must be F8"):
        decode_batch(bytes(f4))
    values = np.zeros(3, pam_dtype(MessageKind.PAM_VALUES, (6, 3), 4, 1))
    values["edge"], values["values"] = [4, 2, 9], np.arange(36).reshape(3, 12) / 3.0
    for enc, size in ((Encoding.F8, 8), (Encoding.F4, 4)):
        data = pam_batch(MessageKind.PAM_VALUES, side=1, records=values, encoding=enc)
        got = decode_batch(data)
        assert got.side == 1 and got.records["values"].dtype.itemsize == size
        np.testing.assert_allclose(got.records["values"], values["values"], rtol=1e-7)
    assert len(pam_batch(MessageKind.PAM_VALUES, side=1, records=values, encoding=Encoding.F4)) < \
        len(pam_batch(MessageKind.PAM_VALUES, side=1, records=values)) - 3 * 12 * 4 + 1


def test_bad_or_foreign_batches_never_crash_a_node_nor_move_its_phase(team):
    """Garbage and forged covariance-phase batches are counted and dropped by the node; a batch of
    another phase (other settings) is refused by the phase; one naming other members ends it, saying so."""
    team.forget_phases()
    node = team.nodes[1]
    node.pam = p = PamPhase(node, [n.id for n in team.nodes])
    invalid = node.stats.invalid_batches
    node.receive("r000", pam_batch()[:-1])                        # truncated
    node.receive("r002", pam_batch())                             # says r000 on r002's key: forged
    assert node.stats.invalid_batches == invalid + 1 and node.stats.forged_senders >= 1
    other = encode_pam(MessageKind.PAM_SUMS, "r000", "r001", time.time_ns(), np.zeros(3), p.session + 1, p.K, 0,
                       p.members, p.dims, sums=np.zeros(p.K))
    node.receive("r000", other)
    p.poll()
    assert p.refused == 1 and not p.finished
    wrong = encode_pam(MessageKind.PAM_SUMS, "r000", "r001", time.time_ns(), np.zeros(3), p.session, p.K, 0, (0, 1, 2),
                       p.dims, sums=np.zeros(p.K))
    node.receive("r000", wrong)
    p.poll()
    assert p.finished and "other members" in p.fallback and p.marginals is None


def test_mangled_covariance_batches_never_crash_the_decoder_the_node_or_its_phase(team):
    """Valid covariance-phase batches with bytes changed, cut short or extended: the decoder raises only
    InvalidMessage, the node never raises, and whatever reaches the phase ends, at worst, in its giving up."""
    team.forget_phases()
    node = team.nodes[1]
    node.pam = p = PamPhase(node, [n.id for n in team.nodes], timeout=60.0)
    rng = np.random.default_rng(0)
    recs = setup_records(3, p.K)
    recs["edge"] = [(2 << 32) | (0 << 16) | 1, (3 << 32) | (0 << 16) | 1, (99 << 32) | (0 << 16) | 1]
    goods = [encode_pam(MessageKind.PAM_SETUP, "r000", "r001", 0, np.zeros(3), p.session, p.K, 0, p.members, p.dims,
                        records=recs),
             encode_pam(MessageKind.PAM_SUMS, "r000", "r001", 0, np.zeros(3), p.session, p.K, 0, p.members, p.dims,
                        PamSum.PHP, sums=np.ones(p.K))]
    for k in range(300):
        data = bytearray(goods[k % 2])
        data[22:30] = time.time_ns().to_bytes(8, "little")   # a fresh stamp (after the ids "r000", "r001")
        how = k % 3
        if how == 0:
            at = rng.integers(30, len(data), 3)
            data[at[0]] ^= 1 << int(rng.integers(8))
            data[at[1]] = int(rng.integers(256))
        elif how == 1:
            data = data[: int(rng.integers(1, len(data)))]
        else:
            data += rng.bytes(int(rng.integers(1, 16)))
        try:
            decode_batch(bytes(data))
        except InvalidMessage:
            pass
        node.receive("r000", bytes(data))
        p.poll()
    assert p.finished or p.state == "setups"
    assert p.marginals is None


def test_sums_that_overflow_end_the_phase_not_the_estimate(team):
    """A member's partial sums that overflow the total (finite on the wire, a lying or broken member):
    the phase gives up instead of writing non-finite covariances."""
    team.forget_phases()
    phases = [PamPhase(n, [m.id for m in team.nodes]) for n in team.nodes]
    for node, p in zip(team.nodes, phases):
        node.pam = p
    huge = encode_pam(MessageKind.PAM_SUMS, "r000", "r001", time.time_ns(), np.zeros(3), phases[1].session,
                      phases[1].K, 0, phases[1].members, phases[1].dims, sums=np.full(phases[1].K, 1.7e308))
    team.links[0].send("r001", huge)   # r000's round-0 r^T z, before its real one
    for _ in range(20):
        for node, link, p in zip(team.nodes, team.links, phases):
            node.receive_many(link.receive())
            for receiver, payload in p.poll():
                link.send(receiver, payload)
    assert "not finite" in phases[1].fallback and phases[1].marginals is None
    assert all(p.finished and p.marginals is None for p in phases)


@pytest.fixture(scope="module")
def window_team():
    """6 robots, 24 steps, a window of 6: every step ends with the window lanes' phase over the bytes."""
    ds = simulate(SimConfig(robots=6, steps=24, seed=3))
    t = InProcessTeam(ds, SolverConfig(seed=3, window=6))
    t.run()
    return t


def test_the_nodes_window_lanes_solve_the_teams_window_system_every_step(window_team):
    """Every step's lane phase finishes with every robot (none gives up, none refuses a batch); each robot's
    lanes solve its rows of the team's window system to the CG tolerance (measured relative residual at
    most 4.7e-6 over every step's phase, asserted below 1e-3 at the last) with its neighbours' values of the boundary, which are the neighbours' own to the bit; and
    each step that leaves carries the lanes of the observers' messages to its markers."""
    team = window_team
    assert len(team.lane_phases) == team.ds.steps + 1
    for step in team.lane_phases:
        assert all(p.fallback is None and p.report()["lanes"] == "window" and p.refused == 0 for p in step)
    last = {p.node.i: p for p in team.lane_phases[-1]}
    worst = 0.0
    for i, p in last.items():
        o = p.owner
        x, xb = p._x0 + o.x, p._xb0 + o.xb   # (warm-started from the last step's lanes)
        res = o.rows @ np.concatenate([x, xb]) - o.g
        worst = max(worst, float(np.linalg.norm(res) / np.linalg.norm(o.g)))
        dt = p.dims[1]
        for k, (edge, tgt) in enumerate(zip(p.obs_ids, p.obs_target)):   # the mirrors are the targets' own
            q = last[int(tgt)]
            j = int(np.flatnonzero(q.tgt_ids == edge)[0])
            np.testing.assert_array_equal(xb[k * dt:(k + 1) * dt], (q._x0 + q.owner.x)[q.tgt_first[j] + np.arange(dt)])
    assert worst < 1e-3, worst
    marks = [len(p.tgt_leaving) for step in team.lane_phases for p in step]
    assert sum(marks) > 0 and all("observed_by" in p.steps for step in team.lane_phases for p in step)


def test_the_nodes_windowed_covariances_are_the_estimators_own(window_team):
    """With the window lanes the nodes' covariances are the windowed estimator's own, as in-process
    (``test_windowed_team_covariances_are_the_estimators_own``, the same team): ``T_WB``'s mean z^2 within
    [0.7, 1.5] in every output, the calibration's within their 95% chi-square bounds (measured: translation
    1.01 / 1.05 / 1.15 smoothed / lagged / filter, rotation 1.21-1.23, ``T_BS`` 0.61, ``t_BM`` 1.11; with the
    local covariances the nodes recorded before, translation 3.21 at N=16, ``docs/results.md``)."""
    team = window_team
    team.forget_phases()
    team.covariance_phase()
    for output in ("smoothed", "lagged", "filter"):
        est = gather([n.estimate(output) for n in team.nodes], team.ds)
        assert team.nodes[0].covariance_cost["lanes"] == "window"
        for name, c in evaluate_consistency(est, team.ds.groundtruth).items():
            if name.startswith("T_WB"):
                assert 0.7 <= c.mean_z2 <= 1.5, (output, name, c.mean_z2)
            else:
                assert c.mean_z2_bounds[0] <= c.mean_z2 <= c.mean_z2_bounds[1], (output, name, c.mean_z2)


def test_factors_and_variables_added_after_a_lane_phase_carry_no_lanes_and_break_nothing():
    """Over real links messages keep arriving between a step's lane phase and its marginalisation: a remote
    factor created then has no lanes. The marginalisation takes none for it, and the robot
    goes on (a robot process crashed on this, an index past the lanes' end, in a fresh-clone CI run)."""
    ds = simulate(SimConfig(robots=3, steps=6, seed=2))
    cfg = SolverConfig(iters_per_step=4, window=2)
    team = InProcessTeam(ds, cfg)
    for t in range(ds.steps + 1):
        for node in team.nodes:
            node.add_step(t)
        team.iterate(cfg.iters_per_step)
        team._drive([(n.lane_phase([m.id for m in team.nodes]), n, link) for n, link in zip(team.nodes, team.links)])
        for node in team.nodes:   # as if its last remote factors had come after the phase
            steps = node.lanes.result.steps
            steps["observed_by"] = steps["observed_by"][: max(len(steps["observed_by"]) - 2, 0)]
            node.step_done(t, cfg.iters_per_step)
    team.covariance_phase()
    est = gather([n.estimate() for n in team.nodes], ds)
    assert np.isfinite(est.pose_cov).all() and (np.linalg.eigvalsh(est.pose_cov) > 0).all()
