"""Writing HDF5 files so that a failed write (a full or read-only disk) is one error, never a crash.

HDF5 does not survive a failed write: the dataset or file close that follows
can crash the process (a full disk ended sweeps with a segmentation fault).
h5py therefore reads and writes through a :class:`GuardedFile` (a file object
on a descriptor), which keeps the first failed write from HDF5 and reports it
afterwards; :class:`HDF5Writer` checks it after each HDF5 call. Readers use a
read-only :class:`GuardedFile` too (see :func:`sysid_jms._hdf5.open_hdf5_fd`).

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
    """A file object through which h5py writes, that never lets HDF5 see a failed write.

    The first failed write (ENOSPC, EFBIG, EROFS, EIO) is kept in
    :attr:`error`, and it and every later write and truncate are dropped while
    reported as done, so HDF5's state stays consistent and closing is safe;
    the file keeps what was written before the failure. The caller checks
    :attr:`error` after each HDF5 call (see :class:`HDF5Writer`).
    """

    def __init__(self, fd: int, *, read_only: bool = False) -> None:
        super().__init__()
        self._fd = fd
        self._pos = 0
        self._read_only = read_only
        self._dropped: list[tuple[int, bytes]] = []
        self.error: OSError | None = None
        #: End of the furthest write so far (where HDF5's next new data goes, roughly).
        self.high_water = 0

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
            self._pos = os.fstat(self._fd).st_size + offset
        return self._pos

    def tell(self) -> int:  # noqa: D102
        return self._pos

    def writable(self) -> bool:  # noqa: D102
        return not self._read_only

    def readinto(self, buffer: Any) -> int:  # noqa: D102
        view = memoryview(buffer).cast("B")
        n = os.preadv(self._fd, [view], self._pos)
        if self._dropped:  # what HDF5 wrote after a failure: it reads back what it wrote
            view[n:] = bytes(len(view) - n)
            n = len(view)
            start, stop = self._pos, self._pos + n
            for at, data in self._dropped:
                lo, hi = max(at, start), min(at + len(data), stop)
                if lo < hi:
                    view[lo - start : hi - start] = data[lo - at : hi - at]
        self._pos += n
        return n

    def write(self, data: Any) -> int:  # noqa: D102
        if self._read_only:
            raise OSError(errno.EBADF, "file opened read-only")
        view = memoryview(data).cast("B")
        if self.error is None:
            try:
                done = 0
                while done < len(view):
                    done += os.pwrite(self._fd, view[done:], self._pos + done)
            except OSError as exc:
                self.error = exc
        if self.error is not None:
            self._dropped.append((self._pos, bytes(view)))
        self._pos += len(view)
        self.high_water = max(self.high_water, self._pos)
        return len(view)

    def truncate(self, size: int | None = None) -> int:  # noqa: D102
        if self._read_only:
            raise OSError(errno.EBADF, "file opened read-only")
        size = self._pos if size is None else size
        if self.error is None:
            try:
                os.ftruncate(self._fd, size)
            except OSError as exc:
                self.error = exc
        return size

    def flush(self) -> None:  # noqa: D102
        return None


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
        self.guard = GuardedFile(fd)
        try:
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
        """Flush HDF5's buffers to the file; raise the OSError of a failed write."""
        self.file.flush()
        self.check()

    def reserve(self, nbytes: int) -> None:
        """Allocate ``nbytes`` more on disk, so that a full disk fails here, before HDF5 writes.

        Raises
        ------
        OSError
            ENOSPC, EFBIG, ... (a file system that cannot preallocate is not an error).
        """
        try:  # from the end of what HDF5 wrote: an earlier reservation's unused tail counts
            os.posix_fallocate(self.fd, self.guard.high_water, max(int(nbytes), 1))
        except OSError as exc:
            if exc.errno in (errno.EOPNOTSUPP, errno.ENOSYS, errno.EINVAL):
                return
            raise

    def sync(self) -> None:
        """Flush, then force the file's content to disk (fsync)."""
        self.flush()
        os.fsync(self.fd)

    def close(self) -> OSError | None:
        """Close the file and its descriptor; never raises.

        Returns
        -------
        OSError or None
            The first write that failed (then everything after it was dropped).
        """
        if self.fd >= 0:
            with contextlib.suppress(Exception):
                self.file.close()
            with contextlib.suppress(Exception):
                self.guard.close()
            with contextlib.suppress(OSError):
                os.close(self.fd)
            self.fd = -1
        return self.guard.error
