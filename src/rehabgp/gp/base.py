"""What the exact and the sparse universal-kriging models share (SPEC section 5, eqs. 7-12).

Both are written as a kriging predictor on ``m`` centres (the training inputs, or inducing
points) with per-output arrays ``alpha, beta, L1, L2, c2, Ft, G, sigma2`` (see
:mod:`rehabgp.gp.point`), so prediction, the compiled point model, persistence and the
validation of inputs and hyperparameters live here once.
"""

from __future__ import annotations

import hashlib
import json
import warnings
from numbers import Integral

import numpy as np
from scipy import linalg, optimize

from .._io import FormatError, load_container, save_container
from .._validation import as_array, check_int, check_real, describe
from .factor import _blas_threads
from .kernels import corr_cross, corr_sym
from .point import PointModel, point_mean, point_mean_std, point_workspace
from .trend import TREND_CODES, mu_original, polynomial_basis

__all__ = ["MEMORY_LIMIT", "FastPredictor", "KrigingBase", "check_pair"]

#: default limit on the memory a fit or a ``return_cov`` prediction may need (bytes); override
#: per model with ``memory_limit=``
MEMORY_LIMIT = 2 * 1024**3
#: default bounds and start of omega, in standardised input units (per-dimension std = 1)
DEFAULT_OMEGA_BOUNDS = (1e-5, 1e3)
DEFAULT_OMEGA0 = 0.5
DEFAULT_NUGGET0 = 1e-2
#: before the full-data refinement of a subsample optimum, every omega is raised to at least this
#: fraction of its start (see ``KrigingBase._refine``)
OMEGA_FLOOR = 0.1
#: default lower nugget bound: 100 machine epsilons (SMT's fixed nugget); noise-free data have
#: their likelihood maximum at lambda -> 0, so a larger bound would cap the likelihood
DEFAULT_NUGGET_BOUNDS = (100.0 * np.finfo(float).eps, 10.0)
_COMMON = ("trend", "omega0", "omega_bounds", "nugget", "nugget_bounds", "optimize",
           "n_restarts", "normalize", "random_state", "memory_limit")


def _is_bool(x) -> bool:
    return isinstance(x, bool | np.bool_)


def check_pair(name: str, value, default):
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


def _gib(nbytes: float) -> str:
    return f"{nbytes / 1024**3:.2f} GiB"


