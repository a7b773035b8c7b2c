"""MyoLeg plant speed, next to the analytic plant and the two-link MuJoCo plant.

Two measurements, each side by side in the same run:

- raw MuJoCo steps per second (``mj_step(model, data, nstep)``, no controller) of the MyoLeg
  plant as shipped (right leg, 31 muscles, held joints removed, contacts off) at dt = 1e-3 and
  1e-4, the unreduced bilateral MyoLeg (80 muscles, held joints pinned by equality
  constraints, contacts on), and the two-link :class:`~rehabgp.sim.mujoco_plant.MujocoPlant`;
- the judged pipeline: a 40 s identification (the shipped ``myoleg`` configuration: two 20 s
  passes of the designed excitation) plus three 10 s exercises under four compensations
  (none, gp, gp_confident, oracle), on the MyoLeg, the analytic plant and the MujocoPlant,
  with the same configuration otherwise; wall and CPU seconds (the development machine is
  shared: the CPU time is what one core spent), target 90 s wall on 2 cores. Run it once
  before timing: the first run compiles the loops (numba caches them on disk).

Usage: ``python benchmarks/bench_myoleg.py [--skip-pipeline]``. The last line is
``myoleg_steps_per_second=<...> myoleg_pipeline_wall_seconds=<...>
analytic_pipeline_wall_seconds=<...>``. Needs the ``myoleg`` extra.
"""

from __future__ import annotations

import argparse
import copy
import os
import time
import warnings

os.environ.setdefault("NUMBA_NUM_THREADS", "1")

import mujoco

from rehabgp.experiments.config import load_config, validate_config
from rehabgp.experiments.pipeline import build_setup, run_control, run_identification
from rehabgp.experiments.runner import example_config_path
from rehabgp.sim.mujoco_plant import MujocoPlant
from rehabgp.sim.myoleg import MyoLegPlant

COMPENSATIONS = ["none", "gp", "gp_confident", "oracle"]


def steps_per_second(model, dt: float, n: int = 4000) -> float:
    """Raw ``mj_step`` rate from rest in the model's first posture."""
    model.opt.timestep = dt
    data = mujoco.MjData(model)
    mujoco.mj_forward(model, data)
    mujoco.mj_step(model, data, 100)  # warm caches
    t = time.perf_counter()
    mujoco.mj_step(model, data, n)
    return n / (time.perf_counter() - t)


def pipeline(cfg: dict) -> tuple[float, float, dict]:
    """Wall and CPU seconds of the identification and the control runs, and the metrics."""
    wall, cpu = time.perf_counter(), time.process_time()
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        setup = build_setup(cfg)
        ident = run_identification(cfg, setup)
        control = run_control(cfg, ident.gp, setup)
    return time.perf_counter() - wall, time.process_time() - cpu, {
        "identification": ident.metrics["identification"]["outputs"],
        "control": control.metrics["control"]["exercises"]}


def variant(base: dict, plant: str) -> dict:
    raw = copy.deepcopy({k: v for k, v in base.items() if not k.startswith("_")})
    raw["control"]["compensations"] = COMPENSATIONS
    if plant != "myoleg":  # the nominal robot itself: the same loop, no leg
        raw["plant"] = {"type": plant}
        if plant == "mujoco":
            raw["simulation"]["method"] = "rk4"
    return validate_config(raw)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--skip-pipeline", action="store_true")
    args = ap.parse_args()
    print(f"load average before: {os.getloadavg()[0]:.2f} (1 min)")
    shipped = MyoLegPlant()
    rows = [("MyoLeg as shipped, dt = 1e-3", shipped.model, 1e-3),
            ("MyoLeg as shipped, dt = 1e-4", shipped.model, 1e-4),
            ("MyoLeg unreduced (bilateral, 80 muscles, contacts), dt = 1e-3",
             MyoLegPlant(reduced=False).model, 1e-3),
            ("MyoLeg unreduced, dt = 1e-4", MyoLegPlant(reduced=False).model, 1e-4),
            ("two-link MujocoPlant (RK4), dt = 1e-4", MujocoPlant().model, 1e-4)]
    rates = {}
    print(f"{'model':66s}{'steps/s':>12s}")
    for name, model, dt in rows:
        rates[name] = steps_per_second(model, dt)
        print(f"{name:66s}{rates[name]:12.0f}")
    line = f"myoleg_steps_per_second={rates[rows[0][0]]:.0f}"
    if not args.skip_pipeline:
        base = load_config(example_config_path("myoleg"))
        print("\npipeline: 40 s identification + 3 exercises x 10 s x "
              f"{len(COMPENSATIONS)} compensations ({', '.join(COMPENSATIONS)})")
        print(f"{'plant':12s}{'wall s':>9s}{'cpu s':>9s}{'NRMSE h1, h2 [%]':>20s}")
        walls = {}
        for plant in ("analytic", "mujoco", "myoleg"):
            # the compiled loops come from the disk cache (run once before timing)
            wall, cpu, m = pipeline(variant(base, plant))
            walls[plant] = wall
            nrmse = [100 * o["nrmse"] for o in m["identification"]]
            print(f"{plant:12s}{wall:9.1f}{cpu:9.1f}{nrmse[0]:10.2f}{nrmse[1]:10.2f}")
        line += (f" myoleg_pipeline_wall_seconds={walls['myoleg']:.1f}"
                 f" analytic_pipeline_wall_seconds={walls['analytic']:.1f}")
    print(f"load average after: {os.getloadavg()[0]:.2f} (1 min)")
    print(line)


if __name__ == "__main__":
    main()
