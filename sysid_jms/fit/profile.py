"""Profile-likelihood intervals where a Wald interval is not to be trusted.

For one parameter, the profile is the chi-square minimised over all the
others with it held at ``x``. The 95 % interval is where that rises by
``3.84 * max(1, reduced chi-square)`` above the minimum. It is found on the
signed root ``r(x) = sign(x - x_hat) sqrt(delta chi-square)``, which is
close to linear in ``x`` (exactly so for a linear model), by secant steps from
the Wald ends: two to four refits per side. Where the lower end would pass
the parameter's bound of 0 and the profile there is still inside, the
interval ends at the bound and the parameter is reported at it. Where the
profile never rises far enough within 20 Wald standard errors, that side is
open (``None``): the data do not bound it.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass

__all__ = ["Profile", "profile_interval"]

_CHI2_95 = 3.841458820694124
_MAX_STEPS = 6
_FAR_SE = 20.0


@dataclass(frozen=True)
class Profile:
    """A profile-likelihood 95 % interval.

    Attributes
    ----------
    low, high : float or None
        Its ends; ``None`` where the profile does not close.
    hit_bound : bool
        The lower end is the parameter's bound.
    refits : int
        Constrained refits it took.
    """

    low: float | None
    high: float | None
    hit_bound: bool
    refits: int

    @property
    def closed(self) -> bool:
        """Both ends found (the bound counts as an end)."""
        return self.low is not None and self.high is not None


def profile_interval(
    rise: Callable[[float], float],
    value: float,
    stderr: float,
    *,
    lower: float = 0.0,
    inflate: float = 1.0,
) -> Profile:
    """Profile 95 % interval of one parameter.

    Parameters
    ----------
    rise : callable
        ``rise(x)``: chi-square minimised over the other parameters with this
        one held at ``x``, less the unconstrained minimum (>= 0).
    value, stderr : float
        The estimate and its Wald standard error (finite, > 0).
    lower : float
        The parameter's lower bound.
    inflate : float
        ``max(1, reduced chi-square)``: the threshold's scale.
    """
    target = math.sqrt(_CHI2_95 * inflate)
    refits = 0

    def root(x: float) -> float:
        nonlocal refits
        refits += 1
        return math.sqrt(max(rise(x), 0.0))

    def side(sign: float) -> tuple[float | None, bool]:
        limit = value + sign * _FAR_SE * stderr
        x0, r0 = value, 0.0
        x1 = value + sign * target * stderr
        hit = False
        if sign < 0 and x1 <= lower:
            x1, hit = lower, True
        for _ in range(_MAX_STEPS):
            r1 = root(x1)
            if hit and r1 < target:
                return lower, True
            if abs(r1 - target) <= 0.02 * target:
                return x1, False
            if sign * (r1 - r0) / (x1 - x0) <= 1e-12:  # flat (not rising outwards): step out
                x2 = x0 + 2.0 * (x1 - x0)
            else:
                x2 = x1 + (target - r1) * (x1 - x0) / (r1 - r0)
            if sign * (x2 - value) <= 0:  # a secant back across the estimate: halve instead
                x2 = value + 0.5 * (x1 - value)
            x0, r0 = x1, r1
            if sign < 0 and x2 <= lower:
                x2, hit = lower, True
            else:
                hit = False
            if sign * (x2 - limit) > 0:
                return None, False
            x1 = x2
        return (x1, False) if abs(root(x1) - target) <= 0.1 * target else (None, False)

    low, hit = side(-1.0)
    high, _ = side(+1.0)
    return Profile(low, high, hit, refits)
