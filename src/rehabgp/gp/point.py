"""Compiled, allocation-free point prediction for control loops (paper eqs. 11-12).

One representation, :class:`PointModel`, serves the exact and the sparse model; both are written
as a kriging predictor on ``m`` centres (the training inputs, or the inducing points)::

    mean = y_shift + y_scale (b(zs)^T beta + k^T alpha),        k_i = k(zs, centers_i)
    var  = y_scale^2 sigma2 (1 - |v|^2 + c2 |w|^2 + |G^-1 u|^2 + noise),
    v = L1^-1 k,   w = L2^-1 v (sparse only),   u = Ft^T (w if sparse else v) - b(zs)

with ``zs = (z - x_shift) / x_scale``. Exact model: ``L1 = chol(R + lambda I)`` over the ``n``
training points, so one point costs O(n d) for the mean and O(n^2) for the std (the triangular
solve is inherent to eq. 12). Sparse model: ``L1 = chol(Kuu)``, ``L2 = chol(lambda I + A A^T)``,
``c2 = lambda``, O(m^2) per point.

:func:`point_mean` and :func:`point_mean_std` are ``numba.njit`` functions callable from other
compiled code; the caller owns the work buffer (:func:`point_workspace`), nothing is allocated.
"""

from __future__ import annotations

import math
from typing import NamedTuple

import numba
import numpy as np

from .kernels import wsqdist
from .trend import basis_row

__all__ = ["PointModel", "point_mean", "point_mean_std", "point_workspace",
           "predict_mean_point"]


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


def point_workspace(model: PointModel) -> np.ndarray:
    """Work buffer for :func:`point_mean` / :func:`point_mean_std` of ``model`` (d + m + p)."""
    return np.empty(model.centers.shape[1] + model.centers.shape[0] + model.beta.shape[1])


@numba.njit(cache=True)
def _mean_one(centers, omega, alpha, beta, trend_code, j, zs, kv, b):  # pragma: no cover
    """Scaled mean of output ``j`` at scaled ``zs``; ``kv`` gets ``k`` when it has length m."""
    keep = kv.shape[0] > 0
    acc = 0.0
    w = omega[j]
    for i in range(centers.shape[0]):
        v = math.exp(-wsqdist(centers[i], zs, w))
        if keep:
            kv[i] = v
        acc += alpha[j, i] * v
    basis_row(zs, trend_code, b)
    for a in range(b.shape[0]):
        acc += beta[j, a] * b[a]
    return acc


@numba.njit(cache=True, fastmath=True)
def _lower_solve_sq(T, j, x):  # pragma: no cover - compiled
    """Solve ``T[j] y = x`` in place (``T[j]`` lower triangular); return ``y^T y``.

    fastmath lets the inner dot product vectorise (reassociation only; round-off level).
    """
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
    zs, b = work[:d], work[d + m : d + m + p]
    _scale(z, model.x_shift, model.x_scale, zs)
    for j in range(model.omega.shape[0]):
        mean = _mean_one(model.centers, model.omega, model.alpha, model.beta, model.trend_code,
                         j, zs, work[d:d], b)
        out_mean[j] = model.y_shift[j] + model.y_scale[j] * mean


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
        mean = _mean_one(model.centers, model.omega, model.alpha, model.beta, model.trend_code,
                         j, zs, kv, u)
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


@numba.njit(cache=True)
def predict_mean_point(z, Xs, x_shift, x_scale, omega, alpha, beta, trend_code, y_shift, y_scale,
                       out):  # pragma: no cover - compiled
    """Compatibility wrapper: :func:`point_mean` on the ``compiled_arrays()`` tuple.

    Allocates its (d + p) work buffer on each call; new code should use :func:`point_mean` with a
    :func:`point_workspace` buffer.
    """
    d, p = Xs.shape[1], beta.shape[1]
    work = np.empty(d + p)
    zs, b = work[:d], work[d:]
    _scale(z, x_shift, x_scale, zs)
    for j in range(omega.shape[0]):
        out[j] = y_shift[j] + y_scale[j] * _mean_one(Xs, omega, alpha, beta, trend_code, j, zs,
                                                     work[:0], b)
