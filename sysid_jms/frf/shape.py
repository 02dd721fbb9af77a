"""The noise spectrum's broad shape: an AR model times a long memory's factor (ARFIMA).

The shape is ``|2 sin(pi nu / fs)|^(-2 d) / |A|^2``: ``A`` the AR filter of
the Yule-Walker equations of the corrected periodogram times ``|2 sin|^(2
d)`` (gaps filled, order up to :data:`MAX_ORDER` by AIC), ``d`` from
:data:`MEMORY_GRID` by AIC and refined by a parabola (:func:`shape_fit`).
Every function works on rows: one row per channel of every window being
judged, each row with its own valid bins and its own highest order, so the
windows of a whole sweep are fitted in one pass. See :mod:`.noise` for where
the shape is used and why.
"""

from __future__ import annotations

import collections
import functools
import math
import operator
import threading

import numpy as np
import scipy.fft
from numpy.typing import NDArray
from scipy.linalg.lapack import dtrtrs as _trtrs

from .regression import SINGLE_THREAD

__all__ = [
    "MAX_ORDER",
    "MEMORY_GRID",
    "TABLE_BINS",
    "TABLE_BYTES",
    "Fill",
    "ar_fit",
    "gap_fill",
    "log_sine",
    "log_sines",
    "shape_at",
    "shape_eval",
    "shape_fit",
]

#: Highest order of the AR shape.
MAX_ORDER = 20
#: The long memory ``d`` tried for the shape's factor ``|2 sin(pi k / n)|^(-2 d)`` (the best
#: refined by a parabola through its neighbours' AIC): 0 is a plain AR shape, 0.5 is 1/f noise
#: (a grid of 5, steps of 0.25, gave the same calibration in scripts/mc_noise.py, 15 % slower).
MEMORY_GRID = (0.0, 0.5, 1.0)

#: Longest band whose autocovariance and filter responses come from a table of its turns
#: (:func:`_turn_table`); a longer one's from its transforms (DCT-I, FFT), as quick there.
TABLE_BINS = 8193
#: Most memory the tables of the turns are kept in [bytes].
TABLE_BYTES = 48 * 2**20
_TABLES: collections.OrderedDict[int, tuple[NDArray[np.float64], NDArray[np.float64]]] = (
    collections.OrderedDict()
)
_TABLES_LOCK = threading.Lock()

#: What :func:`gap_fill` gives, as flat indices into the (rows, bins) array: the gaps,
#: the valid bins below and above each, and the weight of the one above.
Fill = tuple[NDArray[np.intp], NDArray[np.intp], NDArray[np.intp], NDArray[np.float64]]


def gap_fill(ok: NDArray[np.bool_], bins=None) -> Fill:
    """Give each gap of each row and the valid neighbours that fill it, with their weight.

    ``ok`` (rows, width): the valid bins; ``bins``: each row's length (the
    rest is padding, not filled), default ``width``. A gap is ``(1 - w)``
    times the nearest valid bin ``below`` plus ``w`` times the nearest valid
    bin ``above`` in its row (held beyond the ends: the one valid neighbour,
    weight 1). Every row holds a valid bin.
    """
    ok = np.atleast_2d(ok)
    rows, width = ok.shape
    if not ok.any(axis=1).all():
        raise ValueError("gap_fill: a row holds no valid bin")
    lengths = _lengths(bins, rows, width)
    valid = np.flatnonzero(ok)
    outside = ~ok if bins is None else ~ok & (np.arange(width) < lengths[:, None])
    gaps = np.flatnonzero(outside)
    above = np.searchsorted(valid, gaps)
    lo = valid[np.maximum(above - 1, 0)]
    hi = valid[np.minimum(above, valid.size - 1)]
    row = gaps // width
    lo_in, hi_in = lo // width == row, hi // width == row
    lo, hi = np.where(lo_in, lo, hi), np.where(hi_in, hi, lo)
    w = np.minimum(np.maximum((gaps - lo) / np.maximum(hi - lo, 1), 0.0), 1.0)
    return gaps, lo, hi, w


