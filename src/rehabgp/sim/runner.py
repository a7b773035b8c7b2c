"""The simulation entry point: one closed loop composed of pluggable compiled components."""

from __future__ import annotations

import copy
import inspect
import math
import time
import warnings
from collections.abc import Callable
from dataclasses import dataclass, fields
from typing import NamedTuple

import numba
import numpy as np

from rehabgp._errors import UserCodeError
from rehabgp._progress import Progress
from rehabgp._validation import as_array, check_int, check_real, describe
from rehabgp._version import __version__
from rehabgp.control import ZeroTorque
from rehabgp.control.compensation import OnlineGPCompensation
from rehabgp.core.components import (
    Controller,
    Dynamics,
    Estimator,
    FaultInjector,
    Integrator,
    LoopContext,
    Monitor,
    NoEstimator,
    Supervisor,
    fresh_state,
)
from rehabgp.core.compose import compose_loop, kernel_typing_error
from rehabgp.core.integrators import make_integrator
from rehabgp.core.loop import STATUS_NONFINITE, STATUS_OK
from rehabgp.core.loop_cache import compile_lock
from rehabgp.core.monitor import FaultMonitor
from rehabgp.core.preflight import MAX_LOG_BYTES, MAX_STEPS, check_budget, ticks
from rehabgp.core.sensor import JointLimits, Sensor
from rehabgp.core.workspace import STATE_FIELDS, LoopModel, LoopParams, new_data
from rehabgp.dynamics.scenarios import make_scenario, zero
from rehabgp.estimators.sampling import IntegrateAndDump
from rehabgp.faults import NoFaults
from rehabgp.robot.params import RobotParams
from rehabgp.safety.limits import TorqueLimit
from rehabgp.sim.plants import AnalyticPlant, Plant
from rehabgp.sim.result import SimulationDiverged, SimulationResult

__all__ = ["OnlineLearningWarning", "Simulation", "SimulationInterrupted", "SimulationOptions",
           "simulate"]


def _resolve_plant(plant, true_params: RobotParams) -> Plant:
    if plant is None or plant == "analytic":
        return AnalyticPlant(true_params)
    if plant == "mujoco":
        from rehabgp.sim.mujoco_plant import MujocoPlant

        return MujocoPlant(true_params)
    if plant == "myoleg":
        from rehabgp.sim.myoleg import MyoLegPlant

        return MyoLegPlant(true_params)
    if isinstance(plant, Plant):
        return plant
    raise TypeError(f"plant must be 'analytic', 'mujoco', 'myoleg' or a Plant, got "
                    f"{describe(plant)}")


def _checked_h(h):
    """Wrap a user callable so that a wrong shape, a non-finite value or an exception fails
    as the user's error (:class:`~rehabgp._errors.UserCodeError`, a ``ValueError``), naming
    the function and the time; one that is already a ``UserCodeError`` (the CLI's guard of a
    ``"file.py:function"``) passes unchanged."""
    name = getattr(h, "__qualname__", repr(h))

    def fail(t, what, cause=None):
        raise UserCodeError(f"error in your function {name} at t = {t:.6g} s: {what}",
                            function=name, time=float(t)) from cause

    def wrapped(t, q, qd):
        try:
            out = np.asarray(h(t, q, qd), dtype=float)
        except UserCodeError:
            raise
        except Exception as exc:
            fail(t, f"raised {type(exc).__name__}: {exc}", exc)
        if out.shape != (2,):
            fail(t, f"must return shape (2,), got {out.shape}")
        if not np.all(np.isfinite(out)):
            fail(t, f"returned a non-finite value {out.tolist()}")
        return out

    return wrapped


def _kernel_h(dyn: Dynamics, p, s):
    """A Python ``h(t, q, qd)`` evaluating a compiled dynamics kernel (for Python plants)."""
    kernel = dyn.checked_kernels()["h"]

    def h(t, q, qd):
        return np.array(kernel(t, np.concatenate([q, qd]), p, s))

    return h


class OnlineLearningWarning(UserWarning):
    """An online-learning compensation is run where it cannot learn (:func:`simulate`)."""


