"""Robots as separate GBP nodes: over bytes in-process, and as real processes over Zenoh."""

import os
import shutil
import subprocess
import sys
import time

import numpy as np
import pytest

from swarmcal.deploy.node import InProcessTeam, RobotNode, WireConfig, four_variable_bytes, gather
from swarmcal.deploy.swarm import _read_robot_estimate, free_tcp_ports, launch_swarm, robot_command
from swarmcal.evaluation import evaluate
from swarmcal.io import write_dataset
from swarmcal.deploy.messages import EdgeRecords, Encoding, MessageKind, VarKind, decode_batch, encode_batch
from swarmcal.team import SolverConfig, solve
from swarmcal.sim import SimConfig, simulate

pytest.importorskip("zenoh")

CFG = SolverConfig(iters_per_step=10)


@pytest.fixture(scope="module")
def ds():
    return simulate(SimConfig(robots=4, steps=5, seed=1))


@pytest.fixture(scope="module")
def dataset_dir(ds, tmp_path_factory):
    path = tmp_path_factory.mktemp("swarm") / "ds"
    write_dataset(ds, path)
    return path


@pytest.fixture(scope="module")
def in_process(ds):
    return InProcessTeam(ds, CFG).run(settle=150)


def positions(est):
    return est.poses[..., :3, 3]


FULL = WireConfig(encoding=Encoding.F8, threshold=0.0)   # every record every iteration, float64


def test_nodes_over_bytes_equal_the_union_graph(ds, in_process):
    """Separate nodes exchanging encoded boundary messages reach the union graph's GBP solution: exactly
    with float64 records sent every iteration, to float32's resolution with the default wire (float32,
    a record only when it changed), which sends a fraction of the bytes."""
    union = solve(ds, SolverConfig(iters_per_step=10, batch=True, batch_iterations=200)).estimate
    full_team = InProcessTeam(ds, CFG, wire=FULL)
    full = full_team.run(settle=150)
    np.testing.assert_allclose(positions(full), positions(union), atol=1e-6)
    np.testing.assert_allclose(full.t_BM, union.t_BM, atol=1e-6)
    np.testing.assert_allclose(positions(in_process), positions(union), atol=2e-5)
    np.testing.assert_allclose(in_process.t_BM, union.t_BM, atol=2e-5)
    default = InProcessTeam(ds, CFG)
    default.run(settle=150)
    sent = [sum(n.stats.bytes_received for n in team.nodes) for team in (full_team, default)]
    assert sent[1] < sent[0] / 4


def _warm(ds, wire=None, iterations=5) -> InProcessTeam:
    team = InProcessTeam(ds, CFG, wire=wire)
    for t in range(ds.steps + 1):
        for node in team.nodes:
            node.add_step(t)
    team.iterate(iterations)
    return team


def test_receive_many_equals_one_batch_at_a_time(ds):
    """The batches of an iteration applied together, or one receive at a time with the stats read after
    each (which applies them), leave the same node bit for bit."""
    teams = [_warm(ds), _warm(ds)]
    stamp = time.time_ns()
    for k, team in enumerate(teams):
        victim = team.nodes[0]
        batches = [(n.id, p) for n in team.nodes[1:] for r, p in n.outgoing(stamp) if r == victim.id]
        assert len(batches) >= 2
        if k == 0:
            victim.receive_many(batches)
        else:
            for sender, payload in batches:
                victim.receive(sender, payload)
                assert victim.stats.records_applied > 0
    a, b = (t.nodes[0] for t in teams)
    assert a.stats.__dict__ == b.stats.__dict__
    for name in a.graph.batches:
        for ea, eb in zip(a.graph.batches[name].edges, b.graph.batches[name].edges):
            np.testing.assert_array_equal(ea.f2v_eta, eb.f2v_eta)
            np.testing.assert_array_equal(ea.v2f_lam, eb.v2f_lam)


