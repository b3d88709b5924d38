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
