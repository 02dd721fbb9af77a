"""Sweep protocols: TOML files parsed with tomllib into validated, frozen records.

Every key is checked: an unknown key or a bad value raises ProtocolError with
a message naming the key, e.g. ``[timing].settle_cycles must be >= 1, got 0``.
Every number has a lower and an upper bound, and every string a bounded
length; the name is a plain file name (the archive of a ``run`` is
``<out>/<name>.h5``). The keys and their bounds are documented in
docs/protocols.md.
"""

from __future__ import annotations

import hashlib
import math
import re
from collections.abc import Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Literal

import numpy as np

from .._files import open_regular
from .._toml import tomllib
from ..exceptions import InputFileError, ParameterError, ProtocolError
from ..model import PARAMETER_NAMES, PARAMETER_SPECS, Parameters, preset
from .design_table import DesignSpec, parse_design

__all__ = [
    "ANGLE_RANGE_DEG",
    "ANGLE_RESOLUTION_DEG",
    "Amplitude",
    "DWELL_OUTPUTS",
    "FrequencyGrid",
    "HARMONICS",
    "Limits",
    "MAX_ALPHA",
    "MAX_ANGLES",
    "MAX_DWELL_S",
    "MAX_PROTOCOL_BYTES",
    "MAX_SAMPLE_RATE_HZ",
    "MIN_FREQUENCY_HZ",
    "MIN_SAMPLE_RATE_HZ",
    "MOVING_RIGS",
    "NAME_PATTERN",
    "Protocol",
    "RigSpec",
    "Timing",
    "highest_frequency_hz",
    "load_protocol",
    "parse_protocol",
]

_MISSING: Any = object()

#: A protocol's name: a plain file name (letters, digits, ``._-``, not starting
#: with a dot or a dash, at most 64 characters), so ``<name>.h5`` stays in its folder.
NAME_PATTERN = r"[A-Za-z0-9][A-Za-z0-9._-]{0,63}"
#: The decoupling gain's upper bound; the ideal gain is about k_ant/k_ag (0.6-0.7
#: for the elbow), and the paper over-compensates at 1.5 (docs/protocols.md).
MAX_ALPHA = 5.0
#: The lowest excitation frequency [Hz]: one period is then 10 s.
MIN_FREQUENCY_HZ = 0.1
#: The estimate fits a step's harmonics up to this one, and each must stay below Nyquist: a
#: step's frequency is below sample_rate_hz / (2 HARMONICS) (500 Hz at 5 kHz sampling).
HARMONICS = 5
#: Sample rates a protocol (and an imported recording) may have [Hz].
MIN_SAMPLE_RATE_HZ = 100.0
MAX_SAMPLE_RATE_HZ = 1e6
#: The outputs an adaptive dwell's target may name (``[timing].target_sigma_rel``).
DWELL_OUTPUTS = ("tension", "position")
#: The longest maximum dwell [s] of one step (as long as the longest planned measurement).
MAX_DWELL_S = 600.0
#: The most periods in one chunk of an adaptive dwell.
_MAX_CHUNK_PERIODS = 1000
#: The joint angles a protocol's ``angles_deg`` may hold [deg]: 0 (full extension) to 150
#: (full flexion), the human elbow's range of motion; a rig may accept a narrower one.
ANGLE_RANGE_DEG = (0.0, 150.0)
#: The most angles in one protocol.
MAX_ANGLES = 64
#: Closest two angles of a protocol may be [deg]: the schedule takes closer ones for one angle
#: measured twice (:data:`sysid_jms.fit.schedule.MIN_SEPARATION_DEG`).
ANGLE_RESOLUTION_DEG = 0.01
#: The rig kinds that move between angles (``angles_deg`` needs one of them).
MOVING_RIGS = ("sim-elbow",)
#: The largest protocol file read.
MAX_PROTOCOL_BYTES = 1 << 20
_MAX_COUNT = 10_000
_MAX_TEXT = 4096
_MAX_WORD = 128
#: Bounds of the [nominal] overrides, by unit (a wider range than any rig needs,
#: narrow enough that the model's polynomials stay finite).
_NOMINAL_RANGE = {
    "N/m": (1.0, 1e8),
    "kg": (1e-6, 1e3),
    "N s/m": (0.0, 1e6),
    "s": (0.0, 0.1),
}


