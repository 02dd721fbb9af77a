"""The HDF5 archive: schema, crash-safe writing, validated reading and resuming.

Layout (schema version 2, see docs/archive-format.md)::

    /                     attrs: format, schema_version, created_utc, software_version,
                          complete, abort_reason, imported, protocol_name, protocol_sha256,
                          alpha, sample_rate_hz, n_steps_planned, seed, rig_kind
    /protocol             the protocol's TOML text (string dataset)
    /nominal_parameters   attrs: one float per model parameter; attr units (JSON)
    /rig                  attr description (JSON text of the rig's describe())
    /steps/NNNN           one group per completed step: attrs (index, frequency_hz, ...,
                          flags, dwell_planned_s, dwell_s, dwell_stop, extended_periods,
                          complete) and the channel datasets (float64, units attr)
    /abort                present after a stop: the partial step and the ramp down;
                          attrs step, abort_index, reason, flags, kind ("limit" or "fault"),
                          refused (optional: the rig refused the step before playing it,
                          the channels are empty)

Schema 2 added each step's dwell (planned, achieved, why it stopped); a
schema 1 archive still reads (its steps were measured as planned), and one
resumed is continued in schema 1.
Schema 3 is written by a sweep across angles only: each step also records
its ``angle_deg`` and the rig's hold record as ``hold_<name>`` attributes
(a sweep at one operating point still writes schema 2).

Every completed step is written in one commit, forced to disk, before the
next begins (:mod:`sysid_jms._wal`: a kill or a power cut leaves the whole
step or none of it); a reader also ignores a step without its ``complete``
attribute (what a crash left in archives written before the redo log). The
file holds only datasets and attributes of numbers and strings: nothing
pickled, nothing executable.

Reading is in :mod:`sysid_jms.archive.reader` (its names are re-exported
here). Writing goes through :class:`sysid_jms._hdf5_write.HDF5Writer` (a
failed write is reported once and cannot crash the process); a new archive is
created in a private folder, flushed, then published without overwriting
anything, replacing at most a stub (see :mod:`sysid_jms.archive._stub`).
"""

from __future__ import annotations

import errno
import json
import os
import shutil
import stat
from datetime import datetime, timezone
from pathlib import Path
from typing import Any

import h5py
import numpy as np

from .._files import describe_os_error, staged_path
from .._hdf5 import open_hdf5_fd
from .._hdf5_write import HDF5Writer, lock_exclusive
from .._wal import Committed
from ..acquisition import CHANNEL_UNITS, CHANNELS, Recording
from ..exceptions import ArchiveError
from ..excitation import Protocol, Step
from ..model import PARAMETER_SPECS
from ._stub import exists_error, put_back, set_aside_stub
from .reader import (
    ABORT_KINDS,
    ANGLES_SCHEMA_VERSION,
    DWELL_STOPS,
    FORMAT_NAME,
    HOLD_PREFIX,
    MAX_ABS_SAMPLE,
    MAX_SAMPLES,
    MIN_COMMAND_MPS,
    SCHEMA_VERSION,
    ArchiveInfo,
    StepInfo,
    _check_format,
    _label,
    _read,
    being_written,
    iter_steps,
    read_info,
    read_protocol_text,
    read_step,
)

__all__ = [
    "ABORT_KINDS",
    "DWELL_STOPS",
    "FORMAT_NAME",
    "MAX_ABS_SAMPLE",
    "MAX_SAMPLES",
    "MIN_COMMAND_MPS",
    "SCHEMA_VERSION",
    "ArchiveInfo",
    "ArchiveWriter",
    "StepInfo",
    "being_written",
    "iter_steps",
    "read_info",
    "read_protocol_text",
    "read_step",
]

_DATASET_OPTIONS: dict[str, Any] = {
    "compression": "gzip",
    "compression_opts": 4,
    "shuffle": True,
    "fletcher32": True,
}
_OPEN_FLAGS = os.O_NOFOLLOW | getattr(os, "O_CLOEXEC", 0)


def _software_version() -> str:
    from .. import __version__

    return __version__


# -- writing -------------------------------------------------------------------------------


