"""The fit's honesty against an independent truth: no confident wrong number, warnings, verdict.

The FRFs come from the paper's 2 x 2 solve (``tests/oracles.py``, no
sysid_jms model code) at a specimen unlike any preset, with complex Gaussian
noise of known sigma (1.5e-4 |H| on tension, 2e-3 |H| on position, as on the
simulated rig). The truths of the derived quantities are computed here. The
full runs (50 fits per case) are ``scripts/mc_trust.py``; these are the same
cases at small counts, each with the power it has stated in its docstring.
"""

from __future__ import annotations

import math

import numpy as np
import pytest
from helpers import measured_frf
from oracles import direct_solve

from sysid_jms.cli import main
from sysid_jms.exceptions import FitError
from sysid_jms.fit import FitResult, fit
from sysid_jms.fit.validation import ljung_box, p_value
from sysid_jms.model import Parameters, preset

F_HZ = np.geomspace(1.0, 80.0, 40)
REL = {"tension": 1.5e-4, "position": 2e-3}
#: A specimen unlike the presets (each of the eight main parameters 0.75-1.35 x Table I).
SPEC = Parameters(
    k_ag=1.18e4,
    k_ant=1.02e4,
    k_lc=1.08e7,
    k_theta=9.6e3,
    m_el=6.4,
    m_lc=0.041,
    c_el=47.0,
    c_ag=17.0,
    c_ant=2.5,
    c_lc=24.0,
    tau=1.7e-3,
)
EXACT = {"k_lc": 0.0, "c_lc": 0.0}  # the fixed values are the truth, and the fit is told so
TRUE_LC = {"k_lc": SPEC.k_lc, "c_lc": SPEC.c_lc}


def frfs(alphas, rng, truth=SPEC):
    """One replicate: the oracle's responses plus noise of the stated sigma."""
    out = []
    n = F_HZ.size
    for a in alphas:
        h = direct_solve(truth, F_HZ, a)
        for o in ("tension", "position"):
            sigma = REL[o] * np.abs(h[o])
            value = h[o] + (rng.standard_normal(n) + 1j * rng.standard_normal(n)) * sigma / 2**0.5
            out.append(measured_frf(f"a{a:g}", a, o, F_HZ, value, sigma))
    return out


def true_ideal_gain(p):
    return p.k_lc * p.k_ant / (p.k_ag * (p.k_lc + p.k_ant))


def true_poles_hz(p):
    """Natural frequencies of the determinant of the 2 x 2 (eqs. 1-2), low to high."""
    lc = [p.k_lc + p.k_ant, p.c_lc + p.c_ant, p.m_lc]  # ascending powers of s
    el = [p.k_ant + p.k_theta + p.k_ag, p.c_ant + p.c_el + p.c_ag, p.m_el]
    coupling = [p.k_ant, p.c_ant]
    det = np.polynomial.polynomial.polysub(
        np.polynomial.polynomial.polymul(lc, el),
        np.polynomial.polynomial.polymul(coupling, coupling),
    )
    roots = np.polynomial.polynomial.polyroots(det)
    return sorted(abs(r) / (2 * math.pi) for r in roots if r.imag > 0)


def confidently_wrong(res, truth=SPEC):
    """Names of determined parameters or checked derived quantities > 4 stderr from the truth."""
    out = []
    for name, q in res.parameters.items():
        if q.vary and q.determined:
            if abs(q.value - getattr(truth, name)) > 4 * q.stderr:
                out.append(name)
    ia = res.derived.ideal_alpha.exact
    if ia.determined and abs(ia.value - true_ideal_gain(truth)) > 4 * ia.stderr:
        out.append("ideal_alpha")
    lfp = res.derived.alphas[0].approx_hz["lfp"]  # eq. (14)
    want = math.sqrt((truth.k_ant + truth.k_ag + truth.k_theta) / truth.m_el) / (2 * math.pi)
    if lfp.determined and abs(lfp.value - want) > 4 * lfp.stderr:
        out.append("lfp")
    for got, want in zip(res.derived.alphas[0].poles, true_poles_hz(truth), strict=True):
        f = got.frequency_hz
        if f.determined and abs(f.value - want) > 4 * f.stderr + 1e-9 * want:
            out.append(f"pole {want:.1f} Hz")
    return out


