"""Clinical metrics of a patient exercise run (range of motion, tracking, assistance, safety)."""

from __future__ import annotations

import numpy as np

from rehabgp._validation import as_array
from rehabgp.robot import KneeRobot, RobotParams
from rehabgp.safety import safety_summary

__all__ = ["clinical_metrics"]


def clinical_metrics(result, q_ref, true_params: RobotParams, start: float = 0.0,
                     safety: bool = True) -> dict:
    """Clinical figures of a run after ``start`` s.

    - ``rom_rad`` / ``rom_deg``: range of motion achieved per joint, ``max q - min q``;
    - ``rms_error``: RMS tracking error per joint (rad) against ``q_ref`` (n, 2);
    - ``peak_interaction_torque``: peak ``|tau_patient|`` per joint (N m), the patient's torque
      ``tau_patient = M_true(q) h`` (the unknown dynamics at torque level);
    - ``interaction_work``: net work of the patient's torque on the leg,
      ``integral tau_patient . qd dt`` (J; negative when the patient resists the motion);
    - ``robot_work_positive`` / ``patient_work_positive``: ``integral max(0, tau . qd) dt`` (J)
      of the robot's and the patient's torques, the energy each delivers to the leg;
    - ``assistance_ratio``: robot / patient positive work (> 1: the robot does more of the
      moving; None when the patient delivers none);
    - ``safety``: :func:`rehabgp.safety.safety_summary` of the whole run (when ``safety``).
    """
    t = result.t
    q_ref = as_array("q_ref", q_ref, shape=(t.size, 2))
    late = t >= start
    if late.sum() < 2:
        raise ValueError(f"start = {start} s leaves fewer than 2 samples of the run")
    q, qd, tau, h = result.q[late], result.qd[late], result.tau[late], result.h[late]
    robot = KneeRobot(true_params)
    tau_p = np.einsum("nij,nj->ni", np.array([robot.mass_matrix(x) for x in q]), h)
    dt = np.diff(t[late], append=t[late][-1] + result.control_dt * result.log_every)
    p_robot = np.sum(tau * qd, axis=1)
    p_patient = np.sum(tau_p * qd, axis=1)
    w_r = float(np.sum(np.maximum(p_robot, 0.0) * dt))
    w_p = float(np.sum(np.maximum(p_patient, 0.0) * dt))
    rom = np.ptp(q, axis=0)
    out = {
        "rom_rad": rom.tolist(), "rom_deg": np.degrees(rom).tolist(),
        "rms_error": np.sqrt(np.mean((q - q_ref[late]) ** 2, axis=0)).tolist(),
        "peak_interaction_torque": np.abs(tau_p).max(axis=0).tolist(),
        "interaction_work": float(np.sum(p_patient * dt)),
        "robot_work_positive": w_r, "patient_work_positive": w_p,
        "assistance_ratio": w_r / w_p if w_p > 0 else None,
    }
    if safety:
        out["safety"] = safety_summary(result)
    return out
