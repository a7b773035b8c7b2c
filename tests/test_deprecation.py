"""Deprecation policy: every public spelling renamed since 0.1 still works, warns with a
DeprecationWarning naming the new spelling, and gives what the new spelling gives; the old and
the new spelling together are refused.

Bitwise comparisons here are by construction: both spellings run the same code on the same
inputs in this process.
"""

from __future__ import annotations

import copy
import importlib
import warnings
from pathlib import Path

import numpy as np
import pytest

import rehabgp as rg
from rehabgp._deprecation import REMOVAL, UNRELEASED, removal, renamed_keywords
from rehabgp.experiments.config import ConfigError, validate_config


def _data():
    rng = np.random.default_rng(3)
    X = rng.uniform(-1.0, 1.0, (40, 2))
    return X, np.sin(2.0 * X[:, 0]) + X[:, 1] ** 2 + 0.01 * rng.standard_normal(40)


def test_helper_maps_warns_and_refuses_both():
    @renamed_keywords("0.5.0", old="new", a=("pair", 0), b=("pair", 1))
    def f(*, new=1, pair=(2, 3)):
        return new, pair

    with pytest.warns(DeprecationWarning, match=rf"f\(old=...\) is deprecated since rehabgp "
                                                rf"0.5.0 and will be removed in {REMOVAL}; use "
                                                r"new=... instead"):
        assert f(old=5) == (5, (2, 3))
    with pytest.warns(DeprecationWarning, match=r"use pair=\(a, b\) instead"):
        assert f(b=9) == (1, (2, 9))
    with pytest.raises(TypeError, match=r"got both old= \(deprecated\) and new=; pass only new="):
        f(old=5, new=6)
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        assert f(new=4) == (4, (2, 3))  # the new spelling does not warn


def test_universal_kriging_theta_keywords():
    X, y = _data()
    new = rg.UniversalKriging(omega0=[2.0, 0.5], omega_bounds=(1e-3, 1e2), n_restarts=0,
                              random_state=0).fit(X, y)
    with pytest.warns(DeprecationWarning, match=r"\(theta_bounds=...\).*use omega_bounds="), \
            pytest.warns(DeprecationWarning, match=r"UniversalKriging\(theta0=...\).*use omega0="):
        old = rg.UniversalKriging(theta0=[2.0, 0.5], theta_bounds=(1e-3, 1e2), n_restarts=0,
                                  random_state=0)
    assert old.get_params() == new.get_params()
    old.fit(X, y)
    assert old.omega_.tobytes() == new.omega_.tobytes()
    assert old.predict(X[:5]).tobytes() == new.predict(X[:5]).tobytes()
    with pytest.warns(DeprecationWarning, match=r"UniversalKriging.theta_ .*use omega_ instead"):
        assert old.theta_.tobytes() == new.omega_.tobytes()
    with pytest.warns(DeprecationWarning, match=r"log_likelihood\(theta=...\).*use omega="):
        ll = old.log_likelihood(theta=[1.0, 1.0], nugget=1e-3)
    assert ll == new.log_likelihood(omega=[1.0, 1.0], nugget=1e-3)
    with pytest.raises(TypeError, match=r"got both theta0= \(deprecated\) and omega0="):
        rg.UniversalKriging(theta0=1.0, omega0=1.0)
    with pytest.warns(DeprecationWarning, match=r"compiled_std_arrays\(\).*use point_model\(\)"):
        chol, ft, gchol, sigma2, nugget = new.compiled_std_arrays()
    pm = new.point_model(include_noise=True)
    for a, b in ((chol, pm.L1), (ft, pm.Ft), (gchol, pm.G), (sigma2, pm.sigma2),
                 (nugget, pm.noise)):
        assert a.tobytes() == np.ascontiguousarray(b).tobytes()


def test_finite_time_estimator_p0_q0_keywords():
    new = rg.FiniteTimeEstimator(kd=10.0, power=(3, 7))
    with pytest.warns(DeprecationWarning, match=r"FiniteTimeEstimator\(q0=...\)"), \
            pytest.warns(DeprecationWarning, match=r"FiniteTimeEstimator\(p0=...\).*"
                                                   r"use power=\(p0, q0\) instead"):
        old = rg.FiniteTimeEstimator(kd=10.0, p0=3, q0=7)
    assert old.to_dict() == new.to_dict() and old.power == (3, 7)
    with pytest.warns(DeprecationWarning, match=r"q0=...\).*use power=\(p0, q0\)"):
        assert rg.FiniteTimeEstimator(q0=7).power == (3, 7)  # p0 from power's default
    with pytest.raises(TypeError, match=r"got both p0= \(deprecated\) and power="):
        rg.FiniteTimeEstimator(p0=3, power=(3, 5))
    with pytest.raises(ValueError, match=r"power must have p0 < q0"):
        with pytest.warns(DeprecationWarning):
            rg.FiniteTimeEstimator(p0=7, q0=5)  # the new validation applies
    with pytest.warns(DeprecationWarning, match=r"FiniteTimeEstimator.p0 .*use power\[0\]"):
        assert old.p0 == 3
    with pytest.warns(DeprecationWarning, match=r"FiniteTimeEstimator.q0 .*use power\[1\]"):
        assert old.q0 == 7


