"""The safety guard both rigs share: limits checked on every sample that arrives.

A :class:`SampleGuard` watches one step. The rig tells it what it commanded
(:meth:`SampleGuard.sent`), hands it every chunk of measurements as it arrives
(:meth:`SampleGuard.receive`) and, as time passes, which samples should have
arrived by now (:meth:`SampleGuard.judge`). Each call returns ``None`` or a
:class:`Stop`, and once the guard has stopped it stays stopped. It stops:

- on a **limit** (``kind="limit"``): any received tension above
  ``max_tension_n`` or below the slack margin ``min_tension_n``, any agonist
  tension above ``max_agonist_tension_n`` (from a rig that knows it: the
  simulated rigs; a slack agonist is flagged ``slack``, not stopped), any
  commanded actuator velocity or displacement above its limit. Every row of
  every chunk is checked, wherever it lands (before the step, after it, on a slot already
  filled), and no earlier NaN, gap or disorder can switch the check off;
- on a **fault** (``kind="fault"``), when the stream no longer lets the limits
  be checked: a chunk that is not an (m, 3) array of numbers, a NaN or
  infinite value, time stamps running backwards, a measurement of a command
  not yet sent, more stray measurements (outside the step, or twice for one
  sample) than a gap's worth, a run of consecutive samples missing for longer
  than ``max_gap_s`` past their due time plus ``late_s`` (this is also how
  silence and a stream that lags by seconds are caught), or more dropped or
  late samples than the tolerated fractions.

After a stop both rigs ramp the command to zero with :func:`stop_ramp`.

The guard holds no clock: the rig converts its clock to sample slots. The
tolerances are :class:`StreamTolerance` (docs/lsl.md); a step the guard let
through has at most ``max_dropped_fraction`` of its samples missing and no
hole longer than ``max_gap_s``.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any, Literal

import numpy as np
from numpy.typing import NDArray

from ..excitation import Limits, Segment, ramp_down_from

__all__ = ["SampleGuard", "Stop", "StreamTolerance", "stop_ramp"]

#: Samples by which a measurement's place may run ahead of the commands sent (clock jitter).
_JITTER = 2
#: Columns of a measurement row, as they come over the rig stream.
MEASUREMENT_COLUMNS = ("tension_n", "position_m", "sample_index")


@dataclass(frozen=True)
class Stop:
    """Why the guard stopped a step.

    Attributes
    ----------
    kind : {"limit", "fault"}
        A safety limit was reached, or the stream no longer let the limits be checked.
    index : int
        Sample of the step at which it happened (clamped to the step).
    reason : str
        One line naming the limit or the fault.
    """

    kind: Literal["limit", "fault"]
    index: int
    reason: str


@dataclass(frozen=True)
class StreamTolerance:
    """What a live rig stream may do before the guard calls it a fault.

    Attributes
    ----------
    late_s : float
        A measurement is due this long after its sample time at the latest;
        one arriving later counts as late [s].
    max_gap_s : float
        Longest run of consecutive measurements that may be missing past
        ``late_s`` [s]; a longer one (silence, a stream lagging by more) is a fault.
    max_dropped_fraction : float
        Fraction of a step's samples that may be missing.
    max_late_fraction : float
        Fraction of a step's samples that may arrive late.
    """

    late_s: float = 0.5
    max_gap_s: float = 0.01
    max_dropped_fraction: float = 0.01
    max_late_fraction: float = 0.01

    def __post_init__(self) -> None:
        for name, low, high in (
            ("late_s", 0.0, 10.0),
            ("max_gap_s", 0.0, 10.0),
            ("max_dropped_fraction", 0.0, 0.5),
            ("max_late_fraction", 0.0, 0.5),
        ):
            value = getattr(self, name)
            if isinstance(value, bool) or not isinstance(value, (int, float)):
                raise ValueError(f"StreamTolerance.{name} must be a number, got {value!r}")
            if not low <= value <= high:
                raise ValueError(f"StreamTolerance.{name} must lie in [{low:g}, {high:g}]")


@dataclass
class _Counts:
    duplicate: int = 0
    stray: int = 0
    late: int = 0
    received: int = 0


@dataclass
class SampleGuard:
    """The safety state of one step: what was sent, what arrived, and whether it may go on.

    Parameters
    ----------
    limits : Limits
        The protocol's limits.
    alpha : float
        Decoupling gain: the agonist moves alpha times the antagonist.
    command_mps, displacement_m : ndarray
        The step's planned antagonist command [m/s] and displacement [m], one per sample.
    sample_rate_hz : float
        Sample rate [Hz].
    tolerance : StreamTolerance
        What the stream may do before it is a fault.

    Attributes
    ----------
    tension_n, position_m : ndarray
        The measurements placed so far (NaN where none arrived).
    echoed : ndarray
        The sample index each measurement carried (-1: none).
    received, late : ndarray of bool
        Which samples arrived, and which of them arrived late.
    arrival : ndarray
        When each sample arrived, in samples of the step (NaN: never).
    stop : Stop or None
        Set once the guard has stopped; it never clears.
    """

    limits: Limits
    alpha: float
    command_mps: NDArray[np.float64]
    displacement_m: NDArray[np.float64]
    sample_rate_hz: float
    tolerance: StreamTolerance = field(default_factory=StreamTolerance)

    def __post_init__(self) -> None:
        n = self.command_mps.shape[0]
        if self.command_mps.shape != (n,) or self.displacement_m.shape != (n,):
            raise ValueError("SampleGuard: command and displacement must be 1-D of equal length")
        self.n = n
        self.tension_n = np.full(n, np.nan)
        self.position_m = np.full(n, np.nan)
        self.echoed = np.full(n, -1.0)
        self.received = np.zeros(n, dtype=bool)
        self.late = np.zeros(n, dtype=bool)
        self.stop: Stop | None = None
        self.pushed = 0
        self.judged = 0  # samples [0, judged) are past their due time plus late_s
        self._run = 0  # missing samples at the end of the judged range
        self._last_stamp = -math.inf
        self._counts = _Counts()
        fs = self.sample_rate_hz
        self.gap_samples = int(math.floor(self.tolerance.max_gap_s * fs + 1e-9))
        self.max_missing = int(math.floor(self.tolerance.max_dropped_fraction * n + 1e-9))
        self.max_late = int(math.floor(self.tolerance.max_late_fraction * n + 1e-9))
        self._half_sample_s = 0.5 / fs
        self._late_samples = self.tolerance.late_s * fs
        self.arrival = np.full(n, np.nan)

    # -- what the rig tells the guard ----------------------------------------------------------

    def sent(self, upto: int) -> Stop | None:
        """Check the command samples ``[pushed, upto)`` and count them as sent; a Stop forbids it.

        A live rig checks with :meth:`allow` before it sends, and calls this
        once the samples are out, so a failed send is not counted.
        """
        stop = self.allow(upto)
        if stop is None:
            self.pushed = min(max(int(upto), self.pushed), self.n)
        return stop

    def allow(self, upto: int) -> Stop | None:
        """Check the command samples ``[pushed, upto)`` before they are sent; a Stop forbids it."""
        if self.stop is not None:
            return self.stop
        upto = min(max(int(upto), self.pushed), self.n)
        if upto > self.pushed:
            lo = self.pushed
            gain = max(1.0, abs(self.alpha))
            velocity = gain * np.abs(self.command_mps[lo:upto])
            displacement = gain * np.abs(self.displacement_m[lo:upto])
            lim = self.limits
            for values, limit, what in (
                (
                    velocity,
                    lim.max_velocity_mps,
                    "actuator velocity {:.4g} m/s above max_velocity_mps {:g} m/s",
                ),
                (
                    displacement,
                    lim.max_displacement_m,
                    "actuator displacement {:.4g} m above max_displacement_m {:g} m",
                ),
            ):
                bad = np.flatnonzero(~(values <= limit))
                if bad.size:
                    k = int(bad[0])
                    return self._halt("limit", lo + k, what.format(float(values[k]), limit))
        return None

    def receive(
        self,
        rows: Any,
        stamps: Any,
        *,
        now_slot: float | NDArray[np.float64],
        locate: Callable[[NDArray[np.float64], NDArray[np.float64]], NDArray[np.int64]],
        agonist_n: NDArray[np.float64] | None = None,
    ) -> Stop | None:
        """Take one chunk of measurements as it arrived.

        Parameters
        ----------
        rows : array_like
            (m, 3): tension [N], position [m], echoed sample index, as received.
        stamps : array_like
            (m,) time stamps on the rig's clock [s], as received.
        now_slot : float or ndarray
            The time of arrival, in samples of the step (sample k is due at
            k), for the chunk or for each row.
        locate : callable
            ``locate(stamps, echoed) -> slots``: the step sample of each row
            (any integer; outside ``[0, n)`` is outside the step).
        agonist_n : ndarray, optional
            (m,): the agonist's tension [N] at each row, from a rig that knows it
            (a simulated one; a live rig's stream carries the antagonist's only).
            Checked with the measured tension, row by row, against
            ``max_agonist_tension_n``; a value that is not finite is a limit too.

        Returns
        -------
        Stop or None
        """
        if self.stop is not None:
            return self.stop
        parsed = self._parse(rows, stamps)
        if isinstance(parsed, Stop):
            return parsed
        values, times = parsed
        if values.shape[0] == 0:
            return None
        tension = values[:, 0]
        slots = np.asarray(locate(times, values[:, 2]))
        near = np.clip(slots, 0, max(self.n - 1, 0)).astype(int)
        # limits first, on every row, wherever it lands
        stop = self._limits(tension, near, agonist_n)
        if stop is not None:
            return stop
        # a measurement of a command not sent yet: the stream's clock or indices are wrong (a
        # sample of jitter is allowed, and counts as stray)
        future = np.flatnonzero(slots >= self.pushed + _JITTER)
        if future.size:
            k = int(slots[future[0]])
            return self._halt(
                "fault", k, f"a measurement for sample {k}, whose command was not yet sent"
            )
        inside = (slots >= 0) & (slots < self.pushed)
        k_in = slots[inside].astype(int)
        unique, first_rows = np.unique(k_in, return_index=True)
        fresh = ~self.received[unique]
        take = np.flatnonzero(inside)[first_rows[fresh]]
        k_new = unique[fresh]
        c = self._counts
        c.stray += int(np.count_nonzero(~inside))
        c.duplicate += int(k_in.size - k_new.size)
        if c.stray + c.duplicate > max(self.gap_samples, 1):
            return self._halt(
                "fault",
                int(near[-1]),
                f"a flood: {c.stray} measurements outside the step and {c.duplicate} "
                "repeated for one sample",
            )
        self.tension_n[k_new] = values[take, 0]
        self.position_m[k_new] = values[take, 1]
        self.echoed[k_new] = values[take, 2]
        self.received[k_new] = True
        arrived = np.broadcast_to(np.asarray(now_slot, dtype=float), slots.shape)[take]
        self.arrival[k_new] = arrived
        late = arrived - k_new > self._late_samples
        self.late[k_new[late]] = True
        c.received += int(k_new.size)
        c.late += int(np.count_nonzero(late))
        if c.late > self.max_late:
            return self._halt(
                "fault",
                int(k_new[late][-1]),
                f"{c.late} measurements arrived more than late_s {self.tolerance.late_s:g} s "
                f"after they were due (at most {self.max_late} of {self.n} may)",
            )
        return None

    def judge(self, now_slot: float) -> Stop | None:
        """Judge the samples due more than ``late_s`` before ``now_slot``: gaps and drops."""
        if self.stop is not None:
            return self.stop
        horizon = min(self._horizon(now_slot), self.n)
        if horizon <= self.judged:
            return None
        got = self.received[self.judged : horizon]
        # longest run of missing samples, carried over from the last call
        marks = np.flatnonzero(got)
        if marks.size == 0:
            longest = run = self._run + got.size
        else:
            head = self._run + int(marks[0])
            inner = int(np.max(np.diff(marks)) - 1) if marks.size > 1 else 0
            run = got.size - 1 - int(marks[-1])
            longest = max(head, inner, run)
        start = self.judged
        self.judged, self._run = horizon, run
        if longest > self.gap_samples:
            return self._halt(
                "fault",
                start,
                f"no measurement for {longest} consecutive samples "
                f"({longest / self.sample_rate_hz:.3g} s, more than max_gap_s "
                f"{self.tolerance.max_gap_s:g} s) past late_s {self.tolerance.late_s:g} s",
            )
        missing = horizon - int(np.count_nonzero(self.received[:horizon]))
        if missing > self.max_missing:
            return self._halt(
                "fault",
                horizon - 1,
                f"{missing} of {self.n} measurements missing (at most {self.max_missing} may be)",
            )
        return None

    def finish(self) -> Stop | None:
        """Judge the whole step, once nothing more will be waited for."""
        return self.judge(math.inf)

    def fault(self, reason: str) -> Stop:
        """Stop for a fault the rig saw itself (e.g. its stream was lost)."""
        if self.stop is not None:
            return self.stop
        return self._halt("fault", self.judged, reason)

    # -- what the guard reports ----------------------------------------------------------------

    @property
    def complete(self) -> bool:
        """True once every sample arrived (nothing more to wait for)."""
        return self._counts.received >= self.n

    def statistics(self) -> dict[str, int]:
        """Return the counts for the archive: received, dropped, late, duplicate, stray."""
        c = self._counts
        return {
            "samples_expected": int(self.n),
            "samples_received": int(c.received),
            "samples_dropped": int(self.n - c.received),
            "samples_late": int(c.late),
            "samples_duplicate": int(c.duplicate),
            "samples_stray": int(c.stray),
        }

    # -- internals -----------------------------------------------------------------------------

    def _limits(
        self,
        tension: NDArray[np.float64],
        near: NDArray[np.int64],
        agonist_n: NDArray[np.float64] | None,
    ) -> Stop | None:
        """Stop at the first row whose tension, or agonist tension, breaks a limit."""
        lim = self.limits
        high = np.flatnonzero(tension > lim.max_tension_n)
        low = np.flatnonzero(tension < lim.min_tension_n)
        agonist = np.empty(0, dtype=np.int64)
        if agonist_n is not None:
            agonist_n = np.asarray(agonist_n, dtype=float)
            if agonist_n.shape != tension.shape:
                raise ValueError(
                    f"SampleGuard: {agonist_n.shape} agonist tensions for {tension.size} rows"
                )
            # (not finite, -inf included, is a limit too: the check cannot be made)
            agonist = np.flatnonzero(~((agonist_n <= lim.agonist_max_n) & (agonist_n > -np.inf)))
        if not (high.size or low.size or agonist.size):
            return None
        first = min(high[:1].tolist() + low[:1].tolist() + agonist[:1].tolist())
        value = float(tension[first])
        if value > lim.max_tension_n:
            why = f"tension {value:.4g} N above max_tension_n {lim.max_tension_n:g} N"
        elif value < lim.min_tension_n:
            why = (
                f"tension {value:.4g} N below the slack margin min_tension_n "
                f"{lim.min_tension_n:g} N"
            )
        else:
            assert agonist_n is not None
            ag = float(agonist_n[first])
            if not math.isfinite(ag):
                why = f"agonist tension not finite ({ag})"
            else:
                why = (
                    f"agonist tension {ag:.4g} N above max_agonist_tension_n "
                    f"{lim.agonist_max_n:g} N"
                )
        return self._halt("limit", int(near[first]), why)

    def _horizon(self, now_slot: float) -> int:
        """Return the first sample not yet due more than ``late_s`` before ``now_slot``."""
        if now_slot == math.inf:
            return self.n
        return int(math.ceil(min(max(now_slot - self._late_samples, 0.0), self.n)))

    def _halt(self, kind: Literal["limit", "fault"], index: int, reason: str) -> Stop:
        self.stop = Stop(kind, int(min(max(index, 0), max(self.n - 1, 0))), reason)
        return self.stop

    def _parse(self, rows: Any, stamps: Any) -> tuple[np.ndarray, np.ndarray] | Stop:
        """Check a chunk's form: (m, 3) finite numbers with m increasing time stamps."""
        at = min(self.judged, max(self.n - 1, 0))
        try:
            values = np.asarray(rows)
            times = np.asarray(stamps)
        except (ValueError, TypeError, OverflowError):
            return self._halt("fault", at, "a measurement chunk of ragged or unreadable rows")
        if values.size == 0 and times.size == 0:
            return np.empty((0, 3)), np.empty(0)
        if values.dtype.kind not in "fiu" or times.dtype.kind not in "fiu":
            return self._halt(
                "fault", at, f"measurements that are not numbers ({values.dtype.kind!r} data)"
            )
        if values.ndim != 2 or values.shape[1] != len(MEASUREMENT_COLUMNS):
            return self._halt(
                "fault",
                at,
                f"measurements of shape {values.shape}, expected (m, 3): "
                f"{', '.join(MEASUREMENT_COLUMNS)}",
            )
        if times.shape != (values.shape[0],):
            return self._halt(
                "fault", at, f"{times.size} time stamps for {values.shape[0]} measurements"
            )
        values = values.astype(float, copy=False)
        times = times.astype(float, copy=False)
        bad = ~np.isfinite(values)
        if bad.any():
            row, col = np.argwhere(bad)[0]
            return self._halt(
                "fault",
                at,
                f"a non-finite {MEASUREMENT_COLUMNS[col]} ({float(values[row, col])}) in the "
                "rig stream",
            )
        if not np.all(np.isfinite(times)):
            return self._halt("fault", at, "a non-finite time stamp in the rig stream")
        # against the latest stamp so far, not just the neighbour: a slow drift back counts too
        latest = np.maximum.accumulate(np.concatenate(([self._last_stamp], times)))[:-1]
        with np.errstate(all="ignore"):  # absurd stamps differ by inf: still backwards or not
            back = times - latest
        if np.any(back < -self._half_sample_s):
            step = float(-back.min())
            return self._halt("fault", at, f"time stamps ran backwards by {step:.3g} s")
        self._last_stamp = max(self._last_stamp, float(times.max()))
        return values, times


def stop_ramp(
    segments: tuple[Segment, ...], sample: int, n_min: int, fs: float
) -> tuple[tuple[Segment, ...], Segment]:
    """Ramp the command's amplitude to zero from global ``sample``, ending at rest.

    The ramp lasts at least ``n_min`` samples, and as many more (less than half
    a period) as bring its end to a zero of the sine, where the velocity of a
    vanishing amplitude is zero too: the actuators end the ramp at rest, not at
    the ramp's slope.

    Returns
    -------
    kept : tuple of Segment
        The planned segments before ``sample``, the last one cut at it.
    ramp : Segment
        The ramp, phase-continuous with the command it replaces.
    """
    kept, ramp = ramp_down_from(segments, sample, n_min, fs)
    if ramp.omega <= 0.0 or ramp.d0 == 0.0:
        return kept, ramp
    end = ramp.phase + ramp.omega * ramp.n_samples / fs
    to_zero = (-end) % math.pi  # [rad] to the next zero of sin
    extra = int(round(to_zero * fs / ramp.omega))
    return ramp_down_from(segments, sample, ramp.n_samples + extra, fs)
