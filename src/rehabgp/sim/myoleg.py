"""A third-party musculoskeletal leg as the patient: MyoSuite's MyoLeg with the robot attached.

The model is the MyoLeg of the ``myo-sim`` package (MyoSuite's MuJoCo models, Apache-2.0;
derived from Rajagopal et al. 2016, IEEE TBME 63(10)), read from the package's own MJCF files
through its public builder ``myo_sim.FRAGMENT_SPEC_BUILDERS["myolegs"]`` (nothing is downloaded)
and edited with ``mujoco.MjSpec``:

- the pelvis is fixed to the world; the posture sets its pitch: ``seated`` (trunk upright, thigh
  horizontal at 90 deg hip flexion) or ``supine`` (lying on the back, thigh horizontal at 0 deg);
- the robot's two links (:class:`RobotParams`, the plant's true parameters) are welded to the
  right femur and tibia: their masses and inertias are added to the bones' (a slender link along
  the hip-knee and knee-ankle lines, inertia ``I`` about the flexion axis as in
  :mod:`rehabgp.robot.mjcf`);
- the robot's motors drive ``hip_flexion_r`` and ``knee_angle_r`` (gear +1 and -1: SPEC's
  torques); the knee keeps the model's coupled tibial translations and rotations and the
  patella (joint equality constraints on the knee angle), which the quadriceps' paths need;
- the leg's other joints are held at configured angles by *removing* their degrees of freedom:
  the body frame is rotated by the held rotations and the remaining hip-flexion axis is
  re-expressed in it (``R_z(f) R_x(a) R_y(r) = (R_x(a) R_y(r)) R_{u}(f)`` with
  ``u = (R_x(a) R_y(r))^T z``), which is exact, where an equality constraint would be soft and
  cost a solver row per joint;
- the reduction: the left leg is deleted (the pelvis is fixed, so it cannot act on the right),
  the muscles whose moment arms on every remaining degree of freedom are zero (they span only
  the welded ankle and foot: their force is internal to one rigid body) are deleted, which is
  exact too; every right-leg muscle that crosses the hip or the knee is kept, with its own
  tendon path and force-length-velocity curves; contacts are disabled (the leg hangs free, the
  fragment has no floor). ``reduced=False`` builds the unreduced bilateral model with every
  muscle, contacts on and the held joints pinned by equality constraints, for measuring what
  the reduction costs (docs/myoleg.md).

Mapping to SPEC's coordinates (x forward, y up, angles counterclockwise seen from the right,
q1 of the thigh from the horizontal, q2 of the shank relative to the thigh)::

    q1 = hip_flexion_r + c1,    q2 = c2 - knee_angle_r

with ``c1`` the angle of the hip-knee line in the sagittal plane at zero hip flexion (about
-90 deg seated, 0 deg supine) and ``c2`` the angle between the knee-ankle and the hip-knee lines
at zero knee angle (about 0: ``q2 = 0`` is the extended knee, ``q2 < 0`` flexion), both computed
from the compiled model (:attr:`MyoLegPlant.offsets`). Hip flexion is exactly a rotation about
the plane's normal; the knee's axis is tilted 4 deg and the coupled tibial motion adds a small
out-of-plane component, which the true unknown dynamics contains.

MuJoCo and myo-sim are optional (the ``myoleg`` extra); they are imported only when a
:class:`MyoLegPlant` is built.
"""

from __future__ import annotations

import math
import warnings
from collections.abc import Mapping

import numpy as np

from rehabgp._validation import as_array, check_choice, check_real, describe
from rehabgp.dynamics.patient_kernels import reflex_torque, table_value
from rehabgp.robot.kernels import mass_times
from rehabgp.robot.mjcf import import_mujoco
from rehabgp.robot.params import RobotParams
from rehabgp.sim.plants import Plant

__all__ = ["HELD_JOINTS", "INTEGRATORS", "MUSCLES", "POSTURES", "MyoLegPlant",
           "build_myoleg_model"]

#: posture -> pitch of the pelvis about its lateral axis, rad (backward tilt positive)
POSTURES = {"seated": 0.0, "supine": math.pi / 2}
#: the right leg's joints held fixed, with their default angles in rad (0: the model's
#: neutral posture); configured by the name without the "_r"
HELD_JOINTS = {"hip_adduction": 0.0, "hip_rotation": 0.0, "ankle_angle": 0.0,
               "subtalar_angle": 0.0, "mtp_angle": 0.0}
#: what drives the muscles: nothing (passive: zero excitation, the default), the stretch
#: reflex of the knee extensors, the EMG front end's activations, or no muscles at all
MUSCLES = ("passive", "reflex", "emg", "none")
#: MuJoCo integrators offered (MJCF spelling in the values)
INTEGRATORS = {"euler": "Euler", "implicitfast": "implicitfast", "implicit": "implicit",
               "rk4": "RK4"}
