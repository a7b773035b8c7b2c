"""Safety supervisor: limits hold with a reference that leaves the range of motion and an
overshooting controller, in every compensation mode; soft stops on a NaN and an unsure
compensation; the events table."""

from __future__ import annotations

import math

import numpy as np
import pytest
from numba import njit

import rehabgp as rg
from rehabgp.core.components import Compensation
from rehabgp.dynamics import patient
from rehabgp.safety import (
    FLAG_ROM,
    FLAG_STOP_NONFINITE,
    FLAG_STOP_UNCERTAIN,
    FLAG_TORQUE,
    SafetySupervisor,
    safety_events,
    safety_summary,
)

P = rg.RobotParams.default()
#: leaves the range of motion of both joints, with an underdamped (overshooting) controller
OUT_OF_RANGE = rg.MultiSine(amplitude=[1.2, 1.4], omega=[2.0, 2.5], offset=(0.0, -1.0))
T = 3.0
#: a spastic knee on a reclined seat (hip flexed 45 deg at q1 = 0)
PATIENT = patient(P, passive={"hip_offset_deg": 45.0})


def _small_gp():
    rng = np.random.default_rng(0)
    X = np.column_stack([np.linspace(0, T, 30), rng.uniform(-1, 1, 30), rng.uniform(-2, 0, 30)])
    Y = np.column_stack([np.sin(X[:, 0]), 0.5 * np.cos(X[:, 0])])
    return rg.UniversalKriging(n_restarts=0, random_state=0).fit(X, Y)


def _run(comp, sup, ref=OUT_OF_RANGE, T=T):
    ctrl = rg.FeedbackLinearization(k1=400.0, k2=8.0, reference=ref, compensation=comp,
                                    gp=_small_gp() if comp == "gp" else None)
    return rg.simulate(T, 1e-4, dynamics=PATIENT, controller=ctrl,
                       estimator=rg.FiniteTimeEstimator(kd=20, nu=60, eps=5), supervisor=sup,
                       q0=ref(0.0)[0], qd0=ref(0.0)[1], log_every=1)


@pytest.mark.parametrize("comp", ["none", "estimate", "oracle", "gp"])
def test_limits_hold_in_every_compensation_mode(comp):
    sup = SafetySupervisor()
    res = _run(comp, sup)
    for i in range(2):
        assert res.q[:, i].max() <= sup.q_max[i], (comp, i, res.q[:, i].max())
        assert res.q[:, i].min() >= sup.q_min[i], (comp, i, res.q[:, i].min())
        # the reference asks for more than the range: the guard did the work near the end
        assert res.q[:, i].max() > sup.q_max[i] - 2 * sup.margin[i]
    assert np.all(np.abs(res.tau) <= sup.tau_max + 1e-12)
    step = np.abs(np.diff(res.tau, axis=0))
    assert np.all(step <= sup.tau_rate_max * res.control_dt + 1e-9)
    assert np.all(np.abs(res.qd) <= sup.qd_max * 1.25)
    summary = safety_summary(res)
    assert summary["events"].get("range_of_motion_joint2", 0) >= 1
    assert summary["n_interventions"] == len(safety_events(res))


def test_without_the_supervisor_the_same_run_leaves_the_range():
    res = _run("oracle", None)
    assert res.q[:, 1].max() > 0.2 and res.q[:, 1].min() < -2.2


@njit
def _nan_later(t, y, est, h, p, s, out):  # pragma: no cover - compiled
    bad = t >= p[0]
    out[0] = math.nan if bad else 0.0
    out[1] = 0.0
    out[2], out[3] = math.nan, math.nan


@njit
def _unsure_later(t, y, est, h, p, s, out):  # pragma: no cover - compiled
    out[0], out[1] = 0.0, 0.0
    out[2] = out[3] = p[1] if t >= p[0] else 0.01


class _Faulty(Compensation):
    def __init__(self, kernel, t_fault, std=0.0):
        self.kernel, self.t_fault, self.std = kernel, t_fault, std

    def kernels(self):
        return {"value": self.kernel}

    def params(self, ctx=None):
        return np.array([self.t_fault, self.std])


