import warnings

import numpy as np
import trimesh

from vpsim.plan import sampling
from vpsim.plan.sampling import (
    feasible,
    points_in_view_cones,
    sample_in_view_cones,
    sample_positions,
    sampling_space,
    winding_numbers,
)


def floating_sphere(radius=1.0, height=10.0):
    mesh = trimesh.creation.icosphere(subdivisions=4, radius=radius)
    mesh.apply_translation([0.0, 0.0, height])
    return mesh


def test_dilation_shell_has_the_fod_thickness_and_euclidean_shape():
    mesh = trimesh.creation.box((2.0, 2.0, 2.0))
    mesh.apply_translation([0, 0, 1.0])
    space = sampling_space(mesh, fod_min_m=0.5, fod_max_m=2.0, min_altitude_m=0.0, pitch=0.1)

    def in_space(point):
        idx = np.floor((np.asarray(point) - space.origin) / space.pitch).astype(int)
        if np.any(idx < 0) or np.any(idx >= space.mask.shape):
            return False
        return bool(space.mask[tuple(idx)])

    # along the x axis from the face at x = 1: inside the shell between 0.5 and 2 m
    for gap, expected in [(0.2, False), (0.8, True), (1.5, True), (2.4, False)]:
        assert in_space([1.0 + gap, 0.0, 1.0]) is expected, gap
    # a Euclidean ball, not a cube: 1.8 m off the corner along x and y is sqrt(2)*1.8 = 2.55
    # m away from the box, outside the shell, though within 2 m along each axis
    assert not in_space([1.0 + 1.8, 1.0 + 1.8, 1.0])
    assert in_space([1.0 + 1.3, 1.0 + 1.3, 1.0])  # 1.84 m away
    assert not in_space([0.0, 0.0, 1.0])  # the solid itself


def test_samples_are_uniform_in_the_exact_shell():
    mesh = floating_sphere()
    rng = np.random.default_rng(0)
    space = sampling_space(mesh, 0.5, 2.0, 0.0)
    points = sample_positions(space, mesh, 4000, rng)
    distance = np.linalg.norm(points - [0, 0, 10.0], axis=1) - 1.0  # exact for a sphere
    assert len(points) == 4000
    assert distance.min() >= 0.5 - 1e-3  # FOD min is checked exactly
    voxel_diagonal = np.sqrt(3) * space.pitch  # FOD max is the voxel dilation's boundary
    assert 2.0 - voxel_diagonal < distance.max() <= 2.0 + voxel_diagonal
    # uniform in volume: the share within 1.25 m of the sphere is the volume ratio
    inner = (2.25**3 - 1.5**3) / (3.0**3 - 1.5**3)
    assert abs(np.mean(distance < 1.25) - inner) < 0.03


def test_minimum_altitude_removes_the_space_below_it():
    mesh = trimesh.creation.box((2.0, 2.0, 2.0))
    mesh.apply_translation([0, 0, 1.0])
    space = sampling_space(mesh, 0.5, 3.0, min_altitude_m=1.5)
    points = sample_positions(space, mesh, 500, np.random.default_rng(1))
    assert points[:, 2].min() >= 1.5


def test_open_mesh_interior_is_not_sampled():
    # an open-topped box (no lid): the inside is still solid for the planner's purposes? No:
    # the winding number of an open box's interior is about 0.5+; samples must stay out of the
    # box's enclosed volume and within the FOD of its walls.
    box = trimesh.creation.box((4.0, 4.0, 4.0))
    box.apply_translation([0, 0, 2.0])
    lidless = box.submesh([np.flatnonzero(box.face_normals[:, 2] < 0.9)], append=True)
    assert not lidless.is_watertight
    space = sampling_space(lidless, 0.3, 1.5, 0.0)
    points = sample_positions(space, lidless, 800, np.random.default_rng(2))
    inside_box = np.all(np.abs(points[:, :2]) < 2.0, axis=1) & (points[:, 2] < 4.0)
    assert not inside_box.any()


def test_winding_number_inside_and_outside():
    mesh = floating_sphere()
    w = winding_numbers(mesh, np.array([[0, 0, 10.0], [0, 0, 12.0], [5, 5, 5.0]]))
    np.testing.assert_allclose(w, [1.0, 0.0, 0.0], atol=1e-6)


