"""Adaptive dwell: a step measures on, in chunks of whole periods, to a target sigma or a maximum.

The oracle of the stopping point is the textbook precision of a sinusoid's
least-squares phasor in white noise (written out here, sharing no code with the
estimator): over N samples of noise sigma_n, the complex amplitude's error has
``sqrt(E|dY|^2) = 2 sigma_n / sqrt(N)``, so ``sigma_H / |H| = 2 sigma_n / (sqrt(N) |Y|)``
with the command known exactly and ``|Y|`` the true tension amplitude (from the
specimen's model).
"""

from __future__ import annotations

import contextlib
import dataclasses
import hashlib
import json
import math
import os
import signal
import time

import h5py
import numpy as np
import pytest
from helpers import PROTOCOLS, ROOT, protocol_text

from sysid_jms.acquisition import CHANNELS, Recording, Rig, SensorModel, SimulatedRig
from sysid_jms.acquisition.sim import SPECIMENS
from sysid_jms.archive import read_info, read_step, record_sweep
from sysid_jms.cli import main
from sysid_jms.exceptions import ArchiveError, ProtocolError, RigError, SafetyAbort
from sysid_jms.excitation import build_sequence, load_protocol, parse_protocol
from sysid_jms.excitation.sequence import dwell_periods, extend_step
from sysid_jms.frf.dwell import dwell_rule_for
from sysid_jms.model import frequency_response

QUIET_DRIFT = SensorModel(drift_rate_n_per_s=0.0, drift_amplitude_n=0.0)


def adaptive_text(target="0.01", max_dwell="4.0", chunk="2", freqs="[10.0, 25.0]", **more):
    """A small protocol (2 kHz, planned windows of 0.5 s) with an adaptive dwell."""
    keys = f"target_sigma_rel = {target}\nmax_dwell_s = {max_dwell}\nchunk_periods = {chunk}"
    text = protocol_text(freqs=freqs, tension=10.0, **more)
    return text.replace("ramp_s = 0.05", "ramp_s = 0.05\n" + keys)


# -- old protocols are untouched ---------------------------------------------------------------

STEP_FIELDS = (
    "index",
    "frequency_hz",
    "requested_hz",
    "amplitude_mps",
    "displacement_m",
    "start_sample",
    "n_ramp",
    "n_settle",
    "n_measure",
    "predicted_tension_n",
    "capped",
    "n_ramp_down",
)
SEGMENT_FIELDS = ("start_sample", "n_samples", "omega", "phase", "d0", "d1")
#: Recorded with main at 630477a (before the adaptive dwell), by the same hashing.
GOLDEN = {
    "elbow_fe_decoupled.toml": "43b1cfcab310635a32d4916e574e29038257d31ec22549a3fc5f1b41329dee0b",
    "elbow_fe_dedicated.toml": "267cf5f6f2bb119c3354e42b64d803ca7b593029f804afbe9f1f072241c70854",
    "smoke.toml": "288368b5ccc8221335068419722ea81ccdee0a9aaafc92e4d061014140a48b4d",
}
GOLDEN_SMOKE_SEED_7 = "0087e56ecc0c51c5dc031a572820cce85756f7dc7cd12e098b8ba1e95f9913a9"


def _canon(value):
    return value.hex() if isinstance(value, float) else repr(value)


@pytest.mark.parametrize("name", sorted(GOLDEN))
def test_the_shipped_protocols_plan_bit_for_bit_as_before(name):
    seq = build_sequence(load_protocol(PROTOCOLS / name))
    h = hashlib.sha256()
    for s in seq.steps:
        h.update("|".join(_canon(getattr(s, k)) for k in STEP_FIELDS).encode())
        assert s.n_extended == 0 and s.n_measure_planned == s.n_measure
    for g in seq.segments:
        h.update("|".join(_canon(getattr(g, k)) for k in SEGMENT_FIELDS).encode())
    assert h.hexdigest() == GOLDEN[name]


