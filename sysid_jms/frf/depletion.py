"""The depletion of a regression's residual spectrum: the share of each Fourier bin the fit takes.

A residual lacks the part of the noise the regression took (its drift, the
harmonics it fitted). In the DFT of the residual's last ``m`` samples, bin
``k`` keeps the fraction ``1 - d_k`` of the noise's power, ``d_k = Re(X_k^H
G^-1 X_k) / m``: ``X_k`` the basis columns' DFT at ``k`` (over those
samples), ``G^-1`` the fit's inverse normal equations.

Two ways to ``X_k``:

* :func:`kept_exact`: the basis's FFT, for any basis (zeros in gaps);
* :func:`kept_uniform`: on a step's uniform grid the basis is known in closed
  form, and so is its DFT. A harmonic's cosine and sine are two complex
  exponentials, each a Dirichlet kernel; a drift column, a power of a linear
  ramp, follows by summation by parts (``S_P (1 - z) = P(-1) - P(m - 1) +
  S_{P(j) - P(j - 1)}`` at ``z = e^{-2 pi i k / m}``, ``z^m = 1``), down to the
  constant, whose DFT is nil off DC. ``d_k`` is sharp only near the columns'
  frequencies (DC and each harmonic, folded into the band) and falls off
  smoothly, as the inverse square of the distance, away from them: it is
  evaluated exactly within :data:`RADIUS` bins of them and, further out, on
  bins spaced by :data:`SPACING` times their distance, and interpolated
  linearly between (a few hundred bins in all, whatever the length). Against
  the FFT over steps of 2 periods to 8 s, drift orders 1-3 and 1-20
  harmonics, ``1 - d_k`` is within 5e-5 of it.
"""

from __future__ import annotations

import math

import numpy as np
import scipy.fft
from numpy.typing import NDArray

__all__ = ["RADIUS", "SPACING", "kept_exact", "kept_uniform"]

#: Bins either side of DC and of each harmonic on which :func:`kept_uniform` is exact.
RADIUS = 24
#: Beyond them it is exact on bins spaced by this ratio of their distance, interpolated between.
SPACING = 1.2
_FAR = np.unique(np.rint(RADIUS * SPACING ** np.arange(1, 80)))
_OFFSETS = np.concatenate([-_FAR[::-1], np.arange(-RADIUS, RADIUS + 1), _FAR]).astype(np.intp)


def kept_exact(x: NDArray[np.float64], inverse: NDArray[np.float64], m: int) -> NDArray[np.float64]:
    """Give the fraction ``1 - d_k`` each bin of the last ``m`` samples keeps, by the basis's FFT.

    Parameters
    ----------
    x : ndarray
        (columns, samples): the basis over the residual's grid (zeros in gaps).
    inverse : ndarray
        (columns, columns): the fit's inverse normal equations.
    m : int
        Samples in the spectrum (the last ``m`` of ``x``).

    Returns
    -------
    ndarray
        (m // 2 + 1,)
    """
    return 1.0 - _quadratic(scipy.fft.rfft(x[:, x.shape[1] - m :], axis=1), inverse) / m


def _quadratic(xf: NDArray[np.complex128], inverse: NDArray[np.float64]) -> NDArray[np.float64]:
    """``Re(xf_k^H inverse xf_k)`` for every column k of ``xf`` (in real arithmetic: quicker)."""
    re, im = np.ascontiguousarray(xf.real), np.ascontiguousarray(xf.imag)
    return np.einsum("ak,ak->k", re, inverse @ re) + np.einsum("ak,ak->k", im, inverse @ im)


