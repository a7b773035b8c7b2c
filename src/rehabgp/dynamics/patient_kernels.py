"""Compiled kernels of the knee-patient model (SPEC section 9); see :mod:`rehabgp.dynamics.patient`.

Conventions of every kernel here: robot joint angles ``q1`` (thigh from the horizontal) and
``q2`` (knee, relative to the thigh; 0 = knee fully extended, negative = flexed), joint torques in
N m positive in the direction of increasing ``q`` (``tau2 > 0`` extends the knee). The
physiological angles of the sources are derived from them: knee flexion ``phi_K = -q2`` and hip
flexion ``phi_H = hip_offset + q1`` (a seated patient, trunk upright: ``hip_offset = 90 deg``),
both in degrees where a source's formula is written in degrees.

Parameters ``p`` of :func:`patient_h` / :func:`patient_update` are the tuple
``(mv_true, passive, reflex, voluntary, table, fatigue, friction)`` of float64 arrays built by
:class:`rehabgp.dynamics.patient.PatientDynamics`; the carried state ``s`` is
``[MA_f, MF_f, MR_f, MA_e, MF_e, MR_e, (v, theta) * n_buffer]``: the fatigue compartments of the
flexors and the extensors, then the reflex-delay ring buffer of the knee's stretch velocity and
stretch.
"""

from __future__ import annotations

import math

from numba import njit

from rehabgp.dynamics.kernels import friction_torque
from rehabgp.robot import kernels as K

__all__ = [
    "FATIGUE_SIZE",
    "fatigue_step",
    "passive_moments",
    "patient_h",
    "patient_torque",
    "patient_update",
    "reflex_torque",
    "table_value",
    "voluntary_torque",
]

#: floats of fatigue state: (MA, MF, MR) of the flexors, then of the extensors
FATIGUE_SIZE = 6
_DEG = 180.0 / math.pi


@njit(cache=True, error_model="numpy")
def passive_moments(c, q1, q2, qd1, qd2):  # pragma: no cover - compiled
    """Passive joint torques (hip, knee) in N m: Riener & Edrich (1999) plus viscous damping.

    ``c = [scale, ankle_deg, hip_offset_deg, b_hip, b_knee, hip_on, a0..a3, b0..b3, c0, c1, d,
    e0, e1, e2, f0, f1, f2, g]``. With ``phi`` in degrees (knee flexion ``phi_K``, hip flexion
    ``phi_H``, ankle dorsiflexion ``phi_A``) the published moments, positive in flexion, are::

        M_K = exp(a0 + a1 phi_A + a2 phi_K + a3 phi_H) - exp(b0 + b1 phi_A + b2 phi_K + b3 phi_H)
              + exp(c0 + c1 phi_K) + d
        M_H = exp(e0 + e1 phi_K + e2 phi_H) - exp(f0 + f1 phi_K + f2 phi_H) + g

    and in robot coordinates ``tau2 = -scale M_K - b_knee qd2``,
    ``tau1 = hip_on scale M_H - b_hip qd1``.
    """
    scale, phi_a, hip_off = c[0], c[1], c[2]
    phi_k = -q2 * _DEG
    phi_h = hip_off + q1 * _DEG
    m_k = (math.exp(c[6] + c[7] * phi_a + c[8] * phi_k + c[9] * phi_h)
           - math.exp(c[10] + c[11] * phi_a + c[12] * phi_k + c[13] * phi_h)
           + math.exp(c[14] + c[15] * phi_k) + c[16])
    tau1 = -c[3] * qd1
    if c[5] != 0.0:
        m_h = (math.exp(c[17] + c[18] * phi_k + c[19] * phi_h)
               - math.exp(c[20] + c[21] * phi_k + c[22] * phi_h) + c[23])
        tau1 += scale * m_h
    return tau1, -scale * m_k - c[4] * qd2


@njit(cache=True, error_model="numpy")
def reflex_torque(c, v, theta):  # pragma: no cover - compiled
    """Knee-extensor stretch-reflex torque in N m (extension, so it adds to ``tau2``).

    ``c = [gain, threshold, stretch_gain, stretch_ref, delay_ticks, t0, dtc]``, ``v`` the
    quadriceps' stretch velocity (knee flexion rate ``-qd2``, rad/s) and ``theta`` its stretch
    (knee flexion ``-q2``, rad), both already delayed::

        tau = gain max(0, v - threshold) (1 + stretch_gain max(0, theta - stretch_ref))
    """
    over = v - c[1]
    if over <= 0.0:
        return 0.0
    return c[0] * over * (1.0 + c[2] * max(0.0, theta - c[3]))


@njit(cache=True, error_model="numpy")
def _delayed(c, t, x, s):  # pragma: no cover - compiled
    """Stretch velocity and stretch seen by the reflex at ``t``: the values at the control tick
    ``floor((t - t0) / dtc) - delay_ticks`` (ring buffer in ``s``), or the current ones."""
    n_delay = int(c[4])
    if n_delay == 0:
        return -x[3], -x[1]
    n = n_delay + 1
    j = math.floor((t - c[5]) / c[6] + 1e-9) - n_delay
    k = FATIGUE_SIZE + 2 * (j % n)
    return s[k], s[k + 1]


