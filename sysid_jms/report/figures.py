"""Report figures. Each function draws on the ``ax`` it is given and returns it.

They take a fit's dataset records (:class:`~sysid_jms.fit.records.DatasetFit`)
and model parameters; nothing here computes a fit or reads a file. Legends
sit outside the axes, so they never cover data.
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np
from matplotlib.axes import Axes
from matplotlib.ticker import NullFormatter

from ..fit.records import DatasetFit
from ..model import Parameters, frequency_response
from ..model.bandwidth import deviation_db
from .bands import Band

__all__ = [
    "dense_grid",
    "plot_bode_magnitude",
    "plot_bode_phase",
    "plot_family",
    "plot_residuals",
    "plot_sigma",
    "plot_snr",
    "plot_trace",
]

_Z95 = 1.959963984540054
_COLOURS = ("tab:blue", "tab:orange", "tab:green", "tab:purple", "tab:brown", "tab:olive")


def dense_grid(frequency_hz: np.ndarray, n: int = 400) -> np.ndarray:
    """Return a log grid a little wider than the measured frequencies [Hz]."""
    f = np.asarray(frequency_hz, dtype=float)
    return np.geomspace(f.min() / 1.2, f.max() * 1.2, n)


def _name(ds: DatasetFit) -> str:
    """Return the dataset's name as matplotlib shows it (a ``$`` would start mathtext)."""
    return ds.dataset.replace("$", r"\$")


def _legend(ax: Axes) -> None:
    handles, _ = ax.get_legend_handles_labels()
    if handles:
        ax.legend(loc="upper left", bbox_to_anchor=(1.01, 1.0), fontsize=7.5, borderaxespad=0)


def _colour(i: int) -> str:
    return _COLOURS[i % len(_COLOURS)]


def plot_bode_magnitude(
    datasets: Sequence[DatasetFit],
    *,
    fitted: Parameters,
    nominal: Parameters | None,
    ax: Axes,
    bands: Sequence[Band | None] = (),
    db: bool = False,
) -> Axes:
    """Measured |H| with 95 % bars for each dataset (all alphas of one output, overlaid).

    With the fitted model per alpha, its shaded 95 % band (``bands``, one per
    dataset, None where the fit gives none), and the nominal model dashed.
    Points the fit left out are marked with a red x.
    """
    for i, ds in enumerate(datasets):
        c = _colour(i)
        p = ds.points
        grid = dense_grid(p.frequency_hz)
        model = np.abs(frequency_response(fitted, grid, alpha=ds.alpha).output(ds.output))
        band = bands[i] if i < len(bands) else None
        y = (lambda v: 20 * np.log10(v)) if db else (lambda v: v)
        ax.plot(grid, y(model), "-", lw=1.3, color=c, label=f"fit, alpha = {ds.alpha:g}")
        if band is not None:
            ax.fill_between(band.frequency_hz, y(band.low), y(band.high), color=c, alpha=0.25, lw=0)
        if nominal is not None:
            ref = np.abs(frequency_response(nominal, grid, alpha=ds.alpha).output(ds.output))
            ax.plot(grid, y(ref), "--", lw=0.9, color=c, alpha=0.6)
        mag = np.abs(p.value)
        half = _Z95 * p.sigma / np.sqrt(2)
        used = p.used
        lower = np.minimum(half, mag * 0.999)
        if db:
            err = [
                (20 * np.log10(mag / (mag - lower)))[used],
                (20 * np.log10((mag + half) / mag))[used],
            ]
        else:
            err = [lower[used], half[used]]
        ax.errorbar(
            p.frequency_hz[used],
            y(mag)[used],
            yerr=err,
            fmt="o",
            ms=3,
            color=c,
            mec="k",
            mew=0.4,
            capsize=1.5,
            label=f"measured (95 %), alpha = {ds.alpha:g}",
        )
        if (~used).any():
            ax.plot(
                p.frequency_hz[~used], y(mag)[~used], "x", color="tab:red", ms=6, label="flagged"
            )
    ds0 = datasets[0]
    ax.set_xscale("log")
    if not db:
        ax.set_yscale("log")
    unit = f"dB re 1 {ds0.unit}" if db else ds0.unit
    ax.set_ylabel(f"|{_symbol(ds0.output)}| [{unit}]")
    ax.set_title(f"{_symbol(ds0.output)}: measured and fitted (nominal dashed)", fontsize=10)
    ax.grid(True, which="both", alpha=0.3)
    _legend(ax)
    return ax


