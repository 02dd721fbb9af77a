"""The step sequence: frequencies, amplitudes, sample counts and phase-continuous transitions.

The command is designed in displacement: the antagonist actuator follows
``x_ANT(t) = D(t) sin(phi(t))`` with a continuous phase ``phi``. In each step
the displacement amplitude ``D`` ramps linearly up from zero, holds through
the settle and measurement windows, and ramps back to zero. Every window is a
whole number of periods, so each step starts and ends at ``phi = 0 (mod 2 pi)``
with ``D = 0`` (to within half a sample of phase): there both the
displacement and the velocity are zero, and the frequency changes without a
jump in either. The velocity command is the
exact derivative, ``U_F = D omega cos(phi) + D' sin(phi)``, so the actuators
oscillate about their start position with no integrated drift (and no drift
of pretension).

A segment's command is ``Re[(c0 + c1 t') exp(j (phase + omega t'))]`` with
``t'`` the time since the segment's start: this is what the simulated rig
integrates exactly.
"""

from __future__ import annotations

import math
import sys
from dataclasses import dataclass
from dataclasses import replace as _replace
from typing import IO, TYPE_CHECKING, Literal

import numpy as np

from ..exceptions import ProtocolError
from ..model import frequency_response, poles
from .protocol import HARMONICS, Protocol, highest_frequency_hz

if TYPE_CHECKING:
    import pandas as pd

__all__ = [
    "MAX_STEP_S",
    "MAX_STEP_SAMPLES",
    "MAX_SWEEP_S",
    "MAX_SWEEP_SAMPLES",
    "Segment",
    "Step",
    "StepSequence",
    "build_sequence",
    "dwell_periods",
    "extend_step",
    "ramp_down_from",
    "sample_segments",
    "settle_floor_s",
]

_TWO_PI = 2.0 * math.pi
#: Longest step [s], and most samples in one step (a step's channels are held in memory).
MAX_STEP_S = 1200.0
MAX_STEP_SAMPLES = 10_000_000
#: Longest sweep [s] (12 h), and most samples in a sweep.
MAX_SWEEP_S = 43_200.0
MAX_SWEEP_SAMPLES = 500_000_000
#: Samples per block when the command is written out as CSV.
_CSV_BLOCK = 200_000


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
    n_ramp, n_settle, n_measure, n_ramp_down : int
        Samples of the amplitude ramp up, the settling window, the measurement
        window and the ramp down; each a whole number of periods to within half
        a sample (the measurement window exactly, when snapped).
    predicted_tension_n : float
        Measured-tension amplitude the nominal model predicts [N].
    capped : bool
        True when the tension schedule's command was capped at max_command_mps.
    n_extended : int
        Samples an adaptive dwell added to the measurement window (included in
        ``n_measure``; 0 as planned), see :func:`extend_step`.
    angle_deg : float or None
        Joint angle [deg] the rig holds for the step (the protocol's
        ``angles_deg``); None for a protocol at one operating point.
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
    n_ramp_down: int
    n_extended: int = 0
    angle_deg: float | None = None

    @property
    def n_measure_planned(self) -> int:
        """Samples of the measurement window as planned (before any extension)."""
        return self.n_measure - self.n_extended

    @property
    def n_samples(self) -> int:
        """Total samples of the step: ramp up, settle, measure, ramp down."""
        return self.n_ramp + self.n_settle + self.n_measure + self.n_ramp_down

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

    def command(self, start_sample: int, n_samples: int) -> np.ndarray:
        """Return the antagonist velocity command [m/s] for a range of global samples."""
        return sample_segments(self.segments, start_sample, n_samples, self.sample_rate_hz)

    def displacement(self, start_sample: int, n_samples: int) -> np.ndarray:
        """Return the antagonist displacement [m] for a range of global samples."""
        return sample_segments(
            self.segments, start_sample, n_samples, self.sample_rate_hz, what="displacement"
        )

    def to_frame(self, start_sample: int = 0, n_samples: int | None = None) -> pd.DataFrame:
        """Return the command as a table with unit-bearing column names.

        Parameters
        ----------
        start_sample, n_samples : int, optional
            A range of global samples (default: the whole sweep).

        Columns: ``time_s``, ``step``, ``frequency_hz``,
        ``antagonist_command_mps``, ``agonist_command_mps``.
        """
        import pandas as pd

        if n_samples is None:
            n_samples = self.n_samples - start_sample
        index = np.arange(start_sample, start_sample + n_samples)
        starts = np.array([s.start_sample for s in self.steps])
        step = np.searchsorted(starts, index, side="right") - 1
        u = self.command(start_sample, n_samples)
        return pd.DataFrame(
            {
                "time_s": index / self.sample_rate_hz,
                "step": step,
                "frequency_hz": np.array([s.frequency_hz for s in self.steps])[step],
                "antagonist_command_mps": u,
                "agonist_command_mps": self.alpha * u,
            }
        )

    def write_csv(self, fh: IO[str]) -> None:
        """Write the whole command as CSV (the columns of :meth:`to_frame`), block by block.

        Memory stays bounded whatever the sweep's length.
        """
        for start in range(0, self.n_samples, _CSV_BLOCK):
            frame = self.to_frame(start, min(_CSV_BLOCK, self.n_samples - start))
            frame.to_csv(fh, index=False, header=start == 0, float_format="%.9g")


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


