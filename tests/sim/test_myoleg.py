"""The MyoLeg plant: its h_true against MuJoCo's own muscle quantities, its rigid-body system
against the analytic plant, the exactness of the reduction, and the whole pipeline."""

import json
import math

import numpy as np
import pytest

pytest.importorskip("mujoco")
pytest.importorskip("myo_sim")

import mujoco

import rehabgp as rg
from rehabgp.cli import main
from rehabgp.experiments.config import ConfigError, load_config, validate_config
from rehabgp.experiments.preflight import check_experiment
from rehabgp.experiments.runner import planned_outputs
from rehabgp.robot import kernels as K
from rehabgp.sim.myoleg import KNEE_EXTENSORS, MyoLegPlant, _dense_moment

#: the robot with the MyoLeg's segment lengths (hip-knee and knee-ankle centres): the plant
#: ignores l1 and l2 (the joints are the leg's), the analytic plant needs them
PARAMS = rg.RobotParams.default().replace(l1=0.404427, l2=0.400125)


def _states(n, seed=0):
    """Random states and torques inside the seated range of motion, away from the knee's
    anatomical limits (0 and 120 deg of flexion), where no limit constraint acts."""
    rng = np.random.default_rng(seed)
    for _ in range(n):
        x = np.r_[rng.uniform(-0.4, 0.4), rng.uniform(-1.8, -0.2), rng.uniform(-2, 2, 2)]
        yield x, rng.uniform(-20, 20, 2)


def _qdd(plant, x, tau):
    plant.advance(0.0, x, tau, 1, 1e-4, "rk4", None)
    return plant.last_qdd.copy()


def test_robot_segments_are_the_analytic_plant():
    plant = MyoLegPlant(PARAMS, muscles="none", segments="robot")
    m, lay = plant.model, plant.layout
    # the MyoLeg's knee axis is tilted 4 deg out of the sagittal plane, which the planar
    # robot cannot be; turned parallel to the hip's (both in the femur's frame at knee 0) the
    # model must be SPEC's rigid-body system
    tilt = math.degrees(math.acos(abs(m.jnt_axis[lay["knee"]] @ m.jnt_axis[lay["hip"]])))
    assert 3.5 < tilt < 4.5
    m.jnt_axis[lay["knee"]] = -m.jnt_axis[lay["hip"]]
    for x, tau in _states(40):
        want = np.array(K.acceleration(PARAMS.packed(), *x, *tau, 0.0, 0.0))
        # what remains: the hip-knee and knee-ankle lines leave the plane by 3e-3 rad, which
        # shortens the links' in-plane lever arms by a relative 5e-6; plus round-off
        np.testing.assert_allclose(_qdd(plant, x, tau), want, rtol=1e-4, atol=1e-4)


def test_h_true_of_the_robot_segments_is_zero_along_a_run():
    plant = MyoLegPlant(PARAMS, muscles="none", segments="robot")
    plant.model.jnt_axis[plant.layout["knee"]] = -plant.model.jnt_axis[plant.layout["hip"]]
    ref = rg.MultiSine(amplitude=[0.2, 0.3], omega=[2.0, 3.0], offset=[0.0, -1.0])
    res = rg.simulate(1.0, 1e-3, params=PARAMS, plant=plant, q0=(0.0, -1.0),
                      controller=rg.FeedbackLinearization(reference=ref))
    assert res.metadata["plant"]["type"] == "MyoLegPlant"
    qdd = np.gradient(res.qd, res.t, axis=0)
    # the nominal model is the plant: h_true is round-off against accelerations of ~10 rad/s^2
    assert np.abs(res.h_true).max() < 1e-3 * np.abs(qdd).max()


@pytest.mark.parametrize("options", [{}, {"posture": "supine"},
                                     {"held": {"hip_adduction": 0.15, "ankle_angle": 0.2}}])
