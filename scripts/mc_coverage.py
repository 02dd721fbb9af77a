"""Monte Carlo check of the fit's 95 % intervals (the full run behind tests/test_fit.py).

Draws noisy replicates of the joint dataset (dedicated and decoupled, tension
and position, 40 frequencies, 0.5 % noise) around the simulated rig's specimen,
fits each from the nominal preset, and prints how often each parameter's 95 %
interval covers the truth (goal: 90-99 %, ideally 95 %), with the mean reduced
chi-square. Usage: python scripts/mc_coverage.py [N_REPLICATES]
"""

from __future__ import annotations

import sys

import numpy as np
from bench_fit import F_HZ, TRUTH  # noqa: F401 - same truth and grid as the benchmark

from sysid_jms.fit import DEFAULT_FREE, fit
from sysid_jms.frf import FrequencyResponse
from sysid_jms.model import frequency_response, preset


def replicate(rng):
    out = []
    for alpha in (0.0, 1.5):
        r = frequency_response(TRUTH, F_HZ, alpha=alpha)
        for output in ("tension", "position"):
            h = r.output(output)
            sigma = 5e-3 * np.abs(h) + (1e-3 if output == "tension" else 1e-9)
            e = (
                sigma
                / np.sqrt(2)
                * (rng.standard_normal(h.size) + 1j * rng.standard_normal(h.size))
            )
            n = h.size
            out.append(
                FrequencyResponse(
                    dataset=f"a{alpha:g}",
                    alpha=alpha,
                    output=output,
                    frequency_hz=F_HZ,
                    value=h + e,
                    sigma=sigma,
                    snr_db=np.zeros(n),
                    thd_pct=np.zeros(n),
                    n_used=np.full(n, 1000),
                    flags=((),) * n,
                    step=np.arange(n),
                    window_start_s=np.zeros(n),
                    window_stop_s=np.ones(n),
                )
            )
    return out


def main() -> None:
    n = int(sys.argv[1]) if len(sys.argv) > 1 else 400
    rng = np.random.default_rng(2026)
    hits = {name: 0 for name in DEFAULT_FREE}
    redchi = []
    for _ in range(n):
        res = fit(replicate(rng), start=preset("damped"))
        redchi.append(res.statistics["redchi"])
        for name in DEFAULT_FREE:
            lo, hi = res.parameters[name]["ci95"]
            hits[name] += lo <= getattr(TRUTH, name) <= hi
    se = np.sqrt(0.95 * 0.05 / n)
    print(f"{n} replicates; binomial standard error of a coverage {100 * se:.1f} %")
    for name, h in hits.items():
        print(f"  {name:8s} coverage {100 * h / n:5.1f} %")
    total = sum(hits.values()) / (n * len(hits))
    print(
        f"all parameters: {100 * total:.1f} % (goal 90-99 %); mean reduced chi2 "
        f"{np.mean(redchi):.3f}"
    )


if __name__ == "__main__":
    main()
