"""Tests of RobotParams, the compiled kernels and KneeRobot against SPEC section 1.

The reference expressions below are written directly from SPEC section 1 in terms of the physical
parameters (m, l, lc, I), not through the packed theta vector the library uses, so they are an
independent check of the theta-based kernels.
"""

from __future__ import annotations

import dataclasses
import json
import math
import re
import subprocess
import sys

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from numba import njit

from rehabgp import KneeRobot, RobotParams
from rehabgp.core.integrators import INTEGRATORS, make_integrator
from rehabgp.robot import kernels as K

EPS = np.finfo(float).eps

# ----------------------------------------------------------------------------- strategies

angle = st.floats(-math.pi, math.pi, allow_nan=False)
rate = st.floats(-10.0, 10.0, allow_nan=False)
accel = st.floats(-50.0, 50.0, allow_nan=False)
vec_q = st.tuples(angle, angle).map(np.array)
vec_qd = st.tuples(rate, rate).map(np.array)
vec_qdd = st.tuples(accel, accel).map(np.array)


@st.composite
def robot_params(draw) -> RobotParams:
    """Random valid parameter sets spanning light/heavy, short/long links."""
    l1, l2 = draw(st.floats(0.1, 1.0)), draw(st.floats(0.1, 1.0))
    return RobotParams(
        m1=draw(st.floats(0.2, 50.0)),
        m2=draw(st.floats(0.2, 50.0)),
        l1=l1,
        l2=l2,
        lc1=l1 * draw(st.floats(0.0, 1.0)),
        lc2=l2 * draw(st.floats(0.0, 1.0)),
        I1=draw(st.floats(1e-3, 2.0)),
        I2=draw(st.floats(1e-3, 2.0)),
        g=draw(st.floats(0.0, 20.0)),
    )


ROBOT = KneeRobot()


# ----------------------------------------------------------------------------- SPEC references

def spec_M(p: RobotParams, q) -> np.ndarray:
    c2 = math.cos(q[1])
    m12 = p.m2 * (p.lc2**2 + p.l1 * p.lc2 * c2) + p.I2
    m11 = p.m1 * p.lc1**2 + p.m2 * (p.l1**2 + p.lc2**2 + 2 * p.l1 * p.lc2 * c2) + p.I1 + p.I2
    return np.array([[m11, m12], [m12, p.m2 * p.lc2**2 + p.I2]])


def spec_C(p: RobotParams, q, qd) -> np.ndarray:
    k = p.m2 * p.l1 * p.lc2 * math.sin(q[1])
    return k * np.array([[-qd[1], -(qd[0] + qd[1])], [qd[0], 0.0]])


def spec_Q(p: RobotParams, q) -> np.ndarray:
    c1, c12 = math.cos(q[0]), math.cos(q[0] + q[1])
    return np.array(
        [(p.m1 * p.lc1 + p.m2 * p.l1) * p.g * c1 + p.m2 * p.lc2 * p.g * c12,
         p.m2 * p.lc2 * p.g * c12]
    )


def spec_V(p: RobotParams, q) -> float:
    s1, s12 = math.sin(q[0]), math.sin(q[0] + q[1])
    return p.m1 * p.g * p.lc1 * s1 + p.m2 * p.g * (p.l1 * s1 + p.lc2 * s12)


def scale_M(p: RobotParams) -> float:
    """Largest possible |M_ij| (c2 = 1): the natural magnitude for absolute tolerances."""
    return float(spec_M(p, [0.0, 0.0])[0, 0])


# ----------------------------------------------------------------------------- equations

@settings(max_examples=60, deadline=None)
@given(p=robot_params(), q=vec_q, qd=vec_qd)
def test_model_matches_spec_expressions(p, q, qd):
    robot = KneeRobot(p)
    tol = 1e-12 * scale_M(p) * (1.0 + 100.0 + p.g)
    np.testing.assert_allclose(robot.mass_matrix(q), spec_M(p, q), rtol=1e-12, atol=tol)
    np.testing.assert_allclose(robot.coriolis(q, qd), spec_C(p, q, qd), rtol=1e-12, atol=tol)
    np.testing.assert_allclose(robot.gravity(q), spec_Q(p, q), rtol=1e-12, atol=tol)
    np.testing.assert_allclose(
        robot.bias(q, qd), spec_C(p, q, qd) @ qd + spec_Q(p, q), rtol=1e-12, atol=tol
    )


