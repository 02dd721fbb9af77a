"""Frequency responses of the damped, delayed AA model (paper eqs. 1-11).

The 2-DOF force balance is solved per frequency in closed form, with every
numerator and the characteristic polynomial written in the factored shape of
the paper's eqs. (8)-(11), so nothing stiff is ever expanded. Each spring
``k`` carries a Kelvin-Voigt damper ``c`` in parallel (impedance ``k + c s``);
the actuator commands are delayed by ``tau``. See docs/model.md.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any, Literal

import numpy as np
from numpy.typing import ArrayLike, NDArray

from ..exceptions import ParameterError
from .parameters import Parameters

__all__ = ["OUTPUTS", "ModelResponse", "Output", "frequency_response", "transfer_parts"]

Output = Literal["tension", "applied", "position"]
#: The model's outputs: measured tension F_M [N], applied tension F_A [N] and
#: joint (antagonist insertion) position X_EL [m]; the input is U_F [m/s].
OUTPUTS: tuple[Output, ...] = ("tension", "applied", "position")


#: Largest decoupling gain the model computes with (the ideal one is about k_ant / k_ag ~ 0.7).
MAX_ALPHA_MODEL = 1e3


def _check_alpha(alpha: float) -> float:
    try:
        alpha = float(alpha)
    except (TypeError, ValueError, OverflowError):
        raise ParameterError(f"alpha must be a number, got {alpha!r:.40}") from None
    if not np.isfinite(alpha):
        raise ParameterError(f"alpha must be finite, got {alpha!r}")
    if abs(alpha) > MAX_ALPHA_MODEL:
        raise ParameterError(f"alpha must lie within +-{MAX_ALPHA_MODEL:g}, got {alpha!r}")
    return alpha


def transfer_parts(p: Parameters, s: Any, alpha: float) -> dict[str, Any]:
    """Numerators and characteristic polynomial of the delay-free model at ``s``.

    The transfer function from U_F to output ``o`` is
    ``exp(-s tau) * parts[o] / (s * parts["delta"])``.

    Parameters
    ----------
    p : Parameters
        Physical parameters (SI).
    s : complex array or numpy.polynomial.Polynomial
        The Laplace variable [rad/s]; a Polynomial in s gives coefficients.
    alpha : float
        Decoupling gain.

    Returns
    -------
    dict
        ``"tension"``, ``"applied"``, ``"position"`` (numerators of eqs. 9-11,
        with Kelvin-Voigt damping) and ``"delta"`` (eq. 8), of the same type as ``s``.
    """
    k_ag = p.k_ag + p.c_ag * s
    k_ant = p.k_ant + p.c_ant * s
    k_lc = p.k_lc + p.c_lc * s
    k_th = p.k_theta + p.c_el * s
    lc_inertia = p.m_lc * s**2
    el_inertia = p.m_el * s**2
    # Elbow held by theta and the agonist, which moves by alpha * x_ANT: the
    # low-frequency-zero subsystem of Fig. 3(b), (1 + alpha) k_AG in eq. (15).
    elbow_zero = el_inertia + k_th + (1.0 + alpha) * k_ag
    elbow_all = el_inertia + k_ant + k_ag + k_th
    return {
        # eq. (9) numerator (without the s of the velocity input)
        "tension": k_lc * (lc_inertia * elbow_all + k_ant * elbow_zero),
        # eq. (10)
        "applied": k_ant * (k_lc * elbow_zero + alpha * k_ag * lc_inertia),
        # eq. (11)
        "position": alpha * k_ag * (lc_inertia + k_lc + k_ant) - k_lc * k_ant,
        # eq. (8)
        "delta": (lc_inertia + k_lc) * elbow_all + k_ant * (el_inertia + k_th + k_ag),
    }


@dataclass(frozen=True)
class ModelResponse:
    """Model frequency responses from the antagonist velocity command U_F.

    Attributes
    ----------
    frequency_hz : ndarray
        Frequencies [Hz], 1-D.
    alpha : float
        Decoupling gain (x_AG = alpha x_ANT); 0 is dedicated control.
    tension : ndarray
        F_M / U_F, measured (load cell) tension [N s/m], complex.
    applied : ndarray
        F_A / U_F, applied antagonist tension [N s/m], complex.
    position : ndarray
        X_EL / U_F, joint position [s], complex.
    """

    frequency_hz: NDArray[np.float64]
    alpha: float
    tension: NDArray[np.complex128]
    applied: NDArray[np.complex128]
    position: NDArray[np.complex128]

    def __post_init__(self) -> None:
        n = self.frequency_hz.shape
        for name in OUTPUTS:
            if getattr(self, name).shape != n:
                raise ValueError(
                    f"ModelResponse.{name} has shape {getattr(self, name).shape}, "
                    f"expected {n} like frequency_hz"
                )

    def output(self, name: Output) -> NDArray[np.complex128]:
        """Return the response of one output by name."""
        if name not in OUTPUTS:
            raise ValueError(f"unknown output {name!r}; known: {', '.join(OUTPUTS)}")
        return getattr(self, name)


def frequency_response(
    params: Parameters, frequency_hz: ArrayLike, *, alpha: float
) -> ModelResponse:
    """Evaluate the model's frequency responses, with the delay exact.

    Vectorised over frequency; it is the model evaluation used inside fits.

    Parameters
    ----------
    params : Parameters
        Physical parameters (SI).
    frequency_hz : array_like
        Frequencies [Hz], each > 0.
    alpha : float
        Decoupling gain; 0 for dedicated control.

    Returns
    -------
    ModelResponse
        Complex responses of F_M, F_A and X_EL per unit U_F.

    Raises
    ------
    ParameterError
        If alpha is not finite.
    ValueError
        If a frequency is not finite and positive.

    Examples
    --------
    >>> from sysid_jms.model import preset
    >>> r = frequency_response(preset("table1"), [1.0, 10.0], alpha=0.0)
    >>> r.tension.shape
    (2,)
    """
    alpha = _check_alpha(alpha)
    f = np.atleast_1d(np.asarray(frequency_hz, dtype=float))
    if f.ndim != 1:
        raise ValueError(f"frequency_hz must be 1-D, got shape {f.shape}")
    if not np.all(np.isfinite(f) & (f > 0)):
        raise ValueError("frequency_hz must be finite and > 0")
    s = 2j * np.pi * f
    parts = transfer_parts(params, s, alpha)
    common = np.exp(-s * params.tau) / (s * parts["delta"])
    return ModelResponse(
        frequency_hz=f,
        alpha=alpha,
        tension=parts["tension"] * common,
        applied=parts["applied"] * common,
        position=parts["position"] * common,
    )
