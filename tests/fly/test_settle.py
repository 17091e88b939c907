"""The settle tolerance: what shifts the image by settle_pixels at the target's distance, with
the absolute floor for small targets."""

import numpy as np
import pytest

from vpsim.core.settings import FlySettings
from vpsim.fly.session import settle_tolerance, target_distance


def test_the_tolerance_at_2_m_is_the_floor_and_at_100_m_scales_with_distance():
    s = FlySettings()
    assert settle_tolerance(2.0, 2500.0, s) == pytest.approx((0.03, 0.05))  # the statue
    assert settle_tolerance(5.0, 2500.0, s) == pytest.approx((0.03, 0.05))  # its FOD max
    position, speed = settle_tolerance(100.0, 2500.0, s)
    assert position == pytest.approx(15.0 * 100.0 / 2500.0)  # 0.6 m: 15 px of image shift
    assert speed == pytest.approx(0.05 * 0.6 / 0.03)
    assert settle_tolerance(100.0, 2500.0, FlySettings(settle_pixels=0.0)) == pytest.approx(
        (0.03, 0.05))
    assert settle_tolerance(np.inf, 2500.0, s) == (0.03, 0.05)


def test_the_target_distance_is_to_the_nearest_centroid_in_front():
    centroids = np.array([[0.0, 0.0, 0.0], [0.0, 0.0, 3.0], [0.0, 0.0, 20.0]])
    here, forward = np.array([0.0, 0.0, 5.0]), np.array([0.0, 0.0, 1.0])
    assert target_distance(here, forward, centroids) == pytest.approx(15.0)
    assert target_distance(here, -forward, centroids) == pytest.approx(2.0)
    assert target_distance(here, np.array([1.0, 0.0, 0.0]), centroids) == np.inf
