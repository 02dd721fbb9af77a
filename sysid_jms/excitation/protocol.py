"""Sweep protocols: TOML files parsed with tomllib into validated, frozen records.

Every key is checked: an unknown key or a bad value raises ProtocolError with
a message naming the key, e.g. ``[timing].settle_cycles must be >= 1, got 0``.
The keys are documented in docs/protocols.md.
"""

from __future__ import annotations

import hashlib
import math
from collections.abc import Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Literal

import numpy as np

from .._toml import tomllib
from ..exceptions import InputFileError, ParameterError, ProtocolError
from ..model import PARAMETER_NAMES, Parameters, preset

__all__ = [
    "Amplitude",
    "FrequencyGrid",
    "Limits",
    "Protocol",
    "RigSpec",
    "Timing",
    "load_protocol",
    "parse_protocol",
]

_MISSING: Any = object()


class _Section:
    """One TOML table being read: knows its name, and which keys were used."""

    def __init__(self, data: Any, name: str) -> None:
        if not isinstance(data, Mapping):
            raise ProtocolError(f"{self._label(name)} must be a table")
        self.data = data
        self.name = name
        self.used: set[str] = set()

    @staticmethod
    def _label(name: str) -> str:
        return f"[{name}]" if name else "top level"

    def key(self, key: str) -> str:
        return f"[{self.name}].{key}" if self.name else key

    def get(self, key: str, default: Any = _MISSING) -> Any:
        self.used.add(key)
        if key in self.data:
            return self.data[key]
        if default is _MISSING:
            raise ProtocolError(f"missing key {self.key(key)}")
        return default

    def number(
        self,
        key: str,
        default: Any = _MISSING,
        *,
        minimum: float | None = None,
        above: float | None = None,
        maximum: float | None = None,
        integer: bool = False,
    ) -> Any:
        value = self.get(key, default)
        if value is None:
            return None
        if isinstance(value, bool) or not isinstance(value, (int, float)):
            raise ProtocolError(f"{self.key(key)} must be a number, got {value!r}")
        if integer and not (isinstance(value, int) or float(value).is_integer()):
            raise ProtocolError(f"{self.key(key)} must be a whole number, got {value!r}")
        value = int(value) if integer else float(value)
        if not math.isfinite(value):
            raise ProtocolError(f"{self.key(key)} must be finite, got {value!r}")
        if minimum is not None and value < minimum:
            raise ProtocolError(f"{self.key(key)} must be >= {minimum:g}, got {value!r}")
        if above is not None and value <= above:
            raise ProtocolError(f"{self.key(key)} must be > {above:g}, got {value!r}")
        if maximum is not None and value > maximum:
            raise ProtocolError(f"{self.key(key)} must be <= {maximum:g}, got {value!r}")
        return value

    def choice(self, key: str, options: tuple[str, ...], default: Any = _MISSING) -> Any:
        value = self.get(key, default)
        if value not in options:
            raise ProtocolError(
                f"{self.key(key)} must be one of {', '.join(options)}, got {value!r}"
            )
        return value

    def boolean(self, key: str, default: Any = _MISSING) -> bool:
        value = self.get(key, default)
        if not isinstance(value, bool):
            raise ProtocolError(f"{self.key(key)} must be true or false, got {value!r}")
        return value

    def string(self, key: str, default: Any = _MISSING) -> Any:
        value = self.get(key, default)
        if value is not None and not isinstance(value, str):
            raise ProtocolError(f"{self.key(key)} must be a string, got {value!r}")
        return value

    def section(self, key: str) -> _Section:
        return _Section(self.get(key, {}), f"{self.name}.{key}" if self.name else key)

    def done(self) -> None:
        unknown = sorted(set(self.data) - self.used)
        if unknown:
            raise ProtocolError(
                f"unknown key {self.key(unknown[0])}; allowed in {self._label(self.name)}: "
                f"{', '.join(sorted(self.used))}"
            )


