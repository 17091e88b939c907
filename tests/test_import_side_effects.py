"""Importing vpsim changes nothing in the process (environment, umask, matplotlib's backend),
so it can be used as a library and from worker processes; artifacts still get the modes an
ordinary file would."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import pytest

from vpsim.core import artifacts

PROBE = """
import json, os, pkgutil, importlib, sys
def umask():
    for line in open("/proc/self/status"):
        if line.startswith("Umask:"):
            return line.split()[1]
# the dependencies first: what they do on import (OpenCV sets LD_LIBRARY_PATH) is theirs
import cv2, matplotlib, numpy, pybullet, pycolmap, pymavlink.dialects.v20.common, trimesh
before = (dict(os.environ), umask())
backend = matplotlib.rcParams._get("backend")
import vpsim
names = [m.name for m in pkgutil.walk_packages(vpsim.__path__, "vpsim.")]
for name in names:
    importlib.import_module(name)
after = (dict(os.environ), umask())
print(json.dumps({"modules": len(names), "env_same": before[0] == after[0],
                  "umask_same": before[1] == after[1],
                  "backend_same": matplotlib.rcParams._get("backend") == backend,
                  "pyplot": "matplotlib.pyplot" in sys.modules}))
"""


@pytest.mark.skipif(not Path("/proc/self/status").exists(), reason="reads the umask from /proc")
def test_importing_every_vpsim_module_changes_nothing() -> None:
    env = {k: v for k, v in os.environ.items() if k != "MAVLINK20"}
    out = subprocess.run([sys.executable, "-c", PROBE], capture_output=True, text=True,
                         env=env, check=True, timeout=300).stdout
    result = json.loads(out.strip().splitlines()[-1])
    assert result["modules"] > 20
    assert result["env_same"], "an import set an environment variable (MAVLINK20?)"
    assert result["umask_same"]
    assert result["backend_same"] and not result["pyplot"]


@pytest.mark.parametrize("umask", [0o022, 0o077])
def test_artifacts_get_the_mode_the_umask_gives(tmp_path: Path, umask: int) -> None:
    old = os.umask(umask)
    try:
        path = artifacts.write_bytes(tmp_path / "a.bin", b"x")
    finally:
        os.umask(old)
    assert path.stat().st_mode & 0o777 == 0o666 & ~umask
    assert not list(tmp_path.glob(".*.part"))
