"""One CLI convention: input first, --quiet everywhere, exit 2 with a message that names the
option or the file on bad usage or input (never a traceback), and every solver option reaching
the configuration."""

import argparse
import dataclasses
import importlib.metadata
import json

import pytest

from conftest import MRCLAM
from swarmcal.cli import build_parser, main, _planar_config, _solver_config
from swarmcal.io import write_dataset
from swarmcal.mrclam.config import PlanarConfig
from swarmcal.sim import SimConfig, simulate
from swarmcal.team import SolverConfig


@pytest.fixture(scope="module")
def dataset(tmp_path_factory):
    path = tmp_path_factory.mktemp("ds") / "ds"
    write_dataset(simulate(SimConfig(robots=3, steps=2, seed=0)), path)
    return path


def commands() -> dict:
    return build_parser()._subparsers._group_actions[0].choices


def test_every_command_takes_quiet_and_reads_well():
    for name, parser in commands().items():
        text = parser.format_help()
        assert "--quiet" in text or name == "keys", name


@pytest.mark.parametrize("argv, names", [
    (["simulate", "--robots", "0", "--out", "{tmp}/s"], "robot"),
    (["run", "--steps", "-1", "--out", "{tmp}/r"], "step"),
    (["solve", "{ds}", "--out", "{tmp}/e", "--dropout", "1.5"], "--dropout"),
    (["solve", "{ds}", "--out", "{tmp}/e", "--window", "1"], "--window"),
    (["solve", "{tmp}/missing", "--out", "{tmp}/e"], "missing"),
    (["evaluate", "{ds}", "{tmp}/no-estimate"], "no-estimate"),
    (["experiment", "table1", "--seeds", "0", "--out", "{tmp}/x"], "--seeds"),
    (["robot", "{ds}", "--id", "nobody", "--out", "{tmp}/o"], "nobody"),
    (["robot", "{tmp}", "--id", "r000", "--out", "{tmp}/o"], "neither a swarmcal dataset"),
    (["swarm", "{ds}", "--out", "{tmp}/w", "--damping", "2"], "--damping"),
    (["swarm", "{ds}", "--out", "{tmp}/w", "--duration", "5"], "--duration"),
    (["robot", "{ds}", "--id", "r000", "--out", "{tmp}/o", "--duration", "5"], "--duration"),
    (["keys", "issue", "r1", "--dir", "{tmp}/no-keys"], "no-keys"),
    (["mrclam", "{tmp}/no-log", "--out", "{tmp}/m"], "no-log"),
    (["convert", "mrclam", "{tmp}/no-log", "--out", "{tmp}/b"], "no-log"),
])
def test_bad_input_exits_2_with_a_message(tmp_path, capsys, dataset, argv, names):
    argv = [a.format(tmp=tmp_path, ds=dataset) for a in argv]
    assert main(argv) == 2
    err = capsys.readouterr().err
    assert "Traceback" not in err and err.startswith("swarmcal: error:") and names in err, err


def _flags(kind) -> list[str]:
    """A non-default value for every solver option: ``--flag value`` pairs."""
    d = kind()
    values = {"--iters-per-step": "7", "--max-iters-per-step": "9", "--converge-tol": "0.5",
              "--robust": "huber" if d.robust != "huber" else "dcs", "--dropout": "0.2", "--comm-failure": "0.1",
              "--comm-range": "12.5", "--regulariser": "paper", "--damping": "0.25", "--calib-sigma": "0.002",
              "--window": "11", "--marginalisation": "messages", "--output": "lagged", "--backend": "numpy",
              "--seed": "5", "--dcs-phi": "4", "--huber-k": "2", "--covariance": "beliefs",
              "--final-iters": "17", "--final-tol": "0.2", "--threads": "3"}
    return [x for flag, v in values.items() for x in (flag, v)] + ["--no-calib", "--batch", "40"]


@pytest.mark.parametrize("command, kind", [("solve", SolverConfig), ("mrclam", PlanarConfig)])
def test_every_solver_option_reaches_the_configuration(command, kind):
    first = {"solve": ["ds", "--out", "e"], "mrclam": ["log", "--out", "e"]}[command]
    a = build_parser().parse_args([command, *first, *_flags(kind)])
    cfg = _planar_config(a) if kind is PlanarConfig else _solver_config(a)
    changed = {f.name for f in dataclasses.fields(SolverConfig)
               if getattr(cfg, f.name) != getattr(kind(), f.name)}
    assert changed == {f.name for f in dataclasses.fields(SolverConfig)}, set(
        f.name for f in dataclasses.fields(SolverConfig)) - changed
    assert (cfg.window, cfg.output, cfg.dropout_internal, cfg.dropout_external) == (11, "lagged", 0.2, 0.2)


