"""Compiled (numba) Lie maths on single elements: the scalar code that the compiled linearisations of
the factor types (:mod:`swarmcal.factors`) and the engine's compiled passes (:mod:`swarmcal.gbp.compiled`)
share.

It owns the jit decorators (numba optional: ``pip install 'swarmcal[fast]'``), the coefficient
functions with the series thresholds of :mod:`swarmcal.lie._base`, 3-vector helpers, and ``Exp``,
``Log``, ``minus``, inverses, adjoints and Jacobians of SE(3) and SE(2) written element by element with
the formulas, branches and order of operations of :mod:`swarmcal.lie`, so that compiled code agrees
with the numpy groups to rounding; and :func:`group_kind`, the codes of the groups that have them.

Conventions: as :mod:`swarmcal.lie` (tangents translation first, perturbations on the right,
``X Exp(d)``). 3-vectors are tuples (registers); poses ``(4, 4)`` or ``(3, 3)`` arrays; results that
are matrices go into ``out`` arrays given by the caller (work arrays allocated once per kernel call).
The helpers that take arrays are inlined into their callers (:data:`jit_inline`): a call with array
views costs more than their arithmetic.

``AVAILABLE`` says whether numba is importable; without it the decorators return the plain Python
functions (the engine then runs its numpy backend and never calls them). Note that numba's on-disk
cache is keyed on each kernel's own file: after editing this module, clear ``__pycache__`` of the
modules whose kernels call it (or touch them) so that they recompile.
"""

from __future__ import annotations

import numpy as np

from swarmcal.lie._base import COT_C_SERIES, SINC_C_SERIES, SINC_SERIES, Group
from swarmcal.lie._rn import Rn
from swarmcal.lie._se2 import SE2
from swarmcal.lie._se3 import Q_C3_SERIES, SE3
from swarmcal.lie._so3 import LOG_QUATERNION_BELOW, LOG_SERIES_BELOW

try:
    import numba
except ImportError:  # the engine falls back to its numpy backend
    numba = None

AVAILABLE = numba is not None

if AVAILABLE:
    _options = dict(cache=True, nogil=True, error_model="numpy")
    #: no NaN/inf assumptions (the kernels test for them); reassociation lets sums vectorise (the lane
    #: vectors' arithmetic takes no fast-math flags: each lane keeps IEEE order, with explicit fused
    #: multiply-adds)
    jit = numba.njit(**_options, fastmath={"reassoc", "contract", "arcp"})
    #: the Lie algebra keeps IEEE evaluation order, as numpy does, to agree with it to rounding
    jit_exact = numba.njit(**_options)
    #: and inlines its helpers that take arrays: a call with array views costs more than their arithmetic
    jit_inline = numba.njit(**_options, inline="always")
else:
    def jit(f):
        return f

    jit_exact = jit_inline = jit


# -- coefficient functions and 3-vectors; SE(3): poses ``(4, 4)``, tangents ``(rho, phi)`` --------------

_SINC_BELOW, _SINC_COEFFS = SINC_SERIES
_SINC_C_BELOW, _SINC_C_COEFFS = SINC_C_SERIES
_COT_C_BELOW, _COT_C_COEFFS = COT_C_SERIES
_Q_C3_BELOW, _Q_C3_COEFFS = Q_C3_SERIES


@jit_exact
def series(t, coeffs):
    """``sum_k coeffs[k] t^(2k)`` by Horner's rule in ``t^2`` (as ``lie._base.series_or_closed``)."""
    t2 = t * t
    s = coeffs[len(coeffs) - 1]
    for k in range(len(coeffs) - 2, -1, -1):
        s = s * t2 + coeffs[k]
    return s


@jit_exact
def sinc(t):
    """``sin(t) / t``."""
    return series(t, _SINC_COEFFS) if abs(t) < _SINC_BELOW else np.sin(t) / t


@jit_exact
def cosc(t):
    """``(1 - cos(t)) / t^2 = sinc(t / 2)^2 / 2``."""
    s = sinc(0.5 * t)
    return 0.5 * s * s


