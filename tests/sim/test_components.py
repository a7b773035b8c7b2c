"""User-defined components run in the compiled loop and agree with the Python driver.

Every kind of component a user can write (dynamics, controller, estimator, plant) is run here
both ways: compiled (the generated, cached loop) and through the Python driver (forced by a plain
Python ``h`` or a plant with its own ``advance``), and the two must agree to 1e-9.
"""

from __future__ import annotations

import math
import subprocess
import sys
import textwrap
import warnings

import numpy as np
import pytest
from numba import njit

import rehabgp as rg
from rehabgp.core.components import Controller, Estimator
from rehabgp.core.compose import _kernel_identity, compose_loop
from rehabgp.dynamics import PythonDynamicsWarning, UserDynamics
from rehabgp.dynamics.kernels import ScenarioParams
from rehabgp.robot import kernels as K

P = rg.RobotParams.default()
FL = rg.FeedbackLinearization


@njit
def user_h(t, q, qd):
    return np.array([-0.8 * qd[0] + 0.3 * math.sin(t), -0.4 * qd[1] - 0.2 * q[1]])


def python_h(t, q, qd):
    return user_h.py_func(t, np.asarray(q), np.asarray(qd))


@njit
def viscous(t, q, qd, p):
    return -p[0] * qd[0], -p[1] * qd[1]


def make_spring(k):
    @njit
    def spring(t, q, qd):
        return -k * q[0], -k * q[1]
    return spring


def _quiet_python(**kw):
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", PythonDynamicsWarning)
        return rg.simulate(**kw)


def _agree(a, b):
    np.testing.assert_allclose(a.log, b.log, rtol=1e-9, atol=1e-9)


KW = dict(T=0.6, dt=1e-4, control_dt=1e-3, q0=(0.1, -0.2), qd0=(0.3, 0.0))


def test_njit_dynamics_run_compiled_and_agree_with_the_python_loop():
    est = rg.FiniteTimeEstimator()
    fast = rg.simulate(dynamics=user_h, controller=FL(), estimator=est, **KW)
    slow = _quiet_python(dynamics=python_h, controller=FL(), estimator=est, **KW)
    assert fast.metadata["loop"] == "compiled" and slow.metadata["loop"] == "python"
    assert fast.metadata["dynamics"]["compiled"] is True
    _agree(fast, slow)
    # h is really applied: it is logged at each tick equal to the user's function
    np.testing.assert_allclose(fast.h[5], python_h(fast.t[5], fast.q[5], fast.qd[5]), rtol=1e-12)


def test_python_dynamics_warn_once_saying_how_to_compile():
    def my_slow_h(t, q, qd):
        return np.zeros(2)

    with pytest.warns(PythonDynamicsWarning, match=r"@numba\.njit"):
        rg.simulate(0.002, 1e-4, dynamics=my_slow_h)
    with warnings.catch_warnings():
        warnings.simplefilter("error", PythonDynamicsWarning)
        rg.simulate(0.002, 1e-4, dynamics=my_slow_h)  # second run: no warning


def test_bound_parameters_and_closures_select_their_own_compiled_loop():
    a = rg.simulate(dynamics=UserDynamics(viscous, params=[0.8, 0.4]), **KW)
    b = rg.simulate(dynamics=UserDynamics(viscous, params=[2.0, 1.0]), **KW)
    assert a.metadata["loop_key"] == b.metadata["loop_key"]  # parameters are run-time data
    assert not np.allclose(a.qd, b.qd)
    np.testing.assert_allclose(a.h[3], -np.array([0.8, 0.4]) * a.qd[3], rtol=1e-12)
    # closure values are compile-time constants: they must be part of the cache key
    s1 = rg.simulate(dynamics=make_spring(1.0), **KW)
    s2 = rg.simulate(dynamics=make_spring(5.0), **KW)
    assert s1.metadata["loop_key"] != s2.metadata["loop_key"]
    np.testing.assert_allclose(s2.h[3], -5.0 * s2.q[3], rtol=1e-12)
    np.testing.assert_allclose(s1.h[3], -1.0 * s1.q[3], rtol=1e-12)


def test_a_scenario_with_a_user_kernel_runs_compiled():
    @njit
    def kernel(t, x, p, s):
        return p.coeffs[0] * x[2], p.coeffs[1]

    sc = rg.Scenario("mine", kernel, [-0.5, 0.25], P, {})
    r = rg.simulate(dynamics=sc, **KW)
    assert r.metadata["loop"] == "compiled"
    np.testing.assert_allclose(r.h[4], [-0.5 * r.qd[4, 0], 0.25], rtol=1e-12)
    with pytest.raises(TypeError, match=r"kernel must be a numba\.njit function"):
        rg.Scenario("mine", 99, [], P, {})


