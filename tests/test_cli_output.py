"""What the terminal gets: help with no arguments, light start-up, tables that fit, refusals."""

from __future__ import annotations

import subprocess
import sys
import textwrap

import pytest
from helpers import ROOT
from rich.console import Console

from sysid_jms.cli import EXIT_INTERRUPTED, _show, main

EXAMPLE = ROOT / "data" / "elbow_fe_dedicated_example.h5"


def test_no_arguments_shows_the_help_and_exits_0(capsys):
    assert main([]) == 0
    out, err = capsys.readouterr()
    assert out.startswith("Usage: sysid-jms") and "Commands:" in out and err == ""


def test_help_info_and_model_import_none_of_the_heavy_libraries():
    """What makes them answer at once (scripts/bench_cli.py measures it)."""
    script = textwrap.dedent(
        f"""
        import contextlib, io, sys
        from sysid_jms.cli import main

        heavy = ("scipy", "matplotlib", "lmfit", "control", "pandas")

        def run(*argv):
            with contextlib.redirect_stdout(io.StringIO()):
                assert main(list(argv)) == 0, argv
            return sorted(m for m in heavy if m in sys.modules)

        assert run("--help") == [] and "numpy" not in sys.modules and "rich" not in sys.modules
        assert run("info", {str(EXAMPLE)!r}) == []
        assert run("model", "--alpha", "1.5") == []
        with contextlib.redirect_stderr(io.StringIO()):
            assert main(["model", "--alpha", "nan"]) == 2
        assert sorted(m for m in heavy if m in sys.modules) == []
        print("light")
        """
    )
    proc = subprocess.run([sys.executable, "-c", script], capture_output=True, text=True)
    assert proc.returncode == 0 and proc.stdout.strip() == "light", proc.stderr


def test_package_names_still_import_and_all_is_complete():
    import sysid_jms
    from sysid_jms import Parameters, SysidError, __version__, preset

    assert preset("table1").k_ag == 13700.0 and isinstance(Parameters, type)
    assert issubclass(SysidError, Exception) and __version__
    assert set(sysid_jms.__all__) <= set(dir(sysid_jms))
    with pytest.raises(AttributeError, match="has no attribute 'nothing'"):
        sysid_jms.nothing  # noqa: B018


@pytest.mark.parametrize("width", [40, 80, 120])
def test_a_wide_table_wraps_or_stacks_and_never_cuts_a_number(width):
    columns = ["parameter", "unit [N/m]", "start", "value", "stderr", "95 % interval", "note"]
    rows = [
        ["k_ag", "N/m", "13700.123", "0.0014912345", "0.000123456", "[0.04797123, 0.05123456]"]
        + ["fixed +-20 %"],
        ["m_el_long_name", "kg", "5.68", "5.7012345", "0.012345", "[5.6812345, 5.7212345]", ""],
    ]
    console = Console(width=width, record=True)
    _show(console, columns, rows, title="a fit", left={"parameter", "unit [N/m]", "note"})
    text = console.export_text()
    assert "\N{HORIZONTAL ELLIPSIS}" not in text
    assert max(len(line) for line in text.splitlines()) <= width
    words = text.split()
    for row in rows:
        for cell in row:
            for word in cell.split():
                assert word in words, (word, text)  # whole, on one line
    assert "unit" in words and "[N/m]" in words  # a unit in a header is text, not markup


def test_tables_fit_80_columns_at_the_cli(monkeypatch, capsys):
    # (tests/test_readme.py checks estimate's and fit's tables at 80 columns too)
    monkeypatch.setenv("COLUMNS", "80")
    assert main(["model", "--alpha", "1.5"]) == 0
    assert main(["info", str(EXAMPLE)]) == 0
    out = capsys.readouterr().out
    assert "\N{HORIZONTAL ELLIPSIS}" not in out and max(map(len, out.splitlines())) <= 80
    assert "11.6574" in out and "[Hz]" in out and "[m/s]" in out


@pytest.mark.parametrize("name", ["r.txt", "r", "r.htm", "r.pdf.bak"])
def test_report_refuses_a_suffix_that_is_not_html_or_pdf(tmp_path, capsys, name):
    out = tmp_path / name
    assert main(["report", str(ROOT / "reports" / "example_FIT.json"), "--out", str(out)]) == 2
    lines = capsys.readouterr().err.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("error: ") and "is .html or .pdf" in lines[0]
    assert list(tmp_path.iterdir()) == []


def test_report_refuses_a_format_that_contradicts_the_suffix(tmp_path, capsys):
    argv = ["report", str(ROOT / "reports" / "example_FIT.json"), "--format", "pdf"]
    assert main([*argv, "--out", str(tmp_path / "r.html")]) == 2
    assert "--format pdf but --out" in capsys.readouterr().err
    assert list(tmp_path.iterdir()) == []


def test_ctrl_c_outside_a_sweep_is_one_line_and_exit_130(monkeypatch, capsys):
    import sysid_jms.model

    def interrupted(*args, **kwargs):
        raise KeyboardInterrupt

    monkeypatch.setattr(sysid_jms.model, "analyse", interrupted)
    assert main(["model"]) == EXIT_INTERRUPTED == 130
    lines = capsys.readouterr().err.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("interrupted")
