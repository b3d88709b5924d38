"""The compiled backend against the numpy backend, message for message, on a planar team graph with
every planar factor type: SE(2) priors, between and calibrated-between odometry, sensor and marker
calibration, 2D range-bearing between robots (robust), and the dense marginals that a sliding
window leaves (joint marginalisation), under dropout."""

from __future__ import annotations

import numpy as np
import pytest

from swarmcal import factors
from swarmcal.gbp import FactorGraph, GBPConfig, JointMarginal
from swarmcal.gbp import compiled as kernels
from swarmcal.gbp.linalg import _Scratch
from swarmcal.lie import SE2, Rn

pytestmark = pytest.mark.skipif(not kernels.AVAILABLE, reason="numba is not installed")

N, K = 3, 6  # robots, steps


class PlanarChain:
    """``N`` robots over ``K`` steps; robot 0 has calibrated odometry, the others plain odometry.

    Index tables ``wb``, ``ws``, ``wm`` ``(N, K)`` into the stores (-1: marginalised)."""

    def __init__(self, config: GBPConfig, seed: int = 3) -> None:
        rng = np.random.default_rng(seed)
        g = self.graph = FactorGraph(config)
        for name, group in (("T_WB", SE2), ("T_WS", SE2), ("T_BS", SE2), ("t_WM", Rn(2)), ("t_BM", Rn(2)),
                            ("c", Rn(2))):
            g.add_store(name, group)
        g.add_batch("prior", factors.Prior(SE2), ["T_WB"])
        g.add_batch("odometry", factors.Between(SE2), ["T_WB", "T_WB"])
        g.add_batch("calibrated_odometry", factors.CalibratedBetween(SE2, 2), ["T_WB", "T_WB", "c"])
        g.add_batch("sensor_calibration", factors.SensorCalibration(SE2), ["T_WS", "T_WB", "T_BS"])
        g.add_batch("marker_calibration", factors.MarkerCalibration(2), ["t_WM", "T_WB", "t_BM"])
        g.add_batch("range_bearing", factors.RangeBearing(2), ["T_WS", "t_WM"], robust="dcs")
        g.add_batch("sensor_prior", factors.Prior(SE2), ["T_BS"])
        g.add_batch("marker_prior", factors.Prior(Rn(2)), ["t_BM"])
        g.add_batch("c_prior", factors.Prior(Rn(2)), ["c"])
        g.add_batch("marginal", factors.Marginal((SE2, SE2, Rn(2))), ["T_WB", "T_BS", "t_BM"])
        robots = np.arange(N)
        truth = np.zeros((N, K, 3))
        truth[:, 0] = np.column_stack([rng.uniform(-3, 3, (N, 2)), rng.uniform(-np.pi, np.pi, N)])
        motion = np.column_stack([np.full(N * (K - 1), 0.5), np.zeros(N * (K - 1)),
                                  rng.uniform(-0.6, 0.6, N * (K - 1))]).reshape(N, K - 1, 3)
        for k in range(1, K):
            truth[:, k] = SE2.as_xytheta(SE2.compose(SE2.from_xytheta(truth[:, k - 1]),
                                                     SE2.from_xytheta(motion[:, k - 1])))
        T_BS, t_BM = SE2.from_xytheta(0.05 * rng.standard_normal((N, 3))), 0.05 * rng.standard_normal((N, 2))
        self.bs = g.stores["T_BS"].add(SE2.plus(T_BS, 0.02 * rng.standard_normal((N, 3))), owner=robots)
        self.bm = g.stores["t_BM"].add(t_BM + 0.02 * rng.standard_normal((N, 2)), owner=robots)
        self.c = g.stores["c"].add(np.zeros((1, 2)), owner=0)
        g.add_factors("sensor_prior", [self.bs], SE2.identity(N), np.array([0.05, 0.05, 0.1]), robots)
        g.add_factors("marker_prior", [self.bm], np.zeros((N, 2)), 0.05, robots)
        g.add_factors("c_prior", [self.c], np.zeros((1, 2)), np.array([0.2, 0.2]), 0)
        self.wb, self.ws, self.wm = (np.zeros((N, K), dtype=np.int64) for _ in range(3))
        initial = SE2.plus(SE2.from_xytheta(truth), 0.1 * rng.standard_normal((N, K, 3)))
        for k in range(K):
            self.wb[:, k] = g.stores["T_WB"].add(initial[:, k], owner=robots)
            self.ws[:, k] = g.stores["T_WS"].add(SE2.compose(initial[:, k], g.stores["T_BS"].values[self.bs]),
                                                 owner=robots)
            self.wm[:, k] = g.stores["t_WM"].add(SE2.act(initial[:, k], g.stores["t_BM"].values[self.bm]),
                                                 owner=robots)
            g.add_factors("sensor_calibration", [self.ws[:, k], self.wb[:, k], self.bs], None, 1e-3, robots)
            g.add_factors("marker_calibration", [self.wm[:, k], self.wb[:, k], self.bm], None, 1e-3, robots)
            T_WS = SE2.compose(SE2.from_xytheta(truth[:, k]), T_BS)
            t_WM = SE2.act(SE2.from_xytheta(truth[:, k]), t_BM)
            obs, tgt = np.array([0, 1, 2, 0]), np.array([1, 2, 0, 2])
            p = SE2.act(SE2.inverse(T_WS[obs]), t_WM[tgt])
            z = np.column_stack([np.linalg.norm(p, axis=1), np.arctan2(p[:, 1], p[:, 0])])
            z += np.array([0.05, 0.02]) * rng.standard_normal(z.shape)
            z[-1, 0] += 2.0  # an outlier for the robust kernel
            g.add_factors("range_bearing", [self.ws[obs, k], self.wm[tgt, k]], z, np.array([0.05, 0.02]), obs)
            if k == 0:
                g.add_factors("prior", [self.wb[:, 0]], SE2.from_xytheta(truth[:, 0]), 0.01, robots)
                continue
            z = SE2.plus(SE2.from_xytheta(motion[:, k - 1]), np.array([0.02, 0.01, 0.02]) * rng.standard_normal((N, 3)))
            sigma = np.array([0.02, 0.01, 0.02])
            g.add_factors("odometry", [self.wb[1:, k - 1], self.wb[1:, k]], z[1:], sigma, robots[1:])
            G = rng.standard_normal((1, 3, 2))
            g.add_factors("calibrated_odometry", [self.wb[:1, k - 1], self.wb[:1, k], self.c],
                          factors.CalibratedBetween(SE2, 2).pack(z[:1], G), sigma, 0)

    def marginalise_step(self, k: int) -> None:
        """Eliminate step ``k`` of every robot into each robot's marginal on step ``k + 1``'s pose and
        its calibration."""
        robots = np.arange(N)
        joint = JointMarginal("marginal", [("T_WB", self.wb[:, k]), ("T_WS", self.ws[:, k]), ("t_WM", self.wm[:, k])],
                              [self.wb[:, k + 1], self.bs, self.bm], robots)
        remaps = self.graph.marginalise({"T_WB": self.wb[:, k], "T_WS": self.ws[:, k], "t_WM": self.wm[:, k]}, joint)
        for table, name in ((self.wb, "T_WB"), (self.ws, "T_WS"), (self.wm, "t_WM")):
            table[:, k] = -1
            table[:, k + 1:] = remaps[name][table[:, k + 1:]]
        self.bs, self.bm = remaps["T_BS"][self.bs], remaps["t_BM"][self.bm]


