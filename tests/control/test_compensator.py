"""rehabgp.Compensator: step against gp.predict and the feedback linearisation, the compiled
kernel from a user's numba loop, allocation-freedom, threads, load/validation, and the export
evaluated by an independent NumPy implementation of docs/compensator.md."""

from __future__ import annotations

import itertools
import json
import os
import threading
import tracemalloc

import numba
import numpy as np
import pytest

import rehabgp as rg
from rehabgp._io import FormatError, save_container
from rehabgp.control.compensation import ConfidentGPCompensation
from rehabgp.control.compensator import INFO_KEY, compensator_info, compensator_step
from rehabgp.control.feedback_linearization import fl_law
from rehabgp.gp import SparseUniversalKriging, UniversalKriging

FEATURES = ("t", "q1", "qd2")
PARAMS = rg.RobotParams.default()


def _h(X):
    t, q1, qd2 = X[:, 0], X[:, 1], X[:, 2]
    return np.column_stack([np.sin(t) + 0.5 * q1, np.cos(2 * q1) * qd2 + 0.3 * t])


def _data(n, seed=0):
    rng = np.random.default_rng(seed)
    X = np.column_stack([rng.uniform(0, 3, n), rng.uniform(-1, 1, n), rng.uniform(-2, 2, n)])
    return X, _h(X) + 0.05 * rng.standard_normal((n, 2))


@pytest.fixture(scope="module", params=["exact", "sparse"])
def gp(request):
    X, Y = _data(160)
    if request.param == "exact":
        return UniversalKriging(trend="linear", n_restarts=0, random_state=0).fit(X, Y)
    return SparseUniversalKriging(trend="quadratic", n_inducing=30, n_restarts=0,
                                  random_state=0).fit(X, Y)


def _points(n=25, seed=5):
    """(t, q (n, 2), qd (n, 2)) inside and around the data, and the GP inputs X."""
    rng = np.random.default_rng(seed)
    t = rng.uniform(-1, 4, n)
    q = rng.uniform(-1.5, 1.5, (n, 2))
    qd = rng.uniform(-3, 3, (n, 2))
    return t, q, qd, np.column_stack([t, q[:, 0], qd[:, 1]])


def _mass(q2):
    th = PARAMS.theta()
    m11, m12 = th[0] + th[1] + 2 * th[2] * np.cos(q2), th[1] + th[2] * np.cos(q2)
    return np.array([[m11, m12], [m12, th[1]]])


def test_step_equals_predict_and_the_feedback_linearisation(gp):
    comp = rg.Compensator(gp, FEATURES, PARAMS)
    t, q, qd, X = _points()
    mean, std = gp.predict(X, return_std=True)
    for i in range(t.size):
        tau, s = comp.step(t[i], q[i], qd[i])
        np.testing.assert_allclose(comp.out[4:6], mean[i], rtol=1e-9, atol=1e-12)
        np.testing.assert_allclose(s, std[i], rtol=1e-7, atol=1e-12)
        np.testing.assert_allclose(tau, -_mass(q[i, 1]) @ mean[i], rtol=1e-9, atol=1e-12)
        # the paper's controller with c = mean is the uncompensated one plus tau_comp
        ref = (0.1, 0.2, 0.3, -0.1, 0.0, 0.5)
        base = fl_law(PARAMS.packed(), 30.0, 10.0, *ref, *q[i], *qd[i], 0.0, 0.0)
        comp_fl = fl_law(PARAMS.packed(), 30.0, 10.0, *ref, *q[i], *qd[i], *comp.out[4:6])
        np.testing.assert_allclose(np.add(base, tau), comp_fl, rtol=1e-12, atol=1e-10)
    assert np.all(comp.out[6:8] == 1.0)


def test_tuples_and_without_std(gp):
    comp = rg.Compensator(gp, FEATURES, PARAMS, with_std=False)
    t, q, qd, X = _points(5)
    for i in range(t.size):
        _, s = comp.step(float(t[i]), tuple(q[i]), tuple(qd[i]))
        assert np.all(np.isnan(s))
        np.testing.assert_allclose(comp.out[4:6], gp.predict(X[i:i + 1])[0], rtol=1e-9)


