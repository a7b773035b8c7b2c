"""The compiled closed-loop kernels of :func:`rehabgp.simulate`.

One control tick (measure, estimate, compensate, command, saturate, update the estimator) is
:func:`control_tick`; :func:`record_tick` logs it and feeds the integrate-and-dump sampler;
:func:`check_state` enforces the safety envelope. :func:`run_chunk` strings them together with
the analytic plant's integrator for a whole chunk of ticks without returning to Python. The
Python driver in :mod:`rehabgp.sim.simulate` uses the same three kernels around any other plant
or a custom unknown-dynamics callable, so both paths compute the same thing.

Configuration travels as an int array ``ic`` and a float array ``fc`` indexed by the constants
below, and the carried state as ``st`` (floats) and ``ist`` (counters).
"""

from __future__ import annotations

import math

from numba import njit

from rehabgp.control.feedback_linearization import fl_torque
from rehabgp.estimators.fte import fte_output
from rehabgp.gp.fast import predict_mean_point
from rehabgp.robot import kernels as K

# --- integer configuration ---
IC_HCODE = 0  # built-in scenario code (compiled path only)
IC_METHOD = 1  # 0 euler, 1 rk4
IC_NSUB = 2  # integration steps per control tick
IC_CTRL = 3  # 0 zero torque, 1 feedback linearisation
IC_COMP = 4  # 0 none, 1 fte, 2 gp, 3 oracle
IC_EST = 5  # 1 when the estimator runs
IC_VARIANT = 6  # estimator variant code
IC_LOG_EVERY = 7  # record every this many ticks
IC_SAMPLE_EVERY = 8  # ticks per integrate-and-dump window, 0 = no sampler
IC_NOISE = 9  # 1 when noise rows are supplied
IC_TREND = 10  # GP trend code
IC_SIZE = 11

# --- float configuration ---
FC_DT = 0
FC_T0 = 1
FC_KD, FC_NU, FC_EPS, FC_EXPO, FC_DELTA = 2, 3, 4, 5, 6
FC_K1, FC_K2 = 7, 8
FC_TAUMAX = 9  # 2 entries
FC_QMIN = 11  # 2 entries
FC_QMAX = 13  # 2 entries
FC_QDMAX = 15  # 2 entries
FC_STD = 17  # 4 entries: noise std of q1, q2, qd1, qd2
FC_RES = 21  # 4 entries: quantisation steps
FC_SIZE = 25

# --- carried float state ---
ST_X = 0  # 4 entries: true state
ST_XI = 4  # 2 entries: estimator state
ST_ACC = 6  # SAMPLE_COLS sums of the current sampling window
ST_SIZE = 15

# --- counters ---
IS_TICK, IS_REC, IS_SAMP, IS_ACC_N, IS_SAT, IS_STATUS = 0, 1, 2, 3, 4, 5
IS_SIZE = 6

STATUS_OK, STATUS_NONFINITE, STATUS_LIMIT = 0, 1, 2

# --- log columns ---
LOG_COLUMNS = (
    "t", "q1", "q2", "qd1", "qd2", "y_q1", "y_q2", "y_qd1", "y_qd2", "tau1", "tau2",
    "tau_cmd1", "tau_cmd2", "h1", "h2", "h_hat1", "h_hat2", "psi1", "psi2", "saturated",
)
L_T, L_X, L_Y, L_TAU, L_TAU_CMD, L_H, L_HHAT, L_PSI, L_SAT = 0, 1, 5, 9, 11, 13, 15, 17, 19
LOG_SIZE = 20

# --- integrate-and-dump sample columns: window averages ---
SAMPLE_COLUMNS = ("t", "y_q1", "y_q2", "y_qd1", "y_qd2", "h_hat1", "h_hat2", "h1", "h2")
SAMPLE_SIZE = 9
# log columns averaged into each sample column, in order
_SAMPLE_SOURCE = (L_T, L_Y, L_Y + 1, L_Y + 2, L_Y + 3, L_HHAT, L_HHAT + 1, L_H, L_H + 1)


@njit(cache=True)
def _measure(x, std, res, z):
    # z is a standard normal draw (ignored when std is zero)
    y = x + std * z
    return math.floor(y / res + 0.5) * res if res > 0.0 else y


