"""The calibration relations: sensor pose (:class:`SensorCalibration`), marker position
(:class:`MarkerCalibration`) and a point sensor's position and range offset (:class:`TagCalibration`),
with the compiled linearisations of the first two (SE(3) and SE(2))."""

from __future__ import annotations

import dataclasses
from collections.abc import Callable

import numpy as np

from swarmcal.factors.base import Factor, _eye, _pose_group, _put, _put_residual, _to_world
from swarmcal.lie import Group, Rn
from swarmcal.lie.compiled import (GROUP_SE2, GROUP_SE3, group_kind, jit_exact, matmul, se2_inverse_adjoint, se2_jr_inv,
    se2_minus, se2_point_jacobian, se3_inverse_adjoint, se3_inverse_jacobians, se3_minus, se3_point_jacobian)


@dataclasses.dataclass(frozen=True)
class SensorCalibration(Factor):
    """Sensor calibration relation (the paper's l_c): ``T_WS = T_WB T_BS``.

    Slots ``(T_WS, T_WB, T_BS)``, all ``group``; no measurement;
    ``r = Log(T_WS^-1 T_WB T_BS)``.
    """

    group: Group

    @property
    def variable_groups(self) -> tuple[Group, ...]:
        return (self.group,) * 3

    @property
    def residual_dim(self) -> int:
        return self.group.tangent_dim

    @property
    def measurement_shape(self) -> None:
        return None

    def compiled_linearisation(self) -> Callable | None:
        return {GROUP_SE3: linearise_sensor_calibration_se3,
                GROUP_SE2: linearise_sensor_calibration_se2}.get(group_kind(self.group))

    def _evaluate(self, values, measurement, jacobians):
        G = self.group
        T_WS, T_WB, T_BS = values
        r = G.minus(G.compose(T_WB, T_BS), T_WS)
        if not jacobians:
            return r, None
        Jr_inv, Jl_inv = G.inverse_jacobians(r)
        return r, [-Jl_inv, Jr_inv @ G.adjoint(G.inverse(T_BS)), Jr_inv]


@dataclasses.dataclass(frozen=True)
class MarkerCalibration(Factor):
    """Marker calibration relation: ``t_WM = T_WB * t_BM``.

    Slots ``(t_WM: R^dim, T_WB: SE(dim), t_BM: R^dim)``; no measurement;
    ``r = T_WB * t_BM - t_WM`` (world frame), ``dim`` in {2, 3}.
    """

    dim: int

    def __post_init__(self) -> None:
        _pose_group(self.dim)

    @property
    def variable_groups(self) -> tuple[Group, ...]:
        return (Rn(self.dim), _pose_group(self.dim), Rn(self.dim))

    @property
    def residual_dim(self) -> int:
        return self.dim

    @property
    def measurement_shape(self) -> None:
        return None

    def compiled_linearisation(self) -> Callable | None:
        return {3: linearise_marker_calibration_3, 2: linearise_marker_calibration_2}.get(self.dim)

    def _evaluate(self, values, measurement, jacobians):
        t_WM, T_WB, t_BM = values
        p_W, dp_dT, dp_dt = _to_world(_pose_group(self.dim), T_WB, t_BM, jacobians)
        r = p_W - t_WM
        if not jacobians:
            return r, None
        return r, [-_eye(self.dim, r.shape[:-1]), dp_dT, dp_dt]


@dataclasses.dataclass(frozen=True)
class TagCalibration(Factor):
    """Tag calibration relation: ``a_W = (T_WB * t_BA, b)`` for a point sensor A (a UWB antenna) with a
    constant range offset ``b`` (its antenna delay, m).

    Slots ``(a_W: R^(dim+1), T_WB: SE(dim), a_B: R^(dim+1))``, a tag's world point and offset at one
    step and its calibration ``a_B = (t_BA, b)``; no measurement;
    ``r = (T_WB * t_BA - t_WA, b_B - b_W)`` (world frame, m), ``dim`` in {2, 3}.
    """

    dim: int

    def __post_init__(self) -> None:
        _pose_group(self.dim)

    @property
    def variable_groups(self) -> tuple[Group, ...]:
        return (Rn(self.dim + 1), _pose_group(self.dim), Rn(self.dim + 1))

    @property
    def residual_dim(self) -> int:
        return self.dim + 1

    @property
    def measurement_shape(self) -> None:
        return None

    def _evaluate(self, values, measurement, jacobians):
        a_W, T_WB, a_B = values
        d = self.dim
        p_W, dp_dT, dp_dt = _to_world(_pose_group(d), T_WB, a_B[..., :d], jacobians)
        r = np.concatenate([p_W - a_W[..., :d], a_B[..., d:] - a_W[..., d:]], axis=-1)
        if not jacobians:
            return r, None
        lead = r.shape[:-1]
        J_W, J_T, J_B = -_eye(d + 1, lead), np.zeros(lead + (d + 1, dp_dT.shape[-1])), _eye(d + 1, lead)
        J_T[..., :d, :] = dp_dT
        J_B[..., :d, :d] = dp_dt
        return r, [J_W, J_T, J_B]


# -- compiled linearisation ---------------------------------------------------------------------


