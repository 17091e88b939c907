"""Every planned viewpoint is flyable: a building with an overhang and a roofed courtyard that
only a slot narrower than twice the safety margin opens; the planner drops the courtyard's
candidates (unreachable from the take-off point), pushes candidates inside the margin out, and
the flight's tour skips and misses none."""

from __future__ import annotations

import numpy as np
import pytest
import trimesh

from vpsim.cli import main
from vpsim.core.errors import InputError
from vpsim.core.records import PlanRecord
from vpsim.core.settings import CameraSettings, FlySettings, PlanSettings, SceneSettings
from vpsim.fly.control import QuadParams
from vpsim.fly.tour import airspace, flight_limits, load_plan, plan_tour
from vpsim.plan.flyable import FlightSpace
from vpsim.plan.stage import run_plan
from vpsim.scene.stage import build_scene, load_scene

# the courtyard (a room under the roof); the slot into it is 1 m wide, and the plan keeps a
# safety margin of 0.6 m: no flight passes it (a narrower slot would hide the courtyard's
# faces from the scene stage: no patches to cover there, nothing to test)
COURT_LO, COURT_HI = (1.5, 1.5, 0.0), (4.5, 4.5, 2.5)
CAMERA = CameraSettings(width=600, height=400, focal_35mm=24.0)
MARGIN = 0.6
FAST = {"fod_min_m": 0.5, "safety_margin_m": MARGIN, "fod_max_m": 3.0, "gamma": 1,
        "candidates_per_iteration": 300, "iterations": 2, "improve_rounds": 10,
        "view_graph_min_shared": None}


def box(lo: tuple, hi: tuple) -> trimesh.Trimesh:
    return trimesh.creation.box(bounds=np.array([lo, hi], dtype=float))


def courtyard_building() -> trimesh.Trimesh:
    """A 6 x 6 x 3 m block with a 2 m cantilever at 2-3 m height, around a roofed courtyard
    (``COURT_LO`` to ``COURT_HI``) that a 1 m wide, 2 m high slot opens to the south: one
    closed surface (manifold booleans)."""
    block = trimesh.boolean.union([box((0, 0, 0), (6, 6, 3)), box((6, 2, 2), (8, 4, 3))],
                                  engine="manifold")
    return trimesh.boolean.difference([block, box(COURT_LO, COURT_HI),
                                       box((2.5, -1, 0), (3.5, 2, 2))], engine="manifold")


def in_courtyard(points: np.ndarray, pad: float = 0.0) -> np.ndarray:
    """(K,) bool: ``points`` (K, 3) m inside the courtyard grown by ``pad`` m."""
    lo, hi = np.asarray(COURT_LO) - pad, np.asarray(COURT_HI) + pad
    return np.all((points > lo) & (points < hi), axis=1)


@pytest.fixture(scope="module")
def scene_dir(tmp_path_factory):
    root = tmp_path_factory.mktemp("courtyard")
    mesh_path = root / "building.ply"
    courtyard_building().export(mesh_path)
    build_scene(mesh_path, root / "scene", SceneSettings(patches=300, texture_size=64,
                                                         keep_position=True))
    return root / "scene"


@pytest.fixture(scope="module")
def sampling_plan(scene_dir, tmp_path_factory):
    return run_plan(scene_dir, tmp_path_factory.mktemp("plan"), CAMERA, PlanSettings(**FAST))


def test_no_courtyard_viewpoint_is_planned(sampling_plan, scene_dir):
    scene = load_scene(scene_dir)
    assert in_courtyard(scene.patch_centroids, pad=0.01).sum() > 20  # patches to cover
    record = PlanRecord.read(sampling_plan)
    positions = np.array([v.position for v in record.viewpoints])
    assert len(positions) and not in_courtyard(positions).any()
    flyability = record.details["flyability"]
    assert flyability["dropped"]["unreachable"] > 0  # the courtyard had candidates
    assert flyability["safety_margin_m"] == record.constraints["safety_margin_m"] == MARGIN
    assert any("not reachable from the take-off point" in w for w in record.warnings)
    assert flyability["checked"] - sum(flyability["dropped"].values()) == record.n_candidates


