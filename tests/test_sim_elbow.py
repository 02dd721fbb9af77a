"""The sim-elbow rig: safe moves between angles, moment arms by excursion, steps at an angle.

Oracles: the protocol's limits, the true geometry (the rig's hidden truth, read here), the
linearisation's frequency response evaluated here, and the nonlinear simulation driven
here with the sweep's own command (the bound on playing the sweep on the linearisation).
"""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest
from helpers import PROTOCOLS, phasor

from sysid_jms.acquisition import SensorModel, SimElbowRig
from sysid_jms.acquisition.sim_elbow import ExcursionSensors
from sysid_jms.exceptions import SafetyAbort
from sysid_jms.excitation import build_sequence, load_protocol
from sysid_jms.model import draw_geometry, frequency_response, linearise, reference_geometry
from sysid_jms.model.elbow_sim import simulate_batch

QUIET = SensorModel.ideal()


def with_limits(sequence, **limits):
    proto = sequence.protocol
    proto = dataclasses.replace(proto, limits=dataclasses.replace(proto.limits, **limits))
    return dataclasses.replace(sequence, protocol=proto)


@pytest.fixture(scope="module")
def sequence():
    # the elbow holds 96-191 N in its agonist over 30-110 deg at 40 N (docs/elbow.md); the
    # single-angle protocol's default agonist limit, its max_tension_n of 100 N, would refuse
    # 90 deg
    seq = build_sequence(load_protocol(PROTOCOLS / "elbow_fe_decoupled.toml"))
    return with_limits(seq, max_agonist_tension_n=300.0)


def at_angle(sequence, angle_deg):
    steps = tuple(dataclasses.replace(s, angle_deg=angle_deg) for s in sequence.steps)
    return dataclasses.replace(sequence, steps=steps)


def test_steps_at_a_held_angle_follow_the_linearisation_with_alpha_over_rho(sequence):
    geom = draw_geometry(np.random.default_rng(5))
    rig = SimElbowRig(geom, sensors=QUIET)
    rig.start(sequence)  # single-angle: holds 90 deg
    assert rig.hold.angle_deg == 90.0
    sequence = at_angle(sequence, 65.0)  # each step asks for 65 deg: the first play moves
    params, op = linearise(geom, 65.0, sequence.protocol.pretension_n)
    steps = [sequence.steps[i] for i in (0, 9, 18)]
    truth = frequency_response(
        params, [s.frequency_hz for s in steps], alpha=sequence.alpha / op.rho
    )
    for k, step in enumerate(steps):
        rec = rig.play(sequence, step.index)
        hold = rig.hold
        assert hold.angle_deg == 65.0 and hold.move_duration_s > 0
        sl = slice(step.measure_start, step.measure_start + step.n_measure)
        t = rec.time_s[sl]
        u = phasor(t, rec.command_mps[sl], step.frequency_hz)
        tension = phasor(t, rec.tension_n[sl], step.frequency_hz) / u
        position = phasor(t, rec.position_m[sl], step.frequency_hz) / u
        assert tension == pytest.approx(truth.tension[k], rel=2e-4)
        # the position sensor reads r_ant_hat d theta: the measured arm's error, and no more
        assert position == pytest.approx(truth.position[k] * hold.r_ant_m / op.r_ant_m, rel=2e-4)
        np.testing.assert_array_equal(rec.agonist_command_mps, sequence.alpha * rec.command_mps)
        assert rec.hold["angle_deg"] == 65.0 and rec.hold["rho"] == hold.rho
        assert rig.holds[step.index] is hold


def test_the_moment_arms_measured_by_excursion_are_unbiased_with_calibrated_sigma():
    """z-scores of 60 holds at 3 angles; std(z) within 0.7-1.35 (a 2x wrong sigma fails)."""
    geom = draw_geometry(np.random.default_rng(11))
    rig = SimElbowRig(geom, excursion=ExcursionSensors(angle_noise_rad=math.radians(0.05)))
    z = []
    for k in range(60):
        op = linearise(geom, (40.0, 80.0, 115.0)[k % 3], 40.0)[1]
        rig._moves = k  # each hold draws from its own stream
        r_ant, s_ant, r_ag, s_ag = rig._measure_arms(op, 40.0)
        z += [(r_ant - op.r_ant_m) / s_ant, (r_ag - op.r_ag_m) / s_ag]
    z = np.array(z)
    assert abs(z.mean()) < 0.4
    assert 0.7 < z.std() < 1.35


