"""The scene stage: loading, normalising, repairing, ground faces, artifacts (vpsim.scene.loading,
repair and stage)."""

from __future__ import annotations

import json
import time
from pathlib import Path

import numpy as np
import pytest
import trimesh
from PIL import Image

from vpsim.core.errors import InputError
from vpsim.core.settings import SceneSettings
from vpsim.scene.loading import load_mesh, normalise
from vpsim.scene.stage import SCENE_SCHEMA, build_scene, load_scene, triangle_frames

FAST = dict(patches=200, texture_size=256)


def patch_normals(scene) -> np.ndarray:
    """The unit outward normals (N, 3) of a scene's patches."""
    return triangle_frames(scene.patch_corners)[1]


def y_up_box() -> trimesh.Trimesh:
    """A 1 x 2 x 3 box (x, y, z extents), off centre: Y-up means it is 2 tall and 3 deep."""
    box = trimesh.creation.box([1.0, 2.0, 3.0])
    box.apply_translation([5.0, 7.0, -4.0])
    return box


def write_mesh(mesh: trimesh.Trimesh, path: Path) -> Path:
    data = mesh.export(file_type=path.suffix[1:])
    path.write_bytes(data if isinstance(data, bytes) else data.encode())
    return path


@pytest.mark.parametrize("suffix", [".obj", ".ply", ".stl", ".off", ".glb"])
def test_formats_load_and_y_up_is_normalised(tmp_path: Path, suffix: str) -> None:
    path = write_mesh(y_up_box(), tmp_path / f"box{suffix}")
    mesh = load_mesh(path)
    assert mesh.area == pytest.approx(22.0)
    world, transform, scale = normalise(mesh, SceneSettings(up="y"), path)
    lo, hi = world.bounds
    assert scale == 1.0
    assert np.allclose(hi - lo, [1.0, 3.0, 2.0])  # source y (2) is world z
    assert lo[2] == pytest.approx(0.0)
    assert np.allclose((lo[:2] + hi[:2]) / 2, 0.0)
    # right-handed: source +Y -> world +Z, source +Z -> world -Y
    r = transform[:3, :3]
    assert np.allclose(r @ [0, 1, 0], [0, 0, 1]) and np.allclose(r @ [0, 0, 1], [0, -1, 0])
    assert np.linalg.det(r) == pytest.approx(1.0)
    assert np.allclose(trimesh.transform_points(mesh.vertices, transform), world.vertices)


def test_x_up(tmp_path: Path) -> None:
    path = write_mesh(y_up_box(), tmp_path / "box.ply")
    world, transform, _ = normalise(load_mesh(path), SceneSettings(up="x"), path)
    assert np.allclose(np.ptp(world.vertices, axis=0), [3.0, 2.0, 1.0])
    assert np.allclose(transform[:3, :3] @ [1, 0, 0], [0, 0, 1])
    assert np.linalg.det(transform[:3, :3]) == pytest.approx(1.0)


def test_height_and_scale(tmp_path: Path) -> None:
    path = write_mesh(y_up_box(), tmp_path / "box.stl")
    mesh = load_mesh(path)
    world, _, scale = normalise(mesh, SceneSettings(height=1.68), path)
    assert np.ptp(world.vertices[:, 2]) == pytest.approx(1.68)
    assert scale == pytest.approx(1.68 / 3.0)
    world, _, scale = normalise(mesh, SceneSettings(scale=0.001), path)
    assert np.allclose(np.ptp(world.vertices, axis=0), [0.001, 0.002, 0.003])
    assert scale == 0.001


def test_keep_position(tmp_path: Path) -> None:
    box = trimesh.creation.box([1.0, 2.0, 3.0])
    box.apply_translation([5.0, 7.0, -1.0])
    path = write_mesh(box, tmp_path / "box.ply")
    world, transform, _ = normalise(load_mesh(path), SceneSettings(keep_position=True), path)
    assert np.allclose(world.bounds, [[4.5, 6.0, -2.5], [5.5, 8.0, 0.5]])
    assert np.allclose(transform, np.eye(4))


def test_warns_about_units(tmp_path: Path, caplog: pytest.LogCaptureFixture) -> None:
    path = write_mesh(y_up_box(), tmp_path / "box.ply")
    normalise(load_mesh(path), SceneSettings(scale=1e4), path)
    assert "--scale" in caplog.text


