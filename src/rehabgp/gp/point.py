"""Compiled, allocation-free point prediction for control loops (paper eqs. 11-12).

One representation, :class:`PointModel`, serves the exact and the sparse model; both are written
as a kriging predictor on ``m`` centres (the training inputs, or the inducing points)::

    mean = y_shift + y_scale (b(zs)^T beta + k^T alpha),        k_i = k(zs, centers_i)
    var  = y_scale^2 sigma2 (1 - |v|^2 + c2 |w|^2 + |G^-1 u|^2 + noise),
    v = L1^-1 k,   w = L2^-1 v (sparse only),   u = Ft^T (w if sparse else v) - b(zs)

with ``zs = (z - x_shift) / x_scale``. The correlations are computed from the transposed
centres (``centers_t``, (d, m)) so that every loop over the centres, the exponential included
(:func:`~rehabgp.gp.kernels.exp_neg`), vectorises. Exact model: ``L1 = chol(R + lambda I)``
over the ``n`` training points, so one point costs O(n d) for the mean and O(n^2) for the std
(the triangular solve is inherent to eq. 12). Sparse model: ``L1 = chol(Kuu)``,
``L2 = chol(lambda I + A A^T)``, ``c2 = lambda``, O(m^2) per point.

:func:`point_mean` and :func:`point_mean_std` are ``numba.njit`` functions callable from other
compiled code; the caller owns the work buffer (:func:`point_workspace`), nothing is allocated.
"""

from __future__ import annotations

import math
from typing import NamedTuple

import numba
import numpy as np

from .kernels import exp_neg, wsqdist_t
from .trend import basis_dot

__all__ = ["PointModel", "point_mean", "point_mean_std", "point_workspace"]


class PointModel(NamedTuple):
    """Arrays of a fitted model for the compiled point predictors (all float64, C order).

    ``n_out`` outputs, ``m`` centres, ``d`` inputs, ``p`` trend functions; ``m2`` is ``m`` for the
    sparse model and 0 for the exact one.
    """

    centers: np.ndarray  #: (m, d) centres in scaled input units
    x_shift: np.ndarray  #: (d,) input shift
    x_scale: np.ndarray  #: (d,) input scale
    omega: np.ndarray  #: (n_out, d) Omega diagonal in scaled units
    alpha: np.ndarray  #: (n_out, m) weights of k in the mean
    beta: np.ndarray  #: (n_out, p) trend coefficients in scaled units
    trend_code: int  #: 0 constant, 1 linear, 2 quadratic
    y_shift: np.ndarray  #: (n_out,) output shift
    y_scale: np.ndarray  #: (n_out,) output scale
    L1: np.ndarray  #: (n_out, m, m) first lower triangular factor
    L2: np.ndarray  #: (n_out, m2, m2) second lower triangular factor (sparse)
    c2: np.ndarray  #: (n_out,) weight of |w|^2 (sparse: lambda; exact: 0)
    Ft: np.ndarray  #: (n_out, m, p) trend matrix applied to the last solved vector
    G: np.ndarray  #: (n_out, p, p) lower factor of the trend-coefficient precision
    sigma2: np.ndarray  #: (n_out,) process variance in scaled output units
    noise: np.ndarray  #: (n_out,) variance added to the latent one, relative to sigma2
    centers_t: np.ndarray  #: (d, m) the centres transposed: the loop over them is contiguous


def point_workspace(model: PointModel) -> np.ndarray:
    """Work buffer for :func:`point_mean` / :func:`point_mean_std` of ``model`` (d + m + p)."""
    return np.empty(model.centers.shape[1] + model.centers.shape[0] + model.beta.shape[1])


@numba.njit(cache=True, fastmath={"reassoc", "contract"})
def _exp_dot(alpha, kv):  # pragma: no cover - compiled
    """``kv <- exp(-kv)`` (the correlations) and return ``alpha^T kv``, in one vectorised pass.

    Reassociation lets the sum vectorise; :func:`~rehabgp.gp.kernels.exp_neg` is compiled on
    its own with ``contract`` only, so its range reduction is not reassociated (tested).
    """
    s = 0.0
    for i in range(kv.shape[0]):
        e = exp_neg(-kv[i])
        kv[i] = e
        s += alpha[i] * e
    return s


@numba.njit(cache=True, inline="always")
def _mean_one(model, j, z, zs, kv, b):  # pragma: no cover - compiled
    """Scaled mean of output ``j`` at ``z`` (scaled: ``zs``); leaves ``k`` in ``kv`` and
    ``b(zs)`` in ``b``. Inlined, with the arrays it reads as arguments of :func:`_mean_arrays`:
    a call per output taking the 17-array model cost 0.2-0.3 us of the 2.5 us mean at
    n = 1000 (measured)."""
    return _mean_arrays(model.centers_t, model.omega[j], model.alpha[j], model.beta[j],
                        model.trend_code, model.x_shift, model.x_scale, z, zs, kv, b)


