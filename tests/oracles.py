"""Independent oracles the tests share: written from the paper, sharing no code with sysid_jms."""

from __future__ import annotations

import numpy as np


def direct_solve(p, freq_hz, alpha):
    """Independent oracle: solve eqs. (1)-(2) with Kelvin-Voigt dampers as a 2x2 system."""
    out = {"tension": [], "applied": [], "position": []}
    for f in freq_hz:
        s = 2j * np.pi * f
        k_ag, k_ant = p.k_ag + p.c_ag * s, p.k_ant + p.c_ant * s
        k_lc, k_th = p.k_lc + p.c_lc * s, p.k_theta + p.c_el * s
        x_ant = np.exp(-s * p.tau) / s  # velocity command U_F = 1, delayed
        # unknowns [x_lc, x_el]
        m = np.array(
            [
                [p.m_lc * s**2 + k_lc + k_ant, k_ant],
                [k_ant, p.m_el * s**2 + k_ant + k_th + k_ag],
            ]
        )
        rhs = np.array([k_lc * x_ant, k_ag * alpha * x_ant])
        x_lc, x_el = np.linalg.solve(m, rhs)
        out["tension"].append(k_lc * (x_ant - x_lc))
        out["applied"].append(k_ant * (x_lc + x_el))
        out["position"].append(x_el)
    return {k: np.array(v) for k, v in out.items()}
