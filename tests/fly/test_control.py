"""The controller, mixer and gimbal kinematics, without PyBullet: a numpy rigid body."""

import math

import numpy as np
import pytest
from step_response import step_metrics

from vpsim.core.camera import look_rotations
from vpsim.fly.control import (
    GRAVITY_MPS2,
    CascadedController,
    QuadParams,
    QuadState,
    allocation_matrix,
    body_position_for_camera,
    camera_position,
    camera_rotation,
    drag_force_body,
    gimbal_angles,
    rot_x,
    rot_y,
    rot_z,
    yaw_for_direction,
    yaw_of,
)

PARAMS = QuadParams()
PHYSICS_HZ, CONTROL_HZ = 240, 48
HOVER_RAD_S = math.sqrt(PARAMS.mass_kg * GRAVITY_MPS2 / (4.0 * PARAMS.kf))  # rotors carry m g


def rotor_wrench(params: QuadParams, rotor_speeds: np.ndarray) -> tuple[float, np.ndarray]:
    """Collective thrust (N, along body z) and body torques (3,) N m of rotor speeds (4,)."""
    u = allocation_matrix(params) @ (np.asarray(rotor_speeds, dtype=float) ** 2)
    return float(u[0]), u[1:]


def _exp_so3(w: np.ndarray, dt: float) -> np.ndarray:
    th = float(np.linalg.norm(w)) * dt
    if th < 1e-12:
        return np.eye(3)
    k = w / np.linalg.norm(w)
    kx = np.array([[0, -k[2], k[1]], [k[2], 0, -k[0]], [-k[1], k[0], 0]])
    return np.eye(3) + math.sin(th) * kx + (1 - math.cos(th)) * kx @ kx


def simulate(start, target, seconds, yaw=0.0, wind=(0.0, 0.0, 0.0), velocity_limit=None,
             start_yaw=0.0, setpoint=None):
    """Rigid body: thrust kf w^2 and rotor torques, body drag on v - wind, gravity; semi-implicit
    Euler at 240 Hz, the controller at 48 Hz with rotor speeds held in between. ``setpoint(t)``,
    if given, returns a moving (target, velocity feed-forward). Returns the positions (N, 3)
    after each step and the final state."""
    state = QuadState(np.array(start, dtype=float), np.zeros(3), rot_z(start_yaw), np.zeros(3))
    ctrl = CascadedController(PARAMS, 1.0 / CONTROL_HZ)
    dt, every = 1.0 / PHYSICS_HZ, PHYSICS_HZ // CONTROL_HZ
    inertia = np.array(PARAMS.inertia_kgm2)
    wind = np.asarray(wind, dtype=float)
    target = np.asarray(target, dtype=float)
    log = []
    speeds = None
    for k in range(int(round(seconds * PHYSICS_HZ))):
        if k % every == 0:
            if setpoint is None:
                speeds = ctrl.update(state, target, yaw, velocity_limit)
            else:
                speeds = ctrl.update(state, *_at(setpoint, k * dt, yaw, velocity_limit))
            assert np.all(speeds >= 0) and np.all(speeds <= PARAMS.max_rotor_rad_s)
        thrust, tau = rotor_wrench(PARAMS, speeds)
        r = state.rotation
        f_body = np.array([0.0, 0.0, thrust]) + drag_force_body(PARAMS,
                                                                r.T @ (state.velocity - wind))
        acc = r @ f_body / PARAMS.mass_kg - np.array([0.0, 0.0, GRAVITY_MPS2])
        w = state.angular_velocity
        state.velocity = state.velocity + acc * dt
        state.position = state.position + state.velocity * dt
        state.angular_velocity = w + (tau - np.cross(w, inertia * w)) / inertia * dt
        state.rotation = r @ _exp_so3(state.angular_velocity, dt)
        log.append(state.position.copy())
    return np.array(log), state


def _at(setpoint, t, yaw, velocity_limit):
    position, *feedforward = setpoint(t)
    return (position, yaw, velocity_limit, *feedforward)


@pytest.mark.parametrize("target", [(5.0, 0.0, 2.0), (0.0, -5.0, 2.0), (0.0, 0.0, 7.0)],
                         ids=["x", "y", "up"])
def test_five_metre_steps_settle_within_8_s_without_overshoot(target):
    start = (0.0, 0.0, 2.0)
    log, state = simulate(start, target, 10.0)
    settle, overshoot = step_metrics(log, start, target, PHYSICS_HZ)
    assert settle <= 8.0
    assert overshoot <= 0.10
    assert np.linalg.norm(state.position - target) < 0.03
    assert abs(yaw_of(state.rotation)) < 1e-3


def test_descent_step_respects_the_descent_limit_and_settles():
    start, target = (0.0, 0.0, 7.0), (0.0, 0.0, 2.0)
    log, _ = simulate(start, target, 10.0)
    settle, overshoot = step_metrics(log, start, target, PHYSICS_HZ)
    assert settle <= 8.0 and overshoot <= 0.10
    vz = np.diff(log[:, 2]) * PHYSICS_HZ
    assert vz.min() > -PARAMS.max_descent_mps - 0.1


