"""The main job: sweep each protocol, estimate, fit jointly, and report, into one folder.

A killed run can be continued in its folder (``resume=True``): complete
archives are kept, incomplete ones are resumed from their first missing step,
missing ones are recorded, and then ``frf.csv``, ``FIT.json`` and
``report.html`` are written if they are missing. The simulated rig draws each
step from its own stream (seed, step), so a resumed run records the same
samples as an uninterrupted one with the same seed.

Data measured across angles (a protocol's ``angles_deg``) are fitted one
angle at a time (:func:`fit_by_angle`): the run folder then holds one
``FIT_<angle>deg.json`` per angle (:func:`fit_file_name`) instead of
``FIT.json``, an ``frf.csv`` with the angle columns, and a report of the
first angle.
"""

from __future__ import annotations

import dataclasses
import os
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path

from .._files import describe_os_error
from ..acquisition import open_rig
from ..archive import read_info, record_sweep
from ..exceptions import ArchiveError, FitError, InputFileError, ParameterError, ProtocolError
from ..excitation import Protocol, Step, load_protocol
from ..fit import FitResult, FitSettings
from ..fit.records import HeldAngle
from ..fit.schedule import physical_gain_line
from ..frf import FrequencyResponse, estimate_archive, load_frfs, write_frf
from ..frf.archive import by_angle
from ..frf.dwell import dwell_rule_for
from ..report import write_report
from .jobs import fit_inputs

__all__ = [
    "MAX_SEED",
    "RunOutputs",
    "check_fit_file_names",
    "fit_by_angle",
    "fit_file_name",
    "identify",
]

#: The largest seed: seeds are stored as int64 archive attributes.
MAX_SEED = 2**63 - 1


@dataclass(frozen=True)
class RunOutputs:
    """What ``identify`` wrote.

    Attributes
    ----------
    archives : tuple of Path
    frf : Path
    fit : Path
        ``FIT.json``; across angles, the first angle's ``FIT_<angle>deg.json``.
    report : Path
    result : FitResult
        The fit of ``fit``.
    fits : tuple of Path
        Every FIT file written: ``(fit,)``, or one per angle in the order measured.
    schedule : tuple of Path
        Across angles, ``schedule.csv`` and ``schedule.json`` (docs/schedule.md);
        empty otherwise, or when no angle's fit gives a point.
    """

    archives: tuple[Path, ...]
    frf: Path
    fit: Path
    report: Path
    result: FitResult
    fits: tuple[Path, ...] = ()
    schedule: tuple[Path, ...] = ()


def fit_file_name(angle_deg: float) -> str:
    """Return the FIT file name of one angle, e.g. ``FIT_30deg.json``, ``FIT_42.5deg.json``."""
    return f"FIT_{angle_deg:g}deg.json"


def check_fit_file_names(angles: Sequence[float]) -> None:
    """Refuse angles whose FIT files would share a name (:func:`fit_file_name`).

    Raises
    ------
    InputFileError
        Naming the two angles and the file; checked before anything is
        written, so that neither overwrites nor stands in for the other.
    """
    named: dict[str, float] = {}
    for a in angles:
        other = named.setdefault(fit_file_name(a), a)
        if other != a:
            raise InputFileError(
                f"the angles {other!r} and {a!r} deg would both be written as "
                f"{fit_file_name(a)}; measure or fit them separately"
            )


#: Outputs a fit at an angle leaves out: the position channel there is the joint angle
#: scaled by a measured moment arm, and that scale's error (1e-4 to 5e-4 on the simulated
#: elbow, percent on a real one) is larger than the position points' own sigma; fitted, it
#: biased the ideal gain by 2-4 standard errors. The tension data determine every parameter
#: of the two gains' fit without it (docs/fit.md).
UNCALIBRATED = ("position",)


