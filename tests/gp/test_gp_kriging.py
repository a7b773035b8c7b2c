"""Core tests of rehabgp.gp.UniversalKriging against the formulas of SPEC section 5."""

from __future__ import annotations

import warnings

import numpy as np
import pytest
from gp_helpers import branin, dense_reference, design, sine1d, smooth3d

from rehabgp.gp import UniversalKriging, polynomial_basis

TRENDS = ["constant", "linear", "quadratic"]


def fixed_model(omega, lam, trend, normalize=True):
    return UniversalKriging(trend=trend, omega0=omega, nugget=lam, optimize=False,
                            normalize=normalize)


# ----------------------------------------------------------------------------- interpolation
@pytest.mark.parametrize("trend", TRENDS)
def test_noise_free_interpolates_with_zero_std(trend):
    X, y = design(branin, 30, [-5, 0], [10, 15], seed=3)
    with warnings.catch_warnings():
        # at the ML optimum K may need the smallest jitter (1e-14); that is warned and allowed
        warnings.simplefilter("ignore", RuntimeWarning)
        model = UniversalKriging(trend=trend, nugget=0.0, random_state=0).fit(X, y)
    assert model.jitter_ <= 1e-12
    mean, std = model.predict(X, return_std=True)
    # K is only moderately conditioned at the ML optimum; 1e-6 of the range is far below any
    # smoothing a nugget would cause (that would be ~1e-2 of the range).
    np.testing.assert_allclose(mean, y, atol=1e-6 * np.ptp(y))
    assert np.all(std < 1e-4 * np.std(y))
    assert model.nugget_ == model.jitter_  # nothing but (possibly zero) jitter on the diagonal


# ----------------------------------------------------------------------------- std / cov
@pytest.mark.parametrize("noise", [False, True])
def test_std_is_sqrt_diag_cov(noise):
    X, y = design(smooth3d, 40, [-1] * 3, [1] * 3, seed=4, noise=0.1)
    model = UniversalKriging(trend="linear", random_state=0).fit(X, y)
    Xt = design(smooth3d, 15, [-1] * 3, [1] * 3, seed=5)[0]
    m1, std = model.predict(Xt, return_std=True, include_noise=noise)
    m2, cov = model.predict(Xt, return_cov=True, include_noise=noise)
    np.testing.assert_allclose(m1, m2, rtol=0, atol=1e-13)
    np.testing.assert_allclose(std, np.sqrt(np.diag(cov)), rtol=1e-10)
    np.testing.assert_allclose(cov, cov.T, atol=1e-14 * np.abs(cov).max())
    assert np.all(np.linalg.eigvalsh(cov) > -1e-10 * np.abs(cov).max())


def test_include_noise_adds_sigma2_lambda():
    X, y = design(sine1d, 30, [0], [4], seed=6, noise=0.1)
    model = UniversalKriging(random_state=0).fit(X, y)
    Xt = np.linspace(0, 4, 7)[:, None]
    _, s0 = model.predict(Xt, return_std=True)
    _, s1 = model.predict(Xt, return_std=True, include_noise=True)
    np.testing.assert_allclose(s1**2 - s0**2, model.sigma2_ * model.nugget_, rtol=1e-9)


# ----------------------------------------------------------------------------- gradient
@pytest.mark.parametrize("trend", TRENDS)
def test_gradient_matches_finite_differences(trend):
    X, y = design(smooth3d, 35, [-1] * 3, [1] * 3, seed=7, noise=0.05)
    model = fixed_model([0.7, 1.3, 0.4], 0.05, trend).fit(X, y)
    omega, lam = np.array([0.8, 2.0, 0.3]), 0.02
    _, g = model.log_likelihood(omega, lam, return_gradient=True)
    phi = np.log(np.append(omega, lam))
    h = 1e-5
    fd = np.empty(4)
    for k in range(4):
        e = np.zeros(4)
        e[k] = h
        up, dn = np.exp(phi + e), np.exp(phi - e)
        fd[k] = model.log_likelihood(up[:3], up[3]) - model.log_likelihood(dn[:3], dn[3])
    fd /= 2 * h
    # central differences: error O(h^2 * third derivative) ~ 1e-9 here
    np.testing.assert_allclose(g, fd, rtol=1e-6, atol=1e-7)


def test_optimum_has_zero_gradient_in_the_interior():
    X, y = design(sine1d, 40, [0], [5], seed=8, noise=0.1)
    model = UniversalKriging(random_state=0).fit(X, y)
    _, g = model.log_likelihood(model.omega_, model.nugget_, return_gradient=True)
    assert np.all(np.abs(g) < 1e-3)


