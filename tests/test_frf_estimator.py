"""The FRF estimator against known truth: calibration, efficiency, transients, drift, flags.

The truth is the simulated rig's: its specimen's frequency response, its
sensors' noise. Coloured noise, which the rig does not make, is synthetic.
"""

from __future__ import annotations

import numpy as np
import pytest
import scipy.signal
import scipy.stats
from helpers import PROTOCOLS
from hypothesis import given, settings
from hypothesis import strategies as hs

from sysid_jms.acquisition import SensorModel, SimulatedRig
from sysid_jms.excitation import build_sequence, load_protocol, parse_protocol
from sysid_jms.frf import (
    EstimatorSettings,
    clear_plans,
    estimate_step,
    estimate_steps,
    prepare_plans,
)
from sysid_jms.model import frequency_response, preset

FS = 5000.0

SIM_PROTOCOL = """
name = "estimator-test"
sample_rate_hz = 5000.0
alpha = {alpha}
pretension_n = 40.0

[frequencies]
spacing = "list"
values_hz = {freqs}

[timing]
settle_cycles = {settle_cycles}
settle_min_s = {settle_min_s}
settle_auto = {settle_auto}
settle_decay = 1e-6
measure_cycles = 10
measure_min_s = {measure_s}
ramp_s = 0.0
ramp_cycles = 1

[amplitude]
mode = "tension"
tension_n = 10.0
max_command_mps = 0.1

[limits]
max_tension_n = 400.0
min_tension_n = 1.0
max_velocity_mps = 0.5
max_displacement_m = 0.05
"""


def sim_sweep(freqs, *, seed=0, alpha=1.5, settle="auto", measure_s=1.0, **rig):
    """Play a sweep on the simulated rig: (sequence, recordings, truth FRF)."""
    timing = (
        dict(settle_cycles=3, settle_min_s=0.3, settle_auto="true")
        if settle == "auto"
        else dict(settle_cycles=1, settle_min_s=0.0, settle_auto="false")
    )
    text = SIM_PROTOCOL.format(alpha=alpha, freqs=list(freqs), measure_s=measure_s, **timing)
    seq = build_sequence(parse_protocol(text))
    sim = SimulatedRig(seed=seed, **rig)
    recs = [sim.play(seq, st.index) for st in seq.steps]
    truth = frequency_response(sim.specimen, [st.frequency_hz for st in seq.steps], alpha=alpha)
    return seq, recs, truth


def estimate(rec, st, tension=None, position=None, **kwargs):
    """Estimate a recorded step over its planned measurement window."""
    return estimate_step(
        rec.time_s,
        rec.command_mps,
        {
            "tension": rec.tension_n if tension is None else tension,
            "position": rec.position_m if position is None else position,
        },
        st.frequency_hz,
        planned=(st.measure_start, st.measure_start + st.n_measure),
        **kwargs,
    )


def flags_of(est):
    """Every flag of an estimate, whichever output carries it."""
    return tuple(sorted(set().union(*est.flags.values())))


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
            est = estimate(rig.play(seq, st.index), st)
            assert flags_of(est) == ()
            for out in ("tension", "position"):
                h = truth.output(out)[st.index]
                z.append(abs(est.values[out] - h) ** 2 / est.sigma[out] ** 2)
    z = np.array(z)
    m = z.size
    # 2 |e|^2 / sigma^2 ~ chi2(2) per point when sigma is right
    lo, hi = scipy.stats.chi2.ppf([0.0005, 0.9995], 2 * m) / (2 * m)
    assert lo < z.mean() < hi, (z.mean(), lo, hi)


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_sigma_is_within_10_percent_of_the_cramer_rao_bound_on_the_simulated_rig(seed):
    """Steady data, white sensor noise of known level, a noise-free command."""
    noise = {"tension": 0.05, "position": 2e-6}
    sensors = SensorModel(
        tension_noise_n=noise["tension"],
        position_noise_m=noise["position"],
        adc_bits=32,
        drift_rate_n_per_s=0.0,
        drift_amplitude_n=0.0,
    )
    seq, recs, truth = sim_sweep([1.0, 7.3, 31.0, 80.0], seed=seed, sensors=sensors)
    for st, rec in zip(seq.steps, recs, strict=True):
        est = estimate(rec, st)
        assert est.n_used == st.n_measure  # steady data: every sample is used
        for out, sigma_n in noise.items():
            # sqrt(4 sigma^2 / (N |U|^2)), with all the samples of the window
            bound = 2 * sigma_n / np.sqrt(st.n_measure * st.amplitude_mps**2)
            assert abs(est.sigma[out] / bound - 1) < 0.10, (st.frequency_hz, out)
            err = abs(est.values[out] - truth.output(out)[st.index])
            assert err < 4 * est.sigma[out]


