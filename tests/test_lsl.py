"""Live sweeps over Lab Streaming Layer, on loopback, against the rig emulator in a subprocess."""

from __future__ import annotations

import os
import subprocess
import sys
import threading
import time
import uuid

import numpy as np
import pytest
from helpers import PROTOCOLS, ROOT

from sysid_jms.acquisition import SimulatedRig, StreamingSpecimen
from sysid_jms.acquisition.lsl import LslRig
from sysid_jms.archive import read_info, record_sweep
from sysid_jms.cli import main
from sysid_jms.exceptions import RigFault
from sysid_jms.excitation import load_protocol
from sysid_jms.frf import estimate_archive
from sysid_jms.model import frequency_response

SMOKE = PROTOCOLS / "smoke.toml"


@pytest.fixture
def short_smoke(tmp_path):
    """The smoke protocol on 3 of its 5 frequencies (about 4 s of real time, not 14 s)."""
    text = SMOKE.read_text()
    old = "values_hz = [2.0, 5.0, 10.0, 20.0, 50.0]"
    assert old in text
    path = tmp_path / "short_smoke.toml"
    path.write_text(text.replace(old, "values_hz = [5.0, 20.0, 50.0]"))
    return path


def start_emulator(name, seed=1):
    return subprocess.Popen(
        [sys.executable, "-m", "sysid_jms", "rig-emulator", "--name", name, "--seed", str(seed)],
        cwd=ROOT,
        stdout=subprocess.DEVNULL,
        stderr=subprocess.DEVNULL,
    )


@pytest.fixture
def emulator():
    name = f"test_{uuid.uuid4().hex[:8]}"
    proc = start_emulator(name)
    yield name, proc
    proc.kill()
    proc.wait(timeout=10)


def test_streaming_specimen_matches_the_exact_frequency_response():
    spec = SimulatedRig().specimen
    fs = 5000.0
    for f in (3.0, 20.0, 66.0):
        model = StreamingSpecimen(spec, alpha=1.5, sample_rate_hz=fs)
        t = np.arange(int(4 * fs)) / fs
        y = model.step(0.01 * np.cos(2 * np.pi * f * t))[0]
        ts = t - 2 / fs  # output k belongs to command k - 2
        keep = t > 2.5
        basis = np.column_stack(
            [
                np.cos(2 * np.pi * f * ts[keep]),
                np.sin(2 * np.pi * f * ts[keep]),
                np.ones(keep.sum()),
            ]
        )
        c, *_ = np.linalg.lstsq(basis, y[keep], rcond=None)
        h = (c[0] - 1j * c[1]) / 0.01
        truth = frequency_response(spec, [f], alpha=1.5).tension[0]
        assert abs(h / truth - 1) < 2e-3, f  # cubic hold: (w dt)^4, not a staircase


def test_smoke_sweep_over_lsl_agrees_with_the_simulated_rig(
    emulator, short_smoke, tmp_path, capsys
):
    name, _ = emulator
    live = tmp_path / "live.h5"
    code = main(["sweep", str(short_smoke), "--rig", f"lsl:{name}", "--out", str(live)])
    err = capsys.readouterr().err
    info = read_info(live)
    import h5py

    if code == 3:
        # What the code guarantees on a machine too loaded to keep real time: the sweep stops
        # on a timing fault, ramps down, archives the cause, and every step it kept is sound.
        assert "rig fault" in err and any(
            why in info.abort_reason
            for why in ("consecutive samples", "measurements missing", "arrived more than late_s")
        ), err
        with h5py.File(live, "r") as f:
            assert f["abort"].attrs["kind"] == "fault"
            for s in info.steps:
                a = f[f"steps/{s.index:04d}"].attrs
                assert a["rig_samples_dropped"] <= 0.01 * a["rig_samples_expected"]
        pytest.skip(f"the machine could not keep real time: {info.abort_reason}")
    assert code == 0, err
    assert info.complete and info.rig_kind == "lsl" and len(info.steps) == 3
    with h5py.File(live, "r") as f:
        for s in info.steps:
            attrs = f[f"steps/{s.index:04d}"].attrs
            assert attrs["rig_samples_dropped"] <= 0.01 * attrs["rig_samples_expected"]
            assert attrs["rig_index_mismatch"] == 0
            assert abs(attrs["rig_clock_offset_s"]) < 0.01  # same machine
    sim = tmp_path / "sim.h5"
    record_sweep(load_protocol(short_smoke), sim, rig=SimulatedRig(seed=7), seed=7)
    for a, b in zip(estimate_archive(live), estimate_archive(sim), strict=True):
        ok = a.ok & b.ok
        assert ok.sum() >= len(ok) - 1, (a.flags, b.flags)  # a dropped sample may flag a step
        err = np.abs(a.value - b.value)[ok] / np.hypot(a.sigma, b.sigma)[ok]
        assert np.all(err < 3.5), (a.output, err)


