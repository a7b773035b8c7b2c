"""Command-line interface: a thin layer over the public API.

``rehabgp simulate`` runs one closed loop; ``rehabgp reproduce`` the paper's examples;
``rehabgp run CONFIG.toml`` an experiment described in a file; ``rehabgp identify RECORDING``
the identification from a robot's recording; ``rehabgp sweep SWEEP.toml`` a design of many
experiments; ``rehabgp cache info|clear`` shows or clears the cache of compiled loops.

Every command has two phases. The validation phase checks the whole call (options, the
configuration, the objects built from it, the output folder) and writes nothing; the run phase
writes into a temporary folder that replaces the outputs only when it has finished.

Exit codes (the error contract): 0 success; 1 a run that failed for a physical reason (the
simulation diverged); 2 invalid input or configuration (naming the file, table, key, row or
option), or an output folder that cannot be used; 3 an error in the user's code ("error in your
function F at t = ..."), of the environment (out of memory, a full disk, a killed worker, an
unreachable scheduler, each named) or, reported as "internal error", a defect of rehabgp;
130 interrupted (Ctrl-C or SIGTERM). Errors are one line on
stderr; the traceback is printed too with ``--debug`` or ``REHABGP_DEBUG=1``.
"""

from __future__ import annotations

import argparse
import errno
import os
import signal
import sys
import threading
import time
import traceback
import warnings

__all__ = ["EXIT_FAILED", "EXIT_INPUT", "EXIT_INTERNAL", "EXIT_INTERRUPTED", "build_parser",
           "main"]

EXIT_FAILED, EXIT_INPUT, EXIT_INTERNAL, EXIT_INTERRUPTED = 1, 2, 3, 130

#: the one place where ``rehabgp simulate`` departs from ``rehabgp.simulate``'s defaults
CLI_OVERRIDES = {
    "T": 20.0,          # simulate() has no default duration
    "dynamics": "eq35",  # simulate()'s "zero" shows nothing to identify; eq. 35 is the paper's
}

#: simulate options -> (constructor, argument) whose default they take
SIMULATE_DEFAULTS = {
    "dt": ("simulate", "dt"), "control_dt": ("simulate", "control_dt"),
    "method": ("simulate", "method"), "torque_limit": ("simulate", "torque_limit"),
    "log_every": ("simulate", "log_every"), "seed": ("simulate", "seed"),
    "noise_q": ("Sensor", "noise_q"), "noise_qd": ("Sensor", "noise_qd"),
    "compensation": ("FeedbackLinearization", "compensation"),
}

SIMULATE_OUTPUTS = ("result.npz", "result.csv", "states.png")


class CliError(ValueError):
    """An invalid command line, reported as one line with exit code 2."""


def _one_line_warning(message, category, filename, lineno, file=None, line=None):
    print(f"rehabgp: warning: {message}", file=sys.stderr)


def _limits(args) -> dict:
    return {"max_steps": args.max_steps, "max_log_bytes": args.max_log_bytes}


