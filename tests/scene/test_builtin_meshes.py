"""The built-in scene meshes (scenes/statue.ply, scenes/tower.ply) and their generator."""

from __future__ import annotations

import ast
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

trimesh = pytest.importorskip("trimesh")

ROOT = Path(__file__).resolve().parents[2]
SCENES = ROOT / "scenes"
SCRIPT = ROOT / "scripts" / "make_scenes.py"

SPECS = {
    # name: (bbox size x, y, z in metres, tolerance in metres)
    "statue": ((1.12, 1.37, 1.68), 1e-3),
    "tower": ((85.0, 100.0, 180.0), 1e-2),
}


@pytest.fixture(scope="module")
def meshes() -> dict[str, trimesh.Trimesh]:
    return {name: trimesh.load(SCENES / f"{name}.ply", force="mesh") for name in SPECS}


@pytest.mark.parametrize("name", sorted(SPECS))
def test_mesh_is_a_clean_closed_solid(meshes, name):
    m = meshes[name]
    assert 2_000 <= len(m.faces) <= 40_000
    assert (SCENES / f"{name}.ply").stat().st_size < 2 * 1024 * 1024
    assert m.is_watertight
    assert m.is_winding_consistent
    assert m.volume > 0  # outward normals
    assert m.body_count == 1
    assert m.nondegenerate_faces().all()
    assert m.area_faces.min() > 1e-12 * m.scale**2


@pytest.mark.parametrize("name", sorted(SPECS))
def test_mesh_frame_and_size(meshes, name):
    size, tol = SPECS[name]
    m = meshes[name]
    lo, hi = m.bounds
    np.testing.assert_allclose(hi - lo, size, atol=tol)
    assert abs(lo[2]) < 1e-9  # resting on z = 0
    np.testing.assert_allclose((lo[:2] + hi[:2]) / 2.0, 0.0, atol=tol)  # centred in x, y


# without Embree trimesh's pure-Python ray caster is ~2000x slower: look at fewer samples
FAST_RAYS = bool(trimesh.ray.has_embree)


def _hidden_fraction(m: trimesh.Trimesh, n_samples: int = 1500,
                     az_step_deg: float = 15.0) -> tuple[float, float]:
    """Sample the surface (not the ground face) and look at it from a far ring of cameras.

    Returns (fraction of samples that face at least one camera but are occluded from every camera
    they face, fraction of samples seen by no camera at all).
    """
    lo, hi = m.bounds
    centre = (lo + hi) / 2.0
    dist = 5.0 * np.linalg.norm(hi - lo)
    az, el = np.meshgrid(np.radians(np.arange(0.0, 360.0, az_step_deg)),
                         np.radians([0.0, 30.0, 60.0]))
    az, el = az.ravel(), el.ravel()
    cams = centre + dist * np.column_stack(
        [np.cos(el) * np.cos(az), np.cos(el) * np.sin(az), np.sin(el)])

    pts, fi = trimesh.sample.sample_surface(m, n_samples, seed=0)
    normals = m.face_normals[fi]
    on_ground = (normals[:, 2] < -0.99) & (pts[:, 2] < 1e-6 * m.scale)
    pts, normals = pts[~on_ground], normals[~on_ground]
    origins = pts + 1e-4 * m.scale * normals

    dirs = cams[None, :, :] - origins[:, None, :]
    dirs /= np.linalg.norm(dirs, axis=2, keepdims=True)
    facing = np.einsum("pck,pk->pc", dirs, normals) > 0.05
    p, c = np.nonzero(facing)
    blocked = m.ray.intersects_any(origins[p], dirs[p, c])  # cameras lie far outside the mesh
    visible = np.zeros_like(facing)
    visible[p[~blocked], c[~blocked]] = True
    seen = visible.any(axis=1)
    return float((facing.any(axis=1) & ~seen).mean()), float((~seen).mean())