def _show(value: Any) -> str:
    """Return a short repr of a value for an error message (one line, at most ~40 characters)."""
    try:
        text = repr(value)
    except ValueError:  # an integer too long for str()
        return "a number too large to print"
    return text if len(text) <= 40 else text[:37] + "..."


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
        """Return a key as messages name it, e.g. ``[timing].ramp_s``."""
        return f"[{self.name}].{key}" if self.name else key

    def get(self, key: str, default: Any = _MISSING) -> Any:
        """Return a key's raw value (or the default); a missing required key is an error."""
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
        maximum: float,
        minimum: float | None = None,
        above: float | None = None,
        integer: bool = False,
    ) -> Any:
        """Read a number within bounds; every number has an upper bound."""
        value = self.get(key, default)
        if value is None:
            return None
        if isinstance(value, bool) or not isinstance(value, (int, float)):
            raise ProtocolError(f"{self.key(key)} must be a number, got {_show(value)}")
        if isinstance(value, float) and not math.isfinite(value):
            raise ProtocolError(f"{self.key(key)} must be finite, got {_show(value)}")
        if integer and isinstance(value, float) and not value.is_integer():
            raise ProtocolError(f"{self.key(key)} must be a whole number, got {_show(value)}")
        # compared before any conversion: an int beyond a float's range compares exactly
        if minimum is not None and value < minimum:
            raise ProtocolError(f"{self.key(key)} must be >= {minimum:g}, got {_show(value)}")
        if above is not None and value <= above:
            raise ProtocolError(f"{self.key(key)} must be > {above:g}, got {_show(value)}")
        if value > maximum:
            raise ProtocolError(f"{self.key(key)} must be <= {maximum:g}, got {_show(value)}")
        return int(value) if integer else float(value)

    def choice(self, key: str, options: tuple[str, ...], default: Any = _MISSING) -> Any:
        """Read one of a few strings."""
        value = self.get(key, default)
        if not isinstance(value, str) or value not in options:
            raise ProtocolError(
                f"{self.key(key)} must be one of {', '.join(options)}, got {_show(value)}"
            )
        return value

    def boolean(self, key: str, default: Any = _MISSING) -> bool:
        """Read true or false."""
        value = self.get(key, default)
        if not isinstance(value, bool):
            raise ProtocolError(f"{self.key(key)} must be true or false, got {_show(value)}")
        return value

    def string(self, key: str, default: Any = _MISSING, *, max_length: int = _MAX_WORD) -> Any:
        """Read a string of at most ``max_length`` characters, without control characters."""
        value = self.get(key, default)
        if value is None:
            return None
        if not isinstance(value, str):
            raise ProtocolError(f"{self.key(key)} must be a string, got {_show(value)}")
        if len(value) > max_length:
            raise ProtocolError(
                f"{self.key(key)} must be at most {max_length} characters, got {len(value)}"
            )
        if max_length <= _MAX_WORD and not value.isprintable():
            raise ProtocolError(f"{self.key(key)} must be printable text, got {_show(value)}")
        return value

    def section(self, key: str) -> _Section:
        """Open a sub-table (an absent one reads as empty)."""
        return _Section(self.get(key, {}), f"{self.name}.{key}" if self.name else key)

    def done(self) -> None:
        """Refuse any key that was not read."""
        unknown = sorted(set(self.data) - self.used)
        if unknown:
            raise ProtocolError(
                f"unknown key {self.key(_key_text(unknown[0]))}; allowed in "
                f"{self._label(self.name)}: {', '.join(sorted(self.used))}"
            )


