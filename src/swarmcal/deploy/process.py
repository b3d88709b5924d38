"""One robot as its own process: replay its log as if live, iterate, exchange messages over Zenoh.

The replay is progress-driven by default: the robot closes a step once it has had its iterations
(``SolverConfig.iters_per_step``, then until it converges, :meth:`RobotNode.step_finished`) and its
peers have had theirs (:class:`Pacer`: each says so in a pace batch; one not heard from within
``pace_seconds`` is not waited for), and takes the next, as the in-process team closes a step once
the whole team has converged on it; with ``steps_per_second`` it follows the wall clock instead, as
a robot in the field does, and says so when it falls behind (a step due before the previous one had
its iterations).

Membership comes from Zenoh liveliness tokens (``swarmcal/<team>/alive/<id>``): a peer
whose token vanishes has its inter-robot edges cut at once (its batches are dropped and
none are sent to it; the last messages stand, as with a communication failure), and
restored when it returns, when it is sent every record at once (it may have restarted
from a state older than what it had received; the same when a partition heals). A peer never seen is not waited for,
except at a fresh start: before its first step a robot waits up to ``assemble_seconds`` for every
robot of the roster to be alive (:func:`assemble`), so that no robot takes its first steps before its
peers are linked (the in-process team starts them together); one still missing then is named on stderr.
After its replay a robot iterates on (:class:`~swarmcal.deploy.node.FinalPhase`: blocks of
its own iterations until the remaining move of its own poses is below ``SolverConfig.final_tol``,
at most ``final_iters``), then it is done (``swarmcal/<team>/done/<id>``). It keeps iterating
while a peer that is alive is not done, and for ``settle_seconds`` after the last one is (then
only on news), so the team settles together; it gives up on a peer not done after
``linger_seconds`` without a batch from one. Then, with ``SolverConfig.covariance == "pam"`` (the
default), the robots alive run the covariance phase together (:func:`covariance_phase`: Perturb-and-MAP
over the links); a robot whose phase gives up writes the "local" covariances and says why. With
a sliding window those are the window lanes' (:class:`~swarmcal.deploy.pam.PhaseLanes`), and every
step ends with their phase (:func:`lane_phase`): there, and only there, a robot waits for its peers
to end the same step.

With ``state_dir`` the robot writes its whole state (:mod:`swarmcal.deploy.state`)
every ``state_every`` steps and at exit, and resumes from it on start: the replay
continues from the step after the saved one. An unusable state file is refused with a
message on stderr, set aside, and the robot starts from its log.
"""

from __future__ import annotations

import collections
import dataclasses
import json
import math
import os
import signal
import sys
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from swarmcal.deploy import source as source_io
from swarmcal.deploy import state as state_file
from swarmcal.deploy.node import FinalPhase, RobotNode, four_variable_bytes

from swarmcal.io import versioned
from swarmcal.team import SolverConfig

SAMPLE_PERIOD_S = 1.0
#: a robot keeps at most this many samples (RSS, queue, step) and round times: a long run's
#: samples are thinned to every other one (and the period doubled), the round times are the last ones
MAX_SAMPLES = 4096
#: Seconds a robot whose lane phase was given up listens to the links before it runs it again.
REGROUP_SETTLE_S = 0.2
#: pause of a settled robot, every peer done, waiting for late news (it iterates only on news)
LINGER_PERIOD_S = 0.02


