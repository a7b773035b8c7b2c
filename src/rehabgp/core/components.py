"""Interfaces of the closed-loop components: what each kind supplies to the compiled loop.

:func:`rehabgp.simulate` composes seven kinds of component around the plant:

==============  ===========================  ================================================
kind            built-ins                    kernels (numba ``njit`` functions)
==============  ===========================  ================================================
dynamics        scenarios, ``Dynamics(fn)``  ``h(t, x, p, s) -> (h1, h2)``,
                                             ``update(t, x, p, s, dtc)``
estimator       ``FiniteTimeEstimator``      ``output(t, y, mv, p, s, out)``,
                                             ``update(t, y, tau, mv, p, s, out, dtc)``
compensation    none, fte, gp, oracle        ``value(t, y, est, h, p, s, out)``
controller      ``FeedbackLinearization``    ``torque(t, y, c, mv, p, s) -> (tau1, tau2)``
supervisor      ``TorqueLimit``              ``filter(t, y, tc1, tc2, est, c, p, s)
                                             -> (tau1, tau2, flag)``
integrator      ``RK4``, ``Euler``           ``step(f, t, dt, q1, q2, qd1, qd2, tau1, tau2, a)``
faults          ``NoFaults``, ``Faults``     ``measure(t, k, y, p, s) -> code``,
                                             ``estimate(t, k, est, p, s) -> code``,
                                             ``compensation(t, k, c, p, s) -> code``,
                                             ``torque(t, k, tau1, tau2, p, s)
                                             -> (tau1, tau2, code, age)``
==============  ===========================  ================================================

Arguments: ``t`` time in s; ``x`` the true state ``[q1, q2, qd1, qd2]`` and ``y`` the measured
one (float64 arrays of 4, read-only); ``mv`` the packed nominal model
(:meth:`RobotParams.packed`); ``p`` the component's parameters (returned by :meth:`params`,
any numba-compatible value: a float64 array, a tuple or a NamedTuple of arrays, constant
during the run); ``s`` its carried state (float64 array of :meth:`state_size` entries, at least
one, mutable; also usable as scratch space); ``out`` a float64 array of 4 the kernel fills:
the estimator's ``[h_hat1, h_hat2, aux1, aux2]`` (``aux`` is a diagnostic such as the FTE's
psi, NaN when there is none) and the compensation's ``[c1, c2, std1, std2]`` (std NaN when the
source has none); ``est`` the estimator's ``out``; ``h`` the true unknown dynamics ``h_true``
of the previous tick (``[h1, h2]``, everything the nominal model lacks; for oracles only);
``c`` the compensation's ``out``; ``tau`` the applied torque (2,);
``dtc`` the control period; ``flag`` an int, 0 when the supervisor left the command alone.
An integrator's ``step`` advances the state by ``dt`` calling ``f(t, q1, q2, qd1, qd2, tau1,
tau2, a)`` (the state derivative, a 4-tuple) with the opaque argument ``a`` it was given.
A fault injector's kernels get the tick index ``k`` (int) and change the signal they are given
in place (``y``, ``est``, ``c``) or return the torque the plant receives; ``code`` is the int
bit mask of the faults they injected (:func:`rehabgp.faults.fault_bit`) and ``age`` the
number of ticks by which the applied torque is late (0 when on time).

The loop (:mod:`rehabgp.core.loop`) is specialised for each combination of kernels and cached on
disk (:mod:`rehabgp.core.compose`), so a user's component runs exactly as fast as a built-in:
write the kernels with ``@numba.njit``, subclass the kind and return them from
:meth:`Component.kernels`. The kernel *identity* (its code, closure values and everything it
reaches, module attributes included) is part of the cache key, so editing a kernel or a helper
it calls recompiles the loop.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any, ClassVar

import numpy as np
from numba import njit
from numba.core.dispatcher import Dispatcher

from rehabgp._deprecation import deprecated_alias
from rehabgp._validation import describe
from rehabgp.robot.params import RobotParams

__all__ = [
    "Compensation",
    "Component",
    "Controller",
    "Dynamics",
    "Estimator",
    "FaultInjector",
    "Integrator",
    "LoopContext",
    "NoEstimator",
    "Supervisor",
    "is_kernel",
]


def is_kernel(fn) -> bool:
    """Whether ``fn`` is a numba-compiled function (a CPU dispatcher) the loop can call."""
    return isinstance(fn, Dispatcher)


@dataclass(frozen=True)
class LoopContext:
    """What a component may need to build its parameters and initial state for one run.

    Attributes
    ----------
    params : RobotParams
        Nominal model known to the controller and the estimator.
    true_params : RobotParams
        Parameters of the simulated plant.
    dt, control_dt : float
        Integration step and control period in s.
    t0 : float
        Start time in s.
    x0 : ndarray, shape (4,)
        Initial true state ``[q1, q2, qd1, qd2]``.
    """

    params: RobotParams
    true_params: RobotParams
    dt: float
    control_dt: float
    t0: float
    x0: np.ndarray


class Component:
    """Base of every loop component.

    A subclass sets :attr:`kind` and :attr:`KERNELS` (the names :meth:`kernels` must return)
    and implements :meth:`kernels`; :meth:`params`, :meth:`state_size` and
    :meth:`initial_state` default to "no parameters, no state".
    """

    kind: ClassVar[str] = "component"
    KERNELS: ClassVar[tuple[str, ...]] = ()

    def kernels(self) -> dict[str, Any]:
        """The compiled kernels of this component, by name (see the module docstring)."""
        raise NotImplementedError(f"{type(self).__name__} must implement kernels()")

    def params(self, ctx: LoopContext) -> Any:
        """Packed parameters for the kernels (constant during the run)."""
        return np.zeros(1)

    def state_size(self) -> int:
        """Number of floats of carried state (and scratch) the kernels use."""
        return 0

    def initial_state(self, ctx: LoopContext) -> np.ndarray:
        """Initial carried state, shape ``(max(1, state_size()),)``."""
        return np.zeros(max(1, self.state_size()))

    def to_dict(self) -> dict:
        """JSON-serialisable description for result metadata."""
        return {"type": type(self).__name__}

    describe = deprecated_alias("to_dict", "0.5.0", method=True)  # the 0.1 name

    def checked_kernels(self) -> dict[str, Any]:
        """:meth:`kernels`, checked to be exactly :attr:`KERNELS` and compiled."""
        ks = self.kernels()
        if not isinstance(ks, dict) or set(ks) != set(self.KERNELS):
            got = sorted(ks) if isinstance(ks, dict) else describe(ks)
            raise TypeError(f"{type(self).__name__}.kernels() must return the {self.kind} "
                            f"kernels {list(self.KERNELS)}, got {got}")
        for name, fn in ks.items():
            if not is_kernel(fn):
                raise TypeError(f"{type(self).__name__}.kernels()[{name!r}] must be a "
                                f"numba.njit function, got {describe(fn)}")
        return ks

    def __repr__(self) -> str:
        return f"{type(self).__name__}()"


class Dynamics(Component):
    """Unknown dynamics h at acceleration level, ``qdd = M^-1 (tau - C qd - Q) + h``.

    Kernels: ``h(t, x, p, s) -> (h1, h2)`` in rad/s^2 at the true state ``x``, evaluated at
    every integrator stage (so it must not change ``s``), and ``update(t, x, p, s, dtc)``, called
    once per control tick before the plant advances, for dynamics with memory (fatigue, a reflex
    delay). See :class:`rehabgp.dynamics.UserDynamics` to wrap a plain ``h(t, q, qd)``.
    """

    kind = "dynamics"
    KERNELS = ("h", "update")


class Estimator(Component):
    """Estimator of h from the measured state and the applied torque.

    Kernels: ``output(t, y, mv, p, s, out)`` fills ``out = [h_hat1, h_hat2, aux1, aux2]``
    before the torque is known; ``update(t, y, tau, mv, p, s, out, dtc)`` advances the state
    over one control period with the applied torque.
    """

    kind = "estimator"
    KERNELS = ("output", "update")
    #: estimator classes by name, for rebuilding one from result metadata
    registry: ClassVar[dict[str, type]] = {}

    def __init_subclass__(cls, **kwargs) -> None:
        super().__init_subclass__(**kwargs)
        Estimator.registry[cls.__name__] = cls

    @classmethod
    def from_dict(cls, data: dict) -> Estimator:
        """Inverse of :meth:`to_dict`."""
        return cls()

    def diagnose(self, result, warn: bool = True, stacklevel: int = 2) -> dict:
        """Checks of a run from the estimator's own theory (convergence, gain conditions).

        Returns a dict of figures; warns when the theory's conditions fail. The base estimator
        has none.
        """
        return {}

    def convergence_bound(self, result) -> float:
        """Time from the start of ``result`` after which the theory guarantees the output, s."""
        return 0.0

    def check_rate(self, control_dt: float) -> None:
        """Refuse (ValueError) or warn about a period at which the discretised estimator is
        unstable or meaningless; called by :func:`rehabgp.simulate` before anything runs."""
        return None


class Compensation(Component):
    """Source of the compensation term ``c`` that the controller subtracts (an estimate of h).

    Kernel: ``value(t, y, est, h, p, s, out)`` fills ``out = [c1, c2, std1, std2]``.
    """

    kind = "compensation"
    KERNELS = ("value",)
    #: registry name ("none", "fte", "gp", "oracle", ...)
    name: ClassVar[str] = "custom"
    #: whether the source needs an estimator in the loop
    needs_estimator: ClassVar[bool] = False

    def to_dict(self) -> dict:
        return {"type": type(self).__name__, "name": self.name}


class Controller(Component):
    """Torque law. Kernel: ``torque(t, y, c, mv, p, s) -> (tau1, tau2)`` in N m."""

    kind = "controller"
    KERNELS = ("torque",)
    #: the compensation source whose ``out`` reaches the kernel as ``c``
    compensation: Compensation


class Supervisor(Component):
    """Last stage before the actuator: limits, soft stops.

    Kernel: ``filter(t, y, tc1, tc2, est, c, p, s) -> (tau1, tau2, flag)``: ``tc`` the
    controller's command, ``est`` the estimator's and ``c`` the compensation's ``out`` (so a
    supervisor can stop on a non-finite estimate or an unsure GP); ``flag`` is 0 when the command
    passes unchanged and a positive code of the intervention otherwise, logged per tick in the
    ``flag`` column.
    """

    kind = "supervisor"
    KERNELS = ("filter",)


class Integrator(Component):
    """Fixed-step integration scheme of the analytic plant.

    Kernel: ``step(f, t, dt, q1, q2, qd1, qd2, tau1, tau2, a) -> (q1, q2, qd1, qd2)`` with the
    torque held over the step. :attr:`order` is the declared global order of accuracy, which the
    tests check generically.
    """

    kind = "integrator"
    KERNELS = ("step",)
    order: ClassVar[int] = 0
    name: ClassVar[str] = "custom"

    def to_dict(self) -> dict:
        return {"type": type(self).__name__, "name": self.name, "order": self.order}


class FaultInjector(Component):
    """Injects faults into the loop's signals, for testing detection and safe behaviour.

    Kernels, each given the tick time ``t`` and index ``k`` and returning the int bit mask of
    the faults it injected (0: none): ``measure(t, k, y, p, s)`` changes the measurement ``y``
    (4) in place after the sensor model and before the estimator; ``estimate(t, k, est, p, s)``
    the estimator's ``out`` (4) before anything reads it; ``compensation(t, k, c, p, s)`` the
    compensation's ``out`` (4) before the controller reads it; ``torque(t, k, tau1, tau2, p,
    s) -> (tau1, tau2, code, age)`` maps the supervisor's output to the torque the actuator
    applies, ``age`` being how many ticks late it is. The loop then never lets a non-finite
    torque through (see :mod:`rehabgp.core.loop`). :class:`rehabgp.faults.NoFaults` (the
    default) changes nothing; :class:`rehabgp.faults.Faults` injects a list of specs.
    """

    kind = "faults"
    KERNELS = ("measure", "estimate", "compensation", "torque")


# --- kernels shared by the built-ins ------------------------------------------------------


@njit(cache=True, error_model="numpy")
def no_update_dynamics(t, x, p, s, dtc):  # pragma: no cover - compiled
    """Dynamics ``update`` kernel of memoryless dynamics."""
    return None


@njit(cache=True, error_model="numpy")
def _nan_output(t, y, mv, p, s, out):  # pragma: no cover - compiled
    out[0], out[1], out[2], out[3] = np.nan, np.nan, np.nan, np.nan


@njit(cache=True, error_model="numpy")
def _no_update(t, y, tau, mv, p, s, out, dtc):  # pragma: no cover - compiled
    return None


class NoEstimator(Estimator):
    """The loop's default when no estimator runs: its output is NaN and nothing is logged."""

    def kernels(self):
        return {"output": _nan_output, "update": _no_update}
