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
from typing import NoReturn

from ..acquisition import Recording, Rig
from ..exceptions import ArchiveError, ProtocolError, RigError, RigFault, SafetyAbort, StepRefused
from ..excitation import Protocol, Step, StepSequence, build_sequence
from ..excitation.sequence import dwell_periods, extend_step
from .reader import DWELL_STOPS
from .store import ArchiveWriter

__all__ = ["DwellRule", "record_sweep"]

#: An adaptive dwell's stopping rule: ``rule(step, recording)`` with the step as it stands
#: and its samples from its start to the end of its measurement window so far; returns
#: ``"target"`` (the point is precise enough), ``"flagged"`` (flagged so that a longer
#: dwell cannot make it usable: stop early) or None to measure on. The stops are among
#: :data:`~sysid_jms.archive.reader.DWELL_STOPS`.
DwellRule = Callable[[Step, Recording], "str | None"]

#: What a rule may answer to stop a step (the other stops are the sweep's own).
_RULE_STOPS = tuple(k for k in DWELL_STOPS if k in ("target", "flagged"))


class _Dwell:
    """The sweep's answer to a rig's question during one adaptive step: stop, or how much more."""

    def __init__(self, sequence: StepSequence, index: int, rule: DwellRule) -> None:
        self.sequence = sequence
        self.index = index
        self.rule = rule
        self.chunk = sequence.protocol.timing.chunk_periods
        self.added = 0
        self.reason: str | None = None

    def __call__(self, step: Step, recording: Recording) -> int:
        reason = self.rule(step, recording)
        if reason is not None:
            if reason not in _RULE_STOPS:
                raise ValueError(
                    f"a dwell rule returns {' or '.join(map(repr, _RULE_STOPS))} or None, "
                    f"not {reason!r}"
                )
            self.reason = reason
            return 0
        periods, most = dwell_periods(self.sequence, self.index)
        if periods >= most:
            self.reason = "max_dwell"
            return 0
        more = min(self.chunk, most - periods)
        self.sequence = extend_step(self.sequence, self.index, more)
        self.added += more
        return more

    def played(self, rig: Rig, recording: Recording) -> str:
        """Take the step as the rig played it; return why it stopped (a RigError if disobeyed).

        A live rig may measure on past what was answered, when an answer came
        too late to end the window where it was asked (never past
        ``max_dwell_s``, never less than was asked); the plan follows what it
        played. A step that ended without a stop answer must be at ``max_dwell_s``.
        """
        extra = recording.extended_periods - self.added
        periods, most = dwell_periods(self.sequence, self.index)
        if extra < 0 or periods + extra > most:
            raise RigError(
                f"the {rig.kind} rig added {recording.extended_periods} periods to step "
                f"{self.index}, where {self.added} were asked for"
                + ("" if extra < 0 else f" and {most - periods + self.added} are allowed")
            )
        self.sequence = extend_step(self.sequence, self.index, extra)
        if self.reason is None:
            if periods + extra < most:
                raise RigError(
                    f"the {rig.kind} rig played step {self.index} to its end without asking the "
                    "adaptive dwell whether to stop"
                )
            self.reason = "max_dwell"
        return self.reason


def _replay_extensions(writer: ArchiveWriter, sequence: StepSequence, path: str | Path):
    """Extend a resumed sweep's plan as its recorded steps were extended (later steps move).

    Each step's recorded extension is checked against what the protocol's
    maximum dwell allows before the plan is extended by it.
    """
    for info in writer.recorded:
        if info.angle_deg != sequence.steps[info.index].angle_deg:
            raise ArchiveError(
                f"{str(path)!r}: step {info.index} was played at "
                f"{_angle_text(info.angle_deg)}, but the plan puts it at "
                f"{_angle_text(sequence.steps[info.index].angle_deg)}; start a new archive"
            )
        if info.extended_periods:
            periods, most = dwell_periods(sequence, info.index)
            if periods + info.extended_periods > most:
                raise ArchiveError(
                    f"{str(path)!r}: step {info.index} records {info.extended_periods} periods "
                    f"added to its {periods}, more than the protocol's dwell allows ({most} "
                    "periods); start a new archive"
                )
            sequence = extend_step(sequence, info.index, info.extended_periods)
        if sequence.steps[info.index].n_measure != info.n_measure:
            raise ArchiveError(
                f"{str(path)!r}: step {info.index} measured {info.n_measure} samples, but its "
                f"plan with {info.extended_periods} periods added has "
                f"{sequence.steps[info.index].n_measure}; start a new archive"
            )
    return sequence


