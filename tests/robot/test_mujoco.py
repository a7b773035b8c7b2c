"""Cross-checks of the hand-derived robot equations against MuJoCo, and of MujocoPlant.

MuJoCo computes M(q), C(q, qd) qd + Q(q) and the kinematics from the masses, lengths and inertias
in the generated MJCF with its own recursive algorithms, so agreement to round-off validates the
closed-form expressions of SPEC section 1 (and the MJCF generator) independently.
"""

from __future__ import annotations

import math
import re

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

mujoco = pytest.importorskip("mujoco")

from rehabgp import KneeRobot, RobotParams  # noqa: E402
from rehabgp.dynamics import make_scenario  # noqa: E402
from rehabgp.robot.mjcf import build_model, mjcf_from_params  # noqa: E402
from rehabgp.sim.mujoco_plant import MujocoPlant  # noqa: E402
from rehabgp.sim.plants import AnalyticPlant, Plant  # noqa: E402

PARAM_SETS = {
    "default": RobotParams.default(),
    "small_subject": RobotParams.from_anthropometry(50.0, 0.36, 0.38),
    "large_subject": RobotParams.from_anthropometry(110.0, 0.50, 0.52, g=9.80665),
    "lunar": RobotParams.from_anthropometry(75.0, 0.42, 0.43, g=1.62),
    "com_at_joints": RobotParams.default().replace(lc1=0.0, lc2=0.43),
}


@st.composite
def robot_params(draw) -> RobotParams:
    l1, l2 = draw(st.floats(0.1, 1.0)), draw(st.floats(0.1, 1.0))
    return RobotParams(
        m1=draw(st.floats(0.2, 50.0)), m2=draw(st.floats(0.2, 50.0)), l1=l1, l2=l2,
        lc1=l1 * draw(st.floats(0.0, 1.0)), lc2=l2 * draw(st.floats(0.0, 1.0)),
        I1=draw(st.floats(1e-3, 2.0)), I2=draw(st.floats(1e-3, 2.0)),
        g=draw(st.floats(0.0, 20.0)),
    )


def mujoco_terms(model, q, qd):
    """MuJoCo's M (mj_fullM), C qd + Q (qfrc_bias), tip position and tip Jacobian at (q, qd)."""
    data = mujoco.MjData(model)
    data.qpos[:] = q
    data.qvel[:] = qd
    mujoco.mj_forward(model, data)
    M = np.zeros((2, 2))
    mujoco.mj_fullM(model, data, M)
    tip = model.site("tip").id
    jacp = np.zeros((3, 2))
    mujoco.mj_jacSite(model, data, jacp, None, tip)
    return M, data.qfrc_bias.copy(), data.site_xpos[tip].copy(), jacp


def assert_terms_agree(p: RobotParams, states) -> None:
    robot, model = KneeRobot(p), build_model(p)
    for q, qd in states:
        M, bias, tip, jacp = mujoco_terms(model, q, qd)
        M_ref = robot.mass_matrix(q)
        np.testing.assert_allclose(M, M_ref, rtol=0, atol=1e-9 * np.abs(M_ref).max())
        b_ref = robot.bias(q, qd)
        # Relative to the size of the individual terms (|M| |qd|^2 and g theta_4), not to the
        # possibly cancelling sum.
        scale = np.abs(M_ref).max() * (1.0 + qd @ qd) + p.g * p.theta()[3:].sum()
        np.testing.assert_allclose(bias, b_ref, rtol=0, atol=1e-9 * scale)
        np.testing.assert_allclose(tip[:2], robot.forward_kinematics(q), rtol=0, atol=1e-12)
        assert tip[2] == 0.0
        np.testing.assert_allclose(jacp[:2], robot.jacobian(q), rtol=0, atol=1e-12)
        np.testing.assert_array_equal(jacp[2], 0.0)


def random_states(seed: int, n: int):
    rng = np.random.default_rng(seed)
    return [(rng.uniform(-math.pi, math.pi, 2), rng.uniform(-10.0, 10.0, 2)) for _ in range(n)]


@pytest.mark.parametrize("name", sorted(PARAM_SETS))
def test_dynamics_terms_match_mujoco_for_presets(name):
    states = [(np.zeros(2), np.zeros(2)), (np.array([math.pi / 2, 0.0]), np.array([1.0, -1.0]))]
    assert_terms_agree(PARAM_SETS[name], states + random_states(len(name), 25))


