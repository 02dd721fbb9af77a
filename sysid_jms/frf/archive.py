"""Estimating the FRFs of a whole archive: one FrequencyResponse per measured output."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from ..archive import iter_steps, read_info
from .estimator import EstimatorSettings, estimate_steps
from .response import FrequencyResponse

__all__ = ["MEASURED_OUTPUTS", "describe_input", "estimate_archive", "load_frfs"]

#: Archive channel of each measured output.
MEASURED_OUTPUTS: dict[str, str] = {"tension": "tension_n", "position": "position_m"}


def estimate_archive(
    path: str | Path,
    *,
    dataset: str | None = None,
    settings: EstimatorSettings | None = None,
) -> list[FrequencyResponse]:
    """Estimate the tension and position FRFs of every completed step of an archive.

    Parameters
    ----------
    path : str or Path
        A sysid_jms archive (complete or not; only completed steps are used).
    dataset : str, optional
        Name of the dataset; default the archive's file stem.
    settings : EstimatorSettings, optional

    Returns
    -------
    list of FrequencyResponse
        ``[tension, position]``.

    Raises
    ------
    ArchiveError
        If the archive cannot be read or holds no completed step.
    """
    from ..exceptions import ArchiveError

    info = read_info(path)
    if not info.steps:
        raise ArchiveError(f"{str(path)!r} holds no completed step to estimate")
    steps = list(iter_steps(path))
    estimates = estimate_steps(
        [data["time_s"] for _, data in steps],
        [data["command_mps"] for _, data in steps],
        [{name: data[ch] for name, ch in MEASURED_OUTPUTS.items()} for _, data in steps],
        [step.frequency_hz for step, _ in steps],
        planned=[step.planned_window if step.n_measure else None for step, _ in steps],
        rig_flags=[step.flags for step, _ in steps],
        settings=settings,
    )
    rows = [(step.index, est) for (step, _), est in zip(steps, estimates, strict=True)]
    name = dataset or Path(path).stem
    out = []
    for output in MEASURED_OUTPUTS:
        out.append(
            FrequencyResponse(
                dataset=name,
                alpha=info.alpha,
                output=output,
                frequency_hz=np.array([e.frequency_hz for _, e in rows]),
                value=np.array([e.values[output] for _, e in rows]),
                sigma=np.array([e.sigma[output] for _, e in rows]),
                snr_db=np.array([e.snr_db[output] for _, e in rows]),
                thd_pct=np.array([e.thd_pct[output] for _, e in rows]),
                n_used=np.array([e.n_used for _, e in rows]),
                flags=tuple(e.flags for _, e in rows),
                step=np.array([i for i, _ in rows]),
                window_start_s=np.array([e.window_start_s for _, e in rows]),
                window_stop_s=np.array([e.window_stop_s for _, e in rows]),
            )
        )
    return out


def load_frfs(
    path: str | Path, *, settings: EstimatorSettings | None = None
) -> list[FrequencyResponse]:
    """Load FRFs from an FRF file (CSV or HDF5), or estimate them from an archive.

    Raises
    ------
    InputFileError
        If the file is neither an FRF file nor a readable archive.
    """
    import h5py

    from ..archive import FORMAT_NAME
    from ..exceptions import InputFileError
    from .io import read_frf

    path = Path(path)
    if not path.exists():
        raise InputFileError(f"no such file {str(path)!r}")
    if path.suffix.lower() in (".h5", ".hdf5"):
        try:
            with h5py.File(path, "r") as f:
                kind = f.attrs.get("format")
        except OSError:
            raise InputFileError(f"{str(path)!r} is not a readable HDF5 file") from None
        if kind == FORMAT_NAME:
            return estimate_archive(path, settings=settings)
    return read_frf(path)


def describe_input(path: str | Path) -> dict[str, object]:
    """Provenance of an input file: its SHA-256 and, for an archive, what it holds."""
    import hashlib

    import h5py

    from ..archive import FORMAT_NAME

    path = Path(path)
    digest = hashlib.sha256()
    with path.open("rb") as fh:
        for block in iter(lambda: fh.read(1 << 20), b""):
            digest.update(block)
    out: dict[str, object] = {"path": str(path), "sha256": digest.hexdigest(), "kind": "frf"}
    if path.suffix.lower() in (".h5", ".hdf5"):
        with h5py.File(path, "r") as f:
            if f.attrs.get("format") == FORMAT_NAME:
                info = read_info(path)
                protocol = f["protocol"][()]
                out.update(
                    kind="archive",
                    protocol_name=info.protocol_name,
                    protocol_sha256=info.protocol_sha256,
                    protocol_text=protocol.decode() if isinstance(protocol, bytes) else protocol,
                    alpha=info.alpha,
                    seed=info.seed,
                    rig_kind=info.rig_kind,
                    imported=info.imported,
                    created_utc=info.created_utc,
                    software_version=info.software_version,
                )
    return out
