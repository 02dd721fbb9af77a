"""The typed records of a fit: parameter estimates, derived roots, dataset fits, statistics.

Each is a frozen dataclass, checked on construction. FIT.json content
becomes records in :meth:`~sysid_jms.fit.FitResult.from_dict` (after
:func:`~sysid_jms.fit._schema.check_fit_json` has checked it key by key) and
records become JSON in :meth:`~sysid_jms.fit.FitResult.to_dict`: each record's
``from_json`` takes checked content, and ``to_json`` gives it back. Nothing
else converts: the fit builds records, the report, the CLI and batch read
their attributes.
"""

from __future__ import annotations

import math
from collections.abc import Iterator, Mapping, Sequence
from dataclasses import dataclass, field
from typing import Any, Literal, get_args

import numpy as np
from numpy.typing import NDArray

from ..frf import OUTPUT_UNITS, FrequencyResponse
from ..model import PARAMETER_SPECS

__all__ = [
    "APPROXIMATIONS",
    "AlphaDynamics",
    "Combination",
    "Correlation",
    "CrossValidation",
    "DatasetFit",
    "Derived",
    "HeldAngle",
    "IdealGain",
    "Identifiability",
    "IntervalKind",
    "MeasuredRoot",
    "ParameterEstimate",
    "Points",
    "Quantity",
    "Root",
    "Statistics",
    "Verdict",
    "VerdictStatus",
    "Whiteness",
]

IntervalKind = Literal["wald", "profile", "tolerance", "none"]
VerdictStatus = Literal["ok", "warnings", "undetermined"]
#: The paper's approximations: low-frequency pole (eq. 14), zero (15), mid-range zero (21).
APPROXIMATIONS = ("lfp", "lfz", "mrz")


def _opt_float(x: Any) -> float | None:
    return None if x is None else float(x)


def _opt_int(x: Any) -> int | None:
    return None if x is None else int(x)


def _check(ok: bool, what: str) -> None:
    if not ok:
        raise ValueError(what)


def _stderr_ok(x: float | None) -> bool:
    return x is None or (math.isfinite(x) and x >= 0) or x == math.inf


@dataclass(frozen=True)
class Quantity:
    """A derived quantity: value, standard error, whether the data determine it.

    Attributes
    ----------
    value : float or None
        None where the model has no such root at these parameters.
    stderr : float or None
        Propagated standard error; None when not determined.
    determined : bool
    advice : str or None
        What to measure instead, when not determined.
    """

    value: float | None
    stderr: float | None
    determined: bool
    advice: str | None = None

    def __post_init__(self) -> None:
        _check(_stderr_ok(self.stderr), f"stderr must be >= 0 or None, got {self.stderr}")
        _check(not (self.determined and self.stderr is None), "a determined quantity has a stderr")

    def interval95(self) -> tuple[float, float] | None:
        """Return the 95 % Wald interval, or None when not determined."""
        if not self.determined or self.value is None or self.stderr is None:
            return None
        half = 1.959963984540054 * self.stderr
        return self.value - half, self.value + half

    @classmethod
    def from_json(cls, d: Mapping[str, Any]) -> Quantity:
        """Build the record from checked FIT.json content."""
        stderr = _opt_float(d["stderr"])
        determined = bool(d.get("determined", True)) and stderr is not None  # none: not known
        return cls(
            _opt_float(d["value"]),
            stderr if determined else None,
            determined,
            d.get("advice"),
        )

    def to_json(self) -> dict[str, Any]:
        """Return the record as FIT.json content."""
        return {
            "value": self.value,
            "stderr": self.stderr,
            "determined": self.determined,
            "advice": self.advice,
        }


@dataclass(frozen=True)
class MeasuredRoot:
    """A pole or zero read off a measured FRF by a local rational fit, with standard errors."""

    frequency_hz: float
    frequency_se: float
    damping_ratio: float
    damping_se: float

    def __post_init__(self) -> None:
        _check(self.frequency_hz > 0, f"a root's frequency is > 0, got {self.frequency_hz}")