@dataclass(frozen=True)
class SimulationOptions:
    """The keyword options of :func:`simulate` and :class:`Simulation`, written once.

    Both take ``(T, dt=1e-4, **options)`` with these names and defaults (``simulate`` adds
    ``progress``); their signatures are built from this class (:func:`_signature`), and the
    meaning of each is documented in :func:`simulate`.
    """

    params: RobotParams | None = None
    true_params: RobotParams | None = None
    plant: Plant | str | None = None
    dynamics: Dynamics | str | Callable = "zero"
    dynamics_options: dict | None = None
    controller: Controller | None = None
    estimator: Estimator | None = None
    sensor: Sensor | None = None
    sampler: IntegrateAndDump | None = None
    control_dt: float | None = None
    torque_limit: float | np.ndarray | None = None
    supervisor: Supervisor | None = None
    joint_limits: JointLimits | None = None
    faults: FaultInjector | None = None
    monitor: FaultMonitor | None = None
    q0: np.ndarray | tuple = (0.0, 0.0)
    qd0: np.ndarray | tuple = (0.0, 0.0)
    t0: float = 0.0
    method: Integrator | str = "rk4"
    log_every: int = 1
    seed: int = 0
    max_steps: float = MAX_STEPS
    max_log_bytes: float = MAX_LOG_BYTES

    @classmethod
    def of(cls, caller: str, options: dict) -> SimulationOptions:
        """The options of a call, refusing a keyword that is not one (TypeError)."""
        unknown = sorted(set(options) - _OPTION_NAMES)
        if unknown:
            raise TypeError(f"{caller}() got an unexpected keyword argument {unknown[0]!r}")
        return cls(**options)


_OPTION_NAMES = frozenset(f.name for f in fields(SimulationOptions))


def _signature(progress: bool) -> inspect.Signature:
    """``(T, dt=1e-4, *, <SimulationOptions>)``, with ``progress`` after ``seed`` if asked."""
    kw = inspect.Parameter.KEYWORD_ONLY
    params = [inspect.Parameter("T", inspect.Parameter.POSITIONAL_OR_KEYWORD, annotation="float"),
              inspect.Parameter("dt", inspect.Parameter.POSITIONAL_OR_KEYWORD, default=1e-4,
                                annotation="float")]
    for f in fields(SimulationOptions):
        params.append(inspect.Parameter(f.name, kw, default=f.default, annotation=f.type))
        if f.name == "seed" and progress:
            params.append(inspect.Parameter("progress", kw, default=False, annotation="bool"))
    return inspect.Signature(params, return_annotation="SimulationResult" if progress else None)


