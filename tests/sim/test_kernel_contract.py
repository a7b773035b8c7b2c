"""The kernel contract: signatures checked when a component is built, typing errors named.

A user's kernel of the wrong arity is refused when its component is bound (before anything
compiles), and one that does not fit the loop's arguments or returns the wrong shape fails
with a TypeError naming the user's function and the signature its slot expects, instead of a
numba error inside the generated loop module.
"""

from __future__ import annotations

import numpy as np
import pytest
from numba import njit

import rehabgp as rg
from rehabgp.core.components import Controller, Estimator
from rehabgp.dynamics import UserDynamics

FL = rg.FeedbackLinearization


@njit
def _torque_four_args(t, y, c, mv):
    return 0.0, 0.0


@njit
def _torque_three_values(t, y, c, mv, p, s):
    return 0.0, 0.0, 0.0


@njit
def _torque_ok(t, y, c, mv, p, s):
    return -p[0] * y[2], -p[0] * y[3]


class _Ctrl(Controller):
    def __init__(self, kernel):
        self.kernel = kernel
        self.compensation = rg.control.NoCompensation()

    def kernels(self):
        return {"torque": self.kernel}

    def params(self, ctx=None):
        return np.array([2.0])


def test_a_kernel_of_the_wrong_arity_is_refused_when_the_component_is_bound():
    with pytest.raises(TypeError) as info:
        rg.Simulation(0.01, 1e-3, controller=_Ctrl(_torque_four_args))
    msg = str(info.value)
    assert "_torque_four_args" in msg and "test_kernel_contract" in msg
    assert "torque(t, y, c, mv, p, s) -> (tau1, tau2)" in msg


def test_a_kernel_returning_the_wrong_shape_is_named_with_its_signature():
    with pytest.raises(TypeError) as info:
        rg.simulate(0.01, 1e-3, controller=_Ctrl(_torque_three_values))
    msg = str(info.value)
    assert "_torque_three_values" in msg and "UniTuple(float64 x 3)" in msg
    assert "torque(t, y, c, mv, p, s) -> (tau1, tau2)" in msg
    assert "loop_" not in msg  # not the generated module


def test_a_correct_user_kernel_still_runs():
    r = rg.simulate(0.02, 1e-3, controller=_Ctrl(_torque_ok), qd0=(0.1, 0.0))
    assert r.metadata["loop"] == "compiled" and np.all(np.isfinite(r.tau))


@njit
def _h_two_args(t, q):
    return 0.0, 0.0


@njit
def _h_three_values(t, q, qd):
    return 0.0, 0.0, 0.0


def test_user_dynamics_check_the_users_function():
    with pytest.raises(TypeError, match=r"_h_two_args.*h\(t, q, qd\)"):
        UserDynamics(_h_two_args)
    with pytest.raises(TypeError, match=r"_h_three_values.*h\(t, q, qd\) -> \(h1, h2\)"):
        rg.simulate(0.01, 1e-3, dynamics=_h_three_values)


@njit
def _output_wrong_type(t, y, mv, p, s, out):
    out[0] = y  # an array into a float


@njit
def _update_ok(t, y, tau, mv, p, s, out, dtc):
    return None


class _Est(Estimator):
    def kernels(self):
        return {"output": _output_wrong_type, "update": _update_ok}


def test_a_kernel_that_does_not_type_with_the_loops_arguments_is_named():
    with pytest.raises(TypeError) as info:
        rg.simulate(0.01, 1e-3, estimator=_Est())
    msg = str(info.value)
    assert "_output_wrong_type" in msg and "output(t, y, mv, p, s, out)" in msg


# --- one estimator interface ---------------------------------------------------------------
def test_check_rate_is_the_deprecated_spelling_of_check_discretisation():
    est = rg.FiniteTimeEstimator(kd=2500.0)
    with pytest.raises(ValueError, match="kd x control_dt"):
        est.check_discretisation(1e-3)
    with pytest.warns(DeprecationWarning, match="check_discretisation"), \
            pytest.raises(ValueError, match="kd x control_dt"):
        est.check_rate(1e-3)
    with pytest.raises(ValueError, match=r"\[estimator\] kd x --dt"):
        est.check_discretisation(1e-3, names={"kd": "[estimator] kd", "control_dt": "--dt"})


def test_an_estimator_overriding_the_old_name_is_still_checked_before_a_run():
    calls = []
    with pytest.warns(DeprecationWarning, match="check_rate"):
        class OldStyle(rg.estimators.DisturbanceObserver):
            def check_rate(self, control_dt):
                calls.append(control_dt)
                raise ValueError("refused by the old check")

    with pytest.raises(ValueError, match="refused by the old check"):
        rg.simulate(0.01, 1e-3, estimator=OldStyle())
    assert calls == [1e-3]


