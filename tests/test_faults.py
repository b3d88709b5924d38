"""Fault injection in swarm (kill / partition / leave), resume after a kill, solver settings forwarded."""

from __future__ import annotations

import dataclasses
import importlib.metadata
import json
import math

import numpy as np
import pytest

from swarmcal.deploy.node import InProcessTeam
from swarmcal.deploy.process import MAX_SAMPLES, Samples, read_solver_config, write_solver_config
from swarmcal.deploy.swarm import Fault, parse_fault, run_swarm
from swarmcal.io import write_dataset
from swarmcal.sim import SimConfig, simulate
from swarmcal.team import SolverConfig
from swarmcal.team.solve import FINAL_BLOCK

#: another valid value of every string option of SolverConfig
OTHER_CHOICE = {"robust": "huber", "regulariser": "paper", "marginalisation": "messages", "output": "filter",
                "backend": "numpy", "covariance": "beliefs"}


def test_fault_flags_parse():
    assert parse_fault("kill:r001@5+3") == Fault("kill", ("r001",), 5.0, 3.0)
    assert parse_fault("partition:r000,r002@1.5+2") == Fault("partition", ("r000", "r002"), 1.5, 2.0)
    assert parse_fault("leave:r3@8") == Fault("leave", ("r3",), 8.0, None)
    for bad in ("kill:r001@5", "leave:r1@3+2", "partition:r1@1+1", "partition:r1,r1@1+1", "kill:r1,r2@1+1",
                "explode:r1@1+1", "kill:@1+1", "kill:r/1@1+1", "kill:r1@x+1"):
        with pytest.raises(ValueError, match="--fault"):
            parse_fault(bad)


def test_samples_stay_bounded_and_span_the_run():
    """A robot running for days keeps at most MAX_SAMPLES samples, thinned evenly over the whole run."""
    s = Samples(start=0.0, period=1.0)
    for t in np.arange(0.0, 3.0 * MAX_SAMPLES, 0.25):
        s.take(float(t), queue=3, steps=int(t))
    times = np.array([r[0] for r in s.rows])
    assert len(s.rows) < MAX_SAMPLES and s.period == 4.0
    assert times[0] == 0.0 and times[-1] >= 3.0 * MAX_SAMPLES - s.period
    assert np.allclose(np.diff(times), s.period)
    assert all(r[2] == 3 and r[3] == int(r[0]) for r in s.rows)

def every_option_changed() -> SolverConfig:
    """A SolverConfig whose every field differs from the default (a new field must be added here)."""
    d = SolverConfig()
    values = {}
    for f in dataclasses.fields(SolverConfig):
        v = getattr(d, f.name)
        if isinstance(v, bool):
            values[f.name] = not v
        elif isinstance(v, int):
            values[f.name] = v + 2
        elif isinstance(v, float):
            values[f.name] = 1e6 if math.isinf(v) else v + 0.125
        elif v is None:
            values[f.name] = 7
        else:
            values[f.name] = OTHER_CHOICE[f.name]
    changed = SolverConfig(**values)
    assert all(getattr(changed, f.name) != getattr(d, f.name) for f in dataclasses.fields(SolverConfig))
    return changed


def test_solver_config_file_round_trip_and_errors(tmp_path):
    cfg = every_option_changed()
    assert read_solver_config(write_solver_config(cfg, tmp_path / "s.json")) == cfg
    raw = dataclasses.asdict(cfg)
    for broken, match in [({**raw, "extra": 1}, "unknown"), ({k: v for k, v in raw.items() if k != "seed"}, "missing"),
                          ({**raw, "iters_per_step": "30"}, "iters_per_step"), ({**raw, "robust": "x"}, "robust")]:
        (tmp_path / "b.json").write_text(json.dumps(broken))
        with pytest.raises(ValueError, match=match):
            read_solver_config(tmp_path / "b.json")


def _dataset(tmp_path_factory, robots: int, steps: int, seed: int):
    ds = simulate(SimConfig(robots=robots, steps=steps, seed=seed))
    path = tmp_path_factory.mktemp("ds") / "ds"
    write_dataset(ds, path)
    return ds, path


@pytest.fixture(scope="module")
def tiny(tmp_path_factory):
    return _dataset(tmp_path_factory, 2, 2, 4)


