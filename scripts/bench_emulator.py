"""Benchmark: the LSL rig emulator's cost per command sample, chunked against per-sample.

Feeds a 5 kHz command stream (a 20 Hz sine with a pause in the middle, as between
two steps) to the emulator's session (``_Server``: the specimen model, then the
sensor model) and times it, the measurements taken out as they would be pushed.
The baseline, measured in the same run, is the per-sample implementation the
emulator had before (copied below: the model stepped one sample at a time in
Python, the sensors read once per sample). Prints the cost per sample (the process's CPU time,
best of a few runs, so that other work on the machine inflates it less) for
typical LSL chunk sizes (goal: < 10 us amortised over 32-500 samples), the ratio
to the baseline and the fraction of real time used at 5 kHz, and checks that both
give the same measurement times and indices, and model outputs to rounding.
"""

from __future__ import annotations

import argparse
import math
import os
import time
from collections import deque

import numpy as np
import scipy.linalg

from sysid_jms.acquisition.emulator import _Server
from sysid_jms.acquisition.sim import SPECIMENS, SensorModel
from sysid_jms.acquisition.streaming import StreamingSpecimen
from sysid_jms.model import balance, physical_matrices

FS = 5000.0


# --- the baseline: the per-sample emulator as it was ----------------------------------------


def _catmull_rom(p0, p1, p2, p3, x):
    return 0.5 * (
        2 * p1
        + (p2 - p0) * x
        + (2 * p0 - 5 * p1 + 4 * p2 - p3) * x * x
        + (3 * p1 - p0 - 3 * p2 + p3) * x * x * x
    )


class OldStreamingSpecimen:
    """The specimen, one sample at a time (the emulator's model before chunking)."""

    def __init__(self, specimen, *, alpha, sample_rate_hz):
        a, b, c, d = physical_matrices(specimen, alpha=alpha)
        self.a, self.b, self.c, _ = balance(a, b, c)
        self.d = d[:, 0]
        self.dt = dt = 1.0 / sample_rate_hz
        n = self.a.shape[0]
        big = np.zeros((n + 4, n + 4))
        big[:n, :n] = self.a
        big[:n, n] = self.b[:, 0]
        for j in range(3):
            big[n + j, n + j + 1] = 1.0
        e = scipy.linalg.expm(big * dt)
        self.phi = e[:n, :n]
        self.gam = e[:n, n:]
        self.x = np.zeros(n)
        self.delay = specimen.tau / dt
        self._raw = np.zeros(int(math.ceil(self.delay)) + 4)
        self._del = np.zeros(4)

    def idle(self, seconds):  # noqa: D102
        if seconds <= 0:
            return
        steps = int(round(seconds / self.dt))
        if steps:
            self.x = np.linalg.matrix_power(self.phi, steps) @ self.x
        self._raw[:] = 0.0
        self._del[:] = 0.0

    def step(self, commands):  # noqa: D102
        out = np.empty((4, commands.size))
        whole = int(math.floor(self.delay))
        frac = self.delay - whole
        dt = self.dt
        r = self._raw
        for k, u_now in enumerate(commands):
            r[1:] = r[:-1]
            r[0] = u_now
            if frac:
                u_del = _catmull_rom(
                    r[whole + 2], r[whole + 1], r[whole], r[max(whole - 1, 0)], 1.0 - frac
                )
            else:
                u_del = r[whole]
            self._del[1:] = self._del[:-1]
            self._del[0] = u_del
            p3, p2, p1, p0 = self._del
            w = np.array(
                [
                    p1,
                    0.5 * (p2 - p0) / dt,
                    (2 * p0 - 5 * p1 + 4 * p2 - p3) / dt**2,
                    3 * (3 * p1 - p0 - 3 * p2 + p3) / dt**3,
                ]
            )
            out[:, k] = self.c @ self.x + self.d * p1
            self.x = self.phi @ self.x + self.gam @ w
        return out


class OldServer:
    """The emulator's session before chunking: one sensor read per sample."""

    def __init__(self, model, sensors, pretension, rng, fs):
        self.model, self.sensors, self.pretension, self.rng, self.fs = (
            model,
            sensors,
            pretension,
            rng,
            fs,
        )
        self.pending = deque()
        self.ready = deque()
        self.last_due = None
        self.first_due = None
        self.flushed = 0

    def _emit(self, commands, flush=False):
        outputs = self.model.step(commands)
        for k in range(commands.size):
            if not self.pending or (len(self.pending) < 3 and not flush):
                continue
            due, index = self.pending.popleft()
            tension, position, _ = self.sensors.read(
                np.array([due - self.first_due]),
                outputs[:, k : k + 1],
                pretension_n=self.pretension,
                rng=self.rng,
            )
            self.ready.append((due, [float(tension[0]), float(position[0]), float(index)]))

    def flush(self):  # noqa: D102
        if not self.flushed:
            self._emit(np.zeros(2), flush=True)
            self.flushed = 2

    def command(self, due, antagonist, index):  # noqa: D102
        if self.first_due is None:
            self.first_due = due
        if self.last_due is not None and due - self.last_due > 1.5 / self.fs:
            self.flush()
            self.model.idle(due - self.last_due - (1.0 + self.flushed) / self.fs)
            self.pending.clear()
        self.flushed = 0
        self.pending.append((due, index))
        self._emit(np.array([antagonist]))
        self.last_due = due


