"""Universal-kriging Gaussian process with maximum-likelihood hyperparameters (paper eqs. 7-12).

Model (SPEC section 5)::

    y(z) = b(z)^T mu + n(z),   cov(n(z), n(z')) = sigma2 k(z, z'),
    k(z, z') = exp(-(z - z')^T Omega (z - z')),   Omega = diag(omega_1 .. omega_d),
    K = R + lambda I   (R_ij = k(z_i, z_j); lambda >= 0 the nugget, relative to sigma2).

For fixed ``(Omega, lambda)`` the trend coefficients ``mu`` (generalised least squares) and the
variance ``sigma2`` have closed forms; the remaining concentrated log-likelihood ::

    l(Omega, lambda) = -n/2 log sigma2_hat - 1/2 log|K| - n/2 (1 + log 2 pi)

is maximised over ``log omega`` and ``log lambda`` with analytic gradients (L-BFGS-B, multi-start;
:mod:`rehabgp.gp.factor`). Internally inputs and outputs are standardised (``normalize=True``);
every public quantity is reported in the original units.
"""

from __future__ import annotations

import math
import warnings
from collections.abc import Callable

import numpy as np

from .._deprecation import deprecated_alias, renamed_keywords, warn_deprecated
from .._io import FormatError
from .._validation import as_array, check_int, check_real
from .base import DEFAULT_NUGGET_BOUNDS, KrigingBase
from .factor import (
    Factor,
    Stream,
    _blas_threads,
    chol_drop_leading,
    concentrated,
    factorize,
    loglik,
    nonfinite,
)
from .persistence import read_format_1
from .search import check_omega

__all__ = ["UniversalKriging"]


def _float_array(name: str, value) -> np.ndarray:
    """``value`` as a float64 array (no copy, no check beyond the type for one already)."""
    if type(value) is np.ndarray and value.dtype == np.float64:
        return value
    return as_array(name, value, allow_nonfinite=True)


def _new_samples(X_new, Y_new, d: int, m: int, y1d: bool) -> tuple[np.ndarray, np.ndarray]:
    """The samples of an update, checked against the fitted model's ``d`` inputs and ``m``
    outputs (1-D ``Y_new`` for a model fitted with 1-D ``Y``): ``(X_new, Y_new as (k, m))``."""
    X_new = _float_array("X_new", X_new)
    if X_new.ndim != 2 or X_new.shape[1] != d:
        raise ValueError(f"X_new must have shape (k, {d}), got {X_new.shape}")
    k = X_new.shape[0]
    shape = (k,) if y1d else (k, m)
    Y_new = _float_array("Y_new", Y_new)
    if Y_new.shape != shape:
        raise ValueError(f"Y_new must have shape {shape}, got {Y_new.shape}")
    Y_new = Y_new.reshape(k, m)
    bad = nonfinite(X_new, Y_new)
    if bad:
        raise ValueError(f"{('X_new', 'Y_new')[bad - 1]} must contain only finite values "
                         "(found NaN or inf)")
    return X_new, Y_new


def _factorize_output(Xs, B, ys, omega_s, lam: float, j: int) -> Factor:
    """The factor of output ``j`` at its final hyperparameters: a failure names what to change,
    added jitter is warned about (``stacklevel`` as from the model's ``fit``)."""
    try:
        fac = factorize(Xs, B, ys, omega_s, lam)
    except np.linalg.LinAlgError as exc:
        raise ValueError(
            f"output {j}: {exc}. The inputs may contain duplicates or the correlation "
            "is too long-ranged; use nugget='estimate', a larger nugget or smaller "
            "omega_bounds"
        ) from None
    if fac.jitter > 0.0:
        warnings.warn(
            f"output {j}: Cholesky factorisation of R + lambda I failed at "
            f"lambda={lam:g}; added jitter {fac.jitter:g} to the diagonal. The inputs "
            "may contain (near-)duplicates or the correlation is too long-ranged; "
            "consider nugget='estimate', a larger nugget or smaller omega_bounds.",
            RuntimeWarning,
            stacklevel=4,
        )
    return fac


