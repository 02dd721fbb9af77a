"""A simulation of the specimen for rigs that receive commands as a stream, chunk by chunk.

The command arrives as samples (over LSL, say), not as known segments. Between
samples it is taken as the Catmull-Rom cubic through its neighbours, and the
balanced state space is discretised exactly for a cubic input (an augmented
matrix exponential), so a smooth command stays smooth. The delay ``tau`` is
applied by the same cubic interpolation, fractions of a sample included. Unlike
a zero-order-hold staircase, this puts no step edges into the stiff load-cell
mode; the error against the exact response is of order (w dt)^4.

The map from the raw command samples to the outputs is linear and time
invariant: the delay interpolation and the cubic's weights are short FIRs over
the recent samples, and the state recursion is linear. So a received chunk is cut
into blocks (of 64 samples), and one matrix product gives each block's
outputs and end state from the raw samples it sees (its own and the few before
it) and its start state; only the block start states run one after another. The
block matrices are the per-sample recursion applied once to unit samples, so the
result is the per-sample one to rounding, whatever the split of the stream into
chunks.
"""

from __future__ import annotations

import math

import numpy as np
import scipy.linalg
from numpy.typing import ArrayLike, NDArray

from ..model import Parameters, balance, physical_matrices

__all__ = ["StreamingSpecimen"]

#: Samples per block of the chunked recursion.
_BLOCK = 64


def _catmull_rom_weights(x: float) -> NDArray[np.float64]:
    """Weights of p0..p3 in the value at x in [0, 1] of the Catmull-Rom cubic between p1 and p2."""
    return 0.5 * np.array(
        [
            -x + 2 * x * x - x**3,
            2 - 5 * x * x + 3 * x**3,
            x + 4 * x * x - 3 * x**3,
            -x * x + x**3,
        ]
    )