def test_options_not_given_keep_the_inputs_defaults():
    a = build_parser().parse_args(["mrclam", "log", "--out", "e"])
    assert _planar_config(a) == PlanarConfig()
    a = build_parser().parse_args(["solve", "ds", "--out", "e"])
    assert _solver_config(a) == SolverConfig()


@pytest.mark.skipif(not (MRCLAM / "MRCLAM_Dataset6").is_dir(), reason="no MR.CLAM data")
def test_robot_detects_a_mrclam_folder(tmp_path, capsys):
    assert main(["robot", str(MRCLAM / "MRCLAM_Dataset6"), "--id", "Robot9", "--out", str(tmp_path)]) == 2
    assert "Robot9" in capsys.readouterr().err


def leaves(parser: argparse.ArgumentParser):
    """Every (command, parser) that takes options, sub-commands' included."""
    for action in parser._actions:
        if isinstance(action, argparse._SubParsersAction):
            for name, sub in action.choices.items():
                yield name, sub
                yield from ((f"{name} {n}", p) for n, p in leaves(sub))


def test_every_numeric_option_is_checked_by_argparse():
    for name, parser in leaves(build_parser()):
        for action in parser._actions:
            assert action.type not in (int, float), f"swarmcal {name} {action.option_strings}: a bare {action.type}"


@pytest.mark.parametrize("argv, option", [
    (["robot", "{ds}", "--id", "r000", "--out", "{tmp}/o", "--period", "-1"], "--period"),
    (["simulate", "--out", "{tmp}/s", "--outliers", "1.5"], "--outliers"),
    (["simulate", "--out", "{tmp}/s", "--robots", "two"], "--robots"),
    (["solve", "{ds}", "--out", "{tmp}/e", "--iters-per-step", "0"], "--iters-per-step"),
    (["solve", "{ds}", "--out", "{tmp}/e", "--comm-range", "nan"], "--comm-range"),
    (["solve", "{ds}", "--out", "{tmp}/e", "--window", "1"], "--window"),
    (["swarm", "{ds}", "--out", "{tmp}/w", "--drop", "-0.1"], "--drop"),
    (["swarm", "{ds}", "--out", "{tmp}/w", "--timeout", "0"], "--timeout"),
    (["mrclam", "{tmp}", "--out", "{tmp}/m", "--subsample", "0"], "--subsample"),
    (["experiment", "table1", "--out", "{tmp}/x", "--jobs", "-2"], "--jobs"),
    (["convert", "dataset", "{ds}", "--out", "{tmp}/b", "--step", "-1"], "--step"),
])
def test_bad_numbers_exit_2_naming_the_option(tmp_path, capsys, dataset, argv, option):
    assert main([a.format(tmp=tmp_path, ds=dataset) for a in argv]) == 2
    err = capsys.readouterr().err
    assert err.startswith(f"swarmcal: error: argument {option}: must be ") and err.count("\n") == 1, err
    assert not (tmp_path / "o").exists() and not (tmp_path / "s").exists()


def test_a_failed_solve_exits_1_and_bad_input_2(tmp_path, capsys, dataset, monkeypatch):
    import numpy as np

    def singular(*args, **kwargs):
        np.linalg.inv(np.zeros((2, 2)))

    monkeypatch.setattr("swarmcal.team.solve", singular)
    assert main(["solve", str(dataset), "--out", str(tmp_path / "e"), "--quiet"]) == 1
    err = capsys.readouterr().err
    assert err == "swarmcal: failed: LinAlgError: Singular matrix\n", err
    bad = tmp_path / "bad"
    bad.mkdir()
    (bad / "meta.json").write_text("{not json")
    assert main(["solve", str(bad), "--out", str(tmp_path / "e"), "--quiet"]) == 2
    err = capsys.readouterr().err
    assert err.startswith("swarmcal: error:") and "meta.json" in err and "Traceback" not in err


def test_version_from_the_package_metadata_and_in_every_json(tmp_path, capsys, dataset):
    version = importlib.metadata.version("swarmcal")
    assert main(["--version"]) == 0
    assert capsys.readouterr().out == f"swarmcal {version}\n"
    assert main(["solve", str(dataset), "--out", str(tmp_path / "e"), "--quiet", "--iters-per-step", "2",
                 "--final-iters", "0", "--covariance", "beliefs"]) == 0
    assert json.loads((tmp_path / "e" / "solver.json").read_text())["swarmcal_version"] == version
    from swarmcal.cli import write_json

    write_json(tmp_path / "metrics.json", {"x": 1})   # what 'swarmcal run' writes its metrics with
    assert json.loads((tmp_path / "metrics.json").read_text()) == {"swarmcal_version": version, "x": 1}
