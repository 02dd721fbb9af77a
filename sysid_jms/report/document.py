"""The report's content, as a list of blocks (headings, text, tables, figures) built from fits.

The HTML and PDF writers render the same blocks, so both formats carry the same content.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Any

from matplotlib.figure import Figure

from ..fit import FitResult, measured_dynamics
from ..model import PARAMETER_SPECS, analyse
from .figures import plot_bode_magnitude, plot_bode_phase, plot_family, plot_residuals

__all__ = ["Block", "build_document", "dynamics_rows", "parameter_rows", "quality_rows"]

_Z95 = 1.959963984540054


@dataclass(frozen=True)
class Block:
    """One piece of the report.

    Attributes
    ----------
    kind : {"heading", "text", "table", "figure", "code"}
    text : str
        Heading, paragraph or code text; a figure's caption; a table's title.
    header : list of str
        Table header.
    rows : list of list of str
        Table rows.
    figure : matplotlib Figure or None
    """

    kind: str
    text: str = ""
    header: list[str] = field(default_factory=list)
    rows: list[list[str]] = field(default_factory=list)
    figure: Figure | None = None


def _fmt(x: Any, digits: int = 5) -> str:
    if x is None or (isinstance(x, float) and not math.isfinite(x)):
        return "n/a" if x is None or math.isnan(x) else "inf"
    return f"{x:.{digits}g}"


def _pm(value: float | None, stderr: float | None) -> str:
    if value is None:
        return "n/a"
    return f"{_fmt(value)} ± {_fmt(None if stderr is None else _Z95 * stderr, 2)}"


def parameter_rows(fit: FitResult) -> list[list[str]]:
    """Rows of the parameter table: nominal, fitted, stderr, 95 % interval, change %."""
    rows = []
    for name, p in fit.parameters.items():
        nominal, value = p.nominal, p.value
        change = 100 * (value - nominal) / nominal if nominal else math.nan
        if p.vary:
            lo, hi = p.ci95
            interval = f"[{_fmt(lo)}, {_fmt(hi)}]"
            if p.interval == "profile":
                interval += " (profile)"
            state = "yes" if p.determined else "NOT DETERMINED"
            if p.at_bound:
                state += ", at bound"
            stderr = _fmt(p.stderr, 3)
        else:
            tol = p.tolerance_rel or 0.0
            interval, state, stderr = "", f"fixed, ± {100 * tol:.0f} %" if tol else "fixed", ""
        rows.append(
            [
                name,
                PARAMETER_SPECS[name].unit,
                _fmt(nominal),
                _fmt(value, 6),
                stderr,
                interval,
                "" if not nominal else f"{change:+.2f}",
                state,
            ]
        )
    return rows


def dynamics_rows(fit: FitResult) -> list[list[str]]:
    """Pole/zero table: measured off the FRF, exact from the fit, the paper's approximations."""
    fitted, nominal = fit.values, fit.nominal
    rows = []
    done = set()
    for ds in fit.datasets:
        if ds.output != "tension" or ds.alpha in done:
            continue
        done.add(ds.alpha)
        alpha = ds.alpha
        measured = measured_dynamics(ds.frf(), fitted)
        exact = {(e["name"], e["of"]): e for e in analyse(fitted, alpha=alpha).approx_errors}
        nominal_approx = analyse(nominal, alpha=alpha).approx_hz
        derived = fit.derived.at(alpha)
        exact_hz = {} if derived is None else derived.exact_hz
        for name, of, label in (
            ("lfp", "poles", "low-frequency pole (14)"),
            ("lfz", "tension", "low-frequency zero (15)"),
            ("mrz", "tension", "mid-range zero (21)"),
        ):
            e = exact.get((name, of))
            if e is None:
                continue
            q = exact_hz.get(name)
            stderr = None if q is None else q.stderr
            meas = measured[name]
            row = [
                f"{alpha:g}",
                label,
                _fmt(meas),
                _pm(e["exact_hz"], stderr),
                _fmt(e["approx_hz"]),
                _fmt(nominal_approx[name]),
            ]
            for model in (e["exact_hz"], nominal_approx[name]):
                if meas is None:
                    row += ["n/a", "n/a"]
                else:
                    row += [f"{model - meas:+.3f}", f"{100 * (model - meas) / meas:+.2f}"]
            rows.append(row)
    return rows


def quality_rows(fit: FitResult) -> list[list[str]]:
    """List data quality per step and output: SNR, THD, samples, flags, used by the fit."""
    rows = []
    for ds in fit.datasets:
        p = ds.points
        for i in range(len(p)):
            h, sigma = complex(p.value[i]), float(p.sigma[i])
            rel = 100 * sigma / abs(h) if math.isfinite(sigma) and abs(h) > 0 else math.nan
            rows.append(
                [
                    ds.dataset,
                    ds.output,
                    str(p.step[i]),
                    _fmt(float(p.frequency_hz[i])),
                    _fmt(abs(h)),
                    f"{rel:.3g}",
                    _fmt(_number(p.snr_db[i]), 3),
                    _fmt(_number(p.thd_pct[i]), 3),
                    str(p.n_used[i]),
                    ", ".join(p.flags[i]) or "-",
                    "yes" if p.used[i] else "no",
                ]
            )
    return rows


def _figure(height: float = 4.0, width: float = 7.5, rows: int = 1, cols: int = 1) -> tuple:
    fig = Figure(figsize=(width, height), layout="constrained")
    axes = fig.subplots(rows, cols, squeeze=False)
    return fig, axes


