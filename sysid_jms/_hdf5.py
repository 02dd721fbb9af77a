"""The one way sysid_jms opens an HDF5 input (archive, MAT v7.3 recording, FRF file) to read it.

:func:`open_hdf5`:

- opens the path with :func:`~sysid_jms._files.open_regular` (without blocking,
  refusing a FIFO, a device, a folder, or a symlink to one, before a byte is
  read) and hands HDF5 that open file object, so what was checked is what is
  read;
- opens it read-only without the HDF5 file lock (``locking=False``), so an
  archive that a sweep is writing can be read;
- walks every link of the file once (:func:`check_contained`) and refuses a
  soft link, an external link, a user-defined link, a dataset with external
  storage, a virtual dataset, or a filter that HDF5 would have to load from a
  plugin. Hard-link loops are visited once (HDF5 tracks the objects it has
  seen). After that, nothing outside the file can be read through it.

Every refusal is one line, of the caller's error class.

Writing: :class:`HDF5Writer` writes through a :class:`GuardedFile`, which
keeps the first failed write (a full or read-only disk) from HDF5, whose
state would not survive it, so that the error is reported once and closing
the file cannot crash the process.
"""

from __future__ import annotations

import builtins
import contextlib
import errno
import io
import json as _json
import math
import os
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import h5py
import numpy as np

from ._files import describe_os_error, open_regular
from .exceptions import InputFileError, SysidError

__all__ = [
    "HDF5_SIGNATURE",
    "GuardedFile",
    "HDF5Writer",
    "MAX_ATTR_BYTES",
    "MAX_LINKS",
    "Typed",
    "check_contained",
    "open_hdf5_fd",
    "plausible_size",
    "describe",
    "describe_node",
    "looks_like_hdf5",
    "open_hdf5",
]

HDF5_SIGNATURE = b"\x89HDF\r\n\x1a\n"
#: More links than this in one file is refused (a forged file could hold millions).
MAX_LINKS = 200_000
#: Filters built into HDF5 or h5py: deflate, shuffle, fletcher32, szip, nbit,
#: scaleoffset, lzf. Any other would be loaded from a plugin folder.
_BUILTIN_FILTERS = frozenset({1, 2, 3, 4, 5, 6, 32000})
_LINK_KINDS = {h5py.h5l.TYPE_SOFT: "a soft link", h5py.h5l.TYPE_EXTERNAL: "an external link"}


def looks_like_hdf5(fd: int) -> bool:
    """Return whether an open file holds the HDF5 signature where HDF5 looks for it.

    HDF5 looks at offset 0, then 512, 1024, 2048, ... (after a user block,
    as in MAT v7.3 files). Reads with ``pread``: the file position is kept.
    """
    size = os.fstat(fd).st_size
    offset = 0
    while offset + len(HDF5_SIGNATURE) <= size:
        if os.pread(fd, len(HDF5_SIGNATURE), offset) == HDF5_SIGNATURE:
            return True
        offset = 512 if offset == 0 else 2 * offset
    return False


def check_contained(f: h5py.File, label: str, *, error: type[SysidError] = InputFileError) -> None:
    """Refuse a file that could make HDF5 read anything outside it.

    Parameters
    ----------
    f : h5py.File
        The open file.
    label : str
        How to name the file in a message, e.g. ``"archive 'run.h5'"``.
    error : type
        The error class to raise.

    Raises
    ------
    SysidError
        Of class ``error``, one line naming the object: a soft, external or
        user-defined link, a dataset with external storage, a virtual
        dataset, a dataset with a filter HDF5 would load from a plugin, or
        more than :data:`MAX_LINKS` links.
    """
    problems: list[str] = []
    hard: dict[int, bytes] = {}  # object address -> one name (hard-link loops are seen once)
    count = 0

    def visit(name: bytes, info: h5py.h5l.LinkInfo) -> int | None:
        nonlocal count
        count += 1
        if info.type != h5py.h5l.TYPE_HARD:
            kind = _LINK_KINDS.get(info.type, "a user-defined link")
            problems.append(f"/{name.decode(errors='replace')} is {kind}")
            return 1
        if count > MAX_LINKS:
            problems.append(f"it holds more than {MAX_LINKS} links")
            return 1
        hard.setdefault(info.u, name)
        return None

    try:
        f.id.links.visit(visit, info=True)
        for name in hard.values():
            if problems:
                break
            _check_object(f, name, problems)
    except (OSError, KeyError, RuntimeError, ValueError) as exc:
        raise error(f"{label} is damaged: {_short(exc)}") from None
    if problems:
        raise error(f"{label} reaches outside itself: {problems[0]}; refusing to read it")


