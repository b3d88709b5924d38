"""The command line end to end, as a user runs it (real files, real processes)."""

import json
import subprocess
import sys

import pytest

from swarmcal.cli import main


def run_cli(*args, cwd=None):
    return subprocess.run([sys.executable, "-m", "swarmcal.cli", *args], capture_output=True, text=True, cwd=cwd)


def test_simulate_solve_evaluate(tmp_path, capsys):
    ds, est = tmp_path / "ds", tmp_path / "est"
    assert main(["simulate", "--robots", "4", "--steps", "3", "--seed", "2", "--out", str(ds), "--gzip"]) == 0
    assert (ds / "measurements.csv.gz").exists() and (ds / "groundtruth" / "poses.csv.gz").exists()
    assert main(["solve", str(ds), "--out", str(est), "--iters-per-step", "5", "--final-iters", "0", "--quiet"]) == 0
    stats = json.loads((est / "solver.json").read_text())
    assert stats["iterations"] == 4 * 5 and stats["settings"]["robust"] == "dcs"
    assert "sigma_x" in (est / "poses.csv").read_text().splitlines()[0]
    capsys.readouterr()
    assert main(["evaluate", str(ds), str(est), "--json"]) == 0
    metrics = json.loads(capsys.readouterr().out)
    assert set(metrics) == {"initial", "estimate"}
    assert metrics["estimate"]["T_WB_ate_m"] >= 0.0


def test_batch_mode(tmp_path):
    ds, est = tmp_path / "ds", tmp_path / "est"
    assert main(["simulate", "--robots", "3", "--steps", "2", "--out", str(ds)]) == 0
    assert main(["solve", str(ds), "--out", str(est), "--batch", "7", "--quiet", "--no-calib"]) == 0
    stats = json.loads((est / "solver.json").read_text())
    assert stats["iterations"] == 7 and stats["settings"]["calibrate"] is False


def test_run_writes_everything(tmp_path):
    out = tmp_path / "run"
    r = run_cli("run", "--robots", "4", "--steps", "3", "--iters-per-step", "4", "--quiet", "--out", str(out))
    assert r.returncode == 0, r.stderr
    assert "T_WB" in r.stdout and "estimate" in r.stdout
    for name in ("dataset/meta.json", "estimate/poses.csv", "estimate/solver.json", "metrics.json",
                 "trajectories.png", "calibration.png", "error_vs_step.png"):
        assert (out / name).exists(), name


def test_bad_dataset_is_a_clear_error_not_a_traceback(tmp_path):
    ds = tmp_path / "ds"
    assert main(["simulate", "--robots", "3", "--steps", "2", "--out", str(ds)]) == 0
    lines = (ds / "odometry.csv").read_text().splitlines()
    lines[2] = lines[2].replace(lines[2].split(",")[3], "nan", 1)
    (ds / "odometry.csv").write_text("\n".join(lines) + "\n")
    r = run_cli("solve", str(ds), "--out", str(tmp_path / "est"))
    assert r.returncode == 2
    assert "Traceback" not in r.stderr
    assert "odometry.csv" in r.stderr and "line 3" in r.stderr


@pytest.mark.parametrize("args", [["--dropout", "1.5"], ["--iters-per-step", "0"]])
def test_bad_options_are_clear_errors(tmp_path, args):
    ds = tmp_path / "ds"
    assert main(["simulate", "--robots", "3", "--steps", "1", "--out", str(ds)]) == 0
    r = run_cli("solve", str(ds), "--out", str(tmp_path / "est"), *args)
    assert r.returncode == 2 and "Traceback" not in r.stderr and "error" in r.stderr


def test_missing_dataset(tmp_path):
    r = run_cli("solve", str(tmp_path / "nope"), "--out", str(tmp_path / "est"))
    assert r.returncode == 2 and "Traceback" not in r.stderr


def test_help_reads_well():
    r = run_cli("--help")
    assert r.returncode == 0
    for cmd in ("run", "simulate", "solve", "evaluate"):
        assert cmd in r.stdout


@pytest.mark.parametrize("solver", ["lm", "gs", "sor"])
def test_solve_with_baselines(tmp_path, solver):
    ds, est = tmp_path / "ds", tmp_path / "est"
    assert main(["simulate", "--robots", "3", "--steps", "2", "--out", str(ds)]) == 0
    assert main(["solve", str(ds), "--out", str(est), "--solver", solver, "--batch", "5", "--quiet"]) == 0
    assert json.loads((est / "solver.json").read_text())["solver"] == solver
    assert (est / "poses.csv").exists() and (est / "calibration.csv").exists()


def test_planar_simulate_solve_evaluate(tmp_path, capsys):
    """``--dim 2``: a 2D dataset with every sensor, solved in a window and by LM, evaluated; its estimate's
    ROS outputs are the 3D poses it equals."""
    ds, est, lm = tmp_path / "ds", tmp_path / "est", tmp_path / "lm"
    assert main(["simulate", "--dim", "2", "--robots", "4", "--steps", "4", "--out", str(ds), "--quiet",
                 "--sensors", "range_bearing,range,bearing,relative_pose"]) == 0
    assert json.loads((ds / "meta.json").read_text())["dim"] == 2
    assert main(["solve", str(ds), "--out", str(est), "--window", "3", "--quiet"]) == 0
    assert main(["solve", str(ds), "--out", str(lm), "--solver", "lm", "--quiet"]) == 0
    assert (est / "poses.csv").read_text().startswith("robot,t,x,y,theta,sigma_x,sigma_y,sigma_rz\n")
    tum = (est / "r000.tum").read_text().split("\n")[0].split()
    assert len(tum) == 8 and float(tum[3]) == 0.0 and float(tum[4]) == float(tum[5]) == 0.0
    capsys.readouterr()
    metrics = {}
    for name in (est, lm):
        assert main(["evaluate", str(ds), str(name), "--json"]) == 0
        metrics[name] = json.loads(capsys.readouterr().out)["estimate"]
    assert metrics[est]["T_WB_ate_m"] == pytest.approx(metrics[lm]["T_WB_ate_m"], rel=0.15)
    assert main(["simulate", "--dim", "4", "--out", str(tmp_path / "x")]) == 2
    assert main(["swarm", str(ds), "--out", str(tmp_path / "w")]) == 2   # the robot processes are 3D
    assert "a 2D dataset" in capsys.readouterr().err
