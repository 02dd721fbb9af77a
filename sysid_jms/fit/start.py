"""The fit's start: the dynamics read off the FRF itself, inverted through eqs. (14), (15), (21).

Also lmfit's Parameters with their bounds, and :func:`measured_dynamics`, the
pole and zeros read off a tension FRF by low-order local fits (for reports).
"""

from __future__ import annotations

import math
from collections.abc import Sequence

import lmfit
import numpy as np
import scipy.optimize
from numpy.typing import NDArray

from ..frf import FrequencyResponse
from ..model import PARAMETER_NAMES, PARAMETER_SPECS, Parameters, approximations, transfer_parts
from .records import MeasuredRoot
from .residuals import Dataset

__all__ = ["initial_guess", "lmfit_parameters", "measured_dynamics"]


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


def _local_fit(
    f: NDArray, h: NDArray, sigma: NDArray, model, x0: list[float]
) -> tuple[NDArray, NDArray] | None:
    """Weighted least squares of a low-order local model to s H(s).

    Returns the estimate and its covariance (the Re and Im parts of each
    point's error have variance sigma^2 / 2; the covariance is scaled up by
    the reduced chi-square when that exceeds 1), or None if the fit fails.
    """
    w = 2 * np.pi * f
    data = h * 1j * w
    weight = np.sqrt(2.0) / (sigma * w)

    def residual(x):
        e = (model(x, 1j * w) - data) * weight
        return np.concatenate([e.real, e.imag])

    try:
        sol = scipy.optimize.least_squares(residual, x0, x_scale="jac", max_nfev=4000)
    except (ValueError, FloatingPointError):
        return None
    if not sol.success:
        return None
    dof = 2 * len(f) - len(x0)
    redchi = float(np.sum(sol.fun**2)) / dof if dof > 0 else math.inf
    cov = np.linalg.pinv(sol.jac.T @ sol.jac) * max(1.0, redchi)
    return sol.x, cov


def _root(x: NDArray, cov: NDArray, w_index: int, zeta_index: int) -> MeasuredRoot:
    se = np.sqrt(np.clip(np.diag(cov), 0.0, None))
    return MeasuredRoot(
        frequency_hz=float(abs(x[w_index]) / (2 * np.pi)),
        frequency_se=float(se[w_index] / (2 * np.pi)),
        damping_ratio=float(x[zeta_index]),
        damping_se=float(se[zeta_index]),
    )


def measured_dynamics(
    frf: FrequencyResponse, reference: Parameters
) -> dict[str, MeasuredRoot | None]:
    """Read the low-frequency pole and zero and the mid-range zero off a measured tension FRF.

    This is what one reads off a Bode plot, made precise: low-order rational
    models, independent of the physical model, are fitted to ``s F_M/U_F``
    (the integrator of the velocity input removed), weighted by sigma.
    Below three times the low-frequency pole, a gain times a zero pair over a
    pole pair, with a delay, gives the pole and the zero. Above 2.5 times the
    pole, a gain times one zero pair, with a delay, gives the mid-range zero.
    ``reference`` (e.g. the fitted parameters) only gives the start values.
    Each root carries the standard errors of its frequency and damping ratio
    from the local fit's covariance (which holds as far as the local model
    describes the data in its band).

    Returns
    -------
    dict
        ``lfp``, ``lfz``, ``mrz`` -> :class:`~sysid_jms.fit.records.MeasuredRoot`;
        None when the data do not show it (the feature outside the measured
        band, or the local fit failing).
    """
    f, h, sig = frf.frequency_hz, frf.value, frf.sigma
    approx = approximations(reference, alpha=frf.alpha)
    out: dict[str, MeasuredRoot | None] = {"lfp": None, "lfz": None, "mrz": None}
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
        got = _local_fit(
            f[low], h[low], sig[low], pole_zero, [k0, wz, 0.05, wp, 0.05, reference.tau]
        )
        if got is not None and got[0][1] > 0 and got[0][3] > 0:
            out["lfz"], out["lfp"] = _root(*got, 1, 2), _root(*got, 3, 4)

    def zero_only(x, s):
        k, a, zz, tau = x
        return k * (1 + 2 * zz * s / a + (s / a) ** 2) * np.exp(-s * tau)

    high = f >= 2.5 * approx["lfp"]
    if high.sum() >= 5 and f[high].min() < 0.9 * approx["mrz"] < f[high].max() / 1.1:
        k0 = float(np.abs(h[high][0]) * 2 * np.pi * f[high][0])
        got = _local_fit(f[high], h[high], sig[high], zero_only, [k0, wm, 0.05, reference.tau])
        if got is not None and got[0][1] > 0:
            out["mrz"] = _root(*got, 1, 2)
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
    """Lmfit Parameters bounded below as the model allows (0, or a strictly positive minimum)."""
    params = lmfit.Parameters()
    for name in PARAMETER_NAMES:
        spec = PARAMETER_SPECS[name]
        low = spec.minimum if spec.strictly_positive else 0.0
        params.add(name, value=max(getattr(p, name), low), vary=name in free, min=low)
    return params
