"""Specialise the loop template for a combination of component kernels, cached on disk.

numba caches a function by its source file and signature, not by the functions it calls, and a
dispatcher passed as an argument is typed by its identity, which changes in every process. So
for each combination the source of :mod:`rehabgp.core.loop` is written once to a module file
named by a hash of the kernels' identities, the kernels are bound there as globals, and numba
compiles and caches that module like any other (``cache=True``): a second process with the same
combination loads machine code instead of compiling.

The identity of a kernel (:func:`_kernel_identity`) is its compiled behaviour's source: its
bytecode and constants, compile options, default and closure values, and, transitively, the
identity of every global it reads: other kernels, constants, and the attributes of a module it
reaches (``M.f``, ``M.C``, also through sub-modules). The template's own functions count the
same way. Editing anything a loop can reach recompiles it; editing anything else (another
module, a comment, a new release that left the kernels alone) does not. Library modules (the
standard library, numpy, numba) count by name; the versions of Python, numpy and numba are part
of every key.

The cache lives in :func:`rehabgp.core.loop_cache.cache_dir` and prunes itself
(:mod:`rehabgp.core.loop_cache`).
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
from types import CodeType, FunctionType, ModuleType

import numba
import numpy as np

from rehabgp.core import loop as loop_template
from rehabgp.core.components import Component, _parse_signature, is_kernel, kernel_name
from rehabgp.core.loop_cache import cache_dir, prune, touch

__all__ = ["cache_dir", "compose_loop", "kernel_fits", "kernel_typing_error", "return_type"]

_MODULES: dict[str, ModuleType] = {}
#: identities of the kernels met so far in this process (kept alive with them: numba freezes
#: a kernel's globals when it first compiles it, so its identity cannot change afterwards)
_IDENTITIES: dict[int, tuple[object, str]] = {}
_LIBRARIES = frozenset({"numpy", "numba", "llvmlite", "scipy"})
_PLATFORM = f"python{sys.version_info[:3]} numpy{np.__version__} numba{numba.__version__}"


def _is_library(mod: ModuleType) -> bool:
    """Whether ``mod`` counts by name: the standard library and the numerical libraries numba
    compiles calls into (their versions are in the key); any other module counts by content."""
    top = mod.__name__.partition(".")[0]
    return top in _LIBRARIES or top in sys.stdlib_module_names or not getattr(mod, "__file__", "")


def _code_identity(code: CodeType) -> str:
    """Bytecode, names and constants of ``code`` and of the code nested in it (comprehensions,
    inner functions); no file name or line number, so moving a function does not count."""
    consts = ",".join(_code_identity(c) if isinstance(c, CodeType) else repr(c)
                      for c in code.co_consts)
    return "|".join([code.co_code.hex(), repr(code.co_names), repr(code.co_varnames),
                     repr((code.co_argcount, code.co_kwonlyargcount, code.co_flags)), consts])


def _names(code: CodeType) -> set[str]:
    """Every global and attribute name that ``code`` (nested code included) reads."""
    names = set(code.co_names)
    for c in code.co_consts:
        if isinstance(c, CodeType):
            names |= _names(c)
    return names


def _module_identity(mod: ModuleType, names: set[str], seen: set) -> str:
    """The attributes of ``mod`` among ``names`` (a function reads ``mod.<name>``)."""
    if _is_library(mod):
        return f"module:{mod.__name__}"
    if (id(mod), frozenset(names)) in seen:
        return f"<recursive {mod.__name__}>"
    seen.add((id(mod), frozenset(names)))
    parts = [f"module:{mod.__name__}"]
    for name in sorted(names):
        if name in vars(mod):
            parts.append(f"{name}={_value_identity(vars(mod)[name], names, seen)}")
    return "{" + ";".join(parts) + "}"


def _value_identity(v, names: set[str], seen: set) -> str:
    if is_kernel(v):
        return _function_identity(v.py_func, seen, _options(v.targetoptions))
    if isinstance(v, FunctionType):  # an overloaded or register_jitable Python function
        return _function_identity(v, seen)
    if callable(getattr(v, "_defn", None)):  # a numba intrinsic
        return _function_identity(v._defn, seen, type(v).__name__)
    if isinstance(v, np.ndarray):
        return f"ndarray{v.dtype}{v.shape}" + hashlib.sha256(np.ascontiguousarray(v)).hexdigest()
    if isinstance(v, bool | int | float | complex | str | bytes | type(None) | np.generic):
        return repr(v)
    if isinstance(v, tuple | list):
        return "(" + ",".join(_value_identity(e, names, seen) for e in v) + ")"
    if isinstance(v, set | frozenset):  # sorted: the iteration order changes between processes
        return "{" + ",".join(sorted(_value_identity(e, names, seen) for e in v)) + "}"
    if isinstance(v, dict):
        return "{" + ",".join(sorted(f"{_value_identity(k, names, seen)}:"
                                     f"{_value_identity(e, names, seen)}"
                                     for k, e in v.items())) + "}"
    if isinstance(v, ModuleType):
        return _module_identity(v, names, seen)
    if isinstance(v, type):
        return f"class:{v.__module__}.{v.__qualname__}{getattr(v, '_fields', '')}"
    return f"{type(v).__qualname__}:{v!r}"


def _options(options: dict) -> str:
    """The compile options, in an order that does not depend on the process (sets sorted)."""
    return repr(sorted((k, sorted(v) if isinstance(v, set | frozenset) else v)
                       for k, v in options.items()))


def _function_identity(py, seen: set, options: str = "") -> str:
    if id(py) in seen:
        return f"<recursive {py.__qualname__}>"
    seen.add(id(py))
    code = py.__code__
    names = _names(code)
    parts = [py.__module__ or "", py.__qualname__, options, _code_identity(code),
             _value_identity(py.__defaults__, names, seen)]
    for name in sorted(names):  # the globals it reads: constants, kernels, modules
        if name in py.__globals__:
            parts.append(f"{name}={_value_identity(py.__globals__[name], names, seen)}")
    for cell in py.__closure__ or ():
        parts.append(_value_identity(cell.cell_contents, names, seen))
    return "|".join(parts)


def _kernel_identity(fn) -> str:
    """A string that changes whenever the compiled behaviour of kernel ``fn`` may change."""
    known = _IDENTITIES.get(id(fn))
    if known is None or known[0] is not fn:
        known = fn, _value_identity(fn, set(), set())
        _IDENTITIES[id(fn)] = known
    return known[1]


@functools.cache
def _template_identity(template: ModuleType) -> str:
    """The template's source and the identity of the kernels it defines (what they reach)."""
    parts = [inspect.getsource(template)]
    for name, v in sorted(vars(template).items()):
        if is_kernel(v) and v.py_func.__module__ == template.__name__:
            parts.append(f"{name}={_kernel_identity(v)}")
    return "\n".join(parts)


