"""UWB ranges at their own times in a planar log: attached to the step before them through the
odometry (``Range``'s motion term), the tags' lever arms and offsets estimated; a synthetic team
with the truth known, and the real TIERS bag end to end."""

from __future__ import annotations

import numpy as np
import pytest

from conftest import SHARED

from swarmcal.mrclam.config import PlanarConfig
from swarmcal.mrclam.reader import MrclamLog
from swarmcal.mrclam.solve import solve_mrclam
from swarmcal.sim import planar_uwb_log

LEVER = np.array([[0.15, 0.05], [-0.10, 0.12], [0.05, -0.15]])
OFFSET = np.array([0.20, 0.10, 0.25])


def _uwb_log(seed: int = 0, duration: float = 60.0, rate: float = 10.0, sigma: float = 0.05) -> MrclamLog:
    """Three robots driving arcs, each with one antenna (lever arm, offset), ranging to each other and to
    three surveyed anchors at ``rate`` Hz, times jittered off the steps; odometry with a turn-rate bias."""
    return planar_uwb_log(3, duration, rate, sigma, seed, LEVER, OFFSET)[0]


def test_ranges_between_steps_localise_and_calibrate_the_antennas() -> None:
    log = _uwb_log()
    result = solve_mrclam(log, PlanarConfig(start="groundtruth", subsample=0.5))
    m = result.metrics
    assert m["smoothed_T_WB_ate_m"] < 0.3 * m["dead_reckoning_T_WB_ate_m"]
    assert m["smoothed_T_WB_ate_m"] < 0.06
    assert result.stats["ranges"]["used"] == len(log.ranges.t)
    lever_error = np.linalg.norm(result.tags[:, :2] - LEVER, axis=1)     # from a prior of 0 +- 0.2 m
    assert (lever_error < 0.6 * np.linalg.norm(LEVER, axis=1)).all() and lever_error.mean() < 0.06
    np.testing.assert_allclose(result.tags[:, 2], OFFSET, atol=0.05)   # from 0 +- 0.3 m
    sigma = result.stats["ranges"]["sigma_m_median"]
    assert 0.03 < sigma < 0.08      # the fit from the data alone finds the 0.05 m noise


def test_the_motion_between_step_and_range_matters() -> None:
    """Attached to the step before without the motion term, the same ranges place the antennas worse."""
    from swarmcal.mrclam import problem

    log = _uwb_log()
    with_motion = solve_mrclam(log, PlanarConfig(start="groundtruth", subsample=1.0)).metrics["smoothed_T_WB_ate_m"]
    original = problem.motion_between
    try:
        problem.motion_between = lambda odom, t0, t1: np.zeros((len(t0), 3))
        without = solve_mrclam(log, PlanarConfig(start="groundtruth", subsample=1.0)).metrics["smoothed_T_WB_ate_m"]
    finally:
        problem.motion_between = original
    assert with_motion < 0.8 * without


TIERS = SHARED / "data" / "uwb" / "tiers-shortbag"


@pytest.mark.skipif(not TIERS.is_dir(), reason=f"the TIERS bag is not at {TIERS}")
def test_the_tiers_bag_solves_with_its_ranges(tmp_path) -> None:
    from pathlib import Path

    from swarmcal.cli import main

    example = Path(__file__).resolve().parents[1] / "examples" / "tiers-shortbag" / "TOPICS.toml"
    assert main(["solve", str(TIERS), "--topics", str(example), "--out", str(tmp_path / "est"), "--quiet"]) == 0
    import json

    metrics = json.loads((tmp_path / "est" / "metrics.json").read_text())
    assert np.isfinite(metrics["metrics"]["smoothed_T_WB_ate_m"])
    assert (tmp_path / "est" / "turtle01.tum").is_file()