@settings(max_examples=80, deadline=None)
@given(p=robot_params(), q=vec_q)
def test_mass_matrix_symmetric_positive_definite(p, q):
    M = KneeRobot(p).mass_matrix(q)
    assert M[0, 1] == M[1, 0]
    eig = np.linalg.eigvalsh(M)
    # M = sum of link contributions, each >= I_i times a PSD rank-one term, so eig_min > 0.
    assert eig.min() > 0.0
    # Stronger: the kinetic energy of a unit joint-2 rate alone is at least I2 / 2.
    assert M[1, 1] >= p.I2
    assert np.linalg.det(M) > 0.0


@settings(max_examples=60, deadline=None)
@given(p=robot_params(), q=vec_q, qd=vec_qd)
def test_dM_minus_2C_is_skew_symmetric(p, q, qd):
    robot = KneeRobot(p)
    dM = robot.mass_matrix_derivative(q, qd)
    # Independent check of dM/dt = d/de M(q + e qd) at e = 0 by a central difference. With
    # e |qd| = 1e-5 the truncation error is (e |qd|)^2 / 6 * |d^3 M / dq2^3| <= 2e-11 * scale and
    # the round-off eps * scale / e <= 2e-10 * scale (|qd| <= 10), so 1e-8 * scale is safe.
    e = 1e-5 / max(1.0, float(np.abs(qd).max()))
    dM_fd = (robot.mass_matrix(q + e * qd) - robot.mass_matrix(q - e * qd)) / (2 * e)
    scale = scale_M(p)
    np.testing.assert_allclose(dM, dM_fd, rtol=0, atol=1e-8 * scale * (1 + np.abs(qd).max()))
    N = dM - 2.0 * robot.coriolis(q, qd)
    np.testing.assert_allclose(N + N.T, 0.0, atol=1e-12 * scale * (1 + np.abs(qd).max()))
    # Skew-symmetry means x^T N x = 0 for every x (passivity of the rigid-body dynamics).
    x = np.array([0.3, -1.7])
    assert abs(x @ N @ x) <= 1e-12 * scale * (1 + np.abs(qd).max())


@settings(max_examples=60, deadline=None)
@given(p=robot_params(), q=vec_q, qd=vec_qd, qdd=vec_qdd)
def test_regressor_identity(p, q, qd, qdd):
    robot = KneeRobot(p)
    G = robot.regressor(q, qd, qdd)
    assert G.shape == (2, 5)
    lhs = G @ p.theta()
    rhs = spec_M(p, q) @ qdd + spec_C(p, q, qd) @ qd + spec_Q(p, q)
    tol = 1e-11 * scale_M(p) * (50.0 + 100.0 + p.g)
    np.testing.assert_allclose(lhs, rhs, rtol=1e-11, atol=tol)
    np.testing.assert_allclose(robot.theta(), p.theta(), rtol=0, atol=0)
    np.testing.assert_allclose(robot.inverse_dynamics(q, qd, qdd), rhs, rtol=1e-11, atol=tol)


def test_theta_values_from_definitions():
    p = RobotParams.default()
    expected = [
        p.m1 * p.lc1**2 + p.m2 * p.l1**2 + p.I1,
        p.m2 * p.lc2**2 + p.I2,
        p.m2 * p.l1 * p.lc2,
        p.m1 * p.lc1 + p.m2 * p.l1,
        p.m2 * p.lc2,
    ]
    np.testing.assert_allclose(p.theta(), expected, rtol=1e-15)
    np.testing.assert_allclose(p.packed(), [*expected, p.g, p.l1, p.l2], rtol=1e-15)


