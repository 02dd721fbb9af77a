"""Re-fitting a shelf of archives: one result folder per archive, and summary.csv.

Each archive is estimated and fitted on its own (in a worker process, or on a
Dask cluster). Its result folder holds ``FIT.json``, ``frf.csv`` and
``job.json`` (the archive's SHA-256 and the settings' key). A folder whose
``job.json`` matches is skipped unless ``force``: re-running a batch is cheap
and never fits twice. A folder is built in a staged folder and published
without overwriting (an old one is first moved aside by a rename), so a kill
never leaves a half-written result, and a task that runs twice (after a worker
died) publishes the same folder once. Any per-file problem (a corrupt,
truncated, incomplete or foreign file, a device or FIFO, a symlink loop, an
attribute of the wrong type) becomes a failed row with a one-line reason; an
archive that a sweep is writing right now is skipped ("being written"). An
archive whose worker process dies (out of memory, a crash in a library) fails
alone: after a worker died, the archives not yet done run each in a worker of
its own. On a Dask cluster that has no worker left the remaining archives fail
after a set time instead of waiting forever.
"""

from __future__ import annotations

import csv
import io
import json
import os
import shutil
import uuid
from collections.abc import Callable, Iterable, Sequence
from concurrent.futures import FIRST_COMPLETED, Future, ProcessPoolExecutor, as_completed, wait
from concurrent.futures.process import BrokenProcessPool
from pathlib import Path
from typing import Any

from .._files import (
    describe_os_error,
    open_regular,
    publish,
    sha256_file,
    staged_path,
    write_text,
)
from .._json import read_json
from ..archive import read_info
from ..exceptions import InputFileError, SysidError
from ..fit import FitResult, FitSettings
from ..frf import estimate_archive, write_frf
from ..model import PARAMETER_NAMES, PARAMETER_SPECS
from .cluster import CONNECT_TIMEOUT_S, WORKER_TIMEOUT_S, connect, run_on_cluster
from .jobs import fit_inputs
from .rows import SUMMARY_COLUMNS, RefitRow, reason_of

__all__ = [
    "BEING_WRITTEN",
    "CONNECT_TIMEOUT_S",
    "SUMMARY_COLUMNS",
    "WORKER_DIED",
    "WORKER_TIMEOUT_S",
    "RefitRow",
    "find_archives",
    "refit",
    "refit_one",
]

#: The reason of a row skipped because a sweep is recording its archive.
BEING_WRITTEN = "being written (a sweep is recording it; refit it once it is complete)"
#: The reason of a row whose archive killed the worker process it ran in alone.
WORKER_DIED = "its worker process died (out of memory, or a crash in a library); not fitted"
_MAX_JOB_BYTES = 1 << 20


def _hidden(name: str) -> bool:
    return name.startswith(".")


def _real(path: str | Path) -> Path:
    """Resolve every symlink of a path; a symlink loop is kept as it is (never raises)."""
    return Path(os.path.realpath(path))


def find_archives(paths: Sequence[str | Path], *, exclude: Path | None = None) -> list[Path]:
    """Files given directly, and every ``.h5``/``.hdf5`` file found in folders (recursively).

    Folder scans skip hidden files and folders (names starting with ``.``,
    such as the private temporary folders of a write in progress), the
    ``exclude`` folder, and do not follow symlinked folders. A file given
    directly is always taken (a bad one, a symlink loop included, becomes a
    failed row).

    Raises
    ------
    InputFileError
        If a path does not exist, or nothing is found.
    """
    skip = _real(exclude) if exclude is not None else None
    found: list[Path] = []
    for p in map(Path, paths):
        if p.is_dir():
            for root, dirs, files in os.walk(p):
                here = Path(root)
                dirs[:] = sorted(d for d in dirs if not _hidden(d) and _real(here / d) != skip)
                found += [
                    here / f
                    for f in sorted(files)
                    if not _hidden(f) and Path(f).suffix.lower() in (".h5", ".hdf5")
                ]
        elif os.path.lexists(p):
            found.append(p)
        else:
            raise InputFileError(f"no such file or folder {str(p)!r}")
    unique: dict[Path, Path] = {}
    for q in found:
        unique.setdefault(_real(q), Path(os.path.abspath(q)))
    if not unique:
        raise InputFileError("no archives found (folders are searched for .h5 and .hdf5 files)")
    return list(unique.values())


def _result_name(archive: Path) -> str:
    import hashlib

    digest = hashlib.sha256(str(_real(archive)).encode()).hexdigest()[:8]
    return f"{archive.stem}-{digest}"


