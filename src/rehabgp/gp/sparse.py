"""Sparse universal kriging for large n: inducing points and Titsias' collapsed bound (SGPR).

With ``m`` inducing points ``Z`` and the Nystrom approximation ``Q = K_fu K_uu^-1 K_uf`` of the
correlation matrix, the variational bound (Titsias 2009) on the log-likelihood of the model of
:mod:`rehabgp.gp.kriging` is, in the same parameterisation (``sigma2 (R + lambda I)``)::

    F = log N(y | B mu, sigma2 (Q + lambda I)) - tr(R - Q) / (2 lambda).

The trace penalty does not depend on ``mu`` or ``sigma2``, so both have the same closed forms
as in the exact model (GLS with ``C = Q + lambda I``); the concentrated bound is maximised over
``log omega`` and ``log lambda`` with its analytic gradient. Every evaluation costs O(n m^2) via
``C^-1 = (I - A^T M^-1 A) / lambda`` with ``A = L_u^-1 K_uf`` and ``M = lambda I + A A^T``.
With ``Z`` = the training inputs the model is the exact one.

Why a separate class rather than ``UniversalKriging(method="sparse")``: its hyperparameters
(``n_inducing``, ``inducing``), fitted state (``inducing_points_``) and costs differ, and
streaming updates and ``log_likelihood`` are exact-model features; the two share everything
else through :class:`rehabgp.gp.base.KrigingBase` and :func:`make_gp` selects either.
"""

from __future__ import annotations

import math

import numba
import numpy as np
from scipy import linalg
from scipy.linalg import lapack

from .._io import FormatError, container_format
from .._validation import as_array, check_choice, check_int
from .base import DEFAULT_NUGGET_BOUNDS, KrigingBase
from .factor import cholesky_corr, loglik
from .kernels import corr_cross, grad_cross, wsqdist
from .kriging import UniversalKriging
from .persistence import _cols, _rows

__all__ = ["SparseUniversalKriging", "load_gp", "make_gp"]

FORMAT_NAME = "rehabgp.gp.SparseUniversalKriging"
INDUCING = ("kmeans++", "random")
#: default number of inducing points (of the class and of :func:`make_gp`)
N_INDUCING = 100


@numba.njit(cache=True)
def _kmeanspp(X, u):  # pragma: no cover - compiled
    """k-means++ seeding (D^2 sampling) of ``len(u)`` distinct rows; ``u`` uniform in [0, 1)."""
    n, m = X.shape[0], u.shape[0]
    ones = np.ones(X.shape[1])
    dist = np.full(n, np.inf)
    idx = np.empty(m, dtype=np.int64)
    idx[0] = min(int(u[0] * n), n - 1)
    for c in range(1, m):
        total = 0.0
        last = X[idx[c - 1]]
        for i in range(n):
            dist[i] = min(dist[i], wsqdist(X[i], last, ones))
            total += dist[i]
        target, acc, pick = u[c] * total, 0.0, -1
        for i in range(n):
            if dist[i] > 0.0:
                pick = i
                acc += dist[i]
                if acc >= target:
                    break
        if pick < 0:  # fewer distinct points than m
            return idx[:c]
        idx[c] = pick
    return idx


def _tri(L, b, trans=0):
    return linalg.solve_triangular(L, b, lower=True, trans=trans, check_finite=False)