def plot_bode_phase(
    datasets: Sequence[DatasetFit],
    *,
    fitted: Parameters,
    ax: Axes,
    bands: Sequence[Band | None] = (),
) -> Axes:
    """Measured phase with 95 % bars and the fitted model per alpha [deg]."""
    for i, ds in enumerate(datasets):
        c = _colour(i)
        p = ds.points
        f, h = p.frequency_hz, p.value
        grid = dense_grid(f)
        model = frequency_response(fitted, grid, alpha=ds.alpha).output(ds.output)
        unwrapped = np.degrees(np.unwrap(np.angle(model)))
        ax.semilogx(grid, unwrapped, "-", lw=1.3, color=c)
        band = bands[i] if i < len(bands) else None
        if band is not None:
            ax.fill_between(
                grid,
                unwrapped - band.phase_deg,
                unwrapped + band.phase_deg,
                color=c,
                alpha=0.25,
                lw=0,
            )
        ref = frequency_response(fitted, f, alpha=ds.alpha).output(ds.output)
        # measured phase, unwrapped next to the model's so the curves do not jump apart
        phase = np.degrees(np.angle(ref)) + np.degrees(np.angle(h / ref))
        offset = np.degrees(np.unwrap(np.angle(ref))) - np.degrees(np.angle(ref))
        ratio = np.minimum(1.0, _Z95 * p.sigma / np.sqrt(2) / np.abs(h))
        half = np.degrees(np.arcsin(np.where(np.isfinite(ratio), ratio, 1.0)))
        used = p.used
        ax.errorbar(
            f[used],
            (phase + offset)[used],
            yerr=half[used],
            fmt="o",
            ms=3,
            color=c,
            mec="k",
            mew=0.4,
            capsize=1.5,
        )
        if (~used).any():
            ax.semilogx(f[~used], (phase + offset)[~used], "x", color="tab:red", ms=6)
    ax.set_xlabel("frequency [Hz]")
    ax.set_ylabel("phase [deg]")
    ax.grid(True, which="both", alpha=0.3)
    return ax


def plot_sigma(datasets: Sequence[DatasetFit], *, ax: Axes) -> Axes:
    """Relative uncertainty sigma/|H| [%] per point: the error bars, readable when tiny."""
    for i, ds in enumerate(datasets):
        p = ds.points
        rel = 100 * p.sigma / np.abs(p.value)
        ok = np.isfinite(rel) & (rel > 0)
        ax.semilogx(
            p.frequency_hz[ok & p.used],
            rel[ok & p.used],
            "o-",
            ms=3,
            lw=0.8,
            color=_colour(i),
            label=f"alpha = {ds.alpha:g}",
        )
        if (ok & ~p.used).any():
            ax.semilogx(p.frequency_hz[ok & ~p.used], rel[ok & ~p.used], "x", color="tab:red", ms=6)
    ax.set_yscale("log")
    ax.yaxis.set_minor_formatter(NullFormatter())
    ax.set_xlabel("frequency [Hz]")
    ax.set_ylabel("sigma / |H| [%]")
    ax.grid(True, which="both", alpha=0.3)
    _legend(ax)
    return ax


def plot_snr(datasets: Sequence[DatasetFit], *, ax: Axes) -> Axes:
    """SNR per point against frequency, flagged points marked, one line per dataset."""
    for i, ds in enumerate(datasets):
        p = ds.points
        snr = p.snr_db
        known = np.isfinite(snr)
        marker = "o-" if ds.output == "tension" else "s--"
        ax.semilogx(
            p.frequency_hz[known],
            snr[known],
            marker,
            ms=3,
            lw=0.8,
            color=_colour(i),
            label=f"{_symbol(ds.output)}, alpha = {ds.alpha:g}",
        )
        bad = known & ~p.used
        if bad.any():
            ax.semilogx(p.frequency_hz[bad], snr[bad], "x", color="tab:red", ms=7)
    if any((~d.points.used).any() for d in datasets):
        ax.plot([], [], "x", color="tab:red", label="flagged, not fitted")
    ax.set_xlabel("frequency [Hz]")
    ax.set_ylabel("SNR [dB]")
    ax.set_title("Signal-to-noise ratio per point", fontsize=10)
    ax.grid(True, which="both", alpha=0.3)
    _legend(ax)
    return ax


