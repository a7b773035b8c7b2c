"""Fault injection: each fault is recorded, detected at the right time, and never lets a NaN
torque reach the plant; a divergence stops the run naming its time and cause.

All runs share one loop combination (eq35, FeedbackLinearization, FTE, TorqueLimit, RK4,
Faults) so that it compiles once: only the specs, the monitor's thresholds and the torque
limit (run-time data) differ.
"""

from __future__ import annotations

import math

import numpy as np
import pytest

import rehabgp as rg
from rehabgp.core.monitor import ALARMS, FaultMonitor
from rehabgp.faults import FAULT_KINDS, Fault, Faults, NoFaults

DTC = 1e-3
KW = dict(T=0.5, dt=DTC, control_dt=DTC, dynamics="eq35", q0=(0.05, -0.05))


def run(*faults, seed=0, **kw):
    return rg.simulate(**{**KW, **kw}, controller=rg.FeedbackLinearization(),
                       estimator=rg.FiniteTimeEstimator(), faults=Faults(faults, seed=seed))


def events(r, source, name, channel=None):
    return [e for e in r.events() if e.source == source and e.name == name
            and (channel is None or e.channel == channel)]


def ticks(r, t_start, t_end):
    """Boolean mask of the logged ticks with ``t_start <= t <= t_end``."""
    return (r.t > t_start - DTC / 2) & (r.t < t_end + DTC / 2)


def assert_fault(r, fault: Fault, first: float, last: float, channel: int):
    """The spec is in the metadata and its injection in the log, from ``first`` to ``last``."""
    assert fault.to_dict() in r.metadata["faults"]["faults"]
    (e,) = events(r, "fault", fault.kind, channel)
    assert e.time == pytest.approx(first, abs=1e-9) and e.end == pytest.approx(last, abs=1e-9)
    assert np.isfinite(r.tau).all()


def assert_alarm(r, name: str, at: float, channel: int = 0) -> rg.sim.result.Event:
    """The first ``name`` alarm on ``channel`` is raised at ``at`` (to the tick)."""
    found = events(r, "alarm", name, channel)
    assert found, f"no {name} alarm on channel {channel}: {r.events()}"
    assert found[0].time == pytest.approx(at, abs=1e-9), found
    return found[0]


def test_no_faults_by_default_and_an_empty_list_changes_nothing():
    plain = rg.simulate(**KW, controller=rg.FeedbackLinearization(),
                        estimator=rg.FiniteTimeEstimator())
    assert plain.metadata["faults"] == NoFaults().to_dict()
    assert not plain.fault.any() and not plain.alarm.any() and plain.events() == []
    empty = run()
    np.testing.assert_array_equal(empty.log, plain.log)


# --- 1. sensor dropout ---------------------------------------------------------------------
def test_dropout_nan_samples_are_detected_and_the_guard_applies_zero_torque():
    f = Fault("dropout", 0.2, 0.02, channel=0)
    r = run(f)
    assert_fault(r, f, 0.2, 0.219, channel=0)
    win = ticks(r, 0.2, 0.219)
    assert np.isnan(r.y[win, 0]).all() and np.isfinite(r.y[~win, 0]).all()
    e = assert_alarm(r, "measurement_nonfinite", 0.2, channel=0)
    assert e.end == pytest.approx(0.219)
    # the controller's command is NaN; the plant receives zero instead, with an alarm
    assert np.isnan(r.tau_cmd[win]).all() and (r.tau[win] == 0.0).all()
    assert_alarm(r, "torque_nonfinite", 0.2, channel=0)
    assert_alarm(r, "torque_nonfinite", 0.2, channel=1)
    assert r.status == "ok"


def test_dropout_holding_the_last_value_is_detected_as_a_frozen_channel():
    f = Fault("hold", 0.2, 0.03, channel=2)
    r = run(f, monitor=FaultMonitor(frozen_ticks=10))
    assert_fault(r, f, 0.2, 0.229, channel=2)
    win = ticks(r, 0.2, 0.229)
    before = np.flatnonzero(win)[0] - 1
    assert (r.y[win, 2] == r.y[before, 2]).all() and np.ptp(r.qd[win, 0]) > 0
    # flagged at the 10th repeated sample: 9 ticks after the hold started
    assert_alarm(r, "measurement_frozen", 0.2 + 9 * DTC, channel=2)


