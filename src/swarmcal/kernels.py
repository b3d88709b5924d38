"""Compiled kernels of the GBP hot path (numba; optional: ``pip install 'swarmcal[fast]'``).

Each kernel is one pass over the rows of a factor batch, a store or an edge set and does
per row what the numpy backend of :mod:`swarmcal.gbp` does per batch, with the same
formulas (information form for factors of at most two slots, the matrix inversion lemma in
the residual space for more, the same relative jitter), so both backends agree to rounding.
The per-row algebra of small matrices runs in registers and L1 instead of through thousands
of numpy calls on intermediate arrays; the factor-to-variable messages run it on ``LANES`` rows
at once, in SIMD registers (*lane vectors*, below). Each kernel is serial and releases the GIL:
on large graphs the engine runs a pass's independent calls (chunks of rows, stores, batches) on
threads (``swarmcal.gbp._Workers``).

The linearisation kernels (one per factor type, which carries it: ``factor.compiled_linearisation()``,
:func:`linearisation`; this module does not know the catalogue of factors): the SE(3), SE(2) and R^n
priors, between, calibrated between (SE(2)), sensor and marker calibration, range-bearing in 2D
and 3D, and the dense ``Marginal`` over any of these groups, write each factor's whitened residual
and Jacobians with the formulas of :mod:`swarmcal.factors` and :mod:`swarmcal.lie`, the same
branches and the same order of operations, so they agree with ``factor.linearize`` to rounding;
:func:`moves` and :func:`shift` do the same for the re-expression moves and the variables' shifts
(``minus`` and ``plus`` of SE(3), SE(2) and R^n).

``AVAILABLE`` says whether numba is importable; without it these are plain Python functions
that the engine never calls (it uses its numpy backend).
"""

from __future__ import annotations

from collections.abc import Callable

import numpy as np

from swarmcal.lie import SE2, SE3, Group, Rn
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
    # no NaN/inf assumptions (the kernels test for them); reassociation lets sums vectorise (the lane
    # vectors' arithmetic takes no fast-math flags: each lane keeps IEEE order, with explicit fused
    # multiply-adds)
    _jit = numba.njit(**_options, fastmath={"reassoc", "contract", "arcp"})
    # the Lie algebra keeps IEEE evaluation order, as numpy does, to agree with it to rounding
    _jit_exact = numba.njit(**_options)
    # and inlines its helpers that take arrays: a call with array views costs more than their arithmetic
    _jit_inline = numba.njit(**_options, inline="always")
else:
    def _jit(f):
        return f

    _jit_exact = _jit_inline = _jit

#: factor rows processed together, one per SIMD lane (one AVX-512 register of doubles, two AVX2 ones)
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


# -- lane vectors: one scalar of ``LANES`` factor rows in one SIMD register -----------------------
#
# The message kernels run the per-row algebra on ``LANES`` rows at once: each scalar is a *lane
# vector*, a numba value that is an LLVM ``<LANES x double>`` (a register), and each small matrix a
# work array ``(w, w, LANES)`` of them. LLVM does not vectorise plain loops over the lanes (it
# cannot prove the work arrays apart, and numba turns its SLP vectoriser off), and an 8-tuple of
# scalars stays scalar code, so these intrinsics emit the vector instructions: loads and stores of
# ``X[i, j, :]``, gathers and masked scatters of one entry of ``LANES`` rows of a batch array, and
# lane-wise arithmetic, without fast-math flags (IEEE per lane).

