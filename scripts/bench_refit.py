"""Benchmark: archives re-fitted per second with 1 and 2 local workers (goal: >= 1.6x on 2 cores).

Makes 60 small archives (the example protocols of data/, seeds 0-59) in a
temporary folder, then runs ``refit`` on them with --workers 1 and 2 (each
into a fresh output folder, so nothing is skipped). The baseline is the
1-worker run, measured in the same run.
"""

from __future__ import annotations

import tempfile
import time
from pathlib import Path

from sysid_jms.acquisition import SimulatedRig
from sysid_jms.archive import record_sweep
from sysid_jms.batch import refit
from sysid_jms.excitation import load_protocol

ROOT = Path(__file__).resolve().parents[1]
N_ARCHIVES = 60


def main() -> None:
    protocols = [load_protocol(p) for p in sorted((ROOT / "data").glob("*_example.toml"))]
    with tempfile.TemporaryDirectory() as tmp:
        shelf = Path(tmp) / "shelf"
        shelf.mkdir()
        for i in range(N_ARCHIVES):
            protocol = protocols[i % len(protocols)]
            record_sweep(
                protocol, shelf / f"{protocol.name}_{i:03d}.h5", rig=SimulatedRig(seed=i), seed=i
            )
        rates = {}
        for workers in (1, 2):
            t0 = time.perf_counter()
            rows = refit([shelf], Path(tmp) / f"out{workers}", workers=workers)
            wall = time.perf_counter() - t0
            assert all(r.status == "ok" for r in rows), [r.error for r in rows if r.error]
            rates[workers] = len(rows) / wall
            print(
                f"{workers} worker(s): {len(rows)} archives in {wall:.2f} s, "
                f"{rates[workers]:.1f} archives/s"
            )
    scaling = rates[2] / rates[1]
    print(
        f"RESULT scaling 2 workers / 1 worker = {scaling:.2f} "
        f"({'PASS' if scaling >= 1.6 else 'FAIL'} goal >= 1.6)"
    )


if __name__ == "__main__":
    main()
