"""Issue 20: the guarded GP compensation (gp_confident, gp_online) cannot make the tracking
worse than no compensation. The stated property is checked over random GPs, envelopes, gains
and states on the compiled law, then in closed loop on random held-out dynamics."""

from __future__ import annotations

import copy

import numba
import numpy as np
import pytest
from scipy.linalg import solve_continuous_lyapunov

import rehabgp as rg
from rehabgp.control import ConfidentGPCompensation, OnlineGPCompensation
from rehabgp.control.compensation import _guarded_value
from rehabgp.signals import design_excitation

STATE = ("q1", "q2", "qd1", "qd2")


def _random_gp(seed: int):
    """A GP on a random box of (q, qd) fitted to a random smooth h with an offset."""
    rng = np.random.default_rng(seed)
    half = rng.uniform([0.1, 0.1, 0.5, 0.5], [0.6, 0.8, 3.0, 3.0])
    centre = rng.uniform(-0.3, 0.3, size=4) * [1, 1, 0, 0]
    X = centre + half * rng.uniform(-1, 1, size=(rng.integers(30, 80), 4))
    a = rng.normal(size=(2, 5)) * [10.0, 20.0, 5.0, 2.0, 1.0]
    Y = np.column_stack([a[j, 0] + a[j, 1] * np.sin(X[:, j]) + a[j, 2] * X[:, 2 + j]
                         + a[j, 3] * np.tanh(X[:, 3 - j]) + a[j, 4] * X[:, 0] * X[:, 1]
                         for j in range(2)])
    Y += 0.01 * rng.normal(size=Y.shape)
    gp = rg.UniversalKriging(trend="linear", n_restarts=0, random_state=seed).fit(X, Y)
    return gp, centre, half, rng


def _guard(gp, rng):
    gains = (float(rng.uniform(10, 500)), float(rng.uniform(5, 60)))
    return ConfidentGPCompensation(gp, STATE, beta=float(rng.uniform(0.5, 3.0)),
                                   slope_margin=float(rng.uniform(0.1, 0.9)), gains=gains,
                                   std_every=1)


def _states(rng, centre, half, n=400, spread=4.0):
    """States inside the box and up to ``spread - 1`` half-widths outside it."""
    return centre + half * rng.uniform(-spread, spread, size=(n, 4))


@pytest.mark.parametrize("seed", range(6))
def test_disturbance_never_larger_where_the_assumptions_hold(seed):
    """(A1) |h - m| <= beta s on the box and (A2) h moves outside the box by at most the fade
    slopes: then |h - c| <= |h| at every state, and <= 2 (beta s + dist) where the cap does
    not bind (the guard's law on
    the compiled functions, adversarial h: every h the assumptions allow, drawn at random
    including the extremes of the interval)."""
    gp, centre, half, rng = _random_gp(seed)
    comp = _guard(gp, rng)
    X = _states(rng, centre, half)
    ev = comp.evaluate(X)
    m, s, dist, c = ev["mean"], ev["std"], ev["dist"], ev["c"]
    theta = rng.choice([-1.0, 1.0, 0.0, 0.5], size=(X.shape[0], 2, 2)) * rng.uniform(
        0, 1, size=(X.shape[0], 2, 2)) ** 0.2
    h = m + theta[:, 0] * comp.beta * s + theta[:, 1] * dist
    # round-off of |m| - beta s - dist against h built from the same numbers: a few ulps
    tol = 1e-12 * (1.0 + np.abs(m) + comp.beta * s + dist)
    assert np.all(np.abs(h - c) <= np.abs(h) + tol)
    free = np.abs(c) < comp.c_max  # where the magnitude cap does not bind
    assert np.all((np.abs(h - c) <= 2 * (comp.beta * s + dist) + tol)[free])
    # c lies between 0 and m, within the cap; and the guard acts: some states compensated,
    # those far outside not at all
    assert np.all(c * m >= 0) and np.all(np.abs(c) <= np.abs(m)) and np.all(
        np.abs(c) <= comp.c_max)
    assert np.any(np.abs(c) > 0.5 * np.abs(m)) and np.all(c[dist >= np.abs(m)] == 0.0)


