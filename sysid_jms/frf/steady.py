"""The steady-state test: where in a step the response has settled.

The planned window is cut into segments of whole periods (at least
``segment_min_s`` each, at most ``max_segments``), aligned to the end of the
step. The FRF is estimated from each segment boundary to the end. Two nested
estimates differ only by noise when the earlier part is steady, and the
variance of that difference is the difference of their variances (the longer
window's estimate is the efficient one). A start is accepted when its
estimate agrees, by a chi-square test for each output, with the estimate from
every later start up to the last third. The earliest accepted start, plus
one segment of margin, opens the window. An output whose last third
disagrees with its last sixth (at a hundred times stronger evidence), or that
still changes from the segment just before the last third (so the margin
finds no room), is ``unsettled``.

The variances come from the noise model of the last third's residual, read at
the excitation frequency (command noise and the outputs' correlation with it
included), so coloured noise is judged where it matters.

A step's plan (its basis, segments and the inverse normal equations of each
tested window) depends only on its length, rate, frequency and settings; it is
the estimator's one cache.
"""

from __future__ import annotations

import functools
import math
from dataclasses import dataclass, field
from typing import Any

import numpy as np
from numpy.typing import NDArray

from .regression import SINGLE_THREAD, Basis, make_basis, spd_inverse
from .settings import EstimatorSettings

__all__ = [
    "Plan",
    "accepted_start",
    "critical_value",
    "clear",
    "nested_fits",
    "nested_frf",
    "plan",
    "segments",
    "steady_start",
]

#: Baseband blocks per step (see :mod:`.transient`).
BLOCKS = 128


