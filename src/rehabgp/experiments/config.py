"""Experiment configuration: a TOML file parsed once into a frozen, validated plan.

:func:`load_config` reads a file and :func:`validate_config` a parsed table into an
:class:`ExperimentConfig`: one frozen dataclass per TOML table (:class:`SimulationTable`,
:class:`GPTable`, ...), each field declared once with :func:`key` -- its default (the
constructor's, read from its signature, or a stated experiment override), the rule its value
obeys and its meaning. Rules that tie several keys of one table together are that table's
``check``; rules across tables are :meth:`ExperimentConfig.check`. Nothing else in rehabgp reads
the file: the experiment layer, the sweep, ``identify`` and the CLI take the plan.

Unknown tables or keys, wrong types and values outside the allowed set raise
:class:`ConfigError` naming the file, the ``[table] key``, what is allowed and what was found.
:func:`describe_plan` enumerates every table and key (type, default, meaning) for the
documentation. The schema is documented in docs/reference/configuration.md.
"""

from __future__ import annotations

import copy
import dataclasses
import inspect
import math
import tomllib
from collections.abc import Callable, Mapping
from dataclasses import dataclass, field, fields
from pathlib import Path
from typing import ClassVar, NamedTuple

from rehabgp._defaults import argument_default
from rehabgp._deprecation import warn_deprecated
from rehabgp._io import require_file
from rehabgp._validation import check_int
from rehabgp.control import (
    COMPENSATIONS,
    GP_COMPENSATIONS,
    ConfidentGPCompensation,
    FeedbackLinearization,
    OnlineGPCompensation,
)
from rehabgp.control.compensation import compensation_name
from rehabgp.core.preflight import MAX_LOG_BYTES, MAX_STEPS
from rehabgp.estimators import ESTIMATOR_TYPES
from rehabgp.estimators.eso import MEASUREMENTS
from rehabgp.estimators.fte import VARIANTS, FiniteTimeEstimator
from rehabgp.estimators.sampling import FEATURES, SAMPLE_TARGETS, IntegrateAndDump
from rehabgp.gp import ConformalScale, UniversalKriging, make_gp
from rehabgp.gp.base import check_pair
from rehabgp.gp.sparse import GP_METHODS
from rehabgp.gp.trend import TREND_CODES
from rehabgp.recordings.motion import read_motion
from rehabgp.robot import RobotParams
from rehabgp.safety import SAFETY_TYPE, STOP_MODES, SUPERVISOR_TYPES, SafetySupervisor
from rehabgp.signals import MultiSine, design_excitation
from rehabgp.sim import Sensor, simulate
from rehabgp.sim.myoleg import MyoLegPlant
from rehabgp.sim.plants import METHODS as INTEGRATION_SCHEMES

__all__ = ["CHOICES", "CONSTRUCTOR_ARGS", "DEFAULTS", "ESTIMATOR_TABLES", "EXPERIMENT_OVERRIDES",
           "OPTION_COMPENSATIONS", "SWEEP_TABLES", "TABLES", "ConfigError", "ControlTable",
           "ControllerTable", "DynamicsTable", "EstimatorTable", "ExperimentConfig",
           "ExperimentTable", "GPTable", "IdentificationTable", "KeyInfo", "LimitsTable",
           "OnlineLearning", "PatientsTable", "PlantTable", "ReferenceTable", "RobotTable", "Rule",
           "SafetyTable", "SensorTable", "SimulationTable", "SweepTable", "Table", "as_config",
           "built", "describe_plan", "key", "load_config", "read_toml", "validate_config"]


class ConfigError(ValueError):
    """An invalid experiment configuration."""


# --- rules: what a value must be ----------------------------------------------------------

def _kind(value) -> str:
    return type(value).__name__


def _is_number(v) -> bool:
    return isinstance(v, int | float) and not isinstance(v, bool)


def _finite(v) -> bool:
    return _is_number(v) and math.isfinite(v)


def _is_pair(v) -> bool:
    return isinstance(v, list | tuple) and len(v) == 2 and all(_finite(x) for x in v)


def _quoted(choices) -> str:
    return ", ".join(repr(a) for a in choices)


@dataclass(frozen=True, slots=True)
class Rule:
    """What one value must be: ``test(value)`` returns None if it is, else what is expected.

    ``type`` is how the documentation names the accepted values; ``choices`` the allowed
    strings, if any. :meth:`check` raises the :class:`ConfigError` of a wrong value.
    """

    type: str
    test: Callable[[object], str | None]
    choices: tuple | None = None

    def check(self, where: str, table: str, name: str, value) -> None:
        expected = self.test(value)
        if expected is not None:
            raise ConfigError(f"{where}: [{table}] {name} must be {expected}, got "
                              f"{value!r} ({_kind(value)})")


def _simple(type_: str, ok: Callable[[object], bool], expected: str | None = None) -> Rule:
    return Rule(type_, lambda v: None if ok(v) else (expected or type_))


BOOL = _simple("true or false", lambda v: isinstance(v, bool))
POSITIVE = _simple("a finite number > 0", lambda v: _finite(v) and v > 0)
PAIR = _simple("a list of 2 numbers", _is_pair)
NUMBER_OR_PAIR = _simple("a number or a list of 2 numbers", lambda v: _finite(v) or _is_pair(v))
TABLE = _simple("a table", lambda v: isinstance(v, dict))


def _number_test(integer: bool):
    def test(v):
        if not _is_number(v):
            return "a number"
        if integer and not isinstance(v, int):
            return "an integer"
        return None if math.isfinite(v) else "a finite number"
    return test


NUMBER = Rule("a number", _number_test(False))
INTEGER = Rule("an integer", _number_test(True))


def choice(choices) -> Rule:
    """A string from ``choices``."""
    choices = tuple(choices)

    def test(v):
        if not isinstance(v, str):
            return "a string"
        return None if v in choices else "one of " + _quoted(choices)
    return Rule("one of " + _quoted(choices), test, choices)


def choices_list(choices) -> Rule:
    """A non-empty list of strings from ``choices``."""
    choices = tuple(choices)

    def test(v):
        if not isinstance(v, list | tuple) or not v or not all(isinstance(x, str) for x in v):
            return "a non-empty list of strings from " + _quoted(choices)
        bad = [x for x in v if x not in choices]
        return f"a list of {_quoted(choices)} (unknown: {bad})" if bad else None
    return Rule("a list of " + _quoted(choices), test, choices)


def numbers(n: int) -> Rule:
    """A list of ``n`` finite numbers."""
    return _simple(f"a list of {n} numbers", lambda v: isinstance(v, list | tuple) and len(v) == n
                   and all(_finite(x) for x in v))


def either(word: str, rule: Rule) -> Rule:
    """The string ``word`` or a value of ``rule``."""
    type_ = f"{word!r} or {rule.type}"
    return Rule(type_, lambda v: None if v == word or rule.test(v) is None else type_)


@dataclass(frozen=True, slots=True)
class SubTable(Rule):
    """A table whose keys come from ``keys`` (None: any), some of them ``required``."""

    keys: tuple | None = None
    required: tuple = ()

    def check(self, where: str, table: str, name: str, value) -> None:
        Rule.check(self, where, table, name, value)
        check_keys(where, f"{table}.{name}", value, self.keys, self.required)


def sub_table(keys=None, required=()) -> SubTable:
    """A :class:`SubTable` rule."""
    return SubTable("a table", TABLE.test, None, None if keys is None else tuple(keys),
                    tuple(required))