@pytest.mark.parametrize("seed", range(6))
def test_lyapunov_function_decreases_outside_the_uncompensated_ball(seed):
    """The error system of a joint, z = (e, e'), z' = A z + B (h - c). With A^T P + P A = -I,
    V = z^T P z decreases wherever |z| > 2 |P B| |h - c|, and the guard makes that radius at
    most the uncompensated one's, 2 |P B| |h|: checked at random errors around the radius, on
    states and h as in the test above."""
    gp, centre, half, rng = _random_gp(seed)
    comp = _guard(gp, rng)
    k1, k2 = comp.gains
    A, B = np.array([[0.0, 1.0], [-k1, -k2]]), np.array([0.0, 1.0])
    P = solve_continuous_lyapunov(A.T, -np.eye(2))
    PB = np.linalg.norm(P @ B)
    ev = comp.evaluate(_states(rng, centre, half))
    h = ev["mean"] + rng.uniform(-1, 1, size=ev["mean"].shape) * (comp.beta * ev["std"]
                                                                   + ev["dist"])
    d = h - ev["c"]
    r_none, r_comp = 2 * PB * np.abs(h), 2 * PB * np.abs(d)
    assert np.all(r_comp <= r_none * (1 + 1e-12) + 1e-15)
    for j in range(2):
        angle = rng.uniform(0, 2 * np.pi, size=d.shape[0])
        radius = r_none[:, j] * rng.uniform(1.0 + 1e-6, 3.0, size=d.shape[0])
        z = radius[:, None] * np.column_stack([np.cos(angle), np.sin(angle)])
        vdot = -np.sum(z * z, axis=1) + 2 * (z @ P @ B) * d[:, j]
        assert np.all(vdot[radius > 0] < 0)


@pytest.mark.parametrize("seed", range(4))
def test_slope_outside_the_box_within_the_margin_of_the_gains(seed):
    """Finite differences of the compiled kernel (the simulation's own, std every tick):
    moving outward from the box along any input changes c by at most slope_margin times the
    loop's gain of that input (k1 for q, k2 for qd) per unit, and the kernel equals
    ``evaluate``."""
    gp, centre, half, rng = _random_gp(seed)
    comp = _guard(gp, rng)
    p = comp.params()
    k1, k2 = comp.gains

    def kernel(x):
        s, out = comp.initial_state(), np.zeros(4)
        _guarded_value(0.0, x, np.zeros(2), np.zeros(2), p, s, out)
        return out[:2]

    X = _states(rng, centre, half, 150, spread=1.3)
    np.testing.assert_allclose(np.array([kernel(x) for x in X]), comp.evaluate(X)["c"],
                               rtol=1e-12, atol=1e-12)
    step = 1e-4
    limit = comp.slope_margin * np.array([k1, k1, k2, k2])
    n_moving = 0
    for x in X:
        for k in range(4):
            side = np.sign(x[k] - np.clip(x[k], comp.lo[k], comp.hi[k]))
            if side == 0:
                continue
            x2 = x.copy()
            x2[k] += side * step
            slope = np.abs(kernel(x2) - kernel(x)) / step
            assert np.all(slope <= limit[k] * (1 + 1e-6) + 1e-6), (x, k, slope, limit[k])
            n_moving += np.any(slope > 0)
    assert n_moving > 10  # the fade is active on part of the states, not trivially zero


def test_guard_validates_and_checks_the_loop_gains():
    gp, *_ = _random_gp(1)
    with pytest.raises(ValueError, match="slope_margin must be < 1"):
        ConfidentGPCompensation(gp, STATE, slope_margin=1.0)
    with pytest.raises(ValueError, match="beta must be >= 0"):
        ConfidentGPCompensation(gp, STATE, beta=-1.0)
    with pytest.raises(ValueError, match="gains must be"):
        ConfidentGPCompensation(gp, STATE, gains=(30.0, 0.0))
    with pytest.raises(ValueError, match="envelope must have lo <= hi"):
        ConfidentGPCompensation(gp, STATE, envelope=(np.ones(4), np.zeros(4)))
    with pytest.warns(DeprecationWarning, match="confidence"):
        ConfidentGPCompensation(gp, STATE, confidence=(0.5, 1.0))
    comp = ConfidentGPCompensation(gp, STATE, gains=(30.0, 10.0))
    with pytest.raises(ValueError, match="built for gains"):
        rg.FeedbackLinearization(400.0, 40.0, compensation=comp)
    # by name the controller passes its own gains
    fl = rg.FeedbackLinearization(400.0, 40.0, compensation="gp_online", gp=gp,
                                  gp_features=STATE)
    assert fl.compensation.gains == (400.0, 40.0)
    # outside the box half the margin goes to the extension, half (at most) to the fade
    np.testing.assert_array_equal(fl.compensation.ext, np.tile([100.0, 100.0, 10.0, 10.0],
                                                               (2, 1)))
    assert np.all(fl.compensation.slope <= fl.compensation.ext)
    assert np.all(fl.compensation.slope >= 0.1 * fl.compensation.ext)
    with pytest.warns(DeprecationWarning, match="confidence_weight"):
        from rehabgp.control.compensation import confidence_weight  # noqa: F401


