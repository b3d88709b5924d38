"""Factor types: batched residuals with analytic Jacobians.

A factor *type* is one small frozen dataclass (``Prior(SE3)``, ``Between(SE2)``,
``RangeBearing(3)``, ...). It declares

* ``name``: a readable identifier, e.g. ``"Between(SE3)"``;
* ``variable_groups``: the manifold of each slot;
* ``residual_dim``: ``m``;
* ``measurement_shape``: the shape of one measurement, or ``None`` when the
  factor has none (the calibration factors),

and evaluates a whole batch of ``B`` factors of that type in one call:

* ``residual(values, measurement) -> r``  with ``r: (B, m)``;
* ``linearize(values, measurement) -> (r, [J_0, J_1, ...])`` with
  ``J_i: (B, m, d_i) = dr / d delta_i`` for the right perturbation
  ``X_i (+) delta_i = X_i Exp(delta_i)`` of slot ``i``.

``values[i]`` is the batch of slot-``i`` elements, e.g. ``(B, 4, 4)`` for SE(3)
or ``(B, 3)`` for R^3, and ``measurement`` is ``(B, *measurement_shape)``.

Residual convention: ``r = h(X) (-) z``, the prediction minus the measurement
on the measurement manifold (``Log(z^-1 h)`` on a group, ``h - z`` on R^n,
the angle difference wrapped to (-pi, pi] on SO(2)). Factors without a
measurement return a relation that vanishes when it holds. The residual is
**unwhitened**: noise (sigmas), robust kernels and the regulariser belong to
the GBP engine, not to the factor.

Frames: ``T_AB`` is the pose of frame B in frame A (``p_A = T_AB * p_B``);
W world, B robot base, S sensor, M marker. Tangents are translation first.
"""

from __future__ import annotations

import abc
import dataclasses
import functools
from collections.abc import Callable

import numpy as np

from swarmcal.lie import SE2, SE3, Group, Rn, wrap_angle

Array = np.ndarray
Jacobians = list[Array]

_POSE_GROUPS = {2: SE2, 3: SE3}

#: Distance (m) below which a range or the horizontal part of a bearing counts as zero in Jacobians.
SINGULAR = 1e-12


def _pose_group(dim: int) -> Group:
    """SE(dim) for ``dim`` in {2, 3}."""
    try:
        return _POSE_GROUPS[dim]
    except KeyError:
        raise ValueError(f"dim must be 2 or 3, got {dim!r}") from None


def _eye(n: int, batch_shape: tuple[int, ...]) -> Array:
    """Writable identity matrices ``batch_shape + (n, n)``."""
    return np.broadcast_to(np.eye(n), batch_shape + (n, n)).copy()


# --------------------------------------------------------------------------
# Shared geometry: points in pose frames, polar / spherical measurements
# --------------------------------------------------------------------------


@functools.cache
def _action_generators(group: Group) -> Array:
    """Generators of SE(n) acting on points, flattened for one matmul.

    Returns ``W: (n+1, n*d)`` with ``W[j, i*d + k] = hat(e_k)[i, j]``, so that
    ``[p, 1] @ W`` reshaped to ``(n, d)`` is ``d(Exp(delta) p) / d delta`` at 0.
    """
    d = group.tangent_dim
    gens = group.hat(np.eye(d))  # (d, n+1, n+1)
    n = gens.shape[-1] - 1
    W = gens[:, :n, :].transpose(2, 1, 0).reshape(n + 1, n * d)
    W.setflags(write=False)
    return W


def _point_jacobian(group: Group, p: Array) -> Array:
    """``d(Exp(delta) * p) / d delta`` at ``delta = 0``: ``(..., n) -> (..., n, d)``.

    For SE(3) this is ``[I, -hat(p)]``, for SE(2) ``[I, (-p_y, p_x)^T]``.
    """
    W = _action_generators(group)
    n = p.shape[-1]
    return (p @ W[:n] + W[n]).reshape(p.shape[:-1] + (n, group.tangent_dim))


