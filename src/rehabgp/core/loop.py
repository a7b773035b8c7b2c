"""The closed loop of :func:`rehabgp.simulate`, written once.

One control tick (measure, estimate, compensate, command, supervise, actuate, monitor, update
the estimator) is :func:`control_tick`; :func:`finish_tick` then takes the plant's own
acceleration at the tick's start, turns it into the true unknown dynamics ``h_true`` (everything
the nominal model lacks) and records and samples the tick. :func:`run_chunk` strings ticks
together with the analytic plant's integrator without returning to Python; the Python driver of
:mod:`rehabgp.sim.runner` calls the same :func:`control_tick`, :func:`finish_tick`,
:func:`tick_time` and :func:`check_state` around a plant that cannot be compiled (MuJoCo, or a
``Plant`` with its own ``advance``, whose ``last_qdd`` it passes), so both paths compute the same
thing.

This module is a template. The names bound to ``None`` below are the component kernels
(:mod:`rehabgp.core.components`); :func:`rehabgp.core.compose.compose_loop` copies this source
into a generated module for each combination of kernels, binds them there, and numba compiles
and caches that module on disk, so every combination (a user's included) is specialised and
inlined like a built-in, and a second process loads it from the cache.

The per-tick functions are inlined at numba's IR level (``inline="always"``): the loop then
reads the workspace fields once instead of taking a reference count on every field at every
call, which more than doubles the throughput; the Python driver calls cached ``py_*`` entry
points that inline the same functions.

Faults (:mod:`rehabgp.faults`) enter at four slots of the tick: the measurement after
the sensor model, the estimator's and the compensation's outputs, and the torque after the
supervisor. Whatever they do, the guard (:func:`_guard`) never lets a non-finite torque reach
the plant: it applies zero torque on that joint instead. Zero rather than the last finite
torque because it is the actuator's safe state (safe torque off): it needs no history that may
itself be stale or faulty, and it does not prolong a command whose inputs have failed; a
non-finite command typically persists as long as its cause (a dropped-out sensor, a NaN
estimator), and holding a torque open-loop for that long is the more dangerous choice. The
monitor, a component (:class:`~rehabgp.core.monitor.FaultMonitor`), then flags implausible
signals.

Data follows Pinocchio's split: ``m`` is the constant :class:`~rehabgp.core.workspace.LoopModel`
of the run and ``d`` the mutable :class:`~rehabgp.core.workspace.LoopData` workspace; ``p``
bundles the components' parameters (:class:`~rehabgp.core.workspace.LoopParams`).
"""

from __future__ import annotations

import math

import numpy as np
from numba import njit

from rehabgp.core.layout import (
    L_ALARM,
    L_AUX,
    L_FAULT,
    L_FLAG,
    L_H,
    L_HHAT,
    L_HTRUE,
    L_T,
    L_TAU,
    L_TAU_CMD,
    L_X,
    L_Y,
    SAMPLE_FIRST,
    SAMPLE_SIZE,
    SAMPLE_SOURCE,
)
from rehabgp.core.monitor import A_TAU_NONFINITE, fault_bit
from rehabgp.robot import kernels as K

# --- component kernels: bound per combination by rehabgp.core.compose -----------------------
dyn_h = None  # h(t, x, p, s) -> (h1, h2)
dyn_update = None  # update(t, x, p, s, dtc)
est_output = None  # output(t, y, mv, p, s, out)
est_update = None  # update(t, y, tau, mv, p, s, out, dtc)
comp_value = None  # value(t, y, est, h, p, s, out)
ctrl_torque = None  # torque(t, y, c, mv, p, s) -> (tau1, tau2)
sup_filter = None  # filter(t, y, tc1, tc2, est, c, p, s) -> (tau1, tau2, flag)
integ_step = None  # step(f, t, dt, q1, q2, qd1, qd2, tau1, tau2, a) -> state
flt_measure = None  # measure(t, k, y, p, s) -> code
flt_estimate = None  # estimate(t, k, est, p, s) -> code
flt_compensation = None  # compensation(t, k, c, p, s) -> code
flt_torque = None  # torque(t, k, tau1, tau2, p, s) -> (tau1, tau2, code, age)
mon_check = None  # check(t, y, est, c, ts1, ts2, tau1, tau2, late, tau_last, p, s) -> alarm

