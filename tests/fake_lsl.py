"""A stand-in for pylsl with a virtual clock and a scripted rig, for deterministic live-fault tests.

``FakeLsl(script)`` has the names LslRig uses (StreamInfo, StreamOutlet,
StreamInlet, resolve_byprop, local_clock, the channel formats, util.LostError).
The toolkit's command samples go to a scripted rig: for each command sample
(global index g, due time d) it measures tension = pretension + GAIN * u and
position = 1e-3 u, stamps it d and echoes g, and delivers it at d + latency.
A ``Script`` forges that stream: NaNs, values over a limit, drops, delays,
stamps running backwards, repeated rows, rows of the wrong shape or type,
floods, silence, a lost stream. The fake records everything the toolkit sent
(commands with their times, markers) so tests can check that a stop was
followed by nothing but the abort marker and a ramp to zero.

No real time passes: ``pull_chunk(timeout)`` advances the clock by the
timeout when nothing is due, and by a small step otherwise.
"""

from __future__ import annotations

import math
from collections import deque
from dataclasses import dataclass, field
from types import SimpleNamespace
from typing import Any

GAIN = 100.0  # N per m/s of command, about the shipped protocols' tension swing


class LostError(RuntimeError):
    pass


class LslTimeoutError(RuntimeError):  # pylsl.util.TimeoutError: not the builtin one
    pass


@dataclass
class Script:
    """How the fake rig forges its measurement stream (global sample indices)."""

    pretension_n: float = 40.0
    latency_s: float = 0.002
    nan: dict[int, int] = field(default_factory=dict)  # sample -> column made NaN (3: stamp)
    tension: dict[int, float] = field(default_factory=dict)  # sample -> tension reported
    drop: set[int] = field(default_factory=set)
    delay: dict[int, float] = field(default_factory=dict)  # from sample on: extra latency [s]
    stamp_shift: dict[int, float] = field(default_factory=dict)  # sample -> stamp offset [s]
    repeat: dict[int, int] = field(default_factory=dict)  # sample -> extra copies
    garbage: dict[int, Any] = field(default_factory=dict)  # sample -> rows sent instead
    silence_from: int | None = None
    lost_from: int | None = None
    interrupt_from: int | None = None  # Ctrl-C once this sample was commanded
    error_from: int | None = None  # pull_chunk raises a RuntimeError (not LostError) from here
    push_error_at: int | None = None  # push_chunk raises once for the chunk holding this sample
    extra_stamp: set[int] = field(default_factory=set)  # chunks with these get one stamp too many
    markers_fail: bool = False  # the marker stream cannot send
    channels: int = 3
    channel_format: str = "double64"
    rate_factor: float = 1.0  # the stream's nominal rate against the sweep's


class _Desc:
    def append_child(self, name):
        return _Desc()

    def append_child_value(self, name, value):
        return self

    def child_value(self, name):
        return ""


class StreamInfo:
    def __init__(self, name, type_, channel_count, nominal_srate, channel_format, source_id=""):
        self._name = name
        self._count = channel_count
        self._rate = nominal_srate
        self._format = channel_format
        self._desc = _Desc()

    def name(self):
        return self._name

    def desc(self):
        return self._desc

    def channel_count(self):
        return self._count

    def channel_format(self):
        return self._format

    def nominal_srate(self):
        return self._rate


