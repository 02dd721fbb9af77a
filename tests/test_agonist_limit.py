"""The agonist's tension limit, ``max_agonist_tension_n``: parsed, and held on every sample.

Oracles: the elbow's static agonist tension from the moment balance, evaluated here from the
geometry's coefficients; the agonist tension of a step from the paper's equations solved
directly (tests/oracles.py); the protocol's limits, read from the text written here.
"""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest
from helpers import PROTOCOLS, phasor, protocol_text
from oracles import direct_solve

from sysid_jms.acquisition import SampleGuard, SensorModel, SimElbowRig, SimulatedRig
from sysid_jms.acquisition.sim import SPECIMENS
from sysid_jms.cli import main
from sysid_jms.exceptions import SafetyAbort
from sysid_jms.excitation import Limits, build_sequence, load_protocol, parse_protocol
from sysid_jms.model import reference_geometry

QUIET = SensorModel.ideal()
ELBOW = '\n[rig]\nkind = "sim-elbow"\n'
PRETENSION = 40.0


def text_with(agonist=None, **overrides):
    """The helpers' protocol, with ``max_agonist_tension_n`` when given (raw TOML text)."""
    text = protocol_text(**overrides)
    if agonist is not None:
        text = text.replace("[limits]\n", f"[limits]\nmax_agonist_tension_n = {agonist}\n")
    return text


def elbow_sequence(agonist, **overrides):
    return build_sequence(parse_protocol(text_with(agonist, **overrides) + ELBOW))


def static_agonist(geom, angle_deg, tension_ant_n):
    """The agonist's tension holding an angle: r_ag T_ag = r_ant T_ant + k_j (th - th_0) + G."""
    th = math.radians(angle_deg)

    def arm(coefficients):
        return abs(sum(c * th**k for k, c in enumerate(coefficients)))

    moment = geom.k_joint * (th - geom.joint_rest_rad)
    moment += geom.forearm_mass_kg * geom.gravity_mps2 * geom.com_m * math.sin(th)
    r_ant, r_ag = arm(geom.arm_ant.coefficients_m), arm(geom.arm_ag.coefficients_m)
    return (r_ant * tension_ant_n + moment) / r_ag


# --- the elbow rig: angles and moves -----------------------------------------------------------


def test_an_angle_whose_static_agonist_tension_is_above_the_limit_is_refused():
    geom = reference_geometry()
    at90, at110 = (static_agonist(geom, a, PRETENSION) for a in (90.0, 110.0))
    assert 150 < at90 < 160 < 185 < at110 < 195  # docs/elbow.md's table: 158 N and 191 N
    seq = elbow_sequence(175, alpha=0.0, freqs="[10.0]")
    rig = SimElbowRig(sensors=QUIET)
    rig.start(seq)  # 90 deg: below the limit
    start = rig.hold
    with pytest.raises(SafetyAbort) as err:
        rig.move_to(110.0, seq, step=3)
    message = str(err.value)
    assert "\n" not in message and "in step 3:" in message
    assert (
        f"cannot hold 110 deg: agonist tension {at110:.4g} N would be above "
        "max_agonist_tension_n 175 N" in message
    )
    assert rig.hold is start and rig.hold.angle_deg == 90.0
    # a limit just below the first angle's static tension: the rig does not even start there
    with pytest.raises(SafetyAbort, match="cannot hold 90 deg: agonist tension"):
        SimElbowRig(sensors=QUIET).start(elbow_sequence(round(at90 - 0.5, 1), freqs="[10.0]"))


def test_a_move_whose_agonist_tension_would_exceed_the_limit_is_refused_and_the_rig_stays():
    """Every angle on the way is holdable; a heavy forearm's move overshoots on the way there.

    The quasi-static commands ignore the forearm's inertia: 30 times the reference inertia
    pushes the agonist ~12 N above its static tension during a 0.5 s move (the reference
    forearm: ~0.03 N), so a limit 5 N above the target's static tension is broken only by
    the simulated samples of the move, not by any operating point.
    """
    geom = reference_geometry()
    limit = round(static_agonist(geom, 110.0, PRETENSION) + 5.0, 1)
    seq = elbow_sequence(limit, alpha=0.0, freqs="[10.0]")
    light = SimElbowRig(geom, sensors=QUIET)
    light.start(seq)
    hold = light.move_to(110.0, seq)
    assert hold.angle_deg == 110.0 and hold.move_agonist_max_n <= limit
    heavy = SimElbowRig(geom.replace(inertia_kgm2=30 * geom.inertia_kgm2), sensors=QUIET)
    heavy.start(seq)
    start = heavy.hold
    with pytest.raises(SafetyAbort) as err:
        heavy.move_to(110.0, seq, step=1)
    message = str(err.value)
    assert "moving 90 -> 110 deg: agonist tension would rise to" in message
    assert f"above max_agonist_tension_n {limit:g} N" in message and "\n" not in message
    peak = float(message.split("would rise to ")[1].split(" N")[0])
    assert peak > limit
    assert heavy.hold is start and heavy.hold.angle_deg == 90.0


