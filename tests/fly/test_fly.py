"""`vpsim fly` end to end on a small scene: captures, calibration of the recorded poses,
telemetry, bad plans, skipped and missed viewpoints, and a flight killed halfway."""

import csv
import json
import logging
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import cv2
import numpy as np
import pinhole
import pytest
import trimesh

from vpsim.cli import main
from vpsim.core import camera

ROOT = Path(__file__).resolve().parents[2]
SMALL = ["--image-scale", "0.12"]  # 3000 x 2000 -> 360 x 240


@pytest.fixture(scope="module")
def plan_dir(box_plan):
    return box_plan


def fly(capsys, plan, out, *extra):
    code = main(["-q", "fly", str(plan), "-o", str(out), *SMALL, *extra])
    _, err = capsys.readouterr()
    return code, err


def test_calm_flight_captures_every_viewpoint_with_exact_poses(tmp_path, capsys, plan_dir):
    out = tmp_path / "flight"
    code, err = fly(capsys, plan_dir / "plan.json", out, "--calm")
    assert code == 0, err
    record = json.loads((out / "captures.json").read_text())
    plan = json.loads((plan_dir / "plan.json").read_text())
    assert record["schema"] == "vpsim.captures/1"
    assert record["summary"]["n_captured"] == plan["n_viewpoints"] == len(record["captures"])
    assert record["missed"] == [] and record["skipped"] == []
    k = record["camera"]
    assert (k["width"], k["height"]) == (360, 240)
    assert k["fx"] == pytest.approx(plan["camera"]["fx"] * 0.12)
    target = trimesh.load(plan_dir / plan["scene"]["mesh"], process=False)
    for capture in record["captures"]:
        image = cv2.imread(str(out / capture["image"]))
        mask = cv2.imread(str(out / capture["mask"]), cv2.IMREAD_GRAYSCALE) > 0
        assert image.shape == (240, 360, 3) and mask.any()
        r = np.array(capture["actual"]["cam_from_world"]["R"])
        t = np.array(capture["actual"]["cam_from_world"]["t"])
        np.testing.assert_allclose(r @ r.T, np.eye(3), atol=1e-9)
        np.testing.assert_allclose(-r.T @ t, capture["actual"]["position"], atol=1e-9)
        # the recorded pose is the rendered one: the mask is the target projected through it
        silhouette = pinhole.silhouette(target.vertices, target.faces,
                                       camera.Intrinsics(**k), r, t)
        iou = (mask & silhouette).sum() / (mask | silhouette).sum()
        assert iou >= 0.98, iou
        # calm: the telemetry pose is the true pose
        np.testing.assert_allclose(capture["telemetry"]["position"], capture["actual"]["position"])
        # the drone got there: within the settle thresholds (defaults 3 cm, 0.2 deg)
        assert capture["error"]["position_m"] <= 0.031
        assert capture["error"]["direction_deg"] <= 0.21
        # zero roll: the image's x axis is horizontal
        assert abs(r[0, 2]) < np.sin(np.radians(0.3))
    summary = record["summary"]
    assert summary["position_error_m"]["median"] <= 0.05
    assert summary["direction_error_deg"]["median"] <= 0.5
    route = json.loads((out / "route.json").read_text())
    assert sorted(route["order"]) == list(range(plan["n_viewpoints"]))
    assert (out / "route.png").stat().st_size > 10_000
    with open(out / "telemetry.csv") as handle:
        rows = list(csv.DictReader(handle))
    assert {"time_s", "x", "y", "z", "roll_deg", "pitch_deg", "yaw_deg", "vx", "vy", "vz",
            "gimbal_yaw_deg", "gimbal_roll_deg", "gimbal_pitch_deg", "rotor1_rad_s"} <= set(rows[0])
    times = np.array([float(r["time_s"]) for r in rows])
    assert np.all(np.diff(times) > 0) and times[-1] == pytest.approx(summary["sim_time_s"], abs=0.1)
    # a rerun with the same plan and settings does nothing
    stamp = (out / "captures.json").stat().st_mtime_ns
    assert fly(capsys, plan_dir / "plan.json", out, "--calm")[0] == 0
    assert (out / "captures.json").stat().st_mtime_ns == stamp