KERNEL_SLOTS = {
    ("dynamics", "h"): "dyn_h", ("dynamics", "update"): "dyn_update",
    ("estimator", "output"): "est_output", ("estimator", "update"): "est_update",
    ("compensation", "value"): "comp_value", ("controller", "torque"): "ctrl_torque",
    ("supervisor", "filter"): "sup_filter", ("integrator", "step"): "integ_step",
    ("faults", "measure"): "flt_measure", ("faults", "estimate"): "flt_estimate",
    ("faults", "compensation"): "flt_compensation", ("faults", "torque"): "flt_torque",
    ("monitor", "check"): "mon_check",
}

STATUS_OK, STATUS_NONFINITE, STATUS_LIMIT = 0, 1, 2


@njit(inline="always", error_model="numpy")
def _measure(x, std, res, z):  # pragma: no cover - compiled
    # z is a standard normal draw (ignored when std is zero)
    y = x + std * z
    return math.floor(y / res + 0.5) * res if res > 0.0 else y


@njit(inline="always", error_model="numpy")
def tick_time(m, d):  # pragma: no cover - compiled
    """Time of the next control tick: the one place where time stamps are computed."""
    return m.t0 + d.count[0].tick * m.nsub * m.dt


@njit(inline="always", error_model="numpy")
def deriv(t, q1, q2, qd1, qd2, tau1, tau2, a):  # pragma: no cover - compiled
    """State derivative of the analytic plant with the unknown dynamics (integrator's ``f``)."""
    mv, dp, ds, hx = a
    hx[0], hx[1], hx[2], hx[3] = q1, q2, qd1, qd2
    h1, h2 = dyn_h(t, hx, dp, ds)
    a1, a2 = K.acceleration(mv, q1, q2, qd1, qd2, tau1, tau2, h1, h2)
    return qd1, qd2, a1, a2


@njit(inline="always", error_model="numpy")
def advance_dynamics(t, m, d, dyn_p):  # pragma: no cover - compiled
    """The dynamics' once-per-tick update (memory such as fatigue or a reflex delay)."""
    dyn_update(t, d.x, dyn_p, d.dyn_s, m.nsub * m.dt)


@njit(inline="always", error_model="numpy")
def _record(m, d, fault, alarm):  # pragma: no cover - compiled
    c = d.count[0]
    row = d.row
    if row[L_FLAG] != 0.0:
        c.sat += 1
    c.fault |= fault
    c.alarm |= alarm
    if c.tick % m.log_every == 0 and c.rec < d.log.shape[0]:
        row[L_FAULT], row[L_ALARM] = c.fault, c.alarm
        d.log[c.rec, :] = row
        c.rec += 1
        c.fault, c.alarm = 0, 0
    every = m.sample_every
    if every > 0:
        acc = d.acc
        first = c.acc_n == 0
        for j in range(SAMPLE_SIZE):
            if not SAMPLE_FIRST[j]:
                acc[j] += row[SAMPLE_SOURCE[j]]
            elif first:  # kept as a sum so that the dump's division returns it
                acc[j] = row[SAMPLE_SOURCE[j]] * every
        c.acc_n += 1
        if c.acc_n == every:
            if c.samp < d.samples.shape[0]:
                for j in range(SAMPLE_SIZE):
                    d.samples[c.samp, j] = acc[j] / every
                c.samp += 1
            for j in range(SAMPLE_SIZE):
                acc[j] = 0.0
            c.acc_n = 0
    c.tick += 1


@njit(inline="always", error_model="numpy")
def _guard(tau1, tau2):  # pragma: no cover - compiled
    """The torque the plant may receive: a non-finite joint torque becomes zero (alarmed)."""
    alarm = np.int64(0)
    if not math.isfinite(tau1):
        tau1 = 0.0
        alarm |= fault_bit(A_TAU_NONFINITE, 0)
    if not math.isfinite(tau2):
        tau2 = 0.0
        alarm |= fault_bit(A_TAU_NONFINITE, 1)
    return tau1, tau2, alarm