def test_dedicated_only_data_give_no_confident_wrong_number_and_no_gain():
    """Dedicated-only (alpha = 0): k_ag and k_theta, c_el and c_ag trade off.

    Before the fix 29 % of such fits (14 of 48 in scripts/mc_trust.py) held a
    determined parameter more than 4 stderr off; 8 fits catch a rate of 29 %
    with probability 1 - 0.71^8 = 0.94.
    """
    rng = np.random.default_rng(7)
    for _ in range(8):
        res = fit(frfs([0.0], rng), start=preset("damped"), fixed=TRUE_LC, tolerance=EXACT)
        assert confidently_wrong(res) == []
        assert res.verdict.status in ("undetermined", "warnings")
        assert res.verdict.ideal_alpha is None
        ia = res.derived.ideal_alpha.exact
        assert ia.stderr is None and "decoupled sweep" in ia.advice
        assert {"k_ag", "k_theta"} <= set(res.identifiability.undetermined)
        for name in res.identifiability.at_bound:
            assert res.parameters[name].at_bound and not res.parameters[name].determined


def test_decoupled_only_data_give_no_confident_wrong_number():
    """Decoupled-only (alpha = 1.5): the elbow's stiffnesses, mass and dampings scale together.

    Before the fix 82 % of such fits held a determined quantity more than 4
    stderr off (the paper's approximate pole, along the blind scaling): 5
    fits catch even a 40 % rate with probability 0.92.
    """
    rng = np.random.default_rng(8)
    for _ in range(5):
        res = fit(frfs([1.5], rng), start=preset("damped"), fixed=TRUE_LC, tolerance=EXACT)
        assert confidently_wrong(res) == []
        assert res.verdict.status != "ok"


def test_joint_data_are_determined_covered_and_rarely_warned():
    """Joint data, the right model: intervals cover, the gain is recommended, few warnings.

    12 fits x 9 parameters = 108 intervals: a coverage of 85 % (the 95 %
    intervals 30 % too narrow) falls below the 88 % bound with probability
    0.66, and 95 % stays above it with probability 0.99 (binomial, fits taken
    as independent). Warnings: at the designed 3 % rate, 3 or more of 12 fits
    warn with probability 0.005; a 25 % rate gives 3 or more with
    probability 0.61.
    """
    rng = np.random.default_rng(9)
    hits = total = warned = 0
    for _ in range(12):
        res = fit(frfs([0.0, 1.5], rng), start=preset("damped"), fixed=TRUE_LC, tolerance=EXACT)
        assert confidently_wrong(res) == []
        warned += bool(res.warnings)
        for name, q in res.parameters.items():
            if q.vary:
                assert q.determined, name
                lo, hi = q.ci95
                hits += lo <= getattr(SPEC, name) <= hi
                total += 1
        ia = res.derived.ideal_alpha.exact
        assert ia.determined and res.verdict.ideal_alpha == ia.value
        assert len(res.statistics.cross_validation) == 2
    assert hits / total >= 0.88
    assert warned <= 2


def test_a_wrong_fixed_load_cell_stiffness_is_covered_when_its_tolerance_is_stated():
    """k_lc fixed 30 % off: without a stated tolerance k_ant and m_lc miss by many stderr.

    Stated as 30 %, the consider covariance carries it: no determined value is
    more than 4 stderr off (before, all 50 of 50 fits were), in 5 fits.
    """
    rng = np.random.default_rng(10)
    wrong = {"k_lc": 1.3 * SPEC.k_lc, "c_lc": SPEC.c_lc}
    for _ in range(5):
        data = frfs([0.0, 1.5], rng)
        res = fit(data, start=preset("damped"), fixed=wrong, tolerance={"k_lc": 0.3, "c_lc": 0})
        assert res.warnings or confidently_wrong(res) == []
        assert res.parameters["k_lc"].interval == "tolerance"
    exact = fit(data, start=preset("damped"), fixed=wrong, tolerance=EXACT)
    assert confidently_wrong(exact)  # the same data, told k_lc is exact: confidently wrong
    default = fit(data, start=preset("damped"), fixed=wrong)  # nothing stated: k_lc 20 %
    assert default.warnings or confidently_wrong(default) == []


