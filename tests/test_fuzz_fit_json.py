"""Fuzz: forged FIT.json files (the valid example, mutated) never give a traceback.

Hypothesis takes ``reports/example_FIT.json`` and, at random key paths,
replaces values with wrong types (strings, lists, objects, null, booleans, huge
and negative numbers, NaN as a string and as a literal), deletes keys or adds
keys. ``sysid-jms report`` and ``sysid-jms model --params`` must then exit 0
with nothing on stderr, or 2 with exactly one ``error:`` line, and never raise
(warnings are errors in this suite, so a numpy overflow warning fails too).
"""

from __future__ import annotations

import copy
import json
import tempfile
from pathlib import Path

import pytest
from hypothesis import HealthCheck, event, given, note, settings
from hypothesis import strategies as st

import sysid_jms.report.render as render
from sysid_jms.cli import main

ROOT = Path(__file__).resolve().parents[1]
EXAMPLE = json.loads((ROOT / "reports" / "example_FIT.json").read_text(encoding="utf-8"))

WRONG_VALUES = st.one_of(
    st.sampled_from(
        [
            "",
            "abc",
            "NaN",
            "Infinity",
            "-1e999",
            "$\\foo$",
            None,
            True,
            False,
            [],
            [1.0, 2.0],
            [[]],
            {},
            {"value": 1.0},
            {"a": {"b": None}},
            1e308,
            -1e308,
            10**300,
            10**400,
            2**63,
            2**64 + 1,
            -1,
            -1.0,
            0,
            0.0,
            1e-300,
            5e-324,
            float("nan"),
            float("inf"),
            -float("inf"),
        ]
    ),
    st.text(max_size=6),
    st.integers(min_value=-(2**70), max_value=2**70),
    st.floats(allow_nan=False, allow_infinity=False),
)
NEW_KEYS = st.sampled_from(["extra", "value", "k_zz", "alpha=9", "ideal_alpha", "note", ""])


@st.composite
def mutated_fit_json(draw, base=EXAMPLE):
    """The example with 1 to 3 mutations at random key paths; notes say which."""
    doc = copy.deepcopy(base)
    for _ in range(draw(st.integers(1, 3))):
        node, path = doc, []
        while True:
            keys = list(node) if isinstance(node, dict) else list(range(len(node)))
            key = draw(st.sampled_from(keys))
            child = node[key]
            if isinstance(child, (dict, list)) and child and draw(st.integers(0, 3)) > 0:
                node, path = child, [*path, key]
                continue
            break
        op = draw(st.sampled_from(["replace", "replace", "replace", "delete", "add"]))
        where = "/".join(map(str, [*path, key]))
        if op == "replace":
            node[key] = draw(WRONG_VALUES)
            note(f"replace {where} with {node[key]!r:.60}")
        elif op == "delete":
            del node[key]
            note(f"delete {where}")
        elif isinstance(node, dict):
            new = draw(NEW_KEYS)
            node[new] = draw(WRONG_VALUES)
            note(f"add {'/'.join(map(str, [*path, new]))} = {node[new]!r:.60}")
        else:
            node.append(draw(WRONG_VALUES))
            note(f"append to {'/'.join(map(str, path))}")
        if not (isinstance(doc, dict) and doc):
            break
    return doc


def _write(folder: Path, doc) -> Path:
    path = folder / "FIT.json"
    path.write_text(json.dumps(doc, allow_nan=True), encoding="utf-8")
    return path


def _check_outcome(code: int, capsys) -> None:
    captured = capsys.readouterr()
    lines = captured.err.strip().splitlines()
    assert "Traceback" not in captured.err
    if code == 0:
        assert lines == [], captured.err
        event("exit 0")
    else:
        assert code == 2, captured.err
        assert len(lines) == 1 and lines[0].startswith("error: "), captured.err
        event(f"exit 2: {_kind(lines[0])}")


def _kind(line: str) -> str:
    for needle in ("cannot parse", "beyond what the model", "misses the key", "unknown parameter"):
        if needle in line:
            return needle
    return "expected ..." if "expected" in line or "must be" in line else "other"


SUPPRESS = [HealthCheck.function_scoped_fixture, HealthCheck.too_slow, HealthCheck.data_too_large]


@settings(max_examples=100, suppress_health_check=SUPPRESS)
@given(doc=mutated_fit_json())
def test_model_params_with_forged_fit_json(capsys, doc):
    with tempfile.TemporaryDirectory() as folder:
        path = _write(Path(folder), doc)
        capsys.readouterr()
        code = main(["model", "--params", str(path), "--json"])
        _check_outcome(code, capsys)


@pytest.fixture
def cheap_png(monkeypatch):
    """Build every figure but skip rasterising it (about 1.5 s a figure).

    The figures still receive the forged data; drawing them is covered by the
    slow odd-but-valid reports in test_fit_json.py.
    """
    drawn = []

    def png(fig):
        drawn.append(fig)
        return ""

    monkeypatch.setattr(render, "_png", png)
    return drawn


@settings(max_examples=25, suppress_health_check=SUPPRESS)
@given(doc=mutated_fit_json())
def test_report_with_forged_fit_json(capsys, cheap_png, doc):
    with tempfile.TemporaryDirectory() as folder:
        path = _write(Path(folder), doc)
        out = Path(folder) / "r.html"
        capsys.readouterr()
        code = main(["report", str(path), "--out", str(out)])
        _check_outcome(code, capsys)
        assert out.exists() == (code == 0)
        assert sorted(p.name for p in Path(folder).iterdir()) == sorted(
            ["FIT.json", "r.html"] if code == 0 else ["FIT.json"]
        )
