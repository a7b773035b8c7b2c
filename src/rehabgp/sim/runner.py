"""The simulation entry point: one closed loop composed of pluggable compiled components."""

from __future__ import annotations

import math
import time

import numpy as np

from rehabgp import __version__
from rehabgp._progress import Progress
from rehabgp._validation import as_array, check_int, check_real, describe
from rehabgp.control import ZeroTorque
from rehabgp.dynamics.scenarios import make_scenario, zero
from rehabgp.estimators.sampling import IntegrateAndDump
from rehabgp.robot.params import RobotParams
from rehabgp.sim import loop as L
from rehabgp.sim.components import (
    Controller,
    Dynamics,
    Estimator,
    LoopContext,
    NoEstimator,
    Supervisor,
)
from rehabgp.sim.compose import compose_loop
from rehabgp.sim.integrators import make_integrator
from rehabgp.sim.plants import AnalyticPlant, Plant
from rehabgp.sim.result import SimulationDiverged, SimulationResult
from rehabgp.sim.sensor import JointLimits, Sensor
from rehabgp.sim.supervisors import TorqueLimit
from rehabgp.sim.workspace import LoopModel, new_data

__all__ = ["simulate"]

#: control ticks per compiled chunk: bounds the noise buffer and sets the progress granularity
CHUNK_TICKS = 50_000


