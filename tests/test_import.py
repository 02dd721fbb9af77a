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
    """A sweep of the smoke protocol recorded here, sampled at 1 kHz.

    What is imported from it does not depend on the rate; at 1 kHz it is a
    fifth of the rows that each test writes to a CSV or MAT file and reads back.
    """
    folder = tmp_path_factory.mktemp("imp")
    text = (PROTOCOLS / "smoke.toml").read_text()
    assert "sample_rate_hz = 5000.0" in text
    protocol = folder / "smoke.toml"
    protocol.write_text(text.replace("sample_rate_hz = 5000.0", "sample_rate_hz = 1000.0"))
    path = folder / "native.h5"
    record_sweep(load_protocol(protocol), path, rig=SimulatedRig(seed=8))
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


# -- the planned window: the steady part of each step, to the sample (#14, item 5) -------------

STEP_RATE = 2000.0
#: (frequency [Hz], rest before [s], ramp in [periods], steady [s], ramp out [periods])
SWEEP = (
    (2.0, 0.0, 0, 3.0, 0),
    (3.0, 0.0, 0, 1.2, 0),  # 3.6 periods, abrupt: the old import planned one of them ("short")
    (5.0, 0.25, 0, 1.0, 0),  # rest (frequency_hz 0), then an abrupt start
    (7.0, 0.0, 1, 0.8, 0),  # a one-period ramp in
    (11.0, 0.0, 2, 0.8, 1),  # ramps of two periods in and one out
)


def known_gain(f):
    return {
        "tension": 120.0 * np.exp(-0.03j * f) / (1 + 1j * f / 20.0),
        "position": 1.0 / (2j * np.pi * f),
    }


def stepped_sine(seed=0, amplitude=0.01):
    """A sweep through known gains, white noise on every channel (the command too).

    Returns the frame and, for each step, its rows and envelope (0 at rest, 1 steady).
    """
    rng = np.random.default_rng(seed)
    parts, envelopes = [], []
    for f, rest, ramp_in, hold, ramp_out in SWEEP:
        period = STEP_RATE / f
        n_rest, n_hold = round(rest * STEP_RATE), round(hold * STEP_RATE)
        n_in, n_out = round(ramp_in * period), round(ramp_out * period)
        env = np.concatenate(
            [
                np.zeros(n_rest),
                np.arange(1, n_in + 1) / (n_in + 1),
                np.ones(n_hold),
                np.arange(n_out, 0, -1) / (n_out + 1),
            ]
        )
        k = np.arange(env.size)
        phase = 2 * np.pi * f * (k - n_rest) / STEP_RATE + 0.7
        u = amplitude * env
        h = known_gain(f)
        start = sum(p.shape[0] for p in parts)
        parts.append(
            pd.DataFrame(
                {
                    "time_s": (start + k) / STEP_RATE,
                    "frequency_hz": np.where(k < n_rest, 0.0, f),
                    "command_mps": u * np.sin(phase) + 1e-5 * rng.standard_normal(k.size),
                    "tension_n": 40.0
                    + u * abs(h["tension"]) * np.sin(phase + np.angle(h["tension"]))
                    + 0.05 * rng.standard_normal(k.size),
                    "position_m": u * abs(h["position"]) * np.sin(phase + np.angle(h["position"]))
                    + 1e-7 * rng.standard_normal(k.size),
                }
            )
        )
        envelopes.append(env)
    return pd.concat(parts, ignore_index=True), envelopes


def step_flags(frf, i):
    """The flags of step i of an FRF: a tuple per step, or per output (either level a dict)."""
    flags = frf.flags[frf.output] if isinstance(frf.flags, dict) else frf.flags
    flags = flags[i]
    return set(flags[frf.output] if isinstance(flags, dict) else flags)


def test_a_step_of_a_few_periods_is_estimated_and_only_ramps_are_left_out(tmp_path):
    frame, envelopes = stepped_sine()
    src = write(tmp_path, frame, "sweep.csv")
    out = tmp_path / "sweep.h5"
    assert main(["import", str(src), "--alpha", "0", "--out", str(out)]) == 0
    steps = read_info(out).steps
    assert [s.frequency_hz for s in steps] == [f for f, *_ in SWEEP]
    assert [s.n_samples for s in steps] == [e.size for e in envelopes]  # rest joins its step
    for step, env, (f, *_) in zip(steps, envelopes, SWEEP, strict=True):
        a, b = step.planned_window
        period = STEP_RATE / f
        steady = np.flatnonzero(env == 1.0)
        # nothing of a ramp (or rest) below 99 % of the steady amplitude is planned...
        assert env[a] >= 0.99 and env[b - 1] >= 0.99, (f, a, b)
        # ...and all the steady rows are, but for a tenth of a period where a ramp ends
        margin = 0.1 * period if steady[0] > 0 else 0
        assert a <= steady[0] + margin and b >= steady[-1] + 1 - 0.1 * period, (f, a, b)
        if env[0] == 1.0 and env[-1] == 1.0:  # abrupt start and end: every row
            assert (a, b) == (0, step.n_samples)
    assert steps[2].planned_window[0] == round(0.25 * STEP_RATE)  # the rest, and only it

    estimates = estimate_archive(out)
    assert [e.output for e in estimates] == ["tension", "position"]
    for frf in estimates:
        for i, (f, *_) in enumerate(SWEEP):
            assert "short" not in step_flags(frf, i), (frf.output, f)
            assert np.isfinite(frf.value[i]) and np.isfinite(frf.sigma[i]) and frf.sigma[i] > 0
            error = abs(frf.value[i] - known_gain(f)[frf.output])
            assert error < 4 * frf.sigma[i], (frf.output, f, error / frf.sigma[i])
        three = list(frf.frequency_hz).index(3.0)
        assert frf.n_used[three] >= 2 * STEP_RATE / 3.0  # most of its 3.6 periods


