"""Fuzzing protocols through the CLI: any text gives exit 0, or 2 with one ``error:`` line.

Hypothesis builds protocol TOML from a small valid protocol by changing values
(wrong types, huge, tiny, negative, NaN-like and 400-digit numbers, odd names,
odd strings, arrays and tables), dropping keys, adding unknown ones, or by
writing plain garbage; ``excitation`` and a few ``sweep`` runs must never raise,
never write outside their output folder, and stay quick (every number is
bounded, and anything that could still hang is cut by an alarm).
"""

from __future__ import annotations

import contextlib
import io
import json
import math
import os
import re
import tempfile
from pathlib import Path

from helpers import bounded
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from sysid_jms.cli import main
from sysid_jms.excitation import build_sequence, parse_protocol

#: The valid protocol the fuzzer starts from: 1 kHz, three frequencies, about 4 s.
BASE = {
    "name": "fuzz",
    "description": "fuzzed",
    "sample_rate_hz": 1000.0,
    "alpha": 1.5,
    "pretension_n": 40.0,
    "frequencies": {"spacing": "list", "values_hz": [3.0, 11.0, 30.0], "snap": True},
    "timing": {
        "settle_cycles": 2,
        "settle_min_s": 0.1,
        "settle_auto": False,
        "settle_decay": 1e-3,
        "measure_cycles": 3,
        "measure_min_s": 0.3,
        "ramp_s": 0.05,
        "ramp_cycles": 1,
    },
    "amplitude": {"mode": "tension", "tension_n": 5.0, "max_command_mps": 0.1},
    "limits": {
        "max_tension_n": 100.0,
        "min_tension_n": 5.0,
        "max_velocity_mps": 0.3,
        "max_displacement_m": 0.02,
    },
    "rig": {"kind": "sim"},
    "nominal": {"preset": "damped"},
}
#: Plans longer than this are valid but slow to write as CSV: they are parsed and
#: planned only (planning a sweep at its bounds is quick).
_MAX_CSV_SAMPLES = 300_000
#: Longest sweep run in full (the simulated rig computes it faster than real time).
_MAX_SWEEP_SAMPLES = 20_000
_ALARM_S = 120

_BARE_KEY = re.compile(r"[A-Za-z0-9_-]+")


def _toml_string(text: str) -> str:
    # JSON's escapes are TOML's, but for characters beyond the BMP (kept as they are here)
    return json.dumps(text, ensure_ascii=False).replace("\x7f", "\\u007f")


def _toml_key(key: str) -> str:
    return key if _BARE_KEY.fullmatch(key) else _toml_string(key)


def _toml_value(value: object) -> str:
    if isinstance(value, bool):
        return "true" if value else "false"
    if isinstance(value, int):
        return str(value)
    if isinstance(value, float):
        if math.isnan(value):
            return "nan"
        if math.isinf(value):
            return "inf" if value > 0 else "-inf"
        return repr(value)
    if isinstance(value, str):
        return _toml_string(value)
    if isinstance(value, list):
        return "[" + ", ".join(_toml_value(v) for v in value) + "]"
    if isinstance(value, dict):
        return "{" + ", ".join(f"{_toml_key(k)} = {_toml_value(v)}" for k, v in value.items()) + "}"
    raise TypeError(value)


def to_toml(data: dict) -> str:
    """Write a dict as TOML: scalars first, then one table per dict value."""
    lines = [
        f"{_toml_key(k)} = {_toml_value(v)}" for k, v in data.items() if not isinstance(v, dict)
    ]
    for key, value in data.items():
        if isinstance(value, dict):
            lines.append(f"\n[{_toml_key(key)}]")
            lines += [f"{_toml_key(k)} = {_toml_value(v)}" for k, v in value.items()]
    return "\n".join(lines) + "\n"


numbers = st.one_of(
    st.floats(allow_nan=True, allow_infinity=True),
    st.sampled_from([0.0, -0.0, 5e-324, 1e-310, 1e-300, 1e300, 1e308, -1.0, 1e9, 2.0**63]),
    st.integers(min_value=-(2**70), max_value=2**70),
    st.sampled_from([10**400, -(10**400), 2**64, 2**63, 0, 1, 10000, 10001]),
    st.floats(min_value=1e-3, max_value=1e3),
)
odd_names = st.sampled_from(
    ["/abs/x", "../../x", "..", ".", ".hidden", "a/b", "a\\b", "-rf", "", "x" * 200, "\n", "ok"]
)
values = st.one_of(
    numbers,
    odd_names,
    st.text(max_size=30),
    st.booleans(),
    st.lists(numbers, max_size=4),
    st.dictionaries(st.sampled_from(["a", "kind", "x y"]), numbers, max_size=2),
    st.sampled_from(["log", "linear", "list", "command", "tension", "lsl", "table1", "damped"]),
)
unknown_keys = st.one_of(
    st.from_regex(r"[a-z_]{1,12}", fullmatch=True), st.text(min_size=1, max_size=10)
)


