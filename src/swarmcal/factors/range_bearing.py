"""Range-bearing: the polar (2D) and spherical (3D) geometry of a point in a sensor frame
(:func:`range_bearing`, :func:`range_bearing_point`), the factor from a sensor to a marker
(:class:`RangeBearing`, compiled in 2D and 3D) and its four-variable form on the base poses and
calibrations (:class:`RangeBearingFourVariable`, numpy only)."""

from __future__ import annotations

import dataclasses
from collections.abc import Callable

import numpy as np

from swarmcal.factors.base import SINGULAR, Array, Factor, _pose_group, _put, _put_residual, _to_local, _to_world
from swarmcal.lie import Group, Rn, wrap_angle
from swarmcal.lie.compiled import jit_exact, matmul, se2_point_jacobian, se3_point_jacobian, wrap_angle_scalar


def _range_bearing(p: Array, jacobian: bool) -> tuple[Array, Array | None]:
    """Polar (n = 2) or spherical (n = 3) coordinates of ``p (B, n)`` and ``dh/dp``.

    ``h = (|p|, atan2(y, x))`` in 2D and ``(|p|, atan2(y, x), atan2(z, sqrt(x^2 + y^2)))``
    in 3D; returns ``h (B, n)`` and ``dh/dp (B, n, n)`` (singular at ``x = y = 0``).
    """
    x, y = p[..., 0], p[..., 1]
    rho2 = x * x + y * y
    r2 = np.sum(p * p, axis=-1)
    r = np.sqrt(r2)
    angles = [np.arctan2(y, x)]
    if p.shape[-1] == 3:
        rho = np.sqrt(rho2)
        angles.append(np.arctan2(p[..., 2], rho))
    h = np.stack([r, *angles], axis=-1)
    if not jacobian:
        return h, None
    # At the singular points (a zero range; x = y = 0, the poles) the derivative does not exist; there
    # the rows divide by SINGULAR instead of zero: finite, and exact wherever the derivative exists.
    rho2_s, r_s = np.maximum(rho2, SINGULAR**2), np.maximum(r, SINGULAR)
    d_azimuth = np.zeros_like(p)
    d_azimuth[..., 0] = -y / rho2_s
    d_azimuth[..., 1] = x / rho2_s
    rows = [p / r_s[..., None], d_azimuth]
    if p.shape[-1] == 3:
        rho_s, z_r2 = np.sqrt(rho2_s), p[..., 2] / (r_s * r_s)
        rows.append(np.stack([-z_r2 * x / rho_s, -z_r2 * y / rho_s, rho / (r_s * r_s)], axis=-1))
    return h, np.stack(rows, axis=-2)


def range_bearing(p: Array) -> Array:
    """The range-bearing measurement ``(..., n)`` of points ``p (..., n)`` in the sensor frame
    (polar in 2D, spherical in 3D: see :class:`RangeBearing`)."""
    return _range_bearing(np.asarray(p, dtype=float), False)[0]


def range_bearing_point(z: Array) -> Array:
    """The point ``(..., n)`` in the sensor frame of range-bearing measurements ``z (..., n)``
    (the inverse of :func:`range_bearing`)."""
    z = np.asarray(z, dtype=float)
    if z.shape[-1] == 2:
        return z[..., :1] * np.stack([np.cos(z[..., 1]), np.sin(z[..., 1])], axis=-1)
    c = np.cos(z[..., 2])
    return z[..., :1] * np.stack([c * np.cos(z[..., 1]), c * np.sin(z[..., 1]), np.sin(z[..., 2])], axis=-1)


def _range_bearing_minus(h: Array, z: Array) -> Array:
    """``h (-) z`` on ``<R, SO(2), ...>``: range difference, wrapped angle differences.

    Equal to ``Product(Rn(1), SO2[, SO2]).minus`` on the angles' rotation
    matrices; its derivative w.r.t. ``h`` is the identity.
    """
    r = h - z
    r[..., 1:] = wrap_angle(r[..., 1:])
    return r