def test_a_route_longer_than_a_battery_is_flown_in_sorties(tmp_path, capsys, plan_dir):
    """A battery for about half the route: the flight lands on the take-off point between
    sorties and swaps the battery (the drone rests on the ground for battery_swap_s), and
    still captures every viewpoint; captures.json and route.json record the sorties."""
    from vpsim.core.settings import FlySettings
    from vpsim.fly.control import QuadParams
    from vpsim.fly.tour import load_plan, plan_tour

    whole = plan_tour(load_plan(plan_dir), FlySettings(endurance_min=None), QuadParams()).route
    minutes = 0.6 * whole.est_time_s / 60.0 / (1.0 - FlySettings.battery_reserve)
    out = tmp_path / "sorties"
    code, err = fly(capsys, plan_dir / "plan.json", out, "--calm", "--endurance-min",
                    f"{minutes:.6f}")
    assert code == 0, err
    record = json.loads((out / "captures.json").read_text())
    route = json.loads((out / "route.json").read_text())
    summary = record["summary"]
    assert summary["n_sorties"] == route["n_sorties"] >= 2
    assert summary["n_captured"] == summary["n_planned"] and record["missed"] == []
    sorties = summary["sorties"]
    assert sum(x["n_captured"] for x in sorties) == summary["n_captured"]
    assert [x["n_viewpoints"] for x in sorties] == [x["n_viewpoints"] for x in route["sorties"]]
    for flown in sorties:
        assert 0 < flown["flight_time_s"] and 0 < flown["battery_used"] < 1
        assert flown["est_time_s"] <= route["budget_s"] + 1e-6
    swap = FlySettings.battery_swap_s
    assert summary["sim_time_s"] == pytest.approx(
        summary["flight_time_s"] + swap * (len(sorties) - 1), abs=1.0)
    with open(out / "telemetry.csv") as handle:
        rows = list(csv.DictReader(handle))
    times = np.array([float(r["time_s"]) for r in rows])
    z = np.array([float(r["z"]) for r in rows])
    jumps = np.flatnonzero(np.diff(times) >= swap)
    assert len(jumps) == len(sorties) - 1  # on the ground for the swap, every time
    takeoff = np.array(route["takeoff"])
    for j in jumps:  # landed on the take-off point before the swap, resting there after it
        assert z[j] < 0.3 and z[j + 1] < 0.1
        assert np.linalg.norm([float(rows[j + 1]["x"]) - takeoff[0],
                               float(rows[j + 1]["y"]) - takeoff[1]]) < 0.2
    # captures are in the flown order, the sorties one after the other
    taken = [c["time_s"] for c in record["captures"]]
    assert taken == sorted(taken)


def test_fly_through_shoots_each_viewpoint_on_the_move(tmp_path, capsys, plan_dir):
    """--capture-mode fly-through: every viewpoint shot once, passing it at speed (the
    camera moving at the shot), in less time than stopping at each; the pose error is what
    the flight made of it (larger than a settled capture's), recorded as such."""
    out = tmp_path / "through"
    code, err = fly(capsys, plan_dir / "plan.json", out, "--calm", "--capture-mode",
                    "fly-through", "--conditions", "ideal")
    assert code == 0, err
    record = json.loads((out / "captures.json").read_text())
    plan = json.loads((plan_dir / "plan.json").read_text())
    summary = record["summary"]
    assert summary["n_captured"] == plan["n_viewpoints"] and record["missed"] == []
    assert record["settings"]["conditions"]["capture_mode"] == "fly-through"
    with open(out / "telemetry.csv") as handle:
        rows = list(csv.DictReader(handle))
    times = np.array([float(r["time_s"]) for r in rows])
    speeds = np.linalg.norm([[float(r[k]) for k in ("vx", "vy", "vz")] for r in rows], axis=1)
    shot_speeds = [speeds[np.searchsorted(times, c["time_s"]) - 1] for c in record["captures"]]
    assert np.median(shot_speeds) > 1.0  # on the move (3 m/s cruise)
    stop = tmp_path / "stop"
    assert fly(capsys, plan_dir / "plan.json", stop, "--calm", "--conditions", "ideal")[0] == 0
    stopped = json.loads((stop / "captures.json").read_text())["summary"]
    assert summary["sim_time_s"] < 0.6 * stopped["sim_time_s"]
    assert summary["position_error_m"]["median"] > stopped["position_error_m"]["median"]
    for capture in record["captures"]:
        planned = np.array(capture["planned"]["position"])
        actual = np.array(capture["actual"]["position"])
        assert capture["error"]["position_m"] == pytest.approx(np.linalg.norm(actual - planned))


