"""Products of small matrices as plain loops.

numba sends every ``@`` to BLAS, whose call overhead (~100 ns) dwarfs the work for 3x3 and 8x6
operands; these loops are 2-3 times faster there. For large operands (the 23x23 Riccati products)
keep ``@``.
"""

import numpy as np
from numba import njit

from flightstack.jit import KERNEL


@njit(**KERNEL)
def mv(A, x):
    """A @ x for A (m, n), x (n,)."""
    out = np.empty(A.shape[0])
    mv_into(out, A, x)
    return out


@njit(**KERNEL)
def mv_into(out, A, x):
    """out = A @ x for A (m, n), x (n,), out (m,) (allocates nothing)."""
    m, n = A.shape
    for i in range(m):
        s = 0.0
        for j in range(n):
            s += A[i, j] * x[j]
        out[i] = s


@njit(**KERNEL)
def mtv(A, x):
    """A.T @ x for A (m, n), x (m,)."""
    m, n = A.shape
    out = np.zeros(n)
    for i in range(m):
        xi = x[i]
        for j in range(n):
            out[j] += A[i, j] * xi
    return out


@njit(**KERNEL)
def mm(A, B):
    """A @ B for A (m, n), B (n, p)."""
    m, n = A.shape
    p = B.shape[1]
    out = np.zeros((m, p))
    for i in range(m):
        for k in range(n):
            a = A[i, k]
            for j in range(p):
                out[i, j] += a * B[k, j]
    return out


@njit(**KERNEL)
def mtm(A, B):
    """A.T @ B for A (n, m), B (n, p)."""
    n, m = A.shape
    p = B.shape[1]
    out = np.zeros((m, p))
    for k in range(n):
        for i in range(m):
            a = A[k, i]
            for j in range(p):
                out[i, j] += a * B[k, j]
    return out
