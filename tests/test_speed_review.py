"""Review of the FRF estimator's speed-up (1278bb8..HEAD): defects found, and equivalences held.

The first tests (``test_defect_*``) each showed one defect of the change: they
failed on 8e0c642 and passed on 1278bb8; the defects are mended (one, a
window's last bits depending on its batch, is accepted and bounded instead).
The others (``test_holds_*``) pin down what the review checked and found to
hold; they pass on both. The old-versus-new
tests build the package of 1278bb8 from this repository's git history (as
``sysid_old``, in a temporary directory) and are skipped where git or that
commit is not available.
"""

from __future__ import annotations

import gc
import importlib
import math
import shutil
import subprocess
import sys
import threading
import tracemalloc
from pathlib import Path

import numpy as np
import pytest
import scipy.fft

from sysid_jms.frf import estimate_step, estimate_steps, shape
from sysid_jms.frf.estimator import _Step
from sysid_jms.frf.flags import clipped_rows
from sysid_jms.frf.noise import NoiseRequest, _not_skirts, local_noise, local_noise_many
from sysid_jms.frf.settings import EstimatorSettings

OLD_COMMIT = "1278bb8"
REPO = Path(__file__).resolve().parents[1]


_HEAD_KERNELS = pytest.mark.skipif(
    not hasattr(shape, "_turn_table"), reason="HEAD's kernels (the table, the batched skirts)"
)