@jit_exact
def linearise_sensor_calibration_se3(points, meas, sigma, JR):
    """``SensorCalibration(SE3)`` at ``points = (T_WS, T_WB, T_BS)`` ``(n, 4, 4)`` each (``meas`` unused):
    ``r = Log(T_WS^-1 T_WB T_BS)``, ``J = [-Jl^-1(r), Jr^-1(r) Ad(T_BS^-1), Jr^-1(r)]``."""
    T_WS, T_WB, T_BS = points
    poses, blocks, J = np.empty((3, 4, 4)), np.empty((3, 3, 3)), np.empty((4, 6, 6))
    Jr, Jl, Ad, JAd = J[0], J[1], J[2], J[3]
    for f in range(len(T_WS)):
        matmul(T_WB[f], T_BS[f], poses[2])
        rho, phi = se3_minus(poses[2], T_WS[f], poses)
        se3_inverse_jacobians(rho, phi, Jr, Jl, blocks)
        se3_inverse_adjoint(T_BS[f], poses[0], Ad)
        matmul(Jr, Ad, JAd)
        _put(JR, f, sigma, 0, Jl, -1.0)
        _put(JR, f, sigma, 6, JAd, 1.0)
        _put(JR, f, sigma, 12, Jr, 1.0)
        _put_residual(JR, f, sigma, rho + phi)


@jit_exact
def linearise_marker_calibration_3(points, meas, sigma, JR):
    """``MarkerCalibration(3)`` at ``points = (t_WM (n, 3), T_WB (n, 4, 4), t_BM (n, 3))`` (``meas`` unused):
    ``r = T_WB t_BM - t_WM`` (world frame), ``J = [-I, R_WB [I, -hat(t_BM)], R_WB]``."""
    t_WM, T_WB, t_BM = points
    eye, P, RP = np.eye(3), np.empty((3, 6)), np.empty((3, 6))
    for f in range(len(t_WM)):
        T, t = T_WB[f], (t_BM[f, 0], t_BM[f, 1], t_BM[f, 2])
        R = T[:3, :3]
        se3_point_jacobian(t, 1.0, P)
        matmul(R, P, RP)
        _put(JR, f, sigma, 0, eye, -1.0)
        _put(JR, f, sigma, 3, RP, 1.0)
        _put(JR, f, sigma, 9, R, 1.0)
        _put_residual(JR, f, sigma, (
            R[0, 0] * t[0] + R[0, 1] * t[1] + R[0, 2] * t[2] + T[0, 3] - t_WM[f, 0],
            R[1, 0] * t[0] + R[1, 1] * t[1] + R[1, 2] * t[2] + T[1, 3] - t_WM[f, 1],
            R[2, 0] * t[0] + R[2, 1] * t[1] + R[2, 2] * t[2] + T[2, 3] - t_WM[f, 2]))


@jit_exact
def linearise_sensor_calibration_se2(points, meas, sigma, JR):
    """``SensorCalibration(SE2)`` at ``points = (T_WS, T_WB, T_BS)`` ``(n, 3, 3)`` each (``meas`` unused):
    ``r = Log(T_WS^-1 T_WB T_BS)``, ``J = [-Jl^-1(r), Jr^-1(r) Ad(T_BS^-1), Jr^-1(r)]``."""
    T_WS, T_WB, T_BS = points
    poses, J = np.empty((3, 3, 3)), np.empty((4, 3, 3))
    Jr, Jl, Ad, JAd = J[0], J[1], J[2], J[3]
    for f in range(len(T_WS)):
        matmul(T_WB[f], T_BS[f], poses[2])
        tau = se2_minus(poses[2], T_WS[f], poses)
        se2_jr_inv(tau, Jr)
        se2_jr_inv((-tau[0], -tau[1], -tau[2]), Jl)
        se2_inverse_adjoint(T_BS[f], poses[0], Ad)
        matmul(Jr, Ad, JAd)
        _put(JR, f, sigma, 0, Jl, -1.0)
        _put(JR, f, sigma, 3, JAd, 1.0)
        _put(JR, f, sigma, 6, Jr, 1.0)
        _put_residual(JR, f, sigma, tau)


@jit_exact
def linearise_marker_calibration_2(points, meas, sigma, JR):
    """``MarkerCalibration(2)`` at ``points = (t_WM (n, 2), T_WB (n, 3, 3), t_BM (n, 2))`` (``meas`` unused):
    ``r = T_WB t_BM - t_WM`` (world frame), ``J = [-I, R_WB [I, (-t_y, t_x)^T], R_WB]``."""
    t_WM, T_WB, t_BM = points
    eye, P, RP = np.eye(2), np.empty((2, 3)), np.empty((2, 3))
    for f in range(len(t_WM)):
        T, t = T_WB[f], (t_BM[f, 0], t_BM[f, 1])
        R = T[:2, :2]
        se2_point_jacobian(t, 1.0, P)
        matmul(R, P, RP)
        _put(JR, f, sigma, 0, eye, -1.0)
        _put(JR, f, sigma, 2, RP, 1.0)
        _put(JR, f, sigma, 5, R, 1.0)
        _put_residual(JR, f, sigma, (R[0, 0] * t[0] + R[0, 1] * t[1] + T[0, 2] - t_WM[f, 0],
                                     R[1, 0] * t[0] + R[1, 1] * t[1] + T[1, 2] - t_WM[f, 1]))
