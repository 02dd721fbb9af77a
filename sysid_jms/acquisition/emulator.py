"""The rig emulator: the simulated elbow JMS served over Lab Streaming Layer, in real time.

It publishes ``NAME_measurements``, answers each ``NAME_command`` stream it
finds, and pushes each measurement when it is due (see docs/lsl.md for the
streams). ``sysid-jms rig-emulator`` runs it.
"""

from __future__ import annotations

import time
import uuid
from collections import deque
from typing import Any

import numpy as np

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
    stream, runs each received command sample through the specimen
    (:class:`~sysid_jms.acquisition.streaming.StreamingSpecimen`), and pushes
    each measurement when it is due, timestamped with its due time on the
    emulator's clock.
    """
    lsl = import_pylsl()
    params = SPECIMENS[specimen] if isinstance(specimen, str) else specimen
    sensors = sensors or SensorModel()
    rng = np.random.default_rng(seed)
    say = log or (lambda msg: None)
    outlet = None
    outlet_rate = None
    while True:
        found = lsl.resolve_byprop("name", f"{name}_command", 1, 3600.0)
        if not found:
            continue
        inlet = lsl.StreamInlet(found[0], max_buflen=360, recover=False)
        info = inlet.info()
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
    """One command stream's session: the model, the outputs owed, the measurements due."""

    def __init__(self, model, sensors, pretension, rng, fs) -> None:
        self.model, self.sensors, self.pretension, self.rng, self.fs = (
            model,
            sensors,
            pretension,
            rng,
            fs,
        )
        self.pending: deque[tuple[float, float]] = deque()  # (due, sample index) owed an output
        self.ready: deque[tuple[float, list[float]]] = deque()  # measurements to push when due
        self.last_due: float | None = None
        self.first_due: float | None = None  # the drift runs from the stream's first sample
        self.flushed = 0  # zero samples run since the last command (a pause has begun)

    def _emit(self, commands: np.ndarray, flush: bool = False) -> None:
        outputs = self.model.step(commands)
        for k in range(commands.size):
            if not self.pending or (len(self.pending) < 3 and not flush):
                continue  # outputs that precede the first command of the stream
            due, index = self.pending.popleft()
            tension, position, _ = self.sensors.read(
                np.array([due - self.first_due]),
                outputs[:, k : k + 1],
                pretension_n=self.pretension,
                rng=self.rng,
            )
            self.ready.append((due, [float(tension[0]), float(position[0]), float(index)]))

    def flush(self) -> None:
        """Run two zero samples, so the outputs of the last commands come out now."""
        if not self.flushed:
            self._emit(np.zeros(2), flush=True)
            self.flushed = 2

    def command(self, due: float, antagonist: float, index: float) -> None:
        """Take one command sample, due at ``due`` on this clock."""
        if self.first_due is None:
            self.first_due = due
        if self.last_due is not None and due - self.last_due > 1.5 / self.fs:
            self.flush()  # a pause between steps: the command stands at zero
            self.model.idle(due - self.last_due - (1.0 + self.flushed) / self.fs)
            self.pending.clear()
        self.flushed = 0
        self.pending.append((due, index))
        self._emit(np.array([antagonist]))
        self.last_due = due


def _serve_stream(lsl, inlet, outlet, model, sensors, pretension, rng, fs) -> None:
    """Answer one command stream until it goes away."""
    server = _Server(model, sensors, pretension, rng, fs)
    quiet_since = time.monotonic()
    while True:
        try:
            data, stamps = inlet.pull_chunk(timeout=0.01, max_samples=4096)
        except lsl.util.LostError:
            return  # the toolkit closed its stream
        now = lsl.local_clock()
        if stamps:
            quiet_since = time.monotonic()
            corr = inlet.time_correction()
            for row, ts in zip(data, stamps, strict=True):
                server.command(ts + corr, row[0], row[2])
        elif server.last_due is not None and now > server.last_due + 3.0 / fs:
            server.flush()
        while server.ready and server.ready[0][0] <= now:
            due, sample = server.ready.popleft()
            outlet.push_sample(sample, due)
        if not stamps and time.monotonic() - quiet_since > 30.0:
            return  # the toolkit went away