class FakeLsl:
    """The pylsl stand-in and the scripted rig behind it (one sweep)."""

    cf_double64 = "double64"
    cf_float32 = "float32"
    cf_string = "string"
    IRREGULAR_RATE = 0.0

    def __init__(self, script: Script | None = None) -> None:
        self.script = script or Script()
        self.now = 1000.0
        self.util = SimpleNamespace(LostError=LostError, TimeoutError=LslTimeoutError)
        self.commands: list[tuple[float, int, float]] = []  # (time sent, global index, command)
        self.markers: list[tuple[float, str]] = []
        self.delivered: list[tuple[float, Any]] = []  # (time pulled, rows)
        # everything in order: ("command", g, u), ("marker", text), ("deliver", rows)
        self.events: list[tuple[Any, ...]] = []
        self._queue: deque[tuple[float, Any, float]] = deque()  # (arrival, rows, stamp)
        self._rate = 0.0
        self.failed_push: int | None = None  # first sample of the chunk whose push failed

    # -- pylsl's names ---------------------------------------------------------------------------

    def local_clock(self) -> float:
        return self.now

    def StreamInfo(self, *args, **kwargs):  # noqa: N802 - pylsl's name
        info = StreamInfo(*args, **kwargs)
        if info.name().endswith("_command"):
            self._rate = info.nominal_srate()
        return info

    def StreamOutlet(self, info, chunk_size=0, max_buffered=0):  # noqa: N802
        return _Outlet(self, info)

    def StreamInlet(self, info, max_buflen=360, recover=True):  # noqa: N802
        return _Inlet(self)

    def resolve_byprop(self, prop, value, minimum=1, timeout=1.0):
        s = self.script
        return [
            StreamInfo(
                value, "JMSMeasurement", s.channels, self._rate * s.rate_factor, s.channel_format
            )
        ]

    # -- the scripted rig ------------------------------------------------------------------------

    def _command(self, row: list[float], due: float) -> None:
        s = self.script
        g = int(row[2])
        self.commands.append((self.now, g, float(row[0])))
        self.events.append(("command", g, float(row[0])))
        if s.silence_from is not None and g >= s.silence_from:
            return
        if g in s.drop:
            return
        latency = s.latency_s + (sum(v for k, v in s.delay.items() if g >= k) if s.delay else 0.0)
        arrival = due + latency
        if g in s.garbage:
            rows = s.garbage[g]
            self._queue.append((arrival, rows, due))
            return
        tension = s.tension.get(g, s.pretension_n + GAIN * row[0])
        measured = [tension, 1e-3 * row[0], float(g)]
        stamp = due + s.stamp_shift.get(g, 0.0)
        if g in s.nan:
            col = s.nan[g]
            if col < 3:
                measured[col] = math.nan
            else:
                stamp = math.nan
        for _ in range(1 + s.repeat.get(g, 0)):
            self._queue.append((arrival, [measured], stamp))

    def _pull(self, timeout: float, max_samples: int) -> tuple[list[Any], list[float]]:
        s = self.script
        last = self.commands[-1][1] if self.commands else -1
        if s.lost_from is not None and last >= s.lost_from:
            raise LostError("stream lost")
        if s.interrupt_from is not None and last >= s.interrupt_from:
            s.interrupt_from = None
            raise KeyboardInterrupt
        if s.error_from is not None and last >= s.error_from:
            raise RuntimeError("an internal error in liblsl")
        if not (self._queue and self._queue[0][0] <= self.now):
            self.now += timeout
        else:
            self.now += 1e-4
        ready = []
        while self._queue and self._queue[0][0] <= self.now and len(ready) < max_samples:
            ready.append(self._queue.popleft())  # first in, first out, as LSL delivers
        data: list[Any] = []
        stamps: list[float] = []
        for _, rows, stamp in ready:
            if isinstance(rows, list) and rows and isinstance(rows[0], list):
                data.extend(rows)
                stamps.extend([stamp] * len(rows))
            else:  # a forged chunk: whatever was scripted, as it is
                data.append(rows)
                stamps.append(stamp)
        if any(
            isinstance(q[1], list)
            and q[1]
            and isinstance(q[1][0], list)
            and len(q[1][0]) > 2
            and q[1][0][2] in s.extra_stamp
            for q in ready
        ):
            stamps.append(self.now)
        if data:
            self.delivered.append((self.now, data))
            self.events.append(("deliver", data))
        return data, stamps


class _Outlet:
    def __init__(self, fake: FakeLsl, info: StreamInfo) -> None:
        self.fake = fake
        self.info = info

    def push_chunk(self, rows, stamps):
        s = self.fake.script
        if s.push_error_at is not None and any(int(r[2]) == s.push_error_at for r in rows):
            s.push_error_at = None
            self.fake.failed_push = int(rows[0][2])
            raise RuntimeError("the outlet could not send")
        for row, due in zip(rows, stamps, strict=True):
            self.fake._command(row, due)

    def push_sample(self, sample, timestamp=None):
        if self.fake.script.markers_fail and str(sample[0]).startswith("step_start"):
            raise RuntimeError("the marker outlet could not send")
        self.fake.markers.append((self.fake.now, str(sample[0])))
        self.fake.events.append(("marker", str(sample[0])))


class _Inlet:
    def __init__(self, fake: FakeLsl) -> None:
        self.fake = fake

    def open_stream(self, timeout=1.0):
        return None

    def time_correction(self, timeout=1.0):
        return 0.0

    def pull_chunk(self, timeout=0.0, max_samples=1024):
        return self.fake._pull(timeout, max_samples)

    def close_stream(self):
        return None
