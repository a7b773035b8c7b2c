"""The simulation entry point: one closed loop composed of pluggable compiled components."""

from __future__ import annotations

import math
import time
import warnings

import numba
import numpy as np

from rehabgp._progress import Progress
from rehabgp._validation import as_array, check_int, check_real, describe
from rehabgp._version import __version__
from rehabgp.control import ZeroTorque
from rehabgp.core import loop as L
from rehabgp.core.components import (
    Controller,
    Dynamics,
    Estimator,
    FaultInjector,
    LoopContext,
    Monitor,
    NoEstimator,
    Supervisor,
    fresh_state,
)
from rehabgp.core.compose import compose_loop, kernel_typing_error
from rehabgp.core.integrators import make_integrator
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

__all__ = ["Simulation", "SimulationInterrupted", "simulate"]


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
    clearly, naming the function and the time."""
    name = getattr(h, "__qualname__", repr(h))

    def wrapped(t, q, qd):
        try:
            out = np.asarray(h(t, q, qd), dtype=float)
        except Exception as exc:
            raise ValueError(f"dynamics {name!r} raised {type(exc).__name__} at t = {t:.6g} s: "
                             f"{exc}") from exc
        if out.shape != (2,):
            raise ValueError(f"dynamics {name!r} must return shape (2,), got {out.shape} at "
                             f"t = {t:.6g} s")
        if not np.all(np.isfinite(out)):
            raise ValueError(f"dynamics {name!r} returned a non-finite value {out} at "
                             f"t = {t:.6g} s")
        return out

    return wrapped


def _kernel_h(dyn: Dynamics, p, s):
    """A Python ``h(t, q, qd)`` evaluating a compiled dynamics kernel (for Python plants)."""
    kernel = dyn.checked_kernels()["h"]

    def h(t, q, qd):
        return np.array(kernel(t, np.concatenate([q, qd]), p, s))

    return h


def simulate(
    T: float,
    dt: float = 1e-4,
    *,
    params: RobotParams | None = None,
    true_params: RobotParams | None = None,
    plant=None,
    dynamics="zero",
    dynamics_options: dict | None = None,
    controller: Controller | None = None,
    estimator: Estimator | None = None,
    sensor: Sensor | None = None,
    sampler: IntegrateAndDump | None = None,
    control_dt: float | None = None,
    torque_limit=None,
    supervisor: Supervisor | None = None,
    joint_limits: JointLimits | None = None,
    faults: FaultInjector | None = None,
    monitor: FaultMonitor | None = None,
    q0=(0.0, 0.0),
    qd0=(0.0, 0.0),
    t0: float = 0.0,
    method="rk4",
    log_every: int = 1,
    seed: int = 0,
    progress: bool = False,
    max_steps: float = MAX_STEPS,
    max_log_bytes: float = MAX_LOG_BYTES,
) -> SimulationResult:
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
    return Simulation(
        T, dt, params=params, true_params=true_params, plant=plant, dynamics=dynamics,
        dynamics_options=dynamics_options, controller=controller, estimator=estimator,
        sensor=sensor, sampler=sampler, control_dt=control_dt, torque_limit=torque_limit,
        supervisor=supervisor, joint_limits=joint_limits, faults=faults, monitor=monitor,
        q0=q0, qd0=qd0, t0=t0,
        method=method, log_every=log_every, seed=seed, max_steps=max_steps,
        max_log_bytes=max_log_bytes,
    ).run(progress=progress)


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

    def __init__(
        self,
        T: float,
        dt: float = 1e-4,
        *,
        params: RobotParams | None = None,
        true_params: RobotParams | None = None,
        plant=None,
        dynamics="zero",
        dynamics_options: dict | None = None,
        controller: Controller | None = None,
        estimator: Estimator | None = None,
        sensor: Sensor | None = None,
        sampler: IntegrateAndDump | None = None,
        control_dt: float | None = None,
        torque_limit=None,
        supervisor: Supervisor | None = None,
        joint_limits: JointLimits | None = None,
        faults: FaultInjector | None = None,
        monitor: FaultMonitor | None = None,
        q0=(0.0, 0.0),
        qd0=(0.0, 0.0),
        t0: float = 0.0,
        method="rk4",
        log_every: int = 1,
        seed: int = 0,
        max_steps: float = MAX_STEPS,
        max_log_bytes: float = MAX_LOG_BYTES,
    ) -> None:
        dt = check_real("dt", dt, low=0.0, low_inclusive=False)
        T = check_real("T", T, low=0.0, low_inclusive=False)
        if T < dt:
            raise ValueError(f"T must be >= dt = {dt}, got {T}")
        t0 = check_real("t0", t0)
        steps, n_ticks = ticks(T, dt, control_dt, _NAMES)
        control_dt = dt if control_dt is None else control_dt
        nsub = round(control_dt / dt)
        control_dt = nsub * dt
        integrator = make_integrator(method)
        log_every = check_int("log_every", log_every, low=1)
        check_budget([(f"T = {T!r} at dt = {dt!r}", steps, n_ticks, log_every)],
                     {"max_steps": "max_steps", "max_log_bytes": "max_log_bytes"},
                     check_real("max_steps", max_steps, low=1.0),
                     check_real("max_log_bytes", max_log_bytes, low=1.0))
        seed = check_int("seed", seed, low=0)
        q0 = as_array("q0", q0, shape=(2,))
        qd0 = as_array("qd0", qd0, shape=(2,))

        params = RobotParams.coerce(params)
        true_params = params if true_params is None else RobotParams.coerce(true_params,
                                                                              "true_params")
        plant = _resolve_plant(plant, true_params)
        h = make_scenario(dynamics, plant.params, **(dynamics_options or {}))

        if controller is not None and not isinstance(controller, Controller):
            raise TypeError(f"controller must be a Controller (for example FeedbackLinearization), "
                            f"got {describe(controller)}")
        if estimator is not None and not isinstance(estimator, Estimator):
            raise TypeError(f"estimator must be an Estimator (for example FiniteTimeEstimator), "
                            f"got {describe(estimator)}")
        ctrl = ZeroTorque() if controller is None else controller
        if ctrl.compensation.needs_estimator and estimator is None:
            raise ValueError(f"controller compensation {ctrl.compensation.name!r} needs an "
                             f"estimator")
        sensor = Sensor() if sensor is None else sensor
        if not isinstance(sensor, Sensor):
            raise TypeError(f"sensor must be a Sensor, got {describe(sensor)}")
        joint_limits = JointLimits() if joint_limits is None else joint_limits
        if not isinstance(joint_limits, JointLimits):
            raise TypeError(f"joint_limits must be a JointLimits, got {describe(joint_limits)}")
        if sampler is not None and not isinstance(sampler, IntegrateAndDump):
            raise TypeError(f"sampler must be an IntegrateAndDump, got {describe(sampler)}")
        if sampler is not None and estimator is None:
            raise ValueError("a sampler needs an estimator whose output it averages")
        if supervisor is None:
            supervisor = TorqueLimit(torque_limit)
        elif torque_limit is not None:
            raise ValueError("give torque_limit or a supervisor, not both")
        elif not isinstance(supervisor, Supervisor):
            raise TypeError(f"supervisor must be a Supervisor, got {describe(supervisor)}")
        faults = NoFaults() if faults is None else faults
        if not isinstance(faults, FaultInjector):
            raise TypeError(f"faults must be a FaultInjector (for example Faults), got "
                            f"{describe(faults)}")
        monitor = FaultMonitor() if monitor is None else monitor
        if not isinstance(monitor, Monitor):
            raise TypeError(f"monitor must be a Monitor (for example FaultMonitor), got "
                            f"{describe(monitor)}")

        x0 = np.concatenate([q0, qd0])
        for i in range(2):
            if not (joint_limits.q_min[i] <= q0[i] <= joint_limits.q_max[i]) or \
                    abs(qd0[i]) > joint_limits.qd_max[i]:
                raise ValueError(f"initial state q0={q0.tolist()}, qd0={qd0.tolist()} is outside "
                                 f"the joint limits {joint_limits.to_dict()}")

        if estimator is not None:
            estimator.check_discretisation(control_dt)
        compiled = plant.compiled_integration() and isinstance(h, Dynamics)
        components = {
            "dynamics": h if isinstance(h, Dynamics) else zero(plant.params),
            "estimator": NoEstimator() if estimator is None else estimator,
            "compensation": ctrl.compensation, "controller": ctrl, "supervisor": supervisor,
            "integrator": integrator, "faults": faults, "monitor": monitor,
        }
        ctx = LoopContext(params, plant.params, dt, control_dt, t0, x0, joint_limits=joint_limits,
                          sensor=sensor, estimator=estimator is not None)
        p = {kind: comp.params(ctx) for kind, comp in components.items()}
        states = {kind: fresh_state(comp.initial_state(ctx)) for kind, comp in components.items()}
        mod = compose_loop(components)

        sample_every = sampler.window_ticks(control_dt) if sampler is not None else 0
        n_samples = n_ticks // sample_every if sample_every else 0
        m = LoopModel(
            dt=dt, t0=t0, nsub=nsub, log_every=log_every, sample_every=sample_every,
            noisy=sensor.noisy, mv_nom=params.packed(), mv_true=plant.params.packed(),
            noise_std=sensor.std(), resolution=sensor.resolution(),
            q_min=np.array(joint_limits.q_min), q_max=np.array(joint_limits.q_max),
            qd_max=np.array(joint_limits.qd_max))
        d = new_data(x0, states, -(-n_ticks // log_every), n_samples)
        rng = np.random.default_rng(seed)
        h_fn = None
        if not compiled:
            h_fn = (_kernel_h(h, p["dynamics"], d.dyn_s) if isinstance(h, Dynamics)
                    else _checked_h(h))

        metadata = {
            "rehabgp_version": __version__,
            "T": T, "dt": dt, "control_dt": control_dt, "t0": t0, "n_ticks": n_ticks,
            "method": integrator.name, "log_every": log_every, "seed": seed,
            "q0": q0.tolist(), "qd0": qd0.tolist(),
            "params": params.to_dict(), "plant": plant.to_dict(),
            "dynamics": h.to_dict() if isinstance(h, Dynamics) else
            {"name": getattr(dynamics, "__name__", str(dynamics)), "callable": True},
            "controller": controller.to_dict() if controller is not None else None,
            "estimator": estimator.to_dict() if estimator is not None else None,
            "sensor": sensor.to_dict(), "sampler": sampler.to_dict() if sampler else None,
            "supervisor": supervisor.to_dict(), "integrator": integrator.to_dict(),
            "torque_limit": getattr(supervisor, "tau_max", np.full(2, np.inf)).tolist(),
            "joint_limits": joint_limits.to_dict(),
            "faults": faults.to_dict(), "monitor": monitor.to_dict(),
            "loop": "compiled" if compiled else "python", "loop_key": mod.key,
        }

        self._mod, self._m, self._d, self._p, self._rng = mod, m, d, p, rng
        self._components, self._ctx, self._h_fn, self._plant = components, ctx, h_fn, plant
        self._sensor, self._estimator, self._sampler = sensor, estimator, sampler
        self._joint_limits, self._integrator = joint_limits, integrator
        self.n_ticks, self.control_dt, self.compiled, self.metadata = (
            n_ticks, control_dt, compiled, metadata)
        self._status, self._wall, self._qdd_warned = L.STATUS_OK, 0.0, False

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
        return self.ticks_done >= self.n_ticks or self._status != L.STATUS_OK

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
        :meth:`~rehabgp.core.components.Component.initial_state` unless ``keep_state``.
        """
        old = self._components.get(kind)
        if old is None or kind == "integrator":
            raise ValueError(f"kind must be one of {sorted(set(self._components) - {'integrator'})}"
                             f", got {kind!r}")
        if component.checked_kernels() != old.checked_kernels():
            raise ValueError(f"the new {kind} must have the same kernels as the old "
                             f"({type(old).__name__}); build a new Simulation instead")
        self._components[kind] = component
        self._p[kind] = component.params(self._ctx)
        if kind == "compensation":
            self._components["controller"].compensation = component
        if not keep_state:
            self._d = self._d._replace(
                **{STATE_FIELDS[kind]: fresh_state(component.initial_state(self._ctx))})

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
            while self.ticks_done < target and self._status == L.STATUS_OK:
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
            d.x[:] = self._plant.advance(t, x, np.array(tau), nsub, dt, self._integrator.name,
                                         h_fn)
            qdd = self._plant.last_qdd
            if not self._qdd_warned and not np.isfinite(qdd).all():
                self._qdd_warned = True
                warnings.warn(f"{type(self._plant).__name__} reports no acceleration "
                              f"(last_qdd is NaN): h_true falls back to the scenario's h",
                              stacklevel=4)
            mod.py_finish_tick(m, d, float(qdd[0]), float(qdd[1]), fault, alarm)
            self._status = mod.py_check_state(m, d)
            if self._status != L.STATUS_OK:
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
        res.metadata["status"] = ("diverged" if self._status != L.STATUS_OK
                                  else "ok" if self.ticks_done >= self.n_ticks else "running")
        if self._status != L.STATUS_OK:
            state = self._d.x.copy()
            nonfinite = self._status == L.STATUS_NONFINITE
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

