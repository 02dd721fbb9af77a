"""Report: figure functions (each takes ``ax=`` and returns it), tables, and HTML/PDF writers.

Seventh stage of the data flow; it reads fits (FIT.json) and uses the model.
By role: :mod:`.document` (the blocks), :mod:`.verdict` (the verdict box),
:mod:`.tables`, :mod:`.figures` with :mod:`.bands` (model bands), and
:mod:`.render` (HTML, and that HTML printed to PDF).
"""

from __future__ import annotations

from .document import Block, build_document, dynamics_rows, parameter_rows, quality_rows
from .figures import (
    dense_grid,
    plot_bode_magnitude,
    plot_bode_phase,
    plot_family,
    plot_residuals,
    plot_sigma,
    plot_snr,
)
from .render import REPORT_SUFFIXES, load_fits, render_html, write_pdf, write_report

__all__ = [
    "REPORT_SUFFIXES",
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
    "plot_sigma",
    "plot_snr",
    "quality_rows",
    "render_html",
    "write_pdf",
    "write_report",
]
