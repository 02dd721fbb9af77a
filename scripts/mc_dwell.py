"""Monte Carlo check of an adaptive dwell's optional stopping: is sigma honest at the stop.

An adaptive step (docs/protocols.md, ``[timing].target_sigma_rel``) measures
on in chunks of whole periods and stops at the first look where the
estimator's sigma / |H| falls below the target. A noisy sigma stops the step
early more often when it reads low, so the sigma at the stop could be
biased low and its intervals too narrow: the review of the adaptive dwell
(2026-12-17) asked for this to be measured.

Seeded recordings are made by a generator written in this script (it shares
no code with the estimator or the simulated rig; only ``estimate_step`` is
imported from ``sysid_jms``): a noise-free command u = U sin(2 pi f t + phi)
with a random phase, two outputs from known complex gains (tension with a
40 N offset, position), and sensor noise per output (white, AR(1) pole 0.95,
or pink 1/f by FFT shaping). The stopping rule is the one of
``sysid_jms.frf.dwell`` written out here: the window grows from the planned
``periods0`` periods by ``chunk`` periods, the estimate is made on the whole
window each time, and the step stops when sigma / |H| <= the target for both
outputs and neither is flagged, or at ``max_periods``.

The target is set per cell so that the median stop comes after a few chunks
(the noise level puts sigma / |H| at the planned window about 1.8 times the
target): a target met at the first look is no test of optional stopping.

Metrics per cell and output: calibration = mean of |H_hat - H|^2 / sigma^2 at
the stop, over unflagged stops, with a 95 % interval (goal 0.8-1.25, as
``scripts/mc_noise.py``); the same for a fixed dwell of the median stopping
length (the reference without optional stopping); the stops' median length
in periods and its quartiles (a spread of stops is what optional stopping
needs to bias anything), and the share that hit ``max_periods``. With 200 trials the
calibration mean has a standard error of about 0.07, so a sigma 20 % too
small (mean 1.25 / 0.8 = 1.56) is caught with probability near 1.

Usage: python scripts/mc_dwell.py [--trials 200] [--seed 0] [--fs 2000] [--chunk 6]
(``--chunk 2``: more looks per step, so more room for optional stopping.)
The exit code is 0 whatever the result: this is a report.
"""

from __future__ import annotations

import argparse
import math
import time

import numpy as np

from sysid_jms.frf import estimate_step

GAINS = {"tension": 120.0 * np.exp(-0.4j), "position": 2e-3 * np.exp(-1.1j)}
U = 0.1  # command amplitude [m/s]
NOISE = ("white", "ar0.95", "pink")
FREQUENCIES = (3.0, 11.0)
PERIODS0, CHUNK, MAX_PERIODS = 12, 6, 96


def noise(kind: str, n: int, rng: np.random.Generator) -> np.ndarray:
    """Unit-variance noise of ``kind``, (2, n): white, AR(1) pole 0.95, or 1/f."""
    e = rng.standard_normal((2, n))
    if kind == "white":
        return e
    if kind == "ar0.95":
        x = np.empty_like(e)
        x[:, 0] = e[:, 0] / math.sqrt(1 - 0.95**2)  # from the stationary distribution
        for k in range(1, n):  # plain recursion: no shared filter code
            x[:, k] = 0.95 * x[:, k - 1] + e[:, k]
        return x / x.std(axis=1, keepdims=True)
    spec = np.fft.rfft(rng.standard_normal((2, 2 * n)), axis=1)
    k = np.arange(spec.shape[1])
    spec *= 1.0 / np.sqrt(np.maximum(k, 1))
    x = np.fft.irfft(spec, 2 * n, axis=1)[:, :n]
    return x / x.std(axis=1, keepdims=True)


def record(kind: str, f: float, fs: float, level: np.ndarray, rng: np.random.Generator):
    """One recording of ``MAX_PERIODS`` periods: time, command, outputs, the truth."""
    n = int(round(MAX_PERIODS * fs / f))
    t = np.arange(n) / fs
    phi = rng.uniform(0, 2 * np.pi)
    u = U * np.sin(2 * np.pi * f * t + phi)
    e = noise(kind, n, rng)
    out = {}
    for i, (name, g) in enumerate(GAINS.items()):
        y = U * abs(g) * np.sin(2 * np.pi * f * t + phi + np.angle(g))
        out[name] = y + (40.0 if name == "tension" else 0.0) + level[i] * e[i]
    return t, u, out


