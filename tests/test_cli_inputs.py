"""Numeric options, protocol names and existing outputs at the CLI: one line, exit 2."""

from __future__ import annotations

import fcntl
import json

import pytest
from helpers import PROTOCOLS, protocol_text

from sysid_jms.archive import read_info
from sysid_jms.cli import main

#: A sweep of two short steps (about 2 s of signal at 1 kHz).
TINY = (
    protocol_text(freqs="[10.0, 20.0]", settle_auto="false")
    .replace("sample_rate_hz = 2000.0", "sample_rate_hz = 1000.0")
    .replace("measure_min_s = 0.5", "measure_min_s = 0.2")
    .replace("settle_min_s = 0.2", "settle_min_s = 0.1")
)


def one_error_line(capsys) -> str:
    err = capsys.readouterr().err
    lines = err.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("error: ") and "Traceback" not in err, err
    return lines[0]


@pytest.fixture
def tiny(tmp_path):
    path = tmp_path / "tiny.toml"
    path.write_text(TINY)
    return path


@pytest.mark.parametrize(
    ("argv", "needle"),
    [
        (["--seed", str(2**64)], "is not in the range 0<=x<=9223372036854775807"),
        (["--seed", str(2**63)], "is not in the range 0<=x<=9223372036854775807"),
        (["--seed", "-1"], "is not in the range"),
        (["--seed", "1e3"], "is not a valid integer"),
        (["--speed", "0"], "is not in the range 0.1<=x<=1000000.0"),
        (["--speed", "1e-300"], "is not in the range 0.1<=x<=1000000.0"),
        (["--speed", "nan"], "nan is not a finite number"),
        (["--speed", "inf"], "is not in the range"),
    ],
)
def test_sweep_numeric_options_are_bounded(tiny, tmp_path, capsys, argv, needle):
    out = tmp_path / "s.h5"
    assert main(["sweep", str(tiny), "--out", str(out), *argv]) == 2
    assert needle in one_error_line(capsys)
    assert not out.exists()


def test_the_largest_seed_is_stored_and_read_back(tiny, tmp_path, capsys):
    out = tmp_path / "s.h5"
    assert main(["sweep", str(tiny), "--out", str(out), "--seed", str(2**63 - 1)]) == 0
    assert read_info(out).seed == 2**63 - 1
    capsys.readouterr()
    # an existing archive: the library refuses, the CLI adds its hint once
    assert main(["sweep", str(tiny), "--out", str(out)]) == 2
    line = one_error_line(capsys)
    assert "already exists" in line and line.count("use --resume") == 1
    # resuming a complete one says so
    assert main(["sweep", str(tiny), "--out", str(out), "--resume"]) == 2
    assert "already complete" in one_error_line(capsys)


def test_run_bounds_the_last_protocols_seed(tmp_path, capsys):
    protocols = [str(PROTOCOLS / f"elbow_fe_{m}.toml") for m in ("dedicated", "decoupled")]
    out = tmp_path / "run"
    assert main(["run", *protocols, "--out", str(out), "--seed", str(2**63 - 1)]) == 2
    line = one_error_line(capsys)
    assert "seed must be at most" in line and str(2**63 - 2) in line
    assert not out.exists()  # refused before anything was made
    assert main(["run", *protocols, "--out", str(out), "--seed", str(2**64)]) == 2
    assert "is not in the range" in one_error_line(capsys)


@pytest.mark.parametrize(
    "name", ["/abs/escape", "../../escape", "../escape", "sub/escape", ".", "..", ".hidden"]
)
def test_run_never_writes_outside_its_folder_whatever_the_name(tmp_path, capsys, name):
    work = tmp_path / "work"
    work.mkdir()
    protocol = work / "p.toml"
    protocol.write_text(TINY.replace('name = "test"', f"name = {json.dumps(name)}"))
    before = sorted(p.relative_to(tmp_path) for p in tmp_path.rglob("*"))
    assert main(["run", str(protocol), "--out", str(work / "run")]) == 2
    assert "name must be a plain file name" in one_error_line(capsys)
    assert sorted(p.relative_to(tmp_path) for p in tmp_path.rglob("*")) == before


@pytest.mark.parametrize(
    ("argv", "needle"),
    [
        (["--workers", "0"], "is not in the range 1<=x<=256"),
        (["--workers", str(10**6)], "is not in the range 1<=x<=256"),
        (["--connect-timeout", "0"], "is not in the range 0.1<=x<=3600.0"),
        (["--connect-timeout", "nan"], "nan is not a finite number"),
        (["--worker-timeout", "inf"], "is not in the range 0.1<=x<=86400.0"),
    ],
)
def test_refit_numeric_options_are_bounded(tmp_path, capsys, argv, needle):
    (tmp_path / "a.h5").write_text("x")
    assert main(["refit", str(tmp_path), "--out", str(tmp_path / "o"), *argv]) == 2
    assert needle in one_error_line(capsys)


@pytest.mark.parametrize(
    ("argv", "needle"),
    [
        (["rig-emulator", "--seed", str(2**63)], "is not in the range"),
        (["import", "x.csv", "--alpha", "1e300", "--out", "y.h5"], "0.0<=x<=5.0"),
        (["import", "x.csv", "--alpha", "nan", "--out", "y.h5"], "nan is not a finite number"),
        (["model", "--alpha", "inf"], "is not in the range 0.0<=x<=5.0"),
    ],
)
def test_other_numeric_options_are_bounded(tmp_path, capsys, monkeypatch, argv, needle):
    monkeypatch.chdir(tmp_path)
    assert main(argv) == 2
    assert needle in one_error_line(capsys)
    assert list(tmp_path.iterdir()) == []


def test_info_says_when_an_archive_is_being_written(tiny, tmp_path, capsys):
    out = tmp_path / "s.h5"
    assert main(["sweep", str(tiny), "--out", str(out)]) == 0
    capsys.readouterr()
    with open(out, "rb") as held:
        fcntl.flock(held, fcntl.LOCK_EX)  # what a sweep writing it holds
        assert main(["info", str(out)]) == 0
        assert "being written by another process" in capsys.readouterr().out
        assert main(["info", str(out), "--json"]) == 0
        assert json.loads(capsys.readouterr().out)["being_written"] is True
    assert main(["info", str(out)]) == 0
    assert "being written" not in capsys.readouterr().out


def test_excitation_refuses_a_folder_or_a_missing_folder_as_out(tiny, tmp_path, capsys):
    assert main(["excitation", str(tiny), "--out", str(tmp_path)]) == 2
    one_error_line(capsys)
    assert main(["excitation", str(tiny), "--out", str(tmp_path / "no" / "cmd.csv")]) == 2
    assert "cannot write" in one_error_line(capsys)
