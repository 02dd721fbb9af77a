"""Crash consistency of archive writes: a kill at any point of a commit leaves an archive.

A kill -9 stops a process between two system calls, or inside one write (a
torn write). These tests record every change a step's commit makes to the file
(each ``pwrite``, ``ftruncate`` and ``posix_fallocate`` of sysid_jms._wal), then
build, with a replayer written here, the file as a kill after each prefix of
those changes would leave it, and after half of each write. Every such file
must open with exactly the steps of the commit before or after, with the same
samples, and must resume.

Power: the same enumeration over the writes HDF5 itself makes (what reached
the file directly before the redo log) finds torn archives; that test fails if
the enumeration stops seeing what damaged archives (3 of 400 random kills at
1 kHz, scripts/mc_kill9.py).
"""

from __future__ import annotations

import hashlib
import os
import types

import numpy as np
import pytest
from helpers import PROTOCOLS, smoke_writer

from sysid_jms import _wal
from sysid_jms.acquisition import CHANNELS
from sysid_jms.archive import ArchiveWriter, read_info, read_step
from sysid_jms.exceptions import ArchiveError
from sysid_jms.excitation import load_protocol

SMOKE = PROTOCOLS / "smoke.toml"


def _replay(content: bytes, ops: list[tuple]) -> bytearray:
    """What the file holds after ``ops`` (the oracle: a file is bytes, writes extend with zeros)."""
    out = bytearray(content)
    for op in ops:
        if op[0] == "write":
            _, at, data = op
            if len(out) < at:
                out.extend(bytes(at - len(out)))
            out[at : at + len(data)] = data
        elif op[0] == "truncate":
            n = op[1]
            del out[n:]
            out.extend(bytes(n - len(out)))
        else:  # allocate: the file grows to cover the range, with zeros
            end = op[1] + op[2]
            out.extend(bytes(max(0, end - len(out))))
    return out


def _crash_points(ops: list[tuple]):
    """Every prefix of ``ops``, and each write cut in half: what a kill can leave."""
    for i in range(len(ops) + 1):
        yield ops[:i]
        if i < len(ops) and ops[i][0] == "write" and len(ops[i][2]) > 1:
            _, at, data = ops[i]
            yield [*ops[:i], ("write", at, data[: len(data) // 2])]


@pytest.fixture
def recorded(monkeypatch):
    """Record every change sysid_jms._wal makes to a file, in order."""
    ops: list[tuple] = []

    def pwrite(fd, data, at):
        n = os.pwrite(fd, data, at)
        ops.append(("write", at, bytes(memoryview(data)[:n])))
        return n

    def ftruncate(fd, n):
        os.ftruncate(fd, n)
        ops.append(("truncate", n))

    def posix_fallocate(fd, at, n):
        os.posix_fallocate(fd, at, n)
        ops.append(("allocate", at, n))

    proxy = types.SimpleNamespace(**{k: getattr(os, k) for k in dir(os) if not k.startswith("__")})
    proxy.pwrite, proxy.ftruncate, proxy.posix_fallocate = pwrite, ftruncate, posix_fallocate
    monkeypatch.setattr(_wal, "os", proxy)
    return ops


def _steps_of(path):
    return [s.index for s in read_info(path).steps]


def test_a_kill_at_any_point_of_a_commit_leaves_the_commit_before_or_after(tmp_path, recorded):
    protocol = load_protocol(SMOKE)
    path = tmp_path / "run.h5"
    w, seq, rig, first = smoke_writer(path)
    recordings = {0: first}
    checked = replayed = 0
    for index in (1, 2):  # a big step after one, then a short one
        recording = rig.play(seq, index)
        recordings[index] = recording
        before = path.read_bytes()
        recorded.clear()
        w.write_step(seq.steps[index], recording)
        after = path.read_bytes()
        assert _replay(before, recorded) == after  # the recorder saw every change
        for n, ops in enumerate(_crash_points(list(recorded))):
            left = tmp_path / f"crash{index}_{n}.h5"
            left.write_bytes(_replay(before, ops))
            digest = hashlib.sha256(left.read_bytes()).hexdigest()
            steps = _steps_of(left)  # it opens
            assert steps in (list(range(index)), list(range(index + 1))), (n, steps)
            for i in steps[-2:]:  # the steps a commit touches: the new one and the one before
                data = read_step(left, i)
                assert all(np.array_equal(data[c], getattr(recordings[i], c)) for c in CHANNELS)
            assert (
                hashlib.sha256(left.read_bytes()).hexdigest() == digest
            )  # reading changed nothing
            with open(left, "rb") as fh:
                replayed += _wal.find_log(fh.fileno()) is not None
            if n % 4 == 0 or steps == list(range(index + 1)):  # resume: replays a log, if any
                writer, first = ArchiveWriter.resume(left, protocol=protocol)
                writer.close()
                assert first == len(steps) and _steps_of(left) == steps
                with open(left, "rb") as fh:
                    assert _wal.find_log(fh.fileno()) is None
            checked += 1
    w.close()
    print(f"{checked} crash points, {replayed} with a committed log")
    assert checked > 20 and replayed >= 2  # kills between the log and its application were seen


def test_the_same_enumeration_finds_torn_archives_without_the_log(tmp_path, monkeypatch):
    """Power: HDF5's own writes, had they reached the file in order, leave damaged prefixes."""
    raw: list[tuple] = []
    real_write, real_truncate = _wal.Overlay.write, _wal.Overlay.truncate

    def write(self, data, offset):
        raw.append(("write", offset, bytes(data)))
        real_write(self, data, offset)

    def truncate(self, size):
        raw.append(("truncate", size))
        real_truncate(self, size)

    monkeypatch.setattr(_wal.Overlay, "write", write)
    monkeypatch.setattr(_wal.Overlay, "truncate", truncate)
    path = tmp_path / "run.h5"
    w, seq, rig, _ = smoke_writer(path)
    before = path.read_bytes()
    raw.clear()
    w.write_step(seq.steps[1], rig.play(seq, 1))
    w.close()
    points = list(_crash_points(raw))  # on 2026-12-17: 47 of 223 damaged
    for ops in points:
        left = tmp_path / "raw.h5"
        left.write_bytes(_replay(before, ops))
        try:
            _steps_of(left)
        except ArchiveError:
            return  # a torn archive: the enumeration sees what killed sweeps left
    pytest.fail(f"no damaged prefix among {len(points)} of {len(raw)} raw writes")


def test_a_log_cut_short_is_ignored_and_a_forged_trailer_is_not_a_log(tmp_path):
    path = tmp_path / "f.bin"
    path.write_bytes(b"x" * 5000)
    fd = os.open(path, os.O_RDWR)
    try:
        _wal.commit(fd, [(100, b"abc"), (4096, b"z" * 10)], [(200, 50)], 4200)
        assert (
            path.read_bytes()
            == b"x" * 100 + b"abc" + b"x" * 97 + bytes(50) + b"x" * 3846 + b"z" * 10 + b"x" * 94
        )
        assert _wal.find_log(fd) is None  # applied and removed
        whole = path.read_bytes()
        os.pwrite(fd, b"SJMSWALT" + bytes(48), len(whole))  # a trailer-shaped tail, not a log
        assert _wal.find_log(fd) is None
    finally:
        os.close(fd)
