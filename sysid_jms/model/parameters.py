"""Physical parameters of the agonist/antagonist (AA) model, their bounds and presets.

The names follow the paper (Table I) in lower case: stiffnesses ``k_*`` [N/m],
masses ``m_*`` [kg], Kelvin-Voigt dampings ``c_*`` [N s/m] (each in parallel
with the spring of the same element; ``c_el`` is the joint's own damping, in
parallel with ``k_theta``) and the actuator command delay ``tau`` [s].
"""

from __future__ import annotations

import dataclasses
import math
import numbers
import os
from collections.abc import Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from .._json import describe, loads_strict, read_capped
from .._toml import tomllib
from ..exceptions import InputFileError, ParameterError

__all__ = [
    "PARAMETER_NAMES",
    "PARAMETER_SPECS",
    "PRESETS",
    "ParameterSpec",
    "Parameters",
    "load_parameters",
    "parse_assignment",
    "preset",
]


@dataclass(frozen=True)
class ParameterSpec:
    """What one model parameter is: its unit, meaning and admissible range.

    The range is what the model's arithmetic handles, far wider than any rig:
    beyond it the state-space matrices overflow or lose every digit (a probe
    of 3000 random sets inside these ranges, alpha up to 1e3, found no
    failure; 1e300 N/m overflowed).

    Attributes
    ----------
    name : str
        The parameter's name, e.g. ``"k_ag"``.
    unit : str
        SI unit, e.g. ``"N/m"``.
    description : str
        One phrase saying what it is.
    strictly_positive : bool
        True when the value must be > 0; otherwise it must be >= 0.
    minimum : float
        Smallest admissible value of a strictly positive parameter [unit].
    maximum : float
        Largest admissible value [unit].
    """

    name: str
    unit: str
    description: str
    strictly_positive: bool
    minimum: float = 0.0
    maximum: float = math.inf

    def check(self, value: object) -> float:
        """Return ``value`` as a float, or raise ParameterError naming the parameter and limit."""
        is_number = isinstance(value, numbers.Real) and not isinstance(value, bool)
        if not is_number:
            raise ParameterError(f"parameter {self.name}: expected a number, got {describe(value)}")
        try:
            number = float(value)  # type: ignore[arg-type]
        except OverflowError:
            number = math.inf
        if not math.isfinite(number):
            raise ParameterError(f"parameter {self.name}: must be finite, got {describe(value)}")
        if self.strictly_positive and number <= 0.0:
            raise ParameterError(f"parameter {self.name}: must be > 0 {self.unit}, got {number!r}")
        if number < 0.0:
            raise ParameterError(f"parameter {self.name}: must be >= 0 {self.unit}, got {number!r}")
        if self.strictly_positive and number < self.minimum:
            raise ParameterError(
                f"parameter {self.name}: must be >= {self.minimum:g} {self.unit}, got {number!r}"
            )
        if number > self.maximum:
            raise ParameterError(
                f"parameter {self.name}: must be <= {self.maximum:g} {self.unit}, got {number!r}"
            )
        return number


_STIFFNESS = {"minimum": 1e-3, "maximum": 1e12}  # [N/m]
_MASS = {"minimum": 1e-9, "maximum": 1e6}  # [kg]
_DAMPING = {"maximum": 1e9}  # [N s/m]
PARAMETER_SPECS: dict[str, ParameterSpec] = {
    spec.name: spec
    for spec in (
        ParameterSpec("k_ag", "N/m", "agonist stiffness", True, **_STIFFNESS),
        ParameterSpec("k_ant", "N/m", "antagonist stiffness", True, **_STIFFNESS),
        ParameterSpec("k_lc", "N/m", "load cell stiffness", True, **_STIFFNESS),
        ParameterSpec("k_theta", "N/m", "moment arm (FE angle) stiffness", True, **_STIFFNESS),
        ParameterSpec("m_el", "kg", "elbow mass", True, **_MASS),
        ParameterSpec("m_lc", "kg", "load cell mass", True, **_MASS),
        ParameterSpec("c_el", "N s/m", "joint damping (parallel to k_theta)", False, **_DAMPING),
        ParameterSpec("c_ag", "N s/m", "agonist damping (parallel to k_ag)", False, **_DAMPING),
        ParameterSpec(
            "c_ant", "N s/m", "antagonist damping (parallel to k_ant)", False, **_DAMPING
        ),
        ParameterSpec("c_lc", "N s/m", "load cell damping (parallel to k_lc)", False, **_DAMPING),
        ParameterSpec("tau", "s", "pure delay of the actuator commands", False, maximum=10.0),
    )
}
PARAMETER_NAMES: tuple[str, ...] = tuple(PARAMETER_SPECS)


