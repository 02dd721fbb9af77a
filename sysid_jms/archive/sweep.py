"""Recording a sweep into an archive: plan, play each step, flush it, resume after a crash.

An adaptive dwell (a protocol with ``[timing].target_sigma_rel``) asks a
*dwell rule* after each chunk of a step's measurement whether to stop: the
rule is injected (the FRF estimator is a later stage than the archive; the
one built on it is :func:`sysid_jms.frf.dwell.sigma_rule`), the maximum dwell
and the chunks are the protocol's.
"""

from __future__ import annotations

from collections.abc import Callable
from pathlib import Path
from typing import Literal

from ..acquisition import Recording, Rig
from ..exceptions import ArchiveError, ProtocolError, RigError, RigFault, SafetyAbort
from ..excitation import Protocol, Step, StepSequence, build_sequence
from ..excitation.sequence import dwell_periods, extend_step
from .store import ArchiveWriter

__all__ = ["DwellRule", "DwellStop", "record_sweep"]

#: Why a step's measurement ended (:data:`~sysid_jms.archive.reader.DWELL_STOPS`): its FRF
#: reached the target sigma, it reached the maximum dwell, or the protocol's dwell is fixed.
DwellStop = Literal["target", "max_dwell", "fixed"]
#: An adaptive dwell's stopping rule: ``rule(step, recording)`` with the step as it stands
#: and its samples from its start to the end of its measurement window so far; returns
#: ``"target"`` (or ``"max_dwell"``) to stop, None to measure on.
DwellRule = Callable[[Step, Recording], "str | None"]


class _Dwell:
    """The sweep's answer to a rig's question during one adaptive step: stop, or how much more."""

    def __init__(self, sequence: StepSequence, index: int, rule: DwellRule) -> None:
        self.sequence = sequence
        self.index = index
        self.rule = rule
        self.chunk = sequence.protocol.timing.chunk_periods
        self.added = 0
        self.reason: DwellStop | None = None

    def __call__(self, step: Step, recording: Recording) -> int:
        reason = self.rule(step, recording)
        if reason is not None:
            if reason not in ("target", "max_dwell"):
                raise ValueError(
                    f"a dwell rule returns 'target', 'max_dwell' or None, not {reason!r}"
                )
            self.reason = reason  # type: ignore[assignment]
            return 0
        periods, most = dwell_periods(self.sequence, self.index)
        if periods >= most:
            self.reason = "max_dwell"
            return 0
        more = min(self.chunk, most - periods)
        self.sequence = extend_step(self.sequence, self.index, more)
        self.added += more
        return more


def _replay_extensions(writer: ArchiveWriter, sequence: StepSequence, path: str | Path):
    """Extend a resumed sweep's plan as its recorded steps were extended (later steps move)."""
    for info in writer.recorded:
        if info.extended_periods:
            sequence = extend_step(sequence, info.index, info.extended_periods)
        if sequence.steps[info.index].n_measure != info.n_measure:
            raise ArchiveError(
                f"{str(path)!r}: step {info.index} measured {info.n_measure} samples, but its "
                f"plan with {info.extended_periods} periods added has "
                f"{sequence.steps[info.index].n_measure}; start a new archive"
            )
    return sequence


def record_sweep(
    protocol: Protocol,
    path: str | Path,
    *,
    rig: Rig,
    seed: int | None = None,
    resume: bool = False,
    on_step: Callable[[Step, Recording], None] | None = None,
    on_start: Callable[[int, int], None] | None = None,
    dwell_rule: DwellRule | None = None,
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
        Called with (step, recording) after each step is flushed (the step as
        it was played, an adaptive dwell's extension included).
    on_start : callable, optional
        Called with (first step index, number of steps) before playing.
    dwell_rule : callable, optional
        The stopping rule of an adaptive dwell (:data:`DwellRule`), asked
        after the planned measurement and after each chunk of
        ``chunk_periods`` periods, until it says stop or the step reaches
        ``max_dwell_s``. Needed by, and used only with, a protocol with
        ``[timing].target_sigma_rel``.

    Returns
    -------
    Path
        The archive, marked complete.

    Raises
    ------
    ProtocolError
        If the protocol's dwell is adaptive and no dwell rule is given.
    ArchiveError
        If the archive exists (without resume) or cannot be resumed.
    RigError
        If the rig cannot play the sweep (an adaptive dwell on a rig that
        cannot extend a step included); raised before the archive is touched.
    SafetyAbort
        If a limit was reached; the command was ramped down, the completed
        steps are kept and the archive records the cause.
    RigFault
        If the rig's stream misbehaved (NaN, gap, wrong shape, time running
        backwards, flood, silence, timing beyond tolerance); handled likewise.
    """
    sequence = build_sequence(protocol)
    adaptive = protocol.timing.adaptive
    if adaptive and dwell_rule is None:
        raise ProtocolError(
            f"protocol {protocol.name!r} has an adaptive dwell ([timing].target_sigma_rel), "
            "which needs a dwell rule"
        )
    if adaptive and not rig.extends:
        raise RigError(
            f"the {rig.kind} rig cannot extend a step's measurement, which the protocol's "
            "adaptive dwell ([timing].target_sigma_rel) needs"
        )
    rig.start(sequence)  # a rig that cannot play refuses before any archive is made
    if resume:
        writer, first = ArchiveWriter.resume(path, protocol=protocol)
        try:
            sequence = _replay_extensions(writer, sequence, path)
        except BaseException:
            writer.close()
            raise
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
        for index in range(first, len(sequence.steps)):
            reason: DwellStop = "fixed"
            if adaptive:
                dwell = _Dwell(sequence, index, dwell_rule)  # type: ignore[arg-type]
                recording = rig.play(sequence, index, dwell=dwell)
                if recording.extended_periods != dwell.added:
                    raise RigError(
                        f"the {rig.kind} rig added {recording.extended_periods} periods to step "
                        f"{index}, where {dwell.added} were asked for"
                    )
                sequence = dwell.sequence
                reason = dwell.reason or "max_dwell"
            else:
                recording = rig.play(sequence, index)
            step = sequence.steps[index]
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
            writer.write_step(step, recording, dwell_stop=reason)
            if on_step is not None:
                on_step(step, recording)
        writer.finish()
    return Path(path)