def _bindings(components: dict[str, Component], slots: dict) -> dict[str, object]:
    out = {}
    for kind, comp in components.items():
        for name, fn in comp.checked_kernels().items():
            out[slots[(kind, name)]] = fn
    missing = set(slots.values()) - set(out)
    if missing:
        raise ValueError(f"no component supplies the loop slot(s) {sorted(missing)}")
    return out


def _key(bindings: dict[str, object], template: ModuleType) -> str:
    """The cache key of ``template`` with the kernels ``bindings`` (slot -> kernel)."""
    h = hashlib.sha256(_PLATFORM.encode() + _template_identity(template).encode())
    for slot in sorted(bindings):
        h.update(slot.encode() + b"=" + _kernel_identity(bindings[slot]).encode())
    return h.hexdigest()[:20]


def compose_loop(components: dict[str, Component],
                 template: ModuleType = loop_template) -> ModuleType:
    """The loop module specialised for ``components`` (kind -> component).

    The module has ``run_chunk`` and the Python driver's entry points ``py_tick_time``,
    ``py_control_tick``, ``py_finish_tick``, ``py_advance_dynamics`` and ``py_check_state`` (see
    :mod:`rehabgp.core.loop`). Another ``template`` (a module whose ``KERNEL_SLOTS`` maps
    ``(kind, kernel)`` to the module-level names it calls, such as the offline estimator
    driver :mod:`rehabgp.recordings.replay_template`) is specialised and cached the same way.
    """
    bindings = _bindings(components, template.KERNEL_SLOTS)
    key = _key(bindings, template)
    mod = _MODULES.get(key)
    if mod is not None:
        return mod
    source = inspect.getsource(template)
    path = cache_dir() / f"loop_{key}.py"
    for attempt in range(3):
        try:
            mod = _load(path, source, f"rehabgp_loop_{key}")
            break
        except (OSError, RuntimeError):
            # another process pruned the file while this one was loading it: write it again
            if attempt == 2:
                raise
    for slot, fn in bindings.items():
        setattr(mod, slot, fn)
    mod.key = key
    _MODULES[key] = mod
    return mod


