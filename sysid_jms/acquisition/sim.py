"""The simulated elbow JMS: the default rig, exact and deterministic for a given seed.

The specimen's continuous AA model (damped, delayed, see docs/simulated-rig.md)
is integrated exactly for the piecewise command of
:mod:`sysid_jms.excitation.sequence`: each segment's command is a sinusoid with
a linearly varying complex envelope, whose response is a particular solution
(from ``(jw - A)^-1``) plus a modal free response. The outputs are sampled at
the exact sample times, the delay shifting them by a fraction of a sample where
needed, so no zero-order-hold staircase ever drives the stiff load-cell mode.
Sensors add white noise, ADC quantisation and clipping, and slow load-cell
drift; a tendon whose tension would fall below zero goes slack (flagged).
The agonist's tension, which the rig knows but does not record as a channel
(the paper's rig measures the antagonist's only), is checked on every sample
against ``max_agonist_tension_n`` with the measured one (:attr:`SimulatedRig.agonist_tension_n`).
"""

from __future__ import annotations

import math
import time
from dataclasses import asdict, dataclass
from typing import Any

import numpy as np
from numpy.typing import NDArray

from ..exceptions import ParameterError
from ..excitation import Segment, StepSequence, sample_segments
from ..excitation.sequence import dwell_periods, extend_step
from ..model import PRESETS, Parameters, balance, physical_matrices
from .base import DwellCallback, Recording, Rig
from .safety import SampleGuard, Stop, stop_ramp

__all__ = ["SPECIMENS", "SensorModel", "SimulatedRig"]

#: Specimens of the simulated rig. ``elbow_mech`` is a mechanical elbow that
#: differs from the nominal ``damped`` preset by a few percent in every
#: stiffness and mass, with more damping and a longer delay.
SPECIMENS: dict[str, Parameters] = {
    "elbow_mech": Parameters(
        k_ag=1.30e4,
        k_ant=9.10e3,
        k_lc=1.05e7,
        k_theta=8.90e3,
        m_el=5.95,
        m_lc=4.80e-2,
        c_el=55.0,
        c_ag=25.0,
        c_ant=3.0,
        c_lc=30.0,
        tau=1.5e-3,
    ),
    **PRESETS,
}
DEFAULT_SPECIMEN = "elbow_mech"
#: The key of the agonist's true tension among :meth:`SimulatedRig._measure`'s samples (not a
#: channel of the Recording: it goes to the guard and to ``agonist_tension_n``).
_AGONIST = "agonist_tension_n"


