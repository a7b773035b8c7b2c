"""Streaming updates, the sparse model, the compiled point model of both, and size guards."""

from __future__ import annotations

import copy
import pickle

import numpy as np
import pytest
from gp_helpers import design, smooth3d

from rehabgp._io import FormatError
from rehabgp.gp import (
    SparseUniversalKriging,
    UniversalKriging,
    make_gp,
    point_mean,
    point_mean_std,
    point_workspace,
)
from rehabgp.gp.factor import backward_solve, chol_drop_leading, forward_solve, packed_size

TRENDS = ["constant", "linear", "quadratic"]


def _data(n, seed, noise=0.05):
    return design(smooth3d, n, [-1, 0, 2], [1, 3, 3], seed=seed, noise=noise)


def _same(a, b, Xt, rtol=1e-8):
    ma, sa = a.predict(Xt, return_std=True)
    mb, sb = b.predict(Xt, return_std=True)
    np.testing.assert_allclose(ma, mb, rtol=rtol, atol=rtol * np.abs(mb).max())
    np.testing.assert_allclose(sa, sb, rtol=rtol, atol=rtol * np.abs(sb).max())
    np.testing.assert_allclose(a.sigma2_, b.sigma2_, rtol=rtol)
    np.testing.assert_allclose(a.mu_, b.mu_, rtol=rtol, atol=rtol * np.abs(b.mu_).max())
    np.testing.assert_allclose(a.log_likelihood_, b.log_likelihood_, rtol=rtol)


# ----------------------------------------------------------------------------- streaming
@pytest.mark.parametrize("trend", TRENDS)
def test_update_equals_fresh_fit_at_fixed_hyperparameters(trend):
    X, y = _data(70, 1)
    Xt = _data(15, 2)[0]
    model = UniversalKriging(trend=trend, random_state=0, n_restarts=1).fit(X[:50], y[:50])
    assert model.update(X[50:], y[50:]) is model
    fresh = UniversalKriging(trend=trend, omega0=model.omega_, nugget=model.nugget_,
                             optimize=False).fit(X, y)
    _same(model, fresh, Xt)
    model.update(X[:1] + 0.01, y[:1])  # one more sample, k = 1
    fresh = UniversalKriging(trend=trend, omega0=model.omega_, nugget=model.nugget_,
                             optimize=False).fit(np.vstack([X, X[:1] + 0.01]),
                                                 np.append(y, y[:1]))
    _same(model, fresh, Xt)


def test_single_sample_updates_across_buffer_growth_equal_fresh_fit():
    X, y = _data(90, 21)
    Y = np.column_stack([y, np.cos(X[:, 0]) + 0.05 * np.random.default_rng(1).standard_normal(90)])
    Xt = _data(12, 22)[0]
    model = UniversalKriging(trend="quadratic", random_state=0, n_restarts=0).fit(X[:30], Y[:30])
    for i in range(30, 90):  # capacity 30 -> 60 -> 120, predictions in between (lazy alpha)
        model.update(X[i : i + 1], Y[i : i + 1])
        if i in (31, 59, 60, 89):
            for j in range(2):
                fresh = UniversalKriging(trend="quadratic", omega0=model.omega_[j],
                                         nugget=model.nugget_[j], optimize=False).fit(
                    X[: i + 1], Y[: i + 1, j])
                m, s = model.predict(Xt, return_std=True)
                mf, sf = fresh.predict(Xt, return_std=True)
                np.testing.assert_allclose(m[:, j], mf, rtol=1e-8, atol=1e-8 * np.abs(mf).max())
                np.testing.assert_allclose(s[:, j], sf, rtol=1e-8, atol=1e-8 * sf.max())
                for a, b in (("mu_", "mu_"), ("sigma2_", "sigma2_"),
                             ("log_likelihood_", "log_likelihood_")):
                    np.testing.assert_allclose(getattr(model, a)[j], getattr(fresh, b),
                                               rtol=1e-8, atol=1e-8)
    np.testing.assert_array_equal(model.X_train_, X)


