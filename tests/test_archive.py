"""The HDF5 archive: schema, plain content, refusal to overwrite, resume, a real kill -9."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time

import h5py
import numpy as np
import pytest
from helpers import PROTOCOLS, ROOT, protocol_text

from sysid_jms.acquisition import CHANNELS, SimulatedRig
from sysid_jms.archive import SCHEMA_VERSION, read_info, read_step, record_sweep
from sysid_jms.cli import main
from sysid_jms.exceptions import ArchiveError, SafetyAbort
from sysid_jms.excitation import build_sequence, load_protocol, parse_protocol

SMOKE = PROTOCOLS / "smoke.toml"


@pytest.fixture(scope="module")
def smoke_archive(tmp_path_factory):
    path = tmp_path_factory.mktemp("arch") / "smoke.h5"
    record_sweep(load_protocol(SMOKE), path, rig=SimulatedRig(seed=5), seed=5)
    return path


def test_archive_holds_protocol_parameters_and_every_step(smoke_archive):
    info = read_info(smoke_archive)
    assert info.complete and info.abort_reason is None
    assert info.schema_version == SCHEMA_VERSION and info.seed == 5
    assert info.alpha == 1.5 and info.sample_rate_hz == 5000.0
    seq = build_sequence(load_protocol(SMOKE))
    assert [s.frequency_hz for s in info.steps] == [s.frequency_hz for s in seq.steps]
    assert [s.n_samples for s in info.steps] == [s.n_samples for s in seq.steps]
    rec = SimulatedRig(seed=5).play(seq, 2)
    data = read_step(smoke_archive, 2)
    for ch in CHANNELS:
        assert np.array_equal(data[ch], getattr(rec, ch)), ch
    with h5py.File(smoke_archive, "r") as f:
        assert f["protocol"][()].decode() == SMOKE.read_text()
        assert f["nominal_parameters"].attrs["k_ag"] == 13700.0
        assert json.loads(f["rig"].attrs["description"])["specimen_name"] == "elbow_mech"
        assert f.attrs["created_utc"].endswith("+00:00")
        ds = f["steps/0002/tension_n"]
        assert ds.dtype == np.float64 and ds.attrs["units"] == "N"
        assert ds.compression == "gzip" and ds.fletcher32


def test_archive_holds_nothing_but_numbers_and_text(smoke_archive):
    plain = (str, bytes, int, float, bool, np.integer, np.floating, np.bool_)

    def visit(name, obj):
        for value in obj.attrs.values():
            assert isinstance(value, plain), (name, type(value))
        if isinstance(obj, h5py.Dataset):
            assert obj.dtype.kind in "fiub" or h5py.check_string_dtype(obj.dtype), name

    with h5py.File(smoke_archive, "r") as f:
        f.visititems(visit)


def test_refuses_to_overwrite_and_leaves_the_file_untouched(smoke_archive, tmp_path, capsys):
    before = smoke_archive.read_bytes()
    code = main(["sweep", str(SMOKE), "--out", str(smoke_archive)])
    assert code == 2 and "refusing to overwrite" in capsys.readouterr().err
    assert smoke_archive.read_bytes() == before
    with pytest.raises(ArchiveError, match="already complete"):
        record_sweep(load_protocol(SMOKE), smoke_archive, rig=SimulatedRig(), resume=True)
    assert smoke_archive.read_bytes() == before
    other = tmp_path / "other.h5"
    other.write_bytes(b"not hdf5 at all")
    assert main(["info", str(other)]) == 2
    assert "not a readable HDF5 archive" in capsys.readouterr().err
    assert other.read_bytes() == b"not hdf5 at all"


def test_info_json(smoke_archive, capsys):
    assert main(["info", str(smoke_archive), "--json"]) == 0
    d = json.loads(capsys.readouterr().out)
    for key in ("schema_version", "complete", "alpha", "sample_rate_hz", "steps", "abort_reason"):
        assert key in d
    assert d["complete"] is True and d["abort_reason"] is None
    assert [set(s) >= {"frequency_hz", "n_samples", "flags"} for s in d["steps"]] == [True] * 5


def test_safety_abort_is_archived_and_reported(tmp_path, capsys):
    text = protocol_text(pretension=40.0, tension=10.0, max_tension=55.0)
    protocol_file = tmp_path / "tight.toml"
    protocol_file.write_text(text)
    rig = SimulatedRig()
    stiff = rig.specimen.replace(
        k_ant=3 * rig.specimen.k_ant, k_ag=3 * rig.specimen.k_ag, k_theta=3 * rig.specimen.k_theta
    )
    out = tmp_path / "abort.h5"
    with pytest.raises(SafetyAbort, match="max_tension_n 55 N"):
        record_sweep(parse_protocol(text), out, rig=SimulatedRig(specimen=stiff))
    info = read_info(out)
    assert not info.complete and "max_tension_n" in info.abort_reason
    with h5py.File(out, "r") as f:
        assert "abort" in f and f["abort"].attrs["reason"].startswith("tension")
        cmd = f["abort/command_mps"][()]
        assert abs(cmd[-1]) < 1e-3 * np.max(np.abs(cmd))
    with pytest.raises(ArchiveError, match="safety abort"):
        record_sweep(parse_protocol(text), out, rig=SimulatedRig(), resume=True)


def test_cli_sweep_abort_exits_3_with_one_line(tmp_path, capsys):
    # the specimen is undamped (Table I) while the nominal model is damped: at its
    # low-frequency pole the tension swings far beyond what was planned
    text = protocol_text(pretension=30.0, tension=6.0, max_tension=38.0, freqs="[3.0, 11.65]")
    text += '\n[rig]\nkind = "sim"\nspecimen = "table1"\n'
    protocol_file = tmp_path / "tight.toml"
    protocol_file.write_text(text)
    out = tmp_path / "run.h5"
    code = main(["sweep", str(protocol_file), "--out", str(out)])
    err = capsys.readouterr().err.strip().splitlines()
    assert code == 3
    assert err[-1].startswith("error: sweep aborted in step ") and "ramped down" in err[-1]
    assert "Traceback" not in "".join(err)
    assert read_info(out).abort_reason


def snapshot(path):
    """Bytes and attributes of every completed step."""
    out = {}
    with h5py.File(path, "r") as f:
        for name, group in f["steps"].items():
            if not group.attrs.get("complete", False):
                continue
            out[name] = (
                {k: (v.tobytes() if hasattr(v, "tobytes") else v) for k, v in group.attrs.items()},
                {ch: group[ch][()].tobytes() for ch in CHANNELS},
            )
    return out


def test_kill_9_mid_sweep_then_info_and_resume(tmp_path):
    out = tmp_path / "run.h5"
    protocol = PROTOCOLS / "elbow_fe_decoupled.toml"
    cmd = [
        sys.executable,
        "-m",
        "sysid_jms",
        "sweep",
        str(protocol),
        "--out",
        str(out),
        "--seed",
        "11",
        "--speed",
        "40",
    ]
    proc = subprocess.Popen(cmd, cwd=ROOT, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    try:
        deadline = time.monotonic() + 60
        while time.monotonic() < deadline:  # wait for a few steps on disk
            if out.exists() and out.stat().st_size > 1_500_000:
                break
            assert proc.poll() is None, "sweep ended before it could be killed"
            time.sleep(0.05)
        os.kill(proc.pid, signal.SIGKILL)
        proc.wait(timeout=10)
    finally:
        if proc.poll() is None:
            proc.kill()
    info = read_info(out)  # the killed file opens
    assert not info.complete and info.abort_reason is None
    done = len(info.steps)
    assert 1 <= done < 24
    before = snapshot(out)
    assert len(before) == done
    assert main(["sweep", str(protocol), "--out", str(out), "--resume"]) == 0
    after = snapshot(out)
    info = read_info(out)
    assert info.complete and len(info.steps) == 24 and info.seed == 11
    for name, value in before.items():
        assert after[name] == value, f"completed step {name} changed on resume"
    # the resumed steps are those an uninterrupted sweep would have recorded
    seq = build_sequence(load_protocol(protocol))
    last = SimulatedRig(seed=11).play(seq, 23)
    assert np.array_equal(read_step(out, 23)["tension_n"], last.tension_n)


def test_readme_sweep_produces_a_complete_archive(tmp_path, capsys):
    out = tmp_path / "run.h5"
    code = main(["sweep", str(PROTOCOLS / "elbow_fe_decoupled.toml"), "--out", str(out)])
    captured = capsys.readouterr()
    assert code == 0, captured.err
    assert "complete, 24 steps" in captured.out
    assert main(["info", str(out), "--json"]) == 0
    d = json.loads(capsys.readouterr().out)
    freqs = [s["frequency_hz"] for s in d["steps"]]
    assert d["complete"] and len(freqs) >= 20
    assert min(freqs) == pytest.approx(1.0) and max(freqs) == pytest.approx(80.0)


def test_unknown_rig_and_bad_seed_are_clean_errors(tmp_path, capsys):
    out = tmp_path / "x.h5"
    assert main(["sweep", str(SMOKE), "--out", str(out), "--rig", "usb"]) == 2
    assert "unknown rig 'usb'" in capsys.readouterr().err
    assert main(["sweep", str(SMOKE), "--out", str(out), "--seed", "-1"]) == 2
    assert not out.exists()


@pytest.mark.parametrize("name", ["elbow_fe_dedicated_example", "elbow_fe_decoupled_example"])
def test_shipped_example_archives_still_read(name):
    """The archives in data/ are fixtures of the schema: they must keep reading."""
    from sysid_jms.frf import estimate_archive

    path = ROOT / "data" / f"{name}.h5"
    info = read_info(path)
    assert info.complete and info.schema_version == 1 and len(info.steps) == 16
    tension, position = estimate_archive(path)
    assert tension.ok.all() and position.ok.all()
