"""Live faults over a forged LSL stream, through the CLI: every fault stops the sweep safely.

The rig is tests/fake_lsl.py: pylsl's names over a virtual clock, with a
scripted rig whose measurement stream the tests forge. The real LslRig,
record_sweep and CLI code run unchanged. For each forged stream the outcome
is exit 0 with a sound archive, or exit 3 with one `error:` line, the rig told
to hold still, the command ramped to zero, and the cause in the archive.
"""

from __future__ import annotations

import math
import sys

import h5py
import numpy as np
import pytest
from fake_lsl import FakeLsl, Script
from helpers import bounded
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from sysid_jms.archive import read_info
from sysid_jms.cli import EXIT_INTERRUPTED, EXIT_TIMING, main
from sysid_jms.excitation import build_sequence, parse_protocol

PROTOCOL = """
name = "fake"
sample_rate_hz = 1000.0
alpha = 1.5
pretension_n = 40.0

[frequencies]
spacing = "list"
values_hz = [5.0, 12.0]

[timing]
settle_cycles = 2
settle_min_s = 0.1
settle_auto = false
measure_cycles = 3
measure_min_s = 0.3
ramp_s = 0.05

[amplitude]
mode = "command"
command_mps = 0.05

[limits]
max_tension_n = 100.0
min_tension_n = 5.0
max_velocity_mps = 0.3
max_displacement_m = 0.02

[rig]
kind = "lsl"
name = "fake"
"""
SEQ = build_sequence(parse_protocol(PROTOCOL))
# a shorter sweep for the fuzz test: two steps of about half a second
FUZZ_PROTOCOL = PROTOCOL.replace("[5.0, 12.0]", "[10.0, 20.0]").replace(
    "measure_min_s = 0.3", "measure_min_s = 0.2"
)
STEP0 = SEQ.steps[0].n_samples  # 1400 samples


def sweep(tmp_path, script, monkeypatch, capsys, name="run", text=PROTOCOL):
    fake = FakeLsl(script)
    monkeypatch.setitem(sys.modules, "pylsl", fake)
    protocol = tmp_path / "p.toml"
    protocol.write_text(text)
    out = tmp_path / f"{name}.h5"
    with bounded(60):  # virtual time: a loop that never ends would hang here
        code = main(["sweep", str(protocol), "--out", str(out)])
    err = capsys.readouterr().err
    lines = [line for line in err.splitlines() if line.startswith("error:")]
    return code, lines, out, fake


def ramp_after_stop(fake):
    """The commands after the abort marker: a ramp to zero; and nothing but it after a stop."""
    kinds = [e[0] for e in fake.events]
    at = next(i for i, e in enumerate(fake.events) if e[0] == "marker" and e[1].startswith("abort"))
    after = fake.events[at + 1 :]
    assert not any(e[0] == "marker" and e[1].startswith("step_start") for e in after)
    ramp = np.array([e[2] for e in after if e[0] == "command"])
    indices = [e[1] for e in after if e[0] == "command"]
    assert indices == list(range(indices[0], indices[0] + len(indices)))  # one unbroken ramp
    # it ends at rest (its last sample is two ramp steps, 2 A / n, from zero) and never exceeds
    # the step's amplitude A
    assert abs(ramp[-1]) <= 2.5 * 0.05 / ramp.size and np.max(np.abs(ramp)) <= 0.05 * (1 + 1e-9)
    assert "command" in kinds[:at] or indices[0] == 0
    return at


def abort_group(out):
    with h5py.File(out, "r") as f:
        g = f["abort"]
        return dict(g.attrs), g["tension_n"][()]


def test_a_clean_stream_records_every_step(tmp_path, monkeypatch, capsys):
    code, lines, out, fake = sweep(tmp_path, Script(), monkeypatch, capsys)
    assert code == 0 and not lines
    info = read_info(out)
    assert info.complete and len(info.steps) == 2
    with h5py.File(out, "r") as f:
        for step in ("0000", "0001"):
            a = f[f"steps/{step}"].attrs
            assert a["rig_samples_dropped"] == 0 and a["rig_samples_late"] == 0
            assert a["rig_index_mismatch"] == 0 and a["rig_samples_duplicate"] == 0
        assert f["steps/0000"].attrs["rig_samples_received"] == STEP0
        tension = f["steps/0000/tension_n"][()]
    u = SEQ.command(0, STEP0)
    np.testing.assert_allclose(tension, 40.0 + 100.0 * u)  # every sample in its slot


