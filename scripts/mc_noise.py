"""Monte Carlo check that the FRF estimator's per-point sigma is honest on realistic lab noise.

Seeded recordings of stepped-sine steps are made by a generator written in
this script: it shares no code with the estimator or the simulated rig (only
``estimate_step(s)`` and ``EstimatorSettings`` are imported from
``sysid_jms``). The command is u = U sin(2 pi f t + phi), noise-free, with a
random phase per trial; two outputs, ``tension`` (with a 20 N offset) and
``position``, come from known complex gains, so the truth is exact. Sensor
noise is added per output, scaled so that |H| / CRB-sigma = 50 on the planned
window (coloured noise: the same spectral density at f as that white noise).

Cases (each a grid of cells, one cell = one setting x ``--trials`` trials):

* ``steady``     white, AR(1) pole 0.9, AR(1) pole 0.95 and pink (1/f, FFT-shaped)
                 noise; f = 3, 11, 37, 73 Hz; 1.2 s and 4 s; steady from sample 0.
* ``transient``  a lightly damped mode (12 Hz, damping 0.01, 0.02, 0.05) driven by a
                 sine switched on at t = 0 from rest (exact analytic solution);
                 f = 5, 8, 11, 12, 14, 20 Hz; 4 s; planned from 0 s and from 0.1 s.
                 Truth = the steady-state FRF. Position = gain x mode displacement,
                 tension = offset + gain x mode velocity / omega_n.
* ``drift``      0.2 N/s ramp plus a 1 N, 30 s wobble on tension; white noise.
* ``harmonics``  quadratic tension sensor error a + q a^2 (10 % second harmonic).
* ``offbin``     f = 3.13 and 11.37 Hz (not a multiple of 1/T); white noise.
* ``saturation`` smooth compressive cubic on tension (peak compressed by 3.5 %,
                 THD ~0.9 %, fundamental low by ~2.6 %) at |H| / sigma = 1e4.

Metrics (per cell and output): calibration = mean over unflagged points (no
flag at all) of |H_hat - H|^2 / sigma^2 with a 95 % interval (mean +- 1.96
std / sqrt(n)); sigma / CRB with CRB = 2 sigma_n / (sqrt(N_planned) |U|)
(white-noise cells); the fraction of trials whose window is shorter than
planned (``late``); the rate of each flag.

Goals (GOALS section, PASS/FAIL on the point estimate): calibration in
0.8-1.25 for every steady, transient, drift, harmonics and off-bin cell and
output (with at least 10 unflagged points, else not evaluated); median
sigma / CRB <= 1.10 on steady white and off-bin cells; false truncation <= 5 %
on AR(0.95); ``distorted`` on the saturation tension point >= 95 %; ``distorted``
false alarms <= 1 % over the points of the linear cells (steady, transient,
drift, off-bin). With 200 trials the calibration mean has a standard error of
about 0.07, so an honest sigma leaves 0.8-1.25 in about 0.2 % of the cells;
with ``--quick`` (40 trials) the error is 0.16 and spurious FAILs are expected.

Usage: python scripts/mc_noise.py [--trials 200 | --quick] [--seed 0] [--fs 2000]
       [--cases steady,transient,drift,harmonics,offbin,saturation]
The exit code is 0 whatever the result: this is a report.
"""

from __future__ import annotations

import argparse
import math
import time
import zlib
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np
import scipy.signal
from numpy.typing import NDArray

from sysid_jms.frf import EstimatorSettings, estimate_steps

FS_HZ = 2000.0  # sample rate of the generator (the real rig: 5000 Hz)
U_AMP = 0.1  # command amplitude
H_TRUE = {"tension": 50.0 * np.exp(-0.3j), "position": 0.002 * np.exp(-1.2j)}
OUTPUTS = ("tension", "position")
TENSION_OFFSET = 20.0  # [N]
SNR = 50.0  # |H| / CRB-sigma on the planned window
SAT_SNR = 1e4  # the same, for the saturation case (bias ~ 260 sigma)
FREQS = (3.0, 11.0, 37.0, 73.0)
LENGTHS = (1.2, 4.0)
NOISES = ("white", "ar0.9", "ar0.95", "pink")
MODE_HZ = 12.0
MODE_GAIN = {"tension": 50.0, "position": 0.002}
ZETAS = (0.01, 0.02, 0.05)
TRANSIENT_FREQS = (5.0, 8.0, 11.0, 12.0, 14.0, 20.0)
FLAG_COLUMNS = ("unsettled", "distorted", "clipped", "short")
CASES = ("steady", "transient", "drift", "harmonics", "offbin", "saturation")
LINEAR_CASES = ("steady", "transient", "drift", "offbin")
CHUNK = 50  # steps per estimate_steps call
MIN_POINTS = 10  # fewest unflagged points for a calibration goal