# --- the benchmark ------------------------------------------------------------------------


def stream(n):
    """Due times, commands and indices: a 20 Hz sine, 0.2 s of pause half way."""
    k = np.arange(n)
    due = 100.0 + k / FS + np.where(k >= n // 2, 0.2, 0.0)
    u = 0.02 * np.sin(2 * np.pi * 20.0 * k / FS) * (k < n // 2 - 50) + 0.01 * np.sin(
        2 * np.pi * 50.0 * k / FS
    ) * (k >= n // 2)
    return due, u, k.astype(float)


def model(cls):
    return cls(SPECIMENS["elbow_mech"], alpha=1.5, sample_rate_hz=FS)


def run_old(due, u, idx, sensors):
    server = OldServer(model(OldStreamingSpecimen), sensors, 40.0, np.random.default_rng(0), FS)
    t0 = time.process_time()  # once the model is built: that happens once per stream
    for d, a, i in zip(due.tolist(), u.tolist(), idx.tolist(), strict=True):
        server.command(d, a, i)
    server.flush()
    rows = [(d, *s) for d, s in server.ready]
    server.ready.clear()
    return time.process_time() - t0, np.array(rows)


def run_new(due, u, idx, sensors, chunk):
    """Chunks of ``chunk`` samples, the measurements taken out after each (one read each)."""
    server = _Server(model(StreamingSpecimen), sensors, 40.0, np.random.default_rng(0), FS)
    got = []
    t0 = time.process_time()
    for lo in range(0, due.size, chunk):
        server.command(due[lo : lo + chunk], u[lo : lo + chunk], idx[lo : lo + chunk])
        got.append(np.column_stack(server.take_due(np.inf)))
    server.flush()
    got.append(np.column_stack(server.take_due(np.inf)))
    return time.process_time() - t0, np.concatenate(got)


def run_served(due, u, idx, sensors, chunk=50, lead=0.25):
    """As the serving loop runs: chunks arrive ``lead`` ahead, taken out when due."""
    server = _Server(model(StreamingSpecimen), sensors, 40.0, np.random.default_rng(0), FS)
    t0 = time.process_time()
    for lo in range(0, due.size, chunk):
        server.command(due[lo : lo + chunk], u[lo : lo + chunk], idx[lo : lo + chunk])
        server.take_due(due[lo] - lead)
    server.flush()
    server.take_due(np.inf)
    return time.process_time() - t0


def run_model(cls, u, chunk):
    m = model(cls)
    t0 = time.process_time()
    out = [m.step(u[lo : lo + chunk]) for lo in range(0, u.size, chunk)]
    return time.process_time() - t0, np.concatenate(out, axis=1)


def best(repeats, f):
    return min(f() for _ in range(repeats))


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seconds", type=float, default=2.0, help="stream length [s]")
    ap.add_argument("--repeats", type=int, default=3, help="best of this many runs")
    args = ap.parse_args()
    n = int(args.seconds * FS)
    due, u, idx = stream(n)

    # agreement: the models' outputs, and the measurements (ideal sensors) with their times
    _, y_old = run_model(OldStreamingSpecimen, u, n)
    _, y_new = run_model(StreamingSpecimen, u, 77)
    model_err = (np.abs(y_old - y_new).max(axis=1) / np.abs(y_old).max(axis=1)).max()
    _, ref = run_old(due, u, idx, SensorModel.ideal())
    _, new = run_new(due, u, idx, SensorModel.ideal(), 77)
    same = ref.shape == new.shape and np.array_equal(ref[:, [0, 3]], new[:, [0, 3]])

    sensors = SensorModel()
    r = args.repeats
    old_s = best(r, lambda: run_old(due, u, idx, sensors)[0]) / n
    old_m = best(r, lambda: run_model(OldStreamingSpecimen, u, 1)[0]) / n
    load = os.getloadavg()[0]
    print(f"{n} samples at {FS:g} Hz, elbow_mech, one pause; best of {r} runs; load {load:.1f}")
    print(
        f"model outputs agree to {model_err:.1e} (relative); measurement times and indices ", end=""
    )
    print("identical" if same else "DIFFER")
    print(f"{'chunk':>6} {'us/sample':>10} {'x faster':>9} {'of real time':>13} {'model only':>11}")
    print(f"{'old':>6} {old_s * 1e6:10.1f} {1.0:9.1f} {old_s * FS:13.1%} {old_m * 1e6:9.1f}us")
    for chunk in (1, 32, 100, 500, 4096):
        new_s = best(r, lambda c=chunk: run_new(due, u, idx, sensors, c)[0]) / n
        new_m = best(r, lambda c=chunk: run_model(StreamingSpecimen, u, c)[0]) / n
        print(
            f"{chunk:>6} {new_s * 1e6:10.1f} {old_s / new_s:9.1f} {new_s * FS:13.1%}"
            f" {new_m * 1e6:9.2f}us"
        )
    served = best(r, lambda: run_served(due, u, idx, sensors)) / n
    print(
        f"served: 50-sample chunks 0.25 s ahead, taken out when due: {served * 1e6:.1f} us/sample,"
        f" {old_s / served:.1f}x faster, {served * FS:.1%} of real time"
    )


if __name__ == "__main__":
    main()