def check_keys(where: str, name: str, table: dict, allowed, required=()) -> None:
    """The keys of the sub-table ``[name]``: from ``allowed`` (None: any), ``required`` present."""
    if allowed is not None:
        unknown = sorted(set(table) - set(allowed))
        if unknown:
            raise ConfigError(f"{where}: [{name}] unknown key(s) {unknown}; "
                              f"allowed: {', '.join(allowed)}")
    if required and not set(required) <= set(table):
        raise ConfigError(f"{where}: [{name}] needs {' and '.join(required)}")


def inferred_rule(default, choices=None) -> Rule:
    """The rule a key follows from the type of its default (numbers interchangeable)."""
    if isinstance(default, bool):
        return BOOL
    if isinstance(default, int):
        return INTEGER
    if isinstance(default, float):
        return NUMBER
    if isinstance(default, str):
        return choice(choices) if choices is not None else _simple(
            "a string", lambda v: isinstance(v, str))
    if isinstance(default, list | tuple):
        return choices_list(choices) if choices is not None else numbers(len(default))
    if isinstance(default, dict):
        return TABLE
    raise TypeError(f"no rule follows from the default {default!r}; give rule=")


# --- keys and tables ----------------------------------------------------------------------

_UNSET = object()


def key(default=_UNSET, *, source: tuple | None = None, rule: Rule | None = None,
        choices=None, doc: str = ""):
    """Declare one key of a table: a dataclass field carrying its rule and meaning.

    Parameters
    ----------
    default
        The experiment's default; omitted with ``source``, the constructor argument's default
        (so that the configuration, the API and the CLI cannot disagree); ``None``: optional,
        no default. A default given together with ``source`` is a deliberate departure from
        the constructor (:data:`EXPERIMENT_OVERRIDES`).
    source : (callable, str), optional
        The constructor (or function) and argument whose default this key takes.
    rule : Rule, optional
        What a value must be; by default inferred from the default's type and ``choices``.
    choices : sequence of str, optional
        The allowed strings (a module's own constant).
    doc : str
        The key's meaning, for the configuration reference.
    """
    override = default is not _UNSET and source is not None
    if default is _UNSET:
        default = None if source is None else argument_default(*source)
    if rule is None:
        rule = inferred_rule(default, choices)
    meta = {"rule": rule, "doc": doc, "source": source, "override": override}
    if isinstance(default, dict):
        return field(default_factory=lambda: copy.deepcopy(default), metadata=meta)
    return field(default=_frozen(default), metadata=meta)


def _frozen(value):
    """Lists as tuples (a plan is immutable), recursively; tables are copied."""
    if isinstance(value, list | tuple):
        return tuple(_frozen(v) for v in value)
    if isinstance(value, dict):
        return copy.deepcopy(value)
    return value


def _plain(value):
    """The TOML form of a plan's value: tuples as lists, recursively."""
    if isinstance(value, tuple):
        return [_plain(v) for v in value]
    if isinstance(value, dict):
        return {k: _plain(v) for k, v in value.items()}
    return value


class Table:
    """Base of the plan's tables: one frozen dataclass per TOML table.

    A subclass sets ``TABLE`` (its name in the file), declares its keys with :func:`key` and
    may add ``check(where)`` (rules across its keys), ``RENAMED`` (old key -> new key, or
    ``(new key, index)`` for one entry of a pair; read with a DeprecationWarning) and
    ``SUBTABLES`` (name -> {key: default}: ``[table.name]`` sub-tables merged over defaults).
    """

    __slots__ = ()
    TABLE: ClassVar[str] = ""
    RENAMED: ClassVar[dict] = {}
    #: old key -> the release that renamed it (0.5.0 when absent)
    RENAMED_SINCE: ClassVar[dict] = {}
    SUBTABLES: ClassVar[dict] = {}
    #: (sub-table, key) -> Rule where the default's type does not say it
    SUBTABLE_RULES: ClassVar[dict] = {}
    #: sub-table -> the class whose constructor's arguments are its keys (a registry)
    SUBTABLE_OWNERS: ClassVar[dict] = {}

    def check(self, where: str) -> None:
        """Rules across this table's keys (none by default)."""

    @classmethod
    def subtable_rule(cls, sub: str, name: str) -> Rule:
        """The rule of key ``name`` of the sub-table ``[table.sub]``: stated in
        :attr:`SUBTABLE_RULES`, else :meth:`default_rule` of its default."""
        rule = cls.SUBTABLE_RULES.get((sub, name))
        return rule if rule is not None else cls.default_rule(cls.SUBTABLES[sub][name])

    @staticmethod
    def default_rule(default) -> Rule:
        """The rule a sub-table key follows from its default (:func:`inferred_rule`)."""
        return inferred_rule(default)

    @classmethod
    def defaults(cls) -> dict:
        """``key -> default`` (None: optional, no default), sub-tables included, TOML form."""
        out = {f.name: _plain(f.default if f.default is not dataclasses.MISSING
                              else f.default_factory()) for f in fields(cls)
               if f.name != "subtables"}
        return {**out, **copy.deepcopy(cls.SUBTABLES)}

    @classmethod
    def parse(cls, where: str, values: Mapping | None) -> Table:
        """This table from the file's ``values`` (merged over the defaults) and checked."""
        if values is None:
            values = {}
        if not isinstance(values, dict):
            raise ConfigError(f"{where}: [{cls.TABLE}] must be a table, got {values!r}")
        values = _renamed(where, cls, values)
        known = [f.name for f in fields(cls) if f.name != "subtables"] + list(cls.SUBTABLES)
        bad = sorted(set(values) - set(known))
        if bad:
            raise ConfigError(f"{where}: [{cls.TABLE}] unknown key(s) {bad}; allowed: "
                              f"{', '.join(known)}")
        kwargs = {}
        for f in fields(cls):
            value = values.get(f.name)
            if value is None or f.name == "subtables":
                continue  # None: not given (TOML has no null; a Python table may say so)
            f.metadata["rule"].check(where, cls.TABLE, f.name, value)
            kwargs[f.name] = _frozen(value)
        if cls.SUBTABLES:
            kwargs["subtables"] = _subtables(where, cls, values)
        table = cls(**kwargs)
        table.check(where)
        return table

    def to_dict(self) -> dict:
        """The table in its TOML form (every key, defaults filled in)."""
        out = {f.name: _plain(getattr(self, f.name)) for f in fields(self)
               if f.name != "subtables"}
        if self.SUBTABLES:
            out.update(copy.deepcopy(self.subtables))
        return out


def _subtables(where: str, cls, values: dict) -> dict:
    """The ``[table.name]`` sub-tables of ``values`` merged over their defaults, checked."""
    out = {}
    for name, default in cls.SUBTABLES.items():
        given = values.get(name) or {}
        label = f"{cls.TABLE}.{name}"
        TABLE.check(where, cls.TABLE, name, given)
        check_keys(where, label, given, tuple(default))
        for k, v in given.items():
            if v is not None:
                cls.subtable_rule(name, k).check(where, label, k, v)
        out[name] = {**default, **{k: v for k, v in given.items() if v is not None}}
    return out


def _renamed(where: str, cls, values: dict) -> dict:
    """``values`` with the old keys of ``cls.RENAMED`` under their new names (warned)."""
    olds = [(old, t) for old, t in cls.RENAMED.items() if old in values]
    if not olds:
        return values
    values, made = dict(values), set()
    for old, target in olds:
        new, index = (target, None) if isinstance(target, str) else target
        if new in values and new not in made:
            raise ConfigError(f"{where}: [{cls.TABLE}] gives both {old} (deprecated) and {new}; "
                              f"keep only {new}")
        value = values.pop(old)
        if index is not None:
            pair = list(values.get(new, cls.defaults()[new]))
            pair[index] = value
            value = pair
        values[new] = value
        made.add(new)
        warn_deprecated(f"{where}: [{cls.TABLE}] {old}", f"{new} = ...", cls.RENAMED_SINCE.get(
            old, "0.5.0"), stacklevel=5)
    return values


