"""Crash-safe robot state: resume bit for bit, refuse anything unusable, survive a kill mid-write."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import tracemalloc

import numpy as np
import pytest

from swarmcal.deploy import state as S
from swarmcal.deploy.node import InProcessTeam, RobotNode
from swarmcal.deploy.process import _resume
from swarmcal.sim import SimConfig, simulate
from swarmcal.team import SolverConfig

CFG = SolverConfig(iters_per_step=4)


@pytest.fixture(scope="module")
def ds():
    return simulate(SimConfig(robots=3, steps=6, seed=3))


def run(team: InProcessTeam, steps: range) -> None:
    for t in steps:
        for node in team.nodes:
            node.add_step(t)
        team.iterate(CFG.iters_per_step)


def snapshot(node: RobotNode) -> dict:
    return {n: st.values[: st.n].copy() for n, st in node.graph.stores.items()}


def assert_same(a: dict, b: dict) -> None:
    assert a.keys() == b.keys()
    for n in a:
        np.testing.assert_array_equal(a[n], b[n], err_msg=n)


@pytest.fixture
def saved(ds, tmp_path):
    """A team run to step 3, robot 1's state written to tmp_path; (team, node, folder)."""
    team = InProcessTeam(ds, CFG)
    run(team, range(4))
    node = team.nodes[1]
    S.write_state(tmp_path, *node.state())
    return team, node, tmp_path


def test_resume_continues_bit_for_bit(ds, saved):
    """A robot restored into a fresh node and the team going on equals a team never interrupted."""
    resumes_bit_for_bit(ds, *saved)


def test_resume_with_every_sensor_continues_bit_for_bit(tmp_path):
    """So does a robot of a team with range (tags), bearing and relative-pose sensors: its state carries the
    remote factors and mirrors of every crossing, and the sent-message tables of every boundary (a pose's)."""
    ds = simulate(SimConfig(robots=3, steps=6, seed=3, sensors=("range", "bearing", "relative_pose")))
    team = InProcessTeam(ds, CFG)
    run(team, range(4))
    node = team.nodes[1]
    assert all(len(sent.ids) for sent in node.sent[1:])   # (range-bearing's own crossing has no rows here)
    S.write_state(tmp_path, *node.state())
    resumes_bit_for_bit(ds, team, node, tmp_path)


def resumes_bit_for_bit(ds, team: InProcessTeam, node: RobotNode, folder) -> None:
    """Restore ``node`` (saved in ``folder`` after step 3) into a fresh node of ``team`` and check the team
    going on against one never interrupted."""
    fresh = RobotNode(ds, node.id, CFG)
    assert _resume(fresh, folder, node.id) == {"resumed_from_step": 4}
    assert fresh.steps_added == 4 and fresh.stats.iterations == node.stats.iterations
    team.nodes[1] = fresh
    reference = InProcessTeam(ds, CFG)
    run(reference, range(4))
    run(team, range(4, ds.steps + 1))
    run(reference, range(4, ds.steps + 1))
    for a, b in zip(team.nodes, reference.nodes):
        assert_same(snapshot(a), snapshot(b))
    np.testing.assert_array_equal(team.nodes[1].estimate().poses, reference.nodes[1].estimate().poses)


def _refused(node: RobotNode, data: bytes, match: str) -> None:
    before = snapshot(node)
    with pytest.raises(S.StateError, match=match):
        node.restore(*S.decode_state(data))
    assert_same(snapshot(node), before)


