"""HDF5 inputs never reach outside themselves, and non-regular files never hang a reader.

Each red-team case is reproduced: a dataset with external storage (in an
archive, a MAT v7.3 recording, an FRF file), external and soft links, a virtual
dataset of 10^12 values, FIFOs and /dev/zero given as inputs. Plain h5py is
shown to follow each one (so the test could fail), and sysid_jms to refuse it
with one line, without opening the outside file (watched with inotify).
"""

from __future__ import annotations

import contextlib
import ctypes
import os
import shutil

import h5py
import numpy as np
import pytest
from helpers import PROTOCOLS, bounded

from sysid_jms._hdf5 import MAX_LINKS, check_contained, open_hdf5
from sysid_jms.acquisition import SimulatedRig
from sysid_jms.archive import import_recording, iter_steps, read_info, record_sweep
from sysid_jms.cli import main
from sysid_jms.exceptions import ArchiveError, InputFileError, RecordingFormatError
from sysid_jms.excitation import load_protocol
from sysid_jms.frf import estimate_archive, read_frf, write_frf

_IN_OPEN, _IN_ACCESS = 0x20, 0x01


class OpenWatch:
    """Watches a path with inotify: did anyone open or read it while we looked away?"""

    def __init__(self, path):
        libc = ctypes.CDLL(None, use_errno=True)
        self.fd = libc.inotify_init1(os.O_NONBLOCK | os.O_CLOEXEC)
        if (
            self.fd < 0
            or libc.inotify_add_watch(self.fd, os.fsencode(path), _IN_OPEN | _IN_ACCESS) < 0
        ):
            pytest.skip("inotify is not available")

    def events(self) -> int:
        """Return how many open/read events happened since the last call."""
        count = 0
        while True:
            try:
                count += len(os.read(self.fd, 65536)) // 16  # 16 bytes per event (no name)
            except BlockingIOError:
                return count

    def close(self) -> None:
        os.close(self.fd)


@contextlib.contextmanager
def outside(path, *, fifo=False):
    """A file outside the input (a FIFO, or a regular sentinel file), watched for any open."""
    if fifo:
        os.mkfifo(path)
        keep = os.open(path, os.O_RDWR | os.O_NONBLOCK)  # a reader would find a writer: no hang
    else:
        keep = None
    watch = OpenWatch(path)
    watch.events()  # our own open
    try:
        yield watch
    finally:
        watch.close()
        if keep is not None:
            os.close(keep)


def one_error_line(capsys, needle=""):
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith("error: "), err
    assert "Traceback" not in err[0]
    assert needle in err[0], err[0]
    return err[0]


@pytest.fixture(scope="module")
def smoke(tmp_path_factory):
    path = tmp_path_factory.mktemp("safety") / "smoke.h5"
    record_sweep(load_protocol(PROTOCOLS / "smoke.toml"), path, rig=SimulatedRig(seed=1), seed=1)
    return path


def forged(smoke, tmp_path, name="forged.h5"):
    path = tmp_path / name
    shutil.copyfile(smoke, path)
    return path


def test_fifo_devices_and_symlinks_to_them_never_hang(tmp_path, capsys):
    fifo = tmp_path / "in.h5"
    os.mkfifo(fifo)  # nobody writes: a plain open would block forever
    link = tmp_path / "link.h5"
    link.symlink_to(fifo)
    csv_fifo = tmp_path / "rec.csv"
    os.mkfifo(csv_fifo)
    mat_fifo = tmp_path / "rec.mat"
    os.mkfifo(mat_fifo)
    with bounded():
        for path in (fifo, link, "/dev/zero", tmp_path):
            with pytest.raises(InputFileError, match="not a regular file|a folder"):
                with open_hdf5(path):
                    pass
        for path in (fifo, link, "/dev/zero"):
            assert main(["info", str(path)]) == 2
            one_error_line(capsys, "not a regular file")
            assert main(["estimate", str(path), "--out", str(tmp_path / "f.csv")]) == 2
            one_error_line(capsys, "not a regular file")
        for path in (csv_fifo, mat_fifo):
            with pytest.raises(RecordingFormatError, match="not a regular file"):
                import_recording(path, alpha=0.0, out=tmp_path / "o.h5")
        for path in (csv_fifo, fifo):
            with pytest.raises(InputFileError, match="not a regular file"):
                read_frf(path)
    assert not (tmp_path / "o.h5").exists() and not (tmp_path / "f.csv").exists()