Array = NDArray[np.float64]


@dataclass(frozen=True)
class Cell:
    """One setting of the Monte Carlo."""

    case: str
    f: float
    length_s: float
    noise: str = "white"
    zeta: float = 0.0
    start_s: float = 0.0

    @property
    def label(self) -> str:
        """Short description of the cell (noise, frequency, length; mode and start)."""
        extra = f" z={self.zeta:g} a={self.start_s:g}s" if self.case == "transient" else ""
        return f"{self.noise:6s} f={self.f:<5g} T={self.length_s:g}{extra}"


@dataclass
class Batch:
    """A cell's recordings: shared time base, per-trial rows, truth and noise levels."""

    t: Array
    command: Array  # (trials, n)
    outputs: dict[str, Array]  # name -> (trials, n)
    truth: dict[str, complex]
    sigma_n: dict[str, float]  # white-equivalent noise std per output
    planned: tuple[int, int]


def cells(selected: set[str]) -> list[Cell]:
    """Every cell of the selected cases, in print order."""
    out: list[Cell] = []
    grid = [(f, T) for T in LENGTHS for f in FREQS]
    if "steady" in selected:
        out += [Cell("steady", f, T, noise) for noise in NOISES for f, T in grid]
    if "transient" in selected:
        out += [
            Cell("transient", f, 4.0, "white", z, a)
            for z in ZETAS
            for a in (0.0, 0.1)
            for f in TRANSIENT_FREQS
        ]
    for case in ("drift", "harmonics"):
        if case in selected:
            out += [Cell(case, f, T) for f, T in grid]
    if "offbin" in selected:
        out += [Cell("offbin", f, T) for T in LENGTHS for f in (3.13, 11.37)]
    if "saturation" in selected:
        out += [Cell("saturation", f, T) for f, T in grid]
    return out


def coloured_noise(
    kind: str, trials: int, n: int, f: float, sigma: float, fs: float, rng: np.random.Generator
) -> Array:
    """Noise rows whose spectral density at ``f`` equals that of white noise of std ``sigma``.

    Parameters
    ----------
    kind : {"white", "ar0.9", "ar0.95", "pink"}
        AR(1) noise starts from its stationary distribution; pink noise is
        white noise shaped by 1/sqrt(frequency) over a record twice as long
        (DC bin zeroed), then cut to ``n`` samples.
    trials, n : int
        Rows and samples.
    f : float
        Frequency [Hz] where the density is matched.
    sigma : float
        Std of the white noise of the same density at ``f``.
    fs : float
        Sample rate [Hz].
    rng : numpy.random.Generator

    Returns
    -------
    ndarray, shape (trials, n)
    """
    if kind == "white":
        return sigma * rng.standard_normal((trials, n))
    if kind.startswith("ar"):
        a = float(kind[2:])
        s_e = sigma * abs(1.0 - a * np.exp(-2j * math.pi * f / fs))
        x0 = rng.standard_normal(trials) * s_e / math.sqrt(1.0 - a * a)
        e = s_e * rng.standard_normal((trials, n))
        y, _ = scipy.signal.lfilter([1.0], [1.0, -a], e, axis=1, zi=a * x0[:, None])
        return y
    if kind == "pink":
        m = 2 * n
        spectrum = np.fft.rfft(sigma * rng.standard_normal((trials, m)), axis=1)
        freq = np.fft.rfftfreq(m, 1.0 / fs)
        shape = np.zeros_like(freq)
        shape[1:] = np.sqrt(f / freq[1:])
        return np.fft.irfft(spectrum * shape, n=m, axis=1)[:, :n]
    raise ValueError(f"unknown noise {kind!r}")