def _plan_simulate(args: argparse.Namespace):
    """Validation phase of ``simulate``; returns the run phase."""
    import numpy as np

    import rehabgp as rg
    from rehabgp._outputs import check_output, output_transaction, sibling_path
    from rehabgp._validation import check_int, keyed_message
    from rehabgp.control.compensation import compensation_name
    from rehabgp.core.preflight import (
        MAX_LOG_BYTES,
        MAX_STEPS,
        check_budget,
        ticks,
    )

    names = {"T": "--T", "dt": "--dt", "control_dt": "--control-dt", "kd": "the estimator's kd",
             "nu": "the estimator's nu"}
    check_int("--log-every", args.log_every, low=1)
    check_int("--seed", args.seed, low=0)
    steps, n_ticks = ticks(args.T, args.dt, args.control_dt, names)
    check_budget([(f"--T {args.T!r} at --dt {args.dt!r}", steps, n_ticks, args.log_every)],
                 {"max_steps": "--max-steps", "max_log_bytes": "--max-log-bytes"},
                 args.max_steps or MAX_STEPS, args.max_log_bytes or MAX_LOG_BYTES)
    control_dt = args.dt if args.control_dt is None else args.control_dt
    compensation = compensation_name(args.compensation, "--compensation")
    estimator = rg.FiniteTimeEstimator() if args.estimator else None
    if estimator is not None:
        estimator.check_discretisation(control_dt, qd_max=float(np.min(rg.JointLimits().qd_max)),
                                       names=names)
    elif compensation == "estimate":
        raise CliError("--compensation estimate needs the estimator (drop --no-estimator)")
    controller = None if args.controller == "none" else rg.FeedbackLinearization(
        compensation=compensation)
    try:
        sensor = rg.Sensor(noise_q=args.noise_q, noise_qd=args.noise_qd)
    except (ValueError, TypeError) as exc:
        options = {f"{k}{i}": f"--{k.replace('_', '-')}" for k in ("noise_q", "noise_qd")
                   for i in ("", "[0]", "[1]")}
        raise CliError(keyed_message(str(exc), options)) from None
    out = check_output(args.out, args.force, SIMULATE_OUTPUTS)

    def run() -> None:
        with output_transaction(out, args.force, SIMULATE_OUTPUTS) as staging:
            try:
                result = rg.simulate(
                    args.T, args.dt, dynamics=args.dynamics, controller=controller,
                    estimator=estimator, sensor=sensor, control_dt=args.control_dt,
                    torque_limit=args.torque_limit, log_every=args.log_every, seed=args.seed,
                    method=args.method, progress=not args.quiet,
                    max_steps=args.max_steps or MAX_STEPS,
                    max_log_bytes=args.max_log_bytes or MAX_LOG_BYTES)
            except (rg.SimulationDiverged, rg.SimulationInterrupted) as exc:
                # the output folder keeps the earlier run; what was simulated goes beside it
                # (never over a user's file of that name)
                from rehabgp.sim.result import FORMAT

                partial = exc.result.save(sibling_path(out, ".partial.npz", FORMAT),
                                          compress=False)
                exc.args = (f"{exc.args[0]}; the partial result is in {partial}",)
                raise
            result.save(staging / "result.npz")
            result.to_csv(staging / "result.csv")
            result.plot(staging / "states.png")
        if not args.quiet:
            print(f"simulated {args.T} s of {args.dynamics!r} in "
                  f"{result.wall_seconds:.2f} s; wrote {out / 'result.npz'}, "
                  f"result.csv and states.png")

    return run


def _workers(args: argparse.Namespace) -> int | None:
    if args.workers is not None and args.workers < 1:
        raise CliError(f"--workers must be >= 1, got {args.workers}")
    return args.workers


def _plan_reproduce(args: argparse.Namespace):
    from rehabgp._parallel import available_cores
    from rehabgp.experiments.runner import plan_reproduce

    workers = _workers(args)
    plan = plan_reproduce(args.example, args.out, force=args.force, **_limits(args))
    if workers is None:
        # the command line runs in parallel by default (the library's default is serial: a
        # spawned worker re-imports a calling script, which needs a __main__ guard)
        workers = min(len(plan.entries), available_cores())
    return lambda: plan.run(quiet=args.quiet, print_summary=not args.quiet, workers=workers)


def _plan_run(args: argparse.Namespace):
    from rehabgp.experiments import load_config
    from rehabgp.experiments.runner import plan_experiment

    config = load_config(args.config)
    plan = plan_experiment(config, args.out, force=args.force,
                           allow_outside=args.allow_code_outside_config,
                           allow_import=args.allow_import, **_limits(args))
    return lambda: plan.run(quiet=args.quiet, print_summary=not args.quiet)


def _plan_identify(args: argparse.Namespace):
    from rehabgp.experiments.identify import load_identify_config, plan_identify

    config, spec = load_identify_config(args.config)
    plan = plan_identify(args.recording, config, spec, args.out, force=args.force,
                         **_limits(args))
    return lambda: plan.run(quiet=args.quiet)


