"""The report's tables, as rows of strings: parameters, control, dynamics, quality, comparison."""

from __future__ import annotations

import math
from collections.abc import Callable, Sequence
from typing import Any

from ..exceptions import FitError
from ..fit import FitResult, measured_dynamics
from ..fit.records import MeasuredRoot, Root
from ..fit.schedule import point_from_fit
from ..model import PARAMETER_SPECS, analyse
from ..model.bandwidth import ControlMetrics, control_metrics
from .bands import DRAWS, metric_intervals
from .verdict import control_gains, run_alphas

__all__ = [
    "BANDWIDTH_HEADER",
    "DYNAMICS_HEADER",
    "PARAMETER_HEADER",
    "QUALITY_HEADER",
    "bandwidth_rows",
    "comparison_rows",
    "dynamics_rows",
    "parameter_rows",
    "provenance_rows",
    "quality_rows",
]

_Z95 = 1.959963984540054

PARAMETER_HEADER = [
    "parameter",
    "unit",
    "nominal",
    "fitted",
    "stderr",
    "95 % interval",
    "change from nominal [%]",
    "determined",
]
BANDWIDTH_HEADER = [
    "control",
    "alpha",
    "static stiffness k_0 [N/m]",
    "bandwidth, ±3 dB [Hz]",
    "largest deviation, 1-40 Hz [dB]",
    "joint motion per actuator motion at 1 Hz [m/m]",
]
DYNAMICS_HEADER = [
    "alpha",
    "dynamics",
    "measured f [Hz] (± 95 %)",
    "measured damping ratio",
    "fitted exact f [Hz] (± 95 %)",
    "fitted exact damping ratio",
    "paper's approximation [Hz]",
    "nominal approximation [Hz]",
    "fitted − measured [% of measured]",
]
QUALITY_HEADER = [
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
]


def _fmt(x: Any, digits: int = 5) -> str:
    if x is None or (isinstance(x, float) and not math.isfinite(x)):
        return "n/a" if x is None or math.isnan(x) else "inf"
    return f"{x:.{digits}g}"


def _pm(value: float | None, stderr: float | None, digits: int = 5) -> str:
    if value is None:
        return "n/a"
    if stderr is None or not math.isfinite(stderr):
        return _fmt(value, digits)
    return f"{_fmt(value, digits)} ± {_fmt(_Z95 * stderr, 2)}"


def parameter_rows(fit: FitResult) -> list[list[str]]:
    """Rows of the parameter table: nominal, fitted, stderr, 95 % interval, change %."""
    rows = []
    for name, p in fit.parameters.items():
        change = 100 * (p.value - p.nominal) / p.nominal if p.nominal else math.nan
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
                _fmt(p.nominal),
                _fmt(p.value, 6),
                stderr,
                interval,
                "" if not p.nominal else f"{change:+.2f}",
                state,
            ]
        )
    return rows


def _digits(x: float, digits: int) -> str:
    """``x`` to ``digits`` significant digits, trailing zeros kept (8.800, not 8.8)."""
    return _fmt(x, digits) if not math.isfinite(x) else f"{x:#.{digits}g}".rstrip(".")


def _bandwidth(value: float, max_hz: float, digits: int = 3) -> str:
    if math.isinf(value):
        return f"> {max_hz:g}"
    if value == 0:
        return "< 1"
    return _digits(value, digits)


def _within(
    value: float, bounds: tuple[float, float] | None, fmt: Callable[[float, int], str]
) -> str:
    """``value`` and its 95 % interval ``[low, high]``, to as many digits as tell them apart.

    Three significant digits, up to six where the bounds would read the same;
    just the value when there is no interval.
    """
    if bounds is None:
        return fmt(value, 3)
    digits = next((d for d in range(3, 7) if fmt(bounds[0], d) != fmt(bounds[1], d)), 6)
    text, low, high = fmt(value, digits), fmt(bounds[0], digits), fmt(bounds[1], digits)
    return text if text == low == high else f"{text} [{low}, {high}]"


def bandwidth_rows(fit: FitResult) -> tuple[list[list[str]], str]:
    """Tension-control bandwidth, largest deviation and coupling per gain, at the fitted values.

    Rows: dedicated control, every other alpha that was run, and the
    recommended gain when the data determine it; each metric with its 95 %
    interval in brackets (:func:`.bands.metric_intervals`) where the fit
    bounds every parameter. Returns the rows and a note that says how the
    intervals were found, or why there are none.
    """
    p = fit.values
    gains = control_gains(fit)
    intervals = metric_intervals(fit, [a for _, a in gains])
    rows = []
    for i, (label, a) in enumerate(gains):
        m = control_metrics(p, a)
        iv = intervals[i] if intervals is not None else None

        def bandwidth(x: float, digits: int, m: ControlMetrics = m) -> str:
            return _bandwidth(x, m.max_hz, digits)

        rows.append(
            [
                label,
                _fmt(a, 4),
                _fmt(m.static_stiffness, 4),
                _within(m.bandwidth_hz, iv and iv.bandwidth_hz, bandwidth),
                _within(m.max_deviation_db, iv and iv.max_deviation_db, _digits),
                _within(m.coupling_1hz, iv and iv.coupling_1hz, _digits),
            ]
        )
    if intervals is None:
        note = (
            "No intervals: the fit does not bound every parameter (a parameter at its bound, "
            "a tolerance without its recorded effect, or draws that are not physical), so "
            "these are the values at the fit, not claims about the rig."
        )
    else:
        note = (
            f"In brackets: 95 % intervals, the 2.5-97.5 % quantiles over {DRAWS} draws of the "
            "parameters from the fit's covariance (fixed parameters with their tolerance)."
        )
    return rows, note + " A bandwidth of < 1 Hz is outside ±3 dB already at 1 Hz."


