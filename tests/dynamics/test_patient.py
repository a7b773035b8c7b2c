"""Knee-patient terms against independent NumPy evaluations of their published formulas, and
their published qualitative behaviour (SPEC section 9)."""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

import rehabgp as rg
from rehabgp.dynamics import (
    Fatigue,
    JointFriction,
    PassiveMoment,
    PatientDynamics,
    StretchReflex,
    VoluntaryEffort,
    make_scenario,
    patient,
)
from rehabgp.experiments.config import ConfigError, validate_config
from rehabgp.experiments.preflight import check_experiment

P = rg.RobotParams.default()
SETTINGS = settings(max_examples=40, deadline=None)


def riener_knee(phi_a, phi_k, phi_h):
    """Riener & Edrich (1999), knee, degrees, N m (flexion positive), written out."""
    return (np.exp(1.800 - 0.0352 * phi_a - 0.0460 * phi_k + 0.0217 * phi_h)
            - np.exp(-3.971 - 0.0004 * phi_a + 0.0495 * phi_k - 0.0128 * phi_h)
            + np.exp(2.220 - 0.150 * phi_k) - 4.820)


def riener_hip(phi_k, phi_h):
    return (np.exp(1.4655 - 0.0034 * phi_k - 0.0750 * phi_h)
            - np.exp(1.3403 - 0.0226 * phi_k + 0.0305 * phi_h) + 8.072)


def mass(p, q2):
    c2 = math.cos(q2)
    m12 = p.m2 * (p.lc2**2 + p.l1 * p.lc2 * c2) + p.I2
    m11 = p.m1 * p.lc1**2 + p.m2 * (p.l1**2 + p.lc2**2 + 2 * p.l1 * p.lc2 * c2) + p.I1 + p.I2
    return np.array([[m11, m12], [m12, p.m2 * p.lc2**2 + p.I2]])


@SETTINGS
@given(st.floats(-0.6, 0.6), st.floats(-2.2, 0.1), st.floats(-3, 3), st.floats(-3, 3),
       st.floats(0.2, 3.0), st.floats(-10, 20))
def test_passive_matches_riener_edrich(q1, q2, qd1, qd2, scale, ankle):
    term = PassiveMoment(scale=scale, damping=(0.7, 0.4), ankle_deg=ankle, hip_offset_deg=80)
    dyn = PatientDynamics(passive=term)
    phi_k, phi_h = -math.degrees(q2), 80 + math.degrees(q1)
    want = np.array([scale * riener_hip(phi_k, phi_h) - 0.7 * qd1,
                     -scale * riener_knee(ankle, phi_k, phi_h) - 0.4 * qd2])
    np.testing.assert_allclose(dyn.torque(0.0, [q1, q2], [qd1, qd2]), want, rtol=1e-12,
                               atol=1e-12)
    # h = M_true^-1 tau_patient
    np.testing.assert_allclose(dyn(0.0, [q1, q2], [qd1, qd2]),
                               np.linalg.solve(mass(P, q2), want), rtol=1e-10, atol=1e-10)


def test_passive_rises_steeply_near_the_end_of_the_range():
    """Seated (hip flexed 90 deg), the stretched hamstrings resist extension with a moment that
    grows exponentially as the knee approaches full extension (and past it); in mid-range the
    joint is compliant."""
    dyn = PatientDynamics(passive=PassiveMoment(damping=0.0, hip=False))
    phi = np.arange(-10.0, 121.0, 1.0)  # knee flexion in degrees
    tau2 = np.array([dyn.torque(0.0, [0.0, -math.radians(f)], [0.0, 0.0])[1] for f in phi])
    stiff = -np.gradient(tau2, phi)  # N m per degree of flexion (tau2 > 0 extends)
    mid = stiff[(phi >= 50) & (phi <= 70)]
    assert np.all(np.diff(tau2[phi <= 40]) > 0)  # the flexing pull fades as the knee flexes
    assert tau2[phi == 0][0] < -30 and tau2[phi == -10][0] < -90  # tau2 < 0: flexing
    assert abs(stiff[phi == 0][0]) > 10 * np.max(np.abs(mid))
    assert np.max(np.abs(tau2[(phi >= 40) & (phi <= 90)])) < 8.0


