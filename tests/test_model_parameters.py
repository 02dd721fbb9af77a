"""Parameter records and the NAME=VALUE parser, with hypothesis properties."""

from __future__ import annotations

import math

import pytest
from hypothesis import given
from hypothesis import strategies as st

from sysid_jms.exceptions import ParameterError, SysidError
from sysid_jms.model import PARAMETER_NAMES, PARAMETER_SPECS, Parameters, parse_assignment, preset

names = st.sampled_from(PARAMETER_NAMES)
finite = st.floats(allow_nan=False, allow_infinity=False)


# the documented ranges (docs/model.md), written out here: what the model's arithmetic handles
RANGES = {"N/m": (1e-3, 1e12), "kg": (1e-9, 1e6), "N s/m": (0.0, 1e9), "s": (0.0, 10.0)}


@given(names, st.floats(min_value=1e-3, max_value=10.0))
def test_assignment_round_trips_any_valid_value(name, value):
    assert parse_assignment(f"{name}={value!r}") == (name, value)
    assert parse_assignment(f"  {name} = {value:.17g} ") == (name, value)


@given(names, finite)
def test_assignment_accepts_exactly_the_admissible_range(name, value):
    spec = PARAMETER_SPECS[name]
    low, high = RANGES[spec.unit]
    ok = (value > 0 if spec.strictly_positive else value >= 0) and low <= value <= high
    if ok:
        assert parse_assignment(f"{name}={value!r}")[1] == value
    else:
        with pytest.raises(ParameterError, match=name):
            parse_assignment(f"{name}={value!r}")


@given(st.text(min_size=1).filter(lambda s: "=" not in s and s.strip() not in PARAMETER_NAMES))
def test_unknown_names_are_rejected(name):
    with pytest.raises(ParameterError):
        parse_assignment(f"{name}=1.0")


@given(names, st.text().filter(lambda s: _not_a_float(s)))
def test_non_numbers_are_rejected_naming_the_parameter(name, raw):
    with pytest.raises(ParameterError, match=name):
        parse_assignment(f"{name}={raw}")


def _not_a_float(text):
    try:
        return not math.isfinite(float(text))
    except ValueError:
        return True


def test_parameters_are_frozen_validated_and_errors_are_value_errors():
    p = preset("table1")
    with pytest.raises(AttributeError):
        p.k_ag = 1.0  # type: ignore[misc]
    with pytest.raises(ValueError, match="m_lc"):
        p.replace(m_lc=0.0)
    with pytest.raises(SysidError, match="unknown parameter"):
        p.replace(k_xx=1.0)
    with pytest.raises(ParameterError, match="expected a number"):
        Parameters(**{**p.to_dict(), "k_ag": True})
    assert Parameters.from_mapping(p.to_dict()) == p
    assert list(p.to_dict()) == list(PARAMETER_NAMES)


def test_presets_differ_only_in_damping_and_delay():
    t, d = preset("table1").to_dict(), preset("damped").to_dict()
    changed = {k for k in t if t[k] != d[k]}
    assert changed == {"c_el", "c_ag", "c_ant", "c_lc", "tau"}
    assert all(t[k] == 0.0 for k in changed)