#: the knee's extensors (the reflex and the EMG extensor channel) and flexors (EMG flexors)
KNEE_EXTENSORS = ("recfem_r", "vasint_r", "vaslat_r", "vasmed_r")
KNEE_FLEXORS = ("bflh_r", "bfsh_r", "semimem_r", "semiten_r")

_MISSING = ("the MyoLeg plant needs the myo-sim package (MyoSuite's models); install the "
            "'myoleg' extra: pip install 'rehabgp[myoleg]'")
#: a muscle whose moment arm is below this on every kept degree of freedom spans none (m)
_ZERO_ARM = 1e-9
#: the model's upright pelvis (OpenSim axes: x forward, y up, z right) in the world: its
#: Euler angles rotate it 90 deg about x then 90 deg about z (up to 0.05 deg): pelvis
#: x -> world -y, y -> world z, z -> world -x (columns); the posture pitches it about its z,
#: and SPEC's plane is this frame's x-y plane
_UPRIGHT = np.array([[0.0, 0.0, -1.0], [-1.0, 0.0, 0.0], [0.0, 1.0, 0.0]])


def _import_myo_sim():
    try:
        import myo_sim
    except ImportError as exc:
        raise ImportError(_MISSING) from exc
    return myo_sim


def _quat(mj, axis, angle) -> np.ndarray:
    q = np.zeros(4)
    mj.mju_axisAngle2Quat(q, np.asarray(axis, float), float(angle))
    return q


def _qmul(mj, a, b) -> np.ndarray:
    out = np.zeros(4)
    mj.mju_mulQuat(out, np.asarray(a, float), np.asarray(b, float))
    return out


def _qmat(mj, q) -> np.ndarray:
    out = np.zeros(9)
    mj.mju_quat2Mat(out, np.asarray(q, float))
    return out.reshape(3, 3)


def _hold(mj, spec, body, angles: dict, keep: str | None) -> None:
    """Remove the joints of ``body`` other than ``keep``, held at ``angles`` (exactly).

    The joints' transforms compose in order: ``B T_1 ... T_n``. With ``P`` the held ones before
    the kept joint ``k`` and ``S`` those after, ``B P T_k S = (B P S) (S^-1 T_k S)``: the body
    frame becomes ``B P S`` and the kept hinge's axis ``S^-1 axis_k``. Everything inside the
    body (inertia, geoms, sites, children) is expressed after all joints and stays.
    """
    joints = list(body.joints)
    names = [j.name for j in joints]
    k = names.index(keep) if keep is not None else len(joints)
    pre, post = np.array([1.0, 0, 0, 0]), np.array([1.0, 0, 0, 0])
    for i, j in enumerate(joints):
        if i == k:
            continue
        if j.type != mj.mjtJoint.mjJNT_HINGE or np.any(j.pos != 0) or j.ref != 0:
            raise ValueError(f"cannot hold joint {j.name!r}: only hinges through the body "
                             f"origin with ref 0 are supported")
        angle = angles[j.name]
        lo, hi = j.range
        if j.limited and not lo <= angle <= hi:
            raise ValueError(f"held angle of {j.name[:-2]!r} must lie in its range "
                             f"[{lo:.4g}, {hi:.4g}] rad, got {angle!r}")
        r = _quat(mj, j.axis, angle)
        if i < k:
            pre = _qmul(mj, pre, r)
        else:
            post = _qmul(mj, post, r)
    body.quat = _qmul(mj, body.quat, _qmul(mj, pre, post))
    if keep is not None:
        kept = joints[k]
        kept.axis = _qmat(mj, post).T @ np.asarray(kept.axis, float)
    for i, j in enumerate(joints):
        if i != k:
            spec.delete(j)


def _inertia_tensor(mj, diag, iquat) -> np.ndarray:
    r = _qmat(mj, iquat)
    return r @ np.diag(diag) @ r.T


def _link_tensor(axis, normal, inertia: float) -> np.ndarray:
    """A slender link along ``axis`` with ``inertia`` about ``normal`` (out of plane) and about
    the third axis, half of it about its own axis (the convention of rehabgp.robot.mjcf)."""
    u = axis / np.linalg.norm(axis)
    n = normal - (normal @ u) * u
    n /= np.linalg.norm(n)
    w = np.cross(n, u)
    return inertia * (np.outer(n, n) + np.outer(w, w) + 0.5 * np.outer(u, u))


