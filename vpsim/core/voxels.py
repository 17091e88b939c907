"""Voxels and inside/outside of a triangle mesh, shared by the sampling space, the hidden-face
test and the obstacle map: the solid's voxels (flood fill) and generalised winding numbers."""

from __future__ import annotations

import numpy as np
import trimesh
from scipy import ndimage

MAX_VOXELS = 1_500_000  # the largest voxel grid a stage builds (memory: a few bytes each)
SEAL_VOXELS = 2  # an open mesh's shell is thickened by this for the fill: gaps up to ~4 seal


def solid_voxels(mesh: trimesh.Trimesh, origin: np.ndarray, pitch: float,
                 shape: tuple[int, int, int]) -> np.ndarray:
    """Voxelise the solid bounded by ``mesh``: surface voxels, then every voxel the outside
    cannot reach (flood fill), with the ground below z = 0 closing an open bottom. An open
    mesh's shell is first thickened by ``SEAL_VOXELS`` voxels for the fill (then thinned back),
    so that gaps up to about twice that do not let the outside in.

    Returns a bool grid of ``shape``. Wider holes in an open mesh let the outside in; the
    sampling space is then judged by winding number (``vpsim.plan.sampling.sampling_space``).
    """
    count = int(np.clip(mesh.area / (pitch / 3.0) ** 2, 10_000, 4_000_000))
    points, _ = trimesh.sample.sample_surface(mesh, count, seed=0)
    points = np.vstack([points, mesh.vertices])
    index = np.floor((points - origin) / pitch).astype(np.int64)
    index = index[np.all((index >= 0) & (index < shape), axis=1)]
    surface = np.zeros(shape, dtype=bool)
    surface[tuple(index.T)] = True
    ground_layers = int(np.ceil(-origin[2] / pitch)) if origin[2] < 0 else 0
    seal = 0 if mesh.is_watertight else SEAL_VOXELS
    closed = ndimage.binary_dilation(surface, iterations=seal) if seal else surface.copy()
    closed[:, :, :ground_layers] = True
    filled = ndimage.binary_fill_holes(closed)
    if seal:
        filled = ndimage.binary_erosion(filled, iterations=seal, border_value=1) | surface
    filled[:, :, :ground_layers] = surface[:, :, :ground_layers]
    return filled



def winding_numbers(mesh: trimesh.Trimesh, points: np.ndarray, chunk: int = 500_000
                    ) -> np.ndarray:
    """Generalised winding number (K,) of ``mesh`` at ``points`` (K, 3): about 1 inside a closed
    outward surface, 0 outside, and a robust in-between for open meshes (Jacobson et al. 2013:
    the solid angle of each triangle by Van Oosterom and Strackee's formula). ``chunk`` point x
    triangle terms are held at once (about 15 arrays of 8 bytes each)."""
    corner = [np.ascontiguousarray(mesh.triangles[:, i, k], dtype=np.float64)
              for i in range(3) for k in range(3)]
    points = np.asarray(points, dtype=np.float64)
    result = np.zeros(len(points))
    step = max(1, chunk // max(1, len(mesh.faces)))
    for lo in range(0, len(points), step):
        p = points[lo:lo + step]
        ax, ay, az, bx, by, bz, cx, cy, cz = (corner[i] - p[:, i % 3, None] for i in range(9))
        la = np.sqrt(ax * ax + ay * ay + az * az)
        lb = np.sqrt(bx * bx + by * by + bz * bz)
        lc = np.sqrt(cx * cx + cy * cy + cz * cz)
        det = ax * (by * cz - bz * cy) + ay * (bz * cx - bx * cz) + az * (bx * cy - by * cx)
        den = (la * lb * lc + (ax * bx + ay * by + az * bz) * lc
               + (bx * cx + by * cy + bz * cz) * la + (cx * ax + cy * ay + cz * az) * lb)
        result[lo:lo + step] = np.arctan2(det, den).sum(axis=1) / (2.0 * np.pi)
    return result
