"""Small dense linear algebra for the compiled kernel (matrices of a few to a few dozen rows,
where LAPACK's call overhead would exceed the arithmetic)."""

from __future__ import annotations

import math

from numba import njit

from .jit import compiled_only


@compiled_only
def multiply(a, b, out):
    """out = a b (``out`` distinct from both): a loop along rows, each entry summed over k in
    order, so the same bits on every machine and in every process (BLAS's np.dot, twice as fast
    at 22 x 22, gave a native host's process other last bits than fmpy's in-process run:
    tests/test_native_host.py)."""
    for r in range(a.shape[0]):
        row = out[r]
        row[:] = 0.0
        for k in range(a.shape[1]):
            ark = a[r, k]
            source = b[k]
            for c in range(b.shape[1]):
                row[c] += ark * source[c]


@njit(cache=True)
def cholesky(a, lower):
    """The lower Cholesky factor of the symmetric ``a`` into ``lower``; False if ``a`` is not
    positive definite."""
    size = a.shape[0]
    for j in range(size):
        s = a[j, j]
        for k in range(j):
            s -= lower[j, k] * lower[j, k]
        if not (s > 0.0):
            return False
        diagonal = math.sqrt(s)
        lower[j, j] = diagonal
        for r in range(j + 1, size):
            t = a[r, j]
            for k in range(j):
                t -= lower[r, k] * lower[j, k]
            lower[r, j] = t / diagonal
        for r in range(j):
            lower[r, j] = 0.0
    return True


@compiled_only
def cholesky_solve(lower, b, x):
    """x = A^-1 b for A = lower lower^T (``x`` may be ``b``)."""
    size = b.shape[0]
    for r in range(size):
        s = b[r]
        for k in range(r):
            s -= lower[r, k] * x[k]
        x[r] = s / lower[r, r]
    for r in range(size - 1, -1, -1):
        s = x[r]
        for k in range(r + 1, size):
            s -= lower[k, r] * x[k]
        x[r] = s / lower[r, r]