def test_a_seeded_simulated_sweep_records_bit_for_bit_as_before(tmp_path):
    """The channels of smoke, seed 7, as main recorded them (hashed on this machine's numpy)."""
    protocol = load_protocol(PROTOCOLS / "smoke.toml")
    assert not protocol.timing.adaptive and dwell_rule_for(protocol) is None
    path = tmp_path / "smoke.h5"
    rule_calls = []
    record_sweep(  # a rule given to a fixed protocol is not asked
        protocol, path, rig=SimulatedRig(seed=7), seed=7, dwell_rule=lambda *a: rule_calls.append(a)
    )
    h = hashlib.sha256()
    for step in read_info(path).steps:
        data = read_step(path, step.index)
        for ch in CHANNELS:
            h.update(np.ascontiguousarray(data[ch]).tobytes())
        assert step.dwell_stop == "fixed" and step.extended_periods == 0
        assert step.dwell_s == step.dwell_planned_s == step.n_measure / 5000.0
    assert h.hexdigest() == GOLDEN_SMOKE_SEED_7 and not rule_calls


# -- the plan of an extension ----------------------------------------------------------------


def test_an_extension_is_whole_periods_phase_continuous_and_moves_later_steps():
    seq = build_sequence(parse_protocol(adaptive_text(freqs="[7.3, 25.0, 31.0]")))
    fs = seq.sample_rate_hz
    one = extend_step(extend_step(seq, 0, 2), 0, 3)
    assert one == extend_step(seq, 0, 5)  # the target phase is absolute: no error adds up
    planned, step = seq.steps[0], one.steps[0]
    periods, most = dwell_periods(one, 0)
    assert periods == round(planned.n_measure * planned.frequency_hz / fs) + 5
    assert most == math.floor(4.0 * planned.frequency_hz + 1e-9)
    # the window ends within half a sample of a whole period, measured from the step's start
    end = step.n_ramp + step.n_settle + step.n_measure
    cycles = end * step.frequency_hz / fs
    assert abs(cycles - round(cycles)) * fs / step.frequency_hz <= 0.5
    assert step.n_extended == step.n_measure - planned.n_measure > 0
    shift = step.n_samples - planned.n_samples
    for a, b in zip(seq.steps[1:], one.steps[1:], strict=True):
        assert b.start_sample == a.start_sample + shift and b.n_samples == a.n_samples
    # no jump in the command or the displacement across the whole extended step
    u = one.command(0, one.steps[1].start_sample)
    x = one.displacement(0, one.steps[1].start_sample)
    w = 2 * math.pi * step.frequency_hz
    assert np.max(np.abs(np.diff(u))) <= 1.2 * step.amplitude_mps * w / fs
    assert np.max(np.abs(np.diff(x))) <= 1.2 * step.displacement_m * w / fs
    # one sample before rest, as a planned step's end: |U_F| <= 2 U / n_ramp_down
    assert abs(u[-1]) <= 2.5 * step.amplitude_mps / step.n_ramp_down
    assert abs(x[-1]) < 1e-3 * step.displacement_m


# -- stopping ----------------------------------------------------------------------------------


