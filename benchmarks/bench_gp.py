"""Benchmark of rehabgp.gp against scikit-learn, SMT and GPyTorch (issues 4, 8 and 10).

Every baseline runs in the same process on the same data, with the same number of BLAS (and
torch) threads (default 1: on a shared 2-core machine OpenBLAS threads slowed every method's
factorisations 50-100x; rehabgp uses one thread internally, see
``rehabgp.gp.factor.BLAS_THREADS``).

1. Exact fit, d = 3, noisy data (smooth signal + white noise of std 10 % of its range, seeded),
   n in {250, 500, 1000, 2000, 4000}: fit time and test RMSE (against the noise-free signal) of
   rehabgp UniversalKriging (constant trend, nugget estimated), scikit-learn
   GaussianProcessRegressor(C * RBF(ARD) + White, normalize_y), SMT KRG(constant, squar_exp,
   eval_noise) -- all with 3 optimiser starts -- and GPyTorch's ExactGP (ScaleKernel(RBF ARD),
   Gaussian likelihood, Adam lr 0.1, 100 iterations, float64, CPU). scikit-learn and GPyTorch
   are skipped above n = 2000 and SMT above 1000 (minutes per fit; the output says so).
2. Sparse fit, d = 4, n in {5000, 20000}: rehabgp SparseUniversalKriging (m = 100 k-means++
   inducing points) against GPyTorch SGPR (InducingPointKernel, the same m, Adam lr 0.1, 100
   iterations), with rehabgp's exact fit at n = 4000 as the accuracy reference, and the coverage
   of the 95 % interval of noisy held-out samples.
3. Streaming: ``update`` with one sample at n = 1000 (best and median of 5 x 39 single
   updates at n = 1001-1040, and amortised over 200 updates including the buffer growth)
   against its floors, timed interleaved with it: one BLAS ``dtrsv`` on the 4 MB factor (the
   new row of the Cholesky factor is one triangular solve), the update's own compiled forward
   solve, and one pass reading the factor (the memory-bandwidth bound); and a fresh
   ``optimize=False`` fit.
4. Single-point latency from a numba loop: exact mean at n = 1000 and sparse mean + std
   (m = 100, d = 4), against scikit-learn's ``predict`` on one point.

Usage::

    python benchmarks/bench_gp.py            # full run (~15 minutes on 2 cores)
    python benchmarks/bench_gp.py --quick    # n in {250, 1000}; sparse n = 5000 only
    python benchmarks/bench_gp.py --latency-only  # sections 3 and the exact mean of 4 only

The last line is ``fit_speedup_vs_sklearn_n1000=.. predict_us_n1000=..
fit_speedup_vs_sklearn_n2000=.. sparse_fit_s_n20000=.. update_us_n1000=.. dtrsv_floor_us_n1000=..
predict_std_us=.. update_median_us_n1000=.. dtrsv_floor_median_us_n1000=..
read_floor_median_us_n1000=..`` (point latencies: best of 7 repeats of 10 000 calls; update
and floors: best, and the medians where named).
"""

from __future__ import annotations

import argparse
import contextlib
import io
import time
import warnings

import numba
import numpy as np
from scipy.linalg import blas
from threadpoolctl import threadpool_limits

import rehabgp.gp.factor as factor
from rehabgp.gp import (
    SparseUniversalKriging,
    UniversalKriging,
    point_mean,
    point_mean_std,
    point_workspace,
)

STARTS = 3  # optimiser starts for every method (first + 2 restarts)
M_SPARSE = 100


def signal3(X):
    return np.sin(2.0 * X[:, 0]) + 0.5 * X[:, 1] ** 2 + np.cos(1.5 * X[:, 2]) * X[:, 0]


def signal4(X):
    return signal3(X) + 0.3 * np.sin(3.0 * X[:, 3])


