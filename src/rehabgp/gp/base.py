"""What the exact and the sparse universal-kriging models share (SPEC section 5, eqs. 7-12).

Both are written as a kriging predictor on ``m`` centres (the training inputs, or inducing
points) with per-output arrays ``alpha, beta, L1, L2, c2, Ft, G, sigma2`` (see
:mod:`rehabgp.gp.point`), so the hyperparameters and their validation, the scaling of the
data, prediction and the compiled point model live here once. What differs is in the models:
the objective on all data and the factorisation at the optimum (``_full_objective``,
``_sigma2_at``, ``_finalize``), and their own arrays in a file (the hooks of
:class:`~rehabgp.gp.persistence.Persistence`). The search of the hyperparameters, from
their starts and bounds (:func:`~rehabgp.gp.search.search_space`) to the optimum
(:class:`~rehabgp.gp.search.LikelihoodSearch`), is :mod:`rehabgp.gp.search`.
"""

from __future__ import annotations

import numpy as np
from scipy import linalg

from .._deprecation import warn_deprecated
from .._validation import as_array, check_int, check_real, describe
from .factor import _blas_threads
from .fast import FastPredictor
from .kernels import corr_cross, corr_sym
from .persistence import (
    Persistence,
    _digest,  # noqa: F401 - the digest of a file, read from here by tests
)
from .point import PointModel
from .search import LikelihoodSearch, check_pair, search_space
from .trend import TREND_CODES, mu_original, polynomial_basis

__all__ = ["MEMORY_LIMIT", "FastPredictor", "KrigingBase", "check_pair"]

#: default limit on the memory a fit or a ``return_cov`` prediction may need (bytes); override
#: per model with ``memory_limit=``
MEMORY_LIMIT = 2 * 1024**3
#: default lower nugget bound: 100 machine epsilons (SMT's fixed nugget); noise-free data have
#: their likelihood maximum at lambda -> 0, so a larger bound would cap the likelihood
DEFAULT_NUGGET_BOUNDS = (100.0 * np.finfo(float).eps, 10.0)
_COMMON = ("trend", "omega0", "omega_bounds", "nugget", "nugget_bounds", "optimize",
           "n_restarts", "normalize", "random_state", "memory_limit")


def _is_bool(x) -> bool:
    return isinstance(x, bool | np.bool_)


def _gib(nbytes: float) -> str:
    return f"{nbytes / 1024**3:.2f} GiB"


class KrigingBase(Persistence):
    """Shared estimator machinery; see :class:`rehabgp.gp.UniversalKriging` for the API."""

    _PARAMS: tuple = _COMMON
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

        starts, bounds, estimate, rng = search_space(
            d, x_scale, x_std, omega0=self.omega0, omega_bounds=self.omega_bounds,
            nugget=self.nugget, nugget_bounds=self.nugget_bounds, optimize=self.optimize,
            n_restarts=self.n_restarts, random_state=self.random_state)
        self._rng = rng
        self._set_data(X, Y2, x_shift, x_scale, y_shift, y_scale)
        return starts, bounds, estimate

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
        """Optimise every output (restarts on a subsample, see ``restart_subsample``; the
        search is :class:`~rehabgp.gp.search.LikelihoodSearch`), then factorise at the
        optimum."""
        n = self._Ys.shape[0]
        sub, rs = None, self.restart_subsample
        if self.optimize and rs is not None and n > rs:
            sub = np.sort(self._rng.choice(n, rs, replace=False))
        search = LikelihoodSearch(self._Xs, self._B, self._Ys, self._sigma2_at, self._FTOL,
                                  self.optimize, None if estimate else float(self.nugget),
                                  self._full_objective())
        with _blas_threads():
            omega, lam = search.run(starts, bounds, sub)
            self._finalize(omega, lam)

    def _full_objective(self):
        """The objective on all data, ``(X, B, ys, omega, lam, gradient) -> (value, grad)``;
        None: the exact concentrated likelihood."""
        return None

    def _weights(self) -> np.ndarray:
        """``alpha`` (n_out, m), the weights of the correlations in the mean (eq. 11)."""
        return self._alpha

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
        sparse = self._L2.shape[1] > 0  # the second factor: empty for the exact model
        with _blas_threads():
            for j in range(m):
                corr_cross(Zs, self._centers, self._omega_s[j], r)
                mean[:, j] = bst @ self._beta[j] + r @ alpha[j]
                if not (return_std or return_cov):
                    continue
                V = tri(self._L1[j], r.T, lower=True, check_finite=False)
                V2 = tri(self._L2[j], V, lower=True, check_finite=False) if sparse else V
                W = tri(self._gchol[j], self._ft[j].T @ V2 - bst.T, lower=True,
                        check_finite=False)
                noise = self._lam[j] if include_noise else 0.0
                s2 = self._sigma2_s[j] * self._y_scale[j] ** 2
                c2 = self._c2[j]
                if return_std:
                    var = 1.0 + noise - np.einsum("ij,ij->j", V, V) + np.einsum("ij,ij->j", W, W)
                    if sparse:
                        var += c2 * np.einsum("ij,ij->j", V2, V2)
                    std[:, j] = np.sqrt(np.maximum(var, 0.0) * s2)
                else:
                    c = np.empty((ns, ns))
                    corr_sym(Zs, self._omega_s[j], noise, c, True)
                    c -= V.T @ V
                    c += W.T @ W
                    if sparse:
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
        """Deprecated (0.6.0): the first nine fields of :meth:`point_model`, for the
        deprecated ``predict_mean_point``; use :meth:`point_model` instead."""
        warn_deprecated(f"{type(self).__name__}.compiled_arrays()", "point_model()", "0.6.0")
        return tuple(self.point_model()[:9])

    def fast_predictor(self) -> FastPredictor:
        """Deprecated (0.6.0): a :class:`~rehabgp.gp.fast.FastPredictor`; use
        :func:`~rehabgp.gp.point.point_mean_std` on :meth:`point_model` instead."""
        warn_deprecated(f"{type(self).__name__}.fast_predictor()",
                        "rehabgp.gp.point_mean_std on point_model()", "0.6.0")
        return FastPredictor(self.point_model(), self.point_model(include_noise=True),
                             self._y1d, _warn=False)
