"""Red team of the newest inputs: schedule, fits across angles, angle and design protocols, import.

Each ``test_defect_*`` failed before its fix (the docstring says what happened).
The sweeps at the end feed hostile inputs to the CLI in-process and check
the product rule: exit 2 (0 where the input is legitimately fine), exactly
one ``error:`` line on stderr, no traceback, nothing written on error, and no
existing file changed.

The FIT files at angles are forged from ``reports/example_FIT.json`` (schema
3, an operating point and an ideal gain per angle), so no fit runs here.
"""

from __future__ import annotations

import copy
import csv
import dataclasses
import io
import json
import math
import os
from pathlib import Path

import numpy as np
import pytest
from helpers import bounded, protocol_text

from sysid_jms.cli import main
from sysid_jms.exceptions import FitError, ProtocolError
from sysid_jms.fit.schedule import SchedulePoint, build_schedule, schedule_csv

ROOT = Path(__file__).resolve().parents[1]
EXAMPLE = json.loads((ROOT / "reports" / "example_FIT.json").read_text(encoding="utf-8"))
SAMPLE = (ROOT / "data" / "sample_recording.csv").read_text(encoding="utf-8")
ELBOW_RIG = '\n[rig]\nkind = "sim-elbow"\n'
#: physical gain = rho * the fit's; rho 1.5 for every forged angle
GAINS = {40.0: 0.9, 70.0: 0.7, 100.0: 0.5}


def angle_fit(angle, value=None, *, rel=0.005, **op):
    """A FIT.json at one angle (schema 3): the example's fit with an operating point."""
    doc = copy.deepcopy(EXAMPLE)
    doc["schema_version"] = 3
    doc["operating_point"] = {
        "angle_deg": angle,
        "rho": 1.5,
        "rho_sigma": 1e-3,
        "r_ant_m": 0.02,
        "alpha_physical": [0.0, 1.5],
        **op,
    }
    value = GAINS.get(angle, 0.6) if value is None else value
    doc["derived"]["ideal_alpha"]["exact"].update(value=value, stderr=value * rel)
    return doc


def write(folder, name, content):
    path = Path(folder) / name
    if isinstance(content, bytes):
        path.write_bytes(content)
    elif isinstance(content, str):
        path.write_text(content, encoding="utf-8")
    else:
        path.write_text(json.dumps(content), encoding="utf-8")
    return path


@pytest.fixture
def fits(tmp_path):
    """The three forged FIT files at 40, 70 and 100 deg."""
    return [str(write(tmp_path, f"FIT_{a:g}deg.json", angle_fit(a))) for a in GAINS]


def one_error(capsys):
    """Return the one ``error:`` line on stderr (and check there is nothing else)."""
    err = capsys.readouterr().err
    lines = err.strip().splitlines()
    assert "Traceback" not in err and len(lines) == 1 and lines[0].startswith("error: "), err
    assert len(lines[0]) < 600, lines[0]
    return lines[0]


def listing(folder):
    return {p.name: p.read_bytes() for p in Path(folder).iterdir() if p.is_file()}


# --- defects: the schedule ------------------------------------------------------------------


def test_defect_two_fits_at_nearly_one_angle_are_refused_not_written_as_alpha_zero(
    tmp_path, fits, capsys
):
    """Before: 40 and 40.0000000001 deg gave exit 0 and a CSV of alpha = 0, bands to inf.

    The polynomial through the two took their 3 % difference for a slope over
    1e-10 deg; the controller's table held zeros. Now one line names both files.
    """
    near = write(tmp_path, "near.json", angle_fit(40.0000000001, 0.93))
    out = tmp_path / "s.csv"
    with bounded(30):
        code = main(["schedule", fits[0], str(near), fits[2], "--out", str(out)])
    assert code == 2
    line = one_error(capsys)
    assert "closer than 0.01 deg" in line and "near.json" in line and "FIT_40deg.json" in line
    assert not out.exists()


def test_defect_an_interpolant_beyond_a_float_is_refused():
    """Before: angles 0, 0.01 and 700 deg (3 % apart at the first two) overflowed exp.

    The band's interpolation error is the gap to the parabola's chord, about
    500 in log alpha: exp overflowed (a RuntimeWarning, inf in the CSV). The
    oracle: the parabola through the three log-gains, solved here, peaks above
    log(alpha) = 500 between them.
    """
    pts = [SchedulePoint(0.0, 1.0, 0.001), SchedulePoint(0.01, 1.03, 0.001)]
    pts.append(SchedulePoint(700.0, 1.0, 0.001))
    x = np.array([0.0, 0.01, 700.0])
    coef = np.linalg.solve(np.vander(x, 3), np.log([1.0, 1.03, 1.0]))
    peak = -coef[1] / (2 * coef[0])
    assert np.polyval(coef, peak) > 500  # the oracle: a gain of e^500 between the points
    with pytest.raises(FitError, match="beyond the range of a float"):
        build_schedule(pts)


