"""Compiled kernels of the GBP hot path (numba; optional: ``pip install 'swarmcal[fast]'``).

Each kernel is one pass over the rows of a factor batch, a store or an edge set and does
per row what the numpy backend of :mod:`swarmcal.gbp` does per batch, with the same
formulas (information form for factors of at most two slots, the matrix inversion lemma in
the residual space for more, the same relative jitter), so both backends agree to rounding.
The per-row algebra of small matrices runs in registers and L1 instead of through thousands
of numpy calls on intermediate arrays. The kernels are serial: threads did not pay on the
shared 2-core machine, where one busy core stalls every parallel call.

The linearisation kernels (one per factor type, :func:`linearisation`) write each factor's
whitened residual and Jacobians with the formulas of :mod:`swarmcal.factors` and
:mod:`swarmcal.lie`, the same branches and the same order of operations, so they agree with
``factor.linearize`` to rounding; :func:`moves` does the same for the re-expression moves.

``AVAILABLE`` says whether numba is importable; without it these are plain Python functions
that the engine never calls (it uses its numpy backend).
"""

from __future__ import annotations

from collections.abc import Callable, Hashable

import numpy as np

from swarmcal.factors import Between, MarkerCalibration, Prior, RangeBearing, SensorCalibration
from swarmcal.lie import SE3, Group, Rn
from swarmcal.lie._base import COT_C_SERIES, SINC_C_SERIES, SINC_SERIES
from swarmcal.lie._se3 import Q_C3_SERIES
from swarmcal.lie._so3 import LOG_QUATERNION_BELOW, LOG_SERIES_BELOW

try:
    import numba
except ImportError:  # the engine falls back to its numpy backend
    numba = None

AVAILABLE = numba is not None

if AVAILABLE:
    _options = dict(cache=True, nogil=True, error_model="numpy")
    # the message kernels: no NaN/inf assumptions (the kernels test for them); reassociation lets sums vectorise
    _jit = numba.njit(**_options, fastmath={"reassoc", "contract", "arcp"})
    # the Lie algebra keeps IEEE evaluation order, as numpy does, to agree with it to rounding
    _jit_exact = numba.njit(**_options)
    # and inlines its helpers that take arrays: a call with array views costs more than their arithmetic
    _jit_inline = numba.njit(**_options, inline="always")
else:
    def _jit(f):
        return f

    _jit_exact = _jit_inline = _jit

#: factor rows processed together, one per SIMD lane (two AVX2 registers of doubles)
LANES = 8


@_jit
def _cholesky(P, n, L):
    """Lower Cholesky factor ``L[:n, :n]`` of the SPD ``P[:n, :n]`` (lower triangle read)."""
    for j in range(n):
        s = P[j, j]
        for k in range(j):
            s -= L[j, k] * L[j, k]
        d = np.sqrt(s)
        L[j, j] = d
        for i in range(j + 1, n):
            s = P[i, j]
            for k in range(j):
                s -= L[i, k] * L[j, k]
            L[i, j] = s / d


@_jit
def _lane_quad(P, n, A, q, p, L, R, X, out):
    """``out[:p, :q] = A[:n, :p]^T P^-1 A[:n, :q]`` on every lane (last axis) for SPD ``P[:n, :n]``
    (lower triangle read; ``L``, ``R`` (reciprocal diagonal), ``X``: work arrays)."""
    for j in range(n):  # Cholesky P = L L^T
        for l in range(LANES):
            L[j, j, l] = P[j, j, l]
        for k in range(j):
            for l in range(LANES):
                L[j, j, l] -= L[j, k, l] * L[j, k, l]
        for l in range(LANES):
            L[j, j, l] = np.sqrt(L[j, j, l])
            R[j, l] = 1.0 / L[j, j, l]
        for i in range(j + 1, n):
            for l in range(LANES):
                L[i, j, l] = P[i, j, l]
            for k in range(j):
                for l in range(LANES):
                    L[i, j, l] -= L[i, k, l] * L[j, k, l]
            for l in range(LANES):
                L[i, j, l] *= R[j, l]
    for c in range(q):  # X = L^-1 A
        for i in range(n):
            for l in range(LANES):
                X[i, c, l] = A[i, c, l]
            for k in range(i):
                for l in range(LANES):
                    X[i, c, l] -= L[i, k, l] * X[k, c, l]
            for l in range(LANES):
                X[i, c, l] *= R[i, l]
    for a in range(p):  # out = X[:, :p]^T X
        for b in range(q):
            for l in range(LANES):
                out[a, b, l] = 0.0
            for r in range(n):
                for l in range(LANES):
                    out[a, b, l] += X[r, a, l] * X[r, b, l]


@_jit
def _lane_products(Jw, m, ca, da, cb, db, out):
    """``out[:da, :db] = Jw[:m, ca + a]^T Jw[:m, cb[b]]`` on every lane (``cb (db,)``: columns)."""
    for a in range(da):
        for b in range(db):
            for l in range(LANES):
                out[a, b, l] = 0.0
            for r in range(m):
                for l in range(LANES):
                    out[a, b, l] += Jw[r, ca + a, l] * Jw[r, cb[b], l]