def _set_inertial(body, mass: float, com, tensor) -> None:
    body.explicitinertial = True
    body.mass = float(mass)
    body.ipos = np.asarray(com, float)
    body.iquat = np.array([1.0, 0, 0, 0])
    body.inertia = np.zeros(3)
    body.fullinertia = np.array([tensor[0, 0], tensor[1, 1], tensor[2, 2], tensor[0, 1],
                                 tensor[0, 2], tensor[1, 2]]) if mass > 0 else \
        np.r_[np.nan, np.zeros(5)]  # MuJoCo's "not given": a massless welded body


def _add_link(mj, body, link_mass: float, lc: float, inertia: float, axis, normal,
              keep_own: bool) -> None:
    """Weld a robot link (centre of mass ``lc`` along ``axis`` from the body origin) into
    ``body``; with ``keep_own`` its own mass is kept (parallel-axis sum), else replaced."""
    u = np.asarray(axis, float) / np.linalg.norm(axis)
    c_link, t_link = lc * u, _link_tensor(u, np.asarray(normal, float), inertia)
    if not keep_own:
        _set_inertial(body, link_mass, c_link, t_link)
        return
    m_b, c_b = float(body.mass), np.asarray(body.ipos, float)
    t_b = _inertia_tensor(mj, body.inertia, body.iquat)
    m = m_b + link_mass
    c = (m_b * c_b + link_mass * c_link) / m

    def shift(mass, d):
        return mass * ((d @ d) * np.eye(3) - np.outer(d, d))

    _set_inertial(body, m, c, t_b + shift(m_b, c_b - c) + t_link + shift(link_mass, c_link - c))


def build_myoleg_model(params: RobotParams | None = None, *, posture: str = "seated",
                       held: Mapping | None = None, segments: str = "myoleg",
                       muscles: bool = True, muscle_scale: float = 1.0,
                       timestep: float = 1e-3, integrator: str = "implicitfast",
                       reduced: bool = True):
    """Compile the MyoLeg with the robot attached (see the module's description).

    Parameters
    ----------
    params : RobotParams, optional
        The robot's links; :meth:`RobotParams.default` when omitted.
    posture : {"seated", "supine"}
        Pitch of the fixed pelvis.
    held : mapping, optional
        Angles in rad of the held joints (keys of :data:`HELD_JOINTS`; missing ones 0).
    segments : {"myoleg", "robot"}
        ``"myoleg"``: the bones keep their own masses and inertias and the robot's links are
        added; ``"robot"``: the femur and tibia carry the robot's links only, the other bodies
        are (nearly) massless and the joints have no damping or armature (with ``muscles =
        False`` this is the analytic plant's rigid-body system: the cross-check of the tests).
    muscles : bool
        Keep the muscles (every right-leg muscle crossing the hip or the knee).
    muscle_scale : float
        Factor on every muscle's maximum isometric force (active and passive), > 0.
    timestep : float
        MuJoCo step in s.
    integrator : str
        One of :data:`INTEGRATORS`.
    reduced : bool
        False: keep the left leg, every muscle and the contacts and pin the held joints by
        equality constraints (for measuring the reduction's cost; much slower).

    Returns
    -------
    (mujoco.MjModel, dict)
        The model and its layout: ``joint`` ids of ``hip`` and ``knee``, ``motors`` (actuator
        ids), ``muscles`` (name -> actuator id), ``coupled`` (joint-equality couplings to the
        knee: (qpos address, dof address, polynomial coefficients)) and the mapping ``offsets``
        ``(c1, c2)``.
    """
    mj = import_mujoco()
    myo_sim = _import_myo_sim()
    params = RobotParams.coerce(params)
    posture = check_choice("posture", posture, tuple(POSTURES))
    segments = check_choice("segments", segments, ("myoleg", "robot"))
    integrator = check_choice("integrator", integrator, tuple(INTEGRATORS))
    timestep = check_real("timestep", timestep, low=0.0, low_inclusive=False)
    muscle_scale = check_real("muscle_scale", muscle_scale, low=0.0, low_inclusive=False)
    angles_r = _held_angles(held)

    spec = _leg_spec(mj, myo_sim, posture)
    if reduced:
        _reduce(mj, spec, angles_r)
    else:
        _pin_held(mj, spec, angles_r)
    _attach_links(mj, spec, params, own=segments == "myoleg", muscles=muscles)
    _set_muscles(spec, muscles, muscle_scale)
    _add_motors(mj, spec)
    spec.option.timestep = timestep
    spec.option.integrator = getattr(mj.mjtIntegrator, f"mjINT_{INTEGRATORS[integrator].upper()}")
    spec.option.gravity = np.array([0.0, 0.0, -params.g])
    model = spec.compile()
    if reduced and muscles:
        spanless = _spanless_muscles(mj, model)
        if spanless:
            for name in spanless:
                tendon = spec.actuator(name).target
                spec.delete(spec.actuator(name))
                spec.delete(spec.tendon(tendon))
            model = spec.compile()
    return model, _layout(mj, model)