def test_view_cone_points_lie_in_the_cone_and_fill_it_by_volume():
    centroids = np.repeat([[0.0, 0.0, 5.0]], 20000, axis=0)
    normals = np.repeat([[0.0, 0.6, 0.8]], 20000, axis=0)
    points = points_in_view_cones(centroids, normals, 0.5, 2.0, np.radians(30),
                                  np.random.default_rng(4))
    rel = points - centroids
    d = np.linalg.norm(rel, axis=1)
    assert np.all(rel @ normals[0] >= np.cos(np.radians(30)) * d - 1e-9)
    assert d.min() >= 0.5 - 1e-9 and d.max() <= 2.0 + 1e-9
    # uniform in volume: the share nearer than 1.25 m is (1.25^3 - 0.5^3) / (2^3 - 0.5^3)
    assert abs(np.mean(d < 1.25) - (1.25**3 - 0.5**3) / (2.0**3 - 0.5**3)) < 0.02


def test_cone_sampling_gives_each_patch_its_share_even_a_hard_one():
    box = trimesh.creation.box((2.0, 2.0, 2.0))
    box.apply_translation([0, 0, 1.0])
    space = sampling_space(box, 0.3, 3.0, 0.0)
    # an easy patch (top face) and a hard one: an underside 0.6 m above the ground, whose
    # 60 degree cone lies mostly below the ground (a few per cent of it is feasible)
    centroids = np.array([[0.0, 0.0, 2.0], [1.6, 0.0, 0.6]])
    normals = np.array([[0.0, 0.0, 1.0], [0.0, 0.0, -1.0]])
    rng = np.random.default_rng(0)
    points = sample_in_view_cones(space, box, centroids, normals, np.radians(60), 40, rng)
    assert len(points) == 40
    rel = points - centroids[1]
    in_hard_cone = -rel[:, 2] >= np.cos(np.radians(60)) * np.linalg.norm(rel, axis=1)
    assert in_hard_cone.sum() == 20  # half of them serve the hard patch
    assert np.all(points[:, 2] > 0)


def test_a_closed_shell_with_a_small_hole_has_no_space_inside_and_tests_few_positions(
        monkeypatch):
    # a 6 m sphere missing a few faces: open, so the voxel fill leaks inside through the
    # hole; the inside piece (farther than FOD min from the shell) is judged and dropped
    sphere = trimesh.creation.icosphere(subdivisions=4, radius=3.0)
    sphere.apply_translation([0, 0, 4.0])
    holed = sphere.submesh([np.flatnonzero(sphere.face_normals[:, 2] < 0.995)], append=True)
    assert not holed.is_watertight
    space = sampling_space(holed, 0.5, 2.0, 0.0)
    centres = sampling.voxel_centres(space.voxels, space.origin, space.pitch)
    assert np.all(np.linalg.norm(centres - [0, 0, 4.0], axis=1) > 3.0)
    assert space.ambiguous is None
    tested = []
    original = sampling.winding_numbers
    monkeypatch.setattr(sampling, "winding_numbers",
                        lambda mesh, points: tested.append(len(points)) or original(mesh, points))
    points = sample_positions(space, holed, 1000, np.random.default_rng(3))
    assert len(points) == 1000 and sum(tested) < 500  # only positions near FOD min


def test_non_finite_positions_and_degenerate_patches_are_infeasible_without_warnings():
    box = trimesh.creation.box((2.0, 2.0, 2.0))
    box.apply_translation([0, 0, 1.0])
    space = sampling_space(box, 0.3, 3.0, 0.0)
    points = np.array([[np.nan, 0.0, 1.0], [np.inf, 0.0, 1.0], [0.0, 0.0, 3.0]])
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        assert feasible(box, points, 0.3, 3.0, 0.0, space).tolist() == [False, False, True]
        # a zero-area patch (zero normal) and a NaN one get no cone and no candidates
        centroids = np.array([[0.0, 0.0, 2.0], [1.0, 0.0, 1.0], [0.0, 1.0, 1.0]])
        normals = np.array([[0.0, 0.0, 1.0], [0.0, 0.0, 0.0], [np.nan, 0.0, 0.0]])
        got = sample_in_view_cones(space, box, centroids, normals, np.radians(60), 30,
                                   np.random.default_rng(0))
    assert len(got) == 30 and np.isfinite(got).all()
    assert np.all(got[:, 2] >= 2.0 + 0.3 * np.cos(np.radians(60)) - 1e-9)
