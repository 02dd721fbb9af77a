"""Report: figure functions (each takes ``ax=`` and returns it), tables, and HTML/PDF writers.

Seventh stage of the data flow; it reads FIT.json content and uses the model.
"""

from __future__ import annotations

from .document import Block, build_document, dynamics_rows, parameter_rows, quality_rows
from .figures import (
    dense_grid,
    plot_bode_magnitude,
    plot_bode_phase,
    plot_family,
    plot_residuals,
)
from .render import load_fits, render_html, write_pdf, write_report

__all__ = [
    "Block",
    "build_document",
    "dense_grid",
    "dynamics_rows",
    "load_fits",
    "parameter_rows",
    "plot_bode_magnitude",
    "plot_bode_phase",
    "plot_family",
    "plot_residuals",
    "quality_rows",
    "render_html",
    "write_pdf",
    "write_report",
]
