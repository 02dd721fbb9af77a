"""Batch: identification jobs, the full ``run`` pipeline, and re-fitting archives in bulk.

Top of the data flow; it uses every stage below it.
"""

from __future__ import annotations

from .cluster import CONNECT_TIMEOUT_S, WORKER_TIMEOUT_S
from .jobs import fit_inputs
from .pipeline import MAX_SEED, RunOutputs, identify
from .refit import BEING_WRITTEN, SUMMARY_COLUMNS, RefitRow, find_archives, refit, refit_one

__all__ = [
    "BEING_WRITTEN",
    "CONNECT_TIMEOUT_S",
    "MAX_SEED",
    "SUMMARY_COLUMNS",
    "WORKER_TIMEOUT_S",
    "RefitRow",
    "RunOutputs",
    "find_archives",
    "fit_inputs",
    "identify",
    "refit",
    "refit_one",
]