def _rows_fill(fill: Fill, sub: NDArray[np.intp], rows: int, width: int) -> Fill:
    """Take the part of ``fill`` (:func:`gap_fill` of (rows, width)) in the rows ``sub``.

    Renumbered: each gap is filled from its own row, so this is ``gap_fill`` of those rows.
    """
    gaps, lo, hi, w = fill
    row = gaps // width
    at = np.full(rows, -1)
    at[sub] = np.arange(sub.size)
    keep = at[row] >= 0
    shift = (at[row[keep]] - row[keep]) * width
    return gaps[keep] + shift, lo[keep] + shift, hi[keep] + shift, w[keep]


def _filled(power: NDArray[np.float64], fill: Fill, copy: bool = True) -> NDArray[np.float64]:
    """Return ``power`` with its gaps filled (:func:`gap_fill`): a copy, or in place."""
    gaps, lo, hi, w = fill
    out = power.copy() if copy else power
    flat = out.reshape(-1)
    flat[gaps] = flat[lo] * (1.0 - w) + flat[hi] * w
    return out


def ar_fit(
    power: NDArray[np.float64], fill: Fill, order_max, bins=None
) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
    """Fit a broad shape ``1 / |A|^2`` per row to a corrected periodogram.

    The bins left out (the fit's notches, lines) are filled by interpolation
    between their neighbours (``fill``: :func:`gap_fill` of the rows' valid
    bins); the autocovariance of that spectrum is solved for the AR filters,
    each row taking AIC's order (at most its ``order_max``, an int or one per
    row): (rows, ``max(order_max) + 1``), zero beyond each row's order, and
    that AIC (rows,). ``bins``: each row's spectrum length (rows,), the rest
    padding; default all.
    """
    return _ar_filled(_filled(power, fill), order_max, bins)


def _ar_filled(filled, order_max, bins):
    rows, width = filled.shape
    lengths = _lengths(bins, rows, width)
    limit = np.broadcast_to(np.asarray(order_max, dtype=np.intp), (rows,))
    orders = int(limit.max()) + 1
    # the inverse transform of a real, even spectrum (its DCT-I), at the lags the fit needs
    acov = np.empty((rows, orders))
    for b, which in _by_length(lengths):
        acov[which] = _autocovariance(filled[which, :b], orders)
    n = 2 * (lengths - 1)
    if (limit == orders - 1).all():
        return _levinson_aic(acov, n, limit)
    # each row solved at its own highest order, as alone: a larger Toeplitz matrix rounds
    # its leading block differently, and on an ill-conditioned spectrum that moves the fit
    filters, aic = np.zeros((rows, orders)), np.empty(rows)
    for top, which in _by_length(limit):
        part, aic[which] = _levinson_aic(acov[which, : top + 1], n[which], limit[which])
        filters[which, : top + 1] = part
    return filters, aic


def _autocovariance(spectrum: NDArray[np.float64], lags: int) -> NDArray[np.float64]:
    """Give the first ``lags`` autocovariances of each row's real, even spectrum (rows, bins).

    Its DCT-I over ``2 (bins - 1)``: ``(x_0 + (-1)^k x_last + 2 sum_inner x_j
    cos(pi j k / (bins - 1))) / (2 (bins - 1))``, summed against a table of
    the cosines (a product with a few columns is several times quicker than
    the transform, which computes every lag).
    """
    bins = spectrum.shape[1]
    if lags > MAX_ORDER + 1 or bins > TABLE_BINS:  # beyond the table: by the transform
        return scipy.fft.dct(spectrum, type=1, axis=1)[:, :lags] / (2 * (bins - 1))
    cos, _ = _turn_table(bins)
    sums = _product(spectrum, cos[:lags].T)
    sign = np.where(np.arange(lags) % 2 == 0, 1.0, -1.0)
    return (2.0 * sums - spectrum[:, :1] - spectrum[:, -1:] * sign) / (2 * (bins - 1))


