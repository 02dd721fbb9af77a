"""The gain schedule alpha*(theta): points, interpolant, band, files (sysid_jms.fit.schedule).

The truth of the band tests is a curve written here: the ratio of the
triceps to the biceps moment arm of Pigeon et al. (1996), the shape the
physical ideal gain follows across the range of motion (docs/elbow.md),
evaluated from its own polynomials, not from the package's geometry.
"""

from __future__ import annotations

import csv
import io
import json
from pathlib import Path

import numpy as np
import pytest

from sysid_jms.exceptions import FitError
from sysid_jms.fit.schedule import (
    SCHEDULE_SCHEMA_VERSION,
    Schedule,
    SchedulePoint,
    build_schedule,
    point_from_fit,
    schedule_csv,
)

ROOT = Path(__file__).resolve().parents[1]


def _truth(angle_deg):
    a = np.radians(angle_deg)
    biceps = 1.963 - 1.44 * a + 3.031 * a**2 + 0.887 * a**3 - 1.418 * a**4 + 0.285 * a**5
    triceps = 2.365 + 1.015 * a - 1.92 * a**2 + 1.035 * a**3 - 0.257 * a**4 + 0.0262 * a**5
    return 0.63 * triceps / biceps


def _points(rng, angles, rel):
    return [
        SchedulePoint(d, _truth(d) * (1 + rel * rng.standard_normal()), _truth(d) * rel)
        for d in angles
    ]


def test_a_point_is_the_model_gain_times_the_moment_arm_ratio():
    p = SchedulePoint(70.0, 0.5, 0.005, rho=1.6, rho_stderr=0.008)
    assert p.alpha == pytest.approx(0.8)
    # the ratio cancels from the physical gain (module docstring): only the fit's 1 % counts
    assert p.stderr == pytest.approx(0.8 * 0.01)
    lo, hi = p.interval95()
    assert hi - lo == pytest.approx(2 * 1.959964 * p.stderr, rel=1e-6)
    with pytest.raises(FitError, match="moment-arm ratio"):
        SchedulePoint(70.0, 0.5, 0.005, rho=0.0)


def _hits(schedules, angles):
    """Per seed and grid angle: whether the band holds the true curve."""
    grid = np.linspace(angles[0], angles[-1], 41)
    return np.array([(lo <= _truth(grid)) & (_truth(grid) <= hi) for _, lo, hi in schedules])


def test_the_band_covers_the_true_curve_at_every_angle_between_five():
    """At every one of 41 angles the band holds the true curve in >= 90 % of 100 seeded sets.

    Scripts' 300-seed runs (docs/schedule.md) give 100 % at every angle here.
    Two mutations fail it: a band without the interpolation-error term covers
    83 % on average (and far less at some angles); one whose error term is the
    pointwise gap between the two interpolants, which vanishes where they
    cross, covered only 76 % at its worst angle (0.5 % points). With 100 seeds
    the worst angle's coverage has a standard error of about 3 % near 90 %, so
    a band that covers 76 % there fails with probability ~1.
    """
    rng = np.random.default_rng(7)
    angles = [30, 50, 70, 90, 110]
    built = [build_schedule(_points(rng, angles, 0.005)) for _ in range(100)]
    grid = np.linspace(30, 110, 41)
    hits = _hits([s.evaluate(grid) for s in built], angles)
    assert hits.mean(axis=0).min() >= 0.9

    def without_error_term(s):
        return Schedule(s.points, s.degree, s.coefficients, s.covariance, s.chi2, s.dof)

    mutated = _hits([without_error_term(s).evaluate(grid) for s in built], angles)
    assert mutated.mean() < 0.9


def test_the_interpolant_passes_near_precise_points_and_never_extrapolates():
    rng = np.random.default_rng(1)
    s = build_schedule(_points(rng, [30, 45, 60, 75, 90, 105, 120], 0.002))
    alpha, lo, hi = s.evaluate([30, 75, 120])
    np.testing.assert_allclose(alpha, _truth(np.array([30, 75, 120])), rtol=0.02)
    assert np.all(lo < alpha) and np.all(alpha < hi)
    with pytest.raises(FitError, match="measured angles only"):
        s.evaluate([125.0])
    with pytest.raises(FitError, match="measured angles only"):
        s.evaluate([float("nan")])


