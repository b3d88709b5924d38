"""The compiled backend (numba) against the numpy backend, message for message."""

import numpy as np
import pytest

from swarmcal.gbp import compiled as kernels
from swarmcal.gbp import FactorGraph, GBPConfig
from swarmcal.team import SolverConfig, Team
from swarmcal.sim import SimConfig, simulate

pytestmark = pytest.mark.skipif(not kernels.AVAILABLE, reason="numba is not installed")


def run(ds, cfg: SolverConfig, backend: str, monkeypatch) -> Team:
    """The incremental solve, 4 iterations per step, on ``backend``."""
    monkeypatch.setattr(kernels, "AVAILABLE", backend == "numba")
    team = Team(ds, cfg)
    assert team.graph.compiled == (backend == "numba")
    for t in range(ds.steps + 1):
        team.add_step(t)
        team.iterate(4)
    return team


@pytest.mark.parametrize("cfg", [
    SolverConfig(),  # the paper's settings: DCS, 30 % dropout, bounded regulariser
    SolverConfig(robust="huber", damping=0.3, regulariser="paper", comm_failure=0.5),
    SolverConfig(robust="none", regulariser="off", dropout_internal=0.0, dropout_external=0.0,
                 comm_range=12.0, calibrate=False),
], ids=["paper", "huber-damping-failures", "plain-range-fixed-calibration"])
def test_numba_backend_equals_numpy_backend(cfg, monkeypatch):
    ds = simulate(SimConfig(robots=4, steps=6, seed=2))
    a, b = run(ds, cfg, "numpy", monkeypatch), run(ds, cfg, "numba", monkeypatch)
    for name, sa in a.graph.stores.items():
        sb = b.graph.stores[name]
        assert sa.n == sb.n
        np.testing.assert_allclose(sb.values[: sb.n], sa.values[: sa.n], atol=1e-9, rtol=0)
        np.testing.assert_allclose(sb.belief_lam[: sb.n], sa.belief_lam[: sa.n], rtol=1e-7, atol=1e-6)
    for name, ba in a.graph.batches.items():
        for ea, eb in zip(ba.edges, b.graph.batches[name].edges):
            np.testing.assert_allclose(eb.f2v_lam[: ba.n], ea.f2v_lam[: ba.n], rtol=1e-7, atol=1e-6)
            np.testing.assert_allclose(eb.v2f_x[: ba.n], ea.v2f_x[: ba.n], atol=1e-9, rtol=0)
    assert a.graph.nonfinite == b.graph.nonfinite == 0


def test_threads_give_the_serial_results_bit_for_bit(monkeypatch):
    """The passes on two threads, in chunks of 16 rows, write what one thread writes in one chunk."""
    from swarmcal.gbp import plan

    ds = simulate(SimConfig(robots=4, steps=6, seed=3))

    def solve(threads: int) -> Team:
        monkeypatch.setenv("SWARMCAL_THREADS", str(threads))
        team = Team(ds, SolverConfig(damping=0.2))
        for t in range(ds.steps + 1):
            team.add_step(t)
            team.iterate(3)
        return team

    serial = solve(1)
    monkeypatch.setattr(plan, "PARALLEL_ROWS", 0)
    monkeypatch.setattr(plan, "PARALLEL_CHUNK", 16)
    threaded = solve(2)
    assert threaded.graph._plan().workers is not None and serial.graph._plan().workers is None
    assert max(len(f.chunks) for f in threaded.graph._plan().factors.values()) > 1
    for name, sa in serial.graph.stores.items():
        sb = threaded.graph.stores[name]
        np.testing.assert_array_equal(sb.values[: sb.n], sa.values[: sa.n])
        np.testing.assert_array_equal(sb.belief_lam[: sb.n], sa.belief_lam[: sa.n])
    for name, ba in serial.graph.batches.items():
        bb = threaded.graph.batches[name]
        np.testing.assert_array_equal(bb.lam[: ba.n], ba.lam[: ba.n])
        for ea, eb in zip(ba.edges, bb.edges):
            for attr in ("f2v_eta", "f2v_lam", "v2f_eta", "v2f_lam", "v2f_x"):
                np.testing.assert_array_equal(getattr(eb, attr)[: ba.n], getattr(ea, attr)[: ba.n])


def test_thread_count_is_checked(monkeypatch):
    monkeypatch.setenv("SWARMCAL_THREADS", "two")
    with pytest.raises(ValueError, match="SWARMCAL_THREADS must be a positive integer"):
        FactorGraph()
    with pytest.raises(ValueError, match="threads must be at least 0"):
        FactorGraph(GBPConfig(threads=-1))
    assert FactorGraph(GBPConfig(threads=3)).threads == 3


def test_backend_choice_is_checked(monkeypatch):
    with pytest.raises(ValueError, match="unknown backend"):
        FactorGraph(GBPConfig(backend="cuda"))
    monkeypatch.setattr(kernels, "AVAILABLE", False)
    with pytest.raises(ImportError, match=r"pip install 'swarmcal\[fast\]'"):
        FactorGraph(GBPConfig(backend="numba"))
    assert not FactorGraph(GBPConfig()).compiled  # auto falls back to numpy


def test_cli_names_the_missing_extra(monkeypatch, tmp_path, capsys):
    from swarmcal.cli import main

    ds = str(tmp_path / "ds")
    assert main(["simulate", "--robots", "2", "--steps", "2", "--out", ds]) == 0
    monkeypatch.setattr(kernels, "AVAILABLE", False)
    assert main(["solve", ds, "--out", str(tmp_path / "est"), "--backend", "numba", "--quiet"]) == 2
    assert "pip install 'swarmcal[fast]'" in capsys.readouterr().err
    assert main(["solve", ds, "--out", str(tmp_path / "est"), "--backend", "numpy", "--quiet"]) == 0
