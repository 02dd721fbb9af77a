"""Stubs: what a sweep killed before its first step leaves, which a new sweep may replace.

A stub holds no completed step and no record of a stop: an empty file, a file
HDF5 created and never flushed (what a kill within the first milliseconds
left, before archives were created in a private folder), or an archive that
is neither complete nor stopped and holds no completed step. A file another
process is writing, a symlink, anything but a regular file, and any other
file are never stubs.

Replacing one is atomic: :func:`set_aside_stub` moves it into a fresh private
folder beside it and checks it again there (it may have changed in between);
the caller publishes the new archive without overwriting anything, then
deletes the folder, or returns the stub with :func:`put_back` if the new
archive could not be made.
"""

from __future__ import annotations

import os
import shutil
import stat
import struct
import tempfile
from pathlib import Path

import h5py

from .._files import describe_os_error, open_regular, publish
from .._hdf5 import HDF5_SIGNATURE
from .._hdf5_write import GuardedFile
from ..exceptions import ArchiveError
from .reader import _label, being_written, read_info

__all__ = ["exists_error", "put_back", "set_aside_stub", "stub_reason"]

#: A file HDF5 created and never flushed: a version 0 superblock whose
#: end-of-file address is still HDF5's first one.
_UNFLUSHED_EOF = 2048
_STUB_MAX_BYTES = 64 * 1024


def stub_reason(path: Path) -> str | None:
    """Say why the file at ``path`` is a stub that a new sweep may replace, or None."""
    try:
        st = os.lstat(path)
    except OSError:
        return None
    if not stat.S_ISREG(st.st_mode) or being_written(path):
        return None
    if st.st_size == 0:
        return "an empty file"
    try:
        with open_regular(path, error=ArchiveError) as fh:
            head = fh.read(48)
    except ArchiveError:
        return None
    if not head.startswith(HDF5_SIGNATURE):
        return None
    if not _opens_as_hdf5(path):
        unflushed = (
            len(head) == 48
            and head[8] == 0  # superblock version 0
            and head[13] == 8  # 8-byte addresses
            and struct.unpack_from("<Q", head, 40)[0] == _UNFLUSHED_EOF
        )
        return "an archive never flushed" if unflushed and st.st_size <= _STUB_MAX_BYTES else None
    try:
        info = read_info(path)
    except ArchiveError:
        return None
    if info.complete or info.abort_kind is not None or info.steps or info.being_written:
        return None
    return "an archive without a completed step"


def _opens_as_hdf5(path: Path) -> bool:
    """Return whether HDF5 can open the file at all (its superblock and root group)."""
    try:
        with (
            open_regular(path, error=ArchiveError) as fh,
            h5py.File(GuardedFile(fh.fileno(), read_only=True), "r", locking=False),
        ):
            return True
    except (OSError, RuntimeError, ValueError):  # ArchiveError is an OSError
        return False


def exists_error(path: Path) -> ArchiveError:
    """Return the error of a path that holds something a new archive must not replace."""
    return ArchiveError(f"{_label(path)} already exists; refusing to overwrite it")


def set_aside_stub(path: Path) -> Path | None:
    """Move a stub at ``path`` into a private folder beside it, checked again there.

    Returns the moved file (None if nothing is at ``path`` any more).

    Raises
    ------
    ArchiveError
        If what is at ``path`` is not a stub ("already exists; refusing to overwrite it").
    """
    if stub_reason(path) is None:
        raise exists_error(path)
    try:
        folder = Path(tempfile.mkdtemp(prefix=f".{path.name}.", suffix=".stub", dir=path.parent))
    except OSError as exc:
        raise ArchiveError(f"cannot write {_label(path)}: {describe_os_error(exc)}") from None
    moved = folder / path.name
    try:
        os.rename(path, moved)  # into a fresh private folder: nothing there to replace
    except FileNotFoundError:
        shutil.rmtree(folder, ignore_errors=True)
        return None
    except OSError as exc:
        shutil.rmtree(folder, ignore_errors=True)
        raise ArchiveError(f"cannot replace {_label(path)}: {describe_os_error(exc)}") from None
    if stub_reason(moved) is None:  # it changed in between: put it back
        put_back(moved, path, keep=True)
        raise exists_error(path)
    return moved


def put_back(moved: Path, path: Path, *, keep: bool) -> None:
    """Return a set-aside file to ``path`` (never replacing); else drop it, or keep it if asked.

    Raises
    ------
    ArchiveError
        With ``keep``, if it cannot go back (it is kept where it was moved, and
        the message says where).
    """
    try:
        publish(moved, path)
    except OSError:
        if keep:
            raise ArchiveError(
                f"{_label(path)} changed while it was being replaced; what was there is "
                f"kept at {str(moved)!r}"
            ) from None
    shutil.rmtree(moved.parent, ignore_errors=True)
