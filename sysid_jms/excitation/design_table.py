"""A protocol's ``[design]`` table: run a sequential experiment design instead of the sweep.

With ``[design]``, ``sysid-jms run`` does not play the protocol's frequency
grid step by step: it plays a short coarse sweep, then chooses each next step
(frequency, dwell and, when allowed, alpha) to shrink the 95 % interval of a
target, until the interval is as narrow as ``width`` or ``budget_s`` of rig
time is spent (docs/design.md, docs/protocols.md). The protocol's band,
timing, amplitude schedule, limits and nominal model still apply to every step.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any, Literal

from .._json import describe
from ..exceptions import ProtocolError

__all__ = ["DESIGN_TARGETS", "DesignSpec", "parse_design"]

#: What a design may aim at (docs/design.md, "Targets").
DESIGN_TARGETS = ("ideal_alpha", "lfp", "lfz", "mrz", "parameters")
#: The longest time budget of a designed experiment [s] (the longest sweep's).
_MAX_BUDGET_S = 43_200.0
_MAX_LIST = 64


@dataclass(frozen=True)
class DesignSpec:
    """The sequential design a protocol asks for.

    Attributes
    ----------
    target : {"ideal_alpha", "lfp", "lfz", "mrz", "parameters"}
    width : float or None
        Stop once the target's 95 % interval is at most this wide (its unit;
        for ``parameters`` the largest relative width).
    budget_s : float or None
        Stop before a step would pass this much rig time [s], coarse sweep included.
    target_alpha : float or None
        Where ``lfz`` and ``mrz`` are taken; None: the protocol's alpha.
    alphas : tuple of float
        The alphas a step may use: the protocol's alone, unless
        ``allow_alpha_change``.
    allow_alpha_change : bool
    coarse_count : int
        Steps of the coarse sweep (log-spaced over the band, cycling through ``alphas``).
    coarse_dwell_s : float or None
        Their measurement window [s]; None: the protocol's ``measure_min_s`` (at least 0.5 s).
    candidates : int
        Candidate frequencies, log-spaced over the band.
    dwell_s : tuple of float
        Candidate measurement windows [s].
    max_steps : int
        A bound on the steps, the coarse sweep's included.
    """

    target: Literal["ideal_alpha", "lfp", "lfz", "mrz", "parameters"]
    width: float | None
    budget_s: float | None
    target_alpha: float | None
    alphas: tuple[float, ...]
    allow_alpha_change: bool
    coarse_count: int = 6
    coarse_dwell_s: float | None = None
    candidates: int = 32
    dwell_s: tuple[float, ...] = (1.0, 2.0, 4.0, 8.0)
    max_steps: int = 200

    def __post_init__(self) -> None:
        if self.target not in DESIGN_TARGETS:
            raise ProtocolError(f"[design].target must be one of {', '.join(DESIGN_TARGETS)}")
        if self.width is None and self.budget_s is None:
            raise ProtocolError("[design] needs width, budget_s or both: when to stop")
        if not self.alphas:
            raise ProtocolError("[design].alphas must name at least one alpha")


def _numbers(
    sec: Any, key: str, *, maximum: float, above: float | None = None, minimum: float | None = None
) -> tuple[float, ...] | None:
    """Read a list of numbers, each > ``above`` (or >= ``minimum``) and <= ``maximum``."""
    raw = sec.get(key, None)
    if raw is None:
        return None
    name = sec.key(key)
    if not isinstance(raw, list) or not raw or len(raw) > _MAX_LIST:
        raise ProtocolError(f"{name} must be a list of 1 to {_MAX_LIST} numbers")
    out = []
    for i, v in enumerate(raw):
        if isinstance(v, bool) or not isinstance(v, (int, float)):
            raise ProtocolError(f"{name}[{i}] must be a number, got {describe(v)}")
        if isinstance(v, float) and not math.isfinite(v):
            raise ProtocolError(f"{name}[{i}] must be finite, got {describe(v)}")
        low_ok = v >= minimum if minimum is not None else above is None or v > above
        if not (low_ok and v <= maximum):
            low = f">= {minimum:g}" if minimum is not None else f"> {above:g}"
            raise ProtocolError(f"{name}[{i}] must be {low} and <= {maximum:g}, got {describe(v)}")
        out.append(float(v) + 0.0)  # -0.0 is 0
    if len(set(out)) != len(out):
        raise ProtocolError(f"{name} repeats a value")
    return tuple(out)


def parse_design(
    sec: Any, *, alpha: float, max_alpha: float, max_dwell_s: float, adaptive: bool
) -> DesignSpec:
    """Read a protocol's ``[design]`` table (``sec``, the protocol reader's section).

    Raises
    ------
    ProtocolError
        One line naming the key, for a bad or missing value, alphas without
        ``allow_alpha_change``, or an adaptive dwell in the same protocol.
    """
    if adaptive:
        raise ProtocolError(
            "[design] chooses each step's dwell itself: remove [timing].target_sigma_rel, "
            "max_dwell_s and chunk_periods"
        )
    target = sec.choice("target", DESIGN_TARGETS)
    width = sec.number("width", None, above=0.0, maximum=1e6)
    budget = sec.number("budget_s", None, above=0.0, maximum=_MAX_BUDGET_S)
    if width is None and budget is None:
        raise ProtocolError("[design] needs width, budget_s or both: when to stop")
    allow = sec.boolean("allow_alpha_change", False)
    alphas = _numbers(sec, "alphas", minimum=0.0, maximum=max_alpha)
    if alphas is not None and not allow:
        raise ProtocolError(
            "[design].alphas needs allow_alpha_change = true: a protocol's limits were "
            "chosen for its own alpha"
        )
    if allow and alphas is None:
        raise ProtocolError("[design].allow_alpha_change = true needs [design].alphas")
    spec = DesignSpec(
        target=target,
        width=width,
        budget_s=budget,
        target_alpha=sec.number("target_alpha", None, minimum=0.0, maximum=max_alpha),
        alphas=alphas or (float(alpha),),
        allow_alpha_change=allow,
        # each coarse step gives two complex points (tension, position): four real numbers;
        # fewer than 4 steps left the nine default free parameters undetermined or absurd
        coarse_count=sec.number("coarse_count", 6, minimum=4, maximum=64, integer=True),
        coarse_dwell_s=sec.number("coarse_dwell_s", None, above=0.0, maximum=max_dwell_s),
        candidates=sec.number("candidates", 32, minimum=2, maximum=256, integer=True),
        dwell_s=_numbers(sec, "dwell_s", above=0.0, maximum=max_dwell_s) or (1.0, 2.0, 4.0, 8.0),
        max_steps=sec.number("max_steps", 200, minimum=2, maximum=1000, integer=True),
    )
    if spec.coarse_count >= spec.max_steps:
        raise ProtocolError("[design].coarse_count must be below max_steps")
    sec.done()
    return spec
