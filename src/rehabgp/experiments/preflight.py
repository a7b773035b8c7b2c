"""The validation phase of an experiment: everything is built and checked before anything runs.

:func:`check_experiment` builds the robot, plant, dynamics, estimator, sensor, reference,
controller, sampler and GP of an :class:`~rehabgp.experiments.config.ExperimentConfig`, and
checks what only the combination decides: the discretisation (``control_dt`` a whole multiple
of ``dt``, the sampler's windows a whole number of control ticks, the estimator's
explicit-Euler limit), the size of the runs against the step and memory caps, and that enough
samples remain for the split. A constructor's error is reported with the file and the
``[section] key`` it came from (:func:`rehabgp.experiments.config.built`).
"""

from __future__ import annotations

import functools
import importlib.util
import math
import warnings
from pathlib import Path

import numpy as np

from rehabgp._defaults import argument_default
from rehabgp._errors import UserCodeError, exit_description, exits_raise
from rehabgp._validation import as_array
from rehabgp.control import FeedbackLinearization
from rehabgp.core.components import is_kernel
from rehabgp.core.preflight import check_budget, ticks
from rehabgp.dynamics import make_scenario, resolve_reference
from rehabgp.estimators import ESTIMATOR_TYPES, FiniteTimeEstimator, IntegrateAndDump, KalmanFilter
from rehabgp.experiments.config import (
    _PARAM_KEYS,
    OPTION_COMPENSATIONS,
    ConfigError,
    ExperimentConfig,
    as_config,
    built,
)
from rehabgp.experiments.setup import Setup
from rehabgp.recordings.motion import read_motion
from rehabgp.robot import RobotParams
from rehabgp.safety import SAFETY_TYPE, SUPERVISOR_TYPES
from rehabgp.signals import MultiSine, design_excitation, paper_reference
from rehabgp.sim import JointLimits, Sensor

__all__ = ["check_experiment", "guard_user_function"]


def guard_user_function(fn, ref: str):
    """Wrap a user's ``h(t, q, qd)`` so that its failures name it and the simulated time.

    An exception raised by ``fn``, an attempt to exit (``sys.exit``, ``os._exit``), or a
    result that is not two finite numbers becomes a :class:`UserCodeError` (the CLI's exit
    code 3): "error in your function F at t = ... s: raised / called sys.exit / returned
    non-finite / returned shape".
    """

    def fail(t, what: str, cause=None):
        t = float(t)
        raise UserCodeError(f"error in your function {ref} at t = {t:.6g} s: {what}",
                            function=ref, time=t) from cause

    @functools.wraps(fn)
    def h(t, q, qd):
        try:
            with exits_raise():
                value = fn(t, q, qd)
            out = np.asarray(value, dtype=np.float64)
        except SystemExit as exc:
            fail(t, f"{exit_description(exc)}; return the two numbers of h instead", exc)
        except Exception as exc:
            fail(t, f"raised {type(exc).__name__}: {exc}", exc)
        if out.shape != (2,):
            fail(t, f"returned shape {out.shape}; it must return 2 numbers (rad/s^2)")
        if not np.all(np.isfinite(out)):
            fail(t, f"returned non-finite values {out.tolist()} (q = {np.asarray(q).tolist()}, "
                    f"qd = {np.asarray(qd).tolist()}); it must return 2 finite numbers "
                    f"(rad/s^2)")
        return out

    return h


def _params(where: str, section: str, params: dict | None,
            base: RobotParams | None) -> RobotParams:
    base = RobotParams.default() if base is None else base
    if not params:
        return base
    return built(where, section, RobotParams.from_dict,
                 {"data": "params", **{k: k for k in _PARAM_KEYS}},
                 data={**base.to_dict(), **params})


