"""What a fit returns, and FIT.json: the result record, written and read at the edge.

FIT.json is schema version 2 (parameters say whether they are at a bound and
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
from ._schema import SCHEMA_VERSION, InvalidFitJson, check_fit_json

__all__ = ["FitResult"]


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
        decoupling gain, each with its propagated standard error and whether
        it is determined.
    provenance : dict
        Software version, time, and the inputs (paths, SHA-256, protocols).
    warnings : list of str
        Plain-English warnings about the model (goodness of fit, whiteness,
        cross-validation, a parameter at its bound), each naming likely causes.
    verdict : dict
        ``{"status": "ok" | "warnings" | "undetermined", "ideal_alpha": value or
        None, "lines": [...]}``.
    """

    parameters: dict[str, dict[str, Any]]
    correlation: dict[str, Any]
    identifiability: dict[str, Any]
    statistics: dict[str, Any]
    datasets: list[dict[str, Any]]
    derived: dict[str, Any] = field(default_factory=dict)
    provenance: dict[str, Any] = field(default_factory=dict)
    warnings: list[str] = field(default_factory=list)
    verdict: dict[str, Any] = field(default_factory=dict)

    @classmethod
    def from_dict(cls, data: Mapping[str, Any]) -> FitResult:
        """Rebuild a result from FIT.json content (as written by :meth:`to_dict`).

        Every key the report and the CLI use is checked for its type and range
        (schema version 2, or 1, read as described above); keys not known are
        kept and never used.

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
            warnings=clean["warnings"],
            verdict=clean["verdict"],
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
                "schema_version": SCHEMA_VERSION,
                "verdict": self.verdict,
                "warnings": self.warnings,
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
