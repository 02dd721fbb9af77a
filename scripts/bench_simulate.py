"""Benchmark: how much faster than real time the simulated rig plays the default sweep.

Prints the ratio of simulated time to wall time for the exact piecewise-analytic
simulator (goal: >= 100x on the 1-80 Hz decoupled sweep), and, as a baseline
measured in the same run, the same ratio for python-control's forced_response
(first-order-hold exact discretisation) on the same command at the same rate,
with the error of each against the model's frequency response.
"""

from __future__ import annotations

import time
from pathlib import Path

import control
import numpy as np

from sysid_jms.acquisition import SensorModel, SimulatedRig
from sysid_jms.excitation import build_sequence, load_protocol
from sysid_jms.model import frequency_response, state_space

ROOT = Path(__file__).resolve().parents[1]
QUIET = SensorModel.ideal()


def phasor(t, y, f):
    w = 2 * np.pi * f
    basis = np.column_stack([np.cos(w * t), np.sin(w * t), np.ones_like(t), t - t.mean()])
    c, *_ = np.linalg.lstsq(basis, y, rcond=None)
    return c[0] - 1j * c[1]


def worst_error(seq, specimen, tension_of_step):
    truth = frequency_response(specimen, [s.frequency_hz for s in seq.steps], alpha=seq.alpha)
    worst = 0.0
    for s, h in zip(seq.steps, truth.tension, strict=True):
        t, u, y = tension_of_step(s)
        sl = slice(s.measure_start, s.measure_start + s.n_measure)
        est = phasor(t[sl], y[sl], s.frequency_hz) / phasor(t[sl], u[sl], s.frequency_hz)
        worst = max(worst, abs(est / h - 1))
    return worst


def main() -> None:
    seq = build_sequence(load_protocol(ROOT / "protocols" / "elbow_fe_decoupled.toml"))
    sim_s = seq.total_duration_s

    rig = SimulatedRig(seed=0)
    t0 = time.perf_counter()
    for i in range(len(seq.steps)):
        rig.play(seq, i)
    wall = time.perf_counter() - t0
    ratio = sim_s / wall

    quiet = SimulatedRig(sensors=QUIET)
    recs = {s.index: quiet.play(seq, s.index) for s in seq.steps}
    exact_err = worst_error(
        seq,
        quiet.specimen,
        lambda s: (recs[s.index].time_s, recs[s.index].command_mps, recs[s.index].tension_n),
    )

    # Baseline: forced_response of the well-scaled state space (Pade delay) on the
    # whole sampled command, linear interpolation between samples.
    sys = state_space(quiet.specimen, alpha=seq.alpha, pade_order=4)
    t = np.arange(seq.n_samples) / seq.sample_rate_hz
    u = seq.command(0, seq.n_samples)
    t0 = time.perf_counter()
    resp = control.forced_response(sys, t, u)
    base_wall = time.perf_counter() - t0
    base_ratio = sim_s / base_wall
    tension = resp.outputs[0] + seq.protocol.pretension_n
    base_err = worst_error(
        seq,
        quiet.specimen,
        lambda s: (
            t[s.start_sample : s.start_sample + s.n_samples],
            u[s.start_sample : s.start_sample + s.n_samples],
            tension[s.start_sample : s.start_sample + s.n_samples],
        ),
    )

    print(f"sweep: {len(seq.steps)} steps, {sim_s:.1f} s simulated at {seq.sample_rate_hz:g} Hz")
    print(f"sysid_jms simulated rig: {wall:.3f} s wall, {ratio:.0f}x real time (goal >= 100x)")
    print(f"  worst tension FRF error, noise-free: {exact_err:.2e}")
    print(f"baseline control.forced_response: {base_wall:.3f} s wall, {base_ratio:.0f}x real time")
    print(f"  worst tension FRF error, noise-free: {base_err:.2e}")
    print(f"speed ratio, sysid_jms / baseline: {ratio / base_ratio:.2f}")
    print(f"RESULT simulated/wall = {ratio:.1f} ({'PASS' if ratio >= 100 else 'FAIL'} goal 100)")


if __name__ == "__main__":
    main()
