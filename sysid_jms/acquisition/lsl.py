"""Live sweeps over Lab Streaming Layer: the LSL rig adapter.

Streams (see docs/lsl.md). For a rig named NAME (default ``sysid_jms_rig``):

- ``NAME_command`` (toolkit -> rig), type ``JMSCommand``, 3 float64 channels at
  the sweep's sample rate: ``antagonist_command_mps``, ``agonist_command_mps``,
  ``sample_index``. Each sample's LSL timestamp is the time it is due at the
  actuators; samples are sent ``lead_s`` ahead of that time.
- ``NAME_markers`` (toolkit -> rig), type ``Markers``, 1 string channel:
  ``step_start I F_HZ``, ``step_end I``, ``abort REASON``, ``sweep_end``.
- ``NAME_measurements`` (rig -> toolkit), type ``JMSMeasurement``, 3 float64
  channels: ``tension_n``, ``position_m``, ``sample_index`` (the command sample
  applied), each timestamped when it was measured.

The toolkit maps each measurement's timestamp to its own clock with LSL's clock
offset (``time_correction``) and places it on the step's sample grid; the rig's
echoed index refines that offset when it agrees with the time stamps to within
2 ms (see ``LslRig._slots``), and a disagreeing index is counted. Every
chunk that arrives goes through the step's
:class:`~sysid_jms.acquisition.safety.SampleGuard`: a limit, or a stream that
no longer lets the limits be checked (a NaN, a gap, a wrong shape, time
running backwards, a flood, silence, too many dropped or late samples), stops
the step: the rig is told to hold still (``abort`` marker), the command is
ramped to zero, and the step's record carries the cause. Missing samples stay
NaN and are counted. The emulator that serves the simulated elbow over these
streams is :mod:`sysid_jms.acquisition.emulator`.
"""

from __future__ import annotations

import contextlib
import ctypes
import math
import os
import time
import uuid
from typing import Any

import numpy as np

from ..exceptions import MissingExtraError, RigError
from ..excitation import StepSequence, sample_segments
from .base import DwellCallback, Recording, Rig
from .live_dwell import GrowingGuard, LiveDwell
from .safety import SampleGuard, Stop, StreamTolerance, stop_ramp

__all__ = ["DEFAULT_RIG_NAME", "LslRig", "import_pylsl"]

DEFAULT_RIG_NAME = "sysid_jms_rig"
#: Largest clock error [s] that the echoed sample indices correct (see LslRig._slots).
_SNAP_S = 0.002


def import_pylsl() -> Any:
    """Import pylsl, or say how to install the extra that brings it.

    Raises
    ------
    MissingExtraError
        If pylsl (or its bundled liblsl) cannot be loaded.
    """
    try:
        import pylsl
    except (ImportError, RuntimeError, OSError) as exc:
        raise MissingExtraError(
            "the LSL rig needs pylsl: pip install 'sysid_jms[lsl]' "
            f"(its wheel bundles liblsl, which needs glibc 2.35 or newer) [{exc}]"
        ) from None
    _quiet_liblsl(pylsl)
    return pylsl


#: liblsl's configuration when the lab has none: its log (INFO and ERR lines on stderr,
#: such as "Loaded default config" or "Stream transmission broke off") off; only a
#: fatal error is printed. What the toolkit has to say about a stream, it says itself.
_QUIET_CONFIG = b"[log]\nlevel = -3\n"

#: Where liblsl looks for a configuration file (besides the file $LSLAPICFG names).
_CONFIG_FILES = ("lsl_api.cfg", "~/lsl_api/lsl_api.cfg", "/etc/lsl_api/lsl_api.cfg")


def _quiet_liblsl(pylsl: Any) -> None:
    """Keep liblsl's log lines out of the terminal, unless the lab configures liblsl itself.

    liblsl reads its configuration once, at its first use; this must come
    before. A configuration file of the lab's own ($LSLAPICFG, or one of
    :data:`_CONFIG_FILES`) is left to rule, network settings and log level
    alike (add ``[log]`` ``level = -3`` to it to quiet liblsl).
    """
    if os.environ.get("LSLAPICFG") or any(
        os.path.exists(os.path.expanduser(p)) for p in _CONFIG_FILES
    ):
        return
    library = getattr(getattr(pylsl, "lib", None), "lib", None)  # the ctypes CDLL of liblsl
    setter = getattr(library, "lsl_set_config_content", None)
    if setter is not None:
        with contextlib.suppress(OSError, ctypes.ArgumentError):  # then its log stays on
            setter(_QUIET_CONFIG)


