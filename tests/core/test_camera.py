import numpy as np
import pytest
from pinhole import project

from vpsim.core.camera import Intrinsics, look_rotations, poses
from vpsim.core.settings import CameraSettings


def test_intrinsics_from_35mm_equivalent_focal_length():
    k = Intrinsics.from_settings(CameraSettings(width=3000, height=2000, focal_35mm=30.0))
    assert k.fx == pytest.approx(2500.0) and k.fy == pytest.approx(2500.0)
    assert (k.cx, k.cy) == (1499.5, 999.5)  # image centre, OpenCV pixel-centre convention


def test_explicit_intrinsics_win_over_focal_length():
    cam = CameraSettings(width=4000, height=3000, focal_35mm=None, fx=2337.76, fy=2346.33,
                         cx=1991.83, cy=1466.06)
    k = Intrinsics.from_settings(cam)
    np.testing.assert_allclose(k.matrix, [[2337.76, 0, 1991.83], [0, 2346.33, 1466.06],
                                          [0, 0, 1]])


def test_projection_matches_hand_computed_values():
    # camera at (0, 0, 1) looking along +X: image right is world -Y, image up is world +Z
    rotations, translations = poses(np.array([[0.0, 0.0, 1.0]]), np.array([[1.0, 0.0, 0.0]]))
    k = Intrinsics(640, 480, 500.0, 400.0, 319.5, 239.5)
    points = np.array([[2.0, 0.0, 1.0], [2.0, -1.0, 1.0], [4.0, 0.0, 2.0], [-1.0, 0.0, 1.0]])
    uv, depth = project(points, rotations, translations, k)
    np.testing.assert_allclose(depth[0], [2.0, 2.0, 4.0, -1.0])
    np.testing.assert_allclose(uv[0, 0], [319.5, 239.5])
    np.testing.assert_allclose(uv[0, 1], [319.5 + 500.0 * 0.5, 239.5])
    np.testing.assert_allclose(uv[0, 2], [319.5, 239.5 - 400.0 * 0.25])
    assert depth[0, 3] < 0  # behind the camera


def test_zero_roll_rotations_are_proper_and_keep_image_up_towards_world_up():
    rng = np.random.default_rng(3)
    d = rng.normal(size=(200, 3))
    d /= np.linalg.norm(d, axis=1, keepdims=True)
    r = look_rotations(d)
    np.testing.assert_allclose(np.einsum("mij,mkj->mik", r, r), np.broadcast_to(np.eye(3),
                                                                               r.shape), atol=1e-12)
    np.testing.assert_allclose(np.linalg.det(r), 1.0)
    np.testing.assert_allclose(r[:, 2], d, atol=1e-12)  # optical axis = direction
    assert np.allclose(r[:, 0, 2], 0.0, atol=1e-12)  # image x axis is horizontal: no roll
    assert np.all(-r[:, 1, 2] >= -1e-12)  # image up (-y) points upwards
    # no other horizontal-x frame has its up closer to +Z: up_z == sqrt(1 - d_z^2)
    np.testing.assert_allclose(-r[:, 1, 2], np.sqrt(1 - d[:, 2] ** 2), atol=1e-9)


def test_straight_down_is_well_defined():
    r = look_rotations(np.array([[0.0, 0.0, -1.0]]))
    np.testing.assert_allclose(np.linalg.det(r), 1.0)
    np.testing.assert_allclose(r[0, 2], [0, 0, -1])
