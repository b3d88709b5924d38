"""The paper's experiments, one function each: CSV + PNG into a folder, and a printed table.

Every experiment is a grid of independent runs ``(setting, seed)``, executed in
parallel processes (``jobs``) with a progress bar, deterministic for a seed:
the dataset of seed ``s`` is ``simulate(SimConfig(seed=s, ...))`` and the solver
seed is ``s`` too. Results are averaged over seeds as in the paper.
"""

from __future__ import annotations

import csv
import math
import os
from dataclasses import dataclass, replace
from pathlib import Path
from typing import Callable

import numpy as np

from swarmcal.consistency import Z2_COLUMNS, z2_columns
from swarmcal.evaluation import evaluate
from swarmcal.progress import run_jobs
from swarmcal.team import SolverConfig, Team, solve
from swarmcal.sim import SimConfig, simulate

METRICS = ("T_WB_ate_m", "T_WB_are_deg", "T_BS_ate_m", "T_BS_are_deg", "t_BM_ate_m")


@dataclass
class Options:
    """Common options: ``seeds`` runs per setting, ``jobs`` processes, ``quick`` a tiny version."""

    out: Path
    seeds: int = 10
    jobs: int = 1
    quick: bool = False
    robots: int | None = None
    steps: int | None = None
    show_progress: bool = True
    data: list[Path] | None = None
    reference: bool = False


# -- running a grid ------------------------------------------------------------------------
def _grid(task: Callable[[dict], list[dict]], settings: list[dict], opts: Options, desc: str) -> list[dict]:
    """Run ``task(setting | {seed})`` for every setting and seed; returns all rows."""
    jobs = [dict(s, seed=seed) for s in settings for seed in range(opts.seeds)]
    return [row for rows in run_jobs(task, jobs, opts.jobs, desc, opts.show_progress) for row in rows]


def _write_csv(path: Path, rows: list[dict]) -> Path:
    keys = list(dict.fromkeys(k for r in rows for k in r))
    with open(path, "w", newline="") as f:
        w = csv.DictWriter(f, fieldnames=keys)
        w.writeheader()
        w.writerows(rows)
    return path


def _mean_by(rows: list[dict], keys: tuple[str, ...]) -> list[dict]:
    """Average every metric over the rows sharing ``keys`` (i.e. over seeds)."""
    groups: dict[tuple, list[dict]] = {}
    for r in rows:
        groups.setdefault(tuple(r[k] for k in keys), []).append(r)
    out = []
    for key, rs in groups.items():
        agg = dict(zip(keys, key), seeds=len(rs))
        for m in rs[0]:
            if m not in keys and m != "seed" and isinstance(rs[0][m], (int, float)):
                agg[m] = float(np.mean([r[m] for r in rs]))
        out.append(agg)
    return out


def _print_table(rows: list[dict], keys: tuple[str, ...], metrics=METRICS) -> None:
    widths = [max(len(k), *(len(str(r[k])) for r in rows)) + 2 for k in keys]
    cols = [max(len(m), 8) + 2 for m in metrics]
    print("".join(f"{k:>{w}}" for k, w in zip(keys, widths)) + "".join(f"{m:>{w}}" for m, w in zip(metrics, cols)))
    for r in rows:
        print("".join(f"{str(r[k]):>{w}}" for k, w in zip(keys, widths))
              + "".join(f"{r.get(m, float('nan')):{w}.4f}" for m, w in zip(metrics, cols)))


def _sim(setting: dict, robots: int, steps: int, **kw) -> SimConfig:
    return SimConfig(robots=setting.get("robots", robots), steps=setting.get("steps", steps),
                     seed=setting["seed"], **kw)


#: The settings of the experiments that score errors only: their estimates carry the beliefs'
#: covariances, not a covariance solve (Perturb-and-MAP at N = 64 costs more than a run of 200
#: iterations, and the errors do not depend on it). Table I scores the covariances too.
ERRORS_ONLY = dict(covariance="beliefs")


