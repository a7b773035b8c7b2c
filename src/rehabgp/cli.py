"""Command-line interface: a thin layer over the public API.

``rehabgp simulate`` runs one closed loop; ``rehabgp reproduce`` the paper's examples;
``rehabgp run CONFIG.toml`` an experiment described in a file. Errors print one line and exit
non-zero (2 for invalid input, 1 for a run that failed).
"""

from __future__ import annotations

import argparse
import sys
import warnings
from pathlib import Path

__all__ = ["main"]


class CliError(Exception):
    """An error reported as one line, with an exit code."""

    def __init__(self, message: str, code: int = 2) -> None:
        super().__init__(message)
        self.code = code


def _prepare_out(out: str, force: bool) -> Path:
    """Check the output folder; it is created only when the first output is written."""
    path = Path(out)
    if path.exists() and not path.is_dir():
        raise CliError(f"--out {out} exists and is not a folder")
    if path.is_dir() and any(path.iterdir()) and not force:
        raise CliError(f"--out {out} already holds files; pass --force to replace them")
    return path


def _one_line_warning(message, category, filename, lineno, file=None, line=None):
    print(f"rehabgp: warning: {message}", file=sys.stderr)


def _cmd_simulate(args: argparse.Namespace) -> int:
    import rehabgp as rg

    out = _prepare_out(args.out, args.force)
    estimator = rg.FiniteTimeEstimator() if args.estimator else None
    controller = None if args.controller == "none" else rg.FeedbackLinearization(
        compensation=args.compensation)
    sensor = rg.Sensor(noise_q=args.noise_q, noise_qd=args.noise_qd)
    result = rg.simulate(
        args.T, args.dt, dynamics=args.dynamics, controller=controller, estimator=estimator,
        sensor=sensor, control_dt=args.control_dt, torque_limit=args.torque_limit,
        log_every=args.log_every, seed=args.seed, method=args.method,
        progress=not args.quiet,
    )
    result.save(out / "result.npz")
    result.to_csv(out / "result.csv")
    result.plot(out / "states.png")
    if not args.quiet:
        print(f"simulated {args.T} s of {args.dynamics!r} in {result.metadata['wall_seconds']:.2f}"
              f" s; wrote {out / 'result.npz'}, result.csv and states.png")
    return 0


def _cmd_reproduce(args: argparse.Namespace) -> int:
    from rehabgp.experiments import reproduce

    out = _prepare_out(args.out, args.force)
    reproduce(args.example, out, quiet=args.quiet, print_summary=not args.quiet)
    return 0


def _cmd_run(args: argparse.Namespace) -> int:
    from rehabgp.experiments import load_config, run_experiment

    config = load_config(args.config)
    out = _prepare_out(args.out, args.force)
    run_experiment(config, out, quiet=args.quiet, print_summary=not args.quiet)
    return 0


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


def build_parser() -> argparse.ArgumentParser:
    """The argument parser of the ``rehabgp`` command."""
    from rehabgp import SCENARIOS, __version__

    parser = _Parser(
        prog="rehabgp",
        description="Identification and control of a 2-DoF knee rehabilitation robot with "
        "unknown dynamics (finite-time estimator + universal-kriging GP).",
    )
    parser.add_argument("--version", action="version", version=f"rehabgp {__version__}")
    sub = parser.add_subparsers(dest="command", required=True, metavar="COMMAND")

    common = argparse.ArgumentParser(add_help=False)
    common.add_argument("--out", required=True, metavar="DIR",
                        help="output folder (created if missing)")
    common.add_argument("--force", action="store_true",
                        help="write into a non-empty output folder, replacing earlier outputs")
    common.add_argument("--quiet", action="store_true",
                        help="no progress bar and no summary on the terminal")

    sim = sub.add_parser(
        "simulate", parents=[common],
        help="simulate the robot in closed loop and write the result, a CSV and a figure",
        description="Simulate the robot under feedback linearisation with a named unknown "
        "dynamics scenario; writes DIR/result.npz (lossless), DIR/result.csv and "
        "DIR/states.png (q, qd and tau over time).",
    )
    sim.add_argument("--dynamics", default="eq35", choices=sorted(SCENARIOS),
                     help="unknown dynamics scenario (default: eq35, the paper's eq. 35)")
    sim.add_argument("--T", type=_positive_float, default=20.0,
                     help="simulated duration in s (default 20)")
    sim.add_argument("--dt", type=_positive_float, default=1e-4,
                     help="integration step in s (default 1e-4)")
    sim.add_argument("--control-dt", type=_positive_float, default=1e-3,
                     help="controller/estimator period in s, a multiple of --dt (default 1e-3)")
    sim.add_argument("--method", choices=("rk4", "euler"), default="rk4",
                     help="integration scheme (default rk4)")
    sim.add_argument("--controller", choices=("fl", "none"), default="fl",
                     help="fl: feedback linearisation tracking eq. 37; none: zero torque")
    sim.add_argument("--compensation", choices=("none", "fte", "oracle"), default="none",
                     help="compensation term of the controller (default none)")
    sim.add_argument("--no-estimator", dest="estimator", action="store_false",
                     help="do not run the finite-time estimator")
    sim.add_argument("--noise-q", type=float, default=0.0,
                     help="standard deviation of the angle noise in rad (default 0)")
    sim.add_argument("--noise-qd", type=float, default=0.0,
                     help="standard deviation of the rate noise in rad/s (default 0)")
    sim.add_argument("--torque-limit", type=_positive_float, default=None,
                     help="symmetric actuator torque limit in N m (default none)")
    sim.add_argument("--log-every", type=int, default=1,
                     help="log every N-th control tick (default 1)")
    sim.add_argument("--seed", type=int, default=0, help="seed of the sensor noise (default 0)")
    sim.set_defaults(func=_cmd_simulate)

    rep = sub.add_parser(
        "reproduce", parents=[common],
        help="reproduce the paper's examples (figures, data and metrics.json)",
        description="Run the paper's examples from their shipped configurations: example1 "
        "(continuous dynamics, eq. 35), example2 (discontinuous, eq. 36), example3 (control "
        "with the identified model), or all. Writes DIR/<example>/ with metrics.json, the "
        "data (npz) and PNG figures, and prints a summary table.",
    )
    rep.add_argument("example", choices=("example1", "example2", "example3", "all"),
                     help="which example to run")
    rep.set_defaults(func=_cmd_reproduce)

    run = sub.add_parser(
        "run", parents=[common],
        help="run an identification and/or control experiment described in a TOML file",
        description="Run the experiment of a TOML configuration (schema in the README) and "
        "write the same outputs as 'reproduce'.",
    )
    run.add_argument("config", help="path of the TOML configuration")
    run.set_defaults(func=_cmd_run)
    return parser


def main(argv: list[str] | None = None) -> int:
    """Entry point of the ``rehabgp`` console script."""
    parser = build_parser()
    args = parser.parse_args(argv)
    from rehabgp import SimulationDiverged

    with warnings.catch_warnings():
        warnings.showwarning = _one_line_warning
        try:
            return args.func(args)
        except CliError as exc:
            print(f"rehabgp: error: {exc}", file=sys.stderr)
            return exc.code
        except SimulationDiverged as exc:
            print(f"rehabgp: run failed: {exc}", file=sys.stderr)
            return 1
        except (ValueError, TypeError) as exc:
            print(f"rehabgp: error: {exc}", file=sys.stderr)
            return 2
        except KeyboardInterrupt:
            print("rehabgp: interrupted", file=sys.stderr)
            return 130


if __name__ == "__main__":
    sys.exit(main())
