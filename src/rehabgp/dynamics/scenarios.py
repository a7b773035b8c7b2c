"""Named unknown-dynamics scenarios h(t, q, qd) (SPEC section 2) and user dynamics.

A scenario is the acceleration-level term ``h`` in ``qdd = M^-1 (tau - C qd - Q) + h`` that the
nominal model does not contain. Every compiled h is a :class:`~rehabgp.core.components.Dynamics`
component: the built-in scenarios are :class:`Scenario` objects bound to the *true* plant's
parameters, and a user's ``numba.njit`` function ``h(t, q, qd) -> (2,)`` becomes a
:class:`UserDynamics`; both run in the compiled loop. A plain Python callable works too, through
the Python loop.
"""

from __future__ import annotations

import functools
import importlib
import importlib.util
import sys
import warnings
from collections.abc import Callable
from pathlib import Path

import numpy as np
from numba import njit

from rehabgp._deprecation import UNRELEASED, warn_deprecated
from rehabgp._errors import UserCodeError, exit_description, exits_raise
from rehabgp._validation import as_array, check_real, describe
from rehabgp.core.components import Dynamics, check_arity, is_kernel, no_update_dynamics
from rehabgp.core.compose import kernel_fits
from rehabgp.dynamics import kernels as HK
from rehabgp.dynamics.patient import patient
from rehabgp.robot.params import RobotParams
from rehabgp.signals import MultiSine

__all__ = [
    "SCENARIOS",
    "PythonDynamicsWarning",
    "Scenario",
    "UserDynamics",
    "eq35",
    "eq36",
    "friction",
    "human_force",
    "make_scenario",
    "resolve_reference",
    "zero",
]


class PythonDynamicsWarning(UserWarning):
    """Unknown dynamics given as a plain Python function: the run uses the slow Python loop."""


def _evaluate(kernel, t, q, qd, p, s) -> np.ndarray:
    q = as_array("q", q, shape=(2,))
    qd = as_array("qd", qd, shape=(2,))
    t = check_real("t", t)
    return np.array(kernel(t, np.concatenate([q, qd]), p, s), dtype=float)


class Scenario(Dynamics):
    """A built-in unknown-dynamics scenario, callable as ``h(t, q, qd) -> ndarray (2,)``.

    Parameters
    ----------
    name : str
        Registry name.
    kernel : numba function
        Its ``h(t, x, p, s) -> (h1, h2)`` kernel, with ``p`` a
        :class:`~rehabgp.dynamics.kernels.ScenarioParams`: ``p.mv = params.packed()`` and
        ``p.coeffs`` (see :mod:`rehabgp.dynamics.kernels`). A kernel that reads the layout
        before 0.7.0, ``p = [params.packed(), *coeffs]`` (``p[MV_SIZE:]`` its coefficients),
        still gets it, with a DeprecationWarning, until 0.9.0.
    coeffs : array_like
        Scenario coefficients in the kernel's layout.
    params : RobotParams
        Parameters of the true plant (lengths, masses) that the scenario uses.
    options : dict
        The options it was built with (recorded in result metadata).
    """

    def __init__(self, name: str, kernel, coeffs, params: RobotParams, options: dict) -> None:
        if not is_kernel(kernel):
            raise TypeError(f"kernel must be a numba.njit function h(t, x, p, s), got "
                            f"{describe(kernel)}")
        self.name = name
        self.kernel = kernel
        self.coeffs = np.ascontiguousarray(coeffs, dtype=np.float64).reshape(-1)
        self.plant_params = RobotParams.coerce(params)
        self.options = options
        self._p = _scenario_params(kernel, self.plant_params.packed(), self.coeffs)

    def kernels(self):
        return {"h": self.kernel, "update": no_update_dynamics}

    def params(self, ctx=None) -> HK.ScenarioParams | np.ndarray:
        if isinstance(self._p, np.ndarray):  # the layout before 0.7.0 (deprecated)
            return self._p.copy()
        return HK.ScenarioParams(self._p.mv.copy(), self._p.coeffs.copy())

    def __call__(self, t, q, qd) -> np.ndarray:
        """Evaluate h at time ``t`` (s), joint angles ``q`` (rad) and rates ``qd`` (rad/s)."""
        return _evaluate(self.kernel, t, q, qd, self._p, np.zeros(1))

    def with_params(self, params: RobotParams) -> Scenario:
        """The same scenario bound to another plant's parameters."""
        return Scenario(self.name, self.kernel, self.coeffs, params, self.options)

    def to_dict(self) -> dict:
        """JSON-serialisable description for metadata."""
        return {"name": self.name, "options": _jsonable(self.options)}

    def __repr__(self) -> str:
        return f"Scenario({self.name!r}, options={self.options})"


