"""Dense factorisations of the universal-kriging model (paper eqs. 9-12) at fixed hyperparameters.

Everything here works in the model's scaled units and trusts its arguments. One Cholesky
factorisation per likelihood evaluation gives the value and the gradient together
(:func:`concentrated`); :func:`gls` is the closed-form trend/variance step of a factorisation;
:class:`Stream` keeps the factors of a model in growable buffers and appends one sample in one
triangular solve on a packed copy of the factor; :func:`chol_drop_leading` removes the oldest
samples from a factor.
"""

from __future__ import annotations

import contextlib
import math

import numba
import numpy as np
from scipy import linalg
from scipy.linalg import lapack
from threadpoolctl import ThreadpoolController

from .kernels import corr_sym, exp_neg, grad_log_omega, wsqdist_t
from .trend import basis_dot

__all__ = ["BLAS_THREADS", "Factor", "Stream", "backward_solve", "chol_drop_leading",
           "concentrated", "factorize", "forward_solve", "gls", "nonfinite", "packed_size"]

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
def packed_size(n: int) -> int:
    """Doubles of a packed lower triangle of order ``n`` (row ``i`` at offset ``i (i + 1) / 2``)."""
    return n * (n + 1) // 2


@numba.njit(cache=True)
def _pack(L, P):  # pragma: no cover - compiled
    """The rows of the lower triangle of ``L`` (n, n) one after another into ``P``."""
    o = 0
    for i in range(L.shape[0]):
        for k in range(i + 1):
            P[o + k] = L[i, k]
        o += i + 1


@numba.njit(cache=True, fastmath={"reassoc", "contract"}, error_model="numpy")
def forward_solve(P, n, x):  # pragma: no cover - compiled
    """``x[:n] <- L^-1 x[:n]`` in place, ``L`` the packed factor ``P`` (rows stored one after
    another: row ``i`` is ``P[i (i + 1) / 2 :][: i + 1]``).

    Memory bound (the factor is read once, 4 MB at n = 1000), so the rows are read four at a
    time, in one pass over ``x[:i]`` with four dot products (four contiguous streams; the packed
    rows follow each other without gaps), then the 4 x 4 diagonal block is solved.
    Reassociation lets the dot products vectorise (round-off level differences only).
    """
    i = 0
    while i + 4 <= n:
        o0 = i * (i + 1) // 2
        o1 = o0 + i + 1
        o2 = o1 + i + 2
        o3 = o2 + i + 3
        s0 = s1 = s2 = s3 = 0.0
        for k in range(i):
            xk = x[k]
            s0 += P[o0 + k] * xk
            s1 += P[o1 + k] * xk
            s2 += P[o2 + k] * xk
            s3 += P[o3 + k] * xk
        x0 = (x[i] - s0) / P[o0 + i]
        x1 = (x[i + 1] - s1 - P[o1 + i] * x0) / P[o1 + i + 1]
        x2 = (x[i + 2] - s2 - P[o2 + i] * x0 - P[o2 + i + 1] * x1) / P[o2 + i + 2]
        x3 = (x[i + 3] - s3 - P[o3 + i] * x0 - P[o3 + i + 1] * x1
              - P[o3 + i + 2] * x2) / P[o3 + i + 3]
        x[i], x[i + 1], x[i + 2], x[i + 3] = x0, x1, x2, x3
        i += 4
    for r in range(i, n):
        o = r * (r + 1) // 2
        s = 0.0
        for k in range(r):
            s += P[o + k] * x[k]
        x[r] = (x[r] - s) / P[o + r]


@numba.njit(cache=True, fastmath={"reassoc", "contract"}, error_model="numpy")
def backward_solve(P, n, x):  # pragma: no cover - compiled
    """``x[:n] <- L^-T x[:n]`` in place, ``L`` packed as in :func:`forward_solve` (one
    contiguous axpy per row, last row first)."""
    for i in range(n - 1, -1, -1):
        o = i * (i + 1) // 2
        xi = x[i] / P[o + i]
        x[i] = xi
        for k in range(i):
            x[k] -= xi * P[o + k]


@numba.njit(cache=True)
def nonfinite(Xn, Yn):  # pragma: no cover - compiled
    """1 when the (k, d) array ``Xn`` holds a NaN or inf, else 2 when the (k, m) ``Yn`` does,
    else 0 (cheaper than numpy's ``isfinite(...).all()`` on a few values)."""
    for v in Xn.flat:
        if not math.isfinite(v):
            return 1
    for v in Yn.flat:
        if not math.isfinite(v):
            return 2
    return 0


