"""The sequential experiment on a rig: a coarse sweep, then fit, design, play, until told to stop.

Each step is planned as a one-step sweep of the protocol being run
(:func:`~sysid_jms.fit.design.plan_step`: its timing, limits and amplitude
schedule), checked before it is played, played on a rig from ``rigs(k)``
(the simulated rig by default: a fresh stream per step), estimated
(:func:`~sysid_jms.frf.estimate_step`) and added to the dataset of its
alpha; then everything is refitted, the stopping rule is asked, and the
design proposes the next step. The loop returns the FRFs, the fit and the log
of what it chose and why. Given an archive, it also writes every step and its
log there as it goes (:mod:`sysid_jms.batch.design_record`), and a killed
loop resumed from it keeps the steps recorded, refits them and goes on.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Literal

import numpy as np

from ..acquisition import Rig, SimulatedRig
from ..acquisition.sim import DEFAULT_SPECIMEN, SensorModel
from ..exceptions import ProtocolError, SysidError
from ..excitation import Protocol
from ..fit import FitResult, FitSettings, fit
from ..fit.design import (
    CandidateSet,
    Design,
    NoiseModel,
    Prior,
    StopDecision,
    StopRule,
    Target,
    design_next_step,
    plan_candidate,
    should_stop,
    target_quantity,
    target_width,
)
from ..fit.solve import Z95
from ..frf import FrequencyResponse
from ..model import Parameters
from .design_record import DesignArchive, settings_attrs
from .design_steps import Experiment

__all__ = [
    "SEED_STRIDE",
    "LoopResult",
    "LoopStep",
    "run_design_loop",
    "simulated_rigs",
]

#: Seeds of the simulated rigs of one loop: ``seed * SEED_STRIDE + step``.
SEED_STRIDE = 100_000


@dataclass(frozen=True)
class LoopStep:
    """One step of the loop, as played, and the fit after it.

    Attributes
    ----------
    index : int
    phase : {"coarse", "design"}
    frequency_hz, alpha, dwell_s : float
        As played [Hz, -, s].
    step_s : float
        Its rig time [s].
    command_mps : float
    elapsed_s : float
        Rig time used up to the end of this step [s].
    why : str
        Why it was chosen.
    value, width : float or None
        The target's value and 95 % interval width in the fit after the step
        (None while not determined; value None for ``parameters``).
    expected_width : float or None
        The width the design expected after it (design steps of a scalar target).
    low, high : float or None
        The target's 95 % interval in the fit after the step (None while not determined).
    """

    index: int
    phase: Literal["coarse", "design"]
    frequency_hz: float
    alpha: float
    dwell_s: float
    step_s: float
    command_mps: float
    elapsed_s: float
    why: str
    value: float | None = None
    width: float | None = None
    expected_width: float | None = None
    low: float | None = None
    high: float | None = None


@dataclass(frozen=True, eq=False)
class LoopResult:
    """What the loop did and found.

    Attributes
    ----------
    steps : tuple of LoopStep
    result : FitResult or None
        The fit of every step (after an error, the last fit; None when the
        coarse sweep was not fitted).
    decision : StopDecision
        Why it stopped.
    frfs : tuple of FrequencyResponse
        One per output and alpha (every step played, also after an error).
    elapsed_s : float
        Rig time used [s].
    error : SysidError or None
        What stopped the loop early (the rig stopped a step, a fit failed).
    """

    steps: tuple[LoopStep, ...]
    result: FitResult | None
    decision: StopDecision
    frfs: tuple[FrequencyResponse, ...]
    elapsed_s: float
    error: SysidError | None = None


def simulated_rigs(
    specimen: str | Parameters = DEFAULT_SPECIMEN,
    *,
    seed: int = 0,
    sensors: SensorModel | None = None,
    speed: float | None = None,
) -> Callable[[int], Rig]:
    """Return a factory of simulated rigs, one per step, each on its own noise stream.

    Step ``k`` plays on ``SimulatedRig(seed=seed * SEED_STRIDE + k)``, paced
    at ``speed`` times real time if given.
    """
    return lambda k: SimulatedRig(
        specimen=specimen, sensors=sensors, seed=seed * SEED_STRIDE + k, speed=speed
    )


def _fit(frfs: list[FrequencyResponse], settings: FitSettings, checks: bool) -> FitResult:
    # the settings' profile intervals are not needed between steps: the loop reads stderr
    return fit(frfs, **{**settings.fit_options(), "profile": False}, cross_validate=checks)


def _stopped(decision: StopDecision, reason: str, why: str) -> StopDecision:
    return dataclasses.replace(
        decision, stop=True, reason=reason, message=f"{why}; {decision.message}"
    )


def _uninformative(d: Design, candidates: CandidateSet) -> str:
    alphas = ", ".join(f"{a:g}" for a in candidates.alpha)
    lo, hi = min(candidates.frequency_hz), max(candidates.frequency_hz)
    return (
        f"no allowed step (alpha {alphas}, {lo:.4g}-{hi:.4g} Hz) is expected to determine "
        f"{d.target} better: each leaves its variance as it is"
    )


def _coarse_plan(
    protocol: Protocol, alphas: Sequence[float], count: int
) -> list[tuple[float, float]]:
    band = protocol.frequencies
    f = np.geomspace(band.start_hz, band.stop_hz, count)
    return [(float(x), float(alphas[i % len(alphas)])) for i, x in enumerate(f)]


def run_design_loop(
    protocol: Protocol,
    *,
    target: Target,
    rule: StopRule,
    rigs: Callable[[int], Rig] | None = None,
    candidates: CandidateSet | None = None,
    coarse: Sequence[tuple[float, float]] | None = None,
    coarse_count: int = 6,
    coarse_dwell_s: float | None = None,
    target_alpha: float | None = None,
    settings: FitSettings | None = None,
    max_steps: int = 200,
    final_checks: bool = True,
    on_step: Callable[[LoopStep], None] | None = None,
    archive: str | Path | None = None,
    resume: bool = False,
    seed: int | None = None,
) -> LoopResult:
    """Run the sequential experiment until the stopping rule says stop.

    Parameters
    ----------
    protocol : Protocol
        Its band, timing, amplitude schedule, limits and nominal model.
    target : {"ideal_alpha", "lfp", "lfz", "mrz", "parameters"}
    rule : StopRule
        The requested 95 % interval width and/or the time budget.
    rigs : callable, optional
        ``rigs(k)`` gives the rig (a context manager) that plays step ``k``;
        default :func:`simulated_rigs` of the default specimen, seed 0.
    candidates : CandidateSet, optional
        Default: :meth:`CandidateSet.for_protocol` (32 frequencies over the
        band, dwells 1-8 s, the protocol's alpha only).
    coarse : sequence of (frequency_hz, alpha), optional
        The coarse sweep; default ``coarse_count`` log-spaced frequencies over
        the band, cycling through the candidates' alphas.
    coarse_dwell_s : float, optional
        Dwell of the coarse steps; default the protocol's ``measure_min_s`` (at least 0.5 s).
    target_alpha : float, optional
        Where ``lfz`` and ``mrz`` are taken; default the protocol's alpha.
    settings : FitSettings, optional
    max_steps : int, optional
        A bound on the number of steps (coarse included): reaching it stops as the budget does.
    final_checks : bool, optional
        Refit at the end with cross-validation (between alphas), so the
        result's warnings are those of ``sysid-jms fit``; the loop's own fits
        skip it (it does not change an interval).
    on_step : callable, optional
        Called with each :class:`LoopStep` once it is fitted.
    archive : path, optional
        Write every step and the loop's log there, each flushed as it is
        written (created at the first step; marked complete when the loop
        stops, not after an error). See :mod:`sysid_jms.archive.design`.
    resume : bool, optional
        Continue the incomplete design archive ``archive``: its steps are kept,
        estimated again and refitted, and the loop goes on from there (the
        coarse sweep first, if it was cut short). The protocol and the design's
        settings must be those it was recorded with; ``rigs`` must give the
        rigs of the steps still to play (step ``k`` on ``rigs(k)``).
    seed : int, optional
        Seed of the simulated rigs, recorded in the archive.

    Returns
    -------
    LoopResult

    Raises
    ------
    ProtocolError
        If a coarse step would break a limit, or the coarse sweep alone would
        pass the time budget (before any step is played).
    ArchiveError
        If the archive exists (without ``resume``), or cannot be resumed
        (another protocol or design, complete, stopped by the rig).
    SysidError
        If the first step cannot be played (nothing is lost). Once a step has
        been played, an error (the rig stopped a step, a fit failed) ends the
        loop instead: the result holds every step played, their FRFs and the
        last fit, with the reason ``error`` and the error itself.
    """
    settings = settings or FitSettings()
    rigs = rigs or simulated_rigs()
    candidates = candidates or CandidateSet.for_protocol(protocol)
    alpha_t = float(protocol.alpha if target_alpha is None else target_alpha)
    dwell0 = coarse_dwell_s or max(protocol.timing.measure_min_s, 0.5)
    plan = list(coarse or _coarse_plan(protocol, sorted(candidates.alpha), coarse_count))
    book = None
    if archive is not None:
        attrs = settings_attrs(
            target=target,
            target_alpha=alpha_t,
            width=rule.width,
            budget_s=rule.budget_s,
            coarse=plan,
            coarse_dwell_s=dwell0,
            candidates=dataclasses.asdict(candidates),
            max_steps=max_steps,
        )
        book = DesignArchive(
            archive, protocol, attrs, max_steps=max_steps, seed=seed, resume=resume
        )
    setup = _Setup(
        protocol, target, rule, rigs, candidates, plan, dwell0, alpha_t, settings, max_steps
    )
    try:
        return _loop(setup, final_checks, on_step, book)
    finally:
        if book is not None:
            book.close()


def _interval(result: FitResult | None, target: Target, alpha_t: float) -> dict[str, Any]:
    """Return the target's value, width and interval in a fit (None where unknown)."""
    if result is None:
        return {"value": None, "width": None, "low": None, "high": None}
    q = None if target == "parameters" else target_quantity(result, target, alpha_t)
    ci = None if q is None else q.interval95()
    return {
        "value": None if q is None else q.value,
        "width": target_width(result, target, alpha_t),
        "low": None if ci is None else float(ci[0]),
        "high": None if ci is None else float(ci[1]),
    }


@dataclass(frozen=True, eq=False)
class _Setup:
    """What :func:`run_design_loop` was asked, with its defaults filled in."""

    protocol: Protocol
    target: Target
    rule: StopRule
    rigs: Callable[[int], Rig]
    candidates: CandidateSet
    plan: list[tuple[float, float]]
    dwell0: float
    alpha_t: float
    settings: FitSettings
    max_steps: int


def _loop(
    setup: _Setup,
    final_checks: bool,
    on_step: Callable[[LoopStep], None] | None,
    book: DesignArchive | None,
) -> LoopResult:
    """Run the loop of :func:`run_design_loop`, writing through ``book`` (or not, if None)."""
    protocol, target, rule, rigs = setup.protocol, setup.target, setup.rule, setup.rigs
    candidates, plan, dwell0, alpha_t = setup.candidates, setup.plan, setup.dwell0, setup.alpha_t
    settings, max_steps = setup.settings, setup.max_steps
    exp = Experiment(protocol, rigs, book)
    log: list[LoopStep] = []

    def record(step, alpha, seconds, phase, why, result, expected=None, *, elapsed=None, got=None):
        fitted = got is None and result is not None
        got = got or _interval(result, target, alpha_t)
        entry = LoopStep(
            index=len(log),
            phase=phase,
            frequency_hz=step.frequency_hz,
            alpha=alpha,
            dwell_s=step.n_measure / protocol.sample_rate_hz,
            step_s=seconds,
            command_mps=step.amplitude_mps,
            elapsed_s=exp.elapsed if elapsed is None else elapsed,
            why=why,
            expected_width=expected,
            **got,
        )
        log.append(entry)
        if book is not None and fitted:
            book.fitted(entry.index, {**got, "elapsed_s": entry.elapsed_s, "step_s": seconds})
        if on_step is not None:
            on_step(entry)

    planned = [
        plan_candidate(protocol, protocol.nominal, f, dwell0, a, settle_s=exp.settle)[0]
        for f, a in plan
    ]
    coarse_s = sum(c.step_s for c in planned if c is not None)
    if rule.budget_s is not None and coarse_s > rule.budget_s:
        raise ProtocolError(
            f"the coarse sweep alone takes {coarse_s:.1f} s of rig time, more than the time "
            f"budget of {rule.budget_s:.1f} s"
        )
    width = rule.width if target != "parameters" else None
    result: FitResult | None = None
    decision: StopDecision | None = None
    # played, not yet fitted and recorded: (step, alpha, seconds, phase, why, expected, elapsed)
    pending: list[tuple] = []
    coarse_log = {"phase": "coarse", "why": "coarse sweep"}
    try:
        for recorded in book.recorded if book is not None else ():
            step, seconds = exp.replay(recorded)
            alpha = protocol.alpha if recorded.info.alpha is None else recorded.info.alpha
            entry = recorded.log
            item = (
                step,
                alpha,
                seconds,
                entry.get("phase", "design"),
                entry.get("why", "played"),
                entry.get("expected_width"),
            )
            if "elapsed_s" in entry:  # fitted before the kill: its log as it was
                got = {k: entry.get(k) for k in _FITTED}
                record(*item[:5], None, item[5], elapsed=entry["elapsed_s"], got=got)
            else:
                pending.append((*item, exp.elapsed))
        for f, alpha in plan[exp.count :]:
            step, seconds = exp.play(protocol.nominal, f, dwell0, alpha, coarse_log)
            pending.append((step, alpha, seconds, "coarse", "coarse sweep", None, exp.elapsed))
        result = _fit(exp.frfs(), settings, False)
        for item in pending:
            record(*item[:5], result, item[5], elapsed=item[6])
        pending = []
        while True:
            remaining = None if rule.budget_s is None else rule.budget_s - exp.elapsed
            decision = should_stop(
                rule, result, target=target, target_alpha=alpha_t, elapsed_s=exp.elapsed
            )
            if decision.stop:
                break
            if exp.count >= max_steps:
                decision = _stopped(
                    decision, "budget", f"the loop's bound of {max_steps} steps is reached"
                )
                break
            d = design_next_step(
                Prior.from_fit(result),
                NoiseModel.from_fit(result, protocol, exp.commands),
                protocol,
                candidates,
                target=target,
                target_alpha=alpha_t,
                width=width,
                max_step_s=remaining,
            )
            chosen = d.proposal
            if chosen is None:
                if any(s.kind == "budget" for s in d.refused):
                    decision = _stopped(
                        decision, "budget", "no candidate step fits in the time budget left"
                    )
                else:
                    decision = _stopped(decision, "refused", "every candidate step was refused")
                break
            if not d.informative:
                decision = _stopped(decision, "uninformative", _uninformative(d, candidates))
                break
            assert chosen.candidate is not None
            c = chosen.candidate
            alpha = c.alpha
            expected = None
            if target != "parameters" and np.isfinite(chosen.criterion):
                expected = 2 * Z95 * float(np.sqrt(chosen.criterion))
            skipped = f"; {len(d.refused)} refused" if d.refused else ""
            why = f"best expected rate {chosen.rate:.3g}/s of {len(d.ranking)} admissible{skipped}"
            choice = {
                "phase": "design",
                "why": why,
                "rate": float(chosen.rate),
                "expected_width": expected,
            }
            step, seconds = exp.play(result.values, c.requested_hz, chosen.dwell_s, alpha, choice)
            pending = [(step, alpha, seconds, "design", why, expected, exp.elapsed)]
            result = _fit(exp.frfs(), settings, False)
            record(*pending[0][:5], result, expected)
            pending = []
        if final_checks:
            result = _fit(exp.frfs(), settings, True)
            decision = dataclasses.replace(decision, width=target_width(result, target, alpha_t))
    except SysidError as exc:
        if exp.count == 0:
            raise  # nothing was played: nothing to keep
        for item in pending:
            record(*item[:4], "played", None, elapsed=item[6])
        width_now = None if result is None else target_width(result, target, alpha_t)
        decision = StopDecision(
            True,
            "error",
            width_now,
            exp.elapsed,
            f"stopped after {exp.count} steps ({exp.elapsed:.1f} s): {exc}",
        )
        _write_stop(book, decision, exp.count, complete=False)
        return LoopResult(tuple(log), result, decision, tuple(exp.frfs()), exp.elapsed, exc)
    _write_stop(book, decision, exp.count, complete=True)
    return LoopResult(tuple(log), result, decision, tuple(exp.frfs()), exp.elapsed)


#: What a step's log holds once refitted (read back on resume).
_FITTED = ("value", "width", "low", "high")


def _write_stop(book, decision: StopDecision, steps: int, *, complete: bool) -> None:
    if book is None:
        return
    attrs = {
        "reason": decision.reason,
        "message": decision.message,
        "width": decision.width,
        "elapsed_s": decision.elapsed_s,
    }
    try:
        book.stopped(attrs, steps=steps, complete=complete)
    except SysidError:
        if complete:
            raise
