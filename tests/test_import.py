"""Import of CSV and MAT recordings: steps with and without frequency_hz, and clear errors."""

from __future__ import annotations

import numpy as np
import pandas as pd
import pytest
import scipy.io
from helpers import PROTOCOLS
from hypothesis import given, settings
from hypothesis import strategies as st

from sysid_jms.acquisition import SimulatedRig
from sysid_jms.archive import iter_steps, read_info, record_sweep
from sysid_jms.archive.importer import import_recording
from sysid_jms.cli import main
from sysid_jms.exceptions import RecordingFormatError
from sysid_jms.excitation import load_protocol
from sysid_jms.frf import estimate_archive


@pytest.fixture(scope="module")
def native(tmp_path_factory):
    path = tmp_path_factory.mktemp("imp") / "native.h5"
    record_sweep(load_protocol(PROTOCOLS / "smoke.toml"), path, rig=SimulatedRig(seed=8))
    return path


def as_frame(archive, with_frequency=True):
    parts = []
    for step, d in iter_steps(archive):
        part = {
            "time_s": d["time_s"],
            "command_mps": d["command_mps"],
            "tension_n": d["tension_n"],
            "position_m": d["position_m"],
        }
        if with_frequency:
            part["frequency_hz"] = np.full(d["time_s"].size, step.frequency_hz)
        parts.append(pd.DataFrame(part))
    return pd.concat(parts, ignore_index=True)


@pytest.mark.parametrize("with_frequency", [True, False])
def test_csv_import_reproduces_the_native_frf(native, tmp_path, with_frequency, capsys):
    src = tmp_path / "rec.csv"
    as_frame(native, with_frequency).to_csv(src, index=False, float_format="%.17g")
    out = tmp_path / "imported.h5"
    assert main(["import", str(src), "--alpha", "1.5", "--out", str(out)]) == 0
    assert "imported 5 steps" in capsys.readouterr().out
    info = read_info(out)
    assert info.complete and info.imported and info.alpha == 1.5
    want = [s.frequency_hz for s in read_info(native).steps]
    np.testing.assert_allclose([s.frequency_hz for s in info.steps], want, rtol=1e-6)
    total = sum(s.n_samples for s in info.steps)
    assert total == sum(s.n_samples for s in read_info(native).steps)  # every row kept
    mine = estimate_archive(out)
    ref = estimate_archive(native)
    for a, b in zip(mine, ref, strict=True):
        assert a.ok.all()
        assert np.all(np.abs(a.value - b.value) < 3 * np.hypot(a.sigma, b.sigma))


def test_import_keeps_the_source_hash(native, tmp_path):
    import hashlib

    import h5py

    src = tmp_path / "rec.csv"
    as_frame(native).to_csv(src, index=False)
    out = import_recording(src, alpha=1.5, out=tmp_path / "x.h5")
    with h5py.File(out, "r") as f:
        assert f.attrs["source_sha256"] == hashlib.sha256(src.read_bytes()).hexdigest()
        assert f.attrs["imported"]


def test_mat_import(native, tmp_path):
    frame = as_frame(native)
    src = tmp_path / "rec.mat"
    scipy.io.savemat(src, {k: frame[k].to_numpy() for k in frame.columns})
    out = import_recording(src, alpha=1.5, out=tmp_path / "m.h5")
    assert len(read_info(out).steps) == 5