def test_h_true_is_the_passive_muscle_moments(options):
    """The muscles' share of h_true (with minus without muscles, same state and torque) equals
    the reduced inertia's inverse applied to the muscles' moments at hip and knee, computed
    from MuJoCo's muscle lengths, forces and moment arms."""
    leg = MyoLegPlant(PARAMS, **options)
    bones = MyoLegPlant(PARAMS, muscles="none", **options)
    m, d, lay = leg.model, leg.data, leg.layout
    muscles = np.array(sorted(lay["muscles"].values()))
    n_checked = 0
    for x, tau in _states(12, seed=1):
        if options.get("posture") == "supine":
            x[0] += 0.6  # hip flexed ~35 deg, inside the supine range of motion
        diff = _qdd(leg, x, tau) - _qdd(bones, x, tau)
        leg.reset(x)
        mujoco.mj_forward(m, d)
        # muscle force from its length: MuJoCo's passive force-length curve at zero activation
        for i in muscles:
            bias = mujoco.mju_muscleBias(d.actuator_length[i], m.actuator_lengthrange[i],
                                         m.actuator_acc0[i], m.actuator_biasprm[i, :9])
            assert d.actuator_force[i] == pytest.approx(bias, rel=1e-9, abs=1e-9)
        moment = _dense_moment(mujoco, m, d)
        qfrc = moment[muscles].T @ d.actuator_force[muscles]
        motors = np.zeros(m.nv)
        for a, dof, g in zip(lay["motors"], (lay["hip_dof"], lay["knee_dof"]), (1.0, -1.0),
                             strict=True):
            motors[dof] = g * d.ctrl[a]
        np.testing.assert_allclose(d.qfrc_actuator, qfrc + motors, rtol=1e-9, atol=1e-9)
        if np.any(d.efc_type[:d.nefc] != mujoco.mjtConstraint.mjCNSTR_EQUALITY):
            continue  # a joint limit engaged: the response is not linear in the force
        M = np.zeros((m.nv, m.nv))
        mujoco.mj_fullM(m, d, M)
        J = d.efc_J[:d.nefc * m.nv].reshape(d.nefc, m.nv)
        Minv = np.linalg.inv(M)
        # MuJoCo's soft equality constraints (the knee's couplings): the response of qacc to a
        # generalised force is M^-1 - M^-1 J^T (J M^-1 J^T + R)^-1 J M^-1
        P = Minv - Minv @ J.T @ np.linalg.solve(J @ Minv @ J.T + np.diag(d.efc_R[:d.nefc]),
                                                J @ Minv)
        dofs = [lay["hip_dof"], lay["knee_dof"]]
        want = (P @ qfrc)[dofs] * np.array([1.0, -1.0])  # SPEC's q2 is minus the knee angle
        # the Newton solver's tolerance (1e-8) and round-off
        np.testing.assert_allclose(diff, want, rtol=1e-5, atol=1e-6 * np.abs(want).max())
        # the same as the muscles' moments at hip and knee (N m), the coupled joints following
        # the knee rigidly (their polynomials' slopes G): the couplings' softness leaves ~1 %
        G = np.zeros((m.nv, 2))
        G[lay["hip_dof"], 0] = G[lay["knee_dof"], 1] = 1.0
        knee = d.qpos[lay["knee_qpos"]]
        for _, dof, c in lay["coupled"]:
            G[dof, 1] = c[1:] @ (np.arange(1, 5) * knee ** np.arange(4))
        moments = G.T @ qfrc
        rigid = np.linalg.solve(G.T @ M @ G, moments) * np.array([1.0, -1.0])
        np.testing.assert_allclose(diff, rigid, rtol=0.03, atol=0.01 * np.abs(rigid).max())
        n_checked += np.abs(moments).max() > 1.0
    assert n_checked >= 6  # the muscles did act


def test_the_reduction_is_exact_up_to_the_pins_compliance():
    held = {"hip_adduction": 0.2, "hip_rotation": -0.15, "ankle_angle": 0.2}
    reduced, full = MyoLegPlant(PARAMS, held=held), MyoLegPlant(PARAMS, held=held,
                                                                 reduced=False)
    assert full.model.nv > 3 * reduced.model.nv and full.model.nu > 2 * reduced.model.nu
    assert reduced.offsets == pytest.approx(full.offsets, abs=1e-12)
    for x, tau in _states(10, seed=2):
        # the unreduced model holds the removed joints by equality constraints as stiff as the
        # knee's couplings: the ankle muscles' forces strain them by up to 1 % of qdd
        np.testing.assert_allclose(_qdd(reduced, x, tau), _qdd(full, x, tau), rtol=2e-2,
                                   atol=0.05)