def _kept(m: int) -> np.ndarray:
    return np.ones(m // 2 + 1)


def _ar_noise(rng, shape_, coefficient):
    """AR(1) noise of ``shape_`` (rows, samples), by a plain recursion (no scipy.signal)."""
    e = rng.standard_normal(shape_)
    out = np.empty_like(e)
    out[..., 0] = e[..., 0]
    for i in range(1, e.shape[-1]):
        out[..., i] = coefficient * out[..., i - 1] + e[..., i]
    return out


def _ar_noise_fast(rng, shape_, coefficient):
    import scipy.signal

    return scipy.signal.lfilter([1.0], [1.0, -coefficient], rng.standard_normal(shape_), axis=-1)


def _sweep_step(f, fs, n, seed, ar=0.9, ring=0.3, outputs=2, command_noise=True):
    """A synthetic step: a sine through two outputs, AR noise, a decaying tone above f."""
    rng = np.random.default_rng(seed)
    t = np.arange(n) / fs
    u = 0.1 * np.sin(2 * np.pi * f * t)
    if command_noise:
        u = u + 1e-3 * _ar_noise_fast(rng, n, ar)
    out = {}
    for k in range(outputs):
        y = (1.5 + k) * np.sin(2 * np.pi * f * t + 0.3 * k) + 0.01 * _ar_noise_fast(rng, n, ar)
        y = y + ring * np.exp(-t / 0.3) * np.sin(2 * np.pi * 1.4 * f * t)
        out[f"o{k}"] = y
    return t, u, out, f


# ----------------------------------------------------------------------------------------
# defects: fail on HEAD, pass on 1278bb8
# ----------------------------------------------------------------------------------------


def test_defect_turn_table_cache_keeps_hundreds_of_megabytes_after_a_long_band():
    """shape._turn_table (lru_cache 32): a long band's table stays in memory after the call.

    Input: ``local_noise`` of a 2-channel residual of 600 011 samples at 5 kHz,
    f = 450 Hz and its harmonics (a step at the protocol's top frequency, f =
    fs / 10, of two minutes: the band is the whole spectrum, ~300 000 bins).
    The table holds cos and sin of 21 turns per bin, 336 bytes a bin, and is
    kept after the call (up to 32 lengths of it); building it needs ~2.5 times
    that again (peak 260 MB against 69 MB at 1278bb8). Observed on HEAD: ~100 MB
    retained after the call; at 1278bb8: ~2.4 MB (the log-sine cache).
    """
    rng = np.random.default_rng(0)
    residual = _ar_noise_fast(rng, (2, 600_011), 0.9)
    freqs = [450.0 * h for h in range(1, 6)]
    gc.collect()
    tracemalloc.start()
    try:
        before = tracemalloc.get_traced_memory()[0]
        out = local_noise(residual, _kept, 14, freqs, 5000.0, 256, np.zeros(2, bool))
        del out
        gc.collect()
        retained = tracemalloc.get_traced_memory()[0] - before
    finally:
        tracemalloc.stop()
    assert retained < 25e6, f"{retained / 1e6:.0f} MB kept after one call"


def test_defect_shape_fit_and_ar_fit_refuse_an_order_above_max_order():
    """shape.ar_fit / shape.shape_fit with order_max 25 (> MAX_ORDER = 20): ValueError.

    Input: 3 rows of an AR(0.9) periodogram (1001 bins), every bin but 0 valid,
    order_max = 25. ``_autocovariance`` reads only the table's 21 cosine rows
    (``cos[:lags]``), so 26 lags do not broadcast: "operands could not be
    broadcast together with shapes (..,21) (..,26)". At 1278bb8 (the DCT-I)
    both return filters of 26 taps.
    """
    rng = np.random.default_rng(4)
    x = _ar_noise(rng, (3, 2000), 0.9)
    power = np.abs(np.fft.rfft(x, axis=1)) ** 2 / 2000
    ok = np.ones(power.shape, dtype=bool)
    ok[:, 0] = False
    filters, aic = shape.ar_fit(power, shape.gap_fill(ok), 25)
    assert filters.shape == (3, 26) and np.isfinite(aic).all()
    np.testing.assert_array_equal(filters[:, 0], 1.0)
    chosen, d, models = shape.shape_fit(power, ok, 25)
    assert chosen.shape[0] == 3 and np.isfinite(chosen).all() and d.shape == (3,)


def test_a_window_judged_in_a_batch_is_as_alone_to_rounding():
    """noise.local_noise_many: a window's noise beside another equals it alone, to rounding.

    Found by the review: two residuals of 4096 samples, AR(0.9), one live
    channel each, at 7 Hz (seeds 100 and 0), judged together and the second
    alone, differed at ~1e-16 (1278bb8 kept them bit for bit: the DCT-I
    transforms each row alone). The autocovariance is now one BLAS product
    over the batch's rows, and OpenBLAS rounds a row differently with other
    rows beside it (seen with OpenBLAS 0.3.31, Haswell kernels): the module
    now promises "as alone, to rounding". This pins that bound, 1e-13
    relative: a row mixed with another's (an indexing defect) moves it by
    orders of magnitude more.
    """

    def request(seed):
        rng = np.random.default_rng(seed)
        residual = _ar_noise_fast(rng, (1, 4096), 0.9)
        return NoiseRequest(residual, _kept, 12, [7.0], 1000.0, 256, np.zeros(1, bool))

    b = request(0)
    together = local_noise_many([request(100), b])[1]
    alone = local_noise_many([b])[0]
    for x, y in zip(together, alone, strict=True):
        np.testing.assert_allclose(x.ar, y.ar, rtol=1e-13, atol=1e-13)
        np.testing.assert_allclose(x.spectrum, y.spectrum, rtol=1e-13, atol=0)
        assert x.dof == pytest.approx(y.dof, rel=1e-13)


def test_defect_shape_of_a_filter_without_taps_raises():
    """shape._trimmed via shape.shape_eval / shape_at: filters of shape (rows, 0) raise.

    Input: ``shape_eval(np.zeros((2, 0)), np.zeros(2), 100)``. ``_trimmed``
    reshapes to ``(-1, 0)``, which numpy refuses ("cannot reshape array of
    size 0 into shape (0)"); at 1278bb8 the FFT of no taps is 0, and the
    shape is the floor's 1e300 on every bin (as for an all-zero filter, which
    HEAD still gives). Unreachable from the estimator (a reused shape needs a
    tap), so low severity.
    """
    got = shape.shape_eval(np.zeros((2, 0)), np.zeros(2), 100)
    want = shape.shape_eval(np.zeros((2, 1)), np.zeros(2), 100)
    np.testing.assert_array_equal(got, want)


# ----------------------------------------------------------------------------------------
# what holds (pass on HEAD and on 1278bb8)
# ----------------------------------------------------------------------------------------


@pytest.fixture(scope="module")
def old():
    """The package of 1278bb8, imported as ``sysid_old`` (its imports are relative)."""
    git = shutil.which("git")
    if git is None:
        pytest.skip("no git")
    import tempfile

    root = Path(tempfile.mkdtemp(prefix="sysid_old_"))
    archive = subprocess.run(
        [git, "-C", str(REPO), "archive", OLD_COMMIT, "sysid_jms"],
        capture_output=True,
        check=False,
    )
    if archive.returncode != 0:
        pytest.skip(f"commit {OLD_COMMIT} not in this repository")
    tar = root / "old.tar"
    tar.write_bytes(archive.stdout)
    shutil.unpack_archive(tar, root)
    (root / "sysid_jms").rename(root / "sysid_old")
    sys.path.insert(0, str(root))
    try:
        yield importlib.import_module("sysid_old.frf")
    finally:
        sys.path.remove(str(root))
        for name in [m for m in sys.modules if m == "sysid_old" or m.startswith("sysid_old.")]:
            del sys.modules[name]
        shutil.rmtree(root, ignore_errors=True)


def _steps():
    cases = [
        (7.0, 2000.0, 4000, 0.9, 0.3),
        (3.0, 5000.0, 12000, 0.95, 0.5),
        (40.0, 5000.0, 6000, 0.5, 0.2),
        (1.2, 1000.0, 8000, 0.99, 0.0),
        (100.0, 5000.0, 30000, 0.9, 0.1),
        (300.0, 5000.0, 60000, 0.9, 0.2),  # a band of > 12 483 bins: the blocked products
    ]
    return [_sweep_step(f, fs, n, k, ar, ring) for k, (f, fs, n, ar, ring) in enumerate(cases)]


def test_holds_old_and_new_estimates_agree_to_rounding(old):
    """A sweep of coloured, ringing steps (incl. a 30 000-bin band): same flags, windows, values.

    Tolerances: values 1e-12 relative; sigma and covariance 1e-9 relative
    (on steep spectra, AR 0.99, HEAD moves sigma by up to ~1e-11: the table's
    autocovariance is ~4 times less accurate than the DCT-I, and the AIC's
    Akaike weights amplify it; 1278bb8 itself moves ~1e-13 under a 1e-15
    perturbation of its input).
    """
    steps = _steps()
    t, u, o, f = (list(c) for c in zip(*steps, strict=True))
    new_est = estimate_steps(t, u, o, f, tension_key=None)
    old_est = old.estimate_steps(t, u, o, f, tension_key=None)
    for a, b in zip(new_est, old_est, strict=True):
        assert a.flags == b.flags
        assert a.n_used == b.n_used and a.window_start_s == b.window_start_s
        for k in a.values:
            assert abs(a.values[k] - b.values[k]) <= 1e-12 * abs(b.values[k])
            assert a.sigma[k] == pytest.approx(b.sigma[k], rel=1e-9)
        np.testing.assert_allclose(
            a.covariance, b.covariance, rtol=1e-9, atol=1e-9 * np.abs(b.covariance).max()
        )


@pytest.mark.parametrize(
    "case",
    ["nan_first_stamp", "nan_last_stamp", "nan_sample", "inf_sample", "constant", "zero", "short2"],
)
def test_holds_old_and_new_agree_on_edge_steps(old, case):
    """Missing stamps, non-finite samples, constant or zero outputs, a 2-sample step.

    Same flags and window; values and sigma within 1e-12 relative (or both NaN/inf).
    """
    t, u, o, f = _sweep_step(7.0, 2000.0, 4000, 1)
    t, u, o = t.copy(), u.copy(), {k: v.copy() for k, v in o.items()}
    if case == "nan_first_stamp":
        t[0] = np.nan
    elif case == "nan_last_stamp":
        t[-1] = np.nan
    elif case == "nan_sample":
        o["o1"][100] = np.nan
    elif case == "inf_sample":
        o["o1"][100] = np.inf
    elif case == "constant":
        o["o1"][:] = 3.0
    elif case == "zero":
        o["o1"][:] = 0.0
    elif case == "short2":
        t, u, o = t[:2], u[:2], {k: v[:2] for k, v in o.items()}
    a = estimate_step(t, u, o, f, tension_key=None)
    b = old.estimate_step(t, u, o, f, tension_key=None)
    assert a.flags == b.flags and a.n_used == b.n_used
    for k in a.values:
        for x, y in ((a.values[k], b.values[k]), (a.sigma[k], b.sigma[k])):
            if x == y or (x != x and y != y):
                continue
            assert abs(x - y) <= 1e-12 * abs(y), (k, x, y)


def test_holds_steps_in_a_batch_equal_each_alone():
    """estimate_steps of six steps (several outputs, noisy command) equals estimate_step of each.

    Bit for bit on this machine with two outputs and a noisy command (three
    live channels); see the defect test above for a case that is not.
    """
    steps = _steps()[:4]
    t, u, o, f = (list(c) for c in zip(*steps, strict=True))
    together = estimate_steps(t, u, o, f, tension_key=None)
    for got, (tt, uu, oo, ff) in zip(together, steps, strict=True):
        alone = estimate_step(tt, uu, oo, ff, tension_key=None)
        assert got.flags == alone.flags
        for k in got.values:
            assert got.values[k] == pytest.approx(alone.values[k], rel=1e-14)
            assert got.sigma[k] == pytest.approx(alone.sigma[k], rel=1e-14)


def test_holds_estimates_from_several_threads_equal_one_thread():
    """estimate_steps from 4 threads at once (plans, their memo and the tables shared).

    The plans are cleared between some calls, so the memo's ringing grid
    (``_coarse_pairs``) and the turn tables are built while other threads
    read them; every result equals the one-thread estimate.
    """
    from sysid_jms.frf import clear_plans

    steps = _steps()[:3]
    t, u, o, f = (list(c) for c in zip(*steps, strict=True))
    clear_plans()
    want = estimate_steps(t, u, o, f, tension_key=None)
    errors: list[str] = []

    def work(k):
        if k % 3 == 0:
            clear_plans()
        got = estimate_steps(t, u, o, f, tension_key=None)
        for a, b in zip(got, want, strict=True):
            if a.flags != b.flags or a.values != b.values or a.sigma != b.sigma:
                errors.append(f"thread {k}")

    threads = [threading.Thread(target=work, args=(k,)) for k in range(8)]
    for th in threads:
        th.start()
    for th in threads:
        th.join()
    assert not errors


def test_holds_the_rate_from_the_end_stamps_equals_the_first_and_last_finite():
    """_Step's rate: NaN first or last stamps, all NaN, 0, 1 and 2 samples (the 1278bb8 rule)."""
    s = EstimatorSettings()

    def rule(t):
        stamped = np.flatnonzero(np.isfinite(t))
        span = float(t[stamped[-1]] - t[stamped[0]]) if stamped.size > 1 else 0.0
        return (stamped[-1] - stamped[0]) / span if span > 0 else 1.0

    base = 3.0 + np.arange(50) / 1000.0
    cases = [base, base[:0], base[:1], base[:2]]
    for where in ([0], [-1], [0, -1], [0, 1, -2, -1], slice(None)):
        t = base.copy()
        t[where] = np.nan
        cases.append(t)
    t = base.copy()
    t[-1] = np.inf
    cases.append(t)
    for t in cases:
        step = _Step(t, np.zeros(t.size), {"y": np.zeros(t.size)}, 5.0, None, (), s)
        assert step.fs == rule(t), t


@_HEAD_KERNELS
def test_holds_the_autocovariance_from_the_table_equals_the_dct():
    """shape._autocovariance against scipy's DCT-I: short, 2049 and 40 001 bins (inner blocks).

    Within 4e-15 of lag 0 (the table's product is a few times less accurate
    than the transform, 1e-15 at 50 001 bins against a long-double sum).
    """
    rng = np.random.default_rng(3)
    for bins, ar in ((65, 0.5), (2049, 0.99), (40_001, 0.95)):
        x = _ar_noise_fast(rng, (5, 2 * (bins - 1)), ar)
        p = np.abs(np.fft.rfft(x, axis=1)) ** 2 / x.shape[1]
        got = shape._autocovariance(p, 21)
        want = scipy.fft.dct(p, type=1, axis=1)[:, :21] / (2 * (bins - 1))
        np.testing.assert_allclose(got, want, rtol=0, atol=4e-15 * np.abs(want[:, :1]).max())


@pytest.mark.parametrize("taps", [1, 2, 21, 22, 41])
def test_holds_the_shape_from_the_table_equals_the_fft(taps):
    """shape_at / shape_eval of filters of 1..41 taps (41: the FFT's fallback), against the FFT.

    All bins, a few bins, and each batch at its own bins of its own length
    (2049, 3000, 20 001: the last splits the product's columns); within
    1e-11 relative. All-zero trailing taps (trimmed) change nothing.
    """
    rng = np.random.default_rng(taps)
    a = np.zeros((3, 2, 3, taps + 5))  # five trailing zero taps in every row
    a[..., 0] = 1.0
    a[..., 1:taps] = 0.4 * rng.standard_normal((3, 2, 3, taps - 1)) / taps
    d = rng.uniform(0.0, 1.0, (3, 2, 3))
    lengths = np.array([2049, 3000, 20_001])

    def reference(filters, memory, bins):
        spectrum = scipy.fft.rfft(filters, 2 * (bins - 1), axis=-1)
        power = spectrum.real**2 + spectrum.imag**2
        lg = shape.log_sine(bins)
        return np.exp(-2.0 * memory[..., None] * lg) / np.maximum(power, 1e-300)

    for j, b in enumerate(lengths.tolist()):
        want = reference(a[j], d[j], b)
        np.testing.assert_allclose(shape.shape_at(a[j], d[j], b, None), want, rtol=1e-11)
        at = np.sort(rng.choice(np.arange(1, b), 40, replace=False))
        np.testing.assert_allclose(shape.shape_at(a[j], d[j], b, at), want[..., at], rtol=1e-11)
    at = np.stack([np.arange(100, 140), np.arange(1, 41), np.arange(19_950, 19_990)])
    got = shape.shape_at(a, d, lengths, at)
    for j, b in enumerate(lengths.tolist()):
        np.testing.assert_allclose(got[j], reference(a[j], d[j], b)[..., at[j]], rtol=1e-11)


def _old_not_skirts(ratio, ok, k_f, level):
    """noise._not_skirts of one window as at 1278bb8 (copied verbatim, the reference)."""
    from sysid_jms.frf.noise import SKIRT_BOUND, SKIRT_GUARD, SKIRT_RUN

    out = np.ones(ratio.shape[1], dtype=bool)
    valid = np.flatnonzero(ok)
    width = 2 * SKIRT_RUN + 1
    if valid.size < 4 * width:
        return out
    p = ratio[:, valid]
    if not (np.isfinite(level).all() and (level > 0).all()):
        return out
    channels, size = p.shape
    sums = np.zeros((channels, size + width))
    np.cumsum(p / level, axis=1, out=sums[:, SKIRT_RUN + 1 : SKIRT_RUN + 1 + size])
    sums[:, SKIRT_RUN + 1 + size :] = sums[:, SKIRT_RUN + size : SKIRT_RUN + 1 + size]
    run = (sums[:, width:] - sums[:, :-width]) / width
    hot = np.any(run > SKIRT_BOUND, axis=0)
    if not hot.any():
        return out
    skirt = np.convolve(hot.astype(float), np.ones(width), mode="same") > 0.5
    edge = np.concatenate([[0], skirt.astype(np.int8), [0]])
    step = edge[1:] - edge[:-1]
    a, b = np.flatnonzero(step == 1), np.flatnonzero(step == -1)
    near = (valid[a] - SKIRT_GUARD <= k_f) & (k_f <= valid[b - 1] + SKIRT_GUARD)
    run_of = np.cumsum(step[:-1] == 1) - 1
    out[valid[skirt & ~near[np.maximum(run_of, 0)]]] = False
    return out


@_HEAD_KERNELS
def test_holds_the_skirts_of_a_batch_equal_the_old_rule_on_edge_windows():
    """_not_skirts of a batch against 1278bb8's per window: the edges the brief lists.

    Skirts touching either end of a row, a window of 35 and of 36 valid bins
    (the bound 4 (2 SKIRT_RUN + 1)), a window with no valid bin, zero, inf,
    NaN and negative levels, an inf and a NaN ratio, a ratio of 1e12, f far
    above the band, and 200 random batches: the same bins dropped. (A ratio
    of 1e18 before a skirt makes both running sums lose the skirt's bins to
    rounding, 1278bb8's more: 22 bins wrong against 2 on HEAD, so it is left out.)
    """
    rng = np.random.default_rng(3)
    jobs, bins = 10, 500
    ratio = rng.exponential(1.0, (jobs, 2, bins))
    ok = rng.random((jobs, bins)) > 0.1
    level = np.full((jobs, 2, 1), 1.0)
    for j in range(jobs):
        c = 40 + 45 * j
        ratio[j, j % 2, max(c - 6, 0) : c + 7] += 6.0
    ratio[1, 0, :10] += 8.0  # a skirt at the row's start
    ratio[2, 1, -10:] += 8.0  # and at its end
    ok[3] = False
    ok[3, 10:46] = True  # exactly 36 valid bins
    ok[4] = False
    ok[4, 10:45] = True  # 35
    ok[5] = False  # none
    level[6, 0] = 0.0
    level[7, 1] = np.inf
    level[8, 0] = np.nan
    level[9, 1] = -1.0
    ratio[0, 0, 300] = np.inf
    ratio[1, 1, 200] = np.nan
    ratio[2, 0, 100] = 1e12
    k_f = rng.uniform(0, bins, jobs)
    k_f[0] = 1e6
    with np.errstate(invalid="ignore"):
        want = np.stack([_old_not_skirts(ratio[j], ok[j], k_f[j], level[j]) for j in range(jobs)])
    np.testing.assert_array_equal(_not_skirts(ratio, ok, k_f, level), want)
    for _ in range(200):
        jobs, bins = int(rng.integers(1, 6)), int(rng.integers(30, 400))
        ratio = rng.exponential(1.0, (jobs, 2, bins))
        for j in range(jobs):
            for _ in range(int(rng.integers(0, 4))):
                c = int(rng.integers(0, bins))
                ratio[j, int(rng.integers(0, 2)), max(c - 5, 0) : c + 6] += rng.uniform(0, 10)
        ok = rng.random((jobs, bins)) > rng.uniform(0, 0.6)
        level = rng.uniform(0.5, 2.0, (jobs, 2, 1))
        k_f = rng.uniform(0, bins, jobs)
        want = np.stack([_old_not_skirts(ratio[j], ok[j], k_f[j], level[j]) for j in range(jobs)])
        np.testing.assert_array_equal(_not_skirts(ratio, ok, k_f, level), want)


def _old_clipped(row, omega, fs):
    """flags._clipped as at 1278bb8 (copied, the reference)."""
    from sysid_jms.frf.flags import _longest_run

    if row.size < 8:
        return False
    top, bottom = float(row.max()), float(row.min())
    if top <= bottom:
        return True
    run = 0
    for lvl in (bottom, top):
        at = np.flatnonzero(row == lvl)
        if at.size > 3:
            run = max(run, _longest_run(at))
    if run <= 3:
        return False
    steps = np.abs(np.diff(row))
    lsb = float(steps[steps > 0].min())
    expected = 2.0 * math.sqrt(2.0 * lsb / (0.5 * (top - bottom))) * fs / omega
    return run > 3 * expected + 3


def test_holds_clipped_rows_equals_the_old_rule():
    """clipped_rows: stacked rows, lists of unequal rows, NaN/inf, constant, short, int rows."""
    rng = np.random.default_rng(0)
    omega, fs = 2 * np.pi * 7, 2000.0
    for _ in range(1500):
        k = int(rng.integers(1, 5))
        unequal = rng.random() < 0.3
        rows = []
        for _ in range(k):
            n = int(rng.choice([0, 1, 5, 7, 8, 9, 50, 400])) if unequal else 400
            t = np.arange(n) / fs
            y = rng.uniform(0.1, 3) * np.sin(omega * t + rng.uniform(0, 6))
            q = float(rng.choice([0.0, 0.01, 0.1, 0.5]))
            if q:
                y = np.round(y / q) * q
            if rng.random() < 0.5:
                c = rng.uniform(0.3, 3)
                y = np.clip(y, -c, c)
            if rng.random() < 0.2 and n:
                y[int(rng.integers(0, n))] = rng.choice([np.nan, np.inf, -np.inf])
            if rng.random() < 0.1:
                y[:] = rng.choice([0.0, 1.0, np.nan])
            if rng.random() < 0.1 and np.isfinite(y).all():
                y = (y * 100).astype(np.int16)
            rows.append(y)
        want = [_old_clipped(r, omega, fs) for r in rows]
        assert clipped_rows(rows, omega, fs) == want
        if not unequal:
            assert clipped_rows(np.stack(rows), omega, fs) == want


def test_holds_the_residual_is_not_changed_by_its_transform():
    """_prepare's rfft(overwrite_x=True) works in a copy: the caller's residual is untouched.

    Every channel live, and one quiet (the rows taken by index either way).
    """
    rng = np.random.default_rng(1)
    residual = _ar_noise_fast(rng, (3, 3000), 0.9)
    keep = residual.copy()
    for quiet in (np.zeros(3, bool), np.array([True, False, False])):
        local_noise(residual, _kept, 12, [7.0, 14.0], 1000.0, 256, quiet)
        np.testing.assert_array_equal(residual, keep)
    residual.setflags(write=False)  # a read-only residual (an archive's) is fine too
    local_noise(residual, _kept, 12, [7.0], 1000.0, 256, np.zeros(3, bool))


def test_holds_windows_of_different_lengths_and_filters_judged_together_agree_with_alone():
    """local_noise_many: bands of 1 501..20 001 bins, a reused 2-tap and 41-tap shape, a tone.

    Together against one by one: within 1e-13 relative (not bit for bit:
    see the batch defect above).
    """
    rng = np.random.default_rng(5)
    specs = []
    for k, (n, ar) in enumerate(
        ((4000, 0.9), (3500, 0.5), (4100, 0.99), (40000, 0.95), (3000, 0.0))
    ):
        residual = _ar_noise_fast(rng, (3, n), ar)
        given = None
        if k == 0:
            given = np.array([[1.0, -0.9], [1.0, -0.8], [1.0, -0.85]])
        elif k == 1:
            given = np.hstack([np.ones((3, 1)), 0.01 * rng.standard_normal((3, 40))])
        if k == 2:
            residual[1] += (
                3.0 * np.sin(2 * np.pi * 12 * np.arange(n) / 1000) * np.exp(-np.arange(n) / 500)
            )
        specs.append(
            NoiseRequest(
                residual, _kept, 12, [7.0, 14.0, 21.0], 1000.0, 256, np.zeros(3, bool), ar=given
            )
        )
    together = local_noise_many(specs)
    for q, got in zip(specs, together, strict=True):
        alone = local_noise_many([q])[0]
        for a, b in zip(alone, got, strict=True):
            np.testing.assert_allclose(b.spectrum, a.spectrum, rtol=1e-13, atol=0)
            assert b.dof == pytest.approx(a.dof, rel=1e-13)
            np.testing.assert_allclose(b.colour, a.colour, rtol=1e-13)
            np.testing.assert_allclose(b.ar, a.ar, rtol=1e-13, atol=1e-13)
