"""Adaptive dwell on the LSL rig: the window grows live, the rule never stalls the command stream.

Two rigs: the rig emulator on loopback (real time, the real stopping rule, through
the CLI), and tests/fake_lsl.py (virtual time, scripted rules and faults). What
is asserted is what the code guarantees (no gaps, order, stop reasons), never
the machine's speed.
"""

from __future__ import annotations

import sys
import threading
import time
import uuid

import h5py
import numpy as np
import pytest
from fake_lsl import FakeLsl, Script
from helpers import PROTOCOLS, bounded
from test_lsl import start_emulator
from test_lsl_faults import PROTOCOL as FIXED_PROTOCOL

from sysid_jms.acquisition.lsl import LslRig
from sysid_jms.acquisition.sim import SPECIMENS
from sysid_jms.archive import read_info, record_sweep
from sysid_jms.cli import main
from sysid_jms.excitation import build_sequence, parse_protocol
from sysid_jms.excitation.sequence import dwell_periods
from sysid_jms.frf import estimate_archive
from sysid_jms.model import frequency_response

#: The smoke protocol on two frequencies, measured on until the position's relative sigma
#: is 0.25 %, for at most 1 s, in chunks of 5 periods.
TARGET = 0.0025
MAX_DWELL_S = 1.0


def adaptive_smoke(tmp_path):
    text = (PROTOCOLS / "smoke.toml").read_text()
    old = "values_hz = [2.0, 5.0, 10.0, 20.0, 50.0]"
    assert old in text and "ramp_cycles = 1\n" in text
    text = text.replace(old, "values_hz = [20.0, 50.0]").replace(
        "ramp_cycles = 1\n",
        f"ramp_cycles = 1\ntarget_sigma_rel = {{ position = {TARGET} }}\n"
        f"max_dwell_s = {MAX_DWELL_S}\nchunk_periods = 5\n",
    )
    path = tmp_path / "adaptive_smoke.toml"
    path.write_text(text)
    return path


def textbook_relative_sigma(frequency_hz, amplitude_mps, seconds, fs=5000.0):
    """sigma_H / |H| of a sinusoid's least-squares phasor in white noise: 2 s_n / (sqrt(N) |Y|).

    The position sensor's noise: 2e-6 m white plus the 16-bit ADC's step over
    0.1 m (LSB / sqrt(12)), as the emulator's sensors (docs/simulated-rig.md).
    """
    noise = np.hypot(2e-6, 0.1 / 2**16 / np.sqrt(12))
    h = frequency_response(SPECIMENS["elbow_mech"], [frequency_hz], alpha=1.5).position[0]
    return 2 * noise / (np.sqrt(seconds * fs) * abs(h) * amplitude_mps)


