"""The deployed team against the in-process one on real logs: worst and median over repeated runs.

    python benchmarks/swarm_vs_inprocess.py ../shared/data/mrclam/MRCLAM_Dataset{1,2,3,4,6} \
        --runs 10 --duration 300 --out docs/results/swarm_vs_inprocess.json

Per MR.CLAM folder: ``swarmcal mrclam DIR --duration D`` once (deterministic), then ``swarmcal swarm
DIR --duration D`` ``--runs`` times (one Zenoh robot process per robot, on loopback), cycling through
the conditions ``--conditions``:

* ``plain``: nothing else runs;
* ``load``: one CPU-bound process per core spins for the whole run;
* ``memory``: a process holds and keeps touching half of the memory available at the start;
* ``jitter``: the robot processes start in a random order, each after a random delay in [0, 5] s
  (``swarm --launch-jitter 5 --launch-seed <run>``).

For each swarm run: its ATE (of the written trajectory, by default the smoothed one; and of the
filter, ``metrics.json``) over the in-process ATE where the log has ground truth, and the RMS position
difference between the two estimates' trajectories
(``Robot<k>.tum``, the same stamps) over all robots. Prints a table per folder (worst and median)
and, last, one JSON object; ``--out`` writes it too. The reference of the RMS differences is the
in-process ATE of the folder named by ``--reference`` (default: the last with ground truth).
"""

from __future__ import annotations

import argparse
import json
import multiprocessing
import os
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

CONDITIONS = ("plain", "load", "memory", "jitter")
JITTER_S = 5.0


def _spin(stop) -> None:
    while not stop.is_set():
        sum(i * i for i in range(10_000))


