"""Import of recordings made elsewhere (CSV or MAT) into a normal archive.

The source (CSV, or MAT of any version; v7.3 is read as the HDF5 file it is)
holds the columns ``time_s``, ``command_mps``, ``tension_n``, ``position_m``
and, optionally, ``frequency_hz`` (each row carrying its step's excitation
frequency; rows with 0 are rest between steps). Without ``frequency_hz`` the
steps and their frequencies are found from the command's zero crossings. Every
row is kept: a step runs from the end of the previous one to its own end, and
its planned window is the part where the command's amplitude is steady. The
archive is marked ``imported`` and keeps the source's SHA-256. Everything is
validated before anything is written, and the archive is written under a
temporary name and renamed at the end.
"""

from __future__ import annotations

import hashlib
import math
import os
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from ..acquisition import Recording
from ..exceptions import ArchiveError, RecordingFormatError
from ..excitation import Step
from .store import ArchiveWriter

__all__ = ["REQUIRED_COLUMNS", "import_recording", "read_recording"]

REQUIRED_COLUMNS: tuple[str, ...] = ("time_s", "command_mps", "tension_n", "position_m")


@dataclass(frozen=True)
class _Columns:
    time_s: np.ndarray
    command_mps: np.ndarray
    tension_n: np.ndarray
    position_m: np.ndarray
    frequency_hz: np.ndarray | None


def read_recording(path: str | Path) -> dict[str, np.ndarray]:
    """Read and validate the columns of a CSV or MAT recording.

    Returns
    -------
    dict
        Column name -> float64 array (``frequency_hz`` only when present).

    Raises
    ------
    RecordingFormatError
        On an empty or unreadable file, missing columns, non-numeric values,
        NaNs, or time stamps that are not increasing and regular.
    """
    path = Path(path)
    if not path.exists():
        raise RecordingFormatError(f"no recording at {str(path)!r}")
    if path.stat().st_size == 0:
        raise RecordingFormatError(f"{path.name}: the file is empty")
    suffix = path.suffix.lower()
    if suffix == ".csv":
        data = _read_csv(path)
    elif suffix == ".mat":
        data = _read_mat(path)
    else:
        raise RecordingFormatError(f"{path.name}: recordings are .csv or .mat, not {suffix!r}")
    missing = [c for c in REQUIRED_COLUMNS if c not in data]
    if missing:
        raise RecordingFormatError(
            f"{path.name}: missing column(s) {', '.join(missing)}; "
            f"found {', '.join(data) or 'none'}"
        )
    n = len(data["time_s"])
    if n == 0:
        raise RecordingFormatError(f"{path.name}: the file has a header but no data rows")
    for name, values in data.items():
        if values.shape != (n,):
            raise RecordingFormatError(
                f"{path.name}: column {name} has {values.size} values, time_s has {n}"
            )
        bad = np.flatnonzero(~np.isfinite(values))
        if bad.size:
            raise RecordingFormatError(
                f"{path.name}: column {name} has NaN or missing values "
                f"({bad.size} rows, first at data row {bad[0] + 1})"
            )
    t = data["time_s"]
    if n < 3:
        raise RecordingFormatError(f"{path.name}: only {n} rows")
    dt = np.diff(t)
    back = np.flatnonzero(dt <= 0)
    if back.size:
        raise RecordingFormatError(
            f"{path.name}: time_s is not increasing at data row {back[0] + 2} "
            f"({t[back[0]]:g} s then {t[back[0] + 1]:g} s)"
        )
    step = float(np.median(dt))
    off = np.flatnonzero(np.abs(dt - step) > 0.01 * step)
    if off.size:
        raise RecordingFormatError(
            f"{path.name}: time_s is irregular: the sample interval is {step:g} s, but "
            f"{dt[off[0]]:g} s at data row {off[0] + 2} ({off.size} irregular intervals)"
        )
    return data


def _read_csv(path: Path) -> dict[str, np.ndarray]:
    import pandas as pd

    try:
        frame = pd.read_csv(path)
    except pd.errors.EmptyDataError:
        raise RecordingFormatError(f"{path.name}: the file is empty") from None
    except (pd.errors.ParserError, UnicodeDecodeError, OSError) as exc:
        raise RecordingFormatError(f"{path.name}: not a readable CSV file ({exc})") from None
    out = {}
    for name in frame.columns:
        if name in (*REQUIRED_COLUMNS, "frequency_hz"):
            values = pd.to_numeric(frame[name], errors="coerce").to_numpy(dtype=float)
            text = frame[name].astype(str)
            bad = np.flatnonzero(np.isnan(values) & ~frame[name].isna().to_numpy())
            if bad.size:
                raise RecordingFormatError(
                    f"{path.name}: column {name} has a non-numeric value "
                    f"{text.iloc[bad[0]]!r} at data row {bad[0] + 1}"
                )
            out[name] = values
    if not out and len(frame.columns):
        return {str(c): np.array([]) for c in frame.columns}
    return out