@dataclass(frozen=True)
class FrequencyGrid:
    """The excitation frequencies.

    Attributes
    ----------
    spacing : {"log", "linear", "list"}
        Log or linear spacing between ``start_hz`` and ``stop_hz`` with
        ``count`` points, or the explicit ``values_hz``.
    start_hz, stop_hz : float
        Ends of the grid [Hz] (unused for a list).
    count : int
        Number of frequencies (unused for a list).
    values_hz : tuple of float
        Explicit frequencies [Hz] (only for a list).
    snap : bool
        Move each frequency so that a whole number of periods fits the
        measurement window's whole number of samples.
    """

    spacing: Literal["log", "linear", "list"]
    start_hz: float
    stop_hz: float
    count: int
    values_hz: tuple[float, ...]
    snap: bool

    def requested_hz(self) -> np.ndarray:
        """Return the frequencies as requested, before snapping [Hz]."""
        if self.spacing == "list":
            return np.array(self.values_hz, dtype=float)
        if self.spacing == "log":
            return np.geomspace(self.start_hz, self.stop_hz, self.count)
        return np.linspace(self.start_hz, self.stop_hz, self.count)


@dataclass(frozen=True)
class Timing:
    """Per-step timing: each window is at least N cycles and at least T seconds.

    Attributes
    ----------
    settle_cycles, settle_min_s : float
        Minimum settle duration, in cycles of the step's frequency and in seconds.
    settle_auto : bool
        Also wait until the nominal model's slowest mode has decayed to ``settle_decay``.
    settle_decay : float
        Residual fraction of a transient accepted at the end of settling (auto only).
    measure_cycles, measure_min_s : float
        Minimum measurement duration, in cycles and in seconds.
    ramp_s, ramp_cycles : float
        Minimum duration of the amplitude ramps that start and end each step,
        in seconds and in cycles.
    """

    settle_cycles: float
    settle_min_s: float
    settle_auto: bool
    settle_decay: float
    measure_cycles: float
    measure_min_s: float
    ramp_s: float
    ramp_cycles: float


@dataclass(frozen=True)
class Amplitude:
    """The amplitude schedule of the antagonist velocity command.

    Attributes
    ----------
    mode : {"command", "tension"}
        A fixed command amplitude, or a target measured-tension amplitude
        converted through the nominal model at each frequency.
    command_mps : float or None
        Fixed command velocity amplitude [m/s] (mode "command").
    tension_n : float or None
        Target measured-tension amplitude [N] (mode "tension").
    max_command_mps : float or None
        In mode "tension", the command amplitude is capped here (near the
        low-frequency zero the nominal gain is small); the step is flagged.
    """

    mode: Literal["command", "tension"]
    command_mps: float | None
    tension_n: float | None
    max_command_mps: float | None


@dataclass(frozen=True)
class Limits:
    """Safety limits: checked on the plan, and on the measurements during the sweep.

    Attributes
    ----------
    max_tension_n : float
        Maximum measured tension [N].
    min_tension_n : float
        Slack margin: minimum measured tension [N], > 0.
    max_velocity_mps : float
        Maximum actuator velocity [m/s] (either actuator).
    max_displacement_m : float
        Maximum actuator displacement from the start position [m] (either actuator).
    """

    max_tension_n: float
    min_tension_n: float
    max_velocity_mps: float
    max_displacement_m: float


@dataclass(frozen=True)
class RigSpec:
    """Which rig plays the sweep.

    Attributes
    ----------
    kind : {"sim", "lsl"}
        The simulated elbow JMS, or a real rig over Lab Streaming Layer.
    name : str or None
        LSL stream name (``lsl`` only).
    specimen : str or None
        Specimen preset of the simulated rig (``sim`` only); None is its default.
    """

    kind: Literal["sim", "lsl"]
    name: str | None
    specimen: str | None