def simulate(T: float, dt: float = 1e-4, *, progress: bool = False,
             **options) -> SimulationResult:
    """Simulate the robot in closed loop with a fixed-step integrator.

    The controller and estimator run every ``control_dt`` on the measured state and hold their
    torque (zero-order hold) while the plant integrates ``control_dt / dt`` steps of ``dt``.
    Every part of the loop is a component (:mod:`rehabgp.core.components`) with compiled
    kernels; with the analytic plant and compiled dynamics (a built-in scenario, a
    :class:`~rehabgp.dynamics.UserDynamics` or any ``numba.njit`` ``h(t, q, qd)``) the whole loop
    runs compiled (``metadata["loop"] == "compiled"``); a plain Python ``h`` or a plant that
    must be stepped from Python (MuJoCo, a ``Plant`` with its own ``advance``) runs the same
    compiled per-tick function from a Python loop.

    Parameters
    ----------
    T : float
        Duration in s (>= dt).
    dt : float
        Integration step in s (> 0).
    params : RobotParams, optional
        Nominal model known to the controller and estimator (default preset when omitted).
    true_params : RobotParams, optional
        Parameters of the true plant (model mismatch); ``params`` when omitted.
    plant : {"analytic", "mujoco", "myoleg"} or Plant, optional
        The plant that is integrated; the analytic plant by default ("myoleg": a
        :class:`~rehabgp.sim.myoleg.MyoLegPlant` with its defaults and ``true_params`` as the
        robot's links).
    dynamics : str, Dynamics or callable
        Unknown dynamics h: a scenario name (``rehabgp.dynamics.SCENARIOS``), a
        ``"module:function"`` reference, a :class:`~rehabgp.core.components.Dynamics`
        component, or a callable ``h(t, q, qd) -> (2,)`` in rad/s^2 (compiled when it is a
        ``numba.njit`` function, else through the Python loop with a one-time warning).
    dynamics_options : dict, optional
        Options of a named scenario.
    controller : Controller, optional
        Torque law (for example :class:`FeedbackLinearization`); zero torque when omitted.
    estimator : Estimator, optional
        Estimator of h run on the measured state (for example :class:`FiniteTimeEstimator`);
        its :meth:`~rehabgp.core.components.Estimator.diagnose` checks the run afterwards.
    sensor : Sensor, optional
        Noise and quantisation of the measurement; perfect sensing when omitted.
    sampler : IntegrateAndDump, optional
        Window-averaging sampler of the estimator output (see ``result.samples``).
    control_dt : float, optional
        Controller and estimator period in s, a whole multiple of ``dt``; ``dt`` by default.
    torque_limit : float or array_like (2,), optional
        Symmetric actuator limit in N m (> 0); saturated ticks are logged. Shorthand for
        ``supervisor=TorqueLimit(torque_limit)``.
    supervisor : Supervisor, optional
        Last stage before the actuator; :class:`~rehabgp.safety.limits.TorqueLimit` by
        default.
    joint_limits : JointLimits, optional
        Safety envelope; the run stops with :class:`SimulationDiverged` outside it.
    faults : FaultInjector, optional
        Faults injected into the measurement, the estimator's and the compensation's outputs
        and the applied torque (:class:`~rehabgp.faults.Faults`); none by default. The
        specs are recorded in ``metadata["faults"]``, the injected and detected faults per tick
        in the ``fault`` and ``alarm`` log columns (see :meth:`SimulationResult.events`).
    monitor : Monitor, optional
        The loop's fault monitor, a component (:class:`~rehabgp.core.monitor.FaultMonitor`
        with its defaults when omitted). Whatever the faults, the plant never receives a
        non-finite torque: the loop applies zero torque on that joint instead and raises an alarm.
    q0, qd0 : array_like, shape (2,)
        Initial joint angles (rad) and rates (rad/s).
    t0 : float
        Initial time in s.
    method : {"rk4", "euler"} or Integrator
        Integration scheme of the analytic plant (:mod:`rehabgp.core.integrators`).
    log_every : int
        Record every ``log_every``-th control tick (>= 1) to bound memory on long runs.
    seed : int
        Seed of the sensor-noise generator; same inputs and seed give identical arrays.
    progress : bool
        Show a progress bar on stderr when the run takes more than a second.
    max_steps, max_log_bytes : float
        Caps on the integration steps (``T / dt``) and on the memory of the log
        (:data:`rehabgp.core.preflight.MAX_STEPS`, :data:`~rehabgp.core.preflight.MAX_LOG_BYTES`); a
        run above them is refused before anything is allocated.

    Returns
    -------
    SimulationResult

    Raises
    ------
    SimulationDiverged
        If the state becomes non-finite or leaves ``joint_limits``; the partial result is
        attached as ``exc.result``.
    SimulationInterrupted
        On Ctrl-C (the compiled loop returns to Python several times a second); the partial
        result is attached as ``exc.result``.

    See Also
    --------
    Simulation : the same run, advanced piece by piece (for example to update a learned model
        between segments).
    """
    if isinstance(getattr(options.get("controller"), "compensation", None),
                  OnlineGPCompensation):
        warnings.warn(
            "simulate() runs an OnlineGPCompensation with its current GP and does not learn "
            "(nothing can update the model during one call): use "
            "rehabgp.experiments.pipeline.run_online to learn while the exercise runs, or "
            "ConfidentGPCompensation for a fixed model", OnlineLearningWarning, stacklevel=2)
    return Simulation(T, dt, **options).run(progress=progress)


simulate.__signature__ = _signature(progress=True)