def test_defect_a_forged_tiny_standard_error_is_skipped_without_warnings(tmp_path, fits, capsys):
    """Before: stderr 5e-324 overflowed 1 / rel: RuntimeWarnings on stderr, then an error.

    Now the point is skipped with a note (its error is no fit's), the other
    angles give the schedule, and stderr is empty.
    """
    tiny = dict(angle_fit(70.0))
    tiny["derived"]["ideal_alpha"]["exact"]["stderr"] = 5e-324
    bad = write(tmp_path, "tiny.json", tiny)
    out = tmp_path / "s.csv"
    assert main(["schedule", fits[0], str(bad), fits[2], "--out", str(out)]) == 0
    got = capsys.readouterr()
    assert got.err == "" and "tiny.json at 70 deg" in got.out
    rows = list(csv.DictReader(io.StringIO(out.read_text())))
    assert [float(r["angle_deg"]) for r in rows if r["measured"] == "1"] == [40.0, 100.0]


def test_defect_a_gain_beyond_any_decoupling_gain_is_skipped(tmp_path, fits, capsys):
    """Before: an ideal gain of 1e300 went into the controller's table (exit 0), and the
    report across the same files failed on it ('alpha must lie within +-1000')."""
    bad = write(tmp_path, "huge.json", angle_fit(70.0, 1e300))
    out = tmp_path / "s.csv"
    assert main(["schedule", fits[0], str(bad), fits[2], "--out", str(out)]) == 0
    got = capsys.readouterr()
    assert got.err == "" and "huge.json at 70 deg" in got.out and "beyond any" in got.out
    rows = list(csv.DictReader(io.StringIO(out.read_text())))
    assert max(float(r["alpha_hi95"]) for r in rows) < 10  # not 1.5e300


def test_defect_gains_with_and_without_a_moment_arm_ratio_are_not_mixed(tmp_path, fits, capsys):
    """Before: a fit without rho (its gain in the model's units, taken as rho = 1) went into
    one curve with the others' actuator-unit gains (1.35, 0.7, 0.75): exit 0."""
    bare = write(tmp_path, "bare.json", angle_fit(70.0, rho=None))
    out = tmp_path / "s.csv"
    assert main(["schedule", fits[0], str(bare), fits[2], "--out", str(out)]) == 2
    assert "different units" in one_error(capsys)
    assert not out.exists()


def test_defect_csv_rows_a_fraction_of_a_degree_apart_keep_distinct_angles():
    """Before: angles printed to 6 digits: 100.0001 and the 100 deg row both read '100'."""
    s = build_schedule(
        [
            SchedulePoint(40.0, 0.9, 0.0045),
            SchedulePoint(70.0, 0.7, 0.0035),
            SchedulePoint(100.0001, 0.5, 0.0025),
        ]
    )
    angles = [r["angle_deg"] for r in csv.DictReader(io.StringIO(schedule_csv(s)))]
    assert len(set(angles)) == len(angles)
    assert "100.0001" in angles and "100" in angles


def test_defect_a_grid_too_fine_is_one_error_not_a_memory_blowup():
    """Before: schedule_csv(step_deg=1e-9) asked numpy for 6e10 angles (MemoryError)."""
    s = build_schedule([SchedulePoint(40.0, 0.9, 0.0045), SchedulePoint(100.0, 0.5, 0.0025)])
    with bounded(10), pytest.raises(FitError, match="at most 100000"):
        schedule_csv(s, step_deg=1e-9)


@pytest.mark.parametrize("name", ["x\ny.json", "x\ry.json"])
def test_defect_a_file_name_with_a_control_character_leaves_one_error_line(
    tmp_path, fits, capsys, name
):
    """Before: 'x\\ny.json and FIT_40deg.json are both at 40 deg' was two lines on stderr."""
    twin = write(tmp_path, name, Path(fits[0]).read_bytes())
    assert main(["schedule", fits[0], str(twin), "--out", str(tmp_path / "s.csv")]) == 2
    line = one_error(capsys)
    assert "both at 40 deg" in line and line.isprintable()


def test_defect_a_float_option_refuses_underscores(tmp_path, fits, capsys):
    """Before: --step-deg 1_0 was read as 10 (Python's float takes digit separators)."""
    out = tmp_path / "s.csv"
    assert main(["schedule", *fits, "--out", str(out), "--step-deg", "1_0"]) == 2
    assert "'1_0' is not a number" in one_error(capsys)
    assert not out.exists()


# --- defects: fits across angles, run -----------------------------------------------------


def frf_file(folder, angles, name="frf.csv"):
    """An FRF file of tension and position at each angle (synthetic, two gains)."""
    from sysid_jms.frf import write_frf
    from sysid_jms.frf.synthetic import synthetic_frf
    from sysid_jms.model import preset

    start = preset("damped")
    rng = np.random.default_rng(0)
    frfs = []
    for angle in angles:
        for a in (0.0, 1.5):
            for output in ("tension", "position"):
                frf = synthetic_frf(
                    start, np.geomspace(1, 80, 6), alpha=a, output=output, rng=rng,
                    dataset=f"a{a}_{angle!r}",
                )  # fmt: skip
                frfs.append(dataclasses.replace(frf, angle_deg=angle, rho=1.0, alpha_physical=a))
    path = Path(folder) / name
    write_frf(frfs, path)
    return path


