"""Benchmark: sequential experiment design against the shipped fixed protocols, same run.

On the simulated rig with a specimen that is not the default one (the
mechanical elbow with k_ag +10 %, k_ant -10 %, m_el +8 %, more joint damping
and a longer delay: ideal gain about 0.57, not 0.70) and several seeds:

- fixed: the dedicated and the decoupled elbow protocols played in full
  (their rig time), estimated and fitted jointly;
- adaptive dwell alone: both protocols' frequencies, alphas and rig seeds,
  each recorded through :func:`~sysid_jms.archive.record_sweep` with the
  dwell rule of ``protocols/elbow_fe_decoupled_adaptive.toml`` (a planned
  window of 4 cycles and >= 0.25 s, then 10 periods at a time until the
  tension's sigma/|H| reaches a target, at most 8 s). To compare at the same
  width, each target's sigma_rel is calibrated first on a seed not compared
  (two pilot runs, interpolated in log width over log sigma_rel) so that the
  width meets the fixed protocols' median; then its rig time is measured on
  the seeds compared, with the fraction that reached the width;
- design: :func:`~sysid_jms.batch.design_loop.run_design_loop` from the
  decoupled protocol (a 6-step coarse sweep, then one designed step per fit;
  alpha allowed among 0, 0.5, 1, 1.5), until the target's 95 % interval is
  as narrow as the fixed protocols' median, or their rig time is spent.

For the ideal gain and the low-frequency pole it prints each strategy's rig
time, the ratio design / fixed, the widths and the coverage of the 95 %
intervals over the seeds, each coverage with its exact binomial
(Clopper-Pearson) 95 % interval (goal: design <= 50 % of the fixed time,
coverage 90-99 %), and the wall time spent in fits and in design calls
beside the rig time. With 20 seeds, 18 of 20 covered has a Clopper-Pearson
interval of 68-99 %: the coverage line says whether the intervals are grossly
off, not whether they are at 95 % exactly. The default is 5 seeds, to keep the
run near 10 minutes on a 2-core machine: an adaptive run plays two whole
sweeps and estimates the step's FRF after every chunk, and there are two per
seed (one per target); ``--seeds 20`` takes about four times as long.

Usage: ``python scripts/bench_design.py [--seeds N] [--first S]``.
"""

from __future__ import annotations

import argparse
import math
import re
import tempfile
import time
from pathlib import Path

import numpy as np

from sysid_jms.acquisition import SimulatedRig
from sysid_jms.acquisition.sim import SPECIMENS
from sysid_jms.archive import read_info, record_sweep
from sysid_jms.batch import design_loop
from sysid_jms.batch.design_loop import run_design_loop, simulated_rigs
from sysid_jms.excitation import build_sequence, load_protocol, parse_protocol
from sysid_jms.fit import fit
from sysid_jms.fit.derived import derived_values
from sysid_jms.fit.design import CandidateSet, StopRule, target_quantity
from sysid_jms.frf import estimate_archive, estimate_steps, frfs_from_estimates
from sysid_jms.frf.dwell import dwell_rule_for
from sysid_jms.model import preset

ROOT = Path(__file__).resolve().parents[1]
BASE = SPECIMENS["elbow_mech"]
SPECIMEN = BASE.replace(
    k_ag=BASE.k_ag * 1.10, k_ant=BASE.k_ant * 0.90, m_el=BASE.m_el * 1.08, c_el=70.0, tau=2.0e-3
)
DEDICATED = load_protocol(ROOT / "protocols" / "elbow_fe_dedicated.toml")
DECOUPLED = load_protocol(ROOT / "protocols" / "elbow_fe_decoupled.toml")
TARGETS = ("ideal_alpha", "lfp")
#: The adaptive dwell's maximum and chunk, as in protocols/elbow_fe_decoupled_adaptive.toml.
ADAPTIVE_MAX_DWELL_S = 8.0
ADAPTIVE_CHUNK = 10
#: The tension targets of the calibration runs, and their seed (not among the seeds compared).
PILOT_LEVELS = (2e-4, 1e-4)
PILOT_SEED = 900
TARGET_ALPHA = DECOUPLED.alpha
TRUTH = derived_values(SPECIMEN, [TARGET_ALPHA])
TRUE = {
    "ideal_alpha": TRUTH[("ideal_alpha", "exact")],
    "lfp": TRUTH[(TARGET_ALPHA, "exact_roots", "lfp", "frequency_hz")],
}