@settings(max_examples=30, deadline=None)
@given(p=robot_params(), seed=st.integers(0, 2**32 - 1))
def test_dynamics_terms_match_mujoco_for_random_params(p, seed):
    assert_terms_agree(p, random_states(seed, 5))


@pytest.mark.parametrize("tiny", [6e-8, 5e-7])
def test_tiny_offsets_are_not_rounded_away(tiny):
    """MuJoCo's compiler treats CoM/site offsets below ~1e-6 m as zero unless build_model clears
    its "same frame" flag; the hand-derived model must still match to round-off."""
    p = RobotParams(m1=1.0, m2=1.0, l1=1.0, l2=tiny, lc1=tiny, lc2=tiny, I1=1.0, I2=1.0, g=9.0)
    assert_terms_agree(p, random_states(7, 5))


def test_gravity_and_energy_conventions_match_mujoco():
    """Gravity along -y and q1 from the horizontal: at rest, qfrc_bias is the gravity torque."""
    p = RobotParams.default()
    model = build_model(p)
    _, bias, _, _ = mujoco_terms(model, [0.0, 0.0], [0.0, 0.0])
    # Both links horizontal: the whole leg's weight times its lever arms.
    expected = [p.g * (p.m1 * p.lc1 + p.m2 * (p.l1 + p.lc2)), p.g * p.m2 * p.lc2]
    np.testing.assert_allclose(bias, expected, rtol=1e-12)
    _, bias_up, _, _ = mujoco_terms(model, [math.pi / 2, 0.0], [0.0, 0.0])
    np.testing.assert_allclose(bias_up, 0.0, atol=1e-12)


# ----------------------------------------------------------------------------- MJCF contents

@pytest.mark.parametrize("name", sorted(PARAM_SETS))
def test_generated_mjcf_has_right_bodies_and_no_contacts(name):
    p = PARAM_SETS[name]
    model = build_model(p, timestep=2e-4, integrator="RK4")
    assert (model.nq, model.nv, model.nu, model.nbody) == (2, 2, 2, 3)
    link1, link2 = model.body("link1").id, model.body("link2").id
    np.testing.assert_allclose(model.body_mass[[link1, link2]], [p.m1, p.m2], rtol=1e-15)
    np.testing.assert_allclose(model.body_ipos[link1], [p.lc1, 0.0, 0.0], rtol=1e-15)
    np.testing.assert_allclose(model.body_ipos[link2], [p.lc2, 0.0, 0.0], rtol=1e-15)
    # Principal axes kept as given: the z entry is the out-of-plane inertia about the CoM.
    np.testing.assert_allclose(model.body_iquat[[link1, link2]], [[1, 0, 0, 0]] * 2)
    np.testing.assert_allclose(model.body_inertia[[link1, link2], 2], [p.I1, p.I2], rtol=1e-15)
    for b in (link1, link2):
        ixx, iyy, izz = model.body_inertia[b]
        assert min(ixx, iyy, izz) > 0
        assert ixx + iyy >= izz and ixx + izz >= iyy and iyy + izz >= ixx
    np.testing.assert_allclose(model.body_pos[link1], 0.0)
    np.testing.assert_allclose(model.body_pos[link2], [p.l1, 0.0, 0.0], rtol=1e-15)
    np.testing.assert_allclose(model.site_pos[model.site("tip").id], [p.l2, 0.0, 0.0])
    # Two hinges about z through the body origins, each on its own link.
    np.testing.assert_array_equal(model.jnt_type, [mujoco.mjtJoint.mjJNT_HINGE] * 2)
    np.testing.assert_allclose(model.jnt_axis, [[0, 0, 1], [0, 0, 1]])
    np.testing.assert_allclose(model.jnt_pos, 0.0)
    np.testing.assert_array_equal(model.jnt_bodyid, [link1, link2])
    np.testing.assert_array_equal(model.jnt_limited, 0)
    # No passive forces.
    for field in ("dof_damping", "dof_armature", "dof_frictionloss", "jnt_stiffness"):
        np.testing.assert_array_equal(getattr(model, field), 0.0, err_msg=field)
    # No contacts: geoms are visual only and contacts and constraints are disabled.
    np.testing.assert_array_equal(model.geom_contype, 0)
    np.testing.assert_array_equal(model.geom_conaffinity, 0)
    for bit in ("mjDSBL_CONTACT", "mjDSBL_CONSTRAINT"):
        assert model.opt.disableflags & int(getattr(mujoco.mjtDisableBit, bit)), bit
    assert not model.opt.disableflags & int(mujoco.mjtDisableBit.mjDSBL_GRAVITY)
    np.testing.assert_allclose(model.opt.gravity, [0.0, -p.g, 0.0], rtol=1e-15)
    assert model.opt.timestep == 2e-4
    assert model.opt.integrator == mujoco.mjtIntegrator.mjINT_RK4
    # Motors: gear 1, unlimited, so ctrl is the joint torque.
    np.testing.assert_allclose(model.actuator_gear[:, 0], 1.0)
    np.testing.assert_array_equal(model.actuator_ctrllimited, 0)
    np.testing.assert_array_equal(model.actuator_forcelimited, 0)
    # The total mass excludes the world body: the geoms contribute nothing.
    assert mujoco.mj_getTotalmass(model) == pytest.approx(p.m1 + p.m2, rel=1e-15)


