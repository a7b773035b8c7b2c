"""Maximum-likelihood search of the hyperparameters ``log [omega, lambda]`` (SPEC section 5).

One :class:`LikelihoodSearch` per fit: multi-start L-BFGS-B per output, the restarts optionally
on a seeded subsample and the best optimum refined on all data. The models differ only in the
objective on all data (the exact concentrated likelihood, or the sparse model's bound) and in
how ``sigma2_hat`` at the start is found; both are given to the search.
"""

from __future__ import annotations

import warnings
from collections.abc import Callable

import numpy as np
from scipy import optimize

from .factor import concentrated

__all__ = ["OMEGA_FLOOR", "LikelihoodSearch"]

#: before the full-data refinement of a subsample optimum, every omega is raised to at least this
#: fraction of its start (see :meth:`LikelihoodSearch.refine`)
OMEGA_FLOOR = 0.1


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