def _returns_fit(ret, n: int | None) -> bool:
    """Whether numba's return type ``ret`` is what a signature with ``n`` returned values
    needs (None: anything; 1: an integer code; n: an n-tuple of numbers, or a 1-d array,
    which the loop unpacks)."""
    if n is None:
        return True
    if n == 1:
        return isinstance(ret, numba.types.Integer | numba.types.Boolean)
    if isinstance(ret, numba.types.Array):
        return ret.ndim == 1
    return isinstance(ret, numba.types.BaseTuple) and len(ret) == n and all(
        isinstance(e, numba.types.Number | numba.types.Boolean) for e in ret)


def return_type(fn, args: tuple):
    """numba's return type of the kernel ``fn`` compiled (not run) for the types of ``args``;
    numba's ``TypingError`` when it does not type with them."""
    types = tuple(numba.typeof(a) for a in args)
    fn.compile(types)
    return fn.overloads[types].signature.return_type


def kernel_fits(fn, args: tuple, n: int | None) -> bool:
    """Whether the kernel ``fn`` types with ``args`` and returns what a signature with ``n``
    returned values needs (:func:`_returns_fit`), without running it."""
    try:
        ret = return_type(fn, args)
    except numba.core.errors.TypingError:
        return False
    return _returns_fit(ret, n)


def kernel_typing_error(components: dict[str, Component], arguments: dict,
                        error: Exception) -> Exception:
    """The error to raise for ``error``, a numba typing error of the loop composed of
    ``components``: a TypeError naming the kernel that does not compile with the arguments the
    loop passes (``arguments``: ``(kind, kernel) -> args``, the template's
    ``kernel_arguments``) or returns the wrong shape, with the signature its slot expects;
    ``error`` itself when every kernel types alone."""
    for (kind, name), args in arguments.items():
        comp = components.get(kind)
        if comp is None:
            continue
        fn = comp.checked_kernels()[name]
        shown, spec = comp.user_function(name)
        what = f"the {kind} kernel {name!r} of {type(comp).__name__}, {kernel_name(shown)},"
        try:
            ret = return_type(fn, args)
        except numba.core.errors.TypingError as exc:
            detail = " ".join(line.strip() for line in str(exc).splitlines()[1:3])
            types = ", ".join(str(numba.typeof(a)) for a in args)
            return TypeError(f"{what} does not compile with the arguments the loop passes "
                             f"({types}); it must be {spec}: {detail}")
        if not _returns_fit(ret, _parse_signature(spec)[1]):
            return TypeError(f"{what} returns {ret}; it must be {spec}")
    return error


def _load(path: Path, source: str, name: str) -> ModuleType:
    """Import the loop module at ``path`` (written first when missing or different)."""
    try:
        current = path.read_text()
    except FileNotFoundError:
        current = None
    if current != source:
        fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", dir=path.parent)
        with os.fdopen(fd, "w") as fh:
            fh.write(source)
        os.replace(tmp, path)
        prune(path.parent)  # a new entry: keep the cache within its bounds
    touch(path)
    spec = importlib.util.spec_from_file_location(name, path)
    mod = importlib.util.module_from_spec(spec)
    # registered so that numba can pickle references to the module's functions by name
    sys.modules[name] = mod
    spec.loader.exec_module(mod)
    return mod