def make_data(n, seed, d=3):
    rng = np.random.default_rng(seed)
    sig = signal3 if d == 3 else signal4
    X = rng.uniform(-1.0, 1.0, (n, d))
    f = sig(X)
    s = 0.1 * np.ptp(f)
    Xt = rng.uniform(-1.0, 1.0, (2000, d))
    ft = sig(Xt)
    return X, f + s * rng.standard_normal(n), Xt, ft, ft + s * rng.standard_normal(2000)


def rmse(a, b):
    return float(np.sqrt(np.mean((a - b) ** 2)))


def fit_ours(X, y):
    return UniversalKriging(n_restarts=STARTS - 1, random_state=0).fit(X, y)


def fit_sparse(X, y):
    return SparseUniversalKriging(n_inducing=M_SPARSE, n_restarts=STARTS - 1,
                                  random_state=0).fit(X, y)


def fit_sklearn(X, y):
    from sklearn.gaussian_process import GaussianProcessRegressor
    from sklearn.gaussian_process.kernels import RBF, ConstantKernel, WhiteKernel

    kern = ConstantKernel() * RBF(np.ones(X.shape[1])) + WhiteKernel(1e-2)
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
        # SMT prints every failed Cholesky with the full eigenvalue list; keep it off the report
        with warnings.catch_warnings(), contextlib.redirect_stdout(io.StringIO()):
            warnings.simplefilter("ignore")
            self.sm.train()

    def predict(self, X):
        return self.sm.predict_values(X)[:, 0]


def _gpytorch():
    try:
        import gpytorch
        import torch
    except ImportError as exc:
        return None, f"GPyTorch not installed ({exc}); pip install '.[bench]'"
    return (torch, gpytorch), ""


class _GPyTorch:
    """GPyTorch on CPU in float64: ExactGP, or SGPR with ``inducing`` points (Adam, 100 its)."""

    def __init__(self, X, y, inducing=None, iters=100):
        torch, gpytorch = _gpytorch()[0]
        self.torch = torch
        Xt = torch.as_tensor(X, dtype=torch.float64)
        self.mu, self.sd = float(y.mean()), float(y.std())
        yt = torch.as_tensor((y - self.mu) / self.sd, dtype=torch.float64)
        lik = gpytorch.likelihoods.GaussianLikelihood().double()

        class Model(gpytorch.models.ExactGP):
            def __init__(self):
                super().__init__(Xt, yt, lik)
                self.mean_module = gpytorch.means.ConstantMean()
                base = gpytorch.kernels.ScaleKernel(
                    gpytorch.kernels.RBFKernel(ard_num_dims=X.shape[1]))
                if inducing is None:
                    self.covar_module = base
                else:
                    Z = torch.as_tensor(inducing, dtype=torch.float64)
                    self.covar_module = gpytorch.kernels.InducingPointKernel(
                        base, inducing_points=Z.clone(), likelihood=lik)

            def forward(self, x):
                return gpytorch.distributions.MultivariateNormal(self.mean_module(x),
                                                                 self.covar_module(x))

        self.model, self.lik = Model().double(), lik
        self.model.train()
        lik.train()
        opt = torch.optim.Adam(self.model.parameters(), lr=0.1)
        mll = gpytorch.mlls.ExactMarginalLogLikelihood(lik, self.model)
        with gpytorch.settings.max_cholesky_size(10**6):  # Cholesky, not CG, as the others
            for _ in range(iters):
                opt.zero_grad()
                loss = -mll(self.model(Xt), yt)
                loss.backward()
                opt.step()
        self.model.eval()
        lik.eval()
        self.gpytorch = gpytorch

    def predict(self, X, return_std=False):
        torch = self.torch
        with torch.no_grad(), self.gpytorch.settings.fast_pred_var(False), \
                self.gpytorch.settings.max_cholesky_size(10**6):
            out = self.lik(self.model(torch.as_tensor(X, dtype=torch.float64)))
            mean = out.mean.numpy() * self.sd + self.mu
            if return_std:
                return mean, out.variance.sqrt().numpy() * self.sd
        return mean


