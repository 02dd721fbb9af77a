"""Sequential design: the information of a candidate, safety refusals, stopping, the loop.

Oracles are written here: a Monte Carlo of least squares on a linear model
(the convention that a complex point's sigma is sqrt(E|e|^2)), a hand-made
Fisher information of one complex point with the ideal gain's gradient in
closed form, limits checked by hand, and the truth of the simulated rig.
"""

from __future__ import annotations

import dataclasses
import math
from pathlib import Path

import numpy as np
import pytest

from sysid_jms.acquisition.sim import SPECIMENS
from sysid_jms.batch.design_loop import run_design_loop, simulated_rigs
from sysid_jms.exceptions import FitError
from sysid_jms.excitation import load_protocol
from sysid_jms.fit import DEFAULT_FREE
from sysid_jms.fit.design import (
    CandidateSet,
    NoiseModel,
    Prior,
    StopRule,
    design_next_step,
    should_stop,
)
from sysid_jms.fit.design.information import (
    criterion,
    frf_jacobian,
    posterior,
    target_gradient,
    whitened_rows,
)
from sysid_jms.model import frequency_response, preset

ROOT = Path(__file__).resolve().parents[1]
Z95 = 1.959963984540054
PROTOCOL = load_protocol(ROOT / "protocols" / "elbow_fe_decoupled.toml")
#: Output noise levels (flat), about the simulated rig's: N sqrt(s) and m sqrt(s).
LEVEL = {"tension": 1.4e-3, "position": 5.5e-8}


def flat_noise() -> NoiseModel:
    return NoiseModel({o: (np.array([1.0, 100.0]), np.array([v, v])) for o, v in LEVEL.items()})


def nominal_prior(rel: float = 0.01) -> Prior:
    """Every default free parameter known to ``rel`` (relative), independently."""
    p = preset("damped")
    names = list(DEFAULT_FREE)
    scale = np.array([max(abs(getattr(p, n)), 1e-3) for n in names])
    scale[names.index("c_ant")] = 2.0  # dampings and the delay: absolute, plausible spreads
    return Prior.from_covariance(p, names, np.diag((rel * scale) ** 2))


def test_complex_point_information_is_the_least_squares_covariance():
    """The whitened rows' inverse information is the covariance of least squares (Monte Carlo).

    A 2-parameter model linear in its parameters, H = J theta, 5 complex
    points with sigma^2 = E|e|^2 (Re and Im each sigma^2 / 2). 4000 draws:
    each variance is estimated to about 2.2 % (1 sd); a convention off by a
    factor 2 in the information would show as 100 %, so the 10 % bound
    fails for it with certainty and holds for the right one but for a
    4.5-sd excursion.
    """
    rng = np.random.default_rng(7)
    jac = rng.normal(size=(5, 2)) + 1j * rng.normal(size=(5, 2))
    sigma = np.array([0.3, 0.5, 0.2, 1.0, 0.4])
    theta = np.array([1.5, -0.7])
    rows = whitened_rows({"tension": jac}, {"tension": sigma})
    predicted = np.linalg.inv(rows.T @ rows)
    draws = []
    w = 1.0 / sigma**2  # weighted least squares, by hand
    a = np.vstack([jac.real * np.sqrt(w)[:, None], jac.imag * np.sqrt(w)[:, None]])
    for _ in range(4000):
        e = (rng.normal(size=5) + 1j * rng.normal(size=5)) * sigma / math.sqrt(2)
        h = jac @ theta + e
        b = np.concatenate([h.real * np.sqrt(w), h.imag * np.sqrt(w)])
        draws.append(np.linalg.lstsq(a, b, rcond=None)[0])
    observed = np.cov(np.array(draws).T)
    assert np.allclose(np.diag(observed), np.diag(predicted), rtol=0.1)
    corr = observed[0, 1] / math.sqrt(observed[0, 0] * observed[1, 1])
    assert corr == pytest.approx(predicted[0, 1] / math.sqrt(np.prod(np.diag(predicted))), abs=0.05)