if AVAILABLE:
    from llvmlite import ir
    from numba.core import cgutils
    from numba.extending import intrinsic, models, register_model

    _VEC = ir.VectorType(ir.DoubleType(), LANES)
    _I32, _I64 = ir.IntType(32), ir.IntType(64)

    class _LaneVector(numba.types.Type):
        """The numba type of a lane vector."""

        def __init__(self):
            super().__init__(name="LaneVector")

    _lane_vector = _LaneVector()

    @register_model(_LaneVector)
    class _LaneVectorModel(models.PrimitiveModel):
        def __init__(self, dmm, fe_type):
            super().__init__(dmm, fe_type, _VEC)

    def _call(builder, name, ret, *args):
        """Call the LLVM intrinsic ``name`` (declared on first use)."""
        fn = cgutils.get_or_insert_function(builder.module, ir.FunctionType(ret, [a.type for a in args]), name)
        return builder.call(fn, args)

    def _splat(builder, x):
        """``x`` (an LLVM scalar) in every lane."""
        vty = ir.VectorType(x.type, LANES)
        v = builder.insert_element(ir.Constant(vty, ir.Undefined), x, _I32(0))
        return builder.shuffle_vector(v, v, ir.Constant(ir.VectorType(_I32, LANES), [0] * LANES))

    def _lanewise(build, *args):
        """The typing of an intrinsic of lane vectors ``args`` returning ``build(builder, *vectors)``."""
        if all(a == _lane_vector for a in args):
            return _lane_vector(*args), lambda context, builder, sig, values: build(builder, *values)

    def _fma(builder, x, y, s):
        return _call(builder, f"llvm.fma.v{LANES}f64", _VEC, x, y, s)

    @intrinsic
    def _vadd(typingctx, x, y):
        """``x + y``."""
        return _lanewise(lambda b, x, y: b.fadd(x, y), x, y)

    @intrinsic
    def _vsub(typingctx, x, y):
        """``x - y``."""
        return _lanewise(lambda b, x, y: b.fsub(x, y), x, y)

    @intrinsic
    def _vmul(typingctx, x, y):
        """``x y``."""
        return _lanewise(lambda b, x, y: b.fmul(x, y), x, y)

    @intrinsic
    def _vfma(typingctx, s, x, y):
        """``s + x y``, fused."""
        return _lanewise(lambda b, s, x, y: _fma(b, x, y, s), s, x, y)

    @intrinsic
    def _vfnma(typingctx, s, x, y):
        """``s - x y``, fused."""
        return _lanewise(lambda b, s, x, y: _fma(b, b.fneg(x), y, s), s, x, y)

    @intrinsic
    def _vrsqrt(typingctx, x):
        """``1 / sqrt(x)``."""
        return _lanewise(lambda b, x: b.fdiv(ir.Constant(_VEC, [1.0] * LANES),
                                             _call(b, f"llvm.sqrt.v{LANES}f64", _VEC, x)), x)

    @intrinsic
    def _vsplat(typingctx, x):
        """The lane vector with ``x`` (a float) in every lane."""
        if isinstance(x, numba.types.Float):
            return _lane_vector(x), lambda context, builder, sig, args: _splat(
                builder, context.cast(builder, args[0], sig.args[0], numba.types.float64))

    @intrinsic
    def _vlane(typingctx, v, lane):
        """Lane ``lane`` of ``v``."""
        if v == _lane_vector and isinstance(lane, numba.types.Integer):
            return numba.types.float64(v, lane), lambda context, builder, sig, args: builder.extract_element(*args)

    def _is_lanes(X):
        return isinstance(X, numba.types.Array) and X.dtype == numba.types.float64 and X.ndim == 3 \
            and X.layout == "C"

    def _lanes_pointer(context, builder, X, x, i, j):
        """Pointer to the lane vector ``x[i, j, :]`` of the array ``x`` of type ``X``."""
        p = cgutils.get_item_pointer(context, builder, X, context.make_array(X)(context, builder, x), [i, j, _I64(0)])
        return builder.bitcast(p, _VEC.as_pointer())

    @intrinsic
    def _vload(typingctx, X, i, j):
        """``X[i, j, :]`` of a C-contiguous ``X (., ., LANES)`` (not bounds-checked)."""
        if _is_lanes(X):
            def codegen(context, builder, sig, args):
                return builder.load(_lanes_pointer(context, builder, sig.args[0], *args), align=8)
            return _lane_vector(X, i, j), codegen

    @intrinsic
    def _vstore(typingctx, X, i, j, v):
        """``X[i, j, :] = v`` for a C-contiguous ``X (., ., LANES)``."""
        if _is_lanes(X) and v == _lane_vector:
            def codegen(context, builder, sig, args):
                builder.store(args[3], _lanes_pointer(context, builder, sig.args[0], *args[:3]), align=8)
                return context.get_dummy_value()
            return numba.types.void(X, i, j, v), codegen

    def _row_pointers(context, builder, sig, args):
        """``<LANES x ptr>`` to ``x[rows[l], *idx]`` for the arguments ``(x, rows, idx, ...)``."""
        X, rows, idx = sig.args[:3]
        x = context.make_array(X)(context, builder, args[0])
        at = [_I64(0), *cgutils.unpack_tuple(builder, args[2], len(idx))]
        first = cgutils.get_item_pointer(context, builder, X, x, at)
        stride = cgutils.unpack_tuple(builder, x.strides, X.ndim)[0]
        r = context.make_array(rows)(context, builder, args[1])
        r = builder.load(builder.bitcast(r.data, ir.VectorType(_I64, LANES).as_pointer()), align=8)
        at = builder.add(_splat(builder, builder.ptrtoint(first, _I64)), builder.mul(r, _splat(builder, stride)))
        return builder.inttoptr(at, ir.VectorType(first.type, LANES))

    def _is_gather(X, rows, idx):
        return isinstance(X, numba.types.Array) and X.dtype == numba.types.float64 \
            and isinstance(idx, numba.types.BaseTuple) and len(idx) == X.ndim - 1 \
            and all(isinstance(t, numba.types.Integer) for t in idx) \
            and isinstance(rows, numba.types.Array) and rows.dtype == numba.types.int64 and rows.layout == "C"

    @intrinsic
    def _vgather(typingctx, X, rows, idx):
        """``X[rows[l], *idx]`` in lane ``l`` (``rows``: ``LANES`` row numbers, ``idx``: a tuple)."""
        if _is_gather(X, rows, idx):
            def codegen(context, builder, sig, args):
                at = _row_pointers(context, builder, sig, args)
                mask = ir.Constant(ir.VectorType(ir.IntType(1), LANES), [1] * LANES)
                return _call(builder, f"llvm.masked.gather.v{LANES}f64.v{LANES}{at.type.element.intrinsic_name}",
                             _VEC, at, _I32(8), mask, ir.Constant(_VEC, ir.Undefined))
            return _lane_vector(X, rows, idx), codegen

    @intrinsic
    def _vscatter(typingctx, X, rows, idx, v, keep):
        """``X[rows[l], *idx] = v[l]`` for the lanes ``l`` with ``keep[l]`` (``LANES`` booleans)."""
        if _is_gather(X, rows, idx) and v == _lane_vector and isinstance(keep, numba.types.Array) \
                and keep.dtype == numba.types.boolean and keep.layout == "C":
            def codegen(context, builder, sig, args):
                at = _row_pointers(context, builder, sig, args)
                bytes_ = ir.VectorType(ir.IntType(8), LANES)
                k = context.make_array(sig.args[4])(context, builder, args[4])
                k = builder.load(builder.bitcast(k.data, bytes_.as_pointer()), align=1)
                mask = builder.icmp_unsigned("!=", k, ir.Constant(bytes_, [0] * LANES))
                _call(builder, f"llvm.masked.scatter.v{LANES}f64.v{LANES}{at.type.element.intrinsic_name}",
                      ir.VoidType(), args[3], at, _I32(8), mask)
                return context.get_dummy_value()
            return numba.types.void(X, rows, idx, v, keep), codegen


# -- factor-to-variable messages -------------------------------------------------------------------
#
# Symmetric blocks are kept as their lower triangle, and a block ``[M | v]`` with a last column as
# the lower triangle of ``M`` and ``v``: the entries ``(a, b)``, ``b <= a``, and ``(a, d)``. Loops over
# a row ``a`` run ``t`` over its ``a + 2`` entries, column ``b = t if t <= a else d``.


@_jit
def _lane_array(shape):
    """``np.empty(shape + (LANES,))`` aligned to the size of a lane vector (64 bytes; numba aligns to
    32): an unaligned lane vector spans two cache lines (all unaligned: message kernels 14% slower)."""
    size = LANES
    for s in shape:
        size *= s
    buf = np.empty(size + LANES)
    start = (-buf.ctypes.data % (8 * LANES)) // 8
    return buf[start:start + size].reshape(shape + (LANES,))


