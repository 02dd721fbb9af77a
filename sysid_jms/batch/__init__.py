"""Batch: identification jobs, the full ``run`` pipeline, and re-fitting archives in bulk.

Top of the data flow; it uses every stage below it.
"""

from __future__ import annotations

from .jobs import fit_inputs
from .pipeline import RunOutputs, identify
from .refit import SUMMARY_COLUMNS, RefitRow, find_archives, refit, refit_one

__all__ = [
    "SUMMARY_COLUMNS",
    "RefitRow",
    "RunOutputs",
    "find_archives",
    "fit_inputs",
    "identify",
    "refit",
    "refit_one",
]