def sgpr(X, B, y, Z, omega, lam, gradient=False, posterior=False):
    """Collapsed SGPR bound at fixed ``(omega, lambda)`` in scaled units.

    Returns ``(value, grad, post)``: ``grad`` w.r.t. ``[log omega, log lambda]`` (or None),
    ``post`` a dict of the prediction arrays (or None). Raises ``numpy.linalg.LinAlgError``.
    """
    n, m = X.shape[0], Z.shape[0]
    Kuu = np.empty((m, m))
    # K_uu of close inducing points is routinely singular to round-off: the smallest jitter of
    # the ladder that factorises is used silently (it only coarsens the Nystrom approximation)
    c, _ = cholesky_corr(Z, omega, 0.0, Kuu)
    Lm = np.tril(c)
    Kuf = np.empty((m, n))
    corr_cross(Z, X, omega, Kuf)
    A = _tri(Lm, Kuf)
    M = A @ A.T
    trQ = float(np.trace(M))
    M.flat[:: m + 1] += lam
    Lb, info = lapack.dpotrf(M, lower=1, clean=1)
    if info != 0:
        raise np.linalg.LinAlgError("lambda I + A A^T is not positive definite")
    logdet = (n - m) * math.log(lam) + 2.0 * float(np.sum(np.log(np.diag(Lb))))
    E = _tri(Lb, A @ B)  # Lb^-1 A B
    e = _tri(Lb, A @ y)
    G = linalg.cholesky((B.T @ B - E.T @ E) / lam, lower=True, check_finite=False)
    beta = linalg.cho_solve((G, True), (B.T @ y - E.T @ e) / lam, check_finite=False)
    rho = y - B @ beta
    Ar = A @ rho
    w = _tri(Lb, Ar)
    sigma2 = (float(rho @ rho) - float(w @ w)) / lam / n
    value = loglik(sigma2, logdet, n) - (n - trQ) / (2.0 * lam)
    grad = post = None
    if posterior:
        Minv_Ar = _tri(Lb, w, trans=1)
        post = {"alpha": _tri(Lm, Minv_Ar, trans=1), "beta": beta, "L1": Lm, "L2": Lb,
                "Ft": E, "G": G, "sigma2": sigma2}
    if gradient and np.isfinite(value):
        a = (rho - A.T @ _tri(Lb, w, trans=1)) / lam  # C^-1 rho
        Pa = _tri(Lm, A @ a, trans=1)
        Minv = linalg.cho_solve((Lb, True), np.eye(m), check_finite=False)
        N = _tri(Lm, np.eye(m) / lam - Minv, trans=1)  # Lm^-T (I / lam - M^-1)
        T = N @ A
        T += np.outer(Pa / sigma2, a)
        Mi = M / lam - 2.0 * np.eye(m) + lam * Minv
        U = np.outer(Pa, Pa) / sigma2 + _tri(Lm, _tri(Lm, Mi, trans=1).T, trans=1)
        g = np.zeros(X.shape[1] + 1)
        grad_cross(Z, X, omega, Kuf, 2.0 * T, g[:-1])
        grad_cross(Z, Z, omega, _kuu(Z, omega), -U, g[:-1])
        g[:-1] *= 0.5
        tr_cinv = (n - m) / lam + float(np.trace(Minv))
        g[-1] = lam * (0.5 * (float(a @ a) / sigma2 - tr_cinv) + (n - trQ) / (2.0 * lam**2))
        grad = g
    return value, grad, post


def _kuu(Z, omega):
    """Correlation matrix of the inducing points (no jitter: the derivative's ``K``)."""
    out = np.empty((Z.shape[0], Z.shape[0]))
    corr_cross(Z, Z, omega, out)
    return out


