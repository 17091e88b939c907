"""Patch generation: counts, shape quality, determinism (vpsim.scene.remesh)."""

from __future__ import annotations

import numpy as np
import pytest
import trimesh

from vpsim.scene import remesh


def half_sphere() -> trimesh.Trimesh:
    """An open dome (radius 1 m) with a clean boundary at the equator."""
    sphere = trimesh.creation.uv_sphere(1.0, count=[32, 64])
    keep = np.all(sphere.vertices[sphere.faces][:, :, 2] >= -1e-9, axis=1)
    mesh = trimesh.Trimesh(sphere.vertices, sphere.faces[keep])
    mesh.remove_unreferenced_vertices()
    return mesh


SHAPES = {
    "icosphere": lambda: trimesh.creation.icosphere(3),
    "box": lambda: trimesh.creation.box([1.0, 1.0, 1.0]),
    "half_sphere": half_sphere,
}


def test_target_edge_length_is_equilateral() -> None:
    length = remesh.target_edge_length(10.0, 100)
    assert np.sqrt(3) / 4 * length**2 == pytest.approx(0.1)


@pytest.mark.parametrize("name", sorted(SHAPES))
@pytest.mark.parametrize("n_target", [400, 1500])
def test_patch_count_and_quality(name: str, n_target: int) -> None:
    mesh = SHAPES[name]()
    result = remesh.remesh_patches(mesh, n_target)
    n = len(result.faces)
    assert abs(n - n_target) <= 0.1 * n_target, n
    q = result.quality
    assert q["area_cv"] < 0.3
    assert q["min_angle_deg"] > 15.0
    assert q["min_angle_p01_deg"] > 25.0
    assert q["mean_min_angle_deg"] > 40.0
    # total area is kept and the vertices lie on the input surface
    assert result.mesh().area == pytest.approx(mesh.area, rel=0.03)
    distance = remesh.surface_distance(result.mesh(), mesh)
    hausdorff, mean = distance["max"], distance["mean"]
    assert hausdorff < 0.5 * result.edge_length
    assert mean <= hausdorff


def test_open_boundary_is_kept() -> None:
    dome = half_sphere()
    rim = dome.vertices[:, 2].min()
    result = remesh.remesh_patches(dome, 800)
    mesh = result.mesh()
    assert not mesh.is_watertight
    boundary = mesh.vertices[
        np.unique(mesh.edges[trimesh.grouping.group_rows(mesh.edges_sorted, require_count=1)])
    ]
    assert len(boundary) > 20
    assert np.all(np.abs(boundary[:, 2] - rim) < 1e-3)
    assert mesh.vertices[:, 2].min() > rim - 1e-6


def test_orientation_is_kept() -> None:
    mesh = trimesh.creation.icosphere(2)
    result = remesh.remesh_patches(mesh, 600).mesh()
    outward = np.einsum("ij,ij->i", result.face_normals, result.triangles_center)
    assert np.all(outward > 0)


def test_deterministic() -> None:
    mesh = trimesh.creation.icosphere(3)
    a = remesh.remesh_patches(mesh, 700)
    b = remesh.remesh_patches(mesh, 700)
    assert np.array_equal(a.faces, b.faces)
    assert np.array_equal(a.vertices, b.vertices)


def test_large_input_is_decimated_first() -> None:
    mesh = trimesh.creation.icosphere(6)  # 81920 faces
    result = remesh.remesh_patches(mesh, 300)
    assert result.decimated_from == len(mesh.faces)
    assert abs(len(result.faces) - 300) <= 30


def test_triangle_quality_of_equilateral() -> None:
    v = np.array([[0, 0, 0], [1, 0, 0], [0.5, np.sqrt(3) / 2, 0]], dtype=float)
    q = remesh.triangle_quality(v, np.array([[0, 1, 2]]))
    assert q["min_angle_deg"] == pytest.approx(60.0)
    assert q["area_cv"] == pytest.approx(0.0)


def test_tower_patches_are_well_shaped() -> None:
    """The shipped tower (fins, columns, loggias smaller than L): count within 10 %, shapes."""
    from pathlib import Path

    path = Path(__file__).resolve().parents[2] / "scenes" / "tower.ply"
    mesh = trimesh.load(path, process=False)
    mesh = trimesh.Trimesh(mesh.vertices, mesh.faces, process=True)
    down = mesh.face_normals[:, 2] < -0.9
    on_ground = np.all(np.abs(mesh.vertices[mesh.faces][:, :, 2]) < 1e-3 * mesh.scale, axis=1)
    mesh.update_faces(~(down & on_ground))
    mesh.remove_unreferenced_vertices()
    result = remesh.remesh_patches(mesh, 2570)
    assert abs(len(result.faces) - 2570) <= 257, len(result.faces)
    q = result.quality
    assert q["area_cv"] < 0.35
    assert q["min_angle_deg"] > 1.0
    assert q["min_angle_p01_deg"] > 15.0
    assert q["mean_min_angle_deg"] > 42.0
    distance = remesh.surface_distance(result.mesh(), mesh)
    hausdorff, mean = distance["max"], distance["mean"]
    assert mean < 0.06 * result.edge_length
    assert hausdorff < 0.7 * result.edge_length
