"""Scalar, allocation-free dynamics kernels compiled with numba.

These are the single implementation of the robot's equations: the numpy-facing
:class:`~rehabgp.robot.model.KneeRobot`, the compiled simulation loop and the estimator all call
them. They take the packed model vector ``mv = [theta_1..theta_5, g, l1, l2]`` of
:meth:`RobotParams.packed` (or any longer array that starts with it) and scalar joint values, and
return tuples of floats, which numba keeps in registers. The unknown-dynamics scenarios live in
:mod:`rehabgp.dynamics.kernels` and the integrators in :mod:`rehabgp.core.integrators`.

Writing the equations in terms of the base parameters theta (eq. 2) makes the regressor identity
``M qdd + C qd + Q = G theta`` hold by construction of the same five numbers.
"""

from __future__ import annotations

import math

from numba import njit


@njit(cache=True, error_model="numpy")
def mass_matrix(mv, q2):
    """Entries (M11, M12, M22) of the symmetric inertia matrix."""
    a1, a2, a3 = mv[0], mv[1], mv[2]
    c2 = math.cos(q2)
    return a1 + a2 + 2.0 * a3 * c2, a2 + a3 * c2, a2


@njit(cache=True, error_model="numpy")
def coriolis_matrix(mv, q2, qd1, qd2):
    """Entries (C11, C12, C21, C22) of the Coriolis/centripetal matrix."""
    h = mv[2] * math.sin(q2)
    return -h * qd2, -h * (qd1 + qd2), h * qd1, 0.0


@njit(cache=True, error_model="numpy")
def gravity(mv, q1, q2):
    """Gravity torques (Q1, Q2)."""
    g, a4, a5 = mv[5], mv[3], mv[4]
    c12 = math.cos(q1 + q2)
    return g * (a4 * math.cos(q1) + a5 * c12), g * a5 * c12


@njit(cache=True, error_model="numpy")
def bias(mv, q1, q2, qd1, qd2):
    """Bias torques C(q, qd) qd + Q(q)."""
    h = mv[2] * math.sin(q2)
    g1, g2 = gravity(mv, q1, q2)
    return -h * (2.0 * qd1 * qd2 + qd2 * qd2) + g1, h * qd1 * qd1 + g2


@njit(cache=True, error_model="numpy")
def solve_mass(mv, q2, v1, v2):
    """Solve M(q) x = v for x (closed-form 2x2 inverse)."""
    m11, m12, m22 = mass_matrix(mv, q2)
    inv_det = 1.0 / (m11 * m22 - m12 * m12)
    return (m22 * v1 - m12 * v2) * inv_det, (m11 * v2 - m12 * v1) * inv_det


@njit(cache=True, error_model="numpy")
def mass_times(mv, q2, v1, v2):
    """Product M(q) v."""
    m11, m12, m22 = mass_matrix(mv, q2)
    return m11 * v1 + m12 * v2, m12 * v1 + m22 * v2


@njit(cache=True, error_model="numpy")
def drift(mv, q1, q2, qd1, qd2):
    """Known part of the acceleration, p(x) = M^-1 (-C qd - Q) (SPEC section 2)."""
    b1, b2 = bias(mv, q1, q2, qd1, qd2)
    return solve_mass(mv, q2, -b1, -b2)


@njit(cache=True, error_model="numpy")
def jacobian(mv, q1, q2):
    """Entries (J11, J12, J21, J22) of the true tip Jacobian d fk / dq."""
    l1, l2 = mv[6], mv[7]
    s12, c12 = math.sin(q1 + q2), math.cos(q1 + q2)
    return -l1 * math.sin(q1) - l2 * s12, -l2 * s12, l1 * math.cos(q1) + l2 * c12, l2 * c12


@njit(cache=True, error_model="numpy")
def jacobian_as_printed(mv, q1, q2):
    """Entries of the Jacobian exactly as printed in the paper's eq. 6 (used by eqs. 35/36)."""
    l1, l2 = mv[6], mv[7]
    s12, c12 = math.sin(q1 + q2), math.cos(q1 + q2)
    return -l1 * math.sin(q1) + l2 * s12, -l2 * s12, -l1 * math.cos(q1) + l2 * c12, l2 * c12


@njit(cache=True, error_model="numpy")
def multisine(c, channel, t):
    """Value, first and second derivative of one channel of a two-channel multi-sine.

    Layout of ``c``: ``[K, offset_1, offset_2, (amp, omega, phase) * K for channel 1,
    (amp, omega, phase) * K for channel 2]``; channel is 0 or 1. Each channel is
    ``offset + sum_k amp_k sin(omega_k t + phase_k)``.
    """
    k_terms = int(c[0])
    y, yd, ydd = c[1 + channel], 0.0, 0.0
    base = 3 + 3 * k_terms * channel
    for k in range(k_terms):
        a, w, ph = c[base + 3 * k], c[base + 3 * k + 1], c[base + 3 * k + 2]
        s, co = math.sin(w * t + ph), math.cos(w * t + ph)
        y += a * s
        yd += a * w * co
        ydd -= a * w * w * s
    return y, yd, ydd


@njit(cache=True, error_model="numpy")
def acceleration(mv, q1, q2, qd1, qd2, tau1, tau2, h1, h2):
    """Forward dynamics with the unknown dynamics added: qdd = M^-1 (tau - C qd - Q) + h."""
    b1, b2 = bias(mv, q1, q2, qd1, qd2)
    a1, a2 = solve_mass(mv, q2, tau1 - b1, tau2 - b2)
    return a1 + h1, a2 + h2


@njit(cache=True, error_model="numpy")
def kinetic_energy(mv, q2, qd1, qd2):
    """Kinetic energy qd^T M qd / 2 in J."""
    m11, m12, m22 = mass_matrix(mv, q2)
    return 0.5 * (m11 * qd1 * qd1 + 2.0 * m12 * qd1 * qd2 + m22 * qd2 * qd2)


@njit(cache=True, error_model="numpy")
def potential_energy(mv, q1, q2):
    """Potential energy g (theta_4 sin q1 + theta_5 sin(q1 + q2)) in J."""
    return mv[5] * (mv[3] * math.sin(q1) + mv[4] * math.sin(q1 + q2))
