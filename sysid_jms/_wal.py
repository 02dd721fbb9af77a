"""A redo log that makes each commit of an HDF5 file atomic against a kill -9.

HDF5 updates its metadata in place (the superblock's end of allocation, a
group's B-tree and heap, object headers) and its metadata cache may write
entries at any moment, not only at a flush. A process killed in between
leaves a file whose metadata points past its end (measured: 3 of 400 random
kills of a 1 kHz sweep). So nothing HDF5 writes reaches the file directly:
:class:`Overlay` keeps every write since the last commit in memory, as 4 KiB
pages that reads see, and :func:`commit` makes them one transaction:

1. room is allocated for the new data and the log (a full disk fails here,
   before a byte is written);
2. the log is appended past everything the file holds: the changed ranges,
   the ranges to zero and the file's new length, then a trailer naming the
   log's start, its length and its SHA-256, written last;
3. the ranges are written to their places;
4. the file is truncated to its new length, which removes the log.

A kill before the trailer is complete leaves the previous commit's file (with
bytes past HDF5's end of allocation, which HDF5 ignores). A kill after it
leaves a log that :func:`find_log` recognises: a writer replays it
(:func:`apply`, which may be repeated), a reader reads through it
(:meth:`Overlay.load`: its ranges laid over the file's bytes as they are
read) and changes nothing. A log that breaks any rule of the format (its
hash, its bounds, overlapping ranges, over 1 GiB) is not a log. A commit
marked durable also calls ``fdatasync`` before step 3 and before step 4, and
``fsync`` after it (a power failure then keeps the commit too); the others
are safe against a killed process, not against a lost page cache.
"""

from __future__ import annotations

import bisect
import contextlib
import errno
import hashlib
import os
import struct
from collections.abc import Callable
from dataclasses import dataclass

__all__ = ["PAGE", "Committed", "Log", "Overlay", "apply", "commit", "find_log"]

PAGE = 4096
_BODY_MAGIC = b"SJMSWAL1"
_TRAILER_MAGIC = b"SJMSWALT"
_HEAD = struct.Struct("<8sQQ")  # magic, final size, number of ranges
_RANGE = struct.Struct("<BQQ")  # kind (0 data, 1 zeros), offset, length
_TRAILER = struct.Struct("<8sQQ32s")  # magic, start, body length, SHA-256 of the body
_DATA, _ZEROS = 0, 1
#: A log larger than this is not read (a forged trailer could claim terabytes), and a
#: commit larger than this is refused before anything is written.
_MAX_LOG_BYTES = 1 << 30
#: At most this many ranges in a log (a commit's pages are coalesced: a step needs a few).
_MAX_RANGES = 1 << 20
_NO_FALLOCATE = {errno.EOPNOTSUPP, errno.ENOSYS, errno.EINVAL}


class Committed(OSError):
    """A commit failed after its log was complete: the commit holds (the next open replays it)."""


@dataclass(frozen=True)
class Log:
    """One committed transaction: ranges of data and of zeros, and the file's new length.

    Attributes
    ----------
    data : tuple of (int, bytes)
        Offset and content of each changed range (bytes or a memoryview).
    zeros : tuple of (int, int)
        Offset and length of each range that reads as zeros afterwards. No
        two ranges of either kind overlap.
    size : int
        The file's length afterwards.
    start : int
        Where the log itself begins in the file (everything from there on is the log).
    """

    data: tuple[tuple[int, bytes], ...]
    zeros: tuple[tuple[int, int], ...]
    size: int
    start: int


def _read_exact(fd: int, n: int, at: int) -> bytes:
    parts, done = [], 0
    while done < n:
        chunk = os.pread(fd, n - done, at + done)
        if not chunk:
            break
        parts.append(chunk)
        done += len(chunk)
    return b"".join(parts)


def _write_all(fd: int, data: bytes | memoryview, at: int) -> None:
    view = memoryview(data)
    done = 0
    while done < len(view):
        done += os.pwrite(fd, view[done:], at + done)


