"""The report's measurement plan of a designed run: which steps, why, and the target over time.

For a fit whose input archive holds a designed experiment's log
(:mod:`sysid_jms.archive.design`), the report shows the steps in the order
they were played (frequency, dwell, alpha, phase, why chosen, the target's
interval after the refit), a figure of the target's 95 % interval against
rig time, and the rig time used against that of the protocol's own fixed
sweep. A fit of fixed sweeps gets no plan.
"""

from __future__ import annotations

import json
import math
from pathlib import Path
from typing import Any

from matplotlib.figure import Figure

from ..archive import read_design, read_protocol_text
from ..exceptions import SysidError
from ..excitation import build_sequence, parse_protocol
from ..fit import FitResult
from .document import Block
from .measurement import _locate

__all__ = ["PLAN_HEADER", "plan_blocks", "plan_rows"]

PLAN_HEADER = [
    "step",
    "phase",
    "frequency [Hz]",
    "alpha",
    "dwell [s]",
    "step [s]",
    "rig time so far [s]",
    "target after [95 %]",
    "why chosen",
]


def _number(value: Any) -> float | None:
    if isinstance(value, (int, float)) and not isinstance(value, bool) and math.isfinite(value):
        return float(value)
    return None


def _shown(value: float | None, spec: str) -> str:
    return "" if value is None else format(value, spec)


def _interval(entry: dict[str, Any]) -> str:
    value, lo, hi = (_number(entry.get(k)) for k in ("value", "low", "high"))
    width = _number(entry.get("width"))
    if lo is not None and hi is not None:
        middle = f"{value:.6g} " if value is not None else ""
        return f"{middle}[{lo:.6g}, {hi:.6g}]"
    if width is not None:
        return f"width {width:.3g}"
    return "not determined"


def plan_rows(record) -> list[list[str]]:
    """Rows of the plan table: one per step, in the order played."""
    rows = []
    fs = record.info.sample_rate_hz
    for step in record.info.steps:
        entry = record.log.get(step.index, {})
        alpha = record.info.alpha if step.alpha is None else step.alpha
        why = str(entry.get("why", ""))
        expected = _number(entry.get("expected_width"))
        if expected is not None:
            why += f"; expected width {expected:.3g}"
        rows.append(
            [
                str(step.index),
                str(entry.get("phase", "")),
                f"{step.frequency_hz:.4g}",
                f"{alpha:g}",
                f"{step.n_measure / fs:.3g}",
                f"{step.n_samples / fs:.1f}",
                _shown(_number(entry.get("elapsed_s")), ".1f"),
                _interval(entry),
                why,
            ]
        )
    return rows


def _fixed_time_s(path: Path) -> tuple[float, str] | None:
    """Return the rig time [s] of the protocol's own fixed sweep and what it is (or None)."""
    try:
        protocol = parse_protocol(read_protocol_text(path), source=str(path))
        seconds = build_sequence(protocol).total_duration_s
    except (SysidError, ValueError):
        return None
    n = protocol.frequencies.count
    return seconds, f"its protocol's fixed sweep ({n} frequencies at alpha {protocol.alpha:g})"


