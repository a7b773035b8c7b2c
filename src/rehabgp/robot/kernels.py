"""Scalar, allocation-free dynamics kernels compiled with numba.

These are the single implementation of the robot's equations: the numpy-facing
:class:`~rehabgp.robot.model.KneeRobot`, the compiled simulation loop and the estimator all call
them. They take the packed model vector ``mv = [theta_1..theta_5, g, l1, l2]`` of
:meth:`RobotParams.packed` and scalar joint values, and return tuples of floats, which numba keeps
in registers.

Writing the equations in terms of the base parameters theta (eq. 2) makes the regressor identity
``M qdd + C qd + Q = G theta`` hold by construction of the same five numbers.
"""

from __future__ import annotations

import math

from numba import njit

# Built-in unknown-dynamics scenario codes (see rehabgp.dynamics.scenarios).
H_ZERO = 0
H_EQ35 = 1
H_EQ36 = 2
H_HUMAN_FORCE = 3
H_FRICTION = 4


@njit(cache=True)
def mass_matrix(mv, q2):
    """Entries (M11, M12, M22) of the symmetric inertia matrix."""
    a1, a2, a3 = mv[0], mv[1], mv[2]
    c2 = math.cos(q2)
    return a1 + a2 + 2.0 * a3 * c2, a2 + a3 * c2, a2


@njit(cache=True)
def coriolis_matrix(mv, q2, qd1, qd2):
    """Entries (C11, C12, C21, C22) of the Coriolis/centripetal matrix."""
    h = mv[2] * math.sin(q2)
    return -h * qd2, -h * (qd1 + qd2), h * qd1, 0.0


@njit(cache=True)
def gravity(mv, q1, q2):
    """Gravity torques (Q1, Q2)."""
    g, a4, a5 = mv[5], mv[3], mv[4]
    c12 = math.cos(q1 + q2)
    return g * (a4 * math.cos(q1) + a5 * c12), g * a5 * c12


@njit(cache=True)
def bias(mv, q1, q2, qd1, qd2):
    """Bias torques C(q, qd) qd + Q(q)."""
    h = mv[2] * math.sin(q2)
    g1, g2 = gravity(mv, q1, q2)
    return -h * (2.0 * qd1 * qd2 + qd2 * qd2) + g1, h * qd1 * qd1 + g2


@njit(cache=True)
def solve_mass(mv, q2, v1, v2):
    """Solve M(q) x = v for x (closed-form 2x2 inverse)."""
    m11, m12, m22 = mass_matrix(mv, q2)
    inv_det = 1.0 / (m11 * m22 - m12 * m12)
    return (m22 * v1 - m12 * v2) * inv_det, (m11 * v2 - m12 * v1) * inv_det


@njit(cache=True)
def mass_times(mv, q2, v1, v2):
    """Product M(q) v."""
    m11, m12, m22 = mass_matrix(mv, q2)
    return m11 * v1 + m12 * v2, m12 * v1 + m22 * v2


@njit(cache=True)
def drift(mv, q1, q2, qd1, qd2):
    """Known part of the acceleration, p(x) = M^-1 (-C qd - Q) (SPEC section 2)."""
    b1, b2 = bias(mv, q1, q2, qd1, qd2)
    return solve_mass(mv, q2, -b1, -b2)


@njit(cache=True)
def jacobian(mv, q1, q2):
    """Entries (J11, J12, J21, J22) of the true tip Jacobian d fk / dq."""
    l1, l2 = mv[6], mv[7]
    s12, c12 = math.sin(q1 + q2), math.cos(q1 + q2)
    return -l1 * math.sin(q1) - l2 * s12, -l2 * s12, l1 * math.cos(q1) + l2 * c12, l2 * c12


@njit(cache=True)
def jacobian_as_printed(mv, q1, q2):
    """Entries of the Jacobian exactly as printed in the paper's eq. 6 (used by eqs. 35/36)."""
    l1, l2 = mv[6], mv[7]
    s12, c12 = math.sin(q1 + q2), math.cos(q1 + q2)
    return -l1 * math.sin(q1) + l2 * s12, -l2 * s12, -l1 * math.cos(q1) + l2 * c12, l2 * c12


@njit(cache=True)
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


@njit(cache=True)
def _sign(x):
    return 1.0 if x > 0.0 else (-1.0 if x < 0.0 else 0.0)


