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

The control metrics (:func:`~sysid_jms.model.bandwidth.control_metrics`:
bandwidth, largest deviation, coupling) take their 95 % intervals from
draws of the parameters from the same covariance (a bandwidth is a
threshold crossing, which a linear propagation would misjudge near a
ripple's peak): the 2.5 and 97.5 % quantiles over :data:`DRAWS` seeded
draws. A fixed parameter's draws stop at its physical bound, as its stated
interval does (a damping of 27 +- 27 N s/m is not drawn below 0). Where
more than :data:`MAX_INVALID` of the draws of the free parameters are not
physical (a negative mass, say), the fit does not bound them away from
that, and there is no interval either.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from ..exceptions import ParameterError
from ..fit import FitResult
from ..fit.records import DatasetFit
from ..model import PARAMETER_SPECS, frequency_response
from ..model.bandwidth import control_metrics

__all__ = ["DRAWS", "MAX_INVALID", "Band", "MetricIntervals", "metric_intervals", "model_band"]

_Z95 = 1.959963984540054
#: Draws of the parameters behind each control metric's interval.
DRAWS = 200
#: Largest fraction of draws that may be unphysical for an interval to be given.
MAX_INVALID = 0.02


@dataclass(frozen=True)
class MetricIntervals:
    """95 % intervals (low, high) of one gain's control metrics, from :data:`DRAWS` draws.

    A bandwidth bound of ``inf`` means that the draw's bandwidth reached the
    highest frequency examined.
    """

    alpha: float
    bandwidth_hz: tuple[float, float]
    max_deviation_db: tuple[float, float]
    coupling_1hz: tuple[float, float]


def metric_intervals(
    fit: FitResult, alphas: list[float], *, draws: int = DRAWS, seed: int = 0
) -> list[MetricIntervals] | None:
    """Return the 95 % intervals of the control metrics at each gain, or None.

    None where the fit gives no joint covariance (see the module docstring)
    or too many draws are unphysical. The draws are seeded: a report is the
    same each time it is made.
    """
    got = fit.covariance()
    if got is None:
        return None
    names, cov = got
    p = fit.values
    centre = np.array([getattr(p, n) for n in names])
    # a symmetric root (eigh): a covariance that is only positive semi-definite still draws
    w, v = np.linalg.eigh(cov)
    root = v * np.sqrt(np.maximum(w, 0.0))
    z = np.random.default_rng(seed).standard_normal((draws, len(names)))
    x_all = centre + z @ root.T
    # a fixed parameter's tolerance may reach below its physical bound (c_lc +- 100 %): its
    # draws stop at the bound, as its interval does; a free parameter's are not clipped
    for j, name in enumerate(names):
        if not fit.parameters[name].vary:
            spec = PARAMETER_SPECS[name]
            x_all[:, j] = np.maximum(x_all[:, j], spec.minimum if spec.strictly_positive else 0.0)
    samples = []
    for x in x_all:
        try:
            samples.append(p.replace(**dict(zip(names, x.tolist(), strict=True))))
        except ParameterError:
            continue
    if len(samples) < (1.0 - MAX_INVALID) * draws:
        return None
    out = []
    for a in alphas:
        metrics = [control_metrics(q, a) for q in samples]

        def bounds(values: list[float]) -> tuple[float, float]:
            lo, hi = np.quantile(values, [0.025, 0.975], method="inverted_cdf")
            return float(lo), float(hi)

        out.append(
            MetricIntervals(
                alpha=float(a),
                bandwidth_hz=bounds([m.bandwidth_hz for m in metrics]),
                max_deviation_db=bounds([m.max_deviation_db for m in metrics]),
                coupling_1hz=bounds([m.coupling_1hz for m in metrics]),
            )
        )
    return out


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
