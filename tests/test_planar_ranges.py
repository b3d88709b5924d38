"""UWB ranges at their own times in a planar log: attached to the step before them through the
odometry (``Range``'s motion term), the tags' lever arms and offsets estimated; a synthetic team
with the truth known, and the real TIERS bag end to end."""

from __future__ import annotations

from types import SimpleNamespace

import numpy as np
import pytest

from conftest import SHARED

from swarmcal.io import Tags
from swarmcal.mrclam.config import PlanarConfig
from swarmcal.mrclam.reader import GroundTruth, Landmarks, Measurements, MrclamLog, Odometry, RobotLog
from swarmcal.mrclam.solve import solve_mrclam

LEVER = np.array([[0.15, 0.05], [-0.10, 0.12], [0.05, -0.15]])
OFFSET = np.array([0.20, 0.10, 0.25])
ANCHORS = np.array([[6.0, 0.0], [-4.0, 5.0], [0.0, -6.0]])


def _uwb_log(seed: int = 0, duration: float = 60.0, rate: float = 10.0, sigma: float = 0.05) -> MrclamLog:
    """Three robots driving arcs, each with one antenna (lever arm, offset), ranging to each other and to
    three surveyed anchors at ``rate`` Hz, times jittered off the steps; odometry with a turn-rate bias."""
    rng = np.random.default_rng(seed)
    t = np.arange(0.0, duration, 0.02)
    robots, truth = {}, []
    for k in range(3):
        v, w = 0.3 + 0.05 * k, 0.25 * np.sin(0.1 * t + k)
        theta = k * 2.0 + np.concatenate([[0.0], np.cumsum(w[:-1] * 0.02)])
        x = np.concatenate([[k - 1.0], (k - 1.0) + np.cumsum(v * np.cos(theta[:-1]) * 0.02)])
        y = np.concatenate([[0.0], np.cumsum(v * np.sin(theta[:-1]) * 0.02)])
        truth.append((x, y, theta))
        odometry = Odometry(t=t, v=np.full(len(t), v) * (1 + 0.03 * rng.normal()), w=w + 0.02 * (k - 1))
        robots[k + 1] = RobotLog(odometry, Measurements(*(np.zeros(0),) * 4), GroundTruth(t, x, y, theta))

    def antenna(k: int, when: np.ndarray) -> np.ndarray:
        x, y, theta = (np.interp(when, t, a) for a in truth[k])
        c, s = np.cos(theta), np.sin(theta)
        return np.column_stack([x + c * LEVER[k, 0] - s * LEVER[k, 1], y + s * LEVER[k, 0] + c * LEVER[k, 1]])

    rows = []
    stamps = np.sort(rng.uniform(0.5, duration - 0.5, int(duration * rate)))
    for when in stamps:
        o, g = rng.choice(3, 2, replace=False)
        p = antenna(o, np.array([when]))[0]
        rows.append((when, f"tag{o}", f"tag{g}", np.linalg.norm(p - antenna(g, np.array([when]))[0]) + OFFSET[o] + OFFSET[g]))
        j = rng.integers(3)
        rows.append((when, f"tag{o}", f"anchor{j}", np.linalg.norm(p - ANCHORS[j]) + OFFSET[o]))
    when, source, target, r = (np.array(c, dtype=object if i in (1, 2) else float) for i, c in enumerate(zip(*rows)))
    ranges = SimpleNamespace(t=when, source=source, target=target, range=r + rng.normal(0, sigma, len(r)),
                             sigma=np.full(len(r), np.nan))
    tags = Tags(np.array([1, 2, 3]), ["tag0", "tag1", "tag2"], np.zeros((3, 2)), np.full(3, 0.2), np.full(3, 0.3))
    landmarks = Landmarks(np.array([6, 7, 8]), ANCHORS.copy(), np.full((3, 2), 0.01))
    return MrclamLog(name="uwb", barcodes={}, landmarks=landmarks, robots=robots, tags=tags, ranges=ranges,
                     landmark_names={f"anchor{j}": 6 + j for j in range(3)})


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
