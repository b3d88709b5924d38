"""The ``swarmcal`` command line: simulate, solve, evaluate, run."""

from __future__ import annotations

import argparse
import json
import math
import sys
import time
from contextlib import contextmanager
from dataclasses import replace
from pathlib import Path
from typing import TYPE_CHECKING, NoReturn

import numpy as np

from swarmcal.evaluation import evaluate
from swarmcal.mrclam.reader import MrclamError
from swarmcal.io import (DatasetError, json_safe, lift, lifted, read_dataset, read_estimate, versioned,
                         write_dataset, write_estimate)
from swarmcal.progress import progress
from swarmcal.sim import SimConfig, simulate

if TYPE_CHECKING:
    from swarmcal.mrclam.config import PlanarConfig


class CliError(Exception):
    """A user-facing error: printed as one line, exit status 2."""


class Parser(argparse.ArgumentParser):
    """argparse with the CLI's one-line errors: ``swarmcal: error: argument --x: ...``, exit 2."""

    def error(self, message: str) -> NoReturn:
        self.exit(2, f"swarmcal: error: {message} (see '{self.prog} --help')\n")


@contextmanager
def input_stage():
    """Inside, a ValueError is the input's (a :class:`CliError`, exit 2); numpy's LinAlgError, a
    ValueError too, stays a failed solve (exit 1)."""
    try:
        yield
    except np.linalg.LinAlgError:
        raise
    except ValueError as exc:
        raise CliError(str(exc)) from exc


def number(kind: type = float, low: float | None = None, high: float | None = None, *,
           above: bool = False, below: bool = False):
    """An argparse ``type=``: a ``kind`` in [``low``, ``high``] (``above``: > ``low``, ``below``: < ``high``);
    argparse names the option in its error."""
    what = " and ".join(filter(None, (
        None if low is None else f"{'>' if above else '>='} {low:g}",
        None if high is None else f"{'<' if below else '<='} {high:g}")))
    what = f"{'an integer' if kind is int else 'a number'}" + (f" {what}" if what else "")

    def parse(text: str):
        try:
            value = kind(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"must be {what}, got {text!r}") from None
        ok = (low is None or (value > low if above else value >= low)) and (
            high is None or (value < high if below else value <= high))
        if not ok:   # NaN too
            raise argparse.ArgumentTypeError(f"must be {what}, got {text!r}")
        return value

    return parse


positive_int, nonnegative_int = number(int, 1), number(int, 0)
positive_float, nonnegative_float = number(float, 0, above=True), number(float, 0)
fraction, open_fraction = number(float, 0, 1), number(float, 0, 1, below=True)   # [0, 1], [0, 1)


def window_steps(text: str) -> int:
    """``--window``: 0 (the whole log) or at least 2 steps."""
    value = nonnegative_int(text)
    if value == 1:
        raise argparse.ArgumentTypeError("must be 0 (the whole log) or at least 2 steps, got '1'")
    return value


def write_json(path: Path, obj) -> None:
    path.write_text(json.dumps(json_safe(versioned(obj)), indent=2) + "\n")


# -- simulate ------------------------------------------------------------------------------
def _add_sim_args(p: argparse.ArgumentParser) -> None:
    g = p.add_argument_group("simulation (the paper's setup; angles in degrees here)")
    d = SimConfig()
    g.add_argument("--robots", type=positive_int, default=d.robots, help="number of robots N (default %(default)s)")
    g.add_argument("--steps", type=nonnegative_int, default=d.steps, help="number of motions T (default %(default)s)")
    g.add_argument("--seed", type=nonnegative_int, default=0, help="random seed (default %(default)s)")
    g.add_argument("--dim", type=number(int, 2, 3), default=d.dim, help=(
        "3: the paper's team in space (SE(3)); 2: in the plane (SE(2), a 2D dataset) (default %(default)s)"))
    g.add_argument("--world-size", type=nonnegative_float, default=d.world_size, help="side of the start cube, m")
    g.add_argument("--outliers", type=fraction, default=0.0, help="fraction of range-bearing outliers (0..1)")
    g.add_argument("--range-sigma", type=nonnegative_float, default=d.range_sigma, help="range noise, m")
    g.add_argument("--bearing-sigma-deg", type=nonnegative_float, default=np.rad2deg(d.bearing_sigma), help="azimuth/elevation noise, deg")
    g.add_argument("--observations", type=nonnegative_int, default=d.observations_per_step, help="robots observed per step")
    g.add_argument("--calib-sensor-sigma-t", type=nonnegative_float, default=d.calib_sensor_sigma_t, help="T_BS factory error, m")
    g.add_argument("--calib-sensor-sigma-deg", type=nonnegative_float, default=np.rad2deg(d.calib_sensor_sigma_r), help="T_BS factory error, deg")
    g.add_argument("--calib-marker-sigma-t", type=nonnegative_float, default=d.calib_marker_sigma_t, help="t_BM factory error, m")
    g.add_argument("--sensors", type=_sensor_list, default=d.sensors, metavar="S[,S...]", help=(
        "the sensors simulated, from the catalogue: " + ", ".join(_catalogue()) + " (default %(default)s)"))
    g.add_argument("--uwb-sigma", type=positive_float, default=d.uwb_sigma, help="UWB range noise, m (default %(default)s)")
    g.add_argument("--nlos", type=fraction, default=d.nlos_fraction, help=(
        "fraction of non-line-of-sight UWB ranges, longer by 0.3-3 m (default %(default)s)"))


def _catalogue() -> list[str]:
    from swarmcal import sensors

    return sensors.names()