def segments(n: int, fs: float, f: float, s: EstimatorSettings) -> list[int]:
    """Boundaries of test segments of whole periods, aligned to the end; [0, n] if too few.

    All segments but the first have one length; the first is at least as long.
    """
    period = fs / f
    per_segment = max(1, math.ceil(s.segment_min_s * fs / period - 1e-9))
    length = int(round(per_segment * period))
    k = min(s.max_segments, n // max(length, 1))
    if k < s.min_segments:
        return [0, n]
    return [0] + [n - (k - i) * length for i in range(1, k + 1)]


@dataclass(frozen=True)
class Plan:
    """The data-independent part of a step's analysis on a uniform grid.

    Attributes
    ----------
    basis : Basis
        Over the whole step.
    bounds : tuple of int
        Segment boundaries (see :func:`segments`).
    tested : ndarray of int
        The segments whose starts are tested: 0..``last``, then ``late``.
    last, late : int
        First segment of the last third, and of the last sixth.
    inverse : ndarray
        (tested, columns, columns): inverse normal equations of each tested window.
    edges : ndarray of int
        Edges of the baseband blocks (:mod:`.transient`): ``per_segment``
        equal blocks in each segment.
    per_segment : int
    basis_blocks : ndarray
        (columns, blocks), complex: each block's sum of the basis times
        ``2 e^{-j w t}``.
    demod : ndarray
        (samples,), complex: ``e^{-j w t}`` over the step (the fundamental's
        cosine less j its sine).
    memo : dict
        Data-independent arrays of the tested windows, kept as they are first
        needed: the noise spectra's depletion (:mod:`.depletion`), by window
        and spectrum length; the fundamental's weights' spectral Gram; the
        ringing test's grid of decaying pairs (:mod:`.transient`), by window.
    """

    basis: Basis
    bounds: tuple[int, ...]
    tested: NDArray[np.intp]
    last: int
    late: int
    inverse: NDArray[np.float64]
    edges: NDArray[np.intp] = field(default_factory=lambda: np.zeros(0, np.intp))
    per_segment: int = 0
    basis_blocks: NDArray[np.complex128] = field(default_factory=lambda: np.zeros((0, 0), complex))
    demod: NDArray[np.complex128] = field(default_factory=lambda: np.zeros(0, complex))
    memo: dict[tuple[str, int, int], Any] = field(default_factory=dict, compare=False, repr=False)

    @property
    def testable(self) -> bool:
        """Whether the step has enough segments to test."""
        return len(self.bounds) > 2

    def memoized(self, key: tuple[str, int, int], make):
        """``make()``, kept in :attr:`memo` under ``key``: data-independent arrays (or a tuple)."""
        out = self.memo.get(key)
        if out is None:
            out = make()
            for a in out if isinstance(out, tuple) else (out,):
                a.setflags(write=False)
            self.memo[key] = out
        return out


@functools.lru_cache(maxsize=48)
def plan(n: int, fs: float, f: float, s: EstimatorSettings) -> Plan:
    """Plan a step of ``n`` samples at ``fs`` [Hz] and excitation ``f`` [Hz] (cached)."""
    basis = make_basis(np.arange(n) / fs, 2.0 * math.pi * f, s.harmonics, s.drift_order, fs=fs)
    bounds = segments(n, fs, f, s)
    k = len(bounds) - 1
    if k < 2:
        g = basis.x @ basis.x.T
        inverse = spd_inverse(g)[None]
        return Plan(basis, tuple(bounds), np.array([0]), 0, 0, inverse)
    n_ref = math.ceil(k / 3)
    last, late = k - n_ref, k - max(1, n_ref // 2)
    grams = _segment_sums(basis.x, bounds, basis.x)
    suffix = np.cumsum(grams[::-1], axis=0)[::-1]  # window from segment i to the end
    tested = np.array([*range(last + 1), late])
    inverse = spd_inverse(suffix[tested])
    per = max(1, min(round(BLOCKS / k), bounds[2] - bounds[1]))  # no empty block
    # per equal blocks in each segment (as linspace spaces them, without its end)
    a = np.asarray(bounds[:-1], dtype=float)
    spacing = (np.asarray(bounds[1:], dtype=float) - a) / per
    inner = np.arange(per)[None, :] * spacing[:, None] + a[:, None]
    edges = np.append(inner.round().reshape(-1).astype(np.intp), bounds[-1])
    c = basis.cos(1)
    demod = basis.x[c] - 1j * basis.x[c + 1]
    # the block sums of the basis times 2 e^{-j w t}, in real arithmetic (quicker)
    starts = edges[:-1]
    blocks = 2.0 * np.add.reduceat(basis.x * basis.x[c], starts, axis=1) - 2.0j * np.add.reduceat(
        basis.x * basis.x[c + 1], starts, axis=1
    )
    for a in (tested, inverse, edges, blocks, demod):
        a.setflags(write=False)
    return Plan(basis, tuple(bounds), tested, last, late, inverse, edges, per, blocks, demod)


def clear() -> None:
    """Forget the cached plans."""
    plan.cache_clear()


def _segment_sums(x: NDArray[np.float64], bounds, y: NDArray[np.float64]) -> NDArray[np.float64]:
    """``x_j @ y_j'`` over each segment j: (segments, rows of x, rows of y).

    Each product is summed over blocks of samples small enough for BLAS to
    keep on one thread (:data:`.regression.SINGLE_THREAD`).
    """
    first, length = bounds[1], bounds[2] - bounds[1]
    k = len(bounds) - 1
    block = max(1, SINGLE_THREAD // (x.shape[0] * y.shape[0]))
    out = np.zeros((k, x.shape[0], y.shape[0]))
    for a in range(0, first, block):
        out[0] += x[:, a : min(a + block, first)] @ y[:, a : min(a + block, first)].T
    xs = x[:, first:].reshape(x.shape[0], k - 1, length).transpose(1, 0, 2)
    ys = y[:, first:].reshape(y.shape[0], k - 1, length).transpose(1, 2, 0)
    for a in range(0, length, block):
        out[1:] += np.matmul(xs[:, :, a : a + block], ys[:, a : a + block])
    return out


def nested_fits(p: Plan, y: NDArray[np.float64]) -> NDArray[np.float64]:
    """Coefficients of every tested window (tested, columns, channels)."""
    sums = _segment_sums(p.basis.x, p.bounds, y)
    suffix = np.cumsum(sums[::-1], axis=0)[::-1]
    return p.inverse @ suffix[p.tested]


def critical_value(level: float, dof: float = math.inf) -> float:
    """Bound of a 2-dof chi-square whose variance is estimated with ``dof`` degrees of freedom.

    The statistic ``2 |d|^2 / v`` with ``v`` estimated (and, as the noise
    model does, multiplied by ``dof / (dof - 2)``) is ``2 F(2, dof) (dof -
    2) / dof`` under noise alone; its upper ``level`` quantile is
    ``(dof - 2) (level^(-2 / dof) - 1)``. For ``dof`` without bound, the
    chi-square's ``-2 ln(level)``. A short step's level, of few dof, then
    does not make noise look like a transient.
    """
    if not math.isfinite(dof) or dof > 1e6:
        return -2.0 * math.log(level)
    dof = max(dof, 4.0)
    return (dof - 2.0) * math.expm1(-2.0 / dof * math.log(level))


def nested_frf(
    p: Plan, coefs: NDArray[np.float64], spectrum: NDArray[np.complex128]
) -> tuple[NDArray[np.complex128], NDArray[np.complex128], NDArray[np.float64], NDArray]:
    """FRF of every tested window, and its variance.

    Returns
    -------
    h : ndarray
        (tested, outputs).
    u : ndarray
        (tested,): the command's phasor.
    var : ndarray
        (tested, outputs): E|dH|^2 of each window's FRF.
    level : ndarray
        (outputs,): white-equivalent level (per sample) of each output's FRF
        error ``dY - H dU`` at f, cross terms included (at the last third's FRF).
    """
    c = p.basis.cos(1)
    ph = coefs[:, c, :] - 1j * coefs[:, c + 1, :]  # (tested, channels): the fundamental's phasors
    u = ph[:, 0]
    h = ph[:, 1:] / u[:, None]  # (tested, outputs)
    vf = p.inverse[:, c, c] + p.inverse[:, c + 1, c + 1]  # (tested,)
    q = _frf_level(spectrum, h[p.last])
    return h, u, vf[:, None] * q[None, :] / np.abs(u[:, None]) ** 2, q


def steady_start(
    p: Plan,
    coefs: NDArray[np.float64],
    spectrum: NDArray[np.complex128],
    s: EstimatorSettings,
    dof: float = math.inf,
) -> tuple[int, NDArray[np.bool_]]:
    """Find the steady state from the tested windows' fits.

    Parameters
    ----------
    p : Plan
    coefs : ndarray
        (tested, columns, channels), from :func:`nested_fits`.
    spectrum : ndarray
        (channels, channels): the noise's cross-spectral matrix at f
        (white-equivalent variances per sample).
    s : EstimatorSettings
    dof : float, optional
        The spectrum's degrees of freedom: the tests' bounds take its
        uncertainty (:func:`critical_value`).

    Returns
    -------
    first : int
        The window's first segment.
    settled : ndarray of bool
        Per output: whether its last third agrees with its last sixth.
    """
    h, _, var, _ = nested_frf(p, coefs, spectrum)
    return accepted_start(p, h, var, s, dof)


def accepted_start(
    p: Plan,
    h: NDArray[np.complex128],
    var: NDArray[np.float64],
    s: EstimatorSettings,
    dof: float = math.inf,
) -> tuple[int, NDArray[np.bool_]]:
    """Run the nested-window test on the tested windows' FRFs ``h`` and variances ``var``.

    ``dof``: the variances' degrees of freedom (see :func:`critical_value`).
    Returns ``(first, settled)`` as :func:`steady_start` does.
    """
    n_out = h.shape[1]
    # stat[a, b]: chi-square (2 dof: the real and imaginary parts, each of
    # variance dv / 2) of nested estimates from starts a < b (a the longer window)
    dv = np.maximum(var[None, :, :] - var[:, None, :], 1e-3 * var[None, :, :])
    diff = np.abs(h[:, None, :] - h[None, :, :]) ** 2
    stat = 2.0 * diff / np.maximum(dv, 1e-300)  # (a, b, outputs)
    late_stat = stat[p.last, p.tested.size - 1]
    strong = critical_value(s.false_alarm / 100 / n_out, dof)
    settled = late_stat < strong
    critical = critical_value(s.false_alarm / n_out, dof)
    last = p.last
    # rejected[a, i]: output i's estimate from start a disagrees with a later one
    later = np.triu(np.ones((last, last + 1), dtype=bool), 1)  # [a, b]: a < b <= last
    rejected = np.any((stat[:last, : last + 1] > critical) & later[:, :, None], axis=1)
    bad = np.flatnonzero(rejected.any(axis=1))
    first = min(int(bad[-1]) + 2, last) if bad.size else 0  # one segment of margin
    # An output still changing at the last third's door (no room for the
    # margin) may carry its transient into the window: it is not settled.
    if last >= 1:
        settled &= ~np.any(stat[last - 1, last : last + 1] > strong, axis=0)
    return first, settled


def _frf_level(spectrum: NDArray[np.complex128], h: NDArray[np.complex128]):
    """White-equivalent level of each output's FRF error ``dY - H dU`` at f."""
    return np.maximum(
        np.diagonal(spectrum)[1:].real
        + np.abs(h) ** 2 * spectrum[0, 0].real
        - 2.0 * np.real(np.conj(h) * spectrum[1:, 0]),
        1e-300,
    )