@dataclass(frozen=True)
class Protocol:
    """A complete, validated stepped-sine sweep protocol.

    Attributes
    ----------
    name : str
        Short name.
    description : str
        Free text.
    sample_rate_hz : float
        Sample rate [Hz].
    alpha : float
        Decoupling gain (0: dedicated control).
    pretension_n : float
        Tendon pretension at the operating point [N].
    frequencies : FrequencyGrid
    timing : Timing
    amplitude : Amplitude
    limits : Limits
    rig : RigSpec
    nominal : Parameters
        Nominal model, used for the amplitude schedule, auto settling and limit checks.
    source_text : str
        The TOML text the protocol was parsed from (archived verbatim).
    """

    name: str
    description: str
    sample_rate_hz: float
    alpha: float
    pretension_n: float
    frequencies: FrequencyGrid
    timing: Timing
    amplitude: Amplitude
    limits: Limits
    rig: RigSpec
    nominal: Parameters
    source_text: str

    @property
    def mode(self) -> Literal["dedicated", "decoupled"]:
        """Return "dedicated" when alpha is 0, else "decoupled"."""
        return "dedicated" if self.alpha == 0.0 else "decoupled"

    @property
    def sha256(self) -> str:
        """Return the SHA-256 of the protocol text (hex)."""
        return hashlib.sha256(self.source_text.encode("utf-8")).hexdigest()


def _frequencies(sec: _Section, sample_rate_hz: float) -> FrequencyGrid:
    spacing = sec.choice("spacing", ("log", "linear", "list"))
    nyquist = sample_rate_hz / 2.0
    snap = sec.boolean("snap", True)
    if spacing == "list":
        raw = sec.get("values_hz")
        if not isinstance(raw, list) or not raw:
            raise ProtocolError(f"{sec.key('values_hz')} must be a non-empty list of numbers")
        values = []
        for i, v in enumerate(raw):
            if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v):
                raise ProtocolError(f"{sec.key('values_hz')}[{i}] must be a number, got {v!r}")
            if not 0.0 < v < nyquist:
                raise ProtocolError(
                    f"{sec.key('values_hz')}[{i}] must be > 0 and below Nyquist "
                    f"{nyquist:g} Hz, got {v!r}"
                )
            values.append(float(v))
        if len(set(values)) != len(values):
            raise ProtocolError(f"{sec.key('values_hz')} repeats a frequency")
        sec.done()
        return FrequencyGrid("list", min(values), max(values), len(values), tuple(values), snap)
    start = sec.number("start_hz", above=0.0)
    stop = sec.number("stop_hz", above=start)
    if stop >= nyquist:
        raise ProtocolError(f"{sec.key('stop_hz')} must be below Nyquist {nyquist:g} Hz")
    count = sec.number("count", minimum=2, maximum=10000, integer=True)
    sec.done()
    return FrequencyGrid(spacing, start, stop, count, (), snap)


def _nominal(sec: _Section) -> Parameters:
    try:
        base = preset(sec.string("preset", "damped"))
    except ParameterError as exc:
        raise ProtocolError(f"{sec.key('preset')}: {exc}") from None
    overrides = {}
    for name in PARAMETER_NAMES:
        if name in sec.data:
            overrides[name] = sec.number(name)
    sec.done()
    try:
        return base.replace(**overrides)
    except ParameterError as exc:
        raise ProtocolError(f"[{sec.name}]: {exc}") from None


def parse_protocol(text: str, *, source: str = "<protocol>") -> Protocol:
    """Parse and validate a protocol from TOML text.

    Parameters
    ----------
    text : str
        The TOML text.
    source : str, optional
        Where it came from, for error messages.

    Returns
    -------
    Protocol

    Raises
    ------
    ProtocolError
        On invalid TOML, an unknown key, or a bad value; the message names the key.
    """
    try:
        data = tomllib.loads(text)
    except tomllib.TOMLDecodeError as exc:
        raise ProtocolError(f"{source}: not valid TOML: {exc}") from None
    try:
        return _parse(data, text)
    except ProtocolError as exc:
        raise ProtocolError(f"{source}: {exc}") from None


_TOP_LEVEL_KEYS = (
    "name",
    "description",
    "sample_rate_hz",
    "mode",
    "alpha",
    "pretension_n",
    "frequencies",
    "timing",
    "amplitude",
    "limits",
    "rig",
    "nominal",
)


