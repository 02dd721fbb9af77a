"""The main job, reports, and batch re-fitting (local workers and a real Dask LocalCluster)."""

from __future__ import annotations

import csv
import fcntl
import json
import os
import re
import signal
import subprocess
import sys
from pathlib import Path

import h5py
import numpy as np
import pytest
from helpers import PROTOCOLS, empty_report_figures

from sysid_jms.acquisition import SimulatedRig
from sysid_jms.archive import iter_steps, read_info, record_sweep
from sysid_jms.batch import SUMMARY_COLUMNS, RefitRow, identify, refit, refit_one
from sysid_jms.batch.refit import BEING_WRITTEN
from sysid_jms.cli import main
from sysid_jms.exceptions import ArchiveError
from sysid_jms.excitation import load_protocol, parse_protocol
from sysid_jms.fit import FitResult, FitSettings
from sysid_jms.report import write_report

# A short sweep: 12 frequencies, 1 kHz sampling, a few seconds each.
SHORT = (
    (PROTOCOLS / "elbow_fe_decoupled.toml")
    .read_text()
    .replace("sample_rate_hz = 5000.0", "sample_rate_hz = 1000.0")
    .replace("count = 24", "count = 12")
    .replace("measure_cycles = 8", "measure_cycles = 4")
    .replace("measure_min_s = 1.0", "measure_min_s = 0.5")
)


def short_protocol(alpha):
    text = SHORT.replace("alpha = 1.5", f"alpha = {alpha}")
    if alpha == 0:
        text = text.replace('mode = "decoupled"', 'mode = "dedicated"')
    return parse_protocol(text.replace('name = "elbow_fe_decoupled"', f'name = "short_{alpha}"'))


@pytest.fixture(scope="module")
def run_dir(tmp_path_factory):
    """The README's main job on the shipped protocols."""
    out = tmp_path_factory.mktemp("run") / "elbow"
    code = main(
        [
            "run",
            str(PROTOCOLS / "elbow_fe_dedicated.toml"),
            str(PROTOCOLS / "elbow_fe_decoupled.toml"),
            "--out",
            str(out),
        ]
    )
    assert code == 0
    return out


def test_run_writes_archives_frfs_fit_and_report(run_dir):
    names = sorted(p.name for p in run_dir.iterdir())
    assert names == [
        "FIT.json",
        "elbow_fe_decoupled.h5",
        "elbow_fe_dedicated.h5",
        "frf.csv",
        "report.html",
    ]
    fit = FitResult.read_json(run_dir / "FIT.json")
    assert 0.7 < fit.statistics.redchi < 1.4
    truth = SimulatedRig().specimen
    for name in ("k_ag", "k_ant", "k_theta", "m_el", "c_el", "tau"):
        p = fit.parameters[name]
        assert abs(p.value - getattr(truth, name)) < 5 * p.stderr, name
    inputs = fit.provenance["inputs"]
    assert {i["protocol_name"] for i in inputs} == {"elbow_fe_dedicated", "elbow_fe_decoupled"}
    assert all(re.fullmatch(r"[0-9a-f]{64}", i["sha256"]) for i in inputs)


