"""Compiled single-point predictors and npz persistence of UniversalKriging."""

from __future__ import annotations

import os
import zipfile

import numba
import numpy as np
import pytest
from gp_helpers import design, smooth3d
from numba.core.runtime import _nrt_python as nrt
from numba.core.runtime import rtsys

from rehabgp.gp import UniversalKriging, predict_mean_point, predict_point


@pytest.fixture(params=["constant", "linear", "quadratic"])
def fitted(request):
    X, y = design(smooth3d, 60, [-1, 0, 2], [1, 3, 3], seed=31, noise=0.05)
    noise = 1e-3 * np.random.default_rng(0).standard_normal(len(y))
    # both outputs noisy: with noise-free data lambda -> 1e-14, |alpha| ~ 1e5 and the two
    # summation orders of r^T alpha differ by ~1e-9 (round-off), more than the 1e-10 asked here
    Y = np.column_stack([y, np.cos(X[:, 1]) + 10.0 + noise])
    model = UniversalKriging(trend=request.param, random_state=0, n_restarts=1).fit(X, Y)
    Xt = design(smooth3d, 20, [-1.2, -0.1, 1.9], [1.2, 3.1, 3.2], seed=32)[0]
    return model, Xt


def test_compiled_arrays_layout(fitted):
    model, _ = fitted
    arrs = model.compiled_arrays()
    assert len(arrs) == 9
    Xs, x_shift, x_scale, omega, alpha, beta, code, y_shift, y_scale = arrs
    n, d, m = 60, 3, 2
    assert Xs.shape == (n, d) and x_shift.shape == x_scale.shape == (d,)
    assert omega.shape == (m, d) and alpha.shape == (m, n) and beta.shape[0] == m
    assert y_shift.shape == y_scale.shape == (m,)
    assert isinstance(code, int) and code == {"constant": 0, "linear": 1, "quadratic": 2}[
        model.trend]
    for a in arrs:
        if not isinstance(a, int):
            assert a.dtype == np.float64 and a.flags.c_contiguous
    np.testing.assert_allclose(omega / x_scale**2, model.theta_, rtol=1e-14)


def test_predict_mean_point_equals_predict(fitted):
    model, Xt = fitted
    arrs = model.compiled_arrays()
    out = np.empty(2)
    ref = model.predict(Xt)
    for i, z in enumerate(Xt):
        predict_mean_point(z, *arrs, out)
        np.testing.assert_allclose(out, ref[i], rtol=0, atol=1e-10)


@pytest.mark.parametrize("noise", [False, True])
def test_predict_point_equals_predict(fitted, noise):
    model, Xt = fitted
    arrs, sarrs = model.compiled_arrays(), model.compiled_std_arrays()
    n, p = arrs[0].shape[0], arrs[5].shape[1]
    r, u, mo, so = np.empty(n), np.empty(p), np.empty(2), np.empty(2)
    ref_m, ref_s = model.predict(Xt, return_std=True, include_noise=noise)
    for i, z in enumerate(Xt):
        predict_point(z, *arrs, *sarrs, noise, r, u, mo, so)
        np.testing.assert_allclose(mo, ref_m[i], rtol=0, atol=1e-10)
        np.testing.assert_allclose(so, ref_s[i], rtol=0, atol=1e-10)


def test_fast_predictor_wrapper(fitted):
    model, Xt = fitted
    fp = model.fast_predictor()
    ref_m, ref_s = model.predict(Xt, return_std=True)
    for i, z in enumerate(Xt):
        np.testing.assert_allclose(fp(z), ref_m[i], rtol=0, atol=1e-10)
        mean, std = fp(z, return_std=True)
        np.testing.assert_allclose(mean, ref_m[i], rtol=0, atol=1e-10)
        np.testing.assert_allclose(std, ref_s[i], rtol=0, atol=1e-10)
    with pytest.raises(ValueError, match=r"z must have shape \(3,?\), got \(2,\)"):
        fp(Xt[0, :2])


