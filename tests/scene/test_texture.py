"""UV atlas and procedural texture (vpsim.scene.texture)."""

from __future__ import annotations

import io

import numpy as np
import pytest
import trimesh
from PIL import Image

from vpsim.scene import texture


def _laplacian_std(image: np.ndarray) -> float:
    """Std of a 4-neighbour Laplacian of the grey image (grey levels)."""
    g = image.astype(np.float64).mean(axis=2)
    lap = 4 * g[1:-1, 1:-1] - g[:-2, 1:-1] - g[2:, 1:-1] - g[1:-1, :-2] - g[1:-1, 2:]
    return float(lap.std())


@pytest.fixture(scope="module")
def box_render() -> texture.RenderMesh:
    box = trimesh.creation.box([1.0, 1.0, 2.0])
    return texture.procedural_render_mesh(
        box.vertices, box.faces, 0.3, 512, float(np.linalg.norm([1, 1, 2])), seed=3
    )


def test_uvs_inside_and_each_face_in_its_own_cell() -> None:
    n, size = 777, 512
    uv = texture.atlas_uv(n, size)
    assert uv.shape == (n, 3, 2)
    assert uv.min() >= 0.0 and uv.max() <= 1.0
    g, c = texture.atlas_grid(n, size)
    x = uv[..., 0] * size
    y = (1.0 - uv[..., 1]) * size
    cell = np.arange(n) // 2
    col, row = cell % g, cell // g
    # every corner of a face lies inside its cell, at least GUTTER texels from the border
    assert np.all(x >= (col * c + texture.GUTTER)[:, None] - 1e-9)
    assert np.all(x <= ((col + 1) * c - texture.GUTTER)[:, None] + 1e-9)
    assert np.all(y >= (row * c + texture.GUTTER)[:, None] - 1e-9)
    assert np.all(y <= ((row + 1) * c - texture.GUTTER)[:, None] + 1e-9)
    # the two faces of a cell lie on either side of its diagonal, >= GUTTER texels apart
    lx, ly = x - (col * c)[:, None], y - (row * c)[:, None]
    s = lx + ly
    even = np.arange(n) % 2 == 0
    assert np.all(s[even] <= c - texture.GUTTER * np.sqrt(2) + 1e-9)
    assert np.all(s[~even] >= c + texture.GUTTER * np.sqrt(2) - 1e-9)


