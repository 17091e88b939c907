"""Render mesh with UVs and a texture: the mesh's own, or a per-face atlas with 3D procedural noise.

Pure functions over numpy arrays. The procedural texture is a *solid* material
(vpsim.scene.materials): each texel takes the colour of the material's multi-octave 3D value
noise at the world position that the texel maps to on its face (through barycentric
coordinates), so colours are continuous across faces and seams, and the wavelengths scale with
the object. The default material, ``noise`` (octaves diagonal/400 ... diagonal/15), has high
contrast and colour, which give SIFT many features at 1-5 m viewing distance; a plain texture
makes SfM fail.

Atlas layout (texel coordinates x right, y down, in [0, size)): a grid of ``g x g`` square cells
of ``c`` texels; cell k holds faces 2k and 2k+1: face 2k is the lower-left triangle and face 2k+1
the upper-right one, each with a gutter of ``GUTTER`` texels to the cell border and to each other.
Gutter texels take the colour of their own face's noise extended beyond its edges, so a
nearest-texel lookup at a face's edge never picks up a neighbour's colour. UV (OBJ convention):
u = x / size, v = 1 - y / size (v = 0 is the bottom row of the image).
"""

from __future__ import annotations

import io
import logging
import math
from dataclasses import dataclass

import numpy as np
import trimesh
from PIL import Image

from vpsim.scene.materials import NOISE, Material, material_texture
from vpsim.scene.materials import octave_wavelengths as octave_wavelengths
from vpsim.scene.remesh import subdivide_within

log = logging.getLogger(__name__)

GUTTER = 2  # texels between a face's triangle and anything else
MIN_CELL = 16  # smallest cell (texels per side) of the atlas
#: offset of each triangle's hypotenuse from the cell diagonal: sqrt(2) * 3 / 2 > GUTTER texels
_DIAG = 3


@dataclass(frozen=True)
class RenderMesh:
    """A textured triangle mesh.

    vertices (V, 3) float64 m, faces (F, 3) int64, uv (V, 2) float64 in [0, 1] (OBJ convention),
    image (H, W, 3|4) uint8, source "own" | "procedural".
    """

    vertices: np.ndarray
    faces: np.ndarray
    uv: np.ndarray
    image: np.ndarray
    source: str

    @property
    def n_faces(self) -> int:
        return int(len(self.faces))


# --------------------------------------------------------------------------------------------
# atlas


def atlas_grid(n_faces: int, size: int) -> tuple[int, int]:
    """Cells per side ``g`` and cell size ``c`` (texels) of an atlas for ``n_faces`` faces."""
    n_cells = max(1, math.ceil(n_faces / 2))
    g = max(1, math.ceil(math.sqrt(n_cells)))
    return g, size // g


def max_atlas_faces(size: int) -> int:
    """Most faces an atlas of ``size``^2 texels holds with cells of at least MIN_CELL texels."""
    g = size // MIN_CELL
    return 2 * g * g


def _cell_triangles(c: int) -> tuple[np.ndarray, np.ndarray]:
    """Corners (3, 2) in cell texel coordinates of the lower-left (A) and upper-right (B) slot.

    A = (a0, a0), (a1, a0), (a0, a1); B = (b1, b1), (b0, b1), (b1, b0): the right angle is
    corner 0, the hypotenuses lie on x + y = c - _DIAG and x + y = c + _DIAG.
    """
    a0, a1 = GUTTER, c - GUTTER - _DIAG
    b0, b1 = GUTTER + _DIAG, c - GUTTER
    tri_a = np.array([[a0, a0], [a1, a0], [a0, a1]], dtype=np.float64)
    tri_b = np.array([[b1, b1], [b0, b1], [b1, b0]], dtype=np.float64)
    return tri_a, tri_b


