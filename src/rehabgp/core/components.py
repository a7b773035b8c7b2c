"""Interfaces of the closed-loop components: what each kind supplies to the compiled loop.

:func:`rehabgp.simulate` composes eight kinds of component around the plant (each kind's
:attr:`~Component.SIGNATURES` holds its kernels' signatures, checked when it is bound):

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
monitor         ``FaultMonitor``             ``check(t, y, est, c, ts1, ts2, tau1, tau2,
                                             late, tau_last, p, s) -> alarm``
==============  ===========================  ================================================

Arguments: ``t`` time in s; ``x`` the true state ``[q1, q2, qd1, qd2]`` and ``y`` the measured
one (float64 arrays of 4, read-only); ``mv`` the packed nominal model
(:meth:`RobotParams.packed`); ``p`` the component's parameters (returned by :meth:`params`,
any numba-compatible value, constant during the run: the built-ins return a NamedTuple, so that
kernels read parameters by name); ``s`` its carried state (a float64 array, at least one entry,
also usable as scratch space, or a NamedTuple of float64 arrays; mutable, changed in place);
``out`` a float64 array of 4 the kernel fills:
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
bit mask of the faults they injected (:func:`rehabgp.core.monitor.fault_bit`) and ``age`` the
number of ticks by which the applied torque is late (0 when on time). The monitor's ``check``
gets the supervisor's command ``ts``, the applied (finite) torque ``tau``, its delay ``late``
and the torque ``tau_last`` applied at the tick before, and returns the alarms' bit mask.

The loop (:mod:`rehabgp.core.loop`) is specialised for each combination of kernels and cached on
disk (:mod:`rehabgp.core.compose`), so a user's component runs exactly as fast as a built-in:
write the kernels with ``@numba.njit``, subclass the kind and return them from
:meth:`Component.kernels`. The kernel *identity* (its code, closure values and everything it
reaches, module attributes included) is part of the cache key, so editing a kernel or a helper
it calls recompiles the loop.
"""

from __future__ import annotations

import inspect
from dataclasses import dataclass
from typing import Any, ClassVar

import numpy as np
from numba import njit
from numba.core.dispatcher import Dispatcher

from rehabgp._deprecation import deprecated_alias, warn_deprecated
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
    "Monitor",
    "NoEstimator",
    "Supervisor",
    "check_arity",
    "fresh_state",
    "is_kernel",
    "kernel_name",
]


def is_kernel(fn) -> bool:
    """Whether ``fn`` is a numba-compiled function (a CPU dispatcher) the loop can call."""
    return isinstance(fn, Dispatcher)


def _parse_signature(spec: str) -> tuple[tuple[str, ...], int | None]:
    """``("name(a, b) -> (r1, r2)")`` -> the argument names and the number of returned values
    (None: the return value is not used; 1: one scalar)."""
    head, _, ret = spec.partition("->")
    args = tuple(a.strip() for a in head[head.index("(") + 1: head.rindex(")")].split(","))
    ret = ret.strip()
    if not ret:
        return args, None
    return args, ret.count(",") + 1 if ret.startswith("(") else 1


def kernel_name(fn) -> str:
    """``module.qualname (file:line)`` of a kernel, for messages."""
    py = getattr(fn, "py_func", fn)
    code = getattr(py, "__code__", None)
    where = f" ({code.co_filename}:{code.co_firstlineno})" if code is not None else ""
    return f"{getattr(py, '__module__', '?')}.{getattr(py, '__qualname__', repr(py))}{where}"


def check_arity(fn, spec: str, what: str) -> None:
    """TypeError unless the Python function behind kernel ``fn`` takes the arguments of
    ``spec`` positionally; the message names ``what`` (the slot), the function and ``spec``."""
    py = getattr(fn, "py_func", fn)
    n = len(_parse_signature(spec)[0])
    try:
        sig = inspect.signature(py)
    except (TypeError, ValueError):  # a builtin without a signature: numba types it
        return
    params = list(sig.parameters.values())
    if any(p.kind is p.VAR_POSITIONAL for p in params):
        return
    positional = [p for p in params if p.kind in (p.POSITIONAL_ONLY, p.POSITIONAL_OR_KEYWORD)]
    required = [p for p in positional if p.default is p.empty]
    kw_required = [p for p in params if p.kind is p.KEYWORD_ONLY and p.default is p.empty]
    if not len(required) <= n <= len(positional) or kw_required:
        raise TypeError(f"{what} is {kernel_name(fn)} with the signature {py.__name__}{sig}; "
                        f"it must take {n} arguments: {spec}")