@dataclasses.dataclass(frozen=True)
class RangeBearing(Factor):
    """Range-bearing from a sensor to a marker (the paper's l_s), ``dim`` in {2, 3}.

    Slots ``(T_WS: SE(dim), t_WM: R^dim)``. With ``p = T_WS^-1 * t_WM`` the
    marker in the sensor frame, the measurement ``(B, dim)`` is
    ``(range, bearing)`` in 2D and ``(range, azimuth, elevation)`` in 3D with
    ``range = |p|``, ``azimuth = atan2(p_y, p_x)``,
    ``elevation = atan2(p_z, sqrt(p_x^2 + p_y^2))``. It lives on
    ``<R, SO(2)[, SO(2)]>``, so ``r = (h_r - z_r, wrap(h_az - z_az)[, wrap(h_el - z_el)])``,
    which is ``Product(Rn(1), SO2, SO2).minus`` written with ``wrap_angle``.
    """

    dim: int

    def __post_init__(self) -> None:
        _pose_group(self.dim)

    @property
    def variable_groups(self) -> tuple[Group, ...]:
        return (_pose_group(self.dim), Rn(self.dim))

    @property
    def residual_dim(self) -> int:
        return self.dim

    @property
    def measurement_shape(self) -> tuple[int, ...]:
        return (self.dim,)

    def compiled_linearisation(self) -> Callable | None:
        return {3: linearise_range_bearing_3, 2: linearise_range_bearing_2}.get(self.dim)

    def _evaluate(self, values, measurement, jacobians):
        T_WS, t_WM = values
        p, dp_dT, dp_dt = _to_local(_pose_group(self.dim), T_WS, t_WM, jacobians)
        h, dh_dp = _range_bearing(p, jacobians)
        r = _range_bearing_minus(h, measurement)
        if not jacobians:
            return r, None
        return r, [dh_dp @ dp_dT, dh_dp @ dp_dt]


@dataclasses.dataclass(frozen=True)
class RangeBearingFourVariable(Factor):
    """Range-bearing on the base poses and calibrations (paper Fig. 4, left).

    Slots ``(T_WB observer, T_BS observer, T_WB target, t_BM target)``; same
    measurement and residual as ``RangeBearing(dim)`` evaluated at
    ``T_WS = T_WB_o T_BS`` and ``t_WM = T_WB_t * t_BM``, i.e.
    ``p = (T_WB_o T_BS)^-1 (T_WB_t * t_BM)``. Used by the centralised solver.
    """

    dim: int

    def __post_init__(self) -> None:
        _pose_group(self.dim)

    @property
    def variable_groups(self) -> tuple[Group, ...]:
        G = _pose_group(self.dim)
        return (G, G, G, Rn(self.dim))

    @property
    def residual_dim(self) -> int:
        return self.dim

    @property
    def measurement_shape(self) -> tuple[int, ...]:
        return (self.dim,)

    def _evaluate(self, values, measurement, jacobians):
        G = _pose_group(self.dim)
        T_WB_o, T_BS, T_WB_t, t_BM = values
        t_WM, dm_dT, dm_dt = _to_world(G, T_WB_t, t_BM, jacobians)
        r, J = RangeBearing(self.dim)._evaluate(
            (G.compose(T_WB_o, T_BS), t_WM), measurement, jacobians
        )
        if not jacobians:
            return r, None
        J_S, J_M = J
        # T_WB_o Exp(d) T_BS = T_WS Exp(Ad(T_BS^-1) d); T_BS is on the right of T_WS.
        return r, [J_S @ G.adjoint(G.inverse(T_BS)), J_S, J_M @ dm_dT, J_M @ dm_dt]


RangeBearing2D = RangeBearing(2)
RangeBearing3D = RangeBearing(3)
RangeBearingFourVariable2D = RangeBearingFourVariable(2)
RangeBearingFourVariable3D = RangeBearingFourVariable(3)


# -- compiled linearisation ---------------------------------------------------------------------


