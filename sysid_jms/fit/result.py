"""Running the fit and what it returns: values, uncertainty, identifiability, derived dynamics.

:func:`fit` runs lmfit's Levenberg-Marquardt from two starts (the FRF-feature
start and the given one) and keeps the better. At the optimum the Jacobian of
the weighted residual, in relative parameter units, gives the Fisher
information. Its singular values say how many parameter combinations the data
determine (rank and condition). The covariance is its inverse, scaled by the
reduced chi-square when that exceeds 1 (a model that misses the data has
wider intervals, never narrower). A parameter whose relative standard error
exceeds 50 % is named as not determined, with advice to fix it. Near-null
combinations are spelled out, e.g. only the sum of k_ag and k_theta.
Derived dynamics carry uncertainty propagated through the same covariance.
"""

from __future__ import annotations

import json
import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import lmfit
import numpy as np
from numpy.typing import NDArray

from .._files import write_text
from .._json import read_json as read_json_file
from ..exceptions import FitError, InputFileError, ParameterError
from ..frf import FrequencyResponse
from ..model import (
    OUTPUTS,
    PARAMETER_NAMES,
    PARAMETER_SPECS,
    Parameters,
    approximations,
    ideal_alpha,
    poles,
    zeros,
)
from ._schema import InvalidFitJson, check_fit_json
from .core import DEFAULT_FREE, FitProblem, initial_guess, lmfit_parameters, prepare

__all__ = ["FitResult", "fit"]

_Z95 = 1.959963984540054
_UNDETERMINED_REL = 0.5  # relative standard error above which a parameter is "not determined"


@dataclass(frozen=True)
class FitResult:
    """Everything a fit found, ready for FIT.json and for reports.

    Attributes
    ----------
    parameters : dict
        Name -> {"value", "stderr", "ci95", "vary", "start", "unit", "determined"}.
    correlation : dict
        {"names": free names, "matrix": correlation of their estimates}.
    identifiability : dict
        {"rank", "n_free", "condition", "undetermined", "combinations", "advice"}.
    statistics : dict
        Global chi-square, reduced chi-square, dof, points, evaluations, convergence.
    datasets : list of dict
        Per dataset: name, output, alpha, points used and excluded, chi-square,
        reduced chi-square, NRMSE fit %, and the points themselves.
    derived : dict
        Exact and approximate poles and zeros per alpha, and the ideal
        decoupling gain, each with its propagated standard error.
    provenance : dict
        Software version, time, and the inputs (paths, SHA-256, protocols).
    """

    parameters: dict[str, dict[str, Any]]
    correlation: dict[str, Any]
    identifiability: dict[str, Any]
    statistics: dict[str, Any]
    datasets: list[dict[str, Any]]
    derived: dict[str, Any] = field(default_factory=dict)
    provenance: dict[str, Any] = field(default_factory=dict)

    @classmethod
    def from_dict(cls, data: Mapping[str, Any]) -> FitResult:
        """Rebuild a result from FIT.json content (as written by :meth:`to_dict`).

        Every key the report and the CLI use is checked for its type and range
        (schema version 1); keys not known are kept and never used.

        Raises
        ------
        FitError
            One line naming the first key path that is missing or wrong, and
            what was expected there.
        """
        try:
            return cls._checked(data)
        except InvalidFitJson as exc:
            raise FitError(f"not a valid FIT.json: {exc}") from None

    @classmethod
    def _checked(cls, data: Any) -> FitResult:
        clean = check_fit_json(data)
        return cls(
            parameters=clean["parameters"],
            correlation=clean["correlation"],
            identifiability=clean["identifiability"],
            statistics=clean["statistics"],
            datasets=clean["datasets"],
            derived=clean["derived"],
            provenance=clean["provenance"],
        )

    @classmethod
    def read_json(cls, path: str | Path) -> FitResult:
        """Read a FIT.json.

        Only a regular file is read (a FIFO or a device is refused before a
        byte is read), of at most 64 MiB, as strict UTF-8 JSON (no NaN or
        Infinity literals).

        Raises
        ------
        InputFileError
            If the file is missing, not a regular file, too large, unreadable,
            not UTF-8 or not JSON.
        FitError
            If it is JSON but not a valid FIT.json: the message names the file,
            the key path and what was expected.
        """
        data = read_json_file(path, error=InputFileError, what="FIT.json")
        try:
            return cls._checked(data)
        except InvalidFitJson as exc:
            raise FitError(f"FIT.json {str(path)!r}: {exc}") from None

    @property
    def values(self) -> Parameters:
        """Fitted parameters as a Parameters record."""
        return Parameters(**{k: v["value"] for k, v in self.parameters.items()})

    def to_dict(self) -> dict[str, Any]:
        """Return the plain-JSON FIT.json content (NaN and inf become null)."""
        return _plain(
            {
                "format": "sysid_jms.fit",
                "schema_version": 1,
                "parameters": self.parameters,
                "correlation": self.correlation,
                "identifiability": self.identifiability,
                "statistics": self.statistics,
                "derived": self.derived,
                "datasets": self.datasets,
                "provenance": self.provenance,
            }
        )

    def write_json(self, path: str | Path) -> Path:
        """Write FIT.json atomically; never overwrite anything (a symlink included).

        What is written is first checked as it will be read back
        (:func:`~sysid_jms.fit._schema.check_fit_json`, as :meth:`read_json`
        does), so a FIT.json that ``report`` or ``model --params`` would refuse
        is never written.

        Raises
        ------
        FitError
            One line naming the key path, if the content would not read back
            (nothing is written).
        InputFileError
            One line, if something exists at ``path`` or it cannot be written
            (a read-only folder, a full disk).
        """
        data = self.to_dict()
        try:
            check_fit_json(data)
        except InvalidFitJson as exc:
            raise FitError(
                f"cannot write FIT.json {str(path)!r}: it would not read back ({exc})"
            ) from None
        text = json.dumps(data, indent=1, allow_nan=False)
        return write_text(path, text, error=InputFileError)


