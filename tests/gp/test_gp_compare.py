"""Cross-checks of UniversalKriging against SMT's KRG and scikit-learn's GaussianProcessRegressor.

Parameterisations (checked against the sources installed in the venv):

* SMT 2.x ``KRG(corr="squar_exp")`` uses ``exp(-sum_k theta_k d_k^2)`` on inputs standardised
  with the sample std (``ddof=1``, ``smt.utils.misc.standardization``), so
  ``omega_orig = theta_smt / X_scale^2``; ``R = R_corr + (nugget + noise) I`` (ours ``lambda``),
  ``sigma2 = rho^T rho / n`` (``_get_pq()`` is ``(0, 0)`` for plain KRG), trend basis evaluated
  on the standardised inputs. So SMT is the same model and should agree to round-off.
* scikit-learn ``RBF(length_scale=l)`` is ``exp(-d^2 / (2 l^2))``: ``omega = 1 / (2 l^2)``, on raw
  inputs. Its GP has a fixed (zero or ``normalize_y``) mean instead of a GLS trend.
"""

from __future__ import annotations

import warnings

import numpy as np
import pytest
from gp_helpers import branin, design, sine1d, smooth3d

from rehabgp.gp import UniversalKriging

sklearn_gp = pytest.importorskip("sklearn.gaussian_process")
kernels = pytest.importorskip("sklearn.gaussian_process.kernels")
smt_models = pytest.importorskip("smt.surrogate_models")

P = {"constant": 1, "linear": 4, "quadratic": 10}


def smt_fixed(X, y, omega, lam, trend):
    sc = X.std(axis=0, ddof=1)
    sm = smt_models.KRG(theta0=list(omega * sc**2), hyper_opt="NoOp", nugget=lam,
                        corr="squar_exp", poly=trend, print_global=False)
    sm.set_training_values(X, y)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        sm.train()
    np.testing.assert_allclose(sm.X_scale, sc, rtol=1e-14)  # the assumed standardisation
    return sm


@pytest.fixture
def fixed_data():
    X, y = design(smooth3d, 30, [-1, 0, 2], [1, 3, 3], seed=41, noise=0.05)
    Xt = design(smooth3d, 12, [-1.2, 0, 2], [1.2, 3.2, 3.1], seed=42)[0]
    return X, y, Xt, np.array([1.1, 0.3, 2.0]), 1e-3


# ----------------------------------------------------------------------------- fixed hyper: SMT
@pytest.mark.parametrize("trend", ["constant", "linear", "quadratic"])
def test_fixed_hyperparameters_mean_equals_smt(fixed_data, trend):
    X, y, Xt, omega, lam = fixed_data
    ours = UniversalKriging(trend=trend, omega0=omega, nugget=lam, optimize=False).fit(X, y)
    sm = smt_fixed(X, y, omega, lam, trend)
    # Both are O(n^3) Cholesky routes on the same K (cond ~ 1e4): round-off ~1e-13 of the data
    # scale; 1e-9 relative leaves margin without hiding any modelling difference (a trend or
    # scaling mistake shows up at 1e-3 or more).
    np.testing.assert_allclose(ours.predict(Xt), sm.predict_values(Xt)[:, 0], rtol=1e-9,
                               atol=1e-9 * np.ptp(y))
    np.testing.assert_allclose(ours.sigma2_, sm.optimal_par["sigma2"][0], rtol=1e-9)


def test_fixed_hyperparameters_variance_equals_smt_constant_trend(fixed_data):
    X, y, Xt, omega, lam = fixed_data
    ours = UniversalKriging(omega0=omega, nugget=lam, optimize=False).fit(X, y)
    sm = smt_fixed(X, y, omega, lam, "constant")
    _, std = ours.predict(Xt, return_std=True)
    np.testing.assert_allclose(std**2, sm.predict_variances(Xt)[:, 0], rtol=1e-8)


@pytest.mark.xfail(
    strict=True,
    reason="SMT 2.15 KRG._predict_variances calls solve_triangular(G.T, ...) without lower=True, "
    "so for p > 1 its trend-uncertainty term uses only diag(G); ours matches the dense eq. 12",
)
@pytest.mark.parametrize("trend", ["linear", "quadratic"])
def test_fixed_hyperparameters_variance_equals_smt_polynomial_trend(fixed_data, trend):
    X, y, Xt, omega, lam = fixed_data
    ours = UniversalKriging(trend=trend, omega0=omega, nugget=lam, optimize=False).fit(X, y)
    sm = smt_fixed(X, y, omega, lam, trend)
    _, std = ours.predict(Xt, return_std=True)
    np.testing.assert_allclose(std**2, sm.predict_variances(Xt)[:, 0], rtol=1e-8)


