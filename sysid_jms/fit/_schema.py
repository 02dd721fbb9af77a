"""What a FIT.json must hold to be read back: types and structure, checked key by key.

:func:`check_fit_json` takes parsed JSON and returns a cleaned copy (numbers
where numbers belong, as floats or ints) of everything
:class:`~sysid_jms.fit.FitResult`, the report and the CLI use, or raises
:class:`InvalidFitJson` naming the key path (``parameters/k_ag/ci95/1``) and
what was expected there. Keys it does not know are left as they are; the
records (:mod:`.records`) ignore them. Schema version 2 is written (3 for a
fit at one angle of a sweep across angles: 2 plus ``operating_point``); version
1 still reads: its derived quantities are determined where their stderr is
finite (:func:`upgrade_v1`), and its verdict is rebuilt from the records,
saying no goodness-of-fit tests ran.
"""

from __future__ import annotations

import functools
import json
import math
import re
from collections.abc import Callable, Mapping
from typing import Any

from .._json import describe
from ..archive import MAX_STEPS
from ..exceptions import ParameterError
from ..frf import OUTPUT_UNITS
from ..model import PARAMETER_NAMES, PARAMETER_SPECS

__all__ = [
    "FORMAT",
    "INTERVAL_KINDS",
    "MAX_DATASETS",
    "MAX_POINTS",
    "MAX_PROTOCOL_TEXT",
    "MAX_TEXT",
    "OPERATING_POINT_VERSION",
    "READABLE_VERSIONS",
    "SCHEMA_VERSION",
    "VERDICT_STATUS",
    "InvalidFitJson",
    "check_fit_json",
    "check_version",
    "upgrade_v1",
]

FORMAT = "sysid_jms.fit"
#: The version :meth:`FitResult.to_dict` writes for a fit at one operating point.
SCHEMA_VERSION = 2
#: The version it writes for a fit at one angle of a sweep across angles: version 2 and an
#: ``operating_point`` (angle, moment-arm ratio, the data's physical gains).
OPERATING_POINT_VERSION = 3
#: The versions this sysid_jms reads.
READABLE_VERSIONS = (1, 2, 3)
#: Kinds of interval a parameter carries.
INTERVAL_KINDS = ("wald", "profile", "tolerance", "none")
VERDICT_STATUS = ("ok", "warnings", "undetermined")
_MAX_INT = 2**53  # counts and step indices: exact in a float, and in an int64
#: Longest text shown in a report (a name, a note, a path); a protocol's text may be longer.
MAX_TEXT = 4096
#: Longest protocol text kept in the provenance (as a protocol file, 1 MiB).
MAX_PROTOCOL_TEXT = 1 << 20
#: Most datasets in one fit, and most points in one dataset (an archive's most steps:
#: a fit of any archive that reads can be written, and read back).
MAX_DATASETS = 1000
MAX_POINTS = MAX_STEPS
_MAX_ITEMS = 1000  # any other list (names, advice, inputs)
_MAX_FLAGS = 16
_REQUIRED_PARAMETERS = ("k_ag", "k_ant", "k_lc", "k_theta", "m_el", "m_lc")  # no default
_MISSING = object()
_DECIMAL = re.compile(r"[0-9]+(\.[0-9]*)?([eE][-+]?[0-9]+)?")  # an alpha= key's gain


class InvalidFitJson(ValueError):
    """FIT.json content that is not what it must be; the message names the key path."""


def _seg(key: Any) -> str:
    text = str(key)
    if len(text) <= 40 and text.isprintable() and "/" not in text:
        return text
    return describe(text)


def _at(where: str, key: Any) -> str:
    return f"{where}/{_seg(key)}" if where else _seg(key)


def _bad(where: str, expected: str, got: Any) -> InvalidFitJson:
    return InvalidFitJson(f"{where or 'the top level'}: expected {expected}, got {describe(got)}")


def _obj(v: Any, where: str) -> dict[str, Any]:
    if not isinstance(v, Mapping):
        raise _bad(where, "an object", v)
    return dict(v)


