"""The agonist's limits in the guard and the protocol, and what a refused step is.

Review findings on the agonist's limit: -inf passed the guard's check, a NaN
read "nan N above", a limit below the pretension passed the protocol (every sweep then stopped at
its first sample), and any SafetyAbort from ``play`` (a dwell rule's, after
samples were sent) was archived as a step refused before playing.
"""

from __future__ import annotations

import math

import numpy as np
import pytest
from test_agonist_limit import text_with

from sysid_jms.acquisition.safety import SampleGuard
from sysid_jms.archive import read_info, record_sweep
from sysid_jms.exceptions import ProtocolError, SafetyAbort, StepRefused
from sysid_jms.excitation import parse_protocol


def _guard(limits, n=8):
    u = np.zeros(n)
    return SampleGuard(limits, alpha=1.0, command_mps=u, displacement_m=u, sample_rate_hz=1000.0)


@pytest.mark.parametrize(
    ("agonist", "said"),
    [
        (-math.inf, "agonist tension not finite"),
        (math.nan, "agonist tension not finite"),
        (math.inf, "agonist tension not finite"),
        (1e4, "agonist tension 1e+04 N above max_agonist_tension_n"),
    ],
)
def test_the_guard_stops_on_an_agonist_tension_it_cannot_hold(agonist, said):
    """Row 3 of 8 breaks the agonist's limits: the stop is there, and says which."""
    limits = parse_protocol(text_with(300)).limits
    guard = _guard(limits)
    guard.sent(8)
    rows = np.column_stack([np.full(8, 40.0), np.zeros(8), np.arange(8.0)])
    ag = np.full(8, 50.0)
    ag[3] = agonist
    stop = guard.receive(
        rows,
        np.arange(8) / 1000.0,
        now_slot=8.0,
        locate=lambda t, i: i.astype(np.int64),
        agonist_n=ag,
    )
    assert stop is not None and stop.kind == "limit" and stop.index == 3
    assert said in stop.reason, stop.reason


def test_an_agonist_limit_below_the_pretension_is_refused_by_the_protocol():
    """The agonist at rest carries the pretension (40 N): a 30 N limit stops every sweep."""
    with pytest.raises(
        ProtocolError, match="max_agonist_tension_n 30 N must be above pretension_n"
    ):
        parse_protocol(text_with(30))


class _RuleRig:
    """A rig whose step raises a plain SafetyAbort after playing (a dwell rule's, say)."""

    def __init__(self, exc):
        from sysid_jms.acquisition import SimulatedRig

        self.inner, self.exc = SimulatedRig(seed=0), exc

    def __getattr__(self, name):
        return getattr(self.inner, name)

    def __enter__(self):
        return self

    def __exit__(self, *a):
        return False

    def play(self, sequence, index, dwell=None):
        if index == 1:
            raise self.exc
        return self.inner.play(sequence, index, dwell=dwell)


def test_only_a_step_refused_before_playing_is_archived_as_refused(tmp_path):
    """StepRefused writes /abort (refused); another SafetyAbort from play is not taken for one."""
    protocol = parse_protocol(text_with(300))
    refused = tmp_path / "refused.h5"
    with pytest.raises(SafetyAbort, match="nothing of the step was played"):
        record_sweep(protocol, refused, rig=_RuleRig(StepRefused("cannot hold it", 1)))
    info = read_info(refused)
    assert info.abort_refused and info.abort_step == 1 and len(info.steps) == 1
    other = tmp_path / "other.h5"
    with pytest.raises(SafetyAbort) as caught:
        record_sweep(protocol, other, rig=_RuleRig(SafetyAbort("a rule's stop", 1)))
    assert "nothing of the step was played" not in str(caught.value)
    assert not read_info(other).abort_refused
