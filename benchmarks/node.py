"""Per-robot cost of the deployed node: one GBP iteration, one round over Zenoh, bytes on the air.

    python benchmarks/node.py --robots 64 --steps 50

1. The paper's protocol on the simulator's dataset (seed 0, ``--robots`` x ``--steps``, 30
   iterations a step; what ``benchmarks/engine.py`` builds), one :class:`RobotNode` per robot
   exchanging encoded batches in lock-step, as ``InProcessTeam`` does. Every node's
   ``iterate()`` is timed (CPU time of the thread) during the last step, when the whole log is
   in its graph and its neighbours' messages are in place: ``iterate_ms`` is the median over
   robots and iterations. ``bytes_per_iteration``: the mean over robots of the bytes a robot
   sends per GBP iteration in that last step (``bytes_per_iteration_protocol``: over the whole
   protocol). ``--warmup K`` instead adds every step at once and runs K iterations before the
   timed ones (a quicker way to the final graph; the old code needs it, its receive is slow).
2. ``round_ms``: robot ``--robot``'s state at the start of the timed iterations is restored
   into a fresh node with a real Zenoh session on loopback; a second session (the peers)
   replays, re-stamped, the batches that robot received in each timed iteration, and takes
   what it sends. A round is what ``swarmcal robot``'s loop does (``deploy.process``): receive
   (every batch waiting, in arrival order), decode and apply, iterate, encode, send. The median
   of ``--passes`` passes over the recorded iterations; ``round_delivered_ms`` runs until the
   peers' session has every batch the robot sent. Parts are CPU times of the robot's thread.

``--encoding``, ``--threshold``, ``--refresh``, ``--compressed`` choose the wire
(:class:`~swarmcal.deploy.node.WireConfig`; ignored by code without one). ``--candidates``
instead runs the protocol once per wire candidate and prints bytes and errors against ground
truth for each (``--robots 16 --steps 50`` for the accuracy table of docs/deployment.md).
Last line: one JSON object with the figures.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import statistics
import struct
import threading
import time
import zlib

import numpy as np

from swarmcal.deploy import node as node_module
from swarmcal.deploy.node import RobotNode, gather
from swarmcal.deploy.transport import InProcessNetwork
from swarmcal.evaluation import evaluate
from swarmcal.sim import SimConfig, simulate
from swarmcal.team import SolverConfig

WIRE = getattr(node_module, "WireConfig", None)
ERRORS = ("T_WB_ate_m", "T_WB_are_deg", "T_BS_ate_m", "T_BS_are_deg", "t_BM_ate_m")


def _receive(node: RobotNode, batches: list[tuple[str, bytes]]) -> None:
    """What the robot process does with what arrived (``receive_many`` where the node has it)."""
    many = getattr(node, "receive_many", None)
    if many is not None:
        many(batches)
        return
    for sender, payload in batches:
        node.receive(sender, payload)


def protocol(ds, config: SolverConfig, wire, robot: int, warmup: int | None) -> dict:
    """Run the team in lock-step (the protocol, or every step then ``warmup`` iterations), timing the
    last ``config.iters_per_step`` iterations; record what ``robot`` receives in them and its state."""
    net = InProcessNetwork(seed=config.seed)
    kwargs = {} if wire is None or WIRE is None else {"wire": wire}
    nodes = [RobotNode(ds, r, config, **kwargs) for r in ds.robots]
    links = [net.endpoint(r) for r in ds.robots]
    sent = np.zeros(len(nodes))
    iterations = 0
    K = config.iters_per_step
    schedule = [([t], K) for t in range(ds.steps + 1)] if warmup is None else \
        [(list(range(ds.steps + 1)), warmup), ([], K)]
    out: dict = {"iterate_s": [], "iterate_wall_s": [], "rounds": [], "last_bytes": np.zeros(len(nodes)),
                 "last_zlib": np.zeros(len(nodes))}
    for s, (steps, iters) in enumerate(schedule):
        timed = s == len(schedule) - 1
        for t in steps:
            for n in nodes:
                n.add_step(t)
        if timed:
            out["state"] = nodes[robot].state()
        for _ in range(iters):
            for i, (n, link) in enumerate(zip(nodes, links)):
                got = link.receive()
                if timed and i == robot:
                    out["rounds"].append(got)
                _receive(n, got)
                c, w = time.thread_time(), time.perf_counter()
                n.iterate()
                if timed:
                    out["iterate_s"].append(time.thread_time() - c)
                    out["iterate_wall_s"].append(time.perf_counter() - w)
            stamp = time.time_ns()
            for i, (n, link) in enumerate(zip(nodes, links)):
                for receiver, payload in n.outgoing(stamp):
                    link.send(receiver, payload)
                    sent[i] += len(payload)
                    if timed:
                        out["last_bytes"][i] += len(payload)
                        out["last_zlib"][i] += _zlib_size(payload)
            iterations += 1
        for t in steps:
            for n in nodes:
                n.step_done(t, iters)
    out |= {"nodes": nodes, "bytes_protocol": sent / iterations, "bytes_last": out["last_bytes"] / K,
            "zlib_last": out["last_zlib"] / K, "lambda": _lambda_range(nodes)}
    return out


def _lambda_range(nodes: list[RobotNode]) -> dict:
    """The dynamic range of the boundary messages' information: eigenvalues of every inter-robot
    message's Lambda (factor-to-variable at the observers, variable-to-factor at the targets)."""
    ev = []
    for n in nodes:
        for name, slot, kind in (("range_bearing", 1, "f2v"), ("observed_by", 0, "v2f")):
            b = n.graph.batches[name]
            lam = getattr(b.edges[slot], f"{kind}_lam")[: b.n]
            if b.n:
                ev.append(np.linalg.eigvalsh(lam))
    ev = np.concatenate(ev)
    informed = ev[:, 0] > 0
    return {"lambda_eigenvalue_min": float(ev.min()), "lambda_eigenvalue_max": float(ev.max()),
            "lambda_condition_max": float((ev[informed, -1] / ev[informed, 0]).max(initial=0.0))}


