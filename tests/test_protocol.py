"""Protocol parsing and validation: shipped protocols, bad keys and values, limits."""

from __future__ import annotations

import json
import os
import re

import pytest
from helpers import PROTOCOLS, ROOT, protocol_text
from hypothesis import given
from hypothesis import strategies as st

from sysid_jms.exceptions import InputFileError, ProtocolError
from sysid_jms.excitation import build_sequence, load_protocol, parse_protocol
from sysid_jms.excitation.protocol import MAX_ALPHA, MAX_PROTOCOL_BYTES, NAME_PATTERN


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
            "[nominal].m_el must be >= 1e-06, got -1.0",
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
    with pytest.raises(InputFileError, match="no protocol at"):
        load_protocol(tmp_path / "missing.toml")
    bad = tmp_path / "bin.toml"
    bad.write_bytes(b"\xff\xfe\x00")
    with pytest.raises(InputFileError, match="not UTF-8"):
        load_protocol(bad)
    big = tmp_path / "big.toml"
    big.write_text(protocol_text() + "#" * MAX_PROTOCOL_BYTES)
    with pytest.raises(InputFileError, match="larger than 1048576 bytes"):
        load_protocol(big)


def test_a_fifo_or_a_device_is_refused_before_it_is_read(tmp_path):
    fifo = tmp_path / "fifo.toml"
    os.mkfifo(fifo)  # no writer: a plain open would block forever
    with pytest.raises(InputFileError, match="not a regular file"):
        load_protocol(fifo)
    zero = tmp_path / "zero.toml"
    zero.symlink_to("/dev/zero")  # endless: a plain read would never finish
    with pytest.raises(InputFileError, match="not a regular file"):
        load_protocol(zero)
    with pytest.raises(InputFileError, match="is a folder"):
        load_protocol(tmp_path)


def test_every_shipped_protocol_and_example_parses_and_plans():
    files = sorted(PROTOCOLS.glob("*.toml")) + sorted((ROOT / "data").glob("*.toml"))
    assert len(files) == 8
    for path in files:
        protocol = load_protocol(path)
        assert re.fullmatch(NAME_PATTERN, protocol.name)
        assert len(build_sequence(protocol).steps) >= 5


@pytest.mark.parametrize(
    "name",
    [
        "/abs/x",
        "../../x",
        "a/b",
        "a\\\\b",
        ".",
        "..",
        ".hidden",
        "-rf",
        "",
        "a b",
        "caf\u00e9",
        "x\\n",
        "x" * 65,
    ],
)
def test_a_name_that_is_not_a_plain_file_name_is_refused(name):
    text = protocol_text().replace('name = "test"', f"name = {json.dumps(name)}")
    with pytest.raises(ProtocolError, match="name must be a plain file name"):
        parse_protocol(text)


@pytest.mark.parametrize("name", ["smoke", "short_1.5", "a-b.c", "A0", "x" * 64, "run.2024-01"])
def test_plain_file_names_are_kept(name):
    assert parse_protocol(protocol_text().replace('name = "test"', f'name = "{name}"')).name == name


_BOUNDS = [
    # (old text, new text, message): every key refuses a value above its bound, naming both
    ("sample_rate_hz = 2000.0", "sample_rate_hz = 2e6", "sample_rate_hz must be <= 1e+06"),
    ("alpha = 1.5", "alpha = 1e300", "alpha must be <= 5, got 1e+300"),
    ("alpha = 1.5", "alpha = 5.01", "alpha must be <= 5"),
    ("pretension_n = 40.0", "pretension_n = 2e4", "pretension_n must be <= 10000"),
    ("settle_cycles = 3", "settle_cycles = 1e9", "[timing].settle_cycles must be <= 1000"),
    ("settle_min_s = 0.2", "settle_min_s = 601", "[timing].settle_min_s must be <= 600"),
    ("measure_cycles = 5", "measure_cycles = 1001", "[timing].measure_cycles must be <= 1000"),
    ("measure_min_s = 0.5", "measure_min_s = 1e9", "[timing].measure_min_s must be <= 600"),
    ("ramp_s = 0.05", "ramp_s = 61", "[timing].ramp_s must be <= 60"),
    ("ramp_s = 0.05", "ramp_s = 0.05\nramp_cycles = 101", "[timing].ramp_cycles must be <= 100"),
    (
        "ramp_s = 0.05",
        "ramp_s = 0.05\nsettle_decay = 1e-12",
        "[timing].settle_decay must be >= 1e-09",
    ),
    ("values_hz = [3.0, 11.0, 30.0]", "values_hz = [0.001]", "values_hz[0] must be >= 0.1 Hz"),
    ("values_hz = [3.0, 11.0, 30.0]", "values_hz = [3.0, 1e-3]", "values_hz[1] must be >= 0.1 Hz"),
    ("tension_n = 5.0", "tension_n = 1e5", "[amplitude].tension_n must be <= 10000"),
    ("max_command_mps = 0.1", "max_command_mps = 11", "[amplitude].max_command_mps must be <= 10"),
    ("max_tension_n = 100.0", "max_tension_n = 1e300", "[limits].max_tension_n must be <= 10000"),
    ("min_tension_n = 5.0", "min_tension_n = 2e4", "[limits].min_tension_n must be <= 10000"),
    ("max_velocity_mps = 0.3", "max_velocity_mps = 1e3", "[limits].max_velocity_mps must be <= 10"),
    ("max_displacement_m = 0.02", "max_displacement_m = 2", "max_displacement_m must be <= 1"),
    ('preset = "damped"', 'preset = "damped"\nm_el = 1e300', "[nominal].m_el must be <= 1000"),
    ('preset = "damped"', 'preset = "damped"\nk_ag = 1e12', "[nominal].k_ag must be <= 1e+08"),
    ('preset = "damped"', 'preset = "damped"\ntau = 2.0', "[nominal].tau must be <= 0.1"),
    ('preset = "damped"', 'preset = "damped"\nc_el = -1', "[nominal].c_el must be >= 0"),
    ('name = "test"', 'name = "test"\ndescription = "' + "d" * 5000 + '"', "at most 4096"),
    ('preset = "damped"', 'preset = "' + "p" * 200 + '"', "[nominal].preset must be at most 128"),
    ("[nominal]", '[rig]\nkind = "lsl"\nname = "' + "n" * 200 + '"\n[nominal]', "[rig].name must"),
    # an integer beyond a float's range is compared, never converted (no OverflowError)
    (
        "settle_cycles = 3",
        "settle_cycles = 1" + "0" * 400,
        "[timing].settle_cycles must be <= 1000",
    ),
    ("settle_cycles = 3", "settle_cycles = 1e400", "[timing].settle_cycles must be finite"),
    ("settle_cycles = 3", "settle_cycles = nan", "[timing].settle_cycles must be finite"),
    ("settle_cycles = 3", "settle_cycles = -inf", "[timing].settle_cycles must be finite"),
]