def oracle_relative_sigma(step, n_samples, alpha=1.5, noise_n=0.05):
    """sigma_H / |H| of the tension over ``n_samples`` of white noise (see the module docstring)."""
    gain = abs(
        frequency_response(SPECIMENS["elbow_mech"], [step.frequency_hz], alpha=alpha).tension
    )
    amplitude = float(gain[0]) * step.amplitude_mps
    return 2.0 * noise_n / (math.sqrt(n_samples) * amplitude)


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_a_step_stops_at_the_target_sigma(tmp_path, seed):
    """Each step stops at the first chunk whose sigma meets the target, as the oracle predicts.

    The target needs 2.3 and 4.2 times the planned windows (6 and 10 Hz); a
    chunk (one period) adds 5-9 % of what is needed. The estimator's sigma
    scatters by a few percent about the oracle's (at most 12 % in 36 trials
    tried), so the stop is checked to within a factor 1.3 in sigma (1.7 in
    samples): a rule that stopped at the planned window (1.5 and 2 times the
    target) or dwelled to the maximum (0.7 times it) fails.
    """
    target = 1.6e-4
    text = adaptive_text(target=f"{{ tension = {target} }}", chunk="1", freqs="[6.0, 10.0]")
    protocol = parse_protocol(text)
    path = tmp_path / "a.h5"
    record_sweep(
        protocol,
        path,
        rig=SimulatedRig(seed=seed, sensors=QUIET_DRIFT),
        seed=seed,
        dwell_rule=dwell_rule_for(protocol),
    )
    info = read_info(path)
    planned = build_sequence(protocol)
    for step in info.steps:
        plan = planned.steps[step.index]
        chunk = round(2000.0 / plan.frequency_hz)
        assert step.dwell_stop == "target"
        assert step.dwell_planned_s == plan.n_measure / 2000.0
        assert step.dwell_s == step.n_measure / 2000.0 > step.dwell_planned_s
        assert oracle_relative_sigma(plan, step.n_measure) <= 1.3 * target
        assert oracle_relative_sigma(plan, step.n_measure - chunk) >= target / 1.3
        assert step.extended_periods == round(
            (step.n_measure - plan.n_measure) * plan.frequency_hz / 2000.0
        )
    # the archive's own estimate of the whole window meets the target too
    from sysid_jms.frf import estimate_archive

    tension = estimate_archive(path)[0]
    assert np.all(tension.sigma / np.abs(tension.value) <= target)
    assert main(["info", str(path)]) == 0


def test_a_target_out_of_reach_stops_at_the_maximum_dwell(tmp_path, capsys):
    protocol = parse_protocol(adaptive_text(target="1e-6", max_dwell="1.3"))
    path = tmp_path / "a.h5"
    asked = []
    rule = dwell_rule_for(protocol)

    def counting(step, recording):
        asked.append((step.index, step.n_measure, recording.n_samples))
        return rule(step, recording)

    record_sweep(protocol, path, rig=SimulatedRig(seed=1), seed=1, dwell_rule=counting)
    info = read_info(path)
    assert info.complete and info.schema_version == 2
    for step in info.steps:
        f = step.frequency_hz
        assert step.dwell_stop == "max_dwell"
        most = math.floor(1.3 * f + 1e-9)  # whole periods within 1.3 s
        assert abs(step.dwell_s - most / f) <= 0.5 / 2000.0
        planned = round(step.dwell_planned_s * f)
        assert step.extended_periods == most - planned
        # asked at the planned end and after each chunk of 2 periods (the last one cut short)
        mine = [a for a in asked if a[0] == step.index]
        assert len(mine) == 1 + math.ceil((most - planned) / 2)
        # each time with the samples from the step's start to the window's end as it stood
        assert all(rec == step.measure_start + n for _, n, rec in mine)
        assert [n for _, n, _ in mine] == sorted({n for _, n, _ in mine})
    assert main(["info", str(path)]) == 0
    assert "max_dwell" in capsys.readouterr().out
    assert main(["info", str(path), "--json"]) == 0
    shown = json.loads(capsys.readouterr().out)["steps"]
    assert [s["dwell_stop"] for s in shown] == ["max_dwell", "max_dwell"]
    assert [s["dwell_s"] for s in shown] == [s.dwell_s for s in info.steps]


# -- safety ------------------------------------------------------------------------------------


class MisreportingRig(SimulatedRig):
    """A simulated rig whose aborted step claims one period more than it was asked for."""

    def play(self, sequence, index, *, dwell=None):
        recording = super().play(sequence, index, dwell=dwell)
        if recording.abort_reason is None:
            return recording
        return dataclasses.replace(recording, extended_periods=recording.extended_periods + 1)