def test_defect_fit_out_dir_refuses_two_angles_of_one_file_name_before_writing(tmp_path, capsys):
    """Before: 40 and 40.0000001 deg were both fitted, FIT_40deg.json written, then exit 2.

    The second write found the first (already exists): an error that left a
    file behind, and a message about the wrong thing. Now nothing is fitted.
    """
    data = frf_file(tmp_path, [40.0, 40.0000001])
    out = tmp_path / "fits"
    with bounded(30):
        assert main(["fit", str(data), "--out-dir", str(out)]) == 2
    assert "both be written as FIT_40deg.json" in one_error(capsys)
    assert not out.exists()


def test_defect_fit_angle_names_an_angle_that_differs_beyond_six_digits(tmp_path, capsys):
    """Before: --angle 40.0000000001 on data at 40 and 70 said 'no data at 40 deg; the
    inputs hold 40, 70 deg', a contradiction on its face."""
    data = frf_file(tmp_path, [40.0, 70.0])
    out = tmp_path / "FIT.json"
    assert main(["fit", str(data), "--angle", "40.0000000001", "--out", str(out)]) == 2
    assert "no data at 40.0000000001 deg; the inputs hold 40.0, 70.0 deg" in one_error(capsys)
    assert not out.exists()


def test_defect_fit_refuses_one_input_given_twice(tmp_path, capsys):
    """Before: `fit a.csv a.csv` fitted every point twice (standard errors / sqrt 2)."""
    data = frf_file(tmp_path, [40.0])
    out = tmp_path / "FIT.json"
    alias = str(tmp_path / ".." / tmp_path.name / data.name)
    assert main(["fit", str(data), alias, "--out", str(out)]) == 2
    assert "given twice" in one_error(capsys)
    assert not out.exists()


def test_defect_run_refuses_protocols_whose_angles_share_a_fit_file_name(tmp_path, capsys):
    """Before: dedicated at 40 and decoupled at 40.00001 deg swept both, fitted 40 and
    read that FIT_40deg.json back as the fit of 40.00001 (exit 0, one fit for two).
    Now refused before the rig opens; the folder is not created."""
    first = write(tmp_path, "a.toml", "angles_deg = [40.0]\n" + protocol_text() + ELBOW_RIG)
    text = protocol_text(alpha=0.0).replace('name = "test"', 'name = "other"')
    second = write(tmp_path, "b.toml", "angles_deg = [40.00001]\n" + text + ELBOW_RIG)
    out = tmp_path / "run"
    with bounded(30):
        assert main(["run", str(first), str(second), "--out", str(out)]) == 2
    assert "FIT_40deg.json" in one_error(capsys)
    assert not out.exists()


def test_defect_run_refuses_protocols_at_angles_beside_one_at_one_point_before_sweeping(
    tmp_path, capsys
):
    """Before: both were swept (minutes of rig time), then the fit refused the mix."""
    first = write(tmp_path, "a.toml", "angles_deg = [40.0]\n" + protocol_text() + ELBOW_RIG)
    text = protocol_text(alpha=0.0).replace('name = "test"', 'name = "other"')
    second = write(tmp_path, "b.toml", text)
    out = tmp_path / "run"
    with bounded(30):
        assert main(["run", str(first), str(second), "--out", str(out)]) == 2
    assert "run them separately" in one_error(capsys)
    assert not out.exists()


# --- defects: protocols ([design]) ---------------------------------------------------------

DESIGN = '\n[design]\ntarget = "lfp"\nwidth = 1e-3\nallow_alpha_change = true\n'


def test_defect_design_alphas_refuse_a_tiny_negative_gain(tmp_path, capsys):
    """Before: alphas = [-1e-301] passed (the bound was > -1e-300): a negative gain."""
    path = write(tmp_path, "p.toml", protocol_text() + DESIGN + "alphas = [-1e-301]\n")
    assert main(["excitation", str(path), "--out", str(tmp_path / "x.csv")]) == 2
    assert "alphas[0] must be >= 0" in one_error(capsys)


def test_defect_a_design_message_shows_a_long_value_briefly(tmp_path, capsys):
    """Before: alphas = ['x' * 100000] put the whole string in the error line."""
    path = write(tmp_path, "p.toml", protocol_text() + DESIGN + f'alphas = ["{"x" * 100000}"]\n')
    assert main(["excitation", str(path), "--out", str(tmp_path / "x.csv")]) == 2
    assert "must be a number" in one_error(capsys)  # one_error bounds the line's length


# --- defects: import -----------------------------------------------------------------------


def recording(tmp_path, text, name="r.csv"):
    return write(tmp_path, name, text)