# -- Table I -------------------------------------------------------------------------------
def _table1_task(job: dict) -> list[dict]:
    from swarmcal.baselines import solve_with

    ds = simulate(_sim(job, job["robots"], job["steps"]))
    base = SolverConfig(robust="none", seed=job["seed"], iters_per_step=job["iters"], final_iters=0)
    gt = ds.groundtruth
    runs = {
        "Initial": ds.initial_guess(),
        "LM w/ Calib.": solve_with(ds, "lm", base, iterations=100, tol=1e-8, sigmas=True).estimate,
        "Ours w/ Calib.": solve(ds, base).estimate,
        "Ours w/ Calib. (paper regulariser)": solve(ds, replace(base, regulariser="paper")).estimate,
        "Ours w/o Calib.": solve(ds, replace(base, calibrate=False)).estimate,
    }
    return [dict(N=job["robots"], method=name, seed=job["seed"], **evaluate(est, gt), **z2_columns(est, gt))
            for name, est in runs.items()]


def table1(opts: Options) -> list[dict]:
    """Paper Table I: accuracy against N for LM and GBP with and without auto-calibration."""
    sizes = [opts.robots] if opts.robots else ([6] if opts.quick else [16, 32, 64, 128])
    steps = opts.steps or (4 if opts.quick else 50)
    iters = 5 if opts.quick else 30
    rows = _grid(_table1_task, [dict(robots=n, steps=steps, iters=iters) for n in sizes], opts, "table1")
    _write_csv(opts.out / "table1_runs.csv", rows)
    mean = _mean_by(rows, ("N", "method"))
    _write_csv(opts.out / "table1.csv", mean)
    _print_table(mean, ("N", "method"))
    print("mean z^2 of the written covariances (1 when consistent; LM: its exact marginals, up to "
          "baselines.DIRECT_LIMIT columns)")
    _print_table(mean, ("N", "method"), tuple(Z2_COLUMNS.values()))
    _plot_bars(mean, "N", "method", opts.out / "table1.png", "Table I: RMSE ATE against the number of robots")
    return mean


# -- curves against iterations (solvers, comm-failure) ---------------------------------------
def _curve_recorder(gt, every: int = 1):
    curve: list[dict] = []

    def record(team: Team, k: int) -> None:
        if k % every == 0:
            curve.append({"iteration": k, **evaluate(team.estimate(with_sigma=False), gt)})

    return curve, record


def _solvers_task(job: dict) -> list[dict]:
    from swarmcal.baselines import solve_with

    ds = simulate(_sim(job, 16, 10))
    cfg = SolverConfig(robust="none", seed=job["seed"], batch=True, batch_iterations=job["iters"], **ERRORS_ONLY)
    rows = []
    if job["solver"] == "gbp":
        curve, rec = _curve_recorder(ds.groundtruth)
        solve(ds, cfg, on_iteration=rec)
    else:
        curve, rec = _curve_recorder(ds.groundtruth)
        solve_with(ds, job["solver"], cfg, iterations=job["iters"] if job["solver"] != "lm" else 100,
                   callback=rec)
        if job["solver"] == "lm":
            curve = [dict(curve[-1], iteration="final")]
    for c in curve:
        rows.append(dict(solver=job["solver"], seed=job["seed"], **c))
    return rows


