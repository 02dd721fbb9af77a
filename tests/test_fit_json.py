"""FIT.json read back strictly (report, model --params), and written without overwriting anything.

Every bad FIT.json gives one ``error:`` line naming the file, the key path and
what was expected, exit code 2, and no report; FIFOs, devices and oversized
files are refused before a byte is read; writes go through ``_files`` (a
planted symlink, an existing file, a read-only folder or a full disk: one line,
nothing overwritten, nothing left behind).
"""

from __future__ import annotations

import copy
import errno
import json
import os
import threading
from dataclasses import replace
from pathlib import Path

import pytest
from helpers import empty_report_figures

import sysid_jms._files as files
import sysid_jms.report.render as render
from sysid_jms.archive import MAX_STEPS
from sysid_jms.cli import main
from sysid_jms.exceptions import FitError, InputFileError, ParameterError
from sysid_jms.fit import FitResult
from sysid_jms.fit._schema import MAX_POINTS, READABLE_VERSIONS, SCHEMA_VERSION, check_fit_json
from sysid_jms.model import load_parameters
from sysid_jms.model.parameters import _FIT_FORMAT, _FIT_VERSIONS
from sysid_jms.report import write_report

ROOT = Path(__file__).resolve().parents[1]
EXAMPLE_PATH = ROOT / "reports" / "example_FIT.json"
EXAMPLE = json.loads(EXAMPLE_PATH.read_text(encoding="utf-8"))
#: The example with one dataset: quicker to report where only the files around it are tested.
ONE = {**copy.deepcopy(EXAMPLE), "datasets": copy.deepcopy(EXAMPLE["datasets"][:1])}


def _keys(path: str) -> list:
    return [int(k) if k.isdigit() else k for k in path.split("/")]


def changed(path: str, value=None, *, delete: bool = False) -> dict:
    """The example with the value at a key path replaced (or the key deleted)."""
    doc = copy.deepcopy(EXAMPLE)
    *parents, last = _keys(path)
    node = doc
    for key in parents:
        node = node[key]
    if delete:
        del node[last]
    else:
        node[last] = value
    return doc


def dump(tmp_path: Path, doc, name: str = "FIT.json") -> Path:
    path = tmp_path / name
    path.write_text(json.dumps(doc, allow_nan=True), encoding="utf-8")
    return path


def one_error_line(capsys) -> str:
    err = capsys.readouterr().err
    lines = err.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("error: "), err
    assert "Traceback" not in err
    return lines[0]


def within(seconds: float, fn, *args):
    """Run fn(*args) in a thread; fail (instead of hanging) if it takes longer than ``seconds``."""
    result: dict = {}

    def target():
        try:
            result["value"] = fn(*args)
        except BaseException as exc:  # noqa: BLE001 - re-raised below
            result["error"] = exc

    thread = threading.Thread(target=target, daemon=True)
    thread.start()
    thread.join(seconds)
    assert not thread.is_alive(), f"still running after {seconds} s: it hangs"
    if "error" in result:
        raise result["error"]
    return result["value"]


@pytest.fixture
def no_png(monkeypatch):
    """Skip rasterising figures (seconds each) where only the files around them are tested."""
    monkeypatch.setattr(render, "_png", lambda fig: "")


@pytest.fixture(scope="module")
def one_blocks():
    """The report's blocks of ONE, built once (the slow part of a report, seconds)."""
    return render.build_document([("FIT", FitResult.from_dict(copy.deepcopy(ONE)))])


@pytest.fixture
def built_once(monkeypatch, no_png, one_blocks):
    """Reports of ONE write the blocks built once: for tests of the files around a report."""
    monkeypatch.setattr(render, "build_document", lambda fits, **kwargs: one_blocks)


# --- version 1 reads, as it is ------------------------------------------------------------


def test_example_fit_json_reads_and_round_trips():
    fit = FitResult.read_json(EXAMPLE_PATH)
    assert fit.to_dict() == EXAMPLE
    assert fit.values.k_ag == EXAMPLE["parameters"]["k_ag"]["value"]
    assert len(fit.datasets) == 4
    assert FitResult.from_dict(EXAMPLE).to_dict() == EXAMPLE
    assert EXAMPLE["schema_version"] == SCHEMA_VERSION and SCHEMA_VERSION in READABLE_VERSIONS


def test_model_knows_the_same_fit_json_format_and_versions():
    assert _FIT_FORMAT == EXAMPLE["format"] and _FIT_VERSIONS == READABLE_VERSIONS


