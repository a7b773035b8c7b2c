"""Comparison estimators (SPEC section 8): each checked against its own theory's error dynamics
on a known h, and the linear ESO and the Kalman filter against an independent discrete
state-space simulation with scipy."""

from __future__ import annotations

import math
import warnings

import numpy as np
import pytest
import scipy.linalg
import scipy.signal
from numba import njit

import rehabgp as rg
from rehabgp.dynamics import UserDynamics
from rehabgp.estimators import (
    ESTIMATOR_TYPES,
    DiscreteStabilityWarning,
    DisturbanceObserver,
    ExtendedStateObserver,
    KalmanFilter,
    MomentumObserver,
    SuperTwistingGainWarning,
    SuperTwistingObserver,
)
from rehabgp.estimators._common import settling_time
from rehabgp.robot import KneeRobot
from rehabgp.sim.result import estimator_from_dict

DTC = 1e-3
H_CONST = np.array([0.5, -1.0])


@njit
def const_h(t, q, qd):
    return np.array([0.5, -1.0])


@njit
def ramp_h(t, q, qd):
    return np.array([0.2 + 0.5 * t, -0.3 * t])


def run(est, dynamics, T=2.0, sensor=None, **kw):
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)
        return rg.simulate(T, 1e-4, dynamics=dynamics, controller=rg.FeedbackLinearization(),
                           estimator=est, control_dt=DTC, sensor=sensor, seed=3, **kw)


def nominal_f(res):
    """f = M^-1 (tau - C qd - Q) at the measured state, from the numpy robot model."""
    robot = KneeRobot(res.nominal_params)
    return np.array([robot.forward_dynamics(y[:2], y[2:], tau)
                     for y, tau in zip(res.y, res.tau)])


# --- interface --------------------------------------------------------------------------

@pytest.mark.parametrize("cls, kwargs, exc, match", [
    (SuperTwistingObserver, dict(alpha=0.0), ValueError, r"alpha must be > 0"),
    (SuperTwistingObserver, dict(lam="1"), TypeError, r"lam must be a real number"),
    (DisturbanceObserver, dict(gain=-1.0), ValueError, r"gain must be > 0"),
    (ExtendedStateObserver, dict(bandwidth=math.inf), ValueError, r"bandwidth must be finite"),
    (ExtendedStateObserver, dict(measurement="force"), ValueError,
     r"measurement must be one of 'position', 'rate'"),
    (MomentumObserver, dict(gain=0), ValueError, r"gain must be > 0"),
    (KalmanFilter, dict(q_h=0.0), ValueError, r"q_h must be > 0"),
    (KalmanFilter, dict(sigma_qd=[1e-3, 0.0]), ValueError, r"sigma_qd must be a number > 0"),
    (KalmanFilter, dict(p0_h=-1.0), ValueError, r"p0_h must be > 0"),
])
def test_constructors_validate_and_name_the_argument(cls, kwargs, exc, match):
    with pytest.raises(exc, match=match):
        cls(**kwargs)


@pytest.mark.parametrize("kind", sorted(ESTIMATOR_TYPES))
def test_to_dict_round_trip(kind):
    est = ESTIMATOR_TYPES[kind]()
    again = estimator_from_dict(est.to_dict())
    assert type(again) is type(est) and again.to_dict() == est.to_dict()


def test_settling_time_of_a_first_order_lag():
    a = 0.05
    k = math.ceil(math.log(0.02) / math.log(1 - a))  # first k with (1 - a)^k <= 0.02
    assert settling_time([[1 - a]], 1e-3) == pytest.approx(k * 1e-3)
    assert settling_time([[1.2]], 1e-3) == math.inf


# --- NDOB: h_hat' = L (h - h_hat) ---------------------------------------------------------

def test_ndob_is_a_first_order_lag_on_a_constant_h():
    est = DisturbanceObserver(gain=20.0)
    res = run(est, UserDynamics(const_h))
    t = res.t - res.t[0]
    expected = H_CONST * (1.0 - np.exp(-20.0 * t))[:, None]
    # explicit Euler at L dt = 0.02: (1 - L dt)^k against exp(-L t), plus the tick's variation
    # of f; both below 1 % of h
    assert np.max(np.abs(res.h_hat - expected)) < 0.01 * np.max(np.abs(H_CONST))
    assert est.convergence_bound(res) == pytest.approx(math.log(50) / 20.0, rel=0.03)