def _plan_sweep(args: argparse.Namespace):
    from rehabgp.sweep import load_sweep, plan_sweep

    spec = load_sweep(args.config)
    plan = plan_sweep(spec, args.out, force=args.force, confirm=args.yes,
                      workers=_workers(args), scheduler=args.scheduler, **_limits(args))

    def run() -> None:
        from rehabgp.sweep.core import markdown_table, table_rows

        started = time.perf_counter()
        records = plan.run(quiet=args.quiet)
        if not args.quiet:
            rows = table_rows(records)
            if rows and "sample_rmse_1" in rows[0] and "scenario" in rows[0]:
                print(markdown_table(rows))
            print(f"{len(records)} runs in {time.perf_counter() - started:.1f} s; "
                  f"results in {plan.out / 'results.csv'}")

    return run


def _plan_cache(args: argparse.Namespace):
    from rehabgp.core import loop_cache

    loop_cache.limits()  # a malformed bound is an input error, reported before anything runs
    if args.action == "info":
        return lambda: print(loop_cache.cache_info())

    def clear() -> None:
        n, size = loop_cache.clear_cache()
        print(f"deleted {n} compiled loop(s), {size / 1e6:.1f} MB, from {loop_cache.cache_dir()}")
    return clear


def _positive_float(text: str) -> float:
    try:
        value = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a number, got {text!r}") from None
    if not value > 0 or value == float("inf"):
        raise argparse.ArgumentTypeError(f"expected a finite number > 0, got {text!r}")
    return value


class _Parser(argparse.ArgumentParser):
    """An argument parser whose errors are one line (no usage block), exit code 2."""

    def error(self, message: str):
        self.exit(2, f"{self.prog}: error: {message} (see {self.prog} --help)\n")


def _default(name: str):
    """Default of a ``simulate`` option: the constructor's (see SIMULATE_DEFAULTS)."""
    from rehabgp._defaults import argument_default
    from rehabgp.control.feedback_linearization import FeedbackLinearization
    from rehabgp.core.sensor import Sensor
    from rehabgp.sim.runner import simulate

    if name in CLI_OVERRIDES:
        return CLI_OVERRIDES[name]
    owners = {"simulate": simulate, "Sensor": Sensor,
              "FeedbackLinearization": FeedbackLinearization}
    owner, arg = SIMULATE_DEFAULTS[name]
    return argument_default(owners[owner], arg)


def build_parser() -> argparse.ArgumentParser:
    """The argument parser of the ``rehabgp`` command."""
    from rehabgp import __version__

    parser = _Parser(
        prog="rehabgp",
        description="Identification and control of a 2-DoF knee rehabilitation robot with "
        "unknown dynamics (finite-time estimator + universal-kriging GP). Exit codes: 0 ok, "
        "1 the run failed (diverged), 2 invalid input, 3 internal or environment error, "
        "130 interrupted.",
    )
    parser.add_argument("--version", action="version", version=f"rehabgp {__version__}")
    sub = parser.add_subparsers(dest="command", required=True, metavar="COMMAND")
    common = _common_options()
    for add in (_add_simulate, _add_reproduce, _add_run, _add_identify, _add_sweep):
        add(sub, common)
    _add_cache(sub)
    return parser


def _common_options() -> argparse.ArgumentParser:
    """The options every command that writes outputs shares (a parent parser)."""
    from rehabgp.core.preflight import LOG_COLUMNS, MAX_LOG_BYTES, MAX_STEPS

    common = argparse.ArgumentParser(add_help=False)
    common.add_argument("--out", required=True, metavar="DIR",
                        help="output folder (created if missing; written only when the run "
                        "has finished)")
    common.add_argument("--force", action="store_true",
                        help="replace the outputs of an earlier run in DIR (only files rehabgp "
                        "wrote there; other files are kept)")
    common.add_argument("--quiet", action="store_true",
                        help="no progress bar and no summary on the terminal")
    common.add_argument("--debug", action="store_true",
                        help="print the traceback of an error (also REHABGP_DEBUG=1)")
    common.add_argument("--max-steps", type=_positive_float, default=None, metavar="N",
                        help=f"cap on the integration steps T / dt of one simulation "
                        f"(default {MAX_STEPS:.0e}, or [limits] max_steps)")
    common.add_argument("--max-log-bytes", type=_positive_float, default=None, metavar="B",
                        help=f"cap on the memory of the simulation logs, ticks / log_every x "
                        f"{LOG_COLUMNS} x 8 B (default {MAX_LOG_BYTES // 2**30} GiB, or [limits] "
                        f"max_log_bytes)")
    return common