BAD = {
    "missing.obj": None,
    "empty.obj": b"",
    "junk.ply": bytes(range(256)) * 4,
    "words.obj": b"hello, I am not a mesh\n",
    "points.obj": b"v 0 0 0\nv 1 0 0\nv 0 1 0\n",
    "nan.obj": b"v 0 0 0\nv 1 0 0\nv nan 1 0\nf 1 2 3\n",
    "inf.obj": b"v 0 0 0\nv 1 0 0\nv inf 1 0\nf 1 2 3\n",
    "flat.obj": b"v 0 0 0\nv 1 0 0\nv 2 0 0\nf 1 2 3\n",
    "mesh.txt": b"v 0 0 0\nv 1 0 0\nv 0 1 0\nf 1 2 3\n",
}


@pytest.mark.parametrize("name", sorted(BAD))
def test_bad_input_raises_input_error(tmp_path: Path, name: str) -> None:
    path = tmp_path / name
    if BAD[name] is not None:
        path.write_bytes(BAD[name])
    with pytest.raises(InputError) as info:
        build_scene(path, tmp_path / "out", SceneSettings(**FAST))
    message = str(info.value)
    assert name in message and "\n" not in message
    assert not (tmp_path / "out" / "scene.json").exists()


def test_specific_messages(tmp_path: Path) -> None:
    expected = {
        "missing.obj": "no such file",
        "empty.obj": "empty",
        "junk.ply": "not a readable",
        "points.obj": "no triangles",
        "nan.obj": "NaN or infinite",
        "flat.obj": "zero area",
        "mesh.txt": "unsupported",
    }
    for name, words in expected.items():
        path = tmp_path / name
        if BAD[name] is not None:
            path.write_bytes(BAD[name])
        with pytest.raises(InputError, match=words):
            load_mesh(path)


def test_below_ground_with_keep_position(tmp_path: Path) -> None:
    path = write_mesh(y_up_box(), tmp_path / "sunk.ply")  # z in [-5.5, -2.5]
    with pytest.raises(InputError, match="below the ground") as info:
        build_scene(path, tmp_path / "out", SceneSettings(keep_position=True, **FAST))
    assert "sunk.ply" in str(info.value)


def test_repairs_are_done_and_reported(tmp_path: Path) -> None:
    sphere = trimesh.creation.icosphere(2)
    faces = sphere.faces.copy()
    faces[::7] = faces[::7, ::-1]  # inconsistent winding
    soup = trimesh.Trimesh(
        sphere.vertices[faces].reshape(-1, 3),
        np.arange(3 * len(faces)).reshape(-1, 3),
        process=False,
    )
    path = tmp_path / "soup.ply"
    path.write_bytes(trimesh.exchange.ply.export_ply(soup, encoding="binary"))
    info = json.loads(build_scene(path, tmp_path / "out", SceneSettings(**FAST)).read_text())
    repairs = " | ".join(info["repairs"])
    assert f"merged {3 * len(faces) - len(sphere.vertices)} duplicate vertices" in repairs
    assert f"fixed winding of {len(faces[::7])} faces" in repairs
    scene = load_scene(tmp_path / "out")
    assert scene.target.is_watertight and scene.target.is_winding_consistent
    assert scene.target.volume > 0
    assert info["target"]["watertight"] is True


def test_inside_out_mesh_is_inverted(tmp_path: Path) -> None:
    sphere = trimesh.creation.icosphere(2)
    sphere.invert()
    path = write_mesh(sphere, tmp_path / "inside_out.ply")
    info = json.loads(build_scene(path, tmp_path / "out", SceneSettings(**FAST)).read_text())
    assert any("fixed normals" in r for r in info["repairs"])
    scene = load_scene(tmp_path / "out")
    outward = np.einsum(
        "ij,ij->i", patch_normals(scene), scene.patch_centroids - scene.patch_centroids.mean(axis=0)
    )
    assert np.all(outward > 0)


def test_degenerate_and_duplicate_faces_are_removed(tmp_path: Path) -> None:
    box = trimesh.creation.box()
    v = np.vstack([box.vertices, [[3.0, 3.0, 3.0]]])
    f = np.vstack([box.faces, box.faces[:2], [[0, 0, 1]], [[0, 1, 1]]])
    path = tmp_path / "dirty.ply"
    path.write_bytes(trimesh.exchange.ply.export_ply(trimesh.Trimesh(v, f, process=False)))
    info = json.loads(build_scene(path, tmp_path / "out", SceneSettings(**FAST)).read_text())
    assert "removed 2 degenerate faces" in info["repairs"]
    assert "removed 2 duplicate faces" in info["repairs"]
    assert "removed 1 unreferenced vertices" in info["repairs"]
    assert info["target"]["n_faces"] == 12


