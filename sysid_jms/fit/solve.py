"""Running the fit: two starts, then what the data determine, how well, and whether the model holds.

:func:`fit` runs lmfit's Levenberg-Marquardt from two starts (the FRF-feature
start and the given one) and keeps the better. At the optimum:

1. the Jacobian of the whitened residual gives the Fisher information in a
   unit-free scale (:mod:`.identifiability`); fixed parameters with a stated
   tolerance enter as consider parameters;
2. a parameter at its bound, or within one standard error of it, is
   ``at_bound`` and not determined; where a Wald interval is not to be
   trusted (relative standard error above 10 %, or within three standard
   errors of the bound) the profile likelihood gives the interval
   (:mod:`.profile`) and FIT.json says which kind each is;
3. the derived dynamics carry ``determined`` (:mod:`.derived`);
4. the chi-square test, whiteness across frequency and, with more than one
   alpha, leave-one-alpha-out cross-validation give warnings
   (:mod:`.validation`), and all of it a verdict.
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Mapping, Sequence
from typing import Any

import lmfit
import numpy as np
from numpy.typing import NDArray

from ..exceptions import FitError, ParameterError
from ..frf import FrequencyResponse
from ..model import PARAMETER_NAMES, PARAMETER_SPECS, Parameters
from .derived import derived, what_to_measure
from .identifiability import (
    NEAR_BOUND_SE,
    UNDETERMINED_REL,
    WALD_REL,
    Information,
    analyse,
    at_bound,
    blind_probes,
    reference_scales,
    report,
)
from .profile import profile_interval
from .records import (
    Correlation,
    CrossValidation,
    DatasetFit,
    Identifiability,
    ParameterEstimate,
    Points,
    Statistics,
    Whiteness,
)
from .residuals import DEFAULT_FREE, Dataset, FitProblem, prepare
from .result import FitResult
from .start import initial_guess, lmfit_parameters
from .validation import fitted_noise, ljung_box, p_value, prediction_test, verdict, warnings_for

__all__ = ["DEFAULT_TOLERANCE", "Z95", "fit", "lower_bound"]

#: The two-sided 95 % quantile of the standard normal distribution.
Z95 = 1.959963984540054
#: Relative standard uncertainty of the fixed load-cell parameters when none is stated:
#: a load cell's stiffness from its data sheet is known to about 20 %, its damping hardly at all.
DEFAULT_TOLERANCE: dict[str, float] = {"k_lc": 0.2, "c_lc": 1.0}
_PROFILE_MAX_REL = 2.0
#: A fit whose chi-square test gives p below this is tried again from more starts.
_RESTART_P = 0.01  # beyond this relative stderr a profile is not attempted


def lower_bound(name: str) -> float:
    """Return the lowest value a parameter may take: its minimum if strictly positive, else 0."""
    spec = PARAMETER_SPECS[name]
    return spec.minimum if spec.strictly_positive else 0.0


def _rescue_starts(base: Parameters, free: Sequence[str]) -> list[Parameters]:
    """Return more starts for a fit that ended far from the data.

    The elbow's stiffnesses, mass and dampings scaled together by 1/3 and 3,
    and the load side's by the same: a local minimum of this model is most
    often a wrong split between the two subsystems.
    """
    elbow = ("k_ag", "k_theta", "m_el", "c_el", "c_ag")
    load = ("k_ant", "m_lc", "c_ant")
    starts = []
    for group in (elbow, load):
        for factor in (1 / 3, 3.0):
            change = {n: getattr(base, n) * factor for n in group if n in free}
            if change:
                starts.append(base.replace(**change))
    return starts


def _optimise(
    problem: FitProblem, starts: Sequence[Parameters], free: Sequence[str], max_nfev: int
) -> tuple[lmfit.Minimizer, Any, Parameters] | None:
    best = None
    for guess in starts:
        minimizer = lmfit.Minimizer(
            problem.lmfit_residual,
            lmfit_parameters(guess, free),
            scale_covar=False,
            nan_policy="raise",
        )
        try:
            result = minimizer.leastsq(max_nfev=max_nfev)
        except (ValueError, FloatingPointError, np.linalg.LinAlgError):
            continue
        if best is None or result.chisqr < best[1].chisqr:
            best = (minimizer, result, guess)
    return best


def _jacobian(
    problem: FitProblem,
    values: dict[str, float],
    names: Sequence[str],
    reference: Mapping[str, float] | None = None,
) -> NDArray:
    """D residual / d parameter by central differences, stepped by each one's reference scale.

    Steps relative to the value alone would vanish for a parameter at its
    bound of 0 (or at a strictly positive minimum of 1e-3 N/m), where the
    difference is then round-off: a column of noise that hides the data's
    blind directions.
    """
    scale = reference_scales(values, names, reference)
    cols = []
    for name, sc in zip(names, scale, strict=True):
        x = values[name]
        h = 1e-6 * sc
        up = dict(values, **{name: x + h})
        down = dict(values, **{name: max(x - h, lower_bound(name))})
        cols.append((problem.residual(up) - problem.residual(down)) / (up[name] - down[name]))
    return np.column_stack(cols) if cols else np.zeros((2 * problem.n_points, 0))


def _considered(free: Sequence[str], tolerance: Mapping[str, float], values: dict[str, float]):
    """Return the fixed parameters whose stated tolerance gives them a variance."""
    return [
        n for n in PARAMETER_NAMES if n in tolerance and n not in free and tolerance[n] * values[n]
    ]


def _information(
    problem: FitProblem,
    values: dict[str, float],
    free: list[str],
    tolerance: Mapping[str, float],
    redchi: float,
    reference: Mapping[str, float],
    jac: NDArray | None = None,
) -> Information:
    """Return the information at ``values``; ``jac``: free, then considered columns, if known."""
    considered = _considered(free, tolerance, values)
    if jac is None:
        jac = _jacobian(problem, values, free + considered, reference)
    j_free, j_fixed = jac[:, : len(free)], jac[:, len(free) : len(free) + len(considered)]
    info = analyse(j_free, free, values, redchi, reference=reference)
    if not considered:
        return info
    sensitivity = -np.linalg.lstsq(j_free * info.scale, j_fixed, rcond=1e-8)[0]
    var = [(tolerance[n] * values[n]) ** 2 for n in considered]
    return analyse(
        j_free,
        free,
        values,
        redchi,
        reference=reference,
        consider=sensitivity * info.scale[:, None],
        consider_var=var,
        consider_names=considered,
    )


def fit(
    frfs: Sequence[FrequencyResponse],
    *,
    start: Parameters,
    free: Sequence[str] = DEFAULT_FREE,
    fixed: Mapping[str, float] | None = None,
    tolerance: Mapping[str, float] | None = None,
    include_flagged: bool = False,
    profile: bool = False,
    cross_validate: bool = True,
    max_nfev: int = 4000,
) -> FitResult:
    """Fit the AA model jointly to measured FRFs.

    Parameters
    ----------
    frfs : sequence of FrequencyResponse
        Any number of datasets (outputs, alphas, sessions); each keeps its alpha.
    start : Parameters
        Start values (e.g. the nominal preset); fixed parameters keep these
        unless ``fixed`` gives them.
    free : sequence of str, optional
        Parameters that vary; the default is :data:`~sysid_jms.fit.DEFAULT_FREE`.
    fixed : mapping, optional
        Parameters fixed at the given values (removed from ``free``).
    tolerance : mapping, optional
        Relative standard uncertainty of fixed parameters (0.3 for 30 %),
        carried into every interval as a consider covariance. Fixed
        parameters not named keep :data:`DEFAULT_TOLERANCE` (k_lc 20 %, c_lc
        100 %) or, for the others, none; 0 says a value is exact.
    include_flagged : bool, optional
        Fit flagged points too.
    profile : bool, optional
        Profile-likelihood intervals for every free parameter (they are computed
        anyway wherever a Wald interval is not to be trusted).
    cross_validate : bool, optional
        With more than one alpha, refit without each alpha and test the prediction.
    max_nfev : int, optional
        Evaluation budget per start.

    Returns
    -------
    FitResult

    Raises
    ------
    FitError
        If no points remain or the parameter choices are invalid.
    """
    fixed = dict(fixed or {})
    unknown = sorted((set(free) | set(fixed) | set(tolerance or {})) - set(PARAMETER_NAMES))
    if unknown:
        raise FitError(f"unknown parameter {unknown[0]!r}; known: {', '.join(PARAMETER_NAMES)}")
    try:
        base = start.replace(**fixed)
    except ParameterError as exc:
        raise FitError(str(exc)) from None
    free_names = [n for n in PARAMETER_NAMES if n in set(free) and n not in fixed]
    if not free_names:
        raise FitError("nothing to fit: every parameter is fixed")
    tol = _tolerances(tolerance or {}, free_names)
    for name in sorted(set(tolerance or {}) & set(tol)):
        if getattr(base, name) == 0:
            raise FitError(
                f"--tolerance {name}: {name} is fixed at 0, where a relative tolerance means "
                "nothing; fix it at a value > 0, or give no tolerance"
            )
    datasets = prepare(frfs, include_flagged=include_flagged)
    problem = FitProblem(datasets)
    n_res = 2 * problem.n_points
    if n_res <= len(free_names):
        raise FitError(f"{problem.n_points} points cannot determine {len(free_names)} parameters")

    starts = (initial_guess(datasets, base, free_names), initial_guess([], base, free_names))
    best = _optimise(problem, starts, free_names, max_nfev)
    if best is None:
        raise FitError("the fit failed from every start (the model gave no finite residual)")
    dof = n_res - len(free_names)
    if p_value(float(best[1].chisqr), dof) < _RESTART_P:  # a local minimum? more starts
        rescue = _optimise(problem, _rescue_starts(base, free_names), free_names, max_nfev)
        if rescue is not None and rescue[1].chisqr < best[1].chisqr:
            best = rescue
    _, result, guess = best
    values = {k: float(result.params[k].value) for k in PARAMETER_NAMES}
    try:
        Parameters(**values)
    except ParameterError as exc:  # beyond the model's range: the data do not hold it there
        raise FitError(
            f"the fit diverged ({exc}): these points do not determine the model; check "
            "the FRF's points and flags, fix that parameter, or measure more"
        ) from None
    chi2 = float(result.chisqr)
    redchi = chi2 / dof

    reference = start.to_dict()
    # one Jacobian at the optimum: the free parameters, the considered and the exactly fixed
    considered = _considered(free_names, tol, values)
    stated = set(tolerance or {}) | set(DEFAULT_TOLERANCE)
    exact_fixed = [n for n in PARAMETER_NAMES if n not in free_names and n not in stated]
    jac = _jacobian(problem, values, free_names + considered + exact_fixed, reference)
    info = _information(problem, values, free_names, tol, redchi, reference, jac)
    lower = np.array([lower_bound(n) for n in free_names])
    bound = at_bound(info, lower)
    stderr = info.stderr
    rel = stderr / info.scale
    intervals = _intervals(problem, values, free_names, info, bound, chi2, profile, max_nfev)
    why_not: dict[str, str] = {}
    for n, (lo, hi, hit, _) in intervals.items():
        if lo is None or hi is None:
            why_not[n] = "its profile likelihood does not close"
        elif hit:
            why_not[n] = "its 95 % interval reaches its lower bound"
    ident = report(info, bound, also=why_not)
    residual = problem.residual(values)
    pushed = _pushed_below_bound(residual, info, lower)
    n_free, n_known = len(free_names), len(free_names) + len(considered)
    given = _determined_only_given(
        jac[:, :n_free], jac[:, n_known:], free_names, exact_fixed, values, redchi, reference
    )
    conditional = {
        n: tuple(given[n]) for n in free_names if n not in ident.undetermined and given.get(n)
    }
    ident = dataclasses.replace(
        ident,
        advice=ident.advice
        + tuple(
            f"{n} is determined only because {', '.join(names)} "
            f"{'is' if len(names) == 1 else 'are'} fixed as exact: state how well with "
            f"--tolerance {names[0]}=PCT%, or its value is only as good as theirs"
            for n, names in conditional.items()
        ),
        determined_only_given=conditional,
    )
    params_out = {
        name: _estimate(
            name, values, free_names, guess, start, stderr, intervals, bound, pushed, ident, tol
        )
        for name in PARAMETER_NAMES
    }

    cov = info.cov
    sd = np.sqrt(np.clip(np.diag(cov), 1e-300, None))
    corr = np.where(np.isfinite(np.outer(stderr, stderr)), cov / np.outer(sd, sd), np.nan)
    null = fitted_noise(info.u[:, info.keep])
    ds_out, whiteness = _datasets(problem, values, datasets, residual, null)
    stats = Statistics(
        chi2=chi2,
        redchi=redchi,
        dof=dof,
        p_value=p_value(chi2, dof),
        n_points=problem.n_points,
        n_residuals=n_res,
        n_free=len(free_names),
        nfev=int(result.nfev),
        success=bool(result.success),
        message=str(result.message),
        covariance_scaled_by_redchi=redchi > 1.0,
        whiteness=tuple(whiteness),
        cross_validation=(
            _cross_validation(datasets, values, free_names, tol, max_nfev, reference)
            if cross_validate
            else ()
        ),
    )
    alphas = sorted({d.frf.alpha for d in datasets})
    outputs = sorted({d.frf.output for d in datasets})
    fitted = Parameters(**values)
    probes = blind_probes(
        lambda name, x, home: _constrained(
            problem, reference if home else values, free_names, name, x, max_nfev
        ),
        chi2,
        info,
        lower,
        reference,
    )
    derived_out = derived(fitted, info, alphas, what_to_measure(alphas, outputs), probes)
    warnings = warnings_for(stats, params_out, dict(zip(free_names, rel, strict=True)))
    return FitResult(
        parameters=params_out,
        correlation=Correlation(tuple(free_names), corr),
        identifiability=ident,
        statistics=stats,
        datasets=tuple(ds_out),
        derived=derived_out,
        warnings=tuple(warnings),
        verdict=verdict(params_out, derived_out, ident, warnings),
    )


def _estimate(
    name: str,
    values: Mapping[str, float],
    free: Sequence[str],
    guess: Parameters,
    start: Parameters,
    stderr: NDArray[np.float64],
    intervals: Mapping[str, tuple[float | None, float | None, bool, str]],
    bound: NDArray[np.bool_],
    pushed: NDArray[np.float64],
    ident: Identifiability,
    tolerance: Mapping[str, float],
) -> ParameterEstimate:
    """Return one parameter's record: a free one's interval and state, a fixed one's tolerance."""
    common = {
        "name": name,
        "value": values[name],
        "vary": name in free,
        "unit": PARAMETER_SPECS[name].unit,
        "start": float(getattr(guess, name)),
        "nominal": float(getattr(start, name)),
    }
    if name in free:
        i = list(free).index(name)
        lo, hi, _, kind = intervals[name]
        return ParameterEstimate(
            **common,
            stderr=float(stderr[i]),
            ci95=(lo, hi),
            interval=kind,  # type: ignore[arg-type]
            at_bound=bool(bound[i]),
            determined=name not in ident.undetermined,
            pushed_below_bound_se=float(pushed[i]) if bound[i] else None,
        )
    t = tolerance.get(name, 0.0)
    v = values[name]
    return ParameterEstimate(
        **common,
        stderr=t * v,
        ci95=(max(v * (1.0 - Z95 * t), lower_bound(name)), v * (1.0 + Z95 * t)),
        interval="tolerance" if t > 0 else None,
        at_bound=False,
        determined=None,
        tolerance_rel=t,
    )


