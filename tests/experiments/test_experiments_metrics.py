"""Unit tests of the evaluation metrics against expectations computed independently by hand."""

from __future__ import annotations

import numpy as np
import pytest

from rehabgp.experiments.metrics import identification_metrics, tracking_metrics
from rehabgp.experiments.pipeline import split_samples

Y = np.array([[0.0, 10.0], [1.0, 12.0], [3.0, 11.0], [4.0, 18.0]])  # ranges 4 and 8


def test_perfect_prediction():
    out = identification_metrics(Y, Y, np.full_like(Y, 0.1), Y)
    assert len(out) == 2
    for o in out:
        assert set(o) >= {"rmse", "nrmse", "r2", "coverage95", "msll"}
        assert o["rmse"] == 0.0
        assert o["nrmse"] == 0.0
        assert o["r2"] == 1.0
        assert o["coverage95"] == 1.0


def test_constant_offset_gives_exact_rmse_nrmse_r2():
    offset = np.array([0.5, -2.0])
    out = identification_metrics(Y, Y + offset, np.ones_like(Y), Y)
    # column 0: y = 0, 1, 3, 4 (mean 2, sum of squares 4+1+1+4 = 10, range 4)
    assert out[0]["rmse"] == pytest.approx(0.5, abs=1e-15)
    assert out[0]["nrmse"] == pytest.approx(0.5 / 4)
    assert out[0]["r2"] == pytest.approx(1 - 4 * 0.25 / 10)
    # column 1: y = 10, 12, 11, 18 (mean 12.75, sum of squares 7.5625+0.5625+3.0625+27.5625)
    assert out[1]["rmse"] == pytest.approx(2.0, abs=1e-15)
    assert out[1]["nrmse"] == pytest.approx(2.0 / 8)
    assert out[1]["r2"] == pytest.approx(1 - 4 * 4.0 / 38.75)


def test_coverage_by_hand():
    y = np.zeros((5, 1))
    mean = np.array([[0.0], [1.0], [-1.5], [2.5], [-3.0]])
    std = np.ones((5, 1))
    # |error| <= 1.96 std for 0, 1, 1.5 but not 2.5, 3.0 -> 3 / 5
    assert identification_metrics(y, mean, std, mean)[0]["coverage95"] == pytest.approx(0.6)
    # with std = 2 every error is inside +- 3.92
    assert identification_metrics(y, mean, 2 * std, mean)[0]["coverage95"] == 1.0


def test_msll_of_trivial_predictor_is_zero():
    rng = np.random.default_rng(3)
    y_train = rng.normal(1.0, 2.0, size=(50, 2))
    y_true = rng.normal(0.5, 3.0, size=(20, 2))
    mean = np.broadcast_to(y_train.mean(axis=0), y_true.shape)
    std = np.broadcast_to(y_train.std(axis=0), y_true.shape)
    for o in identification_metrics(y_true, mean, std, y_train):
        assert o["msll"] == pytest.approx(0.0, abs=1e-12)


def test_msll_by_hand():
    # trivial model N(0, 1) from y_train = [-1, 1]; prediction N(1, 0.25) at y = 1:
    # 0.5 log(2 pi 0.25) - (0.5 log(2 pi) + 0.5) = -log 2 - 0.5
    out = identification_metrics([[1.0]], [[1.0]], [[0.5]], [[-1.0], [1.0]])
    assert out[0]["msll"] == pytest.approx(-np.log(2) - 0.5)


def test_tracking_metrics_by_hand():
    t = np.array([0.0, 1.0, 2.0, 3.0])
    q = np.array([[9.0, 9.0], [1.0, 2.0], [1.0, 2.0], [1.0, 2.0]])
    q_ref = np.array([[0.0, 0.0], [1.0, 2.0], [4.0, 2.0], [1.0, -2.0]])
    tau = np.array([[100.0, 100.0], [1.0, 10.0], [3.0, 10.0], [6.0, -7.0]])
    m = tracking_metrics(t, q, q_ref, tau, start=1.0)
    # errors after t = 1: joint 1: 0, -3, 0; joint 2: 0, 0, 4
    assert m["rms_error"] == pytest.approx([np.sqrt(9 / 3), np.sqrt(16 / 3)])
    assert m["max_abs_torque"] == pytest.approx([6.0, 10.0])
    # torque steps after t = 1: joint 1: 2, 3; joint 2: 0, -17
    assert m["torque_roughness"] == pytest.approx([np.sqrt((4 + 9) / 2), np.sqrt(289 / 2)])


def test_tracking_metrics_start_too_late():
    t = np.arange(4.0)
    z = np.zeros((4, 2))
    with pytest.raises(ValueError, match="start"):
        tracking_metrics(t, z, z, z, start=3.0)


@pytest.mark.parametrize("name, args", [
    ("y_true", (np.zeros(4), np.zeros(4), np.zeros(4), np.zeros((4, 1)))),
    ("mean", (np.zeros((4, 2)), np.zeros((3, 2)), np.zeros((4, 2)), np.zeros((4, 2)))),
    ("std", (np.zeros((4, 2)), np.zeros((4, 2)), np.zeros((4, 1)), np.zeros((4, 2)))),
    ("y_train", (np.zeros((4, 2)), np.zeros((4, 2)), np.zeros((4, 2)), np.zeros(4))),
])
def test_identification_metrics_bad_shapes(name, args):
    with pytest.raises(ValueError, match=name):
        identification_metrics(*args)


def test_identification_metrics_y_train_output_count():
    z = np.zeros((4, 2))
    with pytest.raises(ValueError, match="y_train"):
        identification_metrics(z, z, z, np.zeros((4, 1)))


_T = np.arange(5.0)
_Q = np.zeros((5, 2))


@pytest.mark.parametrize("name, args", [
    ("t", (_T[:, None], _Q, _Q, _Q)),
    ("q", (_T, _Q[:, 0], _Q, _Q)),
    ("q_ref", (_T, _Q, _Q[:, 0], _Q)),
    ("tau", (_T, _Q, _Q, np.zeros((5, 2, 1)))),
])
def test_tracking_metrics_bad_ndim(name, args):
    with pytest.raises(ValueError, match=name):
        tracking_metrics(*args, start=0.0)


@pytest.mark.parametrize("name, args", [
    ("q", (_T, _Q[:4], _Q, _Q)),
    ("q_ref", (_T, _Q, _Q[:4], _Q)),
    ("q_ref", (_T, _Q, np.zeros((5, 3)), _Q)),
    ("tau", (_T, _Q, _Q, _Q[:4])),
])
def test_tracking_metrics_bad_lengths(name, args):
    with pytest.raises(ValueError, match=name):
        tracking_metrics(*args, start=0.0)


def test_split_samples_forecast_and_random():
    train, test = split_samples(10, 0.3, "forecast", seed=1)
    assert test.tolist() == [7, 8, 9]
    assert train.tolist() == list(range(7))
    a_train, a_test = split_samples(10, 0.3, "random", seed=1)
    b_train, b_test = split_samples(10, 0.3, "random", seed=1)
    assert np.array_equal(a_train, b_train) and np.array_equal(a_test, b_test)
    assert a_test.size == 3
    assert sorted(a_train.tolist() + a_test.tolist()) == list(range(10))
    with pytest.raises(ValueError, match="too few"):
        split_samples(2, 0.5, "random", seed=0)