def test_confident_mode_is_the_gp_confident_law(gp):
    guard = {"beta": 1.5, "slope_margin": 0.5, "gains": [30.0, 10.0]}
    comp = rg.Compensator(gp, FEATURES, PARAMS, mode="confident", guard=guard)
    ref = ConfidentGPCompensation(gp, FEATURES, beta=1.5, slope_margin=0.5, gains=(30, 10))
    t, q, qd, X = _points(40)
    t[:5] += 30.0  # far outside the data in t: held to the box, still compensated
    X[:5, 0] += 30.0
    q[5:10] *= 30.0  # far outside in q and qd: faded to nothing
    qd[5:10] *= 30.0
    X = np.column_stack([t, q[:, 0], qd[:, 1]])
    ev = ref.evaluate(X)
    w, std = ev["weight"], ev["std"]
    assert np.any(w == 0) and np.any(w > 0.9) and np.any((w > 0) & (w < 0.9))
    for i in range(t.size):
        tau, s = comp.step(t[i], q[i], qd[i])
        np.testing.assert_allclose(s, std[i], rtol=1e-7, atol=1e-12)
        np.testing.assert_allclose(comp.out[6:8], w[i], rtol=1e-7, atol=1e-9)
        np.testing.assert_allclose(tau, -_mass(q[i, 1]) @ ev["c"][i], rtol=1e-7, atol=1e-9)
        if np.all(w[i] == 0):
            assert np.all(tau == 0)


@numba.njit
def _user_loop(model, work, out, t, q, qd, result):
    for i in range(t.shape[0]):
        compensator_step(model, work, t[i], q[i, 0], q[i, 1], qd[i, 0], qd[i, 1], out)
        result[i] = out


def test_compiled_user_loop_equals_python_step(gp):
    comp = rg.Compensator(gp, FEATURES, PARAMS, mode="confident")
    assert comp.kernel is compensator_step
    t, q, qd, X = _points()
    work, out = comp.workspace()
    result = np.empty((t.size, 8))
    _user_loop(comp.model, work, out, t, q, qd, result)
    for i in range(t.size):
        comp.step(t[i], q[i], qd[i])
        # the same kernel compiled into two loops: its fastmath sums (gp/point.py) may be
        # vectorised differently in each, so only round-off apart, bounded as the kernel
        # against predict() in these tests (1e-7 relative: the std's triangular solves)
        np.testing.assert_allclose(result[i], comp.out, rtol=1e-7, atol=1e-12)
    # the confident mode: the gp_confident law (mean at the input held to the training box,
    # extended to first order outside it; std at the held input)
    ev = ConfidentGPCompensation(gp, FEATURES, std_every=1).evaluate(X)
    mean, std = ev["mean"], ev["std"]
    np.testing.assert_allclose(std, gp.predict(np.clip(X, gp.X_train_.min(axis=0),
                                                       gp.X_train_.max(axis=0)),
                                               return_std=True)[1], rtol=1e-7, atol=1e-12)
    np.testing.assert_allclose(result[:, 4:6], mean, rtol=1e-9, atol=1e-12)
    np.testing.assert_allclose(result[:, 2:4], std, rtol=1e-7, atol=1e-12)


def test_allocation_free(gp):
    from numba.core.runtime import _nrt_python, rtsys

    comp = rg.Compensator(gp, FEATURES, PARAMS, mode="confident")
    t, q, qd, _ = _points(400)
    tau, std = comp.step(t[0], q[0], qd[0])
    # the same two buffers on every call
    for i in range(5):
        a, b = comp.step(t[i], q[i], qd[i])
        assert a is tau and b is std and np.shares_memory(a, comp.out)
    # numba's allocation counters (NRT): nothing per call in a compiled loop; from Python,
    # one meminfo per array argument (the wrapping of mb, sb, q, qd at the boundary, freed
    # on return), no array allocated
    work, out = comp.workspace()
    result = np.empty((t.size, 8))
    _user_loop(comp.model, work, out, t[:1], q[:1], qd[:1], result[:1])
    tq, qq = tuple(map(tuple, q)), tuple(map(tuple, qd))
    was_enabled = _nrt_python.memsys_stats_enabled()
    _nrt_python.memsys_enable_stats()
    try:
        counts = [rtsys.get_allocation_stats()]
        for n in (1, t.size):
            _user_loop(comp.model, work, out, t[:n], q[:n], qd[:n], result[:n])
            counts.append(rtsys.get_allocation_stats())
        for i in range(t.size):
            comp.step(t[i], q[i], qd[i])
        counts.append(rtsys.get_allocation_stats())
        for i in range(t.size):
            comp.step(t[i], tq[i], qq[i])
        counts.append(rtsys.get_allocation_stats())
    finally:
        if not was_enabled:
            _nrt_python.memsys_disable_stats()
    d = [(b.alloc - a.alloc, b.free - a.free, b.mi_alloc - a.mi_alloc)
         for a, b in itertools.pairwise(counts)]
    assert d[0] == d[1]  # 1 call or 400 calls of the kernel: the same (argument wrapping)
    # at most one per array argument, every one freed again
    assert d[2][0] == d[2][1] == d[2][2] <= 4 * t.size
    assert d[3][0] == d[3][1] == d[3][2] <= 2 * t.size
    # and the Python side does not accumulate memory over many calls
    args = [(float(t[i]), q[i], qd[i]) for i in range(t.size)]
    tracemalloc.start()
    try:
        for a in args:
            comp.step(*a)
        start, _ = tracemalloc.get_traced_memory()
        tracemalloc.reset_peak()
        for _ in range(5):
            for a in args:
                comp.step(*a)
        end, peak = tracemalloc.get_traced_memory()
    finally:
        tracemalloc.stop()
    assert end - start <= 0 and peak - start < 512


