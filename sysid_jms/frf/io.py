"""FRF files: CSV (one row per point and output) and HDF5 (one group per dataset and output).

Both hold, per point, the columns of :data:`CSV_COLUMNS` and more: the
covariance of the estimate's real and imaginary parts (``cov_re_re``,
``cov_re_im``, ``cov_im_im``, in the output's unit squared) and its covariance
with the other output of the same step (``xcov_<other>_<a>_<b>``: part ``a``
of this point with part ``b`` of the other's, in the product of their units).
Schema 2 added them and a ``schema_version`` column to the CSV; schema-1
files (and CSVs without the columns) still read, as uncorrelated parts
without cross terms.
FRFs measured at an angle (a sweep across angles) also carry their operating
point, one value per FRF (:data:`~sysid_jms.frf.response.ANGLE_COLUMNS`:
CSV columns repeated on each row, HDF5 group attributes); files without them
read with no angle.

Both are written through :mod:`sysid_jms._files` (a temporary file in a
private folder, published without overwriting anything; CSV via
``write_with``, HDF5 via ``staged_path`` and a guarded HDF5 writer, so a full
disk is one error line), and read back into the same FrequencyResponse
records. Reading checks every column, attribute and dataset for its type and
shape before building a record, and opens HDF5 files through
:func:`sysid_jms._hdf5.open_hdf5` (nothing outside the file is read).
"""

from __future__ import annotations

import json
import math
import re
from collections.abc import Sequence
from pathlib import Path
from typing import IO, Any

import h5py
import numpy as np

from .._files import open_regular, staged_path, write_with
from .._hdf5 import open_hdf5
from .._hdf5_typed import Typed
from .._hdf5_write import HDF5Writer
from ..archive.reader import MAX_STEPS
from ..exceptions import InputFileError
from .response import ANGLE_COLUMNS, CSV_COLUMNS, FrequencyResponse

__all__ = ["FRF_FORMAT", "FRF_SCHEMA_VERSION", "read_frf", "write_frf"]

FRF_FORMAT = "sysid_jms.frf"
FRF_SCHEMA_VERSION = 2
_COVARIANCE = ("cov_re_re", "cov_re_im", "cov_im_im")
_PARTS = ("re", "im")
_ARRAYS = (
    "frequency_hz",
    "sigma",
    "snr_db",
    "thd_pct",
    "n_used",
    "step",
    "window_start_s",
    "window_stop_s",
)
_INTEGER_ARRAYS = ("n_used", "step")
_IJ = ((0, 0), (0, 1), (1, 1))
_XCOV = re.compile(r"xcov_([a-z]+)_(re|im)_(re|im)")
#: Most points one FRF may hold: one per step of an archive, at most (as a FIT.json's).
_MAX_POINTS = MAX_STEPS
#: Most rows an FRF CSV file may hold (every dataset and output).
_MAX_ROWS = 1_000_000


def _kind(path: Path) -> str:
    suffix = path.suffix.lower()
    if suffix == ".csv":
        return "csv"
    if suffix in (".h5", ".hdf5"):
        return "h5"
    raise InputFileError(f"{str(path)!r}: FRF files end in .csv or .h5, not {suffix or 'nothing'}")


def write_frf(frfs: Sequence[FrequencyResponse], path: str | Path) -> Path:
    """Write FRFs to a new CSV or HDF5 file (by its suffix), atomically.

    Raises
    ------
    InputFileError
        If the path exists, has another suffix, or cannot be written (one
        line; nothing appears at ``path``).
    """
    path = Path(path)
    kind = _kind(path)
    if kind == "csv":
        import pandas as pd

        frame = pd.concat([f.to_pandas() for f in frfs], ignore_index=True)
        frame["schema_version"] = FRF_SCHEMA_VERSION
        return write_with(
            path,
            lambda fh: frame.to_csv(fh, index=False, float_format="%.17g"),
            text=True,
            what="FRF file",
        )
    with staged_path(path, what="FRF file") as tmp:
        writer = HDF5Writer.create_new(tmp)
        try:
            _write_h5(writer.file, frfs)
            writer.sync()
        finally:
            failed = writer.close()
        if failed is not None:
            raise failed
    return path


def _write_h5(h5: h5py.File, frfs: Sequence[FrequencyResponse]) -> None:
    h5.attrs["format"] = FRF_FORMAT
    h5.attrs["schema_version"] = FRF_SCHEMA_VERSION
    for i, f in enumerate(frfs):
        g = h5.create_group(f"frf/{i:03d}")
        g.attrs["dataset"] = f.dataset
        g.attrs["alpha"] = f.alpha
        g.attrs["output"] = f.output
        g.attrs["unit"] = f.unit
        g.create_dataset("re", data=f.value.real)
        g.create_dataset("im", data=f.value.imag)
        for name in _ARRAYS:
            g.create_dataset(name, data=getattr(f, name))
        for name, matrix in f.covariance_columns().items():
            g.create_dataset(name, data=matrix)
        g.attrs["flags"] = json.dumps([list(fl) for fl in f.flags])
        for name, value in f.operating_point().items():  # a sweep across angles only
            if f.angle_deg is not None:
                g.attrs[name] = math.nan if value is None else value


