"""``--rig``: a name after the colon belongs to the LSL rig only, and is not empty.

Before, ``--rig sim:anything`` ran the simulated rig (the name ignored) and
``--rig lsl:`` looked for the protocol's or the default rig name.
"""

from __future__ import annotations

import pytest

from sysid_jms.acquisition import open_rig
from sysid_jms.exceptions import ParameterError
from sysid_jms.excitation import RigSpec


@pytest.mark.parametrize("override", ["sim:anything", "sim-elbow:x", "sim:", "lsl:", "bogus"])
def test_a_rig_option_that_names_no_rig_is_refused(override):
    with pytest.raises(ParameterError, match="rig"):
        open_rig(RigSpec(kind="sim", name=None, specimen=None), override=override)


@pytest.mark.parametrize("override", ["sim", "sim-elbow"])
def test_the_simulated_rigs_open_by_their_names(override):
    rig = open_rig(RigSpec(kind="sim", name=None, specimen=None), override=override)
    assert rig.kind == override