def test_copies_in_threads_give_the_serial_results(gp):
    comp = rg.Compensator(gp, FEATURES, PARAMS, mode="confident")
    t, q, qd, _ = _points(300)
    serial = np.empty((t.size, 8))
    for i in range(t.size):
        comp.step(t[i], q[i], qd[i])
        serial[i] = comp.out
    results = [np.empty_like(serial) for _ in range(3)]

    def run(c, res):
        for _ in range(20):
            for i in range(t.size):
                c.step(t[i], q[i], qd[i])
                res[i] = c.out

    copies = [comp.copy() for _ in results]
    assert all(c.model.gp.L1 is comp.model.gp.L1 and not np.shares_memory(c.out, comp.out)
               for c in copies)
    threads = [threading.Thread(target=run, args=(c, r)) for c, r in zip(copies, results)]
    for th in threads:
        th.start()
    for th in threads:
        th.join()
    for r in results:  # the same compiled code on the same inputs in each thread
        np.testing.assert_array_equal(r, serial)


def test_load_uses_the_stored_info(gp, tmp_path):
    path = tmp_path / "gp.npz"
    guard = {"beta": 3.0, "slope_margin": 0.25, "gains": [40.0, 12.0]}
    gp.save(path, info={INFO_KEY: compensator_info(FEATURES, PARAMS.scaled(1.1), guard)})
    comp = rg.Compensator.load(path, mode="confident")
    assert comp.features == FEATURES and comp.guard == guard
    assert comp.params == PARAMS.scaled(1.1)
    direct = rg.Compensator(gp, FEATURES, PARAMS.scaled(1.1), "confident", guard=guard)
    t, q, qd, _ = _points(10)
    for i in range(t.size):
        comp.step(t[i], q[i], qd[i])
        direct.step(t[i], q[i], qd[i])
        # the reloaded model's round-off differs; the guard's first-order extension outside
        # the box takes a finite-difference slope over 1e-3 of the box, which amplifies it
        np.testing.assert_allclose(comp.out, direct.out, rtol=1e-7, atol=1e-10)
    # explicit params replace the stored ones; explicit features must agree
    assert rg.Compensator.load(path, params=PARAMS).params == PARAMS
    with pytest.raises(ValueError, match="differ from those the GP"):
        rg.Compensator.load(path, features=("t", "q1", "q2"))


def test_load_errors(gp, tmp_path):
    plain = tmp_path / "plain.npz"
    gp.save(plain)  # no info: features and params must be given
    with pytest.raises(ValueError, match="features"):
        rg.Compensator.load(plain)
    with pytest.raises(ValueError, match="params"):
        rg.Compensator.load(plain, features=FEATURES)
    assert rg.Compensator.load(plain, features=FEATURES, params=PARAMS).features == FEATURES
    bad = tmp_path / "bad.npz"
    gp.save(bad, info={INFO_KEY: {"features": list(FEATURES), "robot_params": {"m1": -1}}})
    with pytest.raises(FormatError, match="robot_params"):
        rg.Compensator.load(bad)
    gp.save(bad, info={INFO_KEY: {"features": list(FEATURES), "gain": 3}})
    with pytest.raises(FormatError, match="malformed"):
        rg.Compensator.load(bad)
    other = tmp_path / "other.npz"
    save_container(other, "rehabgp.experiment", 1, {}, {"x": np.zeros(2)})
    with pytest.raises(FormatError, match="expected a saved GP"):
        rg.Compensator.load(other)
    with pytest.raises(FormatError, match="no such file"):
        rg.Compensator.load(tmp_path / "missing.npz")
    with pytest.raises(ValueError, match="JSON"):
        gp.save(bad, info={"x": float("nan")})


