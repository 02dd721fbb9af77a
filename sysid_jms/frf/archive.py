"""Estimating the FRFs of a whole archive: one FrequencyResponse per measured output.

Before estimating, each step is checked for what the estimator needs (the
archive reader has already checked types and shapes): its frequency's
harmonics up to the highest fitted (5th) below Nyquist (an aliased harmonic
makes the regression singular); time
stamps finite, increasing, at the archive's sample rate (median interval
within 1 %); no infinite sample, none beyond :data:`MAX_ABS_SAMPLE`; a command
that moves (peak at least :data:`MIN_COMMAND_MPS`) in the planned window.
Missing samples (NaN) of the outputs and the command are allowed: the
estimator leaves them out. Anything else is one ArchiveError line.

A sweep across angles (archive schema 3) gives one FRF pair per angle, in the
order the angles were played, each carrying its operating point: the angle,
the moment-arm ratio rho the rig measured there, and the paper's gain
``alpha = alpha_physical / rho`` (the actuators' gain over the ratio; see
docs/frf.md, *Several angles*).
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import replace
from pathlib import Path

import numpy as np

from ..archive import MAX_ABS_SAMPLE, MIN_COMMAND_MPS, StepInfo, iter_steps, read_info
from .estimator import EstimatorSettings, StepEstimate, estimate_steps
from .response import FrequencyResponse

__all__ = [
    "MAX_ABS_SAMPLE",
    "MEASURED_OUTPUTS",
    "MIN_COMMAND_MPS",
    "by_angle",
    "combine_ratios",
    "describe_input",
    "estimate_archive",
    "frfs_from_estimates",
    "load_frfs",
]

#: Archive channel of each measured output.
MEASURED_OUTPUTS: dict[str, str] = {"tension": "tension_n", "position": "position_m"}


def _check_samples(
    path: str | Path, step: StepInfo, data: dict[str, np.ndarray], fs: float
) -> None:
    """Refuse a step whose samples the estimator cannot use (one ArchiveError line)."""
    from ..exceptions import ArchiveError

    where = f"archive {str(path)!r}: step {step.index}"
    for name, values in data.items():
        if np.isinf(values).any():
            raise ArchiveError(f"{where}: {name} holds infinite values")
        finite = values[np.isfinite(values)]
        if finite.size and float(np.abs(finite).max()) > MAX_ABS_SAMPLE:
            raise ArchiveError(f"{where}: {name} holds values beyond {MAX_ABS_SAMPLE:g}")
    t = data["time_s"]
    if not np.isfinite(t).all():
        raise ArchiveError(f"{where}: time_s has missing (NaN) time stamps")
    dt = np.diff(t)
    if dt.size and not (dt > 0).all():
        raise ArchiveError(f"{where}: time_s is not increasing")
    if dt.size and abs(float(np.median(dt)) * fs - 1.0) > 0.01:
        raise ArchiveError(f"{where}: time_s steps by {float(np.median(dt)):g} s, not 1/{fs:g} Hz")
    a, b = step.planned_window if step.n_measure else (0, step.n_samples)
    command = data["command_mps"][a:b]
    peak = float(np.nanmax(np.abs(command))) if np.isfinite(command).any() else 0.0
    if not peak >= MIN_COMMAND_MPS:
        raise ArchiveError(
            f"{where}: the command's peak in the planned window is {peak:g} m/s, too small "
            "to estimate from"
        )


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
        ``[tension, position]``; one such pair per angle for a sweep across
        angles, and per alpha for a designed run's archive (its steps carry
        their own alpha).

    Raises
    ------
    ArchiveError
        If the archive cannot be read or holds no completed step.
    """
    from ..exceptions import ArchiveError

    info = read_info(path)
    if not info.steps:
        raise ArchiveError(f"{str(path)!r} holds no completed step to estimate")
    harmonics = (settings or EstimatorSettings()).harmonics
    for step in info.steps:  # an aliased harmonic makes the regression singular
        if step.frequency_hz * harmonics >= info.sample_rate_hz / 2:
            raise ArchiveError(
                f"archive {str(path)!r}: step {step.index} at {step.frequency_hz:g} Hz: an "
                f"estimate fits harmonics up to the {harmonics}th, which must stay below "
                f"Nyquist ({info.sample_rate_hz / 2:g} Hz)"
            )
    steps = list(iter_steps(path))
    for step, data in steps:
        _check_samples(path, step, data, info.sample_rate_hz)
    columns = (
        [data["time_s"] for _, data in steps],
        [data["command_mps"] for _, data in steps],
        [{name: data[ch] for name, ch in MEASURED_OUTPUTS.items()} for _, data in steps],
        [step.frequency_hz for step, _ in steps],
    )
    planned = [step.planned_window if step.n_measure else None for step, _ in steps]
    flags = [step.flags for step, _ in steps]
    try:
        estimates = estimate_steps(*columns, planned=planned, rig_flags=flags, settings=settings)
    except np.linalg.LinAlgError:  # a window too short for the drift and harmonics fitted
        singular = []
        for i, (step, _) in enumerate(steps):
            one = [[c[i]] for c in columns]
            try:
                estimate_steps(*one, planned=[planned[i]], rig_flags=[flags[i]], settings=settings)
            except np.linalg.LinAlgError:
                singular.append(step.index)
        raise ArchiveError(
            f"archive {str(path)!r}: the estimate's regression is singular in step(s) "
            f"{', '.join(map(str, singular)) or '?'} (too few samples for the drift and "
            "harmonics it fits)"
        ) from None
    name = dataset or Path(path).stem
    indices = [step.index for step, _ in steps]
    if any(step.alpha is not None for step, _ in steps):  # a designed run: alpha per step
        return _by_step_alpha(path, name, info.alpha, steps, indices, estimates)
    if all(step.angle_deg is None for step, _ in steps):
        return frfs_from_estimates(name, info.alpha, indices, estimates)
    out: list[FrequencyResponse] = []
    for angle, members in _angle_groups([step for step, _ in steps]).items():
        point = _operating_point(path, angle, [steps[i][0] for i in members], info.alpha)
        rho = point["rho"]
        alpha = info.alpha if rho is None else info.alpha / rho
        frfs = frfs_from_estimates(
            f"{name}@{angle:g}deg",
            alpha,
            [indices[i] for i in members],
            [estimates[i] for i in members],
        )
        out.extend(replace(frf, **point) for frf in frfs)
    return out


