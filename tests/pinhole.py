"""A reference pinhole camera for the tests: Eq. 5 of the paper (u = K E p) and an exact
rasteriser of projected triangles, to check the renderer and the planner's camera against."""

from __future__ import annotations

import numpy as np

from vpsim.core.camera import Intrinsics


def project(points: np.ndarray, rotations: np.ndarray, translations: np.ndarray,
            intrinsics: Intrinsics) -> tuple[np.ndarray, np.ndarray]:
    """Project world points (N, 3) into M cameras (Eq. 5: u = K E p).

    Returns pixel coordinates (M, N, 2) and depths along the optical axis (M, N) in metres;
    points behind the camera have depth <= 0 and meaningless pixel coordinates.
    """
    cam = np.einsum("mij,nj->mni", rotations, points) + translations[:, None, :]
    depth = cam[..., 2]
    safe = np.where(np.abs(depth) > 1e-12, depth, 1e-12)
    u = intrinsics.fx * cam[..., 0] / safe + intrinsics.cx
    v = intrinsics.fy * cam[..., 1] / safe + intrinsics.cy
    return np.stack([u, v], axis=-1), depth


def silhouette(vertices: np.ndarray, faces: np.ndarray, intrinsics: Intrinsics,
               rotation: np.ndarray, translation: np.ndarray) -> np.ndarray:
    """The pixels (H, W) bool whose centre lies in (or on the edge of) one of the triangles
    (vertices (V, 3) m, faces (F, 3)) projected through K and ``cam_from_world``: the mask an
    exact renderer gives. Triangles reaching behind the camera are left out."""
    uv, depth = project(np.asarray(vertices, float), rotation[None], translation[None],
                        intrinsics)
    faces = np.asarray(faces)
    faces = faces[np.all(depth[0][faces] > 0, axis=1)]
    return fill_triangles(uv[0], faces, intrinsics.width, intrinsics.height)


def fill_triangles(uv: np.ndarray, faces: np.ndarray, width: int, height: int) -> np.ndarray:
    """Pixels (height, width) bool whose centre lies in (or on the edge of) a triangle with
    pixel-coordinate corners ``uv[faces]`` (uv (V, 2), faces (F, 3))."""
    tri = np.asarray(uv, float)[np.asarray(faces)]  # (F, 3, 2)
    out = np.zeros((height, width), dtype=bool)
    lo = np.clip(np.ceil(tri.min(axis=1)), 0, [width, height]).astype(int)
    hi = np.clip(np.floor(tri.max(axis=1)), -1, [width - 1, height - 1]).astype(int)
    for f in np.flatnonzero(np.all(hi >= lo, axis=1)):
        (x0, y0), (x1, y1) = lo[f], hi[f]
        py, px = np.mgrid[y0:y1 + 1, x0:x1 + 1]
        a, b, c = tri[f]
        e = [(q[0] - p[0]) * (py - p[1]) - (q[1] - p[1]) * (px - p[0])
             for p, q in ((a, b), (b, c), (c, a))]
        inside = (((e[0] >= 0) & (e[1] >= 0) & (e[2] >= 0))
                  | ((e[0] <= 0) & (e[1] <= 0) & (e[2] <= 0)))
        out[y0:y1 + 1, x0:x1 + 1] |= inside
    return out