def test_defect_an_enormous_header_is_refused_at_once(tmp_path, capsys):
    """Before: 200 000 extra columns (12 MB) kept pandas busy for more than 30 s."""
    lines = SAMPLE.splitlines()
    wide = ",".join(f"extra{i}" for i in range(200_000))
    text = lines[0] + "," + wide + "\n" + "\n".join(r + "," * 200_000 for r in lines[1:40])
    src = recording(tmp_path, text + "\n")
    with bounded(15):
        assert main(["import", str(src), "--alpha", "0", "--out", str(tmp_path / "a.h5")]) == 2
    assert "header line is longer than 1 MiB" in one_error(capsys)


def test_defect_the_missing_column_message_is_bounded_and_shows_what_is_there(tmp_path, capsys):
    """Before: the message listed every column (1000 names of 40 characters: 42 kB), and
    ' time_s ' (blanks) was missing from 'found', so the user could not see it."""
    names = ",".join(f"channel_{i:04d}_" + "v" * 26 for i in range(1000))
    src = recording(tmp_path, names + "\n" + ",".join(["1"] * 1000) + "\n")
    assert main(["import", str(src), "--alpha", "0", "--out", str(tmp_path / "a.h5")]) == 2
    line = one_error(capsys)
    assert "and 992 more" in line


def test_defect_rows_with_a_trailing_comma_import_unshifted(tmp_path, capsys):
    """Before: a comma at the end of every data row made pandas take time_s for an index:
    every column shifted left, and the import said frequency_hz had NaN values.

    Oracle: the sample's steps are its runs of frequency_hz > 0, counted here.
    """
    lines = SAMPLE.splitlines()
    src = recording(tmp_path, lines[0] + "\n" + "\n".join(r + "," for r in lines[1:]) + "\n")
    out = tmp_path / "a.h5"
    assert main(["import", str(src), "--alpha", "0", "--out", str(out)]) == 0
    freq = [float(r.split(",")[4]) for r in lines[1:]]
    runs = sum(1 for i, f in enumerate(freq) if f > 0 and (i == 0 or freq[i - 1] != f))
    assert f"imported {runs} steps" in capsys.readouterr().out


def test_defect_a_duplicated_column_is_refused(tmp_path, capsys):
    """Before: a second time_s column was renamed time_s.1 by pandas and silently ignored."""
    lines = SAMPLE.splitlines()
    text = lines[0] + ",time_s\n" + "\n".join(r + ",0" for r in lines[1:]) + "\n"
    src = recording(tmp_path, text)
    assert main(["import", str(src), "--alpha", "0", "--out", str(tmp_path / "a.h5")]) == 2
    assert "column time_s appears more than once" in one_error(capsys)


def test_defect_semicolons_are_named(tmp_path, capsys):
    """Before: 'missing column(s) ...; found time_s;command_mps;...' without saying why."""
    src = recording(tmp_path, SAMPLE.replace(",", ";"))
    assert main(["import", str(src), "--alpha", "0", "--out", str(tmp_path / "a.h5")]) == 2
    assert "separated by ';'" in one_error(capsys)


# --- defects in the report, the design candidates and the protocol --------------------------


def test_report_reads_a_run_folder_across_angles(tmp_path, capsys, monkeypatch):
    import sysid_jms.report.render as render

    monkeypatch.setattr(render, "_png", lambda fig: "")
    folder = tmp_path / "run"
    folder.mkdir()
    for a in GAINS:
        write(folder, f"FIT_{a:g}deg.json", angle_fit(a))
    out = tmp_path / "r.html"
    assert main(["report", str(folder), "--out", str(out)]) == 0


def test_report_of_angle_fits_without_a_schedule_falls_back(tmp_path, capsys, monkeypatch):
    import sysid_jms.report.render as render

    monkeypatch.setattr(render, "_png", lambda fig: "")
    paths = []
    for a in (40.0, 70.0):
        doc = angle_fit(a)
        doc["derived"]["ideal_alpha"]["exact"].update(stderr=None, determined=False)
        paths.append(str(write(tmp_path, f"FIT_{a:g}deg.json", doc)))
    assert main(["report", *paths, "--out", str(tmp_path / "r.html")]) == 0


def test_candidate_alphas_refuse_a_tiny_negative_gain():
    from sysid_jms.fit.design.candidates import CandidateSet

    with pytest.raises(FitError):
        CandidateSet(frequency_hz=(1.0,), dwell_s=(1.0,), alpha=(-1e-301,))


def test_protocol_refuses_angles_the_schedule_cannot_tell_apart():
    from sysid_jms.excitation.protocol import parse_protocol

    with pytest.raises(ProtocolError):
        parse_protocol("angles_deg = [40, 40.0001]\n" + protocol_text() + ELBOW_RIG)


# --- sweeps of hostile inputs ----------------------------------------------------------------


def _set(path, value):
    def change(doc):
        node = doc
        for key in path[:-1]:
            node = node[key]
        node[path[-1]] = value

    return change


def _drop(path):
    def change(doc):
        node = doc
        for key in path[:-1]:
            node = node[key]
        del node[path[-1]]

    return change


