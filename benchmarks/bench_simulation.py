"""Simulation throughput: built-in and user components in the compiled loop, against MuJoCo.

Simulates 20 s at dt = 1e-4 (200,000 integration steps) of the robot under feedback
linearisation (k1 = 30, k2 = 10, eq. 37 reference) and prints integration steps per second for
each configuration side by side in the same run:

- compiled loop, controller at 1 kHz and at every step (10 kHz), with and without the finite-time
  estimator in the loop, logging every control tick unless the row says otherwise;
- a user-defined ``numba.njit`` unknown dynamics ``h(t, q, qd)`` (the same eq. 35 written by
  hand) returning the pair ``(h1, h2)``, the same returning a new array (one heap allocation
  per evaluation), and a user-defined controller component (a PD law with gravity
  compensation), each in the compiled loop;
- the same analytic plant through the Python loop (a plain Python callable h forces it);
- the MuJoCo plant (RK4, same controller) stepped from the Python loop: the baseline.

It also reports the compile time of a new component combination in a fresh process (empty loop
cache) and the start-up of a second process that loads it from the disk cache.
Usage: ``python benchmarks/bench_simulation.py [--T 20] [--repeat 3]``. The last line is
``steps_per_second=<compiled, FTE in loop, 1 kHz> mujoco_steps_per_second=<...>
user_njit_steps_per_second=<...>``, the first and last from repeats that alternate the
built-in and the user's h.
"""

from __future__ import annotations

import argparse
import math
import os
import subprocess
import sys
import tempfile
import time
import warnings

os.environ.setdefault("NUMBA_NUM_THREADS", "1")

import numpy as np
from numba import njit

import rehabgp as rg
from rehabgp.core.components import Controller
from rehabgp.robot import kernels as K

DT = 1e-4
L1, L2 = rg.RobotParams.default().l1, rg.RobotParams.default().l2


@njit
def user_eq35(t, q, qd):
    """Eq. 35 written as a user would: h = Jp(q) [sin t + 1, 2 cos t + 0.5], as a pair."""
    s1, c1 = math.sin(q[0]), math.cos(q[0])
    s12, c12 = math.sin(q[0] + q[1]), math.cos(q[0] + q[1])
    f1, f2 = math.sin(t) + 1.0, 2.0 * math.cos(t) + 0.5
    return ((-L1 * s1 + L2 * s12) * f1 - L2 * s12 * f2,
            (-L1 * c1 + L2 * c12) * f1 + L2 * c12 * f2)


@njit
def user_eq35_array(t, q, qd):
    """The same, returning a new array: one heap allocation per evaluation (4 per RK4 step)."""
    a, b = user_eq35(t, q, qd)
    return np.array([a, b])


@njit(cache=True, error_model="numpy")
def _pd_torque(t, y, c, mv, p, s):
    g1, g2 = K.gravity(mv, y[0], y[1])
    r = 0.1 * math.sin(2.0 * t)
    return (p[0] * (r - y[0]) - p[1] * y[2] + g1, p[0] * (r - y[1]) - p[1] * y[3] + g2)


class UserPD(Controller):
    """A user's controller component: PD to eq. 37 plus gravity compensation."""

    def __init__(self):
        self.compensation = rg.control.NoCompensation()

    def kernels(self):
        return {"torque": _pd_torque}

    def params(self, ctx=None):
        return np.array([60.0, 12.0])


def _steps_per_second(T: float, repeat: int, **kw) -> float:
    best = float("inf")
    for _ in range(repeat):
        t0 = time.perf_counter()
        r = rg.simulate(T, DT, **kw)
        best = min(best, time.perf_counter() - t0)
        assert r.metadata["status"] == "ok"
    return round(T / DT) / best


_COLD = """
import time; t0 = time.perf_counter()
import rehabgp as rg
rg.simulate(0.01, 1e-4, dynamics="friction", controller=rg.FeedbackLinearization(),
            estimator=rg.FiniteTimeEstimator(), control_dt=1e-3)
print(time.perf_counter() - t0)
"""


