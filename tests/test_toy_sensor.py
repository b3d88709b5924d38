"""The catalogue's design test: a sensor defined only in the test folder (``toy_sensor.py``) runs end to
end through the simulator, the dataset files, ``swarmcal simulate``/``solve``/``evaluate`` and the LM
baseline, with no change outside this folder."""

from __future__ import annotations

import json

import numpy as np

import toy_sensor  # noqa: F401  (registers the altimeter)

from swarmcal import sensors
from swarmcal.cli import main
from swarmcal.evaluation import evaluate
from swarmcal.io import read_dataset, read_estimate


def test_toy_sensor_end_to_end(tmp_path) -> None:
    assert "altimeter" in sensors.names()
    ds_dir, est_dir, lm_dir = tmp_path / "ds", tmp_path / "est", tmp_path / "lm"
    assert main(["simulate", "--out", str(ds_dir), "--robots", "4", "--steps", "5", "--sensors",
                 "range_bearing,altimeter", "--quiet"]) == 0
    assert (ds_dir / "altitudes.csv").is_file()
    ds = read_dataset(ds_dir)
    assert len(ds.observations["altimeter"]) == 4 * 6
    assert main(["solve", str(ds_dir), "--out", str(est_dir), "--quiet"]) == 0
    assert main(["solve", str(ds_dir), "--solver", "lm", "--out", str(lm_dir), "--quiet"]) == 0
    gbp, lm = (evaluate(read_estimate(d, ds), ds.groundtruth) for d in (est_dir, lm_dir))
    assert np.isclose(gbp["T_WB_ate_m"], lm["T_WB_ate_m"], rtol=0.02)
    # the altimeter holds the heights: their error is its noise, far below the trajectory's
    est = read_estimate(est_dir, ds)
    height = np.sqrt(np.mean((est.poses[..., 2, 3] - ds.groundtruth.poses[..., 2, 3]) ** 2))
    assert height < 0.5 * gbp["T_WB_ate_m"]
    assert main(["evaluate", str(ds_dir), str(est_dir), "--json"]) == 0
    assert json.loads((est_dir / "solver.json").read_text())["factors"] > 0
