"""Closed-loop simulator: determinism, compiled/Python agreement, integrator order, envelopes."""

from __future__ import annotations

import numpy as np
import pytest

import rehabgp as rg
from rehabgp.core import layout as L
from rehabgp.sim.runner import CHUNK_MIN_TICKS

FL = rg.FeedbackLinearization


def _run(**kw):
    base = dict(T=1.0, dt=1e-3, dynamics="eq35", controller=FL(), control_dt=1e-3)
    base.update(kw)
    return rg.simulate(**base)


def test_same_seed_gives_bitwise_identical_arrays():
    sensor = rg.Sensor(noise_q=1e-3, noise_qd=1e-2)
    kw = dict(sensor=sensor, estimator=rg.FiniteTimeEstimator(), seed=7,
              sampler=rg.IntegrateAndDump(50.0))
    a, b = _run(**kw), _run(**kw)
    np.testing.assert_array_equal(a.log, b.log)
    assert np.array_equal(a.samples, b.samples)
    c = _run(**{**kw, "seed": 8})
    assert not np.array_equal(a.y, c.y)


def test_noise_stream_does_not_depend_on_chunking(monkeypatch):
    sensor = rg.Sensor(noise_q=1e-3)
    a = _run(T=0.5, sensor=sensor, seed=3)
    monkeypatch.setattr("rehabgp.sim.runner.CHUNK_MIN_TICKS", 37)
    monkeypatch.setattr("rehabgp.sim.runner.CHUNK_MAX_TICKS", 37)
    b = _run(T=0.5, sensor=sensor, seed=3)
    assert CHUNK_MIN_TICKS != 37
    np.testing.assert_array_equal(a.log, b.log)


@pytest.mark.parametrize("method", ["rk4", "euler"])
def test_compiled_and_python_loops_agree(method):
    """A built-in scenario runs compiled; wrapping it in a lambda forces the Python loop."""
    est = rg.FiniteTimeEstimator(variant="compensated")
    kw = dict(T=0.3, dt=1e-3, control_dt=2e-3, estimator=est, method=method,
              sensor=rg.Sensor(noise_q=1e-4), seed=1)
    compiled = _run(**kw)
    scen = rg.make_scenario("eq35", rg.RobotParams.default())
    python = _run(**{**kw, "dynamics": lambda t, q, qd: scen(t, q, qd)})
    assert compiled.metadata["loop"] == "compiled"
    assert python.metadata["loop"] == "python"
    np.testing.assert_allclose(python.log, compiled.log, rtol=1e-9, atol=1e-10)


def test_rk4_is_fourth_order_and_euler_first_order():
    """Open loop under a smooth scenario: error vs a fine reference falls as dt^4 and dt."""
    kw = dict(T=0.5, dynamics="human_force", controller=None, q0=(-1.0, 0.5))

    def final(dt, method):
        r = rg.simulate(dt=dt, control_dt=0.05, method=method, log_every=1, **kw)
        return r.log[-1, 1:5]

    ref = final(1e-4, "rk4")
    e_rk4 = [np.abs(final(dt, "rk4") - ref).max() for dt in (0.01, 0.005)]
    e_eul = [np.abs(final(dt, "euler") - ref).max() for dt in (2e-3, 1e-3)]
    assert 12.0 < e_rk4[0] / e_rk4[1] < 20.0
    assert 1.7 < e_eul[0] / e_eul[1] < 2.3


def test_oracle_compensation_gives_the_linear_error_dynamics():
    """With hhat = h the tracking error obeys e'' + k2 e' + k1 e = 0 up to the ZOH error."""
    r = _run(T=3.0, dt=1e-4, control_dt=1e-4, controller=FL(compensation="oracle"),
             q0=(0.05, -0.05))
    ref, _, _ = rg.paper_reference()(r.t)
    e = r.q - ref
    # closed-form solution of the second-order error dynamics from e(0), e'(0)
    k1, k2 = 30.0, 10.0
    lam = np.roots([1.0, k2, k1])
    e0 = np.array([0.05, -0.05])
    ed0 = -np.array([0.2, 0.2])  # qd(0) = 0, qd_d(0) = 0.2
    c2 = (ed0 - lam[0] * e0) / (lam[1] - lam[0])
    c1 = e0 - c2
    exact = (c1[None] * np.exp(lam[0] * r.t[:, None]) + c2[None] * np.exp(lam[1] * r.t[:, None]))
    np.testing.assert_allclose(e, exact.real, atol=2e-4)