def test_no_contacts_at_any_pose():
    model = build_model(RobotParams.default())
    data = mujoco.MjData(model)
    for q2 in np.linspace(-math.pi, math.pi, 13):
        data.qpos[:] = [0.3, q2]
        mujoco.mj_forward(model, data)
        assert data.ncon == 0 and data.nefc == 0


def test_mjcf_text_options_and_validation():
    p = RobotParams.default()
    xml = mjcf_from_params(p, timestep=1e-3, integrator="Euler")
    assert 'contact="disable"' in xml and 'constraint="disable"' in xml
    assert 'gravity="0.0 -9.81 0.0"' in xml
    model = build_model(p, timestep=1e-3, integrator="Euler")
    assert model.opt.integrator == mujoco.mjtIntegrator.mjINT_EULER
    # Parameters survive the text round trip bit for bit.
    odd = p.replace(m1=1.0 / 3.0, I2=math.pi / 100.0)
    model = build_model(odd)
    assert model.body_mass[1] == odd.m1 and model.body_inertia[2, 2] == odd.I2
    with pytest.raises(ValueError, match="integrator must be one of 'RK4', 'Euler', got 'rk5'"):
        mjcf_from_params(p, integrator="rk5")
    with pytest.raises(ValueError, match=re.escape("timestep must be > 0.0, got 0.0")):
        mjcf_from_params(p, timestep=0.0)
    with pytest.raises(TypeError, match="params must be a RobotParams, got dict"):
        mjcf_from_params(p.to_dict())
    assert build_model().body_mass[1] == RobotParams.default().m1


# ----------------------------------------------------------------------------- MujocoPlant

X0 = np.array([0.2, -0.5, 0.3, 0.1])
TAU = np.array([20.0, 5.0])  # roughly balances gravity near X0, so the motion stays moderate


def _analytic_with_held_force(p: RobotParams, x, tau, n_steps, dt, h):
    """AnalyticPlant driven exactly as MuJoCo's RK4 drives its model: at each step the generalised
    force tau + M(q_i) h(t_i, x_i) is computed once and held across all four stages."""
    plant, robot, zero = AnalyticPlant(p), KneeRobot(p), make_scenario("zero", p)
    x = np.array(x, dtype=float)
    for i in range(n_steps):
        force = tau + robot.mass_matrix(x[:2]) @ h(i * dt, x[:2], x[2:])
        x = plant.advance(i * dt, x, force, 1, dt, "rk4", zero)
    return x


def test_mujoco_plant_matches_analytic_plant_without_h():
    p = RobotParams.default()
    zero = make_scenario("zero", p)
    a = MujocoPlant(p).advance(0.0, X0, TAU, 1000, 1e-3, "rk4", zero)
    b = AnalyticPlant(p).advance(0.0, X0, TAU, 1000, 1e-3, "rk4", zero)
    # Same classical RK4 tableau on the same ODE: only round-off differs (~1e-15 per step).
    np.testing.assert_allclose(a, b, rtol=0, atol=1e-10)
    assert np.abs(a - X0).max() > 0.1  # it moved