def _by_step_alpha(path, name, alpha, steps, indices, estimates) -> list[FrequencyResponse]:
    """One tension/position pair per alpha, for an archive whose steps carry their own."""
    from ..exceptions import ArchiveError

    if any(step.angle_deg is not None for step, _ in steps):
        raise ArchiveError(f"{str(path)!r}: steps with their own alpha and angles together")
    groups: dict[float, list[int]] = {}
    for i, (step, _) in enumerate(steps):
        groups.setdefault(alpha if step.alpha is None else step.alpha, []).append(i)
    out: list[FrequencyResponse] = []
    for a, members in sorted(groups.items()):
        out += frfs_from_estimates(
            f"{name} alpha={a:g}", a, [indices[i] for i in members], [estimates[i] for i in members]
        )
    return out


def _angle_groups(steps: Sequence[StepInfo]) -> dict[float, list[int]]:
    """Positions of the steps at each angle, the angles in the order they were played."""
    from ..exceptions import ArchiveError

    groups: dict[float, list[int]] = {}
    for i, step in enumerate(steps):
        if step.angle_deg is None:
            raise ArchiveError(f"step {step.index} records no angle, but others do")
        groups.setdefault(step.angle_deg, []).append(i)
    return groups


def _operating_point(
    path: str | Path, angle: float, steps: Sequence[StepInfo], alpha_physical: float
) -> dict[str, float | None]:
    """Return the operating point of the steps at one angle, from the rig's hold records.

    The rig measures the moment arms each time it moves to an angle, so the
    steps of one angle hold one record, or several after a resumed sweep
    (the rig moved there again): their ratios are then averaged, weighted by
    their inverse variances (plainly when a record gives no ``rho_sigma``),
    and the moment arms plainly.
    """
    from ..exceptions import ArchiveError

    holds = []
    for step in steps:
        if step.hold is None:
            continue
        record = {k: v for k, v in step.hold.items() if isinstance(v, float)}
        if record not in holds:
            holds.append(record)
    point: dict[str, float | None] = {
        "angle_deg": angle,
        "rho": None,
        "rho_sigma": None,
        "r_ant_m": None,
        "alpha_physical": alpha_physical,
    }
    if not holds:
        if alpha_physical != 0.0:
            raise ArchiveError(
                f"archive {str(path)!r}: the steps at {angle:g} deg record no moment-arm ratio "
                f"(rho), so the paper's gain of alpha {alpha_physical:g} there is not known"
            )
        return point
    point["rho"], point["rho_sigma"] = combine_ratios(
        [h["rho"] for h in holds], [h.get("rho_sigma") for h in holds]
    )
    arms = np.array([h.get("r_ant_m", np.nan) for h in holds])
    if np.all(np.isfinite(arms)):
        point["r_ant_m"] = float(np.mean(arms))
    return point


