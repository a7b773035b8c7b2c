"""Issue 20, points 2-3: a divergence names its phase (identification pass k, exercise,
compensation) and time, in the message and in the partial metrics of the run; the
identification passes report what they covered."""

from __future__ import annotations

import json
import pickle

import numpy as np
import pytest

import rehabgp as rg
from rehabgp.experiments import validate_config
from rehabgp.experiments.runner import run_experiment

#: a knee that a strong positive feedback throws past the joint limits once it moves
_SOURCE = """import numba
import numpy as np


@numba.njit
def runaway(t, q, qd):
    return np.array([0.0, 400.0 * q[1] if t > 0.5 else 0.0])
"""


def test_in_phase_names_the_phase_and_keeps_the_class():
    with pytest.raises(rg.SimulationDiverged) as info:
        rg.simulate(2.0, dt=1e-4, control_dt=1e-3, q0=[0.0, 0.1], dynamics="friction",
                    joint_limits=rg.sim.JointLimits(q_min=(-0.2, -0.2), q_max=(0.2, 0.2)))
    named = info.value.in_phase({"phase": "identification", "pass": 2, "passes": 2,
                                 "compensation": "gp_confident"})
    assert isinstance(named, rg.SimulationDiverged)
    assert str(named).startswith("identification pass 2 of 2, compensation 'gp_confident': "
                                 "simulation diverged at t = ")
    assert named.phase == {"phase": "identification", "pass": 2, "passes": 2,
                           "compensation": "gp_confident", "time": info.value.time}
    assert named.in_phase({"phase": "control"}) is named  # the innermost phase names it
    again = pickle.loads(pickle.dumps(named))  # it crosses worker processes
    assert again.phase == named.phase and str(again) == str(named)


def test_a_diverging_exercise_names_itself_and_writes_partial_metrics(tmp_path):
    (tmp_path / "runaway.py").write_text(_SOURCE)
    cfg = validate_config({
        "experiment": {"name": "runaway", "tasks": ["control"]},
        "dynamics": {"name": "runaway.py:runaway"},
        "simulation": {"dt": 1e-4, "control_dt": 1e-3},
        "control": {"T": 2.0, "metric_start": 0.5, "compensations": ["none"], "exercises": [
            {"name": "calm", "amplitude": [0.0, 0.0], "omega": [1.0, 1.0]},
            {"name": "swing", "amplitude": [0.1, 0.3], "omega": [2.0, 2.0]}]},
        "controller": {"k1": 30.0, "k2": 10.0},
    }, where="runaway.toml", base_dir=tmp_path)
    out = tmp_path / "out"
    with pytest.raises(rg.SimulationDiverged) as info:
        run_experiment(cfg, out, quiet=True, print_summary=False, allow_import=True)
    msg = str(info.value)
    assert msg.startswith("control exercise 'calm', compensation 'none': simulation "
                          "diverged at t = ") or msg.startswith(
        "control exercise 'swing', compensation 'none': simulation diverged at t = ")
    partial = tmp_path / "out.partial-metrics.json"
    assert str(partial) in msg and not out.exists()  # the output folder is not written
    failure = json.loads(partial.read_text())["failure"]
    assert failure["phase"] == "control" and failure["compensation"] == "none"
    assert failure["exercise"] in ("calm", "swing")
    assert 0.5 < failure["time"] <= 2.0 and failure["message"] in msg


def test_identification_passes_report_what_they_covered(tmp_path):
    """passes = 2 on a constant offset that the uncompensated pass tracks badly: each pass in
    the metrics with its tracking, the visited states and the share of the envelope, the
    second one guarded; the bad pass warns."""
    from rehabgp.experiments.pipeline import run_identification

    (tmp_path / "offset.py").write_text(
        "import numba\nimport numpy as np\n\n\n@numba.njit\ndef offset(t, q, qd):\n"
        "    return np.array([6.0 - 2.0 * qd[0], -9.0 - 1.0 * qd[1]])\n")
    cfg = validate_config({
        "experiment": {"name": "offset", "tasks": ["identification"]},
        "dynamics": {"name": "offset.py:offset"},
        "simulation": {"dt": 1e-4, "control_dt": 1e-3},
        "estimator": {"nu": 40.0},
        "identification": {"T": 6.0, "excitation": "designed", "passes": 2,
                           "sample_rate": 10.0, "target": "corrected",
                           "features": ["q1", "q2", "qd1", "qd2"],
                           "envelope": {"q_max": [0.2, 0.2], "qd_max": [1.0, 1.0],
                                        "period": 6.0, "n_tones": 3}},
        "gp": {"trend": "linear", "n_restarts": 0},
    }, where="offset.toml", base_dir=tmp_path)
    with pytest.warns(RuntimeWarning, match="identification pass 1: .*tracked the excitation"):
        ident = run_identification(cfg)
    p1, p2 = ident.metrics["identification"]["passes"]
    assert p1["compensation"] == "none" and p2["compensation"] == "gp_confident"
    assert not p1["tracked"] and np.all(np.array(p1["rms_tracking_error"]) > 0.1)
    # the offset h / k1 (0.2 and 0.3 rad) pushed pass 1 off the envelope; pass 2 tracks
    assert np.all(np.array(p2["rms_tracking_error"]) < 0.5 * np.array(p1["rms_tracking_error"]))
    assert min(p1["envelope_share_q"]) < min(p2["envelope_share_q"])
    assert set(p2["guard"]) == {"outside_fraction", "backoff_fraction", "weight_mean"}
