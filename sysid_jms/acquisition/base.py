"""The Rig interface (a small transport: ``play`` one step, ``close``) and the Recording record."""

from __future__ import annotations

from abc import ABC, abstractmethod
from dataclasses import dataclass, field
from types import TracebackType
from typing import Any, Literal

import numpy as np
from numpy.typing import NDArray

from ..excitation import Limits, StepSequence

__all__ = ["CHANNELS", "CHANNEL_UNITS", "Recording", "Rig", "first_violation"]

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


def first_violation(
    limits: Limits,
    *,
    tension_n: NDArray[np.float64],
    command_mps: NDArray[np.float64],
    displacement_m: NDArray[np.float64],
    alpha: float,
) -> tuple[int, str] | None:
    """Find the first sample that breaks a safety limit.

    Parameters
    ----------
    limits : Limits
        The protocol's limits.
    tension_n : ndarray
        Measured tension [N].
    command_mps, displacement_m : ndarray
        Antagonist velocity command [m/s] and displacement [m]; the agonist's
        are alpha times these.
    alpha : float
        Decoupling gain.

    Returns
    -------
    (int, str) or None
        The sample index and a reason naming the limit, or None.
    """
    gain = max(1.0, abs(alpha))
    checks = [
        (
            tension_n > limits.max_tension_n,
            "tension {:.4g} N above max_tension_n {:g} N",
            tension_n,
            limits.max_tension_n,
        ),
        (
            tension_n < limits.min_tension_n,
            "tension {:.4g} N below the slack margin min_tension_n {:g} N",
            tension_n,
            limits.min_tension_n,
        ),
        (
            gain * np.abs(command_mps) > limits.max_velocity_mps,
            "actuator velocity {:.4g} m/s above max_velocity_mps {:g} m/s",
            gain * np.abs(command_mps),
            limits.max_velocity_mps,
        ),
        (
            gain * np.abs(displacement_m) > limits.max_displacement_m,
            "actuator displacement {:.4g} m above max_displacement_m {:g} m",
            gain * np.abs(displacement_m),
            limits.max_displacement_m,
        ),
    ]
    best: tuple[int, str] | None = None
    for mask, template, values, limit in checks:
        hits = np.flatnonzero(mask)
        if hits.size and (best is None or hits[0] < best[0]):
            best = (int(hits[0]), template.format(float(values[hits[0]]), limit))
    return best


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

    @abstractmethod
    def play(self, sequence: StepSequence, index: int) -> Recording:
        """Play step ``index`` of ``sequence`` and return what was recorded.

        A rig must check the protocol's limits while playing; on a violation it
        ramps the command to zero and returns a Recording with ``abort_reason``.
        """

    @abstractmethod
    def describe(self) -> dict[str, Any]:
        """Return a plain-JSON description of the rig for the archive."""

    def close(self) -> None:  # noqa: B027 - a no-op default is the point
        """Release the rig's resources."""
