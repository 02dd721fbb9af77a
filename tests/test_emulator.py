"""The rig emulator's chunked model and session, against a per-sample reference (no LSL)."""

from __future__ import annotations

import dataclasses
import math
from functools import cache

import numpy as np
import pytest
import scipy.linalg
from hypothesis import example, given, settings
from hypothesis import strategies as st

from sysid_jms.acquisition import emulator
from sysid_jms.acquisition.emulator import _serve_stream, _Server
from sysid_jms.acquisition.sim import SPECIMENS, SensorModel
from sysid_jms.acquisition.streaming import StreamingSpecimen
from sysid_jms.model import balance, physical_matrices

FS = 5000.0
ALPHA = 1.5
N = 1500
# delays of 7.5 samples (elbow_mech), 5 (damped), none (table1), 0.3 (the cubic through the
# newest samples, the one ahead of them not yet received) and 100.3 (more than a block)
CASES = {
    "elbow_mech": SPECIMENS["elbow_mech"],
    "damped": SPECIMENS["damped"],
    "table1": SPECIMENS["table1"],
    "short_delay": dataclasses.replace(SPECIMENS["elbow_mech"], tau=0.3 / FS),
    "long_delay": dataclasses.replace(SPECIMENS["elbow_mech"], tau=100.3 / FS),  # > a block
}


class Reference:
    """Per sample, from the balanced state space: a delayed Catmull-Rom command, held exactly.

    The command between delayed samples ud[k-2] and ud[k-1] is the Catmull-Rom cubic
    q(s) = sum_i c_i s^i (s in [0, 1]) through ud[k-3..k]; the state over one sample
    is x(1) = e^(A dt) x(0) + sum_i c_i G_i with G_i = int_0^1 e^(A dt (1 - s)) B dt s^i ds,
    each G_i from its own augmented exponential (x' = A dt x + B dt i! z_i, z_i' = z_(i-1)).
    Output k is C x_k + D ud[k - 2], x_0 = 0.
    """

    def __init__(self, specimen, fs=FS, alpha=ALPHA):
        a, b, c, d = physical_matrices(specimen, alpha=alpha)
        self.a, b, self.c, _ = balance(a, b, c)
        self.d = d[:, 0]
        n = self.a.shape[0]
        self.phi = scipy.linalg.expm(self.a / fs)
        self.g = []
        for i in range(4):
            m = np.zeros((n + 4, n + 4))
            m[:n, :n] = self.a / fs
            m[:n, n + i] = b[:, 0] / fs * math.factorial(i)
            for j in range(1, 4):
                m[n + j, n + j - 1] = 1.0  # z_j' = z_(j-1), z_0 = 1: z_j = s^j / j!
            self.g.append(scipy.linalg.expm(m)[:n, n])
        self.delay = specimen.tau * fs
        self.x = np.zeros(n)
        self.u: list[float] = []  # raw samples since the last idle
        self.ud: list[float] = []  # delayed samples since the last idle

    @staticmethod
    def cubic(p0, p1, p2, p3):
        return (
            p1,
            0.5 * (p2 - p0),
            0.5 * (2 * p0 - 5 * p1 + 4 * p2 - p3),
            0.5 * (-p0 + 3 * p1 - 3 * p2 + p3),
        )

    def delayed(self, k):
        def u(j):
            return self.u[j] if j >= 0 else 0.0

        whole = math.floor(self.delay)
        frac = self.delay - whole
        if not frac:
            return u(k - whole)
        s = 1.0 - frac  # k - delay lies between samples k - whole - 1 and k - whole
        p3 = u(min(k - whole + 1, k))  # the sample after them, if received
        c = self.cubic(u(k - whole - 2), u(k - whole - 1), u(k - whole), p3)
        return sum(ci * s**i for i, ci in enumerate(c))

    def step(self, commands):
        out = []
        for value in commands:
            self.u.append(float(value))
            k = len(self.u) - 1
            self.ud.append(self.delayed(k))

            def ud(j):
                return self.ud[j] if j >= 0 else 0.0

            out.append(self.c @ self.x + self.d * ud(k - 2))
            c = self.cubic(ud(k - 3), ud(k - 2), ud(k - 1), ud(k))
            self.x = self.phi @ self.x + sum(ci * gi for ci, gi in zip(c, self.g, strict=True))
        return np.array(out).reshape(-1, 4).T

    def idle(self, seconds):
        self.x = np.linalg.matrix_power(self.phi, round(seconds * FS)) @ self.x
        self.u, self.ud = [], []


