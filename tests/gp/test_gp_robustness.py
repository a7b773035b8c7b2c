"""Bad inputs and numerically hard data: clear errors or documented recoveries."""

from __future__ import annotations

import warnings

import numpy as np
import pytest
from gp_helpers import design, sine1d, smooth3d

from rehabgp.gp import UniversalKriging


@pytest.fixture
def data():
    return design(smooth3d, 30, [-1] * 3, [1] * 3, seed=21, noise=0.05)


def test_duplicate_inputs_with_zero_nugget_jitter_warning(data):
    X, y = data
    X = np.vstack([X, X[:5]])
    y = np.concatenate([y, y[:5]])
    with pytest.warns(RuntimeWarning, match=r"added jitter 1e-\d+ .* \(near-\)duplicates"):
        model = UniversalKriging(nugget=0.0, omega0=1.0, optimize=False).fit(X, y)
    assert 0 < model.jitter_ <= 1e-2 and model.nugget_ == model.jitter_
    mean, std = model.predict(X, return_std=True)
    assert np.all(np.isfinite(mean)) and np.all(np.isfinite(std))
    np.testing.assert_allclose(mean, y, atol=1e-3 * np.ptp(y))


def test_duplicate_inputs_with_noisy_targets_estimate_the_nugget(data):
    X, y = data
    rng = np.random.default_rng(0)
    X = np.vstack([X, X])
    y = np.concatenate([y, y + 0.1 * rng.standard_normal(y.size)])
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        model = UniversalKriging(random_state=0).fit(X, y)
    assert model.jitter_ == 0.0
    assert model.nugget_ > 1e-3  # the replicates reveal the noise
    assert np.all(np.isfinite(model.predict(X, return_std=True)[1]))


def test_near_singular_correlation_raises_jitter_step_by_step():
    X = np.linspace(0, 1, 40)[:, None]
    y = np.sin(X[:, 0])
    model = UniversalKriging(omega0=1e-3, nugget=0.0, optimize=False)
    with pytest.warns(RuntimeWarning, match=r"Cholesky factorisation .* failed at lambda=0"):
        model.fit(X, y)
    assert model.jitter_ in [10.0**k for k in range(-14, -1)]
    # the recovered model still fits the smooth data (the jitter acts as a tiny nugget, which at
    # this extreme correlation length smooths by ~0.5 % of the range)
    np.testing.assert_allclose(model.predict(X), y, atol=1e-2 * np.ptp(y))


def test_constant_targets_warn_and_predict_the_constant(data):
    X, _ = data
    y = np.full(X.shape[0], 3.25)
    with pytest.warns(RuntimeWarning, match="reproduces the data exactly"):
        model = UniversalKriging(random_state=0).fit(X, y)
    mean, std = model.predict(X[:5] + 0.3, return_std=True)
    np.testing.assert_allclose(mean, 3.25, rtol=1e-14)
    np.testing.assert_array_equal(std, 0.0)
    assert model.sigma2_ == 0.0 and model.log_likelihood_ == np.inf
    np.testing.assert_allclose(model.mu_, [3.25], rtol=1e-14)


def test_one_constant_output_among_several(data):
    X, y = data
    Y = np.column_stack([y, np.full(y.size, -1.0)])
    with pytest.warns(RuntimeWarning, match="output 1: the trend reproduces"):
        model = UniversalKriging(random_state=0).fit(X, Y)
    assert np.isfinite(model.log_likelihood_[0]) and model.sigma2_[1] == 0.0
    np.testing.assert_allclose(model.predict(X[:3])[:, 1], -1.0)


def test_constant_input_column_is_harmless(data):
    X, y = data
    X = X.copy()
    X[:, 1] = 7.0
    model = UniversalKriging(random_state=0).fit(X, y)
    assert np.all(np.isfinite(model.omega_))
    assert np.all(np.isfinite(model.predict(X, return_std=True)[1]))


@pytest.mark.parametrize(("trend", "n"), [("constant", 1), ("linear", 4), ("quadratic", 10)])
def test_fewer_samples_than_basis_functions(trend, n):
    X, y = design(smooth3d, n, [-1] * 3, [1] * 3, seed=22)
    with pytest.raises(ValueError, match=r"more samples than trend basis functions: got n="):
        UniversalKriging(trend=trend).fit(X, y)


def test_rank_deficient_trend_basis():
    X = np.repeat(np.array([[0.0, 0.0], [1.0, 1.0]]), 6, axis=0)  # only two distinct points
    y = np.arange(12.0)
    with pytest.raises(ValueError, match=r"trend basis matrix has rank 2 < p=3"):
        UniversalKriging(trend="linear", nugget=0.1).fit(X, y)


@pytest.mark.parametrize("bad", [np.nan, np.inf, -np.inf])
def test_nonfinite_data(data, bad):
    X, y = data
    Xb = X.copy()
    Xb[3, 1] = bad
    yb = y.copy()
    yb[0] = bad
    with pytest.raises(ValueError, match=r"X must contain only finite values"):
        UniversalKriging().fit(Xb, y)
    with pytest.raises(ValueError, match=r"Y must contain only finite values"):
        UniversalKriging().fit(X, yb)
    model = UniversalKriging(optimize=False).fit(X, y)
    with pytest.raises(ValueError, match=r"X must contain only finite values"):
        model.predict(Xb)


