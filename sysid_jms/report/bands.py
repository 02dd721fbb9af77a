"""Shaded 95 % bands of the fitted model, from the fit's covariance.

The band of ``log |H|`` and of the phase at each frequency is propagated
linearly, ``var = g C g^T``, with ``g`` the central-difference gradient in
the parameters and ``C`` the joint covariance that
:meth:`~sysid_jms.fit.FitResult.covariance` gives: the free parameters', and
the fixed ones with a stated tolerance with their cross-covariance through
the recorded sensitivity of the estimates to them. Where a free parameter
is not determined (or sits at its bound), or the file does not record that
sensitivity, there is no band: the fit does not bound the model there, and
a band would claim it did.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from ..fit import FitResult
from ..fit.records import DatasetFit
from ..model import PARAMETER_SPECS, frequency_response

__all__ = ["Band", "model_band"]

_Z95 = 1.959963984540054


@dataclass(frozen=True, eq=False)
class Band:
    """A 95 % band of the fitted model's magnitude and phase on a frequency grid."""

    frequency_hz: NDArray[np.float64]
    low: NDArray[np.float64]
    high: NDArray[np.float64]
    phase_deg: NDArray[np.float64]  # half-width


def model_band(fit: FitResult, ds: DatasetFit, frequency_hz: NDArray[np.float64]) -> Band | None:
    """Return the 95 % band of ``ds``'s fitted response on ``frequency_hz``, or None."""
    got = fit.covariance()
    if got is None:
        return None
    names, cov = got
    p = fit.values
    h0 = frequency_response(p, frequency_hz, alpha=ds.alpha).output(ds.output)
    grads_log, grads_phase = [], []
    for name in names:
        x = getattr(p, name)
        spec = PARAMETER_SPECS[name]
        h = 1e-6 * max(abs(x), fit.identifiability.scale.get(name, 0.0), 1e-12)
        low = max(x - h, spec.minimum if spec.strictly_positive else 0.0)
        up = frequency_response(p.replace(**{name: x + h}), frequency_hz, alpha=ds.alpha)
        down = frequency_response(p.replace(**{name: low}), frequency_hz, alpha=ds.alpha)
        ratio = up.output(ds.output) / down.output(ds.output)
        grads_log.append(np.log(np.abs(ratio)) / (x + h - low))
        grads_phase.append(np.angle(ratio) / (x + h - low))
    g_log, g_phase = np.array(grads_log), np.array(grads_phase)
    sd_log = np.sqrt(np.maximum(np.einsum("if,ij,jf->f", g_log, cov, g_log), 0.0))
    sd_phase = np.sqrt(np.maximum(np.einsum("if,ij,jf->f", g_phase, cov, g_phase), 0.0))
    mag = np.abs(h0)
    return Band(
        frequency_hz=np.asarray(frequency_hz, dtype=float),
        low=mag * np.exp(-_Z95 * sd_log),
        high=mag * np.exp(_Z95 * sd_log),
        phase_deg=np.degrees(_Z95 * sd_phase),
    )