def fit_by_angle(
    paths: Sequence[str | Path],
    settings: FitSettings,
    *,
    frfs: Sequence[FrequencyResponse] | None = None,
    angles: Sequence[float] | None = None,
) -> dict[float | None, FitResult]:
    """Fit the inputs, each angle separately (every input's FRFs at that angle jointly).

    At an angle the fit uses the tension outputs only (:data:`UNCALIBRATED`).

    Parameters
    ----------
    paths : sequence of path
        Archives, or FRF files from ``sysid-jms estimate``.
    settings : FitSettings
    frfs : sequence of FrequencyResponse, optional
        The inputs' FRFs, when already estimated.
    angles : sequence of float, optional
        Fit only these angles [deg] (default: every angle of the data).

    Returns
    -------
    dict
        Angle [deg] -> its FitResult, with its ``operating_point``
        (:class:`~sysid_jms.fit.records.HeldAngle`), the angles in the order
        measured; ``{None: result}`` for data at one operating point (a
        joint fit, as before).

    Raises
    ------
    FitError
        If an angle asked for is not in the data, angles are asked of data
        without them, or data with and without angles are mixed.
    """
    if frfs is None:
        frfs = [frf for path in paths for frf in load_frfs(path)]
    groups = by_angle(frfs)
    if angles is not None:
        measured = [a for a in groups if a is not None]
        if not measured:
            raise FitError("the inputs were measured at one operating point, not at angles")
        missing = [a for a in angles if a not in groups]
        if missing:
            # %g unless it hides the difference (40 asked, 40.0000001 measured)
            near = any(f"{a:g}" == f"{missing[0]:g}" for a in measured)
            show = repr if near else (lambda a: f"{a:g}")
            raise FitError(
                f"no data at {show(missing[0])} deg; the inputs hold "
                f"{', '.join(show(a) for a in measured)} deg"
            )
        groups = {a: groups[a] for a in angles}
    out: dict[float | None, FitResult] = {}
    for angle, members in groups.items():
        used = members if angle is None else [m for m in members if m.output not in UNCALIBRATED]
        if not used:
            raise FitError(
                f"at {angle:g} deg the inputs hold only {', '.join(UNCALIBRATED)} data, which a "
                "fit at an angle does not use (docs/fit.md)"
            )
        result = fit_inputs(paths, settings, frfs=used)
        if angle is not None:
            result = dataclasses.replace(result, operating_point=HeldAngle.from_frfs(members))
            line = physical_gain_line(result)
            if line is not None:  # the verdict's alpha* is the paper's; say the actuators' too
                lines = (*result.verdict.lines[:1], line, *result.verdict.lines[1:])
                verdict = dataclasses.replace(result.verdict, lines=lines)
                result = dataclasses.replace(result, verdict=verdict)
        out[angle] = result
    return out


def _holds_anything(folder: Path) -> bool:
    """Return whether a folder holds anything; one line if it cannot be listed."""
    try:
        return any(folder.iterdir())
    except OSError as exc:
        raise InputFileError(f"cannot read {str(folder)!r}: {describe_os_error(exc)}") from None