def commands(n=N, seed=0):
    """A chirp plus white noise: smooth and rough, both load-cell and elbow modes."""
    rng = np.random.default_rng(seed)
    t = np.arange(n) / FS
    return 0.01 * np.sin(2 * np.pi * (5 + 400 * t) * t) + 0.003 * rng.standard_normal(n)


@cache
def reference(case):
    return Reference(CASES[case]).step(commands())


def relative_error(got, want):
    return (np.abs(got - want).max(axis=1) / np.abs(want).max(axis=1)).max()


def split(values, cuts):
    return np.split(values, sorted(cuts))


def test_the_reference_agrees_with_the_exact_frequency_response():
    # the oracle itself: an independent check that it is the model (to (w dt)^4)
    from sysid_jms.model import frequency_response

    spec = CASES["elbow_mech"]
    f = 66.0
    t = np.arange(int(0.6 * FS)) / FS
    y = Reference(spec).step(0.01 * np.cos(2 * np.pi * f * t))[0]
    keep = t > 0.4
    ts = t[keep] - 2 / FS  # output k belongs to command k - 2
    basis = np.column_stack([np.cos(2 * np.pi * f * ts), np.sin(2 * np.pi * f * ts)])
    basis = np.column_stack([basis, np.ones(keep.sum())])
    c, *_ = np.linalg.lstsq(basis, y[keep], rcond=None)
    truth = frequency_response(spec, [f], alpha=ALPHA).tension[0]
    assert abs((c[0] - 1j * c[1]) / 0.01 / truth - 1) < 2e-3


@pytest.mark.parametrize("case", list(CASES))
def test_one_chunk_matches_the_per_sample_reference(case):
    model = StreamingSpecimen(CASES[case], alpha=ALPHA, sample_rate_hz=FS)
    assert relative_error(model.step(commands()), reference(case)) < 1e-9


@st.composite
def split_points(draw, n=N):
    """Up to 50 cuts anywhere (empty chunks too), and a run of one-sample chunks."""
    cuts = draw(st.lists(st.integers(0, n), max_size=50))
    start = draw(st.integers(0, n))
    return cuts + list(range(start, min(n, start + draw(st.integers(0, 100)))))


@settings(max_examples=40)
@given(case=st.sampled_from(list(CASES)), cuts=split_points())
def test_any_split_into_chunks_gives_the_reference_outputs(case, cuts):
    model = StreamingSpecimen(CASES[case], alpha=ALPHA, sample_rate_hz=FS)
    chunks = split(commands(), cuts)
    parts = [model.step(chunk) for chunk in chunks]
    assert all(p.shape == (4, c.size) for p, c in zip(parts, chunks, strict=True))
    assert relative_error(np.concatenate(parts, axis=1), reference(case)) < 1e-9


def test_idle_carries_the_state_through_a_pause_and_forgets_the_command():
    spec = CASES["elbow_mech"]
    model = StreamingSpecimen(spec, alpha=ALPHA, sample_rate_hz=FS)
    ref = Reference(spec)
    u = commands()
    got, want = [], []
    for lo, hi in ((0, 400), (400, 401), (401, 1500)):
        got.append(model.step(u[lo:hi]))
        want.append(ref.step(u[lo:hi]))
        model.idle(0.0123)
        ref.idle(0.0123)
    assert relative_error(np.concatenate(got, axis=1), np.concatenate(want, axis=1)) < 1e-9


# ---- the session: pending outputs, pauses, one sensor read for many samples --------------


def stream_with_pauses(lengths, gaps, seed=1):
    """Due times, commands and indices of steps of the given lengths, paused ``gaps`` samples."""
    due, idx = [], []
    t, k = 1000.0, 0
    for n, gap in zip(lengths, gaps, strict=True):
        due.append(t + np.arange(n) / FS)
        idx.append(k + np.arange(n))
        t += (n - 1 + gap) / FS
        k += n + 7
    u = commands(sum(lengths), seed)
    return np.concatenate(due), u, np.concatenate(idx).astype(float)


def serve(due, u, idx, cuts, sensors=None, pretension=40.0):
    server = _Server(
        StreamingSpecimen(CASES["elbow_mech"], alpha=ALPHA, sample_rate_hz=FS),
        sensors or SensorModel.ideal(),
        pretension,
        np.random.default_rng(0),
        FS,
    )
    got = []
    for d, a, i in zip(split(due, cuts), split(u, cuts), split(idx, cuts), strict=True):
        server.command(d, a, i)
        got.append(np.column_stack(server.take_due(np.inf)))
    server.flush()
    got.append(np.column_stack(server.take_due(np.inf)))
    return np.concatenate(got)


