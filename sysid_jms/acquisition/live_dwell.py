"""An adaptive dwell on a live rig: the window grows while its stopping rule runs beside the stream.

A live rig sends each command ``lead_s`` before it is due and cannot wait: the
stream must never run dry mid-sine. So the dwell callback (``dwell(step,
recording) -> periods``, :data:`~sysid_jms.acquisition.base.DwellCallback`)
runs in a worker thread on the measurements received so far, and its answer
decides the boundary (the window's end, in whole periods) the question was
asked about. The send loop asks :meth:`LiveDwell.update` on every pass and
never waits for the worker:

- **Ask.** A question about the current boundary goes to the worker once the
  loop is ``budget`` seconds from having to send the boundary's sample, and the
  window has at least one period of data received. The budget is the rig's
  ``decide_s``, or, if longer, twice what the rule may take: the step's
  slowest answer so far, or :data:`COST_S` per sample of the window (the
  rule's time grows with the window).
- **Answer in time** (before the loop needs the boundary's sample): 0 ramps down
  at the boundary as planned; ``m`` periods grow the plan to the boundary plus
  ``m`` (cut to ``max_dwell_s``), phase-continuously
  (:func:`~sysid_jms.excitation.sequence.extend_step`).
- **Late** (no answer, or not asked for lack of data, when the loop needs the
  boundary's sample): the step measures on by one chunk (``chunk_periods``, cut
  to ``max_dwell_s``); at ``max_dwell_s`` it ramps down. The answer, when it
  comes, decides the boundary reached by then: stop there, or grow to the asked
  boundary plus ``m`` if that is further. So a late answer never stops a step
  before its rule said so, and a rule that is always late measures to
  ``max_dwell_s`` (never further). The worker runs at a lower priority (Linux),
  so that a busy machine serves the stream first.

Until a boundary is decided, no command past it is sent, and every command sent
is checked first by the step's guard, which grows with the plan
(:class:`GrowingGuard`). The rig waits for an outstanding answer only once the
step's last sample is in (between steps, the command at rest); a step that
reached ``max_dwell_s`` without a stop answer is asked once more then, on its
whole window, so that its stop reason is the rule's (``target``) when the rule
agrees, as on the simulated rig.
"""

from __future__ import annotations

import contextlib
import math
import os
import sys
import threading
import time
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from ..exceptions import RigError
from ..excitation import Step, StepSequence
from ..excitation.sequence import dwell_periods, extend_step
from .base import DwellCallback, Recording
from .safety import SampleGuard

__all__ = ["ANSWER_TIMEOUT_S", "COST_S", "GrowingGuard", "LiveDwell"]

#: Longest wait [s] for an outstanding answer once a step has ended (a rule that hangs).
ANSWER_TIMEOUT_S = 60.0
#: What the rule may take [s per sample of the window]: the FRF estimate measured about
#: 3 us a sample on long windows on the loaded 2-core test machine (116 ms on an 8 s window
#: at 5 kHz), and up to 4.4 us in a live sweep (176 ms on 8 s at 80 Hz), the first call at a
#: window length (which builds the estimator's plan) included. Not taken from the answers
#: themselves: a short window's time is mostly fixed overhead, which does not scale.
COST_S = 5e-6


#: The guard's per-sample arrays and what an unseen sample holds in each.
_FILLS = (
    ("tension_n", np.nan),
    ("position_m", np.nan),
    ("echoed", -1.0),
    ("received", False),
    ("late", False),
    ("arrival", np.nan),
    ("command_mps", 0.0),
    ("displacement_m", 0.0),
)