def timed(fn, *args):
    t0 = time.perf_counter()
    out = fn(*args)
    return out, time.perf_counter() - t0


@numba.njit
def _mean_loop(Z, reps, pm, work, out):
    acc = 0.0
    for _ in range(reps):
        for i in range(Z.shape[0]):
            point_mean(pm, Z[i], work, out)
            acc += out[0]
    return acc


@numba.njit
def _std_loop(Z, reps, pm, work, mo, so):
    acc = 0.0
    for _ in range(reps):
        for i in range(Z.shape[0]):
            point_mean_std(pm, Z[i], work, mo, so)
            acc += so[0]
    return acc


def per_call_us(fn, Z, reps, *args, repeats=7):
    fn(Z, 1, *args)  # compile
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        fn(Z, reps, *args)
        times.append((time.perf_counter() - t0) / (reps * len(Z)) * 1e6)
    return min(times), float(np.median(times))


@numba.njit(fastmath={"reassoc", "contract"})
def _read_all(a, size):
    """Sum of ``a[:size]``: one vectorised pass, the time to stream the bytes in."""
    s = 0.0
    for i in range(size):
        s += a[i]
    return s


def streaming(ours, models=5, reps=40):
    """Update cost at n = 1000 and its floors, microseconds (best / median).

    On each of ``models`` fresh ``optimize=False`` fits at n = 1000, one update grows the
    buffers, then ``reps - 1`` single-sample updates (n 1001 .. 1000 + reps) are timed one by
    one, each interleaved with the floors on the same factor: one BLAS ``dtrsv`` (a Fortran copy
    of the factor), the compiled packed forward solve the update runs
    (``rehabgp.gp.factor.forward_solve``) and one pass reading the packed triangle (the memory
    bandwidth bound: its bytes must come in once per update). Also: the update followed by
    reading ``sigma2_`` (which rebuilds the lazily published attributes), the amortised cost of
    200 updates from a fresh fit (buffer growth included) and a fresh fit on n = 1001.
    """
    X, y = ours.X_train_, ours.y_train_[:, 0]

    def fresh(Xf, yf):
        return UniversalKriging(omega0=ours.omega_, nugget=ours.nugget_, optimize=False).fit(
            Xf, yf)

    rng = np.random.default_rng(1)
    Znew, ynew = rng.uniform(-1.0, 1.0, (200, X.shape[1])), rng.standard_normal(200)
    fresh(X[:50], y[:50]).update(Znew[:1], ynew[:1])  # load the compiled code outside the timings
    model = fresh(X, y)
    t0 = time.perf_counter()
    for i in range(200):
        model.update(Znew[i : i + 1], ynew[i : i + 1])
    amort = (time.perf_counter() - t0) / 200 * 1e6
    t = {k: [] for k in ("update", "dtrsv", "solve", "read", "update+publish")}
    rate = []  # GB/s of the read pass
    for rep in range(models):
        model = fresh(X, y)
        Lf = np.asfortranarray(model._L1[0])
        model.update(Znew[:1], ynew[:1])
        st = model._stream
        publish = rep % 2 == 1  # alternate models time the update with the attribute refresh
        for i in range(1, reps):
            n = st.n
            x = np.ones(1000)
            t0 = time.perf_counter()
            blas.dtrsv(Lf, x, lower=1, overwrite_x=1)
            t["dtrsv"].append(time.perf_counter() - t0)
            x = np.ones(n)
            t0 = time.perf_counter()
            factor.forward_solve(st.P[0], n, x)
            t["solve"].append(time.perf_counter() - t0)
            t0 = time.perf_counter()
            _read_all(st.P[0], factor.packed_size(n))
            t["read"].append(time.perf_counter() - t0)
            rate.append(8.0 * factor.packed_size(n) / t["read"][-1] / 1e9)
            t0 = time.perf_counter()
            model.update(Znew[i : i + 1], ynew[i : i + 1])
            if publish:
                _ = model.sigma2_  # the lazy attribute refresh is part of this timing
            t["update+publish" if publish else "update"].append(time.perf_counter() - t0)
    _, t_fresh = timed(fresh, np.vstack([X, Znew[:1]]), np.append(y, ynew[0]))
    stats = {k: (min(v) * 1e6, float(np.median(v)) * 1e6) for k, v in t.items()}
    return stats, float(np.median(rate)), amort, t_fresh


