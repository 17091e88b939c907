"""The inspection verdict on a hand-made flight: two images of a box, one of them half hidden
by an occluder the plan did not know about; the flight's real capture (render, patch pixels)
at set poses, then the evaluation's chain."""

import json
from pathlib import Path
from types import SimpleNamespace

import numpy as np
import pybullet
import pytest
import trimesh

from vpsim.core import artifacts
from vpsim.core.camera import look_rotations
from vpsim.core.records import CapturesRecord, PlanRecord, SceneRecord
from vpsim.core.settings import FlySettings, SceneSettings
from vpsim.eval.metrics import inspection_chain
from vpsim.eval.stage import _flown_claim, run_evaluation
from vpsim.fly.control import QuadParams
from vpsim.fly.patch_pixels import read_patch_pixels
from vpsim.fly.session import FlightSession, flight_outputs
from vpsim.fly.tour import load_plan
from vpsim.scene.stage import build_scene

POSES = {0: ([2.0, 0.0, 0.5], [-1.0, 0.0, 0.0]),  # looks at the +x face, its y < 0 half hidden
         1: ([-2.0, 0.0, 0.5], [1.0, 0.0, 0.0])}  # looks at the -x face, nothing in the way


def grid_box_patches() -> trimesh.Trimesh:
    """The 1 m box resting on z = 0 as 160 patches: its five upper faces, each a 4 x 4 grid
    of squares split in two, so that no patch straddles a face's midlines."""
    box = trimesh.creation.box([1.0, 1.0, 1.0])
    vertices, faces = trimesh.remesh.subdivide(*trimesh.remesh.subdivide(box.vertices,
                                                                         box.faces))
    mesh = trimesh.Trimesh(vertices + [0.0, 0.0, 0.5], faces, process=False)
    return trimesh.Trimesh(mesh.vertices, mesh.faces[mesh.face_normals[:, 2] > -0.5],
                           process=False)


@pytest.fixture(scope="module")
def flown(tmp_path_factory) -> dict:
    root = tmp_path_factory.mktemp("inspection")
    (root / "box.ply").write_bytes(trimesh.creation.box([1.0, 1.0, 1.0]).export(file_type="ply"))
    scene_dir = root / "scene"
    build_scene(root / "box.ply", scene_dir, SceneSettings(patches=200, texture_size=256))
    patches = grid_box_patches()
    (scene_dir / "patches.ply").write_bytes(patches.export(file_type="ply"))
    record = SceneRecord.read(scene_dir)
    record.outputs = artifacts.output_digests(scene_dir, [scene_dir / n for n in record.outputs])
    record.write(scene_dir / "scene.json")

    normals = patches.face_normals
    centroids = patches.triangles_center
    claimed = np.abs(normals[:, 0]) > 0.5  # the two faces the cameras look at
    rotations = look_rotations(np.array([d for _, d in POSES.values()], float))
    viewpoints = [{"id": i, "position": p, "direction": d,
                   "cam_from_world": {"R": r.tolist(), "t": (-r @ p).tolist()}}
                  for (i, (p, d)), r in zip(POSES.items(), rotations, strict=True)]
    plan = {"schema": "vpsim.plan/1", "method": "sampling", "gamma": 1, "seed": 0,
            "scene": {"name": "box", "scene_json": "../scene/scene.json",
                      "mesh": "../scene/target.ply", "patches": "../scene/patches.ply",
                      "n_patches": len(patches.faces)},
            "camera": {"width": 320, "height": 240, "fx": 300.0, "fy": 300.0, "cx": 159.5,
                       "cy": 119.5},
            "constraints": {"fod_min_m": 0.5, "fod_max_m": 4.0, "max_incidence_deg": 70.0,
                            "min_altitude_m": 0.2},
            "requirement": {"kind": "views"},
            "coverage": float(claimed.mean()), "patch_counts": claimed.astype(int).tolist(),
            "viewpoints": viewpoints}
    (root / "plan").mkdir()
    plan_path = root / "plan" / "plan.json"
    plan_path.write_text(json.dumps(plan))

    flight = root / "flight"
    loaded = load_plan(plan_path)
    session = FlightSession(loaded, flight, FlySettings(), QuadParams())
    session.start(np.array([0.0, -3.0, 0.0]))
    captures = []
    try:
        client = session.renderer.client
        shape = pybullet.createVisualShape(pybullet.GEOM_BOX, halfExtents=[0.025, 1.0, 1.5],
                                           physicsClientId=client)
        occluder = pybullet.createMultiBody(baseVisualShapeIndex=shape,
                                            basePosition=[1.0, -1.0, 0.5],
                                            physicsClientId=client)
        for view in loaded.views:
            pose = viewpoints[view.id]["cam_from_world"]
            session.world.camera_pose = lambda pose=pose: (np.array(pose["R"]),
                                                           np.array(pose["t"]))
            captures.append(session.capture(view))
            pybullet.removeBody(occluder, physicsClientId=client)  # only the first is hidden
            occluder = -1
    finally:
        session.close()
    record = CapturesRecord(plan="../plan/plan.json", camera=loaded.intrinsics.to_json(),
                            captures=captures)
    record.outputs = flight_outputs(flight, record)
    record.write(flight / "captures.json")

    recon = root / "recon"
    recon.mkdir()
    points, _ = trimesh.sample.sample_surface(patches, 40_000, seed=3)
    (recon / "points.ply").write_bytes(trimesh.PointCloud(points).export(file_type="ply"))
    (recon / "summary.json").write_text(json.dumps({
        "schema": "vpsim.recon/1", "flight": "../flight", "n_images": 2, "registered": 2,
        "registered_names": ["vp_0000.png", "vp_0001.png"], "unregistered_names": [],
        "missing_images": [], "failure": None}))
    metrics = run_evaluation(plan_path, recon, root / "eval", 0.02, samples=20_000)
    hidden = claimed & (normals[:, 0] > 0.5) & (centroids[:, 1] < 0.0)
    return {"root": root, "metrics": json.loads(metrics.read_text()), "claimed": claimed,
            "plus_x": normals[:, 0] > 0.5, "hidden": hidden, "n": len(patches.faces)}