def test_model_params_reads_the_example_fit_json(capsys):
    assert main(["model", "--params", str(EXAMPLE_PATH), "--json"]) == 0
    out = json.loads(capsys.readouterr().out)
    assert out["parameters"]["k_ag"] == EXAMPLE["parameters"]["k_ag"]["value"]
    assert load_parameters(EXAMPLE_PATH).tau == EXAMPLE["parameters"]["tau"]["value"]


def test_unknown_keys_are_ignored_and_optional_parts_may_be_absent(tmp_path):
    doc = copy.deepcopy(EXAMPLE)
    doc["added_later"] = {"anything": [1, "x"]}
    doc["parameters"]["k_ag"]["note"] = "hand-made"
    del doc["derived"], doc["provenance"], doc["parameters"]["c_lc"]
    fit = FitResult.read_json(dump(tmp_path, doc))
    assert fit.derived.alphas == () and fit.derived.ideal_alpha is None and fit.provenance == {}
    assert "c_lc" not in fit.parameters and fit.to_dict()["derived"] == {}
    assert "added_later" not in fit.to_dict()  # read, and ignored
    assert fit.values.c_lc == 0.0


# --- wrong types where the report reads: one line naming file, key path, expectation ---------

WRONG = [
    ("parameters", [], "parameters: expected an object, got a list"),
    ("parameters/k_ag", 5, "parameters/k_ag: expected an object, got 5"),
    ("parameters/k_ag/value", "abc", "parameters/k_ag/value: expected a finite number in N/m"),
    ("parameters/k_ag/value", -1.0, "parameters/k_ag/value: must be > 0 N/m, got -1.0"),
    ("parameters/m_el/nominal", "5.68", "parameters/m_el/nominal: expected a finite number"),
    (
        "parameters/k_ag/stderr",
        "x",
        "parameters/k_ag/stderr: expected a finite number >= 0 or null",
    ),
    ("parameters/k_ag/vary", "yes", "parameters/k_ag/vary: expected true or false"),
    ("parameters/k_ag/vary", 1, "parameters/k_ag/vary: expected true or false, got 1"),
    ("parameters/k_ag/ci95", [1.0], "parameters/k_ag/ci95: expected a list of 2 item(s)"),
    ("parameters/k_ag/ci95/1", "hi", "parameters/k_ag/ci95/1: expected a finite number or null"),
    ("parameters/k_ag/ci95_profile", {}, "parameters/k_ag/ci95_profile: expected a list of 2"),
    ("parameters/k_ag/determined", "no", "parameters/k_ag/determined: expected true or false"),
    ("parameters/k_zz", {"value": 1.0}, "parameters/k_zz: unknown parameter"),
    ("correlation/matrix/0/0", "r", "correlation/matrix/0/0: expected a finite number or null"),
    ("identifiability/advice", "fix it", "identifiability/advice: expected a list"),
    ("identifiability/combinations", [None], "identifiability/combinations/0: expected an object"),
    ("statistics", None, "statistics: expected an object, got null"),
    ("statistics/chi2", "big", "statistics/chi2: expected a finite number >= 0"),
    ("statistics/n_points", 1.5, "n_points: expected an integer from 0 to 2**53, got 1.5"),
    ("statistics/n_free", True, "n_free: expected an integer from 0 to 2**53, got true"),
    ("datasets", {}, "datasets: expected a list"),
    ("datasets", [], "datasets: expected at least one dataset"),
    ("datasets/0", "x", "datasets/0: expected an object"),
    ("datasets/0/dataset", 7, "datasets/0/dataset: expected a string"),
    ("datasets/0/alpha", "1.5", "datasets/0/alpha: expected a finite number >= 0"),
    ("datasets/0/output", "torque", "datasets/0/output: expected one of tension, position"),
    ("datasets/0/unit", "kg", "datasets/0/unit: expected 'N s/m' (the unit of tension)"),
    ("datasets/0/redchi", None, "datasets/0/redchi: expected a finite number >= 0, got null"),
    ("datasets/0/points", [], "datasets/0/points: expected an object"),
    ("datasets/0/points/frequency_hz", [], "datasets/0/points/frequency_hz: expected at least"),
    ("datasets/0/points/frequency_hz/3", -1.0, "frequency_hz/3: expected a finite number > 0"),
    ("datasets/0/points/re", [1.0], "datasets/0/points/re: expected a list of 16 item(s)"),
    ("datasets/1/points/im/2", "0", "datasets/1/points/im/2: expected a finite number"),
    ("datasets/0/points/sigma/0", None, "sigma/0: expected a number > 0 (the point is fitted)"),
    ("datasets/0/points/sigma/1", -2.0, "sigma/1: expected a finite number >= 0 or null"),
    ("datasets/0/points/snr_db/0", [], "snr_db/0: expected a finite number or null"),
    ("datasets/0/points/n_used/0", 2**63, "n_used/0: expected an integer from 0 to 2**53"),
    ("datasets/0/points/step/0", -1, "step/0: expected an integer from 0 to 2**53, got -1"),
    ("datasets/0/points/flags/2", "clipped", "flags/2: expected a list"),
    ("datasets/0/points/flags/2", [3], "flags/2/0: expected a string"),
    ("datasets/0/points/used/0", 1, "used/0: expected true or false"),
    ("datasets/3/points/model_im", None, "datasets/3/points/model_im: expected a list of 16"),
    ("derived", [], "derived: expected an object"),
    ("derived/ideal_alpha/exact/value", "x", "derived/ideal_alpha/exact/value: expected a finite"),
    ("derived/ideal_alpha/exact/stderr", -1.0, "ideal_alpha/exact/stderr: expected a finite"),
    ("derived/alpha=1.5/poles/0/frequency_hz", 3.0, "alpha=1.5/poles/0/frequency_hz: expected an"),
    ("derived/alpha=0/zeros/tension", {}, "derived/alpha=0/zeros/tension: expected a list"),
    ("provenance", "x", "provenance: expected an object"),
    ("provenance/inputs", {"path": "x"}, "provenance/inputs: expected a list"),
    ("provenance/inputs/0", "x.h5", "provenance/inputs/0: expected an object"),
    ("provenance/inputs/1/protocol_text", 5, "inputs/1/protocol_text: expected a string"),
    ("provenance/settings", "free", "provenance/settings: expected an object"),
    ("provenance/settings/fixed", {"x": "y" * 5000}, "provenance/settings: expected settings"),
    ("datasets/0/dataset", "d" * 5000, "datasets/0/dataset: expected a string of at most 1000"),
    ("datasets/0/points/flags/0", ["x"] * 17, "flags/0: expected a list of at most 16 items"),
    ("identifiability/advice", ["a" * 5000], "advice/0: expected a string of at most 4096"),
    ("provenance/inputs/0/protocol_text", "#" * (2**20 + 1), "at most 1048576 characters"),
]