def _key_text(key: str) -> str:
    """Return a key for a message: plain keys as they are, others quoted and shortened."""
    return key if re.fullmatch(r"[A-Za-z0-9_-]{1,64}", key) else _show(key)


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
    target_sigma_rel : tuple of (str, float), or None
        Adaptive dwell: each step measures on, in chunks of whole periods,
        until ``sigma / |H|`` of each named output (in :data:`DWELL_OUTPUTS`)
        is at most its target; None (the default) is a fixed dwell.
    max_dwell_s : float or None
        Adaptive dwell: the longest measurement of a step [s] (at least the
        planned one); None with a fixed dwell.
    chunk_periods : int
        Adaptive dwell: whole periods added to a step's measurement at a time.
    """

    settle_cycles: float
    settle_min_s: float
    settle_auto: bool
    settle_decay: float
    measure_cycles: float
    measure_min_s: float
    ramp_s: float
    ramp_cycles: float
    target_sigma_rel: tuple[tuple[str, float], ...] | None = None
    max_dwell_s: float | None = None
    chunk_periods: int = 10

    def __post_init__(self) -> None:
        if (self.target_sigma_rel is None) != (self.max_dwell_s is None):
            raise ProtocolError("Timing: target_sigma_rel and max_dwell_s are set together")
        for name, value in self.target_sigma_rel or ():
            if name not in DWELL_OUTPUTS or not 0.0 < value < 1.0:
                raise ProtocolError(f"Timing: bad target_sigma_rel {name!r} = {value!r}")
        if not (isinstance(self.chunk_periods, int) and self.chunk_periods >= 1):
            raise ProtocolError(f"Timing: chunk_periods must be >= 1, got {self.chunk_periods!r}")

    @property
    def adaptive(self) -> bool:
        """True when each step's dwell adapts to its FRF's sigma (``target_sigma_rel`` set)."""
        return self.target_sigma_rel is not None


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
    max_agonist_tension_n : float or None
        Maximum agonist tension [N], where a rig knows it (the simulated rigs); None
        (absent from the protocol) gives ``max_tension_n``, the conservative choice.
        It is resolved when the record is made: ``dataclasses.replace`` of another
        field keeps the value, so set both to change both.
    """

    max_tension_n: float
    min_tension_n: float
    max_velocity_mps: float
    max_displacement_m: float
    max_agonist_tension_n: float | None = None

    def __post_init__(self) -> None:
        if self.max_agonist_tension_n is None:
            object.__setattr__(self, "max_agonist_tension_n", self.max_tension_n)

    @property
    def agonist_max_n(self) -> float:
        """Return the agonist's tension limit [N] (``max_agonist_tension_n``, always set)."""
        assert self.max_agonist_tension_n is not None
        return self.max_agonist_tension_n


@dataclass(frozen=True)
class RigSpec:
    """Which rig plays the sweep.

    Attributes
    ----------
    kind : {"sim", "lsl", "sim-elbow"}
        The simulated elbow JMS linearised at one angle, a real rig over Lab
        Streaming Layer, or the simulated nonlinear elbow, which moves between
        angles (``angles_deg``).
    name : str or None
        LSL stream name (``lsl`` only).
    specimen : str or None
        Specimen preset of the simulated rig (``sim`` only); None is its default.
    geometry : {"reference"} or None
        ``sim-elbow`` only: the reference geometry (None when ``geometry_seed`` is set).
    geometry_seed : int or None
        ``sim-elbow`` only: a hidden geometry drawn with this seed.
    """

    kind: Literal["sim", "lsl", "sim-elbow"]
    name: str | None
    specimen: str | None
    geometry: Literal["reference"] | None = None
    geometry_seed: int | None = None

    @property
    def moves(self) -> bool:
        """Whether the rig moves between angles (a protocol's ``angles_deg`` needs it)."""
        return self.kind in MOVING_RIGS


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
    angles_deg : tuple of float or None
        Joint angles [deg] to identify at, in order: the whole frequency list
        is played at each (the rig moves between them); None holds the rig's
        one operating point, as before.
    design : DesignSpec or None
        A ``[design]`` table: run a sequential design, not the sweep.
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
    angles_deg: tuple[float, ...] | None = None
    design: DesignSpec | None = None

    @property
    def mode(self) -> Literal["dedicated", "decoupled"]:
        """Return "dedicated" when alpha is 0, else "decoupled"."""
        return "dedicated" if self.alpha == 0.0 else "decoupled"

    @property
    def sha256(self) -> str:
        """Return the SHA-256 of the protocol text (hex)."""
        return hashlib.sha256(self.source_text.encode("utf-8")).hexdigest()


