"""The PyBullet simulation of the camera drone (the only package that imports PyBullet).

- :mod:`vpsim.sim.vehicle` writes the drone's URDF from :class:`vpsim.control.QuadParams`.
- :mod:`vpsim.sim.world` is the physics world (:class:`SimWorld`): one DIRECT client, a ground
  plane and the drone, stepped with rotor speeds, gimbal targets and the wind.
- :mod:`vpsim.sim.render` renders calibrated images headless.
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

from vpsim.sim.vehicle import write_urdf  # noqa: E402
from vpsim.sim.world import SimWorld  # noqa: E402

__all__ = ["SimWorld", "write_urdf"]
