"""The HDF5 archive: schema, crash-safe writing, reading and resuming.

Layout (schema version 1, see docs/archive-format.md)::

    /                     attrs: format, schema_version, created_utc, software_version,
                          complete, abort_reason, imported, protocol_name, protocol_sha256,
                          alpha, sample_rate_hz, n_steps_planned, seed, rig_kind
    /protocol             the protocol's TOML text (string dataset)
    /nominal_parameters   attrs: one float per model parameter; attr units (JSON)
    /rig                  attr description (JSON text of the rig's describe())
    /steps/NNNN           one group per completed step: attrs (index, frequency_hz, ...,
                          flags, complete) and the channel datasets (float64, units attr)
    /abort                present after a safety abort: the partial step and the ramp down

Every completed step is written and then flushed before the next begins; a
step's ``complete`` attribute is written last, so a reader ignores a step that
a crash cut short. The file holds only datasets and attributes of numbers and
strings: nothing pickled, nothing executable.
"""

from __future__ import annotations

import json
from collections.abc import Iterator
from dataclasses import dataclass
from datetime import datetime, timezone
from pathlib import Path
from typing import Any

import h5py
import numpy as np

from ..acquisition import CHANNEL_UNITS, CHANNELS, Recording
from ..exceptions import ArchiveError
from ..excitation import Protocol, Step
from ..model import PARAMETER_SPECS

__all__ = [
    "FORMAT_NAME",
    "SCHEMA_VERSION",
    "ArchiveInfo",
    "ArchiveWriter",
    "StepInfo",
    "iter_steps",
    "read_info",
    "read_step",
]

FORMAT_NAME = "sysid_jms.archive"
SCHEMA_VERSION = 1
_DATASET_OPTIONS: dict[str, Any] = {
    "compression": "gzip",
    "compression_opts": 4,
    "shuffle": True,
    "fletcher32": True,
}