def highest_frequency_hz(sample_rate_hz: float) -> float:
    """Return the highest step frequency [Hz] whose harmonics up to the 5th stay below Nyquist."""
    return sample_rate_hz / (2.0 * HARMONICS)


def _frequencies(sec: _Section, sample_rate_hz: float) -> FrequencyGrid:
    spacing = sec.choice("spacing", ("log", "linear", "list"))
    top = highest_frequency_hz(sample_rate_hz)
    below = (
        f"below {top:g} Hz (sample_rate_hz / {2 * HARMONICS}, so that harmonics up to the "
        f"{HARMONICS}th stay below Nyquist)"
    )
    snap = sec.boolean("snap", True)
    if spacing == "list":
        raw = sec.get("values_hz")
        key = sec.key("values_hz")
        if not isinstance(raw, list) or not raw:
            raise ProtocolError(f"{key} must be a non-empty list of numbers")
        if len(raw) > _MAX_COUNT:
            raise ProtocolError(f"{key} must hold at most {_MAX_COUNT} frequencies, got {len(raw)}")
        values = []
        for i, v in enumerate(raw):
            if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v):
                raise ProtocolError(f"{key}[{i}] must be a number, got {_show(v)}")
            if not MIN_FREQUENCY_HZ <= v < top:
                raise ProtocolError(
                    f"{key}[{i}] must be >= {MIN_FREQUENCY_HZ:g} Hz and {below}, got {_show(v)}"
                )
            values.append(float(v))
        if len(set(values)) != len(values):
            raise ProtocolError(f"{key} repeats a frequency")
        sec.done()
        return FrequencyGrid("list", min(values), max(values), len(values), tuple(values), snap)
    start = sec.number("start_hz", minimum=MIN_FREQUENCY_HZ, maximum=top)
    stop = sec.number("stop_hz", above=start, maximum=top)
    if stop >= top:
        raise ProtocolError(f"{sec.key('stop_hz')} must be {below}")
    count = sec.number("count", minimum=2, maximum=_MAX_COUNT, integer=True)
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
            low, high = _NOMINAL_RANGE[PARAMETER_SPECS[name].unit]
            if PARAMETER_SPECS[name].strictly_positive:
                overrides[name] = sec.number(name, minimum=low, maximum=high)
            else:
                overrides[name] = sec.number(name, minimum=0.0, maximum=high)
    sec.done()
    try:
        return base.replace(**overrides)
    except ParameterError as exc:
        raise ProtocolError(f"[{sec.name}]: {exc}") from None


def _target(sec: _Section) -> tuple[tuple[str, float], ...] | None:
    """Read ``target_sigma_rel``: one number for every output, or a table of some outputs."""
    raw = sec.get("target_sigma_rel", None)
    if raw is None:
        return None
    key = sec.key("target_sigma_rel")
    if isinstance(raw, Mapping):
        if not raw:
            raise ProtocolError(f"{key} must name at least one of {', '.join(DWELL_OUTPUTS)}")
        unknown = sorted(set(raw) - set(DWELL_OUTPUTS))
        if unknown:
            raise ProtocolError(
                f"unknown output {_key_text(unknown[0])} in {key}; allowed: "
                f"{', '.join(DWELL_OUTPUTS)}"
            )
        items = [(name, raw[name], f"{key}.{name}") for name in DWELL_OUTPUTS if name in raw]
    else:
        items = [(name, raw, key) for name in DWELL_OUTPUTS]
    out = []
    for name, value, where in items:
        if isinstance(value, bool) or not isinstance(value, (int, float)):
            raise ProtocolError(
                f"{where} must be a number (or a table of outputs), got {_show(value)}"
            )
        if not (math.isfinite(value) and 0.0 < value < 1.0):
            raise ProtocolError(f"{where} must be > 0 and < 1, got {_show(value)}")
        out.append((name, float(value)))
    return tuple(out)


