"""Whole-process figures for the benchmarks: a command's exit code, wall time and peak memory."""

from __future__ import annotations

import os
import subprocess
import tempfile
import time


def timed(cmd: list[str]) -> tuple[int, float, float, str]:
    """Exit code, wall seconds, peak RSS in GiB of this one child (wait4, not the max over all
    children so far), and its stderr."""
    t0 = time.perf_counter()
    with tempfile.TemporaryFile("w+") as err:
        proc = subprocess.Popen(cmd, stdout=subprocess.DEVNULL, stderr=err, text=True)
        _, status, usage = os.wait4(proc.pid, 0)
        proc.returncode = os.waitstatus_to_exitcode(status)
        err.seek(0)
        return proc.returncode, time.perf_counter() - t0, usage.ru_maxrss / 2**20, err.read()
