"""Reading archives: the schema's records, and every attribute and channel checked first.

Files are opened through :func:`sysid_jms._hdf5.open_hdf5`: a regular file,
read-only and without the HDF5 file lock (so an archive that a sweep is
writing can be read: the steps whose ``complete`` attribute is set), walked
once for anything reaching outside it. Every attribute's type and range, and
every completed step's channels (present, 1-D, float, ``n_samples`` long,
storing what they claim) are checked before a sample is read; anything else
is one ArchiveError naming the archive, the object and what was expected.
The layout is in :mod:`sysid_jms.archive.store` and docs/archive-format.md.
"""

from __future__ import annotations

import contextlib
import fcntl
import math
import os
import re
import stat
import time
from collections.abc import Iterator
from dataclasses import dataclass, replace
from pathlib import Path
from typing import Any

import h5py
import numpy as np

from .._hdf5 import open_hdf5
from .._hdf5_typed import Typed
from ..acquisition import CHANNELS
from ..exceptions import ArchiveError
from ..excitation.sequence import MAX_STEP_SAMPLES

__all__ = [
    "ABORT_KINDS",
    "ANGLES_SCHEMA_VERSION",
    "DWELL_STOPS",
    "FORMAT_NAME",
    "HOLD_PREFIX",
    "MAX_ABS_SAMPLE",
    "MAX_SAMPLES",
    "MAX_STEPS",
    "MIN_COMMAND_MPS",
    "NEWEST_SCHEMA_VERSION",
    "SCHEMA_VERSION",
    "ArchiveInfo",
    "StepInfo",
    "being_written",
    "iter_steps",
    "read_info",
    "read_protocol_text",
    "read_step",
]

FORMAT_NAME = "sysid_jms.archive"
#: 2: each step records its planned and achieved dwell and why it stopped (adaptive dwell).
#: The version a sweep at one operating point writes (unchanged by the angles).
SCHEMA_VERSION = 2
#: 3: a sweep across angles; each step also records its angle and the rig's hold record.
ANGLES_SCHEMA_VERSION = 3
#: The newest version this sysid_jms reads.
NEWEST_SCHEMA_VERSION = ANGLES_SCHEMA_VERSION
#: Prefix of a step's attributes that hold the rig's hold record (``hold_rho``, ...).
HOLD_PREFIX = "hold_"
#: Why a step's measurement ended: the target sigma, a flag no dwell clears (stopped early),
#: the maximum dwell, or a fixed dwell.
DWELL_STOPS = ("target", "flagged", "max_dwell", "fixed")
#: Most samples a step may hold: the most any protocol's step has (an archive
#: claiming more is refused before a sample is read; an import refuses a longer step).
MAX_SAMPLES = MAX_STEP_SAMPLES
#: Most steps an archive may plan.
MAX_STEPS = 100_000
#: Why a sweep was stopped: a safety limit, or a rig fault.
ABORT_KINDS = ("limit", "fault")
#: Largest magnitude of any sample (SI units) that an estimate, or an import, accepts.
MAX_ABS_SAMPLE = 1e9
#: Smallest command amplitude [m/s] in a step's planned window that an estimate accepts.
MIN_COMMAND_MPS = 1e-12
_STEP_NAME = re.compile(r"[0-9]{4,6}")


