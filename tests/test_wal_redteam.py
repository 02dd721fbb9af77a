"""Red team of the redo log (sysid_jms/_wal.py) and the GuardedFile overlay (_hdf5_write.py).

Tests marked ``# DEFECT:`` failed on the code they were written against
(2976966) and name what went wrong; each is mended and the test now holds.
The others pin behaviour that holds and matters.

Kills are simulated as tests/test_wal.py does: by building the bytes a kill at
a given moment leaves (here: snapshots of the file taken inside a real sweep
at the moment a commit's trailer is complete, before any in-place write).
"""

from __future__ import annotations

import errno
import hashlib
import os
import random
import re
import resource
import shutil
import struct
import time
import types

import numpy as np
import pytest
from helpers import PROTOCOLS, smoke_writer

from sysid_jms import _wal
from sysid_jms._hdf5_write import GuardedFile, HDF5Writer
from sysid_jms.acquisition import CHANNELS
from sysid_jms.archive import ArchiveWriter, read_info, read_step
from sysid_jms.archive import store as archive_store
from sysid_jms.archive._stub import stub_reason
from sysid_jms.cli import main
from sysid_jms.exceptions import ArchiveError
from sysid_jms.excitation import load_protocol

SMOKE = PROTOCOLS / "smoke.toml"
PAGE = _wal.PAGE
TRAILER = 56


# --------------------------------------------------------------------------- helpers


def _forge(
    ranges,
    size,
    start,
    *,
    body_magic=b"SJMSWAL1",
    magic=b"SJMSWALT",
    length=None,
    digest=None,
    kind=None,
    extra=b"",
):
    """A log as docs/archive-format.md describes it, built independently of sysid_jms._wal.

    ``ranges``: (offset, bytes) for data, (offset, int) for zeros.
    """
    parts = [struct.pack("<8sQQ", body_magic, size, len(ranges))]
    for offset, what in ranges:
        if isinstance(what, bytes):
            parts += [struct.pack("<BQQ", 0 if kind is None else kind, offset, len(what)), what]
        else:
            parts.append(struct.pack("<BQQ", 1 if kind is None else kind, offset, what))
    body = b"".join(parts) + extra
    trailer = struct.pack(
        "<8sQQ32s",
        magic,
        start,
        len(body) if length is None else length,
        hashlib.sha256(body).digest() if digest is None else digest,
    )
    assert len(trailer) == TRAILER
    return body + trailer


def _sha(path):
    return hashlib.sha256(path.read_bytes()).hexdigest()


def _view(fd, n=None):
    """Everything a read-only GuardedFile shows of an open file."""
    g = GuardedFile(fd, read_only=True)
    size = g.seek(0, os.SEEK_END)
    g.seek(0)
    buf = bytearray(size if n is None else n)
    g.readinto(buf)
    return bytes(buf)


def _os_proxy(**overrides):
    proxy = types.SimpleNamespace(**{k: getattr(os, k) for k in dir(os) if not k.startswith("__")})
    for k, v in overrides.items():
        setattr(proxy, k, v)
    return proxy


def _one_error_line(text):
    lines = [line for line in text.splitlines() if line.strip()]
    assert "Traceback" not in text, text
    assert len([line for line in lines if line.startswith("error: ")]) == 1, text
    return lines


# ------------------------------------------------------------- a real sweep, with snapshots