@pytest.mark.parametrize("rig_class", [SimulatedRig, MisreportingRig])
def test_limits_hold_on_every_sample_of_an_extension(tmp_path, rig_class):
    """A load cell that creeps crosses max_tension_n only while step 1 dwells beyond its plan.

    The sweep stops there: the command ramps down, step 0 is kept, and every
    sample before the stop is within the limit. A rig that misreports the
    aborted step's extension still has the step's cause recorded first (the
    sweep's check of the rig comes after it).
    """
    text = adaptive_text(target="1e-6", max_dwell="2.0", max_tension=60.0)
    protocol = parse_protocol(text)
    fs = 2000.0
    seq = build_sequence(protocol)
    # where step 1's planned and longest measurements end, on the sweep's clock [s]
    long0 = extend_step(seq, 0, dwell_periods(seq, 0)[1] - dwell_periods(seq, 0)[0])
    s1 = long0.steps[1]
    t_planned = (s1.start_sample + s1.measure_start + s1.n_measure) / fs
    t_longest = t_planned + (dwell_periods(long0, 1)[1] - dwell_periods(long0, 1)[0]) / 25.0
    # the tension's peak of step 1 without creep, and a creep that crosses the limit midway
    rig = SimulatedRig(seed=2, sensors=QUIET_DRIFT)
    peak = float(np.max(rig.play(long0, 1).tension_n))
    crossing = (t_planned + t_longest) / 2
    rate = (60.0 - peak) / crossing
    assert rate > 0 and 40.0 + 10.5 + rate * long0.steps[1].start_sample / fs < 60.0
    creeping = SensorModel(drift_rate_n_per_s=rate, drift_amplitude_n=0.0)
    path = tmp_path / "a.h5"
    with pytest.raises(SafetyAbort) as caught:
        record_sweep(
            protocol,
            path,
            rig=rig_class(seed=2, sensors=creeping),
            seed=2,
            dwell_rule=dwell_rule_for(protocol),
        )
    assert caught.value.step == 1
    info = read_info(path)
    assert [s.index for s in info.steps] == [0] and info.abort_kind == "limit"
    assert "max_tension_n" in info.abort_reason
    with h5py.File(path, "r") as f:
        abort = f["abort"]
        at = int(abort.attrs["abort_index"])
        tension = abort["tension_n"][()]
        command = abort["command_mps"][()]
    # it stopped in the extension, at the first sample past the limit
    assert s1.measure_start + s1.n_measure < at < s1.n_samples + (t_longest - t_planned) * fs
    assert np.all(tension[:at] <= 60.0) and tension[at] > 60.0
    assert abs(command[-1]) < 1e-3 * s1.amplitude_mps  # ramped down to rest


# -- refusals ----------------------------------------------------------------------------------

BAD_KEYS = [
    ("target_sigma_rel = 0.0\nmax_dwell_s = 2.0", "[timing].target_sigma_rel must be > 0 and < 1"),
    ("target_sigma_rel = 1.0\nmax_dwell_s = 2.0", "[timing].target_sigma_rel must be > 0 and < 1"),
    ('target_sigma_rel = "small"\nmax_dwell_s = 2.0', "[timing].target_sigma_rel must be a number"),
    ("target_sigma_rel = { force = 0.1 }\nmax_dwell_s = 2.0", "unknown output force"),
    ("target_sigma_rel = {}\nmax_dwell_s = 2.0", "must name at least one of tension, position"),
    (
        "target_sigma_rel = { position = 2.0 }\nmax_dwell_s = 2.0",
        "[timing].target_sigma_rel.position must be > 0 and < 1",
    ),
    ("target_sigma_rel = 0.01", "[timing].target_sigma_rel needs [timing].max_dwell_s"),
    ("target_sigma_rel = 0.01\nmax_dwell_s = 0.2", "[timing].max_dwell_s must be >= the planned"),
    ("target_sigma_rel = 0.01\nmax_dwell_s = 1e4", "[timing].max_dwell_s must be <= 600"),
    ("target_sigma_rel = 0.01\nmax_dwell_s = -1.0", "[timing].max_dwell_s must be > 0"),
    ("target_sigma_rel = 0.01\nmax_dwell_s = 2.0\nchunk_periods = 0", "chunk_periods must be >= 1"),
    (
        "target_sigma_rel = 0.01\nmax_dwell_s = 2.0\nchunk_periods = 1.5",
        "chunk_periods must be a whole number",
    ),
    ("max_dwell_s = 2.0", "[timing].max_dwell_s applies to an adaptive dwell only"),
    ("chunk_periods = 3", "[timing].chunk_periods applies to an adaptive dwell only"),
]