def kept_uniform(
    n: int,
    cycles: float,
    harmonics: int,
    drift_order: int,
    inverse: NDArray[np.float64],
    m: int,
) -> NDArray[np.float64]:
    """Give the fraction ``1 - d_k`` each bin of a uniform step's last ``m`` samples keeps.

    The basis is :func:`.regression.make_basis` at ``tau = arange(n) / fs``:
    the powers of ``t / (n - 1) - 1/2``, then ``cos``, ``sin`` of ``2 pi h
    cycles t`` (t the sample index); its window is any suffix of the step,
    ``inverse`` that window's inverse normal equations.

    Parameters
    ----------
    n : int
        Samples in the step.
    cycles : float
        The fundamental's frequency in cycles per sample (``f / fs``).
    harmonics, drift_order : int
        The basis's.
    inverse : ndarray
        (columns, columns).
    m : int
        Samples in the spectrum (the step's last ``m``).

    Returns
    -------
    ndarray
        (m // 2 + 1,): exact (closed form) within :data:`RADIUS` bins of DC
        and of each harmonic, and on bins further out spaced by
        :data:`SPACING` times their distance; interpolated between those.
    """
    half = m // 2
    centres = np.array(
        [0.0] + [((h * cycles + 0.5) % 1.0 - 0.5) * m for h in range(1, harmonics + 1)]
    )
    exact = np.zeros(half + 1, dtype=bool)
    exact[np.clip(np.rint(np.abs(centres)).astype(np.intp)[:, None] + _OFFSETS, 0, half)] = True
    k = np.flatnonzero(exact)
    xf = _basis_dft(n, cycles, harmonics, drift_order, m, k)  # (columns, bins)
    depleted = _quadratic(xf, inverse) / m
    if k.size == half + 1:
        return 1.0 - depleted
    return 1.0 - np.interp(np.arange(half + 1), k, depleted)


def _basis_dft(
    n: int, cycles: float, harmonics: int, drift_order: int, m: int, k: NDArray[np.intp]
) -> NDArray[np.complex128]:
    """DFT of the basis columns over the step's last ``m`` samples at integer bins ``k`` (k[0] = 0).

    With ``c, s = cos, sin(pi k / m)`` and ``z = e^{-2 pi i k / m}``: ``1 / (1 -
    z) = (c + i s) / (2 i s)`` off DC, and a complex exponential ``e^{i psi
    t}`` has ``e^{i psi (s0 + (m - 1) / 2)} sin(m psi / 2) (c + i s) / sin(psi
    / 2 - pi k / m)`` (the Dirichlet kernel at integer bins), its limit where
    the denominator vanishes.
    """
    s0 = n - m
    half_theta = (math.pi / m) * k
    c, s = np.cos(half_theta), np.sin(half_theta)
    shift = c + 1j * s
    p = drift_order + 1
    out = np.empty((p + 2 * harmonics, k.size), dtype=complex)
    # drift: u = a + b j on j = 0..m-1, its powers by summation by parts (off DC)
    b = 1.0 / max(n - 1, 1)
    a = s0 * b - 0.5
    geometric = 2j * s
    geometric[0] = 1.0  # DC (k[0] = 0): set below
    geometric = shift / geometric  # 1 / (1 - z)
    first, last = a - b, a + b * (m - 1)
    out[0] = 0.0
    for q in range(1, p):
        acc = np.full(k.size, first**q - last**q, dtype=complex)
        for i in range(1, q):
            acc += (math.comb(q, i) * (-1.0) ** (q - i + 1) * b ** (q - i)) * out[i]
        np.multiply(acc, geometric, out=out[q])
    out[:p, 0] = [_power_sum(a, b, m, q) for q in range(p)]  # DC
    # harmonics: cos, sin of phi t = (e^{i phi t} +- e^{-i phi t}) / 2 (i)
    phi = (2.0 * math.pi * cycles) * np.arange(1, harmonics + 1)
    psi = np.concatenate([phi, -phi])[:, None]  # (2 H, 1)
    den = np.sin(0.5 * psi) * c - np.cos(0.5 * psi) * s  # sin(psi / 2 - pi k / m)
    scale = np.exp(1j * psi * (s0 + 0.5 * (m - 1))) * np.sin(0.5 * m * psi)
    small = np.abs(den) * m < 1e-5
    e = scale * shift / np.where(small, 1.0, den)
    if small.any():  # at (or next to) the exponential's own bin: the kernel's limit
        row, col = np.nonzero(small)
        half = 0.5 * psi[row, 0] - half_theta[col]
        e[row, col] = (
            m * np.cos(m * half) / np.cos(half) * np.exp(1j * (psi[row, 0] * s0 + (m - 1) * half))
        )
    plus, minus = e[:harmonics], e[harmonics:]
    out[p::2] = 0.5 * (plus + minus)
    out[p + 1 :: 2] = -0.5j * (plus - minus)
    return out


def _power_sum(a: float, b: float, m: int, q: int) -> float:
    """``sum_{j < m} (a + b j)^q``, by the binomial theorem and Faulhaber's sums of ``j^r``."""
    powers = [m, m * (m - 1) / 2, (m - 1) * m * (2 * m - 1) / 6, (m * (m - 1) / 2) ** 2]
    return float(sum(math.comb(q, r) * a ** (q - r) * b**r * powers[r] for r in range(q + 1)))
