"""A live step grows on a view of itself: each growth costs the same however long the sweep is.

The LSL rig's send loop grows a step's plan each time an adaptive dwell's
answer is late (:mod:`sysid_jms.acquisition.live_dwell`). Growing the whole
sweep's plan rebuilt every later step on every growth (0.46 s at 10 000
steps, in the send loop). The step now grows alone, and the sweep's plan is
grown once, between steps, by the sweep. Checked on the scripted rig of
tests/test_lsl_adaptive.py (virtual time): every growth in the send loop
works on one step, and the plan it gives is the one growing the whole sweep
by the same periods gives.
"""

from __future__ import annotations

from test_lsl_adaptive import SEQ, Recorder, SlowRule, play

import sysid_jms.acquisition.live_dwell as live_dwell
from sysid_jms.archive import read_info
from sysid_jms.excitation.sequence import extend_step


def test_a_late_growing_step_grows_alone_and_gives_the_whole_plans_growth(tmp_path, monkeypatch):
    """Every answer late: steps 0 and 1 grow chunk by chunk, each growth on the step alone.

    It fails if a growth in the send loop rebuilds the sweep (a call on both
    steps), or if the step's view
    drifts from the whole plan (the archived windows differ from the whole
    plan grown by the archived periods).
    """
    sizes: list[int] = []
    real = live_dwell.extend_step

    def spy(sequence, index, periods):
        sizes.append(len(sequence.steps))
        return real(sequence, index, periods)

    monkeypatch.setattr(live_dwell, "extend_step", spy)
    fake = Recorder()
    out = play(fake, SlowRule(fake, {0: "target", 1: None}), tmp_path)
    info = read_info(out)
    assert info.complete and len(info.steps) == 2 == len(SEQ.steps)
    grown = sum(1 for s in info.steps if s.extended_periods)
    assert grown == 2
    # each step grew by several late chunks, each on the step alone; the rig never
    # rebuilt the sweep's plan (the sweep does, once, between steps)
    assert sizes.count(1) >= 2 * grown and len(sizes) == sizes.count(1)
    whole = SEQ
    for s in info.steps:
        whole = extend_step(whole, s.index, s.extended_periods)
        planned = whole.steps[s.index]
        assert (s.n_measure, s.n_samples) == (planned.n_measure, planned.n_samples)