def _add_simulate(sub, common) -> None:
    from rehabgp import SCENARIOS
    from rehabgp.control import COMPENSATIONS
    from rehabgp.control.compensation import RENAMED_COMPENSATIONS
    from rehabgp.sim.plants import METHODS

    sim = sub.add_parser(
        "simulate", parents=[common],
        help="simulate the robot in closed loop and write the result, a CSV and a figure",
        description="Simulate the robot under feedback linearisation with a named unknown "
        "dynamics scenario; writes DIR/result.npz (lossless), DIR/result.csv and "
        "DIR/states.png (q, qd and tau over time).",
    )
    sim.add_argument("--dynamics", default=_default("dynamics"), choices=sorted(SCENARIOS),
                     help="unknown dynamics scenario (default: eq35, the paper's eq. 35)")
    sim.add_argument("--T", type=_positive_float, default=_default("T"),
                     help=f"simulated duration in s (default {_default('T'):g})")
    sim.add_argument("--dt", type=_positive_float, default=_default("dt"),
                     help=f"integration step in s (default {_default('dt'):g})")
    sim.add_argument("--control-dt", type=_positive_float, default=_default("control_dt"),
                     help="controller/estimator period in s, a multiple of --dt (default: "
                     "--dt)")
    sim.add_argument("--method", choices=METHODS, default=_default("method"),
                     help=f"integration scheme (default {_default('method')})")
    sim.add_argument("--controller", choices=("fl", "none"), default="fl",
                     help="fl: feedback linearisation tracking eq. 37; none: zero torque")
    sim.add_argument("--compensation", choices=tuple(c for c in COMPENSATIONS if c != "gp")
                     + tuple(RENAMED_COMPENSATIONS), default=_default("compensation"),
                     help=f"compensation term of the controller (default "
                     f"{_default('compensation')}; 'fte' is the deprecated spelling of "
                     f"'estimate')")
    sim.add_argument("--no-estimator", dest="estimator", action="store_false",
                     help="do not run the finite-time estimator")
    sim.add_argument("--noise-q", type=float, default=_default("noise_q"),
                     help="standard deviation of the angle noise in rad (default 0)")
    sim.add_argument("--noise-qd", type=float, default=_default("noise_qd"),
                     help="standard deviation of the rate noise in rad/s (default 0)")
    sim.add_argument("--torque-limit", type=_positive_float, default=_default("torque_limit"),
                     help="symmetric actuator torque limit in N m (default none)")
    sim.add_argument("--log-every", type=int, default=_default("log_every"),
                     help=f"log every N-th control tick (default {_default('log_every')})")
    sim.add_argument("--seed", type=int, default=_default("seed"),
                     help=f"seed of the sensor noise (default {_default('seed')})")
    sim.set_defaults(plan=_plan_simulate)


def _add_reproduce(sub, common) -> None:
    rep = sub.add_parser(
        "reproduce", parents=[common],
        help="reproduce the paper's examples and the shipped experiments (figures, data and "
        "metrics.json)",
        description="Run the shipped configurations: example1 (continuous dynamics, eq. 35), "
        "example2 (discontinuous, eq. 36), example3 (control with the identified model), "
        "generalization (identification on a designed excitation, control on unseen "
        "exercises: generalization_friction and generalization_human_force), all (these) or "
        "patient "
        "(a spastic knee following an EMG-derived reference, supervisor active) or myoleg "
        "(MyoSuite's musculoskeletal leg as the patient; the myoleg extra). Writes "
        "DIR/<configuration>/ with metrics.json, timing.json, the data (npz) and PNG figures, "
        "and prints a summary table.",
    )
    # the names of rehabgp.experiments.runner.REPRODUCTIONS (a test checks they agree)
    rep.add_argument("example", choices=("example1", "example2", "example3", "generalization",
                                         "patient", "myoleg", "all"),
                     help="which reproduction to run")
    rep.add_argument("--workers", type=int, default=None, metavar="N",
                     help="run the configurations on N processes at once (default: one per "
                     "available core, at most one per configuration; 1 runs them one after "
                     "the other in this process; the outputs do not depend on it)")
    rep.set_defaults(plan=_plan_reproduce)