def test_one_nan_then_500_n_stops_at_the_nan(tmp_path, monkeypatch, capsys):
    # the red team's case: a NaN at sample 500, then 500 N (limit 100 N) from sample 1000
    script = Script(nan={500: 0}, tension={k: 500.0 for k in range(1000, 2000)})
    code, lines, out, fake = sweep(tmp_path, script, monkeypatch, capsys)
    assert code == 3 and len(lines) == 1 and "rig fault" in lines[0] and "non-finite" in lines[0]
    info = read_info(out)
    assert not info.complete and len(info.steps) == 0  # step 0 is never marked completed
    attrs, tension = abort_group(out)
    assert attrs["kind"] == "fault" and "non-finite tension_n" in attrs["reason"]
    assert not np.any(tension > 100.0)  # no 500 N sample was ever commanded into
    ramp_after_stop(fake)
    assert max(g for _, g, _ in fake.commands) < 1000 + 300  # stopped long before sample 1000


def test_one_missing_sample_does_not_switch_the_limit_off(tmp_path, monkeypatch, capsys):
    script = Script(drop={500}, tension={k: 500.0 for k in range(1000, 2000)})
    code, lines, out, fake = sweep(tmp_path, script, monkeypatch, capsys)
    assert code == 3 and len(lines) == 1 and "above max_tension_n 100 N" in lines[0]
    attrs, _ = abort_group(out)
    assert attrs["kind"] == "limit" and attrs["abort_index"] == 1000
    ramp_after_stop(fake)


@pytest.mark.parametrize(
    "script, why",
    [
        (Script(nan={k: 0 for k in range(0, 4000)}), "non-finite tension_n"),
        (Script(stamp_shift={300: -0.2}), "ran backwards"),
        (Script(garbage={300: [[40.0, 0.0, 300.0]] * 2000}), "flood"),
        (Script(garbage={300: [[40.0, 0.0]]}), "ragged"),
        (Script(garbage={300: [["40", "0", "300"]]}), "not numbers"),
        (Script(silence_from=700), "consecutive samples"),
        (Script(delay={0: 2.5}), "consecutive samples"),  # a loaded machine: 2.5 s behind
        (Script(drop=set(range(100, 1400, 30))), "measurements missing"),  # 44 of 1400: 3 %
        (Script(lost_from=600), "was lost"),
    ],
)
def test_streams_that_cannot_be_checked_stop_the_sweep(tmp_path, monkeypatch, capsys, script, why):
    code, lines, out, fake = sweep(tmp_path, script, monkeypatch, capsys)
    assert code == 3 and len(lines) == 1 and "rig fault" in lines[0] and why in lines[0]
    info = read_info(out)
    assert not info.complete and info.abort_reason and why in info.abort_reason
    attrs, _ = abort_group(out)
    assert attrs["kind"] == "fault"
    ramp_after_stop(fake)


@pytest.mark.parametrize(
    "script, why",
    [
        (Script(channels=1), "has 1 channel(s)"),
        (Script(channels=2), "has 2 channel(s)"),
        (Script(channel_format="string"), "carries no numbers"),
        (Script(rate_factor=0.5), "runs at 500"),
    ],
)
def test_a_stream_of_the_wrong_form_is_refused_before_anything_moves(
    tmp_path, monkeypatch, capsys, script, why
):
    code, lines, out, fake = sweep(tmp_path, script, monkeypatch, capsys)
    assert code == 3 and len(lines) == 1 and why in lines[0] and "nothing was commanded" in lines[0]
    assert fake.commands == [] and not out.exists()


def test_a_malformed_chunk_during_the_ramp_down_still_records_the_stop(
    tmp_path, monkeypatch, capsys
):
    # a limit at sample 500, then (while the command ramps down) a chunk with one stamp too many
    script = Script(tension={500: 500.0}, extra_stamp=set(range(700, 1400)))
    code, lines, out, fake = sweep(tmp_path, script, monkeypatch, capsys)
    assert code == 3 and len(lines) == 1 and "above max_tension_n" in lines[0]
    info = read_info(out)
    assert info.abort_kind == "limit" and "above max_tension_n" in info.abort_reason
    ramp_after_stop(fake)


def test_other_stream_errors_are_faults_that_are_recorded(tmp_path, monkeypatch, capsys):
    code, lines, out, fake = sweep(tmp_path, Script(error_from=600), monkeypatch, capsys)
    assert code == 3 and len(lines) == 1 and "failed (an internal error in liblsl)" in lines[0]
    assert read_info(out).abort_kind == "fault"
    ramp_after_stop(fake)


