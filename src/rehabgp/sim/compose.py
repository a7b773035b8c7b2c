"""Specialise the loop template for a combination of component kernels, cached on disk.

numba caches a function by its source file and signature, not by the functions it calls, and a
dispatcher passed as an argument is typed by its identity, which changes in every process. So
for each combination the source of :mod:`rehabgp.sim.loop` is written once to a module file
named by a hash of the kernels' identities, the kernels are bound there as globals, and numba
compiles and caches that module like any other (``cache=True``): a second process with the same
combination loads machine code instead of compiling. The identity of a kernel is its module,
name, source, closure values and the content of its file, and rehabgp's own kernels also hash
the package's source, so editing any of them recompiles.

The cache lives in ``$REHABGP_CACHE_DIR``, else ``$XDG_CACHE_HOME/rehabgp``, else
``~/.cache/rehabgp`` (folder ``loops``).
"""

from __future__ import annotations

import functools
import hashlib
import importlib.util
import inspect
import os
import sys
import tempfile
from pathlib import Path
from types import ModuleType

import numba
import numpy as np

from rehabgp.sim import loop as loop_template
from rehabgp.sim.components import Component, is_kernel

__all__ = ["cache_dir", "compose_loop"]

_MODULES: dict[str, ModuleType] = {}
_PACKAGE = Path(__file__).resolve().parents[1]


def cache_dir() -> Path:
    """Folder of the generated loop modules (created on first use)."""
    env = os.environ.get("REHABGP_CACHE_DIR")
    if env:
        base = Path(env)
    else:
        xdg = os.environ.get("XDG_CACHE_HOME")
        base = Path(xdg) / "rehabgp" if xdg else Path.home() / ".cache" / "rehabgp"
    path = base / "loops"
    try:
        path.mkdir(parents=True, exist_ok=True)
        probe = path / f".probe-{os.getpid()}"
        probe.touch()
        probe.unlink()
    except OSError:
        path = Path(tempfile.gettempdir()) / f"rehabgp-loops-{os.getuid()}"
        path.mkdir(parents=True, exist_ok=True)
    return path


@functools.cache
def _package_digest() -> str:
    h = hashlib.sha256(numba.__version__.encode())
    for f in sorted(_PACKAGE.rglob("*.py")):
        h.update(f.relative_to(_PACKAGE).as_posix().encode())
        h.update(f.read_bytes())
    return h.hexdigest()


def _value_identity(v, seen) -> str:
    if is_kernel(v):
        return _kernel_identity(v, seen)
    if isinstance(v, np.ndarray):
        return f"ndarray{v.dtype}{v.shape}" + hashlib.sha256(np.ascontiguousarray(v)).hexdigest()
    if isinstance(v, bool | int | float | complex | str | bytes | type(None)):
        return repr(v)
    if isinstance(v, tuple | list):
        return "(" + ",".join(_value_identity(e, seen) for e in v) + ")"
    if isinstance(v, ModuleType):
        return f"module:{v.__name__}"
    return f"{type(v).__qualname__}:{v!r}"


def _kernel_identity(fn, seen=None) -> str:
    """A string that changes whenever the compiled behaviour of ``fn`` may change."""
    seen = set() if seen is None else seen
    py = fn.py_func
    if id(py) in seen:
        return f"<recursive {py.__qualname__}>"
    seen.add(id(py))
    parts = [py.__module__ or "", py.__qualname__]
    code = py.__code__
    try:
        source_file = Path(inspect.getfile(py)).resolve()
    except (TypeError, OSError):
        source_file = None
    if source_file is not None and _PACKAGE in source_file.parents:
        parts.append(_package_digest())
    else:
        parts.append(code.co_code.hex() + repr(code.co_consts))
        if source_file is not None and source_file.is_file():
            parts.append(hashlib.sha256(source_file.read_bytes()).hexdigest())
        for name in code.co_names:  # module-level constants and helpers it reads
            if name in py.__globals__:
                parts.append(name + "=" + _value_identity(py.__globals__[name], seen))
    for cell in py.__closure__ or ():
        parts.append(_value_identity(cell.cell_contents, seen))
    return "|".join(parts)


def _bindings(components: dict[str, Component], slots: dict) -> dict[str, object]:
    out = {}
    for kind, comp in components.items():
        for name, fn in comp.checked_kernels().items():
            out[slots[(kind, name)]] = fn
    missing = set(slots.values()) - set(out)
    if missing:
        raise ValueError(f"no component supplies the loop slot(s) {sorted(missing)}")
    return out


def compose_loop(components: dict[str, Component],
                 template: ModuleType = loop_template) -> ModuleType:
    """The loop module specialised for ``components`` (kind -> component).

    The module has ``run_chunk`` and the Python driver's entry points ``py_tick_time``,
    ``py_control_tick``, ``py_finish_tick``, ``py_advance_dynamics`` and ``py_check_state`` (see
    :mod:`rehabgp.sim.loop`). Another ``template`` (a module whose ``KERNEL_SLOTS`` maps
    ``(kind, kernel)`` to the module-level names it calls, such as the offline estimator
    driver :mod:`rehabgp.recordings.replay_template`) is specialised and cached the same way.
    """
    bindings = _bindings(components, template.KERNEL_SLOTS)
    source = inspect.getsource(template)
    h = hashlib.sha256(source.encode())
    for slot in sorted(bindings):
        h.update(slot.encode() + b"=" + _kernel_identity(bindings[slot]).encode())
    key = h.hexdigest()[:20]
    mod = _MODULES.get(key)
    if mod is not None:
        return mod
    path = cache_dir() / f"loop_{key}.py"
    if not path.is_file() or path.read_text() != source:
        fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", dir=path.parent)
        with os.fdopen(fd, "w") as fh:
            fh.write(source)
        os.replace(tmp, path)
    name = f"rehabgp_loop_{key}"
    spec = importlib.util.spec_from_file_location(name, path)
    mod = importlib.util.module_from_spec(spec)
    # registered so that numba can pickle references to the module's functions by name
    sys.modules[name] = mod
    spec.loader.exec_module(mod)
    for slot, fn in bindings.items():
        setattr(mod, slot, fn)
    mod.key = key
    _MODULES[key] = mod
    return mod
