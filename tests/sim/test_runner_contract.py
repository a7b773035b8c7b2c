"""The contract of simulate() / Simulation: one signature, the user's errors named as the
user's, the estimator's discretisation refused as `rehabgp run` refuses it, an online
compensation that cannot learn said so, replace() that leaves the caller's objects alone."""

from __future__ import annotations

import copy
import dataclasses
import inspect
import warnings

import numpy as np
import pytest
from numba import njit

import rehabgp as rg
from rehabgp._errors import UserCodeError
from rehabgp.control import OnlineGPCompensation
from rehabgp.core.components import Integrator
from rehabgp.estimators import DisturbanceObserver
from rehabgp.sim.runner import OnlineLearningWarning, SimulationOptions

STATE = ("q1", "q2", "qd1", "qd2")


def test_simulate_and_simulation_share_one_signature():
    options = [f.name for f in dataclasses.fields(SimulationOptions)]
    sim = inspect.signature(rg.Simulation).parameters
    run = inspect.signature(rg.simulate).parameters
    assert list(sim) == ["T", "dt", *options]
    assert [k for k in run if k != "progress"] == list(sim)
    assert run["progress"].default is False and run["progress"].kind is run["seed"].kind
    for f in dataclasses.fields(SimulationOptions):
        assert sim[f.name].default == f.default == run[f.name].default
        assert sim[f.name].kind is inspect.Parameter.KEYWORD_ONLY
    # the 0.5 keywords, all still there
    assert {"params", "true_params", "plant", "dynamics", "dynamics_options", "controller",
            "estimator", "sensor", "sampler", "control_dt", "torque_limit", "supervisor",
            "joint_limits", "faults", "monitor", "q0", "qd0", "t0", "method", "log_every",
            "seed", "max_steps", "max_log_bytes"} == set(options)
    for call in (rg.simulate, rg.Simulation):
        with pytest.raises(TypeError, match=r"unexpected keyword argument 'contol_dt'"):
            call(0.01, 1e-3, contol_dt=1e-3)


def test_a_python_h_that_raises_is_the_users_error():
    def h(t, q, qd):
        if t > 0.005:
            raise ZeroDivisionError("late")
        return np.zeros(2)

    with pytest.warns(UserWarning, match="plain Python function"), \
            pytest.raises(UserCodeError, match=r"error in your function "
                          r".*\.h at t = 0.00[56]\d* s: raised ZeroDivisionError: late") as info:
        rg.simulate(0.02, 1e-3, dynamics=h)
    assert info.value.function.endswith(".h") and info.value.time > 0.005


def test_an_unstable_observer_discretisation_is_refused_by_simulate():
    ndob = DisturbanceObserver(gain=3000.0)
    with pytest.raises(ValueError) as expected:
        ndob.check_discretisation(1e-3)
    assert "diverge (spectral radius" in str(expected.value)
    with pytest.raises(ValueError) as got:
        rg.simulate(0.01, 1e-4, control_dt=1e-3, estimator=ndob)
    assert str(got.value) == str(expected.value)
    rg.simulate(0.01, 1e-4, control_dt=1e-4, estimator=ndob)  # gain x dt = 0.3: accepted


def _online_controller():
    rng = np.random.default_rng(0)
    X = rng.uniform(-0.5, 0.5, (40, 4))
    gp = rg.UniversalKriging(random_state=0, n_restarts=0).fit(X, 0.1 * np.sin(X[:, :2]))
    return rg.FeedbackLinearization(compensation="gp_online", gp=gp, gp_features=STATE)


def test_an_online_compensation_in_simulate_says_it_does_not_learn():
    fl = _online_controller()
    assert isinstance(fl.compensation, OnlineGPCompensation)
    est = rg.FiniteTimeEstimator()
    with pytest.warns(OnlineLearningWarning, match=r"does not learn.*run_online"):
        rg.simulate(0.01, 1e-4, controller=fl, estimator=est)
    # the piecewise Simulation does not warn: its caller learns between the pieces
    import warnings

    with warnings.catch_warnings():
        warnings.simplefilter("error", OnlineLearningWarning)
        rg.Simulation(0.01, 1e-4, controller=fl, estimator=est).run()


def test_replace_keeps_the_callers_controller_and_updates_the_metadata():
    fl = _online_controller()
    mine = copy.deepcopy(fl.compensation.gp)
    sim = rg.Simulation(0.02, 1e-4, controller=fl, estimator=rg.FiniteTimeEstimator())
    sim.advance(0.01)
    before = copy.deepcopy(sim.metadata["controller"])
    model = copy.deepcopy(mine)
    model.update(np.full((1, 4), 0.45), np.array([[0.3, -0.2]]))
    new = fl.compensation.with_gp(model)
    sim.replace("compensation", new)
    assert fl.compensation is not new and fl.compensation.gp.n_outputs_ == 2
    assert sim.component("controller") is not fl
    assert sim.component("controller").compensation is new
    assert sim.metadata["controller"] == sim.component("controller").to_dict()
    assert sim.metadata["replaced"] == [{"kind": "compensation", "time": sim.time}]
    assert before == fl.to_dict()  # the caller's controller is as it was
    result = sim.run()
    assert result.metadata["controller"] == sim.component("controller").to_dict()


