"""The transient test: a lightly damped mode's ringing near f, which the nested-window test misses.

A mode of damping ratio 0.01-0.05 driven at or near its resonance from rest
rings at (nearly) the excitation frequency, and its ringing decays over
seconds. The regression takes it as a slowly changing phasor: nested
estimates from later starts drift only slowly towards the steady state, and
the shorter windows' larger sigma hides that drift (``steady.py``). This
module fits the ringing itself: a decaying pair

    e^{-s (t - t0)} [cos, sin](2 pi f_d t),   f_d = f + d,

added to the regression, over a grid of decay rates ``s`` and frequency
offsets ``d`` near f. For each output and grid point it takes

* the pair's significance, a chi-square with 2 dof (its coefficient against
  the coloured-noise level at f, the FRF's error ``dY - H dU`` with its
  cross terms, as ``steady.py`` takes it), and
* the shift that including the pair causes in the window's fundamental: the
  pair's fitted amplitude times the window's mean of its envelope, relative
  to the window's sigma.

The grid point that fits best (largest chi-square; then refined on a grid
four times finer) is the mode. It counts only when it is a lightly damped
mode near f (not one of the grid's guard points, faster or further from f:
a broadband settling, which the nested-window test judges) and significant
beyond the grid's Bonferroni bound (``LEVEL`` 1e-3 per output over the grid's
points). Its shift then decides: an unflagged bias of b sigma lifts the mean
of |e|^2 / sigma^2 by b^2, so a shift above ``MOVE`` (0.25 sigma, +0.06)
moves the window to the earliest start (up to the last third) where every
output's shift is below it, or else below ``MATERIAL`` (0.5 sigma, +0.25,
the calibration goal's 1.25); where no start is, the outputs above
``MATERIAL`` are ``unsettled``.

The pair is fitted twice: over the chosen window (no extrapolation: this
catches a ringing off f, which the window itself separates from the
fundamental) and over the whole planned window (a ringing at f is told from
the fundamental only by its decay, and the window alone is too short to see
it). The whole-window fit extrapolates, so it is trusted only when the one
mode explains the whole window: with it taken out, the nested-window test
must accept the planned start. A rig settling several modes at once (faster,
further from f) fails that, and is left to the nested-window test.

The fits are made in complex baseband: the residual times ``2 e^{-j w t}``,
summed over short blocks (about 128 per step, each within a segment), on
which the pair's phasor is smooth. The blocks' sums of the basis are part of
the step's plan, so the data cost is one pass over the samples.
"""

from __future__ import annotations

import math
from collections.abc import Callable

import numpy as np
from numpy.typing import NDArray

from .settings import EstimatorSettings
from .steady import Plan, accepted_start, critical_value, nested_frf

__all__ = ["GRID_DECAYS", "GRID_OFFSETS", "MATERIAL", "MOVE", "ringing_start"]

#: Decay rates s of the grid, times the fitted span's length (steps of sqrt 2).
GRID_DECAYS: tuple[float, ...] = tuple(2.0 ** (k / 2.0) for k in range(-2, 13))
#: Frequency offsets d of the grid, times the span's length (in bins).
GRID_OFFSETS: tuple[float, ...] = tuple(k / 2.0 for k in range(-24, 25))
#: The best grid point is refined on a grid this much finer, over one step either way.
REFINE = 4
#: The inner grid, a lightly damped mode near f: s L and |d| L at most these.
INNER_DECAY, INNER_OFFSET = 16.0, 10.0
#: A shift above this fraction of sigma is material (a bias of b sigma adds b^2 to the calibration).
MATERIAL = 0.5
#: A shift above this fraction of sigma moves the window, if a later start is below it.
MOVE = 0.25
#: Family-wise false-alarm probability of the pair's significance, per output and span.
LEVEL = 1e-3
#: Largest product (rows x columns x inner) handed to BLAS at once: OpenBLAS threads larger
#: ones (from about 65 536), which on a loaded machine is slower by orders of magnitude.
SINGLE_THREAD = 40_000