def _add_run(sub, common) -> None:
    run = sub.add_parser(
        "run", parents=[common],
        help="run an identification and/or control experiment described in a TOML file",
        description="Run the experiment of a TOML configuration (schema: "
        "docs/reference/configuration.md) and write the same outputs as 'reproduce'. A "
        "configuration may name Python code ([dynamics] name = \"file.py:function\"): "
        "running it runs that code.",
    )
    run.add_argument("config", help="path of the TOML configuration")
    run.add_argument("--allow-code-outside-config", action="store_true",
                     help="allow [dynamics] code outside the configuration's folder tree "
                     "('../x.py', absolute paths)")
    run.add_argument("--allow-import", action="store_true",
                     help="allow [dynamics] code imported by module name from the Python path")
    run.set_defaults(plan=_plan_run)


def _add_identify(sub, common) -> None:
    idf = sub.add_parser(
        "identify", parents=[common],
        help="identify the unknown dynamics offline from a robot's recording (CSV, Parquet, "
        "ROS 2 bag)",
        description="Run the estimator, the integrate-and-dump sampler and the GP of a TOML "
        "configuration on a recording of joint angles and torques, and write the outputs of "
        "'run' (its identification part) without the fields that need the true h (metrics.json, "
        "data.npz, gp.npz, figures) plus recording.json, the report of the cleaning (row "
        "numbers of NaN rows, duplicate or backward time stamps, gaps, saturation). The "
        "[recording] table maps the columns or topics and sets the units (docs/recordings.md).",
    )
    idf.add_argument("recording", help="the recording: a .csv or .parquet file, or a ROS 2 bag "
                     "(folder, .mcap or .db3; needs the ros extra)")
    idf.add_argument("--config", required=True, metavar="CONFIG.toml",
                     help="experiment configuration with a [recording] table")
    idf.set_defaults(plan=_plan_identify)


def _add_sweep(sub, common) -> None:
    swp = sub.add_parser(
        "sweep", parents=[common],
        help="run a grid or random design of experiments and write one table of results",
        description="Run every experiment of a sweep file (schema: docs/tutorials/sweep.md): "
        "writes DIR/runs/<hash>.json per run as it finishes (an interrupted sweep resumes "
        "where it stopped), then DIR/results.csv (and results.parquet with pyarrow) and "
        "summary figures in DIR/figures/.",
    )
    swp.add_argument("config", help="path of the sweep TOML file")
    swp.add_argument("--workers", type=int, default=None, metavar="N",
                     help="run on N local processes (default: [sweep] workers, 1 = serial)")
    swp.add_argument("--scheduler", default=None, metavar="ADDRESS",
                     help="run on the Dask cluster at ADDRESS (needs the dask extra)")
    swp.add_argument("--yes", action="store_true",
                     help="run a design of more than rehabgp.sweep.MAX_RUNS runs")
    swp.set_defaults(plan=_plan_sweep)


def _add_cache(sub) -> None:
    cch = sub.add_parser(
        "cache", help="show or clear the cache of compiled loops",
        description="info: where the compiled loops are cached, how many, their size and the "
        "bounds the cache prunes itself to (REHABGP_CACHE_MAX_MB, REHABGP_CACHE_MAX_AGE_DAYS); "
        "clear: delete them (only files rehabgp wrote; the next run compiles again).")
    cch.add_argument("action", choices=("info", "clear"))
    cch.add_argument("--debug", action="store_true", help="print the traceback of an error")
    cch.set_defaults(plan=_plan_cache)


