"""MR.CLAM as range-only against range-bearing, dataset by dataset (docs/sensors.md, "MR.CLAM as range-only").

    python benchmarks/mrclam_range_only.py /work/shared/data/mrclam/MRCLAM_Dataset6 --duration 300 --work /tmp/ro
    python benchmarks/mrclam_range_only.py DIR1 DIR2 ... --duration 300 --range-sigma 0.25 --work /tmp/ro --reuse

For each ``MRCLAM_DatasetN`` folder, in ``--work``: ``swarmcal convert mrclam DIR --out dsN_range
--sensors range [--range-sigma M]`` (the detections' ranges alone, between the camera's and the target's
tags), then ``swarmcal solve dsN_range --topics dsN_range/TOPICS.toml --duration S --out estN_range``
and the range-bearing ``swarmcal mrclam DIR --duration S --out estN_rb --no-plot``, each timed (wall);
``--reuse`` keeps an output that is already there. Prints per dataset the ranges used, their median
sigma (given or fitted), the ATEs (filter, fixed-lag, smoothed) of both where the folder has ground
truth, and the RMS distance between the two smoothed trajectories (robots' positions at the same step
times), a markdown table last.
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import time
from pathlib import Path

import numpy as np


def run(cmd: list[str], out: Path, reuse: bool) -> float | None:
    """Run ``swarmcal cmd`` unless ``--reuse`` and ``out/metrics.json`` (or ``out/TOPICS.toml``) exists; wall s."""
    if reuse and ((out / "metrics.json").exists() or (out / "TOPICS.toml").exists()):
        return None
    start = time.perf_counter()
    subprocess.run([sys.executable, "-m", "swarmcal.cli", *cmd], check=True, stdout=subprocess.DEVNULL)
    return time.perf_counter() - start


def positions(est: Path) -> dict[str, np.ndarray]:
    """Each robot's TUM rows ``(K, 8)`` of ``est``."""
    return {f.stem: np.loadtxt(f, ndmin=2) for f in sorted(est.glob("Robot*.tum"))}


def rms_between(a: Path, b: Path) -> float:
    """RMS distance (m) between the positions of two estimates at their common stamps, over all robots."""
    d = []
    pa, pb = positions(a), positions(b)
    for rid in pa.keys() & pb.keys():
        ta, tb = np.round(pa[rid][:, 0], 6), np.round(pb[rid][:, 0], 6)
        _, ia, ib = np.intersect1d(ta, tb, return_indices=True)
        d.append(np.linalg.norm(pa[rid][ia, 1:3] - pb[rid][ib, 1:3], axis=1))
    return float(np.sqrt(np.mean(np.concatenate(d) ** 2)))


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("datasets", nargs="+", type=Path)
    p.add_argument("--duration", type=float, help="only the first S seconds (default: the whole log)")
    p.add_argument("--work", type=Path, required=True, help="folder for the bags and estimates")
    p.add_argument("--range-sigma", type=float, help="convert's --range-sigma, m (default: none, fitted)")
    p.add_argument("--reuse", action="store_true", help="keep the bags and estimates already in --work")
    a = p.parse_args()
    a.work.mkdir(parents=True, exist_ok=True)
    cut = [] if a.duration is None else ["--duration", f"{a.duration:g}"]
    rows = []
    for ds in a.datasets:
        n = ds.name.removeprefix("MRCLAM_Dataset")
        bag, ro, rb = a.work / f"ds{n}_range", a.work / f"est{n}_range", a.work / f"est{n}_rb"
        sigma = [] if a.range_sigma is None else ["--range-sigma", f"{a.range_sigma:g}"]
        run(["convert", "mrclam", str(ds), "--out", str(bag), "--sensors", "range", *sigma], bag, a.reuse)
        t_ro = run(["solve", str(bag), "--topics", str(bag / "TOPICS.toml"), "--out", str(ro), "--quiet", *cut], ro,
                   a.reuse)
        t_rb = run(["mrclam", str(ds), "--out", str(rb), "--quiet", "--no-plot", *cut], rb, a.reuse)
        mro, mrb = (json.loads((d / "metrics.json").read_text()) for d in (ro, rb))
        row = {"dataset": int(n), "steps": mro["stats"]["steps"], "ranges": mro["stats"]["ranges"]["used"],
               "range_sigma_m": mro["stats"]["ranges"]["sigma_m_median"],
               "wall_range_s": t_ro if t_ro is not None else mro["stats"]["wall_time_s"],
               "wall_rb_s": t_rb if t_rb is not None else mrb["stats"]["wall_time_s"],
               "rms_range_vs_rb_m": rms_between(ro, rb), "loadavg": round(os.getloadavg()[0], 1)}
        for name, m in (("range", mro), ("rb", mrb)):
            scores = m["metrics"] if isinstance(m["metrics"], dict) else {}     # "unscored" without ground truth
            for out, key in (("filter", "T_WB_ate_m"), ("lagged", "lagged_T_WB_ate_m"),
                             ("smoothed", "smoothed_T_WB_ate_m")):
                row[f"{name}_{out}_ate_m"] = scores.get(key)
        rows.append(row)
        print(json.dumps(row), flush=True)
    f = lambda v: "-" if v is None or not np.isfinite(v) else f"{v:.3f}"   # noqa: E731
    print("\n| dataset | steps | ranges | range sigma m | range-only ATE filter / fixed-lag / smoothed m | "
          "range-bearing ATE filter / fixed-lag / smoothed m | RMS range-only vs range-bearing m | wall s range-only / "
          "range-bearing |")
    print("|---|---|---|---|---|---|---|---|")
    for r in rows:
        print(f"| {r['dataset']} | {r['steps']} | {r['ranges']} | {r['range_sigma_m']:.3f} | "
              + " / ".join(f(r[f"range_{o}_ate_m"]) for o in ("filter", "lagged", "smoothed")) + " | "
              + " / ".join(f(r[f"rb_{o}_ate_m"]) for o in ("filter", "lagged", "smoothed"))
              + f" | {r['rms_range_vs_rb_m']:.3f} | {r['wall_range_s']:.0f} / {r['wall_rb_s']:.0f} |")


if __name__ == "__main__":
    main()
