"""Re-fitting a shelf of archives: one result folder per archive, and summary.csv.

Each archive is estimated and fitted on its own (in a worker process, or on a
Dask cluster). Its result folder holds ``FIT.json``, ``frf.csv`` and
``job.json`` (the archive's SHA-256 and the settings' key). A folder whose
``job.json`` matches is skipped unless ``force``: re-running a batch is cheap
and never fits twice. A folder is written under a temporary name and renamed
into place, so a kill never leaves a half-written result, and a task that runs
twice (after a worker died) writes the same folder once. A file that is
corrupt, truncated, incomplete or foreign becomes a failed row with its reason;
it never stops the batch.
"""

from __future__ import annotations

import csv
import hashlib
import io
import json
import os
import shutil
import uuid
from collections.abc import Callable, Iterable, Sequence
from concurrent.futures import FIRST_COMPLETED, ProcessPoolExecutor, wait
from concurrent.futures.process import BrokenProcessPool
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from ..archive import read_info
from ..exceptions import InputFileError, SysidError
from ..fit import FitSettings
from ..frf import estimate_archive, write_frf
from ..model import PARAMETER_NAMES, PARAMETER_SPECS
from .jobs import fit_inputs

__all__ = ["RefitRow", "SUMMARY_COLUMNS", "find_archives", "refit", "refit_one"]

_BASE_COLUMNS = ("path", "status", "error", "result_dir", "chi2", "redchi", "n_points")
#: summary.csv columns: one row per archive; parameter columns carry their units.
SUMMARY_COLUMNS: tuple[str, ...] = _BASE_COLUMNS + tuple(
    col
    for name in PARAMETER_NAMES
    for col in (
        f"{name} [{PARAMETER_SPECS[name].unit}]",
        f"{name} stderr [{PARAMETER_SPECS[name].unit}]",
    )
)


@dataclass(frozen=True)
class RefitRow:
    """The outcome for one archive.

    Attributes
    ----------
    path : str
    status : {"ok", "failed", "skipped"}
    error : str
        Why it failed (one line), or "".
    result_dir : str
    values : dict
        Column -> value for the statistics and parameters (empty on failure).
    """

    path: str
    status: str
    error: str
    result_dir: str
    values: dict[str, Any]

    def as_csv_row(self) -> dict[str, Any]:
        """Return the row keyed by :data:`SUMMARY_COLUMNS`."""
        row = {
            "path": self.path,
            "status": self.status,
            "error": self.error,
            "result_dir": self.result_dir,
        }
        row.update(self.values)
        return {c: row.get(c, "") for c in SUMMARY_COLUMNS}


def find_archives(paths: Sequence[str | Path], *, exclude: Path | None = None) -> list[Path]:
    """Files given directly, and every ``.h5``/``.hdf5`` file found in folders (recursively).

    Raises
    ------
    InputFileError
        If a path does not exist, or nothing is found.
    """
    found: list[Path] = []
    for p in map(Path, paths):
        if p.is_dir():
            for q in sorted(p.rglob("*")):
                inside = exclude is not None and exclude.resolve() in q.resolve().parents
                if q.is_file() and q.suffix.lower() in (".h5", ".hdf5") and not inside:
                    found.append(q)
        elif p.exists():
            found.append(p)
        else:
            raise InputFileError(f"no such file or folder {str(p)!r}")
    unique = list(dict.fromkeys(q.resolve() for q in found))
    if not unique:
        raise InputFileError("no archives found (folders are searched for .h5 and .hdf5 files)")
    return unique


def _result_name(archive: Path) -> str:
    digest = hashlib.sha256(str(archive.resolve()).encode()).hexdigest()[:8]
    return f"{archive.stem}-{digest}"


def _sha256(path: Path) -> str:
    h = hashlib.sha256()
    with path.open("rb") as fh:
        for block in iter(lambda: fh.read(1 << 20), b""):
            h.update(block)
    return h.hexdigest()