def built(where: str, table: str, factory, names: dict[str, str] | None = None, **kwargs):
    """``factory(**kwargs)``, the constructor or function whose own checks are the rule of
    these values; its ValueError or TypeError becomes a :class:`ConfigError` naming the key
    (``names``: argument -> key, each argument its own key by default)."""
    from rehabgp._errors import UserCodeError
    from rehabgp._validation import keyed_message

    names = {k: k for k in kwargs} if names is None else names
    try:
        return factory(**kwargs)
    except UserCodeError:
        raise
    except (ValueError, TypeError) as exc:
        raise ConfigError(f"{where}: {keyed_message(str(exc), names, f'[{table}] ')}") from None


# --- the tables ---------------------------------------------------------------------------

#: keys of [robot.params] / [plant.params]: the fields of RobotParams
_PARAM_KEYS = tuple(RobotParams.default().to_dict())
#: keys of [controller.reference]: MultiSine's arguments
_REFERENCE_KEYS = tuple(inspect.signature(MultiSine).parameters)
#: keys of a recorded-motion exercise: read_motion's arguments (its duration is [control] T)
_MOTION_KEYS = tuple(k for k in inspect.signature(read_motion).parameters if k != "duration")
#: keys of [identification.envelope]: the designer's arguments
_ENVELOPE_KEYS = tuple(inspect.signature(design_excitation).parameters)
#: keys of [plant.myoleg]: the MyoLeg plant's options (its activations come from [reference]
#: source = "emg"); the module imports neither MuJoCo nor myo-sim until a plant is built
MYOLEG_KEYS = tuple(k for k in inspect.signature(MyoLegPlant).parameters
                    if k not in ("params", "activations"))
_REFERENCE = sub_table(_REFERENCE_KEYS, ("amplitude", "omega"))


@dataclass(frozen=True, slots=True)
class ExperimentTable(Table):
    """``[experiment]``: what runs and its seed."""

    TABLE: ClassVar[str] = "experiment"
    name: str = key("experiment", doc="used in titles and the summary")
    description: str = key("", doc="free text")
    seed: int = key(source=(simulate, "seed"),
                    doc="seeds the sensor noise, the train/test split and GP restarts")
    tasks: tuple = key(("identification",), choices=("identification", "control"),
                       doc="the tasks to run, in order")

    def check(self, where: str) -> None:
        built(where, "experiment", check_int, {"seed": "seed"}, name="seed", value=self.seed,
              low=0)


@dataclass(frozen=True, slots=True)
class RobotTable(Table):
    """``[robot]``: the nominal model known to the estimator and the controller."""

    TABLE: ClassVar[str] = "robot"
    preset: str = key("default", choices=("default",),
                      doc="Winter-based leg of a 75 kg subject, 0.42 m thigh, 0.43 m leg")
    params: dict | None = key(None, rule=sub_table(_PARAM_KEYS),
                              doc="override fields of the preset: " + ", ".join(_PARAM_KEYS))


@dataclass(frozen=True, slots=True)
class PlantTable(Table):
    """``[plant]``: the true plant that is simulated."""

    TABLE: ClassVar[str] = "plant"
    # what simulate(plant=...) accepts
    type: str = key("analytic", choices=("analytic", "mujoco", "myoleg"),
                    doc="'analytic', 'mujoco' (the mujoco extra) or 'myoleg' (MyoSuite's leg)")
    mass_scale: float = key(1.0, doc="multiplies masses and inertias: a model mismatch")
    params: dict | None = key(None, rule=sub_table(_PARAM_KEYS),
                              doc="override fields of the true plant (as [robot.params])")
    myoleg: dict = key({}, rule=sub_table(MYOLEG_KEYS),
                       doc="type = 'myoleg' only: " + ", ".join(MYOLEG_KEYS))

    def check(self, where: str) -> None:
        if self.myoleg and self.type != "myoleg":
            raise ConfigError(f"{where}: [plant.myoleg] is for [plant] type = 'myoleg', got "
                              f"{self.type!r}")


@dataclass(frozen=True, slots=True)
class DynamicsTable(Table):
    """``[dynamics]``: the unknown dynamics h of the plant."""

    TABLE: ClassVar[str] = "dynamics"
    # an experiment identifies something: the paper's eq. 35 rather than simulate's h = 0
    name: str = key("eq35", source=(simulate, "dynamics"),
                    doc="a named scenario ('zero', 'eq35', 'eq36', 'human_force', 'friction', "
                        "'patient') or code: 'file.py:function'")
    options: dict = key({}, doc="options of a named scenario")


@dataclass(frozen=True, slots=True)
class SimulationTable(Table):
    """``[simulation]``: the integration of the closed loop."""

    TABLE: ClassVar[str] = "simulation"
    RENAMED: ClassVar[dict] = {"method": "integrator"}
    RENAMED_SINCE: ClassVar[dict] = {"method": "0.6.0"}
    dt: float = key(source=(simulate, "dt"), doc="integration step [s]")
    control_dt: float | None = key(source=(simulate, "control_dt"), rule=POSITIVE,
                                   doc="controller and estimator period [s], a multiple of dt; "
                                       "dt by default")
    integrator: str = key(source=(simulate, "method"), choices=INTEGRATION_SCHEMES,
                          doc="integration scheme of the plant")
    q0: tuple = key(source=(simulate, "q0"), doc="initial joint angles [rad]")
    qd0: tuple = key(source=(simulate, "qd0"), doc="initial joint rates [rad/s]")
    torque_limit: float | tuple | None = key(source=(simulate, "torque_limit"),
                                             rule=NUMBER_OR_PAIR,
                                             doc="symmetric actuator limits [N m]; none by "
                                                 "default")

    def check(self, where: str) -> None:
        tl = self.torque_limit
        if tl is not None and any(x <= 0 for x in (tl if isinstance(tl, tuple) else (tl,))):
            raise ConfigError(f"{where}: [simulation] torque_limit must be > 0, got "
                              f"{_plain(tl)!r}")


def _sensor_key(name: str, doc: str):
    return key(source=(Sensor, name), rule=NUMBER_OR_PAIR, doc=doc)


@dataclass(frozen=True, slots=True)
class SensorTable(Table):
    """``[sensor]``: the measurement; each value a number or one per joint."""

    TABLE: ClassVar[str] = "sensor"
    noise_q: float | tuple = _sensor_key("noise_q", "std of the angle noise [rad]")
    noise_qd: float | tuple = _sensor_key("noise_qd", "std of the rate noise [rad/s]")
    resolution_q: float | tuple = _sensor_key("resolution_q", "encoder step [rad]")
    resolution_qd: float | tuple = _sensor_key("resolution_qd", "rate quantisation step [rad/s]")

    def kwargs(self) -> dict:
        """The :class:`~rehabgp.sim.Sensor` arguments."""
        return {f.name: _plain(getattr(self, f.name)) for f in fields(self)}


#: sub-table keys whose experiment default departs from the constructor's: the Kalman filter's
#: measurement noise is the configured sensor's (docs/reference/configuration.md)
TABLE_OVERRIDES: dict[tuple[str, str], object] = {("estimator.kalman", "sigma_qd"): "sensor"}