@_jit
def _lane_gram(U, m, d, out):
    """``out[:d, :d + 1] = U[:m, :d]^T U[:m, :d + 1]`` per lane: the lower triangle of the first ``d``
    columns, and the last column."""
    for a in range(d):
        for t in range(a + 2):
            b = t if t <= a else d
            s = _vsplat(0.0)
            for k in range(m):
                s = _vfma(s, _vload(U, k, a), _vload(U, k, b))
            _vstore(out, a, b, s)


@_jit
def _lane_quad(P, n, A, p, L, X, out):
    """``out[:p, :p + 1] = A[:n, :p]^T P^-1 A[:n, :p + 1]`` per lane for SPD ``P[:n, :n]`` (lower triangle
    read), the lower triangle and the last column, by Cholesky ``P = L L^T`` (``L``: work, the
    reciprocal of the diagonal stored on it) and ``X = L^-1 A`` (work)."""
    for j in range(n):
        s = _vload(P, j, j)
        for k in range(j):
            s = _vfnma(s, _vload(L, j, k), _vload(L, j, k))
        inv = _vrsqrt(s)
        _vstore(L, j, j, inv)
        for i in range(j + 1, n):
            s = _vload(P, i, j)
            for k in range(j):
                s = _vfnma(s, _vload(L, i, k), _vload(L, j, k))
            _vstore(L, i, j, _vmul(s, inv))
    for c in range(p + 1):
        for i in range(n):
            s = _vload(A, i, c)
            for k in range(i):
                s = _vfnma(s, _vload(L, i, k), _vload(X, k, c))
            _vstore(X, i, c, _vmul(s, _vload(L, i, i)))
    _lane_gram(X, n, p, out)


# The inner dimension of the products (the rows of ``U``, the size of ``P``) bounds the innermost
# loops. Called with a constant, numba compiles a version where it is one and LLVM unrolls those
# loops: ~10% faster message kernels. These compile the common sizes so (6: SE(3); 3: R^3, SE(2);
# 2: R^2); other sizes run the generic loops.


@_jit
def _unrolled_gram(U, m, d, out):
    """:func:`_lane_gram` with a constant ``m`` where it is a common size."""
    if m == 6:
        _lane_gram(U, 6, d, out)
    elif m == 3:
        _lane_gram(U, 3, d, out)
    elif m == 2:
        _lane_gram(U, 2, d, out)
    else:
        _lane_gram(U, m, d, out)


@_jit
def _unrolled_quad(P, n, A, p, L, X, out):
    """:func:`_lane_quad` with a constant ``n`` where it is a common size."""
    if n == 6:
        _lane_quad(P, 6, A, p, L, X, out)
    elif n == 3:
        _lane_quad(P, 3, A, p, L, X, out)
    elif n == 2:
        _lane_quad(P, 2, A, p, L, X, out)
    else:
        _lane_quad(P, n, A, p, L, X, out)


@_jit
def _emit(msg, d, lam, step, rows, edges, live, f2v_eta, f2v_lam, damping, keep):
    """Finish and store the messages ``[Lambda | -eta] = msg[:d, :d + 1]`` (lower triangle of ``Lambda``
    read) of a lane group: the regulariser ``lam`` (a lane vector) on the diagonal, re-expressed by
    the variables' moves ``step[rows] (., d)``, damped towards the old messages ``f2v_eta/f2v_lam[edges]``
    and, where ``live`` and finite, stored there (``keep``: work). Returns the number of live lanes
    whose message is not finite (not stored)."""
    for a in range(d):
        _vstore(msg, a, a, _vadd(_vload(msg, a, a), lam))
    for a in range(d):  # eta = -(msg[:, d] + Lambda step)
        s = _vload(msg, a, d)
        for b in range(d):
            s = _vfma(s, _vload(msg, max(a, b), min(a, b)), _vgather(step, rows, (b,)))
        _vstore(msg, a, d, _vsub(_vsplat(0.0), s))
    if damping > 0.0:
        new, old = _vsplat(1.0 - damping), _vsplat(damping)
        for a in range(d):
            for t in range(a + 2):
                v = _vgather(f2v_lam, edges, (a, t)) if t <= a else _vgather(f2v_eta, edges, (a,))
                b = t if t <= a else d
                _vstore(msg, a, b, _vfma(_vmul(_vload(msg, a, b), new), v, old))
    zero = _vsplat(0.0)
    nan = zero  # NaN in the lanes with an entry that is not finite
    for a in range(d):
        for t in range(a + 2):
            nan = _vfma(nan, _vload(msg, a, t if t <= a else d), zero)
    bad = 0
    for l in range(LANES):
        keep[l] = live[l] and _vlane(nan, l) == 0.0
        bad += live[l] and not keep[l]
    for a in range(d):
        _vscatter(f2v_eta, edges, (a,), _vload(msg, a, d), keep)
        for b in range(d):
            _vscatter(f2v_lam, edges, (a, b), _vload(msg, max(a, b), min(a, b)), keep)
    return bad