def test_an_adaptive_sweep_over_lsl_stops_at_the_target_and_at_max_dwell(tmp_path, capsys):
    """The emulator, the CLI and the real rule: 20 Hz reaches the target, 50 Hz cannot.

    Why the outcome is certain (the textbook precision, independent of the
    estimator): 0.1 s of the window gives 0.13 % at 20 Hz, below the 0.25 %
    target; 1 s, the most the protocol allows, gives 0.67 % at 50 Hz, over
    twice the target. A late answer only measures on (never past 1 s), and a
    step at 1 s is asked once more on its whole window.
    """
    protocol = adaptive_smoke(tmp_path)
    seq = build_sequence(parse_protocol(protocol.read_text()))
    amplitude = {s.frequency_hz: s.amplitude_mps for s in seq.steps}
    assert textbook_relative_sigma(20.0, amplitude[20.0], 0.1) < TARGET / 1.5
    assert textbook_relative_sigma(50.0, amplitude[50.0], MAX_DWELL_S) > 2 * TARGET
    name = f"test_{uuid.uuid4().hex[:8]}"
    proc = start_emulator(name)
    live = tmp_path / "live.h5"
    try:
        with bounded(120):
            code = main(["sweep", str(protocol), "--rig", f"lsl:{name}", "--out", str(live)])
    finally:
        proc.kill()
        proc.wait(timeout=10)
    captured = capsys.readouterr()
    info = read_info(live)
    if code == 3 and info.abort_kind == "fault":
        # a machine too loaded to keep real time: a timing fault, ramped down and recorded
        assert any(
            why in info.abort_reason
            for why in ("consecutive samples", "measurements missing", "arrived more than late_s")
        ), captured.err
        pytest.skip(f"the machine could not keep real time: {info.abort_reason}")
    assert code in (0, 4), captured.err  # 4: complete, with a few dropped or late samples
    assert info.complete and info.rig_kind == "lsl" and len(info.steps) == 2
    with h5py.File(live, "r") as f:
        attrs = [dict(f[f"steps/{s.index:04d}"].attrs) for s in info.steps]
    fs = info.sample_rate_hz
    for s, planned, a in zip(info.steps, seq.steps, attrs, strict=True):
        assert a["rig_dwell_questions"] >= 1 and a["rig_samples_expected"] == s.n_samples
        assert a["rig_samples_dropped"] <= 0.01 * a["rig_samples_expected"]
        assert s.dwell_planned_s == pytest.approx(planned.n_measure / fs)
        periods = round(planned.n_measure * s.frequency_hz / fs)
        assert s.dwell_s == pytest.approx(
            (periods + s.extended_periods) / s.frequency_hz, abs=0.5 / fs
        )
        assert s.dwell_s <= MAX_DWELL_S + 0.5 / fs
    # a sample dropped in a window (a loaded machine; within tolerance) stops it as flagged
    expected = ["target", "max_dwell"]
    for s, a in zip(info.steps, attrs, strict=True):
        want = {expected[s.index], "flagged"} if a["rig_samples_dropped"] else {expected[s.index]}
        assert s.dwell_stop in want, (s, a["rig_samples_dropped"])
    first, top = info.steps
    if top.dwell_stop == "max_dwell":  # whole periods of 1 s at 50 Hz: 50, of which 25 planned
        assert top.extended_periods == 50 - 25
    if first.dwell_stop == "target":
        assert first.dwell_s < MAX_DWELL_S
        # the estimate of the recorded window meets the target too (it holds more data than
        # the rule had seen)
        position = next(r for r in estimate_archive(live) if r.output == "position")
        assert position.ok[0] and position.sigma[0] / abs(position.value[0]) <= TARGET
    if code == 0:
        assert "1 step(s) reached the target, 1 the maximum dwell" in captured.out


# -- the fake rig: virtual time ----------------------------------------------------------------

#: test_lsl_faults' protocol (1 kHz, 5 and 12 Hz, planned windows of 0.3 s and 3 periods),
#: adaptive: at most 1.6 s, in chunks of 2 periods.
PROTOCOL = FIXED_PROTOCOL.replace(
    "ramp_s = 0.05\n",
    "ramp_s = 0.05\ntarget_sigma_rel = 0.01\nmax_dwell_s = 1.6\nchunk_periods = 2\n",
)
assert PROTOCOL != FIXED_PROTOCOL
SEQ = build_sequence(parse_protocol(PROTOCOL))


class Recorder(FakeLsl):
    """The fake rig, also noting each command's due time and which step it belongs to.

    With ``nan_at=(step, k)``, the measurement of the step's sample ``k`` is a NaN; with
    ``interrupt_at=(step, k)``, Ctrl-C comes once that sample is commanded.
    """

    def __init__(self, script=None, nan_at=None, interrupt_at=None):
        super().__init__(script or Script())
        self.due: dict[int, float] = {}
        self.step_of: dict[int, int] = {}
        self.first: dict[int, int] = {}
        self.last: dict[int, int] = {}
        self.nan_at = nan_at
        self.interrupt_at = interrupt_at
        self.outlets = 0

    def StreamOutlet(self, info, chunk_size=0, max_buffered=0):  # noqa: N802 - pylsl's name
        self.outlets += 1
        return super().StreamOutlet(info, chunk_size, max_buffered)

    def _command(self, row, due):
        g = int(row[2])
        starts = [m for _, m in self.markers if m.startswith("step_start")]
        aborted = any(m.startswith("abort") for _, m in self.markers)
        if starts and not aborted:
            step = int(starts[-1].split()[1])
            self.first.setdefault(step, g)
            self.step_of[g] = step
            self.last[step] = g
            if self.nan_at == (step, g - self.first[step]):
                self.script.nan[g] = 0
            if self.interrupt_at == (step, g - self.first[step]):
                self.script.interrupt_from = g  # Ctrl-C at the next pull
        self.due[g] = due
        super()._command(row, due)

    def sent_past(self, step, k):
        """Whether a command past sample ``k`` of ``step`` has been sent."""
        first = self.first.get(step)
        return first is not None and self.last[step] >= first + k