def adaptive_protocol(protocol, target_sigma_rel: float):
    """Return a fixed protocol with the shipped adaptive protocol's dwell (tension target)."""
    text = protocol.source_text
    for key, value in (("measure_cycles", "4"), ("measure_min_s", "0.25")):
        text, n = re.subn(rf"(?m)^{key} = .*$", f"{key} = {value}", text)
        assert n == 1, key
    extra = (
        f"target_sigma_rel = {{ tension = {target_sigma_rel:.6g} }}\n"
        f"max_dwell_s = {ADAPTIVE_MAX_DWELL_S}\nchunk_periods = {ADAPTIVE_CHUNK}\n"
    )
    text = text.replace("[timing]\n", "[timing]\n" + extra, 1)
    return parse_protocol(text, source=f"{protocol.name} (adaptive)")


def adaptive(seed: int, target_sigma_rel: float, folder: Path):
    """Play both protocols' frequencies with an adaptive dwell; return (rig time, fit).

    Each protocol is recorded through :func:`~sysid_jms.archive.record_sweep`
    with its dwell rule (:func:`~sysid_jms.frf.dwell.dwell_rule_for`), as
    ``sysid-jms run`` does, into a scratch archive, and estimated from it.
    """
    frfs, seconds = [], 0.0
    for i, base in enumerate((DEDICATED, DECOUPLED)):
        protocol = adaptive_protocol(base, target_sigma_rel)
        path = folder / f"adaptive_{seed}_{i}_{target_sigma_rel:.6g}.h5"
        with SimulatedRig(specimen=SPECIMEN, seed=1000 + 2 * seed + i) as rig:
            record_sweep(protocol, path, rig=rig, dwell_rule=dwell_rule_for(protocol))
        info = read_info(path)
        seconds += sum(s.n_samples for s in info.steps) / info.sample_rate_hz
        frfs += estimate_archive(path, dataset=base.name)
        path.unlink()
    return seconds, fit(frfs, start=preset("damped"), cross_validate=False)


def fixed(seed: int):
    """Play both shipped protocols in full; return (rig time, fit)."""
    frfs, seconds = [], 0.0
    for i, protocol in enumerate((DEDICATED, DECOUPLED)):
        seq = build_sequence(protocol)
        rig = SimulatedRig(specimen=SPECIMEN, seed=1000 + 2 * seed + i)
        rig.start(seq)
        recs = [rig.play(seq, k) for k in range(len(seq.steps))]
        est = estimate_steps(
            [r.time_s for r in recs],
            [r.command_mps for r in recs],
            [{"tension": r.tension_n, "position": r.position_m} for r in recs],
            [s.frequency_hz for s in seq.steps],
            planned=[(s.measure_start, s.measure_start + s.n_measure) for s in seq.steps],
            rig_flags=[r.flags for r in recs],
        )
        frfs += frfs_from_estimates(protocol.name, protocol.alpha, list(range(len(est))), est)
        seconds += seq.total_duration_s
    return seconds, fit(frfs, start=preset("damped"), cross_validate=False)


#: Wall time [s] spent in the loop's fits and in its design calls.
WALL = {"fit": 0.0, "design": 0.0}


def _timed(key, function):
    def timed(*args, **kwargs):
        t0 = time.perf_counter()
        try:
            return function(*args, **kwargs)
        finally:
            WALL[key] += time.perf_counter() - t0

    return timed


design_loop._fit = _timed("fit", design_loop._fit)
design_loop.design_next_step = _timed("design", design_loop.design_next_step)


