"""The planar team of a MR.CLAM log (the package docstring): the team graph over SE(2) with the
log's detections moved to the step times, its landmarks and its odometry calibration."""

from __future__ import annotations

import hashlib
import json

import numpy as np

from swarmcal.factors import range_bearing, range_bearing_point
from swarmcal.lie import SE2
from swarmcal.mrclam.config import (CALIBRATION_NOISE, ODOMETRY_CALIBRATION_SIGMA, ODOMETRY_RECENTRE_STEPS,
                                    PlanarConfig)
from swarmcal.mrclam.clock import marker_motion
from swarmcal.mrclam.noise import NoiseModel
from swarmcal.mrclam.problem import (PlanarProblem, _act, calibrated_commands, motion_between,
                                     odometry_at, shift_to_step)
from swarmcal import sensors
from swarmcal.sensors.clock import ClockRangeBearing
from swarmcal.team import TeamGraph, edge_id
from swarmcal.team.graph import split_edge_id
from swarmcal.team.graph import tag_priors


class PlanarTeam(TeamGraph):
    """The MR.CLAM team over a sliding window of steps (see the package docstring).

    ``lm``: the landmark variables, ``(N, L)`` per-robot anchors or ``(L,)`` shared (-1: not created).
    """

    def __init__(self, problem: PlanarProblem, config: PlanarConfig, noise: NoiseModel,
                 initial: np.ndarray | None = None, calibration: tuple[np.ndarray, np.ndarray] | None = None,
                 odometry_calibration: np.ndarray | None = None, local: np.ndarray | None = None) -> None:
        """``initial (N, K, 3)``: initial values of ``T_WB`` (default: dead reckoning from the
        previous step's estimate); ``calibration``: initial ``(T_BS (N, 3), t_BM (N, 2))``;
        ``odometry_calibration``: initial (delay s, turn-rate scale) ``(N, 2)`` (default: 0, 1);
        ``local``: the robots held here (default all; one in a robot's process)."""
        self.p, self.noise, self.initial = problem, noise, initial
        N, L = len(problem.robots), len(problem.landmark_subjects)
        bs0, bm0 = (problem.T_BS0, problem.t_BM0) if calibration is None else calibration
        st, sr = CALIBRATION_NOISE
        prior = (SE2.from_xytheta(problem.T_BS0), np.array([st, st, sr]), problem.t_BM0, np.array([st, st]))
        odo = None
        if config.odometry_calibration:
            c0 = np.zeros((N, 2)) if odometry_calibration is None else np.column_stack(
                [odometry_calibration[:, 0], np.log(odometry_calibration[:, 1])])
            odo = (c0, ODOMETRY_CALIBRATION_SIGMA)
        ranging = problem.ranges is not None
        clock = None
        if config.clock_offsets == "estimate":
            if local is not None and not np.all(local):
                raise ValueError("clock_offsets='estimate' needs the whole team in one graph (a robot's process "
                                 "would need the offsets in its boundary messages)")
            sigma = np.broadcast_to(np.asarray(config.clock_offset_std, dtype=float), (N,)).copy()
            sigma[0] = 0.0                                    # the first robot's clock is the team's
            d0 = np.zeros(N) if problem.clock_offset is None else problem.clock_offset
            clock = (d0, sigma)
        super().__init__(SE2, N, config, SE2.from_xytheta(bs0), bm0, prior, local=local,
                         odometry_calibration=odo, landmarks=L, tags=tag_priors(problem.tags, N, 2),
                         sensors=[sensors.get("range")] if ranging else [], clock_offsets=clock)
        if self.clocked:
            self.graph.add_batch("clock_range_bearing", ClockRangeBearing(2), ["T_WS", "t_WM", "clock_offset",
                                                                              "clock_offset"], robust=config.robust)
        #: per step added: the clock offsets ``(N,)`` s after its iterations (:meth:`record_clock`)
        self.clock_history: list[np.ndarray] = []
        #: per clock range-bearing factor's edge id: its detections' (row, z moved for the observer) in order
        self._clocked: dict[int, list[tuple[int, np.ndarray]]] = {}
        self._range_bounds = problem.ranges.step_bounds(len(problem.times)) if ranging else None
        if config.landmarks == "anchors":   # every robot its own copy of the surveyed map
            owner = np.repeat(self.mine, L)
            pos = np.tile(problem.landmark_positions, (len(self.mine), 1))
            self.lm = np.full((N, L), -1)
            self.lm[self.mine] = self.add_landmarks(pos, owner, np.tile(problem.landmark_std, (len(self.mine), 1))
                                                    ).reshape(len(self.mine), L)
        elif config.landmarks == "unknown":
            if not self.local.all():
                raise ValueError("landmarks='unknown' needs the whole team in one graph (its landmarks are shared)")
        else:
            raise ValueError(f"unknown landmarks mode {config.landmarks!r}; expected 'anchors' or 'unknown'")
        self.used = {"robot": 0, "landmark": 0}
        self._det_bounds = np.searchsorted(problem.detections.step, np.arange(len(problem.times) + 1))

    # -- building -------------------------------------------------------------------------
    def pose(self, k: int) -> np.ndarray:
        """Current ``T_WB(k)`` estimates ``(n_local, 3)`` (x, y, theta)."""
        return SE2.as_xytheta(self.T_WB(k))

    def add_step(self, k: int) -> None:
        """Add step ``k``: variables (initial values), odometry / prior, calibration and detections."""
        p, m, cfg = self.p, self.mine, self.config
        if self.initial is not None:
            T_WB = SE2.from_xytheta(self.initial[m, k])
        elif k == 0:
            T_WB = SE2.from_xytheta(p.start[m])
        else:
            T_WB = SE2.compose(self.T_WB(k - 1), self.motion(k - 1))
        self.add_poses(k, T_WB)
        if k == 0:
            self.add_prior(0, SE2.from_xytheta(p.start[m]), np.repeat(p.start_sigma[m], [2, 1], axis=1))
        elif cfg.odometry_calibration:
            self.recentre_odometry(max(self.oldest, k - (cfg.window or ODOMETRY_RECENTRE_STEPS)))
            self.add_odometry(k, np.concatenate([self._odometry_measurement(i, k - 1, k) for i in m]),
                              self.noise.odometry)
        else:
            self.add_odometry(k, SE2.from_xytheta(p.odometry[m, k - 1]), self.noise.odometry)
        if self.clocked:
            self.recentre_clock()
        self._add_detections(k)
        if self._range_bounds is not None:
            self._add_ranges(k)
        self.comm.positions = self._positions(k)

    def _add_ranges(self, k: int) -> None:
        """Step ``k``'s UWB ranges, each with the motion of its two antennas from the step time to the
        range's (:class:`~swarmcal.sensors.range.Range`'s ``w``): the bases' motions moved to the world by
        the current headings (a target held in another process: the observer's), the lever arms at their
        current estimates (a tag held in another process: its prior)."""
        rows = slice(self._range_bounds[k], self._range_bounds[k + 1])
        obs = self.p.ranges.at(rows)
        if not len(obs):
            return
        motion = self.p.range_motion[rows]
        lever = np.zeros((self.N, self.A, 2))
        held = self.tag_values(self.p.tags)[:, :2]
        lever[self.p.tags.robot, self.p.tags.slots(self.N)] = np.where(np.isfinite(held), held, self.p.tags.position)
        heading = SE2.as_xytheta(self.graph.stores["T_WB"].values[self.wb[obs.observer, k]])[:, 2]

        def moved(end: int, robot: np.ndarray, tag: np.ndarray, theta: np.ndarray) -> np.ndarray:
            a = lever[robot, np.maximum(tag, 0)]
            c = _act(motion[:, end], a) - a                     # in B(k): the antenna's motion
            return _act(np.column_stack([np.zeros((len(c), 2)), theta]), c)

        to_robot = obs.target >= 0
        theta_g = heading.copy()
        held = to_robot & (self.wb[np.maximum(obs.target, 0), k] >= 0)
        theta_g[held] = SE2.as_xytheta(self.graph.stores["T_WB"].values[self.wb[obs.target[held], k]])[:, 2]
        shift = moved(0, obs.observer, obs.observer_tag, heading)
        shift[to_robot] -= moved(1, obs.target, obs.target_tag, theta_g)[to_robot]
        obs.shift = shift
        sensors.get("range").add(self, k, obs)
        self.used["range"] = self.used.get("range", 0) + int(self.local[obs.observer].sum())

    def motion(self, k: int) -> np.ndarray:
        """The local robots' odometry from step ``k`` to ``k + 1`` ``(n_local, 3, 3)``, at the current
        odometry calibration."""
        if not self.config.odometry_calibration:
            return SE2.from_xytheta(self.p.odometry[self.mine, k])
        t0, t1 = self.p.times[k], self.p.times[k + 1:k + 2]
        return SE2.from_xytheta(np.concatenate([self._calibrated_motion(i, t0, t1) for i in self.mine]))

    def _odometry_measurement(self, i: int, lo: int, hi: int) -> np.ndarray:
        """Packed :class:`~swarmcal.factors.CalibratedBetween` measurements ``(hi - lo, 15)`` of robot
        ``i``'s odometry factors from steps ``lo .. hi - 1``, linearised at the current calibration
        ``c``: ``z0 = z(c) Exp(-G c)``, so that ``z0 Exp(G c') ~= z(c')`` near ``c``."""
        c = self.graph.stores["odometry_calibration"].values[self.oc[i]]
        z, G = odometry_at(self.p.commands[i], self.p.times[lo:hi + 1], c)
        z0 = SE2.compose(SE2.from_xytheta(z), SE2.exp(-(G @ c)))
        return self.graph.batches["odometry"].factor.pack(z0, G)

    def recentre_odometry(self, first: int = 0) -> None:
        """Re-linearise the odometry factors that start at step ``first`` or later in the odometry
        calibration at its current estimate (the factor is first order in it)."""
        b = self.graph.batches["odometry"]
        n = b.n
        step_of = np.full(self.graph.stores["T_WB"].n, -1)
        valid = self.wb >= 0
        step_of[self.wb[valid]] = np.nonzero(valid)[1]
        step = step_of[b.edges[0].var[:n]]     # the step each factor starts at
        for i in self.mine:
            rows = np.flatnonzero((b.owner[:n] == self.robot[i]) & (step >= first))
            if len(rows):
                k = step[rows]
                b.meas[rows] = self._odometry_measurement(i, int(k.min()), int(k.max()) + 1)[k - k.min()]

    def odometry_calibration(self) -> np.ndarray:
        """``(n_local, 2)``: each robot's estimated command delay (s) and turn-rate scale (NaN without it)."""
        if not self.config.odometry_calibration:
            return np.full((len(self.mine), 2), np.nan)
        c = self.graph.stores["odometry_calibration"].values[self.oc[self.mine]]
        return np.column_stack([c[:, 0], np.exp(c[:, 1])])

    def _add_detections(self, k: int) -> None:
        """The detections of step ``k`` made by local robots, moved to the step time."""
        d = self.p.detections
        lo, hi = self._det_bounds[k], self._det_bounds[k + 1]
        sel = lo + np.flatnonzero(self.local[d.observer[lo:hi]])
        if not len(sel):
            return
        s = self.graph.stores
        obs, tgt, rob = d.observer[sel], d.target[sel], d.is_robot[sel]
        z = d.z[sel].copy()
        delta_target = d.delta_target[sel]
        if self.config.odometry_calibration:
            z, delta_target = self._shift_calibrated(k, sel, z, delta_target)
        sigma = self.noise.range_bearing[obs]
        ws = self.ws[obs, k]
        if rob.any() and self.clocked:
            self._add_clocked(k, sel[rob], z[rob], sigma[rob])
        elif rob.any():
            o, t = obs[rob], tgt[rob]
            zr = z[rob]
            if self.config.shift_target:
                # the target's marker motion, rotated by the relative heading; a target held in
                # another process is taken at the observer's heading (exact when t_BM0 = 0)
                ws_pose = SE2.as_xytheta(s["T_WS"].values[self.ws[o, k]])
                known = self.wb[t, k] >= 0
                wb_heading = ws_pose[:, 2].copy()
                wb_heading[known] = SE2.as_xytheta(s["T_WB"].values[self.wb[t[known], k]])[:, 2]
                bm0 = self.p.t_BM0[t]
                move = _act(delta_target[rob], bm0) - bm0            # in B_tgt(k)
                phi = wb_heading - ws_pose[:, 2]
                zr = range_bearing(range_bearing_point(zr) - _act(np.column_stack([np.zeros((len(o), 2)), phi]), move))
            self.add_range_bearing(k, o, t, zr, sigma[rob], edge_id(k, o, t))
            self.used["robot"] += int(rob.sum())
        lmk = ~rob
        if lmk.any():
            o, t = obs[lmk], tgt[lmk]
            if self.config.landmarks == "anchors":
                var = self.lm[o, t]
            else:
                for j in np.flatnonzero(lmk):
                    if self.lm[tgt[j]] < 0:   # first detection: create, owned by its observer
                        T_WS = s["T_WS"].values[ws[j]][None]
                        self.lm[tgt[j]] = self.add_landmarks(SE2.act(T_WS, range_bearing_point(z[j])[None]), obs[j:j + 1], None)[0]
                var = self.lm[t]
            self.add_landmark_range_bearing(k, o, var, z[lmk], sigma[lmk])
            self.used["landmark"] += int(lmk.sum())

    def _add_clocked(self, k: int, rows: np.ndarray, z: np.ndarray, sigma: np.ndarray) -> None:
        """Robot-to-robot detections ``rows`` of step ``k`` (``z (M, 2)`` moved to the step time for the
        observer's motion) as :class:`~swarmcal.sensors.clock.ClockRangeBearing` factors
        (:meth:`_clock_measurement`); :meth:`recentre_clock` rebuilds them as the offsets move."""
        d = self.p.detections
        o, g = d.observer[rows], d.target[rows]
        eid = edge_id(k, o, g)
        for e, r, zz in zip(eid.tolist(), rows.tolist(), z):
            self._clocked.setdefault(e, []).append((r, zz))
        self.graph.add_factors("clock_range_bearing", [self.ws[o, k], self.wm[g, k], self.co[o], self.co[g]],
                               self._clock_measurement(np.full(len(rows), k), rows, z), sigma, self.robot[o], eid)
        self.used["robot"] += len(rows)

    def _clock_measurement(self, k: np.ndarray, rows: np.ndarray, z: np.ndarray) -> np.ndarray:
        """The :class:`~swarmcal.sensors.clock.ClockRangeBearing` measurements ``(M, 5)`` of detections ``rows
        (M,)`` of steps ``k (M,)`` at the current estimates: the target's marker moved by its commands from its
        step time to its clock time ``s + delta0`` (``delta0`` the current ``d_g - d_o``) at its current
        heading, into ``z (M, 2)``; its velocity there for the first-order rest."""
        d, s = self.p.detections, self.graph.stores
        o, g = d.observer[rows], d.target[rows]
        off = s["clock_offset"].values[:, 0]
        delta0 = off[self.co[g]] - off[self.co[o]]
        t0, t = self.p.times[k], d.time[rows] + delta0
        move, vel = np.zeros((len(rows), 2)), np.zeros((len(rows), 2))
        bm0 = self.p.t_BM0[g]
        for j in np.unique(g):
            sel = g == j
            odom = self._commands(j, float(min(t0[sel].min(), t[sel].min())), float(max(t0[sel].max(), t[sel].max())))
            move[sel], vel[sel] = marker_motion(odom, t0[sel], t[sel], bm0[sel])
        theta_g = SE2.as_xytheta(s["T_WB"].values[self.wb[g, k]])[:, 2]
        theta_s = SE2.as_xytheta(s["T_WS"].values[self.ws[o, k]])[:, 2]
        if self.config.shift_target:   # the shift at delta0, into the measurement (in S(k))
            z = range_bearing(range_bearing_point(z) - _act(np.column_stack([np.zeros((len(o), 2)), theta_g - theta_s]),
                                                            move))
        v_W = _act(np.column_stack([np.zeros((len(o), 2)), theta_g]), vel)
        return ClockRangeBearing.pack(z, v_W, delta0)

    def recentre_clock(self) -> None:
        """Rebuild every clock range-bearing factor of the window at the current offsets and headings (the
        factor is first order in the offsets about its ``delta0``), so that a step leaves the window
        linearised where the offsets are now, not where they were when it entered."""
        b = self.graph.batches["clock_range_bearing"]
        n = b.n
        if not n:
            return
        tags = b.tag[:n].tolist()
        seen: dict[int, int] = {}
        rows, z = np.empty(n, dtype=np.int64), np.empty((n, 2))
        for i, e in enumerate(tags):        # rows of one edge id keep their order through compaction
            j = seen.get(e, 0)
            seen[e] = j + 1
            rows[i], z[i] = self._clocked[e][j]
        b.meas[:n] = self._clock_measurement(split_edge_id(np.asarray(tags, dtype=np.uint64))[0], rows, z)

    def _commands(self, i: int, t0: float, t1: float):
        """Robot ``i``'s commands around ``[t0, t1]``, at the current odometry calibration when it is estimated."""
        if not self.config.odometry_calibration:
            return self.p.commands[i]
        c = self.graph.stores["odometry_calibration"].values[self.oc[i]]
        return calibrated_commands(self.p.commands[i], c, t0, t1)

    def record_clock(self) -> None:
        """Append the current clock offsets ``(N,)`` to :attr:`clock_history` (the driver's ``on_step``)."""
        self.clock_history.append(self.clock_offsets()[0])

    def _calibrated_motion(self, i: int, t0: float, t1: np.ndarray) -> np.ndarray:
        """Robot ``i``'s motion ``(M, 3)`` from ``t0`` to each ``t1 (M,)`` by its commands at the current
        odometry calibration."""
        c = self.graph.stores["odometry_calibration"].values[self.oc[i]]
        return motion_between(calibrated_commands(self.p.commands[i], c, t0, t1.max()), np.full(len(t1), t0), t1)

    def _shift_calibrated(self, k: int, sel: np.ndarray, z: np.ndarray, delta_target: np.ndarray):
        """Detections ``sel`` of step ``k`` moved to the step time (``z``) and their targets' motions
        (``delta_target``) by the commands at the current odometry calibration (a target held in
        another process keeps its motion by its commands as prepared)."""
        d, cfg, t0 = self.p.detections, self.config, self.p.times[k]
        t_m = d.time[sel]
        delta_target = delta_target.copy()
        for i in self.mine:
            mine = d.observer[sel] == i
            if cfg.shift_measurements and mine.any():
                z[mine] = shift_to_step(d.z_raw[sel][mine], self._calibrated_motion(i, t0, t_m[mine]),
                                        np.broadcast_to(self.p.T_BS0[i], (int(mine.sum()), 3)))
            seen = d.is_robot[sel] & (d.target[sel] == i)
            if cfg.shift_target and seen.any():
                delta_target[seen] = self._calibrated_motion(i, t0, t_m[seen])
        return z, delta_target

    def _positions(self, k: int) -> np.ndarray:
        """Robot positions ``(N, 2)`` for the radio range: the truth where known, else the estimate."""
        gt = self.p.groundtruth[:, k, :2]
        return np.where(np.isfinite(gt), gt, self.positions(k))

    def calibration_xytheta(self) -> tuple[np.ndarray, np.ndarray]:
        """``T_BS (n_local, 3)`` (x, y, theta), ``t_BM (n_local, 2)``."""
        T_BS, t_BM = self.calibration()
        return SE2.as_xytheta(T_BS), t_BM

    def landmark_estimates(self) -> np.ndarray:
        """Landmark positions ``(L, 2)``: the first local robot's copy (anchors) or the shared variable
        (unknown; NaN: unseen)."""
        v = self.graph.stores["landmark"].values
        idx = self.lm[self.mine[0]] if self.lm.ndim == 2 else self.lm
        return np.where(idx[:, None] >= 0, v[np.maximum(idx, 0)], np.nan)

    def fingerprint(self) -> str:
        """SHA-256 (hex) of what the local robots read: the team, the step grid, their odometry,
        start and detections (a robot's saved state is resumed only on the same)."""
        p, m = self.p, self.mine
        h = hashlib.sha256(json.dumps([list(p.robots), m.tolist()]).encode())
        d = p.detections
        mine = np.isin(d.observer, m)
        for a in (p.times, p.odometry[m], p.start[m], d.step[mine], d.target[mine], d.z[mine]):
            h.update(np.ascontiguousarray(a, dtype=np.float64).tobytes())
        return h.hexdigest()