def test_ground_contact_faces_are_removed(tmp_path: Path) -> None:
    path = write_mesh(trimesh.creation.box([2.0, 2.0, 1.0]), tmp_path / "box.obj")
    info = json.loads(build_scene(path, tmp_path / "out", SceneSettings(**FAST)).read_text())
    assert info["patches"]["ground_faces_removed"] == 2
    scene = load_scene(tmp_path / "out")
    assert len(scene.target.faces) == 12  # the target keeps them
    down = patch_normals(scene)[:, 2] < -0.9
    assert not down.any()
    top = (patch_normals(scene)[:, 2] > 0.9) & np.isclose(scene.patch_centroids[:, 2], 1.0)
    assert scene.patches.area_faces[top].sum() == pytest.approx(4.0)
    assert scene.patches.area_faces.sum() == pytest.approx(12.0)  # 4 sides + top
    assert not scene.patches.is_watertight


def test_scene_folder_contents_and_round_trip(tmp_path: Path) -> None:
    path = write_mesh(trimesh.creation.icosphere(3), tmp_path / "ball.off")
    out = tmp_path / "scene"
    json_path = build_scene(path, out, SceneSettings(patches=300, texture_size=256), name="ball")
    assert json_path == out / "scene.json"
    info = json.loads(json_path.read_text())
    assert info["schema"] == SCENE_SCHEMA and info["name"] == "ball"
    assert (out / info["source"]).resolve() == path.resolve()
    for name in ["target.ply", "patches.ply", "render.obj", "render.mtl", "texture.png"]:
        assert (out / name).is_file()
    assert not list(out.glob(".*part"))  # no half-written files left
    assert info["render"]["texture_source"] == "procedural"
    assert info["patches"]["requested"] == 300
    assert abs(info["patches"]["n_patches"] - 300) <= 30
    assert info["patches"]["path"] == "direct"
    distance = info["patches"]["distance_to_target_m"]
    assert distance["median"] <= distance["p90"] <= distance["max"] < 0.05
    assert info["hidden"]["n_faces"] == 0
    assert np.allclose(info["bounds"], [[-1, -1, 0], [1, 1, 2]], atol=1e-6)
    assert info["diagonal_m"] == pytest.approx(np.sqrt(12))
    assert np.array(info["transform"]).shape == (4, 4)
    # the 1,280 faces do not fit a 256^2 atlas: the render mesh is decimated to fit
    assert info["render"]["atlas_size"] == 256 and info["render"]["decimated_from"] == 1280
    assert Image.open(out / "texture.png").size == (256, 256)
    scene = load_scene(out)
    again = load_scene(json_path)
    assert np.array_equal(scene.patch_corners, again.patch_corners)
    assert scene.patch_corners.shape == (scene.n_patches, 3, 3)
    assert np.allclose(np.linalg.norm(patch_normals(scene), axis=1), 1.0)
    assert scene.patches.area_faces.sum() == pytest.approx(info["patches"]["area_m2"])
    assert scene.patch_corners.dtype == np.float64
    # the order in the file is the stage's order: compare with a raw read of the binary PLY
    raw = _read_binary_ply(out / "patches.ply")
    assert np.array_equal(raw, scene.patch_corners)
    # the render mesh loads with its UVs
    render = trimesh.load(out / "render.obj", process=False, force="mesh")
    assert render.visual.uv is not None and len(render.faces) == info["render"]["n_faces"]


def _read_binary_ply(path: Path) -> np.ndarray:
    """Corners (F, 3, 3) of a binary little-endian PLY with float vertices, int faces."""
    data = path.read_bytes()
    end = data.index(b"end_header\n") + len(b"end_header\n")
    header = data[:end].decode().splitlines()
    types = {"float": "<f4", "double": "<f8", "int": "<i4", "uint": "<u4", "uchar": "u1"}
    n_v = n_f = 0
    v_fields: list[tuple[str, str]] = []
    f_types = ("u1", "<i4")
    section = None
    for line in header:
        parts = line.split()
        if parts[:2] == ["element", "vertex"]:
            n_v, section = int(parts[2]), "v"
        elif parts[:2] == ["element", "face"]:
            n_f, section = int(parts[2]), "f"
        elif parts[0] == "property" and section == "v":
            v_fields.append((parts[2], types[parts[1]]))
        elif parts[0] == "property" and section == "f" and parts[1] == "list":
            f_types = (types[parts[2]], types[parts[3]])
    vdt = np.dtype(v_fields)
    vertices = np.frombuffer(data, dtype=vdt, count=n_v, offset=end)
    xyz = np.stack([vertices["x"], vertices["y"], vertices["z"]], axis=1).astype(np.float64)
    fdt = np.dtype([("n", f_types[0]), ("i", f_types[1], (3,))])
    faces = np.frombuffer(data, dtype=fdt, count=n_f, offset=end + n_v * vdt.itemsize)
    assert np.all(faces["n"] == 3)
    return xyz[faces["i"]]