@dataclass(frozen=True)
class StepInfo:
    """What the archive says of one completed step.

    Attributes
    ----------
    index : int
    frequency_hz : float
    amplitude_mps : float
    n_samples : int
    n_ramp : int
        Samples of the ramp up at the start of the step (0 when unknown).
    measure_start : int
        First sample of the planned measurement window.
    n_measure : int
    flags : tuple of str
    capped : bool or None
        The command amplitude was capped at the protocol's ``max_command_mps``
        (None in archives that do not say).
    dwell_planned_s, dwell_s : float
        The measurement window as planned, and as measured [s]; the two are
        equal but for an adaptive dwell (schema 1: ``n_measure`` / rate).
    dwell_stop : {"target", "flagged", "max_dwell", "fixed"}
        Why the measurement ended (schema 1: ``fixed``).
    extended_periods : int
        Whole periods an adaptive dwell added (schema 1: 0).
    angle_deg : float or None
        Joint angle [deg] the step was played at (schema 3, a sweep across
        angles); None at one operating point.
    hold : mapping or None
        The rig's record of the angle it held for the step (schema 3):
        ``angle_deg``, ``rho`` (r_ag / r_ant measured there) and whatever
        else the rig measured (``rho_sigma``, ``r_ant_m``, ...), numbers or
        text; None when the step has none.
    alpha : float or None
        The step's own decoupling gain (a designed experiment's steps); None:
        the archive's ``alpha``.
    """

    index: int
    frequency_hz: float
    amplitude_mps: float
    n_samples: int
    n_ramp: int
    measure_start: int
    n_measure: int
    flags: tuple[str, ...]
    capped: bool | None = None
    dwell_planned_s: float = 0.0
    dwell_s: float = 0.0
    dwell_stop: str = "fixed"
    extended_periods: int = 0
    angle_deg: float | None = None
    hold: dict[str, float | str] | None = None
    alpha: float | None = None

    @property
    def planned_window(self) -> tuple[int, int]:
        """Sample range of the planned measurement window (after ramp and settling)."""
        return self.measure_start, self.measure_start + self.n_measure

    def to_dict(self) -> dict[str, Any]:
        """Return a plain-JSON dict."""
        return {
            "index": self.index,
            "frequency_hz": self.frequency_hz,
            "amplitude_mps": self.amplitude_mps,
            "n_samples": self.n_samples,
            "n_ramp": self.n_ramp,
            "measure_start": self.measure_start,
            "n_measure": self.n_measure,
            "flags": list(self.flags),
            "capped": self.capped,
            "dwell_planned_s": self.dwell_planned_s,
            "dwell_s": self.dwell_s,
            "dwell_stop": self.dwell_stop,
            "extended_periods": self.extended_periods,
            **({} if self.angle_deg is None else {"angle_deg": self.angle_deg}),
            **({} if self.hold is None else {"hold": dict(self.hold)}),
            **({} if self.alpha is None else {"alpha": self.alpha}),
        }


@dataclass(frozen=True)
class ArchiveInfo:
    """Summary of an archive (``sysid-jms info``).

    Attributes
    ----------
    path : str
    schema_version : int
    complete : bool
    abort_reason : str or None
    alpha : float
    sample_rate_hz : float
    protocol_name : str
    protocol_sha256 : str
    n_steps_planned : int
    steps : tuple of StepInfo
    created_utc : str
    software_version : str
    rig_kind : str
    imported : bool
    seed : int or None
    abort_kind : {"limit", "fault"} or None
        Why the sweep was stopped, when it was ("limit" for archives written
        before the kind was recorded).
    abort_step : int or None
        The step at which the sweep was stopped (``/abort``'s ``step``; None when
        it was not, or the archive does not say).
    abort_refused : bool
        The rig refused that step before playing any of it (a move to its angle, or
        the angle, would have broken a limit): ``/abort`` holds no samples.
    being_written : bool
        Another process held the archive's write lock when it was read: the
        steps listed are those complete at that moment.
    specimen_name : str or None
        The simulated specimen's name, from the rig's description (None for a
        live rig or when the description does not say).
    """

    path: str
    schema_version: int
    complete: bool
    abort_reason: str | None
    alpha: float
    sample_rate_hz: float
    protocol_name: str
    protocol_sha256: str
    n_steps_planned: int
    steps: tuple[StepInfo, ...]
    created_utc: str
    software_version: str
    rig_kind: str
    imported: bool
    seed: int | None
    abort_kind: str | None = None
    being_written: bool = False
    specimen_name: str | None = None
    abort_step: int | None = None
    abort_refused: bool = False

    def to_dict(self) -> dict[str, Any]:
        """Return a plain-JSON dict."""
        return {
            "path": self.path,
            "schema_version": self.schema_version,
            "complete": self.complete,
            "abort_reason": self.abort_reason,
            "abort_kind": self.abort_kind,
            "abort_step": self.abort_step,
            "abort_refused": self.abort_refused,
            "being_written": self.being_written,
            "alpha": self.alpha,
            "sample_rate_hz": self.sample_rate_hz,
            "protocol_name": self.protocol_name,
            "protocol_sha256": self.protocol_sha256,
            "n_steps_planned": self.n_steps_planned,
            "n_steps_complete": len(self.steps),
            "steps": [s.to_dict() for s in self.steps],
            "created_utc": self.created_utc,
            "software_version": self.software_version,
            "rig_kind": self.rig_kind,
            "imported": self.imported,
            "seed": self.seed,
            "specimen_name": self.specimen_name,
        }


