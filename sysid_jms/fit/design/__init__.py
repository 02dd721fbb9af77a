"""Sequential experiment design: the next step that shrinks a named target's uncertainty fastest.

By role: :mod:`.noise` (a candidate's expected sigma), :mod:`.information`
(the Fisher information of the data so far and of a candidate, and the
target's criterion, judged as the fit judges a derived quantity),
:mod:`.candidates` (the candidate set, each planned and checked against the
protocol's limits), :mod:`.choose` (the ranking) and :mod:`.stopping` (when
to stop). The loop that plays the steps is
:func:`sysid_jms.batch.design_loop.run_design_loop`. See docs/design.md.
"""

from __future__ import annotations

from .candidates import Candidate, CandidateSet, plan_candidate, plan_step
from .choose import TARGETS, Design, Scored, Target, design_next_step
from .information import Prior
from .noise import NoiseModel, scheduled_command
from .stopping import StopDecision, StopReason, StopRule, should_stop, target_quantity, target_width

__all__ = [
    "TARGETS",
    "Candidate",
    "CandidateSet",
    "Design",
    "NoiseModel",
    "Prior",
    "Scored",
    "StopDecision",
    "StopReason",
    "StopRule",
    "Target",
    "design_next_step",
    "plan_candidate",
    "plan_step",
    "scheduled_command",
    "should_stop",
    "target_quantity",
    "target_width",
]
