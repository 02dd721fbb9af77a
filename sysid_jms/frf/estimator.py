"""The stepped-sine FRF estimator: least-squares phasors, steady-state window, uncertainty.

For each step the command and outputs are regressed, over a window, on a
polynomial drift (cubic by default) and the harmonics 1..H of the step's known
frequency (exact for any number of periods, whole or not). FRF = output
phasor / command phasor.

The window: the planned measurement window (after the protocol's settling
time, which the nominal model's slowest decay sets) is cut into segments of
whole periods, and the FRF is estimated from each segment
boundary to the end of the step. Estimates from nested windows differ only by
noise (of known variance, the difference of their variances) when the early
part is steady, so a start is accepted when its estimate agrees, by a
chi-square test, with the estimate from every later start up to the last third
of the step. This sees a decaying transient by the bias it puts into the
estimate, even when it is far below the noise in any one segment. The earliest
accepted start (plus one segment of margin) opens the window. A step whose last
third disagrees with its last sixth is flagged ``unsettled``.

The uncertainty: sigma = sqrt(E|H_hat - H|^2) from the least-squares
covariance, with the noise level taken from the Hann-windowed spectrum of the
residual over the last third of the step, in the bins nearest the excitation
frequency (harmonic bins excluded), so coloured noise is judged where it
matters; drift and harmonics are in the regression and do not leak into it.
On white noise sigma approaches the Cramer-Rao bound 2 sigma_n / sqrt(N |U|^2).

Speed: the data-independent part of a step's analysis (basis, inverse normal
equations of each tested window, noise bins) is a plan, cached per window
length, sample rate, frequency and settings, so a protocol's later sweeps
reuse it. :func:`estimate_steps` takes a sweep's steps at once: their plans
are built together, and the small computations after the fits are made for
all the steps together, as each numpy call costs about as much as the
arithmetic of a small step.
"""

from __future__ import annotations

import functools
import math
import threading
from collections import OrderedDict
from collections.abc import Iterable, Mapping, Sequence
from dataclasses import dataclass, field

import numpy as np
import scipy.fft
import scipy.stats
from numpy.typing import NDArray

__all__ = [
    "EstimatorSettings",
    "StepEstimate",
    "clear_plans",
    "estimate_step",
    "estimate_steps",
    "prepare_plans",
]


@dataclass(frozen=True)
class EstimatorSettings:
    """Settings of the FRF estimator.

    Attributes
    ----------
    harmonics : int
        Highest harmonic in the regression (THD uses 2..min(5, harmonics)).
    drift_order : int
        Order of the polynomial drift in the regression: 1 for DC and a linear
        drift; 3 (default) also takes a drift's curvature, which least squares
        over a rectangular window would otherwise leak into the fundamental of
        long, low-frequency steps.
    segment_min_s : float
        Minimum duration of a steady-state test segment [s] (at least 1 period).
    max_segments, min_segments : int
        Number of test segments per step; with fewer than ``min_segments`` the
        whole planned window is used without testing.
    noise_bins : int
        Spectral bins of the residual, nearest the excitation frequency, that
        estimate the noise level.
    false_alarm : float
        False-alarm probability of each steady-state test.
    slack_threshold_n : float
        Tension below this [N] flags ``slack``.
    """

    harmonics: int = 5
    drift_order: int = 3
    segment_min_s: float = 0.1
    max_segments: int = 16
    min_segments: int = 4
    noise_bins: int = 1024
    false_alarm: float = 0.01
    slack_threshold_n: float = 0.5

    def __post_init__(self) -> None:
        if not (1 <= self.harmonics <= 20 and self.min_segments >= 2 and self.noise_bins >= 8):
            raise ValueError(
                "EstimatorSettings: harmonics 1..20, min_segments >= 2, noise_bins >= 8"
            )
        if self.drift_order not in (1, 2, 3):
            raise ValueError("EstimatorSettings: drift_order 1, 2 or 3")
        if not (self.max_segments >= self.min_segments and 0 < self.false_alarm < 0.5):
            raise ValueError(
                "EstimatorSettings: max_segments >= min_segments, 0 < false_alarm < 0.5"
            )


@dataclass(frozen=True)
class StepEstimate:
    """FRF estimates of one step, for each output.

    Attributes
    ----------
    frequency_hz : float
    values : dict
        Output name -> complex FRF estimate.
    sigma : dict
        Output name -> standard deviation of the complex estimate.
    snr_db, thd_pct : dict
        Output name -> 20 log10(|H| / sigma), and THD of harmonics 2-5 [%].
    n_used : int
        Samples in the window.
    window_start_s, window_stop_s : float
        The window used [s].
    flags : tuple of str
    """

    frequency_hz: float
    values: dict[str, complex]
    sigma: dict[str, float]
    snr_db: dict[str, float]
    thd_pct: dict[str, float]
    n_used: int
    window_start_s: float
    window_stop_s: float
    flags: tuple[str, ...] = field(default_factory=tuple)


