"""The FRF stage's numerical kernels against plain references written here.

Each kernel was made quicker (a triangular solve per row, the autocovariance
and the filters' response from a table of the bins' turns, products in
blocks that BLAS keeps on one thread, the skirts' test of many windows at
once); each reference is the textbook form, sharing no code with the
kernel: Yule-Walker solved by ``numpy.linalg.solve`` at every order, the
inverse FFT of the gap-filled spectrum, the filter's frequency response
summed term by term, one matrix product, the skirts' rule bin by bin in
plain Python.
"""

from __future__ import annotations

import math

import numpy as np
import pytest

from sysid_jms.frf import noise, regression, shape, steady
from sysid_jms.frf.flags import clipped_rows


def _ar_spectrum(rng, bins: int, poles: list[float]) -> np.ndarray:
    """A periodogram-like spectrum of an AR process (exponential scatter), ``bins`` bins."""
    w = np.pi * np.arange(bins) / (bins - 1)
    a = np.atleast_1d(np.poly(poles))  # 1, a_1, ...
    response = np.polyval(a[::-1], np.exp(-1j * w))  # sum a_j e^{-i j w}
    return rng.exponential(size=bins) / np.abs(response) ** 2


def _yule_walker_aic(acov: np.ndarray, n: int):
    """Every order's Yule-Walker filter by a dense solve; the order of least ``n log e + 2 k``."""
    best = None
    for k in range(acov.size):
        if k == 0:
            a, err = np.ones(1), acov[0]
        else:
            toeplitz = acov[np.abs(np.subtract.outer(np.arange(k), np.arange(k)))]
            coef = np.linalg.solve(toeplitz, -acov[1 : k + 1])
            a = np.concatenate([[1.0], coef])
            err = float(a @ acov[: k + 1])
        aic = n * math.log(err) + 2 * k
        if best is None or aic < best[0]:
            best = (aic, a)
    return best[1], best[0]


def test_the_ar_filters_equal_yule_walker_at_the_aic_order():
    """The Cholesky pivots and one triangular solve per row give the textbook filters.

    Three spectra (an AR(2), an AR(4), white) at the band sizes the bench
    uses; the gaps are filled here by linear interpolation, the
    autocovariance is the inverse FFT of that spectrum. A wrong row of
    ``L^-1`` (another order's), an unreversed filter, or the DCT-I's scale
    off by the length's factor fails it.
    """
    rng = np.random.default_rng(3)
    for bins, poles in ((2049, [0.9, 0.5]), (2501, [0.95, -0.6, 0.3j, -0.3j]), (811, [])):
        power = np.stack([_ar_spectrum(rng, bins, poles), _ar_spectrum(rng, bins, poles)])
        ok = np.ones(bins, dtype=bool)
        ok[0] = ok[-1] = False
        ok[rng.choice(np.arange(1, bins - 1), 40, replace=False)] = False
        filters, aic = shape.ar_fit(power, shape.gap_fill(np.broadcast_to(ok, power.shape)), 20)
        idx = np.arange(bins)
        for row in range(2):
            filled = np.interp(idx, idx[ok], power[row, ok])
            n = 2 * (bins - 1)
            acov = np.fft.irfft(filled, n)[:21]
            want, want_aic = _yule_walker_aic(acov, n)
            got = filters[row]
            assert np.count_nonzero(got) == want.size  # the same order
            np.testing.assert_allclose(got[: want.size], want, rtol=1e-9, atol=1e-12)
            assert aic[row] == pytest.approx(want_aic, abs=1e-10 * n)  # n log e: e to 1e-10