@pytest.mark.parametrize("make", [
    lambda: rg.FiniteTimeEstimator(),
    lambda: rg.FeedbackLinearization(),
    lambda: rg.make_scenario("eq35", rg.RobotParams.default()),
    lambda: rg.IntegrateAndDump(10.0),
    lambda: rg.Sensor(),
    lambda: rg.AnalyticPlant(rg.RobotParams.default()),
], ids=["fte", "fl", "scenario", "sampler", "sensor", "plant"])
def test_describe_is_to_dict(make):
    obj = make()
    name = type(obj).__name__
    with pytest.warns(DeprecationWarning, match=rf"{name}.describe\(\) .*use to_dict\(\)"):
        assert obj.describe() == obj.to_dict()


def test_joint_limits_describe():
    from rehabgp.core.sensor import JointLimits

    lim = JointLimits()
    with pytest.warns(DeprecationWarning, match=r"JointLimits.describe\(\) .*use to_dict\(\)"):
        assert lim.describe() == lim.to_dict()


@pytest.mark.parametrize(("old", "name", "new"), [
    ("rehabgp.estimators.fte", "check_sliding_condition", "rehabgp.estimators.diagnostics"),
    ("rehabgp.estimators.fte", "SlidingConditionWarning", "rehabgp.estimators.diagnostics"),
    ("rehabgp.control.feedback_linearization", "COMPENSATIONS", "rehabgp.control.compensation"),
])
def test_moved_names(old, name, new):
    with pytest.warns(DeprecationWarning, match=rf"{old}.{name} .*use {new}.{name} instead"):
        value = getattr(importlib.import_module(old), name)
    assert value is getattr(importlib.import_module(new), name)
    with pytest.raises(AttributeError, match=r"has no attribute 'not_a_name'"):
        importlib.import_module(old).not_a_name


#: the 0.5 module paths of the loop core and the components that left rehabgp.sim in 0.6.0
MOVED_MODULES = [
    ("components", "Estimator", "rehabgp.core.components"),
    ("components", "LoopContext", "rehabgp.core.components"),
    ("components", "estimator_from_dict", "rehabgp.sim.result"),
    ("compose", "compose_loop", "rehabgp.core.compose"),
    ("faults", "Faults", "rehabgp.faults"),
    ("faults", "FAULT_KINDS", "rehabgp.faults"),
    ("faults", "FaultMonitor", "rehabgp.core.monitor"),
    ("faults", "ALARMS", "rehabgp.core.monitor"),
    ("integrators", "make_integrator", "rehabgp.core.integrators"),
    ("layout", "LOG_SIZE", "rehabgp.core.layout"),
    ("loop", "run_chunk", "rehabgp.core.loop"),
    ("loop_cache", "cache_dir", "rehabgp.core.loop_cache"),
    ("sensor", "JointLimits", "rehabgp.core.sensor"),
    ("supervisors", "TorqueLimit", "rehabgp.safety.limits"),
    ("workspace", "new_data", "rehabgp.core.workspace"),
]


@pytest.mark.parametrize(("old", "name", "new"), MOVED_MODULES)
def test_moved_modules(old, name, new):
    old = f"rehabgp.sim.{old}"
    namespace: dict = {}
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        exec(compile(f"import {old} as M\nfrom {old} import {name}", __file__, "exec"), namespace)
    assert [str(w.message) for w in caught] == [
        f"{old}.{name} is deprecated since rehabgp 0.6.0 and will be removed in "
        f"{removal('0.6.0')}; "
        f"use {new}.{name} instead"]
    assert caught[0].filename == __file__  # the warning points at the importing line
    assert namespace[name] is getattr(importlib.import_module(new), name)
    assert namespace["M"] is importlib.import_module(old)
    with pytest.raises(AttributeError, match=rf"module '{old}' has no attribute 'not_a_name'"):
        namespace["M"].not_a_name


