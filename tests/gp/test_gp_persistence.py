"""Lossless GP persistence: ``load(save(m))`` is ``m``, bit for bit, for every class, trend and
state, in another process with another numpy CPU dispatch too; the readers of the older formats.

Bitwise comparisons here are by construction: format 3 copies every fitted array back, so
the loaded model runs the same operations on the same bits as the saved one.
"""

from __future__ import annotations

import copy
import json
import os
import subprocess
import sys
import warnings

import numpy as np
import pytest
from gp_helpers import design, smooth3d

from rehabgp._io import FormatError, load_container, save_container
from rehabgp.gp import SparseUniversalKriging, UniversalKriging, load_gp
from rehabgp.gp.base import _digest

EPS = np.finfo(float).eps
TRENDS = ("constant", "linear", "quadratic")


def _data(n=80, seed=41, y1d=False):
    X, y = design(smooth3d, n, [-1, 0, 2], [1, 3, 3], seed=seed, noise=0.05)
    if y1d:
        return X, y
    # both outputs noisy: a well-conditioned fit, so that updates never meet a round-off pivot
    noise = 1e-2 * np.random.default_rng(seed + 1).standard_normal(n)
    return X, np.column_stack([y, np.cos(X[:, 1]) + 0.1 * X[:, 2] + noise])


def _fit(kind, trend, y1d=False, n=80, **kw):
    X, Y = _data(n, y1d=y1d)
    if kind == "exact":
        return UniversalKriging(trend=trend, random_state=0, n_restarts=1, **kw).fit(X, Y)
    return SparseUniversalKriging(trend=trend, n_inducing=25, random_state=0, n_restarts=1,
                                  **kw).fit(X, Y)


def _queries(k=15, seed=42):
    return design(smooth3d, k, [-1.2, -0.1, 1.9], [1.2, 3.1, 3.2], seed=seed)[0]


def _predictions(model, Xt):
    """Everything a model answers: mean, std (latent and noisy), covariance, point model."""
    out = [model.predict(Xt)]
    out += model.predict(Xt, return_std=True)
    out += model.predict(Xt, return_std=True, include_noise=True)
    out += model.predict(Xt[:6], return_cov=True)
    out += [np.asarray(a) for a in model.point_model()]
    out += [np.asarray(a) for a in model.point_model(include_noise=True)]
    out += [np.asarray(getattr(model, k)) for k in ("omega_", "nugget_", "jitter_", "mu_",
                                                    "sigma2_", "log_likelihood_")]
    return out


def _assert_bits(a_list, b_list):
    assert len(a_list) == len(b_list)
    for i, (a, b) in enumerate(zip(a_list, b_list)):
        a, b = np.asarray(a), np.asarray(b)
        assert a.shape == b.shape and a.dtype == b.dtype, i
        assert a.tobytes() == b.tobytes(), f"item {i} differs"


@pytest.mark.parametrize("y1d", [False, True])
@pytest.mark.parametrize("trend", TRENDS)
@pytest.mark.parametrize("kind", ["exact", "sparse"])
def test_roundtrip_is_bit_for_bit(kind, trend, y1d, tmp_path):
    model = _fit(kind, trend, y1d)
    model.save(tmp_path / "m.npz")
    loaded, _ = load_gp(tmp_path / "m.npz")
    assert type(loaded) is type(model) and loaded.get_params() == model.get_params()
    Xt = _queries()
    _assert_bits(_predictions(loaded, Xt), _predictions(model, Xt))
    _assert_bits(list(loaded._state().values()), list(model._state().values()))
    if kind == "exact":  # an update continues from the same bits
        Xn, Yn = _data(5, seed=43, y1d=y1d)
        _assert_bits(_predictions(loaded.update(Xn, Yn), Xt),
                     _predictions(model.update(Xn, Yn), Xt))


@pytest.mark.parametrize("budget", [None, 60])
def test_roundtrip_of_an_updated_model(budget, tmp_path):
    """After updates (buffer growth; with a budget, dropped samples too), save/load is exact,
    and so are the updates and saves that follow."""
    X, Y = _data(50)
    model = UniversalKriging(trend="linear", random_state=0, n_restarts=0,
                             max_samples=budget).fit(X, Y)
    Xt = _queries()
    for seed in (44, 45, 46):
        Xn, Yn = _data(7, seed=seed)
        model.update(Xn, Yn)
        model.save(tmp_path / "m.npz")
        loaded = UniversalKriging.load(tmp_path / "m.npz")
        assert loaded._stream.cap == model._stream.cap
        _assert_bits(_predictions(loaded, Xt), _predictions(model, Xt))
    Xn, Yn = _data(9, seed=47)
    _assert_bits(_predictions(loaded.update(Xn, Yn), Xt), _predictions(model.update(Xn, Yn), Xt))
    loaded.save(tmp_path / "again.npz")
    model.save(tmp_path / "m2.npz")
    assert (tmp_path / "again.npz").read_bytes() == (tmp_path / "m2.npz").read_bytes()