def test_a_move_keeps_every_sample_within_the_limits(sequence):
    rig = SimElbowRig(sensors=QUIET)
    rig.start(sequence)
    limits = sequence.protocol.limits
    hold = rig.move_to(40.0, sequence)
    assert limits.min_tension_n <= hold.move_tension_min_n <= hold.move_tension_max_n
    assert hold.move_tension_max_n <= limits.max_tension_n
    assert hold.move_agonist_min_n >= limits.min_tension_n
    assert abs(hold.settled_error_deg) < 0.05
    assert hold.move_duration_s >= 0.5
    assert rig.hold is hold and hold.angle_deg == 40.0


def test_a_move_that_would_break_a_limit_is_refused_and_the_rig_stays(sequence):
    rig = SimElbowRig(sensors=QUIET)
    rig.start(sequence)
    start = rig.hold
    with pytest.raises(SafetyAbort, match="range of motion"):
        rig.move_to(150.0, sequence)
    # 90 -> 30 deg swings the measured tension by ~0.3 N: a 0.1 N band is broken on the way
    tight = with_limits(sequence, min_tension_n=39.9, max_tension_n=40.1)
    with pytest.raises(SafetyAbort, match="measured tension"):
        rig.move_to(30.0, tight)
    assert rig.hold is start and rig.hold.angle_deg == 90.0
    # a joint spring resting at 30 deg leaves the agonist ~10 N at 20 deg: below a 15 N margin
    soft = SimElbowRig(reference_geometry().replace(joint_rest_rad=math.radians(30)))
    soft.start(sequence)
    with pytest.raises(SafetyAbort, match="slack margin"):
        soft.move_to(20.0, with_limits(sequence, min_tension_n=15.0))
    assert soft.hold.angle_deg == 90.0


def test_the_sweep_on_the_linearisation_is_within_a_percent_of_the_nonlinear_elbow(sequence):
    """The largest joint excursion of the sweep (lowest frequency) played on both models.

    The steady fundamental of the nonlinear elbow, driven by the step's own command, is
    compared with the linearisation's FRF: the error bound that playing the sweep on the
    exact linearisation makes (measured 4e-3 in position, 5e-5 in tension; tolerance 1 %).
    """
    geom = draw_geometry(np.random.default_rng(3))
    angle = 100.0
    params, op = linearise(geom, angle, sequence.protocol.pretension_n)
    step = max(sequence.steps, key=lambda s: s.displacement_m)
    f, amp = step.frequency_hz, step.amplitude_mps
    w = 2 * np.pi * f
    alpha = sequence.alpha

    def commands(t):
        x = amp / w * (1 - np.cos(w * t)) * (t > 0)
        v = amp * np.sin(w * t) * (t > 0)
        return np.array([[op.x_ant_m + x], [v], [op.x_ag_m + alpha * x], [alpha * v]])

    stiff = geom.replace(c_joint=20 * geom.c_joint)  # a short start transient
    params = linearise(stiff, angle, sequence.protocol.pretension_n)[0]
    t = np.arange(0.0, 0.6 + 2 / f, 1 / 2000)
    run = simulate_batch(stiff, t, commands, states0=[[op.theta_rad, 0, 40.0, 0]], rtol=1e-6)[0]
    sel = t >= t[-1] - 2 / f
    u = phasor(t[sel], amp * np.sin(w * t[sel]), f)
    h_x = phasor(t[sel], op.r_ant_m * (run["theta_rad"][sel] - op.theta_rad), f) / u
    h_t = phasor(t[sel], run["tension_measured_n"][sel], f) / u
    truth = frequency_response(params, [f], alpha=alpha / op.rho)
    assert abs(step.displacement_m) > 1e-4  # a real sweep amplitude, not a tiny one
    assert h_x == pytest.approx(truth.position[0], rel=1e-2)
    assert h_t == pytest.approx(truth.tension[0], rel=1e-2)
