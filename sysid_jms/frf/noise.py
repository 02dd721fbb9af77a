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
2. The spectrum's broad shape is an AR model times a long memory's factor
   ``|2 sin(pi nu / fs)|^(-2 d)`` (ARFIMA: the Yule-Walker equations of the
   corrected periodogram times ``|2 sin|^(2 d)``, gaps filled, order up to
   20 by AIC per channel; ``d`` from 0 to 1 by AIC, 0.5 being 1/f noise;
   flat below 64 valid bins). Lines are not noise: a bin far above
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
   (two per bin, less what the fit took; at f, fewer by the variance of
   the log level that the long memory's uncertainty adds, and the spread
   of the levels the other memories tried would give, weighted by their
   Akaike weights; at most the residual's) a variance estimate makes
   ``|e|^2 / sigma^2`` an F(2, nu) variate of mean ``nu / (nu - 2)``, so
   the variance is multiplied by that.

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
from numpy.typing import NDArray
from scipy.linalg.lapack import dtrtrs as _trtrs

__all__ = ["LocalNoise", "local_noise", "noise_band_hz", "phasor_covariance", "weights_gram"]

#: Highest order of the AR shape.
MAX_ORDER = 20
#: Fewest valid bins an AR shape is fitted to (fewer: the spectrum is taken as flat).
MIN_SHAPE_BINS = 64
#: Bins nearest f whose coherence gives the cross terms.
CROSS_BINS = 32
#: Half-run and bound of the skirts' test (:func:`_not_skirts`).
SKIRT_RUN, SKIRT_BOUND, SKIRT_GUARD = 4, 2.5, 8
#: Fewest bins in the band whose shape is fitted (:func:`noise_band_hz`).
MIN_BAND_BINS = 2048
#: Bins either side of f whose shape :attr:`LocalNoise.colour` keeps.
COLOUR_BINS = 16
#: Fewest bins at which a shape is read through the FFT of its filters, not their cosines.
FEW_BINS = 512
#: The long memory ``d`` tried for the shape's factor ``|2 sin(pi k / n)|^(-2 d)`` (the best
#: refined by a parabola through its neighbours' AIC): 0 is a plain AR shape, 0.5 is 1/f noise
#: (a grid of 5, steps of 0.25, gave the same calibration in scripts/mc_noise.py, 15 % slower).
MEMORY_GRID = (0.0, 0.5, 1.0)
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
    memory : ndarray
        (live channels,): the long memory ``d`` of the shape, which is
        ``|2 sin(pi nu / fs)|^(-2 d) / |A|^2`` (0: a plain AR shape); empty
        where it is taken as flat.
    """

    frequency_hz: float
    spectrum: NDArray[np.complex128]
    dof: float
    colour_hz: NDArray[np.float64] = field(default_factory=lambda: np.zeros(0))
    colour: NDArray[np.float64] = field(default_factory=lambda: np.zeros((0, 0)))
    ar: NDArray[np.float64] = field(default_factory=lambda: np.zeros((0, 0)))
    memory: NDArray[np.float64] = field(default_factory=lambda: np.zeros(0))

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
    memory: NDArray[np.float64] | None = None,
    band_hz: float | None = None,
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
    memory : ndarray, optional
        That shape's long memory (:attr:`LocalNoise.memory`); 0 if not given.
    band_hz : float, optional
        The band [0, ``band_hz``] whose bins are judged (default: up to
        ``fs / 2``): the shape is fitted to it as to a whole spectrum (the
        spectrum of the noise low-passed and resampled at ``2 band_hz``).
        Give every window of one step the same band (:func:`noise_band_hz`),
        so that one window's shape can judge another's lines.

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
    if band_hz is not None:
        top = _band_bins(band_hz * m / fs, ok.size)
        spec, keep, ok = spec[:, :top], keep[:top], ok[:top]
    count = np.count_nonzero(ok)
    if count < 4:  # too few bins: the residual's variance (white)
        return _white(residual, live, columns, finite_fraction, frequencies_hz)
    power = (spec.real**2 + spec.imag**2) / (m * keep)  # (live, bins)
    # the shape, then the lines above it (relative to the shape, so that a
    # steep spectrum is not taken for lines), then the shape without them; too
    # few bins to fit a shape to (a short step): flat
    order_max = min(MAX_ORDER, n // 10) if count >= MIN_SHAPE_BINS else 0
    filters, fitted, d, models = _NO_AR, False, np.zeros(0), None
    reuse = order_max and ar is not None and ar.shape[0] == live.size and ar.shape[1]
    if reuse:
        # another window's shape, to find this one's lines
        d = np.zeros(live.size) if memory is None or memory.size != live.size else memory
        shape = _shape_eval(ar, d, ok.size)
    elif order_max:
        filters, d, models = _shape_fit(power, ok, order_max)
        fitted = True
        shape = _shape_eval(filters, d, ok.size)
    else:
        shape = np.ones_like(power)
    ratio = power / shape
    level = _median_level(ratio, ok, count)
    clean = ok & _not_lines(ratio, ok, level, count)
    clean &= _not_skirts(ratio, clean, frequencies_hz[0] * m / fs, level)
    shape_of = functools.partial(_take, shape)
    fewer = np.count_nonzero(clean) < count
    ok = clean
    if reuse or (fewer and fitted):
        # the shape without the lines, fitted to this residual (on the band's bins: one
        # FFT of the filters costs less than reading them at the levels' bins one by one)
        filters, d, models = _shape_fit(power, ok, order_max)
        shape_of = functools.partial(_take, _shape_eval(filters, d, power.shape[1]))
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
        d,
        models,
    )


def noise_band_hz(frequencies_hz: list[float], n: int, fs: float, bins: int) -> float:
    """Give the band [Hz] that holds what :func:`local_noise` reads at ``frequencies_hz``.

    The highest frequency, plus twice ``bins`` bins and a guard above it, of
    a window of ``n`` samples (a step's shortest judged window: its bins are
    the widest), and at least :data:`MIN_BAND_BINS` bins; ``fs / 2`` when
    that is all. The spectrum's shape above it is not needed: the levels
    read the bins nearest each frequency, and the shape only whitens them.
    """
    df = fs / max(n, 1)
    need = max(frequencies_hz) / df + 2 * bins + 4 * SKIRT_GUARD
    return min(max(need, MIN_BAND_BINS) * df, fs / 2.0)


def _band_bins(top_bin: float, bins: int) -> int:
    """Give the bins of a band up to ``top_bin``, ``2 (bins - 1)`` a fast FFT length."""
    want = int(math.ceil(top_bin))
    if want + 1 >= bins:
        return bins
    return min(scipy.fft.next_fast_len(max(want, 8), real=True) + 1, bins)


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
    memory,
    models,
) -> list[LocalNoise]:
    """Give the level at each frequency from the nearest ``bins`` valid whitened bins.

    At the first frequency the full cross-spectral matrix and the colour near
    it; at the others only the diagonal. ``filters`` None: the spectrum is
    taken as flat (no colour kept). ``shape_of(at)``: the spectrum's shape
    at the bins ``at`` (up to a scale). ``memory``: the shape's long memory
    per channel, whose uncertainty lowers the level's degrees of freedom at f
    (:func:`_memory_variance`), and so does the spread of the levels that
    ``models`` (the long memories tried, with their Akaike weights:
    :func:`_shape_fit`) would give (:func:`_model_spread`).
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
    keep_at = keep[at]
    weight = 1.0 / (shape_of(at) * keep_at)  # whitened, depletion undone
    spec_at = spec[:, at]
    near_f = spec_at[:, 0]
    power_at = spec_at.real**2 + spec_at.imag**2
    levels = np.einsum("cfb,cfb->cf", power_at, weight) / (m * width)  # (live, frequencies)
    # back to the residual's colour at f (the shape is smooth: read between the bins, in log)
    k = freqs / df
    lo = np.minimum(np.maximum(np.floor(k), 0), bins_total - 2).astype(np.intp)
    frac = np.minimum(np.maximum(k - lo, 0.0), 1.0)
    logs = np.log(np.maximum(shape_of(np.concatenate([lo, lo + 1])), 1e-300))
    gain2 = np.exp(logs[:, : freqs.size] * (1.0 - frac) + logs[:, freqs.size :] * frac)
    # each bin holds 2 dof, less what the fit took; at f, the shape's own
    # uncertainty and a long memory's spread the level too (the harmonics, for
    # the distortion test, keep the bins' count); at most the residual's
    var_log = np.repeat((1.0 / keep_at.sum(axis=1))[None, :], live.size, axis=0)
    if models is not None:
        f0 = slice(0, 1)
        chosen = (gain2 * levels)[:, f0]
        var_log[:, 0] += _model_spread(
            models, power_at[:, f0], keep, keep_at[f0], at[f0], lo[f0], frac[f0], m, chosen
        )[:, 0]
        var_log[:, 0] += _memory_variance(keep, ok, at[f0], lo[f0], frac[f0])[0] * (memory > 0.0)
    dof_c = np.minimum(2.0 / var_log, residual_dof)  # (live, frequencies)
    infl = np.where(dof_c > 4.0, dof_c / np.maximum(dof_c - 2.0, 1e-12), 2.0)
    dofs = dof_c.min(axis=0)
    scale = gain2 * levels / max(finite_fraction, 1e-12)  # (live, frequencies)
    out = []
    memory_out = memory if memory is not None and filters is not None else np.zeros(0)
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
            root = np.sqrt(scale[:, 0] * infl[:, 0])
            matrix[live[:, None], live] = coherence * np.outer(root, root)
        else:
            matrix[live, live] = scale[:, j] * infl[:, j]
        if j or filters is None:
            ar_out = filters if filters is not None else _NO_AR
            out.append(LocalNoise(f, matrix, dof, ar=ar_out, memory=memory_out))
            continue
        # the shape near f, relative to f (for tests of tones near f: transient.py)
        kk = int(round(f / df))
        near = np.arange(max(kk - COLOUR_BINS, 1), min(kk + COLOUR_BINS, bins_total - 1) + 1)
        colour = np.ones((channels, near.size))
        colour[live] = shape_of(near) / gain2[:, :1]
        out.append(LocalNoise(f, matrix, dof, near * df, colour, filters, memory_out))
    return out


def _model_spread(models, power_at, keep, keep_at, at, lo, frac, m, chosen) -> NDArray[np.float64]:
    """Give the Akaike-weighted mean square of the log of the shapes' levels about the chosen.

    Which long memory is right is itself uncertain (Burnham and Anderson,
    2002, sec. 4.3: the unconditional variance of a model-averaged
    estimate): where the shapes with and without a long memory fit about
    as well but read different levels at f (1/f noise at a low f on a short
    step), the level is less certain than any one of them says.
    ``chosen``: the chosen shape's levels (live, frequencies); ``keep_at``: ``keep[at]``.
    """
    filters, memory, weights = models
    grid, live, taps = filters.shape
    nf, width = at.shape
    points = np.concatenate([at.reshape(-1), lo, lo + 1])  # read every shape at once
    shapes = _shape_at(filters.reshape(-1, taps), memory.reshape(-1), keep.size, points)
    shapes = shapes.reshape(grid, live, -1)
    # a residual of exact zeros (a forged or constant recording) gives 0/0 here: no spread
    with np.errstate(divide="ignore", invalid="ignore", over="ignore"):
        whitened = power_at.reshape(live, -1) / (shapes[:, :, : nf * width] * keep_at.reshape(-1))
        level = whitened.reshape(grid, live, nf, width).sum(axis=3) / (m * width)
        logs = np.log(np.maximum(shapes[:, :, nf * width :], 1e-300))
        level = level * np.exp(logs[:, :, :nf] * (1.0 - frac) + logs[:, :, nf:] * frac)
        spread = np.einsum("gc,gcf->cf", weights, np.log(level / chosen) ** 2)
    return np.where(np.isfinite(spread), spread, 0.0)


def _memory_variance(keep, ok, at, lo, frac) -> NDArray[np.float64]:
    """Give the variance a long memory's estimate adds to the log of the level at each frequency.

    The level is the shape at f times the whitened mean over the bins ``at``
    (frequencies, width): an error ``e`` in ``d`` moves its log by ``2 e``
    times the mean of ``log |2 sin|`` over those bins less its value at f
    (bin ``lo + frac``). ``e``'s variance is the inverse of ``d``'s Fisher
    information in the Whittle likelihood of the valid bins (each of weight
    ``keep``): ``1 / sum keep (2 log |2 sin| - its mean)^2``.
    """
    lg = _log_sine(keep.size)
    valid = np.flatnonzero(ok)
    w = keep[valid]
    x = 2.0 * lg[valid]
    xm = float(w @ x) / float(w.sum())
    info = float(w @ (x - xm) ** 2)
    at_f = lg[lo] * (1.0 - frac) + lg[np.minimum(lo + 1, keep.size - 1)] * frac
    lever = 2.0 * (lg[at].mean(axis=1) - at_f)
    return lever**2 / max(info, 1e-300)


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
    edge = np.concatenate([[0], skirt.astype(np.int8), [0]])
    step = edge[1:] - edge[:-1]
    a, b = np.flatnonzero(step == 1), np.flatnonzero(step == -1)
    near = (valid[a] - SKIRT_GUARD <= k_f) & (k_f <= valid[b - 1] + SKIRT_GUARD)
    run_of = np.cumsum(step[:-1] == 1) - 1  # the run each skirt bin is in
    out[valid[skirt & ~near[np.maximum(run_of, 0)]]] = False
    return out


def _ar_fit(
    power: NDArray[np.float64], fill, order_max: int
) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
    """Fit a broad shape ``1 / |A|^2`` per row to a corrected periodogram.

    The bins left out (the fit's notches, lines) are filled by interpolation
    between their neighbours (``fill``: :func:`_gap_fill` of the valid bins);
    the autocovariance of that spectrum is solved for the AR filters, each
    row taking AIC's order (at most ``order_max``): (rows, ``order_max +
    1``), and that AIC (rows,).
    """
    bins = power.shape[1]
    gaps, below, above, w = fill
    filled = power.copy()
    filled[:, gaps] = power[:, below] * (1.0 - w) + power[:, above] * w
    n = 2 * (bins - 1)
    # the inverse transform of a real, even spectrum: its DCT-I (half an inverse FFT's work)
    acov = scipy.fft.dct(filled, type=1, axis=1)[:, : order_max + 1] / n
    return _levinson_aic(acov, n)


def _gap_fill(ok: NDArray[np.bool_]):
    """Give the invalid bins and, for each, its valid neighbours (bins), weight.

    A gap is ``(1 - w)`` times the valid bin ``below`` plus ``w`` times the
    valid bin ``above`` (held beyond the ends).
    """
    valid = np.flatnonzero(ok)
    gaps = np.flatnonzero(~ok)
    above = np.searchsorted(valid, gaps)
    lo, hi = valid[np.maximum(above - 1, 0)], valid[np.minimum(above, valid.size - 1)]
    w = np.minimum(np.maximum((gaps - lo) / np.maximum(hi - lo, 1), 0.0), 1.0)
    return gaps, lo, hi, w


@functools.lru_cache(maxsize=64)
def _log_sine(bins: int) -> NDArray[np.float64]:
    """``log |2 sin(pi k / n)|`` at bins k = 0..``bins - 1`` of a spectrum of ``n = 2 (bins - 1)``.

    The long memory's factor is ``exp(-2 d`` this ``)``; bin 0 (never a valid
    bin) takes bin 1's value.
    """
    k = np.arange(bins)
    out = np.log(np.maximum(2.0 * np.sin(np.pi * k / (2 * (bins - 1))), 1e-300))
    out[0] = out[min(1, bins - 1)]
    out.setflags(write=False)
    return out


def _memory_fits(power, d, fill, order_max):
    """AR filters of ``power * |2 sin|^(2 d)`` per row, and the AIC of each row's whole shape.

    ``d`` (rows,): each row's long memory. The AIC is Whittle's, from the AR
    fit's prediction error (Whittle's likelihood of the shape ``e |2
    sin|^(-2 d) / |A|^2`` is ``n log e`` less ``4 d`` times the sum of ``log
    |2 sin|`` over the bins, ``log |A|^2`` summing to 0 for a minimum-phase
    filter: the profile likelihood of ``d`` of Fox and Taqqu, 1986), plus two
    per AR coefficient and two for a long memory.
    """
    lg = _log_sine(power.shape[1])
    whitened = power * np.exp((2.0 * d)[:, None] * lg)  # the long memory taken out
    filters, aic = _ar_fit(whitened, fill, order_max)
    return filters, aic - 4.0 * d * float(lg[1:].sum()) + 2.0 * (d > 0.0)


def _shape_fit(
    power: NDArray[np.float64], ok: NDArray[np.bool_], order_max: int
) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
    """Fit the spectrum's shape ``|2 sin(pi nu / fs)|^(-2 d) / |A|^2`` per channel.

    An AR shape alone (the Yule-Walker fit, :func:`_ar_fit`) cannot follow
    1/f noise into the few bins near DC a short step's fit leaves: its value
    at a low f rests on the fill of a handful of bins (under 1/f noise at
    3 Hz on 1.2 s steps it made the level's median 0.64 of the truth's, and
    the variance's coefficient of variation 0.7). A fractionally integrated
    factor (ARFIMA: Granger and Joyeux, 1980; Hosking, 1981) takes the power
    law: the AR filters are fitted to the periodogram times ``|2 sin|^(2
    d)``, for each ``d`` of :data:`MEMORY_GRID`, and each channel takes the
    ``d`` of least AIC (Whittle's likelihood over the valid bins), refined
    by a parabola through the best and its neighbours (and kept where its
    fit is better). Returns the filters (channels, taps), ``d`` (channels,)
    and the alternatives: the grid's filters (grid, channels, taps), their ``d`` and
    their Akaike weights (grid, channels).
    """
    channels = power.shape[0]
    grid = np.asarray(MEMORY_GRID)
    fill = _gap_fill(ok)
    filters, aic = _memory_fits(
        np.tile(power, (grid.size, 1)), np.repeat(grid, channels), fill, order_max
    )
    aic = aic.reshape(grid.size, channels)
    filters = filters.reshape(grid.size, channels, -1)
    rows = np.arange(channels)
    best = np.argmin(aic, axis=0)
    mid = np.minimum(np.maximum(best, 1), grid.size - 2)
    y0, y1, y2 = aic[mid - 1, rows], aic[mid, rows], aic[mid + 1, rows]
    curve = y0 - 2.0 * y1 + y2
    step = grid[1] - grid[0]
    shift = np.where(curve > 0.0, 0.5 * step * (y0 - y2) / np.where(curve > 0.0, curve, 1.0), 0.0)
    vertex = np.minimum(np.maximum(grid[mid] + shift, grid[0]), grid[-1])
    d, chosen = grid[best], filters[best, rows]
    moved = np.abs(vertex - d) > 1e-3 * step
    if moved.any():
        refit, aic_v = _memory_fits(power[moved], vertex[moved], fill, order_max)
        better = aic_v < aic[best[moved], rows[moved]]
        idx = rows[moved][better]
        d = d.copy()
        d[idx], chosen[idx] = vertex[idx], refit[better]
    akaike = np.exp(-0.5 * (aic - aic.min(axis=0)))
    akaike /= akaike.sum(axis=0)
    return chosen, d, (filters, np.repeat(grid[:, None], channels, axis=1), akaike)


def _shape_eval(a: NDArray[np.float64], d: NDArray[np.float64], bins: int) -> NDArray[np.float64]:
    """Give the shape ``|2 sin|^(-2 d) / |A|^2`` of filters ``a`` and memories ``d`` on all bins."""
    return _shape_at(a, d, bins, None)


def _shape_at(
    a: NDArray[np.float64], d: NDArray[np.float64], bins: int, at: NDArray[np.intp] | None
) -> NDArray[np.float64]:
    """Give the shape of filters ``a`` (rows, taps) and memories ``d`` at bins ``at``.

    ``|2 sin(pi k / n)|^(-2 d) / |A(pi k / (bins - 1))|^2``, (rows, *at.shape); all bins
    where ``at`` is None; ``d`` (rows,), or empty for none. Its scale is
    arbitrary: the tests and levels that use it take only its colour. ``A``
    is read exactly at the bins: on all of them by the FFT of the filters
    (``n = 2 (bins - 1)`` points), at a few hundred from the powers of each
    bin's turn ``e^{j pi k / (bins - 1)}`` (no matrix product large enough
    for BLAS to thread: on a loaded machine a threaded product of this size
    is slower by orders of magnitude).
    """
    lg = _log_sine(bins)
    if at is None or np.size(at) > FEW_BINS:
        spectrum = scipy.fft.rfft(a, 2 * (bins - 1), axis=-1)
        power = spectrum.real**2 + spectrum.imag**2
        if at is not None:
            power, lg = power[..., at], lg[at]
    else:
        at = np.asarray(at)
        # the powers 0..taps-1 of each bin's turn (one complex exponential per bin)
        turns = np.empty((a.shape[-1], at.size), dtype=complex)
        turns[0] = 1.0
        if a.shape[-1] > 1:
            turn = np.exp((1j * np.pi / (bins - 1)) * at.reshape(-1))
            np.cumprod(np.broadcast_to(turn, (a.shape[-1] - 1, at.size)), axis=0, out=turns[1:])
        response = np.einsum("...j,jk->...k", a, turns)
        power = (response.real**2 + response.imag**2).reshape(*a.shape[:-1], *at.shape)
        lg = lg[at]
    out = 1.0 / np.maximum(power, 1e-300)
    if d.size and np.any(d):
        out *= np.exp(-2.0 * d.reshape(d.shape + (1,) * lg.ndim) * lg)
    return out


def _levinson_aic(
    r: NDArray[np.float64], n: int
) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
    """AR filters (channels, order + 1) from autocovariances ``r``, each of AIC's order.

    The Cholesky factor ``L`` of the Toeplitz autocovariance matrix holds
    every order's recursion at once: ``L_kk^2`` is the prediction error of
    order k, and row k of ``L^-1`` times ``L_kk`` is that order's filter,
    reversed (what Levinson-Durbin finds order by order; one batched call is
    quicker than its loop). A matrix that is not positive definite at
    rounding level is left to :func:`_levinson`. The AIC is ``n log e_k + 2
    k``, ``e_k`` the prediction error of the chosen order k (channels,).
    """
    channels, orders = r.shape
    lags = np.abs(np.arange(orders)[:, None] - np.arange(orders)[None, :])
    try:
        factor = np.linalg.cholesky(r[:, lags])
    except np.linalg.LinAlgError:
        return _levinson(r, n)
    pivot = np.diagonal(factor, axis1=1, axis2=2)
    aic = n * np.log(np.maximum(pivot * pivot, 1e-300)) + 2.0 * np.arange(orders)
    if not np.isfinite(aic).all():
        return _levinson(r, n)
    best = np.argmin(aic, axis=1)
    # row k of L^-1 (zero beyond k) solves L_k' v = e_k on the leading block: one
    # triangular solve per row (quicker than the batched inverse of every L)
    out = np.zeros((channels, orders))
    for i, k in enumerate(best.tolist()):
        unit = np.zeros(k + 1)
        unit[k] = pivot[i, k]
        row, info = _trtrs(factor[i, : k + 1, : k + 1], unit, lower=1, trans=1)
        if info != 0 or not np.isfinite(row).all():
            return _levinson(r, n)
        # the filter reversed: coefficient l of order k is L^-1[k, k - l] L_kk
        out[i, : k + 1] = row[::-1]
    return out, aic[np.arange(channels), best]


def _levinson(r: NDArray[np.float64], n: int) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
    """:func:`_levinson_aic` by Levinson-Durbin in plain floats (reflections kept inside 1)."""
    channels, orders = r.shape
    best = np.zeros((channels, orders))
    aics = np.zeros(channels)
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