@settings(max_examples=60, deadline=None)
@given(p=robot_params(), q=vec_q, qd=vec_qd)
def test_energies_match_definitions(p, q, qd):
    robot = KneeRobot(p)
    T = robot.kinetic_energy(q, qd)
    assert T == pytest.approx(0.5 * qd @ spec_M(p, q) @ qd, rel=1e-12, abs=1e-12 * scale_M(p))
    assert T >= 0.0
    V = robot.potential_energy(q)
    assert V == pytest.approx(spec_V(p, q), rel=1e-12, abs=1e-12 * scale_M(p) * (1 + p.g))
    # Q = dV/dq: central difference, truncation h^2/6 |V'''| with |V'''| <= g (m1 lc1 + 2 m2 l)
    # and round-off eps |V| / h; h = 1e-5 gives both far below 1e-7 * g * mass scale.
    h = 1e-5
    grad = np.array(
        [(robot.potential_energy(q + h * e) - robot.potential_energy(q - h * e)) / (2 * h)
         for e in np.eye(2)]
    )
    mass_scale = p.m1 * p.lc1 + p.m2 * (p.l1 + p.lc2)
    np.testing.assert_allclose(grad, robot.gravity(q), rtol=0, atol=1e-7 * (1 + p.g) * mass_scale)


# ----------------------------------------------------------------------------- kinematics

@settings(max_examples=80, deadline=None)
@given(p=robot_params(), q=vec_q)
def test_jacobian_equals_finite_difference_of_fk(p, q):
    robot = KneeRobot(p)
    # Central difference: truncation error h^2/6 |fk'''| <= h^2 (l1 + l2) / 6 ~ 3e-11 m, round-off
    # ~ eps (l1 + l2) / h ~ 4e-11 m at h = 1e-5; tolerance 1e-9 m leaves a > 10x margin while any
    # sign or term error (of order l_i ~ 0.1 m or more) fails by eight orders of magnitude.
    h = 1e-5
    cols = [(robot.forward_kinematics(q + h * e) - robot.forward_kinematics(q - h * e)) / (2 * h)
            for e in np.eye(2)]
    J_fd = np.column_stack(cols)
    np.testing.assert_allclose(robot.jacobian(q), J_fd, rtol=0, atol=1e-9)


@settings(max_examples=40, deadline=None)
@given(p=robot_params(), q=vec_q)
def test_forward_kinematics_geometry(p, q):
    robot = KneeRobot(p)
    tip = robot.forward_kinematics(q)
    # Distance from the hip: law of cosines with the knee angle q2.
    r2 = p.l1**2 + p.l2**2 + 2 * p.l1 * p.l2 * math.cos(q[1])
    assert tip @ tip == pytest.approx(r2, rel=1e-12, abs=1e-14)
    np.testing.assert_allclose(
        KneeRobot(p).forward_kinematics([0.0, 0.0]), [p.l1 + p.l2, 0.0], atol=1e-15
    )


@settings(max_examples=60, deadline=None)
@given(p=robot_params(), q=vec_q)
def test_jacobian_as_printed_differs_in_first_column_only(p, q):
    robot = KneeRobot(p)
    J, Jp = robot.jacobian(q), robot.jacobian_as_printed(q)
    s1, c1, s12, c12 = math.sin(q[0]), math.cos(q[0]), math.sin(q[0] + q[1]), math.cos(q[0] + q[1])
    # SPEC: (1,1) has +l2 s12 instead of -l2 s12; (2,1) has -l1 c1 instead of +l1 c1.
    np.testing.assert_allclose(Jp[0, 0], -p.l1 * s1 + p.l2 * s12, atol=1e-15)
    np.testing.assert_allclose(Jp[1, 0], -p.l1 * c1 + p.l2 * c12, atol=1e-15)
    np.testing.assert_allclose(Jp[0, 0] - J[0, 0], 2 * p.l2 * s12, atol=1e-14)
    np.testing.assert_allclose(Jp[1, 0] - J[1, 0], -2 * p.l1 * c1, atol=1e-14)
    assert Jp[0, 1] == J[0, 1]
    assert Jp[1, 1] == J[1, 1]


def test_jacobian_as_printed_differs_at_generic_state():
    q = [0.4, 0.9]
    diff = ROBOT.jacobian_as_printed(q) - ROBOT.jacobian(q)
    assert abs(diff[0, 0]) > 0.1 and abs(diff[1, 0]) > 0.1
    assert diff[0, 1] == 0.0 and diff[1, 1] == 0.0


# ----------------------------------------------------------------------------- dynamics