def registry_tables(table: str, registry: dict, inline: str, skip=()) -> dict:
    """The ``[<table>.<type>]`` sub-tables of a registry (``type -> class``): for every type
    but ``inline`` (whose arguments are the table's own keys), its constructor's arguments but
    ``skip``, each with the constructor's default (or its :data:`TABLE_OVERRIDES` entry). A
    new type of the registry is a new sub-table, a new argument a new key."""
    return {kind: {k: _plain(TABLE_OVERRIDES.get((f"{table}.{kind}", k),
                                                 argument_default(cls, k)))
                   for k in inspect.signature(cls).parameters if k not in skip}
            for kind, cls in registry.items() if kind != inline}


_ESTIMATOR_SUBTABLES = registry_tables("estimator", ESTIMATOR_TYPES, "fte", skip=("p0_h",))
#: ``[estimator.<type>]`` sub-tables: the gains of each comparison estimator (``[estimator]
#: type``), whose defaults are the constructor's (``p0_h`` of the Kalman filter is API-only)
ESTIMATOR_TABLES: dict[str, tuple[str, ...]] = {
    kind: tuple(keys) for kind, keys in _ESTIMATOR_SUBTABLES.items()}


def _fte(name: str, doc: str, rule: Rule | None = None):
    return key(source=(FiniteTimeEstimator, name), rule=rule, doc=doc)


@dataclass(frozen=True, slots=True)
class EstimatorTable(Table):
    """``[estimator]``: the estimator of h; the FTE's gains here, another's in its table."""

    TABLE: ClassVar[str] = "estimator"
    RENAMED: ClassVar[dict] = {"p0": ("power", 0), "q0": ("power", 1)}
    SUBTABLES: ClassVar[dict] = _ESTIMATOR_SUBTABLES
    SUBTABLE_RULES: ClassVar[dict] = {
        ("eso", "measurement"): choice(MEASUREMENTS),
        ("kalman", "sigma_qd"): either("sensor", POSITIVE)}
    SUBTABLE_OWNERS: ClassVar[dict] = ESTIMATOR_TYPES
    type: str = key("fte", choices=tuple(ESTIMATOR_TYPES),
                    doc="'fte' (the paper's, keys below) or a comparison estimator with its "
                        "gains in [estimator.<type>]")
    kd: float = _fte("kd", "kd * control_dt < 1 (refused >= 2, warned between)")
    nu: float = _fte("nu", "must exceed sup ||h||_1 (checked, with a warning)")
    eps: float = _fte("eps", "gain of the FTE's fractional-power term")
    power: tuple = _fte("power", "(p0, q0) of the paper: odd, p0 < q0")
    variant: str = key(source=(FiniteTimeEstimator, "variant"), choices=VARIANTS,
                       doc="'paper' (eqs. 19-20) or 'compensated'")
    boundary_layer: float | None = _fte("boundary_layer", "sat(psi / delta) instead of "
                                        "sign(psi); none by default", POSITIVE)
    xi0: tuple | None = _fte("xi0", "initial estimator state; the first measured rate by "
                             "default", PAIR)
    subtables: dict = field(default_factory=lambda: copy.deepcopy(EstimatorTable.SUBTABLES),
                            metadata={"rule": TABLE, "doc": "", "source": None,
                                      "override": False})

    def gains(self, kind: str | None = None) -> dict:
        """The ``[estimator.<kind>]`` table (``[estimator] type`` by default), defaults in."""
        return dict(self.subtables[self.type if kind is None else kind])


@dataclass(frozen=True, slots=True)
class IdentificationTable(Table):
    """``[identification]``: the excitation, the sampler and the train/test split."""

    TABLE: ClassVar[str] = "identification"
    T: float = key(40.0, doc="length of the identification run [s]")
    excitation: str = key("tracking", choices=("tracking", "designed"),
                          doc="'tracking': FL without compensation tracking "
                              "[identification.reference], else [controller.reference]; "
                              "'designed': the multi-sine of [identification.envelope]")
    reference: dict | None = key(None, rule=_REFERENCE, doc="as [controller.reference]")
    envelope: dict | None = key(None, rule=sub_table(_ENVELOPE_KEYS),
                                doc="design_excitation's arguments: " + ", ".join(_ENVELOPE_KEYS))
    passes: int = key(1, doc="> 1: later passes track the excitation compensated by the GP of "
                             "the earlier ones; the GP is fitted on every pass")
    # 0.1 s integrate-and-dump windows: the averaged estimator error falls with the window
    # length, and the paper's 40 s runs still give ~400 samples (IntegrateAndDump's 50 Hz
    # suits short runs of the API)
    sample_rate: float = key(10.0, source=(IntegrateAndDump, "rate"),
                             doc="integrate-and-dump windows per second [Hz]")
    target: str = key(source=(IntegrateAndDump, "target"), choices=SAMPLE_TARGETS,
                      doc="sample targets: window mean of h_hat (the paper), or 'corrected'")
    # the unknown dynamics of a robot (friction, a model error, a cuff force) are functions of
    # the state: a GP on (q, qd) generalises to new exercises, one on t only replays the run
    # it saw (the paper's examples, whose h depends on t, spell out ["t", "q1", "q2"])
    features: tuple = key(("q1", "q2", "qd1", "qd2"),
                          source=(IntegrateAndDump.samples, "features"),
                          choices=tuple(FEATURES), doc="GP inputs")
    split: str = key("random", choices=("random", "forecast"),
                     doc="'random' (seeded) or 'forecast' (chronological)")
    test_fraction: float = key(0.3, doc="share of the windows in the test set, in (0, 1)")
    # the identification run logs every 10th tick: 40 s at 10 kHz logged every tick is 64 MB,
    # and the samples are accumulated in the loop at the full rate anyway
    log_every: int = key(10, source=(simulate, "log_every"),
                         doc="log every N-th control tick of the identification run")

    def check(self, where: str) -> None:
        if not 0 < self.test_fraction < 1:
            raise ConfigError(f"{where}: [identification] test_fraction must be in (0, 1), "
                              f"got {self.test_fraction!r}")
        if self.excitation == "designed":
            env = self.envelope
            if env is None or "q_max" not in env or "qd_max" not in env:
                raise ConfigError(f"{where}: [identification] excitation = 'designed' needs "
                                  f"[identification.envelope] with q_max and qd_max")
            if self.reference is not None:
                raise ConfigError(f"{where}: [identification.reference] is for excitation = "
                                  f"'tracking'; with 'designed' the envelope defines the signal")
        elif self.envelope is not None:
            raise ConfigError(f"{where}: [identification.envelope] needs [identification] "
                              f"excitation = 'designed', got {self.excitation!r}")
        if self.passes < 1:
            raise ConfigError(f"{where}: [identification] passes must be >= 1, got "
                              f"{self.passes!r}")
        if self.passes > 1 and "t" in self.features:
            raise ConfigError(f"{where}: [identification] passes > 1 repeats the excitation "
                              f"from t = 0, which a GP on 't' cannot tell apart; drop 't' "
                              f"from features")
        built(where, "identification", check_int, {"log_every": "log_every"},
              name="log_every", value=self.log_every, low=1)

    def sampler(self) -> IntegrateAndDump:
        """The integrate-and-dump sampler of this table."""
        return IntegrateAndDump(self.sample_rate, self.target)


def _gp(name: str, doc: str, rule: Rule | None = None, owner=UniversalKriging):
    return key(source=(owner, name), rule=rule, doc=doc)


