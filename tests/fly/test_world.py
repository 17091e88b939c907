"""The PyBullet world: the controller flies the simulated drone; the camera pose is consistent."""

import math
import time

import numpy as np
import pybullet as p
import pytest
from step_response import step_metrics

from vpsim.fly.control import (
    GRAVITY_MPS2,
    CascadedController,
    QuadParams,
    camera_position,
    camera_rotation,
    gimbal_angles,
    yaw_for_direction,
)
from vpsim.fly.sim.vehicle import write_urdf
from vpsim.fly.sim.world import SimWorld

PARAMS = QuadParams()
HOVER_RAD_S = math.sqrt(PARAMS.mass_kg * GRAVITY_MPS2 / (4.0 * PARAMS.kf))  # rotors carry m g
PHYSICS_HZ, CONTROL_HZ = 240, 48


def fly(world, target, seconds, yaw=0.0, wind=(0.0, 0.0, 0.0), direction=None,
        velocity_limit=None):
    """Control at 48 Hz, physics at 240 Hz; the gimbal aims along ``direction`` if given.
    Returns the positions (N, 3) after each physics step."""
    ctrl = CascadedController(PARAMS, 1.0 / CONTROL_HZ)
    every = PHYSICS_HZ // CONTROL_HZ
    wind = np.asarray(wind, dtype=float)
    target = np.asarray(target, dtype=float)
    speeds, gimbal = None, np.zeros(3)
    log = np.empty((int(round(seconds * PHYSICS_HZ)), 3))
    for k in range(log.shape[0]):
        if k % every == 0:
            state = world.state()
            speeds = ctrl.update(state, target, yaw, velocity_limit)
            if direction is not None:
                gimbal = gimbal_angles(state.rotation, direction, PARAMS)
        world.step(speeds, gimbal, wind)
        log[k] = p.getBasePositionAndOrientation(world.body_id, physicsClientId=world.client)[0]
    return log


@pytest.fixture
def world():
    w = SimWorld(PARAMS, PHYSICS_HZ, start_position=(0.0, 0.0, 2.0))
    yield w
    w.close()


@pytest.mark.parametrize("target", [(5.0, 0.0, 2.0), (0.0, 0.0, 7.0)], ids=["x", "up"])
def test_five_metre_steps_in_pybullet(world, target):
    log = fly(world, target, 9.0)
    settle, overshoot = step_metrics(log, (0.0, 0.0, 2.0), target, PHYSICS_HZ)
    assert settle <= 8.0
    assert overshoot <= 0.10
    assert np.linalg.norm(log[-1] - target) < 0.03


def test_hover_holds_within_5_cm_for_10_s(world):
    log = fly(world, (0.0, 0.0, 2.0), 10.0)
    assert np.abs(log - (0.0, 0.0, 2.0)).max() < 0.05
    assert abs(world.time_s - 10.0) < 1e-9


def test_takes_off_from_the_ground():
    with SimWorld(PARAMS, PHYSICS_HZ, start_position=(0.0, 0.0, 0.5)) as w:
        for _ in range(PHYSICS_HZ):  # rotors off: it falls and rests on its landing gear
            w.step(np.zeros(4), np.zeros(3), np.zeros(3))
        assert w.state().position[2] == pytest.approx(0.12, abs=0.01)
        log = fly(w, (0.0, 0.0, 3.0), 6.0)
        assert np.linalg.norm(log[-1] - (0.0, 0.0, 3.0)) < 0.05


def test_camera_pose_agrees_with_the_kinematics_in_flight(world):
    ctrl = CascadedController(PARAMS, 1.0 / CONTROL_HZ)
    rng = np.random.default_rng(1)
    speeds = None
    worst_angle, worst_pos = 0.0, 0.0
    for k in range(3 * PHYSICS_HZ):
        if k % 5 == 0:
            speeds = ctrl.update(world.state(), (4.0, 3.0, 3.0), 0.5)
        gimbal = rng.uniform(PARAMS.gimbal_lower_rad, PARAMS.gimbal_upper_rad) if k % 60 == 0 \
            else world.gimbal_target
        world.step(speeds, gimbal, np.zeros(3))
        if k % 20 == 7:  # moving body, moving gimbal
            state, g = world.state(), world.gimbal()
            r, t = world.camera_pose()
            r_ref = camera_rotation(state.rotation, g)
            c_ref = camera_position(PARAMS, state.position, state.rotation, g)
            cos = (np.trace(r @ r_ref.T) - 1.0) / 2.0
            worst_angle = max(worst_angle, math.degrees(math.acos(min(1.0, cos))))
            worst_pos = max(worst_pos, float(np.linalg.norm(-r.T @ t - c_ref)))
    assert worst_angle < 0.05
    assert worst_pos < 1e-3


def test_gimbal_aims_the_camera_within_0_2_deg(world):
    for direction in ([1.0, 0.3, -0.4], [0.0, 0.0, -1.0], [-0.5, -1.0, 0.2]):
        d = np.asarray(direction) / np.linalg.norm(direction)
        yaw = yaw_for_direction(d)
        log = fly(world, (0.0, 0.0, 2.0), 4.0, yaw=yaw, direction=d)
        assert np.linalg.norm(log[-1] - (0.0, 0.0, 2.0)) < 0.05
        r, _ = world.camera_pose()
        err = math.degrees(math.acos(min(1.0, float(r[2] @ d))))
        assert err < 0.2
        assert abs(r[0, 2]) < math.sin(math.radians(0.2))  # no roll: image x horizontal


