"""sysid_jms: system identification of tendon-driven joint motion simulators.

The package follows the data flow ``model -> excitation -> acquisition ->
archive -> frf -> fit -> report``, with ``batch`` and ``cli`` on top. Only the
stable public names are re-exported here.
"""

from __future__ import annotations

from importlib.metadata import PackageNotFoundError, version

from .exceptions import InputFileError, ParameterError, SysidError
from .model import (
    OUTPUTS,
    PARAMETER_NAMES,
    PRESETS,
    ModelResponse,
    Parameters,
    PoleZeroAnalysis,
    Root,
    analyse,
    frequency_response,
    ideal_alpha,
    load_parameters,
    poles,
    preset,
    state_space,
    transfer_function,
    zeros,
)

try:
    __version__ = version("sysid_jms")
except PackageNotFoundError:  # pragma: no cover - running from a source tree
    __version__ = "0+unknown"

__all__ = [
    "OUTPUTS",
    "PARAMETER_NAMES",
    "PRESETS",
    "InputFileError",
    "ModelResponse",
    "ParameterError",
    "Parameters",
    "PoleZeroAnalysis",
    "Root",
    "SysidError",
    "__version__",
    "analyse",
    "frequency_response",
    "ideal_alpha",
    "load_parameters",
    "poles",
    "preset",
    "state_space",
    "transfer_function",
    "zeros",
]