@dataclass
class RobotProcessConfig:
    """How one robot process runs: replay, settling, faults to inject, where to write.

    ``steps_per_second``: None for the progress-driven replay, else a wall-clock replay rate.
    ``tls_dir``: key folder (:mod:`swarmcal.deploy.security`): mutual TLS on ``tls/`` endpoints and
    Zenoh access control from the roster; ``roster``: roster file (default: the dataset's robots).
    ``partition`` peers are cut for ``partition_seconds`` from the first of their batches dropped;
    ``control``: a JSON file ``{"cut": [ids]}`` re-read when it changes, the peers to cut now
    (how ``swarm`` injects partitions). The robot writes ``out/started`` after its first iteration.
    ``final_threshold``: the wire's change threshold in the final iterations (0: every record every
    iteration; None: the wire's own, :class:`~swarmcal.deploy.node.WireConfig`).
    ``pam_timeout``: seconds the covariance phase waits for a member's batch before it gives up
    (:class:`~swarmcal.deploy.pam.PamPhase`); ``pam_attempts``: phases at most, when members leave
    during one; ``pam_regroup_seconds``: how long a robot whose phase was given up waits to see a
    member go before it runs the phase again without it. ``assemble_seconds``: how long a fresh robot
    waits for the roster's robots before its first step (0: not at all). ``pace_seconds``: how long
    a robot that has had a step's iterations waits for its peers to have had theirs (:class:`Pacer`;
    0: it does not wait).
    """

    dataset: Path
    robot_id: str
    out: Path
    connect: list[str] = field(default_factory=list)
    listen: list[str] = field(default_factory=list)
    team: str = "default"
    steps_per_second: float | None = None
    settle_seconds: float = 3.0
    linger_seconds: float = 60.0
    iteration_period: float = 0.002
    drop_probability: float = 0.0
    start_delay: float = 0.0
    partition: list[str] = field(default_factory=list)
    partition_seconds: float = 0.0
    control: Path | None = None
    tls_dir: Path | None = None
    roster: Path | None = None
    state_dir: Path | None = None
    state_every: int = 1
    assemble_seconds: float = 30.0
    pace_seconds: float = 2.0
    format: str | None = None
    steps: int | None = None
    final_threshold: float | None = None
    pam_timeout: float = 30.0
    pam_attempts: int = 3
    pam_regroup_seconds: float = 5.0


def write_solver_config(config: SolverConfig, path: Path) -> Path:
    """Write ``config`` as JSON (every field), for ``swarmcal robot --solver-config``."""
    Path(path).write_text(json.dumps(dataclasses.asdict(config), indent=2) + "\n")
    return Path(path)


def read_solver_config(path: Path, kind: type[SolverConfig] = SolverConfig) -> SolverConfig:
    """The ``kind`` (:class:`SolverConfig` or a subclass) of a JSON file written by
    :func:`write_solver_config` (ValueError if bad)."""
    try:
        raw = json.loads(Path(path).read_text())
    except (OSError, ValueError) as exc:
        raise ValueError(f"{path}: cannot read the solver configuration ({exc})") from None
    fields = {f.name: f for f in dataclasses.fields(kind)}
    if not isinstance(raw, dict) or set(raw) != set(fields):
        got = set(raw) if isinstance(raw, dict) else set()
        raise ValueError(f"{path}: the solver configuration must have exactly the fields of SolverConfig "
                         f"(missing {sorted(set(fields) - got)}, unknown {sorted(got - set(fields))})")
    default = kind()
    for name, value in raw.items():
        want = type(getattr(default, name))   # a None default (window) takes an int or None
        allowed = {bool: (bool,), int: (int,), float: (int, float), str: (str,), type(None): (int, float, list, type(None))}[want]
        if type(value) not in allowed:
            raise ValueError(f"{path}: {name} is {value!r}, want a {want.__name__}")
    try:
        return kind(**raw)
    except ValueError as exc:
        raise ValueError(f"{path}: {exc}") from None


class Membership:
    """Who is on the team now, from the peers' ``alive`` and ``done`` tokens.

    ``left``: peers seen alive whose token has gone since (their edges are cut);
    ``events``: joins and leaves, ``{"robot", "event", "t_s", "time"}`` (``t_s`` from ``start``);
    ``finished_since``: the time (Unix s) since which every peer alive is done (its replay and its final
    iterations over), None while one is not.
    """

    def __init__(self, start: float) -> None:
        self.start = start
        self.alive: set[str] = set()
        self.left: set[str] = set()
        self.done: set[str] = set()
        self.events: list[dict] = []
        self.finished_since: float | None = start

    def update(self, events) -> None:
        """Apply :class:`~swarmcal.deploy.transport.Presence` events."""
        events = list(events)
        self._apply(events)
        if not self.peers_finished():
            self.finished_since = None
        elif self.finished_since is None:
            self.finished_since = max((ev.time for ev in events), default=time.time())

    def _apply(self, events: list) -> None:
        for ev in events:
            if ev.what == "done":
                (self.done.add if ev.present else self.done.discard)(ev.robot)
                continue
            if ev.present:
                self.alive.add(ev.robot)
                self.left.discard(ev.robot)
            elif ev.robot in self.alive:
                self.alive.discard(ev.robot)
                self.left.add(ev.robot)
            else:
                continue
            self.events.append({"robot": ev.robot, "event": "join" if ev.present else "leave",
                                "t_s": round(ev.time - self.start, 3), "time": ev.time})

    def peers_finished(self) -> bool:
        """Whether every peer alive now is done."""
        return self.alive <= self.done

    def replaying(self, robot: str) -> bool:
        """Whether ``robot`` is alive and not done (replaying or in its final iterations)."""
        return robot in self.alive and robot not in self.done

    def settled(self, seconds: float, now: float | None = None) -> bool:
        """Whether every peer alive has been done for ``seconds`` at least (``now``: Unix s)."""
        return self.finished_since is not None and (time.time() if now is None else now) >= self.finished_since + seconds