class KrigingBase:
    """Shared estimator machinery; see :class:`rehabgp.gp.UniversalKriging` for the API."""

    _PARAMS: tuple = _COMMON
    _FORMAT = ""
    _FORMAT_VERSION = 3
    #: L-BFGS-B's relative-reduction stopping tolerance (scipy's default)
    _FTOL = 2.220446049250313e-09

    def __init__(self, *, trend, omega0, omega_bounds, nugget, nugget_bounds, optimize,
                 n_restarts, normalize, random_state, memory_limit) -> None:
        self.trend = trend
        self.omega0 = omega0
        self.omega_bounds = omega_bounds
        self.nugget = nugget
        self.nugget_bounds = nugget_bounds
        self.optimize = optimize
        self.n_restarts = n_restarts
        self.normalize = normalize
        self.random_state = random_state
        self.memory_limit = memory_limit

    # ------------------------------------------------------------------ parameters
    def get_params(self) -> dict:
        """Constructor arguments as a dict (sklearn style)."""
        return {k: getattr(self, k) for k in self._PARAMS}

    def __repr__(self) -> str:
        args = ", ".join(f"{k}={v!r}" for k, v in self.get_params().items())
        return f"{type(self).__name__}({args})"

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
        check_pair("nugget_bounds", self.nugget_bounds, None)
        check_pair("omega_bounds", self.omega_bounds, None)
        for name in ("optimize", "normalize"):
            if not _is_bool(getattr(self, name)):
                raise TypeError(f"{name} must be a bool, got {describe(getattr(self, name))}")
        check_int("n_restarts", self.n_restarts, low=0)
        rs = self.random_state
        if rs is not None and not isinstance(rs, np.random.Generator):
            check_int("random_state", rs, low=0)
        if self.memory_limit is not None:
            check_real("memory_limit", self.memory_limit, low=0.0, low_inclusive=False)

    def _limit(self) -> float:
        return MEMORY_LIMIT if self.memory_limit is None else float(self.memory_limit)

    def _check_memory(self, what: str, n: int, nbytes: float) -> None:
        limit = self._limit()
        if nbytes > limit:
            raise ValueError(
                f"{what} with n={n} would need about {_gib(nbytes)} of memory, more than the "
                f"limit of {_gib(limit)} (memory_limit, default rehabgp.gp.base.MEMORY_LIMIT); "
                "use the sparse model (SparseUniversalKriging, or make_gp(method='sparse')) or "
                "raise memory_limit"
            )

    def _check_fitted(self) -> None:
        if not hasattr(self, "omega_"):
            raise ValueError(f"this {type(self).__name__} instance is not fitted yet; "
                             "call fit(X, Y)")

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

    # ------------------------------------------------------------------ fit preparation
    def _check_data(self, X, Y):
        X = as_array("X", X, ndim=2)
        Y = as_array("Y", Y, ndim=(1, 2))
        n, d = X.shape
        if Y.shape[0] != n:
            raise ValueError(f"Y must have as many rows as X ({n}), got shape {Y.shape}")
        if d == 0:
            raise ValueError(f"X must have at least one column, got shape {X.shape}")
        if Y.ndim == 2 and Y.shape[1] == 0:
            raise ValueError(f"Y must have at least one column, got shape {Y.shape}")
        return X, Y

    def _prepare(self, X, Y):
        """Validate, scale and set the data state; returns (starts, bounds, estimate)."""
        self._check_hyper()
        X, Y = self._check_data(X, Y)
        n, d = X.shape
        self._y1d = Y.ndim == 1
        Y2 = Y.reshape(n, -1)
        m = Y2.shape[1]
        self._trend_code = TREND_CODES[self.trend] if isinstance(self.trend, str) else -1
        self.__dict__.pop("_p", None)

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

        # hyperparameter starts and bounds in scaled units (omega_s = omega_orig * x_scale^2)
        to_s = x_scale**2
        std_to_s = to_s / x_std**2  # standardised -> scaled
        if self.omega_bounds is None:
            lo = DEFAULT_OMEGA_BOUNDS[0] * std_to_s
            hi = DEFAULT_OMEGA_BOUNDS[1] * std_to_s
        else:
            lo_o, hi_o = check_pair("omega_bounds", self.omega_bounds, None)
            lo, hi = lo_o * to_s, hi_o * to_s
        if self.omega0 is None:
            omega0 = np.clip(DEFAULT_OMEGA0 * std_to_s, lo, hi)
        else:
            t0 = self.omega0
            if np.ndim(t0) == 0:
                t0 = np.full(d, check_real("omega0", t0, low=0.0, low_inclusive=False))
            t0 = as_array("omega0", t0, shape=(d,))
            if np.any(t0 <= 0):
                raise ValueError(f"omega0 must be > 0, got {t0}")
            omega0 = t0 * to_s
            if self.optimize and np.any((omega0 < lo * (1 - 1e-12)) | (omega0 > hi * (1 + 1e-12))):
                raise ValueError(
                    f"omega0 must lie within omega_bounds, got omega0={t0} and bounds "
                    f"{(lo / to_s).tolist()} .. {(hi / to_s).tolist()}"
                )
            omega0 = np.clip(omega0, lo, hi) if self.optimize else omega0
        estimate = isinstance(self.nugget, str)
        if estimate:
            nlo, nhi = check_pair("nugget_bounds", self.nugget_bounds, None)
            lam0 = float(np.clip(DEFAULT_NUGGET0, nlo, nhi))
        else:
            nlo = nhi = lam0 = float(self.nugget)

        rng = np.random.default_rng(self.random_state)
        log_lo = np.log(np.append(lo, max(nlo, 1e-300)))
        log_hi = np.log(np.append(hi, max(nhi, 1e-300)))
        starts = [np.log(np.append(omega0, max(lam0, 1e-300)))]
        if self.optimize:
            for _ in range(int(self.n_restarts)):
                starts.append(rng.uniform(log_lo, log_hi))
        self._rng = rng
        self._set_data(X, Y2, x_shift, x_scale, y_shift, y_scale)
        return starts, list(zip(log_lo, log_hi)), estimate

    def _set_data(self, X, Y2, x_shift, x_scale, y_shift, y_scale) -> None:
        self._x_shift, self._x_scale = x_shift, x_scale
        self._y_shift, self._y_scale = y_shift, y_scale
        self._Xs = np.ascontiguousarray((X - x_shift) / x_scale)
        self._B = self._basis(X, self._Xs)
        self._p = self._B.shape[1]
        self._Ys = (Y2 - y_shift) / y_scale
        self.X_train_, self.y_train_ = X.copy(), Y2.copy()
        self.n_features_in_, self.n_outputs_ = X.shape[1], Y2.shape[1]

    def _fit_outputs(self, starts, bounds, estimate) -> None:
        """Optimise every output (restarts on a subsample, see ``restart_subsample``), then
        factorise at the optimum; ``self._work`` holds reused buffers during the fit."""
        n, m = self._Ys.shape
        sub, rs = None, self.restart_subsample
        if self.optimize and rs is not None and n > rs:
            sub = np.sort(self._rng.choice(n, rs, replace=False))
        omega, lam = np.empty((m, self._Xs.shape[1])), np.empty(m)
        self._work = {}
        try:
            with _blas_threads():
                for j in range(m):
                    omega[j], lam[j] = self._optimize_output(j, starts, bounds, estimate, sub)
                self._finalize(omega, lam)
        finally:
            del self._work

    def _objective(self, phi, j, idx, estimate, fixed_lam, gradient=True):
        """Negative log-likelihood (or bound) and gradient at ``phi = log [omega, lambda]``.

        ``idx``: the subsample to evaluate on (None: all data); the subclass's
        ``_evaluate(X, B, ys, omega, lam, full, gradient)`` returns ``(value, gradient or
        None)``. With ``gradient=False`` the gradient is not computed and None is returned.
        """
        d = self._Xs.shape[1]
        X, B, ys = self._Xs, self._B, self._Ys[:, j]
        if idx is not None:
            X, B, ys = np.ascontiguousarray(X[idx]), B[idx], ys[idx]
        lam = float(np.exp(phi[d])) if estimate else fixed_lam
        failed = (1e300, np.zeros(d + 1) if gradient else None)
        try:
            value, g = self._evaluate(X, B, ys, np.exp(phi[:d]), lam, idx is None, gradient)
        except np.linalg.LinAlgError:
            return failed
        if not np.isfinite(value) or (gradient and g is None):
            return failed
        return -value, (-g if gradient else None)

    def _optimize_output(self, j, starts, bounds, estimate, subsample=None):
        """Multi-start L-BFGS-B of :meth:`_objective` for output ``j``.

        With ``subsample`` (an index array) every start runs on those samples and only the best
        optimum is refined on all data (:meth:`_refine`). Returns ``(omega, lam)`` in scaled
        units.
        """
        d = self._Xs.shape[1]
        x0 = starts[0]
        fixed_lam = None if estimate else float(self.nugget)
        lam0 = float(np.exp(x0[d])) if estimate else fixed_lam
        ys = self._Ys[:, j]
        if self._sigma2_at(j, np.exp(x0[:d]), lam0) <= 1e-24 * max(float(ys @ ys) / ys.size,
                                                                   1e-300):
            warnings.warn(
                f"output {j}: the trend reproduces the data exactly (e.g. constant targets); "
                "hyperparameters are not optimised and the predictive std is 0",
                RuntimeWarning,
                stacklevel=4,
            )
            return np.exp(x0[:d]), lam0
        if not self.optimize:
            return np.exp(x0[:d]), lam0
        nvar = d + 1 if estimate else d

        def run(x, idx):
            def fun(phi):
                f, g = self._objective(phi, j, idx, estimate, fixed_lam)
                return f, g[:nvar]

            return optimize.minimize(fun, x[:nvar], jac=True, method="L-BFGS-B",
                                     bounds=bounds[:nvar],
                                     options={"maxiter": 500, "ftol": self._FTOL})

        best = min((run(x, subsample) for x in starts), key=lambda r: r.fun)
        if subsample is not None:
            best = self._refine(best.x, x0[:nvar], bounds[:nvar], lambda x: run(x, None),
                                lambda x: self._objective(x, j, None, estimate, fixed_lam,
                                                              gradient=False)[0])
        omega = np.exp(best.x[:d])
        lam = float(np.exp(best.x[d])) if estimate else fixed_lam
        return omega, lam

    def _weights(self) -> np.ndarray:
        """``alpha`` (n_out, m), the weights of the correlations in the mean (eq. 11)."""
        return self._alpha

    def _refine(self, x, x0, bounds, refine, value):
        """Refine the best subsample optimum ``x`` (log hyperparameters) on all data.

        A subsample can nearly drop an input that matters weakly (omega -> 0), and the
        full-data refinement cannot leave that plateau: the gradient in ``log omega`` vanishes
        with ``omega`` (measured: d = 4, n = 1500-5000, one input at 0.2-0.7 % of its start,
        RMSE twice the right optimum's, exact and sparse model alike). So the refinement starts
        from ``x`` with every omega raised to at least ``OMEGA_FLOOR`` times its start ``x0``
        (the likelihood lowers it again if the input does not matter), and from ``x`` as found
        too only when its value, unrefined, already beats the refined raised start.
        ``refine(x)`` runs L-BFGS-B on all data, ``value(x)`` is the full-data objective (to
        minimise); ``bounds`` are the log bounds. Returns the best ``OptimizeResult``.
        """
        d = self._Xs.shape[1]
        raised = x.copy()
        hi = np.array([b[1] for b in bounds[:d]])
        raised[:d] = np.minimum(np.maximum(x[:d], x0[:d] + np.log(OMEGA_FLOOR)), hi)
        best = refine(raised)
        if np.any(raised != x) and value(x) < best.fun:
            best = min(best, refine(x), key=lambda r: r.fun)
        return best

    def _set_outputs(self, omega_s, lam, jitter, ll, arrays, fitted=None) -> None:
        """Store the hyperparameters, the per-output prediction arrays and the fitted attributes.

        ``arrays``, ``ll`` and ``fitted`` as :meth:`_set_arrays`.
        """
        self._omega_s, self._lam, self._jitter = omega_s, lam, jitter
        if fitted is None:
            out = self._out
            self.omega_ = out(omega_s / self._x_scale**2)
            self.nugget_, self.jitter_ = out(lam.copy()), out(jitter)
        else:
            self.omega_, self.nugget_, self.jitter_ = (fitted[k] for k in
                                                       ("omega_", "nugget_", "jitter_"))
        self._set_arrays(ll, arrays, fitted)

    def _out(self, a):
        """A per-output array as reported: its first entry for a model fitted with 1-D ``Y``."""
        return (float(a[0]) if a.ndim == 1 else a[0].copy()) if self._y1d else a

    def _set_arrays(self, ll, arrays, fitted=None) -> None:
        """Store the prediction arrays and the attributes that change with the data.

        ``arrays = (alpha, beta, L1, L2, c2, Ft, G, sigma2)`` in scaled units (``alpha`` may be
        None when the subclass computes it lazily in :meth:`_weights`); ``ll`` (n_out,) the
        scaled log-likelihood (``inf`` marks a degenerate output, whose ``sigma2`` becomes 0).
        ``fitted``: the stored fitted attributes and ``sigma2_s`` of a loaded model, taken as
        they are instead of being derived (``ll`` and ``arrays[-1]`` are then unused).
        """
        (self._alpha, self._beta, self._L1, self._L2, self._c2, self._ft, self._gchol,
         sigma2_s) = arrays
        if fitted is not None:
            self._sigma2_s = fitted["sigma2_s"]
            self.mu_, self.sigma2_, self.log_likelihood_ = (fitted[k] for k in
                                                            ("mu_", "sigma2_", "log_likelihood_"))
            return
        sigma2_s[~np.isfinite(ll)] = 0.0
        self._sigma2_s = sigma2_s
        n = self._Ys.shape[0]
        out = self._out
        self.mu_ = out(mu_original(self._beta, self._trend_code, self._x_shift, self._x_scale,
                                   self._y_shift, self._y_scale))
        self.sigma2_ = out(sigma2_s * self._y_scale**2)
        self.log_likelihood_ = out(ll - n * np.log(self._y_scale))

    # ------------------------------------------------------------------ prediction
    def _query(self, X):
        d = self.n_features_in_
        X = as_array("X", X, ndim=2)
        if X.shape[1] != d:
            raise ValueError(f"X must have shape (n, {d}), got {X.shape}")
        Zs = np.ascontiguousarray((X - self._x_shift) / self._x_scale)
        return X, Zs, self._basis(X, Zs)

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
            Return the predictive covariance (not together with ``return_std``). Its memory,
            about ``8 n*^2 (m + 1) + 16 n* n`` bytes, must stay below ``memory_limit``.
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
        X, Zs, bst = self._query(X)
        ns, m = X.shape[0], self.n_outputs_
        nc = self._centers.shape[0]
        if return_cov:
            self._check_memory("predict(return_cov=True)", ns,
                               8.0 * ns * ns * (m + 1) + 16.0 * ns * nc)
        mean = np.empty((ns, m))
        std = np.empty((ns, m)) if return_std else None
        cov = np.empty((ns, ns, m)) if return_cov else None
        r = np.empty((ns, nc))
        tri = linalg.solve_triangular
        alpha = self._weights()
        with _blas_threads():
            for j in range(m):
                corr_cross(Zs, self._centers, self._omega_s[j], r)
                mean[:, j] = bst @ self._beta[j] + r @ alpha[j]
                if not (return_std or return_cov):
                    continue
                V = tri(self._L1[j], r.T, lower=True, check_finite=False)
                V2 = tri(self._L2[j], V, lower=True, check_finite=False) if self._sparse else V
                W = tri(self._gchol[j], self._ft[j].T @ V2 - bst.T, lower=True,
                        check_finite=False)
                noise = self._lam[j] if include_noise else 0.0
                s2 = self._sigma2_s[j] * self._y_scale[j] ** 2
                c2 = self._c2[j]
                if return_std:
                    var = 1.0 + noise - np.einsum("ij,ij->j", V, V) + np.einsum("ij,ij->j", W, W)
                    if self._sparse:
                        var += c2 * np.einsum("ij,ij->j", V2, V2)
                    std[:, j] = np.sqrt(np.maximum(var, 0.0) * s2)
                else:
                    c = np.empty((ns, ns))
                    corr_sym(Zs, self._omega_s[j], noise, c, True)
                    c -= V.T @ V
                    c += W.T @ W
                    if self._sparse:
                        c += c2 * (V2.T @ V2)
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
    def _check_compilable(self, what: str) -> None:
        self._check_fitted()
        if self._trend_code < 0:
            raise ValueError(f"{what} needs a named trend ('constant', 'linear' or "
                             "'quadratic'); a callable trend cannot be compiled")

    def point_model(self, include_noise: bool = False) -> PointModel:
        """The fitted model as a :class:`rehabgp.gp.point.PointModel` (copies of the arrays).

        Parameters
        ----------
        include_noise : bool, default False
            Make :func:`~rehabgp.gp.point.point_mean_std` return the std of a new noisy sample
            (adds ``nugget_``) instead of the latent one.
        """
        self._check_compilable("point_model()")
        if not _is_bool(include_noise):
            raise TypeError(f"include_noise must be a bool, got {describe(include_noise)}")
        c = np.ascontiguousarray
        return PointModel(
            c(self._centers.copy()), c(self._x_shift.copy()), c(self._x_scale.copy()),
            c(self._omega_s.copy()), c(self._weights().copy()), c(self._beta.copy()),
            int(self._trend_code), c(self._y_shift.copy()), c(self._y_scale.copy()),
            c(self._L1.copy()), c(self._L2.copy()), c(self._c2.copy()), c(self._ft.copy()),
            c(self._gchol.copy()), c(self._sigma2_s.copy()),
            c(self._lam.copy()) if include_noise else np.zeros(self.n_outputs_),
            c(self._centers.T),
        )

    def compiled_arrays(self) -> tuple:
        """The first nine fields of :meth:`point_model`, for ``point.predict_mean_point``.

        Returns ``(centers, x_shift, x_scale, omega, alpha, beta, trend_code, y_shift,
        y_scale)`` (kept for the simulator until it takes a :class:`PointModel`).
        """
        return tuple(self.point_model()[:9])

    def fast_predictor(self) -> FastPredictor:
        """A :class:`FastPredictor` calling the compiled point functions from Python."""
        return FastPredictor(self.point_model(), self.point_model(include_noise=True),
                             self._y1d)

    # ------------------------------------------------------------------ persistence
    def _meta(self) -> dict:
        meta = {}
        for k in self._PARAMS:
            v = getattr(self, k)
            if isinstance(v, np.ndarray):
                v = v.tolist()
            elif isinstance(v, tuple):
                v = list(v)
            elif k == "random_state" and not (v is None or isinstance(v, Integral)):
                v = None  # a Generator is not serialisable
            elif isinstance(v, np.generic):
                v = v.item()
            meta[k] = v
        return {"params": meta, "y1d": bool(self._y1d)}

    def save(self, path, info: dict | None = None):
        """Save the fitted model to ``path`` (an npz container, exactly that name), atomically.

        The file (format version 3) holds the format name and version, the constructor
        arguments and every fitted array that :meth:`predict`, ``update`` and
        :meth:`point_model` use, as they are in memory (the data, the scaling, the
        hyperparameters, the factors and weights, the fitted attributes), with a SHA-256
        digest of them: :meth:`load` copies them back and recomputes nothing, so the loaded
        model predicts bit for bit what this one predicts, on any CPU. A
        ``numpy.random.Generator`` random_state is stored as None. Missing parent folders are
        created; the file is written to a temporary file in the same folder and moved into
        place.

        Parameters
        ----------
        path : str or Path
        info : dict, optional
            JSON-serialisable description of how the model is meant to be used, stored in the
            metadata and returned by :meth:`read_info` (the pipeline stores what
            :class:`rehabgp.Compensator` needs: the GP's input features, the nominal robot
            parameters and the confidence thresholds). Files without it stay readable.

        Raises
        ------
        ValueError
            Unfitted model, callable trend (not serialisable), or ``info`` not a JSON table.
        """
        self._check_fitted()
        if self._trend_code < 0:
            raise ValueError("save() needs a named trend; a callable trend cannot be saved")
        meta = self._meta()
        if info is not None:
            if not isinstance(info, dict):
                raise TypeError(f"info must be a dict, got {describe(info)}")
            try:
                meta["info"] = json.loads(json.dumps(info, allow_nan=False))
            except (TypeError, ValueError) as exc:
                raise ValueError(f"info must be JSON-serialisable: {exc}") from None
        arrays = self._state()
        meta["digest"] = _digest(meta, arrays)
        # stored, not deflated: factors are noise-like bits (deflate saved 4 % of 8 MB at
        # n = 1000 and took 30 times as long, 0.73 s against 0.024 s, measured)
        return save_container(path, self._FORMAT, self._FORMAT_VERSION, meta, arrays,
                              compress=False)

    @classmethod
    def read_info(cls, path) -> dict:
        """The ``info`` table stored by :meth:`save` (empty if none was given)."""
        meta = cls._read(path)[0]
        info = meta.get("info", {})
        if not isinstance(info, dict):
            raise FormatError(f"{path}: the stored info is not a table")
        return info

    @classmethod
    def load(cls, path):
        """Load a model written by :meth:`save` (any format version).

        Version 3 (this release): the stored arrays are checked (names, shapes, finiteness,
        digest) and copied back, nothing is recomputed. Versions 1 and 2 stored only the data,
        the scaling and the hyperparameters: the model is refactorised at those
        hyperparameters (as ``fit(optimize=False)`` would) and its log-likelihood checked
        against the stored one to within the round-off of a refactorisation (see
        ``_restore_refactorised``), so it predicts what the saved model predicted to
        round-off, not bit for bit.

        Raises
        ------
        rehabgp._io.FormatError
            (a ``ValueError``) The file is missing, corrupt, of another kind, of an unknown
            format version, or internally inconsistent.
        """
        meta, arrays, version = cls._read(path)
        need = cls._factor_bytes(arrays)
        if need > MAX_LOAD_FACTOR_BYTES:
            raise FormatError(
                f"{path}: rebuilding this model's factorisation needs {need / 2**30:.3g} GiB "
                f"(X of shape {np.shape(arrays.get('X'))}), more than load() allocates "
                f"({MAX_LOAD_FACTOR_BYTES / 2**30:g} GiB); a model this large is a forged "
                f"file or needs the sparse GP")
        try:
            params = {k: (tuple(v) if isinstance(v, list) and k.endswith("bounds") else v)
                      for k, v in meta["params"].items()}
            model = cls(**params)
            model._check_hyper()
            y1d = bool(meta["y1d"])
            if version >= 3:
                if meta.get("digest") != _digest(meta, arrays):
                    raise ValueError("the stored arrays do not match their digest (the file "
                                     "was altered after it was saved)")
                model._restore(arrays, y1d)
            else:
                model._restore_refactorised(arrays, y1d)
        except (KeyError, ValueError, TypeError, IndexError) as exc:
            raise FormatError(f"{path}: not a valid {cls._FORMAT} file: {exc}") from None
        return model

    @classmethod
    def _read(cls, path):
        """``(metadata, arrays, format_version)`` of a saved model."""
        return load_container(path, cls._FORMAT, cls._FORMAT_VERSION, with_version=True)

    # format 3: every fitted array, copied back by _restore
    def _state(self) -> dict:
        """Every fitted array (format 3): the shared ones here, the model's own from
        :meth:`_model_state`; the fitted attributes under their own names."""
        state = {"X": self.X_train_, "Y": self.y_train_, "Xs": self._Xs, "B": self._B,
                 "Ys": self._Ys, "x_shift": self._x_shift, "x_scale": self._x_scale,
                 "y_shift": self._y_shift, "y_scale": self._y_scale, "omega_s": self._omega_s,
                 "lam_s": self._lam, "jitter_s": self._jitter, "sigma2_s": self._sigma2_s}
        state.update({k: np.asarray(getattr(self, k)) for k in _FITTED})
        state.update(self._model_state())
        return state

    def _state_shapes(self, n, d, m, p, y1d, data) -> dict:
        """The shape of every array of :meth:`_state` (sizes from ``n, d, m, p`` and, for the
        model's own, from ``data``)."""
        one = (lambda *s: s) if y1d else (lambda *s: (m, *s))
        return {"X": (n, d), "Y": (n, m), "Xs": (n, d), "B": (n, p), "Ys": (n, m),
                "x_shift": (d,), "x_scale": (d,), "y_shift": (m,), "y_scale": (m,),
                "omega_s": (m, d), "lam_s": (m,), "jitter_s": (m,), "sigma2_s": (m,),
                "omega_": one(d), "nugget_": one(), "jitter_": one(), "mu_": one(p),
                "sigma2_": one(), "log_likelihood_": one(), **self._model_shapes(n, d, m, p, data)}

    @classmethod
    def _factor_bytes(cls, arrays: dict) -> int:
        """Bytes of the matrices :meth:`load` rebuilds from ``arrays``, known before it builds
        them: n x n per output for the exact model."""
        n, outputs = _rows(arrays, "X"), _cols(arrays, "Y")
        return 8 * outputs * n * n

    def _restore(self, data: dict, y1d: bool) -> None:
        """Copy back the arrays of :meth:`_state` after checking their names and shapes."""
        n, d = np.shape(data["X"]) if np.ndim(data["X"]) == 2 else (-1, -1)
        m = np.shape(data["Y"])[1] if np.ndim(data["Y"]) == 2 else -1
        p = np.shape(data["B"])[1] if np.ndim(data["B"]) == 2 else -1
        if min(n, d, m, p) < 1:
            raise ValueError("X, Y and B must be non-empty 2-D arrays")
        shapes = self._state_shapes(n, d, m, p, y1d, data)
        if set(data) != set(shapes):
            raise ValueError(f"arrays missing: {sorted(set(shapes) - set(data))}, unknown: "
                             f"{sorted(set(data) - set(shapes))}")
        arr = {k: np.require(as_array(k, data[k], shape=s,
                                      allow_nonfinite=k == "log_likelihood_"), requirements="C")
               for k, s in shapes.items()}
        if np.any(arr["x_scale"] <= 0) or np.any(arr["y_scale"] <= 0):
            raise ValueError("scales must be > 0")
        self._y1d = y1d
        self._trend_code = TREND_CODES[self.trend]
        if polynomial_basis(np.zeros((1, d)), self._trend_code).shape[1] != p:
            raise ValueError(f"B must have as many columns as the {self.trend} trend has "
                             f"basis functions for d={d}, got {p}")
        self._x_shift, self._x_scale = arr["x_shift"], arr["x_scale"]
        self._y_shift, self._y_scale = arr["y_shift"], arr["y_scale"]
        self._Xs, self._B, self._p, self._Ys = arr["Xs"], arr["B"], p, arr["Ys"]
        self.X_train_, self.y_train_ = arr["X"], arr["Y"]
        self.n_features_in_, self.n_outputs_ = d, m
        fitted = {k: float(arr[k]) if arr[k].ndim == 0 else arr[k] for k in _FITTED}
        fitted["sigma2_s"] = arr["sigma2_s"]
        self._restore_model(arr, fitted)

    # formats 1 and 2: data, scaling and hyperparameters only
    def _restore_refactorised(self, data: dict, y1d: bool) -> None:
        """Rebuild a format-1 or -2 model: refactorise at the stored hyperparameters.

        Those files hold the data, the scaling, the hyperparameters (the nugget without the
        jitter, which the factorisation finds again) and the log-likelihood, which is checked.
        """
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
        self._y1d = y1d
        self._trend_code = TREND_CODES[self.trend]
        self._set_data(X, Y, arr["x_shift"], arr["x_scale"], arr["y_shift"], arr["y_scale"])
        self._restore_extra(data)
        with _blas_threads(), warnings.catch_warnings():  # BLAS threads as at fit
            warnings.simplefilter("ignore", RuntimeWarning)  # jitter, if any, was warned at fit
            self._finalize(arr["omega_s"], arr["lam"])
        # The refactorisation reproduces the fit's log-likelihood only to round-off, which
        # grows with the conditioning: two backward-stable Cholesky factorisations of
        # K = R + lam I (another BLAS blocking, SIMD width or FMA) differ by |dK| ~ n eps |K|,
        # |K| <= n + lam, which moves log|K| and n log sigma2_hat by up to about
        # n kappa n eps with kappa(K) <= (n + lam) / lam (R is positive semi-definite with
        # entries <= 1; the sparse model's lam I + A A^T has the same bound). So a file saved
        # with a tiny nugget (jitter) is checked loosely, as its numbers allow; 1e-8 relative
        # covers the rest.
        ll_new = np.atleast_1d(self.log_likelihood_)
        lam = np.maximum(self._lam, 1e-300)
        tol = 1e-8 * (1.0 + np.abs(arr["log_likelihood"])) + \
            n * n * (n + lam) / lam * np.finfo(float).eps
        same = (ll_new == arr["log_likelihood"]) | (np.abs(ll_new - arr["log_likelihood"])
                                                   <= tol)
        if not np.all(same):
            raise ValueError("stored log-likelihood does not match the stored data")

    def _restore_extra(self, data: dict) -> None:
        """The model's own arrays of a format-1 or -2 file, before the refactorisation."""

    def _model_state(self) -> dict:  # pragma: no cover - every model defines it
        raise NotImplementedError

    def _model_shapes(self, n, d, m, p, data) -> dict:  # pragma: no cover - every model has it
        raise NotImplementedError

    def _restore_model(self, arr: dict, fitted: dict) -> None:  # pragma: no cover
        raise NotImplementedError