def test_constructor_validation(gp):
    with pytest.raises(TypeError, match="params must be a RobotParams"):
        rg.Compensator(gp, FEATURES)
    with pytest.raises(ValueError, match="mode"):
        rg.Compensator(gp, FEATURES, PARAMS, mode="fast")
    with pytest.raises(ValueError, match="needs with_std"):
        rg.Compensator(gp, FEATURES, PARAMS, mode="confident", with_std=False)
    with pytest.raises(ValueError, match="trained on 3 input"):
        rg.Compensator(gp, ("t", "q1"), PARAMS)
    with pytest.raises(ValueError, match="features entry"):
        rg.Compensator(gp, ("t", "q1", "x"), PARAMS)
    with pytest.raises(ValueError, match="slope_margin"):
        rg.Compensator(gp, FEATURES, PARAMS, guard={"slope_margin": 2.0})
    with pytest.raises(ValueError, match="guard must be a table"):
        rg.Compensator(gp, FEATURES, PARAMS, guard={"k_min": 0.5})
    with pytest.warns(DeprecationWarning, match="confidence"):
        rg.Compensator(gp, FEATURES, PARAMS, confidence=(0.5, 1.0))
    with pytest.raises(TypeError, match="gp must be a fitted"):
        rg.Compensator(None, FEATURES, PARAMS)
    X, Y = _data(40)
    one = UniversalKriging(n_restarts=0).fit(X, Y[:, 0])
    with pytest.raises(ValueError, match="2 outputs"):
        rg.Compensator(one, FEATURES, PARAMS)
    comp = rg.Compensator(gp, FEATURES, PARAMS)
    with pytest.raises(ValueError, match="2 entries"):
        comp.step(0.0, np.zeros(3), np.zeros(2))
    with pytest.raises(ValueError, match=r"\.json or \.npz"):
        comp.export("comp.txt")


# ------------------------------------------------------------------ export, read independently
def _read_export(path):
    if path.suffix == ".json":
        doc = json.loads(path.read_text())
        return {k: (np.array(v, dtype=float) if isinstance(v, list) and k not in
                    ("features", "units") else v) for k, v in doc.items()}
    with np.load(path, allow_pickle=False) as f:
        doc = json.loads(bytes(f["header"]).decode())
        doc.update({k: f[k] for k in f.files if k != "header"})
    return doc


def _fsub(L, b):
    """Forward substitution L x = b (L lower triangular), written out."""
    x = np.zeros_like(b)
    for i in range(b.size):
        x[i] = (b[i] - L[i, :i] @ x[:i]) / L[i, i]
    return x


def _evaluate(doc, z, q2):
    """docs/compensator.md, section Formula, in NumPy: (mean, std, w, tau)."""
    confident = doc["mode"] == "confident"
    if confident:
        zc = np.clip(z, doc["guard_lo"], doc["guard_hi"])
        dist = doc["guard_slope"] @ np.abs(z - zc)
        mean, std, _, _ = _evaluate({**doc, "mode": "mean"}, zc, q2)
        inc = np.zeros(2)
        for k in np.flatnonzero(z != zc):
            h = 1e-3 * (doc["guard_hi"][k] - doc["guard_lo"][k]) * np.sign(z[k] - zc[k])
            if h == 0:
                continue
            m2, *_ = _evaluate({**doc, "mode": "mean"}, zc - h * np.eye(z.size)[k], q2)
            inc += np.clip((mean - m2) / h, -doc["guard_ext"][:, k],
                           doc["guard_ext"][:, k]) * (z[k] - zc[k])
        mean = mean + inc
        r = np.minimum(np.abs(mean) - doc["guard_beta"][0] * std - dist, doc["guard_c_max"])
        c = np.where(r > 0, np.sign(mean) * r, 0.0)
        wt = np.where(mean != 0, c / np.where(mean != 0, mean, 1.0), 0.0)
        return mean, std, wt, -_doc_mass(doc, q2) @ c
    zs = (z - doc["x_shift"]) / doc["x_scale"]
    d = zs.size
    b = [1.0]
    if doc["trend"] in ("linear", "quadratic"):
        b += list(zs)
    if doc["trend"] == "quadratic":
        b += [zs[a] * zs[c] for a in range(d) for c in range(a, d)]
    b = np.array(b)
    sparse = doc["model"] == "sparse"
    mean, std = np.empty(2), np.empty(2)
    for j in range(2):
        r = np.exp(-(doc["omega"][j] * (doc["centers"] - zs) ** 2).sum(axis=1))
        mean[j] = doc["y_shift"][j] + doc["y_scale"][j] * (b @ doc["beta"][j]
                                                           + r @ doc["alpha"][j])
        v = _fsub(doc["L1"][j], r)
        w = _fsub(doc["L2"][j], v) if sparse else v
        g = _fsub(doc["G"][j], doc["Ft"][j].T @ w - b)
        var = 1 + doc["noise"][j] - v @ v + g @ g + (doc["c2"][j] * (w @ w) if sparse else 0)
        std[j] = doc["y_scale"][j] * np.sqrt(max(var, 0.0) * doc["sigma2"][j])
    return mean, std, np.ones(2), -_doc_mass(doc, q2) @ mean


