"""The report as a user sees it: verdict box, figures and tables in a browser and on PDF pages.

The HTML is opened in headless Chromium (tests/browser.py; Debian's package,
``.ci/run`` installs it when missing), with a script that measures the laid-out
page: the verdict box at the top, every figure loaded and shown, nothing wider
than the window, no two pieces of text on top of each other. The main job's
report is laid out so in tests/test_batch_run.py (one report with real figures
for both); here the check is shown to fail where it should. The PDF is the same
HTML printed by WeasyPrint: every page A4, every table within the page's content
box, headers repeated where a table spans pages.
"""

from __future__ import annotations

import dataclasses
import json
import math
import shutil
from pathlib import Path

import numpy as np
import pytest
from browser import CHROMIUM, layout
from helpers import empty_report_figures
from oracles import direct_solve

from sysid_jms.exceptions import InputFileError
from sysid_jms.fit import FitResult
from sysid_jms.model import ideal_alpha
from sysid_jms.model.bandwidth import control_metrics
from sysid_jms.report import write_report
from sysid_jms.report.document import build_document

ROOT = Path(__file__).resolve().parents[1]
EXAMPLE = ROOT / "reports" / "example_FIT.json"


@pytest.fixture(scope="module")
def example():
    return FitResult.read_json(EXAMPLE)


@pytest.mark.skipif(CHROMIUM is None, reason="no chromium (.ci/run installs it)")
def test_the_layout_check_catches_overlap_and_overflow(tmp_path):
    """The check can fail: a page built to break each rule is caught on each."""
    page = (
        "<html><body><h1>t</h1><p style='position:absolute;top:0'>on top</p>"
        "<table style='width:3000px'><tr><td>wide</td></tr></table></body></html>"
    )
    problems = layout(page, tmp_path)["problems"]
    assert any(p.startswith("overlap: H1") for p in problems)
    assert any("scrolls sideways" in p for p in problems)
    assert "no verdict box at the top" in problems


def test_the_pdf_is_the_html_on_a4_pages_with_every_table_inside(tmp_path, monkeypatch):
    weasyprint = pytest.importorskip("weasyprint")
    pdfium = pytest.importorskip("pypdfium2")
    empty_report_figures(monkeypatch)
    laid_out = []  # the document WeasyPrint laid out and wrote
    write_pdf = weasyprint.document.Document.write_pdf

    def spy(self, *args, **kw):
        laid_out.append(self)
        return write_pdf(self, *args, **kw)

    monkeypatch.setattr(weasyprint.document.Document, "write_pdf", spy)
    out = write_report([EXAMPLE], tmp_path / "r.pdf")
    assert out.read_bytes().startswith(b"%PDF")
    pdf = pdfium.PdfDocument(out)
    assert len(pdf) >= 5
    for i in range(len(pdf)):
        page = pdf[i]
        assert page.get_size() == pytest.approx((595.28, 841.89), abs=0.5)  # A4, every page
        # nothing printed in the side margins (12 mm): nothing runs off the page
        img = np.asarray(page.render(scale=0.5).to_pil().convert("L"))
        margin = round(12 / 25.4 * 72 * 0.5) - 2
        assert img[:, :margin].min() > 250 and img[:, -margin:].min() > 250, f"page {i + 1}"
    # every table inside the page's content box; a table that spans pages repeats its header
    (doc,) = laid_out
    pages_of: dict[int, int] = {}
    for p in doc.pages:
        html_box = p._page_box.children[0]
        right = html_box.content_box_x() + html_box.width
        for box in _boxes(p._page_box):
            if type(box).__name__ == "TableBox":
                assert box.position_x + box.margin_width() <= right + 0.5
                groups = [c for c in box.children if type(c).__name__ == "TableRowGroupBox"]
                assert any(g.is_header for g in groups)  # its header row, on every page
                pages_of[id(box.element)] = pages_of.get(id(box.element), 0) + 1
    assert len(pages_of) >= 6 and max(pages_of.values()) >= 2  # one spans pages


def _boxes(root):
    stack = [root]
    while stack:
        box = stack.pop()
        yield box
        stack.extend(getattr(box, "children", []))