def combine_ratios(
    rho: Sequence[float], sigma: Sequence[float | None]
) -> tuple[float, float | None]:
    """Combine several measurements of one moment-arm ratio.

    Parameters
    ----------
    rho : sequence of float
        The measured ratios r_ag / r_ant (one angle).
    sigma : sequence of float or None
        Their standard uncertainties (None or NaN: not given).

    Returns
    -------
    rho : float
        The inverse-variance weighted mean when every sigma is > 0, else the plain mean.
    sigma : float or None
        Its standard uncertainty: ``1 / sqrt(sum 1 / sigma_i**2)``, or, for a
        plain mean, ``sqrt(sum sigma_i**2) / n``; None when a sigma is not given.
    """
    r = np.asarray(rho, dtype=float)
    s = np.array([np.nan if x is None else x for x in sigma], dtype=float)
    if np.all(np.isfinite(s) & (s > 0)):
        weights = 1.0 / s**2
        return float(np.sum(weights * r) / np.sum(weights)), float(1.0 / np.sqrt(np.sum(weights)))
    if np.all(np.isfinite(s)):
        return float(np.mean(r)), float(np.sqrt(np.sum(s**2)) / s.size)
    return float(np.mean(r)), None


def by_angle(frfs: Sequence[FrequencyResponse]) -> dict[float | None, list[FrequencyResponse]]:
    """Group FRFs by the angle they were measured at, the angles in order of appearance.

    Parameters
    ----------
    frfs : sequence of FrequencyResponse
        Of one or several inputs (archives or FRF files).

    Returns
    -------
    dict
        Angle [deg] -> its FRFs (every output, every input); the key is None
        for FRFs measured at one operating point (no angle), and then the only one.

    Raises
    ------
    FitError
        If FRFs with an angle and FRFs without one are mixed.
    """
    from ..exceptions import FitError

    groups: dict[float | None, list[FrequencyResponse]] = {}
    for frf in frfs:
        groups.setdefault(frf.angle_deg, []).append(frf)
    if None in groups and len(groups) > 1:
        raise FitError(
            "some inputs were measured at angles and others at one operating point; "
            "fit them separately"
        )
    return groups