def test_mat73_import_equals_the_mat7_import(native, tmp_path):
    """MAT v7.3 is HDF5: a 512-byte header, one dataset per variable, stored 1 x N."""
    import h5py

    frame = as_frame(native)
    v7 = tmp_path / "rec7.mat"
    scipy.io.savemat(v7, {k: frame[k].to_numpy() for k in frame.columns})
    v73 = tmp_path / "rec73.mat"
    with h5py.File(v73, "w", userblock_size=512) as f:
        for k in frame.columns:
            f.create_dataset(k, data=frame[k].to_numpy()[None, :])
            f[k].attrs["MATLAB_class"] = np.bytes_("double")
        f.create_dataset("note", data=np.frombuffer(b"rig 2", dtype=np.uint8)[None, :])
        f["note"].attrs["MATLAB_class"] = np.bytes_("char")
    with open(v73, "r+b") as raw:  # MATLAB's header text
        raw.write(b"MATLAB 7.3 MAT-file, Platform: GLNXA64".ljust(116))
    a = estimate_archive(import_recording(v7, alpha=1.5, out=tmp_path / "a.h5"))
    b = estimate_archive(import_recording(v73, alpha=1.5, out=tmp_path / "b.h5"))
    for x, y in zip(a, b, strict=True):
        assert np.array_equal(x.value, y.value) and np.array_equal(x.sigma, y.sigma)


def write(tmp_path, frame, name="bad.csv"):
    path = tmp_path / name
    frame.to_csv(path, index=False)
    return path


@pytest.mark.parametrize(
    ("edit", "needle"),
    [
        (lambda f: f.drop(columns=["tension_n"]), "missing column(s) tension_n"),
        (lambda f: f.assign(time_s=f["time_s"].iloc[::-1].to_numpy()), "not increasing"),
        (lambda f: f.assign(time_s=f["time_s"] * (1 + 0.5 * (f.index > 100))), "irregular"),
        (lambda f: f.assign(position_m=f["position_m"].where(f.index != 50)), "NaN"),
        (lambda f: f.iloc[:3000].assign(frequency_hz=2.0), "found 1 step(s)"),
        (lambda f: f.iloc[:0], "no data rows"),
    ],
)
def test_bad_recordings_are_refused_and_nothing_is_written(native, tmp_path, edit, needle, capsys):
    src = write(tmp_path, edit(as_frame(native)))
    out = tmp_path / "out.h5"
    assert main(["import", str(src), "--alpha", "0", "--out", str(out)]) == 2
    err = capsys.readouterr().err
    assert needle in err and len(err.strip().splitlines()) == 1
    assert not out.exists()
    assert not list(tmp_path.glob(".*partial"))


def test_empty_and_unknown_files(tmp_path):
    empty = tmp_path / "e.csv"
    empty.write_text("")
    with pytest.raises(RecordingFormatError, match="empty"):
        import_recording(empty, alpha=0.0, out=tmp_path / "o.h5")
    text = tmp_path / "r.txt"
    text.write_text("x")
    with pytest.raises(RecordingFormatError, match=".csv or .mat"):
        import_recording(text, alpha=0.0, out=tmp_path / "o.h5")
    garbage = tmp_path / "g.mat"
    garbage.write_bytes(b"not a mat file at all" * 10)
    with pytest.raises(RecordingFormatError, match="not a readable MAT"):
        import_recording(garbage, alpha=0.0, out=tmp_path / "o.h5")


def test_import_never_overwrites(native, tmp_path):
    src = write(tmp_path, as_frame(native), "ok.csv")
    out = tmp_path / "exists.h5"
    out.write_bytes(b"precious")
    assert main(["import", str(src), "--alpha", "1.5", "--out", str(out)]) == 2
    assert out.read_bytes() == b"precious"