def external_storage(path, group, name, target, length, offset=0):
    """Replace a dataset by one whose samples live in ``target`` (HDF5 external storage)."""
    with h5py.File(path, "r+") as f:
        del f[group][name]
        f[group].create_dataset(
            name, shape=(length,), dtype="f8", external=[(str(target), offset, 8 * length)]
        )


def test_archive_with_external_storage_is_refused_not_followed(smoke, tmp_path, capsys):
    """Red team: estimate and fit ran on the outside file's bytes and exited 0."""
    path = forged(smoke, tmp_path)
    steps = list(iter_steps(smoke))
    step, data = steps[0]
    sentinel = tmp_path / "outside.bin"
    sentinel.write_bytes((2.0 * data["tension_n"]).tobytes())  # a different, plausible tension
    external_storage(path, "steps/0000", "tension_n", sentinel, step.n_samples)
    with h5py.File(path, "r") as f:  # plain h5py follows it: the outside file is the data
        assert np.array_equal(f["steps/0000/tension_n"][()], 2.0 * data["tension_n"])
    with outside(sentinel) as watch:
        for argv in (
            ["info", str(path)],
            ["estimate", str(path), "--out", str(tmp_path / "frf.csv")],
            ["fit", str(path), "--out", str(tmp_path / "FIT.json")],
        ):
            assert main(argv) == 2
            line = one_error_line(capsys, "reaches outside itself")
            assert "/steps/0000/tension_n has its data in an external file" in line
        with pytest.raises(ArchiveError, match="external file"):
            estimate_archive(path)
        assert watch.events() == 0
    assert not (tmp_path / "frf.csv").exists() and not (tmp_path / "FIT.json").exists()


def mat73(path, columns, *, external=None):
    """Write a MAT v7.3 file (HDF5, 512-byte user block, variables stored 1 x N)."""
    with h5py.File(path, "w", userblock_size=512) as f:
        for name, values in columns.items():
            if name == external:
                ext = (str(path.parent / "passwd"), 0, 8 * values.size)
                f.create_dataset(name, shape=(1, values.size), dtype="f8", external=[ext])
            else:
                f.create_dataset(name, data=values[None, :])
            f[name].attrs["MATLAB_class"] = np.bytes_("double")
    with open(path, "r+b") as raw:
        raw.write(b"MATLAB 7.3 MAT-file, Platform: GLNXA64".ljust(116))


def recording_columns(smoke):
    parts = [
        {
            "time_s": d["time_s"],
            "command_mps": d["command_mps"],
            "tension_n": d["tension_n"],
            "position_m": d["position_m"],
            "frequency_hz": np.full(d["time_s"].size, s.frequency_hz),
        }
        for s, d in iter_steps(smoke)
    ]
    return {k: np.concatenate([p[k] for p in parts]) for k in parts[0]}


