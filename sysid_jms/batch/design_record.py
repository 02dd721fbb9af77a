"""The archive of a designed experiment: created at its first step, resumed after a kill.

:class:`DesignArchive` is what the design loop writes through: each step as a
normal archived step (with its own alpha), the loop's settings and log as
``/design`` attributes (see :mod:`sysid_jms.archive.design`), each flushed as
it is written. Resuming checks that the archive holds the same protocol and
the same design settings, and hands back every step recorded, with its
samples and its log, for the loop to re-estimate and go on from.
"""

from __future__ import annotations

import dataclasses
import json
import math
from pathlib import Path
from typing import Any

import numpy as np

from ..acquisition import Recording, Rig
from ..archive import ArchiveWriter, StepInfo, iter_steps, read_design
from ..exceptions import ArchiveError
from ..excitation import Protocol, Step

__all__ = ["DesignArchive", "RecordedStep", "settings_attrs"]


@dataclasses.dataclass(frozen=True, eq=False)
class RecordedStep:
    """A step found in a design archive: its summary, samples and log entry."""

    info: StepInfo
    channels: dict[str, np.ndarray]
    log: dict[str, Any]


def _number(value: float | None) -> float:
    return math.nan if value is None else float(value)


def _same(a: Any, b: Any) -> bool:
    if isinstance(a, float) and isinstance(b, float) and math.isnan(a) and math.isnan(b):
        return True
    return a == b


class DesignArchive:
    """One designed experiment's archive, written step by step.

    Parameters
    ----------
    path : path
        The archive (new, or an incomplete design archive with ``resume``).
    protocol : Protocol
        The protocol the loop runs (its text and hash are recorded).
    settings : dict
        The design's settings (plain numbers and strings, JSON text for
        lists); a resumed archive must hold the same.
    max_steps : int
        The bound on the steps (the archive's planned steps until it finishes).
    seed : int, optional
        Seed of a simulated rig, recorded.
    resume : bool
        Continue the archive at ``path`` instead of creating it.
    """

    def __init__(
        self,
        path: str | Path,
        protocol: Protocol,
        settings: dict[str, Any],
        *,
        max_steps: int,
        seed: int | None = None,
        resume: bool = False,
    ) -> None:
        self.path = Path(path)
        self.protocol = protocol
        self.settings = {k: _number(v) if isinstance(v, float) else v for k, v in settings.items()}
        self.max_steps = int(max_steps)
        self.seed = seed
        self.writer: ArchiveWriter | None = None
        self.recorded: list[RecordedStep] = []
        if resume:
            self._resume()

    def _resume(self) -> None:
        record = read_design(self.path)
        stored = {k: v for k, v in record.settings.items() if not k.startswith("stop_")}
        if record.info.steps and not stored:
            raise ArchiveError(
                f"{str(self.path)!r} is not the archive of a designed experiment; "
                "resume it as a sweep"
            )
        for key, value in self.settings.items():
            if stored and not _same(stored.get(key), value):
                raise ArchiveError(
                    f"{str(self.path)!r} was recorded with another design ({key} "
                    f"{stored.get(key)!r}, not {value!r}); resume with the same settings"
                )
        writer, done = ArchiveWriter.resume(self.path, protocol=self.protocol)
        self.writer = writer
        try:
            if not stored:
                writer.write_log("design", self.settings)
            steps = list(iter_steps(self.path))[:done]
        except BaseException:
            writer.close()
            raise
        self.recorded = [RecordedStep(i, d, record.log.get(i.index, {})) for i, d in steps]

    def _created(self, rig: Rig) -> ArchiveWriter:
        if self.writer is None:
            self.writer = ArchiveWriter.create(
                self.path,
                protocol=self.protocol,
                n_steps=self.max_steps,
                rig_description=rig.describe(),
                seed=self.seed,
            )
            self.writer.write_log("design", self.settings)
        return self.writer

    def chosen(self, index: int, attrs: dict[str, Any], rig: Rig) -> None:
        """Record why step ``index`` is about to be played (creating the archive at step 0)."""
        self._created(rig).write_log(f"design/log/{index:04d}", attrs)

    def played(self, index: int, step: Step, recording: Recording, alpha: float) -> None:
        """Record a played step (as step ``index``) or, if the rig stopped it, the stop."""
        assert self.writer is not None
        step = dataclasses.replace(step, index=index)
        if recording.abort_reason is not None:
            self.writer.write_abort(step, recording)
        else:
            self.writer.write_step(step, recording, alpha=alpha)

    def fitted(self, index: int, attrs: dict[str, Any]) -> None:
        """Record the target after the refit that included step ``index``."""
        if self.writer is not None:
            self.writer.write_log(f"design/log/{index:04d}", attrs)

    def stopped(self, attrs: dict[str, Any], *, steps: int, complete: bool) -> None:
        """Record the stop decision; mark the archive complete unless the loop failed."""
        if self.writer is None:
            return
        self.writer.write_log("design", {f"stop_{k}": v for k, v in attrs.items()})
        if complete:
            self.writer.finish(n_steps=steps)

    def close(self) -> None:
        """Close the file (an incomplete archive stays resumable); never raises."""
        if self.writer is not None:
            self.writer.close()


def settings_attrs(
    *,
    target: str,
    target_alpha: float,
    width: float | None,
    budget_s: float | None,
    coarse: list[tuple[float, float]],
    coarse_dwell_s: float,
    candidates: dict[str, Any],
    max_steps: int,
) -> dict[str, Any]:
    """Return a design's settings as archive attributes (lists as JSON text)."""
    return {
        "target": target,
        "target_alpha": float(target_alpha),
        "width": _number(width),
        "budget_s": _number(budget_s),
        "coarse": json.dumps([[float(f), float(a)] for f, a in coarse]),
        "coarse_dwell_s": float(coarse_dwell_s),
        "candidates": json.dumps(candidates, sort_keys=True),
        "max_steps": int(max_steps),
    }
