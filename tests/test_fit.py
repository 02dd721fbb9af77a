"""The grey-box fit against known truth: recovery, coverage, identifiability, FIT.json, CLI."""

from __future__ import annotations

import json

import numpy as np
import pytest

from sysid_jms.acquisition import SimulatedRig
from sysid_jms.cli import main
from sysid_jms.exceptions import FitError
from sysid_jms.fit import DEFAULT_FREE, fit
from sysid_jms.frf import FrequencyResponse, synthetic_frf, write_frf
from sysid_jms.model import preset

TRUTH = SimulatedRig().specimen  # the simulated rig's specimen: differs from the nominal
F_HZ = np.geomspace(1.0, 80.0, 40)


def synthetic(alpha, output, rng, rel=2e-3, truth=TRUTH, f=F_HZ):
    """A measured FRF: the true response plus complex Gaussian noise of known sigma."""
    return synthetic_frf(truth, f, alpha=alpha, output=output, rng=rng, relative_sigma=rel)


def joint(rng, **kw):
    return [synthetic(a, o, rng, **kw) for a in (0.0, 1.5) for o in ("tension", "position")]


OFF = preset("damped").replace(
    k_ag=13700 * 1.5, k_ant=8590 * 0.5, k_theta=8190 * 1.5, m_el=5.68 * 0.5, m_lc=0.0464 * 1.5
)


@pytest.mark.parametrize(
    "start", [preset("table1"), preset("damped"), OFF], ids=["table1", "nominal", "50% off"]
)
def test_parameters_are_recovered_from_wrong_starts(start):
    res = fit(joint(np.random.default_rng(1)), start=start)
    assert res.statistics.success
    assert 0.7 < res.statistics.redchi < 1.4
    for name in DEFAULT_FREE:
        p = res.parameters[name]
        assert p.vary and p.determined, name
        assert abs(p.value - getattr(TRUTH, name)) < 4 * p.stderr, name
    assert res.parameters["k_lc"].vary is False
    assert res.parameters["k_lc"].value == 1e7  # fixed at the start value


def test_95_percent_intervals_cover_the_truth():
    """Fast Monte Carlo (the full run is scripts/mc_coverage.py).

    135 intervals: a coverage of 95 % falls below 90 % with probability 0.005
    (binomial sd 1.9 %); intervals 30 % too narrow (85 % coverage) pass with
    probability 0.04.
    """
    rng = np.random.default_rng(12)
    hits = total = 0
    for _ in range(15):
        res = fit(joint(rng, rel=5e-3), start=preset("damped"), cross_validate=False)
        for name in DEFAULT_FREE:
            lo, hi = res.parameters[name].ci95
            hits += lo <= getattr(TRUTH, name) <= hi
            total += 1
    coverage = hits / total
    assert 0.90 <= coverage <= 0.99, coverage


def test_dedicated_data_cannot_separate_k_ag_and_k_theta():
    rng = np.random.default_rng(3)
    res = fit([synthetic(0.0, o, rng) for o in ("tension", "position")], start=preset("damped"))
    ident = res.identifiability
    assert {"k_ag", "k_theta"} <= set(ident.undetermined)
    assert res.parameters["k_ag"].determined is False
    assert ident.rank < ident.n_free
    notes = [c.note for c in ident.combinations]
    assert "only the sum k_ag + k_theta is determined" in notes
    assert any("--fix k_ag=" in a for a in ident.advice)
    # the sum is determined, and so is what depends only on it
    p = res.parameters
    assert abs(p["k_ag"].value + p["k_theta"].value - (TRUTH.k_ag + TRUTH.k_theta)) < 50
    lfz = res.derived.at(0).approx_hz["lfz"]
    assert np.isfinite(lfz.stderr) and lfz.stderr < 0.01
    exact = res.derived.ideal_alpha.exact  # needs k_ag alone
    assert exact.determined is False and exact.stderr is None
    assert "decoupled sweep" in exact.advice
    assert res.verdict.status == "undetermined" and res.verdict.ideal_alpha is None
    # fixing one of them makes the rest determined
    fixed = fit(
        [synthetic(0.0, o, rng) for o in ("tension", "position")],
        start=preset("damped"),
        fixed={"k_theta": TRUTH.k_theta, "c_el": TRUTH.c_el},
    )
    assert fixed.identifiability.undetermined == ()
    assert abs(fixed.parameters["k_ag"].value - TRUTH.k_ag) < 4 * fixed.parameters["k_ag"].stderr