def test_update_with_a_duplicate_sample_fails_and_leaves_the_model_unchanged():
    X, y = _data(40, 23)
    Xt = _data(8, 24)[0]
    model = UniversalKriging(nugget=0.0, omega0=[0.5, 0.5, 0.5], optimize=False).fit(X, y)
    before = model.predict(Xt, return_std=True)
    ll = model.log_likelihood_
    with pytest.raises(ValueError, match=r"sample 41 .*not positive definite.*duplicate"):
        model.update(np.vstack([X[5:6] + 0.2, X[3:4]]), [0.0, y[3]])  # the 2nd is a duplicate
    assert model.X_train_.shape == (40, 3) and model.log_likelihood_ == ll
    for a, b in zip(model.predict(Xt, return_std=True), before):
        np.testing.assert_array_equal(a, b)
    model.update(X[:1] + 0.3, y[:1])  # and it still updates exactly
    fresh = UniversalKriging(nugget=0.0, omega0=[0.5, 0.5, 0.5], optimize=False).fit(
        np.vstack([X, X[:1] + 0.3]), np.append(y, y[:1]))
    _same(model, fresh, Xt, rtol=1e-7)


def test_single_sample_duplicate_fails_before_any_change():
    X, y = _data(30, 25)
    Xt = _data(6, 26)[0]
    model = UniversalKriging(nugget=0.0, omega0=[0.5, 0.5, 0.5], optimize=False).fit(X, y)
    model.update(X[:1] + 0.3, y[:1])
    before = model.predict(Xt, return_std=True), model.log_likelihood_, model.mu_
    with pytest.raises(ValueError, match=r"sample 31 .*not positive definite"):
        model.update(X[7:8], y[7:8])
    assert model.X_train_.shape == (31, 3)
    for a, b in zip((*model.predict(Xt, return_std=True), model.log_likelihood_, model.mu_),
                    (*before[0], *before[1:])):
        np.testing.assert_array_equal(a, b)


def test_update_rejects_nonfinite_samples_before_any_change():
    X, y = _data(30, 27)
    model = UniversalKriging(optimize=False, max_samples=30).fit(X, y)
    for Xn, yn, name in ((np.array([[0.1, np.nan, 1.0]]), [0.5], "X_new"),
                         (X[:2] + 0.1, [0.5, np.inf], "Y_new")):
        with pytest.raises(ValueError, match=name + " must contain only finite values"):
            model.update(Xn, yn)  # the budget would drop the oldest samples first
        np.testing.assert_array_equal(model.X_train_, X)
    with pytest.raises(TypeError, match="X_new must be array-like"):
        model.update([["a", "b", "c"]], [1.0])
    model.update([[0.1, 1.2, 1.0]], [0.5])  # lists are converted
    np.testing.assert_array_equal(model.X_train_[-1], [0.1, 1.2, 1.0])


def test_update_with_a_callable_trend_equals_fresh_fit():
    X, y = _data(60, 28)
    Xt = _data(10, 29)[0]

    def trend(Z):
        return np.column_stack([np.ones(len(Z)), np.sin(Z[:, 0])])

    model = UniversalKriging(trend=trend, random_state=0, n_restarts=0).fit(X[:40], y[:40])
    for i in range(40, 60, 5):
        model.update(X[i : i + 5], y[i : i + 5])
    fresh = UniversalKriging(trend=trend, omega0=model.omega_, nugget=model.nugget_,
                             optimize=False).fit(X, y)
    _same(model, fresh, Xt)


def test_point_model_after_single_updates_equals_a_fresh_fit():
    X, y = _data(75, 30)
    Xt = _data(8, 31)[0]
    model = UniversalKriging(trend="linear", random_state=0, n_restarts=0).fit(X[:40], y[:40])
    for i in range(40, 75):  # the capacity doubles at 41; no prediction in between
        model.update(X[i : i + 1], y[i : i + 1])
    pm = model.point_model()
    fresh = UniversalKriging(trend="linear", omega0=model.omega_, nugget=model.nugget_,
                             optimize=False).fit(X, y)
    ref_m, ref_s = fresh.predict(Xt, return_std=True)
    work, mo, so = point_workspace(pm), np.empty(1), np.empty(1)
    for z, rm, rs in zip(Xt, ref_m, ref_s):
        point_mean_std(pm, z, work, mo, so)
        np.testing.assert_allclose(mo[0], rm, rtol=1e-8, atol=1e-8 * np.abs(ref_m).max())
        np.testing.assert_allclose(so[0], rs, rtol=1e-8, atol=1e-8 * ref_s.max())