def test_nearest_texel_never_bleeds(box_render: texture.RenderMesh) -> None:
    """Nearest texels of points inside a face's UV triangle lie in that face's half cell."""
    rng = np.random.default_rng(0)
    size = box_render.image.shape[0]
    n = box_render.n_faces
    g, c = texture.atlas_grid(n, size)
    uv = box_render.uv[box_render.faces]  # (F, 3, 2)
    w = rng.dirichlet([1, 1, 1], size=(n, 20))  # (F, 20, 3), including points near edges
    w = np.concatenate([w, np.eye(3)[None].repeat(n, axis=0)], axis=1)  # and the corners
    p = np.einsum("fkj,fjd->fkd", w, uv)
    tx = np.floor(p[..., 0] * size).astype(int)
    ty = np.floor((1 - p[..., 1]) * size).astype(int)
    cell = (np.arange(n) // 2)[:, None]
    assert np.all(tx // c == cell % g) and np.all(ty // c == cell // g)
    upper = (tx % c + 0.5) + (ty % c + 0.5) >= c
    assert np.all(upper == (np.arange(n) % 2 == 1)[:, None])


def test_texture_matches_world_position(box_render: texture.RenderMesh) -> None:
    """A texel at a face's UV centroid has the colour of the solid texture at the 3D centroid."""
    size = box_render.image.shape[0]
    uv = box_render.uv[box_render.faces].mean(axis=1)
    tx = np.floor(uv[:, 0] * size).astype(int)
    ty = np.floor((1 - uv[:, 1]) * size).astype(int)
    texel_colour = box_render.image[ty, tx].astype(int)
    world = box_render.vertices[box_render.faces].mean(axis=1)
    expected = texture.solid_texture(world, float(np.linalg.norm([1, 1, 2])), 3).astype(int)
    # within a texel of the centroid: the colours agree closely on average
    assert np.median(np.abs(texel_colour - expected)) < 25


def test_subdivision_limits_edges(box_render: texture.RenderMesh) -> None:
    tri = box_render.vertices[box_render.faces]
    edges = np.linalg.norm(tri - np.roll(tri, 1, axis=1), axis=2)
    assert edges.max() <= 0.3 + 1e-9
    assert np.sum(trimesh.triangles.area(tri)) == pytest.approx(10.0)  # 2*1 + 4*2 m^2


def test_subdivision_stops_at_the_atlas_capacity() -> None:
    box = trimesh.creation.box([1.0, 1.0, 2.0])
    render = texture.procedural_render_mesh(box.vertices, box.faces, 0.01, 256, 2.45, seed=0)
    assert 12 < render.n_faces <= texture.max_atlas_faces(256)


def test_texture_is_high_frequency_and_colourful(box_render: texture.RenderMesh) -> None:
    image = box_render.image
    assert image.shape == (512, 512, 3) and image.dtype == np.uint8
    assert _laplacian_std(image) > 8.0
    assert image.astype(float).mean(axis=2).std() > 40.0  # high contrast
    chroma = image.astype(float) - image.astype(float).mean(axis=2, keepdims=True)
    assert np.abs(chroma).mean() > 5.0  # coloured, not grey


def test_solid_texture_is_deterministic_and_seeded() -> None:
    points = np.random.default_rng(1).random((5000, 3))
    a = texture.solid_texture(points, 2.0, seed=7)
    b = texture.solid_texture(points, 2.0, seed=7)
    c = texture.solid_texture(points, 2.0, seed=8)
    assert np.array_equal(a, b)
    assert np.mean(np.abs(a.astype(int) - c.astype(int))) > 20
    # a point's colour does not depend on the other points
    assert np.array_equal(texture.solid_texture(points[:10], 2.0, seed=7), a[:10])


def test_solid_texture_is_continuous() -> None:
    diagonal = 2.0
    p = np.random.default_rng(2).random((2000, 3))
    step = diagonal / 400 / 50  # a fiftieth of the finest wavelength
    a = texture.solid_texture(p, diagonal, 0).astype(int)
    b = texture.solid_texture(p + step, diagonal, 0).astype(int)
    assert np.abs(a - b).mean() < 8


def test_octaves_span_the_requested_range() -> None:
    w = texture.octave_wavelengths(4.0)
    assert w[0] == pytest.approx(4.0 / 400) and w[-1] == pytest.approx(4.0 / 15)


def test_obj_uses_bottom_row_convention(box_render: texture.RenderMesh) -> None:
    text = texture.obj_bytes(box_render, "render.mtl").decode()
    vt = np.array(
        [
            [float(t) for t in line.split()[1:]]
            for line in text.splitlines()
            if line.startswith("vt ")
        ]
    )
    assert np.allclose(vt, box_render.uv)
    mesh = trimesh.load(io.BytesIO(text.encode()), file_type="obj", process=False, force="mesh")
    assert len(mesh.faces) == box_render.n_faces
    assert b"map_Kd texture.png" in texture.mtl_bytes("texture.png")
    png = Image.open(io.BytesIO(texture.png_bytes(box_render.image)))
    assert png.size == (512, 512)


def test_atlas_capacity() -> None:
    n = texture.max_atlas_faces(256)
    g, c = texture.atlas_grid(n, 256)
    assert c >= texture.MIN_CELL
    with pytest.raises(ValueError):
        texture.procedural_render_mesh(
            np.random.rand(3 * (n + 2), 3), np.arange(3 * (n + 2)).reshape(-1, 3), 1.0, 256, 1.0, 0
        )