@SETTINGS
@given(st.floats(-4, 4), st.floats(0.0, 2.0), st.floats(0.0, 1.0), st.floats(0.0, 1.5))
def test_reflex_matches_formula(qd2, q2flex, threshold, kl):
    term = StretchReflex(gain=2.5, threshold=threshold, delay=0.0, stretch_gain=kl,
                         stretch_ref=0.3)
    dyn = PatientDynamics(spasticity=term)
    v, theta = -qd2, q2flex
    want = 2.5 * max(0.0, v - threshold) * (1 + kl * max(0.0, theta - 0.3))
    got = dyn.torque(0.0, [0.0, -q2flex], [0.0, qd2])
    assert got[0] == 0.0
    assert got[1] == pytest.approx(want, rel=1e-12, abs=1e-12)


def test_reflex_zero_below_threshold_and_growing_above():
    dyn = PatientDynamics(spasticity=StretchReflex(gain=3.0, threshold=0.5, delay=0.0))
    v = np.linspace(0.0, 4.0, 81)
    tau = np.array([dyn.torque(0.0, [0.0, -0.8], [0.0, -vi])[1] for vi in v])
    assert np.all(tau[v <= 0.5] == 0.0)
    assert np.all(np.diff(tau[v > 0.5]) > 0)
    assert np.all(tau[v > 0.5] > 0)  # extension: resists the flexion that stretches
    # extension (shortening of the quadriceps) never triggers it
    assert dyn.torque(0.0, [0.0, -0.8], [0.0, 3.0])[1] == 0.0


def _driven_knee(dyn, T=0.6, dt=1e-4):
    """Knee driven open loop through a flexion stretch (torque profile), logged per tick."""
    return rg.simulate(T, dt, dynamics=dyn, q0=(0.0, -0.6), qd0=(0.0, 0.0))


def test_reflex_delay_shifts_the_response_by_the_delay():
    # a prescribed trajectory is what the ring buffer records: compare h along the same path
    prof = VoluntaryEffort.from_profile(np.linspace(0, 1, 1001), np.zeros(1001),
                                        -30 * np.sin(np.linspace(0, 1, 1001) * 8) ** 2)
    base = dict(voluntary=prof)
    res0 = _driven_knee(PatientDynamics(spasticity=StretchReflex(delay=0.0), **base))
    delay = 0.05
    dyn_d = PatientDynamics(spasticity=StretchReflex(delay=delay), **base)
    # replay the same state history through the delayed kernel: its reflex at t equals the
    # undelayed reflex at t - delay (to one control tick)
    from rehabgp.core.components import LoopContext
    from rehabgp.dynamics import patient_kernels as PK

    ctx = LoopContext(P, P, 1e-4, 1e-4, 0.0, np.concatenate([res0.q[0], res0.qd[0]]))
    p, s = dyn_d.params(ctx), dyn_d.initial_state(ctx)
    p_prof = PatientDynamics(**base).params(ctx)
    n = round(delay / 1e-4)
    reflex_d, reflex_0 = [], []
    for k in range(res0.t.size):
        x = np.concatenate([res0.q[k], res0.qd[k]])
        t = res0.t[k]
        reflex_d.append(PK.patient_torque(t, x, p, s)[1] - PK.patient_torque(t, x, p_prof, s)[1])
        reflex_0.append(StretchReflex(delay=0.0).gain * max(0.0, -x[3] - 0.5))
        PK.patient_update(t, x, p, s, 1e-4)
    reflex_d, reflex_0 = np.array(reflex_d), np.array(reflex_0)
    assert np.max(reflex_0) > 1.0  # the stretch is fast enough to trigger the reflex
    np.testing.assert_allclose(reflex_d[n:], reflex_0[:-n], atol=1e-9)
    assert np.all(reflex_d[:n] == 0.0)  # before the delay has passed: the rested history


def test_memory_is_declared_and_window_bias_is_not_measured_with_it():
    """h(t, q, qd) of a patient with fatigue or a delayed reflex is that of a rested patient
    with a still history, not the h the run saw: the window bias (which evaluates h at the
    windows' mean states) says None for it rather than a number that measures the memory."""
    from rehabgp.experiments.metrics import window_bias

    prof = VoluntaryEffort.from_profile(np.linspace(0, 1, 11), np.zeros(11), np.zeros(11))
    assert not PatientDynamics(passive=PassiveMoment()).has_memory
    assert not PatientDynamics(spasticity=StretchReflex(delay=0.0)).has_memory
    assert PatientDynamics(spasticity=StretchReflex(delay=0.04)).has_memory
    assert not PatientDynamics(voluntary=prof).has_memory  # a profile of t alone has no memory
    assert not make_scenario("friction", P).has_memory
    memoryless = PatientDynamics(passive=PassiveMoment())
    sampler = rg.IntegrateAndDump(10.0)
    res = rg.simulate(1.0, dt=1e-4, control_dt=1e-3, dynamics=memoryless,
                      estimator=rg.FiniteTimeEstimator(nu=200.0), sampler=sampler)
    bias = window_bias(res, sampler, memoryless, discard_before=0.2)
    assert len(bias) == 2 and np.all(np.isfinite(bias))
    assert window_bias(res, sampler, PatientDynamics(spasticity=StretchReflex(delay=0.04)),
                       discard_before=0.2) is None