def test_the_shape_at_a_few_bins_equals_the_filter_response_summed_term_by_term():
    """``_shape_at`` at chosen bins (powers of the bin's turn) and on all bins (FFT).

    The reference sums ``a_j e^{-i j theta}`` term by term in plain Python
    complex arithmetic and applies the long memory's ``|2 sin|^(-2 d)``.
    """
    rng = np.random.default_rng(5)
    bins = 1201
    a = np.concatenate([[1.0], 0.3 * rng.standard_normal(12)])[None, :].repeat(2, axis=0)
    a[1, 5:] = 0.0
    d = np.array([0.0, 0.5])
    at = np.array([1, 2, 3, 40, 41, 300, 599, 1199, 1200])

    def reference(row, k):
        theta = math.pi * k / (bins - 1)
        response = sum(
            c * complex(math.cos(j * theta), -math.sin(j * theta)) for j, c in enumerate(a[row])
        )
        sine = (
            abs(2.0 * math.sin(theta / 2.0))
            if k
            else abs(2.0 * math.sin(math.pi / (2 * (bins - 1))))
        )
        return sine ** (-2.0 * d[row]) / abs(response) ** 2

    want = np.array([[reference(r, k) for k in at] for r in range(2)])
    np.testing.assert_allclose(shape.shape_at(a, d, bins, at), want, rtol=1e-11)
    np.testing.assert_allclose(shape.shape_at(a, d, bins, None)[:, at], want, rtol=1e-11)
    # a filter longer than the table (given, not fitted) takes the FFT, with the same result
    long = np.concatenate([a, np.zeros((2, 30))], axis=1)
    np.testing.assert_allclose(shape.shape_at(long, d, bins, at), want, rtol=1e-11)


def _response_reference(a, d, bins, k):
    """The shape of filter ``a`` and memory ``d`` at bin ``k`` of ``bins``, term by term."""
    theta = math.pi * k / (bins - 1)
    response = sum(c * complex(math.cos(j * theta), -math.sin(j * theta)) for j, c in enumerate(a))
    sine = abs(2.0 * math.sin(max(theta, math.pi / (bins - 1)) / 2.0))
    return sine ** (-2.0 * d) / abs(response) ** 2


def test_the_shape_of_each_batch_at_its_own_bins_and_length_equals_the_sum_term_by_term():
    """Batches of (grid, rows) filters, each at its own bins of its own spectrum length.

    Two batches share a length and one has its own, so the grouping by
    length and the table's columns taken per batch are both exercised; a
    batch read at another's bins or length, or its memory applied to
    another row, fails it.
    """
    rng = np.random.default_rng(8)
    lengths = np.array([1201, 2049, 1201])
    a = np.concatenate([np.ones((3, 2, 2, 1)), 0.3 * rng.standard_normal((3, 2, 2, 8))], axis=3)
    d = rng.uniform(0.0, 1.0, (3, 2, 2))
    at = np.stack([np.sort(rng.choice(np.arange(1, b), 7, replace=False)) for b in lengths])
    got = shape.shape_at(a, d, lengths, at)
    assert got.shape == (3, 2, 2, 7)
    for j, b in enumerate(lengths.tolist()):
        for g in range(2):
            for r in range(2):
                want = [_response_reference(a[j, g, r], d[j, g, r], b, k) for k in at[j]]
                np.testing.assert_allclose(got[j, g, r], want, rtol=1e-11)


@pytest.mark.parametrize("shape_", [(3, 50, 7), (40, 5000, 21), (2, 130_000, 3), (2, 21, 130_000)])
def test_a_product_in_blocks_equals_one_product(shape_):
    """Row blocks, column blocks, and a sum over blocks of the inner axis (one row too large)."""
    rows, inner, cols = shape_
    rng = np.random.default_rng(rows + cols)
    x, y = rng.standard_normal((rows, inner)), rng.standard_normal((inner, cols))
    np.testing.assert_allclose(
        shape._product(x, y), x @ y, rtol=1e-12, atol=1e-12 * math.sqrt(inner)
    )


def test_a_residual_in_blocks_equals_one_product():
    """Blocks of samples (several, the last one short) give the single product's residual."""
    rng = np.random.default_rng(1)
    x = rng.standard_normal((14, 20_011))
    coef = rng.standard_normal((14, 3))
    y = rng.standard_normal((3, x.shape[1]))
    assert x.shape[1] > 2 * regression.SINGLE_THREAD // coef.size  # at least three blocks
    np.testing.assert_allclose(regression.residual(y, coef, x), y - coef.T @ x, rtol=0, atol=1e-12)