@njit(inline="always", error_model="numpy")
def _heun_step(f, t, dt, q1, q2, qd1, qd2, tau1, tau2, a):  # pragma: no cover - compiled
    k1a, k1b, k1c, k1d = f(t, q1, q2, qd1, qd2, tau1, tau2, a)
    k2a, k2b, k2c, k2d = f(t + dt, q1 + dt * k1a, q2 + dt * k1b, qd1 + dt * k1c,
                           qd2 + dt * k1d, tau1, tau2, a)
    w = 0.5 * dt
    return (q1 + w * (k1a + k2a), q2 + w * (k1b + k2b), qd1 + w * (k1c + k2c),
            qd2 + w * (k1d + k2d))


class _Heun(Integrator):
    """A user's scheme (explicit trapezoidal rule), not one of the built-ins."""

    order = 2
    name = "heun"

    def kernels(self):
        return {"step": _heun_step}


def test_a_custom_integrator_runs_with_a_python_h_as_with_compiled_dynamics():
    scen = rg.make_scenario("eq35", rg.RobotParams.default())
    kw = dict(dt=1e-3, control_dt=2e-3, estimator=rg.FiniteTimeEstimator(),
              sensor=rg.Sensor(noise_q=1e-4), seed=1)
    compiled = rg.simulate(0.3, dynamics="eq35", method=_Heun(), **kw)
    with pytest.warns(UserWarning, match="plain Python function"):
        python = rg.simulate(0.3, dynamics=lambda t, q, qd: scen(t, q, qd), method=_Heun(),
                             **kw)
    assert (compiled.metadata["loop"], python.metadata["loop"]) == ("compiled", "python")
    assert python.metadata["integrator"] == {"type": "_Heun", "name": "heun", "order": 2}
    # the same kernel on the same equations, compiled and as Python: they differ by the
    # rounding of the transcendental functions (numba's libm calls against numpy's) and of
    # the scenario's evaluation order, carried through 150 closed-loop ticks; the built-ins'
    # compiled-versus-Python test (test_simulate.py) holds to the same tolerance
    np.testing.assert_allclose(python.log, compiled.log, rtol=1e-9, atol=1e-10)
    with warnings.catch_warnings():  # the plain-Python warning, said once already
        warnings.simplefilter("ignore", UserWarning)
        builtin = {m: rg.simulate(0.3, dynamics=lambda t, q, qd: scen(t, q, qd), method=m,
                                  **kw).q for m in ("euler", "rk4")}
    # and it is Heun's scheme that ran, not a built-in: at dt = 1 ms it is 6e-3 rad from
    # Euler's and 7e-6 rad from RK4's (global errors O(dt), O(dt^2) and O(dt^4))
    assert np.max(np.abs(builtin["euler"] - python.q)) > 1e-3
    assert np.max(np.abs(builtin["rk4"] - python.q)) > 1e-6


def test_run_online_learns_on_one_simulation_without_touching_the_callers_objects():
    from rehabgp.experiments.pipeline import run_online
    from rehabgp.signals import paper_reference

    rng = np.random.default_rng(0)
    X = rng.uniform(-0.3, 0.3, size=(60, 4))
    gp = rg.UniversalKriging(n_restarts=0, random_state=0).fit(
        X, np.column_stack([np.sin(3 * X[:, 0]), X[:, 2] ** 2]))
    comp = OnlineGPCompensation(gp, STATE, segment=0.5)
    fl = rg.FeedbackLinearization(reference=paper_reference(), compensation=comp)
    est = rg.FiniteTimeEstimator()
    kept = (fl.to_dict(), est.to_dict(), gp.X_train_.copy())
    run = run_online(2.0, fl, est, rg.IntegrateAndDump(10.0),
                     {"dt": 1e-4, "control_dt": 1e-3, "q0": [0.0, 0.0], "qd0": [0.0, 0.0],
                      "dynamics": "eq35"}, STATE)
    assert fl.compensation is comp and comp.gp is gp
    assert (fl.to_dict(), est.to_dict()) == kept[:2]
    np.testing.assert_array_equal(gp.X_train_, kept[2])
    res = run.result
    assert res.t.shape == (2000,) and res.metadata["segments"] == 4
    np.testing.assert_allclose(np.diff(res.t), 1e-3, rtol=1e-9)  # one continuous run
    assert run.n_offered > 0 and run.gp.X_train_.shape[0] == 60 + run.n_admitted
    assert len(res.metadata["replaced"]) == 3
    assert run.trace[0].shape[0] == 200  # every 10th tick of every segment


def test_replace_keeping_a_state_of_another_size_is_refused():
    fl = _online_controller()
    sim = rg.Simulation(0.02, 1e-4, controller=fl, estimator=rg.FiniteTimeEstimator())
    model = copy.deepcopy(fl.compensation.gp)
    model.update(np.full((1, 4), 0.45), np.array([[0.3, -0.2]]))  # one more training point
    with pytest.raises(ValueError, match=r"keep_state=True needs a state of the same size"):
        sim.replace("compensation", fl.compensation.with_gp(model), keep_state=True)
    assert sim.component("compensation") is fl.compensation and "replaced" not in sim.metadata
