"""`sysid-jms model`, in-process: the paper's numbers in JSON, and one clean line on bad input."""

from __future__ import annotations

import json

import pytest

from sysid_jms.cli import main


def run(capsys, *argv):
    code = main(list(argv))
    out, err = capsys.readouterr()
    return code, out, err


def model_json(capsys, *argv):
    code, out, err = run(capsys, "model", "--json", *argv)
    assert code == 0, err
    return json.loads(out)


def test_dedicated_json_reproduces_table1_analysis(capsys):
    d = model_json(capsys, "--alpha", "0")
    assert set(d) >= {"alpha", "parameters", "poles", "zeros", "approx_hz", "ideal_alpha"}
    assert d["alpha"] == 0.0
    assert d["parameters"]["k_ag"] == 13700.0 and d["parameters"]["m_lc"] == 0.0464
    assert abs(d["poles"][0]["frequency_hz"] - 11.66) < 0.01
    assert abs(d["approx_hz"]["lfp"] - 11.66) < 0.01
    assert abs(d["ideal_alpha"]["approx"] - 0.625) < 0.003
    assert abs(d["ideal_alpha"]["exact"] - 0.625) < 0.003
    tension = [z["frequency_hz"] for z in d["zeros"]["tension"]]
    assert tension == pytest.approx([9.84, 68.76], abs=0.01)
    assert [z["frequency_hz"] for z in d["zeros"]["applied"]] == pytest.approx([9.88], abs=0.01)
    assert d["zeros"]["position"] == []
    for entry in d["poles"] + d["zeros"]["tension"]:
        assert set(entry) >= {"frequency_hz", "damping_ratio"}


def test_decoupled_json_moves_the_low_frequency_zero_up(capsys):
    d = model_json(capsys, "--alpha", "1.5")
    assert d["alpha"] == 1.5
    assert abs(d["poles"][0]["frequency_hz"] - 11.66) < 0.01  # poles do not move
    assert abs(d["approx_hz"]["lfz"] - 13.76) < 0.01
    tension = [z["frequency_hz"] for z in d["zeros"]["tension"]]
    assert tension == pytest.approx([13.84, 68.07], abs=0.01)
    assert len(d["zeros"]["position"]) == 1  # alpha above ideal: one complex pair


def test_set_and_preset_change_parameters(capsys):
    d = model_json(capsys, "--preset", "damped", "--set", "k_ag=2e4", "--set", "tau=0")
    assert d["parameters"]["k_ag"] == 2e4
    assert d["parameters"]["tau"] == 0.0
    assert d["parameters"]["c_el"] == 40.0
    assert d["poles"][0]["damping_ratio"] > 0.05


def test_params_file_toml_and_fit_json_shapes(capsys, tmp_path):
    toml = tmp_path / "p.toml"
    toml.write_text(
        "[parameters]\nk_ag = 13700.0\nk_ant = 8590.0\nk_lc = 1e7\n"
        "k_theta = 8190.0\nm_el = 5.68\nm_lc = 0.0464\n"
    )
    assert model_json(capsys, "--params", str(toml)) == model_json(capsys)
    fit = tmp_path / "FIT.json"
    record = {k: {"value": v, "stderr": 0.0} for k, v in model_json(capsys)["parameters"].items()}
    fit.write_text(json.dumps({"parameters": record}))
    assert model_json(capsys, "--params", str(fit))["parameters"]["k_theta"] == 8190.0


def test_human_output_is_a_table(capsys):
    code, out, _ = run(capsys, "model", "--alpha", "1.5")
    assert code == 0
    assert "11.6574" in out and "13.7573" in out and "0.626469" in out


@pytest.mark.parametrize(
    ("argv", "needle"),
    [
        (["--set", "k_foo=1"], "unknown parameter 'k_foo'"),
        (["--set", "m_el=-5.68"], "m_el: must be > 0"),
        (["--set", "k_ag=stiff"], "k_ag: 'stiff' is not a number"),
        (["--set", "k_ag"], "expected NAME=VALUE"),
        (["--set", "c_el=nan"], "c_el: must be finite"),
        (["--alpha", "fast"], "'fast' is not a valid float"),
        (["--alpha", "1e308"], "1e+308 is not in the range 0.0<=x<=5.0"),
        (["--alpha", "-5"], "-5.0 is not in the range 0.0<=x<=5.0"),
        (["--alpha", "nan"], "nan is not a finite number"),
        (["--preset", "nope"], "unknown preset 'nope'"),
        (["--params", "/does/not/exist.toml"], "cannot read params file"),
        (["--preset", "table1", "--params", "x.toml"], "either --preset or --params"),
    ],
)
def test_bad_input_gives_one_line_and_exit_2(capsys, argv, needle):
    code, out, err = run(capsys, "model", *argv)
    assert code == 2
    assert out == ""
    lines = err.strip().splitlines()
    assert len(lines) == 1, err
    assert lines[0].startswith("error: ") and needle in lines[0]
    assert "Traceback" not in err


@pytest.mark.parametrize(
    ("content", "suffix", "needle"),
    [
        ("k_ag = [1,", ".toml", "cannot parse params file"),
        ("{not json", ".json", "cannot parse params file"),
        (
            "m_el = -1.0\nk_ag=1.0\nk_ant=1.0\nk_lc=1.0\nk_theta=1.0\nm_lc=1.0\n",
            ".toml",
            "m_el: must be > 0",
        ),
        ("k_ag = 1.0\n", ".toml", "missing parameter(s): k_ant"),
        ('k_ag = "soft"\n', ".toml", "k_ag: expected a number"),
        ("[1, 2]", ".json", "holds no table"),
    ],
)
def test_bad_params_file_gives_one_line_and_exit_2(capsys, tmp_path, content, suffix, needle):
    path = tmp_path / f"params{suffix}"
    path.write_text(content)
    code, _, err = run(capsys, "model", "--params", str(path))
    assert code == 2
    assert len(err.strip().splitlines()) == 1 and needle in err, err


def test_unreadable_binary_params_file(capsys, tmp_path):
    path = tmp_path / "params.toml"
    path.write_bytes(b"\xff\xfe\x00garbage")
    code, _, err = run(capsys, "model", "--params", str(path))
    assert code == 2 and "cannot parse params file" in err


def test_help_and_version_exit_0(capsys):
    assert run(capsys, "--help")[0] == 0
    code, out, _ = run(capsys, "--version")
    assert code == 0 and "sysid-jms" in out
