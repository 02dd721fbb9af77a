"""python-control realisations of the AA model: a well-scaled state space and transfer functions.

These are rational models, so a delay ``tau > 0`` enters through a Padé
approximation of the order asked for; :func:`~sysid_jms.model.frequency_response`
keeps the delay exact and is what fits use.
"""

from __future__ import annotations

import control
import numpy as np
import scipy.linalg
from numpy.polynomial import Polynomial

from ..exceptions import ParameterError
from .parameters import Parameters
from .response import OUTPUTS, _check_alpha, transfer_parts

__all__ = ["STATE_NAMES", "state_space", "transfer_function"]

#: Physical states of :func:`state_space` before scaling: antagonist actuator
#: position [m], load-cell spring force k_lc (x_ANT - x_LC) [N], elbow position
#: [m], load-cell velocity [m/s], elbow velocity [m/s].
STATE_NAMES: tuple[str, ...] = ("x_ant", "f_lc", "x_el", "v_lc", "v_el")

_DEFAULT_PADE_ORDER = 4


def _delay_block(tau: float, pade_order: int) -> control.TransferFunction | None:
    if tau == 0.0:
        return None
    if not (isinstance(pade_order, int) and 1 <= pade_order <= 10):
        raise ParameterError(f"pade_order must be an integer from 1 to 10, got {pade_order!r}")
    num, den = control.pade(tau, pade_order)
    return control.tf(num, den)


def state_space(
    params: Parameters, *, alpha: float, pade_order: int = _DEFAULT_PADE_ORDER
) -> control.StateSpace:
    """Return the model as a python-control StateSpace, input U_F, outputs F_M, F_A, X_EL.

    The states are :data:`STATE_NAMES`, each divided by a power-of-two scale
    chosen by matrix balancing: the load-cell mode (near 2.3 kHz for Table I)
    and the elbow mode then sit in one well-conditioned matrix. Writing the
    load-cell stretch as a force state keeps F_M free of cancellation.

    Parameters
    ----------
    params : Parameters
        Physical parameters (SI).
    alpha : float
        Decoupling gain.
    pade_order : int, optional
        Order of the Padé approximation of ``tau``; used only when tau > 0.

    Returns
    -------
    control.StateSpace
        1 input (``u_f``), 3 outputs (``tension``, ``applied``, ``position``).
    """
    alpha = _check_alpha(alpha)
    p = params
    # x = [x_ant, f_lc, x_el, v_lc, v_el]; x_lc = x_ant - f_lc / k_lc.
    # Antagonist tendon stretch x_lc + x_el = x_ant - f_lc/k_lc + x_el.
    stretch = np.array([1.0, -1.0 / p.k_lc, 1.0, 0.0, 0.0])
    stretch_rate = np.array([0.0, 0.0, 0.0, 1.0, 1.0])
    applied = p.k_ant * stretch + p.c_ant * stretch_rate  # F_A row, no feedthrough
    lc_force = np.array([0.0, 1.0, 0.0, -p.c_lc, 0.0])  # F_M row; + c_lc u
    a = np.zeros((5, 5))
    b = np.zeros(5)
    a[0] = 0.0
    b[0] = 1.0  # x_ant' = u
    a[1, 3] = -p.k_lc
    b[1] = p.k_lc  # f_lc' = k_lc (u - v_lc)
    a[2, 4] = 1.0  # x_el' = v_el
    a[3] = (lc_force - applied) / p.m_lc
    b[3] = p.c_lc / p.m_lc
    elbow = -applied.copy()
    elbow[2] -= p.k_theta + p.k_ag
    elbow[4] -= p.c_el + p.c_ag
    elbow[0] += alpha * p.k_ag
    a[4] = elbow / p.m_el
    b[4] = alpha * p.c_ag / p.m_el
    c = np.vstack([lc_force, applied, np.eye(5)[2]])
    d = np.array([[p.c_lc], [0.0], [0.0]])
    # Diagonal similarity x = T z with T = diag(scale): z' = T^-1 A T z + T^-1 B u.
    _, (scale, _) = scipy.linalg.matrix_balance(a, permute=False, separate=True)
    a_z = a * scale[np.newaxis, :] / scale[:, np.newaxis]
    b_z = (b / scale)[:, np.newaxis]
    c_z = c * scale[np.newaxis, :]
    plant = control.ss(
        a_z, b_z, c_z, d, inputs=["u_f"], outputs=list(OUTPUTS), states=list(STATE_NAMES)
    )
    delay = _delay_block(p.tau, pade_order)
    if delay is None:
        return plant
    return control.series(control.ss(delay), plant)


def transfer_function(
    params: Parameters, *, alpha: float, pade_order: int = _DEFAULT_PADE_ORDER
) -> control.TransferFunction:
    """Return the model as a python-control TransferFunction (3 outputs x 1 input).

    The coefficients are the expanded polynomials of eqs. (8)-(11); they are
    a faithful representation, but evaluate them with
    :func:`~sysid_jms.model.frequency_response` for accuracy and speed.

    Parameters
    ----------
    params : Parameters
        Physical parameters (SI).
    alpha : float
        Decoupling gain.
    pade_order : int, optional
        Order of the Padé approximation of ``tau``; used only when tau > 0.

    Returns
    -------
    control.TransferFunction
    """
    alpha = _check_alpha(alpha)
    s = Polynomial([0.0, 1.0])
    parts = transfer_parts(params, s, alpha)
    den = (s * parts["delta"]).coef[::-1]
    num = [[list(parts[name].trim().coef[::-1])] for name in OUTPUTS]
    tf = control.tf(num, [[list(den)]] * len(OUTPUTS), inputs=["u_f"], outputs=list(OUTPUTS))
    delay = _delay_block(params.tau, pade_order)
    return tf if delay is None else tf * delay