def _resolve_plant(plant, true_params: RobotParams) -> Plant:
    if plant is None or plant == "analytic":
        return AnalyticPlant(true_params)
    if plant == "mujoco":
        from rehabgp.sim.mujoco_plant import MujocoPlant

        return MujocoPlant(true_params)
    if isinstance(plant, Plant):
        return plant
    raise TypeError(f"plant must be 'analytic', 'mujoco' or a Plant, got {describe(plant)}")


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
    q0=(0.0, 0.0),
    qd0=(0.0, 0.0),
    t0: float = 0.0,
    method="rk4",
    log_every: int = 1,
    seed: int = 0,
    progress: bool = False,
) -> SimulationResult:
    """Simulate the robot in closed loop with a fixed-step integrator.

    The controller and estimator run every ``control_dt`` on the measured state and hold their
    torque (zero-order hold) while the plant integrates ``control_dt / dt`` steps of ``dt``.
    Every part of the loop is a component (:mod:`rehabgp.sim.components`) with compiled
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
    plant : {"analytic", "mujoco"} or Plant, optional
        The plant that is integrated; the analytic plant by default.
    dynamics : str, Dynamics or callable
        Unknown dynamics h: a scenario name (``rehabgp.dynamics.SCENARIOS``), a
        ``"module:function"`` reference, a :class:`~rehabgp.sim.components.Dynamics`
        component, or a callable ``h(t, q, qd) -> (2,)`` in rad/s^2 (compiled when it is a
        ``numba.njit`` function, else through the Python loop with a one-time warning).
    dynamics_options : dict, optional
        Options of a named scenario.
    controller : Controller, optional
        Torque law (for example :class:`FeedbackLinearization`); zero torque when omitted.
    estimator : Estimator, optional
        Estimator of h run on the measured state (for example :class:`FiniteTimeEstimator`);
        its :meth:`~rehabgp.sim.components.Estimator.diagnose` checks the run afterwards.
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
        Last stage before the actuator; :class:`~rehabgp.sim.supervisors.TorqueLimit` by
        default.
    joint_limits : JointLimits, optional
        Safety envelope; the run stops with :class:`SimulationDiverged` outside it.
    q0, qd0 : array_like, shape (2,)
        Initial joint angles (rad) and rates (rad/s).
    t0 : float
        Initial time in s.
    method : {"rk4", "euler"} or Integrator
        Integration scheme of the analytic plant (:mod:`rehabgp.sim.integrators`).
    log_every : int
        Record every ``log_every``-th control tick (>= 1) to bound memory on long runs.
    seed : int
        Seed of the sensor-noise generator; same inputs and seed give identical arrays.
    progress : bool
        Show a progress bar on stderr when the run takes more than a second.

    Returns
    -------
    SimulationResult

    Raises
    ------
    SimulationDiverged
        If the state becomes non-finite or leaves ``joint_limits``; the partial result is
        attached as ``exc.result``.
    """
    dt = check_real("dt", dt, low=0.0, low_inclusive=False)
    T = check_real("T", T, low=0.0, low_inclusive=False)
    if T < dt:
        raise ValueError(f"T must be >= dt = {dt}, got {T}")
    t0 = check_real("t0", t0)
    control_dt = dt if control_dt is None else check_real(
        "control_dt", control_dt, low=0.0, low_inclusive=False)
    nsub = round(control_dt / dt)
    if nsub < 1 or abs(nsub * dt - control_dt) > 1e-9 * control_dt:
        raise ValueError(f"control_dt must be a whole multiple of dt = {dt}, got {control_dt}")
    control_dt = nsub * dt
    n_ticks = math.floor(T / control_dt + 1e-9)
    if n_ticks < 1:
        raise ValueError(f"T must be >= control_dt = {control_dt}, got {T}")
    integrator = make_integrator(method)
    log_every = check_int("log_every", log_every, low=1)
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

    x0 = np.concatenate([q0, qd0])
    for i in range(2):
        if not (joint_limits.q_min[i] <= q0[i] <= joint_limits.q_max[i]) or \
                abs(qd0[i]) > joint_limits.qd_max[i]:
            raise ValueError(f"initial state q0={q0.tolist()}, qd0={qd0.tolist()} is outside "
                             f"the joint limits {joint_limits.to_dict()}")

    compiled = plant.compiled_integration() and isinstance(h, Dynamics)
    components = {
        "dynamics": h if isinstance(h, Dynamics) else zero(plant.params),
        "estimator": NoEstimator() if estimator is None else estimator,
        "compensation": ctrl.compensation, "controller": ctrl, "supervisor": supervisor,
        "integrator": integrator,
    }
    ctx = LoopContext(params, plant.params, dt, control_dt, t0, x0)
    p = {kind: comp.params(ctx) for kind, comp in components.items()}
    states = {kind: np.array(comp.initial_state(ctx), dtype=float)
              for kind, comp in components.items()}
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
    args = (p["estimator"], p["compensation"], p["controller"], p["supervisor"])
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
        "loop": "compiled" if compiled else "python", "loop_key": mod.key,
    }

    bar = Progress(total=n_ticks * control_dt, enabled=progress, label="simulate")
    started = time.perf_counter()
    status = L.STATUS_OK
    done = 0
    count = d.count[0]
    while done < n_ticks and status == L.STATUS_OK:
        n = min(CHUNK_TICKS, n_ticks - done)
        noise = rng.standard_normal((n, 4)) if sensor.noisy else np.zeros((1, 4))
        if compiled:
            status = mod.run_chunk(n, m, d, noise, p["dynamics"], *args)
        else:
            for k in range(n):
                t = mod.py_tick_time(m, d)
                x = d.x.copy()
                h1, h2 = h_fn(t, x[:2], x[2:])
                tau = mod.py_control_tick(t, m, d, noise[k] if sensor.noisy else noise[0], h1, h2,
                                       *args)
                mod.py_advance_dynamics(t, m, d, p["dynamics"])
                d.x[:] = plant.advance(t, x, np.array(tau), nsub, dt, integrator.name, h_fn)
                status = mod.py_check_state(m, d)
                if status != L.STATUS_OK:
                    break
        done = int(count["tick"])
        bar.update(done * control_dt)
    bar.close()
    metadata["wall_seconds"] = time.perf_counter() - started
    metadata["n_saturated_ticks"] = int(count["sat"])

    result = SimulationResult(d.log[: count["rec"]].copy(),
                              d.samples[: count["samp"]].copy() if sampler else None, metadata)
    if status != L.STATUS_OK:
        t_fail = t0 + int(count["tick"]) * nsub * dt
        state = d.x.copy()
        why = ("the state became non-finite" if status == L.STATUS_NONFINITE
               else f"the state left the joint limits {joint_limits.to_dict()}")
        metadata["status"] = "diverged"
        raise SimulationDiverged(
            f"simulation diverged at t = {t_fail:.6g} s: {why} "
            f"(q = {state[:2].tolist()}, qd = {state[2:].tolist()})",
            t_fail, state, result)
    metadata["status"] = "ok"
    if estimator is not None:
        estimator.diagnose(result, stacklevel=3)
    return result