def _to_world(
    group: Group, T_AB: Array, p_B: Array, jacobians: bool
) -> tuple[Array, Array | None, Array | None]:
    """``p_A = T_AB * p_B`` and its derivatives w.r.t. ``T_AB`` (right) and ``p_B``.

    Shapes: ``T_AB (B, n+1, n+1)``, ``p_B (B, n)`` -> ``p_A (B, n)``,
    ``dp_A/dT_AB (B, n, d)``, ``dp_A/dp_B = R_AB (B, n, n)``.
    """
    R = group.rotation(T_AB)
    p_A = (R @ p_B[..., None])[..., 0] + group.translation(T_AB)
    if not jacobians:
        return p_A, None, None
    return p_A, R @ _point_jacobian(group, p_B), R


def _to_local(
    group: Group, T_AB: Array, p_A: Array, jacobians: bool
) -> tuple[Array, Array | None, Array | None]:
    """``p_B = T_AB^-1 * p_A`` and its derivatives w.r.t. ``T_AB`` (right) and ``p_A``.

    Shapes: ``T_AB (B, n+1, n+1)``, ``p_A (B, n)`` -> ``p_B (B, n)``,
    ``dp_B/dT_AB = -d(Exp(delta) p_B)/d delta (B, n, d)``, ``dp_B/dp_A = R_AB^T (B, n, n)``.
    """
    R = group.rotation(T_AB)
    p_B = ((p_A - group.translation(T_AB))[..., None, :] @ R)[..., 0, :]
    if not jacobians:
        return p_B, None, None
    return p_B, -_point_jacobian(group, p_B), np.swapaxes(R, -1, -2)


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


# --------------------------------------------------------------------------
# Factor types
# --------------------------------------------------------------------------


class Factor(abc.ABC):
    """Base class of factor types (see the module docstring for the contract)."""

    @property
    def name(self) -> str:
        fields = ", ".join(repr(getattr(self, f.name)) for f in dataclasses.fields(self))
        return f"{type(self).__name__}({fields})"

    @property
    @abc.abstractmethod
    def variable_groups(self) -> tuple[Group, ...]:
        """The manifold of each slot."""

    @property
    @abc.abstractmethod
    def residual_dim(self) -> int:
        """Dimension ``m`` of the residual."""

    @property
    @abc.abstractmethod
    def measurement_shape(self) -> tuple[int, ...] | None:
        """Shape of one measurement, ``None`` for factors without one."""

    @abc.abstractmethod
    def _evaluate(
        self, values: tuple[Array, ...], measurement: Array | None, jacobians: bool
    ) -> tuple[Array, Jacobians | None]:
        """Residual ``(B, m)`` and, when ``jacobians``, ``[J_i (B, m, d_i)]``."""

    def residual(self, values: tuple[Array, ...], measurement: Array | None = None) -> Array:
        """Unwhitened residual ``h(X) (-) z`` of shape ``(B, m)``."""
        return self._evaluate(values, measurement, jacobians=False)[0]

    def linearize(
        self, values: tuple[Array, ...], measurement: Array | None = None
    ) -> tuple[Array, Jacobians]:
        """Residual ``r (B, m)`` and Jacobians ``J_i (B, m, d_i)`` w.r.t. right perturbations."""
        r, J = self._evaluate(values, measurement, jacobians=True)
        assert J is not None
        return r, J

    def compiled_linearisation(self) -> Callable | None:
        """This type's compiled, whitened linearisation (the contract of :func:`swarmcal.kernels.linearisation`),
        ``None`` when it has none (the engine then uses :meth:`linearize`)."""
        return None


@dataclasses.dataclass(frozen=True)
class _MeasuredOnGroup(Factor):
    """A factor whose measurement is an element of ``group`` and whose residual is in its tangent."""

    group: Group

    @property
    def residual_dim(self) -> int:
        return self.group.tangent_dim

    @property
    def measurement_shape(self) -> tuple[int, ...]:
        return tuple(self.group.param_shape)


