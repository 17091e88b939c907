"""The PyBullet simulation of the camera drone (the only package that imports PyBullet).

- :mod:`vpsim.fly.sim.vehicle` writes the drone's URDF from :class:`vpsim.fly.control.QuadParams`.
- :mod:`vpsim.fly.sim.world` is the physics world (:class:`SimWorld`): one DIRECT client, a ground
  plane and the drone, stepped with rotor speeds, gimbal targets and the wind.
- :mod:`vpsim.fly.sim.render` renders calibrated images headless.
"""

import os

from vpsim.core.native import native_output_to

with native_output_to(os.devnull, (2,)):  # its C code prints a build-time banner at import
    import pybullet  # noqa: F401
