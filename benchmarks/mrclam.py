"""Time and memory of the sliding-window MR.CLAM solve as the log proceeds (flat with log length).

    python benchmarks/mrclam.py --plot docs/results/mrclam_time_memory.png
    python benchmarks/mrclam.py --smooth
    python benchmarks/mrclam.py --smooth --noise-from EST/metrics.json --set converge_tol=0.07

Runs ``swarmcal mrclam``'s default solve (window 30, fitted noise) on one whole log and
prints, for every block of ``--every`` steps, the mean wall time per step (ms), the mean
GBP iterations per step and the resident set size (MiB, ``/proc/self/statm``) at the
block's end; then one JSON line with the totals, the first and last quarter's ms/step and
RSS, the peak RSS (``getrusage``), the GBP iterations and the ATE of each output. ``--plot``
writes step index against ms/step, iterations per step and RSS. ``--noise-from`` takes the
range-bearing sigmas of a ``swarmcal mrclam`` run's ``metrics.json`` (``noise="given"``: no
fit), ``--set NAME=VALUE`` sets any ``PlanarConfig`` field (a JSON value).
"""

from __future__ import annotations

import argparse
import json
import resource
from pathlib import Path

import numpy as np

from swarmcal.mrclam.reader import read_mrclam
from swarmcal.mrclam.config import PlanarConfig
from swarmcal.mrclam.solve import PlanarResult, solve_mrclam

DATA = next((p for p in (Path(__file__).resolve().parents[2] / "shared", Path("/work/shared")) if p.is_dir()),
            Path("shared")) / "data" / "mrclam" / "MRCLAM_Dataset6"


def plot(result: PlanarResult, path: Path, every: int) -> None:
    """Per-step ms (thin) and its ``every``-step mean, iterations per step, and RSS, against the step index."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    s = result.stats
    ms, iters, rss = 1e3 * np.asarray(s["step_time_s"]), np.asarray(s["iterations_per_step"]), np.asarray(s["rss_mib"])
    k = np.arange(len(ms))
    fig, axes = plt.subplots(3, 1, figsize=(8, 7), sharex=True)
    mean = np.convolve(ms, np.ones(every) / every, mode="valid")
    axes[0].plot(k, ms, lw=0.4, alpha=0.5, label="per step")
    axes[0].plot(k[every // 2:][: len(mean)], mean, lw=1.5, label=f"running mean of {every}")
    axes[0].set_ylabel("wall time [ms/step]")
    axes[0].legend(fontsize=8)
    axes[1].plot(k, iters, lw=0.6)
    axes[1].set_ylabel("GBP iterations")
    axes[2].plot(k, rss, lw=1.2)
    axes[2].set_ylabel("RSS [MiB]")
    axes[2].set_ylim(0, 1.1 * rss.max())
    axes[2].set_xlabel("step (1 s of log each)")
    fig.suptitle(f"{result.name}: sliding window {result.config.window}, {len(ms)} steps", fontsize=10)
    for ax in axes:
        ax.grid(True, alpha=0.3)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("dataset", nargs="?", default=str(DATA), help="an MRCLAM_DatasetN folder (default: dataset 6)")
    p.add_argument("--window", type=int, default=PlanarConfig().window)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--every", type=int, default=100, help="steps per printed block (default %(default)s)")
    p.add_argument("--plot", type=Path, help="write the figure here (PNG)")
    p.add_argument("--smooth", action="store_true", help="PlanarConfig(output='smoothed'): keep the conditionals (default: the lagged output, flat memory)")
    p.add_argument("--noise-from", type=Path, metavar="EST/metrics.json", help="the sigmas of a `swarmcal mrclam` run")
    p.add_argument("--set", action="append", default=[], metavar="NAME=VALUE", help="a PlanarConfig field (JSON value)")
    a = p.parse_args()
    log = read_mrclam(a.dataset, allow_missing_robots=True)
    fields = {k: json.loads(v) for k, v in (kv.split("=", 1) for kv in a.set)}
    if a.noise_from:
        fields |= {"noise": "given", "range_bearing_sigma": json.loads(a.noise_from.read_text())["range_bearing_sigma"]}
    res = solve_mrclam(log, PlanarConfig(window=a.window, seed=a.seed, output="smoothed" if a.smooth else "lagged",
                                         **fields))
    s = res.stats
    ms, iters, rss = 1e3 * np.asarray(s["step_time_s"]), np.asarray(s["iterations_per_step"]), np.asarray(s["rss_mib"])
    K = len(ms)
    print(f"{'steps':>11} {'ms/step':>8} {'iters':>6} {'RSS MiB':>8}")
    for lo in range(0, K, a.every):
        hi = min(lo + a.every, K)
        print(f"{lo:5d}-{hi - 1:<5d} {ms[lo:hi].mean():8.1f} {iters[lo:hi].mean():6.1f} {rss[hi - 1]:8.1f}")
    q = max(K // 4, 1)
    print(json.dumps({
        "dataset": res.name, "window": a.window, "steps": K, "solve_s": round(float(ms.sum()) / 1e3, 1),
        "fit_s": round(s["fit_time_s"], 1), "ms_per_step_first_quarter": round(float(ms[:q].mean()), 1),
        "ms_per_step_last_quarter": round(float(ms[-q:].mean()), 1), "ms_per_step_max": round(float(ms.max()), 1),
        "iterations_per_step_mean": round(float(iters.mean()), 1),
        "ms_per_iteration_first_last_quarter": [round(float(ms[:q].sum() / iters[:q].sum()), 2),
                                                round(float(ms[-q:].sum() / iters[-q:].sum()), 2)],
        "rss_mib_first_quarter_end": round(float(rss[q - 1]), 1), "rss_mib_last": round(float(rss[-1]), 1),
        "peak_rss_mib": round(resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0, 1),
        "iterations": s["iterations"], "settings": fields,
        **{f"{o}T_WB_ate_m": None if res.metrics is None else round(res.metrics.get(f"{o}T_WB_ate_m", float("nan")), 5)
           for o in ("", "lagged_", "smoothed_")},
    }))
    if a.plot:
        plot(res, a.plot, min(a.every, K))
        print(f"wrote {a.plot}")


if __name__ == "__main__":
    main()