def newest_batches(received: list[tuple[str, bytes]]) -> tuple[list[tuple[str, bytes]], int]:
    """The newest payload per sender and header (schema version and kind bytes), and how many older
    ones it supersedes. A robot applies every batch it received (with the changed-only wire an older
    batch holds records a newer one lacks; of an edge's messages the newest stands,
    :meth:`RobotNode.receive_many`) and counts the superseded ones (``superseded_batches``: how far
    behind it fell); applying the newest only, as robots did, lost those records until their next
    change or refresh."""
    newest = {(sender, bytes(payload[4:6])): (sender, payload) for sender, payload in received}
    return list(newest.values()), len(received) - len(newest)


class Control:
    """The peers to cut now, from a JSON file ``{"cut": [ids]}`` read again when it changes (None: none)."""

    def __init__(self, path: Path | None) -> None:
        self.path, self.stamp, self.peers = path, None, set()

    def cut(self) -> set[str]:
        try:
            stamp = os.stat(self.path).st_mtime_ns
            if stamp != self.stamp:
                self.peers = set(json.loads(Path(self.path).read_text())["cut"])
                self.stamp = stamp
        except (OSError, ValueError, KeyError, TypeError):
            pass  # absent or being written: the last cut stands
        return self.peers


class Samples:
    """The robot's resident set size, receive queue and step every ``period`` s, in bounded memory:
    past :data:`MAX_SAMPLES` rows every other row is dropped and the period doubled."""

    def __init__(self, start: float, period: float = SAMPLE_PERIOD_S) -> None:
        self.start, self.period, self.next = start, period, start
        self.rows: list[list] = []

    def take(self, now: float, queue: int, steps: int) -> None:
        """Sample now if a sample is due (``now``: monotonic s)."""
        if now < self.next:
            return
        self.rows.append([round(now - self.start, 2), rss_mib(), queue, steps])
        if len(self.rows) >= MAX_SAMPLES:
            self.rows = self.rows[::2]
            self.period *= 2
        self.next = self.start + self.period * (int((now - self.start) / self.period) + 1)


def rss_mib() -> float | None:
    """This process's resident set size, MiB (None where /proc is not there)."""
    try:
        with open("/proc/self/statm") as f:
            return int(f.read().split()[1]) * os.sysconf("SC_PAGE_SIZE") / 2**20
    except (OSError, ValueError, IndexError):
        return None


def _resume(node: RobotNode, directory: Path, robot: str) -> dict:
    """Restore ``node`` from ``directory`` if a usable state is there; what happened, for the stats."""
    try:
        found = state_file.read_state(directory)
        if found is None:
            return {"resumed_from_step": None}
        node.restore(*found, source=str(directory / state_file.STATE_FILE))
    except state_file.StateError as exc:
        moved = state_file.set_aside(directory)
        print(f"swarmcal robot {robot}: {exc}; moved it to {moved}, starting from the log", file=sys.stderr)
        return {"resumed_from_step": None, "rejected": str(exc), "set_aside": str(moved)}
    print(f"swarmcal robot {robot}: resumed from {directory} at step {node.steps_added}", file=sys.stderr)
    return {"resumed_from_step": node.steps_added}


