"""The simulated rig against the specimen model: steady state, determinism, slack and aborts."""

from __future__ import annotations

import numpy as np
import pytest
from helpers import PROTOCOLS, phasor, protocol_text

from sysid_jms.acquisition import SensorModel, SimulatedRig
from sysid_jms.excitation import build_sequence, load_protocol, parse_protocol
from sysid_jms.model import frequency_response

QUIET = SensorModel.ideal()


def steady_frf(rig, seq):
    out = {"tension": [], "position": [], "n": []}
    for step in seq.steps:
        rec = rig.play(seq, step.index)
        sl = slice(step.measure_start, step.measure_start + step.n_measure)
        t = rec.time_s[sl]
        u = phasor(t, rec.command_mps[sl], step.frequency_hz)
        out["tension"].append(phasor(t, rec.tension_n[sl], step.frequency_hz) / u)
        out["position"].append(phasor(t, rec.position_m[sl], step.frequency_hz) / u)
        out["n"].append((t.size, abs(u)))
    return {k: np.array(v) for k, v in out.items()}


@pytest.mark.parametrize("name", ["elbow_fe_decoupled", "elbow_fe_dedicated"])
def test_noise_free_steady_state_equals_the_specimen_frf(name):
    seq = build_sequence(load_protocol(PROTOCOLS / f"{name}.toml"))
    rig = SimulatedRig(sensors=QUIET)
    got = steady_frf(rig, seq)
    truth = frequency_response(rig.specimen, [s.frequency_hz for s in seq.steps], alpha=seq.alpha)
    # exact simulation: only the residual transient (settle_decay 1e-3) remains
    np.testing.assert_allclose(got["tension"], truth.tension, rtol=2e-4)
    np.testing.assert_allclose(got["position"], truth.position, rtol=2e-4)


def test_noisy_steady_state_matches_the_specimen_frf_within_noise():
    # white sensor noise and quantisation only: the drift is tested on its own below
    seq = build_sequence(load_protocol(PROTOCOLS / "elbow_fe_decoupled.toml"))
    rig = SimulatedRig(seed=7, sensors=SensorModel(drift_rate_n_per_s=0.0, drift_amplitude_n=0.0))
    got = steady_frf(rig, seq)
    truth = frequency_response(rig.specimen, [s.frequency_hz for s in seq.steps], alpha=seq.alpha)
    n, u = got["n"][:, 0], got["n"][:, 1]
    s = rig.sensors
    # complex std of a least-squares phasor from white noise: 2 sigma / sqrt(N) / |U|
    lsb_t = (s.tension_range_n[1] - s.tension_range_n[0]) / 2**s.adc_bits
    lsb_x = (s.position_range_m[1] - s.position_range_m[0]) / 2**s.adc_bits
    sig_t = np.sqrt(s.tension_noise_n**2 + lsb_t**2 / 12) * 2 / np.sqrt(n) / u
    sig_x = np.sqrt(s.position_noise_m**2 + lsb_x**2 / 12) * 2 / np.sqrt(n) / u
    for key, sig in (("tension", sig_t), ("position", sig_x)):
        z2 = np.abs(got[key] - truth.output(key)) ** 2 / sig**2
        # |e|^2/sigma^2 ~ Exp(1): its mean over 24 points is 1 +- 0.2 (1 sigma)
        assert 0.5 < z2.mean() < 1.6, (key, z2.mean())
        assert z2.max() < 16, (key, z2.max())


def test_same_seed_same_data_and_steps_do_not_depend_on_order():
    seq = build_sequence(load_protocol(PROTOCOLS / "smoke.toml"))
    a = [SimulatedRig(seed=3).play(seq, i) for i in range(len(seq.steps))]
    fresh = SimulatedRig(seed=3).play(seq, 3)  # as after a resume: step 3 first
    assert np.array_equal(fresh.tension_n, a[3].tension_n)
    assert np.array_equal(fresh.position_m, a[3].position_m)
    other = SimulatedRig(seed=4).play(seq, 3)
    assert not np.array_equal(other.tension_n, a[3].tension_n)
    np.testing.assert_allclose(other.tension_n, a[3].tension_n, atol=0.5)
    assert np.array_equal(
        a[3].command_mps, seq.command(seq.steps[3].start_sample, seq.steps[3].n_samples)
    )