def test_too_few_angles_say_so():
    s = build_schedule([SchedulePoint(60, 0.7, 0.007), SchedulePoint(90, 0.4, 0.004)])
    assert any("at least 3 angles" in n for n in s.notes)
    with pytest.raises(FitError, match="twice"):
        build_schedule([SchedulePoint(60, 0.7, 0.007), SchedulePoint(60, 0.4, 0.004)])
    with pytest.raises(FitError, match="no points"):
        build_schedule([])


def test_json_round_trip_and_an_unknown_version_is_refused():
    rng = np.random.default_rng(3)
    s = build_schedule(_points(rng, [30, 50, 70, 90, 110], 0.005))
    text = json.dumps(s.to_json())
    back = Schedule.from_json(json.loads(text))
    assert back.coefficients == s.coefficients and back.points == s.points
    bad = json.loads(text)
    bad["schema_version"] = SCHEDULE_SCHEMA_VERSION + 1
    with pytest.raises(FitError, match="schema_version"):
        Schedule.from_json(bad)


def test_the_csv_is_a_plain_table_a_controller_can_interpolate():
    rng = np.random.default_rng(4)
    s = build_schedule(_points(rng, [30, 50, 70, 90, 110], 0.005))
    rows = list(csv.DictReader(io.StringIO(schedule_csv(s, step_deg=5.0))))
    assert list(rows[0]) == [
        "schema_version",
        "angle_deg",
        "alpha",
        "alpha_lo95",
        "alpha_hi95",
        "measured",
    ]
    angles = [float(r["angle_deg"]) for r in rows]
    assert angles == sorted(angles) and angles[0] == 30 and angles[-1] == 110
    assert len(angles) == 17
    assert sum(int(r["measured"]) for r in rows) == 5
    for r in rows:
        assert float(r["alpha_lo95"]) < float(r["alpha"]) < float(r["alpha_hi95"])


def test_the_moment_arm_ratio_cancels_from_the_physical_gain():
    """A ratio 5 % off changes the fitted k_ag by 5 % but not the physical ideal gain.

    The truth is written here: the physical gain rho k_lc k_ant / (k_ag (k_lc + k_ant))
    of the tendon-side truth; its data are the model's FRF at the paper's alpha
    a / rho (synthetic, seeded), fitted as if the ratio were rho (1 + eps).
    """
    import dataclasses

    from sysid_jms.fit import fit
    from sysid_jms.frf.synthetic import synthetic_frf
    from sysid_jms.model import preset

    start = preset("damped")
    rho, a = 2.0, 1.0
    truth = start.replace(k_ag=9000.0, m_el=4.7)
    f = np.geomspace(1, 80, 14)

    def physical_gain(rho_hat):
        rng = np.random.default_rng(11)
        frfs = [
            dataclasses.replace(
                synthetic_frf(truth, f, alpha=al / rho, output=o, rng=rng, dataset=f"{al}{o}"),
                alpha=al / rho_hat,
            )
            for al in (0.0, a)
            for o in ("tension", "position")
        ]
        r = fit(frfs, start=start)
        return r, SchedulePoint(70.0, r.ideal_gain.value, r.ideal_gain.stderr, rho_hat)

    exact_fit, exact = physical_gain(rho)
    off_fit, off = physical_gain(rho * 1.05)
    assert off_fit.values.k_ag == pytest.approx(1.05 * exact_fit.values.k_ag, rel=1e-3)
    assert off.alpha == pytest.approx(exact.alpha, rel=1e-4)
    assert off.stderr == pytest.approx(exact.stderr, rel=1e-2)
    want = rho * truth.k_lc * truth.k_ant / (truth.k_ag * (truth.k_lc + truth.k_ant))
    assert abs(exact.alpha - want) < 4 * exact.stderr


# --- the command, on FIT files at angles --------------------------------------------------