def _scenario_params(kernel, mv: np.ndarray, coeffs: np.ndarray):
    """The parameters of a scenario's ``kernel``: a :class:`ScenarioParams`, or the packed
    array ``[mv, *coeffs]`` of the layout before 0.7.0 for a kernel that returns two numbers
    with that layout only (warned: deprecated since 0.7.0, removed in 0.9.0). A kernel that
    does with neither gets the typed parameters: the loop names it and the signature it must
    have (``compose.kernel_typing_error``)."""
    typed = HK.ScenarioParams(mv, coeffs)
    packed = np.concatenate([mv, coeffs])
    if _returns_two_numbers(kernel, typed) or not _returns_two_numbers(kernel, packed):
        return typed
    name = getattr(kernel, "__name__", "kernel")
    warn_deprecated(f"a Scenario kernel ({name}) reading p = [params.packed(), *coeffs]",
                    "p.mv and p.coeffs (rehabgp.dynamics.kernels.ScenarioParams)", UNRELEASED,
                    stacklevel=5)
    return packed


def _returns_two_numbers(kernel, p) -> bool:
    """Whether ``kernel(t, x, p, s)`` types with this ``p`` and returns two numbers: compiled
    for the types (from the disk cache for the built-ins), not run, so a kernel that would
    fail at the probe's state is still judged by its types."""
    return kernel_fits(kernel, (0.0, np.zeros(4), p, np.zeros(1)), 2)


@functools.cache
def _adapter(fn, with_params: bool):
    """The ``h(t, x, p, s)`` kernel that calls a user's ``fn(t, q, qd[, p])``.

    The slices are views (no copy); ``fn`` may return an array or a 2-tuple. The user's Python
    function is compiled again here, inlined at numba's IR level into the kernel with the
    loop's error model, so that it is optimised together with the loop like a built-in.
    """
    inner = njit(inline="always", error_model="numpy")(fn.py_func)
    # unpacked, so that a result of another length fails to compile (named by the loop)
    if with_params:
        @njit(inline="always", error_model="numpy")
        def h(t, x, p, s):  # pragma: no cover - compiled
            r0, r1 = inner(t, x[0:2], x[2:4], p)
            return float(r0), float(r1)
    else:
        @njit(inline="always", error_model="numpy")
        def h(t, x, p, s):  # pragma: no cover - compiled
            r0, r1 = inner(t, x[0:2], x[2:4])
            return float(r0), float(r1)
    return h