@dataclass(frozen=True, slots=True)
class GPTable(Table):
    """``[gp]``: the GP model of h (its values are checked by the GP's own constructor and
    rules when the experiment is built, :func:`rehabgp.experiments.preflight.check_experiment`)."""

    TABLE: ClassVar[str] = "gp"
    RENAMED: ClassVar[dict] = {"theta_bounds": "omega_bounds", "method": "model"}
    RENAMED_SINCE: ClassVar[dict] = {"method": "0.6.0"}
    trend: str = key(source=(UniversalKriging, "trend"), choices=tuple(TREND_CODES),
                     doc="'constant', 'linear' or 'quadratic'")
    nugget: float | str = _gp("nugget", "'estimate' or a fixed value >= 0",
                              either("estimate", _simple("a number >= 0",
                                                         lambda v: _finite(v) and v >= 0)))
    n_restarts: int = _gp("n_restarts", "restarts of the hyperparameter optimisation (>= 0)")
    normalize: bool = _gp("normalize", "standardise inputs and outputs")
    omega_bounds: tuple | None = _gp("omega_bounds", "bounds on each omega (Omega diagonal), "
                                     "original units", PAIR)
    model: str = key(source=(make_gp, "method"), choices=GP_METHODS,
                     doc="'exact' (UniversalKriging) or 'sparse' (SparseUniversalKriging)")
    n_inducing: int = _gp("n_inducing", "inducing points of the sparse model", owner=make_gp)

    def check(self, where: str) -> None:
        # the rules UniversalKriging applies when it fits (its own functions, called here once
        # so that a wrong value is refused before anything runs)
        built(where, "gp", check_pair, {"omega_bounds": "omega_bounds"}, name="omega_bounds",
              value=self.omega_bounds, default=None)
        built(where, "gp", check_int, {"n_restarts": "n_restarts"}, name="n_restarts",
              value=self.n_restarts, low=0)

    def build(self, seed: int):
        """The unfitted GP (:func:`rehabgp.gp.make_gp`); its constructor is the rule."""
        return make_gp(method=self.model, n_inducing=self.n_inducing, trend=self.trend,
                       nugget=self.nugget, n_restarts=self.n_restarts, normalize=self.normalize,
                       omega_bounds=self.omega_bounds, random_state=seed)


@dataclass(frozen=True, slots=True)
class ControllerTable(Table):
    """``[controller]``: the feedback-linearisation gains and the reference."""

    TABLE: ClassVar[str] = "controller"
    k1: float = key(source=(FeedbackLinearization, "k1"), doc="position gain [1/s^2]")
    k2: float = key(source=(FeedbackLinearization, "k2"), doc="rate gain [1/s]")
    reference: dict | None = key(source=(FeedbackLinearization, "reference"), rule=_REFERENCE,
                                 doc="q_d(t) = offset + sum amplitude sin(omega t + phase); "
                                     "eq. 37 by default")


def _exercises_test(v):
    if isinstance(v, list | tuple) and v and all(isinstance(x, dict) for x in v):
        return None
    return "a non-empty list of tables ([[control.exercises]])"


@dataclass(frozen=True, slots=True)
class _ExercisesRule(Rule):
    """``[[control.exercises]]``: each a named multi-sine or recorded motion."""

    def check(self, where: str, table: str, name: str, value) -> None:
        Rule.check(self, where, table, name, value)
        names = []
        for i, ex in enumerate(value):
            ex_name = ex.get("name")
            if not isinstance(ex_name, str) or not ex_name.isidentifier() or ex_name in names:
                raise ConfigError(f"{where}: [[control.exercises]] entry {i} needs a unique "
                                  f"name made of letters, digits and _, got {ex_name!r}")
            names.append(ex_name)
            body = {k: v for k, v in ex.items() if k != "name"}
            label = f"control.exercises.{ex_name}"
            if "file" in body:  # a recorded motion
                check_keys(where, label, body, _MOTION_KEYS)
                if "columns" not in body:
                    raise ConfigError(f"{where}: [{label}] needs columns (the two angle "
                                      f"columns)")
            else:
                check_keys(where, label, body, _REFERENCE_KEYS, ("amplitude", "omega"))


def _online(name: str, doc: str, rule: Rule | None = None):
    return key(source=(OnlineGPCompensation, name), rule=rule, doc="gp_online: " + doc)


@dataclass(frozen=True, slots=True)
class OnlineLearning:
    """The settings of ``gp_online``, their checks and the construction of its runtime object.

    ``options`` maps each :class:`OnlineGPCompensation` argument to its value (``[control]
    online_<argument>``, a key declared once in :class:`ControlTable`). The compensation's
    own :meth:`~OnlineGPCompensation.check_options` is the rule of the values; the rules that
    need the run (whole segments) are :meth:`check_segments`; :meth:`compensation` makes the
    object the loop runs. They live here, beside the keys, so that one compensation's
    configuration, checks and construction are read in one place.
    """

    options: dict

    def check(self, where: str) -> None:
        """The values, by the compensation's own rules."""
        built(where, "control", OnlineGPCompensation.check_options,
              {k: f"online_{k}" for k in self.options}, **self.options)

    def check_segments(self, where: str, control_T: float, sample_rate: float,
                       control_dt: float) -> None:
        """A whole number of segments per run, of sampler windows per segment and of control
        periods per segment."""
        seg = self.options["segment"]
        for what, n in (("[control] T", control_T / seg),
                        ("the sampler window 1 / [identification] sample_rate",
                         seg * sample_rate)):
            if round(n) < 1 or abs(n - round(n)) > 1e-9 * n:
                raise ConfigError(f"{where}: [control] online_segment = {seg!r} s must divide "
                                  f"{what} into a whole number (>= 1), got {n:g}")
        if abs(seg / control_dt - round(seg / control_dt)) > 1e-9 * seg / control_dt:
            raise ConfigError(f"{where}: [control] online_segment = {seg!r} s must be a whole "
                              f"number of control periods ({control_dt!r} s)")

    def compensation(self, gp, features, guard: dict) -> OnlineGPCompensation:
        """The runtime object: the online compensation on ``gp`` with the loop's ``guard``
        (:meth:`ControlTable.guard`)."""
        return OnlineGPCompensation(gp, features, **guard, **self.options)


#: the compensations configured by a ``[control.<name>]`` table of their constructor's
#: arguments: those without a GP (a GP compensation takes the identified model, and its
#: settings are the guard_* and online_* keys) whose constructor takes any
OPTION_COMPENSATIONS: dict[str, type] = {
    name: cls for name, cls in COMPENSATIONS.items()
    if name not in GP_COMPENSATIONS and inspect.signature(cls).parameters}


