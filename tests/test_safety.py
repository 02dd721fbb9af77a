"""The safety guard both rigs share: no stream of samples passes an over-limit sample unstopped.

The properties are checked against oracles written here, row by row in plain
Python, sharing nothing with sysid_jms.acquisition.safety but its interface.
"""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from sysid_jms.acquisition import SampleGuard, StreamTolerance
from sysid_jms.excitation import Limits

LIMITS = Limits(
    max_tension_n=100.0, min_tension_n=5.0, max_velocity_mps=0.3, max_displacement_m=0.02
)
FS = 1000.0
TOL = StreamTolerance(
    late_s=0.05, max_gap_s=0.005, max_dropped_fraction=0.02, max_late_fraction=0.02
)


def guard(n, command=0.01, tolerance=TOL):
    u = np.full(n, command)
    return SampleGuard(
        LIMITS,
        alpha=1.5,
        command_mps=u,
        displacement_m=u / 50.0,
        sample_rate_hz=FS,
        tolerance=tolerance,
    )


def rows_for(slots, tension=40.0):
    slots = np.asarray(slots)
    return np.column_stack([np.full(slots.size, tension), np.zeros(slots.size), slots])


def ident(stamps, said):
    return said.astype(np.int64)


def test_a_nan_does_not_blind_the_limit_for_the_rest_of_the_step():
    # the red team's case: one NaN at sample 1000, then 500 N from sample 2000 (limit 100 N)
    g = guard(3000)
    assert g.sent(3000) is None
    rows = rows_for(np.arange(3000))
    rows[1000, 0] = np.nan
    rows[2000:, 0] = 500.0
    stop = g.receive(rows[:1500], np.arange(1500) / FS, now_slot=np.arange(1500.0), locate=ident)
    assert stop is not None and stop.kind == "fault" and "non-finite tension_n" in stop.reason
    # stopped for good: nothing later is taken, and the guard keeps saying stop
    again = g.receive(rows[1500:], np.arange(1500, 3000) / FS, now_slot=3000.0, locate=ident)
    assert again is stop and g.finish() is stop and not g.received[1500:].any()


def test_a_missing_sample_does_not_blind_the_limit_either():
    g = guard(3000)
    g.sent(3000)
    keep = np.delete(np.arange(3000), 1000)  # one sample never sent
    rows = rows_for(keep)
    rows[keep >= 2000, 0] = 500.0
    first = keep < 1500
    assert (
        g.receive(rows[first], keep[first] / FS, now_slot=keep[first] + 1.0, locate=ident) is None
    )
    assert g.judge(1500.0) is None  # a single dropped sample is within tolerance
    stop = g.receive(rows[~first], keep[~first] / FS, now_slot=keep[~first] + 1.0, locate=ident)
    assert (
        stop.kind == "limit" and stop.index == 2000 and "500 N above max_tension_n" in stop.reason
    )


@pytest.mark.parametrize(
    "rows, stamps, why",
    [
        (np.full((5, 3), np.nan), np.arange(5) / FS, "non-finite"),
        (rows_for(range(5)), np.array([0.004, 0.003, 0.002, 0.001, 0.0]), "ran backwards"),
        ([[1.0, 2.0]] * 5, np.arange(5) / FS, "shape"),
        ([[40.0]] * 5, np.arange(5) / FS, "shape"),
        ([["40", "0", "1"]] * 5, np.arange(5) / FS, "not numbers"),
        ([[40.0, 0.0, 1.0], [40.0, 0.0]], [0.0, 0.001], "ragged"),
        (rows_for(range(5)), np.arange(4) / FS, "4 time stamps for 5"),
        (rows_for([0, 1, 2, 900, 4]), np.arange(5) / FS, "not yet sent"),
    ],
)
def test_streams_that_cannot_be_checked_are_faults(rows, stamps, why):
    g = guard(1000)
    g.sent(100)
    stop = g.receive(rows, stamps, now_slot=10.0, locate=ident)
    assert stop is not None and stop.kind == "fault" and why in stop.reason


def test_stamps_drifting_back_slowly_are_a_fault_too():
    # each stamp only 0.4 samples before its neighbour, but 20 ms back over the chunk
    g = guard(1000)
    g.sent(1000)
    stamps = 0.1 - np.arange(50) * 0.4 / FS
    stop = g.receive(rows_for(range(50)), stamps, now_slot=np.arange(50.0), locate=ident)
    assert stop is not None and stop.kind == "fault" and "ran backwards" in stop.reason


def test_a_flood_of_repeated_or_stray_measurements_is_a_fault():
    g = guard(1000)
    g.sent(1000)
    slots = np.repeat(np.arange(10), 20)  # every measurement twenty times
    stop = g.receive(rows_for(slots), np.sort(slots) / FS, now_slot=10.0, locate=ident)
    assert stop.kind == "fault" and "flood" in stop.reason