def emg_setup(cfg: ExperimentConfig, seed: int):
    """The EMG-derived reference of ``[reference] source = "emg"`` (an
    :class:`~rehabgp.emg.EMGReference`): recordings from ``[reference.emg] trial_csv`` and
    ``calibration_csv`` (relative to the configuration's folder), or a synthetic subject's
    trials (``T``, ``fs``, ``flexion``, ``period``, ``calibration_T``; seeded by the experiment
    seed), processed with the :class:`~rehabgp.emg.EMGPipeline` keys."""
    from rehabgp.emg import EMGPipeline, emg_reference, read_emg_csv, synthetic_trials
    from rehabgp.emg.transformer import CSV_KEYS, SYNTHETIC_KEYS, pipeline_keys

    where, section = cfg.source, "reference.emg"
    opts = dict(cfg.reference.emg)
    unknown = sorted(set(opts) - set(pipeline_keys()))
    if unknown:
        raise ConfigError(f"{where}: [reference.emg] unknown key(s) {unknown}; allowed: "
                          f"{', '.join(pipeline_keys())}")
    pipe_opts = {k: v for k, v in opts.items() if k not in SYNTHETIC_KEYS + CSV_KEYS}
    pipeline = built(where, section, EMGPipeline, **pipe_opts)
    if "trial_csv" in opts or "calibration_csv" in opts:
        recs = {}
        for key in ("trial_csv", "calibration_csv"):
            if key not in opts:
                raise ConfigError(f"{where}: [reference.emg] {key} is needed with the other "
                                  f"csv key")
            try:
                recs[key] = read_emg_csv(Path(cfg.base_dir) / opts[key])
            except (ValueError, TypeError) as exc:
                raise ConfigError(f"{where}: [reference.emg] {key}: {exc}") from None
        return built(where, section, emg_reference, {"mvc": "mvc"}, trial=recs["trial_csv"],
                     calibration=recs["calibration_csv"], mvc=opts.get("mvc"),
                     pipeline=pipeline)
    syn = {k: opts[k] for k in SYNTHETIC_KEYS if k in opts}
    trial, calib, intended, _ = built(where, section, synthetic_trials, seed=seed, **syn)
    return emg_reference(trial, calib, pipeline=pipeline, intended=intended)


def _patient_options(where: str, options: dict, emg) -> dict:
    """``[dynamics.options.voluntary] source = "emg"``: the activations the EMG front end
    derived (1 kHz), with the table's ``gains``."""
    vol = options.get("voluntary")
    if not isinstance(vol, dict) or "source" not in vol:
        return options
    if vol["source"] != "emg" or emg is None:
        raise ConfigError(f"{where}: [dynamics.options.voluntary] source must be 'emg' with "
                          f"[reference] source = 'emg', got {vol['source']!r}")
    every = max(1, round(emg.fs / 1000.0))
    rest = {k: v for k, v in vol.items() if k != "source"}
    return {**options, "voluntary": {**rest, "t": emg.t[::every],
                                     "flexor": emg.activation[::every, 0],
                                     "extensor": emg.activation[::every, 1]}}


def _dynamics(cfg: ExperimentConfig, true_params: RobotParams, allow_outside: bool,
              allow_import: bool, emg=None):
    where = cfg.source
    name, options = cfg.dynamics.name, cfg.dynamics.options
    if name == "patient":
        options = _patient_options(where, options, emg)
    if ":" not in name:
        return built(where, "dynamics", make_scenario,
                     {"spec": "name", "bad options": "options"}, spec=name,
                     params=true_params, **options)
    if options:
        raise ConfigError(f"{where}: [dynamics] options are not accepted for code "
                          f"(name = {name!r}); give the function its own defaults")
    try:
        fn = resolve_reference(name, cfg.base_dir, allow_outside=allow_outside,
                               allow_import=allow_import)
    except UserCodeError:
        raise
    except ValueError as exc:
        raise ConfigError(f"{where}: [dynamics] name = {name!r}: {exc}") from None
    # a compiled function runs in the compiled loop; a Python one is guarded so that its
    # failures name it and the simulated time
    h = make_scenario(fn, true_params) if is_kernel(fn) else guard_user_function(fn, name)
    try:
        with exits_raise():
            # fails now, naming the function, rather than after a long run
            h(0.0, np.asarray(cfg.simulation.q0, float), np.asarray(cfg.simulation.qd0, float))
    except UserCodeError:
        raise
    except (Exception, SystemExit) as exc:
        what = (exit_description(exc) if isinstance(exc, SystemExit)
                else f"raised {type(exc).__name__}: {exc}")
        raise UserCodeError(f"error in your function {name} at t = 0 s: {what}",
                            function=name, time=0.0) from exc
    return h


