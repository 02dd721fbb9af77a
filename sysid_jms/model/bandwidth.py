"""The paper's headline claim in numbers: tension-control bandwidth and coupling to position.

The paper (Fig. 6) judges a decoupling gain by how closely the applied
tension follows that of "the ideal velocity source connected to a stiffness
alone": ``s F_A / U_F`` flat at its static value ``k_0 = lim_{s->0} |s F_A/U_F|``
(at the ideal gain the elbow does not move at DC, and ``k_0`` is the
antagonist tendon in series with the load cell, ``k_ant k_lc / (k_ant + k_lc)``;
in dedicated control the yielding elbow makes it smaller). So

- the **bandwidth** is the highest frequency up to which
  ``|s F_A / U_F| / k_0`` stays within +-3 dB, searched from 1 Hz up to
  ``max_hz`` (0 when it is already outside at 1 Hz);
- the **largest deviation** is the largest ``|20 log10(|s F_A/U_F| / k_0)|``
  over 1-40 Hz;
- the **coupling** to joint position (Fig. 7) is ``|s X_EL / U_F|`` at 1 Hz:
  metres of joint (antagonist insertion) motion per metre of actuator motion.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from .parameters import Parameters
from .response import frequency_response

__all__ = ["ControlMetrics", "control_metrics", "deviation_db", "static_stiffness"]

_BAND_DB = 3.0
_STATIC_HZ = 1e-4  # far below every pole and zero: the static limit to 1e-8 relative


@dataclass(frozen=True)
class ControlMetrics:
    """How well tension control works at one decoupling gain (see the module docstring).

    Attributes
    ----------
    alpha : float
    bandwidth_hz : float
        +-3 dB tension-control bandwidth [Hz]; ``inf`` when it holds up to the
        highest frequency examined (``max_hz``), 0 when not even at 1 Hz.
    max_deviation_db : float
        Largest deviation from the ideal stiffness response over 1-40 Hz [dB].
    static_stiffness : float
        ``k_0`` [N/m].
    coupling_1hz : float
        ``|s X_EL / U_F|`` at 1 Hz [m/m].
    max_hz : float
        Highest frequency examined [Hz].
    """

    alpha: float
    bandwidth_hz: float
    max_deviation_db: float
    static_stiffness: float
    coupling_1hz: float
    max_hz: float


def static_stiffness(p: Parameters, alpha: float) -> float:
    """Return ``k_0 = lim_{s->0} |s F_A / U_F|`` [N/m], the level of the ideal response."""
    f = _STATIC_HZ
    applied = frequency_response(p, np.array([f]), alpha=alpha).applied[0]
    return float(abs(2j * np.pi * f * applied))


def deviation_db(p: Parameters, frequency_hz: np.ndarray, alpha: float) -> np.ndarray:
    """Return ``20 log10(|s F_A/U_F| / k_0)`` at each frequency [dB]."""
    f = np.asarray(frequency_hz, dtype=float)
    applied = frequency_response(p, f, alpha=alpha).applied
    return 20 * np.log10(np.abs(2j * np.pi * f * applied) / static_stiffness(p, alpha))


def control_metrics(
    p: Parameters,
    alpha: float,
    *,
    low_hz: float = 1.0,
    high_hz: float = 40.0,
    max_hz: float = 200.0,
) -> ControlMetrics:
    """Return the bandwidth, largest deviation and coupling at one gain.

    Parameters
    ----------
    p : Parameters
    alpha : float
        Decoupling gain (0: dedicated control).
    low_hz, high_hz : float, optional
        Band of the largest deviation [Hz].
    max_hz : float, optional
        Highest frequency searched for the bandwidth [Hz].
    """
    f = np.geomspace(low_hz, max_hz, 2000)
    dev = deviation_db(p, f, alpha)
    outside = np.flatnonzero(np.abs(dev) > _BAND_DB)
    if outside.size == 0:
        bandwidth = np.inf
    elif outside[0] == 0:
        bandwidth = 0.0
    else:
        i = int(outside[0])  # interpolate the crossing in log frequency
        d0, d1 = abs(dev[i - 1]), abs(dev[i])
        t = (_BAND_DB - d0) / (d1 - d0) if d1 != d0 else 0.0
        bandwidth = float(np.exp(np.log(f[i - 1]) + t * (np.log(f[i]) - np.log(f[i - 1]))))
    band = f <= high_hz
    position = frequency_response(p, np.array([low_hz]), alpha=alpha).position[0]
    return ControlMetrics(
        alpha=float(alpha),
        bandwidth_hz=bandwidth,
        max_deviation_db=float(np.max(np.abs(dev[band]))),
        static_stiffness=static_stiffness(p, alpha),
        coupling_1hz=float(abs(2j * np.pi * low_hz * position)),
        max_hz=max_hz,
    )