@pytest.mark.parametrize(("path", "value", "needle"), WRONG, ids=[w[0] for w in WRONG])
def test_wrong_type_gives_one_line_and_no_report(capsys, tmp_path, path, value, needle):
    fit_json = dump(tmp_path, changed(path, value))
    out = tmp_path / "r.html"
    assert main(["report", str(fit_json), "--out", str(out)]) == 2
    line = one_error_line(capsys)
    assert f"FIT.json {str(fit_json)!r}: " in line and needle in line, line
    assert len(line) < 400
    assert not out.exists()
    with pytest.raises(FitError, match="not a valid FIT.json"):
        FitResult.from_dict(changed(path, value))


MISSING = [
    ("format", "format: expected 'sysid_jms.fit' (not a sysid_jms FIT.json), got none"),
    ("schema_version", "the top level: misses the key 'schema_version'"),
    ("parameters", "the top level: misses the key 'parameters'"),
    ("statistics", "the top level: misses the key 'statistics'"),
    ("datasets", "the top level: misses the key 'datasets'"),
    ("correlation", "the top level: misses the key 'correlation'"),
    ("identifiability", "the top level: misses the key 'identifiability'"),
    ("parameters/k_ag", "parameters: misses the key 'k_ag'"),
    ("parameters/k_ag/value", "parameters/k_ag: misses the key 'value'"),
    ("parameters/k_ag/nominal", "parameters/k_ag: misses the key 'nominal'"),
    ("parameters/tau/vary", "parameters/tau: misses the key 'vary'"),
    ("statistics/chi2", "statistics: misses the key 'chi2'"),
    ("datasets/0/points", "datasets/0: misses the key 'points'"),
    ("datasets/2/points/used", "datasets/2/points: misses the key 'used'"),
    ("derived/ideal_alpha/exact", "derived/ideal_alpha: misses the key 'exact'"),
    ("identifiability/combinations", None),  # optional: reads
    ("provenance/inputs/0/path", "provenance/inputs/0: misses the key 'path'"),
]