@numba.njit(cache=True, inline="always")
def _mean_arrays(centers_t, omega, alpha, beta, trend_code, x_shift, x_scale, z, zs, kv,
                 b):  # pragma: no cover - compiled
    wsqdist_t(centers_t, omega, zs, kv)
    return _exp_dot(alpha, kv) + basis_dot(z, x_shift, x_scale, trend_code, beta, b)


@numba.njit(cache=True, fastmath=True)
def _lower_solve_sq(T, j, x):  # pragma: no cover - compiled
    """Solve ``T[j] y = x`` in place (``T[j]`` lower triangular); return ``y^T y``.

    Four rows at a time: their dot products with the solved part share one pass over it
    (four independent reductions instead of one chain per row), then the 4x4 diagonal block
    is substituted. fastmath lets the inner loop vectorise (reassociation only; round-off
    level). Measured 15-20 % faster than row by row at m = 100.
    """
    n = x.shape[0]
    acc = 0.0
    i = 0
    while i + 3 < n:
        s0, s1, s2, s3 = x[i], x[i + 1], x[i + 2], x[i + 3]
        for k in range(i):
            xk = x[k]
            s0 -= T[j, i, k] * xk
            s1 -= T[j, i + 1, k] * xk
            s2 -= T[j, i + 2, k] * xk
            s3 -= T[j, i + 3, k] * xk
        a = s0 / T[j, i, i]
        b = (s1 - T[j, i + 1, i] * a) / T[j, i + 1, i + 1]
        c = (s2 - T[j, i + 2, i] * a - T[j, i + 2, i + 1] * b) / T[j, i + 2, i + 2]
        d = (s3 - T[j, i + 3, i] * a - T[j, i + 3, i + 1] * b
             - T[j, i + 3, i + 2] * c) / T[j, i + 3, i + 3]
        x[i], x[i + 1], x[i + 2], x[i + 3] = a, b, c, d
        acc += a * a + b * b + c * c + d * d
        i += 4
    while i < n:
        s = x[i]
        for k in range(i):
            s -= T[j, i, k] * x[k]
        s /= T[j, i, i]
        x[i] = s
        acc += s * s
        i += 1
    return acc


@numba.njit(cache=True)
def _scale(z, x_shift, x_scale, zs):  # pragma: no cover - compiled
    for k in range(zs.shape[0]):
        zs[k] = (z[k] - x_shift[k]) / x_scale[k]


@numba.njit(cache=True)
def point_mean(model, z, work, out_mean):  # pragma: no cover - compiled
    """Predictive mean (eq. 11) of every output at one point, allocation-free.

    Parameters
    ----------
    model : PointModel
    z : ndarray of shape (d,)
        Query point in original input units.
    work : ndarray of shape (d + m + p,)
        Work buffer (:func:`point_workspace`), overwritten.
    out_mean : ndarray of shape (n_out,)
        Overwritten with the mean in original output units.
    """
    m, d = model.centers.shape
    p = model.beta.shape[1]
    zs, kv, b = work[:d], work[d : d + m], work[d + m : d + m + p]
    _scale(z, model.x_shift, model.x_scale, zs)
    for j in range(model.omega.shape[0]):
        out_mean[j] = model.y_shift[j] + model.y_scale[j] * _mean_one(model, j, z, zs, kv, b)


@numba.njit(cache=True)
def point_mean_std(model, z, work, out_mean, out_std):  # pragma: no cover - compiled
    """Predictive mean (eq. 11) and standard deviation (eq. 12) at one point, allocation-free.

    Arguments as :func:`point_mean`, plus ``out_std`` (n_out,), overwritten with the std in
    original output units (latent, or with the noise the model was built with, see
    ``point_model(include_noise=...)``). Exact model: O(n^2) per output; sparse: O(m^2).
    """
    m, d = model.centers.shape
    p = model.beta.shape[1]
    zs, kv, u = work[:d], work[d : d + m], work[d + m : d + m + p]
    _scale(z, model.x_shift, model.x_scale, zs)
    sparse = model.L2.shape[1] > 0
    for j in range(model.omega.shape[0]):
        mean = _mean_one(model, j, z, zs, kv, u)
        out_mean[j] = model.y_shift[j] + model.y_scale[j] * mean
        var = 1.0 + model.noise[j] - _lower_solve_sq(model.L1, j, kv)
        if sparse:
            var += model.c2[j] * _lower_solve_sq(model.L2, j, kv)
        # u = Ft^T v - b(zs), b(zs) already in u from the mean
        for a in range(p):
            u[a] = -u[a]
        for i in range(m):
            vi = kv[i]
            for a in range(p):
                u[a] += model.Ft[j, i, a] * vi
        var += _lower_solve_sq(model.G, j, u)
        out_std[j] = model.y_scale[j] * math.sqrt(max(var, 0.0) * model.sigma2[j])


def __getattr__(name):
    # the deprecated wrapper of 0.2 lives in rehabgp.gp.fast until 0.8.0 (fast imports point)
    if name == "predict_mean_point":
        from .fast import predict_mean_point

        return predict_mean_point
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
