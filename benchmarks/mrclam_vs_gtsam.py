"""``swarmcal mrclam`` with its defaults against GTSAM's incremental fixed-lag smoother, back to back.

    python benchmarks/mrclam_vs_gtsam.py /work/shared/data/mrclam/MRCLAM_Dataset6
    python benchmarks/mrclam_vs_gtsam.py DIR --variant before=/tmp/before/src --variant after=src --repeats 2

Runs, as child processes one after the other at one nice level, ``swarmcal mrclam DIR --out EST
--quiet`` (the whole command: start-up, reading, the noise fit, the solve, writing the estimate, the
plot and ``estimate.mcap``) of every ``--variant NAME=SRC[,ARG...]`` (``SRC`` a ``src`` folder on
``PYTHONPATH``, e.g. ``git archive <commit> src`` unpacked, empty for the installed swarmcal; ``ARG``
extra arguments, e.g. ``head=src,--covariance,beliefs``; default: the installed one), then
``benchmarks/gtsam_fixed_lag.py DIR --noise-from EST/metrics.json`` (the noise model the last
variant fitted), ``--repeats`` times in turn. Per run: wall time, the child's CPU time (user +
system, ``getrusage``), the 1-minute load average before it, the ATE (filter / fixed-lag /
smoothed) and the GBP iterations; for GTSAM also the smoother loop's own wall and CPU time. Prints
one JSON line per run, then a markdown table of the medians.
"""

from __future__ import annotations

import argparse
import json
import os
import resource
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

HERE = Path(__file__).resolve().parent
DATA = Path("/work/shared/data/mrclam/MRCLAM_Dataset6")


def timed(cmd: list[str], env: dict, nice: int) -> tuple[float, float, float, str]:
    """Run ``cmd`` at ``nice``; ``(wall s, CPU s of the child, 1-min load before, stdout)``."""
    load = os.getloadavg()[0]
    before = resource.getrusage(resource.RUSAGE_CHILDREN)
    start = time.perf_counter()
    done = subprocess.run(["nice", "-n", str(nice), *cmd], env=env, capture_output=True, text=True)
    wall = time.perf_counter() - start
    after = resource.getrusage(resource.RUSAGE_CHILDREN)
    if done.returncode:
        raise SystemExit(f"{' '.join(cmd)} failed ({done.returncode}):\n{done.stderr[-2000:]}")
    cpu = (after.ru_utime - before.ru_utime) + (after.ru_stime - before.ru_stime)
    return wall, cpu, load, done.stdout


def swarmcal_run(name: str, src: str | None, args: list[str], dataset: str, out: Path, nice: int) -> dict:
    env = dict(os.environ)
    if src:
        env["PYTHONPATH"] = str(Path(src).resolve())
    wall, cpu, load, _ = timed([sys.executable, "-m", "swarmcal.cli", "mrclam", dataset, "--out", str(out), "--quiet",
                                *args], env, nice)
    doc = json.loads((out / "metrics.json").read_text())
    m, st = doc["metrics"], doc["stats"]
    return {"run": name, "wall_s": round(wall, 1), "cpu_s": round(cpu, 1), "load": round(load, 1),
            "iterations": st["iterations"], "fit_wall_s": round(st["fit_time_s"], 1),
            "ate_m": [round(m["T_WB_ate_m"], 5), round(m["lagged_T_WB_ate_m"], 5), round(m["smoothed_T_WB_ate_m"], 5)]}


def gtsam_run(src: str | None, dataset: str, noise: Path, nice: int) -> dict:
    env = dict(os.environ)
    if src:
        env["PYTHONPATH"] = str(Path(src).resolve())
    wall, cpu, load, out = timed([sys.executable, str(HERE / "gtsam_fixed_lag.py"), dataset, "--noise-from", str(noise)],
                                 env, nice)
    r = json.loads(out.strip().splitlines()[-1])
    return {"run": "gtsam", "wall_s": round(wall, 1), "cpu_s": round(cpu, 1), "load": round(load, 1),
            "smoother_wall_s": r["wall_s"], "smoother_cpu_s": r["cpu_s"],
            "ate_m": [r["T_WB_ate_m"], r["lagged_T_WB_ate_m"], None]}


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("dataset", nargs="?", default=str(DATA), help="an MRCLAM_DatasetN folder (default: dataset 6)")
    p.add_argument("--variant", action="append", default=[], metavar="NAME=SRC[,ARG...]",
                   help="a swarmcal source tree to time, with extra `swarmcal mrclam` arguments after commas "
                        "(repeatable; default: the installed one, no arguments)")
    p.add_argument("--repeats", type=int, default=1)
    p.add_argument("--nice", type=int, default=10, help="nice level of every run (default %(default)s)")
    p.add_argument("--no-gtsam", action="store_true", help="time the swarmcal variants only")
    a = p.parse_args()
    variants = [(v.split("=", 1)[0], *(v.split("=", 1)[1].split(",", 1) + [""])[:2]) for v in a.variant]
    variants = [(name, src or None, [x for x in extra.split(",") if x]) for name, src, extra in variants] \
        or [("swarmcal", None, [])]
    rows: dict[str, list[dict]] = {}
    with tempfile.TemporaryDirectory() as tmp:
        for rep in range(a.repeats):
            for name, src, args in variants:
                row = swarmcal_run(name, src, args, a.dataset, Path(tmp) / f"{name}{rep}", a.nice)
                rows.setdefault(name, []).append(row)
                print(json.dumps(row), flush=True)
            if not a.no_gtsam:
                row = gtsam_run(variants[-1][1], a.dataset, Path(tmp) / f"{variants[-1][0]}{rep}" / "metrics.json",
                                a.nice)
                rows.setdefault("gtsam", []).append(row)
                print(json.dumps(row), flush=True)
    print("\n| run | wall s | CPU s | load (1 min) | ATE filter / fixed-lag / smoothed m | iterations |")
    print("| --- | ---: | ---: | ---: | --- | ---: |")
    for name, rs in rows.items():
        med = {k: float(np.median([r[k] for r in rs])) for k in ("wall_s", "cpu_s", "load")}
        ate = " / ".join("-" if x is None else f"{x:.4f}" for x in rs[0]["ate_m"])
        extra = (f" (smoother loop: {np.median([r['smoother_wall_s'] for r in rs]):.1f} s wall, "
                 f"{np.median([r['smoother_cpu_s'] for r in rs]):.1f} s CPU)") if name == "gtsam" else ""
        print(f"| {name}{extra} | {med['wall_s']:.1f} | {med['cpu_s']:.1f} | {med['load']:.1f} | {ate} | "
              f"{rs[0].get('iterations', '-')} |")


if __name__ == "__main__":
    main()
