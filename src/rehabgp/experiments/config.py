"""Experiment configuration: a TOML file validated against one schema.

Every key has a type and a default; unknown sections or keys, wrong types and values outside
the allowed set raise :class:`ConfigError` naming the file, the key, what is allowed and what
was found. The schema is documented in the README ("Configuration").
"""

from __future__ import annotations

import copy
import inspect
import math
import tomllib
from pathlib import Path

from rehabgp._defaults import argument_default
from rehabgp._deprecation import warn_deprecated
from rehabgp._io import require_file
from rehabgp.control import (
    COMPENSATIONS,
    GP_COMPENSATIONS,
    ConfidentGPCompensation,
    FeedbackLinearization,
    OnlineGPCompensation,
)
from rehabgp.core.preflight import MAX_LOG_BYTES, MAX_STEPS
from rehabgp.estimators import ESTIMATOR_TYPES
from rehabgp.estimators.eso import MEASUREMENTS
from rehabgp.estimators.fte import VARIANTS, FiniteTimeEstimator
from rehabgp.estimators.sampling import FEATURES, TARGETS, IntegrateAndDump
from rehabgp.gp import ConformalScale, UniversalKriging, make_gp
from rehabgp.gp.sparse import GP_METHODS
from rehabgp.gp.trend import TREND_CODES
from rehabgp.recordings.motion import read_motion
from rehabgp.robot import RobotParams
from rehabgp.safety import STOP_MODES, SafetySupervisor
from rehabgp.signals import MultiSine, design_excitation
from rehabgp.sim import Sensor, simulate
from rehabgp.sim.myoleg import MyoLegPlant
from rehabgp.sim.plants import METHODS

__all__ = ["CONSTRUCTOR_ARGS", "DEFAULTS", "ESTIMATOR_TABLES", "EXPERIMENT_OVERRIDES",
           "ConfigError", "load_config", "read_toml", "validate_config"]


class ConfigError(ValueError):
    """An invalid experiment configuration."""


#: marks a default that is the default of a constructor argument (see CONSTRUCTOR_ARGS)
_FROM_CONSTRUCTOR = object()

#: (section, key) -> (constructor, argument): the default is that argument's default, so that
#: the configuration, the API and the CLI cannot disagree
CONSTRUCTOR_ARGS: dict[tuple[str, str], tuple] = {
    ("experiment", "seed"): (simulate, "seed"),
    ("dynamics", "name"): (simulate, "dynamics"),
    **{("simulation", k): (simulate, k)
       for k in ("dt", "control_dt", "method", "q0", "qd0", "torque_limit")},
    **{("sensor", k): (Sensor, k)
       for k in ("noise_q", "noise_qd", "resolution_q", "resolution_qd")},
    **{("estimator", k): (FiniteTimeEstimator, k)
       for k in ("kd", "nu", "eps", "power", "variant", "boundary_layer", "xi0")},
    ("identification", "sample_rate"): (IntegrateAndDump, "rate"),
    ("identification", "target"): (IntegrateAndDump, "target"),
    ("identification", "features"): (IntegrateAndDump.samples, "features"),
    ("identification", "log_every"): (simulate, "log_every"),
    **{("gp", k): (UniversalKriging, k)
       for k in ("trend", "nugget", "n_restarts", "normalize", "omega_bounds")},
    **{("gp", k): (make_gp, k) for k in ("method", "n_inducing")},
    **{("controller", k): (FeedbackLinearization, k) for k in ("k1", "k2", "reference")},
    **{("safety", k): (SafetySupervisor, k)
       for k in inspect.signature(SafetySupervisor).parameters},
    ("control", "confidence"): (ConfidentGPCompensation, "confidence"),
    ("control", "guard_beta"): (ConfidentGPCompensation, "beta"),
    ("control", "guard_slope_margin"): (ConfidentGPCompensation, "slope_margin"),
    ("control", "calibration_rate"): (ConformalScale, "rate"),
    **{("control", f"online_{k}"): (OnlineGPCompensation, k)
       for k in OnlineGPCompensation.OPTIONS},
}

