"""The main job and its report; run --resume after kill -9 or Ctrl-C.

Batch re-fitting is tests/test_batch_refit.py.
"""

from __future__ import annotations

import contextlib
import os
import re
import signal
import sys
import time
from pathlib import Path

import numpy as np
import pytest
from batch_common import SHORT
from browser import CHROMIUM, layout
from helpers import PROTOCOLS, empty_report_figures

from sysid_jms.acquisition import SimulatedRig
from sysid_jms.archive import iter_steps, read_info, record_sweep
from sysid_jms.batch import identify
from sysid_jms.cli import main
from sysid_jms.exceptions import ArchiveError
from sysid_jms.excitation import load_protocol
from sysid_jms.fit import FitResult
from sysid_jms.report import write_report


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


@pytest.mark.skipif(CHROMIUM is None, reason="no chromium (.ci/run installs it)")
def test_the_report_in_a_browser_shows_its_verdict_and_figures_with_nothing_overlapping(
    run_dir, tmp_path
):
    """The main job's report laid out in Chromium (tests/browser.py).

    That the check can fail is shown in tests/test_report.py.
    """
    got = layout((run_dir / "report.html").read_text(), tmp_path)
    assert got["problems"] == []
    # tension, position, residuals, family, SNR, the worst steps' traces
    assert got["boxes"] == 1 and got["figures"] == 6


def test_report_command_writes_once_and_needs_a_fit(run_dir, tmp_path, capsys, monkeypatch):
    """The PDF itself is looked at in tests/test_report.py (and test_fit_json's odd fit)."""
    empty_report_figures(monkeypatch)
    out = tmp_path / "report.html"
    assert main(["report", str(run_dir), "--out", str(out), "--db"]) == 0
    assert out.read_text().startswith("<!DOCTYPE html>")
    assert main(["report", str(run_dir), "--out", str(out)]) == 2  # never overwrites
    assert "already exists" in capsys.readouterr().err
    assert main(["report", str(tmp_path), "--out", str(tmp_path / "x.html")]) == 2


def test_write_report_from_fit_json_files(run_dir, tmp_path, monkeypatch):
    empty_report_figures(monkeypatch)
    out = write_report([run_dir / "FIT.json", run_dir / "FIT.json"], tmp_path / "two.html")
    page = out.read_text()
    assert page.count("<caption>Parameters</caption>") == 2
    assert "<caption>The fits side by side" in page  # and a comparison of the two
    assert "<h2>Fit: elbow</h2>" in page and "<h2>Fit: elbow (2)</h2>" in page


# -- run --resume after kill -9 ---------------------------------------------------------------

#: Plays the run's sweeps on a simulated rig slowed to a few times real time, printing
#: each completed step, so that the test can kill it in the middle of a sweep.
_SLOW_RUN = """
import sysid_jms.batch.pipeline as pipeline
from sysid_jms.acquisition import open_rig

out, seed, speed, *protocols = ARGS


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


def _killed_run(forker, tmp_path, protocols, seed, kill_after):
    """Start a slow run, kill -9 it once it printed the lines ``kill_after``; return its folder.

    The run is a child of the prepared interpreter (``forker``, tests/forker.py),
    printing each sweep and step to its log as it goes.
    """
    out = tmp_path / "killed"
    pid = forker.start([out, seed, 4, *protocols], code=_SLOW_RUN)
    lines = []
    try:
        deadline = time.monotonic() + 120
        while time.monotonic() < deadline and not forker.ended():
            said = forker.log.read_text() if forker.log.exists() else ""
            lines = [s for s in said.splitlines() if s.startswith(("sweep ", "step "))]
            if lines[-len(kill_after) :] == kill_after:
                break
            time.sleep(0.02)
    finally:
        with contextlib.suppress(ProcessLookupError):
            os.kill(pid, signal.SIGKILL)
        code, log = forker.wait()
    assert code == -signal.SIGKILL, log  # killed mid-run, not after it
    assert lines[-len(kill_after) :] == kill_after, lines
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
    forker, tmp_path, capsys, quick_report
):
    protocols = _resume_protocols(tmp_path)
    out = _killed_run(forker, tmp_path, protocols, 7, ["sweep resume_b", "step 0"])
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