def _zlib_size(payload: bytes) -> int:
    """The size of ``payload`` with its body zlib-compressed (level 6; the header stays: 30 + ids bytes
    in schema 3, 41 + ids in schema 2, whose position is float64)."""
    head = (30 if payload[4] >= 3 else 41) + payload[6] + payload[7 + payload[6]]
    return head + len(zlib.compress(payload[head:], 6))


def _restamped(payload: bytes) -> bytes:
    """``payload`` with a fresh stamp (it follows the sender and receiver ids in every schema version)."""
    raw = bytearray(payload)
    at = 8 + raw[6] + raw[7 + raw[6]]
    struct.pack_into("<Q", raw, at, time.time_ns())
    return bytes(raw)


def _wait(cond, timeout: float = 2.0) -> bool:
    deadline = time.perf_counter() + timeout
    while not cond():
        if time.perf_counter() > deadline:
            return False
        time.sleep(2e-5)
    return True


def zenoh_rounds(ds, config: SolverConfig, wire, robot: int, recorded: dict, passes: int) -> dict:
    """Robot ``robot``'s rounds over a real Zenoh session, its peers' batches replayed (module docstring)."""
    import zenoh

    from swarmcal.deploy.swarm import free_tcp_ports
    from swarmcal.deploy.transport import ZenohTransport, zenoh_config

    rid = ds.robots[robot]
    kwargs = {} if wire is None or WIRE is None else {"wire": wire}
    node = RobotNode(ds, rid, config, **kwargs)
    pa, pb = free_tcp_ports(2)
    link = ZenohTransport(rid, listen=[f"tcp/127.0.0.1:{pa}"])
    peers = zenoh.open(zenoh_config(connect=[f"tcp/127.0.0.1:{pa}"], listen=[f"tcp/127.0.0.1:{pb}"]))
    taken, lock = [0, 0], threading.Lock()

    def on_sample(sample) -> None:
        with lock:
            taken[0] += 1
            taken[1] += len(sample.payload.to_bytes())

    sub = peers.declare_subscriber(f"swarmcal/default/*/from/{rid}", on_sample)
    senders = sorted({s for batches in recorded["rounds"] for s, _ in batches})
    pubs = {s: peers.declare_publisher(f"swarmcal/default/{rid}/from/{s}") for s in senders}
    for r in ds.robots:
        if r != rid:
            link.wait_for_peer(r, timeout=5.0)
    _wait(lambda: all(p.matching_status.matching for p in pubs.values()), 5.0)
    parts = {k: [] for k in ("receive", "iterate", "encode", "send")}
    rounds, delivered, lost = [], [], 0
    for _ in range(passes):
        node.restore(*recorded["state"])
        for batches in recorded["rounds"]:
            base = link.stats.messages_received
            for s, p in batches:
                pubs[s].put(_restamped(p))
            if not _wait(lambda: link.stats.messages_received >= base + len(batches)):
                lost += 1
            with lock:
                before = taken[0]
            w0, c0 = time.perf_counter(), time.thread_time()
            _receive(node, link.receive())   # as the process loop: every batch, in arrival order
            c1 = time.thread_time()
            node.iterate()
            c2 = time.thread_time()
            out = node.outgoing(time.time_ns())
            c3 = time.thread_time()
            for receiver, payload in out:
                link.send(receiver, payload)
            c4, w1 = time.thread_time(), time.perf_counter()
            _wait(lambda: taken[0] >= before + len(out))
            w2 = time.perf_counter()
            rounds.append(w1 - w0)
            delivered.append(w2 - w0)
            for k, v in zip(parts, (c1 - c0, c2 - c1, c3 - c2, c4 - c3)):
                parts[k].append(v)
    sub.undeclare()
    peers.close()
    link.close()
    ms = lambda xs: round(1e3 * statistics.median(xs), 4)   # noqa: E731
    return {"round_ms": ms(rounds), "round_delivered_ms": ms(delivered),
            **{f"round_{k}_cpu_ms": ms(v) for k, v in parts.items()},
            "rounds_timed": len(rounds), "rounds_incomplete": lost}