def test_every_moved_module_is_covered():
    from rehabgp.sim import _MOVED

    assert {old for old, _, _ in MOVED_MODULES} == set(_MOVED)
    assert all(importlib.import_module(t) for targets in _MOVED.values() for t in targets)


def test_renamed_configuration_keys():
    new = validate_config({"estimator": {"power": [3, 7]}, "gp": {"omega_bounds": [1e-3, 10.0]}})
    with pytest.warns(DeprecationWarning) as record:
        old = validate_config({"estimator": {"p0": 3, "q0": 7},
                               "gp": {"theta_bounds": [1e-3, 10.0]}})
    messages = " | ".join(str(w.message) for w in record)
    assert "[estimator] p0 is deprecated" in messages and "use power = ..." in messages
    assert "[gp] theta_bounds is deprecated" in messages and "use omega_bounds = ..." in messages
    assert old == new
    with pytest.raises(ConfigError, match=r"\[estimator\] gives both p0 \(deprecated\) and "
                                          r"power; keep only power"):
        validate_config({"estimator": {"p0": 3, "power": [3, 5]}})


def test_configuration_keys_renamed_in_0_6():
    """``method`` named both the plant's integration scheme and the GP's model: the old
    spellings still read, with a warning naming the new key."""
    control = {"compensations": ["none", "gp"]}  # gp_online needs the exact model
    new = validate_config({"simulation": {"integrator": "euler"}, "gp": {"model": "sparse"},
                           "control": control})
    with pytest.warns(DeprecationWarning) as record:
        old = validate_config({"simulation": {"method": "euler"}, "gp": {"method": "sparse"},
                               "control": control})
    messages = " | ".join(str(w.message) for w in record)
    assert "[simulation] method is deprecated since rehabgp 0.6.0" in messages
    assert "use integrator = ..." in messages and "use model = ..." in messages
    assert old == new and old.simulation.integrator == "euler" and old.gp.model == "sparse"


def test_the_estimator_compensation_fte_is_now_estimate(tmp_path, capsys):
    """The compensation "fte" shared its name with the estimator type "fte": it is "estimate"
    (whichever estimator runs), and "fte" still works everywhere a compensation is named."""
    from rehabgp.cli import main
    from rehabgp.control import EstimatorCompensation, make_compensation

    assert rg.FeedbackLinearization(compensation="estimate").compensation.name == "estimate"
    with pytest.warns(DeprecationWarning, match=rf"compensation 'fte' is {NEXT}; use 'estimate'"):
        fl = rg.FeedbackLinearization(compensation="fte")
    assert isinstance(fl.compensation, EstimatorCompensation)
    assert fl.to_dict() == rg.FeedbackLinearization(compensation="estimate").to_dict()
    with pytest.warns(DeprecationWarning, match="use 'estimate'"):
        assert isinstance(make_compensation("fte"), EstimatorCompensation)
    control = {"experiment": {"tasks": ["control"]}}
    new = validate_config({**control, "control": {"compensations": ["none", "estimate"]}},
                          where="old.toml")
    with pytest.warns(DeprecationWarning, match=r"old.toml: \[control\] compensations 'fte' "
                      r"is deprecated"):
        old = validate_config({**control, "control": {"compensations": ["none", "fte"]}},
                              where="old.toml")
    assert old == new and old.control.compensations == ("none", "estimate")
    # the command line: one warning line, then the new name checked (refused here: no
    # estimator for the estimate)
    assert main(["simulate", "--compensation", "fte", "--no-estimator", "--out",
                 str(tmp_path / "out")]) == 2
    err = capsys.readouterr().err.splitlines()
    assert err[0] == (f"rehabgp: warning: --compensation 'fte' is deprecated since rehabgp "
                      f"{UNRELEASED} and will be removed in {removal(UNRELEASED)}; use "
                      f"'estimate' (the same compensation: the output of whichever estimator "
                      f"runs) instead")
    assert err[1] == ("rehabgp: error: --compensation estimate needs the estimator (drop "
                      "--no-estimator)")