def test_recording_carries_pretension_quantisation_and_drift():
    seq = build_sequence(load_protocol(PROTOCOLS / "smoke.toml"))
    rec = SimulatedRig(seed=1).play(seq, 0)
    assert abs(np.mean(rec.tension_n) - 40.0) < 1.0
    lsb = 500.0 / 2**16
    steps = np.diff(np.unique(rec.tension_n))
    assert np.allclose(steps / lsb, np.round(steps / lsb), atol=1e-6)
    assert rec.flags == ()
    # the drift moves the mean tension from step to step
    quiet = SimulatedRig(
        sensors=SensorModel(tension_noise_n=0.0, drift_amplitude_n=0.0, drift_rate_n_per_s=0.01)
    )
    last = quiet.play(seq, 4)
    assert np.mean(last.tension_n) - 40.0 == pytest.approx(0.01 * np.mean(last.time_s), abs=0.05)


def stiff_specimen(scale):
    rig = SimulatedRig()
    p = rig.specimen
    return p.replace(k_ant=p.k_ant * scale, k_ag=p.k_ag * scale, k_theta=p.k_theta * scale)


def test_slack_is_simulated_flagged_and_aborts_the_step():
    # the nominal model predicts a 2 N amplitude on 4 N pretension; the stiffer
    # specimen swings further, the tendon goes slack and the load cell reads zero
    text = protocol_text(
        pretension=4.0, tension=2.0, min_tension=1.0, freqs="[3.0]", settle_auto="false"
    )
    seq = build_sequence(parse_protocol(text))
    rig = SimulatedRig(specimen=stiff_specimen(4.0), seed=0)
    rec = rig.play(seq, 0)
    assert rec.abort_reason is not None and "slack margin min_tension_n 1 N" in rec.abort_reason
    assert "aborted" in rec.flags
    i = rec.abort_index
    assert rec.tension_n[i] < 1.0 and np.all(rec.tension_n[:i] >= 1.0)
    # the command ramps down to zero after the abort
    assert abs(rec.command_mps[-1]) < 1e-3 * np.max(np.abs(rec.command_mps))
    np.testing.assert_array_equal(rec.command_mps[:i], seq.command(0, i))
    # with the abort disabled, the slack itself is simulated: clipped at zero and flagged
    loose = protocol_text(
        pretension=4.0, tension=2.0, min_tension=1e-9, freqs="[3.0]", settle_auto="false"
    )
    loose_seq = build_sequence(parse_protocol(loose))
    slack = SimulatedRig(specimen=stiff_specimen(4.0), sensors=QUIET).play(loose_seq, 0)
    assert "slack" in slack.flags
    assert np.min(slack.tension_n) < 1e-6  # zero, to the ADC step


def test_over_tension_aborts():
    text = protocol_text(
        pretension=40.0, tension=10.0, max_tension=55.0, freqs="[3.0]", settle_auto="false"
    ).replace(
        "[limits]\n", "[limits]\nmax_agonist_tension_n = 200.0\n"
    )  # the measured tension's limit is the one tested (the agonist's is its own, above)
    seq = build_sequence(parse_protocol(text))
    rec = SimulatedRig(specimen=stiff_specimen(3.0)).play(seq, 0)
    assert rec.abort_reason is not None and "above max_tension_n 55 N" in rec.abort_reason
    assert rec.abort_kind == "limit"  # the same guard as a live rig's stream
    assert rec.tension_n[rec.abort_index] > 55.0