def test_fast_predictor_single_output_returns_floats():
    X, y = design(smooth3d, 30, [-1] * 3, [1] * 3, seed=33, noise=0.05)
    model = UniversalKriging(trend="linear", random_state=0).fit(X, y)
    fp = model.fast_predictor()
    mean, std = fp(X[0], return_std=True, include_noise=True)
    assert isinstance(mean, float) and isinstance(std, float)
    ref_m, ref_s = model.predict(X[:1], return_std=True, include_noise=True)
    assert abs(mean - ref_m[0]) < 1e-10 and abs(std - ref_s[0]) < 1e-10


@numba.njit
def _loop(Z, Xs, x_shift, x_scale, omega, alpha, beta, code, y_shift, y_scale, out, res):
    for i in range(Z.shape[0]):
        predict_mean_point(Z[i], Xs, x_shift, x_scale, omega, alpha, beta, code, y_shift,
                           y_scale, out)
        res[i] = out[0]


@numba.njit
def _loop_std(Z, Xs, x_shift, x_scale, omega, alpha, beta, code, y_shift, y_scale, chol, ft,
              gchol, sigma2, nugget, r, u, mo, so, res):
    for i in range(Z.shape[0]):
        predict_point(Z[i], Xs, x_shift, x_scale, omega, alpha, beta, code, y_shift, y_scale,
                      chol, ft, gchol, sigma2, nugget, False, r, u, mo, so)
        res[i] = so[1]


def test_callable_from_numba_without_allocation(fitted):
    model, Xt = fitted
    arrs, sarrs = model.compiled_arrays(), model.compiled_std_arrays()
    n, p = arrs[0].shape[0], arrs[5].shape[1]
    out, res = np.empty(2), np.empty(len(Xt))
    bufs = (np.empty(n), np.empty(p), np.empty(2), np.empty(2))
    _loop(Xt, *arrs, out, res)  # compile
    _loop_std(Xt, *arrs, *sarrs, *bufs, res)
    np.testing.assert_allclose(res, model.predict(Xt, return_std=True)[1][:, 1], atol=1e-10)
    _loop(Xt, *arrs, out, res)
    np.testing.assert_allclose(res, model.predict(Xt)[:, 0], atol=1e-10)

    # Passing arrays from Python into numba costs a fixed number of NRT allocations per call;
    # a loop over 1 point and over 20 points must cost the same, i.e. none per prediction.
    def cost(Z):
        before = rtsys.get_allocation_stats().alloc
        _loop(Z, *arrs, out, res)
        _loop_std(Z, *arrs, *sarrs, *bufs, res)
        return rtsys.get_allocation_stats().alloc - before

    nrt.memsys_enable_stats()
    try:
        few, many = cost(Xt[:1]), cost(Xt)
    finally:
        nrt.memsys_disable_stats()
    assert few == many


def test_callable_trend_is_not_compilable():
    X, y = design(smooth3d, 30, [-1] * 3, [1] * 3, seed=34)
    model = UniversalKriging(trend=lambda Z: np.ones((len(Z), 1)), optimize=False).fit(X, y)
    with pytest.raises(ValueError, match=r"callable trend cannot be compiled"):
        model.compiled_arrays()
    with pytest.raises(ValueError, match=r"callable trend cannot be compiled"):
        model.fast_predictor()
    with pytest.raises(ValueError, match=r"callable trend cannot be saved"):
        model.save("never.npz")


# ----------------------------------------------------------------------------- persistence
def test_save_load_roundtrip(fitted, tmp_path):
    model, Xt = fitted
    path = tmp_path / "gp.npz"
    model.save(path)
    assert sorted(os.listdir(tmp_path)) == ["gp.npz"]  # no temp file left behind
    loaded = UniversalKriging.load(path)
    assert loaded.get_params() == model.get_params()
    for attr in ("theta_", "nugget_", "mu_", "sigma2_", "log_likelihood_"):
        np.testing.assert_array_equal(getattr(loaded, attr), getattr(model, attr))
    m0, s0 = model.predict(Xt, return_std=True)
    m1, s1 = loaded.predict(Xt, return_std=True)
    np.testing.assert_array_equal(m0, m1)
    np.testing.assert_array_equal(s0, s1)
    for a, b in zip(model.compiled_arrays(), loaded.compiled_arrays()):
        np.testing.assert_array_equal(a, b)


