"""Monte Carlo: identification across angles against alpha*(theta) of hidden elbow geometries.

Each trial draws a hidden elbow geometry (``draw_geometry``, within the
ranges of docs/elbow.md), plays the shipped angle protocols on the simulated
nonlinear elbow (dedicated and decoupled, five angles each), estimates,
fits each angle and builds the schedule, exactly as ``sysid-jms run`` and
``sysid-jms schedule`` do. The truth is the geometry's physical ideal gain,
computed here from its fields by this script's own formula,

    alpha_phys*(theta) = r_ant(theta) k_ant_s k_lc / (r_ag(theta) k_ag_s (k_lc + k_ant_s)),

the moment arms evaluated from the geometry's polynomial coefficients by
this script's own Horner loop: nothing here calls the package's
linearisation or ideal-gain code.

It prints:

- the coverage of the measured points' 95 % intervals (goal 90-99 %), with
  a Clopper-Pearson 95 % interval on that coverage, and the mean z^2
  (calibrated: 1);
- the coverage of the interpolant's band of the true curve between the
  angles (on a 41-angle grid; the band is meant to be conservative);
- the schedule's benefit in the time domain on the first trials' geometries
  (``motion_disturbances``: RMS joint disturbance with the best fixed gain
  and with the measured schedule).

Usage: ``python scripts/mc_schedule.py [--trials 24] [--workers 2] [--check 2]``.
About 15-25 s per trial on one core.
"""

from __future__ import annotations

import argparse
import math
import tempfile
from concurrent.futures import ProcessPoolExecutor
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
PROTOCOLS = ("elbow_fe_angles.toml", "elbow_fe_angles_decoupled.toml")


def _horner(coefficients, theta):
    out = 0.0
    for c in reversed(coefficients):
        out = out * theta + c
    return out


def true_gain(geom, angle_deg):
    """Return the hidden geometry's physical ideal gain, from its fields alone."""
    th = math.radians(angle_deg)
    r_ant = _horner(geom.arm_ant.coefficients_m, th)
    r_ag = _horner(geom.arm_ag.coefficients_m, th)
    return r_ant * geom.k_ant_s * geom.k_lc / (r_ag * geom.k_ag_s * (geom.k_lc + geom.k_ant_s))


def trial(seed: int):
    """One hidden geometry: the points' z-scores and the band's coverage of the truth."""
    from sysid_jms.acquisition.sim_elbow import SimElbowRig
    from sysid_jms.archive.sweep import record_sweep
    from sysid_jms.batch.pipeline import fit_by_angle
    from sysid_jms.exceptions import SysidError
    from sysid_jms.excitation import load_protocol
    from sysid_jms.fit import FitSettings
    from sysid_jms.fit.schedule import build_schedule, point_from_fit
    from sysid_jms.model.elbow import draw_geometry

    geom = draw_geometry(np.random.default_rng([2026, seed]))
    with tempfile.TemporaryDirectory() as tmp:
        paths = []
        try:
            for i, name in enumerate(PROTOCOLS):
                protocol = load_protocol(ROOT / "protocols" / name)
                path = Path(tmp) / f"{protocol.name}.h5"
                rig = SimElbowRig(geom, seed=1000 * seed + i)
                record_sweep(protocol, path, rig=rig, seed=1000 * seed + i)
                paths.append(path)
            fits = fit_by_angle(paths, FitSettings())
        except SysidError as exc:  # a sweep the rig stopped (a limit): counted and said
            return seed, [], 0, None, f"{type(exc).__name__}: {exc}"
    points, skipped = [], 0
    for fit in fits.values():
        try:
            points.append(point_from_fit(fit))
        except Exception:  # an undetermined angle: counted, not a point
            skipped += 1
    z = [(p.alpha - true_gain(geom, p.angle_deg)) / p.stderr for p in points]
    sched = build_schedule(points)
    lo, hi = sched.angle_range_deg
    grid = np.linspace(lo, hi, 41)
    _, band_lo, band_hi = sched.evaluate(grid)
    truth = np.array([true_gain(geom, a) for a in grid])
    covered = float(np.mean((band_lo <= truth) & (truth <= band_hi)))
    return seed, z, skipped, covered, sched


def clopper_pearson(k: int, n: int) -> tuple[float, float]:
    """Exact 95 % interval of a binomial proportion."""
    from scipy.stats import beta

    lo = beta.ppf(0.025, k, n - k + 1) if k > 0 else 0.0
    hi = beta.ppf(0.975, k + 1, n - k) if k < n else 1.0
    return float(lo), float(hi)


def check(seed: int, sched) -> tuple[float, float, float]:
    """RMS disturbance [deg] over a motion across the measured range: best fixed gain, schedule."""
    from sysid_jms.model.elbow import draw_geometry
    from sysid_jms.report.angles import check_rows

    geom = draw_geometry(np.random.default_rng([2026, seed]))
    _, fixed, ours = check_rows(geom, sched)  # dedicated, best fixed gain, the schedule
    return fixed.rms_deg, ours.rms_deg, fixed.rms_deg / ours.rms_deg


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--trials", type=int, default=24)
    ap.add_argument("--workers", type=int, default=2)
    ap.add_argument("--check", type=int, default=2, help="trials whose schedule is also checked")
    args = ap.parse_args()
    with ProcessPoolExecutor(max_workers=args.workers) as pool:
        results = list(pool.map(trial, range(args.trials)))
    stopped = [r for r in results if r[3] is None]
    results = [r for r in results if r[3] is not None]
    for r in stopped:
        print(f"trial {r[0]}: the sweep stopped: {r[4]}")
    z = np.concatenate([r[1] for r in results])
    n, k = z.size, int(np.sum(np.abs(z) <= 1.959964))
    lo, hi = clopper_pearson(k, n)
    skipped = sum(r[2] for r in results)
    print(
        f"{args.trials} hidden geometries ({len(stopped)} stopped by a limit), {n} measured "
        f"angles ({skipped} undetermined, skipped)"
    )
    print(
        f"points' 95 % intervals cover the true alpha_phys*: {k}/{n} = {k / n:.3f} "
        f"(Clopper-Pearson 95 %: {lo:.3f}-{hi:.3f}; goal 0.90-0.99)"
    )
    print(f"mean z^2 = {np.mean(z**2):.3f} (calibrated: 1); mean z = {np.mean(z):+.3f}")
    band = [r[3] for r in results]
    print(
        f"interpolant's band covers the true curve at {np.mean(band):.3f} of the angles between "
        f"(lowest trial {np.min(band):.3f}; conservative by design, docs/schedule.md)"
    )
    for seed, _, _, _, sched in results[: args.check]:
        fixed, ours, ratio = check(seed, sched)
        print(
            f"trial {seed}: RMS disturbance, best fixed alpha {fixed:.4g} deg, measured schedule "
            f"{ours:.4g} deg: {ratio:.3g} times smaller"
        )


if __name__ == "__main__":
    main()