@_jit
def _emit(msg, l, d, lam, step, old_eta, old_lam, e, damping, eta):
    """Finish lane ``l``'s message ``[Lambda | -eta] = msg[:d, :d + 1, l]`` (regulariser ``lam`` on the
    diagonal, re-expressed by the variable's move ``step (d,)``, damped towards ``old_eta/old_lam[e]``)
    and store it there; returns False (storing nothing) if it is not finite."""
    for a in range(d):
        msg[a, a, l] += lam
    moved = False
    for b in range(d):
        moved = moved or step[b] != 0.0
    for a in range(d):
        s = -msg[a, d, l]
        if moved:
            for b in range(d):
                s -= msg[a, b, l] * step[b]
        eta[a] = s
    if damping > 0.0:
        for a in range(d):
            eta[a] = eta[a] * (1.0 - damping) + damping * old_eta[e, a]
            for b in range(d):
                msg[a, b, l] = msg[a, b, l] * (1.0 - damping) + damping * old_lam[e, a, b]
    for a in range(d):
        if not np.isfinite(eta[a]):
            return False
        for b in range(d):
            if not np.isfinite(msg[a, b, l]):
                return False
    for a in range(d):
        old_eta[e, a] = eta[a]
        for b in range(d):
            old_lam[e, a, b] = msg[a, b, l]
    return True


@_jit
def factor_messages(JR, lo, offsets, scale, lam, upd, v2f_eta, v2f_lam, step, f2v_eta, f2v_lam,
                    jitter, damping):
    """Replace the delivered factor-to-variable messages of the factor rows ``lo + f``.

    ``JR (n, m, D + 1)``: whitened ``[J_0 | ... | r]`` of rows ``lo .. lo + n``, scaled here by
    ``scale (n,)`` (the square root of the robust weight). Indexed by batch row: ``lam``
    (regulariser), ``upd (S, rows)`` (delivered), per slot ``v2f_eta/v2f_lam`` (incoming) and
    ``f2v_eta/f2v_lam`` (written). ``step[k] (n, d_k)``: the move of slot ``k``'s variable since
    it sent its point (zero if none). Rows are processed ``LANES`` at a time, one per SIMD lane.
    Returns the number of non-finite messages discarded.
    """
    n, m = JR.shape[0], JR.shape[1]
    S = len(offsets) - 1
    D = offsets[S]
    w = m + 1
    for k in range(S):
        w = max(w, offsets[k + 1] - offsets[k] + 1)
    Jw = np.empty((m, D + 1, LANES))
    A = np.empty((w, w, LANES))
    B = np.empty((w, w, LANES))
    L = np.empty((w, w, LANES))
    R = np.empty((w, LANES))
    X = np.empty((w, w, LANES))
    msg = np.empty((w, w, LANES))
    Q = np.empty((w, w, LANES))
    GY = np.empty((S, m, m + 1, LANES))
    colsq = np.empty((D, LANES))
    lam_l = np.empty(LANES)
    nugget = np.empty(LANES)
    rows = np.empty(LANES, dtype=np.int64)
    cols = np.empty(w, dtype=np.int64)
    eta = np.empty(w)
    bad = 0
    for g in range(0, n, LANES):
        wanted = False
        for l in range(LANES):
            rows[l] = min(g + l, n - 1)  # lanes past the end repeat the last row and store nothing
            for k in range(S):
                wanted = wanted or (g + l < n and upd[k, lo + rows[l]])
        if not wanted:
            continue
        for l in range(LANES):
            f = rows[l]
            for r in range(m):
                for c in range(D + 1):
                    Jw[r, c, l] = JR[f, r, c] * scale[f]
            lam_l[l] = lam[lo + f]
            total = 0.0
            for k in range(S):
                for a in range(offsets[k + 1] - offsets[k]):
                    total += v2f_lam[k][lo + f, a, a]
            nugget[l] = total
        for c in range(D):
            for l in range(LANES):
                colsq[c, l] = 0.0
            for r in range(m):
                for l in range(LANES):
                    colsq[c, l] += Jw[r, c, l] * Jw[r, c, l]
            for l in range(LANES):
                nugget[l] += colsq[c, l]
        for l in range(LANES):
            nugget[l] = jitter * jitter * (nugget[l] / D + lam_l[l]) + 1e-300
        if S <= 2:  # information form: one inverse of the other slot's joint block
            for i in range(S):
                oi, di = offsets[i], offsets[i + 1] - offsets[i]
                for b in range(di + 1):
                    cols[b] = oi + b if b < di else D
                _lane_products(Jw, m, oi, di, cols, di + 1, msg)  # msg = J_i^T [J_i | r]
                if S == 2:
                    j = 1 - i
                    oj, dj = offsets[j], offsets[j + 1] - offsets[j]
                    _lane_products(Jw, m, oj, dj, cols, di + 1, B)  # B = J_j^T [J_i | r] - [0 | eta_j]
                    for b in range(dj):
                        cols[b] = oj + b
                    _lane_products(Jw, m, oj, dj, cols, dj, A)  # A = J_j^T J_j + Lambda_j + lam I
                    for l in range(LANES):
                        e = lo + rows[l]
                        for a in range(dj):
                            for b in range(dj):
                                A[a, b, l] += v2f_lam[j][e, a, b]
                            A[a, a, l] += lam_l[l]
                            A[a, a, l] += jitter * A[a, a, l] + nugget[l]
                            B[a, di, l] -= v2f_eta[j][e, a]
                    _lane_quad(A, dj, B, di + 1, di, L, R, X, Q)
                    for a in range(di):
                        for b in range(di + 1):
                            for l in range(LANES):
                                msg[a, b, l] -= Q[a, b, l]
                for l in range(LANES):
                    e = lo + rows[l]
                    if g + l < n and upd[i, e]:
                        if not _emit(msg, l, di, lam_l[l], step[i][rows[l]], f2v_eta[i], f2v_lam[i], e,
                                     damping, eta):
                            bad += 1
        else:  # residual space: G_k | y_k = J_k C_k [J_k^T | eta_k] per slot, then S_i per target
            for k in range(S):
                ok, dk = offsets[k], offsets[k + 1] - offsets[k]
                for l in range(LANES):
                    e = lo + rows[l]
                    for a in range(dk):
                        for b in range(dk):
                            A[a, b, l] = v2f_lam[k][e, a, b]
                        A[a, a, l] += lam_l[l]
                        A[a, a, l] += jitter * (colsq[ok + a, l] + A[a, a, l]) + nugget[l]
                        B[a, m, l] = v2f_eta[k][e, a]
                for a in range(dk):
                    for r in range(m):
                        for l in range(LANES):
                            B[a, r, l] = Jw[r, ok + a, l]
                _lane_quad(A, dk, B, m + 1, m, L, R, X, GY[k])
            for i in range(S):
                oi, di = offsets[i], offsets[i + 1] - offsets[i]
                for a in range(m):  # A = [sum G_k | sum y_k] over the other slots, + I
                    for b in range(m + 1):
                        for l in range(LANES):
                            A[a, b, l] = 0.0
                        for k in range(S):
                            if k != i:
                                for l in range(LANES):
                                    A[a, b, l] += GY[k, a, b, l]
                    for l in range(LANES):
                        A[a, a, l] += 1.0
                for a in range(m):  # B = [J_i | r + sum y_k]
                    for b in range(di):
                        for l in range(LANES):
                            B[a, b, l] = Jw[a, oi + b, l]
                    for l in range(LANES):
                        B[a, di, l] = Jw[a, D, l] + A[a, m, l]
                _lane_quad(A, m, B, di + 1, di, L, R, X, msg)
                for l in range(LANES):
                    e = lo + rows[l]
                    if g + l < n and upd[i, e]:
                        if not _emit(msg, l, di, lam_l[l], step[i][rows[l]], f2v_eta[i], f2v_lam[i], e,
                                     damping, eta):
                            bad += 1
    return bad