def expected_measurements(lengths, gaps, u, pretension=40.0):
    """Per step: the commands and two zero samples through the reference, then the pause."""
    ref = Reference(CASES["elbow_mech"])
    rows, lo = [], 0
    for n, gap in zip(lengths, gaps, strict=True):
        out = ref.step(np.concatenate([u[lo : lo + n], [0.0, 0.0]]))
        rows.append(np.column_stack([pretension + out[0, 2:], out[2, 2:]]))
        ref.idle((gap - 3) / FS)
        lo += n
    return np.concatenate(rows)


@settings(max_examples=20)
@example(lengths=[5, 5, 5], gap=4, cuts=[5])  # a chunk that opens with a pause and has another
@given(
    lengths=st.lists(st.integers(1, 150), min_size=1, max_size=3),
    gap=st.integers(4, 40),
    cuts=split_points(450),
)
def test_the_session_answers_every_command_once_in_order_however_it_is_chunked(lengths, gap, cuts):
    gaps = [gap + 3 * i for i in range(len(lengths))]
    due, u, idx = stream_with_pauses(lengths, gaps)
    cuts = [c for c in cuts if c <= due.size]
    got = serve(due, u, idx, cuts)
    # every command gets one measurement, stamped with its due time, in order
    assert np.array_equal(got[:, 0], due) and np.array_equal(got[:, 3], idx)
    # and each value is the reference's, two samples on (the cubic needs the next sample):
    # ideal sensors, so to the 32-bit ADC step
    want = expected_measurements(lengths, gaps, u)
    assert np.allclose(got[:, 1], want[:, 0], rtol=0, atol=2 * 500 / 2**32 + 1e-9)
    assert np.allclose(got[:, 2], want[:, 1], rtol=0, atol=2 * 0.1 / 2**32 + 1e-12)


def test_the_sensors_are_read_once_for_what_falls_due_and_measurements_wait_for_their_time():
    reads = []

    class Counting(SensorModel):
        def read(self, t, outputs, **kw):
            reads.append(t.size)
            return super().read(t, outputs, **kw)

    due, u, idx = stream_with_pauses([600], [5])
    server = _Server(
        StreamingSpecimen(CASES["elbow_mech"], alpha=ALPHA, sample_rate_hz=FS),
        Counting(),
        40.0,
        np.random.default_rng(0),
        FS,
    )
    for lo in range(0, 600, 100):  # six chunks, sent ahead of their time
        server.command(due[lo : lo + 100], u[lo : lo + 100], idx[lo : lo + 100])
    assert reads == []
    early, _ = server.take_due(due[0] - 1e-6)
    assert early.size == 0 and reads == []
    first, rows = server.take_due(due[99])
    assert np.array_equal(first, due[:100]) and np.array_equal(rows[:, 2], idx[:100])
    assert reads == [598]  # all the owed outputs at once (the last two wait for the next)
    rest, _ = server.take_due(np.inf)
    assert np.array_equal(rest, due[100:598]) and reads == [598]
    server.flush()
    last, _ = server.take_due(np.inf)
    assert np.array_equal(last, due[598:]) and reads == [598, 2]


def test_one_sample_at_a_time_gives_the_same_sequence_and_values_as_one_chunk():
    due, u, idx = stream_with_pauses([150, 2, 80], [20, 4, 9])
    ones = serve(due, u, idx, range(1, due.size))
    whole = serve(due, u, idx, [])
    assert np.array_equal(ones[:, [0, 3]], whole[:, [0, 3]])
    assert np.array_equal(whole[:, 0], due) and np.array_equal(whole[:, 3], idx)
    assert np.allclose(ones[:, 1:3], whole[:, 1:3], rtol=0, atol=1e-6)


def test_a_one_sample_step_is_answered_by_its_own_output():
    # the cubic's output for command k comes two samples on, also when the step is one
    # sample long (the flush's second zero sample), not one
    due, u, idx = stream_with_pauses([1, 50, 1], [10, 10, 10])
    got = serve(due, u, idx, [1, 2, 51])
    want = expected_measurements([1, 50, 1], [10, 10, 10], u)
    assert np.array_equal(got[:, 3], idx)
    assert np.allclose(got[:, 1], want[:, 0], rtol=0, atol=1e-6)