#: the one place where an experiment deliberately departs from a constructor default
EXPERIMENT_OVERRIDES: dict[tuple[str, str], object] = {
    # an experiment identifies something: the paper's eq. 35 rather than simulate's h = 0
    ("dynamics", "name"): "eq35",
    # 0.1 s integrate-and-dump windows: the averaged estimator error falls with the window
    # length, and the paper's 40 s runs still give ~400 samples (IntegrateAndDump's 50 Hz
    # suits short runs of the API)
    ("identification", "sample_rate"): 10.0,
    # the identification run logs every 10th tick: 40 s at 10 kHz logged every tick is 64 MB,
    # and the samples are accumulated in the loop at the full rate anyway
    ("identification", "log_every"): 10,
    # the unknown dynamics of a robot (friction, a model error, a cuff force) are functions of
    # the state: a GP on (q, qd) generalises to new exercises, one on t only replays the run
    # it saw (the paper's examples, whose h depends on t, spell out ["t", "q1", "q2"])
    ("identification", "features"): ["q1", "q2", "qd1", "qd2"],
}

#: ``[estimator.<type>]`` sub-tables: the gains of each comparison estimator (``[estimator]
#: type``), whose defaults are the constructor's (``p0_h`` of the Kalman filter is API-only)
ESTIMATOR_TABLES: dict[str, tuple[str, ...]] = {
    kind: tuple(k for k in inspect.signature(cls).parameters if k != "p0_h")
    for kind, cls in ESTIMATOR_TYPES.items() if kind != "fte"}

#: sub-table keys whose experiment default departs from the constructor's: the Kalman filter's
#: measurement noise is the configured sensor's (see the README)
TABLE_OVERRIDES: dict[tuple[str, str], object] = {("estimator.kalman", "sigma_qd"): "sensor"}


def _estimator_table(kind: str) -> dict:
    return {k: TABLE_OVERRIDES.get((f"estimator.{kind}", k),
                                   argument_default(ESTIMATOR_TYPES[kind], k))
            for k in ESTIMATOR_TABLES[kind]}


_C = _FROM_CONSTRUCTOR
# section -> key -> default, in the documented order; None marks "optional, no default"
_SCHEMA: dict[str, dict] = {
    "experiment": {"name": "experiment", "description": "", "seed": _C,
                   "tasks": ["identification"]},
    "robot": {"preset": "default", "params": None},
    "plant": {"type": "analytic", "mass_scale": 1.0, "params": None, "myoleg": {}},
    "dynamics": {"name": _C, "options": {}},
    "simulation": {k: _C for k in ("dt", "control_dt", "method", "q0", "qd0", "torque_limit")},
    "sensor": {k: _C for k in ("noise_q", "noise_qd", "resolution_q", "resolution_qd")},
    "estimator": {"type": "fte",
                  **{k: _C for k in ("kd", "nu", "eps", "power", "variant", "boundary_layer",
                                     "xi0")},
                  **{kind: _estimator_table(kind) for kind in ESTIMATOR_TABLES}},
    "identification": {"T": 40.0, "excitation": "tracking", "reference": None,
                       "envelope": None, "passes": 1, "sample_rate": _C, "target": _C,
                       "features": _C,
                       "split": "random",
                       "test_fraction": 0.3, "log_every": _C},
    "gp": {k: _C for k in ("trend", "nugget", "n_restarts", "normalize", "omega_bounds",
                           "method", "n_inducing")},
    "controller": {"k1": _C, "k2": _C, "reference": _C},
    "control": {"T": 10.0, "compensations": list(COMPENSATIONS), "metric_start": 2.0,
                "exercises": None, "confidence": _C, "guard_beta": _C,
                "guard_slope_margin": _C, "calibration_rate": _C,
                **{f"online_{k}": _C for k in OnlineGPCompensation.OPTIONS}},
    "limits": {"max_steps": MAX_STEPS, "max_log_bytes": MAX_LOG_BYTES},
    # the controller's reference: [controller.reference] / eq. 37, or derived from EMG
    "reference": {"source": "multisine", "emg": {}},
    # the safety supervisor (rehabgp.safety), off by default: [simulation] torque_limit then
    "safety": {"enabled": False,
               **{k: _C for k in inspect.signature(SafetySupervisor).parameters}},
}


