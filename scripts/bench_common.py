"""What the benchmark scripts share: running `vpsim` as a user does, in a fresh process."""

from __future__ import annotations

import os
import subprocess
import sys
import time
from dataclasses import dataclass
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent


@dataclass(frozen=True)
class Measured:
    """One `vpsim` process: its wall time (s), peak resident memory (MB) and exit status."""

    wall_s: float
    peak_mb: float
    returncode: int


def vpsim_measured(*args: str, check: bool = True) -> Measured:
    """Run ``vpsim -q ARGS`` in a fresh process from the repository root; its wall time and
    peak memory (that process's own, from wait4). A failure raises CalledProcessError unless
    ``check`` is False."""
    start = time.perf_counter()
    process = subprocess.Popen([sys.executable, "-m", "vpsim.cli", "-q", *args], cwd=ROOT,
                               stdout=subprocess.DEVNULL)
    _, status, usage = os.wait4(process.pid, 0)
    wall = time.perf_counter() - start
    code = os.waitstatus_to_exitcode(status)
    process.returncode = code
    if check and code != 0:
        raise subprocess.CalledProcessError(code, ["vpsim", *args])
    return Measured(wall, usage.ru_maxrss / 1024, code)


def vpsim(*args: str) -> float:
    """Run ``vpsim -q ARGS`` in a fresh process from the repository root; its wall time (s)."""
    return vpsim_measured(*args).wall_s