def test_chunks_of_unequal_lengths_are_refused():
    server = _Server(
        StreamingSpecimen(CASES["elbow_mech"], alpha=ALPHA, sample_rate_hz=FS),
        SensorModel(),
        40.0,
        np.random.default_rng(0),
        FS,
    )
    with pytest.raises(ValueError, match="same length"):
        server.command([1.0, 2.0], [0.0], [0.0, 1.0])


# ---- the serving loop, with a stand-in for pylsl ------------------------------------------


class LostError(Exception):
    pass


class FakeLsl:
    """A clock, an inlet that plays scripted chunks and an outlet that records the pushes.

    Each pull waits its timeout on the fake clock. After the last chunk the inlet
    reports the stream lost one second on (``then="lost"``), or stays quiet.
    """

    class util:
        LostError = LostError

        class TimeoutError(RuntimeError):  # noqa: A001 - pylsl's own, not the builtin
            pass

    def __init__(self, chunks, then="lost"):
        self.chunks = list(chunks)  # (arrival time, rows, stamps)
        self.then = then
        self.now = self.chunks[0][0] - 0.02
        self.lost_at = self.chunks[-1][2][-1] + 1.0
        self.pushed = []  # (time pushed, samples, stamps)

    def local_clock(self):
        return self.now

    def pull_chunk(self, timeout, max_samples):  # the inlet
        self.now += timeout
        if self.chunks and self.chunks[0][0] <= self.now:
            self.arrived = self.now
            _, rows, stamps = self.chunks.pop(0)
            return rows, stamps
        if self.then == "lost" and self.now > self.lost_at:
            raise LostError
        return [], []

    def time_correction(self, timeout):
        return 0.0

    def push_chunk(self, samples, stamps):  # the outlet
        self.pushed.append((self.now, np.array(samples), list(stamps)))


def scripted(due, u, idx, size=137, lead=0.25):
    """The toolkit's chunks: sent ``lead`` seconds ahead of the first sample's due time."""
    chunks = []
    for lo in range(0, due.size, size):
        rows = np.column_stack([u, ALPHA * u, idx])[lo : lo + size].tolist()
        chunks.append((due[lo] - lead, rows, due[lo : lo + size].tolist()))
    return chunks


def run_loop(lsl):
    model = StreamingSpecimen(CASES["elbow_mech"], alpha=ALPHA, sample_rate_hz=FS)
    _serve_stream(lsl, lsl, lsl, model, SensorModel(), 40.0, np.random.default_rng(0), FS)


def test_the_loop_pushes_each_measurement_when_due_and_ends_when_the_stream_is_lost():
    due, u, idx = stream_with_pauses([900, 700], [600, 5])
    lsl = FakeLsl(scripted(due, u, idx))
    run_loop(lsl)  # the real clock: 30 s of quiet never pass
    stamps = np.concatenate([p[2] for p in lsl.pushed])
    samples = np.concatenate([p[1] for p in lsl.pushed])
    assert np.array_equal(stamps, due) and np.array_equal(samples[:, 2], idx)
    assert samples.shape == (due.size, 3)
    assert all(max(s) <= at for at, _, s in lsl.pushed)  # never before its time
    assert all(at - max(s) < 0.03 for at, _, s in lsl.pushed)  # and soon after it
    assert np.all(np.abs(samples[:, 0] - 40.0) < 30.0)  # tension about the pretension
    assert lsl.now > lsl.lost_at


def test_the_loop_flushes_then_ends_after_30_s_of_quiet(monkeypatch):
    due, u, idx = stream_with_pauses([300], [5])
    lsl = FakeLsl(scripted(due, u, idx), then="quiet")
    monkeypatch.setattr(emulator, "time", type("Clock", (), {"monotonic": lsl.local_clock}))
    run_loop(lsl)
    stamps = np.concatenate([p[2] for p in lsl.pushed])
    assert np.array_equal(stamps, due)  # the last two came out with the flush
    assert 30.0 < lsl.now - lsl.arrived < 30.1  # it gave up after 30 s without a sample


def test_the_loop_ends_when_the_stream_is_lost_while_the_clocks_are_compared():
    class LostOnClock(FakeLsl):
        def time_correction(self, timeout):
            raise LostError

    due, u, idx = stream_with_pauses([300], [5])
    lsl = LostOnClock(scripted(due, u, idx), then="quiet")
    run_loop(lsl)  # returns (the real clock: 30 s of quiet never pass)
    assert lsl.pushed == [] and len(lsl.chunks) == 2  # nothing answered after the first chunk
