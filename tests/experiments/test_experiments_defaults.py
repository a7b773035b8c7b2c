"""One source of defaults: the documented complete configuration (the site's configuration
reference) equals ``DEFAULTS``, every
default that maps to a constructor argument is that argument's default, the allowed values are
the modules' constants, and the CLI takes its defaults from the same constructors."""

from __future__ import annotations

import re
import tomllib
from pathlib import Path

import pytest

from rehabgp import SCENARIOS
from rehabgp._defaults import argument_default
from rehabgp.cli import CLI_OVERRIDES, SIMULATE_DEFAULTS, build_parser
from rehabgp.control import COMPENSATIONS, FeedbackLinearization
from rehabgp.control.compensation import RENAMED_COMPENSATIONS
from rehabgp.estimators.fte import VARIANTS
from rehabgp.estimators.sampling import FEATURES
from rehabgp.experiments import load_config, validate_config
from rehabgp.experiments.config import (
    CONSTRUCTOR_ARGS,
    DEFAULTS,
    EXPERIMENT_OVERRIDES,
    describe_plan,
)
from rehabgp.experiments.runner import EXAMPLES, example_config_path
from rehabgp.gp.trend import TREND_CODES
from rehabgp.sim import Sensor, simulate
from rehabgp.sim.plants import METHODS

CONFIG_PAGE = Path(__file__).parents[2] / "docs" / "reference" / "configuration.md"


def _documented_config() -> str:
    text = CONFIG_PAGE.read_text()
    section = text[text.index("## The complete configuration"):]
    return re.search(r"```toml\n(.*?)```", section, re.S).group(1)


def test_readme_complete_example_equals_defaults():
    block = _documented_config()
    documented = tomllib.loads(block)
    expected = {s: {k: v for k, v in keys.items() if v is not None}
                for s, keys in DEFAULTS.items()}
    assert documented == expected
    # keys without a default are shown commented out, in their section
    for section, keys in DEFAULTS.items():
        body = block.split(f"[{section}]", 1)[1]
        for key, value in keys.items():
            if value is None:
                assert re.search(rf"^# (\[{section}\.)?{key}\b", body, re.M), (section, key)


def test_constructor_defaults_are_not_restated():
    for (section, key), (fn, arg) in CONSTRUCTOR_ARGS.items():
        default = argument_default(fn, arg)
        if (section, key) in EXPERIMENT_OVERRIDES:
            # an override is there because it differs; a stale one would hide a change
            assert DEFAULTS[section][key] != default, (section, key)
        else:
            assert DEFAULTS[section][key] == default, (section, key)
    # every override documents an existing key
    for section, key in EXPERIMENT_OVERRIDES:
        assert key in DEFAULTS[section]


def test_choices_are_the_modules_constants():
    choices = {(k.table, k.key): k.choices for k in describe_plan()}
    assert choices["simulation", "integrator"] == METHODS
    assert choices["estimator", "variant"] == VARIANTS
    assert choices["control", "compensations"] == tuple(COMPENSATIONS)
    assert set(choices["gp", "trend"]) == set(TREND_CODES)
    assert set(choices["identification", "features"]) == set(FEATURES)
    assert DEFAULTS["control"]["compensations"] == list(COMPENSATIONS)


def test_describe_plan_enumerates_every_key_once():
    """The configuration reference (describe_plan) lists exactly the keys of DEFAULTS, with
    their defaults, and names the constructor argument of every derived default."""
    listed = describe_plan()
    assert len({(k.table, k.key) for k in listed}) == len(listed)
    flat = {}
    for table, keys in DEFAULTS.items():
        for key, value in keys.items():
            if isinstance(value, dict) and f"{table}.{key}" in {k.table for k in listed}:
                flat.update({(f"{table}.{key}", k): v for k, v in value.items()})
            else:
                flat[table, key] = value
    assert {(k.table, k.key): k.default for k in listed} == flat
    for (table, key), (fn, arg) in CONSTRUCTOR_ARGS.items():
        info = next(k for k in listed if (k.table, k.key) == (table, key))
        assert info.source == f"{fn.__qualname__}({arg})"
    assert all(k.meaning for k in listed if "." not in k.table), "a key without a meaning"
    sweep = {(k.table, k.key) for k in describe_plan("sweep")}
    assert ("sweep", "backend") in sweep and ("patients", "height") in sweep


def _simulate_parser():
    sub = build_parser()._subparsers._group_actions[0].choices
    return sub["simulate"]


def test_cli_defaults_come_from_the_constructors():
    owners = {"simulate": simulate, "Sensor": Sensor,
              "FeedbackLinearization": FeedbackLinearization}
    actions = {a.dest: a for a in _simulate_parser()._actions}
    for dest, (owner, arg) in SIMULATE_DEFAULTS.items():
        assert actions[dest].default == argument_default(owners[owner], arg), dest
    for dest, value in CLI_OVERRIDES.items():
        assert actions[dest].default == value
    assert tuple(actions["method"].choices) == METHODS
    # every compensation without a GP, and the old spellings still accepted (deprecated)
    assert tuple(actions["compensation"].choices) == tuple(
        c for c in COMPENSATIONS if c != "gp") + tuple(RENAMED_COMPENSATIONS)
    assert sorted(actions["dynamics"].choices) == sorted(SCENARIOS)
    # the config's [simulation] defaults and the CLI's agree where both exist
    for key, (section, name) in {"dt": ("simulation", "dt"),
                                 "control_dt": ("simulation", "control_dt"),
                                 "method": ("simulation", "integrator"),
                                 "torque_limit": ("simulation", "torque_limit"),
                                 "seed": ("experiment", "seed")}.items():
        assert actions[key].default == DEFAULTS[section][name], key


@pytest.mark.parametrize("name", EXAMPLES)
def test_shipped_examples_do_not_lean_on_changed_defaults(name):
    """The examples spell out every value whose default is derived or overridden, so that
    deriving the defaults cannot change their metrics."""
    cfg = load_config(example_config_path(name))
    text = example_config_path(name).read_text()
    for key in ("n_restarts", "sample_rate", "control_dt", "dt", "kd", "nu", "eps", "power",
                "trend", "nugget", "normalize", "k1", "k2"):
        assert re.search(rf"^{key} = ", text, re.M), (name, key)
    if name.startswith("example"):  # the paper's examples
        assert cfg.gp.n_restarts == 2 and cfg.identification.sample_rate == 10.0


def test_empty_configuration_is_the_defaults():
    assert validate_config({}).to_dict() == DEFAULTS