def run(config: GBPConfig, backend: str, monkeypatch) -> PlanarChain:
    monkeypatch.setattr(kernels, "AVAILABLE", backend == "numba")
    chain = PlanarChain(config)
    assert chain.graph.compiled == (backend == "numba")
    for k in range(3):
        for _ in range(4):
            chain.graph.iterate()
        chain.marginalise_step(k)
    for _ in range(4):
        chain.graph.iterate()
    return chain


@pytest.mark.parametrize("config", [
    GBPConfig(dropout_internal=0.3, dropout_external=0.3),
    GBPConfig(damping=0.3),
], ids=["dropout", "damping"])
def test_numba_backend_equals_numpy_backend_on_planar_factors(config, monkeypatch):
    a, b = run(config, "numpy", monkeypatch), run(config, "numba", monkeypatch)
    assert a.graph.batches["marginal"].n == b.graph.batches["marginal"].n == N
    for name, sa in a.graph.stores.items():
        sb = b.graph.stores[name]
        assert sa.n == sb.n
        np.testing.assert_allclose(sb.values[: sb.n], sa.values[: sa.n], atol=1e-9, rtol=0)
        np.testing.assert_allclose(sb.belief_lam[: sb.n], sa.belief_lam[: sa.n], rtol=1e-7, atol=1e-6)
    for name, ba in a.graph.batches.items():
        assert ba.n or name == "prior", name  # the first poses' prior left with step 0
        for ea, eb in zip(ba.edges, b.graph.batches[name].edges):
            np.testing.assert_allclose(eb.f2v_lam[: ba.n], ea.f2v_lam[: ba.n], rtol=1e-7, atol=1e-6)
            np.testing.assert_allclose(eb.f2v_eta[: ba.n], ea.f2v_eta[: ba.n], rtol=1e-7, atol=1e-6)
            np.testing.assert_allclose(eb.v2f_x[: ba.n], ea.v2f_x[: ba.n], atol=1e-9, rtol=0)
    assert a.graph.nonfinite == b.graph.nonfinite == 0


def test_every_planar_batch_linearises_by_its_compiled_kernel(monkeypatch):
    chain = run(GBPConfig(), "numba", monkeypatch)
    for name, batch in chain.graph.batches.items():
        assert batch.compiled_linearisation is not None, name
        if not batch.n:
            continue
        rows = slice(1, batch.n) if batch.n > 1 else slice(0, batch.n)
        want = batch._linearise_into(_Scratch(), rows, compiled=False)
        got = batch._linearise_into(_Scratch(), rows, compiled=True)
        np.testing.assert_allclose(got, want, rtol=1e-12, atol=1e-12 * np.abs(want).max())
