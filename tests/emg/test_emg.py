"""EMG front end: envelope against a known activation, activation dynamics against its
closed form, calibration of the transformer, the CSV reader, and the sampled reference the
controller tracks."""

from __future__ import annotations

import math

import numpy as np
import pytest
from scipy.interpolate import CubicSpline

import rehabgp as rg
from rehabgp.emg import (
    EMGPipeline,
    EMGRecording,
    EMGTransformer,
    activation_dynamics,
    emg_reference,
    envelope,
    mvc_level,
    read_emg_csv,
    synthesize_emg,
    synthetic_trials,
)
from rehabgp.signals import SampledReference

FS = 2000.0


def _activation(T=10.0, fs=FS):
    t = np.arange(round(T * fs)) / fs
    return t, 0.1 + 0.4 * (1 - np.cos(2 * np.pi * 0.3 * t)) + 0.1 * np.sin(2 * np.pi * 1.1 * t)


def test_synthetic_emg_is_band_limited_seeded_and_scaled():
    _, a = _activation()
    x = synthesize_emg(a, FS, seed=3)
    np.testing.assert_array_equal(x, synthesize_emg(a, FS, seed=3))
    assert not np.array_equal(x, synthesize_emg(a, FS, seed=4))
    f = np.fft.rfftfreq(x.size, 1 / FS)
    power = np.abs(np.fft.rfft(x)) ** 2
    inside = power[(f > 20) & (f < 450)].sum() / power.sum()
    assert inside > 0.97
    # rectified mean = amplitude * a * sqrt(2 / pi) on average
    ratio = np.mean(np.abs(x)) / np.mean(a * math.sqrt(2 / math.pi))
    assert ratio == pytest.approx(1.0, abs=0.05)


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_envelope_correlates_with_the_activation(seed):
    _, a = _activation()
    x = synthesize_emg(a, FS, seed=seed)
    mvc = mvc_level(synthesize_emg(np.ones(20000), FS, seed=seed + 10), FS)
    env = envelope(x, FS, mvc=mvc)
    r = np.corrcoef(env, a)[0, 1]
    assert r >= 0.9
    assert np.median(env / a) == pytest.approx(1.0, abs=0.1)  # MVC scaling: 1 = full effort
    causal = envelope(x, FS, mvc=mvc, zero_phase=False)
    assert np.corrcoef(causal, a)[0, 1] >= 0.9


def test_activation_dynamics_closed_form():
    fs = 1000.0
    u = np.r_[np.zeros(100), np.ones(400), np.zeros(500)]
    a = activation_dynamics(u, fs, tau_act=0.015, tau_deact=0.05)
    k = np.arange(1, 401)
    np.testing.assert_allclose(a[100:500], 1 - np.exp(-k / (fs * 0.015)), atol=1e-12)
    k = np.arange(1, 501)
    np.testing.assert_allclose(a[500:], a[499] * np.exp(-k / (fs * 0.05)), atol=1e-12)
    # rise faster than fall: the time to half is shorter
    assert np.argmax(a[100:] >= 0.5) < np.argmax(a[500:] <= 0.5 * a[499])


def test_transformer_recovers_a_linear_map():
    rng = np.random.default_rng(0)
    n = 4000
    a = np.clip(0.5 + 0.3 * np.cumsum(rng.standard_normal((n, 2)), axis=0) / 30, 0, 1)
    tr = EMGTransformer(ridge=0.0, cutoff=50.0)
    feat = tr._features(a, 1000.0)
    knee = feat @ np.array([0.4, 0.9, -0.6])
    tr.fit(a, knee, 1000.0)
    np.testing.assert_allclose(tr.weights, [0.4, 0.9, -0.6], atol=1e-9)
    assert tr.fit_stats["r2"] == pytest.approx(1.0)
    with pytest.raises(ValueError, match="must be fitted"):
        EMGTransformer().predict(a, 1000.0)


def test_calibrated_reference_follows_the_intent():
    trial, calib, intended, act = synthetic_trials(20.0, FS, seed=0)
    ref = emg_reference(trial, calib, intended=intended)
    assert ref.calibration["r2"] > 0.98
    err = ref.tracking_of_intent(after=0.5)
    assert err["rms"] <= 0.05 and err["max"] <= 0.15  # rad: 2.9 and 8.6 degrees
    for j in range(2):
        assert np.corrcoef(ref.envelope[:, j], act[:, j])[0, 1] >= 0.9
    # the controller's reference: hip held, knee = -flexion
    y, yd, _ = ref.reference(ref.t[::200])
    np.testing.assert_allclose(y[:, 0], 0.0)
    np.testing.assert_allclose(y[:, 1], -ref.knee[::200], atol=2e-3)
    assert np.max(np.abs(yd[:, 1])) < 2.0


