"""Measurement quality from the archives a fit was made of: amplitudes, capping, time traces.

A FIT.json names its input archives with their SHA-256 (the provenance).
When an archive is still where it was, unchanged, the report reads it for
what a lab checks at a glance: per step, the planned and the achieved
command amplitude (was it capped at the protocol's ``max_command_mps``?) and
the response amplitudes, and the time traces of the worst steps. An archive
that is gone or has changed is named, and nothing is read from it.

Amplitudes are the fundamental's, by least squares of an offset, a ramp
and a sine and cosine at the step's frequency over its planned measurement
window: what the stepped sine actually played and recorded.
"""

from __future__ import annotations

import math
import os
import stat
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray

from .._files import sha256_file
from ..archive import iter_steps
from ..exceptions import SysidError
from ..fit import FitResult

__all__ = [
    "AMPLITUDE_HEADER",
    "MAX_ARCHIVES",
    "MAX_ARCHIVE_BYTES",
    "ArchiveSteps",
    "StepAmplitudes",
    "amplitude_rows",
    "read_archives",
    "trace_items",
    "worst_points",
]


@dataclass(frozen=True)
class StepAmplitudes:
    """One step's planned and achieved amplitudes (fundamental, over the planned window)."""

    index: int
    frequency_hz: float
    planned_mps: float
    command_mps: float
    capped: bool | None  # None: the archive does not say
    tension_n: float
    position_m: float


@dataclass(frozen=True, eq=False)
class ArchiveSteps:
    """What was read of one archive: its steps' amplitudes and, for some, their samples."""

    path: str
    name: str
    steps: tuple[StepAmplitudes, ...]
    traces: Mapping[int, Mapping[str, NDArray[np.float64]]]
    windows: Mapping[int, tuple[int, int]]


def _amplitude(t: NDArray, y: NDArray, frequency_hz: float) -> float:
    w = 2 * math.pi * frequency_hz
    x = np.column_stack([np.ones_like(t), t - t.mean(), np.cos(w * t), np.sin(w * t)])
    coef, *_ = np.linalg.lstsq(x, y, rcond=None)
    return float(math.hypot(coef[2], coef[3]))


#: Largest archive the report reads (and hashes) [bytes]; a larger file is named, not read.
MAX_ARCHIVE_BYTES = 2 << 30
#: Most archives one fit's report reads.
MAX_ARCHIVES = 20


def _locate(item: Mapping[str, Any], folder: Path | None) -> tuple[Path | None, str]:
    """Find the archive an input names: as given, or relative to the FIT.json's folder."""
    path = Path(str(item.get("path")))
    candidates = [path]
    if folder is not None and not path.is_absolute():
        candidates += [folder / path, folder / path.name]
    for candidate in candidates:
        try:
            st = os.stat(candidate)
        except (OSError, ValueError):
            continue
        if not stat.S_ISREG(st.st_mode):
            return None, f"{path}: not a regular file"
        if st.st_size > MAX_ARCHIVE_BYTES:
            return None, f"{path}: larger than {MAX_ARCHIVE_BYTES >> 30} GiB, not read"
        if sha256_file(candidate) == item.get("sha256"):
            return candidate, ""
        return None, f"{path}: changed since the fit (its SHA-256 differs)"
    return None, f"{path}: not found"