def build_document(fits: list[tuple[str, FitResult]]) -> list[Block]:
    """Build every block of the report, for one or several fits."""
    blocks: list[Block] = [Block("heading", "sysid_jms identification report")]
    for title, fit in fits:
        blocks += _fit_blocks(title, fit)
    return blocks


def _number(x: float) -> float | None:
    """Return a number as the tables show it: None (n/a) where it is unknown (NaN)."""
    return None if math.isnan(x) else float(x)


def _verdict_blocks(fit: FitResult) -> list[Block]:
    """Return the verdict, the gain only where the data determine it, and the warnings."""
    undetermined = fit.undetermined
    why = f" (not determined: {', '.join(undetermined)}; see the notes)" if undetermined else ""
    out = [Block("text", f"Verdict: {fit.verdict.status}{why}.")]
    gain = fit.derived.ideal_alpha
    interval = None if gain is None else gain.exact.interval95()
    if gain is not None and interval is not None:
        approx = (
            f"; eq. 23 gives k_ant/k_ag = {_fmt(gain.approx.value, 4)}"
            if gain.approx.determined
            else ""
        )
        out.append(
            Block(
                "text",
                f"Recommended decoupling gain: alpha = {_fmt(gain.exact.value, 4)}, 95 % interval "
                f"[{_fmt(interval[0])}, {_fmt(interval[1])}] (exact: the numerator of eq. 11 "
                f"vanishes at DC){approx}.",
            )
        )
    elif gain is not None:
        advice = (gain.exact.advice or "not determined from these data").rstrip(".")
        out.append(Block("text", f"Recommended decoupling gain: {advice}."))
    for line in fit.warnings:
        out.append(Block("text", f"Warning: {line}."))
    return out


def _fit_blocks(title: str, fit: FitResult) -> list[Block]:
    fitted, nominal = fit.values, fit.nominal
    st = fit.statistics
    out = [
        Block("heading", title),
        Block(
            "text",
            f"Joint fit of {len(fit.datasets)} datasets, {st.n_points} points, "
            f"{st.n_free} free parameters: chi-square {st.chi2:.1f}, reduced "
            f"chi-square {st.redchi:.3f} (near 1 when the model explains the data "
            f"within the measured uncertainty).",
        ),
    ]
    out += _verdict_blocks(fit)
    out.append(
        Block(
            "table",
            "Parameters",
            [
                "parameter",
                "unit",
                "nominal",
                "fitted",
                "stderr",
                "95 % interval",
                "change %",
                "determined",
            ],
            parameter_rows(fit),
        )
    )
    notes = list(fit.identifiability.advice) + [c.note for c in fit.identifiability.combinations]
    for note in notes:
        out.append(Block("text", f"Note: {note}."))
    for ds in fit.datasets:
        fig, ax = _figure(5.5, rows=2)
        plot_bode_magnitude(ds, fitted=fitted, nominal=nominal, ax=ax[0, 0])
        plot_bode_phase(ds, fitted=fitted, nominal=nominal, ax=ax[1, 0])
        out.append(
            Block(
                "figure",
                f"Bode plot of {ds.dataset} ({ds.output}): measured "
                "points with 95 % bars, fitted and nominal model.",
                figure=fig,
            )
        )
    fig, axes = _figure(
        2.6 * math.ceil(len(fit.datasets) / 2), rows=math.ceil(len(fit.datasets) / 2), cols=2
    )
    for ax, ds in zip(axes.flat, fit.datasets, strict=False):
        plot_residuals(ds, ax=ax)
    for ax in list(axes.flat)[len(fit.datasets) :]:
        ax.set_visible(False)
    out.append(
        Block(
            "figure",
            "Residuals normalised by sigma: within +-2 for about 95 % of "
            "points when sigma is right and the model fits.",
            figure=fig,
        )
    )
    out.append(
        Block(
            "table",
            "Poles and zeros: measured, model, and how far apart",
            [
                "alpha",
                "dynamics",
                "measured [Hz]",
                "fitted exact [Hz] (± 95 %)",
                "fitted approx [Hz]",
                "nominal approx [Hz]",
                "fit - measured [Hz]",
                "[%]",
                "nominal - measured [Hz]",
                "[%]",
            ],
            dynamics_rows(fit),
        )
    )
    fig, ax = _figure(3.6, rows=1, cols=2, width=10)
    plot_family(fitted, output="applied", ax=ax[0, 0])
    plot_family(fitted, output="position", ax=ax[0, 1])
    out.append(
        Block(
            "figure",
            "Applied tension and joint position over decoupling gains, for "
            "the identified parameters (the paper's Figs. 6 and 7).",
            figure=fig,
        )
    )
    out.append(
        Block(
            "table",
            "Data quality per step",
            [
                "dataset",
                "output",
                "step",
                "f [Hz]",
                "|H|",
                "sigma/|H| [%]",
                "SNR [dB]",
                "THD [%]",
                "samples",
                "flags",
                "fitted",
            ],
            quality_rows(fit),
        )
    )
    prov = fit.provenance
    rows = [
        ["software", str(prov.get("software_version", "n/a"))],
        ["fitted (UTC)", str(prov.get("created_utc", "n/a"))],
        ["settings", str(prov.get("settings", {}))],
    ]
    for item in prov.get("inputs", []):
        rows.append(
            [
                str(item.get("path")),
                f"sha256 {item.get('sha256')}"
                + (f", protocol {item.get('protocol_name')}" if "protocol_name" in item else ""),
            ]
        )
    out.append(Block("table", "Provenance", ["item", "value"], rows))
    for item in prov.get("inputs", []):
        if item.get("protocol_text"):
            out.append(Block("code", f"# protocol of {item['path']}\n{item['protocol_text']}"))
    return out
