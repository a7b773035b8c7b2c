"""Finite-time estimator: validation, Lemma-1 bound, chatter band, sliding-condition check."""

from __future__ import annotations

import math
import warnings

import numpy as np
import pytest
from hypothesis import HealthCheck, assume, given, settings
from hypothesis import strategies as st

import rehabgp as rg
from rehabgp.estimators import SlidingConditionWarning, check_sliding_condition
from rehabgp.estimators.diagnostics import nominal_drift
from rehabgp.estimators.fte import BAND_MARGIN, VARIANT_CODES, fte_output

FL = rg.FeedbackLinearization


def run(T, est, dynamics="eq35", control_dt=1e-3, sensor=None, **kw):
    # some runs violate the sliding condition on purpose; these tests check the warning of an
    # explicit check_sliding_condition call, not one simulate() may issue itself
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", SlidingConditionWarning)
        return rg.simulate(T, 1e-4, dynamics=dynamics, controller=FL(), estimator=est,
                           control_dt=control_dt, sensor=sensor, **kw)


def no_warning_check(res):
    with warnings.catch_warnings():
        warnings.simplefilter("error", SlidingConditionWarning)
        return check_sliding_condition(res)


# --- validation -----------------------------------------------------------------------------

@pytest.mark.parametrize("kwargs, exc, match", [
    (dict(kd=0.0), ValueError, r"kd must be > 0\.0, got 0\.0"),
    (dict(kd=-1), ValueError, r"kd must be > 0"),
    (dict(kd="20"), TypeError, r"kd must be a real number"),
    (dict(nu=0.0), ValueError, r"nu must be > 0"),
    (dict(nu=math.nan), ValueError, r"nu must be finite"),
    (dict(eps=-5.0), ValueError, r"eps must be > 0"),
    (dict(power=(2, 5)), ValueError, r"power\[0\] \(p0\) must be an odd positive integer, got 2"),
    (dict(power=(3, 4)), ValueError, r"power\[1\] \(q0\) must be an odd positive integer, got 4"),
    (dict(power=(0, 5)), ValueError, r"power\[0\] \(p0\) must be >= 1"),
    (dict(power=(3.0, 5)), TypeError, r"power\[0\] \(p0\) must be an integer"),
    (dict(power=(True, 5)), TypeError, r"power\[0\] \(p0\) must be an integer"),
    (dict(power=(5, 3)), ValueError, r"power must have p0 < q0, got power=\(5, 3\)"),
    (dict(power=(5, 5)), ValueError, r"power must have p0 < q0"),
    (dict(power=3), TypeError, r"power must be a pair"),
    (dict(variant="fast"), ValueError, r"variant must be one of 'paper', 'compensated'"),
    (dict(boundary_layer=0.0), ValueError, r"boundary_layer must be > 0"),
    (dict(xi0=[1.0]), ValueError, r"xi0 must have shape \(2,\)"),
])
def test_constructor_validation_names_the_argument(kwargs, exc, match):
    with pytest.raises(exc, match=match):
        rg.FiniteTimeEstimator(**kwargs)


def test_method_validation():
    est = rg.FiniteTimeEstimator()
    with pytest.raises(ValueError, match=r"control_dt must be > 0"):
        est.chatter_band(0.0)
    with pytest.raises(ValueError, match=r"p_max must be >= 0"):
        est.chatter_band(1e-3, p_max=-1.0)
    with pytest.raises(ValueError, match=r"psi0 must have shape \(2,\)"):
        est.convergence_time_bound([1.0, 2.0, 3.0])
    bare = rg.simulate(0.01, 1e-3)
    for f in (est.observed_convergence_time, check_sliding_condition):
        with pytest.raises(ValueError, match=r"result has no estimator output"):
            f(bare)
    res = run(0.05, est)
    with pytest.raises(ValueError, match=r"window must be > 0"):
        check_sliding_condition(res, window=0.0)
    with pytest.raises(TypeError, match=r"estimator must be a FiniteTimeEstimator"):
        check_sliding_condition(res, "paper")
    with pytest.raises(ValueError, match=r"band must be >= 0"):
        est.observed_convergence_time(res, band=-1.0)


def test_to_dict_round_trip():
    est = rg.FiniteTimeEstimator(kd=10, nu=3, eps=2, power=(1, 3), variant="compensated",
                                 boundary_layer=0.01, xi0=[0.5, -0.5])
    back = rg.FiniteTimeEstimator.from_dict(est.to_dict())
    assert back.to_dict() == est.to_dict()


