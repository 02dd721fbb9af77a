"""Synthetic FRFs with known truth: the model's response plus complex Gaussian noise of known sigma.

For tests, benchmarks and Monte Carlo studies of the fit, and for planning an
experiment ("how well would this noise level determine k_theta?").
"""

from __future__ import annotations

import numpy as np
from numpy.typing import ArrayLike

from ..model import Parameters, frequency_response
from .response import FrequencyResponse

__all__ = ["synthetic_frf"]


def synthetic_frf(
    params: Parameters,
    frequency_hz: ArrayLike,
    *,
    alpha: float,
    output: str,
    rng: np.random.Generator,
    relative_sigma: float = 2e-3,
    sigma_floor: float | None = None,
    dataset: str | None = None,
) -> FrequencyResponse:
    """Return the model's FRF with noise: ``sigma = relative_sigma |H| + sigma_floor``.

    Parameters
    ----------
    params : Parameters
        The truth.
    frequency_hz : array_like
        Frequencies [Hz].
    alpha : float
        Decoupling gain.
    output : {"tension", "applied", "position"}
    rng : numpy.random.Generator
    relative_sigma : float, optional
        Noise proportional to the response.
    sigma_floor : float, optional
        Noise floor, in the output's unit; default 1e-3 N s/m for tensions and
        1e-9 s for position.
    dataset : str, optional
        Name; default ``alpha<alpha>``.

    Returns
    -------
    FrequencyResponse
        Unflagged points; each complex error has standard deviation ``sigma``.
    """
    f = np.asarray(frequency_hz, dtype=float)
    h = frequency_response(params, f, alpha=alpha).output(output)  # type: ignore[arg-type]
    floor = sigma_floor if sigma_floor is not None else (1e-9 if output == "position" else 1e-3)
    sigma = relative_sigma * np.abs(h) + floor
    noise = sigma / np.sqrt(2) * (rng.standard_normal(f.size) + 1j * rng.standard_normal(f.size))
    n = f.size
    return FrequencyResponse(
        dataset=dataset or f"alpha{alpha:g}",
        alpha=alpha,
        output=output,
        frequency_hz=f,
        value=h + noise,
        sigma=sigma,
        snr_db=20 * np.log10(np.abs(h) / sigma),
        thd_pct=np.zeros(n),
        n_used=np.zeros(n, dtype=np.int64),
        flags=((),) * n,
        step=np.arange(n),
        window_start_s=np.full(n, np.nan),
        window_stop_s=np.full(n, np.nan),
    )