def solvers(opts: Options) -> list[dict]:
    """Paper Fig. 5 left: GBP against block Gauss-Seidel and SOR, error per iteration (sweep)."""
    iters = 10 if opts.quick else 100
    settings = [dict(solver=s, iters=iters, robots=opts.robots or (4 if opts.quick else 16),
                     steps=opts.steps or (3 if opts.quick else 10)) for s in ("gbp", "gs", "sor", "lm")]
    rows = _grid(_solvers_task, settings, opts, "solvers")
    _write_csv(opts.out / "solvers_runs.csv", rows)
    mean = _mean_by(rows, ("solver", "iteration"))
    _write_csv(opts.out / "solvers.csv", mean)
    lm = [r for r in mean if r["solver"] == "lm"]
    curves = {s: [r for r in mean if r["solver"] == s] for s in ("gbp", "gs", "sor")}
    _plot_curves(curves, opts.out / "solvers.png", "GBP vs block Gauss-Seidel / SOR (whole graph)",
                 reference=lm[0] if lm else None)
    # a GS / SOR sweep is N sequential robot updates: N communication rounds to GBP's one
    n = settings[0]["robots"]
    rounds = {s: [dict(r, iteration=r["iteration"] * (1 if s == "gbp" else n)) for r in c] for s, c in curves.items()}
    _plot_curves(rounds, opts.out / "solvers_rounds.png", "the same against communication rounds",
                 reference=lm[0] if lm else None, xlabel="communication rounds (a GS/SOR sweep = N rounds)")
    final = [c[-1] for c in curves.values() if c] + lm
    _print_table(final, ("solver", "iteration"))
    return mean


def _comm_failure_task(job: dict) -> list[dict]:
    ds = simulate(_sim(job, 16, 50))
    cfg = SolverConfig(seed=job["seed"], batch=True, batch_iterations=job["iters"], comm_failure=job["rate"],
                       **ERRORS_ONLY)
    curve, rec = _curve_recorder(ds.groundtruth)
    solve(ds, cfg, on_iteration=rec)
    return [dict(failure=job["rate"], seed=job["seed"], **c) for c in curve]


def comm_failure(opts: Options) -> list[dict]:
    """Paper Fig. 5 right: a fraction of inter-robot messages lost in every iteration."""
    rates = [0.0, 0.5, 1.0] if opts.quick else [0.0, 0.2, 0.4, 0.6, 0.8, 0.9, 1.0]
    iters = 10 if opts.quick else 200
    settings = [dict(rate=r, iters=iters, robots=opts.robots or (4 if opts.quick else 16),
                     steps=opts.steps or (3 if opts.quick else 50)) for r in rates]
    rows = _grid(_comm_failure_task, settings, opts, "comm-failure")
    _write_csv(opts.out / "comm_failure_runs.csv", rows)
    mean = _mean_by(rows, ("failure", "iteration"))
    _write_csv(opts.out / "comm_failure.csv", mean)
    curves = {f"{100 * r:.0f}% lost": [m for m in mean if m["failure"] == r] for r in rates}
    _plot_curves(curves, opts.out / "comm_failure.png", "communication failure (whole graph)")
    _print_table([c[-1] for c in curves.values()], ("failure", "iteration"))
    return mean


# -- final errors against a setting (outliers, comm-range) ------------------------------------
def _final_task(job: dict) -> list[dict]:
    ds = simulate(_sim(job, job["robots"], job["steps"], outlier_fraction=job.get("outliers", 0.0)))
    cfg = SolverConfig(seed=job["seed"], robust=job.get("robust", "dcs"), comm_range=job.get("radius", math.inf),
                       iters_per_step=job["iters"], final_iters=0, **ERRORS_ONLY)
    res = solve(ds, cfg)
    row = {k: job[k] for k in ("outliers", "robust", "radius") if k in job}
    if "radius" in job:
        row["pairs_in_range"] = pairs_in_range(ds.groundtruth.poses, job["radius"])
        row["measurements_in_range"] = measurements_in_range(ds, job["radius"])
    return [dict(row, seed=job["seed"], **evaluate(res.estimate, ds.groundtruth))]


def pairs_in_range(poses: np.ndarray, radius: float) -> float:
    """Fraction of robot pairs within ``radius`` of each other, averaged over steps (``poses (N, T+1, 4, 4)``)."""
    p = poses[..., :3, 3]
    i, j = np.triu_indices(p.shape[0], 1)
    return float((np.linalg.norm(p[i] - p[j], axis=-1) <= radius).mean())