def test_updated_model_copies_pickles_and_saves(tmp_path):
    X, y = _data(50, 32)
    Xt = _data(6, 33)[0]
    model = UniversalKriging(random_state=0, n_restarts=0).fit(X[:45], y[:45])
    model.update(X[45:], y[45:])  # the attributes that follow the samples are rebuilt lazily
    copies = [copy.deepcopy(model), pickle.loads(pickle.dumps(model))]
    model.save(tmp_path / "m.rgp")
    copies.append(UniversalKriging.load(tmp_path / "m.rgp"))
    for c in copies:
        _same(c, model, Xt, rtol=1e-12)
        np.testing.assert_array_equal(c.X_train_, X)
    with pytest.raises(AttributeError, match="no attribute 'mu'"):
        model.mu  # only the listed attributes are rebuilt


@pytest.mark.parametrize("n", [40, 43])  # a multiple of the 4-row blocks, and a remainder
def test_triangular_solves_on_the_live_rows_of_a_packed_buffer(n):
    rng = np.random.default_rng(2)
    A = rng.standard_normal((n, n))
    L = np.linalg.cholesky(A @ A.T + n * np.eye(n))
    buf = np.full(packed_size(64), np.nan)  # rows beyond the live n are never read
    buf[: packed_size(n)] = np.concatenate([L[i, : i + 1] for i in range(n)])
    b = rng.standard_normal(64)
    x = b.copy()
    forward_solve(buf, n, x)
    np.testing.assert_allclose(x[:n], np.linalg.solve(L, b[:n]), rtol=1e-12)
    np.testing.assert_array_equal(x[n:], b[n:])
    x = b.copy()
    backward_solve(buf, n, x)
    np.testing.assert_allclose(x[:n], np.linalg.solve(L.T, b[:n]), rtol=1e-12)
    np.testing.assert_array_equal(x[n:], b[n:])


@pytest.mark.parametrize("budget", [60, 20])  # drop by rank-one updates / windowed refactor
def test_update_with_budget_equals_fresh_fit_on_kept_samples(budget):
    X, y = _data(80, 3)
    Y = np.column_stack([y, np.cos(X[:, 0]) + 0.05 * np.random.default_rng(0).standard_normal(80)])
    Xt = _data(10, 4)[0]
    model = UniversalKriging(trend="linear", random_state=0, n_restarts=0).fit(X[:50], Y[:50])
    model.update(X[50:], Y[50:], max_samples=budget)
    assert model.X_train_.shape == (budget, 3)
    np.testing.assert_array_equal(model.X_train_, X[-budget:])
    for j in range(2):
        fresh = UniversalKriging(trend="linear", omega0=model.omega_[j],
                                 nugget=model.nugget_[j], optimize=False).fit(
            X[-budget:], Y[-budget:, j])
        m, s = model.predict(Xt, return_std=True)
        mf, sf = fresh.predict(Xt, return_std=True)
        np.testing.assert_allclose(m[:, j], mf, rtol=1e-8, atol=1e-8 * np.abs(mf).max())
        np.testing.assert_allclose(s[:, j], sf, rtol=1e-8, atol=1e-8 * sf.max())


def test_constructor_budget_and_refit():
    X, y = _data(60, 5)
    model = UniversalKriging(max_samples=40, random_state=0, n_restarts=0).fit(X[:45], y[:45])
    np.testing.assert_array_equal(model.X_train_, X[5:45])  # fit keeps the newest too
    omega = model.omega_.copy()
    model.update(X[45:], y[45:])
    np.testing.assert_array_equal(model.X_train_, X[20:])
    np.testing.assert_array_equal(model.omega_, omega)  # not re-optimised
    model.refit()
    assert not np.array_equal(model.omega_, omega)
    assert model.X_train_.shape[0] == 40


def test_chol_drop_leading_is_the_factor_of_the_kept_block():
    rng = np.random.default_rng(0)
    A = rng.standard_normal((30, 30))
    K = A @ A.T + 30 * np.eye(30)
    L = np.linalg.cholesky(K)
    np.testing.assert_allclose(chol_drop_leading(L, 7), np.linalg.cholesky(K[7:, 7:]),
                               rtol=1e-12, atol=1e-12)


