"""Benchmark: the FRF estimator against what a user would otherwise write, on one recording.

The recording is the simulated 1-80 Hz decoupled sweep (seed 0): speed is
timed on it. Accuracy is compared over it and four more recordings (seeds
1-4, 240 points per output), as one recording's 24 points judge it only to
about 10 %. The truth is the specimen's frequency response. Each estimator
sees the same planned measurement window of every step. Compared:

- sysid_jms ``estimate_steps`` (least squares with drift and harmonics, steady-state
  test, spectral sigma; a sweep's steps at once, as ``estimate_archive`` does);
- a per-step ``scipy.optimize.curve_fit`` of ``a sin(w t + phi) + c`` to the command
  and to each output (frequency known), H = ratio of the fitted phasors;
- the same with the frequency fitted too: the four-parameter sine fit of IEEE
  Std 1057, the classic way to fit a stepped sine;
- an H1 estimate ``csd(u, y) / welch(u)`` (Hann, 4 segments), read at the bin
  nearest the step's frequency.

Goals: >= 20x faster than curve_fit at equal or better accuracy, and a
throughput within 10x of one numpy pass over the samples (a single-frequency
complex demodulation of every channel, the least any phasor estimate must do).

sysid_jms is timed twice: a first estimate, with the steps' plans (the
data-independent part: basis, inverse normal equations, noise bins) built
together first, and the same protocol again, with the plans cached, as for
the second sweep of a run or every archive of a batch refit.
"""

from __future__ import annotations

import time
import warnings
from pathlib import Path

import numpy as np
import scipy.optimize
import scipy.signal

from sysid_jms.acquisition import SimulatedRig
from sysid_jms.excitation import build_sequence, load_protocol
from sysid_jms.frf import clear_plans, estimate_steps
from sysid_jms.model import frequency_response

ROOT = Path(__file__).resolve().parents[1]
OUTPUTS = ("tension_n", "position_m")


def curve_fit_step(t, u, ys, f):
    w = 2 * np.pi * f

    def model(tt, a, phi, c):
        return a * np.sin(w * tt + phi) + c

    def phasor(y):
        guess = (np.std(y) * np.sqrt(2), 0.0, np.mean(y))
        (a, phi, _), _ = scipy.optimize.curve_fit(model, t - t[0], y, p0=guess, maxfev=5000)
        return a * np.exp(1j * (phi - np.pi / 2))

    pu = phasor(u)
    return [phasor(y) / pu for y in ys]


def curve_fit_4_step(t, u, ys, f):
    """Fit four parameters (IEEE 1057): amplitude, phase, offset and frequency."""

    def model(tt, a, phi, c, freq):
        return a * np.sin(2 * np.pi * freq * tt + phi) + c

    tau = t - t[0]
    fits = []
    for y in (u, *ys):
        guess = (np.std(y) * np.sqrt(2), 0.0, np.mean(y), f)
        (a, phi, _, freq), _ = scipy.optimize.curve_fit(model, tau, y, p0=guess, maxfev=5000)
        fits.append((a, phi, freq))
    # each output's phasor relative to the command's, at the command's fitted frequency
    (au, pu, _), *rest = fits
    return [a / au * np.exp(1j * (phi - pu)) for a, phi, _ in rest]


def h1_step(t, u, ys, f, fs):
    nperseg = len(t) // 4
    freqs, puu = scipy.signal.welch(u, fs=fs, nperseg=nperseg)
    k = int(np.argmin(np.abs(freqs - f)))
    out = []
    for y in ys:
        _, puy = scipy.signal.csd(u, y, fs=fs, nperseg=nperseg)
        out.append(puy[k] / puu[k])  # scipy: csd(u, y) = conj(U) Y, so H1 = Puy / Puu
    return out


def one_pass(t, channels, f):
    z = np.exp(-2j * np.pi * f * (t - t[0]))
    return channels @ z


def timed(fn):
    t0 = time.perf_counter()
    result = fn()
    return result, time.perf_counter() - t0


ACCURACY_SEEDS = 5  # recordings (seeds 0..4) over which accuracy is compared
# timed runs of each method: a shared machine's load comes in bursts of seconds,
# which a few more rounds (about a second each) step around
ROUNDS = 9


def record(seq, seed):
    """Record one simulated sweep: its planned measurement windows, and the truth."""
    rig = SimulatedRig(seed=seed)
    windows = []
    for s in seq.steps:
        r = rig.play(seq, s.index)
        sl = slice(s.measure_start, s.measure_start + s.n_measure)
        windows.append((r.time_s[sl], r.command_mps[sl], [getattr(r, k)[sl] for k in OUTPUTS]))
    truth = frequency_response(rig.specimen, [s.frequency_hz for s in seq.steps], alpha=seq.alpha)
    return windows, truth


