"""The evaluation's metrics: pure functions of numpy arrays (points in metres, world frame).

- accuracy: distance from each reconstructed point to the target mesh; precision = share of
  points within tau (Tanks and Temples);
- completeness: share of surface samples within tau of a reconstructed point;
  F = 2PR / (P + R);
- per patch: the share of the patch's surface samples within tau of a point;
- observing images: distinct images whose SfM track points lie on a patch;
- camera poses: centre distance and rotation angle between estimated and true poses.
- inspection: per capture, each patch's projected area, distance and incidence at the true
  pose; which images show and inspect each patch; the claimed -> flown -> inspected ->
  realised chain.

Nearest-surface distances (accuracy, and assigning points to patches) are exact point-triangle
distances over candidate triangles (:class:`SurfaceIndex`): the triangles of the 4 nearest of a
dense surface sample (>= 400k points plus every triangle's centroid and a corner) and every
triangle sharing a vertex with the nearest one's triangle. It misses the true nearest triangle
only when none of these is it; against trimesh's exact ``closest_point`` on the statue (18k
points within ~tau of the surface, 2k outliers) 0.5 % of the distances differed, by at most
1.8e-4 m (1.5 % of tau); it is ~3x faster.
"""

from __future__ import annotations

import numpy as np
import trimesh
from scipy.spatial import cKDTree

from vpsim.core.arrays import concat_ranges
from vpsim.core.camera import Intrinsics, camera_centre
from vpsim.scene.exterior import random_points

DENSE_SAMPLES = 400_000  # the candidate index of nearest-surface queries
CHUNK = 20_000  # points per nearest-surface query


def surface_samples(target: trimesh.Trimesh, exclude_faces: np.ndarray, count: int,
                    seed: int) -> tuple[np.ndarray, np.ndarray]:
    """``count`` points uniform by area on the faces of ``target`` not in ``exclude_faces``
    (F,) bool. Returns points (S, 3) and the index (S,) of the target face each lies on."""
    triangles = np.asarray(target.triangles, dtype=np.float64)
    keep = np.flatnonzero(~np.asarray(exclude_faces, dtype=bool))
    tri = triangles[keep]
    area = 0.5 * np.linalg.norm(np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0]), axis=1)
    if count <= 0 or len(tri) == 0 or not area.sum() > 0:
        return np.zeros((0, 3)), np.zeros(0, dtype=np.int64)
    rng = np.random.default_rng(seed)
    pick = rng.choice(len(tri), size=count, p=area / area.sum())
    return random_points(tri[pick], rng), keep[pick]


