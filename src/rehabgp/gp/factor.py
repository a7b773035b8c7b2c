"""Dense factorisations of the universal-kriging model (paper eqs. 9-12) at fixed hyperparameters.

Everything here works in the model's scaled units and trusts its arguments. One Cholesky
factorisation per likelihood evaluation gives the value and the gradient together
(:func:`concentrated`); :func:`gls` is the closed-form trend/variance step of a factorisation;
:class:`Stream` keeps the factors of a model in growable buffers and appends one sample in one
triangular solve; :func:`chol_drop_leading` removes the oldest samples from a factor.
"""

from __future__ import annotations

import contextlib
import math

import numba
import numpy as np
from scipy import linalg
from scipy.linalg import lapack
from threadpoolctl import ThreadpoolController

from .kernels import corr_sym, grad_log_omega, wsqdist

__all__ = ["BLAS_THREADS", "Factor", "Stream", "backward_solve", "chol_drop_leading",
           "concentrated", "factorize", "forward_solve", "gls"]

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


# ---------------------------------------------------------------------------- streaming
@numba.njit(cache=True, fastmath=True)
def forward_solve(L, n, x):  # pragma: no cover - compiled
    """``x[:n] <- L[:n, :n]^-1 x[:n]`` in place, ``L`` a row-major buffer with a lower factor.

    Works on the live ``n x n`` block of a larger buffer without copying it (row ``i`` of the
    block is contiguous); fastmath lets the dot products vectorise (reassociation only).
    """
    for i in range(n):
        s = 0.0
        for k in range(i):
            s += L[i, k] * x[k]
        x[i] = (x[i] - s) / L[i, i]


@numba.njit(cache=True, fastmath=True)
def backward_solve(L, n, x):  # pragma: no cover - compiled
    """``x[:n] <- L[:n, :n]^-T x[:n]`` in place (row-oriented: one contiguous axpy per row)."""
    for i in range(n - 1, -1, -1):
        xi = x[i] / L[i, i]
        x[i] = xi
        for k in range(i):
            x[k] -= xi * L[i, k]


@numba.njit(cache=True)
def _new_row(L, Xs, n, omega, lam):  # pragma: no cover - compiled
    """Row ``n`` of the factor with sample ``Xs[n]`` appended, written to ``L[n, :n]``.

    ``l = L^-1 r`` with ``r`` the sample's correlations to the first ``n`` samples (one forward
    solve, O(n^2)); returns the squared pivot ``1 + lam - l^T l``. The live block is untouched.
    """
    row = L[n]
    z = Xs[n]
    for i in range(n):
        row[i] = math.exp(-wsqdist(Xs[i], z, omega))
    forward_solve(L, n, row)
    s = 0.0
    for i in range(n):
        s += row[i] * row[i]
    return 1.0 + lam - s


@numba.njit(cache=True)
def _commit_row(L, Q, w, R, c, rho, beta, B, ys, n, d2):  # pragma: no cover - compiled
    """Finish appending sample ``n`` whose factor row ``L[n, :n]`` and pivot ``d2`` are known.

    New rows of ``Q = L^-1 B`` and ``w = L^-1 y`` in O(n p); the triangular ``R`` with
    ``R^T R = Q^T Q`` and ``c = R^-T Q^T w`` by ``p`` Givens rotations (the QR factorisation of
    ``Q`` updated by one row, as stable as a fresh QR); ``beta = R^-1 c``; the whitened residual
    ``rho = w - Q beta`` (O(n p)). Returns ``sigma2 = rho^T rho / (n + 1)``.
    """
    p = Q.shape[1]
    dn = math.sqrt(d2)
    L[n, n] = dn
    q = np.empty(p)
    for a in range(p):
        q[a] = B[n, a]
    wn = ys[n]
    for i in range(n):
        li = L[n, i]
        wn -= li * w[i]
        for a in range(p):
            q[a] -= li * Q[i, a]
    wn /= dn
    w[n] = wn
    for a in range(p):
        q[a] /= dn
        Q[n, a] = q[a]
    for a in range(p):  # rotate the new row [q, wn] into [R, c]
        r = math.hypot(R[a, a], q[a])
        if r == 0.0:
            continue
        cs, sn = R[a, a] / r, q[a] / r
        for b in range(a, p):
            t = R[a, b]
            R[a, b] = cs * t + sn * q[b]
            q[b] = cs * q[b] - sn * t
        t = c[a]
        c[a] = cs * t + sn * wn
        wn = cs * wn - sn * t
    for a in range(p - 1, -1, -1):
        s = c[a]
        for b in range(a + 1, p):
            s -= R[a, b] * beta[b]
        beta[a] = s / R[a, a]
    ss = 0.0
    for i in range(n + 1):
        s = w[i]
        for a in range(p):
            s -= Q[i, a] * beta[a]
        rho[i] = s
        ss += s * s
    return ss / (n + 1)


