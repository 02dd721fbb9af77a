"""Physical parameters of the agonist/antagonist (AA) model, their bounds and presets.

The names follow the paper (Table I) in lower case: stiffnesses ``k_*`` [N/m],
masses ``m_*`` [kg], Kelvin-Voigt dampings ``c_*`` [N s/m] (each in parallel
with the spring of the same element; ``c_el`` is the joint's own damping, in
parallel with ``k_theta``) and the actuator command delay ``tau`` [s].
"""

from __future__ import annotations

import dataclasses
import json
import math
import numbers
from collections.abc import Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Any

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
    """

    name: str
    unit: str
    description: str
    strictly_positive: bool

    def check(self, value: object) -> float:
        """Return ``value`` as a float, or raise ParameterError naming the parameter and limit."""
        is_number = isinstance(value, numbers.Real) and not isinstance(value, bool)
        if not is_number:
            raise ParameterError(f"parameter {self.name}: expected a number, got {value!r}")
        number = float(value)  # type: ignore[arg-type]
        if not math.isfinite(number):
            raise ParameterError(f"parameter {self.name}: must be finite, got {number!r}")
        if self.strictly_positive and number <= 0.0:
            raise ParameterError(f"parameter {self.name}: must be > 0 {self.unit}, got {number!r}")
        if number < 0.0:
            raise ParameterError(f"parameter {self.name}: must be >= 0 {self.unit}, got {number!r}")
        return number


PARAMETER_SPECS: dict[str, ParameterSpec] = {
    spec.name: spec
    for spec in (
        ParameterSpec("k_ag", "N/m", "agonist stiffness", True),
        ParameterSpec("k_ant", "N/m", "antagonist stiffness", True),
        ParameterSpec("k_lc", "N/m", "load cell stiffness", True),
        ParameterSpec("k_theta", "N/m", "moment arm (FE angle) stiffness", True),
        ParameterSpec("m_el", "kg", "elbow mass", True),
        ParameterSpec("m_lc", "kg", "load cell mass", True),
        ParameterSpec("c_el", "N s/m", "joint damping (parallel to k_theta)", False),
        ParameterSpec("c_ag", "N s/m", "agonist damping (parallel to k_ag)", False),
        ParameterSpec("c_ant", "N s/m", "antagonist damping (parallel to k_ant)", False),
        ParameterSpec("c_lc", "N s/m", "load cell damping (parallel to k_lc)", False),
        ParameterSpec("tau", "s", "pure delay of the actuator commands", False),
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


def load_parameters(path: str | Path) -> Parameters:
    """Read a complete parameter set from a TOML or JSON file.

    The file holds the names at top level or in a ``parameters`` table; each
    value is a number or a ``{"value": number}`` record (so a FIT.json loads).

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
    try:
        raw = path.read_bytes()
    except OSError as exc:
        raise InputFileError(f"cannot read params file {str(path)!r}: {exc.strerror}") from None
    try:
        if path.suffix.lower() == ".json":
            data = json.loads(raw.decode("utf-8"))
        else:
            data = tomllib.loads(raw.decode("utf-8"))
    except (UnicodeDecodeError, ValueError) as exc:
        raise InputFileError(f"cannot parse params file {str(path)!r}: {exc}") from None
    if isinstance(data, Mapping) and isinstance(data.get("parameters"), Mapping):
        data = data["parameters"]
    if not isinstance(data, Mapping):
        raise InputFileError(f"params file {str(path)!r} holds no table of parameters")
    try:
        return Parameters.from_mapping(data)
    except ParameterError as exc:
        raise ParameterError(f"{path}: {exc}") from None
