"""Numerical kernels of the universal-kriging model (SPEC section 5, paper eqs. 7-12).

Everything here works in the model's internal (scaled) units and does no argument checking; the
public class :class:`rehabgp.gp.UniversalKriging` validates its inputs before calling in.

The correlation is the squared exponential ``k(a, b) = exp(-sum_k omega_k (a_k - b_k)^2)``.
"""

from __future__ import annotations

import math

import numba
import numpy as np

__all__ = [
    "TREND_CODES",
    "corr_cross",
    "corr_matrix",
    "grad_log_omega",
    "n_basis",
    "polynomial_basis",
]

#: Integer codes of the named trends, as used by the compiled predictors.
TREND_CODES = {"constant": 0, "linear": 1, "quadratic": 2}


def n_basis(trend_code: int, d: int) -> int:
    """Number of basis functions ``p`` of a named polynomial trend in ``d`` dimensions."""
    if trend_code == 0:
        return 1
    if trend_code == 1:
        return 1 + d
    return 1 + d + d * (d + 1) // 2


def polynomial_basis(X: np.ndarray, trend_code: int) -> np.ndarray:
    """Evaluate a named polynomial trend basis.

    Parameters
    ----------
    X : ndarray of shape (n, d)
        Points (in whatever units the trend is defined in; the model uses its scaled units).
    trend_code : int
        0 constant ``[1]``; 1 linear ``[1, x_1 .. x_d]``; 2 quadratic
        ``[1, x_1 .. x_d, x_i x_j for i <= j]`` (pairs in row-major order: (1,1), (1,2) .. (1,d),
        (2,2) .. (d,d)). The compiled predictors in :mod:`rehabgp.gp.fast` use the same order.

    Returns
    -------
    B : ndarray of shape (n, p)
        ``B[i, j] = b_j(X[i])``.
    """
    n, d = X.shape
    B = np.empty((n, n_basis(trend_code, d)))
    B[:, 0] = 1.0
    if trend_code >= 1:
        B[:, 1 : 1 + d] = X
    if trend_code == 2:
        col = 1 + d
        for i in range(d):
            for j in range(i, d):
                B[:, col] = X[:, i] * X[:, j]
                col += 1
    return B


@numba.njit(cache=True)
def corr_matrix(Xs, omega, out):  # pragma: no cover - compiled
    """Fill ``out`` (n, n) with the symmetric correlation matrix of ``Xs`` (unit diagonal)."""
    n, d = Xs.shape
    for i in range(n):
        out[i, i] = 1.0
        for j in range(i):
            s = 0.0
            for k in range(d):
                t = Xs[i, k] - Xs[j, k]
                s += omega[k] * t * t
            v = math.exp(-s)
            out[i, j] = v
            out[j, i] = v


@numba.njit(cache=True)
def corr_cross(A, Xs, omega, out):  # pragma: no cover - compiled
    """Fill ``out`` (na, n) with ``k(A[i], Xs[j])``."""
    na, d = A.shape
    n = Xs.shape[0]
    for i in range(na):
        for j in range(n):
            s = 0.0
            for k in range(d):
                t = A[i, k] - Xs[j, k]
                s += omega[k] * t * t
            out[i, j] = math.exp(-s)


@numba.njit(cache=True)
def grad_log_omega(kinv, alpha, inv_sigma2, R, Xs, omega, g):  # pragma: no cover - compiled
    """Gradient of the concentrated log-likelihood with respect to ``log omega``.

    With ``W = alpha alpha^T / sigma2 - K^-1`` and ``dK/dlog omega_k = -omega_k D_k o R``
    (``D_k[i, j] = (x_ik - x_jk)^2``), ``g_k = -(omega_k / 2) sum_ij W_ij R_ij D_k,ij``. Only the
    strict lower triangle of ``kinv`` is read (as returned by LAPACK ``potri``), and ``R`` is
    symmetric; ``g`` (d,) is overwritten.
    """
    n, d = Xs.shape
    for k in range(d):
        g[k] = 0.0
    for j in range(n):
        aj = alpha[j] * inv_sigma2
        for i in range(j + 1, n):
            c = (alpha[i] * aj - kinv[i, j]) * R[j, i]
            for k in range(d):
                t = Xs[i, k] - Xs[j, k]
                g[k] += c * t * t
    for k in range(d):
        g[k] *= -omega[k]
