"""Compiled squared-exponential correlation kernels (SPEC section 5, paper eq. 8).

``k(a, b) = exp(-sum_k omega_k (a_k - b_k)^2)``, evaluated in the model's internal (scaled)
units. Every kernel is built on the one helper :func:`wsqdist`; none checks its arguments (the
public classes validate before calling in).
"""

from __future__ import annotations

import math

import numba

__all__ = ["corr_cross", "corr_sym", "grad_cross", "grad_log_omega", "wsqdist"]


@numba.njit(cache=True, inline="always")
def wsqdist(a, b, w):  # pragma: no cover - compiled
    """Scaled squared distance ``sum_k w_k (a_k - b_k)^2`` of two (d,) vectors."""
    s = 0.0
    for k in range(a.shape[0]):
        t = a[k] - b[k]
        s += w[k] * t * t
    return s


@numba.njit(cache=True)
def corr_cross(A, B, w, out):  # pragma: no cover - compiled
    """Fill ``out`` (na, nb) with ``k(A[i], B[j])``."""
    for i in range(A.shape[0]):
        for j in range(B.shape[0]):
            out[i, j] = math.exp(-wsqdist(A[i], B[j], w))


@numba.njit(cache=True)
def corr_sym(X, w, diag, out, full):  # pragma: no cover - compiled
    """Fill ``out`` (n, n) with ``k(X[i], X[j]) + diag * [i == j]``.

    Row-major writes only: with ``full=False`` just the upper triangle ``j >= i`` is written,
    which is the lower triangle of the Fortran-ordered ``out.T`` that LAPACK factorises in place.
    """
    n = X.shape[0]
    for i in range(n):
        out[i, i] = 1.0 + diag
        for j in range(i + 1, n):
            out[i, j] = math.exp(-wsqdist(X[i], X[j], w))
    if full:
        for i in range(n):
            for j in range(i):
                out[i, j] = out[j, i]


@numba.njit(cache=True)
def grad_log_omega(X, w, kinv_t, alpha, inv_sigma2, g):  # pragma: no cover - compiled
    """Omega part of the concentrated log-likelihood gradient, w.r.t. ``log omega``.

    With ``W = alpha alpha^T / sigma2 - K^-1`` and ``dK/dlog omega_k = -omega_k D_k o R``
    (``D_k[i, j] = (x_ik - x_jk)^2``), ``g_k = -(omega_k / 2) sum_ij W_ij R_ij D_k,ij``: the trace
    term ``sum(K^-1 o dK)`` and the data term in one pass, ``R`` recomputed (cheaper than storing
    it). ``kinv_t`` holds ``K^-1`` in its upper triangle (row-major reads; the lower triangle of
    LAPACK ``potri``'s Fortran-ordered output); ``g`` (d,) is overwritten.
    """
    n, d = X.shape
    for k in range(d):
        g[k] = 0.0
    for i in range(n):
        ai = alpha[i] * inv_sigma2
        for j in range(i + 1, n):
            c = (alpha[j] * ai - kinv_t[i, j]) * math.exp(-wsqdist(X[i], X[j], w))
            for k in range(d):
                t = X[i, k] - X[j, k]
                g[k] += c * t * t
    for k in range(d):
        g[k] *= -w[k]


@numba.njit(cache=True)
def grad_cross(A, B, w, K, W, g):  # pragma: no cover - compiled
    """Add ``sum_ij W_ij dK_ij / dlog omega_k`` to ``g`` (d,), ``K = k(A_i, B_j)`` given.

    ``dK/dlog omega_k = -omega_k D_k o K`` with ``D_k[i, j] = (A_ik - B_jk)^2``.
    """
    d = A.shape[1]
    for i in range(A.shape[0]):
        for j in range(B.shape[0]):
            c = W[i, j] * K[i, j]
            for k in range(d):
                t = A[i, k] - B[j, k]
                g[k] -= w[k] * c * t * t
