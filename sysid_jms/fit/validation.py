"""Does the model fit? The chi-square test, whiteness across frequency, cross-validation.

Each test is run at a false-alarm rate of 1 % for the fit as a whole (the
whiteness and cross-validation tests share theirs over datasets by
Bonferroni), so on data the model describes, with calibrated sigma, at
most about 3 % of fits carry any warning (``scripts/mc_trust.py`` measures
it). Warnings are plain-English lines that name the likely causes.

- **Chi-square.** ``p = P(chi2_dof > chi2)``. A small p says the model misses
  the data by more than their noise: a fixed parameter that is off, dynamics
  the model lacks, or sigma underestimated.
- **Whiteness.** Per dataset, the Ljung-Box statistic of the whitened
  residuals in frequency order (real and imaginary parts, up to 5 lags).
  Model error is smooth in frequency, so it shows as runs of one sign. Its
  null distribution is drawn for residuals as the fit leaves them (the fit
  removes what its parameters explain, which correlates even white noise
  across frequency: with the chi-square's p, 3 of 50 dedicated-only fits of
  the right model were warned).
- **Cross-validation.** With more than one alpha, the fit without one alpha's
  data predicts them; the prediction error is tested against its own
  covariance (the data's noise plus the training fit's parameter
  uncertainty; directions the training data do not determine are projected
  out). A model that is right in one control mode only fails it.
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence

import numpy as np
from numpy.typing import NDArray

from .identifiability import UNDETERMINED_REL, Information
from .records import Derived, Identifiability, ParameterEstimate, Statistics, Verdict

__all__ = [
    "FALSE_ALARM",
    "fitted_noise",
    "ljung_box",
    "p_value",
    "prediction_test",
    "verdict",
    "warnings_for",
]

#: False-alarm rate of each test, for the fit as a whole.
FALSE_ALARM = 0.01
_MAX_LAGS = 5
#: A parameter at its bound is warned about when the data push below it by more than this
#: many standard errors (one-sided, 1 %).
_PUSHED_SE = 2.326


def p_value(chi2: float, dof: int) -> float:
    """``P(X > chi2)`` for X chi-square with ``dof`` degrees of freedom."""
    from scipy.stats import chi2 as chi2_dist

    return float(chi2_dist.sf(chi2, dof)) if dof > 0 else math.nan


def _ljung_box_q(z: NDArray[np.float64], lags: int) -> NDArray[np.float64]:
    """Ljung-Box Q of each row of ``z`` (rows: sequences), about zero."""
    n = z.shape[-1]
    denom = np.maximum(np.sum(z * z, axis=-1), 1e-300)
    q = np.zeros(z.shape[:-1])
    for k in range(1, lags + 1):
        rho = np.sum(z[..., :-k] * z[..., k:], axis=-1) / denom
        q += n * (n + 2) * rho**2 / (n - k)
    return q


def fitted_noise(basis: NDArray[np.float64], *, seed: int = 0) -> NDArray[np.float64]:
    """Draws of whitened residuals as a right model's fit leaves them: ``(I - U U^T) w``.

    ``basis`` (residuals x rank) is an orthonormal basis of what the fit's
    parameters can explain; ``w`` is white. At most 4000 draws, fewer for a
    very large fit (at most 2e7 numbers). Seeded: the same p for the same data.
    """
    n = basis.shape[0]
    draws = int(max(200, min(4000, 2e7 // max(n, 1))))
    w = np.random.default_rng(seed).standard_normal((draws, n))
    return w - (w @ basis) @ basis.T


def ljung_box(
    z_re: NDArray[np.float64],
    z_im: NDArray[np.float64],
    null: NDArray[np.float64] | None = None,
) -> tuple[float, int, float]:
    """Ljung-Box statistic of the real and imaginary parts' sequences; (Q, lags, p).

    The autocorrelation is about zero, not the mean: a common offset of the
    residuals is model error too. Fitted residuals are not white even when
    the model is right: the fit removes from them what its parameters can
    explain, which is smooth in frequency. With ``null`` (draws x 2n: draws
    of this dataset's residuals as the fit leaves them, see
    :func:`fitted_noise`, in the order ``[z_re, z_im]``), the p-value is the
    share of draws with a Q as large; without it, the chi-square's with
    ``2 lags`` degrees of freedom.
    """
    n = len(z_re)
    lags = min(_MAX_LAGS, n // 4)
    if lags < 1:
        return math.nan, 0, math.nan
    q = float(_ljung_box_q(np.stack([z_re, z_im]), lags).sum())
    if null is None or not null.size:
        return q, 2 * lags, p_value(q, 2 * lags)
    drawn = _ljung_box_q(null[:, :n], lags) + _ljung_box_q(null[:, n:], lags)
    return q, 2 * lags, float((1 + np.sum(drawn >= q)) / (len(drawn) + 1))


def prediction_test(
    r: NDArray[np.float64],
    a: NDArray[np.float64],
    train: Information,
    a_fixed: NDArray[np.float64] | None = None,
) -> tuple[float, int]:
    """Mahalanobis size of a prediction error; (statistic, dof), chi-square under the null.

    Parameters
    ----------
    r : ndarray
        Whitened residual of the left-out data at the training estimate.
    a : ndarray
        Its Jacobian in the free parameters (absolute units).
    train : Information
        The training fit's information.
    a_fixed : ndarray, optional
        Its Jacobian in the training fit's considered fixed values.
    """
    a_s = a * train.scale
    spread = train.spread
    good = spread < UNDETERMINED_REL
    cols = [a_s @ train.vt[good].T * spread[good]]  # the training fit's parameter spread
    if train.consider_var.size and a_fixed is not None:
        cols.append((a @ train.consider + a_fixed) * np.sqrt(train.consider_var))
    g = np.concatenate(cols, axis=1)
    rp, rank = r, 0
    bad = train.vt[~good]
    if bad.size:  # directions the training data leave free: their span is projected out
        u, s, _ = np.linalg.svd(a_s @ bad.T, full_matrices=False)
        q = u[:, s > 1e-9 * max(float(s.max()), 1e-300)] if s.size else u[:, :0]
        rp, g, rank = r - q @ (q.T @ r), g - q @ (q.T @ g), q.shape[1]
    # r' (I + G G')^-1 r on the projected space, by Woodbury: a small solve, not a large one
    gr = g.T @ rp
    inner = np.eye(g.shape[1]) + g.T @ g
    stat = float(rp @ rp - gr @ np.linalg.solve(inner, gr))
    return max(stat, 0.0), len(r) - rank


def warnings_for(
    statistics: Statistics,
    parameters: Mapping[str, ParameterEstimate],
    relative_stderr: Mapping[str, float],
) -> list[str]:
    """Plain-English warnings, each naming the likely causes."""
    out = []
    p = statistics.p_value
    if p is not None and math.isfinite(p) and p < FALSE_ALARM:
        out.append(
            f"the model misses the data by more than their noise (reduced chi-square "
            f"{statistics.redchi:.2f}, p = {p:.1g}): likely a fixed parameter that is off "
            "(k_lc, c_lc: state how well it is known with --tolerance), dynamics the model "
            "lacks, sigma underestimated, or the fit stopped in a local minimum (try another "
            "--start); the intervals are widened by the square root of the reduced "
            "chi-square, which covers noise only"
        )
    whiteness = statistics.whiteness
    n_white = max(1, sum(1 for w in whiteness if w.p_value is not None))
    for w in whiteness:
        if w.p_value is not None and w.p_value < FALSE_ALARM / n_white:
            out.append(
                f"{w.dataset} {w.output} (alpha = {w.alpha:g}): the residuals run in "
                f"patterns across frequency (Ljung-Box p = {w.p_value:.1g}): the model misses "
                "a trend there (dynamics it lacks, or a fixed parameter that is off)"
            )
    cross = statistics.cross_validation
    n_cv = max(1, len(cross))
    for c in cross:
        if c.p_value is not None and c.p_value < FALSE_ALARM / n_cv:
            out.append(
                f"fitted without the alpha = {c.left_out_alpha:g} data, the model predicts "
                f"them poorly (normalised prediction error {c.normalised:.2f}, p = "
                f"{c.p_value:.1g}): it does not carry over between control modes (dynamics "
                "it lacks, or a fixed parameter that is off)"
            )
    for name, entry in parameters.items():
        pushed = entry.pushed_below_bound_se or 0.0
        if (
            entry.at_bound
            and relative_stderr.get(name, math.inf) < UNDETERMINED_REL
            and pushed > _PUSHED_SE
        ):
            out.append(
                f"{name} sits at its bound ({entry.value:.3g}) and the data ask for less "
                f"({pushed:.1f} standard errors below it): a value the model does not allow "
                "(check the model's structure, or the recording's sign conventions)"
            )
    return out


def verdict(
    parameters: Mapping[str, ParameterEstimate],
    derived: Derived,
    identifiability: Identifiability,
    warnings: Sequence[str],
) -> Verdict:
    """Return the fit's verdict: status, the ideal gain when determined, and summary lines."""
    lines = []
    exact = None if derived.ideal_alpha is None else derived.ideal_alpha.exact
    ideal = None
    interval = None if exact is None else exact.interval95()
    if exact is not None and interval is not None:
        ideal = exact.value
        lines.append(
            f"ideal decoupling gain alpha* = {ideal:.4g} (95 % interval {interval[0]:.4g} "
            f"to {interval[1]:.4g})"
        )
    elif exact is not None:
        lines.append(f"ideal decoupling gain: {exact.advice or 'not determined'}")
    undetermined = [n for n, p in parameters.items() if p.vary and not p.determined]
    if undetermined:
        lines.append("not determined: " + ", ".join(undetermined))
        lines += [c.note for c in identifiability.combinations]
    for name, given in identifiability.determined_only_given.items():
        lines.append(f"{name} is determined only given {', '.join(given)} as fixed")
    if warnings:
        lines.append(f"{len(warnings)} warning{'s' if len(warnings) > 1 else ''} about the model")
    if warnings:
        status = "warnings"
    elif undetermined or ideal is None:
        status = "undetermined"
    else:
        status = "ok"
    return Verdict(status, ideal, tuple(lines))
