"""The stepped-sine FRF estimator: least-squares phasors, steady-state window, uncertainty.

For each step the command and outputs are regressed, over a window, on DC, a
linear drift and the harmonics 1..H of the step's known frequency (exact for
any number of periods, whole or not). FRF = output phasor / command phasor.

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
covariance, with the noise level taken from the residual's Hann-windowed
spectrum in the bins nearest the excitation frequency (harmonic bins excluded),
so coloured noise is judged where it matters; drift and harmonics are in the
regression and do not leak into it. On white noise sigma approaches the
Cramer-Rao bound 2 sigma_n / sqrt(N |U|^2).
"""

from __future__ import annotations

import functools
import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field

import numpy as np
import scipy.fft
import scipy.linalg
import scipy.stats
from numpy.typing import NDArray

__all__ = ["EstimatorSettings", "StepEstimate", "estimate_step"]


@dataclass(frozen=True)
class EstimatorSettings:
    """Settings of the FRF estimator.

    Attributes
    ----------
    harmonics : int
        Highest harmonic in the regression (THD uses 2..min(5, harmonics)).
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


class _Design:
    """Regression basis of one window, with normal equations summed per segment.

    Columns: DC, a linear drift, then cos and sin of each harmonic. The normal
    equations of any run of segments are sums of the segments' own, so the fit
    of every window that starts at a segment boundary costs one pass.

    On a uniform time grid a segment's basis is the first segment's, rotated
    (each harmonic's cos/sin pair by its phase at the segment's start) and
    shifted (the drift column): its Gram matrix is that rotation applied to one
    Gram matrix, which spares a pass of ``X'X`` over the data.
    """

    def __init__(self, t, y, omega: float, harmonics: int, bounds: list[int]) -> None:
        self.t, self.y, self.omega, self.harmonics = t, y, omega, harmonics
        self.bounds = bounds
        n = t.size
        self.span = max(float(t[-1] - t[0]), 1e-12)
        dt = self.span / max(n - 1, 1)
        self.x = x = self._basis(t - t[0])
        spans = list(zip(bounds[:-1], bounds[1:], strict=True))
        xty = np.array([x[lo:hi].T @ y[lo:hi] for lo, hi in spans])
        if n > 2 and float(np.max(np.abs(np.diff(t) - dt))) <= 1e-9 * dt:
            gram = self._rotated_grams(dt)
        else:
            gram = np.array([x[lo:hi].T @ x[lo:hi] for lo, hi in spans])
        # suffix sums: the normal equations of the window from segment j to the end
        self.gram = np.cumsum(gram[::-1], axis=0)[::-1]
        self.xty = np.cumsum(xty[::-1], axis=0)[::-1]

    @property
    def n_columns(self) -> int:
        return 2 + 2 * self.harmonics

    def _basis(self, tau: NDArray[np.float64]) -> NDArray[np.float64]:
        x = np.empty((tau.size, self.n_columns), order="F")  # columns contiguous
        x[:, 0] = 1.0
        x[:, 1] = (tau - self.span / 2) / self.span
        z = np.exp(1j * self.omega * tau)
        zh = z
        for h in range(self.harmonics):
            x[:, 2 + 2 * h] = zh.real
            x[:, 3 + 2 * h] = zh.imag
            if h + 1 < self.harmonics:
                zh = zh * z
        return x

    def _rotated_grams(self, dt: float) -> NDArray[np.float64]:
        """Gram matrix of each segment, from that of a template segment."""
        lengths = np.diff(self.bounds)
        out = np.empty((lengths.size, self.n_columns, self.n_columns))
        cache: dict[int, NDArray[np.float64]] = {}
        for i, (lo, length) in enumerate(zip(self.bounds[:-1], lengths, strict=True)):
            length = int(length)
            if length not in cache:
                template = self.x[:length] if length <= self.x.shape[0] else None
                if template is None:  # pragma: no cover - segments never exceed the window
                    template = self._basis(np.arange(length) * dt)
                cache[length] = template.T @ template
            m = self._shift(lo * dt)
            out[i] = m @ cache[length] @ m.T
        return out

    def _shift(self, tau0: float) -> NDArray[np.float64]:
        """M with basis(tau0 + tau) = M @ basis(tau) for every tau."""
        m = np.zeros((self.n_columns, self.n_columns))
        m[0, 0] = 1.0
        m[1, 1] = 1.0
        m[1, 0] = tau0 / self.span
        for h in range(self.harmonics):
            c, s = math.cos((h + 1) * self.omega * tau0), math.sin((h + 1) * self.omega * tau0)
            i = 2 + 2 * h
            m[i, i], m[i, i + 1] = c, -s
            m[i + 1, i], m[i + 1, i + 1] = s, c
        return m

    def fit_from(self, first: int) -> _Fit:
        """Fit the window from segment ``first`` to the end."""
        gram, xty = self.gram[first], self.xty[first]
        inv = np.linalg.inv(gram)  # 12 x 12, symmetric positive definite, well scaled
        return _Fit(inv @ xty, float(inv[2, 2] + inv[3, 3]))

    def residual_from(self, first: int, fit: _Fit) -> NDArray[np.float64]:
        """Residual of ``fit`` over the window from segment ``first`` to the end."""
        lo = self.bounds[first]
        return self.y[lo:] - self.x[lo:] @ fit.coef


@dataclass(frozen=True)
class _Fit:
    """Least-squares fit of one window."""

    coef: NDArray[np.float64]  # (columns, channels)
    var_factor: float  # (X'X)^-1 [cos1, cos1] + [sin1, sin1]

    @property
    def phasors(self) -> NDArray[np.complex128]:
        """(harmonics, channels): y = Re[(a - j b) e^{j w t}] for a cos + b sin."""
        return self.coef[2::2] - 1j * self.coef[3::2]


@functools.lru_cache(maxsize=64)
def _hann(n: int) -> NDArray[np.float64]:
    w = np.hanning(n)
    w.setflags(write=False)
    return w


@functools.lru_cache(maxsize=256)
def _chi2_isf(level: float, dof: int) -> float:
    return float(scipy.stats.chi2.isf(level, dof))


@functools.lru_cache(maxsize=256)
def _f_isf(level: float, dfn: int, dfd: int) -> float:
    return float(scipy.stats.f.isf(level, dfn, dfd))


def _local_noise(residual: NDArray[np.float64], f: float, fs: float, s: EstimatorSettings):
    """Noise variance per channel, white-equivalent, of the residual's spectrum at ``f``.

    The Hann-windowed periodogram of the residual is read in the ``noise_bins``
    bins nearest ``f`` (bins near DC and near harmonics of ``f`` left out), and
    their mean is the estimate. When a quadratic in frequency fits those bins
    better than chance allows (F test), the spectrum is coloured across the
    band, and a quadratic through the log-periodogram of the nearer half of the
    band, read at ``f``, is the estimate instead.
    """
    n = residual.shape[0]
    w = _hann(n)
    n_fft = scipy.fft.next_fast_len(n, real=True)
    df = fs / n_fft
    # candidate bins: a contiguous band around f, wide enough for the exclusions
    centre = int(round(f / df))
    reach = s.noise_bins + 8 * s.harmonics * max(1, int(math.ceil(n_fft / n)))
    lo = max(3 * n_fft // n, centre - reach)
    hi = min(n_fft // 2, centre + reach)
    if hi - lo < 16:
        return np.sum(residual**2, axis=0) / max(n - 1, 1)
    spec = scipy.fft.rfft(residual * w[:, None], n=n_fft, axis=0)[lo : hi + 1]
    power = (spec.real**2 + spec.imag**2) / float(np.dot(w, w))
    freqs = np.arange(lo, hi + 1) * df
    guard = 3 * fs / n  # bins spread by the window and the fitted terms
    keep = np.ones(freqs.size, dtype=bool)
    for h in range(1, 2 * s.harmonics + 1):
        keep &= np.abs(freqs - h * f) > guard
    idx = np.flatnonzero(keep)
    if idx.size < 16:
        return np.sum(residual**2, axis=0) / max(n - 1, 1)
    k = min(s.noise_bins, idx.size)
    dist = np.abs(freqs[idx] - f)
    order = idx[np.argpartition(dist, k - 1)[:k]] if k < idx.size else idx
    order = order[np.argsort(np.abs(freqs[order] - f), kind="stable")]
    offset = freqs[order] - f
    p = power[order]
    out = p.mean(axis=0)
    if k < 64:
        return out
    curved = _curved(offset, p)
    if np.any(curved):
        # Coloured: a quadratic in frequency through the log-periodogram over half
        # the band, read at f. The log of an exponential variate is biased by
        # Euler's gamma, which is put back.
        half = k // 2
        x = offset[:half] / max(float(np.max(np.abs(offset[:half]))), 1e-300)
        basis = np.column_stack([np.ones_like(x), x, x**2])
        logp = np.log(np.maximum(p[:half][:, curved], 1e-300))
        coef, *_ = np.linalg.lstsq(basis, logp, rcond=None)
        out[curved] = np.exp(coef[0] + np.euler_gamma)
    return out


def _curved(offset: NDArray[np.float64], p: NDArray[np.float64]) -> NDArray[np.bool_]:
    """Test, per channel, whether a quadratic in frequency explains the bins' power.

    Every other bin is used: neighbouring bins of a Hann periodogram are
    correlated, which would make the F test see colour in white noise; and the
    level is strict, as periodogram bins are heavy-tailed, not Gaussian.
    """
    offset, p = offset[::2], p[::2]
    x = offset / max(float(np.max(np.abs(offset))), 1e-300)
    basis = np.column_stack([np.ones_like(x), x, x**2])
    coef, *_ = np.linalg.lstsq(basis, p, rcond=None)
    rss_flat = np.sum((p - p.mean(axis=0)) ** 2, axis=0)
    rss_quad = np.sum((p - basis @ coef) ** 2, axis=0)
    k = p.shape[0]
    f_stat = (rss_flat - rss_quad) / 2.0 / np.maximum(rss_quad / (k - 3), 1e-300)
    return f_stat > _f_isf(1e-4, 2, k - 3)


def _frf(fit: _Fit, noise_var: NDArray[np.float64]) -> tuple[np.ndarray, np.ndarray]:
    """FRF of each output (channels 1..) and its sigma, command noise included."""
    u = fit.phasors[0, 0]
    y = fit.phasors[0, 1:]
    h = y / u
    var = fit.var_factor * (noise_var[1:] + np.abs(h) ** 2 * noise_var[0]) / abs(u) ** 2
    return h, np.sqrt(var)


def _segments(n: int, period: float, s: EstimatorSettings, fs: float) -> list[int]:
    """Boundaries of test segments of whole periods, aligned to the end; [0, n] if too few."""
    per_segment = max(1, math.ceil(s.segment_min_s * fs / period - 1e-9))
    length = int(round(per_segment * period))
    k = min(s.max_segments, n // max(length, 1))
    if k < s.min_segments:
        return [0, n]
    return [0] + [n - (k - i) * length for i in range(1, k + 1)]


def _steady_start(
    design: _Design, frequency_hz: float, fs: float, s: EstimatorSettings
) -> tuple[int, bool]:
    """First segment of the steady state, and whether the step's end is steady."""
    k = len(design.bounds) - 1
    n_ref = math.ceil(k / 3)
    last = k - n_ref  # latest start tested: the last third
    late = k - max(1, n_ref // 2)  # the last sixth, to check the last third
    fits = {j: design.fit_from(j) for j in (*range(last + 1), late)}
    # the noise is judged near f, over the last third of the step
    noise = _local_noise(design.residual_from(last, fits[last]), frequency_hz, fs, s)
    h = {j: _frf(f, noise) for j, f in fits.items()}
    n_out = design.y.shape[1] - 1
    limit = _chi2_isf(s.false_alarm, 2 * n_out)

    def agree(a: int, b: int, level: float = limit) -> bool:
        (ha, sa), (hb, sb) = h[a], h[b]
        var = np.maximum(sb**2 - sa**2, 1e-3 * sb**2)
        return float(np.sum(np.abs(ha - hb) ** 2 / np.maximum(var, 1e-300))) < level

    # Dropping a steady segment costs a little precision; flagging a steady step
    # costs the whole point: the flag takes ten times stronger evidence.
    settled = agree(last, late, _chi2_isf(s.false_alarm / 10, 2 * n_out))
    first = last
    for j in range(last - 1, -1, -1):
        if all(agree(j, later) for later in range(j + 1, last + 1)):
            first = j
        else:
            break
    if first > 0:
        first = min(first + 1, last)
    return first, settled


def _clipped(values: NDArray[np.float64], omega: float, fs: float) -> bool:
    """Find flat tops longer than quantisation of a smooth peak explains."""
    v = values[np.isfinite(values)]
    if v.size < 8:
        return False
    top, bottom = float(v.max()), float(v.min())
    amp = 0.5 * (top - bottom)
    steps = np.abs(np.diff(v))
    steps = steps[steps > 0]
    if amp <= 0 or steps.size == 0:
        return amp <= 0
    lsb = float(steps.min())
    expected = 2.0 * math.sqrt(2.0 * lsb / amp) * fs / omega  # samples within 1 LSB of a peak
    limit = 3 * expected + 3
    for level in (bottom, top):
        at = np.concatenate(([False], v == level, [False])).astype(np.int8)
        edges = np.flatnonzero(np.diff(at))
        if edges.size and int(np.max(edges[1::2] - edges[::2])) > limit:
            return True
    return False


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
    """
    s = settings or EstimatorSettings()
    names = list(outputs)
    t_all = np.asarray(time_s, dtype=float)
    y_all = np.column_stack([command, *(outputs[k] for k in names)]).astype(float)
    a, b = planned if planned is not None else (0, t_all.size)
    t_win, y_win = t_all[a:b], y_all[a:b]
    fs = (t_win.size - 1) / (t_win[-1] - t_win[0]) if t_win.size > 1 else 1.0
    omega = 2.0 * math.pi * frequency_hz
    flags = {fl for fl in rig_flags if fl in ("slack", "clipped")}

    finite = np.all(np.isfinite(y_win), axis=1) & np.isfinite(t_win)
    if not finite.all():
        flags.add("nan")
    period = fs / frequency_hz
    if finite.sum() < max(4 * s.harmonics + 4, 2 * period):
        nan = {k: math.nan for k in names}
        return StepEstimate(
            frequency_hz,
            {k: complex(math.nan, math.nan) for k in names},
            {k: math.inf for k in names},
            nan,
            nan,
            int(finite.sum()),
            float(t_win[0]) if t_win.size else math.nan,
            float(t_win[-1]) if t_win.size else math.nan,
            tuple(sorted(flags | {"short"})),
        )
    t, y = t_win, y_win
    if not finite.all():  # drop missing samples; no steady-state test on a gappy step
        t, y = t_win[finite], y_win[finite]
    bounds = _segments(t.size, period, s, fs) if finite.all() else [0, t.size]
    design = _Design(t, y, omega, s.harmonics, bounds)
    first = 0
    if len(bounds) > 2:
        first, settled = _steady_start(design, frequency_hz, fs, s)
        if not settled:
            flags.add("unsettled")
    fit = design.fit_from(first)
    residual = design.residual_from(first, fit)
    t = t[bounds[first] :]
    if not finite.all():  # spectral noise estimate needs a regular grid: put zeros in the gaps
        full = np.zeros((t_win.size, y.shape[1]))
        full[finite] = residual
        residual = full
    noise = _local_noise(residual, frequency_hz, fs, s) * (residual.shape[0] / max(t.size, 1))
    h, sigma = _frf(fit, noise)
    y = y[bounds[first] :]
    top = min(5, s.harmonics)
    harm = np.sqrt(np.sum(np.abs(fit.phasors[1:top, 1:]) ** 2, axis=0))
    thd = 100.0 * harm / np.maximum(np.abs(fit.phasors[0, 1:]), 1e-300)
    if tension_key in outputs:
        col = 1 + names.index(tension_key)
        if np.nanmin(y[:, col]) < s.slack_threshold_n:
            flags.add("slack")
    for col in range(1, y.shape[1]):
        if _clipped(y[:, col], omega, fs):
            flags.add("clipped")
    snr = 20.0 * np.log10(np.maximum(np.abs(h), 1e-300) / np.maximum(sigma, 1e-300))
    return StepEstimate(
        frequency_hz=float(frequency_hz),
        values={k: complex(h[i]) for i, k in enumerate(names)},
        sigma={k: float(sigma[i]) for i, k in enumerate(names)},
        snr_db={k: float(snr[i]) for i, k in enumerate(names)},
        thd_pct={k: float(thd[i]) for i, k in enumerate(names)},
        n_used=int(t.size),
        window_start_s=float(t[0]),
        window_stop_s=float(t[-1]),
        flags=tuple(sorted(flags)),
    )