def fresh_state(state) -> Any:
    """A component's initial state as the loop carries it: a float64 array (at least one
    entry), or a NamedTuple of float64 arrays (each copied)."""
    if isinstance(state, tuple) and hasattr(state, "_fields"):
        return type(state)(*(np.array(v, dtype=float) for v in state))
    s = np.array(state, dtype=float).reshape(-1)
    return s if s.size else np.zeros(1)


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
    joint_limits : JointLimits, optional
        The run's safety envelope (the defaults when None).
    sensor : Sensor, optional
        The run's sensor model (a perfect one when None).
    estimator : bool
        Whether an estimator runs (its output is then checked by the monitor).
    """

    params: RobotParams
    true_params: RobotParams
    dt: float
    control_dt: float
    t0: float
    x0: np.ndarray
    joint_limits: Any = None
    sensor: Any = None
    estimator: bool = True


class Component:
    """Base of every loop component.

    A kind sets :attr:`kind` and :attr:`SIGNATURES` (the kernels :meth:`kernels` must return,
    by name, with the signature the loop calls them with; :attr:`KERNELS` are their names); a
    component implements :meth:`kernels`; :meth:`params` and :meth:`initial_state` default to
    "no parameters, no state". Parameters are any numba-compatible value (a NamedTuple of
    floats and arrays names them); the state is a float64 array or a NamedTuple of float64
    arrays, which the kernels change in place.
    """

    kind: ClassVar[str] = "component"
    SIGNATURES: ClassVar[dict[str, str]] = {}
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

    def initial_state(self, ctx: LoopContext) -> Any:
        """Initial carried state: a float64 array (by default ``max(1, state_size())`` zeros)
        or a NamedTuple of float64 arrays."""
        return np.zeros(max(1, self.state_size()))

    def to_dict(self) -> dict:
        """JSON-serialisable description for result metadata."""
        return {"type": type(self).__name__}

    describe = deprecated_alias("to_dict", "0.5.0", method=True)  # the 0.1 name

    def checked_kernels(self) -> dict[str, Any]:
        """:meth:`kernels`, checked to be exactly :attr:`KERNELS`, compiled, and taking the
        arguments of :attr:`SIGNATURES` (TypeError naming the function and the signature)."""
        ks = self.kernels()
        if not isinstance(ks, dict) or set(ks) != set(self.KERNELS):
            got = sorted(ks) if isinstance(ks, dict) else describe(ks)
            raise TypeError(f"{type(self).__name__}.kernels() must return the {self.kind} "
                            f"kernels {list(self.KERNELS)}, got {got}")
        for name, fn in ks.items():
            what = f"{type(self).__name__}.kernels()[{name!r}]"
            if not is_kernel(fn):
                raise TypeError(f"{what} must be a numba.njit function, got {describe(fn)}")
            check_arity(fn, self.SIGNATURES[name], what)
        return ks

    def user_function(self, name: str) -> tuple[Any, str]:
        """The function to name in an error about kernel ``name`` and the signature it must
        have: the kernel itself (a wrapper such as :class:`~rehabgp.dynamics.UserDynamics`
        names the user's function it calls)."""
        return self.kernels()[name], self.SIGNATURES[name]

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
    SIGNATURES: ClassVar[dict[str, str]] = {"h": "h(t, x, p, s) -> (h1, h2)",
                                            "update": "update(t, x, p, s, dtc)"}
    KERNELS = tuple(SIGNATURES)

    @property
    def has_memory(self) -> bool:
        """Whether h depends on the run's past (state that ``update`` carries, such as fatigue
        or a reflex delay), so that h evaluated from Python at ``(t, q, qd)`` alone is not the
        h a run saw there. False unless a subclass says otherwise."""
        return False


class Estimator(Component):
    """Estimator of h from the measured state and the applied torque.

    Kernels: ``output(t, y, mv, p, s, out)`` fills ``out = [h_hat1, h_hat2, aux1, aux2]``
    before the torque is known; ``update(t, y, tau, mv, p, s, out, dtc)`` advances the state
    over one control period with the applied torque.
    """

    kind = "estimator"
    SIGNATURES: ClassVar[dict[str, str]] = {
        "output": "output(t, y, mv, p, s, out)", "update": "update(t, y, tau, mv, p, s, out, dtc)"}
    KERNELS = tuple(SIGNATURES)
    #: estimator classes by name, for rebuilding one from result metadata
    registry: ClassVar[dict[str, type]] = {}

    def __init_subclass__(cls, **kwargs) -> None:
        super().__init_subclass__(**kwargs)
        Estimator.registry[cls.__name__] = cls
        if "check_rate" in vars(cls) and "check_discretisation" not in vars(cls):
            # an estimator written for 0.5 overrides the old name: the loop calls the new one
            warn_deprecated(f"{cls.__name__}.check_rate()", "check_discretisation()", "0.6.0")
            old = vars(cls)["check_rate"]
            cls.check_discretisation = lambda self, control_dt, **kw: old(self, control_dt)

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

    def check_discretisation(self, control_dt: float, *, qd_max: float | None = None,
                             names: dict | None = None) -> None:
        """Refuse (ValueError) or warn about a period at which the discretised estimator is
        unstable or meaningless; called by :func:`rehabgp.simulate` and the experiment's
        checks before anything runs. ``qd_max`` is the joint-rate envelope (rad/s, the default
        joint limits' when None) and ``names`` maps a parameter (``"control_dt"``, a gain) to
        how the caller spells it in the message. The base estimator accepts every period."""
        return None

    def planned_bound(self, control_dt: float, qd0=None) -> float:
        """Convergence bound known before a run at ``control_dt`` from the initial rates
        ``qd0`` (to size the identification's samples), s; the base estimator has none (0)."""
        return 0.0

    def convergence_bound(self, result) -> float:
        """Time from the start of ``result`` after which the theory guarantees the output, s."""
        return 0.0

    check_rate = deprecated_alias("check_discretisation", "0.6.0", method=True)  # the 0.5 name


class Compensation(Component):
    """Source of the compensation term ``c`` that the controller subtracts (an estimate of h).

    Kernel: ``value(t, y, est, h, p, s, out)`` fills ``out = [c1, c2, std1, std2]``.
    """

    kind = "compensation"
    SIGNATURES: ClassVar[dict[str, str]] = {"value": "value(t, y, est, h, p, s, out)"}
    KERNELS = tuple(SIGNATURES)
    #: registry name ("none", "fte", "gp", "oracle", ...)
    name: ClassVar[str] = "custom"
    #: whether the source needs an estimator in the loop
    needs_estimator: ClassVar[bool] = False

    def to_dict(self) -> dict:
        return {"type": type(self).__name__, "name": self.name}


class Controller(Component):
    """Torque law. Kernel: ``torque(t, y, c, mv, p, s) -> (tau1, tau2)`` in N m."""

    kind = "controller"
    SIGNATURES: ClassVar[dict[str, str]] = {"torque": "torque(t, y, c, mv, p, s) -> (tau1, tau2)"}
    KERNELS = tuple(SIGNATURES)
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
    SIGNATURES: ClassVar[dict[str, str]] = {
        "filter": "filter(t, y, tc1, tc2, est, c, p, s) -> (tau1, tau2, flag)"}
    KERNELS = tuple(SIGNATURES)


class Integrator(Component):
    """Fixed-step integration scheme of the analytic plant.

    Kernel: ``step(f, t, dt, q1, q2, qd1, qd2, tau1, tau2, a) -> (q1, q2, qd1, qd2)`` with the
    torque held over the step. :attr:`order` is the declared global order of accuracy, which the
    tests check generically.
    """

    kind = "integrator"
    SIGNATURES: ClassVar[dict[str, str]] = {
        "step": "step(f, t, dt, q1, q2, qd1, qd2, tau1, tau2, a) -> (q1, q2, qd1, qd2)"}
    KERNELS = tuple(SIGNATURES)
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
    SIGNATURES: ClassVar[dict[str, str]] = {
        "measure": "measure(t, k, y, p, s) -> code",
        "estimate": "estimate(t, k, est, p, s) -> code",
        "compensation": "compensation(t, k, c, p, s) -> code",
        "torque": "torque(t, k, tau1, tau2, p, s) -> (tau1, tau2, code, age)"}
    KERNELS = tuple(SIGNATURES)


class Monitor(Component):
    """Detection of implausible signals at every tick (it changes nothing).

    Kernel: ``check(t, y, est, c, ts1, ts2, tau1, tau2, late, tau_last, p, s) -> alarm``: the
    measurement ``y`` (4), the estimator's ``est`` and the compensation's ``c`` (4 each), the
    supervisor's command ``ts``, the torque ``tau`` the plant receives (finite: after the
    loop's guard), ``late`` its delay in ticks and ``tau_last`` the torque applied at the tick
    before (2); returns the int bit mask of the alarms
    (:func:`rehabgp.core.monitor.fault_bit`). :class:`rehabgp.core.monitor.FaultMonitor` is the
    built-in.
    """

    kind = "monitor"
    SIGNATURES: ClassVar[dict[str, str]] = {
        "check": "check(t, y, est, c, ts1, ts2, tau1, tau2, late, tau_last, p, s) -> alarm"}
    KERNELS = tuple(SIGNATURES)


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