# --- the output law -------------------------------------------------------------------------

@settings(max_examples=50, deadline=None)
@given(
    state=st.tuples(*[st.floats(-2, 2)] * 4),
    xi=st.tuples(st.floats(-3, 3), st.floats(-3, 3)),
    variant=st.sampled_from(["paper", "compensated"]),
    delta=st.sampled_from([0.0, 0.05]),
)
def test_output_is_eq20(state, xi, variant, delta):
    # hhat = -kd psi - nu sign(psi) - eps sig(psi)^(p0/q0) - |p| sign(psi) - p (paper), the
    # last two terms dropped for the compensated variant, sign -> sat(psi / delta) in a layer
    kd, nu, eps, e = 20.0, 6.0, 5.0, 3 / 5
    mv = rg.RobotParams.default().packed()
    out = fte_output(mv, xi[0], xi[1], *state, kd, nu, eps, e, delta, VARIANT_CODES[variant])
    p = rg.KneeRobot().drift(state[:2], state[2:])
    psi = np.array(xi) - np.array(state[2:])
    sw = np.clip(psi / delta, -1, 1) if delta else np.sign(psi)
    hhat = -kd * psi - nu * sw - eps * np.sign(psi) * np.abs(psi) ** e
    if variant == "paper":
        hhat = hhat - np.abs(p) * sw - p
    np.testing.assert_allclose(out[:2], hhat, rtol=1e-12, atol=1e-12)
    np.testing.assert_allclose(out[2:4], psi, rtol=0, atol=1e-15)
    np.testing.assert_allclose(out[4:], p, rtol=1e-12, atol=1e-12)


# --- Lemma 1 --------------------------------------------------------------------------------

def test_lemma1_constants_and_closed_form():
    est = rg.FiniteTimeEstimator(kd=20, eps=5, power=(3, 5))
    a, b, c = est.lyapunov_constants
    assert (a, c) == (40.0, 0.8) and b == pytest.approx(2**0.8 * 5)
    assert est.convergence_time_bound([0.0, 0.0]) == 0.0
    # the bound is the time for V' = -a V - b V^c to reach 0
    v0 = 0.5 * (3.0**2 + 1.0**2)
    t_bound = est.convergence_time_bound([3.0, -1.0])
    # substitute w = V^(1-c): w' = -(1-c)(a w + b), linear, so w(t) has a closed form
    decay = np.exp(-(1 - c) * a * t_bound)
    w = v0 ** (1 - c) * decay - b / a * (1 - decay)
    assert abs(w) < 1e-12


def test_bound_is_tight_when_only_the_smooth_terms_act():
    # One channel, h = 0, nu -> 0, compensated variant: psi' = -kd psi - eps sig(psi)^e, and
    # with V = psi^2 / 2 that is exactly V' = -a V - b V^c, so psi reaches 0 at the bound.
    # The discrete run (dt_c = 1e-4) enters the band ~1e-7 rad/s slightly earlier: the time
    # the continuous solution spends inside it is band^(1-e) / (eps (1-e)) < 1e-3 s, and
    # Euler's O(dt_c) error in the finite-time approach a few more steps. So the observed
    # time lies in [0.95, 1] x bound; a wrong a, b or c (e.g. a = kd) would leave that range.
    for psi0 in ([3.0, 0.0], [0.0, -1.0]):
        est = rg.FiniteTimeEstimator(nu=1e-3, variant="compensated", xi0=psi0)
        bound = est.convergence_time_bound(psi0)
        res = run(bound + 0.3, est, dynamics="zero", control_dt=1e-4)
        assert est.run_convergence_bound(res) == pytest.approx(bound)
        t_obs = est.observed_convergence_time(res)
        assert 0.95 * bound <= t_obs <= bound


