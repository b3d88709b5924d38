"""Robots as separate GBP nodes: over bytes in-process, and as real processes over Zenoh."""

import os
import shutil
import subprocess
import sys
import time

import numpy as np
import pytest

from swarmcal.deploy.node import FinalPhase, InProcessTeam, RobotNode, WireConfig, four_variable_bytes, gather
from swarmcal.deploy.swarm import _read_robot_estimate, free_tcp_ports, launch_swarm, robot_command
from swarmcal.evaluation import evaluate
from swarmcal.io import write_dataset
from swarmcal.deploy.messages import EdgeRecords, Encoding, MessageKind, VarKind, decode_batch, encode_batch
from swarmcal.team import SolverConfig, solve
from swarmcal.team.solve import FINAL_BLOCK, FINAL_SETTLE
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


def test_final_phase_brings_the_nodes_to_the_in_process_solve(ds):
    """Every node iterating on after its replay until the block test on its own poses passes
    (``FinalPhase``, the robot process's rule), the team iterating until the last is done, ends at the
    in-process solve with its final phase (``converge``), from which the replay alone is far; a node
    stops at ``final_iters`` if the test has not passed by then."""
    cfg = SolverConfig(iters_per_step=10)   # final_iters 3000, final_tol 0.03: the defaults
    ref = positions(solve(ds, cfg).estimate)

    def rms(est) -> float:
        return float(np.sqrt(np.mean(np.sum((positions(est) - ref) ** 2, axis=-1))))

    team = InProcessTeam(ds, cfg)
    assert rms(team.run(final=True)) < 1e-6 and rms(InProcessTeam(ds, cfg).run()) > 1e-3
    assert all(f.stopped == "converged" and FINAL_BLOCK * FINAL_SETTLE <= f.iterations < cfg.final_iters
               for f in team.finals)
    assert all(len(f.report()["block_moves"]) == f.iterations // FINAL_BLOCK and not f.restarts for f in team.finals)
    short = InProcessTeam(ds, SolverConfig(iters_per_step=10, final_iters=120))
    short.run(final=True)
    assert [(f.iterations, f.stopped, len(f.test.moves)) for f in short.finals] == [(120, "final_iters", 3)] * 4


def test_final_phase_tests_again_while_a_peer_replays(ds):
    """A node whose graph still grows in its final phase (a peer replaying late: new remote factors,
    first messages from a target) starts its test again from the block that brought the news, so it is
    not done before the graph it tests is whole; one that hears nothing new never restarts."""
    team = InProcessTeam(ds, SolverConfig(iters_per_step=10))
    late = team.nodes[-1]
    late.add_step(0)
    for t in range(ds.steps + 1):
        for node in team.nodes[:-1]:
            node.add_step(t)
        team.iterate(10)
    finals = [FinalPhase(node) for node in team.nodes[:-1]]
    for t in range(1, ds.steps + 1):   # the late robot replays while the others are in their final phase
        late.add_step(t)
        team.iterate(FINAL_BLOCK)
        assert not any([f.finished() for f in finals])
    restarts = [f.restarts for f in finals]
    assert max(restarts) > 0
    while not all([f.finished() for f in finals]):
        team.iterate()
    assert all(f.stopped == "converged" and f.iterations >= FINAL_BLOCK * (r + FINAL_SETTLE)
               for f, r in zip(finals, restarts))
    quiet = FinalPhase(late)
    while not quiet.finished():
        team.iterate()
    assert quiet.restarts == 0 and quiet.stopped == "converged"
    assert FinalPhase(RobotNode(ds, ds.robots[0], CFG)).heard == (0, 0)   # no inter-robot factor yet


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


def test_changed_records_only_and_refreshed(ds):
    """With a threshold a record goes out when it changed, and at least every ``refresh`` iterations,
    once per iteration however often outgoing is called."""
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


def test_robot_processes_write_perturb_and_map_covariances(tmp_path):
    """Over Zenoh, after their final phase, the robot processes run the covariance phase together
    (Perturb-and-MAP over the links) and write its covariances, saying so in stats.json."""
    ds3 = simulate(SimConfig(robots=3, steps=3, seed=2))
    write_dataset(ds3, tmp_path / "ds")
    est, stats = launch_swarm(tmp_path / "ds", tmp_path / "out", timeout=120,
                              extra=["--final-iters", "0", "--settle", "3", "--iters-per-step", "5"])
    for s in stats:
        c = s["covariance"]
        assert c["method"] == "pam" and c["phase"]["fallback"] is None, c
        assert c["phase"]["iterations"] > 0 and c["phase"]["bytes_sent"] > 0 and c["phase"]["members"] == 3
    assert np.all(np.linalg.eigvalsh(est.bm_cov) > 0) and np.all(np.linalg.eigvalsh(est.pose_cov) > 0)


def test_robot_processes_with_a_window_carry_its_lanes(tmp_path):
    """Over Zenoh with a sliding window, every step of every robot process ends with the window lanes'
    phase (the robots wait for each other there, and only there), and the covariance phase at the end
    is the lanes' too: stats.json counts a lane phase per step. Most of them finish with every robot
    (here, all of them); in a fresh clone a robot still compiling its kernels joins late and the first
    step's phase may be given up (1 of 6 in a CI run)."""
    ds3 = simulate(SimConfig(robots=3, steps=5, seed=2))
    write_dataset(ds3, tmp_path / "ds")
    est, stats = launch_swarm(tmp_path / "ds", tmp_path / "out", timeout=180,
                              extra=["--final-iters", "0", "--settle", "3", "--iters-per-step", "5", "--window", "2"])
    for s in stats:
        c = s["covariance"]
        assert c["method"] == "pam" and c["lanes"] == "window" and c["phase"]["fallback"] is None, c
        done, given_up = s["reasons"].get("lane phase", 0), s["reasons"].get("lane phase given up", 0)
        assert done + given_up == ds3.steps + 1 and done > given_up, s["reasons"]
    assert np.all(np.linalg.eigvalsh(est.bm_cov) > 0) and np.all(np.linalg.eigvalsh(est.pose_cov) > 0)


# -- every sensor over the wire ----------------------------------------------------------------------------

NEW_SENSORS = ("range", "bearing", "relative_pose")


def test_edge_ids_name_the_crossing_and_keep_range_bearings():
    """An edge id holds its crossing (channel), step, robots and tags; range-bearing's (channel 0, no tags)
    are wire schema 3's ``(t << 32) | (observer << 16) | target``."""
    from swarmcal.team import edge_fields, edge_id

    t, o, g = np.array([0, 7, 2**24 - 1]), np.array([3, 0, 65535]), np.array([1, 65535, 0])
    old = (t.astype(np.uint64) << np.uint64(32)) | (o.astype(np.uint64) << np.uint64(16)) | g.astype(np.uint64)
    np.testing.assert_array_equal(edge_id(t, o, g), old)
    f = edge_fields(edge_id(t, o, g, channel=[15, 1, 2], observer_tag=[3, 0, 1], target_tag=[2, 3, 0]))
    assert [f[k].tolist() for k in ("t", "observer", "target", "channel", "observer_tag", "target_tag")] == [
        t.tolist(), o.tolist(), g.tolist(), [15, 1, 2], [3, 0, 1], [2, 3, 0]]


@pytest.mark.parametrize("sensor", NEW_SENSORS)
def test_every_sensor_crosses_the_wire(sensor):
    """Each catalogue sensor's crossing, whatever its variable (range: the target tag's world point and
    offset in R^4; bearing: the marker in R^3; relative pose: the target's pose in SE(3)), goes over the
    encoded boundary messages as range-bearing's does: with float64 records every iteration the nodes reach
    the union graph's GBP solution, tags included. F8's check refuses the odd rank-deficient bearing message
    (rank 2 on R^3) that round-off left a little indefinite (its last message stands): 4 of ~800 here; the
    default F4 sends a Cholesky factor and refuses none (the Zenoh test below)."""
    from swarmcal.deploy.messages import var_kind

    ds = simulate(SimConfig(robots=3, steps=4, seed=1, sensors=(sensor,)))
    union = solve(ds, SolverConfig(iters_per_step=10, batch=True, batch_iterations=300)).estimate
    team = InProcessTeam(ds, CFG, wire=FULL)
    est = team.run(settle=300)
    np.testing.assert_allclose(positions(est), positions(union), atol=1e-6)
    np.testing.assert_allclose(est.T_BS, union.T_BS, atol=1e-6)
    if sensor == "range":
        np.testing.assert_allclose(est.tags, union.tags, atol=1e-6)
    node = team.nodes[0]
    crossing = node.team.crossings[-1]
    assert crossing.batch == sensor and node.graph.batches[crossing.remote].n > 0
    assert var_kind(node.graph.stores[crossing.store].group) in {b.vk for b in node.boundary}
    stats = [n.stats for n in team.nodes]
    assert all(s.records_applied > 0 and s.invalid_records <= 0.01 * s.records_applied and s.invalid_batches == 0
               for s in stats)


def test_a_record_of_another_crossing_kind_is_refused_not_raised():
    """A record naming a crossing the team lacks, or another variable kind than its crossing's, is dropped and
    counted; the good records of the batch are applied."""
    from swarmcal.team import edge_id

    ds = simulate(SimConfig(robots=3, steps=2, seed=1, sensors=("range",)))
    team = _warm(ds)
    victim, sender = team.nodes[0], team.nodes[1]
    good = [p for r, p in sender.outgoing(time.time_ns()) if r == victim.id][0]
    rec = decode_batch(good).records
    r4 = rec[VarKind.R4]
    wrong = EdgeRecords(VarKind.R3, edge_id([1, 1], [0, 1], [1, 0], channel=[1, 5]), np.zeros((2, 3)),
                        np.zeros((2, 3)), np.zeros((2, 3, 3)))   # range's channel with R^3; a channel it lacks
    payload = encode_batch(decode_batch(good).kind, sender.id, victim.id, time.time_ns(), np.zeros(3), [r4, wrong])
    before = victim.stats.records_applied, victim.stats.invalid_records
    victim.receive_many([(sender.id, payload)])
    assert victim.stats.invalid_records - before[1] == 2
    assert victim.stats.records_applied - before[0] == len(r4) > 0


def test_robot_processes_solve_every_sensor_as_in_process(tmp_path):
    """Over Zenoh, robot processes on a version-2 dataset with range (tags), bearing and relative-pose sensors
    end at the in-process solve; the covariance phase, which couples range-bearing crossings only, gives up
    and says why (the estimate keeps the local covariances)."""
    ds3 = simulate(SimConfig(robots=3, steps=3, seed=2, sensors=NEW_SENSORS))
    write_dataset(ds3, tmp_path / "ds")
    ref = solve(ds3, SolverConfig()).estimate
    est, stats = launch_swarm(tmp_path / "ds", tmp_path / "out", timeout=300, extra=["--settle", "3"])
    np.testing.assert_allclose(positions(est), positions(ref), atol=1e-5)
    np.testing.assert_allclose(est.T_BS, ref.T_BS, atol=1e-5)
    np.testing.assert_allclose(est.tags, ref.tags, atol=1e-5)
    for s in stats:
        assert s["records_applied"] > 0 and s["invalid_records"] == 0, s
        assert "range-bearing crossings only" in s["covariance"]["phase"]["fallback"], s["covariance"]