class SlowRule:
    """A rule that answers only once the rig has had to send a command past the asked window.

    So every answer is late, whatever the machine's speed: the rig never sends
    past an undecided window's end unless it has passed the deadline.
    """

    def __init__(self, fake, answers):
        self.fake = fake
        self.answers = answers  # step index -> "target" or None
        self.asked: list[tuple[int, int]] = []

    def __call__(self, step, recording):
        self.asked.append((step.index, recording.n_samples))
        end = step.measure_start + step.n_measure
        ended = f"step_end {step.index}"
        give_up = time.monotonic() + 20.0  # a bound, should the rig stall (it must not)
        while not self.fake.sent_past(step.index, end) and time.monotonic() < give_up:
            if any(m == ended or m.startswith("abort") for _, m in self.fake.markers):
                break  # asked after the step's end (at max_dwell_s), or stopped: nothing to miss
            time.sleep(0.001)
        return self.answers[step.index]


def play(fake, rule, tmp_path, name="a.h5"):
    out = tmp_path / name
    with bounded(60), LslRig("fake", pylsl=fake) as rig:
        record_sweep(parse_protocol(PROTOCOL), out, rig=rig, dwell_rule=rule)
    return out


def test_a_slow_rule_never_stalls_the_command_stream(tmp_path):
    """Every answer is late: the steps measure on by the late rule, with no gap in any stream.

    Step 0's rule says target, late: the step ends one or more chunks past the
    window it was asked about (never past max_dwell_s), and the stop is the
    rule's. Step 1's says measure on, late every time: it ends at max_dwell_s.
    """
    fake = Recorder()
    rule = SlowRule(fake, {0: "target", 1: None})
    out = play(fake, rule, tmp_path)
    info = read_info(out)
    assert info.complete and [s.dwell_stop for s in info.steps] == ["target", "max_dwell"]
    most = [dwell_periods(SEQ, i) for i in range(2)]  # (planned, most) whole periods
    first, top = info.steps
    assert 2 <= first.extended_periods <= most[0][1] - most[0][0]
    assert top.extended_periods == most[1][1] - most[1][0]
    # the command stream: every sample once, in order, each sent before it was due
    sent = [g for _, g, _ in fake.commands]
    assert sent == list(range(len(sent)))
    assert all(t < fake.due[g] for t, g, _ in fake.commands)
    with h5py.File(out, "r") as f:
        for s in info.steps:
            a = f[f"steps/{s.index:04d}"].attrs
            assert a["rig_samples_dropped"] == 0 and a["rig_samples_late"] == 0  # no gap
            assert a["rig_samples_received"] == s.n_samples and a["rig_dwell_late"] >= 1
            u = f[f"steps/{s.index:04d}/command_mps"][()]
            tension = f[f"steps/{s.index:04d}/tension_n"][()]
            np.testing.assert_allclose(tension, 40.0 + 100.0 * u)  # every sample in its slot
            # the extension continues the planned window's sine (a fit to it, written here)
            planned = SEQ.steps[s.index]
            k = np.arange(planned.measure_start, s.measure_start + s.n_measure)
            w = 2 * np.pi * s.frequency_hz / info.sample_rate_hz
            fit = k < planned.measure_start + planned.n_measure
            basis = np.column_stack([np.cos(w * k), np.sin(w * k)])
            c, *_ = np.linalg.lstsq(basis[fit], u[k[fit]], rcond=None)
            np.testing.assert_allclose(basis @ c, u[k], atol=1e-9)
            assert s.n_measure > planned.n_measure
    assert [i for i, _ in rule.asked].count(1) >= 1
    # the streams stay open across the sweep, though the plan changes with each extension (a
    # reopened stream costs the next step its first samples on a live rig)
    markers = [m for _, m in fake.markers]
    assert fake.outlets == 2 and markers.count("sweep_end") == 1 and markers[-1] == "sweep_end"


def test_a_rule_that_answers_in_time_ends_the_step_at_the_target(tmp_path):
    """A rule that says target at once, and a step that measures to max_dwell_s: as on the sim."""
    fake = Recorder()
    out = play(fake, lambda step, rec: "target" if step.index == 0 else None, tmp_path)
    info = read_info(out)
    assert [s.dwell_stop for s in info.steps] == ["target", "max_dwell"]
    planned, most = dwell_periods(SEQ, 1)
    assert info.steps[1].extended_periods == most - planned
    sent = [g for _, g, _ in fake.commands]
    assert sent == list(range(len(sent))) and all(t < fake.due[g] for t, g, _ in fake.commands)


