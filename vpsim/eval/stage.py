"""The evaluate stage: does the planner's claim hold in the actual reconstruction, patch by patch?

The plan claims every patch it covers is seen by >= gamma selected viewpoints. Here the
reconstructed points (recon/points.ply, world frame) are compared with the ground-truth target:

- accuracy: distance from each reconstructed point to the target mesh; precision = share of
  points within tau (Tanks and Temples);
- completeness: share of surface samples (uniform on the target, ground-contact faces excluded)
  within tau of a reconstructed point; F = 2PR / (P + R);
- per patch: realised share = share of the patch's surface samples within tau of a point; a
  patch is *realised* when that share is >= 0.5, *claimed* when the plan's patch count >= gamma;
- observing images: registered images whose SfM track points lie on the patch;
- camera poses: registered cameras (sparse/, world frame) against the true poses the flight
  recorded in captures.json.

Crop (the region of interest, decided before any metric): a reconstructed point is dropped when
it lies outside the target's bounding box grown by tau on every side, or when it is ground: below
z = tau and farther than tau from the target. What was dropped is counted in metrics.json.

Nearest-surface distances (accuracy, and assigning points to patches) are exact point-triangle
distances over candidate triangles: the triangles of the 4 nearest of a dense surface sample
(>= 400k points plus every triangle's centroid and a corner) and every triangle sharing a vertex
with the nearest one's triangle. It misses the true nearest triangle only when none of these is
it; against trimesh's exact ``closest_point`` on the statue (18k points within ~tau of the
surface, 2k outliers) 0.5 % of the distances differed, by at most 1.8e-4 m (1.5 % of tau); it
is ~3x faster. Surface samples are assigned to the patch with the nearest point on patches.ply
(same method on the patch mesh).

All metric functions are pure: numpy arrays in, arrays out.
"""

from __future__ import annotations

import csv
import io
import json
import logging
import time
from pathlib import Path
from typing import Any

import numpy as np
import trimesh
from scipy.spatial import cKDTree

from vpsim.core import artifacts
from vpsim.core.arrays import concat_ranges
from vpsim.core.errors import InputError
from vpsim.recon.stage import load_sparse_model, read_points_ply
from vpsim.scene.exterior import random_points
from vpsim.scene.stage import ground_faces

log = logging.getLogger(__name__)

METRICS_SCHEMA = artifacts.METRICS_SCHEMA
PLAN_SCHEMA = artifacts.PLAN_SCHEMA
RECON_SCHEMA = artifacts.RECON_SCHEMA
EVAL_ALGORITHM_VERSION = 1
TAU_FRACTION = 0.005  # default tau: 0.5 % of the target's bounding-box diagonal
CURVE_FRACTIONS = (0.001, 0.002, 0.003, 0.005, 0.0075, 0.01, 0.015, 0.02)
REALISED_SHARE = 0.5  # a patch is realised when this share of its surface is reconstructed
SURFACE_SAMPLES = 200_000
MAX_POINTS = 400_000  # larger clouds are subsampled (seeded) before any metric
DENSE_SAMPLES = 400_000  # the candidate index of nearest-surface queries
CHUNK = 20_000


# -- pure metric functions ------------------------------------------------------------------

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


def point_to_mesh_distance(points: np.ndarray, target: trimesh.Trimesh) -> np.ndarray:
    """Distance (N,) from each point (N, 3) to the surface of ``target`` (accuracy)."""
    if len(points) == 0:
        return np.zeros(0)
    return SurfaceIndex(target).query(points)[0]


def precision_recall_f(acc_dist: np.ndarray, comp_dist: np.ndarray,
                       tau: float) -> tuple[float, float, float]:
    """Tanks and Temples at threshold ``tau``: precision = share of reconstructed points within
    tau of the target (acc_dist (N,)), recall (completeness) = share of surface samples within tau
    of a reconstructed point (comp_dist (S,)), F = 2PR / (P + R) (0 when P + R = 0)."""
    precision = float(np.mean(np.asarray(acc_dist) <= tau)) if len(acc_dist) else 0.0
    recall = float(np.mean(np.asarray(comp_dist) <= tau)) if len(comp_dist) else 0.0
    return precision, recall, f_score(precision, recall)


