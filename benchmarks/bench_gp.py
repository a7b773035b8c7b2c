"""Benchmark of rehabgp.gp.UniversalKriging against scikit-learn and SMT (issue 4).

For n in {250, 500, 1000, 2000}, d = 3 and noisy data (smooth signal + white noise of std 10 % of
its range, seeded), fit time and test RMSE (against the noise-free signal) side by side, in the
same run, for

* rehabgp UniversalKriging (constant trend, nugget estimated, normalize=True),
* scikit-learn GaussianProcessRegressor(ConstantKernel * RBF(ARD) + WhiteKernel, normalize_y),
* SMT KRG(constant, squar_exp, eval_noise=True),

all with the same number of optimiser starts and the same number of BLAS threads (default 1:
on a shared 2-core machine OpenBLAS threads slowed every method's factorisations 50-100x; rehabgp
uses one thread internally, see ``rehabgp.gp.kriging.BLAS_THREADS``); then the single-point
prediction latency at n = 1000 of the compiled predictor (from a numba loop and from Python)
against sklearn's ``predict`` on one point.

Usage::

    python benchmarks/bench_gp.py            # full run (several minutes on 2 cores)
    python benchmarks/bench_gp.py --quick    # n in {250, 1000}, no SMT at n = 1000
    python benchmarks/bench_gp.py --blas-threads 2   # let sklearn/SMT (and rehabgp) use 2

The last line printed is ``fit_speedup_vs_sklearn_n1000=<x> predict_us_n1000=<us>``, where
``predict_us_n1000`` is the mean-only compiled call averaged over 10 000 calls in a numba loop
(best of 7 such repeats; the median is printed too).
"""

from __future__ import annotations

import argparse
import contextlib
import io
import time
import warnings

import numba
import numpy as np
from threadpoolctl import threadpool_limits

import rehabgp.gp.kriging as kriging
from rehabgp.gp import UniversalKriging, predict_mean_point, predict_point

D = 3
STARTS = 3  # optimiser starts for every method (first + 2 restarts)


def signal(X):
    return np.sin(2.0 * X[:, 0]) + 0.5 * X[:, 1] ** 2 + np.cos(1.5 * X[:, 2]) * X[:, 0]


def make_data(n, seed):
    rng = np.random.default_rng(seed)
    X = rng.uniform(-1.0, 1.0, (n, D))
    f = signal(X)
    y = f + 0.1 * np.ptp(f) * rng.standard_normal(n)
    Xt = rng.uniform(-1.0, 1.0, (2000, D))
    return X, y, Xt, signal(Xt)


def rmse(a, b):
    return float(np.sqrt(np.mean((a - b) ** 2)))


def fit_ours(X, y):
    return UniversalKriging(n_restarts=STARTS - 1, random_state=0).fit(X, y)


def fit_sklearn(X, y):
    from sklearn.gaussian_process import GaussianProcessRegressor
    from sklearn.gaussian_process.kernels import RBF, ConstantKernel, WhiteKernel

    kern = ConstantKernel() * RBF(np.ones(D)) + WhiteKernel(1e-2)
    gpr = GaussianProcessRegressor(kern, normalize_y=True, n_restarts_optimizer=STARTS - 1,
                                   random_state=0)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        return gpr.fit(X, y)


class _SMT:
    def __init__(self, X, y):
        from smt.surrogate_models import KRG

        self.sm = KRG(poly="constant", corr="squar_exp", eval_noise=True, n_start=STARTS,
                      print_global=False, seed=0)
        self.sm.set_training_values(X, y)
        # SMT prints every failed Cholesky with the full eigenvalue list (and computes it, which
        # is part of its fit time); keep it off the report
        with warnings.catch_warnings(), contextlib.redirect_stdout(io.StringIO()):
            warnings.simplefilter("ignore")
            self.sm.train()

    def predict(self, X):
        return self.sm.predict_values(X)[:, 0]


def timed(fn, *args):
    t0 = time.perf_counter()
    out = fn(*args)
    return out, time.perf_counter() - t0


@numba.njit
def _mean_loop(Z, reps, Xs, x_shift, x_scale, omega, alpha, beta, code, y_shift, y_scale, out):
    acc = 0.0
    for _ in range(reps):
        for i in range(Z.shape[0]):
            predict_mean_point(Z[i], Xs, x_shift, x_scale, omega, alpha, beta, code, y_shift,
                               y_scale, out)
            acc += out[0]
    return acc


@numba.njit
def _std_loop(Z, reps, Xs, x_shift, x_scale, omega, alpha, beta, code, y_shift, y_scale, chol,
              ft, gchol, sigma2, nugget, r, u, mo, so):
    acc = 0.0
    for _ in range(reps):
        for i in range(Z.shape[0]):
            predict_point(Z[i], Xs, x_shift, x_scale, omega, alpha, beta, code, y_shift, y_scale,
                          chol, ft, gchol, sigma2, nugget, False, r, u, mo, so)
            acc += so[0]
    return acc