OP, IA = ("operating_point",), ("derived", "ideal_alpha", "exact")
#: (name, change to the 70 deg file or its raw bytes, expected exit code)
FORGED = [
    ("angle a string", _set((*OP, "angle_deg"), "70"), 2),
    ("angle 1e300", _set((*OP, "angle_deg"), 1e300), 2),
    ("angle out of range", _set((*OP, "angle_deg"), 361.0), 2),
    ("angle a list", _set((*OP, "angle_deg"), [70]), 2),
    ("angle null", _set((*OP, "angle_deg"), None), 2),
    ("angle missing", _drop((*OP, "angle_deg")), 2),
    ("angle of another file", _set((*OP, "angle_deg"), 40.0), 2),
    ("angle 1e-9 from another", _set((*OP, "angle_deg"), 40.000000001), 2),
    ("angle far out, legit", _set((*OP, "angle_deg"), -359.0), 0),
    ("rho 0", _set((*OP, "rho"), 0), 2),
    ("rho negative", _set((*OP, "rho"), -1.5), 2),
    ("rho huge", _set((*OP, "rho"), 1e6), 2),
    ("rho null beside rhos", _set((*OP, "rho"), None), 2),
    ("rho_sigma negative", _set((*OP, "rho_sigma"), -1), 2),
    ("alpha_physical negative", _set((*OP, "alpha_physical"), [-1.0]), 2),
    ("alpha_physical 5000 items", _set((*OP, "alpha_physical"), [1.0] * 5000), 2),
    ("operating point null", _set(OP, None), 2),
    ("operating point a list", _set(OP, [70]), 2),
    ("operating point missing in schema 3", _drop(OP), 2),
    ("schema 2 with an operating point", _set(("schema_version",), 2), 2),
    ("schema 1", _set(("schema_version",), 1), 2),
    ("schema 4", _set(("schema_version",), 4), 2),
    ("schema true", _set(("schema_version",), True), 2),
    ("schema a string", _set(("schema_version",), "3"), 2),
    ("gain negative", _set((*IA, "value"), -0.7), 2),
    ("gain 0", _set((*IA, "value"), 0), 2),
    ("gain a string", _set((*IA, "value"), "0.7"), 2),
    ("gain huge: skipped, legit", _set((*IA, "value"), 1e308), 0),
    ("gain tiny: skipped, legit", _set((*IA, "value"), 5e-324), 0),
    ("stderr 0: skipped, legit", _set((*IA, "stderr"), 0), 0),
    ("stderr huge: skipped, legit", _set((*IA, "stderr"), 1e300), 0),
    ("stderr negative", _set((*IA, "stderr"), -1), 2),
    ("stderr null: skipped, legit", _set((*IA, "stderr"), None), 0),
    ("undetermined: skipped, legit", _set((*IA, "determined"), False), 0),
    ("determined a string", _set((*IA, "determined"), "yes"), 2),
    ("no ideal gain: skipped, legit", _drop(("derived", "ideal_alpha")), 0),
    ("not an object", b"[]", 2),
    ("empty", b"", 2),
    ("not UTF-8", b"\xff\xfe{}", 2),
    ("UTF-16", json.dumps(angle_fit(70.0)).encode("utf-16"), 2),
    ("NaN literal", json.dumps(angle_fit(70.0)).replace("70.0", "NaN", 1).encode(), 2),
    ("1e999", json.dumps(angle_fit(70.0)).replace("70.0", "1e999", 1).encode(), 2),
    ("nested 100 000 deep", b"[" * 100_000 + b"]" * 100_000, 2),
    ("BOM, legit", b"\xef\xbb\xbf" + json.dumps(angle_fit(70.0)).encode(), 0),
]


@pytest.mark.parametrize("change, code", [c[1:] for c in FORGED], ids=[c[0] for c in FORGED])
def test_schedule_with_a_forged_fit_file(tmp_path, fits, capsys, change, code):
    doc = angle_fit(70.0)
    if isinstance(change, bytes):
        forged = write(tmp_path, "forged.json", change)
    else:
        change(doc)
        forged = write(tmp_path, "forged.json", doc)
    out = tmp_path / "s.csv"
    with bounded(30):
        got = main(["schedule", fits[0], str(forged), fits[2], "--out", str(out)])
    assert got == code
    if code:
        one_error(capsys)
        assert not out.exists()
    else:
        assert "Traceback" not in capsys.readouterr().err
        rows = list(csv.DictReader(io.StringIO(out.read_text())))
        values = [float(r[k]) for r in rows for k in ("alpha", "alpha_lo95", "alpha_hi95")]
        assert rows and all(math.isfinite(v) and v >= 0 for v in values)


def _special(tmp_path, kind):
    path = tmp_path / "special.json"
    if kind == "directory":
        path.mkdir()
    elif kind == "fifo":
        os.mkfifo(path)
    elif kind == "dangling symlink":
        path.symlink_to(tmp_path / "nowhere.json")
    elif kind == "device":
        return "/dev/zero"
    elif kind == "missing":
        pass
    return str(path)


