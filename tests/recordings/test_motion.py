"""Exercises from a recorded motion (rehabgp.recordings.read_motion): loading, units, looping,
derivatives against finite differences and analytic ones, errors, and a short closed loop."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest

import rehabgp as rg
from rehabgp.experiments.config import ConfigError, load_config
from rehabgp.experiments.pipeline import build_setup
from rehabgp.recordings import RecordedMotion, read_motion

FS = 100.0
W1, W2 = 2 * math.pi * 0.5, 2 * math.pi * 0.8  # rad/s, well below the 6 Hz default cut-off
SHIPPED = Path(rg.__file__).parent / "experiments" / "configs" / "gait_cycle.csv"


def _motion(t):
    return np.column_stack([0.2 * np.sin(W1 * t), -0.5 + 0.3 * np.cos(W2 * t)])


def _write(path, header, rows):
    with open(path, "w") as fh:
        fh.write(",".join(header) + "\n")
        for r in rows:
            fh.write(",".join(v if isinstance(v, str) else repr(float(v)) for v in r) + "\n")
    return path


@pytest.fixture
def recording(tmp_path):
    """10 s of the motion at 100 Hz, angles in degrees, time in ms, an unused column."""
    t = np.arange(1000) / FS
    q = np.degrees(_motion(t))
    rows = [(1e3 * a, b, c, 7.0) for a, b, c in zip(t, q[:, 0], q[:, 1], strict=True)]
    return _write(tmp_path / "m.csv", ("time_ms", "hip", "knee", "other"), rows)


def test_units_time_column_and_sample_rate_agree(recording):
    a = read_motion(recording, ["hip", "knee"], unit="deg", time="time_ms", time_unit="ms")
    b = read_motion(recording, ["hip", "knee"], unit="deg", sample_rate=FS)
    assert isinstance(a, RecordedMotion) and a.t[0] == 0.0
    np.testing.assert_allclose(a.t, b.t, rtol=0, atol=1e-12)
    np.testing.assert_allclose(a.values, b.values, rtol=0, atol=1e-12)
    # degrees converted: the smoothed samples follow the motion in rad (the 2nd-order
    # Butterworth at 6 Hz passes 0.8 Hz with a gain of 1 - 3e-4 twice, i.e. < 2e-4 rad here)
    np.testing.assert_allclose(a.values[50:-50], _motion(a.t[50:-50]), rtol=0, atol=2e-4)
    assert a.to_dict()["file"] == "m.csv" and a.to_dict()["unit"] == "deg"


def test_scale_offset_and_speed(recording):
    base = read_motion(recording, ["hip", "knee"], unit="deg", sample_rate=FS, cutoff=0)
    m = read_motion(recording, ["hip", "knee"], unit="deg", sample_rate=FS, cutoff=0,
                    scale=[2.0, -1.0], offset=[0.1, 0.2], speed=0.5)
    np.testing.assert_allclose(m.values, base.values * [2.0, -1.0] + [0.1, 0.2], atol=1e-15)
    np.testing.assert_allclose(m.t, 2.0 * base.t, atol=1e-12)  # half speed: twice as long
    # rates halve at half speed (the same spline in stretched time)
    np.testing.assert_allclose(m(2.0 * 3.3)[1], 0.5 * base(3.3)[1] * [2.0, -1.0], atol=1e-12)


def test_derivatives_match_finite_differences_and_the_motion(recording):
    m = read_motion(recording, ["hip", "knee"], unit="deg", sample_rate=FS)
    t = np.linspace(1.0, 9.0, 801)
    y, yd, ydd = m(t)
    e = 1e-5
    yp, ydp, _ = m(t + e)
    ym, ydm, _ = m(t - e)
    # central differences of the cubic spline: truncation e^2 |y'''| / 6 ~ 1e-10, round-off
    # 1e-16 / e ~ 1e-11 (rate) and 1e-11 / e (acceleration)
    np.testing.assert_allclose(yd, (yp - ym) / (2 * e), rtol=0, atol=1e-7)
    np.testing.assert_allclose(ydd, (ydp - ydm) / (2 * e), rtol=0, atol=1e-4)
    # and the motion's own derivatives: the spline through 100 Hz samples of 0.5-0.8 Hz
    # tones is accurate to (2 pi f / FS)^2 relative in the acceleration, the filter's gain
    # deficit to 3e-4: 1e-2 rad/s^2 bounds both
    wd = np.column_stack([0.2 * W1 * np.cos(W1 * t), -0.3 * W2 * np.sin(W2 * t)])
    wdd = np.column_stack([-0.2 * W1**2 * np.sin(W1 * t), -0.3 * W2**2 * np.cos(W2 * t)])
    np.testing.assert_allclose(y, _motion(t), rtol=0, atol=2e-4)
    np.testing.assert_allclose(yd, wd, rtol=0, atol=2e-3)
    np.testing.assert_allclose(ydd, wdd, rtol=0, atol=1e-2)


def test_looping_repeats_smoothly_and_covers_the_run(tmp_path):
    # one period of the shipped gait cycle: its last row is followed by its first
    m = read_motion(SHIPPED, ["hip_flexion_deg", "knee_flexion_deg"], unit="deg",
                    time="time_s", loop=True, duration=5.0)
    period = m.to_dict()["recording_s"]
    assert period == pytest.approx(1.1) and m.t[-1] >= 5.0
    t = np.linspace(0.3, 3.0, 200)
    for a, b in zip(m(t), m(t + period), strict=True):
        np.testing.assert_allclose(a, b, rtol=0, atol=1e-9)
    # across a junction the acceleration is continuous (no jump of the spline's second
    # derivative larger than its change over the same 2 ms elsewhere)
    junction = np.array([period - 1e-3, period + 1e-3])
    inside = np.array([0.5 * period - 1e-3, 0.5 * period + 1e-3])
    jump = np.abs(np.diff(m(junction)[2], axis=0)).max()
    assert jump < 5 * np.abs(np.diff(m(inside)[2], axis=0)).max() + 1e-3
    # the held end of a recording without loop is refused for a longer run
    with pytest.raises(ValueError, match="set loop = true"):
        read_motion(SHIPPED, ["hip_flexion_deg", "knee_flexion_deg"], unit="deg",
                    time="time_s", duration=5.0)


@pytest.mark.parametrize("kwargs, match", [
    ({"columns": ["hip", "ankle"], "sample_rate": FS}, "not found: q2 = 'ankle'.*'knee'"),
    ({"columns": ["hip", "knee"]}, "not neither"),
    ({"columns": ["hip", "knee"], "time": "time_ms", "sample_rate": FS}, "not both"),
    ({"columns": ["hip", "knee"], "sample_rate": FS, "unit": "grad"}, "unit"),
    ({"columns": ["hip", "knee"], "sample_rate": FS, "cutoff": 60.0}, "Nyquist"),
    ({"columns": "hip", "sample_rate": FS}, "2 column names"),
    ({"columns": ["hip", "knee"], "sample_rate": FS, "loop": 1}, "loop must be"),
])
def test_bad_arguments_are_named(recording, kwargs, match):
    with pytest.raises((ValueError, TypeError), match=match):
        read_motion(recording, **kwargs)


def test_bad_files_are_named(tmp_path):
    bad = _write(tmp_path / "bad.csv", ("t", "a", "b"),
                 [(0.0, 1.0, 2.0), (0.01, "x", 2.0), (0.02, 1.0, 2.0), (0.03, 1.0, 2.0)])
    with pytest.raises(ValueError, match="column 'a' has a missing or non-numeric value in "
                                         "data row 2"):
        read_motion(bad, ["a", "b"], time="t", cutoff=0)
    back = _write(tmp_path / "back.csv", ("t", "a", "b"),
                  [(0.0, 1.0, 2.0), (0.02, 1.0, 2.0), (0.01, 1.0, 2.0), (0.03, 1.0, 2.0)])
    with pytest.raises(ValueError, match="must increase"):
        read_motion(back, ["a", "b"], time="t", cutoff=0)
    with pytest.raises(ValueError, match="no such motion file"):
        read_motion(tmp_path / "none.csv", ["a", "b"], sample_rate=FS)


def test_a_short_closed_loop_tracks_a_recorded_exercise():
    m = read_motion(SHIPPED, ["hip_flexion_deg", "knee_flexion_deg"], unit="deg",
                    time="time_s", scale=[0.5, -0.5], offset=[-0.1, 0.28], speed=0.5,
                    loop=True, duration=3.0)
    q0 = m(0.0)[0]
    res = rg.simulate(3.0, 1e-4, dynamics="friction", control_dt=1e-3, q0=q0,
                      qd0=m(0.0)[1], controller=rg.FeedbackLinearization(
                          reference=m, compensation="oracle"))
    err = res.q - m(res.t)[0]
    # the oracle removes the friction: what is left is the one-tick discretisation, far below
    # the motion's range (0.37 / 0.49 rad)
    assert np.abs(err).max() < 2e-3, np.abs(err).max()
    assert res.metadata["controller"]["reference"]["type"] == "RecordedMotion"


def test_a_configuration_takes_a_recorded_exercise(tmp_path):
    cfg = tmp_path / "c.toml"
    csv = tmp_path / "walk.csv"
    csv.write_bytes(SHIPPED.read_bytes())
    table = ('[[control.exercises]]\nname = "walk"\nfile = "walk.csv"\n'
             'columns = ["hip_flexion_deg", "knee_flexion_deg"]\nunit = "deg"\n'
             'time = "time_s"\nloop = true\nscale = [0.5, -0.5]\n')
    cfg.write_text('[experiment]\nname = "x"\ntasks = ["control"]\n[control]\nT = 4.0\n'
                   'compensations = ["none"]\n' + table)
    setup = build_setup(load_config(cfg))
    assert isinstance(setup.exercises["walk"], RecordedMotion)
    assert setup.exercises["walk"].t[-1] >= 4.0
    cfg.write_text(cfg.read_text().replace('unit = "deg"', 'unit = "degree"'))
    with pytest.raises(ConfigError, match=r"\[control.exercises.walk\] unit"):
        build_setup(load_config(cfg))
    cfg.write_text(cfg.read_text().replace('unit = "degree"', 'units = "deg"'))
    with pytest.raises(ConfigError, match="unknown key"):
        load_config(cfg)
