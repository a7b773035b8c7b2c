"""Integrate-and-dump sampling of the estimator output: exactness, discarding, accuracy."""

from __future__ import annotations

import numpy as np
import pytest

import rehabgp as rg
from rehabgp.core import layout as L
from rehabgp.estimators import integrate_and_dump, moving_average
from rehabgp.estimators.diagnostics import nominal_drift
from rehabgp.robot import kernels as K

FL = rg.FeedbackLinearization


def run(T, variant="paper", dynamics="eq35", control_dt=1e-3, rate=50.0, **kw):
    est = kw.pop("est", None) or rg.FiniteTimeEstimator(variant=variant)
    return rg.simulate(T, 1e-4, dynamics=dynamics, controller=FL(), estimator=est,
                       control_dt=control_dt, sampler=rg.IntegrateAndDump(rate), **kw)


def h_custom(t, q, qd):
    return np.array([0.3 * np.sin(t), 0.5 + 0.2 * q[0]])


# --- the compiled sampler is integrate-and-dump of the full-rate log ------------------------

@pytest.mark.parametrize("dynamics", ["eq36", h_custom], ids=["compiled", "python"])
def test_compiled_sampler_equals_integrate_and_dump_of_the_log(dynamics):
    res = run(1.0, dynamics=dynamics, sensor=rg.Sensor(noise_qd=1e-3, noise_q=1e-4),
              est=rg.FiniteTimeEstimator(xi0=[1.0, -1.0]))
    ticks = rg.IntegrateAndDump(50.0).window_ticks(1e-3)
    ref = integrate_and_dump(res.log[:, list(L.SAMPLE_SOURCE)], ticks)
    assert res.samples.shape == ref.shape == (50, L.SAMPLE_SIZE)
    mean = ~np.array(L.SAMPLE_FIRST)
    np.testing.assert_allclose(res.samples[:, mean], ref[:, mean], rtol=1e-12, atol=1e-12)
    # psi at each window's first tick
    np.testing.assert_allclose(res.samples[:, L.SAMPLE_AUX], res.psi[::ticks], rtol=1e-12,
                               atol=1e-12)


def test_corrected_target_is_the_finite_difference_of_the_measured_rate():
    """mean(h_hat) - (psi_end - psi_start) / T_w is, by h_hat - h = psi' of the discrete FTE,
    the window mean of (y_qd[k+1] - y_qd[k]) / dt_c - p(y_k) - M(y_k)^-1 tau_k: recomputed
    here from the log with the robot kernels, with sensor noise, to round-off."""
    res = run(1.0, sensor=rg.Sensor(noise_qd=1e-3, noise_q=1e-4),
              est=rg.FiniteTimeEstimator(nu=30.0, xi0=[1.0, -1.0]))
    sampler = rg.IntegrateAndDump(50.0, target="corrected")
    s = sampler.samples(res, discard_before=None)
    assert len(s) == 49  # the last window has no next tick in the log
    mv = res.nominal_params.packed()
    minv_tau = np.array([K.solve_mass(mv, q2, t1, t2) for q2, (t1, t2) in
                         zip(res.y[:, 1], res.tau, strict=True)])
    fd = np.diff(res.y[:, 2:], axis=0) / 1e-3 - (nominal_drift(res) + minv_tau)[:-1]
    ref = integrate_and_dump(fd, 20)
    np.testing.assert_allclose(s.Y, ref[:49], rtol=0, atol=1e-9 * np.abs(ref).max())
    # the chatter residue (psi_end - psi_start) / T_w is gone: far closer to the true h
    raw = rg.IntegrateAndDump(50.0).samples(res, discard_before=None)
    late = s.t > 0.3
    err = np.sqrt(np.mean((s.Y - s.H)[late] ** 2))
    assert err < 0.1 * np.sqrt(np.mean((raw.Y[:49] - raw.H[:49])[late] ** 2))


def test_corrected_target_needs_the_fte():
    from rehabgp.estimators import DisturbanceObserver

    res = run(0.2, est=DisturbanceObserver())
    with pytest.raises(ValueError, match="finite-time estimator"):
        rg.IntegrateAndDump(50.0, target="corrected").samples(res)
    with pytest.raises(ValueError, match="target"):
        rg.IntegrateAndDump(50.0, target="psi")