def _plain(obj: Any) -> Any:
    if isinstance(obj, dict):
        return {str(k): _plain(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [_plain(v) for v in obj]
    if isinstance(obj, (np.floating, float)):
        return float(obj) if math.isfinite(obj) else None
    if isinstance(obj, (np.integer,)):
        return int(obj)
    if isinstance(obj, np.bool_):
        return bool(obj)
    if isinstance(obj, np.ndarray):
        return _plain(obj.tolist())
    return obj


def fit(
    frfs: Sequence[FrequencyResponse],
    *,
    start: Parameters,
    free: Sequence[str] = DEFAULT_FREE,
    fixed: Mapping[str, float] | None = None,
    include_flagged: bool = False,
    profile: bool = False,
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
    include_flagged : bool, optional
        Fit flagged points too.
    profile : bool, optional
        Also compute profile-likelihood 95 % intervals (lmfit.conf_interval).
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
    unknown = sorted((set(free) | set(fixed)) - set(PARAMETER_NAMES))
    if unknown:
        raise FitError(f"unknown parameter {unknown[0]!r}; known: {', '.join(PARAMETER_NAMES)}")
    try:
        base = start.replace(**fixed)
    except ParameterError as exc:
        raise FitError(str(exc)) from None
    free_names = [n for n in PARAMETER_NAMES if n in set(free) and n not in fixed]
    if not free_names:
        raise FitError("nothing to fit: every parameter is fixed")
    datasets = prepare(frfs, include_flagged=include_flagged)
    problem = FitProblem(datasets)
    n_res = 2 * problem.n_points
    if n_res <= len(free_names):
        raise FitError(f"{problem.n_points} points cannot determine {len(free_names)} parameters")

    best = None
    for guess in (initial_guess(datasets, base, free_names), initial_guess([], base, free_names)):
        minimizer = lmfit.Minimizer(
            problem.lmfit_residual,
            lmfit_parameters(guess, free_names),
            scale_covar=False,
            nan_policy="raise",
        )
        try:
            result = minimizer.leastsq(max_nfev=max_nfev)
        except (ValueError, FloatingPointError, np.linalg.LinAlgError):
            continue
        if best is None or result.chisqr < best[1].chisqr:
            best = (minimizer, result, guess)
    if best is None:
        raise FitError("the fit failed from every start (the model gave no finite residual)")
    minimizer, result, guess = best
    values = {k: float(result.params[k].value) for k in PARAMETER_NAMES}
    fitted = Parameters(**values)
    dof = n_res - len(free_names)
    chi2 = float(result.chisqr)
    redchi = chi2 / dof

    jac = _jacobian(problem, values, free_names)
    scale = np.array([abs(values[n]) or 1.0 for n in free_names])
    info = _identifiability(jac * scale, free_names, values, redchi)
    ident = info.report
    cov = info.cov * np.outer(scale, scale)
    stderr = info.rel_sd * scale
    determined = set(free_names) - set(ident["undetermined"])

    profile_ci: dict[str, list[float]] = {}
    if profile and determined:
        try:
            ci = lmfit.conf_interval(minimizer, result, p_names=sorted(determined), sigmas=[0.95])
            profile_ci = {k: [v[0][1], v[-1][1]] for k, v in ci.items()}
        except (ValueError, RuntimeError, lmfit.minimizer.MinimizerException):
            profile_ci = {}

    params_out: dict[str, dict[str, Any]] = {}
    for name in PARAMETER_NAMES:
        vary = name in free_names
        entry: dict[str, Any] = {
            "value": values[name],
            "vary": vary,
            "unit": PARAMETER_SPECS[name].unit,
            "start": float(getattr(guess, name)),
            "nominal": float(getattr(start, name)),
        }
        if vary:
            i = free_names.index(name)
            entry["stderr"] = float(stderr[i])
            entry["ci95"] = [values[name] - _Z95 * stderr[i], values[name] + _Z95 * stderr[i]]
            entry["determined"] = name in determined
            if name in profile_ci:
                entry["ci95_profile"] = profile_ci[name]
        else:
            entry["stderr"] = 0.0
            entry["ci95"] = [values[name], values[name]]
            entry["determined"] = None
        params_out[name] = entry

    sd = np.sqrt(np.clip(np.diag(cov), 1e-300, None))
    corr = np.where(np.isfinite(np.outer(stderr, stderr)), cov / np.outer(sd, sd), np.nan)
    chi_by = problem.chi2_by_dataset(values)
    ds_out = []
    for i, (d, c2) in enumerate(zip(datasets, chi_by, strict=True)):
        model = problem.model(values, i)
        data = d.frf.value
        fit_pct = 100.0 * (1.0 - np.linalg.norm(data - model) / np.linalg.norm(data - data.mean()))
        ds_out.append(
            {
                "dataset": d.frf.dataset,
                "output": d.frf.output,
                "alpha": d.frf.alpha,
                "unit": d.frf.unit,
                "n_points": len(d.frf),
                "n_excluded": d.n_excluded,
                "chi2": c2,
                "redchi": c2 / (2 * len(d.frf)),
                "nrmse_fit_pct": float(fit_pct),
                "points": _points(problem, values, d),
            }
        )
    stats = {
        "chi2": chi2,
        "redchi": redchi,
        "dof": dof,
        "n_points": problem.n_points,
        "n_residuals": n_res,
        "n_free": len(free_names),
        "nfev": int(result.nfev),
        "success": bool(result.success),
        "message": str(result.message),
        "covariance_scaled_by_redchi": redchi > 1.0,
    }
    alphas = sorted({d.frf.alpha for d in datasets})
    return FitResult(
        parameters=params_out,
        correlation={"names": free_names, "matrix": corr},
        identifiability=ident,
        statistics=stats,
        datasets=ds_out,
        derived=_derived(fitted, free_names, cov, info.null * scale, alphas),
    )


def _points(problem: FitProblem, values: dict[str, float], d: Any) -> dict[str, Any]:
    """Every point of a dataset, used or not, with its quality and the fitted model there."""
    src = d.source if d.source is not None else d.frf
    used = d.used if d.used is not None else np.ones(len(src), dtype=bool)
    model = FitProblem([type(d)(src, 0)]).model(values, 0)
    return {
        "frequency_hz": src.frequency_hz,
        "re": src.value.real,
        "im": src.value.imag,
        "sigma": src.sigma,
        "snr_db": src.snr_db,
        "thd_pct": src.thd_pct,
        "n_used": src.n_used,
        "step": src.step,
        "flags": [list(f) for f in src.flags],
        "used": used,
        "model_re": model.real,
        "model_im": model.imag,
    }


def _jacobian(problem: FitProblem, values: dict[str, float], free: list[str]) -> NDArray:
    """D residual / d parameter by central differences (relative steps)."""
    cols = []
    for name in free:
        x = values[name]
        h = 1e-6 * abs(x) if x != 0 else 1e-9
        up = dict(values, **{name: x + h})
        down = dict(values, **{name: max(x - h, 0.0)})
        cols.append((problem.residual(up) - problem.residual(down)) / (up[name] - down[name]))
    return np.column_stack(cols)


@dataclass(frozen=True)
class _Information:
    """What the Fisher information says, in relative parameter units."""

    cov: NDArray  # pseudo-inverse: finite on the determined subspace (scaled by redchi >= 1)
    null: NDArray  # rows: directions the data do not determine at all
    rel_sd: NDArray  # relative standard error of each parameter (inf along null directions)
    report: dict[str, Any]


def _identifiability(
    jac_rel: NDArray, names: list[str], values: dict[str, float], redchi: float
) -> _Information:
    """Rank, condition and the undetermined directions of the Fisher information."""
    _, sv, vt = np.linalg.svd(jac_rel, full_matrices=False)
    smax = float(sv[0]) if sv.size else 0.0
    keep = sv > smax * 1e-8
    inflate = max(1.0, redchi)
    cov = (vt[keep].T / sv[keep] ** 2) @ vt[keep] * inflate
    null = vt[~keep]
    rel_sd = np.sqrt(np.diag(cov))
    if null.size:
        rel_sd = np.where(np.sum(null**2, axis=0) > 1e-6, np.inf, rel_sd)
    undetermined = [n for n, r in zip(names, rel_sd, strict=True) if not r < _UNDETERMINED_REL]
    weak = vt[(~keep) | (np.sqrt(inflate) / np.maximum(sv, 1e-300) > _UNDETERMINED_REL)]
    scale = np.array([abs(values[n]) or 1.0 for n in names])
    combos = [_describe(row, names) for row in _echelon(weak * scale)] if weak.size else []
    advice = [
        f"{n} is not determined by these data (relative standard error "
        f"{'infinite' if not math.isfinite(r) else f'{100 * r:.0f} %'}): fix it with "
        f"--fix {n}=VALUE, or add data that show it"
        for n, r in zip(names, rel_sd, strict=True)
        if n in undetermined
    ]
    report = {
        "rank": int(keep.sum()),
        "n_free": len(names),
        "condition": smax / float(sv[-1]) if sv.size and sv[-1] > 0 else math.inf,
        "singular_values": sv,
        "relative_stderr": dict(zip(names, rel_sd, strict=True)),
        "undetermined": undetermined,
        "combinations": [c for c in combos if c is not None],
        "advice": advice,
    }
    return _Information(cov, null, rel_sd, report)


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


def _describe(direction: NDArray, names: list[str]) -> dict[str, Any] | None:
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
    return {"parameters": involved, "note": note}


def _derived_values(p: Parameters, alphas: list[float]) -> dict[str, float]:
    out: dict[str, float] = {}
    for a in alphas:
        key = f"alpha={a:g}"
        for i, r in enumerate(poles(p)):
            out[f"{key}/poles/{i}/frequency_hz"] = r.frequency_hz
            out[f"{key}/poles/{i}/damping_ratio"] = r.damping_ratio
        for name in OUTPUTS:
            for i, r in enumerate(zeros(p, name, alpha=a)):
                out[f"{key}/zeros/{name}/{i}/frequency_hz"] = r.frequency_hz
                out[f"{key}/zeros/{name}/{i}/damping_ratio"] = r.damping_ratio
        for name, v in approximations(p, alpha=a).items():
            out[f"{key}/approx_hz/{name}"] = v
    for name, v in ideal_alpha(p).items():
        out[f"ideal_alpha/{name}"] = v
    return out


def _derived(
    p: Parameters, free: list[str], cov: NDArray, null: NDArray, alphas: list[float]
) -> dict[str, Any]:
    """Propagate the covariance into the derived dynamics (central differences).

    A quantity that changes along a direction the data do not determine gets an
    infinite standard error; one that does not (e.g. a zero that depends only on
    k_ag + k_theta, when only their sum is known) keeps a finite one.
    """
    base = _derived_values(p, alphas)
    grads = {k: np.zeros(len(free)) for k in base}
    for j, name in enumerate(free):
        x = getattr(p, name)
        h = 1e-6 * abs(x) if x != 0 else 1e-9
        up = _derived_values(p.replace(**{name: x + h}), alphas)
        down = _derived_values(p.replace(**{name: max(x - h, 0.0)}), alphas)
        for k in base:
            if k in up and k in down:
                grads[k][j] = (up[k] - down[k]) / (x + h - max(x - h, 0.0))
            else:
                grads[k][j] = np.nan
    out: dict[str, Any] = {}
    for k, v in base.items():
        g = grads[k]
        if not np.all(np.isfinite(g)):
            err = math.nan
        elif null.size and np.any(
            np.abs(null @ g) > 1e-4 * max(np.abs(g).max(), 1e-300) * np.linalg.norm(null, axis=1)
        ):
            err = math.inf
        else:
            err = math.sqrt(max(float(g @ cov @ g), 0.0))
        node = out
        parts = k.split("/")
        for part in parts[:-1]:
            node = node.setdefault(part, {})
        node[parts[-1]] = {"value": v, "stderr": err}
    return _lists(out)


def _lists(node: Any) -> Any:
    """Turn dicts keyed "0", "1", ... into lists."""
    if isinstance(node, dict):
        node = {k: _lists(v) for k, v in node.items()}
        if node and all(k.isdigit() for k in node):
            return [node[str(i)] for i in range(len(node))]
    return node