def _defaults() -> dict[str, dict]:
    out: dict[str, dict] = {}
    for section, keys in _SCHEMA.items():
        out[section] = {}
        for key, value in keys.items():
            if (section, key) in EXPERIMENT_OVERRIDES:
                value = EXPERIMENT_OVERRIDES[section, key]
            elif value is _FROM_CONSTRUCTOR:
                value = argument_default(*CONSTRUCTOR_ARGS[section, key])
            out[section][key] = value
    return out


#: section -> key -> default (None: optional, no default); derived, never restated
DEFAULTS: dict[str, dict] = _defaults()

#: allowed values, from the components' own constants
CHOICES = {
    ("experiment", "tasks"): ("identification", "control"),
    ("robot", "preset"): ("default",),
    ("plant", "type"): ("analytic", "mujoco", "myoleg"),  # what simulate(plant=...) accepts
    ("simulation", "method"): METHODS,
    ("estimator", "type"): tuple(ESTIMATOR_TYPES),
    ("estimator", "variant"): VARIANTS,
    ("estimator.eso", "measurement"): MEASUREMENTS,
    ("identification", "excitation"): ("tracking", "designed"),
    ("identification", "features"): tuple(FEATURES),
    ("identification", "target"): TARGETS,
    ("identification", "split"): ("random", "forecast"),
    ("gp", "trend"): tuple(TREND_CODES),
    ("gp", "method"): GP_METHODS,
    ("control", "compensations"): tuple(COMPENSATIONS),
    ("reference", "source"): ("multisine", "emg"),
    ("safety", "stop_mode"): STOP_MODES,
}

#: keys whose accepted values do not follow from the type of their default
KINDS = {
    ("simulation", "control_dt"): "positive",
    ("simulation", "torque_limit"): "number or pair",
    **{("sensor", k): "number or pair"
       for k in ("noise_q", "noise_qd", "resolution_q", "resolution_qd")},
    ("estimator", "boundary_layer"): "positive",
    ("estimator", "xi0"): "pair",
    ("estimator.kalman", "sigma_qd"): "positive or sensor",
    ("gp", "nugget"): "nugget",
    ("gp", "omega_bounds"): "pair",
    ("limits", "max_steps"): "positive",
    ("limits", "max_log_bytes"): "positive",
    ("robot", "params"): "table",
    ("plant", "params"): "table",
    ("plant", "myoleg"): "table",
    ("controller", "reference"): "table",
    ("reference", "emg"): "table",
    **{("safety", k): "number or pair"
       for k in ("q_min", "q_max", "qd_max", "tau_max", "tau_rate_max", "margin")},
    ("safety", "std_max"): "positive",
    ("identification", "reference"): "table",
    ("identification", "envelope"): "table",
    ("control", "exercises"): "list of tables",
    ("control", "confidence"): "pair",
    ("control", "online_segment"): "positive",
    ("control", "calibration_rate"): "positive",
}
#: keys of [controller.reference] and of [robot.params] / [plant.params], from the classes
_REFERENCE_KEYS = tuple(inspect.signature(MultiSine).parameters)
#: keys of a recorded-motion exercise: read_motion's arguments (its duration is [control] T)
_MOTION_KEYS = tuple(k for k in inspect.signature(read_motion).parameters if k != "duration")
#: keys of [identification.envelope]: the designer's arguments
_ENVELOPE_KEYS = tuple(inspect.signature(design_excitation).parameters)
_PARAM_KEYS = tuple(RobotParams.default().to_dict())
#: keys of [plant.myoleg]: the MyoLeg plant's options (its activations come from [reference]
#: source = "emg"); the module imports neither MuJoCo nor myo-sim until a plant is built
MYOLEG_KEYS = tuple(k for k in inspect.signature(MyoLegPlant).parameters
                    if k not in ("params", "activations"))


def _kind(value) -> str:
    return type(value).__name__


def _is_number(v) -> bool:
    return isinstance(v, int | float) and not isinstance(v, bool)


def _is_pair(v) -> bool:
    return isinstance(v, list) and len(v) == 2 and all(_is_number(x) for x in v)


