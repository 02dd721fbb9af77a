"""Properties of the step-sequence generator (hypothesis), and the excitation CSV."""

from __future__ import annotations

import math

import numpy as np
import pandas as pd
import pytest
from helpers import PROTOCOLS, protocol_text
from hypothesis import given, settings
from hypothesis import strategies as st
from scipy.integrate import cumulative_trapezoid

from sysid_jms.cli import main
from sysid_jms.excitation import build_sequence, load_protocol, parse_protocol


@st.composite
def protocols(draw):
    fs = draw(st.sampled_from([1000.0, 2000.0, 4096.0, 5000.0]))
    # rounded before they must be unique: the protocol text holds 6 decimals
    # below sample_rate_hz / 10 (harmonics up to the 5th below Nyquist), with room to snap
    rounded = st.floats(0.5, min(120.0, 0.09 * fs)).map(lambda f: round(f, 6))
    freqs = draw(st.lists(rounded, min_size=1, max_size=5, unique=True))
    snap = draw(st.booleans())
    measure_cycles = draw(st.floats(1.0, 12.0))
    measure_min = draw(st.floats(0.0, 1.0))
    ramp_s = draw(st.floats(0.0, 0.2))
    text = (
        protocol_text(freqs=repr(freqs), tension=1.0, settle_auto="false")
        .replace("sample_rate_hz = 2000.0", f"sample_rate_hz = {fs!r}")
        .replace("snap = true", f"snap = {'true' if snap else 'false'}")
        .replace("measure_cycles = 5", f"measure_cycles = {measure_cycles!r}")
        .replace("measure_min_s = 0.5", f"measure_min_s = {measure_min!r}")
        .replace("ramp_s = 0.05", f"ramp_s = {ramp_s!r}")
        .replace("max_velocity_mps = 0.3", "max_velocity_mps = 10.0")
        .replace("max_displacement_m = 0.02", "max_displacement_m = 1.0")
    )
    return parse_protocol(text)


@settings(max_examples=60)
@given(protocols())
def test_sequence_properties(protocol):
    seq = build_sequence(protocol)
    fs = protocol.sample_rate_hz
    t = protocol.timing
    requested = protocol.frequencies.requested_hz()
    assert len(seq.steps) == len(requested)
    sample = 0
    for step, f_req in zip(seq.steps, requested, strict=True):
        f = step.frequency_hz
        # contiguous steps; total duration adds up
        assert step.start_sample == sample
        sample += step.n_samples
        # each window: at least N cycles and at least T seconds (to rounding of one sample)
        assert step.n_measure / fs >= max(t.measure_cycles / f_req, t.measure_min_s) - 1 / fs
        assert step.n_measure * f / fs >= t.measure_cycles * f / f_req - f / fs - 1e-9
        assert step.n_settle / fs >= max(t.settle_cycles / f, t.settle_min_s) - 1 / fs
        assert min(step.n_ramp, step.n_ramp_down) / fs >= max(t.ramp_s, 1 / f) - 1 / fs
        if protocol.frequencies.snap:
            periods = step.frequency_hz * step.n_measure / fs
            assert abs(periods - round(periods)) < 1e-9
            assert abs(f / f_req - 1) <= 0.5 / (f_req * step.n_measure / fs) + 1e-12
        else:
            assert f == f_req
        # every window is a whole number of periods to within half a sample
        for n in (step.n_ramp, step.n_settle, step.n_measure, step.n_ramp_down):
            cycles = n * f / fs
            assert abs(cycles - round(cycles)) <= f / fs + 1e-9
    assert seq.n_samples == sample
    assert seq.total_duration_s == pytest.approx(sample / fs)

    u = seq.command(0, seq.n_samples)
    x = seq.displacement(0, seq.n_samples)
    dt = 1 / fs
    for step in seq.steps:
        sl = slice(step.start_sample, step.start_sample + step.n_samples)
        w = 2 * math.pi * step.frequency_hz
        d = step.displacement_m
        slope = d / (min(step.n_ramp, step.n_ramp_down) * dt)
        # steady amplitude is what the step says; bounded everywhere
        steady = u[step.start_sample + step.measure_start : sl.stop - step.n_ramp_down]
        peak = np.max(np.abs(steady))
        assert step.amplitude_mps * math.cos(w * dt / 2) - 1e-12 <= peak
        assert peak <= step.amplitude_mps * (1 + 1e-12)
        assert np.max(np.abs(u[sl])) <= step.amplitude_mps + slope + 1e-12
        assert np.max(np.abs(x[sl])) <= d * (1 + 1e-12)
        # phase-continuous, ramped: the command never jumps more than its slew allows
        # (plus, where the ramp slope changes, the slope times half a sample of phase)
        accel = d * w**2 + 2 * slope * w
        kink = slope * w * dt / 2
        assert np.max(np.abs(np.diff(u[sl]))) <= (accel * dt + kink) * 1.001 + 1e-12
        # each step starts and ends at rest, at its start position
        for i in (sl.start, sl.stop - 1):
            assert abs(x[i]) <= d * w * dt * 1.001 + 1e-15
            assert abs(u[i]) <= (slope + d * w) * w * dt * 2 + 1e-12
    # no integrated drift: the command integrates to the planned displacement
    # (to the trapezoid rule's error: (w dt)^2 / 12 of the amplitude, which does not add up)
    drift = cumulative_trapezoid(u, dx=dt, initial=0.0) - x
    rule = sum(
        s.displacement_m * ((2 * math.pi * s.frequency_hz * dt) ** 2 / 6 + 1e-3) for s in seq.steps
    )
    assert np.max(np.abs(drift)) <= rule


