"""What the data determine: the Fisher information in a unit-free scale, bounds in view.

At the optimum, the Jacobian of the whitened residual is taken in units of
each parameter's *reference scale* (:func:`reference_scales`): its value,
but never less than a floor that means something physically (1 % of the
critical damping of its mode for a damping, 0.1 ms for the delay). A
parameter that ran to its bound of 0 is therefore measured in units of what
it could plausibly be, not in units of 1 N s/m, and the data's blind
directions show as such: the sum ``c_el + c_ag`` stays determined, and both
members are not (before, the Jacobian was scaled by ``|value|``; at 0 the
member's column shrank and its partner was silently conditioned on it).

Its singular values give the rank and condition; the covariance is the
pseudo-inverse, scaled by the reduced chi-square when that exceeds 1. A
parameter is *determined* when its relative standard error is below 50 %
and it is not *at its bound* (within one standard error of it, computed with
the parameter free). Fixed parameters with a stated tolerance enter as
*consider* parameters: the estimates' sensitivity to each fixed value times
its variance is added to the covariance (never scaled by the chi-square).
"""

from __future__ import annotations

import math
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np
from numpy.typing import NDArray

from .records import Combination, Identifiability

__all__ = [
    "NEAR_BOUND_SE",
    "UNDETERMINED_REL",
    "WALD_REL",
    "Information",
    "analyse",
    "at_bound",
    "blind_probes",
    "reference_scales",
    "report",
]

#: Relative standard error at or above which a quantity is "not determined".
UNDETERMINED_REL = 0.5
#: Relative standard error above which a Wald interval is checked by the profile likelihood.
WALD_REL = 0.1
#: Within this many standard errors of its bound, a parameter's Wald interval is not trusted.
NEAR_BOUND_SE = 3.0
#: Singular values below this fraction of the largest span the null space.
_NULL_SV = 1e-8
_DAMPING_FLOOR = 0.01  # of the critical damping of the parameter's mode
_STIFFNESS_FLOOR = 0.01  # of k_ag + k_ant + k_theta
_CHI2_95 = 3.841458820694124
#: Share of a determined quantity's variance that directions the data do not determine may hold.
_UNDETERMINED_SHARE = 0.25
_DELAY_FLOOR_S = 1e-4


def reference_scales(
    values: Mapping[str, float],
    names: Sequence[str],
    reference: Mapping[str, float] | None = None,
) -> NDArray[np.float64]:
    """Return the unit of each parameter for the unit-free analysis: ``|value|``, floored.

    The floors say what a parameter could plausibly be, so that one that ran
    to its bound is not measured in vanishing units: a tendon or joint
    stiffness, 1 % of ``k_ag + k_ant + k_theta``; a damping, 1 % of the
    critical damping of the mode it damps (the elbow mode for ``c_el`` and
    ``c_ag``, the antagonist's mode on the load cell for ``c_ant``, the load
    cell's own for ``c_lc``); the delay, 0.1 ms (3 degrees at 80 Hz); and any
    parameter, 10 % of its ``reference`` value (the start) when given.
    """
    v = values
    m_el, m_lc = max(v["m_el"], 1e-300), max(v["m_lc"], 1e-300)
    stiffness = max(v["k_ant"] + v["k_ag"] + v["k_theta"], 0.0)
    critical = {
        "c_el": 2 * math.sqrt(stiffness * m_el),
        "c_ag": 2 * math.sqrt(stiffness * m_el),
        "c_ant": 2 * math.sqrt(max(v["k_ant"], 0.0) * m_lc),
        "c_lc": 2 * math.sqrt(max(v["k_lc"], 0.0) * m_lc),
    }
    out = []
    for name in names:
        floor = 0.1 * abs(reference[name]) if reference and name in reference else 0.0
        if name in critical:
            floor = max(floor, _DAMPING_FLOOR * critical[name])
        elif name in ("k_ag", "k_ant", "k_theta"):
            floor = max(floor, _STIFFNESS_FLOOR * stiffness)
        elif name == "tau":
            floor = max(floor, _DELAY_FLOOR_S)
        out.append(max(abs(v[name]), floor, 1e-300))
    return np.array(out)


