"""Recording a sweep into an archive: plan, play each step, flush it, resume after a crash."""

from __future__ import annotations

from collections.abc import Callable
from pathlib import Path

from ..acquisition import Recording, Rig
from ..exceptions import ArchiveError, RigFault, SafetyAbort
from ..excitation import Protocol, Step, build_sequence
from .store import ArchiveWriter

__all__ = ["record_sweep"]


def record_sweep(
    protocol: Protocol,
    path: str | Path,
    *,
    rig: Rig,
    seed: int | None = None,
    resume: bool = False,
    on_step: Callable[[Step, Recording], None] | None = None,
    on_start: Callable[[int, int], None] | None = None,
) -> Path:
    """Play a protocol on a rig and archive every step as it completes.

    Parameters
    ----------
    protocol : Protocol
        The sweep to play.
    path : str or Path
        The archive. Without ``resume`` it must not exist.
    rig : Rig
        The rig (an open context).
    seed : int, optional
        Seed of a simulated rig, recorded in the archive.
    resume : bool, optional
        Continue an incomplete archive from its first missing step.
    on_step : callable, optional
        Called with (step, recording) after each step is flushed.
    on_start : callable, optional
        Called with (first step index, number of steps) before playing.

    Returns
    -------
    Path
        The archive, marked complete.

    Raises
    ------
    ArchiveError
        If the archive exists (without resume) or cannot be resumed.
    RigError
        If the rig cannot play the sweep; raised before the archive is touched.
    SafetyAbort
        If a limit was reached; the command was ramped down, the completed
        steps are kept and the archive records the cause.
    RigFault
        If the rig's stream misbehaved (NaN, gap, wrong shape, time running
        backwards, flood, silence, timing beyond tolerance); handled likewise.
    """
    sequence = build_sequence(protocol)
    rig.start(sequence)  # a rig that cannot play refuses before any archive is made
    if resume:
        writer, first = ArchiveWriter.resume(path, protocol=protocol)
    else:
        writer = ArchiveWriter.create(
            path,
            protocol=protocol,
            n_steps=len(sequence.steps),
            rig_description=rig.describe(),
            seed=seed,
        )
        first = 0
    with writer:
        if on_start is not None:
            on_start(first, len(sequence.steps))
        for step in sequence.steps[first:]:
            recording = rig.play(sequence, step.index)
            if recording.abort_reason is not None:
                stopped = RigFault if recording.abort_kind == "fault" else SafetyAbort
                done = (
                    f"the command was ramped down to zero; {path} keeps {step.index} "
                    "completed steps"
                )
                try:
                    writer.write_abort(step, recording)
                except ArchiveError as exc:  # a full disk must not hide why the rig stopped
                    raise stopped(
                        recording.abort_reason,
                        step.index,
                        f"{done}, but could not record the cause ({exc})",
                    ) from None
                raise stopped(recording.abort_reason, step.index, f"{done} and records the cause")
            writer.write_step(step, recording)
            if on_step is not None:
                on_step(step, recording)
        writer.finish()
    return Path(path)
