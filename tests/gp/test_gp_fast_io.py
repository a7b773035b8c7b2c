"""Compiled single-point predictors and npz persistence of UniversalKriging."""

from __future__ import annotations

import math
import os
import zipfile

import numba
import numpy as np
import pytest
from gp_helpers import design, smooth3d
from numba.core.runtime import _nrt_python as nrt
from numba.core.runtime import rtsys

from rehabgp._io import FormatError, load_container, save_container
from rehabgp.gp import (
    UniversalKriging,
    point_mean,
    point_mean_std,
    point_workspace,
    predict_mean_point,
)
from rehabgp.gp.kernels import EXP_NEG_MIN, exp_neg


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


@pytest.mark.filterwarnings("ignore::DeprecationWarning")  # deprecated 0.6.0, see test_deprecation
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
    np.testing.assert_allclose(omega / x_scale**2, model.omega_, rtol=1e-14)


@pytest.mark.filterwarnings("ignore::DeprecationWarning")  # deprecated 0.6.0, see test_deprecation
def test_predict_mean_point_equals_predict(fitted):
    model, Xt = fitted
    arrs = model.compiled_arrays()
    out = np.empty(2)
    ref = model.predict(Xt)
    for i, z in enumerate(Xt):
        predict_mean_point(z, *arrs, out)
        np.testing.assert_allclose(out, ref[i], rtol=0, atol=1e-10)


@pytest.mark.parametrize("noise", [False, True])
def test_point_mean_std_equals_predict(fitted, noise):
    model, Xt = fitted
    pm = model.point_model(include_noise=noise)
    work, mo, so = point_workspace(pm), np.empty(2), np.empty(2)
    ref_m, ref_s = model.predict(Xt, return_std=True, include_noise=noise)
    for i, z in enumerate(Xt):
        point_mean_std(pm, z, work, mo, so)
        np.testing.assert_allclose(mo, ref_m[i], rtol=1e-10, atol=1e-12)
        np.testing.assert_allclose(so, ref_s[i], rtol=1e-10, atol=1e-12)
        point_mean(pm, z, work, mo)
        np.testing.assert_allclose(mo, ref_m[i], rtol=1e-10, atol=1e-12)


@pytest.mark.filterwarnings("ignore::DeprecationWarning")  # deprecated 0.6.0, see test_deprecation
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


@pytest.mark.filterwarnings("ignore::DeprecationWarning")  # deprecated 0.6.0, see test_deprecation
def test_fast_predictor_single_output_returns_floats():
    X, y = design(smooth3d, 30, [-1] * 3, [1] * 3, seed=33, noise=0.05)
    model = UniversalKriging(trend="linear", random_state=0).fit(X, y)
    fp = model.fast_predictor()
    mean, std = fp(X[0], return_std=True, include_noise=True)
    assert isinstance(mean, float) and isinstance(std, float)
    ref_m, ref_s = model.predict(X[:1], return_std=True, include_noise=True)
    assert abs(mean - ref_m[0]) < 1e-10 and abs(std - ref_s[0]) < 1e-10


@numba.njit
def _loop(Z, pm, work, mo, res):
    for i in range(Z.shape[0]):
        point_mean(pm, Z[i], work, mo)
        res[i] = mo[0]


@numba.njit
def _exp_all(x, out):
    for i in range(x.shape[0]):
        out[i] = exp_neg(x[i])


def test_exp_neg_is_within_one_ulp_of_math_exp_over_the_whole_range():
    rng = np.random.default_rng(5)
    x = -np.concatenate([np.linspace(0.0, 760.0, 400_001), rng.exponential(2.0, 100_000),
                         np.array([0.0, 1e-300, 5e-324, 1e-8, np.log(2) / 2, 745.2, 1e308])])
    y = np.empty_like(x)
    _exp_all(x, y)
    ref = np.array([math.exp(v) for v in x])
    normal = x >= EXP_NEG_MIN
    assert ref[normal].min() >= np.finfo(float).tiny
    assert np.max(np.abs(y - ref)[normal] / np.spacing(ref[normal])) <= 1.0
    assert np.all(y[~normal] == 0.0) and np.max(ref[~normal]) < 2.3e-308
    assert exp_neg(0.0) == 1.0 and exp_neg(-np.inf) == 0.0 and np.isnan(exp_neg(np.nan))


def test_point_mean_correlations_are_math_exp_to_one_ulp():
    """The vectorised loop of the point mean (reassociating its sum) keeps exp_neg exact."""
    X, y = design(smooth3d, 200, [-1, 0, 2], [1, 3, 3], seed=36, noise=0.05)
    model = UniversalKriging(omega0=[3.0, 1.0, 2.0], nugget=1e-3, optimize=False).fit(X, y)
    pm = model.point_model()
    work, mo = point_workspace(pm), np.empty(1)
    z = np.array([0.1, 1.2, 2.5])
    point_mean(pm, z, work, mo)
    zs = (z - pm.x_shift) / pm.x_scale

    def dist(c):  # the summation order of the kernels (wsqdist)
        s = 0.0
        for k in range(3):
            t = c[k] - zs[k]
            s += pm.omega[0, k] * t * t
        return s

    ref = np.array([math.exp(-dist(c)) for c in pm.centers])
    kv = work[3 : 3 + 200]
    assert np.max(np.abs(kv - ref) / np.spacing(ref)) <= 1.0