def read_archives(
    fit: FitResult, keep: Mapping[str, set[int]] | None = None, *, folder: Path | None = None
) -> tuple[list[ArchiveSteps], list[str]]:
    """Read the fit's input archives that are still there and unchanged.

    Parameters
    ----------
    fit : FitResult
    keep : mapping, optional
        Protocol name -> the step indices whose samples to keep (for traces).
    folder : Path, optional
        The FIT.json's folder: a relative path is looked for there too.

    Returns
    -------
    archives : list of ArchiveSteps
    missing : list of str
        One line per archive that could not be read, saying why.
    """
    out, missing = [], []
    items = [i for i in fit.provenance.get("inputs", []) if i.get("kind") == "archive"]
    for n, item in enumerate(items):
        path = Path(str(item.get("path")))
        if n >= MAX_ARCHIVES:
            missing.append(f"{path}: more than {MAX_ARCHIVES} archives, not read")
            continue
        if not isinstance(item.get("sha256"), str):
            missing.append(f"{path}: no SHA-256 recorded, so it cannot be checked")
            continue
        name = str(item.get("protocol_name") or path.stem)
        try:
            found, why = _locate(item, folder)
            if found is None:
                missing.append(why)
                continue
            known = not item.get("imported")  # an imported recording cannot say
            wanted = (keep or {}).get(name, set())
            steps, traces, windows = [], {}, {}
            for info, ch in iter_steps(found):
                lo, hi = info.planned_window
                if hi - lo < 4:
                    continue
                t = ch["time_s"][lo:hi]
                f = info.frequency_hz
                steps.append(
                    StepAmplitudes(
                        index=info.index,
                        frequency_hz=f,
                        planned_mps=info.amplitude_mps,
                        command_mps=_amplitude(t, ch["command_mps"][lo:hi], f),
                        capped=info.capped if known else None,
                        tension_n=_amplitude(t, ch["tension_n"][lo:hi], f),
                        position_m=_amplitude(t, ch["position_m"][lo:hi], f),
                    )
                )
                if info.index in wanted:
                    traces[info.index] = ch
                    windows[info.index] = (lo, hi)
            out.append(ArchiveSteps(str(found), name, tuple(steps), traces, windows))
        except (SysidError, OSError) as exc:
            missing.append(f"{path}: {' '.join(str(exc).split())}")
    return out, missing


def worst_points(fit: FitResult, n: int = 3) -> list[tuple[str, int, str]]:
    """Return the ``n`` worst steps as (dataset, step, why): flagged first, then lowest SNR."""
    scored: list[tuple[float, str, int, str]] = []
    for ds in fit.datasets:
        p = ds.points
        for i in range(len(p)):
            snr = float(p.snr_db[i])
            flags = p.flags[i]
            if flags:
                why = f"flagged {', '.join(flags)}"
                score = -1e9 + (snr if math.isfinite(snr) else 0.0)
            else:
                why = f"lowest SNR ({snr:.1f} dB, {ds.output})"
                score = snr if math.isfinite(snr) else 1e9
            scored.append((score, ds.dataset, int(p.step[i]), why))
    scored.sort(key=lambda s: s[0])
    seen: set[tuple[str, int]] = set()
    out = []
    for _, name, step, why in scored:
        if (name, step) in seen:
            continue
        seen.add((name, step))
        out.append((name, step, why))
        if len(out) == n:
            break
    return out


def amplitude_rows(archives: Sequence[ArchiveSteps]) -> list[list[str]]:
    """Rows of the per-step amplitude table."""
    rows = []
    for a in archives:
        for s in a.steps:
            rows.append(
                [
                    a.name,
                    str(s.index),
                    f"{s.frequency_hz:.5g}",
                    f"{s.planned_mps:.4g}",
                    f"{s.command_mps:.4g}",
                    "unknown" if s.capped is None else "CAPPED" if s.capped else "no",
                    f"{s.tension_n:.4g}",
                    f"{s.position_m:.4g}",
                ]
            )
    return rows


AMPLITUDE_HEADER = [
    "dataset",
    "step",
    "f [Hz]",
    "commanded (after any cap) [m/s]",
    "achieved command [m/s]",
    "capped at max_command_mps",
    "tension amplitude [N]",
    "position amplitude [m]",
]


def trace_items(
    archives: Sequence[ArchiveSteps], worst: Sequence[tuple[str, int, str]]
) -> list[tuple[str, int, str, Mapping[str, Any], tuple[int, int], float]]:
    """Return the worst steps whose samples were read: (dataset, step, why, samples, window, f)."""
    by_name = {a.name: a for a in archives}
    out = []
    for name, step, why in worst:
        a = by_name.get(name)
        if a is not None and step in a.traces:
            f = next(s.frequency_hz for s in a.steps if s.index == step)
            out.append((name, step, why, a.traces[step], a.windows[step], f))
    return out