def test_ndob_lags_a_ramp_by_slope_over_gain():
    est = DisturbanceObserver(gain=25.0)
    res = run(est, UserDynamics(ramp_h))
    late = res.t > 1.0
    lag = (res.h - res.h_hat)[late].mean(axis=0)
    np.testing.assert_allclose(lag, np.array([0.5, -0.3]) / 25.0, rtol=0.05, atol=1e-4)


def test_ndob_discrete_stability_check():
    with pytest.warns(DiscreteStabilityWarning, match=r"gain x control_dt = 1.5"):
        d = DisturbanceObserver(gain=1500.0).diagnose(run(DisturbanceObserver(1500.0),
                                                          UserDynamics(const_h), T=0.2))
    assert d["alternates"] and d["stable"] and not d["satisfied"]
    with pytest.raises(ValueError, match=r"diverge \(spectral radius 1.5 >= 1\)"):
        DisturbanceObserver(gain=2500.0).check_discretisation(1e-3)
    DisturbanceObserver().check_discretisation(1e-3)


# --- ESO: error poles at -w; scipy state-space cross-check --------------------------------

@pytest.mark.parametrize("measurement, order", [("position", 3), ("rate", 2)])
def test_eso_error_poles_are_at_minus_w(measurement, order):
    est = ExtendedStateObserver(bandwidth=40.0, measurement=measurement)
    np.testing.assert_allclose(np.poly(est.error_matrix()), np.poly([-40.0] * order),
                               rtol=1e-12)
    res = run(est, UserDynamics(const_h), T=1.0)
    # the error (.., h - z2) from e0 = (0, .., h) follows expm(A t) e0
    A = est.error_matrix()
    t = res.t - res.t[0]
    e0 = np.zeros(order)
    e0[-1] = 1.0
    decay = np.array([(scipy.linalg.expm(A * tk) @ e0)[-1] for tk in t])
    expected = H_CONST * (1.0 - decay)[:, None]
    assert np.max(np.abs(res.h_hat - expected)) < 0.02 * np.max(np.abs(H_CONST))


def test_eso_matches_a_scipy_discrete_state_space_simulation():
    est = ExtendedStateObserver(bandwidth=60.0)
    res = run(est, "eq35", T=1.0, sensor=rg.Sensor(noise_q=1e-6, noise_qd=1e-3))
    b1, b2, b3 = est.gains
    A = np.array([[-b1, 1, 0], [-b2, 0, 1], [-b3, 0, 0]])
    B = np.array([[b1, 0], [b2, 1], [b3, 0]])
    Ad, Bd, Cd, Dd, _ = scipy.signal.cont2discrete((A, B, np.array([[0, 0, 1.0]]),
                                                     np.zeros((1, 2))), DTC, method="euler")
    f = nominal_f(res)
    for j in range(2):
        u = np.column_stack([res.y[:, j], f[:, j]])
        x0 = [res.q[0, j], res.qd[0, j], 0.0]  # the observer starts at the true x0
        _, yout, _ = scipy.signal.dlsim((Ad, Bd, Cd, Dd, DTC), u, x0=x0)
        np.testing.assert_allclose(res.h_hat[:, j], yout[:, 0], atol=1e-8 * np.max(
            np.abs(yout)) + 1e-9)


# --- GMO: r' = K_O (tau_ext - r) ----------------------------------------------------------

def test_momentum_observer_residual_is_a_first_order_lag_on_m_h():
    K_O = 30.0
    res = run(MomentumObserver(gain=K_O), "eq35", T=2.0)
    robot = KneeRobot(res.nominal_params)
    tau_ext = np.array([robot.mass_matrix(q) @ h for q, h in zip(res.q, res.h)])
    r_ref = np.zeros_like(tau_ext)
    for k in range(len(res) - 1):  # discrete r' = K_O (tau_ext - r) at the control period
        r_ref[k + 1] = r_ref[k] + DTC * K_O * (tau_ext[k] - r_ref[k])
    assert np.max(np.abs(res.aux - r_ref)) < 0.01 * np.max(np.abs(tau_ext))
    # h_hat = M^-1 r
    M = np.array([robot.mass_matrix(y[:2]) for y in res.y])
    np.testing.assert_allclose(np.einsum("kij,kj->ki", M, res.h_hat), res.aux, atol=1e-9)


# --- Kalman filter ---------------------------------------------------------------------

def _riccati_by_iteration(q_h, r, dt):
    F = np.array([[1.0, dt], [0.0, 1.0]])
    H = np.array([[1.0, 0.0]])
    Q = np.diag([0.0, q_h * dt])
    P = np.eye(2)
    for _ in range(200000):
        S = H @ P @ H.T + r
        P_new = F @ (P - P @ H.T @ H @ P / S) @ F.T + Q
        if np.allclose(P_new, P, rtol=1e-13, atol=0):
            break
        P = P_new
    return P, (P @ H.T / (H @ P @ H.T + r)).ravel()


