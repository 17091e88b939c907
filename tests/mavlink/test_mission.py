"""MAVLink missions: geodesy, export of the flown route, the two file formats, replay and
import back into a plan (vpsim.mavlink: geodesy, export, files, replay, importer), on
real files."""

import dataclasses
import json
import math
import shutil
from pathlib import Path

import numpy as np
import pytest
from pymavlink.dialects.v20 import ardupilotmega as mavlink
from pyproj import Geod

from vpsim.cli import main
from vpsim.core.errors import InputError
from vpsim.core.records import PlanRecord
from vpsim.core.settings import CameraSettings, FlySettings, PlanSettings, SceneFile, SceneSettings
from vpsim.fly.tour import flight_limits, load_plan, plan_tour
from vpsim.mavlink import constants as mc
from vpsim.mavlink.export import ExportOptions, export_mission, plan_to_mission
from vpsim.mavlink.files import read_mission_file, write_qgc_plan, write_wpl
from vpsim.mavlink.geodesy import (
    Home,
    direction_to_pitch_yaw,
    enu_to_geodetic,
    geodetic_to_enu,
    parse_home,
    pitch_yaw_to_direction,
)
from vpsim.mavlink.importer import import_mission, import_mission_for_target
from vpsim.mavlink.items import MissionItem, item_from_message, item_to_wire
from vpsim.mavlink.replay import items_to_captures

DATA = Path(__file__).parents[1] / "data" / "missions"
HOME = Home(47.3977, 8.5456, 488.0)


def angle_deg(a: np.ndarray, b: np.ndarray) -> float:
    a, b = np.asarray(a, float), np.asarray(b, float)
    cos = a @ b / (np.linalg.norm(a) * np.linalg.norm(b))
    return math.degrees(math.acos(min(1.0, max(-1.0, cos))))


@pytest.fixture(scope="module")
def exported(box_plan):
    """The box plan exported once (gimbal manager), with the plan's viewpoints by id."""
    plan = json.loads((box_plan / "plan.json").read_text())
    views = {v["id"]: v for v in plan["viewpoints"]}
    return plan_to_mission(box_plan / "plan.json", HOME), views, plan


# -- geodesy ------------------------------------------------------------------------------------

@pytest.mark.parametrize("home", [HOME, Home(-35.363261, 149.16523, 584.09),
                                  Home(78.2, 15.6, 30.0), Home(0.0, 179.999, 0.0)])
def test_enu_geodetic_round_trip_2km_box(home):
    rng = np.random.default_rng(1)
    enu = np.column_stack([rng.uniform(-1000, 1000, 2000), rng.uniform(-1000, 1000, 2000),
                           rng.uniform(-50, 300, 2000)])
    lla = enu_to_geodetic(enu, home)
    back = geodetic_to_enu(lla, home)
    assert np.abs(back - enu).max() < 1e-6  # metres: far below the 1 mm asked for
    assert np.all(np.abs(lla[:, 0]) <= 90) and np.all(np.abs(lla[:, 1]) <= 180)
    # relative altitude = z plus the curvature drop d^2 / 2R (~8 cm at 1 km): the tangent
    # plane rises above the ellipsoid
    drop = (enu[:, 0] ** 2 + enu[:, 1] ** 2) / (2 * 6.371e6)
    assert np.abs(lla[:, 2] - (enu[:, 2] + drop)).max() < 0.01
    single = enu_to_geodetic(np.array([10.0, 20.0, 3.0]), home)
    assert single.shape == (3,)
    np.testing.assert_allclose(geodetic_to_enu(single, home), [10.0, 20.0, 3.0], atol=1e-8)


def test_known_offsets_against_geodesics():
    # WGS84 meridional radius of curvature at 47 deg plus the 500 m height: 100 m of northing
    # is 100 / (M + h) rad = 0.00089945 deg (a spherical earth of R = 6371 km gives 0.0008993)
    home = Home(47.0, 8.0, 500.0)
    lat, lon, alt = enu_to_geodetic(np.array([0.0, 100.0, 0.0]), home)
    a, e2 = 6378137.0, 6.69437999014e-3
    s2 = math.sin(math.radians(47.0)) ** 2
    meridional = a * (1 - e2) / (1 - e2 * s2) ** 1.5
    assert abs((lat - 47.0) - math.degrees(100.0 / (meridional + 500.0))) < 1e-9
    assert abs((lat - 47.0) - 0.0008993) < 2e-7
    assert abs(lon - 8.0) < 1e-12 and abs(alt - 100.0 ** 2 / (2 * meridional)) < 1e-5
    # at height 0, against pyproj's geodesic solver (Karney), north and east
    ground = Home(47.0, 8.0, 0.0)
    geod = Geod(ellps="WGS84")
    for east, north, azimuth in ((0.0, 100.0, 0.0), (100.0, 0.0, 90.0),
                                 (-70.7106781, -70.7106781, 225.0)):
        lat, lon, _ = enu_to_geodetic(np.array([east, north, 0.0]), ground)
        lon_g, lat_g, _ = geod.fwd(8.0, 47.0, azimuth, 100.0)
        assert abs(lat - lat_g) < 1e-9 and abs(lon - lon_g) < 1e-9  # ~0.1 mm