def identify(
    protocols: Sequence[str | Path],
    out_dir: str | Path,
    *,
    rig: str | None = None,
    seed: int | None = None,
    settings: FitSettings | None = None,
    resume: bool = False,
    on_sweep: Callable[[str, int, int], None] | None = None,
    on_step: Callable[[Step, object], None] | None = None,
    on_phase: Callable[[str], None] | None = None,
) -> RunOutputs:
    """Run a whole identification into ``out_dir`` (new or empty, unless resuming).

    Parameters
    ----------
    protocols : sequence of path
        Sweep protocols, e.g. the dedicated and the decoupled elbow sweeps.
    out_dir : path
        Receives ``<protocol>.h5`` archives, ``frf.csv``, ``FIT.json`` and ``report.html``
        (for protocols across angles, one ``FIT_<angle>deg.json`` per angle instead of
        ``FIT.json``, and the report of the first angle).
    rig : str, optional
        Override the protocols' rig (``sim``).
    seed : int, optional
        Seed of the simulated rig; protocol ``i`` uses ``seed + i``, so
        ``seed + len(protocols) - 1`` must not exceed :data:`MAX_SEED`.
        Default 0; when resuming, the seed the archives recorded.
    settings : FitSettings, optional
    resume : bool, optional
        Continue a killed run in ``out_dir``: keep complete archives, resume
        incomplete ones, record missing ones, then write whichever of
        ``frf.csv``, ``FIT.json`` and ``report.html`` is missing.
    on_sweep, on_step : callable, optional
        Progress callbacks: (protocol name, first step, steps) and (step, recording).
    on_phase : callable, optional
        Called with what comes next after the sweeps, as words: estimating,
        fitting, writing the report (each takes seconds).

    Returns
    -------
    RunOutputs

    Raises
    ------
    InputFileError
        If ``out_dir`` is not a folder, or (without ``resume``) is not empty.
    ParameterError
        If the seed is out of range.
    ArchiveError
        On resume, if an archive holds another protocol or seed, was stopped by
        a safety abort, or is being written by another process.
    """
    out = Path(out_dir)
    if os.path.lexists(out) and not out.is_dir():
        raise InputFileError(f"{str(out)!r} exists and is not a folder")
    if not resume and out.is_dir() and _holds_anything(out):
        raise InputFileError(
            f"{str(out)!r} exists and is not empty; choose a new folder, or resume the run in it"
        )
    loaded = [load_protocol(p) for p in protocols]  # every protocol checked before any sweep
    if any(p.design is not None for p in loaded) and len(loaded) > 1:
        raise ProtocolError(
            "a protocol with a [design] table runs alone (it chooses its own steps and "
            "alphas); give it without the others"
        )
    if len({p.angles_deg is None for p in loaded}) > 1:  # checked again on the archives
        raise ProtocolError(
            "some protocols are across angles (angles_deg) and others at one operating "
            "point; run them separately"
        )
    # across protocols too: FIT_<angle>deg.json of two angles must differ (one protocol's
    # own angles are checked as it is read)
    check_fit_file_names(list(dict.fromkeys(a for p in loaded for a in p.angles_deg or ())))
    names = [p.name for p in loaded]
    if len(set(names)) != len(names):
        raise InputFileError(f"two protocols share a name ({', '.join(names)}); rename one")
    paths = [out / f"{p.name}.h5" for p in loaded]
    if loaded[0].design is None:
        seed = seed if seed is not None else _recorded_seed(paths) if resume else 0
        _check_seed(seed, len(loaded))
    elif seed is not None:
        _check_seed(seed, 1)
    try:
        out.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        raise InputFileError(f"cannot create {str(out)!r}: {exc.strerror or exc}") from None
    settings = settings or FitSettings()
    if loaded[0].design is not None:
        from .design_run import run_design_protocol
        from .design_steps import archive_frfs

        frfs, _ = run_design_protocol(
            loaded[0],
            paths[0],
            rig=rig,
            seed=seed,
            settings=settings,
            resume=resume,
            on_phase=on_phase or (lambda _: None),
        )
        return _results(
            paths,
            out,
            settings,
            on_phase or (lambda _: None),
            frfs=frfs,
            estimate=lambda a: archive_frfs(a, loaded[0]),
        )
    assert seed is not None
    for i, (protocol, path) in enumerate(zip(loaded, paths, strict=True)):
        state, unreadable = "create", None
        if resume and os.path.lexists(path):
            state, unreadable = _state(path, protocol, seed + i)
        if state == "keep":
            continue
        try:
            with open_rig(protocol.rig, override=rig, seed=seed + i) as r:
                record_sweep(
                    protocol,
                    path,
                    rig=r,
                    seed=seed + i,
                    resume=state == "resume",
                    on_step=on_step,
                    dwell_rule=dwell_rule_for(protocol),
                    on_start=(lambda first, n, name=protocol.name: on_sweep(name, first, n))
                    if on_sweep
                    else None,
                )
        except ArchiveError as exc:
            if unreadable is not None and not _reads(path):
                raise unreadable from None  # not a stub a new sweep may replace: say why
            raise exc from None
    return _results(
        paths, out, settings, on_phase or (lambda _: None), geometry=_truth(loaded, rig)
    )