def _determined_only_given(
    j_free: NDArray,
    j_fixed: NDArray,
    free: list[str],
    fixed: list[str],
    values: dict[str, float],
    redchi: float,
    reference: Mapping[str, float],
) -> dict[str, list[str]]:
    """For each free parameter, the exactly fixed ones it would not be determined without.

    Each fixed parameter in turn is freed in the information (no refit): a
    free parameter that is determined now, and would not be with it free,
    is determined only by the choice to fix it (dedicated data with k_theta
    fixed determine k_ag, at whatever value k_theta was fixed). ``j_fixed``
    holds the fixed parameters' Jacobian columns, in ``fixed`` order.
    """
    out: dict[str, list[str]] = {n: [] for n in free}
    if not fixed:
        return out
    base = analyse(j_free, free, values, redchi, reference=reference).determined()
    for j, name in enumerate(fixed):
        cols = np.column_stack([j_free, j_fixed[:, j]])
        wider = analyse(cols, free + [name], values, redchi, reference=reference).determined()
        for i, n in enumerate(free):
            if base[i] and not wider[i]:
                out[n].append(name)
    return out


def _pushed_below_bound(
    residual: NDArray[np.float64], info: Information, lower: NDArray[np.float64]
) -> NDArray[np.float64]:
    """How far, in standard errors, the unconstrained Gauss-Newton step goes below each bound.

    Positive where the data ask for a value the bound forbids: the step from
    the estimate, ``-(J^T J)^+ J^T r``, ends below the bound by that many
    standard errors. A parameter whose true value is at the bound lands there
    half the time with a step of under a standard error: that is no evidence.
    """
    step = info.gauss_newton_step(residual)
    se = info.stderr
    with np.errstate(invalid="ignore", divide="ignore"):
        return np.where(np.isfinite(se) & (se > 0), (lower - info.values - step) / se, 0.0)


