"""The true unknown dynamics: each plant's own acceleration (``Plant.last_qdd``) and ``h_true``."""

from __future__ import annotations

import numpy as np
import pytest

import rehabgp as rg
from rehabgp.robot import kernels as K
from rehabgp.sim.plants import AnalyticPlant, Plant

X = np.array([0.3, -0.4, 0.5, -1.0])
TAU = np.array([1.0, -2.0])


def _h(t, q, qd):
    return np.array([0.3 * np.sin(q[0]) + 0.1 * t, -0.2 * qd[1]])


def test_base_plant_reports_nan_until_advanced():
    assert np.isnan(Plant().last_qdd).all() and Plant().last_qdd.shape == (2,)


@pytest.mark.parametrize("method", ["rk4", "euler"])
def test_analytic_last_qdd_is_the_acceleration_at_the_start(method):
    plant = AnalyticPlant(rg.RobotParams.default())
    plant.advance(0.2, X, TAU, 5, 1e-4, method, _h)
    hh = _h(0.2, X[:2], X[2:])
    expected = K.acceleration(plant.params.packed(), *X, *TAU, *hh)
    np.testing.assert_array_equal(plant.last_qdd, expected)  # same function, same inputs


def test_mujoco_last_qdd_matches_the_analytic_equations():
    pytest.importorskip("mujoco")
    from rehabgp.sim.mujoco_plant import MujocoPlant

    params = rg.RobotParams.default().replace(m2=1.3)
    a, m = AnalyticPlant(params), MujocoPlant(params)
    a.advance(0.2, X, TAU, 5, 1e-4, "rk4", _h)
    m.advance(0.2, X, TAU, 5, 1e-4, "rk4", _h)
    # two independent implementations of M, C qd and Q: they agree to round-off of accelerations
    # of order 10-100 rad/s^2 (a few hundred ulps of the 2x2 solve and MuJoCo's factorisation)
    np.testing.assert_allclose(m.last_qdd, a.last_qdd, rtol=0, atol=1e-9)


# --- h_true in the closed loop ------------------------------------------------------------
T, DT, DTC = 1.0, 1e-4, 1e-3


class SteppedAnalytic(AnalyticPlant):
    """The analytic plant forced through the Python driver (its own ``advance``)."""

    def advance(self, t, x, tau, n_steps, dt, method, h):
        return super().advance(t, x, tau, n_steps, dt, method, h)


def _run(plant=None, scale=1.1, dynamics="eq35", compensation="none"):
    params = rg.RobotParams.default()
    true = params.scaled(scale)
    if plant == "stepped":
        plant = SteppedAnalytic(true)
    return rg.simulate(T, DT, params=params, true_params=true, plant=plant, dynamics=dynamics,
                       controller=rg.FeedbackLinearization(compensation=compensation),
                       control_dt=DTC)


def _expected(res, true, nominal, h):
    """h_true recomputed with the numpy model: true forward dynamics minus the nominal one."""
    rt, rn = rg.KneeRobot(true), rg.KneeRobot(nominal)
    out = [rt.forward_dynamics(q, qd, tau, hh) - rn.forward_dynamics(q, qd, tau)
           for q, qd, tau, hh in zip(res.q, res.qd, res.tau, h, strict=True)]
    return np.array(out)


def test_compiled_h_true_is_the_true_minus_the_nominal_acceleration():
    res = _run()
    assert res.metadata["loop"] == "compiled"
    params = rg.RobotParams.default()
    expected = _expected(res, params.scaled(1.1), params, res.h)
    # numpy's 2x2 solve against the kernels' closed-form inverse on accelerations of O(10)
    # rad/s^2: round-off of 1e-13; the mismatch term itself is O(1), far above it
    np.testing.assert_allclose(res.h_true, expected, rtol=0, atol=1e-10)
    assert np.max(np.abs(res.h_true - res.h)) > 0.1  # the mass mismatch is in it


def test_without_mismatch_h_true_is_the_scenario_h():
    res = _run(scale=1.0)
    # (a + h) - a for nominal accelerations a of O(10) rad/s^2: a few ulps of a
    np.testing.assert_allclose(res.h_true, res.h, rtol=0, atol=1e-12)


def test_python_stepped_plant_gives_the_compiled_h_true():
    a, p = _run(), _run("stepped")
    assert (a.metadata["loop"], p.metadata["loop"]) == ("compiled", "python")
    # the same equations: the Python RK4 in numpy and the compiled one order the operations
    # differently (and numba may contract multiply-adds), a relative 1e-16 per step that the
    # stable loop keeps below ~1e-11 rad over the run; h_true (O(10) rad/s^2 from states and
    # torques that differ by as little) agrees to 1e-8
    np.testing.assert_allclose(p.q, a.q, rtol=0, atol=1e-9)
    np.testing.assert_allclose(p.h_true, a.h_true, rtol=0, atol=1e-8)


def test_mujoco_h_true_is_its_own_acceleration_against_the_nominal_model():
    pytest.importorskip("mujoco")
    from rehabgp.sim.mujoco_plant import MujocoPlant

    params = rg.RobotParams.default()
    res = _run(MujocoPlant(params.scaled(1.1)))
    assert res.metadata["loop"] == "python"
    # MuJoCo's qacc (its own M, C qd, Q) at the logged states and torques against the analytic
    # equations there: independent implementations agreeing to round-off (see above)
    np.testing.assert_allclose(res.h_true, _expected(res, params.scaled(1.1), params, res.h),
                               rtol=0, atol=1e-8)


def test_a_plant_without_acceleration_falls_back_to_h_with_a_warning():
    class Silent(Plant):
        def advance(self, t, x, tau, n_steps, dt, method, h):
            return np.asarray(x, float)

    with pytest.warns(UserWarning, match="reports no acceleration"):
        res = rg.simulate(0.01, DT, plant=Silent(), dynamics="eq35", control_dt=DTC)
    np.testing.assert_array_equal(res.h_true, res.h)


def test_oracle_compensates_the_mass_mismatch_better_than_the_estimator():
    def error(comp):
        res = rg.simulate(2.0, DT, params=rg.RobotParams.default(),
                          true_params=rg.RobotParams.default().scaled(1.1), dynamics="eq35",
                          controller=rg.FeedbackLinearization(compensation=comp),
                          estimator=rg.FiniteTimeEstimator(nu=30.0), control_dt=DTC)
        late = res.t >= 1.0
        return np.sqrt(np.mean((res.q[late] - rg.paper_reference()(res.t[late])[0]) ** 2))

    from rehabgp.control import OracleCompensation

    oracle, fte, late = error("oracle"), error("estimate"), error(OracleCompensation(lead=0.0))
    assert oracle < fte and oracle < late, (oracle, fte, late)