@dataclass(frozen=True)
class Root:
    """A pole or zero: its natural frequency and damping ratio."""

    frequency_hz: Quantity
    damping_ratio: Quantity

    @classmethod
    def from_json(cls, d: Mapping[str, Any]) -> Root:
        """Build the record from checked FIT.json content."""
        return cls(Quantity.from_json(d["frequency_hz"]), Quantity.from_json(d["damping_ratio"]))

    def to_json(self) -> dict[str, Any]:
        """Return the record as FIT.json content."""
        return {
            "frequency_hz": self.frequency_hz.to_json(),
            "damping_ratio": self.damping_ratio.to_json(),
        }


@dataclass(frozen=True)
class AlphaDynamics:
    """The derived dynamics at one decoupling gain.

    Attributes
    ----------
    alpha : float
    poles : tuple of Root
        Exact poles (they do not depend on alpha).
    zeros : mapping
        Output -> its exact zeros.
    approx_hz : mapping
        ``lfp``, ``lfz``, ``mrz`` -> the paper's approximation (eqs. 14, 15, 21).
    exact_roots : mapping
        The same names -> the exact root each approximation stands for (the
        nearest complex pair: a pole for ``lfp``, a zero of the measured
        tension for ``lfz`` and ``mrz``), with its own standard errors. Absent
        from FIT.json files written before it was added: then empty.
    """

    alpha: float
    poles: tuple[Root, ...] = ()
    zeros: Mapping[str, tuple[Root, ...]] = field(default_factory=dict)
    approx_hz: Mapping[str, Quantity] = field(default_factory=dict)
    exact_roots: Mapping[str, Root] = field(default_factory=dict)

    def __post_init__(self) -> None:
        _check(
            math.isfinite(self.alpha) and self.alpha >= 0, f"alpha must be >= 0, got {self.alpha}"
        )
        unknown = set(self.exact_roots) - set(APPROXIMATIONS)
        _check(not unknown, f"exact_roots: unknown approximation {sorted(unknown)}")

    @property
    def key(self) -> str:
        """The FIT.json key, e.g. ``alpha=1.5``."""
        return f"alpha={self.alpha:g}"

    def quantities(self) -> Iterator[Quantity]:
        """Every quantity at this alpha."""
        for root in self.poles + tuple(r for rs in self.zeros.values() for r in rs):
            yield root.frequency_hz
            yield root.damping_ratio
        yield from self.approx_hz.values()
        for root in self.exact_roots.values():
            yield root.frequency_hz
            yield root.damping_ratio

    @classmethod
    def from_json(cls, key: str, d: Mapping[str, Any]) -> AlphaDynamics:
        """Build the record from checked FIT.json content."""
        return cls(
            alpha=float(key.partition("=")[2]),
            poles=tuple(Root.from_json(r) for r in d.get("poles", [])),
            zeros={k: tuple(Root.from_json(r) for r in v) for k, v in d.get("zeros", {}).items()},
            approx_hz={k: Quantity.from_json(v) for k, v in d.get("approx_hz", {}).items()},
            exact_roots={
                k: Root.from_json(v)
                for k, v in d.get("exact_roots", {}).items()
                if k in APPROXIMATIONS
            },
        )

    def to_json(self) -> dict[str, Any]:
        """Return the record as FIT.json content."""
        out: dict[str, Any] = {
            "poles": [r.to_json() for r in self.poles],
            "zeros": {k: [r.to_json() for r in v] for k, v in self.zeros.items()},
            "approx_hz": {k: q.to_json() for k, q in self.approx_hz.items()},
        }
        if self.exact_roots:
            out["exact_roots"] = {k: r.to_json() for k, r in self.exact_roots.items()}
        return out


@dataclass(frozen=True)
class IdealGain:
    """The ideal decoupling gain: exact (the numerator of eq. 11 at DC) and eq. 23's."""

    exact: Quantity
    approx: Quantity

    def __post_init__(self) -> None:
        for q in (self.exact, self.approx):
            _check(
                q.value is not None and q.value > 0,
                f"the ideal decoupling gain must be > 0, got {q.value}",
            )


