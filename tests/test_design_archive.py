"""The design loop's archive: every step and the log written as it goes, kill -9 and resume.

The oracle of the archive is the loop's own in-memory log and FRFs, read back
through the archive's reader (which shares no code with the writer's
bookkeeping), and an uninterrupted run of the same loop: the simulated rig
draws each step from its own stream, so a resumed loop must record the very
same samples and make the very same choices.
"""

from __future__ import annotations

import contextlib
import os
import signal
import time
from pathlib import Path

import h5py
import numpy as np
import pytest

from sysid_jms.acquisition import CHANNELS
from sysid_jms.archive import iter_steps, read_design, read_info
from sysid_jms.batch.design_loop import run_design_loop, simulated_rigs
from sysid_jms.exceptions import ArchiveError
from sysid_jms.excitation import build_sequence, load_protocol
from sysid_jms.fit.design import CandidateSet, StopRule

ROOT = Path(__file__).resolve().parents[1]
PROTOCOL_FILE = ROOT / "protocols" / "elbow_fe_decoupled.toml"
PROTOCOL = load_protocol(PROTOCOL_FILE)
COARSE = [(5.0, 0.0), (12.0, 1.5), (30.0, 0.0), (60.0, 1.5)]
#: A short loop: 4 coarse steps, then designed ones until 23 s of rig time are spent.
LOOP = dict(
    target="lfp",
    rule=StopRule(width=1e-9, budget_s=23.0),
    candidates=CandidateSet((4.0, 8.0, 16.0, 40.0), (1.0,), (0.0, 1.5)),
    coarse=COARSE,
    final_checks=False,
)
SEED = 4


@pytest.fixture(scope="module")
def reference(tmp_path_factory):
    """An uninterrupted loop with its archive."""
    path = tmp_path_factory.mktemp("ref") / "design.h5"
    out = run_design_loop(
        PROTOCOL, rigs=simulated_rigs("elbow_mech", seed=SEED), archive=path, seed=SEED, **LOOP
    )
    return path, out


def test_the_loop_archives_every_step_with_its_alpha_and_its_log(reference):
    path, out = reference
    info = read_info(path)
    assert info.complete and info.seed == SEED and info.n_steps_planned == len(out.steps)
    assert len(out.steps) > len(COARSE)  # designed steps were played too
    fs = info.sample_rate_hz
    for step, got in zip(out.steps, info.steps, strict=True):
        assert got.frequency_hz == step.frequency_hz and got.alpha == step.alpha
        assert got.n_measure / fs == pytest.approx(step.dwell_s)
        assert got.n_samples / fs == pytest.approx(step.step_s)
    assert sum(s.n_samples for s in info.steps) / fs == pytest.approx(out.elapsed_s)
    record = read_design(path)
    assert record.settings["target"] == "lfp" and record.settings["budget_s"] == 23.0
    assert record.settings["stop_reason"] == out.decision.reason == "budget"
    assert record.settings["stop_message"] == out.decision.message
    assert sorted(record.log) == list(range(len(out.steps)))
    for step in out.steps:
        entry = record.log[step.index]
        assert entry["phase"] == step.phase and entry["why"] == step.why
        assert entry["elapsed_s"] == pytest.approx(step.elapsed_s)
        assert entry.get("width") == step.width and entry.get("low") == step.low
        if step.phase == "design":
            assert entry["rate"] > 0 and entry["expected_width"] == step.expected_width
    # the target's interval after each refit is the one the fit gave
    last = out.steps[-1]
    assert last.low < last.value < last.high and last.high - last.low == pytest.approx(last.width)


def test_estimate_gives_a_designed_archive_one_pair_per_alpha_as_the_loop_fitted_them(reference):
    """`estimate`/`fit` on a design archive: each step at its own alpha, never the archive's one.

    The oracle is the loop's own FRFs (its in-memory estimates, per alpha).
    """
    from sysid_jms.frf import estimate_archive

    path, out = reference
    got = estimate_archive(path)
    alphas = sorted({s.alpha for s in out.steps})
    assert sorted({f.alpha for f in got}) == alphas and len(got) == 2 * len(alphas)
    want = {(f.alpha, f.output): f for f in out.frfs}
    for f in got:
        w = want[(f.alpha, f.output)]
        np.testing.assert_allclose(np.sort(f.frequency_hz), np.sort(w.frequency_hz))
        order, worder = np.argsort(f.frequency_hz, kind="stable"), np.argsort(w.frequency_hz)
        np.testing.assert_allclose(f.value[order], w.value[worder], rtol=1e-9)


