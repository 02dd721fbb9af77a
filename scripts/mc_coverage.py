"""Monte Carlo check of the fit's 95 % intervals (the full runs behind the fit's tests).

Default: noisy replicates of the joint dataset (dedicated and decoupled,
tension and position, 40 frequencies, 0.5 % noise) drawn around the
simulated rig's specimen with ``synthetic_frf``, fitted from the nominal
preset; prints how often each parameter's 95 % interval covers the truth
(goal: 90-99 %, ideally 95 %), with the mean reduced chi-square.

``--correlated``: end to end, with the command measured with noise, so one
step's tension and position errors correlate (about 0.85). The recordings
come from a generator written here (the specimen's response by the paper's
2 x 2 solve, sines, white sensor noise; no sysid_jms code): 24 steps of 3 s
at 2 kHz, 1-80 Hz, dedicated and decoupled. They go through
``estimate_steps`` and the fit, once with each step's joint covariance (the
default) and once with the cross terms dropped (each point weighted alone),
to show what the block weighting changes. Prints coverage and mean
``z^2 = ((estimate - truth) / stderr)^2`` per parameter (goal: coverage
90-99 %, mean z^2 near 1; 200 replicates give a coverage's binomial standard
error of 1.5 % and mean z^2 one of about 0.1).

Usage: python scripts/mc_coverage.py [N_REPLICATES] [--correlated] [--seed S]
"""

from __future__ import annotations

import argparse
import time

import numpy as np
from bench_fit import TRUTH, datasets  # the same truth and grid as the benchmark

from sysid_jms.fit import DEFAULT_FREE, fit
from sysid_jms.frf import FrequencyResponse, estimate_steps, frfs_from_estimates
from sysid_jms.model import preset

FS = 2000.0
STEP_S = 3.0
F_HZ = np.geomspace(1.0, 80.0, 24)
AMPLITUDE = 0.01  # command amplitude [m/s]
SU = 0.01  # command-phasor noise, relative
SENSOR_SHARE = 0.15  # share of each output's error variance from its own sensor


def two_dof(p, f_hz, alpha):
    """Tension and position per unit velocity command: eqs. (1)-(2) solved as a 2 x 2."""
    out = {"tension": [], "position": []}
    for f in f_hz:
        s = 2j * np.pi * f
        k_ag, k_ant = p.k_ag + p.c_ag * s, p.k_ant + p.c_ant * s
        k_lc, k_th = p.k_lc + p.c_lc * s, p.k_theta + p.c_el * s
        x_ant = np.exp(-s * p.tau) / s
        m = np.array(
            [[p.m_lc * s**2 + k_lc + k_ant, k_ant], [k_ant, p.m_el * s**2 + k_ant + k_th + k_ag]]
        )
        x_lc, x_el = np.linalg.solve(m, np.array([k_lc * x_ant, k_ag * alpha * x_ant]))
        out["tension"].append(k_lc * (x_ant - x_lc))
        out["position"].append(x_el)
    return {k: np.array(v) for k, v in out.items()}


def recording(rng, alpha):
    """One sweep's steps: time, measured command, outputs (tension with a 20 N offset)."""
    n = int(STEP_S * FS)
    t = np.arange(n) / FS
    h = two_dof(TRUTH, F_HZ, alpha)
    sd_u = SU * AMPLITUDE * np.sqrt(n) / 2  # gives the command phasor a relative sd SU
    times, commands, outputs = [], [], []
    for k, f in enumerate(F_HZ):
        phase = rng.uniform(0, 2 * np.pi)
        w = 2 * np.pi * f * t + phase
        commands.append(AMPLITUDE * np.sin(w) + sd_u * rng.standard_normal(n))
        row = {}
        for name, offset in (("tension", 20.0), ("position", 0.0)):
            g = h[name][k]
            sd = np.sqrt(SENSOR_SHARE / (1 - SENSOR_SHARE)) * abs(g) * sd_u
            row[name] = offset + AMPLITUDE * abs(g) * np.sin(w + np.angle(g))
            row[name] = row[name] + sd * rng.standard_normal(n)
        times.append(t)
        outputs.append(row)
    return times, commands, outputs


def correlated_frfs(rng):
    frfs = []
    for alpha in (0.0, 1.5):
        t, u, y = recording(rng, alpha)
        estimates = estimate_steps(t, u, y, list(F_HZ))
        frfs += frfs_from_estimates(f"a{alpha:g}", alpha, range(F_HZ.size), estimates)
    return frfs


def without_cross(frfs):
    return [FrequencyResponse(**{**f.__dict__, "cross_covariance": {}}) for f in frfs]


def report(title, z):
    z = np.array(z)
    print(title)
    for i, name in enumerate(DEFAULT_FREE):
        cover = np.mean(np.abs(z[:, i]) <= 1.959963984540054)
        print(f"  {name:8s} coverage {100 * cover:5.1f} %   mean z^2 {np.mean(z[:, i] ** 2):5.2f}")
    total = np.mean(np.abs(z) <= 1.959963984540054)
    print(f"  all parameters: coverage {100 * total:.1f} % (goal 90-99 %)")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("n", nargs="?", type=int, default=None, help="replicates (400; 200)")
    parser.add_argument("--correlated", action="store_true", help="noisy command, end to end")
    parser.add_argument("--seed", type=int, default=2026)
    args = parser.parse_args()
    rng = np.random.default_rng(args.seed)
    t0 = time.perf_counter()
    if not args.correlated:
        n = args.n or 400
        z, redchi = [], []
        for _ in range(n):
            res = fit(datasets(rng, relative_sigma=5e-3), start=preset("damped"))
            redchi.append(res.statistics.redchi)
            z.append([_z(res, name) for name in DEFAULT_FREE])
        report(f"{n} replicates, uncorrelated synthetic FRFs", z)
        print(f"  mean reduced chi2 {np.mean(redchi):.3f}")
    else:
        n = args.n or 200
        z = {"block": [], "plain": []}
        redchi = {"block": [], "plain": []}
        corr = []
        for _ in range(n):
            frfs = correlated_frfs(rng)
            t, p = frfs[0], frfs[1]
            c = t.cross_covariance["position"]
            coherence = np.abs(c[:, 0, 0] + c[:, 1, 1] + 1j * (c[:, 1, 0] - c[:, 0, 1]))
            corr.append(np.median(coherence / (t.sigma * p.sigma)))
            for kind, data in (("block", frfs), ("plain", without_cross(frfs))):
                res = fit(data, start=preset("damped"))
                redchi[kind].append(res.statistics.redchi)
                z[kind].append([_z(res, name) for name in DEFAULT_FREE])
        print(
            f"{n} replicates, noisy command; median |correlation| of a step's tension and "
            f"position errors {np.median(corr):.2f}"
        )
        for kind, title in (
            ("block", "joint covariance per step"),
            ("plain", "cross terms dropped"),
        ):
            report(f"fit weighted by the {title}:", z[kind])
            print(f"  mean reduced chi2 {np.mean(redchi[kind]):.3f}")
    print(f"{time.perf_counter() - t0:.0f} s")


def _z(res, name):
    p = res.parameters[name]
    return (p.value - getattr(TRUTH, name)) / p.stderr


if __name__ == "__main__":
    main()