def _get(d: dict[str, Any], key: str, where: str, *, required: bool = True) -> Any:
    if key in d:
        return d[key]
    if required:
        raise InvalidFitJson(f"{where or 'the top level'}: misses the key {key!r}")
    return _MISSING


def _is_number(v: Any) -> bool:
    if isinstance(v, bool) or not isinstance(v, (int, float)):
        return False
    try:
        return math.isfinite(float(v))
    except OverflowError:
        return False


def _num(
    v: Any, where: str, *, minimum: float | None = None, positive: bool = False, null: bool = False
) -> float | None:
    """Return a finite number as a float: optionally >= minimum or > 0, optionally null."""
    if v is None and null:
        return None
    expected = "a finite number"
    if positive:
        expected += " > 0"
    elif minimum is not None:
        expected += f" >= {minimum:g}"
    if null:
        expected += " or null"
    if not _is_number(v):
        raise _bad(where, expected, v)
    x = float(v)
    if (positive and not x > 0) or (minimum is not None and x < minimum):
        raise _bad(where, expected, v)
    return x


def _int(v: Any, where: str, *, minimum: int = 0) -> int:
    expected = f"an integer from {minimum} to 2**53"
    if isinstance(v, bool) or not isinstance(v, int) or not minimum <= v <= _MAX_INT:
        raise _bad(where, expected, v)
    return v


def _bool(v: Any, where: str, *, null: bool = False) -> bool | None:
    if v is None and null:
        return None
    if not isinstance(v, bool):
        raise _bad(where, "true or false" + (" or null" if null else ""), v)
    return v


def _str(v: Any, where: str, *, null: bool = False, max_length: int = MAX_TEXT) -> str | None:
    if v is None and null:
        return None
    if not isinstance(v, str) or len(v) > max_length:
        expected = f"a string of at most {max_length} characters" + (" or null" if null else "")
        raise _bad(where, expected, v)
    return v


def _list(
    v: Any,
    where: str,
    item: Callable[[Any, str], Any],
    *,
    n: int | None = None,
    max_items: int = _MAX_ITEMS,
) -> list:
    if n is not None:
        if not isinstance(v, list) or len(v) != n:
            raise _bad(where, f"a list of {n} item(s)", v)
    elif not isinstance(v, list) or len(v) > max_items:
        raise _bad(where, f"a list of at most {max_items} items", v)
    return [item(x, _at(where, i)) for i, x in enumerate(v)]


def _opt(d: dict[str, Any], key: str, where: str, check: Callable[[Any, str], Any]) -> None:
    """Check ``d[key]`` in place, if present."""
    if key in d:
        d[key] = check(d[key], _at(where, key))


def _req(d: dict[str, Any], key: str, where: str, check: Callable[[Any, str], Any]) -> None:
    """Check ``d[key]`` in place; it must be present."""
    d[key] = check(_get(d, key, where), _at(where, key))


def _choice(v: Any, w: str, allowed: tuple[str, ...], *, null: bool = False) -> str | None:
    if v is None and null:
        return None
    if v not in allowed or not isinstance(v, str):
        raise _bad(w, f"one of {', '.join(allowed)}", v)
    return v


def _number_or_null(v: Any, w: str) -> float | None:
    return _num(v, w, null=True)


def _stderr(v: Any, w: str) -> float | None:
    return _num(v, w, minimum=0.0, null=True)


def _pair(v: Any, w: str) -> list:
    return _list(v, w, _number_or_null, n=2)


def _parameter(name: str, v: Any, where: str) -> dict[str, Any]:
    spec = PARAMETER_SPECS[name]
    out = dict(_obj(v, where))

    def physical(x: Any, w: str) -> float:
        if not _is_number(x):
            raise _bad(w, f"a finite number in {spec.unit}", x)
        try:
            return spec.check(float(x))
        except ParameterError as exc:  # its range, e.g. "must be > 0 N/m, got -1.0"
            raise InvalidFitJson(f"{w}: {str(exc).partition(': ')[2]}") from None

    _req(out, "value", where, physical)
    _req(out, "nominal", where, physical)
    _req(out, "vary", where, _bool)
    _req(out, "stderr", where, _stderr)
    _req(out, "ci95", where, _pair)
    _req(out, "determined", where, lambda x, w: _bool(x, w, null=True))
    _opt(out, "ci95_profile", where, _pair)
    _opt(out, "at_bound", where, _bool)
    _opt(out, "pushed_below_bound_se", where, _number_or_null)
    _opt(out, "interval", where, lambda x, w: _choice(x, w, INTERVAL_KINDS, null=True))
    _opt(out, "tolerance_rel", where, lambda x, w: _num(x, w, minimum=0.0))
    _opt(out, "start", where, physical)
    _opt(out, "unit", where, lambda x, w: _unit(x, w, spec.unit))
    return out