@_jit
def factor_messages(JR, lo, offsets, scale, lam, upd, v2f_eta, v2f_lam, step, f2v_eta, f2v_lam,
                    jitter, damping):
    """Replace the delivered factor-to-variable messages of the factor rows ``lo + f``.

    ``JR (n, m, D + 1)``: whitened ``[J_0 | ... | r]`` of rows ``lo .. lo + n``, scaled here by
    ``scale (n,)`` (the square root of the robust weight). Indexed by batch row: ``lam``
    (regulariser), ``upd (S, rows)`` (delivered), per slot ``v2f_eta/v2f_lam`` (incoming) and
    ``f2v_eta/f2v_lam`` (written). ``step[k] (n, d_k)``: the move of slot ``k``'s variable since
    it sent its point (zero if none). Rows go ``LANES`` at a time, one per lane of the lane
    vectors; a lane group with no delivered message is skipped, the others compute every slot's
    message and store the delivered ones. Returns the number of non-finite messages discarded.
    """
    n, m = JR.shape[0], JR.shape[1]
    S = len(offsets) - 1
    D = offsets[S]
    w = m + 1
    for k in range(S):
        w = max(w, offsets[k + 1] - offsets[k] + 1)
    Jw = _lane_array((m, D + 1))  # scale [J | r]
    G = _lane_array((D, D + 1))  # J^T [J | r] (information form)
    GY = _lane_array((S, m, m + 1))  # G_k | y_k (residual space)
    colsq = _lane_array((D, 1))  # diag(J^T J) (residual space)
    A = _lane_array((w, w))
    B = _lane_array((w, w))
    L = _lane_array((w, w))
    X = _lane_array((w, w))
    Q = _lane_array((w, w))
    msg = _lane_array((w, w))
    rows = np.empty(LANES, dtype=np.int64)  # the chunk rows of the lane group
    edges = np.empty(LANES, dtype=np.int64)  # and their batch rows
    live = np.empty(LANES, dtype=np.bool_)
    keep = np.empty(LANES, dtype=np.bool_)
    bad = 0
    for g in range(0, n, LANES):
        wanted = False
        for l in range(LANES):
            rows[l] = min(g + l, n - 1)  # lanes past the end repeat the last row and store nothing
            edges[l] = lo + rows[l]
            for k in range(S):
                wanted = wanted or (g + l < n and upd[k, edges[l]])
        if not wanted:
            continue
        weight = _vgather(scale, rows, ())
        for r in range(m):
            for c in range(D + 1):
                _vstore(Jw, r, c, _vmul(_vgather(JR, rows, (r, c)), weight))
        lam_l = _vgather(lam, edges, ())
        total = _vsplat(0.0)  # the trace of the joint: incoming messages and J^T J
        for k in range(S):
            for a in range(offsets[k + 1] - offsets[k]):
                total = _vadd(total, _vgather(v2f_lam[k], edges, (a, a)))
        if S <= 2:
            _unrolled_gram(Jw, m, D, G)
            for c in range(D):
                total = _vadd(total, _vload(G, c, c))
        else:
            for c in range(D):
                s = _vsplat(0.0)
                for r in range(m):
                    s = _vfma(s, _vload(Jw, r, c), _vload(Jw, r, c))
                _vstore(colsq, c, 0, s)
                total = _vadd(total, s)
        # the jitter's floor: jitter^2 (mean diagonal of the joint + lam)
        nugget = _vfma(_vsplat(1e-300), _vsplat(jitter * jitter), _vfma(lam_l, total, _vsplat(1.0 / D)))
        if S <= 2:  # information form: one inverse of the other slot's joint block
            for i in range(S):
                oi, di = offsets[i], offsets[i + 1] - offsets[i]
                for a in range(di):  # msg = J_i^T [J_i | r]
                    for t in range(a + 2):
                        b, col = (t, oi + t) if t <= a else (di, D)
                        _vstore(msg, a, b, _vload(G, oi + a, col))
                if S == 2:
                    j = 1 - i
                    oj, dj = offsets[j], offsets[j + 1] - offsets[j]
                    for a in range(dj):
                        for b in range(a + 1):  # A = J_j^T J_j + Lambda_j + lam I, jittered
                            _vstore(A, a, b, _vadd(_vload(G, oj + a, oj + b), _vgather(v2f_lam[j], edges, (a, b))))
                        _vstore(A, a, a, _vfma(nugget, _vadd(_vload(A, a, a), lam_l), _vsplat(1.0 + jitter)))
                        for b in range(di):  # B = J_j^T [J_i | r] - [0 | eta_j] (G: lower triangle)
                            _vstore(B, a, b, _vload(G, oj + a, oi + b) if oj > oi else _vload(G, oi + b, oj + a))
                        _vstore(B, a, di, _vsub(_vload(G, oj + a, D), _vgather(v2f_eta[j], edges, (a,))))
                    _unrolled_quad(A, dj, B, di, L, X, Q)  # msg -= B^T A^-1 B
                    for a in range(di):
                        for t in range(a + 2):
                            b = t if t <= a else di
                            _vstore(msg, a, b, _vsub(_vload(msg, a, b), _vload(Q, a, b)))
                for l in range(LANES):
                    live[l] = g + l < n and upd[i, edges[l]]
                bad += _emit(msg, di, lam_l, step[i], rows, edges, live, f2v_eta[i], f2v_lam[i], damping, keep)
        else:  # residual space: G_k | y_k = J_k C_k [J_k^T | eta_k] per slot, then S_i per target
            for k in range(S):
                ok, dk = offsets[k], offsets[k + 1] - offsets[k]
                for a in range(dk):  # A = Lambda_k + lam I, jittered as a block of the joint
                    for b in range(a + 1):
                        _vstore(A, a, b, _vgather(v2f_lam[k], edges, (a, b)))
                    diag = _vadd(_vload(A, a, a), lam_l)
                    diag = _vfma(diag, _vsplat(jitter), _vadd(_vload(colsq, ok + a, 0), diag))
                    _vstore(A, a, a, _vadd(diag, nugget))
                    for r in range(m):  # B = [J_k^T | eta_k]
                        _vstore(B, a, r, _vload(Jw, r, ok + a))
                    _vstore(B, a, m, _vgather(v2f_eta[k], edges, (a,)))
                _unrolled_quad(A, dk, B, m, L, X, GY[k])
            for i in range(S):
                oi, di = offsets[i], offsets[i + 1] - offsets[i]
                for a in range(m):  # A = I + sum G_k, B = [J_i | r + sum y_k] over the other slots
                    for t in range(a + 2):
                        s = _vsplat(1.0 if t == a else 0.0) if t <= a else _vload(Jw, a, D)
                        for k in range(S):
                            if k != i:
                                s = _vadd(s, _vload(GY[k], a, t if t <= a else m))
                        if t <= a:
                            _vstore(A, a, t, s)
                        else:
                            _vstore(B, a, di, s)
                    for b in range(di):
                        _vstore(B, a, b, _vload(Jw, a, oi + b))
                _unrolled_quad(A, m, B, di, L, X, msg)
                for l in range(LANES):
                    live[l] = g + l < n and upd[i, edges[l]]
                bad += _emit(msg, di, lam_l, step[i], rows, edges, live, f2v_eta[i], f2v_lam[i], damping, keep)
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


# -- fused passes: one call per factor batch or store and pass, whatever its number of slots ----------

#: codes of the robust kernels for :func:`factor_weights`
ROBUST_CODES = {"none": 0, "dcs": 1, "huber": 2}


