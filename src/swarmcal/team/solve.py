"""The one solve driver: step a team through its log (incremental, windowed or batch) and record
the three outputs, filter, lagged and smoothed."""

from __future__ import annotations

import os
import time
from dataclasses import dataclass
from typing import Callable, Protocol

import numpy as np

from swarmcal.gbp.linalg import spd_inverse
from swarmcal.marginals import Marginals, WindowLanes, lane_covariance, local_joint, method_marginals
from swarmcal.team.config import OUTPUTS, Output, SolverConfig
from swarmcal.team.graph import TeamGraph


class SteppedTeam(Protocol):
    """A :class:`~swarmcal.team.graph.TeamGraph` that knows how to add its own steps from its source."""

    def add_step(self, k: int) -> None: ...


def rss_mib() -> float:
    """Current resident set size of this process (MiB)."""
    try:
        with open("/proc/self/statm") as f:
            return int(f.read().split()[1]) * os.sysconf("SC_PAGE_SIZE") / 2**20
    except OSError:
        return float("nan")


@dataclass
class Run:
    """What a solve recorded, per local robot and step: ``T_WB`` ``(n, K, *G)`` right after the
    step's iterations (``filter``), when it left the window or at the end (``lagged``), and the
    whole log smoothed at the end (``smoothed``; None where the window kept no conditionals),
    with the covariances ``(n, K, dof, dof)`` (right tangent) of each (:class:`Recorder`: the
    configured method's or the beliefs; the smoothed ones carried back through the conditionals,
    :meth:`~swarmcal.team.graph.TeamGraph.smoothed_covariance`, or the lanes' own, :class:`Recorder`); per step:
    ``iterations``, ``step_time_s``, ``rss_mib``; ``covariance_s``: CPU time of the recorded covariances,
    ``covariance_bytes``: what each robot sent for them (mean over robots, summed over the steps);
    ``marginals``: the window lanes' covariances at the end, for the final estimate (else None)."""

    filter: np.ndarray
    lagged: np.ndarray
    smoothed: np.ndarray | None
    filter_cov: np.ndarray
    lagged_cov: np.ndarray
    iterations: np.ndarray
    step_time_s: np.ndarray
    rss_mib: np.ndarray
    wall_time_s: float
    covariance_s: float = 0.0
    covariance_bytes: float = 0.0
    smoothed_cov: np.ndarray | None = None
    marginals: Marginals | None = None

    def poses(self, output: Output) -> np.ndarray:
        """The trajectory ``(n, K, *G)`` of ``output``."""
        poses = {"filter": self.filter, "lagged": self.lagged, "smoothed": self.smoothed}[output]
        if poses is None:
            raise ValueError("no smoothed trajectory: the window kept no conditionals "
                             "(output 'smoothed' with joint marginalisation keeps them)")
        return poses

    def covariance(self, output: Output) -> np.ndarray:
        """Covariances ``(n, K, dof, dof)`` for ``output``'s poses (the smoothed ones where they were
        computed, else the lagged ones: a step's covariance when it left the window)."""
        if output == "smoothed" and self.smoothed_cov is not None:
            return self.smoothed_cov
        return self.filter_cov if output == "filter" else self.lagged_cov


