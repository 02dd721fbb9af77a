"""The Rig interface (a small transport: ``play`` one step, ``close``) and the Recording record."""

from __future__ import annotations

from abc import ABC, abstractmethod
from collections.abc import Callable
from dataclasses import dataclass, field
from types import TracebackType
from typing import Any, Literal

import numpy as np
from numpy.typing import NDArray

from ..excitation import Step, StepSequence

__all__ = ["CHANNELS", "CHANNEL_UNITS", "DwellCallback", "Recording", "Rig"]

#: Recorded channels, in archive order, with their units.
CHANNEL_UNITS: dict[str, str] = {
    "time_s": "s",
    "command_mps": "m/s",
    "agonist_command_mps": "m/s",
    "tension_n": "N",
    "position_m": "m",
}
CHANNELS: tuple[str, ...] = tuple(CHANNEL_UNITS)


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

    def __post_init__(self) -> None:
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
        """

    @abstractmethod
    def describe(self) -> dict[str, Any]:
        """Return a plain-JSON description of the rig for the archive."""

    def close(self) -> None:  # noqa: B027 - a no-op default is the point
        """Release the rig's resources."""
