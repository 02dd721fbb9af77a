"""Batch: identification jobs, the full ``run`` pipeline, and re-fitting archives in bulk.

Top of the data flow; it uses every stage below it.
"""

from __future__ import annotations

from .jobs import fit_inputs

__all__ = ["fit_inputs"]