def _unit(v: Any, where: str, unit: str) -> str:
    if v != unit:
        raise _bad(where, f"{unit!r} (SI)", v)
    return v


def _parameters(v: Any, where: str) -> dict[str, dict[str, Any]]:
    v = _obj(v, where)
    for name in v:
        if name not in PARAMETER_SPECS:
            raise InvalidFitJson(
                f"{_at(where, name)}: unknown parameter; known: {', '.join(PARAMETER_NAMES)}"
            )
    for name in _REQUIRED_PARAMETERS:
        _get(v, name, where)
    return {name: _parameter(name, entry, _at(where, name)) for name, entry in v.items()}


def _correlation(v: Any, where: str) -> dict[str, Any]:
    out = dict(_obj(v, where))
    _req(out, "names", where, lambda x, w: _list(x, w, _str))
    n = len(out["names"])
    _req(
        out,
        "matrix",
        where,
        lambda x, w: _list(x, w, lambda r, wr: _list(r, wr, _number_or_null, n=n), n=n),
    )
    return out


def _combination(v: Any, where: str) -> dict[str, Any]:
    out = dict(_obj(v, where))
    _req(out, "note", where, _str)
    _opt(
        out,
        "parameters",
        where,
        lambda x, w: {k: _num(y, _at(w, k)) for k, y in _obj(x, w).items()},
    )
    return out


def _identifiability(v: Any, where: str) -> dict[str, Any]:
    out = dict(_obj(v, where))
    _opt(out, "rank", where, _int)
    _opt(out, "n_free", where, _int)
    _opt(out, "condition", where, _stderr)
    _opt(out, "singular_values", where, lambda x, w: _list(x, w, _stderr))
    _opt(
        out,
        "relative_stderr",
        where,
        lambda x, w: {k: _stderr(y, _at(w, k)) for k, y in _obj(x, w).items()},
    )
    _opt(
        out,
        "scale",
        where,
        lambda x, w: {k: _num(y, _at(w, k), positive=True) for k, y in _obj(x, w).items()},
    )
    _opt(out, "undetermined", where, lambda x, w: _list(x, w, _str))
    _opt(out, "at_bound", where, lambda x, w: _list(x, w, _str))
    _opt(out, "combinations", where, lambda x, w: _list(x, w, _combination))
    _opt(
        out,
        "determined_only_given",
        where,
        lambda x, w: {k: _list(y, _at(w, k), _str) for k, y in _obj(x, w).items()},
    )
    _opt(out, "advice", where, lambda x, w: _list(x, w, _str))
    _opt(
        out,
        "consider",
        where,
        lambda x, w: {
            k: {n: _num(y, _at(_at(w, k), n)) for n, y in _obj(v, _at(w, k)).items()}
            for k, v in _obj(x, w).items()
        },
    )
    return out


def _non_negative(v: Any, w: str) -> float:
    return _num(v, w, minimum=0.0)  # type: ignore[return-value]


def _statistics(v: Any, where: str) -> dict[str, Any]:
    out = dict(_obj(v, where))
    _req(out, "chi2", where, _non_negative)
    _req(out, "redchi", where, _non_negative)
    _req(out, "n_points", where, _int)
    _req(out, "n_free", where, _int)
    for key in ("dof", "n_residuals", "nfev"):
        _opt(out, key, where, _int)
    _opt(out, "success", where, _bool)
    _opt(out, "covariance_scaled_by_redchi", where, _bool)
    _opt(out, "message", where, _str)
    _opt(out, "p_value", where, lambda x, w: _num(x, w, minimum=0.0, null=True))
    _opt(out, "whiteness", where, lambda x, w: _list(x, w, _test, max_items=MAX_DATASETS))
    _opt(out, "cross_validation", where, lambda x, w: _list(x, w, _test))
    return out