def _values(fit_json: dict[str, Any]) -> dict[str, Any]:
    st = fit_json["statistics"]
    out: dict[str, Any] = {"chi2": st["chi2"], "redchi": st["redchi"], "n_points": st["n_points"]}
    for name in PARAMETER_NAMES:
        unit = PARAMETER_SPECS[name].unit
        p = fit_json["parameters"][name]
        out[f"{name} [{unit}]"] = p["value"]
        # a parameter the data do not determine has an infinite standard error
        stderr = p["stderr"] if p["stderr"] is not None else float("inf")
        out[f"{name} stderr [{unit}]"] = stderr if p["vary"] else ""
    return out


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
    target = Path(out_dir) / _result_name(path)
    try:
        fs = FitSettings(
            free=tuple(settings["free"]),
            fixed=tuple(settings["fixed"].items()),
            start=settings["start"],
            include_flagged=settings["include_flagged"],
            profile=settings["profile"],
        )
        digest = _sha256(path)
        job = {"archive": str(path), "archive_sha256": digest, "settings_key": fs.key()}
        done = target / "job.json"
        if not force and done.exists() and json.loads(done.read_text()) == job:
            return RefitRow(
                str(path),
                "skipped",
                "",
                str(target),
                _values(json.loads((target / "FIT.json").read_text())),
            )
        info = read_info(path)
        if not info.complete:
            why = info.abort_reason or "a sweep that was interrupted"
            raise InputFileError(
                f"incomplete archive ({len(info.steps)} of {info.n_steps_planned} steps: {why})"
            )
        frfs = estimate_archive(path)
        result = fit_inputs([path], fs, frfs=frfs)
        tmp = target.with_name(f".{target.name}.{uuid.uuid4().hex}.partial")
        tmp.mkdir(parents=True)
        try:
            write_frf(frfs, tmp / "frf.csv")
            result.write_json(tmp / "FIT.json")
            (tmp / "job.json").write_text(json.dumps(job))
            _swap_in(tmp, target)
        finally:
            if tmp.exists():
                shutil.rmtree(tmp, ignore_errors=True)
        return RefitRow(str(path), "ok", "", str(target), _values(result.to_dict()))
    except (SysidError, OSError, ValueError, KeyError) as exc:
        message = " ".join(str(exc).split()) or type(exc).__name__
        return RefitRow(str(path), "failed", message, "", {})


def _swap_in(tmp: Path, target: Path) -> None:
    """Put a finished result folder in place atomically (replacing an old one)."""
    if target.exists():
        old = target.with_name(f".{target.name}.{uuid.uuid4().hex}.old")
        os.replace(target, old)
        os.replace(tmp, target)
        shutil.rmtree(old, ignore_errors=True)
    else:
        os.replace(tmp, target)


def _write_summary(rows: Iterable[RefitRow], out_dir: Path) -> Path:
    buf = io.StringIO()
    writer = csv.DictWriter(buf, fieldnames=list(SUMMARY_COLUMNS))
    writer.writeheader()
    for row in rows:
        writer.writerow(row.as_csv_row())
    path = out_dir / "summary.csv"
    tmp = out_dir / f".summary.csv.{uuid.uuid4().hex}.partial"
    tmp.write_text(buf.getvalue())
    os.replace(tmp, path)
    return path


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

    Returns
    -------
    list of RefitRow
        In the order of the archives found.
    """
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    archives = [str(a) for a in find_archives(paths, exclude=out)]
    plain = (settings or FitSettings()).to_dict()
    if scheduler is not None:
        rows = _run_dask(archives, str(out), plain, force, scheduler, on_done, task)
    else:
        rows = _run_local(
            archives, str(out), plain, force, workers or os.cpu_count() or 1, on_done, task
        )
    _write_summary(rows, out)
    return rows


def _run_local(archives, out, plain, force, workers, on_done, task) -> list[RefitRow]:
    results: dict[str, RefitRow] = {}
    for _attempt in range(3):  # a worker that dies breaks the pool: start a new one
        pending = [a for a in archives if a not in results]
        if not pending:
            break
        try:
            with ProcessPoolExecutor(max_workers=min(workers, len(pending))) as pool:
                futures = {pool.submit(task, a, out, plain, force): a for a in pending}
                while futures:
                    done, _ = wait(futures, return_when=FIRST_COMPLETED)
                    for fut in done:
                        a = futures.pop(fut)
                        results[a] = fut.result()
                        if on_done:
                            on_done(results[a])
        except BrokenProcessPool:
            continue
    for a in archives:
        if a not in results:
            results[a] = RefitRow(a, "failed", "its worker process died three times", "", {})
            if on_done:
                on_done(results[a])
    return [results[a] for a in archives]


def _run_dask(archives, out, plain, force, scheduler, on_done, task) -> list[RefitRow]:
    try:
        from distributed import Client, as_completed
    except ImportError:
        raise InputFileError("--scheduler needs Dask: pip install 'sysid_jms[dask]'") from None
    with Client(scheduler, timeout="30s") as client:
        n = len(archives)
        futures = client.map(
            task, archives, [out] * n, [plain] * n, [force] * n, pure=False, retries=2
        )
        index = {f.key: a for f, a in zip(futures, archives, strict=True)}
        results: dict[str, RefitRow] = {}
        for fut in as_completed(futures):
            a = index[fut.key]
            try:
                results[a] = fut.result()
            except Exception as exc:  # noqa: BLE001 - a lost task is a failed row, not a crash
                results[a] = RefitRow(a, "failed", f"task lost on the cluster: {exc}", "", {})
            if on_done:
                on_done(results[a])
    return [results[a] for a in archives]