def _check_object(f: h5py.File, name: bytes, problems: list[str]) -> None:
    """Check one hard-linked object: a dataset's storage, layout and filters."""
    obj = h5py.h5o.open(f.id, name)
    try:
        if not isinstance(obj, h5py.h5d.DatasetID):
            return
        plist = obj.get_create_plist()
        where = f"/{name.decode(errors='replace')}"
        if plist.get_layout() == h5py.h5d.VIRTUAL:
            problems.append(f"{where} is a virtual dataset")
        elif plist.get_external_count() > 0:
            problems.append(f"{where} has its data in an external file")
        else:
            for i in range(plist.get_nfilters()):
                code = plist.get_filter(i)[0]
                if code not in _BUILTIN_FILTERS:
                    problems.append(f"{where} needs filter {code}, which is not built in")
                    break
    finally:
        obj.close()


def _short(exc: BaseException) -> str:
    """Return the first line of an exception's text, without HDF5's long tail."""
    text = describe_os_error(exc) if isinstance(exc, OSError) else str(exc)
    return (text.strip().splitlines() or [type(exc).__name__])[0].rstrip(" (")


@contextlib.contextmanager
def open_hdf5(
    path: str | Path, *, error: type[SysidError] = InputFileError, what: str = "HDF5 file"
) -> Iterator[h5py.File]:
    """Open an HDF5 input read-only, unlocked, after checking it reaches nothing outside itself.

    Parameters
    ----------
    path : path
        The file.
    error : type
        The error class of every refusal (e.g. ArchiveError).
    what : str
        What the file is, for messages (``"archive"``, ``"recording"``).

    Yields
    ------
    h5py.File
        The open file; it is closed when the block ends.

    Raises
    ------
    SysidError
        Of class ``error``, one line: missing, not a regular file, not HDF5,
        or reaching outside itself (see :func:`check_contained`).
    """
    path = Path(path)
    with (
        open_regular(path, error=error, what=what) as fh,
        open_hdf5_fd(fh.fileno(), f"{what} {str(path)!r}", error=error) as f,
    ):
        yield f


@contextlib.contextmanager
def open_hdf5_fd(
    fd: int, label: str, *, error: type[SysidError] = InputFileError
) -> Iterator[h5py.File]:
    """Open, read-only and with the checks of :func:`open_hdf5`, a file the caller holds open.

    The descriptor (a regular file) is read with ``pread`` and is not closed here.

    Parameters
    ----------
    fd : int
        An open descriptor of a regular file.
    label : str
        How to name the file in messages, e.g. ``"archive 'run.h5'"``.
    error : type
        The error class of every refusal.
    """
    if not looks_like_hdf5(fd):
        raise error(f"{label} is not a readable HDF5 file")
    reader = GuardedFile(fd, read_only=True)
    try:
        f = h5py.File(reader, "r", locking=False)
    except (OSError, RuntimeError, ValueError) as exc:
        raise error(f"{label} is not a readable HDF5 file ({_short(exc)})") from None
    try:
        check_contained(f, label, error=error)
        yield f
    finally:
        with contextlib.suppress(Exception):
            f.close()


