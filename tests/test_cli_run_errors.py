"""Errors found while a command runs, reported by the CLI's taxonomy (cli.py): the user's code
failing mid-run is the user's error (exit 3, "error in your function F at t = ..."), never an
"internal error"; an estimator that cannot run at the recording's period is refused by
``identify`` with the message ``run`` gives at the configured period (exit 2)."""

from __future__ import annotations

import math

from cli_configs import TINY_RUN as RUN
from rehabgp.cli import main


def test_a_user_h_raising_mid_run_is_the_users_error(tmp_path, capsys):
    (tmp_path / "d.py").write_text("def h(t, q, qd):\n    if t > 0.5:\n"
                                   "        raise ValueError('boom')\n    return [0.0, 0.0]\n")
    (tmp_path / "c.toml").write_text(RUN + '[dynamics]\nname = "d.py:h"\n')
    code = main(["run", str(tmp_path / "c.toml"), "--out", str(tmp_path / "o"), "--quiet"])
    err = [line for line in capsys.readouterr().err.splitlines()
           if not line.startswith("rehabgp: warning:")]
    assert code == 3, err
    assert len(err) == 1 and err[0].startswith("rehabgp: error in your function d.py:h at "
                                               "t = 0.50"), err
    assert "raised ValueError: boom" in err[0]
    assert "internal error" not in err[0] and "UserCodeError" not in err[0]
    assert not (tmp_path / "o").exists()


NDOB = """[estimator]
type = "ndob"
[estimator.ndob]
gain = 3000.0
"""
# the same check and message in both commands; each names the period as its input spells it
# (run: "[simulation] control_dt", identify: the recording's "control_dt")
DIVERGE = ("control_dt = 3: the discretised error dynamics of DisturbanceObserver "
           "diverge (spectral radius 2 >= 1); lower gain or ")


def test_an_unstable_observer_is_refused_by_run_and_identify_alike(tmp_path, capsys):
    # run: gain 3000 at control_dt = 1 ms
    (tmp_path / "run.toml").write_text(RUN + NDOB)
    assert main(["run", str(tmp_path / "run.toml"), "--out", str(tmp_path / "o")]) == 2
    err = capsys.readouterr().err
    assert DIVERGE in err, err
    # identify: the configuration's 0.1 ms is fine, the recording's 1 ms is not
    (tmp_path / "id.toml").write_text(RUN.replace("dt = 1e-3", "dt = 1e-4") + NDOB)
    rows = [f"{i * 1e-3:.3f},{0.01 * math.sin(i * 1e-3):.6g},0.02,"
            f"{1.0 + math.sin(i * 0.01):.6g},{0.5 * math.cos(i * 0.01):.6g}" for i in range(3000)]
    (tmp_path / "rec.csv").write_text("t,q1,q2,tau1,tau2\n" + "\n".join(rows) + "\n")
    code = main(["identify", str(tmp_path / "rec.csv"), "--config", str(tmp_path / "id.toml"),
                 "--out", str(tmp_path / "i")])
    err = capsys.readouterr().err
    assert code == 2, err
    assert "at the recording's estimator period 0.001 s" in err and DIVERGE in err, err
    assert not (tmp_path / "i").exists()