@dataclass(frozen=True)
class SensorModel:
    """Sensor imperfections of the simulated rig (SI units).

    Attributes
    ----------
    tension_noise_n : float
        White noise of the load cell, standard deviation [N].
    position_noise_m : float
        White noise of the position sensor, standard deviation [m].
    tension_range_n : tuple of float
        Load-cell ADC range [N]; readings clip at its ends.
    position_range_m : tuple of float
        Position ADC range [m].
    adc_bits : int
        ADC resolution of both channels.
    drift_rate_n_per_s : float
        Linear load-cell drift [N/s].
    drift_amplitude_n : float
        Amplitude of a slow sinusoidal load-cell drift [N].
    drift_period_s : float
        Period of that drift [s].
    tension_nonlinearity_per_n : float
        Quadratic load-cell error about the pretension [1/N]: a tension F reads
        F + q (F - F0)^2, which adds a second harmonic and a DC offset and
        leaves the fundamental unchanged.
    """

    tension_noise_n: float = 0.05
    position_noise_m: float = 2e-6
    tension_range_n: tuple[float, float] = (-50.0, 450.0)
    position_range_m: tuple[float, float] = (-0.05, 0.05)
    adc_bits: int = 16
    drift_rate_n_per_s: float = 2e-3
    drift_amplitude_n: float = 0.05
    drift_period_s: float = 40.0
    tension_nonlinearity_per_n: float = 0.0

    def __post_init__(self) -> None:
        for name in ("tension_noise_n", "position_noise_m", "drift_amplitude_n"):
            if not getattr(self, name) >= 0.0:
                raise ParameterError(f"SensorModel.{name} must be >= 0")
        if not math.isfinite(self.tension_nonlinearity_per_n):
            raise ParameterError("SensorModel.tension_nonlinearity_per_n must be finite")
        if not (self.drift_period_s > 0 and 1 <= self.adc_bits <= 32):
            raise ParameterError("SensorModel: drift_period_s must be > 0, adc_bits 1..32")

    @classmethod
    def ideal(cls) -> SensorModel:
        """Return sensors without noise, drift or (to 32 bits) quantisation: the bare model."""
        return cls(
            tension_noise_n=0.0,
            position_noise_m=0.0,
            adc_bits=32,
            drift_rate_n_per_s=0.0,
            drift_amplitude_n=0.0,
        )

    def read(
        self,
        t: NDArray[np.float64],
        outputs: NDArray[np.float64],
        *,
        pretension_n: float,
        rng: np.random.Generator,
        drift_phase: float = 0.0,
    ) -> tuple[NDArray[np.float64], NDArray[np.float64], set[str]]:
        """Turn the model's outputs into sensor readings: pretension, slack, drift, noise, ADC.

        Parameters
        ----------
        t : ndarray
            Sample times [s] (the drift is a function of time).
        outputs : ndarray
            (4, n): F_M, F_A, X_EL, F_AG about the operating point.
        pretension_n : float
            Tendon pretension [N].
        rng : numpy.random.Generator
        drift_phase : float, optional
            Phase of the slow drift [rad].

        Returns
        -------
        tension_n, position_m : ndarray
        flags : set of str
            ``slack`` when a tendon's tension would drop below zero, ``clipped``
            when a reading hits its ADC range.
        """
        f_m, f_a, x_el, f_ag = outputs
        n = t.size
        flags: set[str] = set()
        if np.any(pretension_n + f_a < 0.0) or np.any(pretension_n + f_ag < 0.0):
            flags.add("slack")
        tension = np.maximum(pretension_n + f_m, 0.0)  # a slack tendon reads zero
        if self.tension_nonlinearity_per_n:
            tension = tension + self.tension_nonlinearity_per_n * (tension - pretension_n) ** 2
        drift = self.drift_rate_n_per_s * t + self.drift_amplitude_n * np.sin(
            2 * np.pi * t / self.drift_period_s + drift_phase
        )
        tension = tension + drift + self.tension_noise_n * rng.standard_normal(n)
        position = x_el + self.position_noise_m * rng.standard_normal(n)
        lo, hi = self.tension_range_n
        plo, phi = self.position_range_m
        if np.any(tension <= lo) or np.any(tension >= hi):
            flags.add("clipped")
        if np.any(position <= plo) or np.any(position >= phi):
            flags.add("clipped")
        return self.quantise(tension, lo, hi), self.quantise(position, plo, phi), flags

    def quantise(self, values: NDArray[np.float64], lo: float, hi: float) -> NDArray[np.float64]:
        """Clip to [lo, hi] and round to the ADC's step."""
        lsb = (hi - lo) / 2**self.adc_bits
        return lo + np.round((np.clip(values, lo, hi) - lo) / lsb) * lsb


class _Modal:
    """Exact response of the balanced, delay-free specimen model to one segment."""

    def __init__(self, specimen: Parameters, alpha: float) -> None:
        a, b, c, d = physical_matrices(specimen, alpha=alpha)
        self.a, self.b, self.c, _ = balance(a, b, c)
        self.d = d[:, 0]
        self.b = self.b[:, 0]
        lam, v = np.linalg.eig(self.a)
        self.lam = lam
        self.v = v
        self.v_inv = np.linalg.inv(v)
        self.cv = self.c @ v
        self._resolvents: dict[float, tuple[np.ndarray, np.ndarray]] = {}

    def _particular(self, seg: Segment) -> tuple[np.ndarray, np.ndarray]:
        """Complex state amplitudes p0, p1 with x_p(t) = Re[(p0 + p1 t) e^{j w t}]."""
        if seg.omega not in self._resolvents:
            m = 1j * seg.omega * np.eye(self.a.shape[0]) - self.a
            rb = np.linalg.solve(m, self.b)
            self._resolvents[seg.omega] = (rb, np.linalg.solve(m, rb))
        rb, r2b = self._resolvents[seg.omega]
        rot = np.exp(1j * seg.phase)
        return (rb * seg.c0 - r2b * seg.c1) * rot, rb * seg.c1 * rot

    def end_state(self, seg: Segment, x0: np.ndarray, duration: float) -> np.ndarray:
        p0, p1 = self._particular(seg)
        q = self.v_inv @ (x0 - p0.real)
        free = (self.v @ (np.exp(self.lam * duration) * q)).real
        return free + ((p0 + p1 * duration) * np.exp(1j * seg.omega * duration)).real

    def outputs(self, seg: Segment, x0: np.ndarray, tau: np.ndarray) -> np.ndarray:
        """Return outputs (4, n): F_M, F_A, X_EL, F_AG at times ``tau`` since the segment start."""
        p0, p1 = self._particular(seg)
        q = self.v_inv @ (x0 - p0.real)
        free = (np.exp(np.outer(tau, self.lam)) * q) @ self.cv.T
        wave = np.exp(1j * seg.omega * tau)
        forced = np.outer(wave, self.c @ p0) + np.outer(tau * wave, self.c @ p1)
        u = seg.command(tau)
        return (free + forced).real.T + np.outer(self.d, u)