def ramp_down_from(
    segments: tuple[Segment, ...], sample: int, n_samples: int, fs: float
) -> tuple[tuple[Segment, ...], Segment]:
    """Cut a command short at global ``sample`` and ramp its amplitude to zero from there.

    Parameters
    ----------
    segments : tuple of Segment
        The planned command.
    sample : int
        First global sample of the ramp (the command stands as planned before it).
    n_samples : int
        Length of the ramp.
    fs : float
        Sample rate [Hz].

    Returns
    -------
    kept : tuple of Segment
        The planned segments before ``sample``, the last one cut at it.
    ramp : Segment
        The ramp to zero, phase-continuous with the command it replaces.
    """
    kept = [seg for seg in segments if seg.start_sample < sample]
    if not kept:
        return (), Segment(sample, max(n_samples, 1), segments[0].omega, 0.0, 0.0, 0.0)
    cur = kept[-1]
    tau = (sample - cur.start_sample) / fs
    d_now = cur.d0 + cur.d1 * tau
    phase = (cur.phase + cur.omega * tau) % _TWO_PI
    cut = Segment(cur.start_sample, sample - cur.start_sample, cur.omega, cur.phase, cur.d0, cur.d1)
    n = max(n_samples, 1)
    ramp = Segment(sample, n, cur.omega, phase, d_now, -d_now * fs / n)
    return (*kept[:-1], cut), ramp


def dwell_periods(sequence: StepSequence, index: int) -> tuple[int, int]:
    """Return a step's measurement in whole periods: now, and at most (``max_dwell_s``).

    Parameters
    ----------
    sequence : StepSequence
    index : int
        The step.

    Returns
    -------
    periods : int
        Whole periods of the step's measurement window as it stands (to the
        nearest period; the window ends within half a sample of one).
    most : int
        The most periods an adaptive dwell may reach: those of ``max_dwell_s``
        (rounded down), and never fewer than planned; with a fixed dwell, the
        planned periods.
    """
    step = sequence.steps[index]
    fs = sequence.sample_rate_hz
    f = step.frequency_hz
    periods = int(round(step.n_measure * f / fs))
    planned = int(round(step.n_measure_planned * f / fs))
    cap = sequence.protocol.timing.max_dwell_s
    if cap is None:
        return periods, planned
    return periods, max(planned, int(math.floor(cap * f + 1e-9)))


