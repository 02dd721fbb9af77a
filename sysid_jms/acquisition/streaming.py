"""A sample-by-sample simulation of the specimen, for rigs that receive commands as a stream.

The command arrives as samples (over LSL, say), not as known segments. Between
samples it is taken as the Catmull-Rom cubic through its neighbours, and the
balanced state space is discretised exactly for a cubic input (an augmented
matrix exponential), so a smooth command stays smooth. The delay ``tau`` is
applied by the same cubic interpolation, fractions of a sample included. Unlike
a zero-order-hold staircase, this puts no step edges into the stiff load-cell
mode; the error against the exact response is of order (w dt)^4.
"""

from __future__ import annotations

import math

import numpy as np
import scipy.linalg
from numpy.typing import NDArray

from ..model import Parameters, balance, physical_matrices

__all__ = ["StreamingSpecimen"]


def _catmull_rom(p0: float, p1: float, p2: float, p3: float, x: float) -> float:
    """Value at x in [0, 1] of the Catmull-Rom cubic between p1 and p2."""
    return 0.5 * (
        2 * p1
        + (p2 - p0) * x
        + (2 * p0 - 5 * p1 + 4 * p2 - p3) * x * x
        + (3 * p1 - p0 - 3 * p2 + p3) * x * x * x
    )


class StreamingSpecimen:
    """The specimen's response, advanced one received command sample at a time.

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
        self._raw = np.zeros(int(math.ceil(self.delay)) + 4)  # newest first
        self._del = np.zeros(4)  # delayed samples, newest first

    def idle(self, seconds: float) -> None:
        """Advance through a pause with the command at zero (e.g. between steps)."""
        if seconds <= 0:
            return
        steps = int(round(seconds / self.dt))
        if steps:
            self.x = np.linalg.matrix_power(self.phi, steps) @ self.x
        self._raw[:] = 0.0
        self._del[:] = 0.0

    def step(self, commands: NDArray[np.float64]) -> NDArray[np.float64]:
        """Advance by the given command samples; return the outputs (4, n), one per sample.

        Outputs are F_M, F_A, X_EL and the agonist tension F_AG about the operating
        point. Output ``k`` is due at the time of command sample ``k - 2``: the cubic
        between two samples needs the sample after them.
        """
        out = np.empty((4, commands.size))
        whole = int(math.floor(self.delay))
        frac = self.delay - whole
        dt = self.dt
        r = self._raw
        for k, u_now in enumerate(commands):
            r[1:] = r[:-1]
            r[0] = u_now
            # the delayed command, from the raw samples around t - tau
            if frac:
                u_del = _catmull_rom(
                    r[whole + 2], r[whole + 1], r[whole], r[max(whole - 1, 0)], 1.0 - frac
                )
            else:
                u_del = r[whole]
            self._del[1:] = self._del[:-1]
            self._del[0] = u_del
            # the cubic over the interval between the 3rd and 2nd newest delayed samples
            p3, p2, p1, p0 = self._del
            w = np.array(
                [
                    p1,
                    0.5 * (p2 - p0) / dt,
                    (2 * p0 - 5 * p1 + 4 * p2 - p3) / dt**2,
                    3 * (3 * p1 - p0 - 3 * p2 + p3) / dt**3,
                ]
            )
            out[:, k] = self.c @ self.x + self.d * p1
            self.x = self.phi @ self.x + self.gam @ w
        return out
