"""Fit: the grey-box lmfit fit of the AA model to measured FRFs, its result and identifiability.

Sixth stage of the data flow; it uses the model and the FRF records.
"""

from __future__ import annotations

from .core import (
    DEFAULT_FIXED,
    DEFAULT_FREE,
    Dataset,
    FitProblem,
    initial_guess,
    lmfit_parameters,
    measured_dynamics,
    prepare,
)
from .result import FitResult, fit
from .settings import FitSettings

__all__ = [
    "DEFAULT_FIXED",
    "DEFAULT_FREE",
    "Dataset",
    "FitProblem",
    "FitResult",
    "FitSettings",
    "fit",
    "initial_guess",
    "lmfit_parameters",
    "measured_dynamics",
    "prepare",
]
