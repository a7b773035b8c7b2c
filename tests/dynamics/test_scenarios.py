"""Built-in unknown-dynamics scenarios against independent numpy evaluations of SPEC section 2."""

from __future__ import annotations

import json
import math
import sys

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

import rehabgp as rg
from rehabgp.dynamics import SCENARIOS, Scenario, make_scenario, resolve_reference

P = rg.RobotParams.default()

angles = st.floats(-math.pi, math.pi)
rates = st.floats(-5.0, 5.0)
times = st.floats(-100.0, 100.0)
subjects = st.tuples(st.floats(40.0, 120.0), st.floats(0.3, 0.55), st.floats(0.3, 0.55))
SETTINGS = settings(max_examples=60, deadline=None)


def _params(subject):
    mass, thigh, leg = subject
    return rg.RobotParams.from_anthropometry(mass, thigh, leg)


# --- independent evaluations of the printed and the physical formulas ----------------------
def jacobian_printed(p, q):
    """Eq. 6 exactly as printed (first column wrong on purpose, SPEC section 2)."""
    s1, c1 = math.sin(q[0]), math.cos(q[0])
    s12, c12 = math.sin(q[0] + q[1]), math.cos(q[0] + q[1])
    return np.array([[-p.l1 * s1 + p.l2 * s12, -p.l2 * s12],
                     [-p.l1 * c1 + p.l2 * c12, p.l2 * c12]])


def jacobian_true(p, q):
    """d fk / dq of fk = [l1 c1 + l2 c12, l1 s1 + l2 s12] (SPEC section 1)."""
    s1, c1 = math.sin(q[0]), math.cos(q[0])
    s12, c12 = math.sin(q[0] + q[1]), math.cos(q[0] + q[1])
    return np.array([[-p.l1 * s1 - p.l2 * s12, -p.l2 * s12],
                     [p.l1 * c1 + p.l2 * c12, p.l2 * c12]])


def mass_matrix(p, q):
    c2 = math.cos(q[1])
    m12 = p.m2 * (p.lc2**2 + p.l1 * p.lc2 * c2) + p.I2
    m11 = p.m1 * p.lc1**2 + p.m2 * (p.l1**2 + p.lc2**2 + 2 * p.l1 * p.lc2 * c2) + p.I1 + p.I2
    return np.array([[m11, m12], [m12, p.m2 * p.lc2**2 + p.I2]])


def h_eq35(p, t, q):
    return jacobian_printed(p, q) @ np.array([math.sin(t) + 1.0, 2.0 * math.cos(t) + 0.5])


def h_eq36(p, t, q):
    f = np.sign([math.sin(t) - math.cos(2.0 * t) + 1.0, 2.0 * math.cos(t) + 0.5])
    return jacobian_printed(p, q) @ f


def _close(a, b):
    np.testing.assert_allclose(a, b, rtol=1e-12, atol=1e-12)


# --- the paper's test functions ---------------------------------------------------------------
@SETTINGS
@given(t=times, q1=angles, q2=angles, qd1=rates, qd2=rates, subject=subjects)
def test_eq35_is_the_printed_formula(t, q1, q2, qd1, qd2, subject):
    p = _params(subject)
    _close(make_scenario("eq35", p)(t, [q1, q2], [qd1, qd2]), h_eq35(p, t, [q1, q2]))


@SETTINGS
@given(t=times, q1=angles, q2=angles, qd1=rates, qd2=rates, subject=subjects)
def test_eq36_is_the_printed_formula(t, q1, q2, qd1, qd2, subject):
    p = _params(subject)
    _close(make_scenario("eq36", p)(t, [q1, q2], [qd1, qd2]), h_eq36(p, t, [q1, q2]))


def test_eq35_and_eq36_use_the_printed_not_the_true_jacobian():
    q = np.array([0.4, -0.7])
    Jp, J = jacobian_printed(P, q), jacobian_true(P, q)
    assert np.abs(Jp[:, 0] - J[:, 0]).min() > 0.1  # the printed first column really differs
    f = np.array([math.sin(1.0) + 1.0, 2.0 * math.cos(1.0) + 0.5])
    h = make_scenario("eq35", P)(1.0, q, [0.0, 0.0])
    _close(h, Jp @ f)
    assert np.abs(h - J @ f).max() > 0.05


