"""The transient test: a lightly damped mode's ringing is flagged or excluded, steady data pass.

The recordings come from a generator written here (an analytic second-order
mode driven by a sine switched on from rest, plus white or AR(1) noise); it
shares no code with ``sysid_jms``. Seeds are fixed, so every test is
deterministic.
"""

from __future__ import annotations

import math

import numpy as np
import pytest
import scipy.signal

from sysid_jms.frf import estimate_steps

FS = 2000.0
MODE_HZ = 12.0
U = 0.1
SNR = 50.0  # |H| / CRB-sigma over the planned window


def ringing_steps(f, zeta, trials, *, seed, t0=0.0, length_s=4.0, noise="white"):
    """Steps of a mode ``x'' + 2 z wn x' + wn^2 x = wn^2 u``, u = U sin(w t + phi) on from t = 0.

    The step is recorded from ``t0`` [s] after the switch-on for
    ``length_s``. Returns (time, commands, outputs, truth): position = x,
    tension = 20 + x' / wn, each with noise at ``SNR``.
    """
    rng = np.random.default_rng(seed)
    n = int(round(length_s * FS))
    t = t0 + np.arange(n) / FS
    wn, w = 2 * math.pi * MODE_HZ, 2 * math.pi * f
    sig, wd = zeta * wn, wn * math.sqrt(1 - zeta**2)
    h = wn**2 / (wn**2 - w**2 + 2j * zeta * wn * w)
    truth = {"position": h, "tension": 1j * w * h / wn}
    commands, outputs = [], []
    for _ in range(trials):
        phi = rng.uniform(0, 2 * math.pi)
        steady = U * h * np.exp(1j * (w * t + phi))
        xp, vp = steady.imag, (1j * w * steady).imag
        # the homogeneous part that starts the mode from rest at t = 0
        x0, v0 = (U * h * np.exp(1j * phi)).imag, (1j * w * U * h * np.exp(1j * phi)).imag
        a = -x0
        b = (-v0 + sig * a) / wd
        env = np.exp(-sig * t)
        x = xp + env * (a * np.cos(wd * t) + b * np.sin(wd * t))
        v = vp + env * ((-sig * a + wd * b) * np.cos(wd * t) + (-sig * b - wd * a) * np.sin(wd * t))
        clean = {"position": x, "tension": 20.0 + v / wn}
        out = {}
        for k, hk in truth.items():
            sigma = abs(hk) * U * math.sqrt(n) / (2 * SNR)
            e = rng.standard_normal(n)
            if noise == "ar0.95":  # AR(1), the same density at f as white noise of sigma
                e = scipy.signal.lfilter([1.0], [1.0, -0.95], e)
                e *= abs(1 - 0.95 * np.exp(-2j * math.pi * f / FS))
            out[k] = clean[k] + sigma * e
        commands.append(U * np.sin(w * t + phi))
        outputs.append(out)
    return t, commands, outputs, truth


def run(f, zeta, trials, **kw):
    """Estimate the steps; per point: (flagged unsettled, |e|^2 / sigma^2, window moved)."""
    t, cmd, outs, truth = ringing_steps(f, zeta, trials, **kw)
    est = estimate_steps([t] * trials, cmd, outs, [f] * trials, tension_key=None)
    rows = []
    for e in est:
        for k, hk in truth.items():
            z = abs(e.values[k] - hk) ** 2 / e.sigma[k] ** 2
            rows.append(("unsettled" in e.flags[k], bool(e.flags[k]), z, e.n_used < t.size))
    return rows


def test_on_resonance_ringing_of_a_lightly_damped_mode_is_flagged():
    """zeta = 0.01 at 12 Hz driven at 12 Hz from rest (a decay time of 1.3 s in a 4 s step).

    Unflagged, the window's bias is 3-5 sigma (mean |e|^2 / sigma^2 about 20,
    as before this test). Over 40 trials (80 points), 78 of 80 are flagged
    ``unsettled`` (``scripts/mc_noise.py``: 200 of 200 in every such cell);
    the test asks for at least 95 %.
    """
    rows = run(12.0, 0.01, 40, seed=1)
    flagged = np.mean([r[0] for r in rows])
    assert flagged >= 0.95, flagged


@pytest.mark.parametrize("f, zeta", [(12.0, 0.02), (11.0, 0.05)])
def test_unflagged_points_near_resonance_are_calibrated(f, zeta):
    """Near resonance, the points left unflagged (window moved, or ringing immaterial) are honest.

    120 trials give 240 points; the mean of |e|^2 / sigma^2 (about unit
    variance) then has a standard error of 0.065 when every point is
    unflagged, and the bound 1.12 has a power of 0.9 to catch a 20 %
    miscalibration (mean 1.2) with 214 points or more; the test asks for 150 or
    more. Here: 234 points at 1.108 (12 Hz) and 240 at 0.967 (11 Hz); before
    this test these cells read 1.6-1.9 in ``scripts/mc_noise.py``.
    """
    rows = run(f, zeta, 120, seed=2)
    z = np.array([r[2] for r in rows if not r[1]])
    assert z.size >= 150, z.size
    assert 0.75 < z.mean() < 1.12 + 0.2 * (z.size < 214), (z.mean(), z.size)


def test_steady_ar095_noise_is_rarely_flagged():
    """Steady data under AR(0.95) noise (11 Hz, 1.2 s): no more than 1 % of 400 points flagged.

    The mode was switched on 30 s before the step (its ringing decayed by
    e^-45), so the data are steady; 3 of the 400 points are flagged here
    (0.75 %: the test's significance takes the noise level at f for pairs up
    to 12 bins away, and AR(0.95) noise is steep there).
    """
    rows = run(11.0, 0.02, 200, seed=3, t0=30.0, length_s=1.2, noise="ar0.95")
    assert np.mean([r[0] for r in rows]) <= 0.01


def test_a_settled_mode_passes_with_its_whole_window():
    """The mode of the first test, settled (recorded from 30 s): nothing flagged, windows kept."""
    rows = run(12.0, 0.01, 40, seed=4, t0=30.0)
    assert not any(r[1] for r in rows)
    assert np.mean([r[3] for r in rows]) <= 0.05
    assert 0.7 < np.mean([r[2] for r in rows]) < 1.3


def test_ringing_away_from_f_does_not_inflate_sigma():
    """A 12 Hz mode (zeta 0.02) rings through a step at 20 Hz: sigma stays honest.

    The ringing's skirts (many bins each below the lines' bound) lift the
    noise level read at 20 Hz unless they are left out: mean |e|^2 / sigma^2
    is 0.727 here without that (sigma 1.17 times too large), 0.938 with it.
    250 trials give 500 points; the mean's standard error is about 0.045, so
    the bounds [0.84, 1.142] catch the old 0.727 with probability 0.99, a
    20 % miscalibration upwards (mean 1.2) with probability 0.9, and fail a
    calibrated sigma with probability below 0.01. (Skirts that come within 8
    bins of f are kept: there they are part of the error at f.)
    """
    rows = run(20.0, 0.02, 250, seed=5)
    z = np.array([r[2] for r in rows if not r[1]])
    assert z.size >= 480, z.size
    assert 0.84 < z.mean() < 1.142, z.mean()