def test_parse_home():
    assert parse_home("47.3977, 8.5456, 488") == Home(47.3977, 8.5456, 488.0)
    for bad in ("91,8,0", "47,181,0", "nan,8,0", "47,8,inf"):
        with pytest.raises(InputError, match="off the globe|finite"):
            parse_home(bad)
    for bad in ("47,8", "a,b,c", ""):
        with pytest.raises(InputError, match="LAT,LON,ALT"):
            parse_home(bad)
    with pytest.raises(InputError) as info:
        parse_home("-95,0,0", source="missions.toml")
    assert info.value.path == Path("missions.toml")


def test_direction_angles():
    for d in ([1, 0, 0], [0, 1, -1], [-1, -1, 0.3], [0.2, -0.9, -0.1]):
        d = np.array(d, float) / np.linalg.norm(d)
        pitch, yaw = direction_to_pitch_yaw(d)
        assert 0 <= yaw < 360
        assert angle_deg(pitch_yaw_to_direction(pitch, yaw), d) < 1e-6
    assert direction_to_pitch_yaw(np.array([1.0, 0.0, 0.0])) == pytest.approx((0.0, 90.0))
    assert direction_to_pitch_yaw(np.array([0.0, 0.0, -1.0])) == pytest.approx((-90.0, 0.0))


# -- export -------------------------------------------------------------------------------------

def test_export_follows_the_flown_route(exported, box_plan):
    mission, views, plan = exported
    items = mission.items
    assert [it.seq for it in items] == list(range(len(items)))
    assert items[0].command == mc.CMD_NAV_TAKEOFF and items[-1].command == mc.CMD_NAV_LAND
    assert sorted(mission.viewpoint_ids) == sorted(views)
    # the very route vpsim fly flies
    loaded = load_plan(box_plan / "plan.json")
    flyable, route, _ = plan_tour(loaded, FlySettings(), _params())
    assert mission.viewpoint_ids == [flyable[int(i)].id for i in route.order]
    nav = [it for it in items if it.command in (mc.CMD_NAV_TAKEOFF, mc.CMD_NAV_WAYPOINT,
                                                 mc.CMD_NAV_LAND)]
    flown = geodetic_to_enu(np.array([[it.x, it.y, it.z] for it in nav]), HOME)
    route_points = np.vstack([route.legs[0][1:]] + [leg[1:] for leg in route.legs[1:]])
    np.testing.assert_allclose(flown, route_points, atol=1e-6)
    np.testing.assert_allclose(flown[0, :2], route.takeoff[:2], atol=1e-6)
    captures = [it for it in items if it.command == mc.CMD_IMAGE_START_CAPTURE]
    assert [it.param4 for it in captures] == list(range(1, len(views) + 1))
    assert all(it.param3 == 1 and it.param2 == 0 for it in captures)
    for k, it in enumerate(items):
        if it.command == mc.CMD_IMAGE_START_CAPTURE:
            wp, gimbal = items[k - 1], items[k - 2]
            assert wp.command == mc.CMD_NAV_WAYPOINT and wp.param1 == 2.0
            assert wp.frame == mc.FRAME_GLOBAL_RELATIVE_ALT
            assert gimbal.command == mc.CMD_DO_GIMBAL_MANAGER_PITCHYAW
            assert gimbal.x == mavlink.GIMBAL_MANAGER_FLAGS_YAW_LOCK
            assert (gimbal.param2 - wp.param4) % 360 == pytest.approx(0.0, abs=1e-9)
    # replayed: each capture at its viewpoint's camera position, along its direction
    shots, notes = items_to_captures(items, HOME)
    assert notes == [] and len(shots) == len(views)
    for shot, vid in zip(shots, mission.viewpoint_ids, strict=True):
        assert np.linalg.norm(shot.position - views[vid]["position"]) < 1e-6
        assert angle_deg(shot.direction, views[vid]["direction"]) < 1e-5