def _hand_jacobian(p, name, f, alpha, output):
    """D H / d parameter by a five-point stencil (the code uses central differences)."""
    x = getattr(p, name)
    h = 1e-4 * abs(x)

    def at(v):
        return frequency_response(p.replace(**{name: v}), [f], alpha=alpha).output(output)[0]

    return (-at(x + 2 * h) + 8 * at(x + h) - 8 * at(x - h) + at(x - 2 * h)) / (12 * h)


def test_expected_variance_of_the_ideal_gain_after_one_point_matches_a_hand_computation():
    """Prior + the Fisher information of one step (tension and position), ideal gain by hand.

    Two free parameters (k_ag, k_ant) known to 1 %; the candidate's sigma
    from the stated noise model; the information of a complex point with
    E|e|^2 = sigma^2 is (2 / sigma^2) Re(J^H J); the exact ideal gain
    k_lc k_ant / (k_ag (k_lc + k_ant)) differentiated by hand.
    """
    p = preset("damped")
    names = ["k_ag", "k_ant"]
    c0 = np.diag([(0.01 * p.k_ag) ** 2, (0.01 * p.k_ant) ** 2])
    prior = Prior.from_covariance(p, names, c0)
    cands = CandidateSet((10.0,), (2.0,), (0.7,))
    d = design_next_step(prior, flat_noise(), PROTOCOL, cands, target="ideal_alpha")
    got = d.proposal
    assert got is not None and got.candidate is not None
    c = got.candidate
    info = np.linalg.inv(c0)
    for output, level in LEVEL.items():
        sigma = level / (c.command_mps * math.sqrt(c.dwell_s))
        j = np.array([_hand_jacobian(p, n, c.frequency_hz, 0.7, output) for n in names])
        info = info + (2 / sigma**2) * np.real(np.outer(j.conj(), j))
    a = p.k_lc * p.k_ant / (p.k_ag * (p.k_lc + p.k_ant))
    g = np.array([-a / p.k_ag, a * p.k_lc / (p.k_ant * (p.k_lc + p.k_ant))])
    expected = g @ np.linalg.solve(info, g)
    assert d.value == pytest.approx(a, rel=1e-12)
    assert got.criterion == pytest.approx(expected, rel=1e-5)
    assert d.criterion_now == pytest.approx(g @ c0 @ g, rel=1e-5)
    assert got.criterion < d.criterion_now


def test_an_undetermined_direction_is_not_conditioned_on():
    """Dedicated data (alpha = 0) see k_ag and k_theta only as a sum: the ideal gain stays open.

    Its expected variance is infinite after more dedicated points, and finite
    once a decoupled point joins them.
    """
    p = preset("damped")
    names = ("k_ag", "k_ant", "k_theta", "m_el", "m_lc")
    f = np.geomspace(2, 60, 8)
    jac = frf_jacobian(p, names, f, 0.0, ["tension", "position"])
    rows = whitened_rows(jac, {o: np.full(f.size, 1e-3 * np.abs(jac[o]).max()) for o in jac})
    prior = Prior(p, names, (), np.zeros(0), rows, 1.0, p.to_dict())
    value, g, gx = target_gradient(prior, "ideal_alpha", 0.0)
    assert criterion(posterior(prior), "ideal_alpha", (g, gx)) == math.inf
    d = design_next_step(
        prior,
        flat_noise(),
        PROTOCOL,
        CandidateSet((10.0,), (2.0,), (0.0, 1.5)),
        target="ideal_alpha",
    )
    by_alpha = {s.alpha: s for s in d.ranking}
    assert by_alpha[0.0].criterion == math.inf and by_alpha[0.0].rate == -math.inf
    assert math.isfinite(by_alpha[1.5].criterion) and d.proposal.alpha == 1.5


