"""The typed records of a fit: checked on construction, read-only, and JSON only at the edge."""

from __future__ import annotations

import dataclasses
import json
import math
from pathlib import Path

import numpy as np
import pytest

from sysid_jms.fit import FitResult
from sysid_jms.fit.records import (
    AlphaDynamics,
    DatasetFit,
    ParameterEstimate,
    Quantity,
    Statistics,
    Verdict,
)
from sysid_jms.model import preset

ROOT = Path(__file__).resolve().parents[1]
EXAMPLE = FitResult.read_json(ROOT / "reports" / "example_FIT.json")


def test_records_refuse_what_contradicts_itself():
    with pytest.raises(ValueError, match="a determined quantity has a stderr"):
        Quantity(1.0, None, True)
    with pytest.raises(ValueError, match="stderr must be >= 0"):
        Quantity(1.0, -1.0, True)
    with pytest.raises(ValueError, match="unknown verdict status"):
        Verdict("fine", None)  # type: ignore[arg-type]
    with pytest.raises(ValueError, match="p-value"):
        Statistics(chi2=1.0, redchi=1.0, n_points=1, n_free=1, p_value=1.5)
    with pytest.raises(ValueError, match="unknown interval kind"):
        dataclasses.replace(EXAMPLE.parameters["k_ag"], interval="bootstrap")
    with pytest.raises(ValueError, match="a fixed parameter is not determined"):
        dataclasses.replace(EXAMPLE.parameters["k_lc"], determined=True)
    with pytest.raises(ValueError, match="unit must be"):
        dataclasses.replace(EXAMPLE.datasets[0], unit="rad")
    with pytest.raises(ValueError, match="holds the estimate of"):
        dataclasses.replace(EXAMPLE, parameters={"k_ag": EXAMPLE.parameters["k_ant"]})


def test_records_are_read_only():
    with pytest.raises(dataclasses.FrozenInstanceError):
        EXAMPLE.parameters["k_ag"].value = 1.0  # type: ignore[misc]
    with pytest.raises(ValueError, match="read-only"):
        EXAMPLE.datasets[0].points.value[0] = 0.0
    with pytest.raises(ValueError, match="read-only"):
        EXAMPLE.correlation.matrix[0, 0] = 0.0


def test_a_null_stderr_reads_as_not_determined():
    q = Quantity.from_json({"value": 1.0, "stderr": None, "determined": True})
    assert not q.determined and q.interval95() is None
    assert Quantity.from_json({"value": 2.0, "stderr": 0.5}).interval95() == pytest.approx(
        (2.0 - 1.96 * 0.5, 2.0 + 1.96 * 0.5), abs=1e-4
    )


def test_the_exact_root_of_each_approximation_is_the_nearest_pair():
    """exact_roots pairs each approximation with the model's nearest complex pole or zero.

    The oracle is the roots of the characteristic polynomial, solved here by
    numpy from the mass-spring equations of the two bodies (no sysid_jms code).
    """
    p = EXAMPLE.values
    # elbow (m_el) and load cell (m_lc) coupled by k_ant; the elbow held by k_ag + k_theta
    m = np.diag([p.m_el, p.m_lc])
    k = np.array([[p.k_ag + p.k_theta + p.k_ant, -p.k_ant], [-p.k_ant, p.k_ant + p.k_lc]])
    c = np.array([[p.c_el + p.c_ag + p.c_ant, -p.c_ant], [-p.c_ant, p.c_ant + p.c_lc]])
    a = np.block([[np.zeros((2, 2)), np.eye(2)], [-np.linalg.solve(m, k), -np.linalg.solve(m, c)]])
    true_hz = sorted(abs(r) / (2 * math.pi) for r in np.linalg.eigvals(a) if r.imag > 0)
    for dyn in EXAMPLE.derived.alphas:
        lfp = dyn.exact_roots["lfp"].frequency_hz
        assert lfp.determined and lfp.value == pytest.approx(true_hz[0], rel=1e-6)
        approx = dyn.approx_hz["lfp"].value
        assert abs(math.log(lfp.value / approx)) < abs(math.log(true_hz[1] / approx))
        # it is that pole, with that pole's standard error
        assert lfp.value in [r.frequency_hz.value for r in dyn.poles]
        pole = next(r for r in dyn.poles if r.frequency_hz.value == lfp.value)
        assert lfp.stderr == pytest.approx(pole.frequency_hz.stderr, rel=1e-6)
        for name in ("lfz", "mrz"):
            zero = dyn.exact_roots[name].frequency_hz.value
            assert zero in [r.frequency_hz.value for r in dyn.zeros["tension"]], name


def test_records_round_trip_and_old_files_without_exact_roots_read():
    doc = EXAMPLE.to_dict()
    assert json.loads(json.dumps(doc)) == doc
    for key in ("alpha=0", "alpha=1.5"):
        del doc["derived"][key]["exact_roots"]
    old = FitResult.from_dict(doc)
    assert all(d.exact_roots == {} for d in old.derived.alphas)
    assert FitResult.from_dict(old.to_dict()).to_dict() == old.to_dict()


def test_the_fit_builds_the_records_it_is_read_back_as():
    """What fit() returns and what its FIT.json content gives back are the same records."""
    from sysid_jms.fit import fit

    res = fit([d.frf() for d in EXAMPLE.datasets], start=preset("damped"), cross_validate=False)
    back = FitResult.from_dict(res.to_dict())
    for name, p in res.parameters.items():
        assert isinstance(p, ParameterEstimate) and back.parameters[name] == p
    assert isinstance(res.derived.at(1.5), AlphaDynamics) and res.derived.at(0.7) is None
    assert all(isinstance(d, DatasetFit) for d in res.datasets)
    assert back.statistics == res.statistics and back.verdict == res.verdict
    assert back.identifiability == res.identifiability and back.derived == res.derived
    assert res.undetermined == [] and res.ideal_gain.determined
    assert res.nominal == preset("damped")  # the start it was compared with