def test_update_argument_errors():
    X, y = _data(30, 6)
    model = UniversalKriging(optimize=False).fit(X, y)
    with pytest.raises(ValueError, match=r"X_new must have shape \(k, 3\), got \(2, 2\)"):
        model.update(X[:2, :2], y[:2])
    with pytest.raises(ValueError, match=r"Y_new must have shape \(2,?\)"):
        model.update(X[:2], y[:3])
    with pytest.raises(ValueError, match=r"max_samples must be >= 2"):
        model.update(X[:2], y[:2], max_samples=1)
    with pytest.raises(ValueError, match=r"not fitted yet"):
        UniversalKriging().update(X, y)


# ----------------------------------------------------------------------------- sparse
@pytest.mark.parametrize("trend", TRENDS)
def test_sparse_with_all_points_inducing_equals_exact(trend):
    X, y = _data(40, 7)
    Xt = _data(10, 8)[0]
    kw = dict(trend=trend, omega0=[1.1, 0.3, 2.0], nugget=1e-3, optimize=False)
    exact = UniversalKriging(**kw).fit(X, y)
    sparse = SparseUniversalKriging(n_inducing=40, **kw).fit(X, y)
    _same(sparse, exact, Xt, rtol=1e-7)


def test_sparse_bound_gradient_matches_finite_differences():
    from rehabgp.gp.sparse import sgpr
    from rehabgp.gp.trend import polynomial_basis

    rng = np.random.default_rng(9)
    X = rng.standard_normal((200, 3))
    y = np.sin(X).sum(1) + 0.1 * rng.standard_normal(200)
    Z, B = X[:30].copy(), polynomial_basis(X, 1)
    phi = np.log([0.3, 0.5, 0.2, 0.05])
    _, g, _ = sgpr(X, B, y, Z, np.exp(phi[:3]), np.exp(phi[3]), gradient=True)
    fd = np.empty(4)
    for k in range(4):
        e = np.zeros(4)
        e[k] = 1e-5
        up, dn = np.exp(phi + e), np.exp(phi - e)
        fd[k] = (sgpr(X, B, y, Z, up[:3], up[3])[0] - sgpr(X, B, y, Z, dn[:3], dn[3])[0]) / 2e-5
    np.testing.assert_allclose(g, fd, rtol=1e-6)


def _f4(X):
    return (np.sin(2 * X[:, 0]) + 0.5 * X[:, 1] ** 2 + np.cos(1.5 * X[:, 2]) * X[:, 0]
            + 0.3 * np.sin(3 * X[:, 3]))


@pytest.mark.slow
def test_sparse_accuracy_and_calibration_against_exact():
    rng = np.random.default_rng(10)
    n = 2000
    X = rng.uniform(-1, 1, (n, 4))
    f = _f4(X)
    s = 0.1 * np.ptp(f)
    y = f + s * rng.standard_normal(n)
    Xt = rng.uniform(-1, 1, (2000, 4))
    ft = _f4(Xt)
    yt = ft + s * rng.standard_normal(2000)
    exact = UniversalKriging(random_state=0, n_restarts=1).fit(X, y)
    sparse = SparseUniversalKriging(n_inducing=100, random_state=0, n_restarts=1).fit(X, y)
    r_exact = np.sqrt(np.mean((exact.predict(Xt) - ft) ** 2))
    mean, std = sparse.predict(Xt, return_std=True, include_noise=True)
    r_sparse = np.sqrt(np.mean((mean - ft) ** 2))
    assert r_sparse <= 1.1 * r_exact, (r_sparse, r_exact)
    coverage = np.mean(np.abs(yt - mean) <= 1.96 * std)
    assert 0.9 <= coverage <= 0.99, coverage


