"""The model against the paper's closed forms (8)-(11) and an independent 2-DOF solve."""

from __future__ import annotations

import numpy as np
import pytest
from oracles import direct_solve

from sysid_jms.model import frequency_response, preset

TABLE1 = preset("table1")
FREQ_HZ = np.logspace(np.log10(0.1), np.log10(1000.0), 801)


def paper_closed_forms(p, s, alpha):
    """Eqs. (8)-(11) of the paper, typed in as printed."""
    k_ag, k_ant, k_lc, k_th, m_el, m_lc = p.k_ag, p.k_ant, p.k_lc, p.k_theta, p.m_el, p.m_lc
    delta = (m_lc * s**2 + k_lc) * (m_el * s**2 + k_ant + k_ag + k_th) + k_ant * (
        m_el * s**2 + k_ag + k_th
    )
    fm = (
        k_lc
        * (
            m_lc * s**2 * (m_el * s**2 + k_ant + k_ag + k_th)
            + k_ant * (m_el * s**2 + (1 + alpha) * k_ag + k_th)
        )
        / (s * delta)
    )
    fa = (
        k_lc * k_ant * (m_el * s**2 + (1 + alpha) * k_ag + k_th)
        + alpha * k_ant * k_ag * m_lc * s**2
    ) / (s * delta)
    xel = (alpha * k_ag * (m_lc * s**2 + k_lc + k_ant) - k_lc * k_ant) / (s * delta)
    return fm, fa, xel


def max_rel_err(a, b):
    return float(np.max(np.abs(a - b) / np.abs(b)))


@pytest.mark.parametrize("alpha", [0.0, 0.625, 1.5])
def test_undamped_model_equals_paper_closed_forms(alpha):
    r = frequency_response(TABLE1, FREQ_HZ, alpha=alpha)
    fm, fa, xel = paper_closed_forms(TABLE1, 2j * np.pi * FREQ_HZ, alpha)
    assert max_rel_err(r.tension, fm) < 1e-9
    assert max_rel_err(r.applied, fa) < 1e-9
    assert max_rel_err(r.position, xel) < 1e-9


@pytest.mark.parametrize("alpha", [0.0, 1.5])
def test_damped_delayed_model_equals_direct_two_dof_solve(alpha):
    p = preset("damped")
    f = np.logspace(0, np.log10(500.0), 60)
    r = frequency_response(p, f, alpha=alpha)
    ref = direct_solve(p, f, alpha)
    for name in ("tension", "applied", "position"):
        # the direct solve loses ~3 digits (k_lc / k_ant) in x_ant - x_lc
        assert max_rel_err(r.output(name), ref[name]) < 1e-10, name


def test_delay_is_a_pure_phase_lag():
    p = preset("damped")
    f = np.array([1.0, 10.0, 80.0])
    with_delay = frequency_response(p, f, alpha=1.5)
    without = frequency_response(p.replace(tau=0.0), f, alpha=1.5)
    ratio = with_delay.tension / without.tension
    np.testing.assert_allclose(np.abs(ratio), 1.0, rtol=1e-12)
    np.testing.assert_allclose(np.angle(ratio), -2 * np.pi * f * p.tau, atol=1e-12)


def test_low_frequency_limits_match_physics():
    # At DC the load cell and antagonist are in series against elbow-side springs:
    # F_M/U_F -> (series stiffness)/s; the velocity input integrates.
    p = TABLE1
    f = np.array([1e-4])
    s = 2j * np.pi * f
    r = frequency_response(p, f, alpha=0.0)
    k_elbow = p.k_ag + p.k_theta
    k_series = 1 / (1 / p.k_lc + 1 / p.k_ant + 1 / k_elbow)
    np.testing.assert_allclose(r.tension * s, k_series, rtol=1e-6)
    np.testing.assert_allclose(r.applied * s, k_series, rtol=1e-6)
    np.testing.assert_allclose(r.position * s, -k_series / k_elbow, rtol=1e-6)


def test_bad_frequency_and_alpha_are_rejected():
    with pytest.raises(ValueError, match="frequency_hz"):
        frequency_response(TABLE1, [0.0, 1.0], alpha=0.0)
    with pytest.raises(ValueError, match="alpha"):
        frequency_response(TABLE1, [1.0], alpha=float("inf"))
