"""Batched small-matrix algebra of the numpy passes: SPD inverses and quadratic forms over a batch of
small matrices, and the reused work arrays they write into.

Conventions: batches are the first axis (``(B, n, n)``); symmetric inputs are read by their lower
triangle; the inverses loop over the small dimension, each step one vectorised operation over the
batch (numpy's batched LAPACK calls cost several times as much per small matrix); intermediates go
into :class:`_Scratch` buffers instead of fresh temporaries. The relative jitter that keeps blocks
without information invertible is :func:`_add_jitter` (see :func:`spd_inverse`).
"""

from __future__ import annotations

import math

import numpy as np


def _symmetrise(a: np.ndarray) -> np.ndarray:
    return 0.5 * (a + np.swapaxes(a, -1, -2))


class _Scratch:
    """Work arrays reused across iterations, by name (views of flat buffers that only grow).

    A fresh temporary of 0.1-4 MB is mapped anew by the allocator on every call and costs
    one page fault per 4 KiB page, more than the arithmetic on it; the engine keeps its
    per-batch intermediates here instead. A view is valid until its name is asked for again.
    """

    def __init__(self) -> None:
        self._buffers: dict[str, np.ndarray] = {}

    def __call__(self, name: str, shape: tuple[int, ...]) -> np.ndarray:
        size = math.prod(shape)
        buf = self._buffers.get(name)
        if buf is None or buf.size < size:
            buf = self._buffers[name] = np.empty(size if buf is None else max(size, 2 * buf.size))
        return buf[:size].reshape(shape)


def _cholesky_inverse(a: np.ndarray, ws: _Scratch) -> np.ndarray:
    """Lower-triangular ``M (B, n, n)`` with ``a^-1 = M^T M`` for SPD ``a (B, n, n)`` (lower triangle read).

    Cholesky ``a = L L^T`` and ``M = L^-1`` by loops over the small dimension on a batch-last
    copy, each step one vectorised operation over the batch (numpy's batched LAPACK calls
    cost several times as much per small matrix). Returns a scratch array.
    """
    B, n = a.shape[0], a.shape[-1]
    L = ws("chol_L", (n, n, B))
    np.copyto(L, a.transpose(1, 2, 0))
    t = ws("chol_t", (n, n, B))
    s = ws("chol_s", (n, B))
    for j in range(n):
        col = L[j:, j]
        if j:
            np.multiply(L[j:, :j], L[j, :j], out=t[: n - j, :j])
            np.subtract(col, np.sum(t[: n - j, :j], axis=1, out=s[: n - j]), out=col)
        np.sqrt(L[j, j], out=L[j, j])
        np.divide(1.0, L[j, j], out=L[j, j])  # the diagonal holds 1 / L_jj, the diagonal of M
        np.multiply(L[j + 1:, j], L[j, j], out=L[j + 1:, j])
    for i in range(1, n):  # row i of M from the rows above it: M_i: = -M_ii sum_k L_ik M_k:
        np.multiply(L[:i, :i], L[i, :i, None], out=t[:i, :i])
        np.sum(t[:i, :i], axis=0, out=s[:i])
        np.multiply(s[:i], L[i, i], out=s[:i])
        np.negative(s[:i], out=L[i, :i])
        L[i - 1, i:] = 0.0
    M = ws("chol_M", (B, n, n))
    np.copyto(M, L.transpose(2, 0, 1))
    return M


def _quad(P: np.ndarray, A: np.ndarray, p: int, out: np.ndarray, ws: _Scratch) -> np.ndarray:
    """``A[..., :p]^T P^-1 A`` into ``out (B, p, q)`` for SPD ``P (B, n, n)`` and ``A (B, n, q)``."""
    M = _cholesky_inverse(P, ws)
    X = np.matmul(M, A, out=ws("quad_X", A.shape))
    Xt = ws("quad_Xt", (len(A), p, A.shape[1]))
    np.copyto(Xt, X[..., :p].transpose(0, 2, 1))
    return np.matmul(Xt, X, out=out)


def _gather(a: np.ndarray, idx: np.ndarray, out: np.ndarray) -> np.ndarray:
    """``a[idx]`` into ``out`` (``np.take`` buffers ``out`` unless ``mode`` is given; indices are valid)."""
    return np.take(a, idx, axis=0, out=out, mode="clip")


def _add_jitter(a: np.ndarray, diag: np.ndarray, mean_diag: np.ndarray, jitter: float) -> None:
    """``a (B, n, n) += jitter diag + (jitter^2 mean_diag + 1e-300) I`` on the diagonal, in place."""
    dv = a.reshape(len(a), -1)[:, :: a.shape[-1] + 1]
    dv += jitter * diag + (jitter * jitter * mean_diag + 1e-300)[:, None]


def spd_inverse(a: np.ndarray, jitter: float = 0.0) -> np.ndarray:
    """Inverse ``(..., n, n)`` of a batch of symmetric positive semi-definite matrices.

    ``jitter`` adds ``jitter`` times each diagonal element (plus ``jitter**2`` times the mean
    diagonal, for blocks with no information at all, such as a new variable) to the
    diagonal: a relative Levenberg-style nudge that keeps rank-deficient joints invertible
    without changing results to any precision that matters.
    """
    shape = np.shape(a)
    a = np.array(a, dtype=float).reshape((-1,) + shape[-2:])
    if jitter > 0.0:
        diag = np.diagonal(a, axis1=-2, axis2=-1).copy()
        _add_jitter(a, diag, np.mean(diag, axis=-1), jitter)
    M = _cholesky_inverse(a, _Scratch())
    return _symmetrise(np.swapaxes(M, -1, -2) @ M).reshape(shape)