def test_the_occluded_image_shows_none_of_the_hidden_patches(flown: dict) -> None:
    root, n = flown["root"], flown["n"]
    record = CapturesRecord.read(root / "flight")
    assert [c.patches for c in record.captures] == ["patches/vp_0000.npy", "patches/vp_0001.npy"]
    assert set(record.outputs) >= {"patches/vp_0000.npy", "patches/vp_0001.npy"}
    pixels = [read_patch_pixels(root / "flight" / c.patches, n) for c in record.captures]
    hidden, plus_x = flown["hidden"], flown["plus_x"]
    minus_x = flown["claimed"] & ~plus_x
    assert hidden.sum() == 16 and np.all(pixels[0][hidden] == 0)
    # the rest of the +x face in the first image, the -x face in the second: each patch
    # 1/32 of a face of ~ 200 x 200 px
    assert np.all(pixels[0][plus_x & ~hidden] > 500)
    assert np.all(pixels[1][minus_x] > 500) and np.all(pixels[1][plus_x] == 0)


def test_the_verdict_marks_exactly_the_occluded_patches(flown: dict) -> None:
    m, root = flown["metrics"], flown["root"]
    rows = {int(r["patch_id"]): r for r in _csv(root / "eval" / "patches.csv")}
    inspected = np.array([rows[i]["inspected"] == "1" for i in range(flown["n"])])
    flown_claimed = np.array([rows[i]["flown_claimed"] == "1" for i in range(flown["n"])])
    assert np.array_equal(flown_claimed, flown["claimed"])  # the plan knew no occluder
    assert np.array_equal(flown["claimed"] & ~inspected, flown["hidden"])
    assert not np.any(inspected & ~flown["claimed"])  # the other faces are edge-on or unseen
    ins = m["inspection"]
    assert ins["headline"] == "inspection"
    assert ins["lost_ids"]["not_inspected"] == np.flatnonzero(flown["hidden"]).tolist()
    assert ins["lost"] == {"not_flown": 0, "not_inspected": 16, "not_realised": 0}
    assert m["flown_claimed_coverage"] == pytest.approx(flown["claimed"].mean())
    assert m["inspected_coverage"] == pytest.approx(inspected.mean())


def test_the_chain_is_monotone_and_the_report_shows_it(flown: dict) -> None:
    m = flown["metrics"]
    chain = m["inspection"]["chain"]
    assert chain == {"claimed": 64, "flown": 64, "inspected": 48, "realised": 48}
    assert m["claimed_coverage"] >= m["flown_claimed_coverage"] >= m["inspected_coverage"]
    html = (flown["root"] / "eval" / "report.html").read_text()
    headline = html[html.index('id="headline"'):]
    assert headline.index("the images inspected") < headline.index('id="reconstruction-headline"')
    assert "inspected \N{RIGHTWARDS ARROW} realised" in html
    verdict = html[html.index('id="verdict"'):].split("</p>")[0]
    assert "16 not visible in the images" in verdict
    assert "The link that lost the most: <b>not visible in the images</b>" in verdict


def test_inspection_chain_counts_each_link_on_the_survivors_of_the_last() -> None:
    claimed = np.array([1, 1, 1, 1, 0], bool)
    flown = np.array([1, 1, 1, 0, 1], bool)
    inspected = np.array([1, 0, 1, 1, 1], bool)
    realised = np.array([0, 1, 1, 1, 1], bool)
    chain = inspection_chain(claimed, flown, inspected, realised)
    assert {k: chain[k] for k in ("claimed", "flown", "inspected", "realised")} == \
        {"claimed": 4, "flown": 3, "inspected": 2, "realised": 1}
    assert chain["lost_ids"] == {"not_flown": [3], "not_inspected": [1], "not_realised": [0]}
    unmeasured = inspection_chain(claimed, flown, None, realised)
    assert unmeasured["inspected"] is None and unmeasured["lost"]["not_inspected"] is None
    assert unmeasured["realised"] == 2 and unmeasured["lost_ids"]["not_realised"] == [0]


def test_the_flown_claim_at_the_planned_poses_is_the_plan_s_claim(box_plan: Path) -> None:
    plan = PlanRecord.read(box_plan)
    meshes = SimpleNamespace(**{k: trimesh.load(box_plan / getattr(plan.scene, name),
                                                process=False)
                                for k, name in (("target", "mesh"), ("patches", "patches"))})
    rotations = np.array([v.cam_from_world["R"] for v in plan.viewpoints])
    translations = np.array([v.cam_from_world["t"] for v in plan.viewpoints])
    counts = _flown_claim(plan, meshes, rotations, translations, plan.gamma)
    assert counts.tolist() == plan.patch_counts
    fewer = _flown_claim(plan, meshes, rotations[1:], translations[1:], plan.gamma)
    assert np.all(fewer <= counts) and fewer.sum() < counts.sum()


def _csv(path: Path) -> list[dict]:
    import csv

    with open(path, newline="") as handle:
        return list(csv.DictReader(handle))