def _plant(cfg: ExperimentConfig, true_params: RobotParams, emg):
    """The plant of ``[plant] type``: its name, or the :class:`~rehabgp.sim.myoleg.MyoLegPlant`
    built once from ``[plant.myoleg]`` (the robot's links are the true parameters) and shared
    by the experiment's runs; ``muscles = "emg"`` takes the EMG front end's activations."""
    kind = cfg.plant.type
    if kind != "myoleg":
        return kind
    from rehabgp.sim.myoleg import MyoLegPlant

    opts = dict(cfg.plant.myoleg)
    if opts.get("muscles") == "emg":
        if emg is None:
            raise ConfigError(f"{cfg.source}: [plant.myoleg] muscles = 'emg' needs [reference] "
                              f"source = 'emg' (the EMG front end's activations)")
        every = max(1, round(emg.fs / 1000.0))
        opts["activations"] = (emg.t[::every], emg.activation[::every, 0],
                               emg.activation[::every, 1])
    return built(cfg.source, "plant.myoleg", MyoLegPlant, {k: k for k in opts},
                 params=true_params, **opts)


def _names(section_T: str) -> dict:
    return {"T": f"[{section_T}] T", "dt": "[simulation] dt",
            "control_dt": "[simulation] control_dt", "kd": "[estimator] kd",
            "nu": "[estimator] nu"}


def check_experiment(cfg: ExperimentConfig, *, allow_outside: bool = False,
                     allow_import: bool = False, max_steps: float | None = None,
                     max_log_bytes: float | None = None) -> Setup:
    """Build and check every object of a configuration; nothing is run or written.

    Parameters
    ----------
    cfg : ExperimentConfig
        From :func:`rehabgp.experiments.load_config` / ``validate_config``.
    allow_outside, allow_import : bool
        Passed to :func:`rehabgp.dynamics.resolve_reference` for ``[dynamics] name`` code.
    max_steps, max_log_bytes : float, optional
        Caps overriding ``[limits]``.

    Returns
    -------
    Setup
        The objects the pipeline needs.

    Raises
    ------
    ConfigError
        Naming the file and the ``[section] key``, the expected value and the value found.
    UserCodeError
        If user code named by the configuration fails when loaded or first called.
    """
    cfg = as_config(cfg)
    seed = cfg.experiment.seed
    params, true_params = _robots(cfg)
    _check_initial_state(cfg)
    estimator = _estimator(cfg)
    sensor = built(cfg.source, "sensor", Sensor, **cfg.sensor.kwargs())
    emg = emg_setup(cfg, seed) if cfg.reference.source == "emg" else None
    reference = _reference(cfg, emg)
    excitation = _excitation(cfg, reference, seed)
    exercises = {"reference": reference} if cfg.control.exercises is None else {
        name: _exercise(cfg, name, table)
        for name, table in cfg.control.exercise_tables().items()}
    if cfg.control.confidence is not None:
        warnings.warn(f"{cfg.source}: [control] confidence is deprecated and ignored: the "
                      f"guarded law of gp_confident and gp_online takes guard_beta and "
                      f"guard_slope_margin (docs/generalization.md)", DeprecationWarning,
                      stacklevel=2)
    gp = built(cfg.source, "gp", cfg.gp.build, {"method": "model"}, seed=seed)
    ident_ticks = _check_runs(cfg, estimator, max_steps, max_log_bytes)
    if cfg.has("identification"):
        _check_sampler(cfg, estimator, ident_ticks)
    if cfg.has("control"):
        _check_control(cfg)
    dynamics = _dynamics(cfg, true_params, allow_outside, allow_import, emg)
    plant = _plant(cfg, true_params, emg)
    supervisor = _supervisor(cfg)
    sim = cfg.simulation
    sim_kwargs = dict(dt=sim.dt, control_dt=cfg.control_dt, method=sim.integrator,
                      q0=list(sim.q0), qd0=list(sim.qd0),
                      torque_limit=_list_or_number(sim.torque_limit), supervisor=supervisor,
                      params=params, true_params=true_params, plant=plant,
                      dynamics=dynamics, sensor=sensor, seed=seed)
    return Setup(params, true_params, plant, dynamics, estimator, sensor,
                 reference, gp, sim_kwargs, excitation=excitation, exercises=exercises,
                 emg=emg)