def extend_step(sequence: StepSequence, index: int, periods: int) -> StepSequence:
    """Lengthen a step's measurement window by whole periods, before its ramp down.

    The steady segment runs on phase-continuously; the window's end is put
    within half a sample of a whole period (the target is absolute, so
    extending by 2 then 3 periods gives the same samples as by 5). The ramp
    down follows as planned, and every later step starts that much later.

    Parameters
    ----------
    sequence : StepSequence
    index : int
        The step to extend.
    periods : int
        Whole periods to add (>= 0; 0 returns ``sequence``).

    Returns
    -------
    StepSequence
        The extended plan (``sequence`` itself is left as it was).

    Raises
    ------
    ProtocolError
        If the extended step would last longer than :data:`MAX_STEP_S` or
        hold more than :data:`MAX_STEP_SAMPLES`.
    """
    if periods < 0:
        raise ValueError(f"extend_step: periods must be >= 0, got {periods}")
    if periods == 0:
        return sequence
    fs = sequence.sample_rate_hz
    step = sequence.steps[index]
    ramp_seg, steady, down = sequence.segments[3 * index : 3 * index + 3]
    omega = steady.omega
    p_measure = steady.phase + omega * step.n_settle / fs  # phase where measuring starts
    now, _ = dwell_periods(sequence, index)
    n_measure = _samples_to_phase(now + periods, p_measure, omega, fs)
    n_steady = step.n_settle + n_measure
    p_end = steady.phase + omega * n_steady / fs
    ramp_periods = int(round(step.n_ramp * step.frequency_hz / fs))  # the ramp up's, as planned
    n_down = _samples_to_phase(ramp_periods, p_end, omega, fs)
    added = n_measure - step.n_measure
    grown = step.n_ramp + n_steady + n_down
    if grown > MAX_STEP_SAMPLES or grown / fs > MAX_STEP_S:
        raise ProtocolError(
            f"step {index} ({step.frequency_hz:.4g} Hz): extended to {grown / fs:.4g} s, more "
            f"than a step may last ({MAX_STEP_S:g} s, {MAX_STEP_SAMPLES:g} samples)"
        )
    d = step.displacement_m
    new_step = _replace(
        step,
        n_measure=n_measure,
        n_ramp_down=n_down,
        n_extended=step.n_extended + added,
    )
    shift = grown - step.n_samples
    new_segments = [
        ramp_seg,
        Segment(steady.start_sample, n_steady, omega, steady.phase, steady.d0, steady.d1),
        Segment(
            steady.start_sample + n_steady, n_down, omega, p_end % _TWO_PI, d, -d * fs / n_down
        ),
    ]
    later_steps = tuple(
        _replace(s, start_sample=s.start_sample + shift) for s in sequence.steps[index + 1 :]
    )
    later_segments = tuple(
        _replace(g, start_sample=g.start_sample + shift) for g in sequence.segments[3 * index + 3 :]
    )
    return StepSequence(
        sequence.protocol,
        (*sequence.steps[:index], new_step, *later_steps),
        (*sequence.segments[: 3 * index], *new_segments, *later_segments),
    )


def settle_floor_s(protocol: Protocol) -> float:
    """Time for the nominal model's slowest mode to decay to ``settle_decay``."""
    rates = [
        2 * math.pi * r.frequency_hz * r.damping_ratio
        for r in poles(protocol.nominal)
        if r.kind == "pair"
    ]
    slowest = min(rates) if rates else 0.0
    if not slowest > 0.0:  # also a NaN from a degenerate model
        raise ProtocolError(
            "[timing].settle_auto needs a damped nominal model, but its slowest mode "
            "is undamped; set settle_auto = false or use a damped [nominal] preset"
        )
    floor = math.log(1.0 / protocol.timing.settle_decay) / slowest
    if not floor <= MAX_STEP_S:
        raise ProtocolError(
            f"[timing].settle_auto: the nominal model's slowest mode needs {floor:.4g} s to "
            f"decay to settle_decay, more than the {MAX_STEP_S:g} s a step may last; "
            "set settle_auto = false, raise settle_decay or use a more damped [nominal] model"
        )
    return floor


