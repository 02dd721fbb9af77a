"""The gain schedule's files: read the FIT files of each angle, write the schedule as CSV or JSON.

The edge of :mod:`sysid_jms.fit.schedule`: files in, a file out (through the
atomic, no-overwrite writer). See docs/schedule.md.
"""

from __future__ import annotations

import json
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

from .._files import write_text
from ..exceptions import FitError, InputFileError
from .result import FitResult
from .schedule import Schedule, SchedulePoint, build_schedule, point_from_fit, schedule_csv

__all__ = [
    "SCHEDULE_SUFFIXES",
    "ScheduleInputs",
    "read_schedule_inputs",
    "schedule_inputs",
    "write_schedule",
]

#: Output formats of a schedule, by file suffix.
SCHEDULE_SUFFIXES = (".csv", ".json")


@dataclass(frozen=True)
class ScheduleInputs:
    """The fits a schedule is built from.

    Attributes
    ----------
    entries : tuple of (SchedulePoint, FitResult)
        The fits that give a point, in increasing angle.
    skipped : tuple of str
        One line per fit that gives none, and why.
    """

    entries: tuple[tuple[SchedulePoint, FitResult], ...]
    skipped: tuple[str, ...] = ()

    @property
    def points(self) -> list[SchedulePoint]:
        """The points, in increasing angle."""
        return [p for p, _ in self.entries]

    def schedule(self) -> Schedule:
        """Build the schedule (:func:`~sysid_jms.fit.schedule.build_schedule`)."""
        return build_schedule(self.points)


def read_schedule_inputs(paths: Sequence[str | Path]) -> ScheduleInputs:
    """Read the FIT files, one per angle, and take each one's schedule point.

    A fit that does not determine its ideal gain is skipped with the reason
    (the schedule has no point there); a file that is not a fit at one angle
    is an error.

    Raises
    ------
    InputFileError, FitError
        If a file cannot be read, is not a fit at one angle, two are at the
        same angle, or no fit gives a point.
    """
    return schedule_inputs([(Path(p).name, FitResult.read_json(p)) for p in paths])


def schedule_inputs(named: Sequence[tuple[str, FitResult]]) -> ScheduleInputs:
    """Take each fit's schedule point, as :func:`read_schedule_inputs` does, from fits read.

    Raises
    ------
    FitError
        As :func:`read_schedule_inputs`.
    """
    entries, skipped, seen = [], [], {}
    for name, fit in named:
        if fit.operating_point is None:
            raise FitError(
                f"{name} is not a fit at one angle of a sweep across angles (it has no "
                "operating_point): a schedule needs one FIT file per angle"
            )
        angle = fit.operating_point.angle_deg
        if angle in seen:
            raise FitError(f"{name} and {seen[angle]} are both at {angle:g} deg")
        seen[angle] = name
        try:
            entries.append((point_from_fit(fit, source=name), fit))
        except FitError as exc:
            skipped.append(str(exc))
    if not entries:
        why = "; ".join(skipped) or "no FIT files"
        raise FitError(f"no fit gives a point of the schedule: {why}")
    with_rho = {p.source: getattr(f.operating_point, "rho", None) is not None for p, f in entries}
    if len(set(with_rho.values())) > 1:  # actuator units beside the model's: no one curve
        has = next(n for n, r in with_rho.items() if r)
        lacks = next(n for n, r in with_rho.items() if not r)
        raise FitError(
            f"{has} has a moment-arm ratio and {lacks} has none: their ideal gains are in "
            "different units (actuators' and the model's); build a schedule of one kind"
        )
    entries.sort(key=lambda e: e[0].angle_deg)
    return ScheduleInputs(tuple(entries), tuple(skipped))


def write_schedule(schedule: Schedule, out: str | Path, *, step_deg: float = 1.0) -> Path:
    """Write the schedule as CSV (the controller's table) or JSON, by ``out``'s suffix.

    Raises
    ------
    InputFileError
        For another suffix, or a file that exists (never overwritten).
    """
    target = Path(out)
    suffix = target.suffix.lower()
    if suffix not in SCHEDULE_SUFFIXES:
        raise InputFileError(
            f"{str(out)!r}: a schedule is written as {' or '.join(SCHEDULE_SUFFIXES)}"
        )
    if suffix == ".csv":
        text = schedule_csv(schedule, step_deg=step_deg)
    else:
        text = json.dumps(schedule.to_json(), indent=2, allow_nan=False) + "\n"
    return write_text(target, text, what="schedule")