def test_segment_sums_in_blocks_equal_each_segments_product():
    """Segments longer than a block (a plan's Gram of a long step) sum to each segment's product."""
    rng = np.random.default_rng(2)
    x = rng.standard_normal((14, 3_500 + 4 * 3_000))
    bounds = [0, 3_500, 6_500, 9_500, 12_500, 15_500]
    assert 3_000 > regression.SINGLE_THREAD // (14 * 14)  # each segment takes several blocks
    got = steady._segment_sums(x, bounds, x)
    for j in range(len(bounds) - 1):
        part = x[:, bounds[j] : bounds[j + 1]]
        np.testing.assert_allclose(got[j], part @ part.T, rtol=1e-12, atol=1e-9)


def test_clipped_rows_reads_a_stacked_array_as_its_rows():
    """A 2-d array of rows is judged as the list of those rows (one flat-topped, one smooth)."""
    t = np.arange(4000) / 2000.0
    smooth = np.sin(2 * np.pi * 5 * t)
    flat = np.clip(1.2 * smooth, -1.0, 1.0)
    rows = [smooth, flat, smooth + 0.5]
    want = clipped_rows(rows, 2 * np.pi * 5, 2000.0)
    assert want == [False, True, False]
    assert clipped_rows(np.stack(rows), 2 * np.pi * 5, 2000.0) == want