@pytest.mark.parametrize("kind", ["directory", "fifo", "dangling symlink", "device", "missing"])
def test_schedule_with_a_fit_file_that_is_not_a_file(tmp_path, fits, capsys, kind):
    out = tmp_path / "s.csv"
    with bounded(10):
        assert main(["schedule", fits[0], _special(tmp_path, kind), "--out", str(out)]) == 2
    one_error(capsys)
    assert not out.exists()


def test_schedule_of_one_angle_two_angles_and_a_symlink_is_fine(tmp_path, fits, capsys):
    link = tmp_path / "link.json"
    link.symlink_to(fits[1])
    for args in ([fits[1]], fits[:2], [fits[0], str(link), fits[2]]):
        out = tmp_path / f"s{len(args)}_{len(list(tmp_path.iterdir()))}.json"
        assert main(["schedule", *args, "--out", str(out)]) == 0
        assert capsys.readouterr().err == ""
        assert json.loads(out.read_text())["schema_version"] == 1


def test_schedule_of_64_angles_across_the_range(tmp_path, capsys):
    """As many angles as a protocol holds, 0 to 150 deg: a finite table, one row per 0.5 deg."""
    paths = [
        str(write(tmp_path, f"f{i}.json", angle_fit(a, 0.9 - 0.004 * a)))
        for i, a in enumerate(np.linspace(0, 150, 64))
    ]
    out = tmp_path / "s.csv"
    with bounded(60):
        assert main(["schedule", *paths, "--out", str(out), "--step-deg", "0.5"]) == 0
    rows = list(csv.DictReader(io.StringIO(out.read_text())))
    assert len(rows) == len({r["angle_deg"] for r in rows}) >= 301
    assert all(math.isfinite(float(r["alpha_hi95"])) for r in rows)


def test_a_schedule_of_10000_angles_is_a_finite_table_in_bounded_time():
    """10 000 points over 718 deg (0.072 deg apart), 0.1 % errors about a smooth curve."""
    rng = np.random.default_rng(5)
    angles = np.linspace(-359, 359, 10_000)
    truth = np.exp(0.3 * np.sin(np.radians(angles)))
    noisy = truth * (1 + 1e-3 * rng.standard_normal(angles.size))
    pts = [
        SchedulePoint(float(a), float(v), 1e-3 * float(t))
        for a, v, t in zip(angles, noisy, truth, strict=True)
    ]
    with bounded(30):
        table = schedule_csv(build_schedule(pts), step_deg=0.1)
    rows = list(csv.DictReader(io.StringIO(table)))
    assert len(rows) == len({r["angle_deg"] for r in rows}) >= 7181
    assert all(math.isfinite(float(r["alpha_hi95"])) and float(r["alpha"]) > 0 for r in rows)


@pytest.mark.parametrize(
    "step, code",
    [("0", 2), ("-1", 2), ("nan", 2), ("inf", 2), ("1e-9", 2), ("1e9", 2), ("abc", 2),
     ("0x10", 2), ("1_0", 2), ("", 2), ("0.01", 0), ("90", 0), (" 2", 0)],
)  # fmt: skip
def test_schedule_step(tmp_path, fits, capsys, step, code):
    out = tmp_path / "s.csv"
    with bounded(30):
        assert main(["schedule", *fits, "--out", str(out), "--step-deg", step]) == code
    if code:
        one_error(capsys)
    assert out.exists() == (code == 0)


@pytest.mark.parametrize(
    "target", ["exists", "symlink", "dangling symlink", "missing folder", "txt", "none", "folder"]
)
def test_schedule_out(tmp_path, fits, capsys, target):
    where = tmp_path / "out"
    where.mkdir()
    (where / "keep.csv").write_text("keep")
    out = {
        "exists": where / "keep.csv",
        "symlink": where / "link.csv",
        "dangling symlink": where / "dangling.csv",
        "missing folder": where / "no" / "s.csv",
        "txt": where / "s.txt",
        "none": where / "s",
        "folder": where,
    }[target]
    if target == "symlink":
        out.symlink_to(where / "keep.csv")
    if target == "dangling symlink":
        out.symlink_to(where / "elsewhere.csv")
    before = listing(where)
    assert main(["schedule", *fits, "--out", str(out)]) == 2
    one_error(capsys)
    assert listing(where) == before and not (where / "elsewhere.csv").exists()


