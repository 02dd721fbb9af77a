"""The rig emulator: the simulated elbow JMS served over Lab Streaming Layer, in real time.

It publishes ``NAME_measurements``, answers each ``NAME_command`` stream it
finds, and pushes each measurement when it is due (see docs/lsl.md for the
streams). ``sysid-jms rig-emulator`` runs it.
"""

from __future__ import annotations

import contextlib
import time
import uuid
from typing import Any

import numpy as np
from numpy.typing import ArrayLike

from ..model import Parameters
from .lsl import DEFAULT_RIG_NAME, _channels, import_pylsl
from .sim import DEFAULT_SPECIMEN, SPECIMENS, SensorModel
from .streaming import StreamingSpecimen

__all__ = ["serve_emulator"]


def serve_emulator(
    *,
    name: str = DEFAULT_RIG_NAME,
    specimen: str | Parameters = DEFAULT_SPECIMEN,
    sensors: SensorModel | None = None,
    seed: int = 0,
    once: bool = False,
    log: Any = None,
) -> None:
    """Serve the simulated elbow over LSL, in real time, until killed (or one sweep, ``once``).

    It publishes ``NAME_measurements`` at once, waits for a ``NAME_command``
    stream, runs each received chunk of command samples through the specimen
    at once (:class:`~sysid_jms.acquisition.streaming.StreamingSpecimen`), and
    pushes each measurement when it is due, timestamped with its due time on
    the emulator's clock.
    """
    lsl = import_pylsl()
    params = SPECIMENS[specimen] if isinstance(specimen, str) else specimen
    sensors = sensors or SensorModel()
    rng = np.random.default_rng(seed)
    say = log or (lambda msg: None)
    outlet = None
    outlet_rate = None
    while True:
        # a second at a time: liblsl blocks in C, where Ctrl-C waits for it to return
        found = lsl.resolve_byprop("name", f"{name}_command", 1, 1.0)
        if not found:
            continue
        inlet = lsl.StreamInlet(found[0], max_buflen=360, recover=False)
        try:
            info = inlet.info(timeout=10.0)
            # connect and sync the clocks now, before the measurements appear and the
            # toolkit starts: else the first chunk waits for both (about half a second)
            inlet.open_stream(timeout=10.0)
            inlet.time_correction(timeout=10.0)
        except (TimeoutError, lsl.util.TimeoutError, lsl.util.LostError):
            continue  # the toolkit's stream went away, or does not answer: look again
        fs = info.nominal_srate()
        desc = info.desc()
        alpha = float(desc.child_value("alpha") or 0.0)
        pretension = float(desc.child_value("pretension_n") or 0.0)
        if outlet is None or outlet_rate != fs:
            oinfo = lsl.StreamInfo(
                f"{name}_measurements",
                "JMSMeasurement",
                3,
                fs,
                lsl.cf_double64,
                f"sysid_jms-emulator-{uuid.uuid4().hex[:8]}",
            )
            _channels(oinfo, [("tension_n", "N"), ("position_m", "m"), ("sample_index", "")])
            outlet = lsl.StreamOutlet(oinfo, chunk_size=32, max_buffered=360)
            outlet_rate = fs
        say(f"serving {params} for {info.name()} at {fs:g} Hz, alpha {alpha:g}")
        _serve_stream(
            lsl,
            inlet,
            outlet,
            StreamingSpecimen(params, alpha=alpha, sample_rate_hz=fs),
            sensors,
            pretension,
            rng,
            fs,
        )
        if once:
            return


