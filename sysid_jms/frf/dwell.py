"""The FRF-backed stopping rule of an adaptive dwell: stop a step once its sigma is small enough.

:func:`sigma_rule` builds the rule that :func:`sysid_jms.archive.record_sweep`
asks after each chunk of a step's measurement: it estimates the step's FRF
on the measurement window as it stands (:func:`~sysid_jms.frf.estimate_step`,
the steady-state test included), and says ``"target"`` once
``sigma / |H| <= target`` for every output the protocol's
``[timing].target_sigma_rel`` names; sigma is the estimator's own per-point
sigma (docs/frf.md), so the rule stops where a fixed dwell of that length
would have measured as precisely. A point flagged with one of
:data:`HOPELESS_FLAGS` (``clipped``, ``distorted``, ``nan``, ``slack``) on a
named output stops at once as ``"flagged"``: no dwell cures those, so
measuring on only costs time, and a point flagged so never counts as on
target (``nan``, missing samples, also means the estimator skipped its
steady-state test, so the window could never be found unsettled). A point
flagged ``unsettled`` or ``short`` (:data:`CURABLE_FLAGS`) measures on:
the steady-state test then starts the window later. :func:`dwell_rule_for`
builds the rule from a protocol (None for a fixed dwell).
"""

from __future__ import annotations

import math
from collections.abc import Mapping

from ..acquisition import Recording
from ..archive.sweep import DwellRule
from ..excitation import Protocol, Step
from .archive import MEASURED_OUTPUTS
from .estimator import EstimatorSettings, StepEstimate, estimate_step

__all__ = ["CURABLE_FLAGS", "HOPELESS_FLAGS", "dwell_rule_for", "relative_sigma", "sigma_rule"]

#: Flags that a longer dwell may clear: a point flagged so measures on, never on target.
CURABLE_FLAGS = ("short", "unsettled")
#: Flags that no dwell clears: a point flagged so stops at once (``"flagged"``), never on target.
HOPELESS_FLAGS = ("clipped", "distorted", "nan", "slack")


def relative_sigma(
    step: Step, recording: Recording, *, settings: EstimatorSettings | None = None
) -> tuple[dict[str, float], StepEstimate]:
    """Estimate a step's FRF on its measurement window so far; return ``sigma / |H|`` per output.

    Parameters
    ----------
    step : Step
        The step as it stands (``measure_start`` and ``n_measure``).
    recording : Recording
        Its samples from the step's start, through the window's end at least.
    settings : EstimatorSettings, optional

    Returns
    -------
    relative : dict
        Output name (``tension``, ``position``) -> ``sigma / |H|`` (inf where
        the estimate is not usable, or flagged with one of :data:`CURABLE_FLAGS`
        or :data:`HOPELESS_FLAGS`).
    estimate : StepEstimate
    """
    channels = recording.channels()
    end = min(step.measure_start + step.n_measure, recording.n_samples)
    estimate = estimate_step(
        channels["time_s"],
        channels["command_mps"],
        {name: channels[ch] for name, ch in MEASURED_OUTPUTS.items()},
        step.frequency_hz,
        planned=(step.measure_start, end),
        rig_flags=recording.flags,
        settings=settings,
    )
    return {name: _relative(estimate, name) for name in MEASURED_OUTPUTS}, estimate


def _relative(estimate: StepEstimate, name: str) -> float:
    if any(flag in CURABLE_FLAGS + HOPELESS_FLAGS for flag in estimate.flags.get(name, ())):
        return math.inf
    magnitude = abs(estimate.values[name])
    sigma = estimate.sigma[name]
    if not (math.isfinite(sigma) and magnitude > 0.0):
        return math.inf
    return sigma / magnitude


def sigma_rule(
    targets: Mapping[str, float], *, settings: EstimatorSettings | None = None
) -> DwellRule:
    """Return the rule that stops a step once ``sigma / |H| <= targets[name]`` for every name.

    A step whose estimate flags a named output with one of
    :data:`HOPELESS_FLAGS` stops at once as ``"flagged"``.

    Parameters
    ----------
    targets : mapping
        Output name (``tension``, ``position``) -> the relative sigma to reach, in (0, 1).
    settings : EstimatorSettings, optional
        The estimator's settings (as the archive's estimate will use them).

    Returns
    -------
    callable
        ``rule(step, recording) -> "target" | "flagged" | None``.

    Raises
    ------
    ValueError
        If a target names an unknown output or is not in (0, 1).
    """
    goal = dict(targets)
    if not goal:
        raise ValueError("sigma_rule: name at least one output")
    for name, value in goal.items():
        if name not in MEASURED_OUTPUTS:
            raise ValueError(
                f"sigma_rule: unknown output {name!r}; known: {', '.join(MEASURED_OUTPUTS)}"
            )
        if not 0.0 < float(value) < 1.0:
            raise ValueError(f"sigma_rule: the target of {name} must be in (0, 1), got {value!r}")

    def rule(step: Step, recording: Recording) -> str | None:
        relative, estimate = relative_sigma(step, recording, settings=settings)
        flags = {flag for name in goal for flag in estimate.flags.get(name, ())}
        if flags & set(HOPELESS_FLAGS):
            return "flagged"
        return "target" if all(relative[k] <= v for k, v in goal.items()) else None

    return rule


def dwell_rule_for(
    protocol: Protocol, *, settings: EstimatorSettings | None = None
) -> DwellRule | None:
    """Return the protocol's dwell rule (:func:`sigma_rule` of its targets); None if fixed."""
    target = protocol.timing.target_sigma_rel
    if target is None:
        return None
    return sigma_rule(dict(target), settings=settings)