def test_changed_records_only_refreshed_and_held_for_blocked_peers(ds):
    """With a threshold a record goes out when it changed, at least every ``refresh`` iterations, once per
    iteration however often outgoing is called; none to a blocked peer, which gets them once unblocked."""
    wire = WireConfig(threshold=0.05, refresh=7)
    team = _warm(ds, wire, iterations=60)
    node = team.nodes[1]
    every = {e for batch in ("range_bearing", "observed_by") for e in node.graph.batches[batch].tag[
        : node.graph.batches[batch].n].tolist()}
    seen, counts = set(), []
    for _ in range(wire.refresh):
        team.iterate(1)
        out = node.outgoing(time.time_ns())
        assert [r for r, _ in out] == [r for r, _ in node.outgoing(time.time_ns())]   # same choice again
        ids = [decode_batch(p).records[VarKind.R3].edge_id.tolist() for _, p in out]
        seen |= {e for batch in ids for e in batch}
        counts.append(sum(map(len, ids)))
    assert seen == every                        # all refreshed within `refresh` iterations
    assert min(counts) < len(every)             # while most iterations send a part only
    peer = ds.robots[0]
    node.blocked = {peer}
    team.iterate(wire.refresh)
    assert all(r != peer for r, _ in node.outgoing(time.time_ns()))
    node.blocked = set()
    team.iterate(1)
    back = [decode_batch(p) for r, p in node.outgoing(time.time_ns()) if r == peer]
    owed = {e for e in every if int(e) >> 16 & 0xFFFF == 0 or int(e) & 0xFFFF == 0}
    assert {e for b in back for e in b.records[VarKind.R3].edge_id.tolist()} == owed


def test_garbage_changes_nothing(ds):
    """Random bytes, wrong shapes, NaN, a wrong receiver, a replay: dropped, counted, no effect."""
    clean, dirty = InProcessTeam(ds, CFG), InProcessTeam(ds, CFG)
    for team in (clean, dirty):
        for t in range(ds.steps + 1):
            for node in team.nodes:
                node.add_step(t)
        team.iterate(5)
    victim = dirty.nodes[0]
    rng = np.random.default_rng(0)
    attacker = ds.robots[1]
    k = 3
    nan = EdgeRecords(VarKind.R3, np.arange(k, dtype=np.uint64), np.full((k, 3), np.nan), np.zeros((k, 3)),
                      np.zeros((k, 3, 3)))
    not_psd = EdgeRecords(VarKind.R3, np.arange(k, dtype=np.uint64), np.zeros((k, 3)), np.zeros((k, 3)),
                          -np.broadcast_to(np.eye(3), (k, 3, 3)))
    good_bytes = dirty.nodes[1].outgoing(time.time_ns())[0][1]
    garbage = [rng.bytes(n) for n in (0, 7, 100, 5000)] + [
        good_bytes[:-5],                                                        # truncated
        good_bytes[:4] + bytes([99]) + good_bytes[5:],                          # unknown version
        encode_batch(MessageKind.F2V, attacker, victim.id, time.time_ns(), np.zeros(3), [nan]),
        encode_batch(MessageKind.V2F, attacker, victim.id, time.time_ns(), np.zeros(3), [not_psd]),
        encode_batch(MessageKind.F2V, attacker, "someone_else", time.time_ns(), np.zeros(3), [nan]),
        encode_batch(MessageKind.F2V, attacker, victim.id, 0, np.zeros(3), [nan]),  # stale stamp
        encode_batch(MessageKind.F2V, attacker, victim.id, 2**63, np.zeros(3), [nan]),  # from the future
    ]
    dirty.iterate(1)
    clean.iterate(1)
    before = {n: s.values[: s.n].copy() for n, s in victim.graph.stores.items()}
    for payload in garbage:
        victim.receive(attacker, payload)
    for n, s in victim.graph.stores.items():
        np.testing.assert_array_equal(s.values[: s.n], before[n])
    st = victim.stats
    assert st.invalid_batches >= 6 and st.invalid_records + st.stale_batches >= 2
    clean.iterate(20)
    dirty.iterate(20)
    for a, b in zip(clean.nodes, dirty.nodes):
        for n in a.graph.stores:
            np.testing.assert_array_equal(a.graph.stores[n].values, b.graph.stores[n].values)


def test_restructured_graph_sends_less_than_four_variable_factor(ds):
    team = InProcessTeam(ds, CFG)
    for t in range(ds.steps + 1):
        for node in team.nodes:
            node.add_step(t)
    for node in team.nodes:
        ours = sum(len(p) for _, p in node.outgoing(1))
        if ours:
            assert four_variable_bytes(node) > 2 * ours


def _swarm(dataset_dir, out, per_robot=None, extra=()):
    args = ["--rate", "10", "--settle", "4", "--iters-per-step", "10", *extra]
    return launch_swarm(dataset_dir, out, args, timeout=120, per_robot=per_robot)


