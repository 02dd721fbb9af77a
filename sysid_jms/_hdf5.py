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

Every refusal is one line, of the caller's error class. Typed reads of what
the file holds are in :mod:`sysid_jms._hdf5_typed`; writing is in
:mod:`sysid_jms._hdf5_write`.
"""

from __future__ import annotations

import contextlib
import os
from collections.abc import Iterator
from pathlib import Path

import h5py

from ._files import describe_os_error, open_regular
from ._hdf5_write import GuardedFile
from .exceptions import InputFileError, SysidError

__all__ = [
    "HDF5_SIGNATURE",
    "MAX_LINKS",
    "check_contained",
    "looks_like_hdf5",
    "open_hdf5",
    "open_hdf5_fd",
    "short_reason",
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
        raise error(f"{label} is damaged: {short_reason(exc)}") from None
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


def short_reason(exc: BaseException) -> str:
    """Return the first line of an exception's text, without HDF5's long tail (for a message)."""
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
    try:
        f = h5py.File(GuardedFile(fd, read_only=True), "r", locking=False)
    except (OSError, RuntimeError, ValueError) as exc:
        raise error(f"{label} is not a readable HDF5 file ({short_reason(exc)})") from None
    try:
        check_contained(f, label, error=error)
        yield f
    finally:
        with contextlib.suppress(Exception):
            f.close()
