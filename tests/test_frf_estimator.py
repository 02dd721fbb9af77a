"""The FRF estimator against known truth: calibration, efficiency, transients, drift, flags."""

from __future__ import annotations

import control
import numpy as np
import pytest
import scipy.signal
import scipy.stats
from helpers import PROTOCOLS

from sysid_jms.acquisition import SimulatedRig
from sysid_jms.excitation import build_sequence, load_protocol
from sysid_jms.frf import EstimatorSettings, estimate_step
from sysid_jms.model import frequency_response, preset, state_space

FS = 5000.0


def sine(t, h, u_amp, f):
    return np.real(h * u_amp * np.exp(2j * np.pi * f * t))


def test_sigma_is_calibrated_on_the_simulated_rig():
    """Chi-square test: sum |H_hat - H|^2 / sigma^2 over 192 points of 4 sweeps."""
    z = []
    for name, seed in (
        ("elbow_fe_decoupled", 1),
        ("elbow_fe_decoupled", 2),
        ("elbow_fe_dedicated", 3),
        ("elbow_fe_dedicated", 4),
    ):
        seq = build_sequence(load_protocol(PROTOCOLS / f"{name}.toml"))
        rig = SimulatedRig(seed=seed)
        truth = frequency_response(
            rig.specimen, [s.frequency_hz for s in seq.steps], alpha=seq.alpha
        )
        for st in seq.steps:
            rec = rig.play(seq, st.index)
            est = estimate_step(
                rec.time_s,
                rec.command_mps,
                {"tension": rec.tension_n, "position": rec.position_m},
                st.frequency_hz,
                planned=(st.measure_start, st.measure_start + st.n_measure),
            )
            assert est.flags == ()
            for out in ("tension", "position"):
                h = truth.output(out)[st.index]
                z.append(abs(est.values[out] - h) ** 2 / est.sigma[out] ** 2)
    z = np.array(z)
    m = z.size
    # 2 |e|^2 / sigma^2 ~ chi2(2) per point when sigma is right
    lo, hi = scipy.stats.chi2.ppf([0.0005, 0.9995], 2 * m) / (2 * m)
    assert lo < z.mean() < hi, (z.mean(), lo, hi)


@pytest.mark.parametrize(("f", "n"), [(1.0, 40000), (7.3, 13001), (31.0, 20000), (80.0, 5000)])
def test_sigma_is_within_10_percent_of_the_cramer_rao_bound(f, n):
    rng = np.random.default_rng(int(f * 10))
    t = np.arange(n) / FS
    u_amp, noise = 0.02, 0.05
    h = 120.0 - 40.0j
    u = u_amp * np.cos(2 * np.pi * f * t)
    for _ in range(5):
        y = sine(t, h, u_amp, f) + noise * rng.standard_normal(n)
        est = estimate_step(t, u, {"tension": y + 40.0}, f)
        bound = 2 * noise / np.sqrt(n * u_amp**2)  # sqrt(4 sigma^2 / (N |U|^2))
        assert est.n_used == n  # steady data: every sample is used
        assert abs(est.sigma["tension"] / bound - 1) < 0.10
        assert abs(est.values["tension"] - h) < 4 * est.sigma["tension"]


def lightly_damped_abrupt_step(f, seed, noise=2e-3):
    """Table I with very little damping, driven by a sine that starts at full amplitude."""
    # damping ratio 0.03 at the low-frequency pole: the transient decays ~30x slower
    # than the step lasts, starting far above the noise
    p = preset("table1").replace(c_el=25.0, c_lc=20.0, c_ant=0.5)
    t = np.arange(0.0, 6.0, 1 / FS)
    u_amp = 0.01
    u = u_amp * np.cos(2 * np.pi * f * t)
    y = control.forced_response(state_space(p, alpha=0.0), t, u).outputs[0]
    rng = np.random.default_rng(seed)
    h = frequency_response(p, [f], alpha=0.0).tension[0]
    return t, u, y + 30.0 + noise * rng.standard_normal(t.size), h


@pytest.mark.parametrize("f", [4.0, 8.0, 20.0])
def test_transient_of_an_abrupt_start_is_dropped(f):
    for seed in range(3):
        t, u, y, h = lightly_damped_abrupt_step(f, seed)
        est = estimate_step(t, u, {"tension": y}, f)
        assert est.n_used < t.size  # the start was dropped ...
        err = abs(est.values["tension"] - h)
        assert err < 3.0 * est.sigma["tension"], (err / est.sigma["tension"], est.n_used)
    # ... and it had to be: the whole step is biased far beyond its sigma
    whole = estimate_step(
        t, u, {"tension": y}, f, settings=EstimatorSettings(min_segments=999, max_segments=999)
    )
    assert abs(whole.values["tension"] - h) > 3 * whole.sigma["tension"]