@dataclasses.dataclass(frozen=True)
class Prior(_MeasuredOnGroup):
    """Prior on one variable: ``r = X (-) z = Log(z^-1 X)`` (``x - z`` on R^n).

    Slots ``(group,)``; measurement ``z (B, *group.param_shape)``. Used for the
    T_WB(0) priors, the T_BS and t_BM calibration priors and anchors.
    """

    @property
    def variable_groups(self) -> tuple[Group, ...]:
        return (self.group,)

    def compiled_linearisation(self) -> Callable | None:
        from swarmcal import kernels  # compiled on first use (numba optional)

        return kernels.prior(self.group)

    def _evaluate(self, values, measurement, jacobians):
        (X,) = values
        r = self.group.minus(X, measurement)
        return r, [self.group.jr_inv(r)] if jacobians else None


@dataclasses.dataclass(frozen=True)
class Between(_MeasuredOnGroup):
    """Relative motion (the paper's odometry factor l_o).

    Slots ``(T_WB(t-1), T_WB(t))``; measurement ``z = T_{B(t-1) B(t)}``
    ``(B, *group.param_shape)``; ``r = Log(z^-1 T_WB(t-1)^-1 T_WB(t))``.
    """

    @property
    def variable_groups(self) -> tuple[Group, ...]:
        return (self.group, self.group)

    def compiled_linearisation(self) -> Callable | None:
        from swarmcal import kernels  # compiled on first use (numba optional)

        return kernels.between(self.group)

    def _evaluate(self, values, measurement, jacobians):
        G = self.group
        Xa, Xb = values
        D = G.compose(G.inverse(Xa), Xb)
        r = G.minus(D, measurement)
        if not jacobians:
            return r, None
        Jr_inv = G.jr_inv(r)
        return r, [-Jr_inv @ G.adjoint(G.inverse(D)), Jr_inv]


@dataclasses.dataclass(frozen=True)
class CalibratedBetween(Factor):
    """Relative motion whose measurement depends on ``params`` calibration parameters to first order.

    Slots ``(T_WB(t-1), T_WB(t), c)`` with ``c`` in R^p; measurement ``(B, q + d p)``: the motion
    ``z0`` at ``c = 0`` (``group.param_shape`` flattened, ``q`` values), then ``G (d, p)`` row-major
    (``d`` the tangent dimension); ``z(c) = z0 Exp(G c)`` and ``r = Log(z(c)^-1 T_WB(t-1)^-1 T_WB(t))``.
    For odometry integrated from velocity commands, ``c`` holds the commands' delay and the log of
    their turn-rate scale and ``G`` the derivative of the integrated motion
    (:func:`swarmcal.mrclam.problem.odometry_at`).
    """

    group: Group
    params: int

    @property
    def variable_groups(self) -> tuple[Group, ...]:
        return (self.group, self.group, Rn(self.params))

    @property
    def residual_dim(self) -> int:
        return self.group.tangent_dim

    @property
    def measurement_shape(self) -> tuple[int, ...]:
        return (int(np.prod(self.group.param_shape)) + self.group.tangent_dim * self.params,)

    def pack(self, z0: Array, G: Array) -> Array:
        """Measurements ``(B, q + d p)`` from motions ``z0 (B, *param_shape)`` and ``G (B, d, p)``."""
        B = len(z0)
        return np.concatenate([np.reshape(z0, (B, -1)), np.reshape(G, (B, -1))], axis=1)

    def compiled_linearisation(self) -> Callable | None:
        from swarmcal import kernels  # compiled on first use (numba optional)

        return kernels.calibrated_between(self.group)

    def _evaluate(self, values, measurement, jacobians):
        grp, (Xa, Xb, c) = self.group, values
        q = int(np.prod(grp.param_shape))
        z0 = measurement[..., :q].reshape(measurement.shape[:-1] + tuple(grp.param_shape))
        G = measurement[..., q:].reshape(measurement.shape[:-1] + (grp.tangent_dim, self.params))
        tau = (G @ c[..., None])[..., 0]
        r, J = Between(grp)._evaluate((Xa, Xb), grp.compose(z0, grp.exp(tau)), jacobians)
        if not jacobians:
            return r, None
        # z(c + e) = z(c) Exp(Jr(G c) G e) and Log(Exp(-u) Exp(r)) = r - Jl^-1(r) u to first order
        return r, J + [-grp.jl_inv(r) @ grp.jr(tau) @ G]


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
        from swarmcal import kernels  # compiled on first use (numba optional)

        return kernels.sensor_calibration(self.group)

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
        from swarmcal import kernels  # compiled on first use (numba optional)

        return kernels.marker_calibration(self.dim)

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
        from swarmcal import kernels  # compiled on first use (numba optional)

        return kernels.range_bearing(self.dim)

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


