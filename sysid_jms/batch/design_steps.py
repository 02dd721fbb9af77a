"""The steps of a designed experiment: planned, checked, played, archived and estimated.

:class:`Experiment` holds what the design loop has played so far (the
estimates by alpha, each step's command amplitude, the rig time): it plays a
step as a one-step sweep of the protocol on the rig ``rigs(k)`` gives (after
:func:`~sysid_jms.fit.design.plan_candidate` checked it), writes it through
the loop's :class:`~sysid_jms.batch.design_record.DesignArchive`, and adds
an archived step back on resume. :func:`archive_frfs` estimates a design
archive's FRFs again, one dataset per alpha.
"""

from __future__ import annotations

from collections.abc import Callable
from pathlib import Path
from typing import Any

from ..acquisition import Rig
from ..exceptions import ArchiveError, ProtocolError, RigFault, SafetyAbort
from ..excitation import Protocol
from ..fit.design import plan_candidate, plan_step
from ..fit.design.candidates import settle_floor_s
from ..frf import FrequencyResponse, StepEstimate, estimate_step, frfs_from_estimates
from ..frf.archive import MEASURED_OUTPUTS
from ..model import Parameters
from .design_record import DesignArchive, RecordedStep

__all__ = ["Experiment", "archive_frfs", "dataset_name"]


def archive_frfs(path: str | Path, protocol: Protocol) -> list[FrequencyResponse]:
    """Estimate a design archive's FRFs again: one dataset per alpha, as the loop fitted them.

    Raises
    ------
    ArchiveError
        As :func:`~sysid_jms.archive.read_info`, or if it holds no completed step.
    """
    from ..archive import iter_steps

    exp = Experiment(protocol, lambda k: None, None)  # type: ignore[arg-type, return-value]
    for info, channels in iter_steps(path):
        exp.replay(RecordedStep(info, channels, {}))
    if not exp.count:
        raise ArchiveError(f"{str(path)!r} holds no completed step to estimate")
    return exp.frfs()


def dataset_name(alpha: float) -> str:
    """Return the dataset name of a designed run's steps at ``alpha``."""
    return f"design_alpha={alpha:g}"


class Experiment:
    """The steps played so far: their estimates by alpha, amplitudes, rig time."""

    def __init__(
        self, protocol: Protocol, rigs: Callable[[int], Rig], archive: DesignArchive | None
    ) -> None:
        self.protocol = protocol
        self.rigs = rigs
        self.archive = archive
        self.settle = settle_floor_s(protocol)
        self.estimates: dict[float, list[tuple[int, StepEstimate]]] = {}
        self.commands: dict[tuple[str, int], float] = {}
        self.elapsed = 0.0
        self.count = 0

    def play(
        self, model: Parameters, f: float, dwell: float, alpha: float, log: dict[str, Any]
    ) -> tuple:
        """Check, plan and play one step (archiving it and ``log``); return (step, rig time)."""
        _, why, _ = plan_candidate(self.protocol, model, f, dwell, alpha, settle_s=self.settle)
        if why is not None:
            raise ProtocolError(why)
        seq = plan_step(self.protocol, model, f, dwell, alpha, settle_floor_s=self.settle)
        step = seq.steps[0]
        k = self.count
        with self.rigs(k) as rig:
            rig.start(seq)
            if self.archive is not None:
                self.archive.chosen(k, log, rig)
            rec = rig.play(seq, 0)
        if self.archive is not None:
            self.archive.played(k, step, rec, alpha)
        if rec.abort_reason is not None:
            stopped = RigFault if rec.abort_kind == "fault" else SafetyAbort
            where = "" if self.archive is None else f"; {self.archive.path} records the cause"
            raise stopped(rec.abort_reason, k, f"the command was ramped down to zero{where}")
        self._add(
            k,
            alpha,
            step,
            seq.total_duration_s,
            rec.time_s,
            rec.command_mps,
            {"tension": rec.tension_n, "position": rec.position_m},
            rec.flags,
        )
        return step, seq.total_duration_s

    def _add(self, k, alpha, step, seconds, time_s, command, outputs, flags) -> None:
        est = estimate_step(
            time_s,
            command,
            outputs,
            step.frequency_hz,
            planned=(step.measure_start, step.measure_start + step.n_measure),
            rig_flags=flags,
        )
        self.estimates.setdefault(alpha, []).append((k, est))
        self.commands[(dataset_name(alpha), k)] = step.amplitude_mps
        self.count += 1
        self.elapsed += seconds

    def replay(self, recorded: RecordedStep) -> tuple:
        """Add a step the archive recorded, estimated again from its samples; return (step, s)."""
        info, data = recorded.info, recorded.channels
        alpha = self.protocol.alpha if info.alpha is None else info.alpha
        seconds = info.n_samples / self.protocol.sample_rate_hz
        outputs = {name: data[ch] for name, ch in MEASURED_OUTPUTS.items()}
        self._add(
            info.index,
            alpha,
            info,
            seconds,
            data["time_s"],
            data["command_mps"],
            outputs,
            info.flags,
        )
        return info, seconds

    def frfs(self) -> list[FrequencyResponse]:
        """Return the FRFs of every step so far: tension and position, per alpha."""
        out = []
        for alpha in sorted(self.estimates):
            got = self.estimates[alpha]
            out += frfs_from_estimates(
                dataset_name(alpha), alpha, [k for k, _ in got], [e for _, e in got]
            )
        return out