def f_score(precision: float, recall: float) -> float:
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
    c_est = -np.einsum("mji,mj->mi", r_est, t_est)
    c_true = -np.einsum("mji,mj->mi", r_true, t_true)
    relative = np.einsum("mij,mkj->mik", r_est, r_true)
    cos = (np.trace(relative, axis1=1, axis2=2) - 1.0) / 2.0
    return np.linalg.norm(c_est - c_true, axis=1), np.degrees(np.arccos(np.clip(cos, -1, 1)))


def confusion(claimed: np.ndarray, realised: np.ndarray) -> dict:
    claimed, realised = np.asarray(claimed, bool), np.asarray(realised, bool)
    return {"claimed": int(claimed.sum()), "realised": int(realised.sum()),
            "claimed_and_realised": int((claimed & realised).sum()),
            "claimed_not_realised": int((claimed & ~realised).sum()),
            "realised_not_claimed": int((~claimed & realised).sum()),
            "neither": int((~claimed & ~realised).sum())}


# -- inputs -----------------------------------------------------------------------------------

def _load_mesh(path: Path, what: str) -> trimesh.Trimesh:
    if not path.is_file():
        raise InputError(f"the plan's {what} mesh is missing", path)
    try:
        mesh = trimesh.load(path, process=False, force="mesh")
    except Exception as exc:
        raise InputError(f"cannot read the {what} mesh ({exc})", path) from exc
    if not isinstance(mesh, trimesh.Trimesh) or len(mesh.faces) == 0:
        raise InputError(f"the {what} mesh has no faces", path)
    return mesh


def _image_key(name: str) -> str:
    return Path(str(name)).name


# -- the stage ------------------------------------------------------------------------------

