"""The same closed loop on the analytic plant and on MuJoCo, through :func:`rehabgp.simulate`.

Loop: feedback linearisation tracking eq. 37 (k1 = 30, k2 = 10), the finite-time estimator running
on the measured state, eq. 35 dynamics, control_dt = 1 ms. The analytic plant runs compiled and
evaluates h at every RK4 stage; MuJoCo runs from the Python loop and holds ``qfrc_applied = M h``
over each step. The held force is h delayed by dt / 2 on average, i.e. an acceleration bias
``-(dt / 2) dh/dt``: the two trajectories differ at first order in dt, and because the tracking
error dynamics ``e'' + k2 e' + k1 e = disturbance`` are exponentially stable the difference does
not accumulate but follows the bias through that filter.
"""

from __future__ import annotations

import functools
import warnings

import numpy as np
import pytest

mujoco = pytest.importorskip("mujoco")

import rehabgp as rg  # noqa: E402
from rehabgp.estimators import SlidingConditionWarning  # noqa: E402
from rehabgp.sim.mujoco_plant import MujocoPlant  # noqa: E402

T = 3.0
K1, K2 = 30.0, 10.0


@functools.cache
def _run(plant: str, dt: float, compensation: str = "none", mismatch: bool = False):
    params = rg.RobotParams.default()
    true = params.replace(m2=1.3 * params.m2, l1=1.1 * params.l1) if mismatch else params
    if plant == "mujoco-instance":
        plant = MujocoPlant(true)
    with warnings.catch_warnings():
        if mismatch:  # the model error adds to h and exceeds nu: the warning is expected
            warnings.simplefilter("ignore", SlidingConditionWarning)
        return rg.simulate(
            T, dt, params=params, true_params=true, plant=plant, dynamics="eq35",
            controller=rg.FeedbackLinearization(k1=K1, k2=K2, compensation=compensation),
            estimator=rg.FiniteTimeEstimator(), sampler=rg.IntegrateAndDump(50.0),
            control_dt=1e-3,
        )


def _gap(dt, compensation="none", mismatch=False):
    a = _run("analytic", dt, compensation, mismatch)
    m = _run("mujoco", dt, compensation, mismatch)
    np.testing.assert_array_equal(a.t, m.t)
    return a, m, float(np.max(np.abs(m.q - a.q)))


def _tracking_error(res):
    return float(np.max(np.abs(res.q - rg.paper_reference()(res.t)[0])))


def test_loops_run_as_expected():
    a, m, _ = _gap(1e-3)
    assert a.metadata["loop"] == "compiled"
    assert m.metadata["loop"] == "python"
    assert a.metadata["plant"]["type"] == "AnalyticPlant"
    assert m.metadata["plant"]["type"] == "MujocoPlant"
    assert len(a) == len(m) == round(T / 1e-3)


@pytest.mark.parametrize("compensation", ["none", "estimate"])
def test_plant_gap_is_first_order_in_dt(compensation):
    _, _, g1 = _gap(1e-3, compensation)
    _, _, g2 = _gap(5e-4, compensation)
    # halving dt halves the gap (first order); above round-off, so h is really applied by MuJoCo
    assert 1.7 < g1 / g2 < 2.3, (g1, g2)
    assert g2 > 1e-9


@pytest.mark.parametrize("dt", [1e-3, 5e-4])
def test_plant_gap_is_the_filtered_zero_order_hold_bias(dt):
    """Re-derive the gap: integrate Delta'' + k2 Delta' + k1 Delta = -(dt / 2) dh/dt.

    dh/dt is taken along the analytic run's logged h. Neglected: the q-dependence of h through
    Jp(q) (|dJp/dq| |f| ~ 3 against k1 = 30, i.e. ~10 %) and O(dt^2) terms.
    """
    from scipy.integrate import solve_ivp

    a, m, gap = _gap(dt)
    t = a.t
    hdot = np.gradient(a.h, t, axis=0)

    def rhs(tt, z):
        bias = -(dt / 2) * np.array([np.interp(tt, t, hdot[:, i]) for i in range(2)])
        return np.concatenate([z[2:], bias - K1 * z[:2] - K2 * z[2:]])

    sol = solve_ivp(rhs, (t[0], t[-1]), np.zeros(4), t_eval=t, max_step=1e-2, rtol=1e-8,
                    atol=1e-13)
    predicted = sol.y[:2].T
    actual = m.q - a.q
    assert np.max(np.abs(actual - predicted)) < 0.15 * gap, (gap, np.max(np.abs(predicted)))
    # a priori bound: the error filter's DC gain is 1 / k1 and it has no resonance peak
    # (|k1 - w^2 + i k2 w| >= k1 for all w since k2^2 > 2 k1); allow 2x for its L1 norm.
    assert gap < 2.0 * (dt / 2) * np.max(np.abs(hdot)) / K1


