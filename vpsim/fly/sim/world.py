"""The PyBullet physics world: one DIRECT client, a ground plane at z = 0 and the drone.

:meth:`SimWorld.step` advances one physics step (``1 / physics_hz`` s). Per step it applies

- the rotors' thrust ``kf w_i^2`` along body +z at the rotor positions and their reaction
  torques ``-ROTOR_SPIN[i] km w_i^2`` about body z (see :mod:`vpsim.fly.control`). They are applied
  as their resultant wrench at the base's centre of mass (one force, one torque, world frame),
  which for forces on one rigid link is exactly the same as four forces at the rotor positions;
- the body drag of :func:`vpsim.fly.control.drag_force_body` on the air-relative velocity
  ``v - wind``, at the centre of mass;
- the gimbal's joint position motors, re-commanded only when the target changes;

and then calls ``stepSimulation``. Gravity is PyBullet's; linear and angular damping are off,
so the dynamics are those of the numpy model in the tests. Rotor speeds act instantly (no motor
lag is modelled).

Nothing is drawn for the ground or the drone: the renderer (which loads its visuals into
:attr:`SimWorld.client`) sees neither; see :mod:`vpsim.fly.sim.vehicle`.
"""

from __future__ import annotations

import tempfile
from pathlib import Path

import numpy as np
import pybullet as p

from vpsim.fly.control import (
    GRAVITY_MPS2,
    QuadParams,
    QuadState,
    allocation_matrix,
    drag_force_body,
)
from vpsim.fly.sim.vehicle import write_urdf

CAMERA_LINK = 3  # link index of the optical frame (joints 0, 1, 2: gimbal yaw, roll, pitch)
GIMBAL_JOINTS = (0, 1, 2)
# Gimbal position motors. PyBullet's position motor asks, per step, for the joint velocity
# position_gain * error / dt (and velocity_gain * velocity error), capped by max velocity and
# force: 0.08 at 240 Hz is a time constant of dt / 0.08 = 52 ms, so small moves settle (to 2 %)
# in about 0.2 s. The torque limit is a small brushless gimbal motor's.
GIMBAL_POSITION_GAIN_240HZ = 0.08
GIMBAL_VELOCITY_GAIN = 1.0
GIMBAL_FORCE_NM = 0.5