@pytest.mark.parametrize("f", [6.0, 8.0, 20.0])
def test_transient_of_an_abrupt_start_is_dropped(f):
    """A lightly damped specimen, one cycle of ramp, no settling: the start must go."""
    # damping ratio 0.03 at the low-frequency pole: its transient decays over
    # about 2 s of the 5 s window, starting far above the noise
    specimen = preset("table1").replace(c_el=25.0, c_lc=20.0, c_ant=0.5)
    sensors = SensorModel(tension_noise_n=0.01, drift_rate_n_per_s=0.0, drift_amplitude_n=0.0)
    for seed in range(3):
        seq, (rec,), truth = sim_sweep(
            [f],
            seed=seed,
            alpha=0.0,
            settle="none",
            measure_s=5.0,
            specimen=specimen,
            sensors=sensors,
        )
        st = seq.steps[0]
        h = truth.tension[0]
        est = estimate(rec, st)
        assert est.n_used < st.n_measure  # the start was dropped ...
        err = abs(est.values["tension"] - h)
        assert err < 3.0 * est.sigma["tension"], (seed, err / est.sigma["tension"], est.n_used)
        # ... and it had to be: the whole window is biased far beyond the sigma its
        # length would have on steady data (its own sigma counts the transient in
        # its residual as noise, and grows)
        whole = estimate(rec, st, settings=EstimatorSettings(min_segments=999, max_segments=999))
        steady_sigma = est.sigma["tension"] * np.sqrt(est.n_used / st.n_measure)
        assert abs(whole.values["tension"] - h) > 3 * steady_sigma


def test_the_estimate_does_not_depend_on_when_the_step_was_recorded():
    """The same samples, time-stamped later (as in a later sweep), give the same point."""
    seq, (rec,), _ = sim_sweep([7.3], seed=6)
    st = seq.steps[0]
    first = estimate(rec, st)
    # a later sweep, an hour of clock, and a Unix time stamp (float resolution 0.24 us)
    for offset, rel in ((123.456789, 1e-9), (3601.0, 1e-9), (1.7e9, 1e-6)):
        later = estimate_step(
            rec.time_s + offset,
            rec.command_mps,
            {"tension": rec.tension_n, "position": rec.position_m},
            st.frequency_hz,
            planned=(st.measure_start, st.measure_start + st.n_measure),
        )
        for out in ("tension", "position"):
            assert later.values[out] == pytest.approx(first.values[out], rel=rel)
            # sigma's noise model makes discrete choices (its AR order, its bins), which
            # the rate read from Unix stamps (7e-8 off, their resolution) may tip
            assert later.sigma[out] == pytest.approx(
                first.sigma[out], rel=0.02 if rel > 1e-9 else rel
            )
        assert later.n_used == first.n_used and flags_of(later) == flags_of(first)
        assert later.window_start_s == pytest.approx(first.window_start_s + offset, abs=1e-6)


def test_plans_made_together_give_the_same_estimates_as_plans_made_one_by_one():
    seq, recs, _ = sim_sweep([1.0, 2.59, 7.3, 31.0, 80.0], seed=7)
    alone = []
    for st, rec in zip(seq.steps, recs, strict=True):
        clear_plans()
        alone.append(estimate(rec, st))
    clear_plans()
    prepare_plans([(st.n_measure, seq.sample_rate_hz, st.frequency_hz) for st in seq.steps])
    for st, rec, one in zip(seq.steps, recs, alone, strict=True):
        together = estimate(rec, st)
        assert together.n_used == one.n_used and flags_of(together) == flags_of(one)
        for out in ("tension", "position"):
            assert together.values[out] == pytest.approx(one.values[out], rel=1e-12)
            assert together.sigma[out] == pytest.approx(one.sigma[out], rel=1e-12)