def _dwell(sec: _Section, grid: FrequencyGrid) -> dict[str, Any]:
    """Read the adaptive dwell's keys of ``[timing]`` (after the measurement window's)."""
    target = _target(sec)
    if target is None:
        for key in ("max_dwell_s", "chunk_periods"):
            if key in sec.data:
                raise ProtocolError(
                    f"{sec.key(key)} applies to an adaptive dwell only: set "
                    f"{sec.key('target_sigma_rel')} too, or remove it"
                )
        sec.used.update(("max_dwell_s", "chunk_periods"))  # named among the allowed keys
        return {}
    max_dwell = sec.get("max_dwell_s", None)
    if max_dwell is None:
        raise ProtocolError(f"{sec.key('target_sigma_rel')} needs {sec.key('max_dwell_s')}")
    max_dwell = sec.number("max_dwell_s", above=0.0, maximum=MAX_DWELL_S)
    chunk = sec.number("chunk_periods", 10, minimum=1, maximum=_MAX_CHUNK_PERIODS, integer=True)
    cycles = sec.data.get("measure_cycles", 10.0)
    lowest = float(np.min(grid.requested_hz()))
    planned = max(float(cycles) / lowest, float(sec.data.get("measure_min_s", 1.0)))
    if max_dwell < planned * (1.0 - 1e-9):
        raise ProtocolError(
            f"{sec.key('max_dwell_s')} must be >= the planned measuring time, {planned:.4g} s "
            f"(at {lowest:.4g} Hz), got {_show(max_dwell)}"
        )
    return {"target_sigma_rel": target, "max_dwell_s": max_dwell, "chunk_periods": chunk}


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
    if len(text) > MAX_PROTOCOL_BYTES:
        raise ProtocolError(f"{source}: longer than {MAX_PROTOCOL_BYTES} characters")
    try:
        data = tomllib.loads(text)
    except tomllib.TOMLDecodeError as exc:
        raise ProtocolError(f"{source}: not valid TOML: {' '.join(str(exc).split())}") from None
    except (ValueError, RecursionError) as exc:  # e.g. an integer of 5000 digits, deep nesting
        reason = "nested too deeply" if isinstance(exc, RecursionError) else str(exc)
        raise ProtocolError(f"{source}: not valid TOML: {' '.join(reason.split())}") from None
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
    "angles_deg",
    "design",
)
#: Upper bounds of forces [N], velocities [m/s] and displacements [m] (docs/protocols.md).
_MAX_FORCE_N = 1e4
_MAX_VELOCITY_MPS = 10.0
_MAX_DISPLACEMENT_M = 1.0


def _name(top: _Section) -> str:
    name = top.string("name", max_length=_MAX_WORD)
    if not re.fullmatch(NAME_PATTERN, name):
        raise ProtocolError(
            f"name must be a plain file name (letters, digits and ._- , not starting with "
            f"a dot or dash, at most 64 characters), got {_show(name)}"
        )
    return name