def find_log(fd: int) -> Log | None:
    """Return the committed log at the end of an open file, or None if there is none.

    A log counts only when its trailer is the file's last bytes, names a
    start and a length that end there, and its SHA-256 matches; everything it
    describes lies before its start, and no two of its ranges overlap.
    Anything else (a log a kill cut short, a file that is not ours, a file
    whose log a writer removes while it is read) is None.
    """
    end = os.fstat(fd).st_size
    if end < _TRAILER.size + _HEAD.size:
        return None
    tail = _read_exact(fd, _TRAILER.size, end - _TRAILER.size)
    if len(tail) != _TRAILER.size:  # truncated since the fstat: a writer removed its log
        return None
    magic, start, length, digest = _TRAILER.unpack(tail)
    if magic != _TRAILER_MAGIC or length > _MAX_LOG_BYTES or start + length + _TRAILER.size != end:
        return None
    body = _read_exact(fd, length, start)
    if len(body) != length or hashlib.sha256(body).digest() != digest:
        return None
    return _parse(memoryview(body), start)


def _parse(body: memoryview, start: int) -> Log | None:
    """Read a log's body (its hash checked); None where it breaks a rule of the format."""
    try:
        magic, size, count = _HEAD.unpack_from(body, 0)
        if magic != _BODY_MAGIC or size > start or count > _MAX_RANGES:
            return None
        at, data, zeros, spans = _HEAD.size, [], [], []
        for _ in range(count):
            kind, offset, length = _RANGE.unpack_from(body, at)
            at += _RANGE.size
            if kind not in (_DATA, _ZEROS) or offset + length > start:
                return None
            if kind == _DATA:
                if at + length > len(body):
                    return None
                data.append((offset, body[at : at + length]))  # a view: no copy
                at += length
            else:
                zeros.append((offset, length))
            spans.append((offset, offset + length))
    except struct.error:
        return None
    spans.sort()
    if any(a[1] > b[0] for a, b in zip(spans, spans[1:], strict=False)):
        return None  # overlapping ranges: not a log of ours
    if sum(n for _, n in zeros) > _MAX_LOG_BYTES or at != len(body):
        return None
    return Log(tuple(data), tuple(zeros), size, start)


def apply(fd: int, log: Log, *, durable: bool = False) -> None:
    """Write a log's ranges to their places and truncate the file to its length (repeatable).

    With ``durable``, the writes are forced to disk before the truncation
    removes the log (else a power failure could keep the truncation and lose them).

    Raises
    ------
    OSError
        If a write fails (the log stays in the file, so the commit still holds).
    """
    for offset, content in log.data:
        _write_all(fd, content, offset)
    zero = bytes(min(1 << 20, max((n for _, n in log.zeros), default=0)))
    for offset, length in log.zeros:
        for at in range(offset, offset + length, len(zero)):
            _write_all(fd, memoryview(zero)[: min(len(zero), offset + length - at)], at)
    if durable:
        _datasync(fd)
    os.ftruncate(fd, log.size)