# --- steps: the guard ramps down on the agonist's tension --------------------------------------


def check_ramped_down(rig, rec, limit, limits, alpha):
    """The step stopped at the first sample above the agonist limit, within limits before."""
    assert rec.abort_kind == "limit" and "\n" not in rec.abort_reason
    assert f"above max_agonist_tension_n {limit:g} N" in rec.abort_reason
    k = rec.abort_index
    agonist = rig.agonist_tension_n
    assert rig.agonist_step == rec.step and agonist.shape == rec.time_s.shape
    assert np.all(agonist[:k] <= limit) and agonist[k] > limit  # the first sample above
    gain = max(1.0, alpha)
    assert np.all(gain * np.abs(rec.command_mps[:k]) <= limits.max_velocity_mps)
    assert np.all(rec.tension_n[:k] >= limits.min_tension_n)
    assert np.all(rec.tension_n[:k] <= limits.max_tension_n)
    # then the ramp down to rest
    assert abs(rec.command_mps[-1]) < 1e-3 * np.abs(rec.command_mps[:k]).max()
    return k


def test_a_step_whose_agonist_tension_exceeds_the_limit_is_ramped_down_on_the_sim_rig():
    """The plain rig's agonist tension is the paper's F_AG (oracle) about the pretension."""
    text = text_with(None, alpha=1.5, freqs="[3.0]")
    seq = build_sequence(parse_protocol(text))
    rig = SimulatedRig(sensors=QUIET)
    whole = rig.play(seq, 0)
    assert whole.abort_reason is None
    agonist = rig.agonist_tension_n
    step = seq.steps[0]
    window = slice(step.measure_start, step.measure_start + step.n_measure)
    t = whole.time_s[window]
    u = phasor(t, whole.command_mps[window], step.frequency_hz)
    measured = phasor(t, agonist[window] - PRETENSION, step.frequency_hz) / u
    p = SPECIMENS["elbow_mech"]
    s = 2j * np.pi * step.frequency_hz
    x_el = direct_solve(p, [step.frequency_hz], 1.5)["position"][0]
    truth = (p.k_ag + p.c_ag * s) * (1.5 * np.exp(-s * p.tau) / s - x_el)
    assert abs(measured - truth) < 2e-2 * abs(truth)  # and F_M differs from F_AG by 20 %
    swing = agonist.max() - PRETENSION
    assert 3.0 < swing < 50.0
    limit = round(PRETENSION + 0.5 * swing, 2)
    seq = build_sequence(parse_protocol(text_with(limit, alpha=1.5, freqs="[3.0]")))
    stopped = SimulatedRig(sensors=QUIET)
    rec = stopped.play(seq, 0)
    k = check_ramped_down(stopped, rec, limit, seq.protocol.limits, 1.5)
    np.testing.assert_array_equal(rec.command_mps[:k], whole.command_mps[:k])  # as planned
    np.testing.assert_array_equal(stopped.agonist_tension_n[:k], agonist[:k])


def test_a_step_whose_agonist_tension_exceeds_the_limit_is_ramped_down_on_the_elbow_rig():
    """At 90 deg the agonist holds ~158 N (oracle); a step swings it by ~2 N."""
    at90 = static_agonist(reference_geometry(), 90.0, PRETENSION)
    limit = round(at90 + 1.0, 2)
    seq = elbow_sequence(limit, alpha=0.0, freqs="[3.0]", tension=3.0)
    rig = SimElbowRig(sensors=QUIET)
    rec = rig.play(seq, 0)
    assert rig.agonist_tension_n[0] == pytest.approx(at90, rel=1e-9)  # at rest at the start
    check_ramped_down(rig, rec, limit, seq.protocol.limits, 0.0)


# --- the protocol key ---------------------------------------------------------------------------


def test_the_limit_defaults_to_max_tension_n_and_a_given_one_is_kept():
    assert parse_protocol(text_with(None, max_tension=120.0)).limits.max_agonist_tension_n == 120.0
    assert parse_protocol(text_with(250)).limits.max_agonist_tension_n == 250.0
    assert Limits(90.0, 5.0, 0.1, 0.01).max_agonist_tension_n == 90.0
    for name in ("smoke", "elbow_fe_dedicated", "elbow_fe_decoupled"):
        limits = load_protocol(PROTOCOLS / f"{name}.toml").limits
        assert limits.max_agonist_tension_n == limits.max_tension_n