def _test(v: Any, where: str) -> dict[str, Any]:
    out = dict(_obj(v, where))
    _opt(out, "statistic", where, _number_or_null)
    _opt(out, "dof", where, _int)
    _opt(out, "p_value", where, lambda x, w: _num(x, w, minimum=0.0, null=True))
    return out


def _verdict(v: Any, where: str) -> dict[str, Any]:
    out = dict(_obj(v, where))
    _req(out, "status", where, lambda x, w: _choice(x, w, VERDICT_STATUS))
    _req(out, "ideal_alpha", where, _number_or_null)
    _req(out, "lines", where, lambda x, w: _list(x, w, _str))
    return out


_INF = math.inf
#: Whole-list checks for the long lists of points: true if every item is already
#: what it must be (floats as floats), in one pass without building key paths.
_FAST: dict[str, Callable[[list], bool]] = {
    "finite": lambda v: all(type(x) is float and -_INF < x < _INF for x in v),
    "positive": lambda v: all(type(x) is float and 0.0 < x < _INF for x in v),
    "stderr": lambda v: all(x is None or (type(x) is float and 0.0 <= x < _INF) for x in v),
    "finite_or_null": lambda v: all(
        x is None or (type(x) is float and -_INF < x < _INF) for x in v
    ),
    "bool": lambda v: all(type(x) is bool for x in v),
    "count": lambda v: all(type(x) is int and 0 <= x <= _MAX_INT for x in v),
    "flags": lambda v: all(
        type(x) is list
        and len(x) <= _MAX_FLAGS
        and all(type(f) is str and len(f) <= 128 for f in x)
        for x in v
    ),
}


def _points(v: Any, where: str) -> dict[str, Any]:
    out = dict(_obj(v, where))

    def frequencies(x: Any, w: str) -> list:
        if type(x) is list and 0 < len(x) <= MAX_POINTS and _FAST["positive"](x):
            return list(x)
        f = _list(x, w, lambda y, wy: _num(y, wy, positive=True), max_items=MAX_POINTS)
        if not f:
            raise _bad(w, "at least one frequency", x)
        return f

    _req(out, "frequency_hz", where, frequencies)
    n = len(out["frequency_hz"])

    def numbers(check: Callable[[Any, str], Any], kind: str) -> Callable[[Any, str], list]:
        def checked(x: Any, w: str) -> list:
            if type(x) is list and len(x) == n and _FAST[kind](x):
                return list(x)
            return _list(x, w, check, n=n)  # item by item: converts ints, names the bad one

        return checked

    _req(out, "used", where, numbers(_bool, "bool"))
    for key in ("re", "im", "model_re", "model_im"):
        _req(out, key, where, numbers(lambda y, wy: _num(y, wy), "finite"))
    _req(out, "sigma", where, numbers(_stderr, "stderr"))
    for key in ("snr_db", "thd_pct"):
        _req(out, key, where, numbers(_number_or_null, "finite_or_null"))
    for key in ("n_used", "step"):
        _req(out, key, where, numbers(_int, "count"))
    flag = functools.partial(_str, max_length=128)
    flags = numbers(lambda y, wy: _list(y, wy, flag, max_items=_MAX_FLAGS), "flags")
    _req(out, "flags", where, flags)
    for i, (used, sigma) in enumerate(zip(out["used"], out["sigma"], strict=True)):
        if used and not (sigma is not None and sigma > 0):
            raise _bad(_at(_at(where, "sigma"), i), "a number > 0 (the point is fitted)", sigma)
    return out


