"""The README's examples work as written, from a copy of a fresh clone.

Every ```bash block of README.md is marked by the comment line before it:

- ``<!-- example -->``: run here, line by line, in a copy of the repository's
  tracked files with the test's venv as its ``.venv``: shell lines by bash,
  ``sysid-jms ...`` lines through the CLI's ``main`` in-process (the console
  script is ``main`` too; tests/test_package.py starts it as a process);
- ``<!-- example: setup -->``: the install, the main job and the tests. They
  are what ``.ci/run`` and tests/test_batch_run.py's ``run_dir`` fixture run, so
  here they are only checked to be those commands;
- ``<!-- example: live -->``: a sweep over LSL in real time, which
  tests/test_lsl.py runs against the emulator; here its command lines are
  only parsed by the CLI.

An unmarked ```bash block fails the test: each block says which it is.
"""

from __future__ import annotations

import os
import re
import shlex
import shutil
import subprocess
import sys
from pathlib import Path

import click
import pytest
from helpers import empty_report_figures

from sysid_jms.cli import cli, main

ROOT = Path(__file__).resolve().parents[1]
README = (ROOT / "README.md").read_text()
#: A ```bash block, with the marking comment on the line before it if there is one.
BLOCK = re.compile(r"(<!-- example(?:: (\w+))? -->\n)?```bash\n(.*?)```", re.S)


def blocks(kind):
    """The bodies of the blocks marked ``kind`` ("run" for a plain ``<!-- example -->``)."""
    return [
        m.group(3) for m in BLOCK.finditer(README) if m.group(1) and (m.group(2) or "run") == kind
    ]


def commands(body):
    """The block's command lines, without comments and blank lines."""
    return [line for line in body.splitlines() if shlex.split(line, comments=True)]


def fresh_clone(target: Path) -> set[Path]:
    """Copy the repository's tracked files (a clone's content) to ``target``; return them."""
    try:
        listed = subprocess.run(
            ["git", "ls-files", "-z"], cwd=ROOT, capture_output=True, check=True
        ).stdout
        files = [f for f in listed.decode().split("\0") if f]
    except (OSError, subprocess.CalledProcessError):  # not a git checkout: what git would hold
        files = [
            str(p.relative_to(ROOT)) for d in ("data", "protocols") for p in (ROOT / d).iterdir()
        ]
    copied = set()
    for name in files:
        if (ROOT / name).is_file():
            (target / name).parent.mkdir(parents=True, exist_ok=True)
            shutil.copy2(ROOT / name, target / name)
            copied.add(Path(name))
    return copied


def files_in(folder: Path) -> set[Path]:
    """Every file under ``folder``, relative to it, not following symlinks (the .venv)."""
    return {
        Path(top, name).relative_to(folder) for top, _, names in os.walk(folder) for name in names
    }


def test_every_bash_block_says_what_it_is():
    found = list(BLOCK.finditer(README))
    assert len(found) == README.count("```bash") >= 4
    for match in found:
        assert match.group(1), f"an unmarked example: {match.group(3)}"
        assert (match.group(2) or "run") in ("run", "setup", "live"), match.group(2)
    assert len(blocks("run")) == len(blocks("live")) == 1 and len(blocks("setup")) == 2


def test_the_use_examples_run_as_written(tmp_path, monkeypatch, capsys):
    venv = Path(sys.prefix)
    if sys.prefix == sys.base_prefix or not (venv / "bin" / "sysid-jms").exists():
        pytest.skip("the examples need the tests to run from the project's venv (.venv)")
    (example,) = blocks("run")
    clone = tmp_path / "clone"
    tracked = fresh_clone(clone)
    (clone / ".venv").symlink_to(venv)
    lines = commands(example)
    assert lines[0] == "source .venv/bin/activate"
    found = subprocess.run(
        ["bash", "-c", "source .venv/bin/activate && command -v sysid-jms"],
        cwd=clone,
        capture_output=True,
        text=True,
        env={k: v for k, v in os.environ.items() if k != "VIRTUAL_ENV"},
    )
    assert found.returncode == 0 and found.stdout.strip().endswith("/bin/sysid-jms"), found
    monkeypatch.chdir(clone)
    monkeypatch.setenv("COLUMNS", "80")  # and every table they print fits 80 columns, uncut
    empty_report_figures(monkeypatch)  # the report's figures are looked at in tests/test_report.py
    ran = 0
    for line in lines[1:]:
        argv = shlex.split(line, comments=True)
        if argv[0] == "sysid-jms":
            code = main(argv[1:])
            out, err = capsys.readouterr()
            assert code == 0, (line, err)
            assert out, line  # each example says what it did
            rows = [r for r in out.splitlines() if set(r) & set("┃│┏┗└┡")]  # the tables'
            assert all(len(r) <= 80 for r in rows), (line, out)  # (prose the terminal wraps)
            assert "\N{HORIZONTAL ELLIPSIS}" not in out, (line, out)
            ran += 1
        else:
            subprocess.run(["bash", "-c", line], cwd=clone, check=True)
    assert ran >= 8
    # every output is in out/, which git ignores; the examples need nothing but the clone
    made = files_in(clone) - tracked
    assert made and all(p.parts[0] == "out" for p in made), sorted(made)
    assert "/out/" in (ROOT / ".gitignore").read_text().split()
    assert (clone / "out" / "report.html").read_text().startswith("<!DOCTYPE html>")


def test_the_setup_examples_are_what_ci_and_the_run_test_run():
    install_and_run, install_and_test = blocks("setup")
    ci = (ROOT / ".ci" / "run").read_text().strip().splitlines()[-1]
    assert install_and_test.strip() == ci
    run = install_and_run.strip().split(" && ")[-1]
    assert run == (
        ".venv/bin/sysid-jms run protocols/elbow_fe_dedicated.toml "
        "protocols/elbow_fe_decoupled.toml --out runs/elbow"
    )  # tests/test_batch_run.py's run_dir fixture runs exactly this job
    assert "/runs/" in (ROOT / ".gitignore").read_text().split()


def test_the_live_example_parses(tmp_path, monkeypatch):
    (live,) = blocks("live")
    fresh_clone(tmp_path)
    monkeypatch.chdir(tmp_path)
    for line in commands(live):
        argv = shlex.split(line.rstrip(" &"), comments=True)
        assert argv[0] == ".venv/bin/sysid-jms"
        ctx = click.Context(cli, info_name="sysid-jms")
        name, *rest = argv[1:]
        command = cli.get_command(ctx, name)
        try:
            command.make_context(name, rest, parent=ctx)
        except click.UsageError as exc:  # pragma: no cover - the failure's message
            pytest.fail(f"{line}: {exc}")
