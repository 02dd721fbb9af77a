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

The shape's fit is in :mod:`.shape`. :func:`local_noise_many` judges many
residuals (a sweep's windows) together, each as alone: their bands are
stacked as rows padded to the longest, so each step below is one call for
all of them (the products with a band's table of turns one per band
length). As alone to rounding: BLAS may round a row's products differently
with other rows beside it (by about 1e-16 of the row's scale).
"""

from __future__ import annotations

import math
from collections import defaultdict
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field

import numpy as np
import scipy.fft
from numpy.typing import NDArray

from .shape import MAX_ORDER, log_sines, shape_at, shape_eval, shape_fit

__all__ = [
    "LocalNoise",
    "NoiseRequest",
    "local_noise",
    "local_noise_many",
    "noise_band_hz",
    "phasor_covariance",
    "weights_gram",
]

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


@dataclass(frozen=True)
class NoiseRequest:
    """One residual to judge: the arguments of :func:`local_noise`, for :func:`local_noise_many`."""

    residual: NDArray[np.float64]
    kept: Callable[[int], NDArray[np.float64]]
    columns: int
    frequencies_hz: Sequence[float]
    fs: float
    bins: int
    quiet: NDArray[np.bool_]
    finite_fraction: float = 1.0
    ar: NDArray[np.float64] | None = None
    memory: NDArray[np.float64] | None = None
    band_hz: float | None = None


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
    request = NoiseRequest(
        residual,
        kept,
        columns,
        frequencies_hz,
        fs,
        bins,
        quiet,
        finite_fraction,
        ar,
        memory,
        band_hz,
    )
    return local_noise_many([request])[0]


def local_noise_many(requests: Sequence[NoiseRequest]) -> list[list[LocalNoise]]:
    """Judge many residuals (a sweep's windows) at once: :func:`local_noise` of each.

    Each residual is judged on its own, as alone (to rounding: BLAS may
    round a row's products differently beside other rows); the windows with
    the same live channels and frequencies, and bands within half an octave,
    are computed together, as rows of one array padded to the longest band
    (one call of each numerical step instead of one per window; the
    products with a band's table of turns once per band length).
    """
    out: list[list[LocalNoise] | None] = [None] * len(requests)
    groups: dict[tuple[int, int, int], list[tuple[int, _Job]]] = defaultdict(list)
    for i, request in enumerate(requests):
        job = _prepare(request)
        if isinstance(job, list):
            out[i] = job
        else:
            # bands within half an octave of each other: padding wastes at most 41 %
            bucket = int(2.0 * math.log2(job.spec.shape[1]))
            groups[(job.live.size, len(job.freqs), bucket)].append((i, job))
    for members in groups.values():
        for (i, _), result in zip(members, _judge([job for _, job in members]), strict=True):
            out[i] = result
    return out  # type: ignore[return-value]


@dataclass
class _Job:
    """A residual's spectrum on its band, and what judging it needs."""

    spec: NDArray[np.complex128]  # (live, bins)
    power: NDArray[np.float64]  # (live, bins): corrected periodogram
    keep: NDArray[np.float64]  # (bins,)
    ok: NDArray[np.bool_]  # (bins,)
    count: int
    m: int
    order_max: int
    reuse: bool
    request: NoiseRequest
    live: NDArray[np.intp]
    freqs: list[float] = field(default_factory=list)


def _prepare(q: NoiseRequest) -> _Job | list[LocalNoise]:
    """Take a residual's spectrum on its band; a residual with no spectrum is judged here."""
    channels, n = q.residual.shape
    live = np.flatnonzero(~q.quiet)
    freqs = [float(f) for f in q.frequencies_hz]
    if live.size == 0:
        zero = np.zeros((channels, channels), complex)
        return [LocalNoise(f, zero, math.inf) for f in freqs]
    if n < 16:
        return _white(q.residual, live, q.columns, q.finite_fraction, freqs)
    m = scipy.fft.prev_fast_len(n, real=True)
    # (the rows taken by index are a copy: the transform may work in it, a third quicker)
    spec = scipy.fft.rfft(q.residual[live, n - m :], axis=1, overwrite_x=True)
    keep = np.maximum(q.kept(m), 1e-12)
    ok = keep > 0.5
    ok[0] = False
    ok[m // 2 :] = False
    if q.band_hz is not None:
        top = _band_bins(q.band_hz * m / q.fs, ok.size)
        spec, keep, ok = spec[:, :top], keep[:top], ok[:top]
    count = int(np.count_nonzero(ok))
    if count < 4:  # too few bins: the residual's variance (white)
        return _white(q.residual, live, q.columns, q.finite_fraction, freqs)
    power = np.square(spec.real, dtype=np.float64)  # (live, bins): the corrected periodogram
    power += np.square(spec.imag, dtype=np.float64)
    power /= m * keep
    # too few bins to fit a shape to (a short step): flat
    order_max = min(MAX_ORDER, n // 10) if count >= MIN_SHAPE_BINS else 0
    ar = q.ar
    reuse = bool(order_max and ar is not None and ar.shape[0] == live.size and ar.shape[1])
    return _Job(spec, power, keep, ok, count, m, order_max, reuse, q, live, freqs)


def _padded(parts: list[NDArray], width: int, fill) -> NDArray:
    """Stack arrays along a new first axis, their last axis padded to ``width`` with ``fill``."""
    out = np.full((len(parts), *parts[0].shape[:-1], width), fill, dtype=parts[0].dtype)
    for i, part in enumerate(parts):
        out[i, ..., : part.shape[-1]] = part
    return out


def _judge(jobs: list[_Job]) -> list[list[LocalNoise]]:
    """Judge jobs with the same live channels and frequencies together.

    The shape, then the lines above it (relative to the shape, so that a
    steep spectrum is not taken for lines), then the shape without them.
    Each job's band is padded to the longest with bins that are not valid.
    """
    count, live = len(jobs), jobs[0].live.size
    lengths = np.array([j.spec.shape[1] for j in jobs])
    bins = int(lengths.max())
    power = _padded([j.power for j in jobs], bins, 1.0)  # (jobs, live, bins)
    ok = _padded([j.ok for j in jobs], bins, False)
    counts = np.array([j.count for j in jobs])
    orders = np.array([j.order_max for j in jobs])
    shape = np.ones_like(power)
    filters: list[NDArray[np.float64] | None] = [None] * count
    memory: list[NDArray[np.float64]] = [np.zeros(0)] * count
    models: list[tuple | None] = [None] * count

    def store(which: list[int], values: NDArray[np.float64]) -> None:
        nonlocal shape
        if len(which) == count:  # every job's: the array itself, not a copy into it
            shape = values.reshape(count, live, bins)
        else:
            shape[which] = values.reshape(len(which), live, bins)

    def fit(which: list[int], valid: NDArray[np.bool_]) -> None:
        chosen = slice(None) if len(which) == count else which  # all: a view, not a copy
        rows = power[chosen].reshape(-1, bins)
        sizes = np.repeat(lengths[chosen], live)
        f, d, grid = shape_fit(
            rows, np.repeat(valid[chosen], live, axis=0), np.repeat(orders[chosen], live), sizes
        )
        store(which, shape_eval(f, d, sizes, bins))
        for k, i in enumerate(which):
            part = slice(k * live, (k + 1) * live)
            filters[i], memory[i] = f[part], d[part]
            models[i] = (grid[0][:, part], grid[1][:, part], grid[2][:, part])

    reuse = [i for i, j in enumerate(jobs) if j.reuse]
    fresh = [i for i, j in enumerate(jobs) if j.order_max and not j.reuse]
    if reuse:
        # another window's shape, to find this one's lines
        taps = max(jobs[i].request.ar.shape[1] for i in reuse)
        a = np.zeros((len(reuse), live, taps))
        d = np.zeros((len(reuse), live))
        for k, i in enumerate(reuse):
            q = jobs[i].request
            a[k, :, : q.ar.shape[1]] = q.ar
            if q.memory is not None and q.memory.size == live:
                d[k] = q.memory
        sizes = np.repeat(lengths[reuse], live)
        store(reuse, shape_eval(a.reshape(-1, taps), d.reshape(-1), sizes, bins))
    if fresh:
        fit(fresh, ok)
    ratio = power / shape
    level = np.stack([_median_level(ratio[i], ok[i], j.count) for i, j in enumerate(jobs)])
    bound = level * np.log(10.0 * np.maximum(counts, 1))[:, None, None]
    clean = ok & np.all(ratio <= bound, axis=1)
    k_f = np.array([j.freqs[0] * j.m / j.request.fs for j in jobs])
    clean &= _not_skirts(ratio, clean, k_f, level)
    fewer = np.count_nonzero(clean, axis=1) < counts
    # the shape without the lines, fitted to this residual (on the band's bins: one
    # product of the filters with the table costs less than reading them at the
    # levels' bins one by one)
    again = [i for i, j in enumerate(jobs) if j.reuse or (fewer[i] and j.order_max)]
    if again:
        fit(again, clean)
    out: list[list[LocalNoise]] = [[] for _ in jobs]
    widths = [min(j.request.bins, int(np.count_nonzero(clean[i]))) for i, j in enumerate(jobs)]
    for width in set(widths):
        which = [i for i in range(count) if widths[i] == width]
        results = _levels(
            [jobs[i] for i in which],
            shape[which],
            clean[which],
            width,
            [filters[i] for i in which],
            [memory[i] for i in which],
            [models[i] for i in which],
        )
        for i, result in zip(which, results, strict=True):
            out[i] = result
    return out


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


def _levels(jobs, shape, ok, width, filters, memory, models) -> list[list[LocalNoise]]:
    """Give the level at each frequency from the nearest ``width`` valid whitened bins.

    For jobs of the same live channels, frequencies and width: at the first
    frequency the full cross-spectral matrix and the colour near it; at the
    others only the diagonal. ``shape`` (jobs, live, bins): the spectrum's
    shape (up to a scale); ``ok`` (jobs, bins): the valid bins (each job's
    band padded to the longest).
    A job's ``filters`` None: the spectrum is taken as flat (no colour
    kept). ``memory``: the shape's long memory per channel, whose
    uncertainty lowers the level's degrees of freedom at f
    (:func:`_memory_variance`), and so does the spread of the levels that
    ``models`` (the long memories tried, with their Akaike weights:
    :func:`.shape.shape_fit`) would give (:func:`_model_spread`).
    """
    count, live, bins = shape.shape
    lengths = np.array([j.spec.shape[1] for j in jobs])  # each band's own bins
    first = []
    for i, job in enumerate(jobs):
        valid = np.flatnonzero(ok[i])
        df = job.request.fs / job.m
        freqs = np.asarray(job.freqs)
        if valid.size > width:
            # the nearest, ties to the lower bin: a window of consecutive valid bins
            # moves up while its top neighbour is nearer f than its bottom bin
            outer = valid[: valid.size - width] + valid[width:]  # the windows' outer pairs' sums
            firsts = np.searchsorted(outer, 2.0 * freqs / df)
        else:
            firsts = np.zeros(freqs.size, dtype=np.intp)
        first.append(valid[firsts[:, None] + np.arange(width)])
    at = np.stack(first)  # (jobs, frequencies, width)
    m = np.array([j.m for j in jobs], dtype=float)
    df = np.array([j.request.fs for j in jobs]) / m
    freqs = np.array([j.freqs for j in jobs])  # (jobs, frequencies)
    keep = _padded([j.keep for j in jobs], bins, 1.0)
    jj, ll = np.arange(count)[:, None, None, None], np.arange(live)[None, :, None, None]
    keep_at = np.take_along_axis(keep, at.reshape(count, -1), 1).reshape(at.shape)
    weight = 1.0 / (shape[jj, ll, at[:, None]] * keep_at[:, None])  # whitened, depletion undone
    spec_at = np.stack([j.spec[:, at[i]] for i, j in enumerate(jobs)])  # (jobs, live, nf, width)
    near_f = spec_at[:, :, 0]
    power_at = spec_at.real**2 + spec_at.imag**2
    levels = np.einsum("jlfw,jlfw->jlf", power_at, weight) / (m * width)[:, None, None]
    # back to the residual's colour at f (the shape is smooth: read between the bins, in log)
    k = freqs / df[:, None]
    lo = np.minimum(np.maximum(np.floor(k), 0), (lengths - 2)[:, None]).astype(np.intp)
    frac = np.minimum(np.maximum(k - lo, 0.0), 1.0)
    j2, l2 = np.arange(count)[:, None, None], np.arange(live)[None, :, None]
    log_lo = np.log(np.maximum(shape[j2, l2, lo[:, None]], 1e-300))
    log_hi = np.log(np.maximum(shape[j2, l2, lo[:, None] + 1], 1e-300))
    gain2 = np.exp(log_lo * (1.0 - frac[:, None]) + log_hi * frac[:, None])  # (jobs, live, nf)
    # each bin holds 2 dof, less what the fit took; at f, the shape's own
    # uncertainty and a long memory's spread the level too (the harmonics, for
    # the distortion test, keep the bins' count); at most the residual's
    var_log = np.repeat((1.0 / keep_at.sum(axis=2))[:, None, :], live, axis=1)
    with_models = [i for i in range(count) if models[i] is not None]
    if with_models:
        # every job's (the usual case): views, not copies
        spread = slice(None) if len(with_models) == count else with_models
        chosen = (gain2 * levels)[spread, :, 0]  # (jobs, live)
        var_log[spread, :, 0] += _model_spread(
            [models[i] for i in with_models],
            power_at[spread, :, 0],
            keep_at[spread, 0],
            at[spread, 0],
            lo[spread, 0],
            frac[spread, 0],
            m[spread],
            lengths[spread],
            chosen,
        )
        extra = _memory_variance(
            keep[spread], ok[spread], at[spread, 0], lo[spread, 0], frac[spread, 0], lengths[spread]
        )
        var_log[spread, :, 0] += extra[:, None] * (np.stack([memory[i] for i in with_models]) > 0.0)
    residual_dof = np.array([float(j.request.residual.shape[1] - j.request.columns) for j in jobs])
    dof_c = np.minimum(2.0 / var_log, residual_dof[:, None, None])  # (jobs, live, frequencies)
    infl = np.where(dof_c > 4.0, dof_c / np.maximum(dof_c - 2.0, 1e-12), 2.0)
    dofs = dof_c.min(axis=1)
    fraction = np.array([max(j.request.finite_fraction, 1e-12) for j in jobs])
    variance = gain2 * levels / fraction[:, None, None] * infl  # (jobs, live, frequencies)
    cross = _cross(at[:, 0], df, freqs[:, 0], near_f, weight[:, :, 0], variance[:, :, 0])
    return [
        _records(jobs[i], shape[i], variance[i], cross[i], dofs[i], gain2[i], filters[i], memory[i])
        for i in range(count)
    ]


def _cross(at, df, f, near_f, weight, variance) -> NDArray[np.complex128]:
    """Give each job's cross-spectral matrix at f (jobs, live, live) from its levels and coherence.

    The cross terms' phase turns across a wide band (a lag between
    channels, the plant's phase on the command's noise): the coherence comes
    from the CROSS_BINS bins nearest f (among the level's bins ``at``, (jobs,
    width), their whitened spectra ``near_f`` times ``sqrt(weight)``, (jobs,
    live, width)), the levels (``variance``, (jobs, live)) from all.
    """
    pick = np.argsort(np.abs(at * df[:, None] - f[:, None]), axis=1, kind="stable")[:, :CROSS_BINS]
    take = pick[:, None, :]
    z = np.take_along_axis(near_f, take, 2) * np.sqrt(np.take_along_axis(weight, take, 2))
    gram = z @ np.conj(np.swapaxes(z, 1, 2))  # (jobs, live, live)
    d = np.sqrt(np.maximum(np.diagonal(gram, axis1=1, axis2=2).real, 1e-300))
    coherence = gram / (d[:, :, None] * d[:, None, :])
    live = np.arange(gram.shape[1])
    coherence[:, live, live] = 1.0
    root = np.sqrt(variance)
    return coherence * (root[:, :, None] * root[:, None, :])


def _records(job, shape, variance, cross, dofs, gain2, filters, memory):
    """One job's LocalNoise at each of its frequencies (see :func:`_levels`).

    ``variance`` (live, frequencies): the levels; ``cross`` (live, live):
    the cross-spectral matrix at f (:func:`_cross`).
    """
    channels = job.request.residual.shape[0]
    live = job.live
    df = job.request.fs / job.m
    bins = job.spec.shape[1]
    out = []
    memory_out = memory if filters is not None else np.zeros(0)
    for j, (f, dof) in enumerate(zip(job.freqs, dofs.tolist(), strict=True)):
        matrix = np.zeros((channels, channels), dtype=complex)
        if j == 0 and live.size > 1:
            matrix[live[:, None], live] = cross
        else:
            matrix[live, live] = variance[:, j]
        if j or filters is None:
            ar_out = filters if filters is not None else _NO_AR
            out.append(LocalNoise(f, matrix, dof, ar=ar_out, memory=memory_out))
            continue
        # the shape near f, relative to f (for tests of tones near f: transient.py)
        kk = int(round(f / df))
        near = np.arange(max(kk - COLOUR_BINS, 1), min(kk + COLOUR_BINS, bins - 1) + 1)
        colour = np.ones((channels, near.size))
        colour[live] = shape[:, near] / gain2[:, :1]
        out.append(LocalNoise(f, matrix, dof, near * df, colour, filters, memory_out))
    return out


def _model_spread(
    models, power_at, keep_at, at, lo, frac, m, lengths, chosen
) -> NDArray[np.float64]:
    """Give the Akaike-weighted mean square of the log of the shapes' levels about the chosen.

    Which long memory is right is itself uncertain (Burnham and Anderson,
    2002, sec. 4.3: the unconditional variance of a model-averaged
    estimate): where the shapes with and without a long memory fit about
    as well but read different levels at f (1/f noise at a low f on a short
    step), the level is less certain than any one of them says. For jobs
    (the first axis) at their first frequency: ``power_at`` (jobs, live,
    width) at the bins ``at`` (jobs, width), ``keep_at`` there, the
    frequency's bin ``lo + frac``, ``chosen`` the chosen shape's levels
    (jobs, live), ``lengths`` each job's band bins. Returns (jobs, live).
    """
    taps = max(grid[0].shape[-1] for grid in models)
    filters = np.zeros((len(models), *models[0][0].shape[:2], taps))
    for k, grid in enumerate(models):
        filters[k, ..., : grid[0].shape[-1]] = grid[0]
    memory = np.stack([grid[1] for grid in models])  # (jobs, grid, live)
    weights = np.stack([grid[2] for grid in models])
    width = at.shape[1]
    points = np.concatenate([at, lo[:, None], lo[:, None] + 1], axis=1)  # every shape at once
    shapes = shape_at(filters, memory, lengths, points)  # (jobs, grid, live, points)
    # a residual of exact zeros (a forged or constant recording) gives 0/0 here: no spread
    with np.errstate(divide="ignore", invalid="ignore", over="ignore"):
        whitened = power_at[:, None] / (shapes[..., :width] * keep_at[:, None, None])
        level = whitened.sum(axis=3) / (m * width)[:, None, None]
        logs = np.log(np.maximum(shapes[..., width:], 1e-300))
        f = frac[:, None, None]
        level = level * np.exp(logs[..., 0] * (1.0 - f) + logs[..., 1] * f)
        spread = np.einsum("jgc,jgc->jc", weights, np.log(level / chosen[:, None]) ** 2)
    return np.where(np.isfinite(spread), spread, 0.0)


def _memory_variance(keep, ok, at, lo, frac, lengths) -> NDArray[np.float64]:
    """Give the variance a long memory's estimate adds to the log of the level at f, per job.

    The level is the shape at f times the whitened mean over the bins ``at``
    (jobs, width): an error ``e`` in ``d`` moves its log by ``2 e`` times
    the mean of ``log |2 sin|`` over those bins less its value at f (bin
    ``lo + frac``). ``e``'s variance is the inverse of ``d``'s Fisher
    information in the Whittle likelihood of the valid bins ``ok`` (each of
    weight ``keep``): ``1 / sum keep (2 log |2 sin| - its mean)^2``.
    ``lengths``: each job's band bins (the rest is padding).
    """
    lg = log_sines(lengths, keep.shape[1])
    w = np.where(ok, keep, 0.0)
    x = 2.0 * lg
    xm = np.einsum("jb,jb->j", w, x) / w.sum(axis=1)
    info = np.einsum("jb,jb->j", w, (x - xm[:, None]) ** 2)
    rows = np.arange(lg.shape[0])
    upper = np.minimum(lo + 1, lengths - 1)
    at_f = lg[rows, lo] * (1.0 - frac) + lg[rows, upper] * frac
    lever = 2.0 * (np.take_along_axis(lg, at, 1).mean(axis=1) - at_f)
    return lever**2 / np.maximum(info, 1e-300)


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
    ratio: NDArray[np.float64], ok: NDArray[np.bool_], k_f: NDArray[np.float64], level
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

    For jobs together: ``ratio`` (jobs, channels, bins), ``ok`` (jobs,
    bins), ``k_f`` (jobs,), ``level`` (jobs, channels, 1); each job's valid
    bins are taken in order, as a row padded with zeros (the ends of a run
    are padded with 0 either way). Returns (jobs, bins).
    """
    from scipy.ndimage import maximum_filter1d, uniform_filter1d

    jobs, _, bins = ratio.shape
    out = np.ones((jobs, bins), dtype=bool)
    width = 2 * SKIRT_RUN + 1
    sizes = np.count_nonzero(ok, axis=1)
    judged = (sizes >= 4 * width) & (np.isfinite(level) & (level > 0)).all(axis=(1, 2))
    if not judged.any():
        return out  # too few bins, or a residual at rounding level (or below): nothing to judge
    size = int(sizes.max())
    valid = np.zeros((jobs, size), dtype=np.intp)  # each job's valid bins, padded with bin 0
    for i in range(jobs):
        valid[i, : sizes[i]] = np.flatnonzero(ok[i])
    inside = np.arange(size)[None, :] < sizes[:, None]
    level = np.where(judged[:, None, None], level, 1.0)
    p = np.where(inside[:, None], np.take_along_axis(ratio, valid[:, None, :], 2) / level, 0.0)
    # centred means of `width` bins (the ends padded with 0), by running sums
    run = uniform_filter1d(p, width, axis=2, mode="constant", cval=0.0)
    hot = np.any(run > SKIRT_BOUND, axis=1) & inside & judged[:, None]
    if not hot.any():
        return out
    # the skirt: every bin within SKIRT_RUN of a hot one
    skirt = maximum_filter1d(hot, width, axis=1, mode="constant", cval=False) & inside
    # each run of skirt bins (the rows kept apart by a 0 at either end), kept whole if near f
    edge = np.zeros((jobs, size + 2), dtype=np.int8)
    edge[:, 1:-1] = skirt
    step = np.diff(edge.reshape(-1))
    a, b = np.flatnonzero(step == 1) + 1, np.flatnonzero(step == -1)  # first and last bins
    row, first, last = a // (size + 2), a % (size + 2) - 1, b % (size + 2) - 1
    near = (valid[row, first] - SKIRT_GUARD <= k_f[row]) & (
        k_f[row] <= valid[row, last] + SKIRT_GUARD
    )
    starts = np.zeros(edge.size, dtype=np.intp)
    starts[a] = 1
    run_of = (np.cumsum(starts) - 1).reshape(jobs, size + 2)[:, 1:-1]  # the run each bin is in
    drop = skirt & ~near[np.maximum(run_of, 0)]
    jj, ii = np.nonzero(drop)
    out[jj, valid[jj, ii]] = False
    return out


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