def test_tension_schedule_hits_the_target_through_the_nominal_model():
    seq = build_sequence(parse_protocol(protocol_text(tension=5.0)))
    for s in seq.steps:
        if not s.capped:
            assert s.predicted_tension_n == pytest.approx(5.0)
        else:
            assert s.amplitude_mps == 0.1 and s.predicted_tension_n < 5.0


def test_auto_settle_waits_for_the_slowest_nominal_mode():
    seq = build_sequence(parse_protocol(protocol_text(settle_auto="true")))
    # damped nominal: slowest decay 2 pi 11.66 Hz * 0.0745 = 5.46 1/s; ln(1000)/5.46 = 1.27 s
    for s in seq.steps:
        assert s.n_settle / 2000.0 == pytest.approx(1.265, abs=1 / s.frequency_hz + 0.01)


def test_excitation_csv(tmp_path, capsys):
    out = tmp_path / "cmd.csv"
    assert main(["excitation", str(PROTOCOLS / "smoke.toml"), "--out", str(out)]) == 0
    df = pd.read_csv(out)
    assert list(df.columns) == [
        "time_s",
        "step",
        "frequency_hz",
        "antagonist_command_mps",
        "agonist_command_mps",
    ]
    seq = build_sequence(load_protocol(PROTOCOLS / "smoke.toml"))
    assert len(df) == seq.n_samples
    np.testing.assert_allclose(
        df["agonist_command_mps"], 1.5 * df["antagonist_command_mps"], rtol=1e-8, atol=1e-12
    )
    assert sorted(df["step"].unique()) == list(range(5))
    # never overwrites
    before = out.read_bytes()
    code = main(["excitation", str(PROTOCOLS / "smoke.toml"), "--out", str(out)])
    assert code == 2 and out.read_bytes() == before
    assert "already exists" in capsys.readouterr().err


def test_excitation_csv_is_written_in_blocks_that_join_up(tmp_path, monkeypatch):
    import sysid_jms.excitation.sequence as sequence_module

    seq = build_sequence(load_protocol(PROTOCOLS / "smoke.toml"))
    monkeypatch.setattr(sequence_module, "_CSV_BLOCK", 7001)  # blocks cut through steps
    out = tmp_path / "blocks.csv"
    assert main(["excitation", str(PROTOCOLS / "smoke.toml"), "--out", str(out)]) == 0
    df = pd.read_csv(out)
    whole = seq.to_frame()
    assert list(df.columns) == list(whole.columns) and len(df) == len(whole) == seq.n_samples
    np.testing.assert_array_equal(df["step"], whole["step"])
    np.testing.assert_allclose(df["time_s"], whole["time_s"], rtol=1e-8)
    np.testing.assert_allclose(df["frequency_hz"], whole["frequency_hz"], rtol=1e-8)
    np.testing.assert_allclose(
        df["antagonist_command_mps"], whole["antagonist_command_mps"], rtol=1e-8, atol=1e-15
    )
    assert sorted(p.name for p in tmp_path.iterdir()) == ["blocks.csv"]  # nothing left beside it


def test_excitation_never_writes_through_a_planted_symlink(tmp_path, capsys):
    victim = tmp_path / "victim.txt"
    victim.write_text("keep me")
    out = tmp_path / "cmd.csv"
    out.symlink_to(victim)
    assert main(["excitation", str(PROTOCOLS / "smoke.toml"), "--out", str(out)]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith("error: ") and "already exists" in err[0]
    assert victim.read_text() == "keep me" and out.is_symlink()
    # a planted file at the old fixed temporary name is neither used nor touched
    (tmp_path / ".new.csv.partial").symlink_to(victim)
    assert (
        main(["excitation", str(PROTOCOLS / "smoke.toml"), "--out", str(tmp_path / "new.csv")]) == 0
    )
    assert victim.read_text() == "keep me"
    assert pd.read_csv(tmp_path / "new.csv").shape[1] == 5