def run_robot(cfg: RobotProcessConfig, solver: SolverConfig) -> dict:
    """One robot's process: replay its log, iterate continuously, exchange messages over Zenoh.

    Waits for its peers only at a fresh start (:func:`assemble`) and to close a step with them
    (:class:`Pacer`, bounded). Writes its estimate (spec format, its own rows)
    and ``stats.json`` into ``cfg.out`` when the replay and settling end, on SIGINT/SIGTERM,
    and answers the Zenoh query ``swarmcal/<team>/<id>/estimate`` with its current estimate (JSON).
    """
    from swarmcal.deploy import security
    from swarmcal.deploy.transport import ZenohTransport

    fmt = cfg.format or source_io.detect_format(cfg.dataset)
    source = source_io.load(cfg.dataset, cfg.robot_id, solver, fmt, cfg.steps)
    if cfg.state_every < 1:
        raise ValueError(f"--state-every must be at least 1, got {cfg.state_every}")
    if cfg.steps_per_second is not None and not cfg.steps_per_second > 0:
        raise ValueError(f"--rate must be positive, got {cfg.steps_per_second}")
    if cfg.final_threshold is not None and not cfg.final_threshold >= 0:
        raise ValueError(f"--final-threshold must be >= 0, got {cfg.final_threshold}")
    roster = security.read_roster(cfg.roster) if cfg.roster else security.make_roster(cfg.team, source.robots)
    if roster.team != cfg.team or cfg.robot_id not in roster.robots:
        raise ValueError(f"robot {cfg.robot_id!r} of team {cfg.team!r} is not on the roster {cfg.roster} "
                         f"(team {roster.team!r})")
    tls, acl = None, None
    if cfg.tls_dir is not None:
        plain = [ep for ep in cfg.connect + cfg.listen if not ep.startswith("tls/")]
        if plain:
            raise ValueError(f"with TLS every endpoint must be tls/...: {', '.join(plain)}")
        tls, acl = security.secure_link(cfg.tls_dir, cfg.team, cfg.robot_id, roster.robots)
        roster.check_certificate(cfg.robot_id, Path(tls.certificate))
    node = RobotNode(source, cfg.robot_id, solver, cfg.drop_probability, roster=roster.robots)
    resumed = _resume(node, cfg.state_dir, cfg.robot_id) if cfg.state_dir is not None else {}
    stop = {"now": False}

    def on_signal(signum, frame):
        stop["now"] = True

    signal.signal(signal.SIGINT, on_signal)
    signal.signal(signal.SIGTERM, on_signal)
    link = ZenohTransport(cfg.robot_id, team=cfg.team, connect=cfg.connect, listen=cfg.listen, tls=tls,
                          extra_config=acl)
    link.serve("estimate", lambda _: json.dumps(source_io.estimate_json(node)).encode())
    time.sleep(cfg.start_delay)
    start, wall_start = time.monotonic(), time.time()
    members = Membership(wall_start)
    link.watch("alive")
    link.watch("done")
    link.announce("alive")
    assembled = assemble(node, link, members, cfg.assemble_seconds if not node.steps_added else 0.0, stop)
    start, wall_start = time.monotonic(), time.time()   # the replay's clock starts with the team
    pacer = Pacer(node, link, members, cfg.pace_seconds) if cfg.steps_per_second is None and cfg.pace_seconds > 0 \
        else None
    replay = Replay(node, cfg.steps_per_second, start,
                    None if node.lanes is None else lambda: lane_phase(node, link, members, cfg, stop), pacer)
    saver = StateSaver(node, cfg.state_dir, cfg.state_every)
    partitioned = set(cfg.partition)
    control = Control(cfg.control)
    up = False
    cut_at = None  # without --control, the partition lasts partition_seconds from the first drop
    done_at = news = final = replayed_at = None
    round_times, superseded_batches, cuts = collections.deque(maxlen=MAX_SAMPLES), 0, []
    samples = Samples(start)
    try:
        while not stop["now"]:
            now = time.monotonic()
            members.update(link.presence())
            if cfg.control is not None:
                cut = control.cut()
                if cut != partitioned:
                    cuts.append({"cut": sorted(cut), "t_s": round(now - start, 3)})
                partitioned = cut
            elif partitioned and cut_at is not None and now >= cut_at + cfg.partition_seconds:
                partitioned = set()  # the partition heals
            blocked = partitioned | members.left
            if node.blocked - blocked:   # peers back, or a cut healed: send them every record
                node.resend(node.blocked - blocked)   # (it may have restarted from an older state)
            node.blocked = blocked
            replay.advance(now, saver)
            if pacer is not None and replay.finished():
                pacer.replayed(now)
            if final is None and replay.finished():   # the replay is over: the final iterations
                replayed_at = now
                saver.save()
                final = FinalPhase(node)
                if cfg.final_threshold is not None:
                    node.wire = dataclasses.replace(node.wire, threshold=cfg.final_threshold)
            if done_at is None and final is not None and final.finished():
                done_at = news = now   # converged (or out of final iterations): done
                link.announce("done")
            lingering = done_at is not None and now >= done_at + cfg.settle_seconds
            # stay while a peer is replaying or converging and for settle_seconds after (the team
            # settles together), giving up after linger_seconds without news from a peer not done
            if lingering and (members.settled(cfg.settle_seconds)
                              or now >= max(news, done_at + cfg.settle_seconds) + cfg.linger_seconds):
                break
            samples.take(now, link.backlog, node.steps_added)
            r0 = time.perf_counter()
            batches = link.receive()   # every one: a changed-only batch may hold records a later one lacks
            superseded_batches += newest_batches(batches)[1]
            # settled with every peer done: answer late batches, no more. While a peer is not done
            # keep iterating: a robot that stops freezes its side of the messages, slowing the others
            if lingering and not batches and members.peers_finished():
                time.sleep(LINGER_PERIOD_S)
                continue
            for sender, payload in batches:
                if cut_at is None and sender in partitioned:
                    cut_at = time.monotonic()
                if done_at is not None and members.replaying(sender):
                    news = time.monotonic()
                node.receive(sender, payload)
            if node.steps_added:
                node.iterate()
                if not up:   # the first iteration is done: the robot is up
                    cfg.out.mkdir(parents=True, exist_ok=True)
                    (cfg.out / "started").write_text(f"{time.time()}\n")
                    up = True
                for receiver, payload in node.outgoing(time.time_ns()):
                    if receiver in node.blocked:
                        continue
                    link.send(receiver, payload)
                    node.stats.batches_sent += 1
                    node.stats.bytes_sent += len(payload)
            round_times.append(time.perf_counter() - r0)
            time.sleep(cfg.iteration_period)
        if not stop["now"] and node.ds is not None and solver.covariance == "pam" and node.steps_added == node.steps:
            covariance_phase(node, link, members, cfg, stop)
        elif node.ds is None and solver.covariance == "pam":   # MR.CLAM: the per-step covariances it recorded
            node.covariance_cost = {"method": node.covariance, "requested": "pam",
                                    "reason": "MR.CLAM robots record their per-step local covariances; the "
                                              "covariance phase runs for a dataset's robots"}
            print(f"swarmcal robot {node.id}: {node.covariance_cost['reason']}: writing {node.covariance}",
                  file=sys.stderr)
    finally:
        replay.interrupt()
        saver.save()
        cfg.out.mkdir(parents=True, exist_ok=True)
        source_io.write_robot(node, cfg.out)
        stats = {
            "robot": cfg.robot_id, **node.stats.__dict__,
            "wall_s": time.monotonic() - start, "steps_added": node.steps_added,
            "round_ms_median": 1e3 * float(np.median(round_times)) if round_times else None,
            "bytes_per_iteration_restructured": node.stats.bytes_sent / max(node.stats.iterations, 1),
            "bytes_per_iteration_four_variable": four_variable_bytes(node),
            "transport": link.stats.__dict__, "superseded_batches": superseded_batches,
            "replay": replay.report(), "pace": None if pacer is None else pacer.report(), "final": None if final is None else {**final.report(), "wire_threshold": node.wire.threshold},
            "replay_s": None if replayed_at is None else round(replayed_at - start, 3),
            "done_s": None if done_at is None else round(done_at - start, 3),
            "membership": members.events, "assembled": assembled, "cuts": cuts,
            "state": {**resumed, **saver.report()},
            "covariance": getattr(node, "covariance_cost", None),
            "lane_phases_given_up": node.lane_fallbacks[-MAX_SAMPLES:],
            "solver": dataclasses.asdict(solver), "start_time": wall_start,
            "samples": {"columns": ["t_s", "rss_mib", "receive_queue", "steps_added"], "rows": samples.rows,
                        "period_s": samples.period},
        }
        (cfg.out / "stats.json").write_text(json.dumps(versioned(stats), indent=2, default=str) + "\n")
        link.close()
    return stats


