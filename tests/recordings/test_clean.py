"""Messy recordings: every case of the cleaning policy (rehabgp.recordings.clean), the readers'
error messages, and the Savitzky-Golay differentiator's stated delay, noise and accuracy."""

from __future__ import annotations

import csv
import math

import numpy as np
import pytest

from rehabgp.recordings import (
    RecordingError,
    RecordingSpec,
    SavitzkyGolay,
    Table,
    angle_noise,
    prepare,
    read_table,
)
from rehabgp.recordings.clean import MAX_GAP_PERIODS

DT = 1e-3


def _signals(n=3000, dt=DT, t0=0.0):
    """A smooth two-joint motion with torques, sampled at dt."""
    t = t0 + dt * np.arange(n)
    return {"t": t, "q1": 0.3 * np.sin(1.3 * t), "q2": -0.8 + 0.4 * np.sin(2.1 * t + 0.4),
            "tau1": 20 * np.sin(0.7 * t), "tau2": 5 * np.cos(1.1 * t)}


def _table(cols, rows=None):
    n = len(cols["t"])
    return Table({k: np.asarray(v, float) for k, v in cols.items()},
                 np.arange(n) if rows is None else rows, "rec.csv", "csv")


def _issue(prep, kind):
    found = [i for i in prep.issues if i.kind == kind]
    assert len(found) == 1, [i.kind for i in prep.issues]
    return found[0]


def test_clean_recording_is_one_segment_on_the_grid_and_unchanged():
    cols = _signals()
    prep = prepare(_table(cols), RecordingSpec())
    assert prep.issues == [] and len(prep.segments) == 1
    seg = prep.segments[0]
    assert not seg.resampled and prep.period == DT
    np.testing.assert_array_equal(seg.y[:, 0], cols["q1"])
    np.testing.assert_array_equal(seg.tau_cmd[:, 1], cols["tau2"])


def test_nan_rows_are_dropped_reported_and_the_short_hole_bridged():
    cols = _signals()
    cols["q2"][[100, 101]] = np.nan
    cols["tau1"][2000] = np.inf
    prep = prepare(_table(cols), RecordingSpec())
    issue = _issue(prep, "nan")
    assert issue.rows.tolist() == [100, 101, 2000] and issue.action == "dropped"
    assert "q2" in issue.detail and "tau1" in issue.detail
    # a hole of 3 periods < max_gap: bridged by the resampling, one segment
    assert len(prep.segments) == 1 and prep.segments[0].resampled
    seg = prep.segments[0]
    np.testing.assert_allclose(seg.t, cols["t"], atol=1e-12)
    # linear interpolation of a smooth angle over 3 ms is accurate to its curvature
    assert abs(seg.y[101, 1] - (-0.8 + 0.4 * np.sin(2.1 * seg.t[101] + 0.4))) < 1e-5


def test_empty_and_text_cells_in_a_csv_are_nan_rows_with_their_numbers(tmp_path):
    cols = _signals(1500)
    path = tmp_path / "rec.csv"
    with open(path, "w", newline="") as fh:
        w = csv.writer(fh)
        w.writerow(list(cols))
        for i in range(1500):
            row = [repr(float(cols[k][i])) for k in cols]
            if i == 7:
                row[1] = ""
            if i == 900:
                row[3] = "n/a"
            w.writerow(row)
    prep = prepare(read_table(path, RecordingSpec()), RecordingSpec())
    assert _issue(prep, "nan").rows.tolist() == [7, 900]


def test_duplicate_stamps_keep_the_first_row():
    cols = _signals()
    t = cols["t"].copy()
    t[501] = t[500]  # a repeated stamp
    cols["t"] = t
    cols["q1"][501] = 99.0  # would be refused as a unit error if it were kept
    prep = prepare(_table(cols), RecordingSpec())
    issue = _issue(prep, "duplicate")
    assert issue.rows.tolist() == [501] and issue.action == "dropped"


def test_backward_stamps_are_refused_with_rows_or_sorted_on_request():
    cols = _signals()
    order = np.arange(len(cols["t"]))
    order[[1200, 1201]] = [1201, 1200]
    swapped = {k: v[order] for k, v in cols.items()}
    with pytest.raises(RecordingError, match=r"backwards at row 1201; .*sort = true"):
        prepare(_table(swapped), RecordingSpec())
    spec = RecordingSpec(sort=True)
    prep = prepare(_table(swapped), spec)
    assert _issue(prep, "backwards").rows.tolist() == [1201]
    seg = prep.segments[0]
    np.testing.assert_array_equal(seg.y[:, 0], cols["q1"])  # the original order back


def test_missing_column_is_refused_naming_it_and_the_available(tmp_path):
    cols = _signals(100)
    path = tmp_path / "rec.csv"
    with open(path, "w", newline="") as fh:
        w = csv.writer(fh)
        w.writerow(list(cols))
        w.writerows(np.column_stack(list(cols.values())).tolist())
    with pytest.raises(RecordingError, match=r"not found: q2 = 'knee'; the file has 't', 'q1'"):
        read_table(path, RecordingSpec(q2="knee"))