def test_voluntary_activation_formula_and_interpolation():
    t = np.linspace(0.0, 2.0, 21)
    af, ae = 0.5 * (1 + np.sin(3 * t)) / 1.0, np.linspace(0, 1, 21)
    vol = VoluntaryEffort.from_activations(t, af / af.max(), ae, gains=(15.0, 25.0))
    dyn = PatientDynamics(voluntary=vol)
    for tt in (0.0, 0.33, 1.07, 1.99, 5.0):
        fa = np.interp(tt, t, af / af.max())
        ea = np.interp(tt, t, ae)
        got = dyn.torque(tt, [0.0, -0.5], [0.0, 0.0])
        np.testing.assert_allclose(got, [0.0, 25.0 * ea - 15.0 * fa], atol=1e-12)


def test_voluntary_multisine_profile():
    ms = rg.MultiSine(amplitude=[2.0, 5.0], omega=[1.0, 2.0])
    dyn = PatientDynamics(voluntary=VoluntaryEffort.from_multisine(ms, 5.0, rate=2000.0))
    for tt in (0.1, 2.5, 4.9):
        np.testing.assert_allclose(dyn.torque(tt, [0, 0], [0, 0]), ms(tt)[0], atol=1e-4)


def xia_reference(target, F, R, LD, LR, dt, n):
    """The three-compartment model written out (Xia & Frey Law 2008), explicit Euler."""
    ma, mf, mr = 0.0, 0.0, 1.0
    out = []
    for k in range(n):
        tl = target[k]
        if ma < tl:
            c = LD * (tl - ma) if mr > tl - ma else LD * mr
        else:
            c = LR * (tl - ma)
        ma, mf, mr = ma + dt * (c - F * ma), mf + dt * (F * ma - R * mf), mr + dt * (-c + R * mf)
        out.append((ma, mf, mr))
    return np.array(out)


def _fatigue_run(F, R, T, hold, dt=1e-3):
    t = np.arange(0, T + dt / 2, dt)
    target = np.where(t < hold, 0.6, 0.0)
    vol = VoluntaryEffort.from_activations(t, np.zeros_like(t), target, gains=(0.0, 40.0))
    dyn = PatientDynamics(voluntary=vol, fatigue=Fatigue(F=F, R=R))
    from rehabgp.core.components import LoopContext
    from rehabgp.dynamics import patient_kernels as PK

    ctx = LoopContext(P, P, dt, dt, 0.0, np.zeros(4))
    p, s = dyn.params(ctx), dyn.initial_state(ctx)
    comp, tau = [], []
    x = np.array([0.0, -0.8, 0.0, 0.0])
    for tk in t:
        tau.append(PK.patient_torque(tk, x, p, s)[1])
        PK.patient_update(tk, x, p, s, dt)
        comp.append(s[3:6].copy())
    return t, target, np.array(comp), np.array(tau)


def test_fatigue_matches_xia_frey_law():
    t, target, comp, _ = _fatigue_run(0.05, 0.02, 30.0, 20.0)
    want = xia_reference(target, 0.05, 0.02, 10.0, 10.0, 1e-3, t.size)
    np.testing.assert_allclose(comp, want, atol=1e-12)
    np.testing.assert_allclose(comp.sum(axis=1), 1.0, atol=1e-9)  # fractions conserved


