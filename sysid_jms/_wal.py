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
(:func:`apply`, which may be repeated), a reader reads through it in memory
and changes nothing. A commit marked durable also calls ``fdatasync`` before
step 3 and ``fsync`` after step 4 (a power failure then keeps the commit too);
the others are safe against a killed process, not against a lost page cache.
"""

from __future__ import annotations

import errno
import hashlib
import os
import struct
from collections.abc import Callable
from dataclasses import dataclass

__all__ = ["PAGE", "Log", "Overlay", "apply", "commit", "find_log"]

PAGE = 4096
_BODY_MAGIC = b"SJMSWAL1"
_TRAILER_MAGIC = b"SJMSWALT"
_HEAD = struct.Struct("<8sQQ")  # magic, final size, number of ranges
_RANGE = struct.Struct("<BQQ")  # kind (0 data, 1 zeros), offset, length
_TRAILER = struct.Struct("<8sQQ32s")  # magic, start, body length, SHA-256 of the body
_DATA, _ZEROS = 0, 1
#: A log larger than this is not read (a forged trailer could claim terabytes).
_MAX_LOG_BYTES = 1 << 30
_NO_FALLOCATE = {errno.EOPNOTSUPP, errno.ENOSYS, errno.EINVAL}


@dataclass(frozen=True)
class Log:
    """One committed transaction: ranges of data and of zeros, and the file's new length.

    Attributes
    ----------
    data : tuple of (int, bytes)
        Offset and content of each changed range.
    zeros : tuple of (int, int)
        Offset and length of each range that reads as zeros afterwards.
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
    describes lies before its start. Anything else (a log a kill cut short,
    a file that is not ours) is None.
    """
    end = os.fstat(fd).st_size
    if end < _TRAILER.size + _HEAD.size:
        return None
    magic, start, length, digest = _TRAILER.unpack(
        _read_exact(fd, _TRAILER.size, end - _TRAILER.size)
    )
    if magic != _TRAILER_MAGIC or length > _MAX_LOG_BYTES or start + length + _TRAILER.size != end:
        return None
    body = _read_exact(fd, length, start)
    if len(body) != length or hashlib.sha256(body).digest() != digest:
        return None
    return _parse(body, start)


def _parse(body: bytes, start: int) -> Log | None:
    try:
        magic, size, count = _HEAD.unpack_from(body, 0)
        if magic != _BODY_MAGIC or size > start:
            return None
        at, data, zeros = _HEAD.size, [], []
        for _ in range(count):
            kind, offset, length = _RANGE.unpack_from(body, at)
            at += _RANGE.size
            if kind not in (_DATA, _ZEROS) or offset + length > start:
                return None
            if kind == _DATA:
                if at + length > len(body):
                    return None
                data.append((offset, body[at : at + length]))
                at += length
            else:
                zeros.append((offset, length))
    except struct.error:
        return None
    return Log(tuple(data), tuple(zeros), size, start) if at == len(body) else None


def apply(fd: int, log: Log) -> None:
    """Write a log's ranges to their places and truncate the file to its length (repeatable).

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
        Ranges (offset, length) that must read as zeros.
    size : int
        The file's new length.
    durable : bool
        Also force the log and then the result to disk (``fdatasync``, ``fsync``).

    Raises
    ------
    OSError
        ENOSPC, EFBIG, EIO, ... Before the log is complete the file is as the
        previous commit left it; after, the log completes the commit on the
        next open.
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
    parts = [_HEAD.pack(_BODY_MAGIC, size, len(data) + len(zeros))]
    for offset, content in data:
        parts += [_RANGE.pack(_DATA, offset, len(content)), content]
    parts += [_RANGE.pack(_ZEROS, offset, length) for offset, length in zeros]
    body = b"".join(parts)
    trailer = _TRAILER.pack(_TRAILER_MAGIC, start, len(body), hashlib.sha256(body).digest())
    try:
        if start + len(body) + len(trailer) > now:
            try:  # the new data and the log: a full disk fails here, before any write
                os.posix_fallocate(fd, now, start + len(body) + len(trailer) - now)
            except OSError as exc:
                if exc.errno not in _NO_FALLOCATE:
                    raise
        _write_all(fd, body, start)
        _write_all(fd, trailer, start + len(body))  # last: the commit point
    except OSError:
        _quietly(lambda: os.ftruncate(fd, now))  # the previous commit, without the cut log
        raise
    if durable:
        os.fdatasync(fd)
    apply(fd, Log(tuple(data), tuple(zeros), size, start))
    if durable:
        os.fsync(fd)


def _quietly(action: Callable[[], object]) -> None:
    try:
        action()
    except OSError:
        pass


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

    def __bool__(self) -> bool:
        return bool(self._pages) or self.size != self._committed_size

    def _base(self, view: memoryview, offset: int) -> None:
        valid = max(0, min(len(view), self.base_end - offset))
        if valid:
            self._read_base(view[:valid], offset)
        if valid < len(view):
            view[valid:] = bytes(len(view) - valid)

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
        data: list[tuple[int, bytes]] = []
        for page in sorted(self._pages):
            offset = page * PAGE
            if offset >= self.size:
                continue
            content = self._pages[page][: self.size - offset]
            if data and data[-1][0] + len(data[-1][1]) == offset:
                data[-1] = (data[-1][0], data[-1][1] + content)
            else:
                data.append((offset, bytes(content)))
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
        """Read through a committed log without applying it (a reader changes nothing)."""
        for offset, length in log.zeros:
            self.write(memoryview(bytes(length)), offset)
        for offset, content in log.data:
            self.write(memoryview(content), offset)
        self.truncate(log.size)
        self.base_end = min(self.base_end, log.start)