def latency(model, gpr, Xt):
    """Per-point latencies in microseconds."""
    arrs, sarrs = model.compiled_arrays(), model.compiled_std_arrays()
    n, p = arrs[0].shape[0], arrs[5].shape[1]
    Z = np.ascontiguousarray(Xt[:200])
    out = np.empty(1)
    bufs = (np.empty(n), np.empty(p), np.empty(1), np.empty(1))
    _mean_loop(Z, 1, *arrs, out)  # compile
    _std_loop(Z, 1, *arrs, *sarrs, *bufs)
    def per_call(fn, *a, reps, repeats=7):
        times = []
        for _ in range(repeats):
            t0 = time.perf_counter()
            fn(*a)
            times.append((time.perf_counter() - t0) / (reps * len(Z)) * 1e6)
        return min(times), float(np.median(times))

    mean_numba = per_call(_mean_loop, Z, 50, *arrs, out, reps=50)
    std_numba = per_call(_std_loop, Z, 2, *arrs, *sarrs, *bufs, reps=2, repeats=3)
    fp = model.fast_predictor()
    fp(Z[0])

    def py_loop():
        for z in Z:
            fp(z)

    mean_py = per_call(lambda: [py_loop() for _ in range(10)], reps=10, repeats=3)
    gpr.predict(Z[:1])
    t0 = time.perf_counter()
    for z in Z[:100]:
        gpr.predict(z[None, :])
    sk = (time.perf_counter() - t0) / 100 * 1e6
    # agreement check of the compiled path with predict()
    fp_err = max(abs(fp(z) - m) for z, m in zip(Z[:20], model.predict(Z[:20])))
    return mean_numba, std_numba, mean_py, sk, fp_err


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true", help="n in {250, 1000}, no SMT at 1000")
    ap.add_argument("--no-smt", action="store_true", help="skip SMT entirely")
    ap.add_argument("--blas-threads", type=int, default=1, help="BLAS threads for all methods")
    args = ap.parse_args(argv)
    kriging.BLAS_THREADS = args.blas_threads
    with threadpool_limits(args.blas_threads, user_api="blas"):
        run(args)


def run(args):
    ns = [250, 1000] if args.quick else [250, 500, 1000, 2000]
    smt_max = 250 if args.quick else 1000

    # warm up numba compilation outside the timings
    fit_ours(*make_data(30, 0)[:2])

    print(f"d={D}, noise std = 10% of range, {STARTS} optimiser starts and {args.blas_threads} "
          "BLAS thread(s) for every method;\ntimes in s, RMSE vs the noise-free signal on 2000 "
          "test points")
    head = f"{'n':>5} | {'ours fit':>8} {'rmse':>7} | {'sklearn':>8} {'rmse':>7} | " \
           f"{'SMT':>8} {'rmse':>7} | {'speedup':>7}"
    print(head)
    print("-" * len(head))
    results = {}
    for n in ns:
        X, y, Xt, ft = make_data(n, seed=n)
        ours, t_ours = timed(fit_ours, X, y)
        gpr, t_sk = timed(fit_sklearn, X, y)
        r_ours, r_sk = rmse(ours.predict(Xt), ft), rmse(gpr.predict(Xt), ft)
        if args.no_smt or n > smt_max:
            smt_txt = f"{'skipped':>8} {'':>7}"
        else:
            sm, t_smt = timed(_SMT, X, y)
            smt_txt = f"{t_smt:8.2f} {rmse(sm.predict(Xt), ft):7.4f}"
        speed = t_sk / t_ours
        results[n] = (ours, gpr, Xt, speed, r_ours, r_sk)
        print(f"{n:5d} | {t_ours:8.2f} {r_ours:7.4f} | {t_sk:8.2f} {r_sk:7.4f} | {smt_txt} | "
              f"{speed:6.1f}x", flush=True)

    ours, gpr, Xt, speed, r_ours, r_sk = results[1000]
    mean_numba, std_numba, mean_py, sk, err = latency(ours, gpr, Xt)
    print()
    print("single-point prediction at n=1000 (microseconds per call; best / median of repeats):")
    print(f"  compiled mean, called from a numba loop : {mean_numba[0]:9.2f} / {mean_numba[1]:.2f}")
    print(f"  compiled mean+std, from a numba loop    : {std_numba[0]:9.2f} / {std_numba[1]:.2f}")
    print(f"  FastPredictor(z) from Python (mean)     : {mean_py[0]:9.2f} / {mean_py[1]:.2f}")
    print(f"  scikit-learn predict on one point       : {sk:9.2f}")
    print(f"  max |fast - predict| over 20 points     : {err:.2e}")
    print(f"  fit at n=1000: {speed:.1f}x faster than sklearn, test RMSE {r_ours:.4f} "
          f"vs {r_sk:.4f}")
    print(f"fit_speedup_vs_sklearn_n1000={speed:.2f} predict_us_n1000={mean_numba[0]:.2f}")


if __name__ == "__main__":
    main()
