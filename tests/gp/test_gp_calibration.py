"""ConformalScale: online calibration of a predictive std (its use by the confident GP
compensation, ``std_scale``, is tested in tests/experiments/test_generalization.py)."""

from __future__ import annotations

import numpy as np
import pytest

from rehabgp.gp import ConformalScale


@pytest.mark.parametrize("true_scale", [0.1, 1.0, 8.0])
def test_long_run_coverage_reaches_the_level_whatever_the_std_is_off_by(true_scale):
    rng = np.random.default_rng(1)
    n = 4000
    y = rng.normal(size=(n, 2)) * [true_scale, 1.0]
    cal = ConformalScale(2, level=0.95, rate=1.0)
    covered = cal.update(y, np.zeros((n, 2)), np.ones((n, 2)))
    np.testing.assert_allclose(covered.mean(axis=0), 0.95, atol=0.01)
    # the scale found is about the factor the std was off by
    assert 0.5 * true_scale < cal.scale_[0] < 2.0 * true_scale
    assert cal.coverage() == covered.mean(axis=0).tolist()


def test_the_miss_rate_bound_holds_on_an_adversarial_sequence():
    """Share of misses over N samples within (|log s_N| + rate) / (rate N) of 1 - level, on
    any sequence: here errors that jump between 1e-3 and 1e3 stds every 50 samples."""
    rng = np.random.default_rng(2)
    n, rate, level = 1000, 1.0, 0.9
    size = np.repeat(10.0 ** rng.choice([-3.0, 3.0], size=n // 50), 50)[:, None]
    y = rng.normal(size=(n, 1)) * size
    cal = ConformalScale(1, level=level, rate=rate)
    covered = cal.update(y, np.zeros((n, 1)), np.ones((n, 1)))
    bound = (abs(np.log(cal.scale_[0])) + rate) / (rate * n)
    assert abs((1.0 - covered.mean()) - (1.0 - level)) <= bound + 1e-12


def test_each_sample_is_scored_before_it_moves_the_scale_and_score_masks():
    cal = ConformalScale(1, level=0.95, rate=1.0)
    # a miss at scale 1, then the same error is inside the widened interval
    covered = cal.update([[3.0], [3.0]], [[0.0], [0.0]], [[1.0], [1.0]], score=[False, True])
    assert covered[:, 0].tolist() == [False, True]
    assert cal.n_scored_.tolist() == [1] and cal.n_covered_.tolist() == [1]
    np.testing.assert_allclose(cal.scale_, [np.exp(0.95 - 0.05)])
    # in pieces = in one call
    a, b = ConformalScale(1), ConformalScale(1)
    y = np.random.default_rng(0).normal(size=(30, 1)) * 3
    a.update(y, np.zeros_like(y), np.ones_like(y))
    b.update(y[:11], np.zeros((11, 1)), np.ones((11, 1)))
    b.update(y[11:], np.zeros((19, 1)), np.ones((19, 1)))
    np.testing.assert_array_equal(a.scale_, b.scale_)


@pytest.mark.parametrize("kwargs, error, match", [
    ({"level": 1.0}, ValueError, "level must be < 1"),
    ({"level": 0.0}, ValueError, "level must be > 0"),
    ({"rate": 0.0}, ValueError, "rate must be > 0"),
    ({"n_outputs": 0}, ValueError, "n_outputs must be >= 1"),
    ({"rate": "1"}, TypeError, "rate must be a real number"),
])
def test_constructor_validates(kwargs, error, match):
    with pytest.raises(error, match=match):
        ConformalScale(**kwargs)


def test_update_validates():
    cal = ConformalScale(2)
    with pytest.raises(ValueError, match="mean must have shape"):
        cal.update(np.zeros((3, 2)), np.zeros((2, 2)), np.ones((3, 2)))
    with pytest.raises(ValueError, match="std must be >= 0"):
        cal.update(np.zeros((1, 2)), np.zeros((1, 2)), -np.ones((1, 2)))
    with pytest.raises(ValueError, match="y must contain only finite values"):
        cal.update(np.full((1, 2), np.nan), np.zeros((1, 2)), np.ones((1, 2)))
    assert cal.coverage() == [pytest.approx(float("nan"), nan_ok=True)] * 2
