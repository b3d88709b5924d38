"""Compiled kernels of the GBP hot path (numba; optional: ``pip install 'swarmcal[fast]'``).

Each kernel is one pass over the rows of a factor batch, a store or an edge set and does
per row what the numpy backend of :mod:`swarmcal.gbp` does per batch, with the same
formulas (information form for factors of at most two slots, the matrix inversion lemma in
the residual space for more, the same relative jitter), so both backends agree to rounding.
The per-row algebra of small matrices runs in registers and L1 instead of through thousands
of numpy calls on intermediate arrays. The kernels are serial: threads did not pay on the
shared 2-core machine, where one busy core stalls every parallel call.

``AVAILABLE`` says whether numba is importable; without it these are plain Python functions
that the engine never calls (it uses its numpy backend).
"""

from __future__ import annotations

import numpy as np

try:
    import numba
except ImportError:  # the engine falls back to its numpy backend
    numba = None

AVAILABLE = numba is not None

if AVAILABLE:
    # no NaN/inf assumptions (the kernels test for them); reassociation lets sums vectorise
    _flags = dict(cache=True, nogil=True, error_model="numpy", fastmath={"reassoc", "contract", "arcp"})
    _jit = numba.njit(**_flags)
else:
    def _jit(f):
        return f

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