def report_streaming(ours):
    """Print section 3 (:func:`streaming`); returns its stats and the update and dtrsv pairs."""
    st, rate, amort, t_fresh = streaming(ours)
    upd, floor = st["update"], st["dtrsv"]
    print("\n3. streaming update at n=1000-1040 (one sample), microseconds (best / median):")
    print(f"  rehabgp update (one row of the factor + GLS) : {upd[0]:10.0f} / {upd[1]:.0f}")
    print(f"  the same, then reading sigma2_ (lazy refresh): {st['update+publish'][0]:10.0f} / "
          f"{st['update+publish'][1]:.0f}")
    print(f"  amortised, 200 updates from the fit (n 1000-1200, buffer growth included): "
          f"{amort:.0f}")
    print(f"  floor: one BLAS dtrsv, n=1000 (4 MB factor)  : {floor[0]:10.0f} / {floor[1]:.0f}")
    print(f"  floor: the update's packed forward solve     : {st['solve'][0]:10.0f} / "
          f"{st['solve'][1]:.0f}")
    print(f"  floor: one pass reading the packed factor    : {st['read'][0]:10.0f} / "
          f"{st['read'][1]:.0f}   ({rate:.1f} GB/s, median)")
    print(f"  fresh optimize=False fit on n=1001           : {t_fresh * 1e6:10.0f}")

    return st, upd, floor


def row(cells):
    return " | ".join(cells)


def exact_table(args, gpt):
    ns = [250, 1000] if args.quick else [250, 500, 1000, 2000, 4000]
    print(f"\n1. exact fit, d=3, {STARTS} optimiser starts (GPyTorch: Adam, 100 iterations); "
          "time [s] and test RMSE vs the noise-free signal (2000 points)")
    head = row([f"{'n':>5}", f"{'rehabgp':>8} {'rmse':>7}", f"{'sklearn':>8} {'rmse':>7}",
                f"{'SMT':>8} {'rmse':>7}", f"{'GPyTorch':>8} {'rmse':>7}",
                f"{'vs sklearn':>10}"])
    print(head)
    print("-" * len(head))
    res = {}
    skipped = []
    for n in ns:
        X, y, Xt, ft, _ = make_data(n, seed=n)
        ours, t_ours = timed(fit_ours, X, y)
        cells = [f"{n:5d}", f"{t_ours:8.2f} {rmse(ours.predict(Xt), ft):7.4f}"]
        speed = np.nan
        if n <= 2000:
            gpr, t_sk = timed(fit_sklearn, X, y)
            speed = t_sk / t_ours
            cells.append(f"{t_sk:8.2f} {rmse(gpr.predict(Xt), ft):7.4f}")
        else:
            cells.append(f"{'skipped':>16}")
            gpr = None
        if n <= (250 if args.quick else 1000) and not args.no_smt:
            sm, t_smt = timed(_SMT, X, y)
            cells.append(f"{t_smt:8.2f} {rmse(sm.predict(Xt), ft):7.4f}")
        else:
            cells.append(f"{'skipped':>16}")
        if gpt[0] is not None and n <= 2000:
            gp, t_g = timed(_GPyTorch, X, y)
            cells.append(f"{t_g:8.2f} {rmse(gp.predict(Xt), ft):7.4f}")
        else:
            cells.append(f"{'skipped':>16}")
        cells.append(f"{speed:9.1f}x" if np.isfinite(speed) else f"{'':>10}")
        print(row(cells), flush=True)
        res[n] = (ours, gpr, Xt, speed)
    skipped.append("sklearn and GPyTorch skipped above n=2000, SMT above n=1000 (minutes per "
                   "fit)")
    if gpt[0] is None:
        skipped.append(f"GPyTorch skipped: {gpt[1]}")
    print("  " + "; ".join(skipped))
    return res