def _figure(record, goal: float | None, fixed: float | None, target: str) -> Figure:
    fig = Figure(figsize=(10, 3.4), layout="constrained")
    ax_ci, ax_w = fig.subplots(1, 2)
    t, lo, hi, mid, w_t, w = [], [], [], [], [], []
    coarse = [
        s.index for s in record.info.steps if record.log.get(s.index, {}).get("phase") == "coarse"
    ]
    for step in record.info.steps:
        entry = record.log.get(step.index, {})
        at = _number(entry.get("elapsed_s"))
        if step.index in coarse[:-1]:  # the coarse sweep is fitted once, after its last step
            continue
        low, high, value = (_number(entry.get(k)) for k in ("low", "high", "value"))
        width = _number(entry.get("width"))
        if at is None:
            continue
        if low is not None and high is not None:
            t.append(at)
            lo.append(low)
            hi.append(high)
            mid.append(value if value is not None else 0.5 * (low + high))
        if width is not None and width > 0:
            w_t.append(at)
            w.append(width)
    if t:
        below = [m - a for m, a in zip(mid, lo, strict=True)]
        above = [b - m for m, b in zip(mid, hi, strict=True)]
        ax_ci.errorbar(
            t,
            mid,
            yerr=[below, above],
            fmt="o-",
            ms=3,
            lw=0.8,
            capsize=3,
            color="tab:blue",
            label="estimate and its 95 % interval",
        )
    ax_ci.set_title(f"{target}: its 95 % interval after each refit", fontsize=10)
    ax_ci.set_ylabel(target)
    if w:
        ax_w.semilogy(w_t, w, "o-", ms=3, lw=0.8, color="tab:blue", label="interval width")
    if goal is not None:
        ax_w.axhline(goal, color="tab:green", ls="--", lw=0.8, label="width asked")
    ax_w.set_title("Width of the 95 % interval", fontsize=10)
    ax_w.set_ylabel("width")
    for ax in (ax_ci, ax_w):
        if fixed is not None:
            ax.axvline(fixed, color="0.4", ls=":", lw=1.0, label="fixed sweep's time")
        ax.set_xlabel("rig time [s]")
        ax.grid(True, which="both", alpha=0.3)
        if ax.get_legend_handles_labels()[0]:
            ax.legend(fontsize=8, loc="best")
    return fig


def plan_blocks(fit: FitResult, folder: Path | None) -> list[Block]:
    """Return the plan of every designed-run archive among the fit's inputs (none if fixed)."""
    out: list[Block] = []
    for item in fit.provenance.get("inputs", []):
        if item.get("kind") != "archive":
            continue
        try:
            found, _ = _locate(item, folder)
            record = None if found is None else read_design(found)
        except (SysidError, OSError):
            continue
        if found is None or record is None or not record.is_design or not record.info.steps:
            continue
        out += _blocks(record, found)
    return out


def _blocks(record, path: Path) -> list[Block]:
    s = record.settings
    target = str(s.get("target", "?"))
    goal = _number(s.get("width"))
    budget = _number(s.get("budget_s"))
    fs = record.info.sample_rate_hz
    used = sum(step.n_samples for step in record.info.steps) / fs
    fixed = _fixed_time_s(path)
    asked = []
    if goal is not None:
        asked.append(f"a 95 % interval at most {goal:.3g} wide")
    if budget is not None:
        asked.append(f"at most {budget:.1f} s of rig time")
    try:
        alphas = sorted(set(json.loads(str(s.get("candidates", "{}"))).get("alpha", [])))
    except (ValueError, AttributeError):
        alphas = []
    text = (
        f"Designed run of {path.name}: target {target}, asking for {' and '.join(asked)}; "
        f"alphas allowed: {', '.join(f'{a:g}' for a in alphas) or '?'}. "
        f"It played {len(record.info.steps)} steps in {used:.1f} s of rig time"
    )
    if fixed is not None:
        text += f", against {fixed[0]:.1f} s for {fixed[1]}: {100 * used / fixed[0]:.0f} % of it"
    stop = s.get("stop_reason")
    text += (
        f". It stopped ({stop}): {s.get('stop_message', '')}." if stop else ". It did not finish."
    )
    return [
        Block("heading", "Measurement plan as it unfolded"),
        Block("text", text),
        Block(
            "table",
            "The steps in the order played (the target after each refit)",
            PLAN_HEADER,
            plan_rows(record),
        ),
        Block(
            "figure",
            "The target's 95 % interval (left) and its width (right) against rig time; each "
            "point is the refit after a step (the coarse sweep is fitted once, after its "
            "last step). "
            "The dotted line is the protocol's fixed sweep's rig time.",
            figure=_figure(record, goal, None if fixed is None else fixed[0], target),
        ),
    ]
