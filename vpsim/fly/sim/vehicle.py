"""URDF of the camera drone, generated from :class:`vpsim.fly.control.QuadParams`.

Links and joints (frames as in :mod:`vpsim.fly.control`; body x forward, y left, z up)::

    base  --gimbal_yaw (revolute, axis +z, at gimbal_mount_m)-->  gimbal_yaw_link
          --gimbal_roll (revolute, axis +x)-->                     gimbal_roll_link
          --gimbal_pitch (revolute, axis -y: positive looks up)--> gimbal_pitch_link
          --camera_joint (fixed, xyz = camera_offset_m, rpy = (-pi/2, 0, -pi/2))--> camera

The ``camera`` link's frame is the OpenCV optical frame (x right, y down, z forward); at zero
gimbal angles it looks along body +x. The base link's inertial frame is its link frame (the
centre of mass), so PyBullet's base pose is the body pose of :class:`vpsim.fly.control.QuadState`.

Nothing of the drone may show in rendered images: PyBullet's renderer draws a link's collision
shapes when it has no visual shape, so the base carries one invisible-in-practice visual (a
sphere of 0.1 mm radius at the centre of mass, far behind the camera) and the gimbal links have
neither visuals nor collision shapes. The base's collision box (0.25 x 0.25 x 0.19 m, the
Phantom's size with its landing gear, bottom 0.12 m below the centre of mass) lets it stand on
the ground.
"""

from __future__ import annotations

import math
import os
import tempfile
from pathlib import Path

from vpsim.fly.control import QuadParams

BODY_BOX_M = (0.25, 0.25, 0.19)  # collision box size (x, y, z)
BODY_BOX_CENTRE_M = (0.0, 0.0, -0.025)  # its centre: bottom at z = -0.12 m (landing gear)
CAMERA_MASS_KG = 1e-3  # the optical-frame link (PyBullet wants a mass on every link)
GIMBAL_JOINT_EFFORT_NM = 0.5  # gimbal motor torque limit (small brushless gimbal motor)


def _v(values) -> str:
    return " ".join(f"{float(x):.9g}" for x in values)


def _inertial(mass: float, ixx: float, iyy: float, izz: float, xyz=(0.0, 0.0, 0.0)) -> str:
    return (f'<inertial><origin xyz="{_v(xyz)}" rpy="0 0 0"/><mass value="{mass:.9g}"/>'
            f'<inertia ixx="{ixx:.9g}" iyy="{iyy:.9g}" izz="{izz:.9g}" ixy="0" ixz="0" iyz="0"/>'
            f"</inertial>")


def _cube_inertia(mass: float, side: float) -> tuple[float, float, float]:
    i = mass * side * side / 6.0
    return i, i, i


def urdf_text(params: QuadParams) -> str:
    """The URDF document for ``params`` (see the module docstring)."""
    m_yaw, m_roll, m_pitch = params.gimbal_link_masses_kg
    base_mass = params.mass_kg - m_yaw - m_roll - m_pitch - CAMERA_MASS_KG
    if base_mass <= 0:
        raise ValueError("gimbal link masses exceed the vehicle mass")
    ixx, iyy, izz = params.inertia_kgm2
    lo, hi = params.gimbal_lower_rad, params.gimbal_upper_rad
    rate = params.gimbal_max_rate_rad_s
    links = [
        '<link name="base">' + _inertial(base_mass, ixx, iyy, izz)
        + '<visual><origin xyz="0 0 0"/><geometry><sphere radius="0.0001"/></geometry></visual>'
        + f'<collision><origin xyz="{_v(BODY_BOX_CENTRE_M)}" rpy="0 0 0"/>'
        + f'<geometry><box size="{_v(BODY_BOX_M)}"/></geometry></collision></link>',
        '<link name="gimbal_yaw_link">' + _inertial(m_yaw, *_cube_inertia(m_yaw, 0.04)) + "</link>",
        '<link name="gimbal_roll_link">' + _inertial(m_roll, *_cube_inertia(m_roll, 0.04))
        + "</link>",
        '<link name="gimbal_pitch_link">' + _inertial(m_pitch, *_cube_inertia(m_pitch, 0.04))
        + "</link>",
        '<link name="camera">' + _inertial(CAMERA_MASS_KG, 1e-7, 1e-7, 1e-7) + "</link>",
    ]

    def revolute(name, parent, child, xyz, axis, i):
        return (f'<joint name="{name}" type="revolute"><parent link="{parent}"/>'
                f'<child link="{child}"/><origin xyz="{_v(xyz)}" rpy="0 0 0"/>'
                f'<axis xyz="{_v(axis)}"/><limit lower="{lo[i]:.12g}" upper="{hi[i]:.12g}" '
                f'effort="{GIMBAL_JOINT_EFFORT_NM}" velocity="{rate:.9g}"/></joint>')

    joints = [
        revolute("gimbal_yaw", "base", "gimbal_yaw_link", params.gimbal_mount_m, (0, 0, 1), 0),
        revolute("gimbal_roll", "gimbal_yaw_link", "gimbal_roll_link", (0, 0, 0), (1, 0, 0), 1),
        revolute("gimbal_pitch", "gimbal_roll_link", "gimbal_pitch_link", (0, 0, 0), (0, -1, 0),
                 2),
        '<joint name="camera_joint" type="fixed"><parent link="gimbal_pitch_link"/>'
        f'<child link="camera"/><origin xyz="{_v(params.camera_offset_m)}" '
        f'rpy="{-math.pi / 2:.17g} 0 {-math.pi / 2:.17g}"/></joint>',
    ]
    return ('<?xml version="1.0"?>\n<robot name="vpsim_quad">\n  '
            + "\n  ".join(links + joints) + "\n</robot>\n")


def write_urdf(params: QuadParams, path: Path) -> Path:
    """Write the drone's URDF to ``path`` (atomically) and return the path."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=path.name + ".", suffix=".tmp", dir=path.parent)
    try:
        with os.fdopen(fd, "w", encoding="utf-8") as f:
            f.write(urdf_text(params))
        os.replace(tmp, path)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise
    return path