def noise_std(amplitude: float, n_planned: int, snr: float) -> float:
    """White noise std that puts |H| / CRB-sigma at ``snr`` over ``n_planned`` samples."""
    return amplitude * math.sqrt(n_planned) / (2.0 * snr)


def mode_response(theta0: Array, t: Array, f: float, zeta: float) -> tuple[Array, Array, complex]:
    """Exact response of x'' + 2 z w_n x' + w_n^2 x = w_n^2 u to u = U sin(w t + phi) from rest.

    Parameters
    ----------
    theta0 : ndarray, shape (trials,)
        Phases phi.
    t : ndarray, shape (n,)
    f : float
        Excitation frequency [Hz].
    zeta : float
        Damping ratio of the 12 Hz mode.

    Returns
    -------
    x, v : ndarray, shape (trials, n)
        Displacement and velocity / w_n.
    h : complex
        Steady-state FRF x / u at f.
    """
    wn, w = 2.0 * math.pi * MODE_HZ, 2.0 * math.pi * f
    h = wn**2 / (wn**2 - w**2 + 2j * zeta * wn * w)
    ph = np.exp(1j * (w * t[None, :] + theta0[:, None])) * (U_AMP * h)
    xp, vp = ph.imag, (1j * w * ph).imag  # particular solution and its derivative
    sig, wd = zeta * wn, wn * math.sqrt(1.0 - zeta * zeta)
    a = -xp[:, :1]
    b = (-vp[:, :1] + sig * a) / wd
    decay, c, s = np.exp(-sig * t), np.cos(wd * t), np.sin(wd * t)
    x = xp + decay * (a * c + b * s)
    v = vp + decay * ((-sig * a + wd * b) * c + (-sig * b - wd * a) * s)
    return x, v / wn, complex(h)


def simulate(cell: Cell, trials: int, fs: float, rng: np.random.Generator) -> Batch:
    """Make a cell's recordings (independent of the estimator and the rig)."""
    n = int(round(cell.length_s * fs))
    t = np.arange(n) / fs
    a0 = int(round(cell.start_s * fs))
    n_planned = n - a0
    phi = rng.uniform(0.0, 2.0 * math.pi, trials)
    theta = 2.0 * math.pi * cell.f * t[None, :] + phi[:, None]
    command = U_AMP * np.sin(theta)
    if cell.case == "transient":
        x, v, h = mode_response(phi, t, cell.f, cell.zeta)
        w_n = cell.f / MODE_HZ
        truth = {
            "tension": MODE_GAIN["tension"] * 1j * w_n * h,
            "position": MODE_GAIN["position"] * h,
        }
        clean = {"tension": MODE_GAIN["tension"] * v, "position": MODE_GAIN["position"] * x}
    else:
        truth = {k: complex(H_TRUE[k]) for k in OUTPUTS}
        clean = {k: abs(H) * U_AMP * np.sin(theta + np.angle(H)) for k, H in H_TRUE.items()}
    amp_t = abs(truth["tension"]) * U_AMP
    if cell.case == "harmonics":  # a + q a^2: second harmonic q A^2 / 2 = 10 % of A
        clean["tension"] = clean["tension"] + (0.2 / amp_t) * clean["tension"] ** 2
    elif cell.case == "saturation":  # a - c a^3: the peak compressed by 3.5 %
        clean["tension"] = clean["tension"] - (0.035 / amp_t**2) * clean["tension"] ** 3
    clean["tension"] = clean["tension"] + TENSION_OFFSET
    if cell.case == "drift":
        psi = rng.uniform(0.0, 2.0 * math.pi, trials)[:, None]
        clean["tension"] = clean["tension"] + 0.2 * t + np.sin(2.0 * math.pi * t / 30.0 + psi)
    snr = SAT_SNR if cell.case == "saturation" else SNR
    outputs, sigma_n = {}, {}
    for k in OUTPUTS:
        sigma_n[k] = noise_std(abs(truth[k]) * U_AMP, n_planned, snr)
        outputs[k] = clean[k] + coloured_noise(cell.noise, trials, n, cell.f, sigma_n[k], fs, rng)
    return Batch(t, command, outputs, truth, sigma_n, (a0, n))


