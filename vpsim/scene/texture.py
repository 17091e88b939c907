"""Render mesh with UVs and a texture: the mesh's own, or a per-face atlas with 3D procedural noise.

Pure functions over numpy arrays. The procedural texture is *solid* noise: each texel takes the
colour of a multi-octave 3D value noise at the world position that the texel maps to on its face
(through barycentric coordinates), so colours are continuous across faces and seams, and the
octave wavelengths (diagonal/400 ... diagonal/15) scale with the object. High contrast and
colour give SIFT many features at 1-5 m viewing distance; a plain texture makes SfM fail.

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
from scipy import ndimage

from vpsim.scene.remesh import subdivide_within

log = logging.getLogger(__name__)

GUTTER = 2  # texels between a face's triangle and anything else
MIN_CELL = 16  # smallest cell (texels per side) of the atlas
#: offset of each triangle's hypotenuse from the cell diagonal: sqrt(2) * 3 / 2 > GUTTER texels
_DIAG = 3
#: octave wavelengths of the procedural texture, as fractions of the bounding diagonal
WAVELENGTH_MIN = 1.0 / 400.0
WAVELENGTH_MAX = 1.0 / 15.0
LATTICE = 64  # period (lattice cells per side) of each octave's random lattice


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
# procedural noise


def lattice_noise(coords: np.ndarray, lattice: np.ndarray) -> np.ndarray:
    """Value noise (N,) float32 at points given as coordinates (3, N) in lattice units:
    trilinear interpolation of a periodic lattice (n, n, n) of random values (scipy's
    map_coordinates, wrapping)."""
    return ndimage.map_coordinates(
        lattice, coords, order=1, mode="grid-wrap", prefilter=False, output=np.float32
    )


def _rotation(rng: np.random.Generator) -> np.ndarray:
    """A random rotation matrix (3, 3)."""
    q, r = np.linalg.qr(rng.normal(size=(3, 3)))
    q = q * np.sign(np.diag(r))
    if np.linalg.det(q) < 0:
        q[:, 0] = -q[:, 0]
    return q


def octave_wavelengths(diagonal: float) -> np.ndarray:
    """Octave wavelengths (m), a factor 2-2.5 apart, from diagonal/400 to diagonal/15."""
    lo, hi = diagonal * WAVELENGTH_MIN, diagonal * WAVELENGTH_MAX
    n = max(2, math.ceil(math.log2(hi / lo)))
    return np.geomspace(lo, hi, n)


def solid_texture(points: np.ndarray, diagonal: float, seed: int) -> np.ndarray:
    """Colours (N, 3) uint8 of the procedural solid texture at world points (N, 3) in metres.

    Luminance: all octaves (diagonal/400 ... diagonal/15) of rotated, shifted value noise with
    equal weights, so the fine octaves count as much as the coarse ones at close range; two
    chroma channels from the two coarsest octaves. A tanh gives high contrast. The colour
    of a point depends only on its position and the seed (not on the other points).
    """
    rng = np.random.default_rng(seed)
    wavelengths = octave_wavelengths(diagonal)
    n_chroma = min(2, len(wavelengths))
    p = np.asarray(points, dtype=np.float64)
    cols = [np.ascontiguousarray(p[:, d]) for d in range(3)]
    q = np.empty((3, len(p)), dtype=np.float64)
    luminance = np.zeros(len(p), dtype=np.float32)
    chroma = np.zeros((2, len(p)), dtype=np.float32)
    for k, wavelength in enumerate(wavelengths):
        rot = _rotation(rng)
        shift = rng.uniform(0, LATTICE, size=3)
        # lattice coordinates (3, N): rotated, scaled, shifted (no (N,3)@(3,3): slow in BLAS)
        for d in range(3):
            row = q[d]
            np.multiply(cols[0], rot[0, d] / wavelength, out=row)
            row += cols[1] * (rot[1, d] / wavelength)
            row += cols[2] * (rot[2, d] / wavelength)
            row += shift[d]
        channels = 3 if k >= len(wavelengths) - n_chroma else 1
        lattices = rng.random((channels, LATTICE, LATTICE, LATTICE), dtype=np.float32) - 0.5
        luminance += lattice_noise(q, lattices[0])
        for ch in range(1, channels):
            chroma[ch - 1] += lattice_noise(q, lattices[ch])
    # a lattice of uniform values in [-0.5, 0.5] interpolated trilinearly has std ~ 0.19
    y = np.tanh(luminance / np.float32(0.19 * math.sqrt(len(wavelengths))) * 1.4)
    ab = np.tanh(chroma.T / np.float32(0.19 * math.sqrt(n_chroma)) * 1.2)
    y = 0.5 + 0.42 * y
    r = y + 0.20 * ab[:, 0]
    g = y - 0.10 * ab[:, 0] + 0.17 * ab[:, 1]
    b = y - 0.10 * ab[:, 0] - 0.17 * ab[:, 1]
    colour = np.stack([r, g, b], axis=1)
    return np.clip(colour * 255.0 + 0.5, 0, 255).astype(np.uint8)


def bake_atlas(
    vertices: np.ndarray,
    faces: np.ndarray,
    size: int,
    diagonal: float,
    seed: int,
    chunk: int = 1 << 20,
) -> tuple[np.ndarray, np.ndarray]:
    """Per-face atlas UVs and its procedural texture.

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
        colours = solid_texture(points.reshape(-1, 3), diagonal, seed).reshape(len(cells), -1, 3)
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
) -> RenderMesh:
    """Subdivide (exactly: new vertices on the old faces) until no edge is longer than
    ``max_edge`` (m) or the atlas would run out of room, then bake the per-face atlas.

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
    uv_tri, image = bake_atlas(v, f, size, diagonal, seed)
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