@st.composite
def protocol_texts(draw, changes=(0, 1, 1, 1, 2, 3)) -> str:
    """A protocol text: the base one with a few keys changed, dropped or added, or garbage."""
    if draw(st.integers(0, 19)) == 0:
        return draw(st.text(max_size=200))
    data = json.loads(json.dumps(BASE))  # a deep copy
    for _ in range(draw(st.sampled_from(changes))):
        section = draw(
            st.sampled_from([None, *[k for k, v in BASE.items() if isinstance(v, dict)]])
        )
        table = data if section is None else data.setdefault(section, {})
        if not isinstance(table, dict):
            continue
        action = draw(st.sampled_from(["change", "change", "change", "drop", "add"]))
        keys = sorted(k for k, v in table.items() if not isinstance(v, dict))
        if action == "add" or not keys:
            table[draw(unknown_keys)] = draw(values)
        elif action == "drop":
            del table[draw(st.sampled_from(keys))]
        else:
            table[draw(st.sampled_from(keys))] = draw(values)
    if draw(st.integers(0, 9)) == 0:  # a table replaced by a value
        data[draw(st.sampled_from(["timing", "limits", "frequencies"]))] = draw(values)
    if draw(st.booleans()):  # a grid instead of a list, one of its keys fuzzed
        grid = {"spacing": draw(st.sampled_from(["log", "linear"])), "start_hz": 2.0}
        grid |= {"stop_hz": 40.0, "count": 3}
        grid[draw(st.sampled_from(["start_hz", "stop_hz", "count"]))] = draw(numbers)
        data["frequencies"] = grid
    return to_toml(data)


def _tree(root: Path) -> set[str]:
    return {str(p.relative_to(root)) for p in root.rglob("*")}


def _planned_samples(text: str) -> int | None:
    """Samples of the plan, or None if the protocol is refused (the CLI must say why)."""
    try:
        text.encode("utf-8")  # a lone surrogate is written as bytes that are not UTF-8
        return build_sequence(parse_protocol(text)).n_samples
    except UnicodeEncodeError:
        return None
    except ValueError:  # ProtocolError, ParameterError
        return None


def _run(argv: list[str]) -> tuple[int, str, str]:
    out, err = io.StringIO(), io.StringIO()
    with contextlib.redirect_stdout(out), contextlib.redirect_stderr(err), bounded(_ALARM_S):
        code = main(argv)
    return code, out.getvalue(), err.getvalue()


def _check(code: int, err: str, allowed: tuple[int, ...]) -> None:
    assert code in allowed, err
    assert "Traceback" not in err
    if code != 0:
        lines = err.strip().splitlines()
        assert len(lines) == 1 and lines[0].startswith("error: "), err


@settings(max_examples=100, suppress_health_check=[HealthCheck.too_slow])
@given(protocol_texts())
def test_excitation_of_any_protocol_text_is_exit_0_or_one_error_line(text):
    with tempfile.TemporaryDirectory() as tmp:
        root = Path(tmp)
        (root / "p.toml").write_text(text, encoding="utf-8", errors="surrogatepass")
        (root / "out").mkdir()
        before = _tree(root)
        samples = _planned_samples(text)
        if samples is not None and samples > _MAX_CSV_SAMPLES:
            return  # valid, and only slow to write out: parsing and planning were the test
        target = root / "out" / "cmd.csv"
        code, _, err = _run(["excitation", str(root / "p.toml"), "--out", str(target)])
        _check(code, err, (0, 2))
        assert (code == 0) == (samples is not None)
        new = _tree(root) - before
        assert new == ({"out/cmd.csv"} if code == 0 else set())  # nothing outside the output


@settings(max_examples=15, suppress_health_check=[HealthCheck.too_slow])
@given(protocol_texts(changes=(0, 1)))
def test_sweep_of_any_protocol_text_is_exit_0_or_one_error_line(text):
    samples = _planned_samples(text)
    if samples is not None and samples > _MAX_SWEEP_SAMPLES:
        return
    with tempfile.TemporaryDirectory() as tmp:
        root = Path(tmp)
        (root / "p.toml").write_text(text, encoding="utf-8", errors="surrogatepass")
        (root / "out").mkdir()
        before = _tree(root)
        target = root / "out" / "s.h5"
        argv = ["sweep", str(root / "p.toml"), "--out", str(target), "--rig", "sim"]
        code, _, err = _run(argv)
        _check(code, err, (0, 2, 3))  # 3: the simulated rig reached a limit (one line too)
        new = _tree(root) - before
        assert new <= {"out/s.h5"}, new
        if code == 0:
            assert new == {"out/s.h5"} and os.path.getsize(target) > 0