def _covariance_fields(columns: dict[str, np.ndarray], n: int) -> dict[str, Any]:
    """``covariance`` and ``cross_covariance`` from named columns (absent: none)."""
    out: dict[str, Any] = {}
    if all(name in columns for name in _COVARIANCE):
        cov = np.empty((n, 2, 2))
        for name, (a, b) in zip(_COVARIANCE, _IJ, strict=True):
            cov[:, a, b] = columns[name]
        cov[:, 1, 0] = cov[:, 0, 1]
        out["covariance"] = cov
    elif any(name in columns for name in _COVARIANCE):
        raise ValueError(f"the covariance needs all of {', '.join(_COVARIANCE)}")
    cross: dict[str, np.ndarray] = {}
    for name, values in columns.items():
        match = _XCOV.fullmatch(name)
        if match is None:
            continue
        other, a, b = match.group(1), _PARTS.index(match.group(2)), _PARTS.index(match.group(3))
        cross.setdefault(other, np.full((n, 2, 2), np.nan))[:, a, b] = values
    for other, matrix in cross.items():
        if not all(f"xcov_{other}_{a}_{b}" in columns for a in _PARTS for b in _PARTS):
            raise ValueError(f"the cross covariance with {other!r} needs all four xcov columns")
        if np.isnan(matrix).all():
            continue  # another output's rows (a CSV's empty cells)
        out.setdefault("cross_covariance", {})[other] = matrix
    return out


def read_frf(path: str | Path) -> list[FrequencyResponse]:
    """Read the FRFs of a CSV or HDF5 file written by :func:`write_frf`.

    Returns
    -------
    list of FrequencyResponse
        One per (dataset, output), in file order.

    Raises
    ------
    InputFileError
        If the file is missing, unreadable, not an FRF file, or holds a value
        of the wrong type or shape (one line naming it).
    """
    path = Path(path)
    kind = _kind(path)
    if kind == "h5":
        with open_hdf5(path, what="FRF file") as h5:
            return _read_h5(h5, path)
    with open_regular(path, what="FRF file") as fh:
        try:
            return _read_csv(fh)
        except (OSError, ValueError, KeyError, TypeError) as exc:
            reason = " ".join(str(exc).split())[:300]
            raise InputFileError(f"{str(path)!r} is not a readable FRF file: {reason}") from None


def _numbers(values: Any, name: str, *, integer: bool = False) -> np.ndarray:
    """Return a column as float64 (or int64), refusing text and, for integers, fractions."""
    import pandas as pd

    column = pd.Series(values)
    out = pd.to_numeric(column, errors="coerce").to_numpy(dtype=float)
    spelled_nan = column.astype(str).str.strip().str.lower().isin(["nan", ""]).to_numpy()
    bad = np.flatnonzero(np.isnan(out) & column.notna().to_numpy() & ~spelled_nan)
    if bad.size:
        shown = str(column.iloc[bad[0]])[:40]
        raise ValueError(f"column {name} has a non-numeric value {shown!r}")
    if integer:
        finite = np.isfinite(out)
        if not finite.all() or np.any(out != np.round(out)) or np.any(np.abs(out) > 2**53):
            raise ValueError(f"column {name} must hold whole numbers")
        return out.astype(np.int64)
    return out


def _read_csv(fh: IO[bytes]) -> list[FrequencyResponse]:
    import pandas as pd

    frame = pd.read_csv(
        fh, keep_default_na=False, na_values=[""], dtype={"flags": str, "dataset": str}
    )
    missing = [c for c in CSV_COLUMNS if c not in frame.columns]
    if missing:
        raise ValueError(f"missing column(s) {', '.join(missing)}")
    if "schema_version" in frame.columns:
        versions = _numbers(frame["schema_version"], "schema_version", integer=True)
        if versions.size and (versions.min() < 1 or versions.max() > FRF_SCHEMA_VERSION):
            raise ValueError(
                f"FRF schema version {int(versions.max())} is not one this sysid_jms reads "
                f"(1-{FRF_SCHEMA_VERSION}); update sysid_jms"
            )
    extra = [c for c in frame.columns if c in _COVARIANCE or _XCOV.fullmatch(str(c))]
    if len(frame) > _MAX_ROWS:
        raise ValueError(f"more than {_MAX_ROWS} rows")
    out = []
    for (dataset, output), part in frame.groupby(["dataset", "output"], sort=False, dropna=False):
        n = len(part)
        if n > _MAX_POINTS:
            raise ValueError(f"more than {_MAX_POINTS} points for dataset {str(dataset)[:40]!r}")

        def col(name, default, integer=False, part=part, n=n):
            if name not in part:
                return np.full(n, default)
            return _numbers(part[name], name, integer=integer)

        alpha = _numbers(part["alpha"], "alpha")
        if not (np.isfinite(alpha).all() and np.all(alpha == alpha[0])):
            raise ValueError(f"column alpha must be one finite number per dataset ({dataset})")
        out.append(
            _checked(
                dataset=str(dataset),
                alpha=float(alpha[0]),
                output=str(output),
                frequency_hz=_numbers(part["frequency_hz"], "frequency_hz"),
                value=_numbers(part["re"], "re") + 1j * _numbers(part["im"], "im"),
                sigma=_numbers(part["sigma"], "sigma"),
                snr_db=_numbers(part["snr_db"], "snr_db"),
                thd_pct=_numbers(part["thd_pct"], "thd_pct"),
                n_used=_numbers(part["n_used"], "n_used", integer=True),
                flags=tuple(
                    tuple(x for x in v.split(";") if x) if isinstance(v, str) else ()
                    for v in part["flags"]
                ),
                step=col("step", -1, integer=True),
                window_start_s=col("window_start_s", np.nan),
                window_stop_s=col("window_stop_s", np.nan),
                **_covariance_fields({c: _numbers(part[c], c) for c in extra}, n),
                **_operating_point(part, str(dataset)),
            )
        )
    return out