def test_the_flight_skips_and_misses_none(sampling_plan):
    plan = load_plan(sampling_plan)
    tour = plan_tour(plan, FlySettings(), QuadParams())
    assert tour.skipped == [] and len(tour.route.unreachable) == 0
    assert len(tour.route.order) == len(plan.views)


def test_candidates_inside_the_margin_are_pushed_out(scene_dir, tmp_path):
    settings = PlanSettings(**{**FAST, "method": "offset", "offset_distance_m": 0.6,
                               "safety_margin_m": 0.75})
    record = PlanRecord.read(run_plan(scene_dir, tmp_path, CAMERA, settings))
    flyability = record.details["flyability"]
    assert flyability["moved"]["within_margin"] > 0
    plan = load_plan(record.path)
    space = airspace(plan, flight_limits(plan, FlySettings(), QuadParams()))
    assert space.free.all()
    assert space.obstacle.clearance(space.positions, 0.75).min() >= 0.75  # exact near 0.75


def test_unflyable_names_each_reason_and_keeps_everything(scene_dir):
    # what a mission import warns about: a shot in the courtyard, one 0.3 m off a wall,
    # one 0.1 m above the ground, one in the open
    points = np.array([[3.0, 3.0, 1.2], [-0.3, 3.0, 1.5], [-2.0, 3.0, 0.1], [-2.0, 3.0, 1.5]])
    space = FlightSpace.around(load_scene(scene_dir).target, points,
                               PlanSettings(**FAST))
    found = space.unflyable(points)
    assert {k: v.tolist() for k, v in found.items()} == {
        "unreachable": [0], "within_margin": [1], "below_min_altitude": [2]}
    assert space.checked == 0 and sum(space.dropped.values()) == 0


def test_a_candidate_looking_up_beyond_the_gimbal_is_tilted_into_range(scene_dir):
    # one looks 60 deg up, one level: only the first is tilted, to the range's upper end
    points = np.array([[-2.0, 3.0, 1.5], [-2.0, 2.0, 1.5]])
    up = [np.cos(np.radians(60)), 0.0, np.sin(np.radians(60))]
    space = FlightSpace.around(load_scene(scene_dir).target, points,
                               PlanSettings(**FAST, camera_pitch_deg=[-90.0, 20.0]))
    kept, directions = space.keep(points, np.array([up, [1.0, 0.0, 0.0]]))
    assert len(kept) == 2 and space.tilted == 1
    np.testing.assert_allclose(np.degrees(np.arcsin(directions[:, 2])), [20.0, 0.0], atol=1e-9)
    assert space.record()["camera_pitch_deg"] == [-90.0, 20.0]


def test_the_plan_camera_pitch_range_is_the_gimbal_s_less_a_wind_allowance():
    lo, hi = PlanSettings().camera_pitch_deg
    gimbal = QuadParams()
    assert lo == pytest.approx(np.degrees(gimbal.gimbal_lower_rad[2]))
    assert 0 < np.degrees(gimbal.gimbal_upper_rad[2]) - hi <= 10
    with pytest.raises(InputError, match="camera pitch range"):
        PlanSettings(camera_pitch_deg=(30.0, 10.0)).validate()


def test_plan_safety_margin_option(tmp_path, capsys):
    mesh = tmp_path / "box.ply"
    trimesh.creation.box((1.0, 1.0, 1.0)).export(mesh)
    assert main(["-q", "plan", str(mesh), "-o", str(tmp_path / "bad"),
                 "--safety-margin", "-1"]) == 2
    assert "safety margin" in capsys.readouterr().err
    assert main(["-q", "plan", str(mesh), "-o", str(tmp_path / "plan"), "--safety-margin",
                 "0.45", "--patches", "100", "--candidates", "100", "--iterations", "1"]) == 0
    record = PlanRecord.read(tmp_path / "plan" / "plan.json")
    assert record.constraints["safety_margin_m"] == 0.45
    assert record.details["flyability"]["safety_margin_m"] == 0.45
