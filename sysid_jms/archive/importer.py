"""Import of recordings made elsewhere (CSV or MAT) into a normal archive.

The source (CSV, or MAT of any version; v7.3 is read as the HDF5 file it is)
holds the columns ``time_s``, ``command_mps``, ``tension_n``, ``position_m``
and, optionally, ``frequency_hz`` (each row carrying its step's excitation
frequency; rows with 0 are rest between steps). Without ``frequency_hz`` the
steps and their frequencies are found from the command's zero crossings. Every
row is kept: a step runs from the end of the previous one to its own end, and
its planned window is the part where the command is steady, found to the
sample (a ramp or rest is left out, nothing else; see :func:`.steady_window.steady_part`).
The archive is marked ``imported`` and keeps the source's SHA-256.

Everything is validated before anything is written, and what ``estimate``
could not use is refused: a sample rate outside what protocols accept (100 Hz
to 1 MHz), a step frequency not positive, or whose 5th harmonic (the highest an
estimate fits) is at or above Nyquist, a step whose
command is constant (all zero, say) or of an amplitude below 1e-12 m/s, a step
shorter than one period or longer than 10^7 samples (the most an archive's step
holds, as a protocol's), more than 100 000 steps, a value beyond 1e9. The
source is read through :func:`sysid_jms._files.open_regular` (a FIFO or a
device is refused before a byte is read; a MAT v7.3 file through
:mod:`sysid_jms._hdf5`, so nothing outside it is read), and the archive is
written through :func:`sysid_jms._files.staged_path`: it appears complete, or
not at all.
"""

from __future__ import annotations

import math
import os
import struct
import warnings
import zlib
from dataclasses import dataclass
from pathlib import Path
from typing import IO

import numpy as np

from .._files import open_regular, sha256_file, staged_path
from .._hdf5 import looks_like_hdf5, open_hdf5_fd
from .._hdf5_typed import Typed, plausible_size
from ..acquisition import Recording
from ..exceptions import ArchiveError, RecordingFormatError
from ..excitation import Step
from ..excitation.protocol import HARMONICS, MAX_ALPHA, MAX_SAMPLE_RATE_HZ, MIN_SAMPLE_RATE_HZ
from .reader import MAX_STEPS
from .steady_window import steady_part
from .store import MAX_ABS_SAMPLE, MAX_SAMPLES, MIN_COMMAND_MPS, ArchiveWriter

__all__ = [
    "REQUIRED_COLUMNS",
    "import_recording",
    "read_recording",
]