def test_a_candidate_that_would_break_a_limit_is_refused_and_the_next_best_proposed():
    """Lower max_displacement_m just below the best candidate's: it is refused, the next fits.

    The limit is checked here by hand: antagonist displacement = command /
    (2 pi f), the agonist's alpha times that.
    """
    prior = nominal_prior()
    cands = CandidateSet(tuple(np.geomspace(1, 80, 10).tolist()), (1.0, 4.0), (0.0, 1.5))
    free = design_next_step(prior, flat_noise(), PROTOCOL, cands, target="lfp")
    best = free.proposal.candidate

    def displacement(c):
        return c.command_mps / (2 * math.pi * c.frequency_hz) * max(1.0, c.alpha)

    limit = 0.99 * displacement(best)
    tight = dataclasses.replace(
        PROTOCOL, limits=dataclasses.replace(PROTOCOL.limits, max_displacement_m=limit)
    )
    d = design_next_step(prior, flat_noise(), tight, cands, target="lfp")
    refused = d.best_refused
    assert refused is not None and refused.candidate == best
    assert "max_displacement_m" in refused.refused
    assert d.proposal.candidate != best and displacement(d.proposal.candidate) <= limit
    fitting = [s for s in free.ranking if displacement(s.candidate) <= limit]
    assert d.proposal.candidate == fitting[0].candidate  # the next best that keeps the limit
    assert {s.candidate for s in d.refused} == {
        s.candidate for s in free.ranking if displacement(s.candidate) > limit
    }


def test_out_of_band_and_over_budget_candidates_are_refused():
    prior = nominal_prior()
    d = design_next_step(
        prior,
        flat_noise(),
        PROTOCOL,
        CandidateSet((0.5, 10.0, 120.0), (1.0, 8.0), (1.5,)),
        target="ideal_alpha",
        max_step_s=5.0,
    )
    assert all(s.candidate.step_s <= 5.0 for s in d.ranking) and d.ranking
    reasons = [s.refused for s in d.refused]
    assert sum("outside the protocol's band" in r for r in reasons) == 4
    assert any("time budget" in r for r in reasons)


def test_noise_model_scales_with_dwell_and_amplitude_and_interpolates_in_log():
    noise = NoiseModel.from_points(
        ["tension", "tension", "tension"],
        [1.0, 100.0, 100.0],
        [4.0, 1.0, 1.0],
        [1.0, 2.0, 2.0],
        [1.0, 0.25, 0.25],
    )  # levels: 4 at 1 Hz, 1 at 100 Hz (pooled)
    assert noise.level("tension", [10.0])[0] == pytest.approx(2.0)  # halfway in log-log
    assert noise.sigma("tension", [1.0], [2.0], [4.0])[0] == pytest.approx(4.0 / (2.0 * 2.0))
    assert noise.level("tension", [1000.0])[0] == pytest.approx(1.0)  # held beyond the band


@pytest.fixture(scope="module")
def loop():
    """The loop on the simulated rig (elbow_mech, not the nominal preset), seed 3."""
    rule = StopRule(width=6e-5, budget_s=200.0)
    cands = CandidateSet.for_protocol(
        PROTOCOL, count=12, dwell_s=(1.0, 2.0, 4.0), alpha=(0.0, 0.7, 1.5)
    )
    return rule, run_design_loop(
        PROTOCOL,
        target="ideal_alpha",
        rule=rule,
        candidates=cands,
        rigs=simulated_rigs("elbow_mech", seed=3),
        final_checks=False,
    )


def test_the_loop_reaches_the_requested_width_and_covers_the_truth(loop):
    """The ideal gain's interval reaches 6e-5 (the fixed protocols' 222 s give 3.2e-5).

    After each designed step the refit's width is within 15 % of the width
    the design expected (linearised, from the points' sigma).

    Coverage: the estimate lies within 3 standard errors of the truth, which
    a calibrated interval misses with probability 0.27 % (the seed is fixed,
    so the test is deterministic; an interval half as wide as it should be
    would miss it with probability 13 %).
    """
    rule, out = loop
    assert out.decision.reason == "width" and out.decision.width <= rule.width
    assert [s.phase for s in out.steps[:6]] == ["coarse"] * 6 and len(out.steps) > 6
    gain = out.result.ideal_gain
    truth = SPECIMENS["elbow_mech"]
    exact = truth.k_lc * truth.k_ant / (truth.k_ag * (truth.k_lc + truth.k_ant))
    assert abs(gain.value - exact) < 3 * gain.stderr
    assert 2 * Z95 * gain.stderr == pytest.approx(out.decision.width)
    assert out.elapsed_s == pytest.approx(sum(s.step_s for s in out.steps))
    assert out.elapsed_s < 111.0  # half the fixed protocols' 222 s of rig time
    for s in out.steps[6:]:  # the design's expected width against the refit's
        assert s.width == pytest.approx(s.expected_width, rel=0.15), s


