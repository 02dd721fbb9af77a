"""FrequencyResponse records, their CSV/HDF5 files, and `sysid-jms estimate`."""

from __future__ import annotations

import control
import numpy as np
import pandas as pd
import pytest
from helpers import PROTOCOLS

from sysid_jms.acquisition import SimulatedRig
from sysid_jms.archive import record_sweep
from sysid_jms.cli import main
from sysid_jms.exceptions import ArchiveError, InputFileError
from sysid_jms.excitation import load_protocol
from sysid_jms.frf import CSV_COLUMNS, FrequencyResponse, estimate_archive, read_frf, write_frf
from sysid_jms.model import frequency_response


def make(n=3, **over):
    base = dict(
        dataset="d",
        alpha=1.5,
        output="tension",
        frequency_hz=np.array([1.0, 2.0, 3.0])[:n],
        value=np.array([1 + 1j, 2 - 1j, -3 + 0j])[:n],
        sigma=np.array([0.1, 0.2, 0.3])[:n],
        snr_db=np.zeros(n),
        thd_pct=np.zeros(n),
        n_used=np.full(n, 100),
        flags=((), ("slack",), ())[:n],
        step=np.arange(n),
        window_start_s=np.zeros(n),
        window_stop_s=np.ones(n),
    )
    base.update(over)
    return FrequencyResponse(**base)


def test_record_validates_shapes_and_derives_views():
    f = make()
    assert f.magnitude[0] == pytest.approx(np.sqrt(2)) and f.phase_deg[0] == pytest.approx(45.0)
    np.testing.assert_allclose(f.omega, 2 * np.pi * f.frequency_hz)
    assert f.ok.tolist() == [True, False, True] and f.unit == "N s/m"
    lo, hi = f.magnitude_ci95
    assert np.all(lo < f.magnitude) and np.all(hi > f.magnitude)
    with pytest.raises(ValueError, match=r"sigma has shape \(2,\), expected \(3,\)"):
        make(sigma=np.array([0.1, 0.2]))
    with pytest.raises(ValueError, match="unknown output"):
        make(output="torque")
    with pytest.raises(ValueError, match="sigma must be >= 0"):
        make(sigma=np.array([0.1, np.nan, 0.1]))
    with pytest.raises(ValueError):
        f.value[0] = 0  # read-only arrays: the record is frozen


def test_to_frd_and_to_pandas():
    f = make()
    frd = f.to_frd()
    assert isinstance(frd, control.FrequencyResponseData)
    np.testing.assert_allclose(frd.omega, f.omega)
    np.testing.assert_allclose(frd.frdata[0, 0], f.value)
    assert len(f.to_frd(only_ok=True).omega) == 2
    df = f.to_pandas()
    assert tuple(df.columns[: len(CSV_COLUMNS)]) == CSV_COLUMNS
    assert df["flags"].tolist() == ["", "slack", ""]


@pytest.mark.parametrize("suffix", [".csv", ".h5"])
def test_files_round_trip_exactly(tmp_path, suffix):
    frfs = [make(), make(output="position", dataset="e", alpha=0.0)]
    path = write_frf(frfs, tmp_path / f"frf{suffix}")
    back = read_frf(path)
    assert len(back) == 2
    for a, b in zip(frfs, back, strict=True):
        assert (a.dataset, a.output, a.alpha, a.flags) == (b.dataset, b.output, b.alpha, b.flags)
        np.testing.assert_array_equal(a.value, b.value)
        np.testing.assert_array_equal(a.sigma, b.sigma)
    with pytest.raises(InputFileError, match="refusing to overwrite"):
        write_frf(frfs, path)
    with pytest.raises(InputFileError, match=".csv or .h5"):
        write_frf(frfs, tmp_path / "frf.txt")


def test_read_frf_rejects_foreign_files(tmp_path):
    bad = tmp_path / "x.csv"
    bad.write_text("a,b\n1,2\n")
    with pytest.raises(InputFileError, match="missing column"):
        read_frf(bad)
    with pytest.raises(InputFileError, match="no FRF file"):
        read_frf(tmp_path / "none.h5")


@pytest.fixture(scope="module")
def smoke_run(tmp_path_factory):
    path = tmp_path_factory.mktemp("est") / "smoke.h5"
    record_sweep(load_protocol(PROTOCOLS / "smoke.toml"), path, rig=SimulatedRig(seed=2))
    return path


