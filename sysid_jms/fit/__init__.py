"""Fit: the grey-box lmfit fit of the AA model to measured FRFs, its result and its honesty.

Sixth stage of the data flow; it uses the model and the FRF records. By role:
:mod:`.residuals` (the whitened residual, with :mod:`.weights`), :mod:`.start`
(start values from the FRF), :mod:`.solve` (the fit), :mod:`.identifiability`
(what the data determine), :mod:`.profile` (profile-likelihood intervals),
:mod:`.derived` (poles, zeros, ideal gain), :mod:`.validation` (goodness of
fit, warnings, verdict) and :mod:`.result` (the record and FIT.json).
:mod:`.design` chooses the next measurement from a fit (sequential
experiment design, docs/design.md).
"""

from __future__ import annotations

from .design import CandidateSet, Design, NoiseModel, Prior, StopRule, design_next_step, should_stop
from .residuals import DEFAULT_FIXED, DEFAULT_FREE, Dataset, FitProblem, prepare
from .result import FitResult
from .settings import FitSettings
from .solve import DEFAULT_TOLERANCE, fit
from .start import initial_guess, lmfit_parameters, measured_dynamics

__all__ = [
    "CandidateSet",
    "DEFAULT_FIXED",
    "DEFAULT_FREE",
    "DEFAULT_TOLERANCE",
    "Dataset",
    "Design",
    "FitProblem",
    "FitResult",
    "FitSettings",
    "NoiseModel",
    "Prior",
    "StopRule",
    "design_next_step",
    "fit",
    "initial_guess",
    "lmfit_parameters",
    "measured_dynamics",
    "prepare",
    "should_stop",
]
