"""The noise of a step at a frequency, from its regression residual, and the covariance it implies.

A stepped sine's estimate at f takes its noise from a narrow band around f
(the fit's window, with a cubic drift, leaks little from elsewhere: under
1/f noise the exact sandwich over the whole spectrum and the local level
differ by 1-2 % at 3 Hz on a 1.2 s step). So the noise is judged locally,
from the residual's periodogram in the bins nearest f, as the local
polynomial method does (Pintelon, Schoukens et al., 2010), after its colour
is taken out (prewhitening: Andrews and Monahan, 1992; Percival and
Walden, 1993, ch. 9):

1. The residual lacks the part of the noise the regression took (its drift,
   the harmonics it fitted): bin k keeps the fraction ``1 - d_k`` of it,
   ``d_k`` the share of the k-th Fourier vector that lies in the
   regression's span (:mod:`.depletion`: in closed form on a uniform grid,
   by the basis's FFT otherwise). Each bin's power is divided by it
   (bins that keep less than half are left out), so a step of few periods,
   where the fit takes much of the band near f, is not judged too quiet.
2. The spectrum's broad shape is an AR model (the Yule-Walker equations of
   the corrected periodogram, gaps filled, order up to 20 by AIC per
   channel; flat below 64 valid bins). Lines are not noise: a bin far above
   the shape (a transient's ringing, hum, another tone) is dropped, and so
   are the skirts of a decaying tone (runs of bins that stay well above it);
   the shape is fitted again without them. A step's final window judges its
   lines against the shape fitted to its last third (``ar``: the same noise),
   then fits its own (the last third's is too coarse at low frequencies for
   a long window: under 1/f noise at 3 Hz on 4 s steps it made sigma 1.25
   times too small).
3. The whitened periodogram (divided by the shape) is nearly flat, so the
   mean over the ``bins`` nearest bins (256 by default; ties to the lower
   bin) is precise; the shape at f colours it back. The cross terms take their coherence from
   the 32 nearest bins only (their phase turns across a wide band when the
   channels' noise is lagged), their levels from all.
4. The level's own uncertainty is carried: with ``nu`` degrees of freedom
   (two per bin, less what the fit took; at most the residual's) a
   variance estimate makes ``|e|^2 / sigma^2`` an F(2, nu) variate of mean
   ``nu / (nu - 2)``, so the variance is multiplied by that.

Channels are judged together (their cross-periodogram), so the correlation
of the outputs' errors, and with a noisy command, is kept. Channels whose
residual is at rounding level (a command as sent, not measured) have no
noise. A residual too short for a spectrum (under 16 samples, or under 4
usable bins) is taken as white.
"""

from __future__ import annotations

import functools
import math
import operator
from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np
import scipy.fft
import scipy.linalg.lapack
from numpy.typing import NDArray

__all__ = ["LocalNoise", "local_noise", "phasor_covariance", "weights_gram"]

#: Highest order of the AR shape.
MAX_ORDER = 20
#: Fewest valid bins an AR shape is fitted to (fewer: the spectrum is taken as flat).
MIN_SHAPE_BINS = 64
#: Bins nearest f whose coherence gives the cross terms.
CROSS_BINS = 32
#: Half-run and bound of the skirts' test (:func:`_not_skirts`).
SKIRT_RUN, SKIRT_BOUND, SKIRT_GUARD = 4, 2.5, 8
#: Bins either side of f whose shape :attr:`LocalNoise.colour` keeps.
COLOUR_BINS = 16
#: Intervals of the grid on which an AR shape is evaluated before it is interpolated onto the bins.
SHAPE_GRID = 1024
# the AR filter's transform on that grid: cos and sin of k theta, k = 0..MAX_ORDER (a
# product with a 21-tap filter is quicker than its FFT)
_GRID_KT = np.outer(np.arange(MAX_ORDER + 1), np.pi * np.arange(SHAPE_GRID + 1) / SHAPE_GRID)
_GRID_COS, _GRID_SIN = np.cos(_GRID_KT), np.sin(_GRID_KT)
del _GRID_KT
_NO_AR = np.zeros((0, 0))
_NO_AR.setflags(write=False)