@dataclass(frozen=True)
class Derived:
    """Every derived quantity of a fit: the dynamics per alpha, and the ideal gain.

    Attributes
    ----------
    alphas : tuple of AlphaDynamics
        One per decoupling gain in the data, in increasing alpha.
    ideal_alpha : IdealGain or None
        None in a FIT.json that has none.
    """

    alphas: tuple[AlphaDynamics, ...] = ()
    ideal_alpha: IdealGain | None = None

    def __post_init__(self) -> None:
        keys = [a.key for a in self.alphas]
        _check(len(set(keys)) == len(keys), f"derived: an alpha appears twice in {keys}")

    def at(self, alpha: float) -> AlphaDynamics | None:
        """Return the dynamics at this alpha, or None."""
        return next((a for a in self.alphas if a.alpha == alpha), None)

    def quantities(self) -> Iterator[Quantity]:
        """Every derived quantity."""
        for a in self.alphas:
            yield from a.quantities()
        if self.ideal_alpha is not None:
            yield self.ideal_alpha.exact
            yield self.ideal_alpha.approx

    @classmethod
    def from_json(cls, d: Mapping[str, Any]) -> Derived:
        """Build the record from checked FIT.json content."""
        alphas = [AlphaDynamics.from_json(k, v) for k, v in d.items() if k.startswith("alpha=")]
        ia = d.get("ideal_alpha") or {}
        gain = (
            IdealGain(Quantity.from_json(ia["exact"]), Quantity.from_json(ia["approx"]))
            if ia
            else None
        )
        return cls(tuple(sorted(alphas, key=lambda a: a.alpha)), gain)

    def to_json(self) -> dict[str, Any]:
        """Return the record as FIT.json content."""
        out: dict[str, Any] = {a.key: a.to_json() for a in self.alphas}
        if self.ideal_alpha is not None:
            out["ideal_alpha"] = {
                "approx": self.ideal_alpha.approx.to_json(),
                "exact": self.ideal_alpha.exact.to_json(),
            }
        return out


@dataclass(frozen=True)
class ParameterEstimate:
    """One parameter of the fit, free or fixed.

    Attributes
    ----------
    name, unit : str
    value, start, nominal : float
        The estimate (or the fixed value), the start it was fitted from, and
        the preset value it is compared with.
    vary : bool
        Free (fitted) or fixed.
    stderr : float or None
        Standard error; for a fixed parameter, its stated tolerance times its value.
    ci95 : tuple
        (low, high) 95 % interval; either end None where a profile does not close.
    interval : {"wald", "profile", "tolerance", "none"} or None
        How ``ci95`` was found; None for a fixed parameter taken as exact.
    at_bound : bool
        At its lower bound, or within one standard error of it.
    determined : bool or None
        Whether the data determine it; None for a fixed parameter.
    tolerance_rel : float or None
        A fixed parameter's relative standard uncertainty.
    pushed_below_bound_se : float or None
        At a bound: how many standard errors below it the data ask for.
    """

    name: str
    value: float
    vary: bool
    unit: str
    start: float
    nominal: float
    stderr: float | None
    ci95: tuple[float | None, float | None]
    interval: IntervalKind | None
    at_bound: bool
    determined: bool | None
    tolerance_rel: float | None = None
    pushed_below_bound_se: float | None = None

    def __post_init__(self) -> None:
        _check(self.name in PARAMETER_SPECS, f"unknown parameter {self.name!r}")
        _check(_stderr_ok(self.stderr), f"{self.name}: stderr must be >= 0, got {self.stderr}")
        _check(len(self.ci95) == 2, f"{self.name}: ci95 is a (low, high) pair")
        _check(
            self.interval is None or self.interval in get_args(IntervalKind),
            f"{self.name}: unknown interval kind {self.interval!r}",
        )
        _check(
            self.vary or self.determined is None,
            f"{self.name}: a fixed parameter is not determined",
        )

    @classmethod
    def from_json(cls, name: str, d: Mapping[str, Any]) -> ParameterEstimate:
        """Build the record from checked FIT.json content."""
        profile = d.get("ci95_profile")  # schema 1, with --profile
        lo, hi = profile or d["ci95"]
        interval = d.get("interval")
        if interval is None and d["vary"]:
            interval = "profile" if profile else "wald" if d["stderr"] is not None else "none"
        return cls(
            name=name,
            value=float(d["value"]),
            vary=bool(d["vary"]),
            unit=d.get("unit", PARAMETER_SPECS[name].unit),
            start=float(d.get("start", d["value"])),
            nominal=float(d["nominal"]),
            stderr=_opt_float(d["stderr"]),
            ci95=(_opt_float(lo), _opt_float(hi)),
            interval=interval,
            at_bound=bool(d.get("at_bound", False)),
            determined=d["determined"] if d["vary"] else None,
            tolerance_rel=_opt_float(d.get("tolerance_rel")),
            pushed_below_bound_se=_opt_float(d.get("pushed_below_bound_se")),
        )

    def to_json(self) -> dict[str, Any]:
        """Return the record as FIT.json content."""
        out: dict[str, Any] = {
            "value": self.value,
            "vary": self.vary,
            "unit": self.unit,
            "start": self.start,
            "nominal": self.nominal,
            "stderr": self.stderr,
            "ci95": list(self.ci95),
            "interval": self.interval,
        }
        if not self.vary:
            out["tolerance_rel"] = self.tolerance_rel or 0.0
        out["at_bound"] = self.at_bound
        if self.pushed_below_bound_se is not None:
            out["pushed_below_bound_se"] = self.pushed_below_bound_se
        out["determined"] = self.determined
        return out