class _Plan:
    """Segments in actuator time with the exact state at each segment's start."""

    def __init__(self, modal: _Modal, segments: tuple[Segment, ...], fs: float) -> None:
        # A last, command-free segment carries the free response after the sweep.
        last = segments[-1]
        tail = Segment(last.start_sample + last.n_samples, 1 << 62, last.omega, 0.0, 0.0, 0.0)
        self.segments = (*segments, tail)
        self.fs = fs
        self.starts_s = np.array([s.start_sample / fs for s in self.segments])
        states = [np.zeros(modal.a.shape[0])]
        for seg in self.segments[:-1]:
            states.append(modal.end_state(seg, states[-1], seg.n_samples / fs))
        self.states = states
        self.modal = modal

    def outputs(self, times_s: np.ndarray) -> np.ndarray:
        """Return outputs (4, n) at actuator times ``times_s`` (zero before the first command)."""
        out = np.zeros((4, times_s.size))
        which = np.searchsorted(self.starts_s, times_s, side="right") - 1
        for k in np.unique(which):
            if k < 0:
                continue
            sel = which == k
            out[:, sel] = self.modal.outputs(
                self.segments[k], self.states[k], times_s[sel] - self.starts_s[k]
            )
        return out


class SimulatedRig(Rig):
    """The simulated elbow JMS (the default rig).

    Parameters
    ----------
    specimen : str or Parameters, optional
        The specimen's true parameters, or a name in :data:`SPECIMENS`.
    sensors : SensorModel, optional
        Noise, quantisation and drift.
    seed : int, optional
        Seed; each step draws from its own stream (seed, step), so a sweep and
        a resumed sweep give identical data.
    speed : float or None, optional
        Play at most this many times real time (for demos and crash tests);
        None plays as fast as possible.

    Attributes
    ----------
    agonist_tension_n : ndarray or None
        The agonist's true tension [N] on each sample of the last step played (the
        pretension plus the model's F_AG; a stopped step's up to the stop and its ramp
        down), as the guard checked it against ``max_agonist_tension_n``. It is not a
        recorded channel: the paper's rig measures the antagonist's tension only.
    agonist_step : int or None
        The step ``agonist_tension_n`` belongs to.
    """

    kind = "sim"
    extends = True

    def __init__(
        self,
        *,
        specimen: str | Parameters = DEFAULT_SPECIMEN,
        sensors: SensorModel | None = None,
        seed: int = 0,
        speed: float | None = None,
    ) -> None:
        if isinstance(specimen, str):
            if specimen not in SPECIMENS:
                raise ParameterError(
                    f"unknown specimen {specimen!r}; known: {', '.join(SPECIMENS)}"
                )
            self.specimen_name = specimen
            specimen = SPECIMENS[specimen]
        else:
            self.specimen_name = "custom"
        self.specimen = specimen
        self.sensors = sensors or SensorModel()
        if not (isinstance(seed, int) and seed >= 0):
            raise ParameterError(f"seed must be a whole number >= 0, got {seed!r}")
        self.seed = seed
        if speed is not None and not speed > 0:
            raise ParameterError(f"speed must be > 0, got {speed!r}")
        self.speed = speed
        self._plans: dict[int, tuple[StepSequence, _Plan]] = {}
        self._drift_phase = float(np.random.default_rng([seed, 2**31]).uniform(0, 2 * np.pi))
        self.agonist_tension_n: NDArray[np.float64] | None = None
        self.agonist_step: int | None = None

    def describe(self) -> dict[str, Any]:
        """Return the rig, specimen and sensor description (plain JSON)."""
        return {
            "kind": self.kind,
            "specimen_name": self.specimen_name,
            "specimen": self.specimen.to_dict(),
            "sensors": {
                k: list(v) if isinstance(v, tuple) else v for k, v in asdict(self.sensors).items()
            },
            "seed": self.seed,
        }

    def _model_alpha(self, sequence: StepSequence) -> float:
        """Return the decoupling gain the specimen's model sees (the sequence's, here)."""
        return sequence.alpha

    def _plan(self, sequence: StepSequence, segments: tuple[Segment, ...] | None = None) -> _Plan:
        alpha = self._model_alpha(sequence)
        if segments is not None:
            return _Plan(_Modal(self.specimen, alpha), segments, sequence.sample_rate_hz)
        key = id(sequence)
        if key not in self._plans or self._plans[key][0] is not sequence:
            modal = _Modal(self.specimen, alpha)
            while len(self._plans) >= 4:  # an adaptive dwell makes a new plan per extension
                del self._plans[next(iter(self._plans))]
            self._plans[key] = (sequence, _Plan(modal, sequence.segments, sequence.sample_rate_hz))
        return self._plans[key][1]

    def _measure(
        self,
        plan: _Plan,
        sequence: StepSequence,
        start: int,
        n: int,
        step_index: int,
        *,
        rng: Any = None,
    ) -> tuple[dict[str, np.ndarray], set[str]]:
        fs = sequence.sample_rate_hz
        t = (start + np.arange(n)) / fs
        outputs = plan.outputs(t - self.specimen.tau)
        tension, position, flags = self.sensors.read(
            t,
            outputs,
            pretension_n=sequence.protocol.pretension_n,
            rng=rng if rng is not None else np.random.default_rng([self.seed, step_index]),
            drift_phase=self._drift_phase,
        )
        u = sample_segments(plan.segments, start, n, fs)
        return (
            {
                "time_s": t,
                "command_mps": u,
                "agonist_command_mps": sequence.alpha * u,
                "tension_n": tension,
                "position_m": position,
                _AGONIST: sequence.protocol.pretension_n + outputs[3],
            },
            flags,
        )

    def play(
        self, sequence: StepSequence, index: int, *, dwell: DwellCallback | None = None
    ) -> Recording:
        """Simulate step ``index`` (from the exact state at its start) and record it.

        The samples go through the same safety guard as a live rig's stream,
        with the agonist's tension, which the simulation knows (against
        ``max_agonist_tension_n``): a limit (or a non-finite reading) replays
        the step up to that sample and ramps the command to zero from there.
        Without ``dwell`` the step is one chunk; with it, the step is played
        in parts: to the end of the planned measurement window, then each
        extension ``dwell`` asks for (every sample of it checked as a planned
        one; a request is cut to what ``max_dwell_s`` allows,
        :func:`~sysid_jms.excitation.dwell_periods`), then the ramp down. With
        a ``speed``, each part is paced as it is measured. Its noise comes
        from the step's own streams (one per sensor), so neither the parts nor
        a resumed sweep change a sample.
        """
        started = time.monotonic()
        if dwell is None:
            step = sequence.steps[index]
            parts = _Parts(self, sequence, index, np.random.default_rng([self.seed, index]))
            stop = parts.measure(sequence, step.n_samples)
            if stop is not None:
                return self._abort(sequence, index, stop)
            self._pace(step.n_samples, sequence.sample_rate_hz, started)
            return parts.recording(0)
        current = sequence
        fs = sequence.sample_rate_hz
        parts = _Parts(self, sequence, index, _Streams(self.seed, index))
        added = 0
        while True:
            step = current.steps[index]
            stop = parts.measure(current, step.measure_start + step.n_measure)
            if stop is not None:
                return self._abort(current, index, stop, extended=added, parted=True)
            self._pace(parts.done, fs, started)  # each part takes its time, as on a live rig
            periods, most = dwell_periods(current, index)
            more = min(int(dwell(step, parts.recording(added))), most - periods)
            if more <= 0:  # never past max_dwell_s, whatever the callback asks
                break
            current = extend_step(current, index, more)
            added += more
        step = current.steps[index]
        stop = parts.measure(current, step.n_samples)
        if stop is not None:
            return self._abort(current, index, stop, extended=added, parted=True)
        self._pace(step.n_samples, fs, started)
        return parts.recording(added)

    def _pace(self, n: int, fs: float, started: float) -> None:
        if self.speed is not None:
            time.sleep(max(0.0, n / fs / self.speed - (time.monotonic() - started)))

    def _abort(
        self,
        sequence: StepSequence,
        index: int,
        stop: Stop,
        *,
        extended: int = 0,
        parted: bool = False,
    ) -> Recording:
        """Replay the step up to the violation, then ramp the command to zero."""
        step = sequence.steps[index]
        fs = sequence.sample_rate_hz
        at = step.start_sample + stop.index
        kept, down = stop_ramp(sequence.segments, at, step.n_ramp_down, fs)
        n_down = down.n_samples
        plan = self._plan(sequence, (*kept, down))
        n = stop.index + n_down + int(np.ceil(self.specimen.tau * fs))
        rng = _Streams(self.seed, index) if parted else None  # the samples the guard saw
        data, flags = self._measure(plan, sequence, step.start_sample, n, index, rng=rng)
        self.agonist_tension_n, self.agonist_step = data.pop(_AGONIST), index
        return Recording(
            index,
            fs,
            flags=tuple(sorted(flags | {"aborted"})),
            abort_reason=stop.reason,
            abort_index=stop.index,
            abort_kind=stop.kind,
            extended_periods=extended,
            **data,
        )


