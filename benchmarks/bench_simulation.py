"""Simulation throughput: the compiled loop against the MuJoCo plant stepped from Python.

Simulates 20 s at dt = 1e-4 (200,000 integration steps) of the robot under feedback
linearisation (k1 = 30, k2 = 10, eq. 37 reference) with the eq. 35 unknown dynamics, and prints
integration steps per second for each configuration side by side in the same run:

- compiled loop, controller at 1 kHz and at every step (10 kHz), with and without the finite-time
  estimator in the loop, logging every control tick unless the row says otherwise;
- the same analytic plant through the Python loop (a custom Python callable h forces it);
- the MuJoCo plant (RK4, same controller) stepped from the Python loop: the baseline.

The compiled kernels are warmed up (compiled or loaded from numba's cache) before timing.
Usage: ``python benchmarks/bench_simulation.py [--T 20] [--repeat 3]``. The last line is
``steps_per_second=<compiled, FTE in loop, 1 kHz> mujoco_steps_per_second=<...>``.
"""

from __future__ import annotations

import argparse
import os
import time

os.environ.setdefault("NUMBA_NUM_THREADS", "1")

import rehabgp as rg

DT = 1e-4


def _steps_per_second(T: float, repeat: int, **kw) -> float:
    best = float("inf")
    for _ in range(repeat):
        t0 = time.perf_counter()
        r = rg.simulate(T, DT, **kw)
        best = min(best, time.perf_counter() - t0)
        assert r.metadata["status"] == "ok"
    return round(T / DT) / best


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
        ("python loop, custom h, FL @ 1 kHz", dict(controller=fl, control_dt=1e-3,
                                                   dynamics=python_h), min(args.T, 1.0)),
    ]
    results = {}
    for name, kw, T in rows:
        kw.setdefault("dynamics", "eq35")
        rg.simulate(0.01, DT, **kw)  # warm-up: compile or load the cached kernels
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

    print(f"{'configuration':55s} {'steps/s':>14s} {'x baseline':>11s}")
    for name, sps in results.items():
        ratio = sps / mujoco_sps if mujoco_sps == mujoco_sps else float("nan")
        print(f"{name:55s} {sps:14,.0f} {ratio:11.1f}")
    headline = results["compiled, FL + FTE @ 1 kHz"]
    print(f"steps_per_second={headline:.0f} mujoco_steps_per_second={mujoco_sps:.0f}")


if __name__ == "__main__":
    main()