def test_compensation_estimate_reduces_tracking_error():
    est = rg.FiniteTimeEstimator()
    none = _run(T=4.0, control_dt=1e-3, dt=1e-4)
    fte = _run(T=4.0, control_dt=1e-3, dt=1e-4, controller=FL(compensation="estimate"),
               estimator=est)
    ref = rg.paper_reference()(none.t)[0]
    late = none.t > 2.0
    err_none = np.sqrt(np.mean((none.q - ref)[late] ** 2, axis=0))
    err_fte = np.sqrt(np.mean((fte.q - ref)[late] ** 2, axis=0))
    assert np.all(err_fte < 0.5 * err_none)


def test_torque_saturation_is_applied_and_logged():
    r = _run(torque_limit=(5.0, 2.0))
    assert np.all(np.abs(r.tau) <= np.array([5.0, 2.0]) + 1e-12)
    assert r.saturated.any()
    sat = r.saturated
    assert np.all(np.any(r.tau[sat] != r.tau_cmd[sat], axis=1))
    assert r.metadata["n_saturated_ticks"] == int(sat.sum())


def test_log_decimation_keeps_every_nth_tick():
    full = _run(T=1.0)
    dec = _run(T=1.0, log_every=10)
    assert len(dec) == 100
    np.testing.assert_array_equal(dec.log, full.log[::10])


@pytest.mark.slow
def test_long_run_at_10khz_fits_in_bounded_memory():
    """Ten simulated minutes at dt = 1e-4 (6 M steps): the log holds ticks / log_every rows.
    A log of all 600 k control ticks would take about 100 MB (22 columns of float64), so the
    1 MB bound tells the two apart as an hour's run did, in a sixth of the time."""
    r = rg.simulate(600.0, 1e-4, control_dt=1e-3, log_every=1000, dynamics="eq35",
                    controller=FL(), estimator=rg.FiniteTimeEstimator(),
                    sampler=rg.IntegrateAndDump(1.0))
    assert len(r) == 600 and r.log.nbytes < 1e6
    assert r.samples.shape == (600, L.SAMPLE_SIZE)
    assert r.metadata["status"] == "ok"


def test_sensor_noise_statistics_and_quantisation():
    res = 2 * np.pi / 4096
    sensor = rg.Sensor(noise_q=(0.01, 0.02), resolution_q=res)
    r = rg.simulate(2.0, 1e-3, dynamics="zero", sensor=sensor, seed=5, q0=(0.1, 0.2))
    err = r.y[:, :2] - r.q
    # quantisation adds a uniform error of variance res^2 / 12, negligible against 1e-4
    np.testing.assert_allclose(err.std(axis=0), [0.01, 0.02], rtol=0.08)
    steps = r.y[:, :2] / res
    np.testing.assert_allclose(steps, np.round(steps), atol=1e-9)
    np.testing.assert_array_equal(r.y[:, 2:], r.qd)


def test_model_mismatch_true_plant_differs_from_nominal():
    nominal = rg.RobotParams.default()
    heavy = nominal.scaled(1.3)
    matched = _run(T=2.0, dynamics="zero")
    mismatched = _run(T=2.0, dynamics="zero", true_params=heavy)
    assert mismatched.metadata["plant"]["params"]["m1"] == pytest.approx(1.3 * nominal.m1)
    ref = rg.paper_reference()(matched.t)[0]
    assert np.abs(mismatched.q - ref).max() > 5 * np.abs(matched.q - ref).max()