def _truth(loaded: Sequence[Protocol], rig: str | None) -> object | None:
    """Return the simulated elbow's true geometry when every sweep ran on the same one."""
    specs = {p.rig for p in loaded}
    if len(specs) != 1 or (rig is not None and rig.split(":", 1)[0] != "sim-elbow"):
        return None
    spec = next(iter(specs))
    if spec.kind != "sim-elbow" and rig is None:
        return None
    with open_rig(spec, override=rig, seed=0) as r:
        return getattr(r, "geometry", None)


def _results(
    archives: list[Path],
    out: Path,
    settings: FitSettings,
    on_phase: Callable[[str], None],
    *,
    frfs: list[FrequencyResponse] | None = None,
    estimate: Callable[[Path], list[FrequencyResponse]] = estimate_archive,
    geometry: object | None = None,
) -> RunOutputs:
    """Write frf.csv, the FIT file(s) and report.html, each only if it is missing.

    ``frfs`` are the archives' FRFs when already estimated (a designed run's);
    otherwise ``estimate`` gives each archive's. Across angles, also the
    schedule's files; ``geometry`` is the simulated elbow's, for the report's
    time-domain check.
    """
    frf_path, report = out / "frf.csv", out / "report.html"
    angles = _run_angles(archives)
    names = ["FIT.json"] if angles is None else [fit_file_name(a) for a in angles]
    fit_paths = [out / name for name in names]
    missing = not os.path.lexists(frf_path) or not all(map(os.path.lexists, fit_paths))
    if frfs is None and missing:
        on_phase(f"estimating the frequency responses of {len(archives)} archive(s)")
        frfs = [frf for a in archives for frf in estimate(a)]
    if not os.path.lexists(frf_path):
        write_frf(frfs or [], frf_path)
    results: list[FitResult] = []
    for i, fit_path in enumerate(fit_paths):
        if os.path.lexists(fit_path):  # resumed: kept, if it is the fit this file is named for
            kept = FitResult.read_json(fit_path)
            held = None if kept.operating_point is None else kept.operating_point.angle_deg
            if held != (None if angles is None else angles[i]):
                at = "one operating point" if held is None else f"{held!r} deg"
                raise InputFileError(
                    f"{str(fit_path)!r} holds a fit at {at}, not of this run's "
                    f"{'data' if angles is None else f'{angles[i]!r} deg'}; remove it to fit again"
                )
            results.append(kept)
            continue
        subset = frfs or []
        where = ""
        if angles is not None:
            subset = [f for f in subset if f.angle_deg == angles[i]]
            where = f" at {angles[i]:g} deg"
        on_phase(f"fitting the model to {sum(len(f) for f in subset)} FRF points{where}")
        result = next(iter(fit_by_angle(archives, settings, frfs=subset).values()))
        result.write_json(fit_path)
        results.append(result)
    schedule: tuple[Path, ...] = ()
    if angles is not None:
        schedule = _schedule(fit_paths, results, out, report, geometry, on_phase)
    elif not os.path.lexists(report):
        on_phase(f"writing {report.name}")
        write_report([fit_paths[0]], report)
    return RunOutputs(
        tuple(archives),
        frf_path,
        fit_paths[0],
        report,
        results[0],
        fits=tuple(fit_paths),
        schedule=schedule,
    )


