"""Exact poles and zeros of the AA model, and the paper's approximations.

Exact roots come from the characteristic polynomial (8) and the numerators of
(9)-(11), expanded in a frequency-scaled variable only to seed the search,
then polished by Newton steps on the factored (unexpanded) expressions, so
each root is accurate to near machine precision despite the stiff load cell.
The approximations are eqs. (14), (15), (21) and the decoupling gain of (23).
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any, Literal

import numpy as np
from numpy.polynomial import polynomial as npoly

from .parameters import Parameters
from .response import OUTPUTS, Output, _check_alpha, transfer_parts

__all__ = [
    "PoleZeroAnalysis",
    "Root",
    "analyse",
    "approximations",
    "ideal_alpha",
    "poles",
    "zeros",
]

_TWO_PI = 2.0 * math.pi


@dataclass(frozen=True)
class Root:
    """One pole or zero: a conjugate pair, or a single real root.

    Attributes
    ----------
    frequency_hz : float
        Natural frequency |s| / 2 pi [Hz].
    damping_ratio : float
        -Re(s) / |s|; negative for a right-half-plane root, +-1 for a real root.
    kind : {"pair", "real"}
        A complex-conjugate pair (given by its upper member), or a real root.
    """

    frequency_hz: float
    damping_ratio: float
    kind: Literal["pair", "real"]

    @property
    def s(self) -> complex:
        """The root in the Laplace plane [rad/s] (upper member of a pair)."""
        w = _TWO_PI * self.frequency_hz
        z = self.damping_ratio
        return complex(-z * w, w * math.sqrt(max(0.0, 1.0 - z * z)))

    def to_dict(self) -> dict[str, Any]:
        """Return ``{"frequency_hz", "damping_ratio", "kind"}``."""
        return {
            "frequency_hz": self.frequency_hz,
            "damping_ratio": self.damping_ratio,
            "kind": self.kind,
        }


def _reference_omega(p: Parameters) -> float:
    return math.sqrt((p.k_ant + p.k_ag + p.k_theta) / p.m_el)


class _Series:
    """A polynomial as ascending coefficients, with only the arithmetic transfer_parts uses.

    numpy's ``Polynomial`` checks domains and windows on every operation; the
    fit's derived quantities expand the model some thousand times, so this
    plain version makes them about ten times faster.
    """

    __slots__ = ("c",)
    __array_ufunc__ = None  # a float on the left defers to the methods below

    def __init__(self, c: Any) -> None:
        self.c = np.asarray(c, dtype=float)

    @staticmethod
    def _of(other: Any) -> np.ndarray:
        return other.c if isinstance(other, _Series) else np.array([float(other)])

    def __add__(self, other: Any) -> _Series:
        return _Series(npoly.polyadd(self.c, self._of(other)))

    __radd__ = __add__

    def __sub__(self, other: Any) -> _Series:
        return _Series(npoly.polysub(self.c, self._of(other)))

    def __rsub__(self, other: Any) -> _Series:
        return _Series(npoly.polysub(self._of(other), self.c))

    def __mul__(self, other: Any) -> _Series:
        if isinstance(other, _Series):
            return _Series(np.convolve(self.c, other.c))
        return _Series(self.c * float(other))

    __rmul__ = __mul__

    def __pow__(self, n: int) -> _Series:
        out = _Series([1.0])
        for _ in range(int(n)):
            out = out * self
        return out


def _polished_roots(expression: Callable[[Any], Any], omega_ref: float) -> tuple[Root, ...]:
    """Roots of ``expression(s)``: seeded from its scaled expansion, polished on it unexpanded."""
    coef = np.asarray(expression(_Series([0.0, omega_ref])).c, dtype=float)
    # a leading coefficient below 1e-20 of the largest stands for roots beyond
    # 1e20 times the elbow's frequency (a damping of 1e-306): none
    big = float(np.max(np.abs(coef))) if coef.size else 0.0
    while coef.size and abs(coef[-1]) <= 1e-20 * big:
        coef = coef[:-1]
    if coef.size < 2:
        return ()
    deriv = npoly.polyder(coef)
    out: list[Root] = []
    for seed in npoly.polyroots(coef):
        if seed.imag < 0.0:
            continue  # the upper member stands for the pair
        s = complex(seed) * omega_ref
        for _ in range(8):
            slope = complex(npoly.polyval(s / omega_ref, deriv)) / omega_ref
            if slope == 0.0:
                break
            step = complex(expression(s)) / slope
            s -= step
            if abs(step) <= 1e-15 * abs(s):
                break
        magnitude = abs(s)
        if abs(s.imag) <= 1e-7 * magnitude:
            kind: Literal["pair", "real"] = "real"
            zeta = -math.copysign(1.0, s.real)
        else:
            kind = "pair"
            zeta = -s.real / magnitude
            if abs(zeta) < 1e-12:
                zeta = 0.0
        out.append(Root(magnitude / _TWO_PI, zeta, kind))
    return tuple(sorted(out, key=lambda r: (r.frequency_hz, r.damping_ratio)))


def poles(params: Parameters) -> tuple[Root, ...]:
    """Exact poles: the roots of the characteristic polynomial (8), with damping.

    The integrator of the velocity input (s = 0) is not a root of Delta and is
    left out. Poles do not depend on alpha.

    Parameters
    ----------
    params : Parameters
        Physical parameters (SI).

    Returns
    -------
    tuple of Root
        Sorted by frequency: the low-frequency pole pair, then the load-cell pair.
    """
    return _polished_roots(
        lambda s: transfer_parts(params, s, 0.0)["delta"], _reference_omega(params)
    )


def zeros(params: Parameters, output: Output, *, alpha: float) -> tuple[Root, ...]:
    """Exact zeros of the transfer function from U_F to ``output``.

    Parameters
    ----------
    params : Parameters
        Physical parameters (SI).
    output : {"tension", "applied", "position"}
        Measured tension (9), applied tension (10) or position (11).
    alpha : float
        Decoupling gain.

    Returns
    -------
    tuple of Root
        Sorted by frequency; empty when the numerator is constant.
    """
    if output not in OUTPUTS:
        raise ValueError(f"unknown output {output!r}; known: {', '.join(OUTPUTS)}")
    alpha = _check_alpha(alpha)
    return _polished_roots(
        lambda s: transfer_parts(params, s, alpha)[output], _reference_omega(params)
    )


def approximations(params: Parameters, *, alpha: float) -> dict[str, float]:
    """Return the paper's closed-form approximations of the dominant dynamics [Hz].

    Returns
    -------
    dict
        ``lfp``: low-frequency pole, eq. (14); ``lfz``: low-frequency zero,
        eq. (15); ``mrz``: mid-range zero of the measured tension, eq. (21).
    """
    p = params
    alpha = _check_alpha(alpha)
    lfz_stiffness = (1.0 + alpha) * p.k_ag + p.k_theta
    return {
        "lfp": math.sqrt((p.k_ant + p.k_ag + p.k_theta) / p.m_el) / _TWO_PI,
        "lfz": math.sqrt(lfz_stiffness / p.m_el) / _TWO_PI if lfz_stiffness > 0 else math.nan,
        "mrz": math.sqrt(p.k_ant / p.m_lc) / _TWO_PI,
    }


def ideal_alpha(params: Parameters) -> dict[str, float]:
    """Return the decoupling gain that removes the tension-to-position coupling at DC.

    Returns
    -------
    dict
        ``approx``: k_ant / k_ag from eq. (23); ``exact``: the alpha that makes
        the numerator of eq. (11) vanish at s = 0,
        ``k_lc k_ant / (k_ag (k_lc + k_ant))`` (damping does not enter at DC).
    """
    p = params
    return {
        "approx": p.k_ant / p.k_ag,
        "exact": p.k_lc * p.k_ant / (p.k_ag * (p.k_lc + p.k_ant)),
    }


@dataclass(frozen=True)
class PoleZeroAnalysis:
    """Exact poles and zeros at one alpha, the paper's approximations, and their errors.

    Attributes
    ----------
    alpha : float
        Decoupling gain analysed.
    parameters : Parameters
        The parameters analysed.
    poles : tuple of Root
        Roots of Delta (8).
    zeros : dict
        Output name -> tuple of Root.
    approx_hz : dict
        ``lfp``, ``lfz``, ``mrz`` from eqs. (14), (15), (21) [Hz].
    ideal_alpha : dict
        ``approx`` and ``exact`` decoupling gains.
    approx_errors : list of dict
        For each approximation and the output it describes: the nearest exact
        root, and the error ``approx - exact`` in Hz and % of exact.
    """

    alpha: float
    parameters: Parameters
    poles: tuple[Root, ...]
    zeros: dict[str, tuple[Root, ...]]
    approx_hz: dict[str, float]
    ideal_alpha: dict[str, float]
    approx_errors: list[dict[str, Any]] = field(default_factory=list)

    def to_dict(self) -> dict[str, Any]:
        """Return a plain-JSON-ready dict (the ``sysid-jms model --json`` shape)."""
        ia = self.ideal_alpha
        return {
            "alpha": self.alpha,
            "parameters": self.parameters.to_dict(),
            "poles": [r.to_dict() for r in self.poles],
            "zeros": {name: [r.to_dict() for r in roots] for name, roots in self.zeros.items()},
            "approx_hz": dict(self.approx_hz),
            "approx_errors": [dict(e) for e in self.approx_errors],
            "ideal_alpha": {
                "approx": ia["approx"],
                "exact": ia["exact"],
                "error_pct": 100.0 * (ia["approx"] - ia["exact"]) / ia["exact"],
            },
        }


# Which exact roots each approximation describes (paper, Section III).
_APPROX_TARGETS: tuple[tuple[str, str], ...] = (
    ("lfp", "poles"),
    ("lfz", "tension"),
    ("lfz", "applied"),
    ("mrz", "tension"),
)


def analyse(params: Parameters, *, alpha: float) -> PoleZeroAnalysis:
    """Full pole/zero analysis at one decoupling gain.

    Parameters
    ----------
    params : Parameters
        Physical parameters (SI).
    alpha : float
        Decoupling gain; 0 for dedicated control.

    Returns
    -------
    PoleZeroAnalysis

    Examples
    --------
    >>> from sysid_jms.model import preset
    >>> a = analyse(preset("table1"), alpha=0.0)
    >>> round(a.approx_hz["lfp"], 2)
    11.66
    """
    alpha = _check_alpha(alpha)
    pole_roots = poles(params)
    zero_roots = {name: zeros(params, name, alpha=alpha) for name in OUTPUTS}
    approx = approximations(params, alpha=alpha)
    errors: list[dict[str, Any]] = []
    for name, target in _APPROX_TARGETS:
        roots = pole_roots if target == "poles" else zero_roots[target]
        candidates = [r for r in roots if r.kind == "pair"]
        value = approx[name]
        if not candidates or not math.isfinite(value):
            continue
        nearest = min(candidates, key=lambda r: abs(math.log(r.frequency_hz / value)))
        errors.append(
            {
                "name": name,
                "of": target,
                "approx_hz": value,
                "exact_hz": nearest.frequency_hz,
                "error_hz": value - nearest.frequency_hz,
                "error_pct": 100.0 * (value - nearest.frequency_hz) / nearest.frequency_hz,
            }
        )
    return PoleZeroAnalysis(
        alpha=alpha,
        parameters=params,
        poles=pole_roots,
        zeros=zero_roots,
        approx_hz=approx,
        ideal_alpha=ideal_alpha(params),
        approx_errors=errors,
    )
