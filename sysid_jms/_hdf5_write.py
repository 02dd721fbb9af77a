"""Writing HDF5 files so that a kill leaves a committed file and a failed write is one error.

h5py reads and writes through a :class:`GuardedFile` (a file object on a
descriptor). HDF5's writes stay in memory until :meth:`HDF5Writer.flush`
commits them through a redo log (:mod:`sysid_jms._wal`), so a process killed
at any moment leaves the file of its last commit, never a torn one.

HDF5 does not survive a failed write either: the dataset or file close that
follows can crash the process (a full disk ended sweeps with a segmentation
fault). A commit that fails (a full or read-only disk) is kept and reported
once, HDF5 never sees it, and the file keeps the commit before;
:class:`HDF5Writer` checks it after each HDF5 call. Readers use a read-only
:class:`GuardedFile` too (see :func:`sysid_jms._hdf5.open_hdf5_fd`), which
reads through a committed log that a kill left, changing nothing.

:meth:`HDF5Writer.create_new` is the one way a new HDF5 file is created:
exclusively (``O_EXCL``), never through a symlink (``O_NOFOLLOW``), with the
write lock taken (:func:`lock_exclusive`).
"""

from __future__ import annotations

import contextlib
import errno
import fcntl
import io
import os
from pathlib import Path
from typing import Any

import h5py

from . import _wal

__all__ = ["GuardedFile", "HDF5Writer", "lock_exclusive"]

_CREATE_FLAGS = os.O_RDWR | os.O_CREAT | os.O_EXCL | os.O_NOFOLLOW | getattr(os, "O_CLOEXEC", 0)


def lock_exclusive(fd: int) -> None:
    """Take the write lock (``flock(LOCK_EX)``, without waiting) of an open file.

    Readers see a file whose lock is held as being written. A file system
    without locks (ENOLCK, EOPNOTSUPP: NFS without a lock daemon, some FUSE
    mounts) is not an error: the file is written unlocked.

    Raises
    ------
    BlockingIOError
        If another process holds a lock on the file.
    """
    try:
        fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
    except BlockingIOError:
        raise
    except OSError:
        pass  # a file system without locks


class GuardedFile(io.RawIOBase):
    """The file object through which h5py reads and writes: commits are atomic, failures kept.

    Nothing HDF5 writes reaches the file until :meth:`commit`: writes are kept
    in a :class:`~sysid_jms._wal.Overlay` that reads see, and a commit makes
    them one transaction through a redo log (see :mod:`sysid_jms._wal`), so a
    process killed at any moment leaves the file of a commit. Opening a file
    that ends in a committed log replays it (read-write) or reads through it
    (read-only, changing nothing).

    The first failed commit (ENOSPC, EFBIG, EROFS, EIO) is kept in
    :attr:`error`; the writes stay in memory, so HDF5's state stays
    consistent and closing is safe, and no later commit is tried: the file
    keeps the last commit before the failure. The caller checks :attr:`error`
    after each HDF5 call (see :class:`HDF5Writer`).

    Raises
    ------
    OSError
        If a committed log found at opening cannot be replayed.
    """

    def __init__(self, fd: int, *, read_only: bool = False) -> None:
        super().__init__()
        self._fd = fd
        self._pos = 0
        self._read_only = read_only
        self.error: OSError | None = None
        log = _wal.find_log(fd)
        if log is not None and not read_only:
            _wal.apply(fd, log)  # a kill left a committed log: complete the commit
        self._overlay = _wal.Overlay(self._read_committed, os.fstat(fd).st_size)
        if log is not None and read_only:
            self._overlay.load(log)

    def _read_committed(self, view: memoryview, offset: int) -> None:
        done = 0
        while done < len(view):
            n = os.preadv(self._fd, [view[done:]], offset + done)
            if n == 0:
                view[done:] = bytes(len(view) - done)
                return
            done += n

    def readable(self) -> bool:  # noqa: D102
        return True

    def seekable(self) -> bool:  # noqa: D102
        return True

    def seek(self, offset: int, whence: int = os.SEEK_SET) -> int:  # noqa: D102
        if whence == os.SEEK_SET:
            self._pos = offset
        elif whence == os.SEEK_CUR:
            self._pos += offset
        else:
            self._pos = self._overlay.size + offset
        return self._pos

    def tell(self) -> int:  # noqa: D102
        return self._pos

    def writable(self) -> bool:  # noqa: D102
        return not self._read_only

    def readinto(self, buffer: Any) -> int:  # noqa: D102
        view = memoryview(buffer).cast("B")
        self._overlay.read(view, self._pos)  # past the end: zeros, as HDF5's own drivers read
        self._pos += len(view)
        return len(view)

    def write(self, data: Any) -> int:  # noqa: D102
        if self._read_only:
            raise OSError(errno.EBADF, "file opened read-only")
        view = memoryview(data).cast("B")
        self._overlay.write(view, self._pos)
        self._pos += len(view)
        return len(view)

    def truncate(self, size: int | None = None) -> int:  # noqa: D102
        if self._read_only:
            raise OSError(errno.EBADF, "file opened read-only")
        size = self._pos if size is None else size
        self._overlay.truncate(size)
        return size

    def flush(self) -> None:  # noqa: D102
        return None

    def commit(self, *, durable: bool = False) -> None:
        """Make everything written since the last commit part of the file, atomically.

        After a failure (kept in :attr:`error`, not raised) nothing is committed again.
        """
        if self._read_only or self.error is not None:
            return
        try:
            if not self._overlay:
                if durable:
                    os.fsync(self._fd)
                return
            _wal.commit(self._fd, *self._overlay.transaction(), durable=durable)
        except OSError as exc:
            self.error = exc
            return
        self._overlay.committed()