class SimWorld:
    """The drone in a PyBullet DIRECT world (see the module docstring).

    ``physics_hz`` sets the fixed time step; ``start_position`` (m) and ``start_yaw`` (rad) the
    initial pose of the body, at rest, gimbal at zero.
    """

    def __init__(self, params: QuadParams, physics_hz: int = 240,
                 start_position=(0.0, 0.0, 0.2), start_yaw: float = 0.0) -> None:
        self.params = params
        self.physics_hz = int(physics_hz)
        self.dt = 1.0 / self.physics_hz
        self.time_s = 0.0
        self.client = p.connect(p.DIRECT)
        cid = self.client
        try:
            p.resetSimulation(physicsClientId=cid)
            p.setGravity(0.0, 0.0, -GRAVITY_MPS2, physicsClientId=cid)
            p.setPhysicsEngineParameter(fixedTimeStep=self.dt, numSubSteps=0,
                                        physicsClientId=cid)
            plane = p.createCollisionShape(p.GEOM_PLANE, physicsClientId=cid)
            hidden = p.createVisualShape(p.GEOM_SPHERE, radius=1e-4,
                                         visualFramePosition=[0.0, 0.0, -10.0],
                                         physicsClientId=cid)
            self.ground_id = p.createMultiBody(0.0, plane, hidden, [0.0, 0.0, 0.0],
                                               physicsClientId=cid)
            with tempfile.TemporaryDirectory(prefix="vpsim_urdf_") as tmp:
                urdf = write_urdf(params, Path(tmp) / "quad.urdf")
                orn = p.getQuaternionFromEuler([0.0, 0.0, float(start_yaw)])
                self.body_id = p.loadURDF(str(urdf), list(map(float, start_position)), orn,
                                          flags=p.URDF_USE_INERTIA_FROM_FILE,
                                          physicsClientId=cid)
            for link in range(-1, p.getNumJoints(self.body_id, physicsClientId=cid)):
                p.changeDynamics(self.body_id, link, linearDamping=0.0, angularDamping=0.0,
                                 jointDamping=0.0, physicsClientId=cid)
        except BaseException:
            p.disconnect(physicsClientId=cid)
            raise
        # rotor model coefficients, as plain floats for the per-step hot path
        a = allocation_matrix(params)
        self._alloc = [list(map(float, row)) for row in a]
        self._gimbal_gain = GIMBAL_POSITION_GAIN_240HZ * 240.0 / self.physics_hz
        self._gimbal_target: tuple[float, float, float] | None = None
        self._lo = tuple(map(float, params.gimbal_lower_rad))
        self._hi = tuple(map(float, params.gimbal_upper_rad))
        self.set_gimbal_target(np.zeros(3))

    # ------------------------------------------------------------------ stepping

    def set_gimbal_target(self, gimbal_target) -> None:
        """Command the gimbal joints (yaw, roll, pitch) rad, clipped to their limits."""
        target = tuple(min(max(float(a), lo), hi)
                       for a, lo, hi in zip(gimbal_target, self._lo, self._hi, strict=True))
        if target == self._gimbal_target:
            return
        self._gimbal_target = target
        for joint, angle in zip(GIMBAL_JOINTS, target, strict=True):
            p.setJointMotorControl2(self.body_id, joint, p.POSITION_CONTROL, targetPosition=angle,
                                    targetVelocity=0.0, force=GIMBAL_FORCE_NM,
                                    positionGain=self._gimbal_gain,
                                    velocityGain=GIMBAL_VELOCITY_GAIN,
                                    maxVelocity=self.params.gimbal_max_rate_rad_s,
                                    physicsClientId=self.client)

    def step(self, rotor_speeds, gimbal_target, wind_velocity) -> None:
        """One physics step with rotor speeds (4,) rad/s, gimbal target (3,) rad and the wind
        (3,) m/s at the drone."""
        cid, body = self.client, self.body_id
        w0, w1, w2, w3 = (float(w) * float(w) for w in rotor_speeds)
        a = self._alloc
        thrust = a[0][0] * w0 + a[0][1] * w1 + a[0][2] * w2 + a[0][3] * w3
        tx = a[1][0] * w0 + a[1][1] * w1 + a[1][2] * w2 + a[1][3] * w3
        ty = a[2][0] * w0 + a[2][1] * w1 + a[2][2] * w2 + a[2][3] * w3
        tz = a[3][0] * w0 + a[3][1] * w1 + a[3][2] * w2 + a[3][3] * w3
        pos, orn = p.getBasePositionAndOrientation(body, physicsClientId=cid)
        vel = p.getBaseVelocity(body, physicsClientId=cid)[0]
        r = p.getMatrixFromQuaternion(orn)  # row-major world_from_body
        wx, wy, wz = wind_velocity
        ax, ay, az = vel[0] - wx, vel[1] - wy, vel[2] - wz
        # air velocity in the body frame: R^T (v - wind)
        bx = r[0] * ax + r[3] * ay + r[6] * az
        by = r[1] * ax + r[4] * ay + r[7] * az
        bz = r[2] * ax + r[5] * ay + r[8] * az
        fx, fy, fz = drag_force_body(self.params, (bx, by, bz))
        fz += thrust
        force = (r[0] * fx + r[1] * fy + r[2] * fz, r[3] * fx + r[4] * fy + r[5] * fz,
                 r[6] * fx + r[7] * fy + r[8] * fz)
        torque = (r[0] * tx + r[1] * ty + r[2] * tz, r[3] * tx + r[4] * ty + r[5] * tz,
                  r[6] * tx + r[7] * ty + r[8] * tz)
        p.applyExternalForce(body, -1, force, pos, p.WORLD_FRAME, physicsClientId=cid)
        p.applyExternalTorque(body, -1, torque, p.WORLD_FRAME, physicsClientId=cid)
        self.set_gimbal_target(gimbal_target)
        p.stepSimulation(physicsClientId=cid)
        self.time_s += self.dt

    def rest_at(self, position, duration_s: float = 0.0) -> None:
        """Put the body at rest at ``position`` (3,) m, level, keeping its heading, for
        ``duration_s`` s of the clock (a landing and a battery swap: the motors stopped, the
        drone on its feet)."""
        cid, body = self.client, self.body_id
        _, orn = p.getBasePositionAndOrientation(body, physicsClientId=cid)
        yaw = p.getEulerFromQuaternion(orn)[2]
        p.resetBasePositionAndOrientation(body, list(map(float, position)),
                                          p.getQuaternionFromEuler([0.0, 0.0, yaw]),
                                          physicsClientId=cid)
        p.resetBaseVelocity(body, [0.0, 0.0, 0.0], [0.0, 0.0, 0.0], physicsClientId=cid)
        self.time_s += float(duration_s)

    # ------------------------------------------------------------------ reading

    def state(self) -> QuadState:
        """The body's state (position, velocity in the world; angular velocity in the body)."""
        cid, body = self.client, self.body_id
        pos, orn = p.getBasePositionAndOrientation(body, physicsClientId=cid)
        lin, ang = p.getBaseVelocity(body, physicsClientId=cid)
        rot = np.array(p.getMatrixFromQuaternion(orn)).reshape(3, 3)
        return QuadState(np.array(pos), np.array(lin), rot, rot.T @ np.array(ang))

    def gimbal(self) -> np.ndarray:
        """Measured gimbal joint angles (yaw, roll, pitch), rad."""
        states = p.getJointStates(self.body_id, GIMBAL_JOINTS, physicsClientId=self.client)
        return np.array([s[0] for s in states])

    @property
    def gimbal_target(self) -> np.ndarray:
        return np.array(self._gimbal_target)

    def camera_pose(self) -> tuple[np.ndarray, np.ndarray]:
        """``cam_from_world`` (R (3, 3), t (3,)) of the camera's optical frame, read from the
        simulation's link state: ``X_cam = R X_world + t``."""
        link = p.getLinkState(self.body_id, CAMERA_LINK, computeForwardKinematics=True,
                              physicsClientId=self.client)
        world_from_cam = np.array(p.getMatrixFromQuaternion(link[5])).reshape(3, 3)
        r = world_from_cam.T
        return r, -r @ np.array(link[4])

    def camera_twist(self) -> tuple[np.ndarray, np.ndarray]:
        """The camera's linear velocity (3,) m/s and angular velocity (3,) rad/s in its own
        optical frame, read from the simulation's link state (what blurs an exposure)."""
        link = p.getLinkState(self.body_id, CAMERA_LINK, computeLinkVelocity=1,
                              computeForwardKinematics=True, physicsClientId=self.client)
        cam_from_world = np.array(p.getMatrixFromQuaternion(link[5])).reshape(3, 3).T
        return cam_from_world @ np.array(link[6]), cam_from_world @ np.array(link[7])

    def close(self) -> None:
        """Disconnect the client (idempotent)."""
        if self.client is not None and self.client >= 0:
            try:
                p.disconnect(physicsClientId=self.client)
            except p.error:  # already disconnected
                pass
            self.client = -1

    def __enter__(self) -> SimWorld:
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    def __del__(self) -> None:  # pragma: no cover - best effort
        try:
            self.close()
        except Exception:
            pass