def _list_or_number(value):
    return list(value) if isinstance(value, tuple) else value


def _robots(cfg: ExperimentConfig) -> tuple[RobotParams, RobotParams]:
    """The nominal robot of ``[robot]`` and the true plant's of ``[plant]``; the plant's
    packages are present."""
    where, plant = cfg.source, cfg.plant
    params = _params(where, "robot.params", cfg.robot.params, None)
    true_params = _params(where, "plant.params", plant.params, params)
    if plant.mass_scale != 1.0:
        true_params = built(where, "plant", true_params.scaled, {"factor": "mass_scale"},
                            factor=plant.mass_scale)
    if plant.type == "mujoco" and importlib.util.find_spec("mujoco") is None:
        raise ConfigError(f"{where}: [plant] type = 'mujoco' needs the mujoco package "
                          f"(pip install 'rehabgp[mujoco]')")
    if plant.type == "myoleg" and any(
            importlib.util.find_spec(m) is None for m in ("mujoco", "myo_sim")):
        raise ConfigError(f"{where}: [plant] type = 'myoleg' needs the mujoco and myo-sim "
                          f"packages (pip install 'rehabgp[myoleg]')")
    return params, true_params


def _check_initial_state(cfg: ExperimentConfig) -> None:
    """``[simulation] q0, qd0`` inside the joint limits."""
    sim, limits = cfg.simulation, JointLimits()
    for key in ("q0", "qd0"):
        built(cfg.source, "simulation", as_array, {key: key}, name=key,
              value=getattr(sim, key), shape=(2,))
    for i in range(2):
        if not (limits.q_min[i] <= sim.q0[i] <= limits.q_max[i]) or \
                abs(sim.qd0[i]) > limits.qd_max[i]:
            raise ConfigError(f"{cfg.source}: [simulation] q0 = {list(sim.q0)}, qd0 = "
                              f"{list(sim.qd0)} is outside the joint limits "
                              f"{limits.to_dict()}")


def _reference(cfg: ExperimentConfig, emg):
    """The controller's reference: EMG-derived, ``[controller.reference]`` or eq. 37; the
    controller's gains checked with it."""
    if emg is not None:
        reference = emg.reference
    elif cfg.controller.reference is None:
        reference = paper_reference()
    else:
        reference = built(cfg.source, "controller.reference", MultiSine,
                          **cfg.controller.reference)
    c = cfg.controller
    built(cfg.source, "controller", FeedbackLinearization, {"k1": "k1", "k2": "k2"}, k1=c.k1,
          k2=c.k2, reference=reference)
    return reference