def test_run_refuses_a_folder_that_holds_something(run_dir, capsys, tmp_path):
    before = sorted(p.name for p in run_dir.iterdir())
    assert main(["run", str(PROTOCOLS / "smoke.toml"), "--out", str(run_dir)]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "not empty" in err[0] and "(use --resume to continue" in err[0]
    assert sorted(p.name for p in run_dir.iterdir()) == before
    # resuming a finished run keeps everything and writes nothing
    stamps = {p.name: p.stat().st_mtime_ns for p in run_dir.iterdir()}
    protocols = [str(PROTOCOLS / f"elbow_fe_{m}.toml") for m in ("dedicated", "decoupled")]
    assert main(["run", *protocols, "--out", str(run_dir), "--resume"]) == 0
    assert {p.name: p.stat().st_mtime_ns for p in run_dir.iterdir()} == stamps
    # its last lines are the verdict: the gain, then any warnings
    lines = capsys.readouterr().out.strip().splitlines()
    last = max(i for i, line in enumerate(lines) if line.startswith("verdict: "))
    assert lines[last] == "verdict: ok"
    assert lines[last + 1].startswith("  ideal decoupling gain alpha* = ")
    assert all(line.startswith(("  ", "warning: ")) for line in lines[last + 1 :])
    # ... but not with another seed, or another protocol of the same name
    assert main(["run", *protocols, "--out", str(run_dir), "--resume", "--seed", "5"]) == 2
    assert "recorded with seed 0, not 5" in capsys.readouterr().err
    other = tmp_path / "elbow_fe_dedicated.toml"
    other.write_text(Path(protocols[0]).read_text().replace("count = 24", "count = 23"))
    assert main(["run", str(other), protocols[1], "--out", str(run_dir), "--resume"]) == 2
    assert "another text of protocol 'elbow_fe_dedicated'" in capsys.readouterr().err


def test_report_html_is_self_contained_and_complete(run_dir):
    page = (run_dir / "report.html").read_text()
    assert page.startswith("<!DOCTYPE html>")
    assert not re.search(r"""(src|href)=["']https?://""", page)  # nothing from the network
    images = re.findall(r'<img alt="([^"]*)" src="data:image/png;base64,([A-Za-z0-9+/=]+)"', page)
    # a response per output, residuals, Figs. 6-7, SNR, the worst steps' traces
    assert len(images) == 2 + 1 + 1 + 1 + 1
    assert all(len(data) > 10_000 for _, data in images)
    for caption in (
        "Parameters",
        "Tension control at the fitted parameters",
        "Poles and zeros",
        "Command and response amplitudes per step",
        "Data quality per step",
        "Provenance",
    ):
        assert f"<caption>{caption}" in page
    assert '<section class="verdict ok"><h3>Verdict</h3>' in page
    assert "Recommended decoupling gain: set alpha = " in page
    assert "fitted exact f [Hz]" in page and "fitted − measured [% of measured]" in page
    assert "k_theta" in page and "sha256" in page and "sample_rate_hz = 5000.0" in page
    # one row per step and output in the quality table, one per step in the amplitudes
    quality = page.split("<caption>Data quality per step</caption>")[1].split("</table>")[0]
    assert quality.count("<tr>") == 1 + 4 * 24
    amplitudes = page.split("<caption>Command and response amplitudes")[1].split("</table>")[0]
    assert amplitudes.count("<tr>") == 1 + 2 * 24 and "CAPPED" in amplitudes


def test_report_command_writes_once_and_needs_a_fit(run_dir, tmp_path, capsys, monkeypatch):
    """The PDF itself is looked at in tests/test_report.py (and test_fit_json's odd fit)."""
    empty_report_figures(monkeypatch)
    out = tmp_path / "report.html"
    assert main(["report", str(run_dir), "--out", str(out), "--db"]) == 0
    assert out.read_text().startswith("<!DOCTYPE html>")
    assert main(["report", str(run_dir), "--out", str(out)]) == 2  # never overwrites
    assert "already exists" in capsys.readouterr().err
    assert main(["report", str(tmp_path), "--out", str(tmp_path / "x.html")]) == 2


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


def test_refit_is_idempotent_and_force_refits(shelf, tmp_path, capsys):
    root, good = shelf
    out = tmp_path / "out"
    first = rows_by_name(refit(good[:2], out, workers=2))
    stamp = {n: os.stat(Path(r.result_dir) / "FIT.json").st_mtime_ns for n, r in first.items()}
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


def test_dask_local_cluster_gives_the_local_results(shelf, mixed, tmp_path):
    distributed = pytest.importorskip("distributed")
    _, good = shelf
    _, local = mixed  # the same archives, refitted by local workers
    with distributed.LocalCluster(
        n_workers=2, threads_per_worker=1, processes=True, dashboard_address=None
    ) as cluster:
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


def test_write_report_from_fit_json_files(run_dir, tmp_path, monkeypatch):
    empty_report_figures(monkeypatch)
    out = write_report([run_dir / "FIT.json", run_dir / "FIT.json"], tmp_path / "two.html")
    page = out.read_text()
    assert page.count("<caption>Parameters</caption>") == 2
    assert "<caption>The fits side by side" in page  # and a comparison of the two
    assert "<h2>Fit: elbow</h2>" in page and "<h2>Fit: elbow (2)</h2>" in page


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


# -- run --resume after kill -9 ---------------------------------------------------------------

#: Plays the run's sweeps on a simulated rig slowed to a few times real time, printing
#: each completed step, so that the test can kill it in the middle of a sweep.
_SLOW_RUN = """
import sys

import sysid_jms.batch.pipeline as pipeline
from sysid_jms.acquisition import open_rig

out, seed, speed, *protocols = sys.argv[1:]


def slow_rig(*args, **kwargs):
    return open_rig(*args, **kwargs, speed=float(speed))


pipeline.open_rig = slow_rig
pipeline.identify(
    protocols,
    out,
    seed=int(seed),
    on_sweep=lambda name, first, n: print("sweep", name, flush=True),
    on_step=lambda step, recording: print("step", step.index, flush=True),
)
"""


def _resume_protocols(folder):
    """Two short sweeps (4 steps of about 1.2 s each), dedicated and decoupled."""
    paths = []
    for name, alpha in (("resume_a", 0), ("resume_b", 1.5)):
        text = (
            SHORT.replace("count = 12", "count = 4")
            .replace("alpha = 1.5", f"alpha = {alpha}")
            .replace("settle_auto = true", "settle_auto = false")
            .replace('name = "elbow_fe_decoupled"', f'name = "{name}"')
        )
        if alpha == 0:
            text = text.replace('mode = "decoupled"', 'mode = "dedicated"')
        path = folder / f"{name}.toml"
        path.write_text(text)
        paths.append(path)
    return paths


def _killed_run(tmp_path, protocols, seed, kill_after):
    """Start a slow run, kill -9 it once it printed the lines ``kill_after``; return its folder."""
    out = tmp_path / "killed"
    script = tmp_path / "slow_run.py"
    script.write_text(_SLOW_RUN)
    argv = [sys.executable, str(script), str(out), str(seed), "4", *map(str, protocols)]
    lines = []
    with subprocess.Popen(argv, stdout=subprocess.PIPE, text=True, cwd=tmp_path) as proc:
        try:
            for line in proc.stdout:
                lines.append(line.strip())
                if lines[-len(kill_after) :] == kill_after:
                    proc.send_signal(signal.SIGKILL)
                    break
        finally:
            proc.kill()
            proc.wait(timeout=60)
    assert lines[-len(kill_after) :] == kill_after, lines  # killed mid-run, not after it
    return out


@pytest.fixture
def quick_report(monkeypatch):
    """The run's report, reduced to a stub (the real one is tested above, and takes long)."""
    from sysid_jms._files import write_text

    written = []

    def stub(sources, out, fmt=None):
        written.append(Path(out).name)
        return write_text(out, "<!DOCTYPE html>stub")

    monkeypatch.setattr(sys.modules["sysid_jms.batch.pipeline"], "write_report", stub)
    return written


def _assert_same_as_uninterrupted(out, protocols, seed, tmp_path):
    """Each archive holds the channels an uninterrupted sweep with seed + i records."""
    for i, path in enumerate(protocols):
        archive = out / f"{path.stem}.h5"
        fresh = tmp_path / f"fresh_{path.stem}.h5"
        record_sweep(load_protocol(path), fresh, rig=SimulatedRig(seed=seed + i), seed=seed + i)
        info = read_info(archive)
        assert info.complete and info.seed == seed + i
        resumed, reference = list(iter_steps(archive)), list(iter_steps(fresh))
        assert [s for s, _ in resumed] == [s for s, _ in reference]
        for (_, got), (_, want) in zip(resumed, reference, strict=True):
            assert got.keys() == want.keys()
            for channel in want:
                np.testing.assert_array_equal(got[channel], want[channel], err_msg=channel)


@pytest.mark.slow
def test_a_run_killed_mid_sweep_resumes_to_what_an_uninterrupted_run_records(
    tmp_path, capsys, quick_report
):
    protocols = _resume_protocols(tmp_path)
    out = _killed_run(tmp_path, protocols, 7, ["sweep resume_b", "step 0"])
    assert read_info(out / "resume_a.h5").complete
    assert not read_info(out / "resume_b.h5").complete  # killed in its second step
    assert "FIT.json" not in {p.name for p in out.iterdir()}
    argv = ["run", *map(str, protocols), "--out", str(out)]
    assert main(argv) == 2  # not without --resume
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].endswith("(use --resume to continue a killed run in it)")
    stamp = (out / "resume_a.h5").stat().st_mtime_ns
    assert main([*argv, "--resume"]) == 0  # no --seed: the archives' (7) is used
    assert (out / "resume_a.h5").stat().st_mtime_ns == stamp  # the complete archive is kept
    visible = sorted(p.name for p in out.iterdir() if not p.name.startswith("."))
    assert visible == ["FIT.json", "frf.csv", "report.html", "resume_a.h5", "resume_b.h5"]
    _assert_same_as_uninterrupted(out, protocols, 7, tmp_path)
    assert FitResult.read_json(out / "FIT.json").statistics.n_points > 0