def frfs_from_estimates(
    dataset: str,
    alpha: float,
    steps: Sequence[int],
    estimates: Sequence[StepEstimate],
    outputs: Sequence[str] = tuple(MEASURED_OUTPUTS),
) -> list[FrequencyResponse]:
    """Gather a sweep's step estimates into one FrequencyResponse per output.

    Each record carries its points' covariance and their cross covariance
    with the other outputs of the same step (from the estimates' joint
    covariance).

    Parameters
    ----------
    dataset : str
    alpha : float
    steps : sequence of int
        The step index of each estimate.
    estimates : sequence of StepEstimate
        One per step, each with every one of ``outputs``, in that order.
    outputs : sequence of str, optional

    Returns
    -------
    list of FrequencyResponse
        One per output, in the order of ``outputs``.
    """
    names = list(outputs)
    joint = np.stack([e.covariance for e in estimates])  # (steps, 2 m, 2 m), outputs in order
    out = []
    for i, output in enumerate(names):
        own = slice(2 * i, 2 * i + 2)
        out.append(
            FrequencyResponse(
                dataset=dataset,
                alpha=alpha,
                output=output,
                frequency_hz=np.array([e.frequency_hz for e in estimates]),
                value=np.array([e.values[output] for e in estimates]),
                sigma=np.array([e.sigma[output] for e in estimates]),
                snr_db=np.array([e.snr_db[output] for e in estimates]),
                thd_pct=np.array([e.thd_pct[output] for e in estimates]),
                n_used=np.array([e.n_used for e in estimates]),
                flags=tuple(e.flags[output] for e in estimates),
                step=np.asarray(steps, dtype=np.int64),
                window_start_s=np.array([e.window_start_s for e in estimates]),
                window_stop_s=np.array([e.window_stop_s for e in estimates]),
                covariance=joint[:, own, own],
                cross_covariance={
                    other: joint[:, own, 2 * j : 2 * j + 2]
                    for j, other in enumerate(names)
                    if j != i
                },
            )
        )
    return out


def _hdf5_format(path: Path) -> str | None:
    """Return the ``format`` attribute of an HDF5 input (opened safely), or None."""
    from .._hdf5 import open_hdf5
    from .._hdf5_typed import Typed
    from ..exceptions import InputFileError

    with open_hdf5(path, what="file") as f:
        try:
            return Typed(f, f"file {str(path)!r}", InputFileError).str("format", None)
        except InputFileError:
            return None


def load_frfs(
    path: str | Path, *, settings: EstimatorSettings | None = None
) -> list[FrequencyResponse]:
    """Load FRFs from an FRF file (CSV or HDF5), or estimate them from an archive.

    Raises
    ------
    InputFileError
        If the file is neither an FRF file nor a readable archive (ArchiveError
        for an archive that cannot be read).
    """
    from ..archive import FORMAT_NAME
    from .io import read_frf

    path = Path(path)
    if path.suffix.lower() in (".h5", ".hdf5") and _hdf5_format(path) == FORMAT_NAME:
        return estimate_archive(path, settings=settings)
    return read_frf(path)


def describe_input(path: str | Path) -> dict[str, object]:
    """Provenance of an input file: its SHA-256 and, for an archive, what it holds.

    Raises
    ------
    InputFileError
        If the file is not a readable regular file (ArchiveError for an
        archive that cannot be read).
    """
    from .._files import sha256_file
    from ..archive import FORMAT_NAME, read_protocol_text

    path = Path(path)
    out: dict[str, object] = {"path": str(path), "sha256": sha256_file(path), "kind": "frf"}
    if path.suffix.lower() in (".h5", ".hdf5") and _hdf5_format(path) == FORMAT_NAME:
        info = read_info(path)
        out.update(
            kind="archive",
            protocol_name=info.protocol_name,
            protocol_sha256=info.protocol_sha256,
            protocol_text=read_protocol_text(path),
            alpha=info.alpha,
            seed=info.seed,
            specimen_name=info.specimen_name,
            rig_kind=info.rig_kind,
            imported=info.imported,
            created_utc=info.created_utc,
            software_version=info.software_version,
        )
    return out