def _response_power(a: NDArray[np.float64], bins: int, at=None) -> NDArray[np.float64]:
    """``|A|^2`` of filters ``a`` (..., taps) at bins ``at`` (indices, a slice; default all).

    ``A(k) = sum_t a_t e^{-j pi t k / (bins - 1)}``, from a table of the
    cosines and sines of the bins' turns (quicker than an FFT on
    ``2 (bins - 1)`` points for filters of at most :data:`MAX_ORDER` taps).
    """
    a = _trimmed(a)
    taps = a.shape[-1]
    if taps > MAX_ORDER + 1 or bins > TABLE_BINS:  # a longer filter or band: by its FFT
        spectrum = scipy.fft.rfft(a, 2 * (bins - 1), axis=-1)
        power = spectrum.real**2 + spectrum.imag**2
        return power if at is None else power[..., at]
    cos, sin = _turn_table(bins)
    cos, sin = cos[:taps], sin[:taps]
    if at is not None:
        cos, sin = cos[:, at], sin[:, at]
    flat = a.reshape(int(np.prod(a.shape[:-1])), taps)  # (-1 cannot take a filter of no taps)
    re, im = _product(flat, cos), _product(flat, sin)
    re *= re
    re += np.square(im, out=im)
    return re.reshape(*a.shape[:-1], cos.shape[1])


def _trimmed(a: NDArray[np.float64]) -> NDArray[np.float64]:
    """Drop the taps of filters ``a`` (..., taps) that are 0 in every row.

    A batch's filters are padded to its highest order, and most rows'
    orders are low; the products skip what adds only zeros.
    """
    if a.shape[-1] == 0:
        return a
    used = np.flatnonzero(a.reshape(-1, a.shape[-1]).any(axis=0))
    return a[..., : int(used[-1]) + 1] if used.size else a[..., :1]


def _turn_table(bins: int) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
    """``cos`` and ``sin`` of ``pi t k / (bins - 1)``, t = 0..MAX_ORDER (rows), k = 0..bins - 1.

    Kept within :data:`TABLE_BYTES`, the least recently used dropped first
    (a band of :data:`TABLE_BINS` bins takes 2.8 MB; the bench's 21 bands
    about 20 MB).
    """
    with _TABLES_LOCK:
        table = _TABLES.get(bins)
        if table is not None:
            _TABLES.move_to_end(bins)
            return table
    period = 2 * (bins - 1)
    turn = np.outer(np.arange(MAX_ORDER + 1), np.arange(bins)) % period  # exact in integers
    angle = (math.pi / (bins - 1)) * turn
    cos, sin = np.cos(angle), np.sin(angle)
    cos.setflags(write=False)
    sin.setflags(write=False)
    with _TABLES_LOCK:
        _TABLES[bins] = cos, sin
        kept = sum(c.nbytes + s.nbytes for c, s in _TABLES.values())
        while kept > TABLE_BYTES and len(_TABLES) > 1:
            _, (c, s) = _TABLES.popitem(last=False)
            kept -= c.nbytes + s.nbytes
    return cos, sin