def test_a_scenario_kernel_is_judged_by_its_types_not_run_at_construction():
    # the layout probe compiles the kernel for each layout without running it: a kernel that
    # divides by q2 (zero at the probe's state, a ZeroDivisionError under numba's default
    # error model) still gets the typed parameters and runs where q2 != 0
    @njit
    def kernel(t, x, p, s):
        return p.coeffs[0] / x[1], 0.0

    with warnings.catch_warnings():
        warnings.simplefilter("error", DeprecationWarning)
        sc = rg.Scenario("divides", kernel, [0.1], P, {})
    assert isinstance(sc.params(), ScenarioParams)
    r = rg.simulate(dynamics=sc, **{**KW, "q0": (0.2, -0.5)})
    np.testing.assert_allclose(r.h[4, 0], 0.1 / r.q[4, 1], rtol=1e-12)


# --- a user controller ---------------------------------------------------------------------
@njit(cache=True)
def _pd_kernel(t, y, c, mv, p, s):
    # joint-space PD to a fixed posture plus gravity compensation on the nominal model
    g1, g2 = K.gravity(mv, y[0], y[1])
    return (p[0] * (p[2] - y[0]) - p[1] * y[2] + g1 - c[0],
            p[0] * (p[3] - y[1]) - p[1] * y[3] + g2 - c[1])


class PDGravity(Controller):
    def __init__(self, kp=40.0, kd=8.0, target=(0.3, -0.2)):
        self.kp, self.kd, self.target = kp, kd, target
        self.compensation = rg.control.NoCompensation()

    def kernels(self):
        return {"torque": _pd_kernel}

    def params(self, ctx=None):
        return np.array([self.kp, self.kd, *self.target])


def test_user_controller_runs_compiled_and_agrees_with_the_python_loop():
    kw = dict(KW, T=3.0)
    fast = rg.simulate(dynamics="zero", controller=PDGravity(), **kw)
    slow = _quiet_python(dynamics=lambda t, q, qd: np.zeros(2), controller=PDGravity(), **kw)
    assert fast.metadata["loop"] == "compiled"
    _agree(fast, slow)
    # with exact gravity compensation the PD settles at the target
    np.testing.assert_allclose(fast.q[-1], [0.3, -0.2], atol=5e-3)


# --- a user estimator ----------------------------------------------------------------------
@njit(cache=True)
def _lag_output(t, y, mv, p, s, out):
    out[0], out[1], out[2], out[3] = s[0], s[1], math.nan, math.nan


@njit(cache=True)
def _lag_update(t, y, tau, mv, p, s, out, dtc):
    # first-order disturbance observer on the measured rate: z' = -L z - L (L qd + f)
    a1, a2 = K.solve_mass(mv, y[1], tau[0], tau[1])
    d1, d2 = K.drift(mv, y[0], y[1], y[2], y[3])
    L = p[0]
    for j, f in ((0, a1 + d1), (1, a2 + d2)):
        s[2 + j] += dtc * (-L * s[2 + j] - L * (L * y[2 + j] + f))
        s[j] = s[2 + j] + L * y[2 + j]


class LagObserver(Estimator):
    def __init__(self, gain=30.0):
        self.gain = gain

    def kernels(self):
        return {"output": _lag_output, "update": _lag_update}

    def params(self, ctx=None):
        return np.array([self.gain])

    def state_size(self):
        return 4

    def initial_state(self, ctx):
        return np.array([0.0, 0.0, -self.gain * ctx.x0[2], -self.gain * ctx.x0[3]])

    def to_dict(self):
        return {"type": "LagObserver", "gain": self.gain}

    @classmethod
    def from_dict(cls, data):
        return cls(data["gain"])


def test_user_estimator_runs_compiled_agrees_and_tracks_h():
    kw = dict(KW, T=2.0)
    fast = rg.simulate(dynamics=user_h, controller=FL(), estimator=LagObserver(), **kw)
    slow = _quiet_python(dynamics=python_h, controller=FL(), estimator=LagObserver(), **kw)
    _agree(fast, slow)
    assert isinstance(fast.estimator, LagObserver) and fast.estimator.gain == 30.0
    late = fast.t > 1.0
    err = np.abs(fast.h_hat[late] - fast.h[late]).max()
    assert err < 0.1 * np.abs(fast.h[late]).max()  # a 30 rad/s lag on a slow h
    # the estimate can drive the compensation like the FTE's
    comp = rg.simulate(dynamics=user_h, controller=FL(compensation="estimate"),
                       estimator=LagObserver(), **kw)
    none = rg.simulate(dynamics=user_h, controller=FL(), estimator=LagObserver(), **kw)
    e = lambda r: np.abs(r.q[late] - 0.1 * np.sin(2 * r.t[late])[:, None]).max()  # noqa: E731
    assert e(comp) < 0.5 * e(none)