def test_mat73_with_external_storage_is_refused(smoke, tmp_path, capsys):
    """Red team: import copied /etc/passwd's bytes into the archive."""
    columns = recording_columns(smoke)
    n = columns["time_s"].size
    secret = (b"root:x:0:0:root:/root:/bin/bash\n" * (8 * n // 32 + 1))[: 8 * n]
    (tmp_path / "passwd").write_bytes(secret)  # stands for /etc/passwd
    src = tmp_path / "rec.mat"
    mat73(src, columns, external="tension_n")
    with h5py.File(src, "r") as f:  # plain h5py reads the outside file
        assert f["tension_n"][()].tobytes() == secret
    out = tmp_path / "imported.h5"
    with outside(tmp_path / "passwd") as watch:
        assert main(["import", str(src), "--alpha", "1.5", "--out", str(out)]) == 2
        one_error_line(capsys, "/tension_n has its data in an external file")
        assert watch.events() == 0
    assert not out.exists() and not list(tmp_path.glob(".*partial"))
    mat73(tmp_path / "clean.mat", columns)  # the same file without the trick imports
    assert main(["import", str(tmp_path / "clean.mat"), "--alpha", "1.5", "--out", str(out)]) == 0


@pytest.mark.parametrize("kind", ["external link", "soft link", "virtual", "external storage"])
def test_links_and_virtual_datasets_never_read_outside_even_a_fifo(smoke, tmp_path, capsys, kind):
    path = forged(smoke, tmp_path)
    fifo = tmp_path / "outside.fifo"
    with outside(fifo, fifo=True) as watch:
        with h5py.File(path, "r+") as f:
            g = f["steps/0001"]
            n = g["tension_n"].shape[0]
            del g["tension_n"]
            if kind == "external link":
                g["tension_n"] = h5py.ExternalLink(str(fifo), "/tension_n")
            elif kind == "soft link":
                g["tension_n"] = h5py.SoftLink("/steps/0000/tension_n")
            elif kind == "virtual":  # 10^12 values from outside: 8 TB if read
                layout = h5py.VirtualLayout(shape=(10**12,), dtype="f8")
                layout[:] = h5py.VirtualSource(str(fifo), "x", shape=(10**12,))
                g.create_virtual_dataset("tension_n", layout, fillvalue=0.0)
                g.attrs["n_samples"] = 10**12
            else:
                g.create_dataset(
                    "tension_n", shape=(n,), dtype="f8", external=[(str(fifo), 0, 8 * n)]
                )
        watch.events()
        with bounded():
            assert main(["info", str(path)]) == 2
            one_error_line(capsys, "reaches outside itself")
            assert main(["estimate", str(path), "--out", str(tmp_path / "e.csv")]) == 2
            one_error_line(capsys, "reaches outside itself")
        assert watch.events() == 0


def test_hard_link_loops_are_walked_once(smoke, tmp_path, capsys):
    path = forged(smoke, tmp_path)
    with h5py.File(path, "r+") as f:
        f["steps/0000/up"] = f  # a loop back to the root
        f["nominal_parameters/again"] = f["nominal_parameters"]  # a loop onto itself
    with bounded():
        assert main(["info", str(path)]) == 0
        capsys.readouterr()
        assert [s.frequency_hz for s in read_info(path).steps] == [
            s.frequency_hz for s in read_info(smoke).steps
        ]


def test_too_many_links_are_refused(tmp_path):
    path = tmp_path / "many.h5"
    with h5py.File(path, "w") as f:
        g = f.create_group("g")
        for i in range(200):
            g[f"l{i}"] = g  # 200 links, all to one group
    with h5py.File(path, "r") as f:
        check_contained(f, "x")  # below the limit
    import sysid_jms._hdf5 as hdf5

    old = hdf5.MAX_LINKS
    hdf5.MAX_LINKS = 100
    try:
        with h5py.File(path, "r") as f, pytest.raises(InputFileError, match="more than 100 links"):
            hdf5.check_contained(f, "x")
    finally:
        hdf5.MAX_LINKS = old
    assert old == MAX_LINKS


def test_frf_file_with_external_storage_is_refused(tmp_path, capsys):
    from test_frf_io import make

    path = write_frf([make()], tmp_path / "frf.h5")
    sentinel = tmp_path / "outside.bin"
    sentinel.write_bytes(np.array([5.0, 6.0, 7.0]).tobytes())
    external_storage(path, "frf/000", "sigma", sentinel, 3)
    with outside(sentinel) as watch:
        with pytest.raises(InputFileError, match="external file"):
            read_frf(path)
        assert main(["fit", str(path), "--out", str(tmp_path / "FIT.json")]) == 2
        one_error_line(capsys, "external file")
        assert watch.events() == 0


def test_unknown_filters_are_refused_before_a_plugin_loads(smoke, tmp_path):
    path = forged(smoke, tmp_path)
    with h5py.File(path, "r+") as f:  # declare a filter no build has (it would be searched for)
        dcpl = h5py.h5p.create(h5py.h5p.DATASET_CREATE)
        dcpl.set_chunk((16,))
        dcpl.set_filter(32123, h5py.h5z.FLAG_OPTIONAL, ())
        space = h5py.h5s.create_simple((16,))
        h5py.h5d.create(f["rig"].id, b"odd", h5py.h5t.IEEE_F64LE, space, dcpl=dcpl)
    with pytest.raises(ArchiveError, match="needs filter 32123"):
        read_info(path)


# -- every attribute and channel is checked before a sample is read ---------------------------


def set_attr(path, where, name, value):
    with h5py.File(path, "r+") as f:
        if value is None:
            del f[where].attrs[name]
        else:
            f[where].attrs[name] = value


def replace_dataset(path, where, name, **create):
    with h5py.File(path, "r+") as f:
        if name in f[where]:
            del f[where][name]
        f[where].create_dataset(name, **create)


@pytest.mark.parametrize(
    ("forge", "needle"),
    [
        (
            lambda p: set_attr(p, "/", "alpha", "1.5"),
            "attribute 'alpha' must be a number, got the string '1.5'",
        ),
        (lambda p: set_attr(p, "/", "alpha", np.nan), "'alpha' must be a finite number"),
        (
            lambda p: set_attr(p, "/", "sample_rate_hz", np.arange(3.0)),
            "'sample_rate_hz' must be a number, got an array of shape (3,)",
        ),
        (lambda p: set_attr(p, "/", "complete", "yes"), "'complete' must be true or false"),
        (lambda p: set_attr(p, "/", "protocol_name", 7), "'protocol_name' must be text, got 7"),
        (lambda p: set_attr(p, "/", "schema_version", None), "'schema_version' is missing"),
        (lambda p: set_attr(p, "/", "schema_version", 4), "schema version 4; this sysid_jms"),
        (lambda p: set_attr(p, "/", "n_steps_planned", 2**62), "'n_steps_planned' must be"),
        (
            lambda p: set_attr(p, "steps/0002", "index", 3),
            "/steps/0002: attribute 'index' is 3, but the step is named '0002'",
        ),
        (
            lambda p: set_attr(p, "steps/0001", "flags", '{"slack": 1}'),
            "/steps/0001: attribute 'flags' must be a JSON list of strings",
        ),
        (lambda p: set_attr(p, "steps/0001", "flags", "[slack"), "'flags' is not valid JSON"),
        (
            lambda p: set_attr(p, "steps/0001", "n_samples", 2**40),
            "'n_samples' must be an integer from 1 to 10000000",
        ),
        (
            lambda p: set_attr(p, "steps/0001", "frequency_hz", 2500.0),
            "'frequency_hz' is 2500 Hz, at or above Nyquist (2500 Hz)",
        ),
        (lambda p: set_attr(p, "steps/0001", "n_measure", 10**6), "'n_measure' must be"),
        (
            lambda p: replace_dataset(p, "steps/0001", "tension_n", data=np.zeros((14000, 2))),
            "/steps/0001: 'tension_n' must be a 1-D float dataset of 14000 values, got shape",
        ),
        (
            lambda p: replace_dataset(
                p, "steps/0001", "tension_n", data=np.zeros(14000, dtype=[("a", "f8"), ("b", "i4")])
            ),
            "'tension_n' must be a 1-D float dataset of 14000 values, got compound dtype",
        ),
        (
            lambda p: replace_dataset(p, "steps/0001", "time_s", data=np.arange(14000)),
            "'time_s' must be a 1-D float dataset of 14000 values, got shape (14000,), dtype int64",
        ),
        (
            lambda p: replace_dataset(p, "steps/0001", "time_s", data=["a", "b"]),
            "'time_s' must be a 1-D float dataset",
        ),
        (
            lambda p: replace_dataset(p, "steps/0001", "time_s", shape=(0,), dtype="f8"),
            "got shape (0,)",
        ),
        (
            lambda p: (
                replace_dataset(
                    p, "steps/0001", "time_s", shape=(10**9,), dtype="f8", chunks=(2**20,)
                ),
                set_attr(p, "steps/0001", "n_samples", 10**9),
            ),
            "'n_samples' must be an integer from 1 to 10000000",
        ),
        (
            lambda p: (
                [
                    replace_dataset(
                        p, "steps/0001", ch, shape=(10**7,), dtype="f8", chunks=(2**20,)
                    )
                    for ch in ("time_s",)
                ],
                set_attr(p, "steps/0001", "n_samples", 10**7),
            ),
            "stores too few bytes",
        ),
        (lambda p: replace_dataset(p, "steps", "0009", data=1.0), "'0009' must be a step group"),
        (lambda p: replace_dataset(p, "steps", "notes", data=1.0), "'notes' is not a step"),
    ],
)
def test_forged_attributes_and_channels_are_named_in_one_line(
    smoke, tmp_path, capsys, forge, needle
):
    path = forged(smoke, tmp_path)
    forge(path)
    with bounded():
        assert main(["info", str(path)]) == 2
        line = one_error_line(capsys, needle)
        assert str(path) in line
        assert main(["estimate", str(path), "--out", str(tmp_path / "f.csv")]) == 2
        one_error_line(capsys, needle)
    assert not (tmp_path / "f.csv").exists()


@pytest.mark.parametrize(
    ("channel", "values", "needle"),
    [
        ("time_s", lambda t: t[::-1], "time_s is not increasing"),
        ("time_s", lambda t: t * 1e300, "time_s holds values beyond"),
        ("time_s", lambda t: t * 3, "time_s steps by"),
        (
            "time_s",
            lambda t: np.where(np.arange(t.size) == 5, np.nan, t),
            "missing (NaN) time stamps",
        ),
        ("command_mps", lambda c: c * 1e-300, "too small to estimate from"),
        ("command_mps", lambda c: np.zeros_like(c), "too small to estimate from"),
        (
            "tension_n",
            lambda y: np.where(np.arange(y.size) == 9, np.inf, y),
            "tension_n holds infinite",
        ),
    ],
)
def test_samples_the_estimator_cannot_use_are_one_line(
    smoke, tmp_path, capsys, channel, values, needle
):
    """Red team: such samples crashed estimate (ZeroDivisionError, a NaN sigma)."""
    path = forged(smoke, tmp_path)
    with h5py.File(path, "r+") as f:
        ds = f["steps/0001"][channel]
        ds[...] = values(ds[()])
    assert main(["info", str(path)]) == 0  # the archive is well formed
    capsys.readouterr()
    assert main(["estimate", str(path), "--out", str(tmp_path / "f.csv")]) == 2
    one_error_line(capsys, needle)


def test_missing_output_samples_are_still_estimated(smoke, tmp_path):
    """NaN (a dropped sample of an LSL rig) is data missing, not a forged value."""
    path = forged(smoke, tmp_path)
    with h5py.File(path, "r+") as f:
        ds = f["steps/0001/tension_n"]
        data = ds[()]
        data[10000:10010] = np.nan  # in the planned window (8000 to 13000)
        ds[...] = data
    tension, _ = estimate_archive(path)
    assert "nan" in tension.flags[1] and np.isfinite(tension.value[1])


# -- null dataspaces (h5py.Empty): no shape at all ---------------------------------------------


def test_null_dataspaces_are_refused_or_skipped_in_one_line(smoke, tmp_path, capsys):
    """Red team: ``len(node.shape)`` on an h5py.Empty variable was a TypeError traceback."""
    columns = recording_columns(smoke)
    src = tmp_path / "rec.mat"
    mat73(src, columns)
    with h5py.File(src, "r+") as f:  # an empty variable nobody asked for is skipped
        f.create_dataset("notes", data=h5py.Empty("f8"))
        f["notes"].attrs["MATLAB_class"] = np.bytes_("double")
    assert main(["import", str(src), "--alpha", "1.5", "--out", str(tmp_path / "ok.h5")]) == 0
    capsys.readouterr()
    with h5py.File(src, "r+") as f:  # an empty required column is refused
        del f["time_s"]
        f.create_dataset("time_s", data=h5py.Empty("f8"))
        f["time_s"].attrs["MATLAB_class"] = np.bytes_("double")
    out = tmp_path / "imported.h5"
    assert main(["import", str(src), "--alpha", "1.5", "--out", str(out)]) == 2
    one_error_line(capsys, "variable time_s has no values (a null dataspace), not a vector")
    assert not out.exists()
    path = forged(smoke, tmp_path)
    with h5py.File(path, "r+") as f:
        del f["steps/0001/tension_n"]
        f["steps/0001"].create_dataset("tension_n", data=h5py.Empty("f8"))
    assert main(["info", str(path)]) == 2
    one_error_line(capsys, "'tension_n' must be a 1-D float dataset of 14000 values, got a null")
    path = forged(smoke, tmp_path, "alpha.h5")
    set_attr(path, "/", "alpha", h5py.Empty("f8"))
    assert main(["info", str(path)]) == 2
    one_error_line(capsys, "attribute 'alpha' holds no value (a null dataspace)")


def test_a_write_failing_as_hdf5_creates_an_archive_leaks_nothing(tmp_path, monkeypatch, capsys):
    """A write that fails while HDF5 creates the file: one line; the file and descriptor closed."""
    import errno

    from sysid_jms.archive.store import HDF5Writer

    def failed(self):
        raise OSError(errno.ENOSPC, "No space left on device")

    def open_files():
        files = h5py.h5f.get_obj_ids(types=h5py.h5f.OBJ_FILE)
        return len(os.listdir("/proc/self/fd")), len(files)

    smoke = str(PROTOCOLS / "smoke.toml")
    assert main(["sweep", smoke, "--out", str(tmp_path / "warm.h5")]) == 0
    before = open_files()
    monkeypatch.setattr(HDF5Writer, "check", failed)
    for i in range(3):
        assert main(["sweep", smoke, "--out", str(tmp_path / f"run{i}.h5")]) == 2
        one_error_line(capsys, "No space left on device")
    monkeypatch.undo()
    assert open_files() == before
    assert sorted(p.name for p in tmp_path.iterdir()) == ["warm.h5"]
