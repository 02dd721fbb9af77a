"""python-control realisations agree with the exact frequency responses, in frequency and time."""

from __future__ import annotations

import control
import numpy as np
import pytest

from sysid_jms.model import OUTPUTS, frequency_response, preset, state_space, transfer_function

DAMPED = preset("damped")
F_HZ = np.logspace(0, np.log10(200.0), 40)


@pytest.mark.parametrize("alpha", [0.0, 1.5])
def test_state_space_and_tf_equal_frequency_response_without_delay(alpha):
    p = DAMPED.replace(tau=0.0)
    r = frequency_response(p, F_HZ, alpha=alpha)
    s = 2j * np.pi * F_HZ
    ss = state_space(p, alpha=alpha)
    tf = transfer_function(p, alpha=alpha)
    assert ss.noutputs == 3 and ss.ninputs == 1 and ss.nstates == 5
    g_ss = ss(s)  # (outputs, inputs, freq)
    g_tf = tf(s)
    for i, name in enumerate(OUTPUTS):
        np.testing.assert_allclose(g_ss[i, 0], r.output(name), rtol=1e-9, err_msg=name)
        np.testing.assert_allclose(g_tf[i, 0], r.output(name), rtol=1e-7, err_msg=name)


def test_pade_delay_is_close_to_the_exact_delay_below_80_hz():
    f = np.linspace(1.0, 80.0, 30)
    r = frequency_response(DAMPED, f, alpha=1.5)
    g = state_space(DAMPED, alpha=1.5, pade_order=4)(2j * np.pi * f)
    np.testing.assert_allclose(g[0, 0], r.tension, rtol=1e-6)
    # order 1 is visibly worse at 80 Hz: the order is honoured
    g1 = state_space(DAMPED, alpha=1.5, pade_order=1)(2j * np.pi * f)
    assert np.max(np.abs(g1[0, 0] / r.tension - 1)) > 1e-4


def steady_phasor(t, y, omega, t_from):
    keep = t >= t_from
    basis = np.column_stack([np.cos(omega * t[keep]), np.sin(omega * t[keep]), np.ones(keep.sum())])
    (a, b, _), *_ = np.linalg.lstsq(basis, y[keep], rcond=None)
    return a - 1j * b


@pytest.mark.parametrize("freq_hz", [3.0, 11.0, 40.0])
def test_time_domain_state_space_matches_frequency_response(freq_hz):
    # The delay-free realisation driven by the delayed command must settle onto the
    # exact (delayed) frequency response: a time-domain check of gain, phase and delay sign.
    alpha = 1.5
    omega = 2 * np.pi * freq_hz
    t = np.arange(0.0, 3.0, 1e-4)
    u = np.cos(omega * (t - DAMPED.tau))
    ss = state_space(DAMPED.replace(tau=0.0), alpha=alpha)
    resp = control.forced_response(ss, t, u)
    expected = frequency_response(DAMPED, [freq_hz], alpha=alpha)
    for i, name in enumerate(OUTPUTS):
        h = steady_phasor(t, resp.outputs[i], omega, t_from=2.0)
        h_ref = expected.output(name)[0]
        assert abs(h - h_ref) / abs(h_ref) < 2e-3, (name, h, h_ref)


def test_bad_pade_order_is_rejected():
    with pytest.raises(ValueError, match="pade_order"):
        state_space(DAMPED, alpha=0.0, pade_order=0)