def test_discard_before():
    est = rg.FiniteTimeEstimator(xi0=[4.0, -3.0])
    res = run(2.0, est=est)
    sampler = rg.IntegrateAndDump(50.0)
    bound = est.convergence_time_bound([4.0, -3.0])
    everything = sampler.samples(res, discard_before=None)
    assert len(everything) == 100
    by_bound = sampler.samples(res)  # default "bound"
    assert np.array_equal(by_bound.t, sampler.samples(res, discard_before="bound").t)
    assert np.array_equal(by_bound.Y, sampler.samples(res, discard_before=bound).Y)
    starts = by_bound.t - 0.5 * (20 - 1) * 1e-3  # a window's time is its ticks' mean time
    assert starts[0] >= bound > starts[0] - 0.02
    # a window starting exactly at discard_before is kept, one a tick later is not
    assert sampler.samples(res, discard_before=0.4).t[0] == pytest.approx(0.4095)
    assert sampler.samples(res, discard_before=0.401).t[0] == pytest.approx(0.4295)
    s = sampler.samples(res, features=("t", "q1", "q2", "qd1", "qd2"))
    assert s.X.shape == (len(s), 5) and np.array_equal(s.X[:, 0], s.t)
    assert s.features == ("t", "q1", "q2", "qd1", "qd2")


def test_sampler_validation():
    res = run(0.2)
    sampler = rg.IntegrateAndDump(50.0)
    with pytest.raises(ValueError, match=r"unknown feature 'tau1'"):
        sampler.samples(res, features=("t", "tau1"))
    with pytest.raises(ValueError, match=r"discard_before must be a time in s, 'bound' or None"):
        sampler.samples(res, discard_before="start")
    with pytest.raises(ValueError, match=r"result was sampled at 50\.0 Hz, not at this "
                                         r"sampler's 100\.0 Hz"):
        rg.IntegrateAndDump(100.0).samples(res)
    with pytest.raises(ValueError, match=r"result has no samples"):
        sampler.samples(rg.simulate(0.1, 1e-3, estimator=rg.FiniteTimeEstimator()))
    with pytest.raises(ValueError, match=r"rate must be > 0"):
        rg.IntegrateAndDump(0.0)
    with pytest.raises(ValueError, match=r"whole number of ticks, got 6\.66667"):
        rg.IntegrateAndDump(150.0).window_ticks(1e-3)
    for f in (integrate_and_dump, moving_average):
        with pytest.raises(ValueError, match=r"window must be an integer >= 1, got 0"):
            f(np.zeros(5), 0)
        with pytest.raises(ValueError, match=r"signal must have 1 or 2 dimension"):
            f(np.zeros((2, 2, 2)), 1)


def test_moving_average_is_the_local_mean():
    x = np.random.default_rng(0).normal(size=(50, 2))
    m = moving_average(x, 7)
    assert m.shape == (44, 2)
    np.testing.assert_allclose(m, [x[j:j + 7].mean(axis=0) for j in range(44)], atol=1e-13)
    assert moving_average(x, 51).shape == (0, 2)
    np.testing.assert_array_equal(integrate_and_dump(x, 7),  # the same numpy expression
                                  x[:49].reshape(7, 7, 2).mean(1))


# --- accuracy: derived bounds ---------------------------------------------------------------
#
# Explicit Euler gives xi_{k+1} = xi_k + dt_c (hhat_k + p_k + m_k), m = M^-1 tau, while the
# plant gives qd_{k+1} = qd_k + int_tick (p + m + h). So over a window of N ticks, Ts = N dt_c,
#
#   Y - H = (psi_end - psi_start) / Ts + R,
#
# with psi_end the error at the first tick of the next window, and R the left-Riemann errors
# of the tick sums of g = h + p + M^-1(q) tau_k (torque held over the tick):
# |int_tick g - dt_c g_k| <= dt_c |g(t_(k+1)) - g_k| (up to O(dt_c^3)) for g monotone in the
# tick, smooth or jumping, so |R| <= dt_c TV / Ts with TV the sum over the window's ticks of
# |h_(k+1) - h_k| + |p_(k+1) - p_k + (M^-1(q_(k+1)) - M^-1(q_k)) tau_k|. After convergence
# |psi| <= B (the chatter band), hence |Y - H| <= 2 B / Ts + |R| for every window.