def test_degrees_are_refused_as_radians_and_converted_when_declared():
    cols = _signals()
    deg = {**cols, "q1": np.degrees(cols["q1"]), "q2": np.degrees(cols["q2"])}
    with pytest.raises(RecordingError, match=r"joint angles up to .* rad at rows .* angle_unit "
                                             r"= 'deg'"):
        prepare(_table(deg), RecordingSpec())
    prep = prepare(_table(deg), RecordingSpec(angle_unit="deg"))
    np.testing.assert_allclose(prep.segments[0].y[:, :2],
                               np.column_stack([cols["q1"], cols["q2"]]), atol=1e-12)


def test_rates_in_degrees_per_second_are_converted():
    cols = _signals()
    rates = {**cols, "qd1": np.full(cols["t"].size, 57.29577951308232),
             "qd2": np.zeros(cols["t"].size)}
    spec = RecordingSpec(qd1="qd1", qd2="qd2", angle_unit="deg")
    rates["q1"], rates["q2"] = np.degrees(cols["q1"]), np.degrees(cols["q2"])
    prep = prepare(_table(rates), spec)
    np.testing.assert_allclose(prep.segments[0].y[:, 2], 1.0)
    assert prep.rates == {"source": "measured"}


def test_wrong_time_unit_is_refused_and_the_right_one_accepted():
    cols = _signals()
    ms = {**cols, "t": cols["t"] * 1e3}
    with pytest.raises(RecordingError, match=r"median time step 1 s .* check time_unit"):
        prepare(_table(ms), RecordingSpec())
    prep = prepare(_table(ms), RecordingSpec(time_unit="ms"))
    assert prep.period == DT and prep.issues == []


def _saturated():
    cols = _signals()
    tau = cols["tau1"].copy()
    tau[1500:1540] = 25.0  # clamped at the joint's largest magnitude for 40 rows
    cols["tau1"] = tau
    return cols


def test_saturation_plateaus_split_by_default():
    prep = prepare(_table(_saturated()), RecordingSpec())
    issue = _issue(prep, "saturation")
    assert issue.rows.tolist() == list(range(1500, 1540)) and issue.action == "split"
    assert [s.rows for s in prep.segments] == [(0, 1499), (1540, 2999)]
    assert not any(s.resampled for s in prep.segments)  # never interpolated across


def test_saturation_kept_or_refused_on_request():
    prep = prepare(_table(_saturated()), RecordingSpec(saturation="keep"))
    assert _issue(prep, "saturation").action == "kept" and len(prep.segments) == 1
    with pytest.raises(RecordingError, match=r"saturation plateaus at rows 1500, 1501, 1502, "
                                             r"1503, 1504 and 35 more"):
        prepare(_table(_saturated()), RecordingSpec(saturation="refuse"))


def test_a_torque_reaching_its_peak_once_is_no_plateau():
    prep = prepare(_table(_signals()), RecordingSpec(plateau_rows=2))
    assert prep.issues == []


def test_gaps_split_into_segments_that_are_never_interpolated_across():
    cols = _signals(5000)
    keep = np.ones(5000, dtype=bool)
    keep[2000:2300] = False  # a 0.3 s hole
    holed = {k: v[keep] for k, v in cols.items()}
    prep = prepare(_table(holed, np.flatnonzero(keep)), RecordingSpec())
    issue = _issue(prep, "gap")
    assert issue.rows.tolist() == [2300] and issue.action == "split"
    first, second = prep.segments
    assert first.t[-1] == pytest.approx(1.999) and second.t[0] == pytest.approx(2.3)
    assert first.rows == (0, 1999) and second.rows == (2300, 4999)


def test_gap_threshold_default_and_short_segments_dropped():
    cols = _signals(4000)
    keep = np.ones(4000, dtype=bool)
    keep[1500:1500 + MAX_GAP_PERIODS] = False  # a step of 6 periods: just over the default
    keep[2000:2100] = False  # leaves 0.5 s between the holes, under min_segment
    holed = {k: v[keep] for k, v in cols.items()}
    rows = np.flatnonzero(keep)
    prep = prepare(_table(holed, rows), RecordingSpec())
    assert _issue(prep, "gap").rows.tolist() == [1500 + MAX_GAP_PERIODS, 2100]
    short = _issue(prep, "short_segment")
    assert short.rows[0] == 1500 + MAX_GAP_PERIODS and short.rows[-1] == 1999
    assert [s.rows for s in prep.segments] == [(0, 1499), (2100, 3999)]
    # a gap of 4 periods is under the default max_gap: bridged, one segment
    keep = np.ones(4000, dtype=bool)
    keep[1500:1503] = False
    prep = prepare(_table({k: v[keep] for k, v in cols.items()}, np.flatnonzero(keep)),
                   RecordingSpec())
    assert len(prep.segments) == 1 and prep.segments[0].resampled
    with pytest.raises(RecordingError, match="no segment of at least min_segment = 10 s"):
        prepare(_table(holed, rows), RecordingSpec(min_segment=10.0))


