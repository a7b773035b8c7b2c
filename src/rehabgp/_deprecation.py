"""Old public spellings kept working with a ``DeprecationWarning`` that names the new one.

The policy (CHANGELOG.md, "Deprecation policy"): a renamed or removed public name keeps working
for at least one full minor release after the release that first warns about it; the warning
names the new spelling and the release that may remove the old one.

- :func:`renamed_keywords` maps old keyword arguments of a function or constructor to new ones;
- :func:`deprecated_alias` is a class attribute (property or method) under an old name;
- :func:`moved_names` serves names that moved to another module (a module ``__getattr__``);
- :func:`moved_module` keeps a module path importable after the module itself moved;
- :func:`renamed_names` serves module attributes under their old names (a module
  ``__getattr__``);
- :class:`RenamedKeys` is a returned dict whose old keys still read the new ones.
"""

from __future__ import annotations

import functools
import importlib
import inspect
import sys
import types
import warnings

__all__ = ["UNRELEASED", "RenamedKeys", "deprecated_alias", "moved_module", "moved_names",
           "renamed_keywords", "renamed_names", "warn_deprecated"]

#: the release that first ships what the changelog's "Unreleased" section deprecates: the
#: ``since`` of those deprecations, in one place
UNRELEASED = "0.7.0"


def removal(since: str) -> str:
    """The release that may remove what ``since`` deprecates: it works through every release
    of the next minor one (0.5.0 -> 0.7.0, 0.6.0 -> 0.8.0)."""
    major, minor = (int(part) for part in since.split(".")[:2])
    return f"{major}.{minor + 2}.0"


#: the release that may remove what 0.5.0 deprecates (see the policy above)
REMOVAL = removal("0.5.0")


def warn_deprecated(old: str, new: str, since: str, stacklevel: int = 3) -> None:
    """Warn that ``old`` is deprecated since ``since`` in favour of ``new``."""
    warnings.warn(f"{old} is deprecated since rehabgp {since} and will be removed in "
                  f"{removal(since)}; use {new} instead", DeprecationWarning,
                  stacklevel=stacklevel)


def renamed_keywords(since: str, **renames):
    """Decorator: accept old keyword names of the decorated function, with a warning.

    ``renames`` maps an old keyword to its new name, or to ``(new, index)`` when the old
    keyword became one entry of a tuple-valued new one (``p0=3`` -> ``power=(3, q0)``, the
    other entries from the new keyword's default). Giving an old keyword together with its
    new one raises ``TypeError``.
    """

    def decorate(func):
        sig = inspect.signature(func)
        name = func.__qualname__.removesuffix(".__init__")

        @functools.wraps(func)
        def wrapper(*args, **kwargs):
            old_given = [k for k in renames if k in kwargs]
            if not old_given:
                return func(*args, **kwargs)
            merged: dict[str, list] = {}
            for old in old_given:
                target = renames[old]
                new, index = (target, None) if isinstance(target, str) else target
                if new in kwargs:
                    raise TypeError(f"{name}() got both {old}= (deprecated) and {new}=; "
                                    f"pass only {new}=")
                value = kwargs.pop(old)
                if index is None:
                    kwargs[new] = value
                    spelling = f"{new}=..."
                else:
                    if new not in merged:
                        merged[new] = list(sig.parameters[new].default)
                    merged[new][index] = value
                    olds = [k for k, v in renames.items() if not isinstance(v, str) and
                            v[0] == new]
                    spelling = f"{new}=({', '.join(olds)})"
                warn_deprecated(f"{name}({old}=...)", spelling, since)
            kwargs.update({k: tuple(v) for k, v in merged.items()})
            return func(*args, **kwargs)

        return wrapper

    return decorate


