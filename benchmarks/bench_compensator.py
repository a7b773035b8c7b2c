"""Per-call latency of ``rehabgp.Compensator.step`` against scikit-learn (issue 14).

Data: d = 3 inputs (t, q1, q2 as in the paper), two outputs (h of joints 1 and 2, smooth
functions plus white noise of 5 % of their range, seeded), n = 1000 samples. Models:

- rehabgp exact ``UniversalKriging`` (constant trend, nugget estimated, one optimiser start);
- rehabgp sparse ``SparseUniversalKriging`` (m = 100 k-means++ inducing points, one start);
- scikit-learn ``GaussianProcessRegressor`` (C * RBF(ARD) + White, normalize_y) with the
  hyperparameters fixed to the exact model's first output (``optimizer=None``; its fit only
  factorises): one model for both outputs, so its ``predict`` serves both in one call.

Timed, one call at a time with ``time.perf_counter_ns`` around it, cycling over 1000 query
points inside the data: ``Compensator.step(t, q, qd)`` from Python with mean and std (the
"confident" mode, so the std is used), ``calls`` calls per model (default 10^5), and
scikit-learn's ``predict(x, return_std=True)`` on one point, ``baseline_calls`` calls (default
10^4: it is about 50-100 times slower). Also printed: the same kernel called from a numba loop
(``compensator_step``; no Python in between; the fastest of 200 timed chunks of 100 calls,
of 50 chunks of 10 calls for the exact model's std, per call), as the floor of the Python
call, and the exact model's "mean" mode without the std. BLAS runs on one thread for every
method.

Usage::

    python benchmarks/bench_compensator.py
    python benchmarks/bench_compensator.py --calls 20000 --baseline-calls 2000   # quicker

The last line is ``step_median_us=.. step_p99_us=..`` for the sparse model (targets: median
<= 10 us, p99 <= 30 us).
"""

from __future__ import annotations

import argparse
import time
import warnings

import numba
import numpy as np
from threadpoolctl import threadpool_limits

import rehabgp as rg
from rehabgp.control import compensator_step
from rehabgp.gp import SparseUniversalKriging, UniversalKriging

N, M_SPARSE, FEATURES = 1000, 100, ("t", "q1", "q2")


def make_data(n, seed=0):
    rng = np.random.default_rng(seed)
    X = np.column_stack([rng.uniform(0, 40, n), rng.uniform(-0.6, 0.6, (n, 2))])
    t, q1, q2 = X.T
    H = np.column_stack([np.sin(t) + 0.5 * np.cos(q1 + q2) + q1, 2 * np.cos(t) * q2 + 0.5])
    Y = H + 0.05 * np.ptp(H, axis=0) * rng.standard_normal(H.shape)
    return X, Y


def sklearn_fixed(gp, X, Y):
    """scikit-learn's GPR with the exact model's first-output hyperparameters, not optimised."""
    from sklearn.gaussian_process import GaussianProcessRegressor
    from sklearn.gaussian_process.kernels import RBF, ConstantKernel, WhiteKernel

    omega = np.asarray(gp.omega_)[0]
    scale = np.std(Y[:, 0])
    kern = (ConstantKernel(gp.sigma2_[0] / scale**2) * RBF(1.0 / np.sqrt(2.0 * omega))
            + WhiteKernel(gp.sigma2_[0] * gp.nugget_[0] / scale**2))
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        return GaussianProcessRegressor(kern, normalize_y=True, optimizer=None).fit(X, Y)


def per_call(fn, args, calls):
    """Latencies (us) of ``fn(*args[i % len(args)])``, one timed call at a time."""
    out = np.empty(calls)
    clock = time.perf_counter_ns
    k = len(args)
    for i in range(min(calls, 1000)):  # warm up
        fn(*args[i % k])
    for i in range(calls):
        a = args[i % k]
        t0 = clock()
        fn(*a)
        out[i] = clock() - t0
    return out / 1e3


@numba.njit
def _kernel_loop(model, work, out, t, q, qd):
    for i in range(t.shape[0]):
        compensator_step(model, work, t[i], q[i, 0], q[i, 1], qd[i, 0], qd[i, 1], out)