def _periods(seconds: float, f: float) -> int:
    """Count the fewest whole periods at ``f`` that last at least ``seconds`` (at least 1)."""
    return max(1, math.ceil(seconds * f - 1e-9))


def _samples_to_phase(periods: int, phase: float, omega: float, fs: float) -> int:
    """Count samples that bring ``phase`` to the nearest whole-period phase ``2 pi periods``.

    Rounding the absolute target (not each window's length) keeps the phase at
    every window boundary within half a sample of 0 (mod 2 pi): errors never add up.
    """
    wrapped = (phase + math.pi) % _TWO_PI - math.pi
    return max(1, int(round((_TWO_PI * periods - wrapped) * fs / omega)))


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
        slack margin through the nominal model), last longer than
        :data:`MAX_STEP_S` or hold more than :data:`MAX_STEP_SAMPLES`, if the
        sweep would exceed :data:`MAX_SWEEP_S` or :data:`MAX_SWEEP_SAMPLES`,
        or if a step's amplitude is zero, subnormal or not finite; the message
        names the step and the limit.
    """
    fs = protocol.sample_rate_hz
    t = protocol.timing
    requested = protocol.frequencies.requested_hz()
    angles: tuple[float | None, ...] = protocol.angles_deg or (None,)
    settle_floor = settle_floor_s(protocol) if t.settle_auto else 0.0

    plans = []
    total = 0.0
    for i, f_req in enumerate(requested):
        f = float(f_req)
        where = f"step {i} ({f:.4g} Hz)"
        measure_s = max(t.measure_cycles / f, t.measure_min_s)
        ramp_s = max(t.ramp_s, t.ramp_cycles / f)
        settle_s = max(t.settle_cycles / f, t.settle_min_s, settle_floor)
        # each window is rounded up to whole periods: at most one period more; an adaptive
        # dwell's step is bounded at its longest
        longest_s = max(measure_s, t.max_dwell_s or 0.0)
        step_s = 2 * ramp_s + settle_s + longest_s + 4 / f
        if step_s > MAX_STEP_S:
            raise ProtocolError(
                f"{where} would last about {step_s:.4g} s, more than {MAX_STEP_S:g} s per "
                "step; shorten [timing] or raise the lowest frequency"
            )
        if step_s * fs > MAX_STEP_SAMPLES:
            raise ProtocolError(
                f"{where} would hold about {step_s * fs:.4g} samples, more than "
                f"{MAX_STEP_SAMPLES:g} per step; shorten [timing] or lower sample_rate_hz"
            )
        total += step_s
        if total > MAX_SWEEP_S or total * fs > MAX_SWEEP_SAMPLES:
            raise ProtocolError(
                f"the sweep would last more than {MAX_SWEEP_S:g} s or hold more than "
                f"{MAX_SWEEP_SAMPLES:g} samples (reached at step {i}); use fewer frequencies "
                "or shorter [timing]"
            )
        if total * len(angles) > MAX_SWEEP_S or total * len(angles) * fs > MAX_SWEEP_SAMPLES:
            raise ProtocolError(
                f"the sweep at {len(angles)} angles would last more than {MAX_SWEEP_S:g} s or "
                f"hold more than {MAX_SWEEP_SAMPLES:g} samples (reached at frequency {i}); use "
                "fewer angles or frequencies, or shorter [timing]"
            )
        measure_periods = _periods(measure_s, f)
        n_measure = 0
        if protocol.frequencies.snap:
            n_measure = int(math.ceil(measure_s * fs))
            measure_periods = max(1, round(f * n_measure / fs))
            f = measure_periods * fs / n_measure
            if f >= highest_frequency_hz(fs):
                raise ProtocolError(
                    f"{where}: snapped to {f:.6g} Hz, at or above {highest_frequency_hz(fs):g} Hz "
                    f"(sample_rate_hz / {2 * HARMONICS}); lower the frequency or lengthen the "
                    "measurement"
                )
        ramp_periods = _periods(max(t.ramp_s, t.ramp_cycles / f), f)
        settle_periods = _periods(max(t.settle_cycles / f, t.settle_min_s, settle_floor), f)
        plans.append((float(f_req), f, ramp_periods, settle_periods, measure_periods, n_measure))

    freqs = np.array([p[1] for p in plans])
    gain = np.abs(frequency_response(protocol.nominal, freqs, alpha=protocol.alpha).tension)
    amp = protocol.amplitude
    steps: list[Step] = []
    segments: list[Segment] = []
    sample = 0
    phase = 0.0
    # every angle plays the whole frequency list, in the protocol's order; the indices go on
    planned = [(angle, plan, g) for angle in angles for plan, g in zip(plans, gain, strict=True)]
    for i, (angle, (f_req, f, k_ramp, k_settle, k_measure, n_snapped), g) in enumerate(planned):
        omega = _TWO_PI * f
        capped = False
        if amp.mode == "command":
            velocity = float(amp.command_mps)  # type: ignore[arg-type]
        else:
            velocity = float(amp.tension_n) / float(g)  # type: ignore[arg-type]
            if amp.max_command_mps is not None and velocity > amp.max_command_mps:
                velocity, capped = amp.max_command_mps, True
        d = velocity / omega
        _check_amplitude(i, f, velocity, d, float(g))
        # Each step starts at phase 0 with zero amplitude: the previous step ended
        # within half a sample of phase 0, also at zero amplitude, so command and
        # displacement stay continuous. Each window ends as close as a sample
        # allows to a whole period.
        phase = 0.0
        n_up = _samples_to_phase(k_ramp, phase, omega, fs)
        p1 = phase + omega * n_up / fs
        n_settle = _samples_to_phase(k_settle, p1, omega, fs)
        p2 = p1 + omega * n_settle / fs
        n_measure = n_snapped or _samples_to_phase(k_measure, p2, omega, fs)
        p3 = p2 + omega * n_measure / fs
        n_down = _samples_to_phase(k_ramp, p3, omega, fs)
        step = Step(
            index=i,
            frequency_hz=f,
            requested_hz=f_req,
            amplitude_mps=velocity,
            displacement_m=d,
            start_sample=sample,
            n_ramp=n_up,
            n_settle=n_settle,
            n_measure=n_measure,
            predicted_tension_n=velocity * float(g),
            capped=capped,
            n_ramp_down=n_down,
            angle_deg=angle,
        )
        _check_step(protocol, step)
        for n, d0, d1 in (
            (n_up, 0.0, d * fs / n_up),
            (n_settle + n_measure, d, 0.0),
            (n_down, d, -d * fs / n_down),
        ):
            segments.append(Segment(sample, n, omega, phase, d0, d1))
            phase = (phase + omega * n / fs) % _TWO_PI
            sample += n
        steps.append(step)
    return StepSequence(protocol, tuple(steps), tuple(segments))


def _check_amplitude(index: int, f: float, velocity: float, d: float, gain: float) -> None:
    """Refuse a step whose amplitude is zero, subnormal or not finite (nothing would move)."""
    tiny = sys.float_info.min
    finite = math.isfinite(velocity) and math.isfinite(d) and math.isfinite(gain)
    if not (finite and velocity >= tiny and d >= tiny):
        raise ProtocolError(
            f"step {index} ({f:.4g} Hz): the command amplitude {velocity:.4g} m/s "
            f"(displacement {d:.4g} m) is zero, subnormal or not finite; the nominal model's "
            f"tension gain there is {gain:.4g} N s/m: check [amplitude] and [nominal]"
        )


def _check_step(protocol: Protocol, step: Step) -> None:
    lim = protocol.limits
    where = f"step {step.index} ({step.frequency_hz:.4g} Hz)"
    gain_ag = max(1.0, abs(protocol.alpha))
    # |U_F| <= D omega + |D'|, the ramp's slope adding to the steady amplitude.
    slope = step.displacement_m * protocol.sample_rate_hz / min(step.n_ramp, step.n_ramp_down)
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