T_C = math.acos(-0.25)


@pytest.mark.parametrize(
    ("t_switch", "channel", "direction"),
    [(math.pi, 0, -1.0), (7 * math.pi / 6, 0, 1.0), (T_C, 1, -1.0), (2 * math.pi - T_C, 1, 1.0)],
)
def test_eq36_jumps_by_twice_a_printed_jacobian_column(t_switch, channel, direction):
    """sin t - cos 2t + 1 = sin t (1 + 2 sin t) vanishes at pi and 7 pi / 6; 2 cos t + 0.5 at
    cos t = -1/4. Across each zero exactly one sign flips, so h jumps by +-2 Jp[:, channel]."""
    q, qd = np.array([0.3, 0.9]), np.zeros(2)
    h = make_scenario("eq36", P)
    eps = 1e-7
    jump = h(t_switch + eps, q, qd) - h(t_switch - eps, q, qd)
    col = jacobian_printed(P, q)[:, channel]
    np.testing.assert_allclose(jump, 2.0 * direction * col, rtol=0, atol=1e-12)
    # and it is a step, not a steep ramp: both sides are already at +-1
    h_before = h(t_switch - eps, q, qd)
    _close(h_before, h(t_switch - 1e-3, q, qd))


def test_eq36_sign_of_zero_is_zero():
    # at t = 0 the first argument is sin 0 - cos 0 + 1 = 0 exactly: sign(0) = 0
    q = np.array([0.2, 0.5])
    _close(make_scenario("eq36", P)(0.0, q, [0.0, 0.0]), jacobian_printed(P, q)[:, 1])


# --- physical scenarios ------------------------------------------------------------------------
@SETTINGS
@given(t=times, q1=angles, q2=angles, qd1=rates, qd2=rates, subject=subjects)
def test_human_force_is_minus_minv_true_jt_f(t, q1, q2, qd1, qd2, subject):
    p = _params(subject)
    q = np.array([q1, q2])
    robot = rg.KneeRobot(p)
    # the model's M and J equal the SPEC formulas (J also d fk / dq numerically)
    _close(robot.mass_matrix(q), mass_matrix(p, q))
    _close(robot.jacobian(q), jacobian_true(p, q))
    # default force: offset + amplitude sin(omega t + phase), per channel
    f = np.array([0.0 + 10.0 * math.sin(1.3 * t), -20.0 + 15.0 * math.sin(2.1 * t + 0.5)])
    _close(rg.MultiSine(amplitude=(10.0, 15.0), omega=(1.3, 2.1), phase=(0.0, 0.5),
                        offset=(0.0, -20.0))(t)[0], f)
    expected = -np.linalg.solve(mass_matrix(p, q), jacobian_true(p, q).T @ f)
    h = make_scenario("human_force", p)(t, q, [qd1, qd2])
    np.testing.assert_allclose(h, expected, rtol=1e-10, atol=1e-10)


def test_human_force_jacobian_is_the_derivative_of_forward_kinematics():
    robot, q, e = rg.KneeRobot(P), np.array([0.3, -1.1]), 1e-6
    fk = robot.forward_kinematics
    fd = np.column_stack([(fk(q + e * d) - fk(q - e * d)) / (2 * e) for d in np.eye(2)])
    np.testing.assert_allclose(robot.jacobian(q), fd, atol=1e-8)


def test_human_force_custom_multisine_options():
    opts = dict(offset=(3.0, -5.0), amplitude=[[1.0, 2.0], [0.5, 4.0]],
                omega=[[1.0, 3.0], [2.0, 0.7]], phase=[[0.1, 0.2], [0.3, 0.4]])
    force = rg.MultiSine(**opts)
    t, q = 2.7, np.array([-0.4, 0.8])
    expected = -np.linalg.solve(mass_matrix(P, q), jacobian_true(P, q).T @ force(t)[0])
    np.testing.assert_allclose(make_scenario("human_force", P, **opts)(t, q, [0.0, 0.0]),
                               expected, rtol=1e-12, atol=1e-12)


