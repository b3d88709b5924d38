"""The one team graph with its sliding window: 3D windowed solves, the robot node's window, MR.CLAM
robots as nodes, and the wire's planar variables."""

import time

import numpy as np
import pytest

from conftest import MRCLAM
from swarmcal.deploy.node import InProcessTeam, RobotNode
from swarmcal.deploy.transport import InProcessNetwork
from swarmcal.evaluation import evaluate
from swarmcal.lie import SE2
from swarmcal.sim import SimConfig, simulate
from swarmcal.team import OUTPUTS, SolverConfig, Team, run, solve

DATASET6 = MRCLAM / "MRCLAM_Dataset6"


@pytest.fixture(scope="module")
def ds():
    return simulate(SimConfig(robots=4, steps=16, seed=3))


def test_window_keeps_the_graph_bounded_and_smooths_like_the_whole_log(ds):
    whole = solve(ds, SolverConfig(seed=1))
    windowed = {o: solve(ds, SolverConfig(seed=1, window=5, output=o)) for o in OUTPUTS}
    ate = {o: evaluate(r.estimate, ds.groundtruth)["T_WB_ate_m"] for o, r in windowed.items()}
    full = evaluate(whole.estimate, ds.groundtruth)["T_WB_ate_m"]
    assert ate["smoothed"] <= 1.05 * full and ate["lagged"] <= 1.10 * full
    assert ate["filter"] > ate["smoothed"]   # each step's estimate before the later steps came
    assert windowed["smoothed"].stats["conditionals"] == ds.steps + 1 - 5
    assert windowed["lagged"].stats["conditionals"] == 0   # only the smoothed output keeps them
    assert windowed["smoothed"].stats["variables"] < whole.stats["variables"] / 2
    est = windowed["smoothed"].estimate
    assert np.isfinite(est.poses).all() and np.isfinite(est.pose_sigma).all() and (est.pose_sigma > 0).all()


def test_window_size_is_flat_in_the_log_length(ds):
    cfg = SolverConfig(seed=0, window=5, iters_per_step=3)
    team = Team(ds, cfg)
    sizes = []
    run(team, ds.steps + 1, cfg, on_step=lambda t, k: sizes.append(t.size()))
    variables = [v for v, _ in sizes]
    assert variables[8] == variables[-1]   # once the window is full
    factors = np.array([f for _, f in sizes[8:]])
    assert factors.max() <= 1.3 * factors.min()   # the measurements per step vary


def test_node_window_matches_the_in_process_window(ds):
    cfg = SolverConfig(window=4, dropout_internal=0.0, dropout_external=0.0, iters_per_step=30, robust="none")
    a = solve(ds, cfg).estimate
    b = InProcessTeam(ds, cfg).run()
    assert np.abs(a.poses[..., :3, 3] - b.poses[..., :3, 3]).max() < 5e-3
    ea, eb = (evaluate(e, ds.groundtruth)["T_WB_ate_m"] for e in (a, b))
    assert abs(eb / ea - 1) < 0.02


def test_node_rejects_a_team_with_more_than_itself(ds):
    with pytest.raises(ValueError, match="not one of the team"):
        RobotNode(ds, "nobody")


@pytest.mark.skipif(not DATASET6.is_dir(), reason=f"MR.CLAM data not found at {MRCLAM}")
def test_mrclam_robots_as_nodes_match_the_in_process_team():
    """Five MR.CLAM robots, each reading only its own files, over an in-process network: within
    10% of the in-process team's smoothed ATE on the first 20 s."""
    from swarmcal.mrclam import PlanarConfig, read_mrclam, solve_mrclam
    from swarmcal.mrclam.node import robot_source
    from swarmcal.evaluation import planar_errors

    cfg, K = PlanarConfig(noise="paper", iters_per_step=10, max_iters_per_step=10), 21
    sources = [robot_source(DATASET6, f"Robot{k}", cfg, steps=K) for k in range(1, 6)]
    net = InProcessNetwork()
    nodes = [RobotNode(src, f"Robot{k}", cfg) for k, src in zip(range(1, 6), sources)]
    links = [net.endpoint(n.id) for n in nodes]
    for t in range(K):
        for n in nodes:
            n.add_step(t)
        for _ in range(cfg.iters_per_step):
            for n, link in zip(nodes, links):
                for sender, payload in link.receive():
                    n.receive(sender, payload)
                n.iterate()
            for n, link in zip(nodes, links):
                for receiver, payload in n.outgoing(time.time_ns()):
                    link.send(receiver, payload)
        for n in nodes:
            n.step_done(t, cfg.iters_per_step)
    assert all(n.stats.records_applied > 0 and n.stats.invalid_batches == 0 for n in nodes)
    poses = np.stack([SE2.as_xytheta(n.result().smoothed[0]) for n in nodes])
    log = read_mrclam(DATASET6, allow_missing_robots=True)
    ref = solve_mrclam(log, cfg, steps=K)
    distributed = planar_errors(poses, ref.groundtruth)["T_WB_ate_m"]
    assert distributed <= 1.10 * ref.metrics["smoothed_T_WB_ate_m"]