def _pairs(w, tb, rates, offsets):
    """Give the decaying pairs' part that depends on the blocks only, not on the data.

    ``w``, ``tb``: the blocks' lengths (samples) and centres [s]; ``rates``
    (R,) [1/s] and ``offsets`` (D,) [rad/s], evenly spaced. Returns each
    rate's decay over the blocks (R, blocks), each offset's turns,
    conjugated (D, blocks), and the pairs' norms (R, D), less their mean
    over the span (which the fundamental takes).
    """
    decay = np.exp(-rates[:, None] * tb[None, :])  # (R, blocks)
    # offset a G + b (G of them a group) as the group's turn times the offset's
    # within it (a complex exp is slow)
    count = offsets.size
    group = max(1, math.isqrt(count))
    step = offsets[1] - offsets[0] if count > 1 else 0.0
    within = np.exp(-1j * (step * np.arange(group))[:, None] * tb[None, :])
    starts = np.exp(-1j * (offsets[0] + step * group * np.arange(-(-count // group)))[:, None] * tb)
    turn = (starts[:, None, :] * within[None, :, :]).reshape(-1, tb.size)[:count]
    mean = _products(w[None, :] * decay, turn)  # (R, D)
    energy = (decay**2 @ w)[:, None]
    norm = energy - np.abs(mean) ** 2 / w.sum()
    return decay, turn, np.maximum(norm, 1e-9 * energy)


def _products(weighted, turn):
    """``weighted @ turn.T`` in products small enough that BLAS keeps them on one thread.

    (A threaded call on a busy machine costs a thousand times these sums:
    15 ms against 20 us.)
    """
    chunk = max(1, SINGLE_THREAD // (turn.size))
    if weighted.shape[0] <= chunk:
        return weighted @ turn.T
    return np.concatenate(
        [weighted[i : i + chunk] @ turn.T for i in range(0, weighted.shape[0], chunk)]
    )


def _surface(e, pairs, sample_var):
    """Chi-square (2 dof) and correlation of each output's baseband with each decaying pair.

    ``e`` (outputs, blocks) and the pairs (:func:`_pairs`: R rates, D
    offsets) give ``chi`` and ``corr`` (outputs, R, D) and the pairs' norms
    (R, D). ``sample_var`` (outputs, D): the noise level of one sample at
    each offset (a coloured spectrum is not flat across them).
    """
    decay, turn, norm = pairs
    # (outputs R, blocks): each output's baseband under each decay
    weighted = (e[:, None, :] * decay[None, :, :]).reshape(-1, decay.shape[1])
    corr = _products(weighted, turn).reshape(e.shape[0], *norm.shape)  # (outputs, R, D)
    chi = 2.0 * (corr.real**2 + corr.imag**2) / (norm[None] * sample_var[:, None, :])
    return chi, corr, norm


def _best_pair(e, w, tb, span_s, sample_var, critical, grid=None):
    """Find the best-fitting decaying pair of each output over the grid, from baseband block sums.

    The grid's best point is refined on a finer grid around it when it is
    near significance (above half ``critical``; the significance is judged on
    the coarse grid's count of points).

    Parameters
    ----------
    e : ndarray
        (outputs, blocks), complex: block sums of the FRF error's baseband.
    w, tb : ndarray
        Block lengths (samples) and centres [s] from the span's start.
    span_s : float
    sample_var : callable
        ``sample_var(offsets)``: (outputs, len), E|e|^2 of one sample at each
        angular offset [rad/s] from f.
    critical : float
        The significance's bound.
    grid : tuple, optional
        The grid's pairs (:func:`_pairs`), if at hand.

    Returns
    -------
    chi, amplitude, rate, offset, inner : ndarray
        Per output: the best fit's chi-square (2 dof), its complex amplitude at
        the span's start, decay rate [1/s], angular offset [rad/s], and
        whether it is an inner grid point (a lightly damped mode near f).
    """
    decays, bins = np.array(GRID_DECAYS), np.array(GRID_OFFSETS)
    rates, offsets = decays / span_s, 2.0 * math.pi * bins / span_s
    chi, corr, norm = _surface(
        e, grid if grid is not None else _pairs(w, tb, rates, offsets), sample_var(offsets)
    )
    at = chi.reshape(chi.shape[0], -1).argmax(axis=1)
    ri, di = np.unravel_index(at, chi.shape[1:])
    inner = (decays[ri] <= INNER_DECAY) & (np.abs(bins[di]) <= INNER_OFFSET)
    fine = np.arange(-REFINE, REFINE + 1) / REFINE
    step_r, step_d = math.log(decays[1] / decays[0]), offsets[1] - offsets[0]
    out = np.empty((5, e.shape[0]), dtype=complex)
    for i in range(e.shape[0]):
        j, k = ri[i], di[i]
        out[:, i] = chi[i, j, k], corr[i, j, k] / norm[j, k], rates[j], offsets[k], inner[i]
        if chi[i, j, k] < 0.5 * critical:
            continue
        r = rates[ri[i]] * np.exp(step_r * fine)
        d = offsets[di[i]] + step_d * fine
        c, fc, fn = _surface(e[i : i + 1], _pairs(w, tb, r, d), sample_var(d)[i : i + 1])
        j, k = np.unravel_index(int(c[0].argmax()), fn.shape)
        out[:, i] = c[0, j, k], fc[0, j, k] / fn[j, k], r[j], d[k], inner[i]
    return out[0].real, out[1], out[2].real, out[3].real, out[4].real > 0


def _coarse_pairs(p: Plan, k0: int, w, tb, span_s):
    """Give the grid's pairs (:func:`_pairs`) from segment ``k0`` on, kept in the plan.

    The steps that share a plan share their rate to 12 digits (its key):
    the pairs of the first one's rate serve all of them, to rounding.
    """
    rates = np.array(GRID_DECAYS) / span_s
    offsets = 2.0 * math.pi * np.array(GRID_OFFSETS) / span_s
    return p.memoized(("pairs", k0, 0), lambda: _pairs(w, tb, rates, offsets))


def _shifts(amp, rate, offset, w, tb, starts):
    """Return (starts, outputs): each pair's mean phasor over the blocks from each start on."""
    g = amp[:, None] * np.exp((-rate[:, None] + 1j * offset[:, None]) * tb[None, :]) * w
    tail = np.cumsum(g[:, ::-1], axis=1)[:, ::-1]
    count = np.cumsum(w[::-1])[::-1]
    return (tail[:, starts] / count[starts]).T


def ringing_start(
    p: Plan,
    y: NDArray[np.float64],
    coefs: NDArray[np.float64],
    first: int,
    spectrum: NDArray[np.complex128],
    fs: float,
    s: EstimatorSettings,
    colour: Callable[[NDArray[np.float64]], NDArray[np.float64]] | None = None,
    dof: float = math.inf,
    frf: tuple | None = None,
) -> tuple[int, NDArray[np.bool_]]:
    """Judge the window from segment ``first`` for a lightly damped mode's ringing.

    Parameters
    ----------
    p : Plan
        The step's plan (testable).
    y : ndarray
        (channels, samples): the command, then the outputs.
    coefs : ndarray
        (tested, columns, channels): the nested windows' fits.
    first : int
        The window's first segment, from the nested-window test.
    spectrum : ndarray
        (channels, channels): the noise's cross-spectral matrix at f.
    fs : float
        Sample rate [Hz].
    s : EstimatorSettings
    colour : callable, optional
        ``colour(d_hz)``: (channels, len), the noise spectrum at ``f + d_hz``
        relative to its value at f (:meth:`.noise.LocalNoise.colour_at`);
        default flat. The pairs' significance takes the level at their own
        frequency: on a steep spectrum (AR(0.95), 1/f, short steps) the level
        at f is too low for a pair 10 bins below it.
    dof : float, optional
        The spectrum's degrees of freedom (:func:`.steady.critical_value`).
    frf : tuple, optional
        :func:`.steady.nested_frf` of ``coefs`` and ``spectrum``, if at hand.

    Returns
    -------
    first : int
        The window's first segment: later if that start leaves no material
        ringing.
    ringing : ndarray of bool
        Per output: a material ringing in the window.
    """
    baseband = 2.0 * np.add.reduceat(y * p.demod, p.edges[:-1], axis=1)
    h, u, var, level = nested_frf(p, coefs, spectrum) if frf is None else frf
    n_out = h.shape[1]
    w = np.diff(p.edges).astype(float)
    centres = (p.edges[:-1] + p.edges[1:] - 1) / (2.0 * fs)
    critical = critical_value(LEVEL / (len(GRID_DECAYS) * len(GRID_OFFSETS) * n_out), dof)
    per = p.per_segment
    starts = np.arange(first, p.last + 1)
    worst = np.zeros((starts.size, n_out))  # |shift| / sigma of each start and output
    for k0 in (first, 0) if first else (0,):
        b0 = k0 * per
        resid = baseband[:, b0:] - coefs[k0].T @ p.basis_blocks[:, b0:]
        e = (resid[1:] - h[k0][:, None] * resid[:1]) / u[k0]
        tb = centres[b0:] - p.edges[b0] / fs
        span_s = float(w[b0:].sum()) / fs
        at_f = 4.0 * level / abs(u[k0]) ** 2

        def sample_var(offsets, at_f=at_f):
            if colour is None:
                return np.repeat(at_f[:, None], offsets.size, axis=1)
            return at_f[:, None] * colour(offsets / (2.0 * math.pi))[1:]

        grid = _coarse_pairs(p, k0, w[b0:], tb, span_s)
        chi, amp, rate, offset, inner = _best_pair(
            e, w[b0:], tb, span_s, sample_var, critical, grid
        )
        hit = inner & (chi > critical)
        if not hit.any():
            continue
        amp = np.where(hit, amp, 0.0)
        if k0 != first:
            # The whole window's fit extrapolates the mode into the window: only
            # if it explains the nested estimates, from the planned start on.
            corrected = h - _shifts(amp, rate, offset, w[b0:], tb, p.tested * per - b0)
            if accepted_start(p, corrected, var, s, dof)[0] != 0:
                continue
        shift = _shifts(amp, rate, offset, w[b0:], tb, (starts - k0) * per)
        worst = np.maximum(worst, np.abs(shift) / np.sqrt(var[starts]))
    if worst[0].max() <= MOVE:
        return first, np.zeros(n_out, dtype=bool)
    for bound in (MOVE, MATERIAL):
        ok = np.flatnonzero(worst.max(axis=1) <= bound)
        if ok.size:
            return int(starts[ok[0]]), np.zeros(n_out, dtype=bool)
    return first, worst[0] > MATERIAL