class Recorder:
    """Steps a team through its log and records the outputs: :meth:`enter` each step (the oldest
    leaves the window first), iterate, :meth:`done` it; :meth:`result` at any time.

    The recorded covariances are ``covariance``'s (default ``config.covariance``,
    :mod:`swarmcal.marginals`) of the graph as it is when a step is recorded, wherever a recorded
    step is no longer the graph's at the end (a window, or the filter output); otherwise, and for
    "beliefs", the GBP beliefs (the final covariances then come from
    :func:`~swarmcal.marginals.team_covariance`). ``outputs``: the outputs whose covariances are the
    method's (default all three); the others record the beliefs' (the smoothed covariances need the
    method's only for the window at the end, the lagged ones at each leaving step, the filter ones at
    each step's end). ``covariance_s``: CPU time spent on them; ``covariance_bytes``: the bytes a robot
    sent for them (mean over robots).

    "pam" in a window that carries lanes (:attr:`~swarmcal.team.graph.TeamGraph.carries_lanes`) runs the
    window's lanes (:class:`~swarmcal.marginals.WindowLanes`): solved at every step that leaves, whatever
    the outputs, and carried past the window by its marginalisation, so that they stay the windowed
    estimator's own; the smoothed covariances are then the lanes' back-substituted through the
    conditionals. Elsewhere (landmarks: MR.CLAM) "pam" is Perturb-and-MAP on the window's graph.
    ``lanes``: the window lanes to run (default in-process ones; a robot node's are solved by the team
    over its links, :class:`~swarmcal.deploy.pam.PhaseLanes`)."""

    def __init__(self, team: TeamGraph, steps: int, config: SolverConfig, covariance: str | None = None,
                 outputs: tuple[Output, ...] | None = None, lanes: WindowLanes | None = None) -> None:
        self.team, self.config, self.steps = team, config, steps
        method = config.covariance if covariance is None else covariance
        self.method = method if config.window is not None or config.output == "filter" else "beliefs"
        self.outputs = frozenset(OUTPUTS if outputs is None else outputs)
        if not self.outputs <= set(OUTPUTS):
            raise ValueError(f"unknown outputs {sorted(self.outputs - set(OUTPUTS))}; expected {', '.join(OUTPUTS)}")
        self.covariance_s = self.covariance_bytes = 0.0
        self._memo: tuple = (None, set(), None)
        self.lanes = (lanes or WindowLanes(seed=config.seed) if self.method == "pam" and config.window is not None
                      and team.carries_lanes else None)
        self._lanes_result: Marginals | None = None
        n, shape, D = len(team.mine), tuple(team.group.param_shape), team.group.tangent_dim
        self.filter, self.lagged = np.full((n, steps) + shape, np.nan), np.full((n, steps) + shape, np.nan)
        self.filter_cov, self.lagged_cov = np.full((n, steps, D, D), np.nan), np.full((n, steps, D, D), np.nan)
        self.iterations = np.zeros(steps, dtype=np.int64)
        self.step_time_s, self.rss_mib = np.zeros(steps), np.zeros(steps)
        self.start = time.perf_counter()
        self._t0 = self.start

    def _record(self, k: int, poses: np.ndarray, cov: np.ndarray, outputs: set[Output], window: bool = False
                ) -> None:
        """Record step ``k`` into ``poses`` and ``cov``, the method's covariance where ``outputs`` (the outputs
        the record serves) meets :attr:`outputs`; ``window``: one of the window's records at the end."""
        team = self.team
        poses[:, k] = team.T_WB(k)
        st = team.graph.stores["T_WB"]
        rows = team.wb[team.mine, k]
        method = (self._method_covariance(k, window) if self.method != "beliefs" and outputs & self.outputs
                  else None)
        cov[:, k] = spd_inverse(st.belief_lam[rows], jitter=1e-12) if method is None else method[rows]

    def _method_covariance(self, k: int, window: bool = False) -> np.ndarray | None:
        """``T_WB`` covariances ``(n_store, dof, dof)`` of the graph now by :attr:`method`, valid at least
        for step ``k``'s rows (None where its system is singular: the beliefs are recorded). Once per graph
        state, for the steps recorded in it: ``k``, the newest (its filter record) and the oldest (its
        leaving record, at the next step); asked for another step in the same state, or for the
        ``window``'s records at the end, for every step in the window."""
        team = self.team
        key = (team.graph.iterations, team.steps_added, team.oldest)
        if self._memo[0] != key or k not in self._memo[1]:
            t0 = time.process_time()
            steps = ({k, team.oldest, team.steps_added - 1} if self._memo[0] != key and not window
                     else set(range(team.oldest, team.steps_added)) | {k})
            if self.lanes is not None:   # every variable's lanes: what the next marginalisation carries
                steps, res = set(range(team.oldest, team.steps_added)), self._solve_lanes()
            else:
                rows = {"T_WB": team.wb[team.mine][:, sorted(steps)].ravel()}
                res, _ = method_marginals(team.graph, self.method, ["T_WB"], self.config.seed, rows, team.comm.links)
            self._memo = (key, steps, None if res is None else res.cov["T_WB"])
            self.covariance_s += time.process_time() - t0
            if res is not None:
                self.covariance_bytes += float(res.extra_bytes.mean())
        return self._memo[2]

    def _solve_lanes(self) -> Marginals | None:
        """The window lanes at the graph's current point (None, and no lanes to carry, where singular)."""
        try:
            self._lanes_result = self.lanes.solve(self.team.graph, links=self.team.comm.links)
        except (np.linalg.LinAlgError, RuntimeError):
            self._lanes_result = self.lanes.steps = None
        return self._lanes_result

    def enter(self, k: int) -> None:
        """Step ``k`` enters: with a window of ``W`` steps, step ``k - W`` leaves first."""
        self._t0 = time.perf_counter()
        W = self.config.window
        if W is not None and k >= W:
            self._record(k - W, self.lagged, self.lagged_cov, {"lagged"})
            if self.lanes is not None:
                self._method_covariance(k - W)   # this point's lanes, whatever the outputs
            remap = self.team.marginalise_step(k - W, None if self.lanes is None else self.lanes.steps)
            if self.lanes is not None:
                self.lanes.remap(remap)
        self.team.add_step(k)

    def done(self, k: int, iterations: int) -> None:
        """Step ``k`` had its ``iterations``: its filter estimate."""
        self._record(k, self.filter, self.filter_cov, {"filter"})
        self.iterations[k] = iterations
        self.step_time_s[k], self.rss_mib[k] = time.perf_counter() - self._t0, rss_mib()

    _ARRAYS = ("filter", "lagged", "filter_cov", "lagged_cov", "iterations", "step_time_s", "rss_mib")

    def state(self) -> dict[str, np.ndarray]:
        """The recorded outputs (for a robot's crash-safe state)."""
        return {name: getattr(self, name) for name in self._ARRAYS}

    def load_state(self, arrays: dict[str, np.ndarray], bad) -> list:
        """Check :meth:`state`'s output against this recorder; the assignments to make."""
        plan = []
        for name in self._ARRAYS:
            a, like = arrays.get(name), getattr(self, name)
            if a is None or a.shape != like.shape or a.dtype != like.dtype:
                raise bad(f"recorded {name} is missing or misshapen")
            plan.append((self, name, a.copy()))
        return plan

    def result(self) -> Run:
        """The outputs so far: the steps still in the window at their current values, the smoothed
        trajectory back-substituted (steps not added yet are NaN)."""
        team = self.team
        if self.lanes is not None and team.steps_added:
            self._method_covariance(team.oldest, window=True)   # the final point's lanes, for the estimate too
        lagged, lagged_cov = self.lagged.copy(), self.lagged_cov.copy()
        for k in range(team.oldest, team.steps_added):   # (the smoothed covariances start from these)
            self._record(k, lagged, lagged_cov, {"lagged", "smoothed"}, window=True)
        smoothed = smoothed_cov = None
        if self.config.window is None or self.config.keeps_conditionals:
            smoothed = np.full_like(self.filter, np.nan)
            smoothed[:, : team.steps_added] = team.smoothed()
            smoothed_cov = lagged_cov.copy()
            if team.conditionals:   # (like the smoothed poses, not counted in covariance_s)
                smoothed_cov[:, : team.steps_added] = team.smoothed_covariance(
                    self._separator_joint(), lagged_cov[:, team.oldest:team.steps_added])
                if self.lanes is not None and self.lanes.steps is not None:
                    lanes = self._smoothed_lane_covariance()
                    has = np.isfinite(lanes).all(axis=(2, 3))
                    smoothed_cov[:, : team.oldest][has] = lanes[has]
        return Run(filter=self.filter.copy(), lagged=lagged, smoothed=smoothed, filter_cov=self.filter_cov.copy(),
                   lagged_cov=lagged_cov, iterations=self.iterations.copy(), step_time_s=self.step_time_s.copy(),
                   rss_mib=self.rss_mib.copy(), wall_time_s=time.perf_counter() - self.start,
                   covariance_s=self.covariance_s, covariance_bytes=self.covariance_bytes, smoothed_cov=smoothed_cov,
                   marginals=None if self.lanes is None else self._lanes_result)

    def _smoothed_lane_covariance(self) -> np.ndarray:
        """The lanes' covariances ``(n, oldest, dof, dof)`` of the steps before the window, back-substituted
        (:meth:`~swarmcal.team.graph.TeamGraph.smoothed_lanes`) from the last solve's lanes (NaN where none)."""
        steps = self.lanes.steps
        last = np.concatenate([steps[name][idx] for name, idx in self.team.separator()], axis=1)
        return lane_covariance(self.team.smoothed_lanes(last))

    def _separator_joint(self) -> np.ndarray:
        """Joint covariance ``(n, D_K, D_K)`` of the window's oldest pose and the static variables now:
        by the exact local solve for "local" and "pam", block-diagonal from the beliefs for "beliefs"
        (or where the local system is singular)."""
        team = self.team
        sep = team.separator()
        if self.method != "beliefs":
            try:
                return local_joint(team.graph, sep, links=team.comm.links)
            except (np.linalg.LinAlgError, RuntimeError, ValueError):
                pass
        stores = team.graph.stores
        dims = [stores[name].dim for name, _ in sep]
        at = np.cumsum([0] + dims)
        out = np.zeros((len(team.mine), at[-1], at[-1]))
        for (name, idx), a, b in zip(sep, at[:-1], at[1:]):
            out[:, a:b, a:b] = spd_inverse(stores[name].belief_lam[idx], jitter=1e-12)
        return out


