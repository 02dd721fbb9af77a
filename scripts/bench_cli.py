"""Benchmark: how fast the command line answers, against a bare ``python -c pass``.

Goal: ``sysid-jms --help``, ``info``, ``model`` and an error path each answer in
under 0.5 s. Each command is started as a fresh process, as a user starts it,
``--repeat`` times (default 7); the median wall time is printed beside the
same for a bare interpreter measured in the same run, with their ratio and
the difference (the CLI's own start-up). For scale it also times importing
the heavy libraries the commands above never import (python-control,
matplotlib, lmfit, scipy.signal): what each of them cost before the imports
were made lazy. On a loaded machine every number grows; the ratios and the
differences are what to compare between runs.
"""

from __future__ import annotations

import argparse
import shutil
import statistics
import subprocess
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
ARCHIVE = ROOT / "data" / "elbow_fe_dedicated_example.h5"
GOAL_S = 0.5


def cli() -> list[str]:
    """Return how to start the CLI: the console script beside this Python, else ``-m``."""
    script = Path(sys.executable).with_name("sysid-jms")
    if script.exists():
        return [str(script)]
    found = shutil.which("sysid-jms")
    return [found] if found else [sys.executable, "-m", "sysid_jms"]


def wall(argv: list[str], repeat: int) -> float:
    """Return the median wall time [s] of running ``argv`` to its end, output discarded."""
    times = []
    for _ in range(repeat):
        t0 = time.perf_counter()
        subprocess.run(argv, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, check=False)
        times.append(time.perf_counter() - t0)
    return statistics.median(times)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--repeat", type=int, default=7, help="runs per command (median)")
    args = parser.parse_args()
    run = cli()
    cases = {
        "sysid-jms --help": [*run, "--help"],
        "sysid-jms (no arguments)": run,
        "sysid-jms info ARCHIVE": [*run, "info", str(ARCHIVE)],
        "sysid-jms model": [*run, "model"],
        "sysid-jms model --alpha nan (error)": [*run, "model", "--alpha", "nan"],
        "sysid-jms info missing.h5 (error)": [*run, "info", "missing.h5"],
    }
    heavy = "import control, lmfit, matplotlib.pyplot, scipy.signal"
    bare = wall([sys.executable, "-c", "pass"], args.repeat)
    print(f"baseline  python -c pass: {bare:.3f} s (median of {args.repeat})")
    print(f"{'command':40s} {'wall [s]':>9s} {'x bare':>7s} {'+ [s]':>7s}  goal < {GOAL_S} s")
    for label, argv in cases.items():
        t = wall(argv, args.repeat)
        verdict = "ok" if t < GOAL_S else "SLOW"
        print(f"{label:40s} {t:9.3f} {t / bare:7.1f} {t - bare:7.3f}  {verdict}")
    t = wall([sys.executable, "-c", heavy], args.repeat)
    print(f"{'for scale: ' + heavy:40s} {t:9.3f} {t / bare:7.1f} {t - bare:7.3f}  (never paid now)")


if __name__ == "__main__":
    main()
