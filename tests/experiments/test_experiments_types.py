"""Types selected from a configuration: a supervisor of SUPERVISOR_TYPES (``[safety] type``)
and a compensation's arguments (``[control.<name>]``).

The configuration derives its ``[safety.<type>]`` tables from the registry when
:mod:`rehabgp.experiments.config` is imported, so a new supervisor is registered in a fresh
process before that import: the module written to a temporary folder and the two lines of
``rehabgp/safety/__init__.py`` (the import and the registry entry) run there, as in the
measurement of docs/architecture.md ("Adding a built-in").
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
import textwrap

import pytest

from rehabgp.experiments import validate_config
from rehabgp.experiments.config import ConfigError
from rehabgp.experiments.preflight import check_experiment
from rehabgp.safety import SAFETY_TYPE, SUPERVISOR_TYPES, SafetySupervisor

TOY = '''
import numpy as np
from numba import njit

from rehabgp._validation import check_real
from rehabgp.core.components import Supervisor


@njit(cache=True)
def toy_filter(t, y, tc1, tc2, est, c, p, s):
    tau1 = min(max(p[0] * tc1, -p[1]), p[1])
    tau2 = min(max(p[0] * tc2, -p[1]), p[1])
    return tau1, tau2, 1 if (tau1 != p[0] * tc1 or tau2 != p[0] * tc2) else 0


class ToySupervisor(Supervisor):
    """Scales the command by ``scale``, then clips it to ``limit`` N m."""

    def __init__(self, scale: float = 1.0, limit: float = 50.0) -> None:
        self.scale = check_real("scale", scale, low=0.0)
        self.limit = check_real("limit", limit, low=0.0, low_inclusive=False)

    def kernels(self):
        return {"filter": toy_filter}

    def params(self, ctx):
        return np.array([self.scale, self.limit])
'''

RUN = '''
import json, sys
import numpy as np
import rehabgp.safety
from toy_supervisor import ToySupervisor                   # the two lines of
rehabgp.safety.SUPERVISOR_TYPES["toy"] = ToySupervisor     # rehabgp/safety/__init__.py

import rehabgp as rg
from rehabgp.control import FeedbackLinearization
from rehabgp.experiments import validate_config
from rehabgp.experiments.config import DEFAULTS, ConfigError
from rehabgp.experiments.preflight import check_experiment

cfg = validate_config({
    "experiment": {"tasks": ["control"]}, "simulation": {"dt": 1e-3},
    "control": {"T": 0.5, "metric_start": 0.1, "compensations": ["none"]},
    "safety": {"enabled": True, "type": "toy", "toy": {"limit": 3.0}}})
setup = check_experiment(cfg)
sup = setup.sim_kwargs["supervisor"]
res = rg.simulate(0.5, controller=FeedbackLinearization(), **setup.sim_kwargs)
errors = []
for toy in ({"limit": -1.0}, {"limit": "x"}, {"gain": 1.0}):
    try:
        check_experiment(validate_config({"safety": {"enabled": True, "type": "toy",
                                                     "toy": toy}}))
    except ConfigError as exc:
        errors.append(str(exc))
json.dump({"type": type(sup).__name__, "scale": sup.scale, "limit": sup.limit,
           "defaults": DEFAULTS["safety"]["toy"], "max_tau": float(np.abs(res.tau).max()),
           "max_cmd": float(np.abs(res.tau_cmd).max()),
           "flagged": int(np.count_nonzero(res.flag)), "errors": errors}, sys.stdout)
'''


def test_a_new_supervisor_runs_from_its_configuration_table(tmp_path):
    (tmp_path / "toy_supervisor.py").write_text(TOY)
    proc = subprocess.run([sys.executable, "-c", textwrap.dedent(RUN)], cwd=tmp_path,
                          capture_output=True, text=True, timeout=600,
                          env={**os.environ, "PYTHONPATH": str(tmp_path)})
    assert proc.returncode == 0, proc.stderr
    out = json.loads(proc.stdout)
    assert out["type"] == "ToySupervisor"
    # the table's defaults are the constructor's; the given key overrides its own only
    assert out["defaults"] == {"scale": 1.0, "limit": 50.0}
    assert (out["scale"], out["limit"]) == (1.0, 3.0)
    # the toy's kernel ran: the command exceeds the limit, the applied torque does not
    assert out["max_cmd"] > 3.0
    assert out["max_tau"] == 3.0
    assert out["flagged"] > 0
    neg, kind, unknown = out["errors"]
    assert "[safety.toy] limit must be > 0" in neg
    assert "[safety.toy] limit must be a number" in kind
    assert "[safety.toy] unknown key(s) ['gain']" in unknown


def test_the_default_type_is_the_safety_supervisor_from_its_own_keys():
    assert SUPERVISOR_TYPES[SAFETY_TYPE] is SafetySupervisor
    cfg = validate_config({"safety": {"enabled": True, "tau_max": 30.0}})
    assert cfg.safety.type == SAFETY_TYPE
    sup = check_experiment(cfg).sim_kwargs["supervisor"]
    assert isinstance(sup, SafetySupervisor)
    assert sup.tau_max.tolist() == [30.0, 30.0]
    with pytest.raises(ConfigError, match=r"\[safety\] type must be one of 'safety'"):
        validate_config({"safety": {"enabled": True, "type": "nope"}})
    with pytest.raises(ConfigError, match=r"\[safety\] unknown key\(s\) \['toy'\]"):
        validate_config({"safety": {"toy": {"limit": 1.0}}})


def test_a_compensation_takes_its_arguments_from_its_control_table():
    """``[control.<name>]``: a compensation without a GP takes its constructor's arguments
    (the oracle's ``lead``), checked by the constructor before anything runs."""
    from rehabgp.control import OracleCompensation, make_compensation
    from rehabgp.experiments.config import DEFAULTS, OPTION_COMPENSATIONS

    assert OPTION_COMPENSATIONS == {"oracle": OracleCompensation}
    assert DEFAULTS["control"]["oracle"] == {"lead": 1.5}
    base = {"experiment": {"tasks": ["control"]}}
    cfg = validate_config({**base, "control": {"compensations": ["none", "oracle"],
                                               "oracle": {"lead": 0.0}}})
    assert cfg.control.options("oracle") == {"lead": 0.0}
    assert cfg.control.options("none") == {}
    assert make_compensation("oracle", **cfg.control.options("oracle")).lead == 0.0
    check_experiment(cfg)
    with pytest.raises(ConfigError, match=r"\[control\.oracle\] lead must be >= 0"):
        check_experiment(validate_config({**base, "control": {"compensations": ["oracle"],
                                                              "oracle": {"lead": -1.0}}}))
    with pytest.raises(ConfigError, match=r"\[control\.oracle\] unknown key\(s\) \['gain'\]"):
        validate_config({"control": {"oracle": {"gain": 1.0}}})
    with pytest.raises(TypeError, match="compensation 'none' takes no options"):
        make_compensation("none", lead=1.0)
