"""Which patches a captured image shows, and by how many pixels, from the renderer's buffers.

Every pixel the segmentation buffer marks as the target is lifted to the surface point it
shows (its metric depth times its ray, :func:`vpsim.fly.sim.render.pixel_rays`, through the
true camera pose) and counted for the patch nearest that point (exact point-triangle
distances among the patches of its ``CANDIDATES`` nearest sample points, the centroids of the
``SUBDIVISION``² triangles each patch splits into; a point whose candidates are all one patch
goes to it without a distance). This is the patch assignment of the evaluation's surface
samples (nearest patch of patches.ply), made on what the image shows: whatever the renderer
drew in front of a patch (another part of the target, the ground, a body the plan did not know
about) hides it, because its pixels show that instead.

Per capture, ``patches/vp_NNNN.npy`` (beside images/ and masks/) holds the patches seen and
their pixel counts: an (K, 2) int32 array of rows (patch id, pixels), ids ascending, only
patches with at least one pixel.
"""

from __future__ import annotations

import io
from pathlib import Path

import numpy as np
import trimesh
from scipy.spatial import cKDTree

from vpsim.core import artifacts
from vpsim.core.errors import InputError

SUBDIVISION = 6  # sample points per patch: 36
CANDIDATES = 4  # nearest sample points whose patches are candidates


class PatchPixels:
    """Counts the pixels of each patch (corners (P, 3, 3) m, patches.ply's faces) in frames."""

    def __init__(self, patch_corners: np.ndarray) -> None:
        corners = np.asarray(patch_corners, dtype=np.float64).reshape(-1, 3, 3)
        n = SUBDIVISION
        ij = np.array([(i + o, j + o) for o, top in ((1 / 3, n - 1), (2 / 3, n - 2))
                       for i in range(n) for j in range(n) if i + j <= top]) / n
        weights = np.column_stack([ij, 1.0 - ij.sum(axis=1)])
        points = np.einsum("lk,pkd->pld", weights, corners).reshape(-1, 3)
        self.corners = corners
        self.n_patches = len(corners)
        self.owner = np.repeat(np.arange(self.n_patches, dtype=np.int32), len(weights))
        self.tree = cKDTree(points) if len(points) else None

    def count(self, depth_m: np.ndarray, mask: np.ndarray, rays: np.ndarray,
              rotation: np.ndarray, translation: np.ndarray) -> np.ndarray:
        """The (K, 2) int32 rows (patch id, pixels) of one frame: ``depth_m`` (H, W) metric
        depth, ``mask`` (H, W) bool target pixels, ``rays`` (H, W, 3) camera-frame rays with
        z = 1, ``cam_from_world`` ``rotation`` (3, 3) and ``translation`` (3,)."""
        target = np.asarray(mask, dtype=bool) & np.isfinite(depth_m)
        if self.tree is None or not target.any():
            return np.zeros((0, 2), dtype=np.int32)
        camera = rays[target].astype(np.float64) * depth_m[target][:, None]
        world = (camera - np.asarray(translation, dtype=np.float64)) @ np.asarray(rotation)
        _, nearest = self.tree.query(world, k=min(CANDIDATES, len(self.owner)), workers=-1)
        candidates = self.owner[nearest.reshape(len(world), -1)]
        patch = candidates[:, 0].copy()
        mixed = np.flatnonzero(np.any(candidates != candidates[:, :1], axis=1))
        if len(mixed):
            k = candidates.shape[1]
            rows = np.repeat(mixed, k)
            cols = candidates[mixed].ravel()
            closest = trimesh.triangles.closest_point(self.corners[cols], world[rows])
            distance = np.linalg.norm(closest - world[rows], axis=1).reshape(-1, k)
            patch[mixed] = candidates[mixed, distance.argmin(axis=1)]
        pixels = np.bincount(patch, minlength=self.n_patches)
        ids = np.flatnonzero(pixels)
        return np.stack([ids, pixels[ids]], axis=1).astype(np.int32)


def write_patch_pixels(path: Path, rows: np.ndarray) -> Path:
    """Write one capture's (K, 2) rows (patch id, pixels) as a .npy file (atomic)."""
    buffer = io.BytesIO()
    np.save(buffer, np.asarray(rows, dtype=np.int32).reshape(-1, 2), allow_pickle=False)
    return artifacts.write_bytes(Path(path), buffer.getvalue())


def read_patch_pixels(path: Path, n_patches: int) -> np.ndarray:
    """The pixels (P,) int64 of each of ``n_patches`` patches in one capture's file;
    InputError naming the file when it is missing, not such an array or names a patch out of
    range."""
    try:
        rows = np.load(Path(path), allow_pickle=False)
    except (OSError, ValueError) as exc:
        raise InputError(f"cannot read the patch pixels ({exc})", path) from exc
    if rows.ndim != 2 or rows.shape[1] != 2 or not np.issubdtype(rows.dtype, np.integer):
        raise InputError(f"patch pixels should be (K, 2) integers, not {rows.shape} "
                         f"{rows.dtype}", path)
    ids = rows[:, 0].astype(np.int64)
    if len(ids) and (ids.min() < 0 or ids.max() >= n_patches):
        raise InputError(f"patch pixels name patches outside 0..{n_patches - 1}", path)
    pixels = np.zeros(n_patches, dtype=np.int64)
    np.add.at(pixels, ids, rows[:, 1].astype(np.int64))
    return pixels
