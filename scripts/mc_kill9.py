"""Monte Carlo of crash safety: sweeps killed with SIGKILL at random moments, and the archives left.

Each trial runs ``sysid-jms sweep`` of the smoke protocol (at ``--rate``, 40
times real time) in a child forked from one prepared interpreter
(tests/forker.py), kills it at a moment drawn uniformly over an uninterrupted
sweep's duration (seeded), and opens what it left with ``read_info``. The
promise (docs/archive-format.md): every archive that exists opens. The goal
is a damaged rate of 0; the script prints the rate with its Clopper-Pearson
95 % interval, and the damaged trials' kill times and messages.

Measured on 2026-12-17: before the redo log (sysid_jms/_wal.py), 3 damaged of
400 at 1 kHz (kills at 0.35-0.51 s of a 0.76 s sweep); with it, 0 of 2000
(seeds 7-10; 95 % CI 0-0.0018). tests/test_wal.py checks every kill point of
a commit.

Usage: python scripts/mc_kill9.py [--rate 1000] [--trials 400] [--seed 7]
The exit code is 0 whatever the result: this is a report.
"""

from __future__ import annotations

import argparse
import collections
import contextlib
import os
import random
import signal
import sys
import tempfile
import time
from pathlib import Path

import scipy.stats

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "tests"))

from forker import Forker  # noqa: E402

from sysid_jms.archive import read_info  # noqa: E402


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--rate", type=float, default=1000.0, help="sample rate [Hz] (1000)")
    parser.add_argument("--trials", type=int, default=400, help="kills (400)")
    parser.add_argument("--seed", type=int, default=7, help="seed of the kill moments (7)")
    args = parser.parse_args()
    root = Path(tempfile.mkdtemp(prefix="mc_kill9_"))
    text = (ROOT / "protocols" / "smoke.toml").read_text()
    assert "sample_rate_hz = 5000.0" in text
    smoke = root / "smoke.toml"
    smoke.write_text(text.replace("sample_rate_hz = 5000.0", f"sample_rate_hz = {args.rate}"))
    forker = Forker(root)
    sweep = ["sweep", smoke, "--seed", "3", "--speed", "40", "--out"]
    began = time.monotonic()
    code, log = forker.run([*sweep, root / "whole.h5"])
    length = time.monotonic() - began
    assert code == 0, log
    rng = random.Random(args.seed)
    outcomes: collections.Counter[str] = collections.Counter()
    damaged = []
    for trial in range(args.trials):
        out = root / f"t{trial}" / "run.h5"
        out.parent.mkdir()
        pid = forker.start([*sweep, out])
        at = rng.uniform(0.0, length)
        time.sleep(at)
        with contextlib.suppress(ProcessLookupError):
            os.kill(pid, signal.SIGKILL)
        forker.wait()
        if not out.exists():
            outcomes["no archive"] += 1
            continue
        try:
            info = read_info(out)
        except Exception as exc:  # noqa: BLE001 - what is being counted
            outcomes["DAMAGED"] += 1
            damaged.append((trial, at, str(exc)[-120:]))
            continue
        outcomes["complete" if info.complete else f"{len(info.steps)} steps"] += 1
    forker.close()
    k, n = outcomes["DAMAGED"], args.trials
    lo = scipy.stats.beta.ppf(0.025, k, n - k + 1) if k else 0.0
    hi = scipy.stats.beta.ppf(0.975, k + 1, n - k) if k < n else 1.0
    print(f"smoke at {args.rate:g} Hz, sweep {length:.2f} s, {n} kills (seed {args.seed})")
    print("outcomes:", dict(sorted(outcomes.items())))
    print(f"damaged: {k} of {n} = {k / n:.4f} (95 % CI {lo:.4f}-{hi:.4f}); goal 0")
    for trial, at, message in damaged:
        print(f"  trial {trial}, killed at {at:.3f} s: {message}")


if __name__ == "__main__":
    main()
