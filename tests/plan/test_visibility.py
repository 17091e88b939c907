"""Each visibility condition with a scene built to pass or fail it."""

import numpy as np
import pytest

from vpsim.core.camera import Intrinsics
from vpsim.core.raycast import RayCaster
from vpsim.plan.visibility import Constraints, Occluder, PatchArrays, visibility_matrix

K = Intrinsics(640, 480, 500.0, 500.0, 319.5, 239.5)
LIMITS = Constraints(fod_min_m=1.0, fod_max_m=10.0, max_incidence_rad=np.radians(80))

# one patch in the plane x = 0 facing +X, centroid at (0, 0, 5)
PATCH = np.array([[[0.0, -0.3, 4.8], [0.0, 0.3, 4.8], [0.0, 0.0, 5.4]]])
PATCH = PATCH[:, [0, 2, 1]] if np.cross(PATCH[0, 1] - PATCH[0, 0],
                                        PATCH[0, 2] - PATCH[0, 0])[0] < 0 else PATCH


def visible(position, direction=None, occluders=(), limits=LIMITS, patch=PATCH, k=K):
    patches = PatchArrays.from_corners(patch)
    position = np.asarray(position, float)
    if direction is None:
        direction = patches.centroids[0] - position
    direction = np.asarray(direction, float) / np.linalg.norm(direction)
    triangles = np.concatenate([patch, *[np.asarray(o, float) for o in occluders]])
    matrix = visibility_matrix(position[None], direction[None], patches, k, limits,
                               Occluder(RayCaster(triangles, threads=1), 1e-6))
    return bool(matrix[0, 0])


def square(x, y0, y1, z0, z1):
    """Two triangles of the square x = const spanning [y0, y1] x [z0, z1]."""
    a, b, c, d = [x, y0, z0], [x, y1, z0], [x, y1, z1], [x, y0, z1]
    return [[a, b, c], [a, c, d]]


def test_patch_normal_faces_plus_x():
    assert PatchArrays.from_corners(PATCH).normals[0] == pytest.approx([1, 0, 0])


def test_plain_view_passes():
    assert visible([5.0, 0.0, 5.0])


@pytest.mark.parametrize("distance, expected", [(0.5, False), (1.0, True), (9.9, True),
                                                (10.5, False)])
def test_field_of_depth(distance, expected):
    k = Intrinsics(640, 480, 50.0, 50.0, 319.5, 239.5)  # wide lens: the patch fits when close
    assert visible([distance, 0.0, 5.0], k=k) is expected


@pytest.mark.parametrize("angle_deg, expected", [(0, True), (60, True), (79, True), (81, False),
                                                 (95, False), (180, False)])
def test_viewing_angle(angle_deg, expected):
    a = np.radians(angle_deg)
    position = [0.0, 0.0, 5.0] + 4.0 * np.array([np.cos(a), np.sin(a), 0.0])
    assert visible(position) is expected


def test_field_of_view_needs_all_three_corners_in_the_image():
    position = np.array([5.0, 0.0, 5.0])
    # look to the side so the patch's centroid is near the image's right edge
    yaw_to_edge = np.arctan2(319.5, 500.0)  # centroid exactly at the right edge u = 639
    for yaw, expected in [(0.0, True), (yaw_to_edge * 0.8, True), (yaw_to_edge * 0.98, False),
                          (np.radians(90), False)]:
        # rotate the direction -X about Z by +yaw: the patch moves towards the image's right
        direction = [-np.cos(yaw), np.sin(yaw), 0.0]
        assert visible(position, direction) is expected, yaw
    # the centroid is inside at 0.98 of the edge angle, so only a corner test rejects it
    u = 319.5 + 500.0 * np.tan(yaw_to_edge * 0.98)
    assert u < 639.5


def test_camera_looking_away_sees_nothing():
    assert not visible([5.0, 0.0, 5.0], direction=[1.0, 0.0, 0.0])


def test_occluder_between_camera_and_patch_blocks_it():
    wall = square(2.5, -1.0, 1.0, 4.0, 6.0)
    assert not visible([5.0, 0.0, 5.0], occluders=[wall])
    beside = square(2.5, 2.0, 4.0, 4.0, 6.0)
    assert visible([5.0, 0.0, 5.0], occluders=[beside])
    behind_camera = square(7.0, -1.0, 1.0, 4.0, 6.0)
    assert visible([5.0, 0.0, 5.0], occluders=[behind_camera])


def test_occlusion_is_tested_at_the_centroid():
    centroid = PatchArrays.from_corners(PATCH).centroids[0]
    # a small plate over the centroid's line of sight only: blocks
    plate = square(2.5, -0.05, 0.05, centroid[2] - 0.05, centroid[2] + 0.05)
    assert not visible([5.0, 0.0, 5.0], occluders=[plate])
    # a plate over one corner's line of sight, clear of the centroid's: does not block
    corner_plate = square(2.5, -0.2, -0.1, 4.8, 4.95)
    assert visible([5.0, 0.0, 5.0], occluders=[corner_plate])


def test_matrix_over_many_viewpoints_and_patches_is_consistent_with_single_tests():
    rng = np.random.default_rng(1)
    patches = np.concatenate([PATCH + [0.0, y, 0.0] for y in (-2.0, 0.0, 2.0)])
    positions = np.column_stack([rng.uniform(-3, 8, 40), rng.uniform(-4, 4, 40),
                                 rng.uniform(3, 7, 40)])
    directions = [0.0, 0.0, 5.0] - positions
    arrays = PatchArrays.from_corners(patches)
    directions /= np.linalg.norm(directions, axis=1, keepdims=True)
    matrix = visibility_matrix(positions, directions, arrays, K, LIMITS,
                               Occluder(RayCaster(patches), 1e-6), pairs_per_chunk=7).toarray()
    for i in range(len(positions)):
        for j in range(3):
            single = visible(positions[i], directions[i], patch=patches[j:j + 1],
                             occluders=[np.delete(patches, j, axis=0)])
            assert matrix[i, j] == single
    assert matrix.any() and not matrix.all()