def _process_seconds(cache: str) -> float:
    env = dict(os.environ, REHABGP_CACHE_DIR=cache)
    out = subprocess.run([sys.executable, "-c", _COLD], env=env, check=True,
                         capture_output=True, text=True)
    return float(out.stdout.split()[-1])


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--T", type=float, default=20.0, help="simulated seconds (default 20)")
    parser.add_argument("--repeat", type=int, default=3, help="best of N runs (default 3)")
    args = parser.parse_args()
    fl = rg.FeedbackLinearization()
    fte = rg.FiniteTimeEstimator()
    scen = rg.make_scenario("eq35", rg.RobotParams.default())

    def python_h(t, q, qd):
        return scen(t, q, qd)

    # log_every is in control ticks: "log @ 1 kHz" keeps one row per millisecond
    rows = [
        ("compiled, FL @ 1 kHz", dict(controller=fl, control_dt=1e-3), args.T),
        ("compiled, FL + FTE @ 1 kHz", dict(controller=fl, estimator=fte, control_dt=1e-3),
         args.T),
        ("compiled, FL @ 10 kHz, log @ 1 kHz",
         dict(controller=fl, control_dt=DT, log_every=10), args.T),
        ("compiled, FL + FTE @ 10 kHz, log @ 1 kHz",
         dict(controller=fl, estimator=fte, control_dt=DT, log_every=10), args.T),
        ("compiled, FL + FTE @ 10 kHz, log @ 10 kHz",
         dict(controller=fl, estimator=fte, control_dt=DT), args.T),
        ("compiled, user njit h, FL + FTE @ 1 kHz",
         dict(controller=fl, estimator=fte, control_dt=1e-3, dynamics=user_eq35), args.T),
        ("compiled, user njit h returning an array, FL + FTE @ 1 kHz",
         dict(controller=fl, estimator=fte, control_dt=1e-3, dynamics=user_eq35_array),
         args.T),
        ("compiled, user controller (PD), FTE @ 1 kHz",
         dict(controller=UserPD(), estimator=fte, control_dt=1e-3), args.T),
        ("python loop, custom h, FL @ 1 kHz", dict(controller=fl, control_dt=1e-3,
                                                   dynamics=python_h), min(args.T, 1.0)),
    ]
    results = {}
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", rg.dynamics.PythonDynamicsWarning)
        for _, kw, _ in rows:
            kw.setdefault("dynamics", "eq35")
            rg.simulate(0.01, DT, **kw)  # warm-up: compile or load the cached loop
        for name, kw, T in rows:
            results[name] = _steps_per_second(T, args.repeat if T == args.T else 1, **kw)

    mujoco_sps = float("nan")
    try:
        from rehabgp.sim.mujoco_plant import MujocoPlant

        plant = MujocoPlant()
        kw = dict(controller=fl, control_dt=1e-3, plant=plant, dynamics="eq35")
        rg.simulate(0.01, DT, **kw)
        mujoco_sps = _steps_per_second(args.T, 1, **kw)
        results["mujoco plant, python loop, FL @ 1 kHz (baseline)"] = mujoco_sps
    except ImportError as exc:
        print(f"MuJoCo baseline skipped: {exc}")

    print(f"{'configuration':62s} {'steps/s':>14s} {'x baseline':>11s}")
    for name, sps in results.items():
        ratio = sps / mujoco_sps if mujoco_sps == mujoco_sps else float("nan")
        print(f"{name:62s} {sps:14,.0f} {ratio:11.1f}")
    # the user/built-in ratio from interleaved repeats, so that a drift of the host's speed
    # during the run (seen on shared machines) affects both sides alike
    pair = {name: float("inf") for name in ("builtin", "user", "array")}
    kws = {"builtin": rows[1][1], "user": rows[5][1], "array": rows[6][1]}
    for _ in range(args.repeat):
        for name, kw in kws.items():
            t0 = time.perf_counter()
            rg.simulate(args.T, DT, **kw)
            pair[name] = min(pair[name], time.perf_counter() - t0)
    builtin, user, user_array = (round(args.T / DT) / pair[n] for n in ("builtin", "user",
                                                                         "array"))
    print(f"interleaved, FL + FTE @ 1 kHz: built-in eq35 {builtin:,.0f}, user njit h "
          f"{user:,.0f} ({user / builtin:.2f}), returning an array {user_array:,.0f} "
          f"({user_array / builtin:.2f}) steps/s")

    with tempfile.TemporaryDirectory() as cache:  # an empty loop cache
        first = _process_seconds(cache)
        second = _process_seconds(cache)
    print(f"new process, new combination (compiles the loop)  : {first:6.2f} s")
    print(f"second process, same combination (disk cache)      : {second:6.2f} s "
          f"(import rehabgp included)")
    print(f"steps_per_second={builtin:.0f} mujoco_steps_per_second={mujoco_sps:.0f} "
          f"user_njit_steps_per_second={user:.0f}")


if __name__ == "__main__":
    main()