def _constrained(
    problem: FitProblem,
    values: dict[str, float],
    free: Sequence[str],
    name: str,
    x: float,
    max_nfev: int,
) -> tuple[float, dict[str, float]] | None:
    """Refit with ``name`` held at ``x`` (from ``values``); (chi-square, values) or None."""
    trial = dict(values, **{name: x})
    others = [n for n in free if n != name]
    if not others:
        return float(np.sum(problem.residual(trial) ** 2)), trial
    best = _optimise(problem, [Parameters(**trial)], others, max(200, max_nfev // 10))
    if best is None:
        return None
    return float(best[1].chisqr), {k: float(best[1].params[k].value) for k in PARAMETER_NAMES}


def _tolerances(tolerance: Mapping[str, float], free: Sequence[str]) -> dict[str, float]:
    out = dict(DEFAULT_TOLERANCE)
    for name, t in tolerance.items():
        if name in free:
            raise FitError(
                f"--tolerance {name}: {name} is free; a tolerance is for a fixed parameter"
            )
        t = float(t)
        if not (math.isfinite(t) and 0.0 <= t <= 10.0):
            raise FitError(
                f"--tolerance {name}: expected a relative uncertainty in 0-1000 %, got {t:g}"
            )
        out[name] = t
    return {k: v for k, v in out.items() if v > 0 and k not in free}


def _intervals(
    problem: FitProblem,
    values: dict[str, float],
    free: list[str],
    info: Information,
    bound: NDArray[np.bool_],
    chi2: float,
    everywhere: bool,
    max_nfev: int,
) -> dict[str, tuple[float | None, float | None, bool, str]]:
    """Each free parameter's 95 % interval: (low, high, hit its bound, "wald" or "profile")."""
    stderr = info.stderr
    out = {}
    for i, name in enumerate(free):
        v, se = values[name], float(stderr[i])
        lo_b = lower_bound(name)
        if not math.isfinite(se) or se <= 0:
            out[name] = (
                (None, None, bool(bound[i]), "none")
                if not math.isfinite(se)
                else (v, v, False, "wald")
            )
            continue
        rel = se / info.scale[i]
        untrusted = rel > WALD_REL or bound[i] or v - lo_b < NEAR_BOUND_SE * se
        if (everywhere or untrusted) and rel < _PROFILE_MAX_REL:

            def rise(x: float, name: str = name) -> float:
                got = _constrained(problem, values, free, name, x, max_nfev)
                return (got[0] if got else math.inf) - chi2

            prof = profile_interval(rise, v, se, lower=lo_b, inflate=info.inflate)
            out[name] = (prof.low, prof.high, prof.hit_bound, "profile")
        elif rel < UNDETERMINED_REL or not untrusted:
            out[name] = (max(v - Z95 * se, lo_b), v + Z95 * se, False, "wald")
        else:
            out[name] = (None, None, bool(bound[i]), "none")
    return out


def _datasets(
    problem: FitProblem,
    values: dict[str, float],
    datasets: Sequence[Dataset],
    residual: NDArray,
    null: NDArray,
) -> tuple[list[DatasetFit], list[Whiteness]]:
    """Per dataset: its fit record, and the whiteness of its residuals across frequency."""
    out, whiteness, offset = [], [], 0
    for i, d in enumerate(datasets):
        n = len(d.frf)
        r = residual[offset : offset + 2 * n]
        drawn = null[:, offset : offset + 2 * n]
        offset += 2 * n
        c2 = float(np.sum(r**2))
        model = problem.model(values, i)
        data = d.frf.value
        spread = float(np.linalg.norm(data - data.mean())) if len(data) >= 2 else 0.0
        # one point, or points all alike, have no spread to normalise by
        fit_pct = (
            100.0 * (1.0 - float(np.linalg.norm(data - model)) / spread) if spread > 0 else None
        )
        order = np.argsort(d.frf.frequency_hz, kind="stable")
        rows = np.concatenate([order, n + order])
        q, q_dof, q_p = ljung_box(r[:n][order], r[n:][order], drawn[:, rows])
        whiteness.append(
            Whiteness(
                dataset=d.frf.dataset,
                output=d.frf.output,
                alpha=d.frf.alpha,
                statistic=q,
                dof=q_dof,
                p_value=q_p if math.isfinite(q_p) else None,
            )
        )
        out.append(
            DatasetFit(
                dataset=d.frf.dataset,
                output=d.frf.output,
                alpha=d.frf.alpha,
                unit=d.frf.unit,
                n_points=n,
                n_excluded=d.n_excluded,
                chi2=c2,
                redchi=c2 / (2 * n),
                nrmse_fit_pct=fit_pct,
                points=_points(values, d),
            )
        )
    return out, whiteness


def _cross_validation(
    datasets: Sequence[Dataset],
    values: dict[str, float],
    free: list[str],
    tolerance: Mapping[str, float],
    max_nfev: int,
    reference: Mapping[str, float],
) -> tuple[CrossValidation, ...]:
    """Leave each alpha out: refit on the rest, test the prediction of the left-out data."""
    alphas = sorted({d.frf.alpha for d in datasets})
    if len(alphas) < 2:
        return ()
    out = []
    for a in alphas:
        train = [d for d in datasets if d.frf.alpha != a]
        test = [d for d in datasets if d.frf.alpha == a]
        problem = FitProblem(train)
        n_res = 2 * problem.n_points
        best = (
            _optimise(problem, [Parameters(**values)], free, max_nfev)
            if n_res > len(free)
            else None
        )
        if best is None:
            continue
        trained = {k: float(best[1].params[k].value) for k in PARAMETER_NAMES}
        info = _information(
            problem,
            trained,
            free,
            tolerance,
            float(best[1].chisqr) / (n_res - len(free)),
            reference,
        )
        held = FitProblem(test)
        jac = _jacobian(held, trained, free + list(info.consider_names), reference)
        stat, dof = prediction_test(
            held.residual(trained), jac[:, : len(free)], info, jac[:, len(free) :]
        )
        p = p_value(stat, dof)
        out.append(
            CrossValidation(
                left_out_alpha=a,
                statistic=stat,
                dof=dof,
                normalised=stat / dof if dof > 0 else None,
                p_value=p if math.isfinite(p) else None,
            )
        )
    return tuple(out)


def _points(values: dict[str, float], d: Dataset) -> Points:
    """Every point of a dataset, used or not, with its quality and the fitted model there."""
    src = d.source if d.source is not None else d.frf
    used = d.used if d.used is not None else np.ones(len(src), dtype=bool)
    return Points(
        frequency_hz=src.frequency_hz,
        value=src.value,
        sigma=src.sigma,
        snr_db=src.snr_db,
        thd_pct=src.thd_pct,
        n_used=src.n_used,
        step=src.step,
        flags=tuple(tuple(f) for f in src.flags),
        used=used,
        model=FitProblem([type(d)(src, 0)]).model(values, 0),
    )