def _check_runs(cfg: ExperimentConfig, estimator, max_steps, max_log_bytes) -> int | None:
    """The discretisation and size of each run, the estimator's step; returns the
    identification run's control ticks (None without that task)."""
    where, sim, ident, ctl = cfg.source, cfg.simulation, cfg.identification, cfg.control
    runs, ident_ticks = [], None
    for task, T, every, count in (
            ("identification", ident.T, ident.log_every, ident.passes),
            ("control", ctl.T, 1, len(ctl.compensations) * max(1, len(ctl.exercises or ())))):
        if not cfg.has(task):
            continue
        try:
            steps, n_ticks = ticks(T, sim.dt, sim.control_dt, _names(task))
        except (ValueError, TypeError) as exc:
            raise ConfigError(f"{where}: {exc}") from None
        runs += [(f"[{task}] T = {T!r} at [simulation] dt = {sim.dt!r}", steps, n_ticks,
                  every)] * count
        if task == "identification":
            ident_ticks = n_ticks
    limits = cfg.limits
    try:
        check_budget(runs, {"max_steps": "[limits] max_steps or --max-steps",
                            "max_log_bytes": "[limits] max_log_bytes or --max-log-bytes"},
                     limits.max_steps if max_steps is None else max_steps,
                     limits.max_log_bytes if max_log_bytes is None else max_log_bytes)
        estimator.check_discretisation(cfg.control_dt,
                                       qd_max=float(np.min(JointLimits().qd_max)),
                                       names=_names("simulation"))
    except ValueError as exc:
        raise ConfigError(f"{where}: {exc}") from None
    return ident_ticks


