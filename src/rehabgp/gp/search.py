"""Maximum-likelihood search of the hyperparameters ``log [omega, lambda]`` (SPEC section 5).

:func:`search_space` turns the constructor's ``omega0``, ``omega_bounds``, ``nugget`` and
``nugget_bounds`` into the starts and log bounds in scaled units. One :class:`LikelihoodSearch`
per fit: multi-start L-BFGS-B per output, the restarts optionally
on a seeded subsample and the best optimum refined on all data. The models differ only in the
objective on all data (the exact concentrated likelihood, or the sparse model's bound) and in
how ``sigma2_hat`` at the start is found; both are given to the search.
"""

from __future__ import annotations

import warnings
from collections.abc import Callable

import numpy as np
from scipy import optimize

from .._validation import as_array, check_real, describe
from .factor import concentrated

__all__ = ["OMEGA_FLOOR", "LikelihoodSearch", "check_omega", "check_pair", "search_space"]

#: default bounds and start of omega, in standardised input units (per-dimension std = 1)
DEFAULT_OMEGA_BOUNDS = (1e-5, 1e3)
DEFAULT_OMEGA0 = 0.5
DEFAULT_NUGGET0 = 1e-2

#: before the full-data refinement of a subsample optimum, every omega is raised to at least this
#: fraction of its start (see :meth:`LikelihoodSearch.refine`)
OMEGA_FLOOR = 0.1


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


def check_omega(name: str, value, d: int) -> np.ndarray:
    """A diagonal of Omega: a positive float (the same on every dimension) or ``d`` of them."""
    if np.ndim(value) == 0:
        value = np.full(d, check_real(name, value, low=0.0, low_inclusive=False))
    value = as_array(name, value, shape=(d,))
    if np.any(value <= 0):
        raise ValueError(f"{name} must be > 0, got {value}")
    return value


def search_space(d, x_scale, x_std, *, omega0, omega_bounds, nugget, nugget_bounds, optimize,
                 n_restarts, random_state):
    """Starts and log bounds of ``[omega, lambda]`` in scaled units
    (``omega_s = omega_orig * x_scale^2``) from the model's hyperparameter arguments, whether
    lambda is estimated, and the seeded generator that drew the restarts."""
    to_s = x_scale**2
    std_to_s = to_s / x_std**2  # standardised -> scaled
    if omega_bounds is None:
        lo = DEFAULT_OMEGA_BOUNDS[0] * std_to_s
        hi = DEFAULT_OMEGA_BOUNDS[1] * std_to_s
    else:
        lo_o, hi_o = check_pair("omega_bounds", omega_bounds, None)
        lo, hi = lo_o * to_s, hi_o * to_s
    if omega0 is None:
        start = np.clip(DEFAULT_OMEGA0 * std_to_s, lo, hi)
    else:
        t0 = check_omega("omega0", omega0, d)
        start = t0 * to_s
        if optimize and np.any((start < lo * (1 - 1e-12)) | (start > hi * (1 + 1e-12))):
            raise ValueError(
                f"omega0 must lie within omega_bounds, got omega0={t0} and bounds "
                f"{(lo / to_s).tolist()} .. {(hi / to_s).tolist()}"
            )
        start = np.clip(start, lo, hi) if optimize else start
    estimate = isinstance(nugget, str)
    if estimate:
        nlo, nhi = check_pair("nugget_bounds", nugget_bounds, None)
        lam0 = float(np.clip(DEFAULT_NUGGET0, nlo, nhi))
    else:
        nlo = nhi = lam0 = float(nugget)

    rng = np.random.default_rng(random_state)
    log_lo = np.log(np.append(lo, max(nlo, 1e-300)))
    log_hi = np.log(np.append(hi, max(nhi, 1e-300)))
    starts = [np.log(np.append(start, max(lam0, 1e-300)))]
    if optimize:
        for _ in range(int(n_restarts)):
            starts.append(rng.uniform(log_lo, log_hi))
    return starts, list(zip(log_lo, log_hi)), estimate, rng