@_jit_exact
def factor_weights(JR, lo, robust, dcs_phi, huber_k, regularise, up, down, threshold, minimum, maximum,
                   lam, energy, weight, scale):
    """Energies, robust weights and regulariser of the factor rows ``lo + f`` of ``JR (n, m, D + 1)``.

    Per row: the whitened energy ``E = |r|^2``, its robust weight (``robust``: a code of
    :data:`ROBUST_CODES`, as :func:`swarmcal.gbp.robust_weight`), and, when ``regularise``, the
    regulariser's new ``lam`` from the previous energy (as :meth:`swarmcal.gbp.Regulariser.update`);
    ``lam``, ``energy``, ``weight`` (indexed by batch row) are updated and ``scale (n,)`` gets the
    square root of the weight (1 without a robust kernel)."""
    n, m, D = JR.shape[0], JR.shape[1], JR.shape[2] - 1
    for f in range(n):
        e = 0.0
        for a in range(m):
            e += JR[f, a, D] * JR[f, a, D]
        if robust == 1:
            s = min(1.0, 2.0 * dcs_phi / (dcs_phi + e))
            w = s * s
        elif robust == 2:
            norm = np.sqrt(e)
            w = 1.0 if norm <= huber_k else huber_k / max(norm, huber_k)
        else:
            w = 1.0
        b = lo + f
        if regularise and not np.isnan(energy[b]):
            new = lam[b] * up if e - energy[b] > threshold else lam[b] / down
            lam[b] = min(max(new, minimum), maximum)
        energy[b] = e
        weight[b] = w
        scale[f] = np.sqrt(w) if robust != 0 else 1.0


@_jit_exact
def moves_all(kinds, values, var, v2f_x, lo, upd, step):
    """:func:`moves` of every slot ``k`` of a factor batch: groups ``kinds (S,)``, per slot the store's
    ``values[k]``, the edges' ``var[k]`` and ``v2f_x[k]`` (flattened), ``upd[k]`` and ``step[k]``."""
    for k in range(len(kinds)):
        moves(kinds[k], values[k], var[k], v2f_x[k], lo, upd[k], step[k])


@_jit
def factor_update(JR, lo, robust, dcs_phi, huber_k, regularise, up, down, threshold, minimum, maximum, lam, energy,
                  weight, scale, kinds, values, var, v2f_x, upd, offsets, v2f_eta, v2f_lam, step, f2v_eta, f2v_lam,
                  jitter, damping):
    """The factor update of the rows ``lo + f`` of a batch linearised into ``JR`` in one call:
    :func:`factor_weights`, then, if any of their messages is delivered (``upd (S, rows)``), the
    moves of every slot (:func:`moves_all`) and the messages (:func:`factor_messages`). Returns the
    number of non-finite messages discarded."""
    factor_weights(JR, lo, robust, dcs_phi, huber_k, regularise, up, down, threshold, minimum, maximum, lam, energy,
                   weight, scale)
    wanted = False
    for k in range(upd.shape[0]):
        for f in range(lo, lo + JR.shape[0]):
            wanted = wanted or upd[k, f]
    if not wanted:
        return 0
    moves_all(kinds, values, var, v2f_x, lo, upd, step)
    return factor_messages(JR, lo, offsets, scale, lam, upd, v2f_eta, v2f_lam, step, f2v_eta, f2v_lam, jitter,
                           damping)


@_jit
def store_update(kind, n, prior_eta, prior_lam, belief_eta, belief_lam, values, fixed, remote, jitter,
                 step, informed, var, f2v_eta, f2v_lam, ns):
    """The variable update of the first ``n`` variables of a store of group ``kind`` in one pass.

    Beliefs from the prior and the messages of every edge ``k`` (``var[k]``, ``f2v_eta[k]``,
    ``f2v_lam[k]``, first ``ns[k]`` rows; :func:`accumulate`), the Newton step ``step (n, d)`` to their
    mean on the informed variables (:func:`newton_steps`), the variables shifted by it with their
    prior and belief (:func:`shift`), and the messages re-expressed at the new values
    (:func:`reexpress`). Returns the number of non-finite steps."""
    eta, lam = belief_eta[:n], belief_lam[:n]
    eta[...] = prior_eta[:n]
    lam[...] = prior_lam[:n]
    for k in range(len(var)):
        accumulate(eta, lam, var[k], f2v_eta[k], f2v_lam[k], ns[k])
    bad = newton_steps(eta, lam, fixed, remote, jitter, step, informed)
    idx = np.flatnonzero(informed)
    if len(idx):
        shift(kind, values, idx, step[idx], prior_eta, prior_lam, belief_eta, belief_lam)
        for k in range(len(var)):
            reexpress(var[k], f2v_eta[k], f2v_lam[k], step, ns[k])
    return bad


@_jit
def outgoing_all(var, upd, belief_eta, belief_lam, values, fixed, remote, f2v_eta, f2v_lam,
                 v2f_eta, v2f_lam, v2f_x, fixed_information, n):
    """:func:`outgoing` of every slot ``k`` of a factor batch (each argument but the last two a tuple
    over the slots)."""
    for k in range(len(var)):
        outgoing(var[k], upd[k], belief_eta[k], belief_lam[k], values[k], fixed[k], remote[k], f2v_eta[k],
                 f2v_lam[k], v2f_eta[k], v2f_lam[k], v2f_x[k], fixed_information, n)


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


# -- SE(2): poses ``(3, 3)``, tangents ``(x, y, theta)`` (3-tuples), as ``lie._se2`` ----------------


@_jit_inline
def _se2_angle(T):
    """Heading in (-pi, pi] of a pose ``T (3, 3)`` (as ``SO2Group.angle``)."""
    a = np.arctan2(T[1, 0], T[0, 0])
    return np.pi if a == -np.pi else a


@_jit_inline
def _se2_log(T):
    """``Log(T) = (V^-1 t, theta)`` of a pose ``T (3, 3)`` (as ``SE2Group.log``)."""
    theta = _se2_angle(T)
    tx, ty = T[0, 2], T[1, 2]
    h = 1.0 - theta * theta * _cot_c(theta)
    half = 0.5 * theta
    return (h * tx + half * ty, -half * tx + h * ty, theta)