def clopper_pearson(k: int, n: int) -> tuple[float, float]:
    """Return the exact two-sided 95 % binomial interval of k successes in n trials."""
    from scipy.stats import beta

    lo = 0.0 if k == 0 else float(beta.ppf(0.025, k, n - k + 1))
    hi = 1.0 if k == n else float(beta.ppf(0.975, k + 1, n - k))
    return lo, hi


def _cover(hits: list[bool]) -> str:
    lo, hi = clopper_pearson(sum(hits), len(hits))
    return f"{sum(hits)}/{len(hits)} [{100 * lo:.0f}-{100 * hi:.0f} %]"


def interval(result, target):
    if result is None:
        return None
    q = target_quantity(result, target, TARGET_ALPHA)
    return None if q is None else q.interval95()


def covers(ci, target) -> bool:
    return ci is not None and ci[0] <= TRUE[target] <= ci[1]


def main() -> None:
    """Run both strategies on every seed and print the comparison."""
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--seeds", type=int, default=5)
    parser.add_argument("--first", type=int, default=0)
    args = parser.parse_args()
    seeds = range(args.first, args.first + args.seeds)
    started = time.perf_counter()
    base = {}
    fixed_wall = 0.0
    for seed in seeds:
        t0 = time.perf_counter()
        seconds, result = fixed(seed)
        fixed_wall += time.perf_counter() - t0
        base[seed] = (seconds, {t: interval(result, t) for t in TARGETS})
        print(
            f"fixed  seed {seed}: {seconds:.1f} s, "
            + ", ".join(f"{t} width {_w(base[seed][1][t]):.3g}" for t in TARGETS),
            flush=True,
        )
    fixed_s = float(np.median([b[0] for b in base.values()]))
    candidates = CandidateSet.for_protocol(
        DECOUPLED, count=24, dwell_s=(1.0, 2.0, 4.0, 8.0), alpha=(0.0, 0.5, 1.0, 1.5)
    )
    goals = {t: float(np.median([_w(base[s][1][t]) for s in seeds])) for t in TARGETS}
    sigma_rel = calibrate(goals)
    adaptive_runs = {t: [] for t in TARGETS}
    with tempfile.TemporaryDirectory() as scratch:
        for target in TARGETS:
            for seed in seeds:
                t0 = time.perf_counter()
                seconds, result = adaptive(seed, sigma_rel[target], Path(scratch))
                ci = interval(result, target)
                adaptive_runs[target].append((seconds, ci, time.perf_counter() - t0))
                print(
                    f"adaptive {target} seed {seed}: {seconds:.1f} s, width {_w(ci):.3g} "
                    f"(goal {goals[target]:.3g}), wall {adaptive_runs[target][-1][2]:.0f} s",
                    flush=True,
                )
    rows = []
    for target in TARGETS:
        widths = [_w(base[s][1][target]) for s in seeds]
        goal = float(np.median(widths))
        runs = []
        WALL.update(fit=0.0, design=0.0)
        for seed in seeds:
            out = run_design_loop(
                DECOUPLED,
                target=target,  # type: ignore[arg-type]
                rule=StopRule(width=goal, budget_s=fixed_s),
                candidates=candidates,
                rigs=simulated_rigs(SPECIMEN, seed=seed),
                target_alpha=TARGET_ALPHA,
                final_checks=False,
            )
            ci = interval(out.result, target)
            runs.append((out.elapsed_s, out.decision.reason, ci, len(out.steps)))
            print(
                f"design {target} seed {seed}: {out.elapsed_s:.1f} s, {len(out.steps)} steps, "
                f"stopped at {out.decision.reason}, width {_w(ci):.3g} (goal {goal:.3g})",
                flush=True,
            )
        rows.append((target, goal, widths, runs, dict(WALL)))
    print()
    print(f"specimen: {SPECIMEN.to_dict()}")
    print(f"{len(seeds)} seeds; fixed protocols: {fixed_s:.1f} s of rig time each")
    header = "target        goal width  fixed cover (CP 95 %)  design time (median, max)  ratio"
    print(header + "  reached  design cover (CP 95 %)   wall: fits, design calls")
    for target, goal, _, runs, wall in rows:
        t = np.array([r[0] for r in runs])
        reached = sum(r[1] == "width" for r in runs)
        cover_f = _cover([covers(base[s][1][target], target) for s in seeds])
        cover_d = _cover([covers(r[2], target) for r in runs])
        print(
            f"{target:12s}  {goal:10.3g}  {cover_f:>21s}  "
            f"{np.median(t):8.1f} s, {t.max():6.1f} s        "
            f"{np.median(t) / fixed_s:5.2f}  {reached:3d}/{len(runs)}  {cover_d:>22s}   "
            f"{wall['fit']:.0f} s, {wall['design']:.0f} s for {t.sum():.0f} s of rig time"
        )
    print()
    print(
        "adaptive dwell alone (both protocols' 24 frequencies each, a planned window of 4 "
        f"cycles and >= 0.25 s, then {ADAPTIVE_CHUNK} periods at a time until the tension's "
        f"sigma/|H| <= the target, at most {ADAPTIVE_MAX_DWELL_S:g} s):"
    )
    print(
        "target        sigma_rel  goal width  adaptive time (median, max)  ratio  "
        "width <= goal  median width  cover (CP 95 %)"
    )
    for target in TARGETS:
        runs = adaptive_runs[target]
        t = np.array([r[0] for r in runs])
        w = np.array([_w(r[1]) for r in runs])
        cover_a = _cover([covers(r[1], target) for r in runs])
        print(
            f"{target:12s}  {sigma_rel[target]:9.3g}  {goals[target]:10.3g}  "
            f"{np.median(t):8.1f} s, {t.max():6.1f} s          {np.median(t) / fixed_s:5.2f}  "
            f"{int(np.sum(w <= goals[target])):6d}/{len(runs)}      {np.median(w):10.3g}  "
            f"{cover_a:>16s}"
        )
    print(
        f"fixed protocols: {fixed_wall:.0f} s of wall time (playing, estimating, fitting) for "
        f"{fixed_s * len(seeds):.0f} s of rig time"
    )
    wall = time.perf_counter() - started
    print(f"(goal: ratio <= 0.50 and coverage 90-99 %; wall time {wall:.0f} s)")