def _report(exc: BaseException, debug: bool, validating: bool) -> int:
    """Print one line for ``exc`` (and its traceback if ``debug``); return the exit code."""
    from rehabgp import SimulationDiverged
    from rehabgp._errors import EnvironmentFailure, Interrupted, OutputError, UserCodeError
    from rehabgp.experiments.config import ConfigError
    from rehabgp.recordings import RecordingError

    if debug and not isinstance(exc, KeyboardInterrupt):
        traceback.print_exception(exc, file=sys.stderr)
    hint = "rerun with --debug for the traceback"
    if isinstance(exc, Interrupted):
        line, code = f"interrupted: {exc}", EXIT_INTERRUPTED
    elif isinstance(exc, KeyboardInterrupt):
        done = f"{exc}; " if str(exc) else ""
        line, code = (f"interrupted: {done}--out was not changed (an earlier run in it is "
                      f"intact)", EXIT_INTERRUPTED)
    elif isinstance(exc, SimulationDiverged):
        line, code = f"run failed: {exc}", EXIT_FAILED
    elif isinstance(exc, UserCodeError):
        # the message starts "error in your function F ..."
        line, code = f"{exc} ({hint})", EXIT_INTERNAL
    elif isinstance(exc, ConfigError | OutputError | CliError | RecordingError) or (
            validating and isinstance(exc, ValueError | TypeError)):
        line, code = f"error: {exc}", EXIT_INPUT
    elif isinstance(exc, EnvironmentFailure):
        line, code = f"environment error: {exc}", EXIT_INTERNAL
    elif isinstance(exc, OSError) and exc.errno in (errno.ENOSPC, errno.EDQUOT):
        line, code = (f"disk full: {exc} (free some space, or choose an --out on another "
                      f"disk); --out was not changed", EXIT_INTERNAL)
    elif isinstance(exc, MemoryError):
        line, code = (f"out of memory{': ' + str(exc) if str(exc) else ''} (shorten T, raise "
                      f"log_every or lower --max-log-bytes)", EXIT_INTERNAL)
    elif isinstance(exc, OSError):
        line, code = (f"system error: {exc} (check the path, its permissions and the free "
                      f"space)", EXIT_INTERNAL)
    elif isinstance(exc, OverflowError):
        line, code = f"numerical overflow: {exc} ({hint})", EXIT_INTERNAL
    else:
        line, code = (f"internal error: {type(exc).__name__}: {exc} ({hint}, and please "
                      f"report it)", EXIT_INTERNAL)
    print(f"rehabgp: {' '.join(line.split())}", file=sys.stderr)
    return code


def _interrupt(signum, frame):
    raise KeyboardInterrupt


def main(argv: list[str] | None = None) -> int:
    """Entry point of the ``rehabgp`` console script; returns the exit code."""
    parser = build_parser()
    args = parser.parse_args(argv)
    debug = args.debug or os.environ.get("REHABGP_DEBUG", "") not in ("", "0")
    main_thread = threading.current_thread() is threading.main_thread()
    # a SIGTERM (kill, a job scheduler) cleans up like Ctrl-C instead of leaving the temporary
    # folder behind
    previous = signal.signal(signal.SIGTERM, _interrupt) if main_thread else None
    try:
        with warnings.catch_warnings():
            warnings.showwarning = _one_line_warning
            # rehabgp's own deprecations (a renamed configuration key) are shown, once each
            warnings.filterwarnings("default", message=r".* is deprecated since rehabgp",
                                    category=DeprecationWarning)
            try:
                run = args.plan(args)
            except (Exception, KeyboardInterrupt) as exc:
                return _report(exc, debug, validating=True)
            try:
                run()
            except (Exception, KeyboardInterrupt) as exc:
                return _report(exc, debug, validating=False)
        return 0
    finally:
        if main_thread:
            signal.signal(signal.SIGTERM, previous)


if __name__ == "__main__":
    sys.exit(main())