class SparseUniversalKriging(KrigingBase):
    """Universal kriging with ``n_inducing`` inducing points (variational SGPR, Titsias 2009).

    Same model, trend options and API (``fit``, ``predict(return_std, return_cov,
    include_noise)``, ``point_model``, ``save``/``load``) as
    :class:`rehabgp.gp.UniversalKriging`, whose parameters it shares (see there); the
    hyperparameters maximise the collapsed variational bound, the trend coefficients are the GLS
    estimate under the approximate covariance ``sigma2 (Q + lambda I)``. A fit costs
    O(n m^2) per bound evaluation and O(n m) memory; prediction O(m d) (mean) and O(m^2) (std)
    per point.

    Parameters
    ----------
    n_inducing : int, default 100
        Number of inducing points ``m`` (all training points when ``n <= m``: then the model is
        the exact one). The default keeps a fit of n = 20 000 samples (d = 4) within about
        5 s on one core (measured: 3.3 s; m = 200 took 21 s).
    inducing : {"kmeans++", "random"}, default "kmeans++"
        Selection of the inducing points among the (scaled) training inputs: k-means++ seeding
        (spread over the data) or a uniform subset, both seeded by ``random_state``.
    restart_subsample : int or None, default 500
        Every start maximises the EXACT likelihood of a seeded subsample of this size; the best
        optimum is then refined on the bound of all data (None: all starts on the bound). The
        exact likelihood has no trace penalty, which on its own pulls omegas towards 0 (a
        plateau of the bound: measured, an input was dropped from the default start). Before
        the refinement, omegas that the subsample nearly dropped are raised (as in
        :class:`rehabgp.gp.UniversalKriging`: measured at n = 5000, d = 4, without it omega_4
        stayed at 0.3 % of its start and the RMSE was 2.7x GPyTorch's).

    Attributes
    ----------
    inducing_points_ : ndarray of shape (m, d)
        Inducing points in original input units.
    log_likelihood_ : float or ndarray
        The maximised bound (a lower bound on the exact log-likelihood), original units.
    Other fitted attributes as :class:`rehabgp.gp.UniversalKriging`.
    """

    _PARAMS = (*KrigingBase._PARAMS, "n_inducing", "inducing", "restart_subsample")
    _FORMAT = FORMAT_NAME
    #: the bound is an approximation: a relative change of 1e-7 (~1e-3 nats at n = 10^4) is far
    #: below its gap to the exact likelihood, and stopping there halves the full-data iterations
    _FTOL = 1e-7

    def __init__(self, *, trend="constant", omega0=None, omega_bounds=None, nugget="estimate",
                 nugget_bounds=DEFAULT_NUGGET_BOUNDS, optimize: bool = True, n_restarts: int = 3,
                 normalize: bool = True, random_state=None, n_inducing: int = N_INDUCING,
                 inducing: str = "kmeans++", restart_subsample: int | None = 500,
                 memory_limit: float | None = None) -> None:
        super().__init__(trend=trend, omega0=omega0, omega_bounds=omega_bounds, nugget=nugget,
                         nugget_bounds=nugget_bounds, optimize=optimize, n_restarts=n_restarts,
                         normalize=normalize, random_state=random_state,
                         memory_limit=memory_limit)
        self.n_inducing = n_inducing
        self.inducing = inducing
        self.restart_subsample = restart_subsample

    def _check_hyper(self) -> None:
        super()._check_hyper()
        check_int("n_inducing", self.n_inducing, low=1)
        check_choice("inducing", self.inducing, INDUCING)
        if self.restart_subsample is not None:
            check_int("restart_subsample", self.restart_subsample, low=2)
        if isinstance(self.nugget, int | float) and not isinstance(self.nugget, bool) and \
                self.nugget <= 0:
            raise ValueError(f"nugget must be > 0 for the sparse model, got {self.nugget}")

    def fit(self, X, Y) -> SparseUniversalKriging:
        """Fit the model; see :meth:`rehabgp.gp.UniversalKriging.fit` for arguments and errors."""
        self._check_hyper()
        X, Y = self._check_data(X, Y)
        n = X.shape[0]
        m_out = 1 if Y.ndim == 1 else Y.shape[1]
        mi = min(int(self.n_inducing), n)
        self._check_memory("SparseUniversalKriging.fit", n, 8.0 * (4 * mi * n + 6 * mi * mi)
                           + 8.0 * m_out * mi * (2 * mi + n))
        starts, bounds, estimate = self._prepare(X, Y)
        rng = self._rng
        if mi >= n:
            zi = np.arange(n)
        elif self.inducing == "random":
            zi = np.sort(rng.choice(n, mi, replace=False))
        else:
            zi = np.sort(_kmeanspp(self._Xs, rng.random(mi)))
        self._Z = np.ascontiguousarray(self._Xs[zi])
        self._fit_outputs(starts, bounds, estimate)
        return self

    def _full_objective(self):
        """The collapsed bound on all data (the subsamples use the exact likelihood, see
        ``restart_subsample``)."""
        Z = self._Z

        def bound(X, B, ys, omega, lam, gradient):
            value, g, _ = sgpr(X, B, ys, Z, omega, lam, gradient=gradient)
            return value, g

        return bound

    def _sigma2_at(self, j, omega, lam) -> float:
        return sgpr(self._Xs, self._B, self._Ys[:, j], self._Z, omega, lam, posterior=True)[2][
            "sigma2"]

    def _finalize(self, omega_s, lam) -> None:
        m_out = self._Ys.shape[1]
        posts, ll = [], np.empty(m_out)
        for j in range(m_out):
            try:
                ll[j], _, post = sgpr(self._Xs, self._B, self._Ys[:, j], self._Z, omega_s[j],
                                      float(lam[j]), posterior=True)
            except np.linalg.LinAlgError as exc:
                raise ValueError(f"output {j}: {exc}; use a larger nugget") from None
            if post["sigma2"] <= 0.0:
                ll[j] = math.inf
            posts.append(post)
        self._centers = self._Z
        arrays = tuple(np.stack([p[k] for p in posts]) for k in ("alpha", "beta", "L1", "L2"))
        arrays = (*arrays, np.array(lam, dtype=float),
                  *(np.stack([p[k] for p in posts]) for k in ("Ft", "G")),
                  np.array([p["sigma2"] for p in posts]))
        self._set_outputs(np.array(omega_s, dtype=float), np.array(lam, dtype=float),
                          np.zeros(m_out), ll, arrays)
        self.inducing_points_ = self._Z * self._x_scale + self._x_shift

    _PREDICTION = ("alpha", "beta", "L1", "L2", "c2", "Ft", "G")

    def _model_state(self) -> dict:
        arrays = (self._alpha, self._beta, self._L1, self._L2, self._c2, self._ft, self._gchol)
        return {"inducing_s": self._Z, "inducing_points_": self.inducing_points_,
                **dict(zip(self._PREDICTION, arrays))}

    def _model_shapes(self, n, d, m, p, data) -> dict:
        z = data.get("inducing_s")
        k = np.shape(z)[0] if np.ndim(z) == 2 and 0 < np.shape(z)[0] <= n else 1
        return {"inducing_s": (k, d), "inducing_points_": (k, d), "alpha": (m, k),
                "beta": (m, p), "L1": (m, k, k), "L2": (m, k, k), "c2": (m,), "Ft": (m, k, p),
                "G": (m, p, p)}

    def _restore_model(self, arr: dict, fitted: dict) -> None:
        self._Z = self._centers = arr["inducing_s"]
        self.inducing_points_ = arr["inducing_points_"]
        arrays = (*(arr[k] for k in self._PREDICTION), arr["sigma2_s"])
        self._set_outputs(arr["omega_s"], arr["lam_s"], arr["jitter_s"], None, arrays, fitted)

    @classmethod
    def _factor_bytes(cls, arrays: dict) -> int:
        """n x m and m x m per output (m inducing points), not n x n."""
        n, m, outputs = _rows(arrays, "X"), _rows(arrays, "inducing_s"), _cols(arrays, "Y")
        return 8 * outputs * (n * m + m * m)

    def _restore_extra(self, data: dict) -> None:
        self._Z = np.ascontiguousarray(as_array("inducing_s", data["inducing_s"], ndim=2))
        if self._Z.shape[1] != self._Xs.shape[1]:
            raise ValueError(f"inducing_s must have {self._Xs.shape[1]} columns, "
                             f"got shape {self._Z.shape}")


