"""Plants: the true robot that the simulator integrates (torque in, state out).

Every plant applies the unknown dynamics as the generalised force ``M(q) h(t, q, qd)``, so that
``qdd = M^-1 (tau - C qd - Q) + h``. The state is ``x = [q1, q2, qd1, qd2]``.
"""

from __future__ import annotations

import numpy as np

from rehabgp._deprecation import deprecated_alias, warn_deprecated
from rehabgp.core.integrators import INTEGRATORS, make_integrator
from rehabgp.robot import kernels as K
from rehabgp.robot.params import RobotParams

__all__ = ["AnalyticPlant", "Plant"]

METHODS = tuple(INTEGRATORS)


class Plant:
    """Interface of a plant driven by :func:`rehabgp.simulate`.

    Subclasses implement :meth:`advance`, which the Python driver calls once per control tick.
    A plant declares with :meth:`compiled_integration` whether the compiled loop may integrate
    it natively instead (only the analytic rigid-body equations can be). ``params`` are the
    plant's true physical parameters (they may differ from the controller's nominal model).

    Attributes
    ----------
    last_qdd : ndarray, shape (2,)
        The plant's own joint acceleration in rad/s^2 at the START of the last :meth:`advance`
        call (state ``x``, torque ``tau`` held, time ``t``), for example MuJoCo's ``qacc``
        after ``mj_forward`` at that state. The simulator takes from it the true unknown
        dynamics ``h_true = last_qdd - p(x) - M(q)^-1 tau`` of the controller's nominal model
        (everything that model lacks). NaN where not available (before the first call, or a
        plant that does not report it); ``advance`` must set it on every call.
    """

    def __init__(self, params: RobotParams | None = None) -> None:
        self.params = params = RobotParams.coerce(params)
        self.last_qdd = np.full(2, np.nan)

    def compiled_integration(self) -> bool:
        """Whether the compiled loop may integrate this plant itself (not calling advance)."""
        return False

    @property
    def compiled(self) -> bool:
        """Deprecated (0.6.0; the constant ``False`` of the MuJoCo and MyoLeg plants): use
        :meth:`compiled_integration`."""
        warn_deprecated(f"{type(self).__name__}.compiled", "compiled_integration()", "0.6.0")
        return self.compiled_integration()

    def advance(self, t: float, x: np.ndarray, tau: np.ndarray, n_steps: int, dt: float,
                method: str, h) -> np.ndarray:
        """Integrate ``n_steps`` steps of ``dt`` from time ``t`` with the torque held.

        Parameters
        ----------
        t : float
            Start time in s.
        x : ndarray, shape (4,)
            State ``[q1, q2, qd1, qd2]`` at ``t`` (rad, rad/s).
        tau : ndarray, shape (2,)
            Joint torque in N m, held constant (zero-order hold).
        n_steps : int
            Number of integration steps.
        dt : float
            Integration step in s.
        method : str or Integrator
            Integration scheme: :class:`AnalyticPlant` is given the run's
            :class:`~rehabgp.core.components.Integrator` component itself (a user's scheme
            too) and steps with its ``step`` kernel; a plant with its own integrator (MuJoCo,
            MyoLeg) is given the component's ``name`` (``"rk4"``, ``"euler"``).
        h : callable
            Unknown dynamics ``h(t, q, qd) -> (2,)`` in rad/s^2.

        Returns
        -------
        ndarray, shape (4,)
            State at ``t + n_steps * dt``. Sets :attr:`last_qdd` to the acceleration at ``t``.
        """
        raise NotImplementedError

    def to_dict(self) -> dict:
        """JSON-serialisable description for result metadata."""
        return {"type": type(self).__name__, "params": self.params.to_dict()}

    describe = deprecated_alias("to_dict", "0.5.0", method=True)  # the 0.1 name


class AnalyticPlant(Plant):
    """The rigid-body equations of SPEC section 1, integrated by the run's integrator component.

    With compiled dynamics the simulator integrates this plant inside its compiled loop; with a
    custom Python ``h`` it calls :meth:`advance`, which runs the same integrator kernel on the
    same equations in Python.
    A subclass that overrides :meth:`advance` is always stepped through it.
    """

    def __init__(self, params: RobotParams | None = None) -> None:
        super().__init__(params)
        self._mv = self.params.packed()

    def compiled_integration(self) -> bool:
        return type(self).advance is AnalyticPlant.advance

    def advance(self, t, x, tau, n_steps, dt, method, h):
        """:meth:`Plant.advance` through the integrator component ``method`` (an
        :class:`~rehabgp.core.components.Integrator`, built-in or a user's, or a name of
        :data:`~rehabgp.core.integrators.INTEGRATORS`): its ``step`` kernel, the one the
        compiled loop inlines, runs here as Python with a Python state derivative."""
        integrator = make_integrator(method)
        step = integrator.checked_kernels()["step"].py_func
        mv = self._mv
        first = []  # the first stage's acceleration: the plant's own at the start

        def deriv(ti, q1, q2, qd1, qd2, tau1, tau2, a):
            hh = h(ti, np.array([q1, q2]), np.array([qd1, qd2]))
            a1, a2 = K.acceleration(mv, q1, q2, qd1, qd2, tau1, tau2, hh[0], hh[1])
            if not first:
                first.append((a1, a2))
            return qd1, qd2, a1, a2

        q1, q2, qd1, qd2 = (float(v) for v in x)
        t1, t2 = float(tau[0]), float(tau[1])
        for i in range(n_steps):
            q1, q2, qd1, qd2 = step(deriv, t + i * dt, dt, q1, q2, qd1, qd2, t1, t2, None)
        self.last_qdd = np.array(first[0] if first else (np.nan, np.nan))
        return np.array([q1, q2, qd1, qd2])