@pytest.mark.parametrize(("path", "needle"), MISSING, ids=[m[0] for m in MISSING])
def test_missing_key(capsys, tmp_path, path, needle):
    fit_json = dump(tmp_path, changed(path, delete=True))
    if needle is None:
        assert FitResult.read_json(fit_json).identifiability.combinations == ()
        return
    assert main(["report", str(fit_json), "--out", str(tmp_path / "r.html")]) == 2
    line = one_error_line(capsys)
    assert str(fit_json) in line and needle in line, line


@pytest.mark.parametrize(
    ("version", "needle"),
    [
        (4, "schema_version 4 is newer than this sysid_jms reads (1, 2, 3); update sysid_jms"),
        (0, "schema_version: expected one of 1, 2, 3, got 0"),
        ("1", "schema_version: expected one of 1, 2, 3, got the string '1'"),
        (True, "schema_version: expected one of 1, 2, 3, got true"),
        (1.5, "schema_version: expected one of 1, 2, 3, got 1.5"),
    ],
)
def test_wrong_schema_version(capsys, tmp_path, version, needle):
    fit_json = dump(tmp_path, changed("schema_version", version))
    assert main(["report", str(fit_json), "--out", str(tmp_path / "r.html")]) == 2
    assert needle in one_error_line(capsys)
    assert main(["model", "--params", str(fit_json)]) == 2
    assert needle.replace("schema_version", "FIT.json schema_version", 1) in one_error_line(capsys)


def test_not_a_fit_json(capsys, tmp_path):
    fit_json = dump(tmp_path, changed("format", "sysid_jms.frf"))
    assert main(["report", str(fit_json), "--out", str(tmp_path / "r.html")]) == 2
    assert "format: expected 'sysid_jms.fit'" in one_error_line(capsys)
    for doc in ([1, 2], "text", None):
        path = dump(tmp_path, doc, "x.json")
        assert main(["report", str(path), "--out", str(tmp_path / "r.html")]) == 2
        assert "the top level: expected an object" in one_error_line(capsys)


# --- the bytes themselves: not JSON, not UTF-8, NaN literals, too deep, too large -----------


@pytest.mark.parametrize(
    ("content", "needle"),
    [
        (b"", "invalid JSON: Expecting value: line 1 column 1"),
        (b'{"format": "sysid_jms.fit", ', "invalid JSON"),
        (b"\xff\xfe\x00garbage", "not UTF-8 text (byte 0)"),
        (b'{"format": NaN}', "NaN is not a JSON number"),
        (b'{"format": -Infinity}', "-Infinity is not a JSON number"),
        (b'{"x": 1e999}', "a number beyond the range of a float (such as 1e999)"),
        (b'{"x": ' + b"9" * 5000 + b"}", "an integer of 5000 digits is beyond the range"),
        (b"[" * 100_000 + b"]" * 100_000, "nested more than 64 deep"),
        (b'{"a": ' * 65 + b"1" + b"}" * 65, "nested more than 64 deep"),
    ],
    ids=[
        "empty",
        "truncated",
        "not-utf8",
        "nan",
        "-inf",
        "1e999",
        "5000-digits",
        "deep",
        "65-deep",
    ],
)
def test_bytes_that_are_not_strict_json(capsys, tmp_path, content, needle):
    path = tmp_path / "FIT.json"
    path.write_bytes(content)
    assert main(["report", str(path), "--out", str(tmp_path / "r.html")]) == 2
    line = one_error_line(capsys)
    assert f"cannot parse FIT.json {str(path)!r}: " in line and needle in line, line
    assert main(["model", "--params", str(path), "--json"]) == 2
    line = one_error_line(capsys)
    assert f"cannot parse params file {str(path)!r}: " in line and needle in line, line
    with pytest.raises(InputFileError):
        FitResult.read_json(path)


def test_nan_value_written_as_literal(capsys, tmp_path):
    fit_json = dump(tmp_path, changed("parameters/k_ag/value", float("nan")))
    assert "NaN" in fit_json.read_text()
    assert main(["report", str(fit_json), "--out", str(tmp_path / "r.html")]) == 2
    assert "NaN is not a JSON number" in one_error_line(capsys)


