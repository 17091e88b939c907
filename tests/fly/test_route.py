"""Route planner: collision-free legs, straight legs, LKH order, open and hollow targets."""

from __future__ import annotations

import json

import cv2
import numpy as np
import pytest
import trimesh

from vpsim.fly.route import Route, plan_route, polyline_time_s, segment_time_s
from vpsim.fly.route_figure import route_figure
from vpsim.scene.airspace import ObstacleMap, takeoff_point

MARGIN = 0.5
MIN_ALT = 0.5


def box_target(size: float = 4.0) -> trimesh.Trimesh:
    box = trimesh.creation.box(extents=(size, size, size))
    box.apply_translation((0.0, 0.0, size / 2.0))
    return box


def dense(leg: np.ndarray, step: float = 0.01) -> np.ndarray:
    """Points every ``step`` metres along a polyline (K, 3), vertices included."""
    out = [leg[:1]]
    for a, b in zip(leg[:-1], leg[1:], strict=True):
        n = max(1, int(np.ceil(np.linalg.norm(b - a) / step)))
        out.append(a + np.linspace(0.0, 1.0, n + 1)[1:, None] * (b - a))
    return np.vstack(out)


def exact_clearance(target: trimesh.Trimesh, points: np.ndarray) -> np.ndarray:
    """Exact distance to the target's surface, 0 inside a watertight target."""
    _, distance, _ = trimesh.proximity.closest_point(target, points)
    if target.is_watertight:
        distance[target.contains(points)] = 0.0
    return distance


def assert_route_consistent(route: Route, viewpoints: np.ndarray, visited: np.ndarray) -> None:
    """Every viewpoint visited once; each sortie from the take-off point through its stops
    and back; lengths and the time model (speed 2 m/s, 3 s per stop) add up."""
    assert sorted(route.order.tolist()) == sorted(visited.tolist())
    sorties = route.sorties()
    assert len(route.legs) == len(route.order) + len(sorties)
    for sortie in sorties:
        assert len(sortie.legs) == len(sortie.order) + 1
        assert np.allclose(sortie.legs[0][0], route.takeoff)
        assert np.allclose(sortie.legs[-1][-1], route.takeoff)
        for k, v in enumerate(sortie.order):
            assert np.allclose(sortie.legs[k][-1], viewpoints[v])
            assert np.allclose(sortie.legs[k + 1][0], viewpoints[v])
        assert sortie.est_time_s == pytest.approx(
            sum(polyline_time_s(leg, 2.0) for leg in sortie.legs) + 3.0 * len(sortie.order))
    total = sum(float(np.linalg.norm(np.diff(leg, axis=0), axis=1).sum()) for leg in route.legs)
    assert route.length_m == pytest.approx(total)
    assert route.est_time_s == pytest.approx(sum(x.est_time_s for x in sorties))


def assert_legs_safe(route: Route, target: trimesh.Trimesh) -> None:
    for leg in route.legs:
        points = dense(leg)
        assert exact_clearance(target, points).min() >= MARGIN
        # only the vertical climb and descent above the take-off point go below min altitude
        low = points[:, 2] < MIN_ALT - 1e-9
        assert np.allclose(points[low, :2], route.takeoff[:2])


@pytest.fixture(scope="module")
def box_scene():
    target = box_target()
    bounds = np.array([[-4.5, -4.5, 0.0], [4.5, 4.5, 5.5]])
    obstacle = ObstacleMap(target, bounds, MARGIN, MIN_ALT, pitch=0.12)
    return target, obstacle


