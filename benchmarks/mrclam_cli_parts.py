"""Where the CPU time of the whole ``swarmcal mrclam DIR --out EST`` goes, by function, without a profiler.

    python benchmarks/mrclam_cli_parts.py /work/shared/data/mrclam/MRCLAM_Dataset6 /tmp/est [MORE ARGS]

Wraps the functions that make up a run with ``time.process_time`` timers (inclusive, the outermost call
of each counted once; each is called through its module, so the wrapper is what runs) and runs the
command in this process; prints the total CPU time and each part's
seconds and calls. cProfile inflates Python code about 3x and compiled code hardly; these timers cost
next to nothing.
"""

from __future__ import annotations

import collections
import functools
import importlib
import sys
import time

START = time.process_time()
SECONDS: dict[str, float] = collections.defaultdict(float)
CALLS: collections.Counter = collections.Counter()
DEPTH: collections.Counter = collections.Counter()

#: (module, attribute path, label) of the timed functions
PARTS = [("swarmcal.gbp", "FactorGraph.iterate", "GBP iterations"),
         ("swarmcal.gbp", "FactorGraph._plan", "- the plan (rebuilt after a change of structure)"),
         ("swarmcal.team.graph", "TeamGraph.largest_move", "- convergence checks"),
         ("swarmcal.gbp", "FactorGraph.marginalise", "marginalisation of the leaving steps"),
         ("swarmcal.gbp", "_Elimination.add_factors", "- the leaving factors into the joints"),
         ("swarmcal.team.solve", "Recorder._record", "per-step records (covariances)"),
         ("swarmcal.marginals", "local_marginals", "local marginals"),
         ("swarmcal.mrclam.team", "PlanarTeam.add_step", "adding steps"),
         ("swarmcal.mrclam.solve", "noise_model", "noise fit (its pilot solve)"),
         ("swarmcal.mrclam.solve", "solve_problem", "solves (the pilot's and the main one)"),
         ("swarmcal.team.solve", "Recorder.result", "results (smoothing, final covariances)"),
         ("swarmcal.mrclam.reader", "read_mrclam", "reading the log"),
         ("swarmcal.mrclam.output", "write_mrclam_estimate", "writing the estimate")]


def timed(label: str, f):
    @functools.wraps(f)
    def wrapper(*args, **kwargs):
        if DEPTH[label]:
            return f(*args, **kwargs)
        DEPTH[label] += 1
        t0 = time.process_time()
        try:
            return f(*args, **kwargs)
        finally:
            SECONDS[label] += time.process_time() - t0
            CALLS[label] += 1
            DEPTH[label] -= 1
    return wrapper


def main() -> None:
    if len(sys.argv) < 3:
        raise SystemExit(__doc__)
    for module, path, label in PARTS:
        owner = importlib.import_module(module)
        *outer, name = path.split(".")
        for part in outer:
            owner = getattr(owner, part)
        setattr(owner, name, timed(label, getattr(owner, name)))
    from swarmcal.cli import main as cli

    try:
        cli(["mrclam", sys.argv[1], "--out", sys.argv[2], "--quiet", *sys.argv[3:]])
    except SystemExit:
        pass
    print(f"total CPU {time.process_time() - START:.2f} s")
    for _, _, label in PARTS:
        print(f"  {label:50s} {SECONDS[label]:7.2f} s {CALLS[label]:7d} calls")


if __name__ == "__main__":
    main()