def test_unusable_state_is_refused_and_set_aside(ds, saved):
    team, node, folder = saved
    data = (folder / S.STATE_FILE).read_bytes()
    victim = RobotNode(ds, node.id, CFG)
    victim.add_step(0)
    for bad, match in [(data[: len(data) // 2], "truncated"), (data[:10], "truncated"),
                       (b"XXXXXXXX" + data[8:], "magic"), (data[:8] + b"\x09" + data[9:], "version"),
                       (data[:-40] + bytes([data[-40] ^ 1]) + data[-39:], "checksum")]:
        _refused(victim, bad, match)
    arrays, meta = node.state()
    other = team.nodes[2].state()
    _refused(victim, S.encode_state(*other), "another")           # another robot's state
    broken = dict(arrays, **{"team/tables": np.full_like(arrays["team/tables"], 10**6)})
    _refused(victim, S.encode_state(broken, meta), "outside")                      # indices out of range
    nan = dict(arrays, **{"graph/store/T_WB/values": np.full_like(arrays["graph/store/T_WB/values"], np.nan)})
    _refused(victim, S.encode_state(nan, meta), "not finite")
    missing = {k: v for k, v in arrays.items() if k != "graph/batch/odometry/edge1/f2v_eta"}
    _refused(victim, S.encode_state(missing, meta), "missing")
    (folder / S.STATE_FILE).write_bytes(data[:-7])
    fresh = RobotNode(ds, node.id, CFG)
    result = _resume(fresh, folder, node.id)                                       # refused, set aside
    assert result["resumed_from_step"] is None and "truncated" in result["rejected"]
    assert not (folder / S.STATE_FILE).exists() and (folder / f"{S.STATE_FILE}.rejected-0").exists()
    assert fresh.steps_added == 0 and _resume(fresh, folder, node.id) == {"resumed_from_step": None}


def test_kill_during_the_write_leaves_the_old_state(ds, saved, tmp_path):
    """SIGKILL after the new state's bytes are written, before the rename: the old state stands, whole."""
    team, node, folder = saved
    old = (folder / S.STATE_FILE).read_bytes()
    run(team, range(4, 6))
    arrays, meta = node.state()
    np.savez(tmp_path / "new.npz", **{k.replace("/", "|"): v for k, v in arrays.items()})
    (tmp_path / "meta.json").write_text(__import__("json").dumps(meta))
    child = f"""
import json, os, sys, time, numpy as np
from swarmcal.deploy import state as S
arrays = {{k.replace("|", "/"): v for k, v in np.load({str(tmp_path / "new.npz")!r}).items()}}
meta = json.load(open({str(tmp_path / "meta.json")!r}))
def hang(fd):
    print("writing", flush=True)
    time.sleep(60)
os.fsync = hang
S.write_state({str(folder)!r}, arrays, meta)
"""
    p = subprocess.Popen([sys.executable, "-c", child], stdout=subprocess.PIPE, text=True)
    assert p.stdout.readline().strip() == "writing"
    os.kill(p.pid, signal.SIGKILL)
    p.wait()
    leftovers = list(folder.glob(f".{S.STATE_FILE}.tmp-*"))
    assert leftovers and (folder / S.STATE_FILE).read_bytes() == old
    fresh = RobotNode(ds, node.id, CFG)
    assert _resume(fresh, folder, node.id) == {"resumed_from_step": 4}      # the old state, whole
    assert not list(folder.glob(f".{S.STATE_FILE}.tmp-*"))                   # the torn write is cleared


def test_write_is_atomic_and_fsynced(saved, monkeypatch):
    _, node, folder = saved
    synced = []
    real = os.fsync
    monkeypatch.setattr(os, "fsync", lambda fd: (synced.append(os.path.isdir(f"/proc/self/fd/{fd}")), real(fd)))
    S.write_state(folder, *node.state())
    assert synced == [False, True]          # the file, then its folder
    arrays, meta = S.read_state(folder)
    assert meta["team"]["steps_added"] == node.steps_added and meta["robot"] == node.id


def test_a_save_copies_nothing_of_the_state(tmp_path):
    """A save streams the arrays to the file (a strided one in small pieces): its allocations peak far
    below the state's size (a copy of it per save stayed in the heap and stepped the RSS up)."""
    rng = np.random.default_rng(0)
    arrays = {"dense": rng.normal(size=(2000, 12, 12)),
              "strided": rng.integers(-1, 9, size=(3, 16, 8192))[:, :, :5000], "flags": rng.random(999) < 0.5}
    size = sum(a.nbytes for a in arrays.values())
    tracemalloc.start()
    try:
        base = tracemalloc.get_traced_memory()[0]
        S.write_state(tmp_path, arrays, {"robot": "r000"})
        peak = tracemalloc.get_traced_memory()[1] - base
    finally:
        tracemalloc.stop()
    assert peak < size / 20, (peak, size)
    back, meta = S.read_state(tmp_path)
    assert meta == {"robot": "r000"} and back.keys() == arrays.keys()
    for name, a in arrays.items():
        np.testing.assert_array_equal(back[name], a)
    assert (tmp_path / S.STATE_FILE).read_bytes() == S.encode_state(arrays, meta)


def test_resume_with_window_lanes_continues_bit_for_bit(ds, tmp_path):
    """With a window and its lanes (every step's lane phase over the links), a robot restored into a fresh
    node carries on as if never interrupted: its lanes' draws, the last phase's lane steps and its
    conditionals' lanes are in the state, so the team's covariances, smoothed ones included, are those of
    a team never interrupted, bit for bit."""
    cfg = SolverConfig(iters_per_step=4, window=2)

    def steps(team: InProcessTeam, ts: range) -> None:
        for t in ts:
            for node in team.nodes:
                node.add_step(t)
            team.iterate(cfg.iters_per_step)
            team._drive([(n.lane_phase([m.id for m in team.nodes]), n, link) for n, link in zip(team.nodes, team.links)])
            for node in team.nodes:
                node.step_done(t, cfg.iters_per_step)

    team, reference = InProcessTeam(ds, cfg), InProcessTeam(ds, cfg)
    steps(team, range(4))
    steps(reference, range(4))
    S.write_state(tmp_path, *team.nodes[1].state())
    fresh = RobotNode(ds, team.nodes[1].id, cfg)
    assert _resume(fresh, tmp_path, fresh.id) == {"resumed_from_step": 4}
    assert fresh.team.conditional_lanes.keys() == team.nodes[1].team.conditional_lanes.keys() != set()
    team.nodes[1] = fresh
    for t in (team, reference):
        steps(t, range(4, ds.steps + 1))
        t.covariance_phase()
    for a, b in zip(team.nodes, reference.nodes):
        ea, eb = a.estimate(), b.estimate()
        np.testing.assert_array_equal(ea.poses, eb.poses)
        np.testing.assert_array_equal(ea.pose_cov, eb.pose_cov)
        np.testing.assert_array_equal(ea.bm_cov, eb.bm_cov)
    assert a.covariance_cost["lanes"] == "window"