def test_estimate_archive_against_the_specimen(smoke_run):
    tension, position = estimate_archive(smoke_run)
    assert (tension.output, position.output, tension.dataset) == ("tension", "position", "smoke")
    truth = frequency_response(SimulatedRig().specimen, tension.frequency_hz, alpha=1.5)
    for frf, h in ((tension, truth.tension), (position, truth.position)):
        assert frf.ok.all()
        assert np.all(np.abs(frf.value - h) < 4.5 * frf.sigma)
        assert np.all(frf.n_used > 0) and np.all(frf.window_stop_s > frf.window_start_s)


def test_estimate_cli_writes_the_documented_csv(smoke_run, tmp_path, capsys):
    out = tmp_path / "frf.csv"
    assert main(["estimate", str(smoke_run), "--out", str(out)]) == 0
    df = pd.read_csv(out)
    assert tuple(df.columns[: len(CSV_COLUMNS)]) == CSV_COLUMNS
    assert sorted(df["output"].unique()) == ["position", "tension"]
    assert len(df) == 10 and (df["alpha"] == 1.5).all()
    before = out.read_bytes()
    assert main(["estimate", str(smoke_run), "--out", str(out)]) == 2
    assert out.read_bytes() == before
    assert main(["estimate", str(tmp_path / "missing.h5"), "--out", str(tmp_path / "a.csv")]) == 2
    assert "no archive" in capsys.readouterr().err


def test_estimate_needs_a_completed_step(tmp_path):
    from sysid_jms.archive import ArchiveWriter

    w = ArchiveWriter.create(
        tmp_path / "empty.h5",
        protocol=load_protocol(PROTOCOLS / "smoke.toml"),
        n_steps=5,
        rig_description={"kind": "sim"},
        seed=0,
    )
    w.close()
    with pytest.raises(ArchiveError, match="no completed step"):
        estimate_archive(tmp_path / "empty.h5")


def test_synthetic_frf_noise_has_the_stated_sigma():
    from sysid_jms.frf import synthetic_frf
    from sysid_jms.model import preset

    rng = np.random.default_rng(0)
    p = preset("damped")
    f = np.geomspace(1, 80, 2000)
    frf = synthetic_frf(p, f, alpha=1.5, output="tension", rng=rng, relative_sigma=1e-2)
    truth = frequency_response(p, f, alpha=1.5).tension
    z = np.abs(frf.value - truth) ** 2 / frf.sigma**2
    assert z.mean() == pytest.approx(1.0, abs=0.1)
    np.testing.assert_allclose(frf.sigma, 1e-2 * np.abs(truth) + 1e-3)


# -- FRF files: written through sysid_jms._files, read with every type and shape checked -------


@pytest.mark.parametrize("suffix", [".csv", ".h5"])
def test_a_short_step_round_trips(tmp_path, suffix):
    """The estimator's point for a step too short: NaN value, infinite sigma, flagged."""
    short = make(
        value=np.array([1 + 1j, complex(np.nan, np.nan), 2j]),
        sigma=np.array([0.1, np.inf, 0.3]),
        flags=((), ("short",), ()),
    )
    back = read_frf(write_frf([short], tmp_path / f"frf{suffix}"))[0]
    assert back.flags == short.flags and np.isnan(back.value[1]) and np.isinf(back.sigma[1])
    np.testing.assert_array_equal(back.value[[0, 2]], short.value[[0, 2]])


def test_writing_never_follows_a_planted_symlink_or_leaves_a_partial(tmp_path):
    victim = tmp_path / "victim.txt"
    victim.write_text("keep me")
    for suffix in (".csv", ".h5"):
        planted = tmp_path / f"planted{suffix}"
        planted.symlink_to(victim)
        with pytest.raises(InputFileError, match="already exists; refusing to overwrite it"):
            write_frf([make()], planted)
        stale = tmp_path / f".frf{suffix}.partial"  # the old fixed temporary name, planted
        stale.symlink_to(victim)
        assert write_frf([make()], tmp_path / f"frf{suffix}").exists()
        assert stale.is_symlink()
    assert victim.read_text() == "keep me"
    assert not [p for p in tmp_path.iterdir() if p.is_dir()]


def frf_csv(tmp_path, edit):
    path = write_frf([make(), make(output="position")], tmp_path / "ok.csv")
    frame = pd.read_csv(path, keep_default_na=False, dtype=str)
    edit(frame)
    bad = tmp_path / "bad.csv"
    frame.to_csv(bad, index=False)
    return bad


