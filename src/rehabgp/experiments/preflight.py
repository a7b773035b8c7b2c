"""The validation phase of an experiment: everything is built and checked before anything runs.

:func:`check_experiment` builds the robot, plant, dynamics, estimator, sensor, reference,
controller, sampler and GP of a schema-valid configuration, and checks what only the
combination decides: the discretisation (``control_dt`` a whole multiple of ``dt``, the
sampler's windows a whole number of control ticks, the estimator's explicit-Euler limit), the
size of the runs against the step and memory caps, and that enough samples remain for the
split. A constructor's error is reported with the file and the ``[section] key`` it came from.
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
from rehabgp._validation import as_array, check_int, keyed_message
from rehabgp.control import ConfidentGPCompensation, FeedbackLinearization, OnlineGPCompensation
from rehabgp.core.components import is_kernel
from rehabgp.core.preflight import check_budget, ticks
from rehabgp.dynamics import make_scenario, resolve_reference
from rehabgp.estimators import ESTIMATOR_TYPES, FiniteTimeEstimator, IntegrateAndDump, KalmanFilter
from rehabgp.experiments.config import _PARAM_KEYS, ConfigError
from rehabgp.experiments.setup import Setup
from rehabgp.gp import make_gp
from rehabgp.recordings.motion import read_motion
from rehabgp.robot import RobotParams
from rehabgp.safety import SafetySupervisor
from rehabgp.signals import MultiSine, design_excitation, paper_reference
from rehabgp.sim import JointLimits, Sensor

__all__ = ["check_experiment", "guard_user_function"]

def _build(where: str, section: str, factory, args: dict[str, str] | None = None, **kwargs):
    """``factory(**kwargs)``; a ValueError or TypeError becomes a ConfigError naming the key."""
    args = {k: k for k in kwargs} if args is None else args
    try:
        return factory(**kwargs)
    except UserCodeError:
        raise
    except (ValueError, TypeError) as exc:
        raise ConfigError(f"{where}: {keyed_message(str(exc), args, f'[{section}] ')}") from None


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


def _params(where: str, section: str, base: RobotParams | None) -> RobotParams:
    base = RobotParams.default() if base is None else base
    if not section.get("params"):
        return base
    return _build(where, "params", RobotParams.from_dict,
                  {"data": "params", **{k: k for k in _PARAM_KEYS}},
                  data={**base.to_dict(), **section["params"]})


def emg_setup(where: str, cfg: dict, seed: int):
    """The EMG-derived reference of ``[reference] source = "emg"`` (an
    :class:`~rehabgp.emg.EMGReference`): recordings from ``[reference.emg] trial_csv`` and
    ``calibration_csv`` (relative to the configuration's folder), or a synthetic subject's
    trials (``T``, ``fs``, ``flexion``, ``period``, ``calibration_T``; seeded by the experiment
    seed), processed with the :class:`~rehabgp.emg.EMGPipeline` keys."""
    from rehabgp.emg import EMGPipeline, emg_reference, read_emg_csv, synthetic_trials
    from rehabgp.emg.transformer import CSV_KEYS, SYNTHETIC_KEYS, pipeline_keys

    opts = dict(cfg["reference"]["emg"])
    unknown = sorted(set(opts) - set(pipeline_keys()))
    if unknown:
        raise ConfigError(f"{where}: [reference.emg] unknown key(s) {unknown}; allowed: "
                          f"{', '.join(pipeline_keys())}")
    section = "reference.emg"
    pipe_opts = {k: v for k, v in opts.items() if k not in SYNTHETIC_KEYS + CSV_KEYS}
    pipeline = _build(where, section, EMGPipeline, **pipe_opts)
    if "trial_csv" in opts or "calibration_csv" in opts:
        base = Path(cfg.get("_base_dir", "."))
        recs = {}
        for key in ("trial_csv", "calibration_csv"):
            if key not in opts:
                raise ConfigError(f"{where}: [reference.emg] {key} is needed with the other "
                                  f"csv key")
            try:
                recs[key] = read_emg_csv(base / opts[key])
            except (ValueError, TypeError) as exc:
                raise ConfigError(f"{where}: [reference.emg] {key}: {exc}") from None
        return _build(where, section, emg_reference, {"mvc": "mvc"}, trial=recs["trial_csv"],
                      calibration=recs["calibration_csv"], mvc=opts.get("mvc"),
                      pipeline=pipeline)
    syn = {k: opts[k] for k in SYNTHETIC_KEYS if k in opts}
    trial, calib, intended, _ = _build(where, section, synthetic_trials, seed=seed, **syn)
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


def _dynamics(where: str, cfg: dict, true_params: RobotParams, allow_outside: bool,
              allow_import: bool, emg=None):
    name, options = cfg["dynamics"]["name"], cfg["dynamics"]["options"]
    if name == "patient":
        options = _patient_options(where, options, emg)
    q0 = np.asarray(cfg["simulation"]["q0"], float)
    qd0 = np.asarray(cfg["simulation"]["qd0"], float)
    if ":" not in name:
        return _build(where, "dynamics", make_scenario,
                      {"spec": "name", "bad options": "options"}, spec=name,
                      params=true_params, **options)
    if options:
        raise ConfigError(f"{where}: [dynamics] options are not accepted for code "
                          f"(name = {name!r}); give the function its own defaults")
    try:
        fn = resolve_reference(name, cfg.get("_base_dir"), allow_outside=allow_outside,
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
            h(0.0, q0, qd0)  # fails now, naming the function, rather than after a long run
    except UserCodeError:
        raise
    except (Exception, SystemExit) as exc:
        what = (exit_description(exc) if isinstance(exc, SystemExit)
                else f"raised {type(exc).__name__}: {exc}")
        raise UserCodeError(f"error in your function {name} at t = 0 s: {what}",
                            function=name, time=0.0) from exc
    return h


def _plant(where: str, cfg: dict, true_params: RobotParams, emg):
    """The plant of ``[plant] type``: its name, or the :class:`~rehabgp.sim.myoleg.MyoLegPlant`
    built once from ``[plant.myoleg]`` (the robot's links are the true parameters) and shared
    by the experiment's runs; ``muscles = "emg"`` takes the EMG front end's activations."""
    kind = cfg["plant"]["type"]
    if kind != "myoleg":
        return kind
    from rehabgp.sim.myoleg import MyoLegPlant

    opts = dict(cfg["plant"]["myoleg"])
    if opts.get("muscles") == "emg":
        if emg is None:
            raise ConfigError(f"{where}: [plant.myoleg] muscles = 'emg' needs [reference] "
                              f"source = 'emg' (the EMG front end's activations)")
        every = max(1, round(emg.fs / 1000.0))
        opts["activations"] = (emg.t[::every], emg.activation[::every, 0],
                               emg.activation[::every, 1])
    return _build(where, "plant.myoleg", MyoLegPlant, {k: k for k in opts}, params=true_params,
                  **opts)


def _names(section_T: str) -> dict:
    return {"T": f"[{section_T}] T", "dt": "[simulation] dt",
            "control_dt": "[simulation] control_dt", "kd": "[estimator] kd",
            "nu": "[estimator] nu"}


def check_experiment(cfg: dict, *, allow_outside: bool = False, allow_import: bool = False,
                     max_steps: float | None = None, max_log_bytes: float | None = None):
    """Build and check every object of a schema-valid configuration; nothing is run or written.

    Parameters
    ----------
    cfg : dict
        From :func:`rehabgp.experiments.load_config` / ``validate_config``.
    allow_outside, allow_import : bool
        Passed to :func:`rehabgp.dynamics.resolve_reference` for ``[dynamics] name`` code.
    max_steps, max_log_bytes : float, optional
        Caps overriding ``[limits]``.

    Returns
    -------
    Setup
        The objects the pipeline needs (:class:`rehabgp.experiments.setup.Setup`).

    Raises
    ------
    ConfigError
        Naming the file and the ``[section] key``, the expected value and the value found.
    UserCodeError
        If user code named by the configuration fails when loaded or first called.
    """
    where = cfg.get("_source", "<config>")
    sim, ident, ctl = cfg["simulation"], cfg["identification"], cfg["control"]
    seed = _build(where, "experiment", check_int, {"seed": "seed"}, name="seed",
                  value=cfg["experiment"]["seed"], low=0)
    params = _params(where, cfg["robot"], None)
    true_params = _params(where, cfg["plant"], params)
    if cfg["plant"]["mass_scale"] != 1.0:
        true_params = _build(where, "plant", true_params.scaled, {"factor": "mass_scale"},
                             factor=cfg["plant"]["mass_scale"])
    if cfg["plant"]["type"] == "mujoco" and importlib.util.find_spec("mujoco") is None:
        raise ConfigError(f"{where}: [plant] type = 'mujoco' needs the mujoco package "
                          f"(pip install 'rehabgp[mujoco]')")
    if cfg["plant"]["type"] == "myoleg" and any(
            importlib.util.find_spec(m) is None for m in ("mujoco", "myo_sim")):
        raise ConfigError(f"{where}: [plant] type = 'myoleg' needs the mujoco and myo-sim "
                          f"packages (pip install 'rehabgp[myoleg]')")

    limits = JointLimits()
    for key in ("q0", "qd0"):
        _build(where, "simulation", as_array, {key: key}, name=key, value=sim[key], shape=(2,))
    for i in range(2):
        if not (limits.q_min[i] <= sim["q0"][i] <= limits.q_max[i]) or \
                abs(sim["qd0"][i]) > limits.qd_max[i]:
            raise ConfigError(f"{where}: [simulation] q0 = {sim['q0']}, qd0 = {sim['qd0']} is "
                              f"outside the joint limits {limits.to_dict()}")
    tl = sim["torque_limit"]
    if tl is not None and np.any(np.asarray(tl, float) <= 0):
        raise ConfigError(f"{where}: [simulation] torque_limit must be > 0, got {tl!r}")

    estimator = _estimator(where, cfg)
    sensor = _build(where, "sensor", Sensor, **cfg["sensor"])
    ref_cfg = cfg["controller"]["reference"]
    emg = emg_setup(where, cfg, seed) if cfg["reference"]["source"] == "emg" else None
    if emg is not None:
        reference = emg.reference
    else:
        reference = paper_reference() if ref_cfg is None else _build(
            where, "controller.reference", MultiSine, **ref_cfg)
    c = cfg["controller"]
    _build(where, "controller", FeedbackLinearization, {"k1": "k1", "k2": "k2"}, k1=c["k1"],
           k2=c["k2"], reference=reference)
    excitation = _excitation(where, cfg, reference, seed)
    exercises = {"reference": reference} if ctl["exercises"] is None else {
        ex["name"]: _exercise(where, cfg, ex) for ex in ctl["exercises"]}
    if ctl["confidence"] is not None:
        warnings.warn(f"{where}: [control] confidence is deprecated and ignored: the guarded "
                      f"law of gp_confident and gp_online takes guard_beta and "
                      f"guard_slope_margin (docs/generalization.md)", DeprecationWarning,
                      stacklevel=2)
    _build(where, "control", ConfidentGPCompensation.check_guard,
           {"guard_beta": "beta", "guard_slope_margin": "slope_margin"},
           beta=ctl["guard_beta"], slope_margin=ctl["guard_slope_margin"])
    online = {k: ctl[f"online_{k}"] for k in OnlineGPCompensation.OPTIONS}
    _build(where, "control", OnlineGPCompensation.check_options,
           {k: f"online_{k}" for k in online}, **online)
    g = cfg["gp"]
    gp = _build(where, "gp", make_gp, method=g["method"], n_inducing=g["n_inducing"],
                trend=g["trend"], nugget=g["nugget"], n_restarts=g["n_restarts"],
                normalize=g["normalize"],
                omega_bounds=None if g["omega_bounds"] is None else tuple(g["omega_bounds"]),
                random_state=seed)
    check_hyper = getattr(gp, "_check_hyper", None)  # UniversalKriging checks at fit time
    if check_hyper is not None:
        _build(where, "gp", check_hyper, {k: k for k in g})

    # discretisation and size of each run
    _build(where, "identification", check_int, {"log_every": "log_every"}, name="log_every",
           value=ident["log_every"], low=1)
    tasks = cfg["experiment"]["tasks"]
    runs, control_dt = [], sim["control_dt"]
    step_names = {"max_steps": "[limits] max_steps or --max-steps",
                  "max_log_bytes": "[limits] max_log_bytes or --max-log-bytes"}
    for task, section, T, every, count in (
            ("identification", "identification", ident["T"], ident["log_every"],
             ident["passes"]),
            ("control", "control", ctl["T"], 1,
             len(ctl["compensations"]) * max(1, len(ctl["exercises"] or ())))):
        if task not in tasks:
            continue
        names = _names(section)
        try:
            steps, n_ticks = ticks(T, sim["dt"], control_dt, names)
        except (ValueError, TypeError) as exc:
            raise ConfigError(f"{where}: {exc}") from None
        what = f"[{section}] T = {T!r} at [simulation] dt = {sim['dt']!r}"
        runs += [(what, steps, n_ticks, every)] * count
        if task == "identification":
            ident_ticks = n_ticks
    control_dt = sim["dt"] if control_dt is None else control_dt
    try:
        check_budget(runs, step_names,
                     cfg["limits"]["max_steps"] if max_steps is None else max_steps,
                     cfg["limits"]["max_log_bytes"] if max_log_bytes is None else max_log_bytes)
        estimator.check_discretisation(control_dt, qd_max=float(np.min(limits.qd_max)),
                                       names=_names("simulation"))
    except ValueError as exc:
        raise ConfigError(f"{where}: {exc}") from None

    if "identification" in tasks:
        sampler = _build(where, "identification", IntegrateAndDump, {"rate": "sample_rate"},
                         rate=ident["sample_rate"], target=ident["target"])
        if sampler.target == "corrected" and not isinstance(estimator, FiniteTimeEstimator):
            raise ConfigError(f"{where}: [identification] target = 'corrected' needs "
                              f"[estimator] type = 'fte' (it uses the FTE's psi), got "
                              f"{cfg['estimator']['type']!r}")
        window = _build(where, "identification", sampler.window_ticks,
                        {"sampler rate": "sample_rate"}, control_dt=control_dt)
        _check_sample_count(where, cfg, estimator, ident_ticks // window, control_dt)
    if "control" in tasks and not ctl["metric_start"] < ctl["T"]:
        raise ConfigError(f"{where}: [control] metric_start must be < [control] T = "
                          f"{ctl['T']!r}, got {ctl['metric_start']!r}")
    if "control" in tasks and "gp_online" in ctl["compensations"]:
        _check_segments(where, ctl, ident["sample_rate"], control_dt)

    dynamics = _dynamics(where, cfg, true_params, allow_outside, allow_import, emg)
    plant = _plant(where, cfg, true_params, emg)
    safety = cfg["safety"]
    supervisor = None
    if safety["enabled"]:
        supervisor = _build(where, "safety", SafetySupervisor,
                            **{k: v for k, v in safety.items() if k != "enabled"})
        for i in range(2):
            if not supervisor.q_min[i] <= sim["q0"][i] <= supervisor.q_max[i]:
                raise ConfigError(f"{where}: [simulation] q0 = {sim['q0']} is outside the "
                                  f"range of motion [safety] q_min = "
                                  f"{supervisor.q_min.tolist()}, q_max = "
                                  f"{supervisor.q_max.tolist()}")
    sim_kwargs = dict(dt=sim["dt"], control_dt=control_dt, method=sim["method"],
                      q0=sim["q0"], qd0=sim["qd0"], torque_limit=sim["torque_limit"],
                      supervisor=supervisor,
                      params=params, true_params=true_params, plant=plant,
                      dynamics=dynamics, sensor=sensor, seed=seed)
    return Setup(params, true_params, plant, dynamics, estimator, sensor,
                 reference, gp, sim_kwargs, excitation=excitation, exercises=exercises,
                 emg=emg)


def _exercise(where: str, cfg: dict, ex: dict):
    """One [[control.exercises]] entry: a multi-sine, or a recorded motion (``file``, relative
    to the configuration's folder) covering [control] T."""
    section = f"control.exercises.{ex['name']}"
    table = {k: v for k, v in ex.items() if k != "name"}
    if "file" not in table:
        return _build(where, section, MultiSine, **table)
    table["file"] = Path(cfg.get("_base_dir", ".")) / str(table["file"])
    return _build(where, section, read_motion, duration=cfg["control"]["T"], **table)


def _excitation(where: str, cfg: dict, reference: MultiSine, seed: int) -> MultiSine:
    """The identification reference: [identification.reference], the designed multi-sine of
    [identification.envelope] (seeded by [experiment] seed unless it gives its own), or the
    controller's reference."""
    ident = cfg["identification"]
    if ident["excitation"] == "designed":
        env = {"seed": seed, **ident["envelope"]}
        return _build(where, "identification.envelope", design_excitation, **env)
    if ident["reference"] is not None:
        return _build(where, "identification.reference", MultiSine, **ident["reference"])
    return reference


def _check_segments(where: str, ctl: dict, sample_rate: float, control_dt: float) -> None:
    """gp_online: a whole number of segments per run and of sampler windows per segment."""
    seg = ctl["online_segment"]
    for what, n in (("[control] T", ctl["T"] / seg),
                    ("the sampler window 1 / [identification] sample_rate",
                     seg * sample_rate)):
        if round(n) < 1 or abs(n - round(n)) > 1e-9 * n:
            raise ConfigError(f"{where}: [control] online_segment = {seg!r} s must divide "
                              f"{what} into a whole number (>= 1), got {n:g}")
    if abs(seg / control_dt - round(seg / control_dt)) > 1e-9 * seg / control_dt:
        raise ConfigError(f"{where}: [control] online_segment = {seg!r} s must be a whole "
                          f"number of control periods ({control_dt!r} s)")


def _estimator(where: str, cfg: dict):
    """The estimator of ``[estimator] type``: the FTE from ``[estimator]``'s own keys, another
    from its ``[estimator.<type>]`` table; the Kalman filter's ``sigma_qd = "sensor"`` is the
    rate sensor's standard deviation (noise and quantisation, per joint), or the filter's
    default where that is zero."""
    est = cfg["estimator"]
    kind = est["type"]
    if kind == "fte":
        return _build(where, "estimator", FiniteTimeEstimator, kd=est["kd"], nu=est["nu"],
                      eps=est["eps"], power=tuple(est["power"]), variant=est["variant"],
                      boundary_layer=est["boundary_layer"], xi0=est["xi0"])
    table = dict(est[kind])
    if kind == "kalman" and table["sigma_qd"] == "sensor":
        table["sigma_qd"] = sensor_rate_sigma(cfg["sensor"])
    return _build(where, f"estimator.{kind}", ESTIMATOR_TYPES[kind], **table)


def sensor_rate_sigma(sensor: dict) -> list[float]:
    """Standard deviation of the rate measurement per joint, ``(noise^2 + step^2 / 12)^(1/2)``
    (rad/s), with the Kalman filter's default ``sigma_qd`` where it is zero."""
    noise = np.broadcast_to(np.asarray(sensor["noise_qd"], float), (2,))
    step = np.broadcast_to(np.asarray(sensor["resolution_qd"], float), (2,))
    sigma = np.sqrt(noise**2 + step**2 / 12.0)
    default = float(argument_default(KalmanFilter, "sigma_qd"))
    return [float(s) if s > 0 else default for s in sigma]


def _check_sample_count(where: str, cfg: dict, estimator, n_windows: int,
                        control_dt: float) -> None:
    """Enough windows must remain after the estimator's convergence bound for the split."""
    ident = cfg["identification"]
    bound = estimator.planned_bound(control_dt, qd0=cfg["simulation"]["qd0"])
    # one window of margin: the bound of the run uses the first *measured* rate
    n = n_windows - math.ceil(bound * ident["sample_rate"]) - 1
    n_test = max(1, round(ident["test_fraction"] * n))
    if n - n_test < 2:
        raise ConfigError(
            f"{where}: [identification] T = {ident['T']!r} at sample_rate = "
            f"{ident['sample_rate']!r} Hz leaves about {max(n, 0)} sample(s) after the "
            f"estimator's convergence bound ({bound:.3g} s), too few to train on after "
            f"test_fraction = {ident['test_fraction']!r}; lengthen T or raise sample_rate")