# ----------------------------------------------------------------------------- fixed: sklearn
def test_fixed_hyperparameters_equal_sklearn_simple_kriging_part(fixed_data):
    """sklearn on ``y - mu_hat`` with kernel ``sigma2 RBF`` and ``alpha = sigma2 lambda`` is the
    simple-kriging part of eqs. 11-12; universal kriging adds ``sigma2 u u^T / (1^T K^-1 1)``."""
    X, y, Xt, omega, lam = fixed_data
    ours = UniversalKriging(omega0=omega, nugget=lam, optimize=False).fit(X, y)
    s2, mu = ours.sigma2_, ours.mu_[0]
    kern = kernels.ConstantKernel(s2, "fixed") * kernels.RBF(1.0 / np.sqrt(2.0 * omega), "fixed")
    gpr = sklearn_gp.GaussianProcessRegressor(kern, alpha=s2 * lam, optimizer=None,
                                              normalize_y=False).fit(X, y - mu)
    m_sk, c_sk = gpr.predict(Xt, return_cov=True)
    m, c = ours.predict(Xt, return_cov=True)
    # trend-uncertainty term, straight from eq. 12 with B = 1
    K = np.exp(-(((X[:, None] - X[None]) ** 2) * omega).sum(-1)) + lam * np.eye(len(X))
    r = np.exp(-(((X[:, None] - Xt[None]) ** 2) * omega).sum(-1))
    u = np.ones(len(X)) @ np.linalg.solve(K, r) - 1.0
    extra = s2 * np.outer(u, u) / np.sum(np.linalg.inv(K))
    # same K, different Cholesky routes and sklearn's own y scaling: 1e-9 relative (see above)
    np.testing.assert_allclose(m, m_sk + mu, rtol=1e-9, atol=1e-9 * np.ptp(y))
    np.testing.assert_allclose(c, c_sk + extra, rtol=1e-7, atol=1e-9 * s2)
    assert np.all(np.diag(c) >= np.diag(c_sk))  # the trend uncertainty only adds variance


# ----------------------------------------------------------------------------- ML optimum
CASES = [
    ("branin", branin, 40, [-5, 0], [10, 15], 0.0),
    ("branin-noisy", branin, 60, [-5, 0], [10, 15], 0.1),
    ("sine1d", sine1d, 25, [0], [6], 0.0),
    ("sine1d-noisy", sine1d, 60, [0], [6], 0.1),
    ("smooth3d", smooth3d, 40, [-1] * 3, [1] * 3, 0.0),
    ("smooth3d-noisy", smooth3d, 80, [-1] * 3, [1] * 3, 0.1),
]


@pytest.mark.slow  # SMT's COBYLA runs take several seconds on the noise-free cases
@pytest.mark.parametrize(("name", "fun", "n", "lo", "hi", "noise"), CASES,
                         ids=[c[0] for c in CASES])
def test_likelihood_at_optimum_beats_smt_and_sklearn(name, fun, n, lo, hi, noise):
    """Every method gets 4 starts; our likelihood is evaluated at their converted optimum."""
    X, y = design(fun, n, lo, hi, seed=43, noise=noise)
    d = X.shape[1]
    ours = UniversalKriging(random_state=0, n_restarts=3).fit(X, y)

    # SMT, same model, its own optimiser (COBYLA, n_start starts), noise estimated if noisy
    sm = smt_models.KRG(poly="constant", corr="squar_exp", n_start=4, eval_noise=noise > 0,
                        print_global=False, seed=0)
    sm.set_training_values(X, y)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        sm.train()
    lam_smt = float(np.atleast_1d(sm.optimal_noise)[0]) + sm.options["nugget"]
    theta_smt = np.asarray(sm.optimal_theta) / sm.X_scale**2
    ll_smt = ours.log_likelihood(theta_smt, lam_smt)

    # scikit-learn: C * RBF(ARD) + White, normalize_y, the same number of starts
    kern = kernels.ConstantKernel() * kernels.RBF(np.ones(d)) + kernels.WhiteKernel(1e-2)
    gpr = sklearn_gp.GaussianProcessRegressor(kern, normalize_y=True, n_restarts_optimizer=3,
                                              random_state=0)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        gpr.fit(X, y)
    k = gpr.kernel_
    c, ls, w = k.k1.k1.constant_value, k.k1.k2.length_scale, k.k2.noise_level
    ll_sk = ours.log_likelihood(1.0 / (2.0 * np.asarray(ls) ** 2) * np.ones(d), w / c)

    # L-BFGS-B stops at a relative change of ~1e-9; allow that, nothing more
    tol = 1e-7 * abs(ours.log_likelihood_)
    assert ours.log_likelihood_ >= ll_smt - tol, (ours.log_likelihood_, ll_smt)
    assert ours.log_likelihood_ >= ll_sk - tol, (ours.log_likelihood_, ll_sk)