# --- 2. encoder spikes ---------------------------------------------------------------------
def test_an_encoder_spike_is_a_jump_detected_at_its_tick_and_a_small_one_is_not():
    f = Fault("spike", 0.25, DTC, channel=1, magnitude=0.2)
    r = run(f)
    assert_fault(r, f, 0.25, 0.25, channel=1)
    k = np.flatnonzero(ticks(r, 0.25, 0.25))[0]
    assert r.y[k, 1] - r.q[k, 1] == pytest.approx(0.2)
    assert r.metadata["monitor"]["max_step_q"] is None  # bound: qd_max * control_dt = 0.05
    e = assert_alarm(r, "measurement_jump", 0.25, channel=1)
    assert e.end == pytest.approx(0.251)  # the jump, and the jump back
    small = run(Fault("spike", 0.25, DTC, channel=1, magnitude=0.01))
    assert small.fault.any() and not small.alarm.any()


# --- 3. stuck sensor -----------------------------------------------------------------------
def test_a_stuck_sensor_is_frozen_from_its_start_and_flagged_after_frozen_ticks():
    f = Fault("hold", 0.2, channel=0)  # endless
    r = run(f)
    assert_fault(r, f, 0.2, r.t[-1], channel=0)
    assert np.ptp(r.y[r.t >= 0.2 - DTC / 2, 0]) == 0.0 and np.ptp(r.q[r.t >= 0.2, 0]) > 0
    assert_alarm(r, "measurement_frozen", 0.2 + 99 * DTC, channel=0)  # default 100 ticks


# --- 4. actuator saturation and torque drop-out ----------------------------------------------
def test_actuator_saturation_clips_the_applied_torque_and_is_detected():
    f = Fault("saturation", 0.1, 0.1, magnitude=0.05)
    r = run(f)
    assert_fault(r, f, 0.1, 0.199, channel=0)
    win = ticks(r, 0.1, 0.199)
    assert np.abs(r.tau[win]).max() <= 0.05 and np.abs(r.tau_cmd[win]).max() > 0.05
    clipped = win & (np.abs(r.tau_cmd[:, 0]) > 0.05)
    assert_alarm(r, "torque_mismatch", r.t[clipped][0], channel=0)
    assert (r.alarm[clipped] != 0).all() and not r.alarm[~win].any()


def test_a_torque_dropout_applies_zero_and_is_detected():
    f = Fault("torque_dropout", 0.3, 0.02, channel=1)
    r = run(f)
    assert_fault(r, f, 0.3, 0.319, channel=1)
    win = ticks(r, 0.3, 0.319)
    assert (r.tau[win, 1] == 0.0).all() and (r.tau[win, 0] == r.tau_cmd[win, 0]).all()
    e = assert_alarm(r, "torque_mismatch", 0.3, channel=1)
    assert e.end == pytest.approx(0.319)


# --- 5. control-period overrun and jitter --------------------------------------------------
def test_an_overrun_applies_the_torque_k_ticks_late_and_is_detected():
    f = Fault("delay", 0.2, 0.05, magnitude=3)
    r = run(f)
    assert_fault(r, f, 0.2, 0.249, channel=0)
    k = np.flatnonzero(ticks(r, 0.2, 0.249))
    np.testing.assert_array_equal(r.tau[k], r.tau_cmd[k - 3])
    e = assert_alarm(r, "torque_late", 0.2)
    assert e.end == pytest.approx(0.249)


def test_jitter_delays_are_seeded_random_and_detected_when_late():
    f = Fault("jitter", 0.2, 0.1, magnitude=2)
    r, again, other = run(f, seed=1), run(f, seed=1), run(f, seed=2)
    assert_fault(r, f, 0.2, 0.299, channel=0)
    np.testing.assert_array_equal(r.log, again.log)
    assert not np.array_equal(r.tau, other.tau)
    k = np.flatnonzero(ticks(r, 0.2, 0.299))
    # each tick applies the command of 0, 1 or 2 ticks earlier, all three occur
    lag = [next(j for j in range(3) if np.array_equal(r.tau[i], r.tau_cmd[i - j])) for i in k]
    assert set(lag) == {0, 1, 2}
    late = r.alarm[k] != 0
    np.testing.assert_array_equal(late, np.array(lag) > 0)
    assert_alarm(r, "torque_late", r.t[k][late][0])