@settings(max_examples=12)
@given(
    st.lists(st.floats(0.8, 60.0), min_size=2, max_size=4, unique=True).filter(
        lambda fs: min(abs(a / b - 1) for a in fs for b in fs if a != b) > 0.1
    ),
    st.integers(0, 2**16),
)
def test_steps_found_from_the_command_match_the_frequency_column(tmp_path_factory, freqs, seed):
    rng = np.random.default_rng(seed)
    fs = 2000.0
    parts, t0 = [], 0.0
    for f in freqs:
        n = int(fs * max(1.0, 6 / f))
        t = t0 + np.arange(n) / fs
        ramp = np.minimum(1.0, np.minimum(np.arange(n), n - 1 - np.arange(n)) / (0.2 * n))
        u = 0.01 * ramp * np.sin(2 * np.pi * f * (t - t0))
        parts.append(
            pd.DataFrame(
                {
                    "time_s": t,
                    "frequency_hz": f,
                    "command_mps": u,
                    "tension_n": 30 + 100 * u + 0.01 * rng.standard_normal(n),
                    "position_m": 1e-3 * u,
                }
            )
        )
        t0 = t[-1] + 1 / fs
    frame = pd.concat(parts, ignore_index=True)
    d = tmp_path_factory.mktemp("h")
    a = import_recording(write(d, frame, "a.csv"), alpha=0.0, out=d / "a.h5")
    b = import_recording(
        write(d, frame.drop(columns=["frequency_hz"]), "b.csv"), alpha=0.0, out=d / "b.h5"
    )
    fa = [s.frequency_hz for s in read_info(a).steps]
    fb = [s.frequency_hz for s in read_info(b).steps]
    np.testing.assert_allclose(fb, fa, rtol=1e-4)
    assert sum(s.n_samples for s in read_info(b).steps) == len(frame)


# -- what estimate could not use is refused at import, with one line --------------------------


def sine_recording(fs=2000.0, freqs=(3.0, 11.0), cycles=12, amplitude=0.01, with_frequency=True):
    parts, t0 = [], 0.0
    for f in freqs:
        n = max(int(fs * cycles / f), 4)
        t = t0 + np.arange(n) / fs
        u = amplitude * np.sin(2 * np.pi * f * (t - t0))
        part = {"time_s": t, "command_mps": u, "tension_n": 30 + 100 * u, "position_m": 1e-3 * u}
        if with_frequency:
            part["frequency_hz"] = np.full(n, f)
        parts.append(pd.DataFrame(part))
        t0 = t[-1] + 1 / fs
    return pd.concat(parts, ignore_index=True)