def commit(
    fd: int,
    data: list[tuple[int, bytes]],
    zeros: list[tuple[int, int]],
    size: int,
    *,
    durable: bool = False,
) -> None:
    """Make ``data`` and ``zeros`` the file's content and ``size`` its length, atomically.

    Parameters
    ----------
    fd : int
        The file, open for reading and writing.
    data : list of (int, bytes)
        Ranges to write (offset, content), each ending at or before ``size``.
    zeros : list of (int, int)
        Ranges (offset, length) that must read as zeros; no range of either
        kind overlaps another.
    size : int
        The file's new length.
    durable : bool
        Also force the log, then the writes, then the result to disk
        (``fdatasync``, ``fdatasync``, ``fsync``).

    Raises
    ------
    OSError
        ENOSPC, EFBIG, EIO, ... Before the log is complete the file is as the
        previous commit left it. A commit too large for a log (over
        :data:`_MAX_LOG_BYTES`) is refused (EFBIG) before anything is written.
    Committed
        If a step after the log was complete failed: the commit holds, and
        the next open completes it.
    """
    now = os.fstat(fd).st_size
    if not data and not zeros:
        if size != now:
            os.ftruncate(fd, size)  # one truncation is atomic by itself
        if durable:
            os.fsync(fd)
        return
    ends = [o + len(c) for o, c in data] + [o + n for o, n in zeros]
    start = max(now, size, *ends)
    head = _HEAD.pack(_BODY_MAGIC, size, len(data) + len(zeros))
    parts = [head]
    for offset, content in data:
        parts += [_RANGE.pack(_DATA, offset, len(content)), content]
    parts += [_RANGE.pack(_ZEROS, offset, length) for offset, length in zeros]
    length = sum(len(part) for part in parts)
    if length > _MAX_LOG_BYTES or len(data) + len(zeros) > _MAX_RANGES:
        raise OSError(errno.EFBIG, "one flush is too large for the redo log (1 GiB)")
    digest = hashlib.sha256()
    for part in parts:
        digest.update(part)
    trailer = _TRAILER.pack(_TRAILER_MAGIC, start, length, digest.digest())
    try:
        if start + length + len(trailer) > now:
            try:  # the new data and the log: a full disk fails here, before any write
                _allocate(fd, now, start + length + len(trailer) - now)
            except OSError as exc:
                if exc.errno not in _NO_FALLOCATE:
                    raise
        at = start
        for part in parts:  # the body, written in its parts (no joined copy of the data)
            _write_all(fd, part, at)
            at += len(part)
        _write_all(fd, trailer, at)  # last: the commit point
    except OSError:
        with contextlib.suppress(OSError):  # the previous commit, without the cut log
            os.ftruncate(fd, now)
        raise
    try:
        if durable:
            _datasync(fd)
        apply(fd, Log(tuple(data), tuple(zeros), size, start), durable=durable)
        if durable:
            os.fsync(fd)
    except OSError as exc:
        raise Committed(exc.errno, exc.strerror) from exc


def _datasync(fd: int) -> None:
    """``fdatasync``, or ``fsync`` where there is none (macOS)."""
    (getattr(os, "fdatasync", None) or os.fsync)(fd)


def _allocate(fd: int, at: int, n: int) -> None:
    """``posix_fallocate`` where there is one (not on macOS: the write then finds a full disk)."""
    allocate = getattr(os, "posix_fallocate", None)
    if allocate is not None:
        allocate(fd, at, n)