def test_every_solver_option_reaches_the_robot(tiny, tmp_path):
    """swarm hands each robot the SolverConfig itself (every field), and the comm model acts there."""
    pytest.importorskip("zenoh")
    ds, path = tiny
    cfg = every_option_changed()
    cfg.comm_failure = 0.5
    run = run_swarm(path, tmp_path / "out", cfg, ["--settle", "1", "--final-threshold", "0"], timeout=120)
    for stats in run.robots:   # each robot's stats.json, with the version that wrote it
        assert stats["swarmcal_version"] == importlib.metadata.version("swarmcal")
        for f in dataclasses.fields(SolverConfig):
            assert stats["solver"][f.name] == getattr(cfg, f.name), f.name
    assert sum(s["comm_failures"] for s in run.robots) > 0
    assert all(s["records_applied"] > 0 for s in run.robots)
    for stats in run.robots:   # the final iterations after the replay (final_iters, final_tol) ran there
        final = stats["final"]
        assert (final["most"], final["tol"], final["wire_threshold"]) == (cfg.final_iters, cfg.final_tol, 0.0)
        assert final["stopped"] in ("converged", "still", "final_iters") and 0 < final["iterations"] <= cfg.final_iters
        assert len(final["block_moves"]) + final["restarts"] <= -(-final["iterations"] // FINAL_BLOCK)
        assert stats["iterations"] >= final["iterations"] and stats["done_s"] <= stats["wall_s"]


@pytest.fixture(scope="module")
def team4(tmp_path_factory):
    return _dataset(tmp_path_factory, 4, 14, 5)


def test_kill_partition_and_leave_are_applied(team4, tmp_path):
    """A killed robot resumes from its state and its estimate is whole; a partition cuts both ways;
    a robot that leaves is cut by the others; the run reports who was down and when."""
    pytest.importorskip("zenoh")
    ds, path = team4
    r0, r1, r2, r3 = ds.robots
    faults = [parse_fault(f) for f in (f"kill:{r1}@1.5+1", f"partition:{r0},{r2}@0.5+2", f"leave:{r3}@2")]
    # the final phase (bounded by iterations, not seconds) makes the accuracy check independent of the
    # machine's load: with --rate a loaded robot's steps get fewer iterations
    cfg = SolverConfig(iters_per_step=10, final_iters=300)
    run = run_swarm(path, tmp_path / "out", cfg, ["--rate", "4", "--settle", "4", "--state-every", "1"], faults,
                    timeout=120)
    assert [s["fault"] for s in run.down[r1]] == ["kill"] and run.down[r1][0]["to_s"] >= 2.5
    assert run.down[r3][0]["fault"] == "leave" and run.down[r3][0]["to_s"] is None
    stats = {s["robot"]: s for s in run.robots}
    assert stats[r1]["state"]["resumed_from_step"] >= 1          # resumed, not from nothing
    assert stats[r1]["steps_added"] == ds.steps + 1
    assert stats[r1]["replay"]["first_step"] == stats[r1]["state"]["resumed_from_step"]
    for me, other in ((r0, r2), (r2, r0)):   # the partition, both ways (healed if the robot was still there)
        assert [c["cut"] for c in stats[me]["cuts"]] in ([[other]], [[other], []])
    events = {(e["robot"], e["event"]) for e in stats[r0]["membership"]}
    assert {(r1, "leave"), (r1, "join"), (r3, "leave")} <= events
    for r in (r0, r1, r2):   # their covariance phase summarises the robot that left by its last messages
        c = stats[r]["covariance"]
        assert c["method"] == "pam" and c["phase"]["summarised"]["robots"] == [r3], c
    reference = InProcessTeam(ds, cfg).run(settle=100)
    truth = ds.groundtruth.poses[:3, :, :3, 3]

    def rmse(est):  # of the robots that stayed (the one that left took its measurements with it)
        return float(np.sqrt(np.mean(np.sum((est.poses[:3, :, :3, 3] - truth) ** 2, axis=-1))))

    assert rmse(run.estimate) <= 1.25 * rmse(reference)


def test_bad_fault_and_solver_config_exit_2(tiny, tmp_path, capsys):
    from swarmcal.cli import main

    _, path = tiny
    assert main(["swarm", str(path), "--out", str(tmp_path / "o"), "--fault", "kill:r000@5"]) == 2
    assert "--fault 'kill:r000@5'" in capsys.readouterr().err
    assert main(["swarm", str(path), "--out", str(tmp_path / "o"), "--fault", "kill:nobody@1+1"]) == 2
    assert "nobody" in capsys.readouterr().err
    (tmp_path / "s.json").write_text("{}")
    assert main(["robot", str(path), "--id", "r000", "--out", str(tmp_path / "r"),
                 "--solver-config", str(tmp_path / "s.json")]) == 2
    assert "s.json" in capsys.readouterr().err
    assert main(["robot", str(path), "--id", "r000", "--out", str(tmp_path / "r"), "--final-threshold", "-1"]) == 2
    assert "argument --final-threshold: must be a number >= 0" in capsys.readouterr().err


def test_a_killed_robot_with_a_window_rejoins_the_lane_phases(team4, tmp_path):
    """With a window its lanes (every step ends with the team's lane phase): a robot killed and resumed
    from an older state is behind its peers; it runs the steps it replays without them (they are past
    them, as their messages show) and the others are not held up: the run ends, every robot ran its lane
    phases (or says why one was given up) and writes positive definite covariances, the window lanes' where
    its final phase finished (measured by hand on 4 x 30 with ``swarmcal swarm ... --window 5 --fault
    kill:r001@4+2``: 25 s, none of the others' lane phases given up; with ``--rate 2 --fault kill:r001@5+3``,
    before the robots told a peer past their step from one in it, the restarted robot waited 30 s a step
    for peers past its steps and the run did not end in 10 min)."""
    pytest.importorskip("zenoh")
    ds, path = team4
    r1 = ds.robots[1]
    cfg = SolverConfig(iters_per_step=5, window=3, final_iters=0)
    run = run_swarm(path, tmp_path / "out", cfg, ["--settle", "3", "--state-every", "1"],
                    [parse_fault(f"kill:{r1}@4+1")], timeout=150)
    stats = {s["robot"]: s for s in run.robots}
    assert [d["to_s"] is not None for d in run.down.get(r1, [])] == [True], run.down   # killed once, and back
    # it resumes from its last saved step, or from its logs if the kill came before its first save (a fresh
    # clone's CI once killed it still in step 0, its first lane phase regrouping while the robots found each
    # other): behind its peers either way
    resumed = stats[r1]["state"]["resumed_from_step"]
    assert (resumed is None or resumed >= 0) and stats[r1]["steps_added"] == ds.steps + 1, stats[r1]["state"]
    for s in stats.values():   # every robot ends every step with its lane phase, or gives it up and says why
        r = s["reasons"]
        assert r.get("lane phase", 0) > 0 and len(s["lane_phases_given_up"]) == r.get("lane phase given up", 0), r
        c = s["covariance"]   # (under load the final phase may fall back after a kill: then it says why)
        assert c["method"] == "pam" and c["lanes"] == "window" or c["method"] == "local" and c["phase"]["fallback"], c
    assert np.all(np.linalg.eigvalsh(run.estimate.pose_cov) > 0)


def test_robots_launched_in_a_random_order_wait_for_the_team(tiny, tmp_path):
    """``swarm --launch-jitter``: the processes start in a random order seconds apart; each fresh robot
    waits for the whole roster before its first step (``assembled``), so the first one waited for the
    last, and none started without a peer."""
    pytest.importorskip("zenoh")
    from swarmcal.cli import _launch_delays

    ds, path = tiny
    delays = _launch_delays(path, "dataset", 4.0, 1)
    assert sorted(delays) == sorted(ds.robots) and max(delays.values()) - min(delays.values()) > 0.5
    run = run_swarm(path, tmp_path / "out", None, ["--settle", "1"], timeout=120, launch_delays=delays)
    first, last = min(delays, key=delays.get), max(delays, key=delays.get)
    stats = {s["robot"]: s for s in run.robots}
    assert all(s["assembled"]["missing"] == [] for s in stats.values())
    assert stats[first]["assembled"]["waited_s"] > 0.5 * (delays[last] - delays[first])
    assert all(s["steps_added"] == ds.steps + 1 for s in stats.values())


def test_a_robot_whose_peer_never_comes_names_it_and_goes_on(tiny, tmp_path, capsys):
    pytest.importorskip("zenoh")
    from swarmcal.cli import main
    from swarmcal.deploy.swarm import free_tcp_ports

    ds, path = tiny
    (port,) = free_tcp_ports(1)
    assert main(["robot", str(path), "--id", ds.robots[0], "--out", str(tmp_path / "r"), "--assemble", "1",
                 "--settle", "0.5", "--listen", f"tcp/127.0.0.1:{port}"]) == 0
    assert f"starting without {ds.robots[1]} (not seen in 1 s)" in capsys.readouterr().err
    stats = json.loads((tmp_path / "r" / "stats.json").read_text())
    assert stats["assembled"]["missing"] == [ds.robots[1]] and stats["assembled"]["waited_s"] >= 1.0


def test_robots_close_their_steps_together(tmp_path):
    """A robot slowed down (``--period 0.03``) holds its peers at its pace: each waits for it at every
    step (pace batches) and their replays end with its, as the in-process team closes a step together;
    with ``--pace 0`` they run ahead and end theirs well before it."""
    pytest.importorskip("zenoh")
    ds = simulate(SimConfig(robots=3, steps=10, seed=2))
    write_dataset(ds, tmp_path / "ds")
    slow, fast = ds.robots[1], ds.robots[0]
    flags = ["--settle", "0.5", "--iters-per-step", "5", "--max-iters-per-step", "5", "--final-iters", "0"]
    ends = {}
    for pace in ("2", "0"):
        run = run_swarm(tmp_path / "ds", tmp_path / pace, None, flags + ["--pace", pace], timeout=120,
                        per_robot={slow: ["--period", "0.03"]})
        stats = {s["robot"]: s for s in run.robots}
        assert all(s["steps_added"] == ds.steps + 1 for s in stats.values())
        ends[pace] = {r: s["replay_s"] for r, s in stats.items()}
        if pace == "2":
            assert stats[fast]["pace"]["steps_waited"] >= ds.steps // 2 and stats[fast]["pace"]["timeouts"] == 0
        else:
            assert stats[fast]["pace"] is None
    gap = {pace: e[slow] - e[fast] for pace, e in ends.items()}   # how far the fast robot ran ahead
    assert gap["2"] < 0.25 * gap["0"] and gap["0"] > 1.0