@settings(max_examples=60, deadline=None)
@given(p=robot_params(), q=vec_q, qd=vec_qd, qdd=vec_qdd)
def test_inverse_and_forward_dynamics_are_inverses(p, q, qd, qdd):
    robot = KneeRobot(p)
    tau = robot.inverse_dynamics(q, qd, qdd)
    back = robot.forward_dynamics(q, qd, tau)
    # Error amplification of the 2x2 solve is bounded by cond(M); tau ~ |M| |qdd| + |bias|.
    cond = np.linalg.cond(robot.mass_matrix(q))
    np.testing.assert_allclose(back, qdd, rtol=0, atol=1e-12 * cond * (50 + 100 + p.g))
    tau2 = robot.inverse_dynamics(q, qd, robot.forward_dynamics(q, qd, tau))
    np.testing.assert_allclose(tau2, tau, rtol=0,
                               atol=1e-12 * cond * scale_M(p) * (50 + 100 + p.g))


@settings(max_examples=40, deadline=None)
@given(q=vec_q, qd=vec_qd, tau=st.tuples(accel, accel).map(np.array),
       h=st.tuples(rate, rate).map(np.array))
def test_forward_dynamics_adds_h_and_drift(q, qd, tau, h):
    a0 = ROBOT.forward_dynamics(q, qd, tau)
    np.testing.assert_allclose(ROBOT.forward_dynamics(q, qd, tau, h), a0 + h, atol=1e-12)
    p_x = ROBOT.drift(q, qd)
    np.testing.assert_allclose(ROBOT.forward_dynamics(q, qd, [0.0, 0.0]), p_x, atol=1e-12)
    np.testing.assert_allclose(
        a0, np.linalg.solve(ROBOT.mass_matrix(q), tau - ROBOT.bias(q, qd)), atol=1e-9
    )


P_DEFAULT = RobotParams.default()
MV = P_DEFAULT.packed()
# Energy scale: the range of V is at most 2 g (theta4 + theta5), so g (theta4 + theta5) ~ 44 J is
# the natural unit for relative energy errors.
E_SCALE = P_DEFAULT.g * (MV[3] + MV[4])
# A large-amplitude start: link 1 almost upright, released from rest; it falls through the whole
# workspace and reaches joint rates of ~40 rad/s.
X_LARGE = (math.pi / 2 - 0.1, 0.0, 0.0, 0.0)


@njit
def _free(t, q1, q2, qd1, qd2, tau1, tau2, mv):
    a1, a2 = K.acceleration(mv, q1, q2, qd1, qd2, tau1, tau2, 0.0, 0.0)
    return qd1, qd2, a1, a2


def _energy(s) -> float:
    return K.kinetic_energy(MV, s[1], s[2], s[3]) + K.potential_energy(MV, s[0], s[1])


def _free_motion_drift(method, x0, dt: float, T: float) -> tuple[float, float]:
    """Largest |E(t) - E(0)| over a free (tau = 0, h = 0) motion, and the largest joint rate."""
    step = make_integrator(method).kernels()["step"]
    s, e0 = tuple(x0), _energy(x0)
    worst, rate_max = 0.0, 0.0
    for i in range(round(T / dt)):
        s = step(_free, i * dt, dt, *s, 0.0, 0.0, MV)
        worst = max(worst, abs(_energy(s) - e0))
        rate_max = max(rate_max, abs(s[2]), abs(s[3]))
    return worst, rate_max


def test_rk4_energy_drift_is_fourth_order_and_small():
    T = 5.0
    d1, w = _free_motion_drift("rk4", X_LARGE, 1e-3, T)
    d2, _ = _free_motion_drift("rk4", X_LARGE, 5e-4, T)
    # Global RK4 error is C dt^4, so halving dt divides the drift by 2^4 = 16 in the asymptotic
    # range; allow for the O(dt^5) remainder (which would push the ratio towards 32) and noise.
    assert 11.0 < d1 / d2 < 24.0, (d1, d2)
    # A-priori bound: RK4's local error for y' = lambda y is (lambda dt)^5 / 120; with lambda the
    # fastest rate of the motion (w = max joint rate, rad/s, ~40 here) and T / dt steps, the
    # relative energy drift is below T w (w dt)^4 / 120 (~4e-6). The measured drift is ~7e-8.
    bound = T * w * (w * 1e-3) ** 4 / 120.0
    assert 5.0 < w < 100.0
    assert d1 / E_SCALE < bound, (d1 / E_SCALE, bound)
    # And within the 1e-6 budget the simulator relies on at its default step.
    assert d1 / E_SCALE < 1e-6


