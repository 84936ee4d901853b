"""The installed distribution's version (``"0+unknown"`` when the package is not installed)."""

from __future__ import annotations

try:
    from importlib.metadata import version as _version

    __version__ = _version("jaxballast")
except ImportError:  # importlib.metadata.PackageNotFoundError: not installed
    __version__ = "0+unknown"

__all__ = ["__version__"]