@pytest.mark.parametrize(("keys", "message"), BAD_KEYS)
def test_a_bad_dwell_key_is_one_line_and_exit_2(tmp_path, capsys, keys, message):
    path = tmp_path / "bad.toml"
    path.write_text(
        protocol_text(freqs="[10.0, 25.0]").replace("ramp_s = 0.05", "ramp_s = 0.05\n" + keys)
    )
    out = tmp_path / "a.h5"
    code = main(["sweep", str(path), "--out", str(out)])
    err = capsys.readouterr().err.strip().splitlines()
    assert code == 2 and len(err) == 1 and err[0].startswith("error: ")
    assert message in err[0], err[0]
    assert not out.exists()


class FixedOnlyRig(Rig):
    """A rig that cannot extend a step (as the LSL rig, for now)."""

    kind = "fixed-only"

    def play(self, sequence, index, *, dwell=None):
        raise AssertionError("never played")

    def describe(self):
        return {"kind": self.kind}


def test_an_adaptive_sweep_needs_a_rule_and_a_rig_that_extends(tmp_path):
    protocol = parse_protocol(adaptive_text())
    with pytest.raises(ProtocolError, match="needs a dwell rule"):
        record_sweep(protocol, tmp_path / "a.h5", rig=SimulatedRig())
    with pytest.raises(RigError, match="cannot extend"):
        record_sweep(protocol, tmp_path / "a.h5", rig=FixedOnlyRig(), dwell_rule=lambda s, r: None)
    assert not (tmp_path / "a.h5").exists()
    with pytest.raises(ValueError, match="returns 'target'"):
        record_sweep(
            protocol, tmp_path / "b.h5", rig=SimulatedRig(), dwell_rule=lambda s, r: "bored"
        )


# -- old archives --------------------------------------------------------------------------


def test_schema_1_archives_read_as_fixed_and_resume_in_schema_1(tmp_path):
    """An archive main wrote (schema 1, no dwell attributes) reads, and resumes as schema 1."""
    for old in sorted((ROOT / "data").glob("*.h5")):
        info = read_info(old)
        assert info.schema_version == 1
        for step in info.steps:
            assert step.dwell_stop == "fixed" and step.extended_periods == 0
            assert step.dwell_s == step.dwell_planned_s == step.n_measure / info.sample_rate_hz
    protocol = parse_protocol(protocol_text(freqs="[10.0, 25.0, 31.0]"))
    path = tmp_path / "old.h5"
    whole = tmp_path / "whole.h5"
    record_sweep(protocol, whole, rig=SimulatedRig(seed=4), seed=4)
    record_sweep(protocol, path, rig=SimulatedRig(seed=4), seed=4)
    with h5py.File(path, "r+") as f:  # what main wrote: schema 1, killed after step 1
        f.attrs["schema_version"] = 1
        f.attrs["complete"] = False
        del f["steps/0002"]
        for group in f["steps"].values():
            for key in ("dwell_planned_s", "dwell_s", "dwell_stop", "extended_periods"):
                del group.attrs[key]
    assert [s.dwell_stop for s in read_info(path).steps] == ["fixed", "fixed"]
    record_sweep(protocol, path, rig=SimulatedRig(seed=4), seed=4, resume=True)
    info = read_info(path)
    assert info.complete and info.schema_version == 1 and len(info.steps) == 3
    with h5py.File(path, "r") as f:
        assert "dwell_stop" not in f["steps/0002"].attrs
    for step in info.steps:
        for ch in CHANNELS:
            assert np.array_equal(read_step(path, step.index)[ch], read_step(whole, step.index)[ch])


