"""The gain schedule alpha*(theta): the ideal decoupling gain across the range of motion.

At each measured angle the fit gives the paper's exact ideal gain
``k_lc k_ant / (k_ag (k_lc + k_ant))`` in the tendon-side model, where the
agonist input is scaled to the antagonist's path. A controller multiplies
actuator commands, so the gain it needs is that value times the moment-arm
ratio ``rho = r_ag / r_ant`` used to scale the agonist to the antagonist's
path (docs/elbow.md): the *physical* ideal gain. The ratio cancels from it:
a decoupled sweep at a physical gain ``a`` measures the agonist's input gain
``b = a rho k_ag_s`` and the fit, told the paper's alpha ``a / rho``, returns
``k_ag = b rho / a``; so ``rho * k_lc k_ant / (k_ag (k_lc + k_ant))`` is
``a k_lc k_ant / (b (k_lc + k_ant))`` whatever ``rho`` was used. The
physical gain's standard error is therefore ``rho`` times the fit's, and the
ratio's own error does not enter it (it enters the fitted ``k_ag`` and
``k_theta``, which the report shows per angle). A dedicated sweep alone
(alpha = 0) never excites ``b``: the fit then says the ideal gain is not
determined, and the angle has no point.

Between the measured angles the schedule is a weighted least-squares
polynomial in the angle of ``log alpha`` (a ratio of moment arms, so smooth
in its logarithm, and never negative). Its degree is one above the lowest
that the points do not reject (chi-square p >= 0.05), leaving at least one
degree of freedom to check it by; when even degree n - 2 is rejected (the
points are precise and the curve is not that smooth), it is the polynomial
through every point. Where the degree is capped below that and rejected,
the covariance of its coefficients is inflated by the reduced chi-square. The
band adds, in quadrature to the propagated covariance, the largest
difference, over each interval between neighbouring measured angles,
between this interpolant and the one a degree lower: an embedded estimate of
the interpolation error, as a Runge-Kutta pair estimates its step's error.
Without it the band covered the true curve at only about 83 % of angles
between five measured points (the lowest accepted degree is biased); with
it, 96-100 % at every angle (docs/schedule.md). The schedule is never
extrapolated beyond the measured angles. See docs/schedule.md.
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from itertools import pairwise
from typing import TYPE_CHECKING, Any

import numpy as np
from numpy.typing import ArrayLike, NDArray

from ..exceptions import FitError
from ..excitation.protocol import ANGLE_RESOLUTION_DEG
from ..model.response import MAX_ALPHA_MODEL
from .solve import Z95

if TYPE_CHECKING:
    from .result import FitResult

__all__ = [
    "MAX_RELATIVE_STDERR",
    "MAX_ROWS",
    "MIN_RELATIVE_STDERR",
    "MIN_SEPARATION_DEG",
    "SCHEDULE_SCHEMA_VERSION",
    "Schedule",
    "SchedulePoint",
    "build_schedule",
    "physical_gain_line",
    "point_from_fit",
    "schedule_csv",
]

#: Version of the schedule's JSON and CSV layout (docs/schedule.md).
SCHEDULE_SCHEMA_VERSION = 1
#: Highest polynomial degree of the interpolant.
MAX_DEGREE = 6
#: A degree is kept when the chi-square test's p-value is at least this.
P_ACCEPT = 0.05
#: Closest two measured angles may be [deg]: the CSV's finest step, and a protocol's
#: (:data:`~sysid_jms.excitation.protocol.ANGLE_RESOLUTION_DEG`). Closer, they are one
#: angle measured twice, and the polynomial through them takes their difference for a
#: slope (40 and 40.0000001 deg gave a CSV of alpha = 0 and bands to infinity).
MIN_SEPARATION_DEG = ANGLE_RESOLUTION_DEG
#: Bounds of a point's relative standard error: below the first it is finer than a fit's
#: arithmetic (its weight overflowed the solve at 5e-324); above the second (1000 %) the
#: point is no measurement, and its band overflowed.
MIN_RELATIVE_STDERR = 1e-12
MAX_RELATIVE_STDERR = 10.0
#: Most rows of the CSV table (0.01 deg over 720 deg is 72 001).
MAX_ROWS = 100_000


def _positive(name: str, value: float) -> None:
    if not (math.isfinite(value) and value > 0):
        raise FitError(f"schedule: {name} must be finite and > 0, got {value}")


def _nonnegative(name: str, value: float) -> None:
    if not (math.isfinite(value) and value >= 0):
        raise FitError(f"schedule: {name} must be finite and >= 0, got {value}")


@dataclass(frozen=True)
class SchedulePoint:
    """The ideal gain measured at one angle.

    A point's relative standard error is from :data:`MIN_RELATIVE_STDERR` to
    :data:`MAX_RELATIVE_STDERR`, and its gains at most the model's largest
    alpha (1000); anything else raises :class:`~sysid_jms.exceptions.FitError`
    (a FIT file's such point is skipped, with the reason).

    Attributes
    ----------
    angle_deg : float
        Joint angle [deg].
    alpha_model : float
        The fit's exact ideal gain in the tendon-side model (FIT.json's
        ``ideal_alpha.exact``).
    alpha_model_stderr : float
        Its standard error.
    rho : float
        Moment-arm ratio ``r_ag / r_ant`` at the angle (1 where the rig's
        coordinates are already the paper's).
    rho_stderr : float
        Its standard error (0 when exact by construction). Shown, but not part of
        the physical gain's error, from which the ratio cancels (module docstring).
    source : str
        Where the point came from (a FIT.json's name), for tables.
    """

    angle_deg: float
    alpha_model: float
    alpha_model_stderr: float
    rho: float = 1.0
    rho_stderr: float = 0.0
    source: str = ""

    def __post_init__(self) -> None:
        if not math.isfinite(self.angle_deg):
            raise FitError(f"schedule: angle must be finite, got {self.angle_deg}")
        _positive("the ideal gain", self.alpha_model)
        _nonnegative("the ideal gain's standard error", self.alpha_model_stderr)
        _positive("the moment-arm ratio", self.rho)
        _nonnegative("the moment-arm ratio's standard error", self.rho_stderr)
        rel = self.alpha_model_stderr / self.alpha_model
        if not MIN_RELATIVE_STDERR <= rel <= MAX_RELATIVE_STDERR:
            raise FitError(
                f"schedule: {self.source or 'a point'} at {self.angle_deg:g} deg: the ideal "
                f"gain's standard error is {rel:.3g} times the gain; a point's must be from "
                f"{MIN_RELATIVE_STDERR:g} to {MAX_RELATIVE_STDERR:g} times it"
            )
        if not max(self.alpha, self.alpha_model) <= MAX_ALPHA_MODEL:
            raise FitError(
                f"schedule: {self.source or 'a point'} at {self.angle_deg:g} deg: the ideal gain "
                f"{self.alpha:.4g} (the ratio times the fit's {self.alpha_model:.4g}) is beyond "
                f"any decoupling gain the model computes with ({MAX_ALPHA_MODEL:g})"
            )

    @property
    def alpha(self) -> float:
        """The physical ideal gain: agonist actuator over antagonist actuator motion."""
        return self.rho * self.alpha_model

    @property
    def relative_stderr(self) -> float:
        """Relative standard error of :attr:`alpha` (the fit's: the ratio cancels)."""
        return self.alpha_model_stderr / self.alpha_model

    @property
    def stderr(self) -> float:
        """Standard error of :attr:`alpha`."""
        return self.alpha * self.relative_stderr

    def interval95(self) -> tuple[float, float]:
        """Return the 95 % Wald interval of :attr:`alpha`."""
        half = Z95 * self.stderr
        return self.alpha - half, self.alpha + half

    def to_json(self) -> dict[str, Any]:
        """Return the point as plain JSON."""
        lo, hi = self.interval95()
        return {
            "angle_deg": self.angle_deg,
            "alpha": self.alpha,
            "alpha_stderr": self.stderr,
            "alpha_lo95": lo,
            "alpha_hi95": hi,
            "alpha_model": self.alpha_model,
            "alpha_model_stderr": self.alpha_model_stderr,
            "rho": self.rho,
            "rho_stderr": self.rho_stderr,
            "source": self.source,
        }

    @classmethod
    def from_json(cls, d: Mapping[str, Any]) -> SchedulePoint:
        """Build the point from its JSON (the derived fields are recomputed, not trusted)."""
        try:
            return cls(
                float(d["angle_deg"]),
                float(d["alpha_model"]),
                float(d["alpha_model_stderr"]),
                float(d.get("rho", 1.0)),
                float(d.get("rho_stderr", 0.0)),
                str(d.get("source", "")),
            )
        except (KeyError, TypeError, ValueError) as exc:
            if isinstance(exc, FitError):
                raise
            raise FitError(f"schedule: a point lacks or mangles {exc}") from None


@dataclass(frozen=True)
class Schedule:
    """The measured points and the interpolant of ``log alpha`` in the angle.

    Attributes
    ----------
    points : tuple of SchedulePoint
        In increasing angle, each angle once.
    degree : int
        Degree of the interpolant.
    coefficients : tuple of float
        Of ``log alpha`` in powers of ``x = (angle - center) / half_range``,
        from the constant up.
    covariance : tuple of tuple of float
        Of the coefficients, inflation included.
    chi2 : float
        Weighted residual sum of squares of the points about the interpolant.
    dof : int
        Points minus coefficients.
    inflation : float
        Factor applied to the covariance (>= 1): the reduced chi-square when the
        chosen degree was rejected, else 1.
    lower : tuple of float
        Coefficients of the interpolant one degree lower (empty at degree 0):
        the band adds the difference between the two as the interpolation error
        (:func:`build_schedule` always sets them; empty, the band has no such term).
    notes : tuple of str
        What the schedule cannot tell, in plain words (too few angles, a
        widened band).
    """

    points: tuple[SchedulePoint, ...]
    degree: int
    coefficients: tuple[float, ...]
    covariance: tuple[tuple[float, ...], ...]
    chi2: float
    dof: int
    inflation: float = 1.0
    lower: tuple[float, ...] = ()
    notes: tuple[str, ...] = field(default=())

    def __post_init__(self) -> None:
        angles = [p.angle_deg for p in self.points]
        if not angles:
            raise FitError("schedule: no points")
        if angles != sorted(set(angles)):
            raise FitError(f"schedule: angles must increase, each once, got {angles}")
        _check_separation(self.points)
        n = self.degree + 1
        if len(self.coefficients) != n or len(self.covariance) != n:
            raise FitError(f"schedule: degree {self.degree} needs {n} coefficients")
        if len(self.lower) not in (0, self.degree):
            raise FitError(f"schedule: degree {self.degree} needs {self.degree} lower coefficients")
        if not all(math.isfinite(c) for c in (*self.coefficients, *self.lower)):
            raise FitError("schedule: a coefficient is not finite")
        if not all(math.isfinite(c) for row in self.covariance for c in row):
            raise FitError("schedule: the coefficients' covariance is not finite")
        if not math.isfinite(self.chi2):
            raise FitError(f"schedule: chi-square must be finite, got {self.chi2}")
        if not (math.isfinite(self.inflation) and self.inflation >= 1):
            raise FitError(f"schedule: inflation must be >= 1, got {self.inflation}")

    @property
    def angle_range_deg(self) -> tuple[float, float]:
        """The measured range; the schedule is not defined outside it."""
        return self.points[0].angle_deg, self.points[-1].angle_deg

    def _x(self, angles: NDArray[np.float64]) -> NDArray[np.float64]:
        lo, hi = self.angle_range_deg
        half = (hi - lo) / 2 or 1.0
        return (angles - (lo + hi) / 2) / half

    def evaluate(self, angles_deg: ArrayLike) -> tuple[NDArray, NDArray, NDArray]:
        """Return the interpolated gain and its 95 % band at ``angles_deg``.

        Raises
        ------
        FitError
            For an angle outside the measured range (no extrapolation).
        """
        a = np.atleast_1d(np.asarray(angles_deg, dtype=float))
        lo, hi = self.angle_range_deg
        tol = 1e-9 * max(1.0, abs(lo), abs(hi))
        if a.size and (not np.all(np.isfinite(a)) or a.min() < lo - tol or a.max() > hi + tol):
            raise FitError(
                f"schedule: defined over {lo:g}-{hi:g} deg, the measured angles only; "
                f"asked for {a.min():g}-{a.max():g} deg"
            )
        v = np.vander(self._x(a), self.degree + 1, increasing=True)
        with np.errstate(over="ignore", under="ignore", invalid="ignore"):
            y = v @ np.asarray(self.coefficients)
            var = np.einsum("ij,jk,ik->i", v, np.asarray(self.covariance), v)
            var = var + self._interpolation_error(a) ** 2
            half = Z95 * np.sqrt(np.maximum(var, 0.0))
            alpha, low, high = np.exp(y), np.exp(y - half), np.exp(y + half)
        bad = ~(np.isfinite(alpha) & np.isfinite(high) & (alpha > 0))
        if np.any(bad):
            raise FitError(
                f"schedule: the interpolant or its band is beyond the range of a float at "
                f"{a[np.argmax(bad)]:g} deg (the points disagree far beyond their errors "
                "between the measured angles): measure again where they disagree"
            )
        return alpha, low, high

    def _gap(self, angles: NDArray[np.float64]) -> NDArray[np.float64]:
        """Return the interpolant minus the one a degree lower, in log alpha."""
        v = np.vander(self._x(angles), self.degree + 1, increasing=True)
        return v @ np.asarray(self.coefficients) - v[:, :-1] @ np.asarray(self.lower)

    def _interpolation_error(self, angles: NDArray[np.float64]) -> NDArray[np.float64]:
        """Return the embedded error estimate: the largest gap over each angle's interval.

        The gap between the two interpolants is zero wherever they cross, which
        happens between measured angles; pointwise, the band pinched there and
        missed the true curve at some angles in every trial. Over each interval
        between neighbouring measured angles the largest gap stands for the
        whole interval (at a measured angle, the larger of its two intervals').
        """
        nodes = np.array([p.angle_deg for p in self.points])
        if not self.lower or nodes.size < 2:
            return np.zeros(angles.shape)
        # 65 samples over each interval, every interval at once (10 000 angles: one call)
        lo, hi = nodes[:-1, None], nodes[1:, None]
        samples = lo + (hi - lo) * np.linspace(0.0, 1.0, 65)[None, :]
        worst = np.abs(self._gap(samples.ravel())).reshape(samples.shape).max(axis=1)
        last = nodes.size - 2
        left = np.clip(np.searchsorted(nodes, angles, side="left") - 1, 0, last)
        right = np.clip(np.searchsorted(nodes, angles, side="right") - 1, 0, last)
        return np.maximum(worst[left], worst[right])

    def grid_deg(self, step_deg: float = 1.0) -> NDArray[np.float64]:
        """Angles of the CSV table: every ``step_deg`` across the range, and the measured ones."""
        _positive("the grid step", step_deg)
        lo, hi = self.angle_range_deg
        rows = math.floor(hi / step_deg) - math.ceil(lo / step_deg) + 1 + len(self.points)
        if rows > MAX_ROWS:
            raise FitError(
                f"schedule: a step of {step_deg:g} deg over {lo:g}-{hi:g} deg gives {rows} rows; "
                f"at most {MAX_ROWS}"
            )
        inner = np.arange(math.ceil(lo / step_deg), math.floor(hi / step_deg) + 1) * step_deg
        every = np.concatenate([inner, [p.angle_deg for p in self.points]])
        return np.unique(np.round(every, 9))

    def to_json(self) -> dict[str, Any]:
        """Return the schedule as plain JSON (docs/schedule.md)."""
        lo, hi = self.angle_range_deg
        return {
            "schema_version": SCHEDULE_SCHEMA_VERSION,
            "kind": "sysid_jms gain schedule",
            "quantity": "ideal decoupling gain: agonist over antagonist actuator displacement",
            "angle_range_deg": [lo, hi],
            "points": [p.to_json() for p in self.points],
            "interpolant": {
                "form": "log(alpha) = sum_k c_k x^k, x = (angle_deg - center_deg) / half_range_deg",
                "band": "log(alpha) +- 1.96 sqrt(v C v^T + (sum_k c_k x^k - sum_k l_k x^k)^2)",
                "center_deg": (lo + hi) / 2,
                "half_range_deg": (hi - lo) / 2 or 1.0,
                "degree": self.degree,
                "coefficients": list(self.coefficients),
                "lower_coefficients": list(self.lower),
                "covariance": [list(r) for r in self.covariance],
                "chi2": self.chi2,
                "dof": self.dof,
                "inflation": self.inflation,
            },
            "notes": list(self.notes),
        }

    @classmethod
    def from_json(cls, d: Mapping[str, Any]) -> Schedule:
        """Rebuild a schedule from its JSON; the interpolant is refitted from the points.

        Raises
        ------
        FitError
            For an unknown schema version or malformed content.
        """
        if not isinstance(d, Mapping) or d.get("schema_version") != SCHEDULE_SCHEMA_VERSION:
            version = d.get("schema_version") if isinstance(d, Mapping) else None
            raise FitError(
                f"schedule: schema_version {version!r} is not one this version reads "
                f"({SCHEDULE_SCHEMA_VERSION})"
            )
        points = d.get("points")
        if not isinstance(points, list):
            raise FitError("schedule: 'points' must be a list")
        return build_schedule([SchedulePoint.from_json(p) for p in points])


def _wls(x, y, w, degree):
    v = np.vander(x, degree + 1, increasing=True)
    q, r = np.linalg.qr(v * w[:, None])
    try:
        coef = np.linalg.solve(r, q.T @ (y * w))
        rinv = np.linalg.inv(r)
    except np.linalg.LinAlgError:
        raise FitError("schedule: the points' angles and errors give no interpolant") from None
    resid = (y - v @ coef) * w
    return coef, rinv @ rinv.T, float(resid @ resid)


def build_schedule(points: Sequence[SchedulePoint], *, max_degree: int = MAX_DEGREE) -> Schedule:
    """Fit the interpolant to the points (see the module docstring).

    Parameters
    ----------
    points : sequence of SchedulePoint
        At distinct angles, in any order.
    max_degree : int, optional
        Highest degree tried.

    Returns
    -------
    Schedule

    Raises
    ------
    FitError
        With no points, an angle twice (or two closer than
        :data:`MIN_SEPARATION_DEG`), or an interpolant beyond the range of a
        float between them.
    """
    from scipy.stats import chi2 as chi2_dist

    pts = tuple(sorted(points, key=lambda p: p.angle_deg))
    if not pts:
        raise FitError("schedule: no points (no fit with a determined ideal gain)")
    angles = [p.angle_deg for p in pts]
    if len(set(angles)) != len(angles):
        raise FitError(f"schedule: an angle appears twice in {angles}")
    _check_separation(pts)
    rel = np.array([p.relative_stderr for p in pts])
    if angles[-1] - angles[0] > 720:
        raise FitError(f"schedule: the angles span more than 720 deg, {angles[0]:g}-{angles[-1]:g}")
    n = len(pts)
    lo, hi = angles[0], angles[-1]
    half = (hi - lo) / 2 or 1.0
    x = (np.array(angles) - (lo + hi) / 2) / half
    y = np.log([p.alpha for p in pts])
    w = 1 / rel
    notes: list[str] = []
    top = min(max_degree, n - 1)
    lowest = next(
        (d for d in range(top) if chi2_dist.sf(_wls(x, y, w, d)[2], n - d - 1) >= P_ACCEPT), top
    )
    # one degree above the lowest the points accept, leaving a degree of freedom to check it
    # by; when even n - 2 is rejected, the polynomial through every point
    degree = min(top, lowest + 1, max(n - 2, lowest))
    coef, cov, chi2 = _wls(x, y, w, degree)
    dof = n - degree - 1
    inflation = 1.0
    if dof > 0 and chi2_dist.sf(chi2, dof) < P_ACCEPT and degree > lowest:
        # the degree above the lowest accepted is itself rejected (odd points): keep that one
        degree = lowest
        coef, cov, chi2 = _wls(x, y, w, degree)
        dof = n - degree - 1
    if dof > 0 and chi2_dist.sf(chi2, dof) < P_ACCEPT:
        inflation = chi2 / dof
        notes.append(
            f"no polynomial up to degree {degree} fits the points within their errors "
            f"(chi-square {chi2:.3g} on {dof}); the band is widened {math.sqrt(inflation):.2f} "
            "times to carry the interpolation's error: measure more angles"
        )
    if n == 1:
        notes.append(
            "one angle: the schedule is that angle's gain alone, and says nothing about the "
            "rest of the range; measure at least 3 angles"
        )
    if dof == 0 and 1 < n < 3:
        notes.append(
            f"{n} angles leave no degree of freedom to check the interpolant between them: "
            "measure at least 3 angles"
        )
    elif dof == 0 and n >= 3:
        notes.append(
            f"no polynomial of degree up to {n - 2} fits the {n} points within their errors, so "
            "the schedule passes through every point, and its band between them rests on the "
            "embedded error estimate alone: measure more angles where the band is wide"
        )
    lower = _wls(x, y, w, degree - 1)[0] if degree > 0 else np.empty(0)
    schedule = Schedule(
        pts,
        degree,
        tuple(float(c) for c in coef),
        tuple(tuple(float(c) for c in row) for row in cov * inflation),
        chi2,
        dof,
        inflation,
        tuple(float(c) for c in lower),
        tuple(notes),
    )
    # every value the table can hold is a float: checked on a fine grid and at the points
    schedule.evaluate(np.union1d(np.linspace(lo, hi, 2001), angles))
    return schedule


def _check_separation(points: Sequence[SchedulePoint]) -> None:
    """Refuse neighbouring angles closer than :data:`MIN_SEPARATION_DEG` (points in order)."""
    for a, b in pairwise(points):
        if b.angle_deg - a.angle_deg < MIN_SEPARATION_DEG:
            names = f" ({a.source} and {b.source})" if a.source and b.source else ""
            raise FitError(
                f"schedule: the angles {a.angle_deg!r} and {b.angle_deg!r} deg{names} are closer "
                f"than {MIN_SEPARATION_DEG:g} deg: one angle measured twice; keep one of them"
            )


def schedule_csv(schedule: Schedule, *, step_deg: float = 1.0) -> str:
    """Return the controller's table: the interpolant on a grid of angles.

    Columns: ``schema_version``, ``angle_deg``, ``alpha``, ``alpha_lo95``,
    ``alpha_hi95`` and ``measured`` (1 at a measured angle). The values are
    the interpolant's at every row, measured angles included; the points
    themselves are in the JSON.
    """
    grid = schedule.grid_deg(step_deg)
    alpha, lo, hi = schedule.evaluate(grid)
    measured = {round(p.angle_deg, 9) for p in schedule.points}
    lines = ["schema_version,angle_deg,alpha,alpha_lo95,alpha_hi95,measured"]
    for a, v, lo_, hi_ in zip(grid, alpha, lo, hi, strict=True):
        flag = int(round(float(a), 9) in measured)
        # the angle to 1e-9 deg (the grid's rounding): rows 1e-4 deg apart stay apart
        lines.append(f"{SCHEDULE_SCHEMA_VERSION},{a:.12g},{v:.8g},{lo_:.8g},{hi_:.8g},{flag}")
    return "\n".join(lines) + "\n"


def point_from_fit(fit: FitResult, *, source: str = "") -> SchedulePoint:
    """Return the schedule point of a fit at one angle of a sweep across angles.

    Raises
    ------
    FitError
        If the fit has no operating point (it is not at one angle of such a
        sweep), or does not determine the ideal gain (the message says why,
        e.g. a dedicated sweep alone).
    """
    name = source or "the fit"
    op = fit.operating_point
    if op is None:
        raise FitError(
            f"{name} has no operating point: it is not a fit at one angle of a sweep across "
            "angles (angles_deg)"
        )
    gain = fit.ideal_gain
    if gain is None or gain.value is None or gain.stderr is None or not gain.determined:
        advice = gain.advice if gain is not None and gain.advice else "not determined"
        raise FitError(f"{name} at {op.angle_deg:g} deg: the ideal gain is {advice}")
    return SchedulePoint(
        op.angle_deg,
        gain.value,
        gain.stderr,
        op.rho if op.rho is not None else 1.0,
        op.rho_sigma if op.rho_sigma is not None else 0.0,
        source,
    )


def physical_gain_line(fit: FitResult) -> str | None:
    """Return the line that gives a fit at one angle's ideal gain in actuator units, or None.

    At an angle the fit's alpha is the paper's tendon-side gain (the physical
    one over the moment-arm ratio); a controller needs the physical one.
    None for a fit at one operating point or an undetermined gain.
    """
    if fit.operating_point is None or fit.operating_point.rho is None:
        return None
    try:
        point = point_from_fit(fit)
    except FitError:
        return None
    lo, hi = point.interval95()
    return (
        f"at {point.angle_deg:g} deg the actuators' ideal gain (agonist over antagonist "
        f"actuator motion) is {point.alpha:.4g} (95 % interval {lo:.4g} to {hi:.4g}): the "
        f"paper's tendon-side alpha* times the moment-arm ratio {point.rho:.4g}; set that one"
    )