def calibrate(goals: dict[str, float]) -> dict[str, float]:
    """Return each target's tension sigma_rel at which the adaptive sweeps' width meets its goal.

    Two pilot runs on :data:`PILOT_SEED` (not among the seeds compared), at
    the two :data:`PILOT_LEVELS`; the goal's sigma_rel is interpolated (or
    extrapolated) linearly in log width over log sigma_rel between them. The
    width does not simply scale with the target: the steps already below it
    at their planned window stop at the first look.
    """
    widths = {t: [] for t in goals}
    with tempfile.TemporaryDirectory() as scratch:
        for level in PILOT_LEVELS:
            _, result = adaptive(PILOT_SEED, level, Path(scratch))
            for t in goals:
                widths[t].append(_w(interval(result, t)))
    out = {}
    x = np.log(PILOT_LEVELS)
    for target, goal in goals.items():
        y = np.log(widths[target])
        slope = (y[1] - y[0]) / (x[1] - x[0])
        guess = x[0] + (math.log(goal) - y[0]) / slope if slope > 0.05 else x[int(np.argmin(y))]
        out[target] = float(np.clip(math.exp(guess), 1e-5, 0.5))
        pairs = zip(PILOT_LEVELS, widths[target], strict=True)
        shown = ", ".join(f"{a:g}: {w:.3g}" for a, w in pairs)
        print(
            f"calibration {target} (seed {PILOT_SEED}): width at sigma_rel {shown}; "
            f"goal {goal:.3g}: sigma_rel {out[target]:.3g}",
            flush=True,
        )
    return out


def _w(ci) -> float:
    return math.nan if ci is None else ci[1] - ci[0]


if __name__ == "__main__":
    main()