@_jit
def accumulate(eta, lam, var, f2v_eta, f2v_lam, n):
    """``eta[var[f]] += f2v_eta[f]``, ``lam[var[f]] += f2v_lam[f]`` for edges ``f < n``."""
    d = eta.shape[1]
    for f in range(n):
        v = var[f]
        for a in range(d):
            eta[v, a] += f2v_eta[f, a]
            for b in range(d):
                lam[v, a, b] += f2v_lam[f, a, b]


@_jit
def newton_steps(eta, lam, fixed, remote, jitter, step, informed):
    """Symmetrise beliefs ``lam (n, d, d)`` in place and solve ``step = (lam + jitter)^-1 eta`` on the
    informed variables (not fixed, not remote, non-zero trace; flagged in ``informed (n,)``), zero
    elsewhere and where the solution is not finite. Returns the number of non-finite steps."""
    n, d = eta.shape
    bad = 0
    A = np.empty((d, d))
    L = np.empty((d, d))
    x = np.empty(d)
    for v in range(n):
        trace = 0.0
        for a in range(d):
            for b in range(a):
                s = 0.5 * (lam[v, a, b] + lam[v, b, a])
                lam[v, a, b] = s
                lam[v, b, a] = s
            trace += lam[v, a, a]
        informed[v] = not fixed[v] and not remote[v] and trace > 0.0
        for a in range(d):
            step[v, a] = 0.0
        if not informed[v]:
            continue
        nugget = jitter * jitter * trace / d + 1e-300
        for a in range(d):
            for b in range(d):
                A[a, b] = lam[v, a, b]
            A[a, a] += jitter * lam[v, a, a] + nugget
        _cholesky(A, d, L)
        for i in range(d):  # L L^T x = eta
            s = eta[v, i]
            for k in range(i):
                s -= L[i, k] * x[k]
            x[i] = s / L[i, i]
        for i in range(d - 1, -1, -1):
            s = x[i]
            for k in range(i + 1, d):
                s -= L[k, i] * x[k]
            x[i] = s / L[i, i]
        finite = True
        for a in range(d):
            finite = finite and np.isfinite(x[a])
        if finite:
            for a in range(d):
                step[v, a] = x[a]
        else:
            bad += 1
    return bad


