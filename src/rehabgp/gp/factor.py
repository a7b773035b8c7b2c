"""Dense factorisations of the universal-kriging model (paper eqs. 9-12) at fixed hyperparameters.

Everything here works in the model's scaled units and trusts its arguments. One Cholesky
factorisation per likelihood evaluation gives the value and the gradient together
(:func:`concentrated`); :func:`gls` is the closed-form trend/variance step shared by fitting and
streaming updates; :func:`chol_append` and :func:`chol_drop_leading` change the factor by rows.
"""

from __future__ import annotations

import contextlib
import math

import numba
import numpy as np
from scipy import linalg
from scipy.linalg import lapack
from threadpoolctl import ThreadpoolController

from .kernels import corr_cross, corr_sym, grad_log_omega

__all__ = ["BLAS_THREADS", "Factor", "chol_append", "chol_drop_leading", "concentrated",
           "factorize", "gls"]

LOG_2PI_1 = 1.0 + math.log(2.0 * math.pi)
#: jitter ladder tried (added to the diagonal of K) when the Cholesky factorisation fails
JITTERS = (0.0, *(10.0**k for k in range(-14, -1)))
#: BLAS threads used inside fit/predict/log_likelihood (None: leave the library default). On a
#: shared 2-core machine OpenBLAS's threads made a 1000-point Cholesky 50-100x slower than one
#: thread (measured), and a second thread gains at most ~1.7x when the cores are idle.
BLAS_THREADS: int | None = 1
_blas_controller = None


def _blas_threads():
    """Context manager limiting BLAS to ``BLAS_THREADS`` threads."""
    global _blas_controller
    if BLAS_THREADS is None:
        return contextlib.nullcontext()
    if _blas_controller is None:
        _blas_controller = ThreadpoolController()
    return _blas_controller.limit(limits=BLAS_THREADS, user_api="blas")


def _potrf_ok(c, info, n, diag) -> bool:
    """A factorisation counts as failed when LAPACK says so or a pivot is at round-off level."""
    if info != 0:
        return False
    dmin = float(np.min(np.diag(c)))
    return bool(np.isfinite(dmin) and dmin * dmin > n * np.finfo(float).eps * (1.0 + diag))


def cholesky_corr(X, omega, lam, buf):
    """Factorise ``R(X) + (lam + jitter) I`` in place in ``buf`` (n, n) C-ordered.

    Returns ``(c, jitter)``: ``c`` is the Fortran-ordered view ``buf.T`` whose lower triangle is
    the Cholesky factor (the other triangle is garbage), with the smallest jitter of the ladder
    that works. Raises ``numpy.linalg.LinAlgError`` when the whole ladder fails.
    """
    n = X.shape[0]
    for jitter in JITTERS:
        corr_sym(X, omega, lam + jitter, buf, False)
        c, info = lapack.dpotrf(buf.T, lower=1, clean=0, overwrite_a=1)
        if _potrf_ok(c, info, n, lam + jitter):
            return c, jitter
    raise np.linalg.LinAlgError(
        "Cholesky factorisation of the correlation matrix failed even with jitter "
        f"{JITTERS[-1]:g} added to the diagonal"
    )


def _tri(L, b, trans=0):
    return linalg.solve_triangular(L, b, lower=True, trans=trans, check_finite=False)


def gls(L, B, ys):
    """Closed-form generalised least squares at fixed hyperparameters (eq. 10).

    Parameters: ``L`` lower Cholesky factor of ``K``; ``B`` (n, p) trend basis; ``ys`` (n,).
    Returns ``(Ft, G, beta, rho, sigma2)`` with ``Ft = L^-1 B``, lower ``G`` such that
    ``G G^T = B^T K^-1 B``, the GLS coefficients, the whitened residual ``L^-1 (ys - B beta)`` and
    ``sigma2 = rho^T rho / n``.
    """
    Ft = _tri(L, B)
    yt = _tri(L, ys)
    Q, Rq = linalg.qr(Ft, mode="economic", check_finite=False)
    beta = linalg.solve_triangular(Rq, Q.T @ yt, check_finite=False)
    rho = yt - Ft @ beta
    return Ft, np.ascontiguousarray(Rq.T), beta, rho, float(rho @ rho) / ys.shape[0]


def loglik(sigma2, logdet, n) -> float:
    """Concentrated log-likelihood ``-n/2 (log sigma2 + 1 + log 2 pi) - 1/2 log|K|``."""
    if sigma2 <= 0.0:
        return math.inf
    return -0.5 * n * (math.log(sigma2) + LOG_2PI_1) - 0.5 * logdet


