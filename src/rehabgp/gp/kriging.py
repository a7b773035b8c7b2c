"""Universal-kriging Gaussian process with maximum-likelihood hyperparameters (paper eqs. 7-12).

Model (SPEC section 5)::

    y(z) = b(z)^T mu + n(z),   cov(n(z), n(z')) = sigma2 k(z, z'),
    k(z, z') = exp(-(z - z')^T Omega (z - z')),   Omega = diag(omega_1 .. omega_d),
    K = R + lambda I   (R_ij = k(z_i, z_j); lambda >= 0 the nugget, relative to sigma2).

For fixed ``(Omega, lambda)`` the trend coefficients ``mu`` (generalised least squares) and the
variance ``sigma2`` have closed forms; the remaining concentrated log-likelihood ::

    l(Omega, lambda) = -n/2 log sigma2_hat - 1/2 log|K| - n/2 (1 + log 2 pi)

is maximised over ``log omega`` and ``log lambda`` with analytic gradients (L-BFGS-B, multi-start).
The constant ``-n/2 (1 + log 2 pi)`` makes ``l`` the maximised Gaussian log-density of the data.

Internally inputs and outputs are standardised (``normalize=True``); every public quantity is
reported in the original units.
"""

from __future__ import annotations

import contextlib
import math
import os
import tempfile
import warnings
import zipfile
from collections.abc import Callable
from numbers import Integral

import numpy as np
from scipy import linalg, optimize
from scipy.linalg import lapack
from threadpoolctl import ThreadpoolController

from .._validation import as_array, check_int, check_real, describe
from ._core import TREND_CODES, corr_cross, corr_matrix, grad_log_omega, polynomial_basis
from .fast import FastPredictor

__all__ = ["UniversalKriging"]

FORMAT_NAME = "rehabgp.gp.UniversalKriging"
FORMAT_VERSION = 1

_LOG_2PI_1 = 1.0 + math.log(2.0 * math.pi)
#: default bounds and start of omega, in standardised input units (per-dimension std = 1)
_DEFAULT_THETA_BOUNDS = (1e-5, 1e3)
_DEFAULT_THETA0 = 0.5
_DEFAULT_NUGGET0 = 1e-2
#: default lower nugget bound: 100 machine epsilons (SMT's fixed nugget); noise-free data have
#: their likelihood maximum at lambda -> 0, so a larger bound would cap the likelihood
_DEFAULT_NUGGET_BOUNDS = (100.0 * np.finfo(float).eps, 10.0)
#: jitter ladder tried (added to the diagonal of K) when the Cholesky factorisation fails
_JITTERS = (0.0, *(10.0**k for k in range(-14, -1)))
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


class _Factor:
    """Factorisation of one output's model at fixed (omega, lambda), in scaled units."""

    __slots__ = ("Ft", "G", "L", "R", "beta", "jitter", "lam", "logdet", "rho", "sigma2")

    def __init__(self, Xs, B, ys, omega, lam):
        n = Xs.shape[0]
        R = np.empty((n, n))
        corr_matrix(Xs, omega, R)
        self.R = R
        self.L, self.jitter = _cholesky(R, lam)
        self.lam = lam
        L = self.L
        self.logdet = 2.0 * float(np.sum(np.log(np.diag(L))))
        self.Ft = linalg.solve_triangular(L, B, lower=True, check_finite=False)
        yt = linalg.solve_triangular(L, ys, lower=True, check_finite=False)
        Q, Rq = linalg.qr(self.Ft, mode="economic", check_finite=False)
        self.beta = linalg.solve_triangular(Rq, Q.T @ yt, check_finite=False)
        self.rho = yt - self.Ft @ self.beta
        self.sigma2 = float(self.rho @ self.rho) / n
        self.G = np.ascontiguousarray(Rq.T)  # G G^T = Ft^T Ft = B^T K^-1 B

    def loglik(self) -> float:
        n = self.rho.shape[0]
        if self.sigma2 <= 0.0:
            return math.inf
        return -0.5 * n * (math.log(self.sigma2) + _LOG_2PI_1) - 0.5 * self.logdet

    def alpha(self) -> np.ndarray:
        return linalg.solve_triangular(self.L, self.rho, lower=True, trans="T", check_finite=False)

    def gradient(self, Xs, omega) -> np.ndarray:
        """Gradient of :meth:`loglik` w.r.t. ``[log omega_1 .. log omega_d, log lambda]``."""
        alpha = self.alpha()
        kinv, info = lapack.dpotri(self.L, lower=1)
        if info != 0:  # pragma: no cover - L is a valid factor here
            raise np.linalg.LinAlgError(f"dpotri failed with info={info}")
        g = np.empty(Xs.shape[1] + 1)
        inv_s2 = 1.0 / self.sigma2
        grad_log_omega(kinv, alpha, inv_s2, self.R, Xs, omega, g[:-1])
        g[-1] = 0.5 * self.lam * (float(alpha @ alpha) * inv_s2 - float(np.trace(kinv)))
        return g