def test_silence_and_a_lagging_stream_are_faults_but_a_prompt_stream_is_not():
    g = guard(1000)
    g.sent(1000)
    assert (
        g.receive(
            rows_for(range(200)), np.arange(200) / FS, now_slot=np.arange(200.0), locate=ident
        )
        is None
    )
    assert g.judge(200.0 + 50.0) is None  # due within late_s (50 samples): not yet missing
    # then silence: 5 samples past late_s is a gap of max_gap_s, the sixth a fault
    assert g.judge(200.0 + 50.0 + 5.0) is None
    stop = g.judge(200.0 + 50.0 + 6.5)
    assert stop.kind == "fault" and "consecutive samples" in stop.reason
    # a stream that lags by seconds is silence at its due time
    lag = guard(1000)
    lag.sent(1000)
    assert lag.judge(2000.0).kind == "fault"


def test_too_many_late_or_dropped_samples_are_faults():
    late = guard(1000)
    late.sent(1000)
    # 21 of 1000 samples arrive 60 samples after they were due (late_s is 50): over 2 %
    slots = np.arange(21)
    stop = late.receive(rows_for(slots), slots / FS, now_slot=81.0, locate=ident)
    assert stop.kind == "fault" and "arrived more than late_s" in stop.reason
    dropped = guard(1000)
    dropped.sent(1000)
    keep = np.setdiff1d(np.arange(1000), np.arange(0, 1000, 40))  # every 40th missing: 25
    assert dropped.receive(rows_for(keep), keep / FS, now_slot=keep + 1.0, locate=ident) is None
    stop = dropped.finish()
    assert stop.kind == "fault" and "25 of 1000 measurements missing" in stop.reason


def test_commands_over_a_limit_are_never_sent():
    g = guard(100, command=0.25)  # alpha 1.5: the agonist would move at 0.375 m/s
    stop = g.sent(10)
    assert stop.kind == "limit" and "velocity" in stop.reason and g.pushed == 0


# -- properties over arbitrary streams ------------------------------------------------------------

finite = st.floats(-1e3, 1e3, allow_nan=False)
anything = st.one_of(
    finite,
    st.sampled_from([math.nan, math.inf, -math.inf, 1e300, -1e300, 0.0, 100.0, 100.0001, 4.99]),
)


@st.composite
def chunks(draw, n):
    """One call of the rig: a chunk of rows (often well-formed, sometimes not)."""
    m = draw(st.integers(0, 12))
    form = draw(st.sampled_from(["ok"] * 6 + ["cols", "text", "stamps"]))
    slots = draw(st.lists(st.integers(-5, n + 5), min_size=m, max_size=m))
    tension = draw(st.lists(st.one_of(st.floats(5.0, 100.0), anything), min_size=m, max_size=m))
    position = draw(st.lists(anything, min_size=m, max_size=m))
    rows: object = [[t, p, float(k)] for t, p, k in zip(tension, position, slots, strict=True)]
    stamps: object = sorted(k / FS for k in slots)
    if form == "cols":
        rows = [r[: draw(st.integers(0, 2))] for r in rows]
    elif form == "text":
        rows = [[str(v) for v in r] for r in rows]
    elif form == "stamps":
        stamps = draw(st.lists(anything, min_size=m, max_size=m))
    now = draw(st.floats(0.0, n + 100.0))
    return rows, stamps, now


def oracle_must_stop(rows, stamps):
    """True when a chunk holds something the guard must stop on, row by row (no numpy)."""
    if not rows and not stamps:
        return False
    if len(rows) != len(stamps):
        return True
    for row, stamp in zip(rows, stamps, strict=True):
        if len(row) != 3 or not all(isinstance(v, float) for v in row):
            return True
        if not all(math.isfinite(v) for v in row) or not math.isfinite(stamp):
            return True
        if row[0] > LIMITS.max_tension_n or row[0] < LIMITS.min_tension_n:
            return True
    return False