def _open_fd_for_resume(path: Path) -> int:
    """Open an existing archive for writing: a regular file, not a symlink, not locked."""
    label = _label(path)
    try:
        fd = os.open(path, os.O_RDWR | os.O_NONBLOCK | _OPEN_FLAGS)
    except FileNotFoundError:
        raise ArchiveError(f"no archive at {str(path)!r}") from None
    except OSError as exc:
        if exc.errno == errno.ELOOP:
            raise ArchiveError(f"{label} is a symbolic link; give the file itself") from None
        reason = describe_os_error(exc)
        raise ArchiveError(f"cannot open {label} to continue it: {reason}") from None
    try:
        if not stat.S_ISREG(os.fstat(fd).st_mode):
            raise ArchiveError(f"{label} is not a regular file")
        os.set_blocking(fd, True)
        try:
            lock_exclusive(fd)  # a file system without locks is not an error
        except BlockingIOError:
            raise ArchiveError(f"{label} is being written by another process") from None
    except BaseException:
        os.close(fd)
        raise
    return fd


def _seed_attr(seed: int | None) -> Any:
    if seed is None:
        return -1
    if isinstance(seed, bool) or not 0 <= int(seed) < 2**64:
        raise ArchiveError(f"an archive records seeds from 0 to 2**64 - 1, got {seed!r}")
    return np.uint64(seed) if seed >= 2**63 else int(seed)


