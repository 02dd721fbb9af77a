"""Package hygiene: exported names, module docstrings, lint."""

from __future__ import annotations

import importlib
import inspect
import pkgutil
import subprocess
import sys
from pathlib import Path

import pytest

import sysid_jms

ROOT = Path(__file__).resolve().parents[1]
MODULES = [
    importlib.import_module(m.name)
    for m in pkgutil.walk_packages(sysid_jms.__path__, prefix="sysid_jms.")
]


@pytest.mark.parametrize("module", [sysid_jms, *MODULES], ids=lambda m: m.__name__)
def test_all_lists_exactly_the_public_names_defined_here(module):
    assert module.__doc__ and module.__doc__.strip(), "every module says what it owns"
    exported = set(module.__all__)
    for name in exported:
        assert hasattr(module, name), f"{module.__name__}.__all__ names missing {name}"
    defined = {
        name
        for name, obj in vars(module).items()
        if not name.startswith("_")
        and (inspect.isfunction(obj) or inspect.isclass(obj))
        and obj.__module__ == module.__name__
    }
    assert defined <= exported, f"public but not in __all__: {sorted(defined - exported)}"


def test_public_functions_have_docstrings():
    for module in MODULES:
        for name in module.__all__:
            obj = getattr(module, name)
            if inspect.isfunction(obj) or inspect.isclass(obj):
                assert inspect.getdoc(obj), f"{module.__name__}.{name} has no docstring"


@pytest.mark.parametrize("command", [["check"], ["format", "--check"]], ids=" ".join)
def test_ruff_is_clean(command):
    proc = subprocess.run(
        [sys.executable, "-m", "ruff", *command, "--no-cache", str(ROOT)],
        capture_output=True,
        text=True,
    )
    assert proc.returncode == 0, proc.stdout + proc.stderr


def test_console_script_runs():
    proc = subprocess.run(
        [sys.executable, "-m", "sysid_jms", "model", "--json"], capture_output=True, text=True
    )
    assert proc.returncode == 0, proc.stderr
    assert '"frequency_hz"' in proc.stdout