def test_a_nan_during_an_extension_ramps_down_exit_3_and_the_archive_keeps_step_0(
    tmp_path, monkeypatch, capsys
):
    """Step 1 measures on (its rule never says stop); a NaN past its planned window: a fault."""
    import sysid_jms.acquisition.lsl as lsl
    import sysid_jms.frf.dwell as dwell

    planned = SEQ.steps[1]
    at = planned.measure_start + planned.n_measure + 100  # inside the first chunk added
    fake = Recorder(nan_at=(1, at))
    monkeypatch.setattr(lsl, "import_pylsl", lambda: fake)
    monkeypatch.setattr(
        dwell, "dwell_rule_for", lambda p, **k: lambda s, r: "target" if s.index == 0 else None
    )
    protocol = tmp_path / "fake.toml"
    protocol.write_text(PROTOCOL)
    out = tmp_path / "cut.h5"
    with bounded(60):
        code = main(["sweep", str(protocol), "--out", str(out)])
    err = [line for line in capsys.readouterr().err.splitlines() if line.startswith("error:")]
    assert code == 3 and len(err) == 1 and "non-finite tension_n" in err[0], err
    info = read_info(out)
    assert not info.complete and len(info.steps) == 1 and info.steps[0].dwell_stop == "target"
    with h5py.File(out, "r") as f:
        g = f["abort"]
        assert g.attrs["kind"] == "fault" and g.attrs["step"] == 1
    # after the abort marker: nothing but one unbroken ramp to zero, no further step
    events = fake.events
    cut = next(i for i, e in enumerate(events) if e[0] == "marker" and e[1].startswith("abort"))
    after = events[cut + 1 :]
    assert not any(e[0] == "marker" and e[1].startswith("step_start") for e in after)
    indices = [e[1] for e in after if e[0] == "command"]
    assert indices == list(range(indices[0], indices[0] + len(indices)))
    ramp = np.array([e[2] for e in after if e[0] == "command"])
    # it ends at rest (two ramp steps, 2 A / n, from zero); it exceeds the amplitude A only by
    # the envelope's slope (1 % here: a ramp of one period at 12 Hz)
    assert abs(ramp[-1]) <= 2.5 * 0.05 / ramp.size and np.max(np.abs(ramp)) <= 0.05 * 1.02
    assert indices[0] - fake.first[1] > planned.measure_start + planned.n_measure


def test_an_adaptive_protocol_runs_on_the_lsl_rig_through_the_cli(tmp_path, monkeypatch, capsys):
    """`sweep --rig lsl` of an adaptive protocol with the real rule (it was refused before)."""
    import sysid_jms.acquisition.lsl as lsl

    fake = Recorder()
    monkeypatch.setattr(lsl, "import_pylsl", lambda: fake)
    protocol = tmp_path / "fake.toml"
    protocol.write_text(PROTOCOL)
    out = tmp_path / "lsl.h5"
    with bounded(60):
        code = main(["sweep", str(protocol), "--rig", "lsl:fake", "--out", str(out)])
    captured = capsys.readouterr()
    assert code == 0, captured.err
    assert LslRig("fake", pylsl=fake).extends is True
    info = read_info(out)  # the fake's stream has no noise: the target is met at the first look
    assert info.complete and [s.dwell_stop for s in info.steps] == ["target", "target"]
    assert "adaptive dwell: measured" in captured.out


def test_ctrl_c_then_resume_replans_from_what_the_live_rig_played(tmp_path):
    """A late target leaves the rig ahead of the answers; a resume re-plans from the archive.

    Step 0 ends past what its rule answered (a late "target"): the archive's
    ``extended_periods`` is what was played, and it reads (the reader checks it
    against ``dwell_s``). Ctrl-C in step 1, then ``resume``: the plan is
    extended as recorded, and the sweep completes with step 0 unchanged.
    """
    fake = Recorder(interrupt_at=(1, 200))
    out = tmp_path / "a.h5"
    with pytest.raises(KeyboardInterrupt):
        play(fake, SlowRule(fake, {0: "target", 1: None}), tmp_path)
    kept = read_info(out).steps
    assert len(kept) == 1 and kept[0].dwell_stop == "target" and kept[0].extended_periods >= 2
    again = Recorder()
    with bounded(60), LslRig("fake", pylsl=again) as rig:
        record_sweep(
            parse_protocol(PROTOCOL), out, rig=rig, dwell_rule=lambda s, r: "target", resume=True
        )
    info = read_info(out)
    assert info.complete and info.steps[0] == kept[0] and len(info.steps) == 2
    assert info.steps[1].dwell_stop == "target"
    # step 1 starts later by what step 0 added, in the interrupted sweep and the resumed one
    moved = SEQ.steps[1].start_sample + kept[0].n_samples - SEQ.steps[0].n_samples
    assert fake.first[1] == again.first[1] == moved