def point_flags(est, name: str) -> tuple[str, ...]:
    """Return a point's flags, carried per step (tuple) or per output (dict)."""
    fl = est.flags.get(name, ()) if isinstance(est.flags, dict) else est.flags
    return tuple(fl)


def run_cell(
    cell: Cell, trials: int, fs: float, seed: int, settings: EstimatorSettings | None
) -> dict[str, dict[str, object]]:
    """Simulate and estimate a cell; return per-output metrics."""
    rng = np.random.default_rng([seed, zlib.crc32(f"{cell.case} {cell.label}".encode())])
    batch = simulate(cell, trials, fs, rng)
    a0, n = batch.planned
    ests = []
    for lo in range(0, trials, CHUNK):
        rows = range(lo, min(lo + CHUNK, trials))
        ests += estimate_steps(
            [batch.t] * len(rows),
            [batch.command[i] for i in rows],
            [{k: batch.outputs[k][i] for k in OUTPUTS} for i in rows],
            [cell.f] * len(rows),
            planned=[batch.planned] * len(rows),
            tension_key=None,
            settings=settings,
        )
    n_planned = n - a0
    late = float(np.mean([e.n_used < n_planned for e in ests]))
    out: dict[str, dict[str, object]] = {}
    for k in OUTPUTS:
        flags = [point_flags(e, k) for e in ests]
        h = np.array([e.values[k] for e in ests], dtype=complex)
        sig = np.array([e.sigma[k] for e in ests], dtype=float)
        z = np.abs(h - batch.truth[k]) ** 2 / sig**2
        clean = np.array([not fl for fl in flags]) & np.isfinite(z)
        zc = z[clean]
        crb = 2.0 * batch.sigma_n[k] / (math.sqrt(n_planned) * U_AMP)
        ratio = sig[np.isfinite(sig)] / crb
        white = cell.noise == "white" and ratio.size > 0
        out[k] = {
            "n": int(zc.size),
            "calib": float(zc.mean()) if zc.size else math.nan,
            "half": 1.96 * float(zc.std(ddof=1)) / math.sqrt(zc.size) if zc.size > 1 else math.nan,
            "crb_med": float(np.median(ratio)) if white else math.nan,
            "crb_max": float(np.max(ratio)) if white else math.nan,
            "late": late,
            "flags": {c: float(np.mean([c in fl for fl in flags])) for c in FLAG_COLUMNS},
            "trials": trials,
        }
    return out


def fmt(x: float, spec: str = "6.3f") -> str:
    """Format a number, or a dash for NaN, right-aligned in the width of ``spec``."""
    width = int(spec.split(".")[0]) if spec[0].isdigit() else 6
    if not math.isfinite(x):
        return "-".rjust(width)
    return format(x, spec) if abs(x) < 1000.0 else format(x, f"{width}.3g")


def print_table(case: str, rows: list[tuple[Cell, dict[str, dict[str, object]]]]) -> None:
    """One row per cell and output."""
    print(f"\n== {case} ==")
    w = max(len(cell.label) for cell, _ in rows)
    head = (
        f"{'cell':{w}s} {'output':8s} {'n':>4s} {'calib':>6s} {'95% interval':>15s} "
        f"{'sCRBmed':>7s} {'sCRBmax':>7s} {'late%':>6s} "
        + " ".join(f"{c[:6] + '%':>7s}" for c in FLAG_COLUMNS)
    )
    print(head)
    print("-" * len(head))
    for cell, res in rows:
        for k in OUTPUTS:
            r = res[k]
            c, hw = r["calib"], r["half"]
            ci = f"[{fmt(c - hw, '5.3f')}, {fmt(c + hw, '5.3f')}]" if math.isfinite(hw) else "-"
            print(
                f"{cell.label:{w}s} {k:8s} {r['n']:4d} {fmt(c)} {ci:>15s} "
                f"{fmt(r['crb_med'], '7.3f')} {fmt(r['crb_max'], '7.3f')} "
                f"{100 * r['late']:6.1f} "
                + " ".join(f"{100 * r['flags'][c]:7.1f}" for c in FLAG_COLUMNS)
            )


