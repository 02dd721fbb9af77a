"""The verdict box: what was run, what the fit concluded, and which gain to dial in."""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from typing import Any

from ..fit import FitResult
from ..fit.schedule import physical_gain_line

__all__ = ["control_gains", "run_alphas", "verdict_lines", "what_was_run"]

_RIGS = {"sim": "simulated rig", "lsl": "live rig over LSL"}


def _fmt(x: float | None, digits: int = 4) -> str:
    """Return a gain to ``digits`` significant figures, trailing zeros kept (0.7000)."""
    if x is None or not math.isfinite(x):
        return "n/a"
    return f"{x:#.{digits}g}".rstrip(".")


def _when(utc: Any) -> str:
    """Return ``2026-12-13 05:39 UTC`` from an ISO time, or the text as it is."""
    text = str(utc or "")
    if len(text) >= 16 and text[10] == "T":
        return f"{text[:10]} {text[11:16]} UTC"
    return text or "date unknown"


def _source(item: Mapping[str, Any]) -> str:
    """Describe one input: the rig it came from, its specimen and seed."""
    if item.get("kind") != "archive":
        return f"FRF file {item.get('path')}"
    if item.get("imported"):
        rig = "imported recording"
    else:
        rig = _RIGS.get(str(item.get("rig_kind")), f"rig {item.get('rig_kind', 'unknown')}")
    extra = []
    if item.get("specimen_name"):
        extra.append(f"specimen {item['specimen_name']}")
    if item.get("seed") is not None and not item.get("imported"):
        extra.append(f"seed {item['seed']}")
    return rig + (f" ({', '.join(extra)})" if extra else "")


def what_was_run(fit: FitResult) -> str:
    """One line: the rigs, protocols, alphas and sweep dates, and the software."""
    prov = fit.provenance
    inputs = list(prov.get("inputs", []))
    by_source: dict[str, list[str]] = {}
    for item in inputs:
        alpha = item.get("alpha")
        name = item.get("protocol_name") or item.get("path")
        a = f"alpha = {alpha:g}" if isinstance(alpha, (int, float)) else "alpha unknown"
        when = f", {_when(item.get('created_utc'))}" if item.get("kind") == "archive" else ""
        by_source.setdefault(_source(item), []).append(f"{name} ({a}{when})")
    if not by_source:  # no provenance: say what the datasets are
        alphas = ", ".join(f"{a:g}" for a in run_alphas(fit))
        by_source["inputs not recorded"] = [f"datasets at alpha = {alphas}"]
    parts = [f"{src}: {' and '.join(items)}" for src, items in by_source.items()]
    software = prov.get("software_version")
    tail = f"; fitted with sysid_jms {software}" if software else ""
    if prov.get("created_utc"):
        tail += f" on {_when(prov['created_utc'])}"
    return "What was run: " + "; ".join(parts) + tail + "."


def run_alphas(fit: FitResult) -> list[float]:
    """Return the decoupling gains of the datasets, in increasing order."""
    return sorted({d.alpha for d in fit.datasets})


def control_gains(fit: FitResult) -> list[tuple[str, float]]:
    """Return the gains the report compares: dedicated, each other alpha run, the recommended."""
    cases = [("dedicated", 0.0)] + [("as run", a) for a in run_alphas(fit) if a != 0]
    gain = fit.recommended_gain
    if gain is not None and gain.value is not None:
        cases.append(("recommended", gain.value))
    return cases


def _ran(alphas: Sequence[float], ideal: float) -> str:
    parts = []
    for a in alphas:
        if a == 0:
            parts.append("alpha = 0 (dedicated control)")
        elif ideal > 0:
            parts.append(f"alpha = {a:g}, {a / ideal:.2g}x the ideal")
        else:
            parts.append(f"alpha = {a:g}")
    return "You ran " + " and ".join(parts) + "."


def _tested(fit: FitResult) -> bool:
    """Whether the goodness-of-fit tests ran (a schema-1 FIT.json has none)."""
    return fit.statistics.p_value is not None


def verdict_lines(fit: FitResult) -> list[str]:
    """Return the lines of the verdict box (the first is the status)."""
    undetermined = fit.undetermined
    status = fit.verdict.status
    head = {
        "ok": "Verdict: ok. The model fits the data and they determine every free parameter.",
        "warnings": "Verdict: warnings. The model does not fully explain the data (see below).",
        "undetermined": "Verdict: undetermined. These data leave part of the model open.",
    }[status]
    if status == "ok" and not _tested(fit):
        head = (
            "Verdict: ok as far as it was checked. The data determine every free parameter, "
            "but this FIT.json records no goodness-of-fit tests (an older version): whether "
            "the model fits was not tested, and its intervals may not carry the fixed "
            "parameters' tolerances."
        )
    lines = [head, what_was_run(fit)]
    if undetermined:
        lines.append(f"Not determined: {', '.join(undetermined)} (see the notes).")
    gain = fit.derived.ideal_alpha
    recommended = fit.recommended_gain
    if gain is not None and recommended is not None and recommended.value is not None:
        exact = recommended.value
        interval = recommended.interval95()
        assert interval is not None  # recommended_gain says so
        qualifier = (
            " This interval holds only if the model is right, which the warnings put in doubt."
            if status == "warnings"
            else ""
        )
        physical = physical_gain_line(fit)
        what = "set alpha" if physical is None else "the paper's tendon-side alpha"
        lines.append(
            f"Recommended decoupling gain: {what} = {_fmt(exact)} (95 % interval "
            f"{_fmt(interval[0])} to {_fmt(interval[1])}). {_ran(run_alphas(fit), exact)}"
            + qualifier
        )
        lines.append(_dial(exact, interval, gain.approx.value))
        if physical is not None:
            lines.append(f"On the rig: {physical}.")
    elif gain is not None:
        advice = (gain.exact.advice or "not determined from these data").rstrip(".")
        lines.append(f"Recommended decoupling gain: {advice}.")
    if fit.warnings:
        n = len(fit.warnings)
        lines.append(f"{n} warning{'s' if n > 1 else ''} about the model, listed below the box.")
    return lines


def _dial(exact: float, interval: tuple[float, float], approx: float | None) -> str:
    """Which value to dial in, exact or eq. 23's approximation, and why."""
    why = (
        "Dial in the exact value: it makes the DC coupling of tension control to joint "
        "position vanish (the numerator of eq. 11)"
    )
    if approx is None or not math.isfinite(approx):
        return why + "."
    diff = 100 * (approx - exact) / exact
    half = (interval[1] - interval[0]) / 2
    if abs(approx - exact) <= half:
        return (
            f"{why}; eq. 23's k_ant/k_ag = {_fmt(approx)} differs by {diff:+.2g} %, inside "
            "the interval, so either will do."
        )
    return (
        f"{why}; eq. 23's k_ant/k_ag = {_fmt(approx)} ignores the load cell's compliance "
        f"and differs by {diff:+.2g} %, more than the interval allows."
    )
