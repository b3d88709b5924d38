"""The catalogue's design test: a sensor defined only in the test folder (``toy_sensor.py``) runs end to
end through the simulator, the dataset files, ``swarmcal simulate``/``solve``/``evaluate`` and the LM
baseline, with no change outside this folder."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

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


def test_toy_sensor_through_the_bag_reader_and_the_zenoh_node(tmp_path, monkeypatch) -> None:
    """The altimeter as a bag topic (``[[robot]] altitude``, sensor_msgs/Range), read back by the bag
    reader, and solved in-process and by one Zenoh robot process per robot, which load it as a
    plugin (``SWARMCAL_SENSORS``): the two agree, and the heights are held by it."""
    pytest.importorskip("zenoh")
    pytest.importorskip("rosbags")
    from swarmcal.ros.bag import dataset_3d, read_bag
    from swarmcal.ros.topics import read_topics

    here = str(Path(__file__).parent)
    monkeypatch.setenv("SWARMCAL_SENSORS", "toy_sensor")
    monkeypatch.setenv("PYTHONPATH", os.pathsep.join([here, os.environ.get("PYTHONPATH", "")]))
    ds_dir, bag, est_dir, swarm_dir = (tmp_path / n for n in ("ds", "bag", "est", "swarm"))
    assert main(["simulate", "--out", str(ds_dir), "--robots", "3", "--steps", "5", "--sensors",
                 "range_bearing,altimeter", "--quiet", "--seed", "3"]) == 0
    ds = read_dataset(ds_dir)
    assert main(["convert", "dataset", str(ds_dir), "--out", str(bag)]) == 0
    topics = read_topics(bag / "TOPICS.toml")
    assert [r.sensors for r in topics.robots] == [{"altitude": f"/{r}/altitude"} for r in ds.robots]
    back, _, skipped, _ = dataset_3d(read_bag(bag, topics), topics)
    alt, want = back.observations["altimeter"], ds.observations["altimeter"]
    assert np.array_equal(alt.t, want.t) and np.array_equal(alt.observer, want.observer)
    assert np.allclose(alt.z, want.z, atol=1e-5)       # float32 on the wire
    assert not any(v for k, v in skipped.items() if k.startswith("altimeter"))

    toml = str(bag / "TOPICS.toml")
    assert main(["solve", str(bag), "--topics", toml, "--out", str(est_dir), "--quiet"]) == 0
    assert main(["swarm", str(bag), "--topics", toml, "--out", str(swarm_dir), "--no-plot"]) == 0
    assert (swarm_dir / "input" / "altitudes.csv").is_file()
    alone, team = (read_estimate(d, ds) for d in (est_dir, swarm_dir))
    assert np.abs(alone.poses - team.poses).max() < 1e-4
    height = np.sqrt(np.mean((team.poses[..., 2, 3] - ds.groundtruth.poses[..., 2, 3]) ** 2))
    assert height < 0.5 * evaluate(team, ds.groundtruth)["T_WB_ate_m"]


def test_a_plugin_that_does_not_import_is_named(tmp_path) -> None:
    """``SWARMCAL_SENSORS`` naming a module that cannot be imported: exit 2, naming it (no traceback)."""
    env = dict(os.environ, SWARMCAL_SENSORS="no_such_sensor_module")
    run = subprocess.run([sys.executable, "-m", "swarmcal.cli", "simulate", "--out", str(tmp_path / "ds")],
                         env=env, capture_output=True, text=True)
    assert run.returncode == 2
    assert "no_such_sensor_module" in run.stderr and "SWARMCAL_SENSORS" in run.stderr
    assert "Traceback" not in run.stderr
