"""Marginal covariances of converged GBP graphs (swarmcal.marginals) against exact ones."""

from dataclasses import replace

import numpy as np
from test_gbp import build_graph, dense_solution

from swarmcal.gbp import GBPConfig, Regulariser
from swarmcal.marginals import local_marginals, perturb_and_map

D = 2


def _blocks(cov: np.ndarray, n: int) -> np.ndarray:
    return np.stack([cov[i * D:(i + 1) * D, i * D:(i + 1) * D] for i in range(n)])


def _loopy(rng, owners: np.ndarray, edges: list[tuple[int, int]]):
    """A converged linear-Gaussian GBP graph with variable ``i`` and its unary factor owned by
    ``owners[i]``, a pair factor by its first variable's owner; and the exact marginal blocks."""
    g, rows = build_graph(rng, len(owners), D, edges, GBPConfig(regulariser=Regulariser.off()))
    g.stores["x"].owner[: len(owners)] = owners
    g.batches["unary"].owner[: len(owners)] = owners
    pair = g.batches["pair"]
    pair.owner[: pair.n] = owners[np.array(edges)[:, 0]]
    for e in pair.edges:
        e.external[: pair.n] = owners[e.var[: pair.n]] != pair.owner[: pair.n]
    for _ in range(400):
        g.iterate()
    _, cov = dense_solution(rows, len(owners), D)
    return g, _blocks(cov, len(owners))


