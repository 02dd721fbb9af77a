"""python-control realisations of the AA model: a well-scaled state space and transfer functions.

These are rational models, so a delay ``tau > 0`` enters through a Padé
approximation of the order asked for; :func:`~sysid_jms.model.frequency_response`
keeps the delay exact and is what fits use.
"""

from __future__ import annotations

from typing import TYPE_CHECKING

import numpy as np
from numpy.polynomial import Polynomial

from ..exceptions import ParameterError
from .parameters import Parameters
from .response import OUTPUTS, _check_alpha, transfer_parts

if TYPE_CHECKING:  # python-control is heavy (about 2.5 s to import): imported where it is used
    import control

__all__ = [
    "PHYSICAL_OUTPUTS",
    "STATE_NAMES",
    "balance",
    "physical_matrices",
    "state_space",
    "transfer_function",
]

#: Physical states of :func:`state_space` before scaling: antagonist actuator
#: position [m], load-cell spring force k_lc (x_ANT - x_LC) [N], elbow position
#: [m], load-cell velocity [m/s], elbow velocity [m/s].
STATE_NAMES: tuple[str, ...] = ("x_ant", "f_lc", "x_el", "v_lc", "v_el")

_DEFAULT_PADE_ORDER = 4


def _delay_block(tau: float, pade_order: int) -> control.TransferFunction | None:
    import control

    if tau == 0.0:
        return None
    if not (isinstance(pade_order, int) and 1 <= pade_order <= 10):
        raise ParameterError(f"pade_order must be an integer from 1 to 10, got {pade_order!r}")
    num, den = control.pade(tau, pade_order)
    return control.tf(num, den)


#: Outputs of :func:`physical_matrices`: the three model outputs plus the
#: agonist tendon tension [N] (not measured; used to detect agonist slack).
PHYSICAL_OUTPUTS: tuple[str, ...] = (*OUTPUTS, "agonist")


def physical_matrices(
    params: Parameters, *, alpha: float
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Return the delay-free state-space matrices in physical, unscaled states.

    States are :data:`STATE_NAMES`; outputs are :data:`PHYSICAL_OUTPUTS`
    (F_M, F_A, X_EL and the agonist tension F_AG, all dynamic parts about the
    operating point); the input is U_F [m/s].

    Parameters
    ----------
    params : Parameters
        Physical parameters (SI); ``tau`` is ignored.
    alpha : float
        Decoupling gain.

    Returns
    -------
    a, b, c, d : ndarray
        Shapes (5, 5), (5, 1), (4, 5), (4, 1).
    """
    alpha = _check_alpha(alpha)
    p = params
    # x = [x_ant, f_lc, x_el, v_lc, v_el]; x_lc = x_ant - f_lc / k_lc.
    # Antagonist tendon stretch x_lc + x_el = x_ant - f_lc/k_lc + x_el.
    stretch = np.array([1.0, -1.0 / p.k_lc, 1.0, 0.0, 0.0])
    stretch_rate = np.array([0.0, 0.0, 0.0, 1.0, 1.0])
    applied = p.k_ant * stretch + p.c_ant * stretch_rate  # F_A row, no feedthrough
    lc_force = np.array([0.0, 1.0, 0.0, -p.c_lc, 0.0])  # F_M row; + c_lc u
    # Agonist tendon stretch alpha x_ant - x_el; F_AG row, + alpha c_ag u.
    agonist = np.array([alpha * p.k_ag, 0.0, -p.k_ag, 0.0, -p.c_ag])
    a = np.zeros((5, 5))
    b = np.zeros(5)
    b[0] = 1.0  # x_ant' = u
    a[1, 3] = -p.k_lc
    b[1] = p.k_lc  # f_lc' = k_lc (u - v_lc)
    a[2, 4] = 1.0  # x_el' = v_el
    a[3] = (lc_force - applied) / p.m_lc
    b[3] = p.c_lc / p.m_lc
    elbow = agonist - applied
    elbow[2] -= p.k_theta
    elbow[4] -= p.c_el
    a[4] = elbow / p.m_el
    b[4] = alpha * p.c_ag / p.m_el
    c = np.vstack([lc_force, applied, np.eye(5)[2], agonist])
    d = np.array([[p.c_lc], [0.0], [0.0], [alpha * p.c_ag]])
    return a, b[:, np.newaxis], c, d


def balance(
    a: np.ndarray, b: np.ndarray, c: np.ndarray
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Scale states by powers of two (x = T z) so that ``a`` is well conditioned.

    Returns
    -------
    a_z, b_z, c_z : ndarray
        The scaled matrices ``T^-1 a T``, ``T^-1 b``, ``c T``.
    scale : ndarray
        The diagonal of T.
    """
    import scipy.linalg

    _, (scale, _) = scipy.linalg.matrix_balance(a, permute=False, separate=True)
    return (
        a * scale[np.newaxis, :] / scale[:, np.newaxis],
        b / scale[:, np.newaxis],
        c * scale[np.newaxis, :],
        scale,
    )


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
    import control

    a, b, c, d = physical_matrices(params, alpha=alpha)
    a_z, b_z, c_z, _ = balance(a, b, c[:3])
    plant = control.ss(
        a_z, b_z, c_z, d[:3], inputs=["u_f"], outputs=list(OUTPUTS), states=list(STATE_NAMES)
    )
    delay = _delay_block(params.tau, pade_order)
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
    import control

    alpha = _check_alpha(alpha)
    s = Polynomial([0.0, 1.0])
    parts = transfer_parts(params, s, alpha)
    den = (s * parts["delta"]).coef[::-1]
    num = [[list(parts[name].trim().coef[::-1])] for name in OUTPUTS]
    tf = control.tf(num, [[list(den)]] * len(OUTPUTS), inputs=["u_f"], outputs=list(OUTPUTS))
    delay = _delay_block(params.tau, pade_order)
    return tf if delay is None else tf * delay