def _no_progress(iterable, total: int, desc: str):
    return iterable


def run(team: TeamGraph, steps: int, config: SolverConfig, progress: Callable | None = None,
        desc: str = "solving", on_step: Callable[[TeamGraph, int], None] | None = None,
        on_iteration: Callable[[TeamGraph, int], None] | None = None,
        outputs: tuple[Output, ...] | None = None) -> Run:
    """Add the ``steps`` steps of ``team`` (``team.add_step(k)``) and solve: after each step at least
    ``config.iters_per_step`` iterations, then to convergence (``max_iters_per_step``,
    ``converge_tol``); with ``config.window`` the oldest step leaves before a new one enters; with
    ``config.batch`` every step first, then ``batch_iterations`` iterations. ``progress(iterable,
    total, desc)`` wraps the steps; ``on_step(team, k)`` after each step's iterations;
    ``on_iteration(team, i)`` after every iteration (it forces one iteration at a time); ``outputs``: those
    whose covariances are the configured method's (:class:`Recorder`; default all)."""
    count = {"total": 0}

    def iterate(first: int, most: int, tol: float) -> int:
        if on_iteration is None:
            return team.iterate(first, most, tol)
        for _ in range(first):
            team.iterate(1)
            count["total"] += 1
            on_iteration(team, count["total"])
        return first

    rec = Recorder(team, steps, config, outputs=outputs)
    if config.batch:
        for k in range(steps):
            team.add_step(k)
        n = iterate(config.batch_iterations, 0, 0.0)
        for k in range(steps):
            rec.done(k, n if k == steps - 1 else 0)
        return rec.result()
    wrap = progress or _no_progress
    for k in wrap(range(steps), steps, desc):
        rec.enter(k)
        rec.done(k, iterate(config.iters_per_step, config.max_iters_per_step, config.converge_tol))
        if on_step is not None:
            on_step(team, k)
    if steps and config.final_iters:
        rec.iterations[steps - 1] += converge(team, config.final_iters, config.final_tol,
                                              lambda n: iterate(n, 0, 0.0), progress=wrap)
    return rec.result()