def _sensor_list(text: str) -> tuple[str, ...]:
    names = tuple(n.strip() for n in text.split(",") if n.strip())
    unknown = [n for n in names if n not in _catalogue()]
    if unknown or not names:
        raise argparse.ArgumentTypeError(f"unknown sensor {', '.join(unknown) or text!r}; the catalogue has "
                                         f"{', '.join(_catalogue())}")
    return names


def _sim_config(a: argparse.Namespace) -> SimConfig:
    return SimConfig(robots=a.robots, steps=a.steps, seed=a.seed, world_size=a.world_size,
                     outlier_fraction=a.outliers, range_sigma=a.range_sigma,
                     bearing_sigma=np.deg2rad(a.bearing_sigma_deg), observations_per_step=a.observations,
                     calib_sensor_sigma_t=a.calib_sensor_sigma_t,
                     calib_sensor_sigma_r=np.deg2rad(a.calib_sensor_sigma_deg),
                     calib_marker_sigma_t=a.calib_marker_sigma_t, sensors=a.sensors, uwb_sigma=a.uwb_sigma,
                     nlos_fraction=a.nlos, dim=a.dim)


def cmd_simulate(a: argparse.Namespace) -> int:
    ds = simulate(_sim_config(a))
    write_dataset(ds, Path(a.out), compress=a.gzip)
    counts = {"range_bearing": len(ds.meas_t)} | {name: len(obs) for name, obs in ds.observations.items()}
    print(f"wrote {a.out}: {len(ds.robots)} robots, {ds.steps} steps, "
          + ", ".join(f"{n} {name} measurements" for name, n in counts.items() if n or name in a.sensors))
    return 0


# -- solve ---------------------------------------------------------------------------------
#: The solver options of every command that solves: flag -> (SolverConfig field, argparse keywords).
#: Options not given keep the defaults of the input's settings (:class:`~swarmcal.team.SolverConfig`,
#: the paper's; :class:`~swarmcal.mrclam.PlanarConfig` for MR.CLAM logs).
SOLVER_OPTIONS = {
    "--iters-per-step": ("iters_per_step", dict(type=positive_int, metavar="K", help="GBP iterations after each step, at least")),
    "--max-iters-per-step": ("max_iters_per_step", dict(type=nonnegative_int, metavar="K", help=(
        "... then more until converged (--converge-tol), at most this many in all (0: a fixed count)"))),
    "--converge-tol": ("converge_tol", dict(type=nonnegative_float, metavar="X", help=(
        "converged: no pose moved by X of its standard deviation or more in an iteration"))),
    "--final-iters": ("final_iters", dict(type=nonnegative_int, metavar="K", help=(
        "after the last step, iterate on until converged to the centralised fixed point (--final-tol), "
        "at most K more iterations (0: stop with the last step, the paper's protocol)"))),
    "--final-tol": ("final_tol", dict(type=nonnegative_float, metavar="X", help=(
        "converged: the poses' remaining move, extrapolated from the decay of their moves, is below X "
        "standard deviations"))),
    "--robust": ("robust", dict(choices=["dcs", "huber", "none"], help="robust kernel on range-bearing factors")),
    "--dropout": (("dropout_internal", "dropout_external"), dict(type=open_fraction, metavar="P", help=(
        "fraction of messages not updated per iteration"))),
    "--comm-failure": ("comm_failure", dict(type=fraction, metavar="P", help="probability an inter-robot message is lost")),
    "--comm-range": ("comm_range", dict(type=positive_float, metavar="M", help="communication radius, m")),
    "--regulariser": ("regulariser", dict(choices=["bounded", "paper", "off"], help=(
        "adaptive regulariser schedule: 'paper' is the literal one (unbounded lambda)"))),
    "--damping": ("damping", dict(type=open_fraction, metavar="D", help="factor message damping (0..1)")),
    "--calib-sigma": ("calib_sigma", dict(type=nonnegative_float, metavar="S", help="sigma of the soft calibration constraints")),
    "--dcs-phi": ("dcs_phi", dict(type=nonnegative_float, metavar="PHI", help="the DCS kernel's parameter")),
    "--huber-k": ("huber_k", dict(type=nonnegative_float, metavar="K", help="the Huber kernel's threshold, in sigmas")),
    "--window": ("window", dict(type=window_steps, metavar="W", help=(
        "sliding window in steps: memory and time per step stay flat however long the log (0: the whole log)"))),
    "--marginalisation": ("marginalisation", dict(choices=["joint", "messages"], help=(
        "the steps leaving the window: each robot's exact dense marginal on its oldest pose and calibration "
        "(joint) or their messages folded into unary priors"))),
    "--output": ("output", dict(choices=["filter", "lagged", "smoothed"], help=(
        "the trajectory written: each step right after its iterations (filter), when it left the window "
        "(lagged), or the whole log smoothed at the end (smoothed; with a window each robot keeps a "
        "conditional per step, a few hundred bytes)"))),
    "--backend": ("backend", dict(choices=["auto", "numba", "numpy"], help=(
        "GBP engine: compiled (numba, the 'fast' extra) or numpy; auto takes numba when installed"))),
    "--threads": ("threads", dict(type=nonnegative_int, metavar="T", help=(
        "threads of the compiled GBP iteration on graphs of 4,000+ factors (0: $SWARMCAL_THREADS, else one "
        "per core)"))),
    "--covariance": ("covariance", dict(choices=["pam", "local", "beliefs"], help=(
        "the written marginal covariances: Perturb-and-MAP over the team (pam; with a window its lanes are "
        "carried past the window, solved at every step that leaves: robot processes then end every step "
        "together), each robot's exact local marginals (local) or the GBP beliefs (beliefs); "
        "docs/results.md has their consistency"))),
    "--seed": ("seed", dict(type=nonnegative_int, help="random seed of the dropout and the communication failures")),
}