def _held_angles(held: Mapping | None) -> dict[str, float]:
    """The held joints' angles by their right-leg names (``<joint>_r``), checked."""
    angles = dict(HELD_JOINTS)
    for key, value in dict(held or {}).items():
        if key not in HELD_JOINTS:
            raise ValueError(f"held: unknown joint {key!r}; allowed: {', '.join(HELD_JOINTS)}")
        angles[key] = check_real(f"held.{key}", value)
    return {f"{k}_r": v for k, v in angles.items()}


def _leg_spec(mj, myo_sim, posture: str):
    """myo-sim's MyoLegs without its sensors, the pelvis pitched to ``posture``."""
    with warnings.catch_warnings():  # myo-sim's own notice about attaching with no prefix
        warnings.simplefilter("ignore", UserWarning)
        spec = myo_sim.FRAGMENT_SPEC_BUILDERS["myolegs"]()
    for sensor in list(spec.sensors):
        spec.delete(sensor)
    pelvis = spec.body("pelvis")
    q_up = np.zeros(4)
    mj.mju_mat2Quat(q_up, _UPRIGHT.ravel())
    pelvis.alt.type = mj.mjtOrientation.mjORIENTATION_QUAT
    pelvis.quat = _qmul(mj, q_up, _quat(mj, (0, 0, 1), POSTURES[posture]))
    return spec


def _reduce(mj, spec, angles_r: dict) -> None:
    """The reduced model: no left leg, the held joints of the right leg removed exactly (their
    bodies welded at the held angles), no contacts."""
    spec.delete(spec.body("femur_l"))
    _hold(mj, spec, spec.body("femur_r"), angles_r, "hip_flexion_r")
    for body in ("talus_r", "calcn_r", "toes_r"):  # ankle, subtalar, mtp: one joint each
        _hold(mj, spec, spec.body(body), angles_r, None)
    spec.option.disableflags |= mj.mjtDisableBit.mjDSBL_CONTACT


def _pin_held(mj, spec, angles_r: dict) -> None:
    """The full model: every held joint (both legs; the left hip and knee at 0) pinned by an
    equality constraint as stiff as the model's own knee couplings (their solref and solimp)."""
    coupling = spec.equality("knee_angle_translation2_constraint_r")
    for joint, angle in {**angles_r, **{k[:-2] + "_l": v for k, v in angles_r.items()},
                         "hip_flexion_l": 0.0, "knee_angle_l": 0.0}.items():
        spec.add_equality(type=mj.mjtEq.mjEQ_JOINT, name1=joint, name=f"pin_{joint}",
                          data=np.r_[angle, np.zeros(11)], solref=coupling.solref,
                          solimp=coupling.solimp)


def _attach_links(mj, spec, params: RobotParams, *, own: bool, muscles: bool) -> None:
    """The robot's links on the femur and the tibia; without the bones' own masses
    (``own=False``) the leg becomes the analytic plant's rigid-body system."""
    femur, tibia = spec.body("femur_r"), spec.body("tibia_r")
    knee_pos = np.asarray(tibia.pos, float)
    ankle_pos = np.asarray(spec.body("talus_r").pos, float)
    hip_axis = np.asarray(spec.joint("hip_flexion_r").axis, float)
    knee_axis = np.asarray(spec.joint("knee_angle_r").axis, float)
    _add_link(mj, femur, params.m1, params.lc1, params.I1, knee_pos, hip_axis, own)
    _add_link(mj, tibia, params.m2, params.lc2, params.I2, ankle_pos, knee_axis, own)
    if not own:
        if muscles:
            raise ValueError("segments = 'robot' is the analytic plant's rigid-body system, "
                             "without muscles; give muscles = 'none'")
        _hinge_knee(mj, spec)


def _hinge_knee(mj, spec) -> None:
    """A pure hinge knee: the coupled tibial and patellar joints and their constraints go (the
    patella with them), the foot is massless; no damping, armature or limits."""
    for eq in list(spec.equalities):
        spec.delete(eq)
    for name in ("knee_angle_translation2_r", "knee_angle_translation1_r",
                 "knee_angle_rotation2_r", "knee_angle_rotation3_r"):
        spec.delete(spec.joint(name))
    spec.delete(spec.body("patella_r"))
    for name in ("talus_r", "calcn_r", "toes_r"):
        _set_inertial(spec.body(name), 0.0, (0, 0, 0), np.zeros((3, 3)))
    for j in spec.joints:
        j.damping = np.zeros_like(np.atleast_1d(j.damping))
        j.armature = 0.0
        j.limited = mj.mjtLimited.mjLIMITED_FALSE