def test_rk4_energy_drift_two_joint_swing():
    # Moderate swing with both joints moving; drift must also be tiny and fourth order.
    x0 = (0.5, 1.5, 3.0, -4.0)
    d1, _ = _free_motion_drift("rk4", x0, 2e-3, 2.0)
    d2, _ = _free_motion_drift("rk4", x0, 1e-3, 2.0)
    assert 11.0 < d1 / d2 < 24.0, (d1, d2)
    assert d2 / E_SCALE < 1e-7


def test_euler_energy_drift_is_first_order():
    T = 1.0
    d1, _ = _free_motion_drift("euler", X_LARGE, 1e-4, T)
    d2, _ = _free_motion_drift("euler", X_LARGE, 5e-5, T)
    # Explicit Euler's global error is C dt: halving dt halves the drift.
    assert 1.8 < d1 / d2 < 2.2, (d1, d2)
    # Its drift is orders of magnitude above RK4's at a 10x smaller step.
    assert d1 / E_SCALE > 1e-4


@pytest.mark.parametrize("name", sorted(INTEGRATORS))
def test_every_integrator_has_its_declared_order(name):
    """Generic check of each registered scheme against its declared ``order``: the global error
    at T of a free swing against a fine RK4 reference falls by 2^order when dt is halved."""
    integ = INTEGRATORS[name]()
    step = integ.kernels()["step"]
    x0, T = (0.5, 1.5, 3.0, -4.0), 0.4
    ref_step = INTEGRATORS["rk4"]().kernels()["step"]

    def run(st, dt):
        s = x0
        for i in range(round(T / dt)):
            s = st(_free, i * dt, dt, *s, 0.3, -0.2, MV)
        return np.array(s)

    ref = run(ref_step, 1e-5)
    e1 = np.abs(run(step, 4e-3) - ref).max()
    e2 = np.abs(run(step, 2e-3) - ref).max()
    order = math.log2(e1 / e2)
    assert abs(order - integ.order) < 0.35, (name, order, integ.order)


def test_rk4_step_matches_state_derivative_for_tiny_step():
    s = (0.3, -0.4, 1.0, 2.0)
    dt = 1e-7
    new = np.array(make_integrator("rk4").kernels()["step"](_free, 0.0, dt, *s, 1.0, -2.0, MV))
    deriv = np.array(_free(0.0, *s, 1.0, -2.0, MV))
    np.testing.assert_allclose((new - np.array(s)) / dt, deriv, rtol=1e-6, atol=1e-6)


# ----------------------------------------------------------------------------- RobotParams

VALID = P_DEFAULT.to_dict()


def test_default_preset_is_winter_fractions():
    p = RobotParams.default()
    expected = {
        "m1": 0.100 * 75.0,
        "m2": 0.061 * 75.0,
        "l1": 0.42,
        "l2": 0.43,
        "lc1": 0.433 * 0.42,
        "lc2": 0.606 * 0.43,
        "I1": 0.100 * 75.0 * (0.323 * 0.42) ** 2,
        "I2": 0.061 * 75.0 * (0.416 * 0.43) ** 2,
        "g": 9.81,
    }
    for name, value in expected.items():
        assert getattr(p, name) == pytest.approx(value, rel=1e-12), name
    assert p.m1 == pytest.approx(7.5) and p.m2 == pytest.approx(4.575)


def test_from_anthropometry_scales_with_subject():
    a = RobotParams.from_anthropometry(body_mass=60.0, thigh_length=0.38, leg_length=0.40)
    assert a.m1 == pytest.approx(6.0) and a.m2 == pytest.approx(0.061 * 60.0)
    assert a.lc2 == pytest.approx(0.606 * 0.40)
    assert a.I1 == pytest.approx(6.0 * (0.323 * 0.38) ** 2)
    with pytest.raises(ValueError, match=re.escape("body_mass must be > 0.0, got -1.0")):
        RobotParams.from_anthropometry(body_mass=-1.0, thigh_length=0.4, leg_length=0.4)