@dataclass(frozen=True)
class Parameters:
    """One complete, validated set of AA model parameters (SI units).

    Stiffnesses and masses must be > 0; dampings and the delay must be >= 0
    and default to 0 (the paper's undamped, delay-free model).

    Examples
    --------
    >>> p = preset("table1")
    >>> p.k_ag
    13700.0
    >>> p.replace(c_el=20.0).c_el
    20.0
    """

    k_ag: float
    k_ant: float
    k_lc: float
    k_theta: float
    m_el: float
    m_lc: float
    c_el: float = 0.0
    c_ag: float = 0.0
    c_ant: float = 0.0
    c_lc: float = 0.0
    tau: float = 0.0

    def __post_init__(self) -> None:
        for name, spec in PARAMETER_SPECS.items():
            object.__setattr__(self, name, spec.check(getattr(self, name)))

    def replace(self, **changes: float) -> Parameters:
        """Return a copy with some parameters changed.

        Raises
        ------
        ParameterError
            If a name is unknown or a value is invalid.
        """
        unknown = sorted(set(changes) - set(PARAMETER_NAMES))
        if unknown:
            raise ParameterError(_unknown_message(unknown[0]))
        return dataclasses.replace(self, **changes)

    def to_dict(self) -> dict[str, float]:
        """Return the parameters as a plain ``{name: value}`` dict, in canonical order."""
        return {name: getattr(self, name) for name in PARAMETER_NAMES}

    @classmethod
    def from_mapping(cls, values: Mapping[str, Any]) -> Parameters:
        """Build parameters from a mapping of names to numbers.

        Values may also be ``{"value": number, ...}`` records, as in a FIT.json.
        Dampings and the delay may be omitted (they default to 0).

        Raises
        ------
        ParameterError
            If a name is unknown, a required one is missing, or a value is invalid.
        """
        plain: dict[str, Any] = {}
        for name, value in values.items():
            if name not in PARAMETER_SPECS:
                raise ParameterError(_unknown_message(name))
            if isinstance(value, Mapping):
                if "value" not in value:
                    raise ParameterError(f"parameter {name}: record has no 'value' key")
                value = value["value"]
            plain[name] = PARAMETER_SPECS[name].check(value)
        required = [f.name for f in dataclasses.fields(cls) if f.default is dataclasses.MISSING]
        missing = [name for name in required if name not in plain]
        if missing:
            raise ParameterError(f"missing parameter(s): {', '.join(missing)}")
        return cls(**plain)


def _unknown_message(name: str) -> str:
    return f"unknown parameter {name!r}; known: {', '.join(PARAMETER_NAMES)}"


_TABLE1 = Parameters(
    k_ag=1.37e4, k_ant=8.59e3, k_lc=1.00e7, k_theta=8.19e3, m_el=5.68, m_lc=4.64e-2
)

PRESETS: dict[str, Parameters] = {
    # The paper's Table I: no damping, no delay.
    "table1": _TABLE1,
    # Table I with damping like the paper's mechanical elbow, which showed more
    # damping than the undamped model: damping ratios of about 0.075 at the
    # low-frequency pole, 0.09 at the low-frequency zero, 0.045 at the
    # mid-range zero and 0.02 at the load-cell mode; plus a 1 ms actuator delay.
    "damped": _TABLE1.replace(c_el=40.0, c_ag=20.0, c_ant=2.0, c_lc=27.0, tau=1.0e-3),
}


def preset(name: str) -> Parameters:
    """Return the named parameter preset.

    Parameters
    ----------
    name : str
        One of :data:`PRESETS` (``"table1"``, ``"damped"``).

    Raises
    ------
    ParameterError
        If there is no preset of that name.
    """
    try:
        return PRESETS[name]
    except KeyError:
        raise ParameterError(f"unknown preset {name!r}; known: {', '.join(PRESETS)}") from None


def parse_assignment(text: str) -> tuple[str, float]:
    """Parse ``"NAME=VALUE"`` into a known parameter name and a valid float.

    Raises
    ------
    ParameterError
        If the text has no ``=``, the name is unknown, or the value is not a
        finite number within the parameter's range.

    Examples
    --------
    >>> parse_assignment("k_ag=1.2e4")
    ('k_ag', 12000.0)
    """
    name, sep, raw = text.partition("=")
    name, raw = name.strip(), raw.strip()
    if not sep or not name:
        raise ParameterError(f"expected NAME=VALUE, got {text!r}")
    if name not in PARAMETER_SPECS:
        raise ParameterError(_unknown_message(name))
    try:
        value = float(raw)
    except ValueError:
        raise ParameterError(f"parameter {name}: {raw!r} is not a number") from None
    return name, PARAMETER_SPECS[name].check(value)


