"""Choosing the next step: every candidate's expected effect on the target, per second of rig time.

For each candidate the information of its complex FRF points (every output
with a noise level, real and imaginary parts, sigma from the
:class:`~.noise.NoiseModel`) is added to the information of the data so far
(:class:`~.information.Prior`), and the target's criterion after it is
computed as the fit would judge it (:func:`~.information.criterion`). The
candidates are ranked by the expected *rate* at which they shrink it:

    rate = (ln C_now - ln max(C_after, C_goal)) / step_s

with ``C`` the target's variance (``parameters``: the log det itself takes
the place of ``ln C``), ``step_s`` the step's rig time (ramps and settling
included) and ``C_goal`` the variance at which the requested 95 % interval
width is reached (a step that overshoots the goal gains nothing for it, so
the shortest step that reaches it wins). When ``C_now`` is already below
``C_goal`` (the linearised variance meets the goal, the fit's interval does
not yet), the goal is not applied: the rate is then ``ln C_now - ln
C_after``. Greedily, this spends the fewest seconds per factor of variance.
A target that is not determined now is taken from a variance of its value
squared (an excursion of 100 %, as the fit's identifiability rule does), so
a step that determines it ranks by how well it does.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any, Literal, get_args

import numpy as np

from ...exceptions import FitError
from ...excitation import Protocol
from ..solve import Z95
from .candidates import Candidate, CandidateSet, RefusalKind, plan_candidate, settle_floor_s
from .information import Prior, criterion, frf_jacobian, posterior, target_gradient, whitened_rows
from .noise import NoiseModel

__all__ = ["TARGETS", "Design", "Scored", "Target", "design_next_step"]

Target = Literal["ideal_alpha", "lfp", "lfz", "mrz", "parameters"]
TARGETS: tuple[str, ...] = get_args(Target)


@dataclass(frozen=True)
class Scored:
    """A candidate with its expected effect.

    Attributes
    ----------
    requested_hz, dwell_s, alpha : float
        What was asked for.
    candidate : Candidate or None
        Its plan (None when it could not be planned at all).
    criterion : float
        The target's expected variance after it (``parameters``: log det); NaN if not planned.
    rate : float
        Expected decrease of the log criterion per second of rig time [1/s]; NaN if not planned.
    refused : str or None
        Why it may not be played (a limit, the band, the time budget), or None.
    kind : {"band", "limit", "budget"} or None
        What refused it.
    """

    requested_hz: float
    dwell_s: float
    alpha: float
    candidate: Candidate | None
    criterion: float
    rate: float
    refused: str | None = None
    kind: RefusalKind | None = None

    def __post_init__(self) -> None:
        if (self.refused is None) != (self.kind is None):
            raise ValueError("Scored: a refused candidate says why and what refused it")
        if self.kind is not None and self.kind not in get_args(RefusalKind):
            raise ValueError(f"Scored: unknown refusal {self.kind!r}")


@dataclass(frozen=True)
class Design:
    """The ranked candidates for the next step.

    Attributes
    ----------
    target : {"ideal_alpha", "lfp", "lfz", "mrz", "parameters"}
    target_alpha : float
        The alpha at which ``lfz`` and ``mrz`` are taken (and the roots are looked up).
    value : float or None
        The target's current value (None for ``parameters``).
    criterion_now : float
        Its variance now by the data's information (``parameters``: log det).
    goal : float or None
        The variance at the requested width (None when none was requested).
    ranking : tuple of Scored
        The admissible candidates, best first.
    refused : tuple of Scored
        The refused ones, best first (those never planned last), each with why.
    """

    target: Target
    target_alpha: float
    value: float | None
    criterion_now: float
    goal: float | None
    ranking: tuple[Scored, ...]
    refused: tuple[Scored, ...]

    def __post_init__(self) -> None:
        if self.target not in TARGETS:
            raise ValueError(f"unknown target {self.target!r}; known: {', '.join(TARGETS)}")
        if any(s.refused is not None for s in self.ranking):
            raise ValueError("Design.ranking holds only admissible candidates")
        if any(s.refused is None for s in self.refused):
            raise ValueError("Design.refused: each says why")
        rates = [s.rate for s in self.ranking]
        if any(b > a for a, b in zip(rates, rates[1:], strict=False)):
            raise ValueError("Design.ranking must be best first")

    @property
    def proposal(self) -> Scored | None:
        """The best admissible candidate, or None when every one was refused."""
        return self.ranking[0] if self.ranking else None

    @property
    def informative(self) -> bool:
        """True when the proposal is expected to shrink the target: its rate finite and > 0."""
        best = self.proposal
        return best is not None and math.isfinite(best.rate) and best.rate > 0

    @property
    def best_refused(self) -> Scored | None:
        """A refused candidate that would have ranked above the proposal, or None."""
        if self.refused and self.refused[0].rate == self.refused[0].rate:  # not NaN
            best = self.refused[0]
            if self.proposal is None or best.rate > self.proposal.rate:
                return best
        return None


def _rate(target: str, before: float, after: float, goal: float | None, step_s: float) -> float:
    if not step_s > 0:
        return math.nan
    if target == "parameters":
        return (before - after) / step_s
    if not after > 0 or not math.isfinite(after):
        return -math.inf if after != 0 else math.inf
    # the goal clips the gain only while it lies ahead: when the linearised variance already
    # meets it but the fit's interval (inflated, checked) does not, every step would gain nothing
    floor = after if goal is None or goal >= before else max(after, goal)
    return (math.log(before) - math.log(floor)) / step_s


def design_next_step(
    prior: Prior,
    noise: NoiseModel,
    protocol: Protocol,
    candidates: CandidateSet,
    *,
    target: Target,
    target_alpha: float | None = None,
    width: float | None = None,
    max_step_s: float | None = None,
    outputs: Sequence[str] = ("tension", "position"),
) -> Design:
    """Rank the candidate steps by how fast each is expected to shrink the target's uncertainty.

    Parameters
    ----------
    prior : Prior
        The information of the data so far, at the current estimate.
    noise : NoiseModel
        Each output's noise level: a candidate's sigma is ``level(f) / (|U|
        sqrt(dwell))`` (the assumption stated in :mod:`.noise`).
    protocol : Protocol
        The protocol being run: its band, timing, amplitude schedule and limits.
    candidates : CandidateSet
    target : {"ideal_alpha", "lfp", "lfz", "mrz", "parameters"}
        The exact ideal gain, the exact root of the low-frequency pole, zero
        or mid-range zero (as :mod:`sysid_jms.fit.derived` defines them), or
        all free parameters (D-optimal).
    target_alpha : float, optional
        The alpha of ``lfz`` and ``mrz``; default the protocol's.
    width : float, optional
        The requested full width of the target's 95 % interval (its unit):
        a step is worth no more than reaching it.
    max_step_s : float, optional
        Refuse steps longer than this (the time budget left) [s].
    outputs : sequence of str, optional
        The outputs a step measures (those the noise model has).

    Returns
    -------
    Design

    Raises
    ------
    FitError
        If the target is unknown, or the model has no such root at the estimate.
    ProtocolError
        If the protocol's automatic settling cannot be planned (an undamped
        nominal model).
    """
    if target not in TARGETS:
        raise FitError(f"unknown target {target!r}; known: {', '.join(TARGETS)}")
    alpha_t = float(protocol.alpha if target_alpha is None else target_alpha)
    measured = [o for o in outputs if o in noise.outputs]
    if not measured:
        raise FitError(f"the noise model has none of the outputs {', '.join(outputs)}")
    grad = None
    value = None
    goal = None
    if target != "parameters":
        value, g_free, g_fixed = target_gradient(prior, target, alpha_t)
        grad = (g_free, g_fixed)
        if width is not None:
            goal = (width / (2 * Z95)) ** 2
    now = criterion(posterior(prior), target, grad)
    before = now if target == "parameters" else min(now, value**2 if value else math.inf)

    settle = settle_floor_s(protocol)
    planned: list[tuple[float, float, float, Candidate | None, str | None, Any]] = []
    for a in candidates.alpha:
        for f in candidates.frequency_hz:
            for t in candidates.dwell_s:
                cand, why, kind = plan_candidate(protocol, prior.values, f, t, a, settle_s=settle)
                if why is None and max_step_s is not None and cand.step_s > max_step_s:  # type: ignore[union-attr]
                    why = (
                        f"{f:.4g} Hz, alpha {a:g}, dwell {t:g} s: its {cand.step_s:.3g} s "  # type: ignore[union-attr]
                        f"would pass the time budget ({max_step_s:.3g} s left)"
                    )
                    kind = "budget"
                planned.append((f, t, a, cand, why, kind))

    scored = []
    for a in candidates.alpha:
        mine = [p for p in planned if p[2] == a and p[3] is not None]
        if not mine:
            continue
        freqs = np.array([p[3].frequency_hz for p in mine])  # type: ignore[union-attr]
        jac = frf_jacobian(prior.values, prior.columns, freqs, a, measured, prior.reference)
        for i, (f, t, _, cand, why, kind) in enumerate(mine):
            assert cand is not None
            sigma = {
                o: noise.sigma(o, [cand.frequency_hz], [cand.command_mps], [cand.dwell_s])
                for o in measured
            }
            rows = whitened_rows({o: jac[o][i : i + 1] for o in measured}, sigma)
            after = criterion(posterior(prior, rows), target, grad)
            rate = _rate(target, before, after, goal, cand.step_s)
            scored.append(Scored(f, t, a, cand, after, rate, why, kind))
    scored += [
        Scored(f, t, a, None, math.nan, math.nan, why, kind)
        for f, t, a, c, why, kind in planned
        if c is None
    ]

    def key(s: Scored) -> float:
        return -s.rate if s.rate == s.rate else math.inf

    ranking = tuple(sorted((s for s in scored if s.refused is None), key=key))
    refused = tuple(sorted((s for s in scored if s.refused is not None), key=key))
    return Design(target, alpha_t, value, now, goal, ranking, refused)  # type: ignore[arg-type]