def _cholesky(R: np.ndarray, lam: float) -> tuple[np.ndarray, float]:
    """Lower Cholesky factor of ``R + (lam + jitter) I`` with the smallest jitter that works.

    A factorisation counts as failed when LAPACK reports it or when a pivot is at round-off
    level (exact duplicates); returns the factor (Fortran order, upper triangle zero) and the
    jitter used. Raises ``numpy.linalg.LinAlgError`` when the whole ladder fails.
    """
    n = R.shape[0]
    tol = n * np.finfo(float).eps
    for jitter in _JITTERS:
        K = R.copy()
        K.flat[:: n + 1] += lam + jitter
        c, info = lapack.dpotrf(K.T, lower=1, clean=1, overwrite_a=1)
        if info == 0:
            dmin = float(np.min(np.diag(c)))
            if np.isfinite(dmin) and dmin * dmin > tol * (1.0 + lam + jitter):
                return c, jitter
    raise np.linalg.LinAlgError(
        "Cholesky factorisation of the correlation matrix failed even with jitter "
        f"{_JITTERS[-1]:g} added to the diagonal"
    )


def _is_bool(x) -> bool:
    return isinstance(x, bool | np.bool_)


def _check_pair(name: str, value, default):
    """A (low, high) pair of positive finite floats with low <= high, or the default."""
    if value is None:
        return default
    try:
        lo, hi = value
    except (TypeError, ValueError):
        msg = f"{name} must be a pair (low, high) of floats, got {describe(value)}"
        raise TypeError(msg) from None
    lo = check_real(f"{name}[0]", lo, low=0.0, low_inclusive=False)
    hi = check_real(f"{name}[1]", hi, low=0.0, low_inclusive=False)
    if lo > hi:
        raise ValueError(f"{name} must satisfy low <= high, got ({lo}, {hi})")
    return lo, hi