@pytest.mark.skipif(not DATASET6.is_dir(), reason=f"MR.CLAM data not found at {MRCLAM}")
def test_swarm_on_a_mrclam_folder_writes_what_mrclam_writes(tmp_path, capsys):
    """Five robot processes over Zenoh on loopback on the first 40 s of dataset 6 (10 steps leave the
    window of 30): the files of ``swarmcal mrclam``, a smoothed ATE within 10% of it, and the smoothed
    covariances carried back through each robot's conditionals."""
    import json

    from swarmcal.cli import main

    flags = ["--duration", "40", "--noise", "paper", "--no-plot", "--quiet"]
    assert main(["mrclam", str(DATASET6), "--out", str(tmp_path / "m"), *flags]) == 0
    assert main(["swarm", str(DATASET6), "--out", str(tmp_path / "s"), *flags, "--covariance", "pam"]) == 0
    for name in ("Robot1.tum", "Robot5.tum", "calibration.csv", "metrics.json"):
        assert (tmp_path / "s" / name).is_file(), name
    ref, swarm = (json.loads((tmp_path / d / "metrics.json").read_text())["metrics"] for d in ("m", "s"))
    assert swarm["smoothed_T_WB_ate_m"] <= 1.10 * ref["smoothed_T_WB_ate_m"]
    rows = np.loadtxt(tmp_path / "s" / "Robot3.tum")
    assert rows.shape == (41, 8) and np.isfinite(rows).all()
    # each robot's smoothed covariances are carried back through its conditionals, as in-process: for
    # the 10 steps that left the window they are not the lagged ones, and narrower on the whole (not
    # step by step: each lagged one is the local solve of its moment, with the asynchronous messages then)
    robot = np.load(tmp_path / "s" / "robots" / "Robot3" / "robot.npz")
    smoothed, lagged = (np.trace(robot[k], axis1=1, axis2=2)[:10] for k in ("smoothed_cov", "lagged_cov"))
    assert np.isfinite(robot["smoothed_cov"]).all() and (np.linalg.eigvalsh(robot["smoothed_cov"]) > 0).all()
    assert np.abs(smoothed / lagged - 1).max() > 1e-3 and smoothed.sum() < lagged.sum()
    # asked for Perturb-and-MAP, a MR.CLAM robot says it writes its local covariances, and why
    cov = json.loads((tmp_path / "s" / "robots" / "Robot3" / "stats.json").read_text())["covariance"]
    assert cov["method"] == "local" and cov["requested"] == "pam" and "MR.CLAM" in cov["reason"]


def test_a_given_noise_model_is_used_as_given():
    from swarmcal.mrclam import NoiseModel, PlanarConfig, noise_model, prepare
    from test_planar import synthetic_log

    with pytest.raises(ValueError, match="range_bearing_sigma"):
        PlanarConfig(noise="given")
    sigma = [[0.1, 0.02], [0.2, 0.03], [0.3, 0.04]]
    cfg = PlanarConfig(noise="given", range_bearing_sigma=sigma)
    model = noise_model(prepare(synthetic_log(duration=5.0), cfg), cfg)
    np.testing.assert_array_equal(model.range_bearing, sigma)
    np.testing.assert_array_equal(model.odometry, NoiseModel.paper(3).odometry)
    odometry = [0.04, 0.02, 0.03]
    given = PlanarConfig(noise="given", range_bearing_sigma=sigma, odometry_sigma=odometry)
    np.testing.assert_array_equal(noise_model(prepare(synthetic_log(duration=5.0), given), given).odometry, odometry)
    with pytest.raises(ValueError, match="odometry_sigma"):
        bad = PlanarConfig(noise="given", range_bearing_sigma=sigma, odometry_sigma=[0.04, 0.0, 0.03])
        noise_model(prepare(synthetic_log(duration=5.0), bad), bad)
    with pytest.raises(ValueError, match="one per robot"):
        bad = PlanarConfig(noise="given", range_bearing_sigma=sigma[:2])
        noise_model(prepare(synthetic_log(duration=5.0), bad), bad)