@numba.njit(cache=True)
def _stage(Xn, Yn, x_shift, x_scale, y_shift, y_scale, trend_code, X, Xs, Xt, B, Y, Ys,
           n0):  # pragma: no cover - compiled
    """Write the ``k`` (finite) new samples into rows ``n0 .. n0 + k`` of the data buffers.

    Scaled inputs ``Xs`` and their transpose ``Xt`` (d, cap), the named trend basis ``B``
    (``trend_code < 0``: left to the caller), outputs ``Y`` and scaled ``Ys``.
    """
    k, d = Xn.shape
    for i in range(k):
        r = n0 + i
        for a in range(d):
            X[r, a] = Xn[i, a]
            v = (Xn[i, a] - x_shift[a]) / x_scale[a]
            Xs[r, a] = v
            Xt[a, r] = v
        for a in range(Yn.shape[1]):
            Y[r, a] = Yn[i, a]
            Ys[r, a] = (Yn[i, a] - y_shift[a]) / y_scale[a]
        if trend_code >= 0:
            basis_dot(Xn[i], x_shift, x_scale, trend_code, x_shift[:0], B[r])


@numba.njit(cache=True, fastmath={"reassoc", "contract"}, error_model="numpy")
def _new_row(P, Xt, n, omega, lam):  # pragma: no cover - compiled
    """Row ``n`` of the factor with sample ``n`` (column ``n`` of ``Xt``) appended, written
    to the packed slot ``P[n (n + 1) / 2 :][: n]``; returns the squared pivot
    ``1 + lam - l^T l``.

    ``l = L^-1 r`` with ``r`` the sample's correlations to the first ``n`` samples (distances
    accumulated per dimension over contiguous rows of ``Xt``, :func:`exp_neg`: vectorised),
    then one forward solve (O(n^2), the cost of an update). The live factor is untouched.
    """
    o = n * (n + 1) // 2
    row = P[o : o + n]
    wsqdist_t(Xt, omega, Xt[:, n], row)
    for i in range(n):
        row[i] = exp_neg(-row[i])
    forward_solve(P, n, row)
    s = 0.0
    for i in range(n):
        s += row[i] * row[i]
    return 1.0 + lam - s


@numba.njit(cache=True)
def _commit_row(P, L, Q, w, R, c, rho, beta, B, ys, n, d2):  # pragma: no cover - compiled
    """Finish appending sample ``n`` whose packed factor row (:func:`_new_row`) and squared
    pivot ``d2`` are known; copy the row into the square factor ``L`` too.

    New rows of ``Q = L^-1 B`` and ``w = L^-1 y`` in O(n p); the triangular ``R`` with
    ``R^T R = Q^T Q`` and ``c = R^-T Q^T w`` by ``p`` Givens rotations (the QR factorisation of
    ``Q`` updated by one row, as stable as a fresh QR); ``beta = R^-1 c``; the whitened residual
    ``rho = w - Q beta`` (O(n p)). Returns ``sigma2 = rho^T rho / (n + 1)``.
    """
    p = Q.shape[1]
    o = n * (n + 1) // 2
    dn = math.sqrt(d2)
    P[o + n] = dn
    for i in range(n + 1):
        L[n, i] = P[o + i]
    q = np.empty(p)
    for a in range(p):
        q[a] = B[n, a]
    wn = ys[n]
    for i in range(n):
        li = P[o + i]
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


@numba.njit(cache=True)
def _append(P, L, Q, w, R, c, beta, rho, sigma2, logdet, Xt, B, Ys, n0, k, omega, lam,
            d2):  # pragma: no cover - compiled
    """Append the staged samples ``n0 .. n0 + k`` to the factors of every output.

    Per sample, the new factor rows of all outputs first (:func:`_new_row`, pivots in ``d2``
    (m,)), then, if every pivot is positive beyond round-off, their commits
    (:func:`_commit_row`). Returns ``(i, j)``: ``(-1, -1)`` when all went in, else the sample
    ``i`` and output ``j`` whose pivot ``d2[j]`` failed; the state is then as before the call
    (``R, c, beta, sigma2, logdet`` restored, ``rho`` recomputed on the ``n0`` samples).
    """
    m = lam.shape[0]
    saved = (R.copy(), c.copy(), beta.copy(), sigma2.copy(), logdet.copy())
    eps = np.finfo(np.float64).eps
    for i in range(k):
        n = n0 + i
        for j in range(m):
            d2[j] = _new_row(P[j], Xt, n, omega[j], lam[j])
        for j in range(m):
            v = d2[j]
            if not (math.isfinite(v) and v > (n + 1) * eps * (1.0 + lam[j])):
                if i == 0:  # nothing committed yet
                    return i, j
                R[:] = saved[0]
                c[:] = saved[1]
                beta[:] = saved[2]
                sigma2[:] = saved[3]
                logdet[:] = saved[4]
                for jj in range(m):
                    for r in range(n0):
                        s = w[jj, r]
                        for a in range(beta.shape[1]):
                            s -= Q[jj, r, a] * beta[jj, a]
                        rho[jj, r] = s
                return i, j
        for j in range(m):
            sigma2[j] = _commit_row(P[j], L[j], Q[j], w[j], R[j], c[j], rho[j], beta[j], B,
                                    Ys[:, j], n, d2[j])
            logdet[j] += math.log(d2[j])
    return -1, -1