class Overlay:
    """What HDF5 wrote since the last commit: 4 KiB pages over a file that reads see first.

    Parameters
    ----------
    read_base : callable
        ``read_base(view, offset)`` fills ``view`` with the committed file's
        bytes from ``offset`` (zeros past its end).
    size : int
        The file's length as HDF5 sees it.
    """

    def __init__(self, read_base: Callable[[memoryview, int], None], size: int) -> None:
        self._read_base = read_base
        self._pages: dict[int, bytearray] = {}
        self.size = size
        #: Committed bytes from here on read as zeros (HDF5 truncated the file below them).
        self.base_end = size
        self._committed_size = size
        #: A committed log read through (:meth:`load`): its ranges, sorted, and their starts.
        self._spans: list[tuple[int, int, bytes | memoryview | None]] = []
        self._starts: list[int] = []

    def __bool__(self) -> bool:
        committed = self._committed_size
        return bool(self._pages) or self.size != committed or self.base_end != committed

    def _base(self, view: memoryview, offset: int) -> None:
        valid = max(0, min(len(view), self.base_end - offset))
        if valid:
            self._read_base(view[:valid], offset)
            if self._spans:
                self._through(view[:valid], offset)
        if valid < len(view):
            view[valid:] = bytes(len(view) - valid)

    def _through(self, view: memoryview, offset: int) -> None:
        """Lay the log's ranges over committed bytes just read."""
        end = offset + len(view)
        i = max(bisect.bisect_right(self._starts, offset) - 1, 0)
        while i < len(self._spans) and self._spans[i][0] < end:
            a, b, content = self._spans[i]
            lo, hi = max(a, offset), min(b, end)
            if lo < hi:
                part = bytes(hi - lo) if content is None else content[lo - a : hi - a]
                view[lo - offset : hi - offset] = part
            i += 1

    def read(self, view: memoryview, offset: int) -> None:
        """Fill ``view`` with the file's bytes from ``offset`` as HDF5 wrote them."""
        if not self._pages:
            self._base(view, offset)
            return
        at, end = offset, offset + len(view)
        while at < end:
            page, inner = divmod(at, PAGE)
            n = min(PAGE - inner, end - at)
            content = self._pages.get(page)
            if content is not None:
                view[at - offset : at - offset + n] = content[inner : inner + n]
            else:  # a run of pages not written since the commit: one read
                stop = at + n
                while stop < end and stop // PAGE not in self._pages:
                    stop = min(stop + PAGE, end)
                self._base(view[at - offset : stop - offset], at)
                n = stop - at
            at += n

    def write(self, data: memoryview, offset: int) -> None:
        """Keep a write in memory."""
        if not len(data):  # as a file: an empty write changes nothing, not even the length
            return
        at, end = offset, offset + len(data)
        while at < end:
            page, inner = divmod(at, PAGE)
            n = min(PAGE - inner, end - at)
            content = self._pages.get(page)
            if content is None:
                content = bytearray(PAGE)
                if n < PAGE:  # a partial page keeps the rest of what it held
                    self._base(memoryview(content), page * PAGE)
                self._pages[page] = content
            content[inner : inner + n] = data[at - offset : at - offset + n]
            at += n
        self.size = max(self.size, end)

    def truncate(self, size: int) -> None:
        """Set the file's length; what lay past it reads as zeros if the file grows again."""
        first = -(-size // PAGE)
        for page in [p for p in self._pages if p >= first]:
            del self._pages[page]
        tail = self._pages.get(size // PAGE)
        if tail is not None:
            tail[size % PAGE :] = bytes(PAGE - size % PAGE)
        self.base_end = min(self.base_end, size)
        self.size = size

    def transaction(self) -> tuple[list[tuple[int, bytes]], list[tuple[int, int]], int]:
        """Return what a commit makes of the pages: data ranges, zero ranges, the length."""
        runs: list[tuple[int, list[bytearray]]] = []  # consecutive pages, joined once
        for page in sorted(self._pages):
            offset = page * PAGE
            if offset >= self.size:
                continue
            content = self._pages[page][: self.size - offset]
            if runs and runs[-1][0] + PAGE * len(runs[-1][1]) == offset:
                runs[-1][1].append(content)
            else:
                runs.append((offset, [content]))
        data = [(offset, b"".join(parts)) for offset, parts in runs]
        zeros: list[tuple[int, int]] = []
        at, stop = self.base_end, min(self._committed_size, self.size)
        for offset, content in data:  # committed bytes past a truncation that stay in the file
            if at >= stop:
                break
            if offset > at:
                zeros.append((at, min(offset, stop) - at))
            at = max(at, offset + len(content))
        if at < stop:
            zeros.append((at, stop - at))
        return data, zeros, self.size

    def committed(self) -> None:
        """Forget the pages: the file now holds them."""
        self._pages.clear()
        self._committed_size = self.base_end = self.size

    def load(self, log: Log) -> None:
        """Read through a committed log without applying it (a reader changes nothing).

        Its ranges are laid over the committed bytes as they are read (no
        copy: a log's zero ranges may claim far more than memory holds).
        """
        spans = [(o, o + len(c), c) for o, c in log.data] + [(o, o + n, None) for o, n in log.zeros]
        self._spans = sorted((s for s in spans if s[0] < s[1]), key=lambda s: s[0])
        self._starts = [s[0] for s in self._spans]
        self.truncate(log.size)
        self.base_end = min(self.base_end, log.start)
