"""Clock offsets (docs/time.md): plot estimated offsets over time against the truth, and the Cramer-Rao
bound of the relative offsets that a MR.CLAM log's robot-to-robot detections allow.

    python benchmarks/clock_offsets.py plot EST/metrics.json --truth 0,0.4,-0.3,0.25,-0.45 --out offsets.png
    python benchmarks/clock_offsets.py bound shared/data/mrclam/MRCLAM_Dataset6 [--range 0.08 --bearing-deg 2]

``bound``: per pair of robots, the information ``sum J^2 / sigma^2`` of every merged robot-to-robot
detection about ``d_g - d_o`` (``J = dh/dp R_WS^T v_W``, the target's commanded speed along its true
heading, the observer's true heading), in both directions, over the first 120, 240, 600 s and the log.
"""

from __future__ import annotations

import argparse
import json
import math

import numpy as np


def plot(metrics: str, truth: list[float], out: str) -> None:
    from matplotlib.figure import Figure

    doc = json.load(open(metrics))
    c = doc["clock_offsets"]
    t = np.asarray(c["step_time_s"], dtype=float)
    h = np.asarray(c["per_step_s"], dtype=float)
    fig = Figure(figsize=(9, 4.5))
    ax = fig.subplots()
    for i, rid in enumerate(c["robots"]):
        line, = ax.plot(t - t[0], h[:, i], lw=1.2, label=f"{rid} (final {c['offset_s'][i]:+.3f} +- {c['sigma_s'][i]:.3f} s)")
        if truth:
            ax.axhline(truth[i], color=line.get_color(), ls="--", lw=0.8)
    ax.axvline(120, color="k", lw=0.5, ls=":")
    ax.set_xlabel("time since the first step [s]")
    ax.set_ylabel("clock offset [s]")
    ax.set_title(f"{doc['dataset']}: clock offsets after each step (solid), truth (dashed)", fontsize=10)
    ax.legend(fontsize=8)
    ax.grid(True, alpha=0.3)
    fig.tight_layout()
    fig.savefig(out, dpi=110)
    print(f"wrote {out}")


def bound(directory: str, range_sigma: float, bearing_deg: float) -> None:
    from swarmcal.mrclam import PlanarConfig, prepare, read_mrclam
    from swarmcal.mrclam.clock import command_at

    p = prepare(read_mrclam(directory), PlanarConfig())
    d, N = p.detections, len(p.robots)
    rows = np.flatnonzero(d.is_robot)
    sigma = np.array([range_sigma, math.radians(bearing_deg)])
    info = np.zeros((N, N, len(p.times)))
    for i in rows:
        o, g, k = d.observer[i], d.target[i], d.step[i]
        v, _ = command_at(p.commands[g], d.time[i:i + 1])
        th, ts = p.groundtruth[g, k, 2], p.groundtruth[o, k, 2]
        if not (np.isfinite(th) and np.isfinite(ts)):
            continue
        v_S = v[0] * np.array([math.cos(th - ts), math.sin(th - ts)])        # R_WS^T v_W
        r, b = d.z[i]
        q = r * np.array([math.cos(b), math.sin(b)])
        J = np.array([q / r, [-q[1] / r ** 2, q[0] / r ** 2]]) @ v_S
        info[min(o, g), max(o, g), k] += float(np.sum((J / sigma) ** 2))
    total = np.cumsum(info, axis=2)
    print(f"{len(rows)} robot-to-robot detections; std (s) of d_g - d_o per pair, range {range_sigma} m, "
          f"bearing {bearing_deg} deg")
    for T in (120, 240, 600, len(p.times) - 1):
        k = min(T, len(p.times) - 1)
        cells = [f"R{p.robots[a]}-R{p.robots[b]} {1 / math.sqrt(total[a, b, k]):.3f}" if total[a, b, k] > 0 else
                 f"R{p.robots[a]}-R{p.robots[b]} -" for a in range(N) for b in range(a + 1, N)]
        L = np.zeros((N, N))                       # the team's information on d (d_0 = 0 held)
        for a in range(N):
            for b in range(a + 1, N):
                e = np.zeros(N)
                e[a], e[b] = -1.0, 1.0
                L += total[a, b, k] * np.outer(e, e)
        std = np.sqrt(np.diag(np.linalg.inv(L[1:, 1:])))
        print(f"first {k:4d} s: " + ", ".join(cells))
        print(f"{'':14}each robot's d_i, the team's bound: " + ", ".join(f"R{p.robots[i + 1]} {v:.3f}"
                                                                     for i, v in enumerate(std)))


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    sub = ap.add_subparsers(dest="cmd", required=True)
    a = sub.add_parser("plot")
    a.add_argument("metrics")
    a.add_argument("--truth", default="")
    a.add_argument("--out", required=True)
    b = sub.add_parser("bound")
    b.add_argument("directory")
    b.add_argument("--range", type=float, default=0.08)
    b.add_argument("--bearing-deg", type=float, default=2.0)
    args = ap.parse_args()
    if args.cmd == "plot":
        plot(args.metrics, [float(x) for x in args.truth.split(",")] if args.truth else [], args.out)
    else:
        bound(args.directory, args.range, args.bearing_deg)


if __name__ == "__main__":
    main()