def test_a_killed_rig_stops_the_sweep_and_the_archive_keeps_the_cause(tmp_path):
    name = f"test_{uuid.uuid4().hex[:8]}"
    proc = start_emulator(name)
    out = tmp_path / "cut.h5"

    def kill_later():
        # once the first step is on disk (the archive grows past its header), kill the
        # emulator a second into the next step
        deadline = time.monotonic() + 120
        while time.monotonic() < deadline:
            if out.exists() and out.stat().st_size > 300_000:
                break
            time.sleep(0.05)
        time.sleep(1.0)
        proc.kill()

    threading.Thread(target=kill_later, daemon=True).start()
    try:
        with LslRig(name) as rig, pytest.raises(RigFault) as stopped:
            record_sweep(load_protocol(SMOKE), out, rig=rig)
    finally:
        proc.kill()
        proc.wait(timeout=10)
    # a lost stream, or silence (a gap longer than max_gap_s past late_s), or, if the machine
    # was too loaded to keep up before the kill, another timing fault: a fault, ramped down
    reason = stopped.value.reason
    assert any(why in reason for why in ("was lost", "consecutive samples", "missing")), reason
    info = read_info(out)  # the archive opens, keeps what was completed, and says why it stopped
    assert not info.complete and info.abort_reason and info.abort_kind == "fault"
    assert all(s.n_samples > 0 for s in info.steps)
    import h5py

    with h5py.File(out, "r") as f:
        ramp = f["abort/command_mps"][()]
        assert abs(ramp[-1]) < 0.01 * np.max(np.abs(ramp))  # the command ended at rest


def test_without_pylsl_the_lsl_rig_says_how_to_install_it(monkeypatch, tmp_path, capsys):
    monkeypatch.setitem(sys.modules, "pylsl", None)  # import pylsl now fails
    out = tmp_path / "x.h5"
    code = main(["sweep", str(SMOKE), "--rig", "lsl", "--out", str(out)])
    err = capsys.readouterr().err.strip().splitlines()
    assert code == 2 and len(err) == 1
    assert "pip install 'sysid_jms[lsl]'" in err[0]
    assert not out.exists()
    # and nothing else breaks: the simulated rig still sweeps
    assert main(["sweep", str(SMOKE), "--out", str(out)]) == 0


def test_measurements_are_placed_by_time_with_the_clock_error_taken_from_the_echoed_index():
    # a clock-offset estimate 0.7 samples off (as LSL's is by tens of microseconds on
    # some machines) puts every sample one slot early by its time stamp alone
    fs, t0, n = 5000.0, 100.0, 400
    rig = LslRig("unused")
    rig._time_correction = lambda force=False: -0.7 / fs
    rng = np.random.default_rng(3)
    true = np.arange(n)
    stamps = t0 + (true + rng.normal(0.0, 0.03, n)) / fs  # jitter: 3 % of a sample
    by_time, _ = rig._slots(stamps, np.full(n, -1.0), t0, fs)  # the rig echoes no index
    assert np.array_equal(by_time, true - 1)
    placed, moved = rig._slots(stamps, true.astype(float), t0, fs)
    assert np.array_equal(placed, true) and moved == n
    # an index that disagrees with the time stamps (beyond _SNAP_S, or at random) is
    # not trusted: the time stamps place the samples, and the mismatches get counted
    assert np.array_equal(rig._slots(stamps, true + 50.0, t0, fs)[0], true - 1)
    noise = rng.integers(-3, 4, n).astype(float)
    assert np.array_equal(rig._slots(stamps, true + noise, t0, fs)[0], true - 1)


def test_a_labs_own_liblsl_configuration_is_left_alone(tmp_path, monkeypatch):
    from types import SimpleNamespace

    from sysid_jms.acquisition.lsl import _quiet_liblsl

    calls = []
    fake = SimpleNamespace(
        lib=SimpleNamespace(lib=SimpleNamespace(lsl_set_config_content=calls.append))
    )
    monkeypatch.chdir(tmp_path)
    monkeypatch.setenv("HOME", str(tmp_path))
    monkeypatch.delenv("LSLAPICFG", raising=False)
    _quiet_liblsl(fake)
    assert calls == [b"[log]\nlevel = -3\n"]
    (tmp_path / "lsl_api.cfg").write_text("[ports]\nMulticastPort = 16571\n")
    _quiet_liblsl(fake)  # the lab's file rules, log level included
    monkeypatch.setenv("LSLAPICFG", str(tmp_path / "lsl_api.cfg"))
    (tmp_path / "lsl_api.cfg").unlink()
    _quiet_liblsl(fake)
    assert len(calls) == 1
    _quiet_liblsl(SimpleNamespace())  # a stand-in without liblsl: nothing to do


def test_ctrl_c_stops_the_emulator_at_once_and_liblsl_logs_nothing(tmp_path):
    pytest.importorskip("pylsl")
    import signal

    env = {k: v for k, v in os.environ.items() if k != "LSLAPICFG"}
    env["HOME"] = str(tmp_path)  # no lsl_api.cfg of a lab's, here or in ~/lsl_api
    proc = subprocess.Popen(
        [sys.executable, "-m", "sysid_jms", "rig-emulator", "--name", f"t_{uuid.uuid4().hex[:8]}"],
        cwd=tmp_path,
        env=env,
        stderr=subprocess.PIPE,
        text=True,
        preexec_fn=lambda: signal.signal(signal.SIGINT, signal.SIG_DFL),  # as a terminal's
    )
    try:
        first = proc.stderr.readline()
        assert first.startswith("rig emulator: streams"), first  # waiting for a sweep
        time.sleep(0.5)
        proc.send_signal(signal.SIGINT)
        _, err = proc.communicate(timeout=10)  # it used to wait in liblsl for an hour
    finally:
        proc.kill()
        proc.wait(timeout=10)
    # only the emulator's own lines: liblsl says "( INFO) Loaded default config" otherwise
    assert proc.returncode == 0 and err == "rig emulator: stopped\n"