def _set_muscles(spec, muscles: bool, muscle_scale: float) -> None:
    """Remove the muscles and their tendons, or scale every muscle's maximum force."""
    if not muscles:
        for act in list(spec.actuators):
            spec.delete(act)
        for ten in list(spec.tendons):
            spec.delete(ten)
    elif muscle_scale != 1.0:
        for act in spec.actuators:
            act.gainprm[2] *= muscle_scale
            act.biasprm[2] *= muscle_scale


def _add_motors(mj, spec) -> None:
    """The robot's two joint motors, gear +1 and -1: SPEC's torques (``q2 = c2 - knee_angle_r``)."""
    for name, joint, gear in (("robot_hip", "hip_flexion_r", 1.0),
                              ("robot_knee", "knee_angle_r", -1.0)):
        act = spec.add_actuator(name=name, target=joint, trntype=mj.mjtTrn.mjTRN_JOINT)
        act.gear = np.array([gear, 0, 0, 0, 0, 0])
        act.ctrllimited = mj.mjtLimited.mjLIMITED_FALSE
        act.forcelimited = mj.mjtLimited.mjLIMITED_FALSE


def _spanless_muscles(mj, model) -> list[str]:
    """Muscles with a zero moment arm on every degree of freedom at a spread of knee and hip
    angles (they span only bodies welded together)."""
    data = mj.MjData(model)
    hip, knee = model.joint("hip_flexion_r"), model.joint("knee_angle_r")
    moment = np.zeros((model.nu, model.nv))
    for h in np.linspace(-0.4, 1.9, 4):
        for k in np.linspace(0.05, 2.0, 4):
            data.qpos[:] = model.qpos0
            data.qpos[hip.qposadr[0]] = h
            data.qpos[knee.qposadr[0]] = k
            _couple(model, data, _couplings(mj, model, knee.id), knee.qposadr[0],
                    knee.dofadr[0])
            mj.mj_forward(model, data)
            moment = np.maximum(moment, np.abs(_dense_moment(mj, model, data)))
    return [model.actuator(i).name for i in range(model.nu)
            if model.actuator_trntype[i] == mj.mjtTrn.mjTRN_TENDON
            and moment[i].max() < _ZERO_ARM]


def _dense_moment(mj, model, data) -> np.ndarray:
    """``actuator_moment`` as a dense (nu, nv) matrix (MuJoCo stores it sparse)."""
    out = np.zeros((model.nu, model.nv))
    mj.mju_sparse2dense(out, data.actuator_moment, data.moment_rownnz, data.moment_rowadr,
                        data.moment_colind)
    return out


def _couplings(mj, model, knee_id: int) -> list:
    """Joint equalities that make a joint a polynomial of the knee angle: (qpos address, dof
    address, coefficients of ``y - y0 = sum_i c_i (x - x0)^i``)."""
    out = []
    for e in range(model.neq):
        if model.eq_type[e] == mj.mjtEq.mjEQ_JOINT and model.eq_obj2id[e] == knee_id:
            j = model.eq_obj1id[e]
            out.append((int(model.jnt_qposadr[j]), int(model.jnt_dofadr[j]),
                        np.array(model.eq_data[e][:5], float)))
    return out


def _couple(model, data, couplings, knee_qpos: int, knee_dof: int) -> None:
    """Put the knee-coupled joints where their constraints want them (position and rate)."""
    x = data.qpos[knee_qpos] - model.qpos0[knee_qpos]
    xd = data.qvel[knee_dof]
    powers = x ** np.arange(5)
    slope = np.arange(1, 5) * powers[:4]
    for adr, dof, c in couplings:
        data.qpos[adr] = model.qpos0[adr] + c @ powers
        data.qvel[dof] = (c[1:] @ slope) * xd