def test_save_load_single_output_and_fixed_settings(tmp_path):
    X, y = design(smooth3d, 30, [-1] * 3, [1] * 3, seed=35, noise=0.05)
    model = UniversalKriging(theta0=[1.0, 2.0, 0.5], theta_bounds=(1e-2, 50.0), nugget=1e-3,
                             optimize=False, normalize=False, random_state=3).fit(X, y)
    model.save(tmp_path / "m.npz")
    loaded = UniversalKriging.load(tmp_path / "m.npz")
    assert loaded.get_params()["theta_bounds"] == (1e-2, 50.0)
    np.testing.assert_array_equal(loaded.theta0, [1.0, 2.0, 0.5])
    assert loaded.nugget == 1e-3 and loaded.normalize is False and loaded.random_state == 3
    assert loaded.predict(X[:3]).shape == (3,)
    np.testing.assert_array_equal(loaded.predict(X[:3]), model.predict(X[:3]))


def test_load_truncated_file(fitted, tmp_path):
    model, _ = fitted
    path = tmp_path / "gp.npz"
    model.save(path)
    raw = path.read_bytes()
    path.write_bytes(raw[: len(raw) // 2])
    with pytest.raises(ValueError, match=r"cannot read a UniversalKriging model from"):
        UniversalKriging.load(path)
    with pytest.raises(ValueError, match=r"cannot read a UniversalKriging model from"):
        UniversalKriging.load(tmp_path / "missing.npz")


def test_load_foreign_and_future_files(fitted, tmp_path):
    model, _ = fitted
    foreign = tmp_path / "foreign.npz"
    np.savez(foreign, a=np.arange(3))
    with pytest.raises(ValueError, match=r"is not a valid rehabgp.gp.UniversalKriging file"):
        UniversalKriging.load(foreign)
    path = tmp_path / "gp.npz"
    model.save(path)
    with np.load(path) as f:
        data = {k: f[k] for k in f.files}
    np.savez(tmp_path / "v2.npz", **{**data, "format_version": np.array(99)})
    with pytest.raises(ValueError, match=r"format_version 99 is not supported"):
        UniversalKriging.load(tmp_path / "v2.npz")
    np.savez(tmp_path / "bad.npz", **{**data, "omega_s": data["omega_s"][:, :2]})
    with pytest.raises(ValueError, match=r"omega_s must have shape \(2, 3\)"):
        UniversalKriging.load(tmp_path / "bad.npz")
    tampered = {**data, "Y": data["Y"] + 1.0}
    tampered["Y"][0, 0] += 5.0
    np.savez(tmp_path / "tampered.npz", **tampered)
    with pytest.raises(ValueError, match=r"stored log-likelihood does not match"):
        UniversalKriging.load(tmp_path / "tampered.npz")
    (tmp_path / "text.npz").write_text("hello")
    with pytest.raises(ValueError, match=r"cannot read"):
        UniversalKriging.load(tmp_path / "text.npz")
    assert zipfile.is_zipfile(path)


@pytest.mark.parametrize("d", [1, 2, 4, 5, 7])
def test_fast_predictor_any_dimension(d):
    """d <= 4 takes the scalar fast path, larger d the generic loop; both equal predict()."""
    rng = np.random.default_rng(d)
    X = rng.uniform(-2.0, 3.0, (40, d))
    y = np.sin(X).sum(axis=1) + 0.05 * rng.standard_normal(40)
    model = UniversalKriging(trend="quadratic" if d <= 2 else "linear", random_state=0,
                             n_restarts=0).fit(X, y)
    fp = model.fast_predictor()
    Xt = rng.uniform(-2.0, 3.0, (10, d))
    ref_m, ref_s = model.predict(Xt, return_std=True)
    for z, m, s in zip(Xt, ref_m, ref_s):
        mean, std = fp(z, return_std=True)
        assert abs(mean - m) < 1e-10 and abs(std - s) < 1e-10
        assert abs(fp(z) - m) < 1e-10