def _values(result: FitResult) -> dict[str, Any]:
    """Return the summary.csv values of a checked fit (as :meth:`FitResult.read_json` gives)."""
    st = result.statistics
    undetermined = result.undetermined
    gain = result.ideal_gain
    determined = gain is not None and gain.interval95() is not None
    out: dict[str, Any] = {
        "verdict": result.verdict.status,
        "ideal_alpha": gain.value if determined else "",
        "ideal_alpha stderr": gain.stderr if determined else "",
        "n_undetermined": len(undetermined),
        "undetermined": " ".join(undetermined),
        "n_warnings": len(result.warnings),
        "p_value": "" if st.p_value is None else st.p_value,
        "chi2": st.chi2,
        "redchi": st.redchi,
        "n_points": st.n_points,
    }
    for name in PARAMETER_NAMES:
        unit = PARAMETER_SPECS[name].unit
        p = result.parameters.get(name)
        if p is None:  # a FIT.json may leave out optional parameters (dampings, delay)
            out[f"{name} [{unit}]"] = out[f"{name} stderr [{unit}]"] = ""
            continue
        out[f"{name} [{unit}]"] = p.value
        # a parameter the data do not determine has an infinite standard error
        stderr = p.stderr if p.stderr is not None else float("inf")
        out[f"{name} stderr [{unit}]"] = stderr if p.vary else ""
    return out


def _existing(target: Path, job: dict[str, Any]) -> dict[str, Any] | None:
    """Return the values of a published result made by the same job, or None.

    Its ``job.json`` and ``FIT.json`` are read as every input is (strict JSON,
    a regular file, FIT.json checked key by key), so a damaged or forged
    result is fitted again, never copied into summary.csv.
    """
    try:
        if read_json(target / "job.json", max_bytes=_MAX_JOB_BYTES, what="job file") != job:
            return None
        return _values(FitResult.read_json(target / "FIT.json"))
    except Exception:  # noqa: BLE001 - an unreadable old result is just refitted
        return None


def refit_one(archive: str, out_dir: str, settings: dict[str, Any], force: bool) -> RefitRow:
    """Estimate and fit one archive into its result folder (a task for a worker).

    Parameters
    ----------
    archive : str
        The archive.
    out_dir : str
        The batch's output folder.
    settings : dict
        :meth:`FitSettings.to_dict` content (plain, so it travels to any worker).
    force : bool
        Re-fit even when a matching result exists.

    Returns
    -------
    RefitRow
        Never raises for a bad archive: the row says what went wrong.
    """
    path = Path(archive)
    try:
        return _refit_one(path, Path(out_dir) / _result_name(path), settings, force)
    except Exception as exc:  # noqa: BLE001 - one bad file is a failed row, never the batch's end
        return RefitRow(str(path), "failed", reason_of(exc), "", {})


def _refit_one(path: Path, target: Path, settings: dict[str, Any], force: bool) -> RefitRow:
    from ..archive import being_written

    fs = FitSettings(
        free=tuple(settings["free"]),
        fixed=tuple(settings["fixed"].items()),
        tolerance=tuple(settings.get("tolerance", {}).items()),
        start=settings["start"],
        include_flagged=settings["include_flagged"],
        profile=settings["profile"],
    )
    with open_regular(path, what="archive"):  # a device or FIFO is refused unread
        pass
    if being_written(path):
        return RefitRow(str(path), "skipped", BEING_WRITTEN, "", {})
    job = {"archive": str(path), "archive_sha256": sha256_file(path), "settings_key": fs.key()}
    if not force and os.path.lexists(target):
        values = _existing(target, job)
        if values is not None:
            return RefitRow(str(path), "skipped", "", str(target), values)
    info = read_info(path)
    if not info.complete:
        why = info.abort_reason or "a sweep that was interrupted"
        raise InputFileError(
            f"incomplete archive ({len(info.steps)} of {info.n_steps_planned} steps: {why})"
        )
    frfs = estimate_archive(path)
    result = fit_inputs([path], fs, frfs=frfs)
    _publish(target, job, lambda folder: _write_result(folder, frfs, result, job))
    return RefitRow(str(path), "ok", "", str(target), _values(result))


def _write_result(folder: Path, frfs: Any, result: Any, job: dict[str, Any]) -> None:
    folder.mkdir()
    write_frf(frfs, folder / "frf.csv")
    result.write_json(folder / "FIT.json")
    write_text(folder / "job.json", json.dumps(job))


def _publish(target: Path, job: dict[str, Any], build: Callable[[Path], None]) -> None:
    """Build a result folder in a staged folder, and publish it without overwriting.

    A folder already at ``target`` (an old result, or ``force``) is first
    moved aside by a rename. It is removed only once a new result is at
    ``target``; if the new one cannot be made, whatever the reason (an error,
    a bug, Ctrl-C), it is put back. If another task of the same job published
    first, its folder is kept.
    """
    aside = None
    if os.path.lexists(target):
        aside = target.with_name(f".{target.name}.{uuid.uuid4().hex}.old")
        os.rename(target, aside)
    try:
        with staged_path(target, what="result folder") as folder:
            build(folder)
    except BaseException as exc:
        if aside is not None:
            _restore(aside, target)
        twin = isinstance(exc, SysidError) and _existing(target, job) is not None
        if not twin:  # else: the same job, published by a twin task (or the old result back)
            raise
    else:
        if aside is not None:
            shutil.rmtree(aside, ignore_errors=True)


