"""Where `swarmcal mrclam` spends its time, and the noise fit's pilot schedule against the converged one.

    python benchmarks/engine_mrclam.py /work/shared/data/mrclam/MRCLAM_Dataset6
    python benchmarks/engine_mrclam.py DIR --profile /tmp/m6.prof

Solves the whole log with the defaults of ``swarmcal mrclam`` twice, back to back in one process:
with the noise fit's pilot iterated to convergence at every step (``converged``: the schedule
before :data:`swarmcal.mrclam.solve.PILOT_MAX_ITERS_PER_STEP`) and on the fixed schedule
(``fixed``, the default). Prints per run the wall time, the pilot's and the solve's share, the
iterations, the fitted sigmas and the ATE (filter, fixed-lag, smoothed), then one JSON line per
run; CPU times (of this process) are inflated less than wall times on a loaded machine.
``--profile`` runs the second solve under cProfile (CPU time) and prints the time by part (the
GBP iterations and their compiled kernels, marginalisation, adding factors, the pilot).
``--pilot-iters N ...`` adds a fixed-pilot run per ``N``, its ``iters_per_step`` set to ``N``
(:data:`swarmcal.mrclam.solve.PILOT_ITERS_PER_STEP`).
"""

from __future__ import annotations

import argparse
import cProfile
import json
import pstats
import time

import numpy as np

from swarmcal.mrclam import solve as mrclam_solve
from swarmcal.mrclam.config import PlanarConfig
from swarmcal.mrclam.reader import read_mrclam

#: parts of the profile: label -> (file suffix, function name); cumulative seconds
PARTS = {
    "noise fit (pilot solve)": ("mrclam/solve.py", "noise_model"),
    "GBP iterations (FactorGraph.iterate)": ("swarmcal/gbp/graph.py", "iterate"),
    "  kernels: weights, moves, factor messages": ("swarmcal/gbp/compiled.py", "factor_update"),
    "  kernels: variable updates": ("swarmcal/gbp/compiled.py", "store_update"),
    "  kernels: variable-to-factor messages": ("swarmcal/gbp/compiled.py", "outgoing_all"),
    "  network masks (CommunicationModel)": ("team/comm.py", "__call__"),
    "convergence checks and iterations (TeamGraph.iterate)": ("team/graph.py", "iterate"),
    "marginalisation (FactorGraph.marginalise)": ("swarmcal/gbp/graph.py", "marginalise"),
    "adding factors and variables (FactorBatch.add, VariableStore.add)": ("swarmcal/gbp/storage.py", "add"),
}


def profile_parts(prof: cProfile.Profile) -> dict[str, float]:
    """Cumulative seconds of :data:`PARTS` and of the linearisation kernels in a profile."""
    stats = pstats.Stats(prof).stats
    out = {name: 0.0 for name in PARTS}
    out["  kernels: linearisation"] = 0.0
    out["total"] = sum(s[2] for s in stats.values())  # total internal time
    for (path, _, func), (_, _, _, cum, _) in stats.items():
        for name, (suffix, f) in PARTS.items():
            if path.endswith(suffix) and func == f:
                out[name] += cum
        if "swarmcal/factors/" in path and (func.startswith("linearise_") or func == "kernel"):
            out["  kernels: linearisation"] += cum
    return out


def run(log, pilot: int | None, profile: bool, pilot_iters: int | None = None) -> tuple[dict, dict | None]:
    mrclam_solve.PILOT_MAX_ITERS_PER_STEP = pilot
    mrclam_solve.PILOT_ITERS_PER_STEP = pilot_iters
    fit_cpu = []
    noise_model = mrclam_solve.noise_model

    def timed_noise_model(*args, **kwargs):  # the pilot's CPU time
        c = time.process_time()
        try:
            return noise_model(*args, **kwargs)
        finally:
            fit_cpu.append(time.process_time() - c)

    prof = cProfile.Profile(time.process_time) if profile else None  # CPU time: less inflated by load
    mrclam_solve.noise_model = timed_noise_model
    start, cpu = time.perf_counter(), time.process_time()
    if prof:
        prof.enable()
    try:
        res = mrclam_solve.solve_mrclam(log, PlanarConfig())
    finally:
        if prof:
            prof.disable()
        mrclam_solve.noise_model = noise_model
    wall, cpu = time.perf_counter() - start, time.process_time() - cpu
    m, st = res.metrics, res.stats
    sig = np.asarray(res.noise.range_bearing)
    name = "converged" if pilot is None else "fixed" if pilot_iters is None else f"fixed-{pilot_iters}"
    return {"pilot": name, "wall_s": round(wall, 1),
            "fit_s": round(st["fit_time_s"], 1), "solve_s": round(wall - st["fit_time_s"], 1),
            "cpu_s": round(cpu, 1), "fit_cpu_s": round(sum(fit_cpu), 1), "solve_cpu_s": round(cpu - sum(fit_cpu), 1),
            "iterations": st["iterations"], "range_sigma_m": np.round(sig[:, 0], 4).tolist(),
            "bearing_sigma_deg": np.round(np.degrees(sig[:, 1]), 3).tolist(),
            "T_WB_ate_m": round(m["T_WB_ate_m"], 4), "lagged_T_WB_ate_m": round(m["lagged_T_WB_ate_m"], 4),
            "smoothed_T_WB_ate_m": round(m["smoothed_T_WB_ate_m"], 4) if "smoothed_T_WB_ate_m" in m else None}, \
        profile_parts(prof) if prof else None


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("directory", help="a MRCLAM_DatasetN folder")
    p.add_argument("--profile", action="store_true", help="profile the second (fixed-pilot) run")
    p.add_argument("--only-fixed", action="store_true", help="run the fixed pilot only")
    p.add_argument("--pilot-iters", type=int, nargs="+", default=[], metavar="N",
                   help="also fixed-pilot runs with these iterations per pilot step")
    a = p.parse_args()
    log = read_mrclam(a.directory, allow_missing_robots=True)
    rows = []
    runs = [(pilot, None) for pilot in ((0,) if a.only_fixed else (None, 0))] + [(0, n) for n in a.pilot_iters]
    for pilot, pilot_iters in runs:
        row, parts = run(log, pilot, a.profile and pilot == 0 and pilot_iters is None, pilot_iters)
        rows.append(row)
        print(f"{row['pilot']:9s} pilot: {row['wall_s']:7.1f} s wall, {row['cpu_s']:.1f} s CPU "
              f"({row['fit_cpu_s']:.1f} s fit + {row['solve_cpu_s']:.1f} s solve), {row['iterations']} iterations, "
              f"ATE filter {row['T_WB_ate_m']:.4f} m, fixed-lag {row['lagged_T_WB_ate_m']:.4f} m, "
              f"smoothed {row['smoothed_T_WB_ate_m']} m", flush=True)
        if parts:
            for name, sec in parts.items():
                print(f"  profile {name:45s} {sec:8.1f} s")
    for row in rows:
        print(json.dumps(row))


if __name__ == "__main__":
    main()