@pytest.fixture(scope="module")
def angle_fits(tmp_path_factory):
    """FIT files at three angles: synthetic tension FRFs of a tendon-side truth per angle.

    The truth's ideal gain grows toward small angles as the elbow's does
    (k_ag = rho^2 k_ag_s); a fourth file is a dedicated sweep alone (undetermined).
    """
    import dataclasses

    from sysid_jms.fit import fit
    from sysid_jms.fit.records import HeldAngle
    from sysid_jms.frf.synthetic import synthetic_frf
    from sysid_jms.model import preset

    folder = tmp_path_factory.mktemp("angle_fits")
    start = preset("damped")
    f = np.geomspace(1, 80, 12)
    paths, truths = [], {}
    for k, (angle, rho) in enumerate([(40.0, 1.0), (70.0, 1.86), (100.0, 2.65)]):
        truth = start.replace(k_ag=2283.0 * rho**2)
        rng = np.random.default_rng(k)
        frfs = [
            synthetic_frf(truth, f, alpha=a / rho, output="tension", rng=rng, dataset=f"a{a}")
            for a in (0.0, 1.5)
        ]
        held = HeldAngle(angle, rho, 1e-3 * rho, 0.02, (0.0, 1.5))
        result = dataclasses.replace(fit(frfs, start=start), operating_point=held)
        paths.append(result.write_json(folder / f"FIT_{angle:g}deg.json"))
        truths[angle] = rho * truth.k_lc * truth.k_ant / (truth.k_ag * (truth.k_lc + truth.k_ant))
    rng = np.random.default_rng(9)
    dedicated = [synthetic_frf(start, f, alpha=0.0, output="tension", rng=rng, dataset="d")]
    held = HeldAngle(120.0, 2.7, 1e-3, 0.02, (0.0,))
    lone = dataclasses.replace(fit(dedicated, start=start), operating_point=held)
    return paths, lone.write_json(folder / "FIT_120deg.json"), truths


def test_schedule_command_writes_the_csv_and_json_and_skips_an_undetermined_angle(
    angle_fits, tmp_path, capsys
):
    from sysid_jms.cli import main

    paths, lone, truths = angle_fits
    out = tmp_path / "schedule.csv"
    assert main(["schedule", *map(str, paths), str(lone), "--out", str(out)]) == 0
    printed = capsys.readouterr().out
    assert "FIT_120deg.json at 120 deg: the ideal gain is not determined" in printed
    rows = list(csv.DictReader(io.StringIO(out.read_text())))
    assert float(rows[0]["angle_deg"]) == 40 and float(rows[-1]["angle_deg"]) == 100
    for angle, want in truths.items():  # the measured angles' rows hold the truth
        row = next(r for r in rows if float(r["angle_deg"]) == angle)
        assert float(row["alpha_lo95"]) <= want <= float(row["alpha_hi95"])
    js = tmp_path / "schedule.json"
    assert main(["schedule", *map(str, paths), "--out", str(js)]) == 0
    back = Schedule.from_json(json.loads(js.read_text()))
    assert [p.angle_deg for p in back.points] == [40.0, 70.0, 100.0]


def test_schedule_command_refuses_bad_inputs_in_one_line(angle_fits, tmp_path, capsys):
    from sysid_jms.cli import main

    def one_error_line(capsys):
        err = capsys.readouterr().err.strip().splitlines()
        assert len(err) == 1 and err[0].startswith("error: "), err
        return err[0]

    paths, lone, _ = angle_fits
    existing = tmp_path / "s.csv"
    existing.write_text("keep")
    assert main(["schedule", str(paths[0]), "--out", str(existing)]) == 2
    assert "already exists" in one_error_line(capsys) and existing.read_text() == "keep"
    assert main(["schedule", str(paths[0]), "--out", str(tmp_path / "s.txt")]) == 2
    assert ".csv or .json" in one_error_line(capsys)
    assert main(["schedule", str(lone), "--out", str(tmp_path / "t.csv")]) == 2
    assert "no fit gives a point" in one_error_line(capsys)
    assert main(["schedule", str(paths[0]), str(paths[0]), "--out", str(tmp_path / "u.csv")]) == 2
    assert "both at 40 deg" in one_error_line(capsys)
    single = ROOT / "reports" / "example_FIT.json"  # a fit at one operating point
    assert main(["schedule", str(single), "--out", str(tmp_path / "v.csv")]) == 2
    assert "no operating_point" in one_error_line(capsys)
    assert not any(tmp_path.glob("[tuv].csv"))


