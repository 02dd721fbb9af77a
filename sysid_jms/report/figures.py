"""Report figures. Each function draws on the ``ax`` it is given and returns it.

They take a fit's dataset records (:class:`~sysid_jms.fit.records.DatasetFit`)
and model parameters; nothing here computes a fit or reads a file.
"""

from __future__ import annotations

import numpy as np
from matplotlib.axes import Axes

from ..fit.records import DatasetFit
from ..model import Parameters, frequency_response, ideal_alpha

__all__ = [
    "dense_grid",
    "plot_bode_magnitude",
    "plot_bode_phase",
    "plot_family",
    "plot_residuals",
]

_Z95 = 1.959963984540054


def dense_grid(frequency_hz: np.ndarray, n: int = 400) -> np.ndarray:
    """Return a log grid a little wider than the measured frequencies [Hz]."""
    f = np.asarray(frequency_hz, dtype=float)
    return np.geomspace(f.min() / 1.2, f.max() * 1.2, n)


def _points(ds: DatasetFit) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    p = ds.points
    return p.frequency_hz, p.value, p.sigma, p.used


def _name(ds: DatasetFit) -> str:
    """Return the dataset's name as matplotlib shows it (a ``$`` would start mathtext)."""
    return ds.dataset.replace("$", r"\$")


def plot_bode_magnitude(
    ds: DatasetFit, *, fitted: Parameters, nominal: Parameters, ax: Axes
) -> Axes:
    """Plot measured |H| with 95 % bars, the fitted and the nominal model (Figs. 4-5)."""
    f, h, sigma, used = _points(ds)
    grid = dense_grid(f)
    for params, label, style in ((nominal, "nominal model", "--"), (fitted, "fitted model", "-")):
        model = frequency_response(params, grid, alpha=ds.alpha).output(ds.output)
        ax.loglog(grid, np.abs(model), style, lw=1.4, label=label)
    half = _Z95 * sigma / np.sqrt(2)
    mag = np.abs(h)
    lower = np.minimum(half, mag * 0.999)
    ax.errorbar(
        f[used],
        mag[used],
        yerr=[lower[used], half[used]],
        fmt="o",
        ms=3.5,
        color="k",
        capsize=2,
        label="measured (95 %)",
    )
    if (~used).any():
        ax.loglog(f[~used], mag[~used], "x", color="tab:red", ms=6, label="flagged, not fitted")
    ax.set_ylabel(f"|{_symbol(ds.output)}| [{ds.unit}]")
    ax.set_title(f"{_name(ds)}: {_symbol(ds.output)}, alpha = {ds.alpha:g}")
    ax.grid(True, which="both", alpha=0.3)
    ax.legend(fontsize=8)
    return ax


def plot_bode_phase(ds: DatasetFit, *, fitted: Parameters, nominal: Parameters, ax: Axes) -> Axes:
    """Measured phase with 95 % bars, the fitted and the nominal model [deg]."""
    f, h, sigma, used = _points(ds)
    grid = dense_grid(f)
    for params, style in ((nominal, "--"), (fitted, "-")):
        model = frequency_response(params, grid, alpha=ds.alpha).output(ds.output)
        ax.semilogx(grid, np.degrees(np.unwrap(np.angle(model))), style, lw=1.4)
    ref = frequency_response(fitted, f, alpha=ds.alpha).output(ds.output)
    # measured phase, unwrapped next to the model's so the curves do not jump apart
    phase = np.degrees(np.angle(ref)) + np.degrees(np.angle(h / ref))
    offset = np.degrees(np.unwrap(np.angle(ref))) - np.degrees(np.angle(ref))
    half = np.degrees(np.arcsin(np.minimum(1.0, _Z95 * sigma / np.sqrt(2) / np.abs(h))))
    ax.errorbar(
        f[used], (phase + offset)[used], yerr=half[used], fmt="o", ms=3.5, color="k", capsize=2
    )
    if (~used).any():
        ax.semilogx(f[~used], (phase + offset)[~used], "x", color="tab:red", ms=6)
    ax.set_xlabel("frequency [Hz]")
    ax.set_ylabel("phase [deg]")
    ax.grid(True, which="both", alpha=0.3)
    return ax


def plot_residuals(ds: DatasetFit, *, ax: Axes) -> Axes:
    """Residuals normalised by sigma: Re and Im parts, each (H - H_model) / (sigma / sqrt 2)."""
    f, h, sigma, used = _points(ds)
    r = (h - ds.points.model) / (sigma / np.sqrt(2))
    ax.semilogx(f[used], r.real[used], "o", ms=3.5, label="real part")
    ax.semilogx(f[used], r.imag[used], "s", ms=3.5, label="imaginary part")
    for y in (-2, 2):
        ax.axhline(y, color="grey", lw=0.8, ls=":")
    ax.axhline(0, color="grey", lw=0.8)
    ax.set_xlabel("frequency [Hz]")
    ax.set_ylabel("residual / sigma")
    ax.set_title(
        f"{_name(ds)}\n{_symbol(ds.output)} residuals, reduced chi2 {ds.redchi:.2f}",
        fontsize=9,
    )
    ax.grid(True, which="both", alpha=0.3)
    ax.legend(fontsize=8)
    return ax


def plot_family(
    params: Parameters,
    *,
    output: str,
    ax: Axes,
    frequency_hz: np.ndarray | None = None,
    alphas: list[float] | None = None,
) -> Axes:
    """|F_A/U_F| or |X_EL/U_F| over decoupling gains, for the given parameters (Figs. 6-7)."""
    f = np.geomspace(1.0, 100.0, 500) if frequency_hz is None else frequency_hz
    ideal = ideal_alpha(params)["exact"]
    if alphas is None:
        alphas = [0.0, 0.5 * ideal, ideal, 1.0, 1.5, 2.0]
    for a in alphas:
        h = frequency_response(params, f, alpha=a).output(output)  # type: ignore[arg-type]
        label = f"alpha = {a:.3g}" + (" (ideal)" if a == ideal else "")
        ax.loglog(f, np.abs(h), lw=2.2 if a == ideal else 1.2, label=label)
    ax.set_xlabel("frequency [Hz]")
    unit = "s" if output == "position" else "N s/m"
    ax.set_ylabel(f"|{_symbol(output)}| [{unit}]")
    ax.set_title(f"{_symbol(output)} over decoupling gains", fontsize=10)
    ax.grid(True, which="both", alpha=0.3)
    ax.legend(fontsize=8)
    return ax


def _symbol(output: str) -> str:
    return {"tension": "F_M/U_F", "applied": "F_A/U_F", "position": "X_EL/U_F"}[output]
