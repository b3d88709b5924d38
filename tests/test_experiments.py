"""Every experiment's --quick mode runs end to end and writes its CSV and PNG."""

import csv

import numpy as np
import pytest

from swarmcal.experiments import EXPERIMENTS, Options, measurements_in_range, pairs_in_range, run
from swarmcal.sim import SimConfig, simulate

FILES = {"table1": "table1", "solvers": "solvers", "comm-failure": "comm_failure", "outliers": "outliers",
         "comm-range": "comm_range"}


@pytest.mark.parametrize("name", sorted(set(EXPERIMENTS) - {"mrclam"}))
def test_quick_experiment(tmp_path, name):
    rows = run(name, Options(out=tmp_path, seeds=1, quick=True, show_progress=False))
    assert rows
    stem = FILES[name]
    assert (tmp_path / f"{stem}.png").stat().st_size > 1000
    with open(tmp_path / f"{stem}.csv") as f:
        table = list(csv.DictReader(f))
    assert table and all(float(r["T_WB_ate_m"]) >= 0 for r in table)


def test_quick_experiments_are_deterministic(tmp_path):
    a = run("outliers", Options(out=tmp_path / "a", seeds=1, quick=True, show_progress=False))
    b = run("outliers", Options(out=tmp_path / "b", seeds=1, quick=True, show_progress=False))
    assert a == b


def test_pairs_in_range():
    ds = simulate(SimConfig(robots=5, steps=2, seed=0))
    assert pairs_in_range(ds.groundtruth.poses, 0.0) == 0.0
    assert pairs_in_range(ds.groundtruth.poses, float("inf")) == 1.0


def test_measurements_in_range():
    ds = simulate(SimConfig(robots=6, steps=3, seed=1))
    p = ds.groundtruth.poses[..., :3, 3]
    d = np.linalg.norm(p[ds.meas_observer, ds.meas_t] - p[ds.meas_target, ds.meas_t], axis=-1)
    r = float(np.median(d))
    assert measurements_in_range(ds, 0.0) == 0.0 and measurements_in_range(ds, float("inf")) == 1.0
    assert measurements_in_range(ds, r) == pytest.approx(np.mean(d <= r)) and 0.0 < measurements_in_range(ds, r) < 1.0


def test_quick_mrclam_table2(tmp_path):
    from conftest import MRCLAM

    ds6 = MRCLAM / "MRCLAM_Dataset6"
    if not ds6.is_dir():
        pytest.skip(f"MR.CLAM dataset 6 not found at {ds6}")
    rows = run("mrclam", Options(out=tmp_path, seeds=1, quick=True, steps=15, show_progress=False, data=[ds6],
                                 reference=True))
    assert len(rows) == 8 and all(r["T_WB_ate_m"] > 0 for r in rows)
    # the batch LM reference solves the same factors: the fixed-lag GBP output is near it
    assert all(r["batch_T_WB_ate_m"] > 0 and 0.8 < r["lagged_over_batch"] < 1.3 for r in rows)
    assert all(0.8 < r["smoothed_over_batch"] < 1.15 for r in rows)
    assert (tmp_path / "table2.csv").exists() and (tmp_path / "table2_runs_fitted.csv").exists()