@pytest.mark.parametrize("name", ["default", "large_subject"])
def test_mujoco_plant_applies_h_as_held_generalised_force(name):
    p = PARAM_SETS[name]
    h = make_scenario("eq35", p)
    a = MujocoPlant(p).advance(0.0, X0, TAU, 300, 1e-3, "rk4", h)
    b = _analytic_with_held_force(p, X0, TAU, 300, 1e-3, h)
    # Identical discretisation of the identical ODE: round-off only.
    np.testing.assert_allclose(a, b, rtol=0, atol=1e-10)


def test_mujoco_plant_vs_analytic_plant_with_eq35():
    p = RobotParams.default()
    h = make_scenario("eq35", p)
    T = 1.0

    def gap(dt):
        n = round(T / dt)
        a = MujocoPlant(p).advance(0.0, X0, TAU, n, dt, "rk4", h)
        b = AnalyticPlant(p).advance(0.0, X0, TAU, n, dt, "rk4", h)
        return np.abs(a - b).max()

    e1, e2 = gap(1e-3), gap(5e-4)
    # MuJoCo holds qfrc_applied = M(q_i) h(t_i, x_i) over the step, the analytic plant evaluates h
    # at every RK4 stage (exact to O(dt^4)). The held force is h delayed by dt / 2 on average, so
    # the trajectories differ at first order: e(dt) ~ c dt, and halving dt halves the gap.
    assert 1.7 < e1 / e2 < 2.3, (e1, e2)
    # Size: the velocity gap is about (dt / 2) |h(T) - h(0)| plus the same for the drift of
    # M^-1(q) M(q_i); with |h_i| <= (l1 + l2) |f|_1 <= 0.85 * 4.5 ~ 3.8 rad/s^2 for eq. 35, a
    # generous first-order bound over T = 1 s is dt * 2 * sup|h| * (1 + T) ~ 1.5e-2 * dt / 1e-3;
    # measured: ~7e-4 at dt = 1e-3. And it is far above round-off, so h is really applied.
    h_sup = (p.l1 + p.l2) * 4.5
    assert e1 < 1e-3 * 2.0 * h_sup * (1.0 + T)
    assert e1 > 1e-6


def test_mujoco_plant_euler_is_first_order():
    p = RobotParams.default()
    h = make_scenario("eq35", p)
    ref = AnalyticPlant(p).advance(0.0, X0, TAU, 2000, 5e-4, "rk4", h)
    plant = MujocoPlant(p, integrator="euler")
    e1 = np.abs(plant.advance(0.0, X0, TAU, 500, 2e-3, "euler", h) - ref).max()
    e2 = np.abs(plant.advance(0.0, X0, TAU, 1000, 1e-3, "euler", h) - ref).max()
    # MuJoCo's (semi-implicit) Euler has global error O(dt); the reference's own error is ~1e-4
    # of e2, so the ratio is ~2.
    assert 1.7 < e1 / e2 < 2.3, (e1, e2)
    assert e2 < 0.05


def test_mujoco_plant_calls_h_at_step_start_times_and_states():
    p = RobotParams.default()
    calls = []

    def h(t, q, qd):
        calls.append((t, q.copy(), qd.copy()))
        return np.zeros(2)

    out = MujocoPlant(p).advance(2.5, X0, TAU, 4, 1e-2, "rk4", h)
    np.testing.assert_allclose([c[0] for c in calls], [2.5, 2.51, 2.52, 2.53], rtol=0, atol=1e-15)
    np.testing.assert_array_equal(calls[0][1], X0[:2])
    np.testing.assert_array_equal(calls[0][2], X0[2:])
    ref = AnalyticPlant(p).advance(2.5, X0, TAU, 4, 1e-2, "rk4", make_scenario("zero", p))
    np.testing.assert_allclose(out, ref, atol=1e-13)