@dataclass(frozen=True, eq=False)
class Points:
    """Every point of a dataset, used by the fit or not, with its quality and the model there.

    Arrays are read-only. ``sigma`` is inf where it is unknown (null in
    FIT.json, for a point that was not fitted); ``snr_db`` and ``thd_pct`` are
    NaN where unknown.
    """

    frequency_hz: NDArray[np.float64]
    value: NDArray[np.complex128]
    sigma: NDArray[np.float64]
    snr_db: NDArray[np.float64]
    thd_pct: NDArray[np.float64]
    n_used: NDArray[np.int64]
    step: NDArray[np.int64]
    flags: tuple[tuple[str, ...], ...]
    used: NDArray[np.bool_]
    model: NDArray[np.complex128]

    def __post_init__(self) -> None:
        n = len(self.frequency_hz)
        for name in ("value", "sigma", "snr_db", "thd_pct", "n_used", "step", "used", "model"):
            arr = np.array(getattr(self, name), copy=True)
            _check(arr.shape == (n,), f"points/{name}: expected {n} values, got shape {arr.shape}")
            arr.flags.writeable = False
            object.__setattr__(self, name, arr)
        f = np.array(self.frequency_hz, dtype=float, copy=True)
        f.flags.writeable = False
        object.__setattr__(self, "frequency_hz", f)
        _check(len(self.flags) == n, f"points/flags: expected {n} entries, got {len(self.flags)}")

    def __len__(self) -> int:
        return len(self.frequency_hz)

    @classmethod
    def from_json(cls, d: Mapping[str, Any]) -> Points:
        """Build the record from checked FIT.json content."""

        def floats(key: str, missing: float) -> NDArray[np.float64]:
            return np.array([missing if x is None else x for x in d[key]], dtype=float)

        return cls(
            frequency_hz=np.asarray(d["frequency_hz"], dtype=float),
            value=np.asarray(d["re"], dtype=float) + 1j * np.asarray(d["im"], dtype=float),
            sigma=floats("sigma", math.inf),
            snr_db=floats("snr_db", math.nan),
            thd_pct=floats("thd_pct", math.nan),
            n_used=np.asarray(d["n_used"], dtype=np.int64),
            step=np.asarray(d["step"], dtype=np.int64),
            flags=tuple(tuple(f) for f in d["flags"]),
            used=np.asarray(d["used"], dtype=bool),
            model=np.asarray(d["model_re"], dtype=float)
            + 1j * np.asarray(d["model_im"], dtype=float),
        )

    def to_json(self) -> dict[str, Any]:
        """Return the record as FIT.json content."""
        return {
            "frequency_hz": self.frequency_hz,
            "re": self.value.real,
            "im": self.value.imag,
            "sigma": self.sigma,
            "snr_db": self.snr_db,
            "thd_pct": self.thd_pct,
            "n_used": self.n_used,
            "step": self.step,
            "flags": [list(f) for f in self.flags],
            "used": self.used,
            "model_re": self.model.real,
            "model_im": self.model.imag,
        }