@pytest.mark.parametrize(
    ("edit", "needle"),
    [
        (lambda f: f.__setitem__("frequency_hz", "fast"), "column frequency_hz has a non-numeric"),
        (lambda f: f.__setitem__("n_used", "1.5"), "column n_used must hold whole numbers"),
        (lambda f: f.__setitem__("frequency_hz", "-1"), "frequency_hz must be finite and above 0"),
        (lambda f: f.__setitem__("sigma", "-1"), "sigma must be >= 0"),
        (lambda f: f.__setitem__("re", "nan"), "has a non-finite value or sigma but no flag"),
        (lambda f: f.__setitem__("alpha", ["1", "2"] * 3), "one finite number per dataset"),
        (lambda f: f.__setitem__("output", "torque"), "unknown output"),
    ],
)
def test_forged_csv_frf_files_are_one_line(tmp_path, capsys, edit, needle):
    bad = frf_csv(tmp_path, edit)
    with pytest.raises(InputFileError, match="is not a readable FRF file") as info:
        read_frf(bad)
    assert needle in str(info.value) and len(str(info.value).splitlines()) == 1
    assert main(["fit", str(bad), "--out", str(tmp_path / "FIT.json")]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and needle in err[0]


def h5_forge(tmp_path, forge):
    import h5py

    path = write_frf([make(), make(output="position")], tmp_path / "ok.h5")
    with h5py.File(path, "r+") as f:
        forge(f)
    return path


@pytest.mark.parametrize(
    ("forge", "needle"),
    [
        (lambda f: f.attrs.__setitem__("format", "other"), "HDF5 but not a sysid_jms FRF file"),
        (lambda f: f.attrs.__setitem__("schema_version", 9), "FRF schema version 9"),
        (lambda f: f["frf/000"].attrs.__setitem__("alpha", "x"), "'alpha' must be a number"),
        (
            lambda f: f["frf/000"].attrs.__setitem__("dataset", np.arange(2)),
            "'dataset' must be text",
        ),
        (lambda f: f["frf/000"].attrs.__setitem__("flags", "[1]"), "'flags' must be a JSON list"),
        (
            lambda f: (
                f["frf/000"].__delitem__("sigma"),
                f["frf/000"].create_dataset("sigma", data=np.ones((3, 2))),
            ),
            "'sigma' must be a 1-D",
        ),
        (
            lambda f: (
                f["frf/000"].__delitem__("re"),
                f["frf/000"].create_dataset("re", data=np.ones(4)),
            ),
            "must be a 1-D",
        ),
        (lambda f: f["frf/001"].__delitem__("im"), "'im' is missing"),
        (lambda f: f.__delitem__("frf"), "'frf' is missing"),
        (
            lambda f: (
                f["frf/000"].__delitem__("step"),
                f["frf/000"].create_dataset("step", data=np.ones(3)),
            ),
            "'step' must be a 1-D numeric dataset",
        ),
        (  # a null dataspace (h5py.Empty): no shape at all (was a TypeError traceback)
            lambda f: (
                f["frf/000"].__delitem__("frequency_hz"),
                f["frf/000"].create_dataset("frequency_hz", data=__import__("h5py").Empty("f8")),
            ),
            "'frequency_hz' must be a 1-D dataset of at most 100000 values",
        ),
        (
            lambda f: (
                f["frf/001"].__delitem__("sigma"),
                f["frf/001"].create_dataset("sigma", data=__import__("h5py").Empty("f8")),
            ),
            "'sigma' must be a 1-D numeric dataset of 3 values, got a null dataspace",
        ),
        (
            lambda f: f["frf/000"].attrs.__setitem__("alpha", __import__("h5py").Empty("f8")),
            "'alpha' holds no value (a null dataspace)",
        ),
    ],
)
def test_forged_h5_frf_files_are_one_line(tmp_path, forge, needle):
    path = h5_forge(tmp_path, forge)
    with pytest.raises(InputFileError) as info:
        read_frf(path)
    assert needle in str(info.value) and len(str(info.value).splitlines()) == 1


def test_fifo_and_missing_frf_files(tmp_path):
    import os

    os.mkfifo(tmp_path / "frf.csv")
    with pytest.raises(InputFileError, match="not a regular file"):
        read_frf(tmp_path / "frf.csv")
    with pytest.raises(InputFileError, match="no FRF file at"):
        read_frf(tmp_path / "none.csv")


def open_files():
    """How many descriptors this process holds, and how many HDF5 files it has open."""
    import os

    import h5py

    return len(os.listdir("/proc/self/fd")), len(h5py.h5f.get_obj_ids(types=h5py.h5f.OBJ_FILE))


def test_a_write_failing_as_hdf5_opens_the_file_leaks_nothing(tmp_path, monkeypatch):
    """A write that fails while HDF5 creates the file: one line; the file and descriptor closed."""
    import errno

    from sysid_jms.frf.io import HDF5Writer

    def failed(self):
        raise OSError(errno.ENOSPC, "No space left on device")

    frfs = [make()]
    write_frf(frfs, tmp_path / "warm.h5")  # h5py's own first-use descriptors, if any
    before = open_files()
    monkeypatch.setattr(HDF5Writer, "check", failed)
    for i in range(3):
        with pytest.raises(InputFileError, match="No space left on device") as info:
            write_frf(frfs, tmp_path / f"frf{i}.h5")
        assert len(str(info.value).splitlines()) == 1
    monkeypatch.undo()
    assert open_files() == before
    assert sorted(p.name for p in tmp_path.iterdir()) == ["warm.h5"]


def correlated(n=3):
    """A tension/position pair of one dataset with correlated parts and cross terms."""
    cov_t = np.array([[[0.006, 0.002], [0.002, 0.004]]] * n)
    cov_p = cov_t * 1e-6
    cross = np.array([[[1e-5, -2e-6], [3e-6, 8e-6]]] * n)
    sig_t = np.sqrt(cov_t[:, 0, 0] + cov_t[:, 1, 1])
    sig_p = np.sqrt(cov_p[:, 0, 0] + cov_p[:, 1, 1])
    return [
        make(n, sigma=sig_t, covariance=cov_t, cross_covariance={"position": cross}),
        make(
            n,
            output="position",
            sigma=sig_p,
            covariance=cov_p,
            cross_covariance={"tension": cross.transpose(0, 2, 1)},
        ),
    ]


@pytest.mark.parametrize("suffix", [".csv", ".h5"])
def test_schema_1_files_read_as_uncorrelated(tmp_path, suffix):
    import h5py

    path = write_frf(correlated(), tmp_path / f"new{suffix}")
    if suffix == ".csv":
        frame = pd.read_csv(path)
        assert (frame["schema_version"] == 2).all()
        drop = [c for c in frame if c.startswith(("cov_", "xcov_")) or c == "schema_version"]
        frame.drop(columns=drop).to_csv(tmp_path / "old.csv", index=False)
        old = tmp_path / "old.csv"
    else:
        old = path
        with h5py.File(path, "r+") as f:
            f.attrs["schema_version"] = 1
            for g in f["frf"].values():
                for name in [k for k in g if k.startswith(("cov_", "xcov_"))]:
                    del g[name]
    for frf in read_frf(old):
        assert not frf.cross_covariance
        np.testing.assert_allclose(frf.covariance[:, 0, 0], frf.sigma**2 / 2)
        np.testing.assert_allclose(frf.covariance[:, 1, 1], frf.sigma**2 / 2)
        np.testing.assert_array_equal(frf.covariance[:, 0, 1], 0.0)


@pytest.mark.parametrize(
    ("edit", "needle"),
    [
        (lambda f: f.__setitem__("cov_re_re", 5.0), "trace sigma**2"),
        (lambda f: f.__setitem__("cov_re_im", 1.0), "positive semi-definite"),
        (lambda f: f.pop("cov_im_im"), "needs all of cov_re_re"),
        (lambda f: f.pop("xcov_position_im_re"), "needs all four xcov columns"),
        (lambda f: f.__setitem__("schema_version", 3), "FRF schema version 3 is not one"),
    ],
)
def test_forged_covariance_columns_are_one_line(tmp_path, edit, needle):
    path = write_frf(correlated(), tmp_path / "frf.csv")
    frame = pd.read_csv(path)
    edit(frame)
    frame.to_csv(tmp_path / "bad.csv", index=False)
    with pytest.raises(InputFileError, match="is not a readable FRF file") as info:
        read_frf(tmp_path / "bad.csv")
    assert needle in str(info.value) and len(str(info.value).splitlines()) == 1