def test_fifo_device_and_folder_are_refused_without_hanging(capsys, tmp_path):
    fifo = tmp_path / "FIT.json"
    os.mkfifo(fifo)
    for argv in (
        ["report", str(fifo), "--out", str(tmp_path / "r.html")],
        ["report", "/dev/zero", "--out", str(tmp_path / "r.html")],
        ["model", "--params", str(fifo)],
        ["model", "--params", "/dev/zero"],
    ):
        assert within(30, main, argv) == 2
        assert "is not a regular file (a device, FIFO or socket)" in one_error_line(capsys)
    assert not (tmp_path / "r.html").exists()
    folder = tmp_path / "run"
    folder.mkdir()
    assert main(["report", str(folder), "--out", str(tmp_path / "r.html")]) == 2
    assert "holds no FIT.json" in one_error_line(capsys)
    (folder / "FIT.json").mkdir()
    assert main(["report", str(folder), "--out", str(tmp_path / "r.html")]) == 2
    assert "is a folder" in one_error_line(capsys)


def test_huge_file_is_refused_before_it_is_read(capsys, tmp_path):
    path = tmp_path / "FIT.json"
    with path.open("wb") as fh:  # sparse: 65 MiB on paper, nothing on disk
        fh.truncate(65 * 2**20)
    assert within(30, main, ["report", str(path), "--out", str(tmp_path / "r.html")]) == 2
    assert "is larger than 64 MiB; refusing to read it" in one_error_line(capsys)
    assert within(30, main, ["model", "--params", str(path)]) == 2
    assert "is larger than 64 MiB; refusing to read it" in one_error_line(capsys)


def test_large_but_allowed_file_reads(tmp_path):
    doc = copy.deepcopy(EXAMPLE)
    doc["padding"] = "x" * (8 * 2**20)  # kept, never used
    fit = within(60, FitResult.read_json, dump(tmp_path, doc))
    assert len(fit.datasets) == 4