@njit(cache=True, error_model="numpy")
def table_value(tab, t):  # pragma: no cover - compiled
    """Linear interpolation of a uniformly sampled table ``tab[:, 1:3]`` at ``t`` (column 0 is
    the time grid), held constant beyond its ends."""
    n = tab.shape[0]
    t0 = tab[0, 0]
    if n == 1 or t <= t0:
        return tab[0, 1], tab[0, 2]
    step = (tab[n - 1, 0] - t0) / (n - 1)
    u = (t - t0) / step
    i = math.floor(u)
    if i >= n - 1:
        return tab[n - 1, 1], tab[n - 1, 2]
    w = u - i
    return ((1.0 - w) * tab[i, 1] + w * tab[i + 1, 1],
            (1.0 - w) * tab[i, 2] + w * tab[i + 1, 2])


@njit(cache=True, error_model="numpy")
def voluntary_torque(c, tab, t, s):  # pragma: no cover - compiled
    """Voluntary joint torques (hip, knee) in N m.

    ``c = [mode, g_f, g_e, fatigue_on]``. Mode 1: ``tab`` holds the torques themselves (a
    piecewise-linear profile). Mode 2: it holds the flexor and extensor activations
    ``a in [0, 1]`` and ``tau2 = g_e a_e - g_f a_f`` (extensors extend the knee); with fatigue on
    the activations are replaced by the active fractions ``MA`` of the three-compartment model,
    which follow them as far as the unfatigued capacity allows.
    """
    mode = c[0]
    if mode == 0.0:
        return 0.0, 0.0
    v1, v2 = table_value(tab, t)
    if mode == 1.0:
        return v1, v2
    if c[3] != 0.0:
        v1, v2 = s[0], s[3]
    return 0.0, c[2] * v2 - c[1] * v1


@njit(cache=True, error_model="numpy")
def fatigue_step(f, s, o, target, dtc):  # pragma: no cover - compiled
    """One explicit-Euler step of Xia & Frey Law (2008) for the compartments ``s[o:o + 3]``.

    ``f = [F, R, L_D, L_R]``; fractions ``MA`` (active), ``MF`` (fatigued), ``MR`` (resting),
    target load ``TL`` (the demanded activation)::

        C = L_D (TL - MA)  if MA < TL and MR > TL - MA
            L_D MR         if MA < TL and MR <= TL - MA
            L_R (TL - MA)  if MA >= TL
        MA' = C - F MA,   MR' = -C + R MF,   MF' = F MA - R MF
    """
    ma, mf, mr = s[o], s[o + 1], s[o + 2]
    if ma < target:
        cc = f[2] * (target - ma) if mr > target - ma else f[2] * mr
    else:
        cc = f[3] * (target - ma)
    s[o] = ma + dtc * (cc - f[0] * ma)
    s[o + 1] = mf + dtc * (f[0] * ma - f[1] * mf)
    s[o + 2] = mr + dtc * (-cc + f[1] * mf)


@njit(cache=True, error_model="numpy")
def patient_torque(t, x, p, s):  # pragma: no cover - compiled
    """The patient's joint torques ``tau_patient`` (hip, knee) in N m: the sum of the terms."""
    _, passive, reflex, vol, tab, _, fric = p
    q1, q2, qd1, qd2 = x[0], x[1], x[2], x[3]
    tau1, tau2 = 0.0, 0.0
    if passive[0] != 0.0:
        a1, a2 = passive_moments(passive[1:], q1, q2, qd1, qd2)
        tau1 += a1
        tau2 += a2
    if reflex[0] != 0.0:
        v, theta = _delayed(reflex[1:], t, x, s)
        tau2 += reflex_torque(reflex[1:], v, theta)
    a1, a2 = voluntary_torque(vol, tab, t, s)
    tau1 += a1
    tau2 += a2
    if fric[0] != 0.0:
        a1, a2 = friction_torque(fric, 1, qd1, qd2)
        tau1 += a1
        tau2 += a2
    return tau1, tau2


@njit(cache=True, error_model="numpy")
def patient_h(t, x, p, s):  # pragma: no cover - compiled
    """Dynamics ``h`` kernel: ``h = M_true(q)^-1 tau_patient`` in rad/s^2."""
    tau1, tau2 = patient_torque(t, x, p, s)
    return K.solve_mass(p[0], x[1], tau1, tau2)


@njit(cache=True, error_model="numpy")
def patient_update(t, x, p, s, dtc):  # pragma: no cover - compiled
    """Once per control tick: record the knee's stretch for the reflex delay and integrate the
    fatigue compartments over ``dtc`` with the activations demanded at ``t``."""
    reflex, vol, tab, fat = p[2], p[3], p[4], p[5]
    n_delay = int(reflex[5])
    if reflex[0] != 0.0 and n_delay > 0:
        j = math.floor((t - reflex[6]) / reflex[7] + 1e-9)
        k = FATIGUE_SIZE + 2 * (j % (n_delay + 1))
        s[k], s[k + 1] = -x[3], -x[1]
    if vol[0] == 2.0 and vol[3] != 0.0:
        a_f, a_e = table_value(tab, t)
        fatigue_step(fat, s, 0, a_f, dtc)
        fatigue_step(fat, s, 3, a_e, dtc)
