"""Every file sysid_jms writes, and every input file it hashes, goes through here.

Writing (one mechanism for all sites: archives, FRF files, FIT.json, reports,
command CSVs, refit results and summaries):

- the content is written under a unique temporary name, created exclusively
  (``O_CREAT | O_EXCL``, so never through a planted symlink) inside a private
  folder (mode 0700) beside the target, on the same file system;
- it is then published with a no-overwrite primitive: ``link(2)`` (which fails
  when anything, a symlink included, exists at the target), or
  ``renameat2(RENAME_NOREPLACE)`` where hard links are not supported and for
  folders (where that is missing too, a folder's plain rename, which cannot
  replace a file or a non-empty folder). A file that appeared at the target in
  between is never replaced;
- on any error the temporary folder is removed (quietly: on a read-only or full
  disk the clean-up may fail too) and the caller gets one line naming the file
  and the cause. A kill -9 in the middle leaves only that hidden folder
  (``.NAME.*.partial``), never a partial file at the target.

``replace=True`` is only for files a command owns and rewrites by design (a
batch's ``summary.csv``): the publication is then an atomic ``rename(2)``,
which replaces a symlink at the target rather than following it.

Reading: :func:`open_regular` opens an input without blocking and refuses
anything that is not a regular file (a FIFO, a device such as ``/dev/zero``)
before a byte is read; :func:`sha256_file` hashes through it.
"""

from __future__ import annotations

import contextlib
import ctypes
import errno
import hashlib
import os
import shutil
import stat
import tempfile
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import IO, Any

from .exceptions import InputFileError, SysidError

__all__ = [
    "describe_os_error",
    "open_regular",
    "publish",
    "sha256_file",
    "staged_path",
    "write_bytes",
    "write_text",
    "write_with",
]

_RENAME_NOREPLACE = 1
_AT_FDCWD = -100
#: errnos of a file system that cannot make hard links (FAT, some FUSE or network mounts).
_NO_LINKS = {errno.EPERM, errno.EOPNOTSUPP, errno.ENOTSUP, errno.EMLINK, errno.ENOSYS}


def describe_os_error(exc: OSError) -> str:
    """Return an OSError as a short phrase: its strerror, or its text."""
    return exc.strerror or str(exc) or type(exc).__name__


def _renameat2_noreplace(src: Path, dst: Path) -> None:
    """Rename without replacing, via glibc's renameat2; raises OSError (ENOSYS if unavailable)."""
    try:
        fn = ctypes.CDLL(None, use_errno=True).renameat2
    except (AttributeError, OSError):
        raise OSError(errno.ENOSYS, "renameat2 is not available") from None
    fn.argtypes = [ctypes.c_int, ctypes.c_char_p, ctypes.c_int, ctypes.c_char_p, ctypes.c_uint]
    if fn(_AT_FDCWD, os.fsencode(src), _AT_FDCWD, os.fsencode(dst), _RENAME_NOREPLACE) != 0:
        code = ctypes.get_errno()
        raise OSError(code, os.strerror(code), str(dst))


def publish(tmp: str | Path, target: str | Path, *, replace: bool = False) -> None:
    """Move a finished temporary file or folder to ``target`` atomically.

    Parameters
    ----------
    tmp : path
        The finished file (or folder), on the same file system as ``target``.
    target : path
        Where it goes.
    replace : bool, optional
        Replace whatever is at ``target`` (an atomic rename). By default
        nothing at ``target`` is ever replaced.

    Raises
    ------
    FileExistsError
        If something exists at ``target`` (and not ``replace``).
    OSError
        If the move fails otherwise.
    """
    tmp, target = Path(tmp), Path(target)
    if replace:
        os.replace(tmp, target)
        return
    if not tmp.is_dir():
        try:
            os.link(tmp, target, follow_symlinks=False)
        except FileExistsError:
            raise
        except OSError as exc:
            if exc.errno not in _NO_LINKS:
                raise
        else:
            with contextlib.suppress(OSError):
                os.unlink(tmp)
            return
    try:
        _renameat2_noreplace(tmp, target)
    except OSError as exc:
        if exc.errno not in (errno.ENOSYS, errno.EINVAL) or not tmp.is_dir():
            raise
        # no renameat2 (not glibc, or a file system that refuses the flag): a folder's plain
        # rename fails onto a file or a non-empty folder, so at worst an empty folder that
        # appeared in between is replaced, and nothing in it is lost
        if os.path.lexists(target):
            raise FileExistsError(errno.EEXIST, os.strerror(errno.EEXIST), str(target)) from None
        os.rename(tmp, target)