# --- a plant with its own advance ------------------------------------------------------------
class CountingPlant(rg.AnalyticPlant):
    def __init__(self, params=None):
        super().__init__(params)
        self.calls = 0

    def advance(self, t, x, tau, n_steps, dt, method, h):
        self.calls += 1
        return super().advance(t, x, tau, n_steps, dt, method, h)


def test_plant_subclass_overriding_advance_is_stepped_through_it():
    plant = CountingPlant()
    assert not plant.compiled_integration() and rg.AnalyticPlant().compiled_integration()
    kw = dict(KW, T=0.2)
    stepped = rg.simulate(dynamics="eq35", controller=FL(), estimator=rg.FiniteTimeEstimator(),
                          plant=plant, **kw)
    assert stepped.metadata["loop"] == "python"
    assert plant.calls == round(0.2 / 1e-3)
    compiled = rg.simulate(dynamics="eq35", controller=FL(), estimator=rg.FiniteTimeEstimator(),
                           **kw)
    _agree(stepped, compiled)


# --- validation of components --------------------------------------------------------------
def test_component_kernels_are_checked():
    class Bad(Controller):
        compensation = rg.control.NoCompensation()

        def kernels(self):
            return {"torq": _pd_kernel}

    class NotCompiled(Controller):
        compensation = rg.control.NoCompensation()

        def kernels(self):
            return {"torque": _pd_kernel.py_func}

    with pytest.raises(TypeError, match=r"must return the controller kernels \['torque'\]"):
        rg.simulate(0.01, 1e-3, controller=Bad())
    with pytest.raises(TypeError, match=r"\['torque'\] must be a numba.njit function"):
        rg.simulate(0.01, 1e-3, controller=NotCompiled())
    with pytest.raises(TypeError, match=r"fn must be a numba\.njit function"):
        UserDynamics(python_h)


def test_kernel_identity_follows_source_closure_and_file(tmp_path):
    src = tmp_path / "mod_h.py"
    src.write_text("from numba import njit\nC = 1.0\n@njit\ndef h(t, q, qd):\n"
                   "    return -C * qd[0], 0.0\n")
    ref = f"{src.name}:h"
    h1 = rg.dynamics.resolve_reference(ref, tmp_path)
    src.write_text("from numba import njit\nC = 2.0\n@njit\ndef h(t, q, qd):\n"
                   "    return -C * qd[0], 0.0\n")
    h2 = rg.dynamics.resolve_reference(ref, tmp_path)
    assert _kernel_identity(h1) != _kernel_identity(h2)
    assert _kernel_identity(make_spring(1.0)) != _kernel_identity(make_spring(2.0))
    assert _kernel_identity(make_spring(1.0)) == _kernel_identity(make_spring(1.0))


def test_a_toml_config_naming_an_njit_function_runs_compiled(tmp_path):
    from rehabgp.experiments import load_config
    from rehabgp.experiments.pipeline import run_identification

    (tmp_path / "patient_h.py").write_text(textwrap.dedent("""
        import math
        from numba import njit

        @njit
        def h(t, q, qd):
            return -0.6 * qd[0] + 0.2 * math.sin(q[0]), -0.3 * qd[1]
        """))
    (tmp_path / "cfg.toml").write_text(textwrap.dedent("""
        [dynamics]
        name = "patient_h.py:h"
        [identification]
        T = 3.0
        features = ["q1", "q2", "qd1", "qd2"]
        [gp]
        n_restarts = 0
        """))
    cfg = load_config(tmp_path / "cfg.toml")
    out = run_identification(cfg)
    assert out.result.metadata["loop"] == "compiled"
    assert out.result.metadata["dynamics"]["name"] == "h"


@pytest.mark.slow
def test_a_second_process_loads_the_composed_loop_from_the_disk_cache(tmp_path):
    code = textwrap.dedent("""
        import rehabgp as rg
        from rehabgp.core import compose
        r = rg.simulate(0.01, 1e-4, dynamics="friction",
                        controller=rg.FeedbackLinearization(k1=31.0),
                        estimator=rg.FiniteTimeEstimator(variant="compensated"),
                        control_dt=1e-3)
        mod = compose._MODULES[r.metadata["loop_key"]]
        stats = mod.run_chunk.stats
        print(sum(stats.cache_hits.values()), sum(stats.cache_misses.values()))
        """)
    env = {"REHABGP_CACHE_DIR": str(tmp_path), "PATH": "/usr/bin:/bin"}
    runs = [subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                           env=env, check=True).stdout.split() for _ in range(2)]
    assert runs[0] == ["0", "1"]  # first process compiles
    assert runs[1] == ["1", "0"]  # second loads the machine code
    assert any(tmp_path.joinpath("loops").glob("loop_*.py"))