def test_stopping_rule_at_width_and_at_budget(loop):
    _, out = loop
    result = out.result
    width = 2 * Z95 * result.ideal_gain.stderr  # by hand
    kw = {"target": "ideal_alpha", "target_alpha": 1.5}
    stop = should_stop(StopRule(width=1.01 * width), result, elapsed_s=10.0, **kw)
    assert stop.stop and stop.reason == "width"
    go = should_stop(StopRule(width=0.99 * width, budget_s=60.0), result, elapsed_s=10.0, **kw)
    assert not go.stop and go.reason == "continue"
    spent = should_stop(StopRule(width=0.99 * width, budget_s=60.0), result, elapsed_s=60.0, **kw)
    assert spent.stop and spent.reason == "budget"
    nxt = should_stop(StopRule(budget_s=60.0), result, elapsed_s=55.0, next_step_s=6.0, **kw)
    assert nxt.stop and nxt.reason == "budget" and "would pass" in nxt.message
    with pytest.raises(FitError):
        StopRule()


def test_the_loop_stops_at_its_budget_without_passing_it():
    budget = 30.0
    cands = CandidateSet.for_protocol(PROTOCOL, count=6, dwell_s=(1.0, 4.0), alpha=(0.0, 1.5))
    out = run_design_loop(
        PROTOCOL,
        target="lfp",
        rule=StopRule(width=1e-9, budget_s=budget),
        candidates=cands,
        coarse_count=4,
        rigs=simulated_rigs("elbow_mech", seed=5),
        final_checks=False,
    )
    assert out.decision.reason == "budget" and out.elapsed_s <= budget
    assert any(s.phase == "design" for s in out.steps)


def test_design_command_proposes_steps_and_refuses_bad_input(loop, tmp_path, capsys):
    from sysid_jms.cli import main

    _, out = loop
    fit_json = out.result.write_json(tmp_path / "FIT.json")
    protocol = str(ROOT / "protocols" / "elbow_fe_decoupled.toml")
    alpha0 = ["--alpha", "0"]
    assert main(["design", str(fit_json), "--protocol", protocol, *alpha0]) == 2
    err = capsys.readouterr().err
    assert "--allow-alpha-change" in err and err.count("\n") == 1
    allow = [*alpha0, "--allow-alpha-change"]
    code = main(["design", str(fit_json), "--protocol", protocol, *allow, "--top", "3"])
    text = capsys.readouterr().out
    assert code == 0 and "frequency_hz  alpha  dwell_s" in text
    assert len([line for line in text.splitlines() if line[:1] == " "]) == 3
    tight = tmp_path / "tight.toml"
    source = Path(protocol).read_text(encoding="utf-8")
    tight.write_text(source.replace("max_displacement_m = 0.01", "max_displacement_m = 1e-9"))
    assert main(["design", str(fit_json), "--protocol", str(tight)]) == 2
    err = capsys.readouterr().err
    assert err.startswith("error: every candidate step was refused") and err.count("\n") == 1
    assert "[limits]" in err
    assert main(["design", str(fit_json), "--protocol", protocol, "--time-left", "0.5"]) == 2
    err = capsys.readouterr().err
    assert "--time-left" in err and "[limits]" not in err and err.count("\n") == 1
    assert main(["design", str(tmp_path / "none.json"), "--protocol", protocol]) == 2
    assert capsys.readouterr().err.startswith("error: ")
    assert main(["design", str(fit_json), "--protocol", protocol, "--target", "x"]) == 2