@pytest.mark.parametrize("posture, c1", [("seated", -math.pi / 2), ("supine", 0.0)])
def test_q1_is_the_thigh_angle_from_the_horizontal(posture, c1):
    plant = MyoLegPlant(PARAMS, posture=posture, muscles="none")
    assert plant.offsets[0] == pytest.approx(c1, abs=1e-3)
    m, d = plant.model, plant.data
    for q1 in (-0.3, 0.0, 0.4):
        plant.reset([q1, -1.0, 0.0, 0.0])
        mujoco.mj_kinematics(m, d)
        up = np.array([0.0, 0.0, 1.0])
        femur = m.body("femur_r").id
        hip = d.xpos[femur]
        # the knee's centre fixed to the femur (the tibia also slides by a few mm with the knee
        # angle, the coupled translations): it rises above the hip by l1 sin q1
        knee = hip + d.xmat[femur].reshape(3, 3) @ m.body_pos[m.body("tibia_r").id]
        assert (knee - hip) @ up == pytest.approx(np.linalg.norm(knee - hip) * math.sin(q1),
                                                  abs=1e-6)


def test_a_call_continues_from_the_previous_one_or_its_start():
    plant = MyoLegPlant(PARAMS, muscles="reflex")
    x, tau = np.array([0.1, -1.0, 0.5, -3.0]), np.array([5.0, -3.0])
    x1 = plant.advance(0.0, x, tau, 2, 1e-3, "euler", None)
    x2 = plant.advance(2e-3, x1, tau, 2, 1e-3, "euler", None)
    act = plant.data.act.copy()
    # from where the last call started (gp_online's next segment): the same as before
    again = plant.advance(2e-3, x1, tau, 2, 1e-3, "euler", None)
    np.testing.assert_array_equal(again, x2)
    np.testing.assert_array_equal(plant.data.act, act)
    # a new start forgets the activation and the reflex's delay line
    plant.advance(0.0, x, tau, 2, 1e-3, "euler", None)
    assert not np.array_equal(plant.data.act, act)


def test_the_stretch_reflex_excites_the_extensors_after_its_delay():
    plant = MyoLegPlant(PARAMS, muscles="reflex", reflex={"gain": 3.0, "threshold": 0.5,
                                                          "delay": 0.004})
    ext = [plant.layout["muscles"][n] for n in KNEE_EXTENSORS]
    x = np.array([0.0, -0.6, 0.0, 0.0])
    rates, excitation = [], []
    for k in range(60):  # a flexing torque at the knee: the quadriceps stretch faster and faster
        rates.append(-x[3])
        x = plant.advance(k * 1e-3, x, np.array([0.0, -40.0]), 1, 1e-3, "euler", None)
        excitation.append(plant.data.ctrl[ext].copy())
    rates, excitation = np.array(rates), np.array(excitation)
    assert rates.max() > 2.0
    # excited exactly when the flexion rate 4 ticks (the 4 ms delay) earlier beat the threshold
    delayed = np.r_[np.zeros(4), rates[:-4]]
    np.testing.assert_array_equal(excitation[:, 0] > 0, delayed > 0.5)
    assert np.all(excitation <= 1.0) and np.all(excitation[:, 0, None] == excitation)
    assert np.all(plant.data.act[ext] > 0)  # the activation dynamics follow the excitation


def test_emg_activations_excite_flexors_and_extensors():
    t = np.linspace(0.0, 1.0, 11)
    plant = MyoLegPlant(PARAMS, muscles="emg", activations=(t, 0.5 * t, 1.0 - t))
    plant.advance(0.35, np.array([0.0, -1.0, 0.0, 0.0]), np.zeros(2), 1, 1e-3, "euler", None)
    lay = plant.layout["muscles"]
    assert plant.data.ctrl[lay["bflh_r"]] == pytest.approx(0.175)
    assert plant.data.ctrl[lay["vaslat_r"]] == pytest.approx(0.65)
    with pytest.raises(ValueError, match="activations"):
        MyoLegPlant(PARAMS, muscles="emg")