def test_model_error_is_warned_about():
    """A model that misses the data (k_lc 10x off, told exact) fails the chi-square test."""
    rng = np.random.default_rng(11)
    data = frfs([0.0, 1.5], rng)
    res = fit(data, start=preset("damped"), fixed={"k_lc": 1e6, "c_lc": 24.0}, tolerance=EXACT)
    assert res.statistics.p_value < 0.01
    assert res.verdict.status == "warnings"
    assert any("misses the data" in w for w in res.warnings)


def test_the_tests_statistics_are_right():
    assert p_value(10.0, 10) == pytest.approx(0.4404932850652124)
    rng = np.random.default_rng(0)
    ps = [ljung_box(rng.standard_normal(40), rng.standard_normal(40))[2] for _ in range(400)]
    assert 0.02 < np.mean(np.array(ps) < 0.1) < 0.18  # uniform under the null (10 % +- 4.5 %)
    trend = np.sin(np.linspace(0, 3, 40)) + 0.3 * rng.standard_normal(40)
    assert ljung_box(trend, rng.standard_normal(40))[2] < 1e-3  # a smooth misfit is caught


def test_cli_states_a_tolerance_and_prints_the_verdict_last(tmp_path, capsys):
    from sysid_jms.frf import write_frf

    paths = []
    for f in frfs([0.0], np.random.default_rng(1)):
        path = tmp_path / f"{f.output}.csv"
        write_frf([f], path)
        paths.append(str(path))
    out = tmp_path / "FIT.json"
    assert main(["fit", *paths, "--tolerance", "k_lc=30%", "--out", str(out)]) == 0
    text = capsys.readouterr().out
    tail = text.strip().splitlines()
    assert any(line.startswith("verdict: undetermined") for line in tail)
    res = FitResult.read_json(out)
    assert res.parameters["k_lc"].tolerance_rel == pytest.approx(0.3)
    assert res.verdict.ideal_alpha is None
    for bad in ("k_lc", "k_lc=lots", "k_lc=-5%", "=3%"):
        assert main(["fit", *paths, "--tolerance", bad, "--out", str(tmp_path / "x.json")]) == 2
        assert "expected NAME=PCT%" in capsys.readouterr().err
    assert main(["fit", *paths, "--tolerance", "k_ag=10%", "--out", str(tmp_path / "y.json")]) == 2
    assert "k_ag is free" in capsys.readouterr().err


def test_the_report_of_dedicated_only_data_recommends_no_gain():
    """The shipped dedicated-only example: the report says the gain is not determined, and why."""
    from pathlib import Path

    from sysid_jms.batch import fit_inputs
    from sysid_jms.fit import FitSettings
    from sysid_jms.report.document import build_document

    root = Path(__file__).resolve().parents[1]
    res = fit_inputs([root / "data" / "elbow_fe_dedicated_example.h5"], FitSettings())
    assert res.verdict.status == "undetermined" and res.verdict.ideal_alpha is None
    blocks = build_document([("dedicated", res)])
    texts = [b.text for b in blocks if b.kind == "text"]
    (box,) = [b.lines for b in blocks if b.kind == "box"]
    gain = [t for t in box if t.startswith("Recommended decoupling gain")]
    assert gain == [
        "Recommended decoupling gain: not determined from these data: "
        "run a decoupled sweep (alpha > 0) as well."
    ]
    assert box[0].startswith("Verdict: undetermined") and "set alpha" not in " ".join(box)
    assert any("only the sum k_ag + k_theta is determined" in t for t in texts)
    assert any(t.startswith("Tension-control bandwidth and coupling") for t in texts)


