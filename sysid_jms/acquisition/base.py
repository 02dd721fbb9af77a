"""The Rig interface (a small transport: ``play`` one step, ``close``) and the Recording record."""

from __future__ import annotations

import dataclasses
import math
from abc import ABC, abstractmethod
from collections.abc import Callable, Mapping
from dataclasses import dataclass, field
from types import TracebackType
from typing import Any, Literal

import numpy as np
from numpy.typing import NDArray

from ..excitation import Step, StepSequence

__all__ = ["CHANNELS", "CHANNEL_UNITS", "HOLD_REQUIRED", "DwellCallback", "Recording", "Rig"]

#: Recorded channels, in archive order, with their units.
CHANNEL_UNITS: dict[str, str] = {
    "time_s": "s",
    "command_mps": "m/s",
    "agonist_command_mps": "m/s",
    "tension_n": "N",
    "position_m": "m",
}
CHANNELS: tuple[str, ...] = tuple(CHANNEL_UNITS)
#: What a rig's hold record (:attr:`Recording.hold`) names at least: the joint angle held
#: [deg] and the measured moment-arm ratio r_ag / r_ant there.
HOLD_REQUIRED = ("angle_deg", "rho")


def _plain_hold(hold: Any) -> dict[str, float | str]:
    """Return a hold record (a mapping or a dataclass) as plain scalars: numbers and text.

    Fields that are not scalars (arrays, nested records) are left out: the
    archive keeps a step's plain attributes only.
    """
    items = dataclasses.asdict(hold) if dataclasses.is_dataclass(hold) else hold
    if not isinstance(items, Mapping):
        raise ValueError(f"Recording.hold must be a mapping or a dataclass, got {type(hold)}")
    out: dict[str, float | str] = {}
    for key, value in items.items():
        if not isinstance(key, str) or not key.isidentifier():
            raise ValueError(f"Recording.hold: a key must be a name, got {key!r}")
        if isinstance(value, (bool, np.bool_)):
            out[key] = float(value)
        elif isinstance(value, (int, float, np.integer, np.floating)):
            out[key] = float(value)
        elif isinstance(value, str) and len(value) <= 256:
            out[key] = value
    for key in HOLD_REQUIRED:
        value = out.get(key)
        if not (isinstance(value, float) and math.isfinite(value)):
            raise ValueError(f"Recording.hold must give a finite {key!r}, got {value!r}")
    if not out["rho"] > 0:
        raise ValueError(f"Recording.hold: rho must be > 0, got {out['rho']!r}")
    return out


@dataclass(frozen=True)
class Recording:
    """What a rig recorded while playing one step.

    Attributes
    ----------
    step : int
        Index of the step played.
    sample_rate_hz : float
        Nominal sample rate [Hz].
    time_s : ndarray
        Sample times since the start of the sweep [s].
    command_mps : ndarray
        Antagonist velocity command U_F as sent [m/s].
    agonist_command_mps : ndarray
        Agonist velocity command alpha U_F as sent [m/s].
    tension_n : ndarray
        Measured antagonist tension F_M, pretension included [N].
    position_m : ndarray
        Joint position X_EL about the operating point [m].
    flags : tuple of str
        Conditions seen during the step, e.g. ``"slack"``, ``"clipped"``.
    abort_reason : str or None
        Set when the step was stopped for safety; the arrays then hold the
        samples up to the stop and the ramp to zero after it.
    abort_index : int or None
        Index of the first sample past the limit, or of the fault.
    extra : dict
        Rig statistics of the step (plain numbers), e.g. an LSL rig's timing.
    abort_kind : {"limit", "fault"} or None
        Why the step was stopped: a safety limit was reached, or the rig's
        stream misbehaved (see :class:`~sysid_jms.exceptions.RigFault`).
    extended_periods : int
        Whole periods an adaptive dwell added to the step's measurement
        (:func:`~sysid_jms.excitation.extend_step` of the sequence played gives
        the step as it was played; 0: as planned).
    hold : mapping or None
        A rig that moves between angles: what it measured at the angle it held
        for the step, as plain scalars (a dataclass such as the elbow rig's
        ``AngleHold`` is taken field by field; fields that are not numbers or
        text are left out): at least ``angle_deg`` [deg] and ``rho`` (the
        moment-arm ratio r_ag / r_ant), usually also ``rho_sigma``,
        ``r_ant_m``, ``r_ag_m``, ``r_ant_sigma_m``. None for a rig at one
        operating point.
    """

    step: int
    sample_rate_hz: float
    time_s: NDArray[np.float64]
    command_mps: NDArray[np.float64]
    agonist_command_mps: NDArray[np.float64]
    tension_n: NDArray[np.float64]
    position_m: NDArray[np.float64]
    flags: tuple[str, ...] = ()
    abort_reason: str | None = None
    abort_index: int | None = None
    extra: dict[str, Any] = field(default_factory=dict)
    abort_kind: Literal["limit", "fault"] | None = None
    extended_periods: int = 0
    hold: Mapping[str, float | str] | None = None

    def __post_init__(self) -> None:
        if self.hold is not None:
            object.__setattr__(self, "hold", _plain_hold(self.hold))
        if (self.abort_reason is None) != (self.abort_kind is None):
            raise ValueError("Recording.abort_reason and abort_kind are set together")
        if not (isinstance(self.extended_periods, int) and self.extended_periods >= 0):
            raise ValueError(
                f"Recording.extended_periods must be >= 0, got {self.extended_periods}"
            )
        n = self.time_s.shape
        if len(n) != 1:
            raise ValueError(f"Recording.time_s must be 1-D, got shape {n}")
        for name in CHANNELS[1:]:
            if getattr(self, name).shape != n:
                raise ValueError(
                    f"Recording.{name} has shape {getattr(self, name).shape}, expected {n}"
                )

    @property
    def n_samples(self) -> int:
        """Number of samples."""
        return int(self.time_s.shape[0])

    def channels(self) -> dict[str, NDArray[np.float64]]:
        """Return the channels by name, in :data:`CHANNELS` order."""
        return {name: getattr(self, name) for name in CHANNELS}