@njit(inline="always", error_model="numpy")
def control_tick(t, m, d, z, h1, h2, est_p, comp_p, ctrl_p, sup_p, flt_p,
                 mon_p):  # pragma: no cover - compiled
    """One control tick at time ``t`` with the scenario's unknown dynamics ``(h1, h2)`` at ``t``.

    ``z`` is the tick's row of standard normal draws (4), ``*_p`` the components' parameters
    (the fields of :class:`~rehabgp.core.workspace.LoopParams`, which :func:`run_chunk` takes
    out of the bundle once per chunk rather than at every tick). Fills ``d.row``, advances
    the estimator and returns the torque the plant receives (always finite) and the tick's
    fault and alarm masks, which :func:`finish_tick` records with the row. (Counting them there
    rather than here keeps the tick's counter updates in one place: split, the loop ran 20-30 %
    slower at a 10 kHz control rate.)
    """
    row, x, y = d.row, d.x, d.y
    k = d.count[0].tick
    row[L_T] = t
    for i in range(4):
        row[L_X + i] = x[i]
        y[i] = _measure(x[i], m.noise_std[i], m.resolution[i], z[i])
    fault = flt_measure(t, k, y, flt_p, d.flt_s)
    for i in range(4):
        row[L_Y + i] = y[i]
    d.h[0], d.h[1] = h1, h2
    row[L_H], row[L_H + 1] = h1, h2

    eo = d.est_out
    est_output(t, y, m.mv_nom, est_p, d.est_s, eo)
    fault |= flt_estimate(t, k, eo, flt_p, d.flt_s)
    row[L_HHAT], row[L_HHAT + 1], row[L_AUX], row[L_AUX + 1] = eo[0], eo[1], eo[2], eo[3]
    # the oracle's h: h_true of the previous tick (this tick's needs the acceleration it causes)
    comp_value(t, y, eo, d.h_true, comp_p, d.comp_s, d.comp_out)
    fault |= flt_compensation(t, k, d.comp_out, flt_p, d.flt_s)
    tc1, tc2 = ctrl_torque(t, y, d.comp_out, m.mv_nom, ctrl_p, d.ctrl_s)
    ts1, ts2, flag = sup_filter(t, y, tc1, tc2, eo, d.comp_out, sup_p, d.sup_s)
    ta1, ta2, fault_tau, late = flt_torque(t, k, ts1, ts2, flt_p, d.flt_s)
    tau1, tau2, alarm = _guard(ta1, ta2)
    # the monitor sees the torque applied before this tick's replaces it in d.tau
    alarm |= mon_check(t, y, eo, d.comp_out, ts1, ts2, tau1, tau2, late, d.tau, mon_p,
                       d.mon_s)
    d.tau[0], d.tau[1] = tau1, tau2
    row[L_TAU], row[L_TAU + 1], row[L_TAU_CMD], row[L_TAU_CMD + 1] = tau1, tau2, tc1, tc2
    row[L_FLAG] = flag
    est_update(t, y, d.tau, m.mv_nom, est_p, d.est_s, eo, m.nsub * m.dt)
    return tau1, tau2, fault | fault_tau, alarm


@njit(inline="always", error_model="numpy")
def finish_tick(m, d, qdd1, qdd2, fault, alarm):  # pragma: no cover - compiled
    """Record and sample the tick that :func:`control_tick` filled, with ``h_true`` and the
    tick's ``fault`` and ``alarm`` masks.

    ``(qdd1, qdd2)`` is the plant's own acceleration at the tick's start (its state, the torque
    it received, the tick's time); ``h_true = qdd - p(x) - M(q)^-1 tau`` with p and M of the
    nominal model, i.e. the plant's acceleration minus the one the nominal model predicts. A
    plant that reports no acceleration (NaN) leaves the scenario's h of the tick instead.
    """
    row = d.row
    if math.isfinite(qdd1) and math.isfinite(qdd2):
        a1, a2 = K.acceleration(m.mv_nom, row[L_X], row[L_X + 1], row[L_X + 2], row[L_X + 3],
                                row[L_TAU], row[L_TAU + 1], 0.0, 0.0)
        h1, h2 = qdd1 - a1, qdd2 - a2
    else:
        h1, h2 = row[L_H], row[L_H + 1]
    d.h_true[0], d.h_true[1] = h1, h2
    row[L_HTRUE], row[L_HTRUE + 1] = h1, h2
    _record(m, d, fault, alarm)


@njit(inline="always", error_model="numpy")
def check_state(m, d):  # pragma: no cover - compiled
    """Status of the true state: ok, non-finite, or outside the joint limits."""
    x = d.x
    for i in range(4):
        if not math.isfinite(x[i]):
            return STATUS_NONFINITE
    for i in range(2):
        q, qd = x[i], x[2 + i]
        if q < m.q_min[i] or q > m.q_max[i] or abs(qd) > m.qd_max[i]:
            return STATUS_LIMIT
    return STATUS_OK


# --- entry points of the Python driver: cached, each inlining the one implementation above --
@njit(cache=True, error_model="numpy")
def py_tick_time(m, d):  # pragma: no cover - compiled
    """:func:`tick_time` for the Python driver."""
    return tick_time(m, d)