class ArchiveWriter:
    """Writes a sweep into an archive, one flushed step at a time.

    Use :meth:`create` for a new archive (it refuses to touch an existing
    file, except a stub with no completed step) or :meth:`resume` to
    continue an incomplete one. After a failed write (a full or read-only
    disk) the writer is broken: every later write raises, and closing keeps
    the completed steps readable.
    """

    def __init__(
        self,
        handle: HDF5Writer,
        path: Path,
        done: int,
        *,
        name: Path | None = None,
        recorded: tuple[StepInfo, ...] = (),
    ) -> None:
        self._h = handle
        self._f = handle.file
        self.path = path
        self._name = path if name is None else name  # what messages call the archive
        self._done = done
        self._failure: str | None = None
        #: The steps completed before (a resumed archive's), as read.
        self.recorded = recorded
        self._schema = int(self._f.attrs.get("schema_version", SCHEMA_VERSION))

    @classmethod
    def _new(
        cls,
        path: str | Path,
        *,
        attrs: dict[str, Any],
        protocol_text: str,
        nominal: dict[str, float],
        rig_description: dict[str, Any],
        replace_stub: bool = False,
        publish_as: str | Path | None = None,
    ) -> ArchiveWriter:
        """Create the archive in a private folder, write and flush its header, publish it.

        The h5py handle stays open across the publication, so a kill at any
        moment leaves either nothing at ``path`` or an archive that opens.
        With ``publish_as``, ``path`` is a fresh private path that the caller
        publishes later: the archive is created there directly.
        """
        path = Path(path)
        if publish_as is not None:
            try:
                handle = HDF5Writer.create_new(path)
            except OSError as exc:
                label = _label(publish_as)
                raise ArchiveError(f"cannot write {label}: {describe_os_error(exc)}") from None
            writer = cls(handle, path, 0, name=Path(publish_as))
            try:
                _write_header(handle.file, attrs, protocol_text, nominal, rig_description)
                handle.flush()
            except OSError as exc:
                raise writer._broken(exc) from None
            except BaseException:
                handle.close()
                raise
            return writer
        aside = None
        if os.path.lexists(path):
            if not replace_stub:
                raise exists_error(path)
            aside = set_aside_stub(path)
        handle = None
        try:
            with staged_path(path, error=ArchiveError, what="archive") as tmp:
                handle = HDF5Writer.create_new(tmp)
                _write_header(handle.file, attrs, protocol_text, nominal, rig_description)
                handle.sync()
        except BaseException:
            if handle is not None:
                handle.close()
            if aside is not None:
                put_back(aside, path, keep=False)
            raise
        if aside is not None:
            shutil.rmtree(aside.parent, ignore_errors=True)
        return cls(handle, path, 0)

    @classmethod
    def create(
        cls,
        path: str | Path,
        *,
        protocol: Protocol,
        n_steps: int,
        rig_description: dict[str, Any],
        seed: int | None,
    ) -> ArchiveWriter:
        """Create a new archive for a sweep; refuse if anything but a stub exists at ``path``.

        A stub (an empty file, or an archive with no completed step, neither
        complete nor stopped, that no process is writing: what a sweep killed
        before its first step leaves) is replaced atomically: it is moved
        aside, checked again, the new archive is published, and the stub is
        deleted.

        Raises
        ------
        ArchiveError
            ``"archive '<path>' already exists; refusing to overwrite it"`` if
            anything else is at ``path``, or one line if it cannot be created.
        """
        attrs = {
            "protocol_name": protocol.name,
            "protocol_sha256": protocol.sha256,
            "alpha": protocol.alpha,
            "sample_rate_hz": protocol.sample_rate_hz,
            "pretension_n": protocol.pretension_n,
            "n_steps_planned": int(n_steps),
            "seed": _seed_attr(seed),
        }
        if protocol.angles_deg is not None:  # a sweep across angles: schema 3
            attrs["schema_version"] = ANGLES_SCHEMA_VERSION
        return cls._new(
            path,
            attrs=attrs,
            protocol_text=protocol.source_text,
            nominal=protocol.nominal.to_dict(),
            rig_description=rig_description,
            replace_stub=True,
        )

    @classmethod
    def create_imported(
        cls,
        path: str | Path,
        *,
        alpha: float,
        sample_rate_hz: float,
        n_steps: int,
        source_name: str,
        source_sha256: str,
        publish_as: str | Path | None = None,
    ) -> ArchiveWriter:
        """Create an archive for a recording imported from elsewhere (no protocol).

        Parameters
        ----------
        path : str or Path
            The archive to create.
        alpha, sample_rate_hz : float
        n_steps : int
        source_name, source_sha256 : str
            The recording's file name and SHA-256.
        publish_as : str or Path, optional
            When given, ``path`` is a fresh temporary path (from
            :func:`sysid_jms._files.staged_path`) that the caller publishes as
            ``publish_as`` once the archive is finished; it is created there
            directly, and messages name ``publish_as``.

        Raises
        ------
        ArchiveError
            If the path exists or cannot be created.
        """
        attrs = {
            "imported": True,
            "source_name": source_name,
            "source_sha256": source_sha256,
            "protocol_name": f"imported:{source_name}",
            "protocol_sha256": "",
            "alpha": float(alpha),
            "sample_rate_hz": float(sample_rate_hz),
            "pretension_n": float("nan"),
            "n_steps_planned": int(n_steps),
            "seed": -1,
        }
        rig = {"kind": "imported", "source_name": source_name, "source_sha256": source_sha256}
        return cls._new(
            path,
            attrs=attrs,
            protocol_text="",
            nominal={},
            rig_description=rig,
            publish_as=publish_as,
        )

    @classmethod
    def resume(cls, path: str | Path, *, protocol: Protocol) -> tuple[ArchiveWriter, int]:
        """Reopen an incomplete archive to continue it.

        Returns
        -------
        writer : ArchiveWriter
        next_step : int
            Index of the first step not yet completed.

        Raises
        ------
        ArchiveError
            If the archive is complete, was stopped, was recorded with a
            different protocol text, is being written by another process, or
            cannot be read (as :func:`read_info`).
        """
        path = Path(path)
        fd = _open_fd_for_resume(path)
        label = _label(path)
        try:
            with open_hdf5_fd(fd, label, error=ArchiveError) as f:  # checked before any write
                _check_format(f, path)
                contents = _read(f, path)
                _check_resumable(contents.info, path, protocol)
        except BaseException:
            os.close(fd)
            raise
        done = len(contents.info.steps)
        try:
            handle = HDF5Writer(fd, create=False)
        except OSError as exc:
            raise ArchiveError(f"cannot open {label} to continue it: {exc}") from None
        writer = cls(handle, path, done, recorded=contents.info.steps)
        try:
            for name in contents.partial:  # a step a crash cut short
                del handle.file["steps"][name]
            handle.flush()
        except OSError as exc:
            raise writer._broken(exc) from None
        except BaseException:
            writer.close()
            raise
        return writer, done

    def _usable(self) -> None:
        if self._failure is not None:
            raise ArchiveError(f"cannot write {_label(self._name)}: {self._failure}")

    def _broken(self, exc: OSError) -> ArchiveError:
        """Mark the writer broken after a failed write, close it, and return the one-line error."""
        reason = describe_os_error(exc)
        kept = f"{self._done} completed step{'s' if self._done != 1 else ''}"
        self._failure = f"{reason} (it keeps {kept})"
        self._h.close()
        return ArchiveError(f"cannot write {_label(self._name)}: {self._failure}")

    def _write_channels(self, group: h5py.Group, recording: Recording) -> None:
        for name, values in recording.channels().items():
            ds = group.create_dataset(
                name, data=np.asarray(values, dtype=np.float64), **_DATASET_OPTIONS
            )
            ds.attrs["units"] = CHANNEL_UNITS[name]

    def write_step(
        self,
        step: Step,
        recording: Recording,
        *,
        dwell_stop: str = "fixed",
        alpha: float | None = None,
    ) -> None:
        """Write one completed step and flush it to disk.

        Parameters
        ----------
        step : Step
            The step as it was played (an adaptive dwell's extension included).
        recording : Recording
        dwell_stop : {"target", "max_dwell", "fixed"}, optional
            Why its measurement ended (recorded from schema 2 on; an archive
            of schema 1 being resumed stays schema 1).
        alpha : float, optional
            The step's own decoupling gain, where it differs from step to step
            (a designed experiment); default the archive's ``alpha``.

        Raises
        ------
        ArchiveError
            If the file cannot be written (the steps completed before stay readable).
        """
        if dwell_stop not in DWELL_STOPS:
            raise ValueError(
                f"dwell_stop must be one of {', '.join(DWELL_STOPS)}, not {dwell_stop!r}"
            )
        self._usable()
        try:
            group = self._f["steps"].create_group(f"{step.index:04d}")
            self._write_channels(group, recording)
            a = group.attrs
            a["index"] = step.index
            a["frequency_hz"] = step.frequency_hz
            a["requested_hz"] = step.requested_hz
            a["amplitude_mps"] = step.amplitude_mps
            a["displacement_m"] = step.displacement_m
            a["predicted_tension_n"] = step.predicted_tension_n
            a["capped"] = step.capped
            a["n_samples"] = recording.n_samples
            a["n_ramp"] = step.n_ramp
            a["n_settle"] = step.n_settle
            a["measure_start"] = step.measure_start
            a["n_measure"] = step.n_measure
            a["flags"] = json.dumps(list(recording.flags))
            if self._schema >= 2:
                fs = float(self._f.attrs["sample_rate_hz"])
                a["dwell_planned_s"] = step.n_measure_planned / fs
                a["dwell_s"] = step.n_measure / fs
                a["dwell_stop"] = dwell_stop
                a["extended_periods"] = int(recording.extended_periods)
            if alpha is not None:
                a["alpha"] = float(alpha)
            for key, value in recording.extra.items():  # e.g. an LSL rig's timing statistics
                a[f"rig_{key}"] = value
            if step.angle_deg is not None:  # schema 3: the angle, and what the rig held there
                a["angle_deg"] = float(step.angle_deg)
                for key, value in (recording.hold or {}).items():
                    a[f"{HOLD_PREFIX}{key}"] = value
            a["complete"] = True  # a reader ignores a step without it (archives before the log)
            try:  # one commit, forced to disk: the whole step or none of it, even on a power cut
                self._h.sync()
            except Committed:  # the commit holds, though it was not applied in place
                self._done += 1
                raise
        except OSError as exc:
            raise self._broken(exc) from None
        self._done += 1

    def write_abort(self, step: Step, recording: Recording) -> None:
        """Record a stop: the partial step with its ramp down, the cause and its kind.

        Raises
        ------
        ArchiveError
            If the file cannot be written (the steps completed before stay readable).
        """
        self._abort(step, recording, refused=False)

    def write_refused(self, step: Step, reason: str, *, kind: str = "limit") -> None:
        """Record a step the rig refused before playing any of it: the cause, no samples.

        The rig refused to move to the step's angle, or to hold it, because a limit
        would break on the way. ``/abort`` gets empty channels, ``abort_index`` -1
        and ``refused`` true.

        Raises
        ------
        ArchiveError
            If the file cannot be written (the steps completed before stay readable).
        """
        if kind not in ABORT_KINDS:
            raise ValueError(f"kind must be one of {', '.join(ABORT_KINDS)}, not {kind!r}")
        empty = np.empty(0)
        recording = Recording(
            step.index,
            float(self._f.attrs["sample_rate_hz"]),
            **{name: empty for name in CHANNELS},
            abort_reason=reason,
            abort_kind=kind,  # type: ignore[arg-type]
        )
        self._abort(step, recording, refused=True)

    def _abort(self, step: Step, recording: Recording, *, refused: bool) -> None:
        self._usable()
        kind = recording.abort_kind or "limit"
        try:
            group = self._f.create_group("abort")
            self._write_channels(group, recording)
            group.attrs["step"] = step.index
            index = recording.abort_index
            group.attrs["abort_index"] = -1 if index is None else index
            group.attrs["reason"] = recording.abort_reason or ""
            group.attrs["flags"] = json.dumps(list(recording.flags))
            group.attrs["kind"] = kind
            if refused:  # absent otherwise: archives written before it read as played
                group.attrs["refused"] = True
            self._f.attrs["abort_reason"] = f"step {step.index}: {recording.abort_reason}"
            self._h.sync()
        except OSError as exc:
            raise self._broken(exc) from None

    def write_log(self, group: str, attrs: dict[str, Any]) -> None:
        """Write attributes of a log group (numbers, strings, booleans) and flush them.

        Parameters
        ----------
        group : str
            A path below ``/design`` (e.g. ``design`` or ``design/log/0003``),
            created if missing; a designed experiment's settings and log.
        attrs : dict
            Attribute name -> value; a value of None is not written.

        Raises
        ------
        ArchiveError
            If the file cannot be written (the steps completed before stay readable).
        """
        if group.split("/")[0] != "design":
            raise ValueError(f"a log group lies below /design, not {group!r}")
        self._usable()
        try:
            node = self._f.require_group(group)
            for key, value in attrs.items():
                if value is not None:
                    node.attrs[key] = value
            self._h.sync()
        except OSError as exc:
            raise self._broken(exc) from None

    def finish(self, *, n_steps: int | None = None) -> None:
        """Mark the archive complete (only after every planned step), flush it to disk, close it.

        Parameters
        ----------
        n_steps : int, optional
            The steps it holds, where the plan could not know them (a designed
            experiment, created with its bound on the steps): recorded as
            ``n_steps_planned``, at most the bound.

        Raises
        ------
        ArchiveError
            If steps are missing, or the file cannot be written.
        """
        self._usable()
        planned = int(self._f.attrs["n_steps_planned"])
        bound = planned
        if n_steps is not None and self._done == n_steps <= planned:
            planned = n_steps
        if self._done != planned:
            raise ArchiveError(f"cannot mark complete: {self._done} of {planned} steps recorded")
        try:
            if planned != bound:  # a designed experiment's, in the commit that marks it complete
                self._f.attrs["n_steps_planned"] = planned
            self._f.attrs["complete"] = True
            self._h.sync()
        except OSError as exc:
            raise self._broken(exc) from None
        failed = self._h.close()
        if failed is not None:
            raise self._broken(failed)

    def close(self) -> None:
        """Close the file (an incomplete archive stays resumable); never raises."""
        self._h.close()

    def __enter__(self) -> ArchiveWriter:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