def test_hover_holds_within_5_cm():
    start = (1.0, 2.0, 3.0)
    log, state = simulate(start, start, 10.0, start_yaw=0.7, yaw=0.7)
    assert np.abs(log - start).max() < 0.05
    assert abs(yaw_of(state.rotation) - 0.7) < 1e-3


def test_velocity_limit_and_yaw_are_followed():
    start, target = (0.0, 0.0, 2.0), (10.0, 0.0, 4.0)
    log, state = simulate(start, target, 9.0, yaw=2.0, velocity_limit=3.0)
    speed = np.linalg.norm(np.diff(log, axis=0), axis=1) * PHYSICS_HZ
    assert speed.max() < 3.0 * 1.10  # the velocity loop overshoots by ~6 %
    assert np.linalg.norm(state.position - target) < 0.05
    assert abs(yaw_of(state.rotation) - 2.0) < 0.01


def _trapezoid(t, length=15.0, speed=3.0, accel=2.0):
    """Position, velocity, acceleration along x of a setpoint that speeds up, cruises, stops."""
    ta = speed / accel
    da = 0.5 * accel * ta**2
    tc = (length - 2 * da) / speed
    if t < ta:
        return 0.5 * accel * t * t, accel * t, accel
    if t < ta + tc:
        return da + speed * (t - ta), speed, 0.0
    if t < 2 * ta + tc:
        r = 2 * ta + tc - t
        return length - 0.5 * accel * r * r, accel * r, -accel
    return length, 0.0, 0.0


@pytest.mark.parametrize("feedforward", [True, False])
def test_a_moving_setpoint_is_tracked_closely_with_feedforward(feedforward):
    def setpoint(t):
        x, v, a = _trapezoid(t)
        ff = (np.array([v, 0.0, 0.0]), np.array([a, 0.0, 0.0])) if feedforward else ()
        return (np.array([x, 0.0, 2.0]), *ff)

    log, state = simulate((0.0, 0.0, 2.0), None, 9.0, setpoint=setpoint, velocity_limit=3.0)
    times = np.arange(1, log.shape[0] + 1) / PHYSICS_HZ
    lag = np.array([_trapezoid(t)[0] for t in times]) - log[:, 0]
    if feedforward:
        assert np.abs(lag).max() < 0.15
        assert log[:, 0].max() < 15.0 + 0.1
    else:
        assert lag.max() > 1.5  # trails by speed / position gain
    assert np.linalg.norm(state.position - (15.0, 0.0, 2.0)) < 0.03


def test_steady_wind_is_rejected():
    start = (0.0, 0.0, 3.0)
    log, state = simulate(start, start, 12.0, wind=(5.0, 0.0, 0.0))
    assert np.linalg.norm(log - start, axis=1).max() < 0.3
    assert np.linalg.norm(log[-PHYSICS_HZ:] - start, axis=1).max() < 0.03
    tilt = math.degrees(math.acos(state.rotation[2, 2]))
    assert 3.0 < tilt < 10.0  # leans into the wind


def test_mix_round_trips_through_the_allocation_matrix():
    rng = np.random.default_rng(0)
    a = allocation_matrix(PARAMS)
    mix = CascadedController(PARAMS, 1.0 / CONTROL_HZ)._mix
    for _ in range(100):
        thrust = rng.uniform(5.0, 20.0)
        tau = rng.uniform(-1, 1, 3) * (0.2, 0.2, 0.02)
        w = mix(thrust, tau)
        u = a @ w**2
        np.testing.assert_allclose(u, [thrust, *tau], rtol=1e-12, atol=1e-12)
        got_thrust, got_tau = rotor_wrench(PARAMS, w)
        assert got_thrust == pytest.approx(thrust)
        np.testing.assert_allclose(got_tau, tau, atol=1e-12)


def test_rotor_layout_and_spin_directions():
    hover = HOVER_RAD_S
    assert 4 * PARAMS.kf * hover**2 == pytest.approx(PARAMS.mass_kg * GRAVITY_MPS2)
    thrust_to_weight = 4 * PARAMS.kf * PARAMS.max_rotor_rad_s**2 / (PARAMS.mass_kg * GRAVITY_MPS2)
    assert 1.8 < thrust_to_weight < 2.5
    # a positive roll torque (about +x: left side up) needs the left rotors (1: rear left,
    # 2: front left) faster; a positive pitch torque (about +y: nose down) the rear ones
    mix = CascadedController(PARAMS, 1.0 / CONTROL_HZ)._mix
    w = mix(12.0, [0.05, 0.0, 0.0])
    assert w[1] > w[0] and w[2] > w[3]
    w = mix(12.0, [0.0, 0.05, 0.0])
    assert w[1] > w[0] and w[3] > w[2]
    # yaw +z (counter-clockwise): speed up the clockwise rotors 2, 3
    w = mix(12.0, [0.0, 0.0, 0.01])
    assert w[2] > w[0] and w[3] > w[1]
    np.testing.assert_allclose(np.linalg.norm(PARAMS.rotor_positions_m, axis=1), PARAMS.arm_m)