@dataclass(frozen=True, eq=False)
class DatasetFit:
    """How the model fits one dataset (one output at one alpha)."""

    dataset: str
    output: str
    alpha: float
    unit: str
    n_points: int
    n_excluded: int
    chi2: float | None
    redchi: float
    nrmse_fit_pct: float | None
    points: Points

    def __post_init__(self) -> None:
        _check(self.output in OUTPUT_UNITS, f"unknown output {self.output!r}")
        _check(
            self.unit == OUTPUT_UNITS[self.output],
            f"{self.output}: unit must be {OUTPUT_UNITS[self.output]!r}",
        )

    def frf(self) -> FrequencyResponse:
        """Return the fitted points as a FrequencyResponse (for the measured dynamics)."""
        p = self.points
        n = len(p)
        frf = FrequencyResponse(
            dataset=self.dataset,
            alpha=self.alpha,
            output=self.output,  # type: ignore[arg-type]
            frequency_hz=p.frequency_hz,
            value=p.value,
            sigma=p.sigma,
            snr_db=np.nan_to_num(p.snr_db),
            thd_pct=np.nan_to_num(p.thd_pct),
            n_used=p.n_used,
            flags=p.flags,
            step=p.step,
            window_start_s=np.zeros(n),
            window_stop_s=np.zeros(n),
        )
        return frf.select(p.used)

    @classmethod
    def from_json(cls, d: Mapping[str, Any]) -> DatasetFit:
        """Build the record from checked FIT.json content."""
        points = Points.from_json(d["points"])
        return cls(
            dataset=d["dataset"],
            output=d["output"],
            alpha=float(d["alpha"]),
            unit=d["unit"],
            n_points=int(d.get("n_points", int(points.used.sum()))),
            n_excluded=int(d.get("n_excluded", int((~points.used).sum()))),
            chi2=_opt_float(d.get("chi2")),
            redchi=float(d["redchi"]),
            nrmse_fit_pct=_opt_float(d.get("nrmse_fit_pct")),
            points=points,
        )

    def to_json(self) -> dict[str, Any]:
        """Return the record as FIT.json content."""
        out: dict[str, Any] = {
            "dataset": self.dataset,
            "output": self.output,
            "alpha": self.alpha,
            "unit": self.unit,
            "n_points": self.n_points,
            "n_excluded": self.n_excluded,
        }
        if self.chi2 is not None:
            out["chi2"] = self.chi2
        out |= {"redchi": self.redchi, "nrmse_fit_pct": self.nrmse_fit_pct}
        out["points"] = self.points.to_json()
        return out


def _p_ok(p: float | None) -> None:
    _check(p is None or 0.0 <= p <= 1.0, f"a p-value must be in [0, 1], got {p}")


@dataclass(frozen=True)
class Whiteness:
    """Ljung-Box test of one dataset's normalised residuals across frequency."""

    dataset: str
    output: str
    alpha: float
    statistic: float | None
    dof: int | None
    p_value: float | None

    def __post_init__(self) -> None:
        _p_ok(self.p_value)

    @classmethod
    def from_json(cls, d: Mapping[str, Any]) -> Whiteness:
        """Build the record from checked FIT.json content."""
        return cls(
            str(d.get("dataset", "")),
            str(d.get("output", "")),
            float(d.get("alpha", 0.0)),
            _opt_float(d.get("statistic")),
            _opt_int(d.get("dof")),
            _opt_float(d.get("p_value")),
        )

    def to_json(self) -> dict[str, Any]:
        """Return the record as FIT.json content."""
        return _without_none(
            {
                "dataset": self.dataset,
                "output": self.output,
                "alpha": self.alpha,
                "statistic": self.statistic,
                "dof": self.dof,
                "p_value": self.p_value,
            },
            ("dof",),
        )


@dataclass(frozen=True)
class CrossValidation:
    """Prediction of one alpha's data by a fit of the others."""

    left_out_alpha: float
    statistic: float | None
    dof: int | None
    normalised: float | None
    p_value: float | None

    def __post_init__(self) -> None:
        _p_ok(self.p_value)

    @classmethod
    def from_json(cls, d: Mapping[str, Any]) -> CrossValidation:
        """Build the record from checked FIT.json content."""
        return cls(
            float(d.get("left_out_alpha", math.nan)),
            _opt_float(d.get("statistic")),
            _opt_int(d.get("dof")),
            _opt_float(d.get("normalised")),
            _opt_float(d.get("p_value")),
        )

    def to_json(self) -> dict[str, Any]:
        """Return the record as FIT.json content."""
        return _without_none(
            {
                "left_out_alpha": self.left_out_alpha,
                "statistic": self.statistic,
                "dof": self.dof,
                "normalised": self.normalised,
                "p_value": self.p_value,
            },
            ("dof",),
        )


