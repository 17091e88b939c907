"""A page opened in a real headless browser (Debian's chromium), for the HTML reports'
tests: the test is skipped where there is no chromium."""

from __future__ import annotations

import shutil
import subprocess
from pathlib import Path

import pytest

CHROMIUM = next((p for p in (shutil.which(n) for n in ("chromium", "chromium-browser",
                                                        "google-chrome")) if p), None)
PNG_MAGIC = b"\x89PNG\r\n\x1a\n"


def browser(tmp: Path, *args: str) -> subprocess.CompletedProcess:
    """Chromium headless with ``args`` (``--dump-dom URL``, ``--screenshot=PNG URL``), its
    profile in ``tmp``."""
    if CHROMIUM is None:
        pytest.skip("no chromium binary (apt-get install chromium) to open the report in")
    command = [CHROMIUM, "--headless", "--no-sandbox", "--disable-gpu", "--disable-quic",
               "--no-first-run", "--disable-background-networking",
               "--disable-component-update", "--disable-sync", f"--user-data-dir={tmp}", *args]
    return subprocess.run(command, capture_output=True, text=True, timeout=120, check=True)