def test_jittered_stamps_are_resampled_linear_angles_held_torques():
    rng = np.random.default_rng(0)
    n = 2000
    t = DT * np.arange(n) + rng.uniform(-0.3, 0.3, n) * DT
    t[0] = 0.0
    cols = {"t": t, "q1": 0.2 + 0.5 * t, "q2": -0.3 * t, "tau1": np.arange(n, dtype=float),
            "tau2": -np.arange(n, dtype=float)}
    prep = prepare(_table(cols), RecordingSpec(period=DT))
    seg = prep.segments[0]
    assert seg.resampled and "linear" in prep.report()["interpolation"]
    np.testing.assert_allclose(np.diff(seg.t), DT, rtol=1e-9)
    np.testing.assert_allclose(seg.y[:, 0], 0.2 + 0.5 * seg.t, atol=1e-12)  # linear: exact
    # zero-order hold: the torque of the last stamp at or before each grid instant
    last = np.searchsorted(t, seg.t + 1e-9, side="right") - 1
    np.testing.assert_array_equal(seg.tau_cmd[:, 0], last.astype(float))
    # the estimated rate of a ramp is its slope
    np.testing.assert_allclose(seg.y[:, 2], 0.5, atol=1e-9)


def test_measured_torque_is_what_the_estimator_gets():
    cols = _signals()
    cols["tm1"], cols["tm2"] = cols["tau1"] * 0.9, cols["tau2"] + 1.0
    spec = RecordingSpec(tau_measured1="tm1", tau_measured2="tm2")
    cols = {("tau_measured1" if k == "tm1" else "tau_measured2" if k == "tm2" else k): v
            for k, v in cols.items()}
    prep = prepare(_table(cols), spec)
    seg = prep.segments[0]
    np.testing.assert_array_equal(seg.tau[:, 0], cols["tau_measured1"])
    np.testing.assert_array_equal(seg.tau_cmd[:, 0], cols["tau1"])
    assert prep.report()["torque"] == "measured"


def test_spec_rejects_bad_values_naming_the_key():
    with pytest.raises(ValueError, match="angle_unit must be one of 'rad', 'deg', got 'grad'"):
        RecordingSpec(angle_unit="grad")
    with pytest.raises(ValueError, match="qd1 and qd2 must be given together"):
        RecordingSpec(qd1="a")
    with pytest.raises(ValueError, match="plateau_rows"):
        RecordingSpec(plateau_rows=1)


# --- the differentiator -------------------------------------------------------------------


def test_savgol_noise_gain_is_the_closed_form_and_the_measured_std():
    sg = SavitzkyGolay(window=0.05, order=2)
    n = sg.samples(DT)
    assert n == 51
    # order 2 at the centre equals the least-squares slope: sqrt(12 / (n (n^2 - 1))) / dt
    assert sg.noise_gain(DT) == pytest.approx(math.sqrt(12 / (n * (n * n - 1))) / DT, rel=1e-9)
    noise = np.random.default_rng(1).normal(0.0, 1e-4, 200_000)
    measured = np.std(sg.differentiate(noise, DT)[n:-n])
    assert measured == pytest.approx(1e-4 * sg.noise_gain(DT), rel=0.02)


def test_savgol_has_no_delay_and_the_stated_accuracy():
    sg = SavitzkyGolay()
    t = DT * np.arange(20_000)
    f = 0.5  # Hz, a knee exercise
    rate = sg.differentiate(np.sin(2 * np.pi * f * t), DT)
    true = 2 * np.pi * f * np.cos(2 * np.pi * f * t)
    inner = slice(100, -100)
    # zero delay: the error is in phase with the signal, not with its derivative, and tiny
    err = rate[inner] - true[inner]
    n = sg.samples(DT)
    # order-2 error on a sinusoid ~ (2 pi f)^2 times the window's second moment
    bound = (2 * np.pi * f) ** 3 * ((n - 1) / 2 * DT) ** 2 / 5
    assert np.max(np.abs(err)) < bound
    r, tr = rate[100:-100], true[100:-100]
    lags = np.arange(-5, 6)
    match = [np.dot(r[5 + k:r.size - 5 + k], tr[5:-5]) for k in lags]
    assert lags[np.argmax(match)] == 0
    props = sg.properties(DT)
    assert props["delay_s"] == 0.0 and props["bandwidth_hz"] > 5.0


def test_savgol_bandwidth_is_where_the_gain_falls_3_db():
    sg = SavitzkyGolay()
    f3 = sg.bandwidth(DT)
    t = DT * np.arange(40_000)
    for f, expect_above in ((0.5 * f3, True), (1.5 * f3, False)):
        x = np.sin(2 * np.pi * f * t)
        amp = np.max(np.abs(sg.differentiate(x, DT)[1000:-1000])) / (2 * np.pi * f)
        assert (amp > 10 ** (-3 / 20)) == expect_above


def test_angle_noise_estimate_on_white_noise_and_a_motion():
    rng = np.random.default_rng(2)
    t = DT * np.arange(50_000)
    x = 0.5 * np.sin(2 * np.pi * 0.5 * t) + rng.normal(0.0, 2e-4, t.size)
    assert float(angle_noise(x)) == pytest.approx(2e-4, rel=0.03)
