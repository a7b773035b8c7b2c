"""The 2-DoF knee robot model: numpy-facing wrapper around the compiled kernels."""

from __future__ import annotations

import math

import numpy as np

from rehabgp._validation import as_array
from rehabgp.robot import kernels as K
from rehabgp.robot.params import RobotParams

__all__ = ["KneeRobot"]


def _vec2(name: str, value: object) -> np.ndarray:
    return as_array(name, value, shape=(2,))


class KneeRobot:
    """Rigid-body model of the two-link robot in the vertical plane (SPEC section 1).

    ``q = [q1, q2]`` in rad, q1 from the horizontal, q2 relative to link 1; ``qd``, ``qdd`` their
    derivatives in rad/s and rad/s^2; torques in N m. The model holds only the constant
    :class:`RobotParams`; every method is a pure function of its arguments.

    Parameters
    ----------
    params : RobotParams, optional
        Physical parameters; :meth:`RobotParams.default` when omitted.
    """

    def __init__(self, params: RobotParams | None = None) -> None:
        self.params = params = RobotParams.coerce(params)
        self._mv = params.packed()

    def __repr__(self) -> str:
        return f"KneeRobot({self.params!r})"

    def theta(self) -> np.ndarray:
        """Base parameter vector of eq. 2, shape (5,); see :meth:`RobotParams.theta`."""
        return self._mv[:5].copy()

    def mass_matrix(self, q) -> np.ndarray:
        """Inertia matrix M(q), shape (2, 2), kg m^2."""
        q = _vec2("q", q)
        m11, m12, m22 = K.mass_matrix(self._mv, q[1])
        return np.array([[m11, m12], [m12, m22]])

    def mass_matrix_derivative(self, q, qd) -> np.ndarray:
        """Time derivative dM/dt along the motion, shape (2, 2)."""
        q, qd = _vec2("q", q), _vec2("qd", qd)
        d = -self._mv[2] * math.sin(q[1]) * qd[1]
        return np.array([[2.0 * d, d], [d, 0.0]])

    def coriolis(self, q, qd) -> np.ndarray:
        """Coriolis/centripetal matrix C(q, qd), shape (2, 2), such that C qd is the torque."""
        q, qd = _vec2("q", q), _vec2("qd", qd)
        c11, c12, c21, c22 = K.coriolis_matrix(self._mv, q[1], qd[0], qd[1])
        return np.array([[c11, c12], [c21, c22]])

    def gravity(self, q) -> np.ndarray:
        """Gravity torque Q(q), shape (2,), N m."""
        q = _vec2("q", q)
        return np.array(K.gravity(self._mv, q[0], q[1]))

    def bias(self, q, qd) -> np.ndarray:
        """C(q, qd) qd + Q(q), shape (2,), N m."""
        q, qd = _vec2("q", q), _vec2("qd", qd)
        return np.array(K.bias(self._mv, q[0], q[1], qd[0], qd[1]))

    def drift(self, q, qd) -> np.ndarray:
        """Known acceleration p(x) = M^-1 (-C qd - Q), shape (2,), rad/s^2."""
        q, qd = _vec2("q", q), _vec2("qd", qd)
        return np.array(K.drift(self._mv, q[0], q[1], qd[0], qd[1]))

    def forward_kinematics(self, q) -> np.ndarray:
        """Position of the tip of link 2, shape (2,), m."""
        q = _vec2("q", q)
        l1, l2 = self.params.l1, self.params.l2
        return np.array(
            [l1 * math.cos(q[0]) + l2 * math.cos(q[0] + q[1]),
             l1 * math.sin(q[0]) + l2 * math.sin(q[0] + q[1])]
        )

    def jacobian(self, q) -> np.ndarray:
        """True tip Jacobian d fk / dq, shape (2, 2), m/rad."""
        q = _vec2("q", q)
        j11, j12, j21, j22 = K.jacobian(self._mv, q[0], q[1])
        return np.array([[j11, j12], [j21, j22]])

    def jacobian_as_printed(self, q) -> np.ndarray:
        """The Jacobian exactly as printed in the paper's eq. 6 (for the eq. 35/36 scenarios)."""
        q = _vec2("q", q)
        j11, j12, j21, j22 = K.jacobian_as_printed(self._mv, q[0], q[1])
        return np.array([[j11, j12], [j21, j22]])

    def regressor(self, q, qd, qdd) -> np.ndarray:
        """Regressor G(q, qd, qdd) of eq. 2, shape (2, 5), with G theta = M qdd + C qd + Q."""
        q, qd, qdd = _vec2("q", q), _vec2("qd", qd), _vec2("qdd", qdd)
        g = self.params.g
        s2, c2 = math.sin(q[1]), math.cos(q[1])
        c1, c12 = math.cos(q[0]), math.cos(q[0] + q[1])
        a_sum = qdd[0] + qdd[1]
        return np.array(
            [
                [qdd[0], a_sum,
                 c2 * (2.0 * qdd[0] + qdd[1]) - s2 * (2.0 * qd[0] * qd[1] + qd[1] ** 2),
                 g * c1, g * c12],
                [0.0, a_sum, c2 * qdd[0] + s2 * qd[0] ** 2, 0.0, g * c12],
            ]
        )

    def kinetic_energy(self, q, qd) -> float:
        """Kinetic energy qd^T M(q) qd / 2, J."""
        q, qd = _vec2("q", q), _vec2("qd", qd)
        return float(K.kinetic_energy(self._mv, q[1], qd[0], qd[1]))

    def potential_energy(self, q) -> float:
        """Gravitational potential energy, J (zero with both links horizontal at the origin)."""
        q = _vec2("q", q)
        return float(K.potential_energy(self._mv, q[0], q[1]))

    def forward_dynamics(self, q, qd, tau, h=None) -> np.ndarray:
        """Joint acceleration qdd = M^-1 (tau - C qd - Q) + h, shape (2,), rad/s^2.

        Parameters
        ----------
        q, qd, tau : array_like, shape (2,)
            State and joint torque (N m).
        h : array_like, shape (2,), optional
            Unknown dynamics at acceleration level (rad/s^2); zero when omitted.
        """
        q, qd, tau = _vec2("q", q), _vec2("qd", qd), _vec2("tau", tau)
        h = np.zeros(2) if h is None else _vec2("h", h)
        return np.array(K.acceleration(self._mv, q[0], q[1], qd[0], qd[1], tau[0], tau[1],
                                       h[0], h[1]))

    def inverse_dynamics(self, q, qd, qdd) -> np.ndarray:
        """Torque tau = M qdd + C qd + Q that produces ``qdd`` (no unknown dynamics), N m."""
        q, qd, qdd = _vec2("q", q), _vec2("qd", qd), _vec2("qdd", qdd)
        b = K.bias(self._mv, q[0], q[1], qd[0], qd[1])
        m = K.mass_times(self._mv, q[1], qdd[0], qdd[1])
        return np.array([m[0] + b[0], m[1] + b[1]])