def test_a_scenario_kernel_of_the_packed_layout_still_runs():
    """Before 0.7.0 a scenario's kernel read ``p = [params.packed(), *coeffs]``: such a kernel
    still gets that array, warned; one written for ScenarioParams gets those, silently."""
    from numba import njit

    from rehabgp.dynamics.kernels import MV_SIZE, ScenarioParams

    @njit
    def old_kernel(t, x, p, s):
        return p[MV_SIZE] * x[2], p[MV_SIZE + 1]

    @njit
    def new_kernel(t, x, p, s):
        return p.coeffs[0] * x[2], p.coeffs[1]

    params = rg.RobotParams.default()
    with pytest.warns(DeprecationWarning, match=r"a Scenario kernel \(old_kernel\) reading "
                      rf"p = \[params.packed\(\), \*coeffs\] is {NEXT}; use p.mv and "
                      r"p.coeffs"):
        old = rg.Scenario("old", old_kernel, [-0.5, 0.25], params, {})
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        new = rg.Scenario("new", new_kernel, [-0.5, 0.25], params, {})
    assert isinstance(new.params(), ScenarioParams)
    np.testing.assert_array_equal(old.params(), np.r_[params.packed(), -0.5, 0.25])
    q, qd = np.array([0.1, -0.4]), np.array([0.3, -0.2])
    assert old(0.5, q, qd).tolist() == new(0.5, q, qd).tolist() == [-0.5 * 0.3, 0.25]


def test_a_configuration_as_a_dict_still_works():
    """Before 0.6.0 the configuration was a dict of dicts: one passed to the experiment layer
    is validated again (warned), and indexing a plan by table still reads (warned)."""
    from rehabgp.experiments.config import as_config

    cfg = validate_config({"gp": {"trend": "linear"}}, where="old.toml")
    with pytest.warns(DeprecationWarning, match=r"cfg\['gp'\] is deprecated"):
        table = cfg["gp"]
    assert table["trend"] == "linear"
    legacy = {**cfg.to_dict(), "_source": "old.toml", "_base_dir": "."}
    with pytest.warns(DeprecationWarning, match="a configuration as a dict is deprecated"):
        assert as_config(legacy) == cfg


def test_the_command_line_shows_a_renamed_key_as_one_warning_line(tmp_path, capsys):
    from rehabgp.cli import main

    cfg = tmp_path / "old.toml"
    cfg.write_text("[estimator]\np0 = 3\n\n[simulation]\ndt = -1.0\n")  # refused after the warning
    assert main(["run", str(cfg), "--out", str(tmp_path / "out")]) == 2
    err = capsys.readouterr().err.splitlines()
    assert err[0] == (f"rehabgp: warning: {cfg}: [estimator] p0 is deprecated since rehabgp "
                      f"0.5.0 and will be removed in {REMOVAL}; use power = ... instead")
    assert err[1].startswith("rehabgp: error: ") and len(err) == 2


def test_point_predictors_of_0_5_warn_and_equal_point_mean():
    """Deprecated in 0.6.0 (the second copy of the compiled point mean is gone): each still
    gives what point_mean / point_mean_std on point_model() give."""
    from rehabgp.gp import FastPredictor, UniversalKriging, point_mean, point_workspace
    from rehabgp.gp import predict_mean_point as from_package
    from rehabgp.gp.point import predict_mean_point

    assert predict_mean_point is from_package
    rng = np.random.default_rng(4)
    X = rng.uniform(-1, 1, (30, 2))
    model = UniversalKriging(random_state=0).fit(X, np.sin(X).sum(axis=1))
    pm = model.point_model()
    ref = np.empty(1)
    point_mean(pm, X[3], point_workspace(pm), ref)
    later = r"deprecated since rehabgp 0.6.0 and will be removed in 0.8.0"
    with pytest.warns(DeprecationWarning, match=rf"compiled_arrays\(\) is {later}.*point_model"):
        arrays = model.compiled_arrays()
    out = np.empty(1)
    with pytest.warns(DeprecationWarning, match=rf"predict_mean_point is {later}"):
        predict_mean_point(X[3], *arrays, out)
    assert out[0] == ref[0]  # the same compiled kernel on the same arrays, one process
    with pytest.warns(DeprecationWarning, match=rf"fast_predictor\(\) is {later}") as record:
        fp = model.fast_predictor()
    assert len(record) == 1 and fp(X[3]) == ref[0]
    with pytest.warns(DeprecationWarning, match=rf"FastPredictor is {later}"):
        FastPredictor(pm, pm, True)


# --- names that meant two things (deprecated in the release after 0.6.0) ---------------------
NEXT = rf"deprecated since rehabgp {UNRELEASED} and will be removed in {removal(UNRELEASED)}"
#: a result saved by rehabgp 0.6.0 (main at 559c6d0): ``rg.simulate(0.1, 1e-3,
#: dynamics="eq35", estimator=KalmanFilter(), sampler=rg.IntegrateAndDump(100.0),
#: seed=0).save(...)``; its log and sample columns 17-18 / 9-10 were named psi1, psi2
SAVED_0_6_0 = Path(__file__).parent / "sim" / "data" / "result-0.6.0-kalman.npz"