ANGLES = [
    ("[]", 2),
    ("[40, 40]", 2),
    ("[40, 40.0]", 2),
    ("[0.0, -0.0]", 2),
    ("[nan]", 2),
    ("[inf]", 2),
    ('["40"]', 2),
    ("[[40]]", 2),
    ("{a = 1}", 2),
    ("[151]", 2),
    ("[-1]", 2),
    ("[1e400]", 2),
    ("[99999999999999999999999]", 2),
    ("[90.0, 90.00001]", 2),
    (str([i * 0.15 for i in range(1000)]), 2),
    ("[80, 40, 60]", 0),
    ("[40]", 0),
]
RIGS = [
    ("geometry = 1", 2),
    ("geometry = ''", 2),
    ("geometry = 'drawn'", 2),
    ("geometry_seed = -1", 2),
    ("geometry_seed = 1.5", 2),
    ("geometry_seed = true", 2),
    ("geometry_seed = '3'", 2),
    ("geometry_seed = nan", 2),
    ("geometry_seed = 9223372036854775808", 2),
    ("geometry_seed = 3\ngeometry = 'reference'", 2),
    ("geometry_seed = 9223372036854775807", 0),
]
DESIGNS = [
    ("", 2),  # with angles_deg
    ("width = 0", 2),
    ("width = nan", 2),
    ("width = '1'", 2),
    ("alphas = [0, 1]", 2),
    ("allow_alpha_change = true\nalphas = []", 2),
    ("allow_alpha_change = true\nalphas = [1, 1.0]", 2),
    ("allow_alpha_change = true\nalphas = [6]", 2),
    ("allow_alpha_change = true\nalphas = [-0.0]", 0),
    ("target_alpha = 6", 2),
    ("candidates = 1", 2),
    ("coarse_count = 64\nmax_steps = 10", 2),
    ("foo = 1", 2),
]


def _protocol_case(tmp_path, text):
    path = write(tmp_path, "p.toml", text)
    return ["excitation", str(path), "--out", str(tmp_path / "x.csv")], tmp_path / "x.csv"


@pytest.mark.parametrize(
    "text, code",
    [("angles_deg = " + a + "\n" + protocol_text() + ELBOW_RIG, c) for a, c in ANGLES]
    + [("angles_deg = [40]\n" + protocol_text() + ELBOW_RIG + r + "\n", c) for r, c in RIGS]
    + [
        ("angles_deg = [40]\n" + protocol_text() + ELBOW_RIG + '\n[design]\ntarget = "lfp"\n'
         "width = 1e-3\n", 2)
    ]
    + [(protocol_text() + '\n[design]\ntarget = "lfp"\nwidth = 1e-3\n' + d + "\n", c)
       for d, c in DESIGNS[1:]],
    ids=[f"angles {a[:20]}" for a, _ in ANGLES] + [f"rig {r[:30]}" for r, _ in RIGS]
    + ["design with angles"] + [f"design {d[:30]}" for d, _ in DESIGNS[1:]],
)  # fmt: skip
def test_angle_and_design_protocols(tmp_path, capsys, text, code):
    argv, out = _protocol_case(tmp_path, text)
    with bounded(30):
        assert main(argv) == code
    if code:
        one_error(capsys)
    assert out.exists() == (code == 0)


def test_a_protocol_of_64_angles_plans_each_in_order():
    """The most angles a protocol holds (its excitation file is 1e6 samples: not written)."""
    from sysid_jms.excitation import build_sequence
    from sysid_jms.excitation.protocol import parse_protocol

    angles = [float(i * 2) for i in range(64)]
    protocol = parse_protocol(f"angles_deg = {angles[::-1]}\n" + protocol_text() + ELBOW_RIG)
    steps = build_sequence(protocol).steps
    assert [s.angle_deg for s in steps[::3]] == angles[::-1]


def _rows(text, change):
    lines = text.splitlines()
    return "\n".join([lines[0], *change(lines[1:])]) + "\n"


IMPORTS = [
    ("time back", lambda t: _rows(t, lambda r: [*r[:100], r[101], r[100], *r[102:]]), 2),
    ("time repeated", lambda t: _rows(t, lambda r: [*r[:100], r[99], *r[100:]]), 2),
    ("NaN run", lambda t: _rows(t, lambda r: [*r[:100], *[",".join(["nan"] * 5)] * 50, *r[150:]]),
     2),
    ("empty cells", lambda t: _rows(t, lambda r: [*r[:100], r[100].split(",")[0] + ",,,,",
                                                  *r[101:]]), 2),
    ("units in the names", lambda t: t.replace("time_s,", "time_s [s],", 1), 2),
    ("a units row", lambda t: _rows(t, lambda r: ["s,m/s,N,m,Hz", *r]), 2),
    ("no names", lambda t: _rows(t, lambda r: r).replace("time_s,command_mps", "a,b", 1), 2),
    ("semicolons", lambda t: t.replace(",", ";"), 2),
    ("decimal commas", lambda t: t.replace(",", ";").replace(".", ","), 2),
    ("tabs", lambda t: t.replace(",", "\t"), 2),
    ("a comment of 10 MB", lambda t: "#" + "x" * 10_000_000 + "\n" + t, 2),
    ("1025 columns", lambda t: _rows(t, lambda r: [x + "," * 1021 for x in r[:30]]).replace(
        "frequency_hz", "frequency_hz," + ",".join(f"e{i}" for i in range(1021)), 1), 2),
    ("a long row", lambda t: _rows(t, lambda r: [*r[:200], r[200] + ",1,2", *r[201:]]), 2),
    ("NUL bytes", lambda t: "\x00" * 1000, 2),
    ("header only", lambda t: t.splitlines()[0] + "\n", 2),
    ("two rows", lambda t: "\n".join(t.splitlines()[:3]) + "\n", 2),
    ("1e400", lambda t: _rows(t, lambda r: [*r[:100], "0.25,1e400,40,0,2", *r[101:]]), 2),
    ("hex", lambda t: _rows(t, lambda r: [*r[:100], "0x10,0,40,0,2", *r[101:]]), 2),
    ("a 3-period step", lambda t: _rows(t, lambda r: r[:30] + r[2000:]), 2),
    ("BOM, legit", lambda t: "\ufeff" + t, 0),
    ("blank lines first, legit", lambda t: "\n\r\n" + t, 0),
    ("BOM and a blank line, legit", lambda t: "\ufeff\n" + t, 0),
    ("CRLF, legit", lambda t: t.replace("\n", "\r\n"), 0),
    ("quoted, legit", lambda t: "\n".join('"' + r.replace(",", '","') + '"'
                                          for r in t.splitlines()) + "\n", 0),
    ("blanks around names, legit", lambda t: t.replace("time_s,", " time_s ,", 1), 0),
    ("trailing commas, legit", lambda t: _rows(t, lambda r: [x + "," for x in r]), 0),
]  # fmt: skip