FORMAT_NAME = "rehabgp.gp.UniversalKriging"
#: 3: every fitted array stored and copied back on load (bit for bit); 2: the shared rehabgp
#: container (``rehabgp._io``) with the data and hyperparameters only (refactorised on load);
#: 1: plain npz with ``theta0``/``theta_bounds`` (read by
#: :func:`rehabgp.gp.persistence.read_format_1`, then as 2)
FORMAT_VERSION = 3
#: attributes that follow the live samples: :meth:`UniversalKriging.update` drops them and the
#: first access rebuilds them from the stream (``UniversalKriging.__getattr__``)
_LIVE = frozenset({"X_train_", "y_train_", "mu_", "sigma2_", "log_likelihood_", "_Xs", "_B",
                   "_Ys", "_centers", "_alpha", "_beta", "_L1", "_L2", "_c2", "_ft", "_gchol",
                   "_sigma2_s"})


class UniversalKriging(KrigingBase):
    """Universal-kriging Gaussian process (paper eqs. 7-12) with ML hyperparameters.

    Parameters
    ----------
    trend : {"constant", "linear", "quadratic"} or callable, default "constant"
        Trend basis ``b(z)``. Named trends are polynomials ``[1]``, ``[1, z_1 .. z_d]`` and
        ``[1, z_i, z_i z_j (i <= j)]`` (evaluated internally on the scaled inputs, which spans the
        same function space; ``mu_`` is converted back to original units). A callable maps an
        (n, d) array of ORIGINAL inputs to an (n, p) basis matrix; such models cannot be compiled
        (:meth:`point_model`) nor saved.
    omega0 : float, array-like of shape (d,) or None, default None
        Initial (``optimize=True``) or fixed (``optimize=False``) diagonal of Omega, in ORIGINAL
        input units (1 / units^2). None: 0.5 in standardised units, i.e. ``0.5 / var(X[:, k])``.
    omega_bounds : (float, float) or None, default None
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
        Maximise the likelihood. False: use ``omega0`` (and a fixed nugget, or the initial
        nugget 1e-2 when ``nugget="estimate"``) as they are.
    n_restarts : int >= 0, default 3
        Extra L-BFGS-B runs from starting points drawn uniformly in log space within the bounds.
    normalize : bool, default True
        Standardise inputs and outputs internally (the results are reported in original units).
    random_state : None, int or numpy.random.Generator, default None
        Seed of the restart points and of the restart subsample.
    restart_subsample : int or None, default 500
        With more samples than this, every start runs on a seeded random subsample of this size
        and only the best optimum is refined on all data: the restarts then cost O(1) in n and
        the full-data optimisation starts next to its optimum. Omegas the subsample nearly
        dropped (below 10 % of their start, ``rehabgp.gp.search.OMEGA_FLOOR``) are raised to that
        floor before the refinement, which could not leave that plateau of the likelihood
        otherwise. None: every start on all data.
    max_samples : int or None, default None
        Data budget: the model keeps at most this many samples, dropping the OLDEST (first
        rows) in :meth:`fit` and :meth:`update`.
    memory_limit : float or None, default None
        Bytes a fit (``8 n^2 (m + 2)``) or a ``return_cov`` prediction may need; None:
        ``rehabgp.gp.base.MEMORY_LIMIT`` (2 GiB). Larger problems raise ``ValueError``.

    Attributes
    ----------
    omega_ : ndarray of shape (d,) or (m, d)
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

    One likelihood evaluation costs one Cholesky factorisation and one ``potri`` (O(n^3)) and
    O(n^2 d) compiled work. BLAS runs single-threaded inside the model's methods
    (``rehabgp.gp.factor.BLAS_THREADS``; None keeps the library default).
    """

    _PARAMS = (*KrigingBase._PARAMS, "restart_subsample", "max_samples")
    _FORMAT = FORMAT_NAME
    _FORMAT_VERSION = FORMAT_VERSION
    theta_ = deprecated_alias("omega_", "0.5.0")  # the 0.1 name

    # 0.1 spellings: theta0=, theta_bounds= (omega0=, omega_bounds= since 0.2)
    @renamed_keywords("0.5.0", theta0="omega0", theta_bounds="omega_bounds")
    def __init__(
        self,
        *,
        trend: str | Callable[[np.ndarray], np.ndarray] = "constant",
        omega0=None,
        omega_bounds=None,
        nugget="estimate",
        nugget_bounds=DEFAULT_NUGGET_BOUNDS,
        optimize: bool = True,
        n_restarts: int = 3,
        normalize: bool = True,
        random_state=None,
        restart_subsample: int | None = 500,
        max_samples: int | None = None,
        memory_limit: float | None = None,
    ) -> None:
        super().__init__(trend=trend, omega0=omega0, omega_bounds=omega_bounds, nugget=nugget,
                         nugget_bounds=nugget_bounds, optimize=optimize, n_restarts=n_restarts,
                         normalize=normalize, random_state=random_state,
                         memory_limit=memory_limit)
        self.restart_subsample = restart_subsample
        self.max_samples = max_samples

    def _check_hyper(self) -> None:
        super()._check_hyper()
        for name in ("restart_subsample", "max_samples"):
            if getattr(self, name) is not None:
                check_int(name, getattr(self, name), low=2)

    # ------------------------------------------------------------------ fitting
    def fit(self, X, Y) -> UniversalKriging:
        """Fit the model (maximum likelihood unless ``optimize=False``).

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
            a rank-deficient trend basis, invalid hyperparameters, or a problem larger than
            ``memory_limit``.
        TypeError
            Hyperparameters of the wrong type.
        """
        self._check_hyper()
        X, Y = self._check_data(X, Y)
        if self.max_samples is not None and X.shape[0] > self.max_samples:
            X, Y = X[-self.max_samples :], Y[-self.max_samples :]
        n = X.shape[0]
        m = 1 if Y.ndim == 1 else Y.shape[1]
        self._check_memory("UniversalKriging.fit", n, 8.0 * n * n * (m + 2))
        self._fit_outputs(*self._prepare(X, Y))
        return self

    def refit(self) -> UniversalKriging:
        """Re-optimise the hyperparameters on the current training data (after updates)."""
        self._check_fitted()
        return self.fit(self.X_train_, self.y_train_[:, 0] if self._y1d else self.y_train_)

    def _sigma2_at(self, j, omega, lam) -> float:
        return factorize(self._Xs, self._B, self._Ys[:, j], omega, lam).sigma2

    def _finalize(self, omega_s, lam) -> None:
        """Factorise every output at its final hyperparameters and set the fitted state."""
        facs = []
        for j in range(self._Ys.shape[1]):  # a loop: the jitter warning counts frames to fit
            facs.append(_factorize_output(self._Xs, self._B, self._Ys[:, j], omega_s[j],
                                          float(lam[j]), j))
        self._store(omega_s, facs)

    def _max_cap(self, m: int) -> int:
        """Most samples the stream of ``m`` outputs may hold (memory limit, ``max_samples``)."""
        max_cap = int(math.sqrt(self._limit() / (8.0 * (1.5 * m + 2))))  # 1.5 factors/output
        if self.max_samples is not None:
            max_cap = min(max_cap, int(self.max_samples))
        return max_cap

    def _store(self, omega_s, facs: list[Factor], spare: int = 0) -> None:
        """Put the factors of every output (on the current data) into a fresh :class:`Stream`
        with room for ``spare`` more samples."""
        max_cap = self._max_cap(len(facs))
        n = self._Xs.shape[0]
        self._stream = Stream.from_factors(facs, self.X_train_, self._Xs, self._B,
                                           self.y_train_, self._Ys, max_cap,
                                           min(n + spare, max(n, max_cap)))
        self._omega_s = np.array(omega_s, dtype=float)
        self._publish(np.array([f.lam for f in facs]), np.array([f.jitter for f in facs]))

    def _publish(self, lam=None, jitter=None, fitted=None) -> None:
        """Expose the stream's live blocks as the data and prediction arrays (views, no copy)
        and set the attributes derived from them (``mu_``, ``sigma2_``, ``log_likelihood_``).

        With ``lam`` and ``jitter`` (after a factorisation) the hyperparameters are set too;
        with ``fitted`` (a loaded model) the fitted attributes are those given.
        """
        st = self._stream
        n, m = st.n, st.beta.shape[0]
        self._Xs, self._B, self._Ys = st.Xs[:n], st.B[:n], st.Ys[:n]
        self.X_train_, self.y_train_ = st.X[:n], st.Y[:n]
        self._centers = self._Xs
        ll = None if fitted is not None else np.array(
            [loglik(st.sigma2[j], st.logdet[j], n) for j in range(m)])
        # views of the stream's state (an update drops them, see __getattr__); sigma2 is
        # copied because _set_arrays zeroes it for degenerate outputs
        arrays = (None, st.beta, st.L[:, :n, :n], np.zeros((m, 0, 0)), np.zeros(m),
                  st.Q[:, :n], np.transpose(st.R, (0, 2, 1)), st.sigma2.copy())
        if lam is None:
            self._set_arrays(ll, arrays)
        else:
            self._set_outputs(self._omega_s, lam, jitter, ll, arrays, fitted)

    def _weights(self) -> np.ndarray:
        return self._stream.alpha()

    def __getattr__(self, name):
        """Rebuild the attributes that follow the samples (``_LIVE``) after :meth:`update`.

        Called only when an attribute is missing: :meth:`update` drops them, and the first
        access publishes them all from the stream (:meth:`_publish`, O(m p) plus views).
        """
        state = self.__dict__
        if name in _LIVE and "_stream" in state:
            self._publish()
            return state[name]
        raise AttributeError(f"{type(self).__name__!r} object has no attribute {name!r}")

    # ------------------------------------------------------------------ streaming
    def update(self, X_new, Y_new, max_samples: int | None = None) -> UniversalKriging:
        """Add samples at the current hyperparameters (no re-optimisation; see :meth:`refit`).

        Each sample appends one row to the Cholesky factor of every output: one forward
        triangular solve ``l = L^-1 r`` on a packed row-major copy of the factor in a
        capacity-doubling buffer (O(n^2), memory bound: the 4 MB triangle at n = 1000 is read
        once, about the time of one BLAS ``dtrsv``), one row of ``L^-1 B`` and ``L^-1 y``
        (O(n p)), a Givens update of the QR factor of ``L^-1 B`` (O(p^2)) and the residual
        (O(n p)) give the trend coefficients, ``sigma2_`` and the log-likelihood, all in one
        compiled call. The weights ``alpha`` of the mean (one backward solve) are computed at
        the next prediction, and the attributes that follow the samples (``X_train_``,
        ``y_train_``, ``mu_``, ``sigma2_``, ``log_likelihood_``) are rebuilt at their first
        access after the update. The model equals a fresh ``optimize=False`` fit on the kept
        samples with the same ``omega_`` and ``nugget_`` (to round-off).

        Parameters
        ----------
        X_new : array-like of shape (k, d)
        Y_new : array-like of shape (k,) or (k, m)
            As the training outputs (1-D only for a model fitted with 1-D ``Y``).
        max_samples : int or None, default None
            Budget for this call (None: the constructor's ``max_samples``). When exceeded, the
            oldest samples are dropped first: ``drop`` rank-one updates of the trailing block
            of the factor and a fresh GLS step (O(drop n^2 + n^2 p), no refactorisation, but
            the buffers are rebuilt: 12-20 ms at n = 1000 on the loaded 2-core development
            host, measured), then the new samples are appended as above; when every old
            sample goes, the model is refactorised on the newest ``max_samples`` samples
            (O(n^3)).

        Returns
        -------
        self : UniversalKriging

        Raises
        ------
        ValueError
            Bad shapes, or a new sample that (nearly) duplicates an old one at this nugget:
            none of the call's samples is then added (a drop of old samples for the budget
            stays done).
        """
        self._check_fitted()
        m = self.n_outputs_
        X_new, Y_new = _new_samples(X_new, Y_new, self.n_features_in_, m, self._y1d)
        k = X_new.shape[0]
        budget = self.max_samples if max_samples is None else check_int(
            "max_samples", max_samples, low=2)
        n_old = self._stream.n
        drop = 0 if budget is None else max(0, n_old + k - budget)
        n = n_old + k - drop
        if n <= self._p:
            raise ValueError(f"update would keep {n} samples, not more than the "
                             f"{self._p} trend basis functions")
        self._check_memory("UniversalKriging.update", n, 8.0 * n * n * (m + 2))
        omega_s, lam, jitter = self._omega_s, self._lam, self._jitter
        shifts = (self._x_shift, self._x_scale, self._y_shift, self._y_scale)
        if drop >= n_old:  # windowed: nothing of the old factor survives
            self._set_data(X_new[drop - n_old :], Y_new[drop - n_old :], *shifts)
            with _blas_threads():
                self._finalize(omega_s, lam - jitter)
            return self
        if drop:
            L_old = self._L1
            self._set_data(self.X_train_[drop:], self.y_train_[drop:], *shifts)
            with _blas_threads():
                self._store(omega_s, [Factor(chol_drop_leading(L_old[j], drop), self._B,
                                             self._Ys[:, j], float(lam[j]), float(jitter[j]))
                                      for j in range(m)], spare=k)
        st = self._stream
        st.stage(X_new, Y_new, *shifts, self._trend_code)
        if self._trend_code < 0:
            st.B[st.n : st.n + k] = self._basis(X_new, st.Xs[st.n : st.n + k])
        try:  # compiled code only: no BLAS thread limit needed
            st.append(k, omega_s, lam)
        except np.linalg.LinAlgError as exc:
            raise ValueError(f"{exc} (new samples duplicate old ones?); call refit() or use a "
                             "larger nugget") from None
        if "_Xs" in self.__dict__:  # published: drop what follows the samples (see __getattr__)
            for name in _LIVE:
                self.__dict__.pop(name, None)
        return self

    # ------------------------------------------------------------------ likelihood
    @renamed_keywords("0.5.0", theta="omega")  # the 0.1 spelling
    def log_likelihood(self, omega, nugget, output: int = 0, return_gradient: bool = False):
        """Concentrated log-likelihood of the training data at given hyperparameters.

        Returns ``l = -n/2 log sigma2_hat - 1/2 log|K| - n/2 (1 + log 2 pi)`` with ``mu`` and
        ``sigma2`` at their closed-form optima (eq. 10 with the nugget), in ORIGINAL units: it is
        the maximised Gaussian log-density of the training outputs, and is what ``fit``
        maximises (up to the constant ``-n log y_scale`` of the internal scaling).

        Parameters
        ----------
        omega : float or array-like of shape (d,)
            Omega diagonal (eq. 8) in original input units (> 0).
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
        omega = check_omega("omega", omega, d)
        lam = check_real("nugget", nugget, low=0.0)
        j = check_int("output", output, low=0)
        if j >= m:
            raise ValueError(f"output must be < n_outputs_={m}, got {j}")
        n = self._Xs.shape[0]
        with _blas_threads():
            value, g = concentrated(self._Xs, self._B, self._Ys[:, j], omega * self._x_scale**2,
                                    lam, np.empty((n, n)), gradient=return_gradient)
        value -= n * np.log(self._y_scale[j])
        return (value, g) if return_gradient else value

    def compiled_std_arrays(self) -> tuple:
        """Deprecated (0.1): ``(chol, ft, gchol, sigma2, nugget)``, copies of the factors that
        :meth:`point_model` holds as ``L1, Ft, G, sigma2, noise`` (use that instead)."""
        warn_deprecated("UniversalKriging.compiled_std_arrays()", "point_model()", "0.5.0")
        self._check_compilable("compiled_std_arrays()")
        c = np.ascontiguousarray
        return (c(self._L1.copy()), c(self._ft.copy()), c(self._gchol.copy()),
                c(self._sigma2_s.copy()), c(self._lam.copy()))

    # ------------------------------------------------------------------ persistence
    def _model_state(self) -> dict:
        st = self._stream
        return {**{f"stream_{k}": v for k, v in st.state().items()},
                "stream_capacity": np.array(st.cap, dtype=np.int64)}

    def _model_shapes(self, n, d, m, p, data) -> dict:
        shapes = {"P": (m, n * (n + 1) // 2), "Q": (m, n, p), "w": (m, n), "rho": (m, n),
                  "alpha": (m, n), "R": (m, p, p), "c": (m, p), "beta": (m, p), "sigma2": (m,),
                  "logdet": (m,)}
        return {**{f"stream_{k}": shapes[k] for k in Stream.STATE}, "stream_capacity": ()}

    def _restore_model(self, arr: dict, fitted: dict) -> None:
        n, m = arr["X"].shape[0], arr["Y"].shape[1]
        self._check_memory("UniversalKriging.load", n, 8.0 * n * n * (m + 2))
        cap = int(arr["stream_capacity"])
        if cap != arr["stream_capacity"] or cap < n:
            raise ValueError(f"stream_capacity must be an integer >= n={n}, "
                             f"got {float(arr['stream_capacity'])}")
        max_cap = self._max_cap(m)
        # the capacity the saved model had (within the limit): the same buffer layout
        self._stream = Stream({k: arr[f"stream_{k}"] for k in Stream.STATE}, arr["X"],
                              arr["Xs"], arr["B"], arr["Y"], arr["Ys"], max_cap,
                              min(cap, max(n, max_cap)))
        self._omega_s = arr["omega_s"]
        self._publish(arr["lam_s"], arr["jitter_s"], fitted)

    @classmethod
    def _read(cls, path):
        try:
            return super()._read(path)
        except FormatError:
            legacy = read_format_1(path, FORMAT_NAME)
            if legacy is None:
                raise
            return (*legacy, 1)

