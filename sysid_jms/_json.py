"""Reading JSON (and other small text) input files strictly, with one-line errors.

:func:`read_capped` reads through :func:`sysid_jms._files.open_regular`, so a
FIFO, a socket or a device such as ``/dev/zero`` is refused before a byte is
read, and refuses a file larger than a cap. :func:`loads_strict` parses strict
JSON: no ``NaN`` or ``Infinity`` literals, no number that overflows a float
(``1e999``), no integer of more than 400 digits, nesting at most
:data:`MAX_DEPTH` deep. :func:`describe` shows a value (parsed JSON, or one read
from an HDF5 file) in a message in a few dozen characters, whatever its size:
the one value formatter of the package's messages.
"""

from __future__ import annotations

import json
import math
import os
from pathlib import Path
from typing import Any

from ._files import describe_os_error, open_regular
from .exceptions import InputFileError, SysidError

__all__ = ["MAX_DEPTH", "MAX_JSON_BYTES", "describe", "loads_strict", "read_capped", "read_json"]

#: Largest JSON input read (FIT.json, JSON parameter files) [bytes].
MAX_JSON_BYTES = 64 * 2**20
#: Deepest nesting of arrays and objects accepted (a FIT.json needs 7).
MAX_DEPTH = 64
_MAX_INT_DIGITS = 400
_INFINITE = (math.inf, -math.inf)


class _Refused(ValueError):
    """A JSON value that parses but is not accepted (NaN, overflow, a huge integer)."""


def _constant(name: str) -> Any:
    raise _Refused(f"{name} is not a JSON number")


def _int(text: str) -> int:
    digits = len(text.lstrip("-"))
    if digits > _MAX_INT_DIGITS:
        raise _Refused(f"an integer of {digits} digits is beyond the range of a float")
    return int(text)


def describe(value: Any) -> str:
    """Return a short, one-line description of a value read from a file, for an error message.

    The one formatter of values in messages: JSON values (``null``, ``true``,
    ``the string '...'``, a number, ``an object with 2 key(s)``, ``a list of
    3 item(s)``) and what HDF5 attributes hold (numpy scalars as the number
    or flag they are, ``an array of shape (3,)``, bytes as the text they
    spell). Anything else is named by its type.
    """
    shape = getattr(value, "shape", None)  # numpy arrays and scalars (no numpy import here)
    if isinstance(shape, tuple) and callable(getattr(value, "item", None)):
        if shape != ():
            return f"an array of shape {shape}"
        value = value.item()
    if isinstance(value, bytes):
        value = value.decode("utf-8", "replace")
    if value is None:
        return "null"
    if isinstance(value, bool):
        return "true" if value else "false"
    if isinstance(value, str):
        text = repr(value)
        return f"the string {text if len(text) <= 40 else text[:36] + '...' + text[0]}"
    if isinstance(value, (int, float)):
        try:
            text = repr(value)
        except ValueError:  # an int too long to print
            return "a huge integer"
        return text if len(text) <= 40 else text[:37] + "..."
    if isinstance(value, dict):
        return f"an object with {len(value)} key(s)"
    if isinstance(value, (list, tuple)):
        return f"a list of {len(value)} item(s)"
    return type(value).__name__


def _problem(data: Any) -> str | None:
    """Say what is wrong in parsed JSON (nesting too deep, a float that overflowed), if anything.

    Floats are checked here rather than in a ``parse_float`` hook, which would
    cost a Python call for every number of a large file.
    """
    stack = [(data, 1)]
    while stack:
        node, depth = stack.pop()
        if depth > MAX_DEPTH:
            return f"arrays or objects nested more than {MAX_DEPTH} deep"
        for child in node.values() if isinstance(node, dict) else node:
            if type(child) is float:
                if child in _INFINITE:
                    return "a number beyond the range of a float (such as 1e999)"
            elif isinstance(child, (dict, list)):
                stack.append((child, depth + 1))
    return None


def loads_strict(text: str) -> Any:
    """Parse strict JSON.

    Raises
    ------
    ValueError
        One line: where the JSON is malformed, or which value is refused.
    """
    try:
        data = json.loads(text, parse_constant=_constant, parse_int=_int)
    except RecursionError:
        raise ValueError(f"arrays or objects nested more than {MAX_DEPTH} deep") from None
    except json.JSONDecodeError as exc:
        raise ValueError(f"invalid JSON: {exc}") from None
    if type(data) is float and data in _INFINITE:
        raise ValueError("a number beyond the range of a float (such as 1e999)")
    problem = _problem(data) if isinstance(data, (dict, list)) else None
    if problem:
        raise ValueError(problem)
    return data


def read_capped(
    path: str | Path,
    *,
    max_bytes: int = MAX_JSON_BYTES,
    error: type[SysidError] = InputFileError,
    what: str = "file",
) -> bytes:
    """Read a regular file whole, refusing one larger than ``max_bytes``.

    Raises
    ------
    SysidError
        Of class ``error``, one line: missing, unreadable, not a regular file,
        or too large.
    """
    label = f"{what} {str(path)!r}"
    too_large = f"{label} is larger than {max_bytes / 2**20:g} MiB; refusing to read it"
    with open_regular(path, error=error, what=what) as fh:
        try:
            if os.fstat(fh.fileno()).st_size > max_bytes:
                raise error(too_large)
            data = fh.read(max_bytes + 1)
        except OSError as exc:
            raise error(f"cannot read {label}: {describe_os_error(exc)}") from None
    if len(data) > max_bytes:
        raise error(too_large)
    return data


def read_json(
    path: str | Path,
    *,
    max_bytes: int = MAX_JSON_BYTES,
    error: type[SysidError] = InputFileError,
    what: str = "file",
) -> Any:
    """Read a JSON file with :func:`read_capped` (UTF-8) and :func:`loads_strict`.

    Raises
    ------
    SysidError
        Of class ``error``, one line naming the file and the problem.
    """
    raw = read_capped(path, max_bytes=max_bytes, error=error, what=what)
    try:
        return loads_strict(raw.decode("utf-8-sig"))
    except UnicodeDecodeError as exc:
        raise error(
            f"cannot parse {what} {str(path)!r}: not UTF-8 text (byte {exc.start})"
        ) from None
    except ValueError as exc:
        raise error(f"cannot parse {what} {str(path)!r}: {exc}") from None