def _unit_phasors(n: int, omega_dt: float, harmonics: int = 1) -> NDArray[np.complex128]:
    """``exp(1j * h * omega_dt * k)`` for ``h = 1 .. harmonics`` (rows), ``k = 0 .. n-1``.

    A block of about sqrt(n) samples is rotated once per block: 2 sqrt(n)
    complex exponentials per row and one product instead of n exponentials
    (the costliest part of a phasor estimate), with the same rounding.
    """
    m = max(1, math.isqrt(n))
    h = omega_dt * np.arange(1, harmonics + 1)
    inner = np.exp(1j * np.multiply.outer(h, np.arange(m)))
    outer = np.exp(1j * np.multiply.outer(h * m, np.arange(-(-n // m))))
    return (outer[:, :, None] * inner[:, None, :]).reshape(harmonics, -1)[:, :n]


def _basis(
    tau: NDArray[np.float64],
    span: float,
    omega: float,
    harmonics: int,
    drift_order: int,
    dt: float | None,
    grid: NDArray[np.intp] | None = None,
) -> NDArray[np.float64]:
    """Regression basis (rows, samples): the drift polynomial, then each harmonic's cos, sin.

    ``tau`` are the sample times from the window's start, ``span`` the
    window's length; the drift rows are the powers 0..``drift_order`` of
    ``d = tau / span - 1/2``, which runs from -1/2 to 1/2. On a uniform grid of
    interval ``dt`` (samples at ``grid``, all of them when None) the phasors
    come from :func:`_unit_phasors`.
    """
    if dt is None:
        z = np.exp(1j * np.multiply.outer(omega * np.arange(1, harmonics + 1), tau))
    elif grid is None:
        z = _unit_phasors(tau.size, omega * dt, harmonics)
    else:
        z = _unit_phasors(int(grid[-1]) + 1, omega * dt, harmonics)[:, grid]
    xt = np.empty((drift_order + 1 + 2 * harmonics, tau.size))
    return _fill_basis(xt, tau / span - 0.5, z)


def _fill_basis(
    xt: NDArray[np.float64], d: NDArray[np.float64], z: NDArray[np.complex128]
) -> NDArray[np.float64]:
    """Write the basis rows into ``xt``: the powers of ``d``, then cos, sin of each row of ``z``."""
    p = xt.shape[0] - 2 * z.shape[0]
    xt[0] = 1.0
    xt[1] = d
    for j in range(2, p):
        np.multiply(xt[j - 1], xt[1], out=xt[j])
    xt[p::2] = z.real
    xt[p + 1 :: 2] = z.imag
    return xt


@functools.lru_cache(maxsize=16)
def _shift_layout(harmonics: int, drift_order: int):
    """Flat positions in M of its entries: rotation blocks, then the drift's binomials."""
    p = drift_order + 1
    c = p + 2 * harmonics
    i = p + 2 * np.arange(harmonics)
    pairs = [(j, k) for j in range(p) for k in range(j + 1)]
    flat = np.concatenate(
        [i * c + i, i * c + i + 1, (i + 1) * c + i, (i + 1) * c + i + 1]
        + [np.array([j * c + k for j, k in pairs])]
    )
    powers = np.array([j - k for j, k in pairs], dtype=float)
    binomials = np.array([math.comb(j, k) for j, k in pairs], dtype=float)
    return c, flat, powers, binomials


def _shifts(tau0, span, omega, harmonics: int, drift_order: int) -> NDArray[np.float64]:
    """M (one per start) with basis(tau0 + tau) = M @ basis(tau) for every tau.

    Each harmonic's cos/sin pair turns by its phase at ``tau0``; the drift
    power ``(d + a)^j``, with ``a = tau0 / span``, is the binomial sum of the
    lower powers. ``span`` and ``omega`` are the window's, per start or one
    for all.
    """
    c, flat, powers, binomials = _shift_layout(harmonics, drift_order)
    phase = np.multiply.outer(np.asarray(tau0 * omega), np.arange(1, harmonics + 1))
    turn = np.exp(1j * phase)
    cos, sin = turn.real, turn.imag
    drift = binomials * np.power.outer(np.asarray(tau0 / span), powers)
    m = np.zeros((tau0.size, c * c))
    m[:, flat] = np.concatenate([cos, -sin, sin, cos, drift], axis=1)
    return m.reshape(tau0.size, c, c)


def _phasors(coef: NDArray[np.float64], drift_order: int) -> NDArray[np.complex128]:
    """(..., harmonics, channels): y = Re[(a - j b) e^{j w t}] for a cos + b sin."""
    p = drift_order + 1
    return coef[..., p::2, :] - 1j * coef[..., p + 1 :: 2, :]


def _command_power(coef: NDArray[np.float64], drift_order: int) -> float:
    """Power of the command's fundamental (channel 0) in a fit's coefficients."""
    return 0.5 * abs(complex(_phasors(coef, drift_order)[0, 0])) ** 2


def _var_factor(inv: NDArray[np.float64], drift_order: int) -> NDArray[np.float64]:
    """``(X X')^-1 [cos1, cos1] + [sin1, sin1]``: the fundamental's variance per noise variance."""
    p = drift_order + 1
    return inv[..., p, p] + inv[..., p + 1, p + 1]


@functools.lru_cache(maxsize=256)
def _chi2_isf(level: float, dof: int) -> float:
    return float(scipy.stats.chi2.isf(level, dof))


@functools.lru_cache(maxsize=256)
def _f_isf(level: float, dfn: int, dfd: int) -> float:
    return float(scipy.stats.f.isf(level, dfn, dfd))


def _nearest_run(offset: NDArray[np.float64], k: int) -> int:
    """Start of the ``k`` consecutive entries of sorted ``offset`` nearest zero.

    Of runs equally near (as when zero falls on a bin or midway), the first:
    a tie is judged to within 1e-9, so rounding does not decide it.
    """
    if k >= offset.size:
        return 0
    reach = np.maximum(-offset[: offset.size - k + 1], offset[k - 1 :])
    best = float(reach.min())
    return int(np.argmax(reach <= best + 1e-9 * max(abs(best), 1e-300)))


def _gram(a: NDArray[np.float64]) -> NDArray[np.float64]:
    """Return ``a @ a.T``, computed as a general product of two arrays.

    numpy hands ``a @ a.T`` to BLAS's symmetric product (syrk), which for these
    shapes (few rows, many columns) takes two to three times as long.
    """
    return a @ a.copy().T


def _inverse_cholesky3(gram: NDArray[np.float64]) -> NDArray[np.float64]:
    """``L^-1`` of a 3 x 3 symmetric positive definite matrix, ``gram = L L'``."""
    (a, b, c), (_, d, e), (_, _, f) = gram.tolist()
    l11 = math.sqrt(a)
    l21, l31 = b / l11, c / l11
    l22 = math.sqrt(d - l21 * l21)
    l32 = (e - l31 * l21) / l22
    l33 = math.sqrt(f - l31 * l31 - l32 * l32)
    return np.array(
        [
            [1.0 / l11, 0.0, 0.0],
            [-l21 / (l11 * l22), 1.0 / l22, 0.0],
            [(l21 * l32 - l22 * l31) / (l11 * l22 * l33), -l32 / (l22 * l33), 1.0 / l33],
        ]
    )


def _orthonormal_quadratic(offset: NDArray[np.float64]) -> NDArray[np.float64]:
    """Rows spanning 1, x, x^2 over sorted ``offset``, orthonormal (x scaled onto [-1, 1]).

    The rows are ``L^-1 [1, x, x^2]``, L the Cholesky factor of their Gram
    matrix (well conditioned on [-1, 1]); the last column holds their values at
    x = 0, ``L^-1 [1, 0, 0]``.
    """
    x = offset / max(-float(offset[0]), float(offset[-1]), 1e-300)
    basis = np.empty((3, x.size + 1))
    basis[0], basis[1, :-1] = 1.0, x
    basis[1, -1] = 0.0
    np.multiply(basis[1], basis[1], out=basis[2])
    return _inverse_cholesky3(_gram(basis[:, :-1])) @ basis


@dataclass(frozen=True)
class _Band:
    """The spectral bins, near the excitation, that judge the noise of a residual.

    The last ``n`` samples of a residual (``n`` a fast FFT length) are
    transformed; a periodic Hann window is applied in frequency, where it is
    three taps, over the contiguous bins ``lo .. hi``, and the ``bins``
    nearest f among them (harmonics, and the bins near DC, left out) are read.
    ``offset`` holds their distance from f [Hz], increasing. The bins are read
    as products with ``weights`` (one column per statistic, zero off the
    bins): their mean; then, with 64 bins or more, the sums over every other
    bin of the power times 1, x and x^2 (x the offset, scaled onto [-1, 1]),
    which ``linv`` (the inverse Cholesky factor of their Gram matrix) turns
    into projections onto orthonormal 1, x, x^2, for the F test of a curved
    spectrum at level ``f_critical``.
    """

    n: int
    bins: NDArray[np.intp] | None  # None: too few bins, the residual's variance is used
    offset: NDArray[np.float64] | None = None
    lo: int = 0
    hi: int = 0
    weights: NDArray[np.float64] | None = None  # (1 or 4, hi - lo + 1)
    linv: NDArray[np.float64] | None = None  # (3, 3), lower triangular
    f_critical: float = math.inf

    @property
    def window_power(self) -> float:
        """Sum of the squared periodic Hann window."""
        return 0.375 * self.n


@functools.lru_cache(maxsize=128)
def _band(n: int, f: float, fs: float, harmonics: int, noise_bins: int) -> _Band:
    """Choose the noise bins for a residual of ``n`` samples or more (see :class:`_Band`)."""
    n = scipy.fft.prev_fast_len(n, real=True)
    df = fs / n
    # candidate bins: a contiguous band around f, wide enough for the exclusions
    centre = int(round(f / df))
    reach = noise_bins + 8 * harmonics
    lo, hi = max(3, centre - reach), min(n // 2 - 1, centre + reach)
    if hi - lo < 16:
        return _Band(n, None)
    # Away from both ends the nearest bins lie within half as many on either side
    # (plus the harmonics' 7 bins each): only those are candidates, the same choice.
    half = noise_bins // 2 + 16 * harmonics + 2
    if centre - half > lo and centre + half < hi:
        lo, hi = centre - half, centre + half
    freqs, first = np.arange(lo, hi + 1) * df, lo
    # a bin is near some harmonic 1..2H when it is near the nearest one; the guard
    # covers the spread of the window and of the fitted terms (a bin exactly at the
    # guard's edge, as on whole-period grids, counts as inside, whatever the rate's
    # last digits)
    nearest = np.minimum(np.maximum(np.rint(freqs / f), 1.0), 2.0 * harmonics) * f
    idx = np.flatnonzero(np.abs(freqs - nearest) > 3 * df * (1 + 1e-9))
    if idx.size < 16:
        return _Band(n, None)
    k = min(noise_bins, idx.size)
    offset = freqs[idx] - f  # increasing
    start = _nearest_run(offset, k)
    offset, at = offset[start : start + k], idx[start : start + k]
    # the bins actually read span lo .. hi
    lo, hi, at = lo + int(at[0]), lo + int(at[-1]), at - at[0]
    columns = 1 if k < 64 else 4
    weights = np.zeros((columns, hi - lo + 1))
    weights[0, at] = 1.0 / k
    bins = at + lo
    if columns == 1:
        for array in (bins, offset, weights):
            array.setflags(write=False)  # a band is shared by every step of its plan
        return _Band(n, bins, offset, lo, hi, weights)
    weights[1, at[::2]] = 1.0
    x = freqs[lo - first : hi - first + 1] - f
    x *= 1.0 / max(-float(offset[0]), float(offset[-1]), 1e-300)
    np.multiply(weights[1], x, out=weights[2])
    np.multiply(weights[2], x, out=weights[3])
    linv = _inverse_cholesky3(_gram(weights[1:]))
    for array in (bins, offset, weights, linv):
        array.setflags(write=False)  # a band is shared by every step of its plan
    f_critical = _f_isf(1e-4, 2, (k + 1) // 2 - 3)
    return _Band(n, bins, offset, lo, hi, weights, linv, f_critical)


def _local_noises(items) -> list[NDArray[np.float64]]:
    """Noise variance per channel, white-equivalent, of residuals' spectra at their ``f``.

    ``items`` holds ``(residual, band, level)``: a residual (channels,
    samples), its noise bins and its command's power (or None). The
    Hann-windowed periodogram of each residual (its last ``band.n``) is read
    in the band's bins, and their mean is the estimate. When a quadratic in
    frequency fits those bins better than chance allows (F test), the
    spectrum is coloured across the band, and a quadratic through the
    log-periodogram of the nearer half of the band, read at ``f``, is the
    estimate instead.

    The F test uses every other bin: neighbouring bins of a Hann periodogram
    are correlated, which would make it see colour in white noise; and its
    level is strict, as periodogram bins are heavy-tailed, not Gaussian.

    When the first channel's residual (the command's) is at rounding level,
    its mean square within 1e-18 of the command's power ``level`` (a command
    as sent), it has no noise to judge: its mean square is taken, and no
    spectrum.

    Each residual's spectrum is read on its own, and the tests are made for
    all of them together.
    """
    out = []
    reads = []  # (item, first channel read, band, periodogram, its statistics)
    for i, (residual, band, level) in enumerate(items):
        residual = residual[:, residual.shape[1] - band.n :]
        if band.bins is None:
            out.append(np.einsum("ij,ij->i", residual, residual) / max(band.n - 1, 1))
            continue
        noise = np.empty(residual.shape[0])
        out.append(noise)
        first = 0
        if level is not None:
            square = float(residual[0] @ residual[0]) / band.n
            if square <= 1e-18 * level:
                noise[0], first = square, 1
        if first == residual.shape[0]:
            continue
        spec = np.fft.rfft(residual[first:], axis=-1)[:, band.lo - 1 : band.hi + 2]
        # periodic Hann: 1/2 - cos/2, i.e. X[k]/2 - (X[k-1] + X[k+1])/4
        spec = spec[:, 1:-1] - 0.5 * (spec[:, :-2] + spec[:, 2:])
        p = spec.real**2 + spec.imag**2  # 4 times the windowed power, over lo .. hi
        # the mean, then the sums of p, p x, p x^2 over every other bin, and of p^2
        stats = np.empty((p.shape[0], 5))
        stats[:, : band.weights.shape[0]] = p @ band.weights.T
        if band.linv is not None:
            stats[:, 4] = (p * p) @ band.weights[1]
        reads.append((i, first, band, p, stats))
    if not reads:
        return out
    stats = np.concatenate([read[4] for read in reads])
    bands = [read[2] for read in reads for _ in range(read[4].shape[0])]
    power = np.array([4.0 * band.window_power for band in bands])
    mean = stats[:, 0] / power
    tested = np.flatnonzero([band.linv is not None for band in bands])
    if tested.size:
        linv = np.array([bands[j].linv for j in tested])
        proj = (linv @ stats[tested, 1:4, None])[:, :, 0] ** 2  # onto orthonormal 1, x, x^2
        explained = proj[:, 1] + proj[:, 2]
        rss = np.maximum(stats[tested, 4] - proj.sum(axis=1), 1e-300)
        dof = np.array([(bands[j].bins.size + 1) // 2 - 3 for j in tested])
        critical = np.array([bands[j].f_critical for j in tested])
        periodograms = [row for read in reads for row in read[3]]
        for j in tested[explained / 2.0 > critical * rss / dof]:
            # Coloured: a quadratic through the log-periodogram of the nearer half of
            # the bins, read at f. The log of an exponential variate is biased by
            # Euler's gamma, which is put back.
            band = bands[j]
            half = band.bins.size // 2
            k = _nearest_run(band.offset, half)
            q = _orthonormal_quadratic(band.offset[k : k + half])
            near = periodograms[j][band.bins[k : k + half] - band.lo]
            level = (np.log(np.maximum(near, 1e-300)) @ q[:, :-1].T) @ q[:, -1]
            mean[j] = np.exp(level + np.euler_gamma) / power[j]
    at = 0
    for i, first, _, p, _ in reads:
        out[i][first:] = mean[at : at + p.shape[0]]
        at += p.shape[0]
    return out


def _frf(phasor: NDArray[np.complex128], var_factor, noise_var: NDArray[np.float64]):
    """FRF of each output (channels 1..) and its sigma, command noise included.

    ``phasor`` holds the fundamental phasors (..., channels), ``var_factor``
    the windows' variance factors ``(X X')^-1 [cos1, cos1] + [sin1, sin1]``
    (...), ``noise_var`` the noise variances (..., channels).
    """
    u = phasor[..., :1]
    h = phasor[..., 1:] / u
    var_factor = np.asarray(var_factor)[..., None]
    var = var_factor * (noise_var[..., 1:] + np.abs(h) ** 2 * noise_var[..., :1]) / np.abs(u) ** 2
    return h, np.sqrt(var)


def _segments(n: int, period: float, s: EstimatorSettings, fs: float) -> list[int]:
    """Boundaries of test segments of whole periods, aligned to the end; [0, n] if too few.

    All segments but the first have one length; the first is at least as long.
    """
    per_segment = max(1, math.ceil(s.segment_min_s * fs / period - 1e-9))
    length = int(round(per_segment * period))
    k = min(s.max_segments, n // max(length, 1))
    if k < s.min_segments:
        return [0, n]
    return [0] + [n - (k - i) * length for i in range(1, k + 1)]


@dataclass(frozen=True)
class _Plan:
    """The data-independent part of a step's steady-state analysis.

    Segments (``bounds``) are tested by the fits of the windows from the
    starts in ``tested``: each segment up to ``last`` (the last third), then
    one in the last sixth. The step is ``prefix`` samples, then blocks of one
    segment's length; the first segment is the prefix and the first ``lead``
    blocks, segment i >= 1 is block ``lead + i - 1``. Block j has the basis
    ``shifts[j] @ B``, B the basis over one segment from the step's start.

    B itself is never formed: it is cut into sub-blocks of the length of
    ``template`` (the basis over the first samples of the step, at most
    :data:`_SUB`), the last one shorter, and sub-block i of B is ``R_i @
    template``. ``rcat`` stacks the ``R_i'`` (sub-blocks, columns) by rows, so
    that a block's products with B are its sub-blocks' products with the
    template times ``rcat``. The prefix is cut the same way.

    ``inv`` and ``var_factor`` belong to the tested windows (``windows`` marks
    the blocks in each; the first has the prefix too), ``band`` to the
    residual of the last third.
    """

    bounds: tuple[int, ...]
    last: int
    tested: NDArray[np.intp]
    template: NDArray[np.float64]
    rcat: NDArray[np.float64]
    prefix: int
    lead: int
    shifts: NDArray[np.float64]
    inv: NDArray[np.float64]
    var_factor: NDArray[np.float64]
    band: _Band
    windows: NDArray[np.float64]  # (tested, blocks): 1 on the blocks in each tested window

    @property
    def length(self) -> int:
        return self.bounds[2] - self.bounds[1]


#: Longest sub-block of a step's basis [samples] (see :class:`_Plan`).
_SUB = 256


def _rate_key(fs: float) -> float:
    """Round a sample rate for the plans' keys: time stamps vary it in its last digits."""
    return float(f"{fs:.12g}")


def _build_plans(
    keys: Sequence[tuple[int, float, float]], s: EstimatorSettings
) -> list[_Plan | None]:
    """Plan complete steps ``(samples, rate, frequency)`` on uniform grids, all at once.

    A step too short to test gets None. The work is done for all the steps
    together where it can be (the bases, the rotations, the inverses), as
    each numpy call costs about as much as the arithmetic of a small step.
    """
    h, p = s.harmonics, s.drift_order + 1
    steps = []  # (key, bounds, last, late)
    for n, fs, f in keys:
        bounds = _segments(n, fs / f, s, fs)
        k = len(bounds) - 1
        if k >= 2:
            n_ref = math.ceil(k / 3)
            steps.append(((n, fs, f), bounds, k - n_ref, k - max(1, n_ref // 2)))
    plans: dict[tuple[int, float, float], _Plan] = {}
    if not steps:
        return [None] * len(keys)
    dt = np.array([1.0 / key[1] for key, *_ in steps])
    omega = np.array([2.0 * math.pi * key[2] for key, *_ in steps])
    span = np.array([(key[0] - 1) / key[1] for key, *_ in steps])
    lengths = [b[2] - b[1] for _, b, *_ in steps]
    subs = [-(-length // -(-length // _SUB)) for length in lengths]  # even sub-blocks
    basis = _templates(subs, dt, span, omega, h, p)
    basis.setflags(write=False)  # (and the templates, its views) shared by the plans
    templates = [basis[:, i, :sub] for i, sub in enumerate(subs)]
    # every block of every step (the prefix aside) is a rotation of its basis B
    prefixes = [b[1] % length for (_, b, *_), length in zip(steps, lengths, strict=True)]
    counts = [
        (key[0] - r) // length
        for (key, *_), r, length in zip(steps, prefixes, lengths, strict=True)
    ]
    tau0 = np.concatenate(
        [
            (r + length * np.arange(c)) * d
            for r, length, c, d in zip(prefixes, lengths, counts, dt, strict=True)
        ]
    )
    shifts = _shifts(tau0, np.repeat(span, counts), np.repeat(omega, counts), h, s.drift_order)
    heads, grams_t, rcats = _sub_blocks(basis, subs, lengths, prefixes, dt, span, omega, s)
    rotated = shifts @ np.repeat(grams_t, counts, axis=0)
    rotated = rotated @ np.ascontiguousarray(shifts.transpose(0, 2, 1))
    c = p + 2 * h
    leads = [count - (len(b) - 2) for count, (_, b, *_) in zip(counts, steps, strict=True)]
    windows, tested, marks, at = [], [], [], 0  # (the blocks in the first segment: lead)
    for head, count, lead, (_, _, last, late) in zip(heads, counts, leads, steps, strict=True):
        starts = np.array([*range(last + 1), late])  # the tested windows' first segments
        first_block = np.where(starts > 0, lead + starts - 1, 0)
        in_window = (np.arange(count) >= first_block[:, None]).astype(float)
        window = (in_window @ rotated[at : at + count].reshape(count, -1)).reshape(-1, c, c)
        window[0] += head  # the whole step
        windows.append(window)
        tested.append(starts)
        marks.append(in_window)
        at += count
    inverses = _spd_inverse(np.concatenate(windows))  # fairly well scaled
    var_factor = _var_factor(inverses, s.drift_order)
    for a in (shifts, inverses, var_factor, *rcats):  # (and their views) shared
        a.setflags(write=False)
    at, start = 0, 0
    for template, rcat, r, count, lead, starts, in_window, (key, b, last, _) in zip(
        templates, rcats, prefixes, counts, leads, tested, marks, steps, strict=True
    ):
        inv = inverses[at : at + starts.size]
        factor = var_factor[at : at + starts.size]
        at += starts.size
        step_shifts = shifts[start : start + count]
        start += count
        starts.setflags(write=False)
        in_window.setflags(write=False)
        band = _band(key[0] - b[last], key[2], key[1], h, s.noise_bins)
        plans[key] = _Plan(
            tuple(b),
            last,
            starts,
            template,
            rcat,
            r,
            lead,
            step_shifts,
            inv,
            factor,
            band,
            in_window,
        )
    return [plans.get(key) for key in keys]


def _sub_blocks(basis, subs, lengths, prefixes, dt, span, omega, s: EstimatorSettings):
    """Find the Gram matrices of each step's prefix and of its basis B, from sub-blocks.

    Step i's B is cut into sub-blocks of ``subs[i]`` samples, the last one
    shorter, sub-block j being ``R_j @ template`` (the basis over the step's
    first ``subs[i]`` samples, in ``basis``; see :func:`_templates`). Returns
    the Gram matrices of the prefix and of B (steps, columns, columns), and
    each step's ``rcat``: its ``R_j'`` stacked by rows.
    """
    n_subs = [-(-length // sub) for length, sub in zip(lengths, subs, strict=True)]
    tau0 = np.concatenate(
        [np.arange(m) * (sub * d) for m, sub, d in zip(n_subs, subs, dt, strict=True)]
    )
    repeat = np.repeat(span, n_subs), np.repeat(omega, n_subs)
    rot = _shifts(tau0, *repeat, s.harmonics, s.drift_order)
    rot_t = np.ascontiguousarray(rot.transpose(0, 2, 1))
    # the Gram matrices of each template over its first: sub, rest of B and rest of
    # the prefix samples (the last, partial sub-blocks of B and of the prefix)
    first = np.concatenate([[0], np.cumsum(n_subs)[:-1]])  # each step's first sub-block
    whole_b, rest_b = np.divmod(lengths, subs)
    whole_r, rest_r = np.divmod(prefixes, subs)
    k = np.arange(basis.shape[2])
    masks = k < np.array([subs, rest_b, rest_r])[:, :, None]  # (3, steps, samples)
    cols = np.ascontiguousarray(basis.transpose(1, 0, 2))  # (steps, columns, samples)
    rows = cols.copy().transpose(0, 2, 1)  # (a product broadcast over the masks is slow)
    own, part_b, part_r = ((cols * mask[:, None, :]) @ rows for mask in masks)
    rotated = rot @ np.repeat(own, n_subs, axis=0) @ rot_t  # each whole sub-block's Gram
    cumulative = np.concatenate([np.zeros((1, *own.shape[1:])), np.cumsum(rotated, axis=0)])

    def gram(whole, part):  # the first whole sub-blocks, then a part of the next, rotated
        at = np.minimum(first + whole, rot.shape[0] - 1)  # (a part of none: any)
        return cumulative[first + whole] - cumulative[first] + rot[at] @ part @ rot_t[at]

    rcats = [rot_t[a : a + m].reshape(-1, rot.shape[1]) for a, m in zip(first, n_subs, strict=True)]
    return gram(whole_r, part_r), gram(whole_b, part_b), rcats


def _templates(lengths, dt, span, omega, harmonics: int, p: int) -> NDArray[np.float64]:
    """Build the basis (see :func:`_basis`) over each step's first samples, together.

    Returns (columns, steps, samples): every step's basis over the longest of
    ``lengths`` samples from its start; step i's template is its first
    ``lengths[i]``. The fundamental's phasor is one complex exponential per
    sample; the harmonics are its powers, by products.
    """
    k = np.arange(max(lengths))
    z = np.empty((harmonics, len(lengths), k.size), dtype=complex)
    z[0] = np.exp(1j * np.multiply.outer(omega * dt, k))
    for j in range(1, harmonics):
        np.multiply(z[j - 1], z[0], out=z[j])
    xt = np.empty((p + 2 * harmonics, len(lengths), k.size))
    return _fill_basis(xt, np.multiply.outer(dt / span, k) - 0.5, z)


def _spd_inverse(a: NDArray[np.float64]) -> NDArray[np.float64]:
    """Inverses of a stack of symmetric positive definite matrices, by their Cholesky factors.

    ``inv = W' W`` with ``W = L^-1``, found row by row for the whole stack at
    once: quicker than :func:`numpy.linalg.inv` on many small matrices.
    """
    chol = np.linalg.cholesky(a)
    w = np.zeros_like(chol)
    d = 1.0 / np.diagonal(chol, axis1=1, axis2=2)  # (stack, c)
    for i in range(a.shape[-1]):
        if i:  # row i of L^-1: -(L[i, :i] @ W[:i, :i]) / L[i, i]
            w[:, i, :i] = (chol[:, i : i + 1, :i] @ w[:, :i, :i])[:, 0] * -d[:, i : i + 1]
        w[:, i, i] = d[:, i]
    return np.ascontiguousarray(w.transpose(0, 2, 1)) @ w


_DEFAULT = EstimatorSettings()


class _PlanCache:
    """The most recently used plans, by (samples, rate, frequency, settings); thread-safe."""

    def __init__(self, size: int) -> None:
        self.size = size
        self.plans: OrderedDict[tuple, _Plan | None] = OrderedDict()
        self.lock = threading.Lock()

    def get(self, keys: Sequence[tuple[int, float, float]], s: EstimatorSettings) -> list:
        if len(keys) == 1:  # one step's plan, most often there already
            key = (*keys[0], s)
            with self.lock:
                if key in self.plans:
                    self.plans.move_to_end(key)
                    return [self.plans[key]]
        with self.lock:
            found = {k: self.plans[(*k, s)] for k in keys if (*k, s) in self.plans}
        missing = [k for k in dict.fromkeys(keys) if k not in found]
        found.update(zip(missing, _build_plans(missing, s), strict=True))  # unlocked
        with self.lock:
            for key in keys:
                self.plans.pop((*key, s), None)
                self.plans[(*key, s)] = found[key]  # the most recent last
            while len(self.plans) > self.size:
                self.plans.popitem(last=False)
        return [found[key] for key in keys]

    def clear(self) -> None:
        with self.lock:
            self.plans.clear()


_PLANS = _PlanCache(64)


def _steady_fit(plan: _Plan, rows: Sequence[NDArray[np.float64]], s: EstimatorSettings):
    """Fit the tested windows of a step, and find the residual over its last third.

    Returns ``coef`` (tested windows, columns, channels), the residual
    (channels, samples) and the command's power, or None when a sample is not
    finite (the sums over the step show it). :func:`_local_noises` judges the
    noise from the residuals, and :func:`_steady_state` finds the steady state.
    """
    b, last, length = plan.bounds, plan.last, plan.length
    r, lead, channels = plan.prefix, plan.lead, len(rows)
    template, rcat = plan.template, plan.rcat
    c, sub = template.shape
    n_sub = rcat.shape[0] // c
    whole, rest = divmod(length, sub)
    blocks = len(b) - 2 + lead
    # each block's products with B, from its sub-blocks' with the template, channel
    # by channel (no copy of the rows); the prefix's likewise
    parts = np.empty((channels, blocks, n_sub, c))
    head = np.zeros((channels, n_sub, c)) if r else None
    head_whole, head_rest = divmod(r, sub)
    for row, part, first in zip(rows, parts, head if r else parts, strict=True):
        y = row[r:].reshape(blocks, length)
        if whole == 1:
            np.matmul(y[:, :sub], template.T, out=part[:, 0])
        elif whole <= blocks:  # one product per sub-block index, over all the blocks
            view = y[:, : whole * sub].reshape(blocks, whole, sub).transpose(1, 0, 2)
            np.matmul(view, template.T, out=part[:, :whole].transpose(1, 0, 2))
        else:  # one product per block
            np.matmul(
                y[:, : whole * sub].reshape(blocks, whole, sub), template.T, out=part[:, :whole]
            )
        if rest:
            np.matmul(y[:, whole * sub :], template[:, :rest].T, out=part[:, whole])
        if r:
            if head_whole:
                y = row[: head_whole * sub].reshape(head_whole, sub)
                np.matmul(y, template.T, out=first[:head_whole])
            if head_rest:
                first[head_whole] = template[:, :head_rest] @ row[head_whole * sub : r]
    products = parts.reshape(channels, blocks, -1) @ rcat  # (channels, blocks, columns)
    xtb = plan.shifts @ products.transpose(1, 2, 0)  # (blocks, columns, channels)
    sums = (plan.windows @ xtb.reshape(blocks, -1)).reshape(-1, c, channels)
    if r:  # the first tested window, the whole step, has the prefix too
        sums[0] += (head.reshape(channels, -1) @ rcat).T
    if not math.isfinite(float(sums[0].sum())):  # a sample is missing (NaN) or infinite
        return None
    coef = plan.inv @ sums
    # the residual of the last third's fit: the coefficients rotated onto each
    # sub-block of each block, times the template
    at = lead + last - 1
    local = plan.shifts[at:].transpose(0, 2, 1) @ coef[last]  # (blocks, columns, ch)
    local = rcat @ local.transpose(1, 0, 2).reshape(c, -1)  # (sub-blocks x columns, ...)
    local = local.reshape(n_sub, c, blocks - at, channels).transpose(3, 2, 0, 1)
    fitted = (np.ascontiguousarray(local) @ template).reshape(channels, blocks - at, -1)
    residual = np.empty((channels, blocks - at, length))
    for row, fit, out in zip(rows, fitted, residual, strict=True):
        np.subtract(row[r + at * length :].reshape(-1, length), fit[:, :length], out=out)
    return coef, residual.reshape(channels, -1), _command_power(coef[last], s.drift_order)


def _steady_state(plans: Sequence[_Plan], coefs, noise, s: EstimatorSettings):
    """Find the steady state of many steps at once, from their tested windows' fits.

    ``coefs`` holds each step's fits (tested windows, columns, channels),
    ``noise`` (steps, channels) the noise variances. Returns ``first,
    settled, h, sigma``: each step's first segment of the steady state,
    whether its end is steady, and the FRF and sigma per output of the
    window from ``first`` (steps, outputs).

    The window from a start is accepted when its estimate agrees, by a
    chi-square test, with the estimate from every later start up to the last
    third: nested estimates differ only by noise (of the difference of their
    variances) when the early part is steady. The steps' windows are padded
    to the most windows of any (the pads are never compared).
    """
    count = len(plans)
    sizes = [plan.tested.size for plan in plans]
    width = max(sizes)
    phasor = np.ones((count, width, noise.shape[1]), dtype=complex)  # pads: any finite value
    var_factor = np.ones((count, width))
    for i, (plan, coef, size) in enumerate(zip(plans, coefs, sizes, strict=True)):
        phasor[i, :size] = _phasors(coef, s.drift_order)[:, 0]
        var_factor[i, :size] = plan.var_factor
    # the pairs compared: each start a < last against every later start b <= last
    lasts = np.array([plan.last for plan in plans])
    a = np.arange(int(lasts.max()))[:, None]
    b = np.arange(int(lasts.max()) + 1)
    later = (a < b) & (b <= lasts[:, None, None])
    h, sigma = _frf(phasor, var_factor, noise[:, None, :])
    var = sigma**2
    n_out = h.shape[-1]
    # stat[i, a, b]: chi-square of step i's nested estimates from starts a < b
    # (a the longer window)
    dv = var[:, None] - var[:, :, None]
    dv = np.maximum(np.maximum(dv, 1e-3 * var[:, None]), 1e-300)
    stat = np.sum(np.abs(h[:, None] - h[:, :, None]) ** 2 / dv, axis=-1)
    steps = np.arange(count)
    # Dropping a steady segment costs a little precision; flagging a steady step
    # costs the whole point: the flag takes ten times stronger evidence.
    late = stat[steps, lasts, np.array(sizes) - 1]
    settled = late < _chi2_isf(s.false_alarm / 10, 2 * n_out)
    compared = np.where(later, stat[:, : later.shape[1], : later.shape[2]], 0.0)
    bad = ~(compared.max(axis=2) < _chi2_isf(s.false_alarm, 2 * n_out))  # (rows >= last: none)
    first = np.where(bad, np.arange(1, later.shape[1] + 1), 0).max(axis=1)
    first = np.where(first > 0, np.minimum(first + 1, lasts), 0)  # one segment of margin
    return first, settled, h[steps, first], sigma[steps, first]


def _whole_fit(tau, y, omega: float, s: EstimatorSettings, dt: float | None, grid):
    """Fit the whole window: ``coef`` (columns, channels), inverse normal equations, residual."""
    xt = _basis(tau, max(float(tau[-1]), 1e-12), omega, s.harmonics, s.drift_order, dt, grid)
    inv = np.linalg.inv(_gram(xt))
    coef = inv @ (xt @ y.T)
    return coef, inv, y - coef.T @ xt


def _longest_run(at: NDArray[np.intp]) -> int:
    """Longest run of consecutive integers in the sorted ``at``."""
    if at.size > 64:
        edges = np.flatnonzero(np.diff(at) != 1)  # a run ends at each edge, and at the end
        return int(np.max(np.diff(edges, prepend=-1, append=at.size - 1)))
    longest = run = 0
    previous = -2
    for i in at.tolist():  # few: a plain loop is quicker
        run = run + 1 if i == previous + 1 else 1
        longest = max(longest, run)
        previous = i
    return longest


def _clipped(
    rows: Sequence[NDArray[np.float64]], omega: float, fs: float
) -> tuple[bool, list[float]]:
    """Find, in any row, flat tops longer than quantisation of a smooth peak explains.

    Returns whether one was found, and each row's lowest value.
    """
    tops = [float(row.max()) for row in rows]
    bottoms = [float(row.min()) for row in rows]
    lowest = bottoms
    if not rows or rows[0].size < 8:
        return False, lowest
    for row, top, bottom in zip(rows, tops, bottoms, strict=True):
        if top <= bottom:
            return True, lowest
        # the limit below exceeds 3 samples: only a longer run at the top or bottom passes it
        run = 0
        for level in (bottom, top):
            at = row == level
            if np.count_nonzero(at) > 3:
                run = max(run, _longest_run(np.flatnonzero(at)))
        if run <= 3:
            continue
        steps = np.abs(np.diff(row))
        lsb = float(steps[steps > 0].min())
        expected = 2.0 * math.sqrt(2.0 * lsb / (0.5 * (top - bottom))) * fs / omega
        if run > 3 * expected + 3:  # expected: samples within 1 LSB of a smooth peak
            return True, lowest
    return False, lowest


def prepare_plans(
    steps: Iterable[tuple[int, float, float]], settings: EstimatorSettings | None = None
) -> None:
    """Build the plans of many steps at once, before estimating them.

    Parameters
    ----------
    steps : iterable of (int, float, float)
        Each step's planned window: its number of samples, the sample rate
        [Hz] and the excitation frequency [Hz].
    settings : EstimatorSettings, optional

    Notes
    -----
    Planning a sweep's steps together is quicker than one by one, as
    :func:`estimate_step` would; the estimates are the same.
    :func:`estimate_steps` plans its steps together itself; this builds plans
    ahead, e.g. while a rig plays the sweep.
    """
    s = settings or _DEFAULT
    _PLANS.get([(int(n), _rate_key(fs), float(f)) for n, fs, f in steps], s)


def clear_plans() -> None:
    """Forget the cached step plans.

    A plan is everything about a step's analysis that does not depend on the
    data: the regression basis, the inverse normal equations of every tested
    window and the noise bins. It depends on the window's length, the sample
    rate, the frequency and the settings, so every later step of the same
    protocol reuses it (the second sweep of a run, a batch refit). At most 64
    are kept; clear them to free memory or to time a first estimate.
    """
    _PLANS.clear()
    _band.cache_clear()


class _Step:
    """One step's samples, and what is known of them before any fit."""

    __slots__ = ("names", "rows", "t", "fs", "fs_key", "f", "flags", "uniform", "needed")

    def __init__(self, time_s, command, outputs, frequency_hz, planned, rig_flags, s):
        self.names = list(outputs)
        t_all = np.asarray(time_s, dtype=float)
        a, b = planned if planned is not None else (0, t_all.size)
        self.t = t = t_all[a:b]
        self.rows = [
            np.asarray(v, dtype=float)[a:b] for v in (command, *(outputs[k] for k in self.names))
        ]
        n = t.size
        if any(row.shape != t.shape for row in self.rows):
            raise ValueError("estimate_step: the command and outputs need a sample per time stamp")
        self.fs = fs = (n - 1) / (t[-1] - t[0]) if n > 1 else 1.0
        self.fs_key = _rate_key(fs)
        self.f = f = float(frequency_hz)
        self.flags = {fl for fl in rig_flags if fl in ("slack", "clipped")}
        self.needed = max(4 * s.harmonics + 4, 2 * (fs / f))  # samples
        # Uniform: every time stamp within a milliradian of the highest harmonic of
        # the grid t0 + k dt, or within the stamps' own float resolution (late or
        # absolute clocks); then the samples are taken to lie on that grid. (A
        # missing stamp, NaN, makes the deviation NaN: not uniform.)
        self.uniform = False
        if n > 2 and n >= self.needed:  # (shorter is rejected later)
            resolution = 8.0 * float(np.spacing(max(abs(float(t[0])), abs(float(t[-1])))))
            tolerance = max(1e-3 / (2.0 * math.pi * f * s.harmonics), resolution)
            # The grid's interval is the mean of the stamps' intervals, so no stamp is
            # further from it than n times their spread: enough, most often.
            d = np.diff(t)
            if (float(d.max()) - float(d.min())) * n <= tolerance:
                self.uniform = True
            else:  # |t - grid|, in one buffer (np.linspace costs several times more)
                grid = np.arange(n, dtype=float)
                grid *= (float(t[-1]) - float(t[0])) / (n - 1)
                grid += t[0]
                np.subtract(t, grid, out=grid)
                self.uniform = float(np.abs(grid, out=grid).max()) <= tolerance

    @property
    def key(self) -> tuple[int, float, float] | None:
        """The step's plan key, when it is on a uniform grid."""
        return (self.t.size, self.fs_key, self.f) if self.uniform else None

    def short(self, n_finite: int) -> StepEstimate:
        """Return the estimate of a step too short (or too gappy) to fit."""
        t, nan = self.t, {k: math.nan for k in self.names}
        return StepEstimate(
            self.f,
            {k: complex(math.nan, math.nan) for k in self.names},
            {k: math.inf for k in self.names},
            nan,
            nan,
            n_finite,
            float(t[0]) if t.size else math.nan,
            float(t[-1]) if t.size else math.nan,
            tuple(sorted(self.flags | {"short"})),
        )

    def whole_fit(self, s: EstimatorSettings):
        """Fit the whole window (off a uniform grid, gappy, or too short to test).

        Returns ``coef, inv, noise, h, sigma``, or a :class:`StepEstimate` when
        too few samples are finite.
        """
        t_win, n_win = self.t, self.t.size
        y = np.stack(self.rows)  # (channels, samples)
        finite = None
        if not (np.isfinite(y).all() and np.isfinite(t_win).all()):
            finite = np.isfinite(y).all(axis=0) & np.isfinite(t_win)
            self.flags.add("nan")
        n_finite = n_win if finite is None else int(finite.sum())
        if n_finite < self.needed:
            return self.short(n_finite)
        t, grid = t_win, None
        if finite is not None:  # drop missing samples
            grid = np.flatnonzero(finite)
            t, y, grid = t_win[grid], y[:, grid], grid - grid[0]
            self.t, self.rows = t, list(y)
        if self.uniform:  # on the grid
            tau = (np.arange(t.size) if grid is None else grid) * (1.0 / self.fs)
        else:
            tau = t - t[0]
        omega = 2.0 * math.pi * self.f
        dt = 1.0 / self.fs if self.uniform else None
        coef, inv, residual = _whole_fit(tau, y, omega, s, dt, grid)
        if finite is not None:  # the spectral noise estimate needs a regular grid: zeros in gaps
            full = np.zeros((y.shape[0], n_win))
            full[:, finite] = residual
            residual = full
        band = _band(n_win, self.f, self.fs_key, s.harmonics, s.noise_bins)
        (noise,) = _local_noises([(residual, band, _command_power(coef, s.drift_order))])
        if finite is not None:  # the zeros in the gaps hold no noise
            noise *= band.n / max(int(np.count_nonzero(finite[n_win - band.n :])), 1)
        fundamental = _phasors(coef, s.drift_order)[0]
        h, sigma = _frf(fundamental, _var_factor(inv, s.drift_order), noise)
        return coef, inv, noise, h, sigma


def estimate_steps(
    time_s: Sequence[NDArray[np.float64]],
    command: Sequence[NDArray[np.float64]],
    outputs: Sequence[Mapping[str, NDArray[np.float64]]],
    frequency_hz: Sequence[float],
    *,
    planned: Sequence[tuple[int, int] | None] | None = None,
    rig_flags: Sequence[Sequence[str]] | None = None,
    tension_key: str | None = "tension",
    settings: EstimatorSettings | None = None,
) -> list[StepEstimate]:
    """Estimate the FRFs of many steps (a sweep) from their samples, together.

    Each argument holds one entry per step, as :func:`estimate_step` takes
    it; every step has the same outputs. The estimates are those of
    :func:`estimate_step`, step by step, found quicker: the steps' plans are
    built together, and the small computations after the fits (steady-state
    tests, THD, SNR) are done for all the steps at once.

    Parameters
    ----------
    time_s, command : sequence of ndarray
        Each step's sample times [s] and input U_F [m/s].
    outputs : sequence of mapping
        Each step's output name -> samples.
    frequency_hz : sequence of float
        Each step's excitation frequency [Hz].
    planned : sequence of (int, int) or None, optional
        Each step's planned sample range; default all.
    rig_flags : sequence of sequence of str, optional
        Each step's rig flags.
    tension_key : str or None, optional
        Which output is the tension, for the slack check.
    settings : EstimatorSettings, optional

    Returns
    -------
    list of StepEstimate
    """
    s = settings or _DEFAULT
    count = len(time_s)
    planned = [None] * count if planned is None else list(planned)
    rig_flags = [()] * count if rig_flags is None else list(rig_flags)
    columns = (command, outputs, frequency_hz, planned, rig_flags)
    if any(len(c) != count for c in columns):
        raise ValueError("estimate_steps: one entry per step in every argument")
    steps = [_Step(*args, s) for args in zip(time_s, *columns, strict=True)]
    if len({tuple(step.names) for step in steps}) > 1:
        raise ValueError("estimate_steps: every step must have the same outputs")
    if steps and not steps[0].names:
        raise ValueError("estimate_steps: no output to estimate")
    keys = [step.key for step in steps if step.key is not None]
    plans = dict(zip(keys, _PLANS.get(keys, s), strict=True)) if keys else {}
    results: list[StepEstimate | None] = [None] * count
    tested, whole = [], []  # (index, plan, coef, residual, level) and (index, fit)
    for i, step in enumerate(steps):
        plan = plans.get(step.key)
        fit = _steady_fit(plan, step.rows, s) if plan is not None else None
        if fit is not None:
            tested.append((i, plan, *fit))
            continue
        fit = step.whole_fit(s)
        if isinstance(fit, StepEstimate):
            results[i] = fit
        else:
            whole.append((i, fit))
    # the fit of each step's window: (index, first segment, coef, inv, noise, h, sigma)
    chosen = []
    if tested:
        index, used, coefs, residuals, levels = zip(*tested, strict=True)
        items = zip(residuals, (plan.band for plan in used), levels, strict=True)
        noise = _local_noises(list(items))
        first, settled, h, sigma = _steady_state(used, coefs, np.array(noise), s)
        for j, i in enumerate(index):
            if not settled[j]:
                steps[i].flags.add("unsettled")
            f0 = int(first[j])
            chosen.append((i, used[j].bounds[f0], coefs[j][f0], used[j].inv[f0], noise[j]))
        hs, sigmas = list(h), list(sigma)
    else:
        hs, sigmas = [], []
    for i, (coef, inv, noise, h1, sigma1) in whole:
        chosen.append((i, 0, coef, inv, noise))
        hs.append(h1)
        sigmas.append(sigma1)
    if not chosen:
        return results
    index, starts, coef, inv, noise = zip(*chosen, strict=True)
    coef, inv, noise, h, sigma = map(np.array, (coef, inv, noise, hs, sigmas))
    phasors = _phasors(coef, s.drift_order)  # (steps, harmonics, channels)
    # THD of harmonics 2..5, each harmonic's power less what noise puts into its phasor
    top = min(5, s.harmonics)
    col = s.drift_order + 1 + 2 * np.arange(1, top)  # cos of harmonics 2..top
    noise_power = (inv[:, col, col] + inv[:, col + 1, col + 1])[:, :, None] * noise[:, None, 1:]
    power = np.maximum(np.abs(phasors[:, 1:top, 1:]) ** 2 - noise_power, 0.0)
    thd = 100.0 * np.sqrt(power.sum(axis=1)) / np.maximum(np.abs(phasors[:, 0, 1:]), 1e-300)
    snr = 20.0 * np.log10(np.maximum(np.abs(h), 1e-300) / np.maximum(sigma, 1e-300))
    for i, start, h1, sigma1, snr1, thd1 in zip(
        index, starts, h.tolist(), sigma.tolist(), snr.tolist(), thd.tolist(), strict=True
    ):
        step = steps[i]
        t, rows = step.t[start:], [row[start:] for row in step.rows]
        clipped, lowest = _clipped(rows[1:], 2.0 * math.pi * step.f, step.fs)
        if clipped:
            step.flags.add("clipped")
        names = step.names
        if tension_key in names and lowest[names.index(tension_key)] < s.slack_threshold_n:
            step.flags.add("slack")
        results[i] = StepEstimate(
            frequency_hz=step.f,
            values=dict(zip(names, h1, strict=True)),
            sigma=dict(zip(names, sigma1, strict=True)),
            snr_db=dict(zip(names, snr1, strict=True)),
            thd_pct=dict(zip(names, thd1, strict=True)),
            n_used=int(t.size),
            window_start_s=float(t[0]),
            window_stop_s=float(t[-1]),
            flags=tuple(sorted(step.flags)),
        )
    return results


def estimate_step(
    time_s: NDArray[np.float64],
    command: NDArray[np.float64],
    outputs: Mapping[str, NDArray[np.float64]],
    frequency_hz: float,
    *,
    planned: tuple[int, int] | None = None,
    rig_flags: Sequence[str] = (),
    tension_key: str | None = "tension",
    settings: EstimatorSettings | None = None,
) -> StepEstimate:
    """Estimate the FRF of one step from its samples.

    Parameters
    ----------
    time_s : ndarray
        Sample times [s], increasing.
    command : ndarray
        The input U_F [m/s] (as sent, or as measured).
    outputs : mapping
        Output name -> samples, e.g. ``{"tension": ..., "position": ...}``.
    frequency_hz : float
        The step's excitation frequency [Hz].
    planned : (int, int), optional
        Sample range planned for measurement (after ramp and settling); default
        all. The steady-state test may start the window later, never earlier.
    rig_flags : sequence of str, optional
        Flags the rig reported for the step (``slack``, ``clipped`` carry over).
    tension_key : str or None, optional
        Which output is the tension, for the slack check.
    settings : EstimatorSettings, optional

    Returns
    -------
    StepEstimate

    Notes
    -----
    Time stamps within a milliradian (at the highest harmonic) of a regular
    grid, or within their own float resolution, are taken as that grid, and
    the steady-state test runs; otherwise, and when samples are missing, the
    whole window is fitted at the stamps as they are. The data-independent
    part of the analysis is cached (see :func:`prepare_plans`); a sweep's
    steps are estimated quicker together, by :func:`estimate_steps`.
    """
    return estimate_steps(
        [time_s],
        [command],
        [outputs],
        [frequency_hz],
        planned=[planned],
        rig_flags=[rig_flags],
        tension_key=tension_key,
        settings=settings,
    )[0]