def being_written(path: str | Path) -> bool:
    """Return whether another process holds the write lock of the archive at ``path``.

    A sweep (and HDF5 itself, for any file opened for writing) holds an
    exclusive ``flock`` on the file while it writes; this tries a shared one,
    without waiting, on a fresh descriptor. Missing files, and anything but a
    regular file, are not being written.
    """
    try:
        fd = os.open(path, os.O_RDONLY | os.O_NONBLOCK | getattr(os, "O_CLOEXEC", 0))
    except OSError:
        return False
    try:
        if not stat.S_ISREG(os.fstat(fd).st_mode):
            return False
        try:
            fcntl.flock(fd, fcntl.LOCK_SH | fcntl.LOCK_NB)
        except BlockingIOError:
            return True
        except OSError:  # a file system without locks
            return False
        fcntl.flock(fd, fcntl.LOCK_UN)
        return False
    finally:
        os.close(fd)


def _label(path: str | Path) -> str:
    return f"archive {str(path)!r}"


def _check_format(f: h5py.File, path: str | Path) -> None:
    """Refuse an HDF5 file that is not a sysid_jms archive, or one of a newer schema."""
    Typed(f, _label(path), ArchiveError).check_format(
        FORMAT_NAME, NEWEST_SCHEMA_VERSION, name=str(path), kind="archive"
    )


@contextlib.contextmanager
def _opened(path: str | Path) -> Iterator[h5py.File]:
    with open_hdf5(path, error=ArchiveError, what="archive") as f:
        _check_format(f, path)
        yield f


#: How long a reader retries an archive a sweep is writing, if it caught the file mid-write [s].
LIVE_RETRY_S = 5.0


@contextlib.contextmanager
def _consistent(path: str | Path) -> Iterator[tuple[h5py.File, _Contents]]:
    """Open an archive and read its summary; retry while a sweep writes it and it reads torn.

    Without SWMR (which would forbid a new group per step) a file open for
    writing is consistent on disk only between the writer's flushes; a reader
    that catches it in the middle of one sees a torn structure. While the file
    is being written such a read is retried, every 50 ms for up to
    ``LIVE_RETRY_S``; the writer flushes after every step.
    """
    deadline = time.monotonic() + LIVE_RETRY_S
    while True:
        stack = contextlib.ExitStack()
        try:
            f = stack.enter_context(_opened(path))
            contents = _read(f, path)
        except ArchiveError:
            stack.close()
            if time.monotonic() > deadline or not being_written(path):
                raise
            time.sleep(0.05)
            continue
        with stack:
            yield f, contents
        return


@dataclass(frozen=True)
class _Contents:
    """An archive's checked summary, its completed step groups, and the names of cut ones."""

    info: ArchiveInfo
    groups: dict[int, h5py.Group]
    partial: list[str]


def _read(f: h5py.File, path: str | Path) -> _Contents:
    """Check and read everything but the samples (every channel is checked, not read)."""
    label = _label(path)
    root = Typed(f, label, ArchiveError)
    fs = root.float("sample_rate_hz", above=0.0)
    steps: list[StepInfo] = []
    groups: dict[int, h5py.Group] = {}
    partial: list[str] = []
    if "steps" in f:
        group = Typed(root.member("steps", h5py.Group, "a group"), f"{label}: /steps", ArchiveError)
        for name in sorted(group.obj):
            if not _STEP_NAME.fullmatch(name):
                raise group.fail(f"{name!r} is not a step (steps are named 0000, 0001, ...)")
            node = group.member(name, h5py.Group, "a step group")
            step = Typed(node, f"{label}: /steps/{name}", ArchiveError)
            if not step.bool("complete", False):
                partial.append(name)
                continue
            steps.append(_step_info(step, name, fs))
            groups[steps[-1].index] = node
    reason = root.str("abort_reason", "")
    kind, abort_step, refused = None, None, False
    if "abort" in f:
        abort = Typed(root.member("abort", h5py.Group, "a group"), f"{label}: /abort", ArchiveError)
        kind = abort.str("kind", "limit")
        if kind not in ABORT_KINDS:
            raise abort.fail(f"attribute 'kind' must be 'limit' or 'fault', got {kind!r}")
        abort_step = abort.int("step", None, minimum=0, maximum=MAX_STEPS)
        refused = abort.bool("refused", False)  # absent before refusals were recorded
    elif reason:
        kind = "limit"
    seed = root.int("seed", -1, minimum=-1, maximum=2**64 - 1)
    schema = root.int("schema_version", minimum=1, maximum=NEWEST_SCHEMA_VERSION)
    info = ArchiveInfo(
        specimen_name=_specimen_name(root, label),
        path=str(path),
        schema_version=schema,
        complete=root.bool("complete"),
        abort_reason=reason or None,
        alpha=root.float("alpha"),
        sample_rate_hz=fs,
        protocol_name=root.str("protocol_name"),
        protocol_sha256=root.str("protocol_sha256"),
        n_steps_planned=root.int("n_steps_planned", minimum=0, maximum=MAX_STEPS),
        steps=tuple(steps),
        created_utc=root.str("created_utc"),
        software_version=root.str("software_version"),
        rig_kind=root.str("rig_kind"),
        imported=root.bool("imported", False),
        seed=None if seed < 0 else seed,
        abort_kind=kind,
        abort_step=abort_step,
        abort_refused=refused,
    )
    return _Contents(info, groups, partial)