@dataclass(frozen=True)
class Statistics:
    """Goodness of fit: chi-square and its test, the optimiser, whiteness, cross-validation.

    Fields that a schema-1 FIT.json may lack are None (or empty) there.
    """

    chi2: float
    redchi: float
    n_points: int
    n_free: int
    dof: int | None = None
    p_value: float | None = None
    n_residuals: int | None = None
    nfev: int | None = None
    success: bool | None = None
    message: str | None = None
    covariance_scaled_by_redchi: bool | None = None
    whiteness: tuple[Whiteness, ...] = ()
    cross_validation: tuple[CrossValidation, ...] = ()

    def __post_init__(self) -> None:
        _check(self.chi2 >= 0 and self.redchi >= 0, "chi-square must be >= 0")
        _check(
            self.p_value is None or 0 <= self.p_value <= 1, f"p-value {self.p_value} not in [0, 1]"
        )

    @classmethod
    def from_json(cls, d: Mapping[str, Any]) -> Statistics:
        """Build the record from checked FIT.json content."""
        return cls(
            chi2=float(d["chi2"]),
            redchi=float(d["redchi"]),
            n_points=int(d["n_points"]),
            n_free=int(d["n_free"]),
            dof=_opt_int(d.get("dof")),
            p_value=_opt_float(d.get("p_value")),
            n_residuals=_opt_int(d.get("n_residuals")),
            nfev=_opt_int(d.get("nfev")),
            success=d.get("success"),
            message=d.get("message"),
            covariance_scaled_by_redchi=d.get("covariance_scaled_by_redchi"),
            whiteness=tuple(Whiteness.from_json(w) for w in d.get("whiteness", [])),
            cross_validation=tuple(
                CrossValidation.from_json(c) for c in d.get("cross_validation", [])
            ),
        )

    def to_json(self) -> dict[str, Any]:
        """Return the record as FIT.json content."""
        out = {
            "chi2": self.chi2,
            "redchi": self.redchi,
            "dof": self.dof,
            "p_value": self.p_value,
            "n_points": self.n_points,
            "n_residuals": self.n_residuals,
            "n_free": self.n_free,
            "nfev": self.nfev,
            "success": self.success,
            "message": self.message,
            "covariance_scaled_by_redchi": self.covariance_scaled_by_redchi,
            "whiteness": [w.to_json() for w in self.whiteness],
            "cross_validation": [c.to_json() for c in self.cross_validation],
        }
        return _without_none(
            out, ("dof", "n_residuals", "nfev", "success", "message", "covariance_scaled_by_redchi")
        )


@dataclass(frozen=True)
class Combination:
    """A combination of parameters the data leave free, and what it means in words."""

    note: str
    parameters: Mapping[str, float] = field(default_factory=dict)

    @classmethod
    def from_json(cls, d: Mapping[str, Any]) -> Combination:
        """Build the record from checked FIT.json content."""
        return cls(d["note"], dict(d.get("parameters", {})))

    def to_json(self) -> dict[str, Any]:
        """Return the record as FIT.json content."""
        return {"parameters": dict(self.parameters), "note": self.note}


