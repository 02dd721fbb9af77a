"""Typed reads of HDF5 attributes and datasets: every type, shape and size checked before reading.

:class:`Typed` wraps one group or dataset of a file opened with
:func:`sysid_jms._hdf5.open_hdf5`: an integer, number, flag, text or JSON
attribute within its range, a member of the expected kind, a 1-D numeric
dataset of the expected length that stores the bytes it claims
(:func:`plausible_size`), a text dataset, and a file's ``format`` and
``schema_version`` (:meth:`Typed.check_format`). Each refusal is one line of
the caller's error class, naming the object and what was expected there.
"""

from __future__ import annotations

import builtins
import json as _json
import math
from typing import Any

import h5py
import numpy as np

from ._hdf5 import short_reason
from ._json import describe
from .exceptions import SysidError

__all__ = ["MAX_ATTR_BYTES", "Typed", "describe_node", "plausible_size"]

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
            if aid.get_space().get_simple_extent_type() == h5py.h5s.NULL:  # h5py.Empty
                raise self.fail(f"attribute {name!r} holds no value (a null dataspace)")
            if aid.get_storage_size() > MAX_ATTR_BYTES:
                raise self.fail(f"attribute {name!r} is too large ({aid.get_storage_size()} bytes)")
            return self.obj.attrs[name]
        except SysidError:
            raise
        except (OSError, KeyError, RuntimeError, ValueError, TypeError) as exc:
            raise self.fail(f"attribute {name!r} cannot be read ({short_reason(exc)})") from None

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
            raise self.fail(f"{name!r} cannot be opened ({short_reason(exc)})") from None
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
            if ds.shape is None:
                got = "a null dataspace (no values)"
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
            raise self.fail(f"{name!r} is damaged ({short_reason(exc)})") from None

    def text(self, name: str, *, max_bytes: int = 16 << 20) -> str:
        """Read a scalar string dataset (such as a protocol's text)."""
        ds = self.member(name, h5py.Dataset, "a dataset")
        if ds.shape != () or h5py.check_string_dtype(ds.dtype) is None:
            raise self.fail(f"{name!r} must be a text dataset, got {describe_node(ds)}")
        try:
            value = ds[()]
        except (OSError, RuntimeError, ValueError) as exc:
            raise self.fail(f"{name!r} is damaged ({short_reason(exc)})") from None
        if isinstance(value, bytes):
            if len(value) > max_bytes:
                raise self.fail(f"{name!r} is too large ({len(value)} bytes)")
            try:
                return value.decode("utf-8")
            except UnicodeDecodeError:
                raise self.fail(f"{name!r} is not UTF-8 text") from None
        return builtins.str(value)

    def check_format(
        self, expected: str, newest: int, *, name: str, kind: str, version: str = "schema version"
    ) -> int:
        """Refuse a file that is not of format ``expected``, or of a schema newer than ``newest``.

        Parameters
        ----------
        expected : str
            The ``format`` attribute a file of this kind holds.
        newest : int
            The newest ``schema_version`` this sysid_jms reads.
        name : str
            The file's name, as messages give it.
        kind : str
            What the file would be, e.g. ``"archive"``, ``"FRF file"``.
        version : str
            What messages call the version, e.g. ``"FRF schema version"``.

        Returns
        -------
        int
            The file's schema version.
        """
        try:
            found = self.str("format", None)
        except SysidError:
            found = None
        if found != expected:
            raise self.error(f"{name!r} is HDF5 but not a sysid_jms {kind}")
        number = self.int("schema_version", minimum=1)
        if number > newest:
            raise self.error(
                f"{name!r} has {version} {number}; this sysid_jms reads up to {newest}: "
                "upgrade sysid_jms"
            )
        return number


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
    return (ds.size or 0) * ds.dtype.itemsize <= stored * _MAX_EXPANSION + (1 << 16)


def describe_node(node: Any) -> str:
    """Describe an HDF5 object briefly: a group, or a dataset's shape and dtype."""
    if isinstance(node, h5py.Group):
        return "a group"
    if isinstance(node, h5py.Dataset):
        if node.shape is None:
            return "a dataset of a null dataspace (no values)"
        kind = "compound" if node.dtype.fields is not None else builtins.str(node.dtype)
        return f"a dataset of shape {node.shape}, dtype {kind}"
    return type(node).__name__


def _range(minimum: int | None, maximum: int | None) -> str:
    if minimum is not None and maximum is not None:
        return f"an integer from {minimum} to {maximum}"
    if minimum is not None:
        return f"an integer >= {minimum}"
    return f"an integer <= {maximum}"