#: A FIT.json's format and the schema versions read (as in sysid_jms.fit, which model
#: cannot import: it is a later stage).
_FIT_FORMAT = "sysid_jms.fit"
_FIT_VERSIONS = (1, 2, 3)


def load_parameters(path: str | Path) -> Parameters:
    """Read a complete parameter set from a TOML or JSON file.

    The file holds the names at top level or in a ``parameters`` table; each
    value is a number or a ``{"value": number}`` record (so a FIT.json loads:
    its format and schema version are checked, and only the values are used).
    Only a regular file of at most 64 MiB is read (a FIFO or a device is
    refused before a byte is read); JSON is strict (no NaN or Infinity).

    Parameters
    ----------
    path : str or Path
        A ``.toml`` or ``.json`` file.

    Raises
    ------
    InputFileError
        If the file cannot be read or parsed.
    ParameterError
        If its content is not a valid parameter set.
    """
    path = Path(path)
    label = f"params file {str(path)!r}"
    if not os.path.lexists(path):
        raise InputFileError(f"cannot read {label}: no such file")
    raw = read_capped(path, error=InputFileError, what="params file")
    try:
        text = raw.decode("utf-8-sig")
    except UnicodeDecodeError as exc:
        raise InputFileError(f"cannot parse {label}: not UTF-8 text (byte {exc.start})") from None
    try:
        if path.suffix.lower() == ".json":
            data = loads_strict(text)
        else:
            data = tomllib.loads(text)
    except RecursionError:
        raise InputFileError(f"cannot parse {label}: nested too deeply") from None
    except ValueError as exc:  # tomllib.TOMLDecodeError is a ValueError
        raise InputFileError(f"cannot parse {label}: {exc}") from None
    if isinstance(data, Mapping) and data.get("format") == _FIT_FORMAT:
        _check_fit_version(data, path)
        if "parameters" not in data:
            raise ParameterError(f"{path}: a FIT.json without 'parameters'")
        if not isinstance(data["parameters"], Mapping):
            got = describe(data["parameters"])
            raise ParameterError(f"{path}: parameters: expected an object, got {got}")
    if isinstance(data, Mapping) and isinstance(data.get("parameters"), Mapping):
        data = data["parameters"]
    if not isinstance(data, Mapping):
        raise InputFileError(f"{label} holds no table of parameters")
    try:
        return Parameters.from_mapping(_plain_values(data))
    except ParameterError as exc:
        raise ParameterError(f"{path}: {exc}") from None


def _check_fit_version(data: Mapping[str, Any], path: Path) -> None:
    version = data.get("schema_version")
    if isinstance(version, int) and not isinstance(version, bool) and version > _FIT_VERSIONS[-1]:
        raise ParameterError(
            f"{path}: FIT.json schema_version {version} is newer than this sysid_jms reads "
            f"({', '.join(map(str, _FIT_VERSIONS))}); update sysid_jms"
        )
    if isinstance(version, bool) or version not in _FIT_VERSIONS:
        raise ParameterError(
            f"{path}: FIT.json schema_version: expected one of "
            f"{', '.join(map(str, _FIT_VERSIONS))}, got {describe(version)}"
        )


def _plain_values(data: Mapping[str, Any]) -> dict[str, Any]:
    """Check names and unwrap records, so that messages stay short and floats never overflow."""
    plain: dict[str, Any] = {}
    for name, value in data.items():
        if name not in PARAMETER_SPECS:
            text = repr(name) if len(repr(name)) <= 40 else repr(name)[:36] + "..."
            raise ParameterError(f"unknown parameter {text}; known: {', '.join(PARAMETER_NAMES)}")
        if isinstance(value, Mapping):
            if "value" not in value:
                raise ParameterError(f"parameter {name}: record has no 'value' key")
            value = value["value"]
        is_number = isinstance(value, numbers.Real) and not isinstance(value, bool)
        if not is_number:
            raise ParameterError(f"parameter {name}: expected a number, got {describe(value)}")
        try:
            value = float(value)
        except OverflowError:
            raise ParameterError(
                f"parameter {name}: must be finite, got {describe(value)}"
            ) from None
        plain[name] = value
    return plain