def test_a_curved_profile_closes():
    """The secant steps of the profile follow a profile that rises faster than a parabola."""
    from sysid_jms.fit.profile import profile_interval

    prof = profile_interval(lambda x: (x - 10) ** 2 + 0.5 * (x - 10) ** 4, 10.0, 1.0, lower=0.0)
    # (x-10)^2 + 0.5 (x-10)^4 = 3.8415 at |x - 10| = 1.3983
    assert prof.low == pytest.approx(10 - 1.3983, abs=0.01)
    assert prof.high == pytest.approx(10 + 1.3983, abs=0.01)
    at_zero = profile_interval(lambda x: (x - 1) ** 2, 1.0, 1.0, lower=0.0)
    assert at_zero.low == 0.0 and at_zero.hit_bound
    assert profile_interval(lambda x: 0.0, 1.0, 1.0).high is None  # flat: open


def test_a_parameter_truly_at_zero_is_not_a_warning():
    """c_ag = 0 truly (joint data): at its bound half the time, which is no model error.

    Before, 9 of 10 such fits were warned ("sits at its bound"); 5 fits warn
    more than once at the 1 % design rate with probability 0.001, and catch a
    50 % false-alarm rate (two or more warned) with probability 0.81.
    """
    truth = SPEC.replace(c_ag=0.0)
    rng = np.random.default_rng(12)
    warned = 0
    for _ in range(5):
        res = fit(
            frfs([0.0, 1.5], rng, truth), start=preset("damped"), fixed=TRUE_LC, tolerance=EXACT
        )
        assert confidently_wrong(res, truth) == []
        lo, hi = res.parameters["c_ag"].ci95
        assert lo is not None and hi is not None and lo <= 0.0 + 1e-12 <= hi + 1e-12
        warned += bool(res.warnings)
    assert warned <= 1


def test_a_partner_fixed_as_exact_is_named():
    """Dedicated data with k_theta fixed (no tolerance): k_ag is determined only given it."""
    data = frfs([0.0], np.random.default_rng(13))
    wrong = dict(TRUE_LC, k_theta=1.3 * SPEC.k_theta)
    res = fit(data, start=preset("damped"), fixed=wrong, tolerance=EXACT)
    assert "k_theta" in res.identifiability.determined_only_given["k_ag"]
    assert any("k_ag is determined only given k_theta" in line for line in res.verdict.lines)
    stated = fit(data, start=preset("damped"), fixed=wrong, tolerance=dict(EXACT, k_theta=0.3))
    k_ag = stated.parameters["k_ag"]  # the tolerance carries k_theta's error into k_ag
    assert not k_ag.determined or abs(k_ag.value - SPEC.k_ag) < 2 * k_ag.stderr
    with pytest.raises(FitError, match="fixed at 0"):
        fit(data, start=preset("damped"), fixed=dict(wrong, c_ag=0.0), tolerance={"c_ag": 0.3})


def test_a_local_minimum_is_left_for_the_data_s_own():
    """Dedicated 20-80 Hz data: from the damped preset the two starts both stop in a local
    minimum (reduced chi-square 1.5e5 in 3 of 3 seeds, k_ant confidently wrong); the
    restarts that a failed chi-square test triggers reach the truth's (0.82-0.96)."""
    spec = Parameters(
        k_ag=9685.3,
        k_ant=9295.6,
        k_lc=1e7,
        k_theta=9933.6,
        m_el=5.6738,
        m_lc=0.053718,
        c_el=32.758,
        c_ag=16.065,
        c_ant=1.8007,
        c_lc=27.0,
        tau=1e-3,
    )
    f = np.geomspace(20.0, 80.0, 40)
    truth = direct_solve(spec, f, 0.0)
    data = []
    for seed, o in enumerate(("tension", "position")):
        g = np.random.default_rng(seed)
        sigma = REL[o] * np.abs(truth[o])
        noise = (g.standard_normal(f.size) + 1j * g.standard_normal(f.size)) * sigma / 2**0.5
        data.append(measured_frf("d", 0.0, o, f, truth[o] + noise, sigma))
    res = fit(data, start=preset("damped"), fixed={"k_lc": 1e7, "c_lc": 27.0}, tolerance=EXACT)
    assert res.statistics.redchi < 1.3
    assert res.warnings == ()
    assert confidently_wrong(res, spec) == []
