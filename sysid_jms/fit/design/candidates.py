"""Candidate steps: the set to choose from, each planned as the rig would play it, and checked.

A candidate is a frequency (in the protocol's band), a dwell (the
measurement window: at least the protocol's ``measure_min_s`` and ``measure_cycles`` periods,
rounded up to whole periods) and an alpha. It is planned
as a one-step protocol derived from the protocol being run: its timing
(ramps, settling, including the automatic settling of the nominal model),
its ``[limits]``, and a command amplitude from its ``[amplitude]`` schedule
taken through the *current fit* (``tension`` mode: the target tension over
the fitted tension gain, capped at ``max_command_mps``), so the step aims at
the target tension on this specimen. The plan is checked as every sweep is
(:func:`~sysid_jms.excitation.build_sequence`: actuator velocity with the
ramp's slope, displacement, and the nominal model's tension), and the
fitted model's tension is checked against ``[limits]`` as well: a step is
proposed only if both models keep it inside them.
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Literal

import numpy as np

from ...exceptions import FitError, ProtocolError
from ...excitation import Protocol, StepSequence, build_sequence
from ...excitation import settle_floor_s as nominal_settle_floor_s
from ...excitation.protocol import MAX_ALPHA, Amplitude, FrequencyGrid, Limits
from ...model import Parameters, frequency_response
from .noise import scheduled_command

__all__ = [
    "Candidate",
    "CandidateSet",
    "RefusalKind",
    "plan_candidate",
    "plan_step",
    "settle_floor_s",
]

#: What refused a candidate: the protocol's band, a limit, or the time budget left.
RefusalKind = Literal["band", "limit", "budget"]
#: Longest dwell a candidate may ask for [s] (the protocol's bound of a measurement window).
MAX_DWELL_S = 600.0
_RELAXED = Limits(1e300, 1e-300, 1e300, 1e300)


@dataclass(frozen=True)
class CandidateSet:
    """The steps to choose from: every combination of frequency, dwell and alpha.

    Attributes
    ----------
    frequency_hz : tuple of float
        Requested frequencies [Hz]; outside the protocol's band they are refused.
    dwell_s : tuple of float
        Measurement windows [s], each in (0, 600].
    alpha : tuple of float
        Decoupling gains, each in [0, 5]; one value when alpha may not change.
    """

    frequency_hz: tuple[float, ...]
    dwell_s: tuple[float, ...]
    alpha: tuple[float, ...]

    def __post_init__(self) -> None:
        for name, lo, hi, closed in (
            ("frequency_hz", 0.0, math.inf, False),
            ("dwell_s", 0.0, MAX_DWELL_S, False),
            ("alpha", 0.0, MAX_ALPHA, True),  # alpha 0 (dedicated control) is a gain
        ):
            raw = getattr(self, name)
            values = tuple(float(v) for v in raw)
            if not values:
                raise FitError(f"CandidateSet.{name}: at least one value")
            bad = [
                v
                for v in values
                if not (math.isfinite(v) and (lo <= v if closed else lo < v) and v <= hi)
            ]
            if bad:
                interval = f"{'[' if closed else '('}{lo:g}, {hi:g}]"
                raise FitError(f"CandidateSet.{name}: {bad[0]!r} is outside {interval}")
            object.__setattr__(self, name, tuple(dict.fromkeys(values)))

    @classmethod
    def for_protocol(
        cls,
        protocol: Protocol,
        *,
        count: int = 32,
        dwell_s: Sequence[float] = (1.0, 2.0, 4.0, 8.0),
        alpha: Sequence[float] | None = None,
    ) -> CandidateSet:
        """Return ``count`` log-spaced frequencies over the protocol's band, with these dwells.

        ``alpha`` None keeps the protocol's own (alpha may not change).
        """
        f = np.geomspace(protocol.frequencies.start_hz, protocol.frequencies.stop_hz, count)
        return cls(
            tuple(f.tolist()), tuple(dwell_s), (protocol.alpha,) if alpha is None else tuple(alpha)
        )

    def __len__(self) -> int:
        return len(self.frequency_hz) * len(self.dwell_s) * len(self.alpha)


@dataclass(frozen=True)
class Candidate:
    """One candidate step as planned.

    Attributes
    ----------
    requested_hz : float
        The frequency asked for [Hz].
    frequency_hz : float
        The frequency the plan plays (snapped to the window) [Hz].
    alpha : float
    dwell_s : float
        Measurement window [s], whole periods.
    command_mps : float
        Antagonist velocity-command amplitude [m/s].
    tension_n : float
        Measured-tension amplitude the current fit predicts [N].
    step_s : float
        Rig time of the step: ramps, settling and measurement [s] (NaN when
        it could not be planned at all).
    capped : bool
        The schedule's command was capped at ``max_command_mps``.
    """

    requested_hz: float
    frequency_hz: float
    alpha: float
    dwell_s: float
    command_mps: float
    tension_n: float
    step_s: float
    capped: bool = False


def plan_step(
    protocol: Protocol,
    model: Parameters,
    frequency_hz: float,
    dwell_s: float,
    alpha: float,
    *,
    limits: Limits | None = None,
    settle_floor_s: float | None = None,
) -> StepSequence:
    """Plan one step as a one-step sweep of ``protocol`` (its timing, limits, nominal model).

    The amplitude follows the protocol's schedule through ``model`` (the
    current fit); the measurement window is ``dwell_s``, at least the
    protocol's ``measure_min_s`` and ``measure_cycles`` periods, rounded up
    to whole periods.
    ``settle_floor_s`` (from :func:`settle_floor_s`) saves finding the
    nominal model's slowest decay again for every candidate.

    Raises
    ------
    ProtocolError
        If the plan breaks a limit (the message names it), as
        :func:`~sysid_jms.excitation.build_sequence` does.
    """
    f = float(frequency_hz)
    # at least the protocol's measure_cycles: a window of one or two periods can come out of
    # the estimator's steady-state test too short to estimate from
    # and at least the protocol's measure_min_s: a dwell below it is not the protocol's
    timing0 = protocol.timing
    periods = max(dwell_s, timing0.measure_min_s) * f
    periods = max(periods, timing0.measure_cycles)
    window = max(1, math.ceil(periods - 1e-9)) / f
    command = float(scheduled_command(protocol, [f], alpha, model)[0])
    timing = dataclasses.replace(protocol.timing, measure_cycles=1.0, measure_min_s=window)
    if settle_floor_s is not None and timing.settle_auto:
        settle = max(timing.settle_min_s, settle_floor_s)
        timing = dataclasses.replace(timing, settle_auto=False, settle_min_s=settle)
    one = dataclasses.replace(
        protocol,
        alpha=float(alpha),
        frequencies=FrequencyGrid("list", f, f, 1, (f,), protocol.frequencies.snap),
        timing=timing,
        amplitude=Amplitude("command", command, None, None),
        limits=limits or protocol.limits,
    )
    return build_sequence(one)


def settle_floor_s(protocol: Protocol) -> float | None:
    """Return the automatic settling time of the protocol's nominal model [s], or None if off.

    Raises
    ------
    ProtocolError
        If the nominal model is undamped, or decays too slowly for a step.
    """
    return nominal_settle_floor_s(protocol) if protocol.timing.settle_auto else None


def _capped(protocol: Protocol, model: Parameters, f: float, alpha: float) -> bool:
    amp = protocol.amplitude
    if amp.mode != "tension" or amp.max_command_mps is None:
        return False
    gain = abs(frequency_response(model, [f], alpha=alpha).tension[0])
    return float(amp.tension_n) / gain > amp.max_command_mps  # type: ignore[arg-type]


def plan_candidate(
    protocol: Protocol,
    model: Parameters,
    frequency_hz: float,
    dwell_s: float,
    alpha: float,
    *,
    settle_s: float | None = None,
) -> tuple[Candidate | None, str | None, RefusalKind | None]:
    """Plan a candidate and check it: (candidate, None, None), or with why and what refused it.

    A refused candidate is still planned without limits where it can be (so
    its value can be shown beside the step proposed instead).
    """
    f, a = float(frequency_hz), float(alpha)
    band = protocol.frequencies
    where = f"{f:.4g} Hz, alpha {a:g}, dwell {dwell_s:g} s"
    reason, kind = None, None
    if not band.start_hz * (1 - 1e-9) <= f <= band.stop_hz * (1 + 1e-9):
        reason = f"{where}: outside the protocol's band {band.start_hz:g}-{band.stop_hz:g} Hz"
        kind = "band"
    try:
        seq = plan_step(protocol, model, f, dwell_s, a, settle_floor_s=settle_s)
    except ProtocolError as exc:
        if reason is None:
            reason, kind = f"{where}: {exc}", "limit"
        try:
            seq = plan_step(
                protocol, model, f, dwell_s, a, limits=_RELAXED, settle_floor_s=settle_s
            )
        except ProtocolError:
            return None, reason, kind
    step = seq.steps[0]
    gain = abs(frequency_response(model, [step.frequency_hz], alpha=a).tension[0])
    tension = step.amplitude_mps * gain
    lim = protocol.limits
    if reason is None and protocol.pretension_n + tension > lim.max_tension_n:
        kind = "limit"
        reason = (
            f"{where}: the current fit predicts tension {protocol.pretension_n + tension:.4g} N, "
            f"above [limits].max_tension_n {lim.max_tension_n:g} N"
        )
    if reason is None and protocol.pretension_n - tension < lim.min_tension_n:
        kind = "limit"
        reason = (
            f"{where}: the current fit predicts tension {protocol.pretension_n - tension:.4g} N, "
            f"below the slack margin [limits].min_tension_n {lim.min_tension_n:g} N"
        )
    cand = Candidate(
        requested_hz=f,
        frequency_hz=step.frequency_hz,
        alpha=a,
        dwell_s=step.n_measure / seq.sample_rate_hz,
        command_mps=step.amplitude_mps,
        tension_n=tension,
        step_s=seq.total_duration_s,
        capped=_capped(protocol, model, f, a),
    )
    return cand, reason, kind  # type: ignore[return-value]
