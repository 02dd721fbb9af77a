"""The installed version of sysid_jms (importlib.metadata is read only when it is asked for)."""

from __future__ import annotations

from importlib.metadata import PackageNotFoundError, version

__all__ = ["__version__"]

try:
    __version__ = version("sysid_jms")
except PackageNotFoundError:  # pragma: no cover - running from a source tree
    __version__ = "0+unknown"