def test_planned_bound_is_one_call_for_every_estimator():
    # the FTE's: Lemma 1 from the planned initial error xi0 - qd0 (0 without xi0)
    fte = rg.FiniteTimeEstimator(xi0=(0.5, -0.2))
    assert fte.planned_bound(1e-3, qd0=(0.1, 0.1)) == fte.convergence_time_bound([0.4, -0.3])
    assert rg.FiniteTimeEstimator().planned_bound(1e-3) == 0.0
    ndob = rg.estimators.DisturbanceObserver(gain=50.0)
    r = rg.simulate(0.05, 1e-3, estimator=ndob)
    assert ndob.planned_bound(1e-3) == ndob.convergence_bound(r) > 0.0


# --- the monitor is a component -------------------------------------------------------------
def test_the_fault_monitor_is_a_component_of_the_loop():
    from rehabgp.core.components import Monitor
    from rehabgp.core.monitor import FaultMonitor

    sim = rg.Simulation(0.01, 1e-3, monitor=FaultMonitor(frozen_ticks=5))
    mon = sim.component("monitor")
    assert isinstance(mon, Monitor) and mon.frozen_ticks == 5
    assert set(mon.checked_kernels()) == {"check"}


# --- Python plants step through the integrator components -----------------------------------
def test_a_python_plant_runs_the_integrator_kernel_exactly_as_textbook_rk4():
    """The plant's step is the integrator component's kernel run as Python: the same
    operations on the same inputs as RK4 written out with numpy, so the states are equal."""
    from rehabgp.robot import kernels as K

    plant = rg.AnalyticPlant()
    mv = plant.params.packed()

    def h(t, q, qd):
        return np.array([0.3 * np.sin(t) - 0.5 * qd[0], -0.2 * q[1]])

    def f(t, s, tau):
        hh = h(t, s[:2], s[2:])
        a = K.acceleration(mv, s[0], s[1], s[2], s[3], tau[0], tau[1], hh[0], hh[1])
        return np.array([s[2], s[3], a[0], a[1]])

    x, tau, dt = np.array([0.1, -0.2, 0.3, 0.05]), np.array([1.5, -0.7]), 1e-3
    for method in ("rk4", "euler"):
        s = x.copy()
        for i in range(5):
            t = 0.2 + i * dt
            k1 = f(t, s, tau)
            if method == "euler":
                s = s + dt * k1
                continue
            k2 = f(t + 0.5 * dt, s + 0.5 * dt * k1, tau)
            k3 = f(t + 0.5 * dt, s + 0.5 * dt * k2, tau)
            k4 = f(t + dt, s + dt * k3, tau)
            s = s + (dt / 6.0) * (k1 + 2.0 * k2 + 2.0 * k3 + k4)
        np.testing.assert_array_equal(plant.advance(0.2, x, tau, 5, dt, method, h), s)
        np.testing.assert_array_equal(plant.last_qdd, f(0.2, x, tau)[2:])


@njit(inline="always", error_model="numpy")
def _late_euler_step(f, t, dt, q1, q2, qd1, qd2, tau1, tau2, a):  # pragma: no cover
    # a first-order scheme whose only stage is at the step's middle, not at its start
    d1, d2, d3, d4 = f(t + 0.5 * dt, q1, q2, qd1, qd2, tau1, tau2, a)
    return q1 + dt * d1, q2 + dt * d2, qd1 + dt * d3, qd2 + dt * d4


class _LateEuler(rg.core.components.Integrator):
    order = 1
    name = "late_euler"

    def kernels(self):
        return {"step": _late_euler_step}


def test_h_true_is_the_acceleration_at_the_ticks_start_whatever_the_first_stage():
    """h_true comes from the plant's acceleration at the tick's start, whatever the scheme
    evaluates first (here: the step's middle). Without a model mismatch it is the scenario's h
    up to rounding (1e-9 rad/s^2: the acceleration and M^-1 tau are O(10) here, subtracted in
    float64)."""
    kw = dict(dynamics="eq35", controller=FL(), control_dt=1e-3, qd0=(0.2, -0.1))
    for method in ("rk4", _LateEuler()):
        r = rg.simulate(0.05, 1e-4, method=method, **kw)
        np.testing.assert_allclose(r.h_true, r.h, rtol=0, atol=1e-9)