def test_an_archive_of_a_fixed_sweep_is_no_design_and_an_existing_file_is_refused(
    reference, tmp_path
):
    path, _ = reference
    smoke = ROOT / "data" / "smoke_seed0.h5"
    if smoke.exists():
        assert not read_design(smoke).is_design
    with pytest.raises(ArchiveError, match="already exists"):
        run_design_loop(PROTOCOL, rigs=simulated_rigs("elbow_mech"), archive=path, **LOOP)
    other = dict(LOOP, target="ideal_alpha")
    copy = tmp_path / "copy.h5"
    copy.write_bytes(path.read_bytes())
    with h5py.File(copy, "r+") as f:  # an incomplete archive, as a kill leaves it
        f.attrs["complete"] = False
    with pytest.raises(ArchiveError, match="another design"):
        run_design_loop(
            PROTOCOL, rigs=simulated_rigs("elbow_mech"), archive=copy, resume=True, **other
        )


def _samples(path):
    """Yield (step index, its channels) of every completed step, reading the file once."""
    for info, channels in iter_steps(path):
        yield info.index, channels


CHILD = r"""
import sys
from pathlib import Path
sys.path.insert(0, ARGS[1])
from test_design_archive import LOOP, PROTOCOL, SEED
from sysid_jms.batch.design_loop import run_design_loop, simulated_rigs
fast = simulated_rigs("elbow_mech", seed=SEED, speed=8.0)
slow = simulated_rigs("elbow_mech", seed=SEED, speed=0.5)  # step 5 on: killed while it plays
run_design_loop(PROTOCOL, rigs=lambda k: fast(k) if k < 5 else slow(k),
                archive=Path(ARGS[0]), seed=SEED, **LOOP)
"""


@pytest.mark.slow
def test_kill_9_during_a_design_run_then_resume_keeps_every_step_and_completes(
    forker, reference, tmp_path
):
    """Killed once 5 steps are on disk (the coarse sweep and one designed step), resumed.

    The child (forked from the prepared interpreter, tests/forker.py) plays its
    first 5 steps at 8 times real time and the rest at half real time (a step
    of about 3 s then lasts 6 s), so the kill lands in the refit after step 4
    or in step 5's play, even on a loaded machine. Every step recorded before
    the kill is kept byte for byte, and the resumed loop ends with the
    uninterrupted loop's archive: the same steps, samples, log and stop.
    """
    ref_path, ref = reference
    out = tmp_path / "design.h5"
    pid = forker.start([out, ROOT / "tests"], code=CHILD)
    try:
        deadline = time.monotonic() + 90
        while time.monotonic() < deadline:
            if out.exists() and len(read_info(out).steps) >= 5:
                break
            assert not forker.ended(), forker.log.read_text()
            time.sleep(0.05)
    finally:
        with contextlib.suppress(ProcessLookupError):
            os.kill(pid, signal.SIGKILL)
        code, log = forker.wait()
    assert code == -signal.SIGKILL, log
    killed = read_info(out)
    assert not killed.complete and killed.abort_reason is None
    n_killed = len(killed.steps)
    assert len(COARSE) < n_killed < len(ref.steps)
    before = dict(_samples(out))
    resumed = run_design_loop(
        PROTOCOL,
        rigs=simulated_rigs("elbow_mech", seed=SEED),
        archive=out,
        resume=True,
        seed=SEED,
        **LOOP,
    )
    info = read_info(out)
    assert info.complete and [s.to_dict() for s in info.steps] == [
        s.to_dict() for s in read_info(ref_path).steps
    ]
    after, whole = dict(_samples(out)), dict(_samples(ref_path))
    for index, channels in before.items():  # nothing recorded was lost or rewritten
        for ch in CHANNELS:
            assert np.array_equal(after[index][ch], channels[ch])
    assert sorted(after) == sorted(whole)
    for index, channels in whole.items():
        for ch in CHANNELS:
            assert np.array_equal(after[index][ch], channels[ch])
    assert resumed.steps == ref.steps and resumed.decision == ref.decision
    assert read_design(out).log == read_design(ref_path).log


# -- sysid-jms run with a [design] table ---------------------------------------------------