def deprecated_alias(new: str, since: str, method: bool = False):
    """A class attribute under an old name that warns and reads ``new``.

    ``method=True``: the old name is a method calling the new method with the same arguments;
    otherwise a read-only property returning the new attribute.
    """

    class _Alias:
        def __set_name__(self, owner, old):
            self.name = old

        def __get__(self, obj, owner=None):
            if obj is None:
                return self
            old = f"{type(obj).__name__}.{self.name}"
            if method:
                target = getattr(obj, new)

                @functools.wraps(target)
                def call(*args, **kwargs):
                    warn_deprecated(f"{old}()", f"{new}()", since)
                    return target(*args, **kwargs)

                return call
            warn_deprecated(old, new, since)
            return getattr(obj, new)

    return _Alias()


def moved_names(module: str, since: str, **moves):
    """A module ``__getattr__`` serving names that moved: ``moves`` maps a name to the module
    that holds it now (``__getattr__ = moved_names(__name__, "0.2.0", X="rehabgp.other")``)."""

    def __getattr__(attr):
        if attr in moves:
            warn_deprecated(f"{module}.{attr}", f"{moves[attr]}.{attr}", since)
            return getattr(importlib.import_module(moves[attr]), attr)
        raise AttributeError(f"module {module!r} has no attribute {attr!r}")

    return __getattr__


def renamed_names(module: str, since: str, **renames):
    """A module ``__getattr__`` serving attributes under their old names: ``renames`` maps an
    old name to the new one in the same module
    (``__getattr__ = renamed_names(__name__, "0.7.0", OLD="NEW")``)."""

    def __getattr__(attr):
        if attr in renames:
            warn_deprecated(f"{module}.{attr}", f"{module}.{renames[attr]}", since)
            return getattr(sys.modules[module], renames[attr])
        raise AttributeError(f"module {module!r} has no attribute {attr!r}")

    return __getattr__


class RenamedKeys(dict):
    """A dict (what a function returns) whose renamed keys still read under their old names,
    with a warning naming the new key; iteration, ``len`` and serialisation see only the new.

    ``RenamedKeys(values, {"old": "new"}, since, owner)``: ``owner`` names the dict in the
    warning (``"SuperTwistingObserver.diagnose()"``).
    """

    def __init__(self, values, renames: dict[str, str], since: str, owner: str) -> None:
        super().__init__(values)
        self._renames, self._since, self._owner = dict(renames), since, owner

    def _key(self, key):
        if key in self._renames and not dict.__contains__(self, key):
            new = self._renames[key]
            warn_deprecated(f"{self._owner}[{key!r}]", f"{self._owner}[{new!r}]", self._since,
                            stacklevel=4)
            return new
        return key

    def __getitem__(self, key):
        return dict.__getitem__(self, self._key(key))

    def get(self, key, default=None):
        return dict.get(self, self._key(key), default)

    def __contains__(self, key):
        return dict.__contains__(self, self._key(key))

    def __reduce__(self):  # copies and pickles keep the old keys working
        return type(self), (dict(self), self._renames, self._since, self._owner)


def moved_module(old: str, since: str, *new: str) -> types.ModuleType:
    """Keep the module path ``old`` importable after its contents moved to the modules ``new``.

    Registers in :data:`sys.modules` a stand-in module without a file (so ``import old`` and
    ``from old import X`` work, and the old path holds no copy that could drift): reading an
    attribute ``X`` imports the ``new`` modules in turn and returns the first one's ``X``, with
    a warning naming its new spelling. Nothing is imported until an attribute is read.
    """
    proxy = types.ModuleType(old, f"Deprecated since rehabgp {since}: moved to "
                                  f"{', '.join(new)}.")

    def __getattr__(attr):
        if not attr.startswith("__"):
            for target in new:
                module = importlib.import_module(target)
                if hasattr(module, attr):
                    warn_deprecated(f"{old}.{attr}", f"{target}.{attr}", since)
                    return getattr(module, attr)
        raise AttributeError(f"module {old!r} has no attribute {attr!r}")

    proxy.__getattr__ = __getattr__
    return sys.modules.setdefault(old, proxy)