def test_the_verdict_box_says_what_was_run_and_which_gain_to_set(example):
    blocks = build_document([("example", example)])
    box = next(b for b in blocks if b.kind == "box")
    text = " ".join(box.lines)
    gain = example.ideal_gain.value
    assert box.tone == "ok" and text.startswith("Verdict: ok.")
    assert (
        "simulated rig (specimen elbow_mech, seed 1): elbow_fe_decoupled_example (alpha = 1.5, "
        "2026-12-13" in text
    )
    assert f"set alpha = {gain:.4g}" in text
    assert f"alpha = 1.5, {1.5 / gain:.2g}x the ideal" in text
    assert "alpha = 0 (dedicated control)" in text
    assert "Dial in the exact value" in text and "eq. 23" in text


def test_several_fits_get_titled_sections_and_a_comparison(example):
    blocks = build_document([("", example), ("", example)])
    headings = [b.text for b in blocks if b.kind == "heading"]
    assert headings[:2] == ["sysid_jms identification report", "Comparison of the fits"]
    assert "Fit: fit 1" in headings and "Fit: fit 2" in headings and all(headings)
    table = next(b for b in blocks if b.kind == "table" and b.text.startswith("The fits side"))
    assert table.header == ["", "fit 1", "fit 2"]
    assert table.rows[0] == ["verdict", "ok", "ok"]


def test_a_report_name_that_is_neither_html_nor_pdf_is_refused(tmp_path):
    with pytest.raises(InputFileError, match="must end in .html or .pdf"):
        write_report([EXAMPLE], tmp_path / "r.txt")
    assert list(tmp_path.iterdir()) == []


def test_bandwidth_and_coupling_match_an_independent_2x2_solve(example):
    """The -3 dB band edge and the 1 Hz coupling, found on the oracle's responses."""
    p = example.values
    f = np.geomspace(1.0, 200.0, 4000)
    for alpha in (0.0, 1.5, ideal_alpha(p)["exact"]):
        h = direct_solve(p, np.concatenate([[1e-4], f]), alpha)
        applied = np.abs(2j * np.pi * np.concatenate([[1e-4], f]) * h["applied"])
        dev = 20 * np.log10(applied[1:] / applied[0])
        outside = np.flatnonzero(np.abs(dev) > 3.0)
        want = math.inf if outside.size == 0 else f[outside[0]]
        got = control_metrics(p, alpha)
        if math.isinf(want):
            assert math.isinf(got.bandwidth_hz)
        else:
            assert got.bandwidth_hz == pytest.approx(want, rel=5e-3), alpha
        x1 = direct_solve(p, [1.0], alpha)["position"][0]
        assert got.coupling_1hz == pytest.approx(abs(2j * np.pi * x1), rel=1e-6)
        assert got.max_deviation_db == pytest.approx(np.max(np.abs(dev[f <= 40])), abs=0.05)


def _doc() -> dict:
    return json.loads(EXAMPLE.read_text(encoding="utf-8"))


@pytest.mark.parametrize(
    ("change", "needle"),
    [
        (lambda d: d["correlation"]["names"].__setitem__(-1, "zzz"), "correlation/names"),
        (lambda d: d["correlation"]["names"].__setitem__(0, "k_ant"), "correlation/names"),
        (lambda d: d["derived"]["ideal_alpha"]["exact"].update(value=0.0), "must be > 0"),
        (lambda d: d["derived"]["ideal_alpha"]["exact"].update(value=-0.7), "must be > 0"),
        (lambda d: d["derived"].__setitem__("alpha=1_5", d["derived"].pop("alpha=1.5")), "alpha="),
        (lambda d: d["parameters"]["k_ag"].update(unit="lbf/in"), "parameters/k_ag/unit"),
        (lambda d: d["statistics"]["whiteness"][0].update(p_value=2.0), "p-value"),
    ],
)
def test_forged_fit_json_files_that_once_crashed_the_report_give_one_line(change, needle):
    """Red team (review of 2026-12-17): each made `report` print a traceback."""
    from sysid_jms.exceptions import FitError

    doc = _doc()
    change(doc)
    with pytest.raises(FitError, match="not a valid FIT.json") as info:
        FitResult.from_dict(doc)
    assert needle in str(info.value) and "\n" not in str(info.value)