class StreamingSpecimen:
    """The specimen's response, advanced by chunks of received command samples.

    Parameters
    ----------
    specimen : Parameters
        True parameters (``tau`` is the actuator delay).
    alpha : float
        Decoupling gain: the agonist command is alpha times the antagonist's.
    sample_rate_hz : float
        Rate of the command stream [Hz].
    """

    def __init__(self, specimen: Parameters, *, alpha: float, sample_rate_hz: float) -> None:
        a, b, c, d = physical_matrices(specimen, alpha=alpha)
        self.a, self.b, self.c, _ = balance(a, b, c)
        self.d = d[:, 0]
        self.dt = dt = 1.0 / sample_rate_hz
        n = self.a.shape[0]
        # x' = A x + B w1, w1' = w2, w2' = w3, w3' = w4, w4' = 0: a cubic input
        big = np.zeros((n + 4, n + 4))
        big[:n, :n] = self.a
        big[:n, n] = self.b[:, 0]
        for j in range(3):
            big[n + j, n + j + 1] = 1.0
        e = scipy.linalg.expm(big * dt)
        self.phi = e[:n, :n]
        self.gam = e[:n, n:]  # weights of the input and its 3 derivatives at an interval start
        self.x = np.zeros(n)
        self.delay = specimen.tau / dt  # [samples]
        # the delayed command ud[k] = sum_l fir[l] u[k - l]: the cubic through the raw
        # samples around t - tau
        whole = int(math.floor(self.delay))
        frac = self.delay - whole
        fir = np.zeros(whole + 3)
        if frac:
            lags = [whole + 2, whole + 1, whole, max(whole - 1, 0)]  # p0..p3 of the cubic
            np.add.at(fir, lags, _catmull_rom_weights(1.0 - frac))
        else:
            fir[whole] = 1.0
        # the cubic over the interval between ud[k-2] and ud[k-1] (needs ud[k-3..k]):
        # w = [value, 1st, 2nd, 3rd derivative] at its start, so gam @ w = sum_j g_j ud[k-j]
        to_w = np.array(
            [
                [0.0, 1.0, 0.0, 0.0],
                [-0.5 / dt, 0.0, 0.5 / dt, 0.0],
                [2 / dt**2, -5 / dt**2, 4 / dt**2, -1 / dt**2],
                [-3 / dt**3, 9 / dt**3, -9 / dt**3, 3 / dt**3],
            ]
        )
        g = (self.gam @ to_w)[:, ::-1]  # column j: the weight of ud[k - j]
        self._hist = np.zeros(whole + 5)  # the raw samples before the next one, oldest first
        self._build_blocks(fir, g)

    def _build_blocks(self, fir: NDArray[np.float64], g: NDArray[np.float64]) -> None:
        """Matrices of one block: the window (history, block samples) and start state to all."""
        n, h, nb = self.phi.shape[0], self._hist.size, _BLOCK
        width = h + nb
        # ud[i] for i = -3 .. nb-1 (block sample i) as rows over the window
        ud = np.zeros((nb + 3, width))
        rows = np.arange(nb + 3)
        for lag in np.flatnonzero(fir):
            ud[rows, h - 3 + rows - lag] += fir[lag]
        # the state after r samples from a zero start state, for r = 0 .. nb
        states = np.zeros((nb + 1, n, width))
        powers = np.zeros((nb + 1, n, n))
        powers[0] = np.eye(n)
        for r in range(nb):
            states[r + 1] = self.phi @ states[r] + g @ ud[r : r + 4][::-1]  # g_j ud[r - j]
            powers[r + 1] = self.phi @ powers[r]
        # output r of the block: C x_r + D ud[r - 2]
        outputs = np.einsum("on,rnw->row", self.c, states[:nb]) + np.einsum(
            "o,rw->row", self.d, ud[1 : nb + 1]
        )
        self._states = states  # (nb + 1, n, width): window -> state after r samples
        self._powers = powers  # (nb + 1, n, n): start state -> state after r samples
        # window -> (the block's outputs, sample by sample, then its end state)
        self._from_window = np.concatenate([outputs.reshape(nb * 4, width), states[nb]]).T
        self._from_start = np.einsum("on,rnm->mro", self.c, powers[:nb]).reshape(n, nb * 4)
        # Longer chunks go in pieces of at most `per` blocks: OpenBLAS runs larger products
        # on several threads, which stall (by 20x) when the machine's cores are busy.
        per = max(1, 200_000 // self._from_window.size)
        self._piece = per * nb
        self._windows = np.arange(width) + nb * np.arange(per)[:, None]
        self._zeros = np.zeros(nb)

    def idle(self, seconds: float) -> None:
        """Advance through a pause with the command at zero (e.g. between steps)."""
        if seconds <= 0:
            return
        steps = int(round(seconds / self.dt))
        if steps:
            self.x = np.linalg.matrix_power(self.phi, steps) @ self.x
        self._hist[:] = 0.0

    def step(self, commands: ArrayLike) -> NDArray[np.float64]:
        """Advance by the given command samples; return the outputs (4, n), one per sample.

        Outputs are F_M, F_A, X_EL and the agonist tension F_AG about the operating
        point. Output ``k`` is due at the time of command sample ``k - 2``: the cubic
        between two samples needs the sample after them. Any split of a stream into
        calls gives the same outputs.
        """
        u = np.asarray(commands, dtype=np.float64).reshape(-1)
        m = u.size
        if m == 0:
            return np.empty((4, 0))
        if m > self._piece:
            return np.concatenate(
                [self.step(u[lo : lo + self._piece]) for lo in range(0, m, self._piece)], axis=1
            )
        h, nb, n = self._hist.size, _BLOCK, self.x.size
        if m < nb:  # one part block (most LSL chunks): the same, in fewer steps
            window = np.concatenate([self._hist, u, self._zeros[: nb - m]])
            out = window @ self._from_window[:, : nb * 4] + self.x @ self._from_start
            self.x = self._powers[m] @ self.x + self._states[m] @ window
            self._hist = window[m : m + h]
            return out.reshape(nb, 4)[:m].T
        full, rest = divmod(m, nb)
        blocks = full + (rest > 0)
        raw = np.concatenate([self._hist, u, self._zeros[: blocks * nb - m]])
        windows = raw[self._windows[:blocks]]  # (blocks, h + nb): history and samples of each
        done = windows @ self._from_window  # outputs from the window, then the end state
        starts = np.empty((blocks + 1, n))
        starts[0] = self.x
        last = self._powers[nb]
        for k in range(full):
            starts[k + 1] = last @ starts[k] + done[k, nb * 4 :]
        if rest:
            starts[blocks] = self._powers[rest] @ starts[full] + self._states[rest] @ windows[full]
        out = done[:, : nb * 4] + starts[:blocks] @ self._from_start
        self.x = starts[blocks]
        self._hist = raw[m : m + h]
        return out.reshape(blocks * nb, 4)[:m].T
