"""The simulation entry point: one closed loop with pluggable plant, estimator, controller."""

from __future__ import annotations

import math
import time

import numpy as np

from rehabgp import __version__
from rehabgp._progress import Progress
from rehabgp._validation import as_array, check_choice, check_int, check_real, describe
from rehabgp.control.feedback_linearization import (
    COMPENSATION_CODES,
    GP_FEATURES,
    FeedbackLinearization,
)
from rehabgp.dynamics.scenarios import Scenario, make_scenario
from rehabgp.estimators.fte import VARIANT_CODES, FiniteTimeEstimator, check_sliding_condition
from rehabgp.estimators.sampling import IntegrateAndDump
from rehabgp.robot.params import RobotParams
from rehabgp.signals import paper_reference
from rehabgp.sim import loop as L
from rehabgp.sim.plants import METHODS, AnalyticPlant, Plant
from rehabgp.sim.result import SimulationDiverged, SimulationResult
from rehabgp.sim.sensor import JointLimits, Sensor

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
    """Wrap a user callable so that a wrong shape or a non-finite value fails clearly."""

    def wrapped(t, q, qd):
        out = np.asarray(h(t, q, qd), dtype=float)
        if out.shape != (2,):
            raise ValueError(f"dynamics callable must return shape (2,), got {out.shape}")
        if not np.all(np.isfinite(out)):
            raise ValueError(f"dynamics callable returned a non-finite value {out} at t={t}")
        return out

    return wrapped


def _gp_arrays(controller):
    if controller is not None and controller.compensation == "gp":
        arrays = controller.gp.compiled_arrays()
        feat = np.array([GP_FEATURES.index(f) for f in controller.gp_features], dtype=np.int64)
        return arrays, feat
    dummy = (np.zeros((1, 1)), np.zeros(1), np.ones(1), np.zeros((2, 1)), np.zeros((2, 1)),
             np.zeros((2, 1)), 0, np.zeros(2), np.ones(2))
    return dummy, np.zeros(1, dtype=np.int64)