@_jit_inline
def _se2_exp(tau, out):
    """``out (3, 3) = Exp(tau) = [[R(theta), V(theta) (x, y)], [0, 1]]`` (as ``SE2Group.exp``)."""
    x, y, theta = tau
    a = _sinc(theta)
    b = theta * _cosc(theta)
    c, s = np.cos(theta), np.sin(theta)
    out[0, 0], out[0, 1], out[0, 2] = c, -s, a * x - b * y
    out[1, 0], out[1, 1], out[1, 2] = s, c, b * x + a * y
    out[2, 0], out[2, 1], out[2, 2] = 0.0, 0.0, 1.0


@_jit_inline
def _se2_minus(Y, X, work):
    """``Y (-) X = Log(X^-1 Y)`` (a 3-tuple) for poses ``(3, 3)`` (``work (2, 3, 3)``)."""
    _inverse(X, work[0])
    _matmul(work[0], Y, work[1])
    return _se2_log(work[1])


@_jit_exact
def _se2_jr_column(tau):
    """``(c x - d y, d x + c y)``, ``c = (theta - sin) / theta^2``, ``d = (1 - cos) / theta^2`` (as
    ``SE2Group._jr_column``)."""
    x, y, theta = tau
    c = theta * _sinc_c(theta)
    d = _cosc(theta)
    return (c * x - d * y, d * x + c * y)


@_jit_inline
def _se2_jr(tau, out):
    """``out (3, 3) = jr(tau) = [[a, b, v_x], [-b, a, v_y], [0, 0, 1]]`` (as ``SE2Group.jr``)."""
    theta = tau[2]
    a, b = _sinc(theta), theta * _cosc(theta)
    v = _se2_jr_column(tau)
    out[0, 0], out[0, 1], out[0, 2] = a, b, v[0]
    out[1, 0], out[1, 1], out[1, 2] = -b, a, v[1]
    out[2, 0], out[2, 1], out[2, 2] = 0.0, 0.0, 1.0


@_jit_inline
def _se2_jr_inv(tau, out):
    """``out (3, 3) = jr(tau)^-1 = [[M^-1, -M^-1 v], [0, 1]]``, ``M^-1 = [[h, -theta/2], [theta/2, h]]``
    (as ``SE2Group.jr_inv``)."""
    theta = tau[2]
    h, b = 1.0 - theta * theta * _cot_c(theta), -0.5 * theta
    v = _se2_jr_column(tau)
    out[0, 0], out[0, 1], out[0, 2] = h, b, -(h * v[0] + b * v[1])
    out[1, 0], out[1, 1], out[1, 2] = -b, h, -(-b * v[0] + h * v[1])
    out[2, 0], out[2, 1], out[2, 2] = 0.0, 0.0, 1.0


@_jit_inline
def _se2_inverse_adjoint(T, work, out):
    """``out (3, 3) = Ad(T^-1) = [[R, (t_y, -t_x)^T], [0, 1]]`` with ``R, t`` of ``T^-1`` (``work (3, 3)``)."""
    _inverse(T, work)
    out[0, 0], out[0, 1], out[0, 2] = work[0, 0], work[0, 1], work[1, 2]
    out[1, 0], out[1, 1], out[1, 2] = work[1, 0], work[1, 1], -work[0, 2]
    out[2, 0], out[2, 1], out[2, 2] = 0.0, 0.0, 1.0


@_jit_inline
def _se2_point_jacobian(p, sign, out):
    """``out (2, 3) = sign [I, (-p_y, p_x)^T] = sign d(Exp(d) p) / dd`` at ``d = 0``."""
    out[0, 0], out[0, 1], out[0, 2] = sign, 0.0, -sign * p[1]
    out[1, 0], out[1, 1], out[1, 2] = 0.0, sign, sign * p[0]


@_jit_inline
def _between_se2(Xa, Xb, z, poses, Jr, Ad, JAd):
    """``r = Log(z^-1 D)``, ``D = Xa^-1 Xb`` (returned), ``Jr = Jr^-1(r)`` and ``JAd = Jr^-1(r) Ad(D^-1)``:
    the residual and Jacobians ``[-JAd, Jr]`` of ``Between(SE2)`` (``poses (3, 3, 3)``, ``Ad``: work)."""
    D = poses[2]
    _inverse(Xa, poses[0])
    _matmul(poses[0], Xb, D)
    tau = _se2_minus(D, z, poses)
    _se2_jr_inv(tau, Jr)
    _se2_inverse_adjoint(D, poses[0], Ad)
    _matmul(Jr, Ad, JAd)
    return tau


@_jit_exact
def linearise_prior_se2(points, meas, sigma, JR):
    """``Prior(SE2)`` at ``points = (X (n, 3, 3),)``, ``meas = z (n, 3, 3)``: ``r = Log(z^-1 X)``, ``J = Jr^-1(r)``."""
    (X,) = points
    poses, J = np.empty((2, 3, 3)), np.empty((3, 3))
    for f in range(len(X)):
        tau = _se2_minus(X[f], meas[f], poses)
        _se2_jr_inv(tau, J)
        _put(JR, f, sigma, 0, J, 1.0)
        _put_residual(JR, f, sigma, tau)


@_jit_exact
def linearise_between_se2(points, meas, sigma, JR):
    """``Between(SE2)`` at ``points = (T_WB(t-1), T_WB(t))`` ``(n, 3, 3)`` each, ``meas = z (n, 3, 3)``:
    ``r = Log(z^-1 D)`` with ``D = T_WB(t-1)^-1 T_WB(t)``, ``J = [-Jr^-1(r) Ad(D^-1), Jr^-1(r)]``."""
    Xa, Xb = points
    poses, J = np.empty((3, 3, 3)), np.empty((3, 3, 3))
    for f in range(len(Xa)):
        tau = _between_se2(Xa[f], Xb[f], meas[f], poses, J[0], J[1], J[2])
        _put(JR, f, sigma, 0, J[2], -1.0)
        _put(JR, f, sigma, 3, J[0], 1.0)
        _put_residual(JR, f, sigma, tau)


