"""CPU time of one MR.CLAM window step by part: the marginalisation of the leaving step, adding the new one,
the GBP iterations, and the local covariances the solve used to record per step.

    python benchmarks/mrclam_step_parts.py /work/shared/data/mrclam/MRCLAM_Dataset6
    PYTHONPATH=/tmp/before/src python benchmarks/mrclam_step_parts.py DIR     # another source tree

Builds ``swarmcal mrclam``'s team (defaults, the paper's noise model) through the first ``--start``
steps, then steps on through ``--steps`` more as the solve does (the oldest step leaves, the new one
enters, ``iters_per_step`` iterations and then to convergence), timing each part with
``time.process_time``, and at each step the local marginals of the two steps a windowed solve
recorded (the newest and the oldest). Prints the mean CPU ms per step of each part, the mean per
GBP iteration, and one JSON line.
"""

from __future__ import annotations

import argparse
import json
import time
from dataclasses import replace

from swarmcal import marginals
from swarmcal.mrclam.config import PlanarConfig
from swarmcal.mrclam.noise import NoiseModel
from swarmcal.mrclam.problem import prepare
from swarmcal.mrclam.reader import read_mrclam
from swarmcal.mrclam.team import PlanarTeam


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("data", help="a MRCLAM_DatasetN folder")
    ap.add_argument("--start", type=int, default=300, help="steps added before timing (default 300)")
    ap.add_argument("--steps", type=int, default=100, help="steps timed (default 100)")
    a = ap.parse_args()
    config = PlanarConfig()
    problem = prepare(read_mrclam(a.data), config)
    team = PlanarTeam(problem, replace(config, covariance="beliefs"), NoiseModel.paper(len(problem.robots),
                                                                                         config.subsample))
    W = config.window
    cpu = {"marginalise_ms": 0.0, "add_step_ms": 0.0, "iterations_ms": 0.0, "local_covariances_ms": 0.0}
    iterations = 0
    for k in range(a.start + a.steps):
        timed = k >= a.start
        t0 = time.process_time()
        if k >= W:
            team.marginalise_step(k - W)
        t1 = time.process_time()
        team.add_step(k)
        t2 = time.process_time()
        n = team.iterate(config.iters_per_step, config.max_iters_per_step, config.converge_tol)
        t3 = time.process_time()
        if timed:
            rows = {"T_WB": team.wb[team.mine][:, [team.oldest, team.steps_added - 1]].ravel()}
            marginals.local_marginals(team.graph, ["T_WB"], rows=rows)
            t4 = time.process_time()
            cpu["marginalise_ms"] += t1 - t0
            cpu["add_step_ms"] += t2 - t1
            cpu["iterations_ms"] += t3 - t2
            cpu["local_covariances_ms"] += t4 - t3
            iterations += n
    out = {name: round(1e3 * v / a.steps, 3) for name, v in cpu.items()}
    out["iterations_per_step"] = round(iterations / a.steps, 2)
    out["iteration_ms"] = round(1e3 * cpu["iterations_ms"] / max(iterations, 1), 4)
    for name, v in out.items():
        print(f"{name:>22}: {v}")
    print(json.dumps({"start": a.start, "steps": a.steps} | out))


if __name__ == "__main__":
    main()