#: the fitted attributes, stored under their own names
_FITTED = ("omega_", "nugget_", "jitter_", "mu_", "sigma2_", "log_likelihood_")


def _digest(meta: dict, arrays: dict) -> str:
    """SHA-256 of the constructor arguments and of every array's name, dtype, shape and bytes."""
    h = hashlib.sha256(json.dumps([meta["params"], meta["y1d"]], sort_keys=True).encode())
    for k in sorted(arrays):
        a = np.ascontiguousarray(arrays[k])
        h.update(f"{k}:{a.dtype.str}:{a.shape}".encode())
        h.update(a.tobytes())
    return h.hexdigest()


#: the largest factorisation :meth:`KrigingBase.load` rebuilds, in bytes (1 GiB: an exact model of
#: 8192 training points with two outputs); checked from the arrays' shapes before any is built
MAX_LOAD_FACTOR_BYTES = 2**30


def _rows(arrays: dict, key: str) -> int:
    shape = np.shape(arrays.get(key, ()))
    return int(shape[0]) if len(shape) >= 1 else 0


def _cols(arrays: dict, key: str) -> int:
    shape = np.shape(arrays.get(key, ()))
    return int(shape[1]) if len(shape) >= 2 else 1


class FastPredictor:
    """Python wrapper around :func:`~rehabgp.gp.point.point_mean_std` of a fitted model.

    Built by ``fast_predictor()``; holds the model's :class:`PointModel` (latent and noisy) and
    a work buffer, so it is not thread-safe: use one per thread.
    """

    def __init__(self, model: PointModel, noisy: PointModel, single_output: bool) -> None:
        self.model, self._noisy = model, noisy
        self.n_features = model.centers.shape[1]
        self.n_outputs = model.omega.shape[0]
        self._single = single_output
        self._work = point_workspace(model)
        self._mean = np.empty(self.n_outputs)
        self._std = np.empty(self.n_outputs)

    def __call__(self, z, return_std: bool = False, include_noise: bool = False):
        """Predict at one point ``z`` (d,) in original units; floats for a 1-D-``Y`` model.

        ``return_std`` adds the std (latent, or of a noisy sample with ``include_noise``).
        """
        z = as_array("z", z, shape=(self.n_features,))
        if return_std:
            pm = self._noisy if include_noise else self.model
            point_mean_std(pm, z, self._work, self._mean, self._std)
            if self._single:
                return float(self._mean[0]), float(self._std[0])
            return self._mean.copy(), self._std.copy()
        point_mean(self.model, z, self._work, self._mean)
        return float(self._mean[0]) if self._single else self._mean.copy()

