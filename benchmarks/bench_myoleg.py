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

With ``--accuracy`` it first measures what the choices cost (:func:`accuracy`), with
``--variants`` the identification on legs, postures and patients not shipped (:func:`variants`;
with ``--control`` also their exercises under the guarded compensations).
Usage: ``python benchmarks/bench_myoleg.py [--skip-pipeline] [--accuracy]
[--variants [--control]]``.
The last line is ``myoleg_steps_per_second=<...> myoleg_pipeline_wall_seconds=<...>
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

from rehabgp.experiments.config import read_toml, validate_config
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
    """The shipped configuration (raw TOML) with the four compensations and its three
    multi-sine exercises, on ``plant``."""
    raw = copy.deepcopy(base)
    raw["control"]["compensations"] = COMPENSATIONS
    raw["control"]["exercises"] = [e for e in raw["control"]["exercises"] if "file" not in e]
    if plant != "myoleg":  # the nominal robot itself: the same loop, no leg
        raw["plant"] = {"type": plant}
        if plant == "mujoco":
            raw["simulation"]["integrator"] = "rk4"
    return validate_config(raw)


def accuracy(T: float = 10.0) -> None:
    """What the physics step, the integrator and the reduction cost: the same closed loop
    (the shipped configuration's controller, nominal model and designed excitation, no noise)
    on each variant, its h_true and q against the reference (the shipped reduced model at
    dt = 1e-4), RMS over the run, relative to the reference h_true's standard deviation."""
    import numpy as np

    import rehabgp as rg
    from rehabgp.experiments.config import load_config

    cfg = load_config(example_config_path("myoleg"))
    setup = build_setup(cfg)
    ctrl = rg.FeedbackLinearization(30.0, 10.0, reference=setup.excitation)
    robot = setup.true_params

    def run(plant, dt):
        return rg.simulate(T, dt, control_dt=1e-3, params=setup.params, plant=plant,
                           controller=ctrl, q0=list(cfg.simulation.q0), log_every=1)

    wall = time.perf_counter()
    ref = run(MyoLegPlant(robot), 1e-4)
    ref_wall = time.perf_counter() - wall
    scale = ref.h_true.std(axis=0)
    print(f"\naccuracy over {T:g} s of the designed excitation (reference: shipped model, "
          f"implicitfast, dt = 1e-4, {ref_wall:.1f} s wall; h_true std "
          f"{scale[0]:.2f} / {scale[1]:.2f} rad/s^2)")
    print(f"{'variant':52s}{'h_true diff [% std]':>22s}{'q diff [mrad]':>16s}{'wall s':>8s}")
    for name, plant, dt in (
            ("dt = 2e-4", MyoLegPlant(robot), 2e-4),
            ("dt = 5e-4", MyoLegPlant(robot), 5e-4),
            ("dt = 1e-3 (shipped)", MyoLegPlant(robot), 1e-3),
            ("dt = 1e-3, Euler (implicit damping only)", MyoLegPlant(robot, integrator="euler"),
             1e-3),
            ("unreduced bilateral model, dt = 1e-4", MyoLegPlant(robot, reduced=False), 1e-4),
            ("unreduced bilateral model, dt = 1e-3", MyoLegPlant(robot, reduced=False), 1e-3)):
        wall = time.perf_counter()
        res = run(plant, dt)
        wall = time.perf_counter() - wall
        dh = 100 * np.sqrt(np.mean((res.h_true - ref.h_true) ** 2, axis=0)) / scale
        dq = 1e3 * np.sqrt(np.mean((res.q - ref.q) ** 2, axis=0))
        print(f"{name:52s}{dh[0]:11.2f}{dh[1]:11.2f}{dq[0]:8.3f}{dq[1]:8.3f}{wall:8.1f}")


#: legs, postures and patients not in the repository's configurations: (name, change of the
#: shipped configuration's raw TOML)
VARIANTS = (
    ("shipped (seated, passive)", {}),
    ("supine, hip flexed 29 deg", {"plant.myoleg": {"posture": "supine"}, "centre": [0.5, -1.0]}),
    ("seated, hip adducted 0.15, rotated 0.1, ankle 0.2 rad",
     {"plant.myoleg": {"held": {"hip_adduction": 0.15, "hip_rotation": 0.1,
                                "ankle_angle": 0.2}}}),
    ("seated, muscles 1.5x stronger (stiffer passive)", {"plant.myoleg": {"muscle_scale": 1.5}}),
    ("seated, robot links 2x heavier", {"plant.params": {"m1": 4.0, "m2": 3.0, "I1": 0.06,
                                                         "I2": 0.046}}),
    ("seated, spastic: stretch reflex of the extensors", {"plant.myoleg": {"muscles": "reflex"}}),
)


GUARDED = ("gp_confident", "gp_online")