@njit(cache=True)
def unknown_dynamics(code, hc, mv, t, q1, q2, qd1, qd2):
    """Built-in unknown dynamics h(t, q, qd) at acceleration level, in rad/s^2.

    ``code`` selects the scenario (``H_*`` constants), ``hc`` holds its coefficients and ``mv``
    the packed parameters of the *true* plant.
    """
    if code == H_ZERO:
        return 0.0, 0.0
    if code == H_EQ35 or code == H_EQ36:
        j11, j12, j21, j22 = jacobian_as_printed(mv, q1, q2)
        if code == H_EQ35:
            f1, f2 = math.sin(t) + 1.0, 2.0 * math.cos(t) + 0.5
        else:
            f1 = _sign(math.sin(t) - math.cos(2.0 * t) + 1.0)
            f2 = _sign(2.0 * math.cos(t) + 0.5)
        return j11 * f1 + j12 * f2, j21 * f1 + j22 * f2
    if code == H_HUMAN_FORCE:
        fx = multisine(hc, 0, t)[0]
        fy = multisine(hc, 1, t)[0]
        j11, j12, j21, j22 = jacobian(mv, q1, q2)
        return solve_mass(mv, q2, -(j11 * fx + j21 * fy), -(j12 * fx + j22 * fy))
    if code == H_FRICTION:
        b1, b2, fc1, fc2, vs = hc[0], hc[1], hc[2], hc[3], hc[4]
        if vs > 0.0:
            s1, s2 = math.tanh(qd1 / vs), math.tanh(qd2 / vs)
        else:
            s1, s2 = _sign(qd1), _sign(qd2)
        return solve_mass(mv, q2, -(b1 * qd1 + fc1 * s1), -(b2 * qd2 + fc2 * s2))
    return math.nan, math.nan


@njit(cache=True)
def acceleration(mv, q1, q2, qd1, qd2, tau1, tau2, h1, h2):
    """Forward dynamics with the unknown dynamics added: qdd = M^-1 (tau - C qd - Q) + h."""
    b1, b2 = bias(mv, q1, q2, qd1, qd2)
    a1, a2 = solve_mass(mv, q2, tau1 - b1, tau2 - b2)
    return a1 + h1, a2 + h2


@njit(cache=True)
def state_derivative(mv, hcode, hc, t, q1, q2, qd1, qd2, tau1, tau2):
    """Time derivative of the state (q, qd) under torque tau and built-in unknown dynamics."""
    h1, h2 = unknown_dynamics(hcode, hc, mv, t, q1, q2, qd1, qd2)
    a1, a2 = acceleration(mv, q1, q2, qd1, qd2, tau1, tau2, h1, h2)
    return qd1, qd2, a1, a2


@njit(cache=True)
def rk4_step(mv, hcode, hc, t, dt, q1, q2, qd1, qd2, tau1, tau2):
    """One classical Runge-Kutta step with the torque held constant over the step."""
    k1a, k1b, k1c, k1d = state_derivative(mv, hcode, hc, t, q1, q2, qd1, qd2, tau1, tau2)
    hdt = 0.5 * dt
    k2a, k2b, k2c, k2d = state_derivative(
        mv, hcode, hc, t + hdt, q1 + hdt * k1a, q2 + hdt * k1b, qd1 + hdt * k1c,
        qd2 + hdt * k1d, tau1, tau2,
    )
    k3a, k3b, k3c, k3d = state_derivative(
        mv, hcode, hc, t + hdt, q1 + hdt * k2a, q2 + hdt * k2b, qd1 + hdt * k2c,
        qd2 + hdt * k2d, tau1, tau2,
    )
    k4a, k4b, k4c, k4d = state_derivative(
        mv, hcode, hc, t + dt, q1 + dt * k3a, q2 + dt * k3b, qd1 + dt * k3c, qd2 + dt * k3d,
        tau1, tau2,
    )
    w = dt / 6.0
    return (
        q1 + w * (k1a + 2.0 * k2a + 2.0 * k3a + k4a),
        q2 + w * (k1b + 2.0 * k2b + 2.0 * k3b + k4b),
        qd1 + w * (k1c + 2.0 * k2c + 2.0 * k3c + k4c),
        qd2 + w * (k1d + 2.0 * k2d + 2.0 * k3d + k4d),
    )


@njit(cache=True)
def euler_step(mv, hcode, hc, t, dt, q1, q2, qd1, qd2, tau1, tau2):
    """One explicit Euler step with the torque held constant over the step."""
    a, b, c, d = state_derivative(mv, hcode, hc, t, q1, q2, qd1, qd2, tau1, tau2)
    return q1 + dt * a, q2 + dt * b, qd1 + dt * c, qd2 + dt * d


@njit(cache=True)
def kinetic_energy(mv, q2, qd1, qd2):
    """Kinetic energy qd^T M qd / 2 in J."""
    m11, m12, m22 = mass_matrix(mv, q2)
    return 0.5 * (m11 * qd1 * qd1 + 2.0 * m12 * qd1 * qd2 + m22 * qd2 * qd2)


@njit(cache=True)
def potential_energy(mv, q1, q2):
    """Potential energy g (theta_4 sin q1 + theta_5 sin(q1 + q2)) in J."""
    return mv[5] * (mv[3] * math.sin(q1) + mv[4] * math.sin(q1 + q2))