CALM = rg.MultiSine(amplitude=[0.1, 0.2], omega=1.0, offset=(0.0, -1.0))


@pytest.mark.parametrize("mode", ["hold", "zero"])
def test_nan_compensation_gives_a_soft_stop_never_a_nan_torque(mode):
    sup = SafetySupervisor(stop_mode=mode, stop_time=0.4)
    res = _run(_Faulty(_nan_later, 0.5), sup, ref=CALM, T=1.5)
    assert np.all(np.isfinite(res.tau))
    flag = res.flag.astype(int)
    stopped = (flag & FLAG_STOP_NONFINITE) != 0
    assert not stopped[res.t < 0.5].any() and stopped[res.t >= 0.5].all()
    # the command is NaN, the applied torque ramps from its value at the fault
    assert np.isnan(res.tau_cmd[res.t >= 0.5]).all()
    k = np.searchsorted(res.t, 0.5)
    np.testing.assert_allclose(res.tau[k], res.tau[k - 1], atol=5.0)
    # after the ramp: the stop torque, except where the range-of-motion guard (always on)
    # catches the leg
    guard = (flag & (FLAG_ROM[0] | FLAG_ROM[1] | 16 | 32 | FLAG_TORQUE | 2)) != 0
    late = (res.t >= 0.95) & ~guard
    assert late.sum() > 100
    assert np.all(res.q <= sup.q_max) and np.all(res.q >= sup.q_min)
    if mode == "zero":
        np.testing.assert_allclose(res.tau[late], 0.0, atol=1e-12)
    else:  # nominal gravity minus damping at the measured state
        hold = np.array([rg.KneeRobot(P).gravity(q) for q in res.q[late]])
        np.testing.assert_allclose(res.tau[late], hold - 5.0 * res.qd[late], atol=1e-6)
    events = safety_events(res)
    stop = [e for e in events if e["cause"] == "stop_nonfinite"]
    assert len(stop) == 1 and stop[0]["start"] == pytest.approx(0.5, abs=1e-3)


def test_unsure_compensation_stops_above_std_max():
    sup = SafetySupervisor(std_max=1.0)
    res = _run(_Faulty(_unsure_later, 0.3, std=10.0), sup, ref=CALM, T=0.6)
    flag = res.flag.astype(int)
    assert ((flag & FLAG_STOP_UNCERTAIN) != 0)[res.t >= 0.3].all()
    assert not ((flag & FLAG_STOP_UNCERTAIN) != 0)[res.t < 0.3].any()
    # without a threshold nothing happens
    res = _run(_Faulty(_unsure_later, 0.3, std=10.0), SafetySupervisor(), ref=CALM, T=0.6)
    assert not ((res.flag.astype(int) & FLAG_STOP_UNCERTAIN) != 0).any()


def test_events_table_values():
    sup = SafetySupervisor()
    res = _run("none", sup)
    events = safety_events(res)
    rom = [e for e in events if e["code"] == FLAG_ROM[1]]
    assert rom and all(sup.q_min[1] <= e["value"] <= sup.q_max[1] for e in rom)
    assert any(e["value"] > sup.q_max[1] - 2 * sup.margin[1] for e in rom)
    torque = [e for e in events if e["code"] == FLAG_TORQUE]
    assert torque and all(e["value"] > sup.tau_max.min() for e in torque)
    assert all(e["start"] <= e["end"] for e in events)


def test_validation_names_the_argument():
    with pytest.raises(ValueError, match="qd_max must be > 0"):
        SafetySupervisor(qd_max=0.0)
    with pytest.raises(ValueError, match="stop_mode must be one of"):
        SafetySupervisor(stop_mode="brake")
    with pytest.raises(ValueError, match="must exceed 2 \\* margin"):
        SafetySupervisor(q_min=-0.1, q_max=0.1, margin=0.1)
    with pytest.raises(ValueError, match="q_min must have shape"):
        SafetySupervisor(q_min=[1, 2, 3])
