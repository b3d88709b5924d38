"""The distributed team solve: equality with centralised GBP, communication model, accuracy."""

import numpy as np
import pytest

from swarmcal.evaluation import evaluate
from swarmcal.team import CommunicationModel, SolverConfig, Team, solve
from swarmcal.sim import SimConfig, simulate


@pytest.fixture(scope="module")
def small():
    return simulate(SimConfig(robots=6, steps=6, seed=3))


def test_only_sensor_and_marker_messages_cross_robots(small):
    team = Team(small, SolverConfig())
    for t in range(small.steps + 1):
        team.add_step(t)
    g = team.graph
    for name, batch in g.batches.items():
        for slot, edge in enumerate(batch.edges):
            crossing = edge.external[: batch.n]
            if name == "range_bearing" and slot == 1:
                assert crossing.all()  # observer's factor -> target's t_WM
            else:
                assert not crossing.any(), (name, slot)
    assert team.inter_robot_edges() == len(small.meas_t)


def test_perfect_communication_equals_centralised_gbp(small):
    """Per-robot ownership with a perfect network is exactly GBP on the union graph."""
    cfg = SolverConfig(iters_per_step=10, dropout_internal=0.3, dropout_external=0.3, seed=5)
    distributed = solve(small, cfg)
    central = solve(small, cfg, owners=np.zeros(len(small.robots)))
    assert distributed.stats["inter_robot_edges"] > 0 and central.stats["inter_robot_edges"] == 0
    np.testing.assert_array_equal(distributed.estimate.poses, central.estimate.poses)
    np.testing.assert_array_equal(distributed.estimate.T_BS, central.estimate.T_BS)


def test_zero_range_isolates_robots(small):
    """With a 0 m radio range no inter-robot message arrives: every robot solves alone."""
    cfg = SolverConfig(iters_per_step=5, comm_range=0.0, dropout_internal=0.0, dropout_external=0.0,
                       regulariser="off")  # the regulariser anchors a factor at its stale copy of remote points
    res = solve(small, cfg)
    assert res.stats["inter_robot_messages_sent"] > 0
    assert res.stats["inter_robot_messages_delivered"] == 0
    init = small.initial_guess()
    # T_WB of a robot only moves through inter-robot information, which never arrives
    np.testing.assert_allclose(res.estimate.poses, init.poses, atol=1e-6)


def test_communication_model_range_and_failure():
    comm = CommunicationModel(failure=0.0, radius=5.0, positions=np.array([[0, 0, 0], [3, 0, 0], [9, 0, 0.0]]))
    np.testing.assert_array_equal(comm.in_range(np.array([0, 0, 1]), np.array([1, 2, 2])), [True, False, False])
    assert comm.pairs_in_range() == pytest.approx(1 / 3)


def test_incremental_solve_cuts_initial_errors():
    ds = simulate(SimConfig(robots=12, steps=10, seed=1))
    res = solve(ds, SolverConfig(robust="none"))
    before, after = evaluate(ds.initial_guess(), ds.groundtruth), evaluate(res.estimate, ds.groundtruth)
    assert after["T_WB_ate_m"] < 0.65 * before["T_WB_ate_m"]
    assert after["T_BS_ate_m"] < 0.6 * before["T_BS_ate_m"]
    assert after["T_BS_are_deg"] < 0.5 * before["T_BS_are_deg"]
    assert after["t_BM_ate_m"] < 0.6 * before["t_BM_ate_m"]
    assert len(res.stats["error_per_step"]) == ds.steps + 1
    assert res.estimate.pose_sigma is not None and np.all(res.estimate.pose_sigma > 0)


def test_no_calib_keeps_factory_calibration(small):
    res = solve(small, SolverConfig(calibrate=False, iters_per_step=3))
    np.testing.assert_array_equal(res.estimate.T_BS, small.T_BS)
    np.testing.assert_array_equal(res.estimate.t_BM, small.t_BM)


def test_calibration_factor_sigma_bias_is_below_a_millimetre():
    """The calibration relations are soft constraints; at sigma_c = 1e-3 (the default) the
    centralised solution moves by under 1 mm against a nearly hard constraint (1e-5)."""
    from swarmcal.baselines import levenberg_marquardt

    ds = simulate(SimConfig(robots=5, steps=5, seed=2))
    estimates = []
    for sigma in (SolverConfig().calib_sigma, 1e-5):
        team = Team(ds, SolverConfig(robust="none", calib_sigma=sigma))
        for t in range(ds.steps + 1):
            team.add_step(t)
        assert levenberg_marquardt(team.graph, 400, tol=1e-15, robust=False)["converged"]
        estimates.append(team.estimate(with_sigma=False))
    soft, hard = estimates
    assert SolverConfig().calib_sigma == 1e-3
    assert np.abs(soft.poses[..., :3, 3] - hard.poses[..., :3, 3]).max() < 1e-3
    assert np.abs(soft.t_BM - hard.t_BM).max() < 1e-3


def test_final_phase_reaches_the_centralised_solution():
    """After the last step the solve iterates on until its extrapolated remaining move is small: the
    team's drift, GBP's slowest mode, is then mostly gone, and the test stopped it well before its cap."""
    from swarmcal.baselines import solve_with
    from swarmcal.lie import SE3

    ds = simulate(SimConfig(robots=4, steps=10, seed=3))
    lm = solve_with(ds, "lm", SolverConfig(seed=3)).estimate

    def distance(est):
        d = SE3.translation(est.poses) - SE3.translation(lm.poses)
        return float(np.sqrt(np.mean(np.sum(d * d, axis=-1))))

    protocol = solve(ds, SolverConfig(seed=3, final_iters=0))
    default = solve(ds, SolverConfig(seed=3))
    extra = default.stats["iterations"] - protocol.stats["iterations"]
    assert 0 < extra < 3000
    assert distance(default.estimate) < 0.2 * distance(protocol.estimate)
    assert default.stats["settings"]["final_iters"] == 3000
