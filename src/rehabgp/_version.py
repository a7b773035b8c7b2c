"""The package's version, read from its installed metadata (pyproject.toml's [project] version).

Its own module so that any module can name the version without importing the package's face
(:mod:`rehabgp`, which imports everything).
"""

from importlib import metadata as _metadata

try:
    __version__ = _metadata.version("rehabgp")
except _metadata.PackageNotFoundError:  # pragma: no cover - a source tree that is not installed
    __version__ = "0+unknown"

__all__ = ["__version__"]
