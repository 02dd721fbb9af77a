"""The report's page across the range of motion: parameters, alpha*(theta) and coupling by angle.

It takes one fit per measured angle, each with its schedule point (the
angle and the moment-arm ratio measured there), and the schedule built from
them (:mod:`sysid_jms.fit.schedule`). It shows the parameters against the
angle, the physical ideal gain with the interpolant's band, and the
coupling to joint position at 1 Hz (the paper's Fig. 7 metric) at each angle
for three ways of running tension control: dedicated (alpha = 0), one fixed
gain tuned at mid-range, and the schedule. Optionally, the time-domain check
of the schedule on a physiological motion (:class:`MotionCheckRow`).
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np

from ..fit import FitResult
from ..fit.schedule import Schedule, SchedulePoint
from ..fit.solve import Z95
from ..model.bandwidth import control_metrics
from .bands import metric_intervals
from .document import Block, _figure
from .figures import _legend

__all__ = ["MotionCheckRow", "angle_blocks", "check_rows", "mid_range_alpha"]

#: Parameters drawn against the angle (tendon-side, as fitted).
ANGLE_PARAMETERS = ("k_ag", "k_ant", "k_theta", "m_el", "c_el", "tau")
_UNITS = {
    "k_ag": "N/m",
    "k_ant": "N/m",
    "k_theta": "N/m",
    "m_el": "kg",
    "c_el": "N s/m",
    "tau": "s",
}


@dataclass(frozen=True)
class MotionCheckRow:
    """One case of the time-domain check: the position disturbance a test signal caused.

    Attributes
    ----------
    case : str
        E.g. ``"best fixed alpha = 0.52"`` or ``"schedule"``.
    rms_deg, peak_deg : float
        RMS and peak joint-angle disturbance over the motion [deg].
    """

    case: str
    rms_deg: float
    peak_deg: float


def check_rows(geometry: Any, schedule: Schedule) -> list[MotionCheckRow]:
    """Run the time-domain check of a schedule on a simulated elbow (docs/elbow.md).

    A minimum-jerk flexion across the schedule's range and back, with the
    tension-control test signal on top, on the elbow's nonlinear model: the
    joint disturbance with dedicated control, with the best fixed gain for
    that motion (found on the true elbow, so the fairest fixed gain there is)
    and with the measured schedule (held at its end values beyond the
    measured range, as a controller would).

    Parameters
    ----------
    geometry : ElbowGeometry
        The simulated elbow's true geometry.
    schedule : Schedule

    Returns
    -------
    list of MotionCheckRow
        Dedicated, best fixed gain, schedule.
    """
    from ..model.elbow_check import Motion, best_fixed_alpha, motion_disturbances

    lo, hi = schedule.angle_range_deg
    motion = Motion(start_deg=lo, stop_deg=hi)

    def scheduled(theta_rad: Any) -> Any:
        a = np.clip(np.degrees(np.asarray(theta_rad, dtype=float)), lo, hi)
        return schedule.evaluate(a.ravel())[0].reshape(a.shape)

    best, _ = best_fixed_alpha(geometry, motion)
    dedicated, fixed, ours = motion_disturbances(geometry, [0.0, best, scheduled], motion)
    return [
        MotionCheckRow("dedicated control (alpha = 0)", dedicated.rms_deg, dedicated.peak_deg),
        MotionCheckRow(f"best fixed alpha = {best:.4g}", fixed.rms_deg, fixed.peak_deg),
        MotionCheckRow("the measured schedule", ours.rms_deg, ours.peak_deg),
    ]


def mid_range_alpha(schedule: Schedule) -> tuple[float, float]:
    """Return the measured angle nearest the middle of the range, and its physical ideal gain."""
    lo, hi = schedule.angle_range_deg
    point = min(schedule.points, key=lambda p: abs(p.angle_deg - (lo + hi) / 2))
    return point.angle_deg, point.alpha


def _fmt(v: float, e: float | None = None) -> str:
    return f"{v:.4g}" if e is None else f"{v:.4g} ± {Z95 * e:.2g}"


def _parameter_figure(entries: Sequence[tuple[SchedulePoint, FitResult]]) -> Block:
    fig, axes = _figure(4.6, rows=2, cols=3, sharex=True)
    angles = [p.angle_deg for p, _ in entries]
    for ax, name in zip(axes.flat, ANGLE_PARAMETERS, strict=True):
        values, bars, fixed = [], [], []
        for _, fit in entries:
            est = fit.parameters[name]
            values.append(est.value)
            bars.append(Z95 * est.stderr if est.stderr is not None else 0.0)
            fixed.append(not est.vary)
        ax.errorbar(angles, values, yerr=bars, fmt="o-", ms=4, lw=1, capsize=2)
        label = f"{name} [{_UNITS[name]}]" + (" (fixed)" if all(fixed) else "")
        ax.set_title(label, fontsize=8.5)
        ax.tick_params(labelsize=7.5)
        ax.grid(alpha=0.3)
    for ax in axes[-1]:
        ax.set_xlabel("elbow angle [deg]", fontsize=8)
    return Block(
        "figure",
        "Fitted parameters against the elbow angle, as seen along the antagonist tendon "
        "(bars: 95 %). k_ag grows with the square of the moment-arm ratio, m_el falls with the "
        "square of the antagonist's moment arm (docs/elbow.md).",
        figure=fig,
    )


def _schedule_figure(schedule: Schedule, fixed: tuple[float, float]) -> Block:
    fig, axes = _figure(3.0)
    ax = axes[0, 0]
    lo, hi = schedule.angle_range_deg
    grid = np.linspace(lo, hi, 200)
    alpha, band_lo, band_hi = schedule.evaluate(grid)
    ax.fill_between(grid, band_lo, band_hi, color="tab:blue", alpha=0.2, lw=0, label="95 % band")
    ax.plot(grid, alpha, "-", color="tab:blue", lw=1.3, label="schedule")
    a = [p.angle_deg for p in schedule.points]
    v = [p.alpha for p in schedule.points]
    e = [Z95 * p.stderr for p in schedule.points]
    ax.errorbar(a, v, yerr=e, fmt="o", color="k", ms=4, capsize=2, label="measured (95 %)")
    ax.axhline(
        fixed[1], color="tab:orange", ls="--", lw=1, label=f"fixed, tuned at {fixed[0]:g} deg"
    )
    ax.set_xlabel("elbow angle [deg]")
    ax.set_ylabel("ideal alpha (actuator units)")
    ax.grid(alpha=0.3)
    _legend(ax)
    return Block(
        "figure",
        "The ideal decoupling gain alpha*(theta): agonist over antagonist actuator motion, "
        "measured at each angle (the fit's gain times the measured moment-arm ratio), and the "
        "schedule's interpolant with its 95 % band (which includes the interpolation error).",
        figure=fig,
    )


def _couplings(entries, schedule, fixed_alpha):
    """Per angle and case: the coupling at 1 Hz with its 95 % interval (None where none)."""
    out = []
    for point, fit in entries:
        scheduled = float(schedule.evaluate([point.angle_deg])[0][0])
        cases = {"dedicated": 0.0, "fixed": fixed_alpha, "schedule": scheduled}
        # the fit's model sees the paper's alpha: the physical one over the moment-arm ratio
        model_alphas = [a / point.rho for a in cases.values()]
        intervals = metric_intervals(fit, model_alphas) if not fit.undetermined else None
        row = {}
        for k, (case, a) in enumerate(zip(cases, model_alphas, strict=True)):
            value = control_metrics(fit.values, a).coupling_1hz
            row[case] = (value, intervals[k].coupling_1hz if intervals else None)
        out.append((point, row))
    return out


def _coupling_figure(couplings) -> Block:
    fig, axes = _figure(3.0)
    ax = axes[0, 0]
    angles = [p.angle_deg for p, _ in couplings]
    styles = {"dedicated": "tab:red", "fixed": "tab:orange", "schedule": "tab:blue"}
    for case, colour in styles.items():
        values = np.array([row[case][0] for _, row in couplings])
        ivs = [row[case][1] for _, row in couplings]
        if all(iv is not None for iv in ivs):
            lo = values - np.array([iv[0] for iv in ivs])
            hi = np.array([iv[1] for iv in ivs]) - values
            ax.errorbar(
                angles,
                values,
                yerr=[np.maximum(lo, 0), np.maximum(hi, 0)],
                fmt="o-",
                color=colour,
                ms=4,
                lw=1,
                capsize=2,
                label=case,
            )
        else:
            ax.plot(angles, values, "o-", color=colour, ms=4, lw=1, label=case)
    ax.set_yscale("symlog", linthresh=1e-4)
    ax.set_xlabel("elbow angle [deg]")
    ax.set_ylabel("|s X_EL / U_F| at 1 Hz")
    ax.grid(alpha=0.3)
    _legend(ax)
    return Block(
        "figure",
        "Coupling of tension control to joint position at 1 Hz (the paper's Fig. 7 metric, "
        "joint displacement per unit antagonist displacement) at each measured angle, with 95 % "
        "intervals from the fit's covariance: dedicated control, one fixed gain tuned at "
        "mid-range, and the schedule.",
        figure=fig,
    )


def angle_blocks(
    entries: Sequence[tuple[SchedulePoint, FitResult]],
    schedule: Schedule,
    *,
    check: Sequence[MotionCheckRow] = (),
) -> list[Block]:
    """Return the blocks of the across-angle page.

    Parameters
    ----------
    entries : sequence of (SchedulePoint, FitResult)
        One per measured angle, in any order.
    schedule : Schedule
        Built from the entries' points.
    check : sequence of MotionCheckRow, optional
        The time-domain check of the schedule (simulated rigs only).
    """
    entries = sorted(entries, key=lambda e: e[0].angle_deg)
    fixed = mid_range_alpha(schedule)
    couplings = _couplings(entries, schedule, fixed[1])
    blocks = [
        Block("heading", "Across the range of motion"),
        Block(
            "text",
            f"{len(entries)} angles, {schedule.angle_range_deg[0]:g} to "
            f"{schedule.angle_range_deg[1]:g} deg, one fit each. The schedule's interpolant is "
            f"of degree {schedule.degree} in log alpha (docs/schedule.md).",
        ),
    ]
    blocks += [Block("text", note) for note in schedule.notes]
    rows = []
    for point, row in couplings:
        lo, hi = point.interval95()
        rows.append(
            [
                f"{point.angle_deg:g}",
                _fmt(point.rho, point.rho_stderr),
                _fmt(point.alpha_model, point.alpha_model_stderr),
                f"{point.alpha:.4g} [{lo:.4g}, {hi:.4g}]",
                f"{row['dedicated'][0]:.3g}",
                f"{row['fixed'][0]:.3g}",
                f"{row['schedule'][0]:.3g}",
            ]
        )
    blocks.append(
        Block(
            "table",
            "Per angle: moment-arm ratio, ideal gain in the fit's model and in actuator units "
            "(95 %), and the coupling at 1 Hz for each way of control",
            [
                "angle [deg]",
                "rho = r_ag/r_ant",
                "ideal alpha (model)",
                "ideal alpha (actuators)",
                "coupling, dedicated",
                f"coupling, fixed {fixed[1]:.3g}",
                "coupling, schedule",
            ],
            rows,
        )
    )
    blocks += [_parameter_figure(entries), _schedule_figure(schedule, fixed)]
    blocks.append(_coupling_figure(couplings))
    if check:
        blocks.append(
            Block(
                "table",
                "The schedule checked in the time domain: joint-angle disturbance that a "
                "tension-control test signal causes during a physiological flexion motion "
                "(docs/elbow.md)",
                ["case", "RMS [deg]", "peak [deg]"],
                [[c.case, f"{c.rms_deg:.3g}", f"{c.peak_deg:.3g}"] for c in check],
            )
        )
        if len(check) >= 2 and check[-1].rms_deg > 0:
            ratio = check[-2].rms_deg / check[-1].rms_deg
            blocks.append(
                Block(
                    "text",
                    f"The schedule reduces the RMS disturbance {ratio:.3g} times against the "
                    f"{check[-2].case} (the fixed gain that minimises it on the true elbow).",
                )
            )
    return blocks
