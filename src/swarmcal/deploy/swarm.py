"""A whole team on one machine: one ``swarmcal robot`` process per robot on loopback, gathered.

Every robot reads the same solver settings (``OUT/solver-config.json``, the :class:`SolverConfig`
serialised) and keeps its state in ``OUT/state/<id>/``. Faults can be injected
(:func:`parse_fault`): ``kill:ID@T+D`` (SIGKILL at T s, restarted with the same state
folder D s later; repeatable), ``partition:ID1,ID2@T+D`` (the two cut each other's
edges for D s), ``leave:ID@T`` (SIGTERM: the robot saves, writes its estimate and leaves
for good). Times are seconds from the moment every robot has done its first iteration.
"""

from __future__ import annotations

import dataclasses
import json
import os
import re
import shutil
import signal
import subprocess
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path

from swarmcal.gbp import compiled as kernels
from swarmcal.deploy.messages import check_robot_id
from swarmcal.deploy import source as source_io
from swarmcal.deploy.node import InProcessTeam, gather
from swarmcal.deploy.process import write_solver_config
from swarmcal.io import Dataset, Estimate, read_dataset
from swarmcal.sim import SimConfig, simulate
from swarmcal.team import SolverConfig

_FAULT_RE = re.compile(r"(kill|partition|leave):([^@]+)@([0-9.]+)(?:\+([0-9.]+))?")


@dataclass(frozen=True)
class Fault:
    """One injected fault: ``kind`` in kill / partition / leave, on ``robots``, ``at`` s for ``duration`` s."""

    kind: str
    robots: tuple[str, ...]
    at: float
    duration: float | None = None


def parse_fault(text: str) -> Fault:
    """``kill:ID@T+D``, ``partition:ID1,ID2@T+D`` or ``leave:ID@T`` (ValueError naming the flag if bad)."""
    m = _FAULT_RE.fullmatch(text.strip())
    bad = f"--fault {text!r}: want kill:ID@T+D, partition:ID1,ID2@T+D or leave:ID@T (T, D in seconds)"
    if not m:
        raise ValueError(bad)
    kind, ids, at, duration = m.group(1), tuple(m.group(2).split(",")), m.group(3), m.group(4)
    try:
        for r in ids:
            check_robot_id(r)
        fault = Fault(kind, ids, float(at), None if duration is None else float(duration))
    except ValueError:
        raise ValueError(bad) from None
    if (kind == "leave") != (fault.duration is None) or len(ids) != (2 if kind == "partition" else 1) \
            or len(set(ids)) != len(ids):
        raise ValueError(bad)
    return fault


def free_tcp_ports(n: int) -> list[int]:
    """``n`` free TCP ports on 127.0.0.1."""
    import socket

    socks, ports = [], []
    for _ in range(n):
        s = socket.socket()
        s.bind(("127.0.0.1", 0))
        socks.append(s)
        ports.append(s.getsockname()[1])
    for s in socks:
        s.close()
    return ports


def robot_command(dataset: Path, robot: str, out: Path, port: int, peers: list[int], extra: list[str],
                  tls_dir: Path | None = None, roster: Path | None = None) -> list[str]:
    """The ``swarmcal robot`` command line of one robot on loopback (``tls/`` endpoints with ``tls_dir``)."""
    scheme = "tls" if tls_dir is not None else "tcp"
    cmd = [sys.executable, "-m", "swarmcal.cli", "robot", str(dataset), "--id", robot, "--out", str(out),
           "--listen", f"{scheme}/127.0.0.1:{port}"]
    for p in peers:
        cmd += ["--connect", f"{scheme}/127.0.0.1:{p}"]
    if tls_dir is not None:
        cmd += ["--tls", str(tls_dir)]
    if roster is not None:
        cmd += ["--roster", str(roster)]
    return cmd + extra


@dataclass
class SwarmRun:
    """A finished swarm: the gathered estimate, each robot's ``stats.json`` (dataset order), and
    ``down``: per robot that was down, ``[{"fault", "from_s", "to_s"}]`` (``to_s`` None: never back)."""

    estimate: Estimate | None
    robots: list[dict]
    down: dict[str, list[dict]] = field(default_factory=dict)
    faults: list[Fault] = field(default_factory=list)
    #: a MR.CLAM swarm: no Estimate; what ``swarmcal mrclam`` writes is in the output folder
    metrics: dict | None = None


#: the tiny team of :func:`warm_kernels`: its steps, and the window of its windowed run
WARM_STEPS, WARM_WINDOW = 5, 3