class Stream:
    """The factors of every output of an exact model in growable buffers (appends in O(n^2)).

    Per output ``j`` (``n`` live samples, capacity ``cap`` rows): the lower Cholesky factor of
    ``K = R + lam I`` twice, packed row after row in ``P[j]`` (what an append reads: one
    contiguous stream, :func:`forward_solve`) and square in the leading ``n x n`` block of
    ``L[j]`` (cap, cap) (upper triangle zero; what predictions and :func:`chol_drop_leading`
    read); ``Q[j] = L^-1 B`` and ``w[j] = L^-1 y`` (first ``n`` rows), the QR factor ``R[j]``
    of ``Q`` (``G = R^T``) with ``c[j] = R^-T Q^T w``, ``beta``, ``rho = w - Q beta``,
    ``sigma2``, ``logdet``; the data (original and scaled inputs, the latter also transposed in
    ``Xt`` (d, cap), trend basis, original and scaled outputs) in buffers of the same capacity.
    ``alpha = L^-T rho`` is computed lazily (:meth:`alpha`): appending a sample costs one
    forward solve per output, and the backward solve runs only when a prediction needs it.
    Growth doubles the capacity (amortised O(n^2) per sample, bounded by ``max_cap``); ``cap``
    at construction allocates room for more samples than the factors hold.
    """

    __slots__ = ("B", "L", "P", "Q", "R", "X", "Xs", "Xt", "Y", "Ys", "_alpha", "_alpha_n",
                 "_d2", "beta", "c", "logdet", "max_cap", "n", "rho", "sigma2", "w")

    #: the arrays of :meth:`state`: per output, the packed factor ``P`` (first ``n`` rows),
    #: ``Q``, ``w``, ``rho``, ``alpha`` (first ``n`` rows), ``R``, ``c``, ``beta``, ``sigma2``,
    #: ``logdet``
    STATE = ("P", "Q", "w", "rho", "alpha", "R", "c", "beta", "sigma2", "logdet")

    def __init__(self, state, X, Xs, B, Y, Ys, max_cap, cap=0, L=None):
        """A stream holding the live arrays ``state`` (:meth:`state`'s, copied, nothing
        recomputed) and the data; ``L`` the square factor of every output (n, n), else they are
        unpacked from ``state["P"]`` (a copy of the same numbers)."""
        n, p = X.shape[0], B.shape[1]
        m = state["beta"].shape[0]
        cap = max(n, cap)  # rows allocated now
        self.n, self.max_cap = n, max_cap
        self.L = np.zeros((m, cap, cap))
        self.P = np.empty((m, packed_size(cap)))
        self.P[:, : packed_size(n)] = state["P"]
        if L is None:
            lower = np.tril_indices(n)  # row after row: the packing order of _pack
            for j in range(m):
                self.L[j, :n, :n][lower] = state["P"][j]
        else:
            for j, Lj in enumerate(L):
                self.L[j, :n, :n] = Lj
        self.Q, self.w, self.rho = np.empty((m, cap, p)), np.empty((m, cap)), np.empty((m, cap))
        self._alpha = np.empty((m, cap))
        for name, buf in (("Q", self.Q), ("w", self.w), ("rho", self.rho),
                          ("alpha", self._alpha)):
            buf[:, :n] = state[name]

        def rows(a):
            out = np.empty((cap, *a.shape[1:]))
            out[:n] = a
            return out

        self.X, self.Xs, self.B, self.Y, self.Ys = (rows(a) for a in (X, Xs, B, Y, Ys))
        self.Xt = np.ascontiguousarray(self.Xs.T)
        self.R, self.c, self.beta, self.sigma2, self.logdet = (
            np.array(state[k], dtype=float) for k in ("R", "c", "beta", "sigma2", "logdet"))
        self._d2 = np.empty(m)
        self._alpha_n = n

    @classmethod
    def from_factors(cls, facs, X, Xs, B, Y, Ys, max_cap, cap=0) -> Stream:
        """The stream of :class:`Factor` s ``facs`` (one per output) on the data."""
        n = X.shape[0]
        P = np.empty((len(facs), packed_size(n)))
        for j, f in enumerate(facs):
            _pack(f.L, P[j])
        R = np.stack([f.G.T for f in facs])
        beta = np.stack([f.beta for f in facs])
        state = {"P": P, "Q": np.stack([f.Ft for f in facs]),
                 "w": np.stack([f.rho + f.Ft @ f.beta for f in facs]),
                 "rho": np.stack([f.rho for f in facs]),
                 "alpha": np.stack([f.alpha for f in facs]), "R": R,
                 "c": np.einsum("jab,jb->ja", R, beta), "beta": beta,
                 "sigma2": np.array([f.sigma2 for f in facs]),
                 "logdet": np.array([f.logdet for f in facs])}
        return cls(state, X, Xs, B, Y, Ys, max_cap, cap, L=[f.L for f in facs])

    def state(self) -> dict:
        """The live arrays (:attr:`STATE`, copies) from which :meth:`__init__` rebuilds this
        stream exactly; ``alpha`` is brought up to date first (what a prediction would do)."""
        n = self.n
        alpha = self.alpha()
        live = {"P": self.P[:, : packed_size(n)], "Q": self.Q[:, :n], "w": self.w[:, :n],
                "rho": self.rho[:, :n], "alpha": alpha, "R": self.R, "c": self.c,
                "beta": self.beta, "sigma2": self.sigma2, "logdet": self.logdet}
        return {k: np.array(live[k]) for k in self.STATE}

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

        def grow(a, axis, size=new, keep=k):
            shape = list(a.shape)
            shape[axis] = size
            out = np.empty(shape, dtype=a.dtype)
            index = (slice(None),) * axis + (slice(0, keep),)
            out[index] = a[index]
            return out

        self.P = grow(self.P, 1, packed_size(new), packed_size(k))
        self.Xt = grow(self.Xt, 1)
        self.Q, self.w, self.rho, self._alpha = (grow(a, 1) for a in (self.Q, self.w, self.rho,
                                                                      self._alpha))
        self.X, self.Xs, self.B, self.Y, self.Ys = (grow(a, 0) for a in (self.X, self.Xs,
                                                                         self.B, self.Y, self.Ys))

    def stage(self, X, Y, x_shift, x_scale, y_shift, y_scale, trend_code) -> None:
        """Write new finite samples (original units) into the data buffers after the live rows.

        Makes room first; the named trend basis is evaluated (``trend_code < 0``: the caller
        fills ``B``). The live state is unchanged until :meth:`append`.
        """
        self.reserve(self.n + X.shape[0])
        _stage(X, Y, x_shift, x_scale, y_shift, y_scale, trend_code, self.X, self.Xs,
                      self.Xt, self.B, self.Y, self.Ys, self.n)

    def append(self, k, omega, lam) -> None:
        """Append the ``k`` staged samples at fixed ``omega`` (m, d) and ``lam`` (m,), O(k n^2).

        Raises ``numpy.linalg.LinAlgError`` when a pivot is not positive beyond round-off (a
        sample duplicates earlier ones at this nugget); the state is then as before the call.
        """
        i, j = _append(self.P, self.L, self.Q, self.w, self.R, self.c, self.beta, self.rho,
                       self.sigma2, self.logdet, self.Xt, self.B, self.Ys, self.n, k, omega,
                       lam, self._d2)
        if i >= 0:
            raise np.linalg.LinAlgError(
                f"appending sample {self.n + i} leaves a pivot of {self._d2[j]:.3g} for output "
                f"{j} (not positive definite)")
        self.n += k

    def alpha(self) -> np.ndarray:
        """``alpha = K^-1 (y - B beta) = L^-T rho`` of every output (m, n), computed when stale."""
        n = self.n
        if self._alpha_n != n:
            for j in range(self._alpha.shape[0]):
                a = self._alpha[j]
                a[:n] = self.rho[j, :n]
                backward_solve(self.P[j], n, a)
            self._alpha_n = n
        return self._alpha[:, :n]
