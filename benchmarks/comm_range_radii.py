"""The comm-range experiment (paper Fig. 6 right) at chosen radii only.

    python benchmarks/comm_range_radii.py --robots 64 --seeds 10 --radii 10,20,inf --jobs 2 \\
        --out docs/results/comm_range_n64

The settings and runs of ``swarmcal experiment comm-range`` (:func:`swarmcal.experiments.comm_range`:
the paper's protocol, DCS, one run per radius and seed), for the radii given: CSVs (runs and means)
and the plot into ``--out``, and the table, with the fraction of robot pairs and of inter-robot
measurements within each radius. ``--merge RUNS.csv`` adds the runs of an earlier invocation at other
radii (the runs are deterministic per seed), so a grid can be run in parts:

    python benchmarks/comm_range_radii.py --robots 64 --seeds 10 --radii 0,4,6,8 \\
        --merge docs/results/comm_range_n64/comm_range_runs.csv --out docs/results/comm_range_n64
"""

from __future__ import annotations

import argparse
import csv
import math
from pathlib import Path

from swarmcal.experiments import (METRICS, Options, _final_settings, _final_task, _grid, _mean_by, _plot_final,
                                  _print_table, _write_csv)


def read_runs(path: Path) -> list[dict]:
    """The rows of a runs CSV this script wrote (``seed`` whole, the rest numbers); exits with the file, the
    row and what was expected where it is not one."""
    try:
        with open(path, newline="") as f:
            rows = list(csv.DictReader(f))
    except OSError as exc:
        raise SystemExit(f"{path}: cannot read it ({exc.strerror})")
    out = []
    for line, r in enumerate(rows, start=2):
        try:
            if "radius" not in r or "seed" not in r:
                raise ValueError("no radius or seed column")
            out.append({k: int(v) if k == "seed" else float(v) for k, v in r.items()})
        except (TypeError, ValueError) as exc:
            raise SystemExit(f"{path}, line {line}: expected the numbers of a comm-range run ({exc})")
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--robots", type=int, default=64)
    ap.add_argument("--seeds", type=int, default=10)
    ap.add_argument("--radii", default="10,20,inf", help="comma-separated radii in metres (inf: unlimited)")
    ap.add_argument("--jobs", type=int, default=1)
    ap.add_argument("--out", type=Path, required=True)
    ap.add_argument("--merge", type=Path, help="runs CSV of an earlier invocation (other radii) to add")
    a = ap.parse_args()
    radii = [math.inf if r.strip() == "inf" else float(r) for r in a.radii.split(",")]
    a.out.mkdir(parents=True, exist_ok=True)
    opts = Options(out=a.out, seeds=a.seeds, jobs=a.jobs, robots=a.robots)
    earlier = read_runs(a.merge) if a.merge else None
    rows = _grid(_final_task, _final_settings(opts, [dict(radius=r) for r in radii]), opts, "comm-range")
    if earlier is not None:
        rows = sorted([r for r in earlier if r["radius"] not in radii] + rows, key=lambda r: (r["radius"], r["seed"]))
    _write_csv(a.out / "comm_range_runs.csv", rows)
    mean = _mean_by(rows, ("radius",))
    _write_csv(a.out / "comm_range.csv", mean)
    _plot_final(mean, "radius", None, a.out / "comm_range.png", "communication radius [m]")
    _print_table(mean, ("radius",), METRICS + ("pairs_in_range", "measurements_in_range"))


if __name__ == "__main__":
    main()