def test_gimbal_settles_in_about_0_2_s(world):
    target = np.radians([5.0, -3.0, -10.0])
    hover = np.full(4, HOVER_RAD_S)
    errors = []
    for _ in range(PHYSICS_HZ // 2):
        world.step(hover, target, np.zeros(3))
        errors.append(np.degrees(np.abs(world.gimbal() - target)).max())
    assert errors[int(0.3 * PHYSICS_HZ)] < 0.2
    assert errors[int(0.05 * PHYSICS_HZ)] > 1.0  # it takes time: it is not a teleport


def test_wind_tilts_the_drone_but_it_holds_position(world):
    log = fly(world, (0.0, 0.0, 2.0), 10.0, wind=(0.0, 5.0, 0.0))
    assert np.linalg.norm(log - (0.0, 0.0, 2.0), axis=1).max() < 0.3
    rot = world.state().rotation
    tilt = math.degrees(math.acos(rot[2, 2]))
    assert tilt > 3.0
    assert rot[1, 2] < 0.0  # leans into the wind: the wind blows towards +Y, so the thrust
    #                         (body z) has a negative y part


def test_the_renderer_sees_neither_drone_nor_ground(world):
    view = p.computeViewMatrix([1.5, -1.5, 2.5], [0.0, 0.0, 2.0], [0.0, 0.0, 1.0])
    proj = p.computeProjectionMatrixFOV(60.0, 1.0, 0.05, 50.0)
    *_, seg = p.getCameraImage(64, 64, view, proj, renderer=p.ER_TINY_RENDERER,
                               physicsClientId=world.client)
    assert np.all(np.asarray(seg) == -1)
    # but the drone is there to collide with
    assert p.getAABB(world.body_id, -1, physicsClientId=world.client)[0][2] < 2.0


def test_deterministic(world):
    log1 = fly(world, (2.0, 1.0, 3.0), 2.0)
    with SimWorld(PARAMS, PHYSICS_HZ, start_position=(0.0, 0.0, 2.0)) as other:
        log2 = fly(other, (2.0, 1.0, 3.0), 2.0)
    np.testing.assert_array_equal(log1, log2)


def test_faster_than_20x_real_time(world):
    start = time.perf_counter()
    fly(world, (10.0, 0.0, 2.0), 5.0, direction=np.array([1.0, 0.0, -0.3]), velocity_limit=3.0)
    assert 5.0 / (time.perf_counter() - start) > 20.0


def test_urdf_chain(tmp_path):
    path = write_urdf(PARAMS, tmp_path / "q.urdf")
    cid = p.connect(p.DIRECT)
    try:
        body = p.loadURDF(str(path), physicsClientId=cid)
        names = [p.getJointInfo(body, j, physicsClientId=cid)[1].decode() for j in range(4)]
        assert names == ["gimbal_yaw", "gimbal_roll", "gimbal_pitch", "camera_joint"]
        lo = [p.getJointInfo(body, j, physicsClientId=cid)[8] for j in range(3)]
        np.testing.assert_allclose(lo, PARAMS.gimbal_lower_rad)
        mass = sum(p.getDynamicsInfo(body, link, physicsClientId=cid)[0] for link in range(-1, 4))
        assert mass == pytest.approx(PARAMS.mass_kg)
    finally:
        p.disconnect(physicsClientId=cid)


def test_camera_twist_is_the_camera_motion_in_its_own_frame(world):
    """The camera's velocity and angular velocity (its optical frame) agree with the finite
    differences of its pose in flight."""
    ctrl = CascadedController(PARAMS, 1.0 / CONTROL_HZ)
    speeds = None
    for k in range(PHYSICS_HZ):  # a second of accelerating towards a far target, turning
        if k % 5 == 0:
            speeds = ctrl.update(world.state(), (20.0, 5.0, 4.0), 0.8)
        world.step(speeds, np.zeros(3), np.zeros(3))
    r0, t0 = world.camera_pose()
    velocity, angular = world.camera_twist()
    world.step(speeds, np.zeros(3), np.zeros(3))
    r1, t1 = world.camera_pose()
    dt = 1.0 / PHYSICS_HZ
    moved = ((-r1.T @ t1) - (-r0.T @ t0)) / dt  # world frame
    np.testing.assert_allclose(velocity, r0 @ moved, atol=0.02 * np.linalg.norm(moved) + 1e-3)
    delta = r1 @ r0.T  # rotation over the step, in the camera frame: R1 = delta R0
    turned = np.array([delta[2, 1] - delta[1, 2], delta[0, 2] - delta[2, 0],
                       delta[1, 0] - delta[0, 1]]) / (2 * dt)
    assert np.linalg.norm(moved) > 0.5 and np.linalg.norm(turned) > 0.05
    np.testing.assert_allclose(-angular, turned, atol=0.05 * np.linalg.norm(turned) + 1e-3)