def test_weak_input_survives_the_subsample_restarts():
    """Regression: the restarts' 500-point subsample nearly dropped the weak 4th input
    (omega_4 standardised 0.002, RMSE 0.13 for both models); the refinement starts from raised
    omegas now (KrigingBase._refine)."""
    rng = np.random.default_rng(1)
    n = 1500
    X = rng.uniform(-1, 1, (n, 4))
    f = _f4(X)
    s = 0.1 * np.ptp(f)
    Xt = rng.uniform(-1, 1, (2000, 4))
    ft = _f4(Xt)
    y = f + s * rng.standard_normal(n)
    yt = ft + s * rng.standard_normal(2000)
    exact = UniversalKriging(random_state=0, n_restarts=0).fit(X, y)
    sparse = SparseUniversalKriging(n_inducing=50, random_state=0, n_restarts=1).fit(X, y)
    for model in (exact, sparse):
        assert model.omega_[3] * X[:, 3].var() > 0.01, model.omega_ * X.var(axis=0)
    r_exact = np.sqrt(np.mean((exact.predict(Xt) - ft) ** 2))
    mean, std = sparse.predict(Xt, return_std=True, include_noise=True)
    r_sparse = np.sqrt(np.mean((mean - ft) ** 2))
    assert r_sparse <= 1.1 * r_exact, (r_sparse, r_exact)
    coverage = np.mean(np.abs(yt - mean) <= 1.96 * std)
    assert 0.9 <= coverage <= 0.99, coverage


def test_sparse_save_load_and_factory(tmp_path):
    X, y = _data(120, 11)
    Xt = _data(10, 12)[0]
    model = make_gp("sparse", n_inducing=30, trend="linear", random_state=0, n_restarts=0)
    assert isinstance(model, SparseUniversalKriging) and model.n_inducing == 30
    model.fit(X, y)
    assert model.inducing_points_.shape == (30, 3)
    model.save(tmp_path / "s.npz")
    loaded = SparseUniversalKriging.load(tmp_path / "s.npz")
    np.testing.assert_array_equal(loaded.predict(Xt), model.predict(Xt))  # arrays copied back
    with pytest.raises(FormatError, match=r"expected a 'rehabgp.gp.UniversalKriging' file"):
        UniversalKriging.load(tmp_path / "s.npz")
    assert isinstance(make_gp("exact", trend="linear"), UniversalKriging)
    with pytest.raises(ValueError, match=r"method must be one of"):
        make_gp("dense")


def test_sparse_bad_arguments():
    X, y = _data(30, 13)
    with pytest.raises(ValueError, match=r"nugget must be > 0 for the sparse model"):
        SparseUniversalKriging(nugget=0.0).fit(X, y)
    with pytest.raises(ValueError, match=r"inducing must be one of"):
        SparseUniversalKriging(inducing="grid").fit(X, y)
    with pytest.raises(ValueError, match=r"n_inducing must be >= 1"):
        SparseUniversalKriging(n_inducing=0).fit(X, y)


# ----------------------------------------------------------------------------- point model
@pytest.mark.parametrize("noise", [False, True])
@pytest.mark.parametrize("kind", ["exact", "sparse"])
def test_point_model_equals_predict_for_both_kinds(kind, noise):
    X, y = _data(150, 14)
    Y = np.column_stack([y, np.cos(X[:, 1]) + 0.01 * np.sin(40 * X[:, 0])])
    model = make_gp(kind, n_inducing=40, trend="quadratic", random_state=0,
                    n_restarts=0).fit(X, Y)
    pm = model.point_model(include_noise=noise)
    assert pm.L2.shape[1] == (40 if kind == "sparse" else 0)
    work, mo, so = point_workspace(pm), np.empty(2), np.empty(2)
    Xt = _data(15, 15)[0]
    ref_m, ref_s = model.predict(Xt, return_std=True, include_noise=noise)
    for z, rm, rs in zip(Xt, ref_m, ref_s):
        point_mean_std(pm, z, work, mo, so)
        np.testing.assert_allclose(mo, rm, rtol=1e-10, atol=1e-12)
        np.testing.assert_allclose(so, rs, rtol=1e-10, atol=1e-12)
        point_mean(pm, z, work, mo)
        np.testing.assert_allclose(mo, rm, rtol=1e-10, atol=1e-12)


# ----------------------------------------------------------------------------- size guards
def test_size_guards_name_n_and_memory():
    X, y = _data(300, 16)
    with pytest.raises(ValueError, match=r"fit with n=300 would need about 0\.00 GiB.*sparse"):
        UniversalKriging(memory_limit=1e5).fit(X, y)
    model = UniversalKriging(optimize=False).fit(X, y)
    model.memory_limit = 1e5
    with pytest.raises(ValueError, match=r"return_cov=True\) with n=200 .*SparseUniversalKriging"):
        model.predict(X[:200], return_cov=True)
    assert model.predict(X[:200], return_std=True)[1].shape == (200,)