class GrowingGuard(SampleGuard):
    """A :class:`SampleGuard` whose step can grow before its commands past the old plan are sent.

    Everything the guard has seen stays: the samples received, the judged
    range, the counts, the time stamps' order. The tolerated fractions
    (dropped, late) become those of the longer step, as for a step planned
    that long. The arrays are views of buffers that double as they fill, so a
    growth costs the new samples, not the step's (a long dwell grows by many
    chunks).
    """

    def grow(self, start: int, command_mps: np.ndarray, displacement_m: np.ndarray) -> None:
        """Replace the plan from sample ``start`` on: its command [m/s] and displacement [m].

        Raises
        ------
        RigError
            If the new plan would change a command already sent (``start`` before
            the samples sent), or be shorter than the old one.
        """
        n = start + command_mps.shape[0]
        if command_mps.ndim != 1 or displacement_m.shape != command_mps.shape:
            raise RigError("a grown plan needs one command and one displacement per sample")
        if not self.pushed <= start <= self.n <= n:
            raise RigError(
                f"a step's plan may only grow past the commands sent: from sample {start} to "
                f"{n}, with {self.pushed} sent of {self.n}"
            )
        buffers: dict[str, np.ndarray] = getattr(self, "_buffers", {})
        if not buffers or n > buffers["tension_n"].size:
            size = max(n, 2 * self.n)
            for name, fill in _FILLS:
                old = getattr(self, name)
                buffer = np.full(size, fill, dtype=old.dtype)
                buffer[: self.n] = old
                buffers[name] = buffer
            self._buffers = buffers
        for name, _ in _FILLS:  # a buffer past n holds its fill: the guard writes below n only
            setattr(self, name, buffers[name][:n])
        self.command_mps[start:] = command_mps
        self.displacement_m[start:] = displacement_m
        self.n = n
        tol = self.tolerance
        self.max_missing = int(math.floor(tol.max_dropped_fraction * n + 1e-9))
        self.max_late = int(math.floor(tol.max_late_fraction * n + 1e-9))


def _yield_cpu() -> None:
    """Lower this thread's priority (Linux: a thread's nice value), so a busy CPU serves the stream.

    Best effort: where it cannot be done, the thread runs as it is (a late answer is
    handled; a stalled stream would not be).
    """
    native = getattr(threading, "get_native_id", None)
    setter = getattr(os, "setpriority", None)
    if native is not None and setter is not None and sys.platform.startswith("linux"):
        with contextlib.suppress(OSError):
            setter(os.PRIO_PROCESS, native(), min(os.getpriority(os.PRIO_PROCESS, 0) + 10, 19))


@dataclass
class _Question:
    """One question in the worker: the boundary it is about (in whole periods) and its answer."""

    periods: int
    done: threading.Event = field(default_factory=threading.Event)
    result: Any = None
    error: BaseException | None = None
    seconds: float = 0.0