# kind -> (test, what the message says is expected)
_KIND_RULES = {
    "positive": (lambda v: _is_number(v) and math.isfinite(v) and v > 0, "a finite number > 0"),
    "pair": (lambda v: _is_pair(v) and all(math.isfinite(x) for x in v), "a list of 2 numbers"),
    "number or pair": (lambda v: (_is_number(v) and math.isfinite(v)) or (
        _is_pair(v) and all(math.isfinite(x) for x in v)), "a number or a list of 2 numbers"),
    "nugget": (lambda v: v == "estimate" or (_is_number(v) and math.isfinite(v) and v >= 0),
               "'estimate' or a number >= 0"),
    "table": (lambda v: isinstance(v, dict), "a table"),
    "list of tables": (lambda v: isinstance(v, list) and bool(v) and all(
        isinstance(x, dict) for x in v), "a non-empty list of tables ([[control.exercises]])"),
    "positive or sensor": (lambda v: v == "sensor" or (
        _is_number(v) and math.isfinite(v) and v > 0), "'sensor' or a finite number > 0"),
}


def _check_value(where: str, section: str, key: str, value, default):
    """Check the type of one value against its kind or its default (numbers interchangeable)."""
    def fail(expected: str):
        raise ConfigError(f"{where}: [{section}] {key} must be {expected}, got "
                          f"{value!r} ({_kind(value)})")

    allowed = CHOICES.get((section, key))
    kind = KINDS.get((section, key))
    if kind is not None:
        test, expected = _KIND_RULES[kind]
        if not test(value):
            fail(expected)
    elif isinstance(default, bool):
        if not isinstance(value, bool):
            fail("true or false")
    elif isinstance(default, int | float):
        if not _is_number(value):
            fail("a number")
        if isinstance(default, int) and not isinstance(value, int):
            fail("an integer")
        if not math.isfinite(value):
            fail("a finite number")
    elif isinstance(default, str):
        if not isinstance(value, str):
            fail("a string")
        if allowed is not None and value not in allowed:
            fail("one of " + ", ".join(repr(a) for a in allowed))
    elif isinstance(default, list) and allowed is not None:
        if not isinstance(value, list) or not all(isinstance(v, str) for v in value) or \
                not value:
            fail("a non-empty list of strings from " + ", ".join(repr(a) for a in allowed))
        bad = [v for v in value if v not in allowed]
        if bad:
            fail("a list of " + ", ".join(repr(a) for a in allowed) + f" (unknown: {bad})")
    elif isinstance(default, list):
        if not isinstance(value, list) or len(value) != len(default) or not all(
                _is_number(v) and math.isfinite(v) for v in value):
            fail(f"a list of {len(default)} numbers")
    elif isinstance(default, dict):
        if not isinstance(value, dict):
            fail("a table")
    return value


def _check_table(where: str, name: str, table, allowed: tuple) -> None:
    """An optional sub-table whose keys must come from ``allowed``."""
    if table is None:
        return
    unknown = sorted(set(table) - set(allowed))
    if unknown:
        raise ConfigError(f"{where}: [{name}] unknown key(s) {unknown}; "
                          f"allowed: {', '.join(allowed)}")


def _check_estimator_tables(where: str, cfg: dict) -> None:
    """Merge each ``[estimator.<type>]`` the file gives over its defaults and check its keys."""
    for kind in ESTIMATOR_TABLES:
        section, default = f"estimator.{kind}", DEFAULTS["estimator"][kind]
        given = cfg["estimator"][kind]
        _check_table(where, section, given, tuple(default))
        for key, value in given.items():
            _check_value(where, section, key, value, default[key])
        cfg["estimator"][kind] = {**default, **given}