@dataclass(frozen=True, slots=True)
class ControlTable(Table):
    """``[control]``: the control comparison, the guard of the GP compensations, the
    settings of ``gp_online`` (:attr:`online`) and ``[control.<name>]``, the arguments of
    another compensation (:data:`OPTION_COMPENSATIONS`, :meth:`options`)."""

    TABLE: ClassVar[str] = "control"
    SUBTABLES: ClassVar[dict] = registry_tables("control", OPTION_COMPENSATIONS, None)
    SUBTABLE_OWNERS: ClassVar[dict] = OPTION_COMPENSATIONS
    T: float = key(10.0, doc="length of each control run [s]")
    compensations: tuple = key(tuple(COMPENSATIONS), choices=tuple(COMPENSATIONS),
                               doc="the compensations compared, one run each")
    metric_start: float = key(2.0, doc="RMS tracking error after this time [s]")
    exercises: tuple | None = key(None, rule=_ExercisesRule(
        "a non-empty list of tables", _exercises_test),
        doc="[[control.exercises]] tables, each name, amplitude, omega (optional phase, "
            "offset) as [controller.reference], or a recorded motion (file, columns); the "
            "controller's reference alone by default")
    confidence: tuple | None = key(source=(ConfidentGPCompensation, "confidence"), rule=PAIR,
                                   doc="deprecated and ignored (the law before the guard)")
    guard_beta: float = key(source=(ConfidentGPCompensation, "beta"),
                            doc="gp_confident / gp_online: the mean shrunk toward 0 by this "
                                "many stds")
    guard_slope_margin: float = key(source=(ConfidentGPCompensation, "slope_margin"),
                                    doc="held to the identified box, faded outside it with "
                                        "slopes this share of k1, k2")
    calibration_rate: float = key(source=(ConformalScale, "rate"), rule=POSITIVE,
                                  doc="rate of the online calibration of the GP's std in the "
                                      "metrics")
    online_segment: float = _online("segment", "learning segment [s]", POSITIVE)
    online_max_samples: int = _online("max_samples", "data budget; the oldest samples are "
                                      "dropped first")
    online_admit_error: float = _online("admit_error", "admit a sample if |y - mean| > this "
                                        "many predictive stds")
    online_admit_std: float = _online("admit_std", "... or if the latent std > this many "
                                      "noise stds")
    online_refit_every: int = _online("refit_every", "refit hyperparameters every N segments "
                                      "(0: never)")
    subtables: dict = field(default_factory=lambda: copy.deepcopy(ControlTable.SUBTABLES),
                            metadata={"rule": TABLE, "doc": "", "source": None,
                                      "override": False})

    @classmethod
    def parse(cls, where: str, values: Mapping | None) -> Table:
        """As :meth:`Table.parse`; a compensation's old name (``"fte"``) is read as its new one
        (``"estimate"``), with a DeprecationWarning."""
        comps = values.get("compensations") if isinstance(values, dict) else None
        if isinstance(comps, list | tuple):
            values = {**values, "compensations": [
                compensation_name(c, f"{where}: [control] compensations") for c in comps]}
        return Table.parse.__func__(cls, where, values)

    def check(self, where: str) -> None:
        guard = self._arguments("guard_")
        built(where, "control", ConfidentGPCompensation.check_guard,
              {arg: f"guard_{arg}" for arg in guard}, **guard)
        self.online.check(where)

    def _arguments(self, prefix: str) -> dict:
        """``argument -> value`` of the keys named ``prefix<argument>``: each key's default is
        that constructor argument's (so a new guard or online key is one line here)."""
        return {f.metadata["source"][1]: getattr(self, f.name) for f in fields(self)
                if f.name.startswith(prefix)}

    def options(self, name: str) -> dict:
        """The constructor arguments of compensation ``name`` from its ``[control.<name>]``
        table (defaults in; none for a compensation without one)."""
        return dict(self.subtables.get(name, {}))

    @property
    def online(self) -> OnlineLearning:
        """The settings of ``gp_online`` (the ``online_*`` keys)."""
        return OnlineLearning(self._arguments("online_"))

    def guard(self, controller: ControllerTable) -> dict:
        """The guard of ``gp_confident`` and ``gp_online`` (the ``guard_*`` keys) with the
        loop's gains: the keyword arguments of :class:`ConfidentGPCompensation`."""
        return {**self._arguments("guard_"), "gains": (controller.k1, controller.k2)}

    def exercise_tables(self) -> dict | None:
        """``name -> table`` of ``[[control.exercises]]`` (None: the controller's reference)."""
        if self.exercises is None:
            return None
        return {ex["name"]: {k: v for k, v in ex.items() if k != "name"}
                for ex in self.exercises}


@dataclass(frozen=True, slots=True)
class LimitsTable(Table):
    """``[limits]``: caps on the size of one simulation."""

    TABLE: ClassVar[str] = "limits"
    max_steps: int | float = key(MAX_STEPS, rule=POSITIVE,
                                 doc="cap on T / dt of one simulation (--max-steps overrides)")
    max_log_bytes: int | float = key(MAX_LOG_BYTES, rule=POSITIVE,
                                     doc="cap on the logs' memory (--max-log-bytes overrides)")


@dataclass(frozen=True, slots=True)
class ReferenceTable(Table):
    """``[reference]``: where the controller's reference comes from."""

    TABLE: ClassVar[str] = "reference"
    source: str = key("multisine", choices=("multisine", "emg"),
                      doc="'multisine': [controller.reference] (eq. 37 by default); 'emg': "
                          "derived from EMG by the calibrated transformer")
    # keys checked against rehabgp.emg's when the front end is built (it imports lazily)
    emg: dict = key({}, doc="EMG front end (rehabgp.emg), with source = 'emg': a synthetic "
                            "subject (T, fs, flexion, period, calibration_T) or recordings "
                            "(trial_csv, calibration_csv, mvc), with EMGPipeline's keys")


#: a key whose default is None (optional): the constructor is its rule, when it is built
ANY = _simple("a value", lambda v: True)


def _supervisor_rule(default) -> Rule:
    """A supervisor argument's rule from its default: a pair may be one number for both
    joints, an optional argument is checked by the constructor."""
    if default is None:
        return ANY
    if isinstance(default, list | tuple):
        return NUMBER_OR_PAIR
    return inferred_rule(default)


def _safety_rule(name: str, default) -> Rule:
    if name == "std_max":
        return POSITIVE
    if name == "stop_mode":
        return choice(STOP_MODES)
    return _supervisor_rule(default)


#: the meanings of the supervisor's arguments (its docstring documents them in full)
_SAFETY_DOCS = {
    "q_min": "range of motion, lower bounds [rad]", "q_max": "range of motion, upper [rad]",
    "qd_max": "speed limits [rad/s]", "tau_max": "torque limits [N m]",
    "tau_rate_max": "torque-rate limits [N m/s]",
    "margin": "the guard stops each joint this far inside its limits [rad]",
    "brake_accel": "deceleration of the stopping-distance estimate [rad/s^2]",
    "brake_gain": "gain of the braking speed loop [1/s]",
    "std_max": "soft stop when the compensation's std exceeds it; off by default",
    "stop_time": "soft stop: torque ramp duration [s]",
    "stop_mode": "ramp to 'hold' (nominal gravity - damping) or 'zero'",
    "hold_damping": "damping of the holding torque [N m s/rad]",
    "watch_estimator": "soft stop on a non-finite estimator output too"}


def _safety_fields() -> list:
    out = [("enabled", bool, key(False, doc="run the safety supervisor (replaces "
                                              "[simulation] torque_limit)")),
           ("type", str, key(SAFETY_TYPE, choices=tuple(SUPERVISOR_TYPES),
                             doc=f"the supervisor: {SAFETY_TYPE!r} (SafetySupervisor, keys "
                                 f"below) or another of rehabgp.safety.SUPERVISOR_TYPES with "
                                 f"its arguments in [safety.<type>]"))]
    for name in inspect.signature(SafetySupervisor).parameters:
        default = argument_default(SafetySupervisor, name)
        out.append((name, object, key(source=(SafetySupervisor, name),
                                      rule=_safety_rule(name, default),
                                      doc=_SAFETY_DOCS.get(name, ""))))
    out.append(("subtables", dict, field(
        default_factory=lambda: copy.deepcopy(_SafetyBase.SUBTABLES),
        metadata={"rule": TABLE, "doc": "", "source": None, "override": False})))
    return out


