"""When to stop a sequential experiment: the target's interval is narrow enough, or time is up.

The rule reads the *fit's* interval (:meth:`~sysid_jms.fit.records.Quantity.interval95`
of the target, determined only), never the design's prediction: the fit's
also holds its nonlinear checks (profiles, blind probes) and its
goodness-of-fit inflation.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Literal, get_args

from ...exceptions import FitError
from ..records import Quantity
from ..result import FitResult

__all__ = [
    "StopDecision",
    "StopReason",
    "StopRule",
    "should_stop",
    "target_quantity",
    "target_width",
]

StopReason = Literal["width", "budget", "refused", "uninformative", "error", "continue"]


@dataclass(frozen=True)
class StopRule:
    """Stop when the target's 95 % interval is narrower than ``width``, or at ``budget_s``.

    Attributes
    ----------
    width : float or None
        Full width of the 95 % interval [the target's unit]; for the
        ``parameters`` target, the largest relative width (interval width
        over value) of any free parameter.
    budget_s : float or None
        Rig time allowed, coarse sweep included [s].
    """

    width: float | None = None
    budget_s: float | None = None

    def __post_init__(self) -> None:
        if self.width is None and self.budget_s is None:
            raise FitError("StopRule: give a width, a time budget, or both")
        for name in ("width", "budget_s"):
            v = getattr(self, name)
            if v is not None and not (math.isfinite(v) and v > 0):
                raise FitError(f"StopRule.{name} must be finite and > 0, got {v!r}")


@dataclass(frozen=True)
class StopDecision:
    """Whether to stop, and why.

    Attributes
    ----------
    stop : bool
    reason : {"width", "budget", "refused", "uninformative", "error", "continue"}
        Set by the loop: ``refused``, every candidate step was refused;
        ``uninformative``, no admissible step is expected to shrink the
        target's variance; ``error``, a step or a fit failed (the rig stopped
        it, or the data could not be fitted).
    width : float or None
        The target's current 95 % interval width (None: not determined).
    elapsed_s : float
        Rig time used so far [s].
    message : str
        One plain sentence saying which and why.
    """

    stop: bool
    reason: StopReason
    width: float | None
    elapsed_s: float
    message: str

    def __post_init__(self) -> None:
        if self.reason not in get_args(StopReason):
            raise ValueError(f"unknown stop reason {self.reason!r}")
        if self.stop != (self.reason != "continue"):
            raise ValueError("StopDecision: stop exactly when the reason is not continue")


def target_quantity(result: FitResult, target: str, alpha: float) -> Quantity | None:
    """Return the fit's record of a scalar target (None where the fit has none at that alpha).

    ``lfp`` does not depend on alpha: any alpha of the fit will do when
    ``alpha`` has none.
    """
    if target == "ideal_alpha":
        return result.ideal_gain
    dyn = result.derived.at(alpha)
    if dyn is None and target == "lfp" and result.derived.alphas:
        dyn = result.derived.alphas[0]
    if dyn is None or target not in dyn.exact_roots:
        return None
    return dyn.exact_roots[target].frequency_hz


def target_width(result: FitResult, target: str, alpha: float) -> float | None:
    """Return the full width of the target's 95 % interval in the fit, or None if undetermined.

    ``parameters``: the largest relative width of any free parameter's ``ci95``.
    """
    if target == "parameters":
        worst = 0.0
        for p in result.parameters.values():
            if not p.vary:
                continue
            lo, hi = p.ci95
            if not p.determined or lo is None or hi is None or p.value == 0:
                return None
            worst = max(worst, (hi - lo) / abs(p.value))
        return worst
    q = target_quantity(result, target, alpha)
    ci = None if q is None else q.interval95()
    return None if ci is None else ci[1] - ci[0]


def should_stop(
    rule: StopRule,
    result: FitResult,
    *,
    target: str,
    target_alpha: float,
    elapsed_s: float,
    next_step_s: float | None = None,
) -> StopDecision:
    """Say whether to stop: at the requested width, at the budget, or continue.

    Parameters
    ----------
    rule : StopRule
    result : FitResult
        The fit of every step so far.
    target : str
        ``ideal_alpha``, ``lfp``, ``lfz``, ``mrz`` or ``parameters``.
    target_alpha : float
        Where ``lfz`` and ``mrz`` are taken.
    elapsed_s : float
        Rig time used so far [s].
    next_step_s : float, optional
        The rig time of the step that would come next: the budget stops the
        run before a step that would pass it.

    Returns
    -------
    StopDecision
    """
    width = target_width(result, target, target_alpha)
    shown = "not determined" if width is None else f"{width:.4g}"
    if rule.width is not None and width is not None and width <= rule.width:
        return StopDecision(
            True,
            "width",
            width,
            elapsed_s,
            f"{target}'s 95 % interval is {width:.4g} wide, within the requested {rule.width:.4g}, "
            f"after {elapsed_s:.1f} s",
        )
    if rule.budget_s is not None:
        if elapsed_s >= rule.budget_s:
            return StopDecision(
                True,
                "budget",
                width,
                elapsed_s,
                f"the time budget of {rule.budget_s:.1f} s is spent ({elapsed_s:.1f} s); "
                f"{target}'s 95 % interval width is {shown}",
            )
        if next_step_s is not None and elapsed_s + next_step_s > rule.budget_s:
            return StopDecision(
                True,
                "budget",
                width,
                elapsed_s,
                f"the next step ({next_step_s:.1f} s) would pass the time budget of "
                f"{rule.budget_s:.1f} s ({elapsed_s:.1f} s used); {target}'s 95 % interval "
                f"width is {shown}",
            )
    goal = "" if rule.width is None else f", requested {rule.width:.4g}"
    return StopDecision(
        False,
        "continue",
        width,
        elapsed_s,
        f"{target}'s 95 % interval width is {shown}{goal}; {elapsed_s:.1f} s used",
    )