def _friction(p, q, qd, b, fc, s):
    return -np.linalg.solve(mass_matrix(p, q), b * qd + fc * s)


@SETTINGS
@given(q1=angles, q2=angles, qd1=rates, qd2=rates, subject=subjects,
       b=st.tuples(st.floats(0.0, 2.0), st.floats(0.0, 2.0)),
       fc=st.tuples(st.floats(0.0, 2.0), st.floats(0.0, 2.0)),
       vs=st.floats(1e-3, 1.0))
def test_friction_is_minus_minv_viscous_plus_smoothed_coulomb(q1, q2, qd1, qd2, subject, b, fc,
                                                              vs):
    p = _params(subject)
    q, qd, b, fc = np.array([q1, q2]), np.array([qd1, qd2]), np.array(b), np.array(fc)
    h = make_scenario("friction", p, viscous=b, coulomb=fc, smoothing=vs)(1.0, q, qd)
    np.testing.assert_allclose(h, _friction(p, q, qd, b, fc, np.tanh(qd / vs)),
                               rtol=1e-10, atol=1e-12)


def test_friction_defaults_and_exact_sign_with_zero_smoothing():
    q = np.array([0.2, 0.6])
    b, fc = np.array([0.5, 0.3]), np.array([0.4, 0.2])
    for qd in ([1e-9, -1e-9], [0.003, -0.02], [0.0, 2.0], [-1.0, 0.0]):
        qd = np.array(qd)
        exact = make_scenario("friction", P, smoothing=0.0)(0.0, q, qd)
        _close(exact, _friction(P, q, qd, b, fc, np.sign(qd)))
        _close(make_scenario("friction", P)(0.0, q, qd),
               _friction(P, q, qd, b, fc, np.tanh(qd / 0.01)))
    # at a tiny velocity the exact sign gives the full Coulomb level, tanh almost none
    qd = np.array([1e-9, -1e-9])
    smooth = make_scenario("friction", P)(0.0, q, qd)
    exact = make_scenario("friction", P, smoothing=0.0)(0.0, q, qd)
    assert np.abs(exact).max() > 1e3 * np.abs(smooth).max()
    # and at rest both vanish
    _close(make_scenario("friction", P, smoothing=0.0)(0.0, q, [0.0, 0.0]), [0.0, 0.0])


@SETTINGS
@given(t=times, q1=angles, q2=angles, qd1=rates, qd2=rates)
def test_zero_is_zero(t, q1, q2, qd1, qd2):
    h = make_scenario("zero", P)(t, [q1, q2], [qd1, qd2])
    assert h.shape == (2,)
    assert np.all(h == 0.0)


# --- registry and errors ------------------------------------------------------------------------
def test_registry_names():
    assert set(SCENARIOS) == {"zero", "eq35", "eq36", "human_force", "friction", "patient"}
    for name in SCENARIOS:
        s = make_scenario(name, P)
        assert isinstance(s, Scenario if name != "patient" else rg.dynamics.PatientDynamics)
        assert s.name == name
        assert s.to_dict()["name"] == name
        json.dumps(s.to_dict())


def test_unknown_name_lists_the_known_names():
    with pytest.raises(ValueError) as info:
        make_scenario("eq37", P)
    assert str(info.value) == ("unknown dynamics 'eq37'; known scenarios: eq35, eq36, friction, "
                               "human_force, patient, zero")


@pytest.mark.parametrize(("name", "options"), [
    ("eq35", {"amplitude": 1.0}),
    ("zero", {"x": 1}),
    ("friction", {"viscosity": (1.0, 1.0)}),
    ("friction", {"smoothing": "fast"}),
    ("human_force", {"frequency": 2.0}),
])
def test_bad_option_names_and_types_name_the_scenario(name, options):
    with pytest.raises(ValueError, match=f"bad options for scenario '{name}'"):
        make_scenario(name, P, **options)


