import numpy as np
import pytest

from vpsim.plan.directions import potential_directions, tilt_limited


def rng():
    return np.random.default_rng(0)


def test_single_attractor_pulls_the_view_towards_it():
    d = potential_directions(np.zeros((1, 3)), np.array([[3.0, 4.0, 0.0]]), 10.0, 0.0, rng())
    assert d[0] == pytest.approx([0.6, 0.8, 0.0])


def test_force_falls_off_with_inverse_square_distance():
    attractors = np.array([[1.0, 0.0, 0.0], [0.0, 2.0, 0.0]])
    d = potential_directions(np.zeros((1, 3)), attractors, 10.0, 0.0, rng())
    # forces 1/1^2 along x and 1/2^2 along y
    assert d[0] == pytest.approx(np.array([1.0, 0.25, 0.0]) / np.hypot(1.0, 0.25))


def test_attractors_beyond_the_inclusion_distance_are_ignored():
    attractors = np.array([[1.0, 0.0, 0.0], [0.0, 20.0, 0.0]])
    d = potential_directions(np.zeros((1, 3)), attractors, 5.0, 0.0, rng())
    assert d[0] == pytest.approx([1.0, 0.0, 0.0])


def test_viewpoint_with_nothing_in_range_looks_at_its_nearest_attractor():
    attractors = np.array([[0.0, 0.0, 30.0], [0.0, 0.0, -50.0]])
    d = potential_directions(np.zeros((1, 3)), attractors, 5.0, 0.0, rng())
    assert d[0] == pytest.approx([0.0, 0.0, 1.0])


def test_gaussian_noise_is_seeded_and_unit_length():
    positions = np.random.default_rng(5).normal(size=(500, 3)) * 5
    attractors = np.zeros((1, 3))
    a = potential_directions(positions, attractors, 100.0, 0.2, np.random.default_rng(7))
    b = potential_directions(positions, attractors, 100.0, 0.2, np.random.default_rng(7))
    np.testing.assert_array_equal(a, b)
    np.testing.assert_allclose(np.linalg.norm(a, axis=1), 1.0)
    clean = -positions / np.linalg.norm(positions, axis=1, keepdims=True)
    angle = np.degrees(np.arccos(np.clip(np.sum(a * clean, axis=1), -1, 1)))
    # noise of 0.2 per axis on a unit vector: typical deviation ~ atan(0.2 * sqrt(2)) ~ 16 deg
    assert 8.0 < np.median(angle) < 25.0


def test_tilt_limited_clamps_only_what_the_gimbal_cannot_reach():
    up45 = [np.cos(np.radians(45)), 0.0, np.sin(np.radians(45))]
    directions = np.array([up45, [0.0, 1.0, 0.0], [0.0, 0.0, -1.0], [0.0, 0.0, 1.0],
                           [0.0, 2.0, 0.1]])
    out, clamped = tilt_limited(directions, (-90.0, 25.0))
    assert clamped.tolist() == [True, False, False, True, False]
    pitch = np.degrees(np.arcsin(out[:, 2]))
    np.testing.assert_allclose(pitch[[0, 3]], 25.0)
    np.testing.assert_allclose(out[0, :2] / np.linalg.norm(out[0, :2]), [1.0, 0.0])  # heading
    np.testing.assert_allclose(out[[1, 2]], directions[[1, 2]])
    np.testing.assert_allclose(np.linalg.norm(out, axis=1), 1.0)