def assemble(node: RobotNode, link, members: Membership, seconds: float, stop: dict) -> dict:
    """Wait up to ``seconds`` until every robot of the node's roster is alive (its liveliness token
    seen); ``{"waited_s", "missing"}``, the robots not seen named on stderr."""
    t0 = time.monotonic()
    while seconds > 0 and not stop["now"]:
        members.update(link.presence())
        missing = node.roster - members.alive - {node.id}
        if not missing or time.monotonic() >= t0 + seconds:
            break
        time.sleep(0.02)
    missing = sorted(node.roster - members.alive - {node.id}) if seconds > 0 else []
    if missing:
        print(f"swarmcal robot {node.id}: starting without {', '.join(missing)} (not seen in {seconds:g} s)",
              file=sys.stderr)
    return {"waited_s": round(time.monotonic() - t0, 3), "missing": missing}


def covariance_phase(node: RobotNode, link, members: Membership, cfg: RobotProcessConfig, stop: dict) -> None:
    """The team's Perturb-and-MAP over the links (:class:`~swarmcal.deploy.pam.PamPhase`, with the node's
    window lanes if it has them), its members this robot and the peers alive on the roster; ``node.pam``
    holds it (its covariances, or why it gave up and the estimate keeps "local"). See :func:`run_phase`."""
    from swarmcal.deploy.pam import PamPhase

    def begin(alive: list[str]) -> PamPhase:
        node.pam = PamPhase(node, alive, timeout=cfg.pam_timeout, lanes=node.lanes)
        return node.pam

    node.pam = run_phase(node, link, members, cfg, stop, begin, "covariance phase")
    if node.pam.fallback is not None:
        print(f"swarmcal robot {node.id}: covariance phase given up ({node.pam.fallback}); writing the local "
              "covariances", file=sys.stderr)


