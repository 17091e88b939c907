"""The PyBullet simulation of the camera drone (the only package that imports PyBullet).

- :mod:`vpsim.fly.sim.vehicle` writes the drone's URDF from :class:`vpsim.fly.control.QuadParams`.
- :mod:`vpsim.fly.sim.world` is the physics world (:class:`SimWorld`): one DIRECT client, a ground
  plane and the drone, stepped with rotor speeds, gimbal targets and the wind.
- :mod:`vpsim.fly.sim.render` renders calibrated images headless.
"""

import os
import sys


def _import_pybullet_quietly() -> None:
    """Import pybullet with file descriptor 2 muted: its C code prints a "pybullet build time"
    banner on stderr at import, noise in every vpsim command's output."""
    if "pybullet" in sys.modules:
        return
    sys.stderr.flush()
    saved = os.dup(2)
    try:
        with open(os.devnull, "wb") as null:
            os.dup2(null.fileno(), 2)
            import pybullet  # noqa: F401
    finally:
        os.dup2(saved, 2)
        os.close(saved)


_import_pybullet_quietly()

from vpsim.fly.sim.vehicle import write_urdf  # noqa: E402
from vpsim.fly.sim.world import SimWorld  # noqa: E402

__all__ = ["SimWorld", "write_urdf"]
