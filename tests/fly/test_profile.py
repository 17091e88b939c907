"""The setpoint's speed profile along a leg (vpsim.fly.session.PathProfile): at rest at every
corner when stopping, passing chosen vertices at the cruise speed when flying through."""

import numpy as np
import pytest

from vpsim.fly.route import polyline_time_s
from vpsim.fly.session import PathProfile

SQUARE = np.array([[0.0, 0, 0], [30.0, 0, 0], [30.0, 30.0, 0], [0.0, 30.0, 0]])


def test_stopping_at_every_corner_matches_the_route_time_model():
    profile = PathProfile(SQUARE, 3.0, 1.5)
    assert profile.duration_s == pytest.approx(polyline_time_s(SQUARE, 3.0, 1.5)) == 36.0
    _, v, _ = profile.at(12.0)  # the first corner: at rest
    assert np.linalg.norm(v) == pytest.approx(0.0, abs=1e-9)
    position, v, _ = profile.at(6.0)  # cruising along the first side
    assert np.linalg.norm(v) == pytest.approx(3.0) and position[1] == 0.0


def test_flying_through_passes_the_marked_vertices_at_the_cruise_speed():
    through = np.array([False, True, True, False])
    profile = PathProfile(SQUARE, 3.0, 1.5, through)
    assert profile.duration_s == pytest.approx(90.0 / 3.0 + 2.0)  # one run of 90 m
    corner_t = 1.0 + 30.0 / 3.0  # 3 m of ramp take 2 s, then 27 m at 3 m/s: 11 s
    position, v, _ = profile.at(corner_t)
    np.testing.assert_allclose(position, [30.0, 0.0, 0.0], atol=1e-9)
    assert np.linalg.norm(v) == pytest.approx(3.0)
    position, v, _ = profile.at(corner_t + 1.0)  # past the corner: on the next side
    np.testing.assert_allclose(position, [30.0, 3.0, 0.0], atol=1e-9)
    np.testing.assert_allclose(v, [0.0, 3.0, 0.0], atol=1e-9)
    assert profile.arc_at(corner_t) == pytest.approx(30.0)
    end, v, _ = profile.at(profile.duration_s + 1.0)
    np.testing.assert_allclose(end, SQUARE[-1]) and np.testing.assert_allclose(v, 0.0)
