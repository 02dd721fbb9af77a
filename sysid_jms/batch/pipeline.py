"""The main job: sweep each protocol, estimate, fit jointly, and report, into one folder."""

from __future__ import annotations

from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path

from ..acquisition import open_rig
from ..archive import record_sweep
from ..exceptions import InputFileError
from ..excitation import Step, load_protocol
from ..fit import FitResult, FitSettings
from ..frf import estimate_archive, write_frf
from ..report import write_report
from .jobs import fit_inputs

__all__ = ["RunOutputs", "identify"]


@dataclass(frozen=True)
class RunOutputs:
    """What ``identify`` wrote.

    Attributes
    ----------
    archives : tuple of Path
    frf : Path
    fit : Path
    report : Path
    result : FitResult
    """

    archives: tuple[Path, ...]
    frf: Path
    fit: Path
    report: Path
    result: FitResult


def identify(
    protocols: Sequence[str | Path],
    out_dir: str | Path,
    *,
    rig: str | None = None,
    seed: int = 0,
    settings: FitSettings | None = None,
    on_sweep: Callable[[str, int, int], None] | None = None,
    on_step: Callable[[Step, object], None] | None = None,
) -> RunOutputs:
    """Run a whole identification into ``out_dir`` (which must be new or empty).

    Parameters
    ----------
    protocols : sequence of path
        Sweep protocols, e.g. the dedicated and the decoupled elbow sweeps.
    out_dir : path
        Receives ``<protocol>.h5`` archives, ``frf.csv``, ``FIT.json`` and ``report.html``.
    rig : str, optional
        Override the protocols' rig (``sim``).
    seed : int, optional
        Seed of the simulated rig; protocol ``i`` uses ``seed + i``.
    settings : FitSettings, optional
    on_sweep, on_step : callable, optional
        Progress callbacks: (protocol name, first step, steps) and (step, recording).

    Returns
    -------
    RunOutputs

    Raises
    ------
    InputFileError
        If ``out_dir`` exists and is not empty.
    """
    out = Path(out_dir)
    if out.exists() and (not out.is_dir() or any(out.iterdir())):
        raise InputFileError(f"{str(out)!r} exists and is not empty; choose a new folder")
    loaded = [load_protocol(p) for p in protocols]  # every protocol checked before any sweep
    names = [p.name for p in loaded]
    if len(set(names)) != len(names):
        raise InputFileError(f"two protocols share a name ({', '.join(names)}); rename one")
    out.mkdir(parents=True, exist_ok=True)
    archives = []
    for i, protocol in enumerate(loaded):
        path = out / f"{protocol.name}.h5"
        with open_rig(protocol.rig, override=rig, seed=seed + i) as r:
            record_sweep(
                protocol,
                path,
                rig=r,
                seed=seed + i,
                on_step=on_step,
                on_start=(lambda first, n, name=protocol.name: on_sweep(name, first, n))
                if on_sweep
                else None,
            )
        archives.append(path)
    frfs = [frf for a in archives for frf in estimate_archive(a)]
    frf_path = write_frf(frfs, out / "frf.csv")
    result = fit_inputs(archives, settings or FitSettings(), frfs=frfs)
    fit_path = result.write_json(out / "FIT.json")
    report = write_report([fit_path], out / "report.html")
    return RunOutputs(tuple(archives), frf_path, fit_path, report, result)