class UniversalKriging:
    """Universal-kriging Gaussian process (paper eqs. 7-12) with ML hyperparameters.

    Parameters
    ----------
    trend : {"constant", "linear", "quadratic"} or callable, default "constant"
        Trend basis ``b(z)``. Named trends are polynomials ``[1]``, ``[1, z_1 .. z_d]`` and
        ``[1, z_i, z_i z_j (i <= j)]`` (evaluated internally on the scaled inputs, which spans the
        same function space; ``mu_`` is converted back to original units). A callable maps an
        (n, d) array of ORIGINAL inputs to an (n, p) basis matrix; such models cannot be compiled
        (:meth:`compiled_arrays`) nor saved.
    theta0 : float, array-like of shape (d,) or None, default None
        Initial (``optimize=True``) or fixed (``optimize=False``) diagonal of Omega, in ORIGINAL
        input units (1 / units^2). None: 0.5 in standardised units, i.e. ``0.5 / var(X[:, k])``.
    theta_bounds : (float, float) or None, default None
        Bounds on each omega in ORIGINAL input units. None: ``(1e-5, 1e3)`` in standardised
        units, i.e. ``(1e-5, 1e3) / var(X[:, k])`` per dimension.
    nugget : "estimate" or float >= 0, default "estimate"
        The nugget ``lambda`` (noise variance relative to ``sigma2``): estimated by maximum
        likelihood, or fixed. Its value is used as given; if ``R + lambda I`` cannot be
        factorised, jitter is added step by step with a warning (see ``jitter_``).
    nugget_bounds : (float, float), default (2.2e-14, 10.0)
        Bounds on ``lambda`` when it is estimated. The lower default is 100 machine epsilons:
        for noise-free data the likelihood keeps growing as ``lambda -> 0``.
    optimize : bool, default True
        Maximise the likelihood. False: use ``theta0`` (and a fixed nugget, or the initial
        nugget 1e-2 when ``nugget="estimate"``) as they are.
    n_restarts : int >= 0, default 3
        Extra L-BFGS-B runs from starting points drawn uniformly in log space within the bounds.
    normalize : bool, default True
        Standardise inputs and outputs internally (the results are reported in original units).
    random_state : None, int or numpy.random.Generator, default None
        Seed of the restart points.

    Attributes
    ----------
    theta_ : ndarray of shape (d,) or (m, d)
        Fitted Omega diagonal in original input units, 1 / units^2 (per output for 2-D ``Y``).
    nugget_ : float or ndarray of shape (m,)
        Nugget actually used in ``K`` (including any jitter), dimensionless.
    jitter_ : float or ndarray of shape (m,)
        Part of ``nugget_`` that was added because the factorisation failed (0 normally).
    mu_ : ndarray of shape (p,) or (m, p)
        Trend coefficients in original units: trend(z) = b(z)^T mu_ with z in original units.
    sigma2_ : float or ndarray of shape (m,)
        Process variance in original output units squared.
    log_likelihood_ : float or ndarray of shape (m,)
        Maximised concentrated log-likelihood (see :meth:`log_likelihood`) in original units;
        ``inf`` for a degenerate output that the trend reproduces exactly (e.g. constant ``Y``).
    n_features_in_ : int
        Input dimension ``d``.
    n_outputs_ : int
        Number of outputs ``m`` (1 for 1-D ``Y``).
    X_train_ : ndarray of shape (n, d)
        Training inputs (original units).
    y_train_ : ndarray of shape (n, m)
        Training outputs (original units).

    Notes
    -----
    Multi-output ``Y`` (n, m) fits every column independently (one set of hyperparameters per
    output) on the shared inputs. Degenerate outputs (``sigma2_hat`` numerically zero at the
    initial hyperparameters, e.g. constant targets) are not optimised: they keep the initial
    hyperparameters, get ``sigma2_ = 0`` (predictive std 0) and a :class:`RuntimeWarning`.

    BLAS runs single-threaded inside the model's methods (``rehabgp.gp.kriging.BLAS_THREADS``;
    set it to None to keep the library default), see the comment there.
    """

    def __init__(
        self,
        *,
        trend: str | Callable[[np.ndarray], np.ndarray] = "constant",
        theta0=None,
        theta_bounds=None,
        nugget="estimate",
        nugget_bounds=_DEFAULT_NUGGET_BOUNDS,
        optimize: bool = True,
        n_restarts: int = 3,
        normalize: bool = True,
        random_state=None,
    ) -> None:
        self.trend = trend
        self.theta0 = theta0
        self.theta_bounds = theta_bounds
        self.nugget = nugget
        self.nugget_bounds = nugget_bounds
        self.optimize = optimize
        self.n_restarts = n_restarts
        self.normalize = normalize
        self.random_state = random_state

    # ------------------------------------------------------------------ parameters
    def get_params(self) -> dict:
        """Constructor arguments as a dict (sklearn style)."""
        names = ("trend", "theta0", "theta_bounds", "nugget", "nugget_bounds", "optimize",
                 "n_restarts", "normalize", "random_state")
        return {k: getattr(self, k) for k in names}

    def __repr__(self) -> str:
        args = ", ".join(f"{k}={v!r}" for k, v in self.get_params().items())
        return f"UniversalKriging({args})"

    def _check_hyper(self) -> None:
        trend = self.trend
        if not callable(trend) and (not isinstance(trend, str) or trend not in TREND_CODES):
            raise ValueError(
                "trend must be one of 'constant', 'linear', 'quadratic' or a callable basis, "
                f"got {describe(trend)}"
            )
        if isinstance(self.nugget, str):
            if self.nugget != "estimate":
                raise ValueError(
                    f"nugget must be 'estimate' or a float >= 0, got {describe(self.nugget)}"
                )
        else:
            check_real("nugget", self.nugget, low=0.0)
        _check_pair("nugget_bounds", self.nugget_bounds, None)
        _check_pair("theta_bounds", self.theta_bounds, None)
        for name in ("optimize", "normalize"):
            if not _is_bool(getattr(self, name)):
                raise TypeError(f"{name} must be a bool, got {describe(getattr(self, name))}")
        check_int("n_restarts", self.n_restarts, low=0)
        rs = self.random_state
        if rs is not None and not isinstance(rs, np.random.Generator):
            check_int("random_state", rs, low=0)

    def _basis(self, X_raw: np.ndarray, Xs: np.ndarray) -> np.ndarray:
        if self._trend_code >= 0:
            return polynomial_basis(Xs, self._trend_code)
        try:
            B = np.asarray(self.trend(X_raw), dtype=np.float64)
        except Exception as exc:
            raise ValueError(f"trend callable failed on an array of shape {X_raw.shape}: "
                             f"{exc}") from exc
        n = X_raw.shape[0]
        if B.ndim != 2 or B.shape[0] != n:
            raise ValueError(f"trend callable must return an array of shape ({n}, p), "
                             f"got shape {B.shape}")
        if hasattr(self, "_p") and B.shape[1] != self._p:
            raise ValueError(f"trend callable returned {B.shape[1]} columns, "
                             f"expected {self._p} as at fit time")
        if not np.all(np.isfinite(B)):
            raise ValueError("trend callable returned NaN or inf")
        return B

    # ------------------------------------------------------------------ fitting
    def fit(self, X, Y) -> UniversalKriging:
        """Fit the model.

        Parameters
        ----------
        X : array-like of shape (n, d)
            Training inputs (finite).
        Y : array-like of shape (n,) or (n, m)
            Training outputs (finite); m outputs share the inputs and get their own
            hyperparameters.

        Returns
        -------
        self : UniversalKriging

        Raises
        ------
        ValueError
            Non-finite or badly shaped data, fewer samples than trend basis functions,
            a rank-deficient trend basis, or invalid hyperparameters.
        TypeError
            Hyperparameters of the wrong type.
        """
        self._check_hyper()
        X = as_array("X", X, ndim=2)
        Y = as_array("Y", Y, ndim=(1, 2))
        n, d = X.shape
        if Y.shape[0] != n:
            raise ValueError(f"Y must have as many rows as X ({n}), got shape {Y.shape}")
        if d == 0:
            raise ValueError(f"X must have at least one column, got shape {X.shape}")
        self._y1d = Y.ndim == 1
        Y2 = Y.reshape(n, -1)
        m = Y2.shape[1]
        if m == 0:
            raise ValueError(f"Y must have at least one column, got shape {Y.shape}")
        self._trend_code = TREND_CODES[self.trend] if isinstance(self.trend, str) else -1
        for attr in ("_p", "_state"):
            self.__dict__.pop(attr, None)

        x_std = X.std(axis=0)
        x_std[x_std == 0.0] = 1.0
        if self.normalize:
            x_shift, x_scale = X.mean(axis=0), x_std.copy()
        else:
            x_shift, x_scale = np.zeros(d), np.ones(d)
        Xs = np.ascontiguousarray((X - x_shift) / x_scale)
        B = self._basis(X, Xs)
        p = B.shape[1]
        if n <= p:
            raise ValueError(
                f"fit needs more samples than trend basis functions: got n={n} samples for "
                f"p={p} basis functions (trend={describe(self.trend)}, d={d})"
            )
        rank = np.linalg.matrix_rank(B)
        if rank < p:
            raise ValueError(
                f"the trend basis matrix has rank {rank} < p={p}: the inputs do not determine "
                "the trend (too few distinct points, or collinear basis functions)"
            )
        if self.normalize:
            y_shift = Y2.mean(axis=0) if self._trend_code >= 0 else np.zeros(m)
            y_scale = Y2.std(axis=0)
            y_scale[y_scale == 0.0] = 1.0
        else:
            y_shift, y_scale = np.zeros(m), np.ones(m)
        Ys = (Y2 - y_shift) / y_scale

        # hyperparameter starts and bounds in scaled units (omega_s = omega_orig * x_scale^2)
        to_s = x_scale**2
        std_to_s = to_s / x_std**2  # standardised -> scaled
        if self.theta_bounds is None:
            lo = _DEFAULT_THETA_BOUNDS[0] * std_to_s
            hi = _DEFAULT_THETA_BOUNDS[1] * std_to_s
        else:
            lo_o, hi_o = _check_pair("theta_bounds", self.theta_bounds, None)
            lo, hi = lo_o * to_s, hi_o * to_s
        if self.theta0 is None:
            omega0 = np.clip(_DEFAULT_THETA0 * std_to_s, lo, hi)
        else:
            t0 = self.theta0
            if np.ndim(t0) == 0:
                t0 = np.full(d, check_real("theta0", t0, low=0.0, low_inclusive=False))
            t0 = as_array("theta0", t0, shape=(d,))
            if np.any(t0 <= 0):
                raise ValueError(f"theta0 must be > 0, got {t0}")
            omega0 = t0 * to_s
            if self.optimize and np.any((omega0 < lo * (1 - 1e-12)) | (omega0 > hi * (1 + 1e-12))):
                raise ValueError(
                    f"theta0 must lie within theta_bounds, got theta0={t0} and bounds "
                    f"{(lo / to_s).tolist()} .. {(hi / to_s).tolist()}"
                )
            omega0 = np.clip(omega0, lo, hi) if self.optimize else omega0
        estimate = isinstance(self.nugget, str)
        if estimate:
            nlo, nhi = _check_pair("nugget_bounds", self.nugget_bounds, None)
            lam0 = float(np.clip(_DEFAULT_NUGGET0, nlo, nhi))
        else:
            nlo = nhi = lam0 = float(self.nugget)

        rng = np.random.default_rng(self.random_state)
        log_lo = np.log(np.append(lo, max(nlo, 1e-300)))
        log_hi = np.log(np.append(hi, max(nhi, 1e-300)))
        starts = [np.log(np.append(omega0, max(lam0, 1e-300)))]
        if self.optimize:
            for _ in range(int(self.n_restarts)):
                starts.append(rng.uniform(log_lo, log_hi))
        bounds = list(zip(log_lo, log_hi))

        self._Xs, self._x_shift, self._x_scale = Xs, x_shift, x_scale
        self._y_shift, self._y_scale, self._B, self._Ys = y_shift, y_scale, B, Ys
        self._p = p
        omega, lam = np.empty((m, d)), np.empty(m)
        with _blas_threads():
            for j in range(m):
                omega[j], lam[j] = self._fit_output(Xs, B, Ys[:, j], starts, bounds, estimate, j)
            self.X_train_, self.y_train_ = X.copy(), Y2.copy()
            self.n_features_in_, self.n_outputs_ = d, m
            self._finalize(omega, lam)
        return self

    def _fit_output(self, Xs, B, ys, starts, bounds, estimate, j):
        """Optimise (omega, lambda) of one output; returns them in scaled units."""
        d = Xs.shape[1]
        x0 = starts[0]
        f0 = _Factor(Xs, B, ys, np.exp(x0[:d]), float(np.exp(x0[d])) if estimate else
                     float(self.nugget))
        if f0.sigma2 <= 1e-24 * max(float(ys @ ys) / ys.size, 1e-300):
            warnings.warn(
                f"output {j}: the trend reproduces the data exactly (e.g. constant targets); "
                "hyperparameters are not optimised and the predictive std is 0",
                RuntimeWarning,
                stacklevel=3,
            )
            return np.exp(x0[:d]), f0.lam
        if not self.optimize:
            return np.exp(x0[:d]), f0.lam
        fixed_lam = None if estimate else float(self.nugget)
        nvar = d + 1 if estimate else d

        def objective(phi):
            omega = np.exp(phi[:d])
            lam = float(np.exp(phi[d])) if estimate else fixed_lam
            try:
                fac = _Factor(Xs, B, ys, omega, lam)
            except np.linalg.LinAlgError:
                return 1e300, np.zeros(nvar)
            ll = fac.loglik()
            if not np.isfinite(ll):
                return 1e300, np.zeros(nvar)
            g = fac.gradient(Xs, omega)
            return -ll, -g[:nvar]

        best_x, best_f = None, np.inf
        for x in starts:
            res = optimize.minimize(objective, x[:nvar], jac=True, method="L-BFGS-B",
                                    bounds=bounds[:nvar], options={"maxiter": 500})
            if res.fun < best_f:
                best_x, best_f = res.x, res.fun
        omega = np.exp(best_x[:d])
        lam = float(np.exp(best_x[d])) if estimate else fixed_lam
        return omega, lam

    def _finalize(self, omega_s, lam) -> None:
        """Factorise every output at its final hyperparameters and set the public attributes."""
        Xs, B, m = self._Xs, self._B, self._Ys.shape[1]
        n = Xs.shape[0]
        p = B.shape[1]
        chol, ft, gchol = np.empty((m, n, n)), np.empty((m, n, p)), np.empty((m, p, p))
        alpha, beta = np.empty((m, n)), np.empty((m, p))
        sigma2_s, lam_eff, jitter, ll = np.empty(m), np.empty(m), np.empty(m), np.empty(m)
        for j in range(m):
            try:
                fac = _Factor(Xs, B, self._Ys[:, j], omega_s[j], float(lam[j]))
            except np.linalg.LinAlgError as exc:
                raise ValueError(
                    f"output {j}: {exc}. The inputs may contain duplicates or the correlation "
                    "is too long-ranged; use nugget='estimate', a larger nugget or smaller "
                    "theta_bounds"
                ) from None
            if fac.jitter > 0.0:
                warnings.warn(
                    f"output {j}: Cholesky factorisation of R + lambda I failed at "
                    f"lambda={lam[j]:g}; added jitter {fac.jitter:g} to the diagonal. The inputs "
                    "may contain (near-)duplicates or the correlation is too long-ranged; "
                    "consider nugget='estimate', a larger nugget or smaller theta_bounds.",
                    RuntimeWarning,
                    stacklevel=3,
                )
            chol[j] = fac.L
            ft[j], gchol[j], beta[j] = fac.Ft, fac.G, fac.beta
            alpha[j] = fac.alpha()
            sigma2_s[j] = fac.sigma2
            lam_eff[j], jitter[j] = fac.lam + fac.jitter, fac.jitter
            ll[j] = fac.loglik()
        degenerate = ~np.isfinite(ll)
        sigma2_s[degenerate] = 0.0
        self._omega_s, self._lam = omega_s, lam_eff
        self._chol, self._ft, self._gchol = chol, ft, gchol
        self._alpha, self._beta, self._sigma2_s = alpha, beta, sigma2_s

        single = self._y1d
        theta = omega_s / self._x_scale**2
        mu = np.stack([self._mu_original(beta[j], j) for j in range(m)])
        ll_orig = ll - n * np.log(self._y_scale)
        self.theta_ = theta[0].copy() if single else theta
        self.nugget_ = float(lam_eff[0]) if single else lam_eff.copy()
        self.jitter_ = float(jitter[0]) if single else jitter
        self.mu_ = mu[0].copy() if single else mu
        s2 = sigma2_s * self._y_scale**2
        self.sigma2_ = float(s2[0]) if single else s2
        self.log_likelihood_ = float(ll_orig[0]) if single else ll_orig

    def _mu_original(self, beta_s: np.ndarray, j: int) -> np.ndarray:
        """Trend coefficients of output ``j`` in original units (see ``mu_``)."""
        ysh, ysc = self._y_shift[j], self._y_scale[j]
        if self._trend_code < 0:
            return ysc * beta_s
        c, s = self._x_shift, self._x_scale
        d = c.size
        mu = np.zeros_like(beta_s)
        mu[0] = beta_s[0]
        if self._trend_code >= 1:
            mu[1 : 1 + d] = beta_s[1 : 1 + d] / s
            mu[0] -= float(np.sum(beta_s[1 : 1 + d] * c / s))
        if self._trend_code == 2:
            col = 1 + d
            for a in range(d):
                for b in range(a, d):
                    q = beta_s[col] / (s[a] * s[b])
                    mu[col] = q
                    mu[1 + a] -= q * c[b]
                    mu[1 + b] -= q * c[a]
                    mu[0] += q * c[a] * c[b]
                    col += 1
        mu *= ysc
        mu[0] += ysh
        return mu

    # ------------------------------------------------------------------ likelihood
    def _check_fitted(self) -> None:
        if not hasattr(self, "theta_"):
            raise ValueError("this UniversalKriging instance is not fitted yet; call fit(X, Y)")

    def log_likelihood(self, theta, nugget, output: int = 0, return_gradient: bool = False):
        """Concentrated log-likelihood of the training data at given hyperparameters.

        Returns ``l = -n/2 log sigma2_hat - 1/2 log|K| - n/2 (1 + log 2 pi)`` with ``mu`` and
        ``sigma2`` at their closed-form optima (eq. 10 with the nugget), in ORIGINAL units: it is
        the maximised Gaussian log-density of the training outputs, and is what ``fit``
        maximises (up to the constant ``-n log y_scale`` of the internal scaling).

        Parameters
        ----------
        theta : float or array-like of shape (d,)
            Omega diagonal in original input units (> 0).
        nugget : float >= 0
            Nugget ``lambda``. If ``R + lambda I`` cannot be factorised, jitter is added silently
            (as during the optimisation).
        output : int, default 0
            Which output column of the training data.
        return_gradient : bool, default False
            Also return the gradient with respect to ``[log omega_1 .. log omega_d, log lambda]``.

        Returns
        -------
        value : float
        gradient : ndarray of shape (d + 1,)
            Only with ``return_gradient``.
        """
        self._check_fitted()
        d, m = self.n_features_in_, self.n_outputs_
        if np.ndim(theta) == 0:
            theta = np.full(d, check_real("theta", theta, low=0.0, low_inclusive=False))
        theta = as_array("theta", theta, shape=(d,))
        if np.any(theta <= 0):
            raise ValueError(f"theta must be > 0, got {theta}")
        lam = check_real("nugget", nugget, low=0.0)
        j = check_int("output", output, low=0)
        if j >= m:
            raise ValueError(f"output must be < n_outputs_={m}, got {j}")
        omega_s = theta * self._x_scale**2
        with _blas_threads():
            fac = _Factor(self._Xs, self._B, self._Ys[:, j], omega_s, lam)
            value = fac.loglik() - self._Ys.shape[0] * math.log(self._y_scale[j])
            if return_gradient:
                return value, fac.gradient(self._Xs, omega_s)
        return value

    # ------------------------------------------------------------------ prediction
    def predict(self, X, return_std: bool = False, return_cov: bool = False,
                include_noise: bool = False):
        """Predictive mean (eq. 11) and, optionally, std or covariance (eq. 12).

        Parameters
        ----------
        X : array-like of shape (n*, d)
            Query points in original input units.
        return_std : bool, default False
            Return the predictive standard deviation.
        return_cov : bool, default False
            Return the predictive covariance (not together with ``return_std``).
        include_noise : bool, default False
            Add the observation noise ``sigma2_ * nugget_`` (predicting a new noisy sample instead
            of the latent function).

        Returns
        -------
        mean : ndarray of shape (n*,) or (n*, m)
            (n*,) for a model fitted with 1-D ``Y``, in original output units.
        std : ndarray of shape (n*,) or (n*, m)
            Only with ``return_std``.
        cov : ndarray of shape (n*, n*) or (n*, n*, m)
            Only with ``return_cov``; in output units squared.
        """
        self._check_fitted()
        if return_std and return_cov:
            raise ValueError("return_std and return_cov cannot both be True")
        for name, v in (("return_std", return_std), ("return_cov", return_cov),
                        ("include_noise", include_noise)):
            if not _is_bool(v):
                raise TypeError(f"{name} must be a bool, got {describe(v)}")
        d = self.n_features_in_
        X = as_array("X", X, ndim=2)
        if X.shape[1] != d:
            raise ValueError(f"X must have shape (n, {d}), got {X.shape}")
        Zs = np.ascontiguousarray((X - self._x_shift) / self._x_scale)
        bst = self._basis(X, Zs)
        ns, m = X.shape[0], self.n_outputs_
        mean = np.empty((ns, m))
        std = np.empty((ns, m)) if return_std else None
        cov = np.empty((ns, ns, m)) if return_cov else None
        r = np.empty((ns, self._Xs.shape[0]))
        with _blas_threads():
            for j in range(m):
                corr_cross(Zs, self._Xs, self._omega_s[j], r)
                mean[:, j] = bst @ self._beta[j] + r @ self._alpha[j]
                if not (return_std or return_cov):
                    continue
                V = linalg.solve_triangular(self._chol[j], r.T, lower=True, check_finite=False)
                W = linalg.solve_triangular(self._gchol[j], self._ft[j].T @ V - bst.T, lower=True,
                                            check_finite=False)
                noise = self._lam[j] if include_noise else 0.0
                s2 = self._sigma2_s[j] * self._y_scale[j] ** 2
                if return_std:
                    var = 1.0 + noise - np.einsum("ij,ij->j", V, V) + np.einsum("ij,ij->j", W, W)
                    std[:, j] = np.sqrt(np.maximum(var, 0.0) * s2)
                else:
                    kss = np.empty((ns, ns))
                    corr_matrix(Zs, self._omega_s[j], kss)
                    c = kss - V.T @ V + W.T @ W
                    c.flat[:: ns + 1] += noise
                    cov[:, :, j] = s2 * c
        mean = self._y_shift + self._y_scale * mean
        if self._y1d:
            mean = mean[:, 0]
            std = std[:, 0] if std is not None else None
            cov = cov[:, :, 0] if cov is not None else None
        if return_std:
            return mean, std
        if return_cov:
            return mean, cov
        return mean

    # ------------------------------------------------------------------ compiled predictors
    def compiled_arrays(self) -> tuple:
        """Arrays for :func:`rehabgp.gp.fast.predict_mean_point`, in its argument order.

        Returns
        -------
        arrays : tuple
            ``(Xs, x_shift, x_scale, omega, alpha, beta, trend_code, y_shift, y_scale)``:
            Xs (n, d) scaled training inputs; x_shift, x_scale (d,); omega (m, d) in scaled
            units; alpha (m, n); beta (m, p) scaled-unit trend coefficients; trend_code int;
            y_shift, y_scale (m,). All float64 C-contiguous copies except ``trend_code``.

        Raises
        ------
        ValueError
            Model not fitted, or fitted with a callable trend (not compilable).
        """
        self._check_fitted()
        if self._trend_code < 0:
            raise ValueError("compiled_arrays() needs a named trend ('constant', 'linear' or "
                             "'quadratic'); a callable trend cannot be compiled")
        c = np.ascontiguousarray
        return (c(self._Xs.copy()), c(self._x_shift.copy()), c(self._x_scale.copy()),
                c(self._omega_s.copy()), c(self._alpha.copy()), c(self._beta.copy()),
                int(self._trend_code), c(self._y_shift.copy()), c(self._y_scale.copy()))

    def compiled_std_arrays(self) -> tuple:
        """Extra arrays for :func:`rehabgp.gp.fast.predict_point` (after ``compiled_arrays()``).

        Returns
        -------
        arrays : tuple
            ``(chol, ft, gchol, sigma2, nugget)``: chol (m, n, n) lower Cholesky factor of K;
            ft (m, n, p) ``L^-1 B``; gchol (m, p, p) lower ``G`` with ``G G^T = B^T K^-1 B``;
            sigma2 (m,) in scaled output units; nugget (m,). Float64 C-contiguous copies.
        """
        self.compiled_arrays()  # same checks
        c = np.ascontiguousarray
        return (c(self._chol.copy()), c(self._ft.copy()), c(self._gchol.copy()),
                c(self._sigma2_s.copy()), c(self._lam.copy()))

    def fast_predictor(self) -> FastPredictor:
        """A :class:`rehabgp.gp.fast.FastPredictor` calling the compiled single-point code."""
        return FastPredictor(self.compiled_arrays(), self.compiled_std_arrays(), self._y1d)

    # ------------------------------------------------------------------ persistence
    def save(self, path) -> None:
        """Save the fitted model to ``path`` (npz, exactly that name), atomically.

        The file holds a format name and version, the constructor arguments, the training data,
        the scaling and the fitted hyperparameters; the factorisations are recomputed on load
        (and the stored log-likelihood re-checked). A ``numpy.random.Generator`` random_state is
        stored as None. The file is written to a temporary file in the same folder, then moved
        into place with ``os.replace``.

        Parameters
        ----------
        path : str or os.PathLike
            Destination (no extension is added).

        Raises
        ------
        ValueError
            Unfitted model or callable trend (not serialisable).
        """
        self._check_fitted()
        if self._trend_code < 0:
            raise ValueError("save() needs a named trend; a callable trend cannot be saved")
        rs = self.random_state
        data = {
            "format": np.array(FORMAT_NAME),
            "format_version": np.array(FORMAT_VERSION),
            "trend": np.array(self.trend),
            "theta0": np.array(np.nan if self.theta0 is None else self.theta0, dtype=float),
            "theta_bounds": np.array(np.nan if self.theta_bounds is None else self.theta_bounds,
                                     dtype=float),
            "nugget": np.array(-1.0 if isinstance(self.nugget, str) else self.nugget, float),
            "nugget_bounds": np.array(self.nugget_bounds, dtype=float),
            "optimize": np.array(bool(self.optimize)),
            "n_restarts": np.array(int(self.n_restarts)),
            "normalize": np.array(bool(self.normalize)),
            "random_state": np.array(rs if isinstance(rs, Integral) else -1),
            "y1d": np.array(self._y1d),
            "X": self.X_train_, "Y": self.y_train_,
            "x_shift": self._x_shift, "x_scale": self._x_scale,
            "y_shift": self._y_shift, "y_scale": self._y_scale,
            "omega_s": self._omega_s, "lam": self._lam - np.atleast_1d(self.jitter_),
            "log_likelihood": np.atleast_1d(self.log_likelihood_),
        }
        path = os.fspath(path)
        folder = os.path.dirname(os.path.abspath(path))
        fd, tmp = tempfile.mkstemp(dir=folder, prefix=".tmp-", suffix=".npz")
        try:
            with os.fdopen(fd, "wb") as fh:
                np.savez(fh, **data)
                fh.flush()
                os.fsync(fh.fileno())
            os.replace(tmp, path)
        except BaseException:
            if os.path.exists(tmp):
                os.unlink(tmp)
            raise

    @classmethod
    def load(cls, path) -> UniversalKriging:
        """Load a model written by :meth:`save`.

        Parameters
        ----------
        path : str or os.PathLike

        Returns
        -------
        model : UniversalKriging
            Fitted; predictions identical to the saved model's.

        Raises
        ------
        ValueError
            The file is missing, truncated, not a rehabgp UniversalKriging file, of an unknown
            format version, or internally inconsistent.
        """
        path = os.fspath(path)
        try:
            with np.load(path, allow_pickle=False) as f:
                data = {k: f[k] for k in f.files}
        except (OSError, ValueError, EOFError, zipfile.BadZipFile) as exc:
            raise ValueError(f"cannot read a UniversalKriging model from {path!r}: {exc}") from None
        bad = f"{path!r} is not a valid {FORMAT_NAME} file"
        if "format" not in data or str(data["format"]) != FORMAT_NAME:
            raise ValueError(f"{bad} (missing or foreign 'format' field)")
        version = int(data.get("format_version", -1))
        if version != FORMAT_VERSION:
            raise ValueError(f"{bad}: format_version {version} is not supported "
                             f"(expected {FORMAT_VERSION})")
        try:
            model = cls._from_data(data)
        except (KeyError, ValueError, TypeError, IndexError) as exc:
            raise ValueError(f"{bad}: {exc}") from None
        return model

    @classmethod
    def _from_data(cls, data: dict) -> UniversalKriging:
        theta0 = data["theta0"]
        tb = data["theta_bounds"]
        nug = float(data["nugget"])
        rs = int(data["random_state"])
        model = cls(
            trend=str(data["trend"]),
            theta0=None if np.all(np.isnan(theta0)) else (float(theta0) if theta0.ndim == 0
                                                           else theta0.copy()),
            theta_bounds=None if np.all(np.isnan(tb)) else tuple(float(v) for v in tb),
            nugget="estimate" if nug < 0 else nug,
            nugget_bounds=tuple(float(v) for v in data["nugget_bounds"]),
            optimize=bool(data["optimize"]),
            n_restarts=int(data["n_restarts"]),
            normalize=bool(data["normalize"]),
            random_state=None if rs < 0 else rs,
        )
        model._check_hyper()
        X = as_array("X", data["X"], ndim=2)
        Y = as_array("Y", data["Y"], ndim=2)
        n, d = X.shape
        m = Y.shape[1]
        shapes = {"Y": (n, m), "x_shift": (d,), "x_scale": (d,), "y_shift": (m,),
                  "y_scale": (m,), "omega_s": (m, d), "lam": (m,), "log_likelihood": (m,)}
        arr = {k: as_array(k, data[k], shape=s, allow_nonfinite=k == "log_likelihood")
               for k, s in shapes.items()}
        if np.any(arr["x_scale"] <= 0) or np.any(arr["y_scale"] <= 0):
            raise ValueError("scales must be > 0")
        model._y1d = bool(data["y1d"])
        model._trend_code = TREND_CODES[model.trend]
        model._x_shift, model._x_scale = arr["x_shift"], arr["x_scale"]
        model._y_shift, model._y_scale = arr["y_shift"], arr["y_scale"]
        model._Xs = np.ascontiguousarray((X - model._x_shift) / model._x_scale)
        model._B = polynomial_basis(model._Xs, model._trend_code)
        model._p = model._B.shape[1]
        model._Ys = (Y - model._y_shift) / model._y_scale
        model.X_train_, model.y_train_ = X, Y
        model.n_features_in_, model.n_outputs_ = d, m
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", RuntimeWarning)  # jitter, if any, was warned at fit
            model._finalize(arr["omega_s"], arr["lam"])
        ll_new = np.atleast_1d(model.log_likelihood_)
        ll_old = arr["log_likelihood"]
        if not np.allclose(ll_new, ll_old, rtol=1e-8, atol=1e-8, equal_nan=True):
            raise ValueError("stored log-likelihood does not match the stored data")
        return model
