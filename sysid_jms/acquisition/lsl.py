"""Live sweeps over Lab Streaming Layer: the LSL rig adapter and the rig emulator.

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
2 ms (see ``LslRig._slots``), and a disagreeing index is counted. Missing
samples (dropped) stay NaN and are counted, as are samples that arrive later
than ``late_s`` after they were due. When the rig stream falls silent for
``timeout_s``, or a limit is reached, the command is ramped to zero.
"""

from __future__ import annotations

import contextlib
import math
import time
import uuid
from typing import Any

import numpy as np

from ..exceptions import MissingExtraError, RigError
from ..excitation import StepSequence, ramp_down_from, sample_segments
from .base import Recording, Rig, first_violation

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
    return pylsl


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
    timeout_s : float, optional
        Silence of the rig stream after which the sweep stops.
    lead_s : float, optional
        How far ahead of their due time command samples are sent.
    late_s : float, optional
        A measurement arriving more than this after its due time counts as late.
    """

    kind = "lsl"

    def __init__(
        self,
        name: str = DEFAULT_RIG_NAME,
        *,
        resolve_timeout_s: float = 15.0,
        timeout_s: float = 2.0,
        lead_s: float = 0.25,
        late_s: float = 0.5,
    ) -> None:
        self.pylsl = import_pylsl()
        self.name = name
        self.resolve_timeout_s = resolve_timeout_s
        self.timeout_s = timeout_s
        self.lead_s = lead_s
        self.late_s = late_s
        self._outlet: Any = None
        self._markers: Any = None
        self._inlet: Any = None
        self._sequence_id: int | None = None
        self._correction = 0.0
        self._correction_at = -math.inf

    def describe(self) -> dict[str, Any]:
        """Return the rig's description (stream names and timing settings)."""
        return {
            "kind": self.kind,
            "name": self.name,
            "streams": [
                f"{self.name}_command",
                f"{self.name}_markers",
                f"{self.name}_measurements",
            ],
            "timeout_s": self.timeout_s,
            "lead_s": self.lead_s,
            "late_s": self.late_s,
        }

    def _open(self, sequence: StepSequence) -> None:
        if self._sequence_id == id(sequence):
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
        self._inlet = lsl.StreamInlet(found[0], max_buflen=360, recover=False)
        self._inlet.open_stream(timeout=self.resolve_timeout_s)
        self._time_correction(force=True)
        self._sequence_id = id(sequence)

    def _time_correction(self, force: bool = False) -> float:
        now = time.monotonic()
        if force or now - self._correction_at > 1.0:
            # keep the last offset if the rig is slow to answer (pylsl errors are RuntimeErrors)
            with contextlib.suppress(RuntimeError, OSError):
                self._correction = float(self._inlet.time_correction(timeout=1.0))
            self._correction_at = now
        return self._correction

    def play(self, sequence: StepSequence, index: int) -> Recording:
        """Stream step ``index`` to the rig and record its measurements, aligned on the grid."""
        self._open(sequence)
        lsl = self.pylsl
        step = sequence.steps[index]
        fs = sequence.sample_rate_hz
        start = step.start_sample
        u = sequence.command(start, step.n_samples)
        n = u.size
        tension = np.full(n, np.nan)
        position = np.full(n, np.nan)
        echo = np.full(n, -1.0)
        latency = np.full(n, np.nan)
        t0 = lsl.local_clock() + self.lead_s
        due = t0 + np.arange(n) / fs
        self._markers.push_sample([f"step_start {index} {step.frequency_hz:.9g}"])
        pushed = shifted = 0
        last_heard = lsl.local_clock()
        abort: tuple[int, str] | None = None
        checked = 0
        while True:
            now = lsl.local_clock()
            upto = min(n, int(math.floor((now + self.lead_s - t0) * fs)) + 1)
            if upto > pushed:
                block = np.column_stack(
                    [
                        u[pushed:upto],
                        sequence.alpha * u[pushed:upto],
                        start + np.arange(pushed, upto),
                    ]
                )
                self._outlet.push_chunk(block.tolist(), list(due[pushed:upto]))
                pushed = upto
            try:
                data, stamps = self._inlet.pull_chunk(timeout=0.02, max_samples=4096)
            except lsl.util.LostError:
                self._stop(sequence, index, pushed, due, t0, fs, "its stream was lost")
            if stamps:
                last_heard = lsl.local_clock()
                arr = np.asarray(data, dtype=float)
                k, moved = self._slots(stamps, arr[:, 2] - start, t0, fs)
                ok = (k >= 0) & (k < n)
                shifted += moved
                tension[k[ok]] = arr[ok, 0]
                position[k[ok]] = arr[ok, 1]
                echo[k[ok]] = arr[ok, 2]
                latency[k[ok]] = last_heard - due[k[ok]]
            # safety: check the contiguous run of samples received so far
            got = np.flatnonzero(np.isnan(tension[checked:]))
            ready = checked + (got[0] if got.size else n - checked)
            if ready > checked and abort is None:
                hit = first_violation(
                    sequence.protocol.limits,
                    tension_n=tension[checked:ready],
                    command_mps=u[checked:ready],
                    displacement_m=sequence.displacement(start + checked, ready - checked),
                    alpha=sequence.alpha,
                )
                if hit is not None:
                    abort = (checked + hit[0], hit[1])
                    break
                checked = ready
            if checked >= n or (pushed >= n and now > due[-1] + self.late_s + 0.5):
                break
            if now - last_heard > self.timeout_s and now > t0:
                self._stop(
                    sequence, index, pushed, due, t0, fs, f"no sample for {self.timeout_s:g} s"
                )
        if abort is not None:
            return self._finish_abort(
                sequence, index, abort, pushed, due, fs, tension, position, echo, latency
            )
        self._markers.push_sample([f"step_end {index}"])
        return self._recording(
            sequence, index, u, tension, position, echo, latency, due, t0, shifted=shifted
        )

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
        pos = (np.asarray(stamps) + self._time_correction() - t0) * fs
        k = np.rint(pos).astype(int)
        told = said >= 0
        if told.any():
            gap = said[told] - pos[told]
            bias = float(np.median(gap))
            if abs(bias) <= _SNAP_S * fs and np.mean(np.abs(gap - bias) < 0.5) >= 0.9:
                refined = np.rint(pos + bias).astype(int)
                return refined, int(np.count_nonzero(refined != k))
        return k, 0

    def _stop(self, sequence, index, pushed, due, t0, fs, why: str) -> None:
        """Ramp the command to zero (as far as the rig still listens) and raise RigError."""
        step = sequence.steps[index]
        with contextlib.suppress(RuntimeError, OSError):  # best effort: the error below is the news
            self._ramp_down(
                sequence,
                step.start_sample + pushed,
                due[pushed - 1] if pushed else t0,
                fs,
                sequence.segments,
                step.n_ramp_down,
            )
            self._markers.push_sample([f"abort rig stream silent: {why}"])
        raise RigError(
            f"the rig stream {self.name}_measurements fell silent ({why}) during step "
            f"{index}; the command was ramped to zero"
        )

    def _ramp_down(self, sequence, global_sample, last_due, fs, segments, n_down) -> np.ndarray:
        _, ramp = ramp_down_from(segments, global_sample, n_down, fs)
        cmd = sample_segments((ramp,), ramp.start_sample, ramp.n_samples, fs)
        stamps = last_due + (1 + np.arange(cmd.size)) / fs
        block = np.column_stack(
            [cmd, sequence.alpha * cmd, ramp.start_sample + np.arange(cmd.size)]
        )
        self._outlet.push_chunk(block.tolist(), list(stamps))
        return cmd

    def _finish_abort(
        self, sequence, index, abort, pushed, due, fs, tension, position, echo, latency
    ) -> Recording:
        step = sequence.steps[index]
        start = step.start_sample
        cmd_down = self._ramp_down(
            sequence, start + pushed, due[pushed - 1], fs, sequence.segments, step.n_ramp_down
        )
        self._markers.push_sample([f"abort {abort[1]}"])
        u = np.concatenate([sequence.command(start, pushed), cmd_down])
        n = u.size
        t_end = due[pushed - 1] + (cmd_down.size + 1) / fs + self.late_s
        ten = np.concatenate([tension[:pushed], np.full(cmd_down.size, np.nan)])
        pos = np.concatenate([position[:pushed], np.full(cmd_down.size, np.nan)])
        t0 = due[0]
        while self.pylsl.local_clock() < t_end:  # record the ramp down too
            try:
                data, stamps = self._inlet.pull_chunk(timeout=0.05, max_samples=4096)
            except self.pylsl.util.LostError:
                break
            if stamps:
                arr = np.asarray(data, dtype=float)
                k, _ = self._slots(stamps, arr[:, 2] - start, t0, fs)
                ok = (k >= 0) & (k < n)
                ten[k[ok]] = arr[ok, 0]
                pos[k[ok]] = arr[ok, 1]
        rec = self._recording(
            sequence,
            index,
            u,
            ten,
            pos,
            np.full(n, -1.0),
            np.full(n, np.nan),
            t0 + np.arange(n) / fs,
            t0,
        )
        return Recording(
            index,
            fs,
            rec.time_s,
            rec.command_mps,
            rec.agonist_command_mps,
            rec.tension_n,
            rec.position_m,
            tuple(sorted({*rec.flags, "aborted"})),
            abort[1],
            abort[0],
            rec.extra,
            "limit",
        )

    def _recording(self, sequence, index, u, tension, position, echo, latency, due, t0, shifted=0):
        step = sequence.steps[index]
        fs = sequence.sample_rate_hz
        n = u.size
        missing = np.isnan(tension)
        got = ~missing
        expected = step.start_sample + np.arange(n)
        stats = {
            "samples_expected": int(n),
            "samples_received": int(got.sum()),
            "samples_dropped": int(missing.sum()),
            "samples_late": int(np.sum(latency[got] > self.late_s)),
            "index_mismatch": int(np.sum(got & (echo >= 0) & (echo != expected))),
            "samples_shifted": int(shifted),
            "latency_mean_s": float(np.nanmean(latency)) if got.any() else math.nan,
            "latency_max_s": float(np.nanmax(latency)) if got.any() else math.nan,
            "clock_offset_s": self._correction,
        }
        flags = set()
        if stats["samples_dropped"]:
            flags.add("dropped")
        if stats["samples_late"]:
            flags.add("late")
        time_s = step.start_sample / fs + np.arange(n) / fs
        return Recording(
            index,
            fs,
            time_s,
            u,
            sequence.alpha * u,
            tension,
            position,
            tuple(sorted(flags)),
            extra=stats,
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
        self._sequence_id = None
