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
2. The spectrum's broad shape is an AR model (Levinson-Durbin on the
   corrected periodogram, gaps filled, order up to 20 by AIC per channel;
   flat below 64 valid bins). Lines are not noise: a bin far above the
   shape (a transient's ringing, hum, another tone) is dropped, and so are
   the skirts of a decaying tone (runs of bins that stay well above it);
   the shape is fitted again without them.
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

import math
import operator
from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np
import scipy.fft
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
    """

    frequency_hz: float
    spectrum: NDArray[np.complex128]
    dof: float
    colour_hz: NDArray[np.float64] = field(default_factory=lambda: np.zeros(0))
    colour: NDArray[np.float64] = field(default_factory=lambda: np.zeros((0, 0)))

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

    Returns
    -------
    list of LocalNoise
        At the first frequency the full cross-spectral matrix; at the others
        (the harmonics, for the distortion test) only its diagonal.
    """
    channels, n = residual.shape
    live = np.flatnonzero(~quiet)
    out = []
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
    shape = _ar_shape(power, ok, order_max) if order_max else np.ones_like(power)
    clean = ok & _not_lines(power / shape, ok)
    clean &= _not_skirts(power / shape, clean, frequencies_hz[0] * m / fs)
    if np.count_nonzero(clean) < count:
        ok = clean
        if order_max:
            shape = _ar_shape(power, ok, order_max)  # (live, bins): 1 / |A|^2, mean 1
    valid = np.flatnonzero(ok)
    df = fs / m
    if valid.size > bins:  # windows of `bins` valid bins: their outer pairs' sums
        outer = valid[: valid.size - bins] + valid[bins:]
    for f in frequencies_hz:
        # the nearest, ties to the lower bin: a window of consecutive valid bins
        # moves up while its top neighbour is nearer f than its bottom bin
        first = int(np.searchsorted(outer, 2.0 * f / df)) if valid.size > bins else 0
        at = valid[first : first + bins]
        z = spec[:, at] / np.sqrt(shape[:, at] * keep[at])  # whitened, depletion undone
        power_at = np.einsum("ij,ij->i", z.real, z.real) + np.einsum("ij,ij->i", z.imag, z.imag)
        level = np.diag(power_at) / (m * at.size)
        if f == frequencies_hz[0] and live.size > 1:
            # The cross terms' phase turns across a wide band (a lag between
            # channels, the plant's phase on the command's noise): the
            # coherence comes from the CROSS_BINS nearest, the levels from all.
            near = z[:, np.argsort(np.abs(at * df - f), kind="stable")[:CROSS_BINS]]
            gram = near @ np.conj(near).T
            d = np.sqrt(np.maximum(gram.diagonal().real, 1e-300))
            coherence = gram / np.outer(d, d)
            np.fill_diagonal(coherence, 1.0)
            scale = np.sqrt(level.diagonal().real)
            level = coherence * np.outer(scale, scale)
        # back to the residual's colour at f (the shape is smooth: read at the nearest bin)
        gain = np.sqrt(_shape_at(shape, f, df))
        cross = level * np.outer(gain, gain) / max(finite_fraction, 1e-12)
        # each bin holds 2 dof, less what the fit took; at most the residual's
        dof = min(2.0 * float(keep[at].sum()), float(n - columns))
        matrix = np.zeros((channels, channels), dtype=complex)
        matrix[np.ix_(live, live)] = cross * _inflation(dof)
        if f != frequencies_hz[0] or not order_max:
            out.append(LocalNoise(f, matrix, dof))
            continue
        # the shape near f, relative to f (for tests of tones near f: transient.py)
        k = int(round(f / df))
        near = np.arange(max(k - COLOUR_BINS, 1), min(k + COLOUR_BINS, shape.shape[1] - 1) + 1)
        colour = np.ones((channels, near.size))
        colour[live] = shape[:, near] / (gain**2)[:, None]
        out.append(LocalNoise(f, matrix, dof, near * df, colour))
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


def _not_lines(ratio: NDArray[np.float64], ok: NDArray[np.bool_]) -> NDArray[np.bool_]:
    """Bins that hold no line: ``ratio`` (power over its shape) within its 1 - 0.1 / K bound.

    Under noise the ratio is an exponential variate; the bound is its
    1 - 0.1 / K quantile at the ratio's median level, so noise alone loses
    about one bin in ten steps. Lines (a transient's ringing, hum, another
    tone) are not noise.
    """
    count = int(np.count_nonzero(ok))
    median = _median_level(ratio, ok, count)
    return ~ok | np.all(ratio <= median * math.log(10.0 * max(count, 1)), axis=0)


def _median_level(ratio: NDArray[np.float64], ok: NDArray[np.bool_], count: int):
    """Give the exponential level ``median / ln 2`` of each channel over the valid bins.

    (channels, 1); the bins left out are moved past every valid one.
    """
    middle = [(count - 1) // 2, count // 2]
    parted = np.partition(np.where(ok, ratio, np.inf), middle, axis=1)[:, middle]
    return parted.mean(axis=1, keepdims=True) / math.log(2.0)


def _not_skirts(ratio: NDArray[np.float64], ok: NDArray[np.bool_], k_f: float) -> NDArray[np.bool_]:
    """Bins outside the skirts of a strong tone: where the whitened power stays high over a run.

    A decaying tone (a mode's ringing away from f) spreads its power over
    many bins around its peak, each below the lines' bound, yet together
    they lift the level at f (a 12 Hz ringing made the sigma at 8 Hz 1.4-1.9
    times too large). A bin is left out when the mean of the ``2 SKIRT_RUN +
    1`` valid bins centred on it exceeds ``SKIRT_BOUND`` times the median
    level in some channel, with those bins. Under noise alone that mean is a
    Gamma(9) variate over 9, above 2.5 with probability about 1e-4 per bin.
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
    level = _median_level(ratio, ok, valid.size)
    if not (np.isfinite(level).all() and (level > 0).all()):
        return out  # a residual at rounding level (or below): nothing to judge
    sums = np.cumsum(np.pad(p / level, ((0, 0), (SKIRT_RUN + 1, SKIRT_RUN))), axis=1)
    run = (sums[:, width:] - sums[:, :-width]) / width  # centred means (ends padded with 0)
    hot = np.any(run > SKIRT_BOUND, axis=0)
    if not hot.any():
        return out
    skirt = np.convolve(hot.astype(float), np.ones(width), mode="same") > 0.5
    # each run of skirt bins, kept whole if it comes near f
    edges = np.flatnonzero(np.diff(np.concatenate([[0], skirt.astype(np.int8), [0]])))
    for a, b in zip(edges[::2], edges[1::2], strict=True):
        if valid[a] - SKIRT_GUARD <= k_f <= valid[b - 1] + SKIRT_GUARD:
            continue
        out[valid[a:b]] = False
    return out


def _ar_shape(power: NDArray[np.float64], ok: NDArray[np.bool_], order_max: int):
    """Find the spectrum's broad shape ``1 / |A|^2`` per channel, from the corrected periodogram.

    The bins left out (the fit's notches, lines) are filled by interpolation
    between their neighbours; the autocovariance of that spectrum is
    solved by Levinson-Durbin, each channel taking AIC's order (at most
    ``order_max``). Returns the shape on the bins, normalised to mean 1 over
    the valid bins, so it only carries colour.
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
    acov = scipy.fft.irfft(filled, n, axis=1)[:, : order_max + 1]
    a = _levinson_aic(acov, n)
    # |A|^2 on a grid of 1024 intervals (an AR(20) shape is smooth on it), onto the bins
    response = scipy.fft.rfft(a, 2048, axis=1)
    coarse = 1.0 / np.maximum(response.real**2 + response.imag**2, 1e-300)
    at = np.arange(bins) * (1024.0 / (bins - 1))
    shape = np.stack([np.interp(at, np.arange(1025), row) for row in coarse])
    return shape * (valid.size / np.einsum("ij,j->i", shape, ok.astype(float)))[:, None]


def _shape_at(shape: NDArray[np.float64], f: float, df: float) -> NDArray[np.float64]:
    """Read the shape at f, interpolated between the bins either side (in log)."""
    k = f / df
    lo = int(min(max(math.floor(k), 0), shape.shape[1] - 2))
    frac = min(max(k - lo, 0.0), 1.0)
    logs = np.log(np.maximum(shape[:, lo : lo + 2], 1e-300))
    return np.exp(logs[:, 0] * (1 - frac) + logs[:, 1] * frac)


def _levinson_aic(r: NDArray[np.float64], n: int) -> NDArray[np.float64]:
    """AR filters (channels, order + 1) from autocovariances ``r``, each of AIC's order.

    Levinson-Durbin in plain floats: for these few, short recursions it is
    quicker than numpy's calls.
    """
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
