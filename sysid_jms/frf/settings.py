"""Settings of the FRF estimator (one frozen record, validated on construction)."""

from __future__ import annotations

from dataclasses import dataclass

__all__ = ["EstimatorSettings"]


@dataclass(frozen=True)
class EstimatorSettings:
    """Settings of the FRF estimator.

    Attributes
    ----------
    harmonics : int
        Highest harmonic in the regression (THD uses 2..min(5, harmonics)).
    drift_order : int
        Order of the polynomial drift in the regression: 1 for DC and a linear
        drift; 3 (default) also takes a drift's curvature, which least squares
        over a rectangular window would otherwise leak into the fundamental of
        long, low-frequency steps.
    segment_min_s : float
        Minimum duration of a steady-state test segment [s] (at least 1 period).
    max_segments, min_segments : int
        Number of test segments per step; with fewer than ``min_segments`` the
        whole planned window is used without testing.
    noise_bins : int
        Spectral bins of the residual, nearest the excitation frequency, that
        estimate the noise level.
    false_alarm : float
        False-alarm probability of each steady-state comparison, per output
        (1e-4: a nested difference of about 3 sigma); the ``unsettled`` flag
        takes a hundred times stronger evidence (flagging a steady step costs
        the whole point).
    distortion_false_alarm : float
        False-alarm probability of the test for harmonic content above the
        noise (the ``distorted`` flag).
    slack_threshold_n : float
        Tension below this [N] flags ``slack``.
    """

    harmonics: int = 5
    drift_order: int = 3
    segment_min_s: float = 0.1
    max_segments: int = 16
    min_segments: int = 4
    noise_bins: int = 256
    false_alarm: float = 1e-4
    distortion_false_alarm: float = 1e-3
    slack_threshold_n: float = 0.5

    def __post_init__(self) -> None:
        if not (1 <= self.harmonics <= 20 and self.min_segments >= 2 and self.noise_bins >= 8):
            raise ValueError(
                "EstimatorSettings: harmonics 1..20, min_segments >= 2, noise_bins >= 8"
            )
        if self.drift_order not in (1, 2, 3):
            raise ValueError("EstimatorSettings: drift_order 1, 2 or 3")
        if not (0 < self.distortion_false_alarm < 0.5):
            raise ValueError("EstimatorSettings: 0 < distortion_false_alarm < 0.5")
        if not (self.max_segments >= self.min_segments and 0 < self.false_alarm < 0.5):
            raise ValueError(
                "EstimatorSettings: max_segments >= min_segments, 0 < false_alarm < 0.5"
            )
