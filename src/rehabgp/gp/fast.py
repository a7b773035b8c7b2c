"""Allocation-free single-point kriging predictors for compiled control loops.

The two functions here are ``numba.njit`` compiled and can be called from other compiled code
(e.g. the simulator's integration loop). They take the arrays returned by
:meth:`rehabgp.gp.UniversalKriging.compiled_arrays` (and, for the standard deviation,
:meth:`~rehabgp.gp.UniversalKriging.compiled_std_arrays`) and write into preallocated outputs;
nothing is allocated inside.

Units: ``z`` is in the ORIGINAL input units; the arrays describe the model in its internal scaled
units ``zs = (z - x_shift) / x_scale`` and ``ys = (y - y_shift) / y_scale``; the outputs are in the
ORIGINAL output units.
"""

from __future__ import annotations

import math

import numba
import numpy as np

from .._validation import as_array

__all__ = ["FastPredictor", "predict_mean_point", "predict_point"]


@numba.njit(cache=True)
def _scaled_coord(z, x_shift, x_scale, omega, j, k, d):
    """(scaled coordinate k, its weight omega[j, k], column to read); weight 0 if k >= d."""
    if k < d:
        return (z[k] - x_shift[k]) / x_scale[k], omega[j, k], k
    return 0.0, 0.0, d - 1


@numba.njit(cache=True)
def _point_mean(z, Xs, x_shift, x_scale, omega, alpha, beta, trend_code, j, r):
    """Scaled-unit mean of output ``j`` at raw point ``z``; fills ``r`` (n,) if it has length n."""
    n, d = Xs.shape
    keep = r.shape[0] == n
    acc = 0.0
    if d <= 4:
        # fast path: the scaled query held in scalars (no per-sample divisions, no buffer);
        # missing dimensions get weight 0 and re-read column d - 1
        z0, w0, c0 = _scaled_coord(z, x_shift, x_scale, omega, j, 0, d)
        z1, w1, c1 = _scaled_coord(z, x_shift, x_scale, omega, j, 1, d)
        z2, w2, c2 = _scaled_coord(z, x_shift, x_scale, omega, j, 2, d)
        z3, w3, c3 = _scaled_coord(z, x_shift, x_scale, omega, j, 3, d)
        for i in range(n):
            t0 = z0 - Xs[i, c0]
            t1 = z1 - Xs[i, c1]
            t2 = z2 - Xs[i, c2]
            t3 = z3 - Xs[i, c3]
            v = math.exp(-(w0 * t0 * t0 + w1 * t1 * t1 + w2 * t2 * t2 + w3 * t3 * t3))
            if keep:
                r[i] = v
            acc += alpha[j, i] * v
    else:
        for i in range(n):
            s = 0.0
            for k in range(d):
                t = (z[k] - x_shift[k]) / x_scale[k] - Xs[i, k]
                s += omega[j, k] * t * t
            v = math.exp(-s)
            if keep:
                r[i] = v
            acc += alpha[j, i] * v
    # trend b(zs)^T beta, column order as rehabgp.gp._core.polynomial_basis
    acc += beta[j, 0]
    if trend_code >= 1:
        for k in range(d):
            acc += beta[j, 1 + k] * ((z[k] - x_shift[k]) / x_scale[k])
    if trend_code == 2:
        col = 1 + d
        for a in range(d):
            za = (z[a] - x_shift[a]) / x_scale[a]
            for b in range(a, d):
                acc += beta[j, col] * za * ((z[b] - x_shift[b]) / x_scale[b])
                col += 1
    return acc


@numba.njit(cache=True)
def _lower_solve_sq(T, j, x):
    """Solve ``T[j] y = x`` in place (``T[j]`` lower triangular); return ``y^T y``."""
    acc = 0.0
    for i in range(x.shape[0]):
        s = x[i]
        for k in range(i):
            s -= T[j, i, k] * x[k]
        s /= T[j, i, i]
        x[i] = s
        acc += s * s
    return acc


@numba.njit(cache=True)
def predict_mean_point(z, Xs, x_shift, x_scale, omega, alpha, beta, trend_code, y_shift, y_scale,
                       out):
    """Predictive mean (eq. 11) of every output at one point, allocation-free.

    Parameters
    ----------
    z : ndarray of shape (d,)
        Query point in original input units.
    Xs : ndarray of shape (n, d)
        Training inputs in scaled units ``(X - x_shift) / x_scale``.
    x_shift, x_scale : ndarray of shape (d,)
        Input scaling.
    omega : ndarray of shape (m, d)
        Correlation parameters (Omega diagonal) of each output, in scaled units.
    alpha : ndarray of shape (m, n)
        ``K^-1 (y_scaled - B mu)`` per output.
    beta : ndarray of shape (m, p)
        Trend coefficients per output in scaled units.
    trend_code : int
        0 constant, 1 linear ``[1, x_1..x_d]``, 2 quadratic ``[1, x_i, x_i x_j (i <= j)]``.
    y_shift, y_scale : ndarray of shape (m,)
        Output scaling.
    out : ndarray of shape (m,)
        Overwritten with the mean of each output in original units.
    """
    m = omega.shape[0]
    nowork = out[:0]  # zero-length view: no correlation vector kept, no allocation
    for j in range(m):
        mean = _point_mean(z, Xs, x_shift, x_scale, omega, alpha, beta, trend_code, j, nowork)
        out[j] = y_shift[j] + y_scale[j] * mean