@dataclass(frozen=True)
class Information:
    """The Fisher information at the optimum, and what it says.

    Attributes
    ----------
    names : tuple of str
        Free parameters, in column order.
    scale : ndarray
        Reference scale of each (:func:`reference_scales`).
    vt, sv : ndarray
        Right singular vectors (rows) and singular values of the scaled Jacobian.
    u : ndarray
        Its left singular vectors (residuals x parameters): ``u[:, keep]`` spans
        what the fit's parameters can explain.
    inflate : float
        ``max(1, reduced chi-square)``: the factor on the data part of the covariance.
    consider : ndarray
        (n_free, n_considered) sensitivity ``d estimate / d fixed value`` [absolute].
    consider_var : ndarray
        Variance of each considered fixed value [unit^2].
    consider_names : tuple of str
    """

    names: tuple[str, ...]
    values: NDArray[np.float64]
    scale: NDArray[np.float64]
    vt: NDArray[np.float64]
    sv: NDArray[np.float64]
    inflate: float
    u: NDArray[np.float64] = field(default_factory=lambda: np.zeros((0, 0)))
    consider: NDArray[np.float64] = field(default_factory=lambda: np.zeros((0, 0)))
    consider_var: NDArray[np.float64] = field(default_factory=lambda: np.zeros(0))
    consider_names: tuple[str, ...] = ()

    @property
    def keep(self) -> NDArray[np.bool_]:
        """Singular directions the data see at all."""
        smax = float(self.sv[0]) if self.sv.size else 0.0
        return self.sv > smax * _NULL_SV

    @property
    def null(self) -> NDArray[np.float64]:
        """Rows: directions (scaled) the data do not determine at all."""
        return self.vt[~self.keep]

    @property
    def cov(self) -> NDArray[np.float64]:
        """Covariance of the free parameters [absolute]: the data part, plus the consider part."""
        k = self.keep
        cs = (self.vt[k].T / self.sv[k] ** 2) @ self.vt[k] * self.inflate
        cov = cs * np.outer(self.scale, self.scale)
        if self.consider_var.size:
            cov = cov + (self.consider * self.consider_var) @ self.consider.T
        return cov

    def assess(
        self, gradient: NDArray[np.float64], fixed_gradient: Any = None
    ) -> tuple[float, bool]:
        """Return the standard error of a quantity with this gradient, and whether it is determined.

        Along each direction the data determine (relative error below 50 %)
        the quantity's variance is the Wald one. Along each direction they do
        not, the quantity's change is taken for an excursion of the larger of
        100 % and that direction's Wald spread (a direction the data do not
        see at all: unbounded, unless the quantity does not change along it
        at all). The quantity is determined when those changes hold at most
        a quarter of its variance; the standard error returned includes them
        (inf where unbounded).

        Parameters
        ----------
        gradient : ndarray
            d quantity / d free parameter (absolute units).
        fixed_gradient : ndarray, optional
            d quantity / d considered fixed value, directly (its change through the
            estimates is added here).
        """
        g = np.asarray(gradient, dtype=float) * self.scale
        if not np.all(np.isfinite(g)):
            return math.nan, False
        proj = self.vt @ g
        spread = self.spread
        good = spread < UNDETERMINED_REL
        var_good = float(np.sum((proj[good] * spread[good]) ** 2))
        if self.consider_var.size:
            total = self.consider.T @ np.asarray(gradient, dtype=float)
            if fixed_gradient is not None:
                total = total + np.asarray(fixed_gradient, dtype=float)
            var_good += float(np.sum(total**2 * self.consider_var))
        tiny = 1e-7 * max(float(np.linalg.norm(g)), 1e-300)
        loose = ~good & (np.abs(proj) > tiny)
        if np.any(loose & ~np.isfinite(spread)):
            return math.inf, False
        var_bad = float(np.sum((proj[loose] * np.maximum(spread[loose], 1.0)) ** 2))
        var = var_good + var_bad
        return math.sqrt(var), bool(var_bad <= _UNDETERMINED_SHARE * var or var == 0.0)

    @property
    def spread(self) -> NDArray[np.float64]:
        """Wald standard error along each singular direction (relative units; inf: not seen)."""
        k = self.keep
        out = np.full(self.sv.shape, math.inf)
        out[k] = math.sqrt(self.inflate) / self.sv[k]
        return out

    @property
    def stderr(self) -> NDArray[np.float64]:
        """Standard error of each free parameter (inf along a null direction)."""
        return np.array(
            [self.assess(np.eye(len(self.names))[i])[0] for i in range(len(self.names))]
        )

    def gauss_newton_step(self, residual: NDArray[np.float64]) -> NDArray[np.float64]:
        """Return the least-squares step ``-(J^T J)^+ J^T r`` of the free parameters [absolute]."""
        k = self.keep
        return -(self.vt[k].T @ ((self.u[:, k].T @ residual) / self.sv[k])) * self.scale

    @property
    def condition(self) -> float:
        """Ratio of the largest to the smallest singular value (inf if rank deficient)."""
        if not self.sv.size or self.sv[-1] <= 0:
            return math.inf
        return float(self.sv[0] / self.sv[-1])

    def weak_directions(self) -> NDArray[np.float64]:
        """Rows (scaled): directions along which the data give a relative error >= 50 %."""
        return self.vt[self.spread >= UNDETERMINED_REL]

    def determined(self) -> NDArray[np.bool_]:
        """Whether each free parameter is determined (bounds aside): see :meth:`assess`."""
        eye = np.eye(len(self.names))
        return np.array([self.assess(eye[i])[1] for i in range(len(self.names))])