def run_evaluation(plan_path: Path, recon_dir: Path, out_dir: Path, tau_m: float | None = None,
                   *, samples: int = SURFACE_SAMPLES, seed: int = 0) -> Path:
    """Evaluate the reconstruction in ``recon_dir`` against the plan at ``plan_path``; write
    metrics.json, patches.csv and report.html into ``out_dir``; return metrics.json's path.

    ``tau_m`` defaults to 0.5 % of the target's bounding-box diagonal. Skipped when metrics.json
    exists for the same inputs and settings.
    """
    start = time.perf_counter()
    timings: dict[str, float] = {}
    plan_path = artifacts.plan_json_path(plan_path)
    recon_dir, out_dir = Path(recon_dir), Path(out_dir)
    plan = artifacts.read_record(plan_path, artifacts.PLAN_SCHEMA,
                                 missing="no plan.json (run the plan stage first)")
    try:
        gamma = int(plan["gamma"])
        counts = np.asarray(plan["patch_counts"], dtype=np.int64)
        mesh_path = plan_path.parent / plan["scene"]["mesh"]
        patches_path = plan_path.parent / plan["scene"]["patches"]
        scene_path = plan_path.parent / str(plan["scene"].get("scene_json", "scene.json"))
    except (KeyError, TypeError, ValueError) as exc:
        raise InputError(f"plan.json lacks gamma, patch_counts or scene paths ({exc})",
                         plan_path) from exc
    if scene_path.is_file():  # the meshes read below are as the scene stage wrote them
        artifacts.check_outputs(scene_path, artifacts.read_record(scene_path,
                                                                  artifacts.SCENE_SCHEMA))
    if not recon_dir.is_dir():
        raise InputError("no reconstruction folder", recon_dir)
    summary_path = recon_dir / "summary.json"
    summary = artifacts.read_record(summary_path,
                                    missing="no summary.json (run the reconstruct stage first)")
    if summary.get("schema") != RECON_SCHEMA:
        raise InputError(f"schema is {summary.get('schema')!r}, expected {RECON_SCHEMA!r}",
                         summary_path)
    artifacts.check_outputs(summary_path, summary)
    flight_dir = (recon_dir / summary["flight"]) if summary.get("flight") else None
    captures_path = flight_dir / "captures.json" if flight_dir else None
    points_path = recon_dir / "points.ply"
    if not points_path.is_file() and (recon_dir / "sparse.ply").is_file():
        points_path = recon_dir / "sparse.ply"
    sparse_files = sorted((recon_dir / "sparse").rglob("*.bin")) \
        if (recon_dir / "sparse").is_dir() else []
    metrics_path = out_dir / "metrics.json"
    input_hash = artifacts.settings_hash(
        plan_path, mesh_path, patches_path, summary_path, points_path,
        captures_path if captures_path else None, *sparse_files,
        {"tau_m": tau_m, "samples": samples, "seed": seed}, EVAL_ALGORITHM_VERSION)
    if artifacts.current_record(metrics_path, METRICS_SCHEMA, input_hash) is not None:
        log.info("evaluation is up to date: %s", metrics_path)
        return metrics_path

    t0 = time.perf_counter()
    target = _load_mesh(mesh_path, "target")
    patches = _load_mesh(patches_path, "patches")
    n_patches = len(patches.faces)
    if len(counts) != n_patches:
        raise InputError(f"patch_counts has {len(counts)} entries but patches.ply has "
                         f"{n_patches} faces", plan_path)
    bounds = np.array([target.vertices.min(axis=0), target.vertices.max(axis=0)])
    diagonal = float(np.linalg.norm(bounds[1] - bounds[0]))
    tau = float(tau_m) if tau_m is not None else TAU_FRACTION * diagonal
    if not (np.isfinite(tau) and tau > 0):
        raise InputError(f"tau must be a positive number of metres, not {tau_m}")
    captures = None
    if captures_path is not None and captures_path.is_file():
        captures = artifacts.read_record(captures_path, missing="no captures.json")
        artifacts.check_outputs(captures_path, captures, missing_ok=True)
    elif captures_path is not None:
        log.warning("no flight record at %s: pose errors and capture failures are not reported",
                    captures_path)
    route = None
    if captures is not None:
        route_path = flight_dir / str(captures.get("route", "route.json"))
        if route_path.is_file():
            try:
                route = json.loads(route_path.read_text(encoding="utf-8"))
            except (OSError, ValueError):
                log.warning("unreadable route: %s", route_path)
    failure = summary.get("failure") or None
    points = np.zeros((0, 3))
    if not failure:
        if points_path.is_file():
            points = read_points_ply(points_path)[0]
            if len(points) == 0:
                failure = f"the reconstruction has no points ({points_path.name} is empty)"
        else:
            failure = "the reconstruction has no points (no points.ply)"
    model = load_sparse_model(recon_dir) if not failure or (recon_dir / "sparse").is_dir() else None
    timings["load"] = time.perf_counter() - t0

    # surface samples and their patches
    t0 = time.perf_counter()
    ground = ground_faces(target, diagonal)
    sample_points, _ = surface_samples(target, ground, samples, seed)
    patch_index = SurfaceIndex(patches, dense=min(DENSE_SAMPLES, 50 * n_patches), seed=seed)
    _, sample_patch = patch_index.query(sample_points)
    target_index = SurfaceIndex(target, seed=seed)
    surface_area = float(target.area_faces[~ground].sum())
    timings["samples"] = time.perf_counter() - t0

    # the reconstructed points: subsample, crop, accuracy, completeness
    t0 = time.perf_counter()
    n_loaded = len(points)
    rng = np.random.default_rng(seed)
    if n_loaded > MAX_POINTS:
        pick = np.sort(rng.choice(n_loaded, MAX_POINTS, replace=False))
        points = points[pick]
    lo, hi = bounds[0] - tau, bounds[1] + tau
    inside = np.all((points >= lo) & (points <= hi), axis=1)
    dist = np.full(len(points), np.inf)
    dist[inside] = target_index.query(points[inside])[0]
    outside, on_ground = crop(points, bounds, tau, dist)
    kept = ~outside & ~on_ground
    acc = dist[kept]
    kept_points = points[kept]
    comp = distances(sample_points, kept_points)
    timings["points"] = time.perf_counter() - t0
    if not failure and len(kept_points) == 0:
        failure = (f"no reconstructed point lies near the target ({len(points)} points, "
                   "all cropped out)")
    if failure:
        acc = np.zeros(0)
        comp = np.full(len(sample_points), np.inf)
        kept_points = np.zeros((0, 3))
    precision, completeness, f = precision_recall_f(acc, comp, tau)
    curve_taus = sorted({round(fr * diagonal, 12) for fr in CURVE_FRACTIONS} | {tau})
    curve = []
    for value in curve_taus:
        p, r, fs = precision_recall_f(acc, comp, value)
        curve.append({"tau_m": value, "precision": p, "completeness": r, "f_score": fs})

    # per patch
    share, n_samples = patch_shares(sample_patch, comp, tau, n_patches)
    empty = np.flatnonzero(n_samples == 0)
    centroids = np.asarray(patches.triangles).mean(axis=1)
    if len(empty):  # a patch too small to get a sample: judge it by its centroid
        share[empty] = (distances(centroids[empty], kept_points) <= tau).astype(float)
    claimed = counts >= gamma
    realised = share >= REALISED_SHARE
    table = confusion(claimed, realised)

    # sparse model: observing images and camera poses
    t0 = time.perf_counter()
    observing = None
    registered_model: dict[str, tuple[np.ndarray, np.ndarray]] = {}
    n_sparse = 0
    if model is not None:
        for image in model.images.values():
            if image.has_pose:
                pose = image.cam_from_world()
                matrix = np.asarray(pose.matrix())
                registered_model[_image_key(image.name)] = (matrix[:, :3], matrix[:, 3])
        ids, xyz, track_point, track_image = [], [], [], []
        for k, (pid, point) in enumerate(model.points3D.items()):
            ids.append(pid)
            xyz.append(point.xyz)
            for element in point.track.elements:
                track_point.append(k)
                track_image.append(element.image_id)
        xyz = np.asarray(xyz, dtype=np.float64).reshape(-1, 3)
        n_sparse = len(xyz)
        if not failure and n_sparse:
            in_box = np.all((xyz >= lo) & (xyz <= hi), axis=1)
            sparse_dist = np.full(n_sparse, np.inf)
            sparse_dist[in_box] = target_index.query(xyz[in_box])[0]
            _, point_patch = patch_index.query(xyz)
            observing = observing_image_counts(point_patch, sparse_dist <= tau,
                                               np.asarray(track_point), np.asarray(track_image),
                                               n_patches)
        else:
            observing = np.zeros(n_patches, dtype=np.int64)
    images, pose_pos, pose_rot = _image_records(summary, captures, registered_model, failure)
    timings["sparse"] = time.perf_counter() - t0

    n_images = int(summary.get("n_images") or len(images))
    registered_images = int(sum(1 for im in images if im["registered"])) if images else \
        int(summary.get("registered") or 0)
    if failure and model is None:
        registered_images = int(summary.get("registered") or 0)
    claimed_coverage = float(claimed.mean()) if n_patches else 0.0
    realised_coverage = float(realised.mean()) if n_patches else 0.0
    claimed_not_realised = np.flatnonzero(claimed & ~realised)
    spacing = float(np.sqrt(surface_area / max(len(sample_points), 1)))
    metrics: dict[str, Any] = {
        "schema": METRICS_SCHEMA,
        "input_hash": input_hash,
        "plan": artifacts.relative_path(plan_path, out_dir),
        "recon": artifacts.relative_path(recon_dir, out_dir),
        "flight": artifacts.relative_path(flight_dir, out_dir)
        if flight_dir is not None and captures is not None else None,
        "scene": plan.get("scene", {}).get("name"),
        "surface": plan.get("scene", {}).get("surface"),
        "method": plan.get("method"),
        "gamma": gamma,
        "n_patches": n_patches,
        "failure": failure,
        "claimed_coverage": claimed_coverage,
        "plan_coverage": plan.get("coverage"),
        "realised_coverage": realised_coverage,
        "realised_share_threshold": REALISED_SHARE,
        "n_images": n_images,
        "registered_images": registered_images,
        "tau_m": tau,
        "tau_definition": "given" if tau_m is not None else
        f"{TAU_FRACTION * 100:g} % of the target's bounding-box diagonal",
        "diagonal_m": diagonal,
        "accuracy_m": {**artifacts.summary_stats(acc),
                       "mean": float(acc.mean()) if len(acc) else None},
        "precision": precision,
        "completeness": completeness,
        "f_score": f,
        "patches": {k: table[k] for k in ("claimed", "realised", "claimed_not_realised",
                                          "realised_not_claimed")},
        "patch_table": table,
        "claimed_not_realised_ids": claimed_not_realised.tolist(),
        "curve": curve,
        "pose_error": {"n": len(pose_pos), "position_m": artifacts.summary_stats(pose_pos),
                       "rotation_deg": artifacts.summary_stats(pose_rot)},
        "images": images,
        "points": {
            "file": points_path.name if points_path.is_file() else None,
            "loaded": n_loaded,
            "used": len(points),
            "subsampled_to": MAX_POINTS if n_loaded > MAX_POINTS else None,
            "cropped_outside_bbox": int(outside.sum()),
            "cropped_ground": int(on_ground.sum()),
            "kept": int(kept.sum()),
            "crop": "dropped: outside the target's bounding box grown by tau, or below "
                    "z = tau and farther than tau from the target (ground)",
            "sparse_points": n_sparse,
        },
        "surface_samples": {
            "count": len(sample_points),
            "seed": seed,
            "area_m2": surface_area,
            "mean_spacing_m": spacing,
            "ground_faces_excluded": int(ground.sum()),
            "patch_assignment": "nearest point on patches.ply",
            "patches_without_samples": len(empty),
        },
        "distance_method": "exact point-triangle distance over candidate triangles (the 4 "
                           "nearest dense-sample triangles and the 1-ring of the nearest)",
        "observing_images_definition": "distinct registered images with a track element of an "
                                       "SfM point within tau of the target whose nearest patch "
                                       "is this one" if observing is not None else None,
        "reconstruction": {k: summary.get(k) for k in ("n_points", "mean_reprojection_error_px",
                                                       "alignment", "dense", "timings_s")},
        "flight_summary": {
            "missed": (captures or {}).get("missed", []),
            "skipped": (captures or {}).get("skipped", []),
        },
        "timings_s": timings,
    }
    if spacing > tau / 2:
        log.warning("surface samples %.3g m apart on average, coarse for tau = %.3g m",
                    spacing, tau)

    t0 = time.perf_counter()
    rows = _patch_rows(centroids, patches, counts, claimed, share, realised, n_samples,
                       observing)
    artifacts.write_bytes(out_dir / "patches.csv", _csv_bytes(rows))
    from vpsim.eval.report import ReportData, write_report

    data = ReportData(
        metrics=metrics, patch_corners=np.asarray(patches.triangles), claimed_views=counts,
        realised_share=share, claimed=claimed, realised=realised, observing=observing,
        accuracy=acc, pose_position_m=pose_pos, pose_rotation_deg=pose_rot,
        viewpoints=plan.get("viewpoints", []), route=route, flight_dir=flight_dir,
        captures=captures, rows=rows)
    write_report(out_dir / "report.html", data)
    timings["report"] = time.perf_counter() - t0
    timings["total"] = time.perf_counter() - start
    metrics["timings_s"] = {k: round(v, 3) for k, v in timings.items()}
    metrics["outputs"] = artifacts.output_digests(out_dir, [out_dir / "patches.csv",
                                                            out_dir / "report.html"])
    artifacts.write_json(metrics_path, metrics)
    log.info("evaluation: claimed %.1f %%, realised %.1f %%, completeness %.1f %%; %.1f s",
             100 * claimed_coverage, 100 * realised_coverage, 100 * completeness,
             timings["total"])
    return metrics_path