def _check_sampler(cfg: ExperimentConfig, estimator, ident_ticks: int) -> None:
    """The sampler of ``[identification]``: its target suits the estimator, its windows are
    whole control ticks and enough of them remain for the split."""
    where, ident = cfg.source, cfg.identification
    sampler = built(where, "identification", IntegrateAndDump,
                    {"rate": "sample_rate", "target": "target"}, rate=ident.sample_rate,
                    target=ident.target)
    if sampler.target == "corrected" and not isinstance(estimator, FiniteTimeEstimator):
        raise ConfigError(f"{where}: [identification] target = 'corrected' needs "
                          f"[estimator] type = 'fte' (it uses the FTE's psi), got "
                          f"{cfg.estimator.type!r}")
    window = built(where, "identification", sampler.window_ticks,
                   {"sampler rate": "sample_rate"}, control_dt=cfg.control_dt)
    _check_sample_count(cfg, estimator, ident_ticks // window)


def _check_control(cfg: ExperimentConfig) -> None:
    """``[control]``: its metrics start inside the run, gp_online's segments fit, and each
    compensation's ``[control.<name>]`` arguments are its constructor's."""
    ctl = cfg.control
    if not ctl.metric_start < ctl.T:
        raise ConfigError(f"{cfg.source}: [control] metric_start must be < [control] T = "
                          f"{ctl.T!r}, got {ctl.metric_start!r}")
    if "gp_online" in ctl.compensations:
        ctl.online.check_segments(cfg.source, ctl.T, cfg.identification.sample_rate,
                                  cfg.control_dt)
    for name in ctl.compensations:  # the arguments of [control.<name>], by its constructor
        if name in OPTION_COMPENSATIONS:
            built(cfg.source, f"control.{name}", OPTION_COMPENSATIONS[name],
                  **ctl.options(name))


def _supervisor(cfg: ExperimentConfig):
    """The supervisor of ``[safety] type`` (None unless enabled): SafetySupervisor from
    ``[safety]``'s own keys, another from its ``[safety.<type>]`` table; q0 inside its range
    of motion (a supervisor with ``q_min`` and ``q_max``)."""
    safety = cfg.safety
    if not safety.enabled:
        return None
    section = "safety" if safety.type == SAFETY_TYPE else f"safety.{safety.type}"
    supervisor = built(cfg.source, section, SUPERVISOR_TYPES[safety.type],
                       **safety.supervisor_kwargs())
    if not (hasattr(supervisor, "q_min") and hasattr(supervisor, "q_max")):
        return supervisor
    q0 = cfg.simulation.q0
    for i in range(2):
        if not supervisor.q_min[i] <= q0[i] <= supervisor.q_max[i]:
            raise ConfigError(f"{cfg.source}: [simulation] q0 = {list(q0)} is outside the "
                              f"range of motion [{section}] q_min = "
                              f"{supervisor.q_min.tolist()}, q_max = "
                              f"{supervisor.q_max.tolist()}")
    return supervisor


def _exercise(cfg: ExperimentConfig, name: str, table: dict):
    """One [[control.exercises]] entry: a multi-sine, or a recorded motion (``file``, relative
    to the configuration's folder) covering [control] T."""
    section = f"control.exercises.{name}"
    if "file" not in table:
        return built(cfg.source, section, MultiSine, **table)
    table = {**table, "file": Path(cfg.base_dir) / str(table["file"])}
    return built(cfg.source, section, read_motion, duration=cfg.control.T, **table)


def _excitation(cfg: ExperimentConfig, reference: MultiSine, seed: int) -> MultiSine:
    """The identification reference: [identification.reference], the designed multi-sine of
    [identification.envelope] (seeded by [experiment] seed unless it gives its own), or the
    controller's reference."""
    ident = cfg.identification
    if ident.excitation == "designed":
        env = {"seed": seed, **ident.envelope}
        return built(cfg.source, "identification.envelope", design_excitation, **env)
    if ident.reference is not None:
        return built(cfg.source, "identification.reference", MultiSine, **ident.reference)
    return reference


def _estimator(cfg: ExperimentConfig):
    """The estimator of ``[estimator] type``: the FTE from ``[estimator]``'s own keys, another
    from its ``[estimator.<type>]`` table; the Kalman filter's ``sigma_qd = "sensor"`` is the
    rate sensor's standard deviation (noise and quantisation, per joint), or the filter's
    default where that is zero."""
    est = cfg.estimator
    if est.type == "fte":
        return built(cfg.source, "estimator", FiniteTimeEstimator, kd=est.kd, nu=est.nu,
                     eps=est.eps, power=est.power, variant=est.variant,
                     boundary_layer=est.boundary_layer, xi0=_list_or_number(est.xi0))
    table = est.gains()
    if est.type == "kalman" and table["sigma_qd"] == "sensor":
        table["sigma_qd"] = sensor_rate_sigma(cfg.sensor.noise_qd, cfg.sensor.resolution_qd)
    return built(cfg.source, f"estimator.{est.type}", ESTIMATOR_TYPES[est.type], **table)


def sensor_rate_sigma(noise_qd, resolution_qd) -> list[float]:
    """Standard deviation of the rate measurement per joint, ``(noise^2 + step^2 / 12)^(1/2)``
    (rad/s), with the Kalman filter's default ``sigma_qd`` where it is zero."""
    noise = np.broadcast_to(np.asarray(noise_qd, float), (2,))
    step = np.broadcast_to(np.asarray(resolution_qd, float), (2,))
    sigma = np.sqrt(noise**2 + step**2 / 12.0)
    default = float(argument_default(KalmanFilter, "sigma_qd"))
    return [float(s) if s > 0 else default for s in sigma]


def _check_sample_count(cfg: ExperimentConfig, estimator, n_windows: int) -> None:
    """Enough windows must remain after the estimator's convergence bound for the split."""
    ident = cfg.identification
    bound = estimator.planned_bound(cfg.control_dt, qd0=cfg.simulation.qd0)
    # one window of margin: the bound of the run uses the first *measured* rate
    n = n_windows - math.ceil(bound * ident.sample_rate) - 1
    n_test = max(1, round(ident.test_fraction * n))
    if n - n_test < 2:
        raise ConfigError(
            f"{cfg.source}: [identification] T = {ident.T!r} at sample_rate = "
            f"{ident.sample_rate!r} Hz leaves about {max(n, 0)} sample(s) after the "
            f"estimator's convergence bound ({bound:.3g} s), too few to train on after "
            f"test_fraction = {ident.test_fraction!r}; lengthen T or raise sample_rate")