#: Largest attribute read (bytes); a forged file could hold a huge one.
MAX_ATTR_BYTES = 1 << 20
#: Deflate expands at most about 1032:1; a dataset claiming more than this many
#: bytes per stored byte (plus a small allowance) cannot be what it says.
_MAX_EXPANSION = 1100
_REQUIRED = object()


class _Default:
    """An absent attribute's default (so that any default value, None included, passes through)."""

    __slots__ = ("value",)

    def __init__(self, value: Any) -> None:
        self.value = value


class Typed:
    """Typed reads of one HDF5 object's attributes and datasets, each refusal one line.

    Parameters
    ----------
    obj : h5py.Group or h5py.Dataset
        The object.
    where : str
        How to name it in messages, e.g. ``"archive 'run.h5': /steps/0003"``.
    error : type
        The error class to raise.
    """

    def __init__(self, obj: h5py.HLObject, where: str, error: type[SysidError]) -> None:
        self.obj = obj
        self.where = where
        self.error = error

    def fail(self, message: str) -> SysidError:
        """Return the error ``<where>: <message>``."""
        return self.error(f"{self.where}: {message}")

    def _raw(self, name: str, default: Any = _REQUIRED) -> Any:
        """Read one attribute as stored, after checking its size; ``default`` if absent."""
        try:
            if name not in self.obj.attrs:
                if default is _REQUIRED:
                    raise self.fail(f"attribute {name!r} is missing")
                return _Default(default)
            aid = h5py.h5a.open(self.obj.id, name.encode())
            if aid.get_storage_size() > MAX_ATTR_BYTES:
                raise self.fail(f"attribute {name!r} is too large ({aid.get_storage_size()} bytes)")
            return self.obj.attrs[name]
        except SysidError:
            raise
        except (OSError, KeyError, RuntimeError, ValueError, TypeError) as exc:
            raise self.fail(f"attribute {name!r} cannot be read ({_short(exc)})") from None

    def _scalar(self, name: str, value: Any, kinds: str, expected: str) -> Any:
        if isinstance(value, np.ndarray) and value.shape == ():
            value = value[()]
        ok = (
            not isinstance(value, np.ndarray)
            and not isinstance(value, (bool, np.bool_))
            and np.asarray(value).dtype.kind in kinds
        )
        if not ok:
            raise self.fail(f"attribute {name!r} must be {expected}, got {describe(value)}")
        return value

    def int(
        self,
        name: str,
        default: Any = _REQUIRED,
        *,
        minimum: int | None = None,
        maximum: int | None = None,
    ) -> int:
        """Read an integer attribute within [minimum, maximum]."""
        value = self._raw(name, default)
        if isinstance(value, _Default):
            return value.value
        value = int(self._scalar(name, value, "iu", "an integer"))
        if (minimum is not None and value < minimum) or (maximum is not None and value > maximum):
            raise self.fail(f"attribute {name!r} must be {_range(minimum, maximum)}, got {value}")
        return value

    def float(
        self,
        name: str,
        default: Any = _REQUIRED,
        *,
        above: float | None = None,
        minimum: float | None = None,
        below: float | None = None,
        finite: bool = True,
    ) -> float:
        """Read a number (an integer or a float) attribute; finite unless ``finite=False``."""
        value = self._raw(name, default)
        if isinstance(value, _Default):
            return value.value
        value = builtins.float(self._scalar(name, value, "iuf", "a number"))
        bad = (finite and not math.isfinite(value)) or (
            (above is not None and not value > above)
            or (minimum is not None and not value >= minimum)
            or (below is not None and not value < below)
        )
        if bad:
            rule = "a finite number" if finite else "a number"
            bounds = [
                f"> {above:g}" if above is not None else "",
                f">= {minimum:g}" if minimum is not None else "",
                f"< {below:g}" if below is not None else "",
            ]
            rule += "".join(f" {b}" for b in bounds if b)
            raise self.fail(f"attribute {name!r} must be {rule}, got {value!r}")
        return value

    def bool(self, name: str, default: Any = _REQUIRED) -> bool:
        """Read a flag attribute (a boolean, or the integer 0 or 1)."""
        value = self._raw(name, default)
        if isinstance(value, _Default):
            return value.value
        if isinstance(value, np.ndarray) and value.shape == ():
            value = value[()]
        if isinstance(value, (bool, np.bool_)):
            return builtins.bool(value)
        if isinstance(value, (int, np.integer)) and value in (0, 1):
            return builtins.bool(value)
        raise self.fail(f"attribute {name!r} must be true or false, got {describe(value)}")

    def str(self, name: str, default: Any = _REQUIRED) -> str:
        """Read a text attribute (a string, or UTF-8 bytes)."""
        value = self._raw(name, default)
        if isinstance(value, _Default):
            return value.value
        if isinstance(value, np.ndarray) and value.shape == ():
            value = value[()]
        if isinstance(value, bytes):
            try:
                return value.decode("utf-8")
            except UnicodeDecodeError:
                raise self.fail(f"attribute {name!r} is not UTF-8 text") from None
        if isinstance(value, str):
            return builtins.str(value)
        raise self.fail(f"attribute {name!r} must be text, got {describe(value)}")

    def json(self, name: str, default: Any = _REQUIRED) -> Any:
        """Read a text attribute holding JSON; return the decoded value."""
        value = self._raw(name, default)
        if isinstance(value, _Default):
            return value.value
        text = self.str(name)
        try:
            return _json.loads(text)
        except (ValueError, RecursionError):
            raise self.fail(f"attribute {name!r} is not valid JSON") from None

    def member(self, name: str, kind: type, expected: str) -> Any:
        """Return the member ``name`` (a hard-linked Group or Dataset), checking its kind."""
        try:
            if name not in self.obj:
                raise self.fail(f"{expected} {name!r} is missing")
            node = self.obj[name]
        except SysidError:
            raise
        except (OSError, KeyError, RuntimeError, ValueError) as exc:
            raise self.fail(f"{name!r} cannot be opened ({_short(exc)})") from None
        if not isinstance(node, kind):
            raise self.fail(f"{name!r} must be {expected}, got {describe_node(node)}")
        return node

    def vector(self, name: str, length: int, *, kinds: str = "f") -> h5py.Dataset:
        """Return the 1-D numeric dataset ``name`` of ``length`` values, checked before reading.

        ``kinds`` are the numpy dtype kinds accepted (``"f"`` float, ``"iu"``
        integers). A dataset that claims far more values than its stored bytes
        could hold (a forged, unallocated one) is refused.
        """
        ds = self.member(name, h5py.Dataset, "a dataset")
        expected = f"a 1-D {'float' if kinds == 'f' else 'numeric'} dataset of {length} values"
        dtype = ds.dtype
        if dtype.kind not in kinds or dtype.fields is not None or ds.shape != (length,):
            got = f"shape {ds.shape}, dtype {dtype}" if dtype.fields is None else "compound dtype"
            raise self.fail(f"{name!r} must be {expected}, got {got}")
        if not plausible_size(ds):
            raise self.fail(f"{name!r} claims {length} values but stores too few bytes for them")
        return ds

    def read(self, name: str, length: int, *, kinds: str = "f") -> np.ndarray:
        """Read a checked 1-D dataset (see :meth:`vector`) as float64."""
        ds = self.vector(name, length, kinds=kinds)
        try:
            return np.asarray(ds[()], dtype=np.float64)
        except (OSError, RuntimeError, ValueError) as exc:
            raise self.fail(f"{name!r} is damaged ({_short(exc)})") from None

    def text(self, name: str, *, max_bytes: int = 16 << 20) -> str:
        """Read a scalar string dataset (such as a protocol's text)."""
        ds = self.member(name, h5py.Dataset, "a dataset")
        if ds.shape != () or h5py.check_string_dtype(ds.dtype) is None:
            raise self.fail(f"{name!r} must be a text dataset, got {describe_node(ds)}")
        try:
            value = ds[()]
        except (OSError, RuntimeError, ValueError) as exc:
            raise self.fail(f"{name!r} is damaged ({_short(exc)})") from None
        if isinstance(value, bytes):
            if len(value) > max_bytes:
                raise self.fail(f"{name!r} is too large ({len(value)} bytes)")
            try:
                return value.decode("utf-8")
            except UnicodeDecodeError:
                raise self.fail(f"{name!r} is not UTF-8 text") from None
        return builtins.str(value)


