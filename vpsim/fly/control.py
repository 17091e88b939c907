"""The camera drone's model and flight controller: pure numpy, no PyBullet.

Frames
------
- World: right-handed, metres, Z up (shared/design.md).
- Body: x forward, y left, z up (FLU), origin at the centre of mass. ``rotation`` is
  ``world_from_body``; angular velocities are in the body frame.
- Rotors (X configuration, PX4 numbering), at ``arm_m / sqrt(2) * (sx, sy, 0)`` in the body frame:

  ====  ===========  ==========  =======================================
  i     position     (sx, sy)    spin seen from above (``ROTOR_SPIN``)
  ====  ===========  ==========  =======================================
  0     front right  (+1, -1)    counter-clockwise (+1)
  1     rear left    (-1, +1)    counter-clockwise (+1)
  2     front left   (+1, +1)    clockwise (-1)
  3     rear right   (-1, -1)    clockwise (-1)
  ====  ===========  ==========  =======================================

  Rotor i pushes ``kf w_i^2`` along body +z at its position and, spinning with angular velocity
  ``ROTOR_SPIN[i] * w_i`` about body +z, puts the reaction torque ``-ROTOR_SPIN[i] km w_i^2``
  about body z on the airframe.
- Gimbal: three revolute joints in the chain body -> yaw (about body +z) -> roll (about +x) ->
  pitch (about -y, so that positive pitch looks up), all with their axes through the mount point
  ``QuadParams.gimbal_mount_m``. At zero angles the camera looks along body +x with image right
  along body -y. The camera's optical frame is OpenCV's (x right, y down, z forward) and sits
  ``QuadParams.camera_offset_m`` from the joint axes, in the pitch link's frame; its fixed rotation
  from the pitch link is ``PITCH_FROM_OPTICAL`` (URDF rpy = (-pi/2, 0, -pi/2), the ROS optical
  frame).

Gimbal angles are ``(yaw, roll, pitch)`` in radians: ``R_body_from_pitch = Rz(yaw) Rx(roll)
R(-y, pitch)``.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

GRAVITY_MPS2 = 9.80665
AIR_DENSITY_KGM3 = 1.225  # ISA sea level
FEEDFORWARD_LIMIT_MARGIN = 1.25

ROTOR_SIGNS = np.array([[1.0, -1.0], [-1.0, 1.0], [1.0, 1.0], [-1.0, -1.0]])  # (sx, sy)
ROTOR_SPIN = np.array([1.0, 1.0, -1.0, -1.0])  # +1: counter-clockwise seen from above

# columns: the optical frame's x, y, z axes in the pitch link's frame (x fwd, y left, z up)
PITCH_FROM_OPTICAL = np.array([[0.0, 0.0, 1.0], [-1.0, 0.0, 0.0], [0.0, -1.0, 0.0]])


def _prop_coefficient(ct: float, power_exponent: int, diameter_m: float) -> float:
    """rho D^k C / (2 pi)^2: converts C_T (k = 4) or C_Q (k = 5) from rev/s to rad/s units."""
    return ct * AIR_DENSITY_KGM3 * diameter_m**power_exponent / (2.0 * math.pi) ** 2


# DJI 9450 self-tightening propeller: D = 9.4 in = 0.2388 m, pitch 5.0 in. Static coefficients
# of comparable 9 x 5 / 10 x 4.5 two-blade props in the UIUC Propeller Data Site (Brandt & Selig
# static tests): C_T ~ 0.10, C_P ~ 0.045 (so C_Q = C_P / 2 pi ~ 0.0072).
PROP_DIAMETER_M = 9.4 * 0.0254
KF_DEFAULT = _prop_coefficient(0.10, 4, PROP_DIAMETER_M)  # ~1.01e-5 N/(rad/s)^2
KM_DEFAULT = _prop_coefficient(0.045 / (2.0 * math.pi), 5, PROP_DIAMETER_M)  # ~1.7e-7 N m/(rad/s)^2


@dataclass(frozen=True)
class QuadParams:
    """A DJI Phantom 3 Professional-class camera drone (SI units, radians).

    Sources: "DJI spec" is the Phantom 3 Professional specification sheet (dji.com, 2015);
    everything else is an estimate, said so beside it.
    """

    # Take-off weight 1280 g including battery, gimbal and camera (DJI spec).
    mass_kg: float = 1.28
    # Diagonal size (motor to motor, propellers excluded) 350 mm (DJI spec) -> 175 mm arm.
    arm_m: float = 0.175
    # Diagonal inertia about the centre of mass (FLU axes). Estimate from a lumped-mass model:
    # 4 x (2312-size motor ~56 g + 9450 prop ~13 g) at the rotor positions, a 0.88 kg solid box
    # 0.20 x 0.20 x 0.10 m (shell, battery, electronics) and a 0.12 kg gimbal + camera 8 cm below
    # the centre: Ixx = Iyy = 4.2e-3 + 3.7e-3 + 0.8e-3, Izz = 8.5e-3 + 5.9e-3.
    inertia_kgm2: tuple[float, float, float] = (8.7e-3, 8.7e-3, 1.44e-2)
    # Rotor thrust and drag-torque coefficients (thrust = kf w^2, torque = km w^2, w in rad/s),
    # from the 9450 prop's size and UIUC static coefficients (see KF_DEFAULT). Check: hover at
    # w = sqrt(m g / 4 kf) ~ 560 rad/s ~ 5300 rpm, plausible for a ~960 KV 2312 motor on a
    # 4S (15.2 V) battery.
    kf: float = KF_DEFAULT
    km: float = KM_DEFAULT
    # Rotor speed limit: 800 rad/s (7640 rpm) gives thrust / weight = 4 kf w^2 / m g ~ 2.06, the
    # usual ~2 of camera drones (estimate; ~960 KV x 15.2 V ~ 14600 rpm unloaded).
    max_rotor_rad_s: float = 800.0
    # Body drag F = -(c1 v + c2 |v| v) per body axis on the air-relative velocity (N, m/s).
    # Horizontal: calibrated so that the drag at the DJI-spec 16 m/s top speed (ATTI mode)
    # balances the thrust at the DJI-spec 35 deg max tilt, m g tan 35 deg = 8.8 N, with 20 % of it
    # linear (rotor drag, 0.11 x 16 = 1.8 N) and 80 % quadratic (0.0275 x 16^2 = 7.0 N; a
    # C_D A = 2 c2 / rho = 0.045 m^2, about the airframe's frontal area). Vertical: twice the
    # quadratic term (top-down area about twice the frontal one; estimate).
    drag_linear: tuple[float, float, float] = (0.11, 0.11, 0.11)
    drag_quadratic: tuple[float, float, float] = (0.0275, 0.0275, 0.055)
    # Flight envelope (DJI spec): max tilt 35 deg, ascent 5 m/s, descent 3 m/s, speed 16 m/s.
    max_tilt_rad: float = math.radians(35.0)
    max_ascent_mps: float = 5.0
    max_descent_mps: float = 3.0
    max_speed_mps: float = 16.0
    # Gimbal joint limits (yaw, roll, pitch), radians. Pitch -90..+30 deg: the Phantom 3's
    # controllable range (DJI spec). Roll +-35 deg: the DJI Onboard SDK gimbal angle range
    # ("roll input range [-350, 350]" x 0.1 deg). Yaw +-30 deg: the Phantom 3's yaw axis only
    # stabilises (DJI Mobile SDK: "For Phantom 3 ... roll and yaw rotations are not available"),
    # so the body yaws to aim; its travel is an estimate.
    gimbal_lower_rad: tuple[float, float, float] = (math.radians(-30.0), math.radians(-35.0),
                                                    math.radians(-90.0))
    gimbal_upper_rad: tuple[float, float, float] = (math.radians(30.0), math.radians(35.0),
                                                    math.radians(30.0))
    # Gimbal joint speed limit (rad/s). The user-controllable pitch rate is 90 deg/s (DJI spec
    # "max controllable speed"); the stabiliser itself reacts faster: 180 deg/s (estimate).
    gimbal_max_rate_rad_s: float = math.pi
    # Where the gimbal axes meet, in the body frame, and the optical centre from there, in the
    # pitch link frame (estimates: axes 6 cm below the centre of mass, lens 3 cm in front of
    # them). The Phantom's gimbal hangs under the nose and the battery balances it; here the
    # mount sits on the vertical through the centre of mass, so the gimbal's weight puts no
    # pitching torque on the body and the whole vehicle's centre of mass stays on the thrust
    # axis whatever the gimbal angles.
    gimbal_mount_m: tuple[float, float, float] = (0.0, 0.0, -0.06)
    camera_offset_m: tuple[float, float, float] = (0.03, 0.0, 0.0)
    # Masses of the gimbal's moving links (yaw frame, roll frame, camera head; each centred on
    # the joint axes), part of mass_kg. Phantom 3 gimbal + camera ~0.12 kg (estimate); the URDF
    # uses them, the controller sees only the total.
    gimbal_link_masses_kg: tuple[float, float, float] = (0.02, 0.02, 0.06)
    # Lowest camera height the vehicle can hold: the landing gear reaches 6 cm below the
    # camera (collision box bottom 0.12 m below the centre of mass, camera 0.06 m below it),
    # plus 0.24 m for ground effect and position error (estimate; DJI's downward vision
    # positioning works from 0.3 m).
    min_camera_height_m: float = 0.3

    @property
    def rotor_positions_m(self) -> np.ndarray:
        """(4, 3) rotor positions in the body frame."""
        r = self.arm_m / math.sqrt(2.0)
        return np.column_stack([ROTOR_SIGNS * r, np.zeros(4)])


_DEFAULT_PARAMS = QuadParams()


@dataclass
class QuadState:
    """Rigid-body state: world position (m), world velocity (m/s), ``world_from_body``,
    body-frame angular velocity (rad/s)."""

    position: np.ndarray
    velocity: np.ndarray
    rotation: np.ndarray
    angular_velocity: np.ndarray


# --------------------------------------------------------------------------- rotations


def rot_x(a: float) -> np.ndarray:
    c, s = math.cos(a), math.sin(a)
    return np.array([[1.0, 0.0, 0.0], [0.0, c, -s], [0.0, s, c]])


def rot_y(a: float) -> np.ndarray:
    c, s = math.cos(a), math.sin(a)
    return np.array([[c, 0.0, s], [0.0, 1.0, 0.0], [-s, 0.0, c]])


def rot_z(a: float) -> np.ndarray:
    c, s = math.cos(a), math.sin(a)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


def yaw_of(rotation: np.ndarray) -> float:
    """Heading (rad, from the outer frame's x axis towards its y axis) of the inner frame's x
    axis, for a rotation (3, 3) ``outer_from_inner`` (the body's yaw of ``world_from_body``)."""
    return float(np.arctan2(rotation[1, 0], rotation[0, 0]))


# --------------------------------------------------------------------------- rotors, drag


def allocation_matrix(params: QuadParams) -> np.ndarray:
    """A (4, 4) with ``[thrust, tau_x, tau_y, tau_z] = A @ w**2`` (N, N m; body frame)."""
    pos = params.rotor_positions_m
    return np.vstack([
        np.full(4, params.kf),
        params.kf * pos[:, 1],  # tau_x = y f
        -params.kf * pos[:, 0],  # tau_y = -x f
        -ROTOR_SPIN * params.km,
    ])


def drag_force_body(params: QuadParams, air_velocity_body) -> tuple[float, float, float]:
    """Body drag (3,) N, body frame, of the body-frame air-relative velocity (3,) m/s:
    ``-(c1 v + c2 |v| v)`` per axis (in scalars: the physics runs it every step)."""
    vx, vy, vz = air_velocity_body
    (c1x, c1y, c1z), (c2x, c2y, c2z) = params.drag_linear, params.drag_quadratic
    return (-(c1x * vx + c2x * abs(vx) * vx), -(c1y * vy + c2y * abs(vy) * vy),
            -(c1z * vz + c2z * abs(vz) * vz))


# --------------------------------------------------------------------------- gimbal


def gimbal_rotation(gimbal: np.ndarray) -> np.ndarray:
    """``body_from_pitch_link`` (3, 3) for joint angles (yaw, roll, pitch)."""
    yaw, roll, pitch = (float(a) for a in gimbal)
    return rot_z(yaw) @ rot_x(roll) @ rot_y(-pitch)


def camera_rotation(body_rotation: np.ndarray, gimbal: np.ndarray) -> np.ndarray:
    """``cam_from_world`` (3, 3) of the optical frame for a ``world_from_body`` rotation and
    gimbal angles (yaw, roll, pitch): the forward kinematics of the URDF's chain."""
    return (np.asarray(body_rotation) @ gimbal_rotation(gimbal) @ PITCH_FROM_OPTICAL).T


def camera_position(params: QuadParams, position: np.ndarray, body_rotation: np.ndarray,
                    gimbal: np.ndarray) -> np.ndarray:
    """World position (3,) of the optical centre for a body at ``position``."""
    offset = np.asarray(params.gimbal_mount_m) + gimbal_rotation(gimbal) @ np.asarray(
        params.camera_offset_m)
    return np.asarray(position, dtype=float) + np.asarray(body_rotation) @ offset


def camera_pose(params: QuadParams, state: QuadState, gimbal: np.ndarray
                ) -> tuple[np.ndarray, np.ndarray]:
    """``cam_from_world`` (R (3, 3), t (3,)) with ``X_cam = R X_world + t``."""
    r = camera_rotation(state.rotation, gimbal)
    c = camera_position(params, state.position, state.rotation, gimbal)
    return r, -r @ c


def body_position_for_camera(params: QuadParams, camera_position_m: np.ndarray,
                             body_rotation: np.ndarray, gimbal: np.ndarray) -> np.ndarray:
    """Where the body's centre of mass must be (3,) for the optical centre to be at
    ``camera_position_m``, for a body attitude and gimbal angles (the inverse of
    :func:`camera_position`; the camera sits ~7 cm from the centre of mass)."""
    offset = camera_position(params, np.zeros(3), body_rotation, gimbal)
    return np.asarray(camera_position_m, dtype=float) - offset


def yaw_for_direction(direction: np.ndarray) -> float:
    """Body heading (rad) that lets the gimbal look along ``direction`` with zero gimbal yaw:
    the direction's azimuth, or +90 deg (image up = world +Y) when it is vertical."""
    d = np.asarray(direction, dtype=float)
    if abs(d[2]) / math.sqrt(d @ d) > 1.0 - 1e-9:  # look_rotations' test for vertical
        return math.pi / 2.0
    return math.atan2(d[1], d[0])


def gimbal_angles(body_rotation: np.ndarray, camera_direction: np.ndarray,
                  params: QuadParams | None = None) -> np.ndarray:
    """Joint angles (yaw, roll, pitch) rad that point the camera along ``camera_direction``
    (unit, world) with zero roll in the sense of vpsim.core.camera.look_rotations, compensating the
    body's attitude; each angle is clipped to the joint limits of ``params`` (default
    QuadParams())."""
    params = params or _DEFAULT_PARAMS
    # the zero-roll optical frame (as look_rotations, in scalars: this runs every control step)
    d0, d1, d2 = (float(c) for c in camera_direction)
    n = math.sqrt(d0 * d0 + d1 * d1 + d2 * d2)
    z0, z1, z2 = d0 / n, d1 / n, d2 / n
    u0, u1, u2 = (0.0, 1.0, 0.0) if abs(z2) > 1.0 - 1e-9 else (0.0, 0.0, 1.0)
    k = u0 * z0 + u1 * z1 + u2 * z2
    u0, u1, u2 = u0 - k * z0, u1 - k * z1, u2 - k * z2
    n = math.sqrt(u0 * u0 + u1 * u1 + u2 * u2)
    y0, y1, y2 = -u0 / n, -u1 / n, -u2 / n
    x0, x1, x2 = y1 * z2 - y2 * z1, y2 * z0 - y0 * z2, y0 * z1 - y1 * z0
    # body_from_pitch = R_b^T world_from_pitch = R_b^T [z, -x, -y] = Rz(yaw) Rx(roll) Ry(-pitch)
    (b00, b01, b02), (b10, b11, b12), (b20, b21, b22) = np.asarray(body_rotation).tolist()
    m01 = -(b00 * x0 + b10 * x1 + b20 * x2)
    m11 = -(b01 * x0 + b11 * x1 + b21 * x2)
    m21 = -(b02 * x0 + b12 * x1 + b22 * x2)
    m20 = b02 * z0 + b12 * z1 + b22 * z2
    m22 = -(b02 * y0 + b12 * y1 + b22 * y2)
    roll = math.asin(max(-1.0, min(1.0, m21)))
    yaw = math.atan2(-m01, m11)
    pitch = -math.atan2(-m20, m22)
    lo, hi = params.gimbal_lower_rad, params.gimbal_upper_rad
    return np.array([min(max(yaw, lo[0]), hi[0]), min(max(roll, lo[1]), hi[1]),
                     min(max(pitch, lo[2]), hi[2])])


# --------------------------------------------------------------------------- controller


@dataclass(frozen=True)
class Gains:
    """Cascaded-controller gains (per axis x, y, z; SI units)."""

    position: tuple[float, float, float] = (1.3, 1.3, 1.3)  # 1/s: velocity per metre of error
    velocity: tuple[float, float, float] = (3.6, 3.6, 3.6)  # 1/s: acceleration per m/s
    velocity_integral: tuple[float, float, float] = (2.0, 2.0, 2.0)  # 1/s^2
    integral_limit_mps2: float = 3.0  # clamp of the integral term (anti-windup)
    integral_zone_m: float = 1.0  # integrate only this close to the target ...
    integral_speed_mps: float = 0.3  # ... and this slow
    attitude: tuple[float, float, float] = (6.0, 6.0, 3.0)  # 1/s: body rate per rad of error
    rate: tuple[float, float, float] = (18.0, 18.0, 8.0)  # 1/s: angular accel per rad/s
    max_rate_rad_s: tuple[float, float, float] = (4.0, 4.0, 2.0)
    max_vertical_accel_mps2: float = 6.0
    velocity_slew_mps2: float = 6.0  # the velocity command changes at most this fast


@dataclass
class CascadedController:
    """Position -> velocity (PI) -> acceleration -> attitude (geometric, on SO(3)) -> body rates
    (P + gyroscopic feed-forward) -> torques -> rotor speeds, run every ``control_dt`` seconds.

    The vehicle follows ``position_target`` and the heading ``yaw_target``; the commanded speed
    is limited to ``velocity_limit`` (m/s, 3-D) if given and always to the vehicle's envelope
    (ascent, descent, top speed); the horizontal acceleration to ``g tan(max_tilt)``.
    """

    params: QuadParams
    control_dt: float
    gains: Gains = field(default_factory=Gains)
    drag_feedforward: bool = True

    def __post_init__(self) -> None:
        p, g = self.params, self.gains
        self._alloc_inv = np.linalg.inv(allocation_matrix(p))
        self._w2_max = p.max_rotor_rad_s**2
        self._max_h_accel = GRAVITY_MPS2 * math.tan(p.max_tilt_rad)
        self._kp_t, self._kv_t, self._ki_t = tuple(g.position), tuple(g.velocity), tuple(
            g.velocity_integral)
        self._katt_t, self._krate_t = tuple(g.attitude), tuple(g.rate)
        self._max_rate_t, self._inertia_t = tuple(g.max_rate_rad_s), tuple(p.inertia_kgm2)
        self._alloc_inv_t = self._alloc_inv.tolist()
        self.reset()

    def reset(self) -> None:
        """Forget the integral (wind) estimate."""
        self._integral = [0.0, 0.0, 0.0]
        self._v_cmd: tuple[float, float, float] | None = None

    def update(self, state: QuadState, position_target: np.ndarray, yaw_target: float,
               velocity_limit: float | None = None,
               velocity_feedforward: np.ndarray | None = None,
               acceleration_feedforward: np.ndarray | None = None) -> np.ndarray:
        """Rotor speeds (4,) rad/s for the next ``control_dt``, saturated to [0, max].

        ``velocity_feedforward`` (3,) m/s is the velocity of a moving ``position_target``
        (a setpoint sliding along a path): without it the vehicle trails such a setpoint by
        speed / position gain (about 2.3 m at 3 m/s) and cuts the path's corners. With it, the
        speed limit is at least ``FEEDFORWARD_LIMIT_MARGIN`` x its speed, so that a vehicle
        behind its setpoint can catch up. A setpoint that stops should slow down smoothly, and
        ``acceleration_feedforward`` (3,) m/s^2, its acceleration, removes the lag of the velocity
        loop (~0.25 m per m/s^2 of deceleration otherwise).
        """
        # Written out in scalars: a 3-vector numpy operation costs more than its arithmetic.
        rotation = state.rotation.tolist()
        velocity = tuple(state.velocity.tolist())
        error, command = self._velocity_command(tuple(state.position.tolist()), velocity,
                                                position_target, velocity_limit,
                                                velocity_feedforward)
        acceleration = self._acceleration(rotation, velocity, error, command,
                                          acceleration_feedforward)
        thrust, tau = self._attitude(rotation, acceleration, yaw_target,
                                     state.angular_velocity.tolist())
        return self._mix(thrust, tau)

    def _velocity_command(self, position: tuple, velocity: tuple, position_target,
                          velocity_limit: float | None, velocity_feedforward
                          ) -> tuple[tuple, tuple]:
        """Position -> velocity: the position error (3,) m and the velocity command (3,) m/s,
        within the envelope and the slew-rate limit (remembered for the next step)."""
        p, g = self.params, self.gains
        px, py, pz = position
        vx, vy, vz = velocity
        tx, ty, tz = (float(c) for c in position_target)
        kp = self._kp_t
        ex, ey, ez = tx - px, ty - py, tz - pz
        cx, cy, cz = kp[0] * ex, kp[1] * ey, kp[2] * ez
        if velocity_feedforward is not None:
            qx, qy, qz = (float(c) for c in velocity_feedforward)
            cx, cy, cz = cx + qx, cy + qy, cz + qz
        limit = p.max_speed_mps if velocity_limit is None else min(velocity_limit,
                                                                   p.max_speed_mps)
        if velocity_feedforward is not None:  # leave room to catch up with the setpoint
            limit = max(limit, FEEDFORWARD_LIMIT_MARGIN * math.sqrt(qx * qx + qy * qy + qz * qz))
        speed = math.sqrt(cx * cx + cy * cy + cz * cz)
        if speed > limit:
            s = limit / speed
            cx, cy, cz = cx * s, cy * s, cz * s
        cz = min(max(cz, -p.max_descent_mps), p.max_ascent_mps)
        # slew-rate limit on the velocity command (smooth starts, no speed overshoot)
        prev = self._v_cmd
        if prev is None:
            prev = (vx, vy, vz)
        dx, dy, dz = cx - prev[0], cy - prev[1], cz - prev[2]
        step = math.sqrt(dx * dx + dy * dy + dz * dz)
        max_step = g.velocity_slew_mps2 * self.control_dt
        if step > max_step:
            s = max_step / step
            cx, cy, cz = prev[0] + dx * s, prev[1] + dy * s, prev[2] + dz * s
        self._v_cmd = (cx, cy, cz)
        return (ex, ey, ez), (cx, cy, cz)

    def _acceleration(self, rotation: list, velocity: tuple, error: tuple, command: tuple,
                      acceleration_feedforward) -> tuple[float, float, float]:
        """Velocity -> acceleration (3,) m/s^2: PI (the integral clamped and learned only
        near the target and slow), feed-forward, drag feed-forward, tilt and vertical
        limits."""
        p, g = self.params, self.gains
        (r00, r01, r02), (r10, r11, r12), (r20, r21, r22) = rotation
        vx, vy, vz = velocity
        ex, ey, ez = error
        cx, cy, cz = command
        kv, ki = self._kv_t, self._ki_t
        evx, evy, evz = cx - vx, cy - vy, cz - vz
        integ = self._integral
        if (ex * ex + ey * ey + ez * ez < g.integral_zone_m**2
                and vx * vx + vy * vy + vz * vz < g.integral_speed_mps**2):
            # conditional integration: the integral learns steady disturbances (wind) while
            # holding a position, and does not wind up while accelerating or braking
            lim, dt = g.integral_limit_mps2, self.control_dt
            integ[0] = min(max(integ[0] + ki[0] * evx * dt, -lim), lim)
            integ[1] = min(max(integ[1] + ki[1] * evy * dt, -lim), lim)
            integ[2] = min(max(integ[2] + ki[2] * evz * dt, -lim), lim)
        ax = kv[0] * evx + integ[0]
        ay = kv[1] * evy + integ[1]
        az = kv[2] * evz + integ[2]
        if acceleration_feedforward is not None:
            qx, qy, qz = (float(c) for c in acceleration_feedforward)
            ax, ay, az = ax + qx, ay + qy, az + qz
        if self.drag_feedforward:  # cancel the drag of the ground-relative velocity
            fx, fy, fz = drag_force_body(p, (r00 * vx + r10 * vy + r20 * vz,
                                             r01 * vx + r11 * vy + r21 * vz,
                                             r02 * vx + r12 * vy + r22 * vz))
            dx, dy, dz = -fx / p.mass_kg, -fy / p.mass_kg, -fz / p.mass_kg
            ax += r00 * dx + r01 * dy + r02 * dz
            ay += r10 * dx + r11 * dy + r12 * dz
            az += r20 * dx + r21 * dy + r22 * dz
        h = math.hypot(ax, ay)
        if h > self._max_h_accel:
            ax, ay = ax * self._max_h_accel / h, ay * self._max_h_accel / h
        az = min(max(az, -0.8 * GRAVITY_MPS2), g.max_vertical_accel_mps2)
        return ax, ay, az

    def _attitude(self, rotation: list, acceleration: tuple, yaw_target: float,
                  angular_velocity: list) -> tuple[float, tuple[float, float, float]]:
        """Acceleration -> collective thrust (N) and body torques (3,) N m: the desired
        attitude of the thrust vector and heading, its error on SO(3), the body-rate command
        and the rate loop with the gyroscopic term."""
        p = self.params
        (r00, r01, r02), (r10, r11, r12), (r20, r21, r22) = rotation
        ax, ay, az = acceleration
        # acceleration -> thrust vector -> desired attitude (Lee, Leok & McClamroch 2010)
        fx, fy, fz = p.mass_kg * ax, p.mass_kg * ay, p.mass_kg * (az + GRAVITY_MPS2)
        fn = math.sqrt(fx * fx + fy * fy + fz * fz)
        z0, z1, z2 = fx / fn, fy / fn, fz / fn
        xc0, xc1 = math.cos(yaw_target), math.sin(yaw_target)
        y0, y1, y2 = -z2 * xc1, z2 * xc0, z0 * xc1 - z1 * xc0  # z_d x x_c
        yn = math.sqrt(y0 * y0 + y1 * y1 + y2 * y2)
        y0, y1, y2 = y0 / yn, y1 / yn, y2 / yn
        x0, x1, x2 = y1 * z2 - y2 * z1, y2 * z0 - y0 * z2, y0 * z1 - y1 * z0  # y_d x z_d
        thrust = max(fx * r02 + fy * r12 + fz * r22, 0.0)
        # attitude error e_R = vee(R_d^T R - R^T R_d) / 2, with m = R_d^T R
        m01 = x0 * r01 + x1 * r11 + x2 * r21
        m02 = x0 * r02 + x1 * r12 + x2 * r22
        m10 = y0 * r00 + y1 * r10 + y2 * r20
        m12 = y0 * r02 + y1 * r12 + y2 * r22
        m20 = z0 * r00 + z1 * r10 + z2 * r20
        m21 = z0 * r01 + z1 * r11 + z2 * r21
        erx, ery, erz = 0.5 * (m21 - m12), 0.5 * (m02 - m20), 0.5 * (m10 - m01)
        # attitude -> body rates -> torques (P on the rate error plus w x J w)
        ka, kr, mr, inertia = self._katt_t, self._krate_t, self._max_rate_t, self._inertia_t
        wx, wy, wz = angular_velocity
        wcx = min(max(-ka[0] * erx, -mr[0]), mr[0])
        wcy = min(max(-ka[1] * ery, -mr[1]), mr[1])
        wcz = min(max(-ka[2] * erz, -mr[2]), mr[2])
        jx, jy, jz = inertia[0] * wx, inertia[1] * wy, inertia[2] * wz
        tau = (inertia[0] * kr[0] * (wcx - wx) + wy * jz - wz * jy,
               inertia[1] * kr[1] * (wcy - wy) + wz * jx - wx * jz,
               inertia[2] * kr[2] * (wcz - wz) + wx * jy - wy * jx)
        return thrust, tau

    def _mix(self, thrust: float, tau) -> np.ndarray:
        """Saturating mixer: roll/pitch torque first, then collective thrust, then yaw torque."""
        a, w2max = self._alloc_inv_t, self._w2_max
        tx, ty, tz = tau
        rp = [row[1] * tx + row[2] * ty for row in a]
        spread = max(rp) - min(rp)
        if spread > w2max:  # even roll/pitch alone do not fit: scale them down
            rp = [v * w2max / spread for v in rp]
        base = [row[0] * thrust + v for row, v in zip(a, rp, strict=True)]
        lo, hi = min(base), max(base)
        if lo < 0.0:  # shift the collective so that the roll/pitch part fits into [0, max^2]
            base = [v - lo for v in base]
        elif hi > w2max:
            base = [v - (hi - w2max) for v in base]
        s = 1.0  # as much yaw torque as fits
        for b, row in zip(base, a, strict=True):
            y = row[3] * tz
            if y > 0.0 and b + y > w2max:
                s = min(s, (w2max - b) / y)
            elif y < 0.0 and b + y < 0.0:
                s = min(s, -b / y)
        s = max(s, 0.0)
        return np.array([math.sqrt(min(max(b + s * row[3] * tz, 0.0), w2max))
                         for b, row in zip(base, a, strict=True)])