def _image_records(summary: dict, captures: dict | None,
                   model: dict[str, tuple[np.ndarray, np.ndarray]], failure: str | None
                   ) -> tuple[list[dict], np.ndarray, np.ndarray]:
    """One record per image: name, viewpoint, registered, pose errors against the true pose."""
    registered_names = {_image_key(n) for n in summary.get("registered_names") or []}
    registered = set(model) if model else registered_names
    records: list[dict] = []
    seen = set()
    pos, rot = [], []
    for capture in (captures or {}).get("captures", []):
        key = _image_key(capture.get("image", ""))
        seen.add(key)
        record = {"image": capture.get("image"), "viewpoint_id": capture.get("viewpoint_id"),
                  "registered": key in registered, "position_error_m": None,
                  "rotation_error_deg": None}
        actual = (capture.get("actual") or {}).get("cam_from_world")
        if key in model and actual:
            r_est, t_est = model[key]
            p, a = pose_errors(r_est[None], t_est[None], np.asarray(actual["R"], float)[None],
                               np.asarray(actual["t"], float)[None])
            record["position_error_m"], record["rotation_error_deg"] = float(p[0]), float(a[0])
            pos.append(p[0])
            rot.append(a[0])
        records.append(record)
    others = [*(summary.get("registered_names") or []), *(summary.get("unregistered_names") or []),
              *(summary.get("missing_images") or [])]
    for name in others:
        key = _image_key(name)
        if key not in seen:
            seen.add(key)
            records.append({"image": name, "viewpoint_id": None, "registered": key in registered,
                            "position_error_m": None, "rotation_error_deg": None})
    return records, np.asarray(pos, float), np.asarray(rot, float)