class UserDynamics(Dynamics):
    """A user's compiled unknown dynamics, run in the compiled loop.

    Parameters
    ----------
    fn : numba function
        ``h(t, q, qd) -> array (2,)`` (or a 2-tuple) in rad/s^2, decorated with
        ``@numba.njit``; with ``params`` given, ``h(t, q, qd, p)``.
    params : array_like, optional
        Coefficients bound to the run without editing code: passed as ``p`` (float64 array).
        A factory that closes over its coefficients works as well; the closure values are part
        of the compiled loop's cache key.
    name : str, optional
        Name recorded in metadata; the function's name by default.

    Examples
    --------
    >>> import numba, numpy as np
    >>> @numba.njit
    ... def viscous(t, q, qd, p):
    ...     return -p * qd
    >>> h = UserDynamics(viscous, params=[0.8, 0.4])
    """

    def __init__(self, fn, params=None, name: str | None = None) -> None:
        if not is_kernel(fn):
            raise TypeError(f"fn must be a numba.njit function h(t, q, qd), got {describe(fn)}; "
                            f"a plain Python callable runs through the Python loop instead")
        self.fn = fn
        self.p = None if params is None else as_array("params", params, ndim=1)
        check_arity(fn, self._signature(), "fn")
        self.name = name or getattr(fn, "__name__", "user")
        self._kernel = _adapter(fn, self.p is not None)

    def _signature(self) -> str:
        return "h(t, q, qd, p) -> (h1, h2)" if self.p is not None else "h(t, q, qd) -> (h1, h2)"

    def user_function(self, name: str):
        if name == "h":
            return self.fn, self._signature()
        return super().user_function(name)

    def kernels(self):
        return {"h": self._kernel, "update": no_update_dynamics}

    def params(self, ctx=None) -> np.ndarray:
        return np.zeros(1) if self.p is None else self.p.copy()

    def __call__(self, t, q, qd) -> np.ndarray:
        """Evaluate h from Python (the same compiled function the loop calls)."""
        return _evaluate(self._kernel, t, q, qd, self.params(), np.zeros(1))

    def with_params(self, params: RobotParams) -> UserDynamics:
        """Itself: a user's h does not depend on the plant's parameters."""
        return self

    def to_dict(self) -> dict:
        return {"name": self.name, "callable": True, "compiled": True,
                "params": None if self.p is None else self.p.tolist()}

    def __repr__(self) -> str:
        return f"UserDynamics({self.name!r})"


def _jsonable(obj):
    if isinstance(obj, dict):
        return {k: _jsonable(v) for k, v in obj.items()}
    if isinstance(obj, list | tuple | np.ndarray):
        return np.asarray(obj, dtype=float).tolist()
    return obj


def zero(params: RobotParams) -> Scenario:
    """No unknown dynamics: h = 0."""
    return Scenario("zero", HK.zero_h, [], params, {})


def eq35(params: RobotParams) -> Scenario:
    """The paper's continuous example, eq. 35: h = Jp(q) [sin t + 1, 2 cos t + 0.5]^T.

    ``Jp`` is the Jacobian exactly as printed in eq. 6 (SPEC section 2), with the plant's l1, l2.
    """
    return Scenario("eq35", HK.eq35_h, [], params, {})


def eq36(params: RobotParams) -> Scenario:
    """The paper's discontinuous example, eq. 36.

    ``h = Jp(q) [sign(sin t - cos 2t + 1), sign(2 cos t + 0.5)]^T`` with the printed Jacobian.
    """
    return Scenario("eq36", HK.eq36_h, [], params, {})


def human_force(
    params: RobotParams,
    offset=(0.0, -20.0),
    amplitude=(10.0, 15.0),
    omega=(1.3, 2.1),
    phase=(0.0, 0.5),
) -> Scenario:
    """Force applied by the user at the tip: h = -M(q)^-1 J(q)^T f(t) with the true J (eq. 15).

    ``f(t)`` is a two-channel multi-sine in N along x and y (see :class:`MultiSine`); the
    defaults are a leg pushing down with about 20 N plus slow voluntary oscillations.
    """
    force = MultiSine(amplitude=amplitude, omega=omega, phase=phase, offset=offset)
    return Scenario("human_force", HK.human_force_h, force.coeffs(), params, force.to_dict())


def friction(
    params: RobotParams,
    viscous=(0.5, 0.3),
    coulomb=(0.4, 0.2),
    smoothing: float = 0.01,
) -> Scenario:
    """Joint friction: h = -M^-1 (b qd + fc s(qd)), s = tanh(qd / smoothing), or sign if 0.

    Parameters
    ----------
    viscous : array_like, shape (2,)
        Viscous coefficients b in N m s/rad (>= 0).
    coulomb : array_like, shape (2,)
        Coulomb levels fc in N m (>= 0).
    smoothing : float
        Velocity scale of the tanh approximation of sign in rad/s (>= 0; 0 gives exact sign).
    """
    b = as_array("viscous", viscous, shape=(2,))
    fc = as_array("coulomb", coulomb, shape=(2,))
    if np.any(b < 0) or np.any(fc < 0):
        raise ValueError(f"viscous and coulomb must be >= 0, got {b.tolist()}, {fc.tolist()}")
    vs = check_real("smoothing", smoothing, low=0.0)
    options = {"viscous": b.tolist(), "coulomb": fc.tolist(), "smoothing": vs}
    return Scenario("friction", HK.friction_h, [*b, *fc, vs], params, options)


