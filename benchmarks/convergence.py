"""How far the distributed solve is from the centralised LM's, and what it takes to get there.

    python benchmarks/convergence.py --robots 16 --seeds 0-9
    python benchmarks/convergence.py --robots 16 --seeds 100-109      # seeds never tuned on

Per seed (the paper's simulator, 50 motions): the centralised Levenberg-Marquardt solution of the
same measurements (same robust kernel), then

* ``protocol``: the paper's protocol alone (30 iterations after each step, ``final_iters=0``),
  continued in blocks of ``--block`` iterations up to ``--extra`` more: after each block the RMS
  distance of the positions to LM's and every error's ratio to LM's; ``to_1pct`` is the number of
  extra iterations after which every error stays within 1% of LM's (and the inter-robot messages
  sent by then);
* ``default``: ``swarmcal solve``'s defaults (the protocol, then :func:`swarmcal.team.solve.converge`),
  its ratios, distance to LM, iterations and CPU time.

Prints one JSON line per seed, then one with the means and the worst ratios over the seeds.
"""

from __future__ import annotations

import argparse
import json
import time
from dataclasses import replace

import numpy as np

from swarmcal.baselines import solve_with
from swarmcal.evaluation import evaluate
from swarmcal.lie import SE3
from swarmcal.sim import SimConfig, simulate
from swarmcal.team import SolverConfig, Team
from swarmcal.team.solve import run

ERRORS = ("T_WB_ate_m", "T_WB_are_deg", "T_BS_ate_m", "T_BS_are_deg", "t_BM_ate_m")


def seeds(text: str) -> list[int]:
    """``"0-9"`` or ``"1,5,7"``."""
    if "-" in text:
        a, b = text.split("-")
        return list(range(int(a), int(b) + 1))
    return [int(s) for s in text.split(",")]


def compare(est, lm, lm_err: dict, gt) -> dict:
    """Error ratios to LM's and the RMS distance of the positions to LM's (m)."""
    err = evaluate(est, gt)
    d = SE3.translation(est.poses) - SE3.translation(lm.poses)
    return {"distance_to_lm_m": float(np.sqrt(np.mean(np.sum(d * d, axis=-1)))),
            **{k: err[k] / lm_err[k] for k in ERRORS}}


def one_seed(robots: int, steps: int, seed: int, extra: int, block: int) -> dict:
    ds = simulate(SimConfig(robots=robots, steps=steps, seed=seed))
    config = SolverConfig(seed=seed)
    lm = solve_with(ds, "lm", config).estimate
    lm_err = evaluate(lm, ds.groundtruth)

    protocol = replace(config, final_iters=0)
    team = Team(ds, protocol)
    t0 = time.process_time()
    run(team, ds.steps + 1, protocol)
    cpu = time.process_time() - t0
    base = team.graph.iterations
    curve, to_1pct = [], None
    for b in range(extra // block + 1):
        if b:
            team.iterate(block)
        row = compare(team.estimate(with_sigma=False), lm, lm_err, ds.groundtruth)
        curve.append(dict(extra=b * block, messages=team.comm.sent, **row))
        within = all(abs(row[k] - 1.0) <= 0.01 for k in ERRORS)
        to_1pct = (to_1pct or curve[-1]) if within else None
    t0 = time.process_time()
    team = Team(ds, config)
    res = run(team, ds.steps + 1, config)
    default = dict(iterations=int(team.graph.iterations), final_iterations=int(team.graph.iterations) - base,
                   messages=team.comm.sent, cpu_s=time.process_time() - t0,
                   **compare(team.estimate_of(res, config.output), lm, lm_err, ds.groundtruth))
    return {"robots": robots, "seed": seed, "lm": {k: lm_err[k] for k in ERRORS},
            "protocol": dict(iterations=base, cpu_s=cpu, **curve[0]),
            "to_1pct": None if to_1pct is None else {"extra_iterations": to_1pct["extra"],
                                                     "messages": to_1pct["messages"]},
            "curve": curve, "default": default}


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--robots", type=int, default=16)
    p.add_argument("--steps", type=int, default=50)
    p.add_argument("--seeds", type=seeds, default=seeds("0-9"))
    p.add_argument("--extra", type=int, default=3000, help="protocol continued by at most this many iterations")
    p.add_argument("--block", type=int, default=100)
    a = p.parse_args()
    runs = []
    for s in a.seeds:
        runs.append(one_seed(a.robots, a.steps, s, a.extra, a.block))
        print(json.dumps(runs[-1]), flush=True)
    summary = {"robots": a.robots, "seeds": a.seeds}
    for name in ("protocol", "default"):
        summary[name] = {k: {"mean": float(np.mean([r[name][k] for r in runs])),
                             "worst": float(np.max([r[name][k] for r in runs]))}
                         for k in ERRORS + ("distance_to_lm_m", "iterations", "cpu_s")}
    # the 10-seed means the paper reports, as ratios of means
    for name in ("protocol", "default"):
        summary[name + "_ratio_of_means"] = {
            k: float(np.mean([r[name][k] * r["lm"][k] for r in runs]) / np.mean([r["lm"][k] for r in runs]))
            for k in ERRORS}
    reached = [r["to_1pct"]["extra_iterations"] for r in runs if r["to_1pct"]]
    summary["to_1pct_extra_iterations"] = {"median": float(np.median(reached)) if reached else None,
                                           "worst": max(reached) if reached else None,
                                           "not_reached": len(runs) - len(reached)}
    print(json.dumps(summary))


if __name__ == "__main__":
    main()