@pytest.mark.parametrize("name", ["m1", "m2", "l1", "l2", "lc1", "lc2", "I1", "I2", "g"])
@pytest.mark.parametrize("bad", [math.nan, math.inf, -math.inf])
def test_params_reject_non_finite(name, bad):
    with pytest.raises(ValueError, match=rf"^{name} must be finite, got {bad}$"):
        RobotParams(**{**VALID, name: bad})


@pytest.mark.parametrize("name", ["m1", "m2", "l1", "l2", "I1", "I2"])
@pytest.mark.parametrize("bad", [0.0, -0.5])
def test_params_reject_non_positive(name, bad):
    with pytest.raises(ValueError, match=re.escape(f"{name} must be > 0.0, got {bad}")):
        RobotParams(**{**VALID, name: bad})


@pytest.mark.parametrize("name", ["lc1", "lc2", "g"])
def test_params_reject_negative_offsets_and_gravity(name):
    with pytest.raises(ValueError, match=re.escape(f"{name} must be >= 0.0, got -0.01")):
        RobotParams(**{**VALID, name: -0.01})


@pytest.mark.parametrize("i", [1, 2])
def test_params_reject_centre_of_mass_beyond_link(i):
    length = VALID[f"l{i}"]
    with pytest.raises(
        ValueError, match=re.escape(f"lc{i} must satisfy 0 <= lc{i} <= l{i} = {length}, got 0.5")
    ):
        RobotParams(**{**VALID, f"lc{i}": 0.5})
    # lc = l (mass at the distal joint) and lc = 0 are valid limits.
    RobotParams(**{**VALID, f"lc{i}": length})
    RobotParams(**{**VALID, f"lc{i}": 0.0})


@pytest.mark.parametrize("bad", ["1.0", None, True, [1.0]])
def test_params_reject_non_numbers(bad):
    with pytest.raises(TypeError, match="m1 must be a real number"):
        RobotParams(**{**VALID, "m1": bad})


def test_params_are_frozen_and_coerced_to_float():
    p = RobotParams(**{**VALID, "m1": 3})
    assert isinstance(p.m1, float)
    with pytest.raises(dataclasses.FrozenInstanceError):
        p.m1 = 1.0  # type: ignore[misc]
    assert hash(p) == hash(RobotParams(**p.to_dict()))


def test_to_dict_from_dict_roundtrip():
    p = RobotParams.from_anthropometry(82.0, 0.45, 0.47, g=9.80665)
    d = p.to_dict()
    assert set(d) == {"m1", "m2", "l1", "l2", "lc1", "lc2", "I1", "I2", "g"}
    assert RobotParams.from_dict(d) == p
    assert RobotParams.from_dict(json.loads(json.dumps(d))) == p
    without_g = {k: v for k, v in d.items() if k != "g"}
    assert RobotParams.from_dict(without_g).g == 9.81


def test_from_dict_rejects_unknown_and_missing_keys():
    with pytest.raises(ValueError, match=re.escape("unknown RobotParams field(s) ['mass3']")):
        RobotParams.from_dict({**VALID, "mass3": 1.0})
    with pytest.raises(ValueError, match=re.escape("missing field(s) ['I2']")):
        RobotParams.from_dict({k: v for k, v in VALID.items() if k != "I2"})
    with pytest.raises(TypeError, match="must be a dict"):
        RobotParams.from_dict([("m1", 1.0)])


def test_replace_and_scaled():
    p = RobotParams.default()
    assert p.replace(m2=5.0).m2 == 5.0
    with pytest.raises(ValueError, match=re.escape("unknown RobotParams field(s) ['m3']")):
        p.replace(m3=1.0)
    with pytest.raises(ValueError, match=re.escape("m2 must be > 0.0, got -1.0")):
        p.replace(m2=-1.0)
    s = p.scaled(2.0)
    assert (s.m1, s.m2, s.I1, s.I2) == pytest.approx((2 * p.m1, 2 * p.m2, 2 * p.I1, 2 * p.I2))
    assert (s.l1, s.lc1, s.g) == (p.l1, p.lc1, p.g)
    with pytest.raises(ValueError, match=re.escape("factor must be > 0.0, got 0.0")):
        p.scaled(0.0)


# ----------------------------------------------------------------------------- KneeRobot inputs