SCENARIOS: dict[str, Callable[..., Dynamics]] = {
    "zero": zero,
    "eq35": eq35,
    "eq36": eq36,
    "human_force": human_force,
    "friction": friction,
    "patient": patient,  # a knee patient (rehabgp.dynamics.patient), options per term
}


def _is_own_module(name: str) -> bool:
    return name == "rehabgp" or name.startswith("rehabgp.")


def _reference_file(mod_name: str, base_dir) -> Path | None:
    """The file a reference names: ``"x.py"`` or ``"sub/x.py"``, or ``"pkg.mod"`` when
    ``base_dir/pkg/mod.py`` exists; ``None`` for a module to import by name."""
    if mod_name.endswith(".py"):
        path = Path(mod_name)
        return path if path.is_absolute() else Path(base_dir or ".") / path
    if base_dir is not None:
        path = Path(base_dir) / (mod_name.replace(".", "/") + ".py")
        if path.is_file():
            return path
    return None


def _exec_file(path: Path, ref: str):
    if not path.is_file():
        raise ValueError(f"{ref!r}: no such file {path}")
    spec = importlib.util.spec_from_file_location(f"_rehabgp_user_{path.stem}", path)
    module = importlib.util.module_from_spec(spec)
    try:
        with exits_raise():
            spec.loader.exec_module(module)
    except SystemExit as exc:
        raise UserCodeError(f"error in your function {ref} while importing {path}: "
                            f"{exit_description(exc)}", function=ref) from exc
    except Exception as exc:
        raise UserCodeError(f"error in your function {ref} while importing {path}: raised "
                            f"{type(exc).__name__}: {exc}", function=ref) from exc
    return module


def _import_module(mod_name: str, ref: str, base_dir):
    added = base_dir is not None and str(base_dir) not in sys.path
    if added:
        sys.path.insert(0, str(base_dir))
    try:
        with exits_raise():
            return importlib.import_module(mod_name)
    except ImportError as exc:
        raise ValueError(f"could not import module {mod_name!r} of {ref!r}: {exc}") from exc
    except SystemExit as exc:
        raise UserCodeError(f"error in your function {ref} while importing module "
                            f"{mod_name!r}: {exit_description(exc)}", function=ref) from exc
    except Exception as exc:
        raise UserCodeError(f"error in your function {ref} while importing module "
                            f"{mod_name!r}: raised {type(exc).__name__}: {exc}",
                            function=ref) from exc
    finally:
        if added:
            sys.path.remove(str(base_dir))


