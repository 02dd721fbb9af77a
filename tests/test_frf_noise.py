"""Sigma under coloured noise, per-output flags and the distortion flag, against known truth.

The recordings are made here, independently of the estimator and of the
simulated rig: sinusoids through known complex gains, with AR(1) or 1/f
noise made by this file's own generators.

Power of the calibration tests: each pools 500 points (125 steps of four
independent outputs) and requires the mean of ``|e|^2 / sigma^2`` within
[0.89, 1.12]. The per-point ratio has a standard deviation of about 1.2 here
(an exponential variate, spread further by sigma's own noise), so the mean's
is 0.054: a calibrated sigma passes with probability about 0.96, and a sigma
whose variance is 20 % too small (mean 1.2) or too large (mean 0.83) fails
with probability at least 0.93.
"""

from __future__ import annotations

import numpy as np
import pytest
import scipy.signal

from sysid_jms.frf import EstimatorSettings, estimate_steps
from sysid_jms.frf.noise import local_noise

FS = 2000.0
OUTPUTS = ("a", "b", "c", "d")
GAINS = {"a": 50 * np.exp(-0.3j), "b": 0.002 * np.exp(-1.2j), "c": 3.0 + 1.0j, "d": -0.5j}


def ar1(rng, n, pole):
    """AR(1) noise of unit variance, started in its stationary state."""
    e = rng.standard_normal(n + 2000)
    return scipy.signal.lfilter([np.sqrt(1 - pole**2)], [1, -pole], e)[2000:]


def pink(rng, n):
    """1/f noise of unit variance: white noise shaped in frequency over four times the record."""
    m = 4 * n
    spectrum = np.fft.rfft(rng.standard_normal(m))
    f = np.fft.rfftfreq(m)
    spectrum[1:] /= np.sqrt(f[1:])
    spectrum[0] = 0.0
    v = np.fft.irfft(spectrum, m)[:n]
    return v / v.std()


def sweep(noise, f, duration_s, steps, seed, snr=50.0):
    """``steps`` recordings of four outputs; the noise gives |H| / sigma of about ``snr``."""
    rng = np.random.default_rng(seed)
    n = int(round(duration_s * FS))
    t = np.arange(n) / FS
    times, commands, outputs = [], [], []
    for _ in range(steps):
        phase = rng.uniform(0, 2 * np.pi)
        z = np.exp(1j * (2 * np.pi * f * t + phase))
        outs = {}
        for name, h in GAINS.items():
            # white noise of this std over n samples gives a sigma of |H| / snr
            sd = abs(h) / snr * np.sqrt(n) / 2
            outs[name] = np.real(h * z) + sd * noise(rng, n)
        times.append(t)
        commands.append(np.real(z))
        outputs.append(outs)
    return times, commands, outputs


def ratios(estimates, names=OUTPUTS):
    return np.array(
        [
            abs(e.values[k] - GAINS[k]) ** 2 / e.sigma[k] ** 2
            for e in estimates
            for k in names
            if not e.flags[k]
        ]
    )


@pytest.mark.parametrize(
    ("label", "noise", "f", "duration_s"),
    [
        ("AR(0.95)", lambda rng, n: ar1(rng, n, 0.95), 37.0, 2.0),
        ("AR(0.95)", lambda rng, n: ar1(rng, n, 0.95), 11.0, 4.0),
        ("pink", pink, 37.0, 2.0),
        ("white", lambda rng, n: rng.standard_normal(n), 11.0, 1.2),
    ],
)
def test_sigma_is_calibrated_under_coloured_noise(label, noise, f, duration_s):
    steps = 125
    est = estimate_steps(
        *sweep(noise, f, duration_s, steps, seed=int(f * 10 + duration_s)),
        [f] * steps,
        tension_key=None,
    )
    r = ratios(est)
    assert r.size >= 480, (label, r.size)  # few points flagged
    assert 0.89 <= r.mean() <= 1.12, (label, f, duration_s, r.mean())


