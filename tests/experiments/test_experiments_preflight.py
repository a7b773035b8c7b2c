"""The validation phase: values that only constructors or combinations of keys reject are
refused before anything runs or is written, naming the file, ``[section] key``, what is expected
and what was found."""

from __future__ import annotations

import warnings
from pathlib import Path

import pytest

from rehabgp._errors import UserCodeError
from rehabgp.cli import main
from rehabgp.experiments import ConfigError, load_config
from rehabgp.experiments.preflight import check_experiment

FAST = "[simulation]\ndt = 1e-3\ncontrol_dt = 1e-3\n[identification]\nT = 3.0\n"

# TOML -> fragments of the one-line message (besides the file name)
REFUSED = {
    "k1_negative": ("[controller]\nk1 = -30\n", ["[controller] k1 must be > 0", "-30"]),
    "seed_negative": ("[experiment]\nseed = -1\n", ["[experiment] seed must be >= 0", "-1"]),
    "mass_scale": ("[plant]\nmass_scale = -2.0\n", ["[plant] mass_scale must be > 0", "-2.0"]),
    "robot_param": ("[robot.params]\nm1 = -1.0\n", ["[robot.params] m1", "-1"]),
    "omega_bounds": ("[gp]\nomega_bounds = [0.0, 1.0]\n",
                     ["[gp] omega_bounds[0] must be > 0", "0.0"]),
    "omega_bounds_order": ("[gp]\nomega_bounds = [5.0, 1.0]\n",
                           ["[gp] omega_bounds must satisfy low <= high", "(5.0, 1.0)"]),
    "n_restarts": ("[gp]\nn_restarts = -1\n", ["[gp] n_restarts must be >= 0", "-1"]),
    "power_even": ("[estimator]\npower = [2, 5]\n", ["[estimator] power[0] (p0)", "odd", "2"]),
    "sample_rate": ("[identification]\nsample_rate = 3.0\n",
                    ["[identification] sample_rate", "3.0 Hz", "divide", "10000 Hz"]),
    "control_dt_multiple": ("[simulation]\ndt = 1e-4\ncontrol_dt = 1.5e-4\n",
                            ["[simulation] control_dt must be a whole multiple of "
                             "[simulation] dt = 0.0001", "0.00015"]),
    "kd_euler": ("[simulation]\ncontrol_dt = 0.01\n[estimator]\nkd = 250.0\n",
                 ["[estimator] kd x [simulation] control_dt = 250.0 x 0.01 = 2.5", "< 1",
                  "psi+ = psi (1 - kd dt)"]),
    "nu_absurd": ("[estimator]\nnu = 1e9\n", ["[estimator] nu = 1000000000.0",
                                              "rad/s per tick", "50 rad/s"]),
    "T_huge": ("[identification]\nT = 1e308\n",
               ["[identification] T = 1e+308 at [simulation] dt = 0.0001",
                "more than 1e308 integration steps", "cap of 2e+09", "[limits] max_steps"]),
    "steps_cap_from_config": ("[limits]\nmax_steps = 1000\n",
                              ["[identification] T = 40.0", "4e+05 integration steps",
                               "cap of 1e+03"]),
    "log_memory": ("[identification]\nlog_every = 1\n[limits]\nmax_log_bytes = 1e6\n",
                   ["0.0715 GiB", "24 columns x 8 B", "cap of 0.000931 GiB",
                    "[limits] max_log_bytes"]),
    "too_few_samples": ("[simulation]\ndt = 1e-3\n[identification]\nT = 0.3\n",
                        ["[identification] T = 0.3", "too few to train on"]),
    "metric_start": ("[experiment]\ntasks = ['control']\n[control]\nT = 1.0\n"
                     "compensations = ['none']\nmetric_start = 2.0\n",
                     ["[control] metric_start must be < [control] T = 1.0", "2.0"]),
    "q0_outside": ("[simulation]\nq0 = [10.0, 0.0]\n", ["[simulation] q0 = [10.0, 0.0]",
                                                       "joint limits"]),
    "scenario_option": ("[dynamics]\nname = 'friction'\n[dynamics.options]\nviscous = [-1, 0]\n",
                        ["[dynamics] options for scenario 'friction'", "viscous"]),
    "unknown_scenario": ("[dynamics]\nname = 'eq99'\n", ["[dynamics] unknown dynamics 'eq99'"]),
    "outside_relative": ("[dynamics]\nname = '../../x.py:h'\n",
                         ["[dynamics] name = '../../x.py:h'", "outside the configuration's "
                          "folder", "--allow-code-outside-config"]),
    "outside_absolute": ("[dynamics]\nname = '/tmp/x.py:h'\n",
                         ["[dynamics] name = '/tmp/x.py:h'", "--allow-code-outside-config"]),
    "import_by_name": ("[dynamics]\nname = 'json:loads'\n",
                       ["[dynamics] name = 'json:loads'", "--allow-import"]),
    "nugget_negative": ("[gp]\nnugget = -1.0\n", ["[gp] nugget must be 'estimate' or a number "
                                                  ">= 0", "-1.0"]),
    "control_dt_zero": ("[simulation]\ncontrol_dt = 0.0\n",
                        ["[simulation] control_dt must be a finite number > 0", "0.0"]),
}


def _config(tmp_path: Path, text: str, name: str = "bad.toml") -> Path:
    path = tmp_path / name
    path.write_text(text)
    return path


