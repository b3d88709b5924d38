"""Time one full synchronous GBP iteration on a graph the size of the paper's problem.

    python benchmarks/engine.py --robots 64 --steps 50

Builds the whole team graph of a simulated dataset (every step added), runs warm-up
iterations, then times ``--iterations`` iterations. Prints a breakdown by factor batch
and store, then one JSON line with ``iteration_ms``, ``factors``, ``variables``,
``factor_updates_per_s`` and ``peak_rss_mb``. ``--parts`` also times the parts of an
iteration (linearisation, message kernels, moves, ...; the minimum over ``--iterations``
more iterations of each).
"""

from __future__ import annotations

import argparse
import contextlib
import json
import resource
import time
from collections import defaultdict

from swarmcal.gbp import compiled as kernels
from swarmcal.gbp import FactorBatch, FactorGraph
from swarmcal.team import SolverConfig, Team
from swarmcal.sim import SimConfig, simulate


def profile_iteration(graph: FactorGraph, mask) -> dict[str, float]:
    """Seconds spent per batch / store in one iteration (same work as ``graph.iterate``)."""
    t: dict[str, float] = defaultdict(float)
    for b in graph.batches.values():
        if b.n and not b.remote:
            s = time.perf_counter()
            graph._factor_update(b, mask)
            t[f"factor {b.name} ({b.n})"] += time.perf_counter() - s
    for st in graph.stores.values():
        if st.n:
            s = time.perf_counter()
            graph._variable_update(st)
            t[f"variable {st.name} ({st.n})"] += time.perf_counter() - s
    for b in graph.batches.values():
        if b.n:
            s = time.perf_counter()
            graph._send_v2f(b, mask)
            t[f"v2f {b.name}"] += time.perf_counter() - s
    return t


#: the parts of an iteration timed by ``--parts``: label -> (owner, attribute) of the functions, as named
#: (both backends: the compiled iteration calls the kernels of one batch or store pass at a time)
PARTS = {
    "factor updates": [(FactorGraph, "_factor_update"), (FactorGraph, "_compiled_chunk")],
    "  linearisation": [(FactorBatch, "_linearise_into")],   # and each batch's compiled linearisation
    "  weights, regulariser, moves and messages (compiled)": [(kernels, "factor_update")],
    "variable updates": [(FactorGraph, "_variable_update"), (kernels, "store_update")],
    "variable-to-factor messages": [(FactorGraph, "_send_v2f"), (kernels, "outgoing_all")],
}
REST = "  rest (dropout draws; the numpy backend's weights, moves and messages)"


@contextlib.contextmanager
def timing_parts(spent: dict[str, float], graph: FactorGraph):
    """Wrap the functions of ``PARTS`` (those that exist) and the compiled linearisation of every batch of
    ``graph`` so that calls add their wall time to ``spent[label]`` (a part's calls from within another
    function of the same part count once)."""
    targets = [(name, owner, attr) for name, pairs in PARTS.items() for owner, attr in pairs if hasattr(owner, attr)]
    targets += [("  linearisation", b, "compiled_linearisation") for b in graph.batches.values()
                if b.compiled_linearisation is not None]
    originals = [(owner, attr, getattr(owner, attr)) for _, owner, attr in targets]
    active: dict[str, int] = defaultdict(int)

    def timed(name, f):
        def wrapper(*args, **kwargs):
            active[name] += 1
            s = time.perf_counter()
            try:
                return f(*args, **kwargs)
            finally:
                active[name] -= 1
                if not active[name]:
                    spent[name] += time.perf_counter() - s
        return wrapper

    for (name, owner, attr), (_, _, f) in zip(targets, originals):
        setattr(owner, attr, timed(name, f))
    try:
        yield
    finally:
        for owner, attr, f in originals:
            setattr(owner, attr, f)


def part_times(team: Team, iterations: int) -> dict[str, float]:
    """Minimum seconds per iteration of the whole and of each part of ``PARTS`` over ``iterations``, with
    the rest of the factor updates (``REST``) after their timed parts."""
    best: dict[str, float] = defaultdict(lambda: float("inf"))
    for _ in range(iterations):
        spent: dict[str, float] = defaultdict(float)
        with timing_parts(spent, team.graph):
            s = time.perf_counter()
            team.iterate(1)
            spent["iteration"] = time.perf_counter() - s
        for name in ("iteration", *PARTS):
            best[name] = min(best[name], spent[name])
    names = list(best)
    best[REST] = best["factor updates"] - sum(best[n] for n in names[names.index("factor updates") + 1:
                                                                        names.index("variable updates")])
    names.insert(names.index("variable updates"), REST)
    return {name: best[name] for name in names}


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--robots", type=int, default=64)
    p.add_argument("--steps", type=int, default=50)
    p.add_argument("--iterations", type=int, default=10)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--backend", choices=["auto", "numba", "numpy"], default="auto",
                   help="GBP backend (auto: numba when installed)")
    p.add_argument("--threads", type=int, default=0,
                   help="threads of the iteration (0: as the engine, one per core); --parts times a serial one")
    p.add_argument("--parts", action="store_true", help="also time the parts of an iteration (on one thread)")
    a = p.parse_args()

    t0 = time.perf_counter()
    ds = simulate(SimConfig(robots=a.robots, steps=a.steps, seed=a.seed))
    team = Team(ds, SolverConfig(backend=a.backend, threads=a.threads))
    for t in range(ds.steps + 1):
        team.add_step(t)
    build_s = time.perf_counter() - t0
    g = team.graph
    team.iterate(3)  # warm-up: caches, first-iteration special cases
    start = time.perf_counter()
    team.iterate(a.iterations)
    per_iter = (time.perf_counter() - start) / a.iterations
    workers = g._plan().workers if g.compiled else None
    breakdown = profile_iteration(g, team.comm)
    n_factors = sum(b.n for b in g.batches.values())
    n_vars = sum(s.n for s in g.stores.values())
    for name, sec in sorted(breakdown.items(), key=lambda kv: -kv[1]):
        print(f"{name:40s} {1e3 * sec:8.2f} ms")
    print(f"build {build_s:.2f} s; {n_factors} factors, {n_vars} variables")
    if a.parts:  # the parts of a serial iteration: on threads they overlap
        team.graph.threads = 1
        team.graph._compiled_plan = None
        for name, sec in part_times(team, a.iterations).items():
            print(f"part {name:62s} {1e3 * sec:8.2f} ms")
    peak = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0
    print(json.dumps({
        "robots": a.robots, "steps": a.steps, "backend": "numba" if g.compiled else "numpy",
        "threads": 1 if workers is None else workers.threads,
        "iteration_ms": round(1e3 * per_iter, 3),
        "factors": n_factors, "variables": n_vars,
        "factor_updates_per_s": round(n_factors / per_iter),
        "peak_rss_mb": round(peak, 1),
    }))


if __name__ == "__main__":
    main()