def test_a_rule_that_raises_ends_the_sweep_with_the_command_at_rest(tmp_path):
    """The rule's error reaches the caller, after the rig ramped down (or ended the step)."""
    fake = Recorder()

    def broken(step, recording):
        raise ValueError("a broken rule")

    with pytest.raises(ValueError, match="a broken rule"):
        play(fake, broken, tmp_path)
    markers = [e[1] for e in fake.events if e[0] == "marker"]
    assert markers[-1] == "sweep_end" and not any(m.startswith("step_start 1") for m in markers)
    u = np.array([c for _, _, c in fake.commands])
    assert abs(u[-1]) < 0.05 * np.max(np.abs(u))  # the command ended at rest (ramped down)
    assert not read_info(tmp_path / "a.h5").steps


def test_the_rig_does_not_wait_for_the_rule_in_its_send_loop(tmp_path):
    """A rule blocked until released: the stream goes on (the rig sent past the window)."""
    fake = Recorder()
    release = threading.Event()

    def blocked(step, recording):
        release.wait(20.0)
        return "target"

    def unblock():
        end = SEQ.steps[0].measure_start + SEQ.steps[0].n_measure
        give_up = time.monotonic() + 20.0
        while not fake.sent_past(0, end + 50) and time.monotonic() < give_up:
            time.sleep(0.001)
        if fake.sent_past(0, end + 50):  # not on giving up: a rig that waited fails below
            release.set()

    threading.Thread(target=unblock, daemon=True).start()
    out = play(fake, blocked, tmp_path)
    assert release.is_set() and read_info(out).steps[0].dwell_stop == "target"
    assert read_info(out).steps[0].extended_periods >= 2


if sys.platform == "win32":  # pragma: no cover - LSL tests run on Linux
    pytestmark = pytest.mark.skip


def test_a_grown_guard_keeps_what_it_saw_and_refuses_to_change_what_was_sent():
    """A gap that spans the old plan's end is one gap; a growth before a sent sample is refused."""
    from sysid_jms.acquisition import StreamTolerance
    from sysid_jms.acquisition.live_dwell import GrowingGuard
    from sysid_jms.exceptions import RigError

    def guard_of(n):
        return GrowingGuard(
            SEQ.protocol.limits,
            alpha=1.5,
            command_mps=np.full(n, 0.01),
            displacement_m=np.zeros(n),
            sample_rate_hz=1000.0,
            tolerance=StreamTolerance(max_dropped_fraction=0.5),  # gaps, not drops, here
        )

    guard = guard_of(100)

    def receive(slots, now):
        rows = [[40.0, 0.0, float(k)] for k in slots]
        stamps = [k / 1000.0 for k in slots]
        return guard.receive(rows, stamps, now_slot=now, locate=lambda t, i: i.astype(int))

    assert guard.sent(50) is None and receive(range(45), 50.0) is None
    assert guard.judge(550.0) is None  # samples 45-49 missing so far: a run of 5 (max 10)
    with pytest.raises(RigError, match="only grow past the commands sent"):
        guard.grow(40, np.zeros(120), np.zeros(120))
    guard.grow(50, np.full(100, 0.02), np.zeros(100))
    assert guard.n == 150 and guard.received[:45].all() and not guard.received[45:].any()
    assert np.all(guard.tension_n[:45] == 40.0) and np.isnan(guard.tension_n[45:]).all()
    assert np.array_equal(guard.command_mps, np.r_[np.full(50, 0.01), np.full(100, 0.02)])
    assert guard.sent(60) is None and receive(range(56, 60), 60.0) is None
    stop = guard.judge(560.0)  # 45-55 missing: one run of 11 across the old end
    assert stop is not None and stop.kind == "fault" and "11 consecutive samples" in stop.reason
    # an added command over a limit is refused before it is sent, as a planned one
    fast = guard_of(10)
    fast.grow(10, np.full(10, 1.0), np.zeros(10))
    stop = fast.allow(20)
    assert stop is not None and stop.kind == "limit" and stop.index == 10