@numba.njit
def _loop_std(Z, pm, work, mo, so, res):
    for i in range(Z.shape[0]):
        point_mean_std(pm, Z[i], work, mo, so)
        res[i] = so[1]


def test_callable_from_numba_without_allocation(fitted):
    model, Xt = fitted
    pm = model.point_model()
    work, mo, so, res = point_workspace(pm), np.empty(2), np.empty(2), np.empty(len(Xt))
    _loop(Xt, pm, work, mo, res)
    _loop_std(Xt, pm, work, mo, so, res)
    np.testing.assert_allclose(res, model.predict(Xt, return_std=True)[1][:, 1], rtol=1e-10,
                               atol=1e-12)
    _loop(Xt, pm, work, mo, res)
    np.testing.assert_allclose(res, model.predict(Xt)[:, 0], rtol=1e-10)

    # Passing arrays from Python into numba costs a fixed number of NRT allocations per call;
    # a loop over 1 point and over 20 points must cost the same, i.e. none per prediction.
    def cost(Z):
        before = rtsys.get_allocation_stats().alloc
        _loop(Z, pm, work, mo, res)
        _loop_std(Z, pm, work, mo, so, res)
        return rtsys.get_allocation_stats().alloc - before

    nrt.memsys_enable_stats()
    try:
        few, many = cost(Xt[:1]), cost(Xt)
    finally:
        nrt.memsys_disable_stats()
    assert few == many


@pytest.mark.filterwarnings("ignore::DeprecationWarning")  # deprecated 0.6.0, see test_deprecation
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
    # exact by construction: load copies every fitted array back (test_gp_persistence.py)
    for attr in ("omega_", "nugget_", "mu_", "sigma2_", "log_likelihood_"):
        np.testing.assert_array_equal(getattr(loaded, attr), getattr(model, attr))
    m0, s0 = model.predict(Xt, return_std=True)
    m1, s1 = loaded.predict(Xt, return_std=True)
    np.testing.assert_array_equal(m0, m1)
    np.testing.assert_array_equal(s0, s1)
    for a, b in zip(model.point_model(), loaded.point_model()):
        np.testing.assert_array_equal(a, b)


def test_save_load_single_output_and_fixed_settings(tmp_path):
    X, y = design(smooth3d, 30, [-1] * 3, [1] * 3, seed=35, noise=0.05)
    model = UniversalKriging(omega0=[1.0, 2.0, 0.5], omega_bounds=(1e-2, 50.0), nugget=1e-3,
                             optimize=False, normalize=False, random_state=3).fit(X, y)
    model.save(tmp_path / "m.npz")
    loaded = UniversalKriging.load(tmp_path / "m.npz")
    assert loaded.get_params()["omega_bounds"] == (1e-2, 50.0)
    np.testing.assert_array_equal(loaded.omega0, [1.0, 2.0, 0.5])
    assert loaded.nugget == 1e-3 and loaded.normalize is False and loaded.random_state == 3
    assert loaded.predict(X[:3]).shape == (3,)
    np.testing.assert_array_equal(loaded.predict(X[:3]), model.predict(X[:3]))


def test_load_truncated_file(fitted, tmp_path):
    model, _ = fitted
    path = tmp_path / "gp.npz"
    model.save(path)
    raw = path.read_bytes()
    path.write_bytes(raw[: len(raw) // 2])
    with pytest.raises(FormatError, match=r"corrupt or unreadable file"):
        UniversalKriging.load(path)
    with pytest.raises(FormatError, match=r"no such file"):
        UniversalKriging.load(tmp_path / "missing.npz")


def test_load_foreign_and_future_files(fitted, tmp_path):
    model, _ = fitted
    foreign = tmp_path / "foreign.npz"
    np.savez(foreign, a=np.arange(3))
    with pytest.raises(FormatError, match=r"not a rehabgp file"):
        UniversalKriging.load(foreign)
    path = tmp_path / "gp.npz"
    model.save(path)
    meta, arrays = load_container(path, "rehabgp.gp.UniversalKriging", 3)
    kind = "rehabgp.gp.UniversalKriging"
    save_container(tmp_path / "v99.npz", kind, 99, meta, arrays)
    with pytest.raises(FormatError, match=r"unsupported .* format version 99"):
        UniversalKriging.load(tmp_path / "v99.npz")
    save_container(tmp_path / "bad.npz", kind, 3, meta,
                   {**arrays, "omega_s": arrays["omega_s"][:, :2]})
    with pytest.raises(FormatError, match=r"do not match their digest"):
        UniversalKriging.load(tmp_path / "bad.npz")  # more in test_gp_persistence.py
    (tmp_path / "text.npz").write_text("hello")
    with pytest.raises(FormatError, match=r"corrupt or unreadable"):
        UniversalKriging.load(tmp_path / "text.npz")
    assert zipfile.is_zipfile(path)
    # parent folders are created as for SimulationResult.save
    model.save(tmp_path / "a" / "b" / "gp.npz")
    assert (tmp_path / "a" / "b" / "gp.npz").is_file()


@pytest.mark.parametrize("d", [1, 2, 4, 5, 7])
@pytest.mark.filterwarnings("ignore::DeprecationWarning")  # deprecated 0.6.0, see test_deprecation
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