def _channels(info: Any, labels: list[tuple[str, str]]) -> None:
    """Describe a stream's channels (label and unit) in its LSL meta-data."""
    chans = info.desc().append_child("channels")
    for label, unit in labels:
        ch = chans.append_child("channel")
        ch.append_child_value("label", label)
        ch.append_child_value("unit", unit)


class LslRig(Rig):
    """A real rig (or the emulator) on the other end of LSL streams.

    Parameters
    ----------
    name : str, optional
        Rig name: the prefix of the three streams.
    resolve_timeout_s : float, optional
        How long to wait for the rig's measurement stream.
    lead_s : float, optional
        How far ahead of their due time command samples are sent.
    tolerance : StreamTolerance, optional
        What the rig stream may do before it is a fault: how late a
        measurement may be, the longest gap, the dropped and late fractions.
    decide_s : float, optional
        An adaptive dwell's least time to answer [s]: the question about a
        window's end is asked this long (or twice what the rule may take on
        the window, if longer) before the command stream needs the answer
        (docs/lsl.md).
    pylsl : module, optional
        The LSL binding (default: ``import pylsl``); tests pass a stand-in.
    """

    kind = "lsl"
    extends = True

    def __init__(
        self,
        name: str = DEFAULT_RIG_NAME,
        *,
        resolve_timeout_s: float = 15.0,
        lead_s: float = 0.25,
        tolerance: StreamTolerance | None = None,
        decide_s: float = 0.1,
        pylsl: Any = None,
    ) -> None:
        self.pylsl = pylsl if pylsl is not None else import_pylsl()
        self.name = name
        self.resolve_timeout_s = resolve_timeout_s
        self.lead_s = lead_s
        self.tolerance = tolerance or StreamTolerance()
        if not (isinstance(decide_s, (int, float)) and 0.0 <= decide_s <= 10.0):
            raise ValueError(f"LslRig.decide_s must lie in [0, 10] s, got {decide_s!r}")
        self.decide_s = float(decide_s)
        self._outlet: Any = None
        self._markers: Any = None
        self._inlet: Any = None
        self._opened_for: Any = None  # the protocol the streams were opened for
        self._correction = 0.0
        self._correction_at = -math.inf

    def describe(self) -> dict[str, Any]:
        """Return the rig's description (stream names and timing settings)."""
        t = self.tolerance
        return {
            "kind": self.kind,
            "name": self.name,
            "streams": [
                f"{self.name}_command",
                f"{self.name}_markers",
                f"{self.name}_measurements",
            ],
            "lead_s": self.lead_s,
            "decide_s": self.decide_s,
            "late_s": t.late_s,
            "max_gap_s": t.max_gap_s,
            "max_dropped_fraction": t.max_dropped_fraction,
            "max_late_fraction": t.max_late_fraction,
        }

    def start(self, sequence: StepSequence) -> None:
        """Open the streams and find the rig's measurement stream, checking its form."""
        self._open(sequence)

    def _open(self, sequence: StepSequence) -> None:
        # the same sweep keeps its streams: an adaptive dwell's extended plan is a new
        # StepSequence of the same protocol (reopening would cost the next step its start)
        if self._opened_for is sequence.protocol:
            return
        self.close()
        lsl = self.pylsl
        p = sequence.protocol
        info = lsl.StreamInfo(
            f"{self.name}_command",
            "JMSCommand",
            3,
            sequence.sample_rate_hz,
            lsl.cf_double64,
            f"sysid_jms-{uuid.uuid4().hex[:12]}",
        )
        _channels(
            info,
            [
                ("antagonist_command_mps", "m/s"),
                ("agonist_command_mps", "m/s"),
                ("sample_index", ""),
            ],
        )
        info.desc().append_child_value("alpha", repr(p.alpha))
        info.desc().append_child_value("pretension_n", repr(p.pretension_n))
        info.desc().append_child_value("protocol", p.name)
        self._outlet = lsl.StreamOutlet(info, chunk_size=32, max_buffered=360)
        minfo = lsl.StreamInfo(
            f"{self.name}_markers",
            "Markers",
            1,
            lsl.IRREGULAR_RATE,
            lsl.cf_string,
            f"sysid_jms-m-{uuid.uuid4().hex[:12]}",
        )
        self._markers = lsl.StreamOutlet(minfo)
        found = lsl.resolve_byprop("name", f"{self.name}_measurements", 1, self.resolve_timeout_s)
        if not found:
            self.close()
            raise RigError(
                f"no LSL stream {self.name}_measurements found within "
                f"{self.resolve_timeout_s:g} s: is the rig (or sysid-jms rig-emulator) running?"
            )
        self._check_form(found[0], sequence.sample_rate_hz)
        self._inlet = lsl.StreamInlet(found[0], max_buflen=360, recover=False)
        try:
            self._inlet.open_stream(timeout=self.resolve_timeout_s)
        except (RuntimeError, OSError) as exc:  # pylsl's errors (a timeout, a lost stream)
            self.close()
            raise RigError(
                f"the rig stream {self.name}_measurements was found but did not open within "
                f"{self.resolve_timeout_s:g} s ({type(exc).__name__}); nothing was commanded"
            ) from None
        self._time_correction(force=True)
        self._opened_for = sequence.protocol

    def _check_form(self, info: Any, fs: float) -> None:
        """Refuse, before anything is commanded, a measurement stream of the wrong form."""
        lsl = self.pylsl
        name = f"{self.name}_measurements"
        count = info.channel_count()
        fmt = info.channel_format()
        rate = info.nominal_srate()
        numeric = {lsl.cf_double64: "double64", lsl.cf_float32: "float32"}
        problem = ""
        if count != 3:
            problem = f"has {count} channel(s)"
        elif fmt not in numeric:
            problem = "carries no numbers (its channel format is not float32 or double64)"
        elif not (isinstance(rate, (int, float)) and abs(rate - fs) <= 1e-6 * fs):
            problem = f"runs at {rate!r} Hz, the sweep at {fs:g} Hz"
        if problem:
            self.close()
            raise RigError(
                f"the rig stream {name} {problem}; expected 3 numeric channels (tension_n, "
                f"position_m, sample_index) at the sweep's rate; nothing was commanded"
            )

    def _time_correction(self, force: bool = False) -> float:
        now = time.monotonic()
        if force or now - self._correction_at > 1.0:
            # keep the last offset if the rig is slow to answer (pylsl errors are RuntimeErrors),
            # or answers nonsense
            with contextlib.suppress(RuntimeError, OSError, TypeError, ValueError):
                value = float(self._inlet.time_correction(timeout=1.0))
                if math.isfinite(value) and abs(value) < 1e6:
                    self._correction = value
            self._correction_at = now
        return self._correction

    def play(
        self, sequence: StepSequence, index: int, *, dwell: DwellCallback | None = None
    ) -> Recording:
        """Stream step ``index`` to the rig and record its measurements, aligned on the grid.

        Every chunk of measurements goes through the step's safety guard; when
        it stops the step (a limit or a fault), the rig is told to hold still,
        the command is ramped to zero, and the Recording carries the cause.

        With ``dwell`` (an adaptive dwell), the step measures on while the
        callback runs in a worker thread on the measurements received so far,
        and the command stream never waits for it: an answer that comes too
        late to end the window where it was asked measures on by one chunk
        (:mod:`~sysid_jms.acquisition.live_dwell`; docs/lsl.md).
        """
        self._open(sequence)
        lsl = self.pylsl
        step = sequence.steps[index]
        fs = sequence.sample_rate_hz
        start = step.start_sample
        live = LiveDwell(sequence, index, dwell, budget_s=self.decide_s)
        guard = GrowingGuard(
            sequence.protocol.limits,
            alpha=sequence.alpha,
            command_mps=live.command(),
            displacement_m=live.displacement(),
            sample_rate_hz=fs,
            tolerance=self.tolerance,
        )
        t0 = lsl.local_clock() + self.lead_s
        shifted = 0

        def locate(stamps: np.ndarray, said: np.ndarray) -> np.ndarray:
            nonlocal shifted
            slots, moved = self._slots(stamps, said - start, t0, fs)
            shifted += moved
            return slots

        try:
            self._markers.push_sample([f"step_start {index} {step.frequency_hz:.9g}"])
        except (RuntimeError, OSError) as exc:  # nothing of this step was sent yet
            stop = guard.fault(f"the marker stream {self.name}_markers failed ({exc})")
            return self._stopped(live, guard, stop, t0, shifted)
        try:
            stop = self._run_step(live, guard, t0, locate)
        except BaseException as exc:  # Ctrl-C, or a bug: the rig still stops, then it goes on
            self._send_stop(live.view, 0, guard.pushed, t0, f"interrupted ({type(exc).__name__})")
            raise
        if stop is not None:
            recording = self._stopped(live, guard, stop, t0, shifted)
            live.close(None)
            return recording
        with contextlib.suppress(RuntimeError, OSError):  # the step is recorded; the next start
            self._markers.push_sample([f"step_end {index}"])  # finds a failed marker stream
        live.close(guard)  # between steps: an outstanding answer, the stop reason at max_dwell_s
        return self._recording(live, guard, shifted)

    def _run_step(self, live: LiveDwell, guard: GrowingGuard, t0: float, locate) -> Stop | None:
        """Send the step's commands and take its measurements until done or stopped."""
        lsl = self.pylsl
        sequence = live.view  # its rate and gain only (the step itself: live.step, live.grown)
        fs = sequence.sample_rate_hz
        start = live.step.start_sample
        stop: Stop | None = None
        while stop is None:
            # what arrived is checked before anything more is sent
            try:
                data, stamps = self._inlet.pull_chunk(timeout=0.02, max_samples=4096)
            except lsl.util.LostError:
                stop = guard.fault(f"the rig stream {self.name}_measurements was lost")
                break
            except (RuntimeError, OSError) as exc:  # pylsl's other errors are RuntimeErrors
                stop = guard.fault(f"the rig stream {self.name}_measurements failed ({exc})")
                break
            now = lsl.local_clock()
            now_slot = (now - t0) * fs
            stop = guard.receive(data, stamps, now_slot=now_slot, locate=locate)
            if stop is not None:
                break
            stop = guard.judge(now_slot)
            if stop is not None or (live.final and (guard.complete or guard.judged >= guard.n)):
                stop = stop or guard.finish()
                break
            due = int(math.floor((now + self.lead_s - t0) * fs)) + 1
            if live.update(guard, min(guard.n, due), fs):  # never waits for the dwell's rule
                guard.grow(*live.grown())
            upto = live.limit(min(guard.n, due))
            if upto > guard.pushed:
                lo = guard.pushed
                stop = guard.allow(upto)
                if stop is not None:
                    break
                u = guard.command_mps[lo:upto]
                try:
                    self._push(sequence, u, start + lo, t0 + np.arange(lo, upto) / fs)
                except (RuntimeError, OSError) as exc:
                    stop = guard.fault(f"the command stream {self.name}_command failed ({exc})")
                    break
                stop = guard.sent(upto)  # counted once it is out: a ramp starts after it
        return stop

    def _push(self, sequence: StepSequence, u: np.ndarray, first: int, due: np.ndarray) -> None:
        """Send command samples (antagonist, agonist, global index), stamped with their due time."""
        block = np.column_stack([u, sequence.alpha * u, first + np.arange(u.size)])
        self._outlet.push_chunk(block.tolist(), due.tolist())

    def _slots(self, stamps, said: np.ndarray, t0: float, fs: float) -> tuple[np.ndarray, int]:
        """Grid slots of a chunk of measurements, from their time stamps and echoed indices.

        Each measurement goes to the sample nearest its time stamp, mapped to
        this clock. The clock offset's estimate can be off by a sample or more
        (tens of microseconds on one machine, more across a network), and one
        sample of error turns the phase at 80 Hz and 5 kHz by 6 degrees. So the
        offset is refined by the rig's echoed indices (``said``, from the
        step's start; negative: none): their median distance from the time
        stamps, when it is within ``_SNAP_S`` and nine in ten of the chunk's
        measurements agree with it to half a sample. Returns the slots, and how
        many of them the indices moved.
        """
        # absurd stamps or indices (not finite, or huge) become integers far outside the step
        with np.errstate(all="ignore"):
            pos = np.clip(
                (np.asarray(stamps, dtype=float) + self._time_correction() - t0) * fs, -1e12, 1e12
            )
            said = np.clip(said, -1.0, 1e12)
        pos[np.isnan(pos)] = -1e12
        k = np.rint(pos).astype(np.int64)
        said = np.where(np.isnan(said), -1.0, said)
        told = said >= 0
        if told.any():
            gap = said[told] - pos[told]
            bias = float(np.median(gap))
            if abs(bias) <= _SNAP_S * fs and np.mean(np.abs(gap - bias) < 0.5) >= 0.9:
                refined = np.rint(pos + bias).astype(np.int64)
                return refined, int(np.count_nonzero(refined != k))
        return k, 0

    def _send_stop(
        self, sequence: StepSequence, index: int, pushed: int, t0: float, reason: str
    ) -> tuple[np.ndarray, bool]:
        """Tell the rig to hold still, then send the ramp to zero after the ``pushed`` samples.

        Best effort on a failing stream: the stop itself is the news, and is
        recorded. Returns the ramp's commands and whether the streams took them.
        """
        step = sequence.steps[index]
        fs = sequence.sample_rate_hz
        _, ramp = stop_ramp(sequence.segments, step.start_sample + pushed, step.n_ramp_down, fs)
        down = sample_segments((ramp,), ramp.start_sample, ramp.n_samples, fs)
        try:
            self._markers.push_sample([f"abort {reason}"])
            self._push(sequence, down, ramp.start_sample, t0 + (pushed + np.arange(down.size)) / fs)
        except (RuntimeError, OSError):
            return down, False
        return down, True

    def _stopped(
        self, live: LiveDwell, guard: SampleGuard, stop: Stop, t0: float, shifted: int
    ) -> Recording:
        """Hold still, ramp the command to zero, record the ramp, and return the stopped step."""
        # the step alone (the sweep's plan is not rebuilt before the ramp down is sent)
        sequence, index, step = live.view, live.index, live.step
        fs = sequence.sample_rate_hz
        start = step.start_sample
        pushed = guard.pushed
        lsl = self.pylsl
        cmd_down, alive = self._send_stop(sequence, 0, pushed, t0, stop.reason)
        last_due = t0 + (pushed - 1) / fs
        u = np.concatenate([sequence.command(start, pushed), cmd_down])
        n = u.size
        ten = np.concatenate([guard.tension_n[:pushed], np.full(cmd_down.size, np.nan)])
        pos = np.concatenate([guard.position_m[:pushed], np.full(cmd_down.size, np.nan)])
        t_end = last_due + (cmd_down.size + 1) / fs + self.tolerance.late_s
        while alive and lsl.local_clock() < t_end:  # record the ramp down too, as far as it comes
            # best effort: whatever the stream sends now, the stop is recorded
            try:
                data, stamps = self._inlet.pull_chunk(timeout=0.05, max_samples=4096)
                arr = np.asarray(data, dtype=float)
                stamps = np.asarray(stamps, dtype=float)
            except (RuntimeError, OSError, TypeError, ValueError):  # LostError is a RuntimeError
                break
            if arr.ndim != 2 or arr.shape[1] != 3 or stamps.shape != (arr.shape[0],):
                continue
            k, _ = self._slots(stamps, arr[:, 2] - start, t0, fs)
            ok = (k >= pushed) & (k < n)
            ten[k[ok]] = arr[ok, 0]
            pos[k[ok]] = arr[ok, 1]
        stats = self._statistics(guard, start, shifted, live)
        flags = {"aborted", *self._flags(stats)}
        return Recording(
            index,
            fs,
            step.start_sample / fs + np.arange(n) / fs,
            u,
            sequence.alpha * u,
            ten,
            pos,
            tuple(sorted(flags)),
            stop.reason,
            stop.index,
            stats,
            stop.kind,
            live.added,
        )

    def _statistics(
        self, guard: SampleGuard, start: int, shifted: int, live: LiveDwell
    ) -> dict[str, Any]:
        """Return the step's timing (and adaptive dwell) statistics, for ``rig_*`` attributes."""
        got = guard.received
        slot = np.flatnonzero(got)
        latency = (guard.arrival[got] - slot) / guard.sample_rate_hz
        said = guard.echoed[got]  # the global sample index the rig echoed (-1: none)
        return {
            **guard.statistics(),
            "index_mismatch": int(np.sum((said >= 0) & (said != start + slot))),
            "samples_shifted": int(shifted),
            "latency_mean_s": float(latency.mean()) if latency.size else math.nan,
            "latency_max_s": float(latency.max()) if latency.size else math.nan,
            "clock_offset_s": self._correction,
            **(live.statistics() if live.dwell is not None else {}),
        }

    @staticmethod
    def _flags(stats: dict[str, Any]) -> set[str]:
        flags = set()
        if stats["samples_dropped"]:
            flags.add("dropped")
        if stats["samples_late"]:
            flags.add("late")
        return flags

    def _recording(self, live: LiveDwell, guard: SampleGuard, shifted: int) -> Recording:
        sequence, index, step = live.view, live.index, live.step
        fs = sequence.sample_rate_hz
        stats = self._statistics(guard, step.start_sample, shifted, live)
        u = guard.command_mps
        return Recording(
            index,
            fs,
            step.start_sample / fs + np.arange(u.size) / fs,
            u,
            sequence.alpha * u,
            guard.tension_n,
            guard.position_m,
            tuple(sorted(self._flags(stats))),
            extra=stats,
            extended_periods=live.added,
        )

    def close(self) -> None:
        """Tell the rig the sweep ended, and close the streams."""
        # closing must not raise: pylsl's errors (RuntimeErrors) are dropped
        if self._markers is not None:
            with contextlib.suppress(RuntimeError, OSError):
                self._markers.push_sample(["sweep_end"])
        if self._inlet is not None:
            with contextlib.suppress(RuntimeError, OSError):
                self._inlet.close_stream()
        self._inlet = self._outlet = self._markers = None
        self._opened_for = None
