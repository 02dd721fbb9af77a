"""Benchmark: how fast the command line answers, against a bare ``python -c pass``.

Goal: ``sysid-jms --help``, ``info``, ``model`` and an error path each answer in
under 0.5 s. Each command is started as a fresh process, as a user starts it,
``--repeat`` times (default 7), in turns with a bare interpreter, so that both
see the same load; the medians are printed with their ratio and difference
(the CLI's own start-up). For scale it also times importing numpy and h5py
(what ``info`` cannot do without) and the heavy libraries the commands above
no longer import (python-control, matplotlib, lmfit, scipy.signal; the
package imported them all before its imports were made lazy). On a loaded
machine every number grows; the ratios are what to compare between runs.

The commands run with their byte code cached, as in any Python set-up after
the first run (the children get ``PYTHONPYCACHEPREFIX``, a temporary folder,
and ``PYTHONDONTWRITEBYTECODE`` unset; one untimed run of each fills the
cache). A machine with ``PYTHONDONTWRITEBYTECODE=1`` (this one) otherwise
compiles the package's sources at every start: about 0.08 s more per
command here. ``--no-cache`` times that instead.
"""

from __future__ import annotations

import argparse
import os
import shutil
import statistics
import subprocess
import sys
import tempfile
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


ENV: dict[str, str] | None = None  # the children's environment (None: this one's)


def once(argv: list[str]) -> float:
    """Return the wall time [s] of running ``argv`` to its end, output discarded."""
    t0 = time.perf_counter()
    subprocess.run(argv, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, check=False, env=ENV)
    return time.perf_counter() - t0


def paired(argv: list[str], bare: list[str], repeat: int) -> tuple[float, float]:
    """Return the median wall times [s] of ``argv`` and of ``bare``, run in turns.

    Taking turns puts both under the same load, whatever other processes do.
    """
    times: list[tuple[float, float]] = [(once(argv), once(bare)) for _ in range(repeat)]
    return statistics.median(t for t, _ in times), statistics.median(b for _, b in times)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--repeat", type=int, default=7, help="runs per command (median)")
    parser.add_argument(
        "--no-cache", action="store_true", help="compile the sources at every start"
    )
    args = parser.parse_args()
    global ENV
    cache = tempfile.TemporaryDirectory(prefix="bench_cli_pycache_")
    if not args.no_cache:
        ENV = {k: v for k, v in os.environ.items() if k != "PYTHONDONTWRITEBYTECODE"}
        ENV["PYTHONPYCACHEPREFIX"] = cache.name
    run = cli()
    cases = {
        "sysid-jms --help": [*run, "--help"],
        "sysid-jms (no arguments)": run,
        "sysid-jms info ARCHIVE": [*run, "info", str(ARCHIVE)],
        "sysid-jms model": [*run, "model"],
        "sysid-jms model --alpha nan (error)": [*run, "model", "--alpha", "nan"],
        "sysid-jms info missing.h5 (error)": [*run, "info", "missing.h5"],
        "for scale: import numpy, h5py": [sys.executable, "-c", "import numpy, h5py"],
        "for scale: import control, lmfit, matplotlib.pyplot, scipy.signal": [
            sys.executable,
            "-c",
            "import control, lmfit, matplotlib.pyplot, scipy.signal",
        ],
    }
    bare = [sys.executable, "-c", "pass"]
    for argv in cases.values():  # fills the byte-code cache (or, with --no-cache, warms the disk)
        once(argv)
    state = "compiled at every start" if args.no_cache else "byte code cached"
    print(f"each command and a bare `python -c pass` in turns, median of {args.repeat} ({state})")
    print(f"{'command':40s} {'wall [s]':>9s} {'bare [s]':>9s} {'x bare':>7s} {'+ [s]':>7s}")
    for label, argv in cases.items():
        t, b = paired(argv, bare, args.repeat)
        verdict = "" if label.startswith("for scale") else f"  {'ok' if t < GOAL_S else 'SLOW'}"
        print(f"{label[:40]:40s} {t:9.3f} {b:9.3f} {t / b:7.1f} {t - b:7.3f}{verdict}")
    print(f"goal: each command under {GOAL_S} s on an idle machine; compare ratios between runs")


if __name__ == "__main__":
    main()