class LikelihoodSearch:
    """Optimise every output's hyperparameters in scaled units.

    Parameters
    ----------
    Xs, B, Ys : ndarray
        Scaled inputs (n, d), trend basis (n, p) and scaled outputs (n, m).
    sigma2_at : callable ``(j, omega, lam) -> float``
        ``sigma2_hat`` of output ``j`` on all data (the degenerate-output check).
    ftol : float
        L-BFGS-B's relative-reduction stopping tolerance.
    optimize : bool
        False: the starts are returned as they are.
    fixed_lam : float or None
        The fixed nugget, or None when it is estimated.
    full_objective : callable ``(X, B, ys, omega, lam, gradient) -> (value, grad)``, optional
        The objective on all data (the sparse bound); None: the exact concentrated
        likelihood, which every subsample uses.
    """

    def __init__(self, Xs, B, Ys, sigma2_at: Callable, ftol: float, optimize: bool,
                 fixed_lam: float | None, full_objective: Callable | None = None) -> None:
        self.Xs, self.B, self.Ys = Xs, B, Ys
        self.sigma2_at, self.ftol, self.optimize = sigma2_at, ftol, optimize
        self.fixed_lam, self.full_objective = fixed_lam, full_objective
        self._buffers: dict[int, np.ndarray] = {}  # one (n, n) work array per sample count

    def exact(self, X, B, ys, omega, lam, gradient):
        """The concentrated likelihood (and gradient) of ``(X, B, ys)``, in a reused buffer."""
        n = X.shape[0]
        buf = self._buffers.get(n)
        if buf is None:
            buf = self._buffers[n] = np.empty((n, n))
        return concentrated(X, B, ys, omega, lam, buf, gradient=gradient)

    def run(self, starts, bounds, subsample=None):
        """``(omega, lam)`` of every output, (m, d) and (m,), in scaled units."""
        m = self.Ys.shape[1]
        omega, lam = np.empty((m, self.Xs.shape[1])), np.empty(m)
        for j in range(m):
            omega[j], lam[j] = self.output(j, starts, bounds, subsample)
        return omega, lam

    def objective(self, phi, j, idx, gradient=True):
        """Negative log-likelihood (or bound) and gradient at ``phi = log [omega, lambda]``.

        ``idx``: the subsample to evaluate on (None: all data). With ``gradient=False`` the
        gradient is not computed and None is returned.
        """
        d = self.Xs.shape[1]
        X, B, ys = self.Xs, self.B, self.Ys[:, j]
        if idx is not None:
            X, B, ys = np.ascontiguousarray(X[idx]), B[idx], ys[idx]
        lam = float(np.exp(phi[d])) if self.fixed_lam is None else self.fixed_lam
        evaluate = self.exact if idx is not None or self.full_objective is None \
            else self.full_objective
        failed = (1e300, np.zeros(d + 1) if gradient else None)
        try:
            value, g = evaluate(X, B, ys, np.exp(phi[:d]), lam, gradient)
        except np.linalg.LinAlgError:
            return failed
        if not np.isfinite(value) or (gradient and g is None):
            return failed
        return -value, (-g if gradient else None)

    def output(self, j, starts, bounds, subsample=None):
        """Multi-start L-BFGS-B of :meth:`objective` for output ``j``.

        With ``subsample`` (an index array) every start runs on those samples and only the best
        optimum is refined on all data (:meth:`refine`). Returns ``(omega, lam)``.
        """
        d = self.Xs.shape[1]
        x0 = starts[0]
        estimate = self.fixed_lam is None
        lam0 = float(np.exp(x0[d])) if estimate else self.fixed_lam
        ys = self.Ys[:, j]
        if self.sigma2_at(j, np.exp(x0[:d]), lam0) <= 1e-24 * max(float(ys @ ys) / ys.size,
                                                                  1e-300):
            warnings.warn(
                f"output {j}: the trend reproduces the data exactly (e.g. constant targets); "
                "hyperparameters are not optimised and the predictive std is 0",
                RuntimeWarning,
                stacklevel=5,  # output, run, _fit_outputs, fit, then the caller of fit
            )
            return np.exp(x0[:d]), lam0
        if not self.optimize:
            return np.exp(x0[:d]), lam0
        nvar = d + 1 if estimate else d

        def run(x, idx):
            def fun(phi):
                f, g = self.objective(phi, j, idx)
                return f, g[:nvar]

            return optimize.minimize(fun, x[:nvar], jac=True, method="L-BFGS-B",
                                     bounds=bounds[:nvar],
                                     options={"maxiter": 500, "ftol": self.ftol})

        best = min((run(x, subsample) for x in starts), key=lambda r: r.fun)
        if subsample is not None:
            best = self.refine(best.x, x0[:nvar], bounds[:nvar], lambda x: run(x, None),
                               lambda x: self.objective(x, j, None, gradient=False)[0])
        omega = np.exp(best.x[:d])
        lam = float(np.exp(best.x[d])) if estimate else self.fixed_lam
        return omega, lam

    def refine(self, x, x0, bounds, refine, value):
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
        d = self.Xs.shape[1]
        raised = x.copy()
        hi = np.array([b[1] for b in bounds[:d]])
        raised[:d] = np.minimum(np.maximum(x[:d], x0[:d] + np.log(OMEGA_FLOOR)), hi)
        best = refine(raised)
        if np.any(raised != x) and value(x) < best.fun:
            best = min(best, refine(x), key=lambda r: r.fun)
        return best