@dataclasses.dataclass(frozen=True)
class Marginal(Factor):
    """A linearised Gaussian over several variables: what eliminating others leaves on them.

    Slots ``groups``; measurement ``(B, sum q_i + m^2 + m)``: the linearisation points ``x0_i``
    (``group.param_shape`` flattened, ``q_i`` values each), then ``R (m, m)`` row-major and
    ``c (m,)``, ``m`` the sum of the tangent dimensions. ``r = R [x_0 (-) x0_0, x_1 (-) x0_1, ...] + c``,
    so ``|r|^2 = d^T R^T R d + 2 c^T R d + const`` in the steps ``d`` from ``x0``
    (:meth:`swarmcal.gbp.FactorGraph.marginalise` makes them; already whitened: sigma 1).
    """

    groups: tuple[Group, ...]

    @property
    def variable_groups(self) -> tuple[Group, ...]:
        return self.groups

    @property
    def residual_dim(self) -> int:
        return sum(g.tangent_dim for g in self.groups)

    @property
    def measurement_shape(self) -> tuple[int, ...]:
        m = self.residual_dim
        return (sum(int(np.prod(g.param_shape)) for g in self.groups) + m * m + m,)

    def pack(self, x0: list[Array], R: Array, c: Array) -> Array:
        """Measurements ``(B, ...)`` from the points ``x0[i] (B, *param_shape)``, ``R (B, m, m)``, ``c (B, m)``."""
        B = len(R)
        return np.concatenate([np.reshape(x, (B, -1)) for x in x0] + [np.reshape(R, (B, -1)), c], axis=1)

    def compiled_linearisation(self) -> Callable | None:
        from swarmcal import kernels  # compiled on first use (numba optional)

        return kernels.marginal(self.groups)

    def _evaluate(self, values, measurement, jacobians):
        m, lead = self.residual_dim, measurement.shape[:-1]
        q = np.cumsum([0] + [int(np.prod(g.param_shape)) for g in self.groups])
        R = measurement[..., q[-1]:q[-1] + m * m].reshape(lead + (m, m))
        steps = [g.minus(x, measurement[..., q[i]:q[i + 1]].reshape(lead + tuple(g.param_shape)))
                 for i, (g, x) in enumerate(zip(self.groups, values))]
        r = (R @ np.concatenate(steps, axis=-1)[..., None])[..., 0] + measurement[..., q[-1] + m * m:]
        if not jacobians:
            return r, None
        cols = np.cumsum([0] + [g.tangent_dim for g in self.groups])
        return r, [R[..., cols[i]:cols[i + 1]] @ g.jr_inv(d) for i, (g, d) in enumerate(zip(self.groups, steps))]


RangeBearing2D = RangeBearing(2)
RangeBearing3D = RangeBearing(3)
RangeBearingFourVariable2D = RangeBearingFourVariable(2)
RangeBearingFourVariable3D = RangeBearingFourVariable(3)

__all__ = [
    "Factor",
    "Prior",
    "Between",
    "SensorCalibration",
    "MarkerCalibration",
    "TagCalibration",
    "RangeBearing",
    "RangeBearingFourVariable",
    "Marginal",
    "RangeBearing2D",
    "RangeBearing3D",
    "RangeBearingFourVariable2D",
    "RangeBearingFourVariable3D",
]


@dataclasses.dataclass(frozen=True)
class Remote:
    """A factor owned by another robot, seen from a variable this robot owns.

    It is never linearised here: its factor-to-variable messages arrive over the
    network (``remote = True`` tells the GBP engine to skip it). Slot ``(group,)``.
    """

    group: Group
    remote = True
    residual_dim = 0

    @property
    def name(self) -> str:
        return f"Remote({self.group.name if hasattr(self.group, 'name') else self.group})"

    @property
    def variable_groups(self) -> tuple[Group, ...]:
        return (self.group,)