DESIGN_TABLE = """
[design]
target = "lfp"
budget_s = 20.0
allow_alpha_change = true
alphas = [0.0, 1.5]
coarse_count = 4
candidates = 4
dwell_s = [1.0]
"""


def design_protocol(tmp_path, table=DESIGN_TABLE, name="designed", sample_rate_hz=5000.0):
    text = PROTOCOL_FILE.read_text().replace('name = "elbow_fe_decoupled"', f'name = "{name}"')
    text = text.replace("start_hz = 1.0", "start_hz = 4.0")
    text = text.replace("sample_rate_hz = 5000.0", f"sample_rate_hz = {sample_rate_hz}")
    path = tmp_path / f"{name}.toml"
    path.write_text(text + table)
    return path


@pytest.mark.slow
def test_run_plays_a_design_protocol_resumes_it_and_writes_archive_frf_fit_and_report(
    tmp_path, capsys, monkeypatch
):
    """The whole job on a design protocol: 4 coarse steps, designed ones until 20 s.

    The first run's rig fails to open at step 5 (exit code 3, the 5 steps
    kept, the archive incomplete); ``run --resume`` keeps them byte for byte,
    plays on until the budget and writes the outputs. Sampled at 1 kHz: the
    job's files and its resume do not depend on the rate, and it is a fifth of
    the samples to simulate and estimate.
    """
    from helpers import empty_report_figures

    from sysid_jms.batch import design_run
    from sysid_jms.cli import main
    from sysid_jms.exceptions import RigError
    from sysid_jms.fit import FitResult

    empty_report_figures(monkeypatch)
    real = design_run.open_rig

    def failing(spec, *, override=None, seed=0):
        if seed % 100_000 == 5:
            raise RigError("the rig did not answer")
        return real(spec, override=override, seed=seed)

    protocol = design_protocol(tmp_path, sample_rate_hz=1000.0)
    out = tmp_path / "run"
    monkeypatch.setattr(design_run, "open_rig", failing)
    assert main(["run", str(protocol), "--out", str(out), "--seed", "2"]) == 3
    assert "the rig did not answer" in capsys.readouterr().err
    archive = out / "designed.h5"
    first = read_design(archive)
    assert not first.info.complete and len(first.info.steps) == 5
    assert first.settings["stop_reason"] == "error"
    before = dict(_samples(archive))
    monkeypatch.setattr(design_run, "open_rig", real)
    assert main(["run", str(protocol), "--out", str(out), "--resume"]) == 0
    said = capsys.readouterr()
    assert "report:" in said.out
    assert sorted(p.name for p in out.iterdir()) == [
        "FIT.json",
        "designed.h5",
        "frf.csv",
        "report.html",
    ]
    record = read_design(archive)
    info = record.info
    assert info.complete and info.seed == 2 and record.settings["stop_reason"] == "budget"
    assert len(info.steps) > 5 and [s.to_dict() for s in info.steps[:5]] == [
        s.to_dict() for s in first.info.steps
    ]
    after = dict(_samples(archive))
    for index, channels in before.items():
        for ch in CHANNELS:
            assert np.array_equal(after[index][ch], channels[ch])
    assert {s.alpha for s in info.steps} == {0.0, 1.5}
    assert [record.log[s.index]["phase"] for s in info.steps][:4] == ["coarse"] * 4
    assert sum(s.n_samples for s in info.steps) / info.sample_rate_hz <= 20.0
    result = FitResult.read_json(out / "FIT.json")
    points = sum(d.n_points for d in result.datasets if d.output == "tension")
    assert points == len(info.steps)
    assert "Measurement plan as it unfolded" in (out / "report.html").read_text()
    # a resumed run of a complete folder keeps everything
    stamp = archive.stat().st_mtime_ns
    assert main(["run", str(protocol), "--out", str(out), "--resume"]) == 0
    assert archive.stat().st_mtime_ns == stamp