def _software_version() -> str:
    from .. import __version__

    return __version__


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
    """

    index: int
    frequency_hz: float
    amplitude_mps: float
    n_samples: int
    n_ramp: int
    measure_start: int
    n_measure: int
    flags: tuple[str, ...]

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

    def to_dict(self) -> dict[str, Any]:
        """Return a plain-JSON dict."""
        return {
            "path": self.path,
            "schema_version": self.schema_version,
            "complete": self.complete,
            "abort_reason": self.abort_reason,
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
        }


def _open(path: str | Path, mode: str) -> h5py.File:
    path = Path(path)
    if not path.exists():
        raise ArchiveError(f"no archive at {str(path)!r}")
    try:
        f = h5py.File(path, mode)
    except OSError as exc:
        raise ArchiveError(f"{str(path)!r} is not a readable HDF5 archive ({exc})") from None
    if f.attrs.get("format") != FORMAT_NAME:
        f.close()
        raise ArchiveError(f"{str(path)!r} is HDF5 but not a sysid_jms archive")
    version = int(f.attrs.get("schema_version", -1))
    if version > SCHEMA_VERSION:
        f.close()
        raise ArchiveError(
            f"{str(path)!r} has schema version {version}; this sysid_jms reads up to "
            f"{SCHEMA_VERSION}: upgrade sysid_jms"
        )
    return f


def _step_names(f: h5py.File) -> list[str]:
    """Names of the completed step groups, in order."""
    steps = f.get("steps")
    if steps is None:
        return []
    return sorted(name for name in steps if bool(steps[name].attrs.get("complete", False)))


def _text(value: Any) -> str:
    return value.decode("utf-8") if isinstance(value, bytes) else str(value)


def read_info(path: str | Path) -> ArchiveInfo:
    """Read an archive's summary.

    Raises
    ------
    ArchiveError
        If the file is missing, not HDF5, not a sysid_jms archive, or too new.
    """
    with _open(path, "r") as f:
        a = f.attrs
        steps = []
        for name in _step_names(f):
            s = f["steps"][name].attrs
            steps.append(
                StepInfo(
                    index=int(s["index"]),
                    frequency_hz=float(s["frequency_hz"]),
                    amplitude_mps=float(s["amplitude_mps"]),
                    n_samples=int(s["n_samples"]),
                    n_ramp=int(s.get("n_ramp", 0)),
                    measure_start=int(s["measure_start"]),
                    n_measure=int(s["n_measure"]),
                    flags=tuple(json.loads(_text(s["flags"]))),
                )
            )
        reason = _text(a.get("abort_reason", ""))
        seed = int(a["seed"]) if int(a.get("seed", -1)) >= 0 else None
        return ArchiveInfo(
            path=str(path),
            schema_version=int(a["schema_version"]),
            complete=bool(a["complete"]),
            abort_reason=reason or None,
            alpha=float(a["alpha"]),
            sample_rate_hz=float(a["sample_rate_hz"]),
            protocol_name=_text(a["protocol_name"]),
            protocol_sha256=_text(a["protocol_sha256"]),
            n_steps_planned=int(a["n_steps_planned"]),
            steps=tuple(steps),
            created_utc=_text(a["created_utc"]),
            software_version=_text(a["software_version"]),
            rig_kind=_text(a["rig_kind"]),
            imported=bool(a.get("imported", False)),
            seed=seed,
        )


def iter_steps(path: str | Path) -> Iterator[tuple[StepInfo, dict[str, np.ndarray]]]:
    """Yield every completed step's summary and channels, opening the file once.

    Raises
    ------
    ArchiveError
        If the archive cannot be read, or a step's data fail their checksums.
    """
    info = read_info(path)
    with _open(path, "r") as f:
        for step in info.steps:
            group = f["steps"][f"{step.index:04d}"]
            try:
                yield step, {ch: group[ch][()] for ch in CHANNELS}
            except (OSError, KeyError) as exc:
                raise ArchiveError(f"{str(path)!r}: step {step.index} is damaged ({exc})") from None


def read_step(path: str | Path, index: int) -> dict[str, np.ndarray]:
    """Read the channels of one completed step.

    Returns
    -------
    dict
        Channel name (see :data:`~sysid_jms.acquisition.CHANNELS`) -> float64 array.

    Raises
    ------
    ArchiveError
        If the archive cannot be read or holds no completed step ``index``.
    """
    with _open(path, "r") as f:
        name = f"{index:04d}"
        if name not in _step_names(f):
            raise ArchiveError(f"{str(path)!r} holds no completed step {index}")
        group = f["steps"][name]
        return {ch: group[ch][()] for ch in CHANNELS}


class ArchiveWriter:
    """Writes a sweep into an archive, one flushed step at a time.

    Use :meth:`create` for a new archive (it refuses to touch an existing
    file) or :meth:`resume` to continue an incomplete one.
    """

    def __init__(self, f: h5py.File, path: Path) -> None:
        self._f = f
        self.path = path

    @classmethod
    def _new(
        cls,
        path: str | Path,
        *,
        attrs: dict[str, Any],
        protocol_text: str,
        nominal: dict[str, float],
        rig_description: dict[str, Any],
        hint: str = "",
    ) -> ArchiveWriter:
        """Create the file exclusively (never truncating) and write its header."""
        path = Path(path)
        if path.exists():
            raise ArchiveError(f"{str(path)!r} already exists; refusing to overwrite it{hint}")
        try:
            f = h5py.File(path, "x")  # exclusive create: never truncates
        except (OSError, FileExistsError) as exc:
            raise ArchiveError(f"cannot create archive {str(path)!r}: {exc}") from None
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
        f.flush()
        return cls(f, path)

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
        """Create a new archive for a sweep; refuse if anything exists at ``path``.

        Raises
        ------
        ArchiveError
            If the path exists or cannot be created.
        """
        attrs = {
            "protocol_name": protocol.name,
            "protocol_sha256": protocol.sha256,
            "alpha": protocol.alpha,
            "sample_rate_hz": protocol.sample_rate_hz,
            "pretension_n": protocol.pretension_n,
            "n_steps_planned": n_steps,
            "seed": -1 if seed is None else int(seed),
        }
        return cls._new(
            path,
            attrs=attrs,
            protocol_text=protocol.source_text,
            nominal=protocol.nominal.to_dict(),
            rig_description=rig_description,
            hint=" (use --resume to continue an incomplete archive)",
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
    ) -> ArchiveWriter:
        """Create an archive for a recording imported from elsewhere (no protocol).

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
            "n_steps_planned": n_steps,
            "seed": -1,
        }
        rig = {"kind": "imported", "source_name": source_name, "source_sha256": source_sha256}
        return cls._new(path, attrs=attrs, protocol_text="", nominal={}, rig_description=rig)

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
            If the archive is complete, was aborted, or was recorded with a
            different protocol text.
        """
        path = Path(path)
        f = _open(path, "r+")
        try:
            if bool(f.attrs["complete"]):
                raise ArchiveError(f"{str(path)!r} is already complete; nothing to resume")
            if _text(f.attrs.get("abort_reason", "")):
                raise ArchiveError(
                    f"{str(path)!r} was stopped by a safety abort "
                    f"({_text(f.attrs['abort_reason'])}); start a new archive"
                )
            if _text(f.attrs["protocol_sha256"]) != protocol.sha256:
                raise ArchiveError(
                    f"{str(path)!r} was recorded with a different protocol "
                    f"({_text(f.attrs['protocol_name'])!r}); resume with the same file"
                )
            done = _step_names(f)
            expected = [f"{i:04d}" for i in range(len(done))]
            if done != expected:
                raise ArchiveError(f"{str(path)!r} has gaps in its steps: {done}")
            for name in list(f["steps"]):  # a step a crash cut short
                if name not in done:
                    del f["steps"][name]
            f.flush()
        except BaseException:
            f.close()
            raise
        return cls(f, path), len(done)

    @property
    def seed(self) -> int | None:
        """Seed recorded at creation, or None."""
        seed = int(self._f.attrs["seed"])
        return None if seed < 0 else seed

    @property
    def rig_description(self) -> dict[str, Any]:
        """The rig description recorded at creation."""
        return json.loads(_text(self._f["rig"].attrs["description"]))

    def _write_channels(self, group: h5py.Group, recording: Recording) -> None:
        for name, values in recording.channels().items():
            ds = group.create_dataset(
                name, data=np.asarray(values, dtype=np.float64), **_DATASET_OPTIONS
            )
            ds.attrs["units"] = CHANNEL_UNITS[name]

    def write_step(self, step: Step, recording: Recording) -> None:
        """Write one completed step and flush it to disk."""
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
        for key, value in recording.extra.items():  # e.g. an LSL rig's timing statistics
            a[f"rig_{key}"] = value
        self._f.flush()
        a["complete"] = True  # last: a reader ignores a step without it
        self._f.flush()

    def write_abort(self, step: Step, recording: Recording) -> None:
        """Record a safety abort: the partial step with its ramp down, and the cause."""
        group = self._f.create_group("abort")
        self._write_channels(group, recording)
        group.attrs["step"] = step.index
        group.attrs["abort_index"] = -1 if recording.abort_index is None else recording.abort_index
        group.attrs["reason"] = recording.abort_reason or ""
        group.attrs["flags"] = json.dumps(list(recording.flags))
        self._f.attrs["abort_reason"] = f"step {step.index}: {recording.abort_reason}"
        self._f.flush()

    def finish(self) -> None:
        """Mark the archive complete (only after every planned step) and close it."""
        done = len(_step_names(self._f))
        planned = int(self._f.attrs["n_steps_planned"])
        if done != planned:
            raise ArchiveError(f"cannot mark complete: {done} of {planned} steps recorded")
        self._f.attrs["complete"] = True
        self._f.flush()
        self.close()

    def close(self) -> None:
        """Close the file (an incomplete archive stays resumable)."""
        if self._f.id.valid:
            self._f.close()

    def __enter__(self) -> ArchiveWriter:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()