def warm_kernels(solver: SolverConfig | None) -> None:
    """Compile the robot code's numba kernels here, once, into numba's on-disk cache, so that the
    robot processes load them rather than each compile them at the same time (a fresh install:
    ``docs/deployment.md``, "The first run on a fresh install"). Runs a 2-robot team of the robots'
    own code (:class:`~swarmcal.deploy.node.InProcessTeam`) on a tiny simulated dataset with
    ``solver``'s settings, with and without a window, through its final and covariance phases;
    about 1 s once the cache holds them. Nothing without numba or with the numpy backend."""
    base = solver or SolverConfig()
    if not kernels.AVAILABLE or base.backend == "numpy":
        return
    ds = simulate(SimConfig(robots=2, steps=WARM_STEPS, seed=0))
    for window in (None, WARM_WINDOW):
        team = InProcessTeam(ds, dataclasses.replace(base, window=window, iters_per_step=2, max_iters_per_step=0,
                                                     final_iters=2))
        team.run(final=True)
        team.covariance_phase()


def launch_swarm(dataset: Path, out: Path, extra: list[str] | None = None, timeout: float = 600.0,
                 per_robot: dict[str, list[str]] | None = None, tls_dir: Path | None = None,
                 roster: Path | None = None, team: str = "default") -> tuple[Estimate, list[dict]]:
    """:func:`run_swarm` with robot arguments only: ``(estimate, stats)``."""
    run = run_swarm(dataset, out, extra=extra, timeout=timeout, per_robot=per_robot, tls_dir=tls_dir,
                    roster=roster, team=team)
    return run.estimate, run.robots


def run_swarm(dataset: Path, out: Path, solver: SolverConfig | None = None, extra: list[str] | None = None,
              faults: list[Fault] | None = None, timeout: float = 600.0,
              per_robot: dict[str, list[str]] | None = None, tls_dir: Path | None = None,
              roster: Path | None = None, team: str = "default", state: bool = True,
              duration: float | None = None, plot: bool = True,
              launch_delays: dict[str, float] | None = None) -> SwarmRun:
    """Start one ``swarmcal robot`` process per robot on loopback, inject ``faults``, gather their estimates.

    ``solver``: written to ``out/solver-config.json`` and read by every robot (``--solver-config``);
    None leaves the robots' solver flags to ``extra``. ``extra``: arguments for every robot;
    ``per_robot``: more for some robots; ``tls_dir``: mutual TLS with the keys there. Every
    robot reads ``roster``, by default ``out/roster.json`` written here (team ``team``, the
    dataset's robots, their certificates' fingerprints with ``tls_dir``). ``state``: each
    robot keeps its state in ``out/state/<id>`` (emptied first: a launch starts from the logs).
    ``dataset``: a swarmcal dataset or a MR.CLAM folder (then ``duration`` s of it, all by
    default, and ``out`` gets what ``swarmcal mrclam`` writes, with the trajectory plot if ``plot``).
    ``launch_delays``: seconds after the first launch at which each robot's process is started (the
    others at 0), to test a team whose members come up in any order.
    """
    from swarmcal.deploy import security

    fmt = source_io.detect_format(dataset)
    robots = source_io.robot_ids(dataset, fmt)
    faults = list(faults or [])
    for f in faults:
        unknown = [r for r in f.robots if r not in robots]
        if unknown:
            raise ValueError(f"--fault {f.kind}:{','.join(f.robots)}: robot(s) {', '.join(unknown)} "
                             f"not in {dataset}/meta.json")
    if any(f.kind == "kill" for f in faults) and not state:
        raise ValueError("a kill fault needs the robots' state folders")
    out.mkdir(parents=True, exist_ok=True)
    if roster is None:
        roster = out / "roster.json"
        security.write_roster(security.make_roster(team, robots, tls_dir), roster)
    args = {r: list(extra or []) + (per_robot or {}).get(r, []) + ["--format", fmt] for r in robots}
    if duration is not None:
        for r in robots:
            args[r] += ["--duration", str(duration)]
    if fmt == "mrclam" and solver is not None and solver.noise == "fitted":
        solver = source_io.team_noise_model(dataset, solver, duration)
    if fmt != "mrclam":
        warm_kernels(solver)
    if solver is not None:
        path = write_solver_config(solver, out / "solver-config.json")
        for r in robots:
            args[r] += ["--solver-config", str(path)]
    if state:
        shutil.rmtree(out / "state", ignore_errors=True)
        for r in robots:
            args[r] += ["--state", str(out / "state" / r)]
    control = out / "control"
    shutil.rmtree(control, ignore_errors=True)
    if any(f.kind == "partition" for f in faults):
        control.mkdir()
        for r in robots:
            args[r] += ["--control", str(control / f"{r}.json")]
    for r in robots:
        (out / "robots" / r / "started").unlink(missing_ok=True)
    ports = free_tcp_ports(len(robots))
    cmds = {r: robot_command(dataset, r, out / "robots" / r, ports[k], ports[:k], args[r], tls_dir, roster)
            for k, r in enumerate(robots)}  # each connects to every earlier robot: a full mesh on loopback
    env = dict(os.environ, PYTHONUNBUFFERED="1")
    logs = out / "logs"
    logs.mkdir(exist_ok=True)

    def start(r: str, k: int):
        with open(logs / f"{r}.{k}.log", "wb") as log:
            return subprocess.Popen(cmds[r], stdout=log, stderr=subprocess.STDOUT, env=env)

    delays = {r: float((launch_delays or {}).get(r, 0.0)) for r in robots}
    launched = time.monotonic()
    procs = {}
    for r in sorted(robots, key=lambda r: delays[r]):
        time.sleep(max(0.0, launched + delays[r] - time.monotonic()))
        procs[r] = start(r, 0)
    procs = {r: procs[r] for r in robots}
    deadline = time.monotonic() + timeout
    launches = {r: 1 for r in robots}
    # (time, action, robot, fault) in time order; restarts are added as kills happen
    pending = sorted([(f.at, f.kind, r, f) for f in faults if f.kind in ("kill", "leave") for r in f.robots]
                     + [(t, "cut", r, f) for f in faults if f.kind == "partition"
                        for t in (f.at, f.at + f.duration) for r in f.robots], key=lambda p: p[0])
    down: dict[str, list[dict]] = {}
    t0 = None   # the fault clock starts once every robot is up (has done its first iteration)
    try:
        while time.monotonic() < deadline:
            if t0 is None:
                if all((out / "robots" / r / "started").exists() or procs[r].poll() is not None for r in robots):
                    t0 = time.monotonic()
                time.sleep(0.05)
                continue
            now = time.monotonic() - t0
            while pending and pending[0][0] <= now:
                _, action, r, f = pending.pop(0)
                p = procs[r]
                if action == "cut":
                    other = [o for o in f.robots if o != r]
                    _write_json(control / f"{r}.json", {"cut": other if now < f.at + f.duration else []})
                    continue
                if action == "restart":
                    procs[r] = start(r, launches[r])
                    launches[r] += 1
                    down[r][-1]["to_s"] = round(now, 3)
                    continue
                if p.poll() is not None:  # already ended: nothing to kill
                    continue
                p.send_signal(signal.SIGKILL if action == "kill" else signal.SIGTERM)
                p.wait()
                down.setdefault(r, []).append({"fault": action, "from_s": round(now, 3), "to_s": None})
                if action == "kill":
                    pending.append((now + f.duration, "restart", r, f))
                    pending.sort(key=lambda p: p[0])
            if not pending and all(p.poll() is not None for p in procs.values()):
                break
            time.sleep(0.05)
    finally:
        for p in procs.values():
            if p.poll() is None:
                p.kill()
                p.wait()
    failures = []
    for r in robots:
        code = procs[r].returncode
        left = any(d["fault"] == "leave" for d in down.get(r, []))
        if code != 0 and not (left and code == -signal.SIGTERM):  # one told to leave may die before it listens
            text = (logs / f"{r}.{launches[r] - 1}.log").read_text(errors="replace")
            failures.append(f"robot {r} exited with {code}: {text[-500:]}")
    if failures:
        raise RuntimeError("; ".join(failures))
    stats = [json.loads((out / "robots" / r / "stats.json").read_text()) for r in robots]
    if fmt == "mrclam":
        metrics = source_io.gather_mrclam(dataset, solver, out, {r: out / "robots" / r for r in robots}, stats,
                                          plot=plot)
        return SwarmRun(None, stats, down, faults, metrics)
    ds = read_dataset(dataset)
    parts = [_read_robot_estimate(out / "robots" / r, ds, r) for r in robots]
    return SwarmRun(gather(parts, ds), stats, down, faults)