def _check_special(where: str, cfg: dict) -> None:
    """Rules across keys that the schema of single values cannot express."""
    _check_estimator_tables(where, cfg)
    frac = cfg["identification"]["test_fraction"]
    if not 0 < frac < 1:
        raise ConfigError(f"{where}: [identification] test_fraction must be in (0, 1), "
                          f"got {frac!r}")
    for section in ("robot", "plant"):
        _check_table(where, f"{section}.params", cfg[section]["params"], _PARAM_KEYS)
    _check_table(where, "plant.myoleg", cfg["plant"]["myoleg"], MYOLEG_KEYS)
    if cfg["plant"]["myoleg"] and cfg["plant"]["type"] != "myoleg":
        raise ConfigError(f"{where}: [plant.myoleg] is for [plant] type = 'myoleg', got "
                          f"{cfg['plant']['type']!r}")
    ident, ctl = cfg["identification"], cfg["control"]
    for name, ref in (("controller.reference", cfg["controller"]["reference"]),
                      ("identification.reference", ident["reference"])):
        _check_reference(where, name, ref)
    _check_table(where, "identification.envelope", ident["envelope"], _ENVELOPE_KEYS)
    if ident["excitation"] == "designed":
        env = ident["envelope"]
        if env is None or "q_max" not in env or "qd_max" not in env:
            raise ConfigError(f"{where}: [identification] excitation = 'designed' needs "
                              f"[identification.envelope] with q_max and qd_max")
        if ident["reference"] is not None:
            raise ConfigError(f"{where}: [identification.reference] is for excitation = "
                              f"'tracking'; with 'designed' the envelope defines the signal")
    elif ident["envelope"] is not None:
        raise ConfigError(f"{where}: [identification.envelope] needs [identification] "
                          f"excitation = 'designed', got {ident['excitation']!r}")
    if ident["passes"] < 1:
        raise ConfigError(f"{where}: [identification] passes must be >= 1, got "
                          f"{ident['passes']!r}")
    if ident["passes"] > 1 and "t" in ident["features"]:
        raise ConfigError(f"{where}: [identification] passes > 1 repeats the excitation from "
                          f"t = 0, which a GP on 't' cannot tell apart; drop 't' from features")
    names = []
    for i, ex in enumerate(ctl["exercises"] or ()):
        name = ex.get("name")
        if not isinstance(name, str) or not name.isidentifier() or name in names:
            raise ConfigError(f"{where}: [[control.exercises]] entry {i} needs a unique name "
                              f"made of letters, digits and _, got {name!r}")
        names.append(name)
        label = f"control.exercises.{name}"
        table = {k: v for k, v in ex.items() if k != "name"}
        if "file" in table:  # a recorded motion
            _check_table(where, label, table, _MOTION_KEYS)
            if "columns" not in table:
                raise ConfigError(f"{where}: [{label}] needs columns (the two angle columns)")
        else:
            _check_reference(where, label, table)
    if cfg["reference"]["source"] == "emg" and cfg["controller"]["reference"] is not None:
        raise ConfigError(f"{where}: [reference] source = 'emg' derives the reference from "
                          f"EMG; remove [controller.reference]")
    if cfg["reference"]["source"] == "emg" and cfg["control"]["exercises"]:
        raise ConfigError(f"{where}: [reference] source = 'emg' derives the one exercise from "
                          f"EMG; remove [[control.exercises]]")
    if cfg["safety"]["enabled"] and cfg["simulation"]["torque_limit"] is not None:
        raise ConfigError(f"{where}: [safety] enabled = true sets the torque limits "
                          f"([safety] tau_max); remove [simulation] torque_limit")
    gp_comps = [c for c in ctl["compensations"] if c in GP_COMPENSATIONS]
    if gp_comps and "identification" not in cfg["experiment"]["tasks"]:
        raise ConfigError(f"{where}: [control] compensations includes {gp_comps}, which "
                          f"need 'identification' in [experiment] tasks")
    if "gp_online" in ctl["compensations"] and cfg["gp"]["method"] != "exact":
        raise ConfigError(f"{where}: [control] compensations 'gp_online' updates the GP "
                          f"(UniversalKriging.update) and needs [gp] method = 'exact', got "
                          f"{cfg['gp']['method']!r}")


def _check_reference(where: str, name: str, ref) -> None:
    """A reference table (MultiSine's arguments): known keys, amplitude and omega present."""
    _check_table(where, name, ref, _REFERENCE_KEYS)
    if ref is not None and ("amplitude" not in ref or "omega" not in ref):
        raise ConfigError(f"{where}: [{name}] needs amplitude and omega")