def main() -> None:
    warnings.simplefilter("ignore", scipy.optimize.OptimizeWarning)  # a noise-free command
    seq = build_sequence(load_protocol(ROOT / "protocols" / "elbow_fe_decoupled.toml"))
    fs = seq.sample_rate_hz
    freqs = [s.frequency_hz for s in seq.steps]
    recordings = [record(seq, seed) for seed in range(ACCURACY_SEEDS)]
    windows = recordings[0][0]
    n_samples = sum(w[0].size for w in windows)

    def ours(windows):
        est = estimate_steps(
            [t for t, _, _ in windows],
            [u for _, u, _ in windows],
            [{"tension": ys[0], "position": ys[1]} for _, _, ys in windows],
            freqs,
        )
        return [[e.values["tension"], e.values["position"]] for e in est]

    def ours_cold(windows):
        clear_plans()  # a first estimate: the steps' plans are built first, all together
        return ours(windows)

    def cfit(windows):
        return [curve_fit_step(t, u, ys, f) for (t, u, ys), f in zip(windows, freqs, strict=True)]

    def cfit4(windows):
        return [curve_fit_4_step(t, u, ys, f) for (t, u, ys), f in zip(windows, freqs, strict=True)]

    def h1(windows):
        return [h1_step(t, u, ys, f, fs) for (t, u, ys), f in zip(windows, freqs, strict=True)]

    stacked = [(t, np.vstack([u, *ys])) for t, u, ys in windows]

    def baseline(_):
        return [one_pass(t, ch, f) for (t, ch), f in zip(stacked, freqs, strict=True)]

    # Speed on the first recording: the best of ROUNDS runs, taken in turns (one run of
    # each method, then again) so that a change in the machine's load falls on all.
    methods = {
        "sysid_jms": ours_cold,
        "sysid_jms, planned": ours,
        "curve_fit": cfit,
        "curve_fit 4-par": cfit4,
        "csd/welch H1": h1,
        "one numpy pass": baseline,
    }
    walls = {name: np.inf for name in methods}
    estimates = {}
    for _ in range(ROUNDS):
        for name, fn in methods.items():
            estimates[name], wall = timed(lambda fn=fn: fn(windows))
            walls[name] = min(walls[name], wall)
    # accuracy over all the recordings
    results = {}
    for name, fn in methods.items():
        est = estimates[name]
        if name != "one numpy pass":
            est = [*est] + [pair for w, _ in recordings[1:] for pair in fn(w)]
        results[name] = (est, walls[name])
    truths = [truth for _, truth in recordings]

    def rms_error(est, which=(0, 1)):
        rel = []
        for i, pair in enumerate(est):
            truth, k = truths[i // len(freqs)], i % len(freqs)
            if 0 in which:
                rel.append(abs(pair[0] / truth.tension[k] - 1))
            if 1 in which:
                rel.append(abs(pair[1] / truth.position[k] - 1))
        return float(np.sqrt(np.mean(np.square(rel))))

    print(
        f"recording: {len(seq.steps)} steps, {n_samples} samples per channel, 3 channels; "
        f"accuracy over {ACCURACY_SEEDS} such recordings"
    )
    print(
        f"{'method':20s} {'wall [s]':>9s} {'Msamples/s':>11s} {'rms rel. error':>15s}"
        f" {'tension':>9s} {'position':>9s}"
    )
    for name in ("sysid_jms", "sysid_jms, planned", "curve_fit", "curve_fit 4-par", "csd/welch H1"):
        est, wall = results[name]
        print(
            f"{name:20s} {wall:9.4f} {3 * n_samples / wall / 1e6:11.1f} {rms_error(est):15.3e}"
            f" {rms_error(est, (0,)):9.2e} {rms_error(est, (1,)):9.2e}"
        )
    base = results["one numpy pass"][1]
    print(f"{'one numpy pass':20s} {base:9.4f} {3 * n_samples / base / 1e6:11.1f}")
    print(
        "sysid_jms: a first estimate (the steps' plans built together); planned: the same\n"
        "protocol again (plans cached), as for the second sweep of a run or a batch refit"
    )
    cf_wall, cf_err = results["curve_fit"][1], rms_error(results["curve_fit"][0])
    cf4_wall, cf4_err = results["curve_fit 4-par"][1], rms_error(results["curve_fit 4-par"][0])
    h1_wall, h1_err = results["csd/welch H1"][1], rms_error(results["csd/welch H1"][0])
    for name in ("sysid_jms", "sysid_jms, planned"):
        wall, err = results[name][1], rms_error(results[name][0])
        print(f"[{name}]")
        print(f"  speed ratio curve_fit (known frequency) / it: {cf_wall / wall:.1f} (goal >= 20)")
        print(f"  accuracy ratio curve_fit / it: {cf_err / err:.3f} (goal >= 1)")
        print(
            f"  speed ratio curve_fit 4-parameter sine fit / it: {cf4_wall / wall:.1f}; "
            f"accuracy ratio {cf4_err / err:.3f}"
        )
        print(f"  speed ratio csd-H1 / it: {h1_wall / wall:.2f}; accuracy ratio {h1_err / err:.2f}")
        print(f"  throughput ratio it / one numpy pass: {wall / base:.1f} (goal <= 10)")


if __name__ == "__main__":
    main()