@pytest.mark.parametrize("case", sorted(REFUSED))
def test_refused_before_running(tmp_path, case):
    text, fragments = REFUSED[case]
    path = _config(tmp_path, text)
    with pytest.raises(ConfigError) as info:
        check_experiment(load_config(path))
    msg = str(info.value)
    assert msg.startswith(f"{path}: "), msg
    for frag in fragments:
        assert frag in msg, (case, frag, msg)
    assert "\n" not in msg


@pytest.mark.parametrize("case", ["k1_negative", "T_huge", "outside_relative", "kd_euler"])
def test_cli_refuses_with_one_line_and_writes_nothing(tmp_path, capsys, case):
    text, fragments = REFUSED[case]
    path = _config(tmp_path, text)
    out = tmp_path / "out"
    assert main(["run", str(path), "--out", str(out), "--quiet"]) == 2
    err = capsys.readouterr().err.splitlines()
    assert len(err) == 1 and err[0].startswith(f"rehabgp: error: {path}: ")
    assert all(f in err[0] for f in fragments)
    assert sorted(p.name for p in tmp_path.iterdir()) == ["bad.toml"]  # no out, no lock, no tmp


def test_kd_dt_between_1_and_2_is_warned(tmp_path):
    path = _config(tmp_path, FAST + "[estimator]\nkd = 1500.0\n")
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        check_experiment(load_config(path))
    msgs = [str(w.message) for w in caught]
    assert any("kd x [simulation] control_dt = 1.5 >= 1" in m for m in msgs), msgs


def test_cli_step_cap_can_be_raised(tmp_path):
    path = _config(tmp_path, "[limits]\nmax_steps = 1000\n")
    cfg = load_config(path)
    with pytest.raises(ConfigError, match="cap of 1e"):
        check_experiment(cfg)
    check_experiment(cfg, max_steps=1e6)  # the CLI's --max-steps overrides the key


def test_code_outside_and_import_need_their_flags(tmp_path, capsys):
    (tmp_path / "shared.py").write_text("def h(t, q, qd):\n    return [0.1, 0.2]\n")
    cfgdir = tmp_path / "cfgs"
    cfgdir.mkdir()
    path = _config(cfgdir, FAST + "[dynamics]\nname = '../shared.py:h'\n")
    assert main(["run", str(path), "--out", str(tmp_path / "o1"), "--quiet"]) == 2
    assert "--allow-code-outside-config" in capsys.readouterr().err
    assert main(["run", str(path), "--out", str(tmp_path / "o1"), "--quiet",
                 "--allow-code-outside-config"]) == 0
    mod = _config(cfgdir, FAST + "[dynamics]\nname = 'rehabgp_test_shared_mod:h'\n", "m.toml")
    (tmp_path / "rehabgp_test_shared_mod.py").write_text("def h(t, q, qd):\n    return [0, 0]\n")
    with pytest.MonkeyPatch.context() as mp:
        mp.syspath_prepend(str(tmp_path))
        assert main(["run", str(mod), "--out", str(tmp_path / "o2"), "--quiet"]) == 2
        assert "--allow-import" in capsys.readouterr().err
        assert main(["run", str(mod), "--out", str(tmp_path / "o2"), "--quiet",
                     "--allow-import"]) == 0


def test_user_function_failing_at_first_call_is_exit_3(tmp_path, capsys):
    (tmp_path / "dyn.py").write_text("def h(t, q, qd):\n    return {}['missing']\n")
    path = _config(tmp_path, FAST + "[dynamics]\nname = 'dyn.py:h'\n")
    with pytest.raises(UserCodeError, match=r"dyn.py:h at t = 0 s: raised KeyError"):
        check_experiment(load_config(path))
    assert main(["run", str(path), "--out", str(tmp_path / "out"), "--quiet"]) == 3
    err = capsys.readouterr().err.splitlines()
    assert len(err) == 1 and err[0].startswith("rehabgp: error in your function dyn.py:h ")
    assert "dyn.py:h" in err[0] and "--debug" in err[0]
    assert not (tmp_path / "out").exists()


def test_user_function_with_a_wrong_shape_is_named(tmp_path):
    (tmp_path / "dyn.py").write_text("def h(t, q, qd):\n    return [1.0, 2.0, 3.0]\n")
    path = _config(tmp_path, FAST + "[dynamics]\nname = 'dyn.py:h'\n")
    with pytest.raises(UserCodeError, match=r"dyn.py:h at t = 0 s: returned shape \(3,\)"):
        check_experiment(load_config(path))


def test_user_function_failing_mid_run_names_it_and_the_time(tmp_path, capsys):
    (tmp_path / "dyn.py").write_text(
        "def h(t, q, qd):\n"
        "    if t > 1.5:\n"
        "        raise ZeroDivisionError('late')\n"
        "    return [0.0, 0.0]\n")
    path = _config(tmp_path, FAST + "[dynamics]\nname = 'dyn.py:h'\n")
    assert main(["run", str(path), "--out", str(tmp_path / "out"), "--quiet"]) == 3
    err = capsys.readouterr().err.splitlines()
    assert len(err) == 1, err
    assert "error in your function dyn.py:h at t = 1.50" in err[0]
    assert "raised ZeroDivisionError: late" in err[0]
    assert not (tmp_path / "out").exists()
    assert [p.name for p in tmp_path.iterdir() if p.name.startswith(".")] == []