def test_super_twisting_lipschitz_keyword_and_diagnose_key():
    from rehabgp.estimators import SuperTwistingObserver

    new = SuperTwistingObserver.from_lipschitz(lipschitz=40.0)
    assert new.to_dict() == SuperTwistingObserver.from_lipschitz(40.0).to_dict()
    with pytest.warns(DeprecationWarning, match=rf"SuperTwistingObserver.from_lipschitz\(L=...\) "
                                                rf"is {NEXT}; use lipschitz=... instead"):
        old = SuperTwistingObserver.from_lipschitz(L=40.0)
    assert old.to_dict() == new.to_dict()
    with pytest.raises(TypeError, match=r"got both L= \(deprecated\) and lipschitz="):
        SuperTwistingObserver.from_lipschitz(L=40.0, lipschitz=40.0)
    res = rg.simulate(0.5, 1e-3, dynamics="eq35", estimator=new)
    with warnings.catch_warnings():
        warnings.simplefilter("error", DeprecationWarning)
        d = new.diagnose(res, warn=False)
        assert "lipschitz" in d and "L" not in list(d)  # iteration, json: only the new key
    assert 0.0 < d["lipschitz"] < 40.0  # eq. 35's slow h (finite: the run has 0.1 s windows)
    with pytest.warns(DeprecationWarning, match=rf"diagnose\(\)\['L'\] is {NEXT}; use "
                                                r"SuperTwistingObserver.diagnose\(\)\['lipschitz'\]"):
        assert d["L"] == d["lipschitz"]
    with pytest.warns(DeprecationWarning, match=r"\['L'\]"):
        assert d.get("L") == d["lipschitz"]
    with pytest.warns(DeprecationWarning, match=r"\['L'\]"):
        assert copy.deepcopy(d)["L"] == d["lipschitz"]  # a copy keeps the old key working


def test_the_log_columns_psi_are_aux():
    """The estimator's diagnostic output was logged as psi1, psi2 whatever the estimator."""
    from rehabgp.core import layout

    assert layout.LOG_COLUMNS[17:19] == ("aux1", "aux2") and "psi1" not in list(
        layout.LOG_COLUMNS)
    with pytest.warns(DeprecationWarning, match=rf"the column name 'psi1' is {NEXT}; use "
                                                r"'aux1' instead"):
        assert layout.LOG_COLUMNS.index("psi1") == 17
    with pytest.warns(DeprecationWarning, match=r"'psi2'.*use 'aux2'"):
        assert "psi2" in layout.SAMPLE_COLUMNS
    with pytest.warns(DeprecationWarning, match=rf"rehabgp.core.layout.SAMPLE_PSI is {NEXT}; "
                                                r"use rehabgp.core.layout.SAMPLE_AUX instead"):
        assert layout.SAMPLE_PSI == layout.SAMPLE_AUX == slice(9, 11)
    with pytest.raises(AttributeError, match="no attribute 'SAMPLE_PHI'"):
        layout.SAMPLE_PHI


def test_a_result_saved_by_0_6_0_loads_with_the_new_names(tmp_path):
    res = rg.SimulationResult.load(SAVED_0_6_0)
    assert res.log.shape == (100, 24) and res.samples.shape == (10, 13)
    np.testing.assert_array_equal(res.aux, res.log[:, 17:19])
    assert res.aux[0, 0] > 0.0  # the Kalman filter's posterior std of h
    with pytest.warns(DeprecationWarning, match=rf"SimulationResult.psi of a KalmanFilter run "
                                                rf"is {NEXT}; use SimulationResult.aux"):
        assert res.psi is not None and np.array_equal(res.psi, res.aux)
    with pytest.warns(DeprecationWarning, match=r"'psi1'.*use 'aux1'"):
        path = res.to_csv(tmp_path / "r.csv", columns=("t", "psi1"))
    rows = path.read_text().splitlines()
    assert rows[0] == "t,aux1" and float(rows[1].split(",")[1]) == res.aux[0, 0]


def test_psi_of_the_finite_time_estimator_does_not_warn():
    res = rg.simulate(0.05, 1e-3, dynamics="eq35", estimator=rg.FiniteTimeEstimator())
    with warnings.catch_warnings():
        warnings.simplefilter("error", DeprecationWarning)
        np.testing.assert_array_equal(res.psi, res.aux)
    assert rg.simulate(0.05, 1e-3).psi is None  # no estimator: nothing to warn about