def test_disturbed_flight_keeps_true_and_telemetry_poses_apart(tmp_path, capsys, plan_dir):
    out = tmp_path / "windy"
    code, err = fly(capsys, plan_dir / "plan.json", out, "--wind", "4", "--gnss-noise", "0.5",
                    "--attitude-noise", "1")
    assert code == 0, err
    record = json.loads((out / "captures.json").read_text())
    assert record["captures"], record["missed"]
    offsets = [np.linalg.norm(np.subtract(c["telemetry"]["position"], c["actual"]["position"]))
               for c in record["captures"]]
    assert 0.1 < np.median(offsets) < 2.5  # 0.5 m per axis
    assert record["settings"]["wind_mps"] == 4.0
    # the same flight again is up to date ... unless one of its images has gone
    again = ["--wind", "4", "--gnss-noise", "0.5", "--attitude-noise", "1"]
    before = (out / "captures.json").stat().st_mtime_ns
    assert fly(capsys, plan_dir / "plan.json", out, *again)[0] == 0
    assert (out / "captures.json").stat().st_mtime_ns == before
    (out / record["captures"][0]["image"]).unlink()
    assert fly(capsys, plan_dir / "plan.json", out, *again)[0] == 0
    assert (out / "captures.json").stat().st_mtime_ns != before
    assert (out / record["captures"][0]["image"]).is_file()


def test_bad_viewpoints_are_skipped_and_the_flight_goes_on(tmp_path, capsys, plan_dir):
    plan = json.loads((plan_dir / "plan.json").read_text())
    good = plan["viewpoints"][0]
    inside = {**good, "id": 900, "position": [0.0, 0.0, 0.5]}
    too_low = {**good, "id": 901, "position": [3.0, 0.0, 0.05]}
    plan["viewpoints"] = [good, inside, too_low]
    plan["scene"] = {**plan["scene"], "scene_json": str((plan_dir / plan["scene"]["scene_json"])
                                                       .resolve())}
    path = tmp_path / "plan.json"
    path.write_text(json.dumps(plan))
    code, err = fly(capsys, path, tmp_path / "f", "--calm")
    assert code == 0, err
    record = json.loads((tmp_path / "f" / "captures.json").read_text())
    reasons = {s["viewpoint_id"]: s["reason"] for s in record["skipped"]}
    assert "inside the target" in reasons[900] and "below the minimum" in reasons[901]
    assert [c["viewpoint_id"] for c in record["captures"]] == [good["id"]]
    assert "viewpoint 900" in err and "viewpoint 901" in err


def test_a_viewpoint_that_never_settles_is_missed_not_hung(tmp_path, capsys, plan_dir):
    from vpsim.core.settings import FlySettings
    from vpsim.fly.stage import run_flight

    settings = FlySettings(image_scale=0.12, wind_mps=0, gust_mps=0, gnss_noise_m=0,
                           attitude_noise_deg=0, settle_position_m=1e-9, settle_pixels=0.0,
                           capture_timeout_s=1.0)
    start = time.perf_counter()
    record = json.loads(run_flight(plan_dir / "plan.json", tmp_path / "m", settings).read_text())
    assert record["captures"] == []
    assert len(record["missed"]) == json.loads((plan_dir / "plan.json").read_text())[
        "n_viewpoints"]
    assert all("did not settle" in m["reason"] for m in record["missed"])
    assert time.perf_counter() - start < 60


@pytest.mark.parametrize("content, needle", [
    (None, "no such file"),
    ("{not json", "expected a plan.json"),
    ('{"schema": "vpsim.captures/1"}', "got a flight's captures.json"),
    ('{"schema": "vpsim.plan/1", "viewpoints": []}', "lacks"),
])
def test_bad_plans_exit_2_with_one_line(tmp_path, capsys, content, needle):
    path = tmp_path / "plan.json"
    if content is not None:
        path.write_text(content)
    code, err = fly(capsys, path, tmp_path / "out")
    assert code == 2
    assert len(err.strip().splitlines()) == 1 and needle in err and "plan.json" in err