def _read_mat(path: Path) -> dict[str, np.ndarray]:
    """Read the numeric variables of a MAT file, v4 to v7 (scipy) or v7.3 (HDF5)."""
    import h5py
    import scipy.io

    if h5py.is_hdf5(path):
        return _read_mat73(path)
    try:
        mat = scipy.io.loadmat(path, squeeze_me=True)
    except (ValueError, TypeError, OSError) as exc:
        raise RecordingFormatError(f"{path.name}: not a readable MAT file ({exc})") from None
    out = {}
    for name, value in mat.items():
        if name.startswith("__"):
            continue
        arr = np.atleast_1d(np.asarray(value))
        if arr.dtype.kind not in "fiu":
            continue
        out[name] = arr.astype(float).ravel()
    return out


def _read_mat73(path: Path) -> dict[str, np.ndarray]:
    """Read the numeric variables of a MAT v7.3 file: an HDF5 file, one dataset each.

    MATLAB names each variable's class in a ``MATLAB_class`` attribute; only
    real numeric arrays (vectors, stored as 1 x N or N x 1) are taken.
    """
    import h5py

    numeric = {"double", "single", "int8", "int16", "int32", "int64"}
    numeric |= {"uint8", "uint16", "uint32", "uint64"}
    out = {}
    try:
        with h5py.File(path, "r") as f:
            for name, node in f.items():
                if not isinstance(node, h5py.Dataset) or name.startswith("#"):
                    continue
                kind = node.attrs.get("MATLAB_class", b"double")
                kind = kind.decode() if isinstance(kind, bytes) else str(kind)
                if kind not in numeric or node.dtype.kind not in "fiu":
                    continue  # text, logicals, complex, structs, cells
                out[name] = np.asarray(node[()], dtype=float).ravel()
    except OSError as exc:
        raise RecordingFormatError(f"{path.name}: not a readable MAT file ({exc})") from None
    return out


def _steady_part(command: np.ndarray, t: np.ndarray, f: float) -> tuple[int, int]:
    """Find the stretch of a step where the command's amplitude is steady.

    Periods whose peak is within 0.5 % of the step's largest are kept, less one
    period at each end, so no part of a ramp is mistaken for the steady state.
    """
    period = max(1, int(round(1.0 / (f * (t[1] - t[0])))))
    n = command.size // period
    if n < 3:
        return 0, command.size
    amp = np.abs(command[: n * period]).reshape(n, period).max(axis=1)
    keep = np.flatnonzero(amp >= 0.995 * amp.max())
    first, last = int(keep[0]) + 1, int(keep[-1])  # one period of margin each side
    if last <= first:
        first, last = int(keep[0]), int(keep[-1]) + 1
    return first * period, min(last * period, command.size)


def _refine_frequency(t: np.ndarray, c: np.ndarray, f: float) -> float:
    """Refine a step's frequency by least squares of a sine on its command."""
    import scipy.optimize

    tau = t - t[0]

    def rss(freq: float) -> float:
        w = 2 * np.pi * freq
        basis = np.column_stack([np.cos(w * tau), np.sin(w * tau), np.ones_like(tau)])
        coef, *_ = np.linalg.lstsq(basis, c, rcond=None)
        return float(np.sum((c - basis @ coef) ** 2))

    span = 0.5 / max(float(tau[-1]), 1e-9)  # half a bin either side
    res = scipy.optimize.minimize_scalar(
        rss, bounds=(f - span, f + span), method="bounded", options={"xatol": f * 1e-10}
    )
    return float(res.x)


def _steps_from_frequency(freq: np.ndarray) -> list[tuple[int, int, float]]:
    """Split into steps at runs of equal ``frequency_hz``; rest rows (<= 0) join the next step."""
    change = np.flatnonzero(np.diff(freq) != 0) + 1
    starts = np.concatenate(([0], change))
    stops = np.concatenate((change, [freq.size]))
    ends = [(int(b), float(freq[a])) for a, b in zip(starts, stops, strict=True) if freq[a] > 0]
    return _contiguous(ends, freq.size)