@pytest.mark.parametrize(
    ("table", "message"),
    [
        ('[design]\ntarget = "lfx"\nwidth = 1e-3\n', "[design].target must be one of"),
        ('[design]\ntarget = "lfp"\n', "[design] needs width, budget_s or both"),
        ('[design]\ntarget = "lfp"\nwidth = -1\n', "[design].width must be > 0"),
        ('[design]\ntarget = "lfp"\nwidth = 1e-3\nalphas = [0.0]\n', "needs allow_alpha_change"),
        (
            '[design]\ntarget = "lfp"\nwidth = 1e-3\nallow_alpha_change = true\n',
            "needs [design].alphas",
        ),
        ('[design]\ntarget = "lfp"\nwidth = 1e-3\nalphas = [0.0, 9.0]\n', "alphas[1] must be"),
        ('[design]\ntarget = "lfp"\nwidth = 1e-3\ndwell = 2\n', "unknown key [design].dwell"),
        ('[design]\ntarget = "lfp"\nwidth = 1e-3\ncoarse_count = 1\n', "coarse_count must be"),
    ],
)
def test_a_bad_design_table_is_one_line_and_exit_2(tmp_path, capsys, table, message):
    from sysid_jms.cli import main

    protocol = design_protocol(tmp_path, table)
    assert main(["run", str(protocol), "--out", str(tmp_path / "run")]) == 2
    err = capsys.readouterr().err.strip()
    assert err.startswith("error: ") and message in err and "\n" not in err
    assert not (tmp_path / "run").exists() or not any((tmp_path / "run").iterdir())


def test_a_design_protocol_runs_alone_and_refuses_an_adaptive_dwell(tmp_path, capsys):
    from sysid_jms.cli import main

    protocol = design_protocol(tmp_path)
    other = ROOT / "protocols" / "elbow_fe_dedicated.toml"
    assert main(["run", str(protocol), str(other), "--out", str(tmp_path / "a")]) == 2
    assert "runs alone" in capsys.readouterr().err
    adaptive = (ROOT / "protocols" / "elbow_fe_decoupled_adaptive.toml").read_text()
    path = tmp_path / "adaptive_design.toml"
    path.write_text(adaptive + DESIGN_TABLE)
    assert main(["run", str(path), "--out", str(tmp_path / "b")]) == 2
    err = capsys.readouterr().err
    assert "remove [timing].target_sigma_rel" in err and err.count("\n") == 1


# -- the plan in the report ----------------------------------------------------------------


def test_the_report_shows_a_designed_runs_plan_step_by_step_and_none_for_a_fixed_sweep(
    reference,
):
    from types import SimpleNamespace

    from sysid_jms.frf import describe_input
    from sysid_jms.report.plan import PLAN_HEADER, plan_blocks

    path, out = reference
    fit = SimpleNamespace(provenance={"inputs": [describe_input(path)]})
    heading, text, table, figure = plan_blocks(fit, None)
    assert heading.text == "Measurement plan as it unfolded"
    used = f"{out.elapsed_s:.1f} s of rig time"
    assert used in text.text and "stopped (budget)" in text.text
    fixed = build_sequence(PROTOCOL).total_duration_s  # the protocol's own sweep
    assert f"against {fixed:.1f} s" in text.text
    assert table.header == PLAN_HEADER and len(table.rows) == len(out.steps)
    for row, step in zip(table.rows, out.steps, strict=True):
        cells = dict(zip(PLAN_HEADER, row, strict=True))
        assert float(cells["frequency [Hz]"]) == pytest.approx(step.frequency_hz, rel=1e-3)
        assert float(cells["alpha"]) == step.alpha and cells["phase"] == step.phase
        assert f"[{step.low:.6g}, {step.high:.6g}]" in cells["target after [95 %]"]
        assert cells["why chosen"].startswith(step.why)
    ax = figure.figure.axes[0]
    assert ax.containers  # the intervals as error bars, one point per refit
    coarse = sum(s.phase == "coarse" for s in out.steps)
    assert len(ax.containers[0].lines[0].get_xdata()) == len(out.steps) - coarse + 1
    example = ROOT / "data" / "elbow_fe_decoupled_example.h5"
    assert (
        plan_blocks(SimpleNamespace(provenance={"inputs": [describe_input(example)]}), None) == []
    )


def test_a_designed_run_on_a_live_rig_is_refused_before_anything_is_written(tmp_path, capsys):
    from sysid_jms.cli import main

    protocol = design_protocol(tmp_path)
    out = tmp_path / "run"
    assert main(["run", str(protocol), "--out", str(out), "--rig", "lsl:jms"]) == 3
    err = capsys.readouterr().err
    assert "simulated rig only" in err and err.count("\n") == 1
    assert not out.exists() or not any(out.iterdir())