# ----------------------------------------------------------------------------- dense reference
@pytest.mark.parametrize("normalize", [True, False])
@pytest.mark.parametrize("trend", TRENDS)
def test_fixed_hyperparameters_match_dense_formulas(trend, normalize):
    X, y = design(smooth3d, 30, [-1, 0, 2], [1, 3, 3], seed=9, noise=0.05)
    omega, lam = np.array([1.1, 0.3, 2.0]), 1e-3
    model = fixed_model(omega, lam, trend, normalize).fit(X, y)
    Xt = design(smooth3d, 12, [-1.2, 0, 2], [1.2, 3.2, 3.1], seed=10)[0]
    mu, s2, ll, mean, cov = dense_reference(X, y, Xt, omega, lam, trend)
    m1, c1 = model.predict(Xt, return_cov=True)
    _, sd = model.predict(Xt, return_std=True)
    # cond(K) ~ 1e4 here, so two different O(n^3) routes agree to ~1e-12; 1e-9 leaves margin
    np.testing.assert_allclose(m1, mean, rtol=1e-9, atol=1e-9 * np.ptp(y))
    np.testing.assert_allclose(c1, cov, rtol=1e-8, atol=1e-9 * s2)
    np.testing.assert_allclose(sd, np.sqrt(np.diag(cov)), rtol=1e-8)
    np.testing.assert_allclose(model.mu_, mu, rtol=1e-8, atol=1e-8 * np.abs(mu).max())
    np.testing.assert_allclose(model.sigma2_, s2, rtol=1e-9)
    np.testing.assert_allclose(model.log_likelihood_, ll, rtol=1e-10)
    np.testing.assert_allclose(model.log_likelihood(omega, lam), ll, rtol=1e-10)
    np.testing.assert_allclose(model.omega_, omega, rtol=1e-14)
    assert model.nugget_ == lam


def test_polynomial_basis_column_order():
    X = np.array([[2.0, 3.0, 5.0]])
    np.testing.assert_array_equal(polynomial_basis(X, 0), [[1.0]])
    np.testing.assert_array_equal(polynomial_basis(X, 1), [[1, 2, 3, 5]])
    np.testing.assert_array_equal(polynomial_basis(X, 2), [[1, 2, 3, 5, 4, 6, 10, 9, 15, 25]])


def test_callable_trend_equals_named_trend():
    X, y = design(smooth3d, 30, [-1] * 3, [1] * 3, seed=11, noise=0.05)
    kw = dict(omega0=[1.0, 0.5, 0.8], nugget=1e-2, optimize=False)
    named = UniversalKriging(trend="linear", **kw).fit(X, y)
    call = UniversalKriging(trend=lambda Z: np.column_stack([np.ones(len(Z)), Z]), **kw).fit(X, y)
    Xt = design(smooth3d, 10, [-1] * 3, [1] * 3, seed=12)[0]
    m1, s1 = named.predict(Xt, return_std=True)
    m2, s2 = call.predict(Xt, return_std=True)
    np.testing.assert_allclose(m1, m2, rtol=1e-9, atol=1e-10)
    np.testing.assert_allclose(s1, s2, rtol=1e-8)
    np.testing.assert_allclose(named.mu_, call.mu_, rtol=1e-8, atol=1e-10)


# ----------------------------------------------------------------------------- multi-output
def test_multi_output_equals_separate_fits_and_shapes():
    X, y1 = design(smooth3d, 40, [-1] * 3, [1] * 3, seed=13, noise=0.05)
    y2 = np.cos(X[:, 0]) * 3.0 + X[:, 2]
    Y = np.column_stack([y1, y2])
    multi = UniversalKriging(trend="linear", random_state=1).fit(X, Y)
    Xt = X[:7] + 0.05
    mean, std = multi.predict(Xt, return_std=True)
    _, cov = multi.predict(Xt, return_cov=True)
    assert multi.omega_.shape == (2, 3) and multi.mu_.shape == (2, 4)
    assert multi.sigma2_.shape == (2,) and multi.nugget_.shape == (2,)
    assert multi.log_likelihood_.shape == (2,)
    assert mean.shape == (7, 2) and std.shape == (7, 2) and cov.shape == (7, 7, 2)
    for j, yj in enumerate((y1, y2)):
        single = UniversalKriging(trend="linear", random_state=1).fit(X, yj)
        np.testing.assert_allclose(multi.omega_[j], single.omega_, rtol=1e-10)
        mj, sj = single.predict(Xt, return_std=True)
        np.testing.assert_allclose(mean[:, j], mj, rtol=1e-10, atol=1e-12)
        np.testing.assert_allclose(std[:, j], sj, rtol=1e-8)
        np.testing.assert_allclose(cov[:, :, j], single.predict(Xt, return_cov=True)[1],
                                   rtol=1e-8, atol=1e-14)