def _params():
    from vpsim.fly.control import QuadParams

    return QuadParams()


def test_export_mount_rtl_speed_and_condition_yaw(box_plan, exported):
    base, views, _ = exported
    mission = plan_to_mission(box_plan, HOME, ExportOptions(
        gimbal="mount", hold_s=3.0, cruise_speed_mps=2.0, condition_yaw=True, finish="rtl"))
    items = mission.items
    assert items[1].command == mc.CMD_DO_CHANGE_SPEED and items[1].param2 == 2.0
    assert items[-1].command == mc.CMD_NAV_RETURN_TO_LAUNCH
    mounts = [it for it in items if it.command == mc.CMD_DO_MOUNT_CONTROL]
    assert len(mounts) == len(views)
    assert all(it.z == mavlink.MAV_MOUNT_MODE_MAVLINK_TARGETING and it.param3 == 0
               for it in mounts)
    assert sum(it.command == mc.CMD_CONDITION_YAW for it in items) == len(views)
    assert mission.viewpoint_ids == base.viewpoint_ids
    # yaw relative to the vehicle: the replay must add the vehicle's heading, with either reading
    for waypoint_yaw in (True, False):
        shots, notes = items_to_captures(items, HOME, waypoint_yaw=waypoint_yaw)
        assert notes == []
        for shot, vid in zip(shots, mission.viewpoint_ids, strict=True):
            assert angle_deg(shot.direction, views[vid]["direction"]) < 1e-5
    with pytest.raises(InputError, match="gimbal"):
        plan_to_mission(box_plan, HOME, ExportOptions(gimbal="servo"))
    with pytest.raises(InputError, match="hold"):
        plan_to_mission(box_plan, HOME, ExportOptions(hold_s=-1.0))


def test_detoured_leg_becomes_intermediate_waypoints(box_plan, tmp_path):
    """Two views on opposite sides of the box, level with it: the leg between them detours,
    and every replayed segment of the mission stays clear of the box."""
    plan = json.loads((box_plan / "plan.json").read_text())
    plan["scene"]["scene_json"] = str((box_plan / plan["scene"]["scene_json"]).resolve())
    plan["viewpoints"] = [
        {"id": 0, "position": [2.0, 0.0, 0.5], "direction": [-1.0, 0.0, 0.0]},
        {"id": 1, "position": [-2.0, 0.0, 0.5], "direction": [1.0, 0.0, 0.0]}]
    (tmp_path / "plan.json").write_text(json.dumps(plan))
    mission = plan_to_mission(tmp_path / "plan.json", HOME)
    nav = [it for it in mission.items if it.command in (mc.CMD_NAV_TAKEOFF,
                                                        mc.CMD_NAV_WAYPOINT, mc.CMD_NAV_LAND)]
    assert len(nav) > 1 + 2 + 2  # take-off, 2 views, climb point, land: plus a detour
    loaded = load_plan(tmp_path / "plan.json")
    limits = flight_limits(loaded, FlySettings(), _params())
    _, route, _ = plan_tour(loaded, FlySettings(), _params())
    assert not all(route.straight)
    points = geodetic_to_enu(np.array([[it.x, it.y, it.z] for it in nav]), HOME)
    obstacle = _obstacle(limits, loaded)
    assert obstacle.segments_free(points[:-2], points[1:-1]).all()  # the descent aside


def _obstacle(limits, loaded):
    from vpsim.scene.airspace import ObstacleMap

    target = loaded.scene.target
    box = np.array([target.bounds[0] - 3.0, target.bounds[1] + 3.0])
    box[0, 2] = 0.0
    return ObstacleMap(target, box, limits.margin_m, limits.min_altitude_m)


# -- files --------------------------------------------------------------------------------------

def test_qgc_plan_round_trip(exported, tmp_path):
    mission, _, _ = exported
    path = write_qgc_plan(tmp_path / "m.plan", mission.items, HOME, 3.0)
    data = json.loads(path.read_text())
    assert data["fileType"] == "Plan" and data["version"] == 1
    assert data["groundStation"] == "vpsim"
    m = data["mission"]
    assert (m["version"], m["firmwareType"], m["vehicleType"]) == (2, 12, 2)
    assert m["plannedHomePosition"] == [HOME.lat_deg, HOME.lon_deg, HOME.alt_m]
    assert m["cruiseSpeed"] == 3.0 and len(m["items"]) == len(mission.items)
    first = m["items"][0]
    assert first["type"] == "SimpleItem" and first["doJumpId"] == 1
    assert first["AltitudeMode"] == 1 and first["AMSLAltAboveTerrain"] is None
    assert first["Altitude"] == first["params"][6] and len(first["params"]) == 7
    gimbal = m["items"][1]
    assert gimbal["command"] == 1000 and gimbal["params"][2] is None  # NaN rate -> null
    assert data["geoFence"] == {"circles": [], "polygons": [], "version": 2}
    assert data["rallyPoints"] == {"points": [], "version": 2}
    read = read_mission_file(path)
    items, home = read.items, read.home
    assert items == mission.items and home == HOME
    assert not list(tmp_path.glob("*.part"))