def test_a_sweep_estimated_at_once_equals_its_steps_estimated_one_by_one():
    """Every path at once: tested steps, a gappy one, one off the grid, one too short."""
    seq, recs, _ = sim_sweep([1.0, 2.59, 7.3, 31.0, 80.0], seed=5)
    rng = np.random.default_rng(8)
    steps = []
    for st, rec in zip(seq.steps, recs, strict=True):
        a, b = st.measure_start, st.measure_start + st.n_measure
        steps.append(
            [
                rec.time_s[a:b],
                rec.command_mps[a:b],
                rec.tension_n[a:b],
                rec.position_m[a:b],
                st.frequency_hz,
            ]
        )
    steps[1][2] = steps[1][2].copy()
    steps[1][2][rng.choice(steps[1][2].size, 50, replace=False)] = np.nan  # gappy
    steps[2][0] = steps[2][0] + rng.normal(0.0, 2e-5, steps[2][0].size)  # jittered clock
    steps.append([s[:30] for s in steps[4][:4]] + [80.0])  # too short to fit
    steps[0][2] = steps[0][2] * (1 + 0.3 * np.exp(-steps[0][0] + steps[0][0][0]))  # transient
    outputs = [{"tension": s[2], "position": s[3]} for s in steps]
    clear_plans()
    together = estimate_steps(
        [s[0] for s in steps], [s[1] for s in steps], outputs, [s[4] for s in steps]
    )
    clear_plans()
    for s, out, one in zip(steps, outputs, together, strict=True):
        alone = estimate_step(s[0], s[1], out, s[4])
        assert (one.n_used, flags_of(one)) == (alone.n_used, flags_of(alone))
        assert (one.window_start_s, one.window_stop_s) == (
            alone.window_start_s,
            alone.window_stop_s,
        )
        for name in ("tension", "position"):
            for a, b in (
                (one.values, alone.values),
                (one.sigma, alone.sigma),
                (one.thd_pct, alone.thd_pct),
            ):
                assert a[name] == pytest.approx(b[name], rel=1e-12, nan_ok=True)
    assert "nan" in flags_of(together[1]) and "short" in flags_of(together[5])
    assert together[0].n_used < steps[0][0].size  # the transient was cut
    with pytest.raises(ValueError, match="same outputs"):
        estimate_steps(
            [steps[3][0]] * 2, [steps[3][1]] * 2, [outputs[3], {"tension": steps[3][2]}], [31.0] * 2
        )


def test_estimates_from_many_threads_equal_the_sequential_ones():
    """More distinct steps than the plan cache holds, estimated from 3 threads at once."""
    from concurrent.futures import ThreadPoolExecutor

    rng = np.random.default_rng(11)
    t = np.arange(3000) / FS
    steps = []
    for f in np.linspace(5.0, 120.0, 60):  # 60 plans: the cache keeps 48
        u = 0.02 * np.cos(2 * np.pi * f * t)
        y = 40.0 + sine(t, 300.0 - 50.0j, 0.02, f) + 0.05 * rng.standard_normal(t.size)
        steps.append((f, u, y))

    def run(order):
        return {
            i: estimate_step(t, steps[i][1], {"tension": steps[i][2]}, steps[i][0]).values
            for i in order
        }

    clear_plans()
    alone = run(range(len(steps)))
    orders = [rng.permutation(len(steps)) for _ in range(3)]
    with ThreadPoolExecutor(3) as pool:
        for together in pool.map(run, orders):
            for i, values in together.items():
                assert values["tension"] == pytest.approx(alone[i]["tension"], rel=1e-12)


def test_a_step_that_never_settles_is_flagged():
    # the response's amplitude keeps growing to the end: no steady state at all
    t = np.arange(0.0, 4.0, 1 / FS)
    u = 0.01 * np.cos(2 * np.pi * 5.0 * t)
    y = (1 + 0.5 * t) * np.cos(2 * np.pi * 5.0 * t) + 1e-3 * np.random.default_rng(
        0
    ).standard_normal(t.size)
    est = estimate_step(t, u, {"tension": y + 30}, 5.0)
    assert "unsettled" in flags_of(est)


def test_drift_and_harmonics_do_not_bias_the_estimate_or_sigma():
    """Strong load-cell drift and a quadratic load-cell error on the simulated rig."""
    q = 0.02  # [1/N]: a 10 N tension swing gets 10 % of second harmonic
    sensors = SensorModel(
        drift_rate_n_per_s=0.2,
        drift_amplitude_n=1.0,
        drift_period_s=30.0,
        tension_nonlinearity_per_n=q,
    )
    freqs = [1.5, 3.0, 6.0, 11.0, 17.0, 30.0, 55.0, 80.0]
    z = []
    for seed in range(3):
        seq, recs, truth = sim_sweep(freqs, seed=seed, sensors=sensors)
        for st, rec in zip(seq.steps, recs, strict=True):
            est = estimate(rec, st)
            assert "unsettled" not in flags_of(est)
            for out in ("tension", "position"):
                err = est.values[out] - truth.output(out)[st.index]
                z.append(abs(err) ** 2 / est.sigma[out] ** 2)
            # THD: the second harmonic q A^2 / 2 over the fundamental A; where the
            # swing is small, noise scatters the THD by up to 20 % (1 sigma)
            amp = abs(truth.tension[st.index]) * st.amplitude_mps
            rel = 0.03 if amp > 3.0 else 0.6
            assert est.thd_pct["tension"] == pytest.approx(100 * q * amp / 2, rel=rel)
    # 2 |e|^2 / sigma^2 ~ chi2(2) per point: the mean of 48 lies in [0.6, 1.5]
    assert 0.6 < np.mean(z) < 1.5, np.mean(z)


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
        flagged += bool(flags_of(est))
        z.append(abs(est.values["tension"] - h) ** 2 / est.sigma["tension"] ** 2)
        white = 2 * np.std(noise) / np.sqrt(n) / 0.02  # what a white-noise sigma would say
        naive.append(abs(est.values["tension"] - h) ** 2 / white**2)
    assert flagged <= 2
    assert 0.7 < np.mean(z) < 1.4, np.mean(z)
    assert np.mean(naive) > 10  # the colour is real: white-noise sigma is 4x too small


