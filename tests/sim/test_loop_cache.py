"""The loop cache: its key follows what a kernel reaches, it prunes itself, info and clear."""

from __future__ import annotations

import importlib
import os
import subprocess
import sys
import textwrap
import time

import numpy as np
import pytest
from numba import njit

import rehabgp as rg
from rehabgp.cli import main
from rehabgp.control.compensation import OracleCompensation
from rehabgp.core import compose, loop_cache
from rehabgp.core.components import Compensation
from rehabgp.core.compose import _kernel_identity

KEY = "0123456789abcdef0123"


def _entry(folder, key, size, used, numba_files=1):
    """A fake cache entry: the module and its numba files, last used at ``used``."""
    module = folder / f"loop_{key}.py"
    module.write_bytes(b"#" * size)
    os.utime(module, (used, used))
    pyc = folder / "__pycache__"
    pyc.mkdir(exist_ok=True)
    for ext in ["nbi"] + [f"{i}.nbc" for i in range(numba_files)]:
        f = pyc / f"loop_{key}.run_chunk-300.py311.{ext}"
        f.write_bytes(b"x" * size)
        os.utime(f, (used, used))
    return module


def _unrelated(folder):
    """Files a user put in the folder, some with names close to the cache's own."""
    (folder / "__pycache__").mkdir(exist_ok=True)
    files = [folder / "notes.txt", folder / "loop_notahash.py", folder / f"loop_{KEY}.py.bak",
             folder / "__pycache__" / "other.run_chunk-1.py311.nbi",
             folder / "__pycache__" / f"loop_{KEY}.run_chunk-1.py311.nbi.tmp.ab12"]
    for f in files:
        f.write_text("mine")
    return files


def _hexkey(i):
    return f"{i:020x}"


@pytest.fixture
def folder(tmp_path, monkeypatch):
    monkeypatch.setenv("REHABGP_CACHE_DIR", str(tmp_path))
    monkeypatch.delenv("REHABGP_CACHE_MAX_MB", raising=False)
    monkeypatch.delenv("REHABGP_CACHE_MAX_AGE_DAYS", raising=False)
    return loop_cache.cache_dir()


def test_prune_removes_the_least_recently_used_entries_beyond_the_size_bound(folder):
    now = time.time()
    day = 86400.0
    for i in range(5):  # entry i last used i days ago; 3 files of 1000 bytes each
        _entry(folder, _hexkey(i), 1000, now - i * day)
    mine = _unrelated(folder)
    removed = loop_cache.prune(folder, max_bytes=9500, max_age=100 * day, now=now)
    # 15000 bytes in all: the two least recently used go, leaving 9000 <= 9500
    assert removed == [f"loop_{_hexkey(4)}", f"loop_{_hexkey(3)}"]
    left = sorted(p.name for p in folder.glob("loop_*.py"))
    assert left == [f"loop_{_hexkey(i)}.py" for i in range(3)] + ["loop_notahash.py"]
    assert not list((folder / "__pycache__").glob(f"loop_{_hexkey(4)}.*"))
    assert all(f.read_text() == "mine" for f in mine)
    assert loop_cache.cache_info(folder).size == 9000


def test_prune_removes_entries_unused_for_longer_than_the_age_bound(folder):
    now = time.time()
    day = 86400.0
    _entry(folder, _hexkey(1), 10, now - 2 * day)
    _entry(folder, _hexkey(2), 10, now - 40 * day)
    assert loop_cache.prune(folder, max_bytes=1e9, max_age=30 * day, now=now) == \
        [f"loop_{_hexkey(2)}"]
    assert loop_cache.cache_info(folder).entries == 1


def test_prune_never_removes_an_entry_used_within_the_grace_period(folder):
    now = time.time()
    _entry(folder, _hexkey(1), 1000, now - loop_cache.GRACE_SECONDS / 2)
    _entry(folder, _hexkey(2), 1000, now - 2 * loop_cache.GRACE_SECONDS)
    # a bound of 1 byte: everything is over it, but the entry in use stays
    assert loop_cache.prune(folder, max_bytes=1, max_age=1e9, now=now) == [f"loop_{_hexkey(2)}"]
    assert (folder / f"loop_{_hexkey(1)}.py").is_file()