def ramped_command(f, n_rest, n_ramp, n_hold, rng, noise, shape):
    """A command as the protocols make it (the velocity of a displacement ramped linearly),
    or a sine under a linear or raised-cosine envelope; with white noise and an offset.

    Returns the command, its envelope, and how far the command is from its steady
    state at each sample, relative to the amplitude (noise aside).
    """
    k = np.arange(n_rest + n_ramp + n_hold)
    env = np.clip((k - n_rest + 1) / (n_ramp + 1), 0.0, 1.0) if n_ramp else 1.0 * (k >= n_rest)
    if shape == "cos":
        env = 0.5 - 0.5 * np.cos(np.pi * env)
    phase = 2 * np.pi * f * (k - n_rest) / STEP_RATE + rng.uniform(0, 2 * np.pi)
    if shape == "native":
        c = env * np.cos(phase) + np.gradient(env) * STEP_RATE / (2 * np.pi * f) * np.sin(phase)
        off = np.abs(c - np.cos(phase))
    else:
        c = env * np.sin(phase)
        off = np.abs(c - np.sin(phase))
    return 0.01 * c + 0.002 + 0.01 * noise * rng.standard_normal(k.size), env, off


@pytest.mark.parametrize("shape", ["linear", "cos", "native"])
@pytest.mark.parametrize("noise", [0.0, 1e-3, 1e-2])
@pytest.mark.parametrize(("f", "ramp_periods"), [(3.0, 0), (3.0, 1), (20.0, 0.5), (20.0, 3)])
def test_the_steady_part_of_a_command_is_found_to_the_sample(f, ramp_periods, noise, shape):
    """What is planned is steady to within the tolerance (0.5 %) and the noise, and about
    all that is steady is planned: through a command's noise (1 % of its amplitude, as a
    measured command may have), its offset, and ramps of any shape or length."""
    from sysid_jms.archive.steady_window import steady_part as _steady_part

    rng = np.random.default_rng(round(f * 1000 + ramp_periods * 10 + noise * 1e4))
    period = STEP_RATE / f
    n_ramp = round(ramp_periods * period)
    n_rest = 0 if n_ramp else round(0.4 * period)  # else an abrupt start after rest
    c, env, off = ramped_command(f, n_rest, n_ramp, round(3.3 * period), rng, noise, shape)
    lo, hi = _steady_part(c, np.arange(c.size) / STEP_RATE, f)
    assert hi == c.size  # an abrupt end keeps the partial period too
    assert off[lo:hi].max() <= 0.006 + 5 * noise, (lo, off[lo:hi].argmax())
    steady = int(np.flatnonzero(env >= 0.995)[0])
    assert lo <= steady + (0.15 if noise < 1e-2 else 0.3) * period, (lo, steady)
    if not ramp_periods:  # the rest is left out, to a sample or two (or near a zero crossing)
        assert abs(lo - n_rest) <= (2 if noise < 1e-2 else 0.15 * period), (lo, n_rest)


def test_a_step_without_ramps_is_planned_whole_and_a_ramp_out_is_left_out():
    """Every row of a step that starts and ends abruptly; a ramp out as a ramp in."""
    from sysid_jms.archive.steady_window import steady_part as _steady_part

    rng = np.random.default_rng(4)
    for f in (0.8, 3.0, 45.0, 190.0):
        period = STEP_RATE / f
        n = round(3.2 * period)
        c = 0.01 * np.sin(2 * np.pi * f * np.arange(n) / STEP_RATE + 2.0)
        c += 1e-5 * rng.standard_normal(n)
        assert _steady_part(c, np.arange(n) / STEP_RATE, f) == (0, n)
        n_ramp = round(period)
        c, env, off = ramped_command(f, 0, n_ramp, n, rng, 1e-3, "native")
        lo, hi = _steady_part(c[::-1], np.arange(c.size) / STEP_RATE, f)
        assert lo == 0 and off[::-1][:hi].max() <= 0.011, f
        assert hi >= c.size - n_ramp - 0.15 * period, (f, hi, c.size - n_ramp)