# --- 6. a GP (compensation) returning NaN or a huge value --------------------------------------
def test_a_nan_compensation_is_detected_and_never_reaches_the_plant():
    f = Fault("compensation", 0.3, 0.01, channel=0, magnitude=math.nan)
    r = run(f)
    assert_fault(r, f, 0.3, 0.309, channel=0)
    assert_alarm(r, "compensation_nonfinite", 0.3, channel=0)
    assert_alarm(r, "torque_nonfinite", 0.3, channel=0)
    assert (r.tau[ticks(r, 0.3, 0.309)] == 0.0).all()


def test_a_huge_compensation_is_detected_and_the_torque_limit_holds():
    f = Fault("compensation", 0.3, 0.01, channel=1, magnitude=1e9)
    r = run(f, torque_limit=20.0)
    assert_fault(r, f, 0.3, 0.309, channel=1)
    e = assert_alarm(r, "compensation_huge", 0.3, channel=1)
    assert e.end == pytest.approx(0.309)
    assert np.abs(r.tau).max() <= 20.0 and r.flag[ticks(r, 0.3, 0.309)].all()


# --- 7. an estimator driven unstable ------------------------------------------------------
def test_estimator_gains_beyond_the_euler_limit_are_refused_before_the_run():
    with pytest.raises(ValueError, match=r"kd"):
        rg.simulate(**{**KW, "control_dt": 0.01}, controller=rg.FeedbackLinearization(),
                    estimator=rg.FiniteTimeEstimator(kd=250.0), faults=Faults())


def test_an_estimator_blow_up_at_run_time_is_detected():
    nan = Fault("estimate", 0.2, DTC, channel=0, magnitude=math.nan)
    huge = Fault("estimate", 0.3, 0.005, channel=1, magnitude=1e6)
    r = run(nan, huge)
    assert_fault(r, nan, 0.2, 0.2, channel=0)
    assert_fault(r, huge, 0.3, 0.304, channel=1)
    # a NaN fed back into the FTE's state stays: the estimate is lost from then on
    e = assert_alarm(r, "estimate_nonfinite", 0.2, channel=0)
    assert e.end == pytest.approx(r.t[-1]) and np.isnan(r.h_hat[-1, 0])
    assert_alarm(r, "estimate_huge", 0.3, channel=1)
    assert r.status == "ok"  # with compensation "none" the controller does not use it


# --- 8. numerical divergence ---------------------------------------------------------------
def test_a_torque_spike_that_throws_the_robot_out_stops_the_run_with_time_and_cause():
    f = Fault("torque_spike", 0.2, DTC, channel=0, magnitude=5e4)
    with pytest.raises(rg.SimulationDiverged, match=r"at t = 0\.201 s: the state left") as info:
        run(f)
    exc = info.value
    r = exc.result
    assert exc.time == pytest.approx(0.201) and r.status == "diverged"
    assert r.metadata["stop"]["cause"] == "joint_limits"
    assert_fault(r, f, 0.2, 0.2, channel=0)
    assert_alarm(r, "torque_mismatch", 0.2, channel=0)
    last = r.events()[-1]
    assert (last.source, last.name, last.time) == ("stop", "joint_limits", pytest.approx(0.201))


# --- the component and its record ----------------------------------------------------------
def test_faults_combine_are_logged_every_log_every_ticks_and_survive_a_round_trip(tmp_path):
    specs = [Fault("spike", 0.1, DTC, channel=0, magnitude=0.3),
             {"kind": "torque_dropout", "start": 0.2, "duration": 0.01}]
    r = run(*specs, log_every=10)
    # the one-tick spike at 0.1 is reported by the row logged at 0.1 (ticks 0.091 .. 0.1)
    assert [(e.source, e.name, e.channel, e.time) for e in r.events()][:2] == [
        ("fault", "spike", 0, pytest.approx(0.1)), ("alarm", "measurement_jump", 0,
                                                     pytest.approx(0.1))]
    assert {e.name for e in r.events()} >= {"spike", "torque_dropout", "torque_mismatch"}
    back = rg.SimulationResult.load(r.save(tmp_path / "r.npz"))
    assert back.events() == r.events() and back.metadata["faults"] == r.metadata["faults"]