def _restore(aside: Path, target: Path) -> None:
    """Put an old result back at ``target``; drop it only if a newer one is there already."""
    try:
        publish(aside, target)
    except OSError:
        if os.path.lexists(target):  # a twin task published meanwhile
            shutil.rmtree(aside, ignore_errors=True)
        # else it stays aside (hidden), never deleted while it is the only result


def _write_summary(rows: Iterable[RefitRow], out_dir: Path) -> Path:
    buf = io.StringIO()
    writer = csv.DictWriter(buf, fieldnames=list(SUMMARY_COLUMNS))
    writer.writeheader()
    for row in rows:
        writer.writerow(row.as_csv_row())
    return write_text(out_dir / "summary.csv", buf.getvalue(), replace=True, what="summary")


Task = Callable[[str, str, dict[str, Any], bool], RefitRow]


def refit(
    paths: Sequence[str | Path],
    out_dir: str | Path,
    *,
    settings: FitSettings | None = None,
    workers: int | None = None,
    scheduler: str | None = None,
    force: bool = False,
    on_done: Callable[[RefitRow], None] | None = None,
    task: Task = refit_one,
    connect_timeout_s: float = CONNECT_TIMEOUT_S,
    worker_timeout_s: float = WORKER_TIMEOUT_S,
) -> list[RefitRow]:
    """Re-estimate and re-fit every archive found, in parallel; write summary.csv.

    Parameters
    ----------
    paths : sequence of path
        Archives and folders (searched recursively).
    out_dir : path
        Receives one result folder per archive and ``summary.csv``.
    settings : FitSettings, optional
    workers : int, optional
        Local worker processes (default: one per core).
    scheduler : str, optional
        Address of a Dask distributed scheduler; the tasks run there instead.
    force : bool, optional
        Re-fit archives whose result already matches.
    on_done : callable, optional
        Called with each row as it completes (progress).
    task : callable, optional
        The per-archive task (:func:`refit_one`); replaceable for tests.
    connect_timeout_s : float, optional
        Dask only: how long to try reaching the scheduler.
    worker_timeout_s : float, optional
        Dask only: how long the cluster may have no worker at all before the
        unfinished archives become failed rows.

    Returns
    -------
    list of RefitRow
        In the order of the archives found.

    Raises
    ------
    InputFileError
        If nothing is found, ``out_dir`` cannot be made, the scheduler cannot
        be reached, or summary.csv cannot be written.
    """
    out = Path(out_dir)
    try:
        out.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        raise InputFileError(f"cannot create {str(out)!r}: {describe_os_error(exc)}") from None
    archives = [str(a) for a in find_archives(paths, exclude=out)]
    plain = (settings or FitSettings()).to_dict()
    if scheduler is not None:
        client = connect(scheduler, connect_timeout_s)
        rows = run_on_cluster(
            client, archives, str(out), plain, force, on_done, task, worker_timeout_s
        )
    else:
        rows = _run_local(
            archives, str(out), plain, force, workers or os.cpu_count() or 1, on_done, task
        )
    _write_summary(rows, out)
    return rows


def _failed(archive: str, exc: BaseException) -> RefitRow:
    return RefitRow(archive, "failed", reason_of(exc), "", {})


def _run_local(archives, out, plain, force, workers, on_done, task) -> list[RefitRow]:
    """Run the tasks in a pool of ``workers`` processes; after a worker died, one per process.

    A dying worker breaks the whole pool, failing every task not yet done in
    it. Those run again each in a fresh single-worker pool (``workers`` of them
    at once), so an archive that always kills its worker (a "poison" file:
    out of memory, a crash in a library) fails alone, with :data:`WORKER_DIED`.
    """
    results: dict[str, RefitRow] = {}

    def record(a: str, row: RefitRow) -> None:
        results[a] = row
        if on_done:
            on_done(row)

    def outcome(a: str, fut: Future) -> RefitRow | None:
        """Return the row of a finished task; None if its pool broke."""
        try:
            return fut.result()
        except BrokenProcessPool:
            return None
        except Exception as exc:  # noqa: BLE001 - e.g. a result that cannot travel back
            return _failed(a, exc)

    with ProcessPoolExecutor(max_workers=max(1, min(workers, len(archives)))) as pool:
        futures = {pool.submit(task, a, out, plain, force): a for a in archives}
        for fut in as_completed(futures):  # all of them, also after the pool broke
            row = outcome(futures[fut], fut)
            if row is not None:
                record(futures[fut], row)
    pending = [a for a in archives if a not in results]
    running: dict[Future, tuple[str, ProcessPoolExecutor]] = {}
    try:
        while pending or running:
            while pending and len(running) < max(1, workers):
                a = pending.pop(0)
                alone = ProcessPoolExecutor(max_workers=1)
                running[alone.submit(task, a, out, plain, force)] = (a, alone)
            done, _ = wait(running, return_when=FIRST_COMPLETED)
            for fut in done:
                a, alone = running.pop(fut)
                alone.shutdown(wait=True)
                row = outcome(a, fut)
                record(a, row if row is not None else RefitRow(a, "failed", WORKER_DIED, "", {}))
    finally:
        for _, alone in running.values():
            alone.shutdown(wait=False, cancel_futures=True)
    return [results[a] for a in archives]