def sparse_table(args, gpt):
    ns = [5000] if args.quick else [5000, 20000]
    print(f"\n2. sparse fit, d=4, m={M_SPARSE} inducing points; time [s], test RMSE vs the "
          "noise-free signal, coverage of the 95 % interval on noisy held-out samples")
    X4, y4, Xt4, ft4, yt4 = make_data(4000, seed=4)
    ex, t_ex = timed(fit_ours, X4, y4)
    r_ex = rmse(ex.predict(Xt4), ft4)
    print(f"  reference: rehabgp exact fit at n=4000: {t_ex:.2f} s, RMSE {r_ex:.4f}")
    head = row([f"{'n':>6}", f"{'rehabgp sparse':>14} {'rmse':>7} {'cover':>6}",
                f"{'GPyTorch SGPR':>13} {'rmse':>7} {'cover':>6}"])
    print(head)
    print("-" * len(head))
    out = {}
    for n in [4000, *ns]:
        X, y, Xt, ft, yt = (X4, y4, Xt4, ft4, yt4) if n == 4000 else make_data(n, seed=n, d=4)
        sp, t_sp = timed(fit_sparse, X, y)
        mean, std = sp.predict(Xt, return_std=True, include_noise=True)
        cells = [f"{n:6d}", f"{t_sp:14.2f} {rmse(mean, ft):7.4f} "
                 f"{np.mean(np.abs(yt - mean) <= 1.96 * std):6.3f}"]
        if gpt[0] is not None:
            gp, t_g = timed(_GPyTorch, X, y, sp.inducing_points_)
            gm, gs = gp.predict(Xt, return_std=True)
            cells.append(f"{t_g:13.2f} {rmse(gm, ft):7.4f} "
                         f"{np.mean(np.abs(yt - gm) <= 1.96 * gs):6.3f}")
        else:
            cells.append(f"skipped: {gpt[1]}")
        print(row(cells), flush=True)
        out[n] = (sp, t_sp, Xt)
    print(f"  sparse/exact RMSE at n=4000: {rmse(out[4000][0].predict(Xt4), ft4) / r_ex:.3f}")
    return out


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true", help="fewer sizes")
    ap.add_argument("--no-smt", action="store_true", help="skip SMT entirely")
    ap.add_argument("--no-gpytorch", action="store_true", help="skip GPyTorch entirely")
    ap.add_argument("--blas-threads", type=int, default=1, help="BLAS threads for all methods")
    ap.add_argument("--latency-only", action="store_true",
                    help="only rehabgp at n=1000: the streaming update (section 3) and the exact "
                         "one-point mean (under a minute)")
    args = ap.parse_args(argv)
    factor.BLAS_THREADS = args.blas_threads
    gpt = (None, "--no-gpytorch") if args.no_gpytorch else _gpytorch()
    if gpt[0] is not None:
        gpt[0][0].set_num_threads(args.blas_threads)
    with threadpool_limits(args.blas_threads, user_api="blas"):
        (latency_only if args.latency_only else run)(args, gpt)


def exact_mean_us(ours, Xt):
    """Best / median microseconds of the exact one-point mean from a numba loop."""
    Z = np.ascontiguousarray(Xt[:200])
    pm = ours.point_model()
    return per_call_us(_mean_loop, Z, 50, pm, point_workspace(pm), np.empty(1))