def _dataset(v: Any, where: str) -> dict[str, Any]:
    out = dict(_obj(v, where))
    _req(out, "dataset", where, functools.partial(_str, max_length=1000))

    def output(x: Any, w: str) -> str:
        if x not in OUTPUT_UNITS:
            raise _bad(w, f"one of {', '.join(OUTPUT_UNITS)}", x)
        return x

    _req(out, "output", where, output)
    _req(out, "alpha", where, _non_negative)

    def unit(x: Any, w: str) -> str:
        if x != OUTPUT_UNITS[out["output"]]:
            raise _bad(w, f"{OUTPUT_UNITS[out['output']]!r} (the unit of {out['output']})", x)
        return x

    _req(out, "unit", where, unit)
    _req(out, "redchi", where, _non_negative)
    _opt(out, "chi2", where, _non_negative)
    _opt(out, "n_points", where, _int)
    _opt(out, "n_excluded", where, _int)
    _opt(out, "nrmse_fit_pct", where, _number_or_null)
    _req(out, "points", where, _points)
    return out


def _datasets(v: Any, where: str) -> list[dict[str, Any]]:
    out = _list(v, where, _dataset, max_items=MAX_DATASETS)
    if not out:
        raise _bad(where, "at least one dataset", v)
    return out


def _quantity(v: Any, where: str, *, null: bool = True) -> dict[str, Any]:
    out = dict(_obj(v, where))
    _req(out, "value", where, lambda x, w: _num(x, w, null=null))
    _req(out, "stderr", where, _stderr)
    _opt(out, "determined", where, _bool)
    _opt(out, "advice", where, lambda x, w: _str(x, w, null=True))
    return out


def _root(v: Any, where: str) -> dict[str, Any]:
    out = dict(_obj(v, where))
    _req(out, "frequency_hz", where, _quantity)
    _req(out, "damping_ratio", where, _quantity)
    return out


def _alpha_node(v: Any, where: str) -> dict[str, Any]:
    out = dict(_obj(v, where))
    _opt(out, "poles", where, lambda x, w: _list(x, w, _root))
    _opt(
        out,
        "zeros",
        where,
        lambda x, w: {k: _list(y, _at(w, k), _root) for k, y in _obj(x, w).items()},
    )
    _opt(
        out,
        "approx_hz",
        where,
        lambda x, w: {k: _quantity(y, _at(w, k)) for k, y in _obj(x, w).items()},
    )
    _opt(
        out,
        "exact_roots",
        where,
        lambda x, w: {k: _root(y, _at(w, k)) for k, y in _obj(x, w).items()},
    )
    return out


def _derived(v: Any, where: str) -> dict[str, Any]:
    out = dict(_obj(v, where))
    for key in out:
        if key.startswith("alpha="):
            w = _at(where, key)
            text = key[len("alpha=") :]
            alpha = float(text) if _DECIMAL.fullmatch(text) else math.nan
            if not (math.isfinite(alpha) and alpha >= 0):
                raise _bad(w, "a key alpha=<gain >= 0>", key)
            out[key] = _alpha_node(out[key], w)
    if "ideal_alpha" in out:
        w = _at(where, "ideal_alpha")
        ia = dict(_obj(out["ideal_alpha"], w))
        if ia:
            for key in ("exact", "approx"):
                _req(ia, key, w, lambda x, wx: _quantity(x, wx, null=False))
        out["ideal_alpha"] = ia
    return out


def _within(lo: float, hi: float, *, null: bool = False) -> Any:
    """Return a check of a finite number within [lo, hi] (optionally null)."""

    def check(x: Any, w: str) -> float | None:
        value = _num(x, w, null=null)
        if value is not None and not lo <= value <= hi:
            raise _bad(w, f"a number from {lo:g} to {hi:g}" + (" or null" if null else ""), x)
        return value

    return check


def _operating_point(v: Any, where: str) -> dict[str, Any]:
    out = dict(_obj(v, where))
    # an elbow angle and a moment-arm ratio; far beyond these no rig is meant
    _req(out, "angle_deg", where, _within(-360.0, 360.0))
    _opt(out, "rho", where, _within(1e-3, 1e3, null=True))
    for key in ("rho_sigma", "r_ant_m"):
        _opt(out, key, where, _stderr)
    _opt(out, "alpha_physical", where, lambda x, w: _list(x, w, _non_negative))
    return out