def test_detour_around_box_is_collision_free(box_scene):
    target, obstacle = box_scene
    viewpoints = np.array([[-3.0, 0.0, 2.0], [3.0, 0.0, 2.0], [-3.0, -3.0, 2.5]])
    assert obstacle.is_free(viewpoints).all()
    assert not obstacle.segment_free(viewpoints[0], viewpoints[1])
    takeoff = takeoff_point(target, obstacle, viewpoints)
    assert takeoff[2] == 0.0
    assert exact_clearance(target, takeoff[None])[0] >= MARGIN
    route = plan_route(viewpoints, obstacle, takeoff, cruise_speed_mps=2.0)
    assert_route_consistent(route, viewpoints, np.arange(3))
    assert not all(route.straight)  # the far side is reached by a detour
    assert_legs_safe(route, target)
    for leg, straight in zip(route.legs, route.straight, strict=True):
        inner = leg[1:-1]
        if straight:  # at most the climb / descent vertex besides the ends
            assert len(inner) <= 1
    again = plan_route(viewpoints, obstacle, takeoff, cruise_speed_mps=2.0)
    assert again.order.tolist() == route.order.tolist()
    assert again.length_m == route.length_m
    record = json.loads(json.dumps(route.to_json()))
    assert record["order"] == route.order.tolist()
    assert len(record["leg_lengths_m"]) == len(record["legs"]) == 4
    assert record["leg_straight"] == route.straight
    assert record["unreachable"] == []


def test_direct_detour_leg(box_scene):
    target, obstacle = box_scene
    a, b = np.array([-3.0, 0.5, 2.0]), np.array([3.0, -0.5, 2.2])
    path = obstacle.free_path(a, b)
    assert path is not None and len(path) > 2
    assert np.allclose(path[0], a) and np.allclose(path[-1], b)
    points = dense(path)
    assert exact_clearance(target, points).min() >= MARGIN
    assert points[:, 2].min() >= MIN_ALT
    # shortcut: not much longer than going around the box's side
    assert np.linalg.norm(np.diff(path, axis=0), axis=1).sum() < 11.0


def test_straight_legs_where_clear(box_scene):
    target, obstacle = box_scene
    viewpoints = np.array([[-3.5, -3.5, 1.0], [-3.5, 0.0, 3.0], [-3.5, 3.5, 1.5],
                           [-3.8, 1.0, 4.5]])
    takeoff = takeoff_point(target, obstacle, viewpoints)
    assert takeoff[0] < -2.0  # on the side of the viewpoints
    route = plan_route(viewpoints, obstacle, takeoff, cruise_speed_mps=2.0)
    assert_route_consistent(route, viewpoints, np.arange(4))
    assert all(route.straight)
    for k in range(1, len(route.order)):
        a, b = viewpoints[route.order[k - 1]], viewpoints[route.order[k]]
        assert route.leg_lengths_m[k] == pytest.approx(np.linalg.norm(b - a))
    assert_legs_safe(route, target)


def test_circle_order_is_optimal():
    target = box_target(1.0)
    obstacle = ObstacleMap(target, np.array([[-11, -11, 0], [11, 11, 4]]), 0.5, 0.0,
                           pitch=0.25)
    n = 16
    angle = 2 * np.pi * np.arange(n) / n
    circle = np.column_stack([10 * np.cos(angle), 10 * np.sin(angle), np.full(n, 2.0)])
    shuffle = np.random.default_rng(3).permutation(n)
    viewpoints = circle[shuffle]
    takeoff = np.array([10.5, 0.0, 0.0])
    route = plan_route(viewpoints, obstacle, takeoff, cruise_speed_mps=2.0)
    assert_route_consistent(route, viewpoints, np.arange(n))
    around = shuffle[route.order]  # positions on the circle in visiting order
    steps = np.diff(around) % n
    assert np.all(steps == 1) or np.all(steps == n - 1)
    assert all(route.straight)


def test_open_target():
    box = box_target(3.0)
    top = np.flatnonzero(box.face_normals[:, 2] > 0.9)
    open_box = trimesh.Trimesh(box.vertices, np.delete(box.faces, top, axis=0), process=False)
    assert not open_box.is_watertight
    obstacle = ObstacleMap(open_box, np.array([[-4, -4, 0], [4, 4, 5]]), MARGIN, MIN_ALT,
                           pitch=0.12)
    viewpoints = np.array([[-2.6, 0.0, 1.5], [2.6, 0.3, 1.5]])
    assert obstacle.is_free(viewpoints).all()
    takeoff = takeoff_point(open_box, obstacle, viewpoints)
    route = plan_route(viewpoints, obstacle, takeoff, cruise_speed_mps=2.0)
    assert_route_consistent(route, viewpoints, np.arange(2))
    assert not all(route.straight)
    assert_legs_safe(route, open_box)