def test_a_version_1_file_loads_with_empty_fault_columns(tmp_path):
    from rehabgp._io import save_container

    r = run(Fault("spike", 0.1, DTC, channel=0, magnitude=0.3))
    v1 = rg.SimulationResult.columns.index("fault")  # the columns a version-1 file has
    old = save_container(tmp_path / "v1.npz", "rehabgp.simulation", 1, r.metadata,
                         {"log": r.log[:, :v1]})
    back = rg.SimulationResult.load(old)
    np.testing.assert_array_equal(back.log[:, :v1], r.log[:, :v1])
    assert back.events() == []
    np.testing.assert_array_equal(back.h_true, r.h)  # what a version-1 file took for the truth


def test_a_fault_injector_can_be_swapped_in_mid_run():
    sim = rg.Simulation(**KW, controller=rg.FeedbackLinearization(),
                        estimator=rg.FiniteTimeEstimator(), faults=Faults())
    sim.advance(0.2)
    sim.replace("faults", Faults([Fault("torque_dropout", 0.25, 0.01)]))
    sim.advance()
    first = sim.result().events()[0]
    assert (first.name, first.time) == ("torque_dropout", pytest.approx(0.25))


@pytest.mark.parametrize(("spec", "message"), [
    (dict(kind="bogus", start=0.0), r"kind must be one of 'dropout'"),
    (dict(kind="spike", start=0.0, channel=4, magnitude=1.0),
     r"channel must be in 0\.\.3 for a 'spike' fault \(the measurement\), got 4"),
    (dict(kind="saturation", start=0.0, channel=2, magnitude=1.0),
     r"channel must be in 0\.\.1 for a 'saturation'"),
    (dict(kind="delay", start=0.0, channel=0, magnitude=2), r"channel must be None"),
    (dict(kind="delay", start=0.0, magnitude=2.5), r"magnitude must be an integer"),
    (dict(kind="jitter", start=0.0, magnitude=0), r"magnitude must be >= 1, got 0"),
    (dict(kind="spike", start=0.0), r"magnitude is required for a 'spike' fault \(the offset"),
    (dict(kind="dropout", start=0.0, magnitude=1.0), r"magnitude must be None for a 'dropout'"),
    (dict(kind="saturation", start=0.0, magnitude=-1.0), r"magnitude must be >= 0\.0"),
    (dict(kind="hold", start=0.0, duration=0.0), r"duration must be > 0\.0, got 0\.0"),
    (dict(kind="hold", start=math.nan), r"start must be finite"),
])
def test_fault_specs_are_validated_naming_the_field(spec, message):
    with pytest.raises((ValueError, TypeError), match=message):
        Fault(**spec)
    with pytest.raises((ValueError, TypeError), match=r"faults\[1\]: " + message):
        Faults([Fault("hold", 0.0), spec])


def test_faults_and_monitor_arguments_are_checked():
    with pytest.raises(ValueError, match=r"faults\[0\]: unknown field\(s\) \['when'\]"):
        Faults([{"kind": "hold", "start": 0.0, "when": 1}])
    with pytest.raises(TypeError, match=r"faults\[0\]: must be a Fault or a dict, got 42"):
        Faults([42])
    with pytest.raises(ValueError, match=r"seed must be >= 0"):
        Faults(seed=-1)
    with pytest.raises(ValueError, match=r"frozen_ticks must be >= 1, got 0"):
        FaultMonitor(frozen_ticks=0)
    with pytest.raises(TypeError, match=r"faults must be a FaultInjector"):
        rg.simulate(0.01, 1e-3, faults=[Fault("hold", 0.0)])
    with pytest.raises(TypeError, match=r"monitor must be a Monitor \(for example FaultMonitor\)"):
        rg.simulate(0.01, 1e-3, monitor={"frozen_ticks": 3})
    assert len(FAULT_KINDS) * 4 <= 53 and len(ALARMS) * 4 <= 53  # exact in a float64 column


@pytest.mark.slow
def test_the_python_driver_injects_and_detects_the_same():
    import warnings

    from rehabgp.dynamics import PythonDynamicsWarning

    specs = (Fault("dropout", 0.1, 0.01, channel=0), Fault("jitter", 0.2, 0.05, magnitude=2),
             Fault("saturation", 0.3, 0.05, magnitude=0.05))
    scen = rg.make_scenario("eq35", rg.RobotParams.default())
    compiled = run(*specs, seed=3)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", PythonDynamicsWarning)
        python = run(*specs, seed=3, dynamics=lambda t, q, qd: scen(t, q, qd))
    assert python.metadata["loop"] == "python"
    np.testing.assert_allclose(python.log, compiled.log, rtol=1e-9, atol=1e-10)
    assert python.events() == compiled.events()