def test_a_flight_killed_halfway_leaves_no_captures_json(tmp_path, plan_dir):
    out = tmp_path / "killed"
    cmd = [sys.executable, "-m", "vpsim.cli", "-q", "fly", str(plan_dir / "plan.json"), "-o",
           str(out), *SMALL, "--calm"]
    proc = subprocess.Popen(cmd, cwd=ROOT, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    deadline = time.time() + 60
    while time.time() < deadline and not list((out / "images").glob("vp_*")):
        time.sleep(0.05)
    os.kill(proc.pid, signal.SIGKILL)
    proc.wait()
    assert list((out / "images").glob("vp_*")), "the flight never started capturing"
    assert not (out / "captures.json").exists()
    assert not [p for p in out.rglob("*") if p.is_file() and not p.name.startswith(".")
                and p.suffix == ".part"]
    # started again, it completes
    assert subprocess.run(cmd, cwd=ROOT, capture_output=True).returncode == 0
    record = json.loads((out / "captures.json").read_text())
    assert record["summary"]["n_missed"] == 0


def test_a_flight_that_cannot_write_its_images_stops_cleanly(tmp_path, capsys, box_plan,
                                                             caplog, monkeypatch):
    """A folder where an image cannot be written (here images/ is a file): `vpsim fly` exits
    2 with one line naming it; the flight's progress bar and the simulation are closed."""
    import pybullet
    from tqdm import tqdm

    from vpsim.core.settings import FlySettings
    from vpsim.fly.stage import run_flight

    out = tmp_path / "flight"
    out.mkdir()
    (out / "images").write_text("a file, not a folder")
    caplog.set_level(logging.INFO, logger="vpsim.core.progress")  # the bar is drawn ...
    monkeypatch.setattr(sys.stderr, "isatty", lambda: True)  # ... as on a terminal

    def connected() -> int:
        return sum(pybullet.isConnected(client) for client in range(64))

    before = connected()
    with pytest.raises(OSError) as caught:  # (its traceback holds the flight's frames)
        run_flight(box_plan, out, FlySettings(image_scale=0.1))
    assert not list(tqdm._instances)  # the bar was closed
    assert connected() == before
    del caught
    assert not (out / "captures.json").exists()
    monkeypatch.undo()
    capsys.readouterr()
    code = main(["-q", "fly", str(box_plan), "-o", str(out)])
    err = capsys.readouterr().err.strip()
    assert code == 2 and len(err.splitlines()) == 1, err
    assert f"cannot use {out / 'images'}: File exists" in err


def test_a_sun_below_the_horizon_warns_and_the_flight_is_lit_by_the_sky(tmp_path, capsys,
                                                                          plan_dir):
    """--sun-time at midnight (Greenwich, midwinter): one warning, the flight goes on, the
    sun's position is recorded as the solar-position library gives it, and the images are
    lit by the sky alone: not black, and darker than the same flight under a sun 40 deg up
    (at the same fixed exposure)."""
    night, day = tmp_path / "night", tmp_path / "day"
    code, err = fly(capsys, plan_dir / "plan.json", night, "--calm", "--conditions", "sunny",
                    "--sun-time", "51.48,0.0,2026-12-22T00:00:00", "--png",
                    "--exposure", "fixed")
    assert code == 0, err
    assert err.count("below the horizon") == 1
    conditions = json.loads((night / "captures.json").read_text())["conditions"]
    assert conditions["sun_elevation_deg"] < -50  # 90 - 51.5 - 23.4 below, at midnight
    assert fly(capsys, plan_dir / "plan.json", day, "--calm", "--conditions", "sunny",
               "--sun", "180,40", "--png", "--exposure", "fixed")[0] == 0
    lit = {}
    for name, folder in (("night", night), ("day", day)):
        masks = sorted((folder / "masks").glob("*.png"))
        target = [cv2.imread(str(m), cv2.IMREAD_GRAYSCALE) > 0 for m in masks]
        grey = [cv2.imread(str(folder / "images" / (m.stem + ".png")), cv2.IMREAD_GRAYSCALE)
                for m in masks]
        lit[name] = np.mean([g[t].mean() for g, t in zip(grey, target, strict=True)
                             if t.any()])
    assert 20 < lit["night"] < lit["day"]