def _layout(mj, model) -> dict:
    """Addresses the plant needs, and the q mapping's offsets from the compiled geometry."""
    hip, knee = model.joint("hip_flexion_r"), model.joint("knee_angle_r")
    couplings = _couplings(mj, model, knee.id)
    data = mj.MjData(model)
    data.qpos[:] = model.qpos0
    _couple(model, data, couplings, knee.qposadr[0], knee.dofadr[0])
    for e in range(model.neq):  # the unreduced model's pinned joints at their angles
        if model.eq(e).name.startswith("pin_"):
            data.qpos[model.jnt_qposadr[model.eq_obj1id[e]]] = model.eq_data[e][0]
    mj.mj_kinematics(model, data)
    # the sagittal plane: the pelvis's upright frame (before the posture's pitch)
    def planar(body):
        p = _UPRIGHT.T @ data.xpos[model.body(body).id]
        return p[:2]

    h, k, a = planar("femur_r"), planar("tibia_r"), planar("talus_r")
    thigh = math.atan2(*(k - h)[::-1])
    shank = math.atan2(*(a - k)[::-1])
    c2 = math.remainder(shank - thigh, 2 * math.pi)
    names = {model.actuator(i).name: i for i in range(model.nu)}
    pinned = [(int(model.jnt_qposadr[model.eq_obj1id[e]]), float(model.eq_data[e][0]))
              for e in range(model.neq) if model.eq(e).name.startswith("pin_")]
    return {"pinned": pinned, "hip": int(hip.id), "knee": int(knee.id),
            "hip_qpos": int(hip.qposadr[0]), "knee_qpos": int(knee.qposadr[0]),
            "hip_dof": int(hip.dofadr[0]), "knee_dof": int(knee.dofadr[0]),
            "motors": (names["robot_hip"], names["robot_knee"]),
            "muscles": {n: i for n, i in names.items() if not n.startswith("robot_")},
            "coupled": couplings, "offsets": (thigh, c2)}


