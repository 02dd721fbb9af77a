"""The regression of one step: drift and harmonics by linear least squares, and its phasors.

A step's channels (the command, then the outputs) are fitted together on the
basis: the powers 0..``drift_order`` of ``d = tau / span - 1/2`` (tau the time
from the step's start, span its length), then ``cos(h w tau)``, ``sin(h w
tau)`` for each harmonic h = 1..H. ``y = a cos + b sin`` has the phasor
``a - j b`` (``y = Re[Y e^{j w t}]``). The fit is exact for any number of
periods, whole or not.

A fit over the samples from ``start`` on is ``coef = G^-1 X y'`` with ``G =
X X'`` over those samples; the rows of ``G^-1 X`` are the weights that carry
the samples (and their noise) into each coefficient, which the noise model
needs.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

__all__ = ["SINGLE_THREAD", "Basis", "fit", "make_basis", "phasors", "residual", "spd_inverse"]

#: Largest real product (rows x columns x inner) handed to BLAS at once: OpenBLAS threads
#: larger ones (from 4 x 65 536), which on a loaded machine is slower by orders of magnitude
#: (a step's residual of 40 000 samples: 8 ms threaded against 0.7 ms on one thread).
SINGLE_THREAD = 4 * 65_536


@dataclass(frozen=True)
class Basis:
    """The regression basis over a step's samples.

    Attributes
    ----------
    x : ndarray
        (columns, samples): the drift powers, then cos, sin of each harmonic.
    drift_order, harmonics : int
    """

    x: NDArray[np.float64]
    drift_order: int
    harmonics: int

    @property
    def p(self) -> int:
        """Number of drift columns (the first harmonic's cos is column ``p``)."""
        return self.drift_order + 1

    def cos(self, h: int) -> int:
        """Column of harmonic ``h``'s cosine (its sine is the next)."""
        return self.p + 2 * (h - 1)


def make_basis(
    tau: NDArray[np.float64],
    omega: float,
    harmonics: int,
    drift_order: int,
    *,
    step_s: float | None = None,
    fs: float | None = None,
) -> Basis:
    """Build the basis at sample times ``tau`` [s] from the step's start.

    Parameters
    ----------
    tau : ndarray
        Sample times from the step's first sample [s] (on a uniform grid,
        ``k / fs``).
    omega : float
        Angular frequency of the fundamental [rad/s].
    harmonics, drift_order : int
    step_s : float, optional
        The drift's span [s]; default ``tau[-1]``.
    fs : float, optional
        The rate [Hz] of a uniform grid, ``tau = arange(n) / fs``: the
        fundamental's phase is then taken in blocks (one complex exponential
        per block and per offset within it; their products agree with the
        exponential per sample to the rounding of its phase, 1e-14 over 8 s
        at 5 kHz), which is quicker than one exponential per sample.

    Returns
    -------
    Basis
    """
    span = max(float(tau[-1]) if step_s is None else step_s, 1e-12)
    p = drift_order + 1
    x = np.empty((p + 2 * harmonics, tau.size))
    x[0] = 1.0
    if p > 1:
        x[1] = tau / span - 0.5
        for j in range(2, p):
            np.multiply(x[j - 1], x[1], out=x[j])
    z1 = _turns(omega, tau, fs)
    z = z1
    for h in range(harmonics):
        if h:
            z = z * z1
        x[p + 2 * h] = z.real
        x[p + 2 * h + 1] = z.imag
    x.setflags(write=False)
    return Basis(x, drift_order, harmonics)


def _turns(omega: float, tau: NDArray[np.float64], fs: float | None) -> NDArray[np.complex128]:
    """``exp(1j omega tau)``; on a uniform grid (rate ``fs``) by blocks of samples."""
    n = tau.size
    if fs is None or n < 1024:
        return np.exp(1j * omega * tau)
    block = int(math.isqrt(n)) + 1
    count = -(-n // block)
    within = np.exp(1j * (omega / fs) * np.arange(block))
    starts = np.exp(1j * (omega * block / fs) * np.arange(count))
    return (starts[:, None] * within[None, :]).reshape(-1)[:n]


def fit(
    basis: Basis, y: NDArray[np.float64], start: int = 0
) -> tuple[NDArray[np.float64], NDArray[np.float64], NDArray[np.float64]]:
    """Fit the channels ``y`` (channels, samples) over the samples from ``start`` on.

    Returns
    -------
    coef : ndarray
        (columns, channels).
    inverse : ndarray
        ``G^-1``, the inverse normal equations (columns, columns).
    residual : ndarray
        (channels, samples from ``start``).
    """
    x = basis.x[:, start:]
    inverse = spd_inverse(x @ x.T)
    coef = inverse @ (x @ y[:, start:].T)
    return coef, inverse, residual(y[:, start:], coef, x)


def residual(
    y: NDArray[np.float64], coef: NDArray[np.float64], x: NDArray[np.float64]
) -> NDArray[np.float64]:
    """Give ``y - coef.T @ x``: the channels ``y`` less their fit ``coef`` on the basis ``x``.

    The product is taken in blocks of samples, each small enough
    (:data:`SINGLE_THREAD`) for BLAS to keep on one thread; every sample's
    sum is the same as in one product.
    """
    out = np.empty(y.shape)
    block = max(1, SINGLE_THREAD // max(coef.size, 1))
    for a in range(0, y.shape[1], block):
        np.matmul(coef.T, x[:, a : a + block], out=out[:, a : a + block])
    return np.subtract(y, out, out=out)


def phasors(basis: Basis, coef: NDArray[np.float64]) -> NDArray[np.complex128]:
    """(harmonics, channels): each harmonic's phasor ``a - j b`` in each channel."""
    p = basis.p
    return coef[p::2] - 1j * coef[p + 1 :: 2]


def spd_inverse(g: NDArray[np.float64]) -> NDArray[np.float64]:
    """Inverse of a symmetric positive definite matrix (or a stack), scaled for conditioning."""
    d = 1.0 / np.sqrt(np.diagonal(g, axis1=-2, axis2=-1))
    scaled = g * d[..., :, None] * d[..., None, :]
    inv = np.linalg.inv(scaled)
    inv = 0.5 * (inv + np.swapaxes(inv, -1, -2))
    return inv * d[..., :, None] * d[..., None, :]