def lane_phase(node: RobotNode, link, members: Membership, cfg: RobotProcessConfig, stop: dict) -> None:
    """The window lanes' phase of the step that ends now (:meth:`RobotNode.lane_phase`), with the peers
    alive (:func:`run_phase`): it waits for them to end the same step. Given up, the step records the
    ``local`` covariances and its marginalisation carries no lanes (``stats.json`` counts it)."""
    phase = run_phase(node, link, members, cfg, stop, lambda alive: node.lane_phase(alive, cfg.pam_timeout),
                      "lane phase", node.ahead)
    node.stats.count("lane phase given up" if phase.fallback else "lane phase")
    if phase.fallback:
        node.lane_fallbacks.append({"step": node.steps_added - 1, "reason": phase.fallback})
        print(f"swarmcal robot {node.id}: lane phase of step {node.steps_added - 1} given up ({phase.fallback}); "
              "it records the local covariances", file=sys.stderr)


def run_phase(node: RobotNode, link, members: Membership, cfg: RobotProcessConfig, stop: dict, begin,
              what: str, excluded: Callable[[], set[str]] = set):
    """Run the phase ``begin(members alive)`` gives, the members this robot and the peers alive on the
    roster (less ``excluded()``: for a lane phase the peers past its step, :meth:`RobotNode.ahead`),
    polling the link until it ends; a stop request gives it up. A phase given up while a member
    left is run again without it (:meth:`PamPhase.regroup`), up to ``cfg.pam_attempts`` phases: the robot
    waits up to ``cfg.pam_regroup_seconds`` to see the member go. A lane phase given up is run again
    with the robots alive a moment later (:data:`REGROUP_SETTLE_S`: members that began at different
    times may not have seen each other), at once and without them where members ran its step without
    this robot (:attr:`PamPhase.out_of_step`). Returns the last phase."""
    def alive() -> set[str]:
        return ((members.alive - members.left) & (node.roster - excluded())) | {node.id}

    def departed(phase: PamPhase) -> set[str]:
        return {node.robots[m] for m in phase.members} - alive()

    def exchange(phase: PamPhase | None) -> bool:
        """One pass over the link: presence, the batches in (to the node), the phase's out; whether any moved."""
        members.update(link.presence())
        batches = link.receive()
        for sender, payload in batches:
            node.receive(sender, payload)
        out = [] if phase is None else phase.poll()
        for receiver, payload in out:
            if receiver not in node.blocked:
                link.send(receiver, payload)
        return bool(batches or out)

    phase = begin(sorted(alive()))
    while True:
        while not phase.finished:
            if stop["now"]:
                phase.abort("the robot was told to stop")
            phase.gone(members.left)
            if not exchange(phase) and not phase.finished:
                time.sleep(cfg.iteration_period)
        if phase.fallback is None or stop["now"] or phase.attempt + 1 >= cfg.pam_attempts:
            break
        if phase.out_of_step or what == "lane phase":   # (robots that began it before they saw each other
            settle = time.monotonic() + REGROUP_SETTLE_S   # disagree on its members: all regroup, a moment later)
            while not phase.out_of_step and time.monotonic() < settle:
                if not exchange(None):
                    time.sleep(cfg.iteration_period)
            print(f"swarmcal robot {node.id}: {what} given up ({phase.fallback}); again", file=sys.stderr)
            phase = phase.regroup(sorted(alive() - set(phase.out_of_step)))
            continue
        deadline = time.monotonic() + cfg.pam_regroup_seconds
        while not departed(phase) and time.monotonic() < deadline:
            if not exchange(None):
                time.sleep(cfg.iteration_period)
        if not departed(phase):
            break   # no member left: it gave up for another reason
        print(f"swarmcal robot {node.id}: {what} given up ({phase.fallback}); again without "
              f"{', '.join(sorted(departed(phase)))}", file=sys.stderr)
        phase = phase.regroup(sorted(alive()))
    return phase


