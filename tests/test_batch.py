"""The main job, reports, and batch re-fitting (local workers and a real Dask LocalCluster)."""

from __future__ import annotations

import csv
import json
import os
import re
from pathlib import Path

import h5py
import numpy as np
import pytest
from helpers import PROTOCOLS

from sysid_jms.acquisition import SimulatedRig
from sysid_jms.archive import record_sweep
from sysid_jms.batch import SUMMARY_COLUMNS, refit, refit_one
from sysid_jms.cli import main
from sysid_jms.excitation import parse_protocol
from sysid_jms.fit import FitResult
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
    assert 0.7 < fit.statistics["redchi"] < 1.4
    truth = SimulatedRig().specimen
    for name in ("k_ag", "k_ant", "k_theta", "m_el", "c_el", "tau"):
        p = fit.parameters[name]
        assert abs(p["value"] - getattr(truth, name)) < 5 * p["stderr"], name
    inputs = fit.provenance["inputs"]
    assert {i["protocol_name"] for i in inputs} == {"elbow_fe_dedicated", "elbow_fe_decoupled"}
    assert all(re.fullmatch(r"[0-9a-f]{64}", i["sha256"]) for i in inputs)


def test_run_refuses_a_folder_that_holds_something(run_dir, capsys):
    before = sorted(p.name for p in run_dir.iterdir())
    assert main(["run", str(PROTOCOLS / "smoke.toml"), "--out", str(run_dir)]) == 2
    assert "not empty" in capsys.readouterr().err
    assert sorted(p.name for p in run_dir.iterdir()) == before


def test_report_html_is_self_contained_and_complete(run_dir):
    page = (run_dir / "report.html").read_text()
    assert page.startswith("<!DOCTYPE html>")
    assert not re.search(r"""(src|href)=["']https?://""", page)  # nothing from the network
    images = re.findall(r'<img alt="([^"]*)" src="data:image/png;base64,([A-Za-z0-9+/=]+)"', page)
    assert len(images) == 4 + 1 + 1  # Bode per dataset, residuals, families
    assert all(len(data) > 10_000 for _, data in images)
    for caption in ("Parameters", "Poles and zeros", "Data quality per step", "Provenance"):
        assert f"<caption>{caption}" in page
    assert "Recommended decoupling gain" in page
    assert "fitted exact" in page and "nominal - measured" in page
    assert "k_theta" in page and "sha256" in page and "sample_rate_hz = 5000.0" in page
    # one row per step and output in the quality table
    quality = page.split("<caption>Data quality per step</caption>")[1].split("</table>")[0]
    assert quality.count("<tr>") == 1 + 4 * 24


def test_report_pdf_has_the_same_content(run_dir, tmp_path, capsys):
    out = tmp_path / "report.pdf"
    assert main(["report", str(run_dir), "--out", str(out)]) == 0
    data = out.read_bytes()
    assert (
        data.startswith(b"%PDF") and data.count(b"/Type /Page\n") + data.count(b"/Type /Page ") >= 8
    )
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


def test_refit_mixed_folder_fails_bad_files_with_reasons(shelf, tmp_path):
    root, good = shelf
    out = tmp_path / "out"
    rows = rows_by_name(refit([root], out, workers=2))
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
    for r in ok:
        folder = Path(r["result_dir"])
        assert sorted(p.name for p in folder.iterdir()) == ["FIT.json", "frf.csv", "job.json"]
    assert not list(out.glob(".*partial"))


def test_refit_is_idempotent_and_force_refits(shelf, tmp_path, capsys):
    root, good = shelf
    out = tmp_path / "out"
    first = rows_by_name(refit(good, out, workers=1))
    stamp = {n: os.stat(Path(r.result_dir) / "FIT.json").st_mtime_ns for n, r in first.items()}
    again = rows_by_name(refit(good, out, workers=1))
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
    assert main(["refit", str(root), "--out", str(tmp_path / "o2")]) == 1  # some failed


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
    rows = rows_by_name(refit(good, out, workers=2, task=_die_once))
    assert {r.status for r in rows.values()} == {"ok"}
    assert sorted(p.name for p in out.iterdir() if p.is_dir()) == sorted(
        Path(r.result_dir).name for r in rows.values()
    )


def test_dask_local_cluster_gives_the_local_results(shelf, tmp_path):
    distributed = pytest.importorskip("distributed")
    _, good = shelf
    local = rows_by_name(refit(good, tmp_path / "local", workers=2))
    with distributed.LocalCluster(
        n_workers=2, threads_per_worker=1, processes=True, dashboard_address=None
    ) as cluster:
        remote = rows_by_name(refit(good, tmp_path / "dask", scheduler=cluster.scheduler_address))
        assert {r.status for r in remote.values()} == {"ok"}
        for name in local:
            for key, value in local[name].values.items():
                if isinstance(value, float):
                    assert remote[name].values[key] == pytest.approx(value, rel=1e-9), key
                else:
                    assert remote[name].values[key] == value, key
        # a worker that dies mid-task: the task runs again elsewhere, once
        crashed = rows_by_name(
            refit(good, tmp_path / "crash", scheduler=cluster.scheduler_address, task=_die_once)
        )
        assert {r.status for r in crashed.values()} == {"ok"}
        dirs = [p for p in (tmp_path / "crash").iterdir() if p.is_dir()]
        assert len(dirs) == 3


def test_write_report_from_fit_json_files(run_dir, tmp_path):
    out = write_report([run_dir / "FIT.json", run_dir / "FIT.json"], tmp_path / "two.html")
    page = out.read_text()
    assert page.count("<caption>Parameters</caption>") == 2
    data = json.loads((run_dir / "FIT.json").read_text())
    assert np.isfinite(data["statistics"]["redchi"])