@settings(max_examples=120)
@given(data=st.data(), n=st.integers(1, 60))
def test_no_stream_passes_an_over_limit_or_unreadable_sample_unstopped(data, n):
    g = guard(n)
    stopped = None
    snapshot = None
    for _ in range(data.draw(st.integers(1, 8))):
        action = data.draw(st.sampled_from(["sent", "receive", "receive", "judge"]))
        if action == "sent":
            result = g.sent(data.draw(st.integers(0, n)))
        elif action == "judge":
            result = g.judge(data.draw(st.floats(-10.0, n + 200.0)))
        else:
            rows, stamps, now = data.draw(chunks(n))
            must = oracle_must_stop(rows, stamps)
            result = g.receive(rows, stamps, now_slot=now, locate=ident)
            if must:  # the oracle saw an over-limit, non-finite or malformed row
                assert result is not None
        if stopped is not None:  # a stop is for good, and freezes what was recorded
            assert result is stopped
            assert np.array_equal(g.tension_n, snapshot, equal_nan=True)
        elif result is not None:
            stopped, snapshot = result, g.tension_n.copy()
            assert 0 <= result.index < max(n, 1) and result.reason
    final = g.finish()
    if final is None:
        # a step the guard let through is sound: every placed sample is finite and within
        # the limits, and the missing ones stay within the tolerance (oracle: plain loops)
        placed = [float(v) for v in g.tension_n if not math.isnan(v)]
        assert all(LIMITS.min_tension_n <= v <= LIMITS.max_tension_n for v in placed)
        missing = n - len(placed)
        assert missing <= TOL.max_dropped_fraction * n
        run = longest = 0
        for got in g.received:
            run = 0 if got else run + 1
            longest = max(longest, run)
        assert longest <= TOL.max_gap_s * FS


# drops tolerated up to 10 %, so that a hole longer than max_gap_s is caught by the gap rule alone
LOOSE = StreamTolerance(
    late_s=0.05, max_gap_s=0.005, max_dropped_fraction=0.1, max_late_fraction=0.1
)


@st.composite
def streams(draw, n):
    """A rig's stream over one step: mostly sound, each sample with a drawn fate."""
    fates = ["ok"] * n
    events = st.tuples(
        st.integers(0, n - 1),
        st.sampled_from(["drop", "drop", "late", "high", "low", "nan", "dup"]),
    )
    for k, fate in draw(st.lists(events, max_size=4)):  # a few events, often none that must stop
        fates[k] = fate
    every = draw(st.one_of(st.none(), st.integers(3, 40)))
    if every is not None:  # isolated drops, sometimes more than the tolerated fraction
        fates[::every] = ["drop"] * len(fates[::every])
    gap = draw(st.one_of(st.none(), st.tuples(st.integers(0, n - 1), st.integers(1, 12))))
    if gap is not None:  # a hole around max_gap_s (5 samples)
        fates[gap[0] : gap[0] + gap[1]] = ["drop"] * len(fates[gap[0] : gap[0] + gap[1]])
    cuts = sorted(set(draw(st.lists(st.integers(1, max(n - 1, 1)), max_size=8))))
    latency = draw(st.one_of(st.floats(0.0, 49.0), st.floats(0.0, 80.0)))  # late_s: 50 samples
    silence = draw(st.one_of(st.none(), st.integers(0, n)))
    return fates, cuts, latency, silence


@settings(max_examples=120)
@given(data=st.data(), n=st.integers(20, 250))
def test_a_mostly_sound_stream_stops_exactly_when_it_must(data, n):
    fates, cuts, latency, silence = data.draw(streams(n))
    g = guard(n, tolerance=LOOSE)
    assert g.sent(n) is None
    stop = None
    bad_seen = False
    for lo, hi in zip([0, *cuts], [*cuts, n], strict=True):
        rows, stamps, arrive = [], [], []
        for k in range(lo, hi):
            fate = fates[k]
            if fate == "drop" or (silence is not None and k >= silence):
                continue
            tension = {"high": 100.5, "low": 4.5, "nan": math.nan}.get(fate, 40.0)
            copies = 2 if fate == "dup" else 1
            for _ in range(copies):
                rows.append([tension, 0.0, float(k)])
                stamps.append(k / FS)
                arrive.append(k + latency + (60.0 if fate == "late" else 0.0))
        now = max(arrive, default=float(hi))
        bad_seen |= any(not LIMITS.min_tension_n <= r[0] <= LIMITS.max_tension_n for r in rows)
        result = g.receive(rows, stamps, now_slot=np.array(arrive), locate=ident)
        if bad_seen:  # oracle: an over-limit or NaN tension was delivered in this chunk or before
            assert result is not None
        stop = stop or result
        if stop is None:
            stop = g.judge(now)
    final = stop or g.finish()
    if final is None:
        assert not bad_seen
        # the oracle, in plain loops: what was delivered on time and what never came
        received = [f != "drop" and (silence is None or k < silence) for k, f in enumerate(fates)]
        run = longest = 0
        for got in received:
            run = 0 if got else run + 1
            longest = max(longest, run)
        assert longest <= LOOSE.max_gap_s * FS
        assert received.count(False) <= LOOSE.max_dropped_fraction * n
        late = sum(
            1
            for k, got in enumerate(received)
            if got and (latency + 60.0 * (fates[k] == "late")) > LOOSE.late_s * FS
        )
        assert late <= LOOSE.max_late_fraction * n
    else:
        assert final.kind in ("limit", "fault")