#: wall-clock time one compiled chunk aims at, s: Ctrl-C is seen between chunks
CHUNK_SECONDS = 0.2
#: bounds of the chunk length in control ticks (the first chunk is the smallest)
CHUNK_MIN_TICKS, CHUNK_MAX_TICKS = 1_000, 1_000_000

_NAMES = {"T": "T", "dt": "dt", "control_dt": "control_dt"}


class SimulationInterrupted(KeyboardInterrupt):
    """A run stopped by Ctrl-C; ``result`` holds everything logged up to then."""

    def __init__(self, message: str, result: SimulationResult) -> None:
        super().__init__(message)
        self.result = result


class Simulation:
    """A closed-loop run that can be advanced piece by piece and resumed.

    Takes the arguments of :func:`simulate` (which is ``Simulation(...).run()``); everything
    is validated and allocated at construction, nothing runs until :meth:`advance` or
    :meth:`run`. Between two calls a component can be replaced by another with the same
    kernels (:meth:`replace`), for example a GP compensation whose model was updated with the
    samples of the last segment: the compiled loop is reused.

    Examples
    --------
    >>> sim = Simulation(10.0, 1e-4, dynamics="eq35", controller=FeedbackLinearization())
    >>> while not sim.done:
    ...     sim.advance(0.5)        # simulate the next half second
    >>> result = sim.result()
    """

    def __init__(self, T: float, dt: float = 1e-4, **options) -> None:
        o = SimulationOptions.of("Simulation", options)
        run = _check_run(T, dt, o)
        parts = _check_parts(o, run)
        components = _assemble(parts, run)
        ctx = LoopContext(parts.params, parts.plant.params, run.dt, run.control_dt, run.t0,
                          run.x0, joint_limits=parts.joint_limits, sensor=parts.sensor,
                          estimator=parts.estimator is not None)
        p = {kind: comp.params(ctx) for kind, comp in components.items()}
        mod = compose_loop(components)
        m, d = _workspace(parts, run, components, ctx)
        compiled = parts.plant.compiled_integration() and isinstance(parts.h, Dynamics)
        h_fn = None
        if not compiled:
            h_fn = (_kernel_h(parts.h, p["dynamics"], d.dyn_s) if isinstance(parts.h, Dynamics)
                    else _checked_h(parts.h))

        self._mod, self._m, self._d, self._p = mod, m, d, p
        self._rng = np.random.default_rng(run.seed)
        self._components, self._ctx, self._h_fn, self._plant = components, ctx, h_fn, parts.plant
        self._sensor, self._estimator, self._sampler = parts.sensor, o.estimator, o.sampler
        self._joint_limits = parts.joint_limits
        # the analytic plant steps with the integrator component itself (its step kernel as
        # Python, a user's scheme too); a plant with its own integrator is told the name
        self._method = run.integrator if isinstance(parts.plant, AnalyticPlant) else \
            run.integrator.name
        self.n_ticks, self.control_dt, self.compiled = run.n_ticks, run.control_dt, compiled
        self.metadata = _metadata(o, run, parts, components, compiled, mod.key)
        self._status, self._wall, self._qdd_warned = STATUS_OK, 0.0, False

    # --- progress ------------------------------------------------------------------------
    @property
    def ticks_done(self) -> int:
        """Control ticks simulated so far."""
        return int(self._d.count[0]["tick"])

    @property
    def time(self) -> float:
        """Simulated time of the next tick, s (the expression of ``loop.tick_time``, which IEEE
        arithmetic evaluates identically in Python)."""
        return self._m.t0 + (self.ticks_done * self._m.nsub) * self._m.dt

    @property
    def done(self) -> bool:
        """Whether the run reached its end or stopped."""
        return self.ticks_done >= self.n_ticks or self._status != STATUS_OK

    @property
    def state(self) -> np.ndarray:
        """Current true state ``[q1, q2, qd1, qd2]`` (a copy)."""
        return self._d.x.copy()

    def component(self, kind: str):
        """The component of ``kind`` ("dynamics", "estimator", "compensation", ...)."""
        return self._components[kind]

    def replace(self, kind: str, component, keep_state: bool = False) -> None:
        """Use ``component`` for ``kind`` from the next tick on.

        It must supply the same kernels as the one it replaces (so the compiled loop stays the
        same); its parameters may differ in values and array sizes. Its state is reset to its
        :meth:`~rehabgp.core.components.Component.initial_state` unless ``keep_state``. The
        caller's objects are not changed (a new compensation goes into a copy of the
        controller), and :attr:`metadata` describes the components in use from then on, with
        ``metadata["replaced"]`` listing each replacement's ``kind`` and ``time``.
        """
        old = self._components.get(kind)
        if old is None or kind == "integrator":
            raise ValueError(f"kind must be one of {sorted(set(self._components) - {'integrator'})}"
                             f", got {kind!r}")
        if component.checked_kernels() != old.checked_kernels():
            raise ValueError(f"the new {kind} must have the same kernels as the old "
                             f"({type(old).__name__}); build a new Simulation instead")
        field = STATE_FIELDS[kind]
        state = fresh_state(component.initial_state(self._ctx))
        if keep_state and _state_shapes(state) != _state_shapes(getattr(self._d, field)):
            # the kernels would read and write the old state's memory with the new sizes
            raise ValueError(f"keep_state=True needs a state of the same size: the new {kind} "
                             f"has {_state_shapes(state)}, the old "
                             f"{_state_shapes(getattr(self._d, field))}")
        self._components[kind] = component
        self._p[kind] = component.params(self._ctx)
        if not keep_state:
            self._d = self._d._replace(**{field: state})
        if kind == "compensation":
            controller = copy.copy(self._components["controller"])
            controller.compensation = component
            self._components["controller"] = controller
        if kind == "estimator":
            self._estimator = component
        self.metadata = {**self.metadata, **_component_metadata(self._components, kind),
                         "replaced": [*self.metadata.get("replaced", ()),
                                      {"kind": kind, "time": self.time}]}

    # --- running -------------------------------------------------------------------------
    def advance(self, duration: float | None = None, progress=None) -> int:
        """Simulate ``duration`` more seconds (whole control ticks; to the end if None).

        Returns the number of ticks run. Stops early, without raising, when the state diverges
        (see :meth:`run` and :meth:`result`). Ctrl-C raises :class:`SimulationInterrupted`
        with the partial result within about ``CHUNK_SECONDS`` of wall time.
        """
        remaining = self.n_ticks - self.ticks_done
        if duration is not None:
            duration = check_real("duration", duration, low=0.0)
            remaining = min(remaining, math.floor(duration / self.control_dt + 1e-9))
        start, target = self.ticks_done, self.ticks_done + remaining
        chunk = CHUNK_MIN_TICKS
        try:
            while self.ticks_done < target and self._status == STATUS_OK:
                n = min(chunk, target - self.ticks_done)
                began = time.perf_counter()
                self._run_ticks(n)
                elapsed = time.perf_counter() - began
                self._wall += elapsed
                # aim each chunk at CHUNK_SECONDS of wall time, so that Ctrl-C is seen soon
                chunk = int(min(CHUNK_MAX_TICKS, max(CHUNK_MIN_TICKS, n * CHUNK_SECONDS
                                                     / max(elapsed, 1e-6))))
                if progress is not None:
                    progress.update(self.ticks_done * self.control_dt)
        except KeyboardInterrupt:
            partial = self._partial()
            partial.metadata["status"] = "interrupted"
            raise SimulationInterrupted(
                f"simulation interrupted at t = {self.time:.6g} s", partial) from None
        return self.ticks_done - start

    def _run_ticks(self, n: int) -> None:
        params = LoopParams(**{kind: self._p[kind] for kind in LoopParams._fields})
        try:
            self._run_ticks_with(n, params)
        except numba.core.errors.TypingError as exc:  # a kernel that does not fit its slot
            raise kernel_typing_error(self._components, self._mod.kernel_arguments(
                self._m, self._d, params), exc) from None

    def _run_ticks_with(self, n: int, p: LoopParams) -> None:
        mod, m, d = self._mod, self._m, self._d
        noisy = self._sensor.noisy
        noise = self._rng.standard_normal((n, 4)) if noisy else np.zeros((1, 4))
        if self.compiled:
            if mod.run_chunk.signatures:
                self._status = mod.run_chunk(n, m, d, noise, p)
            else:  # the first call compiles or loads the loop: once across processes
                with compile_lock(mod.__file__):
                    self._status = mod.run_chunk(n, m, d, noise, p)
            return
        h_fn, nsub, dt = self._h_fn, m.nsub, m.dt
        for k in range(n):
            t = mod.py_tick_time(m, d)
            x = d.x.copy()
            h1, h2 = h_fn(t, x[:2], x[2:])
            *tau, fault, alarm = mod.py_control_tick(t, m, d, noise[k] if noisy else noise[0],
                                                     h1, h2, p)
            mod.py_advance_dynamics(t, m, d, p.dynamics)
            d.x[:] = self._plant.advance(t, x, np.array(tau), nsub, dt, self._method, h_fn)
            qdd = self._plant.last_qdd
            if not self._qdd_warned and not np.isfinite(qdd).all():
                self._qdd_warned = True
                warnings.warn(f"{type(self._plant).__name__} reports no acceleration "
                              f"(last_qdd is NaN): h_true falls back to the scenario's h",
                              stacklevel=4)
            mod.py_finish_tick(m, d, float(qdd[0]), float(qdd[1]), fault, alarm)
            self._status = mod.py_check_state(m, d)
            if self._status != STATUS_OK:
                return

    def _partial(self) -> SimulationResult:
        count, d = self._d.count[0], self._d
        metadata = dict(self.metadata, wall_seconds=self._wall,
                        n_saturated_ticks=int(count["sat"]))
        return SimulationResult(d.log[: count["rec"]].copy(),
                                d.samples[: count["samp"]].copy() if self._sampler else None,
                                metadata)

    def result(self) -> SimulationResult:
        """Everything logged so far, with ``metadata["status"]`` ("ok", "diverged" or
        "running"); a diverged run also has ``metadata["stop"]``: its ``time`` (s), ``cause``
        ("state_nonfinite" or "joint_limits"), ``message`` and offending ``state``."""
        res = self._partial()
        res.metadata["status"] = ("diverged" if self._status != STATUS_OK
                                  else "ok" if self.ticks_done >= self.n_ticks else "running")
        if self._status != STATUS_OK:
            state = self._d.x.copy()
            nonfinite = self._status == STATUS_NONFINITE
            why = ("the state became non-finite" if nonfinite
                   else f"the state left the joint limits {self._joint_limits.to_dict()}")
            res.metadata["stop"] = {
                "time": self.time,
                "cause": "state_nonfinite" if nonfinite else "joint_limits",
                "message": f"{why} (q = {state[:2].tolist()}, qd = {state[2:].tolist()})",
                "state": state.tolist()}
        return res

    def run(self, progress: bool = False) -> SimulationResult:
        """Advance to the end and return the result (what :func:`simulate` does).

        Raises :class:`SimulationDiverged` with the partial result if the state diverged; runs
        the estimator's :meth:`~rehabgp.core.components.Estimator.diagnose` on a finished run
        into which no fault was injected (its theory's checks assume the fault-free loop).
        """
        bar = Progress(total=self.n_ticks * self.control_dt, enabled=progress, label="simulate")
        try:
            self.advance(progress=bar)
        finally:
            bar.close()
        result = self.result()
        stop = result.metadata.get("stop")
        if stop is not None:
            raise SimulationDiverged(
                f"simulation diverged at t = {stop['time']:.6g} s: {stop['message']}",
                stop["time"], np.array(stop["state"]), result)
        if self._estimator is not None and not result.fault.any():
            self._estimator.diagnose(result, stacklevel=4)
        return result


