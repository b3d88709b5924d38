"""``swarmcal mrclam`` on a 20 s slice of dataset 6: the options reach the solve and its output."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest

from swarmcal.cli import main

from conftest import MRCLAM

DATASET6 = MRCLAM / "MRCLAM_Dataset6"
pytestmark = pytest.mark.skipif(not DATASET6.is_dir(), reason=f"MR.CLAM data not found at {MRCLAM}")

FLAGS = ["--duration", "20", "--window", "5", "--iters-per-step", "3", "--max-iters-per-step", "3", "--noise", "paper",
         "--range-sigma", "0.2", "--bearing-sigma-deg", "3", "--robust", "dcs", "--dropout", "0.1", "--no-calib",
         "--final-iters", "0", "--no-plot", "--quiet"]


def test_mrclam_options_take_effect(tmp_path, capsys):
    filt, lag = tmp_path / "filter", tmp_path / "lagged"
    assert main(["mrclam", str(DATASET6), "--out", str(filt), "--output", "filter", *FLAGS]) == 0
    assert main(["mrclam", str(DATASET6), "--out", str(lag), "--output", "lagged", *FLAGS]) == 0
    assert "written: lagged" in capsys.readouterr().out
    docs = [json.loads((d / "metrics.json").read_text()) for d in (filt, lag)]
    for doc in docs:
        s = doc["settings"]
        assert (s["window"], s["iters_per_step"], s["noise"], s["robust"]) == (5, 3, "paper", "dcs")
        assert s["max_iters_per_step"] == 3
        assert s["dropout_internal"] == s["dropout_external"] == 0.1 and s["calibrate"] is False
        np.testing.assert_allclose(doc["range_bearing_sigma"], [[0.2, math.radians(3.0)]] * 5)
        assert doc["stats"]["steps"] == 21 and doc["stats"]["iterations"] == 21 * 3
    assert [d["trajectory"] for d in docs] == ["filter", "lagged"]
    rows = [np.loadtxt(d / "Robot1.tum") for d in (filt, lag)]
    assert rows[0].shape == rows[1].shape == (21, 8)
    assert not np.allclose(rows[0][:, 1:3], rows[1][:, 1:3], atol=1e-6)
    assert not (filt / "trajectories.png").exists()


def test_mrclam_smoothed_trajectory(tmp_path, capsys):
    out = tmp_path / "smoothed"
    assert main(["mrclam", str(DATASET6), "--out", str(out), "--output", "smoothed", *FLAGS]) == 0
    text = capsys.readouterr().out
    assert "written: smoothed" in text and ", smoothed 0." in text
    assert json.loads((out / "metrics.json").read_text())["trajectory"] == "smoothed"
    assert np.isfinite(np.loadtxt(out / "Robot1.tum")).all()
    assert main(["mrclam", str(DATASET6), "--out", str(out), "--output", "smoothed", "--marginalisation", "messages",
                 *FLAGS]) == 2
    assert "no 'smoothed' trajectory" in capsys.readouterr().err


@pytest.mark.parametrize("args", [["--iters-per-step", "0"], ["--dropout", "1"], ["--duration", "-1"],
                                  ["--range-sigma", "0"], ["--converge-tol", "-1"]])
def test_mrclam_bad_options_are_clear_errors(tmp_path, capsys, args):
    assert main(["mrclam", str(DATASET6), "--out", str(tmp_path / "e"), *args]) == 2
    assert f"argument {args[0]}: must be" in capsys.readouterr().err


def test_a_failed_mrclam_solve_exits_1(tmp_path, capsys, monkeypatch):
    def singular(*args, **kwargs):
        np.linalg.cholesky(-np.eye(2))

    monkeypatch.setattr("swarmcal.mrclam.solve.solve_mrclam", singular)
    assert main(["mrclam", str(DATASET6), "--out", str(tmp_path / "e"), *FLAGS]) == 1
    err = capsys.readouterr().err
    assert err.splitlines()[-1].startswith("swarmcal: failed: LinAlgError: ") and "Traceback" not in err, err