def measurements_in_range(ds, radius: float) -> float:
    """Fraction of the inter-robot measurements of dataset ``ds`` taken between robots within ``radius``
    of each other (true positions at the measurement's step): the others' messages never travel."""
    p = ds.groundtruth.poses[..., :3, 3]
    d = np.linalg.norm(p[ds.meas_observer, ds.meas_t] - p[ds.meas_target, ds.meas_t], axis=-1)
    return float((d <= radius).mean()) if len(d) else 1.0


def _final_settings(opts: Options, extra: list[dict]) -> list[dict]:
    robots = opts.robots or (6 if opts.quick else 64)
    steps = opts.steps or (4 if opts.quick else 50)
    return [dict(e, robots=robots, steps=steps, iters=5 if opts.quick else 30) for e in extra]


def outliers(opts: Options) -> list[dict]:
    """Paper Fig. 6 left: uniform outliers among the range-bearing measurements, DCS on and off."""
    fractions = [0.0, 0.4] if opts.quick else [0.0, 0.1, 0.2, 0.3, 0.4]
    settings = _final_settings(opts, [dict(outliers=f, robust=k) for k in ("dcs", "none") for f in fractions])
    rows = _grid(_final_task, settings, opts, "outliers")
    _write_csv(opts.out / "outliers_runs.csv", rows)
    mean = _mean_by(rows, ("robust", "outliers"))
    _write_csv(opts.out / "outliers.csv", mean)
    _plot_final(mean, "outliers", "robust", opts.out / "outliers.png", "outlier fraction")
    _print_table(mean, ("robust", "outliers"))
    return mean


def comm_range(opts: Options) -> list[dict]:
    """Paper Fig. 6 right: communication limited to a radius (0 m = none, inf = unlimited)."""
    radii = [0.0, 10.0, math.inf] if opts.quick else [0.0, 4.0, 6.0, 8.0, 10.0, 20.0, math.inf]
    settings = _final_settings(opts, [dict(radius=r) for r in radii])
    rows = _grid(_final_task, settings, opts, "comm-range")
    _write_csv(opts.out / "comm_range_runs.csv", rows)
    mean = _mean_by(rows, ("radius",))
    _write_csv(opts.out / "comm_range.csv", mean)
    _plot_final(mean, "radius", None, opts.out / "comm_range.png", "communication radius [m]")
    _print_table(mean, ("radius",), METRICS + ("pairs_in_range", "measurements_in_range"))
    return mean


# -- plots ---------------------------------------------------------------------------------
def _axes(n: int = 3):
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(n, 1, figsize=(7, 2.6 * n), sharex=True)
    return plt, fig, axes


_PANELS = (("T_WB_ate_m", "T_WB ATE [m]"), ("T_BS_ate_m", "T_BS ATE [m]"), ("t_BM_ate_m", "t_BM ATE [m]"))


def _save(plt, fig, axes, path: Path, title: str, xlabel: str) -> None:
    axes[0].legend(fontsize=8)
    axes[-1].set_xlabel(xlabel)
    for ax in axes:
        ax.grid(True, alpha=0.3)
    fig.suptitle(title)
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)


def _plot_curves(curves: dict[str, list[dict]], path: Path, title: str, reference: dict | None = None,
                 xlabel: str = "iteration (sweep for GS/SOR)") -> None:
    plt, fig, axes = _axes()
    for label, rows in curves.items():
        for ax, (k, name) in zip(axes, _PANELS):
            ax.plot([r["iteration"] for r in rows], [r[k] for r in rows], label=label)
            ax.set_ylabel(name)
            ax.set_yscale("log")
    if reference is not None:
        for ax, (k, _) in zip(axes, _PANELS):
            ax.axhline(reference[k], color="k", ls="--", lw=1, label="LM (final)")
    _save(plt, fig, axes, path, title, xlabel)