class _Server:
    """One command stream's session: the model, the outputs owed, the measurements due.

    Commands come in chunks (as pulled from LSL). Output ``k`` of the model
    belongs to command ``k - 2``, so the last two commands wait for the next
    chunk (or a flush) for theirs. A gap of more than 1.5 samples between due
    times is a pause between steps: the command stands at zero. The sensors are
    read once for all the outputs owed when the first of them falls due, so
    commands sent ahead cost one read per lead time, not one per chunk.
    """

    def __init__(self, model, sensors, pretension, rng, fs) -> None:
        self.model, self.sensors, self.pretension, self.rng, self.fs = (
            model,
            sensors,
            pretension,
            rng,
            fs,
        )
        self._pending_due = np.empty(0)  # the samples still owed an output (at most 2)
        self._pending_index = np.empty(0)
        self._owed: list[tuple[np.ndarray, np.ndarray, np.ndarray]] = []  # due, index, outputs
        self._ready = np.empty((0, 4))  # read: due, tension, position, index
        self.last_due: float | None = None
        self.first_due: float | None = None  # the drift runs from the stream's first sample
        self.flushed = 0  # zero samples run since the last command (a pause has begun)

    def _emit(self, commands: np.ndarray, due: np.ndarray, index: np.ndarray) -> None:
        """Run ``commands`` (due at ``due``) through the model; owe the outputs to the samples.

        Output ``k`` of the model belongs to command ``k - 2``: the two pending
        samples (if any) take the first outputs, then the new ones in turn; the
        outputs before the first command are dropped.
        """
        outputs = self.model.step(commands)
        held_due, held_index = self._pending_due, self._pending_index
        held = held_due.size
        skip = max(0, 2 - held)  # outputs that precede the first command
        taken = commands.size - skip  # of the pending samples, then of the new ones
        old = min(max(taken, 0), held)
        if old:
            self._owed.append((held_due[:old], held_index[:old], outputs[:, skip : skip + old]))
        new = max(taken - held, 0)
        if new:
            self._owed.append((due[:new], index[:new], outputs[:, skip + held : skip + taken]))
        if old < held:
            due, index = (
                np.concatenate([held_due[old:], due]),
                np.concatenate([held_index[old:], index]),
            )
        self._pending_due, self._pending_index = due[new:], index[new:]

    def flush(self) -> None:
        """Run two zero samples, so the outputs of the last commands come out now."""
        if not self.flushed:
            self._emit(np.zeros(2), np.empty(0), np.empty(0))
            self.flushed = 2

    def command(self, due: ArrayLike, antagonist: ArrayLike, index: ArrayLike) -> None:
        """Take a chunk of command samples, due at ``due`` on this clock (arrays or scalars)."""
        # copies: the samples owed an output keep views of these until they are read
        due = np.array(due, dtype=np.float64).reshape(-1)
        antagonist = np.array(antagonist, dtype=np.float64).reshape(-1)
        index = np.array(index, dtype=np.float64).reshape(-1)
        if not due.size == antagonist.size == index.size:
            raise ValueError("due, antagonist and index must have the same length")
        if not due.size:
            return
        if self.first_due is None:
            self.first_due = float(due[0])
        # a pause before sample i: due more than 1.5 samples after the one before it
        most = 1.5 / self.fs
        wide = np.diff(due) > most
        pauses = set((np.flatnonzero(wide) + 1).tolist()) if wide.any() else set()
        if self.last_due is not None and due[0] - self.last_due > most:
            pauses.add(0)
        starts = sorted(pauses | {0})
        for lo, hi in zip(starts, [*starts[1:], due.size], strict=True):
            if lo in pauses:
                self.flush()  # the command stands at zero
                self.model.idle(due[lo] - self.last_due - (1.0 + self.flushed) / self.fs)
                self._pending_due, self._pending_index = np.empty(0), np.empty(0)
            self.flushed = 0
            self._emit(antagonist[lo:hi], due[lo:hi], index[lo:hi])
            self.last_due = float(due[hi - 1])

    def _read(self) -> None:
        """Read the sensors once for all the outputs owed; the measurements join the ready."""
        if len(self._owed) == 1:
            due, index, outputs = self._owed[0]
        else:
            due, index, outputs = (
                np.concatenate(p, axis=-1) for p in zip(*self._owed, strict=True)
            )
        self._owed.clear()
        tension, position, _ = self.sensors.read(
            due - self.first_due, outputs, pretension_n=self.pretension, rng=self.rng
        )
        old = len(self._ready)
        rows = np.empty((old + due.size, 4))
        rows[:old] = self._ready
        rows[old:, 0], rows[old:, 1], rows[old:, 2], rows[old:, 3] = due, tension, position, index
        self._ready = rows

    def take_due(self, now: float) -> tuple[np.ndarray, np.ndarray]:
        """Return the measurements due by ``now``, in order: due times (n,) and samples (n, 3).

        A sample is taken only when all before it are: the measurements go out in
        the order of their commands.
        """
        late = self._ready[:, 0] > now
        if not late.any():
            if not (self._owed and self._owed[0][0][0] <= now):
                taken, self._ready = self._ready, self._ready[:0]
                return taken[:, 0], taken[:, 1:]
            self._read()
            late = self._ready[:, 0] > now
        upto = int(late.argmax()) if late.any() else late.size
        taken, self._ready = self._ready[:upto], self._ready[upto:]
        return taken[:, 0], taken[:, 1:]


def _serve_stream(lsl, inlet, outlet, model, sensors, pretension, rng, fs) -> None:
    """Answer one command stream until it goes away."""
    server = _Server(model, sensors, pretension, rng, fs)
    quiet_since = time.monotonic()
    corr = 0.0
    while True:
        try:
            data, stamps = inlet.pull_chunk(timeout=0.01, max_samples=4096)
            if stamps:
                # slow to answer: keep the last (pylsl has its own TimeoutError)
                with contextlib.suppress(TimeoutError, lsl.util.TimeoutError):
                    corr = inlet.time_correction(timeout=0.1)
        except lsl.util.LostError:
            return  # the toolkit closed its stream
        now = lsl.local_clock()
        if stamps:
            quiet_since = time.monotonic()
            rows = np.asarray(data, dtype=np.float64).reshape(len(stamps), -1)
            server.command(np.asarray(stamps, dtype=np.float64) + corr, rows[:, 0], rows[:, 2])
        elif server.last_due is not None and now > server.last_due + 3.0 / fs:
            server.flush()
        dues, samples = server.take_due(now)
        if dues.size:
            outlet.push_chunk(samples, dues.tolist())
        if not stamps and time.monotonic() - quiet_since > 30.0:
            return  # the toolkit went away