def _parse(data: dict[str, Any], text: str) -> Protocol:
    top = _Section(data, "")
    unknown = sorted(set(data) - set(_TOP_LEVEL_KEYS))
    if unknown:
        raise ProtocolError(
            f"unknown key {_key_text(unknown[0])}; allowed at top level: "
            f"{', '.join(_TOP_LEVEL_KEYS)}"
        )
    name = _name(top)
    description = top.string("description", "", max_length=_MAX_TEXT)
    sample_rate = top.number(
        "sample_rate_hz", minimum=MIN_SAMPLE_RATE_HZ, maximum=MAX_SAMPLE_RATE_HZ
    )
    mode = top.choice("mode", ("dedicated", "decoupled"), None) if "mode" in data else None
    alpha = top.number(
        "alpha", 0.0 if mode != "decoupled" else _MISSING, minimum=0.0, maximum=MAX_ALPHA
    )
    if mode == "dedicated" and alpha != 0.0:
        raise ProtocolError(f"alpha must be 0 in dedicated mode, got {alpha!r}")
    if mode == "decoupled" and alpha == 0.0:
        raise ProtocolError("alpha must be > 0 in decoupled mode")
    pretension = top.number("pretension_n", above=0.0, maximum=_MAX_FORCE_N)

    frequencies = _frequencies(top.section("frequencies"), sample_rate)

    sec = top.section("timing")
    timing = Timing(
        settle_cycles=sec.number("settle_cycles", 5.0, minimum=1.0, maximum=1000.0),
        settle_min_s=sec.number("settle_min_s", 0.5, minimum=0.0, maximum=600.0),
        settle_auto=sec.boolean("settle_auto", True),
        settle_decay=sec.number("settle_decay", 1e-3, minimum=1e-9, maximum=0.5),
        measure_cycles=sec.number("measure_cycles", 10.0, minimum=1.0, maximum=1000.0),
        measure_min_s=sec.number("measure_min_s", 1.0, minimum=0.0, maximum=600.0),
        ramp_s=sec.number("ramp_s", 0.1, minimum=0.0, maximum=60.0),
        ramp_cycles=sec.number("ramp_cycles", 1.0, minimum=1.0, maximum=100.0),
        **_dwell(sec, frequencies),
    )
    sec.done()

    sec = top.section("amplitude")
    amp_mode = sec.choice("mode", ("command", "tension"))
    if amp_mode == "command":
        amplitude = Amplitude(
            "command", sec.number("command_mps", above=0.0, maximum=_MAX_VELOCITY_MPS), None, None
        )
    else:
        amplitude = Amplitude(
            "tension",
            None,
            sec.number("tension_n", above=0.0, maximum=_MAX_FORCE_N),
            sec.number("max_command_mps", None, above=0.0, maximum=_MAX_VELOCITY_MPS),
        )
    sec.done()

    sec = top.section("limits")
    limits = Limits(
        max_tension_n=sec.number("max_tension_n", above=0.0, maximum=_MAX_FORCE_N),
        min_tension_n=sec.number("min_tension_n", above=0.0, maximum=_MAX_FORCE_N),
        max_velocity_mps=sec.number("max_velocity_mps", above=0.0, maximum=_MAX_VELOCITY_MPS),
        max_displacement_m=sec.number("max_displacement_m", above=0.0, maximum=_MAX_DISPLACEMENT_M),
        max_agonist_tension_n=sec.number(
            "max_agonist_tension_n", None, above=0.0, maximum=_MAX_FORCE_N
        ),
    )
    sec.done()
    if limits.min_tension_n >= limits.max_tension_n:
        raise ProtocolError("[limits].min_tension_n must be below max_tension_n")
    if limits.min_tension_n >= limits.agonist_max_n:
        raise ProtocolError(
            f"[limits].max_agonist_tension_n must be above min_tension_n "
            f"{limits.min_tension_n:g} N, got {limits.agonist_max_n:g}"
        )
    if not limits.min_tension_n < pretension < limits.max_tension_n:
        raise ProtocolError(
            f"pretension_n {pretension:g} N must lie between [limits].min_tension_n "
            f"{limits.min_tension_n:g} N and max_tension_n {limits.max_tension_n:g} N"
        )
    if not pretension < limits.agonist_max_n:  # the agonist at rest carries the pretension
        raise ProtocolError(
            f"[limits].max_agonist_tension_n {limits.agonist_max_n:g} N must be above "
            f"pretension_n {pretension:g} N"
        )

    rig = _rig(top.section("rig"))
    angles = _angles(top)
    if angles is not None and not rig.moves:
        raise ProtocolError(
            f"angles_deg needs a rig that moves between angles ([rig] kind = "
            f"{' or '.join(map(repr, MOVING_RIGS))}); the {rig.kind} rig holds one angle"
        )

    nominal = _nominal(top.section("nominal"))
    design = None
    if "design" in data:
        if angles is not None:
            raise ProtocolError(
                "[design] and angles_deg cannot be combined: a designed run plays at one "
                "operating point"
            )
        design = parse_design(
            top.section("design"),
            alpha=alpha,
            max_alpha=MAX_ALPHA,
            max_dwell_s=MAX_DWELL_S,
            adaptive=timing.adaptive,
        )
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
        angles_deg=angles,
        design=design,
    )