def window_remainder_bound(res, n=20):
    """dt_c TV / Ts per window of n ticks, from the full-rate log."""
    mv = rg.RobotParams.from_dict(res.metadata["params"]).packed()
    y, tau = res.y, res.tau
    dm = np.array([np.subtract(K.solve_mass(mv, y[k + 1, 1], *tau[k]),
                               K.solve_mass(mv, y[k, 1], *tau[k])) for k in range(len(res) - 1)])
    g = np.abs(np.diff(res.h, axis=0)) + np.abs(np.diff(nominal_drift(res), axis=0) + dm)
    k = (len(res) - 1) // n * n
    return g[:k].reshape(-1, n, 2).sum(axis=1) / n  # dt_c * TV / (n dt_c)


def post_convergence(res):
    est = rg.FiniteTimeEstimator.of_result(res)
    s = rg.IntegrateAndDump(50.0).samples(res)
    return est, s


def test_window_error_identity_is_exact_to_second_order():
    # the estimator integrates its continuous-time equations exactly up to the Riemann
    # remainder: (Y - H) - (psi_end - psi_start) / Ts stays within |R|, window by window
    est = rg.FiniteTimeEstimator(variant="compensated", xi0=[2.0, 1.0])
    for dynamics in ("eq35", "eq36"):
        res = run(5.0, est=est, dynamics=dynamics)
        r = window_remainder_bound(res)
        starts = np.arange(len(r)) * 20
        dpsi = (res.psi[starts + 20] - res.psi[starts]) / 0.02
        err = res.sample_h_hat[: len(r)] - res.sample_h[: len(r)]
        assert np.all(np.abs(err - dpsi) <= r * (1 + 1e-6) + 1e-9)
        assert np.abs(err - dpsi).max() < 0.05 * np.abs(err).max()


@pytest.mark.parametrize("variant", ["paper", "compensated"])
@pytest.mark.parametrize("dynamics", ["eq35", "eq36"])
def test_averaged_samples_track_h_within_the_derived_bound(variant, dynamics):
    res = run(20.0, variant, dynamics)
    est, s = post_convergence(res)
    band = est.run_chatter_band(res)
    r = window_remainder_bound(res)
    kept = np.searchsorted(res.samples[:, 0], s.t)  # the kept windows' rows
    kept = kept[kept < len(r)]
    bound = 2 * band / 0.02 + r[kept]
    err = res.samples[kept, 5:7] - res.samples[kept, 7:9]
    assert np.all(np.abs(err) <= bound)
    rms = np.sqrt(np.mean((s.Y - s.H) ** 2))
    assert rms <= np.sqrt(np.mean(bound**2))
    # the error is a zero-mean chatter residue, not a bias: its mean over n windows is a
    # telescoping sum, (psi_last - psi_first) / (n Ts) + mean R
    assert np.abs(np.mean(s.Y - s.H, axis=0)).max() <= 2 * band / (len(s) * 0.02) + r.max()


def test_compensated_variant_chatters_less_than_the_paper():
    chatter, sample_rms = {}, {}
    for variant in ("paper", "compensated"):
        res = run(10.0, variant)
        after = res.t > 0.1
        chatter[variant] = np.sqrt(np.mean((res.h_hat - res.h)[after] ** 2))
        _, s = post_convergence(res)
        sample_rms[variant] = np.sqrt(np.mean((s.Y - s.H) ** 2))
    # raw chatter is about nu (compensated) against nu + |p| (paper), |p| ~ 30 rad/s^2 here
    assert chatter["compensated"] < 0.5 * chatter["paper"]
    assert chatter["compensated"] == pytest.approx(6.0, rel=0.1)
    assert sample_rms["compensated"] < sample_rms["paper"]


@pytest.mark.parametrize("variant", ["paper", "compensated"])
def test_halving_the_estimator_step_reduces_the_sample_error(variant):
    # Y - H = O(B / Ts) + O(dt_c) with B proportional to dt_c: halving dt_c should about halve
    # the error; require a clear fall (< 0.8) rather than the factor 0.5 exactly, because the
    # error samples the phase of the chatter cycle at the window edges
    rms = []
    for dtc in (1e-3, 5e-4):
        _, s = post_convergence(run(20.0, variant, control_dt=dtc))
        rms.append(np.sqrt(np.mean((s.Y - s.H) ** 2)))
    assert rms[1] < 0.8 * rms[0]