def test_no_model_band_where_a_parameter_is_undetermined_or_the_sensitivity_unknown():
    from sysid_jms.report.bands import model_band

    doc = _doc()
    fit = FitResult.from_dict(doc)
    ds = fit.datasets[0]
    assert model_band(fit, ds, ds.points.frequency_hz) is not None
    doc["parameters"]["c_ant"].update(determined=False, at_bound=True, ci95=[None, None])
    assert model_band(FitResult.from_dict(doc), ds, ds.points.frequency_hz) is None
    old = _doc()
    del old["identifiability"]["consider"]  # written before the sensitivity was recorded
    blocks = build_document([("old", FitResult.from_dict(old))])
    captions = [
        b.text
        for b in blocks
        if b.kind == "figure" and b.text.endswith("relative uncertainty sigma/|H| below.")
    ]
    assert captions and all("no model band" in c for c in captions)


def _oracle_covariance(doc: dict) -> tuple[list[str], list[str], np.ndarray]:
    """The joint covariance built from the file's numbers: free names, fixed names, matrix."""
    names = doc["correlation"]["names"]
    se = np.array([doc["parameters"][n]["stderr"] for n in names])
    corr = np.array(doc["correlation"]["matrix"], dtype=float)
    fixed = ["k_lc", "c_lc"]
    var = np.array([doc["parameters"][n]["stderr"] ** 2 for n in fixed])
    sens = np.array([[doc["identifiability"]["consider"][c][n] for c in fixed] for n in names])
    cov = np.zeros((len(names) + 2,) * 2)
    cov[: len(names), : len(names)] = corr * np.outer(se, se)
    cov[: len(names), len(names) :] = sens * var
    cov[len(names) :, : len(names)] = (sens * var).T
    cov[len(names) :, len(names) :] = np.diag(var)
    return names, fixed, cov


def test_control_metric_intervals_match_a_linear_propagation_on_the_oracle():
    """The bandwidth table's 95 % intervals against the delta method on an independent solve.

    The oracle: the dedicated bandwidth (the -3 dB crossing, found by brentq on
    the 2x2 solve's response) and the 1 Hz coupling at alpha = 1.5, their
    central-difference gradients, and the covariance built here. With 200
    draws the sampled half-width has a relative standard error of about 7 %;
    the 25 % tolerance leaves a false failure far out in the tail (the draws
    are seeded) and catches a covariance without its cross terms (several
    times too wide) or a half-width taken as one sigma (0.51 of the truth).
    The load cell's tolerances are narrowed to 2 % here, where the model is
    linear in them: at the file's +-20 % the coupling is curved in k_lc (its
    change at -2 and +2 sigma is +2.4e-4 and -1.0e-4), and the draws give an
    interval 1.6 times the linear one, which is the point of drawing.
    """
    import scipy.optimize

    from sysid_jms.report.bands import metric_intervals

    doc = _doc()
    for name in ("k_lc", "c_lc"):
        q = doc["parameters"][name]
        q.update(stderr=0.02 * q["value"], tolerance_rel=0.02)
        q["ci95"] = [q["value"] * (1 - 0.02 * 1.959963984540054), q["value"] * (1 + 0.02 * 1.96)]
    example = FitResult.from_dict(doc)
    names, fixed, cov = _oracle_covariance(doc)
    p = example.values

    def bandwidth(q):
        k0 = abs(2j * np.pi * 1e-4 * direct_solve(q, [1e-4], 0.0)["applied"][0])

        def excess(f):
            h = direct_solve(q, [f], 0.0)["applied"][0]
            return abs(20 * np.log10(abs(2j * np.pi * f * h) / k0)) - 3.0

        grid = np.geomspace(1.0, 200.0, 400)
        i = next(i for i, f in enumerate(grid) if excess(f) > 0)
        return scipy.optimize.brentq(excess, grid[i - 1], grid[i], xtol=1e-10)

    def coupling(q):
        return abs(2j * np.pi * direct_solve(q, [1.0], 1.5)["position"][0])

    intervals = metric_intervals(example, [0.0, 1.5])
    got = {
        "bandwidth": intervals[0].bandwidth_hz,
        "coupling": intervals[1].coupling_1hz,
    }
    for key, metric in (("bandwidth", bandwidth), ("coupling", coupling)):
        grad = []
        for n in names + fixed:
            x = getattr(p, n)
            h = 1e-4 * abs(x)
            grad.append(
                (metric(p.replace(**{n: x + h})) - metric(p.replace(**{n: x - h}))) / (2 * h)
            )
        g = np.array(grad)
        want = 1.959963984540054 * math.sqrt(g @ cov @ g)
        low, high = got[key]
        assert low < metric(p) < high, key
        assert (high - low) / 2 == pytest.approx(want, rel=0.25), key


