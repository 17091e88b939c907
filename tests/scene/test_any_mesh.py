"""Meshes nobody made for vpsim through the scene stage: part soups, overlapping and enclosed
parts, parts of wildly different face sizes, a huge mesh, a mesh with its own texture files."""

from __future__ import annotations

import json
import logging
import math
from pathlib import Path

import numpy as np
import pybullet
import pytest
import trimesh
from mesh_builders import (
    cavity_box,
    convex_pieces_figure,
    multi_scale_parts,
    overlapping_boxes,
    site_soup,
    subdivided_sphere,
    write_textured_obj,
)
from PIL import Image

from vpsim.cli import main
from vpsim.core.camera import Intrinsics, poses
from vpsim.core.errors import InputError
from vpsim.core.settings import SceneSettings
from vpsim.fly.sim.render import Renderer
from vpsim.scene import remesh
from vpsim.scene.stage import build_scene, load_scene


def _build(mesh: trimesh.Trimesh, folder: Path, patches: int, **settings) -> dict:
    path = folder / "mesh.ply"
    mesh.export(path)
    out = build_scene(path, folder / "scene", SceneSettings(patches=patches, texture_size=256,
                                                            **settings))
    return json.loads(out.read_text())


def _assert_patch_targets(info: dict) -> None:
    patches = info["patches"]
    n, requested = patches["n_patches"], patches["requested"]
    assert abs(n - requested) <= 0.1 * requested, (n, requested)
    assert patches["area_cv"] <= 0.5
    assert patches["mean_min_angle_deg"] >= 40.0
    assert patches["sliver_share"] < 0.01
    assert patches["meets_targets"] and patches["shortfalls"] == []
    # what the stage recorded is what it wrote
    scene = load_scene(Path(info["_folder"]))
    quality = remesh.triangle_quality(scene.patches.vertices, scene.patches.faces)
    assert quality["area_cv"] == pytest.approx(patches["area_cv"])
    assert scene.n_patches == n


@pytest.mark.parametrize("name, build, patches", [
    ("site soup", lambda: site_soup(n_boxes=1200, n_triangles=800), 800),
    ("convex pieces", lambda: convex_pieces_figure(), 1000),
    ("parts 1000x apart in face size", multi_scale_parts, 600),
])
def test_any_topology_reaches_the_patch_targets(tmp_path: Path, name: str, build, patches: int
                                                ) -> None:
    info = _build(build(), tmp_path, patches)
    info["_folder"] = str(tmp_path / "scene")
    _assert_patch_targets(info)
    record = info["patches"]
    distance = record["distance_to_target_m"]
    assert 0 <= distance["median"] <= distance["p90"] <= distance["max"]
    if record["path"] == "proxy":
        assert record["why"] and record["proxy"]["offset_m"] > 0
        # the proxy lies about its offset off the target, never farther than a patch edge or so
        assert distance["median"] <= 1.5 * record["proxy"]["offset_m"]
        assert distance["max"] <= 2.0 * record["edge_length_m"]


def test_part_soup_takes_the_proxy_path_and_drops_what_is_inside(tmp_path: Path) -> None:
    info = _build(site_soup(n_boxes=1200, n_triangles=800), tmp_path, 800)
    assert info["patches"]["path"] == "proxy"
    assert any("separate parts" in why for why in info["patches"]["why"])
    hidden = info["hidden"]
    assert hidden["n_faces"] > 1000  # overlapping boxes hide many faces
    assert hidden["area_m2"] == pytest.approx(hidden["enclosed_area_m2"]
                                              + hidden["below_ground_area_m2"])
    assert info["target"]["n_faces"] == info["repaired_faces"] - hidden["n_faces"]


def test_overlapping_boxes_drop_exactly_the_faces_inside_each_other(tmp_path: Path) -> None:
    mesh, inside = overlapping_boxes()
    info = _build(mesh, tmp_path, 400)
    assert info["hidden"]["n_faces"] == inside
    assert info["hidden"]["enclosed_faces"] == inside
    assert info["hidden"]["area_m2"] == pytest.approx(inside * 0.125)
    target = trimesh.load(tmp_path / "scene" / "target.ply", process=False)
    assert len(target.faces) == info["repaired_faces"] - inside


def test_sealed_cavity_is_dropped_and_the_rest_patched_directly(tmp_path: Path) -> None:
    mesh, n_cavity = cavity_box()
    info = _build(mesh, tmp_path, 400)
    assert info["hidden"]["n_faces"] == n_cavity
    assert info["patches"]["path"] == "direct"
    info["_folder"] = str(tmp_path / "scene")
    _assert_patch_targets(info)
    scene = load_scene(tmp_path / "scene")
    # nothing of the patches lies in the cavity (1..2 m cube inside the 3 m box)
    c = scene.patch_centroids - scene.patch_centroids.min(axis=0)
    assert not np.any(np.all((c > 1.05) & (c < 1.95), axis=1))