def analyse(
    jac: NDArray[np.float64],
    names: Sequence[str],
    values: Mapping[str, float],
    redchi: float,
    *,
    reference: Mapping[str, float] | None = None,
    consider: NDArray[np.float64] | None = None,
    consider_var: Sequence[float] = (),
    consider_names: Sequence[str] = (),
) -> Information:
    """Analyse the whitened residual's Jacobian ``jac`` (absolute units, one column per name)."""
    scale = reference_scales(values, names, reference)
    u, sv, vt = np.linalg.svd(jac * scale, full_matrices=False)
    return Information(
        names=tuple(names),
        values=np.array([values[n] for n in names], dtype=float),
        scale=scale,
        vt=vt,
        sv=sv,
        inflate=max(1.0, float(redchi)),
        u=u,
        consider=np.zeros((len(names), 0)) if consider is None else np.asarray(consider),
        consider_var=np.asarray(consider_var, dtype=float),
        consider_names=tuple(consider_names),
    )


def blind_probes(
    refit: Callable[[str, float, bool], tuple[float, dict[str, float]] | None],
    chi2: float,
    info: Information,
    lower: NDArray[np.float64],
    reference: Mapping[str, float] | None = None,
) -> list[dict[str, float]]:
    """Return equally good fits along each direction the data do not determine.

    A linearised test can call a quantity determined because, at the
    estimate, its gradient happens to be orthogonal to a blind direction,
    while along the curved set of equally good fits it still moves (decoupled
    data leave the elbow's stiffnesses, mass and dampings free to scale
    together, nearly: the paper's approximate pole drifts along that). So for
    each undetermined direction, the parameter that leads it is moved by one
    reference scale up, half a scale down, and to its ``reference`` value (the
    start: along a blind set the fit can run far from plausible values, and
    back, the others refitted from their reference values too), and the others
    are refitted (``refit(name, x, from_reference)`` gives the chi-square and
    the values); a move is halved (up to three times) until the chi-square
    rises by at most ``3.84 max(1, reduced chi-square)`` (the 95 % level of a
    profile). A derived
    quantity is determined only if it stays within half its standard error
    at every probe.
    """
    names = list(info.names)
    limit = chi2 + _CHI2_95 * info.inflate
    out = []

    def accept(got: tuple[float, dict[str, float]] | None) -> bool:
        if got is not None and got[0] <= limit:
            out.append(got[1])
            return True
        return False

    for v in info.weak_directions():
        j = int(np.argmax(np.abs(v)))
        name, x, sc = names[j], float(info.values[j]), float(info.scale[j])
        for move in (sc, -0.5 * sc):
            for _ in range(4):
                if x + move > lower[j] and accept(refit(name, x + move, False)):
                    break
                move /= 2.0
        if reference and name in reference and abs(reference[name] - x) > 0.01 * sc:
            home = float(reference[name])
            if not accept(refit(name, home, True)):
                accept(refit(name, home, False))
    return out


