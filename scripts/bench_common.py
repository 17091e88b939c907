"""What the benchmark scripts share: running `vpsim` as a user does, in a fresh process."""

from __future__ import annotations

import subprocess
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent


def vpsim(*args: str) -> float:
    """Run ``vpsim -q ARGS`` in a fresh process from the repository root; its wall time (s)."""
    start = time.perf_counter()
    subprocess.run([sys.executable, "-m", "vpsim.cli", "-q", *args], check=True, cwd=ROOT,
                   stdout=subprocess.DEVNULL)
    return time.perf_counter() - start