def test_second_build_is_skipped(tmp_path: Path) -> None:
    path = write_mesh(trimesh.creation.icosphere(3), tmp_path / "ball.ply")
    out = tmp_path / "scene"
    settings = SceneSettings(patches=300, texture_size=256)
    first = build_scene(path, out, settings)
    stamp = first.stat().st_mtime_ns
    t0 = time.perf_counter()
    second = build_scene(path, out, settings)
    assert time.perf_counter() - t0 < 0.5
    assert second == first and second.stat().st_mtime_ns == stamp
    # other settings: rebuilt with another hash
    hash_before = json.loads(first.read_text())["input_hash"]
    build_scene(path, out, SceneSettings(patches=300, texture_size=256, texture_seed=1))
    assert json.loads(first.read_text())["input_hash"] != hash_before


def test_same_input_gives_identical_patches(tmp_path: Path) -> None:
    path = write_mesh(trimesh.creation.capsule(1.0, 0.4), tmp_path / "capsule.ply")
    settings = SceneSettings(patches=400, texture_size=256)
    build_scene(path, tmp_path / "a", settings)
    build_scene(path, tmp_path / "b", settings)
    for name in ["patches.ply", "target.ply", "texture.png", "render.obj"]:
        assert (tmp_path / "a" / name).read_bytes() == (tmp_path / "b" / name).read_bytes()


def test_open_mesh_is_fine(tmp_path: Path) -> None:
    sphere = trimesh.creation.uv_sphere(1.0, count=[32, 64])
    keep = np.all(sphere.vertices[sphere.faces][:, :, 2] >= -1e-9, axis=1)
    dome = trimesh.Trimesh(sphere.vertices, sphere.faces[keep])
    dome.remove_unreferenced_vertices()
    path = write_mesh(dome, tmp_path / "dome.stl")
    info = json.loads(
        build_scene(
            path, tmp_path / "out", SceneSettings(patches=500, texture_size=256)
        ).read_text()
    )
    assert info["target"]["watertight"] is False
    assert abs(info["patches"]["n_patches"] - 500) <= 50
    scene = load_scene(tmp_path / "out")
    assert np.mean(patch_normals(scene)[:, 2]) > 0.3  # outward (up and out) on average


def test_own_texture_is_kept(tmp_path: Path) -> None:
    box = trimesh.creation.box()
    soup = trimesh.Trimesh(
        box.vertices[box.faces].reshape(-1, 3), np.arange(36).reshape(12, 3), process=False
    )
    rng = np.random.default_rng(0)
    image = Image.fromarray((rng.random((64, 32, 3)) * 255).astype(np.uint8))
    soup.visual = trimesh.visual.TextureVisuals(uv=rng.random((36, 2)), image=image)
    path = tmp_path / "textured.glb"
    path.write_bytes(soup.export(file_type="glb"))
    info = json.loads(build_scene(path, tmp_path / "out", SceneSettings(**FAST)).read_text())
    assert info["render"]["texture_source"] == "own"
    assert info["render"]["n_faces"] == 12
    assert Image.open(tmp_path / "out" / "texture.png").size == (32, 64)
    render = trimesh.load(tmp_path / "out" / "render.obj", process=False, force="mesh")
    assert np.allclose(
        np.sort(render.visual.uv, axis=0), np.sort(soup.visual.uv, axis=0), atol=1e-6
    )


def test_winding_and_normals_are_fixed_part_by_part() -> None:
    """Three separate spheres with a seventh, an eleventh and a third of their faces flipped,
    and one sphere inside out: every part ends consistent and outward."""
    from vpsim.scene.repair import fix_outward, fix_winding

    parts = []
    for k, step in enumerate((7, 11, 3, 1)):
        sphere = trimesh.creation.icosphere(2)
        sphere.apply_translation([3.0 * k, 0.0, 1.0])
        faces = sphere.faces.copy()
        faces[::step] = faces[::step, ::-1]
        parts.append(trimesh.Trimesh(sphere.vertices, faces, process=False))
    mesh = trimesh.util.concatenate(parts)
    fix_winding(mesh)
    fix_outward(mesh)
    for part in mesh.split(only_watertight=False):
        assert part.is_winding_consistent and part.volume > 0