#: An adaptive dwell's question to the sweep, each time a step's measurement window has been
#: measured to its (current) end: ``dwell(step, recording) -> periods``, with the step as it
#: stands (its ``n_measure`` includes what was added so far) and its samples from the
#: step's start to the end of the window. It returns the whole periods to measure on (0:
#: ramp down now).
DwellCallback = Callable[[Step, Recording], int]


class Rig(ABC):
    """A rig that plays the steps of a sweep and records them.

    Use it as a context manager; ``close`` releases the hardware (or the
    stream). Implementations: :class:`~sysid_jms.acquisition.SimulatedRig`,
    :class:`~sysid_jms.acquisition.lsl.LslRig`.
    """

    #: Short name of the rig kind, e.g. ``"sim"``.
    kind: str = "rig"
    #: Whether :meth:`play` can extend a step's measurement (an adaptive dwell).
    extends: bool = False
    #: Whether the rig moves between joint angles: it plays a step whose ``angle_deg``
    #: differs from the angle it holds by moving there first (inside :meth:`play`), and
    #: gives each step's :attr:`Recording.hold`. A protocol's ``angles_deg`` needs it.
    moves: bool = False

    def __enter__(self) -> Rig:
        return self

    def __exit__(
        self,
        exc_type: type[BaseException] | None,
        exc: BaseException | None,
        tb: TracebackType | None,
    ) -> None:
        self.close()

    def start(self, sequence: StepSequence) -> None:  # noqa: B027 - nothing to do by default
        """Get ready to play ``sequence`` (open streams, check the rig); before any archive.

        Raises
        ------
        RigError
            If the rig cannot play it; nothing has been commanded.
        """

    @abstractmethod
    def play(
        self, sequence: StepSequence, index: int, *, dwell: DwellCallback | None = None
    ) -> Recording:
        """Play step ``index`` of ``sequence`` and return what was recorded.

        A rig checks every sample against the protocol's limits with a
        :class:`~sysid_jms.acquisition.safety.SampleGuard`; when the guard stops
        the step (a limit, or a fault of the rig's stream), the rig ramps the
        command to zero and returns a Recording with ``abort_reason`` and
        ``abort_kind``.

        With ``dwell`` (a rig whose :attr:`extends` is true), each time the
        measurement window has been measured to its end, before the ramp down,
        the rig calls ``dwell(step, recording)`` and measures on for the
        whole periods it returns (:func:`~sysid_jms.excitation.extend_step`,
        phase-continuous), every sample checked by the guard as a planned one;
        at 0 it ramps down as planned. A rig cuts each request to what the
        protocol's ``max_dwell_s`` allows (:func:`~sysid_jms.excitation.dwell_periods`),
        whatever ``dwell`` returns. A live rig, which cannot wait for an
        answer, may measure on past what was answered when an answer comes too
        late to end the window where it was asked (never past ``max_dwell_s``;
        :mod:`~sysid_jms.acquisition.live_dwell`). The Recording's
        ``extended_periods`` says how many periods were added. A rig whose
        :attr:`extends` is false
        raises :class:`~sysid_jms.exceptions.RigError` for a ``dwell``, before
        it sends anything.

        Raises
        ------
        StepRefused
            If the rig refuses the step before playing any of it (a rig that
            moves, when the move or the angle would break a limit); the sweep
            records it in ``/abort``, with no samples.
        """

    @abstractmethod
    def describe(self) -> dict[str, Any]:
        """Return a plain-JSON description of the rig for the archive."""

    def close(self) -> None:  # noqa: B027 - a no-op default is the point
        """Release the rig's resources."""