def test_a_step_that_never_settles_is_flagged():
    # the response's amplitude keeps growing to the end: no steady state at all
    t = np.arange(0.0, 4.0, 1 / FS)
    u = 0.01 * np.cos(2 * np.pi * 5.0 * t)
    y = (1 + 0.5 * t) * np.cos(2 * np.pi * 5.0 * t) + 1e-3 * np.random.default_rng(
        0
    ).standard_normal(t.size)
    est = estimate_step(t, u, {"tension": y + 30}, 5.0)
    assert "unsettled" in est.flags


def test_drift_and_harmonics_do_not_bias_the_estimate_or_sigma():
    rng = np.random.default_rng(5)
    f, n = 3.0, 30000
    t = np.arange(n) / FS
    u = 0.02 * np.cos(2 * np.pi * f * t)
    h = 500.0 * np.exp(-0.7j)
    z, thd = [], []
    for _ in range(40):
        fund = sine(t, h, 0.02, f)
        harmonics = 0.2 * 10 * np.cos(2 * 2 * np.pi * f * t + 0.3) + 0.1 * 10 * np.cos(
            3 * 2 * np.pi * f * t
        )
        drift = 40.0 + 0.5 * t  # 0.5 N/s
        y = fund + harmonics + drift + 0.05 * rng.standard_normal(n)
        est = estimate_step(t, u, {"tension": y}, f)
        z.append(abs(est.values["tension"] - h) ** 2 / est.sigma["tension"] ** 2)
        thd.append(est.thd_pct["tension"])
    assert 0.6 < np.mean(z) < 1.5
    assert np.mean(thd) == pytest.approx(100 * np.hypot(2.0, 1.0) / 10.0, rel=1e-3)


def test_sigma_follows_coloured_noise_near_the_excitation():
    """AR(1) noise is 19x stronger near DC than white of the same variance: sigma follows."""
    rng = np.random.default_rng(9)
    f, n = 2.0, 20000
    t = np.arange(n) / FS
    u = 0.02 * np.cos(2 * np.pi * f * t)
    h = 300.0 + 100.0j
    z, naive, flagged = [], [], 0
    for _ in range(60):
        e = rng.standard_normal(n) * 0.02
        noise = scipy.signal.lfilter([1.0], [1.0, -0.9], e)
        y = 40.0 + sine(t, h, 0.02, f) + noise
        est = estimate_step(t, u, {"tension": y}, f)
        flagged += bool(est.flags)
        z.append(abs(est.values["tension"] - h) ** 2 / est.sigma["tension"] ** 2)
        white = 2 * np.std(noise) / np.sqrt(n) / 0.02  # what a white-noise sigma would say
        naive.append(abs(est.values["tension"] - h) ** 2 / white**2)
    assert flagged <= 2
    assert 0.7 < np.mean(z) < 1.4, np.mean(z)
    assert np.mean(naive) > 10  # the colour is real: white-noise sigma is 4x too small


def test_flags_on_clipped_slack_and_nan_data():
    rng = np.random.default_rng(2)
    f, n = 5.0, 20000
    t = np.arange(n) / FS
    u = 0.02 * np.cos(2 * np.pi * f * t)
    clean = sine(t, 400.0, 0.02, f) + 0.01 * rng.standard_normal(n)
    # clipped: an ADC that saturates at 6 N above the 40 N pretension
    est = estimate_step(t, u, {"tension": np.minimum(40.0 + clean, 46.0)}, f)
    assert "clipped" in est.flags
    ok = estimate_step(t, u, {"tension": 40.0 + clean}, f)
    assert ok.flags == ()
    # slack: 5 N of pretension under an 8 N swing, the tendon reading zero
    slack = estimate_step(t, u, {"tension": np.maximum(5.0 + clean, 0.0)}, f)
    assert "slack" in slack.flags
    # NaN: missing samples are flagged, and the estimate uses the others
    holey = 40.0 + clean
    holey[rng.choice(n, 300, replace=False)] = np.nan
    gap = estimate_step(t, u, {"tension": holey}, f)
    assert "nan" in gap.flags
    assert gap.n_used == n - 300
    assert abs(gap.values["tension"] - 400.0) < 4 * gap.sigma["tension"]
    # the rig's own flags carry over
    assert "slack" in estimate_step(t, u, {"tension": 40.0 + clean}, f, rig_flags=("slack",)).flags