@njit(cache=True)
def control_tick(t, st, ic, fc, noise, h1, h2, mv_nom, ref, gp_feat, gp_z, gp_out,
                 Xs, x_shift, x_scale, omega, alpha, beta, y_shift, y_scale, row):
    """One control tick at time ``t`` with the true unknown dynamics ``(h1, h2)`` at ``t``.

    Fills ``row`` (a log row) and advances the estimator state in ``st``; returns the applied
    torque. ``noise`` is the tick's row of standard normal draws (length 4).
    """
    x = st[ST_X:ST_X + 4]
    row[L_T] = t
    for i in range(4):
        row[L_X + i] = x[i]
        row[L_Y + i] = _measure(x[i], fc[FC_STD + i], fc[FC_RES + i], noise[i])
    yq1, yq2, yqd1, yqd2 = row[L_Y], row[L_Y + 1], row[L_Y + 2], row[L_Y + 3]
    row[L_H], row[L_H + 1] = h1, h2

    hh1, hh2, ps1, ps2, p1, p2 = math.nan, math.nan, math.nan, math.nan, 0.0, 0.0
    if ic[IC_EST] == 1:
        hh1, hh2, ps1, ps2, p1, p2 = fte_output(
            mv_nom, st[ST_XI], st[ST_XI + 1], yq1, yq2, yqd1, yqd2, fc[FC_KD], fc[FC_NU],
            fc[FC_EPS], fc[FC_EXPO], fc[FC_DELTA], ic[IC_VARIANT])
    row[L_HHAT], row[L_HHAT + 1], row[L_PSI], row[L_PSI + 1] = hh1, hh2, ps1, ps2

    comp, c1, c2 = ic[IC_COMP], 0.0, 0.0
    if comp == 1:
        c1, c2 = hh1, hh2
    elif comp == 2:
        for j in range(gp_feat.shape[0]):
            gp_z[j] = t if gp_feat[j] == 0 else row[L_Y + gp_feat[j] - 1]
        predict_mean_point(gp_z, Xs, x_shift, x_scale, omega, alpha, beta, ic[IC_TREND],
                           y_shift, y_scale, gp_out)
        c1, c2 = gp_out[0], gp_out[1]
    elif comp == 3:
        c1, c2 = h1, h2

    tc1, tc2 = 0.0, 0.0
    if ic[IC_CTRL] == 1:
        tc1, tc2 = fl_torque(mv_nom, ref, fc[FC_K1], fc[FC_K2], t, yq1, yq2, yqd1, yqd2, c1, c2)
    lim1, lim2 = fc[FC_TAUMAX], fc[FC_TAUMAX + 1]
    tau1, tau2 = min(max(tc1, -lim1), lim1), min(max(tc2, -lim2), lim2)
    row[L_TAU], row[L_TAU + 1], row[L_TAU_CMD], row[L_TAU_CMD + 1] = tau1, tau2, tc1, tc2
    row[L_SAT] = 1.0 if (tau1 != tc1 or tau2 != tc2) else 0.0

    if ic[IC_EST] == 1:
        # xi' = hhat + p + M^-1 tau for both variants, explicit Euler at the control rate
        dtc = fc[FC_DT] * ic[IC_NSUB]
        m1, m2 = K.solve_mass(mv_nom, yq2, tau1, tau2)
        st[ST_XI] += dtc * (hh1 + p1 + m1)
        st[ST_XI + 1] += dtc * (hh2 + p2 + m2)
    return tau1, tau2


@njit(cache=True)
def record_tick(row, st, ist, ic, log, samples):
    """Log ``row`` if this tick is due and accumulate it into the sampling window."""
    tick = ist[IS_TICK]
    if row[L_SAT] > 0.0:
        ist[IS_SAT] += 1
    if tick % ic[IC_LOG_EVERY] == 0 and ist[IS_REC] < log.shape[0]:
        log[ist[IS_REC], :] = row
        ist[IS_REC] += 1
    every = ic[IC_SAMPLE_EVERY]
    if every > 0:
        for j in range(SAMPLE_SIZE):
            st[ST_ACC + j] += row[_SAMPLE_SOURCE[j]]
        ist[IS_ACC_N] += 1
        if ist[IS_ACC_N] == every:
            if ist[IS_SAMP] < samples.shape[0]:
                for j in range(SAMPLE_SIZE):
                    samples[ist[IS_SAMP], j] = st[ST_ACC + j] / every
                ist[IS_SAMP] += 1
            for j in range(SAMPLE_SIZE):
                st[ST_ACC + j] = 0.0
            ist[IS_ACC_N] = 0
    ist[IS_TICK] = tick + 1


@njit(cache=True)
def check_state(st, fc):
    """Status of the true state: ok, non-finite, or outside the joint limits."""
    for i in range(4):
        if not math.isfinite(st[ST_X + i]):
            return STATUS_NONFINITE
    for i in range(2):
        q, qd = st[ST_X + i], st[ST_X + 2 + i]
        if q < fc[FC_QMIN + i] or q > fc[FC_QMAX + i] or abs(qd) > fc[FC_QDMAX + i]:
            return STATUS_LIMIT
    return STATUS_OK


@njit(cache=True)
def run_chunk(n_ticks, st, ist, ic, fc, noise, mv_true, hc, mv_nom, ref, gp_feat, gp_z,
              gp_out, Xs, x_shift, x_scale, omega, alpha, beta, y_shift, y_scale, row, log,
              samples):
    """Run ``n_ticks`` control ticks of the analytic plant with a built-in scenario.

    Returns the status; on failure the offending state, reached at the end of tick
    ``ist[IS_TICK] - 1``, is left in ``st``.
    """
    dt, nsub, hcode, rk4 = fc[FC_DT], ic[IC_NSUB], ic[IC_HCODE], ic[IC_METHOD] == 1
    use_noise = ic[IC_NOISE] == 1
    for k in range(n_ticks):
        step0 = ist[IS_TICK] * nsub
        t = fc[FC_T0] + step0 * dt
        x1, x2, x3, x4 = st[0], st[1], st[2], st[3]
        h1, h2 = K.unknown_dynamics(hcode, hc, mv_true, t, x1, x2, x3, x4)
        nrow = noise[k] if use_noise else noise[0]
        tau1, tau2 = control_tick(t, st, ic, fc, nrow, h1, h2, mv_nom, ref, gp_feat, gp_z,
                                  gp_out, Xs, x_shift, x_scale, omega, alpha, beta, y_shift,
                                  y_scale, row)
        record_tick(row, st, ist, ic, log, samples)
        for i in range(nsub):
            ts = fc[FC_T0] + (step0 + i) * dt
            if rk4:
                x1, x2, x3, x4 = K.rk4_step(mv_true, hcode, hc, ts, dt, x1, x2, x3, x4,
                                            tau1, tau2)
            else:
                x1, x2, x3, x4 = K.euler_step(mv_true, hcode, hc, ts, dt, x1, x2, x3, x4,
                                              tau1, tau2)
        st[0], st[1], st[2], st[3] = x1, x2, x3, x4
        status = check_state(st, fc)
        if status != STATUS_OK:
            ist[IS_STATUS] = status
            return status
    return STATUS_OK