# -- kill -9 and resume --------------------------------------------------------------------


def test_kill_9_during_an_adaptive_sweep_then_resume_gives_the_uninterrupted_archive(
    forker, tmp_path, capsys
):
    """Killed while step 1 dwells beyond its plan, resumed: every step as an uninterrupted sweep's.

    The simulated rig paces each part of a step (the planned window, each
    chunk, the ramp down) at ``--speed``, so a step takes its time part by
    part, as on a live rig. The kill lands after step 1's planned window
    has ended (it is sent that long after step 0 is on disk, when step 1 has
    already started) and before step 1 is on disk: in its extension (or, on a
    very slow machine, its ramp down). The resumed sweep re-plans the
    extensions the archive recorded, so the later steps start where they did
    (time stamps, specimen state, noise).
    """
    text = adaptive_text(target="{ tension = 1.6e-4 }", freqs="[6.0, 10.0, 8.0]")
    protocol_file = tmp_path / "adaptive.toml"
    protocol_file.write_text(text)
    protocol = load_protocol(protocol_file)
    reference = tmp_path / "reference.h5"
    record_sweep(
        protocol, reference, rig=SimulatedRig(seed=5), seed=5, dwell_rule=dwell_rule_for(protocol)
    )
    ref = read_info(reference)
    assert sum(s.extended_periods > 0 for s in ref.steps) == 3
    speed, fs = 1.5, 2000.0
    s1 = ref.steps[1]
    planned_end = (s1.measure_start + round(s1.dwell_planned_s * fs)) / fs / speed  # wall [s]
    extension = (s1.dwell_s - s1.dwell_planned_s) / speed
    assert extension > 0.6  # room for a late poll on a loaded machine
    out = tmp_path / "run.h5"
    cmd = ["sweep", protocol_file, "--out", out, "--seed", "5", "--speed", speed]
    pid = forker.start(cmd)  # `python -m sysid_jms sweep ...`, forked ready (tests/forker.py)
    try:
        deadline = time.monotonic() + 60
        while time.monotonic() < deadline:  # step 0 on disk: step 1 has started
            if out.exists() and len(read_info(out).steps) >= 1:
                break
            assert not forker.ended(), forker.log.read_text()
            time.sleep(0.02)
        seen = time.monotonic()
        time.sleep(planned_end + 0.2 * extension)
        killed_at = time.monotonic() - seen
    finally:
        with contextlib.suppress(ProcessLookupError):
            os.kill(pid, signal.SIGKILL)
        code, log = forker.wait()
    assert code == -signal.SIGKILL, log  # killed, not ended
    assert killed_at > planned_end  # into step 1, past its planned window's end
    killed = read_info(out)
    assert not killed.complete and killed.abort_reason is None and len(killed.steps) == 1
    assert main(["sweep", str(protocol_file), "--out", str(out), "--resume"]) == 0
    said = capsys.readouterr().out
    assert "adaptive dwell: measured" in said and "3 step(s) reached the target" in said
    info = read_info(out)
    assert info.complete and info.seed == 5
    assert [s.to_dict() for s in info.steps] == [s.to_dict() for s in ref.steps]
    for step in ref.steps:
        mine, theirs = read_step(out, step.index), read_step(reference, step.index)
        for ch in CHANNELS:
            assert np.array_equal(mine[ch], theirs[ch]), (step.index, ch)


