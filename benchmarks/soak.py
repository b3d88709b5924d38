"""Soak: a team of robot processes over Zenoh on loopback for a long log, memory and backlog over time.

    python benchmarks/soak.py --robots 16 --steps 2000 --iters-per-step 1 --window 30 --output lagged --out soak

Every robot runs the progress-driven replay (as fast as its iterations allow: the fastest
rate this machine allows), saves its state every ``--state-every`` steps and samples, once a
second, its resident set size, the length of its receive queue (payloads waiting when it
polled) and its step. The default output, lagged, keeps nothing per step beyond the
recorded outputs, which are allocated for the whole log at the start; ``--output smoothed``
also keeps each eliminated step's conditional (the memory grows by design). Writes
``OUT/soak.png`` (RSS and receive queue against time, one line per robot) and
``OUT/soak.json``; the last line printed is that JSON: RSS at the start and the end
(median over robots of the first sample after step 50 and of the last; the largest growth
between the two in percent, the issue's bound being +5 %), the growth
from the first to the last quarter of the run and its least-squares slope per step, the
largest queue, the state file's size, and the pace.

On a machine too loaded to finish the log, end the robots early with SIGTERM (``kill -TERM`` each
``swarmcal robot`` process): each writes its ``stats.json`` with the samples it took, and the
summary and plot cover the steps they reached.
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

import numpy as np

from swarmcal.deploy.swarm import run_swarm
from swarmcal.io import write_dataset
from swarmcal.sim import SimConfig, simulate
from swarmcal.team import SolverConfig


def summarise(robots: list[dict], warmup_steps: int = 50) -> dict:
    """Figures of the robots' ``stats.json`` samples (columns t_s, rss_mib, receive_queue, steps_added)."""
    series = [np.array(r["samples"]["rows"], dtype=float) for r in robots]
    start, end, growth, slope, queue_first, queue_last = [], [], [], [], [], []
    for s in series:
        after = s[s[:, 3] >= warmup_steps]
        base = after if len(after) else s
        q = max(len(base) // 4, 1)
        start.append(base[0, 1])
        end.append(base[-1, 1])
        growth.append(np.median(base[-q:, 1]) - np.median(base[:q, 1]))
        if np.ptp(base[:, 3]) > 0:   # least-squares RSS growth per step, KiB
            slope.append(1024 * np.polyfit(base[:, 3], base[:, 1], 1)[0])
        queue_first.append(base[:q, 2].mean())
        queue_last.append(base[-q:, 2].mean())
    wall = max(r["wall_s"] for r in robots)
    return {"robots": len(robots), "wall_s": round(wall, 1),
            "steps_per_s": round(float(np.median([r["steps_added"] / r["wall_s"] for r in robots])), 2),
            "rss_start_mib": round(float(np.median(start)), 1), "rss_end_mib": round(float(np.median(end)), 1),
            "rss_end_max_mib": round(float(np.max(end)), 1),
            "rss_growth_pct_max": round(float(np.max(100 * (np.array(end) / np.array(start) - 1))), 2),
            "rss_growth_first_to_last_quarter_mib": round(float(np.median(growth)), 1),
            "rss_slope_kib_per_step": round(float(np.median(slope)), 3) if slope else None,
            "receive_queue_max": int(max(s[:, 2].max() for s in series)),
            "receive_queue_mean_first_quarter": round(float(np.mean(queue_first)), 1),
            "receive_queue_mean_last_quarter": round(float(np.mean(queue_last)), 1),
            "superseded_batches": int(sum(r["superseded_batches"] for r in robots)),
            "iterations_per_robot": int(np.median([r["iterations"] for r in robots]))}


def plot(robots: list[dict], path: Path, title: str) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, (a, b) = plt.subplots(2, 1, figsize=(8, 6), sharex=True)
    for r in robots:
        s = np.array(r["samples"]["rows"], dtype=float)
        a.plot(s[:, 0], s[:, 1], lw=0.8)
        b.plot(s[:, 0], s[:, 2], lw=0.8)
    a.set_ylabel("RSS [MiB]")
    b.set_ylabel("receive queue [batches]")
    b.set_xlabel("time [s]")
    a.set_title(title)
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--robots", type=int, default=16)
    p.add_argument("--steps", type=int, default=2000)
    p.add_argument("--iters-per-step", type=int, default=1)
    p.add_argument("--window", type=int, default=30, help="sliding window of each robot (0: the whole log)")
    p.add_argument("--output", choices=("filter", "lagged", "smoothed"), default="lagged")
    p.add_argument("--state-every", type=int, default=500, help="steps between state saves")
    p.add_argument("--out", default="soak")
    p.add_argument("--timeout", type=float, default=7200.0)
    a = p.parse_args()
    out = Path(a.out)
    ds = simulate(SimConfig(robots=a.robots, steps=a.steps, seed=0))
    write_dataset(ds, out / "ds")
    solver = SolverConfig(iters_per_step=a.iters_per_step, window=a.window or None, output=a.output)
    t0 = time.time()
    run = run_swarm(out / "ds", out / "swarm", solver, ["--settle", "1", "--state-every", str(a.state_every)],
                    timeout=a.timeout)
    state_bytes = [(out / "swarm" / "state" / r / "state.swst").stat().st_size for r in run.estimate.robots]
    summary = {"robots": a.robots, "steps": a.steps, "iters_per_step": a.iters_per_step, "window": a.window,
               "output": a.output, "state_every": a.state_every, **summarise(run.robots),
               "state_file_bytes_median": int(np.median(state_bytes)), "total_s": round(time.time() - t0, 1)}
    title = (f"{a.robots} robot processes, {a.steps} steps, window {a.window or 'none'}, {a.output} output, "
             f"{a.iters_per_step} iteration(s) per step")
    plot(run.robots, out / "soak.png", title)
    (out / "soak.json").write_text(json.dumps(summary, indent=2) + "\n")
    print(json.dumps(summary))


if __name__ == "__main__":
    main()
