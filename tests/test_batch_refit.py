"""Batch re-fitting: local workers, a real Dask LocalCluster, poison and forged inputs."""

from __future__ import annotations

import csv
import fcntl
import json
import os
import shutil
import sys
from pathlib import Path

import h5py
import numpy as np
import pytest
from batch_common import SHORT

from sysid_jms.acquisition import SimulatedRig
from sysid_jms.archive import record_sweep
from sysid_jms.batch import SUMMARY_COLUMNS, RefitRow, refit, refit_one
from sysid_jms.batch.refit import BEING_WRITTEN
from sysid_jms.cli import main
from sysid_jms.excitation import parse_protocol
from sysid_jms.fit import FitResult, FitSettings


def short_protocol(alpha):
    text = SHORT.replace("alpha = 1.5", f"alpha = {alpha}")
    if alpha == 0:
        text = text.replace('mode = "decoupled"', 'mode = "dedicated"')
    return parse_protocol(text.replace('name = "elbow_fe_decoupled"', f'name = "short_{alpha}"'))


@pytest.fixture(scope="module")
def shelf(tmp_path_factory):
    """Good archives of two sweeps and three seeds, plus a corrupt, a truncated, an
    incomplete and a foreign file, in nested folders."""
    root = tmp_path_factory.mktemp("shelf")
    (root / "a" / "b").mkdir(parents=True)
    good = []
    for i, alpha in enumerate((0, 1.5, 1.5)):
        path = root / ("a" if i else "a/b") / f"good{i}.h5"
        record_sweep(short_protocol(alpha), path, rig=SimulatedRig(seed=i), seed=i)
        good.append(path)
    data = good[1].read_bytes()
    (root / "truncated.h5").write_bytes(data[: len(data) // 3])
    corrupt = root / "corrupt.h5"
    corrupt.write_bytes(data)
    with h5py.File(corrupt, "r+") as f:  # damage one step's samples under its checksum
        ds = f["steps/0003/tension_n"]
        offset = ds.id.get_offset() if ds.chunks is None else None
    raw = bytearray(corrupt.read_bytes())
    if offset is None:  # chunked: flip bytes in the middle of the file's largest chunk
        with h5py.File(corrupt, "r") as f:
            info = f["steps/0003/tension_n"].id.get_chunk_info(0)
            offset = info.byte_offset + info.size // 2
    raw[offset : offset + 16] = bytes(16)
    corrupt.write_bytes(bytes(raw))
    (root / "notes.h5").write_text("not an archive at all")
    incomplete = root / "a" / "incomplete.h5"
    incomplete.write_bytes(data)
    with h5py.File(incomplete, "r+") as f:
        f.attrs["complete"] = False
    return root, good


def rows_by_name(rows):
    return {Path(r.path).name: r for r in rows}


@pytest.fixture(scope="module")
def mixed(shelf, tmp_path_factory):
    """The shelf refitted by two local workers: its output folder and rows by file name."""
    root, _ = shelf
    out = tmp_path_factory.mktemp("mixed") / "out"
    return out, rows_by_name(refit([root], out, workers=2))


def test_refit_mixed_folder_fails_bad_files_with_reasons(mixed):
    out, rows = mixed
    assert {n: r.status for n, r in rows.items()} == {
        "good0.h5": "ok",
        "good1.h5": "ok",
        "good2.h5": "ok",
        "truncated.h5": "failed",
        "corrupt.h5": "failed",
        "notes.h5": "failed",
        "incomplete.h5": "failed",
    }
    assert "truncated" in rows["truncated.h5"].error
    assert "damaged" in rows["corrupt.h5"].error
    assert "not a readable HDF5" in rows["notes.h5"].error
    assert "incomplete archive" in rows["incomplete.h5"].error
    with (out / "summary.csv").open() as fh:
        table = list(csv.DictReader(fh))
    assert tuple(table[0]) == SUMMARY_COLUMNS
    assert len(table) == 7
    ok = [r for r in table if r["status"] == "ok"]
    assert all(float(r["k_ant [N/m]"]) > 0 and float(r["k_ant stderr [N/m]"]) > 0 for r in ok)
    # the dedicated sweep cannot separate k_ag from k_theta: an infinite stderr, said so
    dedicated = next(r for r in table if r["path"].endswith("good0.h5"))
    assert dedicated["k_ag stderr [N/m]"] == "inf"
    # ... and its verdict says so: no gain, what is not determined
    assert dedicated["verdict"] == "undetermined" and dedicated["ideal_alpha"] == ""
    assert int(dedicated["n_undetermined"]) >= 2 and "k_ag" in dedicated["undetermined"].split()
    assert all(0 <= float(r["p_value"]) <= 1 and r["n_warnings"].isdigit() for r in ok)
    for r in ok:
        folder = Path(r["result_dir"])
        assert sorted(p.name for p in folder.iterdir()) == ["FIT.json", "frf.csv", "job.json"]
    assert not list(out.glob(".*partial"))


def _done_before(mixed, tmp_path, names):
    """A copy of the ``mixed`` batch's output folder, and its rows of ``names`` (fitted there)."""
    done, rows = mixed
    out = tmp_path / "out"
    shutil.copytree(done, out, symlinks=True)
    return out, {n: rows[n] for n in names}


def test_refit_is_idempotent_and_force_refits(shelf, mixed, tmp_path, capsys):
    root, good = shelf
    out, first = _done_before(mixed, tmp_path, ("good0.h5", "good1.h5"))  # fitted by 2 workers
    stamp = {
        n: os.stat(out / Path(r.result_dir).name / "FIT.json").st_mtime_ns for n, r in first.items()
    }
    again = rows_by_name(refit(good[:2], out, workers=1))
    assert {r.status for r in again.values()} == {"skipped"}
    assert {
        n: os.stat(Path(r.result_dir) / "FIT.json").st_mtime_ns for n, r in again.items()
    } == stamp
    assert again["good1.h5"].values == first["good1.h5"].values
    # other settings: not the same result, so it is fitted again
    other = rows_by_name(
        refit(
            good[:1],
            out,
            workers=1,
            settings=__import__("sysid_jms.fit", fromlist=["FitSettings"]).FitSettings(
                fixed=(("c_ant", 3.0),)
            ),
        )
    )
    assert other["good0.h5"].status == "ok"
    code = main(["refit", str(good[0]), "--out", str(out), "--force", "--fix", "c_ant=3"])
    assert code == 0 and "1 fitted" in capsys.readouterr().out
    argv = ["refit", str(root / "notes.h5"), "--out", str(tmp_path / "o2")]
    assert main(argv) == 1  # some (here: the one) failed


def test_refit_cli_bad_input(tmp_path, capsys):
    assert main(["refit", str(tmp_path / "nothing"), "--out", str(tmp_path / "o")]) == 2
    assert "no such file or folder" in capsys.readouterr().err
    (tmp_path / "empty").mkdir()
    assert main(["refit", str(tmp_path / "empty"), "--out", str(tmp_path / "o")]) == 2
    assert (
        main(
            [
                "refit",
                str(tmp_path),
                "--workers",
                "2",
                "--scheduler",
                "tcp://x:1",
                "--out",
                str(tmp_path / "o"),
            ]
        )
        == 2
    )


def _die_once(archive, out, settings, force):
    """A task whose worker dies the first time it meets good1.h5."""
    marker = Path(out) / f".died-{Path(archive).name}"
    if Path(archive).name == "good1.h5" and not marker.exists():
        marker.write_text("x")
        os._exit(1)
    return refit_one(archive, out, settings, force)


def test_a_dying_local_worker_loses_and_duplicates_nothing(shelf, tmp_path):
    _, good = shelf
    out = tmp_path / "out"
    rows = rows_by_name(refit(good[:2], out, workers=2, task=_die_once))
    assert {r.status for r in rows.values()} == {"ok"}
    assert sorted(p.name for p in out.iterdir() if p.is_dir()) == sorted(
        Path(r.result_dir).name for r in rows.values()
    )


def _forkserver_with_sysid_jms(dask):
    """Worker processes forked from one server that has imported sysid_jms.

    Dask starts each worker process (the two, and the one that replaces the dying
    one) by ``spawn``: each imported sysid_jms anew, seconds of CPU apiece. Forked
    from a prepared server they are the same processes, started at once (each still
    imports this module, cheap then, to unpickle the task). Returns the Dask
    configuration to use.
    """
    from distributed.utils import get_mp_context

    config = dask.config.set({"distributed.worker.multiprocessing-method": "forkserver"})
    ctx = get_mp_context()  # Dask sets its preload list once, on the first call
    ctx.set_forkserver_preload(
        ["distributed", "h5py", "pytest", "sysid_jms.batch", "sysid_jms.cli"]
    )
    return config


def test_dask_local_cluster_gives_the_local_results(shelf, mixed, tmp_path):
    distributed = pytest.importorskip("distributed")
    import dask

    _, good = shelf
    _, local = mixed  # the same archives, refitted by local workers
    with (
        _forkserver_with_sysid_jms(dask),
        distributed.LocalCluster(
            n_workers=2, threads_per_worker=1, processes=True, dashboard_address=None
        ) as cluster,
    ):
        # one batch of a dedicated and a decoupled archive for both guarantees: a worker dies
        # mid-task (good1.h5, once), that task runs again elsewhere, once, and every archive
        # ends with the local results
        remote = rows_by_name(
            refit(good[:2], tmp_path / "dask", scheduler=cluster.scheduler_address, task=_die_once)
        )
    assert (tmp_path / "dask" / ".died-good1.h5").exists()  # the worker did die
    assert sorted(remote) == ["good0.h5", "good1.h5"]
    assert {r.status for r in remote.values()} == {"ok"}
    for name in remote:
        for key, value in local[name].values.items():
            if isinstance(value, float):
                assert remote[name].values[key] == pytest.approx(value, rel=1e-9), key
            else:
                assert remote[name].values[key] == value, key
    dirs = [p for p in (tmp_path / "dask").iterdir() if p.is_dir()]
    assert len(dirs) == 2


# -- refit never stops and never hangs ------------------------------------------------------


def _raising_task(archive, out, settings, force):
    """A task that fails in a way refit_one never would."""
    raise RuntimeError(f"boom in {Path(archive).name}")


def test_every_per_file_problem_is_a_row_and_scans_skip_hidden_files(shelf, tmp_path, capsys):
    _, good = shelf
    shelf_dir = tmp_path / "in"
    (shelf_dir / ".partial-dir").mkdir(parents=True)
    (shelf_dir / "ok.h5").write_bytes(good[1].read_bytes())
    (shelf_dir / ".hidden.h5").write_bytes(good[1].read_bytes())
    (shelf_dir / ".partial-dir" / "inside.h5").write_bytes(good[1].read_bytes())
    forged = shelf_dir / "forged.h5"
    forged.write_bytes(good[1].read_bytes())
    with h5py.File(forged, "r+") as f:  # a step attribute stored as an array
        f["steps/0001"].attrs["frequency_hz"] = np.array([1.0, 2.0])
    (shelf_dir / "zero.h5").symlink_to("/dev/zero")
    os.mkfifo(shelf_dir / "pipe.h5")  # no writer: a plain open would hang
    busy = shelf_dir / "busy.h5"
    busy.write_bytes(good[1].read_bytes())
    out = tmp_path / "out"
    with open(busy, "rb") as held:
        fcntl.flock(held, fcntl.LOCK_EX)  # what a sweep writing it holds
        code = main(["refit", str(shelf_dir), "--out", str(out), "--workers", "2"])
    stdout = capsys.readouterr().out
    assert code == 1  # some failed
    with (out / "summary.csv").open() as fh:
        table = {Path(r["path"]).name: r for r in csv.DictReader(fh)}
    assert sorted(table) == ["busy.h5", "forged.h5", "ok.h5", "pipe.h5", "zero.h5"]
    assert table["ok.h5"]["status"] == "ok"
    assert table["busy.h5"]["status"] == "skipped"
    assert table["busy.h5"]["error"] == BEING_WRITTEN and table["busy.h5"]["result_dir"] == ""
    for name in ("forged.h5", "pipe.h5", "zero.h5"):
        assert table[name]["status"] == "failed" and "\n" not in table[name]["error"]
    assert "not a regular file" in table["pipe.h5"]["error"]
    assert "not a regular file" in table["zero.h5"]["error"]
    assert "frequency_hz" in table["forged.h5"]["error"]
    assert "1 fitted, 0 skipped (already done), 1 being written, 3 failed" in stdout
    assert "skipped: " in stdout and "being written" in stdout


def test_refit_one_turns_any_exception_into_a_row(shelf, tmp_path, monkeypatch):
    refit_module = sys.modules["sysid_jms.batch.refit"]  # the package's `refit` is the function
    _, good = shelf

    def broken(path):
        raise TypeError("unsupported operand type(s) for +: 'int' and\nan array")

    monkeypatch.setattr(refit_module, "read_info", broken)
    row = refit_one(str(good[0]), str(tmp_path), {**FitSettings().to_dict()}, False)
    assert row.status == "failed"
    assert row.error == "TypeError: unsupported operand type(s) for +: 'int' and an array"
    # a task that raises (or a result that cannot travel back) is a row too
    rows = refit(good[:2], tmp_path / "o", workers=1, task=_raising_task)
    assert [r.status for r in rows] == ["failed", "failed"]
    assert rows[0].error == "RuntimeError: boom in good0.h5"
    assert (tmp_path / "o" / "summary.csv").is_file()


def test_result_folders_and_summary_are_published_never_followed(shelf, tmp_path):
    _, good = shelf
    out = tmp_path / "out"
    out.mkdir()
    victim = tmp_path / "victim.csv"
    victim.write_text("keep me")
    (out / "summary.csv").symlink_to(victim)  # replaced (rewritten by design), never followed
    (first,) = refit(good[:1], out, workers=1)
    assert first.status == "ok" and victim.read_text() == "keep me"
    assert (out / "summary.csv").is_file() and not (out / "summary.csv").is_symlink()
    folder = Path(first.result_dir)
    old_inode = folder.stat().st_ino
    # a stale result (its FIT.json damaged) is refitted, the old folder moved aside first
    (folder / "FIT.json").unlink()
    (folder / "FIT.json").write_text("{ not json")
    (again,) = refit(good[:1], out, workers=1)
    assert again.status == "ok" and folder.stat().st_ino != old_inode
    assert again.values == first.values
    assert FitResult.read_json(folder / "FIT.json").statistics.chi2 == first.values["chi2"]
    assert sorted(p.name for p in out.iterdir()) == [folder.name, "summary.csv"]  # no leftovers


def _quick_task(archive, out, settings, force):
    """A task that succeeds at once (the Dask tests are about waiting, not fitting)."""
    return RefitRow(archive, "ok", "", "", {})


def _dummy_shelf(root, n):
    root.mkdir()
    for i in range(n):
        (root / f"a{i}.h5").write_text("never opened by the quick task")
    return root


def test_dask_a_cluster_without_workers_fails_the_rows_after_the_worker_timeout(tmp_path):
    distributed = pytest.importorskip("distributed")
    shelf_dir = _dummy_shelf(tmp_path / "in", 3)
    with distributed.LocalCluster(n_workers=0, processes=False, dashboard_address=None) as cluster:
        rows = refit(
            [shelf_dir],
            tmp_path / "out",
            scheduler=cluster.scheduler_address,
            task=_quick_task,
            worker_timeout_s=0.5,
        )
    assert [r.status for r in rows] == ["failed"] * 3
    assert {r.error for r in rows} == {"no Dask worker for 0.5 s; not fitted"}
    assert (tmp_path / "out" / "summary.csv").is_file()


def test_dask_workers_that_all_leave_mid_batch_do_not_hang_it(tmp_path):
    distributed = pytest.importorskip("distributed")
    shelf_dir = _dummy_shelf(tmp_path / "in", 6)
    with distributed.LocalCluster(
        n_workers=1, threads_per_worker=1, processes=False, dashboard_address=None
    ) as cluster:
        seen = []

        def first_done_then_no_workers(row):
            seen.append(row)
            if len(seen) == 1:
                cluster.scale(0)

        rows = refit(
            [shelf_dir],
            tmp_path / "out",
            scheduler=cluster.scheduler_address,
            task=_slow_task,
            worker_timeout_s=0.5,
            on_done=first_done_then_no_workers,
        )
    statuses = [r.status for r in rows]
    assert statuses.count("ok") >= 1 and statuses.count("failed") >= 1
    assert set(statuses) == {"ok", "failed"} and len(seen) == 6
    assert {r.error for r in rows if r.status == "failed"} == {
        "no Dask worker for 0.5 s; not fitted"
    }


def _slow_task(archive, out, settings, force):
    import time

    time.sleep(0.3)
    return _quick_task(archive, out, settings, force)


@pytest.mark.parametrize(
    ("address", "needle"),
    [
        ("tcp://127.0.0.1:1", "cannot reach the Dask scheduler at 'tcp://127.0.0.1:1' within 1 s"),
        ("nonsense", "cannot use the Dask scheduler at 'nonsense': "),
        ("http://host:80", "cannot use the Dask scheduler at 'http://host:80': "),
    ],
)
def test_dask_a_bad_or_unreachable_scheduler_is_one_line(tmp_path, capsys, address, needle):
    pytest.importorskip("distributed")
    shelf_dir = _dummy_shelf(tmp_path / "in", 1)
    argv = ["refit", str(shelf_dir), "--out", str(tmp_path / "o"), "--scheduler", address]
    assert main([*argv, "--connect-timeout", "1"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith(f"error: {needle}")


# -- old results, poison archives, symlink loops ---------------------------------------------


class _Interrupted(BaseException):
    """Stands for Ctrl-C (a KeyboardInterrupt) in a worker."""


@pytest.mark.parametrize("failure", [ValueError("a bug"), MemoryError(), _Interrupted()])
def test_an_old_result_is_put_back_whatever_stops_the_new_one(tmp_path, failure):
    """Red team: only a SysidError put the old folder back; anything else deleted it."""
    from sysid_jms.batch.refit import _publish

    target = tmp_path / "good0-12345678"
    target.mkdir()
    (target / "FIT.json").write_text("the old result")

    def build(folder):
        folder.mkdir()
        (folder / "FIT.json").write_text("half of a new one")
        raise failure

    with pytest.raises(type(failure)):
        _publish(target, {"archive": "x"}, build)
    assert (target / "FIT.json").read_text() == "the old result"
    assert sorted(p.name for p in tmp_path.iterdir()) == [target.name]  # nothing left aside


def _poison(archive, out, settings, force):
    """A task whose worker dies every time it meets a0.h5 (others take a moment)."""
    import time

    if Path(archive).name == "a0.h5":
        os._exit(1)
    time.sleep(1.0)  # the poison kills the shared pool long before this ends
    return _quick_task(archive, out, settings, force)


def test_an_archive_that_always_kills_its_worker_fails_alone(tmp_path, capsys):
    from sysid_jms.batch.refit import WORKER_DIED

    shelf_dir = _dummy_shelf(tmp_path / "in", 3)
    seen = []
    rows = refit([shelf_dir], tmp_path / "out", workers=2, task=_poison, on_done=seen.append)
    assert [(Path(r.path).name, r.status) for r in rows] == [
        ("a0.h5", "failed"),
        ("a1.h5", "ok"),
        ("a2.h5", "ok"),
    ]
    assert rows[0].error == WORKER_DIED and WORKER_DIED.startswith("its worker process died")
    assert sorted(Path(r.path).name for r in seen) == ["a0.h5", "a1.h5", "a2.h5"]  # once each
    with (tmp_path / "out" / "summary.csv").open() as fh:
        assert [r["status"] for r in csv.DictReader(fh)] == ["failed", "ok", "ok"]


def test_a_forged_fit_json_in_a_result_folder_is_refitted_not_copied(shelf, mixed, tmp_path):
    """Red team: a FIT.json of any types, beside a matching job.json, went into summary.csv."""
    _, good = shelf
    out, rows = _done_before(mixed, tmp_path, ("good0.h5",))
    first = rows["good0.h5"]
    fit_json = out / Path(first.result_dir).name / "FIT.json"
    doc = json.loads(fit_json.read_text())
    doc["parameters"]["k_ant"]["value"] = '=HYPERLINK("http://evil")'
    doc["statistics"]["chi2"] = [1, 2, 3]
    fit_json.unlink()
    fit_json.write_text(json.dumps(doc))
    (again,) = refit(good[:1], out, workers=1)
    assert again.status == "ok" and again.values == first.values  # fitted again
    with (out / "summary.csv").open() as fh:
        (row,) = csv.DictReader(fh)
    assert float(row["k_ant [N/m]"]) == first.values["k_ant [N/m]"]
    assert FitResult.read_json(fit_json).statistics.chi2 == first.values["chi2"]


def test_a_symlink_loop_among_the_archives_is_a_failed_row(tmp_path, capsys):
    """Red team: ``ln -s loop.h5 shelf/loop.h5`` made Path.resolve() raise (a traceback)."""
    shelf_dir = tmp_path / "shelf"
    shelf_dir.mkdir()
    (shelf_dir / "loop.h5").symlink_to("loop.h5")
    (shelf_dir / "notes.h5").write_text("not an archive")
    out = tmp_path / "out"
    for argv in (["refit", str(shelf_dir)], ["refit", str(shelf_dir / "loop.h5")]):
        assert main([*argv, "--out", str(out), "--workers", "1"]) == 1
        captured = capsys.readouterr()
        assert "Traceback" not in captured.err and "error" not in captured.err
        with (out / "summary.csv").open() as fh:
            table = {Path(r["path"]).name: r for r in csv.DictReader(fh)}
        assert table["loop.h5"]["status"] == "failed"
        assert "Too many levels of symbolic links" in table["loop.h5"]["error"]