def test_fatigue_capacity_decays_under_effort_and_recovers_at_rest():
    t, _, comp, tau = _fatigue_run(0.05, 0.02, 200.0, 100.0)
    capacity = 1.0 - comp[:, 1]  # MA + MR: the unfatigued fraction
    work, rest = t < 100.0, t >= 100.0
    assert np.all(np.diff(capacity[work][500:]) <= 1e-12)
    assert capacity[t.searchsorted(99.0)] < 0.6  # sustained 60 % effort cannot be held
    # the delivered torque follows the 60 % target at first, then falls with the capacity
    assert tau[t.searchsorted(1.0)] == pytest.approx(0.6 * 40.0, rel=0.02)
    assert tau[t.searchsorted(99.0)] < 0.8 * tau[t.searchsorted(1.0)]
    assert np.all(np.diff(capacity[rest][10:]) > 0)  # recovery at rest
    assert capacity[-1] > capacity[t.searchsorted(100.0)] + 0.1


def test_friction_term_matches_friction_scenario():
    fr = make_scenario("friction", P, viscous=(0.6, 0.2), coulomb=(0.3, 0.1), smoothing=0.02)
    dyn = PatientDynamics(friction=JointFriction((0.6, 0.2), (0.3, 0.1), 0.02))
    for q, qd in (([0.1, -0.4], [0.5, -1.0]), ([-0.3, -1.2], [-2.0, 0.01])):
        np.testing.assert_allclose(dyn(0.0, q, qd), fr(0.0, q, qd), rtol=1e-12)


def test_terms_sum_and_true_plant_inertia():
    terms = dict(passive=PassiveMoment(), spasticity=StretchReflex(delay=0.0),
                 friction=JointFriction())
    both = PatientDynamics(**terms)
    q, qd = [0.1, -0.9], [0.3, -2.0]
    parts = sum(PatientDynamics(**{k: v}).torque(0.0, q, qd) for k, v in terms.items())
    np.testing.assert_allclose(both.torque(0.0, q, qd), parts, rtol=1e-12)
    heavy = P.scaled(1.3)
    np.testing.assert_allclose(both.with_params(heavy)(0.0, q, qd),
                               np.linalg.solve(mass(heavy, q[1]), parts), rtol=1e-10)


def test_patient_in_the_compiled_loop_uses_the_true_plant():
    dyn = patient(P)
    heavy = P.scaled(1.2)
    res = rg.simulate(0.2, 1e-4, dynamics=dyn, true_params=heavy, q0=(0.0, -0.9),
                      controller=rg.FeedbackLinearization(
                          k1=100, k2=20, reference=rg.MultiSine(
                              amplitude=[0.05, 0.05], omega=1.0, offset=(0.0, -0.9))),
                      log_every=50)
    assert res.metadata["loop"] == "compiled"
    k = 3
    x = np.concatenate([res.q[k], res.qd[k]])
    tau = PatientDynamics(passive=PassiveMoment()).torque(res.t[k], x[:2], x[2:])
    # the knee only extends here, so the reflex is silent: h is the passive term on the
    # heavy plant
    assert np.max(-res.qd[:, 1]) < StretchReflex().threshold
    np.testing.assert_allclose(res.h[k], np.linalg.solve(mass(heavy, x[1]), tau), rtol=1e-9)


def test_patient_factory_options_and_errors():
    d = patient(P)
    assert d.passive is not None and d.spasticity is not None and d.voluntary is None
    d = patient(P, spasticity={"enabled": False}, friction={})
    assert d.spasticity is None and d.friction == JointFriction()
    with pytest.raises(ValueError, match=r"options\.spasticity\.gain must be >= 0"):
        patient(P, spasticity={"gain": -1.0})
    with pytest.raises(ValueError, match=r"options\.passive: unknown key\(s\) \['stifness'\]"):
        patient(P, passive={"stifness": 2.0})
    with pytest.raises(ValueError, match="unknown patient term"):
        patient(P, tremor={})
    with pytest.raises(ValueError, match="fatigue needs a voluntary term"):
        patient(P, fatigue={})
    with pytest.raises(ValueError, match="activations must lie in"):
        patient(P, voluntary={"t": [0, 1], "flexor": [0, 2], "extensor": [0, 0]})


def test_patient_from_config_names_the_option(tmp_path):
    cfg = validate_config({"dynamics": {"name": "patient",
                                        "options": {"spasticity": {"delay": -0.1}}}},
                          where="p.toml")
    with pytest.raises(ConfigError, match=r"p\.toml: .*spasticity\.delay must be >= 0"):
        check_experiment(cfg)
    cfg = validate_config({"dynamics": {"name": "patient",
                                        "options": {"passive": {"scale": 2.0}}}})
    setup = check_experiment(cfg)
    assert isinstance(setup.dynamics, PatientDynamics) and setup.dynamics.passive.scale == 2.0