def plausible_size(ds: h5py.Dataset) -> bool:
    """Return whether a dataset stores enough bytes for the values it claims.

    A forged dataset can claim a huge shape and store nothing (HDF5 then
    reads its fill value): reading it would allocate the whole shape. Deflate
    expands at most about 1032:1, so a real dataset stores at least its size
    over that (a small allowance covers tiny datasets).
    """
    try:
        stored = ds.id.get_storage_size()
    except (OSError, RuntimeError, ValueError):
        return False
    return ds.size * ds.dtype.itemsize <= stored * _MAX_EXPANSION + (1 << 16)


def describe(value: Any) -> str:
    """Describe a value read from a file briefly, for a message (its type, and short values)."""
    if isinstance(value, np.ndarray):
        return f"an array of shape {value.shape}"
    if isinstance(value, (bytes, str)):
        text = value if isinstance(value, str) else value.decode("utf-8", "replace")
        return repr(text if len(text) <= 40 else text[:37] + "...")
    if isinstance(value, (bool, np.bool_)):
        return f"the flag {builtins.bool(value)}"
    if isinstance(value, (int, float, np.integer, np.floating)):
        return repr(value.item() if hasattr(value, "item") else value)
    return type(value).__name__


def describe_node(node: Any) -> str:
    """Describe an HDF5 object briefly: a group, or a dataset's shape and dtype."""
    if isinstance(node, h5py.Group):
        return "a group"
    if isinstance(node, h5py.Dataset):
        kind = "compound" if node.dtype.fields is not None else builtins.str(node.dtype)
        return f"a dataset of shape {node.shape}, dtype {kind}"
    return type(node).__name__


