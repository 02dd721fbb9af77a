"""Exact poles/zeros against independent roots, and the paper's numbers for Table I."""

from __future__ import annotations

import numpy as np
import pytest
import scipy.linalg

from sysid_jms.model import (
    OUTPUTS,
    analyse,
    approximations,
    ideal_alpha,
    poles,
    preset,
    state_space,
    zeros,
)

TABLE1 = preset("table1")


def test_table1_low_frequency_pole_is_near_11_66_hz():
    lfp = poles(TABLE1)[0]
    assert lfp.kind == "pair" and lfp.damping_ratio == 0.0
    assert abs(lfp.frequency_hz - 11.66) < 0.01
    assert abs(approximations(TABLE1, alpha=0.0)["lfp"] - 11.66) < 0.01
    # the second pole pair is the load-cell mode near 2.3 kHz
    assert 2200 < poles(TABLE1)[1].frequency_hz < 2400


def test_ideal_decoupling_gain_is_near_0_625():
    ia = ideal_alpha(TABLE1)
    assert abs(ia["approx"] - TABLE1.k_ant / TABLE1.k_ag) < 1e-15
    assert abs(ia["exact"] - 0.625) < 0.003 and abs(ia["approx"] - 0.625) < 0.003
    # exact alpha really removes the DC coupling: numerator of (11) at s = 0
    p = TABLE1
    a = ia["exact"]
    assert abs(a * p.k_ag * (p.k_lc + p.k_ant) - p.k_lc * p.k_ant) < 1e-6 * p.k_lc * p.k_ant


def paper_delta(p, s):
    return (p.m_lc * s**2 + p.k_lc) * (p.m_el * s**2 + p.k_ant + p.k_ag + p.k_theta) + p.k_ant * (
        p.m_el * s**2 + p.k_ag + p.k_theta
    )


def test_exact_poles_are_roots_of_paper_eq_8():
    for root in poles(TABLE1):
        s = root.s
        scale = abs(TABLE1.k_lc * (TABLE1.m_el * s**2))
        assert abs(paper_delta(TABLE1, s)) < 1e-12 * scale


@pytest.mark.parametrize(("alpha", "lfz_hz"), [(0.0, 9.88), (1.5, 13.76)])
def test_zeros_for_dedicated_and_decoupled_match_paper_approximations(alpha, lfz_hz):
    tension = zeros(TABLE1, "tension", alpha=alpha)
    applied = zeros(TABLE1, "applied", alpha=alpha)
    assert [z.kind for z in tension] == ["pair", "pair"]
    assert [z.kind for z in applied] == ["pair"]
    assert abs(approximations(TABLE1, alpha=alpha)["lfz"] - lfz_hz) < 0.01
    # eq. (15) is exact for the applied tension's zero when alpha = 0, within 0.01% otherwise
    assert abs(applied[0].frequency_hz / lfz_hz - 1) < 1e-3
    # measured tension: LFZ within 1%, MRZ near eq. (21) = 68.48 Hz within 1%
    assert abs(tension[0].frequency_hz / lfz_hz - 1) < 0.01
    assert abs(tension[1].frequency_hz / 68.48 - 1) < 0.01


def test_position_zeros_depend_on_decoupling():
    assert zeros(TABLE1, "position", alpha=0.0) == ()
    # below the ideal gain the zeros are a real pair, one in the right half plane
    below = zeros(TABLE1, "position", alpha=0.5)
    assert sorted(z.damping_ratio for z in below) == [-1.0, 1.0]
    above = zeros(TABLE1, "position", alpha=1.5)
    assert len(above) == 1 and above[0].kind == "pair"


def transmission_zeros(a, b, c, d):
    """Finite generalised eigenvalues of the Rosenbrock system matrix (no polynomials)."""
    n = a.shape[0]
    m = np.block([[a, b], [c, d]])
    e = np.zeros_like(m)
    e[:n, :n] = np.eye(n)
    w = scipy.linalg.eigvals(m, e)
    return w[np.isfinite(w) & (np.abs(w) < 1e9)]


@pytest.mark.parametrize("alpha", [0.0, 1.5])
def test_damped_roots_match_state_space_roots(alpha):
    p = preset("damped").replace(tau=0.0)
    ss = state_space(p, alpha=alpha)
    eig = np.linalg.eigvals(ss.A)
    eig = eig[(np.abs(eig) > 1e-6) & (eig.imag >= 0)]
    ref = sorted(np.abs(eig) / (2 * np.pi))
    ours = [r.frequency_hz for r in poles(p)]
    np.testing.assert_allclose(ours, ref, rtol=1e-7)
    for i, name in enumerate(OUTPUTS):
        z_ref = transmission_zeros(ss.A, ss.B, ss.C[i : i + 1], ss.D[i : i + 1])
        z_ref = z_ref[z_ref.imag >= -1e-9 * np.abs(z_ref)]
        ref_hz = sorted(np.abs(z_ref) / (2 * np.pi))
        ours = [r.frequency_hz for r in zeros(p, name, alpha=alpha)]
        np.testing.assert_allclose(ours, ref_hz, rtol=1e-5, err_msg=name)


def test_analysis_reports_approximation_errors_against_exact_roots():
    a = analyse(TABLE1, alpha=0.0)
    by = {(e["name"], e["of"]): e for e in a.approx_errors}
    lfz = by[("lfz", "tension")]
    assert lfz["exact_hz"] == zeros(TABLE1, "tension", alpha=0.0)[0].frequency_hz
    assert lfz["error_hz"] == pytest.approx(lfz["approx_hz"] - lfz["exact_hz"])
    assert lfz["error_pct"] == pytest.approx(100 * lfz["error_hz"] / lfz["exact_hz"])
    assert by[("lfz", "applied")]["error_hz"] == pytest.approx(0.0, abs=1e-9)
    assert abs(by[("lfp", "poles")]["error_pct"]) < 0.1