def _write_json(path: Path, obj) -> None:
    """Write ``path`` atomically (a reader never sees half of it)."""
    tmp = path.with_suffix(".tmp")
    tmp.write_text(json.dumps(obj))
    os.replace(tmp, path)


def fault_report(run: SwarmRun) -> dict:
    """The faults and who was down when, for the gathered estimate's metrics."""
    return {"faults": [dataclasses.asdict(f) for f in run.faults], "down": run.down}


def _read_robot_estimate(path: Path, ds: Dataset, robot: str) -> Estimate:
    """Read a one-robot estimate written by :func:`run_robot`."""
    from swarmcal.io import read_estimate

    i = ds.robots.index(robot)
    one = dataclasses.replace(ds, robots=[robot], prior=ds.prior[i:i + 1], prior_sigma=ds.prior_sigma[i:i + 1],
                              T_BS=ds.T_BS[i:i + 1], bs_sigma=ds.bs_sigma[i:i + 1], t_BM=ds.t_BM[i:i + 1],
                              bm_sigma=ds.bm_sigma[i:i + 1], odometry=ds.odometry[i:i + 1],
                              odometry_sigma=ds.odometry_sigma[i:i + 1], meas_t=ds.meas_t[:0],
                              meas_observer=ds.meas_observer[:0], meas_target=ds.meas_target[:0],
                              meas_z=ds.meas_z[:0], meas_sigma=ds.meas_sigma[:0], groundtruth=None,
                              tags=None if ds.tags is None else ds.tags.only(i), observations={})
    return read_estimate(path, one)