def variants(control: bool = False) -> None:
    """Identification NRMSE against h_true on each of :data:`VARIANTS` (the shipped
    identification otherwise); with ``control`` also the shipped exercises (shifted with the
    envelope's centre) under none, gp and the guarded compensations, as multiples of
    ``none`` (RMS error after ``metric_start``, joints 1 / 2; ``gp_online`` also in the last
    half of the exercise), the calibrated coverage95 of the GP's std, and the worst guarded
    ratio."""
    from rehabgp import SimulationDiverged

    base = read_toml(example_config_path("myoleg"))
    centre0 = base["identification"]["envelope"]["centre"]
    print(f"\n{'identification on':56s}{'NRMSE h1 [%]':>14s}{'h2 [%]':>8s}{'cov95':>12s}")
    worst = 0.0
    for name, change in VARIANTS:
        raw = copy.deepcopy(base)
        raw["experiment"]["tasks"] = ["identification", "control"] if control \
            else ["identification"]
        raw["control"]["compensations"] = ["none", "gp", *GUARDED]
        for key, value in change.items():
            if key == "centre":
                raw["identification"]["envelope"]["centre"] = value
                raw["simulation"]["q0"] = value
                for ex in raw["control"]["exercises"]:
                    ex["offset"] = [o + c - c0 for o, c, c0 in zip(ex["offset"], value, centre0)]
            else:
                section, sub = key.split(".")
                raw[section][sub] = {**raw[section][sub], **value}
        cfg = validate_config(raw, base_dir=example_config_path("myoleg").parent)
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            ident = run_identification(cfg)
            try:
                runs = run_control(cfg, ident.gp).metrics["control"]["exercises"] if control \
                    else {}
            except SimulationDiverged as exc:
                runs, failure = {}, str(exc)
            else:
                failure = ""
        out = ident.metrics["identification"]["outputs"]
        print(f"{name:56s}{100 * out[0]['nrmse']:10.2f}{100 * out[1]['nrmse']:10.2f}"
              f"{out[0]['coverage95']:8.2f}{out[1]['coverage95']:6.2f}")
        if failure:
            print(f"    DIVERGED: {failure}")
            worst = float("inf")
        for exercise, m in runs.items():
            none = m["rms_error"]["none"]
            cells = []
            for comp in ("gp", *GUARDED):
                ratio = [e / n for e, n in zip(m["rms_error"][comp], none)]
                if comp in GUARDED:
                    worst = max(worst, *ratio)
                cells.append(f"{comp} {ratio[0]:.3f} / {ratio[1]:.3f}")
            half = [e / n for e, n in zip(m["rms_error_last_half"]["gp_online"],
                                          m["rms_error_last_half"]["none"])]
            cal = m["coverage95_calibrated"]["gp"]
            print(f"    {exercise:8s} none {none[0]:.3f} / {none[1]:.3f} rad; " + "; ".join(cells)
                  + f"; gp_online last half {half[0]:.3f} / {half[1]:.3f}"
                  f"; calibrated cov95 {cal[0]:.2f} / {cal[1]:.2f}")
    if control:
        print(f"worst guarded / none over variants, exercises and joints: {worst:.3f}")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--skip-pipeline", action="store_true")
    ap.add_argument("--accuracy", action="store_true",
                    help="also measure what the step, the integrator and the reduction cost")
    ap.add_argument("--variants", action="store_true",
                    help="also identify on legs, postures and patients not shipped")
    ap.add_argument("--control", action="store_true",
                    help="with --variants: also run the exercises under the guarded compensations")
    args = ap.parse_args()
    if args.accuracy:
        accuracy()
    if args.variants:
        variants(control=args.control)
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
        base = read_toml(example_config_path("myoleg"))
        print("\npipeline: 40 s identification + 3 exercises x 10 s x "
              f"{len(COMPENSATIONS)} compensations ({', '.join(COMPENSATIONS)})")
        print(f"{'plant':12s}{'wall s':>9s}{'cpu s':>9s}{'NRMSE h1, h2 [%]':>20s}")
        walls = {}
        for plant in ("analytic", "mujoco", "myoleg"):
            # the compiled loops come from the disk cache (run once before timing)
            wall, cpu, m = pipeline(variant(base, plant))
            walls[plant] = wall
            # the baselines simulate the nominal robot itself: their h_true is round-off
            nrmse = "".join(f"{100 * o['nrmse']:10.2f}" for o in m["identification"]) \
                if plant == "myoleg" else f"{'n/a':>10s}{'n/a':>10s}"
            print(f"{plant:12s}{wall:9.1f}{cpu:9.1f}{nrmse}")
        line += (f" myoleg_pipeline_wall_seconds={walls['myoleg']:.1f}"
                 f" analytic_pipeline_wall_seconds={walls['analytic']:.1f}")
    print(f"load average after: {os.getloadavg()[0]:.2f} (1 min)")
    print(line)


if __name__ == "__main__":
    main()
