"""The Rig interface (a small transport: ``play`` one step, ``close``) and the Recording record."""

from __future__ import annotations

from abc import ABC, abstractmethod
from dataclasses import dataclass, field
from types import TracebackType
from typing import Any, Literal

import numpy as np
from numpy.typing import NDArray

from ..excitation import StepSequence

__all__ = ["CHANNELS", "CHANNEL_UNITS", "Recording", "Rig"]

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
    abort_kind : {"limit", "fault"} or None
        Why the step was stopped: a safety limit was reached, or the rig's
        stream misbehaved (see :class:`~sysid_jms.exceptions.RigFault`).
    extra : dict
        Rig statistics of the step (plain numbers), e.g. an LSL rig's timing.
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

    def __post_init__(self) -> None:
        if (self.abort_reason is None) != (self.abort_kind is None):
            raise ValueError("Recording.abort_reason and abort_kind are set together")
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


class Rig(ABC):
    """A rig that plays the steps of a sweep and records them.

    Use it as a context manager; ``close`` releases the hardware (or the
    stream). Implementations: :class:`~sysid_jms.acquisition.SimulatedRig`.
    """

    #: Short name of the rig kind, e.g. ``"sim"``.
    kind: str = "rig"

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
    def play(self, sequence: StepSequence, index: int) -> Recording:
        """Play step ``index`` of ``sequence`` and return what was recorded.

        A rig checks every sample against the protocol's limits with a
        :class:`~sysid_jms.acquisition.safety.SampleGuard`; when the guard stops
        the step (a limit, or a fault of the rig's stream), the rig ramps the
        command to zero and returns a Recording with ``abort_reason`` and
        ``abort_kind``.
        """

    @abstractmethod
    def describe(self) -> dict[str, Any]:
        """Return a plain-JSON description of the rig for the archive."""

    def close(self) -> None:  # noqa: B027 - a no-op default is the point
        """Release the rig's resources."""