def test_flagged_points_are_excluded_by_default():
    rng = np.random.default_rng(4)
    frfs = joint(rng)
    bad = frfs[0]
    value = bad.value.copy()
    value[5] *= 3.0  # a wild point ...
    flags = list(bad.flags)
    flags[5] = ("clipped",)  # ... that the estimator flagged
    frfs[0] = FrequencyResponse(**{**bad.__dict__, "value": value, "flags": tuple(flags)})
    res = fit(frfs, start=preset("damped"))
    assert res.datasets[0].n_excluded == 1 and res.datasets[0].n_points == 39
    assert res.statistics.redchi < 1.4
    worse = fit(frfs, start=preset("damped"), include_flagged=True)
    assert worse.statistics.redchi > 5


def test_derived_dynamics_carry_uncertainty():
    res = fit(joint(np.random.default_rng(5)), start=preset("damped"))
    d = res.derived
    lfp = d.at(1.5).poles[0].frequency_hz
    from sysid_jms.model import poles

    assert abs(lfp.value - poles(TRUTH)[0].frequency_hz) < 4 * lfp.stderr
    assert 0 < lfp.stderr < 0.01
    assert set(d.at(0).zeros) == {"tension", "applied", "position"}
    assert d.ideal_alpha.approx.value == pytest.approx(TRUTH.k_ant / TRUTH.k_ag, rel=1e-3)


def test_bad_fit_requests_are_fit_errors():
    rng = np.random.default_rng(6)
    with pytest.raises(FitError, match="unknown parameter 'k_x'"):
        fit(joint(rng), start=preset("damped"), fixed={"k_x": 1.0})
    with pytest.raises(FitError, match="m_el: must be > 0"):
        fit(joint(rng), start=preset("damped"), fixed={"m_el": -1.0})
    all_flagged = synthetic(0.0, "tension", rng)
    all_flagged = FrequencyResponse(
        **{**all_flagged.__dict__, "flags": (("slack",),) * len(all_flagged)}
    )
    with pytest.raises(FitError, match="no unflagged FRF points"):
        fit([all_flagged], start=preset("damped"))


def test_fit_cli_writes_plain_json(tmp_path, capsys):
    rng = np.random.default_rng(7)
    frfs = joint(rng)
    a = write_frf(frfs[:2], tmp_path / "dedicated.csv")
    b = write_frf(frfs[2:], tmp_path / "decoupled.h5")
    out = tmp_path / "FIT.json"
    code = main(["fit", str(a), str(b), "--fix", "c_lc=30", "--out", str(out)])
    captured = capsys.readouterr()
    assert code == 0, captured.err
    assert "reduced chi2" in captured.out
    d = json.loads(out.read_text())
    assert set(d) >= {"parameters", "derived", "statistics", "datasets"}
    for name, p in d["parameters"].items():
        assert set(p) >= {"value", "stderr", "ci95", "vary"}, name
    assert d["parameters"]["c_lc"]["value"] == 30.0 and d["parameters"]["c_lc"]["vary"] is False
    assert len(d["datasets"]) == 4 and d["statistics"]["dof"] == 2 * 160 - 9  # Re and Im
    before = out.read_bytes()
    assert main(["fit", str(a), "--out", str(out)]) == 2  # never overwrites
    assert out.read_bytes() == before
    assert main(["fit", str(a), "--free", "k_nope", "--out", str(tmp_path / "x.json")]) == 2
    assert main(["fit", str(a), "--fix", "m_el=-2", "--out", str(tmp_path / "x.json")]) == 2
    assert not (tmp_path / "x.json").exists()