#: the GP models :func:`make_gp` can build
GP_METHODS = ("exact", "sparse")


def make_gp(method: str = "exact", n_inducing: int = N_INDUCING, **common):
    """A GP selected by name: ``"exact"`` (:class:`UniversalKriging`, ``n_inducing`` ignored)
    or ``"sparse"`` (:class:`SparseUniversalKriging` with ``n_inducing`` inducing points).

    ``common`` are the constructor arguments both share (trend, omega0, omega_bounds, nugget,
    nugget_bounds, optimize, n_restarts, normalize, random_state, memory_limit).
    """
    method = check_choice("method", method, GP_METHODS)
    if method == "exact":
        return UniversalKriging(**common)
    return SparseUniversalKriging(n_inducing=check_int("n_inducing", n_inducing, low=1),
                                  **common)



def load_gp(path):
    """A model saved by ``save`` whichever class wrote it (exact or sparse), and its ``info``.

    Returns ``(gp, info)``; ``info`` is the table given to ``save`` (empty if none).

    Raises
    ------
    rehabgp._io.FormatError
        (a ``ValueError``) The file is missing, corrupt or not a saved GP.
    """
    kind = container_format(path)
    classes = {cls._FORMAT: cls for cls in (UniversalKriging, SparseUniversalKriging)}
    if kind is not None and kind not in classes:
        raise FormatError(f"{path}: expected a saved GP ({' or '.join(map(repr, classes))}), "
                          f"got {kind!r}")
    cls = classes.get(kind, UniversalKriging)  # no header: a legacy exact-model file
    return cls.load(path), cls.read_info(path)