@pytest.fixture(scope="module")
def sweep(tmp_path_factory):
    """The smoke sweep (seed 3), with the file as a kill would leave it at chosen moments.

    ``pending[(step, n)]``: the file's bytes when the trailer of the n-th commit
    (1-based) of step ``step`` is complete and nothing is applied yet, and its log.
    ``first_commit_exposed``: for each change the archive's first commit made to
    a file, whether something existed at the final path then.
    """
    folder = tmp_path_factory.mktemp("sweep")
    out = folder / "ref.h5"
    state = {"steps": -1, "commits": 0}
    pending: dict[tuple[int, int], tuple[bytes, _wal.Log]] = {}
    exposed: list[bool] = []
    real_apply, real_write_step = _wal.apply, archive_store.ArchiveWriter.write_step

    def apply(fd, log, **kw):
        state["commits"] += 1
        if state["steps"] >= 0:
            size = os.fstat(fd).st_size
            pending[(state["steps"], state["commits"])] = (os.pread(fd, size, 0), log)
        real_apply(fd, log, **kw)

    def write_step(self, *args, **kwargs):
        state["steps"] += 1
        state["commits"] = 0
        return real_write_step(self, *args, **kwargs)

    def watched(name):
        real = getattr(os, name)

        def call(*args):
            if state["steps"] < 0:
                exposed.append(os.path.lexists(out))
            return real(*args)

        return call

    proxy = _os_proxy(
        **{n: watched(n) for n in ("pwrite", "ftruncate", "posix_fallocate", "fdatasync", "fsync")}
    )
    with pytest.MonkeyPatch.context() as mp:
        mp.setattr(_wal, "apply", apply)
        mp.setattr(_wal, "os", proxy)
        mp.setattr(archive_store.ArchiveWriter, "write_step", write_step)
        assert main(["sweep", str(SMOKE), "--out", str(out), "--seed", "3"]) == 0
    return types.SimpleNamespace(out=out, pending=pending, exposed=exposed, folder=folder)


def _same_steps_as(reference, path):
    ref, got = read_info(reference), read_info(path)
    assert [s.index for s in got.steps] == [s.index for s in ref.steps]
    assert got.complete == ref.complete
    for s in ref.steps:
        a, b = read_step(reference, s.index), read_step(path, s.index)
        assert all(np.array_equal(a[c], b[c]) for c in CHANNELS), s.index


# --------------------------------------------------------------------------- forged logs