REQUIRED_COLUMNS: tuple[str, ...] = ("time_s", "command_mps", "tension_n", "position_m")
_COLUMNS = (*REQUIRED_COLUMNS, "frequency_hz")
#: Longest header line of a CSV recording [bytes], and most columns: a header beyond
#: them is not a recording's (200 000 columns took pandas over 30 s; 1024 columns of
#: 5000 rows, 1 s).
_MAX_HEADER_BYTES = 1 << 20
_MAX_COLUMNS = 1024
#: Most values a MAT v7.3 variable may hold (the whole recording, all its steps).
_MAX_VARIABLE_VALUES = 1 << 27
#: What a corrupt MAT file makes scipy raise.
_MAT_ERRORS: tuple[type[BaseException], ...] = (
    ValueError,
    TypeError,
    OSError,
    EOFError,
    KeyError,
    IndexError,
    AttributeError,
    OverflowError,
    MemoryError,
    NotImplementedError,
    UnicodeDecodeError,
    struct.error,
    zlib.error,
)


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
    suffix = path.suffix.lower()
    if suffix not in (".csv", ".mat"):
        raise RecordingFormatError(f"{path.name}: recordings are .csv or .mat, not {suffix!r}")
    with open_regular(path, error=RecordingFormatError, what="recording") as fh:
        if os.fstat(fh.fileno()).st_size == 0:
            raise RecordingFormatError(f"{path.name}: the file is empty")
        data = _read_csv(fh, path) if suffix == ".csv" else _read_mat(fh, path)
    _check_columns(path, list(data))
    n = len(data["time_s"])
    if n == 0:
        what = "the file has a header but no data rows" if suffix == ".csv" else "time_s is empty"
        raise RecordingFormatError(f"{path.name}: {what}")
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
        huge = np.flatnonzero(np.abs(values) > MAX_ABS_SAMPLE)
        if huge.size and name != "time_s":
            raise RecordingFormatError(
                f"{path.name}: column {name} has values beyond {MAX_ABS_SAMPLE:g} "
                f"(first {values[huge[0]]:g} at data row {huge[0] + 1})"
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
    rate = 1.0 / step
    if not MIN_SAMPLE_RATE_HZ * (1 - 1e-9) <= rate <= MAX_SAMPLE_RATE_HZ * (1 + 1e-9):
        raise RecordingFormatError(
            f"{path.name}: the sample interval is {step:g} s ({rate:g} Hz); recordings are "
            f"sampled at {MIN_SAMPLE_RATE_HZ:g} Hz to {MAX_SAMPLE_RATE_HZ:g} Hz"
        )
    off = np.flatnonzero(np.abs(dt - step) > 0.01 * step)
    if off.size:
        raise RecordingFormatError(
            f"{path.name}: time_s is irregular: the sample interval is {step:g} s, but "
            f"{dt[off[0]]:g} s at data row {off[0] + 2} ({off.size} irregular intervals)"
        )
    if "frequency_hz" in data:
        freq = data["frequency_hz"]
        bad = np.flatnonzero((freq < 0) | (freq >= rate / 2))
        if bad.size:
            raise RecordingFormatError(
                f"{path.name}: frequency_hz is {freq[bad[0]]:g} Hz at data row {bad[0] + 1}; "
                f"it must be 0 (rest) or above 0 and below Nyquist ({rate / 2:g} Hz)"
            )
    return data


def _names(names: list[str]) -> str:
    """Return column names for a message: the first 8, each shown in at most ~40 characters."""
    shown = [repr(n) if len(repr(n)) <= 40 else repr(n)[:36] + "..." for n in names[:8]]
    more = f" and {len(names) - 8} more" if len(names) > 8 else ""
    return (", ".join(shown) or "none") + more


def _check_columns(path: Path, names: list[str]) -> None:
    """Refuse a recording without the required columns, naming what it has (bounded)."""
    missing = [c for c in REQUIRED_COLUMNS if c not in names]
    if not missing:
        return
    hint = ""
    if len(names) == 1 and any(sep in names[0] for sep in ";\t"):
        sep = "';'" if ";" in names[0] else "tabs"
        hint = f" (the columns seem separated by {sep}; a recording's CSV is comma-separated)"
    raise RecordingFormatError(
        f"{path.name}: missing column(s) {', '.join(missing)}; found {_names(names)}{hint}"
    )


def _csv_header(fh: IO[bytes], path: Path) -> list[str]:
    """Read the CSV's header line (bounded), its names stripped of blanks and quotes."""
    import csv

    head = fh.read(_MAX_HEADER_BYTES + 1)
    fh.seek(0)
    start = 3 if head.startswith(b"\xef\xbb\xbf") else 0  # a UTF-8 byte-order mark
    while head.startswith((b"\n", b"\r\n"), start):  # blank lines before it (pandas skips them)
        start = head.index(b"\n", start) + 1
    head = head[start:]
    end = head.find(b"\n")
    if end < 0 and len(head) > _MAX_HEADER_BYTES - start:
        raise RecordingFormatError(
            f"{path.name}: the header line is longer than {_MAX_HEADER_BYTES >> 20} MiB; "
            "not a recording"
        )
    line = head[: end if end >= 0 else len(head)]
    try:
        text = line.decode("utf-8-sig").rstrip("\r")
    except UnicodeDecodeError as exc:
        raise RecordingFormatError(
            f"{path.name}: the header is not UTF-8 text (byte {exc.start})"
        ) from None
    names = [n.strip() for n in next(csv.reader([text]), [])]
    if len(names) > _MAX_COLUMNS:
        raise RecordingFormatError(
            f"{path.name}: {len(names)} columns; a recording has at most {_MAX_COLUMNS}"
        )
    twice = [n for n in _COLUMNS if names.count(n) > 1]
    if twice:
        raise RecordingFormatError(f"{path.name}: column {twice[0]} appears more than once")
    _check_columns(path, names)
    return names


def _read_csv(fh: IO[bytes], path: Path) -> dict[str, np.ndarray]:
    import pandas as pd

    names = _csv_header(fh, path)
    try:
        with warnings.catch_warnings():
            # a row longer than the header is an error, not a warning on stderr; mixed types
            # are found below, column by column
            warnings.simplefilter("error", pd.errors.ParserWarning)
            warnings.simplefilter("ignore", pd.errors.DtypeWarning)
            # index_col=False: a trailing comma on every row is not an index column that
            # shifts every value one column to the left
            frame = pd.read_csv(fh, index_col=False)
    except pd.errors.EmptyDataError:
        raise RecordingFormatError(f"{path.name}: the file is empty") from None
    except (
        pd.errors.ParserError,
        pd.errors.ParserWarning,
        UnicodeDecodeError,
        OSError,
        ValueError,
    ) as exc:
        reason = " ".join(str(exc).split())[:200]
        raise RecordingFormatError(f"{path.name}: not a readable CSV file ({reason})") from None
    if len(frame.columns) != len(names):
        raise RecordingFormatError(
            f"{path.name}: not a readable CSV file ({len(frame.columns)} columns read, "
            f"{len(names)} named in the header)"
        )
    frame.columns = names
    out = {}
    for name in frame.columns:
        if name in _COLUMNS:
            values = pd.to_numeric(frame[name], errors="coerce").to_numpy(dtype=float)
            bad = np.flatnonzero(np.isnan(values) & ~frame[name].isna().to_numpy())
            if bad.size:
                text = str(frame[name].iloc[bad[0]])
                raise RecordingFormatError(
                    f"{path.name}: column {name} has a non-numeric value "
                    f"{text[:40]!r} at data row {bad[0] + 1}"
                )
            out[name] = values
    return out


def _read_mat(fh: IO[bytes], path: Path) -> dict[str, np.ndarray]:
    """Read the numeric variables of a MAT file, v4 to v7 (scipy) or v7.3 (HDF5)."""
    import scipy.io

    if looks_like_hdf5(fh.fileno()):
        return _read_mat73(fh, path)
    try:
        mat = scipy.io.loadmat(fh, squeeze_me=True)
    except (*_MAT_ERRORS, scipy.io.matlab.MatReadError) as exc:
        reason = " ".join(str(exc).split())[:200] or type(exc).__name__
        raise RecordingFormatError(f"{path.name}: not a readable MAT file ({reason})") from None
    out = {}
    for name, value in mat.items():
        if name.startswith("__"):
            continue
        arr = np.atleast_1d(np.asarray(value))
        if arr.dtype.kind not in "fiu":
            if name in _COLUMNS:  # not "missing": it is there, but not as real numbers
                kind = {"c": "complex numbers", "U": "text", "S": "text"}.get(
                    arr.dtype.kind, "no real numbers"
                )
                raise RecordingFormatError(
                    f"{path.name}: variable {name} holds {kind}, not real numbers"
                )
            continue
        out[name] = arr.astype(float).ravel()
    _check_columns(path, [n for n in mat if not n.startswith("__")])  # name every variable
    return out


_MATLAB_NUMERIC = frozenset(
    {"double", "single", "int8", "int16", "int32", "int64", "uint8", "uint16", "uint32", "uint64"}
)


def _read_mat73(fh: IO[bytes], path: Path) -> dict[str, np.ndarray]:
    """Read the numeric variables of a MAT v7.3 file: an HDF5 file, one dataset each.

    MATLAB names each variable's class in a ``MATLAB_class`` attribute; only
    real numeric vectors (stored as 1 x N or N x 1) are taken. The file is
    opened through :func:`sysid_jms._hdf5.open_hdf5_fd`: a link, external
    storage or virtual dataset anywhere in it is refused before anything is
    read, and a variable is checked (type, shape, stored size) before it is.
    """
    import h5py

    label = f"recording {str(path)!r}"
    out = {}
    with open_hdf5_fd(fh.fileno(), label, error=RecordingFormatError) as f:
        for name in f:
            if name.startswith("#"):
                continue
            node = Typed(f, label, RecordingFormatError).member(name, object, "a variable")
            if not isinstance(node, h5py.Dataset):
                continue
            try:
                kind = Typed(node, f"{label}: {name}", RecordingFormatError).str(
                    "MATLAB_class", "double"
                )
            except RecordingFormatError:
                continue  # not a variable MATLAB would call numeric
            dtype = node.dtype
            if kind not in _MATLAB_NUMERIC or dtype.kind not in "fiu" or dtype.fields:
                continue  # text, logicals, complex, structs, cells
            wanted = name in _COLUMNS
            shape = node.shape  # None: a null dataspace (h5py.Empty), no values at all
            if shape is None or len(shape) > 2 or sum(d > 1 for d in shape) > 1:
                if wanted:
                    what = "no values (a null dataspace)" if shape is None else f"shape {shape}"
                    raise RecordingFormatError(
                        f"{path.name}: variable {name} has {what}, not a vector"
                    )
                continue
            if node.size > _MAX_VARIABLE_VALUES or not plausible_size(node):
                raise RecordingFormatError(
                    f"{path.name}: variable {name} claims {node.size} values, more than it "
                    "stores (or than an import takes)"
                )
            try:
                out[name] = np.asarray(node[()], dtype=float).ravel()
            except (OSError, RuntimeError, ValueError) as exc:
                reason = " ".join(str(exc).split())[:200]
                raise RecordingFormatError(
                    f"{path.name}: variable {name} cannot be read ({reason})"
                ) from None
    return out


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
        lo, hi = steady_part(c[first:last], t[first:last], guess)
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
        Decoupling gain the recording was made with (0 to the protocols' largest).
    out : str or Path
        The archive to create; it must not exist.

    Returns
    -------
    Path

    Raises
    ------
    RecordingFormatError
        If the recording cannot be imported, or ``estimate`` could not use it;
        nothing is written.
    ArchiveError
        If ``out`` exists or cannot be written (nothing appears at ``out``).
    """
    source, out = Path(source), Path(out)
    if isinstance(alpha, bool) or not (math.isfinite(alpha) and 0.0 <= alpha <= MAX_ALPHA):
        raise RecordingFormatError(f"alpha must be from 0 to {MAX_ALPHA:g}, got {alpha!r}")
    if os.path.lexists(out):  # early, before reading: the publication never overwrites either
        raise ArchiveError(f"archive {str(out)!r} already exists; refusing to overwrite it")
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
    if len(steps) > MAX_STEPS:
        raise RecordingFormatError(
            f"{source.name}: found {len(steps)} steps; an archive holds at most {MAX_STEPS}"
        )
    fs = 1.0 / float(np.median(np.diff(t)))
    planned = [_plan_step(source, i, a, b, f, t, c, fs) for i, (a, b, f) in enumerate(steps)]
    digest = sha256_file(source, error=RecordingFormatError)
    with staged_path(out, error=ArchiveError, what="archive") as tmp:
        writer = ArchiveWriter.create_imported(
            tmp,
            alpha=alpha,
            sample_rate_hz=fs,
            n_steps=len(planned),
            source_name=source.name,
            source_sha256=digest,
            publish_as=out,
        )
        with writer:
            for step in planned:
                writer.write_step(step, _recording(step, data, alpha, fs))
            writer.finish()
    return out


def _plan_step(
    source: Path, i: int, a: int, b: int, f: float, t: np.ndarray, c: np.ndarray, fs: float
) -> Step:
    """Check one found step, and return it as a Step (its planned window the steady part)."""
    where = f"{source.name}: step {i} (rows {a + 1} to {b})"
    if b - a > MAX_SAMPLES:
        raise RecordingFormatError(
            f"{where}: {b - a} samples; an archive's step holds at most {MAX_SAMPLES} "
            "(split the recording into shorter steps)"
        )
    if not (math.isfinite(f) and 0.0 < f < fs / 2):
        raise RecordingFormatError(
            f"{where}: frequency {f:g} Hz; it must be above 0 and below Nyquist ({fs / 2:g} Hz)"
        )
    if f * HARMONICS >= fs / 2:
        raise RecordingFormatError(
            f"{where}: frequency {f:g} Hz; an estimate fits its harmonics up to the "
            f"{HARMONICS}th, which must stay below Nyquist ({fs / 2:g} Hz): at most "
            f"{fs / 2 / HARMONICS:g} Hz"
        )
    duration = (b - a) / fs
    if f * duration < 1.0:
        raise RecordingFormatError(
            f"{where}: {duration:g} s is shorter than one period at {f:g} Hz"
        )
    if not np.ptp(c[a:b]) > 0:
        raise RecordingFormatError(f"{where}: the command is constant ({c[a]:g} m/s)")
    lo, hi = steady_part(c[a:b], t[a:b], f)
    amp = float(np.abs(c[a + lo : a + hi]).max())
    if not amp >= MIN_COMMAND_MPS:
        raise RecordingFormatError(
            f"{where}: the command's amplitude is {amp:g} m/s where it should be steady, "
            f"below {MIN_COMMAND_MPS:g} m/s"
        )
    return Step(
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


def _recording(step: Step, data: dict[str, np.ndarray], alpha: float, fs: float) -> Recording:
    """Return the rows of one step as the Recording a rig would have made of them."""
    rows = slice(step.start_sample, step.start_sample + step.n_samples)
    c = data["command_mps"][rows]
    return Recording(
        step=step.index,
        sample_rate_hz=fs,
        time_s=data["time_s"][rows],
        command_mps=c,
        agonist_command_mps=alpha * c,
        tension_n=data["tension_n"][rows],
        position_m=data["position_m"][rows],
    )