def _add_solver_args(p: argparse.ArgumentParser, seed: bool = True) -> None:
    from swarmcal.mrclam.config import PlanarConfig
    from swarmcal.team import SolverConfig

    paper, mrclam = SolverConfig(), PlanarConfig()
    g = p.add_argument_group("solver (defaults: the paper's; MR.CLAM's where they differ)")
    g.add_argument("--no-calib", action="store_true", default=argparse.SUPPRESS,
                   help="hold the calibration at the factory guess")
    g.add_argument("--batch", type=positive_int, metavar="K", default=argparse.SUPPRESS,
                   help="batch mode: the whole graph from the start, K iterations")
    for flag, (name, kw) in SOLVER_OPTIONS.items():
        if flag == "--seed" and not seed:
            continue
        field = name if isinstance(name, str) else name[0]
        d, m = getattr(paper, field), getattr(mrclam, field)
        shown = "none" if d is None else ("0" if field == "window" and d is None else d)
        default = f"default {shown}" + ("" if d == m else f"; MR.CLAM {m}")
        g.add_argument(flag, default=argparse.SUPPRESS, **dict(kw, help=f"{kw['help']} ({default})"))


def _solver_config(a: argparse.Namespace, kind=None, **model):
    """The settings of the solver options given (the others at ``kind``'s defaults, default
    :class:`~swarmcal.team.SolverConfig`), with ``model``'s fields."""
    from swarmcal.team import SolverConfig

    kind = kind or SolverConfig
    given = dict(model)
    for flag, (name, _) in SOLVER_OPTIONS.items():
        value = getattr(a, flag[2:].replace("-", "_"), None)
        if value is None:
            continue
        for field in (name,) if isinstance(name, str) else name:
            given[field] = None if field == "window" and value == 0 else value
    if getattr(a, "no_calib", False):
        given["calibrate"] = False
    if getattr(a, "batch", None) is not None:
        given.update(batch=True, batch_iterations=a.batch)
    try:
        config = kind(**given)
    except ValueError as exc:   # name the option, not the field
        text = str(exc)
        for flag, (name, _) in SOLVER_OPTIONS.items():
            for field in (name,) if isinstance(name, str) else name:
                if text.startswith(field + " "):
                    text = flag + text[len(field):]
        raise CliError(text) from None
    if config.output == "smoothed" and config.window is not None and not config.keeps_conditionals:
        raise CliError("--output smoothed needs --marginalisation joint: with messages the window keeps no "
                       "conditionals, so there is no 'smoothed' trajectory")
    return config


def _solve_to(ds, out: Path, a: argparse.Namespace, times: np.ndarray | None = None) -> dict:
    from swarmcal.team import solve

    config = _solver_config(a)
    solver = getattr(a, "solver", "gbp")
    if solver == "gbp":
        result = solve(ds, config, progress=lambda it, total, desc: progress(it, total, desc, not a.quiet))
    else:
        from swarmcal.baselines import solve_with

        result = solve_with(ds, solver, config, iterations=getattr(a, "batch", None) or 100)
    write_estimate(result.estimate, out, result.stats, tags=ds.tags)
    from swarmcal.ros.commands import ros_outputs

    gt = ds.groundtruth
    ros_outputs(a, out, lifted(result.estimate), times,   # <id>.tum, estimate.mcap, --rerun (in 3D)
                None if gt is None else replace(gt, poses=lift(gt.poses)), ds.tags)
    return result.stats


def cmd_solve(a: argparse.Namespace) -> int:
    if getattr(a, "topics", None):  # the input is a ROS 2 bag
        from swarmcal.mrclam.config import PlanarConfig
        from swarmcal.ros.commands import solve_bag

        return solve_bag(a, lambda ds, times, out: _solve_dataset(ds, a, times),
                         lambda: _solver_config(a, PlanarConfig, clock_offsets=a.clock_offsets))
    if a.duration is not None:
        raise CliError("--duration applies to a 2D bag (--topics) or, in 'swarmcal mrclam', a MR.CLAM folder")
    return _solve_dataset(read_dataset(Path(a.dataset)), a)


def _solve_dataset(ds, a: argparse.Namespace, times: np.ndarray | None = None) -> int:
    stats = _solve_to(ds, Path(a.out), a, times)
    print(f"wrote {a.out}: {stats['iterations']} iterations in {stats['wall_time_s']:.1f} s")
    if ds.groundtruth is not None and not a.quiet:
        _print_table(ds, read_estimate(Path(a.out), ds))
    return 0


# -- evaluate ------------------------------------------------------------------------------
def _metrics(ds, est) -> dict:
    if ds.groundtruth is None:
        raise CliError("the dataset has no groundtruth/: nothing to evaluate against")
    return {"initial": evaluate(ds.initial_guess(), ds.groundtruth), "estimate": evaluate(est, ds.groundtruth)}


def _print_table(ds, est) -> dict:
    m = _metrics(ds, est)
    tags = "t_BA_ate_m" in m["estimate"]
    print(f"{'':10} {'':6} {'T_WB [m]':>9} {'[deg]':>7} {'T_BS [m]':>9} {'[deg]':>7} {'t_BM [m]':>9}"
          + (f" {'t_BA [m]':>9} {'offset [m]':>10}" if tags else ""))
    for row, vals in m.items():
        print(f"{row:10} N={len(ds.robots):<4} {vals['T_WB_ate_m']:9.4f} {vals['T_WB_are_deg']:7.3f} "
              f"{vals['T_BS_ate_m']:9.4f} {vals['T_BS_are_deg']:7.3f} {vals['t_BM_ate_m']:9.4f}"
              + (f" {vals['t_BA_ate_m']:9.4f} {vals['tag_offset_rmse_m']:10.4f}" if tags else ""))
    return m