def test_information_from_a_fits_points_gives_the_fits_own_standard_error(loop):
    """The design's variance now (from the points' sigma) is the fit's (its block weighting).

    They differ only by the fit's joint covariance of a step's tension and
    position, which the simulated rig leaves uncorrelated: within 10 %.
    """
    _, out = loop
    prior = Prior.from_fit(out.result)
    value, g, gx = target_gradient(prior, "ideal_alpha", 1.5)
    err = math.sqrt(criterion(posterior(prior), "ideal_alpha", (g, gx)))
    assert value == pytest.approx(out.result.ideal_gain.value, rel=1e-12)
    assert err == pytest.approx(out.result.ideal_gain.stderr, rel=0.1)


def test_a_coarse_sweep_longer_than_the_budget_is_refused_before_any_step():
    from sysid_jms.exceptions import ProtocolError

    played = []
    with pytest.raises(ProtocolError, match="coarse sweep alone"):
        run_design_loop(
            PROTOCOL,
            target="lfp",
            rule=StopRule(budget_s=10.0),
            rigs=lambda k: played.append(k),  # never called
        )
    assert played == []


def test_a_dedicated_loop_for_the_ideal_gain_stops_as_uninformative():
    """Dedicated steps (alpha = 0) see k_ag and k_theta only as their sum: no step can help.

    The loop stops after the coarse sweep instead of replaying steps until its budget.
    """
    dedicated = load_protocol(ROOT / "protocols" / "elbow_fe_dedicated.toml")
    out = run_design_loop(
        dedicated,
        target="ideal_alpha",
        rule=StopRule(width=1e-4, budget_s=50.0),
        candidates=CandidateSet.for_protocol(dedicated, count=6, dwell_s=(1.0,)),
        coarse_count=4,
        rigs=simulated_rigs("elbow_mech", seed=1),
        final_checks=False,
    )
    assert out.decision.reason == "uninformative" and out.decision.stop
    assert [s.phase for s in out.steps] == ["coarse"] * 4
    assert "alpha 0" in out.decision.message and "1-80 Hz" in out.decision.message


def test_prior_from_a_covariance_keeps_every_direction_whatever_its_units():
    """A diagonal covariance's inverse is its reciprocal: every stderr comes back, tau's too.

    tau's variance (~1e-10 s^2) sits 14 orders of magnitude below k_ag's.
    """
    p = preset("damped")
    names = list(DEFAULT_FREE)
    sd = np.array([0.01 * max(abs(getattr(p, n)), 1e-3) for n in names])
    sd[names.index("tau")] = 1e-5
    info = posterior(Prior.from_covariance(p, names, np.diag(sd**2)))
    np.testing.assert_allclose(info.stderr, sd, rtol=1e-6)


class _AbortingRig:
    """Plays as the simulated rig, but step ``at`` ends as a limit abort does (ramped down)."""

    def __init__(self, k, at):
        from sysid_jms.acquisition import SimulatedRig

        self.rig, self.abort = SimulatedRig(specimen="elbow_mech", seed=k), k == at

    def __enter__(self):
        self.rig.__enter__()
        return self

    def __exit__(self, *exc):
        return self.rig.__exit__(*exc)

    def start(self, seq):
        self.rig.start(seq)

    def play(self, seq, index):
        rec = self.rig.play(seq, index)
        if not self.abort:
            return rec
        why = "tension 101 N above [limits].max_tension_n 100 N"
        return dataclasses.replace(rec, abort_reason=why, abort_kind="limit")


def test_a_step_that_hits_a_limit_ends_the_loop_keeping_every_step_played():
    from sysid_jms.exceptions import SafetyAbort

    cands = CandidateSet.for_protocol(PROTOCOL, count=6, dwell_s=(1.0,), alpha=(0.0, 1.5))
    out = run_design_loop(
        PROTOCOL,
        target="lfp",
        rule=StopRule(width=1e-9, budget_s=100.0),
        candidates=cands,
        coarse_count=4,
        rigs=lambda k: _AbortingRig(k, 5),
        final_checks=False,
    )
    assert out.decision.reason == "error" and isinstance(out.error, SafetyAbort)
    assert "max_tension_n" in out.decision.message
    assert len(out.steps) == 5 and [s.phase for s in out.steps[4:]] == ["design"]
    assert sum(len(r.frequency_hz) for r in out.frfs if r.output == "tension") == 5
    assert out.result is not None and out.elapsed_s == pytest.approx(
        sum(s.step_s for s in out.steps)
    )