@_jit_exact
def linearise_calibrated_between_se2(points, meas, sigma, JR):
    """``CalibratedBetween(SE2, p)`` at ``points = (T_WB(t-1), T_WB(t)`` ``(n, 3, 3)``, ``c (n, p))``,
    ``meas = (z0, G) (n, 9 + 3 p)``: ``Between(SE2)`` with ``z = z0 Exp(G c)`` and, for ``c``,
    ``J = -Jl^-1(r) Jr(G c) G``."""
    Xa, Xb, c = points
    p = c.shape[1]
    poses, J = np.empty((5, 3, 3)), np.empty((5, 3, 3))
    G, JG, tc = np.empty((3, p)), np.empty((3, p)), np.empty(3)
    Z0, E, Z = poses[3], poses[4], np.empty((3, 3))
    for f in range(len(Xa)):
        for a in range(3):
            for b in range(3):
                Z0[a, b] = meas[f, 3 * a + b]
            for k in range(p):
                G[a, k] = meas[f, 9 + a * p + k]
        for a in range(3):
            s = 0.0
            for k in range(p):
                s += G[a, k] * c[f, k]
            tc[a] = s
        tau_c = (tc[0], tc[1], tc[2])
        _se2_exp(tau_c, E)
        _matmul(Z0, E, Z)
        r = _between_se2(Xa[f], Xb[f], Z, poses, J[0], J[1], J[2])
        _se2_jr_inv((-r[0], -r[1], -r[2]), J[1])
        _se2_jr(tau_c, J[3])
        _matmul(J[1], J[3], J[4])
        _matmul(J[4], G, JG)
        _put(JR, f, sigma, 0, J[2], -1.0)
        _put(JR, f, sigma, 3, J[0], 1.0)
        _put(JR, f, sigma, 6, JG, -1.0)
        _put_residual(JR, f, sigma, r)


@_jit_exact
def linearise_sensor_calibration_se2(points, meas, sigma, JR):
    """``SensorCalibration(SE2)`` at ``points = (T_WS, T_WB, T_BS)`` ``(n, 3, 3)`` each (``meas`` unused):
    ``r = Log(T_WS^-1 T_WB T_BS)``, ``J = [-Jl^-1(r), Jr^-1(r) Ad(T_BS^-1), Jr^-1(r)]``."""
    T_WS, T_WB, T_BS = points
    poses, J = np.empty((3, 3, 3)), np.empty((4, 3, 3))
    Jr, Jl, Ad, JAd = J[0], J[1], J[2], J[3]
    for f in range(len(T_WS)):
        _matmul(T_WB[f], T_BS[f], poses[2])
        tau = _se2_minus(poses[2], T_WS[f], poses)
        _se2_jr_inv(tau, Jr)
        _se2_jr_inv((-tau[0], -tau[1], -tau[2]), Jl)
        _se2_inverse_adjoint(T_BS[f], poses[0], Ad)
        _matmul(Jr, Ad, JAd)
        _put(JR, f, sigma, 0, Jl, -1.0)
        _put(JR, f, sigma, 3, JAd, 1.0)
        _put(JR, f, sigma, 6, Jr, 1.0)
        _put_residual(JR, f, sigma, tau)


@_jit_exact
def linearise_marker_calibration_2(points, meas, sigma, JR):
    """``MarkerCalibration(2)`` at ``points = (t_WM (n, 2), T_WB (n, 3, 3), t_BM (n, 2))`` (``meas`` unused):
    ``r = T_WB t_BM - t_WM`` (world frame), ``J = [-I, R_WB [I, (-t_y, t_x)^T], R_WB]``."""
    t_WM, T_WB, t_BM = points
    eye, P, RP = np.eye(2), np.empty((2, 3)), np.empty((2, 3))
    for f in range(len(t_WM)):
        T, t = T_WB[f], (t_BM[f, 0], t_BM[f, 1])
        R = T[:2, :2]
        _se2_point_jacobian(t, 1.0, P)
        _matmul(R, P, RP)
        _put(JR, f, sigma, 0, eye, -1.0)
        _put(JR, f, sigma, 2, RP, 1.0)
        _put(JR, f, sigma, 5, R, 1.0)
        _put_residual(JR, f, sigma, (R[0, 0] * t[0] + R[0, 1] * t[1] + T[0, 2] - t_WM[f, 0],
                                     R[1, 0] * t[0] + R[1, 1] * t[1] + T[1, 2] - t_WM[f, 1]))


@_jit_exact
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
        _se2_point_jacobian((x, y), -1.0, P)
        _matmul(H, P, HP)
        _matmul(H, T[:2, :2].T, HR)
        _put(JR, f, sigma, 0, HP, 1.0)
        _put(JR, f, sigma, 3, HR, 1.0)
        _put_residual(JR, f, sigma, (r - meas[f, 0], _wrap_angle(np.arctan2(y, x) - meas[f, 1])))


