"""The one exception hierarchy of sysid_jms.

Every error that sysid_jms raises on purpose derives from :class:`SysidError`,
and also from the builtin that fits it, so callers can catch either::

    SysidError
    ├── ParameterError(ValueError)   bad model parameter name, value or file content
    ├── ProtocolError(ValueError)    a sweep protocol with an unknown key, a bad value,
    │                                or amplitudes that would exceed a limit
    ├── InputFileError(OSError)      a file that cannot be read or has the wrong form
    │   └── RecordingFormatError     a foreign recording (CSV/MAT) that cannot be imported
    ├── ArchiveError(OSError)        an archive that cannot be written, read or resumed
    ├── FitError(ValueError)         a fit that cannot be set up (no data, bad --fix/--free)
    ├── MissingExtraError(ImportError) an optional dependency is not installed
    └── RigError(RuntimeError)       the rig cannot run a sweep (no stream found, a stream
        │                            of the wrong form, a bad rig option)
        └── SafetyAbort              the sweep was stopped for safety: a limit was reached;
            │                        the command was ramped down and the archive records why
            └── RigFault             the rig's stream misbehaved (a NaN, a gap, a wrong
                                     shape or type, time running backwards, a flood,
                                     silence, or timing beyond tolerance): stopped likewise

The CLI turns any :class:`SysidError` into one line ``error: <message>`` on
stderr and exit code 2, or 3 for a :class:`RigError` (the rig stopped or
could not start a sweep).
"""

from __future__ import annotations

__all__ = [
    "ArchiveError",
    "FitError",
    "InputFileError",
    "MissingExtraError",
    "ParameterError",
    "ProtocolError",
    "RecordingFormatError",
    "RigError",
    "RigFault",
    "SafetyAbort",
    "StepRefused",
    "SysidError",
]


class SysidError(Exception):
    """Base class of every error raised on purpose by sysid_jms."""


class ParameterError(SysidError, ValueError):
    """A model parameter has an unknown name or an invalid value."""


class InputFileError(SysidError, OSError):
    """An input file is missing, unreadable, or not in the expected form."""


class ProtocolError(SysidError, ValueError):
    """A sweep protocol is invalid or would exceed one of its limits."""


class ArchiveError(SysidError, OSError):
    """An archive cannot be created, read, or resumed as asked."""


class RigError(SysidError, RuntimeError):
    """The acquisition rig cannot run, or stopped running, a sweep."""


class SafetyAbort(RigError):
    """A safety limit was reached; the command was ramped down to zero.

    Attributes
    ----------
    reason : str
        What happened, naming the limit, e.g. ``"tension 163.2 N above max_tension_n 150 N"``.
    step : int
        Index of the step during which it happened.
    detail : str
        What was done about it, e.g. which archive keeps how many steps ("" if unknown).
    """

    _what = "sweep aborted"

    def __init__(self, reason: str, step: int, detail: str = "") -> None:
        tail = f"; {detail}" if detail else ""
        super().__init__(f"{self._what} in step {step}: {reason}{tail}")
        self.reason = reason
        self.step = step
        self.detail = detail


class StepRefused(SafetyAbort):
    """The rig refused a step before playing any of it: nothing was sent, nothing to ramp down.

    A rig that moves raises it when the move to the step's angle, or the angle
    itself, would break a limit; the sweep records it in ``/abort`` with no
    samples. Any other :class:`SafetyAbort` from a rig's ``play`` may come after
    samples were sent.
    """


class RigFault(SafetyAbort):
    """The rig's stream misbehaved, so the limits could not be checked; the command was ramped down.

    A NaN or non-number, a measurement of the wrong shape, time stamps running
    backwards, more samples than were commanded, a gap or silence longer than
    the tolerance, or too many dropped or late samples. Same attributes as
    :class:`SafetyAbort`.
    """

    _what = "rig fault, sweep stopped"


class RecordingFormatError(InputFileError):
    """A foreign recording has missing columns, bad time stamps, NaNs, or too few steps."""


class FitError(SysidError, ValueError):
    """A fit cannot be set up or run: no usable points, or bad fixed/free choices."""


class MissingExtraError(SysidError, ImportError):
    """An optional dependency (an extra such as ``lsl`` or ``dask``) is not installed."""