def test_enclosed_viewpoint_is_unreachable():
    outer = box_target(4.0)
    inner = box_target(3.0)
    inner.apply_translation((0.0, 0.0, 0.5))
    inner.invert()
    hollow = trimesh.util.concatenate([outer, inner])
    obstacle = ObstacleMap(hollow, np.array([[-4, -4, 0], [4, 4, 5]]), 0.4, 0.3, pitch=0.12)
    viewpoints = np.array([[-3.0, 0.0, 2.0], [0.0, 0.0, 2.0], [3.0, 0.5, 2.5]])
    assert obstacle.is_free(viewpoints).all()  # the cavity is free space
    takeoff = takeoff_point(hollow, obstacle, viewpoints)
    route = plan_route(viewpoints, obstacle, takeoff, cruise_speed_mps=2.0)
    assert route.unreachable.tolist() == [1]
    assert sorted(route.order.tolist()) == [0, 2]
    assert len(route.legs) == 3
    assert route.to_json()["unreachable"] == [1]


def test_not_free_viewpoint_raises(box_scene):
    target, obstacle = box_scene
    viewpoints = np.array([[-3.0, 0.0, 2.0], [0.0, 0.0, 2.0], [-2.2, 0.0, 2.0]])
    assert obstacle.is_free(viewpoints).tolist() == [True, False, False]
    with pytest.raises(ValueError, match="not free"):
        plan_route(viewpoints, obstacle, np.array([-3.0, -3.0, 0.0]), cruise_speed_mps=2.0)


def test_clearance_is_conservative(box_scene):
    target, obstacle = box_scene
    rng = np.random.default_rng(0)
    points = rng.uniform([-4.5, -4.5, 0.0], [4.5, 4.5, 5.5], (3000, 3))
    exact = exact_clearance(target, points)
    voxel = obstacle.clearance(points)
    assert np.all(voxel <= exact + 1e-9)
    near = exact < MARGIN + 3.0 * obstacle.pitch  # the band of tight distances
    assert np.all(exact[near] - voxel[near] <= 2.1 * obstacle.pitch)
    far = np.array([[50.0, 0.0, 2.0]])  # outside the grid: free
    assert obstacle.is_free(far)[0]


def test_route_figure(box_scene, tmp_path):
    from PIL import Image

    target, obstacle = box_scene
    viewpoints = np.array([[-3.0, 0.0, 2.0], [3.0, 0.0, 2.0], [0.0, 3.2, 3.0]])
    directions = -viewpoints / np.linalg.norm(viewpoints, axis=1, keepdims=True)
    takeoff = takeoff_point(target, obstacle, viewpoints)
    route = plan_route(viewpoints, obstacle, takeoff, cruise_speed_mps=2.0)
    path = route_figure(route, target, viewpoints, directions, tmp_path / "route.png")
    assert path == tmp_path / "route.png"
    with Image.open(path) as image:
        pixels = np.asarray(image.convert("RGB"), dtype=np.float64)
    assert pixels.shape[0] > 300 and pixels.shape[1] > 600
    assert pixels.std() > 10.0
    assert not list(tmp_path.glob(".*part"))


def test_the_visiting_order_is_optimal_and_deterministic_for_a_seed() -> None:
    """On 8 random stops LKH (elkai's public API) finds the brute-force optimum whatever the
    seed, and the same seed gives the same tour in a fresh process."""
    import itertools
    import subprocess
    import sys

    from vpsim.fly.route import _solve_tsp

    rng = np.random.default_rng(5)
    points = rng.uniform(0.0, 10.0, (8, 2))
    matrix = np.linalg.norm(points[:, None] - points[None], axis=2)

    def length(tour: list[int]) -> float:
        return float(sum(matrix[a, b] for a, b in zip(tour, tour[1:] + tour[:1], strict=True)))

    best = min(length([0, *rest]) for rest in itertools.permutations(range(1, 8)))
    tours = {seed: _solve_tsp(matrix, seed) for seed in (0, 1, 2)}
    for tour in tours.values():
        assert tour[0] == 0 and sorted(tour) == list(range(8))
        assert length(tour) == pytest.approx(best, abs=0.01)
    assert _solve_tsp(matrix, 1) == tours[1]
    code = ("import numpy as np; from vpsim.fly.route import _solve_tsp; "
            f"print(_solve_tsp(np.array({matrix.tolist()}), 1))")
    fresh = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                           check=True).stdout.strip()
    assert fresh == str(tours[1])