def level_for(kind: str, f: float, fs: float, rng: np.random.Generator, ratio: float):
    """Noise std per output that puts sigma / |H| at ``ratio`` at the planned window (median)."""
    probe = []
    small = np.array([1e-3 * U * abs(g) for g in GAINS.values()])  # sigma / |H| is linear here
    for _ in range(15):
        t, u, y = record(kind, f, fs, small, rng)
        n0 = int(round(PERIODS0 * fs / f))
        est = estimate_step(t[:n0], u[:n0], {k: v[:n0] for k, v in y.items()}, f)
        probe.append([est.sigma[k] / abs(est.values[k]) for k in GAINS])
    return np.median(np.array(probe), axis=0) / small  # sigma / |H| per unit noise std


def trial(kind, f, fs, level, target, rng, chunk):
    """One adaptive step: the stopping estimate, its periods, and a fixed-length reference."""
    t, u, y = record(kind, f, fs, level, rng)
    periods = PERIODS0
    while True:
        n = int(round(periods * fs / f))
        est = estimate_step(t[:n], u[:n], {k: v[:n] for k, v in y.items()}, f)
        rel = [est.sigma[k] / abs(est.values[k]) for k in GAINS]
        flagged = any(est.flags[k] for k in GAINS)
        if (not flagged and max(rel) <= target) or periods >= MAX_PERIODS:
            return est, periods, (t, u, y)
        periods = min(periods + chunk, MAX_PERIODS)


def z2(est, name):
    return abs(est.values[name] - GAINS[name]) ** 2 / est.sigma[name] ** 2


def summary(values: list[float]) -> str:
    if len(values) < 10:
        return f"{'-':>7s} {'':17s} n={len(values)}"
    m = float(np.mean(values))
    half = 1.96 * float(np.std(values)) / math.sqrt(len(values))
    verdict = "PASS" if 0.8 <= m <= 1.25 else "FAIL"
    return f"{m:7.3f} [{m - half:5.3f}, {m + half:5.3f}] n={len(values):3d} {verdict}"


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--trials", type=int, default=200)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--fs", type=float, default=2000.0)
    parser.add_argument("--chunk", type=int, default=CHUNK, help="periods per chunk")
    args = parser.parse_args()
    began = time.perf_counter()
    print(
        f"mc_dwell: fs {args.fs:g} Hz, {args.trials} trials per cell, seed {args.seed}; "
        f"windows of {PERIODS0} + k x {args.chunk} periods, at most {MAX_PERIODS}"
    )
    print(
        f"{'cell':16s} {'output':9s} {'at the stop (optional stopping)':>38s}"
        f" {'fixed dwell of the median stop':>38s} {'median':>7s} {'q25-q75':>8s} {'at max':>7s}"
    )
    for kind in NOISE:
        for f in FREQUENCIES:
            rng = np.random.default_rng([args.seed, NOISE.index(kind), int(f * 100)])
            per_unit = level_for(kind, f, args.fs, rng, 1.0)
            target = 0.004
            level = 1.8 * target / per_unit  # sigma / |H| at the planned window: 1.8 x target
            stops, lengths, kept = [], [], []
            for _ in range(args.trials):
                est, periods, rec = trial(kind, f, args.fs, level, target, rng, args.chunk)
                lengths.append(periods)
                kept.append(rec)
                stops.append(est)
            median = int(np.median(lengths))
            q25, q75 = np.percentile(lengths, [25, 75])
            n_fixed = int(round(median * args.fs / f))
            fixed = [
                estimate_step(t[:n_fixed], u[:n_fixed], {k: v[:n_fixed] for k, v in y.items()}, f)
                for t, u, y in kept
            ]
            at_max = np.mean(np.array(lengths) >= MAX_PERIODS)
            for name in GAINS:
                adaptive = [z2(e, name) for e in stops if not e.flags[name]]
                reference = [z2(e, name) for e in fixed if not e.flags[name]]
                print(
                    f"{kind:6s} f={f:<7g} {name:9s} {summary(adaptive):>38s}"
                    f" {summary(reference):>38s} {median:7d} {q25:3.0f}-{q75:<4.0f}"
                    f" {100 * at_max:6.1f}%"
                )
    print(f"elapsed {time.perf_counter() - began:.1f} s")


if __name__ == "__main__":
    main()