def test_flags_on_clipped_slack_and_nan_data_from_the_simulated_rig():
    freqs = [3.0, 11.0, 30.0]
    seq, recs, truth = sim_sweep(freqs, seed=4)
    for st, rec in zip(seq.steps, recs, strict=True):
        assert flags_of(estimate(rec, st)) == ()  # clean data raise no flag
    # clipped: a load cell whose ADC saturates 2 N above the 40 N pretension, while
    # the tension swings by 3-10 N; found in the data, not from the rig's word
    seq, clipped, _ = sim_sweep(freqs, seed=4, sensors=SensorModel(tension_range_n=(-50.0, 42.0)))
    for st, rec in zip(seq.steps, clipped, strict=True):
        assert "clipped" in rec.flags
        assert "clipped" in flags_of(estimate(rec, st))
        assert "clipped" in flags_of(estimate(rec, st, rig_flags=rec.flags))
    # slack: the same recordings with 3 N of pretension, the tendon reading zero
    for st, rec in zip(seq.steps, recs, strict=True):
        slack = estimate(rec, st, tension=np.maximum(rec.tension_n - 37.0, 0.0))
        assert "slack" in flags_of(slack)
    # NaN: 300 samples of the window dropped, as the LSL rig records them
    rng = np.random.default_rng(2)
    for st, rec in zip(seq.steps, recs, strict=True):
        holes = st.measure_start + rng.choice(st.n_measure, 300, replace=False)
        tension, position = rec.tension_n.copy(), rec.position_m.copy()
        tension[holes] = np.nan
        position[holes] = np.nan
        gap = estimate(rec, st, tension=tension, position=position)
        assert "nan" in flags_of(gap)
        assert gap.n_used == st.n_measure - 300
        for out in ("tension", "position"):
            err = abs(gap.values[out] - truth.output(out)[st.index])
            assert err < 4 * gap.sigma[out]
    # the rig's own flags carry over
    assert "slack" in flags_of(estimate(recs[0], seq.steps[0], rig_flags=("slack",)))


@settings(max_examples=200, deadline=None)
@given(
    n=hs.integers(300, 5000),  # two periods at least: else no grid is looked for
    start=hs.sampled_from([0.0, 12.5, 1.7e9]),
    jitter=hs.sampled_from([0.0, 1e-9, 1e-8, 1e-7, 1e-6, 1e-5]),
    seed=hs.integers(0, 2**16),
)
def test_a_grid_is_taken_as_uniform_exactly_when_every_stamp_is_near_it(n, start, jitter, seed):
    """The quick test of the stamps' spread never accepts a grid that the full one refuses."""
    from sysid_jms.frf.estimator import EstimatorSettings as _Settings
    from sysid_jms.frf.estimator import _Step

    _DEFAULT = _Settings()

    fs, f = 5000.0, 40.0
    t = start + np.arange(n) / fs + jitter * np.random.default_rng(seed).standard_normal(n)
    step = _Step(t, np.zeros(n), {}, f, None, (), _DEFAULT)
    deviation = np.max(np.abs(t - np.linspace(t[0], t[-1], n)))
    tolerance = max(1e-3 / (2 * np.pi * f * _DEFAULT.harmonics), 8 * np.spacing(abs(t[-1])))
    assert step.uniform == (deviation <= tolerance)


def test_samples_and_time_stamps_of_different_lengths_or_no_output_are_refused():
    t = np.arange(2000) / FS
    with pytest.raises(ValueError, match="a sample per time stamp"):
        estimate_step(t, np.zeros(2000), {"tension": np.zeros(1999)}, 20.0)
    with pytest.raises(ValueError, match="no output"):
        estimate_step(t, np.zeros(2000), {}, 20.0)