@settings(max_examples=15, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(
    psi0=st.tuples(st.floats(-8, 8), st.floats(-8, 8)),
    variant=st.sampled_from(["paper", "compensated"]),
    scenario=st.sampled_from(["eq35", "eq36", "human_force"]),
    force=st.tuples(st.floats(-4, 4), st.floats(-4, 4)),
)
def test_psi_enters_the_band_before_the_lemma1_bound(psi0, variant, scenario, force):
    # bounded h with nu > ||h||_1 (checked on the true h of the run), random psi0; dt_c = 1e-4
    # makes the discretisation negligible, so the continuous-time Lemma 1 applies
    est = rg.FiniteTimeEstimator(variant=variant, xi0=psi0)
    bound = est.convergence_time_bound(psi0)
    opts = dict(offset=force, amplitude=(1.0, 1.0)) if scenario == "human_force" else None
    res = run(bound + 0.3, est, dynamics=scenario, control_dt=1e-4, dynamics_options=opts)
    assume(np.max(np.abs(res.h).sum(axis=1)) < est.nu)
    t_obs = est.observed_convergence_time(res)
    assert t_obs <= bound + 1e-12
    assert no_warning_check(res)["satisfied"]


# --- chatter band ---------------------------------------------------------------------------

def test_chatter_band_formula():
    est = rg.FiniteTimeEstimator(kd=20, nu=6, eps=5, power=(3, 5))
    comp = rg.FiniteTimeEstimator(kd=20, nu=6, eps=5, power=(3, 5), variant="compensated")
    frac = (1e-3 * 5) ** 2.5
    assert est.chatter_band(1e-3, 30.0, 1.0) == pytest.approx(
        BAND_MARGIN * (1e-3 * (6 + 60 + 1) + frac))
    assert comp.chatter_band(1e-3, 30.0, 1.0) == pytest.approx(
        BAND_MARGIN * (1e-3 * 7 + frac))
    assert comp.chatter_band(1e-3, 0.0, 1.0, noise=1e-4) == pytest.approx(
        comp.chatter_band(1e-3, 0.0, 1.0) + 2e-4)
    # linear term overshoots for 1 < kd dt < 2, explicit Euler unstable beyond
    assert rg.FiniteTimeEstimator(kd=1500).chatter_band(1e-3) > est.chatter_band(1e-3)
    assert rg.FiniteTimeEstimator(kd=2000).chatter_band(1e-3) == math.inf
    wide = rg.FiniteTimeEstimator(boundary_layer=0.5, variant="compensated")
    assert wide.chatter_band(1e-3, 0.0, 1.0) == pytest.approx(BAND_MARGIN * (0.5 + 1e-3))


@pytest.mark.parametrize("variant", ["paper", "compensated"])
@pytest.mark.parametrize("sensor", [None, rg.Sensor(noise_qd=2e-4)], ids=["clean", "noisy"])
def test_post_convergence_psi_fills_the_band(variant, sensor):
    # the band is what explicit Euler allows, not a loose envelope: after convergence |psi|
    # stays inside it and reaches at least half of it (noise-free: > 90 %, since the
    # first-order band is attained and BAND_MARGIN is 1.1)
    est = rg.FiniteTimeEstimator(variant=variant)
    res = run(10.0, est, sensor=sensor)
    band = est.run_chatter_band(res)
    post = np.abs(res.psi[res.t > est.run_convergence_bound(res)]).max()
    assert post <= band
    assert post >= (0.9 / BAND_MARGIN if sensor is None else 0.5) * band
    # the run's band uses only what the robot knows; with the true h it is nearly the same
    p_max = np.abs(nominal_drift(res)).max()
    truth = est.chatter_band(1e-3, p_max, np.abs(res.h).max())
    assert band - 2 * 4 * 2e-4 * (sensor is not None) == pytest.approx(truth, rel=0.05)


def test_observed_time_conventions():
    est = rg.FiniteTimeEstimator(variant="compensated", xi0=[2.0, 0.0])
    res = run(1.0, est)
    assert est.observed_convergence_time(res, band=np.inf) == 0.0
    assert est.observed_convergence_time(res, band=0.0) == math.inf
    t_obs = est.observed_convergence_time(res, band=0.1)
    k = round(t_obs / 1e-3)
    assert np.abs(res.psi[k:]).max() <= 0.1 < np.abs(res.psi[k - 1]).max()


# --- sliding condition ----------------------------------------------------------------------

def steady_offset(est, h):
    """|psi| at which the compensated law balances a constant |h| > nu: kd x + nu + eps x^e."""
    lo, hi = 0.0, h
    for _ in range(100):
        mid = 0.5 * (lo + hi)
        lo, hi = (mid, hi) if est.kd * mid + est.nu + est.eps * mid ** est.exponent < h \
            else (lo, mid)
    return lo


def h_big(t, q, qd):
    return np.array([0.0, 12.0])


def h_l1_only(t, q, qd):
    return np.array([4.0, -4.0])


@pytest.mark.parametrize("variant", ["paper", "compensated"])
def test_nu_too_small_warns_and_psi_does_not_converge(variant):
    # |h_2| = 12 > nu = 6: no switching gain can hold psi_2 at 0 (paper: whenever p_2 >= 0),
    # so psi leaves the band and the local mean of h_hat, which still tracks h (the linear
    # term absorbs the excess), exceeds nu
    est = rg.FiniteTimeEstimator(variant=variant)
    res = run(2.0, est, dynamics=h_big)
    with pytest.warns(SlidingConditionWarning,
                      match=r"nu = 6 rad/s\^2 does not exceed the estimated sup \|\|h\|\|_1 = "
                            r"12(\.\d*)? rad/s\^2.*psi never settled inside the chatter band"):
        out = check_sliding_condition(res)
    assert not out["satisfied"] and not out["converged"]
    assert out["h_l1_max"] == pytest.approx(12.0, abs=out["resolution"] + 0.1)
    assert est.observed_convergence_time(res) == math.inf
    late = res.t > 0.5
    band = out["band"]
    assert np.mean(np.abs(res.psi[late, 1]) > band) > 0.5
    if variant == "compensated":
        # psi_2 sits at the offset where kd psi + nu + eps psi^e = 12
        assert np.mean(res.psi[late, 1]) == pytest.approx(-steady_offset(est, 12.0), rel=0.02)


def test_tiny_nu_on_eq35_warns_and_does_not_converge():
    est = rg.FiniteTimeEstimator(nu=0.3, variant="compensated")  # sup |h_2| = 1.09 on eq. 35
    res = run(10.0, est)
    with pytest.warns(SlidingConditionWarning, match=r"nu = 0\.3 rad/s\^2 does not exceed"):
        out = check_sliding_condition(res)
    assert out["observed_time"] == math.inf
    assert out["h_l1_max"] == pytest.approx(np.abs(res.h).sum(axis=1).max(), abs=0.05)


def test_paper_condition_is_sufficient_not_necessary():
    # ||h||_1 = 8 > nu = 6 but each channel |h_i| = 4 < nu: the guarantee is void (warning)
    # yet the decoupled channels still converge
    est = rg.FiniteTimeEstimator(variant="compensated")
    res = run(1.5, est, dynamics=h_l1_only)
    with pytest.warns(SlidingConditionWarning, match=r"sup \|\|h\|\|_1 = 8\.0"):
        out = check_sliding_condition(res)
    assert out["converged"] and not out["satisfied"]
    assert out["h_abs_max"] == pytest.approx([4.0, 4.0], abs=out["resolution"])


@pytest.mark.parametrize("variant", ["paper", "compensated"])
@pytest.mark.parametrize("dynamics", ["eq35", "eq36"])
def test_default_gains_satisfy_the_condition_on_the_paper_examples(variant, dynamics):
    est = rg.FiniteTimeEstimator(variant=variant)
    res = run(20.0, est, dynamics=dynamics)
    out = no_warning_check(res)
    assert out["satisfied"] and out["converged"]
    true_l1 = np.abs(res.h).sum(axis=1).max()
    # the estimate is within its stated resolution of the truth (sup over both channels)
    assert abs(out["h_l1_max"] - true_l1) <= 2 * out["resolution"]


def test_short_run_is_not_checked():
    est = rg.FiniteTimeEstimator(xi0=[5.0, 5.0])
    res = run(0.1, est)  # shorter than the Lemma-1 bound
    out = no_warning_check(res)
    assert out["checked"] is False and out["satisfied"]


def test_decimated_log_uses_the_sampler_or_is_not_checked():
    est = rg.FiniteTimeEstimator(variant="compensated")
    full = no_warning_check(run(5.0, est))
    sampled = no_warning_check(run(5.0, est, log_every=10, sampler=rg.IntegrateAndDump(50.0)))
    assert sampled["checked"] and sampled["satisfied"]
    assert sampled["h_l1_max"] == pytest.approx(full["h_l1_max"], abs=full["resolution"])
    bare = no_warning_check(run(5.0, est, log_every=10))
    assert bare["checked"] is False
    res = run(2.0, est, dynamics=h_big, log_every=10, sampler=rg.IntegrateAndDump(50.0))
    with pytest.warns(SlidingConditionWarning, match=r"nu = 6 rad/s\^2 does not exceed"):
        check_sliding_condition(res)