def _doc_mass(doc, q2):
    th1, th2, th3 = doc["mass_theta"]
    c2 = np.cos(q2)
    return np.array([[th1 + th2 + 2 * th3 * c2, th2 + th3 * c2], [th2 + th3 * c2, th2]])


@pytest.mark.parametrize("suffix", [".json", ".npz"])
def test_export_evaluated_independently(gp, tmp_path, suffix):
    comp = rg.Compensator(gp, FEATURES, PARAMS, mode="confident", guard={"beta": 1.5})
    path = comp.export(tmp_path / f"comp{suffix}")
    assert sorted(os.listdir(tmp_path)) == [path.name]  # atomic: no temporary left
    doc = _read_export(path)
    assert doc["format"] == "rehabgp.compensator" and doc["format_version"] == 2
    assert doc["features"] == list(FEATURES) and doc["n_centers"] == doc["centers"].shape[0]
    assert doc["units"]["inputs"] == ["s", "rad", "rad/s"]
    t, q, qd, X = _points(30)
    X[:4, 0] += 30.0
    t[:4] += 30.0
    q[4:8] *= 5.0  # outside the box in q and qd: clamped and faded
    qd[4:8] *= 5.0
    X = np.column_stack([t, q[:, 0], qd[:, 1]])
    Xc = np.clip(X, gp.X_train_.min(axis=0), gp.X_train_.max(axis=0))
    mean_p, std_p = gp.predict(Xc, return_std=True)  # the confident mode's clamped input
    for i in range(t.size):
        tau, std = comp.step(t[i], q[i], qd[i])
        mean, s, w, tau_ref = _evaluate(doc, X[i], q[i, 1])
        mean_c, *_ = _evaluate({**doc, "mode": "mean"}, Xc[i], q[i, 1])
        np.testing.assert_allclose(mean_c, mean_p[i], rtol=1e-9, atol=1e-12)
        np.testing.assert_allclose(s, std_p[i], rtol=1e-7, atol=1e-12)
        # the extension's finite-difference slope amplifies round-off by 1e3
        np.testing.assert_allclose(mean, comp.out[4:6], rtol=1e-7, atol=1e-9)
        np.testing.assert_allclose(s, std, rtol=1e-7, atol=1e-12)
        np.testing.assert_allclose(w, comp.out[6:8], rtol=1e-6, atol=1e-9)
        np.testing.assert_allclose(tau_ref, tau, rtol=1e-6, atol=1e-9)


def test_json_export_is_exact(gp, tmp_path):
    comp = rg.Compensator(gp, FEATURES, PARAMS)
    a = _read_export(comp.export(tmp_path / "c.json"))
    b = _read_export(comp.export(tmp_path / "c.npz"))
    for k, v in b.items():
        if isinstance(v, np.ndarray):
            np.testing.assert_array_equal(a[k].reshape(v.shape), v)  # JSON floats round-trip


@pytest.mark.slow
def test_udp_example_runs(tmp_path):
    import subprocess
    import sys
    from pathlib import Path

    X, Y = _data(120)
    X[:, 1:] *= 0.2  # (t, q1, q2): the example's GP inputs
    gp = SparseUniversalKriging(n_inducing=20, n_restarts=0, random_state=0).fit(X, Y)
    path = tmp_path / "gp.npz"
    gp.save(path, info={INFO_KEY: compensator_info(("t", "q1", "q2"), PARAMS)})
    script = Path(__file__).parents[2] / "examples" / "udp_compensator.py"
    env = {**os.environ, "PYTHONPATH": os.pathsep.join(sys.path)}
    out = subprocess.run([sys.executable, str(script), str(path), "--seconds", "0.3",
                          "--rate", "500", "--mode", "confident"], capture_output=True,
                         text=True, timeout=300, env=env, cwd=tmp_path)
    assert out.returncode == 0, out.stderr
    lines = out.stdout.splitlines()
    assert "150 ticks at 500 Hz over UDP on 127.0.0.1" in out.stdout
    for what in ("compute (FL + step)", "UDP round trip", "tick lateness"):
        line = next(x for x in lines if x.strip().startswith(what))
        assert "median" in line and "p99" in line and "nan" not in line
    assert "mode='confident'" in out.stdout