def goals(results: list[tuple[Cell, dict[str, dict[str, object]]]]) -> tuple[int, int, int]:
    """Print the GOALS section; return (passed, failed, not evaluated)."""
    lines: list[tuple[str, str, bool | None]] = []

    def add(what: str, value: float, ok: Callable[[float], bool], extra: str = "") -> None:
        lines.append((what, f"{value:.3f}{extra}", ok(value) if math.isfinite(value) else None))

    for cell, res in results:
        if cell.case in ("steady", "transient", "drift", "harmonics", "offbin"):
            for k in OUTPUTS:
                r = res[k]
                value = r["calib"] if r["n"] >= MIN_POINTS else math.nan
                extra = f" +- {r['half']:.3f} (n={r['n']})"
                add(
                    f"calibration 0.8-1.25  {cell.case:9s} {cell.label} {k}",
                    value,
                    lambda v: 0.8 <= v <= 1.25,
                    extra,
                )
        if (cell.case == "steady" and cell.noise == "white") or cell.case == "offbin":
            for k in OUTPUTS:
                add(
                    f"sigma/CRB median <= 1.10  {cell.case:9s} {cell.label} {k}",
                    res[k]["crb_med"],
                    lambda v: v <= 1.10,
                    f" (max {res[k]['crb_max']:.3f})",
                )
        if cell.case == "steady" and cell.noise == "ar0.95":
            add(
                f"false truncation <= 5 %  {cell.label}",
                res["tension"]["late"],
                lambda v: v <= 0.05,
            )
        if cell.case == "saturation":
            add(
                f"distorted detection >= 0.95  {cell.label} tension",
                res["tension"]["flags"]["distorted"],
                lambda v: v >= 0.95,
            )
    linear = [r for cell, res in results if cell.case in LINEAR_CASES for r in res.values()]
    if linear:
        points = sum(r["trials"] for r in linear)
        alarms = sum(r["flags"]["distorted"] * r["trials"] for r in linear)
        add(
            "distorted false alarms <= 1 %  linear cells, all points",
            alarms / points,
            lambda v: v <= 0.01,
            f" ({int(round(alarms))} of {points})",
        )
    print("\n== GOALS ==")
    w = max((len(what) for what, _, _ in lines), default=0)
    for what, value, ok in lines:
        verdict = "n/a " if ok is None else ("PASS" if ok else "FAIL")
        print(f"{verdict}  {what:{w}s}  {value}")
    passed = sum(ok is True for _, _, ok in lines)
    failed = sum(ok is False for _, _, ok in lines)
    return passed, failed, sum(ok is None for _, _, ok in lines)


def main() -> None:
    """Command-line entry point."""
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--trials", type=int, default=200, help="trials per cell (200)")
    parser.add_argument("--quick", action="store_true", help="40 trials per cell")
    parser.add_argument("--seed", type=int, default=0, help="master seed (0)")
    parser.add_argument("--fs", type=float, default=FS_HZ, help=f"sample rate [Hz] ({FS_HZ:g})")
    parser.add_argument("--cases", default=",".join(CASES), help="comma-separated case names")
    args = parser.parse_args()
    trials = 40 if args.quick else args.trials
    selected = {c.strip() for c in args.cases.split(",") if c.strip()}
    unknown = selected - set(CASES)
    if unknown:
        parser.error(f"unknown cases {sorted(unknown)}; known: {', '.join(CASES)}")
    t0 = time.perf_counter()
    print(
        f"mc_noise: fs {args.fs:g} Hz, {trials} trials per cell, seed {args.seed}, "
        f"|H|/CRB-sigma {SNR:g} (saturation {SAT_SNR:g}), U {U_AMP:g}"
    )
    results = []
    for cell in cells(selected):
        results.append((cell, run_cell(cell, trials, args.fs, args.seed, None)))
    for case in CASES:
        rows = [(cell, res) for cell, res in results if cell.case == case]
        if rows:
            print_table(case, rows)
    passed, failed, skipped = goals(results)
    print(f"\ngoals: {passed} passed, {failed} failed")
    if skipped:
        print(f"({skipped} not evaluated: fewer than {MIN_POINTS} unflagged points)")
    print(f"elapsed {time.perf_counter() - t0:.1f} s")


if __name__ == "__main__":
    main()