@pytest.mark.parametrize(("name", "options"), [
    ("friction", {"viscous": (-1.0, 0.0)}),
    ("friction", {"smoothing": -0.1}),
    ("friction", {"coulomb": (1.0, 2.0, 3.0)}),
    ("human_force", {"amplitude": (1.0, 2.0, 3.0)}),
])
def test_bad_option_values_name_the_scenario(name, options):
    with pytest.raises(ValueError, match=f"scenario '{name}'"):
        make_scenario(name, P, **options)


def test_bad_option_values_are_value_errors():
    with pytest.raises(ValueError, match="viscous and coulomb must be >= 0"):
        make_scenario("friction", P, viscous=(-1.0, 0.0))
    with pytest.raises(ValueError, match="smoothing must be >= 0"):
        make_scenario("friction", P, smoothing=-0.1)


def test_scenario_call_validates_its_arguments():
    h = make_scenario("eq35", P)
    with pytest.raises(ValueError, match="q"):
        h(0.0, [0.0, 0.0, 0.0], [0.0, 0.0])
    with pytest.raises(ValueError, match="qd"):
        h(0.0, [0.0, 0.0], [0.0])


def test_wrong_spec_type_is_a_type_error():
    with pytest.raises(TypeError, match="dynamics must be"):
        make_scenario(3.5, P)


# --- "module:function" references ---------------------------------------------------------
USER_MODULE = """
import numpy as np
CONSTANT = 3.0

def h(t, q, qd):
    return np.array([t + q[0], qd[1]])
"""


@pytest.fixture
def user_dir(tmp_path):
    (tmp_path / "user_h.py").write_text(USER_MODULE)
    pkg = tmp_path / "userpkg"
    pkg.mkdir()
    (pkg / "__init__.py").write_text("")
    (pkg / "dyn.py").write_text(USER_MODULE)
    (tmp_path / "broken.py").write_text("raise RuntimeError('boom at import')\n")
    return tmp_path


@pytest.mark.parametrize("ref", ["user_h.py:h", "user_h:h", "userpkg.dyn:h", "userpkg/dyn.py:h"])
def test_reference_resolves_relative_to_base_dir(user_dir, ref):
    path_before = list(sys.path)
    fn = make_scenario(ref, P, base_dir=user_dir)
    assert sys.path == path_before
    np.testing.assert_array_equal(fn(1.5, np.array([0.25, 0.0]), np.array([0.0, -2.0])),
                                  [1.75, -2.0])
    assert resolve_reference(ref, base_dir=str(user_dir))(0.0, [1.0, 0.0], [0.0, 4.0])[1] == 4.0


def test_reference_runs_in_simulate(user_dir):
    fn = make_scenario("user_h.py:h", P, base_dir=user_dir)
    r = rg.simulate(0.01, 1e-3, dynamics=fn)
    assert r.metadata["loop"] == "python"
    np.testing.assert_allclose(r.h[:, 0], r.t + r.q[:, 0], rtol=0, atol=1e-15)


@pytest.mark.parametrize(("ref", "match"), [
    ("no_such_module_xyz:h", "imports the Python module 'no_such_module_xyz' by name"),
    ("user_h.py:nope", "has no callable named 'nope'"),
    ("user_h.py:CONSTANT", "has no callable named 'CONSTANT'"),
    ("broken.py:h", "while importing .*broken.py: raised RuntimeError: boom at import"),
    ("a:b:c", "must look like 'module:function'"),
])
def test_reference_errors(user_dir, ref, match):
    with pytest.raises(ValueError, match=match):
        make_scenario(ref, P, base_dir=user_dir)


def test_reference_errors_without_base_dir():
    with pytest.raises(ValueError, match="must look like 'module:function'"):
        resolve_reference("user_h.py")
    with pytest.raises(ValueError, match="could not import module"):
        resolve_reference("definitely_missing_mod_abc:h")
    with pytest.raises(ValueError, match="module:function"):
        resolve_reference(None)


def test_reference_does_not_accept_options(user_dir):
    with pytest.raises(ValueError, match="options are not accepted"):
        make_scenario("user_h.py:h", P, base_dir=user_dir, scale=2.0)