def test_file_stores_every_fitted_array_and_nothing_is_recomputed(tmp_path, monkeypatch):
    """A load runs no factorisation, no GLS and no likelihood (format 3)."""
    from rehabgp.gp import base, factor, kriging, sparse, trend

    model = _fit("exact", "quadratic")
    model.save(tmp_path / "e.npz")
    smodel = _fit("sparse", "quadratic")
    smodel.save(tmp_path / "s.npz")

    def forbidden(*args, **kwargs):
        raise AssertionError("load recomputed a fitted quantity")

    for mod, names in ((kriging, ("factorize", "loglik")), (factor, ("gls", "cholesky_corr")),
                       (sparse, ("sgpr", "loglik")), (base, ("mu_original",)),
                       (trend, ("mu_original",))):
        for name in names:
            monkeypatch.setattr(mod, name, forbidden)
    loaded = UniversalKriging.load(tmp_path / "e.npz")
    sloaded = SparseUniversalKriging.load(tmp_path / "s.npz")
    monkeypatch.undo()
    Xt = _queries()
    _assert_bits(_predictions(loaded, Xt), _predictions(model, Xt))
    _assert_bits(_predictions(sloaded, Xt), _predictions(smodel, Xt))


_CHILD = r"""
import sys
import numpy as np
from rehabgp.gp import load_gp
try:
    from numpy._core._multiarray_umath import __cpu_features__
except ImportError:  # numpy < 2
    from numpy.core._multiarray_umath import __cpu_features__
gp, _ = load_gp(sys.argv[1])
with np.load(sys.argv[2]) as f:
    Xt, Xn, Yn = f["Xt"], f["Xn"], f["Yn"]
out = {"features": np.array(sorted(k for k, v in __cpu_features__.items() if v))}
out.update({f"state_{k}": v for k, v in gp._state().items()})
pm = [np.asarray(a) for a in gp.point_model()]
res = [gp.predict(Xt), *gp.predict(Xt, return_std=True), *gp.predict(Xt[:6], return_cov=True),
       *pm]
if hasattr(gp, "update"):
    res += gp.update(Xn, Yn).predict(Xt, return_std=True)
np.savez(sys.argv[3], *res, **out)
"""


def _dispatch_targets():
    """numpy's dispatch targets enabled on this CPU (above its compiled baseline)."""
    try:
        from numpy._core import _multiarray_umath as mu
    except ImportError:  # numpy < 2
        from numpy.core import _multiarray_umath as mu
    return [t for t in mu.__cpu_dispatch__ if mu.__cpu_features__.get(t)]


@pytest.mark.parametrize("blas", [False, True], ids=["numpy-baseline", "and-openblas-kernel"])
@pytest.mark.parametrize("kind", ["exact", "sparse"])
def test_load_in_a_process_with_another_cpu_dispatch(kind, blas, tmp_path):
    """Saved here, loaded and used in a process whose numpy runs its baseline code only
    (every dispatch target this CPU enables switched off with NPY_DISABLE_CPU_FEATURES): the
    loaded state and every prediction are the bits of the saved model here. With OpenBLAS's
    kernels switched too (OPENBLAS_CORETYPE=Sandybridge: no AVX2, no FMA) the predictions may
    round differently (their matrix products run other kernels), but the loaded state is still
    the saved bits: loading computes nothing."""
    targets = _dispatch_targets()
    if not targets:
        pytest.skip("this CPU runs numpy's baseline code only: no other dispatch to try")
    model = _fit(kind, "quadratic", n=120)
    model.save(tmp_path / "m.npz")
    Xt = _queries()
    Xn, Yn = _data(6, seed=48)
    np.savez(tmp_path / "q.npz", Xt=Xt, Xn=Xn, Yn=Yn)
    env = dict(os.environ, NPY_DISABLE_CPU_FEATURES=" ".join(targets))
    if blas:
        env["OPENBLAS_CORETYPE"] = "Sandybridge"
    subprocess.run([sys.executable, "-c", _CHILD, str(tmp_path / "m.npz"),
                    str(tmp_path / "q.npz"), str(tmp_path / "out.npz")],
                   env=env, check=True, timeout=300)
    with np.load(tmp_path / "out.npz") as f:
        child_features = set(f["features"].tolist())
        state = {k[6:]: f[k] for k in f.files if k.startswith("state_")}
        res = [f[f"arr_{i}"] for i in range(sum(k.startswith("arr_") for k in f.files))]
    assert not child_features & set(targets)  # the child really ran another dispatch
    ref_state = model._state()
    assert sorted(state) == sorted(ref_state)
    _assert_bits([state[k] for k in sorted(state)], [ref_state[k] for k in sorted(state)])
    if blas:
        return
    ref = [model.predict(Xt), *model.predict(Xt, return_std=True),
           *model.predict(Xt[:6], return_cov=True), *[np.asarray(a) for a in model.point_model()]]
    if kind == "exact":
        ref += model.update(Xn, Yn).predict(Xt, return_std=True)
    _assert_bits(res, ref)