def test_wrong_shapes(data):
    X, y = data
    with pytest.raises(ValueError, match=r"X must have 2 dimension\(s\), got shape \(30,\)"):
        UniversalKriging().fit(X[:, 0], y)
    with pytest.raises(ValueError, match=r"Y must have as many rows as X \(30\), got shape \(29"):
        UniversalKriging().fit(X, y[:-1])
    with pytest.raises(ValueError, match=r"Y must have 1 or 2 dimension\(s\)"):
        UniversalKriging().fit(X, y[:, None, None])
    with pytest.raises(TypeError, match=r"X must be array-like of real numbers"):
        UniversalKriging().fit([["a", "b"]], [1.0])
    model = UniversalKriging(optimize=False).fit(X, y)
    with pytest.raises(ValueError, match=r"X must have shape \(n, 3\), got \(4, 2\)"):
        model.predict(X[:4, :2])
    with pytest.raises(ValueError, match=r"omega must have shape \(3,?\), got \(2,\)"):
        model.log_likelihood([1.0, 2.0], 0.1)
    with pytest.raises(ValueError, match=r"omega0 must have shape \(3,?\)"):
        UniversalKriging(omega0=[1.0, 1.0]).fit(X, y)


@pytest.mark.parametrize(
    ("kwargs", "exc", "match"),
    [
        ({"trend": "cubic"}, ValueError, r"trend must be one of 'constant', .* or a callable"),
        ({"nugget": "auto"}, ValueError, r"nugget must be 'estimate' or a float >= 0, got 'auto'"),
        ({"nugget": -1.0}, ValueError, r"nugget must be >= 0.0, got -1.0"),
        ({"omega_bounds": (2.0, 1.0)}, ValueError, r"omega_bounds must satisfy low <= high"),
        ({"omega_bounds": 3.0}, TypeError, r"omega_bounds must be a pair \(low, high\)"),
        ({"omega_bounds": (0.0, 1.0)}, ValueError, r"omega_bounds\[0\] must be > 0.0, got 0.0"),
        ({"nugget_bounds": (1e-3, np.inf)}, ValueError, r"nugget_bounds\[1\] must be finite"),
        ({"omega0": -1.0}, ValueError, r"omega0 must be > 0.0, got -1.0"),
        ({"omega0": 100.0, "omega_bounds": (1e-2, 10.0)}, ValueError,
         r"omega0 must lie within omega_bounds"),
        ({"n_restarts": -1}, ValueError, r"n_restarts must be >= 0, got -1"),
        ({"n_restarts": 1.5}, TypeError, r"n_restarts must be an integer, got 1.5"),
        ({"optimize": "yes"}, TypeError, r"optimize must be a bool, got 'yes'"),
        ({"normalize": 1}, TypeError, r"normalize must be a bool, got 1"),
        ({"random_state": "seed"}, TypeError, r"random_state must be an integer, got 'seed'"),
    ],
)
def test_bad_hyperparameters_fail_in_fit(data, kwargs, exc, match):
    X, y = data
    model = UniversalKriging(**kwargs)  # stored unmodified, checked in fit
    for k, v in kwargs.items():
        assert getattr(model, k) is v
    with pytest.raises(exc, match=match):
        model.fit(X, y)


def test_bad_prediction_and_likelihood_arguments(data):
    X, y = data
    model = UniversalKriging(optimize=False).fit(X, y)
    with pytest.raises(ValueError, match=r"return_std and return_cov cannot both be True"):
        model.predict(X, return_std=True, return_cov=True)
    with pytest.raises(TypeError, match=r"include_noise must be a bool, got 'no'"):
        model.predict(X, include_noise="no")
    with pytest.raises(ValueError, match=r"output must be < n_outputs_=1, got 1"):
        model.log_likelihood(1.0, 0.1, output=1)
    with pytest.raises(ValueError, match=r"nugget must be >= 0.0, got -0.1"):
        model.log_likelihood(1.0, -0.1)


@pytest.mark.filterwarnings("ignore::DeprecationWarning")  # compiled_arrays, fast_predictor
def test_unfitted_model_errors():
    model = UniversalKriging()
    for call in (lambda: model.predict(np.zeros((1, 1))), model.compiled_arrays,
                 model.fast_predictor, lambda: model.log_likelihood(1.0, 0.0),
                 lambda: model.save("never.npz")):
        with pytest.raises(ValueError, match=r"not fitted yet; call fit\(X, Y\)"):
            call()


def test_bad_callable_trend(data):
    X, y = data
    with pytest.raises(ValueError, match=r"trend callable must return an array of shape \(30, p\)"):
        UniversalKriging(trend=lambda Z: np.ones(len(Z))).fit(X, y)
    with pytest.raises(ValueError, match=r"trend callable failed on an array of shape \(30, 3\)"):
        UniversalKriging(trend=lambda Z: Z @ np.ones((2, 2))).fit(X, y)


def test_refit_on_new_data_replaces_state(data):
    X, y = data
    model = UniversalKriging(random_state=0).fit(X, y)
    X1, y1 = design(sine1d, 25, [0], [4], seed=23)
    model.fit(X1, np.column_stack([y1, -y1]))
    assert model.omega_.shape == (2, 1) and model.predict(X1[:2]).shape == (2, 2)