class Pacer:
    """Closes each step with the team (the progress-driven replay): a robot that has had a step's
    iterations says so to its peers (a pace batch, again every :data:`PACE_RESEND_S` while it waits) and
    closes the step once every peer alive, not cut, has said the same of it, or ``seconds`` after it was
    ready (a peer that fell behind, restarted, or whose batches are lost: it is not waited for then)."""

    def __init__(self, node: RobotNode, link, members: Membership, seconds: float) -> None:
        self.node, self.link, self.members, self.seconds = node, link, members, seconds
        self.step, self.since, self.sent_at = -1, 0.0, -math.inf
        self.waited_s, self.steps_waited, self.timeouts = 0.0, 0, 0

    def _peers(self) -> set[str]:
        node = self.node
        return (self.members.alive - self.members.left - node.blocked) & node.roster - {node.id}

    def _say(self, steps: int, now: float) -> None:
        for receiver, payload in self.node.pace(steps, self._peers(), time.time_ns()):
            self.link.send(receiver, payload)
            self.node.stats.batches_sent += 1
            self.node.stats.bytes_sent += len(payload)
        self.sent_at = now

    def ready(self, steps: int, now: float) -> bool:
        """Whether the team has finished iterating ``steps`` steps (this robot has)."""
        node = self.node
        if steps != self.step:
            self.step, self.since, self.sent_at = steps, now, -math.inf
        if now >= self.sent_at + PACE_RESEND_S:
            self._say(steps, now)
        behind = node.behind(steps, self._peers())
        timed_out = bool(behind) and now >= self.since + self.seconds
        if behind and not timed_out:
            return False
        self.timeouts += timed_out
        if now > self.since:
            self.waited_s += now - self.since
            self.steps_waited += 1
        return True

    def replayed(self, now: float) -> None:
        """The replay is over: say so now and then (every :data:`PACE_DONE_RESEND_S`), so that a peer
        still replaying (one restarted from an older state) does not wait for this robot."""
        if self.step != self.node.steps:
            self.step, self.sent_at = self.node.steps, -math.inf
        if now >= self.sent_at + PACE_DONE_RESEND_S:
            self._say(self.node.steps, now)

    def report(self) -> dict:
        """For ``stats.json``: the seconds spent waiting for peers, the steps that waited, the steps that
        gave up on one."""
        return {"seconds": self.seconds, "waited_s": round(self.waited_s, 3), "steps_waited": self.steps_waited,
                "timeouts": self.timeouts}


#: how often a robot waiting for its peers to finish a step says again that it has (a pace batch lost)
PACE_RESEND_S = 0.25
#: how often a robot whose replay is over says so (to peers still replaying)
PACE_DONE_RESEND_S = 1.0