def test_jittered_exact_gp_loads_into_the_compensator(tmp_path):
    """Issue 24, bad outcome 6: the README's compensator example with the exact model, whose fit
    adds jitter (1e-13 on a nugget at its 2.2e-14 floor): save succeeded and
    ``Compensator.load`` refused the file ("stored log-likelihood does not match")."""
    import rehabgp as rg
    from rehabgp.control.compensator import compensator_info

    rng = np.random.default_rng(0)
    X = np.column_stack([rng.uniform(0, 10, 300), rng.uniform(-0.2, 0.2, (300, 2))])
    gp = UniversalKriging(n_restarts=0, random_state=0)
    with pytest.warns(RuntimeWarning, match="added jitter"):
        gp.fit(X, np.column_stack([np.sin(X[:, 0]) + 1, 2 * np.cos(X[:, 0]) + 0.5]))
    assert np.all(gp.jitter_ > 0)
    info = compensator_info(("t", "q1", "q2"), rg.RobotParams.default())
    gp.save(tmp_path / "gp.npz", info={"compensator": info})
    comp = rg.Compensator.load(tmp_path / "gp.npz", mode="confident")
    direct = rg.Compensator(gp, ("t", "q1", "q2"), rg.RobotParams.default(), "confident",
                            with_std=True, guard=info["guard"])
    q, qd = np.array([0.1, -0.05]), np.zeros(2)
    comp.step(1.5, q, qd)
    direct.step(1.5, q, qd)
    assert comp.out.tobytes() == direct.out.tobytes()


# ----------------------------------------------------------------------------- integrity
def _resave(path, dest, change):
    """Rewrite a format-3 file with ``change(arrays)`` applied; the digest is recomputed
    (a writer bug, not an alteration) unless ``change`` returns False."""
    meta, arrays = load_container(path, UniversalKriging._FORMAT, 3)
    keep_digest = change(arrays) is False
    if not keep_digest:
        meta["digest"] = _digest(meta, arrays)
    save_container(dest, UniversalKriging._FORMAT, 3, meta, arrays)
    return dest


def test_altered_or_inconsistent_files_are_refused(tmp_path):
    model = _fit("exact", "linear")
    path = model.save(tmp_path / "m.npz")

    def alter(a):
        a["Y"] = a["Y"] + 1.0
        return False

    with pytest.raises(FormatError, match=r"do not match their digest"):
        UniversalKriging.load(_resave(path, tmp_path / "a.npz", alter))
    with pytest.raises(FormatError, match=r"stream_alpha must have shape \(2, 80\)"):
        UniversalKriging.load(_resave(path, tmp_path / "b.npz", lambda a: a.update(
            stream_alpha=a["stream_alpha"][:, :3])))
    with pytest.raises(FormatError, match=r"arrays missing: \['stream_P'\]"):
        UniversalKriging.load(_resave(path, tmp_path / "c.npz", lambda a: a.pop("stream_P")))
    with pytest.raises(FormatError, match=r"stream_capacity must be an integer >= n=80"):
        UniversalKriging.load(_resave(path, tmp_path / "d.npz", lambda a: a.update(
            stream_capacity=np.array(3))))
    with pytest.raises(FormatError, match=r"stream_R must contain only finite values"):
        UniversalKriging.load(_resave(path, tmp_path / "e.npz", lambda a: a.update(
            stream_R=a["stream_R"] * np.nan)))
    model.memory_limit = 1e4  # a file whose model is over its own limit is refused before use
    model.save(tmp_path / "f.npz")
    with pytest.raises(FormatError, match=r"UniversalKriging.load with n=80 would need"):
        UniversalKriging.load(tmp_path / "f.npz")


# ----------------------------------------------------------------------------- format 2
def _write_format_2(model, path, **change):
    """A file as rehabgp 0.2-0.4 wrote it (format 2: data, scaling, hyperparameters)."""
    meta = model._meta()
    arrays = {"X": model.X_train_, "Y": model.y_train_, "x_shift": model._x_shift,
              "x_scale": model._x_scale, "y_shift": model._y_shift, "y_scale": model._y_scale,
              "omega_s": model._omega_s, "lam": model._lam - model._jitter,
              "log_likelihood": np.atleast_1d(model.log_likelihood_)}
    if isinstance(model, SparseUniversalKriging):
        arrays["inducing_s"] = model._Z
    arrays.update(change)
    return save_container(path, model._FORMAT, 2, meta, arrays)