def test_touch_marks_use_without_changing_the_mtime_numba_stamps(folder):
    module = _entry(folder, KEY, 10, time.time() - 10 * 86400)
    mtime = module.stat().st_mtime_ns
    loop_cache.touch(module)
    assert module.stat().st_mtime_ns == mtime
    assert time.time() - module.stat().st_atime < 60
    assert loop_cache.prune(folder, max_bytes=1, max_age=1.0) == []  # now in use


def test_the_bounds_come_from_the_environment_with_documented_defaults(monkeypatch):
    monkeypatch.delenv("REHABGP_CACHE_MAX_MB", raising=False)
    monkeypatch.delenv("REHABGP_CACHE_MAX_AGE_DAYS", raising=False)
    assert loop_cache.limits() == (256e6, 30 * 86400.0)
    monkeypatch.setenv("REHABGP_CACHE_MAX_MB", "1.5")
    monkeypatch.setenv("REHABGP_CACHE_MAX_AGE_DAYS", "2")
    assert loop_cache.limits() == (1.5e6, 2 * 86400.0)
    monkeypatch.setenv("REHABGP_CACHE_MAX_MB", "lots")
    with pytest.raises(ValueError, match="REHABGP_CACHE_MAX_MB must be a number, got 'lots'"):
        loop_cache.limits()
    monkeypatch.setenv("REHABGP_CACHE_MAX_MB", "0")
    with pytest.raises(ValueError, match="REHABGP_CACHE_MAX_MB must be > 0"):
        loop_cache.limits()


def test_cli_cache_info_and_clear_delete_only_the_cache_files(folder, capsys, monkeypatch):
    monkeypatch.setenv("REHABGP_CACHE_MAX_MB", "64")
    now = time.time()
    _entry(folder, _hexkey(1), 100, now)
    _entry(folder, _hexkey(2), 200, now, numba_files=2)
    mine = _unrelated(folder)
    assert main(["cache", "info"]) == 0
    out = capsys.readouterr().out
    assert f"location: {folder}" in out
    assert "entries: 2" in out
    assert "bound: 64 MB (REHABGP_CACHE_MAX_MB), unused for 30 days" in out
    # module, index and data of 100 bytes; module, index and two data of 200 bytes
    assert loop_cache.cache_info(folder).size == 3 * 100 + 4 * 200
    assert main(["cache", "clear"]) == 0
    assert "deleted 2 compiled loop(s)" in capsys.readouterr().out
    assert loop_cache.cache_info(folder).entries == 0
    assert all(f.read_text() == "mine" for f in mine)
    assert sorted(p.name for p in folder.iterdir()) == sorted(
        ["__pycache__", "notes.txt", "loop_notahash.py", f"loop_{KEY}.py.bak"])


def test_cli_cache_reports_a_malformed_bound_as_an_input_error(folder, capsys, monkeypatch):
    monkeypatch.setenv("REHABGP_CACHE_MAX_AGE_DAYS", "-1")
    assert main(["cache", "info"]) == 2
    assert "REHABGP_CACHE_MAX_AGE_DAYS must be > 0" in capsys.readouterr().err


def test_compose_writes_a_module_pruned_under_it_again(folder, monkeypatch):
    """Another process deletes the module between this one's write and its import."""
    deleted = []

    def prune_now(path):
        if not deleted:
            path.unlink()
            deleted.append(path)
        loop_cache.touch(path)

    monkeypatch.setattr(compose, "touch", prune_now)
    monkeypatch.setattr(compose, "_MODULES", {})
    r = rg.simulate(0.01, 1e-3, dynamics="eq35", controller=rg.FeedbackLinearization())
    assert deleted and deleted[0].is_file()
    assert deleted[0].name == f"loop_{r.metadata['loop_key']}.py"


# --- the key covers every function a kernel can reach -----------------------------------------
HELPER = """
    from numba import njit

    SCALE = {scale}

    @njit
    def gain(x):
        return {body}

    @njit
    def unused(x):
        return x
"""
KERNEL = """
    from numba import njit
    import fr_helpers as M
    import fr_other

    @njit
    def h(t, x, p, s):
        return M.gain(x[0]), M.SCALE * x[1]
"""