def test_csv_round_trip_and_errors(tmp_path):
    trial, calib, _, _ = synthetic_trials(2.0, FS, seed=1, calibration_T=2.0)
    path = tmp_path / "cal.csv"
    t = calib.t
    rows = np.column_stack([t, calib.emg, calib.knee])
    np.savetxt(path, rows, delimiter=",", header="t,flexor,extensor,knee", comments="")
    rec = read_emg_csv(path)
    assert rec.fs == pytest.approx(FS)
    np.testing.assert_allclose(rec.emg, calib.emg, rtol=1e-12)
    np.testing.assert_allclose(rec.knee, calib.knee, rtol=1e-12)
    bad = tmp_path / "bad.csv"
    np.savetxt(bad, rows[:, :3], delimiter=",", header="t,flexor,knee", comments="")
    with pytest.raises(ValueError, match=r"missing column\(s\) \['extensor'\]"):
        read_emg_csv(bad)
    slow = tmp_path / "slow.csv"
    np.savetxt(slow, np.column_stack([t[::4], calib.emg[::4]]), delimiter=",",
               header="t,flexor,extensor", comments="")
    with pytest.raises(ValueError, match="too low"):
        read_emg_csv(slow)
    with pytest.raises(ValueError, match="must record the knee"):
        emg_reference(trial, EMGRecording(FS, calib.emg))


def test_input_validation_names_the_argument():
    with pytest.raises(ValueError, match="activation must lie in"):
        synthesize_emg([0.0, 1.5], FS)
    with pytest.raises(ValueError, match="band must satisfy"):
        envelope(np.zeros(100), 500.0, band=(20, 450))
    with pytest.raises(ValueError, match="tau_act must be >"):
        activation_dynamics(np.zeros(10), FS, tau_act=0.0)
    with pytest.raises(ValueError, match="envelope_cutoff must be >"):
        EMGPipeline(envelope_cutoff=-1.0)


def test_sampled_reference_matches_its_spline_and_holds_outside():
    t = np.linspace(0.0, 4.0, 81)
    y = np.column_stack([0.2 * np.sin(t), -0.8 + 0.3 * np.cos(2 * t)])
    ref = SampledReference(t, y)
    sp = CubicSpline(t, y, axis=0)
    tt = np.linspace(0.01, 3.99, 37)
    v, vd, vdd = ref(tt)
    np.testing.assert_allclose(v, sp(tt), atol=1e-12)
    np.testing.assert_allclose(vd, sp(tt, 1), atol=1e-12)
    np.testing.assert_allclose(vdd, sp(tt, 2), atol=1e-10)
    v, vd, vdd = ref(np.array([-1.0, 9.0]))
    np.testing.assert_allclose(v, [y[0], y[-1]], atol=1e-12)
    assert np.all(vd == 0) and np.all(vdd == 0)
    # the compiled kernel evaluates the same pieces
    from rehabgp.control.feedback_linearization import sampled_reference

    grid, c = ref.coeffs()
    for ti in (*tt, -1.0, 9.0):
        got = sampled_reference(grid, c, ti)
        a, ad, add = ref(ti)
        np.testing.assert_allclose(got, [a[0], ad[0], add[0], a[1], ad[1], add[1]],
                                   atol=1e-10)
    with pytest.raises(ValueError, match="uniformly spaced"):
        SampledReference([0, 1, 3, 4], np.zeros((4, 2)))


def test_controller_tracks_a_sampled_reference():
    """With a perfect compensation the error obeys e'' + k2 e' + k1 e = 0 (SPEC section 6)."""
    t = np.linspace(0.0, 3.0, 301)
    y = np.column_stack([0.1 * np.sin(1.5 * t), -0.6 + 0.2 * np.sin(2 * t)])
    ref = SampledReference(t, y)
    ctrl = rg.FeedbackLinearization(k1=100, k2=20, reference=ref, compensation="oracle")
    res = rg.simulate(3.0, 1e-4, dynamics="eq35", controller=ctrl, q0=y[0], log_every=10)
    qr = ref(res.t)[0]
    assert np.max(np.abs(res.q - qr)[res.t > 1.0]) < 1e-3
    assert ctrl.to_dict()["reference"]["type"] == "SampledReference"