def _contiguous(ends: list[tuple[int, float]], n: int) -> list[tuple[int, int, float]]:
    """Make steps cover every row: each from the previous end to its own; the last to ``n``."""
    steps, prev = [], 0
    for i, (end, f) in enumerate(ends):
        stop = n if i == len(ends) - 1 else end
        steps.append((prev, stop, f))
        prev = stop
    return steps


def _steps_from_command(t: np.ndarray, c: np.ndarray) -> list[tuple[int, int, float]]:
    """Find steps and frequencies from the command's upward zero crossings."""
    s = np.sign(c)
    for i in range(1, s.size):  # zeros take the previous sign
        if s[i] == 0:
            s[i] = s[i - 1]
    up = np.flatnonzero((s[:-1] < 0) & (s[1:] > 0))
    if up.size < 4:
        return []
    frac = -c[up] / (c[up + 1] - c[up])
    tc = t[up] + frac * (t[up + 1] - t[up])
    f = 1.0 / np.diff(tc)
    groups: list[list[int]] = [[0]]
    for k in range(1, f.size):
        ref = np.median(f[groups[-1]])
        if abs(f[k] / ref - 1) < 0.03:
            groups[-1].append(k)
        else:
            groups.append([k])
    ends = []
    for g in groups:
        if len(g) < 3:
            continue
        first, last = up[g[0]], up[g[-1] + 1]
        guess = float(np.median(f[g]))
        lo, hi = _steady_part(c[first:last], t[first:last], guess)
        sl = slice(first + lo, first + hi)
        ends.append((int(last) + 1, _refine_frequency(t[sl], c[sl], guess)))
    return _contiguous(ends, c.size)


def import_recording(source: str | Path, *, alpha: float, out: str | Path) -> Path:
    """Import a CSV or MAT recording as an archive.

    Parameters
    ----------
    source : str or Path
        The recording (see the module docstring for its columns).
    alpha : float
        Decoupling gain the recording was made with.
    out : str or Path
        The archive to create; it must not exist.

    Returns
    -------
    Path

    Raises
    ------
    RecordingFormatError
        If the recording cannot be imported; nothing is written.
    ArchiveError
        If ``out`` exists or cannot be written.
    """
    source, out = Path(source), Path(out)
    if not math.isfinite(alpha):
        raise RecordingFormatError(f"alpha must be finite, got {alpha!r}")
    if out.exists():
        raise ArchiveError(f"{str(out)!r} already exists; refusing to overwrite it")
    data = read_recording(source)
    t, c = data["time_s"], data["command_mps"]
    if "frequency_hz" in data:
        steps = _steps_from_frequency(data["frequency_hz"])
    else:
        steps = _steps_from_command(t, c)
    if len(steps) < 2:
        raise RecordingFormatError(
            f"{source.name}: found {len(steps)} step(s); an FRF needs at least 2 "
            "(steps of different excitation frequency)"
        )
    fs = 1.0 / float(np.median(np.diff(t)))
    digest = hashlib.sha256(source.read_bytes()).hexdigest()
    tmp = out.with_name(f".{out.name}.partial")
    tmp.unlink(missing_ok=True)
    writer = ArchiveWriter.create_imported(
        tmp,
        alpha=alpha,
        sample_rate_hz=fs,
        n_steps=len(steps),
        source_name=source.name,
        source_sha256=digest,
    )
    try:
        with writer:
            for i, (a, b, f) in enumerate(steps):
                lo, hi = _steady_part(c[a:b], t[a:b], f)
                amp = float(np.abs(c[a + lo : a + hi]).max())
                step = Step(
                    index=i,
                    frequency_hz=f,
                    requested_hz=f,
                    amplitude_mps=amp,
                    displacement_m=amp / (2 * math.pi * f),
                    start_sample=a,
                    n_ramp=lo,
                    n_settle=0,
                    n_measure=hi - lo,
                    predicted_tension_n=math.nan,
                    capped=False,
                    n_ramp_down=(b - a) - hi,
                )
                rec = Recording(
                    step=i,
                    sample_rate_hz=fs,
                    time_s=t[a:b],
                    command_mps=c[a:b],
                    agonist_command_mps=alpha * c[a:b],
                    tension_n=data["tension_n"][a:b],
                    position_m=data["position_m"][a:b],
                )
                writer.write_step(step, rec)
            writer.finish()
        os.replace(tmp, out)
    except BaseException:
        tmp.unlink(missing_ok=True)
        raise
    return out
