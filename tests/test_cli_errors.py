"""The CLI's error taxonomy walked with a table of bad inputs (issue 24): the user's input is
exit 2 naming the file, table, key, row or option; the user's code exit 3 "error in your
function F"; the environment exit 3, named; nothing is written by a refused command. Every case
is refused in the validation phase, before any simulation (well under a second each)."""

from __future__ import annotations

import math
import os

import pytest

from cli_configs import TINY_RUN as BASE
from rehabgp.cli import main

SWEEP = """[sweep]
name = "s"
{sweep}
[grid]
noise_qd = [0.0]
[base.experiment]
tasks = ["identification"]
[base.identification]
T = 1.5
{base}
"""


def _recording(bad: str = "") -> str:
    """3 s of a slow sinusoid at 1 kHz, torques of a few N m; ``bad`` replaces row 7."""
    rows = [f"{i * 1e-3:.3f},{0.01 * math.sin(i * 1e-3):.6g},0.02,"
            f"{1.0 + math.sin(i * 0.01):.6g},{0.5 * math.cos(i * 0.01):.6g}" for i in range(3000)]
    if bad:
        rows[7] = bad
    return "t,q1,q2,tau1,tau2\n" + "\n".join(rows) + "\n"


def _fifo(path):
    os.mkfifo(path)


#: name -> (files to write {name: text or a callable of the path}, argv, exit code, message)
CASES = {
    "option out of range": ({}, ["simulate", "--log-every", "0"], 2,
                            "--log-every must be >= 1, got 0"),
    "step cap": ({}, ["simulate", "--max-steps", "10"], 2, "raise it with --max-steps"),
    "missing config": ({}, ["run", "nope.toml"], 2, "nope.toml: no such configuration file"),
    "config is a folder": ({"c.toml/x": ""}, ["run", "c.toml"], 2,
                           "c.toml is a folder, not a configuration file"),
    "config is a FIFO": ({"c.toml": _fifo}, ["run", "c.toml"], 2, "is not a regular file"),
    "log_every 0": ({"c.toml": BASE.replace("T = 1.5", "T = 1.5\nlog_every = 0")},
                    ["run", "c.toml"], 2, "c.toml: [identification] log_every must be >= 1"),
    "implausible robot": ({"c.toml": BASE + "[robot.params]\nm1 = 1e300\n"}, ["run", "c.toml"],
                          2, "m1 must be at most 1000"),
    "user code raises": ({"c.toml": BASE + '[dynamics]\nname = "d.py:h"\n',
                          "d.py": "def h(t, q, qd):\n    return 1 / 0\n"}, ["run", "c.toml"], 3,
                         "error in your function d.py:h at t = 0 s: raised ZeroDivisionError"),
    "user code exits on import": ({"c.toml": BASE + '[dynamics]\nname = "d.py:h"\n',
                                   "d.py": "raise SystemExit(0)\n"}, ["run", "c.toml"], 3,
                                  "error in your function d.py:h while importing"),
    "user code wrong shape": ({"c.toml": BASE + '[dynamics]\nname = "d.py:h"\n',
                               "d.py": "def h(t, q, qd):\n    return [1.0]\n"}, ["run", "c.toml"],
                              3, "returned shape (1,)"),
    "recording is a folder": ({"c.toml": BASE, "rec/x.txt": ""},
                              ["identify", "rec", "--config", "c.toml"], 2,
                              "rec is a folder but not a ROS 2 bag"),
    "recording is a FIFO": ({"c.toml": BASE, "rec.csv": _fifo},
                            ["identify", "rec.csv", "--config", "c.toml"], 2,
                            "is not a regular file"),
    "recording cell over 128 kB": ({"c.toml": BASE,
                                    "rec.csv": _recording('0.007,"' + "1" * 200_000 + '",0,1,1')},
                                   ["identify", "rec.csv", "--config", "c.toml"], 2,
                                   "data row 7 (line 9) is not a CSV row of numbers"),
    "recording torque 1e300": ({"c.toml": BASE, "rec.csv": _recording("0.007,0,0.02,1e300,0")},
                               ["identify", "rec.csv", "--config", "c.toml"], 2,
                               "torque of joint 1 reaches 1e+300 N m at t = 0.007 s"),
    "recording column missing": ({"c.toml": BASE + '[recording]\nq1 = "angle1"\n',
                                  "rec.csv": _recording()},
                                 ["identify", "rec.csv", "--config", "c.toml"], 2,
                                 "column(s) not found: q1 = 'angle1'"),
    "sweep code outside": ({"s.toml": SWEEP.format(sweep="", base='[base.dynamics]\n'
                                                   'name = "../x.py:h"')},
                           ["sweep", "s.toml"], 2, "a sweep runs only code in its own folder"),
    "sweep bad scheduler": ({"s.toml": SWEEP.format(sweep="", base="")},
                            ["sweep", "s.toml", "--scheduler", "not an address"], 2,
                            "'not an address' is not a scheduler address"),
    "sweep dead scheduler": ({"s.toml": SWEEP.format(sweep="", base="")},
                             ["sweep", "s.toml", "--scheduler", "tcp://127.0.0.1:1"], 3,
                             "environment error: the Dask scheduler at tcp://127.0.0.1:1 does "
                             "not answer"),
    "sweep unknown key": ({"s.toml": SWEEP.format(sweep="runs = 3", base="")},
                          ["sweep", "s.toml"], 2, "[sweep] unknown key(s) ['runs']"),
    "out is a file": ({"o": "mine"}, ["simulate"], 2, "--out o exists and is not a folder"),
}


@pytest.mark.parametrize("name", sorted(CASES))
def test_bad_input_exit_code_and_message(tmp_path, monkeypatch, capsys, name):
    files, argv, code, message = CASES[name]
    if "--scheduler" in argv:
        pytest.importorskip("distributed")
        monkeypatch.setattr("rehabgp.sweep.core.CONNECT_TIMEOUT", 0.5)
    monkeypatch.chdir(tmp_path)
    for rel, text in files.items():
        path = tmp_path / rel
        path.parent.mkdir(parents=True, exist_ok=True)
        text(path) if callable(text) else path.write_text(text)
    before = sorted(p.name for p in tmp_path.iterdir())
    got = main([*argv, "--out", "o", "--quiet"])
    err = [ln for ln in capsys.readouterr().err.splitlines()
           if not ln.startswith("rehabgp: warning:")]
    assert got == code, err
    assert len(err) == 1 and message in err[0], err
    assert "internal error" not in err[0]
    assert sorted(p.name for p in tmp_path.iterdir()) == before  # nothing written
