"""A live sweep's timing, summed over its steps: dropped and late samples, said in one line.

A step the safety guard lets through may still miss up to 1 % of its samples,
or have up to 1 % arrive late (``StreamTolerance``); each such step is flagged
``dropped`` or ``late`` in the archive. :class:`TimingTally` adds up what the
rig reported per step (``Recording.extra``), so that a sweep that completed
with such steps says so at its end instead of passing for a clean one.
"""

from __future__ import annotations

from dataclasses import dataclass

from .base import Recording

__all__ = ["TimingTally"]


@dataclass
class TimingTally:
    """Dropped and late samples over the steps of a sweep, as the rig reported them.

    Attributes
    ----------
    steps : int
        Steps added.
    expected : int
        Samples the rig owed over those steps (0 for a rig that does not count them).
    dropped : int
        Samples never received (they stay NaN in the archive).
    late : int
        Samples that arrived more than ``late_s`` after they were due.
    steps_with_problems : int
        Steps with at least one dropped or late sample.
    """

    steps: int = 0
    expected: int = 0
    dropped: int = 0
    late: int = 0
    steps_with_problems: int = 0

    def add(self, recording: Recording) -> None:
        """Count one completed step's timing (a simulated rig reports none: nothing to count)."""
        extra = recording.extra
        dropped = int(extra.get("samples_dropped", 0))
        late = int(extra.get("samples_late", 0))
        self.steps += 1
        self.expected += int(extra.get("samples_expected", 0))
        self.dropped += dropped
        self.late += late
        self.steps_with_problems += bool(dropped or late)

    @property
    def clean(self) -> bool:
        """Whether no sample was dropped or late."""
        return not (self.dropped or self.late)

    def summary(self) -> str:
        """Return one line: what went wrong, in how many steps (or that nothing did)."""
        if self.clean:
            return f"timing: no sample dropped or late in {self.steps} steps"
        share = f" of {self.expected} ({100 * (self.dropped + self.late) / self.expected:.2g} %)"
        return (
            f"timing: {self.dropped} samples dropped and {self.late} late"
            f"{share if self.expected else ''}, in {self.steps_with_problems} of {self.steps} "
            "steps (flagged dropped/late in the archive; within tolerance, docs/lsl.md)"
        )
