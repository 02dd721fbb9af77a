"""A step the rig refuses before playing it (a move): /abort records why, and where.

The sweep at two angles on the simulated elbow: at 90 deg its agonist holds ~158 N, at
110 deg ~191 N (docs/elbow.md's table; tests/test_agonist_limit.py checks both against
the moment balance), so an agonist limit of 175 N refuses the move to the second angle.
The oracle is the plan: which step is the first at 110 deg, and what the archive held
before the refusal.
"""

from __future__ import annotations

import hashlib
import json

import h5py
import numpy as np
from helpers import bounded, protocol_text

from sysid_jms.acquisition import CHANNELS, SensorModel, SimElbowRig, SimulatedRig
from sysid_jms.archive import iter_steps, read_info, record_sweep
from sysid_jms.cli import main
from sysid_jms.exceptions import SafetyAbort
from sysid_jms.excitation import parse_protocol
from sysid_jms.model import linearise, reference_geometry

FREQS = "[10.0, 30.0]"  # two steps at each angle: steps 2 and 3 at 110 deg
LIMIT_N = 175.0


def two_angle_protocol(tmp_path):
    text = protocol_text(alpha=0.0, freqs=FREQS, tension=2.0)  # the agonist: 149-166 N at 90
    text = text.replace("[limits]\n", f"[limits]\nmax_agonist_tension_n = {LIMIT_N}\n")
    path = tmp_path / "p.toml"
    path.write_text("angles_deg = [90, 110]\n" + text + '\n[rig]\nkind = "sim-elbow"\n')
    return path


def digest(path):
    return hashlib.sha256(path.read_bytes()).hexdigest()


def test_a_refused_move_in_a_run_exits_3_keeps_the_steps_and_records_why(tmp_path, capsys):
    protocol = two_angle_protocol(tmp_path)
    out = tmp_path / "run"
    with bounded(120):
        code = main(["run", str(protocol), "--out", str(out)])
    err = capsys.readouterr().err
    assert code == 3
    assert err.count("\n") == 1 and err.startswith("error: sweep aborted in step 2: ")
    assert "cannot hold 110 deg: agonist tension" in err
    assert f"above max_agonist_tension_n {LIMIT_N:g} N" in err
    assert "nothing of the step was played" in err and "keeps 2 completed steps" in err
    archive = out / "test.h5"
    info = read_info(archive)
    assert [s.index for s in info.steps] == [0, 1]
    assert [s.angle_deg for s in info.steps] == [90.0, 90.0]
    assert not info.complete and info.abort_kind == "limit"
    assert info.abort_step == 2 and info.abort_refused
    assert info.abort_reason.startswith("step 2: cannot hold 110 deg: agonist tension")
    with h5py.File(archive, "r") as f:
        group = f["abort"]
        assert group.attrs["step"] == 2 and group.attrs["abort_index"] == -1
        assert bool(group.attrs["refused"]) and group.attrs["kind"] == "limit"
        assert all(group[name].shape == (0,) for name in CHANNELS)  # nothing was played
    # info names the cause, in words and in JSON
    assert main(["info", str(archive)]) == 0
    text = capsys.readouterr().out
    assert "ABORTED" in text and "abort (safety limit): step 2: cannot hold 110 deg" in text
    assert main(["info", str(archive), "--json"]) == 0
    d = json.loads(capsys.readouterr().out)
    assert d["abort_step"] == 2 and d["abort_refused"] is True and d["n_steps_complete"] == 2
    # --resume refuses a stopped archive, as after any safety abort, and touches nothing
    before = digest(archive)
    steps = [(s, {k: v.copy() for k, v in c.items()}) for s, c in iter_steps(archive)]
    with bounded(120):
        code = main(["run", str(protocol), "--out", str(out), "--resume"])
    err = capsys.readouterr().err
    assert code == 2 and err.count("\n") == 1
    assert "was stopped by a safety abort (step 2: cannot hold 110 deg" in err
    assert "start a new archive" in err
    assert digest(archive) == before
    for (s, c), (t, d) in zip(steps, iter_steps(archive), strict=True):
        assert s.index == t.index and all(np.array_equal(c[k], d[k]) for k in c)


def test_a_step_stopped_while_playing_is_not_a_refusal(tmp_path):
    """The guard's ramp down (samples kept) reads as played: abort_refused False, its step."""
    text = protocol_text(alpha=1.5, freqs="[3.0, 11.0]")
    text = text.replace("[limits]\n", "[limits]\nmax_agonist_tension_n = 42.0\n")
    path = tmp_path / "a.h5"
    rig = SimulatedRig(sensors=SensorModel.ideal())
    try:
        with bounded(60):
            record_sweep(parse_protocol(text), path, rig=rig, seed=0)
    except SafetyAbort as exc:
        assert exc.step == 0 and "max_agonist_tension_n 42 N" in exc.reason
    else:
        raise AssertionError("the sweep was not stopped")
    info = read_info(path)
    assert info.abort_step == 0 and not info.abort_refused and info.steps == ()
    with h5py.File(path, "r") as f:
        assert "refused" not in f["abort"].attrs and f["abort/tension_n"].shape[0] > 0


def test_a_move_refused_on_its_samples_is_recorded_as_refused(tmp_path):
    """A heavy forearm overshoots the limit during the move only (tests/test_agonist_limit.py)."""
    geom = reference_geometry()
    heavy = geom.replace(inertia_kgm2=30 * geom.inertia_kgm2)
    limit = round(linearise(geom, 110.0, 40.0)[1].tension_ag_n + 5.0, 1)  # above every angle
    text = two_angle_protocol(tmp_path).read_text().replace(f"= {LIMIT_N}", f"= {limit}")
    path = tmp_path / "a.h5"
    try:
        with bounded(60):
            record_sweep(parse_protocol(text), path, rig=SimElbowRig(heavy), seed=0)
    except SafetyAbort as exc:
        assert exc.step == 2 and "nothing of the step was played" in str(exc)
    else:
        raise AssertionError("the move was not refused")
    info = read_info(path)
    assert [s.index for s in info.steps] == [0, 1] and info.abort_refused
    assert info.abort_reason.startswith("step 2: moving 90 -> 110 deg: agonist tension would rise")