def _range(minimum: int | None, maximum: int | None) -> str:
    if minimum is not None and maximum is not None:
        return f"an integer from {minimum} to {maximum}"
    if minimum is not None:
        return f"an integer >= {minimum}"
    return f"an integer <= {maximum}"


class GuardedFile(io.RawIOBase):
    """A file object through which h5py writes, that never lets HDF5 see a failed write.

    HDF5 does not survive a failed write: the dataset or file close that
    follows can crash the process (a full disk ended sweeps with a
    segmentation fault). Here the first failed write (ENOSPC, EFBIG, EROFS,
    EIO) is kept in :attr:`error`, and it and every later write and truncate
    are dropped while reported as done, so HDF5's state stays consistent and
    closing is safe; the file keeps what was written before the failure. The
    caller checks :attr:`error` after each HDF5 call (see :class:`HDF5Writer`).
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
    owns it from then on and closes it in :meth:`close`. h5py's own file
    lock is not used (the caller's ``flock`` on the descriptor is the lock).

    Parameters
    ----------
    fd : int
        Open for reading and writing.
    create : bool
        Create a new file (the descriptor's file is empty) or open an existing one.
    """

    def __init__(self, fd: int, *, create: bool) -> None:
        self.fd = fd
        self.guard = GuardedFile(fd)
        try:
            self.file = h5py.File(self.guard, "w" if create else "r+", locking=False)
        except BaseException:
            os.close(fd)
            raise
        self.check()

    @property
    def broken(self) -> bool:
        """Whether a write has failed (every later write is dropped)."""
        return self.guard.error is not None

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