@pytest.mark.parametrize(("old", "new", "needle"), _BOUNDS)
def test_every_key_has_an_upper_bound_named_in_its_message(old, new, needle):
    text = protocol_text()
    assert old in text
    with pytest.raises(ProtocolError) as err:
        parse_protocol(text.replace(old, new, 1))
    assert needle in str(err.value)
    assert len(str(err.value)) < 300 and "\n" not in str(err.value)


def test_grid_keys_have_bounds_too():
    grid = 'spacing = "log"\nstart_hz = {start}\nstop_hz = 30.0\ncount = {count}\nsnap = true'
    base = protocol_text().replace(
        'spacing = "list"\nvalues_hz = [3.0, 11.0, 30.0]\nsnap = true', grid
    )
    with pytest.raises(ProtocolError, match=r"\[frequencies\].start_hz must be >= 0.1, got 0.001"):
        parse_protocol(base.format(start=1e-3, count=5))
    with pytest.raises(ProtocolError, match=r"\[frequencies\].count must be <= 10000"):
        parse_protocol(base.format(start=1.0, count=10**6))
    many = protocol_text().replace(
        "[3.0, 11.0, 30.0]", repr([1.0 + i / 1000 for i in range(10001)])
    )
    with pytest.raises(ProtocolError, match=r"values_hz must hold at most 10000 frequencies"):
        parse_protocol(many)
    command = protocol_text().replace(
        'mode = "tension"\ntension_n = 5.0\nmax_command_mps = 0.1',
        'mode = "command"\ncommand_mps = 20',
    )
    with pytest.raises(ProtocolError, match=r"\[amplitude\].command_mps must be <= 10"):
        parse_protocol(command)


def test_messages_stay_on_one_short_line_whatever_the_value():
    texts = [
        protocol_text().replace('name = "test"', 'name = "test"\n"odd\\nkey" = 1'),
        protocol_text().replace("settle_cycles = 3", 'settle_cycles = "' + "x" * 10_000 + '"'),
        protocol_text().replace("[nominal]", "[nominal]\n" + "x = [" * 2000 + "]" * 2000),
        "count = " + "9" * 5000,  # an integer longer than Python converts
    ]
    for text in texts:
        with pytest.raises(ProtocolError) as err:
            parse_protocol(text, source="p.toml")
        message = str(err.value)
        assert message.startswith("p.toml: ") and "\n" not in message and len(message) < 400


def test_plan_bounds_per_step_and_per_sweep():
    def plan(**edits):
        text = protocol_text(settle_auto="false")
        for old, new in edits.items():
            text = text.replace(old, new)
        return build_sequence(parse_protocol(text))

    long_step = {
        "settle_min_s = 0.2": "settle_min_s = 600",
        "measure_min_s = 0.5": "measure_min_s = 600",
    }
    with pytest.raises(
        ProtocolError, match=r"step 0 \(3 Hz\) would last about 1202 s, more than 1200 s"
    ):
        plan(**long_step)
    dense = {
        "sample_rate_hz = 2000.0": "sample_rate_hz = 1e6",
        "measure_min_s = 0.5": "measure_min_s = 20",
    }
    with pytest.raises(ProtocolError, match=r"step 0 .* samples, more than 1e\+07 per step"):
        plan(**dense)
    freqs = repr([1.0 + i / 100 for i in range(400)])
    sweep = {"[3.0, 11.0, 30.0]": freqs, "measure_min_s = 0.5": "measure_min_s = 120"}
    with pytest.raises(
        ProtocolError, match=r"sweep would last more than 43200 s .*reached at step"
    ):
        plan(**sweep)


@pytest.mark.parametrize(
    ("old", "new"),
    [
        (
            'mode = "tension"\ntension_n = 5.0\nmax_command_mps = 0.1',
            'mode = "command"\ncommand_mps = 5e-324',
        ),
        ("tension_n = 5.0", "tension_n = 1e-310"),
    ],
)
def test_a_step_of_zero_or_subnormal_amplitude_is_refused(old, new):
    protocol = parse_protocol(protocol_text().replace(old, new))
    with pytest.raises(ProtocolError, match=r"step 0 .*zero, subnormal or not finite"):
        build_sequence(protocol)


def test_the_largest_alpha_still_plans_real_amplitudes():
    text = protocol_text(tension=1.0).replace("alpha = 1.5", f"alpha = {MAX_ALPHA}")
    seq = build_sequence(parse_protocol(text))
    assert all(s.amplitude_mps > 1e-4 and s.displacement_m > 1e-7 for s in seq.steps)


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
