"""Visibility matrix (Section III-C, Algorithm 2), vectorised over viewpoint x patch pairs.

A patch j is visible from viewpoint i when all four of the paper's conditions hold:

* FOV: all three corners of the patch project inside the image (pixel edges included) and lie in
  front of the camera (Eq. 5 and the pixel-range test), so the whole patch is imaged;
* FOD: the Euclidean distance from the camera centre to the patch centroid is within
  [fod_min, fod_max] (the same distance the sampling space is dilated by);
* viewing angle: the angle beta between the patch's outward normal and the ray from the centroid
  to the camera is strictly below 90 degrees and at most ``max_incidence_deg``;
* occlusion: the segment from the camera centre to the centroid meets no other part of the
  surface (Embree ray cast against the true target surface: the first hit is no nearer than
  the centroid, less a per-patch tolerance for how far the patch lies off that surface).
"""

from __future__ import annotations

import logging
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np
import scipy.sparse as sp
import trimesh

from vpsim.core.camera import Intrinsics, look_rotations
from vpsim.core.progress import progress
from vpsim.core.raycast import RayCaster
from vpsim.scene.stage import triangle_frames

log = logging.getLogger(__name__)


@dataclass(frozen=True)
class Constraints:
    """Sensor constraints: field of depth (m) and the viewing-angle limit beta (radians)."""

    fod_min_m: float
    fod_max_m: float
    max_incidence_rad: float


@dataclass(frozen=True)
class PatchArrays:
    """The surface patches as arrays: corners (N, 3, 3), centroids (N, 3), unit normals (N, 3)."""

    corners: np.ndarray
    centroids: np.ndarray
    normals: np.ndarray

    @classmethod
    def from_corners(cls, corners: np.ndarray) -> PatchArrays:
        """The patches of triangles with these corners (N, 3, 3) m."""
        corners = np.asarray(corners, dtype=np.float64)
        return cls(corners, *triangle_frames(corners))

    def __len__(self) -> int:
        return len(self.centroids)

    def subset(self, index: np.ndarray) -> PatchArrays:
        return PatchArrays(self.corners[index], self.centroids[index], self.normals[index])


@dataclass(frozen=True)
class Occluder:
    """What may hide a patch: ``caster`` casts against the occluding surface; a first hit up to
    ``tolerance_m`` (m, scalar or (N,) per patch) nearer than the centroid, measured
    perpendicular to the patch, still counts as the patch itself (the tolerance is divided by
    cos beta along the ray)."""

    caster: RayCaster
    tolerance_m: float | np.ndarray


class VisibilityModel:
    """The visibility model of one target, camera and set of constraints: what the planner
    scores its candidates with and what an imported mission is scored with.

    ``target`` is the true surface (m, Z up), which occludes; ``patches`` approximate it and
    are the units seen. Each patch may lie off the true surface by how far its centroid is
    from it (plus float32 headroom for the target's size) and still count as unoccluded."""

    def __init__(self, target: trimesh.Trimesh, patches: PatchArrays, intrinsics: Intrinsics,
                 constraints: Constraints) -> None:
        self.patches = patches
        self.intrinsics = intrinsics
        self.constraints = constraints
        caster = RayCaster(target.triangles)
        diagonal = float(np.linalg.norm(np.ptp(target.vertices, axis=0)))
        _, offset, _ = trimesh.proximity.closest_point(target, patches.centroids)
        self.occluder = Occluder(caster, offset + 1e-4 * diagonal)

    def matrix(self, positions: np.ndarray, directions: np.ndarray) -> sp.csr_matrix:
        """The visibility matrix (M, N) of viewpoints at ``positions`` (M, 3) m looking along
        unit ``directions`` (M, 3), with a progress bar."""
        with progress(len(positions), "visibility", "view") as bar:
            return visibility_matrix(positions, directions, self.patches, self.intrinsics,
                                     self.constraints, self.occluder, progress=bar.update)


