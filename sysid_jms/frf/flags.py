"""Quality flags of a step's outputs: clipping, slack, distortion; and THD.

A flag belongs to the output it concerns: a clipped or distorted tension does
not drop the position point. Flags that concern the whole step (the command
clipped or missing samples, a slack tendon, which changes the whole joint's
mechanics, a step too short to estimate) go on every output.

``distorted``: the harmonics 2..5 of an output are tested against the noise
(their chi-square, from the noise model at each harmonic, at false-alarm
probability ``distortion_false_alarm``, 0.1 % by default), and an output is
flagged when that content is significant *and* large enough to matter: a
compressive (odd, cubic) nonlinearity ``y - c y^3`` that puts a third
harmonic of ``r`` (relative to the fundamental) lowers the fundamental by
``3 r`` (``c A^3 / 4`` against ``3 c A^3 / 4``), so the flag is set when
three times the harmonics' amplitude above the noise exceeds the sigma of
the output's fundamental phasor (its FRF's sigma, but for the command's
noise): the bias it may imply is larger than its uncertainty. A THD of
0.9 % thus implies up to 2.7 % on the fundamental.
"""

from __future__ import annotations

import functools
import math
from collections.abc import Sequence

import numpy as np
import scipy.special
from numpy.typing import NDArray

__all__ = ["clipped_rows", "distortion"]


def _longest_run(at: NDArray[np.intp]) -> int:
    """Longest run of consecutive integers in the sorted ``at``."""
    if at.size == 0:
        return 0
    step = np.diff(at)
    if not (step == 1).any():  # the usual case: a smooth peak's repeats, a period apart
        return 1
    edges = np.flatnonzero(step != 1)
    return int(np.max(np.diff(edges, prepend=-1, append=at.size - 1)))


def clipped_rows(rows: Sequence[NDArray[np.float64]], omega: float, fs: float) -> list[bool]:
    """Whether each row has flat tops longer than quantisation of a smooth peak explains.

    ``rows``: a sequence of 1-d arrays, or one 2-d array (rows, samples).

    A smooth peak of swing A, quantised with step ``lsb``, stays within one
    step for about ``2 sqrt(2 lsb / (A / 2)) fs / omega`` samples; a run at the
    row's top or bottom more than three times that (plus 3 samples) is a
    flat top. A constant row is clipped.
    """
    stacked = isinstance(rows, np.ndarray) and rows.ndim == 2
    rows = rows if stacked else list(rows)
    if not stacked and len({row.shape for row in rows}) == 1 and rows and rows[0].ndim == 1:
        rows, stacked = np.stack(rows), True
    if stacked and rows.shape[1] >= 8:
        # one pass over the rows together: most have a single sample at each extreme
        y = rows
        top, bottom = y.max(axis=1), y.min(axis=1)
        is_top, is_bottom = y == top[:, None], y == bottom[:, None]
        at_top, at_bottom = np.count_nonzero(is_top, axis=1), np.count_nonzero(is_bottom, axis=1)
        flat = (top <= bottom) | (at_top > 3) | (at_bottom > 3)
        return [
            bool(flat[i]) and _clipped(rows[i], omega, fs, (is_bottom[i], is_top[i]))
            for i in range(rows.shape[0])
        ]
    return [_clipped(row, omega, fs) for row in rows]


def _clipped(row: NDArray[np.float64], omega: float, fs: float, extremes=None) -> bool:
    """:func:`clipped_rows` of one row (``extremes``: where it is least and greatest, if known)."""
    if row.size < 8:
        return False
    if extremes is None:
        extremes = row == row.min(), row == row.max()
    at_bottom, at_top = np.flatnonzero(extremes[0]), np.flatnonzero(extremes[1])
    if not (at_bottom.size and at_top.size):  # NaN: no extreme
        return False
    bottom, top = float(row[at_bottom[0]]), float(row[at_top[0]])
    if top <= bottom:
        return True
    run = 0
    for at in (at_bottom, at_top):
        if at.size > 3:
            run = max(run, _longest_run(at))
    if run <= 3:
        return False
    steps = np.abs(np.diff(row))
    lsb = float(steps[steps > 0].min())
    expected = 2.0 * math.sqrt(2.0 * lsb / (0.5 * (top - bottom))) * fs / omega
    return run > 3 * expected + 3


@functools.lru_cache(maxsize=64)
def _chi2_isf(level: float, dof: int) -> float:
    # scipy.stats.chi2.isf is this function; importing scipy.stats takes 1.5 s
    return float(scipy.special.chdtri(dof, level))


def distortion(
    harmonic_phasors: NDArray[np.complex128],
    harmonic_var: NDArray[np.float64],
    fundamental_sigma: NDArray[np.float64],
    fundamental: NDArray[np.complex128],
    false_alarm: float,
) -> tuple[NDArray[np.bool_], NDArray[np.float64]]:
    """Test each output for harmonic content above the noise; give its THD.

    Parameters
    ----------
    harmonic_phasors : ndarray
        (harmonics 2.., outputs): the phasors of the harmonics.
    harmonic_var : ndarray
        (harmonics 2.., outputs): the noise's variance in each, ``E|dY_h|^2``.
    fundamental_sigma : ndarray
        (outputs,): the fundamental phasor's standard deviation.
    fundamental : ndarray
        (outputs,): the fundamental phasors.
    false_alarm : float

    Returns
    -------
    distorted : ndarray of bool
        (outputs,)
    thd_pct : ndarray
        (outputs,): RMS of the harmonics relative to the fundamental [%], each
        harmonic's power less the power noise puts into it.
    """
    if harmonic_phasors.shape[0] == 0:  # no harmonic fitted: nothing measured
        n = fundamental.shape[0]
        return np.zeros(n, dtype=bool), np.full(n, np.nan)
    power = np.abs(harmonic_phasors) ** 2
    var = np.maximum(harmonic_var, 1e-300)
    stat = np.sum(2.0 * power / var, axis=0)  # chi-square, 2 dof per harmonic
    excess = np.sqrt(np.sum(np.maximum(power - var, 0.0), axis=0))
    significant = stat > _chi2_isf(false_alarm, 2 * harmonic_phasors.shape[0])
    # (harmonics at rounding level, as on noise-free data, are not distortion)
    audible = excess > 1e-9 * np.abs(fundamental)
    distorted = significant & audible & (3.0 * excess > fundamental_sigma)
    thd = 100.0 * excess / np.maximum(np.abs(fundamental), 1e-300)
    return distorted, thd
