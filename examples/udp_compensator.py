"""A fixed-rate control loop with rehabgp.Compensator against a stand-in robot over UDP.

The stand-in robot is another process on 127.0.0.1: for every torque packet it integrates the
plant (rehabgp's robot model plus the paper's eq. 35 as the unknown dynamics, RK4 at 10 kHz)
over one control period and answers with the new state. The controller runs at ``--rate``
Hz on a wall-clock schedule (a tick that overruns its period is counted, and the loop
resumes at the next free slot; the robot is lockstep, one period per packet): each tick
applies the feedback linearisation of the nominal model *without* compensation plus
``Compensator.step``'s torque, sends it and waits for the state. It reports the compute time
of the step, the UDP round trip and the tick's wake-up lateness against its schedule
(jitter), as percentiles, the overruns and the tracking error.

    python examples/udp_compensator.py                  # fits a small sparse GP first
    python examples/udp_compensator.py gp.npz --seconds 5 --rate 1000

``gp.npz``: a GP of h on (t, q1, q2) whose saved info names its features and robot
parameters (the pipeline's ``gp.npz``, e.g. ``rehabgp reproduce example3``).
"""

from __future__ import annotations

import argparse
import math
import multiprocessing as mp
import socket
import struct
import time

import numpy as np
from numba import njit

import rehabgp as rg
from rehabgp.control.compensator import MODES
from rehabgp.control.feedback_linearization import fl_torque
from rehabgp.core.integrators import rk4_step
from rehabgp.dynamics.kernels import ScenarioParams, eq35_h
from rehabgp.gp import SparseUniversalKriging
from rehabgp.robot import kernels as K

TORQUE = struct.Struct("<q2d")  # tick, tau1, tau2 (tick -1: stop)
STATE = struct.Struct("<q5d")  # tick, t, q1, q2, qd1, qd2
SUBSTEPS_PER_S = 10_000


@njit(cache=True)
def _qdd(t, q1, q2, qd1, qd2, tau1, tau2, a):
    p, y = a
    mv = p.mv
    y[0], y[1], y[2], y[3] = q1, q2, qd1, qd2
    h1, h2 = eq35_h(t, y, p, y[:0])
    a1, a2 = K.acceleration(mv, q1, q2, qd1, qd2, tau1, tau2, h1, h2)
    return qd1, qd2, a1, a2


@njit(cache=True)
def _advance(p, y, x, t, dt, n, tau1, tau2):
    """``n`` RK4 steps of ``dt`` from the state ``x`` (4,) at ``t``, torque held; in place."""
    q1, q2, qd1, qd2 = x[0], x[1], x[2], x[3]
    for k in range(n):
        q1, q2, qd1, qd2 = rk4_step(_qdd, t + k * dt, dt, q1, q2, qd1, qd2, tau1, tau2, (p, y))
    x[0], x[1], x[2], x[3] = q1, q2, qd1, qd2


def robot(conn, period: float, timeout: float) -> None:
    """The stand-in robot: answer each torque packet with the state one period later."""
    p = ScenarioParams(rg.RobotParams.default().packed(), np.zeros(0))
    x, y = np.zeros(4), np.zeros(4)
    n = max(1, round(period * SUBSTEPS_PER_S))
    _advance(p, y, x, 0.0, period / n, 1, 0.0, 0.0)  # compile before reporting ready
    x[:] = 0.0
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as sock:
        sock.bind(("127.0.0.1", 0))
        sock.settimeout(timeout)
        conn.send(sock.getsockname()[1])
        t = 0.0
        while True:
            try:
                data, peer = sock.recvfrom(64)
            except TimeoutError:
                return
            tick, tau1, tau2 = TORQUE.unpack(data)
            if tick < 0:
                return
            _advance(p, y, x, t, period / n, n, tau1, tau2)
            t = (tick + 1) * period
            sock.sendto(STATE.pack(tick, t, *x), peer)


def quick_gp(seconds: float = 20.0):
    """A sparse GP of h(t, q1, q2) identified as in the README (FTE samples on eq. 35)."""
    est = rg.FiniteTimeEstimator(kd=20, nu=6, eps=5, power=(3, 5))
    res = rg.simulate(seconds, dt=1e-4, control_dt=1e-4, dynamics="eq35",
                      controller=rg.FeedbackLinearization(), estimator=est,
                      sampler=rg.IntegrateAndDump(10.0), seed=0, log_every=10)
    data = rg.IntegrateAndDump(10.0).samples(res, discard_before="bound")
    gp = SparseUniversalKriging(n_inducing=50, n_restarts=0, random_state=0)
    return gp.fit(data.X, data.Y)