def test_mujoco_plant_is_stateless_between_calls():
    p = RobotParams.default()
    plant = MujocoPlant(p)
    h = make_scenario("eq35", p)
    first = plant.advance(0.0, X0, TAU, 50, 1e-3, "rk4", h)
    plant.advance(3.0, -X0, -TAU, 20, 2e-3, "rk4", h)
    again = plant.advance(0.0, X0, TAU, 50, 1e-3, "rk4", h)
    np.testing.assert_array_equal(first, again)
    assert first.shape == (4,) and first.dtype == np.float64
    again[:] = 0.0  # a new array, not a view of MjData
    assert np.any(plant.data.qpos != 0.0)
    np.testing.assert_array_equal(plant.advance(0.0, X0, TAU, 0, 1e-3, "rk4", h), X0)
    np.testing.assert_allclose(
        plant.advance(0.0, X0, [0.0, 0.0], 10, 1e-3, "rk4", None),
        AnalyticPlant(p).advance(0.0, X0, [0.0, 0.0], 10, 1e-3, "rk4", make_scenario("zero", p)),
        rtol=0, atol=1e-13,
    )


def test_mujoco_plant_interface_and_to_dict():
    p = PARAM_SETS["small_subject"]
    plant = MujocoPlant(p, integrator="euler")
    assert isinstance(plant, Plant) and plant.compiled_integration() is False
    with pytest.warns(DeprecationWarning, match=r"MujocoPlant.compiled is deprecated since "
                                                r"rehabgp 0.6.0.*use compiled_integration"):
        assert plant.compiled is False
    assert plant.model.opt.integrator == mujoco.mjtIntegrator.mjINT_EULER
    assert MujocoPlant().model.opt.integrator == mujoco.mjtIntegrator.mjINT_RK4
    assert MujocoPlant().params == RobotParams.default()
    d = plant.to_dict()
    assert d["type"] == "MujocoPlant" and d["integrator"] == "euler"
    assert d["params"] == p.to_dict()
    np.testing.assert_allclose(plant.model.body_mass[1:], [p.m1, p.m2])


def test_mujoco_plant_validates_inputs():
    plant = MujocoPlant()
    h = make_scenario("zero", plant.params)
    ok = {"t": 0.0, "x": X0, "tau": TAU, "n_steps": 3, "dt": 1e-3, "method": "rk4", "h": h}
    plant.advance(**ok)
    with pytest.raises(ValueError, match="method 'euler' differs from the MujocoPlant integrator "
                                         "'rk4'"):
        plant.advance(**{**ok, "method": "euler"})
    with pytest.raises(ValueError, match=r"method 'rk4' differs .* integrator 'euler'"):
        MujocoPlant(integrator="euler").advance(**ok)
    cases = [
        ({"x": X0[:3]}, ValueError, r"^x must have shape \(4,?\)"),
        ({"x": [0.0, math.nan, 0.0, 0.0]}, ValueError, "^x must contain only finite values"),
        ({"tau": [1.0, 2.0, 3.0]}, ValueError, r"^tau must have shape \(2,?\)"),
        ({"tau": [math.inf, 0.0]}, ValueError, "^tau must contain only finite values"),
        ({"t": math.nan}, ValueError, "^t must be finite"),
        ({"dt": 0.0}, ValueError, re.escape("dt must be > 0.0, got 0.0")),
        ({"dt": -1e-3}, ValueError, re.escape("dt must be > 0.0, got -0.001")),
        ({"n_steps": -1}, ValueError, "n_steps must be >= 0, got -1"),
        ({"n_steps": 2.5}, TypeError, "n_steps must be an integer"),
        ({"method": "rk45"}, ValueError, "method must be one of 'rk4', 'euler', got 'rk45'"),
        ({"h": 3.0}, TypeError, "h must be callable"),
        ({"h": lambda t, q, qd: np.array([math.nan, 0.0])}, ValueError,
         re.escape("h(t, q, qd) must contain only finite values")),
        ({"h": lambda t, q, qd: np.zeros(3)}, ValueError, re.escape("h(t, q, qd) must have shape")),
    ]
    for change, exc, pattern in cases:
        with pytest.raises(exc, match=pattern):
            plant.advance(**{**ok, **change})
    with pytest.raises(ValueError, match="integrator must be one of 'rk4', 'euler', got 'RK4'"):
        MujocoPlant(integrator="RK4")
    with pytest.raises(TypeError, match="params must be a RobotParams"):
        MujocoPlant(params={"m1": 1.0})
