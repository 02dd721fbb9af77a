"""The agonist/antagonist (AA) model: parameters, frequency responses, state space, poles/zeros.

This is the first stage of the data flow; it imports nothing else of sysid_jms
but the exceptions.
"""

from __future__ import annotations

from .parameters import (
    PARAMETER_NAMES,
    PARAMETER_SPECS,
    PRESETS,
    Parameters,
    ParameterSpec,
    load_parameters,
    parse_assignment,
    preset,
)
from .polezero import (
    PoleZeroAnalysis,
    Root,
    analyse,
    approximations,
    ideal_alpha,
    poles,
    zeros,
)
from .response import OUTPUTS, ModelResponse, Output, frequency_response, transfer_parts
from .statespace import (
    PHYSICAL_OUTPUTS,
    STATE_NAMES,
    balance,
    physical_matrices,
    state_space,
    transfer_function,
)

__all__ = [
    "OUTPUTS",
    "PARAMETER_NAMES",
    "PARAMETER_SPECS",
    "PHYSICAL_OUTPUTS",
    "PRESETS",
    "STATE_NAMES",
    "ModelResponse",
    "Output",
    "ParameterSpec",
    "Parameters",
    "PoleZeroAnalysis",
    "Root",
    "analyse",
    "approximations",
    "balance",
    "frequency_response",
    "ideal_alpha",
    "load_parameters",
    "parse_assignment",
    "physical_matrices",
    "poles",
    "preset",
    "state_space",
    "transfer_function",
    "transfer_parts",
    "zeros",
]