def test_saturating_mixer_stays_within_rotor_limits():
    ctrl = CascadedController(PARAMS, 1.0 / CONTROL_HZ)
    w = ctrl._mix(60.0, (2.0, -2.0, 0.5))  # far beyond what the rotors can give
    assert np.all(w >= 0) and np.all(w <= PARAMS.max_rotor_rad_s)
    thrust, tau = rotor_wrench(PARAMS, w)
    assert tau[0] > 0 and tau[1] < 0  # roll/pitch torque kept in sign
    w = ctrl._mix(0.0, (0.0, 0.0, 0.0))
    np.testing.assert_allclose(w, 0.0)


def _random_case(rng):
    """A direction within the gimbal's reach of a randomly tilted body yawed near it."""
    elevation = rng.uniform(math.radians(-80.0), math.radians(20.0))
    azimuth = rng.uniform(-math.pi, math.pi)
    d = np.array([math.cos(elevation) * math.cos(azimuth),
                  math.cos(elevation) * math.sin(azimuth), math.sin(elevation)])
    body = (rot_z(azimuth + rng.uniform(-0.3, 0.3)) @ rot_y(rng.uniform(-0.12, 0.12))
            @ rot_x(rng.uniform(-0.12, 0.12)))
    return d, body


def test_gimbal_angles_give_the_zero_roll_camera_of_look_rotations():
    rng = np.random.default_rng(7)
    for _ in range(300):
        d, body = _random_case(rng)
        angles = gimbal_angles(body, d, PARAMS)
        assert np.all(angles > np.array(PARAMS.gimbal_lower_rad) + 1e-6)
        assert np.all(angles < np.array(PARAMS.gimbal_upper_rad) - 1e-6)
        r = camera_rotation(body, angles)
        np.testing.assert_allclose(r, look_rotations(d[None])[0], atol=1e-9)


def test_straight_down_with_the_recommended_heading():
    down = np.array([0.0, 0.0, -1.0])
    assert yaw_for_direction(down) == pytest.approx(math.pi / 2)
    for tilt in (0.0, 0.1):
        body = rot_z(yaw_for_direction(down)) @ rot_x(tilt)
        angles = gimbal_angles(body, down, PARAMS)
        np.testing.assert_allclose(camera_rotation(body, angles), look_rotations(down[None])[0],
                                   atol=1e-9)
    d = np.array([1.0, 2.0, -0.5]) / math.sqrt(5.25)
    assert yaw_for_direction(d) == pytest.approx(math.atan2(2.0, 1.0))


def test_directions_beyond_the_limits_are_clipped():
    up60 = np.array([math.cos(math.radians(60)), 0.0, math.sin(math.radians(60))])
    angles = gimbal_angles(np.eye(3), up60, PARAMS)
    np.testing.assert_allclose(angles, [0.0, 0.0, math.radians(30.0)], atol=1e-12)
    axis = camera_rotation(np.eye(3), angles)[2]
    assert math.degrees(math.asin(axis[2])) == pytest.approx(30.0)
    assert abs(axis[1]) < 1e-12  # same azimuth
    # a direction 90 deg off the nose needs more gimbal yaw than there is
    angles = gimbal_angles(np.eye(3), np.array([0.0, 1.0, 0.0]), PARAMS)
    assert angles[0] == pytest.approx(PARAMS.gimbal_upper_rad[0])
    # a body rolled beyond the roll range is compensated only up to the limit
    angles = gimbal_angles(rot_x(math.radians(50.0)), np.array([1.0, 0.0, 0.0]), PARAMS)
    assert angles[1] == pytest.approx(PARAMS.gimbal_lower_rad[1])


def test_body_position_for_camera_inverts_camera_position():
    body, gimbal = rot_z(0.4) @ rot_x(0.1), np.array([0.1, -0.05, -0.7])
    c = np.array([3.0, -1.0, 4.0])
    b = body_position_for_camera(PARAMS, c, body, gimbal)
    np.testing.assert_allclose(camera_position(PARAMS, b, body, gimbal), c, atol=1e-15)


def test_camera_rotation_at_zero_angles_and_camera_position():
    r = camera_rotation(np.eye(3), np.zeros(3))
    # optical z = body forward (+x), image right = body right (-y), image down = -z
    np.testing.assert_allclose(r, [[0, -1, 0], [0, 0, -1], [1, 0, 0]], atol=1e-15)
    c = camera_position(PARAMS, np.array([1.0, 2.0, 3.0]), rot_z(math.pi / 2), np.zeros(3))
    mount, lens = np.array(PARAMS.gimbal_mount_m), np.array(PARAMS.camera_offset_m)
    np.testing.assert_allclose(c, [1.0, 2.0, 3.0] + rot_z(math.pi / 2) @ (mount + lens))
    # pitching down 90 deg puts the lens below the axes
    c = camera_position(PARAMS, np.zeros(3), np.eye(3), np.array([0.0, 0.0, -math.pi / 2]))
    np.testing.assert_allclose(c, mount + [0.0, 0.0, -lens[0]], atol=1e-15)