def _consistency(ds, columns: dict) -> dict:
    """``{name: consistency summary}`` of the estimates ``columns`` that carry covariances."""
    from swarmcal.consistency import evaluate_consistency, summarise

    _metrics(ds, next(iter(columns.values())))   # the ground-truth check
    return {name: summarise(evaluate_consistency(est, ds.groundtruth)) for name, est in columns.items()}


def _print_consistency(ds, columns: dict) -> dict:
    from swarmcal.consistency import format_table

    stats = _consistency(ds, columns)
    print(format_table(stats))
    return stats


def _lm_marginals(ds, a: argparse.Namespace):
    """The centralised LM's estimate with its exact marginals (inverse of ``J^T J`` at the solution), or
    None above :data:`~swarmcal.baselines.DIRECT_LIMIT` columns."""
    from swarmcal.baselines import DIRECT_LIMIT, solve_with

    D = ds.group.tangent_dim
    columns = len(ds.robots) * (D * (ds.steps + 2) + ds.dim)
    if columns > DIRECT_LIMIT:
        print(f"LM exact marginals skipped: {columns} columns > {DIRECT_LIMIT}")
        return None
    return solve_with(ds, "lm", _solver_config(a), sigmas=True).estimate


def cmd_evaluate(a: argparse.Namespace) -> int:
    with input_stage():   # e.g. --consistency of an estimate without sigmas
        _evaluate(a)
    return 0


def _evaluate(a: argparse.Namespace) -> None:
    ds = read_dataset(Path(a.dataset))
    est = read_estimate(Path(a.estimate), ds)
    if a.json:
        out = _metrics(ds, est)
        if a.consistency:
            out["consistency"] = _consistency(ds, {"estimate": est})["estimate"]
        print(json.dumps(json_safe(out), indent=2))
    else:
        _print_table(ds, est)
        if a.consistency:
            _print_consistency(ds, {"estimate": est})


# -- run -----------------------------------------------------------------------------------
def cmd_run(a: argparse.Namespace) -> int:
    out = Path(a.out) if a.out else Path(time.strftime("swarmcal-run-%Y%m%d-%H%M%S"))
    out.mkdir(parents=True, exist_ok=True)
    ds = simulate(_sim_config(a))
    write_dataset(ds, out / "dataset")
    print(f"simulated {len(ds.robots)} robots x {ds.steps} steps, {len(ds.meas_t)} measurements -> {out / 'dataset'}")
    stats = _solve_to(ds, out / "estimate", a)
    est = read_estimate(out / "estimate", ds)
    print(f"solved: {stats['iterations']} GBP iterations in {stats['wall_time_s']:.1f} s -> {out / 'estimate'}")
    metrics = _print_table(ds, est)
    columns = {f"estimate ({stats['settings']['covariance']})": est}
    lm = _lm_marginals(ds, a)
    if lm is not None:
        columns["LM exact marginals"] = lm
    metrics["consistency"] = _print_consistency(ds, columns)
    write_json(out / "metrics.json", metrics)
    try:
        from swarmcal import plots
    except ImportError as exc:  # matplotlib is optional
        print(f"plots skipped ({exc}); pip install 'swarmcal[plot]'")
    else:
        for path in plots.report(ds, est, stats, out):
            print(f"plot: {path}")
    return 0


# -- experiment ----------------------------------------------------------------------------
def cmd_experiment(a: argparse.Namespace) -> int:
    from swarmcal import experiments

    opts = experiments.Options(out=Path(a.out), seeds=a.seeds, jobs=a.jobs, quick=a.quick, robots=a.robots,
                               steps=a.steps, show_progress=not a.quiet,
                               data=[Path(d) for d in a.data] if a.data else None, reference=a.reference)
    if a.name == "mrclam" and not a.data:
        raise CliError("the mrclam experiment needs --data DIR [DIR ...] (MRCLAM_DatasetN folders)")
    experiments.run(a.name, opts)
    print(f"wrote CSV and PNG into {a.out}")
    return 0


# -- deployment ----------------------------------------------------------------------------
def _add_deploy_args(p: argparse.ArgumentParser) -> None:
    g = p.add_argument_group("deployment")
    g.add_argument("--team", default="default", help="team name: the Zenoh key prefix swarmcal/<team>/")
    g.add_argument("--rate", type=positive_float, default=None,
                   help="replay the log on the wall clock at this many steps per second (default: progress-driven, "
                        "the next step once the current one had its iterations, and its peers theirs: --pace)")
    g.add_argument("--settle", type=nonnegative_float, default=3.0,
                   help="seconds to keep iterating after the team is done (its replays and final iterations)")
    g.add_argument("--final-threshold", type=nonnegative_float, default=None, metavar="X",
                   help="the wire's change threshold in the final iterations (0: every record every iteration; "
                        "default: the wire's own, 0.03)")
    g.add_argument("--period", type=nonnegative_float, default=0.002, help="pause between iterations, s")
    g.add_argument("--assemble", type=nonnegative_float, default=30.0, metavar="S",
                   help="seconds a robot starting afresh waits for every robot of the roster to be alive before its "
                        "first step (0: it starts at once; one not seen by then is named on stderr)")
    g.add_argument("--pace", type=nonnegative_float, default=2.0, metavar="S",
                   help="progress-driven replay: seconds a robot that has had a step's iterations waits for its peers "
                        "to have had theirs before it closes the step (0: it does not wait)")
    g.add_argument("--drop", type=fraction, default=0.0, help="inject: probability a received batch is dropped")
    g.add_argument("--tls", metavar="DIR", help="mutual TLS on tls/ endpoints with the keys in DIR (swarmcal keys)")
    g.add_argument("--roster", metavar="FILE", help="team roster: batches from robots not on it are ignored")