def test_wpl_round_trip_through_mavwp(exported, tmp_path):
    from pymavlink import mavwp

    mission, _, _ = exported
    path = write_wpl(tmp_path / "m.waypoints", mission.items, HOME)
    loader = mavwp.MAVWPLoader()
    assert loader.load(str(path)) == len(mission.items) + 1
    home = loader.wp(0)
    assert (home.seq, home.current, home.frame, home.command) == (0, 1, 0, 16)
    assert (home.x, home.y, home.z) == (HOME.lat_deg, HOME.lon_deg, HOME.alt_m)
    for item in mission.items:
        w = loader.wp(item.seq + 1)
        assert (w.seq, w.frame, w.command, w.current, w.autocontinue) == (
            item.seq + 1, item.frame, item.command, 0, 1)
        got = np.array([w.param1, w.param2, w.param3, w.param4, w.x, w.y, w.z])
        np.testing.assert_array_equal(got, np.array(item.params))  # NaN == NaN here
    read = read_mission_file(path)
    items, home = read.items, read.home
    assert items == mission.items and home == HOME


def test_wire_fields():
    lat, lon = 47.3977123456, 8.5456123456
    wp = MissionItem(3, 3, mc.CMD_NAV_WAYPOINT, 2.0, 0.0, 0.0, 90.0, lat, lon, 12.5)
    fields = item_to_wire(wp)
    assert (fields["x"], fields["y"]) == (round(lat * 1e7), round(lon * 1e7))
    msg = mavlink.MAVLink_mission_item_int_message(1, 1, **fields)
    back = item_from_message(msg)
    assert abs(back.x - lat) < 1e-7 and abs(back.y - lon) < 1e-7 and back.z == 12.5
    for frame, wire_x in ((mc.FRAME_MISSION, 1), (mc.FRAME_GLOBAL_RELATIVE_ALT, 10**7)):
        # Mission Planner writes DO commands in frame 3: scaled as MAVProxy sends them
        shot = MissionItem(4, frame, mc.CMD_DO_DIGICAM_CONTROL, 0, 0, 0, 0, 1.0, 0.0, 0.0)
        assert item_to_wire(shot)["x"] == wire_x
        msg = mavlink.MAVLink_mission_item_int_message(1, 1, **item_to_wire(shot))
        assert item_from_message(msg) == shot
    flt = mavlink.MAVLink_mission_item_message(1, 1, 3, 3, 16, 0, 1, 2, 0, 0, 90, lat, lon, 12.5)
    assert abs(item_from_message(flt).x - lat) < 1e-6  # float32 on the wire


# -- import -------------------------------------------------------------------------------------

def settings_from_plan(plan_dir: Path) -> tuple[CameraSettings, PlanSettings]:
    """The camera (its exact K) and plan settings a plan was made with."""
    plan = PlanRecord.read(plan_dir)
    cam = plan.camera
    camera = CameraSettings(int(cam["width"]), int(cam["height"]), None, float(cam["fx"]),
                            float(cam["fy"]), float(cam["cx"]), float(cam["cy"]))
    names = {f.name for f in dataclasses.fields(PlanSettings)}
    return camera, PlanSettings(**{k: v for k, v in plan.settings.items() if k in names})


