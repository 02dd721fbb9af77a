"""FRF files: CSV (one row per point and output) and HDF5 (one group per dataset and output).

Both are written atomically (to a temporary name, then renamed), refuse to
overwrite, and read back into the same FrequencyResponse records.
"""

from __future__ import annotations

import json
import os
from collections.abc import Sequence
from pathlib import Path

import h5py
import numpy as np

from ..exceptions import InputFileError
from .response import CSV_COLUMNS, FrequencyResponse

__all__ = ["FRF_FORMAT", "FRF_SCHEMA_VERSION", "read_frf", "write_frf"]

FRF_FORMAT = "sysid_jms.frf"
FRF_SCHEMA_VERSION = 1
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
        If the path exists, has another suffix, or cannot be written.
    """
    path = Path(path)
    kind = _kind(path)
    if path.exists():
        raise InputFileError(f"{str(path)!r} already exists; refusing to overwrite it")
    tmp = path.with_name(f".{path.name}.partial")
    try:
        if kind == "csv":
            import pandas as pd

            frame = pd.concat([f.to_pandas() for f in frfs], ignore_index=True)
            frame.to_csv(tmp, index=False, float_format="%.17g")
        else:
            with h5py.File(tmp, "w") as h5:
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
                    g.attrs["flags"] = json.dumps([list(fl) for fl in f.flags])
        os.replace(tmp, path)
    except OSError as exc:
        tmp.unlink(missing_ok=True)
        raise InputFileError(f"cannot write {str(path)!r}: {exc}") from None
    return path


def read_frf(path: str | Path) -> list[FrequencyResponse]:
    """Read the FRFs of a CSV or HDF5 file written by :func:`write_frf`.

    Returns
    -------
    list of FrequencyResponse
        One per (dataset, output), in file order.

    Raises
    ------
    InputFileError
        If the file is missing, unreadable, or not an FRF file.
    """
    path = Path(path)
    kind = _kind(path)
    if not path.exists():
        raise InputFileError(f"no FRF file at {str(path)!r}")
    try:
        return _read_csv(path) if kind == "csv" else _read_h5(path)
    except (OSError, ValueError, KeyError) as exc:
        raise InputFileError(f"{str(path)!r} is not a readable FRF file: {exc}") from None


def _read_csv(path: Path) -> list[FrequencyResponse]:
    import pandas as pd

    frame = pd.read_csv(path, keep_default_na=False, na_values=[""], dtype={"flags": str})
    missing = [c for c in CSV_COLUMNS if c not in frame.columns]
    if missing:
        raise ValueError(f"missing column(s) {', '.join(missing)}")
    out = []
    for (dataset, output), part in frame.groupby(["dataset", "output"], sort=False):
        n = len(part)

        def col(name, default, part=part, n=n):
            return part[name].to_numpy() if name in part else np.full(n, default)

        out.append(
            FrequencyResponse(
                dataset=str(dataset),
                alpha=float(part["alpha"].iloc[0]),
                output=str(output),
                frequency_hz=part["frequency_hz"].to_numpy(float),
                value=part["re"].to_numpy(float) + 1j * part["im"].to_numpy(float),
                sigma=part["sigma"].to_numpy(float),
                snr_db=part["snr_db"].to_numpy(float),
                thd_pct=part["thd_pct"].to_numpy(float),
                n_used=part["n_used"].to_numpy(np.int64),
                flags=tuple(
                    tuple(x for x in str(v).split(";") if x) if isinstance(v, str) else ()
                    for v in part["flags"]
                ),
                step=col("step", -1),
                window_start_s=col("window_start_s", np.nan),
                window_stop_s=col("window_stop_s", np.nan),
            )
        )
    return out


def _read_h5(path: Path) -> list[FrequencyResponse]:
    out = []
    with h5py.File(path, "r") as h5:
        if h5.attrs.get("format") != FRF_FORMAT:
            raise ValueError("HDF5 but not a sysid_jms FRF file")
        for name in sorted(h5["frf"]):
            g = h5["frf"][name]
            out.append(
                FrequencyResponse(
                    dataset=str(g.attrs["dataset"]),
                    alpha=float(g.attrs["alpha"]),
                    output=str(g.attrs["output"]),
                    value=g["re"][()] + 1j * g["im"][()],
                    flags=tuple(tuple(fl) for fl in json.loads(g.attrs["flags"])),
                    **{k: g[k][()] for k in _ARRAYS},
                )
            )
    return out