def refactorised_rtol(model) -> float:
    """Relative round-off bound between a model and its refactorisation at the same
    hyperparameters: two backward-stable Cholesky factorisations of K (n x n, |K| <= n + lam)
    differ by |dK| ~ n eps |K|, so the weights K^-1 rho, and with them the predictions, move
    by at most about n eps kappa(K) relative, kappa(K) <= (n + lam) / lam."""
    n = model._Xs.shape[0]
    lam = float(np.min(model._lam))
    return n * EPS * (n + lam) / lam


@pytest.mark.parametrize("trend", TRENDS)
@pytest.mark.parametrize("kind", ["exact", "sparse"])
def test_format_2_files_are_refactorised(kind, trend, tmp_path):
    # a nugget of at least 1e-5 keeps kappa(K) <= 1e7: a bound that means something
    model = _fit(kind, trend, nugget_bounds=(1e-5, 10.0))
    rtol = refactorised_rtol(model)
    assert rtol < 1e-6
    loaded, _ = load_gp(_write_format_2(model, tmp_path / "v2.npz"))
    Xt = _queries()
    for a, b in zip(_predictions(loaded, Xt)[:5], _predictions(model, Xt)[:5]):
        np.testing.assert_allclose(a, b, rtol=rtol, atol=rtol * np.max(np.abs(b)))
    altered = model.y_train_.copy()
    altered[0] += 1.0  # one sample moved by about 1/2 of the range: not a round-off
    with pytest.raises(FormatError, match=r"stored log-likelihood does not match"):
        load_gp(_write_format_2(model, tmp_path / "bad.npz", Y=altered))


def test_format_2_file_with_jitter_loads(tmp_path):
    """A format-2 file of a fit that added jitter: refactorised, the log-likelihood is checked
    to the (loose) round-off bound of its conditioning instead of 1e-8 relative."""
    rng = np.random.default_rng(0)
    X = np.column_stack([rng.uniform(0, 10, 300), rng.uniform(-0.2, 0.2, (300, 2))])
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)
        gp = UniversalKriging(n_restarts=0, random_state=0).fit(X, np.sin(X[:, 0]))
    assert gp.jitter_ > 0
    loaded = UniversalKriging.load(_write_format_2(gp, tmp_path / "v2.npz"))
    assert loaded.jitter_ == gp.jitter_
    # kappa ~ n / lam ~ 2e15 here: the refactorised mean agrees only as the data allow; the
    # noise-free sine is reproduced to 1e-6 by both (measured 1e-9 apart)
    Xt = np.column_stack([np.linspace(0.5, 9.5, 20), np.zeros((20, 2))])
    np.testing.assert_allclose(loaded.predict(Xt), gp.predict(Xt), atol=1e-6)


def test_format_1_reader(tmp_path):
    """Format 1 (plain npz, theta names, rehabgp 0.1) is read into format 2, then refactorised."""
    model = _fit("exact", "quadratic", nugget_bounds=(1e-5, 10.0))
    v1 = {"format": np.array(model._FORMAT), "format_version": np.array(1),
          "trend": np.array(model.trend), "theta0": np.array(np.nan),
          "theta_bounds": np.array([1e-5, 1e3]), "nugget": np.array(-1.0),
          "nugget_bounds": np.array(model.nugget_bounds), "optimize": np.array(True),
          "n_restarts": np.array(1), "normalize": np.array(True), "random_state": np.array(0),

          "y1d": np.array(False), "X": model.X_train_, "Y": model.y_train_,
          "x_shift": model._x_shift, "x_scale": model._x_scale, "y_shift": model._y_shift,
          "y_scale": model._y_scale, "omega_s": model._omega_s,
          "lam": model._lam - model._jitter, "log_likelihood": model.log_likelihood_}
    np.savez(tmp_path / "v1.npz", **v1)
    loaded = UniversalKriging.load(tmp_path / "v1.npz")
    assert loaded.omega_bounds == (1e-5, 1e3) and loaded.omega0 is None
    rtol = refactorised_rtol(model)
    Xt = _queries()
    np.testing.assert_allclose(loaded.predict(Xt), model.predict(Xt), rtol=rtol,
                               atol=rtol * np.max(np.abs(model.predict(Xt))))


def test_format_3_metadata_and_a_deepcopy_save_identically(tmp_path):
    model = _fit("sparse", "linear")
    model.save(tmp_path / "a.npz")
    copy.deepcopy(model).save(tmp_path / "b.npz")
    assert (tmp_path / "a.npz").read_bytes() == (tmp_path / "b.npz").read_bytes()
    meta, _, version = load_container(tmp_path / "a.npz", model._FORMAT, 3, with_version=True)
    assert version == 3 and len(meta["digest"]) == 64
    json.dumps(meta)