def _rig(sec: _Section) -> RigSpec:
    """Read ``[rig]``: the kind, and the keys of that kind only."""
    kind = sec.choice("kind", ("sim", "lsl", *MOVING_RIGS), "sim")
    geometry, geometry_seed = None, None
    if kind == "sim-elbow":
        geometry_seed = sec.number(
            "geometry_seed", None, minimum=0, maximum=2**63 - 1, integer=True
        )
        if geometry_seed is None:
            geometry = sec.choice("geometry", ("reference",), "reference")
        elif "geometry" in sec.data:
            raise ProtocolError(
                f"{sec.key('geometry')} and {sec.key('geometry_seed')} exclude each other: "
                "the reference geometry, or one drawn with the seed"
            )
    rig = RigSpec(
        kind,
        sec.string("name", None) if kind == "lsl" else None,
        sec.string("specimen", None) if kind == "sim" else None,
        geometry,
        geometry_seed,
    )
    sec.done()
    return rig


def _angles(top: _Section) -> tuple[float, ...] | None:
    """Read ``angles_deg``: 1 to MAX_ANGLES distinct finite angles within ANGLE_RANGE_DEG."""
    raw = top.get("angles_deg", None)
    if raw is None:
        return None
    low, high = ANGLE_RANGE_DEG
    if not isinstance(raw, list) or not raw:
        raise ProtocolError(
            f"angles_deg must be a non-empty list of angles [deg], got {_show(raw)}"
        )
    if len(raw) > MAX_ANGLES:
        raise ProtocolError(f"angles_deg must hold at most {MAX_ANGLES} angles, got {len(raw)}")
    out: list[float] = []
    for i, v in enumerate(raw):
        if isinstance(v, bool) or not isinstance(v, (int, float)):
            raise ProtocolError(f"angles_deg[{i}] must be a number [deg], got {_show(v)}")
        if isinstance(v, float) and not math.isfinite(v):
            raise ProtocolError(f"angles_deg[{i}] must be finite, got {_show(v)}")
        if not low <= v <= high:
            raise ProtocolError(
                f"angles_deg[{i}] must be from {low:g} to {high:g} deg, got {_show(v)}"
            )
        if float(v) in out:
            raise ProtocolError(f"angles_deg[{i}] repeats the angle {float(v):g} deg")
        near = [a for a in out if abs(a - float(v)) < ANGLE_RESOLUTION_DEG]
        if near:
            raise ProtocolError(
                f"angles_deg[{i}] = {_show(v)} is within {ANGLE_RESOLUTION_DEG:g} deg of "
                f"{near[0]!r}: the schedule cannot tell them apart; keep one of them"
            )  # (farther apart, their files' names FIT_<angle>deg.json differ too)
        out.append(float(v))
    return tuple(out)


def load_protocol(path: str | Path) -> Protocol:
    """Read and validate a protocol file.

    Parameters
    ----------
    path : str or Path
        A TOML protocol file (a regular file of at most :data:`MAX_PROTOCOL_BYTES`).

    Raises
    ------
    InputFileError
        If the file is missing, unreadable, not a regular file (a FIFO or a
        device is refused before it is read), too large, or not UTF-8.
    ProtocolError
        If its content is invalid.
    """
    path = Path(path)
    with open_regular(path, what="protocol") as fh:
        try:
            data = fh.read(MAX_PROTOCOL_BYTES + 1)
        except OSError as exc:
            raise InputFileError(f"cannot read protocol {str(path)!r}: {exc.strerror}") from None
    if len(data) > MAX_PROTOCOL_BYTES:
        raise InputFileError(
            f"cannot read protocol {str(path)!r}: larger than {MAX_PROTOCOL_BYTES} bytes"
        )
    try:
        text = data.decode("utf-8")
    except UnicodeDecodeError:
        raise InputFileError(f"cannot read protocol {str(path)!r}: not UTF-8 text") from None
    return parse_protocol(text, source=str(path))