@numba.njit(cache=True)
def predict_point(z, Xs, x_shift, x_scale, omega, alpha, beta, trend_code, y_shift, y_scale,
                  chol, ft, gchol, sigma2, nugget, include_noise, r_work, u_work, mean_out,
                  std_out):
    """Predictive mean (eq. 11) and standard deviation (eq. 12) at one point, allocation-free.

    The first ten arguments are those of :func:`predict_mean_point` (without ``out``). Cost is
    O(m n^2) for the triangular solve, against O(m n d) for the mean alone.

    Parameters
    ----------
    chol : ndarray of shape (m, n, n)
        Lower Cholesky factor ``L`` of ``K = R + lambda I`` per output (upper triangle ignored).
    ft : ndarray of shape (m, n, p)
        ``L^-1 B`` per output.
    gchol : ndarray of shape (m, p, p)
        Lower-triangular ``G`` with ``G G^T = B^T K^-1 B`` per output.
    sigma2 : ndarray of shape (m,)
        Process variance per output in SCALED output units.
    nugget : ndarray of shape (m,)
        Nugget ``lambda`` per output (relative to ``sigma2``).
    include_noise : bool
        Add the observation-noise variance ``sigma2 * lambda``.
    r_work : ndarray of shape (n,)
        Work buffer (overwritten).
    u_work : ndarray of shape (p,)
        Work buffer (overwritten).
    mean_out, std_out : ndarray of shape (m,)
        Overwritten with the mean and standard deviation in original output units.
    """
    m = omega.shape[0]
    n, d = Xs.shape
    p = beta.shape[1]
    for j in range(m):
        mean = _point_mean(z, Xs, x_shift, x_scale, omega, alpha, beta, trend_code, j, r_work)
        mean_out[j] = y_shift[j] + y_scale[j] * mean
        # v = L^-1 r, in place; vv = r^T K^-1 r
        vv = _lower_solve_sq(chol, j, r_work)
        # u = Ft^T v - b(zs), then w = G^-1 u in place; ww = u^T (B^T K^-1 B)^-1 u
        for a in range(p):
            u_work[a] = 0.0
        for i in range(n):
            vi = r_work[i]
            for a in range(p):
                u_work[a] += ft[j, i, a] * vi
        u_work[0] -= 1.0
        if trend_code >= 1:
            for k in range(d):
                u_work[1 + k] -= (z[k] - x_shift[k]) / x_scale[k]
        if trend_code == 2:
            col = 1 + d
            for a in range(d):
                za = (z[a] - x_shift[a]) / x_scale[a]
                for b in range(a, d):
                    u_work[col] -= za * ((z[b] - x_shift[b]) / x_scale[b])
                    col += 1
        ww = _lower_solve_sq(gchol, j, u_work)
        var = 1.0 - vv + ww
        if include_noise:
            var += nugget[j]
        var = max(var, 0.0) * sigma2[j]
        std_out[j] = y_scale[j] * math.sqrt(var)


class FastPredictor:
    """Python wrapper around the compiled single-point predictors of a fitted model.

    Built by :meth:`rehabgp.gp.UniversalKriging.fast_predictor`; holds the model's compiled
    arrays and preallocated buffers (so it is not thread-safe: use one per thread).

    Attributes
    ----------
    arrays : tuple
        :meth:`~rehabgp.gp.UniversalKriging.compiled_arrays` of the model.
    std_arrays : tuple
        :meth:`~rehabgp.gp.UniversalKriging.compiled_std_arrays` of the model.
    n_features : int
        Input dimension ``d``.
    n_outputs : int
        Number of outputs ``m``.
    """

    def __init__(self, arrays: tuple, std_arrays: tuple, single_output: bool) -> None:
        self.arrays = arrays
        self.std_arrays = std_arrays
        Xs, beta = arrays[0], arrays[5]
        self.n_features = Xs.shape[1]
        self.n_outputs = beta.shape[0]
        self._single = single_output
        self._mean = np.empty(self.n_outputs)
        self._std = np.empty(self.n_outputs)
        self._r = np.empty(Xs.shape[0])
        self._u = np.empty(beta.shape[1])

    def __call__(self, z, return_std: bool = False, include_noise: bool = False):
        """Predict at one point.

        Parameters
        ----------
        z : array-like of shape (d,)
            Query point in original input units.
        return_std : bool, default False
            Also return the predictive standard deviation (latent, eq. 12).
        include_noise : bool, default False
            With ``return_std``, include the observation noise ``sigma2 * lambda``.

        Returns
        -------
        mean : float or ndarray of shape (m,)
            Float for a single-output model (fitted with 1-D ``Y``), else a new (m,) array.
        std : float or ndarray of shape (m,)
            Only with ``return_std``; same form as ``mean``.
        """
        z = as_array("z", z, shape=(self.n_features,))
        if return_std:
            predict_point(z, *self.arrays, *self.std_arrays, bool(include_noise), self._r,
                          self._u, self._mean, self._std)
            if self._single:
                return float(self._mean[0]), float(self._std[0])
            return self._mean.copy(), self._std.copy()
        predict_mean_point(z, *self.arrays, self._mean)
        return float(self._mean[0]) if self._single else self._mean.copy()