def simulate(
    T: float,
    dt: float = 1e-4,
    *,
    params: RobotParams | None = None,
    true_params: RobotParams | None = None,
    plant=None,
    dynamics="zero",
    dynamics_options: dict | None = None,
    controller: FeedbackLinearization | None = None,
    estimator: FiniteTimeEstimator | None = None,
    sensor: Sensor | None = None,
    sampler: IntegrateAndDump | None = None,
    control_dt: float | None = None,
    torque_limit=None,
    joint_limits: JointLimits | None = None,
    q0=(0.0, 0.0),
    qd0=(0.0, 0.0),
    t0: float = 0.0,
    method: str = "rk4",
    log_every: int = 1,
    seed: int = 0,
    progress: bool = False,
) -> SimulationResult:
    """Simulate the robot in closed loop with a fixed-step integrator.

    The controller and estimator run every ``control_dt`` on the measured state and hold their
    torque (zero-order hold) while the plant integrates ``control_dt / dt`` steps of ``dt``.
    With the analytic plant and a built-in scenario the whole loop runs compiled; a custom
    ``dynamics`` callable or another plant runs the same kernels from a Python loop.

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
    dynamics : str, Scenario or callable
        Unknown dynamics h: a scenario name (``rehabgp.dynamics.SCENARIOS``), a
        ``"module:function"`` reference or a callable ``h(t, q, qd) -> (2,)`` in rad/s^2.
    dynamics_options : dict, optional
        Options of a named scenario.
    controller : FeedbackLinearization, optional
        Torque law; zero torque when omitted.
    estimator : FiniteTimeEstimator, optional
        Finite-time estimator run on the measured state.
    sensor : Sensor, optional
        Noise and quantisation of the measurement; perfect sensing when omitted.
    sampler : IntegrateAndDump, optional
        Window-averaging sampler of the estimator output (see ``result.samples``).
    control_dt : float, optional
        Controller and estimator period in s, a whole multiple of ``dt``; ``dt`` by default.
    torque_limit : float or array_like (2,), optional
        Symmetric actuator limit in N m (> 0); saturated ticks are logged.
    joint_limits : JointLimits, optional
        Safety envelope; the run stops with :class:`SimulationDiverged` outside it.
    q0, qd0 : array_like, shape (2,)
        Initial joint angles (rad) and rates (rad/s).
    t0 : float
        Initial time in s.
    method : {"rk4", "euler"}
        Integration scheme.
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
    method = check_choice("method", method, METHODS)
    log_every = check_int("log_every", log_every, low=1)
    seed = check_int("seed", seed, low=0)
    q0 = as_array("q0", q0, shape=(2,))
    qd0 = as_array("qd0", qd0, shape=(2,))

    params = RobotParams.coerce(params)
    true_params = params if true_params is None else RobotParams.coerce(true_params,
                                                                          "true_params")
    plant = _resolve_plant(plant, true_params)
    h = make_scenario(dynamics, plant.params, **(dynamics_options or {}))

    if controller is not None and not isinstance(controller, FeedbackLinearization):
        raise TypeError(f"controller must be a FeedbackLinearization, got {describe(controller)}")
    if estimator is not None and not isinstance(estimator, FiniteTimeEstimator):
        raise TypeError(f"estimator must be a FiniteTimeEstimator, got {describe(estimator)}")
    if controller is not None and controller.compensation == "fte" and estimator is None:
        raise ValueError("controller compensation 'fte' needs an estimator")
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
    if torque_limit is None:
        tau_max = np.full(2, np.inf)
    else:
        tau_max = np.broadcast_to(as_array("torque_limit", torque_limit, ndim=(0, 1)),
                                  (2,)).astype(float)
        if np.any(tau_max <= 0):
            raise ValueError(f"torque_limit must be > 0, got {tau_max.tolist()}")

    x0 = np.concatenate([q0, qd0])
    for i in range(2):
        if not (joint_limits.q_min[i] <= q0[i] <= joint_limits.q_max[i]) or \
                abs(qd0[i]) > joint_limits.qd_max[i]:
            raise ValueError(f"initial state q0={q0.tolist()}, qd0={qd0.tolist()} is outside "
                             f"the joint limits {joint_limits.to_dict()}")

    # --- pack the configuration for the kernels ---
    ic = np.zeros(L.IC_SIZE, dtype=np.int64)
    fc = np.zeros(L.FC_SIZE)
    ic[L.IC_METHOD] = 1 if method == "rk4" else 0
    ic[L.IC_NSUB] = nsub
    ic[L.IC_LOG_EVERY] = log_every
    fc[L.FC_DT], fc[L.FC_T0] = dt, t0
    fc[L.FC_TAUMAX:L.FC_TAUMAX + 2] = tau_max
    fc[L.FC_QMIN:L.FC_QMIN + 2] = joint_limits.q_min
    fc[L.FC_QMAX:L.FC_QMAX + 2] = joint_limits.q_max
    fc[L.FC_QDMAX:L.FC_QDMAX + 2] = joint_limits.qd_max
    fc[L.FC_STD:L.FC_STD + 4] = sensor.std()
    fc[L.FC_RES:L.FC_RES + 4] = sensor.resolution()
    ic[L.IC_NOISE] = 1 if sensor.noisy else 0
    ref = paper_reference().coeffs()
    if controller is not None:
        ic[L.IC_CTRL] = 1
        ic[L.IC_COMP] = COMPENSATION_CODES[controller.compensation]
        fc[L.FC_K1], fc[L.FC_K2] = controller.k1, controller.k2
        ref = controller.reference.coeffs()
    (Xs, xs, xsc, om, al, be, trend, ys, ysc), gp_feat = _gp_arrays(controller)
    ic[L.IC_TREND] = trend
    gp_z, gp_out = np.zeros(max(1, gp_feat.shape[0])), np.zeros(2)

    st = np.zeros(L.ST_SIZE)
    ist = np.zeros(L.IS_SIZE, dtype=np.int64)
    st[L.ST_X:L.ST_X + 4] = x0
    if estimator is not None:
        ic[L.IC_EST] = 1
        ic[L.IC_VARIANT] = VARIANT_CODES[estimator.variant]
        fc[L.FC_KD], fc[L.FC_NU], fc[L.FC_EPS] = estimator.kd, estimator.nu, estimator.eps
        fc[L.FC_EXPO] = estimator.exponent
        fc[L.FC_DELTA] = estimator.boundary_layer or 0.0
        # the first measurement is noise-free only if the sensor is; xi0 defaults to it
        st[L.ST_XI:L.ST_XI + 2] = estimator._initial_state(qd0)
    n_samples = 0
    if sampler is not None:
        ic[L.IC_SAMPLE_EVERY] = sampler.window_ticks(control_dt)
        n_samples = n_ticks // ic[L.IC_SAMPLE_EVERY]

    log = np.zeros((-(-n_ticks // log_every), L.LOG_SIZE))
    samples = np.zeros((n_samples, L.SAMPLE_SIZE))
    row = np.zeros(L.LOG_SIZE)
    mv_nom, mv_true = params.packed(), plant.params.packed()
    rng = np.random.default_rng(seed)
    compiled = plant.compiled and isinstance(h, Scenario)
    if compiled:
        ic[L.IC_HCODE] = h.code
        hc = h.coeffs
    else:
        h_fn = h if isinstance(h, Scenario) else _checked_h(h)

    metadata = {
        "rehabgp_version": __version__,
        "T": T, "dt": dt, "control_dt": control_dt, "t0": t0, "n_ticks": n_ticks,
        "method": method, "log_every": log_every, "seed": seed,
        "q0": q0.tolist(), "qd0": qd0.tolist(),
        "params": params.to_dict(), "plant": plant.to_dict(),
        "dynamics": h.to_dict() if isinstance(h, Scenario) else
        {"name": getattr(dynamics, "__name__", str(dynamics)), "callable": True},
        "controller": controller.to_dict() if controller is not None else None,
        "estimator": estimator.to_dict() if estimator is not None else None,
        "sensor": sensor.to_dict(), "sampler": sampler.to_dict() if sampler else None,
        "torque_limit": tau_max.tolist(), "joint_limits": joint_limits.to_dict(),
        "loop": "compiled" if compiled else "python",
    }

    bar = Progress(total=n_ticks * control_dt, enabled=progress, label="simulate")
    started = time.perf_counter()
    status = L.STATUS_OK
    done = 0
    while done < n_ticks and status == L.STATUS_OK:
        n = min(CHUNK_TICKS, n_ticks - done)
        noise = rng.standard_normal((n, 4)) if sensor.noisy else np.zeros((1, 4))
        if compiled:
            status = L.run_chunk(n, st, ist, ic, fc, noise, mv_true, hc, mv_nom, ref, gp_feat,
                                 gp_z, gp_out, Xs, xs, xsc, om, al, be, ys, ysc, row, log,
                                 samples)
        else:
            for k in range(n):
                t = t0 + ist[L.IS_TICK] * control_dt
                x = st[L.ST_X:L.ST_X + 4]
                h1, h2 = h_fn(t, x[:2].copy(), x[2:].copy())
                zrow = noise[k] if sensor.noisy else noise[0]
                tau = L.control_tick(t, st, ic, fc, zrow, h1, h2, mv_nom, ref, gp_feat, gp_z,
                                     gp_out, Xs, xs, xsc, om, al, be, ys, ysc, row)
                L.record_tick(row, st, ist, ic, log, samples)
                st[L.ST_X:L.ST_X + 4] = plant.advance(t, x.copy(), np.array(tau), nsub, dt,
                                                     method, h_fn)
                status = L.check_state(st, fc)
                if status != L.STATUS_OK:
                    break
        done = int(ist[L.IS_TICK])
        bar.update(done * control_dt)
    bar.close()
    metadata["wall_seconds"] = time.perf_counter() - started
    metadata["n_saturated_ticks"] = int(ist[L.IS_SAT])

    result = SimulationResult(log[: ist[L.IS_REC]].copy(),
                              samples[: ist[L.IS_SAMP]].copy() if sampler else None, metadata)
    if status != L.STATUS_OK:
        t_fail = t0 + ist[L.IS_TICK] * control_dt
        state = st[L.ST_X:L.ST_X + 4].copy()
        why = ("the state became non-finite" if status == L.STATUS_NONFINITE
               else f"the state left the joint limits {joint_limits.to_dict()}")
        metadata["status"] = "diverged"
        raise SimulationDiverged(
            f"simulation diverged at t = {t_fail:.6g} s: {why} "
            f"(q = {state[:2].tolist()}, qd = {state[2:].tolist()})",
            t_fail, state, result)
    metadata["status"] = "ok"
    if estimator is not None:
        check_sliding_condition(result, estimator, stacklevel=3)
    return result