def _duration_steps(duration: float | None, period: float) -> int | None:
    """The steps of the first ``duration`` seconds of a log stepped every ``period`` s."""
    if duration is None:
        return None
    return int(math.floor(duration / period + 1e-9)) + 1


def _check_duration(a: argparse.Namespace, fmt: str) -> None:
    """``--duration`` cuts a MR.CLAM log; a dataset has no such option."""
    if a.duration is not None and fmt != "mrclam":
        raise CliError("--duration applies to a MR.CLAM folder")


def _deployable(dataset: Path, fmt: str) -> None:
    """Rejects a 2D dataset for the robot processes (:mod:`swarmcal.deploy` runs the 3D team)."""
    meta = dataset / "meta.json"
    if fmt == "dataset" and meta.is_file() and json.loads(meta.read_text(encoding="utf-8-sig")).get("dim", 3) == 2:
        raise CliError(f"{dataset}: a 2D dataset (dim 2): 'swarmcal robot' and 'swarmcal swarm' run 3D datasets; "
                       f"solve it with 'swarmcal solve'")


def cmd_robot(a: argparse.Namespace) -> int:
    from swarmcal.deploy.process import RobotProcessConfig, read_solver_config, run_robot

    from swarmcal.deploy import source as source_io

    with input_stage():
        fmt = a.format or source_io.detect_format(a.dataset)
        _deployable(Path(a.dataset), fmt)
        if a.solver_config:
            solver = read_solver_config(Path(a.solver_config), source_io.config_class(fmt))
        else:
            solver = _planar_config(a) if fmt == "mrclam" else _solver_config(a)
    _check_duration(a, fmt)
    steps = _duration_steps(a.duration, getattr(solver, "subsample", 1.0))
    cfg = RobotProcessConfig(dataset=Path(a.dataset), robot_id=a.id, out=Path(a.out), connect=a.connect or [],
                             listen=a.listen or [], team=a.team, steps_per_second=a.rate, settle_seconds=a.settle,
                             iteration_period=a.period, drop_probability=a.drop, start_delay=a.start_delay,
                             partition=a.partition.split(",") if a.partition else [],
                             partition_seconds=a.partition_seconds, control=Path(a.control) if a.control else None,
                             tls_dir=Path(a.tls) if a.tls else None, roster=Path(a.roster) if a.roster else None,
                             state_dir=Path(a.state) if a.state else None, state_every=a.state_every,
                             format=fmt, steps=steps, final_threshold=a.final_threshold,
                             assemble_seconds=a.assemble, pace_seconds=a.pace)
    for ep in cfg.connect + cfg.listen:
        host = ep.split("/", 1)[-1].rsplit(":", 1)[0]
        if ep.startswith("tcp/") and host not in ("127.0.0.1", "localhost", "[::1]"):
            print(f"swarmcal: warning: plain TCP on non-loopback endpoint {ep}: the link is not authenticated "
                  "or encrypted", file=sys.stderr)
    with input_stage():   # its roster, keys, endpoints and share of the input
        stats = run_robot(cfg, solver)
    print(f"robot {a.id}: {stats['iterations']} iterations, {stats['steps_added']} steps, "
          f"{stats['batches_received']} batches in ({stats['invalid_batches']} invalid) -> {a.out}")
    return 0


def cmd_swarm(a: argparse.Namespace) -> int:
    from swarmcal.deploy import source as source_io
    from swarmcal.deploy.swarm import fault_report, parse_fault, run_swarm

    out = Path(a.out)
    extra = ["--team", a.team, "--settle", str(a.settle), "--period", str(a.period), "--drop", str(a.drop),
             "--assemble", str(a.assemble), "--pace", str(a.pace)] + (
        ["--rate", str(a.rate)] if a.rate is not None else []) + (
        ["--final-threshold", str(a.final_threshold)] if a.final_threshold is not None else [])
    dataset, times, ds = Path(a.dataset), None, None
    with input_stage():
        fmt = "dataset" if getattr(a, "topics", None) else a.format or source_io.detect_format(dataset)
        _deployable(dataset, fmt)
    if getattr(a, "topics", None):  # a 3D ROS 2 bag: its dataset goes to EST/input/
        from swarmcal.ros.commands import swarm_input

        ds, times, dataset = swarm_input(a.dataset, a.topics, out / "input", a.duration)
        a.duration = None   # the bag's first --duration s are the robots' dataset
    elif fmt == "dataset":
        ds = read_dataset(dataset)
    solver = _planar_config(a) if fmt == "mrclam" else _solver_config(a)
    _check_duration(a, fmt)
    with input_stage():   # the faults, keys and roster
        faults = [parse_fault(f) for f in a.fault or []]
        run = run_swarm(dataset, out, solver, extra, faults, timeout=a.timeout,
                        tls_dir=Path(a.tls) if a.tls else None, roster=Path(a.roster) if a.roster else None,
                        team=a.team, duration=a.duration, plot=not a.no_plot,
                        launch_delays=_launch_delays(dataset, fmt, a.launch_jitter, a.launch_seed))
    stats = run.robots
    for r, spans in run.down.items():
        print(f"robot {r} down: " + ", ".join(f"{s['fault']} {s['from_s']:.1f} s -> "
                                            + ("end" if s["to_s"] is None else f"{s['to_s']:.1f} s") for s in spans))
    sent = sum(s["bytes_sent"] for s in stats)
    wall = max(s["wall_s"] for s in stats)
    print(f"{len(stats)} robot processes, {sent} bytes sent in {wall:.1f} s -> {out}")
    if fmt == "mrclam":
        from swarmcal.mrclam.output import summary

        print(summary(run.metrics, solver.output))
        return 0
    est = run.estimate
    write_estimate(est, out, {"solver": "gbp-zenoh", "robots": stats, **fault_report(run)}, tags=ds.tags)
    from swarmcal.ros.commands import ros_outputs

    ros_outputs(a, out, est, times, ds.groundtruth)
    if ds.groundtruth is not None:
        _print_table(ds, est)
    return 0


