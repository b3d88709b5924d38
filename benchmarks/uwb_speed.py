"""Speed on a UWB log: swarmcal's sliding-window GBP against GTSAM's fixed-lag iSAM2 on the same data.

    python benchmarks/uwb_speed.py                       # 4 robots, 120 s, ~10,000 ranges
    python benchmarks/uwb_speed.py --robots 4 --duration 120 --rate 41.7 --lag 30

The log is :func:`swarmcal.sim.planar_uwb_log`: robots driving arcs with 50 Hz odometry, one antenna
each (lever arm, range offset), ranging at ``--rate`` Hz to another robot and to one of three anchors
(``2 rate duration`` ranges at their own times, between the steps). swarmcal solves it with
:func:`swarmcal.mrclam.solve_mrclam` at the MR.CLAM defaults (1 s steps, a 30-step window, Huber),
starting at the ground truth; GTSAM's ``IncrementalFixedLagSmoother`` (``benchmarks/gtsam_fixed_lag.py``,
its range factors the exact form of swarmcal's, lag ``--lag`` s) solves the problem swarmcal prepared
(:func:`swarmcal.mrclam.prepare`) with the noise model swarmcal fitted (its fit not timed for GTSAM).
Prints one JSON line per solver: wall and CPU time (``process_time``), wall time / log duration
(the issue's ≤ 0.1x real time), the ATEs (filter, fixed-lag; swarmcal also smoothed) and the error
of the estimated lever arms and offsets; then a markdown table.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time
from pathlib import Path

import gtsam
import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))

from gtsam_fixed_lag import solve_fixed_lag  # noqa: E402

from swarmcal.evaluation import planar_errors  # noqa: E402
from swarmcal.mrclam import PlanarConfig, prepare, solve_mrclam  # noqa: E402
from swarmcal.sim import planar_uwb_log  # noqa: E402


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--robots", type=int, default=4)
    p.add_argument("--duration", type=float, default=120.0, help="log length, s (default %(default)s)")
    p.add_argument("--rate", type=float, default=41.7, help="range epochs per s, two ranges each (default %(default)s)")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--lag", type=float, default=30.0, help="GTSAM's lag, s (default %(default)s: swarmcal's window)")
    a = p.parse_args()
    log, lever, offset = planar_uwb_log(a.robots, a.duration, a.rate, seed=a.seed)
    config = PlanarConfig(start="groundtruth")
    rows = []

    wall, cpu = time.perf_counter(), time.process_time()
    result = solve_mrclam(log, config)
    wall, cpu = time.perf_counter() - wall, time.process_time() - cpu
    m = result.metrics
    rows.append({"solver": "swarmcal (solve_mrclam)", "ranges": len(log.ranges.t), "steps": result.stats["steps"],
                 "wall_s": wall, "cpu_s": cpu, "filter_ate_m": m["T_WB_ate_m"], "lagged_ate_m": m["lagged_T_WB_ate_m"],
                 "smoothed_ate_m": m["smoothed_T_WB_ate_m"], "tags": result.tags})

    problem = prepare(log, config)
    params = gtsam.ISAM2Params()
    params.setRelinearizeThreshold(0.1)
    params.relinearizeSkip = 10
    res = solve_fixed_lag(problem, result.noise, a.lag, params)
    gt = problem.groundtruth
    rows.append({"solver": f"GTSAM IncrementalFixedLagSmoother (lag {a.lag:g} s)", "ranges": len(log.ranges.t),
                 "steps": res["filter"].shape[1], "wall_s": res["wall_s"], "cpu_s": res["cpu_s"],
                 "filter_ate_m": planar_errors(res["filter"], gt)["T_WB_ate_m"],
                 "lagged_ate_m": planar_errors(res["lagged"], gt)["T_WB_ate_m"], "smoothed_ate_m": None,
                 "tags": res["tags"]})
    for r in rows:
        tags = np.asarray(r.pop("tags"))
        r["lever_error_m"] = float(np.linalg.norm(tags[:, :2] - lever, axis=1).mean())
        r["offset_error_m"] = float(np.abs(tags[:, 2] - offset).mean())
        r["real_time_fraction"] = r["wall_s"] / a.duration
        r["loadavg"] = [round(x, 2) for x in os.getloadavg()]
        print(json.dumps({k: round(v, 4) if isinstance(v, float) else v for k, v in r.items()}))
    print(f"\n{a.robots} robots, {a.duration:g} s, {len(log.ranges.t)} ranges\n")
    print("| solver | wall s | CPU s | wall / log | ATE filter m | fixed-lag m | smoothed m | lever err m | "
          "offset err m |")
    print("|---|---|---|---|---|---|---|---|---|")
    for r in rows:
        sm = "-" if r["smoothed_ate_m"] is None else f"{r['smoothed_ate_m']:.4f}"
        print(f"| {r['solver']} | {r['wall_s']:.1f} | {r['cpu_s']:.1f} | {r['real_time_fraction']:.3f} | "
              f"{r['filter_ate_m']:.4f} | {r['lagged_ate_m']:.4f} | {sm} | {r['lever_error_m']:.3f} | "
              f"{r['offset_error_m']:.3f} |")


if __name__ == "__main__":
    main()