def _killed_after_step_0(tmp_path, **attrs):
    """A max-dwell sweep, cut back to step 0 as a kill leaves it, its attributes forged."""
    protocol = parse_protocol(adaptive_text(target="1e-6", max_dwell="1.3"))
    tmp_path.mkdir(exist_ok=True)
    path = tmp_path / "a.h5"
    record_sweep(
        protocol, path, rig=SimulatedRig(seed=1), seed=1, dwell_rule=dwell_rule_for(protocol)
    )
    with h5py.File(path, "r+") as f:
        f.attrs["complete"] = False
        del f["steps/0001"]
        for key, value in attrs.items():
            f["steps/0000"].attrs[key] = value(f["steps/0000"].attrs)
    return protocol, path


def _resume(protocol, path):
    record_sweep(
        protocol,
        path,
        rig=SimulatedRig(seed=1),
        seed=1,
        resume=True,
        dwell_rule=dwell_rule_for(protocol),
    )


def test_the_reader_cross_checks_extended_periods_with_the_dwell(tmp_path):
    """extended_periods must be dwell_s - dwell_planned_s to within a sample; 0 when fixed."""
    protocol, path = _killed_after_step_0(tmp_path, extended_periods=lambda a: 10**6)
    with pytest.raises(ArchiveError, match=r"a\.h5.*steps/0000.*'extended_periods' is 1000000"):
        read_info(path)
    with pytest.raises(ArchiveError, match="'extended_periods' is 1000000"):
        _resume(protocol, path)
    protocol, path = _killed_after_step_0(
        tmp_path / "b", extended_periods=lambda a: int(a["extended_periods"]) - 1
    )
    with pytest.raises(ArchiveError, match="'extended_periods'"):
        read_info(path)
    protocol, path = _killed_after_step_0(tmp_path / "c", dwell_stop=lambda a: "fixed")
    with pytest.raises(ArchiveError, match="a fixed dwell records"):
        read_info(path)


def test_resume_refuses_an_extension_beyond_the_maximum_dwell(tmp_path):
    """A forgery the reader cannot see (consistent attributes, one period past the maximum)."""
    f0 = build_sequence(parse_protocol(adaptive_text(max_dwell="1.3"))).steps[0].frequency_hz
    protocol, path = _killed_after_step_0(
        tmp_path,
        extended_periods=lambda a: int(a["extended_periods"]) + 1,
        dwell_planned_s=lambda a: float(a["dwell_planned_s"]) - 1.0 / f0,
    )
    assert read_info(path).steps[0].extended_periods > 0  # reads
    with pytest.raises(ArchiveError, match=r"a\.h5.*step 0 records \d+ periods added.*allows"):
        _resume(protocol, path)
    # a forged 10**6 with the plan's own check only: refused the same way, before any extension
    from sysid_jms.archive.sweep import _replay_extensions

    class Forged:
        recorded = (dataclasses.replace(read_info(path).steps[0], extended_periods=10**6),)

    with pytest.raises(ArchiveError, match="step 0 records 1000000 periods"):
        _replay_extensions(Forged(), build_sequence(protocol), path)


def test_a_recording_counts_whole_periods():
    with pytest.raises(ValueError, match="extended_periods"):
        Recording(0, 1.0, *(np.zeros(1) for _ in CHANNELS), extended_periods=-1)


# -- the LSL rig: an adaptive dwell over LSL is tested in tests/test_lsl_adaptive.py ---------


# -- what a stop claims ----------------------------------------------------------------------


class Tampered:
    """A dwell rule that sees the recording changed by ``change``, then asks the real rule."""

    def __init__(self, protocol, change):
        self.rule = dwell_rule_for(protocol)
        self.change = change
        self.asked = 0

    def __call__(self, step, recording):
        self.asked += 1
        return self.rule(step, self.change(step, recording))


def _with_nan(step, recording):
    """Two tension samples of the window missing (as a dropped LSL packet leaves them)."""
    tension = recording.tension_n.copy()
    tension[step.measure_start + 10 : step.measure_start + 12] = np.nan
    return dataclasses.replace(recording, tension_n=tension)


