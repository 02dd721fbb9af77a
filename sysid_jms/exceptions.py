"""The one exception hierarchy of sysid_jms.

Every error that sysid_jms raises on purpose derives from :class:`SysidError`,
and also from the builtin that fits it, so callers can catch either::

    SysidError
    ├── ParameterError(ValueError)   bad model parameter name, value or file content
    └── InputFileError(OSError)      a file that cannot be read or has the wrong form

The CLI turns any :class:`SysidError` into one line ``error: <message>`` on
stderr and exit code 2.
"""

from __future__ import annotations

__all__ = ["InputFileError", "ParameterError", "SysidError"]


class SysidError(Exception):
    """Base class of every error raised on purpose by sysid_jms."""


class ParameterError(SysidError, ValueError):
    """A model parameter has an unknown name or an invalid value."""


class InputFileError(SysidError, OSError):
    """An input file is missing, unreadable, or not in the expected form."""