def test_compose_reports_a_missing_slot():
    with pytest.raises(ValueError, match="no component supplies the loop slot"):
        compose_loop({"controller": PDGravity()})


# --- the resumable Simulation --------------------------------------------------------------
def test_a_simulation_advanced_in_pieces_equals_one_run_bit_for_bit():
    kw = dict(dynamics="eq35", controller=FL(), estimator=rg.FiniteTimeEstimator(),
              control_dt=1e-3, sensor=rg.Sensor(noise_qd=0.01), sampler=rg.IntegrateAndDump(10.0))
    whole = rg.simulate(3.0, 1e-4, **kw)
    sim = rg.Simulation(3.0, 1e-4, **kw)
    assert sim.result().status == "running" and len(sim.result()) == 0
    pieces = []
    while not sim.done:
        pieces.append(sim.advance(0.37))
    assert sum(pieces) == sim.n_ticks == 3000 and pieces[0] == 370
    np.testing.assert_array_equal(sim.result().log, whole.log)
    np.testing.assert_array_equal(sim.result().samples, whole.samples)
    assert sim.result().status == "ok" and sim.time == pytest.approx(3.0)


@njit
def _half_oracle_value(t, y, est, h, p, s, out):
    out[0], out[1], out[2], out[3] = 0.5 * h[0], 0.5 * h[1], math.nan, math.nan


class _HalfOracle(rg.control.compensation.Compensation):
    def kernels(self):
        return {"value": _half_oracle_value}


def test_replacing_a_component_between_segments_reuses_the_loop():
    sim = rg.Simulation(1.0, 1e-4, dynamics="eq35", controller=FL(compensation="none"),
                        control_dt=1e-3)
    sim.advance(0.5)
    # the built-in compensations share one kernel: switching between them reuses the loop
    sim.replace("compensation", rg.control.OracleCompensation())
    sim.replace("compensation", rg.control.NoCompensation())
    with pytest.raises(ValueError, match="same kernels"):
        sim.replace("compensation", _HalfOracle())
    with pytest.raises(ValueError, match="kind must be one of"):
        sim.replace("integrator", rg.control.NoCompensation())
    # a controller with other gains has the same kernels: the loop is reused
    sim.replace("controller", FL(k1=200.0, k2=30.0))
    sim.advance()
    r = sim.result()
    e = np.abs(r.q - 0.1 * np.sin(2 * r.t)[:, None]).max(axis=1)
    assert e[r.t > 0.9].max() < e[(r.t > 0.4) & (r.t < 0.5)].max()


def test_ctrl_c_stops_a_long_run_within_a_second_and_keeps_the_partial_result(tmp_path):
    import signal
    import time

    out = tmp_path / "out"
    args = ["--dt", "1e-4", "--control-dt", "1e-3", "--quiet"]
    # a short run of the same command first, in a process of its own: the long run then loads
    # its compiled loop from the disk cache (whatever this process compiled before)
    warm = subprocess.run([sys.executable, "-m", "rehabgp.cli", "simulate", "--T", "0.01",
                           *args, "--out", str(tmp_path / "warm")], capture_output=True,
                          text=True, timeout=600)
    assert warm.returncode == 0, warm.stderr
    # a background job of a non-interactive shell inherits SIGINT ignored, and Python keeps an
    # ignored SIGINT ignored: give the child the default, as a terminal's Ctrl-C finds it
    proc = subprocess.Popen([sys.executable, "-m", "rehabgp.cli", "simulate", "--T", "2000",
                             *args, "--out", str(out)], stderr=subprocess.PIPE, text=True,
                            preexec_fn=lambda: signal.signal(signal.SIGINT, signal.SIG_DFL))
    try:
        deadline = time.perf_counter() + 120.0
        while not any(tmp_path.glob(".out.tmp-*")) and time.perf_counter() < deadline:
            time.sleep(0.1)  # the staging folder appears once the checks passed and the run starts
        time.sleep(2.0)  # load the loop from the cache and simulate a while
        sent = time.perf_counter()
        proc.send_signal(signal.SIGINT)
        _, err = proc.communicate(timeout=60)
        waited = time.perf_counter() - sent
    finally:
        if proc.poll() is None:  # never leave a 2000 s run behind a failed test
            proc.kill()
            proc.wait()
    assert proc.returncode == 130, err
    assert waited < 2.5, waited  # ~0.5 s on an idle machine; writing the partial result included
    assert "interrupted" in err and "partial result" in err, err
    partial = rg.SimulationResult.load(tmp_path / "out.partial.npz")
    assert len(partial) > 100 and partial.status == "interrupted"
    assert not out.exists() or not any(out.iterdir())