@pytest.mark.parametrize("fmt", ["plan", "wpl"])
def test_export_import_round_trip(exported, box_plan, tmp_path, fmt):
    mission, views, plan = exported
    [path] = export_mission(box_plan / "plan.json", tmp_path, HOME, fmt=fmt)
    assert path == tmp_path / ("mission.plan" if fmt == "plan" else "mission.waypoints")
    read = read_mission_file(path)
    items, _ = read.items, read.home
    n_yaw = sum(it.command == mc.CMD_CONDITION_YAW for it in items)
    assert n_yaw == (len(views) if fmt == "wpl" else 0)  # WPL: for ArduPilot
    camera, settings = settings_from_plan(box_plan)
    out = tmp_path / "imported"
    plan_json = import_mission(path, box_plan / "scene", out, None, camera, settings)
    new = json.loads(plan_json.read_text())
    assert new["schema"] == "vpsim.plan/1" and new["method"] == "imported"
    assert new["n_viewpoints"] == len(views) and new["camera"] == plan["camera"]
    assert (out / "candidates.npz").is_file() and (out / "visibility.npz").is_file()
    worst_position = worst_angle = 0.0
    for vp, vid in zip(new["viewpoints"], mission.viewpoint_ids, strict=True):
        worst_position = max(worst_position, float(np.linalg.norm(
            np.subtract(vp["position"], views[vid]["position"]))))
        worst_angle = max(worst_angle, angle_deg(vp["direction"], views[vid]["direction"]))
    assert worst_position < 0.05 and worst_angle < 0.5
    assert worst_position < 1e-6 and worst_angle < 1e-4  # what it is: exact to float noise
    assert new["coverage"] == pytest.approx(plan["coverage"])
    assert new["patch_counts"] == plan["patch_counts"]
    assert new["details"]["skipped"] == [] and new["details"]["home_source"] == "file"
    assert load_plan(plan_json).views  # vpsim fly takes it
    # up to date: skipped the second time
    mtime = plan_json.stat().st_mtime_ns
    import_mission(path, box_plan / "scene", out, None, camera, settings)
    assert plan_json.stat().st_mtime_ns == mtime


def test_one_mission_file_per_sortie_round_trips_through_import(box_plan, tmp_path, capsys):
    """A battery for less than half the route: `vpsim mission export` writes one file per
    sortie, each from take-off to a landing at the take-off spot with its own capture
    numbers; `vpsim mission import` of each gives back exactly that sortie's viewpoints, and
    together the plan's."""
    from vpsim.fly.control import QuadParams

    plan = json.loads((box_plan / "plan.json").read_text())
    views = {v["id"]: v for v in plan["viewpoints"]}
    whole = plan_tour(load_plan(box_plan), FlySettings(endurance_min=None), QuadParams()).route
    minutes = 0.45 * whole.est_time_s / 60.0 / (1.0 - FlySettings.battery_reserve)
    mission = plan_to_mission(box_plan, HOME, ExportOptions(endurance_min=minutes))
    assert len(mission.sorties) >= 2
    with pytest.raises(ValueError, match="sorties"):
        _ = mission.items
    assert sorted(mission.viewpoint_ids) == sorted(views)
    out = tmp_path / "mission.plan"
    assert main(["-q", "mission", "export", str(box_plan), "-o", str(out), "--home",
                 "47.3977,8.5456,488", "--endurance-min", f"{minutes:.6f}"]) == 0
    printed = capsys.readouterr().out
    files = sorted(tmp_path.glob("mission_sortie*.plan"))
    assert len(files) == len(mission.sorties) and not out.exists()
    assert f"{len(files)} sorties" in printed
    camera, settings = settings_from_plan(box_plan)
    first = 1
    for k, (path, sortie) in enumerate(zip(files, mission.sorties, strict=True), start=1):
        assert path.name == f"mission_sortie{k}.plan"
        items = read_mission_file(path).items
        assert items[0].command == mc.CMD_NAV_TAKEOFF and items[-1].command == mc.CMD_NAV_LAND
        numbers = [int(it.param4) for it in items if it.command == mc.CMD_IMAGE_START_CAPTURE]
        assert numbers == list(range(first, first + len(sortie.viewpoint_ids)))
        first += len(numbers)
        assert (items[0].x, items[0].y) == pytest.approx((items[-1].x, items[-1].y), abs=1e-9)
        imported = json.loads(import_mission(path, box_plan / "scene", tmp_path / f"in{k}",
                                             None, camera, settings).read_text())
        assert imported["n_viewpoints"] == len(sortie.viewpoint_ids)
        for vp, vid in zip(imported["viewpoints"], sortie.viewpoint_ids, strict=True):
            assert np.linalg.norm(np.subtract(vp["position"], views[vid]["position"])) < 1e-6
            assert angle_deg(vp["direction"], views[vid]["direction"]) < 1e-4
    assert first - 1 == len(views)
    # 'off': one mission, however long
    assert main(["-q", "mission", "export", str(box_plan), "-o", str(tmp_path / "one.plan"),
                 "--home", "47.3977,8.5456,488", "--endurance-min", "off"]) == 0
    assert (tmp_path / "one.plan").is_file()


