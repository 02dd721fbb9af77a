"""The grey-box fit: weighted complex residuals, lmfit machinery, a start from the FRF itself.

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
import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass

import lmfit
import numpy as np
import scipy.optimize
from numpy.typing import NDArray

from ..exceptions import FitError
from ..frf import FrequencyResponse
from ..model import PARAMETER_NAMES, Parameters, approximations, transfer_parts
from .weights import whitening

__all__ = [
    "DEFAULT_FIXED",
    "DEFAULT_FREE",
    "Dataset",
    "FitProblem",
    "initial_guess",
    "lmfit_parameters",
    "measured_dynamics",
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


# --- the start ---------------------------------------------------------------------------


def _features(frf: FrequencyResponse) -> dict[str, float]:
    """Read the low-frequency pole, zeros and gain off a measured tension FRF [Hz]."""
    f = frf.frequency_hz
    order = np.argsort(f)
    f = f[order]
    g = np.abs(frf.value[order]) * 2 * np.pi * f  # |H| w: flat at low frequency
    out: dict[str, float] = {"f_min": float(f[0]), "gain_at_f_min": float(g[0])}
    band = (f > 2.0) & (f < 40.0)
    if band.sum() >= 3:
        i = int(np.flatnonzero(band)[np.argmax(g[band])])
        if 0 < i < f.size - 1:
            out["lfp"] = float(f[i])
    return out


def _dip(frf: FrequencyResponse, lo: float, hi: float) -> float | None:
    f = frf.frequency_hz
    g = np.abs(frf.value) * 2 * np.pi * f
    band = np.flatnonzero((f >= lo) & (f <= hi))
    if band.size < 3:
        return None
    i = band[np.argmin(g[band])]
    neighbours = g[(f >= lo) & (f <= hi)]
    if i in (band[0], band[-1]) or g[i] > 0.8 * np.median(neighbours):
        return None
    return float(f[i])


def _local_fit(f: NDArray, h: NDArray, sigma: NDArray, model, x0: list[float]) -> NDArray | None:
    """Weighted least squares of a low-order local model to s H(s); None if it fails."""
    w = 2 * np.pi * f
    data = h * 1j * w
    weight = 1.0 / (sigma * w)

    def residual(x):
        e = (model(x, 1j * w) - data) * weight
        return np.concatenate([e.real, e.imag])

    try:
        sol = scipy.optimize.least_squares(residual, x0, x_scale="jac", max_nfev=4000)
    except (ValueError, FloatingPointError):
        return None
    return sol.x if sol.success else None


def measured_dynamics(frf: FrequencyResponse, reference: Parameters) -> dict[str, float | None]:
    """Read the low-frequency pole and zero and the mid-range zero off a measured tension FRF.

    This is what one reads off a Bode plot, made precise: low-order rational
    models, independent of the physical model, are fitted to ``s F_M/U_F``
    (the integrator of the velocity input removed), weighted by sigma.
    Below three times the low-frequency pole, a gain times a zero pair over a
    pole pair, with a delay, gives the pole and the zero. Above 2.5 times the
    pole, a gain times one zero pair, with a delay, gives the mid-range zero.
    ``reference`` (e.g. the fitted parameters) only gives the start values.

    Returns
    -------
    dict
        ``lfp``, ``lfz``, ``mrz`` [Hz]; None when the data do not show it (the
        feature outside the measured band, or the local fit failing).
    """
    f, h, sig = frf.frequency_hz, frf.value, frf.sigma
    approx = approximations(reference, alpha=frf.alpha)
    out: dict[str, float | None] = {"lfp": None, "lfz": None, "mrz": None}
    wp, wz, wm = (2 * np.pi * approx[k] for k in ("lfp", "lfz", "mrz"))

    def pole_zero(x, s):
        k, a, zz, b, zp, tau = x
        return (
            k
            * (1 + 2 * zz * s / a + (s / a) ** 2)
            / (1 + 2 * zp * s / b + (s / b) ** 2)
            * np.exp(-s * tau)
        )

    low = f <= 3 * approx["lfp"]
    if low.sum() >= 8 and f[low].max() > 1.2 * max(approx["lfp"], approx["lfz"]):
        k0 = float(np.abs(h[low][0]) * 2 * np.pi * f[low][0])
        x = _local_fit(f[low], h[low], sig[low], pole_zero, [k0, wz, 0.05, wp, 0.05, reference.tau])
        if x is not None and x[1] > 0 and x[3] > 0:
            out["lfz"], out["lfp"] = float(abs(x[1]) / (2 * np.pi)), float(abs(x[3]) / (2 * np.pi))

    def zero_only(x, s):
        k, a, zz, tau = x
        return k * (1 + 2 * zz * s / a + (s / a) ** 2) * np.exp(-s * tau)

    high = f >= 2.5 * approx["lfp"]
    if high.sum() >= 5 and f[high].min() < 0.9 * approx["mrz"] < f[high].max() / 1.1:
        k0 = float(np.abs(h[high][0]) * 2 * np.pi * f[high][0])
        x = _local_fit(f[high], h[high], sig[high], zero_only, [k0, wm, 0.05, reference.tau])
        if x is not None and x[1] > 0:
            out["mrz"] = float(abs(x[1]) / (2 * np.pi))
    return out


def initial_guess(
    datasets: Sequence[Dataset], start: Parameters, free: Sequence[str]
) -> Parameters:
    """Start values from the FRF itself: locate the dynamics and invert eqs. (14), (15), (21).

    The low-frequency pole (the peak of ``|F_M/U_F| w``), the low-frequency zero
    of each alpha (the dip on the side the start model puts it) and the
    mid-range zero (the dip between the pole and the top of the data) are read
    off the measured tension FRFs, with the low-frequency gain. A small
    least-squares problem then moves the free stiffnesses and masses (in log
    space, weakly held to ``start`` so that what the features do not determine
    stays put) until eqs. (14), (15), (21) and the model's gain match them.

    Parameters
    ----------
    datasets : sequence of Dataset
    start : Parameters
        Nominal or user start values.
    free : sequence of str
        Names that may move.

    Returns
    -------
    sysid_jms.model.Parameters
        The start values.
    """
    structural = [n for n in ("k_ag", "k_ant", "k_theta", "m_el", "m_lc") if n in free]
    tension = [d.frf for d in datasets if d.frf.output == "tension" and len(d.frf) >= 5]
    p = start
    if not tension or not structural:
        return _seed_damping(p, free)
    targets: list[tuple[str, float, float]] = []  # (kind, alpha, value Hz or gain)
    lfps = []
    for frf in tension:
        feat = _features(frf)
        targets.append(("gain", frf.alpha, feat["gain_at_f_min"]))
        if "lfp" in feat:
            lfps.append(feat["lfp"])
            approx = approximations(start, alpha=frf.alpha)
            lfz_side = (
                (feat["lfp"] / 3, feat["lfp"] * 0.97)
                if approx["lfz"] < approx["lfp"]
                else (feat["lfp"] * 1.03, feat["lfp"] * 3)
            )
            lfz = _dip(frf, *lfz_side)
            if lfz is not None:
                targets.append(("lfz", frf.alpha, lfz))
            mrz = _dip(frf, 2.5 * feat["lfp"], float(frf.frequency_hz.max()))
            if mrz is not None:
                targets.append(("mrz", frf.alpha, mrz))
    if lfps:
        targets.append(("lfp", 0.0, float(np.median(lfps))))

    x0 = np.log([getattr(start, n) for n in structural])

    def params_of(x: NDArray[np.float64]) -> Parameters:
        return start.replace(**{n: float(math.exp(v)) for n, v in zip(structural, x, strict=True)})

    def mismatch(x: NDArray[np.float64]) -> NDArray[np.float64]:
        q = params_of(x)
        r = []
        for kind, alpha, value in targets:
            if kind == "gain":
                f_min = min(frf.frequency_hz.min() for frf in tension if frf.alpha == alpha)
                s = 2j * np.pi * f_min
                parts = transfer_parts(q, np.array([s]), alpha)
                model = abs(parts["tension"][0] / parts["delta"][0])
                r.append(math.log(model / value))
            else:
                r.append(2.0 * math.log(approximations(q, alpha=alpha)[kind] / value))
        return np.concatenate([r, 0.05 * (x - x0)])

    try:
        sol = scipy.optimize.least_squares(mismatch, x0, method="lm", max_nfev=2000)
        p = params_of(sol.x)
    except (ValueError, FloatingPointError):
        p = start
    return _seed_damping(_seed_delay(p, tension, free), free)


def _seed_delay(
    p: Parameters, tension: Sequence[FrequencyResponse], free: Sequence[str]
) -> Parameters:
    """Delay from the phase the model misses at the highest frequencies."""
    if "tau" not in free:
        return p
    estimates = []
    for frf in tension:
        top = frf.frequency_hz >= np.quantile(frf.frequency_hz, 0.7)
        if top.sum() < 2:
            continue
        q = p.replace(tau=0.0)
        s = 2j * np.pi * frf.frequency_hz[top]
        parts = transfer_parts(q, s, frf.alpha)
        model = parts["tension"] / (s * parts["delta"])
        lag = -np.angle(frf.value[top] / model)
        estimates.append(float(np.median(lag / (2 * np.pi * frf.frequency_hz[top]))))
    if not estimates:
        return p
    return p.replace(tau=float(np.clip(np.median(estimates), 0.0, 0.05)))


def _seed_damping(p: Parameters, free: Sequence[str]) -> Parameters:
    """Give free dampings that start at zero a small value (a relative step cannot leave 0)."""
    changes = {}
    omega_p = math.sqrt((p.k_ant + p.k_ag + p.k_theta) / p.m_el)
    seeds = {
        "c_el": 0.02 * 2 * p.m_el * omega_p,
        "c_ag": 0.01 * 2 * p.m_el * omega_p,
        "c_ant": 0.01 * 2 * math.sqrt(p.k_ant * p.m_lc),
        "c_lc": 0.01 * 2 * math.sqrt(p.k_lc * p.m_lc),
    }
    for name, value in seeds.items():
        if name in free and getattr(p, name) == 0.0:
            changes[name] = value
    return p.replace(**changes) if changes else p


def lmfit_parameters(p: Parameters, free: Sequence[str]) -> lmfit.Parameters:
    """Lmfit Parameters with positive bounds; ``free`` vary, the rest are fixed."""
    params = lmfit.Parameters()
    for name in PARAMETER_NAMES:
        params.add(name, value=getattr(p, name), vary=name in free, min=0.0)
    return params