Simulation.__signature__ = _signature(progress=False)

class _Run(NamedTuple):
    """The checked size and timing of a run."""

    T: float
    dt: float
    t0: float
    control_dt: float
    nsub: int
    n_ticks: int
    log_every: int
    seed: int
    q0: np.ndarray
    qd0: np.ndarray
    x0: np.ndarray
    integrator: Integrator


class _Parts(NamedTuple):
    """The checked parts of a run, defaults filled in."""

    params: RobotParams
    plant: Plant
    h: Dynamics | Callable
    controller: Controller
    sensor: Sensor
    joint_limits: JointLimits
    estimator: Estimator | None
    sampler: IntegrateAndDump | None
    supervisor: Supervisor
    faults: FaultInjector
    monitor: FaultMonitor


def _check_run(T, dt, o: SimulationOptions) -> _Run:
    """Validation of the timing, the size (step and log budgets) and the initial state."""
    dt = check_real("dt", dt, low=0.0, low_inclusive=False)
    T = check_real("T", T, low=0.0, low_inclusive=False)
    if T < dt:
        raise ValueError(f"T must be >= dt = {dt}, got {T}")
    t0 = check_real("t0", o.t0)
    steps, n_ticks = ticks(T, dt, o.control_dt, _NAMES)
    control_dt = dt if o.control_dt is None else o.control_dt
    nsub = round(control_dt / dt)
    control_dt = nsub * dt
    integrator = make_integrator(o.method)
    log_every = check_int("log_every", o.log_every, low=1)
    check_budget([(f"T = {T!r} at dt = {dt!r}", steps, n_ticks, log_every)],
                 {"max_steps": "max_steps", "max_log_bytes": "max_log_bytes"},
                 check_real("max_steps", o.max_steps, low=1.0),
                 check_real("max_log_bytes", o.max_log_bytes, low=1.0))
    seed = check_int("seed", o.seed, low=0)
    q0 = as_array("q0", o.q0, shape=(2,))
    qd0 = as_array("qd0", o.qd0, shape=(2,))
    return _Run(T, dt, t0, control_dt, nsub, n_ticks, log_every, seed, q0, qd0,
                np.concatenate([q0, qd0]), integrator)