def test_fly_through_missions_do_not_hold(box_plan, tmp_path):
    """--capture-mode fly-through: the viewpoints' waypoints hold 0 s (the shot is taken
    passing them), the same viewpoints in the same order as a stop-and-shoot mission."""
    out = tmp_path / "through.plan"
    assert main(["-q", "mission", "export", str(box_plan), "-o", str(out), "--home",
                 "47.3977,8.5456,488", "--capture-mode", "fly-through"]) == 0
    items = read_mission_file(out).items
    views = [k - 1 for k, it in enumerate(items) if it.command == mc.CMD_IMAGE_START_CAPTURE]
    assert views and all(items[k].command == mc.CMD_NAV_WAYPOINT and items[k].param1 == 0.0
                         for k in views)
    stop = plan_to_mission(box_plan, HOME)
    held = [it for it in stop.items if it.command == mc.CMD_NAV_WAYPOINT and it.param1 > 0]
    assert len(held) == len(views)
    with pytest.raises(InputError, match="capture mode"):
        plan_to_mission(box_plan, HOME, ExportOptions(capture_mode="drift"))


def test_qgc_style_plan_with_complex_item_and_jump(box_plan, tmp_path):
    mission = read_mission_file(DATA / "qgc_survey.plan")
    assert mission.home == HOME and mission.format == "qgc-plan"
    assert mission.notes == ["mission item 5: survey ComplexItem not supported, skipped"]
    shots, notes = items_to_captures(mission.items, mission.home)
    assert len(notes) == 2
    assert "MAV_CMD_DO_JUMP (177) skipped" in notes[0]
    assert "MAV_CMD_IMAGE_START_CAPTURE (2000) skipped" in notes[1] and "interval" in notes[1]
    expected = [([2.5, 0.0, 0.8], pitch_yaw_to_direction(-10.0, 270.0)),  # earth-frame yaw
                ([0.0, 2.5, 1.5], pitch_yaw_to_direction(-15.0, 180.0)),  # + vehicle yaw
                ([-2.5, 0.0, 2.0], np.array([2.5, 0.0, -1.5]))]  # at the ROI (0, 0, 0.5)
    assert len(shots) == 3
    for shot, (position, direction) in zip(shots, expected, strict=True):
        assert np.linalg.norm(shot.position - position) < 0.002  # 1e-8 deg in the file
        assert angle_deg(shot.direction, direction) < 0.05
    out = import_mission(DATA / "qgc_survey.plan", box_plan / "scene", tmp_path)
    plan = json.loads(out.read_text())
    assert plan["n_viewpoints"] == 3
    assert plan["details"]["skipped"] == mission.notes + notes
    assert plan["details"]["capture_items"] == [3, 6, 10]
    assert any("ComplexItem" in w for w in plan["warnings"])
    counts = np.array(plan["patch_counts"])
    assert plan["coverage"] == pytest.approx(np.mean(counts >= plan["gamma"]))
    views = np.array(plan["patch_views"])  # patch_counts: paired views (triangulation rule)
    assert views.max() <= 3 and views.sum() > 0 and np.all(counts <= views)


def test_mission_planner_wpl_relative_frame(box_plan, tmp_path):
    read = read_mission_file(DATA / "mission_planner.waypoints")
    items, home = read.items, read.home
    assert home == Home(-35.363261, 149.16523, 584.09)
    assert items[0].command == mc.CMD_NAV_TAKEOFF and items[0].seq == 0
    assert {it.frame for it in items} == {3}
    out = import_mission(DATA / "mission_planner.waypoints", box_plan / "scene", tmp_path)
    plan = json.loads(out.read_text())
    assert plan["details"]["waypoint_yaw"].startswith("direction of travel")
    assert plan["details"]["skipped"] == [
        "item 12: MAV_CMD_DO_SET_SERVO (183) skipped: not understood"]
    expected = [([2.6, 0.0, 1.0], 270.0), ([0.0, 2.6, 1.0], 180.0), ([-2.6, 0.0, 1.4], 90.0)]
    assert len(plan["viewpoints"]) == 3
    for vp, (position, yaw) in zip(plan["viewpoints"], expected, strict=True):
        assert np.linalg.norm(np.subtract(vp["position"], position)) < 0.002
        assert angle_deg(vp["direction"], pitch_yaw_to_direction(-15.0, yaw)) < 0.05
    # three views of the box 90 degrees apart: patches seen twice, but never by a pair within
    # the default 5-40 degree triangulation angle; with the rule off they count
    assert plan["coverage"] == 0.0 and max(plan["patch_views"]) >= 2
    plain = import_mission(DATA / "mission_planner.waypoints", box_plan / "scene",
                              tmp_path / "plain",
                              settings=PlanSettings(triangulation_angle_deg=None))
    assert json.loads(plain.read_text())["coverage"] > 0.0