def test_kalman_steady_state_matches_the_riccati_recursion():
    kf = KalmanFilter(q_h=10.0, sigma_qd=1e-2)
    P, gain = kf.steady_state(DTC)
    P_it, gain_it = _riccati_by_iteration(10.0, 1e-4, DTC)
    np.testing.assert_allclose(P, P_it, rtol=1e-6)
    np.testing.assert_allclose(gain, gain_it, rtol=1e-6)
    assert kf.observable(DTC) and kf.spectral_radius(DTC) < 1


def test_kalman_filter_matches_a_scipy_discrete_state_space_simulation():
    sigma = 5e-3
    kf = KalmanFilter(q_h=20.0, sigma_qd=sigma)
    res = run(kf, "eq35", T=1.0, sensor=rg.Sensor(noise_qd=sigma))
    _, (k1, k2) = _riccati_by_iteration(20.0, sigma**2, DTC)
    F = np.array([[1.0, DTC], [0.0, 1.0]])
    KH = np.array([[k1, 0.0], [k2, 0.0]])
    Kv = np.array([[k1], [k2]])
    # prior x_{k+1} = F (I - K H) x_k + F K y_k + [dt, 0] f_k; h_hat = [0 1] ((I - K H) x + K y)
    A = F @ (np.eye(2) - KH)
    B = np.hstack([F @ Kv, np.array([[DTC], [0.0]])])
    C = (np.eye(2) - KH)[1:2]
    D = np.array([[k2, 0.0]])
    f = nominal_f(res)
    for j in range(2):
        u = np.column_stack([res.y[:, 2 + j], f[:, j]])
        _, yout, _ = scipy.signal.dlsim((A, B, C, D, DTC), u, x0=[res.qd[0, j], 0.0])
        np.testing.assert_allclose(res.h_hat[:, j], yout[:, 0], rtol=1e-6,
                                   atol=1e-6 * np.max(np.abs(yout)))


def test_kalman_time_varying_gain_converges_to_the_steady_one():
    kf = KalmanFilter(q_h=10.0, sigma_qd=1e-2, p0_h=100.0)
    res = run(kf, UserDynamics(const_h), T=1.0, sensor=rg.Sensor(noise_qd=1e-2))
    P, gain = kf.steady_state(DTC)
    post_hh = P[1, 1] - gain[1] * P[0, 1]  # posterior variance of h at steady state
    np.testing.assert_allclose(res.aux[-1], math.sqrt(post_hh), rtol=1e-6)
    assert res.aux[0, 0] > 10 * res.aux[-1, 0]  # started from the large p0_h


# --- super-twisting --------------------------------------------------------------------

def test_super_twisting_converges_within_its_bound_on_a_constant_h():
    est = SuperTwistingObserver.from_lipschitz(10.0)
    res = run(est, UserDynamics(const_h), T=1.0)
    bound = est.convergence_bound(res)
    after = (res.t - res.t[0]) >= bound
    # after the bound z stays within the discrete band of a few alpha dt
    assert np.max(np.abs(res.h_hat - H_CONST)[after]) < 3 * est.alpha * DTC
    assert 0 < bound < est.lyapunov_time_bound(0.0, 1.0)
    # before it the error is still large somewhere (the bound is not vacuous)
    assert np.max(np.abs(res.h_hat - H_CONST)[~after]) > 0.1


def test_super_twisting_time_is_homogeneous():
    est = SuperTwistingObserver()
    t1 = est.convergence_time(0.01, 0.7)
    assert est.convergence_time(4 * 0.01, 2 * 0.7) == pytest.approx(2 * t1, rel=1e-3)
    assert t1 <= est.lyapunov_time_bound(0.01, 0.7)


def test_super_twisting_warns_when_alpha_does_not_exceed_the_rate_of_h():
    est = SuperTwistingObserver(alpha=0.2, lam=1.0)   # |h'| = 0.5 on joint 1
    res = run(est, UserDynamics(ramp_h), T=2.0)
    with pytest.warns(SuperTwistingGainWarning, match=r"alpha = 0.2"):
        d = est.diagnose(res)
    assert d["lipschitz"] == pytest.approx(0.5, rel=0.1) and not d["satisfied"]
    with warnings.catch_warnings():
        warnings.simplefilter("error", SuperTwistingGainWarning)
        ok = SuperTwistingObserver().diagnose(run(SuperTwistingObserver(), UserDynamics(ramp_h)))
    assert ok["satisfied"]
