"""Identification at several angles: protocol, sequence, archive, estimate, fit and run.

The rig here is a fake that moves between angles (the nonlinear elbow rig is
tested in tests/test_sim_elbow.py): at each angle it plays the simulated
rig's exact linear specimen, whose parameters and moment-arm ratio depend on
the angle by formulas written below, and attaches a hold record as the
elbow rig does. The oracles are the paper's equations solved directly
(tests/oracles.py) at each angle's specimen, with the paper's gain
alpha_physical / rho.
"""

from __future__ import annotations

import dataclasses
import json

import h5py
import numpy as np
import pytest
from helpers import ROOT, bounded, empty_report_figures, measured_frf, protocol_text
from oracles import direct_solve

from sysid_jms.acquisition import Rig, SimulatedRig
from sysid_jms.acquisition.sim import SensorModel
from sysid_jms.archive import iter_steps, read_info, record_sweep
from sysid_jms.batch.pipeline import fit_by_angle, fit_file_name
from sysid_jms.cli import main
from sysid_jms.exceptions import ProtocolError, RigError
from sysid_jms.excitation import build_sequence, parse_protocol
from sysid_jms.fit import FitResult, FitSettings
from sysid_jms.fit.records import HeldAngle
from sysid_jms.frf import estimate_archive, read_frf, write_frf
from sysid_jms.frf.archive import by_angle, combine_ratios
from sysid_jms.model import preset

BASE = preset("damped")
ELBOW_RIG = '\n[rig]\nkind = "sim-elbow"\n'


def specimen_at(angle_deg):
    """The fake elbow's linear specimen at an angle (its own formulas, nothing shared)."""
    x = (angle_deg - 60.0) / 60.0
    return BASE.replace(
        k_ag=BASE.k_ag * (1 + 0.4 * x),
        m_el=BASE.m_el * (1 - 0.2 * x),
        k_theta=BASE.k_theta * (1 + 0.3 * x),
    )


def rho_at(angle_deg):
    """The fake elbow's moment-arm ratio r_ag / r_ant at an angle."""
    return 0.8 + 0.004 * (angle_deg - 30.0)


class AngleRig(Rig):
    """A rig that moves between angles: one exact simulated specimen per angle.

    The actuators' gain is the protocol's (physical) alpha; the specimen sees
    the paper's alpha / rho, as on the elbow. Each recording carries a hold record.
    """

    kind = "fake-angle"
    moves = True

    def __init__(self, *, seed=0, sensors=None, fail_at=None):
        self.seed, self.sensors, self.fail_at = seed, sensors, fail_at
        self.held = None
        self.moved = []
        self._rigs = {}

    def describe(self):
        return {"kind": self.kind, "seed": self.seed}

    def play(self, sequence, index, *, dwell=None):
        if index == self.fail_at:
            raise KeyboardInterrupt  # a sweep stopped from outside, mid-way
        step = sequence.steps[index]
        angle = step.angle_deg
        if angle != self.held:
            self.moved.append(angle)
            self.held = angle
        if angle not in self._rigs:
            self._rigs[angle] = SimulatedRig(
                specimen=specimen_at(angle), seed=self.seed, sensors=self.sensors
            )
        alpha = sequence.alpha
        paper = dataclasses.replace(
            sequence, protocol=dataclasses.replace(sequence.protocol, alpha=alpha / rho_at(angle))
        )
        recording = self._rigs[angle].play(paper, index)
        hold = {
            "angle_deg": angle,
            "rho": rho_at(angle),
            "rho_sigma": 0.002,
            "r_ant_m": 0.02,
            "method": "fake",
            "samples": np.zeros(3),  # not a scalar: not archived
        }
        return dataclasses.replace(
            recording, agonist_command_mps=alpha * recording.command_mps, hold=hold
        )


def angle_protocol(angles="[40, 80]", **overrides):
    return f"angles_deg = {angles}\n" + protocol_text(**overrides) + ELBOW_RIG