def distances(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Distance (N,) from each point of ``a`` (N, 3) to its nearest neighbour in ``b`` (M, 3);
    +inf for all when ``b`` is empty."""
    a = np.asarray(a, dtype=np.float64).reshape(-1, 3)
    b = np.asarray(b, dtype=np.float64).reshape(-1, 3)
    if len(b) == 0:
        return np.full(len(a), np.inf)
    if len(a) == 0:
        return np.zeros(0)
    d, _ = cKDTree(b).query(a, k=1, workers=-1)
    return d


class SurfaceIndex:
    """Nearest-triangle queries on a mesh (see the module notes for the method and its bound)."""

    def __init__(self, mesh: trimesh.Trimesh, dense: int = DENSE_SAMPLES, seed: int = 0) -> None:
        self.triangles = np.asarray(mesh.triangles, dtype=np.float64)
        faces = np.asarray(mesh.faces)
        n = len(faces)
        count = max(dense, 4 * n)
        points, face = surface_samples(mesh, np.zeros(n, bool), count, seed)
        points = np.vstack([points, self.triangles.mean(axis=1), self.triangles[:, 0]])
        self.sample_face = np.concatenate([face, np.arange(n), np.arange(n)])
        self.tree = cKDTree(points)
        # faces sharing a vertex with each face (CSR: ring_ptr, ring)
        vertex = faces.ravel()
        owner = np.repeat(np.arange(n), 3)
        order = np.argsort(vertex, kind="stable")
        vertex, owner = vertex[order], owner[order]
        starts = np.searchsorted(vertex, np.arange(len(mesh.vertices) + 1))
        corner = faces.ravel()
        lengths = starts[corner + 1] - starts[corner]
        pair_face = np.repeat(np.repeat(np.arange(n), 3), lengths)
        pair_other = owner[concat_ranges(starts[corner], starts[corner + 1])]
        key = np.unique(pair_face.astype(np.int64) * n + pair_other)
        self.ring = key % n
        self.ring_ptr = np.searchsorted(key // n, np.arange(n + 1))

    def query(self, points: np.ndarray, k: int = 4,
              ring: bool = True) -> tuple[np.ndarray, np.ndarray]:
        """Distance (N,) to the surface and the nearest triangle (N,) of each point (N, 3).
        ``ring=False`` skips the second pass over the best triangle's neighbours (faster,
        may pick a farther triangle in concave places)."""
        points = np.asarray(points, dtype=np.float64).reshape(-1, 3)
        dist = np.empty(len(points))
        face = np.empty(len(points), dtype=np.int64)
        k = min(k, len(self.sample_face))
        for s in range(0, len(points), CHUNK):
            p = points[s:s + CHUNK]
            _, idx = self.tree.query(p, k=k, workers=-1)
            cand = self.sample_face[idx.reshape(len(p), k)]
            d, f = self._best(p, np.repeat(np.arange(len(p)), k), cand.ravel())
            if ring:
                lengths = self.ring_ptr[f + 1] - self.ring_ptr[f]
                rows = np.repeat(np.arange(len(p)), lengths)
                neighbours = self.ring[concat_ranges(self.ring_ptr[f], self.ring_ptr[f + 1])]
                d2, f2 = self._best(p, rows, neighbours)
                better = d2 < d
                d[better], f[better] = d2[better], f2[better]
            dist[s:s + len(p)], face[s:s + len(p)] = d, f
        return dist, face

    def _best(self, p: np.ndarray, rows: np.ndarray,
              cols: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Per point of ``p``: the smallest distance over its (row, triangle) pairs."""
        q = trimesh.triangles.closest_point(self.triangles[cols], p[rows])
        d = np.linalg.norm(q - p[rows], axis=1)
        best = np.full(len(p), np.inf)
        np.minimum.at(best, rows, d)
        hit = d <= best[rows]
        face = np.full(len(p), -1, dtype=np.int64)
        face[rows[hit]] = cols[hit]
        return best, face


def precision_recall_f(acc_dist: np.ndarray, comp_dist: np.ndarray,
                       tau: float) -> tuple[float, float, float]:
    """Tanks and Temples at threshold ``tau``: precision = share of reconstructed points within
    tau of the target (acc_dist (N,)), recall (completeness) = share of surface samples within tau
    of a reconstructed point (comp_dist (S,)), F = 2PR / (P + R) (0 when P + R = 0)."""
    precision = float(np.mean(np.asarray(acc_dist) <= tau)) if len(acc_dist) else 0.0
    recall = float(np.mean(np.asarray(comp_dist) <= tau)) if len(comp_dist) else 0.0
    return precision, recall, f_score(precision, recall)


def f_score(precision: float, recall: float) -> float:
    """The harmonic mean 2PR / (P + R) of two shares (0 when P + R = 0)."""
    return 2.0 * precision * recall / (precision + recall) if precision + recall > 0 else 0.0