def test_import_for_target_builds_the_scene(box_plan, tmp_path):
    mesh = box_plan.parent / "box.obj"
    scene_file = SceneFile(path=mesh, mesh=mesh, name="box",
                           scene=SceneSettings(patches=200), camera=CameraSettings(),
                           plan=PlanSettings(fod_min_m=1.0, fod_max_m=4.0))
    home = parse_home("-35.363261,149.16523,584.09")
    out = import_mission_for_target(DATA / "mission_planner.waypoints", scene_file,
                                       tmp_path / "run", home)
    assert out == tmp_path / "run" / "plan.json"
    plan = json.loads(out.read_text())
    assert (tmp_path / "run" / "scene" / "scene.json").is_file()
    assert plan["details"]["home_source"] == "given"
    assert plan["constraints"]["fod_min_m"] == 1.0


# -- bad input ----------------------------------------------------------------------------------

def _raises(path: Path, match: str) -> None:
    with pytest.raises(InputError, match=match) as info:
        read_mission_file(path)
    assert info.value.path == path and path.name in str(info.value)
    assert "\n" not in str(info.value)


def test_bad_mission_files(tmp_path):
    good = json.loads((DATA / "qgc_survey.plan").read_text())
    cases = {
        "corrupt.plan": '{"fileType": "Plan", "mission": {"items": [',
        "kml.plan": json.dumps({"fileType": "GeoFence", "version": 1}),
        "list.plan": "[1, 2, 3]",
        "noitems.plan": json.dumps({"fileType": "Plan", "mission": {}}),
        "garbage.txt": "hello\nworld\n",
        "empty.waypoints": "",
        "v100.waypoints": "QGC WPL 100\n0\t1\t0\t16\t0\t0\t0\t0\t1\t2\t3\t1\n",
    }
    text = (DATA / "mission_planner.waypoints").read_text()
    cases["truncated.waypoints"] = text[: text.index("\n", 300) - 20] + "\n"
    cases["badnumber.waypoints"] = text.replace("-35.36323757", "-35.36x", 1)
    nan_plan = json.loads(json.dumps(good))
    nan_plan["mission"]["items"][2]["params"][4] = None
    cases["nan.plan"] = json.dumps(nan_plan)
    off = json.loads(json.dumps(good))
    off["mission"]["plannedHomePosition"] = [95.0, 8.0, 400.0]
    cases["offglobe.plan"] = json.dumps(off)
    short = json.loads(json.dumps(good))
    short["mission"]["items"][0]["params"] = [0, 0, 0]
    cases["short.plan"] = json.dumps(short)
    matches = {"corrupt.plan": "corrupt JSON", "kml.plan": "fileType is 'GeoFence'",
               "list.plan": "fileType", "noitems.plan": "mission.items",
               "garbage.txt": "not a mission file", "empty.waypoints": "not a mission file",
               "v100.waypoints": "unsupported waypoint file header",
               "truncated.waypoints": "truncated or corrupt",
               "badnumber.waypoints": "truncated or corrupt", "nan.plan": "NaN",
               "offglobe.plan": "off the globe", "short.plan": "7 values"}
    for name, content in cases.items():
        path = tmp_path / name
        path.write_text(content)
        _raises(path, matches[name])
    _raises(tmp_path / "missing.plan", "no such file")
    binary = tmp_path / "binary.plan"
    binary.write_bytes(b"\xff\xfe\x00garbage")
    _raises(binary, "not UTF-8")


def test_import_without_captures_or_home(box_plan, tmp_path):
    read = read_mission_file(DATA / "mission_planner.waypoints")
    items, home = read.items, read.home
    no_shots = [it for it in items if it.command not in (mc.CMD_DO_DIGICAM_CONTROL,
                                                         mc.CMD_DO_SET_CAM_TRIGG_DIST)]
    path = write_wpl(tmp_path / "noshots.waypoints", no_shots, home)
    with pytest.raises(InputError, match="takes no pictures") as info:
        import_mission(path, box_plan / "scene", tmp_path / "out")
    assert info.value.path == path
    text = (DATA / "mission_planner.waypoints").read_text().splitlines()
    text[1] = "0\t1\t0\t16\t0\t0\t0\t0\t0\t0\t0\t1"  # Mission Planner's "no home yet"
    nohome = tmp_path / "nohome.waypoints"
    nohome.write_text("\n".join(text) + "\n")
    assert read_mission_file(nohome).home is None
    with pytest.raises(InputError, match="no home position") as info:
        import_mission(nohome, box_plan / "scene", tmp_path / "out")
    assert info.value.path == nohome
    out = import_mission(nohome, box_plan / "scene", tmp_path / "out", home)
    assert json.loads(out.read_text())["n_viewpoints"] == 3
    with pytest.raises(InputError, match="off the globe"):
        write_qgc_plan(tmp_path / "x.plan", items, Home(10.0, 200.0, 0.0))
    assert not (tmp_path / "x.plan").exists()
    shutil.rmtree(tmp_path / "out")