def test_windows_judged_together_equal_each_judged_alone():
    """The noise model's batch (bands padded to the longest, rows of several AR orders).

    Residuals of 150-4000 samples (highest AR orders 15-20, bands of 76-2049
    bins), coloured and white, with a shape reused from another window or
    not, judged in one call of ``local_noise_many`` and one by one. Padding
    that leaks into a shorter band, or a refit of rows whose order is below
    the batch's, changes a level or fails; each judged alone is a batch of
    one, so this checks what the batch shares between windows.
    """
    from sysid_jms.frf.noise import NoiseRequest, local_noise, local_noise_many

    rng = np.random.default_rng(11)
    requests = []
    for k, n in enumerate((150, 170, 190, 900, 2500, 4000, 1600, 160)):
        e = rng.standard_normal((3, n + 200))
        rows = e.copy()
        for i in range(1, rows.shape[1]):  # AR(0.9) in the second row
            rows[1, i] = 0.9 * rows[1, i - 1] + e[1, i]
        rows = rows[:, 200:] * np.array([[1e-3], [2.0], [5e-4]])
        quiet = np.array([k % 3 == 0, False, False])
        base = dict(columns=11, fs=1000.0, bins=32, quiet=quiet)
        freqs = [5.0 + k, 2 * (5.0 + k)] if k % 2 else [5.0 + k]
        first = local_noise(rows, lambda m: np.ones(m // 2 + 1), frequencies_hz=freqs, **base)
        ar, memory = (first[0].ar, first[0].memory) if k % 4 == 1 else (None, None)
        requests.append(
            NoiseRequest(
                rows,
                lambda m: np.ones(m // 2 + 1),
                frequencies_hz=freqs,
                ar=ar,
                memory=memory,
                **base,
            )
        )
    together = local_noise_many(requests)
    for q, got in zip(requests, together, strict=True):
        alone = local_noise_many([q])[0]
        for a, b in zip(alone, got, strict=True):
            np.testing.assert_allclose(b.spectrum, a.spectrum, rtol=1e-12, atol=0)
            assert b.dof == pytest.approx(a.dof, rel=1e-12)
            np.testing.assert_allclose(b.colour, a.colour, rtol=1e-12)
            np.testing.assert_allclose(b.ar[:, : a.ar.shape[1]] if b.ar.size else b.ar, a.ar)


def _skirts_reference(ratio, ok, k_f, level):
    """The skirts' rule of one window, bin by bin (see ``noise._not_skirts``)."""
    run, bound, guard = noise.SKIRT_RUN, noise.SKIRT_BOUND, noise.SKIRT_GUARD
    out = [True] * ok.size
    valid = [i for i in range(ok.size) if ok[i]]
    if len(valid) < 4 * (2 * run + 1) or not all(0.0 < x < math.inf for x in level[:, 0]):
        return out
    hot = []
    for pos in range(len(valid)):
        near = [valid[q] for q in range(pos - run, pos + run + 1) if 0 <= q < len(valid)]
        means = [
            sum(ratio[c, i] for i in near) / (2 * run + 1) / level[c, 0] for c in range(len(level))
        ]
        hot.append(max(means) > bound)
    skirt = [
        any(hot[q] for q in range(pos - run, pos + run + 1) if 0 <= q < len(valid))
        for pos in range(len(valid))
    ]
    pos = 0
    while pos < len(valid):
        if not skirt[pos]:
            pos += 1
            continue
        end = pos
        while end + 1 < len(valid) and skirt[end + 1]:
            end += 1
        if not (valid[pos] - guard <= k_f <= valid[end] + guard):
            for q in range(pos, end + 1):
                out[valid[q]] = False
        pos = end + 1
    return out


def test_the_skirts_of_windows_judged_together_equal_the_rule_bin_by_bin():
    """Windows of different valid bins, tones near and away from f, too few bins, a zero level.

    The reference applies the rule to each window alone, bin by bin, in
    plain Python. A window's bins mixed with another's (the padding), a run
    cut at a row's end, a skirt near f dropped, or a far one kept, fails it.
    """
    rng = np.random.default_rng(11)
    jobs, bins = 7, 400
    ratio = rng.exponential(size=(jobs, 2, bins))
    k = np.arange(bins)
    for j, centre in enumerate([60, 200, 390, 5, 120, 300, 250]):
        ratio[j, j % 2] += 30.0 / (1.0 + ((k - centre) / 4.0) ** 2)  # a tone's skirt
    ok = rng.random((jobs, bins)) > 0.15
    ok[3, 40:] = False  # too few valid bins to judge
    level = np.full((jobs, 2, 1), math.log(2.0) ** -1)
    level[5, 1, 0] = 0.0  # a channel at rounding level: nothing judged
    k_f = np.array([63.0, 80.0, 385.0, 10.0, 20.0, 300.0, 252.0])
    got = noise._not_skirts(ratio, ok, k_f, level)
    for j in range(jobs):
        want = _skirts_reference(ratio[j], ok[j], k_f[j], level[j])
        np.testing.assert_array_equal(got[j], want, err_msg=f"window {j}")
    dropped = [int(np.count_nonzero(~got[j])) for j in range(jobs)]
    assert dropped[1] > 0 and dropped[4] > 0 and dropped[0] == 0 and dropped[3] == 0, dropped


def test_the_fill_of_some_rows_taken_from_all_rows_equals_their_own_fill():
    """A subset of rows (the vertex refit's) keeps its gaps, neighbours and weights, renumbered.

    Rows of their own lengths, some with gaps at an end (held from one side);
    a row mixed with another, or an index left in the old numbering, fails it.
    """
    rng = np.random.default_rng(2)
    rows, width = 7, 300
    ok = rng.random((rows, width)) > 0.3
    ok[:, 0] = False
    ok[2, :40] = False
    lengths = rng.integers(200, width + 1, rows)
    fill = shape.gap_fill(ok, lengths)
    for sub in (np.array([1, 2, 5]), np.array([6]), np.arange(rows)):
        got = shape._rows_fill(fill, sub, rows, width)
        want = shape.gap_fill(ok[sub], lengths[sub])
        order_g, order_w = np.argsort(got[0]), np.argsort(want[0])
        for a, b in zip(got, want, strict=True):
            np.testing.assert_array_equal(a[order_g], b[order_w])


def test_the_tables_of_turns_are_kept_within_their_memory_bound():
    """Bands of many lengths keep at most TABLE_BYTES of tables, the most recent among them.

    40 lengths of 3 000-8 000 bins (1-2.7 MB each, about 75 MB in all): a
    cache without its bound (or one that drops the newest) fails it.
    """
    lengths = np.linspace(3_001, shape.TABLE_BINS, 40).astype(int).tolist()
    for b in lengths:
        cos, sin = shape._turn_table(b)
        assert cos.shape == sin.shape == (shape.MAX_ORDER + 1, b)
    kept = sum(c.nbytes + s.nbytes for c, s in shape._TABLES.values())
    assert kept <= shape.TABLE_BYTES
    assert lengths[-1] in shape._TABLES and lengths[0] not in shape._TABLES
