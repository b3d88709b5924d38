"""The engine's compiled passes (numba; optional: ``pip install 'swarmcal[fast]'``).

Each kernel is one pass over the rows of a factor batch, a store or an edge set and does per row what
the numpy passes of :mod:`swarmcal.gbp.graph` do per batch, with the same formulas (information form
for factors of at most two slots, the matrix inversion lemma in the residual space for more, the same
relative jitter), so both backends agree to rounding. The per-row algebra of small matrices runs in
registers and L1 instead of through thousands of numpy calls on intermediate arrays; the
factor-to-variable messages run it on ``LANES`` rows at once, in SIMD registers (*lane vectors*,
below). Each kernel is serial and releases the GIL: on large graphs the engine runs a pass's
independent calls (chunks of rows, stores, batches) on threads (:class:`swarmcal.gbp.plan._Workers`).

It owns the fused passes (:func:`factor_update`: energies, robust weights, regulariser, moves,
messages; :func:`store_update`: beliefs, Newton steps, shifts, re-expression; :func:`outgoing_all`:
the variable-to-factor messages), their parts, and :func:`moves` and :func:`shift`, the compiled
``minus`` and ``plus`` of SE(3), SE(2) and R^n stores (the Lie maths of :mod:`swarmcal.lie.compiled`).
The factors' linearisations are not here: each factor type carries its own
(``factor.compiled_linearisation()``, :func:`linearisation`); this module does not know the catalogue
of factors.

Conventions: arrays are indexed by batch row (``lo + f`` for the rows of a chunk), values flattened
to ``(vars, p)``, messages ``(eta (d,), Lambda (d, d))`` as in :mod:`swarmcal.gbp.storage`; kernels that
may drop a non-finite message or step return how many they dropped.

``AVAILABLE`` says whether numba is importable (the flag the engine reads to pick its backend);
without it these are plain Python functions that the engine never calls (it uses its numpy backend).
"""

from __future__ import annotations

from collections.abc import Callable

import numpy as np

from swarmcal.lie.compiled import (AVAILABLE, GROUP_SE2, GROUP_SE3, jit, jit_exact, matmul, se2_exp, se2_minus, se3_exp,
    se3_minus)

#: factor rows processed together, one per SIMD lane (one AVX-512 register of doubles, two AVX2 ones)
LANES = 8


@jit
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
    import numba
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


@jit
def _lane_array(shape):
    """``np.empty(shape + (LANES,))`` aligned to the size of a lane vector (64 bytes; numba aligns to
    32): an unaligned lane vector spans two cache lines (all unaligned: message kernels 14% slower)."""
    size = LANES
    for s in shape:
        size *= s
    buf = np.empty(size + LANES)
    start = (-buf.ctypes.data % (8 * LANES)) // 8
    return buf[start:start + size].reshape(shape + (LANES,))


@jit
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


@jit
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


@jit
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


@jit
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


@jit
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


@jit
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


@jit
def accumulate(eta, lam, var, f2v_eta, f2v_lam, n):
    """``eta[var[f]] += f2v_eta[f]``, ``lam[var[f]] += f2v_lam[f]`` for edges ``f < n``."""
    d = eta.shape[1]
    for f in range(n):
        v = var[f]
        for a in range(d):
            eta[v, a] += f2v_eta[f, a]
            for b in range(d):
                lam[v, a, b] += f2v_lam[f, a, b]


@jit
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


@jit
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


@jit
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


@jit_exact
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


@jit_exact
def moves_all(kinds, values, var, v2f_x, lo, upd, step):
    """:func:`moves` of every slot ``k`` of a factor batch: groups ``kinds (S,)``, per slot the store's
    ``values[k]``, the edges' ``var[k]`` and ``v2f_x[k]`` (flattened), ``upd[k]`` and ``step[k]``."""
    for k in range(len(kinds)):
        moves(kinds[k], values[k], var[k], v2f_x[k], lo, upd[k], step[k])


@jit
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


@jit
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


@jit
def outgoing_all(var, upd, belief_eta, belief_lam, values, fixed, remote, f2v_eta, f2v_lam,
                 v2f_eta, v2f_lam, v2f_x, fixed_information, n):
    """:func:`outgoing` of every slot ``k`` of a factor batch (each argument but the last two a tuple
    over the slots)."""
    for k in range(len(var)):
        outgoing(var[k], upd[k], belief_eta[k], belief_lam[k], values[k], fixed[k], remote[k], f2v_eta[k],
                 f2v_lam[k], v2f_eta[k], v2f_lam[k], v2f_x[k], fixed_information, n)


# -- the factors' compiled linearisations ----------------------------------------------------------


def linearisation(factor: object) -> Callable | None:
    """The compiled linearisation that a factor type carries (its ``compiled_linearisation()``, the contract
    of :meth:`swarmcal.factors.Factor.compiled_linearisation`), ``None`` if it has none (the engine then
    uses ``factor.linearize``)."""
    carried = getattr(factor, "compiled_linearisation", None)
    return carried() if carried is not None else None


# -- moves and shifts of variables: compiled ``minus`` and ``plus`` -------------------------------


@jit_exact
def shift(kind, values, idx, delta, prior_eta, prior_lam, belief_eta, belief_lam):
    """``VariableStore.shift``: ``values[v] <- values[v] (+) delta[j]`` for ``v = idx[j]`` (``plus`` of group
    ``kind``, see :func:`swarmcal.lie.compiled.group_kind`; ``values (vars, p)`` flattened, ``delta (k, d)``), and the prior and
    the belief follow the move: ``eta[v] -= Lambda[v] delta[j]``."""
    work, work_2 = np.empty((2, 4, 4)), np.empty((2, 3, 3))
    d = delta.shape[1]
    for j in range(len(idx)):
        v = idx[j]
        if kind == GROUP_SE3:
            X = values[v].reshape(4, 4)
            se3_exp((delta[j, 0], delta[j, 1], delta[j, 2]), (delta[j, 3], delta[j, 4], delta[j, 5]), work[0])
            matmul(X, work[0], work[1])
            X[...] = work[1]
        elif kind == GROUP_SE2:
            X = values[v].reshape(3, 3)
            se2_exp((delta[j, 0], delta[j, 1], delta[j, 2]), work_2[0])
            matmul(X, work_2[0], work_2[1])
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


@jit_exact
def moves(kind, values, var, v2f_x, lo, upd, step):
    """The moves ``step (n, d)`` of the variables of edges ``lo + f`` since they sent their points:
    ``x_v (-) x_f`` (``minus`` of group ``kind``, see :func:`swarmcal.lie.compiled.group_kind`) on the delivered edges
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
            tau = se3_minus(values[v].reshape(4, 4), v2f_x[e].reshape(4, 4), work)
            for a in range(3):
                step[f, a], step[f, a + 3] = tau[0][a], tau[1][a]
        elif kind == GROUP_SE2:
            tau2 = se2_minus(values[v].reshape(3, 3), v2f_x[e].reshape(3, 3), work_2)
            for a in range(3):
                step[f, a] = tau2[a]
        else:
            for a in range(d):
                step[f, a] = values[v, a] - v2f_x[e, a]
