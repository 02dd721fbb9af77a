"""A prepared interpreter that forks children to run sysid_jms: for kill -9 and full-disk tests.

Importing sysid_jms takes seconds of CPU, forking a millisecond: the ``forker``
fixture (tests/conftest.py, one per test process) starts one interpreter with
everything imported, and each test's child is forked from it. A child runs
``sysid_jms.cli.main(argv)`` as ``python -m sysid_jms`` would, or a snippet of
Python (with ``ARGS`` bound to its arguments), optionally under RLIMIT_FSIZE
(CPython ignores SIGXFSZ, so writes beyond the limit fail with EFBIG, as on a
full disk). A kill at a random moment then lands in the work, not in imports.
"""

from __future__ import annotations

import contextlib
import json
import os
import select
import signal
import subprocess
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]

FORKER = r"""
import json, os, resource, sys
from sysid_jms.cli import main
# what a command imports lazily, imported once here so that each forked child runs the
# command itself (and a kill at a random moment lands in the work, not in imports)
import scipy.signal, scipy.io, pandas, sysid_jms.acquisition, sysid_jms.archive, sysid_jms.frf
import sysid_jms.fit, sysid_jms.batch, sysid_jms.batch.design_loop, sysid_jms.batch.pipeline
import h5py, pytest
print("ready", flush=True)
for line in sys.stdin:
    job = json.loads(line)
    pid = os.fork()
    if pid == 0:
        log = os.open(job["log"], os.O_WRONLY | os.O_CREAT | os.O_TRUNC, 0o644)
        os.dup2(log, 1)
        os.dup2(log, 2)
        if job["fsize"]:
            resource.setrlimit(resource.RLIMIT_FSIZE, (job["fsize"], job["fsize"]))
        try:
            if job["code"] is None:
                code = main(job["argv"])
            else:
                exec(compile(job["code"], "<forked>", "exec"), {"ARGS": job["argv"]})
                code = 0
        except SystemExit as stop:
            code = stop.code if isinstance(stop.code, int) else 1
        except BaseException:
            import traceback
            traceback.print_exc()
            code = 99
        sys.stdout.flush()
        sys.stderr.flush()
        os._exit(code)  # a forked child leaves without the parent's clean-up
    print(pid, flush=True)
    print(os.waitstatus_to_exitcode(os.waitpid(pid, 0)[1]), flush=True)
"""


class Forker:
    """One interpreter with sysid_jms imported, forking a child per command."""

    def __init__(self, folder):
        env = dict(os.environ, OPENBLAS_NUM_THREADS="1", OMP_NUM_THREADS="1")
        self.folder = folder
        self.proc = subprocess.Popen(
            [sys.executable, "-c", FORKER],
            cwd=ROOT,
            env=env,
            stdin=subprocess.PIPE,
            stdout=subprocess.PIPE,
        )
        self._buffer = b""
        self._running = False
        assert self._line(120) == "ready"

    def _line(self, timeout):
        deadline = time.monotonic() + timeout
        while b"\n" not in self._buffer:
            left = deadline - time.monotonic()
            ready, _, _ = select.select([self.proc.stdout], [], [], max(left, 0))
            assert ready, "the forked child did not answer in time"
            chunk = os.read(self.proc.stdout.fileno(), 4096)
            assert chunk, "the forking interpreter died"
            self._buffer += chunk
        line, self._buffer = self._buffer.split(b"\n", 1)
        return line.decode()

    def start(self, argv, *, code=None, fsize=None):
        """Start ``sysid-jms ARGV`` (or the Python ``code``, ``ARGS`` = argv) in a child.

        Returns the child's pid. One child at a time: a child that a failed test left
        running is killed and waited for first.
        """
        if self._running:
            with contextlib.suppress(ProcessLookupError):
                os.kill(self._pid, signal.SIGKILL)
            self.wait()
        self.log = self.folder / f"log{time.monotonic_ns()}.txt"
        job = {"argv": [str(a) for a in argv], "log": str(self.log), "fsize": fsize, "code": code}
        self.proc.stdin.write((json.dumps(job) + "\n").encode())
        self.proc.stdin.flush()
        self._pid = int(self._line(60))
        self._running = True
        return self._pid

    def wait(self, timeout=120):
        """Return the child's exit code (negative: the signal that ended it) and its output."""
        code = int(self._line(timeout))
        self._running = False
        # a child killed at once may not have opened its log yet
        return code, self.log.read_text(errors="replace") if self.log.exists() else ""

    def ended(self):
        """Whether the child started last has ended (its exit code is waiting to be read)."""
        if b"\n" in self._buffer:
            return True
        ready, _, _ = select.select([self.proc.stdout], [], [], 0)
        return bool(ready)

    def run(self, argv, *, fsize=None):
        self.start(argv, fsize=fsize)
        return self.wait()

    def close(self):
        self.proc.stdin.close()
        self.proc.wait(timeout=30)
        self.proc.stdout.close()