def _check_type(name: str, value, cls, example: str = ""):
    if not isinstance(value, cls):
        raise TypeError(f"{name} must be a{'n' if cls.__name__[0] in 'AEIOU' else ''} "
                        f"{cls.__name__}{example}, got {describe(value)}")
    return value


def _check_parts(o: SimulationOptions, run: _Run) -> _Parts:
    """Validation of the parts of the loop and their defaults (in the order of the checks of
    0.5, so that the first problem reported stays the same)."""
    params = RobotParams.coerce(o.params)
    true_params = params if o.true_params is None else RobotParams.coerce(o.true_params,
                                                                          "true_params")
    plant = _resolve_plant(o.plant, true_params)
    h = make_scenario(o.dynamics, plant.params, **(o.dynamics_options or {}))
    if o.controller is not None:
        _check_type("controller", o.controller, Controller, " (for example FeedbackLinearization)")
    if o.estimator is not None:
        _check_type("estimator", o.estimator, Estimator, " (for example FiniteTimeEstimator)")
    ctrl = ZeroTorque() if o.controller is None else o.controller
    if ctrl.compensation.needs_estimator and o.estimator is None:
        raise ValueError(f"controller compensation {ctrl.compensation.name!r} needs an "
                         f"estimator")
    sensor = _check_type("sensor", Sensor() if o.sensor is None else o.sensor, Sensor)
    joint_limits = _check_type("joint_limits",
                               JointLimits() if o.joint_limits is None else o.joint_limits,
                               JointLimits)
    if o.sampler is not None:
        _check_type("sampler", o.sampler, IntegrateAndDump)
        if o.estimator is None:
            raise ValueError("a sampler needs an estimator whose output it averages")
    if o.supervisor is None:
        supervisor = TorqueLimit(o.torque_limit)
    elif o.torque_limit is not None:
        raise ValueError("give torque_limit or a supervisor, not both")
    else:
        supervisor = _check_type("supervisor", o.supervisor, Supervisor)
    faults = _check_type("faults", NoFaults() if o.faults is None else o.faults, FaultInjector,
                         " (for example Faults)")
    monitor = _check_type("monitor", FaultMonitor() if o.monitor is None else o.monitor,
                          Monitor, " (for example FaultMonitor)")
    for i in range(2):
        if not (joint_limits.q_min[i] <= run.q0[i] <= joint_limits.q_max[i]) or \
                abs(run.qd0[i]) > joint_limits.qd_max[i]:
            raise ValueError(f"initial state q0={run.q0.tolist()}, qd0={run.qd0.tolist()} is "
                             f"outside the joint limits {joint_limits.to_dict()}")
    if o.estimator is not None:
        o.estimator.check_discretisation(run.control_dt)
    return _Parts(params, plant, h, ctrl, sensor, joint_limits, o.estimator, o.sampler,
                  supervisor, faults, monitor)