@pytest.mark.parametrize("compensation", ["none", "estimate"])
def test_plant_gap_is_far_below_the_tracking_error(compensation):
    a, m, gap = _gap(1e-3, compensation)
    err = _tracking_error(a)
    assert err > 1e-3
    assert gap < 1e-3 * err
    assert _tracking_error(m) == pytest.approx(err, rel=1e-2)


def test_estimator_compensation_absorbs_the_hold_bias():
    """With compensation "estimate" the estimator sees the ZOH bias as part of h and cancels it."""
    _, _, g_none = _gap(1e-3, "none")
    _, _, g_fte = _gap(1e-3, "estimate")
    assert g_fte < 0.2 * g_none


def test_estimator_window_averages_agree_between_plants():
    a, m, _ = _gap(1e-3)
    assert a.samples.shape == m.samples.shape and a.samples.shape[0] == 50 * T
    np.testing.assert_allclose(m.samples[:, 0], a.samples[:, 0], rtol=0, atol=1e-12)
    late = a.samples[:, 0] > 1.0
    # each 20 ms average still carries chatter residue of a few rad/s^2 (SPEC section 3), but
    # its mean over the late windows is h on both plants ...
    for res in (a, m):
        resid = res.samples[late, 5:7] - res.samples[late, 7:9]
        assert np.all(np.abs(resid.mean(axis=0)) < 0.1), resid.mean(axis=0)
    # ... and the plants agree window by window far below that residue
    err_a = np.max(np.abs(a.samples[late, 5:7] - a.samples[late, 7:9]))
    gap = np.max(np.abs(m.samples[late, 5:9] - a.samples[late, 5:9]))
    assert err_a > 0.5
    assert gap < 0.01 * err_a, (gap, err_a)


@pytest.mark.parametrize("plant", ["analytic", "mujoco", "mujoco-instance"])
def test_model_mismatch_reaches_the_plant(plant):
    matched = _run(plant, 1e-3)
    mism = _run(plant, 1e-3, mismatch=True)
    nominal = rg.RobotParams.default()
    true = nominal.replace(m2=1.3 * nominal.m2, l1=1.1 * nominal.l1)
    assert mism.metadata["plant"]["params"] == true.to_dict()
    assert mism.metadata["params"] == nominal.to_dict()
    # the nominal controller no longer cancels the true dynamics: tracking gets visibly worse
    assert np.max(np.abs(mism.q - matched.q)) > 1e-3


def test_model_mismatch_gap_between_plants_stays_first_order():
    _, _, g1 = _gap(1e-3, mismatch=True)
    _, _, g2 = _gap(5e-4, mismatch=True)
    a, _, _ = _gap(1e-3, mismatch=True)
    assert 1.7 < g1 / g2 < 2.3, (g1, g2)
    assert g1 < 1e-3 * _tracking_error(a)
    # the instance path and the "mujoco" name build the same plant
    np.testing.assert_allclose(_run("mujoco-instance", 1e-3, mismatch=True).log,
                               _run("mujoco", 1e-3, mismatch=True).log, rtol=0, atol=1e-12)


def test_mujoco_plant_rejects_a_different_integration_method():
    with pytest.raises(ValueError, match="integrator"):
        rg.simulate(0.01, 1e-3, plant="mujoco", method="euler", dynamics="eq35")