def _kernel(tmp_path, monkeypatch, scale="1.0", body="2.0 * x", other="A = 1"):
    """The kernel module loaded afresh after writing its sources."""
    files = {"fr_helpers.py": HELPER.format(scale=scale, body=body),
             "fr_kernel.py": KERNEL, "fr_other.py": other}
    for name, text in files.items():
        (tmp_path / name).write_text(textwrap.dedent(text))
    monkeypatch.syspath_prepend(str(tmp_path))
    for name in files:
        sys.modules.pop(name[:-3], None)
    importlib.invalidate_caches()
    return importlib.import_module("fr_kernel").h


def test_the_key_follows_a_helper_reached_through_a_module_attribute(tmp_path, monkeypatch):
    base = _kernel_identity(_kernel(tmp_path, monkeypatch))
    assert _kernel_identity(_kernel(tmp_path, monkeypatch)) == base  # a reload alone: same
    assert _kernel_identity(_kernel(tmp_path, monkeypatch, body="3.0 * x")) != base
    assert _kernel_identity(_kernel(tmp_path, monkeypatch, scale="2.0")) != base


def test_the_key_ignores_what_a_kernel_cannot_reach(tmp_path, monkeypatch):
    base = _kernel_identity(_kernel(tmp_path, monkeypatch))
    # an imported module the kernel does not call into, edited
    assert _kernel_identity(_kernel(tmp_path, monkeypatch, other="A = 2\nB = 3")) == base
    # another function of the helpers' module, edited
    (tmp_path / "fr_helpers.py").write_text(textwrap.dedent(HELPER.format(
        scale="1.0", body="2.0 * x").replace("return x\n", "return x + 1.0\n")))
    for name in ("fr_helpers", "fr_kernel"):
        sys.modules.pop(name, None)
    importlib.invalidate_caches()
    assert _kernel_identity(importlib.import_module("fr_kernel").h) == base


@njit
def _own_oracle_value(t, y, est, h, p, s, out):
    out[0], out[1], out[2], out[3] = h[0], h[1], 0.0, 0.0


class _OwnOracle(Compensation):
    def kernels(self):
        return {"value": _own_oracle_value}


def test_one_compiled_loop_per_dynamics_serves_every_builtin_compensation():
    rng = np.random.default_rng(0)
    X = rng.uniform(-1, 1, (30, 3))
    gp = rg.UniversalKriging(n_restarts=0, random_state=0).fit(
        X, np.column_stack([np.sin(X[:, 0]), X[:, 1] * X[:, 2]]))
    keys, runs = {}, {}
    for dyn in ("eq35", "friction"):
        for comp in ("none", "estimate", "oracle", "gp", "gp_confident"):
            r = rg.simulate(0.05, 1e-3, dynamics=dyn, estimator=rg.FiniteTimeEstimator(),
                            controller=rg.FeedbackLinearization(compensation=comp, gp=gp))
            keys.setdefault(dyn, set()).add(r.metadata["loop_key"])
            runs[dyn, comp] = r
    assert [len(k) for k in keys.values()] == [1, 1] and keys["eq35"] != keys["friction"]
    for k in keys.values():  # one compile serves every compensation
        assert len(compose._MODULES[next(iter(k))].run_chunk.signatures) == 1
    # the run-time choice is the one asked for: the same as a kernel of its own in a loop of
    # its own (the same operations on the same inputs in one process, no fast-math: exact)
    # (the plain one-tick-late oracle, lead = 0: h + 0 (h - h_prev) is h exactly)
    own = rg.simulate(0.05, 1e-3, dynamics="friction", estimator=rg.FiniteTimeEstimator(),
                      controller=rg.FeedbackLinearization(compensation=_OwnOracle()))
    plain = rg.simulate(0.05, 1e-3, dynamics="friction", estimator=rg.FiniteTimeEstimator(),
                        controller=rg.FeedbackLinearization(
                            compensation=OracleCompensation(lead=0.0)))
    assert plain.metadata["loop_key"] == runs["friction", "oracle"].metadata["loop_key"]
    assert own.metadata["loop_key"] != plain.metadata["loop_key"]
    np.testing.assert_array_equal(own.log, plain.log)
    assert not np.array_equal(runs["eq35", "none"].tau, runs["eq35", "oracle"].tau)
    assert not np.array_equal(runs["eq35", "gp"].tau, runs["eq35", "gp_confident"].tau)