def wire_of(a: argparse.Namespace):
    """The :class:`WireConfig` the options name (None for code without one)."""
    if WIRE is None:
        return None
    from swarmcal.deploy.messages import Encoding

    return WIRE(encoding=Encoding[a.encoding.upper()], compressed=a.compressed, threshold=a.threshold,
                refresh=a.refresh)


#: the wire candidates of ``--candidates``: name -> WireConfig fields (zlib is lossless: every run also
#: reports the bytes its batches would take with their bodies compressed)
CANDIDATES = {
    "float64, every record (schema 2's records)": dict(encoding="F8", threshold=0.0),
    "float32 + Cholesky, every record": dict(encoding="F4", threshold=0.0),
    "float64, changed > 0.01": dict(encoding="F8", threshold=0.01),
    "float32, changed > 0.003": dict(encoding="F4", threshold=0.003),
    "float32, changed > 0.01": dict(encoding="F4", threshold=0.01),
    "float32, changed > 0.03 (default)": dict(encoding="F4", threshold=0.03),
    "float32, changed > 0.1": dict(encoding="F4", threshold=0.1),
    "float32, changed > 0.01, refresh 100": dict(encoding="F4", threshold=0.01, refresh=100),
}


def candidates(ds, config: SolverConfig, robot: int) -> None:
    """Bytes and errors of every wire candidate over the protocol (deterministic, in-process)."""
    from swarmcal.deploy.messages import Encoding

    rows = []
    for name, fields in CANDIDATES.items():
        wire = WIRE(**{**fields, "encoding": Encoding[fields["encoding"]]})
        c0 = time.process_time()
        run = protocol(ds, config, wire, robot, None)
        est = gather([n.estimate() for n in run["nodes"]], ds)
        err = evaluate(est, ds.groundtruth)
        rows.append({"wire": name, "bytes_per_iteration": round(float(run["bytes_last"].mean()), 1),
                     "bytes_per_iteration_zlib": round(float(run["zlib_last"].mean()), 1),
                     "bytes_per_iteration_protocol": round(float(run["bytes_protocol"].mean()), 1),
                     **{k: round(float(err[k]), 6) for k in ERRORS}, "cpu_s": round(time.process_time() - c0, 1)})
        print(json.dumps(rows[-1]), flush=True)
    base = rows[0]
    for r in rows:
        ratios = "  ".join(f"{k} x{r[k] / base[k]:.4f}" for k in ERRORS)
        print(f"{r['wire']:40s} {r['bytes_per_iteration']:8.0f} B (zlib {r['bytes_per_iteration_zlib']:6.0f})  {ratios}")
    print(json.dumps({"robots": len(ds.robots), "steps": ds.steps, "candidates": rows}))


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--robots", type=int, default=64)
    p.add_argument("--steps", type=int, default=50)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--robot", type=int, default=5, help="the robot whose rounds go over Zenoh")
    p.add_argument("--warmup", type=int, default=None,
                   help="add every step at once, then this many iterations, instead of the protocol")
    p.add_argument("--passes", type=int, default=3, help="passes over the recorded iterations over Zenoh")
    p.add_argument("--encoding", choices=["f4", "f8"], default="f4")
    p.add_argument("--threshold", type=float, default=0.03)
    p.add_argument("--refresh", type=int, default=30)
    p.add_argument("--compressed", action="store_true")
    p.add_argument("--candidates", action="store_true", help="bytes and errors of every wire candidate")
    a = p.parse_args()
    ds = simulate(SimConfig(robots=a.robots, steps=a.steps, seed=a.seed))
    config = SolverConfig()
    if a.candidates:
        candidates(ds, config, a.robot)
        return
    wire = wire_of(a)
    c0 = time.process_time()
    run = protocol(ds, config, wire, a.robot, a.warmup)
    protocol_cpu = time.process_time() - c0
    g = run["nodes"][a.robot].graph
    out = {"robots": a.robots, "steps": a.steps, "robot": ds.robots[a.robot],
           "wire": None if wire is None else {k: (v.name if hasattr(v, "name") else v)
                                              for k, v in dataclasses.asdict(wire).items()},
           "schedule": "protocol" if a.warmup is None else f"every step, then {a.warmup} iterations",
           "iterate_ms": round(1e3 * statistics.median(run["iterate_s"]), 4),
           "iterate_wall_ms": round(1e3 * statistics.median(run["iterate_wall_s"]), 4),
           "factors": int(sum(b.n for b in g.batches.values())),
           "bytes_per_iteration": round(float(run["bytes_last"].mean()), 1),
           "bytes_per_iteration_max": round(float(run["bytes_last"].max()), 1),
           "bytes_per_iteration_zlib": round(float(run["zlib_last"].mean()), 1),
           "bytes_per_iteration_protocol": round(float(run["bytes_protocol"].mean()), 1),
           "received_batches_per_iteration": round(float(np.mean([len(r) for r in run["rounds"]])), 2),
           **{k: float(f"{v:.3g}") for k, v in run["lambda"].items()},
           "protocol_cpu_s": round(protocol_cpu, 1)}
    print(f"iterate: {out['iterate_ms']:.3f} ms (median over robots, CPU); bytes per iteration "
          f"{out['bytes_per_iteration']:.0f} (last step), {out['bytes_per_iteration_protocol']:.0f} (protocol)")
    out |= zenoh_rounds(ds, config, wire, a.robot, run, a.passes)
    print(f"round over Zenoh: {out['round_ms']:.3f} ms median (receive {out['round_receive_cpu_ms']:.3f}, "
          f"iterate {out['round_iterate_cpu_ms']:.3f}, encode {out['round_encode_cpu_ms']:.3f}, "
          f"send {out['round_send_cpu_ms']:.3f} ms CPU)")
    print(json.dumps(out))


if __name__ == "__main__":
    main()