@_jit
def reexpress(var, f2v_eta, f2v_lam, step, n):
    """``f2v_eta[f] -= f2v_lam[f] step[var[f]]`` for edges ``f < n``: messages follow their variable."""
    d = f2v_eta.shape[1]
    for f in range(n):
        v = var[f]
        for a in range(d):
            s = 0.0
            for b in range(d):
                s += f2v_lam[f, a, b] * step[v, b]
            f2v_eta[f, a] -= s


@_jit
def outgoing(var, upd, belief_eta, belief_lam, values, fixed, remote, f2v_eta, f2v_lam,
             v2f_eta, v2f_lam, v2f_x, fixed_information, n):
    """Variable-to-factor messages (belief divided by the factor's message) and the variables' points
    ``values (vars, p)`` (flattened) on the delivered edges ``upd (n,)``; fixed variables send a
    delta (``fixed_information I``), remote ones (whose messages arrive from the network) nothing."""
    d, p = belief_eta.shape[1], values.shape[1]
    for f in range(n):
        if not upd[f]:
            continue
        v = var[f]
        for a in range(d):
            if remote[v] or fixed[v]:
                v2f_eta[f, a] = 0.0
                for b in range(d):
                    v2f_lam[f, a, b] = 0.0
                if fixed[v]:
                    v2f_lam[f, a, a] = fixed_information
            else:
                v2f_eta[f, a] = belief_eta[v, a] - f2v_eta[f, a]
                for b in range(d):
                    v2f_lam[f, a, b] = belief_lam[v, a, b] - f2v_lam[f, a, b]
        for c in range(p):
            v2f_x[f, c] = values[v, c]


# -- linearisation: whitened residuals and Jacobians, per factor type ----------------------------
#
# Each kernel loops over the rows of a chunk and writes ``JR[f] = [J_0 | ... | r] / sigma[f]``
# (residual rows divided by their sigma) with the formulas of swarmcal.factors and swarmcal.lie,
# evaluated in the same order and with the same branches. 3-vectors are tuples (registers),
# matrices small work arrays allocated once per call. Poses are ``(4, 4)`` matrices ``T_AB``,
# tangents ``(rho, phi)``, translation first, perturbations on the right (``X Exp(d)``).

_SINC_BELOW, _SINC_COEFFS = SINC_SERIES
_SINC_C_BELOW, _SINC_C_COEFFS = SINC_C_SERIES
_COT_C_BELOW, _COT_C_COEFFS = COT_C_SERIES
_Q_C3_BELOW, _Q_C3_COEFFS = Q_C3_SERIES


@_jit_exact
def _series(t, coeffs):
    """``sum_k coeffs[k] t^(2k)`` by Horner's rule in ``t^2`` (as ``lie._base.series_or_closed``)."""
    t2 = t * t
    s = coeffs[len(coeffs) - 1]
    for k in range(len(coeffs) - 2, -1, -1):
        s = s * t2 + coeffs[k]
    return s


@_jit_exact
def _sinc(t):
    """``sin(t) / t``."""
    return _series(t, _SINC_COEFFS) if abs(t) < _SINC_BELOW else np.sin(t) / t


@_jit_exact
def _cosc(t):
    """``(1 - cos(t)) / t^2 = sinc(t / 2)^2 / 2``."""
    s = _sinc(0.5 * t)
    return 0.5 * s * s


@_jit_exact
def _sinc_c(t):
    """``(t - sin(t)) / t^3``."""
    return _series(t, _SINC_C_COEFFS) if abs(t) < _SINC_C_BELOW else (t - np.sin(t)) / (t * t * t)


@_jit_exact
def _cot_c(t):
    """``(1 - (t/2) cot(t/2)) / t^2``."""
    if abs(t) < _COT_C_BELOW:
        return _series(t, _COT_C_COEFFS)
    h = 0.5 * t
    return (1.0 - h * np.cos(h) / np.sin(h)) / (t * t)


@_jit_exact
def _q_c2(t):
    """``(t^2 + 2 cos(t) - 2) / (2 t^4)`` (as ``lie._se3._q_c2``)."""
    h = 0.5 * t
    return _sinc_c(h) * (1.0 + _sinc(h)) / 8.0