def test_a_hidden_elbow_geometry_gives_its_ideal_gains_at_five_angles():
    """Identification at 5 angles of a drawn (hidden) geometry recovers alpha_phys*(theta).

    Each angle's data are the linearisation's tension FRFs (dedicated and a
    physical gain of 1.5, seeded noise), fitted from the nominal start as `run`
    fits an angle. The truth is the geometry's own statics, computed here:
    r_ant k_ant_s k_lc / (r_ag k_ag_s (k_lc + k_ant_s)), the moment arms from
    the geometry's coefficients by this test's own Horner loop. Each point must
    lie within 4 standard errors: that catches a gain in the wrong units (the
    paper's alpha for the actuators', off by rho = 0.7-2.7, i.e. hundreds of
    standard errors) or a fit that ignores the ratio, with probability ~1, and
    a calibrated point fails it with probability 6e-5 per angle. The coverage
    itself over many geometries is scripts/mc_schedule.py's.
    """
    import dataclasses

    from sysid_jms.fit import fit
    from sysid_jms.fit.records import HeldAngle
    from sysid_jms.frf.synthetic import synthetic_frf
    from sysid_jms.model import preset
    from sysid_jms.model.elbow import draw_geometry, linearise

    geom = draw_geometry(np.random.default_rng(20261217))

    def horner(c, x):
        out = 0.0
        for a in reversed(c):
            out = out * x + a
        return out

    f = np.array([1.5, 3.0, 6.0, 10.0, 15.0, 22.0, 35.0, 60.0])
    points = []
    for k, angle in enumerate([30.0, 50.0, 70.0, 90.0, 110.0]):
        p, op = linearise(geom, angle, 40.0)
        rng = np.random.default_rng(k)
        frfs = [
            synthetic_frf(p, f, alpha=a / op.rho, output="tension", rng=rng, dataset=f"{a}")
            for a in (0.0, 1.5)
        ]
        result = fit(frfs, start=preset("damped"))
        held = HeldAngle(angle, op.rho, 0.0, op.r_ant_m, (0.0, 1.5))
        point = point_from_fit(dataclasses.replace(result, operating_point=held))
        th = np.radians(angle)
        r_ant = horner(geom.arm_ant.coefficients_m, th)
        r_ag = horner(geom.arm_ag.coefficients_m, th)
        want = r_ant * geom.k_ant_s * geom.k_lc / (r_ag * geom.k_ag_s * (geom.k_lc + geom.k_ant_s))
        assert abs(point.alpha - want) < 4 * point.stderr, (angle, point.alpha, want)
        points.append(point)
    schedule = build_schedule(points)
    assert schedule.points[0].alpha > 2 * schedule.points[-1].alpha  # it does vary with angle


def test_report_of_fits_at_angles_opens_with_the_page_across_them(
    angle_fits, tmp_path, monkeypatch
):
    from helpers import empty_report_figures

    from sysid_jms.cli import main
    from sysid_jms.report import Block, render

    empty_report_figures(monkeypatch)
    # each fit's own sections are tests/test_report.py's: here only where the page goes
    monkeypatch.setattr(
        render,
        "build_document",
        lambda fits, **kw: [Block("heading", "title"), Block("heading", "Comparison of the fits")],
    )
    paths, _, _ = angle_fits
    out = tmp_path / "r.html"
    assert main(["report", *map(str, paths), "--out", str(out)]) == 0
    text = out.read_text()
    assert "Across the range of motion" in text and "ideal alpha (actuators)" in text
    assert text.index("Across the range of motion") < text.index("Comparison of the fits")