def test_statue_has_occluded_patches(meshes):
    m = meshes["statue"]
    occluded, unseen = _hidden_fraction(m) if FAST_RAYS else _hidden_fraction(m, 600, 45.0)
    # concavities (the niches' arched ceilings, the corners under the cornice and where the
    # cape's hem meets the skirt) hide surface that faces the cameras; overhangs (hem, cape hem,
    # arms, cornice, head) face down, away from all of them. Measured: occluded 0.0040 (0.0059
    # on the coarse path), unseen 0.089 (0.107); the old mesh's slots (a gap behind the cape,
    # a narrow arm loop) gave 0.061 occluded, but made the planner need ~65 viewpoints
    assert occluded > 0.002, occluded
    assert unseen > 0.08, unseen
    # far from convex
    assert m.volume < 0.5 * m.convex_hull.volume


def test_statue_skirt_is_solid_with_an_overhanging_hem(meshes):
    m = meshes["statue"]
    base = m.vertices[m.vertices[:, 2] < 1e-9]
    axis = (base.min(axis=0) + base.max(axis=0)) / 2.0  # the figure stands on the plinth's centre
    hem = 0.825  # height of the hem's flat underside (z = 0.84 before scaling to 1.68 m)
    # filled, not a shell around the legs: a disc of points around the axis is inside the solid
    r, th = np.meshgrid(np.linspace(0.0, 0.1, 5), np.linspace(0.0, 2.0 * np.pi, 12, endpoint=False))
    for z in (hem + 0.025, 0.9, 0.95, 1.0):
        disc = np.column_stack([axis[0] + (r * np.cos(th)).ravel(),
                                axis[1] + (r * np.sin(th)).ravel(), np.full(r.size, z)])
        assert m.contains(disc).all(), z
    # below the hem the legs stand apart, with the gap between them
    for z in (0.6, 0.7, 0.8):
        assert not m.contains([[axis[0], axis[1], z]])[0], z
        legs = [[axis[0] - 0.017, axis[1] + s * 0.13, z] for s in (-1.0, 1.0)]
        assert m.contains(legs).all(), z
    # and the hem's underside overhangs them, facing straight down
    centres = m.triangles_center
    under = (m.face_normals[:, 2] < -0.99) & (np.abs(centres[:, 2] - hem) < 0.01)
    assert m.area_faces[under].sum() > 0.1


def test_statue_cape_lies_on_the_back_and_the_arm_loop_is_open(meshes):
    m = meshes["statue"]
    base = m.vertices[m.vertices[:, 2] < 1e-9]
    axis = (base.min(axis=0) + base.max(axis=0)) / 2.0
    # behind the figure (+x) the torso and the cape are one solid: going back from the axis,
    # once outside the surface, nothing is inside again (no gap between cape and back)
    xs = np.linspace(axis[0], axis[0] + 0.4, 401)
    for z in (0.85, 0.95, 1.05, 1.15, 1.25, 1.35):
        inside = m.contains(np.column_stack([xs, np.full_like(xs, axis[1]), np.full_like(xs, z)]))
        first_out = np.argmin(inside)
        assert inside[0] and not inside[first_out:].any(), z
    # the akimbo arm (-y) leaves a wide opening between itself and the torso at elbow height
    ys = np.linspace(axis[1] - 0.7, axis[1], 701)
    inside = m.contains(np.column_stack([np.full_like(ys, axis[0]), ys, np.full_like(ys, 1.25)]))
    hit = np.nonzero(inside)[0]
    gap = (~inside[hit[0]:hit[-1] + 1]).sum() * (ys[1] - ys[0])
    assert gap > 0.16, gap  # measured 0.189 m


def _cone_directions(normals: np.ndarray, rings_deg=(20.0, 40.0, 60.0),
                     per_ring=(6, 10, 14)) -> np.ndarray:
    """(P, K, 3) unit directions: each normal itself plus rings around it out to 60 degrees."""
    a = np.where(np.abs(normals[:, 2:3]) < 0.9, [[0.0, 0.0, 1.0]], [[1.0, 0.0, 0.0]])
    u = np.cross(normals, a)
    u /= np.linalg.norm(u, axis=1, keepdims=True)
    w = np.cross(normals, u)
    dirs = [normals]
    for ang, k in zip(np.radians(rings_deg), per_ring, strict=True):
        for phi in np.linspace(0.0, 2.0 * np.pi, k, endpoint=False):
            dirs.append(np.cos(ang) * normals + np.sin(ang) * (np.cos(phi) * u + np.sin(phi) * w))
    return np.stack(dirs, axis=1)