@_jit_exact
def _q_c3(t):
    """``(2 t - 3 sin(t) + t cos(t)) / (2 t^5)`` (as ``lie._se3._q_c3``)."""
    if abs(t) < _Q_C3_BELOW:
        return _series(t, _Q_C3_COEFFS)
    return (3.0 * _sinc_c(t) - _cosc(t)) / (2.0 * t * t)


@_jit_exact
def _dot(a, b):
    return a[0] * b[0] + a[1] * b[1] + a[2] * b[2]


@_jit_exact
def _cross(a, b):
    return (a[1] * b[2] - a[2] * b[1], a[2] * b[0] - a[0] * b[2], a[0] * b[1] - a[1] * b[0])


@_jit_exact
def _scaled(c, a):
    return (c * a[0], c * a[1], c * a[2])


@_jit_exact
def _wrap_angle(a):
    """``a`` wrapped to (-pi, pi] (as ``lie.wrap_angle``)."""
    r = np.pi - np.mod(np.pi - a, 2.0 * np.pi)
    return r + 2.0 * np.pi if r <= -np.pi else r


@_jit_inline
def _matmul(A, B, out):
    """``out (p, s) = A (p, q) B (q, s)`` (``out`` is neither)."""
    for i in range(A.shape[0]):
        for j in range(B.shape[1]):
            s = 0.0
            for k in range(A.shape[1]):
                s += A[i, k] * B[k, j]
            out[i, j] = s


@_jit_inline
def _diag_skew_sym(diag, v, m, u, out):
    """``out (3, 3) = diag I + hat(v) + m u^T + u m^T`` (as ``lie._so3.diag_skew_sym``)."""
    for i in range(3):
        out[i, i] = diag + 2.0 * (m[i] * u[i])
    for i, j, k in ((0, 1, 2), (1, 2, 0), (2, 0, 1)):
        sym = m[i] * u[j] + u[i] * m[j]
        out[i, j] = sym - v[k]
        out[j, i] = sym + v[k]


@_jit_inline
def _quadratic(phi, theta, a, b, out):
    """``out (3, 3) = I + a K + b K^2`` for ``K = hat(phi)``, ``theta = |phi|`` (as ``lie._so3.quadratic``)."""
    _diag_skew_sym(1.0 - b * theta * theta, _scaled(a, phi), _scaled(0.5 * b, phi), phi, out)


@_jit_inline
def _q_matrix(rho, phi, theta, out):
    """Barfoot's ``Q(rho, phi)`` into ``out (3, 3)``, in the closed form of ``lie._se3._q_matrix``."""
    c1, c2, c3 = _sinc_c(theta), _q_c2(theta), _q_c3(theta)
    s = _dot(phi, rho)
    a, b = 0.5 - c2 * theta * theta, (2.0 * c2 - c1) * s
    v = (a * rho[0] + b * phi[0], a * rho[1] + b * phi[1], a * rho[2] + b * phi[2])
    c = c3 * s
    m = (c1 * rho[0] - c * phi[0], c1 * rho[1] - c * phi[1], c1 * rho[2] - c * phi[2])
    _diag_skew_sym(2.0 * s * (c3 * theta * theta - c1), v, m, phi, out)


@_jit_exact
def _so3_log_quaternion(R):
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
    v = _scaled(scale, q)
    w = q[3] * scale
    n = np.sqrt(_dot(v, v))
    if n < LOG_SERIES_BELOW:
        return _scaled(2.0 / w - (2.0 / 3.0) * n * n / (w * w * w), v)
    return _scaled(2.0 * np.arctan2(n, w) / n, v)


@_jit_inline
def _so3_log(R):
    """Rotation vector (3-tuple), angle in [0, pi], of the rotation ``R[:3, :3]`` (of a rotation or a
    pose), as ``SO3Group.log``: from the skew part and the trace, via the quaternion above 2 pi / 3."""
    c = 0.5 * (R[0, 0] + R[1, 1] + R[2, 2] - 1.0)
    if c < LOG_QUATERNION_BELOW:
        return _so3_log_quaternion(R)
    w = (0.5 * (R[2, 1] - R[1, 2]), 0.5 * (R[0, 2] - R[2, 0]), 0.5 * (R[1, 0] - R[0, 1]))
    s = np.sqrt(_dot(w, w))
    return _scaled(1.0 + s * s / 6.0 if s < LOG_SERIES_BELOW else np.arctan2(s, c) / s, w)


@_jit_inline
def _se3_log(T):
    """``Log(T) = (rho, phi)`` (3-tuples) of a pose ``T (4, 4)``: ``(Jl(phi)^-1 t, Log(R))`` (as ``SE3Group.log``)."""
    phi = _so3_log(T)
    t = (T[0, 3], T[1, 3], T[2, 3])
    w = _cross(phi, t)
    u = _cross(phi, w)
    c = _cot_c(np.sqrt(_dot(phi, phi)))
    return (t[0] - 0.5 * w[0] + c * u[0], t[1] - 0.5 * w[1] + c * u[1], t[2] - 0.5 * w[2] + c * u[2]), phi