def test_a_marker_stream_that_fails_is_a_fault_before_the_step_moves(tmp_path, monkeypatch, capsys):
    code, lines, out, fake = sweep(tmp_path, Script(markers_fail=True), monkeypatch, capsys)
    assert code == 3 and len(lines) == 1 and "marker stream fake_markers failed" in lines[0]
    assert read_info(out).abort_kind == "fault"
    assert all(u == 0.0 for _, _, u in fake.commands)  # only the (zero) ramp was ever sent


def test_a_failed_push_is_a_fault_and_the_ramp_starts_where_the_rig_stopped_hearing(
    tmp_path, monkeypatch, capsys
):
    code, lines, out, fake = sweep(tmp_path, Script(push_error_at=900), monkeypatch, capsys)
    assert code == 3 and len(lines) == 1 and "command stream fake_command failed" in lines[0]
    at = ramp_after_stop(fake)
    ramp = [e[1] for e in fake.events[at + 1 :] if e[0] == "command"]
    sent = [e[1] for e in fake.events[:at] if e[0] == "command"]
    # the ramp follows on from the last sample the rig received, not from the lost chunk
    assert ramp[0] == sent[-1] + 1 == fake.failed_push


def test_a_stop_the_disk_cannot_record_is_still_reported_as_a_stop(tmp_path, monkeypatch, capsys):
    from sysid_jms.archive import ArchiveWriter
    from sysid_jms.exceptions import ArchiveError

    def full(self, step, recording):
        raise ArchiveError("cannot write archive 'x': No space left on device")

    monkeypatch.setattr(ArchiveWriter, "write_abort", full)
    code, lines, out, fake = sweep(tmp_path, Script(tension={500: 500.0}), monkeypatch, capsys)
    assert code == 3 and len(lines) == 1
    assert "above max_tension_n" in lines[0] and "could not record the cause" in lines[0]
    ramp_after_stop(fake)


def test_ctrl_c_during_a_step_still_ramps_the_command_down(tmp_path, monkeypatch):
    from sysid_jms.acquisition.lsl import LslRig
    from sysid_jms.archive import record_sweep

    fake = FakeLsl(Script(interrupt_from=600))
    with LslRig("fake", pylsl=fake) as rig, pytest.raises(KeyboardInterrupt):
        record_sweep(parse_protocol(PROTOCOL), tmp_path / "x.h5", rig=rig)
    assert any(text.startswith("abort interrupted") for _, text in fake.markers)
    ramp_after_stop(fake)
    assert read_info(tmp_path / "x.h5").steps == ()  # the cut step is not kept


def live_sweep(tmp_path, script, monkeypatch, capsys, *extra):
    """Run ``sweep`` on a forged stream; return the exit code, stdout, stderr and the fake."""
    fake = FakeLsl(script)
    monkeypatch.setitem(sys.modules, "pylsl", fake)
    protocol = tmp_path / "p.toml"
    protocol.write_text(PROTOCOL)
    with bounded(60):
        code = main(["sweep", str(protocol), "--out", str(tmp_path / "run.h5"), *extra])
    return (code, *capsys.readouterr(), fake)


def test_ctrl_c_says_what_was_kept_and_resume_finishes(tmp_path, monkeypatch, capsys):
    # Ctrl-C in the second step: the first is kept, the one under way dropped, the rig stopped
    code, _, err, fake = live_sweep(
        tmp_path, Script(interrupt_from=STEP0 + 300), monkeypatch, capsys
    )
    out = tmp_path / "run.h5"
    assert code == EXIT_INTERRUPTED == 130
    assert err.strip().splitlines() == [
        f"interrupted: {out} keeps 1 of 2 steps (the step under way was dropped); "
        "run the same command with --resume to continue"
    ]
    assert any(text.startswith("abort interrupted") for _, text in fake.markers)
    assert len(read_info(out).steps) == 1 and not read_info(out).complete
    code, _, err, _ = live_sweep(tmp_path, Script(), monkeypatch, capsys, "--resume")
    assert code == 0 and read_info(out).complete and len(read_info(out).steps) == 2