@jit_exact
def sinc_c(t):
    """``(t - sin(t)) / t^3``."""
    return series(t, _SINC_C_COEFFS) if abs(t) < _SINC_C_BELOW else (t - np.sin(t)) / (t * t * t)


@jit_exact
def cot_c(t):
    """``(1 - (t/2) cot(t/2)) / t^2``."""
    if abs(t) < _COT_C_BELOW:
        return series(t, _COT_C_COEFFS)
    h = 0.5 * t
    return (1.0 - h * np.cos(h) / np.sin(h)) / (t * t)


@jit_exact
def q_c2(t):
    """``(t^2 + 2 cos(t) - 2) / (2 t^4)`` (as ``lie._se3._q_c2``)."""
    h = 0.5 * t
    return sinc_c(h) * (1.0 + sinc(h)) / 8.0


@jit_exact
def q_c3(t):
    """``(2 t - 3 sin(t) + t cos(t)) / (2 t^5)`` (as ``lie._se3._q_c3``)."""
    if abs(t) < _Q_C3_BELOW:
        return series(t, _Q_C3_COEFFS)
    return (3.0 * sinc_c(t) - cosc(t)) / (2.0 * t * t)


@jit_exact
def dot3(a, b):
    return a[0] * b[0] + a[1] * b[1] + a[2] * b[2]


@jit_exact
def cross3(a, b):
    return (a[1] * b[2] - a[2] * b[1], a[2] * b[0] - a[0] * b[2], a[0] * b[1] - a[1] * b[0])


@jit_exact
def scaled3(c, a):
    return (c * a[0], c * a[1], c * a[2])


@jit_exact
def wrap_angle_scalar(a):
    """``a`` wrapped to (-pi, pi] (as ``lie.wrap_angle``)."""
    r = np.pi - np.mod(np.pi - a, 2.0 * np.pi)
    return r + 2.0 * np.pi if r <= -np.pi else r


@jit_inline
def matmul(A, B, out):
    """``out (p, s) = A (p, q) B (q, s)`` (``out`` is neither)."""
    for i in range(A.shape[0]):
        for j in range(B.shape[1]):
            s = 0.0
            for k in range(A.shape[1]):
                s += A[i, k] * B[k, j]
            out[i, j] = s


@jit_inline
def diag_skew_sym(diag, v, m, u, out):
    """``out (3, 3) = diag I + hat(v) + m u^T + u m^T`` (as ``lie._so3.diag_skew_sym``)."""
    for i in range(3):
        out[i, i] = diag + 2.0 * (m[i] * u[i])
    for i, j, k in ((0, 1, 2), (1, 2, 0), (2, 0, 1)):
        sym = m[i] * u[j] + u[i] * m[j]
        out[i, j] = sym - v[k]
        out[j, i] = sym + v[k]


@jit_inline
def quadratic(phi, theta, a, b, out):
    """``out (3, 3) = I + a K + b K^2`` for ``K = hat(phi)``, ``theta = |phi|`` (as ``lie._so3.quadratic``)."""
    diag_skew_sym(1.0 - b * theta * theta, scaled3(a, phi), scaled3(0.5 * b, phi), phi, out)


@jit_inline
def q_matrix(rho, phi, theta, out):
    """Barfoot's ``Q(rho, phi)`` into ``out (3, 3)``, in the closed form of ``lie._se3._q_matrix``."""
    c1, c2, c3 = sinc_c(theta), q_c2(theta), q_c3(theta)
    s = dot3(phi, rho)
    a, b = 0.5 - c2 * theta * theta, (2.0 * c2 - c1) * s
    v = (a * rho[0] + b * phi[0], a * rho[1] + b * phi[1], a * rho[2] + b * phi[2])
    c = c3 * s
    m = (c1 * rho[0] - c * phi[0], c1 * rho[1] - c * phi[1], c1 * rho[2] - c * phi[2])
    diag_skew_sym(2.0 * s * (c3 * theta * theta - c1), v, m, phi, out)