def _hold(stop, nbytes: int) -> None:
    block = np.ones(nbytes // 8)
    while not stop.is_set():      # touch every page now and then, so that it stays resident
        block[:: 512] += 1.0
        time.sleep(0.5)


def _available_bytes() -> int:
    for line in Path("/proc/meminfo").read_text().splitlines():
        if line.startswith("MemAvailable:"):
            return int(line.split()[1]) * 1024
    return 0


class Condition:
    """The background of one run: a context manager that starts and stops its helper processes."""

    def __init__(self, kind: str):
        self.kind, self.stop, self.procs = kind, multiprocessing.Event(), []

    def __enter__(self) -> "Condition":
        if self.kind == "load":
            self.procs = [multiprocessing.Process(target=_spin, args=(self.stop,)) for _ in range(os.cpu_count() or 1)]
        elif self.kind == "memory":
            self.procs = [multiprocessing.Process(target=_hold, args=(self.stop, _available_bytes() // 2))]
        for p in self.procs:
            p.start()
        return self

    def __exit__(self, *exc) -> None:
        self.stop.set()
        for p in self.procs:
            p.join(10)
            if p.is_alive():
                p.kill()


def _swarmcal(*args: str) -> float:
    """Run ``swarmcal ARGS`` (a failure stops the benchmark with its output); its wall time, s."""
    t0 = time.perf_counter()
    run = subprocess.run([sys.executable, "-m", "swarmcal.cli", *args], capture_output=True, text=True)
    if run.returncode != 0:
        raise SystemExit(f"swarmcal {' '.join(args)} exited {run.returncode}:\n{run.stdout[-2000:]}{run.stderr[-2000:]}")
    return time.perf_counter() - t0


def _trajectories(est: Path) -> dict[str, np.ndarray]:
    """``Robot<k>.tum`` rows ``(n, 8)`` by file name."""
    return {p.name: np.loadtxt(p, ndmin=2) for p in sorted(est.glob("Robot*.tum"))}


def rms_difference(a: dict[str, np.ndarray], b: dict[str, np.ndarray]) -> float:
    """RMS distance (m) between the positions of two estimates at the stamps they share."""
    sq = []
    for name, ta in a.items():
        tb = b[name]
        common, ia, ib = np.intersect1d(np.round(ta[:, 0], 6), np.round(tb[:, 0], 6), return_indices=True)
        if len(common) < 0.9 * max(len(ta), len(tb)):
            raise SystemExit(f"{name}: the two estimates share {len(common)} of {len(ta)} / {len(tb)} stamps")
        sq.append(np.sum((ta[ia, 1:4] - tb[ib, 1:4]) ** 2, axis=1))
    return float(np.sqrt(np.mean(np.concatenate(sq))))


def _ate(est: Path) -> tuple[float | None, float | None]:
    """ATE (m) of the written trajectory and of the filter; None without ground truth."""
    doc = json.loads((est / "metrics.json").read_text())
    m, kind = doc.get("metrics"), doc.get("trajectory", "filter")
    if not isinstance(m, dict):   # no ground truth: the metrics say why
        return None, None
    out = [m.get("T_WB_ate_m" if kind == "filter" else f"{kind}_T_WB_ate_m"), m.get("T_WB_ate_m")]
    return tuple(None if v is None or not np.isfinite(v) else float(v) for v in out)


def run_folder(folder: Path, runs: int, duration: float, conditions: list[str], work: Path) -> dict:
    ref = work / "inprocess"
    wall = _swarmcal("mrclam", str(folder), "--duration", str(duration), "--out", str(ref), "--no-plot", "--quiet")
    (base_ate, base_filter), base_traj = _ate(ref), _trajectories(ref)
    rows = []
    for j in range(runs):
        kind = conditions[j % len(conditions)]
        out = work / f"swarm{j}"
        extra = ["--launch-jitter", str(JITTER_S), "--launch-seed", str(j)] if kind == "jitter" else []
        with Condition(kind):
            w = _swarmcal("swarm", str(folder), "--duration", str(duration), "--out", str(out), "--no-plot", *extra)
        ate, filt = _ate(out)
        rows.append({"run": j, "condition": kind, "wall_s": round(w, 1),
                     "ate_m": ate, "ate_ratio": None if ate is None or base_ate is None else ate / base_ate,
                     "filter_ate_m": filt,
                     "filter_ate_ratio": None if filt is None or base_filter is None else filt / base_filter,
                     "rms_difference_m": rms_difference(base_traj, _trajectories(out))})
        print(f"  {folder.name} run {j} ({kind}): " + (f"ATE {ate:.4f} m ({rows[-1]['ate_ratio']:.4f}x), "
                                                      if ate is not None and base_ate else "")
              + f"RMS difference {rows[-1]['rms_difference_m']:.5f} m, {w:.0f} s", flush=True)
    return {"folder": folder.name, "duration_s": duration, "inprocess_ate_m": base_ate,
            "inprocess_filter_ate_m": base_filter, "inprocess_wall_s": round(wall, 1), "runs": rows}


def summary(result: dict, reference_ate: float | None) -> dict:
    """Worst and median of the ATE ratio and the RMS difference (also over ``reference_ate``)."""
    rms = [r["rms_difference_m"] for r in result["runs"]]
    ratios = [r["ate_ratio"] for r in result["runs"] if r["ate_ratio"] is not None]
    filters = [r["filter_ate_ratio"] for r in result["runs"] if r["filter_ate_ratio"] is not None]
    out = {"runs": len(rms), "rms_difference_worst_m": max(rms), "rms_difference_median_m": statistics.median(rms)}
    if reference_ate:
        out |= {"rms_over_reference_ate_worst": max(rms) / reference_ate,
                "rms_over_reference_ate_median": statistics.median(rms) / reference_ate}
    if ratios:
        out |= {"ate_ratio_worst": max(ratios), "ate_ratio_median": statistics.median(ratios),
                "filter_ate_ratio_worst": max(filters), "filter_ate_ratio_median": statistics.median(filters)}
    return out


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("folders", nargs="+", type=Path, help="MR.CLAM dataset folders")
    p.add_argument("--runs", type=int, default=10, help="swarm runs per folder (default 10)")
    p.add_argument("--duration", type=float, default=300.0, help="seconds of each log (default 300)")
    p.add_argument("--conditions", default=",".join(CONDITIONS),
                   help=f"the runs' conditions, cycled (default {','.join(CONDITIONS)})")
    p.add_argument("--reference", help="the folder whose in-process ATE scales the RMS differences")
    p.add_argument("--out", type=Path, help="also write the JSON here")
    a = p.parse_args()
    conditions = a.conditions.split(",")
    bad = sorted(set(conditions) - set(CONDITIONS))
    if bad:
        p.error(f"--conditions: unknown {', '.join(bad)}; expected some of {', '.join(CONDITIONS)}")
    results = []
    with tempfile.TemporaryDirectory() as tmp:
        for k, folder in enumerate(a.folders):
            work = Path(tmp) / f"{k}"
            work.mkdir()
            results.append(run_folder(folder, a.runs, a.duration, conditions, work))
            if a.out:   # as it goes: a long benchmark keeps what it ran
                a.out.parent.mkdir(parents=True, exist_ok=True)
                a.out.write_text(json.dumps({"conditions": conditions, "results": results}, indent=1) + "\n")
    scored = [r for r in results if r["inprocess_ate_m"]]
    ref = next((r for r in results if r["folder"] == a.reference), scored[-1] if scored else None)
    reference_ate = ref["inprocess_ate_m"] if ref else None
    print(f"\n{'folder':<18} {'in-process ATE':>14} {'runs':>5} {'ATE ratio worst':>16} {'median':>8} "
          f"{'RMS diff worst':>15} {'median':>9} {'/ ref ATE worst':>16} {'filter ratio worst':>19}")
    for r in results:
        r["summary"] = s = summary(r, reference_ate)
        fmt = lambda v, f: "-" if v is None else format(v, f)   # noqa: E731
        print(f"{r['folder']:<18} {fmt(r['inprocess_ate_m'], '.4f'):>14} {s['runs']:>5} "
              f"{fmt(s.get('ate_ratio_worst'), '.4f'):>16} {fmt(s.get('ate_ratio_median'), '.4f'):>8} "
              f"{s['rms_difference_worst_m']:>15.5f} {s['rms_difference_median_m']:>9.5f} "
              f"{fmt(s.get('rms_over_reference_ate_worst'), '.4f'):>16} {fmt(s.get('filter_ate_ratio_worst'), '.4f'):>19}")
    doc = {"reference": ref["folder"] if ref else None, "reference_ate_m": reference_ate, "conditions": conditions,
           "results": results}
    if a.out:
        a.out.parent.mkdir(parents=True, exist_ok=True)
        a.out.write_text(json.dumps(doc, indent=1) + "\n")
    print(json.dumps(doc))


if __name__ == "__main__":
    main()