def _product(x: NDArray[np.float64], y: NDArray[np.float64]) -> NDArray[np.float64]:
    """``x @ y`` in row blocks small enough for BLAS to keep on one thread.

    (:data:`.regression.SINGLE_THREAD`; a row too large alone is split over
    ``y``'s columns, or summed over blocks of the inner axis.)
    """
    rows, inner = x.shape
    cols = y.shape[1]
    per_row = inner * cols
    if rows * per_row <= SINGLE_THREAD:
        return x @ y
    out = np.empty((rows, cols))
    if per_row <= SINGLE_THREAD:
        block = SINGLE_THREAD // per_row
        for r in range(0, rows, block):
            np.matmul(x[r : r + block], y, out=out[r : r + block])
        return out
    if cols > inner:  # each column alone
        block = max(1, SINGLE_THREAD // inner)
        for c in range(0, cols, block):
            out[:, c : c + block] = _product(x, y[:, c : c + block])
        return out
    block = max(1, SINGLE_THREAD // cols)
    out[:] = 0.0
    for k in range(0, inner, block):
        out += _product(x[:, k : k + block], y[k : k + block])
    return out


def _lengths(bins, rows: int, width: int) -> NDArray[np.intp]:
    """Each row's spectrum length: ``bins`` (an int or one per row), default ``width``."""
    return np.broadcast_to(np.asarray(width if bins is None else bins, dtype=np.intp), (rows,))


def _by_length(lengths: NDArray[np.intp]):
    """Yield each distinct length and its rows (an index array, or a slice for all)."""
    first = int(lengths[0])
    if (lengths == first).all():
        yield first, slice(None)
        return
    for b in np.unique(lengths).tolist():
        yield b, np.flatnonzero(lengths == b)


def log_sines(lengths: NDArray[np.intp], width: int) -> NDArray[np.float64]:
    """:func:`log_sine` of each row's length, (rows, ``width``); beyond it, its last value."""
    return _rows_of(log_sine, lengths, width)


def _rows_of(table, lengths: NDArray[np.intp], width: int) -> NDArray[np.float64]:
    """``table(b)`` of each row's length b, (rows, ``width``); beyond it, its last value."""
    out = np.empty((lengths.size, width))
    for b, which in _by_length(lengths):
        row = table(b)
        out[which, :b] = row
        out[which, b:] = row[-1]
    return out


@functools.lru_cache(maxsize=64)
def _sine(bins: int) -> NDArray[np.float64]:
    """``|2 sin(pi k / n)|`` as ``exp(`` :func:`log_sine` ``)``, kept (the memory grid's factor)."""
    out = np.exp(log_sine(bins))
    out.setflags(write=False)
    return out


@functools.lru_cache(maxsize=64)
def log_sine(bins: int) -> NDArray[np.float64]:
    """``log |2 sin(pi k / n)|`` at bins k = 0..``bins - 1`` of a spectrum of ``n = 2 (bins - 1)``.

    The long memory's factor is ``exp(-2 d`` this ``)``; bin 0 (never a valid
    bin) takes bin 1's value.
    """
    k = np.arange(bins)
    out = np.log(np.maximum(2.0 * np.sin(np.pi * k / (2 * (bins - 1))), 1e-300))
    out[0] = out[min(1, bins - 1)]
    out.setflags(write=False)
    return out


@functools.lru_cache(maxsize=64)
def _log_sine_sum(bins: int) -> float:
    return float(log_sine(bins)[1:].sum())


def _memory_fits(power, d, fill, order_max, lengths, lg):
    """AR filters of ``power * |2 sin|^(2 d)`` per row, and the AIC of each row's whole shape.

    ``d`` (rows,): each row's long memory; ``lengths`` (rows,): its spectrum's;
    ``lg``: :func:`log_sines` of them. The AIC is Whittle's, from the AR
    fit's prediction error (Whittle's likelihood of the shape ``e |2
    sin|^(-2 d) / |A|^2`` is ``n log e`` less ``4 d`` times the sum of ``log
    |2 sin|`` over the bins, ``log |A|^2`` summing to 0 for a minimum-phase
    filter: the profile likelihood of ``d`` of Fox and Taqqu, 1986), plus two
    per AR coefficient and two for a long memory.
    """
    if np.any(d):
        power = power * np.exp((2.0 * d)[:, None] * lg)  # the long memory taken out
    filters, aic = _ar_filled(_filled(power, fill), order_max, lengths)
    sums = np.array([_log_sine_sum(b) for b in lengths.tolist()])
    return filters, aic - 4.0 * d * sums + 2.0 * (d > 0.0)


def _grid_fits(power, grid, fill, order_max, lengths):
    """:func:`_memory_fits` of every ``d`` of ``grid`` at once: filters (grid, rows, taps), AIC.

    The rows of every ``d`` are fitted as one stack; ``|2 sin|^(2 d)`` of
    the grid's half-integer ``d`` by products of ``|2 sin|`` (one
    exponential for all of them).
    """
    rows, width = power.shape
    sine = _rows_of(_sine, lengths, width)
    stack = np.empty((grid.size, rows, width))
    for k, d in enumerate(grid.tolist()):
        twice = 2.0 * d
        if twice == 0.0:
            stack[k] = power
        elif twice == 1.0:
            np.multiply(power, sine, out=stack[k])
        elif twice == 2.0:
            np.multiply(power, sine, out=stack[k])
            stack[k] *= sine
        else:
            np.multiply(power, np.exp(twice * log_sines(lengths, width)), out=stack[k])
    shift = (np.arange(grid.size) * (rows * width))[:, None]
    gaps, lo, hi, w = fill
    every = ((gaps + shift).reshape(-1), (lo + shift).reshape(-1), (hi + shift).reshape(-1))
    fills = (*every, np.tile(w, grid.size))
    limit = np.tile(np.broadcast_to(np.asarray(order_max, dtype=np.intp), (rows,)), grid.size)
    filters, aic = _ar_filled(
        _filled(stack.reshape(-1, width), fills, copy=False), limit, np.tile(lengths, grid.size)
    )
    sums = np.array([_log_sine_sum(b) for b in lengths.tolist()])
    d = grid[:, None]
    aic = aic.reshape(grid.size, rows) - 4.0 * d * sums + 2.0 * (d > 0.0)
    return filters.reshape(grid.size, rows, -1), aic


def shape_fit(power: NDArray[np.float64], ok: NDArray[np.bool_], order_max, bins=None):
    """Fit the spectrum's shape ``|2 sin(pi nu / fs)|^(-2 d) / |A|^2`` per row.

    An AR shape alone (the Yule-Walker fit, :func:`ar_fit`) cannot follow
    1/f noise into the few bins near DC a short step's fit leaves: its value
    at a low f rests on the fill of a handful of bins (under 1/f noise at
    3 Hz on 1.2 s steps it made the level's median 0.64 of the truth's, and
    the variance's coefficient of variation 0.7). A fractionally integrated
    factor (ARFIMA: Granger and Joyeux, 1980; Hosking, 1981) takes the power
    law: the AR filters are fitted to the periodogram times ``|2 sin|^(2
    d)``, for each ``d`` of :data:`MEMORY_GRID`, and each row takes the
    ``d`` of least AIC (Whittle's likelihood over the valid bins), refined
    by a parabola through the best and its neighbours (and kept where its
    fit is better).

    Parameters
    ----------
    power : ndarray
        (rows, bins): corrected periodograms.
    ok : ndarray of bool
        (rows, bins): their valid bins.
    order_max : int or ndarray
        Each row's highest AR order.
    bins : int or ndarray, optional
        Each row's spectrum length (the rest is padding); default all.

    Returns
    -------
    filters : ndarray
        (rows, taps).
    d : ndarray
        (rows,).
    models : tuple
        The alternatives: the grid's filters (grid, rows, taps), their ``d``
        (grid, rows) and their Akaike weights (grid, rows).
    """
    rows, width = power.shape
    grid = np.asarray(MEMORY_GRID)
    ok = np.broadcast_to(ok, power.shape)
    fill = gap_fill(ok, bins)
    limit = np.broadcast_to(np.asarray(order_max, dtype=np.intp), (rows,))
    lengths = _lengths(bins, rows, width)
    filters, aic = _grid_fits(power, grid, fill, limit, lengths)  # (grid, rows, taps), (grid, rows)
    index = np.arange(rows)
    best = np.argmin(aic, axis=0)
    mid = np.minimum(np.maximum(best, 1), grid.size - 2)
    y0, y1, y2 = aic[mid - 1, index], aic[mid, index], aic[mid + 1, index]
    curve = y0 - 2.0 * y1 + y2
    step = grid[1] - grid[0]
    shift = np.where(curve > 0.0, 0.5 * step * (y0 - y2) / np.where(curve > 0.0, curve, 1.0), 0.0)
    vertex = np.minimum(np.maximum(grid[mid] + shift, grid[0]), grid[-1])
    d, chosen = grid[best], filters[best, index]
    moved = np.abs(vertex - d) > 1e-3 * step
    if moved.any():
        sub = np.flatnonzero(moved)
        refit, aic_v = _memory_fits(
            power[sub],
            vertex[sub],
            _rows_fill(fill, sub, rows, width),
            limit[sub],
            lengths[sub],
            log_sines(lengths[sub], width),
        )
        better = aic_v < aic[best[sub], sub]
        idx = sub[better]
        d = d.copy()
        d[idx] = vertex[idx]
        chosen[idx] = 0.0  # the refit rows' highest order may be below the others'
        chosen[idx, : refit.shape[1]] = refit[better]
    akaike = np.exp(-0.5 * (aic - aic.min(axis=0)))
    akaike /= akaike.sum(axis=0)
    return chosen, d, (filters, np.repeat(grid[:, None], rows, axis=1), akaike)


def shape_eval(
    a: NDArray[np.float64], d: NDArray[np.float64], bins, width: int | None = None
) -> NDArray[np.float64]:
    """Give the shape ``|2 sin|^(-2 d) / |A|^2`` of filters ``a`` (rows, taps) on all bins.

    ``bins``: the spectrum's length, or each row's (rows,): then (rows,
    ``width``, default ``max(bins)``), 1 beyond each row's length.
    """
    if np.ndim(bins) == 0:
        return shape_at(a, d, int(bins), None)
    lengths = np.asarray(bins, dtype=np.intp)
    width = int(lengths.max()) if width is None else width
    if (lengths == width).all():  # one length: no padding to copy into
        return shape_at(a, d, width, None)
    out = np.ones((a.shape[0], width))
    for b, which in _by_length(lengths):
        out[which, :b] = shape_at(a[which], d[which] if np.size(d) else d, b, None)
    return out


def shape_at(
    a: NDArray[np.float64], d: NDArray[np.float64], bins, at: NDArray[np.intp] | None
) -> NDArray[np.float64]:
    """Give the shape of filters ``a`` (..., taps) and memories ``d`` at bins ``at``.

    ``|2 sin(pi k / n)|^(-2 d) / |A(pi k / (bins - 1))|^2``: all bins where
    ``at`` is None, (..., bins); the same bins for every row where ``at`` is
    1-D, (..., *at.shape); where ``at`` is (batch, points) and ``a`` is
    (batch, ..., taps), each batch at its own bins of its own spectrum
    length (``bins`` an int or (batch,)), (batch, ..., points). ``d`` has
    ``a``'s shape without the taps, or is empty for none. Its scale is
    arbitrary: the tests and levels that use it take only its colour. ``A``
    is read exactly at the bins, from a table of their turns' cosines and
    sines (:func:`_response_power`).
    """
    if at is not None and np.ndim(at) == 2 and np.ndim(a) >= 2:
        return _shape_each(a, d, bins, np.asarray(at))
    bins = int(bins)
    lg = log_sine(bins)
    if at is None:
        power = _response_power(a, bins)
    else:
        at = np.asarray(at)
        power = _response_power(a, bins, at.reshape(-1)).reshape(*a.shape[:-1], *at.shape)
        lg = lg[at]
    return _with_memory(_inverse(power), d, lg)


def _inverse(power: NDArray[np.float64]) -> NDArray[np.float64]:
    """``1 / max(power, 1e-300)``, in ``power``'s own memory (it is a temporary)."""
    np.maximum(power, 1e-300, out=power)
    return np.reciprocal(power, out=power)


def _with_memory(out, d, lg):
    """Multiply a shape by the long memory's factor ``exp(-2 d lg)``."""
    if np.size(d) and np.count_nonzero(d):
        out *= np.exp(-2.0 * np.reshape(d, np.shape(d) + (1,) * (out.ndim - np.ndim(d))) * lg)
    return out


def _shape_each(a, d, bins, at):
    """:func:`shape_at` of each batch (``a``'s first axis) at its bins ``at`` (batch, points).

    Each batch's bins lie close together (the level's window about f): its
    response is taken over their span of the table, a slice, and read there.
    """
    batch, points = at.shape
    lengths = _lengths(bins, batch, 0)
    lead = (batch,) + (1,) * (a.ndim - 2) + (points,)
    lg = np.stack([log_sine(b)[at[j]] for j, b in enumerate(lengths.tolist())]).reshape(lead)
    a = _trimmed(a)
    taps = a.shape[-1]
    flat = a.reshape(batch, -1, taps)
    power = np.empty((batch, flat.shape[1], points))
    lo, hi = at.min(axis=1).tolist(), (at.max(axis=1) + 1).tolist()
    for j, b in enumerate(lengths.tolist()):
        power[j] = _response_power(flat[j], b, slice(lo[j], hi[j]))[:, at[j] - lo[j]]
    power = power.reshape(*a.shape[:-1], points)
    return _with_memory(_inverse(power), d, lg)


def _factors(matrices: NDArray[np.float64]) -> NDArray[np.float64]:
    """Cholesky factors of a stack; a matrix that is not positive definite gives NaN."""
    try:
        return np.linalg.cholesky(matrices)
    except np.linalg.LinAlgError:
        out = np.full_like(matrices, np.nan)
        for i, matrix in enumerate(matrices):
            try:
                out[i] = np.linalg.cholesky(matrix)
            except np.linalg.LinAlgError:
                pass
        return out


def _levinson_aic(
    r: NDArray[np.float64], n: NDArray[np.intp], limit: NDArray[np.intp]
) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
    """AR filters (rows, orders) from autocovariances ``r``, each of AIC's order up to ``limit``.

    The Cholesky factor ``L`` of the Toeplitz autocovariance matrix holds
    every order's recursion at once: ``L_kk^2`` is the prediction error of
    order k, and row k of ``L^-1`` times ``L_kk`` is that order's filter,
    reversed (what Levinson-Durbin finds order by order; one batched call is
    quicker than its loop). A leading block of ``L`` is the factor of the
    leading block, so one factor serves every row's highest order. A row
    whose matrix is not positive definite at rounding level is left to
    :func:`_levinson`. The AIC is ``n log e_k + 2 k``, ``e_k`` the
    prediction error of the chosen order k (rows,), ``n`` each row's (rows,).
    """
    rows, orders = r.shape
    lags = np.abs(np.arange(orders)[:, None] - np.arange(orders)[None, :])
    factor = _factors(r[:, lags])
    pivot = np.diagonal(factor, axis1=1, axis2=2)
    with np.errstate(invalid="ignore"):
        aic = n[:, None] * np.log(np.maximum(pivot * pivot, 1e-300)) + 2.0 * np.arange(orders)
    allowed = np.arange(orders)[None, :] <= limit[:, None]
    bad = ~np.isfinite(np.where(allowed, aic, 0.0)).all(axis=1)
    aic = np.where(allowed, aic, np.inf)
    best = np.argmin(np.where(np.isfinite(aic), aic, np.inf), axis=1)
    # row k of L^-1 (zero beyond k) solves L_k' v = e_k on the leading block: one
    # triangular solve per row (quicker than the batched inverse of every L)
    out = np.zeros((rows, orders))
    chosen = np.zeros(rows)
    for i, k in enumerate(best.tolist()):
        if bad[i]:
            continue
        unit = np.zeros(k + 1)
        unit[k] = pivot[i, k]
        row, info = _trtrs(factor[i, : k + 1, : k + 1], unit, lower=1, trans=1)
        if info != 0:
            bad[i] = True
            continue
        # the filter reversed: coefficient l of order k is L^-1[k, k - l] L_kk
        out[i, : k + 1] = row[::-1]
        chosen[i] = aic[i, k]
    unfinite = ~np.isfinite(out).all(axis=1) & ~bad
    out[unfinite] = 0.0
    bad |= unfinite
    for i in np.flatnonzero(bad).tolist():
        a, e = _levinson(r[i : i + 1, : int(limit[i]) + 1], int(n[i]))
        out[i] = 0.0
        out[i, : a.shape[1]] = a[0]
        chosen[i] = e[0]
    return out, chosen


def _levinson(r: NDArray[np.float64], n: int) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
    """:func:`_levinson_aic` by Levinson-Durbin in plain floats (reflections kept inside 1)."""
    rows, orders = r.shape
    best = np.zeros((rows, orders))
    aics = np.zeros(rows)
    log, mul = math.log, operator.mul
    for i, row in enumerate(r.tolist()):
        err = max(row[0], 1e-300)
        floor = 1e-300 * err
        a = [1.0]
        best_aic, best_a = n * log(err), a
        for k in range(1, orders):
            refl = min(max(-sum(map(mul, a, row[k:0:-1])) / err, -0.999999), 0.999999)
            a = [1.0, *[x + refl * y for x, y in zip(a[1:], a[:0:-1], strict=True)], refl]
            err = max(err * (1.0 - refl * refl), floor)
            aic = n * log(err) + 2.0 * k
            if aic < best_aic:
                best_aic, best_a = aic, a
        best[i, : len(best_a)] = best_a
        aics[i] = best_aic
    return best, aics