def test_a_sweep_complete_with_dropped_samples_says_so_and_exits_4(tmp_path, monkeypatch, capsys):
    script = Script(drop={500, 501, 502})  # 3 of 1400: within the 1 % tolerance
    code, stdout, err, _ = live_sweep(tmp_path, script, monkeypatch, capsys)
    out = tmp_path / "run.h5"
    assert code == EXIT_TIMING == 4 and "error" not in err
    assert read_info(out).complete and read_info(out).steps[0].flags == ("dropped",)
    last = stdout.strip().splitlines()[-1]
    assert last.startswith("timing: 3 samples dropped and 0 late") and "in 1 of 2 steps" in last


finite_tension = st.floats(-1e4, 1e4, allow_nan=False)
bad_value = st.one_of(finite_tension, st.sampled_from([math.nan, math.inf, 1e300, 100.01, 4.99]))
sample = st.integers(0, 1200)  # the fuzz sweep has about 1000 samples


@st.composite
def scripts(draw):
    pick = draw(
        st.sets(
            st.sampled_from(
                ["nan", "tension", "drop", "delay", "stamp", "repeat", "garbage", "silence", "lost"]
            ),
            max_size=3,
        )
    )
    s = Script(latency_s=draw(st.floats(0.0, 0.4)))
    if "nan" in pick:
        s.nan = draw(st.dictionaries(sample, st.integers(0, 3), max_size=3))
    if "tension" in pick:
        s.tension = draw(st.dictionaries(sample, bad_value, max_size=3))
    if "drop" in pick:
        start, length = draw(sample), draw(st.integers(1, 40))
        s.drop = set(range(start, start + length))
    if "delay" in pick:
        s.delay = draw(st.dictionaries(sample, st.floats(0.0, 3.0), max_size=2))
    if "stamp" in pick:
        s.stamp_shift = draw(st.dictionaries(sample, st.floats(-1.0, 1.0), max_size=2))
    if "repeat" in pick:
        s.repeat = draw(st.dictionaries(sample, st.integers(1, 200), max_size=2))
    if "garbage" in pick:
        junk = st.one_of(
            st.lists(st.lists(bad_value, min_size=0, max_size=5), max_size=50),
            st.just([["a", "b", "c"]]),
            st.just("text"),
            st.just(None),
        )
        s.garbage = draw(st.dictionaries(sample, junk, max_size=2))
    if "silence" in pick:
        s.silence_from = draw(sample)
    if "lost" in pick:
        s.lost_from = draw(sample)
    return s


@pytest.mark.slow
@settings(max_examples=40, suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(script=scripts())
def test_fuzz_forged_rig_streams_end_in_a_sound_archive_or_a_safe_stop(
    tmp_path_factory, monkeypatch, capsys, script
):
    tmp = tmp_path_factory.mktemp("fuzz")
    code, lines, out, fake = sweep(tmp, script, monkeypatch, capsys, text=FUZZ_PROTOCOL)
    assert code in (0, 3, EXIT_TIMING)
    info = read_info(out)
    limits = SEQ.protocol.limits
    with h5py.File(out, "r") as f:
        for s in info.steps:  # every completed step is sound, whatever the stream did
            tension = f[f"steps/{s.index:04d}/tension_n"][()]
            got = tension[~np.isnan(tension)]
            assert np.all((got >= limits.min_tension_n) & (got <= limits.max_tension_n))
            assert np.isnan(tension).sum() <= 0.01 * tension.size
    if code in (0, EXIT_TIMING):
        assert not lines and info.complete
        # a complete sweep exits 4 exactly when a step has dropped or late samples
        flagged = any({"dropped", "late"} & set(s.flags) for s in info.steps)
        assert flagged == (code == EXIT_TIMING)
    else:
        assert len(lines) == 1 and not info.complete and info.abort_reason
        ramp_after_stop(fake)
    # a delivered sample over a limit, NaN or unreadable always ended in a stop right there
    for i, event in enumerate(fake.events):
        if event[0] != "deliver":
            continue
        try:
            rows = np.asarray(event[1], dtype=float)
            bad = rows.ndim != 2 or rows.shape[1] != 3 or not np.all(np.isfinite(rows))
            bad = bad or bool(np.any((rows[:, 0] > 100.0) | (rows[:, 0] < 5.0)))
        except (ValueError, TypeError):
            bad = True
        if bad:
            assert code == 3
            later = fake.events[i + 1 :]
            commands_before_abort = []
            for e in later:
                if e[0] == "marker" and e[1].startswith("abort"):
                    break
                if e[0] == "command":
                    commands_before_abort.append(e)
            assert commands_before_abort == []
            break