@jit_exact
def linearise_range_bearing_3(points, meas, sigma, JR):
    """``RangeBearing(3)`` at ``points = (T_WS (n, 4, 4), t_WM (n, 3))``, ``meas = (range, azimuth, elevation)
    (n, 3)``: with ``p = T_WS^-1 t_WM`` the marker in the sensor frame and ``h(p)`` its spherical
    coordinates, ``r = (h_r - z_r, wrap(h_az - z_az), wrap(h_el - z_el))``,
    ``J = [dh/dp (-[I, -hat(p)]), dh/dp R_WS^T]``."""
    T_WS, t_WM = points
    H, P, HP, HR = np.empty((3, 3)), np.empty((3, 6)), np.empty((3, 6)), np.empty((3, 3))
    for f in range(len(T_WS)):
        T = T_WS[f]
        d = (t_WM[f, 0] - T[0, 3], t_WM[f, 1] - T[1, 3], t_WM[f, 2] - T[2, 3])
        x = d[0] * T[0, 0] + d[1] * T[1, 0] + d[2] * T[2, 0]
        y = d[0] * T[0, 1] + d[1] * T[1, 1] + d[2] * T[2, 1]
        z = d[0] * T[0, 2] + d[1] * T[1, 2] + d[2] * T[2, 2]
        rho2 = x * x + y * y
        r2 = x * x + y * y + z * z
        r, rho = np.sqrt(r2), np.sqrt(rho2)
        H[0, 0], H[0, 1], H[0, 2] = x / r, y / r, z / r
        H[1, 0], H[1, 1], H[1, 2] = -y / rho2, x / rho2, 0.0
        z_r2 = z / r2
        H[2, 0], H[2, 1], H[2, 2] = -z_r2 * x / rho, -z_r2 * y / rho, rho / r2
        se3_point_jacobian((x, y, z), -1.0, P)
        matmul(H, P, HP)
        matmul(H, T[:3, :3].T, HR)
        _put(JR, f, sigma, 0, HP, 1.0)
        _put(JR, f, sigma, 6, HR, 1.0)
        _put_residual(JR, f, sigma, (r - meas[f, 0], wrap_angle_scalar(np.arctan2(y, x) - meas[f, 1]),
                                     wrap_angle_scalar(np.arctan2(z, rho) - meas[f, 2])))


@jit_exact
def linearise_range_bearing_2(points, meas, sigma, JR):
    """``RangeBearing(2)`` at ``points = (T_WS (n, 3, 3), t_WM (n, 2))``, ``meas = (range, bearing) (n, 2)``:
    with ``p = T_WS^-1 t_WM`` the marker in the sensor frame and ``h(p)`` its polar coordinates,
    ``r = (h_r - z_r, wrap(h_b - z_b))``, ``J = [dh/dp (-[I, (-p_y, p_x)^T]), dh/dp R_WS^T]``."""
    T_WS, t_WM = points
    H, P, HP, HR = np.empty((2, 2)), np.empty((2, 3)), np.empty((2, 3)), np.empty((2, 2))
    for f in range(len(T_WS)):
        T = T_WS[f]
        d = (t_WM[f, 0] - T[0, 2], t_WM[f, 1] - T[1, 2])
        x = d[0] * T[0, 0] + d[1] * T[1, 0]
        y = d[0] * T[0, 1] + d[1] * T[1, 1]
        rho2 = x * x + y * y
        r = np.sqrt(x * x + y * y)
        H[0, 0], H[0, 1] = x / r, y / r
        H[1, 0], H[1, 1] = -y / rho2, x / rho2
        se2_point_jacobian((x, y), -1.0, P)
        matmul(H, P, HP)
        matmul(H, T[:2, :2].T, HR)
        _put(JR, f, sigma, 0, HP, 1.0)
        _put(JR, f, sigma, 3, HR, 1.0)
        _put_residual(JR, f, sigma, (r - meas[f, 0], wrap_angle_scalar(np.arctan2(y, x) - meas[f, 1])))