@pytest.mark.skipif(not DATASET6.is_dir(), reason=f"MR.CLAM data not found at {MRCLAM}")
def test_the_launcher_gives_every_robot_the_fitted_model_odometry_included():
    """``swarmcal swarm``'s noise model for the robots is the in-process fit, its measured odometry
    heading sigma with it, and the gatherer reports the same."""
    from swarmcal.deploy.source import team_noise_model
    from swarmcal.mrclam import NoiseModel, PlanarConfig, noise_model, prepare, read_mrclam

    cfg = PlanarConfig()
    given = team_noise_model(DATASET6, cfg, duration=90.0)
    model = noise_model(prepare(read_mrclam(DATASET6, allow_missing_robots=True), cfg), cfg, steps=91)
    assert given.noise == "given" and given.range_bearing_sigma == model.range_bearing.tolist()
    assert given.odometry_sigma == model.odometry.tolist() and model.odometry[2] < NoiseModel.paper(1).odometry[2]
    np.testing.assert_array_equal(given.odometry_sigmas(), model.odometry)   # what the gatherer reports


@pytest.mark.skipif(not DATASET6.is_dir(), reason=f"MR.CLAM data not found at {MRCLAM}")
def test_a_landmark_window_carries_no_lanes_and_writes_pam_of_its_graph():
    """MR.CLAM's window folds its landmark factors' messages into the landmarks' priors, which have no
    lanes (:attr:`TeamGraph.carries_lanes`): ``pam`` there is Perturb-and-MAP of the window's graph, and
    every recorded covariance is finite and positive definite; a 3D team's window carries them."""
    from swarmcal.mrclam import PlanarConfig, read_mrclam, solve_mrclam

    cfg = PlanarConfig(noise="paper", covariance="pam", window=5, iters_per_step=5, max_iters_per_step=5)
    res = solve_mrclam(read_mrclam(DATASET6, allow_missing_robots=True), cfg, steps=12)
    for name, cov in res.pose_covariance.items():
        assert np.isfinite(cov).all() and (np.linalg.eigvalsh(cov) > 0).all(), name
    assert Team(simulate(SimConfig(robots=2, steps=2, seed=0)), SolverConfig(window=5)).carries_lanes


def test_a_windowed_solve_reports_what_its_lanes_cost(ds):
    """The per-step lane solves' CPU time and bytes are in the solve's stats; without a window the
    phase runs once, at the end, and nothing is recorded per step."""
    windowed = solve(ds, SolverConfig(seed=1, window=5)).stats["covariance"]
    assert windowed["lanes"] == "window" and windowed["recorded_cpu_s"] > 0
    assert windowed["recorded_bytes_per_robot"] > windowed["extra_bytes_per_robot_mean"] > 0
    whole = solve(ds, SolverConfig(seed=1)).stats["covariance"]
    assert "lanes" not in whole and whole["recorded_cpu_s"] == 0 and whole["recorded_bytes_per_robot"] == 0


@pytest.mark.parametrize("window", [None, 4])
def test_with_no_links_no_robot_learns_from_another(ds, window):
    """Robots that never talk (communication range 0): robot 0's estimate does not move when another
    robot's odometry changes, with a window or without. A factor across a link that is down starts where its
    measurement puts the target (as a robot node's mirror does), and the window's elimination takes it
    as it last heard it (its received point and message), not the other robot's current belief."""
    from dataclasses import replace

    from swarmcal.lie import SE3

    odometry = ds.odometry.copy()
    odometry[1] = SE3.compose(odometry[1], SE3.exp(np.tile([0.05, -0.03, 0.02, 0.01, 0.0, -0.02], (ds.steps, 1))))
    cfg = SolverConfig(seed=2, window=window, comm_range=0.0)
    a, b = (solve(d, cfg).estimate for d in (ds, replace(ds, odometry=odometry)))
    assert np.abs(a.poses[1] - b.poses[1]).max() > 1e-2   # robot 1 itself moved
    np.testing.assert_allclose(a.poses[0], b.poses[0], atol=1e-9)