#: keys renamed since 0.1, still read with a DeprecationWarning: (section, old key) -> the new
#: key, or (new key, index) for one entry of a pair
RENAMED_KEYS: dict[tuple[str, str], str | tuple[str, int]] = {
    ("estimator", "p0"): ("power", 0), ("estimator", "q0"): ("power", 1),
    ("gp", "theta_bounds"): "omega_bounds",
}


def _renamed(where: str, section: str, values: dict) -> dict:
    """``values`` with the old keys of :data:`RENAMED_KEYS` under their new names (warned)."""
    olds = [(old, t) for (sec, old), t in RENAMED_KEYS.items() if sec == section and old in values]
    if not olds:
        return values
    values, made = dict(values), set()
    for old, target in olds:
        new, index = (target, None) if isinstance(target, str) else target
        if new in values and new not in made:
            raise ConfigError(f"{where}: [{section}] gives both {old} (deprecated) and {new}; "
                              f"keep only {new}")
        value = values.pop(old)
        if index is not None:
            pair = list(values.get(new, DEFAULTS[section][new]))
            pair[index] = value
            value = pair
        values[new] = value
        made.add(new)
        warn_deprecated(f"{where}: [{section}] {old}", f"{new} = ...", "0.5.0", stacklevel=4)
    return values


def validate_config(data: dict, where: str = "<config>", base_dir: str | Path = ".") -> dict:
    """Merge ``data`` over the defaults and validate it.

    Parameters
    ----------
    data : dict
        Parsed TOML.
    where : str
        Name of the source (file path) used in error messages.
    base_dir : path
        Folder against which ``"file.py:function"`` dynamics references are resolved.

    Returns
    -------
    dict
        The complete configuration with every default filled in, plus ``"_base_dir"``.
    """
    if not isinstance(data, dict):
        raise ConfigError(f"{where}: the configuration must be a table")
    unknown = sorted(set(data) - set(DEFAULTS))
    if unknown:
        raise ConfigError(f"{where}: unknown section(s) {unknown}; allowed: "
                          f"{', '.join(DEFAULTS)}")
    cfg = copy.deepcopy(DEFAULTS)
    for section, values in data.items():
        if not isinstance(values, dict):
            raise ConfigError(f"{where}: [{section}] must be a table, got {values!r}")
        values = _renamed(where, section, values)
        bad = sorted(set(values) - set(DEFAULTS[section]))
        if bad:
            raise ConfigError(f"{where}: [{section}] unknown key(s) {bad}; allowed: "
                              f"{', '.join(DEFAULTS[section])}")
        for key, value in values.items():
            _check_value(where, section, key, value, DEFAULTS[section][key])
            cfg[section][key] = value
    _check_special(where, cfg)
    cfg["_source"] = str(where)
    cfg["_base_dir"] = str(base_dir)
    return cfg


def load_config(path: str | Path) -> dict:
    """Read and validate a TOML experiment configuration.

    Raises
    ------
    ConfigError
        If the file is missing, is not valid TOML, or fails validation.
    """
    path = Path(path)
    return validate_config(read_toml(path), where=str(path), base_dir=path.resolve().parent)


#: a configuration file larger than this is refused before it is read (16 MiB: the shipped
#: ones are a few kB; a larger one is a wrong file, not a configuration)
MAX_CONFIG_BYTES = 16 * 2**20


def read_toml(path: Path) -> dict:
    """The tables of the TOML file ``path``; :class:`ConfigError` naming the file if it is
    missing, not a regular file (a folder, a device, a FIFO), larger than
    :data:`MAX_CONFIG_BYTES` or not valid TOML. A UTF-8 byte-order mark (some Windows
    editors write one) is accepted."""
    path = Path(path)
    require_file(path, "configuration file", ConfigError, "; give the path of a .toml file",
                 MAX_CONFIG_BYTES)
    try:
        return tomllib.loads(path.read_bytes().decode("utf-8-sig"))
    except UnicodeDecodeError as exc:
        raise ConfigError(f"{path}: not UTF-8 text ({exc}); save it as UTF-8") from None
    except tomllib.TOMLDecodeError as exc:
        raise ConfigError(f"{path}: not valid TOML ({exc})") from None
