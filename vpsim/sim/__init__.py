"""The PyBullet simulation of the camera drone (the only package that imports PyBullet).

- :mod:`vpsim.sim.vehicle` writes the drone's URDF from :class:`vpsim.control.QuadParams`.
- :mod:`vpsim.sim.world` is the physics world (:class:`SimWorld`): one DIRECT client, a ground
  plane and the drone, stepped with rotor speeds, gimbal targets and the wind.
"""

from vpsim.sim.vehicle import write_urdf
from vpsim.sim.world import SimWorld

__all__ = ["SimWorld", "write_urdf"]