def test_four_processes_over_zenoh_match_in_process_run(ds, dataset_dir, in_process, tmp_path):
    """The default, progress-driven replay (one robot on a wall clock it cannot keep: it says so)."""
    per_robot = {ds.robots[3]: ["--rate", "1000"]}
    est, stats = launch_swarm(dataset_dir, tmp_path / "swarm", ["--settle", "3", "--iters-per-step", "10"],
                              timeout=120, per_robot=per_robot)
    assert len(stats) == 4 and all(s["invalid_batches"] == 0 for s in stats)
    assert all(s["records_applied"] > 0 for s in stats)
    for s in stats[:3]:
        assert s["replay"]["mode"] == "progress" and s["replay"]["fewest_iterations_per_step"] >= 10
    assert stats[3]["replay"]["mode"] == "wall-clock" and stats[3]["replay"]["behind_steps"] > 0
    assert "falling behind the wall-clock replay" in (tmp_path / "swarm" / "logs" / f"{ds.robots[3]}.0.log").read_text()
    np.testing.assert_allclose(positions(est), positions(in_process), atol=2e-3)
    ours, ref = evaluate(est, ds.groundtruth), evaluate(in_process, ds.groundtruth)
    assert ours["T_WB_ate_m"] == pytest.approx(ref["T_WB_ate_m"], rel=0.02)
    assert ours["t_BM_ate_m"] == pytest.approx(ref["t_BM_ate_m"], rel=0.05)
    central = evaluate(solve(ds, CFG).estimate, ds.groundtruth)  # swarmcal solve, in-process
    for key in ("T_WB_ate_m", "T_WB_are_deg", "T_BS_ate_m", "T_BS_are_deg", "t_BM_ate_m"):
        assert ours[key] <= 1.10 * central[key], key


def test_late_joiner_and_healed_partition(ds, dataset_dir, in_process, tmp_path):
    per_robot = {ds.robots[3]: ["--start-delay", "1.5"],
                 ds.robots[0]: ["--partition", f"{ds.robots[1]},{ds.robots[2]}", "--partition-seconds", "1.0"]}
    est, stats = _swarm(dataset_dir, tmp_path / "swarm", per_robot)
    assert next(s for s in stats if s["robot"] == ds.robots[0])["injected_drops"] > 0
    np.testing.assert_allclose(positions(est), positions(in_process), atol=5e-3)


def test_killed_robot_restarts_and_rejoins(ds, dataset_dir, in_process, tmp_path):
    ports = free_tcp_ports(4)
    out = tmp_path / "swarm"
    args = ["--rate", "10", "--settle", "6", "--iters-per-step", "10"]
    env = dict(os.environ, PYTHONUNBUFFERED="1")
    cmds = [robot_command(dataset_dir, r, out / "robots" / r, ports[k], ports[:k] + ports[k + 1:], args)
            for k, r in enumerate(ds.robots)]
    procs = [subprocess.Popen(c, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, env=env) for c in cmds]
    time.sleep(1.5)
    procs[2].kill()  # crash mid-run
    procs[2].wait()
    shutil.rmtree(out / "robots" / ds.robots[2], ignore_errors=True)
    procs[2] = subprocess.Popen(cmds[2], stdout=subprocess.PIPE, stderr=subprocess.STDOUT, env=env)
    for p in procs:
        out_text, _ = p.communicate(timeout=120)
        assert p.returncode == 0, out_text.decode()[-800:]
    est = gather([_read_robot_estimate(out / "robots" / r, ds, r) for r in ds.robots], ds)
    np.testing.assert_allclose(positions(est), positions(in_process), atol=5e-3)