@_jit_inline
def _se3_exp(rho, phi, out):
    """``out (4, 4) = Exp(rho, phi) = [[Exp(phi), Jl(phi) rho], [0, 1]]`` (as ``SE3Group.exp``)."""
    theta = np.sqrt(_dot(phi, phi))
    a, b = _sinc(theta), _cosc(theta)
    _quadratic(phi, theta, a, b, out)
    w = _cross(phi, rho)
    u = _cross(phi, w)
    c = _sinc_c(theta)
    for i in range(3):
        out[i, 3] = rho[i] + b * w[i] + c * u[i]
        out[3, i] = 0.0
    out[3, 3] = 1.0


@_jit_inline
def _inverse(T, out):
    """``out (4, 4) = T^-1 = [[R^T, -R^T t], [0, 1]]`` of a pose ``T (4, 4)``."""
    for i in range(3):
        for j in range(3):
            out[i, j] = T[j, i]
        out[i, 3] = -(T[0, i] * T[0, 3] + T[1, i] * T[1, 3] + T[2, i] * T[2, 3])
        out[3, i] = 0.0
    out[3, 3] = 1.0


@_jit_inline
def _se3_minus(Y, X, work):
    """``Y (-) X = Log(X^-1 Y)`` as ``(rho, phi)`` for poses ``(4, 4)`` (``work (2, 4, 4)``)."""
    _inverse(X, work[0])
    _matmul(work[0], Y, work[1])
    return _se3_log(work[1])


@_jit_inline
def _inverse_adjoint(T, work, out):
    """``out (6, 6) = Ad(T^-1) = [[R, hat(t) R], [0, R]]`` with ``R, t`` of ``T^-1`` (``work (4, 4)``)."""
    _inverse(T, work)
    for j in range(3):
        col = _cross((work[0, 3], work[1, 3], work[2, 3]), (work[0, j], work[1, j], work[2, j]))
        for i in range(3):
            out[i, j] = out[i + 3, j + 3] = work[i, j]
            out[i, j + 3] = col[i]
            out[i + 3, j] = 0.0


@_jit_inline
def _se3_inverse_jacobians(rho, phi, Jr, Jl, work):
    """``Jr = jr_inv(tau)``, ``Jl = jl_inv(tau)`` ``(6, 6)`` of ``tau = (rho, phi)``, as
    ``SE3Group.inverse_jacobians``: ``Jl = [[Ji, -Ji Q Ji], [0, Ji]]`` with ``Ji = Jl(phi)^-1``,
    ``Jr`` the same with each 3x3 block transposed (``work (3, 3, 3)``)."""
    theta = np.sqrt(_dot(phi, phi))
    Ji, Q, JiQ = work[0], work[1], work[2]
    _quadratic(phi, theta, -0.5, _cot_c(theta), Ji)
    _q_matrix(rho, phi, theta, Q)
    _matmul(Ji, Q, JiQ)
    _matmul(JiQ, Ji, Q)
    for i in range(3):
        for j in range(3):
            Jl[i, j] = Jl[i + 3, j + 3] = Ji[i, j]
            Jl[i, j + 3] = -Q[i, j]
            Jl[i + 3, j] = 0.0
    for i in range(6):
        for j in range(6):
            Jr[i, j] = Jl[i - i % 3 + j % 3, j - j % 3 + i % 3]


@_jit_inline
def _point_jacobian(p, sign, out):
    """``out (3, 6) = sign [I, -hat(p)] = sign d(Exp(d) p) / dd`` at ``d = 0``."""
    for i in range(3):
        for j in range(3):
            out[i, j] = sign if i == j else 0.0
        out[i, i + 3] = 0.0
    out[0, 4], out[0, 5] = sign * p[2], -sign * p[1]
    out[1, 3], out[1, 5] = -sign * p[2], sign * p[0]
    out[2, 3], out[2, 4] = sign * p[1], -sign * p[0]


@_jit_inline
def _put(JR, f, sigma, col, M, sign):
    """``JR[f, :, col:col + d] = sign M / sigma[f, :, None]``: a whitened Jacobian block ``M (m, d)``."""
    for a in range(M.shape[0]):
        inv = 1.0 / sigma[f, a]
        for c in range(M.shape[1]):
            JR[f, a, col + c] = sign * M[a, c] * inv


@_jit_inline
def _put_residual(JR, f, sigma, r):
    """``JR[f, :, -1] = r / sigma[f]``: the whitened residual ``r`` (an m-tuple)."""
    D = JR.shape[2] - 1
    for a in range(len(r)):
        JR[f, a, D] = r[a] * (1.0 / sigma[f, a])