class _Streams:
    """The noise of a step played in parts: tension and position each from its own stream.

    :meth:`SensorModel.read` draws the tension's noise, then the position's;
    with one stream for each, the noise of a sample does not depend on how
    the step was cut into parts (a replay in one part after a stop draws what
    the parts drew).
    """

    def __init__(self, seed: int, index: int) -> None:
        self._streams = [np.random.default_rng([seed, index, k]) for k in (1, 2)]
        self._next = 0

    def standard_normal(self, n: int) -> np.ndarray:
        """Draw ``n`` values from the tension's stream, then (next call) the position's."""
        out = self._streams[self._next].standard_normal(n)
        self._next = 1 - self._next
        return out


class _Parts:
    """One step of the simulated rig, measured part by part, each part checked by a guard.

    The parts share the step's noise: a fixed dwell's one part draws exactly
    what a whole step always drew; a step played in parts draws from
    :class:`_Streams`, whatever the parts.
    """

    def __init__(self, rig: SimulatedRig, sequence: StepSequence, index: int, rng: Any) -> None:
        self.rig = rig
        self.index = index
        self.start = sequence.steps[index].start_sample
        self.fs = sequence.sample_rate_hz
        self.rng = rng
        self.done = 0
        self.data: dict[str, list[np.ndarray]] = {}
        self.flags: set[str] = set()

    def measure(self, sequence: StepSequence, upto: int) -> Stop | None:
        """Measure the step's samples ``[done, upto)`` on ``sequence``'s plan; a Stop on a limit."""
        n = upto - self.done
        if n <= 0:
            return None
        rig = self.rig
        plan = rig._plan(sequence)
        first = self.start + self.done
        data, flags = rig._measure(plan, sequence, first, n, self.index, rng=self.rng)
        agonist = data[_AGONIST]
        guard = SampleGuard(
            sequence.protocol.limits,
            alpha=sequence.alpha,
            command_mps=data["command_mps"],
            displacement_m=sequence.displacement(first, n),
            sample_rate_hz=self.fs,
        )
        slots = np.arange(n)
        rows = np.column_stack([data["tension_n"], data["position_m"], slots])
        stop = (
            guard.sent(n)
            or guard.receive(
                rows, data["time_s"], now_slot=slots, locate=lambda t, i: slots, agonist_n=agonist
            )
            or guard.finish()
        )
        if stop is not None:
            return Stop(stop.kind, self.done + stop.index, stop.reason)
        for name, values in data.items():
            self.data.setdefault(name, []).append(values)
        self.flags |= flags
        self.done = upto
        return None

    def recording(self, extended: int) -> Recording:
        """Return the samples measured so far as a Recording."""
        data = {name: np.concatenate(parts) for name, parts in self.data.items()}
        self.rig.agonist_tension_n, self.rig.agonist_step = data.pop(_AGONIST), self.index
        return Recording(
            self.index,
            self.fs,
            flags=tuple(sorted(self.flags)),
            extended_periods=extended,
            **data,
        )