@contextlib.contextmanager
def staged_path(
    target: str | Path,
    *,
    replace: bool = False,
    error: type[SysidError] = InputFileError,
    what: str = "",
) -> Iterator[Path]:
    """Give a temporary path to write ``target`` through; publish it when the block ends.

    For writers that need a file name (h5py, matplotlib, WeasyPrint). The path
    lies in a fresh private folder beside ``target``; nothing exists at it yet.
    On success it is published with :func:`publish`; on any exception the
    folder is removed and nothing appears at ``target``.

    Raises
    ------
    SysidError
        Of class ``error``, one line, if ``target`` exists (and not
        ``replace``) or cannot be written.
    """
    target = Path(target)
    label = f"{what} {str(target)!r}".strip()
    if not replace and os.path.lexists(target):
        raise error(f"{label} already exists; refusing to overwrite it")
    try:
        folder = Path(
            tempfile.mkdtemp(prefix=f".{target.name}.", suffix=".partial", dir=target.parent)
        )
    except OSError as exc:
        raise error(f"cannot write {label}: {describe_os_error(exc)}") from None
    try:
        tmp = folder / target.name
        try:
            yield tmp
        except SysidError:
            raise  # already one line (the project's errors are OSErrors too: not re-worded)
        except OSError as exc:
            raise error(f"cannot write {label}: {describe_os_error(exc)}") from None
        try:
            publish(tmp, target, replace=replace)
        except FileExistsError:
            raise error(f"{label} already exists; refusing to overwrite it") from None
        except OSError as exc:
            raise error(f"cannot write {label}: {describe_os_error(exc)}") from None
    finally:
        shutil.rmtree(folder, ignore_errors=True)


def write_with(
    target: str | Path,
    write: Callable[[IO[Any]], None],
    *,
    text: bool = False,
    replace: bool = False,
    error: type[SysidError] = InputFileError,
    what: str = "",
) -> Path:
    """Write ``target`` atomically through a file object that ``write`` fills.

    The temporary file is created exclusively, written, flushed to disk
    (fsync) and published. See :func:`staged_path` for the guarantees.

    Returns
    -------
    Path
        ``target``.
    """
    target = Path(target)
    with staged_path(target, replace=replace, error=error, what=what) as tmp:
        fd = os.open(tmp, os.O_WRONLY | os.O_CREAT | os.O_EXCL | os.O_NOFOLLOW, 0o644)
        mode = "w" if text else "wb"
        kwargs = {"encoding": "utf-8", "newline": ""} if text else {}
        with os.fdopen(fd, mode, **kwargs) as fh:
            write(fh)
            fh.flush()
            os.fsync(fh.fileno())
    return target


def write_text(target: str | Path, content: str, **options: Any) -> Path:
    """Write text (UTF-8) to a new file atomically; options as for :func:`write_with`."""
    return write_with(target, lambda fh: fh.write(content), text=True, **options)


def write_bytes(target: str | Path, content: bytes, **options: Any) -> Path:
    """Write bytes to a new file atomically; options as for :func:`write_with`."""
    return write_with(target, lambda fh: fh.write(content), **options)


def open_regular(
    path: str | Path, *, error: type[SysidError] = InputFileError, what: str = "file"
) -> IO[bytes]:
    """Open an input file for reading, refusing anything but a regular file.

    The file is opened without blocking (a FIFO with no writer would hang a
    plain open), then checked with ``fstat`` on the open descriptor, so what
    is checked is what is read.

    Raises
    ------
    SysidError
        Of class ``error``, one line: missing, unreadable, or not a regular
        file (a folder, FIFO, socket or device).
    """
    path = Path(path)
    try:
        fd = os.open(path, os.O_RDONLY | os.O_NONBLOCK)
    except FileNotFoundError:
        raise error(f"no {what} at {str(path)!r}") from None
    except OSError as exc:
        raise error(f"cannot read {what} {str(path)!r}: {describe_os_error(exc)}") from None
    try:
        mode = os.fstat(fd).st_mode
        if not stat.S_ISREG(mode):
            kind = (
                "a folder"
                if stat.S_ISDIR(mode)
                else "not a regular file (a device, FIFO or socket)"
            )
            raise error(f"{what} {str(path)!r} is {kind}")
        os.set_blocking(fd, True)
        return os.fdopen(fd, "rb")
    except BaseException:
        os.close(fd)
        raise


def sha256_file(path: str | Path, *, error: type[SysidError] = InputFileError) -> str:
    """Return the SHA-256 (hex) of a regular file, read in blocks.

    Raises
    ------
    SysidError
        Of class ``error`` if the file is not a readable regular file.
    """
    digest = hashlib.sha256()
    with open_regular(path, error=error) as fh:
        try:
            for block in iter(lambda: fh.read(1 << 20), b""):
                digest.update(block)
        except OSError as exc:
            raise error(f"cannot read {str(path)!r}: {describe_os_error(exc)}") from None
    return digest.hexdigest()