def kernel_us(comp, t, q, qd, chunk=100, repeats=200):
    """The kernel inside a numba loop: the fastest of ``repeats`` timed chunks of ``chunk``
    calls, per call (us); short chunks, so that some run without being preempted."""
    work, out = comp.workspace()
    _kernel_loop(comp.model, work, out, t[:chunk], q[:chunk], qd[:chunk])
    best = np.inf
    for r in range(repeats):
        i = (r * chunk) % (t.size - chunk + 1)
        args = (t[i:i + chunk], q[i:i + chunk], qd[i:i + chunk])
        t0 = time.perf_counter()
        _kernel_loop(comp.model, work, out, *args)
        best = min(best, (time.perf_counter() - t0) / chunk)
    return best * 1e6


def stats(lat):
    return np.median(lat), np.percentile(lat, 99), np.percentile(lat, 99.9)


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--calls", type=int, default=100_000)
    ap.add_argument("--baseline-calls", type=int, default=10_000)
    args = ap.parse_args(argv)
    X, Y = make_data(N)
    Xq, _ = make_data(1000, seed=1)
    tq = Xq[:, 0].copy()
    qq = np.ascontiguousarray(Xq[:, 1:3])
    qdq = np.zeros_like(qq)
    params = rg.RobotParams.default()
    print(f"n = {N}, d = 3, 2 outputs; sparse m = {M_SPARSE}; step: {args.calls} calls, "
          f"scikit-learn: {args.baseline_calls} calls; latencies in us")
    print(f"{'model':34s}{'median':>9s}{'p99':>9s}{'p99.9':>9s}{'numba (min)':>12s}")
    with threadpool_limits(1):
        started = time.perf_counter()
        exact = UniversalKriging(n_restarts=0, random_state=0).fit(X, Y)
        sparse = SparseUniversalKriging(n_inducing=M_SPARSE, n_restarts=0,
                                        random_state=0).fit(X, Y)
        skl = sklearn_fixed(exact, X, Y)
        fit_s = time.perf_counter() - started
        step_args = [(float(tq[i]), qq[i], qdq[i]) for i in range(tq.size)]
        cases = {  # name: (label, compensator)
            "exact": (f"Compensator.step exact n={N}",
                      rg.Compensator(exact, FEATURES, params, mode="confident")),
            "exact_mean": ("  the same, mean only (no std)",
                           rg.Compensator(exact, FEATURES, params, with_std=False)),
            "sparse": (f"Compensator.step sparse m={M_SPARSE}",
                       rg.Compensator(sparse, FEATURES, params, mode="confident")),
        }
        results = {}
        for name, (label, comp) in cases.items():
            # the step is the model's prediction (checked on the query points)
            mean, std = comp.gp.predict(Xq[:50], return_std=True)
            for i in range(50):
                comp.step(*step_args[i])
                assert np.allclose(comp.out[4:6], mean[i], rtol=1e-8, atol=1e-10)
                assert not comp.with_std or np.allclose(comp.out[2:4], std[i], rtol=1e-6,
                                                        atol=1e-10)
            results[name] = stats(per_call(comp.step, step_args, args.calls))
            k = (kernel_us(comp, tq, qq, qdq, chunk=10, repeats=50) if name == "exact"
                 else kernel_us(comp, tq, qq, qdq))
            print(f"{label:34s}" + "".join(f"{v:9.2f}" for v in results[name]) + f"{k:12.2f}")
        sk_args = [(Xq[i:i + 1],) for i in range(tq.size)]
        lat = per_call(lambda x: skl.predict(x, return_std=True), sk_args, args.baseline_calls)
        sk = stats(lat)
        print(f"{'sklearn predict(1 pt, std) n=1000':34s}" + "".join(f"{v:9.2f}" for v in sk)
              + f"{'-':>12s}")
    med, p99 = results["sparse"][:2]
    print(f"(fits {fit_s:.1f} s; sparse step {sk[0] / med:.0f}x faster than scikit-learn's "
          f"median, exact {sk[0] / results['exact'][0]:.1f}x)")
    print(f"step_median_us={med:.2f} step_p99_us={p99:.2f}")


if __name__ == "__main__":
    main()