def test_divergence_stops_with_time_state_and_partial_result():
    with pytest.raises(rg.SimulationDiverged, match=r"diverged at t = .* joint limits") as info:
        rg.simulate(5.0, 1e-3, dynamics=lambda t, q, qd: np.array([200.0 * t, 0.0]))
    exc = info.value
    assert 0.0 < exc.time < 5.0
    assert np.any(np.abs(exc.state[:2]) > 2 * np.pi) or np.any(np.abs(exc.state[2:]) > 50)
    assert len(exc.result) > 0 and exc.result.t[-1] < exc.time
    assert exc.result.metadata["status"] == "diverged"


def test_non_finite_state_is_reported():
    with pytest.raises(rg.SimulationDiverged, match="non-finite"):
        rg.simulate(1.0, 1e-3, dynamics=lambda t, q, qd: np.array([1e308, 1e308]),
                    joint_limits=rg.JointLimits(q_min=-np.inf, q_max=np.inf, qd_max=np.inf))


def test_custom_callable_output_is_validated():
    with pytest.raises(ValueError, match=r"must return shape \(2,\), got \(3,\)"):
        rg.simulate(0.1, 1e-3, dynamics=lambda t, q, qd: np.zeros(3))
    with pytest.raises(ValueError, match="non-finite"):
        rg.simulate(0.1, 1e-3, dynamics=lambda t, q, qd: np.array([np.nan, 0.0]))


def test_module_function_reference(tmp_path):
    (tmp_path / "mydyn.py").write_text(
        "import numpy as np\n\ndef push(t, q, qd):\n    return np.array([0.5, -0.5])\n"
    )
    h = rg.make_scenario("mydyn.py:push", rg.RobotParams.default(), base_dir=tmp_path)
    r = rg.simulate(0.1, 1e-3, dynamics=h)
    np.testing.assert_array_equal(r.h, np.tile([0.5, -0.5], (len(r), 1)))
    with pytest.raises(ValueError, match="has no callable named 'nope'"):
        rg.make_scenario("mydyn.py:nope", rg.RobotParams.default(), base_dir=tmp_path)


@pytest.mark.parametrize(
    ("kwargs", "match"),
    [
        (dict(dt=0.0), "dt must be > 0.0, got 0.0"),
        (dict(T=1e-4, dt=1e-3), r"T must be >= dt = 0.001, got 0.0001"),
        (dict(dt=float("nan")), "dt must be finite"),
        (dict(q0=(0.0,)), r"q0 must have shape \(2,\), got \(1,\)"),
        (dict(qd0=(np.inf, 0.0)), "qd0 must contain only finite values"),
        (dict(dynamics="eq99"), "unknown dynamics 'eq99'; known scenarios: eq35, eq36"),
        (dict(control_dt=1.5e-3), "control_dt must be a whole multiple of dt"),
        (dict(method="rk45"), "method must be one of 'rk4', 'euler' or an Integrator, got 'rk45'"),
        (dict(log_every=0), "log_every must be >= 1, got 0"),
        (dict(sampler=rg.IntegrateAndDump()), "a sampler needs an estimator"),
        (dict(torque_limit=-1.0), r"torque_limit must be > 0"),
        (dict(q0=(7.0, 0.0)), "outside the joint limits"),
        (dict(controller=FL(compensation="estimate")),
         "compensation 'estimate' needs an estimator"),
    ],
)
def test_bad_input_names_the_argument(kwargs, match):
    base = dict(T=0.1, dt=1e-3, dynamics="eq35")
    base.update(kwargs)
    with pytest.raises(ValueError, match=match):
        rg.simulate(**base)


def test_bad_types_raise_type_error():
    with pytest.raises(TypeError, match="controller must be a Controller"):
        rg.simulate(0.1, 1e-3, controller="pid")
    with pytest.raises(TypeError, match="dynamics must be a scenario name"):
        rg.simulate(0.1, 1e-3, dynamics=3)
    with pytest.raises(TypeError, match="dt must be a real number"):
        rg.simulate(0.1, "fast")


def test_sampler_window_must_divide_the_control_rate():
    with pytest.raises(ValueError, match="whole number of ticks"):
        rg.simulate(0.1, 1e-3, estimator=rg.FiniteTimeEstimator(),
                    sampler=rg.IntegrateAndDump(rate=300.0))
