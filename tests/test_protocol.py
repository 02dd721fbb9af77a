"""Protocol parsing and validation: shipped protocols, bad keys and values, limits."""

from __future__ import annotations

import pytest
from helpers import PROTOCOLS, protocol_text
from hypothesis import given
from hypothesis import strategies as st

from sysid_jms.exceptions import InputFileError, ProtocolError
from sysid_jms.excitation import build_sequence, load_protocol, parse_protocol


def test_shipped_protocols_parse_and_plan():
    dec = load_protocol(PROTOCOLS / "elbow_fe_decoupled.toml")
    ded = load_protocol(PROTOCOLS / "elbow_fe_dedicated.toml")
    smoke = load_protocol(PROTOCOLS / "smoke.toml")
    assert dec.alpha == 1.5 and dec.mode == "decoupled"
    assert ded.alpha == 0.0 and ded.mode == "dedicated"
    for p in (dec, ded):
        seq = build_sequence(p)
        f = [s.frequency_hz for s in seq.steps]
        assert len(f) >= 20 and f[0] == pytest.approx(1.0) and f[-1] == pytest.approx(80.0)
    smoke_seq = build_sequence(smoke)
    assert 4 <= len(smoke_seq.steps) <= 6
    assert sum(s.n_measure + s.n_settle + 2 * s.n_ramp for s in smoke_seq.steps) / 5000 < 15
    assert smoke_seq.total_duration_s < 15


@pytest.mark.parametrize(
    ("edit", "needle"),
    [
        (lambda t: "bogus = 1\n" + t, "unknown key bogus"),
        (lambda t: t + "\nbogus = 1\n", "unknown key [nominal].bogus"),
        (
            lambda t: t.replace("ramp_s = 0.05", "ramp_s = 0.05\nramp_sec = 1"),
            "unknown key [timing].ramp_sec",
        ),
        (
            lambda t: t.replace("settle_cycles = 3", "settle_cycles = 0"),
            "[timing].settle_cycles must be >= 1",
        ),
        (
            lambda t: t.replace("sample_rate_hz = 2000.0", 'sample_rate_hz = "fast"'),
            "sample_rate_hz must be a number",
        ),
        (
            lambda t: t.replace("values_hz = [3.0, 11.0, 30.0]", "values_hz = [3.0, 1500.0]"),
            "below Nyquist",
        ),
        (
            lambda t: t.replace("values_hz = [3.0, 11.0, 30.0]", "values_hz = []"),
            "[frequencies].values_hz must be a non-empty list",
        ),
        (
            lambda t: t.replace('spacing = "list"', 'spacing = "octave"'),
            "[frequencies].spacing must be one of log, linear, list",
        ),
        (
            lambda t: t.replace("pretension_n = 40.0", "pretension_n = 200.0"),
            "pretension_n 200 N must lie between",
        ),
        (lambda t: t.replace('preset = "damped"', 'preset = "nope"'), "[nominal].preset"),
        (
            lambda t: t.replace('preset = "damped"', 'preset = "damped"\nm_el = -1.0'),
            "m_el: must be > 0",
        ),
        (
            lambda t: t.replace("alpha = 1.5", 'alpha = 1.5\nmode = "dedicated"'),
            "alpha must be 0 in dedicated mode",
        ),
        (
            lambda t: t.replace("max_command_mps = 0.1", "max_command_mps = -1"),
            "[amplitude].max_command_mps must be > 0",
        ),
        (
            lambda t: t.replace("snap = true", "snap = 1"),
            "[frequencies].snap must be true or false",
        ),
        (lambda t: t.replace("[limits]", "[limit]"), "unknown key limit"),
        (lambda t: t + "\n[rig]\nkind = 'usb'\n", "[rig].kind must be one of sim, lsl"),
        (lambda t: t.replace('name = "test"', "name = "), "not valid TOML"),
    ],
)
def test_bad_protocols_are_rejected_naming_the_key(edit, needle):
    with pytest.raises(ProtocolError) as err:
        parse_protocol(edit(protocol_text()), source="x.toml")
    assert needle in str(err.value)
    assert str(err.value).startswith("x.toml: ")


def test_amplitudes_beyond_limits_are_refused_naming_step_and_limit():
    # a 60 N tension amplitude on 40 N pretension dips below the slack margin
    with pytest.raises(ProtocolError, match=r"step 0 \(2.999 Hz\).*min_tension_n 5 N"):
        build_sequence(parse_protocol(protocol_text(tension=60.0, max_tension=200.0)))
    with pytest.raises(ProtocolError, match=r"step 0 .*max_tension_n 60 N"):
        build_sequence(parse_protocol(protocol_text(tension=25.0, max_tension=60.0)))
    slow = protocol_text().replace("max_velocity_mps = 0.3", "max_velocity_mps = 0.05")
    with pytest.raises(ProtocolError, match=r"step \d .*max_velocity_mps 0.05 m/s"):
        build_sequence(parse_protocol(slow))
    short = protocol_text().replace("max_displacement_m = 0.02", "max_displacement_m = 1e-4")
    with pytest.raises(ProtocolError, match=r"step 0 .*max_displacement_m 0.0001 m"):
        build_sequence(parse_protocol(short))


def test_auto_settle_refuses_an_undamped_nominal_model():
    text = protocol_text().replace('preset = "damped"', 'preset = "table1"')
    with pytest.raises(ProtocolError, match="settle_auto needs a damped nominal"):
        build_sequence(parse_protocol(text))


def test_unreadable_protocol_file(tmp_path):
    with pytest.raises(InputFileError, match="cannot read protocol"):
        load_protocol(tmp_path / "missing.toml")
    bad = tmp_path / "bin.toml"
    bad.write_bytes(b"\xff\xfe\x00")
    with pytest.raises(InputFileError, match="not UTF-8"):
        load_protocol(bad)


@given(st.from_regex(r"[a-z][a-z_]{0,12}", fullmatch=True))
def test_any_unknown_timing_key_is_rejected(key):
    known = {
        "settle_cycles",
        "settle_min_s",
        "settle_auto",
        "settle_decay",
        "measure_cycles",
        "measure_min_s",
        "ramp_s",
        "ramp_cycles",
    }
    text = protocol_text().replace("[timing]\n", f"[timing]\n{key} = 1.0\n")
    if key in known:
        return
    with pytest.raises(ProtocolError, match=rf"unknown key \[timing\]\.{key}"):
        parse_protocol(text)


@given(st.floats(1.0, 50.0), st.floats(0.0, 3.0))
def test_valid_timing_values_are_kept(cycles, seconds):
    text = protocol_text().replace(
        "measure_cycles = 5\nmeasure_min_s = 0.5",
        f"measure_cycles = {cycles!r}\nmeasure_min_s = {seconds!r}",
    )
    p = parse_protocol(text)
    assert p.timing.measure_cycles == cycles and p.timing.measure_min_s == seconds
