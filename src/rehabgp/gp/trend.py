"""Polynomial trend bases ``b(z)`` of universal kriging (paper eq. 7).

Column order (used everywhere, including the compiled point predictors): constant ``[1]``;
linear ``[1, x_1 .. x_d]``; quadratic ``[1, x_1 .. x_d, x_i x_j for i <= j]`` with the pairs in
row-major order (1,1), (1,2) .. (1,d), (2,2) .. (d,d).
"""

from __future__ import annotations

import numba
import numpy as np

__all__ = ["TREND_CODES", "basis_dot", "mu_original", "n_basis", "polynomial_basis"]

#: Integer codes of the named trends, as used by the compiled predictors.
TREND_CODES = {"constant": 0, "linear": 1, "quadratic": 2}


def n_basis(trend_code: int, d: int) -> int:
    """Number of basis functions ``p`` of a named polynomial trend in ``d`` dimensions."""
    return (1, 1 + d, 1 + d + d * (d + 1) // 2)[trend_code]


@numba.njit(cache=True)
def basis_dot(z, x_shift, x_scale, trend_code, coef, out):  # pragma: no cover - compiled
    """``b(zs)^T coef`` of one point, ``zs = (z - x_shift) / x_scale`` formed on the fly.

    ``b(zs)`` (p,) is also written to ``out`` unless ``out`` is empty; an empty ``coef`` gives
    0. Needs no work buffer, so the compiled predictors stay allocation-free.
    """
    d = z.shape[0]
    dot, keep = coef.shape[0] > 0, out.shape[0] > 0
    acc = coef[0] if dot else 0.0
    if keep:
        out[0] = 1.0
    if trend_code >= 1:
        for k in range(d):
            v = (z[k] - x_shift[k]) / x_scale[k]
            if keep:
                out[1 + k] = v
            if dot:
                acc += coef[1 + k] * v
    if trend_code == 2:
        col = 1 + d
        for a in range(d):
            va = (z[a] - x_shift[a]) / x_scale[a]
            for b in range(a, d):
                v = va * ((z[b] - x_shift[b]) / x_scale[b])
                if keep:
                    out[col] = v
                if dot:
                    acc += coef[col] * v
                col += 1
    return acc


@numba.njit(cache=True)
def _basis_rows(X, trend_code, out):  # pragma: no cover - compiled
    zero, one = np.zeros(X.shape[1]), np.ones(X.shape[1])  # (x - 0) / 1 == x exactly
    for i in range(X.shape[0]):
        basis_dot(X[i], zero, one, trend_code, zero[:0], out[i])


def polynomial_basis(X: np.ndarray, trend_code: int) -> np.ndarray:
    """Evaluate a named polynomial trend basis.

    Parameters
    ----------
    X : ndarray of shape (n, d)
        Points (the models use their scaled units).
    trend_code : int
        0 constant, 1 linear, 2 quadratic (column order in the module docstring).

    Returns
    -------
    B : ndarray of shape (n, p)
        ``B[i, j] = b_j(X[i])``.
    """
    X = np.ascontiguousarray(X, dtype=np.float64)
    out = np.empty((X.shape[0], n_basis(trend_code, X.shape[1])))
    _basis_rows(X, trend_code, out)
    return out


def mu_original(beta_s, trend_code, x_shift, x_scale, y_shift, y_scale):
    """Trend coefficients in original units from scaled-unit ones (``trend_code < 0``: callable).

    ``beta_s`` (n_out, p) with ``y_shift``, ``y_scale`` (n_out,): output ``j``'s trend is
    ``y_shift_j + y_scale_j * b((z - x_shift) / x_scale)^T beta_s[j]``; the result ``mu``
    (n_out, p) satisfies ``trend_j(z) = b(z)^T mu[j]`` with ``z`` in original units.
    """
    if trend_code < 0:
        return y_scale[:, None] * beta_s
    c, s = x_shift, x_scale
    d = c.size
    mu = np.zeros_like(beta_s)
    mu[:, 0] = beta_s[:, 0]
    if trend_code >= 1:
        mu[:, 1 : 1 + d] = beta_s[:, 1 : 1 + d] / s
        mu[:, 0] -= beta_s[:, 1 : 1 + d] @ (c / s)
    if trend_code == 2:
        col = 1 + d
        for a in range(d):
            for b in range(a, d):
                q = beta_s[:, col] / (s[a] * s[b])
                mu[:, col] = q
                mu[:, 1 + a] -= q * c[b]
                mu[:, 1 + b] -= q * c[a]
                mu[:, 0] += q * (c[a] * c[b])
                col += 1
    mu *= y_scale[:, None]
    mu[:, 0] += y_shift
    return mu
