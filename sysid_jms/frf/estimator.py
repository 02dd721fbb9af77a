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


def _unit_phasors(n: int, omega_dt: float) -> NDArray[np.complex128]:
    """``exp(1j * omega_dt * k)`` for ``k = 0 .. n-1``, from two short exponentials.

    A block of about sqrt(n) samples is rotated once per block: 2 sqrt(n)
    complex exponentials and one product instead of n exponentials (the
    costliest part of a phasor estimate), with the same rounding.
    """
    m = max(1, math.isqrt(n))
    inner = np.exp(1j * omega_dt * np.arange(m))
    outer = np.exp(1j * (omega_dt * m) * np.arange(-(-n // m)))
    return np.multiply.outer(outer, inner).reshape(-1)[:n]


class _Design:
    """Regression basis of one window, with normal equations summed per segment.

    Rows of the basis: DC, a linear drift, then cos and sin of each harmonic.
    The normal equations of any run of segments are sums of the segments' own,
    so the fit of every window that starts at a segment boundary costs one pass.

    On a uniform time grid a segment's basis is the first segment's, rotated
    (each harmonic's cos/sin pair by its phase at the segment's start) and
    shifted (the drift row): its Gram matrix is that rotation applied to one
    Gram matrix, which spares a pass of ``X X'`` over the data.

    Parameters
    ----------
    tau : ndarray
        Sample times from the window's first sample [s].
    y : ndarray
        (channels, samples), C-ordered.
    dt : float or None
        The sample interval when the samples lie on a uniform grid, else None.
    grid : ndarray or None
        The samples' indices on that grid when some are missing; None when
        they are all there.
    """

    def __init__(
        self,
        tau: NDArray[np.float64],
        y: NDArray[np.float64],
        omega: float,
        harmonics: int,
        bounds: list[int],
        *,
        dt: float | None,
        grid: NDArray[np.intp] | None = None,
    ) -> None:
        self.y, self.omega, self.harmonics, self.bounds = y, omega, harmonics, bounds
        self.span = max(float(tau[-1]), 1e-12)
        self.xt = xt = self._basis(tau, dt, grid)
        spans = list(zip(bounds[:-1], bounds[1:], strict=True))
        xty = np.array([xt[:, lo:hi] @ y[:, lo:hi].T for lo, hi in spans])
        if dt is not None and grid is None and len(spans) > 1:
            gram = self._rotated_grams(dt)
        else:
            gram = np.array([xt[:, lo:hi] @ xt[:, lo:hi].T for lo, hi in spans])
        # suffix sums: the normal equations of the window from segment j to the end
        self.gram = np.cumsum(gram[::-1], axis=0)[::-1]
        self.xty = np.cumsum(xty[::-1], axis=0)[::-1]

    @property
    def n_columns(self) -> int:
        return 2 + 2 * self.harmonics

    def _basis(self, tau, dt, grid) -> NDArray[np.float64]:
        xt = np.empty((self.n_columns, tau.size))
        xt[0] = 1.0
        xt[1] = (tau - self.span / 2) / self.span
        if dt is None:
            z = np.exp(1j * self.omega * tau)
        elif grid is None:
            z = _unit_phasors(tau.size, self.omega * dt)
        else:
            z = _unit_phasors(int(grid[-1]) + 1, self.omega * dt)[grid]
        zh = z
        for h in range(self.harmonics):
            xt[2 + 2 * h] = zh.real
            xt[3 + 2 * h] = zh.imag
            if h + 1 < self.harmonics:
                zh = zh * z
        return xt

    def _rotated_grams(self, dt: float) -> NDArray[np.float64]:
        """Gram matrix of each segment: the first directly, the rest (of one length) rotated."""
        bounds, xt = self.bounds, self.xt
        length = bounds[2] - bounds[1]
        if any(hi - lo != length for lo, hi in zip(bounds[1:-1], bounds[2:], strict=True)):
            return np.array(
                [xt[:, lo:hi] @ xt[:, lo:hi].T for lo, hi in zip(bounds, bounds[1:], strict=False)]
            )
        out = np.empty((len(bounds) - 1, self.n_columns, self.n_columns))
        out[0] = xt[:, : bounds[1]] @ xt[:, : bounds[1]].T
        template = xt[:, :length] @ xt[:, :length].T
        m = self._shifts(np.asarray(bounds[1:-1]) * dt)
        out[1:] = m @ template @ m.transpose(0, 2, 1)
        return out

    def _shifts(self, tau0: NDArray[np.float64]) -> NDArray[np.float64]:
        """M (one per start) with basis(tau0 + tau) = M @ basis(tau) for every tau."""
        c, nh = self.n_columns, self.harmonics
        turn = np.exp(1j * np.multiply.outer(tau0, self.omega * np.arange(1, nh + 1)))
        cos, sin = turn.real, turn.imag
        m = np.zeros((tau0.size, c * c))
        i = 2 + 2 * np.arange(nh)  # flat positions of each rotation block's entries
        m[:, i * c + i], m[:, i * c + i + 1] = cos, -sin
        m[:, (i + 1) * c + i], m[:, (i + 1) * c + i + 1] = sin, cos
        m[:, 0] = m[:, c + 1] = 1.0
        m[:, c] = tau0 / self.span
        return m.reshape(tau0.size, c, c)

    def fit(self, firsts: NDArray[np.intp]) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
        """Fit the windows from each segment in ``firsts`` to the end.

        Returns the coefficients (windows, columns, channels) and each window's
        variance factor ``(X X')^-1 [cos1, cos1] + [sin1, sin1]``.
        """
        inv = np.linalg.inv(self.gram[firsts])  # 12 x 12, symmetric positive definite
        return inv @ self.xty[firsts], inv[:, 2, 2] + inv[:, 3, 3]

    def residual(self, first: int, coef: NDArray[np.float64]) -> NDArray[np.float64]:
        """Residual (channels, samples) of ``coef`` over the window from segment ``first``."""
        lo = self.bounds[first]
        return self.y[:, lo:] - coef.T @ self.xt[:, lo:]


def _phasors(coef: NDArray[np.float64]) -> NDArray[np.complex128]:
    """(..., harmonics, channels): y = Re[(a - j b) e^{j w t}] for a cos + b sin."""
    return coef[..., 2::2, :] - 1j * coef[..., 3::2, :]


@functools.lru_cache(maxsize=64)
def _hann(n: int) -> tuple[NDArray[np.float64], float]:
    """Return the Hann window of ``n`` samples, read-only, and its power ``w . w``."""
    w = np.hanning(n)
    w.setflags(write=False)
    return w, float(np.dot(w, w))


@functools.lru_cache(maxsize=256)
def _chi2_isf(level: float, dof: int) -> float:
    return float(scipy.stats.chi2.isf(level, dof))


@functools.lru_cache(maxsize=256)
def _f_isf(level: float, dfn: int, dfd: int) -> float:
    return float(scipy.stats.f.isf(level, dfn, dfd))


def _nearest_run(offset: NDArray[np.float64], k: int) -> int:
    """Start of the ``k`` consecutive entries of sorted ``offset`` nearest zero."""
    if k >= offset.size:
        return 0
    return int(np.argmin(np.maximum(-offset[: offset.size - k + 1], offset[k - 1 :])))


def _quadratic_fit(offset: NDArray[np.float64], values: NDArray[np.float64]):
    """Least-squares quadratic in ``offset`` through each row of ``values``.

    Returns the coefficients (3, rows) of 1, x, x^2 with x = offset scaled onto
    [-1, 1] (``offset`` is sorted), and the normal equations' right-hand side.
    """
    x = offset / max(-float(offset[0]), float(offset[-1]), 1e-300)
    basis = np.empty((3, x.size))
    basis[0], basis[1] = 1.0, x
    np.multiply(x, x, out=basis[2])
    rhs = basis @ values.T  # (3, rows)
    # the 3 x 3 normal matrix (well scaled on [-1, 1]) inverted by its adjugate
    (a, b, c), (_, d, e), (_, _, f) = (basis @ basis.T).tolist()
    cof = (d * f - e * e, c * e - b * f, b * e - c * d, a * f - c * c, b * c - a * e, a * d - b * b)
    det = a * cof[0] + b * cof[1] + c * cof[2]
    inv = (
        np.array([[cof[0], cof[1], cof[2]], [cof[1], cof[3], cof[4]], [cof[2], cof[4], cof[5]]])
        / det
    )
    return inv @ rhs, rhs


def _local_noise(residual: NDArray[np.float64], f: float, fs: float, s: EstimatorSettings):
    """Noise variance per channel, white-equivalent, of the residual's spectrum at ``f``.

    The Hann-windowed periodogram of the residual (channels, samples) is read
    in the ``noise_bins`` bins nearest ``f`` (bins near DC and near harmonics
    of ``f`` left out), and their mean is the estimate. When a quadratic in
    frequency fits those bins better than chance allows (F test), the spectrum
    is coloured across the band, and a quadratic through the log-periodogram of
    the nearer half of the band, read at ``f``, is the estimate instead.
    """
    n = residual.shape[1]
    n_fft = scipy.fft.next_fast_len(n, real=True)
    df = fs / n_fft
    # candidate bins: a contiguous band around f, wide enough for the exclusions
    centre = int(round(f / df))
    reach = s.noise_bins + 8 * s.harmonics * max(1, int(math.ceil(n_fft / n)))
    lo = max(3 * n_fft // n, centre - reach)
    hi = min(n_fft // 2, centre + reach)
    if hi - lo < 16:
        return np.einsum("ij,ij->i", residual, residual) / max(n - 1, 1)
    guard = 3 * fs / n  # bins spread by the window and the fitted terms
    freqs = np.arange(lo, hi + 1) * df
    # a bin is near some harmonic 1..2H when it is near the nearest one
    nearest = np.minimum(np.maximum(np.rint(freqs / f), 1.0), 2.0 * s.harmonics) * f
    keep = np.abs(freqs - nearest) > guard
    idx = np.flatnonzero(keep)
    if idx.size < 16:
        return np.einsum("ij,ij->i", residual, residual) / max(n - 1, 1)
    k = min(s.noise_bins, idx.size)
    offset = freqs[idx] - f  # increasing
    start = _nearest_run(offset, k)
    offset, bins = offset[start : start + k], idx[start : start + k] + lo
    w, w_power = _hann(n)
    spec = scipy.fft.rfft(residual * w, n=n_fft, axis=-1)[:, bins]
    p = (spec.real**2 + spec.imag**2) / w_power
    out = p.sum(axis=1) / k
    if k < 64:
        return out
    curved = _curved(offset, p)
    if curved.any():
        # Coloured: a quadratic in frequency through the log-periodogram over the
        # nearer half of the band, read at f. The log of an exponential variate is
        # biased by Euler's gamma, which is put back.
        half = k // 2
        j = _nearest_run(offset, half)
        logp = np.log(np.maximum(p[curved, j : j + half], 1e-300))
        coef, _ = _quadratic_fit(offset[j : j + half], logp)
        out[curved] = np.exp(coef[0] + np.euler_gamma)
    return out


def _curved(offset: NDArray[np.float64], p: NDArray[np.float64]) -> NDArray[np.bool_]:
    """Test, per channel, whether a quadratic in frequency explains the bins' power.

    Every other bin is used: neighbouring bins of a Hann periodogram are
    correlated, which would make the F test see colour in white noise; and the
    level is strict, as periodogram bins are heavy-tailed, not Gaussian.
    """
    p = p[:, ::2]
    k = p.shape[1]
    coef, rhs = _quadratic_fit(offset[::2], p)
    quad = np.sum(coef * rhs, axis=0)  # power the quadratic explains (with the mean)
    explained = quad - rhs[0] ** 2 / k  # ... beyond the mean
    rss_quad = np.maximum(np.einsum("ij,ij->i", p, p) - quad, 0.0)
    f_stat = explained / 2.0 / np.maximum(rss_quad / (k - 3), 1e-300)
    return f_stat > _f_isf(1e-4, 2, k - 3)


def _frf(phasor: NDArray[np.complex128], var_factor, noise_var: NDArray[np.float64]):
    """FRF of each output (channels 1..) and its sigma, command noise included.

    ``phasor`` holds the fundamental phasors (..., channels), ``var_factor``
    the windows' variance factors (...).
    """
    u = phasor[..., :1]
    h = phasor[..., 1:] / u
    var_factor = np.asarray(var_factor)[..., None]
    var = var_factor * (noise_var[1:] + np.abs(h) ** 2 * noise_var[0]) / np.abs(u) ** 2
    return h, np.sqrt(var)


def _segments(n: int, period: float, s: EstimatorSettings, fs: float) -> list[int]:
    """Boundaries of test segments of whole periods, aligned to the end; [0, n] if too few."""
    per_segment = max(1, math.ceil(s.segment_min_s * fs / period - 1e-9))
    length = int(round(per_segment * period))
    k = min(s.max_segments, n // max(length, 1))
    if k < s.min_segments:
        return [0, n]
    return [0] + [n - (k - i) * length for i in range(1, k + 1)]


def _steady_start(design: _Design, frequency_hz: float, fs: float, s: EstimatorSettings):
    """Find the steady state: its first segment, whether the step's end is steady, its fit.

    Returns ``first, settled, coef, var_factor, noise``: the fit of the window
    from segment ``first`` and the noise level, judged near ``f`` over the
    last third of the step.
    """
    k = len(design.bounds) - 1
    n_ref = math.ceil(k / 3)
    last = k - n_ref  # latest start tested: the last third
    late = k - max(1, n_ref // 2)  # the last sixth, to check the last third
    coef, var_factor = design.fit(np.r_[np.arange(last + 1), late])
    noise = _local_noise(design.residual(last, coef[last]), frequency_hz, fs, s)
    h, sigma = _frf(_phasors(coef)[:, 0, :], var_factor, noise)
    var = sigma**2
    n_out = h.shape[1]
    # stat[a, b]: chi-square of the nested estimates from starts a < b (a the longer window)
    dv = var[None] - var[:, None]
    dv = np.maximum(np.maximum(dv, 1e-3 * var[None]), 1e-300)
    stat = np.triu(np.sum(np.abs(h[:, None] - h[None]) ** 2 / dv, axis=-1), 1)
    # Dropping a steady segment costs a little precision; flagging a steady step
    # costs the whole point: the flag takes ten times stronger evidence.
    settled = bool(stat[last, -1] < _chi2_isf(s.false_alarm / 10, 2 * n_out))
    # each start must agree with every later start up to the last third
    agrees = stat[:last, : last + 1].max(axis=1) < _chi2_isf(s.false_alarm, 2 * n_out)
    bad = np.flatnonzero(~agrees)
    first = int(bad[-1]) + 1 if bad.size else 0
    if first > 0:
        first = min(first + 1, last)
    return first, settled, coef[first], float(var_factor[first]), noise


def _longest_run(at: NDArray[np.intp]) -> int:
    """Longest run of consecutive integers in the sorted ``at``."""
    if at.size == 0:
        return 0
    if at.size == 1:
        return 1
    edges = np.flatnonzero(np.diff(at) != 1)  # a run ends at each edge, and at the end
    return int(np.max(np.diff(edges, prepend=-1, append=at.size - 1)))


def _clipped(rows: NDArray[np.float64], omega: float, fs: float) -> bool:
    """Find, in any row, flat tops longer than quantisation of a smooth peak explains."""
    if rows.shape[1] < 8:
        return False
    tops, bottoms = rows.max(axis=1), rows.min(axis=1)
    for row, top, bottom in zip(rows, tops, bottoms, strict=True):
        if top <= bottom:
            return True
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
    a, b = planned if planned is not None else (0, t_all.size)
    t_win = t_all[a:b]
    y_win = np.empty((1 + len(names), t_win.size))  # (channels, samples)
    for row, values in enumerate((command, *(outputs[k] for k in names))):
        y_win[row] = np.asarray(values, dtype=float)[a:b]
    n_win = t_win.size
    fs = (n_win - 1) / (t_win[-1] - t_win[0]) if n_win > 1 else 1.0
    omega = 2.0 * math.pi * frequency_hz
    flags = {fl for fl in rig_flags if fl in ("slack", "clipped")}

    complete = bool(np.isfinite(y_win).all() and np.isfinite(t_win).all())
    finite = None if complete else np.isfinite(y_win).all(axis=0) & np.isfinite(t_win)
    if finite is not None:
        flags.add("nan")
    n_finite = n_win if finite is None else int(finite.sum())
    period = fs / frequency_hz
    if n_finite < max(4 * s.harmonics + 4, 2 * period):
        nan = {k: math.nan for k in names}
        return StepEstimate(
            frequency_hz,
            {k: complex(math.nan, math.nan) for k in names},
            {k: math.inf for k in names},
            nan,
            nan,
            n_finite,
            float(t_win[0]) if n_win else math.nan,
            float(t_win[-1]) if n_win else math.nan,
            tuple(sorted(flags | {"short"})),
        )
    dt = 1.0 / fs
    uniform = n_win > 2 and float(np.max(np.abs(np.diff(t_win) - dt))) <= 1e-9 * dt
    if finite is None:
        t, y, grid = t_win, y_win, None
        bounds = _segments(n_win, period, s, fs)
    else:  # drop missing samples; no steady-state test on a gappy step
        keep = np.flatnonzero(finite)
        t, y, grid = t_win[keep], y_win[:, keep], keep - keep[0]
        bounds = [0, t.size]
    design = _Design(t - t[0], y, omega, s.harmonics, bounds, dt=dt if uniform else None, grid=grid)
    first = 0
    if len(bounds) > 2:
        first, settled, coef, var_factor, noise = _steady_start(design, frequency_hz, fs, s)
        if not settled:
            flags.add("unsettled")
    else:
        coefs, var_factors = design.fit(np.array([0]))
        coef, var_factor = coefs[0], float(var_factors[0])
        residual = design.residual(0, coef)
        if finite is not None:  # the spectral noise estimate needs a regular grid: zeros in gaps
            full = np.zeros((y.shape[0], n_win))
            full[:, finite] = residual
            residual = full
        noise = _local_noise(residual, frequency_hz, fs, s) * (n_win / t.size)
    phasors = _phasors(coef)
    h, sigma = _frf(phasors[0], var_factor, noise)
    t, y = t[bounds[first] :], y[:, bounds[first] :]
    top = min(5, s.harmonics)
    harm = np.sqrt(np.sum(np.abs(phasors[1:top, 1:]) ** 2, axis=0))
    thd = 100.0 * harm / np.maximum(np.abs(phasors[0, 1:]), 1e-300)
    if tension_key in outputs and float(y[1 + names.index(tension_key)].min()) < (
        s.slack_threshold_n
    ):
        flags.add("slack")
    if _clipped(y[1:], omega, fs):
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
