"""Shared data and the independent dense reference of eqs. 11-12 for the GP tests.

Imported by name (``from gp_helpers import ...``): pytest puts this folder on ``sys.path``.
"""

from __future__ import annotations

import numpy as np


def branin(X):
    x1, x2 = X[:, 0], X[:, 1]
    a, b, c, r, s, t = 1.0, 5.1 / (4 * np.pi**2), 5 / np.pi, 6.0, 10.0, 1 / (8 * np.pi)
    return a * (x2 - b * x1**2 + c * x1 - r) ** 2 + s * (1 - t) * np.cos(x1) + s


def sine1d(X):
    return np.sin(3.0 * X[:, 0]) + 0.3 * X[:, 0]


def smooth3d(X):
    return np.sin(2.0 * X[:, 0]) + 0.5 * X[:, 1] ** 2 + np.cos(1.5 * X[:, 2]) * X[:, 0]


def design(fun, n, lo, hi, seed, noise=0.0):
    """Uniform random design and targets; ``noise`` is the noise std as a fraction of range."""
    rng = np.random.default_rng(seed)
    lo, hi = np.asarray(lo, float), np.asarray(hi, float)
    X = lo + (hi - lo) * rng.random((n, lo.size))
    y = fun(X)
    if noise:
        y = y + noise * np.ptp(y) * rng.standard_normal(n)
    return X, y


def basis_original(X, trend):
    """Polynomial basis on original inputs, column order [1, x_i, x_i x_j (i <= j)]."""
    n, d = X.shape
    cols = [np.ones(n)]
    if trend in ("linear", "quadratic"):
        cols += [X[:, i] for i in range(d)]
    if trend == "quadratic":
        cols += [X[:, i] * X[:, j] for i in range(d) for j in range(i, d)]
    return np.column_stack(cols)


def dense_reference(X, y, Xt, omega, lam, trend):
    """Straight-from-the-formulas universal kriging (SPEC section 5), dense inverses.

    Returns mu_hat, sigma2_hat, concentrated log-likelihood (with constant), mean, cov.
    """

    def k(A, C):
        return np.exp(-(((A[:, None, :] - C[None, :, :]) ** 2) * omega).sum(-1))

    n = X.shape[0]
    K = k(X, X) + lam * np.eye(n)
    Ki = np.linalg.inv(K)
    B = basis_original(X, trend)
    A = B.T @ Ki @ B
    mu = np.linalg.solve(A, B.T @ Ki @ y)
    e = y - B @ mu
    s2 = e @ Ki @ e / n
    ll = -0.5 * n * np.log(s2) - 0.5 * np.linalg.slogdet(K)[1] - 0.5 * n * (1 + np.log(2 * np.pi))
    r = k(X, Xt)
    bt = basis_original(Xt, trend)
    mean = bt @ mu + r.T @ np.linalg.solve(K, e)
    u = B.T @ Ki @ r - bt.T
    cov = s2 * (k(Xt, Xt) - r.T @ Ki @ r + u.T @ np.linalg.inv(A) @ u)
    return mu, s2, ll, mean, cov