def test_the_key_is_the_same_in_every_process():
    """No set order, address or other per-process detail may enter it (a new key recompiles)."""
    code = textwrap.dedent("""
        import rehabgp as rg
        from rehabgp.core import compose
        from rehabgp.core.loop import KERNEL_SLOTS
        from rehabgp.faults import NoFaults
        from rehabgp.core.integrators import make_integrator
        from rehabgp.core.monitor import FaultMonitor
        from rehabgp.safety.limits import TorqueLimit
        p = rg.RobotParams.default()
        comps = {"dynamics": rg.dynamics.SCENARIOS["friction"](p),
                 "estimator": rg.FiniteTimeEstimator(),
                 "compensation": rg.FeedbackLinearization().compensation,
                 "controller": rg.FeedbackLinearization(), "supervisor": TorqueLimit(None),
                 "integrator": make_integrator("rk4"), "faults": NoFaults(),
                 "monitor": FaultMonitor()}
        print(compose._key(compose._bindings(comps, KERNEL_SLOTS), compose.loop_template))
        """)
    keys = {subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                           check=True, env={**os.environ, "PYTHONHASHSEED": seed}).stdout
            for seed in ("1", "2")}
    assert len(keys) == 1 and len(keys.pop().strip()) == 20


def test_compile_lock_excludes_other_processes_while_held(folder):
    """Held, another process cannot take it; released, it can; and it adds no file."""
    module = _entry(folder, KEY, 10, time.time())
    before = sorted(os.listdir(folder))
    probe = textwrap.dedent(f"""
        import fcntl, os
        fd = os.open({str(module)!r}, os.O_RDONLY)
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
            print("taken")
        except BlockingIOError:
            print("held")
        """)

    def other() -> str:
        return subprocess.run([sys.executable, "-c", probe], capture_output=True, text=True,
                              check=True).stdout.strip()

    pytest.importorskip("fcntl")
    with loop_cache.compile_lock(module):
        assert other() == "held"
    assert other() == "taken"
    assert sorted(os.listdir(folder)) == before


def test_a_simulation_locks_its_loop_for_the_first_compiled_call_only():
    """The first chunk of a process's first run of a loop compiles or loads it under the lock;
    later chunks and runs call the compiled loop directly."""
    code = textwrap.dedent("""
        import rehabgp as rg
        from rehabgp.sim import runner
        taken = []
        lock = runner.compile_lock
        def counting(module):
            taken.append(module)
            return lock(module)
        runner.compile_lock = counting
        for _ in range(2):
            sim = rg.Simulation(0.2, dynamics="eq35", controller=rg.FeedbackLinearization())
            while sim.advance(0.05):
                pass
        print(len(taken), taken[0].endswith(f"loop_{sim._mod.key}.py"))
        """)
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                         check=True).stdout.split()
    assert out == ["1", "True"]


def test_the_key_follows_a_helper_reached_through_a_submodule_attribute(tmp_path, monkeypatch):
    """``P.sub.f``: the kernel reads the package ``P``, which holds the module ``sub``, whose
    attribute ``f`` it calls; editing ``f`` (and only what is reached) changes the key."""
    def load(body):
        pkg = tmp_path / "fr_pkg"
        pkg.mkdir(exist_ok=True)
        (pkg / "__init__.py").write_text("from fr_pkg import sub\n")
        (pkg / "sub.py").write_text(textwrap.dedent(f"""
            from numba import njit

            @njit
            def f(x):
                return {body}
        """))
        (tmp_path / "fr_pkernel.py").write_text(textwrap.dedent("""
            from numba import njit
            import fr_pkg as P

            @njit
            def h(t, x, p, s):
                return P.sub.f(x[0]), 0.0
        """))
        monkeypatch.syspath_prepend(str(tmp_path))
        for name in ("fr_pkg", "fr_pkg.sub", "fr_pkernel"):
            sys.modules.pop(name, None)
        importlib.invalidate_caches()
        return _kernel_identity(importlib.import_module("fr_pkernel").h)

    base = load("2.0 * x")
    assert load("2.0 * x") == base
    assert load("3.0 * x") != base