def test_configuration_errors_name_the_key():
    with pytest.raises(ConfigError, match=r"\[plant.myoleg\] is for \[plant\] type"):
        validate_config({"plant": {"myoleg": {"posture": "seated"}}})
    with pytest.raises(ConfigError, match=r"\[plant.myoleg\] unknown key"):
        validate_config({"plant": {"type": "myoleg", "myoleg": {"pose": "seated"}}})
    cfg = validate_config({"plant": {"type": "myoleg", "myoleg": {"posture": "standing"}}})
    with pytest.raises(ConfigError, match=r"\[plant.myoleg\] posture"):
        check_experiment(cfg)
    cfg = validate_config({"plant": {"type": "myoleg", "myoleg": {"muscles": "emg"}}})
    with pytest.raises(ConfigError, match="source = 'emg'"):
        check_experiment(cfg)
    setup = check_experiment(validate_config({"plant": {"type": "myoleg"}}))
    assert isinstance(setup.plant, MyoLegPlant) and setup.sim_kwargs["plant"] is setup.plant
    # the EMG front end's activations (1 kHz) become the plant's excitations
    setup = check_experiment(validate_config({"plant": {"type": "myoleg",
                                                        "myoleg": {"muscles": "emg"}},
                                              "reference": {"source": "emg"}}))
    table = setup.plant._table
    np.testing.assert_allclose(table[:, 1], setup.emg.activation[::round(setup.emg.fs / 1e3), 0])
    assert table[:, 2].max() > 0.1


TOML = """
[experiment]
name = "leg"
tasks = ["identification", "control"]
[robot.params]
l1 = 0.4044
l2 = 0.4001
[plant]
type = "myoleg"
[dynamics]
name = "zero"
[plant.params]
m1 = 2.0
m2 = 1.5
[simulation]
dt = 1e-3
control_dt = 1e-3
q0 = [0.0, -1.0]
[estimator]
nu = 60.0
[identification]
T = 6.0
excitation = "designed"
target = "corrected"
[identification.envelope]
q_max = [0.2, 0.25]
qd_max = [1.0, 1.2]
period = 6.0
n_tones = 3
centre = [0.0, -1.0]
[control]
T = 3.0
compensations = ["none", "gp"]
[[control.exercises]]
name = "slow"
amplitude = [0.1, 0.15]
omega = [2.0, 2.5]
offset = [0.0, -1.0]
"""


@pytest.mark.slow
def test_run_then_identify_its_exported_recording(tmp_path):
    cfg_path = tmp_path / "leg.toml"
    cfg_path.write_text(TOML)
    out = tmp_path / "run"
    assert main(["run", str(cfg_path), "--out", str(out), "--quiet"]) == 0
    cfg = load_config(cfg_path)
    for name in planned_outputs(cfg):  # the analytic plant's files: they depend on the tasks
        assert (out / name).is_file(), name
    metrics = json.loads((out / "metrics.json").read_text())
    assert metrics["control"]["rms_error"]["gp"][1] < metrics["control"]["rms_error"]["none"][1]
    # the identification's log as a robot's recording, identified offline
    from rehabgp.experiments.pipeline import run_identification

    ident = run_identification(cfg)
    csv = ident.result.to_csv(tmp_path / "leg.csv", columns=("t", "y_q1", "y_q2", "tau1",
                                                               "tau2"))
    rec_cfg = tmp_path / "rec.toml"
    rec_cfg.write_text(TOML + '[recording]\nq1 = "y_q1"\nq2 = "y_q2"\n')
    assert main(["identify", str(csv), "--config", str(rec_cfg), "--out",
                 str(tmp_path / "identified"), "--quiet"]) == 0
    assert (tmp_path / "identified" / "gp.npz").is_file()
