"""``[estimator] type`` selects an estimator; its gains come from ``[estimator.<type>]``,
validated like every other key and checked for the discretisation before anything runs."""

from __future__ import annotations

import pytest

from rehabgp.estimators import ESTIMATOR_TYPES, FiniteTimeEstimator, KalmanFilter
from rehabgp.experiments import validate_config
from rehabgp.experiments.config import ConfigError
from rehabgp.experiments.preflight import check_experiment


def build(data):
    return check_experiment(validate_config(data, where="x.toml")).estimator


@pytest.mark.parametrize("kind", sorted(ESTIMATOR_TYPES))
def test_type_selects_the_estimator_with_its_default_gains(kind):
    est = build({"estimator": {"type": kind}})
    assert type(est) is ESTIMATOR_TYPES[kind]
    if kind != "kalman":  # sigma_qd comes from the sensor
        assert est.to_dict() == ESTIMATOR_TYPES[kind]().to_dict()


def test_default_is_the_fte_with_todays_keys():
    est = build({"estimator": {"kd": 10.0}})
    assert isinstance(est, FiniteTimeEstimator) and est.kd == 10.0


def test_sub_table_gains_are_used_and_merged_with_the_defaults():
    cfg = validate_config({"estimator": {"type": "eso", "eso": {"bandwidth": 30.0}}})
    assert cfg.estimator.gains("eso") == {"bandwidth": 30.0, "measurement": "position"}
    assert check_experiment(cfg).estimator.bandwidth == 30.0


@pytest.mark.parametrize("data, match", [
    ({"estimator": {"type": "luenberger"}}, r"\[estimator\] type must be one of 'fte'"),
    ({"estimator": {"ndob": {"L": 3.0}}}, r"\[estimator.ndob\] unknown key\(s\) \['L'\]"),
    ({"estimator": {"stsmo": {"alpha": "big"}}}, r"\[estimator.stsmo\] alpha must be a number"),
    ({"estimator": {"eso": {"measurement": "force"}}},
     r"\[estimator.eso\] measurement must be one of 'position', 'rate'"),
    ({"estimator": {"kalman": {"sigma_qd": -1.0}}},
     r"\[estimator.kalman\] sigma_qd must be 'sensor' or a finite number > 0"),
    ({"estimator": {"gmo": 5}}, r"\[estimator\] gmo must be a table"),
    ({"estimator": {"type": "ndob", "ndob": {"gain": -2.0}}},
     r"\[estimator.ndob\] gain must be > 0"),
    ({"estimator": {"type": "eso", "eso": {"bandwidth": 3e4}}},
     r"bandwidth x \[simulation\] control_dt = 3: the discretised error dynamics .* diverge"),
])
def test_bad_estimator_settings_are_refused_before_running(data, match):
    with pytest.raises(ConfigError, match=match):
        build(data)


def test_kalman_measurement_noise_comes_from_the_sensor():
    est = build({"estimator": {"type": "kalman"},
                 "sensor": {"noise_qd": [0.02, 0.0], "resolution_qd": [0.0, 0.0]}})
    assert est.sigma_qd.tolist() == [0.02, KalmanFilter().sigma_qd[1]]
    est = build({"estimator": {"type": "kalman", "kalman": {"sigma_qd": 0.5}}})
    assert est.sigma_qd.tolist() == [0.5, 0.5]
