"""MuJoCo model (MJCF) of the two-link robot, generated from :class:`RobotParams`.

The generated model is the rigid-body system of SPEC section 1 and nothing else: two hinge joints
about z (motion in the x-y plane), gravity along -y, no contacts, no constraints, no joint damping,
armature or friction loss. Link 1 points along +x when ``q1 = 0`` (q1 measured from the
horizontal); link 2 is hinged at ``(l1, 0, 0)`` in link 1's frame and ``q2`` is relative to link 1.
Each joint carries a motor actuator with gear 1 and no control or force limits, so ``ctrl`` is the
joint torque in N m.

MuJoCo is an optional dependency (the ``mujoco`` extra); it is imported only inside the functions
that need it, so ``import rehabgp`` works without it.
"""

from __future__ import annotations

import sys

from rehabgp._validation import check_choice, check_real
from rehabgp.robot.params import RobotParams

__all__ = ["INTEGRATORS", "build_model", "import_mujoco", "mjcf_from_params"]

#: integrator names accepted by :func:`mjcf_from_params` (MJCF spelling)
INTEGRATORS = ("RK4", "Euler")

_MISSING = "MuJoCo is not installed; install the 'mujoco' extra: pip install 'rehabgp[mujoco]'"

# Out-of-plane inertia I is the z entry. The in-plane entries do not affect planar motion; a link
# is modelled as a slender body along x: Iyy = I and Ixx = I / 2, which are positive and satisfy
# the triangle inequalities Ixx + Iyy >= Izz, Ixx + Izz >= Iyy, Iyy + Izz >= Ixx.
_IXX_FRACTION = 0.5


def import_mujoco():
    """Import and return the ``mujoco`` module, with an actionable error when it is missing.

    Raises
    ------
    ImportError
        If the ``mujoco`` package is not installed.
    """
    try:
        import mujoco
    except ImportError as exc:  # pragma: no cover - exercised only without the extra
        raise ImportError(_MISSING) from exc
    return mujoco


def _num(x: float) -> str:
    # repr of a float is the shortest string that round-trips, so MuJoCo parses the exact value.
    # MuJoCo's XML parser refuses subnormals ("number is too large"): they are written as 0,
    # which changes no term by more than 1e-307 of its unit.
    x = float(x)
    return repr(0.0 if abs(x) < sys.float_info.min else x)


def _vec(*xs: float) -> str:
    return " ".join(_num(x) for x in xs)


def _body(index: int, pos: tuple[float, float, float], mass: float, lc: float, inertia: float,
          length: float, inner: str, indent: str) -> str:
    """MJCF of link ``index`` (1 or 2), with ``inner`` (the child body) nested inside.

    Each link has a site at its distal end: ``knee`` on link 1, ``tip`` (the point whose position
    is ``forward_kinematics``) on link 2.
    """
    site = "knee" if index == 1 else "tip"
    site_pos = (length, 0.0, 0.0)
    ixx = _IXX_FRACTION * inertia
    radius = 0.02  # visual only: geoms have no mass (inertiafromgeom="false") and no contacts
    return (
        f'{indent}<body name="link{index}" pos="{_vec(*pos)}">\n'
        f'{indent}  <joint name="q{index}" type="hinge" axis="0 0 1" pos="0 0 0"/>\n'
        f'{indent}  <inertial pos="{_vec(lc, 0.0, 0.0)}" mass="{_num(mass)}" '
        f'diaginertia="{_vec(ixx, inertia, inertia)}"/>\n'
        f'{indent}  <geom name="link{index}_geom" type="capsule" '
        f'pos="{_vec(length / 2, 0.0, 0.0)}" zaxis="1 0 0" size="{_vec(radius, length / 2)}" '
        f'contype="0" conaffinity="0" mass="0"/>\n'
        f"{inner}"
        f'{indent}  <site name="{site}" pos="{_vec(*site_pos)}"/>\n'
        f"{indent}</body>\n"
    )