def _launch_delays(dataset: Path, fmt: str, jitter: float, seed: int) -> dict[str, float] | None:
    """``--launch-jitter``: a delay in [0, jitter] s per robot, drawn with ``seed``."""
    if not jitter:
        return None
    from swarmcal.deploy import source as source_io

    robots = source_io.robot_ids(dataset, fmt)
    return dict(zip(robots, np.random.default_rng(seed).uniform(0.0, jitter, len(robots)).tolist()))


def cmd_keys(a: argparse.Namespace) -> int:
    from swarmcal.deploy import security

    try:
        if a.action == "init":
            path = security.init_ca(Path(a.dir), a.team)
        else:
            path = security.issue_robot(Path(a.dir), a.robot_id, a.host or [])
    except FileExistsError as exc:
        raise CliError(f"{exc.filename} exists: remove it first to replace it") from exc
    except (ValueError, OSError) as exc:
        raise CliError(str(exc)) from exc
    print(f"wrote {path} (sha256 {security.fingerprint(path)}) and its key")
    return 0


# -- MR.CLAM -------------------------------------------------------------------------------
def _planar_config(a: argparse.Namespace) -> PlanarConfig:
    """The :class:`~swarmcal.mrclam.PlanarConfig` of ``swarmcal mrclam``'s options."""
    from swarmcal.mrclam.config import PlanarConfig

    return _solver_config(a, PlanarConfig, subsample=a.subsample, odometry_calibration=a.odometry_calib,
                          calib_noise=a.calib_noise, noise=a.noise, landmarks=a.landmarks, start=a.start_prior,
                          range_sigma=a.range_sigma, bearing_sigma_deg=a.bearing_sigma_deg,
                          **({"clock_offsets": a.clock_offsets} if hasattr(a, "clock_offsets") else {}))


def cmd_mrclam(a: argparse.Namespace) -> int:
    from swarmcal.mrclam.reader import read_mrclam
    from swarmcal.mrclam.solve import solve_mrclam
    from swarmcal.mrclam.output import write_mrclam_estimate

    cfg = _planar_config(a)
    log = read_mrclam(Path(a.directory), allow_missing_robots=True)
    for w in log.warnings:
        print(f"swarmcal: note: {w}", file=sys.stderr)
    steps = _duration_steps(a.duration, a.subsample)
    result = solve_mrclam(log, cfg, progress=lambda it, total, desc: progress(it, total, desc, not a.quiet),
                          steps=steps)
    trajectory = cfg.output
    paths = write_mrclam_estimate(result, Path(a.out), plot=not a.no_plot, trajectory=trajectory)
    stats = result.stats
    print(f"{log.name}: {stats.get('steps', '?')} steps in {stats['wall_time_s']:.1f} s -> {a.out}")
    from swarmcal.mrclam.output import robot_ids, summary

    print(summary(result.metrics, trajectory, robot_ids(result)))
    for p in paths:
        print(f"wrote {p}")
    from swarmcal.ros.commands import write_rerun_if_asked
    from swarmcal.ros.write import planar_trajectories

    write_rerun_if_asked(a, planar_trajectories(result, trajectory))
    return 0


def _add_mrclam_model_args(s: argparse.ArgumentParser) -> None:
    from swarmcal.mrclam.config import PlanarConfig

    d = PlanarConfig()
    g = s.add_argument_group("MR.CLAM model")
    g.add_argument("--calib-noise", action="store_true",
                   help="perturb the calibration guess by 0.05 m / 10 deg (seeded), the paper's uncalibrated mode")
    g.add_argument("--odometry-calib", action="store_true",
                   help="also estimate each robot's velocity-command delay and turn-rate scale (beyond the paper)")
    g.add_argument("--noise", choices=["fitted", "paper"], default=d.noise,
                   help="noise model: fitted to the data by a pilot solve (the range-bearing sigmas and the "
                        "odometry's heading sigma; default) or the paper's (0.08 m / 2 deg; odometry 5 deg a step)")
    g.add_argument("--range-sigma", type=positive_float, metavar="M",
                   help="replace the paper's range sigma (m): the model with --noise paper, the pilot's with fitted")
    g.add_argument("--bearing-sigma-deg", type=positive_float, metavar="DEG",
                   help="replace the paper's bearing sigma (deg), as --range-sigma")
    g.add_argument("--landmarks", choices=["anchors", "unknown"], default=d.landmarks,
                   help="landmarks as anchors at their surveyed positions (default) or as unknown variables")
    g.add_argument("--start-prior", choices=["auto", "groundtruth", "landmarks"], default=d.start,
                   help="first-pose prior: at the ground truth where the log has it (auto, default), or fitted "
                        "to the first landmark detections")
    g.add_argument("--subsample", type=positive_float, default=d.subsample, metavar="S",
                   help="solver step, s (default %(default)s)")


def _add_clock_args(s: argparse.ArgumentParser, default: str = "estimate") -> None:
    s.add_argument("--clock-offsets", choices=["estimate", "off"], default=default,
                   help="2D: estimate each robot's clock offset against the first robot's or take the clocks as "
                        "one (default %(default)s; docs/time.md)")