def test_single_output_shapes():
    X, y = design(sine1d, 20, [0], [3], seed=14)
    model = UniversalKriging(random_state=0).fit(X, y)
    assert model.omega_.shape == (1,) and model.mu_.shape == (1,)
    assert isinstance(model.sigma2_, float) and isinstance(model.nugget_, float)
    m, c = model.predict(X[:4], return_cov=True)
    assert m.shape == (4,) and c.shape == (4, 4)
    # 2-D Y with one column keeps the multi-output shapes
    m2 = UniversalKriging(random_state=0).fit(X, y[:, None]).predict(X[:4])
    assert m2.shape == (4, 1)


# ----------------------------------------------------------------------------- units
def test_reported_quantities_are_in_original_units():
    """Rescaling inputs/outputs rescales theta_, mu_, sigma2_ as documented; normalize on/off
    reaches the same optimum."""
    X, y = design(sine1d, 40, [0], [5], seed=15, noise=0.1)
    a = UniversalKriging(trend="linear", random_state=0, n_restarts=4).fit(X, y)
    b = UniversalKriging(trend="linear", random_state=0, n_restarts=4).fit(10.0 * X, 100.0 * y)
    np.testing.assert_allclose(b.omega_, a.omega_ / 100.0, rtol=1e-4)
    np.testing.assert_allclose(b.sigma2_, a.sigma2_ * 1e4, rtol=1e-4)
    np.testing.assert_allclose(b.mu_, a.mu_ * [100.0, 10.0], rtol=1e-4)
    np.testing.assert_allclose(b.log_likelihood_, a.log_likelihood_ - 40 * np.log(100), rtol=1e-8)
    c = UniversalKriging(trend="linear", random_state=0, n_restarts=4, normalize=False).fit(X, y)
    np.testing.assert_allclose(c.log_likelihood_, a.log_likelihood_, rtol=1e-6)
    np.testing.assert_allclose(c.omega_, a.omega_, rtol=1e-3)


# ----------------------------------------------------------------------------- trend recovery
def test_trend_recovery_linear_plus_gp_draw():
    rng = np.random.default_rng(16)
    n = 150
    X = rng.uniform(0, 10, (n, 2))
    omega = np.array([0.3, 0.5])
    R = np.exp(-(((X[:, None] - X[None]) ** 2) * omega).sum(-1))
    draw = np.linalg.cholesky(R + 1e-8 * np.eye(n)) @ rng.standard_normal(n)
    true_mu = np.array([5.0, 2.0, -3.0])
    y = true_mu[0] + X @ true_mu[1:] + 0.5 * draw + 0.01 * rng.standard_normal(n)
    model = UniversalKriging(trend="linear", random_state=0).fit(X, y)
    # the GLS estimator's std for these coefficients is ~0.1 (intercept) and ~0.02 (slopes)
    np.testing.assert_allclose(model.mu_, true_mu, atol=0.5)
    np.testing.assert_allclose(model.mu_[1:], true_mu[1:], atol=0.1)
    np.testing.assert_allclose(model.omega_, omega, rtol=0.5)


# ----------------------------------------------------------------------------- determinism
def test_same_random_state_same_theta():
    X, y = design(smooth3d, 50, [-1] * 3, [1] * 3, seed=17, noise=0.1)
    a = UniversalKriging(n_restarts=3, random_state=5).fit(X, y)
    b = UniversalKriging(n_restarts=3, random_state=5).fit(X, y)
    np.testing.assert_array_equal(a.omega_, b.omega_)
    assert a.nugget_ == b.nugget_
    np.testing.assert_array_equal(a.predict(X[:5]), b.predict(X[:5]))


def test_restarts_never_worse_than_single_start():
    X, y = design(branin, 40, [-5, 0], [10, 15], seed=18, noise=0.1)
    one = UniversalKriging(n_restarts=0).fit(X, y)
    many = UniversalKriging(n_restarts=5, random_state=0).fit(X, y)
    assert many.log_likelihood_ >= one.log_likelihood_ - 1e-9
