"""What a fit returns, and FIT.json: the result record, written and read at the edge.

:class:`FitResult` holds the typed records of :mod:`.records`; this module is
the only place they become JSON (:meth:`FitResult.to_dict`) or are rebuilt
from it (:meth:`FitResult.from_dict`, after the key-by-key check of
:mod:`._schema`).

FIT.json is schema version 2 (3 for a fit at one angle of a sweep across
angles: version 2 and its ``operating_point``, :class:`~.records.HeldAngle`)
(parameters say whether they are at a bound and
which kind of interval they carry; derived quantities say whether they are
determined; ``statistics`` gives the chi-square test's p-value, whiteness
and cross-validation; top-level ``warnings`` and ``verdict``). Schema-1
files still read: their derived quantities are determined where their
stderr is finite, and their verdict is rebuilt from that, with a line saying
that no goodness-of-fit tests were run.
"""

from __future__ import annotations

import json
import math
from collections.abc import Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from .._files import write_text
from .._json import read_json as read_json_file
from ..exceptions import FitError, InputFileError
from ..model import Parameters
from ._schema import OPERATING_POINT_VERSION, SCHEMA_VERSION, InvalidFitJson, check_fit_json
from .records import (
    Correlation,
    DatasetFit,
    Derived,
    HeldAngle,
    Identifiability,
    ParameterEstimate,
    Quantity,
    Statistics,
    Verdict,
)
from .validation import verdict

__all__ = ["FitResult"]


