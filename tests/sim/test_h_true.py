"""The true unknown dynamics: each plant's own acceleration (``Plant.last_qdd``) and ``h_true``."""

from __future__ import annotations

import numpy as np
import pytest

import rehabgp as rg
from rehabgp.robot import kernels as K
from rehabgp.sim.plants import AnalyticPlant, Plant

X = np.array([0.3, -0.4, 0.5, -1.0])
TAU = np.array([1.0, -2.0])


def _h(t, q, qd):
    return np.array([0.3 * np.sin(q[0]) + 0.1 * t, -0.2 * qd[1]])


def test_base_plant_reports_nan_until_advanced():
    assert np.isnan(Plant().last_qdd).all() and Plant().last_qdd.shape == (2,)


@pytest.mark.parametrize("method", ["rk4", "euler"])
def test_analytic_last_qdd_is_the_acceleration_at_the_start(method):
    plant = AnalyticPlant(rg.RobotParams.default())
    plant.advance(0.2, X, TAU, 5, 1e-4, method, _h)
    hh = _h(0.2, X[:2], X[2:])
    expected = K.acceleration(plant.params.packed(), *X, *TAU, *hh)
    np.testing.assert_array_equal(plant.last_qdd, expected)  # same function, same inputs


def test_mujoco_last_qdd_matches_the_analytic_equations():
    pytest.importorskip("mujoco")
    from rehabgp.sim.mujoco_plant import MujocoPlant

    params = rg.RobotParams.default().replace(m2=1.3)
    a, m = AnalyticPlant(params), MujocoPlant(params)
    a.advance(0.2, X, TAU, 5, 1e-4, "rk4", _h)
    m.advance(0.2, X, TAU, 5, 1e-4, "rk4", _h)
    # two independent implementations of M, C qd and Q: they agree to round-off of accelerations
    # of order 10-100 rad/s^2 (a few hundred ulps of the 2x2 solve and MuJoCo's factorisation)
    np.testing.assert_allclose(m.last_qdd, a.last_qdd, rtol=0, atol=1e-9)
