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
from bench_fit import TRUTH, datasets  # the same truth and grid as the benchmark

from sysid_jms.fit import DEFAULT_FREE, fit
from sysid_jms.model import preset


def main() -> None:
    n = int(sys.argv[1]) if len(sys.argv) > 1 else 400
    rng = np.random.default_rng(2026)
    hits = {name: 0 for name in DEFAULT_FREE}
    redchi = []
    for _ in range(n):
        res = fit(datasets(rng, relative_sigma=5e-3), start=preset("damped"))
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