def test_the_default_leaves_a_single_angle_step_as_it_was():
    """The sim rig's agonist stays well below max_tension_n: no sample changes."""
    rigs, recs = [], []
    for agonist in (None, 1e4):
        seq = build_sequence(parse_protocol(text_with(agonist, freqs="[3.0, 30.0]")))
        rigs.append(SimulatedRig(seed=3))
        recs.append([rigs[-1].play(seq, i) for i in range(2)])
    for a, b in zip(*recs, strict=True):
        assert a.abort_reason is None and b.abort_reason is None
        for name, values in a.channels().items():
            np.testing.assert_array_equal(values, b.channels()[name])


def test_the_shipped_angle_protocols_let_every_angle_run_with_margin():
    geom = reference_geometry()
    for name in ("elbow_fe_angles", "elbow_fe_angles_decoupled"):
        protocol = load_protocol(PROTOCOLS / f"{name}.toml")
        limit = protocol.limits.max_agonist_tension_n
        need = max(static_agonist(geom, a, protocol.pretension_n) for a in protocol.angles_deg)
        assert 1.3 * need < limit <= 1e4, name


@pytest.mark.parametrize(
    "value, needle",
    [
        ("-1.0", "[limits].max_agonist_tension_n must be > 0, got -1.0"),
        ("0", "[limits].max_agonist_tension_n must be > 0, got 0"),
        ("3.0", "[limits].max_agonist_tension_n must be above min_tension_n 5 N, got 3"),
        ("5.0", "[limits].max_agonist_tension_n must be above min_tension_n 5 N, got 5"),
        ("nan", "[limits].max_agonist_tension_n must be finite, got nan"),
        ("inf", "[limits].max_agonist_tension_n must be finite, got inf"),
        ('"300"', "[limits].max_agonist_tension_n must be a number, got '300'"),
        ("true", "[limits].max_agonist_tension_n must be a number, got True"),
        ("2e4", "[limits].max_agonist_tension_n must be <= 10000, got 20000.0"),
    ],
)
def test_a_bad_limit_is_one_line_exit_2(tmp_path, capsys, value, needle):
    path = tmp_path / "p.toml"
    path.write_text(text_with(value))
    assert main(["excitation", str(path), "--out", str(tmp_path / "cmd.csv")]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and err.startswith("error: ") and needle in err
    assert not (tmp_path / "cmd.csv").exists()


def test_replacing_limits_keeps_the_resolved_agonist_limit():
    """dataclasses.replace passes the resolved value on: set both to change both."""
    limits = Limits(90.0, 5.0, 0.1, 0.01)
    assert dataclasses.replace(limits, max_tension_n=50.0).max_agonist_tension_n == 90.0


# --- the guard ----------------------------------------------------------------------------------


def first_breach(tension, agonist, limits):
    """Oracle: the first row, in plain Python, whose tension or agonist tension breaks a limit."""
    for k, (t, a) in enumerate(zip(tension, agonist, strict=True)):
        if (
            t > limits.max_tension_n
            or t < limits.min_tension_n
            or not a <= limits.max_agonist_tension_n
        ):
            return k
    return None


@pytest.mark.parametrize(
    "tension_at, agonist_at, agonist_value",
    [(None, 7, 150.5), (12, 7, 151.0), (3, 7, 160.0), (None, 5, float("nan")), (None, None, 0)],
)
def test_the_guard_stops_at_the_first_row_breaking_either_tension(
    tension_at, agonist_at, agonist_value
):
    limits = Limits(100.0, 5.0, 0.3, 0.02, max_agonist_tension_n=150.0)
    n = 20
    tension, agonist = np.full(n, 40.0), np.full(n, 150.0)  # at the limit is within it
    if tension_at is not None:
        tension[tension_at] = 100.5
    if agonist_at is not None:
        agonist[agonist_at] = agonist_value
    expected = first_breach(tension, agonist, limits)
    slots = np.arange(n)
    rows = np.column_stack([tension, np.zeros(n), slots])
    u = np.full(n, 0.01)
    stops = []
    for given in (agonist, None):
        guard = SampleGuard(
            limits, alpha=0.0, command_mps=u, displacement_m=u / 50, sample_rate_hz=1000.0
        )
        guard.sent(n)
        stops.append(
            guard.receive(
                rows, slots / 1000.0, now_slot=slots, locate=lambda t, i: slots, agonist_n=given
            )
        )
    with_agonist, without = stops
    if expected is None:
        assert with_agonist is None
    else:
        assert with_agonist.kind == "limit" and with_agonist.index == expected
        what = "agonist tension" if expected == agonist_at else "tension 100.5 N"
        assert with_agonist.reason.startswith(what)
    # a rig that gives no agonist tension (a live stream): the measured tension alone
    assert (without is None) == (tension_at is None)
    if tension_at is not None:
        assert without.index == tension_at