def sweep(tmp_path, text, name="a.h5", **rig):
    path = tmp_path / name
    rig = AngleRig(**rig)
    with bounded(60):
        record_sweep(parse_protocol(text), path, rig=rig, seed=rig.seed)
    return path, rig


# --- protocol ------------------------------------------------------------------------------


@pytest.mark.parametrize(
    "line, needle",
    [
        ("angles_deg = []", "angles_deg must be a non-empty list of angles [deg], got []"),
        ("angles_deg = 30", "angles_deg must be a non-empty list of angles [deg], got 30"),
        ("angles_deg = [30, 50, 30]", "angles_deg[2] repeats the angle 30 deg"),
        ("angles_deg = [30, 151]", "angles_deg[1] must be from 0 to 150 deg, got 151"),
        ("angles_deg = [-1]", "angles_deg[0] must be from 0 to 150 deg, got -1"),
        ("angles_deg = [nan]", "angles_deg[0] must be finite, got nan"),
        ("angles_deg = [inf]", "angles_deg[0] must be finite, got inf"),
        ("angles_deg = ['30']", "angles_deg[0] must be a number [deg], got '30'"),
        ("angles_deg = [true]", "angles_deg[0] must be a number [deg], got True"),
        (f"angles_deg = {list(range(65))}", "angles_deg must hold at most 64 angles, got 65"),
    ],
)
def test_bad_angles_are_one_line_exit_2(tmp_path, capsys, line, needle):
    path = tmp_path / "p.toml"
    path.write_text(line + "\n" + protocol_text() + ELBOW_RIG)
    assert main(["excitation", str(path), "--out", str(tmp_path / "x.csv")]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and needle in err[0], err
    assert not (tmp_path / "x.csv").exists()


@pytest.mark.parametrize(
    "rig, needle",
    [
        ("", "angles_deg needs a rig that moves between angles"),
        ('\n[rig]\nkind = "lsl"\n', "the lsl rig holds one angle"),
        (ELBOW_RIG + "geometry_seed = 3\ngeometry = 'reference'\n", "exclude each other"),
        ('\n[rig]\nkind = "sim"\ngeometry_seed = 3\n', "unknown key [rig].geometry_seed"),
        (ELBOW_RIG + "geometry = 'drawn'\n", "[rig].geometry must be one of reference"),
    ],
)
def test_angles_need_a_rig_that_moves(tmp_path, capsys, rig, needle):
    path = tmp_path / "p.toml"
    path.write_text("angles_deg = [30, 60]\n" + protocol_text() + rig)
    assert main(["sweep", str(path), "--out", str(tmp_path / "a.h5")]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and needle in err[0], err
    assert not (tmp_path / "a.h5").exists()


def test_a_rig_override_that_cannot_move_is_refused_before_anything_is_written(tmp_path, capsys):
    path = tmp_path / "p.toml"
    path.write_text(angle_protocol())
    assert main(["sweep", str(path), "--out", str(tmp_path / "a.h5"), "--rig", "sim"]) == 3
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "the sim rig holds one angle and cannot move" in err[0], err
    assert list(tmp_path.iterdir()) == [path]


def test_the_elbow_rig_kind_and_its_geometry_parse():
    spec = parse_protocol(angle_protocol() + "geometry_seed = 7\n").rig
    assert (spec.kind, spec.geometry, spec.geometry_seed, spec.moves) == (
        "sim-elbow",
        None,
        7,
        True,
    )
    spec = parse_protocol(protocol_text() + ELBOW_RIG).rig
    assert (spec.geometry, spec.geometry_seed) == ("reference", None)
    assert not parse_protocol(protocol_text()).rig.moves


def test_open_rig_draws_the_hidden_geometry_from_its_seed(monkeypatch):
    """select opens sim-elbow lazily, with draw_geometry(default_rng(seed)) (faked modules)."""
    import sys
    import types

    from sysid_jms.acquisition import open_rig

    made = {}
    rig_module = types.ModuleType("sysid_jms.acquisition.sim_elbow")
    rig_module.SimElbowRig = lambda **kw: made.update(kw) or "rig"
    elbow = types.ModuleType("sysid_jms.model.elbow")
    elbow.draw_geometry = lambda rng: ("geometry", rng.integers(1 << 30))
    monkeypatch.setitem(sys.modules, rig_module.__name__, rig_module)
    monkeypatch.setitem(sys.modules, elbow.__name__, elbow)
    spec = parse_protocol(angle_protocol() + "geometry_seed = 7\n").rig
    assert open_rig(spec, seed=3, speed=None) == "rig"
    drawn = ("geometry", np.random.default_rng(7).integers(1 << 30))
    assert made == {"geometry": drawn, "seed": 3, "speed": None}
    open_rig(parse_protocol(angle_protocol()).rig, seed=0)
    assert made["geometry"] is None  # the reference geometry
    open_rig(parse_protocol(protocol_text()).rig, override="sim-elbow", seed=1)
    assert made["geometry"] is None and made["seed"] == 1


def test_the_shipped_angles_protocol_plans_five_angles():
    from sysid_jms.excitation import load_protocol

    protocol = load_protocol(ROOT / "protocols" / "elbow_fe_angles.toml")
    steps = build_sequence(protocol).steps
    assert protocol.angles_deg == (30.0, 50.0, 70.0, 90.0, 110.0) and protocol.alpha == 0
    assert len(steps) == 5 * len(protocol.frequencies.values_hz)
    assert build_sequence(protocol).total_duration_s < 300
    twin = load_protocol(ROOT / "protocols" / "elbow_fe_angles_decoupled.toml")
    assert (twin.alpha, twin.angles_deg, twin.frequencies) == (
        1.5,
        protocol.angles_deg,
        protocol.frequencies,
    )
    assert build_sequence(twin).n_samples == build_sequence(protocol).n_samples


# --- sequence ------------------------------------------------------------------------------


def test_the_sequence_repeats_the_frequencies_at_each_angle_in_order():
    single = build_sequence(parse_protocol(protocol_text()))
    multi = build_sequence(parse_protocol(angle_protocol("[70, 30, 50]")))
    n = len(single.steps)
    assert [s.index for s in multi.steps] == list(range(3 * n))
    assert [s.angle_deg for s in multi.steps] == [70.0] * n + [30.0] * n + [50.0] * n
    assert all(s.angle_deg is None for s in single.steps)
    shift = single.n_samples
    for k in range(3):  # each block is the single-angle plan, later by k sweeps
        for a, b in zip(single.steps, multi.steps[k * n : (k + 1) * n], strict=True):
            moved = dataclasses.replace(
                a, index=a.index + k * n, start_sample=a.start_sample + k * shift
            )
            assert dataclasses.replace(b, angle_deg=None) == moved
        for a, b in zip(single.segments, multi.segments[3 * k * n : 3 * (k + 1) * n], strict=True):
            assert b == dataclasses.replace(a, start_sample=a.start_sample + k * shift)
    assert multi.n_samples == 3 * single.n_samples


def test_a_protocol_without_angles_plans_as_before():
    """Without the key, nothing changes: same steps, same segments, angle None, same text hash."""
    text = protocol_text()
    plan = build_sequence(parse_protocol(text))
    again = build_sequence(parse_protocol(text + "\n"))
    assert plan.steps == again.steps and plan.segments == again.segments
    assert parse_protocol(text).angles_deg is None
    assert [dataclasses.asdict(s)["angle_deg"] for s in plan.steps] == [None] * len(plan.steps)


def _plan_digest(sequence):
    """SHA-256 of a plan's steps (their fields before the angles) and segments, as text."""
    import hashlib

    fields = [f.name for f in dataclasses.fields(sequence.steps[0]) if f.name != "angle_deg"]
    rows = [tuple(getattr(s, k) for k in fields) for s in sequence.steps]
    rows += [dataclasses.astuple(g) for g in sequence.segments]
    return hashlib.sha256(repr(rows).encode()).hexdigest()[:16]


@pytest.mark.parametrize(
    "name, digest",
    [
        ("test", "7fd0c9d8f940eb48"),
        ("elbow_fe_dedicated", "c08828a6e7df2a5c"),
        ("elbow_fe_decoupled", "a9ca47480504b21e"),
        ("smoke", "76482525ffcd9f1d"),
    ],
)
def test_single_angle_plans_are_the_same_to_the_bit_as_before_the_angles(name, digest):
    """The digests were computed by the code before angles existed (main at fce25a2)."""
    from sysid_jms.excitation import load_protocol

    if name == "test":
        protocol = parse_protocol(protocol_text())
    else:
        protocol = load_protocol(ROOT / "protocols" / f"{name}.toml")
    assert _plan_digest(build_sequence(protocol)) == digest


def test_the_sweep_bound_counts_every_angle():
    """50 angles of a 1006 s step pass the 12 h bound of a sweep; one angle does not."""
    angles = list(range(0, 150, 3))
    text = f"angles_deg = {angles}\n" + protocol_text(freqs="[1.0]") + ELBOW_RIG
    text = text.replace("measure_min_s = 0.5", "measure_min_s = 500")
    text = text.replace("settle_min_s = 0.2", "settle_min_s = 500")
    protocol = parse_protocol(text)
    build_sequence(dataclasses.replace(protocol, angles_deg=(20.0,)))  # one angle fits
    with pytest.raises(ValueError, match="at 50 angles would last more than 43200 s"):
        build_sequence(protocol)


# --- archive -------------------------------------------------------------------------------


def test_the_archive_keeps_each_steps_angle_and_hold_record(tmp_path):
    path, rig = sweep(tmp_path, angle_protocol())
    info = read_info(path)
    assert info.complete and info.schema_version == 3 and rig.moved == [40.0, 80.0]
    assert [s.angle_deg for s in info.steps] == [40.0] * 3 + [80.0] * 3
    for step in info.steps:
        assert step.hold == {
            "angle_deg": step.angle_deg,
            "rho": rho_at(step.angle_deg),
            "rho_sigma": 0.002,
            "r_ant_m": 0.02,
            "method": "fake",
        }
    with h5py.File(path, "r") as f:
        attrs = dict(f["steps/0004"].attrs)
    assert attrs["angle_deg"] == 80.0 and attrs["hold_rho"] == rho_at(80.0)
    assert "hold_samples" not in attrs
    shown = info.to_dict()["steps"][4]
    assert shown["angle_deg"] == 80.0 and shown["hold"]["rho"] == rho_at(80.0)


def test_old_archives_and_single_angle_sweeps_have_no_angles(tmp_path):
    for old in sorted((ROOT / "data").glob("*.h5")):
        info = read_info(old)
        assert info.steps and all(s.angle_deg is None and s.hold is None for s in info.steps)
        assert "angle_deg" not in info.to_dict()["steps"][0]
    path = tmp_path / "one.h5"
    record_sweep(parse_protocol(protocol_text()), path, rig=SimulatedRig(seed=1), seed=1)
    info = read_info(path)
    assert info.schema_version == 2 and all(s.angle_deg is None for s in info.steps)
    with h5py.File(path, "r") as f:
        assert not any(k.startswith(("angle", "hold_")) for k in f["steps/0000"].attrs)


@pytest.mark.parametrize(
    "change, needle",
    [
        (lambda g: g.attrs.__delitem__("angle_deg"), "a hold record ('hold_...') without"),
        (lambda g: g.attrs.__setitem__("hold_rho", -1.0), "'hold_rho' must be a finite number > 0"),
        (lambda g: g.attrs.__setitem__("angle_deg", np.nan), "'angle_deg' must be a finite"),
        (lambda g: g.attrs.__setitem__("angle_deg", "40"), "'angle_deg' must be a number"),
    ],
)
def test_a_forged_angle_is_one_archive_error(tmp_path, capsys, change, needle):
    path, _ = sweep(tmp_path, angle_protocol(freqs="[11.0]"))
    with h5py.File(path, "r+") as f:
        change(f["steps/0001"])
    assert main(["info", str(path)]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "/steps/0001" in err[0] and needle in err[0], err


def test_an_interrupted_sweep_resumes_moving_to_the_missing_steps_angle(tmp_path):
    text = angle_protocol("[40, 80]", freqs="[3.0, 11.0]")
    whole, _ = sweep(tmp_path, text, "whole.h5", seed=4)
    part = tmp_path / "part.h5"
    protocol = parse_protocol(text)
    with pytest.raises(KeyboardInterrupt):
        record_sweep(protocol, part, rig=AngleRig(seed=4, fail_at=3), seed=4)
    assert len(read_info(part).steps) == 3
    rig = AngleRig(seed=4)
    with bounded(60):
        record_sweep(protocol, part, rig=rig, seed=4, resume=True)
    assert rig.moved == [80.0]  # the rig moved itself to step 3's angle
    a, b = list(iter_steps(whole)), list(iter_steps(part))
    assert [s for s, _ in a] == [s for s, _ in b]
    for (_, x), (_, y) in zip(a, b, strict=True):
        assert all(np.array_equal(x[k], y[k], equal_nan=True) for k in x)


def test_a_hold_record_of_another_angle_stops_the_sweep_keeping_the_steps_before(tmp_path):
    class Astray(AngleRig):
        def play(self, sequence, index, *, dwell=None):
            recording = super().play(sequence, index)
            if index == 2:
                hold = {**recording.hold, "angle_deg": 55.0}
                recording = dataclasses.replace(recording, hold=hold)
            return recording

    path = tmp_path / "a.h5"
    with pytest.raises(RigError, match="step 2 holding 55 deg, where the plan puts it at 80"):
        record_sweep(parse_protocol(angle_protocol(freqs="[3.0, 11.0]")), path, rig=Astray())
    assert len(read_info(path).steps) == 2


def test_a_resume_refuses_steps_recorded_at_other_angles(tmp_path, capsys):
    text = angle_protocol("[40, 80]", freqs="[3.0, 11.0]")
    part = tmp_path / "part.h5"
    with pytest.raises(KeyboardInterrupt):
        record_sweep(parse_protocol(text), part, rig=AngleRig(fail_at=3), seed=0)
    with h5py.File(part, "r+") as f:
        f["steps/0002"].attrs["angle_deg"] = 50.0
        f["steps/0002"].attrs["hold_angle_deg"] = 50.0
    with pytest.raises(OSError, match="step 2 was played at 50 deg, but the plan puts it at 80"):
        record_sweep(parse_protocol(text), part, rig=AngleRig(), seed=0, resume=True)


# --- estimate ------------------------------------------------------------------------------


def test_estimate_groups_by_angle_and_each_matches_its_specimen(tmp_path):
    """Noise-free sensors: each angle's FRF is its own specimen's, at alpha_physical / rho.

    The oracle solves the paper's equations directly at that angle's specimen;
    what is left is the estimator's settling residue (below 1e-3 here, where
    the angles differ by 10-40 %).
    """
    path, _ = sweep(tmp_path, angle_protocol(), sensors=SensorModel.ideal())
    frfs = estimate_archive(path)
    assert [(f.dataset, f.output) for f in frfs] == [
        ("a@40deg", "tension"),
        ("a@40deg", "position"),
        ("a@80deg", "tension"),
        ("a@80deg", "position"),
    ]
    for frf in frfs:
        angle = frf.angle_deg
        assert frf.alpha == pytest.approx(1.5 / rho_at(angle)) and frf.alpha_physical == 1.5
        assert (frf.rho, frf.rho_sigma, frf.r_ant_m) == (rho_at(angle), 0.002, 0.02)
        truth = direct_solve(specimen_at(angle), frf.frequency_hz, frf.alpha)[frf.output]
        assert np.abs(frf.value / truth - 1).max() < 1e-3
        other = direct_solve(specimen_at(120 - angle), frf.frequency_hz, frf.alpha)[frf.output]
        assert np.abs(frf.value / other - 1).max() > 2e-2  # the angles are told apart
    assert list(by_angle(frfs)) == [40.0, 80.0]


def test_frf_files_keep_the_angle_and_old_files_read(tmp_path, capsys):
    path, _ = sweep(tmp_path, angle_protocol(freqs="[3.0, 11.0]"))
    frfs = estimate_archive(path)
    for name in ("f.csv", "f.h5"):
        write_frf(frfs, tmp_path / name)
        back = read_frf(tmp_path / name)
        assert [b.operating_point() for b in back] == [f.operating_point() for f in frfs]
        assert all(np.array_equal(b.value, f.value) for b, f in zip(back, frfs, strict=True))
    import pandas as pd

    frame = pd.read_csv(tmp_path / "f.csv")
    assert set(frame["angle_deg"]) == {40.0, 80.0} and "rho_sigma" in frame
    flat = tmp_path / "flat.h5"
    record_sweep(parse_protocol(protocol_text(freqs="[11.0]")), flat, rig=SimulatedRig(), seed=0)
    write_frf(estimate_archive(flat), tmp_path / "one.csv")
    assert "angle_deg" not in pd.read_csv(tmp_path / "one.csv")
    assert all(f.angle_deg is None for f in read_frf(tmp_path / "one.csv"))
    assert main(["estimate", str(path), "--out", str(tmp_path / "cli.csv")]) == 0
    assert "at 80 deg, rho 1, alpha 1.5" in " ".join(capsys.readouterr().out.split())


def test_combine_ratios_weights_by_inverse_variance():
    rho, sigma = combine_ratios([1.0, 1.3], [0.1, 0.2])
    assert rho == pytest.approx((1.0 / 0.01 + 1.3 / 0.04) / (1 / 0.01 + 1 / 0.04))
    assert sigma == pytest.approx((1 / 0.01 + 1 / 0.04) ** -0.5)
    assert combine_ratios([1.0, 1.2], [None, 0.1]) == (pytest.approx(1.1), None)


# --- fit -----------------------------------------------------------------------------------


FIT_FREQS = "[1.5, 4.0, 9.0, 14.0, 25.0, 45.0, 70.0]"
#: For the tests of what the commands write, not of the fit: the dampings and delay fixed.
QUICK = [f"--fix={k}={getattr(BASE, k)!r}" for k in ("c_el", "c_ag", "c_ant", "tau")]


@pytest.fixture(scope="module")
def two_sweeps(tmp_path_factory):
    """Dedicated and decoupled sweeps at two angles, default (noisy) sensors."""
    folder = tmp_path_factory.mktemp("angles")
    paths = []
    for alpha, seed in ((0.0, 11), (1.5, 12)):
        text = angle_protocol("[40, 80]", alpha=alpha, freqs=FIT_FREQS)
        text = text.replace('name = "test"', f'name = "a{alpha:g}"')
        path, _ = sweep(folder, text, f"a{alpha:g}.h5", seed=seed)
        paths.append(path)
    frfs = [frf for p in paths for frf in estimate_archive(p)]
    return write_frf(frfs, folder / "frf.csv"), frfs  # the fits read the file quickly


@pytest.fixture(scope="module")
def angle_fits(two_sweeps):
    csv, frfs = two_sweeps
    with bounded(120):
        return fit_by_angle([csv], FitSettings(), frfs=frfs)


def test_fit_per_angle_recovers_each_angles_parameters(angle_fits):
    """Each angle's fit finds that angle's specimen within 4.5 standard errors.

    The two angles' k_ag differ by 27 % and m_el by 13 %, many standard errors
    here; the check is on the parameters the angle changes and on one it
    leaves (k_ant). Fixed seeds, so the outcome does not vary run to run.
    """
    fits = angle_fits
    assert list(fits) == [40.0, 80.0]
    for angle, result in fits.items():
        truth = specimen_at(angle)
        point = result.operating_point
        assert point.angle_deg == angle and point.alpha_physical == (0.0, 1.5)
        assert point.rho == pytest.approx(rho_at(angle)) and point.r_ant_m == 0.02
        assert point.rho_sigma == 0.002  # the decoupled sweep's record
        gains = sorted({d.alpha for d in result.datasets})
        assert gains == [0.0, pytest.approx(1.5 / rho_at(angle))]
        for name in ("k_ag", "m_el", "k_theta", "k_ant"):
            p = result.parameters[name]
            assert abs(p.value - getattr(truth, name)) < 4.5 * p.stderr, (angle, name)
        assert abs(result.parameters["k_ag"].value - specimen_at(120 - angle).k_ag) > (
            10 * result.parameters["k_ag"].stderr
        )


def test_the_physical_ideal_gain_does_not_depend_on_the_ratio_used(two_sweeps, angle_fits):
    """rho alpha* is the same whatever rho the data were converted with (docs/fit.md).

    The decoupled data of 80 deg are refitted as if the rig had measured a
    ratio 5 % too large: the fitted k_ag moves by the 5 %, rho alpha* by far
    less than its own standard error.
    """
    csv, frfs = two_sweeps
    wrong = [
        dataclasses.replace(f, rho=f.rho * 1.05, alpha=f.alpha / 1.05) if f.alpha else f
        for f in frfs
        if f.angle_deg == 80.0
    ]
    with bounded(120):
        (off,) = fit_by_angle([csv], FitSettings(), frfs=wrong).values()
    right = angle_fits[80.0]
    assert off.operating_point.rho == pytest.approx(1.05 * right.operating_point.rho)
    k_ag = off.parameters["k_ag"].value / right.parameters["k_ag"].value
    assert k_ag == pytest.approx(1.05, rel=2e-3)
    physical = [r.operating_point.rho * r.ideal_gain.value for r in (off, right)]
    se = right.operating_point.rho * right.ideal_gain.stderr
    assert abs(physical[0] - physical[1]) < 0.2 * se


def test_fit_json_keeps_the_operating_point_and_old_ones_read(angle_fits, tmp_path):
    result = angle_fits[80.0]
    out = result.write_json(tmp_path / "FIT_80deg.json")
    data = json.loads(out.read_text())
    assert data["schema_version"] == 3
    assert data["operating_point"] == {
        "angle_deg": 80.0,
        "rho": pytest.approx(rho_at(80.0)),
        "rho_sigma": 0.002,
        "r_ant_m": 0.02,
        "alpha_physical": [0.0, 1.5],
    }
    back = FitResult.read_json(out)
    assert back.operating_point == result.operating_point
    assert back.to_dict() == result.to_dict()
    for old in (ROOT / "reports" / "example_FIT.json", ROOT / "tests" / "data" / "fit_v1.json"):
        fit = FitResult.read_json(old)
        assert fit.operating_point is None and fit.to_dict()["schema_version"] == 2
        assert "operating_point" not in fit.to_dict()
    del data["operating_point"]
    (tmp_path / "bad.json").write_text(json.dumps(data))
    with pytest.raises(ValueError, match="misses the key 'operating_point'"):
        FitResult.read_json(tmp_path / "bad.json")
    data["operating_point"] = {"angle_deg": 80.0, "rho": -1}
    assert "operating_point/rho" in str(pytest.raises(ValueError, FitResult.from_dict, data).value)
    assert HeldAngle.from_json({"angle_deg": 30}).alpha_physical == ()


def test_fit_cli_across_angles(two_sweeps, tmp_path, capsys):
    inputs = [str(two_sweeps[0])]
    assert main(["fit", *inputs, "--out", str(tmp_path / "F.json")]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "measured at 2 angles (40, 80 deg)" in err[0], err
    assert main(["fit", *inputs, "--out", str(tmp_path / "F.json"), "--angle", "60"]) == 2
    assert "no data at 60 deg; the inputs hold 40, 80 deg" in capsys.readouterr().err
    assert not (tmp_path / "F.json").exists()
    with bounded(240):
        assert main(["fit", *inputs, "--out-dir", str(tmp_path / "fits"), *QUICK]) == 0
    written = sorted(p.name for p in (tmp_path / "fits").iterdir())
    assert (
        written
        == ["FIT_40deg.json", "FIT_80deg.json"]
        == sorted(fit_file_name(a) for a in (40.0, 80.0))
    )
    fit = FitResult.read_json(tmp_path / "fits" / "FIT_40deg.json")
    assert fit.operating_point.angle_deg == 40 and fit.operating_point.rho == rho_at(40.0)
    capsys.readouterr()
    assert main(["fit", *inputs, "--out-dir", str(tmp_path / "fits")]) == 2  # never overwritten
    assert "FIT_40deg.json' already exists" in capsys.readouterr().err
    f = np.array([2.0, 5.0])
    flat = [measured_frf("one", 0.0, "tension", f, np.array([1.0, 2.0j]), np.full(2, 0.1))]
    one = str(write_frf(flat, tmp_path / "one.csv"))
    assert main(["fit", one, "--out-dir", str(tmp_path / "x")]) == 2
    assert "--out-dir is for data measured across angles" in capsys.readouterr().err
    assert main(["fit", one, "--out", str(tmp_path / "y.json"), "--angle", "30"]) == 2
    assert "measured at one operating point, not at angles" in capsys.readouterr().err


# --- run -----------------------------------------------------------------------------------


def test_run_across_angles_writes_a_fit_per_angle(tmp_path, monkeypatch, capsys):
    """`run` sweeps (the rig moving itself), estimates, fits per angle and reports the first.

    Three frequencies only: this checks the files, not the fit (above).
    """
    import sysid_jms.batch.pipeline as pipeline

    empty_report_figures(monkeypatch)
    monkeypatch.setattr(pipeline, "open_rig", lambda spec, override, seed: AngleRig(seed=seed))
    protocol = tmp_path / "p.toml"
    protocol.write_text(angle_protocol("[80, 40]", freqs="[2.0, 8.0, 25.0, 60.0]"))
    out = tmp_path / "run"
    with bounded(300):
        assert main(["run", str(protocol), "--out", str(out), *QUICK]) == 0
    assert "fits, one per angle: FIT_80deg.json, FIT_40deg.json" in capsys.readouterr().out
    names = sorted(p.name for p in out.iterdir())
    assert names == sorted(
        ["test.h5", "frf.csv", "FIT_80deg.json", "FIT_40deg.json", "report.html"]
        + ["schedule.csv", "schedule.json"]
    )
    frfs = read_frf(out / "frf.csv")
    assert [f.angle_deg for f in frfs] == [80.0, 80.0, 40.0, 40.0]
    for angle in (40.0, 80.0):
        fit = FitResult.read_json(out / fit_file_name(angle))
        assert fit.operating_point.angle_deg == angle
    (out / "FIT_40deg.json").unlink()
    (out / "schedule.json").unlink()
    with bounded(300):
        assert main(["run", str(protocol), "--out", str(out), "--resume", *QUICK]) == 0
    assert (out / "FIT_40deg.json").exists() and (out / "schedule.json").exists()


def test_angles_that_share_a_file_name_or_a_design_table_are_refused(tmp_path):
    """Angles whose FIT file names collide (%g) would leave one unfitted: refused at parse."""
    with pytest.raises(ProtocolError, match="within 0.01 deg of 90.0"):
        parse_protocol(angle_protocol("[90.0, 90.00001]"))
    designed = angle_protocol("[40, 80]") + '\n[design]\ntarget = "lfp"\nwidth = 1e-3\n'
    with pytest.raises(ProtocolError, match="cannot be combined"):
        parse_protocol(designed)