def latency_only(args, gpt):
    X, y, Xt, _, _ = make_data(1000, seed=1000)
    ours = fit_ours(X, y)
    st, upd, floor = report_streaming(ours)
    mean = exact_mean_us(ours, Xt)
    print(f"\nexact n=1000 one-point mean, microseconds: {mean[0]:.2f} / {mean[1]:.2f}")
    print(f"update_us_n1000={upd[0]:.0f} update_median_us_n1000={upd[1]:.0f} "
          f"dtrsv_floor_us_n1000={floor[0]:.0f} dtrsv_floor_median_us_n1000={floor[1]:.0f} "
          f"read_floor_median_us_n1000={st['read'][1]:.0f} predict_us_n1000={mean[0]:.2f}")


def run(args, gpt):
    fit_ours(*make_data(30, 0)[:2])  # numba compilation outside the timings
    fit_sparse(*make_data(300, 0, d=4)[:2])
    print(f"{args.blas_threads} BLAS/torch thread(s) for every method")
    exact = exact_table(args, gpt)
    sparse = sparse_table(args, gpt)

    ours, gpr, Xt, speed1000 = exact[1000]
    st, upd, floor = report_streaming(ours)
    Z = np.ascontiguousarray(Xt[:200])
    pm = ours.point_model()
    w, mo, so = point_workspace(pm), np.empty(1), np.empty(1)
    mean_exact = exact_mean_us(ours, Xt)
    std_exact = per_call_us(_std_loop, Z, 2, pm, w, mo, so, repeats=3)
    sp = sparse[max(sparse)][0]
    Zs = np.ascontiguousarray(sparse[max(sparse)][2][:200])
    pms = sp.point_model()
    ws = point_workspace(pms)
    mean_sp = per_call_us(_mean_loop, Zs, 50, pms, ws, mo)
    std_sp = per_call_us(_std_loop, Zs, 50, pms, ws, mo, so)
    err = max(abs(ours.predict(Z[:20], return_std=True)[1] - np.array(
        [(_std_loop(Z[i:i + 1], 1, pm, w, mo, so), so[0])[1] for i in range(20)])))
    t0 = time.perf_counter()
    for z in Z[:100]:
        gpr.predict(z[None, :], return_std=True)
    sk = (time.perf_counter() - t0) / 100 * 1e6
    print("\n4. single-point prediction from a numba loop (microseconds; best / median):")
    print(f"  exact n=1000 mean           : {mean_exact[0]:8.2f} / {mean_exact[1]:.2f}")
    print(f"  exact n=1000 mean+std       : {std_exact[0]:8.2f} / {std_exact[1]:.2f}")
    print(f"  sparse m={M_SPARSE} d=4 mean        : {mean_sp[0]:8.2f} / {mean_sp[1]:.2f}")
    print(f"  sparse m={M_SPARSE} d=4 mean+std    : {std_sp[0]:8.2f} / {std_sp[1]:.2f}")
    print(f"  scikit-learn predict(return_std) on one point, n=1000: {sk:8.2f}")
    print(f"  max |point std - predict std| over 20 points (exact): {err:.2e}")
    speed2000 = exact[2000][3] if 2000 in exact else float("nan")
    t20k = sparse[20000][1] if 20000 in sparse else float("nan")
    print(f"fit_speedup_vs_sklearn_n1000={speed1000:.2f} predict_us_n1000={mean_exact[0]:.2f} "
          f"fit_speedup_vs_sklearn_n2000={speed2000:.2f} sparse_fit_s_n20000={t20k:.2f} "
          f"update_us_n1000={upd[0]:.0f} dtrsv_floor_us_n1000={floor[0]:.0f} "
          f"predict_std_us={std_sp[0]:.2f} update_median_us_n1000={upd[1]:.0f} "
          f"dtrsv_floor_median_us_n1000={floor[1]:.0f} read_floor_median_us_n1000="
          f"{st['read'][1]:.0f}")


if __name__ == "__main__":
    main()
