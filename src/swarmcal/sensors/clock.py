"""Clock offsets: range-bearing between robots whose clocks disagree by a constant (issue 28).

The team clock is the first robot's; robot ``i``'s clock reads team time ``+ d_i`` (s). A robot's own
data (odometry, detections, ranges) share its clock, so its own factors do not see ``d_i``; its step-k
pose sits at its clock time ``t_k``. A detection stamped ``s`` (observer ``o``'s clock) sees the target
``g`` at team time ``s - d_o``, i.e. at ``g``'s clock time ``s + d_g - d_o``: only the *relative*
offset enters, through the target's motion. The target's marker is moved from its step time to
``s + delta0`` (``delta0 = d_g - d_o`` at the current estimates, when the factor is built) by its
odometry, and beyond to first order along its world velocity ``v_W``:

    t_WM_g(s + d_g - d_o) ~= t_WM_g(k) + shift(delta0) + v_W (d_g - d_o - delta0)

:class:`ClockRangeBearing` is :class:`~swarmcal.factors.RangeBearing` at that point, with the two
offsets as two more slots (R^1 each): ``dh/dd_g = dh/dp R_WS^T v_W = -dh/dd_o``. The shift at
``delta0`` is folded into the measurement as for any detection moved to its step time
(:mod:`swarmcal.mrclam`).
"""

from __future__ import annotations

import dataclasses

import numpy as np

from swarmcal.factors import Factor, _pose_group, _range_bearing, _to_local
from swarmcal.lie import Group, Rn, wrap_angle


@dataclasses.dataclass(frozen=True)
class ClockRangeBearing(Factor):
    """Range-bearing from a sensor to a marker seen through two clocks, ``dim`` in {2, 3}.

    Slots ``(T_WS: SE(dim), t_WM: R^dim, d_o: R^1, d_g: R^1)``: the observer's sensor pose and the
    target's marker at the step time, the observer's and the target's clock offsets (s). Measurement
    ``(B, 2 dim + 1)``: ``z (dim)`` as RangeBearing's (moved to the step time at ``delta0``), the
    marker's world velocity ``v_W (dim)`` (m/s) at ``s + delta0`` and ``delta0 (1)`` (s). With
    ``p = T_WS^-1 (t_WM + v_W (d_g - d_o - delta0))``: ``r = range_bearing(p) (-) z``.
    """

    dim: int

    def __post_init__(self) -> None:
        _pose_group(self.dim)

    @property
    def variable_groups(self) -> tuple[Group, ...]:
        return (_pose_group(self.dim), Rn(self.dim), Rn(1), Rn(1))

    @property
    def residual_dim(self) -> int:
        return self.dim

    @property
    def measurement_shape(self) -> tuple[int, ...]:
        return (2 * self.dim + 1,)

    @staticmethod
    def pack(z: np.ndarray, v_W: np.ndarray, delta0: np.ndarray) -> np.ndarray:
        """The measurement ``(B, 2 dim + 1)`` of ``z (B, dim)``, ``v_W (B, dim)``, ``delta0 (B,)``."""
        return np.concatenate([z, v_W, np.asarray(delta0, dtype=float).reshape(-1, 1)], axis=1)

    def _evaluate(self, values, measurement, jacobians):
        T_WS, t_WM, d_o, d_g = values
        n = self.dim
        z, v_W, delta0 = measurement[..., :n], measurement[..., n:2 * n], measurement[..., 2 * n:]
        p, dp_dT, dp_dt = _to_local(_pose_group(n), T_WS, t_WM + v_W * (d_g - d_o - delta0), jacobians)
        h, dh_dp = _range_bearing(p, jacobians)
        r = h - z
        r[..., 1:] = wrap_angle(r[..., 1:])                # <R, SO(2)[, SO(2)]>, as RangeBearing's
        if not jacobians:
            return r, None
        dh_dt = dh_dp @ dp_dt
        dh_dd = dh_dt @ v_W[..., None]                    # (B, n, 1): through R_WS^T v_W
        return r, [dh_dp @ dp_dT, dh_dt, -dh_dd, dh_dd]