def at_bound(info: Information, lower: NDArray[np.float64]) -> NDArray[np.bool_]:
    """Return True where a parameter sits on its lower bound, or within one standard error of it.

    Within one standard error counts where that error is at most the
    parameter's reference scale; a larger one says the parameter is not
    determined at all, wherever it is.
    """
    se = info.stderr
    gap = info.values - lower
    tiny = 1e-6 * info.scale
    near = np.isfinite(se) & (se <= info.scale) & (gap <= se)
    return near | (gap <= tiny)


def report(
    info: Information, bound: NDArray[np.bool_], also: Mapping[str, str] | None = None
) -> Identifiability:
    """Return the identifiability record: rank, condition, what is undetermined and why.

    ``also`` names further parameters that are not determined, with the
    reason (e.g. "its profile likelihood does not close").
    """
    names = list(info.names)
    se = info.stderr
    rel = se / info.scale
    seen = info.determined()
    undetermined = [
        n
        for n, r, b, s in zip(names, rel, bound, seen, strict=True)
        if b or not s or not r < UNDETERMINED_REL
    ]
    weak = info.weak_directions()
    combos = [_describe(row, names) for row in _echelon(weak * info.scale)] if weak.size else []
    advice = []
    for n, r, b, v in zip(names, rel, bound, info.values, strict=True):
        if n not in undetermined:
            continue
        size = "infinite" if not math.isfinite(r) else f"{100 * r:.0f} %"
        where = f"at or within one standard error of its lower bound (value {v:.3g}); " if b else ""
        advice.append(_advice(n, f"{where}relative standard error {size}"))
    for n, why in (also or {}).items():
        if n not in undetermined:
            undetermined.append(n)
            advice.append(_advice(n, why))
    return Identifiability(
        rank=int(info.keep.sum()),
        n_free=len(names),
        condition=float(info.condition),
        singular_values=tuple(float(x) for x in info.sv),
        relative_stderr={n: float(x) for n, x in zip(names, rel, strict=True)},
        scale={n: float(x) for n, x in zip(names, info.scale, strict=True)},
        undetermined=tuple(undetermined),
        at_bound=tuple(n for n, b in zip(names, bound, strict=True) if b),
        combinations=tuple(c for c in combos if c is not None),
        advice=tuple(advice),
        consider={
            c: {n: float(info.consider[i, j]) for i, n in enumerate(names)}
            for j, c in enumerate(info.consider_names)
        },
    )


def _advice(name: str, why: str) -> str:
    return (
        f"{name} is not determined by these data ({why}): "
        f"fix it with --fix {name}=VALUE, or add data that show it"
    )


def _echelon(rows: NDArray) -> NDArray:
    """Reduced row echelon form: undetermined directions with as few parameters each as can be."""
    m = rows / np.maximum(np.abs(rows).max(axis=1, keepdims=True), 1e-300)
    m = np.where(np.abs(m) > 1e-6, m, 0.0)
    r = 0
    for c in range(m.shape[1]):
        if r >= m.shape[0]:
            break
        pivot = r + int(np.argmax(np.abs(m[r:, c])))
        if abs(m[pivot, c]) < 1e-6:
            continue
        m[[r, pivot]] = m[[pivot, r]]
        m[r] /= m[r, c]
        for i in range(m.shape[0]):
            if i != r:
                m[i] -= m[i, c] * m[r]
        m = np.where(np.abs(m) > 1e-9, m, 0.0)
        r += 1
    return m[:r]


def _describe(direction: NDArray, names: list[str]) -> Combination | None:
    """Say, in absolute units, which combination of parameters the data leave free."""
    direction = np.where(np.abs(direction) > 1e-6 * np.abs(direction).max(), direction, 0.0)
    involved = {names[j]: float(direction[j]) for j in np.flatnonzero(direction)}
    if len(involved) < 2:
        return None
    (a, wa), (b, wb) = list(involved.items())[:2]
    if len(involved) == 2 and abs(wa + wb) < 0.05 * abs(wa):
        note = f"only the sum {a} + {b} is determined"
    elif len(involved) == 2 and abs(wa - wb) < 0.05 * abs(wa):
        note = f"only the difference {a} - {b} is determined"
    else:
        moves = ", ".join(f"{n} by {w:+.3g}" for n, w in involved.items())
        note = f"moving {moves} (per unit) leaves the fit unchanged"
    return Combination(note, involved)
