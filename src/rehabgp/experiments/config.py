"""Experiment configuration: a TOML file validated against one schema.

Every key has a type and a default; unknown sections or keys, wrong types and values outside
the allowed set raise :class:`ConfigError` naming the file, the key, what is allowed and what
was found. The schema is documented in the README ("Configuration").
"""

from __future__ import annotations

import copy
import math
import tomllib
from pathlib import Path

__all__ = ["DEFAULTS", "ConfigError", "load_config", "validate_config"]


class ConfigError(ValueError):
    """An invalid experiment configuration."""


# section -> key -> default; None marks "optional, no default" (numbers or lists)
DEFAULTS: dict[str, dict] = {
    "experiment": {"name": "experiment", "description": "", "seed": 0,
                   "tasks": ["identification"]},
    "robot": {"preset": "default", "params": None},
    "plant": {"type": "analytic", "mass_scale": 1.0, "params": None},
    "dynamics": {"name": "eq35", "options": {}},
    "simulation": {"dt": 1e-4, "control_dt": 1e-4, "method": "rk4", "q0": [0.0, 0.0],
                   "qd0": [0.0, 0.0], "torque_limit": None},
    "sensor": {"noise_q": 0.0, "noise_qd": 0.0, "resolution_q": 0.0, "resolution_qd": 0.0},
    "estimator": {"kd": 20.0, "nu": 6.0, "eps": 5.0, "p0": 3, "q0": 5, "variant": "paper",
                  "boundary_layer": None, "xi0": None},
    "identification": {"T": 40.0, "excitation": "tracking", "sample_rate": 10.0,
                       "features": ["t", "q1", "q2"], "split": "random",
                       "test_fraction": 0.3, "log_every": 10},
    "gp": {"trend": "constant", "nugget": "estimate", "n_restarts": 2, "normalize": True,
           "omega_bounds": None, "method": "exact", "n_inducing": 200},
    "controller": {"k1": 30.0, "k2": 10.0, "reference": None},
    "control": {"T": 10.0, "compensations": ["none", "fte", "gp", "oracle"],
                "metric_start": 2.0},
}

CHOICES = {
    ("experiment", "tasks"): ("identification", "control"),
    ("robot", "preset"): ("default",),
    ("plant", "type"): ("analytic", "mujoco"),
    ("simulation", "method"): ("rk4", "euler"),
    ("estimator", "variant"): ("paper", "compensated"),
    ("identification", "excitation"): ("tracking", "multisine"),
    ("identification", "features"): ("t", "q1", "q2", "qd1", "qd2"),
    ("identification", "split"): ("random", "forecast"),
    ("gp", "trend"): ("constant", "linear", "quadratic"),
    ("gp", "method"): ("exact", "sparse"),
    ("control", "compensations"): ("none", "fte", "gp", "oracle"),
}

_REFERENCE_KEYS = ("amplitude", "omega", "phase", "offset")
_PARAM_KEYS = ("m1", "m2", "l1", "l2", "lc1", "lc2", "I1", "I2", "g")


def _kind(value) -> str:
    return type(value).__name__


def _check_value(where: str, section: str, key: str, value, default):
    """Check the type of one value against its default (numbers are interchangeable)."""
    def fail(expected: str):
        raise ConfigError(f"{where}: [{section}] {key} must be {expected}, got "
                          f"{value!r} ({_kind(value)})")

    allowed = CHOICES.get((section, key))
    if isinstance(default, bool):
        if not isinstance(value, bool):
            fail("true or false")
    elif isinstance(default, int | float):
        if isinstance(value, bool) or not isinstance(value, int | float):
            fail("a number")
        if isinstance(default, int) and not isinstance(value, int):
            fail("an integer")
        if not math.isfinite(value):
            fail("a finite number")
    elif isinstance(default, str) and not (section == "gp" and key == "nugget"):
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
                isinstance(v, int | float) and not isinstance(v, bool) for v in value):
            fail(f"a list of {len(default)} numbers")
    elif isinstance(default, dict):
        if not isinstance(value, dict):
            fail("a table")
    return value


def _check_table(where: str, name: str, table, allowed: tuple) -> None:
    """An optional sub-table whose keys must come from ``allowed``."""
    if table is None:
        return
    if not isinstance(table, dict):
        raise ConfigError(f"{where}: [{name}] must be a table of {', '.join(allowed)}")
    unknown = sorted(set(table) - set(allowed))
    if unknown:
        raise ConfigError(f"{where}: [{name}] unknown key(s) {unknown}; "
                          f"allowed: {', '.join(allowed)}")


def _check_special(where: str, cfg: dict) -> None:
    """Keys whose rules do not follow from the type of their default."""
    nug = cfg["gp"]["nugget"]
    if not (nug == "estimate" or (isinstance(nug, int | float) and not isinstance(nug, bool)
                                   and nug >= 0)):
        raise ConfigError(f"{where}: [gp] nugget must be 'estimate' or a number >= 0, got {nug!r}")
    for section, key, size in (("simulation", "torque_limit", 2), ("gp", "omega_bounds", 2),
                               ("estimator", "xi0", 2)):
        v = cfg[section][key]
        if v is None:
            continue
        ok = isinstance(v, list) and len(v) == size and all(
            isinstance(x, int | float) and not isinstance(x, bool) for x in v)
        if section == "simulation" and isinstance(v, int | float) and not isinstance(v, bool):
            ok = True
        if not ok:
            raise ConfigError(f"{where}: [{section}] {key} must be a list of {size} numbers"
                              f"{' or a number' if section == 'simulation' else ''}, got {v!r}")
    bl = cfg["estimator"]["boundary_layer"]
    if bl is not None and (not isinstance(bl, int | float) or isinstance(bl, bool) or bl <= 0):
        raise ConfigError(f"{where}: [estimator] boundary_layer must be a number > 0, got {bl!r}")
    frac = cfg["identification"]["test_fraction"]
    if not 0 < frac < 1:
        raise ConfigError(f"{where}: [identification] test_fraction must be in (0, 1), "
                          f"got {frac!r}")
    for section in ("robot", "plant"):
        _check_table(where, f"{section}.params", cfg[section]["params"], _PARAM_KEYS)
    ref = cfg["controller"]["reference"]
    _check_table(where, "controller.reference", ref, _REFERENCE_KEYS)
    if ref is not None:
        if "amplitude" not in ref or "omega" not in ref:
            raise ConfigError(f"{where}: [controller.reference] needs amplitude and omega")
    if "gp" in cfg["control"]["compensations"] and \
            "identification" not in cfg["experiment"]["tasks"]:
        raise ConfigError(f"{where}: [control] compensations includes 'gp', which needs "
                          f"'identification' in [experiment] tasks")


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
        bad = sorted(set(values) - set(DEFAULTS[section]))
        if bad:
            raise ConfigError(f"{where}: [{section}] unknown key(s) {bad}; allowed: "
                              f"{', '.join(DEFAULTS[section])}")
        for key, value in values.items():
            default = DEFAULTS[section][key]
            if default is not None:
                _check_value(where, section, key, value, default)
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
    if not path.is_file():
        raise ConfigError(f"{path}: no such configuration file")
    try:
        data = tomllib.loads(path.read_text())
    except (tomllib.TOMLDecodeError, UnicodeDecodeError) as exc:
        raise ConfigError(f"{path}: not valid TOML ({exc})") from None
    return validate_config(data, where=str(path), base_dir=path.resolve().parent)
