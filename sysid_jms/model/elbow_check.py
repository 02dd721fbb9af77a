"""The honest check of a gain schedule: position disturbance during a physiological motion.

A minimum-jerk flexion (30 -> 120 deg in 2 s, then back in 2 s) is produced by actuator
trajectories that follow the elbow's operating points quasi-statically at constant
antagonist tension. A tension-control test signal is superimposed: an antagonist velocity
multisine, with the agonist moving ``alpha(theta)`` times it (``theta`` the planned angle,
what a controller schedules on). The position disturbance is the joint angle with the
test signal minus the angle without it, both from the nonlinear simulation
(:mod:`sysid_jms.model.elbow_sim`, integrated together so that the difference shares the
steps). See docs/elbow.md.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Sequence
from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from ..exceptions import ParameterError
from .elbow import REFERENCE_PRETENSION_N, ElbowGeometry, ideal_alpha_physical
from .elbow_sim import QuasiStatic, minimum_jerk, simulate_batch

__all__ = [
    "Motion",
    "MotionDisturbance",
    "best_fixed_alpha",
    "ideal_schedule",
    "motion_disturbance",
    "motion_disturbances",
]


@dataclass(frozen=True)
class Motion:
    """A physiological flexion and return, and the tension-control test signal on top of it.

    Attributes
    ----------
    start_deg, stop_deg : float
        The motion goes start -> stop, then back to start [deg].
    duration_s : float
        Duration of each way (minimum jerk) [s].
    hold_s : float
        Rest at the start, between the ways and at the end [s].
    pretension_n : float
        Antagonist tension held along the motion [N].
    test_frequencies_hz : tuple of float
        Frequencies of the antagonist velocity multisine [Hz] (within the tension band).
    test_amplitude_mps : float
        Velocity amplitude of each of its sines [m/s].
    sample_rate_hz : float
        Rate at which the disturbance is sampled [Hz].
    """

    start_deg: float = 30.0
    stop_deg: float = 120.0
    duration_s: float = 2.0
    hold_s: float = 0.25
    pretension_n: float = REFERENCE_PRETENSION_N
    test_frequencies_hz: tuple[float, ...] = (3.0, 7.0)
    test_amplitude_mps: float = 0.005
    sample_rate_hz: float = 1000.0

    def __post_init__(self) -> None:
        if not (self.duration_s > 0 and self.hold_s >= 0 and self.sample_rate_hz > 0):
            raise ParameterError("Motion: duration_s and sample_rate_hz must be > 0, hold_s >= 0")
        if not (self.test_amplitude_mps >= 0 and self.pretension_n > 0):
            raise ParameterError("Motion: test_amplitude_mps must be >= 0, pretension_n > 0")
        freqs = tuple(float(f) for f in self.test_frequencies_hz)
        if not freqs or not all(0 < f < self.sample_rate_hz / 2 for f in freqs):
            raise ParameterError("Motion: test frequencies must lie in (0, sample_rate_hz / 2)")
        object.__setattr__(self, "test_frequencies_hz", freqs)

    @property
    def total_s(self) -> float:
        """Duration of the whole motion [s]."""
        return 2 * self.duration_s + 3 * self.hold_s

    def angle(self, t_s: NDArray[np.float64]) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
        """Return the planned angle [rad] and its rate [rad/s] at times ``t_s``."""
        a, b = math.radians(self.start_deg), math.radians(self.stop_deg)
        out, out_rate = minimum_jerk(t_s - self.hold_s, a, b, self.duration_s)
        back_t0 = 2 * self.hold_s + self.duration_s
        back, back_rate = minimum_jerk(t_s - back_t0, 0.0, a - b, self.duration_s)
        return out + back, out_rate + back_rate

    def test_velocity(self, t_s: NDArray[np.float64]) -> NDArray[np.float64]:
        """Return the antagonist test command [m/s]: a sum of sines, each starting at rest."""
        t = np.asarray(t_s, dtype=float)
        return self.test_amplitude_mps * sum(
            np.sin(2 * np.pi * f * t) for f in self.test_frequencies_hz
        )


@dataclass(frozen=True)
class MotionDisturbance:
    """The position disturbance a test signal causes during a motion.

    Attributes
    ----------
    rms_deg, peak_deg : float
        RMS and largest absolute disturbance over the motion [deg].
    t_s : ndarray
        Sample times [s].
    angle_deg : ndarray
        The elbow's angle without the test signal [deg].
    disturbance_deg : ndarray
        Angle with the test signal minus the angle without [deg].
    tension_rms_n : float
        RMS of the test signal's effect on the measured tension [N] (what it controls).
    alpha : ndarray
        The physical gain applied at each sample.
    """

    rms_deg: float
    peak_deg: float
    t_s: NDArray[np.float64]
    angle_deg: NDArray[np.float64]
    disturbance_deg: NDArray[np.float64]
    tension_rms_n: float
    alpha: NDArray[np.float64]


#: A physical decoupling gain: a number, or a (vectorised) function of the angle [rad].
Gain = float | Callable[[NDArray[np.float64]], NDArray[np.float64]]
#: Step of the central difference that gives a schedule's slope d alpha / d theta [rad].
_SLOPE_STEP_RAD = 1e-5
#: Relative tolerance of the nonlinear runs of the check.
RTOL = 1e-5


def _gain_at(gain: Gain, theta: float) -> tuple[float, float]:
    """Return a gain and its slope by the angle at ``theta``."""
    if not callable(gain):
        return float(gain), 0.0
    h = _SLOPE_STEP_RAD
    values = np.asarray(gain(np.array([theta - h, theta, theta + h])), dtype=float).ravel()
    return float(values[1]), float(values[2] - values[0]) / (2 * h)


def _jerk(t: float, duration: float) -> tuple[float, float]:
    """Minimum-jerk shape (0 -> 1) and its rate at time ``t`` of a move of ``duration``."""
    s = min(max(t / duration, 0.0), 1.0)
    return s**3 * (10 - 15 * s + 6 * s * s), 30 * s * s * (1 - s) ** 2 / duration


class _Inputs:
    """All copies' commands at a time: the motion, plus (antagonist scale, agonist gain) x test.

    The agonist's test displacement is the gain times the antagonist's (paper eq. 5,
    ``x_AG = alpha x_ANT``, with the schedule's alpha at the planned angle); its velocity
    follows by the chain rule.
    """

    def __init__(
        self, geom: ElbowGeometry, motion: Motion, copies: Sequence[tuple[float, Gain]]
    ) -> None:
        self.motion = motion
        self.copies = list(copies)
        self.hold = QuasiStatic(geom, motion.pretension_n, self._angle)
        self.omega = 2 * np.pi * np.array(motion.test_frequencies_hz)

    def _angle(self, t: float) -> tuple[float, float]:
        m = self.motion
        a, b = math.radians(m.start_deg), math.radians(m.stop_deg)
        s1, r1 = _jerk(t - m.hold_s, m.duration_s)
        s2, r2 = _jerk(t - 2 * m.hold_s - m.duration_s, m.duration_s)
        return a + (b - a) * (s1 - s2), (b - a) * (r1 - r2)

    def __call__(self, t: float) -> NDArray[np.float64]:
        theta, rate = self._angle(t)
        x_ant, dx_ant, x_ag, dx_ag = self.hold.hold(theta)
        v_ant, v_ag = dx_ant * rate, dx_ag * rate
        amp = self.motion.test_amplitude_mps
        if t > 0:
            x_test = float(np.sum(amp / self.omega * (1 - np.cos(self.omega * t))))
            u = float(np.sum(amp * np.sin(self.omega * t)))
        else:
            x_test = u = 0.0
        out = np.empty((4, len(self.copies)))
        for j, (on_ant, gain) in enumerate(self.copies):
            alpha, slope = _gain_at(gain, theta) if gain is not None else (0.0, 0.0)
            out[:, j] = (
                x_ant + on_ant * x_test,
                v_ant + on_ant * u,
                x_ag + alpha * x_test,
                v_ag + alpha * u + slope * rate * x_test,
            )
        return out


def _run(
    geom: ElbowGeometry, motion: Motion, copies: Sequence[tuple[float, Gain]]
) -> tuple[NDArray[np.float64], list[dict], list[NDArray[np.float64]]]:
    t = np.arange(0.0, motion.total_s, 1.0 / motion.sample_rate_hz)
    runs = simulate_batch(geom, t, _Inputs(geom, motion, copies), rtol=RTOL)
    theta, _ = motion.angle(t)
    alphas = [
        np.asarray(g(theta), float) if callable(g) else np.full_like(t, float(g)) for _, g in copies
    ]
    return t, runs, alphas


def _record(
    t: NDArray[np.float64], base: dict, test: dict, alpha: NDArray[np.float64]
) -> MotionDisturbance:
    d = np.degrees(test["theta_rad"] - base["theta_rad"])
    dt = test["tension_measured_n"] - base["tension_measured_n"]
    return MotionDisturbance(
        rms_deg=float(np.sqrt(np.mean(d**2))),
        peak_deg=float(np.abs(d).max()),
        t_s=t,
        angle_deg=np.degrees(base["theta_rad"]),
        disturbance_deg=d,
        tension_rms_n=float(np.sqrt(np.mean((dt - dt.mean()) ** 2))),
        alpha=alpha,
    )


def motion_disturbances(
    geom: ElbowGeometry, gains: Sequence[Gain], motion: Motion | None = None
) -> list[MotionDisturbance]:
    """Return the position disturbance of the test signal for each gain, from one run.

    All gains and the run without the test signal are integrated together (see
    :func:`motion_disturbance`), so their comparison shares the integrator's steps.
    """
    motion = motion or Motion()
    t, runs, alphas = _run(geom, motion, [(0.0, 0.0), *((1.0, g) for g in gains)])
    return [_record(t, runs[0], run, a) for run, a in zip(runs[1:], alphas[1:], strict=True)]


def motion_disturbance(
    geom: ElbowGeometry, alpha_of_theta: Gain, motion: Motion | None = None
) -> MotionDisturbance:
    """Return the position disturbance of the test signal with gain ``alpha_of_theta``.

    Parameters
    ----------
    geom : ElbowGeometry
        The true elbow.
    alpha_of_theta : callable or float
        The physical decoupling gain as a function of the angle [rad] (vectorised), e.g.
        a schedule's interpolant; a number is a fixed gain.
    motion : Motion, optional
        The motion and the test signal (default :class:`Motion`).

    Returns
    -------
    MotionDisturbance

    Raises
    ------
    ParameterError
        If the motion leaves the range of motion or the simulation fails.
    """
    return motion_disturbances(geom, [alpha_of_theta], motion)[0]


def ideal_schedule(
    geom: ElbowGeometry, pretension_n: float = REFERENCE_PRETENSION_N
) -> Callable[[NDArray[np.float64]], NDArray[np.float64]]:
    """Return the true ideal gain alpha_phys*(theta) [theta in rad] as a vectorised function.

    A cubic spline through :func:`~sysid_jms.model.elbow.ideal_alpha_physical` at 1-deg
    steps over the range of motion (exact to ~1e-7 in between), extrapolated beyond it.
    """
    import scipy.interpolate

    angles = np.arange(geom.range_deg[0], geom.range_deg[1] + 0.5, 1.0)
    angles[-1] = min(angles[-1], geom.range_deg[1])
    values = [ideal_alpha_physical(geom, a, pretension_n) for a in angles]
    spline = scipy.interpolate.CubicSpline(np.radians(angles), values, extrapolate=True)
    return lambda theta: spline(np.asarray(theta, dtype=float))


def best_fixed_alpha(
    geom: ElbowGeometry,
    motion: Motion | None = None,
    *,
    bounds: tuple[float, float] | None = None,
) -> tuple[float, MotionDisturbance]:
    """Return the fixed gain that minimises the RMS disturbance over the motion, and its record.

    The disturbance is linear in the (small) test signal, so it is the antagonist's part
    plus alpha times the agonist's: both come from one nonlinear run (three copies: none,
    antagonist only, agonist only at gain 1), and a bounded scalar search minimises the
    RMS of their sum. The record is then a full nonlinear run at the gain found.

    Parameters
    ----------
    geom : ElbowGeometry
    motion : Motion, optional
    bounds : tuple of float, optional
        Search interval; default the ideal gains' range over the motion, widened by 20 %.

    Returns
    -------
    alpha : float
    record : MotionDisturbance
    """
    import scipy.optimize

    motion = motion or Motion()
    if bounds is None:
        ends = np.linspace(motion.start_deg, motion.stop_deg, 21)
        ideal = [ideal_alpha_physical(geom, a, motion.pretension_n) for a in ends]
        bounds = (0.8 * min(ideal), 1.2 * max(ideal))
    _, (base, ant, ag), _ = _run(geom, motion, [(0.0, 0.0), (1.0, 0.0), (0.0, 1.0)])
    d_ant = ant["theta_rad"] - base["theta_rad"]
    d_ag = ag["theta_rad"] - base["theta_rad"]
    found = scipy.optimize.minimize_scalar(
        lambda a: float(np.mean((d_ant + a * d_ag) ** 2)),
        bounds=bounds,
        method="bounded",
        options={"xatol": 1e-6 * max(abs(bounds[0]), abs(bounds[1]), 1.0)},
    )
    alpha = float(found.x)
    return alpha, motion_disturbance(geom, alpha, motion)