def atlas_uv(n_faces: int, size: int) -> np.ndarray:
    """UV triangles (F, 3, 2) of a per-face atlas (OBJ convention, v up), face f in cell f // 2."""
    g, c = atlas_grid(n_faces, size)
    if c - 2 * GUTTER - _DIAG < 2:
        raise ValueError(f"{n_faces} faces do not fit an atlas of {size}^2 texels")
    tri_a, tri_b = _cell_triangles(c)
    f = np.arange(n_faces)
    cell = f // 2
    origin = np.stack([(cell % g) * c, (cell // g) * c], axis=1).astype(np.float64)  # (F, 2)
    slot = np.where((f % 2 == 0)[:, None, None], tri_a[None], tri_b[None])  # (F, 3, 2)
    xy = origin[:, None, :] + slot
    uv = np.empty_like(xy)
    uv[..., 0] = xy[..., 0] / size
    uv[..., 1] = 1.0 - xy[..., 1] / size
    return uv


def _corner_order(triangles: np.ndarray) -> np.ndarray:
    """Per face (F, 3) a rotation of its corners that puts the largest angle first."""
    angles = trimesh.triangles.angles(triangles)
    first = np.argmax(angles, axis=1)
    return (first[:, None] + np.arange(3)[None, :]) % 3


# --------------------------------------------------------------------------------------------
# procedural texture


def solid_texture(points: np.ndarray, diagonal: float, seed: int) -> np.ndarray:
    """Colours (N, 3) uint8 of the ``noise`` material (vpsim.scene.materials) at world points
    (N, 3) m: value noise of octaves diagonal/400 ... diagonal/15, high contrast and colour."""
    return material_texture(points, diagonal, seed, NOISE)


def bake_atlas(
    vertices: np.ndarray,
    faces: np.ndarray,
    size: int,
    diagonal: float,
    seed: int,
    chunk: int = 1 << 20,
    material: Material = NOISE,
) -> tuple[np.ndarray, np.ndarray]:
    """Per-face atlas UVs and its procedural texture, the material's wavelengths scaled by
    ``diagonal`` (m).

    vertices (V, 3) m, faces (F, 3). Returns (uv_triangles (F, 3, 2) matching the corners of
    ``faces`` in order, image (size, size, 3) uint8). Texels outside every cell stay grey.
    """
    tri = np.asarray(vertices, dtype=np.float64)[np.asarray(faces)]  # (F, 3, 3)
    n = len(tri)
    order = _corner_order(tri)
    tri_rot = np.take_along_axis(tri, order[:, :, None], axis=1)  # largest angle first
    g, c = atlas_grid(n, size)
    uv_slot = atlas_uv(n, size)  # slot corner k holds tri_rot corner k
    uv = np.empty_like(uv_slot)
    np.put_along_axis(uv, order[:, :, None], uv_slot, axis=1)  # back to the faces' corner order

    image = np.full((size, size, 3), 128, dtype=np.uint8)
    n_cells = math.ceil(n / 2)
    # texels of the used cells, cell by cell in raster order of the image
    ly, lx = np.mgrid[0:c, 0:c]
    lx = (lx.ravel() + 0.5).astype(np.float64)
    ly = (ly.ravel() + 0.5).astype(np.float64)
    upper = lx + ly >= c  # slot B
    a0, a1 = GUTTER, c - GUTTER - _DIAG
    b0, b1 = GUTTER + _DIAG, c - GUTTER
    l1 = np.where(upper, (b1 - lx) / (b1 - b0), (lx - a0) / (a1 - a0))
    l2 = np.where(upper, (b1 - ly) / (b1 - b0), (ly - a0) / (a1 - a0))
    bary = np.stack([1.0 - l1 - l2, l1, l2], axis=1)  # (c*c, 3) over slot corners
    cells_per_chunk = max(1, chunk // (c * c))
    for start in range(0, n_cells, cells_per_chunk):
        cells = np.arange(start, min(n_cells, start + cells_per_chunk))
        face = 2 * cells[:, None] + upper[None, :]  # (k, c*c)
        valid = face < n
        face_c = np.minimum(face, n - 1)
        corners = tri_rot[face_c]  # (k, c*c, 3, 3)
        points = np.einsum("pj,kpjd->kpd", bary, corners)
        colours = material_texture(points.reshape(-1, 3), diagonal, seed, material)
        colours = colours.reshape(len(cells), -1, 3)
        colours[~valid] = 128
        for k, cell in enumerate(cells):
            x0, y0 = (cell % g) * c, (cell // g) * c
            image[y0 : y0 + c, x0 : x0 + c] = colours[k].reshape(c, c, 3)
    return uv, image


# --------------------------------------------------------------------------------------------
# render mesh


def own_texture(mesh: trimesh.Trimesh) -> tuple[np.ndarray, np.ndarray] | None:
    """The mesh's own (uv (V, 2), image (H, W, C) uint8) if it has UVs and an image texture."""
    visual = getattr(mesh, "visual", None)
    if not isinstance(visual, trimesh.visual.TextureVisuals):
        return None
    uv = getattr(visual, "uv", None)
    if uv is None or len(uv) != len(mesh.vertices):
        return None
    material = visual.material
    image = getattr(material, "image", None)
    if image is None:
        image = getattr(material, "baseColorTexture", None)
    if image is None:
        return None
    image = np.asarray(image.convert("RGBA" if "A" in image.getbands() else "RGB"))
    uv = np.asarray(uv, dtype=np.float64)
    if not np.all(np.isfinite(uv)):
        return None
    return uv, image


def procedural_render_mesh(
    vertices: np.ndarray,
    faces: np.ndarray,
    max_edge: float,
    size: int,
    diagonal: float,
    seed: int,
    material: Material = NOISE,
) -> RenderMesh:
    """Subdivide (exactly: new vertices on the old faces) until no edge is longer than
    ``max_edge`` (m) or the atlas would run out of room, then bake the per-face atlas of the
    material.

    vertices (V, 3) m, faces (F, 3). Render vertices are unshared (3 per face) so every corner
    has its own UV.
    """
    cap = max_atlas_faces(size)
    v, f = np.asarray(vertices, dtype=np.float64), np.asarray(faces, dtype=np.int64)
    if len(f) > cap:
        raise ValueError(f"{len(f)} faces exceed the atlas capacity {cap}; decimate first")
    v, f, edge = subdivide_within(v, f, max_edge, cap)
    if edge > max_edge:
        log.info(
            "render mesh edges up to %.3g m (not %.3g m): the %d^2 atlas holds %d faces",
            edge,
            max_edge,
            size,
            cap,
        )
    tri = v[f]
    uv_tri, image = bake_atlas(v, f, size, diagonal, seed, material=material)
    n = len(f)
    return RenderMesh(
        vertices=tri.reshape(-1, 3),
        faces=np.arange(3 * n, dtype=np.int64).reshape(n, 3),
        uv=uv_tri.reshape(-1, 2),
        image=image,
        source="procedural",
    )


def png_bytes(image: np.ndarray) -> bytes:
    """PNG file contents of an image (H, W, 3|4) uint8."""
    buffer = io.BytesIO()
    Image.fromarray(np.ascontiguousarray(image)).save(buffer, format="PNG")
    return buffer.getvalue()


def obj_bytes(render: RenderMesh, mtl_name: str, material: str = "vpsim_texture") -> bytes:
    """Wavefront OBJ text (bytes) with ``v``, ``vt`` and ``f v/vt`` lines."""
    out = io.StringIO()
    out.write("# vpsim render mesh\n")
    out.write(f"mtllib {mtl_name}\n")
    np.savetxt(out, render.vertices, fmt="v %.9g %.9g %.9g")
    np.savetxt(out, render.uv, fmt="vt %.9g %.9g")
    out.write(f"usemtl {material}\n")
    f1 = render.faces + 1
    np.savetxt(out, np.repeat(f1, 2, axis=1), fmt="f %d/%d %d/%d %d/%d")
    return out.getvalue().encode("ascii")


def mtl_bytes(texture_name: str, material: str = "vpsim_texture") -> bytes:
    """Wavefront MTL text (bytes) of one diffuse-textured material."""
    text = f"newmtl {material}\nKa 1 1 1\nKd 1 1 1\nKs 0 0 0\nd 1\nillum 1\nmap_Kd {texture_name}\n"
    return text.encode("ascii")