@dataclass(frozen=True)
class LocalNoise:
    """The noise's cross-spectral matrix at one frequency.

    Attributes
    ----------
    frequency_hz : float
    spectrum : ndarray
        (channels, channels), complex Hermitian: white-equivalent
        (co)variances per sample, the level's uncertainty included.
    dof : float
        Degrees of freedom of the level.
    colour_hz, colour : ndarray
        The spectrum's shape near f, relative to its value at f: at the
        frequencies ``colour_hz`` [Hz], (channels, len) (see
        :meth:`colour_at`); empty where the spectrum is taken as flat.
    ar : ndarray
        (live channels, taps): the AR filters ``A`` of the shape ``1 / |A|^2``
        (see :func:`local_noise`'s ``ar``); no taps where it is taken as flat.
    """

    frequency_hz: float
    spectrum: NDArray[np.complex128]
    dof: float
    colour_hz: NDArray[np.float64] = field(default_factory=lambda: np.zeros(0))
    colour: NDArray[np.float64] = field(default_factory=lambda: np.zeros((0, 0)))
    ar: NDArray[np.float64] = field(default_factory=lambda: np.zeros((0, 0)))

    def colour_at(self, f_hz: NDArray[np.float64]) -> NDArray[np.float64]:
        """Return the spectrum at ``f_hz`` relative to its value at f, (channels, len).

        Interpolated in log between the bins, held beyond them; 1 where the
        spectrum is taken as flat.
        """
        f_hz = np.asarray(f_hz, dtype=float)
        channels = self.spectrum.shape[0]
        if self.colour_hz.size < 2:
            return np.ones((channels, f_hz.size))
        logs = np.log(np.maximum(self.colour, 1e-300))
        return np.exp(np.stack([np.interp(f_hz, self.colour_hz, row) for row in logs]))