def _measured(root: MeasuredRoot | None) -> tuple[str, str]:
    if root is None:
        return "n/a", "n/a"
    return (
        _pm(root.frequency_hz, root.frequency_se),
        _pm(root.damping_ratio, root.damping_se, 3),
    )


def _exact(root: Root | None, fallback_hz: float) -> tuple[str, str, float]:
    if root is None:  # a FIT.json written before exact roots were recorded
        return _fmt(fallback_hz), "n/a", fallback_hz
    f, z = root.frequency_hz, root.damping_ratio
    return _pm(f.value, f.stderr), _pm(z.value, z.stderr, 3), f.value or fallback_hz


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
        roots = {} if derived is None else derived.exact_roots
        for name, of, label in (
            ("lfp", "poles", "low-frequency pole (eq. 14)"),
            ("lfz", "tension", "low-frequency zero (eq. 15)"),
            ("mrz", "tension", "mid-range zero (eq. 21)"),
        ):
            e = exact.get((name, of))
            if e is None:
                continue
            f_text, z_text, f_exact = _exact(roots.get(name), e["exact_hz"])
            meas = measured[name]
            rows.append(
                [
                    f"{alpha:g}",
                    label,
                    *_measured(meas),
                    f_text,
                    z_text,
                    _fmt(e["approx_hz"]),
                    _fmt(nominal_approx[name]),
                    "n/a"
                    if meas is None
                    else f"{100 * (f_exact - meas.frequency_hz) / meas.frequency_hz:+.2f}",
                ]
            )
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


def _number(x: float) -> float | None:
    """Return a number as the tables show it: None (n/a) where it is unknown (NaN)."""
    return None if math.isnan(x) else float(x)


def _actuator_gain(named: tuple[str, FitResult]) -> str:
    try:
        p = point_from_fit(named[1])
    except FitError:
        return "not determined"
    return _pm(p.alpha, p.stderr, 4)


def comparison_rows(fits: Sequence[tuple[str, FitResult]]) -> list[list[str]]:
    """Rows comparing several fits side by side: verdict, gain, goodness of fit, parameters."""
    rows = [["verdict", *(f.verdict.status for _, f in fits)]]
    gains = []
    for _, f in fits:
        g = f.ideal_gain
        gains.append(
            _pm(g.value, g.stderr, 4) if g is not None and g.interval95() else "not determined"
        )
    across = any(f.operating_point is not None for _, f in fits)
    label = "ideal decoupling gain, the paper's tendon-side (± 95 %)" if across else None
    rows.append([label or "ideal decoupling gain (± 95 %)", *gains])
    if across:  # a controller needs the actuators' gain: rho times the paper's
        rows.append(["ideal gain in actuator units (± 95 %)", *map(_actuator_gain, fits)])
    rows.append(["reduced chi-square", *(_fmt(f.statistics.redchi, 4) for _, f in fits)])
    rows.append(["p-value", *(_fmt(f.statistics.p_value, 2) for _, f in fits)])
    rows.append(["alphas run", *(", ".join(f"{a:g}" for a in run_alphas(f)) for _, f in fits)])
    names = [n for n in PARAMETER_SPECS if any(n in f.parameters for _, f in fits)]
    for name in names:
        cells = []
        for _, f in fits:
            p = f.parameters.get(name)
            if p is None:
                cells.append("")
            elif not p.vary:
                cells.append(f"{_fmt(p.value)} (fixed)")
            elif not p.determined:
                cells.append(f"{_fmt(p.value)} (not determined)")
            else:
                cells.append(_pm(p.value, p.stderr))
        rows.append([f"{name} [{PARAMETER_SPECS[name].unit}]", *cells])
    return rows


def provenance_rows(fit: FitResult) -> list[list[str]]:
    """Rows of the provenance table: software, time, settings in words, and each input."""
    prov = fit.provenance
    rows = [
        ["software", f"sysid_jms {prov.get('software_version', 'n/a')}"],
        ["fitted (UTC)", str(prov.get("created_utc", "n/a"))],
    ]
    settings = prov.get("settings") or {}
    for key, value in settings.items():
        if isinstance(value, (list, tuple)):
            text = ", ".join(map(str, value)) or "none"
        elif isinstance(value, dict):
            text = ", ".join(f"{k} = {v}" for k, v in value.items()) or "none"
        else:
            text = str(value)
        rows.append([f"setting: {key.replace('_', ' ')}", text])
    for item in prov.get("inputs", []):
        facts = [f"sha256 {item.get('sha256')}"]
        for key, label in (
            ("protocol_name", "protocol"),
            ("rig_kind", "rig"),
            ("specimen_name", "specimen"),
            ("seed", "seed"),
            ("alpha", "alpha"),
            ("created_utc", "swept (UTC)"),
        ):
            if item.get(key) is not None:
                facts.append(f"{label} {item[key]}")
        rows.append([str(item.get("path")), ", ".join(facts)])
    return rows