def test_garbage_publisher_over_zenoh_changes_nothing(ds, dataset_dir, in_process, tmp_path):
    """A process that publishes random bytes and NaN messages at every robot cannot crash or move them."""
    ports = free_tcp_ports(5)
    out = tmp_path / "swarm"
    args = ["--rate", "10", "--settle", "4", "--iters-per-step", "10"]
    env = dict(os.environ, PYTHONUNBUFFERED="1")
    procs = [subprocess.Popen(robot_command(dataset_dir, r, out / "robots" / r, ports[k], ports[:k], args),
                              stdout=subprocess.PIPE, stderr=subprocess.STDOUT, env=env)
             for k, r in enumerate(ds.robots)]
    attacker = f"""
import time, numpy as np, zenoh
from swarmcal.deploy.transport import zenoh_config
from swarmcal.deploy.messages import EdgeRecords, MessageKind, VarKind, encode_batch
s = zenoh.open(zenoh_config(connect={[f"tcp/127.0.0.1:{p}" for p in ports[:4]]!r}, listen=["tcp/127.0.0.1:{ports[4]}"]))
rng = np.random.default_rng(1)
robots = {ds.robots!r}
nan = EdgeRecords(VarKind.R3, np.arange(2, dtype=np.uint64), np.full((2, 3), np.nan), np.zeros((2, 3)), np.zeros((2, 3, 3)))
end = time.time() + 5
while time.time() < end:
    for r in robots:
        s.put(f"swarmcal/default/{{r}}/from/{{robots[0]}}", rng.bytes(int(rng.integers(0, 400))))
        s.put(f"swarmcal/default/{{r}}/from/{{robots[1]}}", encode_batch(MessageKind.F2V, robots[1], r, time.time_ns(), np.zeros(3), [nan]))
    time.sleep(0.01)
s.close()
"""
    bad = subprocess.Popen([sys.executable, "-c", attacker], stdout=subprocess.PIPE, stderr=subprocess.STDOUT, env=env)
    for p in procs:
        out_text, _ = p.communicate(timeout=120)
        assert p.returncode == 0, out_text.decode()[-800:]
    bad.communicate(timeout=30)
    est = gather([_read_robot_estimate(out / "robots" / r, ds, r) for r in ds.robots], ds)
    np.testing.assert_allclose(positions(est), positions(in_process), atol=2e-3)


def test_robot_node_rejects_unknown_robot(ds):
    with pytest.raises(ValueError):
        RobotNode(ds, "nobody")


def _netns_available() -> str | None:
    """None when network namespaces can be made here, else the reason they cannot."""
    if shutil.which("ip") is None:
        return "iproute2 ('ip') is not installed"
    if os.geteuid() != 0:
        return "network namespaces need root"
    name = f"swcheck{os.getpid()}"
    r = subprocess.run(["ip", "netns", "add", name], capture_output=True, text=True)
    if r.returncode != 0:
        return f"'ip netns add' is not permitted here: {r.stderr.strip()}"
    subprocess.run(["ip", "netns", "del", name], capture_output=True)
    return None


def test_robots_in_separate_network_namespaces(ds, dataset_dir, in_process, tmp_path):
    """Two hosts (network namespaces joined by a veth pair), two robots on each, over Zenoh TCP."""
    reason = _netns_available()
    if reason:
        pytest.skip(reason)
    tag = f"{os.getpid() % 10000}"
    hosts = {f"swa{tag}": "10.77.0.1", f"swb{tag}": "10.77.0.2"}
    va, vb = f"vea{tag}", f"veb{tag}"

    def ip(*args, ns=None):
        cmd = (["ip", "netns", "exec", ns] if ns else []) + ["ip", *args]
        subprocess.run(cmd, check=True, capture_output=True)

    try:
        for ns in hosts:
            ip("netns", "add", ns)
        ip("link", "add", va, "type", "veth", "peer", "name", vb)
        for (ns, addr), dev in zip(hosts.items(), (va, vb)):
            ip("link", "set", dev, "netns", ns)
            ip("addr", "add", f"{addr}/24", "dev", dev, ns=ns)
            ip("link", "set", dev, "up", ns=ns)
            ip("link", "set", "lo", "up", ns=ns)
        placement = list(zip(ds.robots, [*hosts] * 2, [7501, 7502, 7503, 7504]))
        placement.sort(key=lambda p: p[1])
        endpoints = {r: f"tcp/{hosts[ns]}:{port}" for r, ns, port in placement}
        env = dict(os.environ, PYTHONUNBUFFERED="1")
        args = ["--rate", "10", "--settle", "4", "--iters-per-step", "10"]
        procs = []
        for k, (r, ns, port) in enumerate(placement):
            cmd = [sys.executable, "-m", "swarmcal.cli", "robot", str(dataset_dir), "--id", r,
                   "--out", str(tmp_path / r), "--listen", endpoints[r], *args]
            for other, _, _ in placement[:k]:
                cmd += ["--connect", endpoints[other]]
            procs.append(subprocess.Popen(["ip", "netns", "exec", ns, *cmd], stdout=subprocess.PIPE,
                                          stderr=subprocess.STDOUT, env=env))
        for p in procs:
            out_text, _ = p.communicate(timeout=120)
            assert p.returncode == 0, out_text.decode()[-800:]
    finally:
        for ns in hosts:
            subprocess.run(["ip", "netns", "del", ns], capture_output=True)
    est = gather([_read_robot_estimate(tmp_path / r, ds, r) for r in ds.robots], ds)
    np.testing.assert_allclose(positions(est), positions(in_process), atol=2e-3)