@jit_exact
def so3_log_quaternion(R):
    """Rotation vector (3-tuple) of ``R[:3, :3]`` via its quaternion by Shepperd's method (as
    ``SO3Group._log_quaternion``); robust near pi."""
    sxy, sxz, syz = R[0, 1] + R[1, 0], R[0, 2] + R[2, 0], R[1, 2] + R[2, 1]
    wx, wy, wz = R[2, 1] - R[1, 2], R[0, 2] - R[2, 0], R[1, 0] - R[0, 1]
    r00, r11, r22 = R[0, 0], R[1, 1], R[2, 2]
    d = (1.0 + r00 - r11 - r22, 1.0 - r00 + r11 - r22, 1.0 - r00 - r11 + r22, 1.0 + r00 + r11 + r22)
    k = 0  # the row of 4 q q^T with the largest diagonal 4 q_k^2 (the first of equals, as np.argmax)
    for i in range(1, 4):
        if d[i] > d[k]:
            k = i
    if k == 0:
        q = (d[0], sxy, sxz, wx)
    elif k == 1:
        q = (sxy, d[1], syz, wy)
    elif k == 2:
        q = (sxz, syz, d[2], wz)
    else:
        q = (wx, wy, wz, d[3])
    scale = (-1.0 if q[3] < 0.0 else 1.0) / np.sqrt(q[0] * q[0] + q[1] * q[1] + q[2] * q[2] + q[3] * q[3])
    v = scaled3(scale, q)
    w = q[3] * scale
    n = np.sqrt(dot3(v, v))
    if n < LOG_SERIES_BELOW:
        return scaled3(2.0 / w - (2.0 / 3.0) * n * n / (w * w * w), v)
    return scaled3(2.0 * np.arctan2(n, w) / n, v)


@jit_inline
def so3_log(R):
    """Rotation vector (3-tuple), angle in [0, pi], of the rotation ``R[:3, :3]`` (of a rotation or a
    pose), as ``SO3Group.log``: from the skew part and the trace, via the quaternion above 2 pi / 3."""
    c = 0.5 * (R[0, 0] + R[1, 1] + R[2, 2] - 1.0)
    if c < LOG_QUATERNION_BELOW:
        return so3_log_quaternion(R)
    w = (0.5 * (R[2, 1] - R[1, 2]), 0.5 * (R[0, 2] - R[2, 0]), 0.5 * (R[1, 0] - R[0, 1]))
    s = np.sqrt(dot3(w, w))
    return scaled3(1.0 + s * s / 6.0 if s < LOG_SERIES_BELOW else np.arctan2(s, c) / s, w)


@jit_inline
def se3_log(T):
    """``Log(T) = (rho, phi)`` (3-tuples) of a pose ``T (4, 4)``: ``(Jl(phi)^-1 t, Log(R))`` (as ``SE3Group.log``)."""
    phi = so3_log(T)
    t = (T[0, 3], T[1, 3], T[2, 3])
    w = cross3(phi, t)
    u = cross3(phi, w)
    c = cot_c(np.sqrt(dot3(phi, phi)))
    return (t[0] - 0.5 * w[0] + c * u[0], t[1] - 0.5 * w[1] + c * u[1], t[2] - 0.5 * w[2] + c * u[2]), phi


@jit_inline
def se3_exp(rho, phi, out):
    """``out (4, 4) = Exp(rho, phi) = [[Exp(phi), Jl(phi) rho], [0, 1]]`` (as ``SE3Group.exp``)."""
    theta = np.sqrt(dot3(phi, phi))
    a, b = sinc(theta), cosc(theta)
    quadratic(phi, theta, a, b, out)
    w = cross3(phi, rho)
    u = cross3(phi, w)
    c = sinc_c(theta)
    for i in range(3):
        out[i, 3] = rho[i] + b * w[i] + c * u[i]
        out[3, i] = 0.0
    out[3, 3] = 1.0


@jit_inline
def pose_inverse(T, out):
    """``out = T^-1 = [[R^T, -R^T t], [0, 1]]`` of a pose ``T (n + 1, n + 1)`` (SE(2) or SE(3))."""
    n = T.shape[0] - 1
    for i in range(n):
        s = 0.0
        for j in range(n):
            out[i, j] = T[j, i]
            s += T[j, i] * T[j, n]
        out[i, n] = -s
        out[n, i] = 0.0
    out[n, n] = 1.0


