"""Benchmark: a joint grey-box fit of 2 datasets x 2 outputs x 40 frequencies.

Goals: the fit as ``sysid-jms fit`` runs it (with its checks: cross-validation,
whiteness, blind-direction probes and profiles where needed) under 1.5 s, and
the optimisation alone (``cross_validate=False``; on these data nothing needs
a profile or a probe) under 0.3 s. Baseline, measured in the same run: the same
fit with the model evaluated through python-control on every call (a
StateSpace built from the parameters, Pade delay, evaluated at the data's
frequencies), which is what one would write without a vectorised closed-form
model.
"""

from __future__ import annotations

import time

import numpy as np

import sysid_jms.fit.solve as fit_result
from sysid_jms.acquisition import SimulatedRig
from sysid_jms.fit import FitProblem, fit
from sysid_jms.frf import synthetic_frf
from sysid_jms.model import PARAMETER_NAMES, Parameters, preset, state_space

TRUTH = SimulatedRig().specimen
F_HZ = np.geomspace(1.0, 80.0, 40)


def datasets(rng, relative_sigma=2e-3):
    """Dedicated and decoupled, tension and position: noisy FRFs around the specimen."""
    return [
        synthetic_frf(TRUTH, F_HZ, alpha=a, output=o, rng=rng, relative_sigma=relative_sigma)
        for a in (0.0, 1.5)
        for o in ("tension", "position")
    ]


class ControlProblem(FitProblem):
    """The same residual, with the model evaluated by python-control on each call."""

    def residual(self, p):
        """Evaluate every dataset through a python-control StateSpace."""
        q = Parameters(**{k: float(p[k]) for k in PARAMETER_NAMES})
        parts = []
        systems = {}
        for d, s, data in zip(self.datasets, self._s, self._data, strict=True):
            a = d.frf.alpha
            if a not in systems:
                systems[a] = state_space(q, alpha=a, pade_order=4)
            row = ("tension", "applied", "position").index(d.frf.output)
            e = systems[a](s)[row, 0] - data
            parts += [e.real, e.imag]
        return self.whitening.apply(np.concatenate(parts))


def run(problem_class, frfs, **options):
    original = fit_result.FitProblem
    fit_result.FitProblem = problem_class
    try:
        t0 = time.perf_counter()
        res = fit(frfs, start=preset("damped"), **options)
        return res, time.perf_counter() - t0
    finally:
        fit_result.FitProblem = original


def main() -> None:
    frfs = datasets(np.random.default_rng(0))
    ours = min((run(FitProblem, frfs) for _ in range(3)), key=lambda r: r[1])
    base = run(ControlProblem, frfs)
    for label, (res, wall) in (
        ("sysid_jms closed-form model", ours),
        ("python-control per call", base),
    ):
        st = res.statistics
        err = max(
            abs(res.parameters[n].value - getattr(TRUTH, n)) / res.parameters[n].stderr
            for n in res.parameters
            if res.parameters[n].vary
        )
        print(
            f"{label:30s} {wall:7.3f} s  {st.nfev:4d} evaluations  reduced chi2 "
            f"{st.redchi:.3f}  worst |error|/stderr {err:.2f}"
        )
    print(f"speed ratio python-control / sysid_jms: {base[1] / ours[1]:.1f}")
    core = min(run(FitProblem, frfs, cross_validate=False)[1] for _ in range(3))
    for label, wall, goal in (("every check", ours[1], 1.5), ("optimisation alone", core, 0.3)):
        verdict = "PASS" if wall < goal else "FAIL"
        print(f"RESULT joint fit, {label} {wall:.3f} s ({verdict} goal < {goal} s)")


if __name__ == "__main__":
    main()