@dataclass(frozen=True)
class Identifiability:
    """What the data determine: rank, condition, undetermined parameters and why.

    Attributes
    ----------
    rank, n_free : int or None
    condition : float or None
        Condition number of the scaled Jacobian (inf when rank-deficient).
    singular_values : tuple of float
    relative_stderr, scale : mapping
        Per free parameter: its stderr over its reference scale, and that scale.
    undetermined, at_bound : tuple of str
    combinations : tuple of Combination
    advice : tuple of str
    determined_only_given : mapping
        Free parameter -> the exactly fixed parameters it is determined only given.
    consider : mapping
        Fixed parameter with a tolerance -> {free parameter: ``d estimate / d
        fixed value``}: how the estimates move with the fixed value, which the
        model bands need for the cross-covariance (empty in older files).
    """

    rank: int | None = None
    n_free: int | None = None
    condition: float | None = None
    singular_values: tuple[float, ...] = ()
    relative_stderr: Mapping[str, float | None] = field(default_factory=dict)
    scale: Mapping[str, float] = field(default_factory=dict)
    undetermined: tuple[str, ...] = ()
    at_bound: tuple[str, ...] = ()
    combinations: tuple[Combination, ...] = ()
    advice: tuple[str, ...] = ()
    determined_only_given: Mapping[str, tuple[str, ...]] = field(default_factory=dict)
    consider: Mapping[str, Mapping[str, float]] = field(default_factory=dict)

    @classmethod
    def from_json(cls, d: Mapping[str, Any]) -> Identifiability:
        """Build the record from checked FIT.json content."""
        return cls(
            rank=_opt_int(d.get("rank")),
            n_free=_opt_int(d.get("n_free")),
            condition=_opt_float(d.get("condition")),
            singular_values=tuple(
                math.inf if s is None else float(s) for s in d.get("singular_values", [])
            ),
            relative_stderr={k: _opt_float(v) for k, v in d.get("relative_stderr", {}).items()},
            scale={k: float(v) for k, v in d.get("scale", {}).items()},
            undetermined=tuple(d.get("undetermined", [])),
            at_bound=tuple(d.get("at_bound", [])),
            combinations=tuple(Combination.from_json(c) for c in d.get("combinations", [])),
            advice=tuple(d.get("advice", [])),
            determined_only_given={
                k: tuple(v) for k, v in d.get("determined_only_given", {}).items()
            },
            consider={
                k: {n: float(x) for n, x in v.items()} for k, v in d.get("consider", {}).items()
            },
        )

    def to_json(self) -> dict[str, Any]:
        """Return the record as FIT.json content."""
        out = {
            "rank": self.rank,
            "n_free": self.n_free,
            "condition": self.condition,
            "singular_values": list(self.singular_values),
            "relative_stderr": dict(self.relative_stderr),
            "scale": dict(self.scale),
            "undetermined": list(self.undetermined),
            "at_bound": list(self.at_bound),
            "combinations": [c.to_json() for c in self.combinations],
            "advice": list(self.advice),
            "determined_only_given": {k: list(v) for k, v in self.determined_only_given.items()},
        }
        if self.consider:
            out["consider"] = {k: dict(v) for k, v in self.consider.items()}
        return _without_none(out, ("rank", "n_free"))


@dataclass(frozen=True, eq=False)
class Correlation:
    """Correlation of the free parameters' estimates (NaN where a stderr is infinite)."""

    names: tuple[str, ...]
    matrix: NDArray[np.float64]

    def __post_init__(self) -> None:
        m = np.array(self.matrix, dtype=float, copy=True).reshape(len(self.names), len(self.names))
        m.flags.writeable = False
        object.__setattr__(self, "matrix", m)
        object.__setattr__(self, "names", tuple(self.names))

    @classmethod
    def from_json(cls, d: Mapping[str, Any]) -> Correlation:
        """Build the record from checked FIT.json content."""
        n = len(d["names"])
        m = [[math.nan if x is None else x for x in row] for row in d["matrix"]]
        return cls(tuple(d["names"]), np.asarray(m, dtype=float).reshape(n, n))

    def to_json(self) -> dict[str, Any]:
        """Return the record as FIT.json content."""
        return {"names": list(self.names), "matrix": self.matrix}


@dataclass(frozen=True)
class Verdict:
    """The fit's verdict: its status, the ideal gain when determined, and summary lines."""

    status: VerdictStatus
    ideal_alpha: float | None
    lines: tuple[str, ...] = ()

    def __post_init__(self) -> None:
        _check(self.status in get_args(VerdictStatus), f"unknown verdict status {self.status!r}")

    @classmethod
    def from_json(cls, d: Mapping[str, Any]) -> Verdict:
        """Build the record from checked FIT.json content."""
        return cls(d["status"], _opt_float(d["ideal_alpha"]), tuple(d["lines"]))

    def to_json(self) -> dict[str, Any]:
        """Return the record as FIT.json content."""
        return {"status": self.status, "ideal_alpha": self.ideal_alpha, "lines": list(self.lines)}