@jit_inline
def se3_minus(Y, X, work):
    """``Y (-) X = Log(X^-1 Y)`` as ``(rho, phi)`` for poses ``(4, 4)`` (``work (2, 4, 4)``)."""
    pose_inverse(X, work[0])
    matmul(work[0], Y, work[1])
    return se3_log(work[1])


@jit_inline
def se3_inverse_adjoint(T, work, out):
    """``out (6, 6) = Ad(T^-1) = [[R, hat(t) R], [0, R]]`` with ``R, t`` of ``T^-1`` (``work (4, 4)``)."""
    pose_inverse(T, work)
    for j in range(3):
        col = cross3((work[0, 3], work[1, 3], work[2, 3]), (work[0, j], work[1, j], work[2, j]))
        for i in range(3):
            out[i, j] = out[i + 3, j + 3] = work[i, j]
            out[i, j + 3] = col[i]
            out[i + 3, j] = 0.0


@jit_inline
def se3_inverse_jacobians(rho, phi, Jr, Jl, work):
    """``Jr = jr_inv(tau)``, ``Jl = jl_inv(tau)`` ``(6, 6)`` of ``tau = (rho, phi)``, as
    ``SE3Group.inverse_jacobians``: ``Jl = [[Ji, -Ji Q Ji], [0, Ji]]`` with ``Ji = Jl(phi)^-1``,
    ``Jr`` the same with each 3x3 block transposed (``work (3, 3, 3)``)."""
    theta = np.sqrt(dot3(phi, phi))
    Ji, Q, JiQ = work[0], work[1], work[2]
    quadratic(phi, theta, -0.5, cot_c(theta), Ji)
    q_matrix(rho, phi, theta, Q)
    matmul(Ji, Q, JiQ)
    matmul(JiQ, Ji, Q)
    for i in range(3):
        for j in range(3):
            Jl[i, j] = Jl[i + 3, j + 3] = Ji[i, j]
            Jl[i, j + 3] = -Q[i, j]
            Jl[i + 3, j] = 0.0
    for i in range(6):
        for j in range(6):
            Jr[i, j] = Jl[i - i % 3 + j % 3, j - j % 3 + i % 3]


@jit_inline
def se3_point_jacobian(p, sign, out):
    """``out (3, 6) = sign [I, -hat(p)] = sign d(Exp(d) p) / dd`` at ``d = 0``."""
    for i in range(3):
        for j in range(3):
            out[i, j] = sign if i == j else 0.0
        out[i, i + 3] = 0.0
    out[0, 4], out[0, 5] = sign * p[2], -sign * p[1]
    out[1, 3], out[1, 5] = -sign * p[2], sign * p[0]
    out[2, 3], out[2, 4] = sign * p[1], -sign * p[0]


# -- SE(2): poses ``(3, 3)``, tangents ``(x, y, theta)`` (3-tuples), as ``lie._se2`` ----------------


@jit_inline
def se2_angle(T):
    """Heading in (-pi, pi] of a pose ``T (3, 3)`` (as ``SO2Group.angle``)."""
    a = np.arctan2(T[1, 0], T[0, 0])
    return np.pi if a == -np.pi else a


@jit_inline
def se2_log(T):
    """``Log(T) = (V^-1 t, theta)`` of a pose ``T (3, 3)`` (as ``SE2Group.log``)."""
    theta = se2_angle(T)
    tx, ty = T[0, 2], T[1, 2]
    h = 1.0 - theta * theta * cot_c(theta)
    half = 0.5 * theta
    return (h * tx + half * ty, -half * tx + h * ty, theta)


@jit_inline
def se2_exp(tau, out):
    """``out (3, 3) = Exp(tau) = [[R(theta), V(theta) (x, y)], [0, 1]]`` (as ``SE2Group.exp``)."""
    x, y, theta = tau
    a = sinc(theta)
    b = theta * cosc(theta)
    c, s = np.cos(theta), np.sin(theta)
    out[0, 0], out[0, 1], out[0, 2] = c, -s, a * x - b * y
    out[1, 0], out[1, 1], out[1, 2] = s, c, b * x + a * y
    out[2, 0], out[2, 1], out[2, 2] = 0.0, 0.0, 1.0