def test_cli_export_then_import_and_bad_input_exit_2(box_plan, tmp_path, capsys):
    from vpsim.cli import main

    out = tmp_path / "mission.plan"
    assert main(["-q", "mission", "export", str(box_plan), "-o", str(out), "--home",
                 "47.0,8.0,500"]) == 0
    assert json.loads(out.read_text())["fileType"] == "Plan"
    wpl = tmp_path / "mission.waypoints"
    assert main(["-q", "mission", "export", str(box_plan), "-o", str(wpl), "--home",
                 "47.0,8.0,500", "--gimbal", "mount"]) == 0
    assert wpl.read_text().startswith("QGC WPL 110")
    capsys.readouterr()
    scene = box_plan.parent / "box.obj"
    imported = tmp_path / "imported"
    assert main(["-q", "mission", "import", str(out), "--scene", str(scene), "-o",
                 str(imported)]) == 0
    plan = json.loads((imported / "plan.json").read_text())
    original = json.loads((box_plan / "plan.json").read_text())
    assert plan["method"] == "imported"
    assert plan["n_viewpoints"] == original["n_viewpoints"]
    capsys.readouterr()
    for argv, needle in (
            (["mission", "export", str(box_plan), "-o", str(out), "--home", "95,8,500"],
             "lat"),
            (["mission", "import", str(tmp_path / "nope.plan"), "--scene", str(scene), "-o",
              str(imported)], "nope.plan")):
        assert main(argv) == 2
        err = capsys.readouterr().err.strip()
        assert len(err.splitlines()) == 1 and needle in err.lower(), err
    corrupt = tmp_path / "corrupt.plan"
    corrupt.write_text('{"fileType": "Plan", "mission": {"items": [')
    assert main(["mission", "import", str(corrupt), "--scene", str(scene), "-o",
                 str(imported)]) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and "corrupt.plan" in err


def test_the_replay_reads_any_item_without_failing():
    """Seeded random missions of every command the replay knows (and some it does not), in
    every frame, with NaN, infinite, huge and ordinary parameters (QGC writes unused ones as
    NaN): the replay gives finite-or-noted shots and notes, never an exception."""
    rng = np.random.default_rng(3)
    commands = [v for k, v in vars(mc).items() if k.startswith("CMD_")] + [999, 31000]
    frames = [v for k, v in vars(mc).items() if k.startswith("FRAME_")] + [1, 8, 42]
    values = [float("nan"), float("inf"), -float("inf"), 0.0, 1.0, -1.0, 2.0, 3.0, 1e12,
              -1e12, 47.4, 8.5, 400.0]
    for _ in range(400):
        items = []
        for seq in range(int(rng.integers(1, 12))):
            params = [values[i] if i < len(values) else float(rng.normal(0, 100))
                      for i in rng.integers(0, len(values) + 3, 7)]
            items.append(MissionItem(seq, int(rng.choice(frames)), int(rng.choice(commands)),
                                        *params))
        shots, notes = items_to_captures(items, HOME)
        assert all(isinstance(note, str) for note in notes)
        assert len(shots) <= len(items)


def test_a_do_set_roi_with_null_parameters_is_a_location_roi(box_plan, tmp_path):
    """QGC writes unused parameters as null: DO_SET_ROI (201) with a null ROI mode is read as
    ArduPilot does, a location ROI, the same as DO_SET_ROI_LOCATION."""
    plan = json.loads((DATA / "qgc_survey.plan").read_text())
    roi = next(it for it in plan["mission"]["items"] if it.get("command") == 195)
    roi["command"], roi["params"][:4] = 201, [None, None, None, None]
    path = tmp_path / "roi.plan"
    path.write_text(json.dumps(plan))
    reference = items_to_captures(*_items_and_home(DATA / "qgc_survey.plan"))[0]
    shots = items_to_captures(*_items_and_home(path))[0]
    assert [s.position.tolist() for s in shots] == [s.position.tolist() for s in reference]
    assert import_mission(path, box_plan / "scene", tmp_path / "plan").is_file()


def _items_and_home(path):
    mission = read_mission_file(path)
    return mission.items, mission.home
