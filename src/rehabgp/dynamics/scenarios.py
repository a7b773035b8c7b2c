"""Named unknown-dynamics scenarios h(t, q, qd) (SPEC section 2).

A scenario is the acceleration-level term ``h`` in ``qdd = M^-1 (tau - C qd - Q) + h`` that the
nominal model does not contain. Built-in scenarios are :class:`Scenario` objects bound to the
*true* plant's parameters; the compiled simulation loop evaluates them natively. Any Python
callable ``h(t, q, qd) -> (2,)`` works too (the simulator then runs its Python loop).
"""

from __future__ import annotations

import importlib
import importlib.util
import sys
from collections.abc import Callable
from pathlib import Path

import numpy as np

from rehabgp._errors import UserCodeError
from rehabgp._validation import as_array, check_real, describe
from rehabgp.robot import kernels as K
from rehabgp.robot.params import RobotParams
from rehabgp.signals import MultiSine

__all__ = [
    "SCENARIOS",
    "Scenario",
    "eq35",
    "eq36",
    "friction",
    "human_force",
    "make_scenario",
    "resolve_reference",
    "zero",
]


class Scenario:
    """A built-in unknown-dynamics scenario, callable as ``h(t, q, qd) -> ndarray (2,)``.

    Parameters
    ----------
    name : str
        Registry name.
    code : int
        Kernel code (``rehabgp.robot.kernels.H_*``).
    coeffs : ndarray
        Scenario coefficients in the kernel's layout.
    params : RobotParams
        Parameters of the true plant (lengths, masses) that the scenario uses.
    options : dict
        The options it was built with (recorded in result metadata).
    """

    def __init__(self, name: str, code: int, coeffs, params: RobotParams, options: dict) -> None:
        self.name = name
        self.code = int(code)
        self.coeffs = np.ascontiguousarray(coeffs, dtype=np.float64).reshape(-1)
        if self.coeffs.size == 0:
            self.coeffs = np.zeros(1)
        self.params = params
        self.options = options
        self._mv = params.packed()

    def __call__(self, t, q, qd) -> np.ndarray:
        """Evaluate h at time ``t`` (s), joint angles ``q`` (rad) and rates ``qd`` (rad/s)."""
        q = as_array("q", q, shape=(2,))
        qd = as_array("qd", qd, shape=(2,))
        t = check_real("t", t)
        h = K.unknown_dynamics(self.code, self.coeffs, self._mv, t, q[0], q[1], qd[0], qd[1])
        return np.array(h)

    def with_params(self, params: RobotParams) -> Scenario:
        """The same scenario bound to another plant's parameters."""
        return make_scenario(self.name, params, **self.options)

    def to_dict(self) -> dict:
        """JSON-serialisable description for metadata."""
        return {"name": self.name, "options": _jsonable(self.options)}

    def __repr__(self) -> str:
        return f"Scenario({self.name!r}, options={self.options})"


def _jsonable(obj):
    if isinstance(obj, dict):
        return {k: _jsonable(v) for k, v in obj.items()}
    if isinstance(obj, list | tuple | np.ndarray):
        return np.asarray(obj, dtype=float).tolist()
    return obj


def zero(params: RobotParams) -> Scenario:
    """No unknown dynamics: h = 0."""
    return Scenario("zero", K.H_ZERO, [], params, {})


def eq35(params: RobotParams) -> Scenario:
    """The paper's continuous example, eq. 35: h = Jp(q) [sin t + 1, 2 cos t + 0.5]^T.

    ``Jp`` is the Jacobian exactly as printed in eq. 6 (SPEC section 2), with the plant's l1, l2.
    """
    return Scenario("eq35", K.H_EQ35, [], params, {})


def eq36(params: RobotParams) -> Scenario:
    """The paper's discontinuous example, eq. 36.

    ``h = Jp(q) [sign(sin t - cos 2t + 1), sign(2 cos t + 0.5)]^T`` with the printed Jacobian.
    """
    return Scenario("eq36", K.H_EQ36, [], params, {})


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
    return Scenario("human_force", K.H_HUMAN_FORCE, force.coeffs(), params, force.to_dict())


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
    return Scenario("friction", K.H_FRICTION, [*b, *fc, vs], params, options)


SCENARIOS: dict[str, Callable[..., Scenario]] = {
    "zero": zero,
    "eq35": eq35,
    "eq36": eq36,
    "human_force": human_force,
    "friction": friction,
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
        spec.loader.exec_module(module)
    except Exception as exc:
        raise UserCodeError(f"could not import {path}: {exc} ({type(exc).__name__} raised "
                            f"by user code)", function=ref) from exc
    return module


def _import_module(mod_name: str, ref: str, base_dir):
    added = base_dir is not None and str(base_dir) not in sys.path
    if added:
        sys.path.insert(0, str(base_dir))
    try:
        return importlib.import_module(mod_name)
    except ImportError as exc:
        raise ValueError(f"could not import module {mod_name!r} of {ref!r}: {exc}") from exc
    except Exception as exc:
        raise UserCodeError(f"could not import module {mod_name!r} of {ref!r}: {exc} "
                            f"({type(exc).__name__} raised by user code)", function=ref) from exc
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
    spec : str, Scenario or callable
        A registry name (see ``SCENARIOS``), a ``"module:function"`` reference, a
        :class:`Scenario` (rebound to ``params``) or a callable ``h(t, q, qd) -> (2,)``.
    params : RobotParams
        True plant parameters used by the built-in scenarios.
    base_dir : path, optional
        Folder against which a ``"file.py:function"`` reference is resolved.
    **options
        Keyword options of the named scenario (for example ``viscous=`` for ``"friction"``).

    Returns
    -------
    Scenario or callable
    """
    if isinstance(spec, Scenario):
        if options:
            raise ValueError("options cannot be given together with a Scenario object")
        return spec.with_params(params)
    if isinstance(spec, str):
        if ":" in spec:
            if options:
                raise ValueError(f"options are not accepted for a callable reference {spec!r}")
            return resolve_reference(spec, base_dir)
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
        return spec
    raise TypeError(
        f"dynamics must be a scenario name, 'module:function', a Scenario or a callable, "
        f"got {describe(spec)}"
    )
