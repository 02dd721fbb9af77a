"""The step sequence: frequencies, amplitudes, sample counts and phase-continuous transitions.

The command is designed in displacement: the antagonist actuator follows
``x_ANT(t) = D(t) sin(phi(t))`` with a continuous phase ``phi``. In each step
the displacement amplitude ``D`` ramps linearly up from zero, holds through
the settle and measurement windows, and ramps back to zero. Every window is a
whole number of periods, so each step starts and ends at ``phi = 0 (mod 2 pi)``
with ``D = 0``: there both the displacement and the velocity are zero, and the
frequency changes without a jump in either. The velocity command is the
exact derivative, ``U_F = D omega cos(phi) + D' sin(phi)``, so the actuators
oscillate about their start position with no integrated drift (and no drift
of pretension).

A segment's command is ``Re[(c0 + c1 t') exp(j (phase + omega t'))]`` with
``t'`` the time since the segment's start: this is what the simulated rig
integrates exactly.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import TYPE_CHECKING, Literal

import numpy as np

from ..exceptions import ProtocolError
from ..model import frequency_response, poles
from .protocol import Protocol

if TYPE_CHECKING:
    import pandas as pd

__all__ = ["Segment", "Step", "StepSequence", "build_sequence", "sample_segments"]

_TWO_PI = 2.0 * math.pi


@dataclass(frozen=True)
class Segment:
    """A stretch of command with constant frequency and linear displacement amplitude.

    Attributes
    ----------
    start_sample : int
        Global index of the first sample.
    n_samples : int
        Number of samples.
    omega : float
        Angular frequency [rad/s].
    phase : float
        Phase at the first sample [rad].
    d0, d1 : float
        Displacement amplitude ``D(t') = d0 + d1 t'`` [m], [m/s].
    """

    start_sample: int
    n_samples: int
    omega: float
    phase: float
    d0: float
    d1: float

    @property
    def c0(self) -> complex:
        """Complex velocity envelope at the segment's start [m/s]."""
        return complex(self.d0 * self.omega, -self.d1)

    @property
    def c1(self) -> float:
        """Slope of the complex velocity envelope [m/s^2]."""
        return self.d1 * self.omega

    def command(self, tau_s: np.ndarray) -> np.ndarray:
        """Return the velocity command [m/s] at times ``tau_s`` since the segment's start."""
        envelope = self.c0 + self.c1 * tau_s
        return np.real(envelope * np.exp(1j * (self.phase + self.omega * tau_s)))

    def displacement(self, tau_s: np.ndarray) -> np.ndarray:
        """Return the antagonist displacement [m] at times since the segment's start."""
        return (self.d0 + self.d1 * tau_s) * np.sin(self.phase + self.omega * tau_s)


@dataclass(frozen=True)
class Step:
    """One step of a stepped-sine sweep.

    Attributes
    ----------
    index : int
        Position in the sweep, from 0.
    frequency_hz : float
        Excitation frequency [Hz], after snapping.
    requested_hz : float
        Frequency asked for by the protocol [Hz].
    amplitude_mps : float
        Steady antagonist velocity-command amplitude [m/s].
    displacement_m : float
        Steady antagonist displacement amplitude [m].
    start_sample : int
        Global index of the step's first sample.
    n_ramp, n_settle, n_measure : int
        Samples of each amplitude ramp (up at the start, down at the end), of
        the settling and of the measurement windows; each a whole number of periods.
    predicted_tension_n : float
        Measured-tension amplitude the nominal model predicts [N].
    capped : bool
        True when the tension schedule's command was capped at max_command_mps.
    """

    index: int
    frequency_hz: float
    requested_hz: float
    amplitude_mps: float
    displacement_m: float
    start_sample: int
    n_ramp: int
    n_settle: int
    n_measure: int
    predicted_tension_n: float
    capped: bool

    @property
    def n_samples(self) -> int:
        """Total samples of the step: ramp up, settle, measure, ramp down."""
        return 2 * self.n_ramp + self.n_settle + self.n_measure

    @property
    def measure_start(self) -> int:
        """Index, within the step, of the first sample of the measurement window."""
        return self.n_ramp + self.n_settle


@dataclass(frozen=True)
class StepSequence:
    """The whole planned sweep.

    Attributes
    ----------
    protocol : Protocol
    steps : tuple of Step
    segments : tuple of Segment
        Three per step: ramp up, steady, ramp down.
    """

    protocol: Protocol
    steps: tuple[Step, ...]
    segments: tuple[Segment, ...]

    @property
    def sample_rate_hz(self) -> float:
        """Sample rate [Hz]."""
        return self.protocol.sample_rate_hz

    @property
    def alpha(self) -> float:
        """Decoupling gain: the agonist command is alpha times the antagonist's."""
        return self.protocol.alpha

    @property
    def n_samples(self) -> int:
        """Samples of the whole sweep."""
        last = self.segments[-1]
        return last.start_sample + last.n_samples

    @property
    def total_duration_s(self) -> float:
        """Duration of the whole sweep [s]."""
        return self.n_samples / self.sample_rate_hz

    def step_segments(self, index: int) -> tuple[Segment, ...]:
        """Return the three segments of step ``index``."""
        return self.segments[3 * index : 3 * index + 3]

    def command(self, start_sample: int, n_samples: int) -> np.ndarray:
        """Return the antagonist velocity command [m/s] for a range of global samples."""
        return sample_segments(self.segments, start_sample, n_samples, self.sample_rate_hz)

    def displacement(self, start_sample: int, n_samples: int) -> np.ndarray:
        """Return the antagonist displacement [m] for a range of global samples."""
        return sample_segments(
            self.segments, start_sample, n_samples, self.sample_rate_hz, what="displacement"
        )

    def to_frame(self) -> pd.DataFrame:
        """Return the whole command as a table with unit-bearing column names.

        Columns: ``time_s``, ``step``, ``frequency_hz``,
        ``antagonist_command_mps``, ``agonist_command_mps``.
        """
        import pandas as pd

        n = self.n_samples
        u = self.command(0, n)
        counts = [s.n_samples for s in self.steps]
        return pd.DataFrame(
            {
                "time_s": np.arange(n) / self.sample_rate_hz,
                "step": np.repeat(np.arange(len(self.steps)), counts),
                "frequency_hz": np.repeat([s.frequency_hz for s in self.steps], counts),
                "antagonist_command_mps": u,
                "agonist_command_mps": self.alpha * u,
            }
        )


def sample_segments(
    segments: tuple[Segment, ...],
    start: int,
    n: int,
    fs: float,
    *,
    what: Literal["command", "displacement"] = "command",
) -> np.ndarray:
    """Sample a piecewise command over global samples ``start .. start + n - 1``.

    Parameters
    ----------
    segments : tuple of Segment
        Consecutive segments; samples outside every segment are 0.
    start, n : int
        First global sample and number of samples.
    fs : float
        Sample rate [Hz].
    what : {"command", "displacement"}
        Velocity command [m/s] or antagonist displacement [m].

    Returns
    -------
    ndarray
    """
    out = np.zeros(n)
    for seg in segments:
        lo = max(start, seg.start_sample)
        hi = min(start + n, seg.start_sample + seg.n_samples)
        if lo >= hi:
            continue
        tau = (np.arange(lo, hi) - seg.start_sample) / fs
        out[lo - start : hi - start] = getattr(seg, what)(tau)
    return out


def _settle_floor_s(protocol: Protocol) -> float:
    """Time for the nominal model's slowest mode to decay to ``settle_decay``."""
    rates = [
        2 * math.pi * r.frequency_hz * r.damping_ratio
        for r in poles(protocol.nominal)
        if r.kind == "pair"
    ]
    slowest = min(rates)
    if slowest <= 0.0:
        raise ProtocolError(
            "[timing].settle_auto needs a damped nominal model, but its slowest mode "
            "is undamped; set settle_auto = false or use a damped [nominal] preset"
        )
    return math.log(1.0 / protocol.timing.settle_decay) / slowest


def _whole_periods(seconds: float, f: float, fs: float) -> int:
    """Count samples in the fewest whole periods lasting at least ``seconds``."""
    return int(round(max(1, math.ceil(seconds * f - 1e-9)) * fs / f))


def build_sequence(protocol: Protocol) -> StepSequence:
    """Plan the whole sweep from a protocol, and check it against the protocol's limits.

    Parameters
    ----------
    protocol : Protocol

    Returns
    -------
    StepSequence

    Raises
    ------
    ProtocolError
        If a step would exceed a limit (velocity, displacement, tension or
        slack margin through the nominal model); the message names the step
        and the limit.
    """
    fs = protocol.sample_rate_hz
    t = protocol.timing
    requested = protocol.frequencies.requested_hz()
    settle_floor = _settle_floor_s(protocol) if t.settle_auto else 0.0

    plans = []
    for f_req in requested:
        n_measure = int(math.ceil(max(t.measure_cycles / f_req, t.measure_min_s) * fs))
        f = float(f_req)
        if protocol.frequencies.snap:
            periods = max(1, round(f_req * n_measure / fs))
            f = periods * fs / n_measure
        else:
            n_measure = _whole_periods(n_measure / fs, f, fs)
        n_ramp = _whole_periods(max(t.ramp_s, t.ramp_cycles / f), f, fs)
        settle_s = max(t.settle_cycles / f, t.settle_min_s, settle_floor)
        n_settle = _whole_periods(settle_s, f, fs)
        plans.append((float(f_req), f, n_ramp, n_settle, n_measure))

    freqs = np.array([p[1] for p in plans])
    gain = np.abs(frequency_response(protocol.nominal, freqs, alpha=protocol.alpha).tension)
    amp = protocol.amplitude
    steps: list[Step] = []
    segments: list[Segment] = []
    sample = 0
    phase = 0.0
    for i, ((f_req, f, n_ramp, n_settle, n_measure), g) in enumerate(zip(plans, gain, strict=True)):
        omega = _TWO_PI * f
        capped = False
        if amp.mode == "command":
            velocity = float(amp.command_mps)  # type: ignore[arg-type]
        else:
            velocity = float(amp.tension_n) / float(g)  # type: ignore[arg-type]
            if amp.max_command_mps is not None and velocity > amp.max_command_mps:
                velocity, capped = amp.max_command_mps, True
        d = velocity / omega
        step = Step(
            index=i,
            frequency_hz=f,
            requested_hz=f_req,
            amplitude_mps=velocity,
            displacement_m=d,
            start_sample=sample,
            n_ramp=n_ramp,
            n_settle=n_settle,
            n_measure=n_measure,
            predicted_tension_n=velocity * float(g),
            capped=capped,
        )
        _check_step(protocol, step)
        slope = d * fs / n_ramp
        for n, d0, d1 in (
            (n_ramp, 0.0, slope),
            (n_settle + n_measure, d, 0.0),
            (n_ramp, d, -slope),
        ):
            segments.append(Segment(sample, n, omega, phase, d0, d1))
            phase = (phase + omega * n / fs) % _TWO_PI
            sample += n
        steps.append(step)
    return StepSequence(protocol, tuple(steps), tuple(segments))


def _check_step(protocol: Protocol, step: Step) -> None:
    lim = protocol.limits
    where = f"step {step.index} ({step.frequency_hz:.4g} Hz)"
    gain_ag = max(1.0, abs(protocol.alpha))
    # |U_F| <= D omega + |D'|, the ramp's slope adding to the steady amplitude.
    slope = step.displacement_m * protocol.sample_rate_hz / step.n_ramp
    peak_velocity = gain_ag * (step.amplitude_mps + slope)
    if peak_velocity > lim.max_velocity_mps:
        raise ProtocolError(
            f"{where}: actuator velocity {peak_velocity:.4g} m/s would exceed "
            f"[limits].max_velocity_mps {lim.max_velocity_mps:g} m/s"
        )
    peak_displacement = gain_ag * step.displacement_m
    if peak_displacement > lim.max_displacement_m:
        raise ProtocolError(
            f"{where}: actuator displacement {peak_displacement:.4g} m would exceed "
            f"[limits].max_displacement_m {lim.max_displacement_m:g} m"
        )
    high = protocol.pretension_n + step.predicted_tension_n
    if high > lim.max_tension_n:
        raise ProtocolError(
            f"{where}: predicted tension {high:.4g} N would exceed "
            f"[limits].max_tension_n {lim.max_tension_n:g} N"
        )
    low = protocol.pretension_n - step.predicted_tension_n
    if low < lim.min_tension_n:
        raise ProtocolError(
            f"{where}: predicted tension {low:.4g} N would fall below the slack margin "
            f"[limits].min_tension_n {lim.min_tension_n:g} N"
        )
