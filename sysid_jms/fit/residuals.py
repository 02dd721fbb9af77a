"""The fit's residual: weighted complex misfits of every dataset, as one real vector.

Every dataset is a measured FrequencyResponse (one output of one sweep, with
its own alpha). They share the physical parameters. The residual vector is
real: the parts ``Re(H_model - H_data)`` and ``Im(...)`` of every point,
whitened by each step's joint covariance (:mod:`.weights`: one block per
step, joining the step's tension and position points; for uncorrelated parts
of equal variance this is division by ``sigma / sqrt(2)``). With calibrated
covariances this is maximum likelihood and the reduced chi-square should be
near 1. The real vector goes to ``lmfit.Minimizer`` (never complex weights,
which lmfit mis-handles).
"""

from __future__ import annotations

import collections
from collections.abc import Mapping, Sequence
from dataclasses import dataclass

import lmfit
import numpy as np
from numpy.typing import NDArray

from ..exceptions import FitError
from ..frf import FrequencyResponse
from ..model import PARAMETER_NAMES, transfer_parts
from .weights import whitening

__all__ = [
    "DEFAULT_FIXED",
    "DEFAULT_FREE",
    "Dataset",
    "FitProblem",
    "prepare",
]

#: Free by default: everything the 1-80 Hz tension and position data show.
DEFAULT_FREE: tuple[str, ...] = (
    "k_ag",
    "k_ant",
    "k_theta",
    "m_el",
    "m_lc",
    "c_el",
    "c_ag",
    "c_ant",
    "tau",
)
#: Fixed by default: the load cell's stiffness and damping. Its mode sits near
#: 2.3 kHz; below 80 Hz it barely shows, so the data cannot determine them.
DEFAULT_FIXED: tuple[str, ...] = ("k_lc", "c_lc")


#: Parameters as plain floats, without validation: the fit's inner loop.
_P = collections.namedtuple("_P", PARAMETER_NAMES)  # type: ignore[misc]


@dataclass(frozen=True)
class Dataset:
    """One FRF prepared for the fit (points used, and why others were left out).

    Attributes
    ----------
    frf : FrequencyResponse
        The points used.
    n_excluded : int
        Points left out (flagged, or not finite).
    source : FrequencyResponse or None
        All the points, used or not.
    used : ndarray of bool or None
        Which points of ``source`` the fit uses.
    """

    frf: FrequencyResponse
    n_excluded: int
    source: FrequencyResponse | None = None
    used: NDArray[np.bool_] | None = None


def prepare(frfs: Sequence[FrequencyResponse], *, include_flagged: bool = False) -> list[Dataset]:
    """Select the points a fit uses: unflagged (unless asked) with finite values and sigma > 0.

    Raises
    ------
    FitError
        If no dataset keeps at least one point, or an output cannot be modelled.
    """
    out = []
    for frf in frfs:
        if frf.output not in ("tension", "applied", "position"):
            raise FitError(f"{frf.dataset}: output {frf.output!r} has no model")
        use = np.isfinite(frf.value) & np.isfinite(frf.sigma) & (frf.sigma > 0)
        if not include_flagged:
            use &= frf.ok
        if use.any():
            out.append(Dataset(frf.select(use), int((~use).sum()), frf, use))
    if not out:
        raise FitError("no unflagged FRF points to fit (use --include-flagged to fit them anyway)")
    return out


class FitProblem:
    """The residual of a joint fit, over any number of datasets.

    Parameters
    ----------
    datasets : sequence of Dataset
    """

    def __init__(self, datasets: Sequence[Dataset]) -> None:
        self.datasets = list(datasets)
        self._s = [2j * np.pi * d.frf.frequency_hz for d in self.datasets]
        self._data = [d.frf.value for d in self.datasets]
        self.whitening = whitening([d.frf for d in self.datasets])
        self.n_points = sum(len(d.frf) for d in self.datasets)

    def model(self, p: Mapping[str, float], index: int) -> NDArray[np.complex128]:
        """Model response of dataset ``index`` at its frequencies."""
        q = _P(**{k: float(p[k]) for k in PARAMETER_NAMES})
        return _evaluate(q, self._s[index], self.datasets[index].frf)

    def residual(self, p: Mapping[str, float]) -> NDArray[np.float64]:
        """Return the whitened residual vector (parts [Re, Im] of every dataset's misfit)."""
        q = _P(**{k: float(p[k]) for k in PARAMETER_NAMES})
        parts = []
        for s, data, d in zip(self._s, self._data, self.datasets, strict=True):
            e = _evaluate(q, s, d.frf) - data
            parts.append(e.real)
            parts.append(e.imag)
        return self.whitening.apply(np.concatenate(parts))

    def chi2_by_dataset(self, p: Mapping[str, float]) -> list[float]:
        """Chi-square of each dataset at ``p``."""
        r = self.residual(p)
        out, i = [], 0
        for d in self.datasets:
            n = 2 * len(d.frf)
            out.append(float(np.sum(r[i : i + n] ** 2)))
            i += n
        return out

    def lmfit_residual(self, params: lmfit.Parameters) -> NDArray[np.float64]:
        """Residual for lmfit.Minimizer."""
        return self.residual(params.valuesdict())


def _evaluate(q: _P, s: NDArray[np.complex128], frf: FrequencyResponse) -> NDArray[np.complex128]:
    parts = transfer_parts(q, s, frf.alpha)  # type: ignore[arg-type]
    return parts[frf.output] * np.exp(-s * q.tau) / (s * parts["delta"])