def build_parser() -> argparse.ArgumentParser:
    p = Parser(prog="swarmcal", description=(
        "Distributed multi-robot localisation and extrinsic auto-calibration with Gaussian Belief "
        "Propagation on Lie groups (Murai et al., RA-L 2024)."))
    from swarmcal import __version__

    p.add_argument("--version", action="version", version=f"%(prog)s {__version__}")
    sub = p.add_subparsers(dest="command", required=True, metavar="COMMAND")
    from swarmcal.ros.commands import add_convert_parser, add_ros_args

    s = sub.add_parser("run", help="simulate a team, solve it distributedly and report (the main job)",
                       description="simulate + solve + evaluate, everything written into --out")
    s.add_argument("--out", help="output folder (default: a new swarmcal-run-* folder here)")
    _add_sim_args(s)
    _add_solver_args(s, seed=False)
    s.add_argument("--quiet", action="store_true", help="no progress bar")
    s.set_defaults(func=cmd_run, robots=16, steps=20)

    s = sub.add_parser("simulate", help="write a simulated dataset with ground truth")
    s.add_argument("--out", required=True, help="dataset folder to write")
    s.add_argument("--gzip", action="store_true", help="write .csv.gz files")
    _add_sim_args(s)
    s.set_defaults(func=cmd_simulate)

    s = sub.add_parser("solve", help="estimate poses and calibration of a dataset")
    s.add_argument("dataset", help="dataset folder")
    s.add_argument("--out", required=True, help="estimate folder to write")
    s.add_argument("--solver", choices=["gbp", "lm", "gs", "sor"], default="gbp",
                   help="gbp (distributed, the default), lm (centralised Levenberg-Marquardt), "
                        "gs / sor (block Gauss-Seidel / SOR per robot); --batch K sets their iterations")
    _add_solver_args(s)
    s.add_argument("--duration", type=positive_float, metavar="S",
                   help="a bag (--topics): only its first S seconds (2D as 'swarmcal mrclam --duration')")
    s.add_argument("--quiet", action="store_true", help="no progress bar or table")
    add_ros_args(s)
    _add_clock_args(s)
    s.set_defaults(func=cmd_solve)

    from swarmcal.experiments import EXPERIMENTS

    s = sub.add_parser("experiment", help="rerun one of the paper's experiments (CSV + PNG + table)",
                       description="table1: Table I; solvers: Fig. 5 left; comm-failure: Fig. 5 right; "
                                   "outliers: Fig. 6 left; comm-range: Fig. 6 right; mrclam: Table II")
    s.add_argument("name", choices=sorted(EXPERIMENTS))
    s.add_argument("--out", required=True, help="folder for the CSV files and plots")
    s.add_argument("--seeds", type=positive_int, default=10, help="runs per setting, averaged (default %(default)s, the paper's)")
    s.add_argument("--jobs", type=nonnegative_int, default=1, help="parallel processes (0 = one per core)")
    s.add_argument("--quick", action="store_true", help="a tiny version that runs in seconds")
    s.add_argument("--robots", type=positive_int, help="override the number of robots")
    s.add_argument("--steps", type=positive_int, help="override the number of motions")
    s.add_argument("--data", nargs="+", metavar="DIR", help="mrclam: MRCLAM_DatasetN folders")
    s.add_argument("--reference", action="store_true",
                   help="mrclam: also solve every run by centralised batch LM and report the fixed-lag / batch ratio")
    s.add_argument("--quiet", action="store_true", help="no progress bar")
    s.set_defaults(func=cmd_experiment)

    s = sub.add_parser("robot", help="run one robot's GBP node as its own process, over Zenoh",
                       description="replays the robot's share of DATASET as if live and exchanges GBP "
                                   "boundary messages with its peers over Zenoh")
    s.add_argument("dataset", help="a dataset folder or a MR.CLAM folder (the robot reads only its own rows)")
    s.add_argument("--id", required=True, help="the robot id (as in meta.json; Robot<k> for MR.CLAM)")
    s.add_argument("--format", choices=["dataset", "mrclam"], help="the input's format (default: detected)")
    s.add_argument("--duration", type=positive_float, metavar="S", help="MR.CLAM: only the first S seconds of the log")
    _add_mrclam_model_args(s)
    s.add_argument("--out", required=True, help="folder for this robot's estimate and stats.json")
    s.add_argument("--connect", action="append", metavar="ENDPOINT", help="peer endpoint, e.g. tcp/10.0.0.2:7447")
    s.add_argument("--listen", action="append", metavar="ENDPOINT", help="own endpoint, e.g. tcp/0.0.0.0:7447")
    s.add_argument("--start-delay", type=nonnegative_float, default=0.0, help="seconds to wait before starting the replay")
    s.add_argument("--partition", help="inject: comma-separated peer ids whose messages are ignored ...")
    s.add_argument("--partition-seconds", type=nonnegative_float, default=0.0,
                   help="... for this many seconds from the first one dropped (then it heals)")
    s.add_argument("--control", metavar="FILE", help='inject: peers to cut now, JSON {"cut": [ids]} '
                                                     "(re-read when it changes; swarm's partitions)")
    s.add_argument("--solver-config", metavar="FILE",
                   help="solver settings as JSON (every SolverConfig field; swarm writes it); replaces the solver flags")
    s.add_argument("--state", metavar="DIR", help="keep the robot's state in DIR (saved every --state-every steps "
                                                  "and at exit) and resume from it")
    s.add_argument("--state-every", type=positive_int, default=1, metavar="K", help="steps between state saves (default %(default)s)")
    _add_deploy_args(s)
    _add_solver_args(s)
    s.set_defaults(func=cmd_robot)

    s = sub.add_parser("swarm", help="run every robot of a dataset as its own process on loopback",
                       description="one 'swarmcal robot' process per robot, Zenoh over tcp/127.0.0.1, "
                                   "then gather and evaluate their estimates")
    s.add_argument("dataset")
    s.add_argument("--out", required=True, help="estimate folder (robots/<id>/ holds each process's output)")
    s.add_argument("--timeout", type=positive_float, default=600.0, help="seconds before the processes are killed")
    s.add_argument("--format", choices=["dataset", "mrclam"], help="the input's format (default: detected)")
    s.add_argument("--duration", type=positive_float, metavar="S",
                   help="MR.CLAM or a bag (--topics): only the first S seconds of the log")
    s.add_argument("--no-plot", action="store_true", help="MR.CLAM: do not write trajectories.png")
    s.add_argument("--launch-jitter", type=nonnegative_float, default=0.0, metavar="S",
                   help="inject: start each robot process after a random delay in [0, S] s, so in a random order "
                        "(seeded by --launch-seed)")
    s.add_argument("--launch-seed", type=number(int, 0), default=0, metavar="N", help="seed of --launch-jitter")
    _add_mrclam_model_args(s)
    s.add_argument("--fault", action="append", metavar="SPEC",
                   help="inject (repeatable): kill:ID@T+D (SIGKILL at T s, restart after D s), "
                        "partition:ID1,ID2@T+D, leave:ID@T")
    _add_deploy_args(s)
    _add_solver_args(s)
    add_ros_args(s)
    s.set_defaults(func=cmd_swarm)

    s = sub.add_parser("keys", help="team CA and robot certificates for mutual TLS (--tls DIR)")
    keys = s.add_subparsers(dest="action", required=True, metavar="ACTION")
    k = keys.add_parser("init", help="create the team CA: DIR/ca.pem and DIR/ca.key")
    k.add_argument("--team", required=True, help="team name")
    k.add_argument("--dir", required=True, help="key folder")
    k = keys.add_parser("issue", help="create a robot's DIR/<id>.pem and DIR/<id>.key, signed by the team CA")
    k.add_argument("robot_id")
    k.add_argument("--dir", required=True, help="key folder holding the CA")
    k.add_argument("--host", action="append", help="an address or name the robot listens on (repeatable; "
                                                    "localhost and 127.0.0.1 are always included)")
    s.set_defaults(func=cmd_keys)

    s = sub.add_parser("mrclam", help="localise and auto-calibrate a UTIAS MR.CLAM log (2D, sliding window)",
                       description="reads the original MR.CLAM layout (.dat or .dat.gz) and runs sliding-window "
                                   "GBP; writes EST/RobotK.tum, EST/calibration.csv, metrics and a plot")
    s.add_argument("directory", help="an MRCLAM_DatasetN folder")
    s.add_argument("--out", required=True, help="estimate folder")
    s.add_argument("--duration", type=positive_float, metavar="S",
                   help="solve only the first S seconds of the log (default: all of it)")
    s.add_argument("--no-plot", action="store_true", help="do not write trajectories.png")
    s.add_argument("--quiet", action="store_true", help="no progress bar")
    _add_mrclam_model_args(s)
    from swarmcal.mrclam.config import PlanarConfig

    _add_clock_args(s, PlanarConfig.clock_offsets)   # MR.CLAM logs share one clock
    _add_solver_args(s)   # --seed also draws the calibration noise and the noise fit's hold-out
    add_ros_args(s, topics=False)
    s.set_defaults(func=cmd_mrclam)
    add_convert_parser(sub)
    from swarmcal.ros.play import add_play_parser

    add_play_parser(sub)

    s = sub.add_parser("evaluate", help="RMSE ATE/ARE of an estimate against the dataset's ground truth")
    s.add_argument("dataset")
    s.add_argument("estimate")
    s.add_argument("--json", action="store_true", help="print JSON instead of a table")
    s.add_argument("--consistency", action="store_true", help=(
        "also the consistency of the estimate's covariances (covariance.csv, else the sigma columns): mean "
        "z^2, ANEES with its 95%% chi-square bounds, fraction beyond 3 sigma"))
    s.set_defaults(func=cmd_evaluate)
    leaves = list(sub.choices.values()) + list(keys.choices.values())
    for q in leaves:   # one convention: --quiet everywhere
        if not any("--quiet" in act.option_strings for act in q._actions):
            q.add_argument("--quiet", action="store_true", help="no progress bar")
    return p