def percentiles(x) -> str:
    p = np.percentile(x, [50, 99, 99.9]) if len(x) else [np.nan] * 3
    return (f"median {p[0]:8.1f}  p99 {p[1]:8.1f}  p99.9 {p[2]:8.1f}  "
            f"max {np.max(x) if len(x) else np.nan:8.1f}")


def control(comp, seconds: float, rate: float, port: int, compensate: bool = True) -> dict:
    """Run the fixed-rate loop against the robot on ``port``; returns the measurements (us)."""
    period = 1.0 / rate
    ref = rg.paper_reference()
    coeffs, mv = ref.coeffs(), comp.params.packed()
    n_ticks = round(seconds * rate)
    compute, rtt, late = (np.empty(n_ticks) for _ in range(3))
    log = np.empty((n_ticks, 3))  # t, q1, q2 after each tick
    x, t = np.zeros(4), 0.0
    q, qd = x[0:2], x[2:4]  # views: step reads the current state without copies
    fl_torque(mv, coeffs, 30.0, 10.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0)  # compile
    comp.step(0.0, q, qd)
    clock = time.perf_counter
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as sock:
        sock.connect(("127.0.0.1", port))
        sock.settimeout(1.0)
        start = clock() + 0.01
        deadline, missed = start, 0
        for k in range(n_ticks):
            while (now := clock()) < deadline:  # sleep most of the wait, spin the rest
                if deadline - now > 2e-4:
                    time.sleep(deadline - now - 2e-4)
            late[k] = now - deadline
            c0 = clock()
            tau1, tau2 = fl_torque(mv, coeffs, 30.0, 10.0, t, x[0], x[1], x[2], x[3], 0.0, 0.0)
            if compensate:
                tau_comp, _ = comp.step(t, q, qd)
                tau1, tau2 = tau1 + tau_comp[0], tau2 + tau_comp[1]
            s0 = clock()
            compute[k] = s0 - c0
            sock.send(TORQUE.pack(k, tau1, tau2))
            _, t, *state = STATE.unpack(sock.recv(64))
            rtt[k] = clock() - s0
            x[:] = state
            log[k] = t, x[0], x[1]
            deadline += period
            if clock() > deadline:  # overran the period: count it, resume at the next slot
                missed += 1
                deadline = start + math.ceil((clock() - start) / period) * period
        sock.send(TORQUE.pack(-1, 0.0, 0.0))
    after = slice(int(rate), None) if n_ticks > 2 * rate else slice(None)
    err = np.linalg.norm(log[:, 1:] - ref(log[:, 0])[0], axis=1)
    return {"compute": compute * 1e6, "rtt": rtt * 1e6, "late": late * 1e6,
            "missed": missed,
            "rms_error": float(np.sqrt(np.mean(err[after] ** 2))), "ticks": n_ticks}


def run(comp, seconds: float, rate: float, compensate: bool = True) -> dict:
    """Start the robot process, run the loop, stop the robot."""
    ctx = mp.get_context("spawn")
    parent, child = ctx.Pipe()
    proc = ctx.Process(target=robot, args=(child, 1.0 / rate, 5.0), daemon=True)
    proc.start()
    try:
        if not parent.poll(120):
            raise RuntimeError("the stand-in robot did not start")
        return control(comp, seconds, rate, parent.recv(), compensate)
    finally:
        proc.join(10)
        if proc.is_alive():
            proc.terminate()


def main(argv=None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("gp", nargs="?", help="saved GP (gp.npz); default: fit a small one")
    ap.add_argument("--seconds", type=float, default=3.0)
    ap.add_argument("--rate", type=float, default=1000.0)
    ap.add_argument("--mode", choices=MODES, default="mean")
    ap.add_argument("--no-compensation", action="store_true",
                    help="the same loop without the compensator's torque (for comparison)")
    args = ap.parse_args(argv)
    if args.gp:
        comp = rg.Compensator.load(args.gp, mode=args.mode)
    else:
        print("fitting a small sparse GP (20 s identification run) ...", flush=True)
        comp = rg.Compensator(quick_gp(), ("t", "q1", "q2"), rg.RobotParams.default(),
                              mode=args.mode)
    print(comp)
    r = run(comp, args.seconds, args.rate, not args.no_compensation)
    print(f"{r['ticks']} ticks at {args.rate:g} Hz over UDP on 127.0.0.1, times in us:")
    print(f"  compute (FL + step)  {percentiles(r['compute'])}")
    print(f"  UDP round trip       {percentiles(r['rtt'])}")
    print(f"  tick lateness        {percentiles(r['late'])}")
    print(f"  missed periods {r['missed']}; RMS tracking error {r['rms_error']:.2e} rad "
          f"({'with' if not args.no_compensation else 'without'} compensation)")


if __name__ == "__main__":
    main()