# --- rebinding, pass-through, metadata -------------------------------------------------------
def test_with_params_rebinds_lengths():
    longer = P.replace(l1=P.l1 + 0.1)
    h0 = make_scenario("eq35", P)
    h1 = h0.with_params(longer)
    assert h1.plant_params is longer and h0.plant_params is P
    t, q = 0.8, np.array([0.5, -0.3])
    f1 = math.sin(t) + 1.0
    # only Jp's l1 terms change: delta h = 0.1 * [-s1, -c1] * f1
    np.testing.assert_allclose(h1(t, q, [0, 0]) - h0(t, q, [0, 0]),
                               0.1 * f1 * np.array([-math.sin(q[0]), -math.cos(q[0])]),
                               rtol=1e-9, atol=1e-13)
    _close(h1(t, q, [0, 0]), h_eq35(longer, t, q))
    # make_scenario with a Scenario rebinds it to the given params, options refused
    _close(make_scenario(h0, longer)(t, q, [0, 0]), h1(t, q, [0, 0]))
    with pytest.raises(ValueError, match="options cannot be given"):
        make_scenario(h0, P, viscous=(1.0, 1.0))


def test_with_params_keeps_options_and_uses_the_new_mass_matrix():
    heavy = P.replace(m2=2.0 * P.m2)
    f0 = make_scenario("friction", P, viscous=(1.0, 2.0), coulomb=(0.0, 0.0))
    f1 = f0.with_params(heavy)
    assert f1.options == f0.options
    q, qd = np.array([0.1, 0.4]), np.array([0.7, -0.3])
    _close(f1(0.0, q, qd), _friction(heavy, q, qd, np.array([1.0, 2.0]), 0.0, 0.0))


def test_callable_passes_through_unchanged():
    def my_h(t, q, qd):
        return np.zeros(2)

    assert make_scenario(my_h, P) is my_h
    with pytest.raises(ValueError, match="options cannot be given"):
        make_scenario(my_h, P, scale=1.0)


def test_to_dict_records_options_and_round_trips():
    hf = make_scenario("human_force", P, offset=(1.0, -2.0), amplitude=(3.0, 4.0),
                       omega=(0.5, 0.25), phase=(0.0, 1.0))
    d = hf.to_dict()
    json.dumps(d)
    assert d["name"] == "human_force"
    assert d["options"]["offset"] == [1.0, -2.0]
    assert d["options"]["amplitude"] == [[3.0], [4.0]]
    assert d["options"]["omega"] == [[0.5], [0.25]]
    assert d["options"]["phase"] == [[0.0], [1.0]]

    fr = make_scenario("friction", P, viscous=(0.1, 0.2), coulomb=(0.3, 0.4), smoothing=0.0)
    assert fr.to_dict() == {"name": "friction", "options": {
        "viscous": [0.1, 0.2], "coulomb": [0.3, 0.4], "smoothing": 0.0}}
    assert make_scenario("friction", P).to_dict()["options"] == {
        "viscous": [0.5, 0.3], "coulomb": [0.4, 0.2], "smoothing": 0.01}

    # the description rebuilds the same scenario
    for s in (hf, fr, make_scenario("human_force", P)):
        d = json.loads(json.dumps(s.to_dict()))
        again = make_scenario(d["name"], P, **d["options"])
        np.testing.assert_array_equal(again.coeffs, s.coeffs)
        assert again.kernel is s.kernel


def test_simulate_records_the_scenario_bound_to_the_true_plant():
    true = P.replace(l1=P.l1 * 1.2)
    r = rg.simulate(0.01, 1e-3, params=P, true_params=true, dynamics="friction",
                    dynamics_options={"viscous": (0.2, 0.1)}, qd0=(0.5, -0.5))
    assert r.metadata["dynamics"] == {"name": "friction", "options": {
        "viscous": [0.2, 0.1], "coulomb": [0.4, 0.2], "smoothing": 0.01}}
    expected = make_scenario("friction", true, viscous=(0.2, 0.1))
    _close(r.h[0], expected(0.0, [0.0, 0.0], [0.5, -0.5]))