def main(argv: list[str] | None = None) -> int:
    """Run one command. Exit status: 0 done, 1 the run failed (a robot process died, a solver gave
    up), 2 bad usage or bad input (the message names the file, the row or the option), 130
    interrupted."""
    try:
        parser = build_parser()   # its --sensors help reads the catalogue, plugins too
    except ImportError as exc:
        print(f"swarmcal: error: {exc}", file=sys.stderr)
        return 2
    try:
        a = parser.parse_args(argv)
    except SystemExit as exc:   # --help, --version, or a bad option (argparse printed why)
        return exc.code
    try:
        return a.func(a)
    except (DatasetError, MrclamError, CliError, OSError, ImportError) as exc:   # the input
        print(f"swarmcal: error: {exc}", file=sys.stderr)
        return 2
    except (RuntimeError, ValueError, ArithmeticError) as exc:   # the run (LinAlgError is a ValueError)
        reason = " ".join(str(exc).split()) or "no reason given"
        print(f"swarmcal: failed: {reason if isinstance(exc, RuntimeError) else f'{type(exc).__name__}: {reason}'}",
              file=sys.stderr)
        return 1
    except KeyboardInterrupt:
        print("swarmcal: interrupted", file=sys.stderr)
        return 130


if __name__ == "__main__":
    sys.exit(main())