def plot_residuals(ds: DatasetFit, *, ax: Axes) -> Axes:
    """Residuals normalised by sigma: Re and Im parts, each (H - H_model) / (sigma / sqrt 2)."""
    p = ds.points
    r = (p.value - p.model) / (p.sigma / np.sqrt(2))
    used = p.used
    ax.semilogx(p.frequency_hz[used], r.real[used], "o", ms=3.5, label="real part")
    ax.semilogx(p.frequency_hz[used], r.imag[used], "s", ms=3.5, label="imaginary part")
    for y in (-2, 2):
        ax.axhline(y, color="grey", lw=0.8, ls=":")
    ax.axhline(0, color="grey", lw=0.8)
    ax.set_xlabel("frequency [Hz]")
    ax.set_ylabel("residual / sigma")
    ax.set_title(
        f"{_name(ds)}: {_symbol(ds.output)}, alpha = {ds.alpha:g}\nreduced chi2 {ds.redchi:.2f}",
        fontsize=9,
    )
    ax.grid(True, which="both", alpha=0.3)
    _legend(ax)
    return ax


def plot_family(
    params: Parameters,
    *,
    output: str,
    ax: Axes,
    alphas: Sequence[tuple[float, str]],
    frequency_hz: np.ndarray | None = None,
) -> Axes:
    """Plot applied tension or joint position over decoupling gains (the paper's Figs. 6-7).

    ``output="applied"`` plots ``|s F_A/U_F|`` against the ideal stiffness
    response (its static value ``k_0``) in dB, with the +-3 dB band that
    defines the bandwidth;
    ``"position"`` plots ``|s X_EL/U_F|``, joint motion per actuator motion.
    ``alphas`` are (gain, label) pairs.
    """
    f = np.geomspace(1.0, 100.0, 500) if frequency_hz is None else frequency_hz
    for i, (a, label) in enumerate(alphas):
        wide = "recommended" in label or "ideal" in label
        if output == "applied":
            y = deviation_db(params, f, a)
            ax.semilogx(f, y, lw=2.2 if wide else 1.2, color=_colour(i), label=label)
        else:
            h = frequency_response(params, f, alpha=a).position
            ax.loglog(
                f,
                np.abs(2j * np.pi * f * h),
                lw=2.2 if wide else 1.2,
                color=_colour(i),
                label=label,
            )
    ax.set_xlabel("frequency [Hz]")
    if output == "applied":
        for y in (-3, 3):
            ax.axhline(y, color="grey", lw=0.8, ls=":")
        ax.set_ylabel("|s F_A/U_F| / k_0 [dB]")
        ax.set_title("Applied tension against the ideal stiffness (Fig. 6)", fontsize=10)
    else:
        ax.set_ylabel("|s X_EL/U_F| [m/m]")
        ax.set_title("Joint motion per actuator motion (Fig. 7)", fontsize=10)
    ax.grid(True, which="both", alpha=0.3)
    _legend(ax)
    return ax


def plot_trace(
    channels: dict[str, np.ndarray],
    window: tuple[int, int],
    frequency_hz: float,
    *,
    title: str,
    ax: Axes,
) -> Axes:
    """Plot six periods of a step's recorded tension and position, from mid-window.

    Tension on the left axis, position on the right; what the estimate used
    (the planned measurement window) is where the six periods are taken.
    """
    t = channels["time_s"] - channels["time_s"][0]
    lo, hi = window
    fs = 1.0 / float(np.median(np.diff(t))) if len(t) > 1 else 1.0
    n = int(round(6 * fs / frequency_hz))
    mid = (lo + hi) // 2
    a, b = max(lo, mid - n // 2), min(hi, mid + n - n // 2)
    ax.plot(t[a:b], channels["tension_n"][a:b], lw=0.8, color="tab:blue")
    ax.set_ylabel("tension [N]", color="tab:blue", fontsize=7)
    twin = ax.twinx()
    twin.plot(t[a:b], 1e3 * channels["position_m"][a:b], lw=0.8, color="tab:orange")
    twin.set_ylabel("position [mm]", color="tab:orange", fontsize=7)
    ax.set_xlabel("time in step [s]", fontsize=7)
    ax.set_title(title, fontsize=7)
    ax.tick_params(labelsize=6)
    twin.tick_params(labelsize=6)
    return ax


def _symbol(output: str) -> str:
    return {"tension": "F_M/U_F", "applied": "F_A/U_F", "position": "X_EL/U_F"}[output]