class _SafetyBase(Table):
    __slots__ = ()
    TABLE: ClassVar[str] = "safety"
    #: ``[safety.<type>]``: the arguments of every other supervisor of SUPERVISOR_TYPES
    SUBTABLES: ClassVar[dict] = registry_tables("safety", SUPERVISOR_TYPES, SAFETY_TYPE)
    SUBTABLE_OWNERS: ClassVar[dict] = SUPERVISOR_TYPES
    default_rule = staticmethod(_supervisor_rule)

    def supervisor_kwargs(self) -> dict:
        """The arguments of the supervisor of ``[safety] type``: SafetySupervisor's are the
        table's own keys, another's its ``[safety.<type>]`` table (defaults in)."""
        if self.type != SAFETY_TYPE:
            return dict(self.subtables[self.type])
        return {f.name: _plain(getattr(self, f.name)) for f in fields(self)
                if f.name not in ("enabled", "type", "subtables")}


#: ``[safety]``: the safety supervisor (rehabgp.safety), off by default; its keys are the
#: supervisor's arguments, read from its signature (a new argument is a new key)
SafetyTable = dataclasses.make_dataclass("SafetyTable", _safety_fields(), bases=(_SafetyBase,),
                                         frozen=True, slots=True,
                                         namespace={"__module__": __name__})
SafetyTable.__doc__ = ("``[safety]``: the safety supervisor (rehabgp.safety), off by default; "
                       "its keys are SafetySupervisor's arguments, another supervisor's "
                       "(``type``) are in ``[safety.<type>]``")

#: the tables of an experiment file, in the documented order
TABLES: dict[str, type[Table]] = {cls.TABLE: cls for cls in (
    ExperimentTable, RobotTable, PlantTable, DynamicsTable, SimulationTable, SensorTable,
    EstimatorTable, IdentificationTable, GPTable, ControllerTable, ControlTable, LimitsTable,
    ReferenceTable, SafetyTable)}


# --- the plan -----------------------------------------------------------------------------

@dataclass(frozen=True, slots=True)
class ExperimentConfig:
    """A validated experiment configuration: one frozen table per TOML table.

    Made by :func:`load_config` / :func:`validate_config`; ``source`` names the file in error
    messages and ``base_dir`` is the folder that relative paths (code, recordings, EMG files)
    are resolved against. :meth:`to_dict` is the complete configuration in TOML form (what
    ``config.json`` holds); :meth:`with_values` a copy with some values changed, checked again.
    """

    experiment: ExperimentTable
    robot: RobotTable
    plant: PlantTable
    dynamics: DynamicsTable
    simulation: SimulationTable
    sensor: SensorTable
    estimator: EstimatorTable
    identification: IdentificationTable
    gp: GPTable
    controller: ControllerTable
    control: ControlTable
    limits: LimitsTable
    reference: ReferenceTable
    safety: Table
    source: str = "<config>"
    base_dir: str = "."

    def check(self) -> None:
        """Rules across tables (each table checked its own keys when it was parsed)."""
        where = self.source
        if self.reference.source == "emg" and self.controller.reference is not None:
            raise ConfigError(f"{where}: [reference] source = 'emg' derives the reference from "
                              f"EMG; remove [controller.reference]")
        if self.reference.source == "emg" and self.control.exercises:
            raise ConfigError(f"{where}: [reference] source = 'emg' derives the one exercise "
                              f"from EMG; remove [[control.exercises]]")
        if self.safety.enabled and self.simulation.torque_limit is not None:
            limits = ("sets the torque limits ([safety] tau_max)" if
                      self.safety.type == SAFETY_TYPE else
                      f"runs the supervisor {self.safety.type!r} in place of the torque limit")
            raise ConfigError(f"{where}: [safety] enabled = true {limits}; remove [simulation] "
                              f"torque_limit")
        comps = self.control.compensations
        gp_comps = [c for c in comps if c in GP_COMPENSATIONS]
        if gp_comps and "identification" not in self.experiment.tasks:
            raise ConfigError(f"{where}: [control] compensations includes {gp_comps}, which "
                              f"need 'identification' in [experiment] tasks")
        if "gp_online" in comps and self.gp.model != "exact":
            raise ConfigError(f"{where}: [control] compensations 'gp_online' updates the GP "
                              f"(UniversalKriging.update) and needs [gp] model = 'exact', got "
                              f"{self.gp.model!r}")

    @property
    def control_dt(self) -> float:
        """The controller's period: ``[simulation] control_dt``, or ``dt``."""
        sim = self.simulation
        return sim.dt if sim.control_dt is None else sim.control_dt

    def has(self, task: str) -> bool:
        """Whether ``[experiment] tasks`` includes ``task``."""
        return task in self.experiment.tasks

    def to_dict(self) -> dict:
        """The complete configuration (every default filled in) as TOML tables."""
        return {name: getattr(self, name).to_dict() for name in TABLES}

    def with_values(self, **tables: dict) -> ExperimentConfig:
        """A copy with the keys of ``tables`` (table name -> {key: value}) replaced, checked
        again as a file would be."""
        data = self.to_dict()
        for name, values in tables.items():
            data.setdefault(name, {}).update(values)
        return validate_config(data, self.source, self.base_dir)

    def __getitem__(self, name: str):
        # the configuration was a dict of dicts before 0.6.0
        # a read-only copy: a changed configuration is cfg.with_values(<table>={...})
        warn_deprecated(f"cfg[{name!r}]", f"cfg.{name.strip('_')}.<key> (an ExperimentConfig, "
                        f"read-only; cfg.with_values(...) for a changed copy)", "0.6.0")
        if name in ("_source", "_base_dir"):
            return getattr(self, name[1:])
        return self.to_dict()[name]


def _defaults() -> dict[str, dict]:
    return {name: cls.defaults() for name, cls in TABLES.items()}


#: table -> key -> default (None: optional, no default); derived from the tables, never restated
DEFAULTS: dict[str, dict] = _defaults()

#: (table, key) -> (constructor, argument): the default is that argument's default, so that
#: the configuration, the API and the CLI cannot disagree
CONSTRUCTOR_ARGS: dict[tuple[str, str], tuple] = {
    (name, f.name): f.metadata["source"] for name, cls in TABLES.items() for f in fields(cls)
    if f.metadata.get("source") is not None}

#: the places where an experiment deliberately departs from a constructor default (each
#: stated, with its reason, next to its key)
EXPERIMENT_OVERRIDES: dict[tuple[str, str], object] = {
    (name, f.name): DEFAULTS[name][f.name] for name, cls in TABLES.items()
    for f in fields(cls) if f.metadata.get("override")}


def _value_error(where: str, data) -> None:
    if not isinstance(data, dict):
        raise ConfigError(f"{where}: the configuration must be a table")
    unknown = sorted(set(data) - set(TABLES))
    if unknown:
        raise ConfigError(f"{where}: unknown section(s) {unknown}; allowed: "
                          f"{', '.join(TABLES)}")


def validate_config(data: dict, where: str = "<config>",
                    base_dir: str | Path = ".") -> ExperimentConfig:
    """Parse and validate the tables of a configuration into an :class:`ExperimentConfig`.

    Parameters
    ----------
    data : dict
        Parsed TOML (a missing key takes its default; ``None`` counts as missing).
    where : str
        Name of the source (file path) used in error messages.
    base_dir : path
        Folder against which relative paths (``"file.py:function"`` dynamics, recorded
        motions, EMG files) are resolved.

    Returns
    -------
    ExperimentConfig
        The complete, frozen configuration.

    Raises
    ------
    ConfigError
        Naming ``where``, the ``[table] key``, the expected value and the value found.
    """
    _value_error(where, data)
    tables = {}
    for name, cls in TABLES.items():  # a loop, not a comprehension: the warnings' stacklevel
        tables[name] = cls.parse(where, data.get(name))
    cfg = ExperimentConfig(**tables, source=str(where), base_dir=str(base_dir))
    cfg.check()
    return cfg


