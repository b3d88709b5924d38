"""The GTSAM fixed-lag baseline of MR.CLAM (benchmarks/gtsam_fixed_lag.py): its Python factors'
analytic Jacobians, and that it solves the problem swarmcal solves."""

from __future__ import annotations

import importlib.util
from pathlib import Path

import numpy as np
import pytest

from conftest import MRCLAM
from swarmcal.evaluation import planar_errors
from swarmcal.mrclam import NoiseModel, PlanarConfig, prepare, read_mrclam, solve_problem
from swarmcal.mrclam.config import FITTED_SIGMA_CEILING, PAPER_ODOMETRY_SIGMA

gtsam = pytest.importorskip("gtsam")
DATASET6 = MRCLAM / "MRCLAM_Dataset6"


@pytest.fixture(scope="module")
def bench():
    path = Path(__file__).resolve().parents[1] / "benchmarks" / "gtsam_fixed_lag.py"
    spec = importlib.util.spec_from_file_location("gtsam_fixed_lag", path)
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def _numeric_jacobian(factor, values: "gtsam.Values", h: float = 1e-6) -> np.ndarray:
    """Central differences of the unwhitened error along GTSAM's retraction of each key ``(2, D)``."""
    cols = []
    for key in factor.keys():
        pose = chr(gtsam.Symbol(key).chr()) in "xs"
        for c in range(3 if pose else 2):
            e = np.zeros(3 if pose else 2)
            e[c] = h
            err = []
            for sign in (1, -1):
                v = gtsam.Values(values)
                v.update(key, values.atPose2(key).retract(sign * e) if pose else values.atPoint2(key) + sign * e)
                err.append(factor.unwhitenedError(v))
            cols.append((err[0] - err[1]) / (2 * h))
    return np.stack(cols, axis=1)


def test_range_bearing_factors_have_the_analytic_jacobians(bench):
    rng = np.random.default_rng(2)
    unit = gtsam.noiseModel.Unit.Create(2)
    for _ in range(5):
        v = gtsam.Values()
        v.insert(bench.X(0, 1), gtsam.Pose2(*rng.normal(size=2), rng.uniform(-3, 3)))
        v.insert(bench.S(0), gtsam.Pose2(*(0.05 * rng.normal(size=2)), rng.uniform(-0.3, 0.3)))
        v.insert(bench.X(1, 1), gtsam.Pose2(*(3.0 + rng.normal(size=2)), rng.uniform(-3, 3)))
        v.insert(bench.M(1), 0.05 * rng.normal(size=2))
        v.insert(bench.L(0, 3), 3.0 + rng.normal(size=2))
        z = np.array([2.0, 0.3])
        for f in (bench.landmark_factor([bench.X(0, 1), bench.S(0), bench.L(0, 3)], z, unit),
                  bench.robot_factor([bench.X(0, 1), bench.S(0), bench.X(1, 1), bench.M(1)], z, unit)):
            analytic = f.linearize(v).jacobian()[0]    # unit noise: the Jacobians themselves
            np.testing.assert_allclose(analytic, _numeric_jacobian(f, v), atol=1e-7)


@pytest.mark.skipif(not DATASET6.is_dir(), reason=f"MR.CLAM data not found at {MRCLAM}")
def test_fixed_lag_smoother_solves_swarmcals_problem(bench):
    """On the first 60 s of dataset 6 (range-bearing sigmas at the fit's ceilings, a 20 s lag) GTSAM's
    fixed-lag estimates are within 15% of swarmcal's GBP window of 20 steps (the same factors; on the
    whole log, within 1%: docs/performance.md) and far better than dead reckoning."""
    cfg = PlanarConfig(window=20)
    problem = prepare(read_mrclam(DATASET6, allow_missing_robots=True), cfg)
    noise = NoiseModel(PAPER_ODOMETRY_SIGMA, np.tile(FITTED_SIGMA_CEILING, (len(problem.robots), 1)), "given")
    res = bench.solve_fixed_lag(problem, noise, 20.0, gtsam.ISAM2Params(), steps=60)
    gbp = solve_problem(problem, cfg, noise, steps=60)
    gt = problem.groundtruth[:, :60]
    assert res["factors"] > 60 * 5 and np.isfinite(res["lagged"]).all()
    for ours, theirs in (("filter", gbp.poses), ("lagged", gbp.poses_lagged)):
        a, b = planar_errors(res[ours], gt)["T_WB_ate_m"], planar_errors(theirs, gt)["T_WB_ate_m"]
        assert abs(a - b) < 0.15 * b and a < 0.5 * gbp.metrics["dead_reckoning_T_WB_ate_m"], (ours, a, b)