class MyoLegPlant(Plant):
    """The MyoLeg with the robot attached, stepped by MuJoCo: torque in, state out.

    Each :meth:`advance` (one control tick) applies the robot's torque through the two motors
    and the muscles' excitations, and steps MuJoCo ``n_steps`` times in one call
    (``mj_step(model, data, nstep)``). :attr:`last_qdd` is MuJoCo's own joint acceleration
    (``qacc`` of hip flexion and knee, in SPEC's coordinates) at the start of the last call,
    for that state and torque: what the true unknown dynamics
    ``h_true = qdd - p(x) - M(q)^-1 tau`` is computed from.

    The plant keeps MuJoCo's full state (the knee-coupled joints, the muscles' activations, the
    reflex's delay line) between calls: a call that starts where the previous one ended, or
    where it started, continues from it; any other state is a new start (the coupled joints are
    put on their constraints, activations at zero).

    Parameters
    ----------
    params : RobotParams, optional
        The robot's links (welded to the femur and tibia); :meth:`RobotParams.default` when
        omitted.
    posture : {"seated", "supine"}
        Pitch of the fixed pelvis (see the module's description for the q mapping).
    held : mapping, optional
        Angles in rad of the held joints (:data:`HELD_JOINTS`, without "_r").
    muscles : {"passive", "reflex", "emg", "none"}
        Zero excitation (the default); the stretch reflex of ``reflex`` exciting the knee
        extensors; the EMG activations of ``activations``; or no muscles.
    muscle_scale : float
        Factor on every muscle's maximum isometric force (> 0): a weaker or stiffer leg.
    segments : {"myoleg", "robot"}
        Keep the bones' own masses (default) or give the segments the robot's parameters only
        (:func:`build_myoleg_model`).
    integrator : str
        MuJoCo integrator (:data:`INTEGRATORS`); "implicitfast" by default (joint damping and
        the muscles' velocity terms implicit). :meth:`advance` ignores its ``method`` argument,
        which selects the analytic plant's scheme.
    reflex : StretchReflex or mapping, optional
        The reflex (:class:`rehabgp.dynamics.StretchReflex` or its keyword arguments) for
        ``muscles = "reflex"``: excitation of the knee extensors
        ``min(1, tau_reflex / tau_max)``, with ``tau_reflex`` the reflex law of
        :mod:`rehabgp.dynamics.patient` on the knee's delayed flexion rate and flexion and
        ``tau_max`` the extensors' maximum isometric knee moment at 60 deg of knee flexion;
        the muscles then produce force through their own activation dynamics and
        force-length-velocity curves.
    activations : tuple, optional
        ``(t, flexor, extensor)`` for ``muscles = "emg"``: uniformly sampled activations in
        [0, 1] (for example :attr:`rehabgp.emg.EMGReference.activation`), the excitations of the
        knee flexors (hamstrings) and extensors (quadriceps); held beyond the samples.
    reduced : bool
        False: the unreduced bilateral model (for measuring the reduction; slow).
    """

    def __init__(self, params: RobotParams | None = None, *, posture: str = "seated",
                 held: Mapping | None = None, muscles: str = "passive",
                 muscle_scale: float = 1.0, segments: str = "myoleg",
                 integrator: str = "implicitfast", reflex=None, activations=None,
                 reduced: bool = True) -> None:
        super().__init__(params)
        from rehabgp.dynamics.patient import StretchReflex, VoluntaryEffort

        self.muscles = check_choice("muscles", muscles, MUSCLES)
        self.integrator = check_choice("integrator", integrator, tuple(INTEGRATORS))
        if isinstance(reflex, Mapping):
            reflex = StretchReflex(**reflex)
        if reflex is not None and not isinstance(reflex, StretchReflex):
            raise TypeError(f"reflex must be a StretchReflex or a table of its arguments, got "
                            f"{describe(reflex)}")
        if self.muscles == "reflex" and reflex is None:
            reflex = StretchReflex()
        self.reflex = reflex if self.muscles == "reflex" else None
        self._table = None
        if self.muscles == "emg":
            if activations is None or len(activations) != 3:
                raise ValueError("muscles = 'emg' needs activations = (t, flexor, extensor)")
            self._table = VoluntaryEffort.from_activations(*activations).table
        self.options = {"posture": posture, "held": dict(held or {}), "muscles": self.muscles,
                        "muscle_scale": muscle_scale, "segments": segments,
                        "integrator": self.integrator, "reduced": bool(reduced)}
        self._mujoco = mj = import_mujoco()
        self.model, self.layout = build_myoleg_model(
            self.params, posture=posture, held=held, segments=segments,
            muscles=self.muscles != "none", muscle_scale=muscle_scale,
            integrator=self.integrator, reduced=reduced)
        self.data = mj.MjData(self.model)
        self.offsets = self.layout["offsets"]
        lay = self.layout
        self._flexors = np.array([lay["muscles"][n] for n in KNEE_FLEXORS if n in lay["muscles"]],
                                 dtype=int)
        self._extensors = np.array([lay["muscles"][n] for n in KNEE_EXTENSORS
                                    if n in lay["muscles"]], dtype=int)
        self._tau_max = self._extensor_moment() if self.reflex is not None else 1.0
        r = self.reflex
        self._reflex_c = None if r is None else np.array(
            [r.gain, r.threshold, r.stretch_gain, r.stretch_ref])
        self._start = self._end = None
        self._buffer: list = []
        self._packed = self.params.packed()

    def __repr__(self) -> str:
        opts = ", ".join(f"{k}={v!r}" for k, v in self.options.items())
        return f"MyoLegPlant({self.params!r}, {opts})"

    # --- state mapping ------------------------------------------------------------------
    def to_model(self, x) -> tuple[np.ndarray, np.ndarray]:
        """MuJoCo's ``(hip_flexion_r, knee_angle_r)`` angles and rates of a SPEC state."""
        c1, c2 = self.offsets
        x = np.asarray(x, float)
        return np.array([x[0] - c1, c2 - x[1]]), np.array([x[2], -x[3]])

    def state(self) -> np.ndarray:
        """The SPEC state ``[q1, q2, qd1, qd2]`` of MuJoCo's current data."""
        lay, d = self.layout, self.data
        c1, c2 = self.offsets
        return np.array([d.qpos[lay["hip_qpos"]] + c1, c2 - d.qpos[lay["knee_qpos"]],
                         d.qvel[lay["hip_dof"]], -d.qvel[lay["knee_dof"]]])

    def reset(self, x) -> None:
        """Start from the SPEC state ``x``: coupled joints on their constraints, the muscles
        inactive, the reflex's delay line filled with the current stretch."""
        mj, m, d, lay = self._mujoco, self.model, self.data, self.layout
        mj.mj_resetData(m, d)
        q, qd = self.to_model(x)
        d.qpos[lay["hip_qpos"]], d.qpos[lay["knee_qpos"]] = q
        d.qvel[lay["hip_dof"]], d.qvel[lay["knee_dof"]] = qd
        _couple(m, d, lay["coupled"], lay["knee_qpos"], lay["knee_dof"])
        for adr, angle in lay["pinned"]:
            d.qpos[adr] = angle
        self._buffer = []
        self._start = self._end = None

    def _extensor_moment(self) -> float:
        """The knee extensors' summed maximum isometric knee moment (N m) at 60 deg of knee
        flexion and the thigh horizontal (q = (0, -60 deg)): the reflex's unit excitation."""
        mj, m, d, lay = self._mujoco, self.model, self.data, self.layout
        self.reset([0.0, -math.radians(60.0), 0.0, 0.0])
        mj.mj_forward(m, d)
        arms = _dense_moment(mj, m, d)[self._extensors, lay["knee_dof"]]
        force = m.actuator_gainprm[self._extensors, 2]
        tau = float(np.sum(np.abs(arms) * np.abs(force)))
        mj.mj_resetData(m, d)
        return tau

    # --- stepping -----------------------------------------------------------------------
    def _excite(self, t: float, x: np.ndarray, dtc: float) -> None:
        d = self.data
        if self.reflex is not None:
            r = self.reflex
            n = round(r.delay / dtc) + 1
            stretch = (-x[3], -x[1])
            if not self._buffer:
                self._buffer = [stretch] * n
            self._buffer = [*self._buffer[-(n - 1):], stretch] if n > 1 else [stretch]
            tau = reflex_torque(self._reflex_c, *self._buffer[0])  # the delayed stretch
            d.ctrl[self._extensors] = min(1.0, tau / self._tau_max)
        elif self._table is not None:
            a_f, a_e = table_value(self._table, t)
            d.ctrl[self._flexors] = a_f
            d.ctrl[self._extensors] = a_e

    def advance(self, t: float, x, tau, n_steps: int, dt: float, method: str,
                h) -> np.ndarray:
        """Step MuJoCo ``n_steps`` times ``dt`` from time ``t`` with the torque held.

        Parameters and return as :meth:`rehabgp.sim.plants.Plant.advance`. ``h`` (SPEC's
        unknown dynamics of the configured scenario, rad/s^2, or None) is applied as the extra
        joint torque ``M_robot(q) h`` with the robot's own inertia (so that the patient
        scenario's torques are applied as they are), evaluated once per call at its start.
        ``method`` is ignored (the plant's own :attr:`integrator` steps it).
        """
        t, dt = float(t), float(dt)
        x, tau = np.asarray(x, dtype=float), np.asarray(tau, dtype=float)
        # the checks of the boundary, cheaply first: this runs once per control tick
        if x.shape != (4,) or tau.shape != (2,) or not (
                math.isfinite(t) and dt > 0 and math.isfinite(dt)
                and np.isfinite(x).all() and np.isfinite(tau).all()):
            check_real("t", t)
            check_real("dt", dt, low=0.0, low_inclusive=False)
            as_array("x", x, shape=(4,))
            as_array("tau", tau, shape=(2,))
        if not isinstance(n_steps, int | np.integer) or n_steps < 1:
            raise ValueError(f"n_steps must be an integer >= 1, got {n_steps!r}")
        mj, m, d, lay = self._mujoco, self.model, self.data, self.layout
        m.opt.timestep = dt
        if not self._continues(self._end, t, x):
            if self._continues(self._start, t, x):
                self._restore(self._start)
            else:
                self.reset(x)
        self._start = (t, x.copy(), d.qpos.copy(), d.qvel.copy(), d.act.copy(),
                       list(self._buffer), d.qacc_warmstart.copy())
        d.time = t
        self._excite(t, x, n_steps * dt)
        motors = lay["motors"]
        d.ctrl[motors[0]], d.ctrl[motors[1]] = tau
        if h is not None:
            hh = np.asarray(h(t, x[:2], x[2:]), float)
            extra = mass_times(self._packed, x[1], hh[0], hh[1])
            d.qfrc_applied[lay["hip_dof"]], d.qfrc_applied[lay["knee_dof"]] = extra[0], -extra[1]
        if self.integrator == "rk4":
            mj.mj_forward(m, d)
            qacc = d.qacc.copy()
            mj.mj_step(m, d, n_steps)
        else:  # mj_step: forward at the step's start, then the update; qacc stays the start's
            mj.mj_step(m, d)
            qacc = d.qacc.copy()
            if n_steps > 1:
                mj.mj_step(m, d, n_steps - 1)
        self.last_qdd = np.array([qacc[lay["hip_dof"]], -qacc[lay["knee_dof"]]])
        out = self.state()
        self._end = (t + n_steps * dt, out.copy())
        return out

    @staticmethod
    def _continues(snap, t: float, x: np.ndarray) -> bool:
        return snap is not None and abs(snap[0] - t) <= 1e-9 * max(1.0, abs(t)) and \
            np.array_equal(snap[1], x)

    def _restore(self, snap) -> None:
        d = self.data
        d.qpos[:], d.qvel[:], d.act[:] = snap[2], snap[3], snap[4]
        self._buffer = list(snap[5])
        d.qacc_warmstart[:] = snap[6]  # the solver's warm start: the same bits as before

    def to_dict(self) -> dict:
        """JSON-serialisable description: type, robot parameters, options and versions."""
        out = super().to_dict()
        myo_sim = _import_myo_sim()
        out.update(self.options)
        out["offsets"] = list(self.offsets)
        out["reflex"] = None if self.reflex is None else {
            k: getattr(self.reflex, k) for k in ("gain", "threshold", "delay", "stretch_gain",
                                                 "stretch_ref")}
        out["n_muscles"] = len(self.layout["muscles"])
        out["engine"] = f"mujoco {self._mujoco.__version__}, myo-sim {myo_sim.__version__}"
        return out