@_jit_exact
def _linearise_marginal(points, kinds, dims, meas, sigma, JR):
    """``Marginal(groups)`` at ``points`` (per slot ``(n, q_i)``, the values flattened), slot groups
    ``kinds (S,)`` (:func:`group_kind`) of tangent dimensions ``dims (S,)``, ``meas = (x0_0, ..., R, c)``:
    ``r = R [x_0 (-) x0_0, ...] + c``, ``J_i = R[:, cols_i] Jr^-1(x_i (-) x0_i)``."""
    S = len(points)
    n, m = JR.shape[0], JR.shape[1]
    q0 = 0
    for i in range(S):
        q0 += points[i].shape[1]
    step, Jinv = np.empty(m), np.zeros((S, 6, 6))
    X0, poses, blocks, J6 = np.empty((4, 4)), np.empty((2, 4, 4)), np.empty((3, 3, 3)), np.empty((2, 6, 6))
    X0_2, poses_2 = np.empty((3, 3)), np.empty((2, 3, 3))
    for f in range(n):
        q, col = 0, 0
        for i in range(S):
            x, d = points[i][f], dims[i]
            if kinds[i] == GROUP_SE3:
                for a in range(16):
                    X0[a // 4, a % 4] = meas[f, q + a]
                rho, phi = _se3_minus(x.reshape(4, 4), X0, poses)
                _se3_inverse_jacobians(rho, phi, J6[0], J6[1], blocks)
                for a in range(3):
                    step[col + a], step[col + 3 + a] = rho[a], phi[a]
                Jinv[i] = J6[0]
            elif kinds[i] == GROUP_SE2:
                for a in range(9):
                    X0_2[a // 3, a % 3] = meas[f, q + a]
                tau = _se2_minus(x.reshape(3, 3), X0_2, poses_2)
                _se2_jr_inv(tau, Jinv[i, :3, :3])
                for a in range(3):
                    step[col + a] = tau[a]
            else:
                for a in range(d):
                    step[col + a] = x[a] - meas[f, q + a]
                    for b in range(d):
                        Jinv[i, a, b] = 1.0 if a == b else 0.0
            q += points[i].shape[1]
            col += d
        for a in range(m):
            inv = 1.0 / sigma[f, a]
            s = 0.0
            for b in range(m):
                s += meas[f, q0 + a * m + b] * step[b]
            JR[f, a, m] = (s + meas[f, q0 + m * m + a]) * inv
            col = 0
            for i in range(S):
                for j in range(dims[i]):
                    s = 0.0
                    for k in range(dims[i]):
                        s += meas[f, q0 + a * m + col + k] * Jinv[i, k, j]
                    JR[f, a, col + j] = s * inv
                col += dims[i]


def marginal(groups: tuple[Group, ...]) -> Callable | None:
    """``Marginal(groups)``'s kernel, when every group has a compiled ``minus`` (:func:`group_kind`)."""
    kinds = [group_kind(g) for g in groups]
    if None in kinds:
        return None
    kinds, dims = np.array(kinds, dtype=np.int64), np.array([g.tangent_dim for g in groups], dtype=np.int64)

    def kernel(points, meas, sigma, JR):
        flat = tuple(np.ascontiguousarray(x).reshape(len(x), -1) for x in points)
        _linearise_marginal(flat, kinds, dims, meas, sigma, JR)

    return kernel


def linearisation(factor: object) -> Callable | None:
    """The compiled linearisation that a factor type carries (its ``compiled_linearisation()``), ``None`` if it
    has none (use ``factor.linearize``).

    It is called as ``kernel(points, meas, sigma, JR)`` on ``n`` factor rows, with ``points`` the
    slots' linearisation points (a tuple of ``(n, *param_shape)`` arrays), ``meas (n, *measurement_shape)``
    (``None`` for factors without one) and ``sigma (n, m)``, and writes ``JR (n, m, D + 1)``:
    ``[J_0 | ... | r]`` with each residual row divided by its sigma, as the engine whitens
    ``factor.linearize(points, meas)``. The kernels of the factor types of :mod:`swarmcal.factors`
    are the functions below (:func:`prior`, :func:`between`, ...), by group or dimension.
    """
    carried = getattr(factor, "compiled_linearisation", None)
    return carried() if carried is not None else None


def prior(group: Group) -> Callable | None:
    """``Prior(group)``'s kernel (SE(3), SE(2), R^n)."""
    return {GROUP_SE3: linearise_prior_se3, GROUP_SE2: linearise_prior_se2,
            GROUP_RN: linearise_prior_rn}.get(group_kind(group))


def between(group: Group) -> Callable | None:
    """``Between(group)``'s kernel (SE(3), SE(2))."""
    return {GROUP_SE3: linearise_between_se3, GROUP_SE2: linearise_between_se2}.get(group_kind(group))


def calibrated_between(group: Group) -> Callable | None:
    """``CalibratedBetween(group, p)``'s kernel (SE(2), any ``p``)."""
    return linearise_calibrated_between_se2 if group is SE2 else None


def sensor_calibration(group: Group) -> Callable | None:
    """``SensorCalibration(group)``'s kernel (SE(3), SE(2))."""
    return {GROUP_SE3: linearise_sensor_calibration_se3,
            GROUP_SE2: linearise_sensor_calibration_se2}.get(group_kind(group))


def marker_calibration(dim: int) -> Callable | None:
    """``MarkerCalibration(dim)``'s kernel (2, 3)."""
    return {3: linearise_marker_calibration_3, 2: linearise_marker_calibration_2}.get(dim)


def range_bearing(dim: int) -> Callable | None:
    """``RangeBearing(dim)``'s kernel (2, 3)."""
    return {3: linearise_range_bearing_3, 2: linearise_range_bearing_2}.get(dim)


# -- moves and shifts of variables: compiled ``minus`` and ``plus`` -------------------------------

#: codes of the groups whose ``plus`` and ``minus`` are compiled (:func:`group_kind`)
GROUP_RN, GROUP_SE3, GROUP_SE2 = 0, 1, 2


def group_kind(group: Group) -> int | None:
    """The code of ``group`` for :func:`moves` and :func:`shift`: ``GROUP_RN``, ``GROUP_SE3``, ``GROUP_SE2``,
    or ``None`` when its ``plus`` and ``minus`` are not compiled (use the group's numpy code)."""
    if isinstance(group, Rn):
        return GROUP_RN
    return GROUP_SE3 if group is SE3 else GROUP_SE2 if group is SE2 else None


@_jit_exact
def shift(kind, values, idx, delta, prior_eta, prior_lam, belief_eta, belief_lam):
    """``VariableStore.shift``: ``values[v] <- values[v] (+) delta[j]`` for ``v = idx[j]`` (``plus`` of group
    ``kind``, see :func:`group_kind`; ``values (vars, p)`` flattened, ``delta (k, d)``), and the prior and
    the belief follow the move: ``eta[v] -= Lambda[v] delta[j]``."""
    work, work_2 = np.empty((2, 4, 4)), np.empty((2, 3, 3))
    d = delta.shape[1]
    for j in range(len(idx)):
        v = idx[j]
        if kind == GROUP_SE3:
            X = values[v].reshape(4, 4)
            _se3_exp((delta[j, 0], delta[j, 1], delta[j, 2]), (delta[j, 3], delta[j, 4], delta[j, 5]), work[0])
            _matmul(X, work[0], work[1])
            X[...] = work[1]
        elif kind == GROUP_SE2:
            X = values[v].reshape(3, 3)
            _se2_exp((delta[j, 0], delta[j, 1], delta[j, 2]), work_2[0])
            _matmul(X, work_2[0], work_2[1])
            X[...] = work_2[1]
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
    work, work_2 = np.empty((2, 4, 4)), np.empty((2, 3, 3))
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
        elif kind == GROUP_SE2:
            tau2 = _se2_minus(values[v].reshape(3, 3), v2f_x[e].reshape(3, 3), work_2)
            for a in range(3):
                step[f, a] = tau2[a]
        else:
            for a in range(d):
                step[f, a] = values[v, a] - v2f_x[e, a]