@njit(cache=True, error_model="numpy")
def py_control_tick(t, m, d, z, h1, h2, p):  # pragma: no cover - compiled
    """:func:`control_tick` for the Python driver, with the parameters' bundle ``p``."""
    return control_tick(t, m, d, z, h1, h2, p.estimator, p.compensation, p.controller,
                        p.supervisor, p.faults, p.monitor)


@njit(cache=True, error_model="numpy")
def py_finish_tick(m, d, qdd1, qdd2, fault, alarm):  # pragma: no cover - compiled
    """:func:`finish_tick` for the Python driver."""
    finish_tick(m, d, qdd1, qdd2, fault, alarm)


@njit(cache=True, error_model="numpy")
def py_advance_dynamics(t, m, d, dyn_p):  # pragma: no cover - compiled
    """:func:`advance_dynamics` for the Python driver."""
    advance_dynamics(t, m, d, dyn_p)


@njit(cache=True, error_model="numpy")
def py_check_state(m, d):  # pragma: no cover - compiled
    """:func:`check_state` for the Python driver."""
    return check_state(m, d)


@njit(cache=True, error_model="numpy")
def run_chunk(n_ticks, m, d, noise, p):  # pragma: no cover - compiled
    """Run ``n_ticks`` control ticks of the analytic plant; returns the status.

    On failure the offending state, reached at the end of the last tick, is left in ``d.x``.
    """
    dyn_p, est_p, comp_p, ctrl_p = p.dynamics, p.estimator, p.compensation, p.controller
    sup_p, flt_p, mon_p = p.supervisor, p.faults, p.monitor
    a = (m.mv_true, dyn_p, d.dyn_s, d.hx)
    x = d.x
    for k in range(n_ticks):
        step0 = d.count[0].tick * m.nsub
        t = tick_time(m, d)
        h1, h2 = dyn_h(t, x, dyn_p, d.dyn_s)
        z = noise[k] if m.noisy else noise[0]
        tau1, tau2, fault, alarm = control_tick(t, m, d, z, h1, h2, est_p, comp_p, ctrl_p,
                                                sup_p, flt_p, mon_p)
        advance_dynamics(t, m, d, dyn_p)
        x1, x2, x3, x4 = x[0], x[1], x[2], x[3]
        # the plant's acceleration at the tick's start: the integrator's first stage
        _, _, qdd1, qdd2 = deriv(t, x1, x2, x3, x4, tau1, tau2, a)
        finish_tick(m, d, qdd1, qdd2, fault, alarm)
        for i in range(m.nsub):
            ts = m.t0 + (step0 + i) * m.dt
            x1, x2, x3, x4 = integ_step(deriv, ts, m.dt, x1, x2, x3, x4, tau1, tau2, a)
        x[0], x[1], x[2], x[3] = x1, x2, x3, x4
        status = check_state(m, d)
        if status != STATUS_OK:
            return status
    return STATUS_OK


def kernel_arguments(m, d, p) -> dict:
    """Arguments of the types the loop passes to each kernel, by ``(kind, kernel)`` (to type a
    kernel alone when the loop does not compile; the integrator's ``step`` is left out)."""
    t, k, dtc, y, tau = 0.0, 0, m.nsub * m.dt, d.y, d.tau
    eo, co = d.est_out, d.comp_out
    return {
        ("dynamics", "h"): (t, d.x, p.dynamics, d.dyn_s),
        ("dynamics", "update"): (t, d.x, p.dynamics, d.dyn_s, dtc),
        ("estimator", "output"): (t, y, m.mv_nom, p.estimator, d.est_s, eo),
        ("estimator", "update"): (t, y, tau, m.mv_nom, p.estimator, d.est_s, eo, dtc),
        ("compensation", "value"): (t, y, eo, d.h_true, p.compensation, d.comp_s, co),
        ("controller", "torque"): (t, y, co, m.mv_nom, p.controller, d.ctrl_s),
        ("supervisor", "filter"): (t, y, 0.0, 0.0, eo, co, p.supervisor, d.sup_s),
        ("faults", "measure"): (t, k, y, p.faults, d.flt_s),
        ("faults", "estimate"): (t, k, eo, p.faults, d.flt_s),
        ("faults", "compensation"): (t, k, co, p.faults, d.flt_s),
        ("faults", "torque"): (t, k, 0.0, 0.0, p.faults, d.flt_s),
        ("monitor", "check"): (t, y, eo, co, 0.0, 0.0, 0.0, 0.0, k, tau, p.monitor, d.mon_s),
    }