def _clipped(step, recording):
    return dataclasses.replace(recording, flags=("clipped",))


@pytest.mark.parametrize("change", [_with_nan, _clipped], ids=["nan", "clipped"])
def test_a_flagged_point_stops_at_once_as_flagged_never_as_target(tmp_path, change):
    """A lax target (50 %) that every clean window meets; the point is flagged: 'flagged'.

    A window with missing samples skips the steady-state test (it is never
    found unsettled), and a clipped one cannot be cured: both stop at the
    first question, with no extension, and are never recorded as on target.
    The clean control meets the lax target at the first question.
    """
    protocol = parse_protocol(adaptive_text(target="0.5"))
    clean, bad = tmp_path / "clean.h5", tmp_path / "bad.h5"
    record_sweep(protocol, clean, rig=SimulatedRig(seed=3), dwell_rule=dwell_rule_for(protocol))
    assert [s.dwell_stop for s in read_info(clean).steps] == ["target", "target"]
    rule = Tampered(protocol, change)
    record_sweep(protocol, bad, rig=SimulatedRig(seed=3), dwell_rule=rule)
    info = read_info(bad)
    assert [s.dwell_stop for s in info.steps] == ["flagged", "flagged"] and rule.asked == 2
    assert all(s.extended_periods == 0 and s.dwell_s == s.dwell_planned_s for s in info.steps)


def test_relative_sigma_is_never_finite_for_a_flagged_point():
    from sysid_jms.frf import StepEstimate
    from sysid_jms.frf.dwell import CURABLE_FLAGS, HOPELESS_FLAGS, _relative

    def estimate(*flags):
        return StepEstimate(
            5.0, {"tension": 2.0 + 0j}, {"tension": 0.002}, {}, {}, 100, 0.0, 1.0,
            {"tension": tuple(flags)},
        )  # fmt: skip

    assert _relative(estimate(), "tension") == pytest.approx(1e-3)
    assert sorted(CURABLE_FLAGS + HOPELESS_FLAGS) == [
        "clipped", "distorted", "nan", "short", "slack", "unsettled"
    ]  # fmt: skip
    for flag in CURABLE_FLAGS + HOPELESS_FLAGS:
        assert _relative(estimate(flag), "tension") == math.inf, flag


class DeafRig(SimulatedRig):
    """A rig that plays an adaptive step as planned, without asking the rule."""

    def play(self, sequence, index, *, dwell=None):
        return super().play(sequence, index)


def test_a_rig_that_never_asks_the_rule_is_an_error_not_max_dwell(tmp_path):
    protocol = parse_protocol(adaptive_text())
    path = tmp_path / "a.h5"
    with pytest.raises(RigError, match="without asking"):
        record_sweep(protocol, path, rig=DeafRig(seed=1), dwell_rule=dwell_rule_for(protocol))
    info = read_info(path)
    assert not info.complete and len(info.steps) == 0


def test_the_simulated_rig_never_dwells_past_max_dwell_whatever_it_is_asked():
    """A callback asking 10**6 periods gets the periods max_dwell_s allows (1.3 s), no more."""
    protocol = parse_protocol(adaptive_text(max_dwell="1.3"))
    seq = build_sequence(protocol)
    rig = SimulatedRig(seed=1)
    rig.start(seq)
    for index in range(len(seq.steps)):
        f = seq.steps[index].frequency_hz
        now, most = dwell_periods(seq, index)
        assert most == math.floor(1.3 * f + 1e-9) > now
        recording = rig.play(seq, index, dwell=lambda s, r: 10**6)
        assert recording.extended_periods == most - now
        grown = extend_step(seq, index, most - now).steps[index]
        assert recording.n_samples == grown.n_samples
        assert grown.n_measure / 2000.0 <= 1.3 + 0.5 / 2000.0