class HDF5Writer:
    """An HDF5 file written through a :class:`GuardedFile` on a descriptor the caller opened.

    The caller opens the descriptor (exclusively created, or checked to be
    a regular file, never through a symlink) and takes its lock; the writer
    owns it from then on (also when this constructor raises) and closes it
    in :meth:`close`. h5py's own file lock is not used (the caller's
    ``flock`` on the descriptor is the lock).

    Parameters
    ----------
    fd : int
        Open for reading and writing.
    create : bool
        Create a new file (the descriptor's file is empty) or open an existing one.

    Raises
    ------
    OSError
        If HDF5 cannot open the file, or a write failed while it did (the
        file and the descriptor are closed).
    """

    def __init__(self, fd: int, *, create: bool) -> None:
        self.fd = fd
        try:
            self.guard = GuardedFile(fd)
            self.file = h5py.File(self.guard, "w" if create else "r+", locking=False)
        except BaseException:
            os.close(fd)
            self.fd = -1
            raise
        try:
            self.check()
        except BaseException:
            self.close()
            raise

    @classmethod
    def create_new(cls, path: str | Path) -> HDF5Writer:
        """Create a new HDF5 file at ``path``: exclusively, not through a symlink, locked.

        Raises
        ------
        OSError
            If something exists at ``path`` (a dangling symlink included), the
            file cannot be created, or another process holds its lock.
        """
        fd = os.open(path, _CREATE_FLAGS, 0o644)
        try:
            lock_exclusive(fd)
        except BaseException:
            os.close(fd)
            raise
        return cls(fd, create=True)

    def check(self) -> None:
        """Raise the first failed write's OSError, if any."""
        if self.guard.error is not None:
            raise self.guard.error

    def flush(self) -> None:
        """Flush HDF5's buffers and commit them atomically; raise the OSError of a failed commit."""
        self.file.flush()
        self.guard.commit()
        self.check()

    def sync(self) -> None:
        """Flush, commit, and force the commit to disk (``fdatasync`` and ``fsync``)."""
        self.file.flush()
        self.guard.commit(durable=True)
        self.check()

    def close(self) -> OSError | None:
        """Close the file and its descriptor; never raises.

        Returns
        -------
        OSError or None
            The first commit that failed (then nothing after it reached the file).
        """
        if self.fd >= 0:
            with contextlib.suppress(Exception):
                self.file.close()
            self.guard.commit(durable=True)  # what closing wrote; nothing after a failure
            with contextlib.suppress(Exception):
                self.guard.close()
            with contextlib.suppress(OSError):
                os.close(self.fd)
            self.fd = -1
        return self.guard.error