def _assemble(parts: _Parts, run: _Run) -> dict:
    """The loop's components by kind."""
    return {
        "dynamics": parts.h if isinstance(parts.h, Dynamics) else zero(parts.plant.params),
        "estimator": NoEstimator() if parts.estimator is None else parts.estimator,
        "compensation": parts.controller.compensation, "controller": parts.controller,
        "supervisor": parts.supervisor, "integrator": run.integrator, "faults": parts.faults,
        "monitor": parts.monitor,
    }


def _workspace(parts: _Parts, run: _Run, components: dict, ctx: LoopContext):
    """The loop's constants (:class:`LoopModel`) and its state and log arrays."""
    sampler, sensor, limits = parts.sampler, parts.sensor, parts.joint_limits
    sample_every = sampler.window_ticks(run.control_dt) if sampler is not None else 0
    n_samples = run.n_ticks // sample_every if sample_every else 0
    m = LoopModel(
        dt=run.dt, t0=run.t0, nsub=run.nsub, log_every=run.log_every,
        sample_every=sample_every, noisy=sensor.noisy, mv_nom=parts.params.packed(),
        mv_true=parts.plant.params.packed(), noise_std=sensor.std(),
        resolution=sensor.resolution(), q_min=np.array(limits.q_min),
        q_max=np.array(limits.q_max), qd_max=np.array(limits.qd_max))
    states = {kind: fresh_state(comp.initial_state(ctx)) for kind, comp in components.items()}
    return m, new_data(run.x0, states, -(-run.n_ticks // run.log_every), n_samples)


def _metadata(o: SimulationOptions, run: _Run, parts: _Parts, components: dict,
              compiled: bool, loop_key) -> dict:
    """What the result records about the run (``SimulationResult.metadata``)."""
    h = parts.h
    return {
        "rehabgp_version": __version__,
        "T": run.T, "dt": run.dt, "control_dt": run.control_dt, "t0": run.t0,
        "n_ticks": run.n_ticks, "method": run.integrator.name, "log_every": run.log_every,
        "seed": run.seed, "q0": run.q0.tolist(), "qd0": run.qd0.tolist(),
        "params": parts.params.to_dict(), "plant": parts.plant.to_dict(),
        "dynamics": h.to_dict() if isinstance(h, Dynamics) else
        {"name": getattr(o.dynamics, "__name__", str(o.dynamics)), "callable": True},
        "controller": o.controller.to_dict() if o.controller is not None else None,
        "estimator": parts.estimator.to_dict() if parts.estimator is not None else None,
        "sensor": parts.sensor.to_dict(),
        "sampler": parts.sampler.to_dict() if parts.sampler else None,
        **_component_metadata(components, "supervisor"),
        "integrator": run.integrator.to_dict(),
        "joint_limits": parts.joint_limits.to_dict(),
        "faults": parts.faults.to_dict(), "monitor": parts.monitor.to_dict(),
        "loop": "compiled" if compiled else "python", "loop_key": loop_key,
    }


def _state_shapes(state) -> list:
    """The shapes of a component's state: one array or a NamedTuple of arrays."""
    return [np.shape(v) for v in state] if isinstance(state, tuple) else [np.shape(state)]


def _component_metadata(components: dict, kind: str) -> dict:
    """The metadata entries that describe the component of ``kind`` (after a replace)."""
    comp = components[kind]
    if kind in ("compensation", "controller"):
        return {"controller": components["controller"].to_dict()}
    if kind == "supervisor":
        return {"supervisor": comp.to_dict(),
                "torque_limit": getattr(comp, "tau_max", np.full(2, np.inf)).tolist()}
    if kind == "estimator" and isinstance(comp, NoEstimator):
        return {"estimator": None}
    return {kind: comp.to_dict()}