@dataclass(frozen=True)
class HeldAngle:
    """The operating point of a fit at one joint angle (a sweep across angles).

    Attributes
    ----------
    angle_deg : float
        Joint angle the data were measured at [deg].
    rho : float or None
        The moment-arm ratio r_ag / r_ant the rig measured there: the one
        the decoupled data's paper gain ``alpha_physical / rho`` was
        converted with (several decoupled sweeps' ratios combined by
        :func:`~sysid_jms.frf.archive.combine_ratios`; with dedicated data
        only, theirs). None when the rig gave none.
    rho_sigma : float or None
        Standard uncertainty of ``rho``. The physical ideal gain ``rho
        alpha*`` does not depend on it (with one decoupled sweep the ratio
        cancels: docs/fit.md); the fitted k_ag and k_theta do, and their
        intervals leave it out.
    r_ant_m : float or None
        The antagonist's moment arm measured there [m] (the position's
        scale: x_EL = r_ant d theta).
    alpha_physical : tuple of float
        The actuators' gains of the data (agonist velocity over the
        antagonist's), one per distinct sweep, in input order.
    """

    angle_deg: float
    rho: float | None = None
    rho_sigma: float | None = None
    r_ant_m: float | None = None
    alpha_physical: tuple[float, ...] = ()

    def __post_init__(self) -> None:
        _check(math.isfinite(self.angle_deg), f"angle_deg must be finite, got {self.angle_deg}")
        _check(
            self.rho is None or (math.isfinite(self.rho) and self.rho > 0),
            f"rho must be > 0, got {self.rho}",
        )
        for name in ("rho_sigma", "r_ant_m"):
            value = getattr(self, name)
            _check(
                value is None or (math.isfinite(value) and value >= 0),
                f"{name} must be >= 0, got {value}",
            )
        gains = tuple(float(a) for a in self.alpha_physical)
        _check(all(math.isfinite(a) and a >= 0 for a in gains), "alpha_physical must be >= 0")
        object.__setattr__(self, "alpha_physical", gains)

    @classmethod
    def from_frfs(cls, frfs: Sequence[FrequencyResponse]) -> HeldAngle:
        """Build the record from the FRFs of one angle (every input's).

        Raises
        ------
        ValueError
            If the FRFs are of several angles, or of none.
        """
        from ..frf.archive import combine_ratios

        angles = {f.angle_deg for f in frfs}
        _check(len(angles) == 1 and None not in angles, f"one angle expected, got {angles}")
        # one record per dataset (a sweep's outputs share theirs); the ratio is that of the
        # decoupled sweeps when there are any: the one their paper gain was converted with, so
        # that rho times the fitted ideal gain is free of the ratio's error
        decoupled = [f for f in frfs if f.alpha_physical and f.rho is not None]
        ratios: dict[str, tuple[float, float | None]] = {}
        arms: dict[str, float] = {}
        gains: dict[float, None] = {}
        for f in frfs:
            if f.rho is not None and (not decoupled or any(f is d for d in decoupled)):
                ratios[f.dataset] = (f.rho, f.rho_sigma)
            if f.r_ant_m is not None:
                arms[f.dataset] = f.r_ant_m
            if f.alpha_physical is not None:
                gains[f.alpha_physical] = None
        rho, sigma = (None, None)
        if ratios:
            pairs = list(ratios.values())
            rho, sigma = combine_ratios([r for r, _ in pairs], [s for _, s in pairs])
        return cls(
            angle_deg=float(angles.pop()),  # type: ignore[arg-type]
            rho=rho,
            rho_sigma=sigma,
            r_ant_m=float(np.mean(list(arms.values()))) if arms else None,
            alpha_physical=tuple(gains),
        )

    @classmethod
    def from_json(cls, d: Mapping[str, Any]) -> HeldAngle:
        """Build the record from checked FIT.json content."""
        return cls(
            angle_deg=float(d["angle_deg"]),
            rho=_opt_float(d.get("rho")),
            rho_sigma=_opt_float(d.get("rho_sigma")),
            r_ant_m=_opt_float(d.get("r_ant_m")),
            alpha_physical=tuple(d.get("alpha_physical", ())),
        )

    def to_json(self) -> dict[str, Any]:
        """Return the record as FIT.json content."""
        return {
            "angle_deg": self.angle_deg,
            "rho": self.rho,
            "rho_sigma": self.rho_sigma,
            "r_ant_m": self.r_ant_m,
            "alpha_physical": list(self.alpha_physical),
        }


def _without_none(d: dict[str, Any], keys: Sequence[str]) -> dict[str, Any]:
    """Drop the optional keys that are None (FIT.json has no null for them)."""
    return {k: v for k, v in d.items() if not (k in keys and v is None)}