@pytest.mark.skipif(not FAST_RAYS, reason="needs embreex for fast ray casting")
def test_statue_has_no_closed_pockets(meshes):
    """Almost every surface point has a clear ray within 60 degrees of its outward normal.

    Points inside a pocket that opens only downwards (like a hollow skirt's inner surface) fail.
    Measured: 1.000 with the solid cape lying on the back (0.936 with the old cape hanging
    behind the torso with a gap open at the bottom, 0.917 with the old hollow skirt).
    """
    m = meshes["statue"]
    pts, fi = trimesh.sample.sample_surface(m, 3000, seed=0)
    normals = m.face_normals[fi]
    on_ground = (normals[:, 2] < -0.99) & (pts[:, 2] < 1e-6 * m.scale)
    pts, normals = pts[~on_ground], normals[~on_ground]
    origins = pts + 1e-4 * m.scale * normals
    dirs = _cone_directions(normals)
    n_pts, n_dirs = dirs.shape[:2]
    blocked = m.ray.intersects_any(np.repeat(origins, n_dirs, axis=0), dirs.reshape(-1, 3))
    clear = (~blocked.reshape(n_pts, n_dirs)).any(axis=1)
    assert clear.mean() > 0.99, clear.mean()


@pytest.mark.skipif(not FAST_RAYS, reason="needs embreex for fast ray casting")
def test_tower_has_occluded_patches(meshes):
    occluded, _ = _hidden_fraction(meshes["tower"])
    assert occluded > 0.002, occluded


def test_tower_overhang_setbacks_and_recesses(meshes):
    m = meshes["tower"]
    centres = m.triangles_center
    down = (m.face_normals[:, 2] < -0.9) & (centres[:, 2] > 10.0)
    # the cantilever's underside (and loggia ceilings) face down, high above the ground
    assert m.area_faces[down].sum() > 1000.0
    assert centres[down, 2].max() > 120.0

    def width(z):
        section = m.section(plane_origin=[0.0, 0.0, z], plane_normal=[0.0, 0.0, 1.0])
        return np.ptp(section.vertices[:, :2], axis=0)

    podium, tier1, tier2, sky, tier3 = (width(z) for z in (10.0, 50.0, 100.0, 138.0, 155.0))
    assert (tier1 < podium).all() and (tier2 < tier1).all() and (tier3 < tier2).all()  # setbacks
    assert sky[0] > tier1[0] + 20.0  # the sky block cantilevers out beyond the tiers below
    # recesses make the building much less than its bounding box
    assert m.volume < 0.7 * m.convex_hull.volume


def test_generator_is_standalone():
    tree = ast.parse(SCRIPT.read_text())
    imported = {alias.name.split(".")[0] for node in ast.walk(tree)
                if isinstance(node, ast.Import) for alias in node.names}
    imported |= {node.module.split(".")[0] for node in ast.walk(tree)
                 if isinstance(node, ast.ImportFrom) and node.module}
    assert "vpsim" not in imported


def test_generator_is_deterministic(tmp_path):
    pytest.importorskip("manifold3d")
    t0 = time.monotonic()
    subprocess.run([sys.executable, str(SCRIPT), "--out", str(tmp_path)], check=True,
                   capture_output=True, timeout=120)
    if time.monotonic() - t0 > 20.0:
        pytest.skip("generator took longer than 20 s")
    for name in SPECS:  # the same mesh: faces exact, vertices to the last bit or two (the
        # math library's rounding differs between numpy builds: 16 of the statue's 12 162
        # coordinates by one ulp with numpy 2.4.6)
        made = trimesh.load(tmp_path / f"{name}.ply", process=False)
        shipped = trimesh.load(SCENES / f"{name}.ply", process=False)
        np.testing.assert_array_equal(made.faces, shipped.faces)
        np.testing.assert_allclose(made.vertices, shipped.vertices, rtol=0, atol=1e-12)
