"""Each sensor of the catalogue on simulated data: distributed GBP against the centralised LM and the
factory guess, averaged over seeds (the table of docs/sensors.md).

    python benchmarks/sensors.py --robots 16 --steps 50 --seeds 10 [--sensors range,bearing] [--dim 2] [--out FILE.json]

For every sensor alone (with the paper's defaults and, for UWB, 5% NLOS ranges), prints the mean over
the seeds of every error of :func:`swarmcal.evaluation.evaluate` for the initial guess, GBP and LM,
the worst seed's GBP / LM ratio per error, and the wall time of each solver. ``--dim 2``: the team in
the plane (SE(2), :class:`~swarmcal.sim.SimConfig`'s ``dim``).
"""

from __future__ import annotations

import argparse
import json
import time

import numpy as np

from swarmcal import sensors
from swarmcal.baselines import solve_with
from swarmcal.evaluation import evaluate
from swarmcal.sim import SimConfig, simulate
from swarmcal.team import SolverConfig, solve


def run(sensor: str, robots: int, steps: int, seed: int, dim: int = 3) -> dict:
    ds = simulate(SimConfig(robots=robots, steps=steps, seed=seed, sensors=(sensor,), dim=dim))
    start = time.perf_counter()
    gbp = solve(ds, SolverConfig()).estimate
    gbp_s = time.perf_counter() - start
    start = time.perf_counter()
    lm = solve_with(ds, "lm", SolverConfig()).estimate
    lm_s = time.perf_counter() - start
    return {"initial": evaluate(ds.initial_guess(), ds.groundtruth), "gbp": evaluate(gbp, ds.groundtruth),
            "lm": evaluate(lm, ds.groundtruth), "gbp_s": gbp_s, "lm_s": lm_s}


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--robots", type=int, default=16)
    p.add_argument("--steps", type=int, default=50)
    p.add_argument("--seeds", type=int, default=10)
    p.add_argument("--sensors", default=",".join(sensors.names()))
    p.add_argument("--dim", type=int, choices=(2, 3), default=3, help="3 (the paper's) or 2 (the plane)")
    p.add_argument("--out", help="also write every run as JSON")
    a = p.parse_args()
    runs = {}
    for name in a.sensors.split(","):
        rows = [run(name, a.robots, a.steps, seed, a.dim) for seed in range(a.seeds)]
        runs[name] = rows
        keys = list(rows[0]["lm"])
        print(f"\n{name}: {a.dim}D, N={a.robots}, {a.steps} steps, {a.seeds} seeds "
              f"(GBP {np.mean([r['gbp_s'] for r in rows]):.1f} s, LM {np.mean([r['lm_s'] for r in rows]):.1f} s a run)")
        print(f"{'error':20} {'initial':>9} {'GBP':>9} {'LM':>9} {'GBP/LM mean':>12} {'worst seed':>11}")
        for k in keys:
            mean = {s: np.mean([r[s][k] for r in rows]) for s in ("initial", "gbp", "lm")}
            worst = max(r["gbp"][k] / r["lm"][k] for r in rows)
            print(f"{k:20} {mean['initial']:9.4f} {mean['gbp']:9.4f} {mean['lm']:9.4f} "
                  f"{mean['gbp'] / mean['lm']:12.3f} {worst:11.3f}")
    if a.out:
        with open(a.out, "w") as f:
            json.dump(runs, f, indent=1)


if __name__ == "__main__":
    main()