def _operating_point(part: Any, dataset: str) -> dict[str, float | None]:
    """Read one FRF's angle columns (one value per FRF; absent or empty: none)."""
    out: dict[str, float | None] = {}
    for name in ANGLE_COLUMNS:
        if name not in part:
            continue
        values = _numbers(part[name], name)
        if np.isnan(values).all():
            continue
        if not np.all(values == values[0]):
            raise ValueError(f"column {name} must be one number per dataset ({dataset[:40]})")
        out[name] = float(values[0])
    return out


def _checked(**fields: Any) -> FrequencyResponse:
    """Build a record, refusing what a fit could not use (ValueError naming the field)."""
    f = fields["frequency_hz"]
    if not (np.isfinite(f).all() and np.all(f > 0)):
        raise ValueError("frequency_hz must be finite and above 0")
    if not math.isfinite(fields["alpha"]):
        raise ValueError("alpha must be finite")
    value, sigma = np.asarray(fields["value"]), np.asarray(fields["sigma"])
    if value.shape == f.shape and sigma.shape == f.shape:
        unusable = ~np.isfinite(value) | ~np.isfinite(sigma)
        unflagged = [i for i in np.flatnonzero(unusable) if not fields["flags"][i]]
        if unflagged:
            raise ValueError(
                f"point {unflagged[0]} ({f[unflagged[0]]:g} Hz) has a non-finite value or sigma "
                "but no flag"
            )
    return FrequencyResponse(**fields)


def _read_h5(h5: h5py.File, path: Path) -> list[FrequencyResponse]:
    label = f"FRF file {str(path)!r}"
    root = Typed(h5, label, InputFileError)
    root.check_format(
        FRF_FORMAT,
        FRF_SCHEMA_VERSION,
        name=str(path),
        kind="FRF file",
        version="FRF schema version",
    )
    groups = Typed(root.member("frf", h5py.Group, "a group"), f"{label}: /frf", InputFileError)
    out = []
    for name in sorted(groups.obj):
        g = Typed(
            groups.member(name, h5py.Group, "a group"), f"{label}: /frf/{name}", InputFileError
        )
        n = _length(g)
        flags = g.json("flags")
        if not (
            isinstance(flags, list)
            and len(flags) == n
            and all(isinstance(fl, list) and all(isinstance(x, str) for x in fl) for fl in flags)
        ):
            raise g.fail(f"attribute 'flags' must be a JSON list of {n} lists of strings")
        arrays = {k: g.read(k, n, kinds="fiu") for k in _ARRAYS if k not in _INTEGER_ARRAYS}
        for k in _INTEGER_ARRAYS:
            values = g.read(k, n, kinds="iu")
            arrays[k] = values.astype(np.int64)
        named = [k for k in g.obj if k in _COVARIANCE or _XCOV.fullmatch(k)]
        try:
            out.append(
                _checked(
                    dataset=g.str("dataset"),
                    alpha=g.float("alpha"),
                    output=g.str("output"),
                    value=g.read("re", n, kinds="fiu") + 1j * g.read("im", n, kinds="fiu"),
                    flags=tuple(tuple(fl) for fl in flags),
                    **{k: g.float(k, finite=False) for k in ANGLE_COLUMNS if k in g.obj.attrs},
                    **arrays,
                    **_covariance_fields({k: g.read(k, n, kinds="fiu") for k in named}, n),
                )
            )
        except ValueError as exc:
            raise g.fail(str(exc)) from None
    return out


def _length(g: Typed) -> int:
    """Return the number of points of one FRF group (its 1-D ``frequency_hz``'s length)."""
    ds = g.member("frequency_hz", h5py.Dataset, "a dataset")
    if ds.shape is None or len(ds.shape) != 1 or ds.shape[0] > _MAX_POINTS:  # None: h5py.Empty
        raise g.fail(f"'frequency_hz' must be a 1-D dataset of at most {_MAX_POINTS} values")
    return int(ds.shape[0])
