"""``sysid-jms run`` of a protocol with a ``[design]`` table: the design loop on the rig.

The loop (:func:`~sysid_jms.batch.design_loop.run_design_loop`) plays and
archives each step into ``<protocol>.h5``; then ``frf.csv``, ``FIT.json`` and
``report.html`` are written as for a fixed run. Step ``k`` plays on the
protocol's rig (or ``--rig``), a simulated one seeded ``seed * SEED_STRIDE + k``.
A killed run resumes from its archive (``resume=True``); a complete archive
is kept, and only the missing outputs are written.
"""

from __future__ import annotations

import os
from collections.abc import Callable
from pathlib import Path

from ..acquisition import open_rig
from ..archive import read_design, read_info
from ..exceptions import ArchiveError, ParameterError, RigError
from ..excitation import Protocol
from ..fit import FitSettings
from ..fit.design import CandidateSet, StopRule
from ..frf import FrequencyResponse
from .design_loop import SEED_STRIDE, LoopResult, run_design_loop

__all__ = ["run_design_protocol"]


def run_design_protocol(
    protocol: Protocol,
    path: Path,
    *,
    rig: str | None,
    seed: int | None,
    settings: FitSettings,
    resume: bool,
    on_phase: Callable[[str], None],
) -> tuple[list[FrequencyResponse] | None, LoopResult | None]:
    """Run (or resume, or keep) the protocol's designed experiment into ``path``.

    Returns
    -------
    frfs : list of FrequencyResponse or None
        Every step's FRFs (None when a complete archive was kept: see
        :func:`~sysid_jms.batch.design_loop.archive_frfs`).
    loop : LoopResult or None
        What the loop did (None when a complete archive was kept).

    Raises
    ------
    ParameterError
        If the seed is out of range for the loop's per-step seeds.
    RigError
        If the rig is not the simulated one (before anything is written).
    ArchiveError
        If the archive cannot be resumed (another protocol, design or seed).
    SysidError
        What stopped the loop after its archive recorded the steps played
        (a safety abort, a rig fault, a failed fit).
    """
    spec = protocol.design
    assert spec is not None
    kind = (rig or protocol.rig.kind).split(":")[0]
    if kind != "sim":
        raise RigError(
            f"a designed run plays on the simulated rig only in this version, not on the {kind} "
            "rig (each step is its own one-step sweep; not yet tried on a live rig)"
        )
    state = "create"
    if resume and os.path.lexists(path):
        info = read_info(path)
        if not read_design(path).is_design and info.steps:
            raise ArchiveError(f"{str(path)!r} is not the archive of a designed experiment")
        if seed is None:
            seed = info.seed
        elif info.seed is not None and info.seed != seed:
            raise ArchiveError(f"{str(path)!r} was recorded with seed {info.seed}, not {seed}")
        state = "keep" if info.complete else "resume"
    seed = 0 if seed is None else seed
    if seed > (2**63 - 1 - spec.max_steps) // SEED_STRIDE:
        raise ParameterError(
            f"a designed run's seed must be at most {(2**63 - 1 - spec.max_steps) // SEED_STRIDE} "
            f"(step k plays on seed * {SEED_STRIDE} + k), got {seed}"
        )
    if state == "keep":
        return None, None
    candidates = CandidateSet.for_protocol(
        protocol, count=spec.candidates, dwell_s=spec.dwell_s, alpha=spec.alphas
    )

    def reported(step) -> None:
        width = "not determined" if step.width is None else f"width {step.width:.3g}"
        on_phase(
            f"step {step.index} ({step.phase}): {step.frequency_hz:.4g} Hz, alpha "
            f"{step.alpha:g}, {step.dwell_s:.3g} s; {spec.target} {width} after "
            f"{step.elapsed_s:.1f} s"
        )

    on_phase(f"{'resuming' if state == 'resume' else 'starting'} the designed experiment")
    loop = run_design_loop(
        protocol,
        target=spec.target,
        rule=StopRule(width=spec.width, budget_s=spec.budget_s),
        rigs=lambda k: open_rig(protocol.rig, override=rig, seed=seed * SEED_STRIDE + k),
        candidates=candidates,
        coarse_count=spec.coarse_count,
        coarse_dwell_s=spec.coarse_dwell_s,
        target_alpha=spec.target_alpha,
        settings=settings,
        max_steps=spec.max_steps,
        on_step=reported,
        archive=path,
        resume=state == "resume",
        seed=seed,
    )
    if loop.error is not None:
        raise loop.error
    on_phase(f"stopped ({loop.decision.reason}): {loop.decision.message}")
    return list(loop.frfs), loop