def visibility_matrix(positions: np.ndarray, directions: np.ndarray, patches: PatchArrays,
                      intrinsics: Intrinsics, constraints: Constraints, occluder: Occluder,
                      progress: Callable[[int], None] | None = None,
                      pairs_per_chunk: int = 2_000_000) -> sp.csr_matrix:
    """Boolean visibility matrix A (M, N): A[i, j] when patch j is visible from viewpoint i.

    ``positions`` (M, 3) metres and unit ``directions`` (M, 3) define zero-roll cameras;
    ``occluder`` is the surface that may hide a patch and how far off it the patch may lie.
    ``progress`` is called with the number of viewpoints finished after each chunk.
    """
    positions = np.asarray(positions, dtype=np.float64)
    m, n = len(positions), len(patches)
    if m == 0 or n == 0:
        return sp.csr_matrix((m, n), dtype=bool)
    rotations = look_rotations(np.asarray(directions, dtype=np.float64)).astype(np.float32)
    translations = -np.einsum("mij,mj->mi", rotations, positions.astype(np.float32))
    centroids = patches.centroids.astype(np.float32)
    normals = patches.normals.astype(np.float32)
    corners_t = np.transpose(patches.corners, (2, 1, 0)).reshape(3, -1).astype(np.float32)
    normal_offset = np.einsum("nk,nk->n", normals, centroids)  # n . c, (N,)
    cos_limit = max(float(np.cos(constraints.max_incidence_rad)), 1e-7)
    tolerance = np.broadcast_to(np.asarray(occluder.tolerance_m, dtype=np.float32), (n,))
    chunk = max(1, pairs_per_chunk // n)
    rows: list[np.ndarray] = []
    cols: list[np.ndarray] = []
    for lo in range(0, m, chunk):
        hi = min(m, lo + chunk)
        pos = positions[lo:hi].astype(np.float32)
        to_patch = centroids[None, :, :] - pos[:, None, :]  # (C, N, 3)
        dist = np.sqrt(np.einsum("cnk,cnk->cn", to_patch, to_patch))
        facing = pos @ normals.T - normal_offset[None, :]  # n . (p - c) = cos(beta) * dist
        ok = ((dist >= constraints.fod_min_m) & (dist <= constraints.fod_max_m)
              & (facing >= cos_limit * dist))
        ok &= _in_view(rotations[lo:hi], translations[lo:hi], corners_t, intrinsics)
        ci, pj = np.nonzero(ok)
        if len(ci):
            d = dist[ci, pj]
            rays = to_patch[ci, pj] / d[:, None]
            hit_distance, _ = occluder.caster.first_hit(pos[ci], rays)
            cos_beta = np.maximum(facing[ci, pj] / d, 0.17)  # beyond 80 deg: capped
            clear = hit_distance >= d - tolerance[pj] / cos_beta
            ci, pj = ci[clear], pj[clear]
        rows.append(ci.astype(np.int64) + lo)
        cols.append(pj.astype(np.int64))
        if progress is not None:
            progress(hi - lo)
    row = np.concatenate(rows)
    col = np.concatenate(cols)
    data = np.ones(len(row), dtype=bool)
    return sp.csr_matrix((data, (row, col)), shape=(m, n), dtype=bool)


def may_see(points: np.ndarray, patches: PatchArrays, constraints: Constraints,
             chunk_pairs: int = 4_000_000) -> np.ndarray:
    """Whether each point (K, 3) could see at least one of ``patches``: within FOD max of its
    centroid and inside its viewing-angle cone (necessary, not sufficient), (K,) bool."""
    cos_limit = max(float(np.cos(constraints.max_incidence_rad)), 1e-7)
    result = np.zeros(len(points), dtype=bool)
    if len(patches) == 0:
        return result
    offset = np.einsum("nk,nk->n", patches.normals, patches.centroids)
    centroid_sq = np.einsum("nk,nk->n", patches.centroids, patches.centroids)
    step = max(1, chunk_pairs // len(patches))
    for lo in range(0, len(points), step):
        p = points[lo:lo + step]
        dist = np.sqrt(np.maximum(centroid_sq[None, :] - 2.0 * p @ patches.centroids.T
                                  + np.einsum("ci,ci->c", p, p)[:, None], 0.0))
        facing = p @ patches.normals.T - offset[None, :]
        result[lo:lo + step] = np.any((dist <= constraints.fod_max_m)
                                      & (facing >= cos_limit * dist), axis=1)
    return result


def _in_view(rotations: np.ndarray, translations: np.ndarray, corners_t: np.ndarray,
             intrinsics: Intrinsics) -> np.ndarray:
    """Whether all corners of each patch project into each camera's image, (C, N).

    ``rotations`` (C, 3, 3) and ``translations`` (C, 3) are ``cam_from_world``; ``corners_t``
    (3, 3N) holds corner k of patch j in column k N + j. The pixel-range test
    -0.5 <= u <= W - 0.5 (likewise v) is applied as four frustum half-spaces, which also imply
    that the point lies in front of the camera.
    """
    w, h = intrinsics.width, intrinsics.height
    fx, fy, cx, cy = intrinsics.fx, intrinsics.fy, intrinsics.cx, intrinsics.cy
    planes_cam = np.array([[fx, 0.0, cx + 0.5], [-fx, 0.0, w - 0.5 - cx],
                           [0.0, fy, cy + 0.5], [0.0, -fy, h - 0.5 - cy]], dtype=np.float32)
    planes = np.einsum("pk,ckj->cpj", planes_cam, rotations)  # world-frame normals (C, 4, 3)
    offsets = np.einsum("pk,ck->cp", planes_cam, translations)  # (C, 4)
    c = len(rotations)
    side = planes.reshape(4 * c, 3) @ corners_t  # (4C, 3N)
    side += offsets.reshape(4 * c, 1)
    inside = (side >= 0).reshape(c, 12, -1)  # 4 half-spaces x 3 corners
    result = inside[:, 0].copy()
    for k in range(1, 12):
        result &= inside[:, k]
    return result