def test_the_bandwidth_table_gives_intervals_only_where_the_fit_bounds_the_parameters(example):
    from sysid_jms.report.tables import bandwidth_rows

    rows, note = bandwidth_rows(example)
    assert "95 % intervals" in note and all("[" in row[3] for row in rows if row[3] != "> 200")
    doc = _doc()
    doc["parameters"]["c_ant"].update(at_bound=True)
    rows, note = bandwidth_rows(FitResult.from_dict(doc))
    assert note.startswith("No intervals") and not any("[" in cell for row in rows for cell in row)


def test_the_band_is_the_joint_propagation_of_the_covariance(example):
    """Oracle: an independent 2x2 solve's log-magnitude gradient and the covariance built here.

    Free block from the correlation and stderrs; fixed k_lc and c_lc with
    their variance and cross-covariance ``S V`` from the recorded sensitivity.
    Without the cross term the band near the data is several times too wide
    (the review's refits at k_lc +-20 %), which this catches.
    """
    from sysid_jms.report.bands import model_band

    names, fixed, cov = _oracle_covariance(_doc())
    p = example.values
    ds = next(d for d in example.datasets if d.output == "tension" and d.alpha == 1.5)
    f = ds.points.frequency_hz
    grads = []
    for n in names + fixed:
        x = getattr(p, n)
        h = 1e-5 * abs(x)
        up = np.log(np.abs(direct_solve(p.replace(**{n: x + h}), f, 1.5)["tension"]))
        down = np.log(np.abs(direct_solve(p.replace(**{n: x - h}), f, 1.5)["tension"]))
        grads.append((up - down) / (2 * h))
    g = np.array(grads)
    want = 1.959963984540054 * np.sqrt(np.einsum("if,ij,jf->f", g, cov, g))
    band = model_band(example, ds, f)
    got = np.log(band.high / band.low) / 2
    assert got == pytest.approx(want, rel=0.02)


def test_a_schema_1_fit_says_no_goodness_of_fit_test_was_run():
    from sysid_jms.report.verdict import verdict_lines

    v1 = FitResult.read_json(ROOT / "tests" / "data" / "fit_v1.json")
    head = verdict_lines(v1)[0]
    assert head.startswith("Verdict: ok as far as it was checked") and "no goodness-of-fit" in head


def test_archives_are_found_beside_the_fit_and_capping_is_unknown_when_not_recorded(
    example, tmp_path, monkeypatch
):
    from sysid_jms.report.measurement import amplitude_rows, read_archives

    (tmp_path / "run" / "data").mkdir(parents=True)
    for item in example.provenance["inputs"]:
        shutil.copy(ROOT / item["path"], tmp_path / "run" / item["path"])
    (tmp_path / "elsewhere").mkdir()
    monkeypatch.chdir(tmp_path / "elsewhere")
    archives, missing = read_archives(example, folder=tmp_path / "run")
    assert missing == [] and len(archives) == 2
    rows = amplitude_rows(archives)
    assert {r[5] for r in rows} == {"no", "CAPPED"}
    # the achieved command amplitude is what was recorded: the planned one, within 0.1 %
    assert all(abs(float(r[4]) / float(r[3]) - 1) < 1e-3 for r in rows)
    _, gone = read_archives(example)  # from elsewhere, without the folder: not found
    assert len(gone) == 2 and all(line.endswith("not found") for line in gone)
    imported = dataclasses.replace(
        example,
        provenance={
            **example.provenance,
            "inputs": [{**i, "imported": True} for i in example.provenance["inputs"]],
        },
    )
    archives, _ = read_archives(imported, folder=tmp_path / "run")
    assert {r[5] for r in amplitude_rows(archives)} == {"unknown"}