@jit_inline
def se2_minus(Y, X, work):
    """``Y (-) X = Log(X^-1 Y)`` (a 3-tuple) for poses ``(3, 3)`` (``work (2, 3, 3)``)."""
    pose_inverse(X, work[0])
    matmul(work[0], Y, work[1])
    return se2_log(work[1])


@jit_exact
def se2_jr_column(tau):
    """``(c x - d y, d x + c y)``, ``c = (theta - sin) / theta^2``, ``d = (1 - cos) / theta^2`` (as
    ``SE2Group._jr_column``)."""
    x, y, theta = tau
    c = theta * sinc_c(theta)
    d = cosc(theta)
    return (c * x - d * y, d * x + c * y)


@jit_inline
def se2_jr(tau, out):
    """``out (3, 3) = jr(tau) = [[a, b, v_x], [-b, a, v_y], [0, 0, 1]]`` (as ``SE2Group.jr``)."""
    theta = tau[2]
    a, b = sinc(theta), theta * cosc(theta)
    v = se2_jr_column(tau)
    out[0, 0], out[0, 1], out[0, 2] = a, b, v[0]
    out[1, 0], out[1, 1], out[1, 2] = -b, a, v[1]
    out[2, 0], out[2, 1], out[2, 2] = 0.0, 0.0, 1.0


@jit_inline
def se2_jr_inv(tau, out):
    """``out (3, 3) = jr(tau)^-1 = [[M^-1, -M^-1 v], [0, 1]]``, ``M^-1 = [[h, -theta/2], [theta/2, h]]``
    (as ``SE2Group.jr_inv``)."""
    theta = tau[2]
    h, b = 1.0 - theta * theta * cot_c(theta), -0.5 * theta
    v = se2_jr_column(tau)
    out[0, 0], out[0, 1], out[0, 2] = h, b, -(h * v[0] + b * v[1])
    out[1, 0], out[1, 1], out[1, 2] = -b, h, -(-b * v[0] + h * v[1])
    out[2, 0], out[2, 1], out[2, 2] = 0.0, 0.0, 1.0


@jit_inline
def se2_inverse_adjoint(T, work, out):
    """``out (3, 3) = Ad(T^-1) = [[R, (t_y, -t_x)^T], [0, 1]]`` with ``R, t`` of ``T^-1`` (``work (3, 3)``)."""
    pose_inverse(T, work)
    out[0, 0], out[0, 1], out[0, 2] = work[0, 0], work[0, 1], work[1, 2]
    out[1, 0], out[1, 1], out[1, 2] = work[1, 0], work[1, 1], -work[0, 2]
    out[2, 0], out[2, 1], out[2, 2] = 0.0, 0.0, 1.0


@jit_inline
def se2_point_jacobian(p, sign, out):
    """``out (2, 3) = sign [I, (-p_y, p_x)^T] = sign d(Exp(d) p) / dd`` at ``d = 0``."""
    out[0, 0], out[0, 1], out[0, 2] = sign, 0.0, -sign * p[1]
    out[1, 0], out[1, 1], out[1, 2] = 0.0, sign, sign * p[0]


#: codes of the groups whose ``plus`` and ``minus`` are compiled (:func:`group_kind`)
GROUP_RN, GROUP_SE3, GROUP_SE2 = 0, 1, 2


def group_kind(group: Group) -> int | None:
    """The code of ``group`` for the compiled ``minus`` and ``plus`` (:func:`swarmcal.gbp.compiled.moves`,
    :func:`~swarmcal.gbp.compiled.shift`, ``Marginal``'s kernel): ``GROUP_RN``, ``GROUP_SE3``, ``GROUP_SE2``,
    or ``None`` when they are not compiled (use the group's numpy code)."""
    if isinstance(group, Rn):
        return GROUP_RN
    return GROUP_SE3 if group is SE3 else GROUP_SE2 if group is SE2 else None