class Replay:
    """When the node takes its next step: after its iterations (progress-driven; with a ``pacer``, once
    its peers have had theirs too) or on the wall clock; ``before_done``: run as each step ends, before
    the node records it (the window lanes' phase)."""

    def __init__(self, node: RobotNode, steps_per_second: float | None, start: float,
                 before_done: Callable[[], None] | None = None, pacer: Pacer | None = None) -> None:
        self.node, self.rate, self.start, self.before_done = node, steps_per_second, start, before_done
        self.pacer = pacer
        self.first = node.steps_added                  # a resumed robot goes on from here
        self.open: int | None = None                   # the step taking its iterations now
        self.iterations_at_step = node.stats.iterations
        self.behind_steps = 0
        self.fewest_iterations: int | None = None

    def _iterations(self) -> int:
        return self.node.stats.iterations - self.iterations_at_step

    def finished(self) -> bool:
        """The whole log is in the graph and the last step had its iterations (or its time)."""
        return self.node.steps_added == self.node.steps and self.open is None

    def advance(self, now: float, saver: StateSaver) -> None:
        """Close the current step once it has had its iterations (or the next is due) and add the next."""
        node = self.node
        while self.open is not None or node.steps_added < node.steps:
            if self.rate is None or node.steps_added == node.steps:
                if self.open is not None and not node.step_finished(self._iterations()) and (
                        self.rate is None or not self._due(now)):
                    return
                if self.open is not None and self.pacer is not None and not self.pacer.ready(self.open + 1, now):
                    return
            elif not self._due(now):
                return
            if self.open is not None:
                self._close(saver)
            if node.steps_added < node.steps:
                node.add_step(node.steps_added)
                self.open = node.steps_added - 1
                self.iterations_at_step = node.stats.iterations

    def _due(self, now: float) -> bool:
        """Whether the wall clock has reached the next step (the end of the last one)."""
        return now >= self.start + (self.node.steps_added - self.first) / self.rate

    def _close(self, saver: StateSaver) -> None:
        done, k = self._iterations(), self.node.config.iters_per_step
        self.fewest_iterations = done if self.fewest_iterations is None else min(self.fewest_iterations, done)
        if done < k:
            if not self.behind_steps:
                print(f"swarmcal robot {self.node.id}: falling behind the wall-clock replay: step {self.open} "
                      f"had {done} of its {k} iterations when the next one was due", file=sys.stderr)
            self.behind_steps += 1
        if self.before_done is not None:   # the window lanes' phase of the step
            self.before_done()
        self.node.step_done(self.open, done)
        self.open = None
        saver.step_done()

    def interrupt(self) -> None:
        """The process is told to stop: the current step ends with the iterations it had."""
        if self.open is not None:
            self.node.step_done(self.open, self._iterations())
            self.open = None

    def report(self) -> dict:
        """For ``stats.json``: the mode and, on the wall clock, how far the robot fell behind."""
        out = {"mode": "progress" if self.rate is None else "wall-clock", "steps_per_second": self.rate,
               "first_step": self.first, "fewest_iterations_per_step": self.fewest_iterations,
               "behind_steps": self.behind_steps}
        if self.behind_steps:
            print(f"swarmcal robot {self.node.id}: {self.behind_steps} steps had fewer than their "
                  f"{self.node.config.iters_per_step} iterations (fewest: {self.fewest_iterations}); "
                  "lower --rate or drop it for the progress-driven replay", file=sys.stderr)
        return out


class StateSaver:
    """Writes the node's state every ``every`` completed steps and on :meth:`save` (no-op without a folder)."""

    def __init__(self, node: RobotNode, directory: Path | None, every: int) -> None:
        self.node, self.directory, self.every = node, directory, every
        self.saves, self.saved_step, self.write_s = 0, None, 0.0

    def step_done(self) -> None:
        """The node completed its latest step: save if that makes ``every`` steps."""
        if self.node.steps_added % self.every == 0:
            self.save()

    def save(self) -> None:
        if self.directory is None or self.saved_step == (self.node.steps_added, self.node.stats.iterations):
            return
        t0 = time.perf_counter()
        state_file.write_state(self.directory, *self.node.state())
        self.write_s += time.perf_counter() - t0
        self.saves += 1
        self.saved_step = (self.node.steps_added, self.node.stats.iterations)

    def report(self) -> dict:
        if self.directory is None:
            return {}
        return {"dir": str(self.directory), "saves": self.saves, "write_s": round(self.write_s, 3),
                "last_saved_steps": None if self.saved_step is None else self.saved_step[0]}