def _schedule(
    fit_paths: list[Path],
    results: list[FitResult],
    out: Path,
    report: Path,
    geometry: object | None,
    on_phase: Callable[[str], None],
) -> tuple[Path, ...]:
    """Across angles: the schedule's files and the report, each only if it is missing.

    With no angle's fit giving a point, there is no schedule and the report is
    the first angle's (its verdict says why).
    """
    from ..fit.schedule_files import schedule_inputs, write_schedule
    from ..report.render import write_angles_report

    try:
        named = [(p.name, r) for p, r in zip(fit_paths, results, strict=True)]
        schedule = schedule_inputs(named).schedule()
    except FitError as exc:
        if not os.path.lexists(report):
            on_phase(f"writing {report.name} (no schedule: {exc})")
            write_report([fit_paths[0]], report)
        return ()
    written = []
    for name in ("schedule.csv", "schedule.json"):
        if not os.path.lexists(out / name):
            write_schedule(schedule, out / name)
        written.append(out / name)
    if not os.path.lexists(report):
        check = ()
        lo, hi = schedule.angle_range_deg
        if geometry is not None and hi - lo >= 10:  # a motion across the measured range
            from ..report.angles import check_rows

            on_phase("checking the schedule on the simulated elbow's nonlinear model")
            check = tuple(check_rows(geometry, schedule))
        on_phase(f"writing {report.name}")
        write_angles_report(fit_paths, report, check=check, fits=results)
    return tuple(written)


def _run_angles(archives: list[Path]) -> list[float] | None:
    """Return the angles the run's archives were measured at, in order (None: no angles)."""
    seen: dict[float, None] = {}
    flat = 0
    for path in archives:
        steps = read_info(path).steps
        flat += any(s.angle_deg is None for s in steps)
        seen.update((s.angle_deg, None) for s in steps if s.angle_deg is not None)
    if seen and flat:
        raise FitError(
            "some protocols of the run are at angles and others at one operating point; "
            "run them separately"
        )
    return list(seen) or None


def _check_seed(seed: int, n_protocols: int) -> None:
    if isinstance(seed, bool) or not isinstance(seed, int) or seed < 0:
        raise ParameterError(f"the seed must be a whole number >= 0, got {seed!r}")
    last = seed + max(n_protocols - 1, 0)
    if last > MAX_SEED:
        raise ParameterError(
            f"the seed must be at most {MAX_SEED} - {n_protocols - 1} = "
            f"{MAX_SEED - n_protocols + 1} (protocol i uses seed + i, stored as int64), "
            f"got {seed}"
        )


def _recorded_seed(paths: list[Path]) -> int:
    """Return the run's seed as its archives recorded it (protocol i holds seed + i), or 0."""
    found = {}
    for i, path in enumerate(paths):
        if os.path.lexists(path):
            _check_not_being_written(path)
            try:
                recorded = read_info(path).seed
            except ArchiveError:  # a stub that does not read: _state decides
                continue
            if recorded is not None:
                found[path] = recorded - i
    bases = set(found.values())
    if len(bases) > 1:
        raise ArchiveError(
            "the archives were recorded with seeds of different runs: "
            + ", ".join(f"{p.name} {s + paths.index(p)}" for p, s in found.items())
        )
    return bases.pop() if bases else 0


def _reads(path: Path) -> bool:
    try:
        read_info(path)
    except ArchiveError:
        return False
    return True


def _check_not_being_written(path: Path) -> None:
    from ..archive import being_written

    if being_written(path):
        raise ArchiveError(
            f"{str(path)!r} is being written by another process; let that run finish first"
        )


def _state(path: Path, protocol: Protocol, seed: int) -> tuple[str, ArchiveError | None]:
    """Say what a resumed run does with an existing archive: keep, resume or create it.

    An archive that does not read (a stub a kill left before its header was
    flushed) is created again: the archive writer replaces a stub, and refuses
    anything else; the read error is returned to say why.
    """
    _check_not_being_written(path)
    try:
        info = read_info(path)
    except ArchiveError as exc:
        return "create", exc
    if info.protocol_sha256 != protocol.sha256:
        raise ArchiveError(
            f"{str(path)!r} was recorded with another text of protocol {protocol.name!r}; "
            "resume with the protocol files of the run"
        )
    if info.seed is not None and info.seed != seed:
        raise ArchiveError(f"{str(path)!r} was recorded with seed {info.seed}, not {seed}")
    return ("keep" if info.complete else "resume"), None