def test_a_huge_mesh_lands_on_the_patch_count(tmp_path: Path) -> None:
    info = _build(subdivided_sphere(300_000), tmp_path, 2000)
    assert info["target"]["n_faces"] >= 300_000
    assert abs(info["patches"]["n_patches"] - 2000) <= 200
    assert info["render"]["n_faces"] <= 2 * (info["render"]["atlas_size"] // 16) ** 2


def test_a_part_soup_is_decimated_to_fit_the_render_atlas(tmp_path: Path) -> None:
    soup = site_soup(n_boxes=1200, n_triangles=800)  # 15,200 faces of 2,000 parts
    info = _build(soup, tmp_path, 400)  # a 256^2 atlas holds 512 faces
    assert info["render"]["atlas_size"] == 256
    assert info["render"]["decimated_from"] == info["target"]["n_faces"]
    assert info["render"]["n_faces"] <= 512
    render = trimesh.load(tmp_path / "scene" / "render.obj", process=False, force="mesh")
    assert len(render.faces) == info["render"]["n_faces"]
    # decimated, the render mesh still spans the site
    assert np.allclose(render.bounds[:, :2], np.asarray(info["bounds"])[:, :2],
                       atol=0.1 * info["diagonal_m"])


@pytest.fixture()
def textured_obj(tmp_path: Path) -> Path:
    return write_textured_obj(tmp_path / "model")


def test_own_texture_files_survive_into_the_rendered_image(tmp_path: Path, textured_obj: Path
                                                           ) -> None:
    out = build_scene(textured_obj, tmp_path / "scene", SceneSettings(patches=200))
    info = json.loads(out.read_text())
    assert info["render"]["texture_source"] == "own"
    assert sorted(Path(p).name for p in info["source_files"]) == ["box.mtl", "checker.png"]
    scene = load_scene(tmp_path / "scene")
    client = pybullet.connect(pybullet.DIRECT)
    try:
        renderer = Renderer(client, scene, seed=0)
        k = Intrinsics(320, 240, 300.0, 300.0, 159.5, 119.5)
        position = np.array([2.0, -2.5, 1.5])
        look = np.array([0.0, 0.0, 0.5]) - position
        rot, t = poses(position[None], (look / np.linalg.norm(look))[None])
        frame = renderer.render(k, rot[0], t[0])
        renderer.close()
    finally:
        pybullet.disconnect(client)
    rgb = frame.rgb[frame.mask].astype(int)
    assert len(rgb) > 5000
    red = (rgb[:, 0] > rgb[:, 1] + 60) & (rgb[:, 0] > rgb[:, 2] + 60)
    blue = (rgb[:, 2] > rgb[:, 0] + 60) & (rgb[:, 2] > rgb[:, 1] + 60)
    # the checker's red and blue squares, lit and shaded, make up the target's pixels
    assert red.mean() > 0.2 and blue.mean() > 0.2 and (red | blue).mean() > 0.8


def test_the_input_hash_covers_the_texture_files(tmp_path: Path, textured_obj: Path) -> None:
    settings = SceneSettings(patches=200)
    first = json.loads(build_scene(textured_obj, tmp_path / "scene", settings).read_text())
    again = json.loads(build_scene(textured_obj, tmp_path / "scene", settings).read_text())
    assert again["input_hash"] == first["input_hash"]  # skipped: nothing changed
    image = np.asarray(Image.open(textured_obj.parent / "checker.png")).copy()
    Image.fromarray(255 - image).save(textured_obj.parent / "checker.png")
    changed = json.loads(build_scene(textured_obj, tmp_path / "scene", settings).read_text())
    assert changed["input_hash"] != first["input_hash"]
    (textured_obj.parent / "box.mtl").write_text("newmtl checker\nKd 1 1 1\n")
    no_map = json.loads(build_scene(textured_obj, tmp_path / "scene", settings).read_text())
    assert no_map["input_hash"] != changed["input_hash"]


def test_a_missing_texture_is_a_warning_and_the_procedural_texture_is_used(
        tmp_path: Path, textured_obj: Path, caplog: pytest.LogCaptureFixture) -> None:
    (textured_obj.parent / "checker.png").unlink()
    with caplog.at_level(logging.WARNING, logger="vpsim"):
        out = build_scene(textured_obj, tmp_path / "scene", SceneSettings(patches=200,
                                                                         texture_size=256))
    info = json.loads(out.read_text())
    assert info["render"]["texture_source"] == "procedural"
    assert info["missing_files"] == ["checker.png"]
    warnings = [r.getMessage() for r in caplog.records if r.levelno == logging.WARNING]
    assert any("box.mtl" in w and "checker.png" in w and "procedural" in w for w in warnings)
    # the scene keeps its name (the missing file's name once took its place)
    named = build_scene(textured_obj, tmp_path / "named", SceneSettings(patches=200,
                                                                        texture_size=256),
                        name="crate")
    assert info["name"] == "box" and json.loads(named.read_text())["name"] == "crate"


def _buried(tmp_path: Path) -> Path:
    """A box sunk below the ground but for one vertex (kept where it is)."""
    box = trimesh.creation.box(bounds=[[0, 0, -3], [2, 2, -1]])
    vertices = np.asarray(box.vertices).copy()
    vertices[np.argmax(vertices[:, 2])] = [2, 2, 0.01]
    path = tmp_path / "buried.ply"
    trimesh.Trimesh(vertices, box.faces, process=False).export(path)
    return path


def test_a_mesh_with_nothing_visible_is_bad_input(tmp_path: Path) -> None:
    with pytest.raises(InputError, match="nothing on the target can be seen"):
        build_scene(_buried(tmp_path), tmp_path / "scene",
                    SceneSettings(patches=100, keep_position=True))


def test_nothing_visible_exits_2_with_one_line(tmp_path: Path,
                                               capsys: pytest.CaptureFixture) -> None:
    path = _buried(tmp_path)
    code = main(["-q", "plan", str(path), "-o", str(tmp_path / "plan"), "--keep-position",
                 "--patches", "100"])
    err = capsys.readouterr().err.strip()
    assert code == 2
    assert len(err.splitlines()) == 1 and "buried.ply" in err and "seen" in err


def test_a_site_soup_plans_with_table_one_settings(tmp_path: Path) -> None:
    """The paper's Table I settings (gamma 1, FOD 1-100 m, 90 deg, 20 mm) on a Y-up soup."""
    soup = site_soup(n_boxes=300, n_triangles=300, size=60.0)
    soup.apply_transform(trimesh.transformations.rotation_matrix(-math.pi / 2, [1, 0, 0]))
    path = tmp_path / "site.obj"
    soup.export(path)
    code = main(["-q", "plan", str(path), "-o", str(tmp_path / "plan"), "--up", "y",
                 "--scale", "1", "--gamma", "1", "--fod", "1,100", "--max-incidence", "90",
                 "--focal-35mm", "20", "--patches", "500", "--candidates", "300",
                 "--iterations", "2"])
    assert code == 0
    plan = json.loads((tmp_path / "plan" / "plan.json").read_text())
    scene = json.loads((tmp_path / "plan" / "scene" / "scene.json").read_text())
    assert scene["patches"]["path"] == "proxy"
    surface = plan["scene"]["surface"]  # plan.json says what the patches are and what was dropped
    assert surface["path"] == "proxy" and surface["hidden_faces"] == scene["hidden"]["n_faces"] > 0
    assert surface["hidden_area_m2"] == pytest.approx(scene["hidden"]["area_m2"])
    assert surface["distance_to_target_m"]["median"] > 0
    assert abs(plan["scene"]["n_patches"] - 500) <= 50
    assert plan["coverage"] > 0.9
    assert len(plan["viewpoints"]) > 0


ODD_MESHES = {
    "one triangle": ([[0, 0, 0], [1, 0, 0], [0, 0, 1]], [[0, 1, 2]]),
    "a plate on the ground, facing up": ([[0, 0, 0], [1, 0, 0], [1, 1, 0], [0, 1, 0]],
                                         [[0, 1, 2], [0, 2, 3]]),
    "a sliver": ([[0, 0, 0], [10, 0, 0], [5, 1e-7, 0.5]], [[0, 1, 2]]),
    "a non-manifold fan": ([[0, 0, 0], [1, 0, 0], [0, 0, 1], [0, 1, 0], [0, -1, 0], [1, 1, 1]],
                           [[0, 1, 2], [0, 1, 3], [0, 1, 4], [0, 1, 5]]),
}


@pytest.mark.parametrize("patches", [50, 600])
@pytest.mark.parametrize("name", [*ODD_MESHES, "random triangles", "five copies of a box"])
def test_odd_meshes_give_patches_or_one_clear_error(tmp_path: Path, name: str, patches: int
                                                    ) -> None:
    rng = np.random.default_rng(0)
    if name == "random triangles":
        mesh = trimesh.Trimesh(rng.uniform(0, 10, (300, 3)), rng.integers(0, 300, (200, 3)))
    elif name == "five copies of a box":
        mesh = trimesh.util.concatenate([trimesh.creation.box()] * 5)
    else:
        mesh = trimesh.Trimesh(*ODD_MESHES[name])
    try:
        info = _build(mesh, tmp_path, patches)
    except InputError as exc:  # bad input is fine, named and on one line; nothing else is
        assert "mesh.ply" in str(exc) and "\n" not in str(exc)
        return
    assert info["patches"]["n_patches"] > 0
    assert (tmp_path / "scene" / "patches.ply").is_file()
