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

import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field

import numpy as np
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
    """

    def __init__(self, t, y, omega: float, harmonics: int, bounds: list[int]) -> None:
        tau = t - t[0]
        span = max(float(tau[-1]), 1e-12)
        z = np.exp(1j * omega * tau)
        x = np.empty((t.size, 2 + 2 * harmonics))
        x[:, 0] = 1.0
        x[:, 1] = (tau - span / 2) / span
        zh = z
        for h in range(harmonics):
            x[:, 2 + 2 * h] = zh.real
            x[:, 3 + 2 * h] = zh.imag
            if h + 1 < harmonics:
                zh = zh * z
        self.x, self.y = x, y
        self.bounds = bounds
        spans = list(zip(bounds[:-1], bounds[1:], strict=True))
        self.gram = np.array([x[lo:hi].T @ x[lo:hi] for lo, hi in spans])
        self.xty = np.array([x[lo:hi].T @ y[lo:hi] for lo, hi in spans])
        self.yty = np.array([np.sum(y[lo:hi] ** 2, axis=0) for lo, hi in spans])

    def fit_from(self, first: int) -> _Fit:
        """Fit the window from segment ``first`` to the end."""
        gram = self.gram[first:].sum(axis=0)
        xty = self.xty[first:].sum(axis=0)
        chol = scipy.linalg.cho_factor(gram, lower=True)
        coef = scipy.linalg.cho_solve(chol, xty)
        inv = scipy.linalg.cho_solve(chol, np.eye(gram.shape[0]))
        n = self.bounds[-1] - self.bounds[first]
        rss = np.maximum(self.yty[first:].sum(axis=0) - np.sum(coef * xty, axis=0), 0.0)
        return _Fit(coef, float(inv[2, 2] + inv[3, 3]), rss / max(n - gram.shape[0], 1))

    def residual_from(self, first: int, fit: _Fit) -> NDArray[np.float64]:
        lo = self.bounds[first]
        return self.y[lo:] - self.x[lo:] @ fit.coef


@dataclass(frozen=True)
class _Fit:
    """Least-squares fit of one window."""

    coef: NDArray[np.float64]  # (columns, channels)
    var_factor: float  # (X'X)^-1 [cos1, cos1] + [sin1, sin1]
    white_var: NDArray[np.float64]  # residual variance per channel

    @property
    def phasors(self) -> NDArray[np.complex128]:
        """(harmonics, channels): y = Re[(a - j b) e^{j w t}] for a cos + b sin."""
        return self.coef[2::2] - 1j * self.coef[3::2]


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
    w = np.hanning(n)
    spec = np.fft.rfft(residual * w[:, None], axis=0)
    power = np.abs(spec) ** 2 / np.sum(w**2)
    freqs = np.fft.rfftfreq(n, 1.0 / fs)
    df = fs / n
    keep = freqs >= 3 * df  # the DC and drift terms notch the lowest bins
    for h in range(1, 2 * s.harmonics + 1):
        keep &= np.abs(freqs - h * f) > 3 * df
    idx = np.flatnonzero(keep)
    if idx.size < 8:
        return np.sum(residual**2, axis=0) / max(n - 1, 1)
    order = idx[np.argsort(np.abs(freqs[idx] - f), kind="stable")]
    offset = freqs[order] - f
    out = np.empty(power.shape[1])
    k = min(s.noise_bins, order.size)
    for ch in range(power.shape[1]):
        p = power[order[:k], ch]
        if k < 64 or not _curved(offset[:k], p):
            out[ch] = p.mean()
            continue
        # Coloured: a quadratic in frequency through the log-periodogram over half
        # the band, read at f. The log of an exponential variate is biased by
        # Euler's gamma, which is put back.
        half = k // 2
        x = offset[:half] / max(float(np.max(np.abs(offset[:half]))), 1e-300)
        logp = np.log(np.maximum(p[:half], 1e-300))
        basis = np.column_stack([np.ones_like(x), x, x**2])
        coef, *_ = np.linalg.lstsq(basis, logp, rcond=None)
        out[ch] = math.exp(coef[0] + np.euler_gamma)
    return out


def _curved(offset: NDArray[np.float64], p: NDArray[np.float64]) -> bool:
    """Test whether a quadratic in frequency explains the bins' power better than chance.

    Every other bin is used: neighbouring bins of a Hann periodogram are
    correlated, which would make the F test see colour in white noise.
    """
    offset, p = offset[::2], p[::2]
    x = offset / max(float(np.max(np.abs(offset))), 1e-300)
    basis = np.column_stack([np.ones_like(x), x, x**2])
    coef, *_ = np.linalg.lstsq(basis, p, rcond=None)
    rss_flat = float(np.sum((p - p.mean()) ** 2))
    rss_quad = float(np.sum((p - basis @ coef) ** 2))
    k = p.shape[0]
    f_stat = (rss_flat - rss_quad) / 2.0 / max(rss_quad / (k - 3), 1e-300)
    # a strict level: periodogram bins are heavy-tailed, not Gaussian
    return bool(f_stat > scipy.stats.f.isf(1e-4, 2, k - 3))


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
    limit = scipy.stats.chi2.isf(s.false_alarm, 2 * n_out)

    def agree(a: int, b: int, level: float = limit) -> bool:
        (ha, sa), (hb, sb) = h[a], h[b]
        var = np.maximum(sb**2 - sa**2, 1e-3 * sb**2)
        return float(np.sum(np.abs(ha - hb) ** 2 / np.maximum(var, 1e-300))) < level

    # Dropping a steady segment costs a little precision; flagging a steady step
    # costs the whole point: the flag takes ten times stronger evidence.
    settled = agree(last, late, scipy.stats.chi2.isf(s.false_alarm / 10, 2 * n_out))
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
    """Flat tops longer than quantisation of a smooth peak explains."""
    finite = values[np.isfinite(values)]
    if finite.size < 8:
        return False
    levels = np.unique(finite)
    lsb = float(np.min(np.diff(levels))) if levels.size > 1 else 0.0
    amp = 0.5 * float(levels[-1] - levels[0])
    if amp <= 0 or lsb <= 0:
        return amp <= 0
    expected = 2.0 * math.sqrt(2.0 * lsb / amp) * fs / omega  # samples within 1 LSB of a peak
    for level in (levels[0], levels[-1]):
        at = np.concatenate(([False], values == level, [False]))
        edges = np.flatnonzero(np.diff(at.astype(np.int8)))
        runs = edges[1::2] - edges[::2]
        if runs.size and runs.max() > 3 * expected + 3:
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
