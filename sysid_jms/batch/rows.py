"""The outcome of refitting one archive, summary.csv's columns, and one-line reasons."""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

from .._files import describe_os_error
from ..exceptions import SysidError
from ..model import PARAMETER_NAMES, PARAMETER_SPECS

__all__ = ["SUMMARY_COLUMNS", "RefitRow", "reason_of"]

_MAX_REASON = 300
_BASE_COLUMNS = (
    "path",
    "status",
    "error",
    "result_dir",
    "verdict",
    "ideal_alpha",
    "ideal_alpha stderr",
    "n_undetermined",
    "undetermined",
    "n_warnings",
    "p_value",
    "chi2",
    "redchi",
    "n_points",
)
#: summary.csv columns: one row per archive; parameter columns carry their units. The
#: ideal gain is blank where the fit does not determine it; ``undetermined`` names the
#: parameters the data do not determine (space-separated).
SUMMARY_COLUMNS: tuple[str, ...] = _BASE_COLUMNS + tuple(
    col
    for name in PARAMETER_NAMES
    for col in (
        f"{name} [{PARAMETER_SPECS[name].unit}]",
        f"{name} stderr [{PARAMETER_SPECS[name].unit}]",
    )
)


@dataclass(frozen=True)
class RefitRow:
    """The outcome for one archive.

    Attributes
    ----------
    path : str
    status : {"ok", "failed", "skipped"}
    error : str
        Why it failed or was skipped without a result (one line), or "".
    result_dir : str
    values : dict
        Column -> value for the statistics and parameters (empty on failure).
    """

    path: str
    status: str
    error: str
    result_dir: str
    values: dict[str, Any]

    def as_csv_row(self) -> dict[str, Any]:
        """Return the row keyed by :data:`SUMMARY_COLUMNS`."""
        row = {
            "path": self.path,
            "status": self.status,
            "error": self.error,
            "result_dir": self.result_dir,
        }
        row.update(self.values)
        return {c: row.get(c, "") for c in SUMMARY_COLUMNS}


def reason_of(exc: BaseException) -> str:
    """Return an exception as one line (at most 300 characters) for a row or a message."""
    if isinstance(exc, SysidError):
        text = str(exc)
    elif isinstance(exc, OSError):
        where = f" ({exc.filename})" if exc.filename else ""
        text = f"{describe_os_error(exc)}{where}"
    else:
        text = f"{type(exc).__name__}: {exc}"
    text = " ".join(text.split()) or type(exc).__name__
    return text if len(text) <= _MAX_REASON else text[: _MAX_REASON - 3] + "..."