def concentrated(X, B, ys, omega, lam, buf, gradient=True):
    """Concentrated log-likelihood and its gradient from ONE Cholesky factorisation.

    ``buf`` (n, n) is a reused work buffer. The gradient is w.r.t.
    ``[log omega_1 .. log omega_d, log lambda]``; ``K^-1`` comes from LAPACK ``potri`` on the
    factor in place (no second factorisation, no explicit solve against the identity).
    Returns ``(value, gradient_or_None)``.
    """
    n = X.shape[0]
    c, _ = cholesky_corr(X, omega, lam, buf)
    logdet = 2.0 * float(np.sum(np.log(np.diag(c))))
    _, _, _, rho, sigma2 = gls(c, B, ys)
    value = loglik(sigma2, logdet, n)
    if not gradient or not np.isfinite(value):
        return value, None
    alpha = _tri(c, rho, trans=1)
    kinv, info = lapack.dpotri(c, lower=1, overwrite_c=1)
    if info != 0:  # pragma: no cover - c is a valid factor here
        raise np.linalg.LinAlgError(f"dpotri failed with info={info}")
    g = np.empty(X.shape[1] + 1)
    inv_s2 = 1.0 / sigma2
    grad_log_omega(X, omega, buf, alpha, inv_s2, g[:-1])
    g[-1] = 0.5 * lam * (float(alpha @ alpha) * inv_s2 - float(np.trace(kinv)))
    return value, g


class Factor:
    """Everything prediction needs for one output at fixed ``(omega, lambda)`` (scaled units).

    ``L`` lower Cholesky factor of ``K = R + lam I`` (C order, upper triangle zero); ``lam`` is the
    diagonal actually used (including ``jitter``); the rest as returned by :func:`gls`, plus
    ``alpha = K^-1 (ys - B beta)``, ``logdet`` and the log-likelihood ``ll``.
    """

    __slots__ = ("Ft", "G", "L", "alpha", "beta", "jitter", "lam", "ll", "logdet", "rho",
                 "sigma2")

    def __init__(self, L, B, ys, lam, jitter):
        self.L, self.lam, self.jitter = L, lam, jitter
        self.logdet = 2.0 * float(np.sum(np.log(np.diag(L))))
        self.Ft, self.G, self.beta, self.rho, self.sigma2 = gls(L, B, ys)
        self.alpha = _tri(L, self.rho, trans=1)
        self.ll = loglik(self.sigma2, self.logdet, ys.shape[0])


def factorize(X, B, ys, omega, lam) -> Factor:
    """:class:`Factor` of one output; jitter is added as in :func:`cholesky_corr`."""
    n = X.shape[0]
    buf = np.empty((n, n))
    c, jitter = cholesky_corr(X, omega, lam, buf)
    L = np.tril(c)  # C-ordered copy with a clean upper triangle
    return Factor(L, B, ys, lam + jitter, jitter)


def chol_append(L, X_old, X_new, omega, lam):
    """Factor of ``K`` with the samples ``X_new`` appended: O(n^2 k) instead of O(n^3).

    ``L21^T = L^-1 K12`` and ``L22 = chol(K22 - L21 L21^T)`` (the Schur complement). Raises
    ``numpy.linalg.LinAlgError`` if the Schur complement is not positive definite.
    """
    n, k = X_old.shape[0], X_new.shape[0]
    K12 = np.empty((n, k))
    corr_cross(X_old, X_new, omega, K12)
    K22 = np.empty((k, k))
    corr_sym(X_new, omega, lam, K22, True)
    L21 = _tri(L, K12).T
    S = K22 - L21 @ L21.T
    c, info = lapack.dpotrf(S, lower=1, clean=1)
    if not _potrf_ok(c, info, n + k, lam):
        raise np.linalg.LinAlgError("the Schur complement of the appended samples is not "
                                    "positive definite")
    out = np.zeros((n + k, n + k))
    out[:n, :n] = L
    out[n:, :n] = L21
    out[n:, n:] = c
    return out


@numba.njit(cache=True)
def _chol_update(L, x):  # pragma: no cover - compiled
    """Rank-one update ``L L^T + x x^T`` of a lower factor, in place (``x`` overwritten)."""
    n = x.shape[0]
    for k in range(n):
        r = math.hypot(L[k, k], x[k])
        c = r / L[k, k]
        s = x[k] / L[k, k]
        L[k, k] = r
        for i in range(k + 1, n):
            L[i, k] = (L[i, k] + s * x[i]) / c
            x[i] = c * x[i] - s * L[i, k]


def chol_drop_leading(L, k):
    """Factor of ``K`` without its first ``k`` samples: O(k n^2), no refactorisation.

    With ``L = [[L11, 0], [L21, L22]]`` the kept block is ``K22 = L22 L22^T + L21 L21^T``: ``k``
    rank-one updates of ``L22`` (stable, unlike a downdate).
    """
    L22 = np.ascontiguousarray(L[k:, k:])
    L21 = L[k:, :k]
    for r in range(k):
        _chol_update(L22, np.ascontiguousarray(L21[:, r]))
    return L22