@pytest.mark.parametrize(
    ("method", "args", "bad_index", "name"),
    [
        ("mass_matrix", ([0.0, 0.0],), 0, "q"),
        ("gravity", ([0.0, 0.0],), 0, "q"),
        ("forward_kinematics", ([0.0, 0.0],), 0, "q"),
        ("jacobian", ([0.0, 0.0],), 0, "q"),
        ("jacobian_as_printed", ([0.0, 0.0],), 0, "q"),
        ("potential_energy", ([0.0, 0.0],), 0, "q"),
        ("coriolis", ([0.0, 0.0], [0.0, 0.0]), 1, "qd"),
        ("bias", ([0.0, 0.0], [0.0, 0.0]), 1, "qd"),
        ("drift", ([0.0, 0.0], [0.0, 0.0]), 0, "q"),
        ("kinetic_energy", ([0.0, 0.0], [0.0, 0.0]), 1, "qd"),
        ("mass_matrix_derivative", ([0.0, 0.0], [0.0, 0.0]), 1, "qd"),
        ("regressor", ([0.0, 0.0], [0.0, 0.0], [0.0, 0.0]), 2, "qdd"),
        ("inverse_dynamics", ([0.0, 0.0], [0.0, 0.0], [0.0, 0.0]), 2, "qdd"),
        ("forward_dynamics", ([0.0, 0.0], [0.0, 0.0], [0.0, 0.0]), 2, "tau"),
        ("forward_dynamics", ([0.0, 0.0], [0.0, 0.0], [0.0, 0.0], [0.0, 0.0]), 3, "h"),
    ],
)
def test_robot_rejects_bad_shape_and_nan(method, args, bad_index, name):
    fn = getattr(ROBOT, method)
    fn(*args)  # the valid call works
    wrong_shape = list(args)
    wrong_shape[bad_index] = [0.0, 0.0, 0.0]
    # "(2)" or "(2,)": the shape formatting of _validation.as_array is not pinned here.
    with pytest.raises(ValueError, match=rf"^{name} must have shape \(2,?\), got \(3,\)$"):
        fn(*wrong_shape)
    with_nan = list(args)
    with_nan[bad_index] = [0.0, math.nan]
    with pytest.raises(ValueError, match=rf"^{name} must contain only finite values"):
        fn(*with_nan)
    with_inf = list(args)
    with_inf[bad_index] = np.array([[math.inf, 0.0]])
    with pytest.raises(ValueError, match=rf"^{name} must have shape"):
        fn(*with_inf)


def test_robot_rejects_non_numeric_and_bad_params():
    with pytest.raises(TypeError, match="q must be array-like of real numbers"):
        ROBOT.mass_matrix(["a", "b"])
    with pytest.raises(TypeError, match="params must be a RobotParams, got dict"):
        KneeRobot(VALID)
    assert KneeRobot().params == RobotParams.default()


def test_robot_outputs_are_fresh_arrays():
    robot = KneeRobot()
    th = robot.theta()
    th[:] = 0.0
    assert np.all(robot.theta() > 0.0)


# ----------------------------------------------------------------------------- optional MuJoCo

def test_import_rehabgp_does_not_import_mujoco():
    code = (
        "import sys, rehabgp, rehabgp.robot.mjcf, rehabgp.sim.mujoco_plant; "
        "assert 'mujoco' not in sys.modules, 'mujoco imported eagerly'"
    )
    subprocess.run([sys.executable, "-c", code], check=True)


def test_missing_mujoco_raises_actionable_import_error(monkeypatch):
    from rehabgp.robot import mjcf

    monkeypatch.setitem(sys.modules, "mujoco", None)  # makes `import mujoco` raise ImportError
    xml = mjcf.mjcf_from_params(RobotParams.default())  # text generation needs no MuJoCo
    assert xml.startswith("<mujoco")
    msg = "MuJoCo is not installed; install the 'mujoco' extra: pip install 'rehabgp[mujoco]'"
    with pytest.raises(ImportError, match=re.escape(msg)):
        mjcf.build_model(RobotParams.default())
    from rehabgp.sim.mujoco_plant import MujocoPlant

    with pytest.raises(ImportError, match=re.escape(msg)):
        MujocoPlant()