@pytest.mark.parametrize(
    ("frame", "needle"),
    [
        (sine_recording(amplitude=0.0), "the command is constant"),
        (sine_recording().assign(command_mps=0.25), "the command is constant"),
        (sine_recording(freqs=(3.0, 1000.0)), "below Nyquist (1000 Hz)"),
        (sine_recording().assign(frequency_hz=lambda d: -d["frequency_hz"]), "must be 0 (rest)"),
        (sine_recording(fs=50.0, freqs=(1.0, 3.0)), "sampled at 100 Hz to 1e+06 Hz"),
        (
            sine_recording().assign(time_s=lambda d: np.arange(len(d)) * 2e-304),
            "the sample interval is 2e-304 s",
        ),
        (sine_recording(fs=2e6, freqs=(3e4, 1e5), cycles=3), "sampled at 100 Hz to 1e+06 Hz"),
        (
            sine_recording().assign(frequency_hz=lambda d: d["frequency_hz"].replace(11.0, 0.05)),
            "shorter than one period at 0.05 Hz",
        ),
    ],
)
def test_recordings_estimate_could_not_use_are_refused(tmp_path, capsys, frame, needle):
    src = write(tmp_path, frame)
    out = tmp_path / "out.h5"
    assert main(["import", str(src), "--alpha", "1.5", "--out", str(out)]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith("error: ") and needle in err[0], err
    assert not out.exists() and not list(tmp_path.glob(".*"))


@pytest.mark.parametrize("alpha", [float("nan"), -0.5, 1e300])
def test_alpha_outside_the_protocols_range_is_refused(tmp_path, alpha):
    src = write(tmp_path, sine_recording())
    with pytest.raises(RecordingFormatError, match="alpha must be from 0 to"):
        import_recording(src, alpha=alpha, out=tmp_path / "o.h5")


def test_mat73_variables_are_checked_before_they_are_read(tmp_path):
    import h5py

    frame = sine_recording()
    for name, forge in {
        "matrix": lambda f: f.create_dataset("tension_n", data=np.zeros((3, len(frame)))),
        "unallocated": lambda f: f.create_dataset(
            "tension_n", shape=(1, 10**8), dtype="f8", chunks=(1, 2**20)
        ),
    }.items():
        src = tmp_path / f"{name}.mat"
        with h5py.File(src, "w", userblock_size=512) as f:
            for k in frame.columns:
                if k != "tension_n":
                    f.create_dataset(k, data=frame[k].to_numpy()[None, :])
            forge(f)
        with pytest.raises(RecordingFormatError, match="not a vector|more than it stores"):
            import_recording(src, alpha=1.5, out=tmp_path / f"{name}.h5")
        assert not (tmp_path / f"{name}.h5").exists()


@settings(max_examples=30)
@given(
    fs=st.sampled_from([100.0, 1000.0, 5000.0, 100.0, 1000.0, 5000.0, 60.0, 2e6]),
    fractions=st.lists(st.floats(1e-3, 0.19), min_size=2, max_size=3),  # of Nyquist
    amplitude=st.sampled_from([0.0, 1e-300, 1e-6, 0.01, 0.01, 1.0]),
    scale=st.sampled_from([1e-300, 1.0, 1.0, 1.0, 1e3, 1e200]),
    with_frequency=st.booleans(),
)
def test_every_accepted_import_estimates_without_crashing(
    tmp_path_factory, fs, fractions, amplitude, scale, with_frequency
):
    """Imports are refused (one line) or estimate runs on them (0, or 2 with one line)."""
    import contextlib
    import io

    folder = tmp_path_factory.mktemp("acc")
    freqs = [max(x * fs / 2, fs * 12 / 20_000) for x in fractions]  # <= 20 000 rows a step
    with np.errstate(all="ignore"):
        frame = sine_recording(fs, tuple(freqs), 12, amplitude, with_frequency)
        frame["tension_n"] *= scale
    src = write(folder, frame, "rec.csv")
    out = folder / "rec.h5"
    for argv in (
        ["import", str(src), "--alpha", "1.5", "--out", str(out)],
        ["estimate", str(out), "--out", str(folder / "frf.csv")],
    ):
        err = io.StringIO()
        with contextlib.redirect_stderr(err), contextlib.redirect_stdout(io.StringIO()):
            code = main(argv)
        lines = err.getvalue().strip().splitlines()
        assert code in (0, 2), (argv, code, err.getvalue())
        if code == 2:
            assert len(lines) == 1 and lines[0].startswith("error: "), lines
            break


def test_an_import_refuses_steps_longer_than_an_archive_step_holds(tmp_path, monkeypatch, capsys):
    """The reader refuses a step of more than MAX_SAMPLES (a protocol's most); so does an import."""
    import sysid_jms.archive.importer as importer
    from sysid_jms.archive import MAX_SAMPLES
    from sysid_jms.excitation.sequence import MAX_STEP_SAMPLES

    assert MAX_SAMPLES == MAX_STEP_SAMPLES == 10_000_000
    frame = sine_recording()  # steps of 8000 and 2181 rows
    src = write(tmp_path, frame)
    monkeypatch.setattr(importer, "MAX_SAMPLES", 5000)  # stands for 10^7 (a 400 MB CSV)
    out = tmp_path / "out.h5"
    assert main(["import", str(src), "--alpha", "1.5", "--out", str(out)]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith("error: "), err
    assert "step 0 (rows 1 to 8000): 8000 samples; an archive's step holds at most 5000" in err[0]
    assert not out.exists()
    monkeypatch.setattr(importer, "MAX_SAMPLES", 8000)  # the cap itself is allowed
    assert main(["import", str(src), "--alpha", "1.5", "--out", str(out)]) == 0
    assert [s.n_samples for s in read_info(out).steps] == [8000, len(frame) - 8000]