class LiveDwell:
    """One step of a live rig, its plan grown by an adaptive dwell without stalling the stream.

    Parameters
    ----------
    sequence : StepSequence
        The sweep's plan as it stands.
    index : int
        The step.
    dwell : callable or None
        The sweep's dwell callback; None for a fixed dwell (nothing to decide).
    budget_s : float
        Seconds before the boundary's sample must be sent that a question is asked, at least.

    Attributes
    ----------
    view : StepSequence
        The step alone as grown so far (the sweep's plan grown by :attr:`added`
        periods at the step holds the same step: :func:`extend_step`).
    added : int
        Whole periods added to the step's measurement.
    final : bool
        Whether the step's end is decided (its ramp down may be sent).
    asked, late : int
        Questions asked, and boundaries passed without an answer.
    slowest_s : float
        This step's slowest answer [s].
    """

    def __init__(
        self,
        sequence: StepSequence,
        index: int,
        dwell: DwellCallback | None,
        *,
        budget_s: float,
    ) -> None:
        # The step alone, its segments kept where they are in the sweep: the decisions and
        # growths work on it, so a growth costs the same in a sweep of 10 steps or 10 000
        # (growing the whole plan rebuilds every later step: 0.46 s at 10 000 steps).
        self._view = StepSequence(
            sequence.protocol,
            (sequence.steps[index],),
            sequence.segments[3 * index : 3 * index + 3],
        )
        self.index = index
        self.dwell = dwell
        self.budget_s = budget_s
        self.chunk = sequence.protocol.timing.chunk_periods
        self.added = 0
        self.final = dwell is None
        self.stopped = False  # the rule (through the callback) said stop
        self.asked = 0
        self.late = 0
        self._question: _Question | None = None
        self.slowest_s = 0.0
        self._start = sequence.steps[index].start_sample
        self._changed = sequence.steps[index].n_samples  # where the plan changed: nowhere

    # -- the plan ------------------------------------------------------------------------------

    @property
    def view(self) -> StepSequence:
        """The step alone as grown so far: a plan of one step, its samples where they are."""
        return self._view

    @property
    def step(self) -> Step:
        """The step as grown so far."""
        return self._view.steps[0]

    @property
    def boundary(self) -> int:
        """The measurement window's end as it stands (sample of the step)."""
        step = self.step
        return step.measure_start + step.n_measure

    def command(self) -> np.ndarray:
        """Return the step's antagonist command [m/s] on the plan as it stands."""
        return self._view.command(self._start, self.step.n_samples)

    def displacement(self) -> np.ndarray:
        """Return the step's antagonist displacement [m] on the plan as it stands."""
        return self._view.displacement(self._start, self.step.n_samples)

    def limit(self, upto: int) -> int:
        """Return how many commands may be sent: none past an undecided boundary."""
        return upto if self.final else min(upto, self.boundary)

    def _periods(self) -> tuple[int, int]:
        return dwell_periods(self._view, 0)

    def _grow(self, periods: int) -> bool:
        if periods <= 0:
            return False
        self._changed = min(self._changed, self.boundary)  # the plan differs from here on
        # (the window's end is an absolute target: growing by 2 then 3 periods is growing by 5)
        self._view = extend_step(self._view, 0, periods)
        self.added += periods
        return True

    def grown(self) -> tuple[int, np.ndarray, np.ndarray]:
        """Return where the plan changed since the last call, and its command and displacement.

        For :meth:`GrowingGuard.grow`: the step's sample, then the command [m/s]
        and displacement [m] from it to the step's new end.
        """
        n = self.step.n_samples
        at, self._changed = self._changed, n
        first = self._start + at
        return at, self._view.command(first, n - at), self._view.displacement(first, n - at)

    # -- the send loop's question ----------------------------------------------------------------

    def update(self, guard: SampleGuard, want: int, fs: float) -> bool:
        """Advance the decision, never waiting; return whether the plan grew.

        Parameters
        ----------
        guard : SampleGuard
            The step's guard (what has been received so far).
        want : int
            The commands the loop would have sent by now without a boundary.
        fs : float
            Sample rate [Hz].

        Raises
        ------
        BaseException
            Whatever the dwell callback raised (the rig then ramps down).
        """
        if self.final:
            return False
        grew = False
        q = self._question
        if q is not None and q.done.is_set():
            grew = self._apply(q)
        periods, most = self._periods()
        if not self.final and periods >= most:
            self.final = True  # at max_dwell_s: the ramp down follows, whatever the answer
        if self.final:
            return grew
        if self._question is None and want + self._budget() * fs >= self.boundary:
            self._ask(guard)
        if want <= self.boundary:
            return grew
        q = self._question
        if q is not None and q.done.is_set():  # answered since the pass began
            grew |= self._apply(q)
            periods, most = self._periods()
            self.final = self.final or periods >= most
        if not self.final and want > self.boundary:
            self.late += 1  # no answer in time: one chunk more, within max_dwell_s
            grew |= self._grow(min(self.chunk, most - periods))
        return grew

    def _budget(self) -> float:
        n = self.step.n_measure
        return max(self.budget_s, 2.0 * self.slowest_s, 2.0 * COST_S * n)

    def _apply(self, q: _Question) -> bool:
        """Take an answer: stop at the boundary reached, or grow to the asked one plus ``m``."""
        self._question = None
        self.slowest_s = max(self.slowest_s, q.seconds)
        if q.error is not None:
            raise q.error
        more = int(q.result)
        if more <= 0:
            self.final = self.stopped = True
            return False
        periods, most = self._periods()
        return self._grow(min(q.periods + more, most) - periods)

    def _cut(self, guard: SampleGuard, upto: int) -> int:
        """Return the end of the samples so far: those judged, then the unbroken run after them."""
        got = guard.received
        lo = min(guard.judged, upto)
        gaps = np.flatnonzero(~got[lo:upto])
        return min(lo + int(gaps[0]) if gaps.size else upto, guard.pushed)

    def snapshot(self, guard: SampleGuard, *, upto: int | None = None) -> Recording:
        """Return the step's samples so far, up to the window's end (or ``upto``).

        The samples judged (due more than ``late_s`` ago; a missing one stays
        NaN, and the rule sees it), then the unbroken run received after them;
        samples still on their way are left out.
        """
        cut = self._cut(guard, min(self.boundary if upto is None else upto, guard.n))
        fs = self._view.sample_rate_hz
        u = guard.command_mps[:cut]
        got = guard.received[:cut]
        flags = [
            name
            for name, seen in (("dropped", not got.all()), ("late", guard.late[:cut].any()))
            if seen
        ]
        return Recording(
            self.index,
            fs,
            (self._start + np.arange(cut)) / fs,
            u.copy(),
            self._view.alpha * u,
            guard.tension_n[:cut].copy(),
            guard.position_m[:cut].copy(),
            tuple(flags),
            extended_periods=self.added,
        )

    def _ask(self, guard: SampleGuard) -> None:
        """Ask the callback about the current boundary in a worker, if a period of data is in."""
        step = self.step
        period = self._view.sample_rate_hz / step.frequency_hz
        if self._cut(guard, self.boundary) - step.measure_start < period:
            return  # not a period of the window yet: asked on a later pass (or late)
        recording = self.snapshot(guard)
        q = _Question(self._periods()[0])
        dwell = self.dwell
        assert dwell is not None

        def work() -> None:
            _yield_cpu()
            began = time.monotonic()
            try:
                q.result = dwell(step, recording)
            except BaseException as exc:  # handed to the send loop, which ramps down
                q.error = exc
            finally:
                q.seconds = time.monotonic() - began
                q.done.set()

        self._question = q
        self.asked += 1
        threading.Thread(target=work, name="sysid-jms-dwell", daemon=True).start()

    # -- after the step ------------------------------------------------------------------------

    def close(self, guard: SampleGuard | None) -> None:
        """Wait for an outstanding answer; with ``guard`` (a completed step), settle its reason.

        A completed step that reached ``max_dwell_s`` without a stop answer is
        asked once more, on its whole window, so the callback records why it
        stopped. Call it once the step's last sample is in. It never raises and
        waits at most :data:`ANSWER_TIMEOUT_S` for each answer: the step's
        samples are in, and a rule that hangs or fails then must not lose them
        (or, for a stopped step, the stop's cause). Without an answer a
        completed step keeps no stop reason of the rule's, and the sweep
        records it as ``max_dwell``, where it ended.
        """
        q = self._question
        if q is not None:
            self._question = None
            if not q.done.wait(ANSWER_TIMEOUT_S) or guard is None:
                return  # a stopped step: its cause is what matters, not the rule's answer
            try:
                self._apply(q)
            except Exception:  # noqa: BLE001 - the step is complete: keep it, reason max_dwell
                return
        if guard is None or self.dwell is None or self.stopped:
            return
        step = self.step
        window = self.snapshot(guard)
        self.asked += 1
        box: dict[str, Any] = {}

        def ask() -> None:
            try:
                box["answer"] = self.dwell(step, window)  # type: ignore[misc]
            except Exception as exc:  # noqa: BLE001 - recorded as max_dwell, below
                box["error"] = exc

        worker = threading.Thread(target=ask, name="sysid-jms-dwell", daemon=True)
        worker.start()
        worker.join(ANSWER_TIMEOUT_S)
        if "answer" in box:
            self._apply(_Question(self._periods()[0], result=box["answer"]))

    def statistics(self) -> dict[str, int | float]:
        """Return the archive's ``rig_*`` attributes: questions, late boundaries, slowest answer."""
        return {
            "dwell_questions": self.asked,
            "dwell_late": self.late,
            "dwell_slowest_s": float(self.slowest_s),
        }