def _input(v: Any, where: str) -> dict[str, Any]:
    out = dict(_obj(v, where))
    _req(out, "path", where, _str)
    for key in ("sha256", "kind", "protocol_name", "specimen_name", "rig_kind", "created_utc"):
        _opt(out, key, where, lambda x, w: _str(x, w, null=True))
    _opt(
        out,
        "protocol_text",
        where,
        lambda x, w: _str(x, w, null=True, max_length=MAX_PROTOCOL_TEXT),
    )
    return out


def _settings(v: Any, where: str) -> dict[str, Any]:
    out = _obj(v, where)
    size = len(json.dumps(out))
    if size > MAX_TEXT:
        raise _bad(where, f"settings of at most {MAX_TEXT} characters as JSON", out)
    return out


def _provenance(v: Any, where: str) -> dict[str, Any]:
    out = dict(_obj(v, where))
    for key in ("software_version", "created_utc", "settings_key"):
        _opt(out, key, where, _str)
    _opt(out, "settings", where, _settings)
    _opt(out, "inputs", where, lambda x, w: _list(x, w, _input))
    return out


def check_version(data: dict[str, Any]) -> int:
    """Check ``format`` and ``schema_version``; return the version.

    Raises
    ------
    InvalidFitJson
        If the content is not a sysid_jms FIT.json, or of a version this
        sysid_jms cannot read.
    """
    if data.get("format") != FORMAT:
        got = describe(data["format"]) if "format" in data else "none"
        raise InvalidFitJson(f"format: expected {FORMAT!r} (not a sysid_jms FIT.json), got {got}")
    version = _get(data, "schema_version", "")
    newest = READABLE_VERSIONS[-1]
    if isinstance(version, int) and not isinstance(version, bool) and version > newest:
        raise InvalidFitJson(
            f"schema_version {version} is newer than this sysid_jms reads "
            f"({', '.join(map(str, READABLE_VERSIONS))}); update sysid_jms"
        )
    if version not in READABLE_VERSIONS or isinstance(version, bool):
        raise _bad("schema_version", f"one of {', '.join(map(str, READABLE_VERSIONS))}", version)
    return version


def check_fit_json(data: Any) -> dict[str, Any]:
    """Check parsed FIT.json content; return a cleaned copy.

    Raises
    ------
    InvalidFitJson
        Naming the first key path that is missing or of the wrong type or range.
    """
    out = dict(_obj(data, ""))
    check_version(out)
    _req(out, "parameters", "", _parameters)
    _req(out, "correlation", "", _correlation)
    _req(out, "identifiability", "", _identifiability)
    _req(out, "statistics", "", _statistics)
    _req(out, "datasets", "", _datasets)
    out["derived"] = _derived(out.get("derived", {}), "derived")
    out["provenance"] = _provenance(out.get("provenance", {}), "provenance")
    if out["schema_version"] >= OPERATING_POINT_VERSION:
        _req(out, "operating_point", "", _operating_point)
    if out["schema_version"] == 1:
        return upgrade_v1(out)
    _req(out, "warnings", "", lambda x, w: _list(x, w, _str))
    _req(out, "verdict", "", _verdict)
    return out


def _leaves(node: Any) -> Any:
    """Every {"value", "stderr"} leaf of a derived tree."""
    if isinstance(node, dict):
        if "value" in node and "stderr" in node:
            yield node
        else:
            for v in node.values():
                yield from _leaves(v)
    elif isinstance(node, list):
        for v in node:
            yield from _leaves(v)


def upgrade_v1(data: dict[str, Any]) -> dict[str, Any]:
    """Read checked schema-1 content as schema 2 (no warnings: those tests were never run).

    Derived quantities are determined where their stderr is finite; the
    verdict is rebuilt from the records (:meth:`~sysid_jms.fit.FitResult.from_dict`).
    """
    for leaf in _leaves(data["derived"]):
        leaf.setdefault("determined", leaf["stderr"] is not None)
        if not leaf["determined"]:
            leaf["stderr"] = None
            leaf.setdefault("advice", "not determined from these data")
    data["warnings"] = []
    return data