def _parse(data: dict[str, Any], text: str) -> Protocol:
    top = _Section(data, "")
    unknown = sorted(set(data) - set(_TOP_LEVEL_KEYS))
    if unknown:
        raise ProtocolError(
            f"unknown key {unknown[0]}; allowed at top level: {', '.join(_TOP_LEVEL_KEYS)}"
        )
    name = top.string("name")
    description = top.string("description", "")
    sample_rate = top.number("sample_rate_hz", minimum=100.0, maximum=1e6)
    mode = top.choice("mode", ("dedicated", "decoupled"), None) if "mode" in data else None
    alpha = top.number("alpha", 0.0 if mode != "decoupled" else _MISSING, minimum=0.0)
    if mode == "dedicated" and alpha != 0.0:
        raise ProtocolError(f"alpha must be 0 in dedicated mode, got {alpha!r}")
    if mode == "decoupled" and alpha == 0.0:
        raise ProtocolError("alpha must be > 0 in decoupled mode")
    pretension = top.number("pretension_n", above=0.0)

    frequencies = _frequencies(top.section("frequencies"), sample_rate)

    sec = top.section("timing")
    timing = Timing(
        settle_cycles=sec.number("settle_cycles", 5.0, minimum=1.0),
        settle_min_s=sec.number("settle_min_s", 0.5, minimum=0.0),
        settle_auto=sec.boolean("settle_auto", True),
        settle_decay=sec.number("settle_decay", 1e-3, above=0.0, maximum=0.5),
        measure_cycles=sec.number("measure_cycles", 10.0, minimum=1.0),
        measure_min_s=sec.number("measure_min_s", 1.0, minimum=0.0),
        ramp_s=sec.number("ramp_s", 0.1, minimum=0.0),
        ramp_cycles=sec.number("ramp_cycles", 1.0, minimum=1.0),
    )
    sec.done()

    sec = top.section("amplitude")
    amp_mode = sec.choice("mode", ("command", "tension"))
    if amp_mode == "command":
        amplitude = Amplitude("command", sec.number("command_mps", above=0.0), None, None)
    else:
        amplitude = Amplitude(
            "tension",
            None,
            sec.number("tension_n", above=0.0),
            sec.number("max_command_mps", None, above=0.0),
        )
    sec.done()

    sec = top.section("limits")
    limits = Limits(
        max_tension_n=sec.number("max_tension_n", above=0.0),
        min_tension_n=sec.number("min_tension_n", above=0.0),
        max_velocity_mps=sec.number("max_velocity_mps", above=0.0),
        max_displacement_m=sec.number("max_displacement_m", above=0.0),
    )
    sec.done()
    if limits.min_tension_n >= limits.max_tension_n:
        raise ProtocolError("[limits].min_tension_n must be below max_tension_n")
    if not limits.min_tension_n < pretension < limits.max_tension_n:
        raise ProtocolError(
            f"pretension_n {pretension:g} N must lie between [limits].min_tension_n "
            f"{limits.min_tension_n:g} N and max_tension_n {limits.max_tension_n:g} N"
        )

    sec = top.section("rig")
    kind = sec.choice("kind", ("sim", "lsl"), "sim")
    rig = RigSpec(
        kind,
        sec.string("name", None) if kind == "lsl" else None,
        sec.string("specimen", None) if kind == "sim" else None,
    )
    sec.done()

    nominal = _nominal(top.section("nominal"))
    top.done()
    return Protocol(
        name=name,
        description=description,
        sample_rate_hz=sample_rate,
        alpha=alpha,
        pretension_n=pretension,
        frequencies=frequencies,
        timing=timing,
        amplitude=amplitude,
        limits=limits,
        rig=rig,
        nominal=nominal,
        source_text=text,
    )


def load_protocol(path: str | Path) -> Protocol:
    """Read and validate a protocol file.

    Parameters
    ----------
    path : str or Path
        A TOML protocol file.

    Raises
    ------
    InputFileError
        If the file cannot be read.
    ProtocolError
        If its content is invalid.
    """
    path = Path(path)
    try:
        text = path.read_text(encoding="utf-8")
    except (OSError, UnicodeDecodeError) as exc:
        reason = exc.strerror if isinstance(exc, OSError) else "not UTF-8 text"
        raise InputFileError(f"cannot read protocol {str(path)!r}: {reason}") from None
    return parse_protocol(text, source=str(path))