def test_the_current_fits_tension_refuses_a_step_the_nominal_model_allows():
    """A fixed command: the fit (a softer joint) predicts more tension than the nominal.

    max_tension_n is set between the two predictions, computed here as
    pretension + command x |tension gain|; the measurement window keeps the
    protocol's measure_min_s for a shorter dwell.
    """
    from sysid_jms.excitation.protocol import Amplitude
    from sysid_jms.fit.design import plan_candidate

    f, command = 10.0, 0.02
    stiff = PROTOCOL.nominal.replace(k_theta=PROTOCOL.nominal.k_theta / 3)

    def tension(model):
        gain = abs(frequency_response(model, [f], alpha=PROTOCOL.alpha).tension[0])
        return command * gain

    t_nom, t_fit = tension(PROTOCOL.nominal), tension(stiff)
    assert t_fit > 1.2 * t_nom
    limits = dataclasses.replace(
        PROTOCOL.limits,
        max_tension_n=PROTOCOL.pretension_n + 0.5 * (t_nom + t_fit),
        min_tension_n=1e-3,
    )
    proto = dataclasses.replace(
        PROTOCOL, amplitude=Amplitude("command", command, None, None), limits=limits
    )
    ok, why, _ = plan_candidate(proto, PROTOCOL.nominal, f, 0.2, PROTOCOL.alpha)
    assert why is None and ok.dwell_s >= PROTOCOL.timing.measure_min_s - 1e-9
    cand, why, kind = plan_candidate(proto, stiff, f, 0.2, PROTOCOL.alpha)
    assert kind == "limit" and "current fit predicts tension" in why
    assert cand.tension_n == pytest.approx(t_fit, rel=1e-3)


def test_a_one_point_dataset_has_no_nrmse_and_its_fit_json_reads_back(loop, tmp_path):
    """NRMSE normalises by the data's spread about their mean: one point has none (None)."""
    import warnings

    from sysid_jms.fit import FitResult, fit

    _, out = loop
    one = [r.select(np.arange(len(r)) == 0) if r.alpha == 0.0 else r for r in out.frfs]
    assert any(len(r) == 1 for r in one)
    with warnings.catch_warnings():
        warnings.simplefilter("error", RuntimeWarning)  # no division by zero on the way
        result = fit(one, start=out.result.values, cross_validate=False)
    nrmse = {(d.alpha, d.output): d.nrmse_fit_pct for d in result.datasets}
    assert all((v is None) == (a == 0.0) for (a, _), v in nrmse.items())
    back = FitResult.read_json(result.write_json(tmp_path / "FIT.json"))
    assert [d.nrmse_fit_pct for d in back.datasets] == [d.nrmse_fit_pct for d in result.datasets]


def test_a_goal_the_linearised_variance_already_meets_does_not_make_steps_worthless():
    """The fit's interval can be wider than the linearised one: the steps still rank by gain.

    With a requested width far above the current one, every step would have
    gained nothing (the loop's uninformative stop); the unclipped rate is ln(V_now / V_after).
    """
    prior = nominal_prior()
    cands = CandidateSet((5.0, 20.0), (1.0,), (1.5,))
    free = design_next_step(prior, flat_noise(), PROTOCOL, cands, target="ideal_alpha")
    wide = design_next_step(prior, flat_noise(), PROTOCOL, cands, target="ideal_alpha", width=1.0)
    assert wide.goal > wide.criterion_now and wide.informative
    for a, b in zip(free.ranking, wide.ranking, strict=True):
        assert b.rate == pytest.approx(a.rate) and b.rate > 0
        step = b.candidate.step_s
        assert b.rate == pytest.approx(math.log(wide.criterion_now / b.criterion) / step)