@pytest.mark.parametrize("change, code", [c[1:] for c in IMPORTS], ids=[c[0] for c in IMPORTS])
def test_import_edge_cases(tmp_path, capsys, change, code):
    src = recording(tmp_path, change(SAMPLE))
    out = tmp_path / "a.h5"
    with bounded(30):
        assert main(["import", str(src), "--alpha", "0", "--out", str(out)]) == code
    if code:
        one_error(capsys)
    assert out.exists() == (code == 0)


def test_import_does_not_touch_an_existing_archive(tmp_path, capsys):
    src = recording(tmp_path, SAMPLE)
    out = tmp_path / "a.h5"
    out.write_bytes(b"recorded")
    assert main(["import", str(src), "--alpha", "0", "--out", str(out)]) == 2
    one_error(capsys)
    assert out.read_bytes() == b"recorded"


def _sample_columns():
    rows = [r.split(",") for r in SAMPLE.splitlines()]
    return {name: np.array([float(r[i]) for r in rows[1:]]) for i, name in enumerate(rows[0])}


@pytest.mark.parametrize(
    "change, needle",
    [
        (lambda c: {**c, "tension_n": c["tension_n"] + 1j}, "tension_n holds complex numbers"),
        (lambda c: {**c, "time_s": "abc"}, "time_s holds text"),
        (lambda c: {"rec": c}, "found 'rec'"),
        (lambda c: {f"v{i}": np.zeros(1) for i in range(3000)}, "and 2992 more"),
        (lambda c: {**c, "time_s": np.zeros(0)}, "time_s is empty"),
    ],
    ids=["complex", "text", "a struct", "3000 variables", "empty time"],
)
def test_defect_mat_variables_that_are_there_but_unusable_are_named(
    tmp_path, capsys, change, needle
):
    """Before: a complex or text tension_n/time_s was 'missing', a struct's file 'found none',
    3000 variables were all listed in the line, and an empty time_s had 'a header'."""
    import scipy.io

    src = tmp_path / "r.mat"
    scipy.io.savemat(src, change(_sample_columns()))
    out = tmp_path / "a.h5"
    assert main(["import", str(src), "--alpha", "0", "--out", str(out)]) == 2
    assert needle in one_error(capsys)
    assert not out.exists()


@pytest.mark.parametrize(
    "angles, name, doc",
    [([40.0], "FIT_40deg.json", angle_fit(41.0)), (None, "FIT.json", angle_fit(40.0))],
    ids=["FIT_40deg.json at 41 deg", "FIT.json at an angle"],
)
def test_defect_a_resumed_run_checks_the_fit_files_it_keeps(
    tmp_path, monkeypatch, angles, name, doc
):
    """Before: a resumed run took any FIT_40deg.json in its folder for the fit at 40 deg (a
    fit at 41 deg, or a FIT.json at an angle in a run of one operating point) and built
    the schedule and report from it. Now one line says which file, and nothing is written."""
    import sysid_jms.batch.pipeline as pipeline
    from sysid_jms.exceptions import InputFileError
    from sysid_jms.fit import FitSettings

    monkeypatch.setattr(pipeline, "_run_angles", lambda archives: angles)
    write(tmp_path, "frf.csv", "kept")
    write(tmp_path, name, doc)
    before = listing(tmp_path)
    with bounded(30), pytest.raises(InputFileError, match="remove it to fit again"):
        pipeline._results([], tmp_path, FitSettings(), lambda _: None)
    assert listing(tmp_path) == before


def test_defect_design_refuses_a_protocol_across_angles(tmp_path, capsys):
    """Before: `design FIT.json --protocol <angles protocol>` proposed a step, silently
    ignoring the angles (a design is of one operating point, as [design] is)."""
    path = write(tmp_path, "p.toml", "angles_deg = [40, 80]\n" + protocol_text() + ELBOW_RIG)
    example = str(ROOT / "reports" / "example_FIT.json")
    with bounded(60):
        assert main(["design", example, "--protocol", str(path)]) == 2
    assert "across 2 angle(s)" in one_error(capsys)
