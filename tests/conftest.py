"""Shared test settings: where the read-only project data lives, and the engine backends."""

from pathlib import Path

import pytest

from swarmcal.gbp import compiled as kernels

#: ``shared/`` beside the checkout (as CI lays it out), else the development machine's copy.
SHARED = next((p for p in (Path(__file__).resolve().parents[2] / "shared", Path("/work/shared")) if p.is_dir()),
              Path(__file__).resolve().parents[2] / "shared")
MRCLAM = SHARED / "data" / "mrclam"


@pytest.fixture(params=["numpy", "numba"])
def backend(request, monkeypatch):
    """Run a test on each GBP backend: ``GBPConfig(backend="auto")`` resolves to the one given."""
    if request.param == "numba" and not kernels.AVAILABLE:
        pytest.skip("numba is not installed (pip install 'swarmcal[fast]')")
    monkeypatch.setattr(kernels, "AVAILABLE", request.param == "numba")
    return request.param


def pytest_sessionstart(session):
    """Compile (or load from numba's cache) every kernel before any test starts robot processes,
    so that no subprocess spends its time budget compiling."""
    if kernels.AVAILABLE:
        from swarmcal.team import SolverConfig, Team
        from swarmcal.sim import SimConfig, simulate

        team = Team(simulate(SimConfig(robots=2, steps=1, seed=0)), SolverConfig())
        for t in (0, 1):  # every factor type: priors, calibration, range-bearing, odometry
            team.add_step(t)
        team.iterate(1)