def crop(points: np.ndarray, bounds: np.ndarray, tau: float,
         dist_to_target: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Which points (N, 3) to drop before the metrics: ``outside`` the target's ``bounds``
    (2, 3) grown by tau, or ``ground`` (below z = tau and farther than tau from the target,
    given ``dist_to_target`` (N,)). Returns the two masks (N,) bool, disjoint."""
    lo, hi = np.asarray(bounds)[0] - tau, np.asarray(bounds)[1] + tau
    outside = np.any((points < lo) | (points > hi), axis=1)
    ground = ~outside & (points[:, 2] < tau) & (dist_to_target > tau)
    return outside, ground


def patch_shares(sample_patch: np.ndarray, comp_dist: np.ndarray, tau: float,
                 n_patches: int) -> tuple[np.ndarray, np.ndarray]:
    """Per patch: the share (P,) of its surface samples within tau of a reconstructed point
    (NaN where a patch got no sample) and the number of samples (P,)."""
    n = np.bincount(sample_patch, minlength=n_patches).astype(np.int64)
    hit = np.bincount(sample_patch, weights=(np.asarray(comp_dist) <= tau).astype(float),
                      minlength=n_patches)
    with np.errstate(invalid="ignore", divide="ignore"):
        share = np.where(n > 0, hit / np.maximum(n, 1), np.nan)
    return share, n


def observing_image_counts(point_patch: np.ndarray, on_surface: np.ndarray,
                           track_point: np.ndarray, track_image: np.ndarray,
                           n_patches: int) -> np.ndarray:
    """Per patch (P,): the number of distinct images with a track element of a point that lies
    on the patch. point_patch (K,) nearest patch of each sparse point, on_surface (K,) bool
    whether it counts (within tau of the target); track_point, track_image (E,): the track
    elements (index of the point, image id)."""
    track_point = np.asarray(track_point, dtype=np.int64)
    track_image = np.asarray(track_image, dtype=np.int64)
    ok = np.asarray(on_surface, bool)[track_point] if len(track_point) else np.zeros(0, bool)
    patch = np.asarray(point_patch, dtype=np.int64)[track_point[ok]]
    pairs = np.unique(np.stack([patch, track_image[ok]], axis=1), axis=0) \
        if ok.any() else np.zeros((0, 2), np.int64)
    return np.bincount(pairs[:, 0], minlength=n_patches).astype(np.int64)


def pose_errors(r_est: np.ndarray, t_est: np.ndarray, r_true: np.ndarray,
                t_true: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Camera-centre distance (M,) m and rotation angle (M,) deg between estimated and true
    ``cam_from_world`` poses (R (M, 3, 3), t (M, 3))."""
    c_est, c_true = camera_centre(r_est, t_est), camera_centre(r_true, t_true)
    relative = np.einsum("mij,mkj->mik", r_est, r_true)
    cos = (np.trace(relative, axis1=1, axis2=2) - 1.0) / 2.0
    return np.linalg.norm(c_est - c_true, axis=1), np.degrees(np.arccos(np.clip(cos, -1, 1)))


def confusion(claimed: np.ndarray, realised: np.ndarray) -> dict:
    """Counts of the four cells (and the two margins) of claimed (P,) bool against realised
    (P,) bool."""
    claimed, realised = np.asarray(claimed, bool), np.asarray(realised, bool)
    return {"claimed": int(claimed.sum()), "realised": int(realised.sum()),
            "claimed_and_realised": int((claimed & realised).sum()),
            "claimed_not_realised": int((claimed & ~realised).sum()),
            "realised_not_claimed": int((~claimed & realised).sum()),
            "neither": int((~claimed & ~realised).sum())}


def distances_in_box(index: SurfaceIndex, points: np.ndarray, bounds: np.ndarray,
                     tau: float) -> np.ndarray:
    """Distance (N,) from each point (N, 3) to the surface of ``index``; +inf for the points
    outside ``bounds`` (2, 3) grown by tau on every side (not queried)."""
    lo, hi = bounds[0] - tau, bounds[1] + tau
    inside = np.all((points >= lo) & (points <= hi), axis=1)
    dist = np.full(len(points), np.inf)
    dist[inside] = index.query(points[inside])[0]
    return dist


def precision_curve(acc_dist: np.ndarray, comp_dist: np.ndarray,
                    taus: list[float]) -> list[dict]:
    """:func:`precision_recall_f` at each threshold of ``taus`` (m): one
    {tau_m, precision, completeness, f_score} per threshold."""
    curve = []
    for value in taus:
        p, r, fs = precision_recall_f(acc_dist, comp_dist, value)
        curve.append({"tau_m": value, "precision": p, "completeness": r, "f_score": fs})
    return curve


def realised_shares(sample_patch: np.ndarray, comp_dist: np.ndarray, tau: float,
                    centroids: np.ndarray, points: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """:func:`patch_shares` of the P patches with centroids (P, 3), where a patch too small to
    get a sample is judged by its centroid instead (share 1 when it lies within tau of one of
    the reconstructed ``points`` (K, 3), else 0). Returns the share (P,) and samples (P,)."""
    share, n = patch_shares(sample_patch, comp_dist, tau, len(centroids))
    empty = np.flatnonzero(n == 0)
    if len(empty):
        share[empty] = (distances(centroids[empty], points) <= tau).astype(float)
    return share, n


def capture_geometry(corners: np.ndarray, rotation: np.ndarray, translation: np.ndarray,
                     intrinsics: Intrinsics) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Each patch (corners (P, 3, 3) m) as one camera (``cam_from_world`` R (3, 3), t (3,),
    pinhole ``intrinsics``) sees it: its projected area (P,) px² (inf when a corner lies
    behind the camera; distortion not modelled), the distance (P,) m from the camera centre to
    its centroid and the cosine (P,) of the angle between its normal and the ray to the
    camera."""
    corners = np.asarray(corners, dtype=np.float64)
    rotation = np.asarray(rotation, dtype=np.float64)
    cam = corners @ rotation.T + np.asarray(translation, dtype=np.float64)  # (P, 3, 3)
    z = cam[..., 2]
    front = np.all(z > 0, axis=1)
    safe = np.where(z > 0, z, 1.0)
    u = intrinsics.fx * cam[..., 0] / safe
    v = intrinsics.fy * cam[..., 1] / safe
    area = 0.5 * np.abs((u[:, 1] - u[:, 0]) * (v[:, 2] - v[:, 0])
                        - (u[:, 2] - u[:, 0]) * (v[:, 1] - v[:, 0]))
    area = np.where(front, area, np.inf)
    centroids = corners.mean(axis=1)
    normal = np.cross(corners[:, 1] - corners[:, 0], corners[:, 2] - corners[:, 0])
    normal /= np.maximum(np.linalg.norm(normal, axis=1, keepdims=True), 1e-300)
    to_camera = camera_centre(rotation, np.asarray(translation, dtype=np.float64)) - centroids
    distance = np.linalg.norm(to_camera, axis=1)
    cos_incidence = np.einsum("pk,pk->p", normal, to_camera) / np.maximum(distance, 1e-300)
    return area, distance, cos_incidence


def image_inspection(pixels: np.ndarray, area: np.ndarray, gsd_mm: np.ndarray,
                     cos_incidence: np.ndarray, gsd_limit_mm: float, cos_limit: float,
                     min_pixels: int, min_share: float) -> tuple[np.ndarray, np.ndarray]:
    """Per patch, over C images: how many images show it, (P,), and how many inspect it, (P,).

    An image *shows* a patch when at least ``min_pixels`` of its pixels and ``min_share`` of
    its projected ``area`` (C, P) px² are the patch's (``pixels`` (C, P), unoccluded pixels
    from the renderer); it *inspects* it when it shows it at a GSD ``gsd_mm`` (C, P) mm/px no
    coarser than ``gsd_limit_mm`` and with the cosine of the incidence ``cos_incidence``
    (C, P) at least ``cos_limit``."""
    pixels = np.asarray(pixels, dtype=np.float64)
    shows = (pixels >= min_pixels) & (pixels >= min_share * np.asarray(area))
    inspects = (shows & (np.asarray(gsd_mm) <= gsd_limit_mm * (1.0 + 1e-9))
                & (np.asarray(cos_incidence) >= cos_limit - 1e-12))
    return shows.sum(axis=0).astype(np.int64), inspects.sum(axis=0).astype(np.int64)


def inspection_chain(claimed: np.ndarray, flown: np.ndarray, inspected: np.ndarray | None,
                     realised: np.ndarray | None) -> dict:
    """The claimed -> flown -> inspected -> realised chain over P patches (each (P,) bool;
    None: that link was not measured): how many claimed patches survive each link (monotone:
    each count is of the patches surviving every link before), how many each link lost
    ("not_flown", "not_inspected", "not_realised") and which ("lost_ids")."""
    alive = np.asarray(claimed, bool)
    chain: dict = {"claimed": int(alive.sum())}
    lost: dict = {}
    lost_ids: dict = {}
    for link, loss, kept in (("flown", "not_flown", flown),
                             ("inspected", "not_inspected", inspected),
                             ("realised", "not_realised", realised)):
        if kept is None:
            chain[link] = lost[loss] = lost_ids[loss] = None
            continue
        survivors = alive & np.asarray(kept, bool)
        ids = np.flatnonzero(alive & ~survivors)
        chain[link], lost[loss], lost_ids[loss] = int(survivors.sum()), len(ids), ids.tolist()
        alive = survivors
    return {**chain, "lost": lost, "lost_ids": lost_ids}
