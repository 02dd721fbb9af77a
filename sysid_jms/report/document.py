"""The report's content: blocks (headings, text, boxes, tables, figures) built from fits.

The HTML writer renders the blocks, and the PDF is that HTML printed
(:mod:`.render`), so both formats carry the same content. Each fit gets a
titled section that opens with its verdict box; several fits also get a
comparison table, side by side, at the top.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Literal

from matplotlib.figure import Figure

from ..fit import FitResult
from ..fit.records import DatasetFit
from ..model import Parameters, ideal_alpha
from ..model.response import MAX_ALPHA_MODEL
from .bands import model_band
from .figures import (
    dense_grid,
    plot_bode_magnitude,
    plot_bode_phase,
    plot_family,
    plot_residuals,
    plot_sigma,
    plot_snr,
    plot_trace,
)
from .measurement import AMPLITUDE_HEADER, amplitude_rows, read_archives, trace_items, worst_points
from .tables import (
    BANDWIDTH_HEADER,
    DYNAMICS_HEADER,
    PARAMETER_HEADER,
    QUALITY_HEADER,
    bandwidth_rows,
    comparison_rows,
    dynamics_rows,
    parameter_rows,
    provenance_rows,
    quality_rows,
)
from .verdict import control_gains, verdict_lines

__all__ = [
    "Block",
    "build_document",
    "dynamics_rows",
    "parameter_rows",
    "quality_rows",
]

BlockKind = Literal["heading", "text", "box", "table", "figure", "code"]
Tone = Literal["", "ok", "warnings", "undetermined"]


@dataclass(frozen=True)
class Block:
    """One piece of the report.

    Attributes
    ----------
    kind : {"heading", "text", "box", "table", "figure", "code"}
    text : str
        Heading, paragraph or code text; a figure's caption; a table's title;
        a box's title; a code block's summary line.
    header : list of str
        Table header.
    rows : list of list of str
        Table rows.
    figure : matplotlib Figure or None
    level : int
        Heading level (1 for the report's title).
    lines : tuple of str
        A box's lines.
    tone : {"", "ok", "warnings", "undetermined"}
        A box's tone (its colour).
    code : str
        A code block's text.
    """

    kind: BlockKind
    text: str = ""
    header: list[str] = field(default_factory=list)
    rows: list[list[str]] = field(default_factory=list)
    figure: Figure | None = None
    level: int = 2
    lines: tuple[str, ...] = ()
    tone: Tone = ""
    code: str = ""

    def __post_init__(self) -> None:
        for row in self.rows:
            if len(row) != len(self.header):
                raise ValueError(
                    f"table {self.text!r}: a row of {len(row)} cells under {len(self.header)} "
                    "headers"
                )


def _figure(height: float, width: float = 7.5, rows: int = 1, cols: int = 1, **kw) -> tuple:
    fig = Figure(figsize=(width, height), layout="constrained")
    axes = fig.subplots(rows, cols, squeeze=False, **kw)
    return fig, axes


def _titles(fits: Sequence[tuple[str, FitResult]]) -> list[str]:
    """Return a distinct, non-empty title per fit."""
    out: list[str] = []
    for i, (title, _) in enumerate(fits, start=1):
        base = title or f"fit {i}"
        name, n = base, 2
        while name in out:
            name, n = f"{base} ({n})", n + 1
        out.append(name)
    return out


def build_document(
    fits: list[tuple[str, FitResult]],
    *,
    db: bool = False,
    folders: Sequence[Path | None] | None = None,
) -> list[Block]:
    """Build every block of the report, for one or several fits.

    Parameters
    ----------
    fits : list of (title, FitResult)
    db : bool, optional
        Magnitudes in dB rather than on a log axis.
    folders : sequence of Path or None, optional
        Per fit, the folder its FIT.json was read from: an input archive named
        by a relative path is also looked for there.
    """
    blocks: list[Block] = [Block("heading", "sysid_jms identification report", level=1)]
    titles = _titles(fits)
    if len(fits) > 1:
        named = list(zip(titles, (f for _, f in fits), strict=True))
        blocks.append(Block("heading", "Comparison of the fits"))
        blocks.append(
            Block(
                "table",
                "The fits side by side (values ± 95 %)",
                ["", *titles],
                comparison_rows(named),
            )
        )
    where = list(folders) if folders is not None else [None] * len(fits)
    for title, (_, fit), folder in zip(titles, fits, where, strict=True):
        blocks += _fit_blocks(title, fit, db=db, folder=folder)
    return blocks


def _by_output(fit: FitResult) -> dict[str, list[DatasetFit]]:
    out: dict[str, list[DatasetFit]] = {}
    for ds in fit.datasets:
        out.setdefault(ds.output, []).append(ds)
    return out


def _fit_blocks(title: str, fit: FitResult, *, db: bool, folder: Path | None) -> list[Block]:
    fitted = fit.values
    st = fit.statistics
    out = [
        Block("heading", f"Fit: {title}"),
        Block("box", "Verdict", lines=tuple(verdict_lines(fit)), tone=fit.verdict.status),
    ]
    out += [Block("text", f"Warning: {line}.") for line in fit.warnings]
    out.append(
        Block(
            "text",
            f"Joint fit of {len(fit.datasets)} datasets, {st.n_points} points, "
            f"{st.n_free} free parameters: chi-square {st.chi2:.1f}, reduced "
            f"chi-square {st.redchi:.3f} (near 1 when the model explains the data "
            f"within the measured uncertainty)"
            + (f", p = {st.p_value:.2g}." if st.p_value is not None else "."),
        )
    )
    out += _control_blocks(fit)
    out.append(Block("table", "Parameters", PARAMETER_HEADER, parameter_rows(fit)))
    notes = list(fit.identifiability.advice) + [c.note for c in fit.identifiability.combinations]
    out += [Block("text", f"Note: {note}.") for note in notes]
    out += _response_figures(fit, db=db)
    n = len(fit.datasets)
    fig, axes = _figure(2.5 * math.ceil(n / 2), width=10, rows=math.ceil(n / 2), cols=2)
    for ax, ds in zip(axes.flat, fit.datasets, strict=False):
        plot_residuals(ds, ax=ax)
    for ax in list(axes.flat)[n:]:
        ax.set_visible(False)
    out.append(
        Block(
            "figure",
            "Residuals normalised by sigma: within ±2 for about 95 % of "
            "points when sigma is right and the model fits.",
            figure=fig,
        )
    )
    out.append(
        Block(
            "table",
            "Poles and zeros: measured, fitted, approximated",
            DYNAMICS_HEADER,
            dynamics_rows(fit),
        )
    )
    out.append(
        Block(
            "text",
            "Measured values come from local rational fits to the tension FRF alone "
            "(independent of the physical model); fitted exact values are the model's roots at "
            "the fitted parameters; the paper's approximations are eqs. 14, 15 and 21 at the "
            "fitted and at the nominal parameters.",
        )
    )
    out += _family_blocks(fit, fitted)
    fig, ax = _figure(3.2, width=10)
    plot_snr(list(fit.datasets), ax=ax[0, 0])
    out.append(
        Block(
            "figure",
            "Measurement quality: signal-to-noise ratio of every point; a red x marks a point "
            "the fit left out for its flags (listed in the table below).",
            figure=fig,
        )
    )
    from .plan import plan_blocks  # a designed run's plan (it builds on Block)

    out += plan_blocks(fit, folder)
    out += _measurement_blocks(fit, folder)
    out.append(Block("table", "Data quality per step", QUALITY_HEADER, quality_rows(fit)))
    out.append(Block("table", "Provenance", ["item", "value"], provenance_rows(fit)))
    for item in fit.provenance.get("inputs", []):
        if item.get("protocol_text"):
            out.append(
                Block(
                    "code",
                    f"protocol {item.get('protocol_name') or ''} ({item['path']})",
                    code=item["protocol_text"],
                )
            )
    return out


def _measurement_blocks(fit: FitResult, folder: Path | None) -> list[Block]:
    """Per-step amplitudes with capping, and the worst steps' time traces, from the archives."""
    worst = worst_points(fit)
    keep: dict[str, set[int]] = {}
    for name, step, _ in worst:
        keep.setdefault(name, set()).add(step)
    archives, missing = read_archives(fit, keep, folder=folder)
    out = [Block("text", f"Archive not read: {line}.") for line in missing]
    if not archives:
        if not missing:
            out.append(
                Block(
                    "text",
                    "No archives among the inputs: amplitudes and time traces are not shown.",
                )
            )
        return out
    rows = amplitude_rows(archives)
    n_capped = sum(1 for r in rows if r[5] == "CAPPED")
    out.append(
        Block(
            "table",
            "Command and response amplitudes per step"
            + (f" ({n_capped} steps capped at the protocol's max_command_mps)" if n_capped else ""),
            AMPLITUDE_HEADER,
            rows,
        )
    )
    items = trace_items(archives, worst)
    if items:
        fig, axes = _figure(2.3, width=10, rows=1, cols=len(items))
        for ax, (name, step, why, channels, window, f) in zip(axes.flat, items, strict=True):
            plot_trace(channels, window, f, title=f"{name}, step {step} ({f:g} Hz)\n{why}", ax=ax)
        out.append(
            Block(
                "figure",
                "Time traces of the worst steps (flagged first, then the lowest SNR): six periods "
                "from the middle of each step's measurement window, tension (blue) and position "
                "(orange).",
                figure=fig,
            )
        )
    return out


def _control_blocks(fit: FitResult) -> list[Block]:
    """Return the paper's claim in numbers for this rig, or why the data cannot give it."""
    undetermined = fit.undetermined
    if undetermined:
        gain = fit.ideal_gain
        advice = gain.advice if gain is not None and gain.advice else "not determined"
        return [
            Block(
                "text",
                "Tension-control bandwidth and coupling to joint position: not determined from "
                f"these data ({', '.join(undetermined)} not determined; {advice.rstrip('.')}).",
            )
        ]
    rows, note = bandwidth_rows(fit)
    return [
        Block(
            "table",
            "Tension control at the fitted parameters: bandwidth within ±3 dB of the ideal "
            "stiffness response (each gain's own static stiffness k_0), and coupling to joint "
            "position (the paper's Figs. 6-7)",
            BANDWIDTH_HEADER,
            rows,
        ),
        Block("text", note),
    ]


def _response_figures(fit: FitResult, *, db: bool) -> list[Block]:
    """One figure per output: dedicated and decoupled overlaid, with bands and sigma/|H|."""
    out = []
    fitted, nominal = fit.values, fit.nominal
    for output, group in _by_output(fit).items():
        bands = [model_band(fit, ds, dense_grid(ds.points.frequency_hz)) for ds in group]
        fig, ax = _figure(7.0, width=8.5, rows=3, sharex=True, height_ratios=[3, 2, 1.4])
        plot_bode_magnitude(group, fitted=fitted, nominal=nominal, ax=ax[0, 0], bands=bands, db=db)
        plot_bode_phase(group, fitted=fitted, ax=ax[1, 0], bands=bands)
        plot_sigma(group, ax=ax[2, 0])
        ax[0, 0].set_xlabel("")
        ax[1, 0].set_xlabel("")
        missing = [ds.alpha for ds, b in zip(group, bands, strict=True) if b is None]
        band_note = "shaded: the fitted model's 95 % band" if not missing else _no_band(fit)
        names = ", ".join(sorted({ds.dataset for ds in group}))
        out.append(
            Block(
                "figure",
                f"{output.capitalize()} response ({names}): measured points with 95 % bars, the "
                f"fitted model per alpha ({band_note}), the nominal model dashed, and each "
                "point's relative uncertainty sigma/|H| below.",
                figure=fig,
            )
        )
    return out


def _no_band(fit: FitResult) -> str:
    """Say why the figure has no model band."""
    if fit.undetermined:
        return "no model band: the data do not determine " + ", ".join(fit.undetermined)
    if any(p.at_bound for p in fit.parameters.values() if p.vary):
        return "no model band: a parameter sits at its bound"
    return (
        "no model band: this FIT.json does not record how the fixed parameters' tolerances "
        "move the estimates, or a standard error is not finite"
    )


def _family_blocks(fit: FitResult, fitted: Parameters) -> list[Block]:
    alphas = [(a, f"{label} (alpha = {a:.3g})") for label, a in control_gains(fit)]
    if fit.recommended_gain is None:
        ideal = ideal_alpha(fitted)["exact"]
        # an undetermined fit can put it anywhere, even beyond what the model evaluates
        if math.isfinite(ideal) and abs(ideal) <= MAX_ALPHA_MODEL:
            alphas.append((ideal, f"ideal at the fitted values ({ideal:.3g}; not determined)"))
    fig, ax = _figure(3.4, rows=1, cols=2, width=10)
    plot_family(fitted, output="applied", ax=ax[0, 0], alphas=alphas)
    plot_family(fitted, output="position", ax=ax[0, 1], alphas=alphas)
    return [
        Block(
            "figure",
            "Applied tension against the ideal stiffness response (dotted: ±3 dB, the "
            "bandwidth's limits) and joint motion per actuator motion, for the identified "
            "parameters (the paper's Figs. 6 and 7).",
            figure=fig,
        )
    ]
