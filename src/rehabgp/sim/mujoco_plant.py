"""A plant integrated by MuJoCo: an independent implementation of the robot's rigid-body physics.

The model comes from :func:`rehabgp.robot.mjcf.build_model`, so MuJoCo computes M, C qd and Q
itself from the masses, lengths and inertias; agreement with
:class:`~rehabgp.sim.plants.AnalyticPlant` is therefore a check of the hand-derived equations.
MuJoCo is imported only when a :class:`MujocoPlant` is constructed.
"""

from __future__ import annotations

from collections.abc import Callable

import numpy as np

from rehabgp._validation import as_array, check_choice, check_int, check_real
from rehabgp.robot.mjcf import build_model, import_mujoco
from rehabgp.robot.params import RobotParams
from rehabgp.sim.plants import METHODS, Plant

__all__ = ["MujocoPlant"]

_MJCF_INTEGRATOR = {"rk4": "RK4", "euler": "Euler"}


class MujocoPlant(Plant):
    """The robot simulated by MuJoCo (``mj_step``), torque in, state out.

    Each step sets the generalised force to ``tau + M(q) h(t, q, qd)``, with ``M`` MuJoCo's own
    inertia matrix at the state at the start of the step, so that
    ``qdd = M^-1 (tau - C qd - Q) + h``. The torque goes through the model's motor actuators
    (gear 1, no limits, hence exactly ``tau``) and the unknown dynamics through ``qfrc_applied``.

    Parameters
    ----------
    params : RobotParams, optional
        True physical parameters; :meth:`RobotParams.default` when omitted.
    integrator : {"rk4", "euler"}, default "rk4"
        MuJoCo integrator (``mjINT_RK4`` or ``mjINT_EULER``). :meth:`advance` requires its
        ``method`` argument to match.

    Notes
    -----
    Differences from :class:`~rehabgp.sim.plants.AnalyticPlant` that are inherent to MuJoCo:

    - ``qfrc_applied`` is held constant over a step, including across the four RK4 stages, whereas
      the analytic plant re-evaluates ``h`` at every stage. The ``h`` contribution is therefore a
      zero-order hold, accurate to O(dt) per unit time rather than O(dt^4). With ``h = 0`` the two
      plants agree to the RK4 truncation error.
    - MuJoCo's ``Euler`` is semi-implicit (it updates the velocity first and integrates the
      position with the new velocity); the analytic plant's Euler is explicit. Both are first
      order, but their trajectories differ by O(dt).
    """

    def __init__(self, params: RobotParams | None = None, integrator: str = "rk4") -> None:
        super().__init__(params)
        self.integrator = check_choice("integrator", integrator, METHODS)
        self._mujoco = import_mujoco()
        self.model = build_model(self.params, integrator=_MJCF_INTEGRATOR[self.integrator])
        self.data = self._mujoco.MjData(self.model)
        self._mass = np.zeros((self.model.nv, self.model.nv))

    def __repr__(self) -> str:
        return f"MujocoPlant({self.params!r}, integrator={self.integrator!r})"

    def advance(self, t: float, x, tau, n_steps: int, dt: float, method: str,
                h: Callable) -> np.ndarray:
        """Integrate ``n_steps`` MuJoCo steps of ``dt`` from time ``t`` with the torque held.

        Parameters
        ----------
        t : float
            Start time in s.
        x : array_like, shape (4,)
            State ``[q1, q2, qd1, qd2]`` at ``t`` in rad and rad/s.
        tau : array_like, shape (2,)
            Joint torque in N m, held constant over all the steps (zero-order hold).
        n_steps : int
            Number of integration steps (>= 0).
        dt : float
            Integration step in s (> 0); it becomes the model's timestep.
        method : {"rk4", "euler"}
            Integration scheme; must equal the plant's ``integrator``.
        h : callable or None
            Unknown dynamics ``h(t, q, qd) -> (2,)`` in rad/s^2, evaluated once per step at the
            step's start; ``None`` means zero.

        Returns
        -------
        ndarray, shape (4,)
            New array with the state ``[q1, q2, qd1, qd2]`` at ``t + n_steps * dt``.
            :attr:`last_qdd` becomes MuJoCo's ``qacc`` after ``mj_forward`` at ``t`` (NaN when
            ``n_steps`` is 0).

        Raises
        ------
        ValueError
            If ``method`` differs from the plant's integrator, an input has the wrong shape or is
            not finite, or ``h`` returns a non-finite value or the wrong shape.
        """
        t = check_real("t", t)
        x = as_array("x", x, shape=(4,))
        tau = as_array("tau", tau, shape=(2,))
        n_steps = check_int("n_steps", n_steps, low=0)
        dt = check_real("dt", dt, low=0.0, low_inclusive=False)
        method = check_choice("method", method, METHODS)
        if method != self.integrator:
            raise ValueError(
                f"method {method!r} differs from the MujocoPlant integrator "
                f"{self.integrator!r}; construct MujocoPlant(integrator={method!r})"
            )
        if h is not None and not callable(h):
            raise TypeError(f"h must be callable h(t, q, qd) or None, got {type(h).__name__}")

        mj, m, d, mass = self._mujoco, self.model, self.data, self._mass
        m.opt.timestep = dt
        mj.mj_resetData(m, d)
        d.qpos[:] = x[:2]
        d.qvel[:] = x[2:]
        d.ctrl[:] = tau
        d.qfrc_applied[:] = 0.0
        self.last_qdd = np.full(2, np.nan)
        for i in range(n_steps):
            ti = t + i * dt
            d.time = ti
            if h is not None:
                hh = as_array("h(t, q, qd)", h(ti, d.qpos.copy(), d.qvel.copy()), shape=(2,))
                mj.mj_fwdPosition(m, d)
                mj.mj_fullM(m, d, mass)
                d.qfrc_applied[:] = mass @ hh
            if i == 0:  # MuJoCo's own acceleration at t (after the steps qacc is a later one)
                mj.mj_forward(m, d)
                self.last_qdd = d.qacc[:2].copy()
            mj.mj_step(m, d)
        return np.concatenate([d.qpos, d.qvel]).astype(float)

    def to_dict(self) -> dict:
        """JSON-serialisable description: type, parameters and integrator."""
        out = super().to_dict()
        out["integrator"] = self.integrator
        out["engine"] = f"mujoco {self._mujoco.__version__}"
        return out