def local_noise(
    residual: NDArray[np.float64],
    kept: Callable[[int], NDArray[np.float64]],
    columns: int,
    frequencies_hz: list[float],
    fs: float,
    bins: int,
    quiet: NDArray[np.bool_],
    finite_fraction: float = 1.0,
    ar: NDArray[np.float64] | None = None,
) -> list[LocalNoise]:
    """Judge the noise of a residual at each of ``frequencies_hz``.

    Parameters
    ----------
    residual : ndarray
        (channels, samples), on a uniform grid (zeros in gaps).
    kept : callable
        ``kept(m)``: the fraction of each bin (``m // 2 + 1``) of the residual's
        last ``m`` samples that the regression left (see :mod:`.depletion`).
    columns : int
        The regression's columns.
    frequencies_hz : list of float
        Where to judge it [Hz].
    fs : float
        Sample rate [Hz].
    bins : int
        Nearest bins whose mean is the level on a flat spectrum.
    quiet : ndarray of bool
        Channels with no noise.
    finite_fraction : float
        Fraction of the grid that holds samples (the zeros in gaps hold no noise).
    ar : ndarray, optional
        The AR filters of the spectrum's shape (:attr:`LocalNoise.ar`), fitted
        to another window of the same noise (a step's last third, for its
        final window): the lines and skirts are judged against it, so the
        shape is fitted to this residual once, without them (not twice).

    Returns
    -------
    list of LocalNoise
        At the first frequency the full cross-spectral matrix; at the others
        (the harmonics, for the distortion test) only its diagonal.
    """
    channels, n = residual.shape
    live = np.flatnonzero(~quiet)
    if live.size == 0:
        zero = np.zeros((channels, channels), complex)
        return [LocalNoise(f, zero, math.inf) for f in frequencies_hz]
    if n < 16:
        return _white(residual, live, columns, finite_fraction, frequencies_hz)
    m = scipy.fft.prev_fast_len(n, real=True)
    spec = scipy.fft.rfft(residual[live, n - m :], axis=1)
    keep = np.maximum(kept(m), 1e-12)
    ok = keep > 0.5
    ok[0] = False
    ok[m // 2 :] = False
    count = np.count_nonzero(ok)
    if count < 4:  # too few bins: the residual's variance (white)
        return _white(residual, live, columns, finite_fraction, frequencies_hz)
    power = (spec.real**2 + spec.imag**2) / (m * keep)  # (live, bins)
    # the shape, then the lines above it (relative to the shape, so that a
    # steep spectrum is not taken for lines), then the shape without them; too
    # few bins to fit a shape to (a short step): flat
    order_max = min(MAX_ORDER, n // 10) if count >= MIN_SHAPE_BINS else 0
    filters, fitted = _NO_AR, None
    reuse = order_max and ar is not None and ar.shape[0] == live.size and ar.shape[1]
    if reuse:
        shape = _ar_eval(ar, ok.size)  # another window's shape, to find this one's lines
    elif order_max:
        fitted = _ar_fit(power, ok, order_max)
        filters = fitted[0]
        shape = _ar_eval(filters, ok.size)
    else:
        shape = np.ones_like(power)
    ratio = power / shape
    level = _median_level(ratio, ok, count)
    clean = ok & _not_lines(ratio, ok, level, count)
    clean &= _not_skirts(ratio, clean, frequencies_hz[0] * m / fs, level)
    shape_of = functools.partial(_take, shape)
    fewer = np.count_nonzero(clean) < count
    ok = clean
    if reuse or (fewer and fitted is not None):
        # the shape without the lines, fitted to this residual; the levels read it
        # at a few hundred bins only (they take its colour, not its scale)
        filters = _ar_fit(power, ok, order_max, fitted)[0]
        shape_of = functools.partial(_on_bins, _ar_coarse(filters), power.shape[1])
    return _levels(
        spec,
        shape_of,
        keep,
        ok,
        m,
        frequencies_hz,
        fs,
        bins,
        channels,
        live,
        float(n - columns),
        finite_fraction,
        filters if order_max else None,
    )


def _take(shape: NDArray[np.float64], at: NDArray[np.intp]) -> NDArray[np.float64]:
    """Read the shape at bins ``at`` (any shape of index array): (channels, *at.shape)."""
    return shape[:, at]


def _levels(
    spec,
    shape_of,
    keep,
    ok,
    m,
    frequencies_hz,
    fs,
    bins,
    channels,
    live,
    residual_dof,
    finite_fraction,
    filters,
) -> list[LocalNoise]:
    """Give the level at each frequency from the nearest ``bins`` valid whitened bins.

    At the first frequency the full cross-spectral matrix and the colour near
    it; at the others only the diagonal. ``filters`` None: the spectrum is
    taken as flat (no colour kept). ``shape_of(at)``: the spectrum's shape
    at the bins ``at`` (up to a scale).
    """
    valid = np.flatnonzero(ok)
    df = fs / m
    freqs = np.asarray(frequencies_hz, dtype=float)
    width = min(bins, valid.size)
    if valid.size > bins:
        # the nearest, ties to the lower bin: a window of consecutive valid bins
        # moves up while its top neighbour is nearer f than its bottom bin
        outer = valid[: valid.size - bins] + valid[bins:]  # the windows' outer pairs' sums
        firsts = np.searchsorted(outer, 2.0 * freqs / df)
    else:
        firsts = np.zeros(freqs.size, dtype=np.intp)
    at = valid[firsts[:, None] + np.arange(width)]  # (frequencies, width)
    bins_total = keep.size
    weight = 1.0 / (shape_of(at) * keep[at])  # whitened, depletion undone
    near_f = spec[:, at[0]]
    power_at = spec.real[:, at] ** 2 + spec.imag[:, at] ** 2
    levels = np.einsum("cfb,cfb->cf", power_at, weight) / (m * width)  # (live, frequencies)
    # back to the residual's colour at f (the shape is smooth: read between the bins, in log)
    k = freqs / df
    lo = np.clip(np.floor(k), 0, bins_total - 2).astype(np.intp)
    frac = np.clip(k - lo, 0.0, 1.0)
    logs = np.log(np.maximum(shape_of(np.concatenate([lo, lo + 1])), 1e-300))
    gain2 = np.exp(logs[:, : freqs.size] * (1.0 - frac) + logs[:, freqs.size :] * frac)
    # each bin holds 2 dof, less what the fit took; at most the residual's
    dofs = np.minimum(2.0 * keep[at].sum(axis=1), residual_dof)
    scale = gain2 * levels / max(finite_fraction, 1e-12)  # (live, frequencies)
    out = []
    for j, (f, dof) in enumerate(zip(frequencies_hz, dofs.tolist(), strict=True)):
        matrix = np.zeros((channels, channels), dtype=complex)
        if j == 0 and live.size > 1:
            # The cross terms' phase turns across a wide band (a lag between
            # channels, the plant's phase on the command's noise): the
            # coherence comes from the CROSS_BINS nearest, the levels from all.
            pick = np.argsort(np.abs(at[0] * df - f), kind="stable")[:CROSS_BINS]
            z = near_f[:, pick] * np.sqrt(weight[:, 0, pick])
            gram = z @ np.conj(z).T
            d = np.sqrt(np.maximum(gram.diagonal().real, 1e-300))
            coherence = gram / np.outer(d, d)
            np.fill_diagonal(coherence, 1.0)
            root = np.sqrt(scale[:, 0])
            matrix[live[:, None], live] = coherence * np.outer(root, root) * _inflation(dof)
        else:
            matrix[live, live] = scale[:, j] * _inflation(dof)
        if j or filters is None:
            out.append(LocalNoise(f, matrix, dof, ar=filters if filters is not None else _NO_AR))
            continue
        # the shape near f, relative to f (for tests of tones near f: transient.py)
        kk = int(round(f / df))
        near = np.arange(max(kk - COLOUR_BINS, 1), min(kk + COLOUR_BINS, bins_total - 1) + 1)
        colour = np.ones((channels, near.size))
        colour[live] = shape_of(near) / gain2[:, :1]
        out.append(LocalNoise(f, matrix, dof, near * df, colour, filters))
    return out


def _white(
    residual, live, columns: int, finite_fraction: float, frequencies_hz
) -> list[LocalNoise]:
    """Take the residual's (co)variance as white: for residuals too short for a spectrum."""
    channels, n = residual.shape
    dof = float(max(round(n * finite_fraction) - columns, 1))
    r = residual[live]
    matrix = np.zeros((channels, channels), dtype=complex)
    matrix[np.ix_(live, live)] = (r @ r.T) / dof * _inflation(dof)
    return [LocalNoise(f, matrix, dof) for f in frequencies_hz]


def _not_lines(
    ratio: NDArray[np.float64], ok: NDArray[np.bool_], level: NDArray[np.float64], count: int
) -> NDArray[np.bool_]:
    """Bins that hold no line: ``ratio`` (power over its shape) within its 1 - 0.1 / K bound.

    Under noise the ratio is an exponential variate; the bound is its
    1 - 0.1 / K quantile at the ratio's median level, so noise alone loses
    about one bin in ten steps. Lines (a transient's ringing, hum, another
    tone) are not noise. ``level``: :func:`_median_level` over the ``count``
    valid bins ``ok``.
    """
    bound = level * math.log(10.0 * max(count, 1))
    return ~ok | np.all(ratio <= bound, axis=0)


def _median_level(ratio: NDArray[np.float64], ok: NDArray[np.bool_], count: int):
    """Give the exponential level ``median / ln 2`` of each channel over the valid bins.

    (channels, 1); the bins left out are moved past every valid one.
    """
    # one selection (two ranks at once take three times as long); the upper
    # middle of an even count is the least of what lies above the lower
    lower = (count - 1) // 2
    parted = np.partition(np.where(ok, ratio, np.inf), lower, axis=1)
    median = parted[:, lower : lower + 1]
    if count % 2 == 0:
        median = (median + parted[:, lower + 1 :].min(axis=1, keepdims=True)) / 2.0
    return median / math.log(2.0)


def _not_skirts(
    ratio: NDArray[np.float64], ok: NDArray[np.bool_], k_f: float, level: NDArray[np.float64]
) -> NDArray[np.bool_]:
    """Bins outside the skirts of a strong tone: where the whitened power stays high over a run.

    A decaying tone (a mode's ringing away from f) spreads its power over
    many bins around its peak, each below the lines' bound, yet together
    they lift the level at f (a 12 Hz ringing made the sigma at 8 Hz 1.4-1.9
    times too large). A bin is left out when the mean of the ``2 SKIRT_RUN +
    1`` valid bins centred on it exceeds ``SKIRT_BOUND`` times the median
    level ``level`` in some channel, with those bins (the lines' test's
    level: its few lines, above the median, move it by a fraction of a
    percent). Under noise alone that mean is a Gamma(9) variate over 9, above
    2.5 with probability about 1e-4 per bin.
    A skirt that reaches within ``SKIRT_GUARD`` bins of f (bin ``k_f``) is
    kept: there it is part of the error at f (a 12 Hz mode with damping 0.05
    leaks into the estimate at 14 Hz), and leaving it out made sigma too
    small.
    """
    out = np.ones(ratio.shape[1], dtype=bool)
    valid = np.flatnonzero(ok)
    width = 2 * SKIRT_RUN + 1
    if valid.size < 4 * width:
        return out
    p = ratio[:, valid]
    if not (np.isfinite(level).all() and (level > 0).all()):
        return out  # a residual at rounding level (or below): nothing to judge
    # centred means of `width` bins (the ends padded with 0), from cumulative sums
    channels, size = p.shape
    sums = np.zeros((channels, size + width))
    np.cumsum(p / level, axis=1, out=sums[:, SKIRT_RUN + 1 : SKIRT_RUN + 1 + size])
    sums[:, SKIRT_RUN + 1 + size :] = sums[:, SKIRT_RUN + size : SKIRT_RUN + 1 + size]
    run = (sums[:, width:] - sums[:, :-width]) / width
    hot = np.any(run > SKIRT_BOUND, axis=0)
    if not hot.any():
        return out
    skirt = np.convolve(hot.astype(float), np.ones(width), mode="same") > 0.5
    # each run of skirt bins, kept whole if it comes near f
    step = np.diff(np.concatenate([[0], skirt.astype(np.int8), [0]]))
    a, b = np.flatnonzero(step == 1), np.flatnonzero(step == -1)
    near = (valid[a] - SKIRT_GUARD <= k_f) & (k_f <= valid[b - 1] + SKIRT_GUARD)
    run_of = np.cumsum(step[:-1] == 1) - 1  # the run each skirt bin is in
    out[valid[skirt & ~near[np.maximum(run_of, 0)]]] = False
    return out


def _ar_fit(
    power: NDArray[np.float64],
    ok: NDArray[np.bool_],
    order_max: int,
    prior: tuple | None = None,
) -> tuple[NDArray[np.float64], NDArray[np.float64], NDArray[np.float64]]:
    """Fit the spectrum's broad shape ``1 / |A|^2`` per channel to the corrected periodogram.

    The bins left out (the fit's notches, lines) are filled by interpolation
    between their neighbours; the autocovariance of that spectrum is
    solved for the AR filters, each channel taking AIC's order (at most
    ``order_max``). ``prior``: this function's result on the same power with
    more bins valid (before the lines were left out): only the bins whose
    fill changed are summed again, not the whole spectrum.

    Returns
    -------
    filters : ndarray
        (channels, ``order_max + 1``): ``A``.
    filled, acov : ndarray
        The filled spectrum and its autocovariance (lags 0..``order_max``).
    """
    bins = power.shape[1]
    valid = np.flatnonzero(ok)
    filled = power.copy()
    gaps = np.flatnonzero(~ok)
    # each gap from the valid bins either side (held beyond the ends)
    above = np.searchsorted(valid, gaps)
    lo, hi = valid[np.maximum(above - 1, 0)], valid[np.minimum(above, valid.size - 1)]
    w = (gaps - lo) / np.maximum(hi - lo, 1)
    filled[:, gaps] = power[:, lo] + (power[:, hi] - power[:, lo]) * np.clip(w, 0.0, 1.0)
    n = 2 * (bins - 1)
    changed = None
    if prior is not None:
        changed = np.flatnonzero(np.any(filled != prior[1], axis=0))
    if changed is not None and changed.size * 8 < bins:
        # the inverse real FFT's sum, over the changed bins only (the ends count once)
        lags = np.arange(order_max + 1)
        cosines = np.cos(np.outer(changed * (math.pi / (bins - 1)), lags))
        weights = np.where((changed == 0) | (changed == bins - 1), 1.0, 2.0) / n
        delta = (filled[:, changed] - prior[1][:, changed]) * weights
        acov = prior[2] + delta @ cosines
    else:
        acov = scipy.fft.irfft(filled, n, axis=1)[:, : order_max + 1]
    return _levinson_aic(acov, n), filled, acov


def _ar_coarse(a: NDArray[np.float64]) -> NDArray[np.float64]:
    """``1 / |A|^2`` of AR filters ``a`` on a grid of :data:`SHAPE_GRID` intervals over the band."""
    taps = a.shape[1]
    re, im = a @ _GRID_COS[:taps], a @ _GRID_SIN[:taps]
    return 1.0 / np.maximum(re * re + im * im, 1e-300)


def _on_bins(coarse: NDArray[np.float64], bins: int, at: NDArray[np.intp]) -> NDArray[np.float64]:
    """Read a coarse shape at bins ``at`` of ``bins`` (linear between the grid's points)."""
    x = np.asarray(at).reshape(-1) * (SHAPE_GRID / (bins - 1))
    grid = np.arange(SHAPE_GRID + 1)
    out = np.stack([np.interp(x, grid, row) for row in coarse])
    return out.reshape(coarse.shape[0], *np.shape(at))


def _ar_eval(a: NDArray[np.float64], bins: int) -> NDArray[np.float64]:
    """Give the shape ``1 / |A|^2`` of AR filters ``a`` on all ``bins`` bins.

    Evaluated on a grid of :data:`SHAPE_GRID` intervals (an AR(20) shape is
    smooth on it) and interpolated onto the bins. Its scale is arbitrary:
    the tests and levels that use it take only its colour.
    """
    return _on_bins(_ar_coarse(a), bins, np.arange(bins))


def _levinson_aic(r: NDArray[np.float64], n: int) -> NDArray[np.float64]:
    """AR filters (channels, order + 1) from autocovariances ``r``, each of AIC's order.

    The Cholesky factor ``L`` of the Toeplitz autocovariance matrix holds
    every order's recursion at once: ``L_kk^2`` is the prediction error of
    order k, and row k of ``L^-1`` times ``L_kk`` is that order's filter,
    reversed (what Levinson-Durbin finds order by order; one batched call is
    quicker than its loop). A matrix that is not positive definite at
    rounding level is left to :func:`_levinson`.
    """
    channels, orders = r.shape
    lags = np.abs(np.arange(orders)[:, None] - np.arange(orders)[None, :])
    try:
        factor = np.linalg.cholesky(r[:, lags])
    except np.linalg.LinAlgError:
        return _levinson(r, n)
    pivot = np.diagonal(factor, axis1=1, axis2=2)
    aic = n * np.log(np.maximum(pivot * pivot, 1e-300)) + 2.0 * np.arange(orders)
    best = np.argmin(aic, axis=1)
    if not np.isfinite(aic).all():
        return _levinson(r, n)
    out = np.zeros((channels, orders))
    for i, k in enumerate(best.tolist()):
        inverse, info = scipy.linalg.lapack.dtrtri(factor[i, : k + 1, : k + 1], lower=1)
        if info:
            return _levinson(r, n)
        out[i, : k + 1] = inverse[k, ::-1] * pivot[i, k]
    return out


def _levinson(r: NDArray[np.float64], n: int) -> NDArray[np.float64]:
    """:func:`_levinson_aic` by Levinson-Durbin in plain floats (reflections kept inside 1)."""
    channels, orders = r.shape
    best = np.zeros((channels, orders))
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
    return best


def _inflation(dof: float) -> float:
    """``nu / (nu - 2)``: the mean of |e|^2 / sigma^2 when sigma^2 has ``nu`` dof."""
    return dof / (dof - 2.0) if dof > 4.0 else 2.0


def weights_gram(w: NDArray[np.float64]) -> NDArray[np.complex128]:
    """Give ``G_ab = 2 sum_{nu > 0} conj(W_a) W_b / M`` of weights ``w`` (k, samples).

    ``W`` the weights' Fourier transforms (on ``M`` points, zero-padded);
    see :func:`phasor_covariance`. Depends on the fit only, not on the data.
    """
    size = scipy.fft.next_fast_len(w.shape[1], real=True)
    wf = scipy.fft.rfft(w, size, axis=1)[:, 1 : (size + 1) // 2]
    return 2.0 * (np.conj(wf) @ wf.T) / size  # (k, k)


def phasor_covariance(
    spectrum: NDArray[np.complex128], gram: NDArray[np.complex128]
) -> NDArray[np.float64]:
    """Covariance of the coefficients ``w @ v_i`` of every channel, under a locally flat spectrum.

    ``cov[(i, a), (j, b)] = Re(S_ij G_ab)``, ``G_ab = 2 sum_{nu > 0}
    conj(W_a) W_b / M`` over the weights' Fourier transforms
    (:func:`weights_gram`): for a real cross-spectrum this is ``S_ij w_a @
    w_b``; an imaginary part (a lag between channels) pairs a cosine weight
    with a sine weight.

    Parameters
    ----------
    spectrum : ndarray
        (channels, channels): the cross-spectral matrix at f.
    gram : ndarray
        (k, k): :func:`weights_gram` of the k coefficients' weights, the same
        in every channel.

    Returns
    -------
    ndarray
        (channels * k, channels * k), ordered channel by channel.
    """
    c, k = spectrum.shape[0], gram.shape[0]
    cov = (spectrum[:, None, :, None] * gram[None, :, None, :]).real
    return cov.reshape(c * k, c * k)