def _specimen_name(root: Typed, label: str) -> str | None:
    """Return the simulated specimen's name from the rig's description, or None.

    The description is JSON text written by the rig; anything but an object
    with a short string ``specimen_name`` (a live rig, an old or odd archive)
    gives None rather than an error: it is shown, never used.
    """
    if "rig" not in root.obj:
        return None
    try:
        rig = Typed(root.member("rig", h5py.Group, "a group"), f"{label}: /rig", ArchiveError)
        description = rig.json("description", None)
    except ArchiveError:
        return None
    name = description.get("specimen_name") if isinstance(description, dict) else None
    return name if isinstance(name, str) and 0 < len(name) <= 64 and name.isprintable() else None


def _step_info(step: Typed, name: str, fs: float) -> StepInfo:
    """Check one completed step's attributes and its channels' shapes and types."""
    index = step.int("index", minimum=0, maximum=MAX_STEPS)
    if index != int(name):
        raise step.fail(f"attribute 'index' is {index}, but the step is named {name!r}")
    n = step.int("n_samples", minimum=1, maximum=MAX_SAMPLES)
    frequency = step.float("frequency_hz", above=0.0)
    if frequency >= fs / 2:
        raise step.fail(
            f"attribute 'frequency_hz' is {frequency:g} Hz, at or above Nyquist ({fs / 2:g} Hz)"
        )
    start = step.int("measure_start", minimum=0, maximum=n)
    flags = step.json("flags")
    if not isinstance(flags, list) or not all(isinstance(x, str) for x in flags):
        raise step.fail("attribute 'flags' must be a JSON list of strings")
    for channel in CHANNELS:
        step.vector(channel, n)
    n_measure = step.int("n_measure", minimum=0, maximum=n - start)
    # a step of schema 1 records no dwell: it was measured as planned
    dwell: dict[str, Any] = {"dwell_planned_s": n_measure / fs, "dwell_s": n_measure / fs}
    if "dwell_stop" in step.obj.attrs:  # schema 2
        dwell = {
            "dwell_stop": step.str("dwell_stop"),
            "extended_periods": step.int("extended_periods", minimum=0, maximum=MAX_SAMPLES),
            "dwell_planned_s": step.float("dwell_planned_s", minimum=0.0),
            "dwell_s": step.float("dwell_s", minimum=0.0),
        }
        if dwell["dwell_stop"] not in DWELL_STOPS:
            raise step.fail(
                f"attribute 'dwell_stop' must be one of {', '.join(DWELL_STOPS)}, "
                f"got {dwell['dwell_stop']!r}"
            )
        if abs(dwell["dwell_s"] - n_measure / fs) > 0.5 / fs:
            raise step.fail(
                f"attribute 'dwell_s' is {dwell['dwell_s']:g} s, but n_measure is {n_measure} "
                f"samples ({n_measure / fs:g} s)"
            )
        if dwell["dwell_planned_s"] > dwell["dwell_s"] + 0.5 / fs:
            raise step.fail("attribute 'dwell_planned_s' exceeds 'dwell_s'")
        added = dwell["extended_periods"]
        if dwell["dwell_stop"] == "fixed" and added:
            raise step.fail(f"a fixed dwell records {added} periods added ('extended_periods')")
        # each window ends within half a sample of a whole period: the extension is
        # its periods to within a sample
        extra_s = dwell["dwell_s"] - dwell["dwell_planned_s"]
        if abs(added / frequency - extra_s) > 1.0 / fs + 1e-9 * dwell["dwell_s"]:
            raise step.fail(
                f"attribute 'extended_periods' is {added} ({added / frequency:g} s at "
                f"{frequency:g} Hz), but 'dwell_s' - 'dwell_planned_s' is {extra_s:g} s"
            )
    return StepInfo(
        **_angle(step),
        index=index,
        frequency_hz=frequency,
        amplitude_mps=step.float("amplitude_mps", minimum=0.0),
        n_samples=n,
        n_ramp=step.int("n_ramp", 0, minimum=0, maximum=n),
        measure_start=start,
        n_measure=n_measure,
        flags=tuple(flags),
        capped=step.bool("capped", None),
        alpha=step.float("alpha", None),
        **dwell,
    )


