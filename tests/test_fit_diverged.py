"""A fit that runs beyond the model's range says that it diverged, in one line.

Odd data (the red team's 3-period import, fitted) drove the delay to 1.6e14 s,
and the fit ended with the model's own complaint, "parameter tau: must be
<= 10 s, got 1.6e14", which does not say that the fit, not the user, chose
that value. The optimiser is replaced here by one that ends there, so the
path is taken whatever the data.
"""

from __future__ import annotations

import lmfit
import pytest
from helpers import ROOT

import sysid_jms.fit.solve as solve
from sysid_jms.batch.pipeline import fit_inputs
from sysid_jms.cli import main
from sysid_jms.exceptions import FitError
from sysid_jms.fit import FitSettings


def _diverging(real):
    def optimise(problem, starts, free, max_nfev):
        best = real(problem, starts, free, max_nfev)
        assert best is not None
        minimizer, result, guess = best
        params = lmfit.Parameters()
        for name, par in result.params.items():
            params.add(name, value=1.6e14 if name == "tau" else par.value, vary=par.vary)
        result.params = params
        return minimizer, result, guess

    return optimise


def test_a_fit_beyond_the_models_range_is_a_fit_error_naming_the_divergence(
    tmp_path, monkeypatch, capsys
):
    """The library raises FitError (not the model's ParameterError); the CLI prints one line."""
    monkeypatch.setattr(solve, "_optimise", _diverging(solve._optimise))
    archive = ROOT / "data" / "elbow_fe_decoupled_example.h5"
    with pytest.raises(FitError, match=r"the fit diverged \(parameter tau: must be <= 10 s"):
        fit_inputs([archive], FitSettings())
    out = tmp_path / "FIT.json"
    assert main(["fit", str(archive), "--out", str(out)]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith("error: the fit diverged"), err
    assert not out.exists()