PATCH_COLUMNS = ["patch_id", "centroid_x", "centroid_y", "centroid_z", "area_m2",
                 "claimed_views", "claimed", "n_samples", "realised_share", "realised",
                 "observing_images"]


def _patch_rows(centroids, patches, counts, claimed, share, realised, n_samples,
                observing) -> list[dict]:
    area = np.asarray(patches.area_faces)
    return [{"patch_id": i, "centroid_x": centroids[i, 0], "centroid_y": centroids[i, 1],
             "centroid_z": centroids[i, 2], "area_m2": area[i], "claimed_views": int(counts[i]),
             "claimed": bool(claimed[i]), "n_samples": int(n_samples[i]),
             "realised_share": float(share[i]), "realised": bool(realised[i]),
             "observing_images": int(observing[i]) if observing is not None else None}
            for i in range(len(counts))]


def _csv_bytes(rows: list[dict]) -> bytes:
    buffer = io.StringIO()
    writer = csv.writer(buffer, lineterminator="\n")
    writer.writerow(PATCH_COLUMNS)
    for row in rows:
        out = []
        for key in PATCH_COLUMNS:
            value = row[key]
            if value is None:
                out.append("")
            elif isinstance(value, bool):
                out.append(str(int(value)))
            elif isinstance(value, float):
                out.append(f"{value:.6g}")
            else:
                out.append(str(value))
        writer.writerow(out)
    return buffer.getvalue().encode("utf-8")
