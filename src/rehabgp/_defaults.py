"""Defaults read from the constructors' signatures, so that they are stated exactly once."""

from __future__ import annotations

import inspect

__all__ = ["argument_default"]


def argument_default(fn, name: str):
    """The default of argument ``name`` of ``fn`` (a function or a class), tuples as lists.

    Raises ``KeyError`` if ``fn`` has no such argument or it has no default, so that a renamed
    argument breaks loudly here rather than silently changing a default elsewhere.
    """
    param = inspect.signature(fn).parameters[name]
    if param.default is inspect.Parameter.empty:
        raise KeyError(f"{getattr(fn, '__qualname__', fn)}({name}) has no default")
    value = param.default
    return list(value) if isinstance(value, tuple) else value