def as_config(cfg) -> ExperimentConfig:
    """``cfg`` as an :class:`ExperimentConfig`: itself, or (deprecated) the dict of tables
    that ``validate_config`` returned before 0.6.0, validated again."""
    if isinstance(cfg, ExperimentConfig):
        return cfg
    if not isinstance(cfg, Mapping):
        raise TypeError(f"cfg must be an ExperimentConfig (rehabgp.experiments.load_config), "
                        f"got {type(cfg).__name__}")
    warn_deprecated("a configuration as a dict", "an ExperimentConfig (load_config or "
                    "validate_config)", "0.6.0")
    data = {k: v for k, v in cfg.items() if not k.startswith("_")}
    return validate_config(data, cfg.get("_source", "<config>"), cfg.get("_base_dir", "."))


def load_config(path: str | Path) -> ExperimentConfig:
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


# --- the sweep file's tables --------------------------------------------------------------

#: where a sweep's runs execute ([sweep] backend)
SWEEP_BACKENDS = ("serial", "processes", "dask")
#: how a sweep's runs are chosen ([sweep] design)
SWEEP_DESIGNS = ("grid", "random")

@dataclass(frozen=True, slots=True)
class SweepTable(Table):
    """``[sweep]`` of a sweep file: the design and where it runs."""

    TABLE: ClassVar[str] = "sweep"
    name: str = key("sweep", doc="name of the sweep (runs are named NAME-index)")
    seed: int = key(0, doc="each run's seed derives from (seed, run index) only")
    design: str = key("grid", choices=SWEEP_DESIGNS,
                      doc="'grid': every combination of the axes; 'random': n_runs draws")
    n_runs: int = key(0, doc="random design: how many runs (each axis drawn uniformly, seeded)")
    replicates: int = key(1, doc="repeat each point (axis 'replicate'; the seeds differ)")
    backend: str = key("serial", choices=SWEEP_BACKENDS,
                       doc="'serial', 'processes' or 'dask'")
    workers: int = key(1, doc="local processes (--workers overrides; > 1 selects 'processes')")
    scheduler: str = key("", doc="Dask scheduler address (--scheduler overrides; selects "
                                 "'dask')")
    base: str = key("", doc="an experiment TOML file, relative to the sweep file")

    def check(self, where: str) -> None:
        for name, low in (("seed", 0), ("replicates", 1), ("workers", 1)):
            if getattr(self, name) < low:
                raise ConfigError(f"{where}: [sweep] {name} must be >= {low}, got "
                                  f"{getattr(self, name)}")
        if self.design == "random" and self.n_runs < 1:
            raise ConfigError(f"{where}: [sweep] design = 'random' needs n_runs >= 1")


def _range_test(v):
    ok = (isinstance(v, list | tuple) and len(v) == 2 and all(_is_number(x) for x in v)
          and 0 < v[0] <= v[1])
    return None if ok else "a range [low, high] with 0 < low <= high"


@dataclass(frozen=True, slots=True)
class PatientsTable(Table):
    """``[patients]`` of a sweep file: the axis "patient", subjects drawn (seeded) uniformly;
    every key is required."""

    TABLE: ClassVar[str] = "patients"
    count: int | None = key(None, rule=INTEGER, doc="how many subjects (>= 1)")
    body_mass: tuple | None = key(None, rule=Rule("a range [low, high]", _range_test),
                                  doc="range of the body mass [kg]")
    height: tuple | None = key(None, rule=Rule("a range [low, high]", _range_test),
                               doc="range of the height [m]; thigh and leg from Winter's "
                                   "fractions")

    def check(self, where: str) -> None:
        names = [f.name for f in fields(self)]
        if any(getattr(self, n) is None for n in names):
            given = sorted(n for n in names if getattr(self, n) is not None)
            raise ConfigError(f"{where}: [patients] needs exactly the keys "
                              f"{', '.join(names)}, got {given}")
        if self.count < 1:
            raise ConfigError(f"{where}: [patients] count must be an integer >= 1, got "
                              f"{self.count!r}")


#: the tables of a sweep file with fixed keys ([base] holds experiment tables, [grid] axes)
SWEEP_TABLES: dict[str, type[Table]] = {"sweep": SweepTable, "patients": PatientsTable}


# --- the reference of every key -----------------------------------------------------------

class KeyInfo(NamedTuple):
    """One key of a configuration file (:func:`describe_plan`)."""

    #: the TOML table, e.g. ``"simulation"`` or ``"estimator.kalman"``
    table: str
    #: the key
    key: str
    #: what a value must be, e.g. ``"a finite number > 0"`` or ``"one of 'rk4', 'euler'"``
    type: str
    #: the default in TOML form (None: optional, no default)
    default: object
    #: the key's meaning
    meaning: str
    #: ``"Class(argument)"`` whose default it takes, or None
    source: str | None
    #: the allowed strings, or None
    choices: tuple | None


def describe_plan(file: str = "experiment") -> tuple[KeyInfo, ...]:
    """Every table and key of a configuration file, in the documented order.

    Parameters
    ----------
    file : {"experiment", "sweep"}
        The experiment file (``rehabgp run``, :data:`TABLES`) or a sweep file
        (``rehabgp sweep``, :data:`SWEEP_TABLES`; its ``[base]`` holds experiment tables and
        its ``[grid]`` axes).

    Returns
    -------
    tuple of KeyInfo
        One :class:`KeyInfo` ``(table, key, type, default, meaning, source, choices)`` per key:
        the TOML table name (sub-tables dotted, ``"estimator.kalman"``), the key, what a value
        must be, its default in TOML form (None: no default), its meaning, the constructor
        argument its default comes from (``"FiniteTimeEstimator(kd)"``) or None, and the
        allowed strings or None. A table's keys are its dataclass's fields
        (:func:`dataclasses.fields`), each declared once with :func:`key`.
    """
    tables = {"experiment": TABLES, "sweep": SWEEP_TABLES}
    if file not in tables:
        raise ValueError(f"file must be 'experiment' or 'sweep', got {file!r}")
    out = []
    for name, cls in tables[file].items():
        for f in fields(cls):
            if f.name == "subtables":
                continue
            meta = f.metadata
            src = meta.get("source")
            default = cls.defaults()[f.name]
            out.append(KeyInfo(name, f.name, meta["rule"].type, default, meta["doc"],
                               None if src is None else _source_name(src),
                               meta["rule"].choices))
        for sub, keys in cls.SUBTABLES.items():
            owner = cls.SUBTABLE_OWNERS.get(sub)
            for k, default in keys.items():
                rule = cls.subtable_rule(sub, k)
                out.append(KeyInfo(f"{name}.{sub}", k, rule.type, default,
                                   f"argument {k} of {owner.__name__}" if owner else "",
                                   _source_name((owner, k)) if owner else None, rule.choices))
    return tuple(out)


def _source_name(src: tuple) -> str:
    fn, arg = src
    return f"{getattr(fn, '__qualname__', fn)}({arg})"


#: (table, key) -> the allowed strings, for the keys that have them (from :func:`describe_plan`)
CHOICES: dict[tuple[str, str], tuple] = {(k.table, k.key): k.choices for k in describe_plan()
                                         if k.choices is not None}
