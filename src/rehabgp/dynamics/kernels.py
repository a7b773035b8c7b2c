"""Compiled kernels of the built-in unknown-dynamics scenarios (SPEC section 2).

Each is a dynamics ``h`` kernel of :class:`rehabgp.core.components.Dynamics`,
``h(t, x, p, s) -> (h1, h2)``, with ``p`` a :class:`ScenarioParams`: ``p.mv`` the packed
parameters of the *true* plant (:meth:`RobotParams.packed`, :data:`MV_SIZE` entries) and
``p.coeffs`` the scenario's own coefficients.
"""

from __future__ import annotations

import math
from typing import NamedTuple

import numpy as np
from numba import njit

from rehabgp.robot import kernels as K
from rehabgp.robot.params import PACKED_SIZE as MV_SIZE

__all__ = ["MV_SIZE", "ScenarioParams", "eq35_h", "eq36_h", "friction_h", "friction_torque",
           "human_force_h", "zero_h"]


class ScenarioParams(NamedTuple):
    """Parameters of a scenario's kernel (:class:`rehabgp.dynamics.Scenario`)."""

    mv: np.ndarray  #: the true plant, packed (:meth:`RobotParams.packed`)
    coeffs: np.ndarray  #: the scenario's coefficients


@njit(cache=True, error_model="numpy")
def _sign(x):  # pragma: no cover - compiled
    return 1.0 if x > 0.0 else (-1.0 if x < 0.0 else 0.0)


@njit(cache=True, error_model="numpy")
def zero_h(t, x, p, s):  # pragma: no cover - compiled
    """h = 0."""
    return 0.0, 0.0


@njit(cache=True, error_model="numpy")
def eq35_h(t, x, p, s):  # pragma: no cover - compiled
    """Eq. 35: h = Jp(q) [sin t + 1, 2 cos t + 0.5]^T with the Jacobian as printed."""
    j11, j12, j21, j22 = K.jacobian_as_printed(p.mv, x[0], x[1])
    f1, f2 = math.sin(t) + 1.0, 2.0 * math.cos(t) + 0.5
    return j11 * f1 + j12 * f2, j21 * f1 + j22 * f2


@njit(cache=True, error_model="numpy")
def eq36_h(t, x, p, s):  # pragma: no cover - compiled
    """Eq. 36: h = Jp(q) [sign(sin t - cos 2t + 1), sign(2 cos t + 0.5)]^T."""
    j11, j12, j21, j22 = K.jacobian_as_printed(p.mv, x[0], x[1])
    f1 = _sign(math.sin(t) - math.cos(2.0 * t) + 1.0)
    f2 = _sign(2.0 * math.cos(t) + 0.5)
    return j11 * f1 + j12 * f2, j21 * f1 + j22 * f2


@njit(cache=True, error_model="numpy")
def human_force_h(t, x, p, s):  # pragma: no cover - compiled
    """h = -M^-1 J^T f(t), f a two-channel multi-sine with coefficients ``p.coeffs``."""
    fx = K.multisine(p.coeffs, 0, t)[0]
    fy = K.multisine(p.coeffs, 1, t)[0]
    j11, j12, j21, j22 = K.jacobian(p.mv, x[0], x[1])
    return K.solve_mass(p.mv, x[1], -(j11 * fx + j21 * fy), -(j12 * fx + j22 * fy))


@njit(cache=True, error_model="numpy")
def friction_torque(c, o, qd1, qd2):  # pragma: no cover - compiled
    """Joint friction torques ``-(b qd + fc s(qd))`` in N m, ``c[o:o + 5] = [b1, b2, fc1, fc2,
    smoothing]``; ``s = tanh(qd / smoothing)``, or sign when the smoothing is 0."""
    b1, b2, fc1, fc2, vs = c[o], c[o + 1], c[o + 2], c[o + 3], c[o + 4]
    if vs > 0.0:
        s1, s2 = math.tanh(qd1 / vs), math.tanh(qd2 / vs)
    else:
        s1, s2 = _sign(qd1), _sign(qd2)
    return -(b1 * qd1 + fc1 * s1), -(b2 * qd2 + fc2 * s2)


@njit(cache=True, error_model="numpy")
def friction_h(t, x, p, s):  # pragma: no cover - compiled
    """h = -M^-1 (b qd + fc s(qd)) with ``p.coeffs = [b1, b2, fc1, fc2, smoothing]``."""
    f1, f2 = friction_torque(p.coeffs, 0, x[2], x[3])
    return K.solve_mass(p.mv, x[1], f1, f2)