@_jit_exact
def linearise_prior_se3(points, meas, sigma, JR):
    """``Prior(SE3)`` at ``points = (X (n, 4, 4),)``, ``meas = z (n, 4, 4)``: ``r = Log(z^-1 X)``, ``J = Jr^-1(r)``."""
    (X,) = points
    poses, blocks, J = np.empty((2, 4, 4)), np.empty((3, 3, 3)), np.empty((2, 6, 6))
    for f in range(len(X)):
        rho, phi = _se3_minus(X[f], meas[f], poses)
        _se3_inverse_jacobians(rho, phi, J[0], J[1], blocks)
        _put(JR, f, sigma, 0, J[0], 1.0)
        _put_residual(JR, f, sigma, rho + phi)


@_jit_exact
def linearise_prior_rn(points, meas, sigma, JR):
    """``Prior(Rn(d))`` at ``points = (x (n, d),)``, ``meas = z (n, d)``: ``r = x - z``, ``J = I``."""
    (x,) = points
    n, d = x.shape
    for f in range(n):
        for a in range(d):
            inv = 1.0 / sigma[f, a]
            for c in range(d):
                JR[f, a, c] = inv if a == c else 0.0
            JR[f, a, d] = (x[f, a] - meas[f, a]) * inv


@_jit_exact
def linearise_between_se3(points, meas, sigma, JR):
    """``Between(SE3)`` at ``points = (T_WB(t-1), T_WB(t))`` ``(n, 4, 4)`` each, ``meas = z (n, 4, 4)``:
    ``r = Log(z^-1 D)`` with ``D = T_WB(t-1)^-1 T_WB(t)``, ``J = [-Jr^-1(r) Ad(D^-1), Jr^-1(r)]``."""
    Xa, Xb = points
    poses, blocks, J = np.empty((3, 4, 4)), np.empty((3, 3, 3)), np.empty((4, 6, 6))
    Jr, Jl, Ad, JAd = J[0], J[1], J[2], J[3]
    D = poses[2]
    for f in range(len(Xa)):
        _inverse(Xa[f], poses[0])
        _matmul(poses[0], Xb[f], D)
        rho, phi = _se3_minus(D, meas[f], poses)
        _se3_inverse_jacobians(rho, phi, Jr, Jl, blocks)
        _inverse_adjoint(D, poses[0], Ad)
        _matmul(Jr, Ad, JAd)
        _put(JR, f, sigma, 0, JAd, -1.0)
        _put(JR, f, sigma, 6, Jr, 1.0)
        _put_residual(JR, f, sigma, rho + phi)


@_jit_exact
def linearise_sensor_calibration_se3(points, meas, sigma, JR):
    """``SensorCalibration(SE3)`` at ``points = (T_WS, T_WB, T_BS)`` ``(n, 4, 4)`` each (``meas`` unused):
    ``r = Log(T_WS^-1 T_WB T_BS)``, ``J = [-Jl^-1(r), Jr^-1(r) Ad(T_BS^-1), Jr^-1(r)]``."""
    T_WS, T_WB, T_BS = points
    poses, blocks, J = np.empty((3, 4, 4)), np.empty((3, 3, 3)), np.empty((4, 6, 6))
    Jr, Jl, Ad, JAd = J[0], J[1], J[2], J[3]
    for f in range(len(T_WS)):
        _matmul(T_WB[f], T_BS[f], poses[2])
        rho, phi = _se3_minus(poses[2], T_WS[f], poses)
        _se3_inverse_jacobians(rho, phi, Jr, Jl, blocks)
        _inverse_adjoint(T_BS[f], poses[0], Ad)
        _matmul(Jr, Ad, JAd)
        _put(JR, f, sigma, 0, Jl, -1.0)
        _put(JR, f, sigma, 6, JAd, 1.0)
        _put(JR, f, sigma, 12, Jr, 1.0)
        _put_residual(JR, f, sigma, rho + phi)


@_jit_exact
def linearise_marker_calibration_3(points, meas, sigma, JR):
    """``MarkerCalibration(3)`` at ``points = (t_WM (n, 3), T_WB (n, 4, 4), t_BM (n, 3))`` (``meas`` unused):
    ``r = T_WB t_BM - t_WM`` (world frame), ``J = [-I, R_WB [I, -hat(t_BM)], R_WB]``."""
    t_WM, T_WB, t_BM = points
    eye, P, RP = np.eye(3), np.empty((3, 6)), np.empty((3, 6))
    for f in range(len(t_WM)):
        T, t = T_WB[f], (t_BM[f, 0], t_BM[f, 1], t_BM[f, 2])
        R = T[:3, :3]
        _point_jacobian(t, 1.0, P)
        _matmul(R, P, RP)
        _put(JR, f, sigma, 0, eye, -1.0)
        _put(JR, f, sigma, 3, RP, 1.0)
        _put(JR, f, sigma, 9, R, 1.0)
        _put_residual(JR, f, sigma, (
            R[0, 0] * t[0] + R[0, 1] * t[1] + R[0, 2] * t[2] + T[0, 3] - t_WM[f, 0],
            R[1, 0] * t[0] + R[1, 1] * t[1] + R[1, 2] * t[2] + T[1, 3] - t_WM[f, 1],
            R[2, 0] * t[0] + R[2, 1] * t[1] + R[2, 2] * t[2] + T[2, 3] - t_WM[f, 2]))