def with_points(n: int) -> dict:
    """The one-dataset example with its points repeated to ``n``."""
    doc = copy.deepcopy(ONE)
    points = doc["datasets"][0]["points"]
    for key, values in points.items():
        points[key] = (values * (n // len(values) + 1))[:n]
    return doc


def test_as_many_points_as_an_archive_has_steps_read_back():
    """A fit of any archive that reads (up to MAX_STEPS steps) writes a FIT.json that reads."""
    assert MAX_POINTS == MAX_STEPS == 100_000
    clean = check_fit_json(with_points(MAX_STEPS))  # what write_json and read_json both check
    assert len(clean["datasets"][0]["points"]["frequency_hz"]) == MAX_STEPS


def test_too_many_points_or_datasets(capsys, tmp_path):
    fit_json = dump(tmp_path, with_points(MAX_POINTS + 1))
    assert main(["report", str(fit_json), "--out", str(tmp_path / "r.html")]) == 2
    line = one_error_line(capsys)
    assert "datasets/0/points/frequency_hz: expected a list of at most 100000 items" in line
    doc = {**copy.deepcopy(ONE), "datasets": copy.deepcopy(ONE["datasets"]) * 1001}
    with pytest.raises(FitError, match="datasets: expected a list of at most 1000 items"):
        FitResult.from_dict(doc)


def test_integers_where_floats_belong_still_read(tmp_path):
    doc = copy.deepcopy(ONE)
    points = doc["datasets"][0]["points"]
    points["re"] = [round(x) for x in points["re"]]
    points["frequency_hz"][0] = 1
    doc["parameters"]["k_ag"]["value"] = 13000
    fit = FitResult.read_json(dump(tmp_path, doc))
    assert fit.datasets[0].points.frequency_hz[0] == 1.0
    assert fit.datasets[0].points.value.dtype == complex
    assert type(fit.parameters["k_ag"].value) is float and fit.values.k_ag == 13000.0


# --- model --params: what it reads of a FIT.json -----------------------------------------


@pytest.mark.parametrize(
    ("path", "value", "needle"),
    [
        ("parameters/k_ag/value", "abc", "parameter k_ag: expected a number, got the string 'abc'"),
        ("parameters/k_ag/value", 10**350, "parameter k_ag: must be finite, got 1000000000"),
        ("parameters/k_ag/value", True, "parameter k_ag: expected a number, got true"),
        ("parameters/m_el/value", -1.0, "parameter m_el: must be > 0 kg, got -1.0"),
        ("parameters/k_ag", {"v": 1}, "parameter k_ag: record has no 'value' key"),
        ("parameters", "all", "parameters: expected an object, got the string 'all'"),
        ("parameters/" + "k" * 10_000, 1.0, "unknown parameter 'kkkkkkk"),
    ],
    ids=["string", "10**350", "bool", "negative", "no-value", "not-object", "long-name"],
)
def test_model_params_fit_json_wrong_values(capsys, tmp_path, path, value, needle):
    fit_json = dump(tmp_path, changed(path, value))
    assert main(["model", "--params", str(fit_json), "--json"]) == 2
    line = one_error_line(capsys)
    assert needle in line and str(fit_json) in line and len(line) < 400, line
    with pytest.raises(ParameterError):
        load_parameters(fit_json)


def test_model_params_toml_huge_integer(capsys, tmp_path):
    path = tmp_path / "p.toml"
    path.write_text("k_ag = 1" + "0" * 400 + "\nk_ant=1.0\nk_lc=1.0\nk_theta=1.0\nm_el=1\nm_lc=1\n")
    assert main(["model", "--params", str(path)]) == 2
    assert "parameter k_ag: must be finite" in one_error_line(capsys)


def test_model_params_absurd_value_gives_one_line(capsys, tmp_path):
    fit_json = dump(tmp_path, changed("parameters/k_ant/value", 1e300))
    assert main(["model", "--params", str(fit_json), "--json"]) == 2
    assert "must be <= 1e+12 N/m" in one_error_line(capsys)


# --- the report of values beyond what the model computes ---------------------------------


@pytest.mark.parametrize(
    ("path", "value", "why"),
    [
        ("parameters/k_ant/value", 1e150, "parameters/k_ant/value: must be <= 1e+12 N/m"),
        ("datasets/0/points/re/0", 1e308, "its values are beyond what the model"),
    ],
)
def test_report_of_absurd_values_gives_one_line(capsys, tmp_path, no_png, path, value, why):
    doc = changed(path, value)
    fit_json = dump(tmp_path, {**doc, "datasets": doc["datasets"][:1]})
    out = tmp_path / "r.html"
    assert main(["report", str(fit_json), "--out", str(out)]) == 2
    line = one_error_line(capsys)
    assert why in line
    assert not out.exists() and os.listdir(tmp_path) == ["FIT.json"]


# --- writing FIT.json and reports --------------------------------------------------------


@pytest.fixture(scope="module")
def example_fit():
    return FitResult.read_json(EXAMPLE_PATH)


def test_write_json_never_overwrites(tmp_path, example_fit):
    target = tmp_path / "FIT.json"
    target.write_text("precious")
    with pytest.raises(InputFileError, match="already exists; refusing to overwrite it"):
        example_fit.write_json(target)
    assert target.read_text() == "precious"


def test_write_json_refuses_a_planted_symlink(tmp_path, example_fit):
    victim = tmp_path / "victim.txt"
    target = tmp_path / "FIT.json"
    target.symlink_to(victim)  # dangling: writing through it would create victim
    with pytest.raises(InputFileError, match="already exists"):
        example_fit.write_json(target)
    assert not victim.exists() and target.is_symlink()


def test_write_json_ignores_a_symlink_at_the_old_fixed_partial_name(tmp_path, example_fit):
    victim = tmp_path / "victim.txt"
    (tmp_path / ".FIT.json.partial").symlink_to(victim)
    target = example_fit.write_json(tmp_path / "FIT.json")
    assert not victim.exists()
    assert FitResult.read_json(target).to_dict() == EXAMPLE
    assert sorted(os.listdir(tmp_path)) == [".FIT.json.partial", "FIT.json"]


def test_write_json_file_appearing_meanwhile_is_kept(tmp_path, example_fit, monkeypatch):
    target = tmp_path / "FIT.json"
    real_fsync = os.fsync

    def fsync_then_plant(fd):
        real_fsync(fd)
        target.write_text("written by someone else meanwhile")

    monkeypatch.setattr(files.os, "fsync", fsync_then_plant)
    with pytest.raises(InputFileError, match="already exists"):
        example_fit.write_json(target)
    assert target.read_text() == "written by someone else meanwhile"
    assert os.listdir(tmp_path) == ["FIT.json"]


@pytest.mark.parametrize(
    ("change", "needle"),
    [
        (
            lambda fit: replace(fit, datasets=fit.datasets * 251),
            "datasets: expected a list of at most 1000 items, got a list of 1004 item(s)",
        ),
        (
            lambda fit: replace(fit, statistics=replace(fit.statistics, redchi=float("inf"))),
            "statistics/redchi: expected a finite number >= 0, got null",
        ),
        (
            lambda fit: replace(fit, provenance={**fit.provenance, "inputs": [{"path": 7}]}),
            "provenance/inputs/0/path: expected a string of at most 4096 characters, got 7",
        ),
    ],
)
def test_write_json_refuses_what_would_not_read_back(tmp_path, example_fit, change, needle):
    """Red team: such fits wrote a FIT.json that report, run --resume and model --params refused."""
    path = tmp_path / "FIT.json"
    with pytest.raises(FitError) as info:
        change(example_fit).write_json(path)
    assert str(info.value) == (
        f"cannot write FIT.json {str(path)!r}: it would not read back ({needle})"
    )
    assert os.listdir(tmp_path) == []


def _refuse_folder(*args, **kwargs):
    raise OSError(errno.EROFS, "Read-only file system")


def _full_disk(fd):
    raise OSError(errno.ENOSPC, "No space left on device")


@pytest.mark.parametrize(
    ("target", "patch", "needle"),
    [
        ("mkdtemp", _refuse_folder, "Read-only file system"),
        ("fsync", _full_disk, "No space left on device"),
    ],
)
def test_write_json_read_only_or_full_disk_gives_one_line(
    tmp_path, example_fit, monkeypatch, target, patch, needle
):
    monkeypatch.setattr(files.tempfile if target == "mkdtemp" else files.os, target, patch)
    path = tmp_path / "FIT.json"
    with pytest.raises(InputFileError) as info:
        example_fit.write_json(path)
    assert str(info.value) == f"cannot write {str(path)!r}: {needle}"
    assert os.listdir(tmp_path) == []


@pytest.mark.parametrize("suffix", [".html", ".pdf"])
@pytest.mark.parametrize(
    ("target", "patch", "needle"),
    [
        ("mkdtemp", _refuse_folder, "Read-only file system"),
        ("fsync", _full_disk, "No space left on device"),
    ],
)
def test_report_read_only_or_full_disk_gives_one_line(
    capsys, tmp_path, monkeypatch, built_once, suffix, target, patch, needle
):
    source = tmp_path / "in" / "FIT.json"
    source.parent.mkdir()
    dump(source.parent, ONE)
    monkeypatch.setattr(files.tempfile if target == "mkdtemp" else files.os, target, patch)
    monkeypatch.setattr(render, "_pdf", lambda blocks, fh: fh.write(b"%PDF-1.4 stand-in"))
    out = tmp_path / f"r{suffix}"
    assert main(["report", str(source), "--out", str(out)]) == 2
    assert one_error_line(capsys) == f"error: cannot write {str(out)!r}: {needle}"
    assert sorted(os.listdir(tmp_path)) == ["in"]


@pytest.mark.skipif(os.geteuid() == 0, reason="root writes into read-only folders")
def test_report_into_a_really_read_only_folder(capsys, tmp_path, no_png):
    folder = tmp_path / "ro"
    folder.mkdir()
    folder.chmod(0o555)
    try:
        assert main(["report", str(EXAMPLE_PATH), "--out", str(folder / "r.html")]) == 2
        assert "cannot write" in one_error_line(capsys)
        assert os.listdir(folder) == []
    finally:
        folder.chmod(0o755)


def test_report_never_overwrites_nor_follows_a_symlink(capsys, tmp_path):
    out = tmp_path / "r.html"
    out.write_text("precious")
    assert main(["report", str(EXAMPLE_PATH), "--out", str(out)]) == 2
    assert "already exists; refusing to overwrite it" in one_error_line(capsys)
    assert out.read_text() == "precious"
    victim = tmp_path / "victim.html"
    link = tmp_path / "link.pdf"
    link.symlink_to(victim)
    assert main(["report", str(EXAMPLE_PATH), "--out", str(link)]) == 2
    assert "already exists" in one_error_line(capsys)
    assert not victim.exists()
    assert main(["report", str(EXAMPLE_PATH), "--out", str(tmp_path / "no" / "r.html")]) == 2
    assert "no folder" in one_error_line(capsys)


def test_report_file_appearing_meanwhile_is_kept(tmp_path, monkeypatch, built_once):
    (tmp_path / "in").mkdir()
    source = dump(tmp_path / "in", ONE)
    out = tmp_path / "r.html"
    real_render = render.render_html

    def render_then_plant(blocks):
        out.write_text("someone else's report")
        return real_render(blocks)

    monkeypatch.setattr(render, "render_html", render_then_plant)
    with pytest.raises(InputFileError, match="already exists"):
        write_report([source], out)
    assert out.read_text() == "someone else's report"
    assert sorted(os.listdir(tmp_path)) == ["in", "r.html"]


# --- odd but valid: the report is written -------------------------------------------------


def odd_but_valid() -> dict:
    """One dataset, with what a valid FIT.json may hold that the example does not."""
    doc = copy.deepcopy(EXAMPLE)
    doc["datasets"] = doc["datasets"][:1]
    ds = doc["datasets"][0]
    ds["dataset"] = r"a $\foo$ b"  # would be matplotlib mathtext (an even number of $)
    ds["points"]["used"][-4:] = [False] * 4  # not fitted: flagged, one with no sigma
    ds["points"]["flags"][-4:] = [["clipped", "slack"]] * 4
    ds["points"]["sigma"][-1] = None
    doc["parameters"]["k_ag"].update(ci95=[None, None], stderr=None, determined=False)
    doc["parameters"]["k_ant"]["ci95_profile"] = [9000.0, 9200]
    del doc["parameters"]["c_lc"]
    doc["derived"]["ideal_alpha"]["exact"]["stderr"] = None
    del doc["derived"]["alpha=0"], doc["provenance"]["settings"]
    doc["provenance"]["inputs"][0]["protocol_text"] = "# cost $\\foo$\nname = 'x'\n"
    doc["identifiability"]["advice"] = ["k_ag is not determined (it says $\\x$)"]
    doc["identifiability"]["combinations"] = [{"parameters": {}, "note": "only k_ag + k_ant"}]
    doc["future_key"] = {"v": 2}
    return doc


@pytest.mark.slow
def test_odd_but_valid_fit_json_is_reported_as_html(capsys, tmp_path):
    fit_json = dump(tmp_path, odd_but_valid())
    out = tmp_path / "r.html"
    assert main(["report", str(fit_json), "--out", str(out)]) == 0, capsys.readouterr().err
    assert capsys.readouterr().err == ""
    page = out.read_text(encoding="utf-8")
    assert r"a $\foo$ b" in page and "NOT DETERMINED" in page and "only k_ag + k_ant" in page
    assert "[n/a, n/a]" in page and "clipped, slack" in page
    assert page.count("data:image/png;base64,") == 4  # response, residuals, family, SNR
    assert sorted(os.listdir(tmp_path)) == ["FIT.json", "r.html"]


def test_odd_but_valid_fit_json_is_reported_as_pdf(capsys, tmp_path, monkeypatch):
    empty_report_figures(monkeypatch, figsize=(2, 2))
    fit_json = dump(tmp_path, odd_but_valid())
    out = tmp_path / "r.pdf"
    assert main(["report", str(fit_json), "--out", str(out)]) == 0, capsys.readouterr().err
    assert capsys.readouterr().err == ""
    assert out.read_bytes().startswith(b"%PDF")
    assert sorted(os.listdir(tmp_path)) == ["FIT.json", "r.pdf"]


def test_a_schema_1_fit_json_still_reads_as_schema_2():
    """The v1 fixture (the example FIT.json as sysid_jms 0.x wrote it) reads, upgraded."""
    v1 = json.loads((ROOT / "tests" / "data" / "fit_v1.json").read_text(encoding="utf-8"))
    assert v1["schema_version"] == 1 and "verdict" not in v1
    fit = FitResult.from_dict(v1)
    exact = fit.ideal_gain
    assert exact.determined is True and exact.stderr > 0
    assert fit.warnings == ()
    assert fit.verdict.status == "ok"
    assert fit.verdict.ideal_alpha == exact.value
    assert "schema-1" in fit.verdict.lines[-1]
    out = fit.to_dict()
    assert out["schema_version"] == SCHEMA_VERSION == 2
    assert FitResult.from_dict(out).to_dict() == out
    # a v1 derived quantity without a stderr is read as not determined
    v1["derived"]["ideal_alpha"]["exact"]["stderr"] = None
    fit = FitResult.from_dict(v1)
    assert fit.ideal_gain.determined is False
    assert fit.verdict.status == "undetermined" and fit.verdict.ideal_alpha is None


@pytest.mark.parametrize(
    ("where", "value", "needle"),
    [
        ("verdict", None, "verdict: expected an object"),
        ("warnings", [3], "warnings/0: expected"),
        ("verdict/status", "fine", "verdict/status: expected one of ok, warnings, undetermined"),
        ("parameters/k_ag/interval", "guess", "parameters/k_ag/interval: expected one of wald"),
    ],
)
def test_schema_2_parts_are_checked(where, value, needle):
    doc = copy.deepcopy(EXAMPLE)
    node = doc
    *path, last = where.split("/")
    for key in path:
        node = node[key]
    node[last] = value
    with pytest.raises(FitError, match=needle.replace("(", r"\(")):
        FitResult.from_dict(doc)