def test_the_shape_takes_1_over_f_noise_as_a_long_memory():
    """1/f noise is a long memory of d = 0.5; white and AR(0.95) noise have none.

    The median ``d`` over 40 residuals of 1.2 s each (this file's generators,
    independent of the estimator). An AR shape alone (``d`` always 0) fails
    the 1/f case; one that took every coloured spectrum for a long memory
    fails the AR(0.95) case (its shape is steep above 16 Hz).
    """
    rng = np.random.default_rng(3)
    n = int(1.2 * FS)
    generators = {
        "pink": (pink, 0.4, 0.6),
        "white": (lambda r, m: r.standard_normal(m), 0.0, 0.1),
        "AR(0.95)": (lambda r, m: ar1(r, m, 0.95), 0.0, 0.1),
    }
    for label, (noise, lo, hi) in generators.items():
        d = [
            local_noise(
                noise(rng, n)[None, :],
                lambda m: np.ones(m // 2 + 1),
                0,
                [3.0],
                FS,
                256,
                np.zeros(1, dtype=bool),
            )[0].memory[0]
            for _ in range(40)
        ]
        assert lo <= np.median(d) <= hi, (label, np.median(d))


def test_coloured_noise_rarely_moves_the_window():
    """False truncation under AR(0.95): at most 5 % of 250 steady steps.

    A rate of 12 % (what the old estimator did at its best cell) passes with
    probability below 1e-4.
    """
    steps = 250
    est = estimate_steps(
        *sweep(lambda rng, n: ar1(rng, n, 0.95), 37.0, 2.0, steps, seed=5),
        [37.0] * steps,
        tension_key=None,
    )
    moved = np.mean([e.n_used < int(2.0 * FS) for e in est])
    assert moved <= 0.05


def test_a_clipped_output_does_not_drop_the_clean_one():
    times, commands, outputs = sweep(
        lambda rng, n: rng.standard_normal(n), 11.0, 2.0, 3, seed=1, snr=3e3
    )
    for out in outputs:  # the ADC of output a saturates: flat tops
        a = out["a"]
        out["a"] = np.clip(a, -0.9 * np.abs(a).max(), 0.9 * np.abs(a).max())
    est = estimate_steps(times, commands, outputs, [11.0] * 3, tension_key=None)
    for e in est:
        assert "clipped" in e.flags["a"]
        assert e.flags["b"] == () and e.flags["c"] == () and e.flags["d"] == ()


def test_a_missing_sample_in_one_output_flags_only_that_output():
    times, commands, outputs = sweep(lambda rng, n: rng.standard_normal(n), 11.0, 2.0, 1, seed=2)
    outputs[0]["c"][100] = np.nan
    (e,) = estimate_steps(times, commands, outputs, [11.0], tension_key=None)
    assert e.flags["c"] == ("nan",) and e.flags["a"] == ()
    commands[0][200] = np.nan  # the command concerns every output
    (e,) = estimate_steps(times, commands, outputs, [11.0], tension_key=None)
    assert all("nan" in e.flags[k] for k in OUTPUTS)


def soft_saturation(y, compression):
    """Compress the swing of ``y`` about its mean smoothly: its peak by ``compression``."""
    y0 = y.mean()
    amp = np.abs(y - y0).max()
    c = compression / amp**2
    return y - c * (y - y0) ** 3


def test_soft_saturation_is_flagged_distorted_and_linear_data_are_not():
    """Detection: 40 steps, at least 38 flagged (a detection rate of 0.8 passes with p < 0.01).

    False alarms: 500 linear points, at most 5 flagged (a 3 % rate passes with p < 0.005).
    """
    steps = 40
    times, commands, outputs = sweep(
        lambda rng, n: rng.standard_normal(n), 11.0, 2.0, steps, seed=3, snr=1e4
    )
    for out in outputs:  # 3.5 % at the peak: THD about 0.9 %, no flat top
        out["a"] = soft_saturation(out["a"], 0.035)
    est = estimate_steps(times, commands, outputs, [11.0] * steps, tension_key=None)
    assert sum("distorted" in e.flags["a"] for e in est) >= 38
    assert all(0.6 < e.thd_pct["a"] < 1.2 for e in est)
    assert not any("distorted" in e.flags[k] for e in est for k in ("b", "c", "d"))
    linear = estimate_steps(
        *sweep(lambda rng, n: rng.standard_normal(n), 37.0, 1.2, 125, seed=4),
        [37.0] * 125,
        tension_key=None,
    )
    assert sum("distorted" in e.flags[k] for e in linear for k in OUTPUTS) <= 5


@pytest.mark.parametrize("lag", [0, 3])
def test_the_joint_covariance_carries_the_noisy_command(lag):
    """Noise on the command correlates the outputs' errors; the covariance says by how much.

    Over 300 steps, the sample correlation of the errors of outputs a and c
    (real parts) must be within 0.1 of the mean reported one (its standard
    error is about 0.04 here).
    """
    rng = np.random.default_rng(7)
    f, n, steps = 20.0, int(1.5 * FS), 300
    t = np.arange(n) / FS
    times, commands, outputs = [], [], []
    for _ in range(steps):
        z = np.exp(1j * (2 * np.pi * f * t + rng.uniform(0, 2 * np.pi)))
        u = np.real(z)
        times.append(t)
        noise = 0.02 * rng.standard_normal(n + lag)
        commands.append(u + noise[lag:])  # a measured command; the outputs see its noise
        # ``lag`` samples late (1.5 ms at 3), through the plant's gain
        outputs.append(
            {
                k: np.real(GAINS[k] * z)
                + 1e-3 * abs(GAINS[k]) * rng.standard_normal(n)
                + (abs(GAINS[k]) * noise[:n] if lag else 0.0)
                for k in ("a", "c")
            }
        )
    est = estimate_steps(times, commands, outputs, [f] * steps, tension_key=None)
    err = np.array([[e.values["a"] - GAINS["a"], e.values["c"] - GAINS["c"]] for e in est])
    sample = np.corrcoef(err[:, 0].real, err[:, 1].real)[0, 1]
    reported = np.mean(
        [e.covariance[0, 2] / np.sqrt(e.covariance[0, 0] * e.covariance[2, 2]) for e in est]
    )
    assert abs(reported) > 0.3  # the command's noise dominates: the errors correlate
    assert abs(sample - reported) < 0.1
    r = ratios(est, ("a", "c"))
    assert 0.85 <= r.mean() <= 1.18


def test_settings_validate_the_distortion_level():
    with pytest.raises(ValueError, match="distortion_false_alarm"):
        EstimatorSettings(distortion_false_alarm=0.0)


def test_the_phasors_equal_an_independent_least_squares_fit():
    """The estimate against numpy's lstsq on a design matrix written here, over the window used."""
    rng = np.random.default_rng(11)
    n, f = 3000, 7.3
    t = 12.0 + np.arange(n) / FS
    u = np.cos(2 * np.pi * f * t + 0.4) + 0.01 * rng.standard_normal(n)
    y = 3.0 + 0.2 * t + np.real(GAINS["c"] * np.exp(1j * (2 * np.pi * f * t + 0.4)))
    y = y + 0.05 * np.cos(2 * np.pi * 2 * f * t) + 0.01 * rng.standard_normal(n)
    (e,) = estimate_steps([t], [u], [{"c": y}], [f], tension_key=None)
    keep = (t >= e.window_start_s - 1e-9) & (t <= e.window_stop_s + 1e-9)
    tw = t[keep] - t[keep][0]
    d = tw / tw[-1] - 0.5
    cols = [d**j for j in range(4)]
    for h in range(1, 6):
        cols += [np.cos(2 * np.pi * h * f * tw), np.sin(2 * np.pi * h * f * tw)]
    design = np.column_stack(cols)
    coef_u = np.linalg.lstsq(design, u[keep], rcond=None)[0]
    coef_y = np.linalg.lstsq(design, y[keep], rcond=None)[0]
    phasor_u = coef_u[4] - 1j * coef_u[5]
    phasor_y = coef_y[4] - 1j * coef_y[5]
    assert e.n_used == int(keep.sum())
    assert abs(e.values["c"] - phasor_y / phasor_u) < 1e-9 * abs(GAINS["c"])


def test_sigma_is_calibrated_on_steps_of_a_few_samples_per_period():
    """Short steps (24-60 samples at 100 Hz, 9 Hz): 500 points.

    Here the noise is read from a dozen bins, and their degrees of freedom
    decide the inflation: counted as two per bin, ignoring what the fit took,
    the mean was 1.3-2.2. With so few dof sigma may err to the safe side, so
    the lower bound is the goal's (0.8); the upper one (1.12) fails a sigma
    whose variance is 20 % too small with probability about 0.9 (the
    ratio's spread is larger here, about 1.5, so the mean's is 0.067).
    """
    rng = np.random.default_rng(12)
    fs, f = 100.0, 9.0
    r = []
    for n in (24, 30, 60, 24, 30):
        t = np.arange(n) / fs
        for _ in range(100):
            phase = rng.uniform(0, 2 * np.pi)
            u = np.cos(2 * np.pi * f * t + phase)
            y = np.real(2.0 * np.exp(1j * (2 * np.pi * f * t + phase)))
            y = y + 0.1 * rng.standard_normal(n)
            (e,) = estimate_steps([t], [u], [{"y": y}], [f], tension_key=None)
            if not e.flags["y"]:
                r.append(abs(e.values["y"] - 2.0) ** 2 / e.sigma["y"] ** 2)
    assert len(r) >= 480
    assert 0.8 <= np.mean(r) <= 1.12