def _angle(step: Typed) -> dict[str, Any]:
    """Read a step's angle and hold record (schema 3), when it has them."""
    attrs = step.obj.attrs
    if "angle_deg" not in attrs:
        if any(str(k).startswith(HOLD_PREFIX) for k in attrs):
            raise step.fail(f"a hold record ('{HOLD_PREFIX}...') without 'angle_deg'")
        return {}
    angle = step.float("angle_deg", minimum=-360.0)
    if angle > 360.0:
        raise step.fail(f"attribute 'angle_deg' must be <= 360, got {angle!r}")
    hold: dict[str, float | str] = {}
    for key in sorted(str(k) for k in attrs):
        if not key.startswith(HOLD_PREFIX):
            continue
        name = key[len(HOLD_PREFIX) :]
        raw = attrs[key]
        text = isinstance(raw, (str, bytes)) or (
            isinstance(raw, np.ndarray) and raw.dtype.kind in "SUO"
        )
        hold[name] = step.str(key) if text else step.float(key, finite=False)
    if not hold:
        return {"angle_deg": angle}
    for name, rule in (("angle_deg", "a finite number"), ("rho", "a finite number > 0")):
        value = hold.get(name)
        if not (isinstance(value, float) and math.isfinite(value)) or (
            name == "rho" and not value > 0
        ):
            raise step.fail(f"attribute '{HOLD_PREFIX}{name}' must be {rule}, got {value!r}")
    return {"angle_deg": angle, "hold": hold}


def read_info(path: str | Path) -> ArchiveInfo:
    """Read an archive's summary (checking every attribute and channel, reading no samples).

    Raises
    ------
    ArchiveError
        If the file is missing, not a regular file, not HDF5, not a
        sysid_jms archive, too new, reaching outside itself, or holds an
        attribute or channel of the wrong type, shape or range.
    """
    busy = being_written(path)
    with _consistent(path) as (_, contents):
        info = contents.info
    return replace(info, being_written=True) if busy else info


def iter_steps(path: str | Path) -> Iterator[tuple[StepInfo, dict[str, np.ndarray]]]:
    """Yield every completed step's summary and channels (float64), opening the file once.

    Raises
    ------
    ArchiveError
        As :func:`read_info`, or if a step's data fail their checksums.
    """
    with _consistent(path) as (_, contents):
        for step in contents.info.steps:
            group = Typed(
                contents.groups[step.index],
                f"{_label(path)}: /steps/{step.index:04d}",
                ArchiveError,
            )
            yield step, {ch: group.read(ch, step.n_samples) for ch in CHANNELS}


def read_step(path: str | Path, index: int) -> dict[str, np.ndarray]:
    """Read the channels of one completed step.

    Returns
    -------
    dict
        Channel name (see :data:`~sysid_jms.acquisition.CHANNELS`) -> float64 array.

    Raises
    ------
    ArchiveError
        As :func:`read_info`, or if the archive holds no completed step ``index``.
    """
    with _consistent(path) as (_, contents):
        if index not in contents.groups:
            raise ArchiveError(f"{str(path)!r} holds no completed step {index}")
        step = next(s for s in contents.info.steps if s.index == index)
        group = Typed(contents.groups[index], f"{_label(path)}: /steps/{index:04d}", ArchiveError)
        return {ch: group.read(ch, step.n_samples) for ch in CHANNELS}


def read_protocol_text(path: str | Path) -> str:
    """Return the protocol's TOML text that an archive keeps ("" for an imported one).

    Raises
    ------
    ArchiveError
        As :func:`read_info`, or if ``/protocol`` is not a text dataset.
    """
    with _consistent(path) as (f, _):
        return Typed(f, _label(path), ArchiveError).text("protocol")