def mjcf_from_params(params: RobotParams, timestep: float = 1e-4, integrator: str = "RK4") -> str:
    """MJCF text of the robot with the given physical parameters.

    Parameters
    ----------
    params : RobotParams
        Physical parameters (masses in kg, lengths in m, inertias about the centres of mass in
        kg m^2, g in m/s^2).
    timestep : float, default 1e-4
        Simulation step in s (> 0).
    integrator : {"RK4", "Euler"}, default "RK4"
        MuJoCo integrator. Note that MuJoCo's ``Euler`` is semi-implicit (velocity first, then
        position with the new velocity).

    Returns
    -------
    str
        The MJCF document. Contacts and all constraints are disabled through ``<flag>``; the joints
        have no damping, armature, friction loss, springs or limits; gravity is ``(0, -g, 0)``.
    """
    if not isinstance(params, RobotParams):
        raise TypeError(f"params must be a RobotParams, got {type(params).__name__}")
    timestep = check_real("timestep", timestep, low=0.0, low_inclusive=False)
    integrator = check_choice("integrator", integrator, INTEGRATORS)
    p = params
    link2 = _body(2, (p.l1, 0.0, 0.0), p.m2, p.lc2, p.I2, p.l2, "", "      ")
    link1 = _body(1, (0.0, 0.0, 0.0), p.m1, p.lc1, p.I1, p.l1, link2, "    ")
    return (
        '<mujoco model="rehabgp_knee_robot">\n'
        '  <compiler angle="radian" inertiafromgeom="false" autolimits="false"/>\n'
        f'  <option timestep="{_num(timestep)}" integrator="{integrator}" '
        f'gravity="{_vec(0.0, -p.g, 0.0)}">\n'
        '    <flag contact="disable" constraint="disable" frictionloss="disable" '
        'limit="disable" equality="disable" spring="disable" damper="disable"/>\n'
        "  </option>\n"
        "  <default>\n"
        '    <joint damping="0" armature="0" frictionloss="0" stiffness="0" limited="false"/>\n'
        "  </default>\n"
        "  <worldbody>\n"
        f"{link1}"
        "  </worldbody>\n"
        "  <actuator>\n"
        '    <motor name="tau1" joint="q1" gear="1" ctrllimited="false" forcelimited="false"/>\n'
        '    <motor name="tau2" joint="q2" gear="1" ctrllimited="false" forcelimited="false"/>\n'
        "  </actuator>\n"
        "</mujoco>\n"
    )


def build_model(params: RobotParams | None = None, timestep: float = 1e-4,
                integrator: str = "RK4"):
    """Compile :func:`mjcf_from_params` into a ``mujoco.MjModel``.

    Parameters
    ----------
    params : RobotParams, optional
        Physical parameters; :meth:`RobotParams.default` when omitted.
    timestep : float, default 1e-4
        Simulation step in s.
    integrator : {"RK4", "Euler"}, default "RK4"
        MuJoCo integrator.

    Returns
    -------
    mujoco.MjModel
        Model with ``nq = nv = nu = 2`` and sites ``knee`` and ``tip`` at the links' distal ends.

    Raises
    ------
    ImportError
        If MuJoCo is not installed.
    """
    if params is None:
        params = RobotParams.default()
    xml = mjcf_from_params(params, timestep=timestep, integrator=integrator)
    mujoco = import_mujoco()
    model = mujoco.MjModel.from_xml_string(xml)
    _keep_small_offsets(mujoco, model)
    return model


def _keep_small_offsets(mujoco, model) -> None:
    """Stop MuJoCo from rounding tiny centre-of-mass and site offsets to zero.

    The compiler flags a frame as coinciding with its body ("sameframe") when its offset is below
    about 1e-6 m, and the engine then ignores the offset: a centre of mass at lc = 1e-7 m would be
    simulated at 0. The rotations here are exactly the body's, so ``BODYROT`` (same rotation,
    own position) is exact for every frame with a non-zero offset.
    """
    same, bodyrot = mujoco.mjtSameFrame.mjSAMEFRAME_BODY, mujoco.mjtSameFrame.mjSAMEFRAME_BODYROT
    for flags, offsets in ((model.body_sameframe, model.body_ipos),
                           (model.site_sameframe, model.site_pos)):
        for i in range(len(flags)):
            if flags[i] == same and offsets[i].any():
                flags[i] = bodyrot