class Stream:
    """The factors of every output of an exact model in growable buffers (appends in O(n^2)).

    Per output ``j`` (``n`` live samples, capacity ``cap`` rows): ``L[j]`` (cap, cap) the lower
    Cholesky factor of ``K = R + lam I`` in its leading ``n x n`` block, ``Q[j] = L^-1 B`` and
    ``w[j] = L^-1 y`` (first ``n`` rows), the QR factor ``R[j]`` of ``Q`` (``G = R^T``) with
    ``c[j] = R^-T Q^T w``, ``beta``, ``rho = w - Q beta``, ``sigma2``, ``logdet``; the data
    (original and scaled inputs, trend basis, original and scaled outputs) in buffers of the same
    capacity. ``alpha = L^-T rho`` is computed lazily (:meth:`alpha`): appending a sample costs
    one forward solve per output, and the backward solve runs only when a prediction needs it.
    Growth doubles the capacity (amortised O(n^2) per sample, bounded by ``max_cap``).
    """

    __slots__ = ("B", "L", "Q", "R", "X", "Xs", "Y", "Ys", "_alpha", "_alpha_n", "beta", "c",
                 "logdet", "max_cap", "n", "rho", "sigma2", "w")

    def __init__(self, facs, X, Xs, B, Y, Ys, max_cap):
        n, m, p = X.shape[0], len(facs), B.shape[1]
        self.n, self.max_cap = n, max_cap
        self.L = np.zeros((m, n, n))
        self.Q, self.w, self.rho = np.empty((m, n, p)), np.empty((m, n)), np.empty((m, n))
        self.X, self.Xs, self.B, self.Y, self.Ys = X.copy(), Xs.copy(), B.copy(), Y.copy(), \
            Ys.copy()
        self.R = np.stack([f.G.T for f in facs])
        self.beta = np.stack([f.beta for f in facs])
        self.c = np.einsum("jab,jb->ja", self.R, self.beta)
        self.sigma2 = np.array([f.sigma2 for f in facs])
        self.logdet = np.array([f.logdet for f in facs])
        for j, f in enumerate(facs):
            self.L[j] = f.L
            self.Q[j], self.rho[j] = f.Ft, f.rho
            self.w[j] = f.rho + f.Ft @ f.beta
        self._alpha = np.stack([f.alpha for f in facs])
        self._alpha_n = n

    @property
    def cap(self) -> int:
        """Rows the buffers hold."""
        return self.L.shape[1]

    def reserve(self, n: int) -> None:
        """Make room for ``n`` samples (capacity doubling, at most ``max(n, max_cap)``)."""
        cap = self.cap
        if n <= cap:
            return
        new = max(n, min(2 * cap, self.max_cap))
        k = self.n
        L = np.zeros((self.L.shape[0], new, new))
        L[:, :k, :k] = self.L[:, :k, :k]
        self.L = L

        def grow(a, axis):
            shape = list(a.shape)
            shape[axis] = new
            out = np.empty(shape, dtype=a.dtype)
            index = (slice(None),) * axis + (slice(0, k),)
            out[index] = a[index]
            return out

        self.Q, self.w, self.rho, self._alpha = (grow(a, 1) for a in (self.Q, self.w, self.rho,
                                                                      self._alpha))
        self.X, self.Xs, self.B, self.Y, self.Ys = (grow(a, 0) for a in (self.X, self.Xs,
                                                                         self.B, self.Y, self.Ys))

    def append(self, X, Xs, B, Y, Ys, omega, lam) -> None:
        """Append samples one by one at fixed ``omega`` (m, d) and ``lam`` (m,), O(k n^2).

        Raises ``numpy.linalg.LinAlgError`` when a pivot is not positive beyond round-off (a
        sample duplicates earlier ones at this nugget); the state is then rolled back to before
        the call.
        """
        self.reserve(self.n + X.shape[0])
        n0, saved = self.n, [a.copy() for a in (self.R, self.c, self.beta, self.sigma2,
                                                 self.logdet)]
        eps = np.finfo(float).eps
        for i in range(X.shape[0]):
            n = self.n
            self.X[n], self.Xs[n], self.B[n], self.Y[n], self.Ys[n] = X[i], Xs[i], B[i], Y[i], \
                Ys[i]
            d2 = [_new_row(self.L[j], self.Xs, n, omega[j], lam[j]) for j in range(len(lam))]
            for j, v in enumerate(d2):
                if not (np.isfinite(v) and v > (n + 1) * eps * (1.0 + lam[j])):
                    self.L[:, n0 : n + 1, :] = 0.0
                    self.R, self.c, self.beta, self.sigma2, self.logdet = saved
                    self.n = n0
                    for jj in range(len(lam)):
                        self.rho[jj, :n0] = self.w[jj, :n0] - self.Q[jj, :n0] @ self.beta[jj]
                    raise np.linalg.LinAlgError(
                        f"appending sample {n} leaves a pivot of {v:.3g} for output {j} (not "
                        "positive definite)")
            for j, v in enumerate(d2):
                self.sigma2[j] = _commit_row(self.L[j], self.Q[j], self.w[j], self.R[j],
                                             self.c[j], self.rho[j], self.beta[j], self.B,
                                             self.Ys[:, j], n, v)
                self.logdet[j] += math.log(v)
            self.n = n + 1

    def alpha(self) -> np.ndarray:
        """``alpha = K^-1 (y - B beta) = L^-T rho`` of every output (m, n), computed when stale."""
        n = self.n
        if self._alpha_n != n:
            for j in range(self._alpha.shape[0]):
                a = self._alpha[j]
                a[:n] = self.rho[j, :n]
                backward_solve(self.L[j], n, a)
            self._alpha_n = n
        return self._alpha[:, :n]