def test_online_guard_box_grows_with_its_data():
    """gp_online's guard is the box of its current model's data: learning an exercise's
    samples outside the identified box extends where it compensates."""
    gp, centre, half, _ = _random_gp(2)
    comp = OnlineGPCompensation(gp, STATE)
    far = centre + 1.5 * half
    model = copy.deepcopy(gp)
    model.update(far[None, :], model.predict(far[None, :]).reshape(1, 2))
    grown = comp.with_gp(model)
    assert np.all(grown.hi >= comp.hi) and np.any(grown.hi > comp.hi)
    assert np.all(grown.evaluate(far[None, :])["dist"] == 0.0)
    assert np.all(comp.evaluate(far[None, :])["dist"] > 0.0)


# --- closed loop on random held-out dynamics -------------------------------------------
@numba.njit
def random_h(t, q, qd, p):
    """A family of held-out dynamics: per joint an offset (a passive moment's), a stiffness,
    viscous damping, a velocity-threshold (spastic-like) resistance and a coupling."""
    out = np.empty(2)
    for j in range(2):
        b = 7 * j
        v = qd[j]
        over = v - p[b + 5] if v > p[b + 5] else (v + p[b + 5] if v < -p[b + 5] else 0.0)
        out[j] = (p[b] + p[b + 1] * np.sin(q[j] + 0.3) + p[b + 2] * v + p[b + 3] * over
                  + p[b + 4] * q[0] * q[1] + p[b + 6] * np.cos(q[1 - j]))
    return out


def _random_dynamics(seed: int):
    rng = np.random.default_rng(100 + seed)
    p = []
    for _ in range(2):
        p += [rng.uniform(-20, 20), rng.uniform(-25, 10), rng.uniform(-4, 0),
              rng.uniform(-10, 0), rng.uniform(-5, 5), rng.uniform(0.2, 0.8),
              rng.uniform(-5, 5)]
    return rg.dynamics.UserDynamics(random_h, params=p, name=f"random_h_{seed}"), rng


@pytest.mark.parametrize("seed", range(3))
def test_closed_loop_guarded_never_worse_than_none(seed):
    """Random held-out h (large offsets, stiffness steeper than k1 / 2, velocity-threshold
    resistance); a GP fitted on h at the states an uncompensated tracking of a designed
    excitation visited; exercises inside, larger than and faster than the envelope. The
    guarded compensation's RMS tracking error after 2 s is at most that of none on every
    exercise and joint. The runs are deterministic (no sensor noise), so the tolerance covers
    only what the guarantee does not: it bounds the disturbance pointwise, while the RMS is
    over two different trajectories; where the guard backs off to c ~ 0 the two runs nearly
    coincide and their RMS may differ by round-off-level chaos of a few parts in 1e3."""
    h, rng = _random_dynamics(seed)
    q_max = rng.uniform(0.2, 0.4, size=2)
    qd_max = q_max * rng.uniform(3.0, 5.0, size=2)
    exc = design_excitation(q_max, qd_max, omega_band=(1.0, 8.0), period=20.0, seed=seed)
    sim = {"dt": 1e-4, "control_dt": 1e-3, "dynamics": h}
    # two identification passes as the pipeline's: uncompensated (offset from the excitation
    # by about h / k1), then guarded by the first pass's GP; h sampled every 0.1 s
    X, Y, comp = np.empty((0, 4)), np.empty((0, 2)), "none"
    for _ in range(2):
        run = rg.simulate(20.0, controller=rg.FeedbackLinearization(reference=exc,
                                                                    compensation=comp), **sim)
        X = np.vstack([X, run.y[::100]])
        Y = np.vstack([Y, run.h[::100] + 0.01 * rng.normal(size=(run.h[::100].shape))])
        gp = rg.UniversalKriging(trend="linear", n_restarts=1, random_state=seed).fit(X, Y)
        comp = ConfidentGPCompensation(gp, STATE)
    exercises = {"inside": rg.MultiSine(0.6 * q_max, [2.5, 3.0]),
                 "larger": rg.MultiSine(1.8 * q_max, [2.0, 2.0]),
                 "faster": rg.MultiSine(q_max, 3.0 * qd_max / q_max)}
    for name, ref in exercises.items():
        rms = {}
        for label, c in (("none", "none"), ("guarded", comp)):
            r = rg.simulate(8.0, controller=rg.FeedbackLinearization(reference=ref,
                                                                     compensation=c), **sim)
            late = r.t >= 2.0
            rms[label] = np.sqrt(np.mean((r.q[late] - ref(r.t[late])[0]) ** 2, axis=0))
        print(seed, name, (rms["guarded"] / rms["none"]).round(3))
        assert np.all(rms["guarded"] <= 1.005 * rms["none"]), (name, rms)
        if name == "inside":
            assert np.all(rms["guarded"] <= 0.15 * rms["none"]), (name, rms)