def _plot_final(rows: list[dict], x: str, group: str | None, path: Path, xlabel: str) -> None:
    plt, fig, axes = _axes()
    groups = sorted({r[group] for r in rows}) if group else [None]
    for gname in groups:
        rs = sorted((r for r in rows if group is None or r[group] == gname), key=lambda r: r[x])
        xs = [r[x] if math.isfinite(r[x]) else 2 * max(v[x] for v in rs if math.isfinite(v[x])) for r in rs]
        for ax, (k, name) in zip(axes, _PANELS):
            ax.plot(xs, [r[k] for r in rs], "o-", label=f"{group}={gname}" if group else "GBP")
            ax.set_ylabel(name)
    _save(plt, fig, axes, path, f"final error against {xlabel} (inf plotted at the right)", xlabel)


def _plot_bars(rows: list[dict], x: str, group: str, path: Path, title: str) -> None:
    plt, fig, axes = _axes()
    xs = sorted({r[x] for r in rows})
    groups = list(dict.fromkeys(r[group] for r in rows))
    width = 0.8 / len(groups)
    for gi, gname in enumerate(groups):
        for ax, (k, name) in zip(axes, _PANELS):
            vals = [next((r[k] for r in rows if r[x] == xv and r[group] == gname), np.nan) for xv in xs]
            ax.bar(np.arange(len(xs)) + gi * width, vals, width, label=gname)
            ax.set_ylabel(name)
    axes[-1].set_xticks(np.arange(len(xs)) + 0.4 - width / 2, [str(v) for v in xs])
    _save(plt, fig, axes, path, title, x)


def mrclam(opts: Options) -> list[dict]:
    """Paper Table II: MR.CLAM, (calibration noise off/on) x (auto-calibration off/on), seeds for the noise."""
    from swarmcal.mrclam.config import PlanarConfig
    from swarmcal.mrclam.table2 import table2, table2_summary

    if not opts.data:
        raise ValueError("the mrclam experiment needs --data DIR [DIR ...] (MRCLAM_DatasetN folders)")
    steps = opts.steps or (40 if opts.quick else None)
    seeds = 1 if opts.quick else opts.seeds
    rows = []
    for noise in ("paper", "fitted"):
        cfg = PlanarConfig(noise=noise, window=10 if opts.quick else 30)
        runs = table2([str(d) for d in opts.data], seeds=seeds, config=cfg, jobs=opts.jobs, steps=steps,
                      reference=opts.reference, show=opts.show_progress)
        rows += [dict(r, noise_model=noise) for r in table2_summary(runs)]
        _write_csv(opts.out / f"table2_runs_{noise}.csv", runs)
    rows = [{k: (float("nan") if v == "unscored" else v) for k, v in r.items() if not isinstance(v, (list, dict))}
            for r in rows]  # datasets without ground truth print as nan
    _write_csv(opts.out / "table2.csv", rows)
    keys = ("noise_model", "dataset", "noise", "auto_calib")
    for r in rows:
        r["dataset"] = Path(str(r["dataset"])).name
    _print_table(rows, keys, tuple(m for m in ("T_WB_ate_m", "lagged_T_WB_ate_m", "smoothed_T_WB_ate_m", "T_WB_are_deg", "T_BS_ate_m",
                                               "t_BM_ate_m", "batch_T_WB_ate_m", "lagged_over_batch",
                                               "smoothed_over_batch") if m in rows[0]))
    return rows


EXPERIMENTS: dict[str, Callable[[Options], list[dict]]] = {
    "table1": table1,
    "solvers": solvers,
    "comm-failure": comm_failure,
    "outliers": outliers,
    "comm-range": comm_range,
    "mrclam": mrclam,
}


def run(name: str, opts: Options) -> list[dict]:
    """Run experiment ``name`` (a key of :data:`EXPERIMENTS`) into ``opts.out``."""
    opts.out.mkdir(parents=True, exist_ok=True)
    if opts.jobs <= 0:
        opts.jobs = os.cpu_count() or 1
    return EXPERIMENTS[name](opts)