def resolve_reference(ref: str, base_dir: str | Path | None = None, *,
                      allow_outside: bool = False, allow_import: bool | None = None) -> Callable:
    """Load the function of ``"file.py:function"`` or ``"package.module:function"``.

    Resolving a reference **runs code**: the file or module is executed as on import. Where the
    reference comes from a configuration file (``base_dir`` given), the code must live inside
    that file's folder tree unless the caller opts in.

    Parameters
    ----------
    ref : str
        ``"file.py:function"`` (a path relative to ``base_dir``, or ``"sub/file.py"``),
        ``"module:function"`` with ``base_dir/module.py`` (dots name subfolders), or
        ``"package.module:function"`` imported by name.
    base_dir : path, optional
        Folder of the configuration the reference was read from; relative files resolve
        against it (against the working folder when omitted).
    allow_outside : bool
        Allow a file outside ``base_dir``'s tree (``"../x.py"``, an absolute path, a symlink
        leading out). Refused by default; ignored when ``base_dir`` is omitted.
    allow_import : bool, optional
        Allow importing a module by name from ``sys.path`` (modules of rehabgp itself are always
        allowed). By default allowed when ``base_dir`` is omitted (a reference written in
        Python code, as before) and refused when it is given (a reference read from a file).

    Raises
    ------
    ValueError
        If the reference is malformed, refused by the rules above, the file or module is missing,
        or the attribute is not callable.
    UserCodeError
        If executing the file or module raises (a ``ValueError`` subclass).
    """
    if not isinstance(ref, str) or ref.count(":") != 1 or not all(ref.split(":")):
        raise ValueError(f"a callable reference must look like 'module:function', got {ref!r}")
    mod_name, attr = ref.split(":")
    if allow_import is None:
        allow_import = base_dir is None
    path = _reference_file(mod_name, base_dir)
    if path is not None:
        if base_dir is not None and not allow_outside:
            base = Path(base_dir).resolve()
            if Path(mod_name).is_absolute() or not path.resolve().is_relative_to(base):
                raise ValueError(
                    f"{ref!r} names code outside the configuration's folder {base}; running "
                    f"it needs --allow-code-outside-config (allow_outside=True)")
        module = _exec_file(path, ref)
    else:
        if not (allow_import or _is_own_module(mod_name)):
            raise ValueError(
                f"{ref!r} imports the Python module {mod_name!r} by name (no file "
                f"{mod_name.replace('.', '/')}.py next to the configuration); running it needs "
                f"--allow-import (allow_import=True)")
        module = _import_module(mod_name, ref, base_dir)
    fn = getattr(module, attr, None)
    if not callable(fn):
        raise ValueError(f"{ref!r}: module {mod_name!r} has no callable named {attr!r}")
    return fn


def make_scenario(spec, params: RobotParams, base_dir=None, **options):
    """Resolve an unknown-dynamics specification.

    Parameters
    ----------
    spec : str, Dynamics or callable
        A registry name (see ``SCENARIOS``), a ``"module:function"`` reference, a
        :class:`Scenario` (rebound to ``params``), any other
        :class:`~rehabgp.core.components.Dynamics` component, or a callable
        ``h(t, q, qd) -> (2,)``: a ``numba.njit`` one becomes a :class:`UserDynamics` (compiled
        loop), a plain Python one is returned as it is (Python loop, with a one-time warning).
    params : RobotParams
        True plant parameters used by the built-in scenarios.
    base_dir : path, optional
        Folder against which a ``"file.py:function"`` reference is resolved.
    **options
        Keyword options of the named scenario (for example ``viscous=`` for ``"friction"``).

    Returns
    -------
    Dynamics or callable
    """
    if isinstance(spec, Scenario | UserDynamics):
        if options:
            raise ValueError(f"options cannot be given together with a {type(spec).__name__}")
        return spec.with_params(params)
    if isinstance(spec, Dynamics):
        if options:
            raise ValueError("options cannot be given together with a Dynamics object")
        return spec
    if isinstance(spec, str):
        if ":" in spec:
            if options:
                raise ValueError(f"options are not accepted for a callable reference {spec!r}")
            return make_scenario(resolve_reference(spec, base_dir), params)
        factory = SCENARIOS.get(spec)
        if factory is None:
            known = ", ".join(sorted(SCENARIOS))
            raise ValueError(f"unknown dynamics {spec!r}; known scenarios: {known}")
        try:
            return factory(params, **options)
        except (TypeError, ValueError) as exc:
            raise ValueError(f"bad options for scenario {spec!r}: {exc}") from None
    if callable(spec):
        if options:
            raise ValueError("options cannot be given together with a callable")
        if is_kernel(spec):
            return UserDynamics(spec)
        _warn_python(spec)
        return spec
    raise TypeError(
        f"dynamics must be a scenario name, 'module:function', a Scenario or a callable, "
        f"got {describe(spec)}"
    )


_WARNED: set = set()


def _warn_python(fn) -> None:
    """Warn once per function that a plain Python h runs the slow Python loop."""
    key = getattr(fn, "__qualname__", None) or repr(fn)
    if key in _WARNED:
        return
    _WARNED.add(key)
    warnings.warn(f"dynamics {key!r} is a plain Python function, so the simulation runs its "
                  f"Python loop (about 100x slower than compiled); decorate it with "
                  f"@numba.njit (signature h(t, q, qd) -> array of 2) to run it compiled",
                  PythonDynamicsWarning, stacklevel=3)