def _angle_text(angle: float | None) -> str:
    return "one operating point" if angle is None else f"{angle:g} deg"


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
        ``chunk_periods`` periods, until it says stop (``target`` or
        ``flagged``) or the step reaches ``max_dwell_s`` (``max_dwell``).
        Needed by, and used only with, a protocol with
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
        cannot extend a step, or a protocol's ``angles_deg`` on a rig that
        cannot move, included); raised before the archive is touched.
        Also if a rig played an adaptive step without asking the rule, or
        added fewer periods than it was answered or more than ``max_dwell_s``
        allows (a live rig may add more after a late answer), after the
        completed steps are flushed.
    SafetyAbort
        If a limit was reached; the command was ramped down, the completed
        steps are kept and the archive records the cause. Also if the rig
        refused a step before playing any of it (a move to the step's angle,
        or the angle, would break a limit): ``/abort`` then records the cause
        and the step, and no samples.
    RigFault
        If the rig's stream misbehaved (NaN, gap, wrong shape, time running
        backwards, flood, silence, timing beyond tolerance); handled likewise.

    Notes
    -----
    A protocol's ``angles_deg`` needs a rig whose ``moves`` is true: it
    moves to each step's angle itself, inside ``play``, and gives each
    recording its hold record, which the archive keeps with the step
    (schema 3). A resumed sweep's recorded steps must lie at the angles the
    plan puts them at.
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
    if protocol.angles_deg is not None and not rig.moves:
        raise RigError(
            f"the {rig.kind} rig holds one angle and cannot move between the protocol's "
            f"angles_deg ({', '.join(f'{a:g}' for a in protocol.angles_deg)} deg)"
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
            dwell: _Dwell | None = None
            try:
                if adaptive:
                    dwell = _Dwell(sequence, index, dwell_rule)  # type: ignore[arg-type]
                    recording = rig.play(sequence, index, dwell=dwell)
                    reason = dwell.played(rig, recording) if recording.abort_reason is None else ""
                    sequence = dwell.sequence
                else:
                    recording = rig.play(sequence, index)
                    reason = "fixed"
            except StepRefused as exc:  # refused before any of the step was played (a move)
                _stop(writer, path, sequence.steps[index], exc)
            step = sequence.steps[index]
            if recording.abort_reason is not None:
                _stop(writer, path, step, recording)
            _check_hold(rig, step, recording)
            writer.write_step(step, recording, dwell_stop=reason)
            if on_step is not None:
                on_step(step, recording)
        writer.finish()
    return Path(path)


def _stop(
    writer: ArchiveWriter,
    path: str | Path,
    step: Step,
    cause: Recording | StepRefused,
) -> NoReturn:
    """Record why the rig stopped at ``step`` in ``/abort``, then raise the stop.

    ``cause`` is a stopped step's Recording (the command was ramped down), or the
    StepRefused with which the rig refused the step before playing any of it (a move
    to its angle, or the angle itself, would break a limit): then ``/abort`` holds no
    samples and says ``refused``.
    """
    if isinstance(cause, Recording):
        why, fault = cause.abort_reason or "", cause.abort_kind == "fault"
        done = "the command was ramped down to zero"
    else:  # a refusal is a safety stop: nothing was sent
        why, fault = cause.reason, False
        done = "nothing of the step was played"
    stopped = RigFault if fault else SafetyAbort
    done += f"; {path} keeps {step.index} completed steps"
    try:
        if isinstance(cause, Recording):
            writer.write_abort(step, cause)
        else:
            writer.write_refused(step, why, kind="limit")
    except ArchiveError as exc:  # a full disk must not hide why the rig stopped
        raise stopped(why, step.index, f"{done}, but could not record the cause ({exc})") from None
    raise stopped(why, step.index, f"{done} and records the cause")


def _check_hold(rig: Rig, step: Step, recording: Recording) -> None:
    """Refuse a hold record of another angle than the step's (the rig played it elsewhere)."""
    held = None if recording.hold is None else recording.hold["angle_deg"]
    if step.angle_deg is None or held is None or abs(held - step.angle_deg) <= 1e-6:
        return
    raise RigError(
        f"the {rig.kind} rig played step {step.index} holding {held:g} deg, where the plan "
        f"puts it at {step.angle_deg:g} deg"
    )
