"""Cost of the robots' covariance phase (Perturb-and-MAP over the links), in-process over the byte network.

    python benchmarks/node_pam.py --robots 16 --steps 50 --seed 0

The paper's protocol on the simulator's dataset (``InProcessTeam(ds).run()``: each robot a
:class:`~swarmcal.deploy.node.RobotNode` exchanging encoded batches), then the covariance phase once
with each values encoding (``--encodings F8,F4``; the GBP wire is the default one). Per encoding: CG
iterations, the MB a robot sends by batch kind (mean over robots), its CPU s, the largest relative
difference of every robot's covariances from the first encoding's, and the mean z^2 of the members'
estimates (``T_WB`` translation / rotation, ``T_BS``, ``t_BM``). ``--absent ID`` leaves that robot out
of the phases (gone for good: the members summarise it by its last messages); the same members' z^2
with the whole team's phase and with ``local`` are then printed too. ``--window W``: the nodes' sliding
window, with its lanes (every step ends with their phase, :meth:`~swarmcal.deploy.node.RobotNode.lane_phase`;
their cost is printed; the covariance phase at the end gives the window's and the calibration's). Last line: one JSON object with the figures.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import time

import numpy as np

from swarmcal.consistency import evaluate_consistency
from swarmcal.deploy.messages import Encoding
from swarmcal.deploy.node import InProcessTeam
from swarmcal.io import Estimate
from swarmcal.sim import SimConfig, simulate
from swarmcal.team import SolverConfig


def members_z2(team: InProcessTeam, absent: list[str]) -> list[float]:
    """Mean z^2 (T_WB translation, rotation, T_BS, t_BM) of the estimates of the robots not ``absent``,
    with the covariances their nodes hold (a phase's where it finished, else ``local``)."""
    keep = [k for k, n in enumerate(team.nodes) if n.id not in absent]
    parts = [team.nodes[k].estimate() for k in keep]
    est = Estimate(robots=[p.robots[0] for p in parts], **{f: np.concatenate([getattr(p, f) for p in parts])
                                                           for f in ("poses", "T_BS", "t_BM", "pose_cov", "bs_cov", "bm_cov")})
    gt = team.ds.groundtruth
    gt = dataclasses.replace(gt, poses=gt.poses[keep], T_BS=gt.T_BS[keep], t_BM=gt.t_BM[keep])
    return [round(c.mean_z2, 3) for c in evaluate_consistency(est, gt).values()]


def main(argv: list[str] | None = None) -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--robots", type=int, default=16)
    p.add_argument("--steps", type=int, default=50)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--window", type=int, default=None, metavar="W", help="a sliding window of W steps")
    p.add_argument("--encodings", default="F8,F4", help="values encodings, comma-separated (F8, F4)")
    p.add_argument("--absent", action="append", default=[], metavar="ID", help="a robot gone for good (repeatable)")
    a = p.parse_args(argv)
    names = [e.strip().upper() for e in a.encodings.split(",")]
    if not names or any(e not in Encoding.__members__ for e in names):
        p.error(f"--encodings {a.encodings!r}: want F8 and/or F4, comma-separated")
    encodings = [Encoding[e] for e in names]
    ds = simulate(SimConfig(robots=a.robots, steps=a.steps, seed=a.seed))
    unknown = sorted(set(a.absent) - set(ds.robots))
    if unknown:
        p.error(f"--absent {', '.join(unknown)}: not robots of the dataset ({ds.robots[0]}..{ds.robots[-1]})")
    team = InProcessTeam(ds, SolverConfig(seed=a.seed, window=a.window))
    t0 = time.perf_counter()
    team.run()
    print(f"protocol: {time.perf_counter() - t0:.1f} s wall for {a.robots} robots")
    out, first = {"robots": a.robots, "steps": a.steps, "seed": a.seed, "window": a.window, "absent": a.absent}, None
    if team.lane_phases:   # the window lanes' phase of every step
        reports = [[ph.report() for ph in step] for step in team.lane_phases]
        flat = [r for step in reports for r in step]
        out["lane_phases"] = {
            "steps": len(reports), "given_up": sum(r["fallback"] is not None for r in flat),
            "iterations": [min(r["iterations"] for r in flat), max(r["iterations"] for r in flat)],
            "cpu_s_per_robot": sum(r["cpu_s"] for r in flat) / a.robots,
            "mb_per_robot": sum(r["bytes_sent"] for r in flat) / a.robots / 1e6,
            "wall_s_per_step": float(np.mean([max(r["wall_s"] for r in step) for step in reports]))}
        print(f"window lanes: {out['lane_phases']}")
    if a.absent:
        team.forget_phases()
        out["local_z2"] = members_z2(team, a.absent)
        team.covariance_phase(encoding=encodings[-1])
        out["whole_team_z2"] = members_z2(team, a.absent)
        print(f"members' z^2 with local: {out['local_z2']}, with the whole team's phase: {out['whole_team_z2']}")
    for enc in encodings:
        team.forget_phases()
        phases = team.covariance_phase(encoding=enc, absent=a.absent)
        reports = [ph.report() for ph in phases]
        kinds = {k: float(np.mean([r["bytes_by_kind"][k] for r in reports])) / 1e6 for k in reports[0]["bytes_by_kind"]}
        cov = [ph.marginals.cov if ph.marginals is not None else None for ph in phases]
        diff = None
        if first is not None and all(c is not None for c in cov + first):
            diff = max(float(np.abs(c[k] - f[k]).max() / max(np.abs(f[k]).max(), 1e-300))
                       for c, f in zip(cov, first) for k in f if f[k].size)
        first = cov if first is None else first
        row = {"methods": sorted({r["method"] for r in reports}), "iterations": sorted({r["iterations"] for r in reports}),
               "mb_per_robot": sum(kinds.values()), "mb_by_kind": kinds,
               "cpu_s_per_robot": float(np.mean([r["cpu_s"] for r in reports])), "max_rel_diff_from_first": diff,
               "summarised_priors": int(sum((r["summarised"] or {}).get("priors", 0) for r in reports)),
               "z2": members_z2(team, a.absent)}
        out[enc.name] = row
        print(f"{enc.name}: {row['methods']} in {row['iterations']} CG iterations, {row['mb_per_robot']:.2f} MB per robot "
              f"({', '.join(f'{k} {v:.2f}' for k, v in kinds.items())}), {row['cpu_s_per_robot']:.2f} s CPU per robot"
              + ("" if diff is None else f", max relative difference {diff:.1e}") + f"; z^2 {row['z2']}")
    print(json.dumps(out))


if __name__ == "__main__":
    main()
