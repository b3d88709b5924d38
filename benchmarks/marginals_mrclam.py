"""CPU cost of the local marginal covariances on a MR.CLAM window, per call.

    python benchmarks/marginals_mrclam.py /work/shared/data/mrclam/MRCLAM_Dataset6 --step 300

Builds ``swarmcal mrclam``'s team (defaults, the paper's noise model: the covariances' cost does not
depend on the sigmas) through the first ``--step`` steps, then times, in CPU milliseconds per call
(mean of ``--repeats``): the stacked local information matrices (``local_system``), the local
marginals of every ``T_WB`` in the window, those of the two steps a windowed solve records per step
(the newest and the oldest: what :class:`swarmcal.team.Recorder` asks for, where the code has
``rows``), and one GBP iteration for scale. Last line: one JSON object with the figures.
"""

from __future__ import annotations

import argparse
import inspect
import json
import time
from dataclasses import replace

import numpy as np

from swarmcal import marginals
from swarmcal.mrclam.config import PlanarConfig
from swarmcal.mrclam.noise import NoiseModel
from swarmcal.mrclam.problem import prepare
from swarmcal.mrclam.reader import read_mrclam
from swarmcal.mrclam.team import PlanarTeam


def cpu_ms(call, repeats: int) -> float:
    """Mean CPU time of ``call()`` in ms."""
    start = time.process_time()
    for _ in range(repeats):
        call()
    return 1e3 * (time.process_time() - start) / repeats


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("data", help="a MRCLAM_DatasetN folder")
    ap.add_argument("--step", type=int, default=300, help="steps added before timing (default 300)")
    ap.add_argument("--repeats", type=int, default=40)
    a = ap.parse_args()
    config = PlanarConfig()
    problem = prepare(read_mrclam(a.data), config)
    team = PlanarTeam(problem, replace(config, covariance="beliefs"), NoiseModel.paper(len(problem.robots),
                                                                                         config.subsample))
    for k in range(a.step):
        if config.window is not None and k >= config.window:
            team.marginalise_step(k - config.window)
        team.add_step(k)
        team.iterate(config.iters_per_step, config.max_iters_per_step, config.converge_tol)
    g = team.graph
    out = {"step": a.step, "window": config.window, "columns": int(marginals.local_system(g)[1].shape[0]),
           "local_system_ms": cpu_ms(lambda: marginals.local_system(g), a.repeats),
           "window_ms": cpu_ms(lambda: marginals.local_marginals(g, ["T_WB"]), a.repeats)}
    if "rows" in inspect.signature(marginals.local_marginals).parameters:
        rows = {"T_WB": team.wb[team.mine][:, [team.oldest, team.steps_added - 1]].ravel()}
        out["recorded_steps_ms"] = cpu_ms(lambda: marginals.local_marginals(g, ["T_WB"], rows=rows), a.repeats)
    out["iteration_ms"] = cpu_ms(lambda: team.iterate(1), a.repeats)
    for k, v in out.items():
        print(f"{k:>20}: {v:.3f}" if isinstance(v, float) else f"{k:>20}: {v}")
    print(json.dumps({k: round(v, 4) if isinstance(v, float) else v for k, v in out.items()}))


if __name__ == "__main__":
    main()