@_jit_exact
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
        _point_jacobian((x, y, z), -1.0, P)
        _matmul(H, P, HP)
        _matmul(H, T[:3, :3].T, HR)
        _put(JR, f, sigma, 0, HP, 1.0)
        _put(JR, f, sigma, 6, HR, 1.0)
        _put_residual(JR, f, sigma, (r - meas[f, 0], _wrap_angle(np.arctan2(y, x) - meas[f, 1]),
                                     _wrap_angle(np.arctan2(z, rho) - meas[f, 2])))


_LINEARISATIONS = {
    Prior(SE3): linearise_prior_se3,
    Prior(Rn(2)): linearise_prior_rn,
    Prior(Rn(3)): linearise_prior_rn,
    Between(SE3): linearise_between_se3,
    SensorCalibration(SE3): linearise_sensor_calibration_se3,
    MarkerCalibration(3): linearise_marker_calibration_3,
    RangeBearing(3): linearise_range_bearing_3,
}


def linearisation(factor: object) -> Callable | None:
    """The compiled linearisation of a factor type, ``None`` if it has none (use ``factor.linearize``).

    It is called as ``kernel(points, meas, sigma, JR)`` on ``n`` factor rows, with ``points`` the
    slots' linearisation points (a tuple of ``(n, *param_shape)`` arrays), ``meas (n, *measurement_shape)``
    (``None`` for factors without one) and ``sigma (n, m)``, and writes ``JR (n, m, D + 1)``:
    ``[J_0 | ... | r]`` with each residual row divided by its sigma, as the engine whitens
    ``factor.linearize(points, meas)``.
    """
    return _LINEARISATIONS.get(factor) if isinstance(factor, Hashable) else None


# -- moves and shifts of variables: compiled ``minus`` and ``plus`` -------------------------------

#: codes of the groups whose ``plus`` and ``minus`` are compiled (:func:`group_kind`)
GROUP_RN, GROUP_SE3 = 0, 1


def group_kind(group: Group) -> int | None:
    """The code of ``group`` for :func:`moves` and :func:`shift`: ``GROUP_RN``, ``GROUP_SE3``, or
    ``None`` when its ``plus`` and ``minus`` are not compiled (use the group's numpy code)."""
    if isinstance(group, Rn):
        return GROUP_RN
    return GROUP_SE3 if group is SE3 else None


@_jit_exact
def shift(kind, values, idx, delta, prior_eta, prior_lam, belief_eta, belief_lam):
    """``VariableStore.shift``: ``values[v] <- values[v] (+) delta[j]`` for ``v = idx[j]`` (``plus`` of group
    ``kind``, see :func:`group_kind`; ``values (vars, p)`` flattened, ``delta (k, d)``), and the prior and
    the belief follow the move: ``eta[v] -= Lambda[v] delta[j]``."""
    work = np.empty((2, 4, 4))
    d = delta.shape[1]
    for j in range(len(idx)):
        v = idx[j]
        if kind == GROUP_SE3:
            X = values[v].reshape(4, 4)
            _se3_exp((delta[j, 0], delta[j, 1], delta[j, 2]), (delta[j, 3], delta[j, 4], delta[j, 5]), work[0])
            _matmul(X, work[0], work[1])
            X[...] = work[1]
        else:
            for a in range(d):
                values[v, a] += delta[j, a]
        for a in range(d):
            prior_move, belief_move = 0.0, 0.0
            for b in range(d):
                prior_move += prior_lam[v, a, b] * delta[j, b]
                belief_move += belief_lam[v, a, b] * delta[j, b]
            prior_eta[v, a] -= prior_move
            belief_eta[v, a] -= belief_move


@_jit_exact
def moves(kind, values, var, v2f_x, lo, upd, step):
    """The moves ``step (n, d)`` of the variables of edges ``lo + f`` since they sent their points:
    ``x_v (-) x_f`` (``minus`` of group ``kind``, see :func:`group_kind`) on the delivered edges
    (``upd (cap,)``) whose variable's value ``values[var] (vars, p)`` differs from the edge's point
    ``v2f_x (cap, p)`` (values flattened), zero elsewhere."""
    n, d = step.shape
    work = np.empty((2, 4, 4))
    for f in range(n):
        e = lo + f
        for a in range(d):
            step[f, a] = 0.0
        if not upd[e]:
            continue
        v = var[e]
        moved = False
        for c in range(values.shape[1]):
            moved = moved or values[v, c] != v2f_x[e, c]
        if not moved:
            continue
        if kind == GROUP_SE3:
            tau = _se3_minus(values[v].reshape(4, 4), v2f_x[e].reshape(4, 4), work)
            for a in range(3):
                step[f, a], step[f, a + 3] = tau[0][a], tau[1][a]
        else:
            for a in range(d):
                step[f, a] = values[v, a] - v2f_x[e, a]