def _check_resumable(info: ArchiveInfo, path: Path, protocol: Protocol) -> None:
    """Refuse to continue an archive that is complete, stopped, of another protocol, or gappy."""
    label = str(path)
    if info.complete:
        raise ArchiveError(f"{label!r} is already complete; nothing to resume")
    if info.abort_reason or info.abort_kind:
        cause = "a rig fault" if info.abort_kind == "fault" else "a safety abort"
        raise ArchiveError(
            f"{label!r} was stopped by {cause} ({info.abort_reason}); start a new archive"
        )
    if info.protocol_sha256 != protocol.sha256:
        raise ArchiveError(
            f"{label!r} was recorded with a different protocol "
            f"({info.protocol_name!r}); resume with the same file"
        )
    indices = [s.index for s in info.steps]
    if indices != list(range(len(indices))):
        raise ArchiveError(f"{label!r} has gaps in its steps: {indices}")
    if len(indices) > info.n_steps_planned:
        raise ArchiveError(f"{label!r} holds {len(indices)} steps but plans {info.n_steps_planned}")


def _write_header(
    f: h5py.File,
    attrs: dict[str, Any],
    protocol_text: str,
    nominal: dict[str, float],
    rig_description: dict[str, Any],
) -> None:
    """Write a new archive's root attributes, protocol, nominal parameters, rig and steps group."""
    header = {
        "format": FORMAT_NAME,
        "schema_version": SCHEMA_VERSION,
        "created_utc": datetime.now(timezone.utc).isoformat(timespec="seconds"),
        "software_version": _software_version(),
        "complete": False,
        "abort_reason": "",
        "imported": False,
        "rig_kind": str(rig_description.get("kind", "unknown")),
        **attrs,
    }
    for key, value in header.items():
        f.attrs[key] = value
    f.create_dataset("protocol", data=protocol_text, dtype=h5py.string_dtype())
    group = f.create_group("nominal_parameters")
    for name, value in nominal.items():
        group.attrs[name] = value
    if nominal:
        group.attrs["units"] = json.dumps({k: s.unit for k, s in PARAMETER_SPECS.items()})
    f.create_group("rig").attrs["description"] = json.dumps(rig_description, sort_keys=True)
    f.create_group("steps")