#: iterations between two measurements of :func:`converge`'s moves, and the blocks before its first test
FINAL_BLOCK, FINAL_SETTLE = 50, 8


class BlockTest:
    """:func:`converge`'s stopping test, one block at a time: call :meth:`block_done` after each block
    of iterations of ``team``; it measures the block's move of the ``T_WB`` beliefs (the RMS of
    ``sqrt(d^T Lambda d)``, :meth:`~swarmcal.team.graph.TeamGraph.moves`, over the poses the team
    holds: all of them in-process, one robot's in a robot node) and says whether to stop.

    Near its fixed point GBP converges geometrically, so the moves ``m_j`` of successive blocks fall
    by a ratio ``rho``, and what is left to move is ``m_j rho / (1 - rho)``: the test that a
    move-per-iteration tolerance cannot make when the slowest mode crawls. The first blocks carry the
    fast modes' transients, whose ratios are small: the test starts at block ``settle`` (at least 3),
    with the larger of the last two ratios. ``moves``: the blocks' moves so far."""

    def __init__(self, team: TeamGraph, tol: float, settle: int = FINAL_SETTLE) -> None:
        self.team, self.tol, self.settle = team, tol, settle
        self.moves: list[float] = []
        self._before = self._poses()

    def _poses(self) -> np.ndarray:
        st = self.team.graph.stores["T_WB"]
        return st.values[: st.n].copy()

    def block_done(self) -> str | None:
        """A block has run: why to stop now ("converged": the remaining move is below ``tol``;
        "still": nothing moved), or None to go on."""
        m = self.moves
        m.append(float(np.sqrt(np.mean(self.team.moves(self._before)))))
        self._before = self._poses()
        if m[-1] == 0.0:
            return "still"
        if len(m) >= self.settle:
            rho = max(m[-1] / m[-2], m[-2] / m[-3])
            if rho < 1.0 and m[-1] * rho / (1.0 - rho) < self.tol:
                return "converged"
        return None


def converge(team: TeamGraph, most: int, tol: float, iterate: Callable[[int], int] | None = None,
             block: int = FINAL_BLOCK, settle: int = FINAL_SETTLE, progress: Callable | None = None) -> int:
    """Iterate ``team`` in blocks of ``block`` iterations, at most ``most``, until the poses' remaining
    move is below ``tol`` standard deviations (:class:`BlockTest`); returns the iterations run.
    ``iterate(n)`` runs ``n`` iterations (default ``team.iterate``); ``progress(iterable, total, desc)``
    wraps the blocks (a progress bar that stops where the test does)."""
    iterate = iterate or team.iterate
    test, done = BlockTest(team, tol, settle), 0
    blocks = -(-most // block)
    for _ in (progress or _no_progress)(range(blocks), blocks, "converging"):
        done += iterate(min(block, most - done))
        if test.block_done() is not None:
            break
    return done