def test_time_model_is_the_trapezoid_profile():
    # 1.5 m/s^2 up to 3 m/s takes 2 s and 3 m: a 30 m segment takes 10 s + 2 s
    assert segment_time_s(30.0, 3.0) == pytest.approx(12.0)
    assert segment_time_s(1.5, 3.0) == pytest.approx(2.0)  # never reaches cruise: 2 sqrt(L/a)
    corner = np.array([[0.0, 0, 0], [30.0, 0, 0], [30.0, 30.0, 0]])  # at rest at the corner
    assert polyline_time_s(corner, 3.0) == pytest.approx(24.0)


def test_sorties_fit_the_battery_and_cover_every_viewpoint(box_scene):
    """A ring of viewpoints round the box, a battery for about a third of it: every sortie
    starts and ends at the take-off point within the budget, each viewpoint is flown once,
    and the split is the best of the LKH order's (no fewer sorties fit)."""
    target, obstacle = box_scene
    n = 12
    angle = 2 * np.pi * np.arange(n) / n
    viewpoints = np.column_stack([3.6 * np.cos(angle), 3.6 * np.sin(angle),
                                  1.0 + 0.2 * np.arange(n)])
    takeoff = takeoff_point(target, obstacle, viewpoints)
    whole = plan_route(viewpoints, obstacle, takeoff, cruise_speed_mps=2.0)
    assert len(whole.sorties()) == 1 and whole.budget_s is None
    assert plan_route(viewpoints, obstacle, takeoff, cruise_speed_mps=2.0,
                      budget_s=whole.est_time_s + 1).sortie_sizes == [n]
    budget = whole.est_time_s / 2.5
    route = plan_route(viewpoints, obstacle, takeoff, cruise_speed_mps=2.0, budget_s=budget)
    assert_route_consistent(route, viewpoints, np.arange(n))
    assert_legs_safe(route, target)
    sorties = route.sorties()
    assert len(sorties) >= 3
    assert all(x.est_time_s <= budget + 1e-6 for x in sorties)
    assert route.est_time_s > whole.est_time_s  # the way out and back is paid per sortie
    record = json.loads(json.dumps(route.to_json()))
    assert record["n_sorties"] == len(sorties) and record["budget_s"] == pytest.approx(budget)
    assert [x["n_viewpoints"] for x in record["sorties"]] == route.sortie_sizes
    assert sum(route.sortie_sizes) == n


def test_a_viewpoint_beyond_one_battery_is_named(box_scene):
    target, obstacle = box_scene
    viewpoints = np.array([[-3.5, -3.5, 1.0], [3.5, 3.5, 4.0]])
    takeoff = takeoff_point(target, obstacle, viewpoints[:1])
    with pytest.raises(ValueError, match="more than one battery"):
        plan_route(viewpoints, obstacle, takeoff, cruise_speed_mps=2.0, budget_s=8.0)


def test_route_figure_colours_sorties(box_scene, tmp_path):
    target, obstacle = box_scene
    viewpoints = np.array([[-3.5, -3.5, 1.0], [-3.5, 3.5, 1.5], [3.5, 3.5, 2.0],
                           [3.5, -3.5, 2.5]])
    takeoff = takeoff_point(target, obstacle, viewpoints)
    whole = plan_route(viewpoints, obstacle, takeoff, cruise_speed_mps=2.0)
    route = plan_route(viewpoints, obstacle, takeoff, cruise_speed_mps=2.0,
                       budget_s=0.7 * whole.est_time_s)
    assert len(route.sorties()) >= 2 and all(whole.straight)

    def orange_pixels(r: Route, name: str) -> int:  # tab10's second colour, BGR
        image = cv2.imread(str(route_figure(r, target, viewpoints,
                                            np.tile([1.0, 0, 0], (4, 1)), tmp_path / name)))
        return int((np.abs(image.astype(int) - [14, 127, 255]).sum(axis=2) < 30).sum())

    one, several = orange_pixels(whole, "whole.png"), orange_pixels(route, "sorties.png")
    assert several > 4 * one  # one sortie, no detour: only the legend's "detour" is orange