def _cycle(lo: int, n: int) -> list[tuple[int, int]]:
    return [(lo + k, lo + (k + 1) % n) for k in range(n)] + [(lo, lo + n // 2)]


def test_local_marginals_are_exact_on_one_owners_loopy_graph():
    """One owner: its exact local solve is the exact marginal (1e-8 relative: the solve's jitter is 1e-9
    of the diagonal), where the GBP beliefs of the same loopy graph are off by more than 1e-4."""
    g, exact = _loopy(np.random.default_rng(0), np.zeros(8, dtype=int), _cycle(0, 8))
    local = local_marginals(g, ["x"]).cov["x"]
    np.testing.assert_allclose(local, exact, rtol=1e-8, atol=1e-12 * np.abs(exact).max())
    beliefs = g.stores["x"].covariance()
    assert np.abs(beliefs - exact).max() > 1e-4 * np.abs(exact).max()


def test_perturb_and_map_matches_exact_marginals_with_loops_across_owners():
    """Three owners in a ring (loops through every owner, where neither the beliefs nor the local
    marginals are exact in general): Perturb-and-MAP with K = 4000 samples matches the exact variances to the
    sampling error, whose relative std is sqrt(2/K) = 2.2% per variance: mean relative error below
    3%, none above 10%."""
    owners = np.repeat([0, 1, 2], 4)
    edges = _cycle(0, 4) + _cycle(4, 4) + _cycle(8, 4) + [(1, 5), (6, 9), (10, 2), (3, 7)]
    g, exact = _loopy(np.random.default_rng(2), owners, edges)
    m = perturb_and_map(g, samples=4000, tol=1e-8, stores=["x"])
    var, ref = np.diagonal(m.cov["x"], axis1=1, axis2=2), np.diagonal(exact, axis1=1, axis2=2)
    rel = np.abs(var / ref - 1.0)
    assert rel.mean() < 0.03 and rel.max() < 0.10, rel
    assert m.info["iterations"] < 100 and (m.extra_bytes > 0).all()


def test_a_singular_system_falls_back_to_the_beliefs(monkeypatch):
    """A forged state can pass the loader and leave a graph whose local system is singular: the
    robot still writes its estimate, with the beliefs' covariances, and says so."""
    from swarmcal import marginals
    from swarmcal.sim import SimConfig, simulate
    from swarmcal.team import SolverConfig, Team, run

    ds = simulate(SimConfig(robots=3, steps=3, seed=0))
    cfg = SolverConfig(iters_per_step=3)
    team = Team(ds, cfg)
    result = run(team, ds.steps + 1, cfg)

    def singular(*args, **kwargs):
        raise RuntimeError("Factor is exactly singular")

    monkeypatch.setattr(marginals, "local_marginals", singular)
    from swarmcal.io import Estimate

    T_BS, t_BM = team.calibration()
    est = Estimate(robots=list(ds.robots), poses=result.smoothed.copy(), T_BS=T_BS, t_BM=t_BM)
    cost = marginals.team_covariance(est, team, result.lagged_cov, "local")
    assert cost["method"] == "beliefs" and "singular" in cost["fallback"]
    assert np.isfinite(est.pose_sigma).all() and (est.pose_sigma > 0).all()


def test_a_window_records_the_methods_covariance_of_every_step():
    """With a window, each step's recorded covariances are the method's on the graph as it was: the
    filter's right after the step's iterations, the lagged one's when the step left (here "local",
    recomputed at those points by hand); without a method ("beliefs") they are the beliefs."""
    from swarmcal.sim import SimConfig, simulate
    from swarmcal.team import SolverConfig, Team, run

    ds = simulate(SimConfig(robots=3, steps=6, seed=1))
    cfg = SolverConfig(iters_per_step=3, window=3, covariance="local")
    want = {"filter": {}, "lagged": {}, "beliefs": {}}

    def by_hand(team, k):
        cov = local_marginals(team.graph, ["T_WB"]).cov["T_WB"]
        want["filter"][k] = cov[team.wb[team.mine, k]]
        want["beliefs"][k] = team.T_WB_covariance(k)
        if k + 1 >= cfg.window and k < ds.steps:   # the oldest step leaves when the next one enters
            want["lagged"][k + 1 - cfg.window] = cov[team.wb[team.mine, k + 1 - cfg.window]]

    got = run(Team(ds, cfg), ds.steps + 1, cfg, on_step=by_hand)
    plain = run(Team(ds, replace(cfg, covariance="beliefs")), ds.steps + 1, replace(cfg, covariance="beliefs"))
    for k, c in want["filter"].items():
        np.testing.assert_allclose(got.filter_cov[:, k], c, rtol=1e-10)
        np.testing.assert_allclose(plain.filter_cov[:, k], want["beliefs"][k], rtol=1e-10)
    assert len(want["lagged"]) == ds.steps + 1 - cfg.window
    for k, c in want["lagged"].items():
        np.testing.assert_allclose(got.lagged_cov[:, k], c, rtol=1e-10)
    assert got.covariance_s > 0 and plain.covariance_s == 0
    assert np.abs(got.filter_cov - plain.filter_cov).max() > 1e-3 * np.abs(plain.filter_cov).max()


def test_smoothed_covariance_is_the_rauch_tung_striebel_recursion_of_a_gaussian_chain():
    """Steps 0, 1 eliminated, step 2 in the window, statics s: with the conditionals of a Markov chain
    ``x0 - x1 - x2`` (each pose also tied to s) and the joint of ``(x2, s)``, the recursion gives the
    exact marginals of ``x0`` and ``x1``."""
    from swarmcal.sim import SimConfig, simulate
    from swarmcal.team import SolverConfig, Team

    team = Team(simulate(SimConfig(robots=2, steps=2, seed=0)), SolverConfig(), local=np.array([True, False]))
    d, ds_ = 6, 9                                      # a pose, the statics (T_BS, t_BM)
    rng = np.random.default_rng(3)
    n = 3 * d + ds_
    Lam = np.zeros((n, n))
    blocks = [slice(0, d), slice(d, 2 * d), slice(2 * d, 3 * d), slice(3 * d, n)]
    for a, b in ((0, 1), (1, 2), (0, 3), (1, 3), (2, 3)):   # the chain's and the statics' factors
        J = np.zeros((d + ds_, n))
        idx = np.r_[np.arange(n)[blocks[a]], np.arange(n)[blocks[b]]]
        J[:, idx] = rng.standard_normal((d + ds_, len(idx)))
        Lam += J.T @ J
    Lam += np.eye(n)
    Sigma = np.linalg.inv(Lam)

    def conditional(L, r, kept):   # x_r | x_kept from the precision L (x_r's Markov blanket = kept)
        P = np.linalg.inv(L[np.ix_(r, r)])
        return -P @ L[np.ix_(r, kept)], P

    x0, x1, x2, s = (np.arange(n)[b] for b in blocks)
    G0, P0 = conditional(Lam, x0, np.r_[x1, s])
    rest = np.r_[x1, x2, s]   # eliminate x0: the precision of (x1, x2, s)
    L1 = Lam[np.ix_(rest, rest)] - Lam[np.ix_(rest, x0)] @ np.linalg.solve(Lam[np.ix_(x0, x0)], Lam[np.ix_(x0, rest)])
    G1, P1 = conditional(L1, np.arange(d), np.r_[np.arange(d, 2 * d), np.arange(2 * d, 2 * d + ds_)])
    team.conditionals = [(0, None, None, G0[None], None, P0[None]), (1, None, None, G1[None], None, P1[None])]
    team.oldest, team.steps_added = 2, 3
    window = Sigma[np.ix_(x2, x2)][None, None]
    out = team.smoothed_covariance(Sigma[np.ix_(np.r_[x2, s], np.r_[x2, s])][None], window)
    np.testing.assert_allclose(out[0, 0], Sigma[np.ix_(x0, x0)], rtol=1e-9, atol=1e-12)
    np.testing.assert_allclose(out[0, 1], Sigma[np.ix_(x1, x1)], rtol=1e-9, atol=1e-12)
    np.testing.assert_allclose(out[0, 2], Sigma[np.ix_(x2, x2)])


def test_a_windows_smoothed_covariances_are_closer_to_the_exact_ones_than_the_lagged():
    """On a 3-robot team with a 4-step window and the local covariances, the smoothed output's
    covariances of the eliminated steps (carried back through the conditionals) are closer to the
    exact marginals of the whole log's graph than the lagged ones (|log det| ratio), and never larger."""
    from swarmcal.sim import SimConfig, simulate
    from swarmcal.team import SolverConfig, Team, run

    ds = simulate(SimConfig(robots=3, steps=12, seed=2))
    cfg = SolverConfig(iters_per_step=20, window=4, output="smoothed", covariance="local", final_iters=0, seed=1)
    team = Team(ds, cfg)
    got = run(team, ds.steps + 1, cfg)
    whole_cfg = replace(cfg, window=None)
    whole = Team(ds, whole_cfg)
    run(whole, ds.steps + 1, whole_cfg)
    whole.iterate(200)
    exact = local_marginals(whole.graph, ["T_WB"], merged=True).cov["T_WB"][whole.wb[whole.mine]]
    K = team.oldest
    assert K == ds.steps + 1 - cfg.window and got.covariance("smoothed") is got.smoothed_cov

    def logdet(a):
        return np.linalg.slogdet(a)[1]

    smoothed, lagged = (np.abs(logdet(c[:, :K]) - logdet(exact[:, :K])).mean()
                        for c in (got.smoothed_cov, got.lagged_cov))
    assert smoothed < 0.75 * lagged
    assert (logdet(got.smoothed_cov[:, :K]) <= logdet(got.lagged_cov[:, :K]) + 1e-9).all()
    np.testing.assert_allclose(got.smoothed_cov[:, K:], got.lagged_cov[:, K:])


def test_recording_only_the_smoothed_outputs_covariances_leaves_them_unchanged():
    """``outputs=("smoothed",)``: no covariance by the method as the steps go (the filter and lagged ones are
    the beliefs'), and the same smoothed poses and covariances as recording all three; MR.CLAM's
    ``step_covariances`` chooses those outputs."""
    from swarmcal.mrclam.config import PlanarConfig
    from swarmcal.mrclam.solve import covariance_outputs
    from swarmcal.sim import SimConfig, simulate
    from swarmcal.team import OUTPUTS, SolverConfig, Team, run

    ds = simulate(SimConfig(robots=3, steps=10, seed=3))
    cfg = SolverConfig(iters_per_step=10, window=4, output="smoothed", covariance="local", final_iters=0)
    every = run(Team(ds, cfg), ds.steps + 1, cfg)
    written = run(Team(ds, cfg), ds.steps + 1, cfg, outputs=("smoothed",))
    beliefs = run(Team(ds, replace(cfg, covariance="beliefs")), ds.steps + 1, replace(cfg, covariance="beliefs"))
    np.testing.assert_array_equal(written.smoothed, every.smoothed)
    np.testing.assert_allclose(written.smoothed_cov, every.smoothed_cov, rtol=1e-12, atol=0)
    np.testing.assert_allclose(written.filter_cov, beliefs.filter_cov, rtol=1e-12, atol=0)
    np.testing.assert_allclose(written.lagged_cov[:, :ds.steps + 1 - cfg.window],
                               beliefs.lagged_cov[:, :ds.steps + 1 - cfg.window], rtol=1e-12, atol=0)
    assert np.abs(every.filter_cov - beliefs.filter_cov).max() > 1e-3 * np.abs(beliefs.filter_cov).max()
    assert 0 < written.covariance_s < every.covariance_s
    assert covariance_outputs(PlanarConfig()) == ("smoothed",)
    assert covariance_outputs(PlanarConfig(marginalisation="messages")) == ("smoothed", "lagged")
    assert covariance_outputs(PlanarConfig(output="filter")) == ("filter",)
    assert covariance_outputs(PlanarConfig(step_covariances="all")) == OUTPUTS


RING = (np.repeat([0, 1, 2], 4), _cycle(0, 4) + _cycle(4, 4) + _cycle(8, 4) + [(1, 5), (6, 9), (10, 2), (3, 7)])


def _down(batch, slot):
    """Every inter-robot link is down."""
    return np.zeros(batch.n, dtype=bool)


def test_a_link_that_is_down_is_taken_as_each_side_holds_it():
    """With every link between the owners down, each side keeps the factor as it last heard it: Perturb-and-MAP
    then solves each owner's own system with the messages that crossed last, i.e. the local marginals
    (here each other owner's variable meets one factor of an owner, so the local solve is that system
    exactly: K = 4000, mean relative error of the variances below 3%); the local marginals themselves do
    not change (1e-8)."""
    g, _ = _loopy(np.random.default_rng(2), *RING)
    local = local_marginals(g, ["x"]).cov["x"]
    np.testing.assert_allclose(local_marginals(g, ["x"], links=_down).cov["x"], local, rtol=1e-8)
    var = lambda c: np.diagonal(c, axis1=1, axis2=2)
    down = perturb_and_map(g, samples=4000, tol=1e-8, stores=["x"], links=_down).cov["x"]
    rel = np.abs(var(down) / var(local) - 1.0)
    assert rel.mean() < 0.03 and rel.max() < 0.10, rel


def test_a_message_that_never_arrived_adds_nothing():
    """An inter-robot factor whose message never reached the other owner (zero) under a regulariser: the
    local system takes nothing from it, not minus the regulariser, so every variance stays positive."""
    g, _ = _loopy(np.random.default_rng(2), *RING)
    pair = g.batches["pair"]
    cross = np.flatnonzero(pair.edges[1].external[: pair.n])
    pair.lam[cross] = 50.0
    pair.edges[1].f2v_lam[cross] = 0.0
    pair.edges[1].f2v_eta[cross] = 0.0
    variances = np.diagonal(local_marginals(g, ["x"]).cov["x"], axis1=1, axis2=2)
    assert np.isfinite(variances).all() and (variances > 0).all()