def test_ctrl_c_in_a_run_says_which_archive_keeps_what(tmp_path, monkeypatch, capsys):
    import sysid_jms.batch.pipeline as pipeline

    protocols = _resume_protocols(tmp_path)
    played = pipeline.record_sweep

    def interrupted_in_b(protocol, path, *, on_step, **kwargs):
        def step(step, recording):
            on_step(step, recording)
            if protocol.name == "resume_b" and step.index == 1:
                raise KeyboardInterrupt  # as Ctrl-C does, once two steps of b are on disk

        return played(protocol, path, on_step=step, **kwargs)

    monkeypatch.setattr(pipeline, "record_sweep", interrupted_in_b)
    out = tmp_path / "run"
    assert main(["run", *map(str, protocols), "--out", str(out)]) == 130
    assert capsys.readouterr().err.strip().splitlines() == [
        f"interrupted: {out / 'resume_b.h5'} keeps 2 of 4 steps (the step under way was "
        "dropped); run the same command with --resume to continue"
    ]
    assert (
        read_info(out / "resume_a.h5").complete and len(read_info(out / "resume_b.h5").steps) == 2
    )


class _Crash(Exception):
    """Stands for a crash in the middle of a sweep."""


def test_a_run_stopped_in_its_first_sweep_resumes_and_writes_what_is_missing(
    tmp_path, quick_report
):
    protocols = _resume_protocols(tmp_path)
    out = tmp_path / "run"

    def crash_after_two(step, recording):
        if step.index == 1:
            raise _Crash

    with pytest.raises(_Crash):
        identify(protocols, out, seed=3, on_step=crash_after_two)
    assert sorted(p.name for p in out.iterdir()) == ["resume_a.h5"]
    assert len(read_info(out / "resume_a.h5").steps) == 2
    (out / "resume_b.h5").write_text("not an archive")  # neither an archive nor a stub
    with pytest.raises(ArchiveError, match="resume_b.h5"):
        identify(protocols, out, resume=True)
    assert read_info(out / "resume_a.h5").complete  # resumed before the bad file was met
    assert (out / "resume_b.h5").read_text() == "not an archive"  # and that one is untouched
    (out / "resume_b.h5").write_bytes(b"")  # an empty stub, as a kill at its creation leaves
    phases = []  # resumed, stub replaced, rest written, each phase said as it starts
    outputs = identify(protocols, out, resume=True, on_phase=phases.append)
    assert [p.split(" ")[0] for p in phases] == ["estimating", "fitting", "writing"]
    assert phases[-1] == "writing report.html"
    _assert_same_as_uninterrupted(out, protocols, 3, tmp_path)
    assert quick_report == ["report.html"] and outputs.report.read_text().endswith("stub")
    # only what is missing is written again
    stamps = {p: (out / p).stat().st_mtime_ns for p in ("FIT.json", "frf.csv", "resume_b.h5")}
    (out / "report.html").unlink()
    identify(protocols, out, resume=True, on_phase=phases.append)
    assert quick_report == ["report.html", "report.html"] and phases[3:] == ["writing report.html"]
    assert {p: (out / p).stat().st_mtime_ns for p in stamps} == stamps
    (out / "frf.csv").unlink()
    identify(protocols, out, resume=True)
    assert (out / "frf.csv").is_file() and quick_report == ["report.html"] * 2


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


def test_a_forged_fit_json_in_a_result_folder_is_refitted_not_copied(shelf, tmp_path):
    """Red team: a FIT.json of any types, beside a matching job.json, went into summary.csv."""
    _, good = shelf
    out = tmp_path / "out"
    (first,) = refit(good[:1], out, workers=1)
    fit_json = Path(first.result_dir) / "FIT.json"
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


def test_run_into_a_folder_that_cannot_be_listed_is_one_line(tmp_path, capsys, monkeypatch):
    """Red team: ``any(out.iterdir())`` on an unreadable folder raised PermissionError."""
    out = tmp_path / "locked"
    out.mkdir()

    def unreadable(self):
        raise PermissionError(13, "Permission denied", str(self))

    monkeypatch.setattr(Path, "iterdir", unreadable)  # as chmod 000 does (the tests run as root)
    assert main(["run", str(PROTOCOLS / "smoke.toml"), "--out", str(out)]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert err == [f"error: cannot read {str(out)!r}: Permission denied"]