def _base_file(tmp_path, n=5000):
    path = tmp_path / "base.bin"
    path.write_bytes(bytes(range(256)) * (n // 256) + b"q" * (n % 256))
    return path


@pytest.mark.parametrize(
    "forge",
    [
        pytest.param(lambda n: _forge([(0, b"A" * 8)], n, n, digest=b"\x00" * 32), id="wrong-hash"),
        pytest.param(lambda n: _forge([(0, b"A" * 8)], n, n, length=1 << 62), id="huge-length"),
        pytest.param(lambda n: _forge([(0, b"A" * 8)], n, n, length=(1 << 30) + 1), id="over-1GiB"),
        pytest.param(lambda n: _forge([(0, b"A" * 8)], n, n + 1), id="start-not-matching"),
        pytest.param(lambda n: _forge([(0, b"A" * 8)], n, (1 << 64) - 1), id="start-2**64-1"),
        pytest.param(lambda n: _forge([(n - 4, b"A" * 8)], n, n), id="data-past-start"),
        pytest.param(lambda n: _forge([(n - 4, 8)], n, n), id="zeros-past-start"),
        pytest.param(lambda n: _forge([(0, b"A")], n + 1, n), id="size-past-start"),
        pytest.param(lambda n: _forge([(0, b"A")], n, n, kind=7), id="bad-kind"),
        pytest.param(lambda n: _forge([(0, b"A")], n, n, body_magic=b"SJMSWAL2"), id="body-magic"),
        pytest.param(lambda n: _forge([(0, b"A")], n, n, extra=b"!"), id="trailing-byte"),
        pytest.param(
            lambda n: (
                _forge([(0, b"A")], n, n)[: -TRAILER - 1] + _forge([(0, b"A")], n, n)[-TRAILER:]
            ),
            id="body-cut",
        ),
        pytest.param(
            lambda n: (
                struct.pack("<8sQQ", b"SJMSWAL1", n, 10**12)
                + struct.pack(
                    "<8sQQ32s",
                    b"SJMSWALT",
                    n,
                    24,
                    hashlib.sha256(struct.pack("<8sQQ", b"SJMSWAL1", n, 10**12)).digest(),
                )
            ),
            id="count-beyond-body",
        ),
    ],
)
def test_a_forged_or_damaged_log_is_not_a_log_and_nothing_reads_or_writes_through_it(
    tmp_path, forge
):
    path = _base_file(tmp_path)
    raw = path.read_bytes()
    tail = forge(len(raw))
    path.write_bytes(raw + tail)
    digest = _sha(path)
    fd = os.open(path, os.O_RDWR)
    try:
        assert _wal.find_log(fd) is None
        assert _view(fd) == raw + tail  # read as it is, nothing replaced
        GuardedFile(fd)  # read-write: no replay either
    finally:
        os.close(fd)
    assert _sha(path) == digest


def test_a_valid_log_in_an_input_file_is_read_through_and_never_applied(sweep, tmp_path, capsys):
    """A log that empties the view: info / import / resume say one line; the file is untouched."""
    archive = tmp_path / "a.h5"
    shutil.copy(sweep.out, archive)
    n = archive.stat().st_size
    with open(archive, "ab") as fh:
        fh.write(_forge([(0, 64)], 0, n))  # "the file is now empty"
    digest = _sha(archive)
    capsys.readouterr()
    assert main(["info", str(archive)]) == 2
    _one_error_line(capsys.readouterr().err)
    assert main(["sweep", str(SMOKE), "--out", str(archive), "--resume"]) == 2
    _one_error_line(capsys.readouterr().err)
    assert main(["sweep", str(SMOKE), "--out", str(archive)]) == 2  # not a stub either
    assert "already exists" in capsys.readouterr().err
    assert _sha(archive) == digest

    import h5py  # a MAT v7.3 recording: HDF5 after a 512-byte user block

    rec = tmp_path / "rec.mat"
    with h5py.File(rec, "w", userblock_size=512) as f:
        for k in ("time_s", "command_mps", "tension_n", "position_m"):
            f.create_dataset(k, data=np.arange(100.0)[None, :])
            f[k].attrs["MATLAB_class"] = np.bytes_("double")
    n = rec.stat().st_size
    with open(rec, "ab") as fh:
        fh.write(_forge([(512, 64)], n, n))  # wipes the HDF5 superblock, in the view only
    digest = _sha(rec)
    assert main(["import", str(rec), "--alpha", "1.5", "--out", str(tmp_path / "i.h5")]) == 2
    _one_error_line(capsys.readouterr().err)
    assert _sha(rec) == digest
    assert not (tmp_path / "i.h5").exists()


# DEFECT: a 200-byte forged log that zeroes a sparse file's hole makes every reader allocate
# the hole (Overlay.load writes bytes(length) page by page): MemoryError traceback (or OOM).
def test_a_reader_does_not_allocate_the_zero_ranges_a_log_claims(sweep, tmp_path, capsys):
    archive = tmp_path / "sparse.h5"
    shutil.copy(sweep.out, archive)
    n = archive.stat().st_size
    hole = 1 << 40  # 1 TiB, a sparse hole: a few KiB on disk
    with open(archive, "r+b") as fh:
        fh.truncate(hole)
        fh.seek(hole)
        fh.write(_forge([(n, hole - n)], n, hole))  # "zero what lies past the archive"
    digest = _sha_head_tail(archive)
    soft, hard = resource.getrlimit(resource.RLIMIT_AS)
    vm = _vm_bytes()
    resource.setrlimit(resource.RLIMIT_AS, (vm + (4 << 30), hard))  # a safety net: no OOM here
    try:
        capsys.readouterr()
        try:
            code = main(["info", str(archive)])
        except MemoryError:
            pytest.fail("info of a 1 TiB sparse file with a 200-byte log: MemoryError")
    finally:
        resource.setrlimit(resource.RLIMIT_AS, (soft, hard))
    assert code in (0, 2)
    assert _sha_head_tail(archive) == digest


# DEFECT: the same cause without a sparse file: a 17 KB log of 1000 zero ranges over 2 MiB makes
# a reader write 2 GB into pages (~1.6 s here; a 100 MB file with a 1 MB log: over an hour).
def test_a_reader_of_a_log_with_many_zero_ranges_does_not_hang(sweep, tmp_path, capsys):
    archive = tmp_path / "many.h5"
    shutil.copy(sweep.out, archive)
    n = archive.stat().st_size
    pad = 2 << 20
    with open(archive, "ab") as fh:
        fh.write(random.Random(3).randbytes(pad))  # bytes past the archive's end, as a kill leaves
        fh.write(_forge([(n, pad)] * 1000, n, n + pad))
    assert archive.stat().st_size - n - pad < 20_000
    capsys.readouterr()
    t0 = time.perf_counter()
    code = main(["info", str(archive)])
    elapsed = time.perf_counter() - t0
    assert code == 0
    assert elapsed < 0.5, f"info of a 3 MB archive with a 17 KB log took {elapsed:.1f} s"


def _vm_bytes():
    with open("/proc/self/status") as fh:
        for line in fh:
            if line.startswith("VmSize:"):
                return int(line.split()[1]) * 1024
    return 8 << 30


def _sha_head_tail(path):
    with open(path, "rb") as fh:
        head = fh.read(1 << 20)
        fh.seek(max(0, path.stat().st_size - 4096))
        return hashlib.sha256(head + fh.read()).hexdigest(), path.stat().st_size


# Was a defect: a log whose ranges overlap (data and zeros on the same bytes) read one way
# (zeros, then data: Overlay.load) and replayed another (data, then zeros: apply). Such a log
# is not one of ours and is now not a log at all: read as the file is, and never replayed.
def test_a_log_reads_exactly_as_its_replay_leaves_the_file(tmp_path):
    path = _base_file(tmp_path, 100)
    with open(path, "ab") as fh:
        fh.write(_forge([(0, b"A" * 16), (0, 16)], 100, 100))
    fd = os.open(path, os.O_RDWR)
    try:
        seen = _view(fd)
        GuardedFile(fd)  # read-write: replays
        assert _wal.find_log(fd) is None
        assert os.pread(fd, len(seen) + 1, 0) == seen
    finally:
        os.close(fd)


def test_every_cut_of_a_trailer_is_not_a_log_and_leaves_the_commit_before(sweep, tmp_path):
    content, log = sweep.pending[(0, 1)]  # step 0's commit
    end = len(content)
    first = end - TRAILER
    prev = tmp_path / "prev.h5"
    prev.write_bytes(content[: log.start])
    before = [s.index for s in read_info(prev).steps]
    for cut in range(TRAILER):
        for padded in (False, True):  # without or with the room posix_fallocate made
            left = tmp_path / f"cut{cut}{int(padded)}.h5"
            data = content[: first + cut] + (bytes(TRAILER - cut) if padded else b"")
            left.write_bytes(data)
            with open(left, "rb") as fh:
                assert _wal.find_log(fh.fileno()) is None, (cut, padded)
            if cut % 11 == 0:
                assert [s.index for s in read_info(left).steps] == before
            left.unlink()
    whole = tmp_path / "whole.h5"
    whole.write_bytes(content)
    assert [s.index for s in read_info(whole).steps] == [0]


# --------------------------------------------------------------------------- the sweep's file


def test_the_first_commit_is_made_before_anything_exists_at_the_path(sweep):
    assert len(sweep.exposed) >= 5 and not any(sweep.exposed)


def test_a_file_whose_raw_bytes_are_a_stub_but_whose_log_completes_a_step_is_kept(
    sweep, tmp_path, capsys
):
    content, log = sweep.pending[(0, 1)]
    raw = tmp_path / "raw.h5"
    raw.write_bytes(content[: log.start])
    assert stub_reason(raw) is not None  # without the log: a stub, a sweep would replace it
    left = tmp_path / "left.h5"
    left.write_bytes(content)
    digest = _sha(left)
    assert stub_reason(left) is None
    assert [s.index for s in read_info(left).steps] == [0]
    capsys.readouterr()
    assert main(["sweep", str(SMOKE), "--out", str(left)]) == 2
    assert "already exists" in capsys.readouterr().err
    assert main(["info", str(left)]) == 0
    assert _sha(left) == digest  # readers change nothing


@pytest.mark.parametrize("how", ["pending", "half-applied", "applied-not-truncated"])
def test_sweep_resume_of_a_file_ending_in_a_committed_log_completes_it(sweep, tmp_path, how):
    content, log = sweep.pending[(1, 1)]  # step 1's commit
    data = bytearray(content)
    if how == "half-applied":
        offset, part = max(log.data, key=lambda r: len(r[1]))
        data[offset : offset + len(part) // 2] = part[: len(part) // 2]
    elif how == "applied-not-truncated":
        for offset, part in log.data:
            data[offset : offset + len(part)] = part
        for offset, n in log.zeros:
            data[offset : offset + n] = bytes(n)
    left = tmp_path / "left.h5"
    left.write_bytes(bytes(data))
    assert [s.index for s in read_info(left).steps] == [0, 1]  # the log completes step 1
    if how == "pending":
        assert main(["sweep", str(SMOKE), "--out", str(left), "--resume"]) == 0
        _same_steps_as(sweep.out, left)
    else:
        writer, first = ArchiveWriter.resume(left, protocol=load_protocol(SMOKE))
        writer.close()
        assert first == 2 and [s.index for s in read_info(left).steps] == [0, 1]
    with open(left, "rb") as fh:
        assert _wal.find_log(fh.fileno()) is None


def test_a_reader_opened_on_a_pending_log_keeps_its_view_while_the_writer_applies_it(
    sweep, tmp_path
):
    import h5py

    content, log = sweep.pending[(1, 1)]
    left = tmp_path / "left.h5"
    left.write_bytes(content)
    reader_fd = os.open(left, os.O_RDONLY)
    writer_fd = os.open(left, os.O_RDWR)
    try:
        f = h5py.File(GuardedFile(reader_fd, read_only=True), "r", locking=False)
        names = sorted(f["steps"])
        _wal.apply(writer_fd, _wal.find_log(writer_fd))  # the writer completes the commit
        assert os.fstat(writer_fd).st_size == log.size
        for name in names:
            want = read_step(sweep.out, int(name))
            got = {c: f["steps"][name][c][()] for c in CHANNELS}
            assert all(np.array_equal(want[c], got[c]) for c in CHANNELS), name
        f.close()
    finally:
        os.close(reader_fd)
        os.close(writer_fd)


# DEFECT: a reader that fstat()s the file just before the writer's truncation removes the log
# reads a short trailer: struct.error escapes find_log (a traceback, not a retry).
def test_a_reader_racing_the_truncation_that_removes_a_log_still_reads(sweep, monkeypatch):
    calls = {"n": 0}
    real_fstat = os.fstat

    def fstat(fd):
        st = real_fstat(fd)
        calls["n"] += 1
        if calls["n"] == 1:  # as it was a moment before: with the log the writer just removed
            fields = list(st)
            fields[6] += 4096
            return os.stat_result(fields)
        return st

    monkeypatch.setattr(_wal, "os", _os_proxy(fstat=fstat))
    info = read_info(sweep.out)
    assert info.complete and len(info.steps) == 5


# --------------------------------------------------------------------------- commits


def _recorded_ops(monkeypatch):
    ops = []

    def rec(name):
        real = getattr(os, name)

        def call(*args):
            if name == "pwrite":
                ops.append(("write", args[2], len(args[1])))
            elif name == "ftruncate":
                ops.append(("truncate", args[1]))
            elif name == "posix_fallocate":
                ops.append(("allocate", args[1], args[2]))
            else:
                ops.append(("sync", name))
            return real(*args)

        return call

    names = ("pwrite", "ftruncate", "posix_fallocate", "fdatasync", "fsync")
    monkeypatch.setattr(_wal, "os", _os_proxy(**{n: rec(n) for n in names}))
    return ops


# DEFECT: a durable commit does not sync its in-place writes before the truncation that removes
# the log, so after a power failure the log can be gone while the writes are not on disk.
def test_a_durable_commit_syncs_its_writes_before_it_removes_the_log(tmp_path, monkeypatch):
    path = _base_file(tmp_path, 3 * PAGE)
    ops = _recorded_ops(monkeypatch)
    fd = os.open(path, os.O_RDWR)
    try:
        _wal.commit(fd, [(0, b"a" * 100), (2 * PAGE, b"b" * 100)], [], 3 * PAGE, durable=True)
    finally:
        os.close(fd)
    start = 3 * PAGE
    in_place = [i for i, op in enumerate(ops) if op[0] == "write" and op[1] < start]
    removal = max(i for i, op in enumerate(ops) if op[0] == "truncate")
    trailer = max(i for i, op in enumerate(ops) if op[0] == "write" and op[1] >= start)
    assert any(op[0] == "sync" for op in ops[trailer : in_place[0]]), ops  # the log first
    assert any(op[0] == "sync" for op in ops[in_place[-1] : removal]), ops  # then the writes


# DEFECT: commit() writes a log larger than find_log accepts (_MAX_LOG_BYTES, 1 GiB): a kill
# while it is applied leaves a torn file whose log is ignored (one step > 1 GiB, or an import).
def test_a_commit_never_relies_on_a_log_that_find_log_would_refuse(tmp_path, monkeypatch):
    monkeypatch.setattr(_wal, "_MAX_LOG_BYTES", 1 << 16, raising=False)  # 64 KiB for 1 GiB
    path = _base_file(tmp_path, PAGE)
    before = path.read_bytes()
    seen = []
    # the commit is killed where it would apply its log
    monkeypatch.setattr(_wal, "apply", lambda fd, log, **kw: seen.append(_wal.find_log(fd)))
    fd = os.open(path, os.O_RDWR)
    try:
        try:
            _wal.commit(fd, [(0, random.Random(1).randbytes(1 << 17))], [], 1 << 17)
        except OSError:  # refusing is fine: nothing changed
            assert os.pread(fd, 1 << 20, 0) == before
            return
    finally:
        os.close(fd)
    assert seen and seen[0] is not None, "the log the commit relies on is not recognised"


# DEFECT: Overlay.transaction joins contiguous pages with bytes + bytes, quadratic in the
# pages a commit changes: 8 MiB take ~2 s, 80 MiB (a 10-minute imported step) minutes.
def test_a_commit_of_many_contiguous_pages_is_linear(tmp_path):
    overlay = _wal.Overlay(lambda view, offset: view.__setitem__(slice(None), bytes(len(view))), 0)
    overlay.write(memoryview(b"\x5a" * (8 << 20)), 0)
    t0 = time.perf_counter()
    data, zeros, size = overlay.transaction()
    elapsed = time.perf_counter() - t0
    assert size == 8 << 20 and zeros == [] and len(data) == 1 and data[0][1] == b"\x5a" * (8 << 20)
    assert elapsed < 0.5, f"8 MiB of contiguous pages took {elapsed:.2f} s to make a transaction"


def test_a_commit_that_cannot_get_room_changes_nothing_and_nothing_later_is_written(
    tmp_path, monkeypatch
):
    path = _base_file(tmp_path, 2 * PAGE)
    before = path.read_bytes()

    def full(fd, at, n):
        raise OSError(errno.ENOSPC, "No space left on device")

    monkeypatch.setattr(_wal, "os", _os_proxy(posix_fallocate=full))
    fd = os.open(path, os.O_RDWR)
    try:
        g = GuardedFile(fd)
        g.seek(10 * PAGE)
        g.write(b"new")
        g.commit()
        assert isinstance(g.error, OSError) and g.error.errno == errno.ENOSPC
        monkeypatch.setattr(_wal, "os", os)  # room again: still nothing is committed
        g.seek(0)
        g.write(b"later")
        g.commit(durable=True)
        assert os.pread(fd, 1 << 20, 0) == before
        buf = bytearray(5)
        g.seek(0)
        g.readinto(buf)
        assert bytes(buf) == b"later"  # HDF5 keeps reading what it wrote
    finally:
        os.close(fd)


# DEFECT: when a step's last commit fails after its log is complete (EIO while it is applied),
# the message says "it keeps 1 completed step" but the archive (read through the log) has 2.
def test_a_failed_commit_reports_the_steps_the_archive_really_keeps(tmp_path, monkeypatch):
    path = tmp_path / "run.h5"
    w, seq, rig, _ = smoke_writer(path)
    real, calls = _wal.apply, {"n": 0}

    def apply(fd, log, **kw):
        calls["n"] += 1
        if calls["n"] == 1:  # step 1's commit: its log is in the file
            raise OSError(errno.EIO, "Input/output error")
        real(fd, log, **kw)

    monkeypatch.setattr(_wal, "apply", apply)
    with pytest.raises(ArchiveError) as caught:
        w.write_step(seq.steps[1], rig.play(seq, 1))
    w.close()
    monkeypatch.setattr(_wal, "apply", real)
    said = re.search(r"keeps (\d+) completed step", str(caught.value))
    if said is not None:  # no number at all is not a wrong one
        assert int(said.group(1)) == len(read_info(path).steps), str(caught.value)


def test_a_read_only_descriptor_cannot_replay_and_says_so(sweep, tmp_path):
    content, _ = sweep.pending[(0, 1)]
    left = tmp_path / "left.h5"
    left.write_bytes(content)
    digest = _sha(left)
    fd = os.open(left, os.O_RDONLY)
    with pytest.raises(OSError):
        HDF5Writer(fd, create=False)  # the writer owns and closes the descriptor
    with pytest.raises(OSError):
        os.fstat(fd)
    fd = os.open(left, os.O_RDONLY)
    try:
        assert len(_view(fd)) == _wal.find_log(fd).size  # read-only: read through
    finally:
        os.close(fd)
    assert _sha(left) == digest


def test_an_frf_file_is_written_in_one_commit_and_a_failed_commit_leaves_nothing(
    sweep, tmp_path, monkeypatch
):
    from sysid_jms.exceptions import SysidError
    from sysid_jms.frf import estimate_archive
    from sysid_jms.frf.io import read_frf, write_frf

    frfs = estimate_archive(sweep.out)
    good = write_frf(frfs, tmp_path / "good.h5")
    with open(good, "rb") as fh:
        assert _wal.find_log(fh.fileno()) is None
    assert len(read_frf(good)) == len(frfs)

    def apply(fd, log, **kw):
        raise OSError(errno.EIO, "Input/output error")

    monkeypatch.setattr(_wal, "apply", apply)
    with pytest.raises(SysidError) as caught:
        write_frf(frfs, tmp_path / "bad.h5")
    assert "\n" not in str(caught.value)
    assert not (tmp_path / "bad.h5").exists()


# --------------------------------------------------------------------------- the overlay


class _Model:
    """A file as POSIX keeps it: writes extend with zeros, truncation cuts or extends with zeros."""

    def __init__(self, content):
        self.b = bytearray(content)

    def write(self, at, data):
        if not data:
            return
        if len(self.b) < at:
            self.b.extend(bytes(at - len(self.b)))
        self.b[at : at + len(data)] = data

    def truncate(self, n):
        del self.b[n:]
        self.b.extend(bytes(n - len(self.b)))

    def read(self, at, n):
        return bytes(self.b[at : at + n]).ljust(n, b"\0")


def _apply_no_op(monkeypatch, logs):
    monkeypatch.setattr(_wal, "apply", lambda fd, log, **kw: logs.append(log))


def test_the_overlay_reads_writes_truncates_commits_and_replays_like_a_file(tmp_path, monkeypatch):
    rng = random.Random(20261217)
    real_apply = _wal.apply
    checked = 0
    for trial in range(40):
        path = tmp_path / f"m{trial}.bin"
        start = rng.randbytes(rng.choice([0, 1, PAGE - 1, PAGE, 2 * PAGE + 7, rng.randrange(9000)]))
        path.write_bytes(start)
        model = _Model(start)
        fd = os.open(path, os.O_RDWR)
        try:
            g = GuardedFile(fd)
            for _ in range(4):
                for _ in range(rng.randrange(1, 10)):
                    r = rng.random()
                    if r < 0.45:
                        n = rng.choice([0, 1, 7, PAGE - 1, PAGE, PAGE + 1, 5 * PAGE + 3])
                        at = (
                            rng.randrange(0, len(model.b) + 3 * PAGE)
                            if n
                            else rng.randrange(0, len(model.b) + 1)
                        )  # a zero-length write within the file
                        data = rng.randbytes(n)
                        g.seek(at)
                        assert g.write(data) == n
                        model.write(at, data)
                    elif r < 0.7:
                        n = rng.randrange(0, len(model.b) + 2 * PAGE + 1)
                        g.truncate(n)
                        model.truncate(n)
                    else:
                        at, n = (
                            rng.randrange(0, len(model.b) + 2 * PAGE),
                            rng.randrange(0, 3 * PAGE),
                        )
                        g.seek(at)
                        buf = bytearray(n)
                        assert g.readinto(buf) == n
                        assert bytes(buf) == model.read(at, n), (trial, at, n)
                at = rng.randrange(0, len(model.b) + PAGE)  # end each batch with a write
                data = rng.randbytes(rng.randrange(1, 2 * PAGE))
                g.seek(at)
                g.write(data)
                model.write(at, data)
                assert g.seek(0, os.SEEK_END) == len(model.b)
                how = rng.choice(["commit", "pending", "half"])
                if how == "commit":
                    g.commit()
                else:  # a kill after the trailer, or in the middle of the application
                    logs = []
                    _apply_no_op(monkeypatch, logs)
                    g.commit()
                    monkeypatch.setattr(_wal, "apply", real_apply)
                    assert g.error is None and len(logs) == 1
                    log = logs[0]
                    if how == "half":
                        for offset, content in log.data[: len(log.data) // 2 + 1]:
                            os.pwrite(fd, content[: len(content) // 2 + 1], offset)
                    raw = os.pread(fd, 1 << 24, 0)
                    ro = os.open(path, os.O_RDONLY)
                    try:
                        assert _view(ro) == bytes(model.b)  # a reader reads through
                    finally:
                        os.close(ro)
                    assert os.pread(fd, 1 << 24, 0) == raw  # and changes nothing
                    for _ in range(2):  # replaying twice is harmless
                        other = os.open(path, os.O_RDWR)
                        try:
                            GuardedFile(other)
                        finally:
                            os.close(other)
                assert g.error is None
                assert path.read_bytes() == bytes(model.b), (trial, how)
                checked += 1
        finally:
            os.close(fd)
    assert checked == 160


# DEFECT: truncating below the committed length and growing back to it, with no write,
# is no change to Overlay.__bool__: the commit is skipped, so this process reads zeros there
# and the file (and every later reader) keeps the old bytes.
def test_a_truncation_regrown_to_the_committed_length_is_committed(tmp_path):
    path = _base_file(tmp_path, 3 * PAGE)
    fd = os.open(path, os.O_RDWR)
    try:
        g = GuardedFile(fd)
        g.truncate(100)
        g.truncate(3 * PAGE)
        g.commit()
        here = bytearray(200)
        g.seek(100)
        g.readinto(here)
        assert bytes(here) == bytes(200)
        other = os.open(path, os.O_RDONLY)
        try:
            assert os.pread(other, 200, 100) == bytes(here)
        finally:
            os.close(other)
    finally:
        os.close(fd)


# DEFECT: (minor) a zero-length write past the end grows the file (Overlay.write sets size to
# the offset); a file (os.pwrite, io) does not grow on an empty write.
def test_a_zero_length_write_past_the_end_does_not_grow_the_file(tmp_path):
    path = _base_file(tmp_path, 100)
    fd = os.open(path, os.O_RDWR)
    try:
        g = GuardedFile(fd)
        g.seek(10_000)
        assert g.write(b"") == 0
        assert g.seek(0, os.SEEK_END) == 100
    finally:
        os.close(fd)


def test_reads_past_the_end_and_across_many_pages(tmp_path):
    path = _base_file(tmp_path, 3 * PAGE + 5)
    raw = path.read_bytes()
    fd = os.open(path, os.O_RDWR)
    try:
        g = GuardedFile(fd)
        big = random.Random(5).randbytes(40 * PAGE + 3)
        g.seek(PAGE // 2)
        g.write(big)
        want = raw[: PAGE // 2] + big
        buf = bytearray(len(want) + 3 * PAGE)
        g.seek(0)
        assert g.readinto(buf) == len(buf)
        assert bytes(buf) == want + bytes(3 * PAGE)  # past the end: zeros
        g.seek(1 << 40)
        far = bytearray(10)
        g.readinto(far)
        assert bytes(far) == bytes(10)
        g.commit()
        assert path.read_bytes() == want
    finally:
        os.close(fd)