@dataclass(frozen=True, eq=False)
class FitResult:
    """Everything a fit found, ready for FIT.json and for reports.

    Attributes
    ----------
    parameters : mapping of str to ParameterEstimate
        Every parameter, free or fixed, in the model's order.
    correlation : Correlation
        Correlation of the free parameters' estimates.
    identifiability : Identifiability
        Rank, condition, what is undetermined and why, and advice.
    statistics : Statistics
        Chi-square and its p-value, the optimiser's report, whiteness per
        dataset and cross-validation.
    datasets : tuple of DatasetFit
        Per dataset: name, output, alpha, points used and excluded, chi-square,
        reduced chi-square, NRMSE fit %, and the points themselves.
    derived : Derived
        Exact and approximate poles and zeros per alpha, and the ideal
        decoupling gain, each with its propagated standard error and whether
        it is determined.
    provenance : mapping
        Software version, time, and the inputs (paths, SHA-256, protocols), as
        plain JSON.
    warnings : tuple of str
        Plain-English warnings about the model (goodness of fit, whiteness,
        cross-validation, a parameter at its bound), each naming likely causes.
    verdict : Verdict
        Status (``ok``, ``warnings`` or ``undetermined``), the ideal gain when
        determined, and summary lines.
    operating_point : HeldAngle or None
        The angle the data were measured at, with the moment-arm ratio there
        and the data's physical gains (a fit at one angle of a sweep across
        angles; FIT.json schema 3); None at one operating point (schema 2).
    """

    parameters: Mapping[str, ParameterEstimate]
    correlation: Correlation
    identifiability: Identifiability
    statistics: Statistics
    datasets: tuple[DatasetFit, ...]
    derived: Derived = field(default_factory=Derived)
    provenance: Mapping[str, Any] = field(default_factory=dict)
    warnings: tuple[str, ...] = ()
    verdict: Verdict = field(default_factory=lambda: Verdict("undetermined", None))
    operating_point: HeldAngle | None = None

    def __post_init__(self) -> None:
        for name, p in self.parameters.items():
            if name != p.name:
                raise ValueError(f"parameters: {name!r} holds the estimate of {p.name!r}")
        names = list(self.correlation.names)
        free = [n for n, p in self.parameters.items() if p.vary]
        if len(set(names)) != len(names) or set(names) != set(free):
            raise ValueError(
                f"correlation/names: expected the free parameters ({', '.join(free)}) once "
                f"each, got {', '.join(names) or 'none'}"
            )
        object.__setattr__(self, "datasets", tuple(self.datasets))
        object.__setattr__(self, "warnings", tuple(self.warnings))

    @property
    def undetermined(self) -> list[str]:
        """Free parameters the data do not determine."""
        return [n for n, p in self.parameters.items() if p.vary and not p.determined]

    @property
    def recommended_gain(self) -> Quantity | None:
        """The exact ideal gain when it may be recommended: determined, and named by the verdict."""
        gain = self.ideal_gain
        if gain is None or gain.value is None or gain.interval95() is None:
            return None
        return gain if self.verdict.ideal_alpha is not None else None

    @property
    def ideal_gain(self) -> Quantity | None:
        """The exact ideal decoupling gain, or None when the fit has none."""
        return None if self.derived.ideal_alpha is None else self.derived.ideal_alpha.exact

    def covariance(self) -> tuple[list[str], np.ndarray] | None:
        """Return the joint covariance of the free parameters and the fixed ones with a tolerance.

        The free block is the correlation matrix scaled by the standard errors
        (it holds the tolerances' effect on the estimates); a fixed parameter
        with a tolerance adds its variance ``V``, and its cross-covariance with
        the free ones ``S V``, ``S`` the recorded sensitivity of the estimates
        to it (:attr:`Identifiability.consider`). None where no such covariance
        holds: a free parameter the data do not determine (or at its bound), a
        standard error that is not finite, or a tolerance whose sensitivity the
        file does not record.
        """
        free = list(self.correlation.names)
        if self.undetermined or any(self.parameters[n].at_bound for n in free):
            return None
        se = np.array(
            [
                math.nan if self.parameters[n].stderr is None else self.parameters[n].stderr
                for n in free
            ],
            dtype=float,
        )
        if not np.all(np.isfinite(se)) or not np.all(np.isfinite(self.correlation.matrix)):
            return None
        fixed = [
            n
            for n, p in self.parameters.items()
            if not p.vary and p.stderr is not None and p.stderr > 0 and math.isfinite(p.stderr)
        ]
        sensitivity = self.identifiability.consider
        if any(n not in sensitivity or set(sensitivity[n]) != set(free) for n in fixed):
            return None
        n_free = len(free)
        cov = np.zeros((n_free + len(fixed),) * 2)
        cov[:n_free, :n_free] = self.correlation.matrix * np.outer(se, se)
        for i, n in enumerate(fixed):
            var = float(self.parameters[n].stderr) ** 2  # type: ignore[arg-type]
            s_col = np.array([sensitivity[n][m] for m in free]) * var
            cov[n_free + i, n_free + i] = var
            cov[:n_free, n_free + i] = cov[n_free + i, :n_free] = s_col
        return free + fixed, cov

    @classmethod
    def from_dict(cls, data: Mapping[str, Any]) -> FitResult:
        """Rebuild a result from FIT.json content (as written by :meth:`to_dict`).

        Every key the report and the CLI use is checked for its type and range
        (schema version 2, or 1, read as described above); keys not known are
        ignored.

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
        try:
            params = {k: ParameterEstimate.from_json(k, v) for k, v in clean["parameters"].items()}
            derived = Derived.from_json(clean["derived"])
            ident = Identifiability.from_json(clean["identifiability"])
            if clean["schema_version"] == 1:
                v = verdict(params, derived, ident, [])
                old = "read from a schema-1 FIT.json: no goodness-of-fit tests were run"
                lines = (*v.lines, old)
                decided = Verdict(v.status, v.ideal_alpha, lines)
            else:
                decided = Verdict.from_json(clean["verdict"])
            return cls(
                parameters=params,
                correlation=Correlation.from_json(clean["correlation"]),
                identifiability=ident,
                statistics=Statistics.from_json(clean["statistics"]),
                datasets=tuple(DatasetFit.from_json(d) for d in clean["datasets"]),
                derived=derived,
                provenance=clean["provenance"],
                warnings=tuple(clean.get("warnings", ())),
                verdict=decided,
                operating_point=(
                    HeldAngle.from_json(clean["operating_point"])
                    if "operating_point" in clean and clean["schema_version"] >= 3
                    else None
                ),
            )
        except ValueError as exc:  # a record's own check: content that contradicts itself
            raise InvalidFitJson(str(exc)) from None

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
        return Parameters(**{k: p.value for k, p in self.parameters.items()})

    @property
    def nominal(self) -> Parameters:
        """The preset values the fit is compared with, as a Parameters record."""
        return Parameters(**{k: p.nominal for k, p in self.parameters.items()})

    def to_dict(self) -> dict[str, Any]:
        """Return the plain-JSON FIT.json content (NaN and inf become null)."""
        angle = {}
        if self.operating_point is not None:  # schema 3: a fit at one angle
            angle = {"operating_point": self.operating_point.to_json()}
        return _plain(
            {
                "format": "sysid_jms.fit",
                "schema_version": SCHEMA_VERSION if not angle else OPERATING_POINT_VERSION,
                **angle,
                "verdict": self.verdict.to_json(),
                "warnings": list(self.warnings),
                "parameters": {k: p.to_json() for k, p in self.parameters.items()},
                "correlation": self.correlation.to_json(),
                "identifiability": self.identifiability.to_json(),
                "statistics": self.statistics.to_json(),
                "derived": self.derived.to_json(),
                "datasets": [d.to_json() for d in self.datasets],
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
